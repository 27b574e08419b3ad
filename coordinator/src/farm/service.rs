//! The gRPC services: translate requests into calls on the [`Farm`] and its scheduler.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use fetalfarm_proto::v1 as pb;
use fetalfarm_proto::v1::client_service_server::ClientService;
use fetalfarm_proto::v1::worker_service_server::WorkerService;
use fetalfarm_shared::limits;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use super::Farm;
use super::auth::Principal;
use super::driver::{DeleteError, FarmError};
use super::scheduler::{FailureKind, TaskKind, TaskOutput, TaskSpec};
use super::store::{JobRow, JobState, StoreError};

/// The version a worker must run.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

pub struct Workers {
    pub farm: Arc<Farm>,
}

pub struct Clients {
    pub farm: Arc<Farm>,
    /// The Watch streams open, and their caps.
    pub watches: Arc<WatchSlots>,
}

impl Clients {
    pub fn new(farm: Arc<Farm>, caps: WatchCaps) -> Self {
        Self {
            farm,
            watches: Arc::new(WatchSlots::new(caps)),
        }
    }
}

/// Default cap on the Watch streams one user has open at once.
pub const DEFAULT_MAX_WATCH_STREAMS_PER_USER: usize = 32;
/// Default cap on the Watch streams open at once on one connection.
pub const DEFAULT_MAX_WATCH_STREAMS_PER_CONNECTION: usize = 16;

/// Caps on open Watch streams (0: no cap). Each stream holds a task, a channel and a
/// subscription to every job's events until it ends: without a cap, a client opening
/// thousands of them would take the coordinator's memory and threads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WatchCaps {
    /// Per user, over all their connections.
    pub per_user: usize,
    /// Per client connection (one HTTP/2 connection, known by its peer address).
    pub per_connection: usize,
}

impl Default for WatchCaps {
    fn default() -> Self {
        Self {
            per_user: DEFAULT_MAX_WATCH_STREAMS_PER_USER,
            per_connection: DEFAULT_MAX_WATCH_STREAMS_PER_CONNECTION,
        }
    }
}

/// The Watch streams open, by user and by connection.
#[derive(Debug, Default)]
pub struct WatchSlots {
    caps: WatchCaps,
    open: Mutex<OpenWatches>,
}

#[derive(Debug, Default)]
struct OpenWatches {
    by_user: HashMap<String, usize>,
    by_connection: HashMap<SocketAddr, usize>,
}

impl WatchSlots {
    pub fn new(caps: WatchCaps) -> Self {
        Self {
            caps,
            open: Mutex::default(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, OpenWatches> {
        // The counts stay consistent under a panic (each change is one statement).
        self.open
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// A slot for one more stream of `user` on `connection` (`None`: a connection of
    /// unknown address, capped per user only), or `ResourceExhausted` naming the cap. The
    /// slot is given back when the guard drops, with the stream.
    pub fn take(
        self: &Arc<Self>,
        user: &str,
        connection: Option<SocketAddr>,
    ) -> Result<WatchSlot, Status> {
        let mut g = self.lock();
        let mine = g.by_user.get(user).copied().unwrap_or(0);
        if self.caps.per_user > 0 && mine >= self.caps.per_user {
            return Err(Status::resource_exhausted(format!(
                "cap `max_watch_streams_per_user`: user `{user}` has {mine} Watch streams open, at most {} are allowed; close one",
                self.caps.per_user
            )));
        }
        if let Some(c) = connection {
            let here = g.by_connection.get(&c).copied().unwrap_or(0);
            if self.caps.per_connection > 0 && here >= self.caps.per_connection {
                return Err(Status::resource_exhausted(format!(
                    "cap `max_watch_streams_per_connection`: this connection has {here} Watch streams open, at most {} are allowed; close one",
                    self.caps.per_connection
                )));
            }
            *g.by_connection.entry(c).or_default() += 1;
        }
        *g.by_user.entry(user.to_string()).or_default() += 1;
        Ok(WatchSlot {
            slots: self.clone(),
            user: user.to_string(),
            connection,
        })
    }
}

/// One open Watch stream's place under the caps; dropping it gives the place back.
#[derive(Debug)]
pub struct WatchSlot {
    slots: Arc<WatchSlots>,
    user: String,
    connection: Option<SocketAddr>,
}

impl Drop for WatchSlot {
    fn drop(&mut self) {
        let mut g = self.slots.lock();
        fn give_back<K: std::hash::Hash + Eq>(m: &mut HashMap<K, usize>, k: &K) {
            if let Some(n) = m.get_mut(k) {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    m.remove(k);
                }
            }
        }
        give_back(&mut g.by_user, &self.user);
        if let Some(c) = self.connection {
            give_back(&mut g.by_connection, &c);
        }
    }
}

/// A stream holding its [`WatchSlot`]: however the stream ends (the job ends, the client
/// goes away), the slot goes with it.
struct Slotted<S> {
    inner: S,
    _slot: WatchSlot,
}

impl<S: Stream + Unpin> Stream for Slotted<S> {
    type Item = S::Item;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<S::Item>> {
        Pin::new(&mut self.inner).poll_next(cx)
    }
}

fn internal<E: std::fmt::Display>(e: E) -> Status {
    Status::internal(e.to_string())
}

/// The one mapping of the farm's errors to gRPC: the request's fault, a missing job, a
/// store that may recover (retry), or a stored row that cannot be read (it will not).
impl From<FarmError> for Status {
    fn from(e: FarmError) -> Self {
        // A job's error may quote the caller's own data (a parser's line): a short excerpt.
        let msg = fetalfarm_shared::files::bounded_message(&e.to_string(), limits::MAX_ERROR_CHARS);
        match e {
            FarmError::TooLarge { .. } | FarmError::Spec(_) | FarmError::Job(_) => {
                Status::invalid_argument(msg)
            }
            FarmError::NoSuchJob(_) => Status::not_found(msg),
            FarmError::Quota { .. } => Status::resource_exhausted(msg),
            FarmError::Store(e) => e.into(),
        }
    }
}

impl From<StoreError> for Status {
    fn from(e: StoreError) -> Self {
        if e.retryable() {
            Status::unavailable(e.to_string())
        } else {
            Status::data_loss(e.to_string())
        }
    }
}

/// Runs store work (SQLite) on the blocking pool, so that a slow list, watch or metrics
/// scrape never keeps heartbeats and leases waiting on the async threads.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, Status> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(f).await.map_err(internal)?
}

#[tonic::async_trait]
impl WorkerService for Workers {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterResponse>, Status> {
        let r = req.into_inner();
        if r.slots == 0 || r.slots > limits::MAX_WORKER_SLOTS {
            return Err(Status::invalid_argument(format!(
                "slots must be in 1..={}",
                limits::MAX_WORKER_SLOTS
            )));
        }
        if r.name.len() > limits::MAX_WORKER_NAME_BYTES {
            return Err(Status::invalid_argument(format!(
                "name: at most {} bytes",
                limits::MAX_WORKER_NAME_BYTES
            )));
        }
        if r.version.len() > limits::MAX_VERSION_BYTES
            || r.previous_id.len() > limits::MAX_WORKER_ID_BYTES
            || r.running.len() > limits::MAX_RUNNING_LISTED
        {
            return Err(Status::invalid_argument(
                "version, previous_id or running: too long",
            ));
        }
        // Results are bit-identical only within one version: a farm is of one version.
        if r.version != VERSION {
            return Err(Status::failed_precondition(format!(
                "worker version {:?} is not the coordinator's {VERSION}",
                r.version
            )));
        }
        let running: Vec<(String, u32)> = r
            .running
            .into_iter()
            .map(|t| (t.task_id, t.attempt))
            .collect();
        let id = self
            .farm
            .scheduler
            .register_again(&r.name, r.slots, &r.previous_id, &running);
        tracing::info!(worker = %id, slots = r.slots, version = %r.version, "worker registered");
        let c = self.farm.scheduler.config;
        Ok(Response::new(pb::RegisterResponse {
            worker_id: id,
            heartbeat_interval_ms: c.heartbeat_interval.as_millis() as u64,
            lease_ttl_ms: c.lease_ttl.as_millis() as u64,
        }))
    }

    async fn lease(
        &self,
        req: Request<pb::LeaseRequest>,
    ) -> Result<Response<pb::LeaseResponse>, Status> {
        let r = req.into_inner();
        let wait = Duration::from_millis(r.wait_ms).min(limits::MAX_LEASE_WAIT);
        let max = (r.max_tasks as usize).clamp(1, limits::MAX_TASKS_PER_LEASE);
        let Some(tasks) = self.farm.scheduler.lease(&r.worker_id, max, wait).await else {
            return Ok(Response::new(pb::LeaseResponse {
                tasks: vec![],
                reregister: true,
            }));
        };
        let tasks = tasks
            .into_iter()
            .map(|t| {
                let mut out = pb::Task {
                    task_id: t.task_id,
                    attempt: t.attempt,
                    job_id: t.job_id,
                    ..Default::default()
                };
                out.kind = kind_pb(t.spec.kind()) as i32;
                match &*t.spec {
                    TaskSpec::Eval { context, params }
                    | TaskSpec::Residuals {
                        context, params, ..
                    } => {
                        out.objective_hash = context.clone();
                        out.params = params.clone();
                    }
                    TaskSpec::Guess {
                        context, task_json, ..
                    } => {
                        out.objective_hash = context.clone();
                        out.guess_json = task_json.clone();
                    }
                    TaskSpec::Stencil {
                        context,
                        params,
                        centre,
                        steps,
                        h,
                        ..
                    } => {
                        out.objective_hash = context.clone();
                        out.params = params.clone();
                        out.centre = centre.clone();
                        out.steps = steps.clone();
                        out.step = *h;
                    }
                    TaskSpec::Jacobian {
                        context,
                        point,
                        free,
                        orbit,
                        ..
                    } => {
                        out.objective_hash = context.clone();
                        out.params = point.clone();
                        out.free = free.clone();
                        out.orbit = *orbit;
                    }
                }
                out
            })
            .collect();
        Ok(Response::new(pb::LeaseResponse {
            tasks,
            reregister: false,
        }))
    }

    async fn heartbeat(
        &self,
        req: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatResponse>, Status> {
        let r = req.into_inner();
        if r.worker_id.len() > limits::MAX_WORKER_ID_BYTES
            || r.running.len() > limits::MAX_RUNNING_LISTED
            || r.running
                .iter()
                .any(|t| t.task_id.len() > limits::MAX_TASK_ID_BYTES)
        {
            return Err(Status::invalid_argument(format!(
                "worker_id ≤ {} bytes, running ≤ {} tasks of ids ≤ {} bytes",
                limits::MAX_WORKER_ID_BYTES,
                limits::MAX_RUNNING_LISTED,
                limits::MAX_TASK_ID_BYTES
            )));
        }
        let running: Vec<(String, u32)> = r
            .running
            .into_iter()
            .map(|t| (t.task_id, t.attempt))
            .collect();
        match self.farm.scheduler.heartbeat(&r.worker_id, &running) {
            Some(cancel) => Ok(Response::new(pb::HeartbeatResponse {
                cancel: cancel
                    .into_iter()
                    .map(|(task_id, attempt)| pb::RunningTask { task_id, attempt })
                    .collect(),
                reregister: false,
            })),
            None => Ok(Response::new(pb::HeartbeatResponse {
                cancel: vec![],
                reregister: true,
            })),
        }
    }

    async fn complete(
        &self,
        req: Request<pb::CompleteRequest>,
    ) -> Result<Response<pb::CompleteResponse>, Status> {
        let r = req.into_inner();
        if r.worker_id.len() > limits::MAX_WORKER_ID_BYTES
            || r.task_id.len() > limits::MAX_TASK_ID_BYTES
        {
            return Err(Status::invalid_argument(format!(
                "worker_id ≤ {} bytes, task_id ≤ {} bytes",
                limits::MAX_WORKER_ID_BYTES,
                limits::MAX_TASK_ID_BYTES
            )));
        }
        let outcome = match r.outcome {
            Some(pb::complete_request::Outcome::Output(o)) => {
                if o.result_cbor.is_empty() {
                    Ok(TaskOutput::Eval(o.values))
                } else {
                    let res = fetalfarm_shared::codec::from_bytes(&o.result_cbor, "result")
                        .map_err(|e| Status::invalid_argument(e.to_string()))?;
                    Ok(TaskOutput::Guess(Box::new(res)))
                }
            }
            Some(pb::complete_request::Outcome::Failure(f)) => {
                let kind =
                    match pb::FailureKind::try_from(f.kind).unwrap_or(pb::FailureKind::Internal) {
                        pb::FailureKind::InvalidInput => FailureKind::InvalidInput,
                        pb::FailureKind::WorkerLost => FailureKind::WorkerLost,
                        pb::FailureKind::Timeout => FailureKind::Timeout,
                        pb::FailureKind::Cancelled => FailureKind::Cancelled,
                        _ => FailureKind::Internal,
                    };
                // Kept in the job's error and the log: a bounded excerpt of it.
                Err((
                    kind,
                    fetalfarm_shared::files::bounded_message(&f.message, limits::MAX_FAILURE_CHARS),
                ))
            }
            None => return Err(Status::invalid_argument("outcome: missing")),
        };
        let (accepted, stored) =
            self.farm
                .scheduler
                .complete_acked(&r.worker_id, &r.task_id, r.attempt, outcome);
        // Answered once the result is stored (or no longer needed): an acknowledged result
        // is durable. A store that stays stuck (a full disk) is not waited on beyond the
        // worker's deadline; the driver keeps the result and goes on writing it.
        if let Some(stored) = stored {
            let _ = tokio::time::timeout(limits::ACK_WAIT, stored).await;
        }
        Ok(Response::new(pb::CompleteResponse { accepted }))
    }

    async fn get_blob(
        &self,
        req: Request<pb::GetBlobRequest>,
    ) -> Result<Response<pb::GetBlobResponse>, Status> {
        let hash = req.into_inner().hash;
        if hash.len() > limits::MAX_HASH_BYTES {
            return Err(Status::invalid_argument("hash: too long"));
        }
        let farm = self.farm.clone();
        let h = hash.clone();
        match blocking(move || Ok(farm.store.blob(&h)?)).await? {
            Some(data) => Ok(Response::new(pb::GetBlobResponse { data })),
            None => Err(Status::not_found(format!("no blob {hash}"))),
        }
    }
}

fn kind_pb(k: TaskKind) -> pb::TaskKind {
    match k {
        TaskKind::Eval => pb::TaskKind::Eval,
        TaskKind::Guess => pb::TaskKind::Guess,
        TaskKind::Residuals => pb::TaskKind::Residuals,
        TaskKind::Jacobian => pb::TaskKind::Jacobian,
        TaskKind::Stencil => pb::TaskKind::Stencil,
    }
}

fn state_pb(s: JobState) -> pb::JobState {
    match s {
        JobState::Queued => pb::JobState::Queued,
        JobState::Running => pb::JobState::Running,
        JobState::Done => pb::JobState::Done,
        JobState::Failed => pb::JobState::Failed,
        JobState::Cancelled => pb::JobState::Cancelled,
        JobState::Parked => pb::JobState::Parked,
    }
}

/// The status message of a job.
pub fn status_of(farm: &Farm, row: &JobRow) -> Result<pb::JobStatus, StoreError> {
    let results = farm.store.results(&row.id)?;
    // A stage's count includes the stages before it: per guess, the latest stage's count.
    let mut per_guess = std::collections::BTreeMap::<u32, u64>::new();
    for r in &results {
        let e = per_guess.entry(r.guess).or_default();
        *e = (*e).max(r.evaluations);
    }
    let evaluations = per_guess.values().sum::<u64>();
    Ok(pb::JobStatus {
        job_id: row.id.clone(),
        name: row.name.clone(),
        state: state_pb(row.state) as i32,
        stages_done: results.len() as u32,
        stages_total: (row.job.starts.len() * row.job.method.stages().len()) as u32,
        error: row.error.clone(),
        evaluations,
        seconds: farm.seconds(row),
        owner: row.owner.clone(),
    })
}

/// The caller, as the client interceptor found it.
fn principal<T>(req: &Request<T>) -> Result<Principal, Status> {
    req.extensions()
        .get::<Principal>()
        .cloned()
        .ok_or_else(|| Status::unauthenticated("no client identity"))
}

async fn job_row_async(farm: &Arc<Farm>, who: &Principal, id: &str) -> Result<JobRow, Status> {
    let (farm, id, who) = (farm.clone(), id.to_string(), who.clone());
    blocking(move || visible_row(&farm, &who, &id)).await
}

/// The job `id` if `who` may see it; someone else's job is "not found", as a job that does
/// not exist.
fn visible_row(farm: &Farm, who: &Principal, id: &str) -> Result<JobRow, Status> {
    let row = job_row(farm, id)?;
    if who.may_see(&row.owner) {
        Ok(row)
    } else {
        Err(Status::not_found(format!("no job {id}")))
    }
}

async fn status_async(farm: &Arc<Farm>, row: JobRow) -> Result<pb::JobStatus, Status> {
    let farm = farm.clone();
    blocking(move || Ok(status_of(&farm, &row)?)).await
}

fn job_row(farm: &Farm, id: &str) -> Result<JobRow, Status> {
    if id.is_empty() || id.len() > limits::MAX_JOB_ID_BYTES {
        return Err(Status::invalid_argument("job_id: missing or too long"));
    }
    farm.store
        .job(id)?
        .ok_or_else(|| FarmError::NoSuchJob(id.to_string()).into())
}

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send>>;

#[tonic::async_trait]
impl ClientService for Clients {
    async fn submit(
        &self,
        req: Request<pb::SubmitRequest>,
    ) -> Result<Response<pb::SubmitResponse>, Status> {
        let who = principal(&req)?;
        let r = req.into_inner();
        let nonempty = |s: &str| (!s.is_empty()).then_some(s.to_string());
        let (truth, targets) = (nonempty(&r.truth_toml), nonempty(&r.targets_csv));
        let farm = self.farm.clone();
        let user = who.user.clone();
        // Resolving runs the synthetic patient and reads the targets: off the async threads.
        let id = tokio::task::spawn_blocking(move || {
            farm.submit_as(&user, &r.spec_toml, truth.as_deref(), targets.as_deref())
        })
        .await
        .map_err(internal)??;
        tracing::info!(job = %id, user = %who.user, "job accepted");
        Ok(Response::new(pb::SubmitResponse { job_id: id }))
    }

    type WatchStream = EventStream;

    async fn watch(
        &self,
        req: Request<pb::WatchRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let who = principal(&req)?;
        let slot = self.watches.take(&who.user, req.remote_addr())?;
        let id = req.into_inner().job_id;
        let farm = self.farm.clone();
        let mut rx = farm.events.subscribe();
        let row = job_row_async(&farm, &who, &id).await?;
        let done_already = row.state.is_idle();
        let first = status_async(&farm, row).await?;
        let stream = async_stream(move |tx| async move {
            if tx
                .send(Ok(pb::JobEvent {
                    status: Some(first),
                    ..Default::default()
                }))
                .await
                .is_err()
                || done_already
            {
                return;
            }
            loop {
                // A damaged store advances no job: the watch ends, saying why.
                if let Err(e) = farm.store.check_sound() {
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
                let next = tokio::select! {
                    // The client went away: end now, not at the next send.
                    _ = tx.closed() => return,
                    n = tokio::time::timeout(Duration::from_secs(2), rx.recv()) => n,
                };
                let ev = match next {
                    Ok(Ok(ev)) if ev.job_id == id => Some(ev),
                    Ok(Ok(_)) => continue,
                    Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(_))) => None,
                    Ok(Err(_)) => return,
                    Err(_) => None, // a periodic status
                };
                let Ok(row) = job_row_async(&farm, &who, &id).await else {
                    return;
                };
                let idle = row.state.is_idle();
                let Ok(status) = status_async(&farm, row).await else {
                    return;
                };
                let msg = match &ev {
                    Some(ev) => pb::JobEvent {
                        status: Some(status),
                        guess: ev.guess,
                        method: ev.method.name().to_string(),
                        fraction: ev.fraction,
                        best: ev.best,
                        stage_finished: ev.stage_finished,
                        lm_iteration: ev.lm.map_or(0, |l| l.iteration),
                        lm_max_iterations: ev.lm.map_or(0, |l| l.max_iterations),
                        lm_lambda: ev.lm.map_or(0.0, |l| l.lambda),
                    },
                    None => pb::JobEvent {
                        status: Some(status),
                        ..Default::default()
                    },
                };
                if tx.send(Ok(msg)).await.is_err() || idle {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(Slotted {
            inner: stream,
            _slot: slot,
        })))
    }

    async fn status(&self, req: Request<pb::JobRef>) -> Result<Response<pb::JobStatus>, Status> {
        let who = principal(&req)?;
        let row = job_row_async(&self.farm, &who, &req.into_inner().job_id).await?;
        Ok(Response::new(status_async(&self.farm, row).await?))
    }

    async fn results(
        &self,
        req: Request<pb::JobRef>,
    ) -> Result<Response<pb::ResultsResponse>, Status> {
        let who = principal(&req)?;
        let row = job_row_async(&self.farm, &who, &req.into_inner().job_id).await?;
        let farm = self.farm.clone();
        let study = tokio::task::spawn_blocking(move || farm.study(&row))
            .await
            .map_err(internal)??;
        Ok(Response::new(pb::ResultsResponse {
            study_json: serde_json::to_vec(&study).map_err(internal)?,
        }))
    }

    async fn cancel(&self, req: Request<pb::JobRef>) -> Result<Response<pb::JobStatus>, Status> {
        let who = principal(&req)?;
        let id = req.into_inner().job_id;
        let farm = self.farm.clone();
        let status = blocking(move || {
            visible_row(&farm, &who, &id)?;
            farm.cancel(&id)?;
            tracing::info!(job = %id, user = %who.user, "cancelled");
            let row = job_row(&farm, &id)?;
            Ok(status_of(&farm, &row)?)
        })
        .await?;
        Ok(Response::new(status))
    }

    async fn list(
        &self,
        req: Request<pb::ListRequest>,
    ) -> Result<Response<pb::ListResponse>, Status> {
        let who = principal(&req)?;
        let farm = self.farm.clone();
        let jobs = blocking(move || {
            let rows = farm
                .store
                .jobs_visible(who.sees_only(), limits::MAX_JOBS_LISTED)?;
            Ok(rows
                .iter()
                .filter(|r| who.may_see(&r.owner))
                .map(|r| status_of(&farm, r))
                .collect::<Result<_, _>>()?)
        })
        .await?;
        Ok(Response::new(pb::ListResponse { jobs }))
    }

    async fn delete(
        &self,
        req: Request<pb::JobRef>,
    ) -> Result<Response<pb::DeleteResponse>, Status> {
        let who = principal(&req)?;
        let id = req.into_inner().job_id;
        let farm = self.farm.clone();
        blocking(move || {
            visible_row(&farm, &who, &id)?;
            farm.delete(&id).map_err(|e| match e {
                DeleteError::NotFound => Status::not_found(format!("no job {id}")),
                DeleteError::Running(_) => Status::failed_precondition(format!("job {id}: {e}")),
                DeleteError::Store(_) => Status::internal(e.to_string()),
            })?;
            tracing::info!(job = %id, user = %who.user, "deleted");
            Ok(Response::new(pb::DeleteResponse { job_id: id }))
        })
        .await
    }
}

/// A stream fed by a spawned producer through a small channel.
fn async_stream<F, Fut>(f: F) -> impl Stream<Item = Result<pb::JobEvent, Status>> + Unpin
where
    F: FnOnce(tokio::sync::mpsc::Sender<Result<pb::JobEvent, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    tokio::spawn(f(tx));
    tokio_stream::wrappers::ReceiverStream::new(rx)
}
