//! The `fetalfarm` binary as a user runs it.

use std::process::Command;

fn fetalfarm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fetalfarm"))
}

#[test]
fn simulate_writes_the_59_tracings_summary_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    // The paper's run (the default, the periodic orbit, is below).
    let o = fetalfarm()
        .args(["simulate", "--solver", "paper", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let csv = std::fs::read_to_string(out.join("tracings.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 60);
    assert_eq!(header[0], "t");
    assert_eq!(&header[1..], &fetalfarm_shared::TRACING_NAMES[..]);
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 1075);
    // t in seconds since the start: the recorded cycle is the 20th.
    assert!((rows[0][0] - 19.0 * 0.43).abs() < 1e-9, "{}", rows[0][0]);
    assert!((rows[1074][0] - (19.0 * 0.43 + 1074.0 * 4e-4)).abs() < 1e-9);
    let col = |name: &str| 1 + fetalfarm_shared::model::tracings::tracing_index(name).unwrap();
    let p_aa: f64 = rows.iter().map(|r| r[col("p_AA")]).sum::<f64>() / 1075.0;
    assert!((p_aa - 44.4).abs() / 44.4 < 0.15, "mean p_AA {p_aa}");

    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary.as_object().unwrap().len(), 59);
    let s = &summary["p_AA"];
    assert!((s["mean"].as_f64().unwrap() - p_aa).abs() < 1e-9);
    let pi_umb = summary["Q_AOM"]["pi"].as_f64().unwrap();
    assert!((0.7..=1.1).contains(&pi_umb), "{pi_umb}");

    let svg = std::fs::read_to_string(out.join("tracings.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("Umbilical circulation"));

    // The default: the periodic orbit, one cycle of the periodic solver's 1 720 steps.
    let orbit = dir.path().join("orbit");
    let o = fetalfarm()
        .args(["simulate", "--out"])
        .arg(&orbit)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("periodic orbit in"));
    let csv = std::fs::read_to_string(orbit.join("tracings.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 1720);
}

#[test]
fn simulate_applies_overrides_and_files() {
    let dir = tempfile::tempdir().unwrap();
    let params = dir.path().join("p.toml");
    std::fs::write(&params, "[parameters]\nR_PLAC = 6.8\n").unwrap();
    let run = |extra: &[&str], name: &str| {
        let out = dir.path().join(name);
        let o = fetalfarm()
            .arg("simulate")
            .args(extra)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        s["Q_AOM"]["mean"].as_f64().unwrap()
    };
    let reference = run(&[], "ref");
    let from_file = run(&["--params", params.to_str().unwrap()], "file");
    let from_set = run(&["--set", "R_PLAC=6.8"], "set");
    // A doubled placental resistance lowers umbilical flow.
    assert!(from_file < 0.9 * reference, "{from_file} vs {reference}");
    assert_eq!(from_file, from_set);
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&[&str], &str); 5] = [
        (&["--set", "R_NOPE=1"], "R_NOPE"),
        (&["--set", "C_BR=-1"], "C_BR"),
        (&["--dt", "0.00033"], "0.00033"),
        (&["--params", "/nonexistent/p.toml"], "/nonexistent/p.toml"),
        // A cycle count is the paper solver's, and the default is the periodic one.
        (&["--cycles", "5"], "--solver paper"),
    ];
    for (args, culprit) in cases {
        let o = fetalfarm()
            .arg("simulate")
            .args(args)
            .arg("--out")
            .arg(dir.path().join("x"))
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(culprit), "{args:?}: {err}");
    }
    // A set that makes the step blow up is reported as diverged, not written as NaN.
    let o = fetalfarm()
        .args(["simulate", "--set", "C_AA=0.000001", "--out"])
        .arg(dir.path().join("d"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("diverged"));
    assert!(!dir.path().join("d").join("tracings.csv").exists());
}

#[test]
fn bench_json_reports_the_figures() {
    let o = fetalfarm()
        .args([
            "bench",
            "--runs",
            "8",
            "--threads",
            "2",
            "--json",
            "--solver",
            "paper",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["runs"], 8);
    assert_eq!(v["threads"], 2);
    assert_eq!(v["steps_per_run"], 21500);
    let ms = v["ms_per_run"].as_f64().unwrap();
    let rps = v["runs_per_s"].as_f64().unwrap();
    assert!(ms > 0.0 && (ms * rps - 1000.0).abs() < 1e-6);
    let kernels = ["avx512", "avx2", "sse2", "portable"];
    assert!(kernels.contains(&v["kernel"].as_str().unwrap()), "{v}");
    assert!(v["latency_ms"].as_f64().unwrap() > 0.0);
    assert!(v["jacobian_ms"].as_f64().unwrap() > 0.0);
    // A kernel this machine cannot run, or no kernel at all, is refused by name.
    let o = fetalfarm()
        .args(["bench", "--runs", "8", "--kernel", "avx9000", "--json"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--kernel"));
}

#[test]
fn the_web_page_off_loopback_needs_a_client_token() {
    let dir = tempfile::tempdir().unwrap();
    for args in [
        vec![
            "run",
            "--case",
            "C",
            "--guesses",
            "1",
            "--http",
            "0.0.0.0:0",
            "--out",
        ],
        vec![
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--http",
            "0.0.0.0:0",
            "--db",
        ],
    ] {
        let o = fetalfarm()
            .args(&args)
            .arg(dir.path().join("x"))
            .env_remove("FETALFARM_CLIENT_TOKEN")
            .env_remove("FETALFARM_CLIENT_TOKEN_FILE")
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("refusing to serve the web page on 0.0.0.0:0 without a client token"),
            "{args:?}: {err}"
        );
    }
}

/// `fetalfarm design` takes J as the job's posterior would: exactly by default, by central
/// differences for a job whose LM takes a difference stencil; it says which, and both rank
/// the candidates alike.
#[test]
fn design_names_its_jacobian_and_both_rank_alike() {
    let dir = tempfile::tempdir().unwrap();
    let job = dir.path().join("stencil.toml");
    std::fs::write(
        &job,
        "case = \"B\"\nsigma = 0.03\n[lm]\njacobian = \"stencil9\"\n",
    )
    .unwrap();
    let design = |args: &[&str], out: &str| -> (String, serde_json::Value) {
        let out = dir.path().join(out);
        let o = fetalfarm()
            .args(["design", "--threads", "2", "--out"])
            .arg(&out)
            .args(args)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let md = std::fs::read_to_string(out.join("design.md")).unwrap();
        let json = std::fs::read_to_string(out.join("design.json")).unwrap();
        (md, serde_json::from_str(&json).unwrap())
    };
    let (md_e, exact) = design(&["--case", "B", "--sigma", "0.03"], "exact");
    let (md_c, central) = design(&["--job", job.to_str().unwrap()], "central");
    assert_eq!(exact["jacobian"], "exact");
    assert!(
        md_e.contains("one exact Jacobian") && md_e.contains("J exact"),
        "{md_e}"
    );
    assert_eq!(central["jacobian"], "central");
    assert!(
        md_c.contains("J by central differences") && md_c.contains("forward runs"),
        "{md_c}"
    );
    let (ce, cc) = (
        exact["candidates"].as_array().unwrap(),
        central["candidates"].as_array().unwrap(),
    );
    assert_eq!(ce.len(), cc.len());
    assert!(ce.len() >= 40, "case B leaves {} tracings to add", ce.len());
    assert_eq!(ce[0]["tracing"], cc[0]["tracing"]);
    for c in cc {
        let e = ce.iter().find(|e| e["tracing"] == c["tracing"]).unwrap();
        let (a, b) = (
            e["log_det_reduction"].as_f64().unwrap(),
            c["log_det_reduction"].as_f64().unwrap(),
        );
        assert!(
            (a - b).abs() <= 0.01 * a.abs().max(b.abs()).max(0.1),
            "{}: {a} (exact) against {b} (central)",
            c["tracing"]
        );
    }
}

/// Runs `cmd`, which must fail within 60 s; its standard error.
fn refused(mut cmd: Command) -> String {
    for v in [
        "FETALFARM_WORKER_TOKEN",
        "FETALFARM_CLIENT_TOKEN",
        "FETALFARM_WORKER_TOKEN_FILE",
        "FETALFARM_CLIENT_TOKEN_FILE",
    ] {
        if cmd.get_envs().all(|(k, _)| k != v) {
            cmd.env_remove(v);
        }
    }
    let mut child = cmd
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            assert!(!st.success(), "{cmd:?} succeeded");
            break;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("{cmd:?} was not refused: it ran on");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    err
}

#[test]
fn empty_guessable_and_exposed_tokens_are_refused_naming_the_variable_or_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let serve = |envs: &[(&str, &str)], args: &[&str]| {
        let mut c = fetalfarm();
        c.args(["serve", "--listen", "127.0.0.1:0", "--db"])
            .arg(dir.path().join("f.db"))
            .args(args);
        for (k, v) in envs {
            c.env(k, v);
        }
        refused(c)
    };
    // Set but empty is refused, not taken for unset, for every token variable.
    for var in [
        "FETALFARM_WORKER_TOKEN",
        "FETALFARM_CLIENT_TOKEN",
        "FETALFARM_WORKER_TOKEN_FILE",
        "FETALFARM_CLIENT_TOKEN_FILE",
    ] {
        let e = serve(&[(var, "")], &[]);
        assert!(e.contains(&format!("{var} is set but empty")), "{var}: {e}");
    }
    let mut jobs = fetalfarm();
    jobs.args(["jobs", "--coordinator", "http://127.0.0.1:9"])
        .env("FETALFARM_CLIENT_TOKEN", " ");
    let e = refused(jobs);
    assert!(e.contains("FETALFARM_CLIENT_TOKEN is set but empty"), "{e}");
    // A guessable token is refused naming the variable, never showing the token.
    let weak = "abababababababababababab";
    let e = serve(&[("FETALFARM_WORKER_TOKEN", weak)], &[]);
    assert!(
        e.contains("FETALFARM_WORKER_TOKEN is too easy to guess") && !e.contains(weak),
        "{e}"
    );
    // Files of tokens others may read are refused, naming the file and the fix.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let token_file = dir.path().join("worker-token");
        std::fs::write(&token_file, "5c0e9f2a7b41d836e9a0f7c2b5d18e4a\n").unwrap();
        std::fs::set_permissions(&token_file, std::fs::Permissions::from_mode(0o644)).unwrap();
        let shown = token_file.display().to_string();
        let e = serve(&[("FETALFARM_WORKER_TOKEN_FILE", &shown)], &[]);
        assert!(
            e.contains("FETALFARM_WORKER_TOKEN_FILE")
                && e.contains("mode 644")
                && e.contains(&format!("chmod 600 {shown}")),
            "{e}"
        );
        let tokens = dir.path().join("tokens.toml");
        std::fs::write(
            &tokens,
            "[[token]]\nuser = \"alice\"\nrole = \"researcher\"\ntoken = \"5c0e9f2a7b41d836e9a0f7c2b5d18e4a\"\n",
        )
        .unwrap();
        std::fs::set_permissions(&tokens, std::fs::Permissions::from_mode(0o640)).unwrap();
        let shown = tokens.display().to_string();
        let e = serve(&[], &["--tokens", &shown]);
        assert!(
            e.contains(&format!("tokens file {shown}: mode 640"))
                && e.contains(&format!("chmod 600 {shown}")),
            "{e}"
        );
    }
}
