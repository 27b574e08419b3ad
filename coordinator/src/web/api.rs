//! The JSON API behind the pages (documented in docs/WEB.md).

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde_json::Value;

use fetalfarm_shared::job::{Job, Method};
use fetalfarm_shared::limits;
use fetalfarm_shared::methods::study::{RunResult, method_stats};
use fetalfarm_shared::{NUM_PARAMS, PARAM_NAMES, ParameterSet, Simulator, TRACING_NAMES};

use super::App;
use crate::farm::Farm;
use crate::farm::auth::Principal;
use crate::farm::driver::DeleteError;
use crate::farm::scheduler::WorkerView;
use crate::farm::service::status_of;
use crate::farm::store::{JobRow, JobState};

/// An error answer: a status and `{"error": "…"}`.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub message: String,
}

impl ApiError {
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
        }
    }
    fn internal(e: impl std::fmt::Display) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (
            self.status,
            Json(serde_json::json!({ "error": self.message })),
        )
            .into_response()
    }
}

type ApiResult<T> = Result<T, ApiError>;

/// A job in the list.
#[derive(Debug, Serialize)]
pub struct JobSummary {
    pub id: String,
    pub name: String,
    pub state: &'static str,
    pub error: String,
    /// Who submitted it.
    pub owner: String,
    pub method: &'static str,
    pub case: String,
    pub guesses: usize,
    /// Stages (method × guess) finished, and in all.
    pub stages_done: u32,
    pub stages_total: u32,
    /// Forward runs so far.
    pub evaluations: u64,
    /// Wall time so far, s.
    pub seconds: f64,
    /// Unix times, s.
    pub created: f64,
    pub finished: Option<f64>,
}

fn summary(farm: &Farm, row: &JobRow) -> ApiResult<JobSummary> {
    let st = status_of(farm, row).map_err(ApiError::internal)?;
    Ok(JobSummary {
        id: row.id.clone(),
        name: row.name.clone(),
        state: row.state.as_str(),
        error: row.error.clone(),
        owner: row.owner.clone(),
        method: row.job.method.name(),
        case: row.job.observed_label.clone(),
        guesses: row.job.starts.len(),
        stages_done: st.stages_done,
        stages_total: st.stages_total,
        evaluations: st.evaluations,
        seconds: st.seconds,
        created: row.created,
        finished: row.finished,
    })
}

/// The job `id` if `who` may see it (someone else's job is "not found", not "forbidden").
fn visible_job(farm: &Farm, who: &Principal, id: &str) -> ApiResult<JobRow> {
    if id.is_empty() || id.len() > 64 {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "job id: missing or too long",
        ));
    }
    match farm.store.job(id).map_err(ApiError::internal)? {
        Some(row) if who.may_see(&row.owner) => Ok(row),
        _ => Err(ApiError::new(StatusCode::NOT_FOUND, format!("no job {id}"))),
    }
}

/// Runs blocking work (SQLite, forward runs, report files) off the async threads.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> ApiResult<T> + Send + 'static,
) -> ApiResult<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(ApiError::internal)?
}

#[derive(Serialize)]
pub struct JobList {
    jobs: Vec<JobSummary>,
}

/// `GET /api/jobs`: the jobs this client may see, oldest first.
pub async fn jobs(State(app): State<App>, headers: HeaderMap) -> ApiResult<Json<JobList>> {
    let (who, _) = app.sessions.who(&headers)?;
    let farm = app.farm.clone();
    blocking(move || {
        let rows = farm
            .store
            .jobs_visible(who.sees_only(), limits::MAX_JOBS_LISTED)
            .map_err(ApiError::internal)?;
        Ok(Json(JobList {
            jobs: rows
                .iter()
                .filter(|r| who.may_see(&r.owner))
                .map(|r| summary(&farm, r))
                .collect::<ApiResult<_>>()?,
        }))
    })
    .await
}

/// One stage's objective after each of its iterations.
#[derive(Debug, Serialize)]
pub struct Series {
    pub method: &'static str,
    pub finished: bool,
    /// `null` where not finite.
    pub values: Vec<f64>,
}

/// A finished stage of a guess.
#[derive(Debug, Serialize)]
pub struct StageView {
    pub method: &'static str,
    pub objective: f64,
    pub evaluations: u64,
    pub seconds: f64,
    pub iterations: u64,
    pub termination: String,
}

/// One guess of a job.
#[derive(Debug, Serialize)]
pub struct GuessView {
    pub guess: u32,
    /// The stage running or last finished, and whether the guess is through.
    pub stage: &'static str,
    pub state: &'static str,
    /// Fraction of the stage in flight done.
    pub fraction: f64,
    /// Best objective so far.
    pub best: Option<f64>,
    pub stages: Vec<StageView>,
    /// The objective over iterations, stage by stage.
    pub trace: Vec<Series>,
}

/// One row of the parameter table (final-stage estimates of the finished guesses).
#[derive(Debug, Serialize, PartialEq)]
pub struct ParamRow {
    pub name: &'static str,
    pub free: bool,
    pub truth: Option<f64>,
    /// The estimate of the best guess.
    pub estimate: f64,
    /// Over the finished guesses: mean, σ (100·sd/mean), x̄ (mean signed % error).
    pub mean: f64,
    pub sigma: Option<f64>,
    pub xbar: Option<f64>,
    /// From the results when the method gives them: 95% interval and sd in log units.
    pub interval95: Option<[f64; 2]>,
    pub sd_log: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct BestView {
    pub guess: u32,
    pub method: &'static str,
    pub objective: f64,
}

/// `GET /api/jobs/{id}`.
#[derive(Debug, Serialize)]
pub struct JobDetail {
    #[serde(flatten)]
    pub summary: JobSummary,
    pub metric: String,
    pub seed: u64,
    pub observed: Vec<&'static str>,
    pub free: Vec<&'static str>,
    pub truth_known: bool,
    pub guess_list: Vec<GuessView>,
    pub best: Option<BestView>,
    /// Once a guess has finished its last stage.
    pub parameters: Vec<ParamRow>,
    /// The results' identifiability section, when they carry one.
    pub identifiability: Option<Value>,
    /// Report files to download (finished jobs).
    pub files: Vec<String>,
}

fn guess_views(
    job: &Job,
    farm: &Farm,
    id: &str,
    results: &[RunResult],
    app: &App,
) -> Vec<GuessView> {
    let live = app.live.job(id);
    let stages = job.method.stages();
    let last = *stages.last().expect("a stage");
    (0..job.starts.len() as u32)
        .map(|g| {
            let mine: Vec<&RunResult> = results.iter().filter(|r| r.guess == g).collect();
            let mut trace: Vec<Series> = mine
                .iter()
                .map(|r| Series {
                    method: r.method.name(),
                    finished: true,
                    values: r.trace.clone(),
                })
                .collect();
            let done = mine.iter().any(|r| r.method == last);
            let mut best = mine.iter().map(|r| r.objective).reduce(f64::min);
            let mut stage = mine.last().map(|r| r.method.name());
            let mut fraction = if done { 1.0 } else { 0.0 };
            let mut state = if done { "done" } else { "waiting" };
            if !done {
                // The stage in flight: its events, or (a PSI search, also after a
                // restart) its stored state.
                let next = stages[mine.len().min(stages.len() - 1)];
                let from_events = live.get(&g).filter(|s| s.method == next);
                let psi = (next == Method::Psi)
                    .then(|| farm.store.psi(id, g).ok().flatten())
                    .flatten();
                let (values, frac, b) = match (psi, from_events) {
                    (Some(p), _) => (p.trace.clone(), p.progress(), Some(p.best().1)),
                    (None, Some(s)) => (s.history.clone(), s.fraction, Some(s.best)),
                    (None, None) => (Vec::new(), 0.0, None),
                };
                if !values.is_empty() || b.is_some() {
                    state = "running";
                }
                stage = Some(next.name());
                fraction = frac;
                if let Some(b) = b.filter(|b| b.is_finite()) {
                    best = Some(best.map_or(b, |x: f64| x.min(b)));
                }
                trace.push(Series {
                    method: next.name(),
                    finished: false,
                    values,
                });
            }
            GuessView {
                guess: g,
                stage: stage.unwrap_or(stages[0].name()),
                state,
                fraction,
                best,
                stages: mine
                    .iter()
                    .map(|r| StageView {
                        method: r.method.name(),
                        objective: r.objective,
                        evaluations: r.evaluations,
                        seconds: r.seconds,
                        iterations: r.iterations,
                        termination: r.termination.clone(),
                    })
                    .collect(),
                trace,
            }
        })
        .collect()
}

/// A per-parameter pair from a results value: an array of 72 (by parameter), an array the
/// length of the free parameters, or an object keyed by name.
fn per_param<'a>(v: Option<&'a Value>, i: usize, free: &[usize]) -> Option<&'a Value> {
    match v? {
        Value::Array(a) if a.len() == NUM_PARAMS => a.get(i),
        Value::Array(a) if a.len() == free.len() => {
            free.iter().position(|&f| f == i).and_then(|k| a.get(k))
        }
        Value::Object(o) => o.get(PARAM_NAMES[i]),
        _ => None,
    }
}

fn interval_of(v: Option<&Value>) -> Option<[f64; 2]> {
    match v? {
        Value::Array(a) if a.len() == 2 => Some([a[0].as_f64()?, a[1].as_f64()?]),
        Value::Object(o) => Some([
            o.get("lo").or(o.get("low"))?.as_f64()?,
            o.get("hi").or(o.get("high"))?.as_f64()?,
        ]),
        _ => None,
    }
}

/// The parameter table: the best final estimate, the spread over the finished guesses, and
/// the best run's intervals when its results carry `interval95` / `sd_log`.
pub fn parameter_table(job: &Job, results: &[RunResult]) -> (Vec<ParamRow>, Option<Value>) {
    let last = *job.method.stages().last().expect("a stage");
    let finals: Vec<&RunResult> = results.iter().filter(|r| r.method == last).collect();
    let Some(best) = finals
        .iter()
        .min_by(|a, b| a.objective.total_cmp(&b.objective))
    else {
        return (Vec::new(), None);
    };
    let best_json = serde_json::to_value(best).unwrap_or(Value::Null);
    let free = &job.bounds.free;
    let stats = job.truth.map(|t| {
        let owned: Vec<RunResult> = finals.iter().map(|r| (*r).clone()).collect();
        method_stats(&owned, &t)
    });
    let stat = stats
        .as_ref()
        .and_then(|s| s.iter().find(|m| m.method == last));
    let rows = (0..NUM_PARAMS)
        .map(|i| {
            let vals: Vec<f64> = finals.iter().map(|r| r.estimate.get(i)).collect();
            let n = vals.len() as f64;
            let mean = vals.iter().sum::<f64>() / n;
            let sd = if vals.len() > 1 {
                (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
            } else {
                f64::NAN
            };
            ParamRow {
                name: PARAM_NAMES[i],
                free: free.contains(&i),
                truth: job.truth.map(|t| t.get(i)),
                estimate: best.estimate.get(i),
                mean,
                sigma: stat
                    .map(|s| s.params[i].sigma)
                    .or(Some(100.0 * sd / mean))
                    .filter(|v| v.is_finite()),
                xbar: stat.map(|s| s.params[i].xbar).filter(|v| v.is_finite()),
                interval95: interval_of(per_param(best_json.get("interval95"), i, free)),
                sd_log: per_param(best_json.get("sd_log"), i, free).and_then(Value::as_f64),
            }
        })
        .collect();
    (rows, best_json.get("identifiability").cloned())
}

/// `GET /api/jobs/{id}`: the job, each guess's stage and objective over iterations, the
/// parameter table, and the files to download once it is done.
pub async fn job(
    State(app): State<App>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<JobDetail>> {
    let (who, _) = app.sessions.who(&headers)?;
    let a = app.clone();
    blocking(move || {
        let farm = &a.farm;
        let row = visible_job(farm, &who, &id)?;
        let results = farm.store.results(&id).map_err(ApiError::internal)?;
        let job = &row.job;
        let guess_list = guess_views(job, farm, &id, &results, &a);
        let last = *job.method.stages().last().expect("a stage");
        let best = results
            .iter()
            .filter(|r| r.method == last)
            .min_by(|x, y| x.objective.total_cmp(&y.objective))
            .map(|r| BestView {
                guess: r.guess,
                method: r.method.name(),
                objective: r.objective,
            });
        let (parameters, mut identifiability) = parameter_table(job, &results);
        let files = if row.state == JobState::Done {
            let f = a
                .files
                .get_or_build(farm, &row)
                .map_err(ApiError::internal)?;
            if identifiability.is_none() {
                identifiability = f.identifiability.clone();
            }
            f.files.iter().map(|(n, _)| n.clone()).collect()
        } else {
            Vec::new()
        };
        Ok(Json(JobDetail {
            summary: summary(farm, &row)?,
            metric: job.metric.label().to_string(),
            seed: job.seed,
            observed: job.objective.targets.names(),
            free: job.bounds.free.iter().map(|&i| PARAM_NAMES[i]).collect(),
            truth_known: job.truth.is_some(),
            guess_list,
            best,
            parameters,
            identifiability,
            files,
        }))
    })
    .await
}

/// `POST /api/jobs/{id}/cancel`.
pub async fn cancel(
    State(app): State<App>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<JobSummary>> {
    let who = app.sessions.who_for_change(&headers)?;
    let farm = app.farm.clone();
    blocking(move || {
        let row = visible_job(&farm, &who, &id)?;
        if row.state.is_final() {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                format!("job {id} has ended ({})", row.state.as_str()),
            ));
        }
        farm.cancel(&id)
            .map_err(|e| ApiError::new(StatusCode::CONFLICT, e.to_string()))?;
        tracing::info!(job = %id, user = %who.user, "cancelled from the web page");
        let row = visible_job(&farm, &who, &id)?;
        Ok(Json(summary(&farm, &row)?))
    })
    .await
}

#[derive(Serialize)]
pub struct Deleted {
    deleted: String,
}

/// `POST /api/jobs/{id}/delete`: deletes a job that is not queued or running, with
/// everything stored for it.
pub async fn delete(
    State(app): State<App>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<Deleted>> {
    let who = app.sessions.who_for_change(&headers)?;
    let a = app.clone();
    blocking(move || {
        visible_job(&a.farm, &who, &id)?;
        a.farm.delete(&id).map_err(|e| match e {
            DeleteError::NotFound => ApiError::new(StatusCode::NOT_FOUND, format!("no job {id}")),
            DeleteError::Running(_) => {
                ApiError::new(StatusCode::CONFLICT, format!("job {id}: {e}"))
            }
            DeleteError::Store(_) => ApiError::internal(e),
        })?;
        a.files.forget(&id);
        tracing::info!(job = %id, user = %who.user, "deleted from the web page");
        Ok(Json(Deleted { deleted: id }))
    })
    .await
}

/// The best parameter set of a job so far: the best finished stage of the latest kind, or
/// the best point of the PSI searches in flight.
fn current_best(
    farm: &Farm,
    row: &JobRow,
    results: &[RunResult],
) -> Option<(ParameterSet, BestView)> {
    let stages = row.job.method.stages();
    for m in stages.iter().rev() {
        if let Some(r) = results
            .iter()
            .filter(|r| r.method == *m)
            .min_by(|a, b| a.objective.total_cmp(&b.objective))
        {
            return Some((
                r.estimate,
                BestView {
                    guess: r.guess,
                    method: r.method.name(),
                    objective: r.objective,
                },
            ));
        }
    }
    (0..row.job.starts.len() as u32)
        .filter_map(|g| {
            let p = farm.store.psi(&row.id, g).ok().flatten()?;
            let (x, v) = p.best();
            v.is_finite().then_some((x, g, v))
        })
        .min_by(|a, b| a.2.total_cmp(&b.2))
        .map(|(x, g, v)| {
            (
                x,
                BestView {
                    guess: g,
                    method: Method::Psi.name(),
                    objective: v,
                },
            )
        })
}

#[derive(Debug, Serialize)]
pub struct FitPlot {
    pub tracing: &'static str,
    pub svg: String,
}

#[derive(Debug, Serialize)]
pub struct FitView {
    pub best: Option<BestView>,
    pub plots: Vec<FitPlot>,
}

/// `GET /api/jobs/{id}/fit`: the current best fit against each observed target tracing, as
/// SVG.
pub async fn fit(
    State(app): State<App>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<FitView>> {
    let (who, _) = app.sessions.who(&headers)?;
    let farm = app.farm.clone();
    blocking(move || {
        let row = visible_job(&farm, &who, &id)?;
        let results = farm.store.results(&id).map_err(ApiError::internal)?;
        let Some((x, best)) = current_best(&farm, &row, &results) else {
            return Ok(Json(FitView {
                best: None,
                plots: Vec::new(),
            }));
        };
        let job = &row.job;
        let sim = Simulator::new(job.sim).map_err(ApiError::internal)?;
        let run = fetalfarm_shared::fit::evaluator::map_runs(&sim, &[x], 1, &|t| {
            job.objective
                .targets
                .observed
                .iter()
                .map(|&i| t.last_cycle(i).to_vec())
                .collect::<Vec<_>>()
        })
        .pop()
        .expect("one run");
        let fitted = run.map_err(|e| ApiError::internal(format!("the best fit diverged: {e}")))?;
        let t = &job.objective.targets;
        let mut plots = Vec::with_capacity(t.observed.len());
        for (j, &i) in t.observed.iter().enumerate() {
            plots.push(FitPlot {
                tracing: TRACING_NAMES[i],
                svg: super::plots::tracing_svg(
                    TRACING_NAMES[i],
                    &t.values[j],
                    &fitted[j],
                    job.sim.dt,
                )
                .map_err(ApiError::internal)?,
            });
        }
        Ok(Json(FitView {
            best: Some(best),
            plots,
        }))
    })
    .await
}

/// The report files of a finished job, built once (as `fetalfarm results` writes them).
pub struct JobFiles {
    pub files: Vec<(String, Vec<u8>)>,
    pub identifiability: Option<Value>,
}

/// The report files of the last few finished jobs asked for.
#[derive(Default)]
pub struct FileCache {
    inner: Mutex<Cached>,
}

/// The files by job, and the jobs in the order they were built.
#[derive(Default)]
struct Cached {
    by_job: HashMap<String, Arc<JobFiles>>,
    order: VecDeque<String>,
}

/// Finished jobs whose files are kept in memory.
const CACHED_JOBS: usize = 8;

impl FileCache {
    /// Drops a job's files (a deleted job).
    pub fn forget(&self, id: &str) {
        let mut g = self.inner.lock().expect("no panics");
        g.by_job.remove(id);
        g.order.retain(|j| j != id);
    }

    pub fn get_or_build(&self, farm: &Farm, row: &JobRow) -> Result<Arc<JobFiles>, String> {
        if let Some(f) = self.inner.lock().expect("no panics").by_job.get(&row.id) {
            return Ok(f.clone());
        }
        let study = farm.study(row).map_err(|e| e.to_string())?;
        let dir = tempfile::tempdir().map_err(|e| format!("a scratch directory: {e}"))?;
        fetalfarm_shared::report::study::write_study(dir.path(), &study)?;
        let mut files: Vec<(String, Vec<u8>)> = Vec::new();
        for e in std::fs::read_dir(dir.path()).map_err(|e| e.to_string())? {
            let e = e.map_err(|e| e.to_string())?;
            let name = e.file_name().to_string_lossy().into_owned();
            if e.path().is_file() {
                files.push((name, std::fs::read(e.path()).map_err(|e| e.to_string())?));
            }
        }
        // report.md first, then results.json, then the rest by name.
        files.sort_by_key(|(n, _)| {
            (
                match n.as_str() {
                    "report.md" => 0,
                    "results.json" => 1,
                    n if n.ends_with(".csv") => 2,
                    _ => 3,
                },
                n.clone(),
            )
        });
        let identifiability = files
            .iter()
            .find(|(n, _)| n == "results.json")
            .and_then(|(_, b)| serde_json::from_slice::<Value>(b).ok())
            .and_then(|v| v.get("identifiability").cloned());
        let built = Arc::new(JobFiles {
            files,
            identifiability,
        });
        let mut g = self.inner.lock().expect("no panics");
        let Cached { by_job: map, order } = &mut *g;
        if map.insert(row.id.clone(), built.clone()).is_none() {
            order.push_back(row.id.clone());
        }
        while order.len() > CACHED_JOBS {
            if let Some(old) = order.pop_front() {
                map.remove(&old);
            }
        }
        Ok(built)
    }
}

fn finished_files(app: &App, who: &Principal, id: &str) -> ApiResult<Arc<JobFiles>> {
    let row = visible_job(&app.farm, who, id)?;
    if row.state != JobState::Done {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            format!(
                "job {id} is {}: its files come once it is done",
                row.state.as_str()
            ),
        ));
    }
    app.files
        .get_or_build(&app.farm, &row)
        .map_err(ApiError::internal)
}

#[derive(Serialize)]
pub struct FileList {
    files: Vec<FileEntry>,
}

#[derive(Serialize)]
struct FileEntry {
    name: String,
    bytes: usize,
    url: String,
}

/// `GET /api/jobs/{id}/files`: the report files of a finished job.
pub async fn files(
    State(app): State<App>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<FileList>> {
    let (who, _) = app.sessions.who(&headers)?;
    let a = app.clone();
    blocking(move || {
        let f = finished_files(&a, &who, &id)?;
        Ok(Json(FileList {
            files: f
                .files
                .iter()
                .map(|(n, b)| FileEntry {
                    name: n.clone(),
                    bytes: b.len(),
                    url: format!("/api/jobs/{id}/files/{n}"),
                })
                .collect(),
        }))
    })
    .await
}

fn content_type(name: &str) -> &'static str {
    match name.rsplit('.').next() {
        Some("json") => "application/json",
        Some("csv") => "text/csv; charset=utf-8",
        Some("svg") => "image/svg+xml",
        Some("md") => "text/markdown; charset=utf-8",
        _ => "application/octet-stream",
    }
}

/// `GET /api/jobs/{id}/files/{name}`: one report file.
pub async fn file(
    State(app): State<App>,
    Path((id, name)): Path<(String, String)>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let (who, _) = app.sessions.who(&headers)?;
    let a = app.clone();
    blocking(move || {
        let f = finished_files(&a, &who, &id)?;
        let Some((_, body)) = f.files.iter().find(|(n, _)| *n == name) else {
            return Err(ApiError::new(
                StatusCode::NOT_FOUND,
                format!(
                    "job {id} has no file {}",
                    fetalfarm_shared::files::excerpt(&name, 100)
                ),
            ));
        };
        let disposition = format!("inline; filename=\"{id}-{name}\"");
        Ok((
            [
                (header::CONTENT_TYPE, content_type(&name).to_string()),
                (header::CONTENT_DISPOSITION, disposition),
            ],
            body.clone(),
        )
            .into_response())
    })
    .await
}

#[derive(Serialize)]
pub struct WorkerRow {
    #[serde(flatten)]
    pub worker: WorkerView,
    /// Forward runs per second since it registered.
    pub runs_per_second: f64,
}

#[derive(Serialize)]
pub struct WorkerList {
    pub workers: Vec<WorkerRow>,
    pub tasks_queued: usize,
    pub tasks_running: usize,
    pub slots: u64,
}

/// `GET /api/workers`: the live workers.
pub async fn workers(State(app): State<App>, headers: HeaderMap) -> ApiResult<Json<WorkerList>> {
    app.sessions.who(&headers)?;
    let snap = app.farm.scheduler.snapshot();
    let workers: Vec<WorkerRow> = app
        .farm
        .scheduler
        .workers()
        .into_iter()
        .map(|w| WorkerRow {
            runs_per_second: w.evaluations as f64 / w.up_seconds.max(1e-3),
            worker: w,
        })
        .collect();
    Ok(Json(WorkerList {
        slots: workers.iter().map(|w| w.worker.slots as u64).sum(),
        workers,
        tasks_queued: snap.queued,
        tasks_running: snap.running,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_are_read_by_parameter_free_index_or_name() {
        let free = vec![3, 10];
        let by72: Value = Value::Array(
            (0..NUM_PARAMS)
                .map(|i| serde_json::json!([i as f64, i as f64 + 1.0]))
                .collect(),
        );
        assert_eq!(
            interval_of(per_param(Some(&by72), 10, &free)),
            Some([10.0, 11.0])
        );
        let byfree = serde_json::json!([[1.0, 2.0], [3.0, 4.0]]);
        assert_eq!(
            interval_of(per_param(Some(&byfree), 10, &free)),
            Some([3.0, 4.0])
        );
        assert_eq!(interval_of(per_param(Some(&byfree), 4, &free)), None);
        let byname = serde_json::json!({ PARAM_NAMES[3]: {"lo": 0.5, "hi": 0.7} });
        assert_eq!(
            interval_of(per_param(Some(&byname), 3, &free)),
            Some([0.5, 0.7])
        );
        assert_eq!(per_param(None, 3, &free), None);
    }
}
