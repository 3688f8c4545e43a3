//! The clients' side of TLS: an `https://` server address is dialled over TLS (rustls, as the
//! server's), trusting the CAs of `--ca-file` when one is given and the built-in Mozilla roots
//! otherwise, and presenting `--client-cert` and `--client-key` to a server that asks for a
//! client certificate. A handshake that fails is told in words ([`explain`]): an expired
//! certificate, one from a CA not trusted, one for another host, a server that wants a client
//! certificate, or one that does not speak TLS at all.

use std::error::Error;
use std::path::{Path, PathBuf};

use anyhow::Context;
use tokio_rustls::rustls;
use tonic::transport::{Certificate, ClientTlsConfig, Identity};

/// The TLS files of a client; all optional. Without a CA file the built-in roots are trusted.
#[derive(Debug, Clone, Default, PartialEq, Eq, clap::Args)]
pub struct ClientTls {
    /// A PEM file of the CA certificates an https:// server's certificate is checked against
    /// (a private CA, a self-signed certificate) instead of the built-in Mozilla roots.
    #[arg(long, env = "APPRENTICE_CA_FILE", global = true)]
    pub ca_file: Option<PathBuf>,
    /// A PEM client certificate to present to a server that asks for one (its
    /// --tls-client-ca); needs --client-key.
    #[arg(
        long,
        env = "APPRENTICE_CLIENT_CERT",
        requires = "client_key",
        global = true
    )]
    pub client_cert: Option<PathBuf>,
    /// The PEM private key of --client-cert.
    #[arg(
        long,
        env = "APPRENTICE_CLIENT_KEY",
        requires = "client_cert",
        global = true
    )]
    pub client_key: Option<PathBuf>,
}

impl ClientTls {
    /// The TLS settings of a channel to an `https://` address; an error names the file that
    /// cannot be read.
    pub fn config(&self) -> anyhow::Result<ClientTlsConfig> {
        let config = ClientTlsConfig::new();
        let config = match &self.ca_file {
            Some(path) => config.ca_certificate(Certificate::from_pem(read_pem(
                path,
                "CA file",
                "CERTIFICATE",
            )?)),
            None => config.with_webpki_roots(),
        };
        match (&self.client_cert, &self.client_key) {
            (Some(cert), Some(key)) => Ok(config.identity(Identity::from_pem(
                read_pem(cert, "client certificate file", "CERTIFICATE")?,
                read_pem(key, "client key file", "PRIVATE KEY")?,
            ))),
            (None, None) => Ok(config),
            _ => anyhow::bail!("--client-cert and --client-key go together"),
        }
    }
}

/// The bytes of a PEM file that holds at least one block whose label ends with `label`.
fn read_pem(path: &Path, what: &str, label: &str) -> anyhow::Result<Vec<u8>> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading the {what} {}", path.display()))?;
    let text = String::from_utf8_lossy(&bytes);
    let holds = text
        .lines()
        .filter_map(|line| line.trim().strip_prefix("-----BEGIN "))
        .any(|rest| rest.trim_end_matches('-').ends_with(label));
    anyhow::ensure!(
        holds,
        "the {what} {} holds no PEM {}",
        path.display(),
        label.to_lowercase()
    );
    Ok(bytes)
}

/// What went wrong in a TLS handshake that `err` (or an error it was caused by) reports, in
/// words a user can act on; `None` when it is no TLS error.
pub fn explain(err: &(dyn Error + 'static)) -> Option<String> {
    let mut next = Some(err);
    while let Some(err) = next {
        if let Some(tls) = as_rustls(err) {
            return Some(describe(tls));
        }
        // An alert that comes after the handshake (TLS 1.3 checks the client's certificate
        // then) reaches us through h2, which keeps an I/O error's kind and text only.
        if let Some(alert) = err
            .downcast_ref::<std::io::Error>()
            .and_then(|io| io.get_ref())
            .and_then(|inner| {
                inner
                    .to_string()
                    .strip_prefix("received fatal alert: ")
                    .map(str::to_string)
            })
        {
            return Some(describe_alert(&alert));
        }
        next = err.source();
    }
    None
}

/// An alert the server sent, by the name rustls gives it.
fn describe_alert(alert: &str) -> String {
    let said = match alert {
        "CertificateRequired" | "HandshakeFailure" => {
            "the server wants a client certificate (--client-cert, --client-key)"
        }
        "BadCertificate" | "UnknownCA" | "CertificateUnknown" | "DecryptError" => {
            "the server refused the client certificate (not issued by the CA it trusts)"
        }
        _ => "the server ended the TLS session",
    };
    format!("TLS: {said}: received fatal alert: {alert}")
}

/// `err` as rustls's error: itself, or the error an `io::Error` carries (whose `source` skips
/// it and goes to its source).
fn as_rustls<'a>(err: &'a (dyn Error + 'static)) -> Option<&'a rustls::Error> {
    err.downcast_ref::<rustls::Error>().or_else(|| {
        err.downcast_ref::<std::io::Error>()
            .and_then(|io| io.get_ref())
            .and_then(|inner| inner.downcast_ref::<rustls::Error>())
    })
}

fn describe(err: &rustls::Error) -> String {
    use rustls::{CertificateError as Cert, Error as E};
    let said = match err {
        E::InvalidCertificate(Cert::Expired | Cert::ExpiredContext { .. }) => {
            "the server's certificate has expired"
        }
        E::InvalidCertificate(Cert::NotValidYet | Cert::NotValidYetContext { .. }) => {
            "the server's certificate is not valid yet (is this machine's clock right?)"
        }
        E::InvalidCertificate(Cert::UnknownIssuer) => {
            "the server's certificate is not issued by a trusted CA (give its CA with --ca-file)"
        }
        E::InvalidCertificate(Cert::NotValidForName | Cert::NotValidForNameContext { .. }) => {
            "the server's certificate is for another host name than the address dialled"
        }
        E::InvalidCertificate(Cert::BadSignature) => {
            "the server's certificate is not signed by the trusted CA's key (another CA of the same name?)"
        }
        E::InvalidCertificate(_) => "the server's certificate was refused",
        E::AlertReceived(alert) => return describe_alert(&format!("{alert:?}")),
        E::InvalidMessage(_) => {
            "the server does not speak TLS (is it serving plaintext? then use http://)"
        }
        _ => "the TLS handshake failed",
    };
    format!("TLS: {said}: {err}")
}
