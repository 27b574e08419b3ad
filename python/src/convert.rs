//! Python values to the crates' types and back.

use std::fmt::Write as _;
use std::path::PathBuf;

use fetalfarm_shared::model::tracings::tracing_index;
use fetalfarm_shared::{
    NUM_PARAMS, NUM_TRACINGS, PARAM_NAMES, ParameterSet, TRACING_NAMES, Tracings,
};
use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use crate::errors;

/// `field` of a parameter named `name`, under `prefix` (e.g. `truth.R_PLAC`).
fn field_of(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// A mapping's `(key, value)` pairs.
type Pairs<'py> = Vec<(Bound<'py, PyAny>, Bound<'py, PyAny>)>;

/// The `(name, value)` pairs of a mapping (a dict, a pandas Series, anything with `items()`).
fn items<'py>(obj: &Bound<'py, PyAny>) -> PyResult<Option<Pairs<'py>>> {
    if let Ok(d) = obj.cast::<PyDict>() {
        return Ok(Some(d.iter().collect()));
    }
    if obj.hasattr("items")? && !obj.is_instance_of::<PyString>() {
        let mut out = Vec::new();
        for pair in obj.call_method0("items")?.try_iter()? {
            out.push(pair?.extract::<(Bound<'py, PyAny>, Bound<'py, PyAny>)>()?);
        }
        return Ok(Some(out));
    }
    Ok(None)
}

/// Sets `name = value` in `p`, refusing a bad name or value with the parameter named.
fn set_one(
    py: Python<'_>,
    p: &mut ParameterSet,
    key: &Bound<'_, PyAny>,
    value: &Bound<'_, PyAny>,
    prefix: &str,
) -> PyResult<()> {
    let name: String = key.extract().map_err(|_| {
        errors::raise(
            py,
            "ParameterError",
            format!("a parameter name must be a string, got {key}"),
            Some(if prefix.is_empty() { "params" } else { prefix }),
        )
    })?;
    let v: f64 = value.extract().map_err(|_| {
        errors::raise(
            py,
            "ParameterError",
            format!("parameter {name}: `{value}` is not a number"),
            Some(&field_of(prefix, &name)),
        )
    })?;
    p.set_by_name(&name, v)
        .map_err(|e| errors::param(py, &e, prefix))
}

/// A parameter set from `None` (the reference fetus), a mapping of names to values (the
/// others keep their reference values), a sequence of the 72 values in `PARAMETERS` order,
/// or the path of a parameter file (TOML); then `overrides` on top.
pub fn params(
    py: Python<'_>,
    obj: Option<&Bound<'_, PyAny>>,
    overrides: Option<&Bound<'_, PyDict>>,
    prefix: &str,
) -> PyResult<ParameterSet> {
    let mut p = ParameterSet::reference();
    let whole = if prefix.is_empty() { "params" } else { prefix };
    match obj {
        None => {}
        Some(o) if o.is_none() => {}
        Some(o) => {
            if let Some(pairs) = items(o)? {
                for (k, v) in &pairs {
                    set_one(py, &mut p, k, v, prefix)?;
                }
            } else if let Some(path) = path_of(o)? {
                p = ParameterSet::load(&path).map_err(|e| errors::param(py, &e, prefix))?;
            } else if let Ok(values) = o.extract::<Vec<f64>>() {
                if values.len() != NUM_PARAMS {
                    return Err(errors::raise(
                        py,
                        "ParameterError",
                        format!(
                            "expected {NUM_PARAMS} parameter values in PARAMETERS order, got {}",
                            values.len()
                        ),
                        Some(whole),
                    ));
                }
                p = ParameterSet::from_slice(&values).map_err(|e| errors::param(py, &e, prefix))?;
            } else {
                return Err(errors::raise(
                    py,
                    "ParameterError",
                    format!(
                        "expected a dict of parameter values, 72 values or a parameter file, got {}",
                        o.get_type().name()?
                    ),
                    Some(whole),
                ));
            }
        }
    }
    if let Some(over) = overrides {
        for (k, v) in over.iter() {
            set_one(py, &mut p, &k, &v, prefix)?;
        }
    }
    Ok(p)
}

/// The path of a `str` or `os.PathLike`, if `o` is one.
pub fn path_of(o: &Bound<'_, PyAny>) -> PyResult<Option<PathBuf>> {
    if o.is_instance_of::<PyString>() || o.hasattr("__fspath__")? {
        return Ok(Some(o.extract::<PathBuf>()?));
    }
    Ok(None)
}

/// A parameter set as a dict `{name: value}` in `PARAMETERS` order.
pub fn params_dict<'py>(py: Python<'py>, p: &ParameterSet) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (name, v) in PARAM_NAMES.iter().zip(p.values()) {
        d.set_item(*name, *v)?;
    }
    Ok(d)
}

/// A run's tracings as `{"t": times, name: series, …}` of float64 numpy arrays.
pub fn tracings_dict<'py>(py: Python<'py>, t: &Tracings) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let times: Vec<f64> = (0..t.samples).map(|k| t.time(k)).collect();
    d.set_item("t", PyArray1::from_vec(py, times))?;
    for i in 0..NUM_TRACINGS {
        d.set_item(TRACING_NAMES[i], PyArray1::from_slice(py, t.series(i)))?;
    }
    Ok(d)
}

/// Measured tracings given as a mapping `{"t": times, name: series, …}` (e.g. what
/// `simulate` returns) as the CSV the `targets` field reads. Numbers are written in the
/// shortest form that reads back to the same float.
pub fn targets_csv(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<String> {
    let bad = |m: String| errors::job_field(py, "targets", m);
    let Some(pairs) = items(obj)? else {
        return Err(bad(format!(
            "expected a CSV path or a mapping of `t` and tracing names to arrays, got {}",
            obj.get_type().name()?
        )));
    };
    let mut t: Option<Vec<f64>> = None;
    let mut cols: Vec<(usize, Vec<f64>)> = Vec::new();
    for (k, v) in &pairs {
        let name: String = k
            .extract()
            .map_err(|_| bad(format!("a column name must be a string, got {k}")))?;
        let values: Vec<f64> = v
            .extract()
            .or_else(|_| v.call_method0("tolist").and_then(|l| l.extract()))
            .map_err(|_| bad(format!("column {name} is not a sequence of numbers")))?;
        if name == "t" {
            t = Some(values);
        } else {
            let Some(i) = tracing_index(&name) else {
                return Err(bad(format!(
                    "unknown tracing `{name}` (the 59 names are fetalfarm.TRACINGS)"
                )));
            };
            cols.push((i, values));
        }
    }
    let t = t.ok_or_else(|| bad("no `t` column (sample times, s)".into()))?;
    if cols.is_empty() {
        return Err(bad("no tracing columns".into()));
    }
    cols.sort_by_key(|(i, _)| *i);
    if let Some((i, c)) = cols.iter().find(|(_, c)| c.len() != t.len()) {
        return Err(bad(format!(
            "column {} has {} samples but `t` has {}",
            TRACING_NAMES[*i],
            c.len(),
            t.len()
        )));
    }
    let mut out = String::from("t");
    for (i, _) in &cols {
        out.push(',');
        out.push_str(TRACING_NAMES[*i]);
    }
    out.push('\n');
    for k in 0..t.len() {
        write!(out, "{}", t[k]).expect("writing to a String");
        for (_, c) in &cols {
            write!(out, ",{}", c[k]).expect("writing to a String");
        }
        out.push('\n');
    }
    Ok(out)
}

/// A parameter set given as a mapping or sequence (see [`params`]) as parameter-file TOML.
pub fn params_toml(py: Python<'_>, obj: &Bound<'_, PyAny>, prefix: &str) -> PyResult<String> {
    Ok(params(py, Some(obj), None, prefix)?.to_toml_string())
}
