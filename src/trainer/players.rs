//! What the reward and RL players of MM, FILTER and GUITAR read of the uploaded datasets and
//! of the iteration's rollouts, gathered in one pass over each, page by page, in memory
//! bounded whatever their size (a dataset may hold a million transitions):
//!
//! - the linear reward's mean feature vectors μ̂_E and μ̂_π: running sums, exact;
//! - exact PSDP's reset support, the (t, state) pairs the reset distribution holds: H × |S|
//!   flags, exact;
//! - what is needed for random access, a seeded uniform sample of at most
//!   [`MemoryBounds::dataset_sample`](crate::service::MemoryBounds) items each (65,536, the
//!   cap of the `SampleResets` pools, through the same [`Reservoir`]): the expert's and the
//!   learner's states that the MLP discriminator draws its minibatches from, and the reset
//!   points that Monte-Carlo PSDP and PPO restore the simulator to.
//!
//! Data no larger than the cap is kept whole and in order, so that a fit on it is the same as
//! on the data read whole. Past the cap the players see a uniform sample:
//!
//! - the discriminator's minibatches are drawn from 65,536 of the states instead of all of
//!   them: the same distribution, but its reported E_expert[r] and E_learner[r] are estimates
//!   over the sample, with a standard error of about σ_r/256;
//! - the RL player's resets come from 65,536 of the reset distribution's states (Monte-Carlo
//!   PSDP tries at most 200 per block, PPO one per rollout segment), so a timestep or region
//!   holding a share p of the distribution has about 65,536·p states to reset to rather than
//!   N·p.
//!
//! Each iteration draws a fresh sample (its seed mixes the run's seed and the iteration), so
//! over the run the players see more of the data than one sample holds, and a run is
//! reproduced exactly from its seed.

use super::pages::{fold_pages, Page, Rows};
use super::Components;
use crate::domain::Algorithm;
use crate::envs::tabular::Tabular;
use crate::irl::psdp_mc::ResetPoint;
use crate::irl::resets::Reservoir;
use crate::irl::FeatureSum;
use crate::service::rewards::DatasetSelection;
use crate::service::RunHandle;

/// What the players need of the data in this iteration.
pub(super) struct Needs {
    /// Samples of the expert's and the learner's states, for the MLP discriminator (the
    /// means are always gathered).
    pub states: bool,
    pub resets: ResetNeed,
}

/// What the RL player needs of the reset distribution.
pub(super) enum ResetNeed {
    /// Nothing: the client's own RL draws its resets with `SampleResets`.
    Nothing,
    /// Exact PSDP on a tabular simulator of horizon H: the reset support.
    Support {
        model: Box<dyn Tabular + Send>,
        horizon: u32,
    },
    /// Monte-Carlo PSDP or PPO: states to restore the simulator to.
    Points,
}

/// What the players read, gathered.
pub(super) struct Gathered {
    pub expert_mean: Vec<f64>,
    pub learner_mean: Vec<f64>,
    /// Samples of the expert's and the learner's observations (empty unless asked for).
    pub expert_states: Vec<Vec<f32>>,
    pub learner_states: Vec<Vec<f32>>,
    /// A sample of the reset distribution's states that carry a simulator state (empty
    /// unless asked for).
    pub resets: Vec<ResetPoint>,
    /// The tabular model and its reset support, when asked for.
    pub support: Option<Support>,
    /// The learner's visits read.
    pub learner_seen: u64,
}

/// Where a stream of states comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    Expert,
    Offline,
    Learner,
}

/// The state of the pass.
struct Gather {
    algorithm: Algorithm,
    expert: FeatureSum,
    learner: FeatureSum,
    expert_states: Option<Reservoir<Vec<f32>>>,
    learner_states: Option<Reservoir<Vec<f32>>>,
    points: Option<Reservoir<ResetPoint>>,
    support: Option<Support>,
}

/// Exact PSDP's reset support: `marks[t][s]` when the reset distribution holds state s at
/// step t.
pub(super) struct Support {
    pub model: Box<dyn Tabular + Send>,
    pub marks: Vec<Vec<bool>>,
}

impl Gather {
    /// Whether the mode resets to states of `source`: MM to the learner's own visits, FILTER
    /// to the expert's states, GUITAR to the expert's and the offline data's.
    fn resets_to(&self, source: Source) -> bool {
        match self.algorithm {
            Algorithm::Mm => source == Source::Learner,
            Algorithm::Filter => source == Source::Expert,
            _ => source != Source::Learner,
        }
    }

    fn offer(&mut self, source: Source, t: u32, observation: Vec<f32>, simulator_state: Vec<f32>) {
        match source {
            Source::Expert => self.expert.add(&observation),
            Source::Learner => self.learner.add(&observation),
            Source::Offline => {}
        }
        if self.resets_to(source) {
            if let Some(support) = &mut self.support {
                if let (Some(row), Some(s)) = (
                    support.marks.get_mut(t as usize),
                    support.model.state_of(&observation),
                ) {
                    row[s] = true;
                }
            }
            // Monte-Carlo PSDP and PPO restore the simulator to a reset point; one with no
            // simulator state is of no use to them.
            if let Some(points) = self.points.as_mut().filter(|_| !simulator_state.is_empty()) {
                let observation = &observation;
                points.offer_with(|| ResetPoint {
                    t,
                    observation: observation.clone(),
                    simulator_state,
                });
            }
        }
        let states = match source {
            Source::Expert => &mut self.expert_states,
            Source::Learner => &mut self.learner_states,
            Source::Offline => return,
        };
        if let Some(states) = states {
            states.offer(observation);
        }
    }

    fn finish(self) -> Gathered {
        let learner_seen = self.learner.count();
        Gathered {
            expert_mean: self.expert.mean(),
            learner_mean: self.learner.mean(),
            expert_states: self
                .expert_states
                .map_or_else(Vec::new, Reservoir::into_items),
            learner_states: self
                .learner_states
                .map_or_else(Vec::new, Reservoir::into_items),
            resets: self.points.map_or_else(Vec::new, Reservoir::into_items),
            support: self.support,
            learner_seen,
        }
    }
}

/// Reads what the players of iteration `iteration` need: the expert's datasets, the offline
/// ones where GUITAR resets to them, and the iteration's rollouts, page by page.
pub(super) async fn gather(
    service: &Components,
    run: &RunHandle,
    iteration: u32,
    expert: &DatasetSelection,
    offline: &DatasetSelection,
    needs: Needs,
) -> anyhow::Result<Gathered> {
    let spec = &run.spec;
    let dim = spec.observation_dim as usize;
    let cap = service.core.bounds.dataset_sample;
    // Each sample draws from a stream of its own: the run's seed, the iteration, a tag.
    let seed = spec.seed ^ u64::from(iteration).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let (points, support) = match needs.resets {
        ResetNeed::Nothing => (None, None),
        ResetNeed::Support { model, horizon } => (
            None,
            Some(Support {
                marks: vec![vec![false; model.states()]; horizon as usize],
                model,
            }),
        ),
        ResetNeed::Points => (Some(Reservoir::new(cap, seed ^ 0x5245_5345_5453)), None),
    };
    let mut state = Gather {
        algorithm: spec.algorithm,
        expert: FeatureSum::new(dim),
        learner: FeatureSum::new(dim),
        expert_states: needs
            .states
            .then(|| Reservoir::new(cap, seed ^ 0x4558_5045_5254)),
        learner_states: needs
            .states
            .then(|| Reservoir::new(cap, seed ^ 0x4c45_4152_4e45)),
        points,
        support,
    };
    let needs_offline =
        state.resets_to(Source::Offline) && (state.points.is_some() || state.support.is_some());
    let mut reads = vec![(Rows::Datasets(expert.clone()), Source::Expert)];
    if needs_offline {
        reads.push((Rows::Datasets(offline.clone()), Source::Offline));
    }
    reads.push((Rows::Visits(iteration), Source::Learner));
    for (rows, source) in reads {
        state = fold_pages(service, run, &rows, state, move |state, page| {
            match page {
                Page::Transitions(rows) => rows
                    .into_iter()
                    .for_each(|(_, t)| state.offer(source, t.t, t.observation, t.simulator_state)),
                Page::Visits(rows) => rows.into_iter().for_each(|row| {
                    state.offer(source, row.t, row.observation, row.simulator_state)
                }),
                Page::Labeled(_) => anyhow::bail!("the players read no labeled steps"),
            }
            Ok(())
        })
        .await?;
    }
    Ok(state.finish())
}
