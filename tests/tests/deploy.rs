//! The deployment files: every Kubernetes manifest parses and its references hold (names,
//! labels, ports, the Secret and its keys, probes, grace periods); the compose file and the
//! Slurm script say what the docs promise.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use yaml_rust2::{Yaml, YamlLoader};

fn deploy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .join("deploy")
}

fn docs(path: &str) -> Vec<Yaml> {
    let text = std::fs::read_to_string(deploy().join(path)).unwrap();
    YamlLoader::load_from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn s(y: &Yaml) -> &str {
    y.as_str().unwrap_or_else(|| panic!("not a string: {y:?}"))
}

fn by_kind(all: &[Yaml]) -> BTreeMap<String, &Yaml> {
    all.iter()
        .map(|d| {
            (
                format!("{}/{}", s(&d["kind"]), s(&d["metadata"]["name"])),
                d,
            )
        })
        .collect()
}

fn labels(y: &Yaml) -> Vec<(String, String)> {
    y.as_hash()
        .map(|h| {
            h.iter()
                .map(|(k, v)| (s(k).to_string(), s(v).to_string()))
                .collect()
        })
        .unwrap_or_default()
}

fn arg_after<'a>(args: &'a [Yaml], flag: &str) -> &'a str {
    let i = args
        .iter()
        .position(|a| a.as_str() == Some(flag))
        .unwrap_or_else(|| panic!("no {flag}"));
    s(&args[i + 1])
}

#[test]
fn kubernetes_manifests_parse_and_reference_each_other() {
    // The Secret is made by deploy/make-tokens.sh, with tokens the coordinator takes.
    let made = std::process::Command::new("bash")
        .arg(deploy().join("make-tokens.sh"))
        .arg("k8s")
        .output()
        .unwrap();
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let mut all =
        yaml_rust2::YamlLoader::load_from_str(&String::from_utf8(made.stdout).unwrap()).unwrap();
    for f in ["k8s/coordinator.yaml", "k8s/worker.yaml"] {
        all.extend(docs(f));
    }
    let objs = by_kind(&all);
    let secret = objs["Secret/fetalfarm-tokens"];
    let keys: Vec<&str> = secret["stringData"]
        .as_hash()
        .unwrap()
        .keys()
        .map(s)
        .collect();
    let token = |k: &str| s(&secret["stringData"][k]).to_string();
    fetalfarm_coordinator::farm::auth::Tokens::single(
        Some(&token("worker-token")),
        Some(&token("client-token")),
    )
    .expect("the made tokens are accepted");
    assert_eq!(token("worker-token").len(), 64);
    let service = objs["Service/fetalfarm-coordinator"];
    let sts = objs["StatefulSet/fetalfarm-coordinator"];
    let workers = objs["Deployment/fetalfarm-worker"];

    // The Service selects the coordinator's pods and names its ports.
    let pod_labels = labels(&sts["spec"]["template"]["metadata"]["labels"]);
    for l in labels(&service["spec"]["selector"]) {
        assert!(
            pod_labels.contains(&l),
            "service selector {l:?} matches no coordinator label"
        );
    }
    for l in labels(&sts["spec"]["selector"]["matchLabels"]) {
        assert!(pod_labels.contains(&l), "statefulset selector {l:?}");
    }
    assert_eq!(
        s(&sts["spec"]["serviceName"]),
        s(&service["metadata"]["name"])
    );
    let c = &sts["spec"]["template"]["spec"]["containers"][0];
    let ports: BTreeMap<&str, i64> = c["ports"]
        .as_vec()
        .unwrap()
        .iter()
        .map(|p| (s(&p["name"]), p["containerPort"].as_i64().unwrap()))
        .collect();
    let mut grpc_port = 0;
    for p in service["spec"]["ports"].as_vec().unwrap() {
        assert!(
            ports.contains_key(s(&p["targetPort"])),
            "service targetPort {:?}",
            p["targetPort"]
        );
        if s(&p["name"]) == "grpc" {
            grpc_port = p["port"].as_i64().unwrap();
        }
    }
    let args = c["args"].as_vec().unwrap();
    assert!(arg_after(args, "--listen").ends_with(&format!(":{}", ports["grpc"])));
    // Off loopback: TLS, or --insecure (documented in the manifest) for the kubelet's probes.
    assert!(
        args.iter()
            .any(|a| matches!(a.as_str(), Some("--insecure" | "--tls-cert"))),
        "the coordinator listens off loopback in plain text without --insecure"
    );
    assert!(arg_after(args, "--metrics").ends_with(&format!(":{}", ports["metrics"])));
    assert_eq!(
        c["readinessProbe"]["grpc"]["port"].as_i64(),
        Some(ports["grpc"])
    );
    // The store lives on the claimed volume.
    let claim = s(&sts["spec"]["volumeClaimTemplates"][0]["metadata"]["name"]);
    let mount = &c["volumeMounts"][0];
    assert_eq!(s(&mount["name"]), claim);
    assert!(arg_after(args, "--db").starts_with(s(&mount["mountPath"])));

    // Workers reach the coordinator through the Service, with the worker token.
    let w = &workers["spec"]["template"]["spec"]["containers"][0];
    let wargs = w["args"].as_vec().unwrap();
    assert_eq!(
        arg_after(wargs, "--coordinator"),
        format!("http://{}:{grpc_port}", s(&service["metadata"]["name"]))
    );
    let health: i64 = arg_after(wargs, "--health")
        .rsplit(':')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(w["readinessProbe"]["grpc"]["port"].as_i64(), Some(health));
    assert_eq!(w["livenessProbe"]["grpc"]["port"].as_i64(), Some(health));
    let drain: i64 = arg_after(wargs, "--drain-timeout").parse().unwrap();
    let grace = workers["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
        .as_i64()
        .unwrap();
    assert!(
        drain < grace,
        "the drain ({drain} s) must end inside the grace period ({grace} s)"
    );
    assert!(w["resources"]["requests"]["cpu"].as_str().is_some());

    // Every secret reference names the Secret and one of its keys.
    for (container, want) in [(c, 2), (w, 1)] {
        let refs: Vec<&Yaml> = container["env"]
            .as_vec()
            .unwrap()
            .iter()
            .filter(|e| !e["valueFrom"].is_badvalue())
            .collect();
        assert_eq!(refs.len(), want);
        for e in refs {
            let r = &e["valueFrom"]["secretKeyRef"];
            assert_eq!(s(&r["name"]), s(&secret["metadata"]["name"]));
            assert!(
                keys.contains(&s(&r["key"])),
                "no key {:?} in the Secret",
                r["key"]
            );
        }
    }
}

#[test]
fn compose_file_and_slurm_script_are_what_the_docs_say() {
    let compose = &docs("docker-compose.yml")[0];
    let svc = &compose["services"];
    assert_eq!(svc["worker"]["scale"].as_i64(), Some(2));
    assert!(!svc["coordinator"]["healthcheck"].is_badvalue());
    assert!(s(&svc["coordinator"]["volumes"][0]).starts_with("store:"));
    let wargs = svc["worker"]["command"].as_vec().unwrap();
    assert_eq!(arg_after(wargs, "--coordinator"), "http://coordinator:7070");
    // Plain text on the private network only: --insecure, and the ports on loopback.
    let cargs = svc["coordinator"]["command"].as_vec().unwrap();
    assert!(cargs.iter().any(|a| a.as_str() == Some("--insecure")));
    for p in svc["coordinator"]["ports"].as_vec().unwrap() {
        assert!(
            s(p).starts_with("127.0.0.1:"),
            "port {p:?} published off loopback"
        );
    }
    // The env file is made by deploy/make-tokens.sh.
    let dir = tempfile::tempdir().unwrap();
    let env = dir.path().join("fetalfarm.env");
    let made = std::process::Command::new("bash")
        .arg(deploy().join("make-tokens.sh"))
        .arg("env")
        .arg(&env)
        .output()
        .unwrap();
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let text = std::fs::read_to_string(&env).unwrap();
    let var = |k: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(&format!("{k}=")))
            .unwrap_or_else(|| panic!("no {k} in {text}"))
            .to_string()
    };
    fetalfarm_coordinator::farm::auth::Tokens::single(
        Some(&var("FETALFARM_WORKER_TOKEN")),
        Some(&var("FETALFARM_CLIENT_TOKEN")),
    )
    .expect("the made tokens are accepted");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&env).unwrap().permissions().mode();
        assert_eq!(
            mode & 0o077,
            0,
            "the env file is readable by others: {mode:o}"
        );
    }
    let again = std::process::Command::new("bash")
        .arg(deploy().join("make-tokens.sh"))
        .arg("env")
        .arg(&env)
        .output()
        .unwrap();
    assert!(
        !again.status.success(),
        "an existing env file is left alone"
    );
    assert_eq!(std::fs::read_to_string(&env).unwrap(), text);
    // One token in a file of its own (for `…_TOKEN_FILE`): private, and accepted.
    let one = dir.path().join("worker-token");
    let made = std::process::Command::new("bash")
        .arg(deploy().join("make-tokens.sh"))
        .arg("file")
        .arg(&one)
        .output()
        .unwrap();
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    fetalfarm_coordinator::farm::auth::check_private_file("token file", &one)
        .expect("the token file is private");
    fetalfarm_coordinator::farm::auth::check_token(
        "the token file",
        std::fs::read_to_string(&one).unwrap().trim(),
    )
    .expect("the made token is accepted");

    let slurm = std::fs::read_to_string(deploy().join("slurm/fetalfarm-workers.sbatch")).unwrap();
    assert!(slurm.contains("#SBATCH --ntasks-per-node=1"));
    assert!(slurm.contains("srun --ntasks-per-node=1"));
    assert!(slurm.contains("--threads \"$CORES\""));
    let st = std::process::Command::new("bash")
        .arg("-n")
        .arg(deploy().join("slurm/fetalfarm-workers.sbatch"))
        .status()
        .unwrap();
    assert!(st.success(), "the sbatch script does not parse");
}
