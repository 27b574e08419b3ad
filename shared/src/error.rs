//! Error types of the core library.

use thiserror::Error;

/// Invalid parameter input. Every variant names the culprit.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ParamError {
    #[error(
        "unknown parameter name `{0}` (the {n} names are listed in docs/MODEL.md, e.g. R_BR, C_PLAC, E_sysL)",
        n = crate::NUM_PARAMS
    )]
    UnknownName(String),
    #[error("parameter {name} is not finite ({value})")]
    NonFinite { name: String, value: f64 },
    #[error("parameter {name} must be positive, got {value}")]
    NotPositive { name: String, value: f64 },
    #[error("parameter {name}: `{text}` is not a number")]
    NotANumber { name: String, text: String },
    #[error("override `{0}` is not of the form NAME=VALUE")]
    BadOverride(String),
    #[error("expected {expected} parameter values, got {got}")]
    WrongCount { expected: usize, got: usize },
    #[error("parameter file does not parse: {0}")]
    Parse(String),
    /// The file could not be read (missing, empty, over its cap): the message names it.
    #[error("{0}")]
    File(String),
    #[error("{path}: {source}")]
    InFile {
        path: String,
        #[source]
        source: Box<ParamError>,
    },
}

/// Invalid simulation settings.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ConfigError {
    #[error("cycles must be at least 1, got {0}")]
    Cycles(u32),
    #[error("dt must be finite and in (0, 0.01] s, got {0}")]
    Dt(f64),
    #[error(
        "dt = {0} s does not divide the 0.43 s cardiac cycle into whole steps (4e-4, 2e-4 and 1e-4 do)"
    )]
    DtNotDividingCycle(f64),
    #[error("heart rate must be a number of beats per minute in [60, 240], got {0}")]
    HeartRate(f64),
    #[error("the periodic solver's tolerance must be a number in (0, 1), got {0}")]
    OrbitTolerance(f64),
    #[error("the periodic solver's cycle cap must be at least 1, got {0}")]
    OrbitMaxCycles(u32),
    #[error(
        "the periodic solver records one cycle, the orbit; every cycle is recorded by the paper solver only (solver = \"paper\", `--solver paper`)"
    )]
    OrbitAllCycles,
    #[error(
        "kernel `{0}` does not run on this machine (see `fetalfarm bench --json` for the kernels it has)"
    )]
    Kernel(&'static str),
}
