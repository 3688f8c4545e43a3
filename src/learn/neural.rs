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
use super::cnn::{Cnn, CnnTrainer, Images, Workspace};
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
    /// The CNN's Adam state, and the buffers its minibatches reuse.
    Cnn(CnnTrainer, Box<Workspace>),
}

impl Net {
    pub fn trainer(&self, config: AdamConfig) -> NetTrainer {
        match self {
            Net::Mlp(m) => NetTrainer::Mlp(MlpTrainer::new(m, config)),
            Net::Cnn(c) => NetTrainer::Cnn(CnnTrainer::new(c, config), Box::default()),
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
        x: Batch,
        targets: Targets,
        threads: usize,
    ) -> Result<f32, NnError> {
        match (self, net, x) {
            (NetTrainer::Mlp(t), Net::Mlp(m), Batch::Matrix(x)) => t.train_batch(m, &x, targets),
            (NetTrainer::Cnn(t, workspace), Net::Cnn(c), Batch::Images(images)) => {
                t.train_images_in(c, images, targets, workspace, threads)
            }
            _ => Err(NnError::InvalidConfig(
                "the trainer was built for another kind of network".into(),
            )),
        }
    }
}

/// A minibatch as its network reads it.
enum Batch<'a> {
    Matrix(DMatrix<f32>),
    Images(Images<'a>),
}

/// One page of the fit's data, decoded.
pub struct Page {
    /// The observations, `dim` values each.
    pub x: PageInputs,
    /// Continuous targets (rows × outputs) or class labels.
    pub targets: PageTargets,
}

/// A page's observations, one after another.
pub enum PageInputs {
    /// f32 values, `dim` per observation.
    Values { values: Vec<f32>, dim: usize },
    /// Observations sent as bytes (pixels), `dim` per observation, each read as b/255 only
    /// when its minibatch is built.
    Bytes { bytes: Vec<u8>, dim: usize },
}

impl PageInputs {
    fn dim(&self) -> usize {
        match self {
            PageInputs::Values { dim, .. } | PageInputs::Bytes { dim, .. } => *dim,
        }
    }

    fn len(&self) -> usize {
        match self {
            PageInputs::Values { values, dim } => values.len() / dim.max(&1),
            PageInputs::Bytes { bytes, dim } => bytes.len() / dim.max(&1),
        }
    }

    /// Bytes the observations take in memory.
    pub fn memory(&self) -> usize {
        match self {
            PageInputs::Values { values, .. } => 4 * values.len(),
            PageInputs::Bytes { bytes, .. } => bytes.len(),
        }
    }

    /// The rows `rows` as a batch × dim matrix of values (bytes read as b/255).
    fn matrix(&self, rows: &[usize]) -> DMatrix<f32> {
        let dim = self.dim();
        match self {
            PageInputs::Values { values, .. } => {
                DMatrix::from_fn(rows.len(), dim, |r, c| values[rows[r] * dim + c])
            }
            PageInputs::Bytes { bytes, .. } => DMatrix::from_fn(rows.len(), dim, |r, c| {
                f32::from(bytes[rows[r] * dim + c]) / 255.0
            }),
        }
    }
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
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The buffers a CNN's minibatch is gathered into, kept from batch to batch.
#[derive(Default)]
struct Gathered {
    values: Vec<f32>,
    pixels: Vec<u8>,
    extra: Vec<f32>,
}

impl Gathered {
    /// The rows `rows` of `x` as the CNN's [`Images`]: bytes stay bytes (the image) and the
    /// extra features after the image become values.
    fn images<'a>(&'a mut self, x: &PageInputs, rows: &[usize], image: usize) -> Images<'a> {
        match x {
            PageInputs::Values { values, dim } => {
                self.values.clear();
                for &r in rows {
                    self.values
                        .extend_from_slice(&values[r * dim..(r + 1) * dim]);
                }
                Images::Values(&self.values)
            }
            PageInputs::Bytes { bytes, dim } => {
                self.pixels.clear();
                self.extra.clear();
                for &r in rows {
                    let row = &bytes[r * dim..(r + 1) * dim];
                    self.pixels.extend_from_slice(&row[..image]);
                    self.extra
                        .extend(row[image..].iter().map(|&b| f32::from(b) / 255.0));
                }
                Images::Bytes {
                    pixels: &self.pixels,
                    extra: &self.extra,
                }
            }
        }
    }
}

/// Trains one member on one page: each row counted `copies[i]` times (its bootstrap weight,
/// rounded), in a random order, `batch_size` rows per Adam step, a CNN's convolutions on
/// `threads` threads. Returns the summed loss and the number of minibatches.
#[allow(clippy::too_many_arguments)]
pub fn train_page(
    net: &mut Net,
    trainer: &mut NetTrainer,
    page: &Page,
    copies: &[u32],
    batch_size: usize,
    class_weights: Option<&[f32]>,
    threads: usize,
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
    let image = match net {
        Net::Cnn(c) => Some(c.config().image_len()),
        Net::Mlp(_) => None,
    };
    let mut gathered = Gathered::default();
    for batch in order.chunks(batch_size.max(1)) {
        let x = match image {
            Some(image) => Batch::Images(gathered.images(&page.x, batch, image)),
            None => Batch::Matrix(page.x.matrix(batch)),
        };
        let step_loss = match &page.targets {
            PageTargets::Continuous(y) => {
                let y = DMatrix::from_fn(batch.len(), y.ncols(), |r, c| y[(batch[r], c)]);
                trainer.train_batch(net, x, Targets::Continuous(&y), threads)?
            }
            PageTargets::Classes(labels) => {
                let labels: Vec<u32> = batch.iter().map(|&i| labels[i]).collect();
                let targets = Targets::Classes {
                    labels: &labels,
                    class_weights,
                };
                trainer.train_batch(net, x, targets, threads)?
            }
            PageTargets::MultiClasses { blocks, labels } => {
                let k = blocks.len();
                let labels: Vec<u32> = batch
                    .iter()
                    .flat_map(|&i| labels[i * k..(i + 1) * k].iter().copied())
                    .collect();
                let targets = Targets::MultiClasses {
                    blocks,
                    labels: &labels,
                    class_weights,
                };
                trainer.train_batch(net, x, targets, threads)?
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
            x: PageInputs::Values {
                values: x.transpose().as_slice().to_vec(),
                dim: 2,
            },
            targets: PageTargets::Continuous(y),
        };
        let mut net = Net::Mlp(Mlp::new(2, &[32, 32], 2, 1).expect("sizes"));
        let config = NeuralConfig {
            learning_rate: 3e-3,
            ..NeuralConfig::default()
        };
        let mut trainer = net.trainer(adam_config(&config));
        let copies = vec![1; n];
        let (first, batches) = train_page(
            &mut net,
            &mut trainer,
            &page,
            &copies,
            32,
            None,
            1,
            &mut rng,
        )
        .expect("trains");
        assert_eq!(batches, 16);
        let mut last = first;
        for _ in 0..60 {
            last = train_page(
                &mut net,
                &mut trainer,
                &page,
                &copies,
                32,
                None,
                1,
                &mut rng,
            )
            .expect("trains")
            .0;
        }
        assert!(last < first / 10.0, "loss {first} -> {last}");
        // Zero copies leave a row out: an empty resample trains nothing.
        let none = vec![0; n];
        let (_, batches) = train_page(&mut net, &mut trainer, &page, &none, 32, None, 1, &mut rng)
            .expect("trains");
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
