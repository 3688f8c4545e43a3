//! `apprentice experiment guitar`: inverse RL with resets against behaviour cloning on the
//! mazes of the GUITAR paper — MM (resets to the start states), FILTER (to the expert's
//! states), GUITAR (to the mixture of expert and offline states), BC(πE) and BC(πE+πB):
//!
//! - Figure 3, the blocked path: the expert's route goes through a door closed to the
//!   learner, so only resets to the offline data of the way round find the goal.
//! - Figure 2, finite expert data: the open maze with random starts, 2 expert demonstrations
//!   and M episodes of a trembling expert as offline data; the report sets each algorithm's
//!   return against how well its reset data covers the expert's visits.
//!
//! The datasets uploaded to these runs ([`maze_datasets`], [`finite_data_datasets`]) are
//! recorded here.

use crate::domain::{Action, Algorithm, DatasetKind, EnvSpec, Transition};
use crate::envs::tabular::World;
use crate::report::plot::{Plot, Series, PALETTE};

use super::report::{groups, mean_std, over_seeds, raw_csv, Report, OVER_SEEDS};
use super::trial::{Datasets, Outcome, Trial};

/// One seed's trials: every algorithm on the blocked path, and on the open maze with 1, 3, 10
/// and 30 offline episodes.
pub(super) fn trials(seed: u64) -> anyhow::Result<Vec<Trial>> {
    let algorithms = [
        ("MM", Algorithm::Mm),
        ("FILTER", Algorithm::Filter),
        ("GUITAR", Algorithm::Guitar),
        ("BC(πE)", Algorithm::BcExpert),
        ("BC(πE+πB)", Algorithm::BcMixed),
    ];
    // Figure 3: the blocked path; Figure 2: finite expert data in the open maze, with more or
    // less offline data from a trembling expert.
    let mut settings: Vec<(&str, Datasets, Option<u64>)> =
        vec![("maze", maze_datasets(seed), None)];
    for episodes in [1, 3, 10, 30] {
        settings.push((
            "maze-open",
            finite_data_datasets(seed, 0.3, episodes),
            Some(episodes),
        ));
    }
    let mut out = Vec::new();
    for (env, datasets, offline_episodes) in settings {
        for (group, algorithm) in algorithms {
            let maze = EnvSpec {
                name: env.into(),
                seed,
                horizon: None,
                image: None,
            };
            let mut spec = crate::envs::run_spec(maze, algorithm)?;
            spec.name = format!("experiment-{env}-{}-{seed}", algorithm.as_str());
            spec.seed = seed;
            spec.quota.episodes = 2;
            // The open maze starts anywhere: score each version from 20 starts.
            spec.evaluation_episodes = Some(if offline_episodes.is_some() { 20 } else { 1 });
            // The curves compare point by point: no race re-evaluates a version.
            spec.validation.race_episodes = Some(0);
            spec.iterations = if algorithm.is_irl() { 5 } else { 1 };
            out.push(Trial {
                datasets: datasets.clone(),
                offline_episodes,
                ..Trial::new(group, seed, 0, spec)
            });
        }
    }
    Ok(out)
}

/// Episodes of a maze world: the expert's moves, or (in the learner's world) the behaviour
/// policy's way round, each replaced by a uniformly random move with probability `tremble`.
fn record_maze(seed: u64, world: World, episodes: u64, tremble: f64) -> Vec<Transition> {
    use crate::envs::maze::{Maze, ACTIONS};
    use crate::envs::Env;
    use rand::{Rng, SeedableRng};
    let mut maze = Maze::in_world(seed, None, world);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xB0B ^ (tremble * 1e6) as u64);
    let mut out = Vec::new();
    for episode in 0..episodes {
        let mut observation = maze.reset(episode);
        for t in 0..maze.horizon() {
            let action = match world {
                World::Learner => Action::Discrete(maze.behaviour_action(tremble, &mut rng) as u32),
                World::Expert | World::Open if rng.random::<f64>() < tremble => {
                    Action::Discrete(rng.random_range(0..ACTIONS) as u32)
                }
                World::Expert | World::Open => maze.expert_action(),
            };
            let state = maze.simulator_state();
            let next = maze.step(&action).observation;
            out.push(Transition {
                episode,
                t,
                observation: std::mem::replace(&mut observation, next),
                action,
                simulator_state: state,
            });
        }
    }
    out
}

/// The blocked-path maze's datasets: 20 expert demonstrations (the expert's world, through the
/// door) and 20 episodes of the behaviour policy (the learner's world, the way round)
/// trembling with probability 0.5.
pub fn maze_datasets(seed: u64) -> Datasets {
    vec![
        (
            "expert".to_string(),
            DatasetKind::Expert,
            record_maze(seed, World::Expert, 20, 0.0),
        ),
        (
            "offline".to_string(),
            DatasetKind::Offline,
            record_maze(seed, World::Learner, 20, 0.5),
        ),
    ]
}

/// The finite-expert-data setting (the open maze, random starts): 2 expert demonstrations,
/// and `episodes` episodes of the expert trembling with probability `tremble` as offline data.
pub fn finite_data_datasets(seed: u64, tremble: f64, episodes: u64) -> Datasets {
    vec![
        (
            "expert".to_string(),
            DatasetKind::Expert,
            record_maze(seed, World::Open, 2, 0.0),
        ),
        (
            "offline".to_string(),
            DatasetKind::Offline,
            record_maze(seed, World::Open, episodes, tremble),
        ),
    ]
}

/// The share of the (t, cell) pairs the expert visits from every start cell of the open maze
/// that a reset distribution's data holds: how well it covers ρ_E, the coverage the paper's
/// Corollary 5.1 asks of the reset distribution.
fn coverage(datasets: &Datasets, kinds: &[DatasetKind]) -> f64 {
    use crate::envs::maze::{Maze, CELLS};
    use crate::envs::tabular::Tabular;
    use crate::envs::Env;
    let probe = Maze::open(0, None);
    let horizon = probe.horizon() as usize;
    let mut support = vec![vec![false; CELLS]; horizon];
    for (_, kind, transitions) in datasets {
        if kinds.contains(kind) {
            for t in transitions {
                if let (Some(row), Some(s)) = (
                    support.get_mut(t.t as usize),
                    probe.state_of(&t.observation),
                ) {
                    row[s] = true;
                }
            }
        }
    }
    let (mut visited, mut covered) = (0usize, 0usize);
    // Every start the open maze can draw: a free cell other than the goal.
    let mut starts: Vec<usize> = Vec::new();
    let mut env = Maze::open(0, None);
    for episode in 0..2000 {
        env.reset(episode);
        if !starts.contains(&env.cell()) {
            starts.push(env.cell());
        }
    }
    for start in starts {
        if env.restore(&[start as f32]).is_err() {
            continue;
        }
        for row in &support {
            visited += 1;
            covered += usize::from(row[env.cell()]);
            let action = env.expert_action();
            env.step(&action);
        }
    }
    covered as f64 / visited.max(1) as f64
}

fn final_return(o: &Outcome) -> f64 {
    o.run
        .iterations
        .last()
        .and_then(|s| s.evaluation.as_ref())
        .map_or(f64::NAN, |e| e.mean_return)
}

/// The final returns of `group`'s trials among `outcomes`.
fn final_returns(outcomes: &[&Outcome], group: &str) -> Vec<f64> {
    outcomes
        .iter()
        .filter(|o| o.trial.group == group)
        .map(|o| final_return(o))
        .collect()
}

pub(super) fn report(outcomes: &[Outcome]) -> Report {
    let blocked: Vec<&Outcome> = outcomes
        .iter()
        .filter(|o| o.trial.offline_episodes.is_none())
        .collect();
    let finite: Vec<&Outcome> = outcomes
        .iter()
        .filter(|o| o.trial.offline_episodes.is_some())
        .collect();
    let group_names = groups(outcomes);
    let mut md = blocked_table(&blocked, &group_names);
    let (finite_md, series) = finite_data_table(&finite, &group_names);
    md.push_str(&finite_md);
    Report {
        csv: with_setting_column(outcomes),
        markdown: md,
        plots: vec![(
            "",
            Plot {
                title: "Finite expert data: true return against reset coverage".into(),
                x_label: "Coverage of the expert's visits by rho_mix".into(),
                y_label: "True return from random starts".into(),
                series,
            },
        )],
    }
}

/// Markdown, Figure 3: per algorithm, its final return on the blocked path and how many seeds
/// found the goal.
fn blocked_table(blocked: &[&Outcome], group_names: &[String]) -> String {
    let mut md = format!(
        "**Blocked path** (Figure 3): true return on the maze whose expert route is closed to the learner (the way round pays at most 11), {OVER_SEEDS}:\n\n| algorithm | final return | solved (return > 0) |\n|---|---|---|\n",
    );
    for group in group_names {
        let finals = final_returns(blocked, group);
        let solved = finals.iter().filter(|&&r| r > 0.0).count();
        md.push_str(&format!(
            "| {group} | {} | {solved} of {} |\n",
            over_seeds(&finals, 2),
            finals.len()
        ));
    }
    md
}

/// Markdown, Figure 2: one row per number M of offline episodes, with the reset data's
/// coverage and every algorithm's final return; and per algorithm the plot's points (its reset
/// data's coverage, its mean return).
fn finite_data_table(finite: &[&Outcome], group_names: &[String]) -> (String, Vec<Series>) {
    let mut md = String::from("\n**Finite expert data** (Figure 2): the open maze with random starts, 2 expert demonstrations, and M episodes of the expert trembling with probability 0.3 as offline data. Coverage is the share of the expert's (t, state) visits from every start that the reset data holds (FILTER resets to the expert data, GUITAR to expert and offline); returns are from 20 random starts:\n\n| M | coverage ρ_E | coverage ρ_mix |");
    for group in group_names {
        md.push_str(&format!(" {group} |"));
    }
    md.push_str(&format!(
        "\n|---|---|---|{}\n",
        "---|".repeat(group_names.len())
    ));
    let mut sizes: Vec<u64> = finite
        .iter()
        .filter_map(|o| o.trial.offline_episodes)
        .collect();
    sizes.sort_unstable();
    sizes.dedup();
    let mut series: Vec<Series> = group_names
        .iter()
        .enumerate()
        .map(|(k, group)| Series {
            name: group.clone(),
            color: PALETTE[k % PALETTE.len()],
            points: Vec::new(),
            reference: false,
        })
        .collect();
    for &m in &sizes {
        let at: Vec<&Outcome> = finite
            .iter()
            .copied()
            .filter(|o| o.trial.offline_episodes == Some(m))
            .collect();
        let (expert_cover, mix_cover) = reset_coverage(&at);
        md.push_str(&format!("| {m} | {expert_cover:.2} | {mix_cover:.2} |"));
        for (k, group) in group_names.iter().enumerate() {
            let finals = final_returns(&at, group);
            let mean = mean_std(&finals).0;
            md.push_str(&format!(" {} |", over_seeds(&finals, 2)));
            // FILTER, MM and BC(πE) reset to (or learn from) the expert data alone.
            let x = if matches!(group.as_str(), "GUITAR" | "BC(πE+πB)") {
                mix_cover
            } else {
                expert_cover
            };
            series[k].points.push((x, mean));
        }
        md.push('\n');
    }
    (md, series)
}

/// The mean coverage of the expert's visits by the expert data (ρ_E) and by expert and
/// offline data together (ρ_mix), over the GUITAR trials' datasets among `at`.
fn reset_coverage(at: &[&Outcome]) -> (f64, f64) {
    let cover = |kinds: &[DatasetKind]| {
        let values: Vec<f64> = at
            .iter()
            .filter(|o| o.trial.group == "GUITAR")
            .map(|o| coverage(&o.trial.datasets, kinds))
            .collect();
        mean_std(&values).0
    };
    (
        cover(&[DatasetKind::Expert]),
        cover(&[DatasetKind::Expert, DatasetKind::Offline]),
    )
}

/// The raw CSV with a first column naming the setting: `blocked` or `finite M=…`.
fn with_setting_column(outcomes: &[Outcome]) -> String {
    let mut csv = raw_csv(outcomes);
    csv = csv.replacen("group,", "setting,group,", 1);
    let mut lines: Vec<String> = csv.lines().map(str::to_string).collect();
    let mut row = 1;
    for o in outcomes {
        let setting = o
            .trial
            .offline_episodes
            .map_or("blocked".to_string(), |m| format!("finite M={m}"));
        for _ in &o.run.iterations {
            if let Some(line) = lines.get_mut(row) {
                *line = format!("{setting},{line}");
            }
            row += 1;
        }
    }
    lines.join("\n") + "\n"
}
