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
    #[error("stencil: {0}")]
    Stencil(String),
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
            | Self::Stencil(_)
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

/// Columns of a difference Jacobian (`methods::lm::difference_column`): the runs of each
/// column (`params`, column after column), the residuals at the centre, per column the
/// steps taken up and down (`steps`, 2 values each) and the step `h`. The scheme is told by
/// the runs per column (8: the smoothed 9-point stencil, 2: central differences).
pub fn execute_stencil(
    ctx: &TaskContext,
    params: &[f64],
    centre: &[f64],
    steps: &[f64],
    h: f64,
    threads: usize,
) -> Result<Vec<f64>, TaskFailure> {
    use fetalfarm_shared::methods::lm::{JacobianScheme, difference_columns};
    let sets = parameter_sets(params)?;
    let m = ctx.objective.residual_count();
    let bad = |why: String| Err(TaskFailure::Stencil(why));
    if centre.len() != m {
        return bad(format!(
            "centre: {} residuals, the objective has {m}",
            centre.len()
        ));
    }
    if steps.is_empty() || !steps.len().is_multiple_of(2) {
        return bad(format!("steps: {} values, not 2 per column", steps.len()));
    }
    let columns = steps.len() / 2;
    if !sets.len().is_multiple_of(columns) {
        return bad(format!("{} runs for {columns} columns", sets.len()));
    }
    let per = sets.len() / columns;
    let Some(scheme) = JacobianScheme::with_runs(per) else {
        return bad(format!("{per} runs per column: no such scheme"));
    };
    if !(h.is_finite() && h > 0.0) {
        return bad(format!("step: {h} is not a positive number"));
    }
    let ev = LocalEvaluator::new(Arc::new(ctx.objective.clone()), ctx.sim, threads);
    let steps: Vec<(f64, f64)> = steps.chunks(2).map(|s| (s[0], s[1])).collect();
    let columns = difference_columns(scheme, h, centre, &steps, &ev.residuals(&sets));
    Ok(columns.concat())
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
    /// Set to nothing: a mistake (a missing secret, a typo in an env file), not "no token".
    #[error("{var} is set but empty: give it a token, or unset it")]
    EmptyVar { var: String },
    #[error(
        "{what} {path}: mode {mode:03o} lets other users read or change it; make it private: chmod 600 {path}"
    )]
    Exposed {
        what: String,
        path: String,
        mode: u32,
    },
}

/// Refuses, as ssh does for keys, a file of secrets that its group or other users may read
/// or write (any of the mode bits `0o077`): a token anyone on the machine can read is no
/// secret. `what` names the file's role in the message (e.g. "tokens file"). Elsewhere than
/// on Unix there are no such bits to check.
pub fn check_private_file(what: &str, path: &std::path::Path) -> Result<(), TokenError> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(path)
            .map_err(|error| TokenError::Read {
                var: what.to_string(),
                path: path.display().to_string(),
                error,
            })?
            .permissions()
            .mode()
            & 0o777;
        if mode & 0o077 != 0 {
            return Err(TokenError::Exposed {
                what: what.to_string(),
                path: path.display().to_string(),
                mode,
            });
        }
    }
    #[cfg(not(unix))]
    let _ = (what, path);
    Ok(())
}

/// A token from the environment variable `var`, or from the file named by `var_FILE` (which
/// must be private: [`check_private_file`]). Neither set: `None`. Either set to nothing is
/// refused, not taken for unset: an empty secret is a mistake to report, and taking it for
/// "no token" would quietly open a loopback coordinator's side.
pub fn token_from_env(var: &str) -> Result<Option<String>, TokenError> {
    if let Some(t) = std::env::var_os(var) {
        let t = t.to_string_lossy();
        let t = t.trim();
        if t.is_empty() {
            return Err(TokenError::EmptyVar {
                var: var.to_string(),
            });
        }
        return Ok(Some(t.to_string()));
    }
    let file_var = format!("{var}_FILE");
    if let Some(path) = std::env::var_os(&file_var) {
        if path.is_empty() {
            return Err(TokenError::EmptyVar { var: file_var });
        }
        let path = std::path::PathBuf::from(path);
        check_private_file(&file_var, &path)?;
        let shown = path.display().to_string();
        let t = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(error) => {
                return Err(TokenError::Read {
                    var: file_var,
                    path: shown,
                    error,
                });
            }
        };
        let t = t.trim();
        if t.is_empty() {
            return Err(TokenError::Empty {
                var: file_var,
                path: shown,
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

/// A token with characters an HTTP header cannot carry.
#[derive(Debug, thiserror::Error)]
#[error("the token cannot be sent as a header")]
pub struct BadToken;

impl Token {
    pub fn new(token: Option<&str>) -> Result<Self, BadToken> {
        Ok(Self(match token {
            Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| BadToken)?),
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

/// Why a session with the coordinator ended.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("connecting: {0}")]
    Connect(#[from] tonic::transport::Error),
    #[error(transparent)]
    Token(#[from] BadToken),
    #[error("{0}")]
    Rpc(#[from] tonic::Status),
    /// For good: another version. The worker stops trying.
    #[error("the coordinator refused this worker: {0}")]
    Refused(String),
    #[error("the coordinator no longer knows this worker")]
    Lost,
    #[error("the coordinator asked to register again")]
    Reregister,
}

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

async fn connect(cfg: &WorkerConfig) -> Result<Client, SessionError> {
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

/// The tasks running now, by (task id, attempt), each with its cancel flag.
type Running = Arc<Mutex<HashMap<(String, u32), Arc<AtomicBool>>>>;

/// The tasks running now, as the coordinator is told them.
fn running_tasks(running: &Running) -> Vec<pb::RunningTask> {
    running
        .lock()
        .expect("no panics")
        .keys()
        .map(|(t, a)| pb::RunningTask {
            task_id: t.clone(),
            attempt: *a,
        })
        .collect()
}

/// What outlives a session: the settings, the task contexts fetched, the tasks running,
/// and the worker id the coordinator gave last.
struct Worker {
    cfg: Arc<WorkerConfig>,
    contexts: Arc<Mutex<HashMap<String, Arc<TaskContext>>>>,
    running: Running,
    /// Notified when a task ends.
    finished: Arc<Notify>,
    current_id: Arc<Mutex<String>>,
    /// Reports on their way to the coordinator (their tasks no longer hold a slot).
    reporting: std::sync::atomic::AtomicUsize,
    /// Tasks run, and their time in all, µs: how busy the worker was.
    tasks_run: std::sync::atomic::AtomicU64,
    busy_us: std::sync::atomic::AtomicU64,
}

impl Worker {
    fn running_count(&self) -> usize {
        self.running.lock().expect("no panics").len()
    }

    /// Whether a task runs or a report is on its way.
    fn busy(&self) -> bool {
        self.running_count() > 0 || self.reporting.load(Ordering::SeqCst) > 0
    }
}

/// Runs the worker until `shutdown` resolves, then drains.
pub async fn run(cfg: WorkerConfig, shutdown: impl Future<Output = ()>) -> anyhow::Result<()> {
    let (stop_tx, stop_rx) = watch::channel(false);
    let w = Arc::new(Worker {
        cfg: Arc::new(cfg),
        contexts: Arc::default(),
        running: Arc::default(),
        finished: Arc::new(Notify::new()),
        current_id: Arc::default(),
        reporting: Default::default(),
        tasks_run: Default::default(),
        busy_us: Default::default(),
    });
    let alive = std::time::Instant::now();
    let main = sessions(w.clone(), stop_rx);
    tokio::pin!(main);
    tokio::select! {
        r = &mut main => r?,
        _ = shutdown => {
            tracing::info!("shutting down: no new tasks; draining {} running", w.running_count());
            let _ = stop_tx.send(true);
            drain(&w).await;
            let _ = tokio::time::timeout(Duration::from_secs(2), &mut main).await;
        }
    }
    tracing::info!(
        tasks = w.tasks_run.load(Ordering::Relaxed),
        busy_s = format!("{:.3}", w.busy_us.load(Ordering::Relaxed) as f64 * 1e-6),
        alive_s = format!("{:.3}", alive.elapsed().as_secs_f64()),
        "stopped"
    );
    Ok(())
}

/// Sessions one after another, reconnecting with backoff, until stopped or refused.
async fn sessions(w: Arc<Worker>, stop_rx: watch::Receiver<bool>) -> Result<(), SessionError> {
    let mut failures = 0u32;
    loop {
        if *stop_rx.borrow() {
            return Ok(());
        }
        let started = tokio::time::Instant::now();
        match session(&w, stop_rx.clone()).await {
            Ok(()) => return Ok(()),
            Err(e @ SessionError::Refused(_)) => return Err(e),
            Err(e) => {
                // A session that ran a while was a working one: start the backoff anew.
                if started.elapsed() > Duration::from_secs(30) {
                    failures = 0;
                }
                let backoff = reconnect_backoff(failures);
                failures = failures.saturating_add(1);
                tracing::warn!("coordinator session ended: {e}; reconnecting in {backoff:?}");
                let mut s = stop_rx.clone();
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = s.wait_for(|v| *v) => return Ok(()),
                }
            }
        }
    }
}

/// On shutdown: waits for the running tasks (the session keeps heartbeating and reporting
/// meanwhile) until the drain timeout, then hands back the ones left.
async fn drain(w: &Worker) {
    let deadline = tokio::time::Instant::now() + w.cfg.drain_timeout;
    while w.busy() {
        if tokio::time::timeout_at(deadline, w.finished.notified())
            .await
            .is_err()
        {
            break;
        }
    }
    let left: Vec<_> = w.running.lock().expect("no panics").drain().collect();
    if left.is_empty() {
        return;
    }
    tracing::warn!("handing back {} unfinished tasks", left.len());
    for (_, flag) in &left {
        flag.store(true, Ordering::Relaxed);
    }
    let worker_id = w.current_id.lock().expect("no panics").clone();
    if let Ok(mut c) = connect(&w.cfg).await {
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

/// One session: register (keeping the id and the tasks of the session before), heartbeat
/// on a timer of its own, lease while slots are free; ends when the coordinator is lost,
/// or once drained after a stop.
async fn session(w: &Arc<Worker>, stop: watch::Receiver<bool>) -> Result<(), SessionError> {
    let mut client = connect(&w.cfg).await?;
    let reg = register(&mut client, w).await?;
    let worker_id = reg.worker_id.clone();
    *w.current_id.lock().expect("no panics") = worker_id.clone();
    tracing::info!(%worker_id, slots = w.cfg.slots, threads = w.cfg.threads, "registered");
    let (lost_tx, lost_rx) = watch::channel(false);
    let every = Duration::from_millis(reg.heartbeat_interval_ms.clamp(50, 60_000));
    let hb = tokio::spawn(heartbeats(
        client.clone(),
        w.running.clone(),
        worker_id.clone(),
        every,
        lost_tx,
    ));
    let result = lease_loop(w, client, &worker_id, stop, lost_rx).await;
    hb.abort();
    result
}

/// Registers, after a lost connection with the id it had and the tasks it still runs.
async fn register(client: &mut Client, w: &Worker) -> Result<pb::RegisterResponse, SessionError> {
    let previous_id = w.current_id.lock().expect("no panics").clone();
    let req = pb::RegisterRequest {
        name: w.cfg.name.clone(),
        slots: w.cfg.slots as u32,
        version: env!("CARGO_PKG_VERSION").into(),
        previous_id,
        running: running_tasks(&w.running),
    };
    match client.register(req).await {
        Ok(r) => Ok(r.into_inner()),
        Err(e) if e.code() == tonic::Code::FailedPrecondition => {
            Err(SessionError::Refused(e.message().to_string()))
        }
        Err(e) => Err(e.into()),
    }
}

/// Heartbeats every `every`, never behind the work; sets the cancel flags the coordinator
/// sends, and `lost` when it no longer knows this worker or three beats failed.
async fn heartbeats(
    mut client: Client,
    running: Running,
    worker_id: String,
    every: Duration,
    lost: watch::Sender<bool>,
) {
    let mut tick = tokio::time::interval(every);
    let mut failures = 0;
    loop {
        tick.tick().await;
        let req = pb::HeartbeatRequest {
            worker_id: worker_id.clone(),
            running: running_tasks(&running),
        };
        match client.heartbeat(req).await {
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
                    let _ = lost.send(true);
                    return;
                }
            }
            Err(e) => {
                failures += 1;
                if failures >= 3 {
                    tracing::warn!("heartbeats failing: {e}");
                    let _ = lost.send(true);
                    return;
                }
            }
        }
    }
}

/// Leases while slots are free and runs what it gets; after a stop, keeps the session
/// (heartbeats, reports) until the running tasks end.
async fn lease_loop(
    w: &Arc<Worker>,
    mut client: Client,
    worker_id: &str,
    stop: watch::Receiver<bool>,
    mut lost: watch::Receiver<bool>,
) -> Result<(), SessionError> {
    loop {
        if *stop.borrow() {
            while w.busy() && !*lost.borrow() {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            return Ok(());
        }
        if *lost.borrow() {
            return Err(SessionError::Lost);
        }
        let free = w.cfg.slots.saturating_sub(w.running_count());
        if free == 0 {
            let _ = tokio::time::timeout(Duration::from_millis(500), w.finished.notified()).await;
            continue;
        }
        let mut s = stop.clone();
        let req = pb::LeaseRequest {
            worker_id: worker_id.to_string(),
            max_tasks: free as u32,
            wait_ms: limits::LEASE_WAIT.as_millis() as u64,
        };
        let leased = tokio::select! {
            r = client.lease(req) => r?.into_inner(),
            _ = s.wait_for(|v| *v) => continue,
            _ = lost.wait_for(|v| *v) => return Err(SessionError::Lost),
        };
        if leased.reregister {
            return Err(SessionError::Reregister);
        }
        for task in leased.tasks {
            spawn_task(w, client.clone(), worker_id, task);
        }
    }
}

/// Runs a leased task on its own, and reports it unless the coordinator cancelled it or
/// it was handed back; its slot is free again as soon as it has run.
fn spawn_task(w: &Arc<Worker>, client: Client, worker_id: &str, task: pb::Task) {
    let key = (task.task_id.clone(), task.attempt);
    let flag = Arc::new(AtomicBool::new(false));
    w.running
        .lock()
        .expect("no panics")
        .insert(key.clone(), flag.clone());
    let (w, worker_id) = (w.clone(), worker_id.to_string());
    tokio::spawn(async move {
        let t0 = std::time::Instant::now();
        let outcome = run_task(&w.cfg, client.clone(), &w.contexts, &task, flag.clone()).await;
        w.busy_us
            .fetch_add(t0.elapsed().as_micros() as u64, Ordering::Relaxed);
        w.tasks_run.fetch_add(1, Ordering::Relaxed);
        // Not ours any more if it was handed back (drain) or cancelled.
        let ours = w.running.lock().expect("no panics").remove(&key).is_some()
            && !flag.load(Ordering::Relaxed);
        if ours {
            w.reporting.fetch_add(1, Ordering::SeqCst);
        }
        // The slot is free: the next lease goes out while this report does, so that a
        // worker does not wait two round trips (and the storing of a PSI piece) between
        // two tasks.
        w.finished.notify_one();
        if ours {
            report(client, &worker_id, &task, outcome).await;
            w.reporting.fetch_sub(1, Ordering::SeqCst);
            w.finished.notify_one();
        }
    });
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
        Ok(pb::TaskKind::Stencil) => execute_stencil(
            ctx,
            &task.params,
            &task.centre,
            &task.steps,
            task.step,
            threads,
        )
        .map(values),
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

#[cfg(test)]
mod tests {
    use super::*;
    use fetalfarm_shared::job::JobSpec;
    use fetalfarm_shared::methods::lm::{JacobianScheme, Lm, LmAsk, StencilAsk, answer};

    /// A case-B job with three free parameters and LM's first stencil at its first guess.
    fn stencil(scheme: JacobianScheme) -> (TaskContext, StencilAsk) {
        let mut s = JobSpec {
            case: Some("B".into()),
            method: "psi+lm".into(),
            guesses: 1,
            seed: 3,
            free: Some(vec!["R_PLAC".into(), "C_PLAC".into(), "E_sysL".into()]),
            ..JobSpec::default()
        };
        s.lm.jacobian = scheme;
        let job = s.resolve().unwrap();
        let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 1);
        let mut lm = Lm::new(
            &job.starts[0],
            &job.bounds,
            &job.lm,
            ev.objective().residual_count(),
        );
        lm.tell(answer(&ev, &lm.ask().unwrap()));
        let Some(LmAsk::Stencil(ask)) = lm.ask() else {
            panic!("a stencil after the start");
        };
        let ctx = TaskContext {
            objective: (*job.objective).clone(),
            sim: job.sim,
        };
        (ctx, ask)
    }

    fn wire(ask: &StencilAsk, columns: std::ops::Range<usize>) -> (Vec<f64>, Vec<f64>) {
        let mut params = vec![];
        let mut steps = vec![];
        for c in &ask.columns[columns] {
            for p in &c.points {
                params.extend_from_slice(p.values());
            }
            steps.extend([c.up, c.down]);
        }
        (params, steps)
    }

    #[test]
    fn a_stencil_task_gives_the_librarys_columns_bit_for_bit() {
        for scheme in [JacobianScheme::Stencil9, JacobianScheme::Central] {
            let (ctx, ask) = stencil(scheme);
            let ev = LocalEvaluator::new(Arc::new(ctx.objective.clone()), ctx.sim, 2);
            let local = ask.jacobian(&ev.residuals(&ask.points()));
            let m = ask.centre.len();
            // The columns cut into tasks of 2 and 1.
            let mut farm = vec![];
            for range in [0..2, 2..3] {
                let (params, steps) = wire(&ask, range);
                farm.extend(
                    execute_stencil(&ctx, &params, &ask.centre, &steps, ask.step, 1).unwrap(),
                );
            }
            assert_eq!(farm.len(), 3 * m);
            for (col, local) in local.columns.iter().enumerate() {
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&farm[col * m..(col + 1) * m]),
                    bits(local),
                    "{scheme:?}"
                );
                assert!(local.iter().any(|&x| x != 0.0), "{scheme:?}: column {col}");
            }
        }
    }

    #[test]
    fn a_malformed_stencil_task_is_refused_naming_what_is_wrong() {
        let (ctx, ask) = stencil(JacobianScheme::Stencil9);
        let (params, steps) = wire(&ask, 0..2);
        let c = &ask.centre;
        let refused = |params: &[f64], centre: &[f64], steps: &[f64], h: f64| {
            let e = execute_stencil(&ctx, params, centre, steps, h, 1).unwrap_err();
            assert_eq!(e.kind(), pb::FailureKind::InvalidInput);
            e.to_string()
        };
        assert!(refused(&params, &c[1..], &steps, ask.step).contains("centre"));
        assert!(refused(&params, c, &steps[1..], ask.step).contains("steps"));
        assert!(refused(&params, c, &[], ask.step).contains("steps"));
        // 16 runs over 3 columns, and 16 runs as 4 columns of 4.
        assert!(refused(&params, c, &[0.1; 6], ask.step).contains("16 runs for 3 columns"));
        assert!(refused(&params, c, &[0.1; 8], ask.step).contains("4 runs per column"));
        assert!(refused(&params, c, &steps, 0.0).contains("step"));
        assert!(refused(&params, c, &steps, f64::NAN).contains("step"));
    }
}
