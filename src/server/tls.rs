//! TLS on both listeners: rustls (ring, the provider reqwest and sqlx already build), TLS 1.2
//! and 1.3, the certificate and key from PEM files (`--tls-cert`, `--tls-key`) and, with
//! `--tls-client-ca`, only clients presenting a certificate issued by that CA.
//!
//! The certificate is held by a resolver ([`ReloadingCert`]) that every handshake asks, so a
//! reload ([`ServerTls::reload`], on SIGHUP or a changed file: `server/reload.rs`) reaches the
//! next handshake while open connections keep the session they made. A certificate and key
//! that do not belong together, or a file that cannot be read, stop the start with the file's
//! name; a reload that fails keeps the old certificate and says why in a warning.
//!
//! The handshake runs in each connection's own task, bounded by the listener's header read
//! timeout ([`ServerTls::accept`]), never in the accept loop: a client that opens a connection
//! and never finishes its handshake holds up nobody else and is dropped after the timeout.
//! ALPN offers `h2` on the gRPC listener, `h2` and `http/1.1` on the HTTP one.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use anyhow::Context;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio_rustls::rustls::crypto::CryptoProvider;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::rustls::server::{ClientHello, ResolvesServerCert, WebPkiClientVerifier};
use tokio_rustls::rustls::sign::CertifiedKey;
use tokio_rustls::rustls::{RootCertStore, ServerConfig};
use tokio_rustls::server::TlsStream;
use tokio_rustls::TlsAcceptor;

/// The files TLS is served with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The server's certificate chain, PEM, its own certificate first.
    pub cert: PathBuf,
    /// The certificate's private key, PEM (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
    /// PEM certificates of the CAs whose client certificates are accepted; none accepts
    /// clients without a certificate.
    pub client_ca: Option<PathBuf>,
}

/// The crypto provider of every TLS config here: ring, as the clients' (tonic's `tls-ring`).
fn provider() -> Arc<CryptoProvider> {
    // Deprecated for want of post-quantum key exchange; aws-lc-rs, which has it, would add a C
    // build of its own.
    #[allow(deprecated)]
    let provider = tokio_rustls::rustls::crypto::ring::default_provider();
    Arc::new(provider)
}

/// The certificate every handshake is served: the newest that loaded.
#[derive(Debug)]
struct ReloadingCert {
    current: RwLock<Arc<CertifiedKey>>,
}

impl ReloadingCert {
    fn current(&self) -> Arc<CertifiedKey> {
        // The key is replaced whole, so a poisoned lock still holds a whole one.
        self.current
            .read()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .clone()
    }

    fn set(&self, key: CertifiedKey) {
        *self
            .current
            .write()
            .unwrap_or_else(|poisoned| poisoned.into_inner()) = Arc::new(key);
    }
}

impl ResolvesServerCert for ReloadingCert {
    fn resolve(&self, _client_hello: ClientHello<'_>) -> Option<Arc<CertifiedKey>> {
        Some(self.current())
    }
}

/// TLS for both listeners: one acceptor each (they differ in ALPN), sharing the certificate.
#[derive(Clone)]
pub struct ServerTls {
    files: TlsFiles,
    cert: Arc<ReloadingCert>,
    grpc: TlsAcceptor,
    http: TlsAcceptor,
}

impl std::fmt::Debug for ServerTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerTls")
            .field("files", &self.files)
            .finish_non_exhaustive()
    }
}

/// Which listener a connection came in on.
#[derive(Debug, Clone, Copy)]
pub enum Listener {
    Grpc,
    Http,
}

impl ServerTls {
    /// Reads the files and builds both listeners' TLS; an error names the file at fault.
    pub fn load(files: &TlsFiles) -> anyhow::Result<ServerTls> {
        let provider = provider();
        let key = load_certified_key(&files.cert, &files.key, &provider)?;
        let cert = Arc::new(ReloadingCert {
            current: RwLock::new(Arc::new(key)),
        });
        let client_verifier = match &files.client_ca {
            Some(path) => {
                let mut roots = RootCertStore::empty();
                for certificate in read_certificates(path, "TLS client CA file")? {
                    roots.add(certificate).with_context(|| {
                        format!(
                            "the TLS client CA file {} holds a certificate rustls refuses",
                            path.display()
                        )
                    })?;
                }
                Some(
                    WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider.clone())
                        .build()
                        .with_context(|| format!("the TLS client CA file {}", path.display()))?,
                )
            }
            None => None,
        };
        let config = |alpn: &[&[u8]]| -> anyhow::Result<TlsAcceptor> {
            let builder = ServerConfig::builder_with_provider(provider.clone())
                .with_safe_default_protocol_versions()
                .context("TLS 1.2 and 1.3 with ring")?;
            let mut config = match &client_verifier {
                Some(verifier) => builder.with_client_cert_verifier(verifier.clone()),
                None => builder.with_no_client_auth(),
            }
            .with_cert_resolver(cert.clone());
            config.alpn_protocols = alpn.iter().map(|p| p.to_vec()).collect();
            Ok(TlsAcceptor::from(Arc::new(config)))
        };
        Ok(ServerTls {
            files: files.clone(),
            grpc: config(&[b"h2"])?,
            http: config(&[b"h2", b"http/1.1"])?,
            cert,
        })
    }

    /// The files this was loaded from.
    pub fn files(&self) -> &TlsFiles {
        &self.files
    }

    /// Reads the certificate and key again; the next handshakes get them. When they do not
    /// load, the old ones stay and a warning says why; returns whether they loaded.
    pub fn reload(&self) -> bool {
        match load_certified_key(&self.files.cert, &self.files.key, &provider()) {
            Ok(key) => {
                self.cert.set(key);
                tracing::info!(cert = %self.files.cert.display(), "reloaded the TLS certificate");
                true
            }
            Err(err) => {
                tracing::warn!(error = %format!("{err:#}"), "the TLS certificate was not reloaded; the old one stays");
                false
            }
        }
    }

    /// The TLS handshake of a connection that came in on `listener`, given at most `timeout`;
    /// `None` (logged at debug) when it fails or takes longer.
    pub async fn accept<IO>(
        &self,
        listener: Listener,
        stream: IO,
        timeout: Duration,
    ) -> Option<TlsStream<IO>>
    where
        IO: AsyncRead + AsyncWrite + Unpin,
    {
        let acceptor = match listener {
            Listener::Grpc => &self.grpc,
            Listener::Http => &self.http,
        };
        match tokio::time::timeout(timeout, acceptor.accept(stream)).await {
            Ok(Ok(stream)) => Some(stream),
            Ok(Err(err)) => {
                tracing::debug!(?listener, error = %err, "a TLS handshake failed");
                None
            }
            Err(_) => {
                tracing::debug!(
                    ?listener,
                    ?timeout,
                    "a TLS handshake did not finish in time"
                );
                None
            }
        }
    }
}

/// The PEM certificates in `path`; `what` names the file in errors.
fn read_certificates(path: &Path, what: &str) -> anyhow::Result<Vec<CertificateDer<'static>>> {
    let certificates = CertificateDer::pem_file_iter(path)
        .and_then(|certificates| certificates.collect::<Result<Vec<_>, _>>())
        .with_context(|| format!("reading the {what} {}", path.display()))?;
    anyhow::ensure!(
        !certificates.is_empty(),
        "the {what} {} holds no PEM certificate",
        path.display()
    );
    Ok(certificates)
}

/// The certificate chain in `cert` with the private key in `key`, checked to belong together.
fn load_certified_key(
    cert: &Path,
    key: &Path,
    provider: &CryptoProvider,
) -> anyhow::Result<CertifiedKey> {
    let chain = read_certificates(cert, "TLS certificate file")?;
    let private_key = PrivateKeyDer::from_pem_file(key).with_context(|| {
        format!(
            "reading the TLS key file {} (a PEM private key)",
            key.display()
        )
    })?;
    let signing_key = provider
        .key_provider
        .load_private_key(private_key)
        .with_context(|| {
            format!(
                "the TLS key file {} holds a key rustls cannot use",
                key.display()
            )
        })?;
    let certified = CertifiedKey::new(chain, signing_key);
    certified.keys_match().with_context(|| {
        format!(
            "the TLS key file {} is not the key of the certificate in {}",
            key.display(),
            cert.display()
        )
    })?;
    Ok(certified)
}
