//! `fetalfarm._native`: the Python module's compiled half. It binds the same crates as the
//! `fetalfarm` command line — the kernel, the job spec, the study runner and the farm's gRPC
//! client — and hands results to Python as numpy arrays (tracings) or as the JSON the Rust
//! types serialise to (studies), so that a field added to a result shows up in Python without
//! a change here. The Python half (`fetalfarm/__init__.py`) adds the `Study` and `Client`
//! classes and the keyword-argument job builder.

use pyo3::prelude::*;

mod calibrate;
mod client;
mod convert;
mod errors;
mod simulate;

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    simulate::register(m)?;
    calibrate::register(m)?;
    client::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
