//! The calibration methods (PSI, Levenberg–Marquardt, the Ensemble Kalman Filter), their
//! seeded random streams, and the studies that run them guess by guess.

pub mod design;
pub mod driver;
pub mod enkf;
pub mod lm;
pub mod misfit;
pub mod posterior;
pub mod psi;
pub mod seeds;
pub mod study;
