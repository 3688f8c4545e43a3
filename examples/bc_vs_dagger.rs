//! Behaviour cloning against DAgger on the built-in race track, in process (no server).
//!
//! Why: the track is meant to show compounding errors. BC (β = 1 every iteration: data only
//! from the expert's own rollouts) should stay clearly worse than the expert, while DAgger
//! (β₁ = 1, then βᵢ = 0: roll out the current learner, label every visited state with the
//! expert, aggregate, refit) should end near the expert. Both get the same number of labels
//! per iteration and the same learner: ridge regression on features φ(obs),
//! `W = (ΦᵀΦ + λI)⁻¹ ΦᵀY`, action = clip(W φ(x)).
//!
//! Run: `cargo run --release --example bc_vs_dagger [key=value ...]`, keys as in
//! [`Params`] (e.g. `features=200 sigma=0.5 lambda=1 episodes=3 horizon=400`).

use apprentice::domain::space::{Action, ActionSpace};
use apprentice::envs::track::{TrackConfig, TrackEnv};
use apprentice::envs::Env;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::time::Instant;

/// Everything the experiment varies, with the tuned defaults.
#[derive(Debug, Clone)]
struct Params {
    /// Seed of the track's shape (fixed across runs).
    track_seed: u64,
    /// Run seeds: each seeds the episode starts and the random features.
    runs: Vec<u64>,
    /// DAgger / BC iterations.
    iterations: usize,
    /// Episodes of `horizon` steps labelled per iteration (the label quota).
    episodes: usize,
    /// Steps per episode.
    horizon: u32,
    /// Evaluation episodes per learner (β = 0, fixed seeds).
    eval_episodes: usize,
    /// Random Fourier features D (0 = identity with bias only).
    features: usize,
    /// RFF bandwidth σ: ωₖ ~ N(0, I/σ²).
    sigma: f64,
    /// Ridge penalty λ.
    lambda: f64,
    /// Print a trace of each run's final learners on the first evaluation episode.
    trace: bool,
    /// The track's configuration (defaults unless overridden on the command line).
    track: TrackConfig,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            track_seed: 1,
            runs: vec![0, 1, 2],
            iterations: 10,
            episodes: 3,
            horizon: 450,
            eval_episodes: 3,
            features: 0,
            sigma: 0.5,
            lambda: 0.01,
            track: TrackConfig::default(),
            trace: false,
        }
    }
}

impl Params {
    fn parse(args: impl Iterator<Item = String>) -> Result<Self, String> {
        let mut p = Params::default();
        for arg in args {
            let (key, value) = arg
                .split_once('=')
                .ok_or_else(|| format!("expected key=value, got {arg:?}"))?;
            let bad = |e: &dyn std::fmt::Display| format!("{key}: {e}");
            match key {
                "track_seed" => p.track_seed = value.parse().map_err(|e| bad(&e))?,
                "runs" => {
                    let n: u64 = value.parse().map_err(|e| bad(&e))?;
                    p.runs = (0..n).collect();
                }
                "iterations" => p.iterations = value.parse().map_err(|e| bad(&e))?,
                "episodes" => p.episodes = value.parse().map_err(|e| bad(&e))?,
                "horizon" => p.horizon = value.parse().map_err(|e| bad(&e))?,
                "eval_episodes" => p.eval_episodes = value.parse().map_err(|e| bad(&e))?,
                "features" => p.features = value.parse().map_err(|e| bad(&e))?,
                "sigma" => p.sigma = value.parse().map_err(|e| bad(&e))?,
                "lambda" => p.lambda = value.parse().map_err(|e| bad(&e))?,
                "trace" => p.trace = value == "1",
                "half_width" => p.track.half_width = value.parse().map_err(|e| bad(&e))?,
                "min_speed" => p.track.min_speed = value.parse().map_err(|e| bad(&e))?,
                "max_speed" => p.track.max_speed = value.parse().map_err(|e| bad(&e))?,
                "lateral_accel" => p.track.lateral_accel = value.parse().map_err(|e| bad(&e))?,
                "wobble" => p.track.radius_wobble = value.parse().map_err(|e| bad(&e))?,
                "radius" => p.track.mean_radius = value.parse().map_err(|e| bad(&e))?,
                "harmonics" => p.track.max_harmonic = value.parse().map_err(|e| bad(&e))?,
                "ray_range" => p.track.ray_range = value.parse().map_err(|e| bad(&e))?,
                "look0" => p.track.lookahead_base = value.parse().map_err(|e| bad(&e))?,
                "lookv" => p.track.lookahead_per_speed = value.parse().map_err(|e| bad(&e))?,
                "start_offset" => p.track.start_offset = value.parse().map_err(|e| bad(&e))?,
                "start_heading" => p.track.start_heading = value.parse().map_err(|e| bad(&e))?,
                "max_steer" => p.track.max_steer_angle = value.parse().map_err(|e| bad(&e))?,
                "rays" => {
                    p.track.ray_angles_deg = value
                        .split(',')
                        .map(|v| v.parse::<f64>().map_err(|e| bad(&e)))
                        .collect::<Result<_, _>>()?;
                }
                _ => return Err(format!("unknown key {key:?}")),
            }
        }
        Ok(p)
    }
}

/// φ(x) = [x₁..xₙ, 1, √(2/D)·cos(ωₖ·x + bₖ) for k = 1..D].
struct Features {
    omega: Vec<Vec<f64>>,
    phase: Vec<f64>,
}

impl Features {
    fn new(input_dim: usize, d: usize, sigma: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::new(0.0, 1.0 / sigma).expect("σ > 0");
        let omega = (0..d)
            .map(|_| (0..input_dim).map(|_| normal.sample(&mut rng)).collect())
            .collect();
        let phase = (0..d)
            .map(|_| rng.gen_range(0.0..2.0 * std::f64::consts::PI))
            .collect();
        Features { omega, phase }
    }

    fn dim(&self, input_dim: usize) -> usize {
        input_dim + 1 + self.omega.len()
    }

    fn map(&self, x: &[f32]) -> Vec<f64> {
        let mut phi: Vec<f64> = x.iter().map(|&v| f64::from(v)).collect();
        phi.push(1.0);
        let scale = (2.0 / self.omega.len().max(1) as f64).sqrt();
        for (w, b) in self.omega.iter().zip(&self.phase) {
            let dot: f64 = w.iter().zip(x).map(|(wi, &xi)| wi * f64::from(xi)).sum();
            phi.push(scale * (dot + b).cos());
        }
        phi
    }
}

/// Ridge regression kept as sufficient statistics ΦᵀΦ and ΦᵀY, so aggregating data is adding.
struct Ridge {
    p: usize,
    outputs: usize,
    gram: Vec<f64>,
    cross: Vec<f64>,
    /// Weights, `outputs × p`, row-major.
    weights: Vec<f64>,
}

impl Ridge {
    fn new(p: usize, outputs: usize) -> Self {
        Ridge {
            p,
            outputs,
            gram: vec![0.0; p * p],
            cross: vec![0.0; p * outputs],
            weights: vec![0.0; p * outputs],
        }
    }

    fn add(&mut self, phi: &[f64], y: &[f64]) {
        let p = self.p;
        for (i, &pi) in phi.iter().enumerate() {
            // Lower triangle only: ΦᵀΦ is symmetric and Cholesky reads j ≤ i.
            let row = &mut self.gram[i * p..i * p + i + 1];
            for (g, &pj) in row.iter_mut().zip(&phi[..=i]) {
                *g += pi * pj;
            }
            for (k, yk) in y.iter().enumerate() {
                self.cross[i * self.outputs + k] += pi * yk;
            }
        }
    }

    /// Solves (ΦᵀΦ + λI) W = ΦᵀY by Cholesky, A = LLᵀ.
    fn fit(&mut self, lambda: f64) {
        let p = self.p;
        let mut l = vec![0.0; p * p];
        for i in 0..p {
            for j in 0..=i {
                let mut sum = self.gram[i * p + j] + if i == j { lambda } else { 0.0 };
                for k in 0..j {
                    sum -= l[i * p + k] * l[j * p + k];
                }
                if i == j {
                    l[i * p + i] = sum.max(1e-12).sqrt();
                } else {
                    l[i * p + j] = sum / l[j * p + j];
                }
            }
        }
        for k in 0..self.outputs {
            let mut z = vec![0.0; p];
            for i in 0..p {
                let mut sum = self.cross[i * self.outputs + k];
                for j in 0..i {
                    sum -= l[i * p + j] * z[j];
                }
                z[i] = sum / l[i * p + i];
            }
            for i in (0..p).rev() {
                let mut sum = z[i];
                for j in i + 1..p {
                    sum -= l[j * p + i] * self.weights[k * p + j];
                }
                self.weights[k * p + i] = sum / l[i * p + i];
            }
        }
    }

    fn predict(&self, phi: &[f64]) -> Vec<f64> {
        (0..self.outputs)
            .map(|k| {
                self.weights[k * self.p..(k + 1) * self.p]
                    .iter()
                    .zip(phi)
                    .map(|(w, x)| w * x)
                    .sum()
            })
            .collect()
    }
}

/// A fitted learner: features then ridge, clipped into the action space.
struct Learner {
    features: Features,
    ridge: Ridge,
    space: ActionSpace,
}

impl Learner {
    fn act(&self, obs: &[f32]) -> Action {
        let mut a: Vec<f32> = self
            .ridge
            .predict(&self.features.map(obs))
            .into_iter()
            .map(|v| v as f32)
            .collect();
        self.space.clip(&mut a);
        Action::Continuous(a)
    }

    fn label(&mut self, obs: &[f32], expert: &Action) {
        if let Action::Continuous(y) = expert {
            let y: Vec<f64> = y.iter().map(|&v| f64::from(v)).collect();
            let phi = self.features.map(obs);
            self.ridge.add(&phi, &y);
        }
    }
}

/// Rolls out one episode; `use_learner` picks who drives (β = 0 or 1). Every visited state is
/// labelled by the expert into `learner` when `collect` is set.
fn rollout(
    env: &mut TrackEnv,
    learner: &mut Learner,
    episode_seed: u64,
    use_learner: bool,
    collect: bool,
) -> apprentice::envs::EpisodeReport {
    let mut obs = env.reset(episode_seed);
    loop {
        let expert = env.expert_action();
        let action = if use_learner {
            learner.act(&obs)
        } else {
            expert.clone()
        };
        if collect {
            learner.label(&obs, &expert);
        }
        let t = env.step(&action);
        obs = t.observation;
        if t.done {
            return env.report();
        }
    }
}

/// Mean falls per lap and mean laps of `episodes` evaluation episodes.
fn evaluate(
    env: &mut TrackEnv,
    learner: &mut Learner,
    seeds: &[u64],
    use_learner: bool,
) -> (f64, f64) {
    let mut fpl = 0.0;
    let mut laps = 0.0;
    for &s in seeds {
        let r = rollout(env, learner, s, use_learner, false);
        fpl += r.falls_per_lap();
        laps += r.laps;
    }
    (fpl / seeds.len() as f64, laps / seeds.len() as f64)
}

/// Prints every 10th step of a learner-driven episode: privileged pose and both actions.
fn trace(env: &mut TrackEnv, learner: &Learner, seed: u64, label: &str) {
    let mut obs = env.reset(seed);
    for step in 0..env.horizon() {
        let a = learner.act(&obs);
        let e = env.expert_action();
        if step % 10 == 0 {
            let pr = env.projection();
            let (_, _, _, v) = env.pose();
            println!(
                "{label} t={step:>3} s={:>6.1} cross={:>5.2} head={:>5.2} v={:>5.2} learner={:?} expert={:?} falls={}",
                pr.s, pr.cross, env.heading_error(), v, a, e, env.report().falls
            );
        }
        obs = env.step(&a).observation;
    }
}

/// One run of one algorithm: per iteration (falls per lap, laps) of the fitted learner.
fn run(p: &Params, run_seed: u64, dagger: bool) -> Vec<(f64, f64)> {
    let mut env = TrackEnv::with_config(p.track_seed, Some(p.horizon), p.track.clone());
    let dim = env.observation_dim();
    let features = Features::new(dim, p.features, p.sigma, 1000 + run_seed);
    let pdim = features.dim(dim);
    let mut learner = Learner {
        features,
        ridge: Ridge::new(pdim, 2),
        space: env.action_space(),
    };
    let eval_seeds: Vec<u64> = (0..p.eval_episodes as u64)
        .map(|k| 1_000_000 + 100 * run_seed + k)
        .collect();
    let mut out = Vec::new();
    for it in 0..p.iterations {
        let use_learner = dagger && it > 0;
        for e in 0..p.episodes {
            let seed = 10_000 * (run_seed + 1) + 100 * it as u64 + e as u64;
            rollout(&mut env, &mut learner, seed, use_learner, true);
        }
        learner.ridge.fit(p.lambda);
        out.push(evaluate(&mut env, &mut learner, &eval_seeds, true));
    }
    if p.trace {
        trace(
            &mut env,
            &learner,
            eval_seeds[0],
            if dagger { "DAgger" } else { "BC" },
        );
    }
    out
}

fn main() {
    let p = match Params::parse(std::env::args().skip(1)) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let start = Instant::now();
    println!("{p:?}");
    let mut expert = (0.0, 0.0);
    let mut bc = vec![(0.0, 0.0); p.iterations];
    let mut dg = vec![(0.0, 0.0); p.iterations];
    let n = p.runs.len() as f64;
    for &r in &p.runs {
        let mut env = TrackEnv::with_config(p.track_seed, Some(p.horizon), p.track.clone());
        let mut dummy = Learner {
            features: Features::new(env.observation_dim(), 0, 1.0, 0),
            ridge: Ridge::new(env.observation_dim() + 1, 2),
            space: env.action_space(),
        };
        let seeds: Vec<u64> = (0..p.eval_episodes as u64)
            .map(|k| 1_000_000 + 100 * r + k)
            .collect();
        let e = evaluate(&mut env, &mut dummy, &seeds, false);
        expert.0 += e.0 / n;
        expert.1 += e.1 / n;
        let b = run(&p, r, false);
        let d = run(&p, r, true);
        println!(
            "run {r}: expert {:.2} f/lap {:.2} laps | BC final {:.2} f/lap {:.2} laps | DAgger final {:.2} f/lap {:.2} laps",
            e.0,
            e.1,
            b[p.iterations - 1].0,
            b[p.iterations - 1].1,
            d[p.iterations - 1].0,
            d[p.iterations - 1].1
        );
        for i in 0..p.iterations {
            bc[i].0 += b[i].0 / n;
            bc[i].1 += b[i].1 / n;
            dg[i].0 += d[i].0 / n;
            dg[i].1 += d[i].1 / n;
        }
    }
    println!(
        "expert: {:.2} falls/lap, {:.2} laps per episode",
        expert.0, expert.1
    );
    println!("iter | BC falls/lap | BC laps | DAgger falls/lap | DAgger laps");
    for i in 0..p.iterations {
        println!(
            "{:>4} | {:>12.2} | {:>7.2} | {:>16.2} | {:>11.2}",
            i + 1,
            bc[i].0,
            bc[i].1,
            dg[i].0,
            dg[i].1
        );
    }
    println!("elapsed {:.1} s", start.elapsed().as_secs_f64());
}
