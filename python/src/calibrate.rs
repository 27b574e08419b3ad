//! Local calibration: a job spec (the fields of a job file) in, the study's JSON out, computed
//! by the same study runner as `fetalfarm run` and the farm's workers, on this machine's
//! threads.

use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::Mutex;
use std::time::Instant;

use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::study::{Progress, run_study};
use fetalfarm_shared::report::study::{Study, guess_pi_spread, write_study};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors;

/// Parses a job spec from JSON, naming the field of any error (`psi.budget`, `guesses`, …).
pub fn spec_from_json(py: Python<'_>, json: &str) -> PyResult<JobSpec> {
    let de = &mut serde_json::Deserializer::from_str(json);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.inner().to_string();
        // The path names the field (an unknown one included); at the top level, the message
        // does.
        let unknown = inner
            .strip_prefix("unknown field `")
            .and_then(|r| r.split_once('`'))
            .map(|(f, _)| f.to_string());
        let field = match (unknown, path.as_str()) {
            (Some(f), "." | "") => f,
            (None, "." | "") => "job".to_string(),
            (_, p) => p.to_string(),
        };
        // Drop serde_json's "at line 1 column 42": the JSON is ours, not the user's.
        let message = match inner.rfind(" at line ") {
            Some(i) => inner[..i].to_string(),
            None => inner,
        };
        errors::job_field(py, &field, message)
    })
}

/// The job spec as the farm receives it (TOML).
#[pyfunction]
fn spec_toml(py: Python<'_>, spec_json: &str) -> PyResult<String> {
    let spec = spec_from_json(py, spec_json)?;
    toml::to_string(&spec).map_err(|e| errors::job_field(py, "job", e))
}

/// A job file (TOML) as the JSON of its spec, its paths made relative to the file's folder.
#[pyfunction]
fn job_file_json(py: Python<'_>, path: std::path::PathBuf) -> PyResult<String> {
    let spec = JobSpec::from_toml_file(&path).map_err(|e| errors::job(py, &e))?;
    serde_json::to_string(&spec).map_err(|e| errors::job_field(py, "job", e))
}

/// Stands for a KeyboardInterrupt (or an exception of the progress callback) carried out of
/// the study runner by unwinding.
struct Interrupted;

/// A progress event as a dict.
fn progress_dict<'py>(py: Python<'py>, p: &Progress) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    match p {
        Progress::Psi {
            guess,
            evaluations,
            fraction,
            best,
        } => {
            d.set_item("guess", guess)?;
            d.set_item("method", "psi")?;
            d.set_item("evaluations", evaluations)?;
            d.set_item("fraction", fraction)?;
            d.set_item("best", best)?;
            d.set_item("finished", false)?;
        }
        Progress::Lm {
            guess,
            iteration,
            max_iterations,
            best,
        } => {
            d.set_item("guess", guess)?;
            d.set_item("method", "lm")?;
            d.set_item("iteration", iteration)?;
            d.set_item(
                "fraction",
                *iteration as f64 / (*max_iterations).max(1) as f64,
            )?;
            d.set_item("best", best)?;
            d.set_item("finished", false)?;
        }
        Progress::Finished(r) => {
            d.set_item("guess", r.guess)?;
            d.set_item("method", r.method.name())?;
            d.set_item("evaluations", r.evaluations)?;
            d.set_item("fraction", 1.0)?;
            d.set_item("best", r.objective)?;
            d.set_item("finished", true)?;
        }
    }
    Ok(d)
}

/// Resolves and runs a job here; returns the study as JSON (the `Study` the farm's
/// `results` returns). `truth_toml` and `targets_csv` are the contents of the patient's
/// parameter file and of the measured tracings. Releases the GIL; a KeyboardInterrupt (or an
/// exception of `progress`) stops the study at the next PSI block or LM iteration.
#[pyfunction]
#[pyo3(signature = (spec_json, truth_toml=None, targets_csv=None, progress=None))]
fn calibrate_json(
    py: Python<'_>,
    spec_json: &str,
    truth_toml: Option<&str>,
    targets_csv: Option<&str>,
    progress: Option<Py<PyAny>>,
) -> PyResult<String> {
    let spec = spec_from_json(py, spec_json)?;
    // Resolving runs the synthetic patient: no GIL needed.
    let job = py
        .detach(|| spec.resolve_with(truth_toml, targets_csv))
        .map_err(|e| errors::job(py, &e))?;
    // Capped at the machine's cores (more only adds contention; results never depend on it).
    let cores = LocalEvaluator::default_threads();
    let threads = spec.threads.map_or(cores, |t| t.min(cores));
    let failure: Mutex<Option<PyErr>> = Mutex::new(None);
    let on_progress = |p: Progress| {
        let stop = Python::attach(|py| -> Option<PyErr> {
            if let Err(e) = py.check_signals() {
                return Some(e);
            }
            let cb = progress.as_ref()?;
            let result = progress_dict(py, &p).and_then(|d| cb.call1(py, (d,)));
            result.err()
        });
        if let Some(e) = stop {
            *failure.lock().unwrap_or_else(|e| e.into_inner()) = Some(e);
            resume_unwind(Box::new(Interrupted));
        }
    };
    let outcome = py.detach(|| {
        catch_unwind(AssertUnwindSafe(|| {
            let t0 = Instant::now();
            let ev = LocalEvaluator::new(job.objective.clone(), job.sim, threads);
            let runs = run_study(&job, &ev, &on_progress);
            Study {
                posteriors: fetalfarm_shared::methods::posterior::of_runs(&job, &runs, threads),
                pi_spread: guess_pi_spread(&job, threads),
                job: job.clone(),
                runs,
                wall_seconds: t0.elapsed().as_secs_f64(),
                threads,
            }
        }))
    });
    match outcome {
        Ok(study) => serde_json::to_string(&study).map_err(|e| errors::farm_other(py, e)),
        Err(payload) => match failure.lock().unwrap_or_else(|e| e.into_inner()).take() {
            Some(e) => Err(e),
            None => resume_unwind(payload),
        },
    }
}

/// Writes a study's `report.md`, `results.json`, CSVs and figures into `out` (created if
/// need be), as `fetalfarm run` does.
#[pyfunction]
fn write_study_json(py: Python<'_>, study_json: &str, out: std::path::PathBuf) -> PyResult<()> {
    let study: Study = serde_json::from_str(study_json)
        .map_err(|e| errors::raise(py, "FetalfarmError", format!("not a study: {e}"), None))?;
    py.detach(|| {
        std::fs::create_dir_all(&out)
            .map_err(|e| format!("{}: {e}", out.display()))
            .and_then(|_| write_study(&out, &study))
    })
    .map_err(|e| errors::raise(py, "FetalfarmError", e, None))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(calibrate_json, m)?)?;
    m.add_function(wrap_pyfunction!(spec_toml, m)?)?;
    m.add_function(wrap_pyfunction!(job_file_json, m)?)?;
    m.add_function(wrap_pyfunction!(write_study_json, m)?)?;
    Ok(())
}
