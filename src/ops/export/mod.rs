//! `apprentice export`: what a run has learned, written out in the formats the field's tools
//! read, by asking a running server as the other client commands do: [`policy`], a version as
//! an ONNX model.

pub mod policy;

/// What `apprentice export` writes.
#[derive(clap::Subcommand)]
pub enum ExportCommand {
    /// A policy version as an ONNX model that computes what Act computes: raw observations in,
    /// the action out (with the probabilities for discrete actions). See docs/deploying.md.
    /// Needs a token that may read policies in APPRENTICE_TOKEN when the server has access
    /// control.
    Policy(policy::PolicyArgs),
}

/// Runs one `apprentice export` command.
pub async fn run(command: ExportCommand) -> anyhow::Result<()> {
    match command {
        ExportCommand::Policy(args) => policy::run(&args).await,
    }
}
