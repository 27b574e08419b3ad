//! Log-normal priors on the parameters, and how a job writes them.
//!
//! Parameter i has the prior log θ_i ~ N(μ_i, s_i²): a median e^μ_i and an sd s_i in natural
//! log units (0.5: a factor e^±0.98 ≈ ×2.7 at 95%). Calibration minimises the negative
//! log-posterior: the data residuals (divided by the noise σ) followed by one residual
//! (log θ_i − μ_i)/s_i per free parameter, so that LM, PSI and the farm need not know about
//! the prior. Fixed parameters add only a constant and are left out.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::model::params::index_of;
use crate::{NUM_PARAMS, ParameterSet};

/// The default prior's sd of every log-parameter: a population around the reference fetus
/// in which a parameter twice or half its reference value is about 1.4 sd away.
pub const DEFAULT_SD_LOG: f64 = 0.5;

/// A log-normal prior on the free parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prior {
    /// μ: log-medians of all 72 parameters.
    pub mu: Vec<f64>,
    /// s: sd in log units of all 72.
    pub sd: Vec<f64>,
    /// The parameters with a prior residual (the free ones), ascending.
    pub free: Vec<usize>,
}

impl Prior {
    /// Median `centre`, sd `sd_log` for every parameter; residuals for `free`.
    pub fn around(centre: &ParameterSet, sd_log: f64, free: &[usize]) -> Self {
        Self {
            mu: centre.values().iter().map(|v| v.ln()).collect(),
            sd: vec![sd_log; NUM_PARAMS],
            free: free.to_vec(),
        }
    }

    /// The median of every parameter.
    pub fn median(&self) -> ParameterSet {
        let v: Vec<f64> = self.mu.iter().map(|m| m.exp()).collect();
        ParameterSet::from_slice(&v).expect("exp of a finite number is positive")
    }

    /// Appends the prior residuals of `ps` to `r`.
    pub fn append_residuals(&self, ps: &ParameterSet, r: &mut Vec<f64>) {
        for &i in &self.free {
            r.push((ps.get(i).ln() - self.mu[i]) / self.sd[i]);
        }
    }

    /// Number of prior residuals.
    pub fn len(&self) -> usize {
        self.free.len()
    }

    pub fn is_empty(&self) -> bool {
        self.free.is_empty()
    }
}

/// One parameter's prior in a job file: either field may be left out (then the median is
/// the reference fetus's value, the sd the table's `sd_log`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ParamPrior {
    pub median: Option<f64>,
    pub sd_log: Option<f64>,
}

/// The `[prior]` table of a job file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PriorTable {
    /// sd in log units of every parameter not listed in `params`.
    pub sd_log: f64,
    /// Per parameter: `NAME = { median = …, sd_log = … }`.
    pub params: BTreeMap<String, ParamPrior>,
}

impl Default for PriorTable {
    fn default() -> Self {
        Self {
            sd_log: DEFAULT_SD_LOG,
            params: BTreeMap::new(),
        }
    }
}

/// What a job says about the prior: `prior = "default"` / `prior = "none"`, or a `[prior]`
/// table. Left out: the default (log-normal around the reference fetus, sd 0.5) when the
/// job gives a noise level σ, none otherwise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PriorSpec {
    Named(String),
    Table(PriorTable),
}

/// A prior entry refused: the job field and why.
pub type FieldError = (String, String);

impl PriorSpec {
    /// The prior for the free parameters `free`, median around `centre` unless an entry
    /// sets it; `None` for `"none"`.
    pub fn resolve(
        &self,
        centre: &ParameterSet,
        free: &[usize],
    ) -> Result<Option<Prior>, FieldError> {
        let table = match self {
            Self::Named(s) if s.eq_ignore_ascii_case("none") => return Ok(None),
            Self::Named(s) if s.eq_ignore_ascii_case("default") => PriorTable::default(),
            Self::Named(s) => {
                return Err((
                    "prior".into(),
                    format!("`{s}`: expected \"none\", \"default\" or a [prior] table"),
                ));
            }
            Self::Table(t) => t.clone(),
        };
        if !(table.sd_log.is_finite() && table.sd_log > 0.0) {
            return Err((
                "prior.sd_log".into(),
                format!(
                    "must be a positive number of log units, got {}",
                    table.sd_log
                ),
            ));
        }
        let mut prior = Prior::around(centre, table.sd_log, free);
        for (name, entry) in &table.params {
            let Some(i) = index_of(name) else {
                return Err((
                    format!("prior.params.{name}"),
                    format!("unknown parameter `{name}`"),
                ));
            };
            if let Some(m) = entry.median {
                if !(m.is_finite() && m > 0.0) {
                    return Err((
                        format!("prior.params.{name}.median"),
                        format!("must be a positive finite value, got {m}"),
                    ));
                }
                prior.mu[i] = m.ln();
            }
            if let Some(s) = entry.sd_log {
                if !(s.is_finite() && s > 0.0) {
                    return Err((
                        format!("prior.params.{name}.sd_log"),
                        format!("must be a positive number of log units, got {s}"),
                    ));
                }
                prior.sd[i] = s;
            }
        }
        Ok(Some(prior))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_are_checked_and_named() {
        let c = ParameterSet::reference();
        let free: Vec<usize> = (0..NUM_PARAMS).collect();
        let none = PriorSpec::Named("none".into()).resolve(&c, &free).unwrap();
        assert!(none.is_none());
        let d = PriorSpec::Named("default".into())
            .resolve(&c, &free)
            .unwrap()
            .unwrap();
        assert_eq!(d.sd, vec![DEFAULT_SD_LOG; NUM_PARAMS]);
        for i in 0..NUM_PARAMS {
            assert!((d.median().get(i) / c.get(i) - 1.0).abs() < 1e-14);
        }
        let e = PriorSpec::Named("flat".into())
            .resolve(&c, &free)
            .unwrap_err();
        assert_eq!(e.0, "prior");
        let mut t = PriorTable::default();
        t.params.insert(
            "R_PLAC".into(),
            ParamPrior {
                median: Some(6.0),
                sd_log: Some(0.2),
            },
        );
        let p = PriorSpec::Table(t.clone())
            .resolve(&c, &free)
            .unwrap()
            .unwrap();
        let i = index_of("R_PLAC").unwrap();
        assert!((p.mu[i] - 6f64.ln()).abs() < 1e-15 && p.sd[i] == 0.2);
        // The residual of the median is 0, one sd away is 1.
        let mut ps = p.median();
        ps.set(i, 6.0 * 0.2f64.exp()).unwrap();
        let mut r = Vec::new();
        p.append_residuals(&ps, &mut r);
        assert_eq!(r.len(), NUM_PARAMS);
        assert!((r[i] - 1.0).abs() < 1e-12 && r[0].abs() < 1e-12);
        for (name, entry, field) in [
            ("R_XX", ParamPrior::default(), "prior.params.R_XX"),
            (
                "C_BR",
                ParamPrior {
                    median: Some(-1.0),
                    sd_log: None,
                },
                "prior.params.C_BR.median",
            ),
            (
                "C_BR",
                ParamPrior {
                    median: None,
                    sd_log: Some(0.0),
                },
                "prior.params.C_BR.sd_log",
            ),
        ] {
            let mut t = PriorTable::default();
            t.params.insert(name.into(), entry);
            let e = PriorSpec::Table(t).resolve(&c, &free).unwrap_err();
            assert_eq!(e.0, field, "{e:?}");
        }
        let t = PriorTable {
            sd_log: f64::NAN,
            ..PriorTable::default()
        };
        assert_eq!(
            PriorSpec::Table(t).resolve(&c, &free).unwrap_err().0,
            "prior.sd_log"
        );
    }
}
