//! Forward runs: `simulate`, `simulate_batch`, `reference` and the names.

use fetalfarm_shared::fit::evaluator::{LocalEvaluator, map_runs};
use fetalfarm_shared::model::params::{KEY_PARAMS, UNITS};
use fetalfarm_shared::model::tracings::TRACING_UNITS;
use fetalfarm_shared::model::{DEFAULT_CYCLES, DEFAULT_DT};
use fetalfarm_shared::{
    Integrator, PARAM_NAMES, ParameterSet, Periodic, Record, SimConfig, Simulator, TRACING_NAMES,
};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use crate::{convert, errors};

/// The run settings, checked, naming the field at fault: `solver` `"periodic"` (the
/// default, the periodic orbit at its own scheme, `cycles` not taken) or `"paper"` (`cycles`
/// cycles from the fixed initial state); `dt` and `integrator` default to the solver's.
#[allow(clippy::too_many_arguments)]
fn simulator(
    py: Python<'_>,
    solver: &str,
    cycles: Option<i64>,
    dt: Option<f64>,
    integrator: Option<&str>,
    all_cycles: bool,
    heart_rate: Option<f64>,
) -> PyResult<Simulator> {
    let config_error =
        |msg: String, field: &str| errors::raise(py, "ConfigError", msg, Some(field));
    let base = SimConfig::for_solver(solver, Periodic::default(), dt.unwrap_or(DEFAULT_DT))
        .map_err(|(field, msg)| config_error(msg, field))?;
    if !base.solver.is_paper() && cycles.is_some() {
        return Err(config_error(
            "cycles is the paper solver's: the periodic solver runs until the orbit is found; \
             pass solver=\"paper\" for a run of `cycles` cycles"
                .into(),
            "cycles",
        ));
    }
    let cycles = cycles.unwrap_or(DEFAULT_CYCLES as i64);
    let cycles = u32::try_from(cycles)
        .map_err(|_| config_error(format!("cycles must be at least 1, got {cycles}"), "cycles"))?;
    let integrator = match integrator.map(str::to_ascii_lowercase).as_deref() {
        None => base.integrator,
        Some("euler") => Integrator::Euler,
        Some("heun") => Integrator::Heun,
        Some("rk4") => Integrator::Rk4,
        Some(other) => {
            return Err(config_error(
                format!("unknown integrator `{other}` (expected euler, heun or rk4)"),
                "integrator",
            ));
        }
    };
    let config = SimConfig {
        cycles,
        integrator,
        record: if all_cycles {
            Record::AllCycles
        } else {
            Record::LastCycle
        },
        heart_rate,
        ..base
    };
    Simulator::new(config).map_err(|e| errors::config(py, &e))
}

/// One forward run of the model.
///
/// `params` is None (the reference fetus), a dict of parameter values (names left out keep
/// their reference values), the 72 values in `PARAMETERS` order, or the path of a parameter
/// file (TOML, as for `fetalfarm simulate --params`); keyword arguments named after
/// parameters override single values, e.g. `simulate(R_PLAC=6.8)`.
///
/// `solver="periodic"` (the default, as for jobs and `fetalfarm simulate`) gives the
/// periodic orbit at the solver's own step and integrator; `solver="paper"` the paper's run,
/// `cycles` (default 20) cycles of `integrator` (default euler) at `dt` (default 4e-4) from
/// the fixed initial state. Returns a dict of float64 numpy arrays: `t` (s since the start of
/// the run) and the 59 tracings of `TRACINGS`, sampled every `dt` over the last cycle (every
/// cycle with `all_cycles=True`, paper solver only). `heart_rate` (bpm) runs the model at the period 60/heart_rate in
/// whole steps of `dt`, with the activation timings scaled to it (docs/MODEL.md, "Heart
/// rate"); None keeps the model's own 0.43 s. The numbers are bit-identical to `fetalfarm
/// simulate`'s CSV (with `--heart-rate`). The run releases the GIL. Raises
/// `ParameterError`, `ConfigError` (naming the field) or `DivergedError` (naming the variable
/// that left its bounds).
#[pyfunction]
#[pyo3(signature = (params=None, cycles=None, dt=None, *, solver="periodic", integrator=None, all_cycles=false, heart_rate=None, **overrides))]
#[allow(clippy::too_many_arguments)]
fn simulate<'py>(
    py: Python<'py>,
    params: Option<&Bound<'py, PyAny>>,
    cycles: Option<i64>,
    dt: Option<f64>,
    solver: &str,
    integrator: Option<&str>,
    all_cycles: bool,
    heart_rate: Option<f64>,
    overrides: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyDict>> {
    let p = convert::params(py, params, overrides, "")?;
    let sim = simulator(py, solver, cycles, dt, integrator, all_cycles, heart_rate)?;
    let t = py
        .detach(|| sim.run(&p))
        .map_err(|d| errors::diverged(py, &d, ""))?;
    convert::tracings_dict(py, &t)
}

/// Many forward runs with one set of run settings, a batch at a time in SIMD lanes (4 or 8
/// runs, by the kernel), on `threads` threads (default: all cores), without the GIL.
///
/// Each item of `params_list` is what `simulate` takes as `params` (None, a dict, 72 values
/// or a file). Returns a list of dicts like `simulate`'s, in order; each result is
/// bit-identical to `simulate` of its item. A run that diverges raises `DivergedError`
/// naming its index, or gives None in its place with `errors="none"`.
#[pyfunction]
#[pyo3(signature = (params_list, cycles=None, dt=None, *, solver="periodic", integrator=None, all_cycles=false, heart_rate=None, threads=None, errors="raise"))]
#[allow(clippy::too_many_arguments)]
fn simulate_batch<'py>(
    py: Python<'py>,
    params_list: &Bound<'py, PyAny>,
    cycles: Option<i64>,
    dt: Option<f64>,
    solver: &str,
    integrator: Option<&str>,
    all_cycles: bool,
    heart_rate: Option<f64>,
    threads: Option<usize>,
    errors: &str,
) -> PyResult<Bound<'py, PyList>> {
    let raise_on_divergence = match errors {
        "raise" => true,
        "none" => false,
        other => {
            return Err(errors::raise(
                py,
                "ConfigError",
                format!("errors must be \"raise\" or \"none\", got `{other}`"),
                Some("errors"),
            ));
        }
    };
    if threads == Some(0) {
        return Err(errors::raise(
            py,
            "ConfigError",
            "threads must be at least 1",
            Some("threads"),
        ));
    }
    let mut sets: Vec<ParameterSet> = Vec::new();
    for (i, item) in params_list.try_iter()?.enumerate() {
        sets.push(convert::params(
            py,
            Some(&item?),
            None,
            &format!("params[{i}]"),
        )?);
    }
    let sim = simulator(py, solver, cycles, dt, integrator, all_cycles, heart_rate)?;
    let threads = threads.unwrap_or_else(LocalEvaluator::default_threads);
    let runs = py.detach(|| map_runs(&sim, &sets, threads, &|t| t.clone()));
    let out = PyList::empty(py);
    for (i, r) in runs.iter().enumerate() {
        match r {
            Ok(t) => out.append(convert::tracings_dict(py, t)?)?,
            Err(d) if raise_on_divergence => {
                return Err(errors::diverged(py, d, &format!("params[{i}]: ")));
            }
            Err(_) => out.append(py.None())?,
        }
    }
    Ok(out)
}

/// The reference fetus: the 72 parameters as a dict `{name: value}` (units in
/// `PARAMETER_UNITS`).
#[pyfunction]
fn reference(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    convert::params_dict(py, &ParameterSet::reference())
}

/// A parameter set (as `simulate` takes it) as parameter-file TOML; errors name the
/// parameter under `field`.
#[pyfunction]
#[pyo3(signature = (params, field=""))]
fn params_toml(py: Python<'_>, params: &Bound<'_, PyAny>, field: &str) -> PyResult<String> {
    convert::params_toml(py, params, field)
}

/// Measured tracings given as `{"t": times, name: series, …}` as the CSV of the `targets`
/// field.
#[pyfunction]
fn targets_csv(py: Python<'_>, tracings: &Bound<'_, PyAny>) -> PyResult<String> {
    convert::targets_csv(py, tracings)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_batch, m)?)?;
    m.add_function(wrap_pyfunction!(reference, m)?)?;
    m.add_function(wrap_pyfunction!(params_toml, m)?)?;
    m.add_function(wrap_pyfunction!(targets_csv, m)?)?;
    m.add("PARAMETERS", PyTuple::new(py, PARAM_NAMES)?)?;
    m.add("TRACINGS", PyTuple::new(py, TRACING_NAMES)?)?;
    m.add(
        "KEY_PARAMETERS",
        PyTuple::new(py, KEY_PARAMS.iter().map(|&i| PARAM_NAMES[i]))?,
    )?;
    let units = PyDict::new(py);
    for (n, u) in PARAM_NAMES.iter().zip(UNITS) {
        units.set_item(*n, u)?;
    }
    m.add("PARAMETER_UNITS", units)?;
    let units = PyDict::new(py);
    for (n, u) in TRACING_NAMES.iter().zip(TRACING_UNITS) {
        units.set_item(*n, u)?;
    }
    m.add("TRACING_UNITS", units)?;
    m.add("DEFAULT_CYCLES", DEFAULT_CYCLES)?;
    m.add("DEFAULT_DT", DEFAULT_DT)?;
    Ok(())
}
