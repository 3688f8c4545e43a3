//! "Return the best π̂ᵢ on validation" when validation is noisy: a race between the versions
//! whose scores the episodes so far cannot tell apart.
//!
//! The highest mean over three episodes is as often the luckiest version as the best one (the
//! winner's curse: of nine versions, one is likely to draw three good starts). So the best
//! version is chosen as a race, successive halving over episodes:
//!
//! ```text
//! leader ← the version with the best mean score
//! contenders ← the leader and every version v not beaten by it:
//!     not beaten ⇔ the 95 % interval of (leader − v) over the seeds both ran reaches 0
//!                  (too few common seeds: v's own interval overlaps the leader's)
//! while there is more than one contender and budget left:
//!     evaluate the contenders on the same next seeds, up to max_episodes each (the best
//!     first, as many as the budget pays for, two at least)
//! best ← the leader if it is alone, else the newest contender (trained on the most data)
//! ```
//!
//! Pairing matters: versions compared on the same start states differ by what the policies
//! do, not by which starts they drew, so the interval of the per-seed differences is narrower
//! than the two versions' own intervals side by side. Among versions still within noise of
//! each other when the budget is spent, the newest wins: it saw the most of D, and DAgger's
//! guarantee is for a policy of the sequence, not for the luckiest draw.
//!
//! Everything here is a pure function of the scores; the server runs (or asks workers for)
//! the episodes [`Race::more`] names and calls [`race`] again.

use std::collections::BTreeMap;

use super::evaluate::evaluation_seed;
use crate::domain::{
    Evaluation, EvaluationEpisode, RunSpec, ScoreInterval, Validation, ValidationGoal,
};

/// A version in the race: its counted episodes and each one's validated score by its seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Contestant {
    pub version: u32,
    /// The evaluation's episodes (those that count toward `evaluation_episodes`).
    pub episodes: u32,
    /// The validated score of each episode that has one, by the episode's seed.
    pub scores: BTreeMap<u64, f64>,
    /// The evaluation's score, which ranks the version while no episode's score is known
    /// (an evaluation stored before they were kept); such a version is never beaten.
    pub score: Option<f64>,
}

impl Contestant {
    /// A version the server evaluated: its k-th score is the episode reset with
    /// [`evaluation_seed`]`(run_seed, k)`.
    pub fn evaluated(version: u32, evaluation: &Evaluation, run_seed: u64) -> Self {
        Contestant {
            version,
            episodes: evaluation.episodes,
            scores: (0u32..)
                .zip(&evaluation.scores)
                .map(|(k, s)| (evaluation_seed(run_seed, k), *s))
                .collect(),
            score: evaluation.score,
        }
    }

    /// A version from the episodes workers reported of it.
    pub fn reported(
        version: u32,
        episodes: &[EvaluationEpisode],
        validation: &Validation,
        score: Option<f64>,
    ) -> Self {
        Contestant {
            version,
            episodes: episodes.len() as u32,
            scores: episodes
                .iter()
                .filter_map(|e| validation.episode_score(e).map(|s| (e.seed, s)))
                .collect(),
            score,
        }
    }

    /// The mean of the episodes' scores (the evaluation's score while they are unknown).
    fn mean(&self) -> Option<f64> {
        if self.scores.is_empty() {
            return self.score;
        }
        Some(self.scores.values().sum::<f64>() / self.scores.len() as f64)
    }
}

/// The seeds a version is asked for to reach `target` episodes: the first evaluation seeds
/// of the run it has not run, as many as it lacks. Every version lacks the same ones when it
/// ran the default seeds (the server's, the workers' by default), so the race's episodes are
/// paired across versions.
pub fn seeds_to_run(
    run_seed: u64,
    held: &BTreeMap<u64, f64>,
    episodes: u32,
    target: u32,
) -> Vec<u64> {
    (0u32..)
        .map(|k| evaluation_seed(run_seed, k))
        .filter(|seed| !held.contains_key(seed))
        .take(target.saturating_sub(episodes) as usize)
        .collect()
}

/// The race's limits, from the run's spec.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RaceRules {
    /// `evaluation_episodes`: a version runs in the race once it has them.
    pub wanted: u32,
    /// The most episodes of one version (`validation.max_episodes`).
    pub max_episodes: u32,
    /// Episodes beyond `wanted` the whole run may spend (`validation.race_episodes`).
    pub budget: u32,
}

impl RaceRules {
    /// The rules of a run that evaluates `wanted` episodes per version over `iterations`.
    pub fn of(validation: &Validation, wanted: u32, iterations: u32) -> Self {
        RaceRules {
            wanted,
            max_episodes: validation.max_episodes(wanted),
            budget: validation.race_episodes(wanted, iterations),
        }
    }

    /// The rules of `spec`'s run.
    pub fn of_spec(spec: &RunSpec) -> Self {
        Self::of(
            &spec.validation,
            spec.evaluation_episodes(),
            spec.iterations,
        )
    }
}

/// Where the race stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Race {
    /// The best version: the settled winner, or the leader while the race goes on; `None`
    /// while no version has its `wanted` episodes.
    pub best: Option<u32>,
    /// The versions still within noise of the leader (the leader among them).
    pub contenders: Vec<u32>,
    /// The episodes to run next: each named version up to that many, all on the same seeds.
    /// Empty once the race is settled.
    pub more: Vec<(u32, u32)>,
}

impl Race {
    pub fn settled(&self) -> bool {
        self.more.is_empty()
    }
}

/// The race over a run's versions as the server evaluated them (`evaluated`: version and
/// evaluation, in any order), under the run's validation.
pub fn race_evaluated(spec: &RunSpec, evaluated: &[(u32, Evaluation)]) -> Race {
    let contestants: Vec<Contestant> = evaluated
        .iter()
        .map(|(version, e)| Contestant::evaluated(*version, e, spec.seed))
        .collect();
    race(&contestants, &spec.validation, RaceRules::of_spec(spec))
}

/// The race over `contestants` (in any order) under `validation`'s goal and `rules`.
pub fn race(contestants: &[Contestant], validation: &Validation, rules: RaceRules) -> Race {
    // Work in "higher is better": a score to minimise is negated.
    let sign = match validation.goal {
        ValidationGoal::Maximize => 1.0,
        ValidationGoal::Minimize => -1.0,
    };
    let ranked: Vec<(&Contestant, f64)> = contestants
        .iter()
        .filter(|c| c.episodes >= rules.wanted.max(1))
        .filter_map(|c| c.mean().map(|m| (c, sign * m)))
        .collect();
    let Some(&(leader, _)) = ranked
        .iter()
        .fold(None, |best: Option<&(&Contestant, f64)>, r| {
            match best {
                // Equal means: the earlier version leads, as it always has.
                Some(b) if b.1 > r.1 || (b.1 == r.1 && b.0.version < r.0.version) => Some(b),
                _ => Some(r),
            }
        })
    else {
        return Race {
            best: None,
            contenders: Vec::new(),
            more: Vec::new(),
        };
    };
    let mut contenders: Vec<(&Contestant, f64)> = ranked
        .iter()
        .copied()
        .filter(|(c, _)| c.version == leader.version || !beaten(leader, c, sign))
        .collect();
    if contenders.len() == 1 {
        return Race {
            best: Some(leader.version),
            contenders: vec![leader.version],
            more: Vec::new(),
        };
    }
    // Best first: when the budget cannot pay for everyone, the closest race is run.
    contenders.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.version.cmp(&b.0.version)));
    let most = contenders
        .iter()
        .map(|(c, _)| c.episodes)
        .max()
        .unwrap_or(0);
    let fewest = contenders
        .iter()
        .map(|(c, _)| c.episodes)
        .min()
        .unwrap_or(0);
    // A round brings the contenders level, then takes them `wanted` further.
    let round = if fewest < most {
        most
    } else {
        most + rules.wanted.max(1)
    };
    let target = round.min(rules.max_episodes);
    let spent: u32 = contestants
        .iter()
        .map(|c| c.episodes.saturating_sub(rules.wanted))
        .sum();
    let mut left = rules.budget.saturating_sub(spent);
    let mut more = Vec::new();
    for (c, _) in &contenders {
        let cost = target.saturating_sub(c.episodes);
        if cost > 0 && cost <= left {
            left -= cost;
            more.push((c.version, target));
        }
    }
    // New seeds compare versions only when two or more run them.
    let level = contenders
        .iter()
        .filter(|(c, _)| c.episodes >= target)
        .count();
    if level + more.len() < 2 {
        more.clear();
    }
    let versions: Vec<u32> = contenders.iter().map(|(c, _)| c.version).collect();
    let best = if more.is_empty() {
        versions.iter().copied().max()
    } else {
        Some(leader.version)
    };
    Race {
        best,
        contenders: versions,
        more,
    }
}

/// Whether `leader` beats `other` at 95 %: the interval of their per-seed differences lies
/// wholly on the leader's side of 0 (with fewer than two common seeds, `other`'s own interval
/// lies wholly below the leader's). `sign` is −1 for a score to minimise.
fn beaten(leader: &Contestant, other: &Contestant, sign: f64) -> bool {
    let differences: Vec<f64> = leader
        .scores
        .iter()
        .filter_map(|(seed, a)| other.scores.get(seed).map(|b| sign * (a - b)))
        .collect();
    if differences.len() >= 2 {
        return ScoreInterval::of(&differences).is_some_and(|d| d.low > 0.0);
    }
    let interval = |c: &Contestant| {
        let signed: Vec<f64> = c.scores.values().map(|s| sign * s).collect();
        ScoreInterval::of(&signed)
    };
    match (interval(leader), interval(other)) {
        (Some(l), Some(o)) => o.high < l.low,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn contestant(version: u32, scores: &[f64]) -> Contestant {
        Contestant {
            version,
            episodes: scores.len() as u32,
            scores: scores
                .iter()
                .enumerate()
                .map(|(k, s)| (k as u64, *s))
                .collect(),
            score: None,
        }
    }

    const RULES: RaceRules = RaceRules {
        wanted: 3,
        max_episodes: 12,
        budget: 100,
    };

    #[test]
    fn a_clear_leader_settles_at_once_and_a_close_one_asks_for_paired_episodes() {
        let by_return = Validation::default();
        let clear = race(
            &[
                contestant(2, &[10.0, 12.0, 11.0]),
                contestant(3, &[1.0, 2.0, 3.0]),
            ],
            &by_return,
            RULES,
        );
        assert_eq!((clear.best, clear.more.clone()), (Some(2), vec![]));
        // 11 against 10.3 with these spreads: noise. Both run to 6 episodes; the leader
        // stands meanwhile.
        let close = race(
            &[
                contestant(2, &[10.0, 12.0, 11.0]),
                contestant(3, &[8.0, 13.0, 10.0]),
                contestant(4, &[1.0, 2.0, 3.0]),
            ],
            &by_return,
            RULES,
        );
        assert_eq!(close.best, Some(2));
        assert_eq!(close.contenders, vec![2, 3]);
        assert_eq!(close.more, vec![(2, 6), (3, 6)]);
        // A version with fewer than `wanted` episodes is not in the race yet.
        let waiting = race(
            &[contestant(2, &[5.0]), contestant(3, &[1.0, 1.0, 1.0])],
            &by_return,
            RULES,
        );
        assert_eq!(waiting.best, Some(3));
        assert_eq!(race(&[], &by_return, RULES).best, None);
    }

    #[test]
    fn pairing_separates_versions_whose_own_intervals_overlap() {
        // The starts differ a lot (the common part), version 3 is 1 better on every one.
        let starts = [0.0, 40.0, -30.0, 25.0];
        let v2: Vec<f64> = starts.iter().map(|s| 100.0 + s).collect();
        let v3: Vec<f64> = starts
            .iter()
            .zip([1.2, 0.9, 1.1, 0.8])
            .map(|(s, d)| 100.0 + s + d)
            .collect();
        let (a, b) = (contestant(2, &v2), contestant(3, &v3));
        let own =
            |c: &Contestant| ScoreInterval::of(&c.scores.values().copied().collect::<Vec<_>>());
        assert!(own(&a).expect("a").overlaps(&own(&b).expect("b")));
        let settled = race(&[a, b], &Validation::default(), RULES);
        assert_eq!((settled.best, settled.more), (Some(3), vec![]));
    }

    #[test]
    fn at_the_budget_the_newest_version_within_noise_wins() {
        // Twelve episodes each (the cap), swinging in opposite phase: a mean 1 apart is noise.
        let noisy = |version, base: f64, phase: f64| {
            let scores: Vec<f64> = (0..12)
                .map(|k| base + phase * [5.0, -5.0][k % 2] * (k as f64))
                .collect();
            contestant(version, &scores)
        };
        let at_cap = race(
            &[noisy(2, 100.0, 1.0), noisy(3, 99.0, -1.0)],
            &Validation::default(),
            RULES,
        );
        assert_eq!((at_cap.best, at_cap.more), (Some(3), vec![]));
        // Out of budget before the cap: the same.
        let broke = race(
            &[
                contestant(2, &[10.0, 12.0, 11.0]),
                contestant(3, &[8.0, 13.0, 10.0]),
            ],
            &Validation::default(),
            RaceRules { budget: 5, ..RULES },
        );
        assert_eq!((broke.best, broke.more), (Some(3), vec![]));
        // Minimising: the lower mean leads.
        let fewest = Validation {
            goal: ValidationGoal::Minimize,
            ..Default::default()
        };
        let low = race(
            &[
                contestant(2, &[10.0, 12.0, 11.0]),
                contestant(3, &[1.0, 2.0, 3.0]),
            ],
            &fewest,
            RULES,
        );
        assert_eq!(low.best, Some(3));
    }

    /// A standard normal draw (Box–Muller).
    fn normal(rng: &mut ChaCha8Rng) -> f64 {
        let (u, v): (f64, f64) = (rng.random(), rng.random());
        (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    /// Nine versions whose true means differ by known amounts: version 8 is best by 50, the
    /// later ones regress. An episode from start `k` scores mean + d(k) + 50 · e(v, k): d is
    /// the start's difficulty (shared by every version on that seed, σ = 20), e the
    /// version's own noise.
    struct Simulator {
        means: [f64; 9],
        difficulty: Vec<f64>,
        noise: Vec<Vec<f64>>,
    }

    impl Simulator {
        const BEST: u32 = 8;

        fn new(seed: u64) -> Self {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let difficulty = (0..64).map(|_| 20.0 * normal(&mut rng)).collect();
            let noise = (0..9)
                .map(|_| (0..64).map(|_| 50.0 * normal(&mut rng)).collect())
                .collect();
            Simulator {
                means: [60.0, 130.0, 190.0, 220.0, 235.0, 250.0, 300.0, 240.0, 230.0],
                difficulty,
                noise,
            }
        }

        fn contestant(&self, version: u32, episodes: u32) -> Contestant {
            let v = (version - 2) as usize;
            Contestant {
                version,
                episodes,
                scores: (0..episodes as usize)
                    .map(|k| {
                        (
                            k as u64,
                            self.means[v] + self.difficulty[k] + self.noise[v][k],
                        )
                    })
                    .collect(),
                score: None,
            }
        }
    }

    #[test]
    fn the_race_finds_the_truly_best_version_where_the_highest_mean_of_three_does_not() {
        let validation = Validation::default();
        let rules = RaceRules {
            wanted: 3,
            max_episodes: validation.max_episodes(3),
            budget: validation.race_episodes(3, 9),
        };
        let (mut raced, mut argmax) = (0, 0);
        for seed in 0..10 {
            let simulator = Simulator::new(seed);
            let mut episodes: BTreeMap<u32, u32> = (2..=10).map(|v| (v, 3)).collect();
            // Plain argmax over the first three episodes.
            let first: Vec<Contestant> = (2..=10).map(|v| simulator.contestant(v, 3)).collect();
            let highest = first
                .iter()
                .max_by(|a, b| {
                    a.mean()
                        .unwrap_or(f64::MIN)
                        .total_cmp(&b.mean().unwrap_or(f64::MIN))
                        .then(b.version.cmp(&a.version))
                })
                .map(|c| c.version);
            argmax += u32::from(highest == Some(Simulator::BEST));
            let chosen = loop {
                let contestants: Vec<Contestant> = episodes
                    .iter()
                    .map(|(&v, &n)| simulator.contestant(v, n))
                    .collect();
                let standing = race(&contestants, &validation, rules);
                if standing.settled() {
                    break standing.best;
                }
                for (version, target) in standing.more {
                    episodes.insert(version, target);
                }
            };
            raced += u32::from(chosen == Some(Simulator::BEST));
        }
        assert!(raced >= 9, "the race chose version 8 in {raced} of 10");
        assert!(
            argmax < 9,
            "the highest mean of 3 chose version 8 in {argmax} of 10"
        );
    }
}
