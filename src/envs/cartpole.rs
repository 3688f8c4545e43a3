//! The classic Barto–Sutton–Anderson cartpole, with gymnasium's `CartPole-v1` constants.
//!
//! It is the small, fast sanity check of the service: a discrete two-action problem whose
//! expert (a fixed linear state-feedback rule) balances the pole for the whole horizon, so any
//! learner that cannot copy it is broken. The learner sees the full 4-D state
//! `[x, ẋ, θ, θ̇]`; there is nothing privileged here except that the expert is perfect.

use super::{mix_seed, Env, EpisodeReport, StateError, Transition};
use crate::domain::space::{Action, ActionSpace};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Gravity, m/s².
const GRAVITY: f64 = 9.8;
/// Cart mass, kg.
const MASS_CART: f64 = 1.0;
/// Pole mass, kg.
const MASS_POLE: f64 = 0.1;
/// Half the pole's length, m.
const HALF_LENGTH: f64 = 0.5;
/// Magnitude of the push each action applies, N.
const FORCE: f64 = 10.0;
/// Integration step, s (explicit Euler, as gymnasium's default).
const TAU: f64 = 0.02;
/// The episode ends when the cart is further than this from the centre, m.
const X_LIMIT: f64 = 2.4;
/// The episode ends when the pole leans further than this, rad (12°).
const THETA_LIMIT: f64 = 12.0 * std::f64::consts::PI / 180.0;
/// Default steps per episode, as `CartPole-v1`.
pub const DEFAULT_HORIZON: u32 = 500;
/// Start states are drawn uniformly from `[-START_RANGE, START_RANGE]⁴`, as gymnasium.
const START_RANGE: f64 = 0.05;

/// Gains of the expert's linear rule: push right (action 1) when `K · [x, ẋ, θ, θ̇] > 0`.
///
/// Signs as an LQR solution for the upright pole: a pole leaning right (θ > 0) needs the cart
/// pushed right under it, and a cart right of centre is also pushed right first so that the
/// pole tips left and the cart can then come back. The pole terms dominate.
pub const EXPERT_GAINS: [f64; 4] = [1.0, 1.5, 18.0, 3.0];

/// The expert takes over when the pole leans further than this, rad (8°) ...
const INTERVENE_THETA: f64 = 8.0 * std::f64::consts::PI / 180.0;
/// ... or the cart is further than this from the centre, m.
const INTERVENE_X: f64 = 1.8;

/// Cartpole simulator state and episode bookkeeping.
pub struct CartPole {
    seed: u64,
    horizon: u32,
    /// `[x, ẋ, θ, θ̇]`.
    state: [f64; 4],
    steps: u32,
    total_return: f64,
    terminated: bool,
}

impl CartPole {
    /// A cartpole whose starts are seeded by `seed` and the episode seed; `horizon` overrides
    /// the default of 500 steps.
    pub fn new(seed: u64, horizon: Option<u32>) -> Self {
        let mut env = CartPole {
            seed,
            horizon: horizon.unwrap_or(DEFAULT_HORIZON).max(1),
            state: [0.0; 4],
            steps: 0,
            total_return: 0.0,
            terminated: false,
        };
        env.reset(0);
        env
    }

    /// The exact state `[x, ẋ, θ, θ̇]`.
    pub fn state(&self) -> [f64; 4] {
        self.state
    }

    fn observation(&self) -> Vec<f32> {
        self.state.iter().map(|&v| v as f32).collect()
    }

    /// One explicit-Euler step of the frictionless cartpole under horizontal force `force`.
    ///
    /// With total mass `M = m_c + m_p`, pole mass-length `m_p·l`:
    /// `temp = (F + m_p·l·θ̇²·sin θ) / M`,
    /// `θ̈ = (g·sin θ − cos θ·temp) / (l·(4/3 − m_p·cos²θ / M))`,
    /// `ẍ = temp − m_p·l·θ̈·cos θ / M`,
    /// then `x += τ·ẋ, ẋ += τ·ẍ, θ += τ·θ̇, θ̇ += τ·θ̈`.
    fn integrate(&mut self, force: f64) {
        let [x, x_dot, theta, theta_dot] = self.state;
        let total_mass = MASS_CART + MASS_POLE;
        let pole_mass_length = MASS_POLE * HALF_LENGTH;
        let (sin, cos) = theta.sin_cos();
        let temp = (force + pole_mass_length * theta_dot * theta_dot * sin) / total_mass;
        let theta_acc = (GRAVITY * sin - cos * temp)
            / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * cos * cos / total_mass));
        let x_acc = temp - pole_mass_length * theta_acc * cos / total_mass;
        self.state = [
            x + TAU * x_dot,
            x_dot + TAU * x_acc,
            theta + TAU * theta_dot,
            theta_dot + TAU * theta_acc,
        ];
    }
}

impl Env for CartPole {
    fn name(&self) -> &'static str {
        "cartpole"
    }

    fn observation_dim(&self) -> usize {
        4
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 2 }
    }

    fn horizon(&self) -> u32 {
        self.horizon
    }

    fn reset(&mut self, episode_seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(self.seed, episode_seed));
        for v in self.state.iter_mut() {
            *v = rng.random_range(-START_RANGE..=START_RANGE);
        }
        self.steps = 0;
        self.total_return = 0.0;
        self.terminated = false;
        self.observation()
    }

    /// Action 1 pushes right with 10 N, anything else pushes left. Reward is 1 per step,
    /// including the step that ends the episode; once done, further steps change nothing.
    fn step(&mut self, action: &Action) -> Transition {
        if self.terminated || self.steps >= self.horizon {
            return Transition {
                observation: self.observation(),
                reward: 0.0,
                done: true,
            };
        }
        let force = match action {
            Action::Discrete(1) => FORCE,
            _ => -FORCE,
        };
        self.integrate(force);
        self.steps += 1;
        self.total_return += 1.0;
        let [x, _, theta, _] = self.state;
        self.terminated = x.abs() > X_LIMIT || theta.abs() > THETA_LIMIT;
        Transition {
            observation: self.observation(),
            reward: 1.0,
            done: self.terminated || self.steps >= self.horizon,
        }
    }

    fn expert_action(&self) -> Action {
        let u: f64 = EXPERT_GAINS
            .iter()
            .zip(self.state.iter())
            .map(|(k, s)| k * s)
            .sum();
        Action::Discrete(u32::from(u > 0.0))
    }

    /// `[x, ẋ, θ, θ̇]`: the observation is the whole state already.
    fn simulator_state(&self) -> Vec<f32> {
        self.state.iter().map(|&v| v as f32).collect()
    }

    fn restore(&mut self, state: &[f32]) -> Result<(), StateError> {
        super::finite_state(state, "cartpole", "x, x_dot, theta, theta_dot", 4)?;
        for (k, v) in state.iter().enumerate() {
            self.state[k] = f64::from(*v);
        }
        Ok(())
    }

    fn expert_would_intervene(&self) -> bool {
        self.state[2].abs() > INTERVENE_THETA || self.state[0].abs() > INTERVENE_X
    }

    fn report(&self) -> EpisodeReport {
        EpisodeReport {
            steps: self.steps,
            total_return: self.total_return,
            falls: 0,
            laps: 0.0,
        }
    }

    fn action_names(&self) -> Vec<String> {
        vec!["push left".into(), "push right".into()]
    }

    /// The cart (a blue box on the rail) and its pole (brown, leaning by θ) seen from the
    /// side, gymnasium's picture at a quarter of its size: 150 x 100 pixels, the rail ±2.4 m.
    fn render(&self) -> Option<(u32, u32, Vec<u8>)> {
        const W: usize = 150;
        const H: usize = 100;
        let mut rgb = vec![255u8; W * H * 3];
        let mut paint = |x: i64, y: i64, colour: [u8; 3]| {
            if (0..W as i64).contains(&x) && (0..H as i64).contains(&y) {
                let k = (y as usize * W + x as usize) * 3;
                rgb[k..k + 3].copy_from_slice(&colour);
            }
        };
        let scale = W as f64 / (2.0 * X_LIMIT);
        let rail = 70i64;
        for x in 0..W as i64 {
            paint(x, rail, [0, 0, 0]);
        }
        let cart = (self.state[0] * scale + W as f64 / 2.0) as i64;
        for dx in -10..=10 {
            for dy in -6..=0 {
                paint(cart + dx, rail + dy, [0, 114, 178]);
            }
        }
        let length = 2.0 * HALF_LENGTH * scale;
        let theta = self.state[2];
        for k in 0..=(length as i64) {
            let (px, py) = (k as f64 * theta.sin(), k as f64 * theta.cos());
            for w in -1..=1 {
                paint(cart + px as i64 + w, rail - 6 - py as i64, [202, 152, 101]);
            }
        }
        Some((W as u32, H as u32, rgb))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(env: &mut CartPole, episode_seed: u64, policy: impl Fn(&CartPole) -> Action) -> u32 {
        env.reset(episode_seed);
        loop {
            let action = policy(env);
            let t = env.step(&action);
            assert_eq!(t.observation.len(), env.observation_dim());
            assert!(t.observation.iter().all(|v| v.is_finite()));
            if t.done {
                return env.report().steps;
            }
        }
    }

    #[test]
    fn expert_balances_full_horizon_over_ten_seeds() {
        let mut env = CartPole::new(11, None);
        for episode in 0..10 {
            let steps = run(&mut env, episode, |e| e.expert_action());
            assert_eq!(steps, 500, "episode {episode}");
            assert_eq!(env.report().total_return, 500.0);
            let [x, _, theta, _] = env.state();
            assert!(
                x.abs() < 1.0 && theta.abs() < 0.05,
                "state {:?}",
                env.state()
            );
        }
    }

    #[test]
    fn constant_action_falls_before_100_steps() {
        let mut env = CartPole::new(11, None);
        for action in 0..2 {
            for episode in 0..5 {
                let steps = run(&mut env, episode, |_| Action::Discrete(action));
                assert!(steps < 100, "action {action} episode {episode}: {steps}");
            }
        }
    }

    #[test]
    fn same_seed_same_trajectory_different_seed_differs() {
        let trajectory = |seed: u64, episode: u64| {
            let mut env = CartPole::new(seed, Some(50));
            let mut obs = vec![env.reset(episode)];
            for i in 0..50 {
                obs.push(env.step(&Action::Discrete(i % 2)).observation);
            }
            obs
        };
        assert_eq!(trajectory(1, 2), trajectory(1, 2));
        assert_ne!(trajectory(1, 2), trajectory(1, 3));
        assert_ne!(trajectory(1, 2), trajectory(2, 2));
    }

    #[test]
    fn starts_inside_gymnasium_range_and_intervention_rule() {
        let mut env = CartPole::new(0, None);
        let obs = env.reset(9);
        assert!(obs.iter().all(|v| v.abs() <= 0.05));
        assert!(!env.expert_would_intervene());
        env.state = [0.0, 0.0, 0.2, 0.0];
        assert!(env.expert_would_intervene());
        env.state = [2.0, 0.0, 0.0, 0.0];
        assert!(env.expert_would_intervene());
    }
}
