//! A load test of the coordinator alone: the real `fetalfarm serve` process on loopback, and
//! 200 simulated workers in this process that answer every evaluation task at once with
//! canned values (one objective of 1.0 per point), the tasks of a lease reported together,
//! one report per task, as a worker's slots would. What is measured is the coordinator's
//! own cost per task — lease, report, the PSI driver's ask/tell and its store writes —
//! with no model run anywhere: sustained tasks/s, the latency of leases that returned work
//! (p50, p99), and the coordinator's CPU seconds per task (from /proc).
//!
//! Slow and timing-bound, so `#[ignore]`d; `.ci/run` runs it with `--ignored`. It prints
//! its figures (docs/FARM.md, "Load") and asserts only what must hold whatever the
//! machine: tasks were done and no answer was refused as wrong.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use fetalfarm_proto::v1 as pb;
use fetalfarm_proto::v1::worker_service_client::WorkerServiceClient;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_tests::*;
use tonic::transport::{Channel, Endpoint};

const WORKERS: usize = 200;
const SLOTS: u32 = 8;
const WARMUP: Duration = Duration::from_secs(5);
const WINDOW: Duration = Duration::from_secs(20);

/// A job that keeps the workers busy for longer than the test: PSI alone on 4 free
/// parameters (sampling a block is cheap), 100 guesses, blocks of 200 points cut into
/// pieces of 4 (50 tasks per block), a budget of 10⁵ runs per guess, and a box that shrinks
/// slowly enough (canned values never improve) that no guess stops first.
fn load_job() -> JobSpec {
    // small_job's case and free parameters, as PSI alone.
    let mut s = small_job();
    s.method = "psi".into();
    s.guesses = 100;
    s.seed = 11;
    s.psi.block = 200;
    s.psi.budget = 100_001;
    s.psi.shrink_failure = 0.999;
    s.psi.min_width = 1e-12;
    s
}

fn clock_ticks() -> f64 {
    let out = std::process::Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout).trim().parse().unwrap()
}

/// CPU seconds (user + system) of process `pid` so far.
fn cpu_seconds(pid: u32, ticks: f64) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the whole line, 12 and 13 here.
    (f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap()) / ticks
}

#[derive(Default)]
struct Tally {
    done: AtomicU64,
    refused: AtomicU64,
    leases: std::sync::Mutex<Vec<f64>>,
}

async fn channel(url: &str) -> Channel {
    Endpoint::from_shared(url.to_string())
        .unwrap()
        .tcp_nodelay(true)
        .connect()
        .await
        .unwrap()
}

type Client =
    WorkerServiceClient<tonic::codegen::InterceptedService<Channel, fetalfarm_worker::Token>>;

async fn sim_worker(
    url: String,
    k: usize,
    tally: Arc<Tally>,
    measuring: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
) {
    let token = fetalfarm_worker::Token::new(Some(WORKER_TOKEN)).unwrap();
    let mut c: Client = WorkerServiceClient::with_interceptor(channel(&url).await, token)
        .max_decoding_message_size(fetalfarm_shared::limits::MAX_MESSAGE_BYTES);
    let reg = c
        .register(pb::RegisterRequest {
            name: format!("sim{k}"),
            slots: SLOTS,
            version: env!("CARGO_PKG_VERSION").into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let id = reg.worker_id;
    let mut last_beat = Instant::now();
    let beat = Duration::from_millis(reg.heartbeat_interval_ms);
    while !stop.load(Ordering::Relaxed) {
        if last_beat.elapsed() > beat {
            c.heartbeat(pb::HeartbeatRequest {
                worker_id: id.clone(),
                running: vec![],
            })
            .await
            .unwrap();
            last_beat = Instant::now();
        }
        let t0 = Instant::now();
        let leased = c
            .lease(pb::LeaseRequest {
                worker_id: id.clone(),
                max_tasks: SLOTS,
                wait_ms: 500,
            })
            .await
            .unwrap()
            .into_inner();
        let dt = t0.elapsed().as_secs_f64();
        assert!(
            !leased.reregister,
            "the coordinator forgot a simulated worker"
        );
        if leased.tasks.is_empty() {
            continue;
        }
        if measuring.load(Ordering::Relaxed) {
            tally.leases.lock().unwrap().push(dt);
        }
        // Its slots answer at once, each on its own (as a worker's slots do): the reports
        // of one lease go out together, and the worker leases again once all are answered.
        let mut reports = tokio::task::JoinSet::new();
        for t in leased.tasks {
            let n = t.params.len() / fetalfarm_shared::NUM_PARAMS;
            let mut c = c.clone();
            let id = id.clone();
            reports.spawn(async move {
                c.complete(pb::CompleteRequest {
                    worker_id: id,
                    task_id: t.task_id,
                    attempt: t.attempt,
                    outcome: Some(pb::complete_request::Outcome::Output(pb::TaskOutput {
                        values: vec![1.0; n],
                        result_cbor: vec![],
                    })),
                })
                .await
                .unwrap()
                .into_inner()
                .accepted
            });
        }
        while let Some(accepted) = reports.join_next().await {
            if measuring.load(Ordering::Relaxed) {
                if accepted.unwrap() {
                    tally.done.fetch_add(1, Ordering::Relaxed);
                } else {
                    tally.refused.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() as f64 - 1.0) * q).round() as usize]
}

#[test]
#[ignore = "load test (about 40 s); .ci/run runs it"]
fn two_hundred_simulated_workers_against_one_coordinator() {
    let dir = tempfile::tempdir().unwrap();
    let coord = Coordinator::start(
        &dir.path().join("f.db"),
        0,
        &["--piece", "4", "--lease-ttl", "30"],
    );
    let pid = coord.proc.0.id();
    let ticks = clock_ticks();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut c = connect(&coord.url()).await;
        let spec = load_job();
        let id = fetalfarm_coordinator::client::submit(&mut c, &spec).await.unwrap();
        let tally = Arc::new(Tally::default());
        let measuring = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let workers: Vec<_> = (0..WORKERS)
            .map(|k| {
                tokio::spawn(sim_worker(
                    coord.url(),
                    k,
                    tally.clone(),
                    measuring.clone(),
                    stop.clone(),
                ))
            })
            .collect();
        tokio::time::sleep(WARMUP).await;
        let cpu0 = cpu_seconds(pid, ticks);
        let sim0 = cpu_seconds(std::process::id(), ticks);
        let t0 = Instant::now();
        measuring.store(true, Ordering::Relaxed);
        tokio::time::sleep(WINDOW).await;
        measuring.store(false, Ordering::Relaxed);
        let secs = t0.elapsed().as_secs_f64();
        let cpu = cpu_seconds(pid, ticks) - cpu0;
        let sim = cpu_seconds(std::process::id(), ticks) - sim0;
        stop.store(true, Ordering::Relaxed);
        for w in workers {
            w.await.unwrap();
        }
        let done = tally.done.load(Ordering::Relaxed);
        let refused = tally.refused.load(Ordering::Relaxed);
        let mut lat = tally.leases.lock().unwrap().clone();
        lat.sort_by(f64::total_cmp);
        let rate = done as f64 / secs;
        println!(
            "load: {WORKERS} workers x {SLOTS} slots, {done} tasks in {secs:.1} s = {rate:.0} tasks/s; \
             leases with work: {} p50 {:.2} ms p99 {:.2} ms; coordinator CPU {cpu:.2} s = {:.1} µs/task",
            lat.len(),
            percentile(&lat, 0.5) * 1e3,
            percentile(&lat, 0.99) * 1e3,
            cpu / done as f64 * 1e6,
        );
        assert!(done > 0, "no task was done");
        // An answer not used is a straggler's duplicate that lost the race (possible on a
        // loaded machine); none may be refused as wrong.
        println!(
            "load: {refused} answers not used (duplicates of stragglers); the simulated workers \
             used {sim:.2} s of CPU ({:.2} cores)",
            sim / secs
        );
        let st = status(&mut c, &id).await;
        assert_eq!(st.state, pb::JobState::Running as i32, "{st:?}");
    });
    assert_eq!(coord.metric("fetalfarm_results_refused_total"), 0.0);
}
