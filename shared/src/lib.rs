//! fetalfarm's core: the lumped model of the human fetal circulation and the methods that
//! calibrate its 72 parameters. Knows nothing of networks or databases.
//!
//! Units everywhere: mmHg, ml, s (flows in ml/s).

pub mod bench;
pub mod bounds;
pub mod enkf;
pub mod error;
pub mod evaluator;
pub mod fastmath;
pub mod figures;
pub mod guesses;
pub mod job;
pub mod lanes;
pub mod lm;
pub mod model;
pub mod objective;
pub mod observation;
pub mod params;
pub mod psi;
pub mod report;
pub mod seeds;
pub mod study;
pub mod study_report;
pub mod tracings;

pub use error::{ConfigError, ParamError};
pub use job::farm_context;
pub use model::{Diverged, Integrator, Model, Record, SimConfig, Simulator};
pub use observation::ObservationSet;
pub use params::{NAMES as PARAM_NAMES, NUM_PARAMS, ParameterSet};
pub use tracings::{NUM_TRACINGS, TRACING_NAMES, Tracings, pulsatility_index};
