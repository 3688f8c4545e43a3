//! `apprentice bench fit`: how long a refit takes as the dataset grows, against
//! scikit-learn on the same data in the same run.
//!
//! - Ridge at feature dimension d (default 256): the service keeps ΦᵀΦ and ΦᵀY, so a refit
//!   after new labels costs folding the new rows plus one O(d³) solve, whatever N is;
//!   scikit-learn's `Ridge(solver="cholesky").fit` (what a Python DAgger loop calls after
//!   every iteration) recomputes XᵀX from all N rows.
//! - One epoch of the 2 × 256 ReLU MLP (Adam, minibatches of 64) on the same 50,000 rows,
//!   against `MLPRegressor.partial_fit` (one epoch).
//!
//! - The CNN of a pixel run ([`super::fit_cnn`]): samples/s of the service's fit path on uint8
//!   frames, and with `--torch` PyTorch's on the same data and network.
//!
//! The data is written under `--out` in the raw format `bench/fit_sklearn.py` and
//! `bench/fit_torch.py` read; they run in virtual environments that `bench/setup_venv.sh` and
//! `bench/setup_torch.sh` create on first use. The reference sides run on one thread.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::learn::adam::{AdamConfig, Targets};
use crate::learn::mlp::{Mlp, MlpTrainer};
use crate::learn::RidgeStats;

#[derive(Debug, Clone, clap::Args)]
pub struct FitArgs {
    /// Dataset sizes N of the ridge comparison.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "10000,50000,100000,200000"
    )]
    pub rows: Vec<usize>,
    /// Ridge feature dimension d (the last feature is a constant 1, the bias).
    #[arg(long, default_value_t = 256)]
    pub features: usize,
    /// Newly labeled rows folded in before each ridge refit.
    #[arg(long, default_value_t = 1000)]
    pub new_rows: usize,
    /// Rows of the MLP epoch (input 32, 2 outputs).
    #[arg(long, default_value_t = 50_000)]
    pub mlp_rows: usize,
    /// Timed repeats of each measurement (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Skip the scikit-learn side.
    #[arg(long)]
    pub no_sklearn: bool,
    /// Skip the ridge comparison.
    #[arg(long)]
    pub no_ridge: bool,
    /// Skip the MLP epoch.
    #[arg(long)]
    pub no_mlp: bool,
    #[command(flatten)]
    pub cnn: super::fit_cnn::CnnArgs,
    /// The virtual environment for scikit-learn (created if missing).
    #[arg(long, default_value = "bench/.venv")]
    pub venv: PathBuf,
    /// Folder for the datasets and the results (fit.json, fit.md).
    #[arg(long, default_value = "bench-out")]
    pub out: PathBuf,
}

const LAMBDA: f64 = 1.0;

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Rows × d features (the last one constant 1) and 2 targets of a noisy linear map.
fn ridge_data(rows: usize, d: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let w: Vec<f32> = (0..2 * d).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut x = Vec::with_capacity(rows * d);
    let mut y = Vec::with_capacity(rows * 2);
    for _ in 0..rows {
        let start = x.len();
        x.extend((0..d - 1).map(|_| rng.random_range(-1.0f32..1.0)));
        x.push(1.0);
        let row = &x[start..];
        for k in 0..2 {
            let clean: f32 = row
                .iter()
                .zip(&w[k * d..(k + 1) * d])
                .map(|(a, b)| a * b)
                .sum();
            y.push(clean + 0.1 * rng.random_range(-1.0f32..1.0));
        }
    }
    (x, y)
}

fn write_dataset(
    dir: &Path,
    name: &str,
    x: &[f32],
    y: &[f32],
    features: usize,
    outputs: usize,
) -> anyhow::Result<()> {
    let rows = y.len() / outputs;
    let mut bytes = Vec::with_capacity(4 * (x.len() + y.len()));
    for v in x.iter().chain(y) {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(dir.join(format!("{name}.f32")), bytes)?;
    std::fs::write(
        dir.join(format!("{name}.json")),
        serde_json::json!({"rows": rows, "features": features, "outputs": outputs}).to_string(),
    )?;
    Ok(())
}

/// Seconds to fold `new_rows` more rows into statistics of N rows and solve, median of
/// `repeats`; and the seconds to build the statistics of N rows in the first place.
fn ridge_refit(x: &[f32], y: &[f32], d: usize, new_rows: usize, repeats: usize) -> (f64, f64) {
    let rows = y.len() / 2;
    let base = rows.saturating_sub(new_rows);
    let mut phi = vec![0.0f64; d];
    let mut target = [0.0f64; 2];
    let mut fold = |stats: &mut RidgeStats, range: std::ops::Range<usize>| {
        for r in range {
            for (p, v) in phi.iter_mut().zip(&x[r * d..(r + 1) * d]) {
                *p = f64::from(*v);
            }
            target = [f64::from(y[2 * r]), f64::from(y[2 * r + 1])];
            stats.add(&phi, &target);
        }
    };
    let started = Instant::now();
    let mut stats = RidgeStats::new(d, 2);
    fold(&mut stats, 0..base);
    let build = started.elapsed().as_secs_f64();
    let times = (0..repeats.max(1))
        .map(|_| {
            let mut stats = stats.clone();
            let started = Instant::now();
            fold(&mut stats, base..rows);
            let w = stats
                .solve(LAMBDA)
                .expect("λ > 0 keeps the system solvable");
            std::hint::black_box(w);
            started.elapsed().as_secs_f64()
        })
        .collect();
    (median(times), build)
}

/// Seconds and CPU seconds of one epoch of the 32 → 256 → 256 → 2 MLP, medians of `repeats`.
fn mlp_epoch(x: &[f32], y: &[f32], rows: usize, repeats: usize) -> anyhow::Result<(f64, f64)> {
    let x = DMatrix::from_row_slice(rows, 32, x);
    let y = DMatrix::from_row_slice(rows, 2, y);
    let (mut times, mut cpu) = (Vec::new(), Vec::new());
    for repeat in 0..repeats.max(1) {
        let mut mlp = Mlp::new(32, &[256, 256], 2, repeat as u64)?;
        let mut trainer = MlpTrainer::new(&mlp, AdamConfig::default());
        let mut rng = ChaCha8Rng::seed_from_u64(repeat as u64);
        let (started, cpu_before) = (Instant::now(), super::fit_cnn::process_cpu_seconds());
        trainer.train_epoch(&mut mlp, &x, Targets::Continuous(&y), 64, &mut rng)?;
        times.push(started.elapsed().as_secs_f64());
        cpu.push(super::fit_cnn::process_cpu_seconds() - cpu_before);
    }
    Ok((median(times), median(cpu)))
}

/// Runs the scikit-learn side; `None` (with the reason printed) when it cannot run here.
fn sklearn(args: &FitArgs, data: &Path) -> Option<serde_json::Value> {
    let setup = Command::new("bash")
        .arg("bench/setup_venv.sh")
        .arg(&args.venv)
        .status();
    match setup {
        Ok(status) if status.success() => {}
        Ok(_) | Err(_) => {
            eprintln!("scikit-learn is not available (bench/setup_venv.sh failed); showing apprentice's figures only");
            return None;
        }
    }
    let out = args.out.join("sklearn.json");
    let status = Command::new(args.venv.join("bin/python"))
        .arg("bench/fit_sklearn.py")
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(&out)
        .arg("--repeats")
        .arg(args.repeats.to_string())
        .status();
    match status {
        Ok(status) if status.success() => {}
        _ => {
            eprintln!("bench/fit_sklearn.py failed; showing apprentice's figures only");
            return None;
        }
    }
    let text = std::fs::read_to_string(&out).ok()?;
    serde_json::from_str(&text).ok()
}

pub fn run(args: FitArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.features >= 2, "--features must be at least 2");
    anyhow::ensure!(!args.rows.is_empty(), "--rows needs at least one size");
    let data = args.out.join("data");
    std::fs::create_dir_all(&data).with_context(|| format!("creating {}", data.display()))?;
    // Datasets of an earlier run would be timed again by the reference scripts.
    for name in ["mlp.f32", "cnn.u8"] {
        let _ = std::fs::remove_file(data.join(name));
    }
    println!("apprentice bench fit: ridge at d = {} for N in {:?} (+{} new rows per refit), MLP 2x256 epoch on {} rows, CNN {} on {} frames of {} x {} channels", args.features, args.rows, args.new_rows, args.mlp_rows, args.cnn.cnn_conv, args.cnn.cnn_rows, args.cnn.cnn_image, args.cnn.cnn_channels * args.cnn.cnn_stack);
    let ours = if args.no_ridge {
        Vec::new()
    } else {
        measure_ridge(&args, &data)?
    };
    let epoch = if args.no_mlp {
        None
    } else {
        Some(measure_mlp(&args, &data)?)
    };
    let cnn = if args.cnn.no_cnn {
        None
    } else {
        Some(measure_cnn(&args, &data)?)
    };
    let reference = if args.no_sklearn || args.no_ridge && args.no_mlp {
        None
    } else {
        sklearn(&args, &data)
    };
    let torch = if args.cnn.torch {
        super::fit_cnn::torch(&args.cnn, &data, &args.out, args.repeats)
    } else {
        println!("PyTorch side not run (--torch runs it)");
        None
    };
    let mut md = markdown(&args, &ours, epoch, reference.as_ref(), torch.as_ref());
    if let Some(cnn) = &cnn {
        md.push_str(&cnn_markdown(&args, cnn, torch.as_ref()));
    }
    println!("\n{md}");
    write_results(&args, &ours, epoch, reference, torch, cnn.as_ref(), &md)
}

/// The CNN's median timing at each `--threads`.
type CnnTiming = Vec<(usize, super::fit_cnn::Timing)>;

fn measure_cnn(args: &FitArgs, data: &Path) -> anyhow::Result<CnnTiming> {
    use super::fit_cnn;
    let config = fit_cnn::config(&args.cnn)?;
    let (pixels, targets) = fit_cnn::data(&config, args.cnn.cnn_rows, args.cnn.cnn_outputs, 3);
    fit_cnn::write_data(data, &args.cnn, &config, &pixels, &targets)?;
    let mut timings = Vec::new();
    for &threads in &args.cnn.threads {
        let runs: Vec<super::fit_cnn::Timing> = (0..args.repeats.max(1))
            .map(|_| {
                fit_cnn::apprentice(
                    &config,
                    &pixels,
                    &targets,
                    args.cnn.cnn_outputs,
                    args.cnn.cnn_epochs,
                    threads,
                )
            })
            .collect::<anyhow::Result<_>>()?;
        let timing = super::fit_cnn::Timing {
            wall: median(runs.iter().map(|r| r.wall).collect()),
            cpu: median(runs.iter().map(|r| r.cpu).collect()),
            loss: runs[0].loss,
        };
        println!(
            "  CNN, {threads} thread(s): {:.0} samples/s, {:.0} samples/CPU-s (wall runs {:?}), last epoch's loss {:.5}",
            timing.wall,
            timing.cpu,
            runs.iter().map(|r| r.wall.round()).collect::<Vec<_>>(),
            timing.loss
        );
        timings.push((threads, timing));
    }
    Ok(timings)
}

fn cnn_markdown(args: &FitArgs, cnn: &CnnTiming, torch: Option<&serde_json::Value>) -> String {
    let c = &args.cnn;
    let theirs = torch.and_then(|t| t["cnn"]["samples_per_second"].as_f64());
    let theirs_cpu = torch.and_then(|t| t["cnn"]["samples_per_cpu_second"].as_f64());
    let version = torch
        .and_then(|t| t["torch_version"].as_str().map(str::to_string))
        .unwrap_or_else(|| "not run".into());
    let mut md = format!(
        "\nCNN {} then dense {:?} on {} frames of {} x {} channels x {} stacked (uint8), {} epochs, Adam, minibatches of 64, median of {} (PyTorch {version}, 1 thread):\n\n| apprentice threads | apprentice samples/s | PyTorch samples/s (1 thread) | apprentice / PyTorch | apprentice samples/CPU-s | PyTorch samples/CPU-s | apprentice / PyTorch, CPU time |\n|---|---|---|---|---|---|---|\n",
        c.cnn_conv, c.cnn_dense, c.cnn_rows, c.cnn_image, c.cnn_channels, c.cnn_stack, c.cnn_epochs, args.repeats
    );
    let cell = |v: Option<f64>| v.map_or("-".into(), |t| format!("{t:.0}"));
    let ratio = |ours: f64, v: Option<f64>| v.map_or("-".into(), |t| format!("{:.2}x", ours / t));
    for &(threads, t) in cnn {
        md.push_str(&format!(
            "| {threads} | {:.0} | {} | {} | {:.0} | {} | {} |\n",
            t.wall,
            cell(theirs),
            ratio(t.wall, theirs),
            t.cpu,
            cell(theirs_cpu),
            ratio(t.cpu, theirs_cpu),
        ));
    }
    md
}

/// A ridge measurement: N, the refit's seconds, the seconds to build the statistics of N.
type RidgeTiming = (usize, f64, f64);

/// Times the ridge refit at every `--rows`, writing each dataset for scikit-learn.
fn measure_ridge(args: &FitArgs, data: &Path) -> anyhow::Result<Vec<RidgeTiming>> {
    let d = args.features;
    let largest = args.rows.iter().copied().max().unwrap_or(0);
    let (x_all, y_all) = ridge_data(largest, d, 1);
    let mut ours = Vec::new();
    for &rows in &args.rows {
        let (x, y) = (&x_all[..rows * d], &y_all[..rows * 2]);
        write_dataset(data, &format!("ridge_{rows}"), x, y, d, 2)?;
        let (refit, build) = ridge_refit(x, y, d, args.new_rows, args.repeats);
        println!("  ridge N = {rows:>7}: refit {refit:.4} s (statistics of N built once in {build:.2} s)");
        ours.push((rows, refit, build));
    }
    Ok(ours)
}

/// Times the MLP epoch on `--mlp-rows` rows of a fixed nonlinear map, writing the dataset for
/// scikit-learn.
fn measure_mlp(args: &FitArgs, data: &Path) -> anyhow::Result<(f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mlp_x: Vec<f32> = (0..args.mlp_rows * 32)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mlp_y: Vec<f32> = (0..args.mlp_rows)
        .flat_map(|r| {
            let row = &mlp_x[r * 32..(r + 1) * 32];
            [row[0] * row[1] + row[2], (row[3] * 3.0).sin()]
        })
        .collect();
    write_dataset(data, "mlp", &mlp_x, &mlp_y, 32, 2)?;
    let epoch = mlp_epoch(&mlp_x, &mlp_y, args.mlp_rows, args.repeats)?;
    println!("  MLP epoch: {:.3} s ({:.3} CPU-s)", epoch.0, epoch.1);
    Ok(epoch)
}

/// scikit-learn's ridge fit at N rows, when it ran.
fn sklearn_ridge(reference: Option<&serde_json::Value>, rows: usize) -> Option<f64> {
    reference?["ridge"]
        .as_array()?
        .iter()
        .find(|r| r["rows"].as_u64() == Some(rows as u64))?["seconds"]
        .as_f64()
}

/// scikit-learn's MLP epoch, when it ran.
fn sklearn_mlp(reference: Option<&serde_json::Value>) -> Option<f64> {
    reference.and_then(|r| r["mlp_epoch_seconds"].as_f64())
}

/// The comparison as markdown: a table of ridge refits, a line on the MLP epoch.
fn markdown(
    args: &FitArgs,
    ours: &[RidgeTiming],
    epoch: Option<(f64, f64)>,
    reference: Option<&serde_json::Value>,
    torch: Option<&serde_json::Value>,
) -> String {
    let version = reference
        .and_then(|r| r["sklearn_version"].as_str().map(str::to_string))
        .unwrap_or_else(|| "not run".into());
    let mut md = format!(
        "Ridge refit at d = {} (apprentice: fold {} new rows into ΦᵀΦ, ΦᵀY and solve; scikit-learn {version}: `Ridge(solver=\"cholesky\").fit` on all N rows), one thread, median of {}:\n\n| N | apprentice refit (s) | scikit-learn fit (s) | ratio |\n|---|---|---|---|\n",
        args.features, args.new_rows, args.repeats
    );
    for &(rows, refit, _) in ours {
        let sk = sklearn_ridge(reference, rows);
        md.push_str(&format!(
            "| {rows} | {refit:.4} | {} | {} |\n",
            sk.map_or("-".into(), |s| format!("{s:.4}")),
            sk.map_or("-".into(), |s| format!("{:.1}x", s / refit))
        ));
    }
    if let Some((epoch, cpu)) = epoch {
        let torch_cpu = torch.and_then(|t| t["mlp"]["cpu_seconds"].as_f64());
        let torch = torch.and_then(|t| t["mlp"]["seconds"].as_f64());
        md.push_str(&format!(
            "\nOne epoch of the 32-256-256-2 ReLU MLP, Adam, minibatches of 64, {} rows: apprentice {epoch:.3} s, scikit-learn `MLPRegressor.partial_fit` {}, PyTorch (1 thread) {}.\n",
            args.mlp_rows,
            sklearn_mlp(reference).map_or("not run".into(), |s| format!("{s:.3} s ({:.1}x)", s / epoch)),
            torch.map_or("not run".into(), |s| format!("{s:.3} s (apprentice / PyTorch {:.2}x)", s / epoch))
        ));
        md.push_str(&format!(
            "In CPU seconds: apprentice {cpu:.3}, PyTorch {}.\n",
            torch_cpu.map_or("not run".into(), |s| format!(
                "{s:.3} (apprentice / PyTorch {:.2}x)",
                s / cpu
            ))
        ));
    }
    md
}

/// Writes `fit.json` (every figure, and scikit-learn's own output) and `fit.md` under `--out`.
fn write_results(
    args: &FitArgs,
    ours: &[RidgeTiming],
    epoch: Option<(f64, f64)>,
    reference: Option<serde_json::Value>,
    torch: Option<serde_json::Value>,
    cnn: Option<&CnnTiming>,
    md: &str,
) -> anyhow::Result<()> {
    let json = serde_json::json!({
        "features": args.features,
        "new_rows": args.new_rows,
        "ridge": ours.iter().map(|&(rows, refit, build)| serde_json::json!({
            "rows": rows, "refit_seconds": refit, "build_seconds": build,
            "sklearn_seconds": sklearn_ridge(reference.as_ref(), rows),
        })).collect::<Vec<_>>(),
        "mlp_rows": args.mlp_rows,
        "mlp_epoch_seconds": epoch.map(|e| e.0),
        "mlp_epoch_cpu_seconds": epoch.map(|e| e.1),
        "sklearn_mlp_epoch_seconds": sklearn_mlp(reference.as_ref()),
        "sklearn": reference,
        "cnn": cnn.map(|c| c.iter().map(|&(threads, t)| serde_json::json!({
            "threads": threads, "samples_per_second": t.wall, "samples_per_cpu_second": t.cpu,
            "last_epoch_loss": t.loss,
        })).collect::<Vec<_>>()),
        "torch": torch,
    });
    std::fs::write(
        args.out.join("fit.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    std::fs::write(args.out.join("fit.md"), md)?;
    println!(
        "wrote {} and {}",
        args.out.join("fit.md").display(),
        args.out.join("fit.json").display()
    );
    Ok(())
}
