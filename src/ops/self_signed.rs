//! `apprentice tls self-signed`: a private CA and a server certificate it issues, for a
//! deployment without a CA of its own (the compose file's one-shot container makes them) and
//! for tests. The clients trust the CA's certificate (`--ca-file`, the Python client's
//! `ca_file=`); with `--client` a client certificate is issued too, for `--tls-client-ca`.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use anyhow::Context;
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair,
};

/// What [`issue`] makes, in PEM.
pub struct Issued {
    /// The CA's certificate: what clients trust.
    pub ca: String,
    /// The server's certificate, for `hosts`, and its key.
    pub cert: String,
    pub key: String,
    /// A client certificate and its key, when asked for.
    pub client: Option<(String, String)>,
}

/// A fresh CA and, issued by it and valid for `days` from now, a server certificate for
/// `hosts` (names or IP addresses) and, with `client`, a client certificate. The CA's key is
/// not kept: nothing more can be issued by it.
pub fn issue(hosts: &[String], days: u32, client: bool) -> anyhow::Result<Issued> {
    anyhow::ensure!(!hosts.is_empty(), "give at least one --host");
    anyhow::ensure!((1..=3650).contains(&days), "--days must be in 1..=3650");
    let now = SystemTime::now();
    let until = now + Duration::from_secs(u64::from(days) * 86_400);
    let mut ca = CertificateParams::new(Vec::<String>::new()).context("the CA's parameters")?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    // A name of its own: clients pick the CA of a certificate by its issuer's name, so two
    // CAs of one name would take each other's certificates for forgeries.
    let serial = uuid::Uuid::new_v4().simple().to_string();
    ca.distinguished_name.push(
        DnType::CommonName,
        format!("apprentice self-signed CA {}", &serial[..12]),
    );
    ca.not_before = now.into();
    ca.not_after = until.into();
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().context("the CA's key")?)
        .context("the CA's certificate")?;

    let leaf =
        |names: Vec<String>, common_name: &str, purpose| -> anyhow::Result<(String, String)> {
            let key = KeyPair::generate().context("a key")?;
            let mut params = CertificateParams::new(names)
                .with_context(|| format!("the names of {common_name}'s certificate"))?;
            params
                .distinguished_name
                .push(DnType::CommonName, common_name);
            params.extended_key_usages = vec![purpose];
            params.not_before = now.into();
            params.not_after = until.into();
            let certificate = params
                .signed_by(&key, &ca)
                .with_context(|| format!("{common_name}'s certificate"))?;
            Ok((certificate.pem(), key.serialize_pem()))
        };
    let (cert, key) = leaf(
        hosts.to_vec(),
        &hosts[0],
        ExtendedKeyUsagePurpose::ServerAuth,
    )?;
    let client = client
        .then(|| {
            leaf(
                Vec::new(),
                "apprentice client",
                ExtendedKeyUsagePurpose::ClientAuth,
            )
        })
        .transpose()?;
    Ok(Issued {
        ca: ca.pem(),
        cert,
        key,
        client,
    })
}

/// Writes what [`issue`] makes into `out` (made if missing): `ca.pem`, `cert.pem`, `key.pem`,
/// and with `client` also `client.pem` and `client-key.pem`; the keys readable by their owner
/// only. Returns the files written.
pub fn write(
    out: &Path,
    hosts: &[String],
    days: u32,
    client: bool,
) -> anyhow::Result<Vec<PathBuf>> {
    let issued = issue(hosts, days, client)?;
    std::fs::create_dir_all(out).with_context(|| format!("making the folder {}", out.display()))?;
    let mut files = vec![
        ("ca.pem", issued.ca, false),
        ("cert.pem", issued.cert, false),
        ("key.pem", issued.key, true),
    ];
    if let Some((cert, key)) = issued.client {
        files.push(("client.pem", cert, false));
        files.push(("client-key.pem", key, true));
    }
    let mut written = Vec::new();
    for (name, pem, secret) in files {
        let path = out.join(name);
        write_file(&path, pem.as_bytes(), secret)
            .with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(unix)]
fn write_file(path: &Path, bytes: &[u8], secret: bool) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(if secret { 0o600 } else { 0o644 })
        .open(path)?;
    file.write_all(bytes)
}

#[cfg(not(unix))]
fn write_file(path: &Path, bytes: &[u8], _secret: bool) -> std::io::Result<()> {
    std::fs::write(path, bytes)
}
