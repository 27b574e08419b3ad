//! What a calibration fits: the target tracings, the objective that compares a trial with
//! them, the search space and initial guesses, and the evaluators that run trials in batches.

pub mod bounds;
pub mod evaluator;
pub mod gain;
pub mod guesses;
pub mod jacobian;
pub mod objective;
pub mod observation;
pub mod patients;
pub mod prior;
pub mod recordings;
