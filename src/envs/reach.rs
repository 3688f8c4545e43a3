//! `reach`: a point on the plane drives to a goal with continuous velocity commands.
//!
//! The smallest simulator with continuous actions whose state can be set: the test bed for
//! PPO as the RL player of MM, FILTER and GUITAR. The point p lives in [−1, 1]² and starts
//! near (−0.6, −0.6); an action a ∈ [−1, 1]² moves it by 0.1·a (clipped to the square); each
//! step pays −‖p − g‖ with the goal g = (0.8, 0.8). The observation is p. The expert is a
//! proportional controller, a = clip(5 (g − p)), which reaches g in about 14 steps.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Env, EpisodeReport, StateError, Transition};
use crate::domain::space::{Action, ActionSpace};

pub const GOAL: [f64; 2] = [0.8, 0.8];
pub const DEFAULT_HORIZON: u32 = 40;
const START: [f64; 2] = [-0.6, -0.6];
const SPEED: f64 = 0.1;

pub struct Reach {
    seed: u64,
    horizon: u32,
    position: [f64; 2],
    steps: u32,
    total_return: f64,
}

impl Reach {
    pub fn new(seed: u64, horizon: Option<u32>) -> Self {
        Reach {
            seed,
            horizon: horizon.unwrap_or(DEFAULT_HORIZON).max(1),
            position: START,
            steps: 0,
            total_return: 0.0,
        }
    }

    fn observation(&self) -> Vec<f32> {
        self.position.iter().map(|&v| v as f32).collect()
    }

    /// How far the point is from the goal.
    pub fn distance(&self) -> f64 {
        (self.position[0] - GOAL[0]).hypot(self.position[1] - GOAL[1])
    }
}

impl Env for Reach {
    fn name(&self) -> &'static str {
        "reach"
    }

    fn observation_dim(&self) -> usize {
        2
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous {
            low: vec![-1.0, -1.0],
            high: vec![1.0, 1.0],
        }
    }

    fn horizon(&self) -> u32 {
        self.horizon
    }

    /// Starts within 0.2 of (−0.6, −0.6) in each coordinate.
    fn reset(&mut self, episode_seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(super::mix_seed(self.seed, episode_seed));
        self.position = [
            START[0] + rng.random_range(-0.2..0.2),
            START[1] + rng.random_range(-0.2..0.2),
        ];
        self.steps = 0;
        self.total_return = 0.0;
        self.observation()
    }

    fn step(&mut self, action: &Action) -> Transition {
        let velocity = match action {
            Action::Continuous(v) if v.len() == 2 => [f64::from(v[0]), f64::from(v[1])],
            _ => [0.0, 0.0],
        };
        for (p, v) in self.position.iter_mut().zip(velocity) {
            let v = if v.is_finite() {
                v.clamp(-1.0, 1.0)
            } else {
                0.0
            };
            *p = (*p + SPEED * v).clamp(-1.0, 1.0);
        }
        let reward = -self.distance();
        self.steps += 1;
        self.total_return += reward;
        Transition {
            observation: self.observation(),
            reward: reward as f32,
            done: self.steps >= self.horizon,
        }
    }

    fn expert_action(&self) -> Action {
        Action::Continuous(
            self.position
                .iter()
                .zip(GOAL)
                .map(|(&p, g)| (5.0 * (g - p)).clamp(-1.0, 1.0) as f32)
                .collect(),
        )
    }

    fn expert_would_intervene(&self) -> bool {
        false
    }

    fn simulator_state(&self) -> Vec<f32> {
        self.observation()
    }

    fn restore(&mut self, state: &[f32]) -> Result<(), StateError> {
        const LAYOUT: &str = "the point's x, y";
        super::finite_state(state, "reach", LAYOUT, 2)?;
        if state.iter().any(|v| v.abs() > 1.0) {
            return Err(StateError::OutOfRange {
                env: "reach",
                layout: LAYOUT,
                low: -1.0,
                high: 1.0,
            });
        }
        self.position = [f64::from(state[0]), f64::from(state[1])];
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

    #[test]
    fn the_expert_reaches_the_goal_and_standing_still_does_not() {
        let mut env = Reach::new(3, None);
        env.reset(1);
        while !env.step(&env.expert_action()).done {}
        assert!(env.distance() < 0.01, "{}", env.distance());
        let expert_return = env.report().total_return;
        env.reset(1);
        while !env.step(&Action::Continuous(vec![0.0, 0.0])).done {}
        let still = env.report().total_return;
        assert!(
            expert_return > -20.0 && still < -60.0,
            "{expert_return} {still}"
        );
        assert!(env.restore(&[0.5, 2.0]).is_err());
        env.restore(&[0.8, 0.8]).expect("restores");
        assert!(env.distance() < 1e-6);
    }
}
