//! Job drivers: one async task per job turns its method into tasks. PSI runs here, as the
//! ask/tell machine it is: each block is cut into evaluation tasks, their values told back,
//! the state stored; the LM stage of a guess is one task. All guesses of a job advance at
//! once, so that every worker has work.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fetalfarm_shared::job::{Job, JobLimits, JobSpec, Method};
use fetalfarm_shared::methods::psi::Psi;
use fetalfarm_shared::methods::study::{GuessTask, RunResult, psi_result};
use fetalfarm_shared::report::study::{Study, guess_pi_spread};
use fetalfarm_shared::{NUM_PARAMS, farm_context};
use sha2::{Digest, Sha256};
use tokio::sync::broadcast;

use super::scheduler::{Ack, Scheduler, SchedulerConfig, TaskError, TaskOutput, TaskSpec};
use super::store::{JobRow, JobState, Store};

/// Settings of a coordinator.
#[derive(Debug, Clone, Copy)]
pub struct FarmConfig {
    pub scheduler: SchedulerConfig,
    /// Parameter vectors per evaluation task.
    pub piece: usize,
    /// Largest accepted job spec, bytes.
    pub max_spec_bytes: usize,
    /// Largest accepted targets CSV, bytes.
    pub max_targets_bytes: usize,
    /// What one job may ask for.
    pub limits: JobLimits,
    /// Restarts of a job's drivers after infrastructure failures before it is parked.
    pub max_restarts: u32,
    /// Wait before the n-th restart: n times this.
    pub restart_delay: Duration,
    /// Longest wait between two tries of a failed store write.
    pub store_retry_max: Duration,
}

impl Default for FarmConfig {
    fn default() -> Self {
        Self {
            scheduler: SchedulerConfig::default(),
            piece: 50,
            max_spec_bytes: 64 << 10,
            max_targets_bytes: 16 << 20,
            limits: JobLimits::default(),
            max_restarts: 3,
            restart_delay: Duration::from_secs(2),
            store_retry_max: Duration::from_secs(5),
        }
    }
}

/// A progress event of a job.
#[derive(Debug, Clone)]
pub struct Event {
    pub job_id: String,
    pub guess: u32,
    pub method: Method,
    pub fraction: f64,
    pub best: f64,
    pub stage_finished: bool,
    /// The job reached a final state.
    pub job_finished: bool,
}

/// The coordinator's state: store, scheduler, running drivers.
pub struct Farm {
    pub store: Store,
    pub scheduler: Arc<Scheduler>,
    pub config: FarmConfig,
    pub events: broadcast::Sender<Event>,
    /// Per running job: wall-clock start in this process, to add to its stored seconds.
    running: Mutex<HashMap<String, Instant>>,
    /// Store writes that failed and were tried again.
    pub store_write_failures: std::sync::atomic::AtomicU64,
}

/// Content hash of a blob.
pub fn blob_hash(data: &[u8]) -> String {
    hex::encode(Sha256::digest(data))
}

impl Farm {
    /// Opens the store and resumes every unfinished job.
    pub fn start(store: Store, config: FarmConfig) -> Arc<Self> {
        let (events, _) = broadcast::channel(4096);
        let farm = Arc::new(Self {
            store,
            scheduler: Scheduler::new(config.scheduler),
            config,
            events,
            running: Mutex::new(HashMap::new()),
            store_write_failures: Default::default(),
        });
        let f = farm.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(200));
            loop {
                tick.tick().await;
                f.scheduler.tick();
            }
        });
        match farm.store.unfinished() {
            Ok(jobs) => {
                for j in jobs {
                    match j {
                        Ok(j) => farm.resume(j),
                        Err((id, e)) => {
                            farm.park(&id, &format!("its stored row cannot be read: {e}"))
                        }
                    }
                }
            }
            Err(e) => tracing::error!("cannot read unfinished jobs: {e}"),
        }
        farm
    }

    /// Resumes a stored job, or parks it if it is beyond this coordinator's caps (so that a
    /// job that would exhaust the memory cannot crash every start).
    fn resume(self: &Arc<Self>, j: JobRow) {
        if let Err(e) = self.config.limits.check_job(&j.job) {
            self.park(&j.id, &e.to_string());
            return;
        }
        tracing::info!(job = %j.id, "resuming");
        self.clone().spawn_driver(j.id.clone(), Arc::new(j.job));
    }

    /// Parks a job with its reason: it is not run, and says why.
    fn park(&self, id: &str, reason: &str) {
        tracing::warn!(job = %id, "parked: {reason}");
        if let Err(e) = self.store.set_state(id, JobState::Parked, reason) {
            tracing::error!(job = %id, "cannot park: {e}");
        }
    }

    /// Checks and stores a job, starts its driver, and returns its id. The job is durable
    /// before this returns.
    pub fn submit(
        self: &Arc<Self>,
        spec_toml: &str,
        truth: Option<&str>,
        targets: Option<&str>,
    ) -> Result<String, String> {
        // Recordings travel inside the spec and count against the targets' limit.
        if spec_toml.len() > self.config.max_spec_bytes + self.config.max_targets_bytes {
            return Err(format!(
                "job field `job`: the spec is {} bytes, more than {}",
                spec_toml.len(),
                self.config.max_spec_bytes
            ));
        }
        if targets.is_some_and(|t| t.len() > self.config.max_targets_bytes) {
            return Err(format!(
                "job field `targets`: more than {} bytes",
                self.config.max_targets_bytes
            ));
        }
        let spec: JobSpec =
            toml::from_str(spec_toml).map_err(|e| format!("job field `job`: {e}"))?;
        let recorded: usize = spec
            .recordings
            .iter()
            .filter_map(|r| r.content.as_ref().map(String::len))
            .sum();
        if recorded > self.config.max_targets_bytes {
            return Err(format!(
                "job field `recording`: more than {} bytes of recordings",
                self.config.max_targets_bytes
            ));
        }
        if spec_toml.len() - recorded.min(spec_toml.len()) > self.config.max_spec_bytes {
            return Err(format!(
                "job field `job`: the spec is {} bytes, more than {}",
                spec_toml.len() - recorded,
                self.config.max_spec_bytes
            ));
        }
        let job = spec
            .resolve_limited(&self.config.limits, truth, targets)
            .map_err(|e| e.to_string())?;
        let id = new_job_id();
        self.store
            .insert_job(&id, spec_toml, &job)
            .map_err(|e| format!("store: {e}"))?;
        self.clone().spawn_driver(id.clone(), Arc::new(job));
        Ok(id)
    }

    pub fn cancel(&self, id: &str) -> Result<(), String> {
        let row = self
            .store
            .job(id)
            .map_err(|e| e.to_string())?
            .ok_or("no such job")?;
        if row.state.is_final() {
            return Ok(());
        }
        self.store
            .set_state(id, JobState::Cancelled, "cancelled by the user")
            .map_err(|e| e.to_string())?;
        self.scheduler.cancel_job(id);
        Ok(())
    }

    /// Seconds the job has run, this process included.
    pub fn seconds(&self, row: &JobRow) -> f64 {
        let live = self
            .running
            .lock()
            .expect("no panics")
            .get(&row.id)
            .map_or(0.0, |t| t.elapsed().as_secs_f64());
        row.seconds + live
    }

    /// The study of a job, as `fetalfarm run` would write it.
    pub fn study(&self, row: &JobRow) -> Result<Study, String> {
        let runs = self.store.results(&row.id).map_err(|e| e.to_string())?;
        let threads = self
            .scheduler
            .snapshot()
            .workers
            .iter()
            .map(|w| w.2 as usize)
            .sum::<usize>()
            .max(1);
        let local = std::thread::available_parallelism().map_or(1, |n| n.get());
        Ok(Study {
            pi_spread: guess_pi_spread(&row.job, 1),
            posteriors: fetalfarm_shared::methods::posterior::of_runs(&row.job, &runs, local),
            job: row.job.clone(),
            runs,
            wall_seconds: self.seconds(row),
            threads,
        })
    }

    fn spawn_driver(self: Arc<Self>, id: String, job: Arc<Job>) {
        tokio::spawn(async move {
            let t0 = Instant::now();
            self.running
                .lock()
                .expect("no panics")
                .insert(id.clone(), t0);
            // A failure of the infrastructure (tasks that kept failing, the store) stops
            // every driver of the job and starts them again from the store, a few times;
            // then the job is parked with the reason, not retried for ever.
            let mut restarts = 0;
            let outcome = loop {
                self.scheduler.reopen_job(&id);
                match self.drive(&id, &job).await {
                    Err(DriveError::Transient(e)) if !self.is_cancelled(&id).await => {
                        self.scheduler.cancel_job(&id);
                        restarts += 1;
                        if restarts > self.config.max_restarts {
                            break Err(DriveError::Transient(format!(
                                "{e} (after {} restarts)",
                                self.config.max_restarts
                            )));
                        }
                        tracing::warn!(job = %id, restarts, "driver failed, restarting: {e}");
                        tokio::time::sleep(self.config.restart_delay * restarts).await;
                    }
                    other => break other,
                }
            };
            self.running.lock().expect("no panics").remove(&id);
            let seconds = t0.elapsed().as_secs_f64();
            self.write("seconds", {
                let id = id.clone();
                move |s| s.add_seconds(&id, seconds)
            })
            .await;
            if self.is_cancelled(&id).await {
                tracing::info!(job = %id, "cancelled");
            } else {
                let (state, error) = match &outcome {
                    Ok(()) => (JobState::Done, String::new()),
                    Err(DriveError::Final(e)) => (JobState::Failed, e.clone()),
                    Err(DriveError::Transient(e)) => (JobState::Parked, e.clone()),
                    Err(DriveError::Stopped) => (JobState::Running, String::new()),
                };
                if outcome.is_err() {
                    self.scheduler.cancel_job(&id);
                }
                if !matches!(outcome, Err(DriveError::Stopped)) {
                    self.write("final state", {
                        let (id, error) = (id.clone(), error.clone());
                        move |s| s.set_state(&id, state, &error)
                    })
                    .await;
                }
                match state {
                    JobState::Done => tracing::info!(job = %id, seconds, "done"),
                    JobState::Parked => tracing::warn!(job = %id, "parked: {error}"),
                    JobState::Failed => tracing::warn!(job = %id, "failed: {error}"),
                    _ => {}
                }
            }
            let _ = self.events.send(Event {
                job_id: id,
                guess: 0,
                method: job.method,
                fraction: 1.0,
                best: f64::NAN,
                stage_finished: false,
                job_finished: true,
            });
        });
    }

    /// Whether the job was cancelled (or deleted).
    async fn is_cancelled(self: &Arc<Self>, id: &str) -> bool {
        let id = id.to_string();
        self.read(move |s| s.job(&id))
            .await
            .is_ok_and(|row| row.is_none_or(|r| r.state == JobState::Cancelled))
    }

    /// A store write off the async threads, retried until it is written: a full disk or a
    /// locked file is waited out (and logged), never a reason to fail the job.
    async fn write<T: Send + 'static>(
        self: &Arc<Self>,
        what: &str,
        f: impl Fn(&Store) -> rusqlite::Result<T> + Send + Sync + 'static,
    ) -> T {
        let f = Arc::new(f);
        let mut wait = Duration::from_millis(100);
        loop {
            let (me, g) = (self.clone(), f.clone());
            match tokio::task::spawn_blocking(move || g(&me.store)).await {
                Ok(Ok(v)) => return v,
                Ok(Err(e)) => {
                    self.store_write_failures
                        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    tracing::warn!("store: writing the {what} failed, retrying in {wait:?}: {e}")
                }
                Err(e) => tracing::error!("store: writing the {what} panicked: {e}"),
            }
            tokio::time::sleep(wait).await;
            wait = (wait * 2).min(self.config.store_retry_max);
        }
    }

    /// A store read off the async threads, tried a few times.
    async fn read<T: Send + 'static>(
        self: &Arc<Self>,
        f: impl Fn(&Store) -> rusqlite::Result<T> + Send + Sync + 'static,
    ) -> Result<T, DriveError> {
        let f = Arc::new(f);
        let mut last = String::new();
        for k in 0..3 {
            let (me, g) = (self.clone(), f.clone());
            match tokio::task::spawn_blocking(move || g(&me.store)).await {
                Ok(Ok(v)) => return Ok(v),
                Ok(Err(e)) => last = e.to_string(),
                Err(e) => last = e.to_string(),
            }
            tokio::time::sleep(Duration::from_millis(100 << k)).await;
        }
        Err(DriveError::Transient(format!("store: {last}")))
    }

    async fn drive(self: &Arc<Self>, id: &str, job: &Arc<Job>) -> Result<(), DriveError> {
        let context = Arc::new(farm_context(job));
        let hash = blob_hash(&context);
        self.write("objective", {
            let (hash, context) = (hash.clone(), context.clone());
            move |s| s.put_blob(&hash, &context)
        })
        .await;
        let started = {
            let id = id.to_string();
            self.read(move |s| s.start(&id)).await?
        };
        if !started {
            return Ok(()); // cancelled before it started: its final state stands
        }
        // The first guess to fail stops the others (their tasks are dropped, and new ones
        // refused), and its error is the job's.
        let first_error: Arc<Mutex<Option<DriveError>>> = Arc::default();
        let guesses = (0..job.starts.len() as u32).map(|g| {
            let me = self.clone();
            let job = job.clone();
            let hash = hash.clone();
            let id = id.to_string();
            let first_error = first_error.clone();
            tokio::spawn(async move {
                let r = me.drive_guess(&id, &job, g, &hash).await;
                if let Err(e) = &r {
                    let mut first = first_error.lock().expect("no panics");
                    if first.is_none() {
                        *first = Some(e.clone());
                        drop(first);
                        me.scheduler.cancel_job(&id);
                    }
                }
                r
            })
        });
        let handles: Vec<_> = guesses.collect();
        let mut panicked = None;
        for h in handles {
            if let Err(e) = h.await {
                panicked.get_or_insert(DriveError::Transient(format!("driver panicked: {e}")));
            }
        }
        let first = first_error.lock().expect("no panics").take();
        match first.or(panicked) {
            None => Ok(()),
            Some(e) => Err(e),
        }
    }

    async fn drive_guess(
        self: &Arc<Self>,
        id: &str,
        job: &Job,
        g: u32,
        hash: &str,
    ) -> Result<(), DriveError> {
        let result_of = |m: Method| {
            let id = id.to_string();
            move |s: &Store| s.result(&id, g, m)
        };
        let final_stage = *job.method.stages().last().expect("a stage");
        if self.read(result_of(final_stage)).await?.is_some() {
            return Ok(());
        }
        let t0 = Instant::now();
        let first_stage = job.method.stages()[0];
        let first = match self.read(result_of(first_stage)).await? {
            Some(r) => r,
            None if first_stage == Method::Enkf => {
                let (r, ack) = self
                    .run_guess_task(id, hash, GuessTask::enkf(job, g))
                    .await?;
                self.finish_stage(id, &r).await;
                ack.stored();
                r
            }
            None => {
                let stored = {
                    let id = id.to_string();
                    self.read(move |s| s.psi(&id, g)).await?
                };
                let mut psi = stored.unwrap_or_else(|| {
                    Psi::new(job.psi, &job.starts[g as usize], &job.bounds, job.seed, g)
                });
                loop {
                    // Sampling a block (IHS) and telling it are CPU work: off the async
                    // threads, so RPCs are never kept waiting behind them.
                    let (p, block) = tokio::task::spawn_blocking(move || {
                        let b = psi.ask();
                        (psi, b)
                    })
                    .await
                    .map_err(|e| DriveError::Transient(format!("PSI panicked: {e}")))?;
                    psi = p;
                    let Some(block) = block else { break };
                    let key = psi.evaluations() as u32;
                    let values = self.evaluate_block(id, g, key, &block, hash).await?;
                    psi.tell(&values);
                    self.write("PSI state", {
                        let (id, psi) = (id.to_string(), psi.clone());
                        move |s| s.save_psi(&id, g, &psi)
                    })
                    .await;
                    let _ = self.events.send(Event {
                        job_id: id.to_string(),
                        guess: g,
                        method: Method::Psi,
                        fraction: psi.progress(),
                        best: psi.best().1,
                        stage_finished: false,
                        job_finished: false,
                    });
                }
                let r = psi_result(job, g, &psi, t0.elapsed().as_secs_f64());
                self.finish_stage(id, &r).await;
                r
            }
        };
        if let Some(task) = GuessTask::after(job, &first) {
            let (r, ack) = self.run_guess_task(id, hash, task).await?;
            self.finish_stage(id, &r).await;
            ack.stored();
        }
        Ok(())
    }

    /// A per-guess stage as one task.
    async fn run_guess_task(
        &self,
        id: &str,
        hash: &str,
        task: GuessTask,
    ) -> Result<(RunResult, Ack), DriveError> {
        let json = serde_json::to_vec(&task).expect("plain data");
        let rx = self.scheduler.submit(
            id,
            TaskSpec::Guess {
                context: hash.to_string(),
                task_json: json,
                guess: task.guess,
                stage: task.stage,
            },
        );
        let out = rx.await.map_err(|_| DriveError::Stopped)?;
        match out.map_err(|e| task_error(e, task.guess, task.stage))? {
            // The scheduler checked that the answer is of this guess and stage; the store is
            // keyed by the task's own, whatever a worker says.
            (TaskOutput::Guess(mut r), ack) => {
                r.guess = task.guess;
                r.method = task.stage;
                r.start = task.start;
                Ok((*r, ack))
            }
            (TaskOutput::Eval(_), _) => Err(DriveError::Transient(
                "a worker answered a guess task with values".into(),
            )),
        }
    }

    async fn finish_stage(self: &Arc<Self>, id: &str, r: &RunResult) {
        self.write("stage result", {
            let (id, r) = (id.to_string(), r.clone());
            move |s| s.save_result(&id, &r)
        })
        .await;
        let _ = self.events.send(Event {
            job_id: id.to_string(),
            guess: r.guess,
            method: r.method,
            fraction: 1.0,
            best: r.objective,
            stage_finished: true,
            job_finished: false,
        });
    }

    /// The objective values of a PSI block: pieces already stored (before a restart) are
    /// reused, the others go out as tasks, all at once, each stored as it comes back.
    async fn evaluate_block(
        self: &Arc<Self>,
        id: &str,
        g: u32,
        key: u32,
        block: &[fetalfarm_shared::ParameterSet],
        hash: &str,
    ) -> Result<Vec<f64>, DriveError> {
        let piece = self.config.piece.max(1);
        let done: HashMap<u32, Vec<f64>> = {
            let id = id.to_string();
            self.read(move |s| s.pieces(&id, g, key)).await?
        }
        .into_iter()
        .collect();
        let mut waits = Vec::new();
        for (k, chunk) in block.chunks(piece).enumerate() {
            let k = k as u32;
            if done.get(&k).is_some_and(|v| v.len() == chunk.len()) {
                continue;
            }
            let mut params = Vec::with_capacity(chunk.len() * NUM_PARAMS);
            for ps in chunk {
                params.extend_from_slice(ps.values());
            }
            let rx = self.scheduler.submit(
                id,
                TaskSpec::Eval {
                    context: hash.to_string(),
                    params,
                },
            );
            let me = self.clone();
            let id = id.to_string();
            let n = chunk.len();
            waits.push(tokio::spawn(async move {
                let out = rx.await.map_err(|_| DriveError::Stopped)?;
                match out.map_err(|e| task_error(e, g, Method::Psi))? {
                    (TaskOutput::Eval(v), ack) if v.len() == n => {
                        let v = Arc::new(v);
                        me.write("block piece", {
                            let v = v.clone();
                            move |s| s.save_piece(&id, g, key, k, &v)
                        })
                        .await;
                        ack.stored();
                        Ok((k, Arc::try_unwrap(v).unwrap_or_else(|v| (*v).clone())))
                    }
                    _ => Err(DriveError::Transient(
                        "a worker returned the wrong number of values".into(),
                    )),
                }
            }));
        }
        let mut values: HashMap<u32, Vec<f64>> = done;
        let mut first_error = None;
        for w in waits {
            match w.await {
                Ok(Ok((k, v))) => {
                    values.insert(k, v);
                }
                Ok(Err(e)) => {
                    first_error.get_or_insert(e);
                }
                Err(e) => {
                    first_error.get_or_insert(DriveError::Transient(format!("panicked: {e}")));
                }
            }
        }
        if let Some(e) = first_error {
            return Err(e);
        }
        let mut out = Vec::with_capacity(block.len());
        for k in 0..block.len().div_ceil(piece) as u32 {
            out.extend_from_slice(&values[&k]);
        }
        Ok(out)
    }
}

/// How a driver stopped short of the end.
#[derive(Debug, Clone)]
enum DriveError {
    /// The job itself is at fault (its input is invalid for two workers): it fails.
    Final(String),
    /// The infrastructure failed (tasks kept failing, the store): start again from the
    /// store, then park.
    Transient(String),
    /// Its tasks were dropped: cancelled, or the coordinator is shutting down.
    Stopped,
}

impl std::fmt::Display for DriveError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Final(e) | Self::Transient(e) => f.write_str(e),
            Self::Stopped => f.write_str("stopped"),
        }
    }
}

fn task_error(e: TaskError, g: u32, m: Method) -> DriveError {
    let msg = format!("guess {g}, {}: {e}", m.name());
    match e {
        TaskError::InvalidInput { .. } => DriveError::Final(msg),
        TaskError::Exhausted { .. } => DriveError::Transient(msg),
        TaskError::Cancelled => DriveError::Stopped,
    }
}

fn new_job_id() -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros());
    let n = N.fetch_add(1, Ordering::Relaxed);
    let h = blob_hash(format!("{t}-{n}-{}", std::process::id()).as_bytes());
    format!("j{}", &h[..12])
}
