//! A load test of the coordinator alone: the real `fetalfarm serve` process on loopback, and
//! 200 simulated workers in this process that answer every evaluation task with canned
//! values (one objective of 1.0 per point), the tasks of a lease reported together, one
//! report per task, as a worker's slots would. What is measured is the coordinator's own
//! cost per task — lease, report, the PSI driver's ask/tell and its store writes — with no
//! model run anywhere: tasks/s, the round trips of leases that returned work and of reports
//! (p50, p99), and the coordinator's CPU seconds per task (from /proc).
//!
//! Four phases on one coordinator and one job:
//! - saturated: the workers answer at once, so the rate is the most the coordinator does;
//! - offered loads of 5 000, 7 500 and 10 000 tasks/s: each worker runs one lease's tasks per
//!   period of workers × slots / rate (its tasks "take" what is left of the period after
//!   the lease and its previous reports), as a cluster whose tasks take that long would.
//!
//! Slow and timing-bound, so `#[ignore]`d; `.ci/run` runs it with `--ignored`. It prints
//! its figures (docs/FARM.md, "Load") and asserts only what must hold whatever the
//! machine: tasks were done, no answer was refused, no task's answer was used twice, and
//! every answer the coordinator acknowledged is in the store, once, with its values.

use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use fetalfarm_coordinator::farm::store::Store;
use fetalfarm_proto::v1 as pb;
use fetalfarm_proto::v1::worker_service_client::WorkerServiceClient;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_tests::*;
use tonic::transport::{Channel, Endpoint};

const WORKERS: usize = 200;
const SLOTS: u32 = 8;
/// Points per evaluation task (`--piece`), and per PSI block.
const PIECE: usize = 4;
const BLOCK: usize = 200;
const GUESSES: u32 = 100;

/// A phase of the test: its offered load (`None`: saturated), warm-up and window.
struct Phase {
    name: &'static str,
    rate: Option<f64>,
    warmup: Duration,
    window: Duration,
}

const PHASES: [Phase; 4] = [
    Phase {
        name: "saturated",
        rate: None,
        warmup: Duration::from_secs(5),
        window: Duration::from_secs(12),
    },
    Phase {
        name: "offered 5 000 tasks/s",
        rate: Some(5_000.0),
        warmup: Duration::from_secs(3),
        window: Duration::from_secs(10),
    },
    Phase {
        name: "offered 7 500 tasks/s",
        rate: Some(7_500.0),
        warmup: Duration::from_secs(3),
        window: Duration::from_secs(10),
    },
    Phase {
        name: "offered 10 000 tasks/s",
        rate: Some(10_000.0),
        warmup: Duration::from_secs(3),
        window: Duration::from_secs(10),
    },
];

/// A job that keeps the workers busy for longer than the test: PSI alone on 4 free
/// parameters (sampling a block is cheap), 100 guesses, blocks of 200 points cut into
/// pieces of 4 (50 tasks per block), a budget of 10⁵ runs per guess, and a box that shrinks
/// slowly enough (canned values never improve) that no guess stops first.
fn load_job() -> JobSpec {
    // small_job's case and free parameters, as PSI alone.
    let mut s = small_job();
    s.method = "psi".into();
    s.guesses = GUESSES;
    s.seed = 11;
    s.psi.block = BLOCK;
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

/// What the test's phases tell the workers: whose pacing they follow, and whether its
/// window is open.
#[derive(Default)]
struct Control {
    phase: AtomicUsize,
    measuring: AtomicBool,
    stop: AtomicBool,
}

/// One phase's figures, of one worker or of all.
#[derive(Default, Clone)]
struct Tally {
    /// Answers used, and answers not used (a straggler's duplicate that lost the race).
    done: u64,
    unused: u64,
    /// Round trips of leases that returned work, and of reports, s.
    leases: Vec<f64>,
    reports: Vec<f64>,
}

impl Tally {
    fn add(&mut self, o: &Tally) {
        self.done += o.done;
        self.unused += o.unused;
        self.leases.extend_from_slice(&o.leases);
        self.reports.extend_from_slice(&o.reports);
    }
}

/// A worker's figures per phase, and every task whose answer was used.
struct WorkerRun {
    phases: Vec<Tally>,
    used: Vec<String>,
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

async fn sim_worker(url: String, k: usize, ctl: Arc<Control>) -> WorkerRun {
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
    let mut run = WorkerRun {
        phases: vec![Tally::default(); PHASES.len()],
        used: Vec::new(),
    };
    let mut last_beat = Instant::now();
    let beat = Duration::from_millis(reg.heartbeat_interval_ms);
    // At an offered load a cycle (lease, tasks, reports) starts every period, on a
    // schedule: a late cycle does not delay the next ones (nor is it made up for).
    let mut cycle = Instant::now();
    let mut last_phase = 0;
    // How long the previous lease's reports took to be answered.
    let mut reporting = Duration::ZERO;
    while !ctl.stop.load(Ordering::Relaxed) {
        if last_beat.elapsed() > beat {
            c.heartbeat(pb::HeartbeatRequest {
                worker_id: id.clone(),
                running: vec![],
            })
            .await
            .unwrap();
            last_beat = Instant::now();
        }
        let phase = ctl.phase.load(Ordering::Relaxed);
        let period = PHASES[phase]
            .rate
            .map(|rate| Duration::from_secs_f64(WORKERS as f64 * SLOTS as f64 / rate));
        if phase != last_phase {
            last_phase = phase;
            // The workers' cycles spread over the period, as independent workers' would be.
            if let Some(period) = period {
                cycle = Instant::now() + period.mul_f64(k as f64 / WORKERS as f64);
                tokio::time::sleep_until(cycle.into()).await;
            }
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
        let measuring = ctl.measuring.load(Ordering::Relaxed);
        if measuring {
            run.phases[phase].leases.push(dt);
        }
        // At an offered load, the tasks take what is left of the cycle's period.
        if let Some(period) = period {
            // More than a period late: the schedule starts again from now.
            let start = if t0 > cycle + period { t0 } else { cycle };
            let end = start + period;
            tokio::time::sleep_until((end - reporting.min(period)).into()).await;
            cycle = end;
        }
        // Its slots answer each on its own (as a worker's slots do): the reports of one
        // lease go out together, and the worker leases again once all are answered.
        let r0 = Instant::now();
        let mut reports = tokio::task::JoinSet::new();
        for t in leased.tasks {
            let n = t.params.len() / fetalfarm_shared::NUM_PARAMS;
            let mut c = c.clone();
            let id = id.clone();
            reports.spawn(async move {
                let t1 = Instant::now();
                let accepted = c
                    .complete(pb::CompleteRequest {
                        worker_id: id,
                        task_id: t.task_id.clone(),
                        attempt: t.attempt,
                        outcome: Some(pb::complete_request::Outcome::Output(pb::TaskOutput {
                            values: vec![1.0; n],
                            result_cbor: vec![],
                        })),
                    })
                    .await
                    .unwrap()
                    .into_inner()
                    .accepted;
                (t.task_id, accepted, t1.elapsed().as_secs_f64())
            });
        }
        while let Some(r) = reports.join_next().await {
            let (task, accepted, rt) = r.unwrap();
            let tally = &mut run.phases[phase];
            if accepted {
                run.used.push(task);
            }
            if measuring {
                tally.reports.push(rt);
                if accepted {
                    tally.done += 1;
                } else {
                    tally.unused += 1;
                }
            }
        }
        reporting = r0.elapsed();
        match period {
            // Early (the reports took less than the last ones): wait for the next start.
            Some(_) if cycle > Instant::now() => tokio::time::sleep_until(cycle.into()).await,
            Some(_) => {}
            None => cycle = Instant::now(),
        }
    }
    run
}

fn percentile_ms(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 - 1.0) * q).round() as usize] * 1e3
}

/// Every answer the store holds, by guess: the evaluation tasks of the blocks told (the
/// start point alone, then blocks of `BLOCK` points) and the stored pieces of the block in
/// flight. Checks that every stored value is the workers' canned 1.0.
fn stored_tasks(store: &Store, job: &str) -> u64 {
    let mut tasks = 0;
    for g in 0..GUESSES {
        let driver = store.driver(job, g).unwrap();
        let psi = driver.as_ref().and_then(|d| d.psi());
        let told = psi.map_or(0, |p| p.evaluations());
        if told > 0 {
            assert_eq!((told - 1) % BLOCK, 0, "guess {g}: {told} points told");
            tasks += 1 + ((told - 1) / PIECE) as u64;
            let best = psi.unwrap().best().1;
            assert_eq!(best, 1.0, "guess {g}: best objective");
        }
        for (k, v) in store.pieces(job, g, told as u32).unwrap() {
            assert!(
                v.iter().all(|&x| x == 1.0),
                "guess {g} piece {k}: {v:?} is not the workers' answer"
            );
            tasks += 1;
        }
    }
    tasks
}

#[test]
#[ignore = "load test (about 50 s); .ci/run runs it"]
fn two_hundred_simulated_workers_against_one_coordinator() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("f.db");
    let piece = PIECE.to_string();
    let mut coord = Coordinator::start(&db, 0, &["--piece", &piece, "--lease-ttl", "30"]);
    let pid = coord.proc.0.id();
    let ticks = clock_ticks();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (job, used) = rt.block_on(async {
        let mut c = connect(&coord.url()).await;
        let spec = load_job();
        let id = fetalfarm_coordinator::client::submit(&mut c, &spec).await.unwrap();
        let ctl = Arc::new(Control::default());
        let workers: Vec<_> = (0..WORKERS)
            .map(|k| tokio::spawn(sim_worker(coord.url(), k, ctl.clone())))
            .collect();
        let mut windows = Vec::new();
        for (k, phase) in PHASES.iter().enumerate() {
            ctl.phase.store(k, Ordering::Relaxed);
            tokio::time::sleep(phase.warmup).await;
            let cpu0 = cpu_seconds(pid, ticks);
            let sim0 = cpu_seconds(std::process::id(), ticks);
            let t0 = Instant::now();
            ctl.measuring.store(true, Ordering::Relaxed);
            tokio::time::sleep(phase.window).await;
            ctl.measuring.store(false, Ordering::Relaxed);
            windows.push((
                t0.elapsed().as_secs_f64(),
                cpu_seconds(pid, ticks) - cpu0,
                cpu_seconds(std::process::id(), ticks) - sim0,
            ));
        }
        ctl.stop.store(true, Ordering::Relaxed);
        let mut phases = vec![Tally::default(); PHASES.len()];
        let mut used = Vec::new();
        for w in workers {
            let run = w.await.unwrap();
            for (all, one) in phases.iter_mut().zip(&run.phases) {
                all.add(one);
            }
            used.extend(run.used);
        }
        for ((phase, t), (secs, cpu, sim)) in PHASES.iter().zip(&mut phases).zip(windows) {
            println!(
                "load, {}: {WORKERS} workers x {SLOTS} slots, {} tasks in {secs:.1} s = {:.0} tasks/s; \
                 leases with work {} p50 {:.2} ms p99 {:.2} ms; reports p50 {:.2} ms p99 {:.2} ms; \
                 coordinator CPU {cpu:.2} s = {:.1} µs/task; simulated workers {:.2} cores; \
                 {} answers not used (duplicates of stragglers)",
                phase.name,
                t.done,
                t.done as f64 / secs,
                t.leases.len(),
                percentile_ms(&mut t.leases, 0.5),
                percentile_ms(&mut t.leases, 0.99),
                percentile_ms(&mut t.reports, 0.5),
                percentile_ms(&mut t.reports, 0.99),
                cpu / t.done as f64 * 1e6,
                sim / secs,
                t.unused,
            );
            assert!(t.done > 0, "{}: no task was done", phase.name);
        }
        let st = status(&mut c, &id).await;
        assert_eq!(st.state, pb::JobState::Running as i32, "{st:?}");
        (id, used)
    });
    assert_eq!(coord.metric("fetalfarm_results_refused_total"), 0.0);
    // Every answer used was used once, and the coordinator counts the same.
    let distinct: HashSet<&String> = used.iter().collect();
    assert_eq!(distinct.len(), used.len(), "a task's answer was used twice");
    assert_eq!(
        coord.metric("fetalfarm_tasks_done_total"),
        used.len() as f64
    );
    // An acknowledged answer is a stored one: after a polite shutdown, the store holds
    // exactly the tasks whose answers were used.
    coord.proc.terminate();
    let store = Store::open(&db).unwrap();
    assert_eq!(stored_tasks(&store, &job), used.len() as u64);
    println!("load: {} answers used, all of them stored", used.len());
}
