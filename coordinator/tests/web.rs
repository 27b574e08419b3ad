//! The web API against a coordinator running a real (small) job with an in-process worker:
//! access by bearer token and by login, cancel from the page, per-guess progress, the fit,
//! the parameter table, the report files, workers, metrics and health.

mod support;

use std::time::{Duration, Instant};

use axum::Router;
use axum::http::{StatusCode, header};
use fetalfarm_coordinator::web::{WebConfig, router};
use fetalfarm_worker::WorkerConfig;
use serde_json::Value;
use support::{Answer, call, serve};

const CLIENT: &str = "web-test-client-8e06d8faf35b2ef36f47";
const WORKER: &str = "web-test-worker-70d6f6ff35c860d1b682";

/// A growth-restricted fetus: placental resistance raised by 70%, its compliance lowered,
/// cerebral resistance lowered (brain sparing), a few others some % off.
const PATIENT: &str = "[parameters]\nR_PLAC = 5.78\nC_PLAC = 0.16\nR_BR = 8.1\nE_sysL = 2.9\n";

/// Case C (six tracings), three free parameters, two guesses, short PSI and LM stages.
const JOB: &str = r#"
case = "C"
method = "psi+lm"
guesses = 2
seed = 11
truth = "patient.toml"
free = ["R_PLAC", "C_PLAC", "R_BR"]
[psi]
block = 40
budget = 161
[lm]
max_iterations = 8
"#;

const BEARER: &str = "Bearer web-test-client-8e06d8faf35b2ef36f47";

async fn get(r: &Router, uri: &str) -> Answer {
    call(r, "GET", uri, &[("authorization", BEARER)], "").await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_web_api_follows_a_job_from_submission_to_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = support::serve_config(dir.path());
    cfg.worker_token = Some(WORKER.into());
    cfg.client_token = Some(CLIENT.into());
    cfg.farm.scheduler.heartbeat_interval = Duration::from_millis(300);
    let (server, stop) = serve(cfg).await;
    let farm = server.farm.clone();
    let web = router(farm.clone(), WebConfig::single(Some(CLIENT)).unwrap());

    // Access: no token, a wrong one, a wrong login; then a login's session cookie.
    let a = call(&web, "GET", "/api/jobs", &[], "").await;
    assert_eq!(a.status, StatusCode::UNAUTHORIZED);
    assert_eq!(a.json()["error"], "missing bearer token");
    let a = call(
        &web,
        "GET",
        "/api/jobs",
        &[("authorization", "Bearer nope")],
        "",
    )
    .await;
    assert_eq!(a.status, StatusCode::UNAUTHORIZED);
    assert_eq!(a.json()["error"], "wrong token");
    let json = [("content-type", "application/json")];
    let a = call(&web, "POST", "/api/login", &json, r#"{"token":"nope"}"#).await;
    assert_eq!(a.status, StatusCode::UNAUTHORIZED);
    assert!(a.headers.get(header::SET_COOKIE).is_none());
    let a = call(
        &web,
        "POST",
        "/api/login",
        &json,
        &format!(r#"{{"token":"{CLIENT}"}}"#),
    )
    .await;
    assert_eq!(a.status, StatusCode::OK, "{}", a.text());
    let set = a.headers[header::SET_COOKIE].to_str().unwrap().to_string();
    assert!(
        set.contains("HttpOnly") && set.contains("SameSite=Strict"),
        "{set}"
    );
    let cookie = set.split(';').next().unwrap().to_string();
    let a = call(&web, "GET", "/api/whoami", &[("cookie", &cookie)], "").await;
    assert_eq!(a.status, StatusCode::OK);
    assert_eq!(a.json()["user"], "client");
    assert_eq!(a.json()["token_required"], true);
    let a = call(
        &web,
        "GET",
        "/api/whoami",
        &[("cookie", "fetalfarm_session=0000")],
        "",
    )
    .await;
    assert_eq!(a.status, StatusCode::UNAUTHORIZED);

    // A job cancelled from the page (no worker yet, so it cannot have finished). A cookie
    // alone does not cancel: the page's header must come with it.
    let doomed = farm.submit(JOB, Some(PATIENT), None).unwrap();
    let url = format!("/api/jobs/{doomed}/cancel");
    let a = call(&web, "POST", &url, &[("cookie", &cookie)], "").await;
    assert_eq!(a.status, StatusCode::FORBIDDEN, "{}", a.text());
    let with_header = [
        ("cookie", cookie.as_str()),
        ("x-requested-with", "fetalfarm"),
    ];
    let a = call(&web, "POST", &url, &with_header, "").await;
    assert_eq!(a.status, StatusCode::OK, "{}", a.text());
    assert_eq!(a.json()["state"], "cancelled");
    let a = call(&web, "POST", &url, &with_header, "").await;
    assert_eq!(a.status, StatusCode::CONFLICT);
    let a = get(&web, &format!("/api/jobs/{doomed}/files")).await;
    assert_eq!(a.status, StatusCode::CONFLICT);

    // The job to follow, and a worker for it.
    let id = farm.submit(JOB, Some(PATIENT), None).unwrap();
    let mut wcfg = WorkerConfig::new(&format!("http://{}", server.addr), 1);
    wcfg.threads = 2;
    wcfg.name = "web-test".into();
    wcfg.token = Some(WORKER.into());
    wcfg.drain_timeout = Duration::from_secs(1);
    let worker = tokio::spawn(fetalfarm_worker::run(wcfg, stop.signal()));

    let deadline = Instant::now() + Duration::from_secs(300);
    let mut saw_running_guess = false;
    let detail = loop {
        let a = get(&web, &format!("/api/jobs/{id}")).await;
        assert_eq!(a.status, StatusCode::OK, "{}", a.text());
        let d = a.json();
        let guesses = d["guess_list"].as_array().unwrap();
        saw_running_guess |= guesses.iter().any(|g| g["state"] == "running");
        if d["state"] == "done" {
            break d;
        }
        assert!(
            !matches!(d["state"].as_str(), Some("failed" | "cancelled")),
            "{d}"
        );
        assert!(Instant::now() < deadline, "the job did not finish: {d}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert!(saw_running_guess, "no guess was ever seen running");

    // The list: both jobs, with state, progress, runs and time.
    let list = get(&web, "/api/jobs").await.json();
    let jobs = list["jobs"].as_array().unwrap();
    assert_eq!(jobs.len(), 2);
    let row = jobs.iter().find(|j| j["id"] == id.as_str()).unwrap();
    assert_eq!(row["state"], "done");
    assert_eq!(
        (row["stages_done"].as_u64(), row["stages_total"].as_u64()),
        (Some(4), Some(4))
    );
    assert!(row["seconds"].as_f64().unwrap() > 0.0);
    assert_eq!(
        row["owner"], "client",
        "the single-token user owns what it submits"
    );

    // Per guess: through both stages, the objective after each iteration never rising.
    let results = farm.store.results(&id).unwrap();
    let guesses = detail["guess_list"].as_array().unwrap();
    assert_eq!(guesses.len(), 2);
    for g in guesses {
        assert_eq!(g["state"], "done");
        assert_eq!(g["stage"], "psi+lm");
        let trace = g["trace"].as_array().unwrap();
        assert_eq!(trace[0]["method"], "psi");
        assert_eq!(trace[1]["method"], "psi+lm");
        let psi: Vec<f64> = trace[0]["values"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        assert!(psi.len() >= 4, "{psi:?}");
        assert!(psi.windows(2).all(|w| w[1] <= w[0]), "{psi:?}");
        let lm = results
            .iter()
            .find(|r| r.guess == g["guess"].as_u64().unwrap() as u32 && r.method.name() == "psi+lm")
            .unwrap();
        assert_eq!(
            g["best"].as_f64().unwrap(),
            lm.objective.min(psi[psi.len() - 1])
        );
    }

    // The parameter table: the free parameters recovered from the six tracings, the fixed
    // ones at their reference values.
    let params = detail["parameters"].as_array().unwrap();
    assert_eq!(params.len(), 72);
    for p in params {
        let (est, truth) = (
            p["estimate"].as_f64().unwrap(),
            p["truth"].as_f64().unwrap(),
        );
        let err = 100.0 * (est - truth).abs() / truth;
        if p["free"] == true {
            assert!(err < 5.0, "{}: estimate {est}, truth {truth}", p["name"]);
        }
    }
    let mut free: Vec<&str> = params
        .iter()
        .filter(|p| p["free"] == true)
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    free.sort_unstable();
    assert_eq!(free, ["C_PLAC", "R_BR", "R_PLAC"]);

    // The current best fit: one SVG per observed tracing.
    let fit = get(&web, &format!("/api/jobs/{id}/fit")).await.json();
    assert_eq!(fit["best"]["objective"], detail["best"]["objective"]);
    let plots = fit["plots"].as_array().unwrap();
    assert_eq!(plots.len(), detail["observed"].as_array().unwrap().len());
    for p in plots {
        let svg = p["svg"].as_str().unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("<polyline"),
            "{}",
            p["tracing"]
        );
    }

    // The files, as `fetalfarm results` writes them.
    let files = get(&web, &format!("/api/jobs/{id}/files")).await.json();
    let names: Vec<&str> = files["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap())
        .collect();
    for want in [
        "report.md",
        "results.json",
        "runs.csv",
        "params.csv",
        "fit.svg",
    ] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
    let a = get(&web, &format!("/api/jobs/{id}/files/results.json")).await;
    assert_eq!(a.headers[header::CONTENT_TYPE], "application/json");
    let rj = a.json();
    let runs = rj["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4);
    for r in runs {
        let stored = results
            .iter()
            .find(|x| {
                x.guess as u64 == r["guess"].as_u64().unwrap() && x.method.name() == r["method"]
            })
            .unwrap();
        assert_eq!(
            r["objective"].as_f64().unwrap().to_bits(),
            stored.objective.to_bits()
        );
    }
    let a = get(&web, &format!("/api/jobs/{id}/files/report.md")).await;
    assert!(a.text().starts_with("# fetalfarm study"), "{}", a.text());
    let a = get(&web, &format!("/api/jobs/{id}/files/..%2Ffetalfarm.db")).await;
    assert_eq!(a.status, StatusCode::NOT_FOUND);
    let a = get(&web, "/api/jobs/jnothere").await;
    assert_eq!(a.status, StatusCode::NOT_FOUND);
    assert_eq!(a.json()["error"], "no job jnothere");

    // Workers: the one in-process worker, with the tasks it ran.
    let w = get(&web, "/api/workers").await.json();
    let ws = w["workers"].as_array().unwrap();
    assert_eq!(ws.len(), 1, "{w}");
    assert_eq!(ws[0]["name"], "web-test");
    assert_eq!(ws[0]["slots"], 1);
    let done = ws[0]["tasks_done"].as_u64().unwrap();
    // At least four PSI blocks of one piece per guess, then one LM task per guess.
    assert!(done >= 2 * 4 + 2, "{done} tasks");
    assert!(ws[0]["runs_per_second"].as_f64().unwrap() > 0.0);

    // Metrics through prometheus-client, and health.
    let a = call(&web, "GET", "/metrics", &[], "").await;
    assert_eq!(a.status, StatusCode::OK);
    let m = a.text();
    for line in [
        "fetalfarm_jobs_done 1",
        "fetalfarm_jobs_cancelled 1",
        "fetalfarm_workers_alive 1",
        &format!("fetalfarm_tasks_done_total {done}"),
        &format!("fetalfarm_task_latency_seconds_count {done}"),
    ] {
        assert!(m.lines().any(|l| l == line), "no `{line}` in\n{m}");
    }
    assert!(m.trim_end().ends_with("# EOF"));
    let a = call(&web, "GET", "/healthz", &[], "").await;
    assert_eq!((a.status, a.text().as_str()), (StatusCode::OK, "ok\n"));

    // The pages themselves are static and served to anyone (their data is not).
    for page in ["/", &format!("/jobs/{id}"), "/workers", "/login"] {
        let a = call(&web, "GET", page, &[], "").await;
        assert_eq!(a.status, StatusCode::OK);
        assert!(a.text().contains("/static/app.js"), "{page}");
    }

    stop.stop();
    let _ = worker.await;
    let _ = server.server.await;
}
