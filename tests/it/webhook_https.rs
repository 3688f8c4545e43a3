//! The webhook expert over https: a local expert service with a certificate issued at test
//! time by a CA of the test's own (rcgen), served with rustls. A server started with that CA's
//! file (`--webhook-ca-file`) gets its labels; one without it refuses the certificate, and the
//! queue keeps every request.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use apprentice::clock::SystemClock;
use hyper_util::rt::{TokioExecutor, TokioIo};
use hyper_util::server::conn::auto;
use hyper_util::service::TowerToHyperService;
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair};
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer, PrivatePkcs8KeyDer};
use tokio_rustls::rustls::{self, ServerConfig};
use tokio_rustls::TlsAcceptor;

use crate::common::*;
use crate::webhook::{expert_routes, queue_stats, unlabeled, webhook_spec, Expert};

/// A CA (its certificate in PEM, for the CA file) and the expert's certificate and key, for
/// 127.0.0.1 and localhost, issued by it.
struct Pki {
    ca_pem: String,
    certificate: CertificateDer<'static>,
    key: PrivateKeyDer<'static>,
}

fn pki() -> Pki {
    let mut ca = CertificateParams::new(Vec::<String>::new()).expect("CA params");
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, "apprentice test CA");
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().expect("a CA key"))
        .expect("the CA certificate");
    let key = KeyPair::generate().expect("a server key");
    let mut params = CertificateParams::new(vec!["127.0.0.1".to_string(), "localhost".to_string()])
        .expect("server params");
    params
        .distinguished_name
        .push(DnType::CommonName, "expert.test");
    let certificate = params.signed_by(&key, &ca).expect("the server certificate");
    Pki {
        ca_pem: ca.pem(),
        certificate: certificate.der().clone(),
        key: PrivateKeyDer::Pkcs8(PrivatePkcs8KeyDer::from(key.serialize_der())),
    }
}

/// The expert service over https with `pki`'s certificate; returns its URL and the count of
/// TLS handshakes that failed.
async fn https_expert(expert: Arc<Expert>, pki: &Pki) -> (String, Arc<AtomicU64>) {
    // ring, the provider reqwest's rustls uses (deprecated for want of post-quantum key
    // exchange, which a loopback test does without).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .expect("TLS versions")
        .with_no_client_auth()
        .with_single_cert(vec![pki.certificate.clone()], pki.key.clone_key())
        .expect("a server config");
    let acceptor = TlsAcceptor::from(Arc::new(config));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("address");
    let refused = Arc::new(AtomicU64::new(0));
    let routes = expert_routes(expert);
    let counter = refused.clone();
    tokio::spawn(async move {
        loop {
            let Ok((tcp, _)) = listener.accept().await else {
                continue;
            };
            let (acceptor, routes, refused) = (acceptor.clone(), routes.clone(), counter.clone());
            tokio::spawn(async move {
                let Ok(tls) = acceptor.accept(tcp).await else {
                    refused.fetch_add(1, Ordering::SeqCst);
                    return;
                };
                let _ = auto::Builder::new(TokioExecutor::new())
                    .serve_connection(TokioIo::new(tls), TowerToHyperService::new(routes))
                    .await;
            });
        }
    });
    (format!("https://{addr}/label"), refused)
}

/// The log lines written while it is the thread's subscriber (a `#[tokio::test]` runs the
/// server's tasks on the test's thread).
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Captured {
    fn subscriber(&self) -> impl tracing::Subscriber + Send + Sync {
        let writer = self.clone();
        tracing_subscriber::fmt()
            .with_max_level(tracing::Level::WARN)
            .with_ansi(false)
            .with_writer(move || writer.clone())
            .finish()
    }

    fn text(&self) -> String {
        String::from_utf8_lossy(&self.0.lock().unwrap_or_else(|p| p.into_inner())).into_owned()
    }
}

async fn spawn_trusting(dir: &std::path::Path, ca_file: Option<std::path::PathBuf>) -> TestApp {
    let mut options = test_options(dir);
    options.webhook_ca_file = ca_file;
    spawn_app_with(options, Arc::new(SystemClock)).await
}

/// Creates a webhook run labeled by `url` and streams 40 unlabeled steps to it.
async fn queue_forty(app: &TestApp, url: &str) -> String {
    let run = create_run(app, webhook_spec(url, 40)).await;
    let session = open_session(app, &run.id).await;
    let replies = stream(app, vec![batch(&session.session_id, 1, unlabeled(40))]).await;
    assert_eq!(replies[0].as_ref().expect("acked").committed_steps, 40);
    run.id
}

#[tokio::test]
async fn an_https_expert_labels_the_queue_when_its_ca_is_trusted() {
    let pki = pki();
    let dir = tempfile::tempdir().expect("temp dir");
    let ca_file = dir.path().join("expert-ca.pem");
    std::fs::write(&ca_file, &pki.ca_pem).expect("write the CA file");
    let expert = Arc::new(Expert::default());
    expert.up.store(true, Ordering::SeqCst);
    let (url, refused) = https_expert(expert.clone(), &pki).await;

    // Trusting the CA: the labels arrive and the iteration is fit on them.
    let trusting = spawn_trusting(&dir.path().join("trusting"), Some(ca_file)).await;
    let run_id = queue_forty(&trusting, &url).await;
    let update = wait_for_version(&trusting, &run_id, 1).await;
    assert_eq!(update.policy.expect("weights").dataset_size, 40);
    let stats = queue_stats(&trusting.server.http_url(), &run_id).await;
    assert_eq!(stats["labeled"], 40, "{stats}");
    assert_eq!(refused.load(Ordering::SeqCst), 0);
    trusting.server.shutdown().await.expect("clean shutdown");
    let calls = expert.calls.load(Ordering::SeqCst);
    assert!(calls >= 1);

    // Without the CA file the certificate is refused: no call gets through, every request is
    // still queued, the metrics count the failures, and the log says why and what to do.
    let logs = Captured::default();
    let _logging = tracing::subscriber::set_default(logs.subscriber());
    let wary = spawn_trusting(&dir.path().join("wary"), None).await;
    let run_id = queue_forty(&wary, &url).await;
    let base = wary.server.http_url();
    let failed = format!("apprentice_webhook_calls_total{{run=\"{run_id}\",outcome=\"failed\"}} ");
    let mut failures = 0.0;
    for _ in 0..500 {
        let metrics = http()
            .get(format!("{base}/metrics"))
            .send()
            .await
            .expect("metrics")
            .text()
            .await
            .expect("text");
        failures = metrics
            .lines()
            .find_map(|line| line.strip_prefix(&failed))
            .and_then(|v| v.trim().parse::<f64>().ok())
            .unwrap_or(0.0);
        if failures >= 2.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(failures >= 2.0, "the calls failed: {failures}");
    assert!(refused.load(Ordering::SeqCst) >= 2, "the handshakes failed");
    assert_eq!(
        expert.calls.load(Ordering::SeqCst),
        calls,
        "no call got through"
    );
    let log = logs.text();
    let failure = log
        .lines()
        .find(|line| line.contains("expert call failed"))
        .unwrap_or_else(|| panic!("no failed call in the log:\n{log}"));
    eprintln!("without the CA file: {failure}");
    assert!(
        failure.contains("invalid peer certificate") && failure.contains("--webhook-ca-file"),
        "{failure}"
    );
    let stats = queue_stats(&base, &run_id).await;
    assert_eq!(stats["labeled"], 0, "{stats}");
    assert_eq!(
        stats["pending"].as_u64().unwrap_or(0) + stats["leased"].as_u64().unwrap_or(0),
        40,
        "every request is still queued: {stats}"
    );
    wary.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_webhook_ca_file_without_certificates_stops_the_start() {
    let dir = tempfile::tempdir().expect("temp dir");
    let ca_file = dir.path().join("not-a-ca.pem");
    std::fs::write(&ca_file, "not a certificate\n").expect("write");
    let mut options = test_options(dir.path());
    options.webhook_ca_file = Some(ca_file.clone());
    let err = match apprentice::server::start(options, Default::default()).await {
        Ok(_) => panic!("a server started with a CA file that holds no certificate"),
        Err(err) => format!("{err:#}"),
    };
    assert!(err.contains(&ca_file.display().to_string()), "{err}");
}
