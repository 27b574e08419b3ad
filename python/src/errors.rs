//! Rust errors as the Python exceptions of `fetalfarm/errors.py`, each naming the field at
//! fault (its `field` attribute) when there is one.

use fetalfarm_shared::job::JobError;
use fetalfarm_shared::{ConfigError, Diverged, ParamError};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

/// An instance of `fetalfarm.errors.<class>(message, field)`.
pub fn raise(
    py: Python<'_>,
    class: &str,
    message: impl Into<String>,
    field: Option<&str>,
) -> PyErr {
    let message = message.into();
    let made = py
        .import("fetalfarm.errors")
        .and_then(|m| m.getattr(class))
        .and_then(|cls| cls.call1((message.clone(), field)));
    match made {
        Ok(e) => PyErr::from_value(e),
        // The pure-Python half is missing (the native module imported on its own).
        Err(_) => PyRuntimeError::new_err(message),
    }
}

/// A bad parameter: the field is the parameter's name (or `prefix` when the error has none).
pub fn param(py: Python<'_>, e: &ParamError, prefix: &str) -> PyErr {
    let field = match e {
        ParamError::UnknownName(n) => Some(n.as_str()),
        ParamError::NonFinite { name, .. }
        | ParamError::NotPositive { name, .. }
        | ParamError::NotANumber { name, .. } => Some(name.as_str()),
        ParamError::InFile { source, .. } => return param(py, source, prefix),
        _ => None,
    };
    let field = match field {
        Some(f) if prefix.is_empty() => f.to_string(),
        Some(f) => format!("{prefix}.{f}"),
        None if prefix.is_empty() => "params".to_string(),
        None => prefix.to_string(),
    };
    raise(py, "ParameterError", e.to_string(), Some(&field))
}

/// Bad run settings: the field is `cycles`, `dt`, `heart_rate` or `kernel`.
pub fn config(py: Python<'_>, e: &ConfigError) -> PyErr {
    let field = match e {
        ConfigError::Cycles(_) => "cycles",
        ConfigError::Dt(_) | ConfigError::DtNotDividingCycle(_) => "dt",
        ConfigError::HeartRate(_) => "heart_rate",
        ConfigError::Kernel(_) => "kernel",
        ConfigError::OrbitTolerance(_) => "periodic.tolerance",
        ConfigError::OrbitMaxCycles(_) => "periodic.max_cycles",
        ConfigError::OrbitAllCycles => "all_cycles",
    };
    raise(py, "ConfigError", e.to_string(), Some(field))
}

/// A refused job.
pub fn job(py: Python<'_>, e: &JobError) -> PyErr {
    raise(py, "JobError", e.to_string(), Some(&e.field))
}

/// A job refused with `field` and `message`.
pub fn job_field(py: Python<'_>, field: &str, message: impl std::fmt::Display) -> PyErr {
    raise(
        py,
        "JobError",
        format!("job field `{field}`: {message}"),
        Some(field),
    )
}

/// A run that blew up, with the step, time, variable and value as attributes.
pub fn diverged(py: Python<'_>, d: &Diverged, context: &str) -> PyErr {
    let e = raise(
        py,
        "DivergedError",
        if d.no_orbit.is_some() {
            format!("{context}{d}")
        } else {
            format!(
                "{context}{d}; the parameter set is too far from a physiological one for the \
                 explicit step (try a smaller dt)"
            )
        },
        Some(d.variable),
    );
    let v = e.value(py);
    let _ = v.setattr("step", d.step);
    let _ = v.setattr("time", d.time);
    let _ = v.setattr("variable", d.variable);
    let _ = v.setattr("value", d.value);
    e
}

/// A failure talking to a coordinator. A refused job comes back as `job field `x`: …` and
/// becomes a `JobError` naming `x`.
pub fn farm(py: Python<'_>, status: &tonic::Status) -> PyErr {
    let msg = status.message();
    let field = msg
        .strip_prefix("job field `")
        .and_then(|rest| rest.split_once('`'))
        .map(|(f, _)| f);
    if let (tonic::Code::InvalidArgument, Some(field)) = (status.code(), field) {
        return raise(py, "JobError", msg, Some(field));
    }
    let e = raise(py, "FarmError", format!("{:?}: {msg}", status.code()), None);
    let _ = e.value(py).setattr("code", format!("{:?}", status.code()));
    e
}

/// Any other failure of the farm's client (connection, bad address, bad results).
pub fn farm_other(py: Python<'_>, e: impl std::fmt::Display) -> PyErr {
    raise(py, "FarmError", e.to_string(), None)
}
