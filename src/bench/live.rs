//! `apprentice bench live`: how fast a person's key press reaches a live worker. The server
//! runs in a child process on loopback (so its CPU is its own); this process runs the live
//! CartPole workers (`apprentice worker`'s code) and the people: each opens a console (the
//! `/live` page's stream of JSON lines), takes a worker of its own over and presses a key
//! every `--press-ms`, each press one `POST /live/act` as the page sends it.
//!
//! It measures, over `--seconds` of driving:
//! - key press to the worker executing that action: the press's time (taken before the POST,
//!   as the page takes it) to the time the worker reports it executed that action's sequence
//!   (`LiveFrame.executed_at_us`, read from the console's frames), p50 and p99; the worker
//!   executes at its next step, so at `--fps` steps a second half a step's period of it is the
//!   wait for the tick;
//! - frame age at the console: from the worker's capture (`captured_at_ms`) to the console
//!   reading the frame off its stream (the page's paint adds its own; the page records it in
//!   `window.apprenticeLive.frameAges`);
//! - the server's CPU (user and system, from `/proc`) per live worker, as a share of one core.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde_json::{json, Value};
use tokio_util::sync::CancellationToken;

use super::scale::serve;
use super::setup::cpu_seconds;
use crate::domain::{Algorithm, EnvSpec, LiveSpec, Quota};
use crate::proto as pb;
use crate::worker::live::now_us;

#[derive(Debug, Clone, clap::Args)]
pub struct LiveArgs {
    /// Live CartPole workers.
    #[arg(long, default_value_t = 4)]
    pub workers: usize,
    /// People, each driving a worker of their own (at most --workers).
    #[arg(long, default_value_t = 2)]
    pub people: usize,
    /// Steps and frames per second of each worker.
    #[arg(long, default_value_t = 15)]
    pub fps: u32,
    /// How long the people drive.
    #[arg(long, default_value_t = 10)]
    pub seconds: u64,
    /// Time between one person's key presses.
    #[arg(long, default_value_t = 100)]
    pub press_ms: u64,
}

const ADMIN: &str = "bench-live-admin-token";
const WORKER: &str = "bench-live-worker-token";
const LABELER: &str = "bench-live-labeler-token";

/// What the consoles saw: each frame's age, and each (worker, sequence) executed, when.
#[derive(Default)]
struct Seen {
    frame_ages_ms: Vec<f64>,
    executed: Vec<(String, u64, i64)>,
}

pub async fn run(args: LiveArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.workers > 0 && args.people > 0 && args.people <= args.workers,
        "--people must be 1 to --workers, and --workers positive"
    );
    anyhow::ensure!((1..=60).contains(&args.fps), "--fps must be 1 to 60");
    let served = serve(
        &format!("admin:{ADMIN},worker:{WORKER},labeler:{LABELER}"),
        "live",
    )?;
    let pid = served.child.id().to_string();
    println!(
        "bench live: {} live CartPole workers at {} steps/s, {} people pressing a key every {} ms for {} s, server pid {pid}",
        args.workers, args.fps, args.people, args.press_ms, args.seconds
    );
    let channel = crate::worker::channel(&served.grpc_url, Some(ADMIN))?;
    let cartpole = EnvSpec {
        name: "cartpole".into(),
        seed: 1,
        horizon: None,
        image: None,
    };
    let mut spec =
        crate::envs::run_spec(cartpole, Algorithm::HgDagger).map_err(anyhow::Error::msg)?;
    spec.name = "bench-live".into();
    spec.quota = Quota {
        episodes: 0,
        steps: crate::domain::limits::MAX_QUOTA_STEPS,
    };
    spec.iterations = 1;
    spec.evaluation_episodes = Some(0);
    spec.live = Some(LiveSpec {
        frames_per_second: Some(args.fps),
        ..Default::default()
    });
    let run = pb::runs_client::RunsClient::new(channel)
        .create_run(pb::CreateRunRequest {
            spec: Some(pb::RunSpec::from(&spec)),
            ..Default::default()
        })
        .await
        .context("creating the live run")?
        .into_inner();

    let stop = CancellationToken::new();
    let options = crate::worker::WorkerOptions {
        server: served.grpc_url.clone(),
        run_id: run.id.clone(),
        env: None,
        workers: args.workers,
        batch_steps: 64,
        name: "bench-live".into(),
        token: Some(WORKER.into()),
        tls: Default::default(),
    };
    let workers = tokio::spawn(crate::worker::run_workers(
        options,
        stop.clone(),
        Arc::new(crate::worker::WorkerStats::default()),
    ));
    let http = client(LABELER)?;
    let base = format!("{}/v1/runs/{}/live", served.http_url, run.id);
    let sessions = wait_for_workers(&http, &base, args.workers).await?;

    let seen = Arc::new(Mutex::new(Seen::default()));
    let (mut consoles, mut ids) = (Vec::new(), Vec::new());
    for (person, worker) in sessions.iter().take(args.people).enumerate() {
        let (id, stream) = open_console(&http, &base, &format!("person-{person}")).await?;
        consoles.push(tokio::spawn(read_console(stream, seen.clone())));
        let taken = post(
            &http,
            &format!("{base}/takeover"),
            json!({"console": id, "worker": worker}),
        )
        .await?;
        anyhow::ensure!(taken.get("segment").is_some(), "takeover refused: {taken}");
        ids.push(id);
    }
    let cpu_before = cpu_seconds(&pid);
    let started = Instant::now();
    let presses = Arc::new(Mutex::new(Vec::new()));
    let mut pressing = Vec::new();
    for (person, console) in ids.into_iter().enumerate() {
        let (http, base, presses) = (http.clone(), base.clone(), presses.clone());
        let worker = sessions[person].clone();
        let (seconds, press_ms) = (args.seconds, args.press_ms);
        pressing.push(tokio::spawn(async move {
            let deadline = Instant::now() + Duration::from_secs(seconds);
            let mut k = 0u32;
            while Instant::now() < deadline {
                k += 1;
                let pressed_at_us = now_us();
                let body = json!({"console": console, "worker": worker, "action": {"discrete": k % 2}, "pressed_at_us": pressed_at_us});
                if let Ok(answer) = post(&http, &format!("{base}/act"), body).await {
                    if let Some(sequence) = answer["sequence"].as_u64() {
                        presses.lock().unwrap_or_else(|p| p.into_inner()).push((worker.clone(), sequence, pressed_at_us));
                    }
                }
                tokio::time::sleep(Duration::from_millis(press_ms)).await;
            }
        }));
    }
    for task in pressing {
        task.await?;
    }
    let wall = started.elapsed().as_secs_f64();
    let cpu = cpu_seconds(&pid) - cpu_before;
    // The last presses' frames arrive within a step.
    tokio::time::sleep(Duration::from_millis(300)).await;
    stop.cancel();
    let _ = workers.await;
    for console in consoles {
        console.abort();
    }

    let seen = seen.lock().unwrap_or_else(|p| p.into_inner());
    let presses = presses.lock().unwrap_or_else(|p| p.into_inner());
    let mut latencies: Vec<f64> = presses
        .iter()
        .filter_map(|(worker, sequence, pressed)| {
            seen.executed
                .iter()
                .find(|(w, s, _)| w == worker && s == sequence)
                .map(|(_, _, at)| (at - pressed) as f64 / 1000.0)
        })
        .collect();
    let mut ages = seen.frame_ages_ms.clone();
    println!(
        "key press to the worker executing it: {} of {} presses seen executed; p50 {:.1} ms, p99 {:.1} ms (a step every {:.1} ms)",
        latencies.len(),
        presses.len(),
        quantile(&mut latencies, 0.5),
        quantile(&mut latencies, 0.99),
        1000.0 / f64::from(args.fps)
    );
    println!(
        "frame age at the console (capture to read): {} frames; p50 {:.1} ms, p99 {:.1} ms",
        ages.len(),
        quantile(&mut ages, 0.5),
        quantile(&mut ages, 0.99)
    );
    println!(
        "server CPU: {:.2} s in {:.1} s, {:.1} % of a core for {} live workers, {:.2} % of a core per live worker at {} fps",
        cpu,
        wall,
        100.0 * cpu / wall,
        args.workers,
        100.0 * cpu / wall / args.workers as f64,
        args.fps
    );
    Ok(())
}

fn client(token: &str) -> anyhow::Result<reqwest::Client> {
    let mut headers = reqwest::header::HeaderMap::new();
    headers.insert(
        reqwest::header::AUTHORIZATION,
        format!("Bearer {token}").parse()?,
    );
    Ok(reqwest::Client::builder()
        .default_headers(headers)
        .tcp_nodelay(true)
        .build()?)
}

async fn post(http: &reqwest::Client, url: &str, body: Value) -> anyhow::Result<Value> {
    Ok(http.post(url).json(&body).send().await?.json().await?)
}

/// The session ids of the run's live workers, once `want` of them stream frames.
async fn wait_for_workers(
    http: &reqwest::Client,
    base: &str,
    want: usize,
) -> anyhow::Result<Vec<String>> {
    for _ in 0..600 {
        let view: Value = http
            .get(format!("{base}/workers"))
            .send()
            .await?
            .json()
            .await?;
        let workers: Vec<String> = view["workers"]
            .as_array()
            .map(|w| {
                w.iter()
                    .filter_map(|w| w["worker"].as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default();
        if workers.len() >= want {
            return Ok(workers);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    anyhow::bail!("{want} live workers did not connect in 30 s")
}

/// Opens a console: its id (from the first line) and its stream.
async fn open_console(
    http: &reqwest::Client,
    base: &str,
    labeler: &str,
) -> anyhow::Result<(u64, reqwest::Response)> {
    let mut response = http
        .get(format!("{base}/console?labeler={labeler}"))
        .send()
        .await?
        .error_for_status()?;
    let first = response
        .chunk()
        .await?
        .context("the console sent nothing")?;
    let line = first.split(|&b| b == b'\n').next().unwrap_or(&[]);
    let hello: Value = serde_json::from_slice(line)?;
    let id = hello["console"].as_u64().context("no console id")?;
    Ok((id, response))
}

/// Reads a console's lines: each frame's age and what each worker reports executed.
async fn read_console(mut stream: reqwest::Response, seen: Arc<Mutex<Seen>>) {
    let mut buffered: Vec<u8> = Vec::new();
    while let Ok(Some(chunk)) = stream.chunk().await {
        buffered.extend_from_slice(&chunk);
        while let Some(end) = buffered.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = buffered.drain(..=end).collect();
            let Ok(message) = serde_json::from_slice::<Value>(&line) else {
                continue;
            };
            if message["type"] != "frame" {
                continue;
            }
            let now = crate::clock::now_ms();
            let mut seen = seen.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(captured) = message["captured_at_ms"].as_i64() {
                seen.frame_ages_ms.push((now - captured) as f64);
            }
            let (Some(worker), Some(sequence), Some(at)) = (
                message["worker"].as_str(),
                message["executed_sequence"].as_u64(),
                message["executed_at_us"].as_i64(),
            ) else {
                continue;
            };
            if sequence > 0
                && !seen
                    .executed
                    .iter()
                    .any(|(w, s, _)| w == worker && *s == sequence)
            {
                seen.executed.push((worker.to_string(), sequence, at));
            }
        }
    }
}

/// The q-quantile of `values` (sorted in place; NaN when empty).
fn quantile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let rank = ((values.len() - 1) as f64 * q).round() as usize;
    values[rank.min(values.len() - 1)]
}
