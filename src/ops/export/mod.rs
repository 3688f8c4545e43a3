//! `apprentice export`: what a run has learned, written out in the formats the field's tools
//! read, by asking a running server as the other client commands do: [`policy`], a version as
//! an ONNX model; `dataset`, D as a LeRobotDataset ([`crate::ops::dataset`]).

pub mod policy;

/// What `apprentice export` writes.
#[derive(clap::Subcommand)]
pub enum ExportCommand {
    /// A policy version as an ONNX model that computes what Act computes: raw observations in,
    /// the action out (with the probabilities for discrete actions). See docs/deploying.md.
    /// Needs a token that may read policies in APPRENTICE_TOKEN when the server has access
    /// control.
    Policy(policy::PolicyArgs),
    /// Write a run's aggregated dataset D as a LeRobotDataset (v3) folder: meta/info.json,
    /// meta/stats.json, meta/tasks.parquet, meta/episodes/… and data/chunk-000/file-000.parquet
    /// (docs/datasets.md). Written beside --out under a hidden name and renamed when complete.
    /// Needs a token that may read runs in APPRENTICE_TOKEN when the server has access control.
    Dataset(crate::ops::dataset::ExportDatasetArgs),
}

/// Runs one `apprentice export` command.
pub async fn run(command: ExportCommand) -> anyhow::Result<()> {
    match command {
        ExportCommand::Policy(args) => policy::run(&args).await,
        ExportCommand::Dataset(args) => {
            let token = std::env::var("APPRENTICE_TOKEN")
                .ok()
                .filter(|t| !t.is_empty());
            let written = crate::ops::dataset::export_dataset(&args, token.as_deref()).await?;
            println!(
                "wrote {} ({} episodes, {} frames, {} files, {} bytes)",
                args.out.display(),
                written.episodes,
                written.frames,
                written.files,
                written.bytes
            );
            Ok(())
        }
    }
}
