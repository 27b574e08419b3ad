//! Faults injected at every step, each bounded in time, each ending with results identical
//! to the library run and nothing lost or duplicated in the store:
//! - a hostile worker (wrong counts, a result for another guess, −∞ and NaN, invalid-input
//!   claims, a report under another worker's id) beside an honest one;
//! - a full disk mid-job (the store's free pages taken up, its file capped at its size with
//!   SQLite's `max_page_count`): writes fail and are retried, the job waits, and goes on once
//!   space returns;
//! - a chaos run of real processes: 3 workers killed (SIGKILL) and restarted again and
//!   again, the coordinator killed twice and restarted on the same store, one worker stopped
//!   (SIGSTOP) for 20 s. Slow, so `#[ignore]`d; `.ci/run` runs it.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use fetalfarm_coordinator::client;
use fetalfarm_proto::v1 as pb;
use fetalfarm_proto::v1::worker_service_client::WorkerServiceClient;
use fetalfarm_shared::methods::study::{GuessTask, RunResult};
use fetalfarm_tests::*;

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

type WorkerClient = WorkerServiceClient<
    tonic::codegen::InterceptedService<tonic::transport::Channel, fetalfarm_worker::Token>,
>;

async fn worker_client(url: &str) -> WorkerClient {
    let ch = tonic::transport::Endpoint::from_shared(url.to_string())
        .unwrap()
        .connect()
        .await
        .unwrap();
    WorkerServiceClient::with_interceptor(
        ch,
        fetalfarm_worker::Token::new(Some(WORKER_TOKEN)).unwrap(),
    )
    .max_decoding_message_size(fetalfarm_shared::limits::MAX_MESSAGE_BYTES)
}

async fn register(c: &mut WorkerClient, name: &str) -> String {
    c.register(pb::RegisterRequest {
        name: name.into(),
        slots: 4,
        version: env!("CARGO_PKG_VERSION").into(),
        ..Default::default()
    })
    .await
    .unwrap()
    .into_inner()
    .worker_id
}

/// A result that lies: for guess `guess`, claiming to be the stage's.
fn forged(task: &GuessTask, guess: u32, objective: f64) -> Vec<u8> {
    fetalfarm_shared::codec::to_bytes(&RunResult {
        method: task.stage,
        guess,
        start: task.start,
        estimate: task.from,
        objective,
        evaluations: task.prior_evaluations + 1,
        seconds: 0.0,
        iterations: 1,
        termination: "forged".into(),
        trace: vec![objective],
        enkf: None,
    })
}

#[test]
fn a_hostile_worker_cannot_spoil_a_job() {
    let _g = serial();
    let mut spec = small_job();
    spec.psi.budget = 601; // 10 blocks: enough tasks for both workers
    let want = reference(&spec);
    let (_dir, coord) = Coordinator::fresh(&["--lease-ttl", "2"]);
    // One slot to the hostile worker's four, so that it gets a good share of the tasks.
    let _honest = worker(&coord.url(), 1, 1, "honest");
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let mut h = worker_client(&coord.url()).await;
        let me = register(&mut h, "hostile").await;
        let other = register(&mut h, "hostile-2").await;
        let id = client::submit(&mut c, &spec).await.unwrap();
        // The hostile worker answers every task it gets with a lie, cycling through them,
        // while the job goes on without it.
        let mut lies = 0u32;
        let (mut evals, mut guesses, mut lm) = (0u32, 0u32, 0u32);
        let deadline = Instant::now() + Duration::from_secs(120);
        while Instant::now() < deadline && !is_final(&status(&mut c, &id).await) {
            let leased = h
                .lease(pb::LeaseRequest {
                    worker_id: me.clone(),
                    max_tasks: 4,
                    wait_ms: 200,
                })
                .await
                .unwrap()
                .into_inner();
            for t in leased.tasks {
                let n = t.params.len() / fetalfarm_shared::NUM_PARAMS;
                let output = |values: Vec<f64>, result: Vec<u8>| {
                    Some(pb::complete_request::Outcome::Output(pb::TaskOutput {
                        values,
                        result_cbor: result,
                    }))
                };
                let (worker_id, outcome) = if t.kind == pb::TaskKind::Eval as i32 {
                    evals += 1;
                    match evals % 5 {
                        0 => (me.clone(), output(vec![0.0; n + 1], vec![])), // a count too many
                        1 => (me.clone(), output(vec![f64::NEG_INFINITY; n], vec![])),
                        2 => (me.clone(), output(vec![f64::NAN; n], vec![])),
                        // The right count of plausible values, under a worker id that does
                        // not hold the lease.
                        3 => (other.clone(), output(vec![0.0; n], vec![])),
                        _ => (
                            me.clone(),
                            Some(pb::complete_request::Outcome::Failure(pb::Failure {
                                kind: pb::FailureKind::InvalidInput as i32,
                                message: "I say this input is bad".into(),
                            })),
                        ),
                    }
                } else if t.kind != pb::TaskKind::Guess as i32 {
                    // LM's residuals: a count short, or infinite.
                    lm += 1;
                    let values = match lm % 2 {
                        0 => vec![0.0; 1],
                        _ => vec![f64::INFINITY; 3],
                    };
                    (me.clone(), output(values, vec![]))
                } else {
                    guesses += 1;
                    let task: GuessTask = serde_json::from_slice(&t.guess_json).unwrap();
                    let other_guess = (task.guess + 1) % spec.guesses;
                    match guesses % 2 {
                        // Another guess's result, better than any: it must not overwrite it.
                        0 => (me.clone(), output(vec![], forged(&task, other_guess, 0.0))),
                        _ => (
                            me.clone(),
                            output(vec![], forged(&task, task.guess, f64::NEG_INFINITY)),
                        ),
                    }
                };
                let r = h
                    .complete(pb::CompleteRequest {
                        worker_id,
                        task_id: t.task_id,
                        attempt: t.attempt,
                        outcome,
                    })
                    .await
                    .unwrap()
                    .into_inner();
                lies += 1;
                if t.kind == pb::TaskKind::Eval as i32 && evals % 5 == 4 {
                    continue; // an invalid-input report is taken (and not believed)
                }
                assert!(
                    !r.accepted,
                    "a lie was accepted (task kind {}, {evals} evaluation tasks, {lm} LM)",
                    t.kind
                );
            }
        }
        assert!(
            evals >= 3 && lies >= 4,
            "the hostile worker got too little work: {evals} evaluations, {guesses} stages, \
             {lm} LM batches"
        );
        let st = wait_for(&mut c, &id, Duration::from_secs(60), is_final).await;
        assert_eq!(st.state, pb::JobState::Done as i32, "{st:?}");
        let got = farm_results(&mut c, &id).await;
        assert_eq!(got.len(), 4, "one result per guess and stage, none doubled");
        assert_identical(&want, &got);
        println!("{lies} lies told ({evals} evaluation tasks, {guesses} stages, {lm} LM batches)");
    });
    assert!(coord.metric("fetalfarm_results_refused_total") >= 5.0);
}

#[test]
fn a_full_disk_stalls_a_job_which_goes_on_once_space_returns() {
    use fetalfarm_coordinator::farm::FarmConfig;
    use fetalfarm_coordinator::server::{ServeConfig, start};
    use std::sync::atomic::Ordering::Relaxed;
    let _g = serial();
    let mut spec = small_job();
    spec.psi.budget = 601;
    let want = reference(&spec);
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("f.db");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let metrics_addr: std::net::SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
    let scrape = move || -> f64 {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(metrics_addr).unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
            .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out.lines()
            .find_map(|l| l.strip_prefix("fetalfarm_store_write_failures_total "))
            .map(|v| v.trim().parse().unwrap())
            .expect("the store write failures are a metric")
    };
    let id = rt.block_on(async {
        let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
        let farm = FarmConfig {
            store_retry_max: Duration::from_millis(300),
            ..FarmConfig::default()
        };
        let running = start(
            ServeConfig {
                listen: "127.0.0.1:0".parse().unwrap(),
                db: db.clone(),
                worker_token: Some(WORKER_TOKEN.into()),
                client_token: Some(CLIENT_TOKEN.into()),
                tokens: None,
                tls: None,
                insecure: false,
                metrics: Some(metrics_addr),
                http: None,
                http_token: None,
                watch: Default::default(),
                farm,
            },
            async move {
                let _ = stop_rx.wait_for(|v| *v).await;
            },
        )
        .await
        .unwrap();
        let url = format!("http://{}", running.addr);
        let _w = worker(&url, 2, 1, "w");
        let f = running.farm.clone();
        let mut c = connect(&url).await;
        let id = client::submit(&mut c, &spec).await.unwrap();
        wait_for(&mut c, &id, Duration::from_secs(60), |s| {
            s.evaluations > 0 || s.stages_done > 0
        })
        .await;
        // The disk is full: every free page taken, the file capped at its size. The job's
        // next write that needs a page (a stage result, a driver state that grew) fails and
        // is tried again; nothing fails, the coordinator keeps answering and counts them.
        let capped = f.store.fill().unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        while f.store_write_failures.load(Relaxed) < 3 {
            assert!(
                Instant::now() < deadline,
                "no write failed on the full store ({capped} pages)"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
        let st = status(&mut c, &id).await;
        assert_eq!(st.state, pb::JobState::Running as i32, "{st:?}");
        let failures = scrape();
        assert!(failures >= 3.0, "{failures} write failures reported");
        // Space returns: the job goes on and ends as if nothing happened.
        f.store.unfill().unwrap();
        let st = wait_for(&mut c, &id, Duration::from_secs(180), is_final).await;
        assert_eq!(st.state, pb::JobState::Done as i32, "{st:?}");
        let got = farm_results(&mut c, &id).await;
        assert_eq!(got.len(), 4);
        assert_identical(&want, &got);
        println!(
            "full disk: capped at {capped} pages, {} failed writes retried, job done at {} stages",
            f.store_write_failures.load(Relaxed),
            st.stages_done
        );
        let _ = stop_tx.send(true);
        let _ = running.server.await;
        id
    });
    // Nothing lost or doubled in the store: one row per guess and stage, one driver state
    // per guess, no piece of a block left behind.
    let conn = rusqlite::Connection::open(&db).unwrap();
    let count = |sql: &str| -> i64 { conn.query_row(sql, [&id], |r| r.get(0)).unwrap() };
    assert_eq!(count("SELECT COUNT(*) FROM results WHERE job = ?1"), 4);
    assert_eq!(count("SELECT COUNT(*) FROM drivers WHERE job = ?1"), 2);
    assert_eq!(count("SELECT COUNT(*) FROM pieces WHERE job = ?1"), 0);
}

#[test]
#[ignore = "chaos run with real processes (about 2 min); .ci/run runs it"]
fn chaos_kills_and_stops_leave_the_results_identical() {
    let _g = serial();
    let mut spec = small_job();
    spec.guesses = 6;
    spec.psi.budget = 8001;
    spec.psi.shrink_failure = 0.9; // a box that shrinks slowly: PSI uses its whole budget
    spec.lm.max_iterations = 10;
    let want = reference(&spec);
    let t_start = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("f.db");
    let port = free_port();
    let args = ["--lease-ttl", "2"];
    let mut coord = Coordinator::start(&db, port, &args);
    let url = coord.url();
    let mut workers: Vec<Proc> = (0..3)
        .map(|k| worker(&url, 1, 1, &format!("w{k}")))
        .collect();
    let id = runtime().block_on(async {
        let mut c = connect(&url).await;
        client::submit(&mut c, &spec).await.unwrap()
    });
    // The script: 10 worker kills with restarts, 2 coordinator kills with restarts
    // on the same store, one worker stopped for 20 s, 1.5 s apart.
    let (mut kills, mut coordinator_kills) = (0, 0);
    let mut running_at_last_kill = false;
    for round in 0..10 {
        std::thread::sleep(Duration::from_millis(1500));
        let k = round % 3;
        workers[k].kill();
        workers[k] = worker(&url, 1, 1, &format!("w{k}-{round}"));
        kills += 1;
        if round == 1 || round == 3 {
            coord.proc.kill();
            coordinator_kills += 1;
            std::thread::sleep(Duration::from_millis(500));
            coord = Coordinator::start(&db, port, &args);
            running_at_last_kill = runtime().block_on(async {
                let mut c = connect(&coord.url()).await;
                !is_final(&status(&mut c, &id).await)
            });
        }
        if round == 5 {
            // Frozen for 20 s: its leases expire and its late answers are not used.
            let pid = workers[(k + 1) % 3].0.id().to_string();
            let signal = |s: &str| {
                std::process::Command::new("kill")
                    .args([s, &pid])
                    .status()
                    .unwrap()
            };
            signal("-STOP");
            std::thread::sleep(Duration::from_secs(20));
            signal("-CONT");
        }
    }
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let st = wait_for(&mut c, &id, Duration::from_secs(150), is_final).await;
        assert_eq!(st.state, pb::JobState::Done as i32, "{st:?}");
        let got = farm_results(&mut c, &id).await;
        assert_eq!(
            got.len(),
            12,
            "one result per guess and stage, none doubled"
        );
        assert_identical(&want, &got);
    });
    println!(
        "chaos: {kills} worker kills, {coordinator_kills} coordinator kills, one worker stopped 20 s, \
         job still running at the last coordinator kill: {running_at_last_kill}; {:.0} s in all",
        t_start.elapsed().as_secs_f64()
    );
}
