//! Linear members refit from stored rows, in memory bounded whatever their number: every
//! algorithm whose learner keeps no statistics between fits (on D), and the BC baselines (on
//! the uploaded datasets, with identity features).
//!
//! - Ridge streams the rows page by page into ΦᵀWΦ and ΦᵀWY, one pair per ensemble member,
//!   and solves; memory is d² per member.
//! - Logistic regression is fit exactly (L-BFGS on the full objective, see
//!   [`fit_logistic`](crate::learn::fit_logistic)) while the N × d feature matrix fits
//!   [`MemoryBounds::in_memory_feature_values`](crate::service::MemoryBounds) (8 M values,
//!   64 MiB); past that, by [`STREAM_EPOCHS`] epochs of minibatch Adam over pages
//!   ([`MinibatchLogistic`]), warm-started from the previous version. Each epoch reads the
//!   rows once from SQLite and computes every row's features once, on all cores; memory is
//!   two pages of rows and one page of features.

use std::sync::Arc;

use anyhow::Context;
use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::pages::{fold_samples, read_samples, Rows};
use super::Components;
use crate::domain::{LearnerSpec, LogisticConfig, RunSpec};
use crate::learn::adam::inverse_frequency_weights;
use crate::learn::bootstrap::{bootstrap_weight, step_key};
use crate::learn::linear::{block_labels, continuous_target, fit_linear, Sample};
use crate::learn::minibatch_logistic::{MinibatchConfig, MinibatchLogistic};
use crate::learn::model::{Part, Policy, Structure};
use crate::learn::{FeatureMap, LinearPolicy, RidgeStats};
use crate::service::aggregate::Scope;
use crate::service::faults::Work;
use crate::service::{RunHandle, RunState};

/// Passes over D of a streamed logistic fit.
pub const STREAM_EPOCHS: u32 = 2;

/// Rows per Adam step of a streamed logistic fit.
pub const STREAM_BATCH: usize = 256;

/// How far the first Adam steps of a streamed logistic fit move a score (see
/// [`MinibatchConfig::score_step`]); the step decays to a tenth over the fit.
pub const STREAM_SCORE_STEP: f64 = 1.0;

/// One refit of a run's linear members on the labeled steps of `scope`.
pub(super) struct LinearFit<'a> {
    pub service: &'a Components,
    pub run: &'a Arc<RunHandle>,
    pub feature_map: &'a FeatureMap,
    pub scope: Scope,
    pub state: RunState,
}

impl LinearFit<'_> {
    /// Linear members refit on the fit's data, member k on its bootstrap resample, and |D|.
    pub(super) async fn fit(&self) -> anyhow::Result<(Vec<Part>, u64)> {
        let spec = &self.run.spec;
        let n = self
            .service
            .aggregate
            .count_labeled(self.run, self.scope)
            .await?;
        let members = Refit {
            service: self.service,
            run: self.run,
            feature_map: self.feature_map,
            learner: &spec.learner,
            rows: Rows::Labeled(self.scope),
            n,
            members: spec.ensemble_size() as usize,
            warm_exact: true,
            iteration: self.state.iteration,
        }
        .fit()
        .await?;
        Ok((members, n))
    }
}

/// One refit of `members` linear parts with `learner` on `rows` (`n` of them), member k on
/// its bootstrap resample (all of the rows when there is one member): what DAgger's refits
/// and the BC baselines' fits on the uploaded datasets share.
pub(super) struct Refit<'a> {
    pub service: &'a Components,
    pub run: &'a RunHandle,
    pub feature_map: &'a FeatureMap,
    pub learner: &'a LearnerSpec,
    pub rows: Rows,
    pub n: u64,
    pub members: usize,
    /// Whether the exact logistic fit starts from the previous version's weights too (a
    /// streamed fit always does where their shape fits).
    pub warm_exact: bool,
    pub iteration: u32,
}

impl Refit<'_> {
    pub(super) async fn fit(&self) -> anyhow::Result<Vec<Part>> {
        let limit = self.service.core.bounds.in_memory_feature_values;
        match self.learner {
            LearnerSpec::Ridge { lambda, .. } => self.ridge(*lambda).await,
            LearnerSpec::Logistic(config)
                if self.n.saturating_mul(self.feature_map.dim() as u64) > limit =>
            {
                self.streamed_logistic(config).await
            }
            _ => self.in_memory().await,
        }
    }

    /// The previous version's member k, the warm start of member k where it has one.
    fn warm_starts(&self) -> Vec<Option<DMatrix<f64>>> {
        let spec = &self.run.spec;
        let newest = self.run.newest_policy();
        let previous: &Policy = &newest.policy;
        let shape = (spec.action_space.outputs(), self.feature_map.dim());
        (0..self.members)
            .map(|j| match (&previous.structure, previous.parts.get(j)) {
                (Structure::Single | Structure::Ensemble, Some(Part::Linear(p)))
                    if p.weights.shape() == shape =>
                {
                    Some(p.weights.clone())
                }
                _ => None,
            })
            .collect()
    }

    fn part(&self, weights: DMatrix<f64>) -> anyhow::Result<Part> {
        Ok(Part::Linear(LinearPolicy::new(
            self.feature_map.clone(),
            weights,
            self.run.spec.action_space.clone(),
        )?))
    }

    /// Ridge: ΦᵀWΦ and ΦᵀWY per member, accumulated page by page, then solved.
    async fn ridge(&self, lambda: f64) -> anyhow::Result<Vec<Part>> {
        let spec = self.run.spec.clone();
        let map = self.feature_map.clone();
        let k = self.members;
        let members = vec![RidgeStats::new(map.dim(), spec.action_space.outputs()); k];
        let fold_map = map.clone();
        let members = fold_samples(
            self.service,
            self.run,
            &self.rows,
            members,
            move |members, samples| {
                let mut phi = vec![0.0; fold_map.dim()];
                for sample in samples {
                    fold_map.apply_into(&sample.observation, &mut phi);
                    let target = continuous_target(&sample.label, sample.id)?;
                    let key = step_key(&sample.observation);
                    for (member, stats) in members.iter_mut().enumerate() {
                        let w = bootstrap_weight(spec.seed, member, k, key);
                        stats.add_weighted(&phi, &target, w);
                    }
                }
                Ok(())
            },
        )
        .await?;
        let solved = self
            .service
            .core
            .compute(&self.run.id, Work::Fit, move || {
                Ok(members
                    .iter()
                    .map(|stats| stats.solve(lambda))
                    .collect::<Result<Vec<_>, _>>()?)
            })
            .await?;
        solved.into_iter().map(|w| self.part(w)).collect()
    }

    /// Small data: the samples read whole and each member fit exactly.
    async fn in_memory(&self) -> anyhow::Result<Vec<Part>> {
        let samples = read_samples(self.service, self.run, self.rows.clone()).await?;
        let warm = if self.warm_exact {
            self.warm_starts()
        } else {
            vec![None; self.members]
        };
        let (spec, map, learner) = (
            self.run.spec.clone(),
            self.feature_map.clone(),
            self.learner.clone(),
        );
        let k = self.members;
        self.service
            .core
            .compute(&self.run.id, Work::Fit, move || {
                (0..k)
                    .map(|member| {
                        let weights: Vec<f64> = samples
                            .iter()
                            .map(|s| {
                                bootstrap_weight(spec.seed, member, k, step_key(&s.observation))
                            })
                            .collect();
                        fit_linear(
                            &learner,
                            &spec.action_space,
                            &samples,
                            &weights,
                            &map,
                            warm[member].as_ref(),
                        )
                        .map(Part::Linear)
                    })
                    .collect::<anyhow::Result<Vec<Part>>>()
            })
            .await
    }

    /// Large data: minibatch Adam over pages, [`STREAM_EPOCHS`] passes; one softmax per block
    /// of the space (a multi-discrete space's components), each member's blocks stacked.
    async fn streamed_logistic(&self, config: &LogisticConfig) -> anyhow::Result<Vec<Part>> {
        let spec = &self.run.spec;
        let blocks = spec
            .action_space
            .blocks()
            .context("logistic regression needs a categorical action space")?;
        let class_weights = if config.class_weighted {
            Some(
                self.class_counts()
                    .await?
                    .iter()
                    .map(|counts| inverse_frequency_weights(counts))
                    .collect(),
            )
        } else {
            None
        };
        let minibatch = MinibatchConfig {
            score_step: STREAM_SCORE_STEP,
            l2: config.l2,
            batch_size: STREAM_BATCH,
            planned_steps: u64::from(STREAM_EPOCHS) * self.n.div_ceil(STREAM_BATCH as u64),
        };
        let d = self.feature_map.dim();
        let members = self
            .warm_starts()
            .into_iter()
            .map(|warm| {
                let mut row = 0;
                blocks
                    .iter()
                    .map(|&classes| {
                        let start = warm.as_ref().map_or_else(
                            || DMatrix::zeros(classes, d),
                            |w| w.rows(row, classes).into_owned(),
                        );
                        row += classes;
                        MinibatchLogistic::new(start, minibatch)
                    })
                    .collect::<Result<Vec<_>, _>>()
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut pass = StreamPass {
            members,
            class_weights,
            epoch: 0,
            page: 0,
        };
        for epoch in 0..STREAM_EPOCHS {
            pass.epoch = epoch;
            pass.page = 0;
            let (spec, map, iteration) = (spec.clone(), self.feature_map.clone(), self.iteration);
            pass = fold_samples(
                self.service,
                self.run,
                &self.rows,
                pass,
                move |pass, samples| pass.train_page(samples, &spec, &map, iteration),
            )
            .await?;
        }
        let outputs = spec.action_space.outputs();
        pass.members
            .into_iter()
            .map(|member| {
                let mut stacked = DMatrix::zeros(outputs, d);
                let mut row = 0;
                for fit in member {
                    let w = fit.weights();
                    stacked.rows_mut(row, w.nrows()).copy_from(&w);
                    row += w.nrows();
                }
                self.part(stacked)
            })
            .collect()
    }

    /// Samples per class of each block in the fit's data, for inverse-frequency weights.
    async fn class_counts(&self) -> anyhow::Result<Vec<Vec<u64>>> {
        let space = self.run.spec.action_space.clone();
        let blocks = space
            .blocks()
            .context("class weights need a categorical action space")?;
        let counts: Vec<Vec<u64>> = blocks.iter().map(|&n| vec![0u64; n]).collect();
        fold_samples(
            self.service,
            self.run,
            &self.rows,
            counts,
            move |counts, samples| {
                for sample in samples {
                    for (block, label) in block_labels(&sample.label, &space, sample.id)?
                        .into_iter()
                        .enumerate()
                    {
                        counts[block][label as usize] += 1;
                    }
                }
                Ok(())
            },
        )
        .await
    }
}

/// The state of a streamed logistic fit between pages: each member's fit of each block.
struct StreamPass {
    members: Vec<Vec<MinibatchLogistic>>,
    class_weights: Option<Vec<Vec<f32>>>,
    epoch: u32,
    page: u64,
}

impl StreamPass {
    /// One page: its features computed once (on all cores), then every member's Adam steps
    /// on its bootstrap copies of the rows, block by block.
    fn train_page(
        &mut self,
        samples: &[Sample],
        spec: &RunSpec,
        map: &FeatureMap,
        iteration: u32,
    ) -> anyhow::Result<()> {
        let labels = samples
            .iter()
            .map(|s| block_labels(&s.label, &spec.action_space, s.id))
            .collect::<anyhow::Result<Vec<Vec<u32>>>>()?;
        let phis = page_features(map, samples);
        let keys: Vec<u64> = samples.iter().map(|s| step_key(&s.observation)).collect();
        let k = self.members.len();
        for (member, fits) in self.members.iter_mut().enumerate() {
            for (block, fit) in fits.iter_mut().enumerate() {
                let block_labels: Vec<u32> = labels.iter().map(|l| l[block]).collect();
                let weights: Vec<f64> = keys
                    .iter()
                    .zip(&block_labels)
                    .map(|(&key, &label)| {
                        let class = self
                            .class_weights
                            .as_ref()
                            .map_or(1.0, |c| f64::from(c[block][label as usize]));
                        bootstrap_weight(spec.seed, member, k, key) * class
                    })
                    .collect();
                // Block 0 draws as a discrete run always did.
                let mut rng = ChaCha8Rng::seed_from_u64(
                    spec.seed
                        ^ (u64::from(iteration) << 40)
                        ^ (u64::from(self.epoch) << 32)
                        ^ (self.page << 8)
                        ^ member as u64
                        ^ ((block as u64) << 56),
                );
                fit.train_page(&phis, &block_labels, &weights, &mut rng)?;
            }
        }
        self.page += 1;
        Ok(())
    }
}

/// φ of every sample, row-major (one row of d per sample), computed in parallel chunks.
fn page_features(map: &FeatureMap, samples: &[Sample]) -> Vec<f64> {
    let d = map.dim();
    let mut phis = vec![0.0; samples.len() * d];
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let rows_per_thread = samples.len().div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        for (out, chunk) in phis
            .chunks_mut(rows_per_thread * d)
            .zip(samples.chunks(rows_per_thread))
        {
            scope.spawn(move || {
                for (phi, sample) in out.chunks_exact_mut(d).zip(chunk) {
                    map.apply_into(&sample.observation, phi);
                }
            });
        }
    });
    phis
}
