//! The command's arguments: which comparison to run ([`ExperimentName`]), over how many seeds,
//! iterations and episodes, and where its data and results go.

use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExperimentName {
    /// Falls per lap against training data: DAgger, SMILe, BC, Forward Training.
    Falls,
    /// Total cost against horizon T for BC and DAgger, with log-log slopes.
    Horizon,
    /// DAgger with several β schedules.
    Beta,
    /// Return against labels asked: DAgger, HG-DAgger, query-efficient DAgger.
    Gating,
    /// MM, FILTER, GUITAR, BC(πE), BC(πE+πB) on the blocked-path maze and the finite-data
    /// open maze (GUITAR paper, Figures 3 and 2).
    Guitar,
    /// MM, FILTER, GUITAR (with PPO as the RL player) and the BC baselines on the continuous
    /// `reach` simulator.
    Ppo,
    /// All six, one after another.
    All,
}

impl ExperimentName {
    pub(super) fn as_str(self) -> &'static str {
        match self {
            ExperimentName::Falls => "falls",
            ExperimentName::Horizon => "horizon",
            ExperimentName::Beta => "beta",
            ExperimentName::Gating => "gating",
            ExperimentName::Guitar => "guitar",
            ExperimentName::Ppo => "ppo",
            ExperimentName::All => "all",
        }
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct ExperimentArgs {
    /// Which comparison to run.
    #[arg(value_enum)]
    pub name: ExperimentName,
    /// Seeds per algorithm; seed s drives both the track's shape and the run.
    #[arg(long, default_value_t = 3)]
    pub seeds: u32,
    /// Iterations per run (Forward Training always learns 10 parts).
    #[arg(long, default_value_t = 10)]
    pub iterations: u32,
    /// Episodes rolled out per iteration.
    #[arg(long, default_value_t = 3)]
    pub episodes: u32,
    /// Evaluation episodes (β = 0) per version.
    #[arg(long, default_value_t = 5)]
    pub evaluation_episodes: u32,
    /// Runs collected at the same time.
    #[arg(long, default_value_t = 2)]
    pub parallel: usize,
    /// Folder for the SQLite file (replaced at every start).
    #[arg(long, default_value = "experiment-data")]
    pub data_dir: PathBuf,
    /// Folder for CSV, SVG and markdown results.
    #[arg(long, default_value = "experiments")]
    pub out: PathBuf,
}
