//! Helpers for the end-to-end tests: the real `fetalfarm` and `fetalfarm-worker` binaries
//! started as processes on loopback, a real SQLite file, and a client.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fetalfarm_coordinator::client::{self, Client};
use fetalfarm_proto::v1 as pb;
use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::study::{RunResult, run_study};

/// Test certificates, the same as the coordinator's own tests make.
#[path = "../../coordinator/tests/support/certs.rs"]
pub mod certs;

pub const WORKER_TOKEN: &str = "test-worker-61f77cf20c051fb70413";
pub const CLIENT_TOKEN: &str = "test-client-ed551488a46fbed6223c";

/// The directory of the workspace's built binaries (next to this test's executable).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test executable");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>")
        .to_path_buf();
    for b in ["fetalfarm", "fetalfarm-worker"] {
        assert!(
            dir.join(b).exists(),
            "{} is not built (cargo test --workspace builds it)",
            dir.join(b).display()
        );
    }
    dir
}

/// A free loopback port (bound and released).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A child process killed (SIGKILL) when dropped.
pub struct Proc(pub Child);

impl Proc {
    /// Kills it at once (no polite shutdown).
    pub fn kill(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
    /// Sends SIGTERM and waits for it to exit.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(self.0.id().to_string())
            .status();
        self.0.wait().unwrap()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A coordinator process.
pub struct Coordinator {
    pub proc: Proc,
    pub addr: SocketAddr,
    pub metrics: SocketAddr,
    /// Its store and extra flags, for [`Coordinator::restart`].
    db: PathBuf,
    extra: Vec<String>,
}

impl Coordinator {
    /// A coordinator on a new store in a temporary directory (removed when the returned
    /// directory is dropped), on a free port.
    pub fn fresh(extra: &[&str]) -> (tempfile::TempDir, Self) {
        let dir = tempfile::tempdir().unwrap();
        let coord = Self::start(&dir.path().join("f.db"), 0, extra);
        (dir, coord)
    }

    pub fn start(db: &Path, port: u16, extra: &[&str]) -> Self {
        let metrics_port = free_port();
        let mut child = Command::new(bin_dir().join("fetalfarm"))
            .args(["serve", "--listen", &format!("127.0.0.1:{port}"), "--db"])
            .arg(db)
            .args(["--metrics", &format!("127.0.0.1:{metrics_port}")])
            .args(extra)
            .env("FETALFARM_WORKER_TOKEN", WORKER_TOKEN)
            .env("FETALFARM_CLIENT_TOKEN", CLIENT_TOKEN)
            .env("RUST_LOG", "info")
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .expect("start the coordinator");
        let stderr = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut sent = false;
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if !sent && let Some(a) = line.strip_prefix("fetalfarm coordinator on ") {
                    let _ = tx.send(a.trim().to_string());
                    sent = true;
                }
                if std::env::var("FETALFARM_TEST_LOGS").is_ok() {
                    eprintln!("[coordinator] {line}");
                }
            }
        });
        let addr = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("the coordinator started")
            .parse()
            .unwrap();
        Self {
            proc: Proc(child),
            addr,
            metrics: format!("127.0.0.1:{metrics_port}").parse().unwrap(),
            db: db.to_path_buf(),
            extra: extra.iter().map(|s| s.to_string()).collect(),
        }
    }

    /// Kills the coordinator outright (SIGKILL) and starts it again on the same store, port
    /// and flags: workers reconnect by themselves.
    pub fn restart(&mut self) {
        self.proc.kill();
        let extra: Vec<&str> = self.extra.iter().map(String::as_str).collect();
        *self = Self::start(&self.db, self.addr.port(), &extra);
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// The Prometheus text.
    pub fn metrics(&self) -> String {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(self.metrics).unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
            .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    }

    /// A metric's value.
    pub fn metric(&self, name: &str) -> f64 {
        self.metrics()
            .lines()
            .find_map(|l| {
                l.strip_prefix(&format!("{name} "))
                    .map(|v| v.trim().parse().unwrap())
            })
            .unwrap_or_else(|| panic!("no metric {name}"))
    }
}

/// A worker process.
pub fn worker(url: &str, slots: usize, threads: usize, name: &str) -> Proc {
    let child = Command::new(bin_dir().join("fetalfarm-worker"))
        .args([
            "--coordinator",
            url,
            "--slots",
            &slots.to_string(),
            "--threads",
            &threads.to_string(),
            "--name",
            name,
        ])
        .args(["--drain-timeout", "5"])
        .env("FETALFARM_WORKER_TOKEN", WORKER_TOKEN)
        .env(
            "RUST_LOG",
            if std::env::var("FETALFARM_TEST_LOGS").is_ok() {
                "info"
            } else {
                "warn"
            },
        )
        .stdout(Stdio::null())
        .spawn()
        .expect("start a worker");
    Proc(child)
}

/// `count` workers named w0, w1, …, each with `slots` slots of `threads` threads.
pub fn workers(url: &str, count: usize, slots: usize, threads: usize) -> Vec<Proc> {
    (0..count)
        .map(|k| worker(url, slots, threads, &format!("w{k}")))
        .collect()
}

/// A job's `free` field: these parameters by name.
pub fn free_params(names: &[&str]) -> Option<Vec<String>> {
    Some(names.iter().map(|s| s.to_string()).collect())
}

/// A small job: case C, four free parameters, two guesses, short PSI and LM stages.
pub fn small_job() -> JobSpec {
    let mut s = JobSpec {
        case: Some("C".into()),
        method: "psi+lm".into(),
        guesses: 2,
        seed: 3,
        free: free_params(&["R_BR", "R_PLAC", "C_PLAC", "E_sysL"]),
        ..JobSpec::default()
    };
    s.psi.block = 60;
    s.psi.budget = 241;
    s.lm.max_iterations = 6;
    s
}

/// The results of `spec` computed in this process by the library alone.
pub fn reference(spec: &JobSpec) -> Vec<RunResult> {
    let job = spec.resolve().unwrap();
    let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
    run_study(&job, &ev, &|_| {})
}

/// Asserts that two sets of results are bit-identical (everything but wall time).
pub fn assert_identical(a: &[RunResult], b: &[RunResult]) {
    assert_eq!(a.len(), b.len(), "number of results");
    for (x, y) in a.iter().zip(b) {
        assert_eq!((x.guess, x.method), (y.guess, y.method));
        for (what, a, b) in [
            ("start", &x.start, &y.start),
            ("estimate", &x.estimate, &y.estimate),
        ] {
            let diff: Vec<String> = (0..fetalfarm_shared::NUM_PARAMS)
                .filter(|&i| a.get(i).to_bits() != b.get(i).to_bits())
                .map(|i| {
                    format!(
                        "{} {:e} vs {:e}",
                        fetalfarm_shared::PARAM_NAMES[i],
                        a.get(i),
                        b.get(i)
                    )
                })
                .collect();
            assert!(
                diff.is_empty(),
                "guess {} {:?}: {what} differs: {}",
                x.guess,
                x.method,
                diff.join(", ")
            );
        }
        assert_eq!(
            x.objective.to_bits(),
            y.objective.to_bits(),
            "guess {} {:?}: objective",
            x.guess,
            x.method
        );
        assert_eq!(
            x.evaluations, y.evaluations,
            "guess {} {:?}: evaluations",
            x.guess, x.method
        );
        assert_eq!(x.trace, y.trace, "guess {} {:?}: trace", x.guess, x.method);
    }
}

pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

pub async fn connect(url: &str) -> Client {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        match client::connect(url, Some(CLIENT_TOKEN), None).await {
            Ok(c) => return c,
            Err(e) if Instant::now() > deadline => panic!("cannot connect to {url}: {e:#}"),
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

pub async fn status(c: &mut Client, id: &str) -> pb::JobStatus {
    c.status(pb::JobRef { job_id: id.into() })
        .await
        .unwrap()
        .into_inner()
}

/// Polls until `f` holds for the job's status (or panics after `timeout`).
pub async fn wait_for(
    c: &mut Client,
    id: &str,
    timeout: Duration,
    f: impl Fn(&pb::JobStatus) -> bool,
) -> pb::JobStatus {
    let deadline = Instant::now() + timeout;
    loop {
        let st = status(c, id).await;
        if f(&st) {
            return st;
        }
        assert!(Instant::now() < deadline, "timed out; last status {st:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Waits up to `timeout` for the job to end, and asserts that it ended done.
pub async fn wait_done(c: &mut Client, id: &str, timeout: Duration) -> pb::JobStatus {
    let st = wait_for(c, id, timeout, is_final).await;
    assert_eq!(st.state, pb::JobState::Done as i32, "{st:?}");
    st
}

/// Submits `spec`, follows it with progress to its end, asserts that it ended done, and
/// returns its id and the stage results the coordinator stored.
pub async fn run_to_done(c: &mut Client, spec: &JobSpec) -> (String, Vec<RunResult>) {
    let id = client::submit(c, spec).await.unwrap();
    let st = client::watch(c, &id, true).await.unwrap();
    assert_eq!(st.state, pb::JobState::Done as i32, "{st:?}");
    let results = farm_results(c, &id).await;
    (id, results)
}

/// Work on the job has begun: a run evaluated or a stage done.
pub fn is_under_way(st: &pb::JobStatus) -> bool {
    st.evaluations > 0 || st.stages_done > 0
}

pub fn is_final(st: &pb::JobStatus) -> bool {
    st.state == pb::JobState::Done as i32
        || st.state == pb::JobState::Failed as i32
        || st.state == pb::JobState::Cancelled as i32
}

/// The job's stage results as stored by the coordinator.
pub async fn farm_results(c: &mut Client, id: &str) -> Vec<RunResult> {
    let r = c
        .results(pb::JobRef { job_id: id.into() })
        .await
        .unwrap()
        .into_inner();
    let study: fetalfarm_shared::report::study::Study =
        serde_json::from_slice(&r.study_json).unwrap();
    study.runs
}
