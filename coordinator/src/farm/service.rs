//! The gRPC services: translate requests into calls on the [`Farm`] and its scheduler.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use fetalfarm_proto::v1 as pb;
use fetalfarm_proto::v1::client_service_server::ClientService;
use fetalfarm_proto::v1::worker_service_server::WorkerService;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use super::Farm;
use super::scheduler::{FailureKind, TaskOutput, TaskSpec};
use super::store::{JobRow, JobState};

pub struct Workers {
    pub farm: Arc<Farm>,
}

pub struct Clients {
    pub farm: Arc<Farm>,
}

fn internal<E: std::fmt::Display>(e: E) -> Status {
    Status::internal(e.to_string())
}

#[tonic::async_trait]
impl WorkerService for Workers {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterResponse>, Status> {
        let r = req.into_inner();
        if r.slots == 0 || r.slots > 1024 {
            return Err(Status::invalid_argument("slots must be in 1..=1024"));
        }
        if r.name.len() > 200 {
            return Err(Status::invalid_argument("name: at most 200 bytes"));
        }
        let id = self.farm.scheduler.register(&r.name, r.slots);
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
        let wait = Duration::from_millis(r.wait_ms.min(30_000));
        let max = (r.max_tasks as usize).clamp(1, 64);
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
                match &*t.spec {
                    TaskSpec::Eval { context, params } => {
                        out.kind = pb::TaskKind::Eval as i32;
                        out.objective_hash = context.clone();
                        out.params = params.clone();
                    }
                    TaskSpec::Guess {
                        context, task_json, ..
                    } => {
                        out.kind = pb::TaskKind::Guess as i32;
                        out.objective_hash = context.clone();
                        out.guess_json = task_json.clone();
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
                Err((kind, f.message))
            }
            None => return Err(Status::invalid_argument("outcome: missing")),
        };
        let accepted = self
            .farm
            .scheduler
            .complete(&r.worker_id, &r.task_id, r.attempt, outcome);
        Ok(Response::new(pb::CompleteResponse { accepted }))
    }

    async fn get_blob(
        &self,
        req: Request<pb::GetBlobRequest>,
    ) -> Result<Response<pb::GetBlobResponse>, Status> {
        let hash = req.into_inner().hash;
        match self.farm.store.blob(&hash).map_err(internal)? {
            Some(data) => Ok(Response::new(pb::GetBlobResponse { data })),
            None => Err(Status::not_found(format!("no blob {hash}"))),
        }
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
pub fn status_of(farm: &Farm, row: &JobRow) -> pb::JobStatus {
    let results = farm.store.results(&row.id).unwrap_or_default();
    // A stage's count includes the stages before it: per guess, the latest stage's count.
    let mut per_guess = std::collections::BTreeMap::<u32, u64>::new();
    for r in &results {
        let e = per_guess.entry(r.guess).or_default();
        *e = (*e).max(r.evaluations);
    }
    let evaluations = per_guess.values().sum::<u64>();
    pb::JobStatus {
        job_id: row.id.clone(),
        name: row.name.clone(),
        state: state_pb(row.state) as i32,
        stages_done: results.len() as u32,
        stages_total: (row.job.starts.len() * row.job.method.stages().len()) as u32,
        error: row.error.clone(),
        evaluations,
        seconds: farm.seconds(row),
    }
}

fn job_row(farm: &Farm, id: &str) -> Result<JobRow, Status> {
    if id.is_empty() || id.len() > 64 {
        return Err(Status::invalid_argument("job_id: missing or too long"));
    }
    farm.store
        .job(id)
        .map_err(internal)?
        .ok_or_else(|| Status::not_found(format!("no job {id}")))
}

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send>>;

#[tonic::async_trait]
impl ClientService for Clients {
    async fn submit(
        &self,
        req: Request<pb::SubmitRequest>,
    ) -> Result<Response<pb::SubmitResponse>, Status> {
        let r = req.into_inner();
        let nonempty = |s: &str| (!s.is_empty()).then_some(s.to_string());
        let (truth, targets) = (nonempty(&r.truth_toml), nonempty(&r.targets_csv));
        let farm = self.farm.clone();
        // Resolving runs the synthetic patient and reads the targets: off the async threads.
        let id = tokio::task::spawn_blocking(move || {
            farm.submit(&r.spec_toml, truth.as_deref(), targets.as_deref())
        })
        .await
        .map_err(internal)?
        .map_err(Status::invalid_argument)?;
        tracing::info!(job = %id, "job accepted");
        Ok(Response::new(pb::SubmitResponse { job_id: id }))
    }

    type WatchStream = EventStream;

    async fn watch(
        &self,
        req: Request<pb::WatchRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let id = req.into_inner().job_id;
        let row = job_row(&self.farm, &id)?;
        let farm = self.farm.clone();
        let mut rx = farm.events.subscribe();
        let first = status_of(&farm, &row);
        let done_already = row.state.is_idle();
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
                let ev = match tokio::time::timeout(Duration::from_secs(2), rx.recv()).await {
                    Ok(Ok(ev)) if ev.job_id == id => Some(ev),
                    Ok(Ok(_)) => continue,
                    Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(_))) => None,
                    Ok(Err(_)) => return,
                    Err(_) => None, // a periodic status
                };
                let Ok(Some(row)) = farm.store.job(&id) else {
                    return;
                };
                let status = status_of(&farm, &row);
                let msg = match &ev {
                    Some(ev) => pb::JobEvent {
                        status: Some(status),
                        guess: ev.guess,
                        method: ev.method.name().to_string(),
                        fraction: ev.fraction,
                        best: ev.best,
                        stage_finished: ev.stage_finished,
                    },
                    None => pb::JobEvent {
                        status: Some(status),
                        ..Default::default()
                    },
                };
                if tx.send(Ok(msg)).await.is_err() || row.state.is_idle() {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn status(&self, req: Request<pb::JobRef>) -> Result<Response<pb::JobStatus>, Status> {
        let row = job_row(&self.farm, &req.into_inner().job_id)?;
        Ok(Response::new(status_of(&self.farm, &row)))
    }

    async fn results(
        &self,
        req: Request<pb::JobRef>,
    ) -> Result<Response<pb::ResultsResponse>, Status> {
        let row = job_row(&self.farm, &req.into_inner().job_id)?;
        let farm = self.farm.clone();
        let study = tokio::task::spawn_blocking(move || farm.study(&row))
            .await
            .map_err(internal)?
            .map_err(Status::internal)?;
        Ok(Response::new(pb::ResultsResponse {
            study_json: serde_json::to_vec(&study).map_err(internal)?,
        }))
    }

    async fn cancel(&self, req: Request<pb::JobRef>) -> Result<Response<pb::JobStatus>, Status> {
        let id = req.into_inner().job_id;
        job_row(&self.farm, &id)?;
        self.farm.cancel(&id).map_err(Status::failed_precondition)?;
        let row = job_row(&self.farm, &id)?;
        Ok(Response::new(status_of(&self.farm, &row)))
    }

    async fn list(
        &self,
        _req: Request<pb::ListRequest>,
    ) -> Result<Response<pb::ListResponse>, Status> {
        let rows = self.farm.store.jobs().map_err(internal)?;
        Ok(Response::new(pb::ListResponse {
            jobs: rows.iter().map(|r| status_of(&self.farm, r)).collect(),
        }))
    }
}

/// A stream fed by a spawned producer through a small channel.
fn async_stream<F, Fut>(f: F) -> impl Stream<Item = Result<pb::JobEvent, Status>>
where
    F: FnOnce(tokio::sync::mpsc::Sender<Result<pb::JobEvent, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    tokio::spawn(f(tx));
    tokio_stream::wrappers::ReceiverStream::new(rx)
}
