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

use super::scheduler::{Scheduler, SchedulerConfig, TaskError, TaskOutput, TaskSpec};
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
}

impl Default for FarmConfig {
    fn default() -> Self {
        Self {
            scheduler: SchedulerConfig::default(),
            piece: 50,
            max_spec_bytes: 64 << 10,
            max_targets_bytes: 16 << 20,
            limits: JobLimits::default(),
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
                        Err((id, e)) => farm.park(&id, &format!("its stored row cannot be read: {e}")),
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
        if spec_toml.len() > self.config.max_spec_bytes {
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
            let outcome = self.drive(&id, &job).await;
            self.running.lock().expect("no panics").remove(&id);
            let _ = self.store.add_seconds(&id, t0.elapsed().as_secs_f64());
            let current = self.store.job(&id).ok().flatten().map(|r| r.state);
            if current == Some(JobState::Cancelled) {
                tracing::info!(job = %id, "cancelled");
            } else {
                let (state, error) = match &outcome {
                    Ok(()) => (JobState::Done, String::new()),
                    Err(e) => (JobState::Failed, e.clone()),
                };
                if let Err(e) = self.store.set_state(&id, state, &error) {
                    tracing::error!(job = %id, "cannot store the final state: {e}");
                }
                if let Err(e) = &outcome {
                    self.scheduler.cancel_job(&id);
                    tracing::warn!(job = %id, "failed: {e}");
                } else {
                    tracing::info!(job = %id, seconds = t0.elapsed().as_secs_f64(), "done");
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

    async fn drive(self: &Arc<Self>, id: &str, job: &Arc<Job>) -> Result<(), String> {
        let context = farm_context(job);
        let hash = blob_hash(&context);
        self.store
            .put_blob(&hash, &context)
            .map_err(|e| format!("store: {e}"))?;
        if !self.store.start(id).map_err(|e| format!("store: {e}"))? {
            return Ok(()); // cancelled before it started: its final state stands
        }
        let guesses = (0..job.starts.len() as u32).map(|g| {
            let me = self.clone();
            let job = job.clone();
            let hash = hash.clone();
            let id = id.to_string();
            tokio::spawn(async move { me.drive_guess(&id, &job, g, &hash).await })
        });
        let mut first_error = None;
        for h in futures_join(guesses.collect()).await {
            if let Err(e) = h {
                first_error.get_or_insert(e);
            }
        }
        match first_error {
            None => Ok(()),
            Some(e) => Err(e),
        }
    }

    async fn drive_guess(&self, id: &str, job: &Job, g: u32, hash: &str) -> Result<(), String> {
        let store_err = |e: rusqlite::Error| format!("store: {e}");
        let final_stage = *job.method.stages().last().expect("a stage");
        if self
            .store
            .result(id, g, final_stage)
            .map_err(store_err)?
            .is_some()
        {
            return Ok(());
        }
        let t0 = Instant::now();
        let first_stage = job.method.stages()[0];
        let first = match self.store.result(id, g, first_stage).map_err(store_err)? {
            Some(r) => r,
            None if first_stage == Method::Enkf => {
                let r = self
                    .run_guess_task(id, hash, GuessTask::enkf(job, g))
                    .await?;
                self.finish_stage(id, &r)?;
                r
            }
            None => {
                let mut psi = self
                    .store
                    .psi(id, g)
                    .map_err(store_err)?
                    .unwrap_or_else(|| {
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
                    .map_err(|e| format!("PSI panicked: {e}"))?;
                    psi = p;
                    let Some(block) = block else { break };
                    let key = psi.evaluations() as u32;
                    let values = self.evaluate_block(id, g, key, &block, hash).await?;
                    psi.tell(&values);
                    self.store.save_psi(id, g, &psi).map_err(store_err)?;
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
                self.finish_stage(id, &r)?;
                r
            }
        };
        if let Some(task) = GuessTask::after(job, &first) {
            let r = self.run_guess_task(id, hash, task).await?;
            self.finish_stage(id, &r)?;
        }
        Ok(())
    }

    /// A per-guess stage as one task.
    async fn run_guess_task(
        &self,
        id: &str,
        hash: &str,
        task: GuessTask,
    ) -> Result<RunResult, String> {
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
        let out = rx
            .await
            .map_err(|_| "the coordinator is shutting down".to_string())?;
        match out.map_err(|e| task_error(e, task.guess, task.stage))? {
            // The scheduler checked that the answer is of this guess and stage; the store is
            // keyed by the task's own, whatever a worker says.
            TaskOutput::Guess(mut r) => {
                r.guess = task.guess;
                r.method = task.stage;
                r.start = task.start;
                Ok(*r)
            }
            TaskOutput::Eval(_) => Err("a worker answered a guess task with values".into()),
        }
    }

    fn finish_stage(&self, id: &str, r: &RunResult) -> Result<(), String> {
        self.store
            .save_result(id, r)
            .map_err(|e| format!("store: {e}"))?;
        let _ = self.events.send(Event {
            job_id: id.to_string(),
            guess: r.guess,
            method: r.method,
            fraction: 1.0,
            best: r.objective,
            stage_finished: true,
            job_finished: false,
        });
        Ok(())
    }

    /// The objective values of a PSI block: pieces already stored (before a restart) are
    /// reused, the others go out as tasks, all at once.
    async fn evaluate_block(
        &self,
        id: &str,
        g: u32,
        key: u32,
        block: &[fetalfarm_shared::ParameterSet],
        hash: &str,
    ) -> Result<Vec<f64>, String> {
        let piece = self.config.piece.max(1);
        let done: HashMap<u32, Vec<f64>> = self
            .store
            .pieces(id, g, key)
            .map_err(|e| format!("store: {e}"))?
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
            waits.push((k, chunk.len(), rx));
        }
        let mut values: HashMap<u32, Vec<f64>> = done;
        for (k, n, rx) in waits {
            let out = rx
                .await
                .map_err(|_| "the coordinator is shutting down".to_string())?;
            match out.map_err(|e| task_error(e, g, Method::Psi))? {
                TaskOutput::Eval(v) if v.len() == n => {
                    self.store
                        .save_piece(id, g, key, k, &v)
                        .map_err(|e| format!("store: {e}"))?;
                    values.insert(k, v);
                }
                _ => return Err("a worker returned the wrong number of values".into()),
            }
        }
        let mut out = Vec::with_capacity(block.len());
        for k in 0..block.len().div_ceil(piece) as u32 {
            out.extend_from_slice(&values[&k]);
        }
        Ok(out)
    }
}

fn task_error(e: TaskError, g: u32, m: Method) -> String {
    format!("guess {g}, {}: {e}", m.name())
}

/// Waits for every handle, in order.
async fn futures_join(
    handles: Vec<tokio::task::JoinHandle<Result<(), String>>>,
) -> Vec<Result<(), String>> {
    let mut out = Vec::with_capacity(handles.len());
    for h in handles {
        out.push(
            h.await
                .unwrap_or_else(|e| Err(format!("driver panicked: {e}"))),
        );
    }
    out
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
