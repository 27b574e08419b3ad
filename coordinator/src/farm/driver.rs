//! Job drivers: one async task per job turns its method into tasks. Each guess runs its
//! `methods::driver::GuessDriver` here: a PSI block, LM's Jacobian runs and trial steps are
//! cut into tasks, their values told back, the state stored; the EnKF stage of a guess is
//! one task. All guesses of a job advance at once, so that every worker has work.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fetalfarm_shared::fit::jacobian::Jacobian;
use fetalfarm_shared::job::{Job, JobError, JobLimits, JobSpec, Method};
use fetalfarm_shared::methods::driver::{GuessDriver, Reply, Request, Step};
use fetalfarm_shared::methods::lm::{LmAnswer, LmAsk};
use fetalfarm_shared::methods::study::{GuessTask, Progress, RunResult};
use fetalfarm_shared::report::study::{Study, guess_pi_spread};
use fetalfarm_shared::{NUM_PARAMS, farm_context, limits};
use sha2::{Digest, Sha256};
use tokio::sync::broadcast;

use super::scheduler::{Ack, Scheduler, SchedulerConfig, TaskError, TaskOutput, TaskSpec};
use super::store::{JobRow, JobState, Piece, Store, StoreError};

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
    /// Jobs one user may have queued or running at once (`None`: no quota).
    pub max_running_jobs: Option<usize>,
    /// Finished jobs (done, failed, cancelled) are deleted this long after they finished
    /// (`None`: kept until deleted by hand).
    pub retention: Option<Duration>,
    /// How often the store is checked for damage (`PRAGMA quick_check`) while serving, on
    /// top of the check when the coordinator starts (`None`: only then).
    pub integrity_check: Option<Duration>,
    /// Store work and the drivers' CPU work (PSI's sampling, LM's tells) run on the async
    /// task that needs them, not on the blocking pool, and block pieces are written by
    /// their drivers, not by the piece writer's thread: the whole farm runs on the threads
    /// of its runtime. Only for the deterministic simulation (`coordinator/tests/sim/`),
    /// whose single thread and simulated clock then see every step in an order that the
    /// events alone fix; never for serving, where a store write would hold up the RPCs.
    pub inline_blocking: bool,
}

/// Jobs one user may have queued or running at once, unless set.
pub const DEFAULT_MAX_RUNNING_JOBS: usize = 10;

/// How often the retention sweep runs.
const RETENTION_SWEEP: Duration = Duration::from_secs(3600);

/// How often the store is checked for damage, unless set: hourly. A check reads the whole
/// file once, on a connection of its own, without holding up the coordinator's writes
/// (docs/OPERATIONS.md has its cost).
pub const DEFAULT_INTEGRITY_CHECK: Duration = Duration::from_secs(3600);

impl Default for FarmConfig {
    fn default() -> Self {
        Self {
            scheduler: SchedulerConfig::default(),
            piece: limits::PIECE_RUNS,
            max_spec_bytes: limits::MAX_SPEC_BYTES,
            max_targets_bytes: limits::MAX_TARGETS_BYTES,
            limits: JobLimits::default(),
            max_restarts: limits::DRIVER_RESTARTS,
            restart_delay: limits::RESTART_DELAY,
            store_retry_max: limits::STORE_RETRY_MAX,
            max_running_jobs: Some(DEFAULT_MAX_RUNNING_JOBS),
            retention: None,
            integrity_check: Some(DEFAULT_INTEGRITY_CHECK),
            inline_blocking: false,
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
    /// An LM stage's progress.
    pub lm: Option<LmEvent>,
}

/// Where an LM stage is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmEvent {
    /// Jacobians so far, and the budget.
    pub iteration: u32,
    pub max_iterations: u32,
    /// The damping λ.
    pub lambda: f64,
}

/// The coordinator's state: store, scheduler, running drivers.
pub struct Farm {
    pub store: Arc<Store>,
    /// The piece writer's queue (see [`piece_writer`]).
    pieces: std::sync::mpsc::Sender<PieceWrite>,
    pub scheduler: Arc<Scheduler>,
    pub config: FarmConfig,
    pub events: broadcast::Sender<Event>,
    /// Per running job: wall-clock start in this process, to add to its stored seconds.
    running: Mutex<HashMap<String, Instant>>,
    /// Store writes that failed and were tried again.
    pub store_write_failures: std::sync::atomic::AtomicU64,
}

/// Why a job was not deleted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeleteError {
    #[error("no such job")]
    NotFound,
    #[error("the job is {0}: cancel it first")]
    Running(&'static str),
    #[error("store: {0}")]
    Store(String),
}

/// Content hash of a blob.
pub fn blob_hash(data: &[u8]) -> String {
    hex::encode(Sha256::digest(data))
}

impl Farm {
    /// Checks the store for damage and, if it is sound, resumes every unfinished job. A
    /// damaged store is served as it is, for its jobs to be seen, but nothing is resumed or
    /// accepted ([`Store::damage`]).
    pub fn start(store: Store, config: FarmConfig) -> Arc<Self> {
        let (events, _) = broadcast::channel(4096);
        let store = Arc::new(store);
        let (pieces, queue) = std::sync::mpsc::channel();
        if config.inline_blocking {
            drop(queue); // no writer: each piece is written by its driver (`save_piece`)
        } else {
            let store = store.clone();
            std::thread::Builder::new()
                .name("piece-writer".into())
                .spawn(move || piece_writer(&store, &queue))
                .expect("a thread for the piece writer");
        }
        let farm = Arc::new(Self {
            store,
            pieces,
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
        if let Some(keep) = config.retention {
            let f = farm.clone();
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(RETENTION_SWEEP.min(keep));
                loop {
                    tick.tick().await;
                    let g = f.clone();
                    match tokio::task::spawn_blocking(move || g.delete_finished_before(keep)).await
                    {
                        Ok(Ok(ids)) if !ids.is_empty() => tracing::info!(
                            deleted = ids.len(),
                            "retention: deleted jobs finished more than {keep:?} ago"
                        ),
                        Ok(Ok(_)) => {}
                        Ok(Err(e)) => tracing::warn!("retention: {e}"),
                        Err(e) => tracing::error!("retention: {e}"),
                    }
                }
            });
        }
        {
            // Damage found (by a check, or by SQLite under any read or write) stops every
            // driver: no task goes out whose answer could not be stored.
            let f = farm.clone();
            let mut damage = farm.store.watch_damage();
            tokio::spawn(async move {
                if damage.wait_for(Option::is_some).await.is_ok() {
                    let running: Vec<String> = f
                        .running
                        .lock()
                        .expect("no panics")
                        .keys()
                        .cloned()
                        .collect();
                    for id in running {
                        f.scheduler.cancel_job(&id);
                    }
                }
            });
        }
        if let Some(every) = config.integrity_check {
            let f = farm.clone();
            tokio::spawn(async move {
                let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
                while f.store.damage().is_none() {
                    tick.tick().await;
                    let g = f.clone();
                    match tokio::task::spawn_blocking(move || g.store.check()).await {
                        Ok(Ok(())) => tracing::debug!("store: integrity check passed"),
                        Ok(Err(e)) if e.is_damage() => {} // noted and logged by the store
                        Ok(Err(e)) => tracing::warn!("store: the integrity check did not run: {e}"),
                        Err(e) => tracing::error!("store: the integrity check panicked: {e}"),
                    }
                }
            });
        }
        let t0 = Instant::now();
        match farm.store.check() {
            Ok(()) => tracing::info!(
                seconds = t0.elapsed().as_secs_f64(),
                "store: integrity check passed"
            ),
            Err(e) if e.is_damage() => {}
            Err(e) => tracing::warn!("store: the integrity check did not run: {e}"),
        }
        match farm
            .store
            .check_sound()
            .and_then(|()| farm.store.unfinished())
        {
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
            Err(e) if e.is_damage() => tracing::error!("no job is resumed: {e}"),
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

    /// [`submit_as`](Self::submit_as) the single-token user.
    pub fn submit(
        self: &Arc<Self>,
        spec_toml: &str,
        truth: Option<&str>,
        targets: Option<&str>,
    ) -> Result<String, FarmError> {
        self.submit_as(super::auth::CLIENT_USER, spec_toml, truth, targets)
    }

    /// Checks and stores a job of `owner` (within the quota of running jobs), starts its
    /// driver, and returns its id. The job is durable before this returns.
    pub fn submit_as(
        self: &Arc<Self>,
        owner: &str,
        spec_toml: &str,
        truth: Option<&str>,
        targets: Option<&str>,
    ) -> Result<String, FarmError> {
        // Nothing is accepted into a damaged store (it would be lost with it).
        self.store.check_sound()?;
        let (max_spec, max_targets) = (self.config.max_spec_bytes, self.config.max_targets_bytes);
        let too_large = |field, bytes, cap| FarmError::TooLarge { field, bytes, cap };
        // Recordings travel inside the spec and count against the targets' limit.
        if spec_toml.len() > max_spec + max_targets {
            return Err(too_large("job", spec_toml.len(), max_spec));
        }
        if let Some(t) = targets.filter(|t| t.len() > max_targets) {
            return Err(too_large("targets", t.len(), max_targets));
        }
        if let Some(t) = truth.filter(|t| t.len() > limits::MAX_TRUTH_BYTES) {
            return Err(too_large("truth", t.len(), limits::MAX_TRUTH_BYTES));
        }
        let spec: JobSpec = toml::from_str(spec_toml)?;
        let recorded: usize = spec
            .recordings
            .iter()
            .filter_map(|r| r.content.as_ref().map(String::len))
            .sum();
        if recorded > max_targets {
            return Err(too_large("recording", recorded, max_targets));
        }
        let own = spec_toml.len() - recorded.min(spec_toml.len());
        if own > max_spec {
            return Err(too_large("job", own, max_spec));
        }
        // Only from what came with the request: a spec that names a file without its
        // content is refused, and nothing on this machine is opened.
        let job = spec.resolve_shipped(&self.config.limits, truth, targets)?;
        let id = new_job_id();
        let quota = self.config.max_running_jobs;
        if let Err(running) = self
            .store
            .insert_job_for(&id, owner, spec_toml, &job, quota)?
        {
            return Err(FarmError::Quota {
                user: owner.to_string(),
                running,
                cap: quota.unwrap_or(0),
            });
        }
        self.clone().spawn_driver(id.clone(), Arc::new(job));
        Ok(id)
    }

    pub fn cancel(&self, id: &str) -> Result<(), FarmError> {
        let row = self
            .store
            .job(id)?
            .ok_or_else(|| FarmError::NoSuchJob(id.to_string()))?;
        if row.state.is_final() {
            return Ok(());
        }
        self.store
            .set_state(id, JobState::Cancelled, "cancelled by the user")?;
        self.scheduler.cancel_job(id);
        Ok(())
    }

    /// Deletes a job and everything stored for it. A queued or running job is refused: it
    /// must be cancelled first.
    pub fn delete(&self, id: &str) -> Result<(), DeleteError> {
        let row = self
            .store
            .job(id)
            .map_err(|e| DeleteError::Store(e.to_string()))?
            .ok_or(DeleteError::NotFound)?;
        if !row.state.is_idle() {
            return Err(DeleteError::Running(row.state.as_str()));
        }
        self.scheduler.cancel_job(id);
        self.store
            .delete_job(id)
            .map_err(|e| DeleteError::Store(e.to_string()))?;
        tracing::info!(job = %id, "deleted");
        Ok(())
    }

    /// Deletes the jobs that finished (done, failed or cancelled) more than `age` ago;
    /// returns their ids.
    pub fn delete_finished_before(&self, age: Duration) -> Result<Vec<String>, String> {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_err(|e| e.to_string())?;
        let cutoff = now.saturating_sub(age).as_secs_f64();
        let ids = self
            .store
            .finished_before(cutoff)
            .map_err(|e| e.to_string())?;
        for id in &ids {
            self.store.delete_job(id).map_err(|e| e.to_string())?;
        }
        Ok(ids)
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
    pub fn study(&self, row: &JobRow) -> Result<Study, FarmError> {
        let runs = self.store.results(&row.id)?;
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
                    Err(e)
                        if e.disposition() == Disposition::Restart
                            && !self.is_cancelled(&id).await =>
                    {
                        self.scheduler.cancel_job(&id);
                        restarts += 1;
                        if restarts > self.config.max_restarts {
                            break Err(DriveError::GaveUp {
                                restarts: self.config.max_restarts,
                                last: Box::new(e),
                            });
                        }
                        tracing::warn!(job = %id, restarts, "driver failed, restarting: {e}");
                        tokio::time::sleep(self.config.restart_delay * restarts).await;
                    }
                    other => break other,
                }
            };
            self.running.lock().expect("no panics").remove(&id);
            let seconds = t0.elapsed().as_secs_f64();
            let added = self
                .write("seconds", {
                    let id = id.clone();
                    move |s| s.add_seconds(&id, seconds)
                })
                .await;
            if let Err(e) = added.as_ref()
                && !e.is_damage()
            {
                tracing::error!(job = %id, "cannot record the run time: {e}");
            }
            if let Some(damage) = self.store.damage() {
                // Nothing more is written: the job stays as the store (or its backup) has it,
                // and its watchers are told why (the store's error names the way out).
                self.scheduler.cancel_job(&id);
                tracing::error!(job = %id, "stopped, the job store is damaged: {damage}");
            } else if self.is_cancelled(&id).await {
                tracing::info!(job = %id, "cancelled");
            } else {
                let (state, error) = match &outcome {
                    Ok(()) => (JobState::Done, String::new()),
                    Err(e) => match e.disposition() {
                        Disposition::Fail => (JobState::Failed, e.to_string()),
                        Disposition::Park | Disposition::Restart => {
                            (JobState::Parked, e.to_string())
                        }
                        Disposition::Stop => (JobState::Running, String::new()),
                    },
                };
                if outcome.is_err() {
                    self.scheduler.cancel_job(&id);
                }
                let stopped = outcome
                    .as_ref()
                    .is_err_and(|e| e.disposition() == Disposition::Stop);
                if !stopped
                    && let Err(e) = self
                        .write("final state", {
                            let (id, error) = (id.clone(), error.clone());
                            move |s| s.set_state(&id, state, &error)
                        })
                        .await
                {
                    tracing::error!(job = %id, "cannot record its end ({}): {e}", state.as_str());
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
                lm: None,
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

    /// Runs `f` on the blocking pool (or, with `inline_blocking`, here and now); a panic is
    /// its message.
    async fn blocking<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, String> {
        if self.config.inline_blocking {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
                p.downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| p.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "a panic".into())
            })
        } else {
            tokio::task::spawn_blocking(f)
                .await
                .map_err(|e| e.to_string())
        }
    }

    /// A store write off the async threads, retried until it is written: a full disk or a
    /// locked file is waited out (and logged), never a reason to fail the job. Only an error
    /// no retry can mend (a damaged file) ends it.
    async fn write<T: Send + 'static>(
        self: &Arc<Self>,
        what: &str,
        f: impl Fn(&Store) -> Result<T, StoreError> + Send + Sync + 'static,
    ) -> Result<T, StoreError> {
        let f = Arc::new(f);
        let mut wait = Duration::from_millis(100);
        loop {
            let (me, g) = (self.clone(), f.clone());
            match self.blocking(move || g(&me.store)).await {
                Ok(Ok(v)) => return Ok(v),
                Ok(Err(e)) if !e.retryable() => return Err(e),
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

    /// Stores a finished block piece through the piece writer (one transaction for all the
    /// pieces that wait), retried like [`write`](Self::write) until it is written; the
    /// worker's report is acknowledged (`ack`) as soon as the piece is committed.
    async fn save_piece(self: &Arc<Self>, piece: Arc<Piece>, ack: Ack) -> Result<(), StoreError> {
        let mut wait = Duration::from_millis(100);
        let mut ack = Some(ack);
        loop {
            let (tx, rx) = tokio::sync::oneshot::channel();
            if let Err(e) = self.pieces.send((piece.clone(), ack.take(), tx)) {
                ack = e.0.1; // no writer (it panicked): written on its own below
                break;
            }
            match rx.await {
                Ok(Ok(())) => return Ok(()),
                Ok(Err((e, back))) => {
                    ack = back;
                    self.store.check_sound()?;
                    self.store_write_failures
                        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    tracing::warn!(
                        "store: writing a block piece failed, retrying in {wait:?}: {e}"
                    );
                }
                Err(_) => break,
            }
            tokio::time::sleep(wait).await;
            wait = (wait * 2).min(self.config.store_retry_max);
        }
        self.write("block piece", move |s| s.save_pieces([&*piece]))
            .await?;
        if let Some(ack) = ack {
            ack.stored();
        }
        Ok(())
    }

    /// A store read off the async threads, tried a few times; a row that does not parse
    /// is not tried again.
    async fn read<T: Send + 'static>(
        self: &Arc<Self>,
        f: impl Fn(&Store) -> Result<T, StoreError> + Send + Sync + 'static,
    ) -> Result<T, DriveError> {
        let f = Arc::new(f);
        let mut k = 0;
        loop {
            let (me, g) = (self.clone(), f.clone());
            match self.blocking(move || g(&me.store)).await {
                Ok(Ok(v)) => return Ok(v),
                Ok(Err(e)) if !e.retryable() || k == 2 => return Err(e.into()),
                Ok(Err(_)) => {}
                Err(e) => return Err(DriveError::Panicked(e)),
            }
            tokio::time::sleep(Duration::from_millis(100 << k)).await;
            k += 1;
        }
    }

    async fn drive(self: &Arc<Self>, id: &str, job: &Arc<Job>) -> Result<(), DriveError> {
        let context = Arc::new(farm_context(job));
        let hash = blob_hash(&context);
        self.write("objective", {
            let (hash, context) = (hash.clone(), context.clone());
            let id = id.to_string();
            move |s| s.put_job_blob(&id, &hash, &context)
        })
        .await?;
        let started = {
            let id = id.to_string();
            self.read(move |s| s.start(&id)).await?
        };
        if !started {
            return Ok(()); // cancelled before it started: its final state stands
        }
        // The first guess to fail stops the others (their tasks are dropped, and new ones
        // refused), and its error is the job's.
        let first_error: Arc<Mutex<Option<u32>>> = Arc::default();
        let guesses = (0..job.starts.len() as u32).map(|g| {
            let me = self.clone();
            let job = job.clone();
            let hash = hash.clone();
            let id = id.to_string();
            let first_error = first_error.clone();
            tokio::spawn(async move {
                let r = me.drive_guess(&id, &job, g, &hash).await;
                if r.is_err() {
                    let mut first = first_error.lock().expect("no panics");
                    if first.is_none() {
                        *first = Some(g);
                        drop(first);
                        me.scheduler.cancel_job(&id);
                    }
                }
                r
            })
        });
        let handles: Vec<_> = guesses.collect();
        let mut errors = HashMap::new();
        let mut panicked = None;
        for (g, h) in handles.into_iter().enumerate() {
            match h.await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    errors.insert(g as u32, e);
                }
                Err(e) => {
                    panicked.get_or_insert(DriveError::Panicked(e.to_string()));
                }
            }
        }
        let first = first_error.lock().expect("no panics").take();
        match first.and_then(|g| errors.remove(&g)).or(panicked) {
            None => Ok(()),
            Some(e) => Err(e),
        }
    }

    /// Runs the driver of guess `g` (`methods::driver`) to the end: its batches go out as
    /// tasks, its state is stored after every tell, before the next batch goes out, so that
    /// a restart resumes where the last tell left it (at most the batch in flight, a PSI
    /// block's missing pieces or one LM Jacobian, is redone).
    async fn drive_guess(
        self: &Arc<Self>,
        id: &str,
        job: &Arc<Job>,
        g: u32,
        hash: &str,
    ) -> Result<(), DriveError> {
        let final_stage = *job.method.stages().last().expect("a stage");
        let done = {
            let id = id.to_string();
            self.read(move |s| s.result(&id, g, final_stage)).await?
        };
        if done.is_some() {
            return Ok(());
        }
        let stored = {
            let id = id.to_string();
            self.read(move |s| Ok((s.driver(&id, g)?, s.psi(&id, g)?)))
                .await?
        };
        let mut driver = match stored {
            (Some(d), _) => d,
            (None, Some(psi)) => GuessDriver::from_psi(job, g, psi),
            (None, None) => GuessDriver::new(job, g),
        };
        loop {
            let t0 = Instant::now();
            let mut stage_ack = None;
            // Asking (PSI samples its block by IHS) and telling (LM factorises its
            // Jacobian) are CPU work: off the async threads, so RPCs never wait behind them.
            let (d, step) = {
                let job = job.clone();
                self.blocking(move || {
                    let s = driver.next(&job);
                    (driver, s)
                })
                .await
                .map_err(DriveError::Panicked)?
            };
            driver = d;
            let t_next = t0.elapsed().as_secs_f64();
            let stage = driver.stage().unwrap_or(final_stage);
            let kind = match &step {
                Step::Done => "done",
                Step::Evaluate(Request::Objectives(_)) => "psi",
                Step::Evaluate(Request::Lm(LmAsk::Residuals(_))) => "lm-run",
                Step::Evaluate(Request::Lm(_)) => "lm-jacobian",
                Step::RunStage(_) => "stage",
            };
            let reply = match step {
                Step::Done => return Ok(()),
                Step::Evaluate(Request::Objectives(block)) => {
                    let key = driver.psi().map_or(0, |p| p.evaluations()) as u32;
                    Reply::Objectives(self.evaluate_block(id, g, key, &block, hash).await?)
                }
                Step::Evaluate(Request::Lm(ask)) => {
                    Reply::Lm(self.evaluate_lm(id, g, stage, &ask, hash, job).await?)
                }
                Step::RunStage(task) => {
                    let (r, ack) = self.run_guess_task(id, hash, *task).await?;
                    // Acknowledged once its result is stored (below).
                    stage_ack = Some(ack);
                    Reply::Stage(Box::new(r))
                }
            };
            let seconds = t0.elapsed().as_secs_f64();
            let (d, finished) = {
                let job = job.clone();
                self.blocking(move || {
                    let f = driver.tell(&job, reply, seconds);
                    (driver, f)
                })
                .await
                .map_err(DriveError::Panicked)?
            };
            driver = d;
            let t_tell = t0.elapsed().as_secs_f64();
            if let Some(r) = &finished {
                // A stage's result is stored before anything after it is asked.
                self.finish_stage(id, r).await?;
            }
            // Stored before the next batch goes out (a store write is a few milliseconds, a
            // batch far longer).
            self.write("driver state", {
                let (id, d) = (id.to_string(), driver.clone());
                move |s| s.save_driver(&id, g, &d)
            })
            .await?;
            tracing::debug!(
                target: "fetalfarm_coordinator::timing",
                kind,
                next = t_next,
                eval = seconds - t_next,
                tell = t_tell - seconds,
                write = t0.elapsed().as_secs_f64() - t_tell,
                "step"
            );
            if let Some(ack) = stage_ack {
                ack.stored();
            }
            if finished.is_none() {
                self.report_progress(id, &driver);
            }
        }
    }

    /// A progress event of the stage in flight: PSI after every block, LM at every tell
    /// (its iteration, best objective and λ).
    fn report_progress(&self, id: &str, driver: &GuessDriver) {
        let (method, fraction, best, lm) = match driver.progress() {
            Some(Progress::Psi { fraction, best, .. }) => (Method::Psi, fraction, best, None),
            Some(Progress::Lm {
                iteration,
                max_iterations,
                best,
                ..
            }) => (
                driver.stage().unwrap_or(Method::PsiLm),
                iteration as f64 / max_iterations.max(1) as f64,
                best,
                Some(LmEvent {
                    iteration: iteration as u32,
                    max_iterations: max_iterations as u32,
                    lambda: driver.lm().map_or(f64::NAN, |lm| lm.lambda()),
                }),
            ),
            _ => return,
        };
        let _ = self.events.send(Event {
            job_id: id.to_string(),
            guess: driver.guess(),
            method,
            fraction,
            best,
            stage_finished: false,
            job_finished: false,
            lm,
        });
    }

    /// The answer to an LM ask: its runs cut into tasks of at most `piece` runs, of equal
    /// size, so that every worker gets an equal share (the exact Jacobian: a tangent-linear
    /// pass of [`EXACT_TASK_COLUMNS`] columns per task), all out at once. The answers are not stored piece by
    /// piece (a restart redoes the ask), so each is acknowledged at once.
    async fn evaluate_lm(
        &self,
        id: &str,
        g: u32,
        stage: Method,
        ask: &LmAsk,
        hash: &str,
        job: &Job,
    ) -> Result<LmAnswer, DriveError> {
        let m = job.objective.residual_count();
        let err = |e| task_error(e, g, stage);
        let wrong = DriveError::WrongAnswer;
        match ask {
            LmAsk::Residuals(points) => {
                let pieces = points.len().div_ceil(self.config.piece.max(1));
                let per = points.len().div_ceil(pieces.max(1)).max(1);
                // All queued at once, under one lock of the scheduler.
                let rxs = self.scheduler.submit_many(
                    id,
                    points.chunks(per).map(|chunk| {
                        let mut params = Vec::with_capacity(chunk.len() * NUM_PARAMS);
                        for ps in chunk {
                            params.extend_from_slice(ps.values());
                        }
                        TaskSpec::Residuals {
                            context: hash.to_string(),
                            params,
                            residuals: m,
                        }
                    }),
                );
                let waits = points.chunks(per).map(<[_]>::len).zip(rxs);
                let mut out = Vec::with_capacity(points.len());
                for (n, rx) in waits {
                    let out_of = rx.await.map_err(|_| DriveError::Stopped)?.map_err(err)?;
                    match out_of {
                        (TaskOutput::Eval(v), _ack) if v.len() == n * m => out.extend(
                            v.chunks(m.max(1))
                                .map(|r| (!r.iter().any(|x| x.is_nan())).then(|| r.to_vec())),
                        ),
                        _ => return Err(wrong("the wrong number of residuals")),
                    }
                }
                Ok(LmAnswer::Residuals(out))
            }
            LmAsk::Stencil(stencil) => {
                // Whole columns per task, reduced to their columns on the worker: a column
                // travels back instead of its runs' residual vectors.
                let per = stencil.scheme.offsets().len().max(1);
                let columns = stencil.columns.len();
                let tasks = (columns * per).div_ceil(self.config.piece.max(1)).max(1);
                let per_task = columns.div_ceil(tasks).max(1);
                // All queued at once, under one lock of the scheduler.
                let rxs = self.scheduler.submit_many(
                    id,
                    stencil.columns.chunks(per_task).map(|chunk| {
                        let mut params = Vec::with_capacity(chunk.len() * per * NUM_PARAMS);
                        let mut steps = Vec::with_capacity(chunk.len() * 2);
                        for c in chunk {
                            for ps in &c.points {
                                params.extend_from_slice(ps.values());
                            }
                            steps.extend([c.up, c.down]);
                        }
                        TaskSpec::Stencil {
                            context: hash.to_string(),
                            params,
                            centre: stencil.centre.clone(),
                            steps,
                            h: stencil.step,
                            residuals: m,
                        }
                    }),
                );
                let waits = stencil.columns.chunks(per_task).map(<[_]>::len).zip(rxs);
                let mut columns = Vec::with_capacity(stencil.columns.len());
                for (n, rx) in waits {
                    let out_of = rx.await.map_err(|_| DriveError::Stopped)?.map_err(err)?;
                    match out_of {
                        (TaskOutput::Eval(v), _ack) if v.len() == n * m => {
                            columns.extend(v.chunks(m.max(1)).map(<[f64]>::to_vec))
                        }
                        _ => return Err(wrong("a stencil of the wrong size")),
                    }
                }
                Ok(LmAnswer::Jacobian(Some(Jacobian {
                    residuals: stencil.centre.clone(),
                    free: stencil.free.clone(),
                    columns,
                })))
            }
            LmAsk::Jacobian { point, free, orbit } => {
                // The orbit's columns share a run to the last cycle and the start state's
                // passes: one task, its passes on the worker's threads.
                let per = if *orbit {
                    free.len().max(1)
                } else {
                    EXACT_TASK_COLUMNS
                };
                let rxs = self.scheduler.submit_many(
                    id,
                    free.chunks(per).map(|chunk| TaskSpec::Jacobian {
                        context: hash.to_string(),
                        point: point.values().to_vec(),
                        free: chunk.iter().map(|&i| i as u32).collect(),
                        residuals: m,
                        orbit: *orbit,
                    }),
                );
                let waits = free.chunks(per).map(<[_]>::len).zip(rxs);
                let mut residuals = Vec::new();
                let mut columns = Vec::with_capacity(free.len());
                let mut diverged = false;
                for (n, rx) in waits {
                    let out_of = rx.await.map_err(|_| DriveError::Stopped)?.map_err(err)?;
                    match out_of {
                        (TaskOutput::Eval(v), _ack) if v.is_empty() => diverged = true,
                        (TaskOutput::Eval(v), _ack) if v.len() == (n + 1) * m => {
                            residuals = v[..m].to_vec();
                            columns.extend(v[m..].chunks(m.max(1)).map(<[f64]>::to_vec));
                        }
                        _ => return Err(wrong("a Jacobian of the wrong size")),
                    }
                }
                Ok(LmAnswer::Jacobian((!diverged).then(|| Jacobian {
                    residuals,
                    free: free.clone(),
                    columns,
                })))
            }
        }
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
            (TaskOutput::Eval(_), _) => Err(DriveError::WrongAnswer("values for a stage")),
        }
    }

    async fn finish_stage(self: &Arc<Self>, id: &str, r: &RunResult) -> Result<(), StoreError> {
        self.write("stage result", {
            let (id, r) = (id.to_string(), r.clone());
            move |s| s.save_result(&id, &r)
        })
        .await?;
        let _ = self.events.send(Event {
            job_id: id.to_string(),
            guess: r.guess,
            method: r.method,
            fraction: 1.0,
            best: r.objective,
            stage_finished: true,
            job_finished: false,
            lm: None,
        });
        Ok(())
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
        let missing: Vec<(u32, &[fetalfarm_shared::ParameterSet])> = block
            .chunks(piece)
            .enumerate()
            .map(|(k, chunk)| (k as u32, chunk))
            .filter(|(k, chunk)| done.get(k).is_none_or(|v| v.len() != chunk.len()))
            .collect();
        // All queued at once, under one lock of the scheduler.
        let rxs = self.scheduler.submit_many(
            id,
            missing.iter().map(|(_, chunk)| {
                let mut params = Vec::with_capacity(chunk.len() * NUM_PARAMS);
                for ps in *chunk {
                    params.extend_from_slice(ps.values());
                }
                TaskSpec::Eval {
                    context: hash.to_string(),
                    params,
                }
            }),
        );
        let mut waits = Vec::new();
        for (&(k, chunk), rx) in missing.iter().zip(rxs) {
            let me = self.clone();
            let id = id.to_string();
            let n = chunk.len();
            waits.push(tokio::spawn(async move {
                let out = rx.await.map_err(|_| DriveError::Stopped)?;
                match out.map_err(|e| task_error(e, g, Method::Psi))? {
                    (TaskOutput::Eval(v), ack) if v.len() == n => {
                        // Acknowledged by the piece writer once committed.
                        me.save_piece(Arc::new(Piece::new(&id, g, key, k, &v)), ack)
                            .await?;
                        Ok((k, v))
                    }
                    _ => Err(DriveError::WrongAnswer("the wrong number of values")),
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
                    first_error.get_or_insert(DriveError::Panicked(e.to_string()));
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

/// Why the farm refused a request of a client.
#[derive(Debug, thiserror::Error)]
pub enum FarmError {
    #[error("job field `{field}`: {bytes} bytes, more than {cap}")]
    TooLarge {
        field: &'static str,
        bytes: usize,
        cap: usize,
    },
    #[error("job field `job`: {0}")]
    Spec(#[from] toml::de::Error),
    #[error(transparent)]
    Job(#[from] JobError),
    #[error("no job {0}")]
    NoSuchJob(String),
    #[error(
        "quota `max_running_jobs`: user `{user}` has {running} jobs queued or running, at most {cap} are allowed; wait for one to end or cancel one"
    )]
    Quota {
        user: String,
        running: usize,
        cap: usize,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl FarmError {
    /// Whether the same request may succeed later (the store was busy or full); the
    /// others are the request's fault, or a stored row that cannot be read.
    pub fn retryable(&self) -> bool {
        matches!(self, Self::Store(e) if e.retryable())
    }
}

/// A piece to store, the worker's report to acknowledge once it is, and where to say
/// whether it was (a failed write gives the acknowledgement back, for the next try).
type PieceWrite = (
    Arc<Piece>,
    Option<Ack>,
    tokio::sync::oneshot::Sender<Result<(), (String, Option<Ack>)>>,
);

/// Most pieces committed in one transaction.
const PIECE_BATCH: usize = 4096;

/// Columns per task of an exact Jacobian. A task's tangent-linear pass steps the run's values
/// once and then its columns (about 2.5 ms of values and 0.4 ms per column on one AVX2
/// core, docs/FARM.md): 24 columns, three tasks for 72, spreads a Jacobian over three workers
/// while the values are stepped three times instead of once. The columns do not depend on
/// the cut.
const EXACT_TASK_COLUMNS: usize = 24;

/// The piece writer: a thread that stores block pieces as they come, every piece that waits
/// in one transaction (group commit), and acknowledges each worker's report once its
/// transaction is committed (on a failure, the sender tries again). One transaction per
/// batch instead of one per evaluation task, and no blocking-pool hand-off per task. Ends
/// when the farm is dropped.
fn piece_writer(store: &Store, queue: &std::sync::mpsc::Receiver<PieceWrite>) {
    while let Ok(first) = queue.recv() {
        let mut batch = vec![first];
        while batch.len() < PIECE_BATCH {
            match queue.try_recv() {
                Ok(p) => batch.push(p),
                Err(_) => break,
            }
        }
        let r = store.save_pieces(batch.iter().map(|(p, ..)| &**p));
        for (_, ack, tx) in batch {
            match &r {
                Ok(()) => {
                    if let Some(ack) = ack {
                        ack.stored();
                    }
                    let _ = tx.send(Ok(()));
                }
                Err(e) => {
                    let _ = tx.send(Err((e.to_string(), ack)));
                }
            }
        }
    }
}

/// How a driver stopped short of the end.
#[derive(Debug, thiserror::Error)]
enum DriveError {
    /// A task failed for good (its input invalid for two workers, or it kept failing).
    #[error("guess {guess}, {}: {error}", stage.name())]
    Task {
        guess: u32,
        stage: Method,
        error: TaskError,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
    /// A worker's answer passed the scheduler's checks but does not fit the ask.
    #[error("a worker returned {0}")]
    WrongAnswer(&'static str),
    #[error("a driver panicked: {0}")]
    Panicked(String),
    #[error("{last} (after {restarts} restarts)")]
    GaveUp {
        restarts: u32,
        last: Box<DriveError>,
    },
    /// Its tasks were dropped: cancelled, or the coordinator is shutting down.
    #[error("stopped")]
    Stopped,
}

/// What becomes of a job whose driver stopped with an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Disposition {
    /// The job itself is at fault: it fails.
    Fail,
    /// The infrastructure failed (tasks kept failing, the store): start again from the
    /// store, a few times, then park.
    Restart,
    /// Starting again cannot help (a stored row that does not parse, or restarts used up):
    /// the job is parked with the reason, to be looked at.
    Park,
    /// Nothing to record: cancelled, or shutting down.
    Stop,
}

impl DriveError {
    fn disposition(&self) -> Disposition {
        match self {
            Self::Task {
                error: TaskError::InvalidInput { .. },
                ..
            } => Disposition::Fail,
            Self::Task {
                error: TaskError::Exhausted { .. },
                ..
            } => Disposition::Restart,
            Self::Task {
                error: TaskError::Cancelled,
                ..
            }
            | Self::Stopped => Disposition::Stop,
            Self::Store(e) if e.retryable() => Disposition::Restart,
            Self::Store(_) | Self::GaveUp { .. } => Disposition::Park,
            Self::WrongAnswer(_) | Self::Panicked(_) => Disposition::Restart,
        }
    }
}

fn task_error(error: TaskError, guess: u32, stage: Method) -> DriveError {
    match error {
        TaskError::Cancelled => DriveError::Stopped,
        error => DriveError::Task {
            guess,
            stage,
            error,
        },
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
