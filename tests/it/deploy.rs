//! The deployment files in deploy/ parse, and their ports, paths and run spec agree with the
//! server's defaults.

use std::path::{Path, PathBuf};

use apprentice::config::{DEFAULT_GRPC_ADDR, DEFAULT_HTTP_ADDR};
use apprentice::domain::RunSpec;
use serde_norway::Value;

const DATA_DIR: &str = "/var/lib/apprentice";

fn deploy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy")
}

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("deploy/ is readable") {
        let path = entry.expect("an entry").path();
        if path.is_dir() {
            files(&path, out);
        } else {
            out.push(path);
        }
    }
}

/// Every YAML document of a file.
fn yaml_documents(path: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(path).expect("readable");
    serde_norway::Deserializer::from_str(&text)
        .map(|doc| {
            serde::Deserialize::deserialize(doc)
                .unwrap_or_else(|e| panic!("{} does not parse: {e}", path.display()))
        })
        .collect()
}

fn port(addr: &str) -> u16 {
    addr.rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .expect("host:port")
}

#[test]
fn every_yaml_and_json_file_parses() {
    let mut all = Vec::new();
    files(&deploy(), &mut all);
    let mut checked = 0;
    for path in &all {
        match path.extension().and_then(|e| e.to_str()) {
            Some("yaml" | "yml") => {
                assert!(!yaml_documents(path).is_empty(), "{}", path.display());
                checked += 1;
            }
            Some("json") => {
                let text = std::fs::read_to_string(path).expect("readable");
                serde_json::from_str::<serde_json::Value>(&text)
                    .unwrap_or_else(|e| panic!("{} does not parse: {e}", path.display()));
                checked += 1;
            }
            _ => {}
        }
    }
    assert!(checked >= 8, "only {checked} YAML and JSON files");
}

#[test]
fn ports_and_paths_match_the_server_defaults() {
    let (grpc, http) = (port(DEFAULT_GRPC_ADDR), port(DEFAULT_HTTP_ADDR));
    assert_eq!((grpc, http), (50051, 8080));

    // The example config the images and the systemd unit use.
    let toml: toml::Value = toml::from_str(
        &std::fs::read_to_string(deploy().join("apprentice.toml")).expect("readable"),
    )
    .expect("valid TOML");
    assert_eq!(port(toml["grpc_addr"].as_str().expect("grpc_addr")), grpc);
    assert_eq!(port(toml["http_addr"].as_str().expect("http_addr")), http);
    assert_eq!(toml["data_dir"].as_str(), Some(DATA_DIR));

    // The image exposes both ports, keeps the data in a volume, and checks gRPC health.
    let dockerfile = std::fs::read_to_string(deploy().join("Dockerfile")).expect("readable");
    assert!(dockerfile.contains(&format!("EXPOSE {grpc} {http}")));
    assert!(dockerfile.contains(&format!("VOLUME {DATA_DIR}")));
    assert!(dockerfile.contains("HEALTHCHECK") && dockerfile.contains("\"health\""));
    assert!(
        dockerfile.contains("USER apprentice"),
        "the server does not run as root"
    );

    // Compose: the server's ports and volume, and the workers find the run by name.
    let compose = &yaml_documents(&deploy().join("compose.yaml"))[0];
    let server = &compose["services"]["server"];
    let ports: Vec<&str> = server["ports"]
        .as_sequence()
        .expect("ports")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert!(
        ports.contains(&"50051:50051") && ports.contains(&"8080:8080"),
        "{ports:?}"
    );
    let volumes: Vec<&str> = server["volumes"]
        .as_sequence()
        .expect("volumes")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert!(
        volumes.iter().any(|v| v.ends_with(&format!(":{DATA_DIR}"))),
        "{volumes:?}"
    );
    for name in [
        "worker-1",
        "worker-2",
        "prometheus",
        "grafana",
        "create-run",
    ] {
        assert!(
            !compose["services"][name].is_null(),
            "compose has no {name}"
        );
    }

    // Kubernetes: the StatefulSet's ports, probes and volume; the Service's ports.
    let manifests = yaml_documents(&deploy().join("kubernetes/server.yaml"));
    let kind = |k: &str| {
        manifests
            .iter()
            .find(|m| m["kind"].as_str() == Some(k))
            .unwrap_or_else(|| panic!("no {k}"))
    };
    let container = &kind("StatefulSet")["spec"]["template"]["spec"]["containers"][0];
    let container_ports: Vec<u64> = container["ports"]
        .as_sequence()
        .expect("ports")
        .iter()
        .filter_map(|p| p["containerPort"].as_u64())
        .collect();
    assert_eq!(container_ports, [u64::from(grpc), u64::from(http)]);
    assert_eq!(
        container["readinessProbe"]["grpc"]["port"].as_u64(),
        Some(u64::from(grpc))
    );
    assert_eq!(
        container["livenessProbe"]["httpGet"]["path"].as_str(),
        Some("/healthz")
    );
    assert_eq!(
        container["livenessProbe"]["httpGet"]["port"].as_u64(),
        Some(u64::from(http))
    );
    let mounts = container["volumeMounts"].as_sequence().expect("mounts");
    assert!(mounts
        .iter()
        .any(|m| m["name"].as_str() == Some("data") && m["mountPath"].as_str() == Some(DATA_DIR)));
    let service_ports: Vec<u64> = kind("Service")["spec"]["ports"]
        .as_sequence()
        .expect("ports")
        .iter()
        .filter_map(|p| p["port"].as_u64())
        .collect();
    assert_eq!(service_ports, [u64::from(grpc), u64::from(http)]);
    let workers = yaml_documents(&deploy().join("kubernetes/workers.yaml"));
    let deployment = workers
        .iter()
        .find(|m| m["kind"].as_str() == Some("Deployment"))
        .expect("a worker Deployment");
    assert!(deployment["spec"]["replicas"].as_u64() >= Some(2));

    // Prometheus scrapes /metrics on the HTTP port.
    let prometheus = &yaml_documents(&deploy().join("prometheus.yml"))[0];
    let job = &prometheus["scrape_configs"][0];
    assert_eq!(job["metrics_path"].as_str(), Some("/metrics"));
    let target = job["static_configs"][0]["targets"][0]
        .as_str()
        .expect("a target");
    assert_eq!(port(target), http);
}

#[test]
fn the_example_run_specs_are_valid_runs() {
    let file: RunSpec = serde_json::from_str(
        &std::fs::read_to_string(deploy().join("runs/track-dagger.json")).expect("readable"),
    )
    .expect("a run spec");
    file.validate().expect("a valid run");
    let manifests = yaml_documents(&deploy().join("kubernetes/server.yaml"));
    let config = manifests
        .iter()
        .find(|m| m["kind"].as_str() == Some("ConfigMap"))
        .expect("the ConfigMap");
    let inline: RunSpec = serde_json::from_str(
        config["data"]["track-dagger.json"]
            .as_str()
            .expect("the spec"),
    )
    .expect("a run spec");
    assert_eq!(
        inline, file,
        "the ConfigMap carries the same run as deploy/runs/"
    );
}

#[test]
fn the_grafana_dashboard_asks_only_for_metrics_the_server_exports() {
    let text = std::fs::read_to_string(deploy().join("grafana/dashboards/apprentice.json"))
        .expect("readable");
    let dashboard: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    let exported = include_str!(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/src/service/metrics.rs"
    ));
    let mut names = 0;
    for panel in dashboard["panels"].as_array().expect("panels") {
        let expr = panel["targets"][0]["expr"].as_str().expect("an expression");
        for word in expr.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')) {
            if let Some(name) = word.strip_prefix("apprentice_") {
                let base = name
                    .trim_end_matches("_sum")
                    .trim_end_matches("_count")
                    .trim_end_matches("_bucket");
                assert!(
                    exported.contains(&format!("\"apprentice_{base}\"")),
                    "the server exports no apprentice_{base}"
                );
                names += 1;
            }
        }
    }
    assert!(names >= 10);
}

#[test]
fn the_tls_overlay_mounts_the_secret_and_probes_over_tls() {
    let dir = deploy().join("kubernetes/tls");
    let kustomization = &yaml_documents(&dir.join("kustomization.yaml"))[0];
    let listed = |key: &str| -> Vec<String> {
        kustomization[key]
            .as_sequence()
            .expect(key)
            .iter()
            .map(|entry| {
                entry
                    .as_str()
                    .or(entry["path"].as_str())
                    .expect("a path")
                    .to_string()
            })
            .collect()
    };
    for file in listed("resources").into_iter().chain(listed("patches")) {
        assert!(dir.join(&file).is_file(), "{file} is not there");
    }

    // The server's patch: the Secret's files in the variables `serve` reads, and a readiness
    // probe that asks grpc.health.v1 over TLS (the kubelet's gRPC probe speaks plaintext).
    let server = &yaml_documents(&dir.join("server-tls.yaml"))[0];
    let pod = &server["spec"]["template"]["spec"];
    let container = &pod["containers"][0];
    let env: Vec<(&str, &str)> = container["env"]
        .as_sequence()
        .expect("env")
        .iter()
        .filter_map(|v| Some((v["name"].as_str()?, v["value"].as_str()?)))
        .collect();
    let mount = container["volumeMounts"][0]["mountPath"]
        .as_str()
        .expect("the Secret's mount");
    for (name, file) in [
        ("APPRENTICE_TLS_CERT", "tls.crt"),
        ("APPRENTICE_TLS_KEY", "tls.key"),
    ] {
        assert!(
            env.contains(&(name, &*format!("{mount}/{file}"))),
            "{env:?}"
        );
    }
    assert_eq!(
        pod["volumes"][0]["secret"]["secretName"].as_str(),
        Some("apprentice-tls")
    );
    let probe: Vec<&str> = container["readinessProbe"]["exec"]["command"]
        .as_sequence()
        .expect("an exec probe")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert_eq!(
        probe,
        [
            "apprentice",
            "health",
            "--server",
            "https://127.0.0.1:50051",
            "--ca-file",
            &*format!("{mount}/ca.crt")
        ]
    );
    assert!(container["readinessProbe"]["grpc"].is_null());
    assert_eq!(
        container["livenessProbe"]["httpGet"]["scheme"].as_str(),
        Some("HTTPS")
    );

    // The certificate is for the address the probe dials, into the Secret the pod mounts.
    let certificates = yaml_documents(&dir.join("certificate.yaml"));
    let server_certificate = certificates
        .iter()
        .find(|m| m["spec"]["secretName"].as_str() == Some("apprentice-tls"))
        .expect("the server's Certificate");
    assert_eq!(
        server_certificate["spec"]["ipAddresses"][0].as_str(),
        Some("127.0.0.1")
    );

    // The workers dial https:// and trust the CA.
    for manifest in yaml_documents(&dir.join("workers-tls.yaml")) {
        let container = &manifest["spec"]["template"]["spec"]["containers"][0];
        let env = container["env"].as_sequence().expect("env");
        let value = |name: &str| {
            env.iter()
                .find(|v| v["name"].as_str() == Some(name))
                .and_then(|v| v["value"].as_str())
        };
        assert_eq!(value("APPRENTICE_SERVER"), Some("https://apprentice:50051"));
        assert!(value("APPRENTICE_CA_FILE").is_some_and(|f| f.ends_with("/ca.crt")));
    }

    // Compose's TLS profile: the one-shot container makes the files the server serves with.
    let compose = &yaml_documents(&deploy().join("compose.yaml"))[0];
    let certs = &compose["services"]["tls-certs"]["command"];
    assert_eq!(certs[0].as_str(), Some("tls"));
    let server = &compose["services"]["server-tls"]["environment"];
    assert!(server["APPRENTICE_TLS_CERT"]
        .as_str()
        .is_some_and(|f| f.ends_with("cert.pem")));
}
