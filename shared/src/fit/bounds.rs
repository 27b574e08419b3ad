//! Box bounds on the parameters, used by PSI and LM (which work in log-parameters).

use serde::{Deserialize, Serialize};

use crate::{NUM_PARAMS, PARAM_NAMES, ParameterSet};

/// The search space: lower and upper bound of every parameter (absolute values, both > 0)
/// and which parameters are free (the others stay at their start values).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
    /// Indices of the free parameters, ascending (all 72 by default).
    pub free: Vec<usize>,
}

impl Bounds {
    /// [centre/factor, centre·factor] for every parameter.
    pub fn around(centre: &ParameterSet, factor: f64) -> Self {
        Self {
            lo: centre.values().iter().map(|v| v / factor).collect(),
            hi: centre.values().iter().map(|v| v * factor).collect(),
            free: (0..NUM_PARAMS).collect(),
        }
    }

    /// The name of the first parameter of `ps` outside the bounds.
    pub fn first_outside(&self, ps: &ParameterSet) -> Option<&'static str> {
        (0..NUM_PARAMS)
            .find(|&i| !(self.lo[i] <= ps.get(i) && ps.get(i) <= self.hi[i]))
            .map(|i| PARAM_NAMES[i])
    }

    /// Log-bounds, as vectors.
    pub fn log_lo(&self) -> Vec<f64> {
        self.lo.iter().map(|v| v.ln()).collect()
    }
    pub fn log_hi(&self) -> Vec<f64> {
        self.hi.iter().map(|v| v.ln()).collect()
    }
}

/// The parameter set of log-values `u`, each clamped into `[lo_i, hi_i]` (log-bounds).
pub fn from_log(u: &[f64], lo: &[f64], hi: &[f64]) -> ParameterSet {
    let v: Vec<f64> = (0..NUM_PARAMS)
        .map(|i| u[i].clamp(lo[i], hi[i]).exp())
        .collect();
    ParameterSet::from_slice(&v).expect("exp of a finite number is positive and finite")
}

/// Log-values of a parameter set.
pub fn to_log(ps: &ParameterSet) -> Vec<f64> {
    ps.values().iter().map(|v| v.ln()).collect()
}
