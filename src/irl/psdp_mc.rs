//! PSDP by Monte-Carlo with linear policies, for simulators that are not tabular but can be
//! put into a stored state (`Env::restore`).
//!
//! The horizon is cut into P blocks of k steps, each with its own linear softmax policy on the
//! identity features (a non-stationary policy, as PSDP returns). For p = P, …, 1: draw up to M
//! states of the reset distribution whose step falls in block p; from each, try every action
//! once and follow the current policies of the later blocks to the horizon, summing the
//! learned reward of the states acted in, Q̂(s, a) = r(s) + Σ_{τ>t} r(s_τ); then fit block p's
//! policy as a cost-sensitive classifier: the label argmax_a Q̂(s, a), weighted by how much the
//! choice matters, max_a Q̂ − min_a Q̂ (Bagnell et al. 2003 reduce each step of PSDP to such a
//! classification).

use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::domain::{Action, ActionSpace};
use crate::domain::{FeatureMapSpec, LogisticConfig};
use crate::envs::Env;
use crate::learn::model::{ActContext, Part, Policy, Structure};
use crate::learn::{fit_logistic, FeatureMap, LinearPolicy};

/// A state of the reset distribution.
#[derive(Debug, Clone)]
pub struct ResetPoint {
    pub t: u32,
    pub observation: Vec<f32>,
    pub simulator_state: Vec<f32>,
}

#[derive(Debug, Clone)]
pub struct McConfig {
    /// k, steps per block (0: a tenth of the horizon).
    pub steps_per_part: u32,
    /// M, reset states per block.
    pub states_per_part: usize,
    pub seed: u64,
}

impl Default for McConfig {
    fn default() -> Self {
        McConfig {
            steps_per_part: 0,
            states_per_part: 200,
            seed: 0,
        }
    }
}

/// One Monte-Carlo PSDP sweep from `previous` (a per-timestep policy of the same blocks, or a
/// single part used for every block).
pub fn psdp_monte_carlo(
    env: &mut dyn Env,
    reward: &dyn Fn(&[f32]) -> f64,
    resets: &[ResetPoint],
    previous: &Policy,
    config: &McConfig,
) -> anyhow::Result<Policy> {
    let space = env.action_space();
    let ActionSpace::Discrete { n } = space else {
        anyhow::bail!("Monte-Carlo PSDP tries every action: it needs a discrete action space");
    };
    let horizon = env.horizon();
    let k = if config.steps_per_part == 0 {
        horizon.div_ceil(10).max(1)
    } else {
        config.steps_per_part
    };
    let blocks = horizon.div_ceil(k) as usize;
    let dim = env.observation_dim();
    let map = FeatureMap::new(&FeatureMapSpec::Identity, dim)?;
    let mut parts: Vec<Part> = match (&previous.structure, previous.parts.as_slice()) {
        (Structure::PerTimestep { steps_per_part }, parts)
            if *steps_per_part == k && parts.len() == blocks =>
        {
            parts.to_vec()
        }
        (_, [first, ..]) => vec![first.clone(); blocks],
        _ => anyhow::bail!("the previous policy has no parts"),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    for block in (0..blocks).rev() {
        let mut pool: Vec<&ResetPoint> = resets
            .iter()
            .filter(|r| (r.t / k) as usize == block && !r.simulator_state.is_empty())
            .collect();
        if pool.is_empty() {
            continue;
        }
        pool.shuffle(&mut rng);
        pool.truncate(config.states_per_part);
        let current = Policy::new(
            Structure::PerTimestep { steps_per_part: k },
            parts.clone(),
            space.clone(),
            None,
        )?;
        let mut observations = Vec::with_capacity(pool.len());
        let mut labels = Vec::with_capacity(pool.len());
        let mut weights = Vec::with_capacity(pool.len());
        for point in pool {
            let Some(q) = action_values(env, reward, point, &current, n, horizon) else {
                continue;
            };
            let Some((best, gap)) = best_action(&q) else {
                continue;
            };
            observations.push(point.observation.clone());
            labels.push(best);
            weights.push(gap);
        }
        if observations.is_empty() {
            continue;
        }
        parts[block] = fit_block(
            &map,
            &space,
            &observations,
            &labels,
            &weights,
            &parts[block],
        )?;
    }
    Ok(Policy::new(
        Structure::PerTimestep { steps_per_part: k },
        parts,
        space,
        None,
    )?)
}

/// The best action by Q̂ (the first of ties) and the gap max_a Q̂ − min_a Q̂ that weighs it;
/// `None` when every action is worth the same, so the state teaches nothing.
fn best_action(q: &[f64]) -> Option<(u32, f64)> {
    let (best, top) =
        q.iter().enumerate().fold(
            (0, f64::NEG_INFINITY),
            |(b, v), (a, &x)| {
                if x > v {
                    (a, x)
                } else {
                    (b, v)
                }
            },
        );
    let bottom = q.iter().copied().fold(f64::INFINITY, f64::min);
    (top - bottom > 1e-12).then_some((best as u32, top - bottom))
}

/// Q̂(s, a) for every action a at a reset point: the learned reward of taking a there and
/// then following `current` to the horizon, one rollout each. `None` when the simulator
/// cannot be restored to the point.
fn action_values(
    env: &mut dyn Env,
    reward: &dyn Fn(&[f32]) -> f64,
    point: &ResetPoint,
    current: &Policy,
    n: u32,
    horizon: u32,
) -> Option<Vec<f64>> {
    let mut q = Vec::with_capacity(n as usize);
    for a in 0..n {
        env.reset(0);
        env.restore(&point.simulator_state).ok()?;
        let mut total = reward(&point.observation);
        let mut transition = env.step(&Action::Discrete(a));
        let mut t = point.t + 1;
        while t < horizon && !transition.done {
            total += reward(&transition.observation);
            let action = current.act(&transition.observation, ActContext { t, draw: 0.0 });
            transition = env.step(&action);
            t += 1;
        }
        q.push(total);
    }
    Some(q)
}

/// One block's policy: weighted logistic regression of the best action at each state, each
/// state weighted by its value gap max_a Q̂ − min_a Q̂, warm-started from the block's part.
fn fit_block(
    map: &FeatureMap,
    space: &ActionSpace,
    observations: &[Vec<f32>],
    labels: &[u32],
    weights: &[f64],
    previous: &Part,
) -> anyhow::Result<Part> {
    let n = space.outputs();
    let mut phis = DMatrix::zeros(observations.len(), map.dim());
    let mut phi = vec![0.0; map.dim()];
    for (i, o) in observations.iter().enumerate() {
        map.apply_into(o, &mut phi);
        for (j, v) in phi.iter().enumerate() {
            phis[(i, j)] = *v;
        }
    }
    let warm = match previous {
        Part::Linear(p) if p.weights.shape() == (n, map.dim()) => Some(p.weights.clone()),
        _ => None,
    };
    let w = fit_logistic(
        &phis,
        labels,
        n,
        Some(weights),
        &LogisticConfig::default(),
        warm.as_ref(),
    )?;
    Ok(Part::Linear(LinearPolicy::new(
        map.clone(),
        w,
        space.clone(),
    )?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::maze::Maze;
    use crate::envs::tabular::{Tabular, World};

    #[test]
    fn monte_carlo_psdp_learns_the_maze_from_resets_on_the_way_round() {
        let mut maze = Maze::new(0, None);
        let model = Maze::new(0, None);
        // The true reward, as a state reward.
        let reward = |o: &[f32]| model.state_of(o).map_or(0.0, |s| model.reward(s));
        // Resets along the way round at the steps the behaviour policy is there, and on G.
        let mut resets = Vec::new();
        let mut s = model.start();
        let route = [1usize, 1, 3, 3, 3, 3, 3, 3, 0, 0];
        for t in 0..20u32 {
            resets.push(ResetPoint {
                t,
                observation: model.observation_of(s),
                simulator_state: vec![s as f32],
            });
            if let Some(&a) = route.get(t as usize) {
                s = model.next(s, a);
            }
        }
        let initial = Policy::linear(LinearPolicy::initial(
            FeatureMap::new(&FeatureMapSpec::Identity, crate::envs::maze::CELLS).expect("map"),
            ActionSpace::Discrete { n: 4 },
        ));
        let config = McConfig {
            steps_per_part: 1,
            ..McConfig::default()
        };
        let learned =
            psdp_monte_carlo(&mut maze, &reward, &resets, &initial, &config).expect("fits");
        assert_eq!(learned.parts.len(), 20);
        let table = crate::irl::psdp::TabularPolicy::from_policy(&learned, &model, 20);
        assert_eq!(table.walk(&model, model.start(), |s| model.reward(s)), 11.0);
        // From the expert's states only, it never finds the way round.
        let expert_world = Maze::in_world(0, None, World::Expert);
        let mut s = expert_world.start();
        let expert_resets: Vec<ResetPoint> = (0..20u32)
            .map(|t| {
                let point = ResetPoint {
                    t,
                    observation: model.observation_of(s),
                    simulator_state: vec![s as f32],
                };
                s = expert_world.next(s, 3);
                point
            })
            .collect();
        let filtered =
            psdp_monte_carlo(&mut maze, &reward, &expert_resets, &initial, &config).expect("fits");
        let table = crate::irl::psdp::TabularPolicy::from_policy(&filtered, &model, 20);
        assert_eq!(table.walk(&model, model.start(), |s| model.reward(s)), 0.0);
    }
}
