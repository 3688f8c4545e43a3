//! Commands for deployments: a gRPC health probe for container health checks, creating a run
//! from a spec file once, finding a run by name for workers that start before it exists, and
//! `apprentice runs`: listing runs as a table, cancelling, archiving and deleting them;
//! `apprentice tls self-signed` ([`self_signed`]); `apprentice export` ([`export`]: a policy as
//! ONNX, D as a LeRobotDataset) and `import dataset` ([`dataset`]).

pub mod dataset;
pub mod export;
pub mod self_signed;

use std::path::Path;
use std::time::Duration;

use anyhow::Context;

use crate::domain::RunSpec;
use crate::proto as pb;
use crate::worker::{explain_tls, tls_channel, ClientTls};

/// Asks the server's `grpc.health.v1` service whether it is serving; `Ok(true)` when it is.
/// An `https://` server is asked over TLS with `tls`.
pub async fn health(server: &str, tls: &ClientTls) -> anyhow::Result<bool> {
    let endpoint = tonic::transport::Endpoint::from_shared(server.to_string())
        .with_context(|| format!("{server:?} is not a valid server URL"))?
        .connect_timeout(Duration::from_secs(3))
        .timeout(Duration::from_secs(3));
    let endpoint = if server.starts_with("https://") {
        endpoint
            .tls_config(tls.config()?)
            .with_context(|| format!("TLS for {server}"))?
    } else {
        endpoint
    };
    let channel = endpoint
        .connect()
        .await
        .map_err(|err| match explain_tls(&err) {
            Some(reason) => anyhow::anyhow!("connecting to {server}: {reason}"),
            None => anyhow::Error::new(err).context(format!("connecting to {server}")),
        })?;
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
    tls: &ClientTls,
    spec_file: &Path,
    if_absent: bool,
) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(spec_file)
        .with_context(|| format!("reading {}", spec_file.display()))?;
    let value: serde_json::Value = crate::domain::strict_json::from_slice(text.as_bytes())
        .with_context(|| format!("{} is not JSON", spec_file.display()))?;
    let spec = RunSpec::from_json(value)
        .with_context(|| format!("{} is not a run spec", spec_file.display()))?;
    let mut runs = pb::runs_client::RunsClient::new(tls_channel(server, token, tls)?);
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
    // Archived runs too: a look-up by name finds the newest run of the name, as everywhere.
    let listed = runs
        .list_runs(pb::ListRunsRequest {
            include_archived: true,
        })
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
pub async fn wait_for_run(
    server: &str,
    token: Option<&str>,
    tls: &ClientTls,
    name: &str,
) -> anyhow::Result<String> {
    let mut runs = pb::runs_client::RunsClient::new(tls_channel(server, token, tls)?);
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

/// The runs on `server`, oldest first (the archived ones too with `include_archived`).
pub async fn list_runs(
    server: &str,
    token: Option<&str>,
    tls: &ClientTls,
    include_archived: bool,
) -> anyhow::Result<Vec<pb::Run>> {
    let mut runs = pb::runs_client::RunsClient::new(tls_channel(server, token, tls)?);
    Ok(runs
        .list_runs(pb::ListRunsRequest { include_archived })
        .await
        .map_err(|status| anyhow::anyhow!("listing runs: {}", status.message()))?
        .into_inner()
        .runs)
}

/// Cancels run `run_id` (admin); returns the run as it is now.
pub async fn cancel_run(
    server: &str,
    token: Option<&str>,
    tls: &ClientTls,
    run_id: &str,
) -> anyhow::Result<pb::Run> {
    let mut runs = pb::runs_client::RunsClient::new(tls_channel(server, token, tls)?);
    Ok(runs
        .cancel_run(pb::CancelRunRequest {
            run_id: run_id.to_string(),
        })
        .await
        .map_err(|status| anyhow::anyhow!("cancelling run {run_id}: {}", status.message()))?
        .into_inner())
}

/// Deletes run `run_id` with every row of it (admin), cancelling it first with `force`;
/// returns the steps removed.
pub async fn delete_run(
    server: &str,
    token: Option<&str>,
    tls: &ClientTls,
    run_id: &str,
    force: bool,
) -> anyhow::Result<u64> {
    let mut runs = pb::runs_client::RunsClient::new(tls_channel(server, token, tls)?);
    Ok(runs
        .delete_run(pb::DeleteRunRequest {
            run_id: run_id.to_string(),
            force,
        })
        .await
        .map_err(|status| anyhow::anyhow!("deleting run {run_id}: {}", status.message()))?
        .into_inner()
        .steps)
}

/// Sets or clears run `run_id`'s archived flag (admin).
pub async fn archive_run(
    server: &str,
    token: Option<&str>,
    tls: &ClientTls,
    run_id: &str,
    archived: bool,
) -> anyhow::Result<pb::Run> {
    let mut runs = pb::runs_client::RunsClient::new(tls_channel(server, token, tls)?);
    Ok(runs
        .archive_run(pb::ArchiveRunRequest {
            run_id: run_id.to_string(),
            archived,
        })
        .await
        .map_err(|status| anyhow::anyhow!("archiving run {run_id}: {}", status.message()))?
        .into_inner())
}

/// How long without a worker makes a collecting run stale, as the dashboard flags it.
pub const STALE_WORKER_MS: i64 = 5 * 60 * 1000;

/// A run's status as `apprentice runs list` prints it.
fn status_name(status: i32) -> &'static str {
    match pb::RunStatus::try_from(status) {
        Ok(pb::RunStatus::Collecting) => "collecting",
        Ok(pb::RunStatus::Fitting) => "fitting",
        Ok(pb::RunStatus::Completed) => "completed",
        Ok(pb::RunStatus::Failed) => "failed",
        Ok(pb::RunStatus::Cancelled) => "cancelled",
        Ok(pb::RunStatus::Unspecified) | Err(_) => "?",
    }
}

/// How long ago `then_ms` was at `now_ms`, briefly: `12s`, `5m`, `3h`, `2d`.
fn ago(now_ms: i64, then_ms: i64) -> String {
    let seconds = (now_ms - then_ms).max(0) / 1000;
    match seconds {
        s if s < 120 => format!("{s}s"),
        s if s < 7200 => format!("{}m", s / 60),
        s if s < 172_800 => format!("{}h", s / 3600),
        s => format!("{}d", s / 86_400),
    }
}

/// `runs` as a table: id, name, status, iteration, steps, when a worker was last seen
/// (`stale` after five minutes without one on a collecting run), whether archived.
pub fn runs_table(runs: &[pb::Run], now_ms: i64) -> String {
    let header = [
        "ID",
        "NAME",
        "STATUS",
        "ITERATION",
        "STEPS",
        "LAST WORKER",
        "ARCHIVED",
    ];
    let rows: Vec<[String; 7]> = runs
        .iter()
        .map(|run| {
            let spec = run.spec.as_ref();
            let iterations = spec.map_or(0, |s| s.iterations);
            let status = status_name(run.status);
            let seen = match run.last_worker_seen_ms {
                0 => "never".to_string(),
                ms => format!("{} ago", ago(now_ms, ms)),
            };
            let since = if run.last_worker_seen_ms > 0 {
                run.last_worker_seen_ms
            } else {
                run.created_at_ms
            };
            let stale =
                run.status == pb::RunStatus::Collecting as i32 && now_ms - since > STALE_WORKER_MS;
            [
                run.id.clone(),
                spec.map_or_else(String::new, |s| s.name.clone()),
                status.to_string(),
                format!("{}/{iterations}", run.iteration),
                run.steps.to_string(),
                if stale {
                    format!("{seen} (stale)")
                } else {
                    seen
                },
                if run.archived { "yes" } else { "" }.to_string(),
            ]
        })
        .collect();
    let mut widths = header.map(str::len);
    for row in &rows {
        for (width, cell) in widths.iter_mut().zip(row) {
            *width = (*width).max(cell.chars().count());
        }
    }
    let line = |cells: Vec<&str>| {
        let padded: Vec<String> = cells
            .iter()
            .zip(widths)
            .map(|(cell, width)| format!("{cell:<width$}"))
            .collect();
        padded.join("  ").trim_end().to_string()
    };
    let mut out = vec![line(header.to_vec())];
    out.extend(
        rows.iter()
            .map(|row| line(row.iter().map(String::as_str).collect())),
    );
    out.join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_lines_up_and_flags_a_collecting_run_without_workers() {
        let now = 10_000_000;
        let run = |id: &str, status: pb::RunStatus, seen: i64, archived: bool| pb::Run {
            id: id.into(),
            spec: Some(pb::RunSpec {
                name: format!("name-of-{id}"),
                iterations: 3,
                ..Default::default()
            }),
            status: status as i32,
            iteration: 2,
            steps: 1234,
            created_at_ms: now - 3_600_000,
            last_worker_seen_ms: seen,
            archived,
            ..Default::default()
        };
        let table = runs_table(
            &[
                run("run-a", pb::RunStatus::Collecting, now - 10_000, false),
                run("run-b", pb::RunStatus::Collecting, now - 600_000, false),
                run("run-c", pb::RunStatus::Cancelled, 0, true),
            ],
            now,
        );
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 4, "{table}");
        assert!(lines[0].starts_with("ID     NAME"), "{table}");
        assert!(
            lines[1].contains("collecting") && lines[1].contains("10s ago"),
            "{table}"
        );
        assert!(!lines[1].contains("stale"), "{table}");
        assert!(lines[2].contains("10m ago (stale)"), "{table}");
        assert!(
            lines[3].contains("cancelled")
                && lines[3].contains("never")
                && lines[3].ends_with("yes"),
            "{table}"
        );
        let status_at = lines[0].find("STATUS").expect("a STATUS column");
        assert!(
            lines
                .iter()
                .skip(1)
                .all(|l| l[status_at..].starts_with(|c: char| c.is_ascii_lowercase())),
            "{table}"
        );
    }
}
