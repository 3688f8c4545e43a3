//! `apprentice bench fit`'s CNN: samples per second of the service's own fit path (a page of
//! uint8 frames, minibatches gathered and decoded in the batch loop, Adam) on a configurable
//! image, channels, frame stack and network, and PyTorch's on the same data and network in
//! the same run when asked (`--torch`: it installs torch into its own venv, a large download).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::learn::adam::AdamConfig;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::neural::{train_page, Net, Page, PageInputs, PageTargets};

#[derive(Debug, Clone, clap::Args)]
pub struct CnnArgs {
    /// The CNN's image, HEIGHTxWIDTH pixels.
    #[arg(long, default_value = "48x48")]
    pub cnn_image: String,
    /// Channels of one frame (3 for RGB).
    #[arg(long, default_value_t = 3)]
    pub cnn_channels: usize,
    /// Frames stacked per observation.
    #[arg(long, default_value_t = 2)]
    pub cnn_stack: usize,
    /// The convolutions, FILTERSxKERNEL/STRIDE each, comma-separated.
    #[arg(long, default_value = "16x5/2,32x3/2")]
    pub cnn_conv: String,
    /// The hidden dense widths, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "64")]
    pub cnn_dense: Vec<usize>,
    /// Samples (frames) of the CNN fit.
    #[arg(long, default_value_t = 7200)]
    pub cnn_rows: usize,
    /// Epochs of the CNN fit.
    #[arg(long, default_value_t = 2)]
    pub cnn_epochs: usize,
    /// Continuous outputs of the CNN (CarRacing's steer, gas, brake: 3).
    #[arg(long, default_value_t = 3)]
    pub cnn_outputs: usize,
    /// Threads of apprentice's CNN fit, one measurement each (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub threads: Vec<usize>,
    /// Skip the CNN.
    #[arg(long)]
    pub no_cnn: bool,
    /// Also time PyTorch (CPU, one thread) on the MLP and the CNN, installing it into
    /// `--torch-venv` on first use (a download of several GiB from PyPI).
    #[arg(long)]
    pub torch: bool,
    /// The virtual environment for PyTorch (created if missing).
    #[arg(long, default_value = "bench/.venv-torch")]
    pub torch_venv: std::path::PathBuf,
}

/// The architecture `args` name.
pub fn config(args: &CnnArgs) -> anyhow::Result<CnnConfig> {
    let (h, w) = args
        .cnn_image
        .split_once('x')
        .context("--cnn-image is HEIGHTxWIDTH, e.g. 48x48")?;
    let mut config = CnnConfig {
        height: h.trim().parse().context("--cnn-image height")?,
        width: w.trim().parse().context("--cnn-image width")?,
        image_channels: args.cnn_channels,
        frames: args.cnn_stack,
        extra: 0,
        channels: Vec::new(),
        kernels: Vec::new(),
        strides: Vec::new(),
        dense: args.cnn_dense.clone(),
    };
    for layer in args.cnn_conv.split(',') {
        let parse = || -> Option<(usize, usize, usize)> {
            let (filters, rest) = layer.trim().split_once('x')?;
            let (kernel, stride) = rest.split_once('/')?;
            Some((
                filters.parse().ok()?,
                kernel.parse().ok()?,
                stride.parse().ok()?,
            ))
        };
        let (f, k, s) = parse().with_context(|| {
            format!("--cnn-conv layer {layer:?} is not FILTERSxKERNEL/STRIDE, e.g. 16x5/2")
        })?;
        config.channels.push(f);
        config.kernels.push(k);
        config.strides.push(s);
    }
    config.validate()?;
    Ok(config)
}

/// Frames of smooth random blobs as bytes, and targets that depend on where they are bright.
pub fn data(config: &CnnConfig, rows: usize, outputs: usize, seed: u64) -> (Vec<u8>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let image = config.image_len();
    let mut pixels = Vec::with_capacity(rows * image);
    let mut targets = Vec::with_capacity(rows * outputs);
    for _ in 0..rows {
        let (cy, cx) = (rng.random_range(0.0..1.0f32), rng.random_range(0.0..1.0f32));
        let start = pixels.len();
        for _f in 0..config.frames {
            for y in 0..config.height {
                for x in 0..config.width {
                    let (dy, dx) = (
                        y as f32 / config.height as f32 - cy,
                        x as f32 / config.width as f32 - cx,
                    );
                    let blob = (-(dy * dy + dx * dx) * 20.0).exp();
                    for c in 0..config.image_channels {
                        let noise: f32 = rng.random_range(0.0..0.2);
                        let v = blob * (0.6 + 0.2 * c as f32) + noise;
                        pixels.push((v.clamp(0.0, 1.0) * 255.0).round() as u8);
                    }
                }
            }
        }
        debug_assert_eq!(pixels.len() - start, image);
        for k in 0..outputs {
            targets.push(if k % 2 == 0 { cx - 0.5 } else { cy - 0.5 });
        }
    }
    (pixels, targets)
}

/// What one timed CNN fit measured.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    /// Samples per second of wall-clock time.
    pub wall: f64,
    /// Samples per CPU second of the process (all its threads): on a shared machine this is
    /// what compares across processes run one after the other.
    pub cpu: f64,
    /// The last epoch's mean minibatch loss.
    pub loss: f64,
}

/// `epochs` epochs of the service's CNN fit on `threads` threads.
pub fn apprentice(
    config: &CnnConfig,
    pixels: &[u8],
    targets: &[f32],
    outputs: usize,
    epochs: usize,
    threads: usize,
) -> anyhow::Result<Timing> {
    let rows = targets.len() / outputs;
    let page = Page {
        x: PageInputs::Bytes {
            bytes: pixels.to_vec(),
            dim: config.image_len(),
        },
        targets: PageTargets::Continuous(DMatrix::from_row_slice(rows, outputs, targets)),
    };
    let mut net = Net::Cnn(Box::new(Cnn::new(config.clone(), outputs, 1)?));
    let mut trainer = net.trainer(AdamConfig::default());
    let copies = vec![1u32; rows];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let started = Instant::now();
    let cpu = process_cpu_seconds();
    let mut last = 0.0;
    for _ in 0..epochs {
        let (loss, batches) = train_page(
            &mut net,
            &mut trainer,
            &page,
            &copies,
            64,
            None,
            threads,
            &mut rng,
        )?;
        last = loss / batches.max(1) as f64;
    }
    let seconds = started.elapsed().as_secs_f64();
    let cpu = process_cpu_seconds() - cpu;
    let samples = (rows * epochs) as f64;
    Ok(Timing {
        wall: samples / seconds,
        cpu: samples / cpu.max(0.01),
        loss: last,
    })
}

/// CPU seconds (user and system) this process has spent: `/proc/self/stat`'s utime and stime,
/// in USER_HZ (100) ticks; 0 where it cannot be read.
pub fn process_cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    let after = stat.rfind(')').map_or("", |i| &stat[i + 1..]);
    let ticks: u64 = after
        .split_whitespace()
        .skip(11)
        .take(2)
        .map(|f| f.parse::<u64>().unwrap_or(0))
        .sum();
    ticks as f64 / 100.0
}

/// Writes the CNN's data for `bench/fit_torch.py`.
pub fn write_data(
    dir: &Path,
    args: &CnnArgs,
    config: &CnnConfig,
    pixels: &[u8],
    targets: &[f32],
) -> anyhow::Result<()> {
    std::fs::write(dir.join("cnn.u8"), pixels)?;
    let y: Vec<u8> = targets.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(dir.join("cnn_y.f32"), y)?;
    let conv: Vec<[usize; 3]> = (0..config.channels.len())
        .map(|i| [config.channels[i], config.kernels[i], config.strides[i]])
        .collect();
    let meta = serde_json::json!({
        "rows": targets.len() / args.cnn_outputs, "height": config.height, "width": config.width,
        "channels": config.image_channels, "frames": config.frames, "conv": conv,
        "dense": config.dense, "outputs": args.cnn_outputs, "epochs": args.cnn_epochs,
        "batch_size": 64,
    });
    std::fs::write(dir.join("cnn.json"), meta.to_string())?;
    Ok(())
}

/// Runs `bench/fit_torch.py` in its venv (set up by `bench/setup_torch.sh`); `None`, with the
/// reason printed, when PyTorch cannot be installed or run here.
pub fn torch(args: &CnnArgs, data: &Path, out: &Path, repeats: usize) -> Option<serde_json::Value> {
    let setup = Command::new("bash")
        .arg("bench/setup_torch.sh")
        .arg(&args.torch_venv)
        .status();
    if !matches!(setup, Ok(s) if s.success()) {
        eprintln!(
            "PyTorch is not available (bench/setup_torch.sh failed); skipping the PyTorch side"
        );
        return None;
    }
    let file = out.join("torch.json");
    let status = Command::new(args.torch_venv.join("bin/python"))
        .arg("bench/fit_torch.py")
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(&file)
        .arg("--repeats")
        .arg(repeats.to_string())
        .status();
    if !matches!(status, Ok(s) if s.success()) {
        eprintln!("bench/fit_torch.py failed; skipping the PyTorch side");
        return None;
    }
    serde_json::from_str(&std::fs::read_to_string(&file).ok()?).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        cnn: CnnArgs,
    }

    fn args(extra: &[&str]) -> CnnArgs {
        let mut argv = vec!["bench"];
        argv.extend_from_slice(extra);
        Cli::parse_from(argv).cnn
    }

    #[test]
    fn the_network_comes_from_the_flags_and_bad_ones_are_named() {
        let c = config(&args(&[])).unwrap();
        assert_eq!(
            (c.height, c.width, c.image_channels, c.frames),
            (48, 48, 3, 2)
        );
        assert_eq!(
            (c.channels, c.kernels, c.strides),
            (vec![16, 32], vec![5, 3], vec![2, 2])
        );
        let err = config(&args(&["--cnn-conv", "16x5"])).unwrap_err();
        assert!(err.to_string().contains("--cnn-conv"), "{err}");
        let err = config(&args(&["--cnn-image", "48"])).unwrap_err();
        assert!(err.to_string().contains("--cnn-image"), "{err}");
        assert!(
            config(&args(&["--cnn-image", "4x4"])).is_err(),
            "a 5×5 kernel does not fit"
        );
    }

    #[test]
    fn the_timed_fit_is_the_same_on_one_thread_and_two() {
        let a = args(&[
            "--cnn-image",
            "16x12",
            "--cnn-conv",
            "4x3/2,6x3/1",
            "--cnn-dense",
            "8",
        ]);
        let c = config(&a).unwrap();
        let (pixels, targets) = data(&c, 40, 3, 5);
        assert_eq!(pixels.len(), 40 * 16 * 12 * 3 * 2);
        let one = apprentice(&c, &pixels, &targets, 3, 2, 1).unwrap();
        let two = apprentice(&c, &pixels, &targets, 3, 2, 2).unwrap();
        assert!(one.loss.is_finite() && one.wall > 0.0);
        assert_eq!(one.loss.to_bits(), two.loss.to_bits());
    }
}
