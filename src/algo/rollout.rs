//! Who acts at each step of a rollout, and which steps go into the dataset, for every
//! algorithm. Workers (the built-in one, and any client that follows the same rules) ask a
//! [`Gate`] once per step:
//!
//! | algorithm        | executes                                   | aggregated steps            |
//! |------------------|--------------------------------------------|-----------------------------|
//! | BC, DART         | the expert (DART: with fitted noise)       | all                         |
//! | DAgger, SMILe    | the expert with probability βᵢ             | all                         |
//! | Forward Training | learned parts before block i, then expert  | block i only; episode ends  |
//! | HG-DAgger        | learner; expert from takeover until calm   | takeover steps only         |
//! | query-efficient  | learner; expert while the ensemble is unsure | the steps asked about     |
//! | MM, FILTER, GUITAR, BC baselines | the learner | none (the reward player reads them) |
//!
//! HG-DAgger and the query-efficient variant roll out the expert alone in iteration 1
//! (β₁ = 1), so the first learner starts from expert data as in both papers.

use std::collections::VecDeque;

use rand::Rng;

use super::dagger::expert_executes;
use crate::domain::{Algorithm, RunSpec};

/// What to do at one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decision {
    /// Execute the expert's action (else the learner's).
    pub expert_executes: bool,
    /// The step belongs in the dataset: label it (or have it labeled).
    pub aggregate: bool,
    /// Control passed from the learner to the expert at this step.
    pub takeover: bool,
    /// This is the last step worth rolling out (Forward Training's block ends here).
    pub last: bool,
}

/// What the gate may look at, computed only when the algorithm needs it.
pub trait Signals {
    /// The expert's own judgement that the state is unsafe (HG-DAgger's gate).
    fn expert_would_intervene(&mut self) -> bool;
    /// How much the learner's ensemble disagrees in this state (query-efficient's gate).
    fn disagreement(&mut self) -> f64;
}

/// The per-worker state of an algorithm's gate for one iteration.
#[derive(Debug, Clone)]
pub struct Gate {
    algorithm: Algorithm,
    iteration: u32,
    beta: f32,
    block: (u32, u32),
    release: u32,
    query_fraction: f64,
    window: usize,
    budget: Option<u32>,
    /// The expert is driving (HG-DAgger after a takeover, query-efficient while unsure).
    expert_in_control: bool,
    calm: u32,
    recent: VecDeque<f64>,
    /// Labels asked for in this iteration by this worker.
    pub asked: u64,
}

/// Disagreements needed before the query-efficient threshold means anything.
const MIN_WINDOW: usize = 20;

impl Gate {
    /// The gate of `iteration`, whose β the server announced.
    pub fn new(spec: &RunSpec, iteration: u32, beta: f32) -> Self {
        Gate {
            algorithm: spec.algorithm,
            iteration,
            beta,
            block: spec.forward_block(iteration),
            release: spec.options.takeover_release,
            query_fraction: spec.options.query_fraction,
            window: spec.options.query_window as usize,
            budget: spec.labeling.budget_per_iteration,
            expert_in_control: false,
            calm: 0,
            recent: VecDeque::new(),
            asked: 0,
        }
    }

    /// A new episode starts with the learner in control (the disagreement history stays).
    pub fn start_episode(&mut self) {
        self.expert_in_control = false;
        self.calm = 0;
    }

    /// The query-efficient threshold: the (1 − query_fraction) quantile of the recent
    /// disagreements, so that about `query_fraction` of steps exceed it. `None` until
    /// enough disagreements were seen.
    pub fn threshold(&self) -> Option<f64> {
        if self.recent.len() < MIN_WINDOW {
            return None;
        }
        let mut sorted: Vec<f64> = self.recent.iter().copied().collect();
        sorted.sort_by(f64::total_cmp);
        let rank = ((1.0 - self.query_fraction) * sorted.len() as f64).floor() as usize;
        Some(sorted[rank.min(sorted.len() - 1)])
    }

    fn budget_left(&self) -> bool {
        self.budget.is_none_or(|b| self.asked < u64::from(b))
    }

    /// Decides step `t` of the current episode.
    pub fn decide(&mut self, t: u32, rng: &mut impl Rng, signals: &mut impl Signals) -> Decision {
        let mut decision = Decision {
            expert_executes: false,
            aggregate: true,
            takeover: false,
            last: false,
        };
        match self.algorithm {
            Algorithm::Bc | Algorithm::Dagger | Algorithm::Smile | Algorithm::Dart => {
                decision.expert_executes = expert_executes(self.beta, rng);
            }
            // Inverse RL: the learner's own visits, which nobody labels.
            Algorithm::Mm
            | Algorithm::Filter
            | Algorithm::Guitar
            | Algorithm::BcExpert
            | Algorithm::BcMixed => {
                decision.aggregate = false;
            }
            Algorithm::Forward => {
                let (start, end) = self.block;
                decision.expert_executes = t >= start;
                decision.aggregate = (start..end).contains(&t);
                decision.last = t + 1 >= end;
            }
            Algorithm::HgDagger | Algorithm::QueryEfficient if self.iteration <= 1 => {
                decision.expert_executes = true;
            }
            Algorithm::HgDagger => {
                let unsafe_state = signals.expert_would_intervene();
                if !self.expert_in_control && unsafe_state {
                    self.expert_in_control = true;
                    self.calm = 0;
                    decision.takeover = true;
                } else if self.expert_in_control {
                    self.calm = if unsafe_state { 0 } else { self.calm + 1 };
                }
                decision.expert_executes = self.expert_in_control;
                decision.aggregate = self.expert_in_control;
                // After `release` calm steps (the last of them still the expert's), the
                // learner drives again.
                if self.expert_in_control && self.calm >= self.release {
                    self.expert_in_control = false;
                }
            }
            Algorithm::QueryEfficient => {
                let d = signals.disagreement();
                let threshold = self.threshold();
                self.recent.push_back(d);
                if self.recent.len() > self.window {
                    self.recent.pop_front();
                }
                let unsure = threshold.is_some_and(|tau| d > tau);
                let ask = unsure && self.budget_left();
                decision.takeover = ask && !self.expert_in_control;
                self.expert_in_control = ask;
                decision.expert_executes = ask;
                decision.aggregate = ask;
            }
        }
        if decision.aggregate {
            self.asked += 1;
        }
        decision
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    struct Scripted {
        intervene: Vec<bool>,
        disagreement: Vec<f64>,
        t: usize,
    }

    impl Signals for Scripted {
        fn expert_would_intervene(&mut self) -> bool {
            self.intervene[self.t]
        }
        fn disagreement(&mut self) -> f64 {
            self.disagreement[self.t]
        }
    }

    fn spec(algorithm: Algorithm) -> RunSpec {
        let track = crate::domain::EnvSpec {
            name: "track".into(),
            seed: 0,
            horizon: None,
            image: None,
        };
        let mut spec = crate::envs::run_spec(track, algorithm).expect("a built-in environment");
        spec.options.takeover_release = 2;
        spec.options.forward_steps_per_part = 10;
        spec
    }

    fn run(gate: &mut Gate, signals: &mut Scripted, steps: usize) -> Vec<Decision> {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        (0..steps)
            .map(|t| {
                signals.t = t;
                gate.decide(t as u32, &mut rng, signals)
            })
            .collect()
    }

    #[test]
    fn forward_training_labels_only_its_block_and_stops_after_it() {
        let spec = spec(Algorithm::Forward);
        let mut gate = Gate::new(&spec, 3, spec.beta(3));
        let mut signals = Scripted {
            intervene: vec![false; 40],
            disagreement: vec![0.0; 40],
            t: 0,
        };
        let decisions = run(&mut gate, &mut signals, 30);
        for (t, d) in decisions.iter().enumerate() {
            assert_eq!(d.aggregate, (20..30).contains(&t), "t = {t}");
            assert_eq!(d.expert_executes, t >= 20, "t = {t}");
            assert_eq!(d.last, t == 29, "t = {t}");
        }
    }

    #[test]
    fn hg_dagger_aggregates_from_takeover_until_calm() {
        let spec = spec(Algorithm::HgDagger);
        let mut gate = Gate::new(&spec, 2, spec.beta(2));
        let intervene = [
            false, false, true, true, false, false, false, false, true, false, false, false,
        ];
        let mut signals = Scripted {
            intervene: intervene.to_vec(),
            disagreement: vec![0.0; 12],
            t: 0,
        };
        let decisions = run(&mut gate, &mut signals, 12);
        let expert: Vec<bool> = decisions.iter().map(|d| d.expert_executes).collect();
        // Takeover at 2, unsafe at 3, calm at 4 and 5: control returns after step 5.
        assert_eq!(
            expert,
            [false, false, true, true, true, true, false, false, true, true, true, false]
        );
        let takeovers: Vec<usize> = (0..12).filter(|&t| decisions[t].takeover).collect();
        assert_eq!(takeovers, [2, 8]);
        assert!(decisions.iter().all(|d| d.aggregate == d.expert_executes));
    }

    #[test]
    fn iteration_one_of_gated_algorithms_is_expert_data() {
        for algorithm in [Algorithm::HgDagger, Algorithm::QueryEfficient] {
            let spec = spec(algorithm);
            assert_eq!(spec.beta(1), 1.0);
            let mut gate = Gate::new(&spec, 1, spec.beta(1));
            let mut signals = Scripted {
                intervene: vec![false; 10],
                disagreement: vec![0.0; 10],
                t: 0,
            };
            let decisions = run(&mut gate, &mut signals, 10);
            assert!(decisions.iter().all(|d| d.expert_executes && d.aggregate));
        }
    }

    #[test]
    fn query_efficient_asks_about_the_target_fraction_within_its_budget() {
        let mut spec = spec(Algorithm::QueryEfficient);
        spec.options.query_fraction = 0.1;
        spec.options.query_window = 500;
        let n = 5000;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let disagreement: Vec<f64> = (0..n).map(|_| rng.random::<f64>()).collect();
        let mut signals = Scripted {
            intervene: vec![false; n],
            disagreement: disagreement.clone(),
            t: 0,
        };
        let mut gate = Gate::new(&spec, 2, 0.0);
        let decisions = run(&mut gate, &mut signals, n);
        let asked = decisions.iter().filter(|d| d.aggregate).count();
        let fraction = asked as f64 / n as f64;
        assert!((fraction - 0.1).abs() < 0.02, "asked {fraction}");
        // Every asked step is one the ensemble was unsure about.
        assert!(decisions
            .iter()
            .zip(&disagreement)
            .filter(|(d, _)| d.aggregate)
            .all(|(_, &x)| x > 0.8));

        spec.labeling.budget_per_iteration = Some(50);
        let mut gate = Gate::new(&spec, 2, 0.0);
        signals.t = 0;
        let decisions = run(&mut gate, &mut signals, n);
        assert_eq!(decisions.iter().filter(|d| d.aggregate).count(), 50);
        assert_eq!(gate.asked, 50);
    }
}
