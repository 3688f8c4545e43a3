//! The chain MDP of the GUITAR paper's Figure 1: the expert walks along a cliff the learner
//! cannot walk.
//!
//! ```text
//!        ┌─ T1 ─ T2 ─ … ─ TL ─┐      top chain: the expert's "left" (green) actions
//!   S ───┤                     ├── G  G pays 1 a step and is absorbing
//!        └─ B1 ─ B2 ─ … ─ BL ─┘      bottom chain: "right" (orange) actions
//! ```
//!
//! Action 0 is "left", action 1 "right". From S, left enters the top chain and right the
//! bottom one. On the top chain left moves on and right falls off the cliff into an absorbing
//! state F that pays nothing; on the bottom chain right moves on and left stays. In the
//! learner's world every move on the top chain falls off: the expert's states are reachable
//! (T1) but no policy of the learner can follow them, which is why resetting the learner to
//! the expert's states (FILTER) does not teach it the bottom route, and resetting to a
//! behaviour policy's states (GUITAR) does.

use super::tabular::{Tabular, World};
use super::{Env, EpisodeReport, StateError, Transition};
use crate::domain::space::{Action, ActionSpace};

/// The length L of each chain.
pub const LENGTH: usize = 5;
/// S, T1..TL, B1..BL, G, F.
pub const STATES: usize = 2 * LENGTH + 3;
const START: usize = 0;
const GOAL: usize = 2 * LENGTH + 1;
const FALLEN: usize = 2 * LENGTH + 2;
pub const DEFAULT_HORIZON: u32 = 12;

fn top(i: usize) -> usize {
    i
}

fn bottom(i: usize) -> usize {
    LENGTH + i
}

pub struct Chain {
    horizon: u32,
    world: World,
    state: usize,
    steps: u32,
    total_return: f64,
}

impl Chain {
    pub fn new(horizon: Option<u32>) -> Self {
        Chain::in_world(horizon, World::Learner)
    }

    pub fn in_world(horizon: Option<u32>, world: World) -> Self {
        Chain {
            horizon: horizon.unwrap_or(DEFAULT_HORIZON).max(1),
            world,
            state: START,
            steps: 0,
            total_return: 0.0,
        }
    }

    pub fn state(&self) -> usize {
        self.state
    }
}

impl Tabular for Chain {
    fn states(&self) -> usize {
        STATES
    }

    fn actions(&self) -> usize {
        2
    }

    fn next(&self, s: usize, a: usize) -> usize {
        let expert_world = self.world != World::Learner;
        match s {
            START => {
                if a == 0 {
                    top(1)
                } else {
                    bottom(1)
                }
            }
            GOAL | FALLEN => s,
            s if (top(1)..=top(LENGTH)).contains(&s) => match (a, expert_world) {
                (0, true) if s == top(LENGTH) => GOAL,
                (0, true) => s + 1,
                _ => FALLEN,
            },
            s => match a {
                1 if s == bottom(LENGTH) => GOAL,
                1 => s + 1,
                _ => s,
            },
        }
    }

    fn reward(&self, s: usize) -> f64 {
        f64::from(u8::from(s == GOAL))
    }

    fn state_of(&self, observation: &[f32]) -> Option<usize> {
        super::one_hot_index(observation, STATES)
    }

    fn observation_of(&self, s: usize) -> Vec<f32> {
        super::one_hot(s, STATES)
    }

    fn start(&self) -> usize {
        START
    }
}

impl Env for Chain {
    fn name(&self) -> &'static str {
        "chain"
    }

    fn observation_dim(&self) -> usize {
        STATES
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 2 }
    }

    fn horizon(&self) -> u32 {
        self.horizon
    }

    fn reset(&mut self, _episode_seed: u64) -> Vec<f32> {
        self.state = START;
        self.steps = 0;
        self.total_return = 0.0;
        self.observation_of(START)
    }

    fn step(&mut self, action: &Action) -> Transition {
        let a = match action {
            Action::Discrete(a) => (*a as usize).min(1),
            Action::Continuous(_) | Action::MultiDiscrete(_) => 0,
        };
        self.state = self.next(self.state, a);
        let reward = self.reward(self.state);
        self.steps += 1;
        self.total_return += reward;
        Transition {
            observation: self.observation_of(self.state),
            reward: reward as f32,
            done: self.steps >= self.horizon,
        }
    }

    /// Left, always: along the top chain in the expert's world.
    fn expert_action(&self) -> Action {
        Action::Discrete(0)
    }

    fn expert_would_intervene(&self) -> bool {
        false
    }

    fn simulator_state(&self) -> Vec<f32> {
        vec![self.state as f32]
    }

    fn restore(&mut self, state: &[f32]) -> Result<(), StateError> {
        self.state = super::index_state(state, STATES, "chain")?;
        Ok(())
    }

    fn report(&self) -> EpisodeReport {
        EpisodeReport {
            steps: self.steps,
            total_return: self.total_return,
            falls: 0,
            laps: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::irl::psdp::{psdp, TabularPolicy};

    /// Where the expert goes in its own world, step by step.
    fn expert_visits() -> Vec<(usize, usize)> {
        let expert = Chain::in_world(None, World::Expert);
        let mut s = START;
        (0..DEFAULT_HORIZON as usize)
            .map(|t| {
                let here = (t, s);
                s = expert.next(s, 0);
                here
            })
            .collect()
    }

    #[test]
    fn the_expert_walks_the_cliff_and_the_learner_falls_off_it() {
        let mut expert = Chain::in_world(None, World::Expert);
        let mut learner = Chain::new(None);
        for env in [&mut expert, &mut learner] {
            env.reset(0);
            for _ in 0..DEFAULT_HORIZON {
                let a = env.expert_action();
                env.step(&a);
            }
        }
        // L + 1 moves to G, then paid on moves L + 1 ..= H.
        assert_eq!(
            expert.report().total_return,
            (DEFAULT_HORIZON as usize - LENGTH) as f64
        );
        assert_eq!(learner.report().total_return, 0.0);
        assert_eq!(learner.state(), FALLEN);
    }

    #[test]
    fn resets_to_expert_states_cannot_teach_the_bottom_route_but_behaviour_states_do() {
        let learner = Chain::new(None);
        let h = DEFAULT_HORIZON as usize;
        // A discriminator-like reward: the expert's occupancy of each state.
        let visits = expert_visits();
        let occupancy = |s: usize| visits.iter().filter(|(_, v)| *v == s).count() as f64 / h as f64;
        let start = TabularPolicy::constant(h, STATES);
        let mut expert_support = vec![vec![false; STATES]; h];
        for &(t, s) in &visits {
            expert_support[t][s] = true;
        }
        let filter = psdp(&learner, occupancy, &expert_support, &start);
        assert_eq!(filter.walk(&learner, START, |s| learner.reward(s)), 0.0);
        // A behaviour policy that goes right along the bottom covers the learner's route.
        let mut mixed = expert_support.clone();
        let mut s = START;
        for row in mixed.iter_mut() {
            row[s] = true;
            s = learner.next(s, 1);
        }
        let guitar = psdp(&learner, occupancy, &mixed, &start);
        assert!(guitar.walk(&learner, START, |s| learner.reward(s)) > 0.0);
    }
}
