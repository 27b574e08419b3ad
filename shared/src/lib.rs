//! fetalfarm's core: the lumped model of the human fetal circulation and the methods that
//! calibrate its 72 parameters. Knows nothing of networks or databases.
//!
//! Units everywhere: mmHg, ml, s (flows in ml/s).
//!
//! - [`model`]: parameters, tracings, the kernel and its number types (f64, SIMD lanes).
//! - [`fit`]: target tracings, objectives, bounds, initial guesses, evaluators.
//! - [`methods`]: PSI, LM and the EnKF, and the studies that run them guess by guess.
//! - [`report`]: files of a forward run, study statistics, report.md and figures.
//! - [`job`]: a calibration job as the user writes it, checked field by field.

pub mod bench;
pub mod codec;
pub mod error;
pub mod files;
pub mod fit;
pub mod job;
pub mod limits;
pub mod methods;
pub mod model;
pub mod report;

pub use error::{ConfigError, ParamError};
pub use fit::observation::ObservationSet;
pub use job::farm_context;
pub use model::params::{NAMES as PARAM_NAMES, NUM_PARAMS, ParameterSet};
pub use model::tracings::{NUM_TRACINGS, TRACING_NAMES, Tracings, pulsatility_index};
pub use model::{Diverged, Integrator, Model, Periodic, Record, SimConfig, Simulator, Solver};
