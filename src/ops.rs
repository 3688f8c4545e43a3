//! Commands for deployments: a gRPC health probe for container health checks, creating a run
//! from a spec file once, and finding a run by name for workers that start before it exists.

use std::path::Path;
use std::time::Duration;

use anyhow::Context;

use crate::domain::RunSpec;
use crate::proto as pb;
use crate::worker::channel;

/// Asks the server's `grpc.health.v1` service whether it is serving; `Ok(true)` when it is.
pub async fn health(server: &str) -> anyhow::Result<bool> {
    let endpoint = tonic::transport::Endpoint::from_shared(server.to_string())
        .with_context(|| format!("{server:?} is not a valid server URL"))?
        .connect_timeout(Duration::from_secs(3))
        .timeout(Duration::from_secs(3));
    let channel = endpoint
        .connect()
        .await
        .with_context(|| format!("connecting to {server}"))?;
    let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
    let reply = client
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .context("the health check")?
        .into_inner();
    Ok(reply.status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32)
}

/// Creates the run in `spec_file` (the JSON of `POST /v1/runs`) and returns its id; with
/// `if_absent`, the newest run of that name is returned instead when there is one with this
/// spec (the server decides, so concurrent callers create the run once; another spec under the
/// name is an error).
pub async fn create_run(
    server: &str,
    token: Option<&str>,
    spec_file: &Path,
    if_absent: bool,
) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(spec_file)
        .with_context(|| format!("reading {}", spec_file.display()))?;
    let value: serde_json::Value = crate::domain::strict_json::from_slice(text.as_bytes())
        .with_context(|| format!("{} is not JSON", spec_file.display()))?;
    let spec = RunSpec::from_json(value)
        .with_context(|| format!("{} is not a run spec", spec_file.display()))?;
    let mut runs = pb::runs_client::RunsClient::new(channel(server, token)?);
    let run = runs
        .create_run(pb::CreateRunRequest {
            spec: Some(pb::RunSpec::from(&spec)),
            if_absent,
        })
        .await
        .map_err(|status| anyhow::anyhow!("creating run {:?}: {status}", spec.name))?
        .into_inner();
    Ok(run.id)
}

async fn find_run(
    runs: &mut pb::runs_client::RunsClient<crate::worker::AuthChannel>,
    name: &str,
) -> anyhow::Result<Option<String>> {
    let listed = runs
        .list_runs(pb::ListRunsRequest {})
        .await
        .map_err(|status| anyhow::anyhow!("listing runs: {status}"))?
        .into_inner();
    // The newest run of that name.
    Ok(listed
        .runs
        .into_iter()
        .filter(|r| r.spec.as_ref().is_some_and(|s| s.name == name))
        .max_by_key(|r| r.created_at_ms)
        .map(|r| r.id))
}

/// Waits until a run named `name` exists (workers may start before whoever creates it) and
/// returns its id.
pub async fn wait_for_run(server: &str, token: Option<&str>, name: &str) -> anyhow::Result<String> {
    let mut runs = pb::runs_client::RunsClient::new(channel(server, token)?);
    let mut announced = false;
    loop {
        match find_run(&mut runs, name).await {
            Ok(Some(id)) => return Ok(id),
            Ok(None) if !announced => {
                tracing::info!(run = name, "waiting for the run to be created");
                announced = true;
            }
            Ok(None) => {}
            Err(err) => tracing::warn!(error = format!("{err:#}"), "cannot list runs yet"),
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
    }
}
