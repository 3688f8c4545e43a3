//! Reset distributions ρ: where the RL player's rollouts start. MM resets to the start
//! states μ, FILTER to the expert's states ρ_E, GUITAR to the mixture ρ_mix of expert and
//! offline states. Clients whose simulator can be set to a state draw resets with
//! `SampleResets`; for one that cannot, the BC roll-in substitute clones the distribution and
//! rolls the clone in from a start state. The server holds the states it draws from in
//! [`Reservoir`]s, so that datasets of any size take bounded memory.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::domain::{DatasetKind, Transition};
use crate::envs::Env;
use crate::learn::model::{ActContext, Policy};

/// Which reset distribution to draw from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetDistribution {
    /// μ, the start states.
    Start,
    /// ρ_E, the expert's states.
    Expert,
    /// ρ_mix, expert and offline states.
    Mixture,
}

/// A state to restart a rollout from.
#[derive(Debug, Clone, PartialEq)]
pub struct ResetState {
    pub observation: Vec<f32>,
    pub simulator_state: Vec<f32>,
    pub t: u32,
    /// The dataset it came from; `None` for start states and rolled-in states.
    pub source: Option<DatasetKind>,
}

impl ResetState {
    fn of(t: &Transition, source: Option<DatasetKind>) -> Self {
        ResetState {
            observation: t.observation.clone(),
            simulator_state: t.simulator_state.clone(),
            t: t.t,
            source,
        }
    }
}

/// `n` states of ρ_mix: each from the expert pool with probability `expert_weight`, else from
/// the offline pool, uniformly within the pool. A pool drawn from must not be empty.
pub fn draw_mixture(
    expert: &[Transition],
    offline: &[Transition],
    expert_weight: f64,
    n: u32,
    seed: u64,
) -> Vec<ResetState> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let (pool, kind) = if rng.random::<f64>() < expert_weight {
                (expert, DatasetKind::Expert)
            } else {
                (offline, DatasetKind::Offline)
            };
            ResetState::of(&pool[rng.random_range(0..pool.len())], Some(kind))
        })
        .collect()
}

/// `n` start states of the simulator, episode k seeded by `seed + k`.
pub fn simulator_starts(env: &mut dyn Env, n: u32, seed: u64) -> Vec<ResetState> {
    (0..n)
        .map(|k| {
            let observation = env.reset(seed.wrapping_add(u64::from(k)));
            ResetState {
                observation,
                simulator_state: env.simulator_state(),
                t: 0,
                source: None,
            }
        })
        .collect()
}

/// `n` start states drawn uniformly from `starts`, the `t = 0` transitions of the data, for
/// runs with no built-in simulator; `None` when there are none.
pub fn data_starts(starts: &[Transition], n: u32, seed: u64) -> Option<Vec<ResetState>> {
    if starts.is_empty() {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Some(
        (0..n)
            .map(|_| {
                let mut state = ResetState::of(&starts[rng.random_range(0..starts.len())], None);
                state.t = 0;
                state
            })
            .collect(),
    )
}

/// A uniform random sample of at most `capacity` items of a stream seen once, in bounded
/// memory (Vitter's algorithm R): the first `capacity` items are kept; item i > capacity
/// (counting from 1) replaces a uniformly chosen kept one with probability capacity / i, so
/// after n items each of them is kept with probability capacity / n. Seeded: the same stream
/// gives the same sample. A stream no longer than `capacity` is kept whole, in its order.
#[derive(Debug, Clone)]
pub struct Reservoir<T> {
    items: Vec<T>,
    capacity: usize,
    seen: u64,
    rng: ChaCha8Rng,
}

impl<T> Reservoir<T> {
    pub fn new(capacity: usize, seed: u64) -> Self {
        Reservoir {
            items: Vec::new(),
            capacity: capacity.max(1),
            seen: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Shows the sample the stream's next item.
    pub fn offer(&mut self, item: T) {
        self.offer_with(|| item);
    }

    /// Shows the sample the stream's next item, made by `make` only if it is kept (most of
    /// a long stream is not): the same draws, and so the same sample, as [`Reservoir::offer`].
    pub fn offer_with(&mut self, make: impl FnOnce() -> T) {
        self.seen += 1;
        if self.items.len() < self.capacity {
            self.items.push(make());
            return;
        }
        let slot = self.rng.random_range(0..self.seen);
        if let Some(kept) = self.items.get_mut(slot as usize) {
            *kept = make();
        }
    }

    /// How many items the stream had.
    pub fn seen(&self) -> u64 {
        self.seen
    }

    /// The sample.
    pub fn into_items(self) -> Vec<T> {
        self.items
    }
}

/// Sample weights that make behaviour cloning on the pooled `expert ++ offline` transitions
/// clone ρ_mix: each pool carries its share of the mixture (`expert_weight` and
/// 1 − `expert_weight`), spread evenly over its transitions, scaled to a mean weight of 1.
pub fn mixture_weights(expert: usize, offline: usize, expert_weight: f64) -> Vec<f64> {
    let per_expert = expert_weight / expert.max(1) as f64;
    let per_offline = (1.0 - expert_weight) / offline.max(1) as f64;
    std::iter::repeat_n(per_expert, expert)
        .chain(std::iter::repeat_n(per_offline, offline))
        .map(|w| w * (expert + offline) as f64)
        .collect()
}

/// The BC roll-in substitute for simulators that cannot be set to a state: `n` rollouts of
/// `policy` (behaviour cloning on the distribution), rollout k from the start state of
/// episode `seed + k` for t ~ U{0..H−1} steps (or until the episode ends), each ending state
/// a reset state.
pub fn roll_in(env: &mut dyn Env, policy: &Policy, n: u32, seed: u64) -> Vec<ResetState> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let horizon = env.horizon();
    (0..n)
        .map(|k| {
            let mut observation = env.reset(seed.wrapping_add(u64::from(k)));
            let steps = rng.random_range(0..horizon);
            let mut t = 0;
            while t < steps {
                let action = policy.act(
                    &observation,
                    ActContext {
                        t,
                        draw: rng.random(),
                    },
                );
                let transition = env.step(&action);
                observation = transition.observation;
                t += 1;
                if transition.done {
                    break;
                }
            }
            ResetState {
                observation,
                simulator_state: env.simulator_state(),
                t,
                source: None,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reservoir_keeps_a_short_stream_whole_and_in_order() {
        let mut reservoir = Reservoir::new(10, 1);
        (0..7).for_each(|i| reservoir.offer(i));
        assert_eq!(reservoir.seen(), 7);
        assert_eq!(reservoir.into_items(), (0..7).collect::<Vec<_>>());
    }

    #[test]
    fn a_reservoir_holds_its_capacity_and_samples_the_whole_stream_evenly() {
        // 100 streams of 10,000 items into 1,000 slots: every item is kept with probability
        // 1/10, so each tenth of the stream fills about 100 of the slots.
        let mut per_tenth = [0u32; 10];
        for seed in 0..100 {
            let mut reservoir = Reservoir::new(1000, seed);
            (0..10_000u32).for_each(|i| reservoir.offer(i));
            let items = reservoir.into_items();
            assert_eq!(items.len(), 1000);
            let mut distinct = items.clone();
            distinct.sort_unstable();
            distinct.dedup();
            assert_eq!(distinct.len(), 1000, "an item is kept at most once");
            for i in items {
                per_tenth[(i / 1000) as usize] += 1;
            }
        }
        // 10,000 expected per tenth, standard deviation about 95.
        for (tenth, &n) in per_tenth.iter().enumerate() {
            assert!((9_600..=10_400).contains(&n), "tenth {tenth}: {n}");
        }
    }

    #[test]
    fn a_reservoir_is_seeded() {
        let sample = |seed| {
            let mut reservoir = Reservoir::new(50, seed);
            (0..5_000).for_each(|i| reservoir.offer(i));
            reservoir.into_items()
        };
        assert_eq!(sample(3), sample(3));
        assert_ne!(sample(3), sample(4));
        // Items made only when kept are the same sample.
        let mut made = 0;
        let mut lazy = Reservoir::new(50, 3);
        (0..5_000).for_each(|i| {
            lazy.offer_with(|| {
                made += 1;
                i
            })
        });
        assert_eq!(lazy.into_items(), sample(3));
        assert!(made < 1_000, "{made} of 5,000 made");
    }
}
