//! The farm's client: the same gRPC client as `fetalfarm submit/watch/results`
//! (`fetalfarm_coordinator::client`), on a runtime of its own, without the GIL while it waits.

use std::time::Duration;

use fetalfarm_coordinator::client::{self as farm_client, is_final, state_name};
use fetalfarm_proto::v1 as pb;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::{calibrate, errors};

fn status_dict<'py>(py: Python<'py>, s: &pb::JobStatus) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("job_id", &s.job_id)?;
    d.set_item("name", &s.name)?;
    d.set_item("state", state_name(s.state))?;
    d.set_item("stages_done", s.stages_done)?;
    d.set_item("stages_total", s.stages_total)?;
    d.set_item("evaluations", s.evaluations)?;
    d.set_item("seconds", s.seconds)?;
    d.set_item("error", (!s.error.is_empty()).then_some(&s.error))?;
    Ok(d)
}

fn event_dict<'py>(py: Python<'py>, ev: &pb::JobEvent) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    if let Some(s) = &ev.status {
        d.set_item("status", status_dict(py, s)?)?;
    }
    if !ev.method.is_empty() {
        d.set_item("guess", ev.guess)?;
        d.set_item("method", &ev.method)?;
        d.set_item("fraction", ev.fraction)?;
        d.set_item("best", ev.best)?;
        d.set_item("finished", ev.stage_finished)?;
    }
    Ok(d)
}

/// A connection to a coordinator.
#[pyclass(module = "fetalfarm._native", name = "NativeClient")]
struct NativeClient {
    rt: tokio::runtime::Runtime,
    client: farm_client::Client,
    url: String,
}

impl NativeClient {
    /// Runs `f` on the client's runtime without the GIL, checking for Ctrl-C every 100 ms.
    fn call<T: Send>(
        &self,
        py: Python<'_>,
        f: impl std::future::Future<Output = PyResult<T>> + Send,
    ) -> PyResult<T> {
        py.detach(|| {
            self.rt.block_on(async {
                tokio::pin!(f);
                let mut tick = tokio::time::interval(Duration::from_millis(100));
                loop {
                    tokio::select! {
                        r = &mut f => return r,
                        _ = tick.tick() => {
                            Python::attach(|py| py.check_signals())?;
                        }
                    }
                }
            })
        })
    }
}

#[pymethods]
impl NativeClient {
    /// Connects to `url` (`http://host:port` or `https://…`, trusting the PEM `ca` when
    /// given) with the client token.
    #[new]
    #[pyo3(signature = (url, token=None, ca=None))]
    fn new(
        py: Python<'_>,
        url: String,
        token: Option<String>,
        ca: Option<Vec<u8>>,
    ) -> PyResult<Self> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(|e| errors::farm_other(py, e))?;
        let client = py
            .detach(|| rt.block_on(farm_client::connect(&url, token.as_deref(), ca.as_deref())))
            .map_err(|e| errors::farm_other(py, format!("{e:#}")))?;
        Ok(Self { rt, client, url })
    }

    #[getter]
    fn url(&self) -> &str {
        &self.url
    }

    /// Submits a job (its spec as JSON, the patient's parameter file and the measured
    /// tracings as text); returns its id. A refused job raises `JobError` naming the field.
    #[pyo3(signature = (spec_json, truth_toml=None, targets_csv=None))]
    fn submit(
        &self,
        py: Python<'_>,
        spec_json: &str,
        truth_toml: Option<String>,
        targets_csv: Option<String>,
    ) -> PyResult<String> {
        let spec = calibrate::spec_from_json(py, spec_json)?;
        let req = pb::SubmitRequest {
            spec_toml: toml::to_string(&spec).map_err(|e| errors::job_field(py, "job", e))?,
            truth_toml: truth_toml.unwrap_or_default(),
            targets_csv: targets_csv.unwrap_or_default(),
        };
        let mut c = self.client.clone();
        let r = self.call(py, async move {
            c.submit(req)
                .await
                .map_err(|s| Python::attach(|py| errors::farm(py, &s)))
        })?;
        Ok(r.into_inner().job_id)
    }

    /// Follows a job until it ends, calling `on_event(dict)` for each event; returns the
    /// final status.
    #[pyo3(signature = (job_id, on_event=None))]
    fn watch<'py>(
        &self,
        py: Python<'py>,
        job_id: String,
        on_event: Option<Py<PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mut c = self.client.clone();
        let status = self.call(py, async move {
            let to_py = |s: tonic::Status| Python::attach(|py| errors::farm(py, &s));
            let mut stream = c
                .watch(pb::WatchRequest {
                    job_id: job_id.clone(),
                })
                .await
                .map_err(to_py)?
                .into_inner();
            let mut last = None;
            while let Some(ev) = stream.message().await.map_err(to_py)? {
                if let Some(cb) = &on_event {
                    Python::attach(|py| cb.call1(py, (event_dict(py, &ev)?,)).map(|_| ()))?;
                }
                if let Some(st) = ev.status {
                    let done = is_final(st.state);
                    last = Some(st);
                    if done {
                        break;
                    }
                }
            }
            match last {
                Some(s) if is_final(s.state) => Ok(s),
                _ => Ok(c
                    .status(pb::JobRef { job_id })
                    .await
                    .map_err(to_py)?
                    .into_inner()),
            }
        })?;
        status_dict(py, &status)
    }

    /// A job's status now.
    fn status<'py>(&self, py: Python<'py>, job_id: String) -> PyResult<Bound<'py, PyDict>> {
        let mut c = self.client.clone();
        let s = self.call(py, async move {
            c.status(pb::JobRef { job_id })
                .await
                .map_err(|s| Python::attach(|py| errors::farm(py, &s)))
        })?;
        status_dict(py, &s.into_inner())
    }

    /// A finished job's study, as JSON.
    fn results(&self, py: Python<'_>, job_id: String) -> PyResult<String> {
        let mut c = self.client.clone();
        let r = self.call(py, async move {
            c.results(pb::JobRef { job_id })
                .await
                .map_err(|s| Python::attach(|py| errors::farm(py, &s)))
        })?;
        String::from_utf8(r.into_inner().study_json)
            .map_err(|e| errors::farm_other(py, format!("the results are not UTF-8: {e}")))
    }

    /// Cancels a job; returns its status.
    fn cancel<'py>(&self, py: Python<'py>, job_id: String) -> PyResult<Bound<'py, PyDict>> {
        let mut c = self.client.clone();
        let s = self.call(py, async move {
            c.cancel(pb::JobRef { job_id })
                .await
                .map_err(|s| Python::attach(|py| errors::farm(py, &s)))
        })?;
        status_dict(py, &s.into_inner())
    }

    /// Every job the coordinator knows, as status dicts.
    fn jobs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let mut c = self.client.clone();
        let r = self.call(py, async move {
            c.list(pb::ListRequest {})
                .await
                .map_err(|s| Python::attach(|py| errors::farm(py, &s)))
        })?;
        let out = PyList::empty(py);
        for s in &r.into_inner().jobs {
            out.append(status_dict(py, s)?)?;
        }
        Ok(out)
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeClient>()?;
    Ok(())
}
