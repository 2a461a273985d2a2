//! The deployment files of `deploy/` are checked, not built (no container engine is needed):
//! the Kubernetes manifests parse (with PyYAML, which the Python dependencies bring), every
//! flag and `URSA_*` variable they set is one of the binary's, the ports the containers
//! declare are those the flags bind, the probes ask ursa's health routes, the worker's
//! threads follow its CPU limit, and the Dockerfile builds the binary the manifests run.

use crate::common;

use std::path::Path;

use serde_json::Value;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The documents of a YAML file, as JSON values.
fn yaml(path: &Path) -> Option<Vec<Value>> {
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import json, sys, yaml; print(json.dumps(list(yaml.safe_load_all(open(sys.argv[1])))))",
        ])
        .arg(path)
        .output()
        .ok()?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("No module named 'yaml'") {
            common::skip("PyYAML is not installed (make python-deps)");
            return None;
        }
        panic!("{} does not parse: {err}", path.display());
    }
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

/// `ursa <command> --help`: the flags and environment variables of the binary.
fn help(command: &str) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ursa"))
        .args([command, "--help"])
        .output()
        .unwrap();
    assert!(out.status.success());
    String::from_utf8(out.stdout).unwrap()
}

fn port_of(addr: &str) -> u64 {
    addr.rsplit(':').next().unwrap().parse().unwrap()
}

/// Checks one container: its flags and URSA_* variables exist, its ports match its
/// addresses, its probes ask ursa's routes; returns the container.
fn check_container(pod: &Value, config_keys: &[String]) -> Value {
    let container = pod["containers"][0].clone();
    let args: Vec<&str> = container["args"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a.as_str().unwrap())
        .collect();
    let command = args[0];
    assert!(["serve", "worker"].contains(&command), "{args:?}");
    let help = help(command);
    for flag in args.iter().filter(|a| a.starts_with("--")) {
        assert!(
            help.contains(&format!("{flag} ")) || help.contains(&format!("{flag}\n")),
            "`ursa {command}` has no flag {flag}"
        );
    }
    let env: Vec<String> = container["env"]
        .as_array()
        .map(|e| {
            e.iter()
                .map(|v| v["name"].as_str().unwrap().to_string())
                .collect()
        })
        .unwrap_or_default();
    for name in env.iter().chain(config_keys) {
        if name.starts_with("URSA_") {
            assert!(
                help.contains(&format!("[env: {name}")),
                "`ursa {command}` reads no {name}"
            );
        } else {
            assert!(
                name.starts_with("AWS_") || name == "RAYON_NUM_THREADS",
                "an environment variable nothing reads: {name}"
            );
        }
    }
    // Ports: what the container declares is what its flags bind.
    let declared: Vec<(String, u64)> = container["ports"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["name"].as_str().unwrap().to_string(),
                p["containerPort"].as_u64().unwrap(),
            )
        })
        .collect();
    let flag = |name: &str| {
        args.iter()
            .position(|a| *a == name)
            .map(|i| port_of(args[i + 1]))
    };
    assert!(declared.contains(&("http".into(), flag("--http-addr").unwrap())));
    if command == "serve" {
        assert!(declared.contains(&("grpc".into(), flag("--grpc-addr").unwrap())));
        assert_eq!(
            container["livenessProbe"]["grpc"]["port"].as_u64(),
            flag("--grpc-addr"),
            "the gRPC health probe asks the gRPC port"
        );
    }
    assert_eq!(container["readinessProbe"]["httpGet"]["path"], "/readyz");
    assert_eq!(container["readinessProbe"]["httpGet"]["port"], "http");
    container
}

#[test]
fn the_kubernetes_manifests_match_the_binary() {
    let dir = root().join("deploy/k8s");
    let Some(config) = yaml(&dir.join("config.yaml")) else {
        return;
    };
    let kinds: Vec<&str> = config.iter().map(|d| d["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["ConfigMap", "Secret"]);
    let keys: Vec<String> = config
        .iter()
        .flat_map(|d| {
            let data = if d["kind"] == "Secret" {
                &d["stringData"]
            } else {
                &d["data"]
            };
            data.as_object()
                .unwrap()
                .keys()
                .cloned()
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(keys.contains(&"URSA_DATABASE_URL".to_string()));
    assert!(keys.contains(&"URSA_BLOB_URL".to_string()));

    let api = yaml(&dir.join("api.yaml")).unwrap();
    let worker = yaml(&dir.join("worker.yaml")).unwrap();
    let deployment = |docs: &[Value]| {
        docs.iter()
            .find(|d| d["kind"] == "Deployment")
            .unwrap()
            .clone()
    };
    let (api_dep, worker_dep) = (deployment(&api), deployment(&worker));
    let api_c = check_container(&api_dep["spec"]["template"]["spec"], &keys);
    let worker_c = check_container(&worker_dep["spec"]["template"]["spec"], &keys);
    assert!(
        api_c["args"]
            .as_array()
            .unwrap()
            .contains(&Value::from("--no-workers")),
        "API replicas run no jobs"
    );
    assert_eq!(api_c["image"], worker_c["image"], "one image for both");
    // Both read their configuration and secrets.
    for c in [&api_c, &worker_c] {
        let from: Vec<&str> = c["envFrom"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|e| {
                e["configMapRef"]["name"]
                    .as_str()
                    .or(e["secretRef"]["name"].as_str())
            })
            .collect();
        assert_eq!(from, ["ursa-config", "ursa-secrets"]);
    }
    // The selector picks the pods of its Deployment.
    for d in [&api_dep, &worker_dep] {
        assert_eq!(
            d["spec"]["selector"]["matchLabels"],
            d["spec"]["template"]["metadata"]["labels"]
        );
    }
    // The Service routes to the API pods' named ports.
    let service = api.iter().find(|d| d["kind"] == "Service").unwrap();
    assert_eq!(
        service["spec"]["selector"],
        api_dep["spec"]["selector"]["matchLabels"]
    );
    let targets: Vec<&str> = service["spec"]["ports"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["targetPort"].as_str().unwrap())
        .collect();
    assert_eq!(targets, ["http", "grpc"]);
    // Workers: threads from the CPU limit, a grace period longer than the job lease.
    let rayon = worker_c["env"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["name"] == "RAYON_NUM_THREADS")
        .expect("RAYON_NUM_THREADS is set");
    assert_eq!(
        rayon["valueFrom"]["resourceFieldRef"]["resource"],
        "limits.cpu"
    );
    assert!(worker_c["resources"]["limits"]["cpu"].is_string());
    let lease: u64 = config[0]["data"]["URSA_JOB_LEASE_SECS"]
        .as_str()
        .unwrap()
        .parse()
        .unwrap();
    let grace = worker_dep["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
        .as_u64()
        .unwrap();
    assert!(grace > lease, "grace {grace} s, lease {lease} s");
}

#[test]
fn the_dockerfile_builds_the_binary_the_manifests_run() {
    let text = std::fs::read_to_string(root().join("deploy/Dockerfile")).unwrap();
    let stages: Vec<&str> = text.lines().filter(|l| l.starts_with("FROM ")).collect();
    assert!(stages.len() >= 3, "multi-stage: {stages:?}");
    assert!(
        text.contains("cargo chef cook --release"),
        "a cached dependency layer"
    );
    assert!(text.contains("cargo build --release --bin ursa"));
    assert!(
        text.contains("make models"),
        "the models as `make models` makes them"
    );
    // The variables it sets are ursa's.
    let help = help("serve");
    for name in text
        .split(|c: char| c.is_whitespace() || c == '\\')
        .filter_map(|w| w.split_once('=').map(|(k, _)| k))
        .filter(|k| k.starts_with("URSA_"))
    {
        assert!(help.contains(&format!("[env: {name}")), "no {name}");
    }
    // Its ports are those the manifests declare.
    assert!(text.contains("EXPOSE 8080 50051"));
    assert!(text.contains("URSA_HTTP_ADDR=0.0.0.0:8080"));
    assert!(text.contains("URSA_GRPC_ADDR=0.0.0.0:50051"));
}
