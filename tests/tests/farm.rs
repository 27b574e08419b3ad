//! The farm end to end: the real coordinator and worker binaries on loopback, a real SQLite
//! file, faults injected by killing processes.

use std::sync::Mutex;
use std::time::Duration;

use fetalfarm_coordinator::client;
use fetalfarm_proto::v1 as pb;
use fetalfarm_shared::job::{JobSpec, Method};
use fetalfarm_tests::*;

/// The scenarios share two cores and time leases: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn one_and_two_workers_match_the_library_bit_for_bit() {
    let _g = serial();
    let spec = small_job();
    let want = reference(&spec);
    for count in [1, 2] {
        let (dir, coord) = Coordinator::fresh(&[]);
        let _ws = workers(&coord.url(), count, 1, 1);
        runtime().block_on(async {
            let mut c = connect(&coord.url()).await;
            let (id, got) = run_to_done(&mut c, &spec).await;
            assert_eq!(status(&mut c, &id).await.stages_done, 4);
            assert_identical(&want, &got);
            // The report files are written from the farm's results.
            let out = dir.path().join("out");
            client::results(&mut c, &id, &out).await.unwrap();
            assert!(out.join("report.md").exists() && out.join("results.json").exists());
        });
        assert!(coord.metric("fetalfarm_tasks_done_total") >= 10.0);
    }
}

#[test]
fn a_worker_killed_mid_task_loses_nothing() {
    let _g = serial();
    let spec = small_job();
    let want = reference(&spec);
    let (_dir, coord) = Coordinator::fresh(&["--lease-ttl", "1"]);
    let mut victim = worker(&coord.url(), 1, 1, "victim");
    let _other = worker(&coord.url(), 1, 1, "survivor");
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let id = client::submit(&mut c, &spec).await.unwrap();
        // Once work is under way, kill one worker outright.
        wait_for(&mut c, &id, Duration::from_secs(60), is_under_way).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        victim.kill();
        wait_done(&mut c, &id, Duration::from_secs(120)).await;
        assert_identical(&want, &farm_results(&mut c, &id).await);
    });
}

#[test]
fn a_coordinator_killed_mid_job_resumes_on_the_same_store() {
    let _g = serial();
    let mut spec = small_job();
    spec.psi.budget = 601; // long enough to be caught mid-PSI
    let want = reference(&spec);
    let (_dir, mut coord) = Coordinator::fresh(&[]);
    let url = coord.url();
    let _w = worker(&url, 2, 1, "w");
    let id = runtime().block_on(async {
        let mut c = connect(&url).await;
        let id = client::submit(&mut c, &spec).await.unwrap();
        wait_for(&mut c, &id, Duration::from_secs(60), |s| s.stages_done >= 1).await;
        id
    });
    // Restart on the same file and port: the worker reconnects by itself.
    coord.restart();
    let st = runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let st = wait_done(&mut c, &id, Duration::from_secs(120)).await;
        assert_identical(&want, &farm_results(&mut c, &id).await);
        st
    });
    assert_eq!(st.stages_done, 4);
}

#[test]
fn with_every_worker_gone_a_job_waits_past_the_grace_until_one_returns() {
    let _g = serial();
    let spec = small_job();
    let (_dir, coord) = Coordinator::fresh(&["--lease-ttl", "1", "--no-worker-grace", "1"]);
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        // No worker yet, for three graces: the job waits (a gap between two allocations
        // of a batch system must not fail it).
        let id = client::submit(&mut c, &spec).await.unwrap();
        tokio::time::sleep(Duration::from_secs(3)).await;
        let st = status(&mut c, &id).await;
        assert_eq!(st.state, pb::JobState::Running as i32, "{st:?}");
        assert!(coord.metric("fetalfarm_no_worker_seconds") >= 1.0);

        // A worker comes, dies mid-job, another comes back later: the job finishes.
        let mut w = worker(&coord.url(), 1, 1, "first");
        wait_for(&mut c, &id, Duration::from_secs(60), is_under_way).await;
        w.kill();
        tokio::time::sleep(Duration::from_millis(2500)).await;
        let _w2 = worker(&coord.url(), 1, 1, "second");
        wait_done(&mut c, &id, Duration::from_secs(120)).await;
        assert_identical(&reference(&spec), &farm_results(&mut c, &id).await);
    });
}

#[test]
fn a_busy_worker_keeps_its_lease() {
    let _g = serial();
    // One task that runs for several lease times on one thread: an EnKF stage, which is one
    // task (every analysis needs every member). PSI blocks and LM's Jacobians are cut into
    // tasks far shorter than a lease, so they could not show it.
    let mut spec = small_job();
    spec.guesses = 1;
    spec.case = Some("B".into());
    spec.free = None;
    spec.method = "enkf".into();
    spec.enkf.members = 800;
    spec.enkf.cycles = 3;
    let (_dir, coord) = Coordinator::fresh(&["--lease-ttl", "0.5"]);
    let _w = worker(&coord.url(), 1, 1, "busy");
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let id = client::submit(&mut c, &spec).await.unwrap();
        wait_done(&mut c, &id, Duration::from_secs(180)).await;
        let results = farm_results(&mut c, &id).await;
        assert_eq!(results.len(), 1, "one EnKF stage");
        assert_eq!(results[0].method, Method::Enkf);
        // The task outlived the lease time several times over (four leases; it takes about
        // 11 s on a busy 2-vCPU AMD EPYC, half that idle), without a retry.
        assert!(
            results[0].seconds > 2.0,
            "the EnKF task took {} s",
            results[0].seconds
        );
    });
    assert_eq!(coord.metric("fetalfarm_attempts_retried_total"), 0.0);
    assert_eq!(coord.metric("fetalfarm_tasks_done_total"), 1.0);
}

#[test]
fn bad_input_gets_clear_errors_and_the_coordinator_stays_healthy() {
    let _g = serial();
    let (_dir, coord) = Coordinator::fresh(&[]);
    runtime().block_on(async {
        // Wrong and missing tokens.
        for token in [Some("nope"), None] {
            let mut bad = client::connect(&coord.url(), token, None).await.unwrap();
            let e = bad.list(pb::ListRequest {}).await.unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e}");
        }
        let mut c = connect(&coord.url()).await;
        let submit = |spec_toml: &str, targets: &str| pb::SubmitRequest {
            spec_toml: spec_toml.into(),
            truth_toml: String::new(),
            targets_csv: targets.into(),
        };
        let cases = [
            (submit("case = \"B\"\nguesses = [", ""), "job"),
            (submit("case = \"B\"\nfree = [\"R_NOPE\"]", ""), "free"),
            (submit("case = \"B\"\nguesses = 100000000", ""), "guesses"),
            // Beyond the caps: each would have exhausted the memory or run for minutes.
            (
                submit(
                    "case = \"B\"\n[psi]\nblock = 1000000000\nbudget = 2000000000",
                    "",
                ),
                "psi.block",
            ),
            (submit("case = \"B\"\ncycles = 100000", ""), "cycles"),
            (submit("case = \"B\"\ndt = 1e-6", ""), "dt"),
            (
                submit(
                    "case = \"B\"\nmethod = \"enkf\"\n[enkf]\nmembers = 90000",
                    "",
                ),
                "enkf.members",
            ),
            (submit("case = \"Q\"", ""), "case"),
            (submit("case = \"B\"\nmethod = \"magic\"", ""), "method"),
            (submit("colour = \"red\"", ""), "colour"),
            (
                submit("guesses = 1\ntargets = \"m.csv\"", "t,Q_XX\n0,1\n"),
                "targets",
            ),
        ];
        for (req, field) in cases {
            let e = c.submit(req).await.unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
            assert!(e.message().contains(field), "{field}: {}", e.message());
        }
        // A message over the size limit is refused without harm.
        let huge = "x".repeat(40 << 20);
        let e = c.submit(submit("case = \"B\"", &huge)).await.unwrap_err();
        assert!(
            matches!(
                e.code(),
                tonic::Code::ResourceExhausted
                    | tonic::Code::OutOfRange
                    | tonic::Code::InvalidArgument
                    | tonic::Code::Internal
                    | tonic::Code::Unknown
            ),
            "{e}"
        );
        // A job that does not exist.
        let e = c
            .status(pb::JobRef {
                job_id: "jnope".into(),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::NotFound);
        // Still serving.
        let mut c = connect(&coord.url()).await;
        let l = c.list(pb::ListRequest {}).await.unwrap().into_inner();
        assert!(l.jobs.is_empty());
    });
    assert_eq!(coord.metric("fetalfarm_jobs_queued"), 0.0);
}

#[test]
fn a_stored_job_beyond_the_caps_is_parked_and_an_unreadable_one_does_not_stop_the_others() {
    use fetalfarm_coordinator::farm::store::Store;
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("f.db");
    let spec = small_job();
    let spec_toml = toml::to_string(&spec).unwrap();
    {
        // Written by a farm with other caps (or by hand): one job with a block of 10⁹
        // points, which would abort every start on its allocation; one whose row is
        // garbage; one that is fine.
        let store = Store::open(&db).unwrap();
        let mut huge = spec.resolve().unwrap();
        huge.psi.block = 1_000_000_000;
        huge.psi.budget = 2_000_000_000;
        store.insert_job("jhuge", &spec_toml, &huge).unwrap();
        store
            .insert_job("jbroken", &spec_toml, &spec.resolve().unwrap())
            .unwrap();
        store
            .insert_job("jfine", &spec_toml, &spec.resolve().unwrap())
            .unwrap();
        let c = rusqlite::Connection::open(&db).unwrap();
        c.execute("UPDATE jobs SET job = x'a1ff00' WHERE id = 'jbroken'", [])
            .unwrap();
    }
    let coord = Coordinator::start(&db, 0, &[]);
    let _w = worker(&coord.url(), 2, 1, "w");
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let st = wait_for(&mut c, "jhuge", Duration::from_secs(30), |s| {
            s.state == pb::JobState::Parked as i32
        })
        .await;
        assert!(st.error.contains("psi.block"), "{}", st.error);
        // The unreadable one says so by name.
        let e = c
            .status(pb::JobRef {
                job_id: "jbroken".into(),
            })
            .await
            .unwrap_err();
        assert!(e.message().contains("job jbroken"), "{e}");
        wait_done(&mut c, "jfine", Duration::from_secs(300)).await;
        assert_identical(&farm_results(&mut c, "jfine").await, &reference(&spec));
        // Still serving, the parked ones still parked.
        let l = c.list(pb::ListRequest {}).await.unwrap().into_inner();
        assert_eq!(l.jobs.len(), 2, "the unreadable row is not listed");
    });
}

#[test]
fn empty_short_example_and_guessable_tokens_are_refused() {
    for (token, why) in [
        ("change-me-worker-0000", "example token"),
        ("short-token", "characters long"),
        ("abababababababababab", "too easy to guess"),
    ] {
        let out = std::process::Command::new(bin_dir().join("fetalfarm"))
            .args(["serve", "--listen", "127.0.0.1:0", "--db"])
            .arg(tempfile::tempdir().unwrap().path().join("f.db"))
            .env("FETALFARM_WORKER_TOKEN", token)
            .env("FETALFARM_CLIENT_TOKEN", CLIENT_TOKEN)
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("FETALFARM_WORKER_TOKEN") && err.contains(why),
            "{err}"
        );
    }
    let e = fetalfarm_coordinator::server::check_token("T", "   ").unwrap_err();
    assert!(e.to_string().contains("T is empty"), "{e}");
}

#[test]
fn serving_beyond_loopback_without_tokens_is_refused() {
    let out = std::process::Command::new(bin_dir().join("fetalfarm"))
        .args(["serve", "--listen", "0.0.0.0:0", "--db"])
        .arg(tempfile::tempdir().unwrap().path().join("f.db"))
        .env_remove("FETALFARM_WORKER_TOKEN")
        .env_remove("FETALFARM_CLIENT_TOKEN")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("without tokens"), "{err}");
}

#[test]
fn exact_jacobian_lm_on_the_farm_matches_the_library() {
    dual_jacobian_lm_on_the_farm(fetalfarm_shared::methods::lm::JacobianScheme::Exact);
}

/// The orbit's Jacobian goes out as one task per Jacobian.
#[test]
fn orbit_jacobian_lm_on_the_farm_matches_the_library() {
    dual_jacobian_lm_on_the_farm(fetalfarm_shared::methods::lm::JacobianScheme::Orbit);
}

fn dual_jacobian_lm_on_the_farm(scheme: fetalfarm_shared::methods::lm::JacobianScheme) {
    let _g = serial();
    let mut spec = small_job();
    spec.lm.jacobian = scheme;
    // Ten free parameters: two dual passes per Jacobian.
    spec.free = free_params(&[
        "R_BR", "R_PLAC", "C_PLAC", "E_sysL", "R_DV", "K_DV", "C_BR", "U_LO", "E_diaR", "R_MCA",
    ]);
    let want = reference(&spec);
    let (_dir, coord) = Coordinator::fresh(&[]);
    // Two threads on the worker: the two dual passes of a Jacobian run side by side.
    let _w = worker(&coord.url(), 1, 2, "w");
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let (_, got) = run_to_done(&mut c, &spec).await;
        assert_identical(&want, &got);
        assert!(got.iter().any(|r| r.iterations > 0));
    });
}

/// The periodic solver through the farm: PSI's batches and LM's exact Jacobian (the
/// orbit's, in tasks of columns) on one and on two workers give the library's bits.
#[test]
fn periodic_solver_jobs_on_the_farm_match_the_library() {
    let _g = serial();
    let mut spec = small_job();
    spec.solver = "periodic".into();
    spec.free = free_params(&["R_BR", "R_PLAC", "C_PLAC", "E_sysL", "R_DV", "K_DV"]);
    let want = reference(&spec);
    assert!(want.iter().any(|r| r.iterations > 0));
    for count in [1, 2] {
        let (_dir, coord) = Coordinator::fresh(&[]);
        let _ws = workers(&coord.url(), count, 1, 1);
        runtime().block_on(async {
            let mut c = connect(&coord.url()).await;
            let (_, got) = run_to_done(&mut c, &spec).await;
            assert_identical(&want, &got);
        });
    }
}

#[test]
fn enkf_jobs_on_the_farm_match_the_library() {
    let _g = serial();
    let mut spec = small_job();
    spec.method = "enkf+lm".into();
    spec.enkf.members = 24;
    spec.enkf.cycles = 1;
    let want = reference(&spec);
    let (_dir, coord) = Coordinator::fresh(&[]);
    let _w = worker(&coord.url(), 1, 2, "w");
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let (_, got) = run_to_done(&mut c, &spec).await;
        assert_identical(&want, &got);
        assert!(got.iter().any(|r| r.enkf.is_some()));
    });
}

#[test]
fn a_cancelled_job_stops_its_tasks() {
    let _g = serial();
    let mut spec = small_job();
    spec.psi.budget = 4001;
    let (_dir, coord) = Coordinator::fresh(&[]);
    let _w = worker(&coord.url(), 1, 1, "w");
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let id = client::submit(&mut c, &spec).await.unwrap();
        wait_for(&mut c, &id, Duration::from_secs(60), |s| {
            s.state == pb::JobState::Running as i32
        })
        .await;
        tokio::time::sleep(Duration::from_millis(500)).await;
        let st = c
            .cancel(pb::JobRef { job_id: id.clone() })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(st.state, pb::JobState::Cancelled as i32);
        // Nothing of the job stays queued or running.
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        loop {
            if coord.metric("fetalfarm_tasks_queued") == 0.0
                && coord.metric("fetalfarm_tasks_running") == 0.0
            {
                break;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "tasks left after the cancel"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let st = status(&mut c, &id).await;
        assert_eq!(st.state, pb::JobState::Cancelled as i32);
        assert!(st.stages_done < 4);
    });
}

#[test]
fn tls_carries_a_whole_job() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let certs = certs::localhost();
    let (cert_p, key_p, ca_p) = (
        dir.path().join("c.pem"),
        dir.path().join("k.pem"),
        dir.path().join("ca.pem"),
    );
    std::fs::write(&cert_p, &certs.cert).unwrap();
    std::fs::write(&key_p, &certs.key).unwrap();
    std::fs::write(&ca_p, &certs.ca).unwrap();
    let coord = Coordinator::start(
        &dir.path().join("f.db"),
        0,
        &[
            "--tls-cert",
            cert_p.to_str().unwrap(),
            "--tls-key",
            key_p.to_str().unwrap(),
        ],
    );
    let url = format!("https://localhost:{}", coord.addr.port());
    let _w = Proc(
        std::process::Command::new(bin_dir().join("fetalfarm-worker"))
            .args([
                "--coordinator",
                &url,
                "--slots",
                "1",
                "--threads",
                "1",
                "--ca",
                ca_p.to_str().unwrap(),
            ])
            .env("FETALFARM_WORKER_TOKEN", WORKER_TOKEN)
            .env("RUST_LOG", "warn")
            .spawn()
            .unwrap(),
    );
    let mut spec = small_job();
    spec.guesses = 1;
    let want = reference(&spec);
    runtime().block_on(async {
        let ca_pem = std::fs::read(&ca_p).unwrap();
        // Plain text to a TLS port fails; TLS without the CA fails; with it, the job runs.
        let plain = format!("http://127.0.0.1:{}", coord.addr.port());
        if let Ok(mut c) = client::connect(&plain, Some(CLIENT_TOKEN), None).await {
            assert!(c.list(pb::ListRequest {}).await.is_err());
        }
        if let Ok(mut c) = client::connect(&url, Some(CLIENT_TOKEN), None).await {
            assert!(c.list(pb::ListRequest {}).await.is_err());
        }
        let mut c = client::connect(&url, Some(CLIENT_TOKEN), Some(&ca_pem))
            .await
            .unwrap();
        let (_, got) = run_to_done(&mut c, &spec).await;
        assert_identical(&want, &got);
    });
}

/// A one-guess job whose LM stage has many Jacobians of 64 runs (8 free parameters on the
/// 9-point stencil): each Jacobian is cut into several tasks.
fn lm_heavy_job() -> JobSpec {
    let mut spec = small_job();
    spec.guesses = 1;
    spec.free = free_params(&[
        "R_BR", "R_PLAC", "C_PLAC", "E_sysL", "R_DV", "K_DV", "C_BR", "E_diaR",
    ]);
    spec.psi.budget = 121;
    spec.lm.jacobian = fetalfarm_shared::methods::lm::JacobianScheme::Stencil9;
    spec.lm.max_iterations = 10;
    spec
}

#[test]
fn lm_fanned_out_over_one_or_three_workers_matches_the_library_bit_for_bit() {
    let _g = serial();
    let spec = lm_heavy_job();
    let want = reference(&spec);
    let lm = want.iter().find(|r| r.method != Method::Psi).unwrap();
    assert!(lm.iterations >= 4, "{}", lm.termination);
    for count in [1, 3] {
        // Pieces of at most 20 runs: a Jacobian of 64 runs goes out as 4 tasks of 16.
        let (_dir, coord) = Coordinator::fresh(&["--piece", "20"]);
        let _ws = workers(&coord.url(), count, 1, 1);
        runtime().block_on(async {
            let mut c = connect(&coord.url()).await;
            let (_, got) = run_to_done(&mut c, &spec).await;
            assert_identical(&want, &got);
        });
        // PSI's 121 runs in 3 blocks, LM's Jacobians in 4 tasks each, its trial steps.
        let tasks = coord.metric("fetalfarm_tasks_done_total");
        assert!(
            tasks >= (4 * lm.iterations) as f64,
            "{tasks} tasks for {} Jacobians",
            lm.iterations
        );
    }
}

#[test]
fn a_coordinator_killed_during_lm_resumes_bit_for_bit_redoing_at_most_one_jacobian() {
    let _g = serial();
    let spec = lm_heavy_job();
    let want = reference(&spec);
    let (_dir, mut coord) = Coordinator::fresh(&["--piece", "20"]);
    let url = coord.url();
    let mut w = worker(&url, 2, 1, "w");
    let (id, iteration) = runtime().block_on(async {
        let mut c = connect(&url).await;
        let id = client::submit(&mut c, &spec).await.unwrap();
        // Follow the job's events until LM is a few Jacobians in.
        let mut events = c
            .watch(pb::WatchRequest { job_id: id.clone() })
            .await
            .unwrap()
            .into_inner();
        let mut iteration = 0;
        while let Some(ev) = events.message().await.unwrap() {
            if ev.lm_max_iterations > 0 {
                assert_eq!(ev.lm_max_iterations, 10);
                assert!(ev.best.is_finite() && ev.lm_lambda >= 0.0, "{ev:?}");
                iteration = ev.lm_iteration;
                if iteration >= 3 {
                    break;
                }
            }
        }
        (id, iteration)
    });
    assert!(
        iteration >= 3,
        "watch showed LM up to iteration {iteration}"
    );
    // The worker first, so that the runs the coordinator counted are all the runs done.
    w.kill();
    let before = coord.metric("fetalfarm_evaluations_total");
    coord.restart();
    let _w = worker(&coord.url(), 2, 1, "w2");
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        wait_done(&mut c, &id, Duration::from_secs(180)).await;
        assert_identical(&want, &farm_results(&mut c, &id).await);
    });
    let after = coord.metric("fetalfarm_evaluations_total");
    let needed = want.iter().map(|r| r.evaluations).max().unwrap() as f64;
    let redone = before + after - needed;
    // 8 free parameters × 8 stencil runs: one Jacobian.
    assert!(
        (0.0..=64.0).contains(&redone),
        "{before} + {after} runs for {needed}: {redone} redone"
    );
}
