//! The neural learners' fit: Adam on minibatches that stream from the store one page at a
//! time, `epochs` passes per fit, so D is never loaded whole. A page holds as many rows as fit
//! the byte budget (`--fit-page-mib`, [`page_rows`]); each epoch reads the pages in a random
//! order (seeded) and shuffles the rows within each, so the network does not see D region by
//! region. Pixels sent as bytes stay bytes in the page until a minibatch is built. Networks warm-start from the previous version's where the algorithm refits the
//! same policy; new networks get the input normalisation of one streaming pass over the data,
//! which also counts the classes for the inverse-frequency weights.

use std::sync::Arc;

use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::Components;
use crate::domain::{Action, ActionSpace, LearnerSpec, NeuralConfig, RunSpec};
use crate::learn::adam::inverse_frequency_weights;
use crate::learn::bootstrap::{bootstrap_weight, step_key, step_key_of};
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::mlp::{InputStats, Mlp};
use crate::learn::model::Part;
use crate::learn::neural::{
    adam_config, train_page, Net, NetTrainer, Page, PageInputs, PageTargets,
};
use crate::service::aggregate::{LabeledRow, Scope};
use crate::service::faults::Work;
use crate::service::{RunHandle, RunState};
use rand::seq::SliceRandom;

/// What one streaming pass over the fit's data measured.
struct DataStats {
    inputs: InputStats,
    /// The id after which each page starts, in id order (the first is 0).
    starts: Vec<i64>,
    /// Samples per class (discrete actions; per output, block after block, for multi-discrete
    /// ones).
    counts: Vec<u64>,
    n: u64,
}

/// One fit of a run's networks: what it reads and for which iteration.
struct NeuralFit<'a> {
    service: &'a Components,
    run: &'a RunHandle,
    config: &'a NeuralConfig,
    scope: Scope,
    state: RunState,
}

/// Neural members trained on the fit's data; returns them and |D| they saw.
pub(super) async fn fit_neural(
    service: &Components,
    run: &Arc<RunHandle>,
    config: &NeuralConfig,
    scope: Scope,
    state: RunState,
) -> anyhow::Result<(Vec<Part>, u64)> {
    let fit = NeuralFit {
        service,
        run,
        config,
        scope,
        state,
    };
    let stats = fit.data_stats().await?;
    let mut members = fit.starting_members(&stats)?;
    // Inverse-frequency weights within each block of classes (a multi-discrete space's
    // components), side by side.
    let class_weights = match run.spec.action_space.blocks() {
        Some(blocks) if config.class_weighted => {
            let mut weights = Vec::with_capacity(stats.counts.len());
            let mut start = 0;
            for n in blocks {
                weights.extend(inverse_frequency_weights(&stats.counts[start..start + n]));
                start += n;
            }
            Some(weights)
        }
        _ => None,
    };
    if stats.n > 0 {
        for epoch in 0..config.epochs {
            members = fit
                .train_epoch(epoch, &stats.starts, members, &class_weights)
                .await?;
        }
    }
    let parts = members
        .into_iter()
        .map(|(net, _)| match net {
            Net::Mlp(m) => Part::Mlp(m),
            Net::Cnn(c) => Part::Cnn(c),
        })
        .collect();
    Ok((parts, stats.n))
}

impl NeuralFit<'_> {
    /// One streaming pass: the input normalisation and the class counts.
    async fn data_stats(&self) -> anyhow::Result<DataStats> {
        let (service, run, scope) = (self.service, self.run, self.scope);
        let spec = &run.spec;
        let dim = spec.observation_dim as usize;
        let mut stats = DataStats {
            inputs: InputStats::new(dim),
            starts: Vec::new(),
            counts: vec![0u64; spec.action_space.outputs()],
            n: 0,
        };
        let mut after = 0;
        let rows = page_rows(spec, service.core.bounds.fit_page_bytes);
        loop {
            let page = service
                .aggregate
                .labeled_steps_after(run, scope, after, rows)
                .await?;
            let Some(last) = page.last() else { break };
            stats.starts.push(after);
            after = last.id;
            for row in &page {
                let sample = row.decode(dim, &spec.action_space)?;
                stats.inputs.add(&sample.observation)?;
                if let (Some(labels), Some(blocks)) = (
                    ActionSpace::block_indices(&sample.label),
                    spec.action_space.blocks(),
                ) {
                    // Counted per output: block k's classes follow block k − 1's.
                    let mut start = 0;
                    for (label, n) in labels.into_iter().zip(blocks) {
                        if label as usize >= n {
                            anyhow::bail!("step {} has label {label} out of range", row.id);
                        }
                        stats.counts[start + label as usize] += 1;
                        start += n;
                    }
                }
                stats.n += 1;
            }
        }
        Ok(stats)
    }

    /// Each member's network and its Adam state: the previous version's network where the
    /// algorithm refits the same policy, else a fresh seeded one normalised by the data.
    fn starting_members(&self, stats: &DataStats) -> anyhow::Result<Vec<(Net, NetTrainer)>> {
        let (run, config, state) = (self.run, self.config, self.state);
        let spec = &run.spec;
        let dim = spec.observation_dim as usize;
        let outputs = spec.action_space.outputs();
        let newest = run.newest_policy();
        let warm =
            !spec.algorithm.fits_on_own_iteration() && newest.meta.trained_after_iteration > 0;
        let (mean, scale) = stats.inputs.normalisation();
        let mut members = Vec::with_capacity(spec.ensemble_size() as usize);
        for member in 0..spec.ensemble_size() as usize {
            let previous = match (warm, newest.policy.parts.get(member)) {
                (true, Some(Part::Mlp(m))) => Some(Net::Mlp(m.clone())),
                (true, Some(Part::Cnn(c))) => Some(Net::Cnn(c.clone())),
                _ => None,
            };
            let net = match previous {
                Some(net) => net,
                None => {
                    let seed = spec.seed
                        ^ (u64::from(state.iteration) << 32)
                        ^ (member as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                    if let LearnerSpec::Cnn(_) = &spec.learner {
                        let architecture = CnnConfig::for_learner(config, dim)?;
                        let extra = architecture.extra;
                        let mut cnn = Cnn::new(architecture, outputs, seed)?;
                        cnn.set_extra_normalisation(
                            mean[dim - extra..].to_vec(),
                            scale[dim - extra..].to_vec(),
                        )?;
                        Net::Cnn(Box::new(cnn))
                    } else {
                        let mut mlp = Mlp::new(dim, &config.hidden, outputs, seed)?;
                        mlp.set_normalisation(mean.clone(), scale.clone())?;
                        Net::Mlp(mlp)
                    }
                }
            };
            let trainer = net.trainer(adam_config(config));
            members.push((net, trainer));
        }
        Ok(members)
    }

    /// One pass over the data, page by page in a random order, every member trained on its
    /// bootstrap copies of each page's rows.
    async fn train_epoch(
        &self,
        epoch: u32,
        starts: &[i64],
        mut members: Vec<(Net, NetTrainer)>,
        class_weights: &Option<Vec<f32>>,
    ) -> anyhow::Result<Vec<(Net, NetTrainer)>> {
        let (service, run, scope, state) = (self.service, self.run, self.scope, self.state);
        let spec = &run.spec;
        let config = self.config;
        let k = members.len();
        let limit = page_rows(spec, service.core.bounds.fit_page_bytes);
        let mut order: Vec<usize> = (0..starts.len()).collect();
        let seed = spec.seed ^ (u64::from(state.iteration) << 40) ^ (u64::from(epoch) << 20);
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed ^ 0x5041_4745));
        for page_index in order {
            let rows = service
                .aggregate
                .labeled_steps_after(run, scope, starts[page_index], limit)
                .await?;
            if rows.is_empty() {
                continue;
            }
            let (spec, batch, class_weights) =
                (spec.clone(), config.batch_size, class_weights.clone());
            // The fit's threads: the pool's, less the one kept for requests.
            let threads = service.core.pool.threads().saturating_sub(1).max(1);
            let seed = seed ^ page_index as u64;
            members = service
                .core
                .compute(&run.id, Work::Fit, move || {
                    let (page, keys) = decode_page(&rows, &spec)?;
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    for (member, (net, trainer)) in members.iter_mut().enumerate() {
                        let copies: Vec<u32> = keys
                            .iter()
                            .map(|&key| bootstrap_weight(spec.seed, member, k, key) as u32)
                            .collect();
                        train_page(
                            net,
                            trainer,
                            &page,
                            &copies,
                            batch,
                            class_weights.as_deref(),
                            threads,
                            &mut rng,
                        )?;
                    }
                    Ok(members)
                })
                .await?;
        }
        Ok(members)
    }
}

/// Rows of a page of the run's steps within `budget` bytes: each row counted at its largest,
/// an f32 observation stored and decoded (8 bytes a value), its label, and 128 bytes of
/// allocations around them; at least 16 rows and at most 65,536 (small rows need no more to
/// shuffle well, and a page's rows are read in one query).
pub(super) fn page_rows(spec: &RunSpec, budget: u64) -> u32 {
    let row = 8 * u64::from(spec.observation_dim) + 8 * spec.action_space.outputs() as u64 + 128;
    (budget / row).clamp(16, 65_536) as u32
}

/// A page of stored rows as observations and targets for minibatch training, with each
/// row's bootstrap key. Rows that were all sent as bytes (pixels) stay bytes.
fn decode_page(rows: &[LabeledRow], spec: &RunSpec) -> anyhow::Result<(Page, Vec<u64>)> {
    let dim = spec.observation_dim as usize;
    let space = &spec.action_space;
    let as_bytes = !rows.is_empty()
        && rows
            .iter()
            .all(|row| row.observation_bytes().is_some_and(|b| b.len() == dim));
    let mut values = Vec::with_capacity(if as_bytes { 0 } else { rows.len() * dim });
    let mut bytes = Vec::with_capacity(if as_bytes { rows.len() * dim } else { 0 });
    let mut classes = Vec::new();
    let continuous_rows = match space {
        ActionSpace::Continuous { .. } => rows.len(),
        ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. } => 0,
    };
    let mut continuous = DMatrix::<f32>::zeros(continuous_rows, space.outputs());
    let mut keys = Vec::with_capacity(rows.len());
    for (i, row) in rows.iter().enumerate() {
        let label = match row.observation_bytes().filter(|_| as_bytes) {
            Some(pixels) => {
                keys.push(step_key_of(pixels.iter().map(|&b| f32::from(b) / 255.0)));
                bytes.extend_from_slice(pixels);
                row.decode_label(space)?
            }
            None => {
                let sample = row.decode(dim, space)?;
                keys.push(step_key(&sample.observation));
                values.extend_from_slice(&sample.observation);
                sample.label
            }
        };
        match label {
            Action::Continuous(values) => {
                for (j, v) in values.iter().enumerate() {
                    continuous[(i, j)] = *v;
                }
            }
            Action::Discrete(label) => classes.push(label),
            Action::MultiDiscrete(labels) => classes.extend(labels),
        }
    }
    let targets = match space {
        ActionSpace::Continuous { .. } => PageTargets::Continuous(continuous),
        ActionSpace::Discrete { .. } => PageTargets::Classes(classes),
        ActionSpace::MultiDiscrete { nvec } => PageTargets::MultiClasses {
            blocks: nvec.iter().map(|&n| n as usize).collect(),
            labels: classes,
        },
    };
    let x = if as_bytes {
        PageInputs::Bytes { bytes, dim }
    } else {
        PageInputs::Values { values, dim }
    };
    Ok((Page { x, targets }, keys))
}
