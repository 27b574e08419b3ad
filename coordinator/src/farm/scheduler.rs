//! The task queue and the leases: which worker runs what, until when.
//!
//! Purely in memory and purely reactive: drivers submit tasks and await their outcome;
//! workers lease, heartbeat and complete; `tick` expires leases and workers, re-dispatches
//! stragglers and gives up when no worker is left. Nothing here is durable — the drivers
//! re-create missing tasks from the store after a restart.
//!
//! Its clock is tokio's ([`clock`]): the real time, except on a runtime whose time is paused,
//! where it is that runtime's simulated time (the deterministic simulation of the farm,
//! `coordinator/tests/sim/`). Whatever it iterates to decide (expired leases, stragglers,
//! a cancelled job's tasks) it takes in the order of the task ids, so that the same events
//! give the same decisions.

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use tokio::sync::oneshot;

use fetalfarm_shared::job::Method;
use fetalfarm_shared::methods::study::RunResult;
use fetalfarm_shared::{NUM_PARAMS, limits};

/// Timing and retry settings.
#[derive(Debug, Clone, Copy)]
pub struct SchedulerConfig {
    /// A lease not renewed for this long is lost (the task goes back to the queue).
    pub lease_ttl: Duration,
    /// How often workers are asked to heartbeat.
    pub heartbeat_interval: Duration,
    /// Infrastructure failures (worker lost, timeout, internal) tolerated per task.
    pub max_attempts: u32,
    /// A task still running after this multiple of the median time of its kind is started
    /// again on another worker; the first result wins.
    pub speculation_factor: f64,
    /// With no worker alive for this long while work waits, the coordinator warns (and
    /// the `fetalfarm_no_worker_seconds` gauge grows); the work keeps waiting, since a gap
    /// between two allocations of a batch system is no reason to fail a job.
    pub no_worker_grace: Duration,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            lease_ttl: limits::LEASE_TTL,
            heartbeat_interval: limits::HEARTBEAT_INTERVAL,
            max_attempts: limits::TASK_ATTEMPTS,
            speculation_factor: limits::SPECULATION_FACTOR,
            no_worker_grace: limits::NO_WORKER_GRACE,
        }
    }
}

/// What a task asks a worker to do.
#[derive(Debug, Clone)]
pub enum TaskSpec {
    /// Objective values of parameter vectors (72 values each, concatenated).
    Eval { context: String, params: Vec<f64> },
    /// A per-guess stage (JSON of `fetalfarm_shared::methods::study::GuessTask`) of guess
    /// `guess`, method `stage`: the result must be of the same.
    Guess {
        context: String,
        task_json: Vec<u8>,
        guess: u32,
        stage: Method,
    },
    /// Residual vectors (`residuals` values each) of parameter vectors (72 values each,
    /// concatenated).
    Residuals {
        context: String,
        params: Vec<f64>,
        residuals: usize,
    },
    /// Columns of a difference Jacobian (`residuals` rows each): the runs of each column
    /// (72 values each, `params.len() / 72 / columns` per column), the residuals at the
    /// centre, per column the steps taken up and down, and the step `h`.
    Stencil {
        context: String,
        params: Vec<f64>,
        centre: Vec<f64>,
        steps: Vec<f64>,
        h: f64,
        residuals: usize,
    },
    /// Columns `free` of the exact Jacobian at `point` (one dual pass), or with `orbit` of
    /// the periodic orbit's Jacobian, of `residuals` rows.
    Jacobian {
        context: String,
        point: Vec<f64>,
        free: Vec<u32>,
        residuals: usize,
        orbit: bool,
    },
}

/// What kind of task a [`TaskSpec`] is: the wire's `TaskKind`, and the key of the
/// duration statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskKind {
    Eval,
    Guess,
    Residuals,
    Jacobian,
    Stencil,
}

impl TaskKind {
    pub const ALL: [Self; 5] = [
        Self::Eval,
        Self::Guess,
        Self::Residuals,
        Self::Jacobian,
        Self::Stencil,
    ];

    /// Its index in [`Self::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// Kinds of task, for their duration statistics.
const TASK_KINDS: usize = TaskKind::ALL.len();

impl TaskSpec {
    pub fn kind(&self) -> TaskKind {
        match self {
            Self::Eval { .. } => TaskKind::Eval,
            Self::Guess { .. } => TaskKind::Guess,
            Self::Residuals { .. } => TaskKind::Residuals,
            Self::Jacobian { .. } => TaskKind::Jacobian,
            Self::Stencil { .. } => TaskKind::Stencil,
        }
    }

    /// Why `output` cannot be this task's result, if it cannot: a worker's answer is checked
    /// before it is used (the number of values, the guess and stage it claims, and that no
    /// value is NaN or negative; +∞ is a diverged run's honest objective).
    pub fn check_output(&self, output: &TaskOutput) -> Result<(), RefusedAnswer> {
        use RefusedAnswer as R;
        let objective_ok = |v: f64| v >= 0.0; // false for NaN and every negative, −∞ too
        match (self, output) {
            (Self::Eval { params, .. }, TaskOutput::Eval(values)) => {
                let want = params.len() / NUM_PARAMS;
                if values.len() != want {
                    return Err(R::ValueCount {
                        got: values.len(),
                        want,
                    });
                }
                if let Some((index, &value)) =
                    values.iter().enumerate().find(|(_, v)| !objective_ok(**v))
                {
                    return Err(R::Value { index, value });
                }
                Ok(())
            }
            (Self::Guess { guess, stage, .. }, TaskOutput::Guess(r)) => {
                if r.guess != *guess || r.method != *stage {
                    return Err(R::OtherStage {
                        got: (r.guess, r.method),
                        want: (*guess, *stage),
                    });
                }
                if !objective_ok(r.objective) {
                    return Err(R::Objective(r.objective));
                }
                if let Some(&v) = r.trace.iter().find(|v| !objective_ok(**v)) {
                    return Err(R::Trace(v));
                }
                for (name, p) in [("estimate", &r.estimate), ("start", &r.start)] {
                    if let Some(&value) = p.values().iter().find(|v| !(v.is_finite() && **v > 0.0))
                    {
                        return Err(R::Parameter { name, value });
                    }
                }
                if !r.seconds.is_finite() || r.seconds < 0.0 {
                    return Err(R::Seconds(r.seconds));
                }
                if let Some(e) = &r.enkf {
                    check_enkf(e)?;
                }
                Ok(())
            }
            (
                Self::Residuals {
                    params, residuals, ..
                },
                TaskOutput::Eval(values),
            ) => {
                let want = params.len() / NUM_PARAMS * residuals;
                if values.len() != want {
                    return Err(R::ResidualCount {
                        got: values.len(),
                        want,
                    });
                }
                // NaN marks a diverged run; an infinite residual is no answer.
                if let Some(&v) = values.iter().find(|v| v.is_infinite()) {
                    return Err(R::Residual(v));
                }
                Ok(())
            }
            (
                Self::Stencil {
                    steps, residuals, ..
                },
                TaskOutput::Eval(values),
            ) => {
                let want = steps.len() / 2 * residuals;
                if values.len() != want {
                    return Err(R::ResidualCount {
                        got: values.len(),
                        want,
                    });
                }
                // A diverged run's residuals are a finite penalty: every value is finite.
                if let Some(&v) = values.iter().find(|v| !v.is_finite()) {
                    return Err(R::JacobianValue(v));
                }
                Ok(())
            }
            (
                Self::Jacobian {
                    free, residuals, ..
                },
                TaskOutput::Eval(values),
            ) => {
                // Empty: the run diverged; else the residuals and one column per parameter,
                // each of the task's count of residuals (the driver takes nothing else).
                if !values.is_empty() && values.len() != (free.len() + 1) * residuals {
                    return Err(R::JacobianSize {
                        got: values.len(),
                        columns: free.len(),
                        residuals: *residuals,
                    });
                }
                if let Some(&v) = values.iter().find(|v| !v.is_finite()) {
                    return Err(R::JacobianValue(v));
                }
                Ok(())
            }
            (_, TaskOutput::Guess(_)) => Err(R::StageForValues),
            (Self::Guess { .. }, TaskOutput::Eval(_)) => Err(R::ValuesForStage),
        }
    }
}

/// Why an EnKF stage's outcome cannot be stored, if it cannot: the reports index its
/// snapshots by its free parameters, so each must be a parameter, once, with a sd and a
/// mean in every snapshot, all finite (means positive, sds not negative).
fn check_enkf(e: &fetalfarm_shared::methods::enkf::EnkfOutcome) -> Result<(), RefusedAnswer> {
    let n = e.free.len();
    let mut seen = [false; NUM_PARAMS];
    for &i in &e.free {
        if i >= NUM_PARAMS || seen[i] {
            return Err(RefusedAnswer::Enkf(
                "a free parameter out of range or given twice",
            ));
        }
        seen[i] = true;
    }
    let sd_ok = |v: &[f64]| v.len() == n && v.iter().all(|x| x.is_finite() && *x >= 0.0);
    if !sd_ok(&e.sd) {
        return Err(RefusedAnswer::Enkf(
            "the sds do not match the free parameters",
        ));
    }
    if !e.history.iter().all(|s| {
        sd_ok(&s.sd) && s.mean.len() == n && s.mean.iter().all(|x| x.is_finite() && *x > 0.0)
    }) {
        return Err(RefusedAnswer::Enkf(
            "a snapshot does not match the free parameters",
        ));
    }
    Ok(())
}

/// Why a worker's answer was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RefusedAnswer {
    #[error("{got} values for {want} points")]
    ValueCount { got: usize, want: usize },
    #[error("value {index} is {value}")]
    Value { index: usize, value: f64 },
    #[error("a result of guess {} {} for guess {} {}", got.0, got.1.name(), want.0, want.1.name())]
    OtherStage {
        got: (u32, Method),
        want: (u32, Method),
    },
    #[error("objective {0}")]
    Objective(f64),
    #[error("trace value {0}")]
    Trace(f64),
    #[error("{name} holds {value}")]
    Parameter { name: &'static str, value: f64 },
    #[error("seconds {0}")]
    Seconds(f64),
    #[error("{got} residuals, not {want}")]
    ResidualCount { got: usize, want: usize },
    #[error("a residual is {0}")]
    Residual(f64),
    #[error("{got} values for the residuals and {columns} columns of {residuals} each")]
    JacobianSize {
        got: usize,
        columns: usize,
        residuals: usize,
    },
    #[error("a Jacobian value is {0}")]
    JacobianValue(f64),
    #[error("the EnKF outcome: {0}")]
    Enkf(&'static str),
    #[error("a stage result for values")]
    StageForValues,
    #[error("values for a stage")]
    ValuesForStage,
}

/// A task's result.
#[derive(Debug, Clone)]
pub enum TaskOutput {
    Eval(Vec<f64>),
    Guess(Box<RunResult>),
}

/// Tells the worker's Complete call that its result is stored: the call is answered only
/// then (or when this is dropped, if the result was not needed any more).
#[derive(Debug)]
pub struct Ack(Option<oneshot::Sender<()>>);

impl Ack {
    /// An acknowledgement nobody waits for.
    pub fn none() -> Self {
        Self(None)
    }
    /// The result is durable.
    pub fn stored(mut self) {
        if let Some(tx) = self.0.take() {
            let _ = tx.send(());
        }
    }
}

/// What a driver gets for a task.
pub type Outcome = Result<(TaskOutput, Ack), TaskError>;

/// Why a task failed for good.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TaskError {
    #[error("invalid input (said by {workers} workers): {message}")]
    InvalidInput { workers: usize, message: String },
    #[error("failed after {attempts} attempts, last: {last}")]
    Exhausted { attempts: u32, last: String },
    #[error("cancelled")]
    Cancelled,
}

/// How an attempt failed, as the worker reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailureKind {
    InvalidInput,
    WorkerLost,
    Timeout,
    Cancelled,
    Internal,
}

impl FailureKind {
    /// Whether the failure is the infrastructure's (worth another attempt).
    pub fn retryable(self) -> bool {
        matches!(self, Self::WorkerLost | Self::Timeout | Self::Internal)
    }
}

/// A task handed to a worker.
#[derive(Debug, Clone)]
pub struct Leased {
    pub task_id: String,
    pub attempt: u32,
    pub job_id: String,
    pub spec: Arc<TaskSpec>,
}

struct Running {
    attempt: u32,
    worker: String,
    started: Instant,
    expires: Instant,
}

struct Entry {
    job_id: String,
    spec: Arc<TaskSpec>,
    /// Attempts started so far (the next one gets this number).
    started: u32,
    /// Infrastructure failures charged.
    failures: u32,
    last_failure: String,
    queued: bool,
    speculated: bool,
    running: Vec<Running>,
    /// Workers whose answer was refused or who found the input invalid: the task goes to
    /// others while any other is alive.
    excluded: HashSet<String>,
    /// Workers that reported invalid input.
    invalid_from: HashSet<String>,
    reply: Option<oneshot::Sender<Outcome>>,
}

struct WorkerInfo {
    name: String,
    slots: u32,
    last_seen: Instant,
    registered: Instant,
    tasks_done: u64,
    evaluations: u64,
}

/// One live worker, for the operators' page.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WorkerView {
    pub id: String,
    pub name: String,
    pub slots: u32,
    /// Attempts it is running now.
    pub running: usize,
    /// Tasks it completed (results used or not) and their forward runs, since it registered.
    pub tasks_done: u64,
    pub evaluations: u64,
    /// Seconds since it was last heard from, and since it registered.
    pub last_seen_seconds: f64,
    pub up_seconds: f64,
}

/// Counters for the metrics endpoint.
#[derive(Debug, Default, Clone)]
pub struct Counters {
    pub tasks_submitted: u64,
    pub tasks_done: u64,
    pub tasks_failed: u64,
    pub attempts_retried: u64,
    pub attempts_speculative: u64,
    /// Worker answers refused (wrong count, guess or stage; NaN or negative values).
    pub results_refused: u64,
    pub evaluations: u64,
    /// Sum and count of completed task latencies, s.
    pub latency_sum: f64,
    pub latency_count: u64,
}

/// A lease waiting for work: tasks queued later are handed to it directly, in the order
/// the leases came.
struct Waiter {
    id: u64,
    worker: String,
    max: usize,
    tx: oneshot::Sender<Vec<Leased>>,
}

struct Inner {
    tasks: HashMap<String, Entry>,
    queue: VecDeque<String>,
    /// Leases waiting for work, oldest first; only while the queue holds nothing they may
    /// take.
    waiting: VecDeque<Waiter>,
    workers: HashMap<String, WorkerInfo>,
    /// Attempts the workers must stop, per worker.
    cancels: HashMap<String, HashSet<(String, u32)>>,
    /// Recent run times per task kind, s.
    durations: [VecDeque<f64>; TASK_KINDS],
    no_workers_since: Option<Instant>,
    /// Whether the no-worker warning was given for the current gap.
    warned_no_workers: bool,
    /// Jobs whose tasks are refused at submission (cancelled, or stopped after a failure)
    /// until [`Scheduler::reopen_job`].
    closed_jobs: HashSet<String>,
    next_id: u64,
    /// Prefix of this scheduler's task and worker ids, different on every start, so that a
    /// worker still running `t12` of a coordinator before a restart never takes it for
    /// the new `t12`.
    epoch: String,
    counters: Counters,
}

/// A lease in the waiting list until it gets its tasks. Dropped before (timed out, or the
/// call was dropped), it withdraws, and tasks handed to it at that very moment go back to
/// the queue.
struct Waiting<'a> {
    scheduler: &'a Scheduler,
    id: u64,
    worker: String,
    rx: Option<oneshot::Receiver<Vec<Leased>>>,
}

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        let Some(mut rx) = self.rx.take() else {
            return;
        };
        let mut g = self.scheduler.lock();
        g.waiting.retain(|w| w.id != self.id);
        // Sent under the lock, so whatever was handed over before is there now.
        if let Ok(tasks) = rx.try_recv() {
            Scheduler::give_back(&mut g, &self.worker, tasks);
            self.scheduler.dispatch(&mut g);
        }
    }
}

/// A snapshot for metrics and health.
#[derive(Debug, Clone)]
pub struct Snapshot {
    pub queued: usize,
    pub running: usize,
    pub workers: Vec<(String, String, u32, f64)>,
    pub counters: Counters,
}

pub struct Scheduler {
    inner: Mutex<Inner>,
    pub config: SchedulerConfig,
    /// Run times of completed tasks, s (exported as `fetalfarm_task_latency_seconds`).
    pub latency: Histogram,
}

/// Upper bounds of the task latency histogram's buckets, s: 5 ms to about 80 s.
pub fn latency_buckets() -> impl Iterator<Item = f64> {
    exponential_buckets(0.005, 2.0, 15)
}

impl Scheduler {
    pub fn new(config: SchedulerConfig) -> Arc<Self> {
        Arc::new(Self {
            inner: Mutex::new(Inner {
                tasks: HashMap::new(),
                queue: VecDeque::new(),
                waiting: VecDeque::new(),
                workers: HashMap::new(),
                cancels: HashMap::new(),
                durations: Default::default(),
                no_workers_since: None,
                warned_no_workers: false,
                closed_jobs: HashSet::new(),
                next_id: 0,
                epoch: new_epoch(),
                counters: Counters::default(),
            }),
            config,
            latency: Histogram::new(latency_buckets()),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner
            .lock()
            .expect("no panics while the scheduler is held")
    }

    /// Queues a task; the receiver gets its outcome.
    pub fn submit(&self, job_id: &str, spec: TaskSpec) -> oneshot::Receiver<Outcome> {
        self.submit_many(job_id, [spec])
            .pop()
            .expect("one receiver per task")
    }

    /// Queues tasks together (a PSI block's pieces, an LM ask's runs), under one lock; the
    /// receivers get their outcomes, in order.
    pub fn submit_many(
        &self,
        job_id: &str,
        specs: impl IntoIterator<Item = TaskSpec>,
    ) -> Vec<oneshot::Receiver<Outcome>> {
        let specs: Vec<TaskSpec> = specs.into_iter().collect(); // built before the lock
        let mut g = self.lock();
        let closed = g.closed_jobs.contains(job_id);
        let mut out = Vec::new();
        for spec in specs {
            let (tx, rx) = oneshot::channel();
            out.push(rx);
            if closed {
                let _ = tx.send(Err(TaskError::Cancelled));
                continue;
            }
            g.next_id += 1;
            let id = format!("t{}-{}", g.epoch, g.next_id);
            g.tasks.insert(
                id.clone(),
                Entry {
                    job_id: job_id.to_string(),
                    spec: Arc::new(spec),
                    started: 0,
                    failures: 0,
                    last_failure: String::new(),
                    queued: true,
                    speculated: false,
                    running: Vec::new(),
                    excluded: HashSet::new(),
                    invalid_from: HashSet::new(),
                    reply: Some(tx),
                },
            );
            g.queue.push_back(id);
            g.counters.tasks_submitted += 1;
        }
        self.dispatch(&mut g);
        out
    }

    pub fn register(&self, name: &str, slots: u32) -> String {
        self.register_again(name, slots, "", &[])
    }

    /// Registers a worker that may have been registered before as `previous` and still
    /// runs `running`: a worker still known keeps its id; one already forgotten gets a new
    /// id and keeps the attempts it runs whose leases are still held for `previous`. Either
    /// way those attempts are not cancelled.
    pub fn register_again(
        &self,
        name: &str,
        slots: u32,
        previous: &str,
        running: &[(String, u32)],
    ) -> String {
        let mut g = self.lock();
        let now = clock();
        let known = g.workers.contains_key(previous);
        if let Some(w) = g.workers.get_mut(previous)
            && w.name == name
        {
            w.last_seen = now;
            w.slots = slots;
            return previous.to_string();
        }
        g.next_id += 1;
        let id = format!("w{}-{}-{}", g.epoch, g.next_id, name);
        g.workers.insert(
            id.clone(),
            WorkerInfo {
                name: name.to_string(),
                slots,
                last_seen: clock(),
                registered: clock(),
                tasks_done: 0,
                evaluations: 0,
            },
        );
        g.no_workers_since = None;
        if !previous.is_empty() && !known {
            for (task, attempt) in running {
                if let Some(e) = g.tasks.get_mut(task)
                    && let Some(r) = e
                        .running
                        .iter_mut()
                        .find(|r| r.attempt == *attempt && r.worker == previous)
                {
                    r.worker = id.clone();
                    r.expires = now + self.config.lease_ttl;
                }
            }
        }
        id
    }

    /// Up to `max` tasks for `worker`; `None` if the worker is unknown. Each queued task
    /// is looked at once: one the worker must not run (it runs it already, or its answer
    /// was refused) keeps its place in the queue.
    pub fn try_lease(&self, worker: &str, max: usize) -> Option<Vec<Leased>> {
        let mut g = self.lock();
        g.workers.get_mut(worker)?.last_seen = clock();
        Some(self.take(&mut g, worker, max))
    }

    /// Like [`try_lease`](Self::try_lease), waiting up to `wait` for work. A lease that
    /// finds nothing joins the waiting leases, and the tasks queued next are handed to it
    /// at once by whoever queues them: no lease polls, and none is woken for nothing.
    pub async fn lease(&self, worker: &str, max: usize, wait: Duration) -> Option<Vec<Leased>> {
        let mut waiting = {
            let mut g = self.lock();
            g.workers.get_mut(worker)?.last_seen = clock();
            let got = self.take(&mut g, worker, max);
            if !got.is_empty() || wait.is_zero() {
                return Some(got);
            }
            let (tx, rx) = oneshot::channel();
            g.next_id += 1;
            let id = g.next_id;
            g.waiting.push_back(Waiter {
                id,
                worker: worker.to_string(),
                max,
                tx,
            });
            Waiting {
                scheduler: self,
                id,
                worker: worker.to_string(),
                rx: Some(rx),
            }
        };
        let rx = waiting.rx.as_mut().expect("not taken yet");
        match tokio::time::timeout(wait, rx).await {
            Ok(Ok(tasks)) => {
                waiting.rx = None;
                Some(tasks)
            }
            // Dropped unanswered: the worker was forgotten meanwhile.
            Ok(Err(_)) => {
                waiting.rx = None;
                None
            }
            // Nothing came: withdrawn by `waiting`'s drop (which gives back anything handed
            // over at the last moment).
            Err(_) => Some(Vec::new()),
        }
    }

    /// Takes up to `max` queued tasks for `worker` (see [`try_lease`](Self::try_lease)).
    fn take(&self, g: &mut Inner, worker: &str, max: usize) -> Vec<Leased> {
        let now = clock();
        let ttl = self.config.lease_ttl;
        let Inner {
            tasks,
            queue,
            workers,
            ..
        } = g;
        let mut out = Vec::new();
        let mut skipped = Vec::new();
        let mut left = queue.len();
        while out.len() < max && left > 0 {
            left -= 1;
            let Some(id) = queue.pop_front() else { break };
            let Some(e) = tasks.get_mut(&id) else {
                continue;
            };
            if !e.queued {
                continue;
            }
            // A duplicate never goes to the worker already running the task; a task never
            // goes back to a worker whose answer was refused while another could take it.
            let excluded =
                e.excluded.contains(worker) && workers.keys().any(|w| !e.excluded.contains(w));
            if excluded || e.running.iter().any(|r| r.worker == worker) {
                skipped.push(id);
                continue;
            }
            e.queued = false;
            let attempt = e.started;
            e.started += 1;
            e.running.push(Running {
                attempt,
                worker: worker.to_string(),
                started: now,
                expires: now + ttl,
            });
            out.push(Leased {
                task_id: id,
                attempt,
                job_id: e.job_id.clone(),
                spec: e.spec.clone(),
            });
        }
        for id in skipped.into_iter().rev() {
            queue.push_front(id);
        }
        out
    }

    /// Hands queued tasks to the waiting leases, oldest first. Called by whatever queues a
    /// task, under the same lock.
    fn dispatch(&self, g: &mut Inner) {
        let mut kept = VecDeque::new();
        while !g.queue.is_empty()
            && let Some(w) = g.waiting.pop_front()
        {
            if w.tx.is_closed() {
                continue; // its lease is gone (withdrawn just now)
            }
            if !g.workers.contains_key(&w.worker) {
                continue; // forgotten: dropping `tx` tells its lease to register again
            }
            let got = self.take(g, &w.worker, w.max);
            if got.is_empty() {
                kept.push_back(w); // nothing it may run: it waits on
                continue;
            }
            if let Err(got) = w.tx.send(got) {
                Self::give_back(g, &w.worker, got);
            }
        }
        kept.append(&mut g.waiting);
        g.waiting = kept;
    }

    /// Undoes the lease of `tasks` to `worker`, which never got them: they were queued
    /// (duplicates of stragglers too), and go back to the front of the queue, at no cost.
    fn give_back(g: &mut Inner, worker: &str, tasks: Vec<Leased>) {
        for t in tasks.into_iter().rev() {
            let Some(e) = g.tasks.get_mut(&t.task_id) else {
                continue;
            };
            e.running
                .retain(|r| !(r.attempt == t.attempt && r.worker == worker));
            if !e.queued {
                e.queued = true;
                g.queue.push_front(t.task_id);
            }
        }
    }

    /// Renews the leases of `running`; returns the attempts to cancel, or `None` if the
    /// worker is unknown.
    pub fn heartbeat(&self, worker: &str, running: &[(String, u32)]) -> Option<Vec<(String, u32)>> {
        let mut g = self.lock();
        let now = clock();
        g.workers.get_mut(worker)?.last_seen = now;
        let ttl = self.config.lease_ttl;
        let mut cancel: Vec<(String, u32)> = g
            .cancels
            .remove(worker)
            .map(|s| s.into_iter().collect())
            .unwrap_or_default();
        for (id, attempt) in running {
            match g.tasks.get_mut(id) {
                Some(e) => match e
                    .running
                    .iter_mut()
                    .find(|r| r.attempt == *attempt && r.worker == worker)
                {
                    Some(r) => r.expires = now + ttl,
                    None => cancel.push((id.clone(), *attempt)),
                },
                None => cancel.push((id.clone(), *attempt)),
            }
        }
        cancel.sort();
        cancel.dedup();
        Some(cancel)
    }

    /// A worker's report. Returns whether the result was used.
    pub fn complete(
        &self,
        worker: &str,
        task: &str,
        attempt: u32,
        outcome: Result<TaskOutput, (FailureKind, String)>,
    ) -> bool {
        self.complete_acked(worker, task, attempt, outcome).0
    }

    /// [`complete`](Self::complete), with a receiver that resolves once the driver has
    /// stored the result (the report is acknowledged only then).
    pub fn complete_acked(
        &self,
        worker: &str,
        task: &str,
        attempt: u32,
        outcome: Result<TaskOutput, (FailureKind, String)>,
    ) -> (bool, Option<oneshot::Receiver<()>>) {
        let mut g = self.lock();
        if let Some(w) = g.workers.get_mut(worker) {
            w.last_seen = clock();
        }
        let Some(e) = g.tasks.get_mut(task) else {
            return (false, None); // finished already (a duplicate lost the race), or cancelled
        };
        let Some(pos) = e
            .running
            .iter()
            .position(|r| r.attempt == attempt && r.worker == worker)
        else {
            return (false, None);
        };
        let run = e.running.remove(pos);
        let outcome = match outcome {
            Ok(output) => match e.spec.check_output(&output) {
                Ok(()) => Ok(output),
                Err(why) => {
                    tracing::warn!(%worker, %task, "answer refused: {why}");
                    e.failures += 1;
                    e.last_failure = format!("refused answer from {worker}: {why}");
                    e.excluded.insert(worker.to_string());
                    g.counters.results_refused += 1;
                    self.retry_or_fail(&mut g, task);
                    return (false, None);
                }
            },
            Err(f) => Err(f),
        };
        match outcome {
            Ok(output) => {
                let elapsed = clock().duration_since(run.started).as_secs_f64();
                let kind = e.spec.kind();
                let evaluations = match (&*e.spec, &output) {
                    (TaskSpec::Eval { params, .. }, _)
                    | (TaskSpec::Residuals { params, .. }, _)
                    | (TaskSpec::Stencil { params, .. }, _) => (params.len() / NUM_PARAMS) as u64,
                    (TaskSpec::Jacobian { .. }, _) => 1,
                    (_, TaskOutput::Guess(r)) => r.evaluations,
                    _ => 0,
                };
                self.latency.observe(elapsed);
                let others: Vec<(String, u32)> = e
                    .running
                    .iter()
                    .map(|r| (r.worker.clone(), r.attempt))
                    .collect();
                let e = g.tasks.remove(task).expect("present");
                let (ack_tx, ack_rx) = oneshot::channel();
                let ack = match e.reply {
                    Some(tx) => tx
                        .send(Ok((output, Ack(Some(ack_tx)))))
                        .is_ok()
                        .then_some(ack_rx),
                    None => None,
                };
                for (w, a) in others {
                    g.cancels
                        .entry(w)
                        .or_default()
                        .insert((task.to_string(), a));
                }
                let d = &mut g.durations[kind.index()];
                d.push_back(elapsed);
                if d.len() > 200 {
                    d.pop_front();
                }
                if let Some(w) = g.workers.get_mut(worker) {
                    w.tasks_done += 1;
                    w.evaluations += evaluations;
                }
                let c = &mut g.counters;
                c.tasks_done += 1;
                c.evaluations += evaluations;
                c.latency_sum += elapsed;
                c.latency_count += 1;
                (true, ack)
            }
            Err((kind, message)) => {
                if kind == FailureKind::Cancelled {
                    // The worker stopped it on its own (a drain): not a failure of the task,
                    // which goes back to the queue unless another attempt runs it.
                    if e.running.is_empty() && !e.queued {
                        e.queued = true;
                        g.queue.push_front(task.to_string());
                        self.dispatch(&mut g);
                    }
                    return (true, None);
                }
                if !kind.retryable() {
                    // One worker's verdict is not final: it may be the worker that is broken.
                    // Invalid for two of them, the input is.
                    e.invalid_from.insert(worker.to_string());
                    e.excluded.insert(worker.to_string());
                    if e.invalid_from.len() >= 2 {
                        let workers = e.invalid_from.len();
                        let e = g.tasks.remove(task).expect("present");
                        g.counters.tasks_failed += 1;
                        if let Some(tx) = e.reply {
                            let _ = tx.send(Err(TaskError::InvalidInput { workers, message }));
                        }
                        return (true, None);
                    }
                    e.failures += 1;
                    e.last_failure = format!("InvalidInput from {worker}: {message}");
                    self.retry_or_fail(&mut g, task);
                    return (true, None);
                }
                e.failures += 1;
                e.last_failure = format!("{kind:?}: {message}");
                self.retry_or_fail(&mut g, task);
                (true, None)
            }
        }
    }

    /// After a failed attempt: queue again if attempts remain and none is running.
    fn retry_or_fail(&self, g: &mut Inner, task: &str) {
        let max = self.config.max_attempts;
        let Some(e) = g.tasks.get_mut(task) else {
            return;
        };
        if e.failures >= max {
            let e = g.tasks.remove(task).expect("present");
            g.counters.tasks_failed += 1;
            if let Some(tx) = e.reply {
                let _ = tx.send(Err(TaskError::Exhausted {
                    attempts: e.failures,
                    last: e.last_failure,
                }));
            }
        } else if e.running.is_empty() && !e.queued {
            e.queued = true;
            g.queue.push_front(task.to_string());
            g.counters.attempts_retried += 1;
            self.dispatch(g);
        }
    }

    /// Drops every task of `job`: their awaiting drivers get `Cancelled`, the workers
    /// running them are told to stop, and tasks the job submits later are refused the same
    /// way (so that every driver of the job stops) until [`reopen_job`](Self::reopen_job).
    pub fn cancel_job(&self, job: &str) {
        let mut g = self.lock();
        g.closed_jobs.insert(job.to_string());
        let mut ids: Vec<String> = g
            .tasks
            .iter()
            .filter(|(_, e)| e.job_id == job)
            .map(|(k, _)| k.clone())
            .collect();
        ids.sort();
        for id in ids {
            let e = g.tasks.remove(&id).expect("present");
            for r in &e.running {
                g.cancels
                    .entry(r.worker.clone())
                    .or_default()
                    .insert((id.clone(), r.attempt));
            }
            if let Some(tx) = e.reply {
                let _ = tx.send(Err(TaskError::Cancelled));
            }
        }
    }

    /// Lets `job` submit tasks again (its drivers are started anew).
    pub fn reopen_job(&self, job: &str) {
        self.lock().closed_jobs.remove(job);
    }

    /// Seconds since the last worker was seen while work waits (0: workers are alive, or
    /// nothing waits).
    pub fn no_worker_seconds(&self) -> f64 {
        self.lock()
            .no_workers_since
            .map_or(0.0, |t| clock().duration_since(t).as_secs_f64())
    }

    /// Periodic housekeeping: lost leases and workers, stragglers, the no-worker warning.
    pub fn tick(&self) {
        let mut g = self.lock();
        let now = clock();
        let ttl = self.config.lease_ttl;
        // Workers not seen for a lease time are gone; so are their leases.
        let gone: Vec<String> = g
            .workers
            .iter()
            .filter(|(_, w)| now.duration_since(w.last_seen) > ttl)
            .map(|(k, _)| k.clone())
            .collect();
        for w in &gone {
            g.workers.remove(w);
            g.cancels.remove(w);
        }
        // Their waiting leases are told to register again.
        g.waiting.retain(|w| !gone.contains(&w.worker));
        // Expired leases (the worker's or just the task's).
        let mut failed: Vec<String> = Vec::new();
        for (id, e) in g.tasks.iter_mut() {
            let before = e.running.len();
            e.running
                .retain(|r| r.expires > now && !gone.contains(&r.worker));
            let lost = before - e.running.len();
            if lost > 0 {
                e.failures += lost as u32;
                e.last_failure = "WorkerLost: lease expired".into();
                failed.push(id.clone());
            }
        }
        failed.sort();
        for id in failed {
            self.retry_or_fail(&mut g, &id);
        }
        // Stragglers: run again elsewhere once well past the median of their kind.
        let medians: Vec<Option<f64>> = g
            .durations
            .iter()
            .map(|d| {
                if d.len() < 5 {
                    return None;
                }
                let mut v: Vec<f64> = d.iter().copied().collect();
                v.sort_by(f64::total_cmp);
                Some(v[v.len() / 2])
            })
            .collect();
        let factor = self.config.speculation_factor;
        let live = g.workers.len();
        let mut again = Vec::new();
        for (id, e) in g.tasks.iter_mut() {
            if e.speculated || e.queued || e.running.len() != 1 || live < 2 {
                continue;
            }
            if let Some(m) = medians[e.spec.kind().index()] {
                let age = now.duration_since(e.running[0].started).as_secs_f64();
                if age > factor * m.max(0.05) {
                    e.speculated = true;
                    e.queued = true;
                    again.push(id.clone());
                }
            }
        }
        again.sort();
        for id in again {
            g.queue.push_back(id);
            g.counters.attempts_speculative += 1;
        }
        self.dispatch(&mut g);
        // No worker at all while work waits: warn after the grace; the work waits.
        if g.workers.is_empty() && !g.tasks.is_empty() {
            let since = *g.no_workers_since.get_or_insert(now);
            let grace = self.config.no_worker_grace;
            if now.duration_since(since) >= grace && !g.warned_no_workers {
                g.warned_no_workers = true;
                tracing::warn!(
                    tasks = g.tasks.len(),
                    "no worker alive for {grace:?}; the work waits for one"
                );
            }
        } else {
            g.no_workers_since = None;
            g.warned_no_workers = false;
        }
    }

    pub fn snapshot(&self) -> Snapshot {
        let g = self.lock();
        let now = clock();
        Snapshot {
            queued: g.tasks.values().filter(|e| e.queued).count(),
            running: g.tasks.values().filter(|e| !e.running.is_empty()).count(),
            workers: g
                .workers
                .iter()
                .map(|(id, w)| {
                    (
                        id.clone(),
                        w.name.clone(),
                        w.slots,
                        now.duration_since(w.last_seen).as_secs_f64(),
                    )
                })
                .collect(),
            counters: g.counters.clone(),
        }
    }

    /// The live workers with what they run and have run, by id.
    pub fn workers(&self) -> Vec<WorkerView> {
        let g = self.lock();
        let now = clock();
        let mut running: HashMap<&str, usize> = HashMap::new();
        for e in g.tasks.values() {
            for r in &e.running {
                *running.entry(r.worker.as_str()).or_default() += 1;
            }
        }
        let mut v: Vec<WorkerView> = g
            .workers
            .iter()
            .map(|(id, w)| WorkerView {
                id: id.clone(),
                name: w.name.clone(),
                slots: w.slots,
                running: running.get(id.as_str()).copied().unwrap_or(0),
                tasks_done: w.tasks_done,
                evaluations: w.evaluations,
                last_seen_seconds: now.duration_since(w.last_seen).as_secs_f64(),
                up_seconds: now.duration_since(w.registered).as_secs_f64(),
            })
            .collect();
        v.sort_by(|a, b| a.id.cmp(&b.id));
        v
    }

    pub fn live_workers(&self) -> usize {
        self.lock().workers.len()
    }
}

/// The scheduler's clock: tokio's, so that a runtime with paused time simulates it.
fn clock() -> Instant {
    tokio::time::Instant::now().into_std()
}

/// A short id that differs between two starts of a coordinator (time and process).
fn new_epoch() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    h.write_u32(std::process::id());
    format!("{:08x}", h.finish() as u32)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eval() -> TaskSpec {
        TaskSpec::Eval {
            context: "h".into(),
            params: vec![1.0; NUM_PARAMS],
        }
    }

    fn done() -> Result<TaskOutput, (FailureKind, String)> {
        Ok(TaskOutput::Eval(vec![0.5]))
    }

    #[test]
    fn a_straggler_runs_again_elsewhere_and_the_first_result_wins() {
        let s = Scheduler::new(SchedulerConfig {
            speculation_factor: 2.0,
            ..SchedulerConfig::default()
        });
        let a = s.register("a", 1);
        let b = s.register("b", 1);
        // Five quick tasks set the median.
        for _ in 0..5 {
            let mut rx = s.submit("j", eval());
            let t = s.try_lease(&a, 1).unwrap().pop().unwrap();
            assert!(s.complete(&a, &t.task_id, t.attempt, done()));
            assert!(rx.try_recv().unwrap().is_ok());
        }
        let mut rx = s.submit("j", eval());
        let slow = s.try_lease(&a, 1).unwrap().pop().unwrap();
        std::thread::sleep(Duration::from_millis(150));
        s.tick();
        // The same task, attempt 1, goes to the other worker (never back to `a`).
        assert!(s.try_lease(&a, 1).unwrap().is_empty());
        let dup = s.try_lease(&b, 1).unwrap().pop().unwrap();
        assert_eq!(
            (dup.task_id.as_str(), dup.attempt),
            (slow.task_id.as_str(), 1)
        );
        assert!(s.complete(&b, &dup.task_id, dup.attempt, done()));
        assert!(matches!(rx.try_recv(), Ok(Ok((TaskOutput::Eval(_), _)))));
        // The loser is told to stop, and its late result is not used.
        let cancel = s
            .heartbeat(&a, &[(slow.task_id.clone(), slow.attempt)])
            .unwrap();
        assert_eq!(cancel, vec![(slow.task_id.clone(), 0)]);
        assert!(!s.complete(&a, &slow.task_id, slow.attempt, done()));
        assert_eq!(s.snapshot().counters.attempts_speculative, 1);
    }

    #[test]
    fn only_infrastructure_failures_are_retried_and_a_bounded_number_of_times() {
        let s = Scheduler::new(SchedulerConfig::default());
        let w = s.register("w", 1);
        let mut rx = s.submit("j", eval());
        for k in 0..3 {
            let t = s.try_lease(&w, 1).unwrap().pop().expect("queued again");
            assert_eq!(t.attempt, k);
            s.complete(
                &w,
                &t.task_id,
                t.attempt,
                Err((FailureKind::Internal, "boom".into())),
            );
        }
        match rx.try_recv() {
            Ok(Err(TaskError::Exhausted { attempts: 3, .. })) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn invalid_input_is_final_only_when_two_workers_say_so() {
        let s = Scheduler::new(SchedulerConfig::default());
        let a = s.register("a", 1);
        let b = s.register("b", 1);
        let mut rx = s.submit("j", eval());
        let t = s.try_lease(&a, 1).unwrap().pop().unwrap();
        s.complete(
            &a,
            &t.task_id,
            t.attempt,
            Err((FailureKind::InvalidInput, "bad".into())),
        );
        assert!(rx.try_recv().is_err(), "one worker's verdict is not final");
        // Not back to `a` while `b` is alive.
        assert!(s.try_lease(&a, 1).unwrap().is_empty());
        let t = s
            .try_lease(&b, 1)
            .unwrap()
            .pop()
            .expect("retried elsewhere");
        s.complete(
            &b,
            &t.task_id,
            t.attempt,
            Err((FailureKind::InvalidInput, "bad".into())),
        );
        assert!(matches!(
            rx.try_recv(),
            Ok(Err(TaskError::InvalidInput { workers: 2, .. }))
        ));
        assert!(s.try_lease(&a, 1).unwrap().is_empty());
        assert!(s.try_lease(&b, 1).unwrap().is_empty());
    }

    #[test]
    fn a_refused_answer_is_retried_on_another_worker() {
        let s = Scheduler::new(SchedulerConfig::default());
        let bad = s.register("bad", 4);
        let good = s.register("good", 4);
        let mut rx = s.submit(
            "j",
            TaskSpec::Eval {
                context: "h".into(),
                params: vec![1.0; 3 * NUM_PARAMS],
            },
        );
        for answer in [
            vec![0.5, 0.5],                    // a count short
            vec![0.5, f64::NEG_INFINITY, 0.5], // −∞ would be PSI's best for good
            vec![0.5, f64::NAN, 0.5],
            vec![0.5, -1.0, 0.5],
        ] {
            // `bad` is the only one asking: with `good` alive, it no longer gets the task
            // after its first refused answer, so it is offered to it only once here.
            if let Some(t) = s.try_lease(&bad, 1).unwrap().pop() {
                assert!(!s.complete(&bad, &t.task_id, t.attempt, Ok(TaskOutput::Eval(answer))));
            }
            assert!(rx.try_recv().is_err());
        }
        assert_eq!(s.snapshot().counters.results_refused, 1);
        let t = s.try_lease(&good, 1).unwrap().pop().expect("queued again");
        assert_eq!(t.attempt, 1);
        let honest = vec![0.5, f64::INFINITY, 0.25]; // +∞: a diverged run, honestly
        assert!(s.complete(
            &good,
            &t.task_id,
            t.attempt,
            Ok(TaskOutput::Eval(honest.clone()))
        ));
        match rx.try_recv() {
            Ok(Ok((TaskOutput::Eval(v), _))) => assert_eq!(v, honest),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn refused_answers_count_as_failed_attempts() {
        let s = Scheduler::new(SchedulerConfig::default());
        let w = s.register("only", 1);
        let mut rx = s.submit("j", eval());
        // The only worker keeps answering with two values for one point: the task is given
        // back to it (no other is alive) and fails after the attempts allowed.
        for _ in 0..3 {
            let t = s.try_lease(&w, 1).unwrap().pop().expect("queued again");
            s.complete(
                &w,
                &t.task_id,
                t.attempt,
                Ok(TaskOutput::Eval(vec![1.0, 2.0])),
            );
        }
        match rx.try_recv() {
            Ok(Err(TaskError::Exhausted { attempts: 3, last })) => {
                assert!(last.contains("2 values for 1 points"), "{last}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_guess_result_must_be_of_the_tasks_guess_and_stage() {
        use fetalfarm_shared::job::JobSpec;
        let job = JobSpec {
            case: Some("C".into()),
            guesses: 2,
            method: "psi".into(),
            ..JobSpec::default()
        }
        .resolve()
        .unwrap();
        let psi = fetalfarm_shared::methods::psi::Psi::new(
            job.psi,
            &job.starts[1],
            &job.bounds,
            job.seed,
            1,
        );
        let r = fetalfarm_shared::methods::study::psi_result(&job, 1, &psi, 0.0);
        let spec = |guess, stage| TaskSpec::Guess {
            context: "h".into(),
            task_json: vec![],
            guess,
            stage,
        };
        let out = TaskOutput::Guess(Box::new(r.clone()));
        spec(1, Method::Psi).check_output(&out).unwrap();
        assert!(spec(0, Method::Psi).check_output(&out).is_err());
        assert!(spec(1, Method::PsiLm).check_output(&out).is_err());
        let mut bad = r.clone();
        bad.objective = f64::NEG_INFINITY;
        let e = spec(1, Method::Psi)
            .check_output(&TaskOutput::Guess(Box::new(bad)))
            .unwrap_err();
        assert_eq!(e, RefusedAnswer::Objective(f64::NEG_INFINITY), "{e}");
        let mut diverged = r;
        diverged.objective = f64::INFINITY;
        spec(1, Method::Psi)
            .check_output(&TaskOutput::Guess(Box::new(diverged)))
            .unwrap();
    }

    #[test]
    fn a_worker_holding_several_stragglers_gets_nothing_and_the_lease_returns() {
        let s = Scheduler::new(SchedulerConfig {
            speculation_factor: 2.0,
            ..SchedulerConfig::default()
        });
        let a = s.register("a", 8);
        let _b = s.register("b", 8);
        for _ in 0..5 {
            let _rx = s.submit("j", eval());
            let t = s.try_lease(&a, 1).unwrap().pop().unwrap();
            assert!(s.complete(&a, &t.task_id, t.attempt, done()));
        }
        // `a` runs three tasks past the median: all three are queued again as stragglers.
        let _rx: Vec<_> = (0..3).map(|_| s.submit("j", eval())).collect();
        assert_eq!(s.try_lease(&a, 8).unwrap().len(), 3);
        std::thread::sleep(Duration::from_millis(150));
        s.tick();
        assert_eq!(s.snapshot().counters.attempts_speculative, 3);
        // `a` asks again: every queued task is one it runs already. This used to spin for
        // ever with the scheduler locked; run it on a thread so a regression fails, not hangs.
        let s2 = s.clone();
        let a2 = a.clone();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(s2.try_lease(&a2, 8).unwrap().len());
        });
        assert_eq!(rx.recv_timeout(Duration::from_secs(30)), Ok(0));
        // The three keep their places, for `b`.
        assert_eq!(s.try_lease(&_b, 8).unwrap().len(), 3);
    }

    #[test]
    fn a_cancelled_report_puts_the_task_back_at_no_cost() {
        let s = Scheduler::new(SchedulerConfig::default());
        let w = s.register("w", 1);
        let mut rx = s.submit("j", eval());
        for k in 0..5 {
            let t = s.try_lease(&w, 1).unwrap().pop().expect("queued again");
            assert_eq!(t.attempt, k);
            s.complete(
                &w,
                &t.task_id,
                t.attempt,
                Err((FailureKind::Cancelled, "worker shut down".into())),
            );
        }
        let t = s.try_lease(&w, 1).unwrap().pop().expect("queued again");
        assert!(s.complete(&w, &t.task_id, t.attempt, done()));
        assert!(matches!(rx.try_recv(), Ok(Ok(_))));
    }

    #[test]
    fn registering_again_keeps_the_running_attempts() {
        let s = Scheduler::new(SchedulerConfig::default());
        let w = s.register("w", 2);
        let mut rx = s.submit("j", eval());
        let t = s.try_lease(&w, 1).unwrap().pop().unwrap();
        let running = [(t.task_id.clone(), t.attempt)];
        // A transient Lease error: the worker registers again, still known.
        let again = s.register_again("w", 2, &w, &running);
        assert_eq!(again, w);
        assert!(
            s.heartbeat(&again, &running).unwrap().is_empty(),
            "not cancelled"
        );
        // Forgotten meanwhile (its last_seen long ago): a new id, the lease moves with it.
        s.lock().workers.remove(&w);
        let new = s.register_again("w", 2, &w, &running);
        assert_ne!(new, w);
        assert!(
            s.heartbeat(&new, &running).unwrap().is_empty(),
            "not cancelled"
        );
        assert!(s.complete(&new, &t.task_id, t.attempt, done()));
        assert!(matches!(rx.try_recv(), Ok(Ok(_))));
        // Another worker cannot take over a lease by naming an id it does not hold.
        let _rx = s.submit("j", eval());
        let t = s.try_lease(&new, 1).unwrap().pop().unwrap();
        let thief = s.register_again("thief", 1, &new, &[(t.task_id.clone(), t.attempt)]);
        assert_ne!(thief, new);
        assert!(!s.complete(&thief, &t.task_id, t.attempt, done()));
    }

    #[test]
    fn task_ids_differ_between_two_starts() {
        let one = Scheduler::new(SchedulerConfig::default());
        let two = Scheduler::new(SchedulerConfig::default());
        let (a, b) = (one.register("w", 1), two.register("w", 1));
        let _r1 = one.submit("j", eval());
        let _r2 = two.submit("j", eval());
        let t1 = one.try_lease(&a, 1).unwrap().pop().unwrap();
        let t2 = two.try_lease(&b, 1).unwrap().pop().unwrap();
        assert_ne!(t1.task_id, t2.task_id);
        assert_ne!(a, b);
    }

    /// Polls `f` once (with a waker nobody uses): whether it finished.
    fn poll_once<F: std::future::Future>(f: &mut std::pin::Pin<Box<F>>) -> Option<F::Output> {
        let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
        match f.as_mut().poll(&mut cx) {
            std::task::Poll::Ready(v) => Some(v),
            std::task::Poll::Pending => None,
        }
    }

    fn current_thread() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap()
    }

    #[test]
    fn tasks_queued_later_are_handed_to_the_waiting_leases_in_turn() {
        current_thread().block_on(async {
            let s = Scheduler::new(SchedulerConfig::default());
            let (a, b) = (s.register("a", 8), s.register("b", 8));
            let wait = Duration::from_secs(30);
            let mut la = Box::pin(s.lease(&a, 2, wait));
            let mut lb = Box::pin(s.lease(&b, 2, wait));
            assert!(poll_once(&mut la).is_none() && poll_once(&mut lb).is_none());
            // Three tasks: the oldest lease takes two (its most), the next one the third,
            // handed over by the submission itself, with nothing left in the queue.
            let _rx = s.submit_many("j", (0..3).map(|_| eval()));
            let got_a = poll_once(&mut la).expect("handed over").unwrap();
            let got_b = poll_once(&mut lb).expect("handed over").unwrap();
            assert_eq!((got_a.len(), got_b.len()), (2, 1));
            let mut ids: Vec<&str> = got_a
                .iter()
                .chain(&got_b)
                .map(|t| t.task_id.as_str())
                .collect();
            ids.sort();
            ids.dedup();
            assert_eq!(ids.len(), 3, "no task went to both");
            assert!(s.try_lease(&b, 8).unwrap().is_empty());
            assert_eq!(s.snapshot().running, 3);
        });
    }

    #[test]
    fn a_waiting_lease_dropped_gives_back_what_it_was_handed() {
        current_thread().block_on(async {
            let s = Scheduler::new(SchedulerConfig::default());
            let (a, b) = (s.register("a", 8), s.register("b", 8));
            let mut la = Box::pin(s.lease(&a, 8, Duration::from_secs(30)));
            assert!(poll_once(&mut la).is_none());
            let mut rx = s.submit("j", eval());
            // The task was handed to `a`'s lease, whose call is dropped before it answers
            // (the worker went away): the task is queued again, at no cost.
            drop(la);
            assert_eq!(s.lock().waiting.len(), 0);
            let t = s.try_lease(&b, 8).unwrap().pop().expect("given back");
            assert!(s.complete(&b, &t.task_id, t.attempt, done()));
            assert!(matches!(rx.try_recv(), Ok(Ok(_))));
            assert_eq!(s.snapshot().counters.attempts_retried, 0);
            // A lease that waits in vain withdraws: nothing is handed to it afterwards.
            let none = s.lease(&a, 8, Duration::from_millis(20)).await.unwrap();
            assert!(none.is_empty());
            assert_eq!(s.lock().waiting.len(), 0);
            let _rx = s.submit("j", eval());
            assert_eq!(s.try_lease(&b, 8).unwrap().len(), 1);
        });
    }

    #[test]
    fn a_waiting_lease_of_a_forgotten_worker_is_told_to_register_again() {
        current_thread().block_on(async {
            let s = Scheduler::new(SchedulerConfig {
                lease_ttl: Duration::from_millis(50),
                ..SchedulerConfig::default()
            });
            let a = s.register("a", 8);
            let mut la = Box::pin(s.lease(&a, 8, Duration::from_secs(30)));
            assert!(poll_once(&mut la).is_none());
            std::thread::sleep(Duration::from_millis(80));
            s.tick();
            assert!(poll_once(&mut la).expect("answered").is_none());
        });
    }

    #[test]
    fn a_lost_lease_requeues_the_task() {
        let s = Scheduler::new(SchedulerConfig {
            lease_ttl: Duration::from_millis(50),
            ..SchedulerConfig::default()
        });
        let a = s.register("a", 1);
        let _rx = s.submit("j", eval());
        let t = s.try_lease(&a, 1).unwrap().pop().unwrap();
        std::thread::sleep(Duration::from_millis(80));
        s.tick();
        // Worker `a` is gone; a new one gets the task as attempt 1.
        assert!(s.try_lease(&a, 1).is_none());
        let b = s.register("b", 1);
        let again = s.try_lease(&b, 1).unwrap().pop().unwrap();
        assert_eq!((again.task_id, again.attempt), (t.task_id, 1));
    }
}
