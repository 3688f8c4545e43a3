//! TLS on both listeners, through the real server: certificates made here by a CA of the
//! test's own (rcgen). gRPC and HTTP answer over TLS and refuse plaintext; clients say in words
//! why they refuse a certificate (untrusted, for another host, expired); a handshake that never
//! comes is dropped within the header timeout; a rotated certificate reaches new connections
//! while an open stream goes on; under `--tls-client-ca` only clients with a certificate of
//! that CA connect; and through the binary, SIGHUP reloads the tokens.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use apprentice::clock::SystemClock;
use apprentice::proto as pb;
use apprentice::server::{ServeOptions, TlsFiles};
use apprentice::worker::{channel, tls_channel, ClientTls};
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair,
};
use tokio::io::AsyncReadExt;
use tonic::Code;

use crate::common::*;

/// A CA of the test's own, whose certificate is in `dir/NAME-ca.pem`.
struct Ca {
    issuer: CertifiedIssuer<'static, KeyPair>,
    file: PathBuf,
}

impl Ca {
    fn new(dir: &Path, name: &str) -> Ca {
        let mut params = CertificateParams::new(Vec::<String>::new()).expect("CA params");
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params
            .distinguished_name
            .push(DnType::CommonName, format!("{name} test CA"));
        let issuer = CertifiedIssuer::self_signed(params, KeyPair::generate().expect("a key"))
            .expect("the CA certificate");
        let file = dir.join(format!("{name}-ca.pem"));
        std::fs::write(&file, issuer.pem()).expect("write the CA");
        Ca { issuer, file }
    }

    /// A certificate for `hosts` (a client's when `hosts` is empty), written with its key to
    /// `dir/NAME.pem` and `dir/NAME-key.pem`; expired a day ago when `expired`.
    fn issue(&self, dir: &Path, name: &str, hosts: &[&str], expired: bool) -> (PathBuf, PathBuf) {
        let key = KeyPair::generate().expect("a key");
        let names = hosts.iter().map(|h| h.to_string()).collect::<Vec<_>>();
        let mut params = CertificateParams::new(names).expect("params");
        params.distinguished_name.push(DnType::CommonName, name);
        params.extended_key_usages = vec![if hosts.is_empty() {
            ExtendedKeyUsagePurpose::ClientAuth
        } else {
            ExtendedKeyUsagePurpose::ServerAuth
        }];
        if expired {
            let day = Duration::from_secs(86_400);
            params.not_before = (SystemTime::now() - 3 * day).into();
            params.not_after = (SystemTime::now() - day).into();
        }
        let cert = params.signed_by(&key, &self.issuer).expect("a certificate");
        let (cert_file, key_file) = (
            dir.join(format!("{name}.pem")),
            dir.join(format!("{name}-key.pem")),
        );
        std::fs::write(&cert_file, cert.pem()).expect("write the certificate");
        std::fs::write(&key_file, key.serialize_pem()).expect("write the key");
        (cert_file, key_file)
    }
}

/// A client trusting `ca`, with a client certificate when one is given.
fn trusting(ca: &Ca, client: Option<(PathBuf, PathBuf)>) -> ClientTls {
    let (client_cert, client_key) = client.unzip();
    ClientTls {
        ca_file: Some(ca.file.clone()),
        client_cert,
        client_key,
    }
}

/// A server on `data` serving TLS with `cert` and `key` (and `client_ca`), its handshakes and
/// headers given one second.
async fn tls_app(
    data: &Path,
    (cert, key): (PathBuf, PathBuf),
    client_ca: Option<PathBuf>,
) -> TestApp {
    let options = ServeOptions {
        tls: Some(TlsFiles {
            cert,
            key,
            client_ca,
        }),
        header_read_timeout: Duration::from_secs(1),
        ..test_options(data)
    };
    spawn_app_with(options, Arc::new(SystemClock)).await
}

fn runs_client(
    url: &str,
    token: &str,
    tls: &ClientTls,
) -> pb::runs_client::RunsClient<apprentice::worker::AuthChannel> {
    pb::runs_client::RunsClient::new(tls_channel(url, Some(token), tls).expect("a valid URL"))
}

async fn list_runs(url: &str, token: &str, tls: &ClientTls) -> Result<usize, tonic::Status> {
    runs_client(url, token, tls)
        .list_runs(pb::ListRunsRequest::default())
        .await
        .map(|reply| reply.into_inner().runs.len())
}

#[tokio::test]
async fn grpc_and_http_speak_tls_and_refuse_plaintext_and_certificates_not_trusted() {
    let dir = tempfile::tempdir().expect("temp dir");
    let ca = Ca::new(dir.path(), "main");
    let server_files = ca.issue(dir.path(), "server", &["127.0.0.1"], false);
    let mut app = tls_app(&dir.path().join("data"), server_files, None).await;
    let url = app.server.grpc_url();
    assert!(url.starts_with("https://"), "{url}");
    let tls = trusting(&ca, None);
    app.channel = tls_channel(&url, Some(ADMIN_TOKEN), &tls).expect("a valid URL");

    // Each role over TLS: the admin creates a run, a worker streams to it, a labeler reads it
    // but may not create one.
    let run = create_run(&app, continuous_spec(3, 10, 1)).await;
    let session = open_session(&app, &run.id).await;
    let mut rollouts = pb::rollouts_client::RolloutsClient::new(
        tls_channel(&url, Some(WORKER_TOKEN), &tls).expect("a valid URL"),
    );
    let mut acks = rollouts
        .stream_steps(tokio_stream::iter(vec![batch(
            &session.session_id,
            1,
            steps(1, 0, 5, 3, 1),
        )]))
        .await
        .expect("a worker streams over TLS")
        .into_inner();
    let ack = acks.message().await.expect("healthy").expect("an ack");
    assert_eq!(ack.committed_steps, 5);
    assert_eq!(
        list_runs(&url, LABELER_TOKEN, &tls).await.expect("reads"),
        1
    );
    let status = runs_client(&url, LABELER_TOKEN, &tls)
        .create_run(pb::CreateRunRequest {
            spec: Some(continuous_spec(3, 10, 1)),
            if_absent: false,
        })
        .await
        .expect_err("labelers don't create runs");
    assert_eq!(status.code(), Code::PermissionDenied);
    let status = list_runs(&url, "not-a-token-of-ours", &tls)
        .await
        .expect_err("no such token");
    assert_eq!(status.code(), Code::Unauthenticated);

    // HTTP over TLS: the API, the dashboard and the labeling page.
    let ca_pem = std::fs::read(&ca.file).expect("the CA file");
    let https = |token: &str| {
        let mut headers = reqwest::header::HeaderMap::new();
        headers.insert(
            reqwest::header::AUTHORIZATION,
            format!("Bearer {token}").parse().expect("a header"),
        );
        reqwest::Client::builder()
            .add_root_certificate(reqwest::Certificate::from_pem(&ca_pem).expect("a CA"))
            .default_headers(headers)
            .build()
            .expect("a client")
    };
    let http_url = app.server.http_url();
    assert!(http_url.starts_with("https://"), "{http_url}");
    let runs: serde_json::Value = https(ADMIN_TOKEN)
        .get(format!("{http_url}/v1/runs"))
        .send()
        .await
        .expect("HTTP over TLS")
        .error_for_status()
        .expect("200")
        .json()
        .await
        .expect("JSON");
    assert!(runs.to_string().contains(&run.id), "{runs}");
    for page in ["/dashboard", "/label", "/healthz"] {
        let reply = https(LABELER_TOKEN)
            .get(format!("{http_url}{page}"))
            .send()
            .await
            .expect("HTTP over TLS");
        assert!(reply.status().is_success(), "{page}: {}", reply.status());
    }

    // Plaintext on the TLS ports is refused.
    let plain_grpc = url.replace("https://", "http://");
    let status = pb::runs_client::RunsClient::new(
        channel(&plain_grpc, Some(ADMIN_TOKEN)).expect("a valid URL"),
    )
    .list_runs(pb::ListRunsRequest::default())
    .await
    .expect_err("plaintext gRPC on a TLS port");
    assert_ne!(status.code(), Code::Ok);
    let plain_http = http_url.replace("https://", "http://");
    let reply = http().get(format!("{plain_http}/healthz")).send().await;
    assert!(
        reply.as_ref().map_or(true, |r| !r.status().is_success()),
        "plaintext HTTP on a TLS port: {reply:?}"
    );

    // Certificates the client does not accept, each said in words: a CA it does not trust
    // (the built-in roots), and a name the certificate is not for.
    let status = list_runs(&url, ADMIN_TOKEN, &ClientTls::default())
        .await
        .expect_err("the test CA is not among the built-in roots");
    assert_eq!(status.code(), Code::Unavailable);
    assert!(
        status.message().contains("not issued by a trusted CA"),
        "{}",
        status.message()
    );
    let by_name = url.replace("127.0.0.1", "localhost");
    let status = list_runs(&by_name, ADMIN_TOKEN, &tls)
        .await
        .expect_err("the certificate is for 127.0.0.1 only");
    assert!(
        status.message().contains("for another host name"),
        "{}",
        status.message()
    );

    // A connection that never sends its handshake is closed after the header timeout (1 s
    // here), and holds up nobody meanwhile.
    let mut stalled = tokio::net::TcpStream::connect(app.server.grpc_addr)
        .await
        .expect("connects");
    let started = Instant::now();
    assert_eq!(
        list_runs(&url, ADMIN_TOKEN, &tls).await.expect("answers"),
        1
    );
    assert!(started.elapsed() < Duration::from_millis(900));
    let mut buf = [0u8; 16];
    let read = tokio::time::timeout(Duration::from_secs(5), stalled.read(&mut buf)).await;
    assert!(
        matches!(read, Ok(Ok(0) | Err(_))),
        "the stalled connection is closed: {read:?}"
    );
    let waited = started.elapsed();
    assert!(
        (Duration::from_millis(900)..Duration::from_secs(3)).contains(&waited),
        "closed after {waited:?}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

/// The roles of `auth.rs`, call for call, over TLS: no token or a wrong one refused, a token of
/// the wrong role forbidden, each role doing its work, health and the open routes open.
#[tokio::test]
async fn the_roles_hold_over_tls_as_in_plaintext() {
    let dir = tempfile::tempdir().expect("temp dir");
    let ca = Ca::new(dir.path(), "roles");
    let server_files = ca.issue(dir.path(), "server", &["127.0.0.1"], false);
    let mut app = tls_app(&dir.path().join("data"), server_files, None).await;
    let url = app.server.grpc_url();
    let tls = trusting(&ca, None);
    app.channel = tls_channel(&url, Some(ADMIN_TOKEN), &tls).expect("a valid URL");
    crate::auth::grpc_roles(&app, |token| {
        tls_channel(&url, token, &tls).expect("a valid URL")
    })
    .await;
    let ca_pem = std::fs::read(&ca.file).expect("the CA file");
    crate::auth::http_roles(&app, |token| {
        let mut headers = reqwest::header::HeaderMap::new();
        if let Some(token) = token {
            headers.insert(
                reqwest::header::AUTHORIZATION,
                format!("Bearer {token}").parse().expect("a header"),
            );
        }
        reqwest::Client::builder()
            .add_root_certificate(reqwest::Certificate::from_pem(&ca_pem).expect("a CA"))
            .default_headers(headers)
            .build()
            .expect("a client")
    })
    .await;
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_key_that_is_not_the_certificates_or_a_missing_file_stops_the_start() {
    let dir = tempfile::tempdir().expect("temp dir");
    let ca = Ca::new(dir.path(), "main");
    let (cert, _) = ca.issue(dir.path(), "server", &["127.0.0.1"], false);
    let (_, other_key) = ca.issue(dir.path(), "other", &["127.0.0.1"], false);
    let start = |cert: PathBuf, key: PathBuf| {
        let options = ServeOptions {
            tls: Some(TlsFiles {
                cert,
                key,
                client_ca: None,
            }),
            ..test_options(&dir.path().join("data"))
        };
        apprentice::server::start(options, tokio_util::sync::CancellationToken::new())
    };
    let err = start(cert.clone(), other_key.clone())
        .await
        .err()
        .expect("a key of another certificate");
    let said = format!("{err:#}");
    assert!(
        said.contains(&*other_key.to_string_lossy()) && said.contains("is not the key"),
        "{said}"
    );
    let missing = dir.path().join("missing.pem");
    let err = start(missing.clone(), other_key)
        .await
        .err()
        .expect("no certificate file");
    let said = format!("{err:#}");
    assert!(said.contains(&*missing.to_string_lossy()), "{said}");
}

#[tokio::test]
async fn a_rotated_certificate_reaches_new_connections_while_an_open_stream_goes_on() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (old_ca, new_ca) = (Ca::new(dir.path(), "old"), Ca::new(dir.path(), "new"));
    let (cert, key) = old_ca.issue(dir.path(), "server", &["127.0.0.1"], false);
    let mut app = tls_app(&dir.path().join("data"), (cert.clone(), key.clone()), None).await;
    let url = app.server.grpc_url();
    let (old, new) = (trusting(&old_ca, None), trusting(&new_ca, None));
    app.channel = tls_channel(&url, Some(ADMIN_TOKEN), &old).expect("a valid URL");
    let run = create_run(&app, continuous_spec(3, 10, 1)).await;
    let session = open_session(&app, &run.id).await;

    // A step stream opened under the old certificate.
    let (send, outbound) = tokio::sync::mpsc::channel(4);
    let mut acks = app
        .rollouts()
        .stream_steps(tokio_stream::wrappers::ReceiverStream::new(outbound))
        .await
        .expect("the stream opens")
        .into_inner();
    send.send(batch(&session.session_id, 1, steps(1, 0, 4, 3, 1)))
        .await
        .expect("sent");
    assert_eq!(
        acks.message()
            .await
            .expect("ok")
            .expect("ack")
            .committed_steps,
        4
    );

    // The files are replaced by a certificate of another CA and reloaded (what SIGHUP and a
    // change of the files do).
    let (rotated_cert, rotated_key) = new_ca.issue(dir.path(), "rotated", &["127.0.0.1"], false);
    std::fs::copy(&rotated_cert, &cert).expect("copy");
    std::fs::copy(&rotated_key, &key).expect("copy");
    app.server.reloader().reload();
    assert_eq!(list_runs(&url, ADMIN_TOKEN, &new).await.expect("new CA"), 1);
    let status = list_runs(&url, ADMIN_TOKEN, &old)
        .await
        .expect_err("a new connection gets the new certificate");
    assert!(
        status.message().contains("trusted CA"),
        "{}",
        status.message()
    );
    // The open stream goes on, on its connection of the old certificate.
    send.send(batch(&session.session_id, 2, steps(1, 4, 4, 3, 1)))
        .await
        .expect("sent");
    assert_eq!(
        acks.message()
            .await
            .expect("ok")
            .expect("ack")
            .committed_steps,
        4
    );

    // A reload that fails keeps the certificate it has.
    std::fs::write(&cert, "not a certificate\n").expect("write");
    app.server.reloader().reload();
    assert_eq!(
        list_runs(&url, ADMIN_TOKEN, &new)
            .await
            .expect("still served"),
        1
    );

    // An expired certificate, once reloaded, is refused by the clients, which say so.
    let (expired_cert, expired_key) = new_ca.issue(dir.path(), "expired", &["127.0.0.1"], true);
    std::fs::copy(&expired_cert, &cert).expect("copy");
    std::fs::copy(&expired_key, &key).expect("copy");
    app.server.reloader().reload();
    let status = list_runs(&url, ADMIN_TOKEN, &new)
        .await
        .expect_err("expired");
    assert!(status.message().contains("expired"), "{}", status.message());
    drop(send);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn under_a_client_ca_only_clients_with_its_certificate_connect() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (ca, stranger) = (Ca::new(dir.path(), "main"), Ca::new(dir.path(), "stranger"));
    let server_files = ca.issue(dir.path(), "server", &["127.0.0.1"], false);
    let client = ca.issue(dir.path(), "client", &[], false);
    let foreign = stranger.issue(dir.path(), "foreign", &[], false);
    let app = tls_app(
        &dir.path().join("data"),
        server_files,
        Some(ca.file.clone()),
    )
    .await;
    let url = app.server.grpc_url();

    assert_eq!(
        list_runs(&url, ADMIN_TOKEN, &trusting(&ca, Some(client.clone())))
            .await
            .expect("a client certificate of the CA"),
        0
    );
    // Tokens still decide: the certificate alone is no admin.
    let status = list_runs(&url, "not-a-token-of-ours", &trusting(&ca, Some(client)))
        .await
        .expect_err("no token");
    assert_eq!(status.code(), Code::Unauthenticated);
    for (who, tls) in [
        ("no certificate", trusting(&ca, None)),
        ("another CA's", trusting(&ca, Some(foreign))),
    ] {
        let status = list_runs(&url, ADMIN_TOKEN, &tls).await.expect_err(who);
        assert_eq!(status.code(), Code::Unavailable, "{who}: {status:?}");
        assert!(
            status.message().contains("client certificate"),
            "{who}: {}",
            status.message()
        );
    }
    app.server.shutdown().await.expect("clean shutdown");
}

/// Through the binary: a token removed from the tokens file stops working once SIGHUP is
/// sent, and a hashed one added starts.
#[cfg(unix)]
#[tokio::test]
async fn sighup_reloads_the_tokens_file() {
    use crate::process::{serve_with, signal};
    let dir = tempfile::tempdir().expect("temp dir");
    let tokens = dir.path().join("tokens");
    let (old, new) = ("old-labeler-token-0001", "new-labeler-token-0001");
    std::fs::write(&tokens, format!("# the labelers\nlabeler:{old}\n")).expect("write");
    let tokens_flag = tokens.to_str().expect("a UTF-8 path");
    let served = serve_with(
        &dir.path().join("data"),
        &["--tokens-file", tokens_flag],
        &[],
    );
    let plain = ClientTls::default();
    assert!(list_runs(&served.grpc_url, old, &plain).await.is_ok());
    assert!(list_runs(&served.grpc_url, new, &plain).await.is_err());

    let digest = sha2_hex(new);
    std::fs::write(&tokens, format!("labeler:sha256:{digest}\n")).expect("write");
    signal(&served.child, "HUP");
    // The signal is handled on the server's own time: a few milliseconds.
    let deadline = Instant::now() + Duration::from_secs(3);
    while list_runs(&served.grpc_url, new, &plain).await.is_err() {
        assert!(Instant::now() < deadline, "the new token never worked");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let status = list_runs(&served.grpc_url, old, &plain)
        .await
        .expect_err("the removed token");
    assert_eq!(status.code(), Code::Unauthenticated);
    // The tokens of the environment stay.
    assert!(list_runs(&served.grpc_url, ADMIN_TOKEN, &plain)
        .await
        .is_ok());
}

/// The SHA-256 of `token` in hex, as `sha256sum` prints it.
fn sha2_hex(token: &str) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(token.as_bytes()))
}

/// Through the binary: `tls self-signed` writes the files, `serve` takes them from the
/// environment, `health` reaches it over TLS with `--ca-file` (and says why without), a key of
/// another certificate stops the start naming the file, and `serve --help` tells the options.
#[cfg(unix)]
#[test]
fn the_binary_serves_tls_with_files_from_tls_self_signed() {
    use crate::process::{serve_refused, serve_with};
    use std::process::Command;
    let dir = tempfile::tempdir().expect("temp dir");
    let apprentice = env!("CARGO_BIN_EXE_apprentice");
    for (out, host) in [("tls", "127.0.0.1"), ("other", "localhost")] {
        let made = Command::new(apprentice)
            .args(["tls", "self-signed", "--host", host, "--client", "--out"])
            .arg(dir.path().join(out))
            .output()
            .expect("the binary runs");
        assert!(made.status.success(), "{made:?}");
    }
    let file = |out: &str, name: &str| {
        let path = dir.path().join(out).join(name);
        assert!(path.is_file(), "{} is written", path.display());
        path.to_str().expect("a UTF-8 path").to_string()
    };
    let served = serve_with(
        &dir.path().join("data"),
        &[],
        &[
            ("APPRENTICE_TLS_CERT", &file("tls", "cert.pem")),
            ("APPRENTICE_TLS_KEY", &file("tls", "key.pem")),
        ],
    );
    let server = served.grpc_url.replace("http://", "https://");
    let health = |ca_file: Option<&str>| {
        let mut command = Command::new(apprentice);
        command.args(["health", "--server", &server]);
        if let Some(ca_file) = ca_file {
            command.args(["--ca-file", ca_file]);
        }
        command.output().expect("the binary runs")
    };
    let answered = health(Some(&file("tls", "ca.pem")));
    assert!(answered.status.success(), "{answered:?}");
    assert_eq!(String::from_utf8_lossy(&answered.stdout).trim(), "serving");
    let refused = health(Some(&file("other", "ca.pem")));
    assert!(!refused.status.success());
    let said = String::from_utf8_lossy(&refused.stderr);
    assert!(said.contains("not issued by a trusted CA"), "{said}");

    let said = serve_refused(
        &dir.path().join("data2"),
        &[
            "--tls-cert",
            &file("tls", "cert.pem"),
            "--tls-key",
            &file("other", "key.pem"),
        ],
        &[],
    );
    assert!(
        said.contains(&file("other", "key.pem")) && said.contains("is not the key"),
        "{said}"
    );

    let help = Command::new(apprentice)
        .args(["serve", "--help"])
        .output()
        .expect("the binary runs");
    let help = String::from_utf8_lossy(&help.stdout);
    for option in [
        "--tls-cert",
        "APPRENTICE_TLS_CERT",
        "--tls-key",
        "--tls-client-ca",
        "--tokens-file",
        "SIGHUP",
    ] {
        assert!(help.contains(option), "{option} is not in serve --help");
    }
}

/// Unasked: a tokens file and a certificate that change on disk are read again (every 50 ms
/// here, every 5 s by default), and the change holds for the next call and connection.
#[tokio::test]
async fn changed_files_are_picked_up_without_a_signal() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (old_ca, new_ca) = (Ca::new(dir.path(), "old"), Ca::new(dir.path(), "new"));
    let (cert, key) = old_ca.issue(dir.path(), "server", &["127.0.0.1"], false);
    let tokens_file = dir.path().join("tokens");
    let (old, new) = ("old-worker-token-00001", "new-worker-token-00001");
    std::fs::write(&tokens_file, format!("worker:{old}\n")).expect("write");
    let read = tokens_file.clone();
    let source = apprentice::server::TokenSource::new(vec![tokens_file.clone()], move || {
        let text = std::fs::read_to_string(&read)?;
        Ok(apprentice::service::auth::Tokens::parse(text.lines())?)
    });
    let options = ServeOptions {
        tls: Some(TlsFiles {
            cert: cert.clone(),
            key: key.clone(),
            client_ca: None,
        }),
        tokens: apprentice::service::auth::Tokens::parse([&*format!("worker:{old}")])
            .expect("valid"),
        token_source: Some(source),
        reload_poll: Duration::from_millis(50),
        ..test_options(&dir.path().join("data"))
    };
    let app = spawn_app_with(options, Arc::new(SystemClock)).await;
    let url = app.server.grpc_url();
    let (trust_old, trust_new) = (trusting(&old_ca, None), trusting(&new_ca, None));
    assert!(list_runs(&url, old, &trust_old).await.is_ok());

    std::fs::write(&tokens_file, format!("worker:{new}\n")).expect("write");
    let (rotated_cert, rotated_key) = new_ca.issue(dir.path(), "rotated", &["127.0.0.1"], false);
    std::fs::copy(&rotated_cert, &cert).expect("copy");
    std::fs::copy(&rotated_key, &key).expect("copy");
    let deadline = Instant::now() + Duration::from_secs(3);
    while list_runs(&url, new, &trust_new).await.is_err() {
        assert!(
            Instant::now() < deadline,
            "the new files were never picked up"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let status = list_runs(&url, old, &trust_new)
        .await
        .expect_err("the removed token");
    assert_eq!(status.code(), Code::Unauthenticated);
    assert!(
        list_runs(&url, new, &trust_old).await.is_err(),
        "the old CA's certificate is gone"
    );
    app.server.shutdown().await.expect("clean shutdown");
}
