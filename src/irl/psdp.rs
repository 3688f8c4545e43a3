//! Policy Search by Dynamic Programming (Bagnell et al. 2003; Algorithm 3 of the GUITAR paper),
//! exact on tabular environments: for h = H, …, 1 the step-h policy is the best response
//!
//!   π_h ← argmax_{π'} E_{s∼ρ_h} E_{a∼π'(s)} A^{π_{h+1..H}}_r(s, a)
//!
//! computed state by state on the support of the reset distribution ρ_h. Outside that support
//! the step-h policy keeps its previous action: PSDP only learns where it is reset, which is
//! exactly why the reset distribution decides whether it finds a route the expert never took.
//!
//! The policy is published as Forward Training's non-stationary structure: one linear part per
//! step over the one-hot state, whose weight W[a, s] = 1 picks the action.

use nalgebra::DMatrix;

use crate::domain::ActionSpace;
use crate::domain::FeatureMapSpec;
use crate::envs::tabular::Tabular;
use crate::learn::model::{Part, Policy, Structure};
use crate::learn::{FeatureMap, LinearPolicy};

/// A deterministic non-stationary tabular policy: `actions[h][s]`.
#[derive(Debug, Clone, PartialEq)]
pub struct TabularPolicy {
    pub actions: Vec<Vec<usize>>,
}

impl TabularPolicy {
    /// Action 0 everywhere.
    pub fn constant(horizon: usize, states: usize) -> Self {
        TabularPolicy {
            actions: vec![vec![0; states]; horizon],
        }
    }

    /// Reads a published per-timestep (or single) policy of one-hot linear parts back.
    pub fn from_policy(policy: &Policy, model: &(impl Tabular + ?Sized), horizon: usize) -> Self {
        let states = model.states();
        let actions = (0..horizon)
            .map(|h| {
                (0..states)
                    .map(|s| {
                        let context = crate::learn::model::ActContext {
                            t: h as u32,
                            draw: 0.0,
                        };
                        match policy.act(&model.observation_of(s), context) {
                            crate::domain::Action::Discrete(a) => {
                                (a as usize).min(model.actions() - 1)
                            }
                            crate::domain::Action::Continuous(_)
                            | crate::domain::Action::MultiDiscrete(_) => 0,
                        }
                    })
                    .collect()
            })
            .collect();
        TabularPolicy { actions }
    }

    /// The published form: one linear part per step on the one-hot observation.
    pub fn to_policy(&self, model: &(impl Tabular + ?Sized)) -> anyhow::Result<Policy> {
        let (states, actions) = (model.states(), model.actions());
        let space = ActionSpace::Discrete { n: actions as u32 };
        let map = FeatureMap::new(&FeatureMapSpec::Identity, states)?;
        let parts = self
            .actions
            .iter()
            .map(|row| {
                let mut w = DMatrix::zeros(actions, states + 1);
                for (s, &a) in row.iter().enumerate() {
                    w[(a, s)] = 1.0;
                }
                Ok(Part::Linear(LinearPolicy::new(
                    map.clone(),
                    w,
                    space.clone(),
                )?))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Policy::new(
            Structure::PerTimestep { steps_per_part: 1 },
            parts,
            space,
            None,
        )?)
    }

    /// The return Σ_h reward(s_{h+1}) of one walk from `start` in `model`, with the per-state
    /// reward `reward`.
    pub fn walk(
        &self,
        model: &(impl Tabular + ?Sized),
        start: usize,
        reward: impl Fn(usize) -> f64,
    ) -> f64 {
        let mut s = start;
        let mut total = 0.0;
        for row in &self.actions {
            s = model.next(s, row[s]);
            total += reward(s);
        }
        total
    }
}

/// One PSDP sweep: `support[h][s]` says whether ρ_h puts mass on s; `reward(s)` is the reward
/// of being in s at a step, the states s₀ … s_{H−1} the learner acts in, which are the states
/// the reward player's moments are taken over. Returns the improved policy (unchanged outside
/// the support).
///
/// V_h(s) = r(s) + V_{h+1}(next(s, π_h(s))), V_H = 0.
pub fn psdp(
    model: &(impl Tabular + ?Sized),
    reward: impl Fn(usize) -> f64,
    support: &[Vec<bool>],
    previous: &TabularPolicy,
) -> TabularPolicy {
    let (states, actions) = (model.states(), model.actions());
    let horizon = previous.actions.len();
    let mut policy = previous.clone();
    // V_{h+1}: the value of following π_{h+1..H} from each state.
    let mut next_value = vec![0.0; states];
    for h in (0..horizon).rev() {
        let q = |s: usize, a: usize| reward(s) + next_value[model.next(s, a)];
        for s in 0..states {
            if support.get(h).and_then(|row| row.get(s)).copied() == Some(true) {
                // Ties keep the previous action, so an indifferent state does not flip.
                let mut best = policy.actions[h][s];
                for a in 0..actions {
                    if q(s, a) > q(s, best) + 1e-12 {
                        best = a;
                    }
                }
                policy.actions[h][s] = best;
            }
        }
        next_value = (0..states).map(|s| q(s, policy.actions[h][s])).collect();
    }
    policy
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::maze::{Maze, CELLS};
    use crate::envs::tabular::World;

    fn everywhere(horizon: usize) -> Vec<Vec<bool>> {
        vec![vec![true; CELLS]; horizon]
    }

    #[test]
    fn with_full_support_psdp_finds_the_optimal_route() {
        let maze = Maze::new(0, None);
        let goal = |s: usize| maze.reward(s);
        let start = TabularPolicy::constant(20, CELLS);
        let solved = psdp(&maze, goal, &everywhere(20), &start);
        // The way round: G after 10 moves, paid on moves 10 to 20 (the simulator pays on
        // arrival), which maximises the steps spent on G.
        assert_eq!(solved.walk(&maze, maze.start(), goal), 11.0);
        let expert_world = Maze::in_world(0, None, World::Expert);
        let through = psdp(&expert_world, goal, &everywhere(20), &start);
        assert_eq!(
            through.walk(&expert_world, expert_world.start(), goal),
            15.0
        );
    }

    #[test]
    fn psdp_learns_only_where_it_is_reset() {
        let maze = Maze::new(0, None);
        let goal = |s: usize| maze.reward(s);
        let start = TabularPolicy::constant(20, CELLS);
        // Reset only at S: every later step keeps "up", so nothing beyond S is learned.
        let mut support = vec![vec![false; CELLS]; 20];
        for row in &mut support {
            row[maze.start()] = true;
        }
        let solved = psdp(&maze, goal, &support, &start);
        assert_eq!(solved.walk(&maze, maze.start(), goal), 0.0);
        assert_eq!(
            solved.actions[5][3], 0,
            "an unvisited state keeps its action"
        );
    }

    #[test]
    fn the_published_policy_acts_like_the_table() {
        let maze = Maze::new(0, None);
        let goal = |s: usize| maze.reward(s);
        let solved = psdp(
            &maze,
            goal,
            &everywhere(20),
            &TabularPolicy::constant(20, CELLS),
        );
        let policy = solved.to_policy(&maze).expect("valid parts");
        assert_eq!(policy.parts.len(), 20);
        assert_eq!(TabularPolicy::from_policy(&policy, &maze, 20), solved);
    }
}
