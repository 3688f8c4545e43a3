//! Property tests against a real server, one server per property: random bytes and generated
//! messages with wrong values as the requests of every gRPC method that reads one, generated
//! step batches, and random or wrong JSON bodies for the HTTP routes that read one. Every answer is a client error (4xx,
//! INVALID_ARGUMENT and its kin), never a server error (5xx, INTERNAL, UNKNOWN); a request is
//! accepted only when the rule says it is valid; and a refused request stores nothing: every
//! table of the SQLite file holds as many rows after it as before, and the labeling queue is
//! as it was. The cases come from the fixed seed of [`crate::fuzz::runner`].

use std::collections::BTreeMap;
use std::future::Future;

use apprentice::domain::{ActionSpace, RunSpec};
use apprentice::proto as pb;
use proptest::collection::vec;
use proptest::prelude::*;
use proptest::sample::select;
use proptest::strategy::Union;
use prost::Message;
use serde_json::{json, Value};
use sqlx::sqlite::{SqliteConnectOptions, SqlitePool, SqlitePoolOptions};
use tonic::{Code, Status};

use crate::common::*;
use crate::fuzz::*;
use crate::hostile::{raw_stream, raw_unary};

/// A server for one property, on a runtime of its own that outlives the cases (proptest runs
/// them one after the other on the test's thread).
struct Fixture {
    rt: tokio::runtime::Runtime,
    app: TestApp,
    rows: RowCounter,
    _dir: tempfile::TempDir,
}

impl Fixture {
    fn start() -> Self {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("a runtime");
        let dir = tempfile::tempdir().expect("a temp dir");
        let app = rt.block_on(spawn_app_in(dir.path(), 4096));
        let db = dir.path().join(apprentice::store::DATABASE_FILE);
        let rows = rt.block_on(RowCounter::open(&db));
        Fixture {
            rt,
            app,
            rows,
            _dir: dir,
        }
    }

    fn block_on<F: Future>(&self, future: F) -> F::Output {
        self.rt.block_on(future)
    }

    fn stop(self) {
        self.rt
            .block_on(self.app.server.shutdown())
            .expect("clean shutdown");
    }
}

/// Counts the rows of every table of the server's SQLite file, through a read-only
/// connection of its own.
struct RowCounter {
    pool: SqlitePool,
    sql: String,
}

impl RowCounter {
    async fn open(path: &std::path::Path) -> Self {
        let options = SqliteConnectOptions::new().filename(path).read_only(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options)
            .await
            .expect("the database opens read-only");
        let tables: Vec<String> = sqlx::query_scalar(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name",
        )
        .fetch_all(&pool)
        .await
        .expect("the tables list");
        assert!(
            tables.len() > 5,
            "the migrations made the tables: {tables:?}"
        );
        let sql = tables
            .iter()
            .map(|t| format!("SELECT '{t}', COUNT(*) FROM \"{t}\""))
            .collect::<Vec<_>>()
            .join(" UNION ALL ");
        RowCounter { pool, sql }
    }

    async fn counts(&self) -> BTreeMap<String, i64> {
        sqlx::query_as::<_, (String, i64)>(&self.sql)
            .fetch_all(&self.pool)
            .await
            .expect("the counts")
            .into_iter()
            .collect()
    }
}

/// The codes of a request that was wrong, as opposed to a server that failed.
const CLIENT_CODES: [Code; 7] = [
    Code::InvalidArgument,
    Code::NotFound,
    Code::FailedPrecondition,
    Code::AlreadyExists,
    Code::ResourceExhausted,
    Code::OutOfRange,
    Code::Aborted,
];

/// The gRPC methods that read a message from the client.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Method {
    CreateRun,
    GetRun,
    OpenSession,
    StreamSteps,
    UploadDataset,
    DeleteDataset,
    GetPolicy,
    Act,
    Reward,
    SampleResets,
}

impl Method {
    const ALL: [Method; 10] = [
        Method::CreateRun,
        Method::GetRun,
        Method::OpenSession,
        Method::StreamSteps,
        Method::UploadDataset,
        Method::DeleteDataset,
        Method::GetPolicy,
        Method::Act,
        Method::Reward,
        Method::SampleResets,
    ];

    fn path(self) -> &'static str {
        match self {
            Method::CreateRun => "/apprentice.v1.Runs/CreateRun",
            Method::GetRun => "/apprentice.v1.Runs/GetRun",
            Method::OpenSession => "/apprentice.v1.Rollouts/OpenSession",
            Method::StreamSteps => "/apprentice.v1.Rollouts/StreamSteps",
            Method::UploadDataset => "/apprentice.v1.Rewards/UploadDataset",
            Method::DeleteDataset => "/apprentice.v1.Rewards/DeleteDataset",
            Method::GetPolicy => "/apprentice.v1.Policies/GetPolicy",
            Method::Act => "/apprentice.v1.Policies/Act",
            Method::Reward => "/apprentice.v1.Rewards/Reward",
            Method::SampleResets => "/apprentice.v1.Rewards/SampleResets",
        }
    }

    /// The request message, as a refusal of bytes that are not one names it.
    fn request(self) -> &'static str {
        match self {
            Method::CreateRun => "apprentice.v1.CreateRunRequest",
            Method::GetRun => "apprentice.v1.GetRunRequest",
            Method::OpenSession => "apprentice.v1.OpenSessionRequest",
            Method::StreamSteps => "apprentice.v1.StepBatch",
            Method::UploadDataset => "apprentice.v1.DatasetChunk",
            Method::DeleteDataset => "apprentice.v1.DeleteDatasetRequest",
            Method::GetPolicy => "apprentice.v1.GetPolicyRequest",
            Method::Act => "apprentice.v1.ActRequest",
            Method::Reward => "apprentice.v1.RewardRequest",
            Method::SampleResets => "apprentice.v1.SampleResetsRequest",
        }
    }

    fn decodes(self, bytes: &[u8]) -> bool {
        match self {
            Method::CreateRun => pb::CreateRunRequest::decode(bytes).is_ok(),
            Method::GetRun => pb::GetRunRequest::decode(bytes).is_ok(),
            Method::OpenSession => pb::OpenSessionRequest::decode(bytes).is_ok(),
            Method::StreamSteps => pb::StepBatch::decode(bytes).is_ok(),
            Method::UploadDataset => pb::DatasetChunk::decode(bytes).is_ok(),
            Method::DeleteDataset => pb::DeleteDatasetRequest::decode(bytes).is_ok(),
            Method::GetPolicy => pb::GetPolicyRequest::decode(bytes).is_ok(),
            Method::Act => pb::ActRequest::decode(bytes).is_ok(),
            Method::Reward => pb::RewardRequest::decode(bytes).is_ok(),
            Method::SampleResets => pb::SampleResetsRequest::decode(bytes).is_ok(),
        }
    }

    /// Whether an accepted call may store something.
    fn writes(self) -> bool {
        matches!(
            self,
            Method::CreateRun
                | Method::OpenSession
                | Method::StreamSteps
                | Method::UploadDataset
                | Method::DeleteDataset
        )
    }

    /// A valid request of the method on `run_id` (and `session_id`), for mutations.
    fn valid(self, run_id: &str, session_id: &str) -> Vec<u8> {
        let run_id = run_id.to_string();
        match self {
            Method::CreateRun => pb::CreateRunRequest {
                spec: Some(continuous_spec(DIM, 100_000_000, 1)),
                if_absent: false,
            }
            .encode_to_vec(),
            Method::GetRun => pb::GetRunRequest { run_id }.encode_to_vec(),
            Method::OpenSession => pb::OpenSessionRequest {
                run_id,
                worker: "fuzz".into(),
                session_id: String::new(),
            }
            .encode_to_vec(),
            Method::StreamSteps => batch(session_id, 1, steps(1, 0, 3, DIM, 1)).encode_to_vec(),
            Method::UploadDataset => pb::DatasetChunk {
                run_id,
                name: "uploaded".into(),
                kind: pb::DatasetKind::Expert as i32,
                transitions: vec![pb::Transition {
                    episode: 1,
                    t: 0,
                    observation: vec![0.1; DIM as usize],
                    action: Some(continuous(&[0.0, 0.5])),
                    simulator_state: Vec::new(),
                }],
            }
            .encode_to_vec(),
            Method::DeleteDataset => pb::DeleteDatasetRequest {
                run_id,
                name: "demos".into(),
            }
            .encode_to_vec(),
            Method::GetPolicy => pb::GetPolicyRequest {
                run_id,
                known_version: 0,
                version: 1,
            }
            .encode_to_vec(),
            Method::Act => pb::ActRequest {
                run_id,
                observations: vec![0.5; 2 * DIM as usize],
                draw: 0.5,
                ..Default::default()
            }
            .encode_to_vec(),
            Method::Reward => pb::RewardRequest {
                run_id,
                observations: vec![0.5; DIM as usize],
                actions: vec![continuous(&[0.0, 0.5])],
                version: 0,
            }
            .encode_to_vec(),
            Method::SampleResets => pb::SampleResetsRequest {
                run_id,
                n: 4,
                distribution: pb::ResetDistribution::Expert as i32,
                expert_weight: Some(0.5),
                seed: 1,
                roll_in: false,
            }
            .encode_to_vec(),
        }
    }
}

/// An id as a client may name one: the real one, or any name, a long one among them.
fn wire_id(real: &str) -> BoxedStrategy<String> {
    prop_oneof![
        2 => Just(real.to_string()),
        2 => wire_name(),
        1 => (65usize..2000).prop_map(|n| "r".repeat(n)),
    ]
    .boxed()
}

/// A version as a client may ask for one.
fn wire_version() -> BoxedStrategy<u32> {
    select(vec![0, 1, 2, u32::MAX]).boxed()
}

/// A well-formed request of `method` with its fields drawn from what a client may send, on
/// `run_id` and `session_id` or on ids that name nothing.
fn wire_request(method: Method, run_id: &str, session_id: &str) -> BoxedStrategy<Vec<u8>> {
    let space = test_space(false);
    let run = wire_id(run_id);
    match method {
        Method::CreateRun => (
            prop_oneof![wrong_specs().prop_map(|(_, s)| s), valid_specs()],
            any::<bool>(),
        )
            .prop_map(|(spec, if_absent)| {
                pb::CreateRunRequest {
                    spec: Some(spec),
                    if_absent,
                }
                .encode_to_vec()
            })
            .boxed(),
        Method::GetRun => run
            .prop_map(|run_id| pb::GetRunRequest { run_id }.encode_to_vec())
            .boxed(),
        Method::OpenSession => (run, wire_name(), wire_id(session_id))
            .prop_map(|(run_id, worker, session_id)| {
                pb::OpenSessionRequest {
                    run_id,
                    worker,
                    session_id,
                }
                .encode_to_vec()
            })
            .boxed(),
        Method::StreamSteps => (
            wire_id(session_id),
            select(vec![0, 1, 2, u64::MAX]),
            vec(wire_step(&space, true), 0..4),
        )
            .prop_map(|(session_id, sequence, steps)| {
                pb::StepBatch {
                    session_id,
                    sequence,
                    steps,
                }
                .encode_to_vec()
            })
            .boxed(),
        Method::UploadDataset => (
            run,
            wire_name(),
            prop_oneof![0i32..4, any::<i32>()],
            vec(wire_transition(&space, true), 0..4),
        )
            .prop_map(|(run_id, name, kind, transitions)| {
                pb::DatasetChunk {
                    run_id,
                    name,
                    kind,
                    transitions,
                }
                .encode_to_vec()
            })
            .boxed(),
        Method::DeleteDataset => (run, prop_oneof![Just("demos".to_string()), wire_name()])
            .prop_map(|(run_id, name)| pb::DeleteDatasetRequest { run_id, name }.encode_to_vec())
            .boxed(),
        Method::GetPolicy => (run, wire_version(), wire_version())
            .prop_map(|(run_id, known_version, version)| {
                pb::GetPolicyRequest {
                    run_id,
                    known_version,
                    version,
                }
                .encode_to_vec()
            })
            .boxed(),
        Method::Act => (
            run,
            wire_version(),
            vec(wire_f32(-1.0, 1.0), 0..10),
            any::<u32>(),
            prop_oneof![
                0.0f64..1.0,
                select(vec![f64::NAN, f64::INFINITY, -0.5, 1.0, 1e300])
            ],
        )
            .prop_map(|(run_id, version, observations, t, draw)| {
                pb::ActRequest {
                    run_id,
                    version,
                    observations,
                    t,
                    draw,
                    observation_bytes: Vec::new(),
                }
                .encode_to_vec()
            })
            .boxed(),
        Method::Reward => (
            run,
            vec(wire_f32(-1.0, 1.0), 0..10),
            vec(wire_action(&space, true), 0..4),
            wire_version(),
        )
            .prop_map(|(run_id, observations, actions, version)| {
                pb::RewardRequest {
                    run_id,
                    observations,
                    actions,
                    version,
                }
                .encode_to_vec()
            })
            .boxed(),
        Method::SampleResets => (
            run,
            select(vec![0, 1, 4, 10_000, 10_001, u32::MAX]),
            -1i32..5,
            prop_oneof![
                Just(None),
                (0.0f64..=1.0).prop_map(Some),
                select(vec![f64::NAN, -0.1, 1.1, f64::INFINITY]).prop_map(Some),
            ],
            (any::<u64>(), any::<bool>()),
        )
            .prop_map(
                |(run_id, n, distribution, expert_weight, (seed, roll_in))| {
                    pb::SampleResetsRequest {
                        run_id,
                        n,
                        distribution,
                        expert_weight,
                        seed,
                        roll_in,
                    }
                    .encode_to_vec()
                },
            )
            .boxed(),
    }
}

/// Calls `method` with `frames` as its messages (a unary method gets the first); returns
/// each reply, without its content.
async fn call(app: &TestApp, method: Method, frames: Vec<Vec<u8>>) -> Vec<Result<(), Status>> {
    fn done<U>(reply: Result<U, Status>) -> Result<(), Status> {
        reply.map(|_| ())
    }
    let path = method.path();
    let first = frames.first().cloned().unwrap_or_default();
    let one = match method {
        Method::StreamSteps => {
            let replies = raw_stream::<pb::BatchAck>(app, path, frames).await;
            return replies.into_iter().map(done).collect();
        }
        Method::UploadDataset => {
            let replies = raw_stream::<pb::DatasetInfo>(app, path, frames).await;
            return replies.into_iter().map(done).collect();
        }
        Method::CreateRun | Method::GetRun => done(raw_unary::<pb::Run>(app, path, first).await),
        Method::OpenSession => done(raw_unary::<pb::OpenSessionResponse>(app, path, first).await),
        Method::DeleteDataset => {
            done(raw_unary::<pb::DeleteDatasetResponse>(app, path, first).await)
        }
        Method::GetPolicy => done(raw_unary::<pb::GetPolicyResponse>(app, path, first).await),
        Method::Act => done(raw_unary::<pb::ActResponse>(app, path, first).await),
        Method::Reward => done(raw_unary::<pb::RewardResponse>(app, path, first).await),
        Method::SampleResets => done(raw_unary::<pb::SampleResetsResponse>(app, path, first).await),
    };
    vec![one]
}

/// What `CreateRun` must answer to a request that decodes: OK when its spec follows the
/// rules (or ALREADY_EXISTS, asking `if_absent` of a name taken by another spec), else
/// INVALID_ARGUMENT.
fn create_run_answers(request: pb::CreateRunRequest) -> &'static [Code] {
    match request.spec.map(judge_spec) {
        Some(Ok(_)) if request.if_absent => &[Code::Ok, Code::AlreadyExists],
        Some(Ok(_)) => &[Code::Ok],
        _ => &[Code::InvalidArgument],
    }
}

#[test]
fn random_and_wrong_messages_on_every_grpc_method_get_a_client_error_and_store_nothing() {
    if crate::common::on_postgres(
        "random_and_wrong_messages_on_every_grpc_method_get_a_client_error_and_store_nothing",
    ) {
        return;
    }
    let fx = Fixture::start();
    let (run, session) = fx.block_on(async {
        let run = create_run(&fx.app, continuous_spec(DIM, 100_000_000, 1)).await;
        let session = open_session(&fx.app, &run.id).await;
        let upload = Method::UploadDataset.valid(&run.id, "");
        let mut demos = pb::DatasetChunk::decode(upload.as_slice()).expect("a chunk");
        demos.name = "demos".into();
        let replies = call(&fx.app, Method::UploadDataset, vec![demos.encode_to_vec()]).await;
        assert!(replies[0].is_ok(), "the dataset is stored: {replies:?}");
        (run, session)
    });
    let case = select(Method::ALL.to_vec()).prop_flat_map(|method| {
        let frames = match method {
            Method::StreamSteps | Method::UploadDataset => 1..4,
            _ => 1..2,
        };
        let valid = method.valid(&run.id, &session.session_id);
        let frame = prop_oneof![
            wire_bytes(valid),
            wire_request(method, &run.id, &session.session_id),
        ];
        (Just(method), vec(frame, frames))
    });
    check(2048, case, |(method, frames)| {
        let (before, replies, after) = fx.block_on(async {
            let before = fx.rows.counts().await;
            let replies = call(&fx.app, method, frames.clone()).await;
            (before, replies, fx.rows.counts().await)
        });
        prop_assert!(!replies.is_empty(), "no answer at all");
        for reply in &replies {
            if let Err(status) = reply {
                prop_assert!(
                    CLIENT_CODES.contains(&status.code()),
                    "{method:?} answered {status:?} to {frames:?}"
                );
                prop_assert!(status.message().len() < 1024, "{status:?}");
            }
        }
        if !method.decodes(&frames[0]) {
            let refused = replies[0].as_ref().err();
            prop_assert!(
                refused.is_some_and(|status| status.code() == Code::InvalidArgument
                    && status.message().contains(method.request())),
                "{method:?} answered {:?} to bytes that are no {}",
                replies[0],
                method.request()
            );
        } else if method == Method::CreateRun {
            let request = pb::CreateRunRequest::decode(frames[0].as_slice()).expect("decodes");
            let code = match &replies[0] {
                Ok(()) => Code::Ok,
                Err(status) => status.code(),
            };
            let allowed = create_run_answers(request);
            prop_assert!(allowed.contains(&code), "{code:?}, not one of {allowed:?}");
        }
        let accepted = replies.iter().any(Result::is_ok);
        if !(accepted && method.writes()) {
            prop_assert_eq!(before, after, "{:?} stored rows: {:?}", method, replies);
        }
        Ok(())
    });
    fx.stop();
}

/// Step batches as a worker could send them, some steps valid and some not, often in order.
fn wire_batches(space: ActionSpace) -> impl Strategy<Value = (u64, Vec<pb::Step>)> {
    let step = prop_oneof![wire_step(&space, false), wire_step(&space, true)];
    let sequence = prop_oneof![
        8 => Just(1u64),
        1 => select(vec![0, 2, 7, i64::MAX as u64, i64::MAX as u64 + 1, u64::MAX]),
    ];
    (sequence, vec(step, 0..5), any::<bool>()).prop_map(|(sequence, mut steps, sort)| {
        if sort {
            steps.sort_by_key(|s| (s.episode, s.t));
        }
        (sequence, steps)
    })
}

#[test]
fn generated_step_batches_are_acked_exactly_when_valid_and_refusals_store_nothing() {
    if crate::common::on_postgres(
        "generated_step_batches_are_acked_exactly_when_valid_and_refusals_store_nothing",
    ) {
        return;
    }
    let fx = Fixture::start();
    let runs = fx.block_on(async {
        let continuous = create_run(&fx.app, continuous_spec(DIM, 100_000_000, 1)).await;
        let mut discrete = discrete_spec(DIM, 3);
        discrete.quota = Some(pb::Quota {
            episodes: 0,
            steps: 100_000_000,
        });
        let discrete = create_run(&fx.app, discrete).await;
        [continuous.id, discrete.id]
    });
    let case = any::<bool>()
        .prop_flat_map(|discrete| (Just(discrete), wire_batches(test_space(discrete))));
    check(1024, case, |(discrete, (sequence, steps))| {
        let space = test_space(discrete);
        let valid =
            sequence == 1 && steps.iter().all(|s| step_ok(s, &space, 1)) && order_ok(&steps);
        let run_id = &runs[usize::from(discrete)];
        let (before, replies, after) = fx.block_on(async {
            // A new session each case, so each batch is its session's first.
            let session = open_session(&fx.app, run_id).await;
            let before = fx.rows.counts().await;
            let sent = batch(&session.session_id, sequence, steps.clone());
            let replies = stream(&fx.app, vec![sent]).await;
            (before, replies, fx.rows.counts().await)
        });
        prop_assert_eq!(replies.len(), 1, "one answer: {:?}", replies);
        match &replies[0] {
            Ok(ack) => {
                prop_assert!(
                    valid,
                    "acked a batch the rules refuse: {sequence} {steps:?}"
                );
                prop_assert_eq!(
                    (ack.sequence, ack.committed_steps, ack.duplicate),
                    (1, steps.len() as u32, false)
                );
                prop_assert_eq!(after["steps"] - before["steps"], steps.len() as i64);
            }
            Err(status) => {
                prop_assert!(
                    !valid,
                    "refused a valid batch ({status:?}): {sequence} {steps:?}"
                );
                prop_assert_eq!(status.code(), Code::InvalidArgument, "{:?}", status);
                let message = status.message();
                prop_assert!(
                    message.starts_with("steps") || message.starts_with("sequence"),
                    "{message}"
                );
                prop_assert_eq!(before, after, "a refused batch stored rows");
            }
        }
        Ok(())
    });
    fx.stop();
}

// ---- HTTP ----

/// Keys of the API's bodies, and other words: random objects have fields the server reads.
/// "labeler" is left out, so a random object is never a valid lease or submission.
fn wire_key() -> BoxedStrategy<String> {
    prop_oneof![
        select(vec![
            "name",
            "kind",
            "transitions",
            "observation",
            "action",
            "continuous",
            "discrete",
            "episode",
            "t",
            "lease_id",
            "labels",
            "request_id",
            "request_ids",
            "max",
            "ttl_seconds",
            "override",
            "algorithm",
            "quota",
        ])
        .prop_map(String::from),
        "[a-z_]{1,8}",
    ]
    .boxed()
}

/// Any JSON value, with numbers at the edges of what the fields hold and strings of every
/// kind, a few thousand characters long among them.
fn wire_json() -> BoxedStrategy<Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        select(vec![0.5, -1.0, 1.5, 1e39, -1e39, 1e308, 5e-324]).prop_map(Value::from),
        wire_name().prop_map(Value::from),
        (2000usize..5000).prop_map(|n| Value::from("x".repeat(n))),
    ];
    leaf.prop_recursive(3, 24, 4, |inner| {
        prop_oneof![
            vec(inner.clone(), 0..4).prop_map(Value::from),
            vec((wire_key(), inner), 0..4)
                .prop_map(|fields| Value::Object(fields.into_iter().collect())),
        ]
    })
    .boxed()
}

/// Every JSON pointer into `value`.
fn pointers(value: &Value, at: String, out: &mut Vec<String>) {
    match value {
        Value::Object(fields) => {
            for (key, field) in fields {
                pointers(field, format!("{at}/{key}"), out);
            }
        }
        Value::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                pointers(item, format!("{at}/{i}"), out);
            }
        }
        _ => {}
    }
    out.push(at);
}

/// `valid` with one value replaced by any JSON, or one field removed.
fn mutated_json(valid: Value) -> BoxedStrategy<Value> {
    let mut paths = Vec::new();
    pointers(&valid, String::new(), &mut paths);
    (select(paths), wire_json(), any::<bool>())
        .prop_map(move |(path, replacement, remove)| {
            let mut doc = valid.clone();
            let (parent, key) = path.rsplit_once('/').unwrap_or(("", ""));
            match doc.pointer_mut(parent) {
                Some(Value::Object(fields)) if remove => {
                    fields.remove(key);
                }
                _ => {
                    if let Some(slot) = doc.pointer_mut(&path) {
                        *slot = replacement;
                    }
                }
            }
            doc
        })
        .boxed()
}

/// An action label for the continuous test space, or anything else; `label_ok` tells which.
/// (NaN and the infinities have no JSON; 1e39 is what becomes one in an f32.)
fn wire_label() -> BoxedStrategy<Value> {
    prop_oneof![
        vec(wire_f32(-1.0, 1.0), 0..4).prop_map(|v| json!({ "continuous": v })),
        (-3.0f32..3.0, -3.0f32..3.0).prop_map(|(a, b)| json!({ "continuous": [a, b] })),
        Just(json!({"continuous": [1e39, 0.5]})),
        (0u32..5).prop_map(|i| json!({ "discrete": i })),
        wire_json(),
    ]
    .boxed()
}

/// A label the continuous test space takes: `{"continuous": [a, b]}` with a in [-1, 1] and b
/// in [0, 1], as f32 numbers.
fn label_ok(value: &Value) -> bool {
    let Some(fields) = value.as_object() else {
        return false;
    };
    let Some(values) = fields.get("continuous").and_then(Value::as_array) else {
        return false;
    };
    fields.len() == 1
        && values.len() == 2
        && values
            .iter()
            .zip([(-1.0f32, 1.0f32), (0.0, 1.0)])
            .all(|(v, (low, high))| {
                v.as_f64()
                    .map(|v| v as f32)
                    .is_some_and(|v| v.is_finite() && low <= v && v <= high)
            })
}

/// A JSON value of the wrong type for a string field, a list or a number.
fn wrong_type() -> BoxedStrategy<Value> {
    select(vec![
        json!(5),
        json!(-1),
        json!(1.5),
        json!([]),
        json!({}),
        json!(true),
        json!("text"),
    ])
    .boxed()
}

/// One thing wrong with a request body: the value at `key` set, or `key` removed (None).
#[derive(Debug, Clone)]
struct Defect {
    key: &'static str,
    value: Option<Value>,
}

fn set(key: &'static str, value: Value) -> Defect {
    Defect {
        key,
        value: Some(value),
    }
}

fn apply(mut body: Value, defects: &[Defect]) -> Value {
    for defect in defects {
        let Some(fields) = body.as_object_mut() else {
            break;
        };
        match &defect.value {
            Some(value) => fields.insert(defect.key.to_string(), value.clone()),
            None => fields.remove(defect.key),
        };
    }
    body
}

fn bad_name(max: usize) -> BoxedStrategy<Value> {
    prop_oneof![
        wire_name()
            .prop_filter("a bad name", move |n| !name_ok(n, max))
            .prop_map(Value::from),
        wrong_type().prop_filter("not a string", |v| !v.is_string()),
        Just(Value::Null),
    ]
    .boxed()
}

/// What is wrong with a lease request; each is enough for a 400.
fn lease_defect() -> BoxedStrategy<Defect> {
    let count = |most: u64| {
        prop_oneof![
            Just(json!(0)),
            (most + 1..=u64::from(u32::MAX) + 1).prop_map(Value::from),
            Just(json!(-1)),
            Just(json!(1.5)),
            Just(json!("10")),
            Just(json!([])),
        ]
    };
    prop_oneof![
        bad_name(100).prop_map(|v| set("labeler", v)),
        Just(Defect {
            key: "labeler",
            value: None,
        }),
        count(1000).prop_map(|v| set("max", v)),
        count(86_400).prop_map(|v| set("ttl_seconds", v)),
    ]
    .boxed()
}

/// What is wrong with a label submission under a lease; each is enough to refuse it whole.
fn labels_defect() -> BoxedStrategy<Defect> {
    let bad_label = wire_label().prop_filter("a label the run refuses", |v| !label_ok(v));
    prop_oneof![
        bad_name(100).prop_map(|v| set("labeler", v)),
        // The lease is alice's.
        Just(set("labeler", json!("bob"))),
        bad_name(64)
            .prop_filter("not the missing lease", |v| !v.is_null())
            .prop_map(|v| set("lease_id", v)),
        any::<u128>().prop_map(|n| set("lease_id", json!(format!("lease-{n:032x}")))),
        Just(set("labels", json!([]))),
        wrong_type()
            .prop_filter("not a list", |v| !v.is_array())
            .prop_map(|v| set("labels", v)),
        Just(Defect {
            key: "labels",
            value: None,
        }),
        (bad_label.clone(), any::<bool>()).prop_map(|(action, replace)| set(
            "bad_label",
            json!({"action": action, "override": replace})
        )),
        prop_oneof![i64::MIN..0, 1_000_000..i64::MAX]
            .prop_map(|id| set("bad_label", json!({"request_id": id}))),
        Just(set("too_many", Value::Null)),
    ]
    .boxed()
}

/// What is wrong with a dataset upload; each is enough for a 400.
fn dataset_defect() -> BoxedStrategy<Defect> {
    let transition = |field: &'static str, value: BoxedStrategy<Value>| {
        value.prop_map(move |v| set("bad_transition", json!({ field: v })))
    };
    prop_oneof![
        prop_oneof![
            wire_name()
                .prop_filter("a bad name", |n| !dataset_name_ok(n))
                .prop_map(Value::from),
            wrong_type().prop_filter("not a string", |v| !v.is_string()),
        ]
        .prop_map(|v| set("name", v)),
        prop_oneof![
            wire_name()
                .prop_filter("no kind", |n| n != "expert" && n != "offline")
                .prop_map(Value::from),
            wrong_type(),
        ]
        .prop_map(|v| set("kind", v)),
        Just(set("transitions", json!([]))),
        Just(Defect {
            key: "transitions",
            value: None,
        }),
        transition(
            "observation",
            prop_oneof![
                vec(-1.0f32..1.0, 0..6)
                    .prop_filter("another width", |v| v.len() != DIM as usize)
                    .prop_map(|v| json!(v)),
                Just(json!([1e39, 0.0, 0.0])),
                Just(json!([0.0, -1e39, 0.0])),
                wrong_type(),
            ]
            .boxed()
        ),
        transition(
            "action",
            wire_label()
                .prop_filter("a label the run refuses", |v| !label_ok(v))
                .boxed()
        ),
        transition(
            "simulator_state",
            prop_oneof![
                Just(json!(vec![0.0; 1025])),
                Just(json!([1e39])),
                wrong_type().prop_filter("not a list", |v| !v.is_array()),
            ]
            .boxed()
        ),
        transition(
            "episode",
            prop_oneof![
                (i64::MAX as u64 + 1..=u64::MAX).prop_map(Value::from),
                (i64::MIN..0).prop_map(Value::from),
                wrong_type().prop_filter("not a whole number", |v| !v.is_u64()),
            ]
            .boxed()
        ),
        transition(
            "t",
            prop_oneof![
                (i64::MIN..0).prop_map(Value::from),
                (u64::from(u32::MAX) + 1..=u64::MAX).prop_map(Value::from),
            ]
            .boxed()
        ),
    ]
    .boxed()
}

/// The POST routes with a JSON body.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Route {
    Runs,
    Lease,
    Labels,
    Release,
    Skip,
    Datasets,
}

#[derive(Clone)]
struct Post {
    route: Route,
    body: Vec<u8>,
    as_labeler: bool,
}

/// The first 2000 bytes of `bytes` as text, for failure messages.
fn clipped(bytes: &[u8]) -> String {
    let text = String::from_utf8_lossy(&bytes[..bytes.len().min(2000)]);
    if bytes.len() > 2000 {
        format!("{text}… ({} bytes)", bytes.len())
    } else {
        text.into_owned()
    }
}

impl std::fmt::Debug for Post {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Post")
            .field("route", &self.route)
            .field("body", &clipped(&self.body))
            .field("as_labeler", &self.as_labeler)
            .finish()
    }
}

/// The labeling run of the HTTP property: six steps waiting for labels, three of them leased
/// to alice.
struct Queue {
    run_id: String,
    lease_id: String,
    leased: Vec<i64>,
}

fn valid_transition(episode: u64, t: u32) -> Value {
    json!({"episode": episode, "t": t, "observation": [0.1, -0.2, 0.3], "action": {"continuous": [0.0, 0.5]}})
}

/// Request bodies for the queue's routes and the uploads: random bytes, random JSON, valid
/// bodies with a value or two made wrong, and for runs a valid spec with one value replaced.
fn wire_posts(queue: &Queue) -> impl Strategy<Value = Post> {
    let route = select(vec![
        Route::Runs,
        Route::Lease,
        Route::Labels,
        Route::Release,
        Route::Skip,
        Route::Datasets,
    ]);
    let random = (
        route,
        prop_oneof![
            vec(any::<u8>(), 0..128),
            wire_json().prop_map(|v| v.to_string().into_bytes()),
        ],
    );
    let spec = RunSpec::try_from(continuous_spec(DIM, 100_000_000, 1)).expect("a valid spec");
    let spec = serde_json::to_value(&spec).expect("a spec is JSON");
    let runs = mutated_json(spec).prop_map(|v| (Route::Runs, v.to_string().into_bytes()));
    let lease = vec(lease_defect(), 1..3).prop_map(|defects| {
        let body = json!({"labeler": "carol", "max": 2, "ttl_seconds": 60});
        (Route::Lease, apply(body, &defects).to_string().into_bytes())
    });
    let (lease_id, leased) = (queue.lease_id.clone(), queue.leased.clone());
    let labels = (
        vec(select(leased), 1..4),
        vec(labels_defect(), 1..3),
        any::<bool>(),
    )
        .prop_map(move |(ids, defects, replace)| {
            let mut labels: Vec<Value> = ids
                .iter()
                .map(|id| json!({"request_id": id, "action": {"continuous": [0.25, 0.5]}, "override": replace}))
                .collect();
            let mut rest = Vec::new();
            for defect in defects {
                match defect.key {
                    // One label of the submission is wrong, the others are not.
                    "bad_label" => {
                        let mut label = labels[0].clone();
                        for (k, v) in defect.value.iter().flat_map(|v| v.as_object()).flatten() {
                            label[k] = v.clone();
                        }
                        labels.push(label);
                    }
                    "too_many" => labels = vec![labels[0].clone(); 10_001],
                    _ => rest.push(defect),
                }
            }
            let body = json!({"labeler": "alice", "lease_id": lease_id, "labels": labels});
            (Route::Labels, apply(body, &rest).to_string().into_bytes())
        });
    let release = (
        select(vec![Route::Release, Route::Skip]),
        prop_oneof![
            any::<u128>().prop_map(|n| Some(json!(format!("lease-{n:032x}")))),
            bad_name(64).prop_map(Some),
            Just(None),
        ],
        prop_oneof![
            8 => vec(prop_oneof![1i64..10, any::<i64>()], 0..6).prop_map(|ids| json!(ids)),
            1 => (32_000usize..40_000).prop_map(|n| json!((1..=n as i64).collect::<Vec<_>>())),
            1 => wrong_type().prop_filter("not a list", |v| !v.is_array()),
        ],
    )
        .prop_map(|(route, lease_id, ids)| {
            let mut body = json!({ "request_ids": ids });
            if let Some(lease_id) = lease_id {
                body["lease_id"] = lease_id;
            }
            (route, body.to_string().into_bytes())
        });
    let datasets = (vec(dataset_defect(), 1..3), 1usize..4).prop_map(|(defects, n)| {
        let transitions: Vec<Value> = (0..n).map(|t| valid_transition(1, t as u32)).collect();
        let mut rest = Vec::new();
        let mut transitions = transitions;
        for defect in defects {
            if defect.key == "bad_transition" {
                let mut t = transitions[0].clone();
                for (k, v) in defect.value.iter().flat_map(|v| v.as_object()).flatten() {
                    t[k] = v.clone();
                }
                transitions.push(t);
            } else {
                rest.push(defect);
            }
        }
        let body = json!({"name": "demo-fuzz", "kind": "expert", "transitions": transitions});
        (Route::Datasets, apply(body, &rest).to_string().into_bytes())
    });
    let bodies: Vec<BoxedStrategy<(Route, Vec<u8>)>> = vec![
        random.boxed(),
        runs.boxed(),
        lease.boxed(),
        labels.boxed(),
        release.boxed(),
        datasets.boxed(),
    ];
    (Union::new(bodies), prop::bool::weighted(0.2)).prop_map(|((route, body), as_labeler)| Post {
        route,
        body,
        as_labeler,
    })
}

impl Post {
    fn path(&self, run_id: &str) -> String {
        match self.route {
            Route::Runs => "/v1/runs".into(),
            Route::Lease => format!("/v1/runs/{run_id}/queue/lease"),
            Route::Labels => format!("/v1/runs/{run_id}/labels"),
            Route::Release => format!("/v1/runs/{run_id}/queue/release"),
            Route::Skip => format!("/v1/runs/{run_id}/queue/skip"),
            Route::Datasets => format!("/v1/runs/{run_id}/datasets"),
        }
    }

    /// Whether the body is a run spec the server takes (and the caller may create runs).
    fn creates_a_run(&self) -> bool {
        self.route == Route::Runs
            && !self.as_labeler
            && serde_json::from_slice::<Value>(&self.body)
                .ok()
                .and_then(|body| RunSpec::from_json(body).ok())
                .is_some_and(|spec| apprentice::envs::validate_spec(&spec).is_ok())
    }
}

/// The queue's counts that a refused request must leave alone.
async fn queue_counts(app: &TestApp, run_id: &str) -> [u64; 4] {
    let stats = app
        .server
        .service
        .labeling
        .queue_stats(run_id)
        .await
        .expect("the queue's counts");
    [stats.pending, stats.leased, stats.labeled, stats.skipped]
}

#[test]
fn random_and_wrong_json_bodies_get_a_4xx_and_store_nothing() {
    if crate::common::on_postgres("random_and_wrong_json_bodies_get_a_4xx_and_store_nothing") {
        return;
    }
    let fx = Fixture::start();
    let base = fx.app.server.http_url();
    let (admin, labeler) = (http(), http_as(LABELER_TOKEN));
    let queue = fx.block_on(async {
        let mut spec = continuous_spec(DIM, 100_000_000, 1);
        spec.labeling = Some(pb::Labeling {
            expert: pb::ExpertKind::Human as i32,
            ..Default::default()
        });
        spec.beta = Some(learner_acts());
        let run = create_run(&fx.app, spec).await;
        let session = open_session(&fx.app, &run.id).await;
        let mut unlabeled = steps(1, 0, 6, DIM, 1);
        for step in &mut unlabeled {
            step.expert_label = None;
        }
        let replies = stream(&fx.app, vec![batch(&session.session_id, 1, unlabeled)]).await;
        assert_eq!(replies[0].as_ref().expect("acked").committed_steps, 6);
        let lease: Value = admin
            .post(format!("{base}/v1/runs/{}/queue/lease", run.id))
            .json(&json!({"labeler": "alice", "max": 3, "ttl_seconds": 3600}))
            .send()
            .await
            .expect("lease")
            .json()
            .await
            .expect("a lease");
        let leased = lease["requests"]
            .as_array()
            .expect("requests")
            .iter()
            .map(|r| r["request_id"].as_i64().expect("an id"))
            .collect::<Vec<_>>();
        assert_eq!(leased.len(), 3, "{lease}");
        Queue {
            run_id: run.id,
            lease_id: lease["lease_id"].as_str().expect("an id").to_string(),
            leased,
        }
    });
    let initial = fx.block_on(queue_counts(&fx.app, &queue.run_id));
    assert_eq!(initial, [3, 3, 0, 0]);

    check(1024, wire_posts(&queue), |post| {
        let client = if post.as_labeler { &labeler } else { &admin };
        let url = format!("{base}{}", post.path(&queue.run_id));
        let (before, status, body, after, counts) = fx.block_on(async {
            let before = fx.rows.counts().await;
            let response = client
                .post(url)
                .header("content-type", "application/json")
                .body(post.body.clone())
                .send()
                .await
                .expect("an answer");
            let status = response.status();
            let body = response.bytes().await.expect("a body");
            let after = fx.rows.counts().await;
            (
                before,
                status,
                body,
                after,
                queue_counts(&fx.app, &queue.run_id).await,
            )
        });
        let text = String::from_utf8_lossy(&body);
        prop_assert!(status.as_u16() < 500, "{} for {:?}: {text}", status, post);
        prop_assert_eq!(counts, initial, "the queue changed: {}", text);
        if post.creates_a_run() {
            prop_assert_eq!(status.as_u16(), 201, "{}", text);
            prop_assert_eq!(after["runs"] - before["runs"], 1);
            return Ok(());
        }
        prop_assert_eq!(&before, &after, "{} stored rows: {}", status, text);
        let answer: Value = serde_json::from_slice(&body).unwrap_or(Value::Null);
        if status.is_success() {
            // Releasing or skipping a lease the run never handed out changes nothing.
            let zero = json!(0);
            prop_assert!(
                matches!(post.route, Route::Release | Route::Skip)
                    && (answer["released"] == zero || answer["skipped"] == zero),
                "{} for {:?}: {}",
                status,
                post,
                text
            );
        } else {
            prop_assert!(status.is_client_error(), "{status}: {text}");
            prop_assert!(
                answer["error"].is_string(),
                "{status}: not a JSON error: {text}"
            );
            // It repeats at most a short prefix of what it was sent.
            prop_assert!(body.len() < 1024, "{status}: a long answer: {text}");
        }
        Ok(())
    });
    fx.stop();
}
