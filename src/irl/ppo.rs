//! PPO with the clipped objective, the RL player of MM, FILTER and GUITAR on built-in
//! simulators with continuous actions.
//!
//! Each round collects `steps_per_update` steps with the current [`BetaPolicy`], every rollout
//! starting from a state of the mode's reset distribution ρ (restored into the simulator) and
//! running until the horizon, a terminal state or `segment` steps, whichever comes first; each
//! step is rewarded by the current discriminator at the state the action leads to. Advantages
//! are GAE(γ, λ), bootstrapped from the value head where a rollout is cut. Then `epochs` passes
//! of minibatch Adam minimise, per step,
//!
//! ```text
//!   − min(ρ Â, clip(ρ, 1 − ε, 1 + ε) Â) + c_v (V(s) − R̂)² − c_e H(π(·|s)),   ρ = π(a|s) / π_old(a|s)
//! ```
//!
//! with Â normalised over the round (Schulman et al. 2017; Kong and Xu's CarRacing project,
//! *Sequential Decision Making in CarRacing Game using Proximal Policy Optimization and Dataset
//! Aggregation*, uses the same two-head Beta network, ε = 0.1, 10 epochs and a learning rate of
//! 1e-3). Rewards are scaled by 1/G, G the root mean square of the discounted returns of the
//! first round, so that the value head regresses returns of order one whatever the
//! discriminator's scale.

use nalgebra::DMatrix;
use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Beta, Distribution};

use super::psdp_mc::ResetPoint;
use crate::domain::{Action, ActionSpace, PpoConfig};
use crate::envs::Env;
use crate::learn::adam::AdamConfig;
use crate::learn::beta::{self, heads_of, BetaPolicy};
use crate::learn::mlp::{InputStats, MlpTrainer};

/// What one round did.
#[derive(Debug, Clone, PartialEq)]
pub struct Round {
    /// The learned reward per step, unscaled, over the round's rollouts.
    pub mean_reward: f64,
    /// The mean minibatch loss of the last epoch.
    pub loss: f64,
    /// The share of the last epoch's steps whose ratio the clip held.
    pub clip_fraction: f64,
}

struct Sample {
    observation: Vec<f32>,
    /// The action in [0, 1]ᵏ.
    unit: Vec<f64>,
    log_prob: f64,
    value: f64,
    /// The learned reward, unscaled.
    reward: f64,
    /// On a rollout's last step: the value to bootstrap from.
    end: Option<f64>,
    advantage: f64,
    target: f64,
}

/// Runs PPO from `previous` (or a fresh policy) on `env`, rewarded by `reward` at each state
/// reached, starting rollouts at `resets` (the simulator's own start states when none can be
/// restored). Seeded by `seed`.
pub fn ppo(
    env: &mut dyn Env,
    reward: &dyn Fn(&[f32]) -> f64,
    resets: &[ResetPoint],
    previous: Option<BetaPolicy>,
    config: &PpoConfig,
    seed: u64,
) -> anyhow::Result<(BetaPolicy, Vec<Round>)> {
    config.validate().map_err(|e| e.within("ppo"))?;
    let ActionSpace::Continuous { low, high } = env.action_space() else {
        anyhow::bail!("PPO's Beta policy needs a continuous action space");
    };
    let dim = env.observation_dim();
    let horizon = env.horizon();
    let resets: Vec<&ResetPoint> = resets
        .iter()
        .filter(|r| !r.simulator_state.is_empty() && r.t < horizon && r.observation.len() == dim)
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut policy = match previous {
        Some(p) if p.input_dim() == dim && p.low() == low.as_slice() && p.high() == high => p,
        _ => fresh_policy(env, &resets, config, low, high, &mut rng)?,
    };
    let mut trainer = MlpTrainer::new(
        policy.network(),
        AdamConfig {
            learning_rate: config.learning_rate as f32,
            ..AdamConfig::default()
        },
    );
    let mut rounds = Vec::with_capacity(config.updates as usize);
    let mut scale = None;
    for _ in 0..config.updates {
        let mut samples = collect(env, &policy, reward, &resets, config, &mut rng)?;
        let scale = *scale.get_or_insert_with(|| return_scale(&samples, config.gamma));
        estimate_advantages(&mut samples, scale, config);
        let mean_reward = samples.iter().map(|s| s.reward).sum::<f64>() / samples.len() as f64;
        normalise_advantages(&mut samples);
        let (loss, clip_fraction) =
            optimise(&mut policy, &mut trainer, &samples, config, &mut rng)?;
        rounds.push(Round {
            mean_reward,
            loss,
            clip_fraction,
        });
    }
    Ok((policy, rounds))
}

/// A fresh policy whose input normalisation comes from the reset states (or start states).
fn fresh_policy(
    env: &mut dyn Env,
    resets: &[&ResetPoint],
    config: &PpoConfig,
    low: Vec<f32>,
    high: Vec<f32>,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<BetaPolicy> {
    let dim = env.observation_dim();
    let mut stats = InputStats::new(dim);
    for point in resets {
        stats.add(&point.observation)?;
    }
    for _ in 0..32 {
        stats.add(&env.reset(rng.random()))?;
    }
    let mut policy = BetaPolicy::new(dim, config.hidden as usize, low, high, rng.random())?;
    let (mean, scale) = stats.normalisation();
    policy.network_mut().set_normalisation(mean, scale)?;
    Ok(policy)
}

/// 1 / the root mean square of the discounted returns (of the raw rewards, within each
/// rollout) of a round; 1 when they are all 0.
fn return_scale(samples: &[Sample], gamma: f64) -> f64 {
    let mut total = 0.0;
    let mut sum_of_squares = 0.0;
    for sample in samples.iter().rev() {
        if sample.end.is_some() {
            total = 0.0;
        }
        total = sample.reward + gamma * total;
        sum_of_squares += total * total;
    }
    let rms = (sum_of_squares / samples.len().max(1) as f64).sqrt();
    if rms.is_finite() && rms > 1e-12 {
        1.0 / rms
    } else {
        1.0
    }
}

/// GAE(γ, λ) advantages and value targets on rewards scaled by `scale`, each rollout
/// bootstrapped from its last step's `end`.
fn estimate_advantages(samples: &mut [Sample], scale: f64, config: &PpoConfig) {
    let (mut next_value, mut gae) = (0.0, 0.0);
    for sample in samples.iter_mut().rev() {
        if let Some(bootstrap) = sample.end {
            (next_value, gae) = (bootstrap, 0.0);
        }
        let delta = sample.reward * scale + config.gamma * next_value - sample.value;
        gae = delta + config.gamma * config.gae_lambda * gae;
        sample.advantage = gae;
        sample.target = gae + sample.value;
        next_value = sample.value;
    }
}

/// One round of rollouts: raw rewards, and each rollout's last step marked with the value
/// to bootstrap from (0 at a terminal state or the horizon).
fn collect(
    env: &mut dyn Env,
    policy: &BetaPolicy,
    reward: &dyn Fn(&[f32]) -> f64,
    resets: &[&ResetPoint],
    config: &PpoConfig,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<Vec<Sample>> {
    let k = policy.dims();
    let horizon = env.horizon();
    let target = config.steps_per_update as usize;
    let mut samples: Vec<Sample> = Vec::with_capacity(target + config.segment as usize);
    while samples.len() < target {
        let start = env.reset(rng.random());
        let (mut observation, mut t) = match resets.choose(rng) {
            Some(point) if env.restore(&point.simulator_state).is_ok() => {
                (point.observation.clone(), point.t)
            }
            _ => (start, 0),
        };
        let first = samples.len();
        let mut terminal = false;
        for _ in 0..config.segment {
            let heads = policy.heads(&observation)?;
            let mut unit = Vec::with_capacity(k);
            let mut log_prob = 0.0;
            for (&a, &b) in heads.alpha.iter().zip(&heads.beta) {
                let u = beta::clamp_unit(Beta::new(a, b)?.sample(rng));
                log_prob += beta::log_density(a, b, u);
                unit.push(u);
            }
            let action: Vec<f32> = policy.from_unit(&unit).iter().map(|&v| v as f32).collect();
            let transition = env.step(&Action::Continuous(action));
            // The reward of the state the action leads to. Over a rollout this differs from
            // PSDP's sum of r(s_t) by the first state's reward, which no action changes, and
            // the last one's.
            let r = reward(&transition.observation);
            t += 1;
            samples.push(Sample {
                observation: std::mem::replace(&mut observation, transition.observation),
                unit,
                log_prob,
                value: heads.value,
                reward: r,
                end: None,
                advantage: 0.0,
                target: 0.0,
            });
            if transition.done || t >= horizon {
                terminal = true;
                break;
            }
        }
        let bootstrap = if terminal {
            0.0
        } else {
            policy.heads(&observation)?.value
        };
        if let Some(last) = samples[first..].last_mut() {
            last.end = Some(bootstrap);
        }
    }
    Ok(samples)
}

fn normalise_advantages(samples: &mut [Sample]) {
    let n = samples.len().max(1) as f64;
    let mean = samples.iter().map(|s| s.advantage).sum::<f64>() / n;
    let sd = (samples
        .iter()
        .map(|s| (s.advantage - mean).powi(2))
        .sum::<f64>()
        / n)
        .sqrt()
        .max(1e-8);
    for s in samples {
        s.advantage = (s.advantage - mean) / sd;
    }
}

/// `epochs` passes of minibatch Adam on the clipped objective; the last pass's mean loss and
/// clip fraction.
fn optimise(
    policy: &mut BetaPolicy,
    trainer: &mut MlpTrainer,
    samples: &[Sample],
    config: &PpoConfig,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<(f64, f64)> {
    let k = policy.dims();
    let dim = policy.input_dim();
    let mut order: Vec<usize> = (0..samples.len()).collect();
    let (mut loss_sum, mut clipped) = (0.0, 0usize);
    for _ in 0..config.epochs {
        order.shuffle(rng);
        (loss_sum, clipped) = (0.0, 0);
        for chunk in order.chunks(config.minibatch as usize) {
            let batch: Vec<&Sample> = chunk.iter().map(|&i| &samples[i]).collect();
            let x = DMatrix::from_fn(batch.len(), dim, |r, c| batch[r].observation[c]);
            let mut held = 0;
            let loss = trainer.train_batch_with(policy.network_mut(), &x, |outputs| {
                let (loss, gradient, count) = clipped_loss(outputs, &batch, k, config);
                held = count;
                Ok((loss, gradient))
            })?;
            loss_sum += f64::from(loss) * batch.len() as f64;
            clipped += held;
        }
    }
    let n = samples.len().max(1) as f64;
    Ok((loss_sum / n, clipped as f64 / n))
}

/// The minibatch's mean PPO loss, its gradient with respect to the network's outputs, and how
/// many steps the clip held (zero gradient through the ratio).
fn clipped_loss(
    outputs: &DMatrix<f32>,
    batch: &[&Sample],
    k: usize,
    config: &PpoConfig,
) -> (f32, DMatrix<f32>, usize) {
    let b = batch.len() as f64;
    let mut gradient = DMatrix::zeros(outputs.nrows(), outputs.ncols());
    let mut loss = 0.0;
    let mut held = 0;
    for (row, sample) in batch.iter().enumerate() {
        let raw: Vec<f32> = outputs.row(row).iter().copied().collect();
        let heads = heads_of(&raw, k);
        let log_prob: f64 = (0..k)
            .map(|j| beta::log_density(heads.alpha[j], heads.beta[j], sample.unit[j]))
            .sum();
        let ratio = (log_prob - sample.log_prob).exp();
        let a = sample.advantage;
        let unclipped = ratio * a;
        let clipped = ratio.clamp(1.0 - config.clip, 1.0 + config.clip) * a;
        // d(−min(·))/d log π: the ratio's gradient flows only where the unclipped term is the
        // smaller one.
        let d_log_prob = if unclipped <= clipped {
            -unclipped
        } else {
            held += 1;
            0.0
        };
        let entropy: f64 = (0..k)
            .map(|j| beta::entropy(heads.alpha[j], heads.beta[j]))
            .sum();
        let value_error = heads.value - sample.target;
        loss += -unclipped.min(clipped) + config.value_coefficient * value_error.powi(2)
            - config.entropy_coefficient * entropy;
        for j in 0..k {
            let (alpha, beta_) = (heads.alpha[j], heads.beta[j]);
            let (ga, gb) = beta::log_density_gradient(alpha, beta_, sample.unit[j]);
            let (ea, eb) = beta::entropy_gradient(alpha, beta_);
            let d_alpha = d_log_prob * ga - config.entropy_coefficient * ea;
            let d_beta = d_log_prob * gb - config.entropy_coefficient * eb;
            // α = 1 + softplus(a): dα/da = σ(a).
            gradient[(row, j)] = (d_alpha * beta::sigmoid(f64::from(raw[j])) / b) as f32;
            gradient[(row, k + j)] = (d_beta * beta::sigmoid(f64::from(raw[k + j])) / b) as f32;
        }
        gradient[(row, 2 * k)] = (2.0 * config.value_coefficient * value_error / b) as f32;
    }
    ((loss / b) as f32, gradient, held)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::reach::Reach;

    fn sample(unit: Vec<f64>, log_prob: f64, advantage: f64, target: f64) -> Sample {
        Sample {
            observation: vec![0.0, 0.0],
            unit,
            log_prob,
            value: 0.0,
            reward: 0.0,
            end: None,
            advantage,
            target,
        }
    }

    #[test]
    fn the_clipped_loss_gradient_matches_finite_differences() {
        let config = PpoConfig {
            entropy_coefficient: 0.01,
            ..PpoConfig::default()
        };
        let outputs = DMatrix::from_row_slice(
            3,
            5,
            &[
                0.3, -0.2, 0.5, 0.1, 0.4, //
                -1.0, 0.7, 0.2, -0.3, -0.6, //
                0.0, 0.0, 0.0, 0.0, 0.1,
            ],
        );
        // Old log-probabilities near the current ones, so that some ratios sit inside the clip
        // and one (the third, far below) outside it.
        let current = |row: usize, unit: &[f64]| {
            let raw: Vec<f32> = outputs.row(row).iter().copied().collect();
            let h = heads_of(&raw, 2);
            (0..2)
                .map(|j| beta::log_density(h.alpha[j], h.beta[j], unit[j]))
                .sum::<f64>()
        };
        let units = [vec![0.3, 0.8], vec![0.6, 0.1], vec![0.5, 0.5]];
        let samples = [
            sample(units[0].clone(), current(0, &units[0]) + 0.05, 1.2, 0.5),
            sample(units[1].clone(), current(1, &units[1]) - 0.03, -0.7, -0.2),
            sample(units[2].clone(), current(2, &units[2]) + 1.0, -1.5, 0.0),
        ];
        let batch: Vec<&Sample> = samples.iter().collect();
        let (_, gradient, held) = clipped_loss(&outputs, &batch, 2, &config);
        assert_eq!(held, 1, "the third step's ratio is clipped");
        let h = 1e-3f32;
        for r in 0..3 {
            for c in 0..5 {
                let mut plus = outputs.clone();
                plus[(r, c)] += h;
                let mut minus = outputs.clone();
                minus[(r, c)] -= h;
                let numeric = (clipped_loss(&plus, &batch, 2, &config).0
                    - clipped_loss(&minus, &batch, 2, &config).0)
                    / (2.0 * h);
                assert!(
                    (numeric - gradient[(r, c)]).abs() < 2e-3,
                    "({r}, {c}): {numeric} against {}",
                    gradient[(r, c)]
                );
            }
        }
    }

    #[test]
    fn run_specs_with_unworkable_ppo_settings_are_refused_naming_the_field() {
        let reach = crate::domain::EnvSpec {
            name: "reach".into(),
            seed: 0,
            horizon: None,
            image: None,
        };
        let spec =
            crate::envs::run_spec(reach, crate::domain::Algorithm::Guitar).expect("built in");
        assert!(spec.validate().is_ok());
        type Change = fn(&mut PpoConfig);
        let cases: [(Change, &str); 4] = [
            (|c| c.updates = 0, "irl.ppo.updates"),
            (
                |c| c.steps_per_update = u32::MAX,
                "irl.ppo.steps_per_update",
            ),
            (|c| c.hidden = 5_000, "irl.ppo.hidden"),
            (|c| c.clip = 1.5, "irl.ppo.clip"),
        ];
        for (change, field) in cases {
            let mut bad = spec.clone();
            change(&mut bad.irl.ppo);
            let err = bad.validate().expect_err(field);
            assert_eq!(err.field, field, "{err}");
        }
    }

    #[test]
    fn ppo_learns_to_reach_the_goal_from_the_true_reward() {
        let mut env = Reach::new(1, None);
        let goal = crate::envs::reach::GOAL;
        let reward = |o: &[f32]| -(f64::from(o[0]) - goal[0]).hypot(f64::from(o[1]) - goal[1]);
        let config = PpoConfig {
            updates: 30,
            steps_per_update: 1024,
            ..PpoConfig::default()
        };
        let (policy, rounds) = ppo(&mut env, &reward, &[], None, &config, 3).expect("trains");
        assert!(
            rounds.last().expect("rounds").mean_reward > rounds[0].mean_reward + 0.3,
            "{rounds:?}"
        );
        // The mean action drives from about 2 away to near the goal.
        let mut o = env.reset(99);
        for _ in 0..env.horizon() {
            let a: Vec<f32> = policy
                .mean_action(&o)
                .expect("acts")
                .iter()
                .map(|&v| v as f32)
                .collect();
            o = env.step(&Action::Continuous(a)).observation;
        }
        assert!(
            env.distance() < 0.4,
            "ends {} from the goal",
            env.distance()
        );
    }
}
