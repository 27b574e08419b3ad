//! The fetalfarm worker: registers with a coordinator, leases tasks, runs them with
//! `fetalfarm-shared`, reports, heartbeats on its own timer, reconnects when the coordinator
//! goes away, and drains on shutdown. Stateless: it can die at any instant and lose only
//! the time of the tasks it was running.

use std::collections::HashMap;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use fetalfarm_proto::v1 as pb;
use fetalfarm_proto::v1::worker_service_client::WorkerServiceClient;
use fetalfarm_shared::ParamError;
use fetalfarm_shared::fit::evaluator::{Evaluator, LocalEvaluator};
use fetalfarm_shared::job::TaskContext;
use fetalfarm_shared::methods::study::{GuessTask, RunResult};
use fetalfarm_shared::{NUM_PARAMS, ParameterSet, limits};
use tokio::sync::{Notify, watch};
use tonic::codegen::InterceptedService;
use tonic::service::Interceptor;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};

/// Why a task could not be run: the task's fault (invalid input: another worker would
/// fail alike) or this worker's (worth another attempt elsewhere).
#[derive(Debug, thiserror::Error)]
pub enum TaskFailure {
    #[error("{0} values is not a whole number of {NUM_PARAMS}-parameter vectors")]
    ParameterCount(usize),
    #[error("parameters: {0}")]
    Parameters(#[from] ParamError),
    #[error("free: parameter index {0} is not below {NUM_PARAMS}")]
    FreeIndex(u32),
    #[error("task context: {0}")]
    Context(serde_json::Error),
    #[error("guess task: {0}")]
    GuessTask(serde_json::Error),
    #[error("unknown task kind {0}")]
    UnknownKind(i32),
    #[error("fetching the task context: {0}")]
    Fetch(tonic::Status),
    #[error("task panicked: {0}")]
    Panicked(String),
}

impl TaskFailure {
    /// The kind the coordinator is told: this is the one place it is decided.
    pub fn kind(&self) -> pb::FailureKind {
        match self {
            Self::ParameterCount(_)
            | Self::Parameters(_)
            | Self::FreeIndex(_)
            | Self::Context(_)
            | Self::GuessTask(_)
            | Self::UnknownKind(_) => pb::FailureKind::InvalidInput,
            Self::Fetch(_) | Self::Panicked(_) => pb::FailureKind::Internal,
        }
    }
}

impl From<TaskFailure> for pb::Failure {
    fn from(e: TaskFailure) -> Self {
        Self {
            kind: e.kind() as i32,
            message: e.to_string(),
        }
    }
}

/// The parameter vectors of a task (NUM_PARAMS values each).
fn parameter_sets(params: &[f64]) -> Result<Vec<ParameterSet>, TaskFailure> {
    if params.is_empty() || !params.len().is_multiple_of(NUM_PARAMS) {
        return Err(TaskFailure::ParameterCount(params.len()));
    }
    Ok(params
        .chunks(NUM_PARAMS)
        .map(ParameterSet::from_slice)
        .collect::<Result<_, _>>()?)
}

/// Objective values of the parameter vectors `params` (72 values each).
pub fn execute_eval(
    ctx: &TaskContext,
    params: &[f64],
    threads: usize,
) -> Result<Vec<f64>, TaskFailure> {
    let sets = parameter_sets(params)?;
    let ev = LocalEvaluator::new(Arc::new(ctx.objective.clone()), ctx.sim, threads);
    Ok(ev.objectives(&sets))
}

/// Residual vectors of the parameter vectors `params`, concatenated; NaN throughout for a
/// run that diverged.
pub fn execute_residuals(
    ctx: &TaskContext,
    params: &[f64],
    threads: usize,
) -> Result<Vec<f64>, TaskFailure> {
    let sets = parameter_sets(params)?;
    let m = ctx.objective.residual_count();
    let ev = LocalEvaluator::new(Arc::new(ctx.objective.clone()), ctx.sim, threads);
    let mut out = Vec::with_capacity(sets.len() * m);
    for r in ev.residuals(&sets) {
        match r {
            Some(r) => out.extend_from_slice(&r),
            None => out.extend(std::iter::repeat_n(f64::NAN, m)),
        }
    }
    Ok(out)
}

/// The residuals at `point`, then the exact Jacobian's columns of the parameters `free` (with
/// `orbit`, the periodic orbit's Jacobian's); empty when the run diverged.
pub fn execute_jacobian(
    ctx: &TaskContext,
    point: &[f64],
    free: &[u32],
    orbit: bool,
    threads: usize,
) -> Result<Vec<f64>, TaskFailure> {
    let point = ParameterSet::from_slice(point)?;
    if let Some(&i) = free.iter().find(|&&i| i as usize >= NUM_PARAMS) {
        return Err(TaskFailure::FreeIndex(i));
    }
    let free: Vec<usize> = free.iter().map(|&i| i as usize).collect();
    let ev = LocalEvaluator::new(Arc::new(ctx.objective.clone()), ctx.sim, threads);
    let j = if orbit {
        ev.orbit_jacobian(&point, &free)
    } else {
        ev.jacobian(&point, &free)
    };
    Ok(match j {
        Some(j) => {
            let mut out = j.residuals;
            for c in j.columns {
                out.extend(c);
            }
            out
        }
        None => Vec::new(),
    })
}

/// Runs a per-guess stage.
pub fn execute_guess(
    ctx: &TaskContext,
    task: &GuessTask,
    threads: usize,
    cancel: &AtomicBool,
) -> RunResult {
    let ev = LocalEvaluator::new(Arc::new(ctx.objective.clone()), ctx.sim, threads);
    task.run(&ev, &|_| {}, Some(cancel))
}

/// Why no token could be read.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    #[error("{var}={path}: {error}")]
    Read {
        var: String,
        path: String,
        error: std::io::Error,
    },
    #[error("{var}={path}: the file is empty")]
    Empty { var: String, path: String },
}

/// A token from the environment variable `var`, or from the file named by `var_FILE`.
pub fn token_from_env(var: &str) -> Result<Option<String>, TokenError> {
    if let Ok(t) = std::env::var(var)
        && !t.trim().is_empty()
    {
        return Ok(Some(t.trim().to_string()));
    }
    let file_var = format!("{var}_FILE");
    if let Ok(path) = std::env::var(&file_var) {
        let t = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(error) => {
                return Err(TokenError::Read {
                    var: file_var,
                    path,
                    error,
                });
            }
        };
        let t = t.trim();
        if t.is_empty() {
            return Err(TokenError::Empty {
                var: file_var,
                path,
            });
        }
        return Ok(Some(t.to_string()));
    }
    Ok(None)
}

/// Resolves on SIGTERM or Ctrl-C.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("a SIGTERM handler");
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
}

/// Adds a bearer token to requests.
#[derive(Clone)]
pub struct Token(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl Token {
    pub fn new(token: Option<&str>) -> anyhow::Result<Self> {
        Ok(Self(match token {
            Some(t) => Some(
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| anyhow::anyhow!("the token cannot be sent as a header"))?,
            ),
            None => None,
        }))
    }
}

impl Interceptor for Token {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

type Client = WorkerServiceClient<InterceptedService<Channel, Token>>;

/// Settings of a worker.
#[derive(Clone)]
pub struct WorkerConfig {
    /// `http://host:port` or `https://host:port`.
    pub coordinator: String,
    pub name: String,
    /// Tasks run at once.
    pub slots: usize,
    /// Threads per task.
    pub threads: usize,
    pub token: Option<String>,
    /// CA certificate (PEM) to trust for `https://`.
    pub ca_pem: Option<Vec<u8>>,
    /// On shutdown, how long running tasks may take before they are handed back.
    pub drain_timeout: Duration,
}

/// The token is never printed.
impl std::fmt::Debug for WorkerConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerConfig")
            .field("coordinator", &self.coordinator)
            .field("name", &self.name)
            .field("slots", &self.slots)
            .field("threads", &self.threads)
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("ca_pem", &self.ca_pem.as_ref().map(|c| c.len()))
            .field("drain_timeout", &self.drain_timeout)
            .finish()
    }
}

/// Every call but a lease's wait ends within this (a coordinator that stopped answering
/// is noticed, not waited on for ever).
pub const RPC_DEADLINE: Duration = limits::RPC_DEADLINE;

/// The wait before reconnecting after `failures` sessions in a row ended in an error:
/// doubling from 200 ms up to 10 s, with ±50% jitter so that a farm of workers does not
/// come back in lockstep after a coordinator restart.
pub fn reconnect_backoff(failures: u32) -> Duration {
    use std::hash::{BuildHasher, Hasher};
    let base = Duration::from_millis(200)
        .saturating_mul(1 << failures.min(6))
        .min(Duration::from_secs(10));
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(failures);
    let jitter = 0.5 + (h.finish() % 1000) as f64 / 1000.0; // in [0.5, 1.5)
    base.mul_f64(jitter)
}

/// Why a worker stops trying: the coordinator refused it for good (another version).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Refused(String);

impl WorkerConfig {
    pub fn new(coordinator: &str, slots: usize) -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self {
            coordinator: coordinator.to_string(),
            name: hostname(),
            slots: slots.max(1),
            threads: (cores / slots.max(1)).max(1),
            token: None,
            ca_pem: None,
            drain_timeout: limits::DRAIN_TIMEOUT,
        }
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| format!("worker-{}", std::process::id()))
}

async fn connect(cfg: &WorkerConfig) -> anyhow::Result<Client> {
    let mut ep = Endpoint::from_shared(cfg.coordinator.clone())?
        .connect_timeout(limits::CONNECT_TIMEOUT)
        .timeout(RPC_DEADLINE)
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20))
        .keep_alive_while_idle(true)
        .tcp_nodelay(true);
    if cfg.coordinator.starts_with("https://") {
        let mut tls = ClientTlsConfig::new().with_enabled_roots();
        if let Some(ca) = &cfg.ca_pem {
            tls = tls.ca_certificate(tonic::transport::Certificate::from_pem(ca));
        }
        ep = ep.tls_config(tls)?;
    }
    let ch = ep.connect().await?;
    Ok(
        WorkerServiceClient::with_interceptor(ch, Token::new(cfg.token.as_deref())?)
            .max_decoding_message_size(limits::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(limits::MAX_MESSAGE_BYTES),
    )
}

type Running = Arc<Mutex<HashMap<(String, u32), Arc<AtomicBool>>>>;
type WorkerId = Arc<Mutex<String>>;

/// Runs the worker until `shutdown` resolves, then drains.
pub async fn run(cfg: WorkerConfig, shutdown: impl Future<Output = ()>) -> anyhow::Result<()> {
    let (stop_tx, stop_rx) = watch::channel(false);
    let cfg = Arc::new(cfg);
    let contexts: Arc<Mutex<HashMap<String, Arc<TaskContext>>>> = Arc::default();
    let running: Running = Arc::default();
    let finished = Arc::new(Notify::new());
    let current_id: WorkerId = Arc::default();
    let main = {
        let current_id = current_id.clone();
        let cfg = cfg.clone();
        let running = running.clone();
        let finished = finished.clone();
        let stop_rx = stop_rx.clone();
        async move {
            let mut failures = 0u32;
            loop {
                if *stop_rx.borrow() {
                    return Ok(());
                }
                let started = tokio::time::Instant::now();
                match session(
                    &cfg,
                    &contexts,
                    &running,
                    &finished,
                    &current_id,
                    stop_rx.clone(),
                )
                .await
                {
                    Ok(()) => return Ok(()),
                    Err(e) if e.is::<Refused>() => return Err(e),
                    Err(e) => {
                        // A session that ran a while was a working one: start the backoff
                        // anew.
                        if started.elapsed() > Duration::from_secs(30) {
                            failures = 0;
                        }
                        let backoff = reconnect_backoff(failures);
                        failures = failures.saturating_add(1);
                        tracing::warn!(
                            "coordinator session ended: {e:#}; reconnecting in {backoff:?}"
                        );
                        let mut s = stop_rx.clone();
                        tokio::select! {
                            _ = tokio::time::sleep(backoff) => {}
                            _ = s.wait_for(|v| *v) => return Ok(()),
                        }
                    }
                }
            }
        }
    };
    tokio::pin!(main);
    tokio::select! {
        r = &mut main => r?,
        _ = shutdown => {
            tracing::info!("shutting down: no new tasks; draining {} running", running.lock().unwrap().len());
            let _ = stop_tx.send(true);
            // The session keeps heartbeating and reporting while tasks finish.
            let deadline = tokio::time::Instant::now() + cfg.drain_timeout;
            loop {
                if running.lock().expect("no panics").is_empty() {
                    break;
                }
                if tokio::time::timeout_at(deadline, finished.notified()).await.is_err() {
                    break;
                }
            }
            let left: Vec<_> = running.lock().expect("no panics").drain().collect();
            if !left.is_empty() {
                tracing::warn!("handing back {} unfinished tasks", left.len());
                for (_, flag) in &left {
                    flag.store(true, Ordering::Relaxed);
                }
                let worker_id = current_id.lock().expect("no panics").clone();
                if let Ok(mut c) = connect(&cfg).await {
                    for ((task_id, attempt), _) in left {
                        let _ = c
                            .complete(pb::CompleteRequest {
                                worker_id: worker_id.clone(),
                                task_id,
                                attempt,
                                outcome: Some(pb::complete_request::Outcome::Failure(pb::Failure {
                                    // Handed back, not failed: it costs the task no attempt.
                                    kind: pb::FailureKind::Cancelled as i32,
                                    message: "worker shut down".into(),
                                })),
                            })
                            .await;
                    }
                }
            }
            let _ = tokio::time::timeout(Duration::from_secs(2), &mut main).await;
        }
    }
    Ok(())
}

async fn session(
    cfg: &Arc<WorkerConfig>,
    contexts: &Arc<Mutex<HashMap<String, Arc<TaskContext>>>>,
    running: &Running,
    finished: &Arc<Notify>,
    current_id: &WorkerId,
    stop: watch::Receiver<bool>,
) -> anyhow::Result<()> {
    let mut client = connect(cfg).await?;
    // After a lost connection: the id it had and what it still runs, which it keeps.
    let previous_id = current_id.lock().expect("no panics").clone();
    let still_running: Vec<pb::RunningTask> = running
        .lock()
        .expect("no panics")
        .keys()
        .map(|(t, a)| pb::RunningTask {
            task_id: t.clone(),
            attempt: *a,
        })
        .collect();
    let reg = match client
        .register(pb::RegisterRequest {
            name: cfg.name.clone(),
            slots: cfg.slots as u32,
            version: env!("CARGO_PKG_VERSION").into(),
            previous_id,
            running: still_running,
        })
        .await
    {
        Ok(r) => r.into_inner(),
        Err(e) if e.code() == tonic::Code::FailedPrecondition => {
            return Err(Refused(format!(
                "the coordinator refused this worker: {}",
                e.message()
            ))
            .into());
        }
        Err(e) => return Err(e.into()),
    };
    let worker_id = reg.worker_id;
    *current_id.lock().expect("no panics") = worker_id.clone();
    tracing::info!(%worker_id, slots = cfg.slots, threads = cfg.threads, "registered");
    // The heartbeat runs on its own timer, never behind the work.
    let (lost_tx, mut lost_rx) = watch::channel(false);
    let hb = {
        let mut client = client.clone();
        let running = running.clone();
        let worker_id = worker_id.clone();
        let every = Duration::from_millis(reg.heartbeat_interval_ms.clamp(50, 60_000));
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            let mut failures = 0;
            loop {
                tick.tick().await;
                let list: Vec<pb::RunningTask> = running
                    .lock()
                    .expect("no panics")
                    .keys()
                    .map(|(t, a)| pb::RunningTask {
                        task_id: t.clone(),
                        attempt: *a,
                    })
                    .collect();
                match client
                    .heartbeat(pb::HeartbeatRequest {
                        worker_id: worker_id.clone(),
                        running: list,
                    })
                    .await
                {
                    Ok(r) => {
                        failures = 0;
                        let r = r.into_inner();
                        let map = running.lock().expect("no panics");
                        for c in r.cancel {
                            if let Some(flag) = map.get(&(c.task_id.clone(), c.attempt)) {
                                tracing::info!(task = %c.task_id, "cancelled by the coordinator");
                                flag.store(true, Ordering::Relaxed);
                            }
                        }
                        if r.reregister {
                            let _ = lost_tx.send(true);
                            return;
                        }
                    }
                    Err(e) => {
                        failures += 1;
                        if failures >= 3 {
                            tracing::warn!("heartbeats failing: {e}");
                            let _ = lost_tx.send(true);
                            return;
                        }
                    }
                }
            }
        })
    };
    let result = async {
        loop {
            if *stop.borrow() {
                // Draining: keep the session (heartbeats, reports) until the tasks end.
                loop {
                    if running.lock().expect("no panics").is_empty() || *lost_rx.borrow() {
                        return Ok(());
                    }
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            }
            if *lost_rx.borrow() {
                anyhow::bail!("the coordinator no longer knows this worker");
            }
            let free = cfg.slots.saturating_sub(running.lock().expect("no panics").len());
            if free == 0 {
                let _ = tokio::time::timeout(Duration::from_millis(500), finished.notified()).await;
                continue;
            }
            let mut s = stop.clone();
            let leased = tokio::select! {
                r = client.lease(pb::LeaseRequest { worker_id: worker_id.clone(), max_tasks: free as u32, wait_ms: limits::LEASE_WAIT.as_millis() as u64 }) => r?.into_inner(),
                _ = s.wait_for(|v| *v) => continue,
                _ = lost_rx.wait_for(|v| *v) => anyhow::bail!("the coordinator no longer knows this worker"),
            };
            if leased.reregister {
                anyhow::bail!("the coordinator asked to register again");
            }
            for task in leased.tasks {
                let flag = Arc::new(AtomicBool::new(false));
                running
                    .lock()
                    .expect("no panics")
                    .insert((task.task_id.clone(), task.attempt), flag.clone());
                let client = client.clone();
                let running = running.clone();
                let finished = finished.clone();
                let contexts = contexts.clone();
                let cfg = cfg.clone();
                let worker_id = worker_id.clone();
                tokio::spawn(async move {
                    let key = (task.task_id.clone(), task.attempt);
                    let outcome = run_task(&cfg, client.clone(), &contexts, &task, flag.clone()).await;
                    let still_ours = running.lock().expect("no panics").contains_key(&key);
                    if still_ours && !flag.load(Ordering::Relaxed) {
                        report(client, &worker_id, &task, outcome).await;
                    }
                    running.lock().expect("no panics").remove(&key);
                    finished.notify_one();
                });
            }
        }
    }
    .await;
    hb.abort();
    result
}

async fn run_task(
    cfg: &WorkerConfig,
    mut client: Client,
    contexts: &Mutex<HashMap<String, Arc<TaskContext>>>,
    task: &pb::Task,
    cancel: Arc<AtomicBool>,
) -> Result<pb::TaskOutput, TaskFailure> {
    let cached = contexts
        .lock()
        .expect("no panics")
        .get(&task.objective_hash)
        .cloned();
    let ctx = match cached {
        Some(c) => c,
        None => {
            let blob = client
                .get_blob(pb::GetBlobRequest {
                    hash: task.objective_hash.clone(),
                })
                .await
                .map_err(TaskFailure::Fetch)?
                .into_inner()
                .data;
            let c: TaskContext = serde_json::from_slice(&blob).map_err(TaskFailure::Context)?;
            let c = Arc::new(c);
            contexts
                .lock()
                .expect("no panics")
                .insert(task.objective_hash.clone(), c.clone());
            c
        }
    };
    let threads = cfg.threads;
    let task = task.clone();
    tokio::task::spawn_blocking(move || execute(&ctx, &task, threads, &cancel))
        .await
        .map_err(|e| TaskFailure::Panicked(e.to_string()))?
}

/// Runs a leased task of any kind.
fn execute(
    ctx: &TaskContext,
    task: &pb::Task,
    threads: usize,
    cancel: &AtomicBool,
) -> Result<pb::TaskOutput, TaskFailure> {
    let values = |values| pb::TaskOutput {
        values,
        result_cbor: vec![],
    };
    match pb::TaskKind::try_from(task.kind) {
        Ok(pb::TaskKind::Eval) => execute_eval(ctx, &task.params, threads).map(values),
        Ok(pb::TaskKind::Residuals) => execute_residuals(ctx, &task.params, threads).map(values),
        Ok(pb::TaskKind::Jacobian) => {
            execute_jacobian(ctx, &task.params, &task.free, task.orbit, threads).map(values)
        }
        Ok(pb::TaskKind::Guess) => {
            let gt: GuessTask =
                serde_json::from_slice(&task.guess_json).map_err(TaskFailure::GuessTask)?;
            let r = execute_guess(ctx, &gt, threads, cancel);
            Ok(pb::TaskOutput {
                values: vec![],
                result_cbor: fetalfarm_shared::codec::to_bytes(&r),
            })
        }
        Ok(pb::TaskKind::Unspecified) | Err(_) => Err(TaskFailure::UnknownKind(task.kind)),
    }
}

async fn report(
    mut client: Client,
    worker_id: &str,
    task: &pb::Task,
    outcome: Result<pb::TaskOutput, TaskFailure>,
) {
    let outcome = Some(match outcome {
        Ok(o) => pb::complete_request::Outcome::Output(o),
        Err(f) => pb::complete_request::Outcome::Failure(f.into()),
    });
    let req = pb::CompleteRequest {
        worker_id: worker_id.to_string(),
        task_id: task.task_id.clone(),
        attempt: task.attempt,
        outcome,
    };
    let mut wait = Duration::from_millis(100);
    for _ in 0..6 {
        match client.complete(req.clone()).await {
            Ok(_) => return,
            Err(e) if e.code() == tonic::Code::Unavailable || e.code() == tonic::Code::Unknown => {
                tokio::time::sleep(wait).await;
                wait *= 2;
            }
            Err(e) => {
                tracing::warn!(task = %task.task_id, "report refused: {e}");
                return;
            }
        }
    }
    tracing::warn!(task = %task.task_id, "could not report; the lease will expire and the task run again");
}
