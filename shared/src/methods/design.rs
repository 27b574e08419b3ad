//! Experiment design: which tracing, added to those observed, would shrink the posterior of
//! the 12 key parameters most.
//!
//! At a point θ (the reference fetus or an estimate), one Jacobian of the residuals of all
//! 59 tracings (each divided by its noise σ·peak, the same rule as calibration) gives each
//! tracing's Fisher information JᵢᵀJᵢ. The posterior precision of the observed set is the
//! sum of theirs plus the prior precision; adding tracing c adds J_cᵀJ_c. Candidates are
//! ranked by the reduction of log det of the key parameters' posterior covariance (in nats;
//! the expected information gain about them, for a linear-Gaussian model, is half of it).

use std::sync::Arc;

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use crate::fit::bounds::{Bounds, to_log};
use crate::fit::evaluator::LocalEvaluator;
use crate::fit::objective::{Metric, Objective, Targets};
use crate::fit::prior::Prior;
use crate::methods::posterior::{
    PosteriorJacobian, data_jacobian, exact_data_jacobian, key_log_det, laplace_covariance,
};
use crate::model::params::KEY_PARAMS;
use crate::{ObservationSet, PARAM_NAMES, ParameterSet, SimConfig, TRACING_NAMES};

/// One candidate tracing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub tracing: String,
    /// Reduction of log det of the key parameters' posterior covariance, nats.
    pub log_det_reduction: f64,
    /// The geometric-mean shrink of the key parameters' posterior sd, %:
    /// 100·(1 − exp(−reduction/(2·12))).
    pub key_sd_shrink_percent: f64,
    /// The key parameter whose posterior sd shrinks most, and by how much, %.
    pub best_param: String,
    pub best_param_shrink_percent: f64,
}

/// The design table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Design {
    pub observed: Vec<String>,
    /// σ of the candidate tracings.
    pub sigma: f64,
    /// Key parameters' posterior sd (log units) with the observed tracings only.
    pub base_key_sd: Vec<(String, f64)>,
    /// Candidates, most informative first.
    pub candidates: Vec<Candidate>,
    /// Forward runs spent (an exact Jacobian counted as one per 8 free parameters).
    pub evaluations: usize,
    /// How the Jacobian was taken (as the job's posterior takes it); `None` in designs
    /// written before this was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jacobian: Option<PosteriorJacobian>,
}

/// Why a design could not be made.
#[derive(Debug, thiserror::Error)]
pub enum DesignError {
    #[error("the model diverges at the design point")]
    Diverged,
    #[error("no key parameter is free")]
    NoKey,
}

/// Ranks the tracings not in `observed` at point `at`. `sigma_of(i)` is tracing i's noise
/// level when observed (candidates get `sigma`); `prior` over `bounds.free`. `jacobian`
/// says how J is taken: exactly, as the posterior of a job whose LM takes a dual-number
/// Jacobian (the default), or by central differences.
#[allow(clippy::too_many_arguments)]
pub fn rank(
    at: &ParameterSet,
    observed: &[usize],
    sigma_of: &dyn Fn(usize) -> f64,
    sigma: f64,
    prior: Option<&Prior>,
    bounds: &Bounds,
    sim: &SimConfig,
    jacobian: PosteriorJacobian,
    threads: usize,
) -> Result<Design, DesignError> {
    let free = &bounds.free;
    if !KEY_PARAMS.iter().any(|k| free.contains(k)) {
        return Err(DesignError::NoKey);
    }
    let mut cfg = *sim;
    cfg.record = crate::Record::LastCycle;
    let run = crate::model::simulate(at, &cfg).map_err(|_| DesignError::Diverged)?;
    let targets = Targets::from_tracings(&run, &ObservationSet::A);
    let sig: Vec<f64> = targets
        .observed
        .iter()
        .map(|&i| {
            if observed.contains(&i) {
                sigma_of(i)
            } else {
                sigma
            }
        })
        .collect();
    let objective = Objective::bayesian(targets, Metric::L2, Some(sig), None);
    let rows = objective.term_rows();
    let (jac, _, evaluations) = match jacobian {
        PosteriorJacobian::Exact => exact_data_jacobian(&objective, &cfg, at, bounds, threads),
        PosteriorJacobian::Central => {
            let ev = LocalEvaluator::new(Arc::new(objective), cfg, threads);
            data_jacobian(&ev, &to_log(at), bounds)
        }
    }
    .ok_or(DesignError::Diverged)?;
    let info = |tracings: &mut dyn Iterator<Item = usize>| -> DMatrix<f64> {
        let p = jac.ncols();
        let mut h = DMatrix::zeros(p, p);
        for t in tracings {
            if let Some((_, r)) = rows.iter().find(|(i, _)| *i == t) {
                let block = jac.rows(r.start, r.len());
                h += block.transpose() * block;
            }
        }
        h
    };
    let precision: Option<Vec<f64>> =
        prior.map(|pr| free.iter().map(|&i| 1.0 / (pr.sd[i] * pr.sd[i])).collect());
    let base = info(&mut observed.iter().copied());
    // laplace_covariance takes J; pass a square root of the information instead.
    let cov_of = |h: &DMatrix<f64>| -> DMatrix<f64> {
        let root = sqrt_psd(h);
        laplace_covariance(&root, 1.0, precision.as_deref()).0
    };
    let base_cov = cov_of(&base);
    let base_det = key_log_det(&base_cov, free);
    let key_cols: Vec<(usize, usize)> = KEY_PARAMS
        .iter()
        .filter_map(|&k| free.iter().position(|&f| f == k).map(|j| (k, j)))
        .collect();
    let mut candidates: Vec<Candidate> = rows
        .iter()
        .map(|(t, _)| *t)
        .filter(|t| !observed.contains(t))
        .map(|t| {
            let h = &base + info(&mut std::iter::once(t));
            let cov = cov_of(&h);
            let red = base_det - key_log_det(&cov, free);
            let (best, shrink) = key_cols
                .iter()
                .map(|&(k, j)| {
                    let s = 100.0 * (1.0 - (cov[(j, j)] / base_cov[(j, j)]).max(0.0).sqrt());
                    (k, s)
                })
                .fold((KEY_PARAMS[0], f64::NEG_INFINITY), |a, b| {
                    if b.1 > a.1 { b } else { a }
                });
            Candidate {
                tracing: TRACING_NAMES[t].to_string(),
                log_det_reduction: red,
                key_sd_shrink_percent: 100.0 * (1.0 - (-red / (2.0 * key_cols.len() as f64)).exp()),
                best_param: PARAM_NAMES[best].to_string(),
                best_param_shrink_percent: shrink,
            }
        })
        .collect();
    candidates.sort_by(|a, b| b.log_det_reduction.total_cmp(&a.log_det_reduction));
    Ok(Design {
        observed: observed
            .iter()
            .map(|&i| TRACING_NAMES[i].to_string())
            .collect(),
        sigma,
        base_key_sd: key_cols
            .iter()
            .map(|&(k, j)| (PARAM_NAMES[k].to_string(), base_cov[(j, j)].sqrt()))
            .collect(),
        candidates,
        evaluations,
        jacobian: Some(jacobian),
    })
}

/// A matrix R with RᵀR = H for a symmetric positive semi-definite H.
fn sqrt_psd(h: &DMatrix<f64>) -> DMatrix<f64> {
    let e = nalgebra::SymmetricEigen::new(h.clone());
    let d = DMatrix::from_diagonal(&e.eigenvalues.map(|v| v.max(0.0).sqrt()));
    d * e.eigenvectors.transpose()
}

/// The design as a Markdown table.
pub fn table(d: &Design) -> String {
    let mut s = format!(
        "Observed: {}. Candidates with σ = {}; ranked by the reduction of log det of the {} key parameters' posterior covariance{}.\n\n",
        d.observed.join(", "),
        d.sigma,
        KEY_PARAMS.len(),
        match d.jacobian {
            Some(j) => format!(", {}", j.describe()),
            None => String::new(),
        }
    );
    s.push_str("| rank | add tracing | log det reduction (nats) | key sd shrink (geometric mean) | most helped key parameter |\n|---:|---|---:|---:|---|\n");
    for (k, c) in d.candidates.iter().enumerate() {
        s.push_str(&format!(
            "| {} | {} | {:.2} | {:.1}% | {} ({:.1}%) |\n",
            k + 1,
            c.tracing,
            c.log_det_reduction,
            c.key_sd_shrink_percent,
            c.best_param,
            c.best_param_shrink_percent
        ));
    }
    s
}
