//! Reloading what may change under a running server without a restart: the TLS certificate
//! and key, and the access tokens. [`Reloader::reload`] reads them all again (what SIGHUP does:
//! `apprentice serve` calls it); a task started with the server also looks at the files'
//! modification times every [`POLL`] and reloads what changed, so a renewed certificate or a
//! Secret updated in place is picked up unasked.
//!
//! A reload never drops a connection: a new certificate reaches the next handshakes (open
//! connections keep the session they made), a new token set the next calls (a stream already
//! open was authorized when it opened). One that fails keeps what was there and logs a warning
//! that names the file.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use tokio_util::sync::CancellationToken;

use super::tls::ServerTls;
use crate::service::auth::Tokens;

/// How often the files are looked at.
pub const POLL: Duration = Duration::from_secs(5);

/// Where the tokens come from, read again at each reload: the files it reads (watched for
/// changes) and the function that reads them. The command line's configuration builds it
/// (`config.rs`); a server without one keeps the tokens it was started with.
#[derive(Clone)]
pub struct TokenSource {
    files: Vec<PathBuf>,
    load: Arc<dyn Fn() -> anyhow::Result<Tokens> + Send + Sync>,
}

impl TokenSource {
    /// Tokens that `load` reads from `files`.
    pub fn new(
        files: Vec<PathBuf>,
        load: impl Fn() -> anyhow::Result<Tokens> + Send + Sync + 'static,
    ) -> TokenSource {
        TokenSource {
            files,
            load: Arc::new(load),
        }
    }
}

impl std::fmt::Debug for TokenSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TokenSource")
            .field("files", &self.files)
            .finish_non_exhaustive()
    }
}

/// What a reload reaches: the listeners' certificate and the tokens every call is checked
/// against (the handle the core holds). Cloning shares them.
#[derive(Clone, Debug)]
pub struct Reloader {
    pub(super) tls: Option<ServerTls>,
    pub(super) tokens: Tokens,
    pub(super) token_source: Option<TokenSource>,
}

impl Reloader {
    /// Reads the certificate, its key and the tokens again. What fails to load is kept as it
    /// was (and a warning says why).
    pub fn reload(&self) {
        if let Some(tls) = &self.tls {
            tls.reload();
        }
        self.reload_tokens();
    }

    fn reload_tokens(&self) {
        let Some(source) = &self.token_source else {
            return;
        };
        match (source.load)() {
            Ok(tokens) => {
                self.tokens.replace(&tokens);
                tracing::info!(tokens = tokens.len(), "reloaded the access tokens");
            }
            Err(err) => tracing::warn!(
                error = %format!("{err:#}"),
                "the access tokens were not reloaded; the old ones stay"
            ),
        }
    }

    /// The files whose change reloads the certificate, and those whose change reloads the
    /// tokens.
    fn watched(&self) -> (Vec<PathBuf>, Vec<PathBuf>) {
        let tls = self
            .tls
            .iter()
            .flat_map(|tls| [tls.files().cert.clone(), tls.files().key.clone()])
            .collect();
        let tokens = self
            .token_source
            .iter()
            .flat_map(|source| source.files.clone())
            .collect();
        (tls, tokens)
    }

    /// Looks at the files every `poll` until `shutdown`, reloading the certificate when its
    /// file or its key's changed, and the tokens when one of theirs did.
    pub(super) async fn watch(self, poll: Duration, shutdown: CancellationToken) {
        let (tls_files, token_files) = self.watched();
        if tls_files.is_empty() && token_files.is_empty() {
            return;
        }
        let mut tls_seen = modified(&tls_files);
        let mut tokens_seen = modified(&token_files);
        let mut ticks = tokio::time::interval(poll);
        ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = ticks.tick() => {}
                _ = shutdown.cancelled() => return,
            }
            let now = modified(&tls_files);
            if now != tls_seen {
                tls_seen = now;
                if let Some(tls) = &self.tls {
                    tls.reload();
                }
            }
            let now = modified(&token_files);
            if now != tokens_seen {
                tokens_seen = now;
                self.reload_tokens();
            }
        }
    }
}

/// Each file's modification time (following symbolic links, as a Kubernetes Secret's files
/// are), `None` for one that cannot be read now.
fn modified(files: &[PathBuf]) -> BTreeMap<PathBuf, Option<SystemTime>> {
    files
        .iter()
        .map(|file| {
            let time = std::fs::metadata(file).and_then(|m| m.modified()).ok();
            (file.clone(), time)
        })
        .collect()
}
