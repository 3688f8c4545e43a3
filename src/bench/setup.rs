//! What the benchmarks set up alike: the run they measure with, a scratch folder each, and
//! uplinks on sessions of a run.

use std::path::PathBuf;

use crate::domain::{ActionSpace, Algorithm, BetaSchedule, Quota, RunSpec};
use crate::domain::{FeatureMapSpec, LearnerSpec};
use crate::proto as pb;
use crate::worker::uplink::Uplink;

/// The run spec the benchmarks start from: two continuous actions, ridge regression on the
/// raw observations, and a quota never met, so no fit competes with what is measured.
pub(super) fn bench_spec(obs_dim: u32) -> RunSpec {
    RunSpec {
        name: "bench-ingest".into(),
        observation_dim: obs_dim,
        action_space: ActionSpace::Continuous {
            low: vec![-1.0, 0.0],
            high: vec![1.0, 1.0],
        },
        algorithm: Algorithm::Dagger,
        beta: BetaSchedule::FirstThenZero,
        learner: LearnerSpec::ridge(1.0),
        feature_map: FeatureMapSpec::Identity,
        // Never met, so no fit competes with ingestion.
        quota: Quota {
            episodes: 0,
            steps: crate::domain::limits::MAX_QUOTA_STEPS,
        },
        iterations: 1,
        seed: 0,
        environment: None,
        evaluation_episodes: Some(0),
        labeling: Default::default(),
        options: Default::default(),
        ensemble: 0,
        online: false,
        irl: Default::default(),
        validation: Default::default(),
        action_names: Vec::new(),
        observation_names: Vec::new(),
        live: None,
    }
}

/// A fresh folder under the system's temporary one, named for the benchmark and the process.
pub(super) fn temp_dir(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!(
        "apprentice-bench-{tag}-{}-{}",
        std::process::id(),
        crate::clock::now_ms()
    ))
}

/// A connected uplink per worker, each on its own session of `run_id`, worker w on
/// `channels[w % n]`.
pub(super) async fn open_uplinks(
    channels: &[crate::worker::AuthChannel],
    run_ids: &[String],
    workers: usize,
) -> anyhow::Result<Vec<Uplink>> {
    let mut uplinks = Vec::new();
    for w in 0..workers {
        let channel = &channels[w % channels.len()];
        let run_id = &run_ids[w % run_ids.len()];
        let mut rollouts = pb::rollouts_client::RolloutsClient::new(channel.clone())
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20);
        let opened = rollouts
            .open_session(pb::OpenSessionRequest {
                run_id: run_id.to_string(),
                worker: format!("bench-{w}"),
                session_id: String::new(),
            })
            .await?
            .into_inner();
        let mut uplink = Uplink::new(channel.clone(), run_id.to_string(), opened.session_id);
        uplink.connect().await?;
        uplinks.push(uplink);
    }
    Ok(uplinks)
}

/// CPU seconds (user and system) process `pid` ("self", or a number) has spent.
pub(super) fn cpu_seconds(pid: &str) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|stat| stat_fields(&stat).map(|(_, f)| f.iter().skip(10).take(2).sum::<u64>()))
        .map_or(0.0, |ticks| ticks as f64 / USER_HZ)
}

/// A `/proc/PID/stat` line's command name and the numeric fields after it (state skipped).
pub(super) fn stat_fields(stat: &str) -> Option<(&str, Vec<u64>)> {
    let open = stat.find('(')?;
    let close = stat.rfind(')')?;
    let comm = &stat[open + 1..close];
    let fields = stat[close + 1..]
        .split_whitespace()
        .skip(1)
        .map(|f| f.parse().unwrap_or(0))
        .collect();
    Some((comm, fields))
}

/// The unit of `/proc`'s CPU times: USER_HZ, 100 on every architecture Linux exports it for.
pub(super) const USER_HZ: f64 = 100.0;
