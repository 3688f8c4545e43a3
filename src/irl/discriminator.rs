//! The MLP discriminator of FILTER and GUITAR's practical implementations: a two-hidden-layer
//! ReLU network f(s) trained to minimise the moment-matching loss
//!
//!   E_{s∼ρ_E}[f(s)] − E_{s∼d^π}[f(s)] + λ E_{ŝ}[(‖∇_s f(ŝ)‖ − c)²]
//!
//! with a gradient penalty on interpolates ŝ = ε s_E + (1 − ε) s_π, ε ∼ U(0, 1) (Gulrajani et
//! al. 2017), as the public FILTER/HyPE code does: λ = 10, c = 0.4, Adam with a learning rate
//! decayed linearly over the outer iterations. The learner's reward is r(s) = −f(s).
//!
//! The penalty's parameter gradient needs the derivative of ∇_s f: with u₂ = m₂ ⊙ w₃,
//! v₁ = W₂ᵀ u₂, u₁ = m₁ ⊙ v₁ and g = ∇_s f = W₁ᵀ u₁ (m the ReLU masks, constant almost
//! everywhere), e = ∂P/∂g = 2(‖g‖ − c) g/‖g‖ gives ∂P/∂W₁ = u₁ eᵀ, ∂P/∂v₁ = m₁ ⊙ W₁e,
//! ∂P/∂W₂ = u₂ (∂P/∂v₁)ᵀ and ∂P/∂w₃ = m₂ ⊙ W₂ ∂P/∂v₁; the biases get none.

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::learn::adam::{Adam, AdamConfig, NnError};

/// Settings of the MLP discriminator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MlpDiscriminatorConfig {
    pub hidden: usize,
    /// λ.
    pub penalty_weight: f32,
    /// c.
    pub target_gradient_norm: f32,
    /// The first outer iteration's learning rate; it decays linearly to 1/iterations of it.
    pub learning_rate: f32,
    /// Adam steps per outer iteration, each on `batch` expert and `batch` learner states.
    pub steps: u32,
    pub batch: usize,
}

impl Default for MlpDiscriminatorConfig {
    fn default() -> Self {
        MlpDiscriminatorConfig {
            hidden: 64,
            penalty_weight: 10.0,
            target_gradient_norm: 0.4,
            learning_rate: 8e-4,
            steps: 200,
            batch: 64,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpDiscriminator {
    pub config: MlpDiscriminatorConfig,
    w1: DMatrix<f32>,
    b1: DVector<f32>,
    w2: DMatrix<f32>,
    b2: DVector<f32>,
    w3: DVector<f32>,
    b3: f32,
    adam: Adam,
}

/// What one outer iteration's training measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MlpReport {
    /// E_E[f] and E_π[f] after training.
    pub expert_mean: f64,
    pub learner_mean: f64,
    /// The mean gradient penalty of the last step.
    pub penalty: f64,
    /// The learning rate of this outer iteration.
    pub learning_rate: f64,
}

struct Cache {
    m1: DVector<f32>,
    a1: DVector<f32>,
    m2: DVector<f32>,
    a2: DVector<f32>,
}

fn he(rows: usize, cols: usize, rng: &mut impl Rng) -> DMatrix<f32> {
    let bound = (6.0 / cols as f32).sqrt();
    DMatrix::from_fn(rows, cols, |_, _| rng.random_range(-bound..bound))
}

impl MlpDiscriminator {
    pub fn new(input: usize, config: MlpDiscriminatorConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let h = config.hidden.max(1);
        let w1 = he(h, input, &mut rng);
        let w2 = he(h, h, &mut rng);
        let w3 = DVector::from_fn(h, |_, _| rng.random_range(-0.1..0.1));
        let sizes = [h * input, h, h * h, h, h, 1];
        MlpDiscriminator {
            config,
            w1,
            b1: DVector::zeros(h),
            w2,
            b2: DVector::zeros(h),
            w3,
            b3: 0.0,
            adam: Adam::new(AdamConfig::default(), &sizes),
        }
    }

    pub fn parameters(&self) -> usize {
        self.w1.len() + self.b1.len() + self.w2.len() + self.b2.len() + self.w3.len() + 1
    }

    pub fn input_dim(&self) -> usize {
        self.w1.ncols()
    }

    fn forward_cached(&self, x: &DVector<f32>) -> (f32, Cache) {
        let z1 = &self.w1 * x + &self.b1;
        let m1 = z1.map(|v| f32::from(u8::from(v > 0.0)));
        let a1 = z1.component_mul(&m1);
        let z2 = &self.w2 * &a1 + &self.b2;
        let m2 = z2.map(|v| f32::from(u8::from(v > 0.0)));
        let a2 = z2.component_mul(&m2);
        (self.w3.dot(&a2) + self.b3, Cache { m1, a1, m2, a2 })
    }

    /// f(s); `None` for an observation of the wrong length.
    pub fn value(&self, observation: &[f32]) -> Option<f32> {
        (observation.len() == self.input_dim()).then(|| {
            self.forward_cached(&DVector::from_column_slice(observation))
                .0
        })
    }

    /// ∇_s f at x.
    pub fn input_gradient(&self, x: &[f32]) -> DVector<f32> {
        let (_, c) = self.forward_cached(&DVector::from_column_slice(x));
        let u2 = c.m2.component_mul(&self.w3);
        let u1 = c.m1.component_mul(&(self.w2.transpose() * u2));
        self.w1.transpose() * u1
    }

    /// The minibatch loss mean f(s_E) − mean f(s_π) + λ mean (‖∇f(ŝ)‖ − c)², with
    /// ŝ = ε s_E + (1 − ε) s_π for each (s_E, s_π, ε) of `batch`; returns the loss, the mean
    /// penalty, and the gradients of W₁, b₁, W₂, b₂, w₃, b₃ (column-major, as stored).
    pub fn loss_and_gradients(&self, batch: &[(&[f32], &[f32], f32)]) -> (f64, f64, Vec<Vec<f32>>) {
        let (lambda, c) = (self.config.penalty_weight, self.config.target_gradient_norm);
        let b = batch.len().max(1) as f32;
        let mut gw1 = DMatrix::zeros(self.w1.nrows(), self.w1.ncols());
        let mut gb1 = DVector::zeros(self.b1.len());
        let mut gw2 = DMatrix::zeros(self.w2.nrows(), self.w2.ncols());
        let mut gb2 = DVector::zeros(self.b2.len());
        let mut gw3 = DVector::zeros(self.w3.len());
        let mut gb3 = 0.0f32;
        let (mut loss, mut penalty) = (0.0f64, 0.0f64);
        for &(expert, learner, eps) in batch {
            let e = DVector::from_column_slice(expert);
            let l = DVector::from_column_slice(learner);
            // The moment-matching term: +f on expert states, −f on learner states.
            for (x, sign) in [(&e, 1.0f32 / b), (&l, -1.0f32 / b)] {
                let (f, cache) = self.forward_cached(x);
                loss += f64::from(sign * f);
                gw3 += &cache.a2 * sign;
                gb3 += sign;
                let d2 = cache.m2.component_mul(&self.w3) * sign;
                gw2 += &d2 * cache.a1.transpose();
                gb2 += &d2;
                let d1 = cache.m1.component_mul(&(self.w2.transpose() * &d2));
                gw1 += &d1 * x.transpose();
                gb1 += &d1;
            }
            // The gradient penalty on the interpolate.
            let x = &e * eps + &l * (1.0 - eps);
            let (_, cache) = self.forward_cached(&x);
            let u2 = cache.m2.component_mul(&self.w3);
            let v1 = self.w2.transpose() * &u2;
            let u1 = cache.m1.component_mul(&v1);
            let g = self.w1.transpose() * &u1;
            let norm = g.norm();
            let p = f64::from((norm - c).powi(2)) / f64::from(b);
            penalty += p;
            loss += f64::from(lambda) * p;
            if norm > 1e-12 {
                let scale = lambda * 2.0 * (norm - c) / norm / b;
                let de = &g * scale;
                gw1 += &u1 * de.transpose();
                let dv1 = cache.m1.component_mul(&(&self.w1 * &de));
                gw2 += &u2 * dv1.transpose();
                gw3 += cache.m2.component_mul(&(&self.w2 * &dv1));
            }
        }
        let grads = vec![
            gw1.as_slice().to_vec(),
            gb1.as_slice().to_vec(),
            gw2.as_slice().to_vec(),
            gb2.as_slice().to_vec(),
            gw3.as_slice().to_vec(),
            vec![gb3],
        ];
        (loss, penalty, grads)
    }

    /// One outer iteration of training on expert and learner states; `iteration` of
    /// `iterations` sets the linearly decayed learning rate.
    pub fn train(
        &mut self,
        expert: &[Vec<f32>],
        learner: &[Vec<f32>],
        iteration: u32,
        iterations: u32,
        seed: u64,
    ) -> Result<MlpReport, NnError> {
        if expert.is_empty() || learner.is_empty() {
            return Err(NnError::Empty("expert or learner states"));
        }
        let n = iterations.max(1) as f32;
        let lr = self.config.learning_rate * (1.0 - (iteration.saturating_sub(1)) as f32 / n);
        self.adam.set_config(AdamConfig {
            learning_rate: lr.max(self.config.learning_rate / n),
            ..AdamConfig::default()
        });
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut penalty_mean = 0.0;
        for _ in 0..self.config.steps {
            let b = self.config.batch.max(1);
            let batch: Vec<(&[f32], &[f32], f32)> = (0..b)
                .map(|_| {
                    (
                        expert[rng.random_range(0..expert.len())].as_slice(),
                        learner[rng.random_range(0..learner.len())].as_slice(),
                        rng.random::<f32>(),
                    )
                })
                .collect();
            let (_, penalty, grads) = self.loss_and_gradients(&batch);
            penalty_mean = penalty;
            let views: Vec<&[f32]> = grads.iter().map(Vec::as_slice).collect();
            let mut b3 = [self.b3];
            {
                let mut params: [&mut [f32]; 6] = [
                    self.w1.as_mut_slice(),
                    self.b1.as_mut_slice(),
                    self.w2.as_mut_slice(),
                    self.b2.as_mut_slice(),
                    self.w3.as_mut_slice(),
                    &mut b3,
                ];
                self.adam.step(&mut params, &views)?;
            }
            self.b3 = b3[0];
        }
        let mean = |states: &[Vec<f32>]| {
            states
                .iter()
                .filter_map(|s| self.value(s))
                .map(f64::from)
                .sum::<f64>()
                / states.len() as f64
        };
        Ok(MlpReport {
            expert_mean: mean(expert),
            learner_mean: mean(learner),
            penalty: penalty_mean,
            learning_rate: f64::from(self.adam.config().learning_rate),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_input_gradient_matches_finite_differences() {
        let d = MlpDiscriminator::new(3, MlpDiscriminatorConfig::default(), 5);
        let x = [0.3f32, -0.2, 0.7];
        let g = d.input_gradient(&x);
        for j in 0..3 {
            let h = 1e-3f32;
            let (mut up, mut down) = (x, x);
            up[j] += h;
            down[j] -= h;
            let numeric = (d.value(&up).expect("len") - d.value(&down).expect("len")) / (2.0 * h);
            assert!(
                (numeric - g[j]).abs() < 1e-3,
                "dim {j}: {numeric} vs {}",
                g[j]
            );
        }
    }

    #[test]
    fn the_loss_gradient_penalty_included_matches_finite_differences() {
        let config = MlpDiscriminatorConfig {
            hidden: 6,
            ..MlpDiscriminatorConfig::default()
        };
        let d = MlpDiscriminator::new(3, config, 9);
        let (e1, l1, e2, l2) = (
            [0.5f32, -0.3, 0.8],
            [-0.6f32, 0.2, 0.1],
            [0.9f32, 0.4, -0.2],
            [0.1f32, -0.7, 0.3],
        );
        let batch = [(&e1[..], &l1[..], 0.3f32), (&e2[..], &l2[..], 0.7f32)];
        let (_, _, grads) = d.loss_and_gradients(&batch);
        let loss_with = |f: &dyn Fn(&mut MlpDiscriminator)| {
            let mut probe = d.clone();
            f(&mut probe);
            probe.loss_and_gradients(&batch).0
        };
        let h = 1e-3f32;
        // Every entry of W₁, W₂ and w₃ (the penalty reaches these) and of b₁.
        let checks: [(usize, usize); 4] = [
            (0, d.w1.len()),
            (1, d.b1.len()),
            (2, d.w2.len()),
            (4, d.w3.len()),
        ];
        for (tensor, len) in checks {
            for (k, &analytic) in grads[tensor].iter().enumerate().take(len) {
                let nudge = |probe: &mut MlpDiscriminator, by: f32| match tensor {
                    0 => probe.w1.as_mut_slice()[k] += by,
                    1 => probe.b1.as_mut_slice()[k] += by,
                    2 => probe.w2.as_mut_slice()[k] += by,
                    _ => probe.w3.as_mut_slice()[k] += by,
                };
                let up = loss_with(&|p| nudge(p, h));
                let down = loss_with(&|p| nudge(p, -h));
                let numeric = (up - down) / (2.0 * f64::from(h));
                let analytic = f64::from(analytic);
                assert!(
                    (numeric - analytic).abs() < 2e-2 * (1.0 + analytic.abs()),
                    "tensor {tensor}[{k}]: {numeric} vs {analytic}"
                );
            }
        }
    }

    #[test]
    fn training_separates_expert_from_learner_states_with_a_bounded_slope() {
        // Expert states near +1, learner states near −1 in the first coordinate.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut draw = |centre: f32| -> Vec<Vec<f32>> {
            (0..200)
                .map(|_| {
                    vec![
                        centre + rng.random_range(-0.2..0.2),
                        rng.random_range(-1.0..1.0),
                    ]
                })
                .collect()
        };
        let (expert, learner) = (draw(1.0), draw(-1.0));
        let mut d = MlpDiscriminator::new(2, MlpDiscriminatorConfig::default(), 3);
        let report = d.train(&expert, &learner, 1, 10, 4).expect("trains");
        // f is low on the expert (the reward −f high there) ...
        assert!(report.expert_mean < report.learner_mean - 0.3, "{report:?}");
        // ... but the penalty keeps its slope near c = 0.4: the gap over a distance of 2 is
        // about 0.8, not unbounded.
        assert!(report.learner_mean - report.expert_mean < 1.6, "{report:?}");
        let slope = d.input_gradient(&[0.0, 0.0]).norm();
        assert!((0.1..1.0).contains(&slope), "slope {slope}");
        // The second outer iteration steps with a smaller learning rate.
        let later = d.train(&expert, &learner, 5, 10, 5).expect("trains");
        assert!(later.learning_rate < report.learning_rate);
    }
}
