//! A procedurally generated race track with a kinematic car: the service's DAgger showcase.
//!
//! Why it exists: imitation learning's classic failure is compounding error. A learner
//! trained only on the expert's own trajectories (behaviour cloning) never sees the states
//! the expert never gets into (off-centre, heading wrong), so once it drifts a little it is
//! off its training distribution, drifts more, and leaves the track. DAgger labels the states
//! the learner itself visits and so learns to recover. This simulator is built so that the gap
//! shows up, in the spirit of the SuperTuxKart experiment of Ross, Gordon & Bagnell (2011):
//!
//! * The track is a closed loop generated from a seed: a circle whose radius wobbles with a
//!   few random low harmonics, `r(φ) = R·(1 + Σₖ aₖ·cos(kφ + pₖ))`, sampled into a closed
//!   centre-line polyline of a few hundred points, with a fixed half-width. Bends of varying
//!   sharpness come from the harmonics.
//! * The car is a kinematic bicycle with a fixed time step. Action `[steer, throttle]` in
//!   `[-1, 1] × [0, 1]`: steer scales the front-wheel angle, throttle is a speed command
//!   (the speed relaxes towards `v_min + throttle · (v_max − v_min)`).
//! * The learner sees only the car's own sensors: range-finder rays to the track edges at
//!   fixed angles around the heading (distance / ray range, in `[0, 1]`) and the speed
//!   (`v / v_max`). Never the centre line or its pose relative to it.
//! * The expert sees the centre line: pure pursuit on a point a speed-dependent distance
//!   ahead for steering, and a speed chosen from the sharpest curvature in a preview window
//!   (`v = √(a_lat / κ)`) for throttle, as a PID/pure-pursuit driver in CarRacing setups.
//! * Leaving the track (|cross-track| > half-width) is a *fall*: counted, penalised, and the
//!   car is rescued (put on the nearest centre-line point, facing along the track, slowed
//!   down), like SuperTuxKart's rescue; the episode continues to the horizon.
//! * Reward per step: progress along the centre line this step (metres), minus
//!   [`TrackConfig::fall_penalty`] per fall.

pub mod config;
pub mod geometry;
pub mod render;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use config::TrackConfig;
use geometry::{dot2, sub, wrap_angle};
pub use geometry::{Projection, Track};
use render::ViewConfig;

use super::{mix_seed, Env, EpisodeReport, StateError, Transition};
use crate::domain::space::{Action, ActionSpace};

/// The race-track simulator: track, car, sensors, expert and episode bookkeeping.
pub struct TrackEnv {
    config: TrackConfig,
    seed: u64,
    horizon: u32,
    track: Track,
    /// Segments searched either side of the last known one, for projection and rays.
    window: usize,
    x: f64,
    y: f64,
    heading: f64,
    speed: f64,
    proj: Projection,
    steps: u32,
    total_return: f64,
    falls: u32,
    progress: f64,
    /// Observe an egocentric image (and the speed) instead of the rays.
    image: Option<ViewConfig>,
}

impl TrackEnv {
    /// The track observed through a `side` × `side` egocentric image of the road (the car at
    /// the bottom centre, facing up, like CarRacing's screen) followed by the speed, instead
    /// of the range rays: the input of the CNN learner.
    pub fn with_image(seed: u64, horizon: Option<u32>, side: usize) -> Self {
        let mut env = TrackEnv::new(seed, horizon);
        env.image = Some(ViewConfig::square(side));
        env
    }

    /// The default-configured track for `seed`; `horizon` overrides the default.
    pub fn new(seed: u64, horizon: Option<u32>) -> Self {
        TrackEnv::with_config(seed, horizon, TrackConfig::default())
    }

    /// A track built from `config` (used by tuning experiments); `horizon` overrides
    /// `config.horizon`.
    pub fn with_config(seed: u64, horizon: Option<u32>, config: TrackConfig) -> Self {
        let track = Track::generate(seed, &config);
        let shortest = (0..track.len())
            .map(|i| track.cum_s[i + 1] - track.cum_s[i])
            .fold(f64::INFINITY, f64::min)
            .max(1e-3);
        let reach = config.ray_range.max(config.half_width * 2.0);
        let window = ((reach / shortest).ceil() as usize + 2).min(track.len() / 2);
        let horizon = horizon.unwrap_or(config.horizon).max(1);
        let proj = track.project(track.centre[0], 0, track.len());
        let mut env = TrackEnv {
            config,
            seed,
            horizon,
            track,
            window,
            x: 0.0,
            y: 0.0,
            heading: 0.0,
            speed: 0.0,
            proj,
            steps: 0,
            total_return: 0.0,
            falls: 0,
            progress: 0.0,
            image: None,
        };
        env.reset(0);
        env
    }

    /// The generated track.
    pub fn track(&self) -> &Track {
        &self.track
    }

    /// The configuration in force.
    pub fn config(&self) -> &TrackConfig {
        &self.config
    }

    /// Car pose `(x, y, heading, speed)`: privileged, for tests and visualisation.
    pub fn pose(&self) -> (f64, f64, f64, f64) {
        (self.x, self.y, self.heading, self.speed)
    }

    /// Where the car is relative to the centre line: privileged.
    /// The egocentric image of the road around the car, all segments scanned.
    pub fn render_view(&self, view: &ViewConfig) -> Vec<f32> {
        let (x, y, heading, _) = self.pose();
        render::render(&self.track, x, y, heading, view)
    }

    /// [`render_view`](Self::render_view) into `out`, only the segments within `window` of
    /// the car's last projection (get `window` once from [`render::window_for`]).
    pub fn render_view_near_into(&self, window: usize, view: &ViewConfig, out: &mut [f32]) {
        let (x, y, heading, _) = self.pose();
        let hint = self.projection().segment;
        render::render_near_into(&self.track, x, y, heading, hint, window, view, out);
    }

    pub fn projection(&self) -> Projection {
        self.proj
    }

    /// Heading error against the track direction, rad in `(-π, π]`.
    pub fn heading_error(&self) -> f64 {
        wrap_angle(self.heading - self.proj.heading)
    }

    /// Puts the car at arc length `s`, offset `offset` to the left, heading `heading_error`
    /// off the track direction, at speed `speed`.
    fn place(&mut self, s: f64, offset: f64, heading_error: f64, speed: f64) {
        let seg = self.track.segment_at(s);
        let p = self.track.point_at(s);
        let d = sub(
            self.track.centre[(seg + 1) % self.track.len()],
            self.track.centre[seg],
        );
        let dir = d[1].atan2(d[0]);
        self.x = p[0] - offset * dir.sin();
        self.y = p[1] + offset * dir.cos();
        self.speed = speed;
        self.proj = self.track.project([self.x, self.y], seg, self.window);
        // Face along the segment the car now projects onto (at a segment joint this may be
        // the neighbour of `seg`), so a rescue leaves no heading error at all.
        self.heading = wrap_angle(self.proj.heading + heading_error);
    }

    fn observation(&self) -> Vec<f32> {
        if let Some(view) = &self.image {
            let mut obs = self.render_view(view);
            obs.push((self.speed / self.config.max_speed) as f32);
            return obs;
        }
        let q = [self.x, self.y];
        let range = self.config.ray_range;
        let mut obs: Vec<f32> = self
            .config
            .ray_angles_deg
            .iter()
            .map(|deg| {
                let a = self.heading + deg.to_radians();
                let dir = [a.cos(), a.sin()];
                let d = self
                    .track
                    .ray_distance(q, dir, self.proj.segment, self.window)
                    .unwrap_or(range);
                (d.min(range) / range) as f32
            })
            .collect();
        obs.push((self.speed / self.config.max_speed) as f32);
        obs
    }
}

impl Env for TrackEnv {
    fn name(&self) -> &'static str {
        "track"
    }

    fn observation_dim(&self) -> usize {
        match &self.image {
            Some(view) => view.width * view.height + 1,
            None => self.config.ray_angles_deg.len() + 1,
        }
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous {
            low: vec![-1.0, 0.0],
            high: vec![1.0, 1.0],
        }
    }

    fn action_names(&self) -> Vec<String> {
        vec!["steer".into(), "throttle".into()]
    }

    fn horizon(&self) -> u32 {
        self.horizon
    }

    /// Starts at a seeded random point of the loop, a little off the centre line and off the
    /// track direction, at 30–60 % of the top speed.
    fn reset(&mut self, episode_seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(self.seed, episode_seed));
        let s = rng.random_range(0.0..self.track.length());
        let offset = self.config.start_offset * rng.random_range(-1.0..=1.0);
        let heading = self.config.start_heading * rng.random_range(-1.0..=1.0);
        let speed = self.config.max_speed * rng.random_range(0.3..=0.6);
        self.place(s, offset, heading, speed);
        self.steps = 0;
        self.total_return = 0.0;
        self.falls = 0;
        self.progress = 0.0;
        self.observation()
    }

    /// Kinematic bicycle, semi-implicit Euler with step `dt`:
    /// `v ← v + dt·(v_min + throttle·(v_max − v_min) − v)/τ`, `ψ ← ψ + dt·v·tan(steer·δ_max)/L`,
    /// `x ← x + dt·v·cos ψ`, `y ← y + dt·v·sin ψ`. A non-continuous or short action counts
    /// as zeros; values are clipped to the bounds.
    fn step(&mut self, action: &Action) -> Transition {
        let (steer, throttle) = match action {
            Action::Continuous(v) => (
                f64::from(v.first().copied().unwrap_or(0.0)).clamp(-1.0, 1.0),
                f64::from(v.get(1).copied().unwrap_or(0.0)).clamp(0.0, 1.0),
            ),
            Action::Discrete(_) | Action::MultiDiscrete(_) => (0.0, 0.0),
        };
        let c = &self.config;
        let command = c.min_speed + throttle * (c.max_speed - c.min_speed);
        self.speed += c.dt * (command - self.speed) / c.speed_time_constant;
        let yaw_rate = self.speed * (steer * c.max_steer_angle).tan() / c.wheelbase;
        self.heading = wrap_angle(self.heading + c.dt * yaw_rate);
        self.x += c.dt * self.speed * self.heading.cos();
        self.y += c.dt * self.speed * self.heading.sin();

        let old_s = self.proj.s;
        self.proj = self
            .track
            .project([self.x, self.y], self.proj.segment, self.window);
        let length = self.track.length();
        // Progress, wrapped into [-L/2, L/2) so crossing the start line counts as forward.
        let ds = (self.proj.s - old_s + 0.5 * length).rem_euclid(length) - 0.5 * length;
        self.progress += ds;
        let mut reward = ds;
        if self.proj.cross.abs() > self.track.half_width {
            self.falls += 1;
            reward -= self.config.fall_penalty;
            let rescue_speed = self.config.max_speed * self.config.rescue_speed_fraction;
            self.place(self.proj.s, 0.0, 0.0, rescue_speed);
        }
        self.steps += 1;
        self.total_return += reward;
        Transition {
            observation: self.observation(),
            reward: reward as f32,
            done: self.steps >= self.horizon,
        }
    }

    /// Pure pursuit on the centre line plus curvature-limited speed.
    ///
    /// Target `T` = centre-line point `ℓ = ℓ₀ + k·v` ahead of the car's projection; with `α`
    /// the angle of `T` in the car's frame and `d = |T − car|`, the wheel angle is
    /// `δ = atan(2·L·sin α / d)` and steer = `δ / δ_max` clipped to ±1. Throttle is
    /// the command for speed `clamp(√(a_lat / κ_max), v_min, v_max)`, i.e.
    /// `(v − v_min) / (v_max − v_min)`, `κ_max` the sharpest |curvature| within the preview
    /// distance ahead.
    fn expert_action(&self) -> Action {
        let c = &self.config;
        let lookahead = c.lookahead_base + c.lookahead_per_speed * self.speed;
        let target = self.track.point_at(self.proj.s + lookahead);
        let rel = sub(target, [self.x, self.y]);
        let (sin, cos) = self.heading.sin_cos();
        let local = [cos * rel[0] + sin * rel[1], -sin * rel[0] + cos * rel[1]];
        let alpha = local[1].atan2(local[0]);
        let dist = dot2(local, local).sqrt().max(1e-6);
        let delta = (2.0 * c.wheelbase * alpha.sin() / dist).atan();
        let steer = (delta / c.max_steer_angle).clamp(-1.0, 1.0);

        let n = self.track.len();
        let first = self.proj.segment;
        let last = self.track.segment_at(self.proj.s + c.speed_preview);
        let count = (last + n - first) % n + 1;
        let sharpest = (0..count)
            .map(|k| self.track.curvature[(first + k) % n].abs())
            .fold(1e-9f64, f64::max);
        let speed = (c.lateral_accel / sharpest).sqrt();
        let span = (c.max_speed - c.min_speed).max(1e-9);
        let throttle = ((speed - c.min_speed) / span).clamp(0.0, 1.0);
        Action::Continuous(vec![steer as f32, throttle as f32])
    }

    /// The track's edges and the rays: observation k < rays is the distance along ray k, at
    /// `ray_angles_deg[k]` from the heading (counter-clockwise), as a fraction of `ray_range`.
    fn scene(&self) -> Option<serde_json::Value> {
        Some(serde_json::json!({
            "kind": "track",
            "left": self.track.left,
            "right": self.track.right,
            "ray_angles_deg": self.config.ray_angles_deg,
            "ray_range": self.config.ray_range,
            "state": ["x", "y", "heading", "speed"],
        }))
    }

    /// `[x, y, heading, speed]` of the car.
    fn simulator_state(&self) -> Vec<f32> {
        vec![
            self.x as f32,
            self.y as f32,
            self.heading as f32,
            self.speed as f32,
        ]
    }

    fn restore(&mut self, state: &[f32]) -> Result<(), StateError> {
        super::finite_state(state, "track", "x, y, heading, speed", 4)?;
        self.x = f64::from(state[0]);
        self.y = f64::from(state[1]);
        self.heading = f64::from(state[2]);
        self.speed = f64::from(state[3]);
        // No hint survives a restore: search the whole centre line.
        self.proj = self.track.project([self.x, self.y], 0, self.track.len());
        Ok(())
    }

    fn expert_would_intervene(&self) -> bool {
        self.proj.cross.abs() > self.config.intervene_fraction * self.track.half_width
            || self.heading_error().abs() > self.config.intervene_heading
    }

    fn report(&self) -> EpisodeReport {
        EpisodeReport {
            steps: self.steps,
            total_return: self.total_return,
            falls: self.falls,
            laps: self.progress / self.track.length(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// Drives one episode with `policy`; returns the report and every observation.
    fn drive(
        env: &mut TrackEnv,
        episode_seed: u64,
        policy: impl Fn(&TrackEnv) -> Action,
    ) -> (EpisodeReport, Vec<Vec<f32>>) {
        let mut obs = vec![env.reset(episode_seed)];
        loop {
            let action = policy(env);
            let t = env.step(&action);
            obs.push(t.observation);
            if t.done {
                return (env.report(), obs);
            }
        }
    }

    #[test]
    fn same_seed_same_track_and_trajectory_different_seed_differs() {
        let a = TrackEnv::new(5, None);
        let b = TrackEnv::new(5, None);
        let c = TrackEnv::new(6, None);
        assert_eq!(a.track(), b.track());
        assert_ne!(a.track().centre, c.track().centre);
        assert!((a.track().length() - c.track().length()).abs() > 1e-6);

        let expert = |e: &TrackEnv| e.expert_action();
        let (mut a, mut b) = (a, b);
        let (ra, oa) = drive(&mut a, 3, expert);
        let (rb, ob) = drive(&mut b, 3, expert);
        assert_eq!(ra, rb);
        assert_eq!(oa, ob);
        let (rc, oc) = drive(&mut a, 4, expert);
        assert_ne!(oa, oc);
        assert_ne!(ra, rc);
    }

    #[test]
    fn track_is_a_valid_loop() {
        for seed in 0..20 {
            let env = TrackEnv::new(seed, None);
            let t = env.track();
            assert!(t.len() >= 300);
            let sharpest = t.curvature.iter().fold(0.0f64, |m, k| m.max(k.abs()));
            assert!(sharpest * 2.0 * t.half_width <= 1.0, "seed {seed}");
            let c = env.config();
            assert!(sharpest * 1.5 * c.wheelbase / c.max_steer_angle.tan() <= 1.0);
            // Curvature varies: the sharpest bend is much tighter than the mean radius.
            assert!(sharpest > 1.5 / env.config().mean_radius, "seed {seed}");
            // The loop closes: total turning is one full turn to the left.
            let n = t.len();
            let seg = |i: usize| t.cum_s[i + 1] - t.cum_s[i];
            let total: f64 = (0..n)
                .map(|i| t.curvature[i] * 0.5 * (seg(i) + seg((i + n - 1) % n)))
                .sum();
            assert!((total - 2.0 * PI).abs() < 1e-6, "seed {seed}: {total}");
        }
    }

    #[test]
    fn expert_drives_a_lap_without_falls() {
        for seed in [0, 1, 7] {
            let mut env = TrackEnv::new(seed, None);
            for episode in 0..5 {
                let (report, _) = drive(&mut env, episode, |e| e.expert_action());
                assert_eq!(report.falls, 0, "seed {seed} episode {episode}: {report:?}");
                assert!(
                    report.laps >= 1.0,
                    "seed {seed} episode {episode}: {report:?}"
                );
                assert!(
                    report.laps <= 2.5,
                    "seed {seed} episode {episode}: {report:?}"
                );
                assert_eq!(report.steps, env.horizon());
            }
        }
    }

    #[test]
    fn straight_driving_falls_and_is_rescued() {
        let mut env = TrackEnv::new(2, Some(300));
        env.reset(0);
        let straight = Action::Continuous(vec![0.0, 1.0]);
        let mut first_fall = None;
        for step in 0..300 {
            let before = env.report().falls;
            let t = env.step(&straight);
            assert_eq!(t.observation.len(), env.observation_dim());
            assert!(t.observation.iter().all(|v| v.is_finite()));
            if env.report().falls > before {
                first_fall.get_or_insert(step);
                // Rescued: on the centre line, facing along the track, slowed down.
                assert!(env.projection().cross.abs() < 1e-6);
                assert!(env.heading_error().abs() < 1e-6);
                assert!(t.reward < 0.0, "fall penalty: {}", t.reward);
            }
            assert!(env.projection().cross.abs() <= env.track().half_width);
        }
        let report = env.report();
        assert!(first_fall.is_some(), "{report:?}");
        assert!(report.falls >= 2, "{report:?}");
        assert!(report.falls_per_lap() > 1.0, "{report:?}");
    }

    #[test]
    fn observations_have_the_right_size_and_range() {
        let mut env = TrackEnv::new(9, Some(200));
        let obs = env.reset(1);
        assert_eq!(obs.len(), env.observation_dim());
        let (_, all) = drive(&mut env, 1, |e| e.expert_action());
        for o in all {
            assert_eq!(o.len(), env.observation_dim());
            assert!(o.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
        }
    }

    #[test]
    fn expert_actions_are_in_the_space_and_intervention_triggers_off_centre() {
        let mut env = TrackEnv::new(4, None);
        env.reset(0);
        let space = env.action_space();
        assert!(space.check(&env.expert_action()).is_ok());
        assert!(!env.expert_would_intervene());
        let s = env.projection().s;
        env.place(s, 0.9 * env.track().half_width, 0.0, 5.0);
        assert!(env.expert_would_intervene());
        env.place(s, 0.0, 1.0, 5.0);
        assert!(env.expert_would_intervene());
        assert!(space.check(&env.expert_action()).is_ok());
    }
}
