//! Property tests of the decoders and validators, without a server: random bytes, and random
//! well-formed messages with wrong values in them, fed to the prost decoding of the wire
//! messages and to the project's own conversions and checks (run specs, step batches, dataset
//! chunks, names). Each verdict is compared with the rule written out here, independently of
//! the code under test: a message is accepted exactly when the rule says it is valid, and a
//! refusal names a field. `fuzz_server` sends the same kinds of input to a real server.
//!
//! Every property runs a fixed number of cases from a fixed seed ([`runner`]), so a run of
//! `cargo test` repeats the one before it, and no failure file is written anywhere.

use apprentice::domain::dataset::validate_name;
use apprentice::domain::error::check_name;
use apprentice::domain::step::check_order;
use apprentice::domain::{
    observation_from_bytes, ActionSpace, FieldError, RunSpec, Step, Transition,
};
use apprentice::proto as pb;
use apprentice::server::convert::{action_from_proto, step_from_proto};
use proptest::collection::vec;
use proptest::prelude::*;
use proptest::sample::select;
use proptest::strategy::Union;
use proptest::test_runner::{Config, RngAlgorithm, RngSeed, TestRunner};
use prost::Message;

use crate::common::*;

/// The seed of every property test of the crate (issue 13, item 12).
pub(crate) const SEED: u64 = 0x0013_0012;

/// The observation width of the runs the properties use.
pub(crate) const DIM: u32 = 3;

/// A runner of `cases` cases from [`SEED`] with the ChaCha generator; failures are not
/// persisted to files, and shrinking a failure stops after 512 steps.
pub(crate) fn runner(cases: u32) -> TestRunner {
    TestRunner::new(Config {
        cases,
        failure_persistence: None,
        rng_algorithm: RngAlgorithm::ChaCha,
        rng_seed: RngSeed::Fixed(SEED),
        max_shrink_iters: 512,
        ..Config::default()
    })
}

/// Runs `test` on `cases` values of `strategy`, failing with the smallest failing value.
pub(crate) fn check<S: Strategy>(
    cases: u32,
    strategy: S,
    test: impl Fn(S::Value) -> Result<(), TestCaseError>,
) where
    S::Value: std::fmt::Debug,
{
    if let Err(failure) = runner(cases).run(&strategy, test) {
        panic!("{failure}");
    }
}

// ---- what a client may send: mostly ordinary values, sometimes the edges ----

/// A float as a client may send it: usually in `[lo, hi]`, sometimes just outside, NaN, an
/// infinity, the largest floats or a subnormal, or any bit pattern at all.
pub(crate) fn wire_f32(lo: f32, hi: f32) -> BoxedStrategy<f32> {
    prop_oneof![
        16 => lo..=hi,
        1 => select(vec![
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            -0.0,
            1e-45,
            lo - 1e-3,
            hi + 1e-3,
        ]),
        1 => any::<f32>(),
    ]
    .boxed()
}

/// `good` most of the time when `wrong` is set, else always.
fn mostly<T: std::fmt::Debug + 'static>(
    wrong: bool,
    good: BoxedStrategy<T>,
    bad: BoxedStrategy<T>,
) -> BoxedStrategy<T> {
    if wrong {
        prop_oneof![12 => good, 1 => bad].boxed()
    } else {
        good
    }
}

/// The continuous space of [`continuous_spec`] and the discrete one of [`discrete_spec`].
pub(crate) fn test_space(discrete: bool) -> ActionSpace {
    if discrete {
        ActionSpace::Discrete { n: 3 }
    } else {
        ActionSpace::Continuous {
            low: vec![-1.0, 0.0],
            high: vec![1.0, 1.0],
        }
    }
}

/// The checked run spec of [`test_space`].
pub(crate) fn test_run_spec(discrete: bool) -> RunSpec {
    let mut spec = continuous_spec(DIM, 10, 1);
    if discrete {
        spec = pb::RunSpec {
            quota: spec.quota,
            ..discrete_spec(DIM, 3)
        };
    }
    RunSpec::try_from(spec).expect("the test spec converts")
}

/// An action of `space`; with `wrong`, sometimes of the wrong length, out of bounds, not a
/// number, or of the other kind.
pub(crate) fn wire_action(space: &ActionSpace, wrong: bool) -> BoxedStrategy<pb::Action> {
    match space {
        ActionSpace::Continuous { low, high } => {
            let good: Vec<BoxedStrategy<f32>> = low
                .iter()
                .zip(high)
                .map(|(&l, &h)| {
                    if wrong {
                        wire_f32(l, h)
                    } else {
                        (l..=h).boxed()
                    }
                })
                .collect();
            let values = mostly(
                wrong,
                good.boxed(),
                vec(wire_f32(-1.0, 1.0), 0..=low.len() + 2).boxed(),
            );
            // A continuous action's index is not read: any value goes.
            (values, any::<u32>())
                .prop_map(|(values, index)| pb::Action {
                    values,
                    index,
                    ..Default::default()
                })
                .boxed()
        }
        ActionSpace::Discrete { n } => {
            let index = mostly(
                wrong,
                (0..*n).boxed(),
                select(vec![*n, n + 1, u32::MAX]).boxed(),
            );
            let values = mostly(
                wrong,
                Just(Vec::new()).boxed(),
                vec(wire_f32(-1.0, 1.0), 1..3).boxed(),
            );
            (values, index)
                .prop_map(|(values, index)| pb::Action {
                    values,
                    index,
                    ..Default::default()
                })
                .boxed()
        }
        ActionSpace::MultiDiscrete { nvec } => {
            let good: Vec<BoxedStrategy<u32>> = nvec.iter().map(|&n| (0..n).boxed()).collect();
            let indices = mostly(
                wrong,
                good.boxed(),
                vec(any::<u32>(), 0..=nvec.len() + 1).boxed(),
            );
            indices
                .prop_map(|indices| pb::Action {
                    indices,
                    ..Default::default()
                })
                .boxed()
        }
    }
}

/// A step of a run of `space` acting under version 1; with `wrong`, any field may hold a
/// value a client should not send.
pub(crate) fn wire_step(space: &ActionSpace, wrong: bool) -> BoxedStrategy<pb::Step> {
    let dim = DIM as usize;
    let observation = mostly(
        wrong,
        if wrong {
            vec(wire_f32(-1.0, 1.0), dim).boxed()
        } else {
            vec(-1.0f32..=1.0, dim).boxed()
        },
        vec(wire_f32(-1.0, 1.0), 0..=dim + 2).boxed(),
    );
    let executed = mostly(
        wrong,
        wire_action(space, wrong).prop_map(Some).boxed(),
        Just(None).boxed(),
    );
    let optional = |action: BoxedStrategy<pb::Action>| {
        prop_oneof![1 => Just(None), 3 => action.prop_map(Some)].boxed()
    };
    let episode = mostly(
        wrong,
        (0u64..1000).boxed(),
        select(vec![i64::MAX as u64, i64::MAX as u64 + 1, u64::MAX]).boxed(),
    );
    let t = mostly(wrong, (0u32..1000).boxed(), Just(u32::MAX).boxed());
    let reward = if wrong {
        wire_f32(-10.0, 10.0)
    } else {
        (-10.0f32..=10.0).boxed()
    };
    let beta = if wrong {
        wire_f32(0.0, 1.0)
    } else {
        (0.0f32..=1.0).boxed()
    };
    let version = mostly(
        wrong,
        Just(1u32).boxed(),
        select(vec![0, 2, u32::MAX]).boxed(),
    );
    let simulator_state = mostly(
        wrong,
        prop_oneof![Just(Vec::new()), vec(-5.0f32..=5.0, 1..8)].boxed(),
        prop_oneof![
            vec(wire_f32(-5.0, 5.0), 1..8),
            Just(vec![0.0; 1024]),
            Just(vec![0.0; 1025]),
        ]
        .boxed(),
    );
    // A labeled step belongs in the dataset; `aggregate = false` with a label is wrong.
    let label_and_aggregate = mostly(
        wrong,
        prop_oneof![
            (optional(wire_action(space, wrong)), Just(None::<bool>)),
            (optional(wire_action(space, wrong)), Just(Some(true))),
            (Just(None::<pb::Action>), Just(Some(false))),
        ]
        .boxed(),
        (wire_action(space, wrong).prop_map(Some), Just(Some(false))).boxed(),
    );
    (
        (episode, t, observation, reward, beta, version),
        (
            executed,
            optional(wire_action(space, wrong)),
            label_and_aggregate,
        ),
        (simulator_state, any::<(bool, bool, bool)>()),
    )
        .prop_map(
            |(
                (episode, t, observation, reward, beta, policy_version),
                (executed_action, learner_action, (expert_label, aggregate)),
                (simulator_state, (done, expert_executed, takeover)),
            )| pb::Step {
                episode,
                t,
                observation,
                executed_action,
                learner_action,
                expert_label,
                reward,
                done,
                policy_version,
                beta,
                expert_executed,
                simulator_state,
                aggregate,
                takeover,
                observation_bytes: Vec::new(),
                frame: None,
                takeover_segment: 0,
            },
        )
        .prop_flat_map(move |step| {
            (Just(step), wire_pixels(wrong)).prop_map(|(mut step, pixels)| {
                if let Some((bytes, keep_floats)) = pixels {
                    if !keep_floats {
                        step.observation.clear();
                    }
                    step.observation_bytes = bytes;
                }
                step
            })
        })
        .boxed()
}

/// Whether a step sends its observation as uint8 bytes instead: mostly not; else DIM bytes in
/// place of the floats, or with `wrong` any length, or bytes and floats both.
fn wire_pixels(wrong: bool) -> BoxedStrategy<Option<(Vec<u8>, bool)>> {
    let dim = DIM as usize;
    let right = vec(any::<u8>(), dim).prop_map(|b| Some((b, false)));
    if wrong {
        prop_oneof![
            4 => Just(None),
            1 => right,
            1 => vec(any::<u8>(), 0..=dim + 2).prop_map(|b| Some((b, false))),
            1 => vec(any::<u8>(), 1..=dim).prop_map(|b| Some((b, true))),
        ]
        .boxed()
    } else {
        prop_oneof![3 => Just(None), 1 => right].boxed()
    }
}

/// A transition of a dataset of a run of `space`, as [`wire_step`] makes steps.
pub(crate) fn wire_transition(space: &ActionSpace, wrong: bool) -> BoxedStrategy<pb::Transition> {
    wire_step(space, wrong)
        .prop_map(|s| pb::Transition {
            episode: s.episode,
            t: s.t,
            observation: if s.observation_bytes.is_empty() {
                s.observation
            } else {
                observation_from_bytes(&s.observation_bytes)
            },
            action: s.executed_action,
            simulator_state: s.simulator_state,
        })
        .boxed()
}

/// A name as a client may send it: ordinary, blank, long, with control characters (NUL, ANSI
/// escapes, CR/LF, DEL), or any text at all.
pub(crate) fn wire_name() -> BoxedStrategy<String> {
    prop_oneof![
        4 => "[a-zA-Z0-9._-]{1,24}",
        1 => " {0,4}",
        1 => "[a-z]{0,8}[\\x00-\\x1f\\x7f\\x{80}-\\x{9f}][a-z]{0,8}",
        1 => Just("\u{1b}[31mred\u{1b}[0m".to_string()),
        1 => (95usize..110).prop_map(|n| "n".repeat(n)),
        1 => (195usize..210).prop_map(|n| "é".repeat(n)),
        1 => ".{0,16}",
    ]
    .boxed()
}

/// A valid encoding of a message with a few bytes flipped, dropped or added, or cut short, so
/// the decoder gets past the first byte and the checks behind it see odd values.
pub(crate) fn mutated(valid: Vec<u8>) -> BoxedStrategy<Vec<u8>> {
    // Mostly bytes changed in place, which keeps the message's framing more often than not.
    let how = prop_oneof![5 => Just(0u8), 1 => Just(1u8), 1 => Just(2u8), 1 => Just(3u8)];
    vec((any::<usize>(), any::<u8>(), how), 1..4)
        .prop_map(move |edits| {
            let mut bytes = valid.clone();
            for (at, byte, how) in edits {
                let at = at % (bytes.len() + 1);
                match how {
                    0 if at < bytes.len() => bytes[at] = byte,
                    1 if at < bytes.len() => {
                        bytes.remove(at);
                    }
                    2 => bytes.insert(at, byte),
                    _ => bytes.truncate(at),
                }
            }
            bytes
        })
        .boxed()
}

/// Random bytes, or a mutation of `valid`.
pub(crate) fn wire_bytes(valid: Vec<u8>) -> BoxedStrategy<Vec<u8>> {
    prop_oneof![vec(any::<u8>(), 0..256), mutated(valid)].boxed()
}

// ---- the rules, written out independently of the code under test ----

/// An action inside `space`: right kind and length, finite, within the bounds.
pub(crate) fn action_ok(action: &pb::Action, space: &ActionSpace) -> bool {
    match space {
        ActionSpace::Continuous { low, high } => {
            action.values.len() == low.len()
                && action
                    .values
                    .iter()
                    .zip(low.iter().zip(high))
                    .all(|(v, (l, h))| v.is_finite() && l <= v && v <= h)
        }
        ActionSpace::Discrete { n } => action.values.is_empty() && action.index < *n,
        ActionSpace::MultiDiscrete { nvec } => {
            action.values.is_empty()
                && action.indices.len() == nvec.len()
                && action.indices.iter().zip(nvec).all(|(i, n)| i < n)
        }
    }
}

fn finite(values: &[f32]) -> bool {
    values.iter().all(|v| v.is_finite())
}

/// A step a run of `space` at policy version `version` stores, by the rules of the README.
pub(crate) fn step_ok(step: &pb::Step, space: &ActionSpace, version: u32) -> bool {
    let labeled_ok = match &step.expert_label {
        None => true,
        Some(label) => step.aggregate != Some(false) && action_ok(label, space),
    };
    step.episode <= i64::MAX as u64
        && if step.observation_bytes.is_empty() {
            step.observation.len() == DIM as usize && finite(&step.observation)
        } else {
            step.observation.is_empty() && step.observation_bytes.len() == DIM as usize
        }
        && step
            .executed_action
            .as_ref()
            .is_some_and(|a| action_ok(a, space))
        && step
            .learner_action
            .as_ref()
            .is_none_or(|a| action_ok(a, space))
        && labeled_ok
        && step.simulator_state.len() <= 1024
        && finite(&step.simulator_state)
        && step.reward.is_finite()
        && (0.0..=1.0).contains(&step.beta)
        && (1..=version).contains(&step.policy_version)
}

/// Steps of one batch move forward: a later episode, or a later t in the same one.
pub(crate) fn order_ok(steps: &[pb::Step]) -> bool {
    steps
        .windows(2)
        .all(|w| (w[0].episode, w[0].t) < (w[1].episode, w[1].t))
}

/// A transition a dataset of a run of `space` stores.
pub(crate) fn transition_ok(t: &pb::Transition, space: &ActionSpace) -> bool {
    t.episode <= i64::MAX as u64
        && t.observation.len() == DIM as usize
        && finite(&t.observation)
        && t.action.as_ref().is_some_and(|a| action_ok(a, space))
        && t.simulator_state.len() <= 1024
        && finite(&t.simulator_state)
}

/// A dataset name: 1 to 100 letters, digits, '-', '_' or '.'.
pub(crate) fn dataset_name_ok(name: &str) -> bool {
    (1..=100).contains(&name.len())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
}

/// A stored and logged name: not blank, at most `max` characters, none of them a control
/// character.
pub(crate) fn name_ok(name: &str, max: usize) -> bool {
    !name.trim().is_empty() && name.chars().count() <= max && !name.chars().any(char::is_control)
}

// ---- the code under test, as the server runs it ----

/// A step as `StreamSteps` reads and checks it against a run at version 1.
pub(crate) fn judge_step(step: pb::Step, spec: &RunSpec) -> Result<Step, FieldError> {
    let step = step_from_proto(step, &spec.action_space)?;
    step.validate(spec, 1)?;
    Ok(step)
}

/// A transition as `UploadDataset` reads and checks it.
fn judge_transition(t: pb::Transition, spec: &RunSpec) -> Result<Transition, FieldError> {
    let action = t
        .action
        .as_ref()
        .ok_or_else(|| FieldError::new("action", "is required"))?;
    let action = action_from_proto(action, &spec.action_space).map_err(|e| e.within("action"))?;
    let transition = Transition {
        episode: t.episode,
        t: t.t,
        observation: t.observation,
        action,
        simulator_state: t.simulator_state,
    };
    transition.validate(spec)?;
    Ok(transition)
}

/// A spec as `CreateRun` reads and checks it (the conversion, then every check that needs no
/// store), with field paths inside the spec.
pub(crate) fn judge_spec(spec: pb::RunSpec) -> Result<RunSpec, FieldError> {
    let spec = RunSpec::try_from(spec)?;
    apprentice::envs::validate_spec(&spec)?;
    Ok(spec)
}

/// The fields of a step, the first part of every field path a step's refusal names.
const STEP_FIELDS: [&str; 10] = [
    "episode",
    "observation",
    "observation_bytes",
    "executed_action",
    "learner_action",
    "expert_label",
    "simulator_state",
    "reward",
    "beta",
    "policy_version",
];

fn names_a_step_field(err: &FieldError) -> bool {
    STEP_FIELDS.iter().any(|f| {
        err.field == *f
            || err.field.starts_with(&format!("{f}."))
            || err.field.starts_with(&format!("{f}["))
    })
}

/// A refusal a client can act on: it names a field, and its message is short even when the
/// value was not.
fn refusal_is_readable(err: &FieldError) -> Result<(), TestCaseError> {
    prop_assert!(!err.field.is_empty(), "no field named: {err}");
    prop_assert!(err.to_string().len() < 1024, "a long refusal: {err}");
    Ok(())
}

// ---- the properties ----

#[test]
fn generated_steps_are_stored_exactly_when_the_step_rules_allow_them() {
    let case = any::<bool>().prop_flat_map(|discrete| {
        let space = test_space(discrete);
        (Just(discrete), wire_step(&space, true))
    });
    check(2048, case, |(discrete, step)| {
        let spec = test_run_spec(discrete);
        let expected = step_ok(&step, &spec.action_space, 1);
        match judge_step(step.clone(), &spec) {
            Ok(_) => prop_assert!(expected, "accepted a step the rules refuse: {step:?}"),
            Err(err) => {
                prop_assert!(!expected, "refused a valid step ({err}): {step:?}");
                refusal_is_readable(&err)?;
                prop_assert!(names_a_step_field(&err), "{err}");
            }
        }
        Ok(())
    });
}

#[test]
fn random_bytes_as_a_step_batch_are_refused_or_judged_by_the_step_rules() {
    let case = any::<bool>().prop_flat_map(|discrete| {
        let space = test_space(discrete);
        let bytes = vec(wire_step(&space, false), 1..4).prop_flat_map(|steps| {
            let valid = pb::StepBatch {
                session_id: "ses-0123456789abcdef".into(),
                sequence: 1,
                steps,
            };
            wire_bytes(valid.encode_to_vec())
        });
        (Just(discrete), bytes)
    });
    check(2048, case, |(discrete, bytes)| {
        let Ok(batch) = pb::StepBatch::decode(bytes.as_slice()) else {
            // The server answers INVALID_ARGUMENT (`fuzz_server` checks it).
            return Ok(());
        };
        let spec = test_run_spec(discrete);
        let mut stored = Vec::new();
        for step in &batch.steps {
            let expected = step_ok(step, &spec.action_space, 1);
            match judge_step(step.clone(), &spec) {
                Ok(step) => {
                    prop_assert!(expected, "accepted a step the rules refuse: {step:?}");
                    stored.push(step);
                }
                Err(err) => {
                    prop_assert!(!expected, "refused a valid step ({err}): {step:?}");
                    refusal_is_readable(&err)?;
                }
            }
        }
        if stored.len() == batch.steps.len() {
            let order = check_order(&stored, None);
            prop_assert_eq!(order.is_ok(), order_ok(&batch.steps), "{:?}", order);
        }
        Ok(())
    });
}

#[test]
fn random_bytes_as_a_dataset_chunk_are_refused_or_judged_by_the_dataset_rules() {
    let chunk = |name: String, transitions: Vec<pb::Transition>| pb::DatasetChunk {
        run_id: "run-0123456789ab".into(),
        name,
        kind: pb::DatasetKind::Expert as i32,
        transitions,
    };
    let case = any::<bool>().prop_flat_map(move |discrete| {
        let space = test_space(discrete);
        let mutated = vec(wire_transition(&space, false), 1..4).prop_flat_map(move |transitions| {
            wire_bytes(chunk("demos-1".into(), transitions).encode_to_vec())
        });
        let wrong = (wire_name(), vec(wire_transition(&space, true), 0..4))
            .prop_map(move |(name, transitions)| chunk(name, transitions).encode_to_vec());
        (Just(discrete), prop_oneof![mutated, wrong])
    });
    check(2048, case, |(discrete, bytes)| {
        let Ok(chunk) = pb::DatasetChunk::decode(bytes.as_slice()) else {
            return Ok(());
        };
        let spec = test_run_spec(discrete);
        let named = validate_name(&chunk.name);
        prop_assert_eq!(
            named.is_ok(),
            dataset_name_ok(&chunk.name),
            "{:?}",
            chunk.name
        );
        if let Err(err) = named {
            refusal_is_readable(&err)?;
        }
        for t in chunk.transitions {
            let expected = transition_ok(&t, &spec.action_space);
            match judge_transition(t.clone(), &spec) {
                Ok(_) => prop_assert!(expected, "accepted a transition the rules refuse: {t:?}"),
                Err(err) => {
                    prop_assert!(!expected, "refused a valid transition ({err}): {t:?}");
                    refusal_is_readable(&err)?;
                }
            }
        }
        Ok(())
    });
}

#[test]
fn names_that_are_stored_or_logged_are_accepted_exactly_when_short_and_printable() {
    check(
        2048,
        (wire_name(), select(vec![64usize, 100, 200])),
        |(name, max)| {
            let verdict = check_name("worker", &name, max);
            prop_assert_eq!(verdict.is_ok(), name_ok(&name, max), "{:?}", name);
            if let Err(err) = verdict {
                refusal_is_readable(&err)?;
                prop_assert_eq!(err.field, "worker");
                // The refusal says why without repeating a control character raw.
                prop_assert!(
                    !err.message.chars().any(char::is_control),
                    "{:?}",
                    err.message
                );
            }
            Ok(())
        },
    );
}

/// A valid spec to change: [`continuous_spec`] with a quota the properties never meet.
fn base_spec() -> pb::RunSpec {
    continuous_spec(DIM, 1000, 2)
}

/// A spec with `set` applied to [`base_spec`].
fn with(set: impl FnOnce(&mut pb::RunSpec)) -> pb::RunSpec {
    let mut spec = base_spec();
    set(&mut spec);
    spec
}

/// An i32 that is no value of the enum `E`.
fn not_a_value_of<E: TryFrom<i32>>() -> BoxedStrategy<i32> {
    prop_oneof![Just(-1), Just(i32::MAX), Just(i32::MIN), any::<i32>()]
        .prop_filter("a value the enum does not know", |v| {
            E::try_from(*v).is_err()
        })
        .boxed()
}

/// A float that is not finite or not above zero.
fn not_positive() -> BoxedStrategy<f64> {
    prop_oneof![
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(0.0),
        Just(-0.0),
        -1e300..=0.0,
    ]
    .boxed()
}

/// A float that is not a probability.
fn not_a_probability() -> BoxedStrategy<f64> {
    prop_oneof![
        Just(f64::NAN),
        Just(f64::INFINITY),
        -1e30..-1e-9,
        1.000_001..1e30,
    ]
    .boxed()
}

fn continuous_bounds(low: Vec<f32>, high: Vec<f32>) -> Option<pb::ActionSpace> {
    Some(pb::ActionSpace {
        kind: Some(pb::action_space::Kind::Continuous(pb::ContinuousSpace {
            low,
            high,
        })),
    })
}

/// Well-formed specs with one wrong value, each with the field its refusal must name.
pub(crate) fn wrong_specs() -> impl Strategy<Value = (&'static str, pb::RunSpec)> {
    use pb::beta_schedule::Kind as B;
    let arms: Vec<BoxedStrategy<(&'static str, pb::RunSpec)>> = vec![
        wire_name()
            .prop_filter("a bad name", |n| !name_ok(n, 200))
            .prop_map(|n| ("name", with(|s| s.name = n)))
            .boxed(),
        prop_oneof![Just(0u32), (1u32 << 16) + 1..=u32::MAX]
            .prop_map(|d| ("observation_dim", with(|s| s.observation_dim = d)))
            .boxed(),
        (0usize..2, wire_f32(-1.0, 1.0))
            .prop_filter("not finite", |(_, v)| !v.is_finite())
            .prop_map(|(k, v)| {
                let mut low = vec![-1.0, 0.0];
                low[k] = v;
                let field = ["action_space.low[0]", "action_space.low[1]"][k];
                (
                    field,
                    with(|s| s.action_space = continuous_bounds(low, vec![1.0, 1.0])),
                )
            })
            .boxed(),
        (0.001f32..10.0)
            .prop_map(|gap| {
                let bounds = continuous_bounds(vec![-1.0, 1.0 + gap], vec![1.0, 1.0]);
                ("action_space.low[1]", with(|s| s.action_space = bounds))
            })
            .boxed(),
        (0usize..5)
            .prop_filter("another length", |n| *n != 2)
            .prop_map(|n| {
                let bounds = continuous_bounds(vec![-1.0, 0.0], vec![1.0; n]);
                ("action_space.high", with(|s| s.action_space = bounds))
            })
            .boxed(),
        prop_oneof![Just(0usize), 1025usize..1100]
            .prop_map(|n| {
                let bounds = continuous_bounds(vec![0.0; n], vec![1.0; n]);
                ("action_space.low", with(|s| s.action_space = bounds))
            })
            .boxed(),
        Just((
            "action_space",
            with(|s| s.action_space = Some(pb::ActionSpace { kind: None })),
        ))
        .boxed(),
        prop_oneof![Just(0u32), Just(1), 65_537..=u32::MAX]
            .prop_map(|n| {
                let spec = with(|s| {
                    *s = discrete_spec(DIM, n);
                });
                ("action_space.n", spec)
            })
            .boxed(),
        prop_oneof![Just(0), not_a_value_of::<pb::Algorithm>()]
            .prop_map(|v| ("algorithm", with(|s| s.algorithm = v)))
            .boxed(),
        not_a_value_of::<pb::ExpertKind>()
            .prop_map(|v| {
                let spec = with(|s| s.labeling.get_or_insert_with(Default::default).expert = v);
                ("labeling.expert", spec)
            })
            .boxed(),
        not_a_value_of::<pb::QueueOrder>()
            .prop_map(|v| {
                let spec = with(|s| s.labeling.get_or_insert_with(Default::default).order = v);
                ("labeling.order", spec)
            })
            .boxed(),
        not_a_value_of::<pb::RewardUpdate>()
            .prop_map(|v| {
                let spec = with(|s| s.irl.get_or_insert_with(Default::default).reward_update = v);
                ("irl.reward_update", spec)
            })
            .boxed(),
        not_a_value_of::<pb::RewardClass>()
            .prop_map(|v| {
                let spec = with(|s| s.irl.get_or_insert_with(Default::default).reward_class = v);
                ("irl.reward_class", spec)
            })
            .boxed(),
        not_positive()
            .prop_map(|lambda| {
                let spec = with(|s| {
                    s.learner = Some(pb::Learner {
                        kind: Some(pb::learner::Kind::Ridge(pb::RidgeLearner {
                            lambda: Some(lambda),
                            standardize: None,
                        })),
                    })
                });
                ("learner.lambda", spec)
            })
            .boxed(),
        prop_oneof![Just(0u32), 10_001..=u32::MAX]
            .prop_map(|n| ("iterations", with(|s| s.iterations = n)))
            .boxed(),
        Just((
            "quota",
            with(|s| {
                s.quota = Some(pb::Quota {
                    episodes: 0,
                    steps: 0,
                })
            }),
        ))
        .boxed(),
        (100_000_001u32..=u32::MAX)
            .prop_map(|n| {
                let spec = with(|s| s.quota.get_or_insert_with(Default::default).steps = n);
                ("quota.steps", spec)
            })
            .boxed(),
        (10_000_001u32..=u32::MAX)
            .prop_map(|n| {
                let spec = with(|s| s.quota.get_or_insert_with(Default::default).episodes = n);
                ("quota.episodes", spec)
            })
            .boxed(),
        prop_oneof![Just(0u32), 4097..=u32::MAX]
            .prop_map(|features| {
                let spec = with(|s| {
                    s.feature_map = Some(pb::FeatureMapSpec {
                        kind: Some(pb::feature_map_spec::Kind::RandomFourier(
                            pb::RandomFourierSpec {
                                features,
                                bandwidth: 1.0,
                                seed: 1,
                            },
                        )),
                    })
                });
                ("feature_map.features", spec)
            })
            .boxed(),
        not_positive()
            .prop_map(|bandwidth| {
                let spec = with(|s| {
                    s.feature_map = Some(pb::FeatureMapSpec {
                        kind: Some(pb::feature_map_spec::Kind::RandomFourier(
                            pb::RandomFourierSpec {
                                features: 16,
                                bandwidth,
                                seed: 1,
                            },
                        )),
                    })
                });
                ("feature_map.bandwidth", spec)
            })
            .boxed(),
        (1001u32..=u32::MAX)
            .prop_map(|n| {
                (
                    "evaluation_episodes",
                    with(|s| s.evaluation_episodes = Some(n)),
                )
            })
            .boxed(),
        (33u32..=u32::MAX)
            .prop_map(|n| ("ensemble", with(|s| s.ensemble = n)))
            .boxed(),
        not_a_probability()
            .prop_map(|v| {
                let beta = Some(pb::BetaSchedule {
                    kind: Some(B::Constant(pb::ConstantBeta { beta: v as f32 })),
                });
                ("beta.beta", with(|s| s.beta = beta))
            })
            .boxed(),
        not_a_probability()
            .prop_map(|v| {
                let beta = Some(pb::BetaSchedule {
                    kind: Some(B::Exponential(pb::ExponentialBeta { p: v as f32 })),
                });
                ("beta.p", with(|s| s.beta = beta))
            })
            .boxed(),
        Just((
            "beta.iterations",
            with(|s| {
                s.beta = Some(pb::BetaSchedule {
                    kind: Some(B::Linear(pb::LinearBeta { iterations: 0 })),
                })
            }),
        ))
        .boxed(),
        "[a-z][a-z-]{0,11}"
            .prop_filter("not a built-in environment", |n| {
                !apprentice::envs::KNOWN_ENVS.contains(&n.as_str())
            })
            .prop_map(|name| {
                let spec = with(|s| {
                    s.environment = Some(pb::Environment {
                        name,
                        ..Default::default()
                    })
                });
                ("environment.name", spec)
            })
            .boxed(),
        (100_001u32..=u32::MAX)
            .prop_map(|horizon| {
                let spec = with(|s| {
                    s.environment = Some(pb::Environment {
                        name: "cartpole".into(),
                        horizon,
                        ..Default::default()
                    })
                });
                ("environment.horizon", spec)
            })
            .boxed(),
        prop_oneof![
            Just(String::new()),
            Just("ftp://expert.example".to_string()),
            Just("http://".to_string()),
            "[a-z]{1,12}",
            (2040usize..2100).prop_map(|n| format!("http://e.example/{}", "p".repeat(n))),
        ]
        .prop_map(|url| {
            let spec = with(|s| {
                s.labeling = Some(pb::Labeling {
                    expert: pb::ExpertKind::Webhook as i32,
                    webhook: Some(pb::Webhook {
                        url,
                        batch: 0,
                        timeout_ms: 0,
                    }),
                    ..Default::default()
                })
            });
            ("labeling.webhook.url", spec)
        })
        .boxed(),
        Just((
            "labeling.webhook",
            with(|s| {
                s.labeling = Some(pb::Labeling {
                    webhook: Some(pb::Webhook {
                        url: "http://expert.example".into(),
                        batch: 0,
                        timeout_ms: 0,
                    }),
                    ..Default::default()
                })
            }),
        ))
        .boxed(),
        prop_oneof![Just(0u32), 100_000_001..=u32::MAX]
            .prop_map(|n| {
                let spec = with(|s| {
                    s.labeling
                        .get_or_insert_with(Default::default)
                        .budget_per_iteration = Some(n)
                });
                ("labeling.budget_per_iteration", spec)
            })
            .boxed(),
        prop_oneof![Just(0u32), 604_801..=u32::MAX]
            .prop_map(|n| {
                let spec = with(|s| {
                    s.labeling
                        .get_or_insert_with(Default::default)
                        .fit_deadline_seconds = Some(n)
                });
                ("labeling.fit_deadline_seconds", spec)
            })
            .boxed(),
        prop_oneof![not_positive(), 1.000_001f64..1e30]
            .prop_map(|v| {
                let spec =
                    with(|s| s.options.get_or_insert_with(Default::default).smile_alpha = Some(v));
                ("options.smile_alpha", spec)
            })
            .boxed(),
        prop_oneof![not_positive(), 1.0f64..1e30]
            .prop_map(|v| {
                let spec = with(|s| {
                    s.options
                        .get_or_insert_with(Default::default)
                        .query_fraction = Some(v)
                });
                ("options.query_fraction", spec)
            })
            .boxed(),
        Just((
            "options.forward_steps_per_part",
            with(|s| {
                s.options
                    .get_or_insert_with(Default::default)
                    .forward_steps_per_part = Some(0)
            }),
        ))
        .boxed(),
        prop_oneof![0u32..10, 1_000_001..=u32::MAX]
            .prop_map(|n| {
                let spec =
                    with(|s| s.options.get_or_insert_with(Default::default).query_window = Some(n));
                ("options.query_window", spec)
            })
            .boxed(),
        not_positive()
            .prop_map(|bound| {
                let spec = with(|s| s.irl.get_or_insert_with(Default::default).bound = Some(bound));
                ("irl.bound", spec)
            })
            .boxed(),
        (1025u32..=u32::MAX)
            .prop_map(|h| {
                let spec = with(|s| s.irl.get_or_insert_with(Default::default).mlp_hidden = h);
                ("irl.mlp_hidden", spec)
            })
            .boxed(),
        not_a_probability()
            .prop_map(|w| {
                let spec =
                    with(|s| s.irl.get_or_insert_with(Default::default).expert_weight = Some(w));
                ("irl.expert_weight", spec)
            })
            .boxed(),
        (1025u32..=u32::MAX)
            .prop_map(|h| {
                let spec = with(|s| {
                    s.irl
                        .get_or_insert_with(Default::default)
                        .ppo
                        .get_or_insert_with(Default::default)
                        .hidden = h
                });
                ("irl.ppo.hidden", spec)
            })
            .boxed(),
        prop_oneof![
            vec(Just(16u32), 9..12),
            (
                vec(1u32..64, 0..3),
                prop_oneof![Just(0u32), 4097..=u32::MAX]
            )
                .prop_map(|(mut hidden, bad)| {
                    hidden.push(bad);
                    hidden
                }),
        ]
        .prop_map(|hidden| {
            let spec = with(|s| {
                s.learner = Some(pb::Learner {
                    kind: Some(pb::learner::Kind::Mlp(pb::NeuralLearner {
                        hidden,
                        ..Default::default()
                    })),
                })
            });
            ("learner", spec)
        })
        .boxed(),
    ];
    Union::new(arms)
}

#[test]
fn a_spec_with_one_wrong_value_is_refused_naming_that_field() {
    check(1024, wrong_specs(), |(field, spec)| {
        match judge_spec(spec.clone()) {
            Ok(_) => {
                return Err(TestCaseError::fail(format!(
                    "accepted a spec with a wrong {field}: {spec:?}"
                )))
            }
            Err(err) => {
                refusal_is_readable(&err)?;
                prop_assert_eq!(&err.field, field, "{}", err);
            }
        }
        Ok(())
    });
}

/// Specs that follow every rule: the base with its numbers drawn from their whole ranges.
pub(crate) fn valid_specs() -> impl Strategy<Value = pb::RunSpec> {
    (
        "[a-zA-Z0-9][a-zA-Z0-9 ._-]{0,40}",
        1u32..=64,
        vec((-1e6f32..1e6, 0.0f32..1e6), 1..6),
        (1u32..=12, 1u32..=10_000, any::<u64>()),
        (0u32..=10_000_000, 0u32..=100_000_000),
        prop_oneof![Just(None), (1e-12f64..1e12).prop_map(Some)],
        prop_oneof![Just(None), (0.0f64..=1.0).prop_map(Some)],
    )
        .prop_filter(
            "a quota to wait for",
            |(_, _, _, _, (episodes, steps), _, _)| *episodes > 0 || *steps > 0,
        )
        .prop_map(
            |(name, dim, bounds, (algorithm, iterations, seed), (episodes, steps), lambda, w)| {
                let (low, high) = bounds.iter().map(|&(l, width)| (l, l + width)).unzip();
                with(|s| {
                    s.name = name;
                    s.observation_dim = dim;
                    s.action_space = continuous_bounds(low, high);
                    s.algorithm = algorithm as i32;
                    s.iterations = iterations;
                    s.seed = seed;
                    s.quota = Some(pb::Quota { episodes, steps });
                    s.learner = Some(pb::Learner {
                        kind: Some(pb::learner::Kind::Ridge(pb::RidgeLearner {
                            lambda,
                            standardize: None,
                        })),
                    });
                    s.irl.get_or_insert_with(Default::default).expert_weight = w;
                    // The query-efficient algorithm measures disagreement between members.
                    if s.algorithm == pb::Algorithm::QueryEfficient as i32 {
                        s.ensemble = 2;
                    }
                })
            },
        )
}

#[test]
fn a_spec_that_follows_the_rules_is_accepted_and_reads_back_as_itself() {
    check(512, valid_specs(), |spec| {
        let checked = judge_spec(spec.clone());
        prop_assert!(checked.is_ok(), "{:?}: {spec:?}", checked);
        // What the server serves back (GetRun, ListRuns) re-creates the same run, which
        // `if_absent` relies on.
        let checked = checked.expect("checked above");
        let served = pb::RunSpec::from(&checked);
        prop_assert_eq!(judge_spec(served), Ok(checked));
        Ok(())
    });
}

#[test]
fn random_bytes_as_a_create_run_request_are_refused_or_judged_without_panic() {
    let valid = pb::CreateRunRequest {
        spec: Some(base_spec()),
        if_absent: false,
    }
    .encode_to_vec();
    check(4096, wire_bytes(valid), |bytes| {
        let Ok(request) = pb::CreateRunRequest::decode(bytes.as_slice()) else {
            return Ok(());
        };
        let Some(spec) = request.spec else {
            return Ok(());
        };
        match judge_spec(spec) {
            Err(err) => refusal_is_readable(&err)?,
            Ok(checked) => {
                let served = pb::RunSpec::from(&checked);
                prop_assert_eq!(judge_spec(served), Ok(checked));
            }
        }
        Ok(())
    });
}
