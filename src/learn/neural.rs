//! The neural learners: an MLP for vector observations and a small CNN for images, trained
//! with Adam on minibatches that stream from the dataset page by page (see `trainer`), so D is
//! never loaded whole.
//!
//! The numeric code is our own ([`super::mlp`], [`super::cnn`], [`super::adam`]) on nalgebra's
//! matrix products: measured against candle 0.11 on this project's 2 × 256 MLP, one epoch of
//! 50,000 samples took 0.45 s against candle's 1.7 s single-threaded (2.9 s on two threads),
//! and it adds 28 s to a cold build instead of about three minutes and 150 crates.

use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::Rng;

use super::adam::{AdamConfig, NnError, Targets};
use super::cnn::{Cnn, CnnTrainer};
use super::mlp::{Mlp, MlpTrainer};
use crate::domain::NeuralConfig;

/// The Adam settings of a run's neural learner.
pub fn adam_config(learner: &NeuralConfig) -> AdamConfig {
    AdamConfig {
        learning_rate: learner.learning_rate,
        ..AdamConfig::default()
    }
}

/// A network being trained.
#[derive(Debug, Clone, PartialEq)]
pub enum Net {
    Mlp(Mlp),
    Cnn(Box<Cnn>),
}

/// A network's Adam state.
pub enum NetTrainer {
    Mlp(MlpTrainer),
    Cnn(CnnTrainer),
}

impl Net {
    pub fn trainer(&self, config: AdamConfig) -> NetTrainer {
        match self {
            Net::Mlp(m) => NetTrainer::Mlp(MlpTrainer::new(m, config)),
            Net::Cnn(c) => NetTrainer::Cnn(CnnTrainer::new(c, config)),
        }
    }

    pub fn forward(&self, x: &[f32]) -> Result<Vec<f32>, NnError> {
        match self {
            Net::Mlp(m) => m.forward(x),
            Net::Cnn(c) => c.forward(x),
        }
    }
}

impl NetTrainer {
    fn train_batch(
        &mut self,
        net: &mut Net,
        x: &DMatrix<f32>,
        targets: Targets,
    ) -> Result<f32, NnError> {
        match (self, net) {
            (NetTrainer::Mlp(t), Net::Mlp(m)) => t.train_batch(m, x, targets),
            (NetTrainer::Cnn(t), Net::Cnn(c)) => t.train_batch(c, x, targets),
            _ => Err(NnError::InvalidConfig(
                "the trainer was built for another kind of network".into(),
            )),
        }
    }
}

/// One page of the fit's data, decoded.
pub struct Page {
    /// Observations, one row per step.
    pub x: DMatrix<f32>,
    /// Continuous targets (rows × outputs) or class labels.
    pub targets: PageTargets,
}

pub enum PageTargets {
    Continuous(DMatrix<f32>),
    Classes(Vec<u32>),
    /// Multi-discrete labels: `blocks[k]` classes in component k, one row of `blocks.len()`
    /// labels per step, row-major.
    MultiClasses {
        blocks: Vec<usize>,
        labels: Vec<u32>,
    },
}

impl Page {
    pub fn len(&self) -> usize {
        self.x.nrows()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Trains one member on one page: each row counted `copies[i]` times (its bootstrap weight,
/// rounded), in a random order, `batch_size` rows per Adam step. Returns the summed loss
/// and the number of minibatches.
pub fn train_page(
    net: &mut Net,
    trainer: &mut NetTrainer,
    page: &Page,
    copies: &[u32],
    batch_size: usize,
    class_weights: Option<&[f32]>,
    rng: &mut impl Rng,
) -> Result<(f64, usize), NnError> {
    let mut order: Vec<usize> = copies
        .iter()
        .enumerate()
        .flat_map(|(i, &c)| std::iter::repeat_n(i, c as usize))
        .collect();
    order.shuffle(rng);
    let mut loss = 0.0;
    let mut batches = 0;
    for batch in order.chunks(batch_size.max(1)) {
        let x = DMatrix::from_fn(batch.len(), page.x.ncols(), |r, c| page.x[(batch[r], c)]);
        let step_loss = match &page.targets {
            PageTargets::Continuous(y) => {
                let y = DMatrix::from_fn(batch.len(), y.ncols(), |r, c| y[(batch[r], c)]);
                trainer.train_batch(net, &x, Targets::Continuous(&y))?
            }
            PageTargets::Classes(labels) => {
                let labels: Vec<u32> = batch.iter().map(|&i| labels[i]).collect();
                trainer.train_batch(
                    net,
                    &x,
                    Targets::Classes {
                        labels: &labels,
                        class_weights,
                    },
                )?
            }
            PageTargets::MultiClasses { blocks, labels } => {
                let k = blocks.len();
                let labels: Vec<u32> = batch
                    .iter()
                    .flat_map(|&i| labels[i * k..(i + 1) * k].iter().copied())
                    .collect();
                trainer.train_batch(
                    net,
                    &x,
                    Targets::MultiClasses {
                        blocks,
                        labels: &labels,
                        class_weights,
                    },
                )?
            }
        };
        loss += f64::from(step_loss);
        batches += 1;
    }
    Ok((loss, batches))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::cnn::CnnConfig;
    use rand::SeedableRng;

    #[test]
    fn pages_train_an_mlp_towards_its_targets() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let n = 512;
        let x = DMatrix::from_fn(n, 2, |_, _| rng.random_range(-1.0f32..1.0));
        // y = [x₀ · x₁, x₀ − x₁]: not linear, so the hidden layer has to work.
        let y = DMatrix::from_fn(n, 2, |r, c| {
            if c == 0 {
                x[(r, 0)] * x[(r, 1)]
            } else {
                x[(r, 0)] - x[(r, 1)]
            }
        });
        let page = Page {
            x,
            targets: PageTargets::Continuous(y),
        };
        let mut net = Net::Mlp(Mlp::new(2, &[32, 32], 2, 1).expect("sizes"));
        let config = NeuralConfig {
            learning_rate: 3e-3,
            ..NeuralConfig::default()
        };
        let mut trainer = net.trainer(adam_config(&config));
        let copies = vec![1; n];
        let (first, batches) =
            train_page(&mut net, &mut trainer, &page, &copies, 32, None, &mut rng).expect("trains");
        assert_eq!(batches, 16);
        let mut last = first;
        for _ in 0..60 {
            last = train_page(&mut net, &mut trainer, &page, &copies, 32, None, &mut rng)
                .expect("trains")
                .0;
        }
        assert!(last < first / 10.0, "loss {first} -> {last}");
        // Zero copies leave a row out: an empty resample trains nothing.
        let none = vec![0; n];
        let (_, batches) =
            train_page(&mut net, &mut trainer, &page, &none, 32, None, &mut rng).expect("trains");
        assert_eq!(batches, 0);
    }

    #[test]
    fn cnn_configs_come_from_the_image_size() {
        let config = NeuralConfig {
            image_height: 48,
            image_width: 48,
            ..NeuralConfig::default()
        };
        let cnn = CnnConfig::for_learner(&config, 48 * 48 + 1).expect("valid");
        assert_eq!((cnn.height, cnn.width, cnn.extra), (48, 48, 1));
        assert_eq!(cnn.image_channels, 1);
        assert!(CnnConfig::for_learner(&config, 100).is_err());
        assert!(NeuralConfig {
            epochs: 0,
            ..NeuralConfig::default()
        }
        .validate()
        .is_err());
    }
}
