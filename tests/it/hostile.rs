//! Messages a client should never send, against a real server: a batch over the size limit,
//! bytes that are not a message, invalid UTF-8 and truncated requests. Each is refused with a
//! status that says what was wrong (RESOURCE_EXHAUSTED or INVALID_ARGUMENT, never a silent OK
//! or INTERNAL), and nothing of it is stored.

use std::marker::PhantomData;
use std::time::Duration;

use apprentice::proto as pb;
use apprentice::server::MAX_MESSAGE_BYTES;
use prost::bytes::BufMut;
use prost::Message;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::codegen::http::uri::PathAndQuery;
use tonic::{Code, Status};

use crate::common::*;

const DIM: u32 = 3;

/// Sends each message as the bytes given, unencoded, and decodes the replies as `U`.
struct RawCodec<U>(PhantomData<U>);

impl<U> Default for RawCodec<U> {
    fn default() -> Self {
        RawCodec(PhantomData)
    }
}

struct RawEncoder;

impl Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = Status;

    fn encode(&mut self, item: Vec<u8>, buf: &mut EncodeBuf<'_>) -> Result<(), Status> {
        buf.put_slice(&item);
        Ok(())
    }
}

struct ReplyDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for ReplyDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        U::decode(buf)
            .map(Some)
            .map_err(|e| Status::internal(format!("the test could not decode a reply: {e}")))
    }
}

impl<U: Message + Default + Send + 'static> Codec for RawCodec<U> {
    type Encode = Vec<u8>;
    type Decode = U;
    type Encoder = RawEncoder;
    type Decoder = ReplyDecoder<U>;

    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }

    fn decoder(&mut self) -> ReplyDecoder<U> {
        ReplyDecoder(PhantomData)
    }
}

/// A gRPC client on the test's channel (with the admin token) that sends raw bytes.
async fn raw_client(app: &TestApp) -> tonic::client::Grpc<apprentice::worker::AuthChannel> {
    let mut grpc = tonic::client::Grpc::new(app.channel.clone());
    grpc.ready().await.expect("the channel is ready");
    grpc
}

/// A unary call with `bytes` as the request message (also used by `fuzz`).
pub(crate) async fn raw_unary<U: Message + Default + Send + 'static>(
    app: &TestApp,
    path: &'static str,
    bytes: Vec<u8>,
) -> Result<U, Status> {
    raw_client(app)
        .await
        .unary(
            tonic::Request::new(bytes),
            PathAndQuery::from_static(path),
            RawCodec::<U>::default(),
        )
        .await
        .map(tonic::Response::into_inner)
}

/// A client-streaming or bidirectional call with `frames` as the request messages; returns
/// the replies up to and including the status that ended the stream, if any (also used by
/// `fuzz`).
pub(crate) async fn raw_stream<U: Message + Default + Send + 'static>(
    app: &TestApp,
    path: &'static str,
    frames: Vec<Vec<u8>>,
) -> Vec<Result<U, Status>> {
    let response = raw_client(app)
        .await
        .streaming(
            tonic::Request::new(tokio_stream::iter(frames)),
            PathAndQuery::from_static(path),
            RawCodec::<U>::default(),
        )
        .await;
    let mut inbound = match response {
        Ok(response) => response.into_inner(),
        Err(status) => return vec![Err(status)],
    };
    let mut replies = Vec::new();
    loop {
        match inbound.message().await {
            Ok(Some(reply)) => replies.push(Ok(reply)),
            Ok(None) => return replies,
            Err(status) => {
                replies.push(Err(status));
                return replies;
            }
        }
    }
}

/// Bytes that are no protobuf message: field 1 with wire type 7, which does not exist.
fn garbage() -> Vec<u8> {
    vec![0x0f, 0xde, 0xad, 0xbe, 0xef]
}

async fn stored_steps(app: &TestApp, run_id: &str) -> u64 {
    let handle = app.server.service.runs.run(run_id).expect("run");
    app.server
        .service
        .aggregate
        .count_steps(&handle)
        .await
        .expect("count")
}

fn assert_code(status: &Status, code: Code, names: &str) {
    assert_eq!(status.code(), code, "{status:?}");
    assert!(
        status.message().contains(names),
        "the message {:?} should name {names}",
        status.message()
    );
}

#[tokio::test]
async fn a_step_batch_over_the_size_limit_ends_the_stream_with_resource_exhausted() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 1000, 1)).await;
    let session = open_session(&app, &run.id).await;

    // One step whose observation alone is over the server's 64 MiB.
    let mut huge = steps(1, 10, 1, DIM, 1);
    huge[0].observation = vec![0.5; MAX_MESSAGE_BYTES / 4 + 1024];
    let batches = vec![
        batch(&session.session_id, 1, steps(1, 0, 10, DIM, 1)),
        batch(&session.session_id, 2, huge),
        batch(&session.session_id, 3, steps(1, 11, 10, DIM, 1)),
    ];
    assert!(batches[1].encoded_len() > MAX_MESSAGE_BYTES);
    let mut client = app.rollouts().max_encoding_message_size(usize::MAX);
    let mut inbound = client
        .stream_steps(tokio_stream::iter(batches))
        .await
        .expect("the stream opens")
        .into_inner();

    let first = inbound.message().await.expect("an ack").expect("an ack");
    assert_eq!((first.sequence, first.committed_steps), (1, 10));
    let status = inbound
        .message()
        .await
        .expect_err("the oversized batch ends the stream with a status, not OK");
    assert_code(&status, Code::ResourceExhausted, "too large");
    assert_eq!(
        stored_steps(&app, &run.id).await,
        10,
        "only the batch acked before the oversized one is stored"
    );
    assert_eq!(get_run(&app, &run.id).await.steps, 10);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn garbage_bytes_on_the_step_stream_end_it_with_invalid_argument_and_store_nothing() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 1000, 1)).await;
    let session = open_session(&app, &run.id).await;
    let valid = batch(&session.session_id, 1, steps(1, 0, 10, DIM, 1)).encode_to_vec();

    let replies: Vec<Result<pb::BatchAck, Status>> = raw_stream(
        &app,
        "/apprentice.v1.Rollouts/StreamSteps",
        vec![garbage(), valid.clone()],
    )
    .await;
    assert_eq!(replies.len(), 1, "no ack, only the status: {replies:?}");
    let status = replies[0].as_ref().expect_err("a status, not an ack");
    assert_code(status, Code::InvalidArgument, "apprentice.v1.StepBatch");
    assert_eq!(stored_steps(&app, &run.id).await, 0, "nothing is stored");
    assert_eq!(get_run(&app, &run.id).await.steps, 0);

    // The same raw path delivers a valid batch, so the refusal was the bytes'.
    let replies: Vec<Result<pb::BatchAck, Status>> =
        raw_stream(&app, "/apprentice.v1.Rollouts/StreamSteps", vec![valid]).await;
    let ack = replies[0].as_ref().expect("the valid batch is acked");
    assert_eq!((ack.sequence, ack.committed_steps), (1, 10));
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_client_that_drops_its_step_stream_ends_it_quietly_and_can_resume() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 1000, 1)).await;
    let session = open_session(&app, &run.id).await;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut inbound = app
        .rollouts()
        .stream_steps(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect("the stream opens")
        .into_inner();
    tx.send(batch(&session.session_id, 1, steps(1, 0, 10, DIM, 1)))
        .await
        .expect("sent");
    let ack = inbound.message().await.expect("an ack").expect("an ack");
    assert_eq!(ack.committed_steps, 10);
    // Gone without closing its side: the call is cancelled.
    drop(inbound);
    drop(tx);

    let closed = "\napprentice_sessions_connected 0\n";
    tokio::time::timeout(Duration::from_secs(10), async {
        while !app.server.service.core.metrics.render().contains(closed) {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("the server ends the stream of a client that went away");
    let replies = stream(
        &app,
        vec![batch(&session.session_id, 2, steps(1, 10, 10, DIM, 1))],
    )
    .await;
    let ack = replies[0].as_ref().expect("the next batch is acked");
    assert_eq!((ack.sequence, ack.committed_steps), (2, 10));
    assert_eq!(stored_steps(&app, &run.id).await, 20);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn malformed_create_run_requests_are_invalid_argument_and_create_nothing() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    const NAME: &str = "a-name-to-corrupt";
    let mut spec = continuous_spec(DIM, 10, 1);
    spec.name = NAME.into();
    let valid = pb::CreateRunRequest {
        spec: Some(spec),
        if_absent: false,
    }
    .encode_to_vec();

    let at = valid
        .windows(NAME.len())
        .position(|w| w == NAME.as_bytes())
        .expect("the name is in the encoding");
    let mut bad_utf8 = valid.clone();
    bad_utf8[at..at + NAME.len()].fill(0xff);
    let status = raw_unary::<pb::Run>(&app, "/apprentice.v1.Runs/CreateRun", bad_utf8)
        .await
        .expect_err("invalid UTF-8 in the name is refused");
    assert_code(
        &status,
        Code::InvalidArgument,
        "apprentice.v1.CreateRunRequest",
    );
    assert!(status.message().contains("UTF-8"), "{}", status.message());

    let truncated = valid[..valid.len() - 5].to_vec();
    let status = raw_unary::<pb::Run>(&app, "/apprentice.v1.Runs/CreateRun", truncated)
        .await
        .expect_err("a truncated request is refused");
    assert_code(
        &status,
        Code::InvalidArgument,
        "apprentice.v1.CreateRunRequest",
    );

    let runs = app
        .runs()
        .list_runs(pb::ListRunsRequest::default())
        .await
        .expect("list")
        .into_inner()
        .runs;
    assert!(runs.is_empty(), "no run was created: {runs:?}");

    // The same raw path creates a run from the intact bytes.
    let run = raw_unary::<pb::Run>(&app, "/apprentice.v1.Runs/CreateRun", valid)
        .await
        .expect("the intact request creates a run");
    assert_eq!(run.spec.expect("its spec").name, NAME);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_unary_request_over_the_size_limit_is_resource_exhausted() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = continuous_spec(DIM, 10, 1);
    spec.name = "n".repeat(MAX_MESSAGE_BYTES + 1);
    let status = app
        .runs()
        .max_encoding_message_size(usize::MAX)
        .create_run(pb::CreateRunRequest {
            spec: Some(spec),
            if_absent: false,
        })
        .await
        .expect_err("an oversized request is refused");
    assert_code(&status, Code::ResourceExhausted, "too large");
    let runs = app
        .runs()
        .list_runs(pb::ListRunsRequest::default())
        .await
        .expect("list")
        .into_inner()
        .runs;
    assert!(runs.is_empty(), "no run was created: {runs:?}");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_dataset_upload_that_cannot_be_decoded_is_refused_and_stores_nothing() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 10, 1)).await;
    let mut rewards = pb::rewards_client::RewardsClient::new(app.channel.clone())
        .max_encoding_message_size(usize::MAX);
    let chunk = |name: &str, observation: Vec<f32>| pb::DatasetChunk {
        run_id: run.id.clone(),
        name: name.into(),
        kind: pb::DatasetKind::Expert as i32,
        transitions: vec![pb::Transition {
            episode: 1,
            t: 0,
            observation,
            action: Some(continuous(&[0.0, 0.5])),
            ..Default::default()
        }],
    };

    let replies: Vec<Result<pb::DatasetInfo, Status>> = raw_stream(
        &app,
        "/apprentice.v1.Rewards/UploadDataset",
        vec![
            chunk("garbage", vec![0.1; DIM as usize]).encode_to_vec(),
            garbage(),
        ],
    )
    .await;
    let status = replies[0].as_ref().expect_err("the upload is refused");
    assert_code(status, Code::InvalidArgument, "apprentice.v1.DatasetChunk");

    let oversized = chunk("oversized", vec![0.1; MAX_MESSAGE_BYTES / 4 + 1024]);
    let status = rewards
        .upload_dataset(tokio_stream::iter(vec![oversized]))
        .await
        .expect_err("the oversized chunk is refused");
    assert_code(&status, Code::ResourceExhausted, "too large");

    let datasets = rewards
        .list_datasets(pb::ListDatasetsRequest {
            run_id: run.id.clone(),
        })
        .await
        .expect("list")
        .into_inner()
        .datasets;
    assert!(datasets.is_empty(), "no dataset was stored: {datasets:?}");
    app.server.shutdown().await.expect("clean shutdown");
}
