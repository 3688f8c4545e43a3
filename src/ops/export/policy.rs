//! `apprentice export policy --run ID [--version N] --out FILE`: fetches a version as ONNX
//! (`Policies.GetPolicyOnnx`) and writes it to FILE under a temporary name first, renamed at
//! the end, so an export cut short leaves no file that looks complete.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::proto as pb;
use crate::server::MAX_MESSAGE_BYTES;
use crate::worker::{tls_channel, ClientTls};

/// The bearer token, from the environment only (command lines are visible to other users).
const TOKEN_ENV: &str = "APPRENTICE_TOKEN";

#[derive(clap::Args)]
pub struct PolicyArgs {
    /// The run's id (`run-…`).
    #[arg(long)]
    pub run: String,
    /// The version to export; the newest when left out.
    #[arg(long)]
    pub version: Option<u32>,
    /// The file to write (conventionally `….onnx`). An existing file is refused unless --force.
    #[arg(long)]
    pub out: PathBuf,
    /// The element type of the graph's `observation` input: float32, or uint8 read as b / 255.
    /// By default uint8 for a CNN whose observation is all image, float32 otherwise.
    #[arg(long, value_parser = ["float32", "uint8"])]
    pub observation: Option<String>,
    /// Replace --out if it exists.
    #[arg(long)]
    pub force: bool,
    /// The server's gRPC URL.
    #[arg(
        long,
        env = "APPRENTICE_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    pub server: String,
    #[command(flatten)]
    pub tls: ClientTls,
}

/// Fetches the version and writes it to `--out`; prints what it wrote.
pub async fn run(args: &PolicyArgs) -> anyhow::Result<()> {
    if args.out.exists() && !args.force {
        anyhow::bail!(
            "--out: {} already exists; pass --force to replace it",
            args.out.display()
        );
    }
    let token = std::env::var(TOKEN_ENV).ok().filter(|t| !t.is_empty());
    let channel = tls_channel(&args.server, token.as_deref(), &args.tls)?;
    let mut policies = pb::policies_client::PoliciesClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES);
    let observation = match args.observation.as_deref() {
        None => pb::OnnxObservation::Unspecified,
        Some("uint8") => pb::OnnxObservation::Uint8,
        Some(_) => pb::OnnxObservation::Float32,
    };
    let response = policies
        .get_policy_onnx(pb::GetPolicyOnnxRequest {
            run_id: args.run.clone(),
            version: args.version.unwrap_or(0),
            observation: observation as i32,
        })
        .await
        .map_err(|status| {
            anyhow::anyhow!("exporting run {}'s policy: {}", args.run, status.message())
        })?
        .into_inner();
    write_whole(&args.out, &response.model)?;
    println!(
        "wrote {}: run {} version {} as ONNX ({} bytes)",
        args.out.display(),
        args.run,
        response.version,
        response.model.len()
    );
    Ok(())
}

/// Writes `bytes` to `path` through a temporary file in the same folder, flushed to disk and
/// then renamed over `path`: a reader sees no file or the whole one.
fn write_whole(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let folder = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .with_context(|| format!("--out: {} names no file", path.display()))?;
    let partial = folder.join(format!(
        ".{}.partial-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let written = (|| -> std::io::Result<()> {
        let mut file = std::fs::File::create(&partial)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&partial, path)
    })();
    if let Err(err) = written {
        let _ = std::fs::remove_file(&partial);
        return Err(err).with_context(|| format!("writing {}", path.display()));
    }
    Ok(())
}
