//! The Laplace approximation of the posterior at an estimate, what it says about which
//! parameters the tracings identify, and which tracing to add next (experiment design).
//!
//! In log-parameters u = log θ, with data residuals r(u) already divided by the noise σ and
//! a log-normal prior N(μ, diag(s²)), the negative log-posterior is ½‖r(u)‖² + ½Σ((u−μ)/s)².
//! Its Gauss–Newton Hessian at the estimate is H = JᵀJ + diag(1/s²), J the Jacobian of the
//! data residuals (central differences in u, one batch of 2p runs; with `lm.jacobian =
//! "exact"` the exact Jacobian of dual numbers), and the posterior is
//! approximately N(û, H⁻¹). Without a noise level (plain least squares) the residuals'
//! variance is estimated from the fit, s² = ‖r‖²/(n − p), as in nonlinear regression, and
//! H = JᵀJ/s². Each free parameter gets its posterior sd in log units and the 95% interval
//! exp(û ± 1.96·sd); the eigenvectors of H with the smallest eigenvalues are the parameter
//! combinations the data cannot separate.

use nalgebra::{DMatrix, SymmetricEigen};
use serde::{Deserialize, Serialize};

use crate::fit::bounds::{Bounds, from_log, to_log};
use crate::fit::evaluator::Evaluator;
use crate::fit::objective::sum_of_squares;
use crate::fit::prior::{DEFAULT_SD_LOG, Prior};
use crate::model::params::KEY_PARAMS;
use crate::{PARAM_NAMES, ParameterSet};

/// Step of the central differences, in log units (0.1%).
pub const STEP: f64 = 1e-3;
/// The 97.5% quantile of the standard normal.
pub const Z95: f64 = 1.959_963_984_540_054;
/// Weakest directions reported.
pub const WEAKEST: usize = 5;
/// Posterior/prior sd ratio below which a parameter is identified by the data.
pub const IDENTIFIED: f64 = 0.5;
/// Ratio above which the data hardly move it from the prior: not identified.
pub const NOT_IDENTIFIED: f64 = 0.9;

/// What the data say about one parameter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Posterior sd below half the prior's.
    Identified,
    /// Between half and 90% of the prior's.
    WeaklyIdentified,
    /// At least 90% of the prior's: the tracings hardly inform it.
    NotIdentified,
}

impl Verdict {
    pub fn of(ratio: f64) -> Self {
        if ratio < IDENTIFIED {
            Self::Identified
        } else if ratio < NOT_IDENTIFIED {
            Self::WeaklyIdentified
        } else {
            Self::NotIdentified
        }
    }
    pub fn label(self) -> &'static str {
        match self {
            Self::Identified => "identified",
            Self::WeaklyIdentified => "weakly identified",
            Self::NotIdentified => "not identified by these tracings",
        }
    }
}

/// A direction of the posterior precision (unit vector in log-parameters).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Direction {
    /// Posterior sd along it, log units (1/√eigenvalue).
    pub sd_log: f64,
    /// Its largest components: (parameter, coefficient), by decreasing |coefficient|, those
    /// that make up 90% of its squared length (at most 4).
    pub components: Vec<(String, f64)>,
}

impl Direction {
    /// E.g. `0.71·C_PLAC − 0.70·R_PLAC`.
    pub fn describe(&self) -> String {
        let mut s = String::new();
        for (k, (n, c)) in self.components.iter().enumerate() {
            let sign = if *c < 0.0 { "−" } else { "+" };
            if k == 0 {
                if *c < 0.0 {
                    s.push('−');
                }
            } else {
                s.push_str(&format!(" {sign} "));
            }
            s.push_str(&format!("{:.2}·{n}", c.abs()));
        }
        s
    }
}

/// One free parameter's posterior.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamPosterior {
    pub name: String,
    pub estimate: f64,
    /// Posterior sd of log θ.
    pub sd_log: f64,
    /// exp(log θ̂ ± 1.96·sd), parameter units.
    pub interval95: [f64; 2],
    /// The prior's sd (the default prior's, 0.5, when the job has none).
    pub prior_sd_log: f64,
    /// sd_log / prior_sd_log.
    pub ratio: f64,
    pub verdict: Verdict,
    /// The EnKF ensemble's own final sd of log θ (EnKF stages).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ensemble_sd_log: Option<f64>,
}

/// The Laplace posterior at one estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Posterior {
    /// Per free parameter, in MODEL.md order.
    pub params: Vec<ParamPosterior>,
    /// The weakest directions of the posterior precision over all free parameters, weakest
    /// first (with a prior, directions the data do not see at all tie at the prior's sd).
    pub weakest: Vec<Direction>,
    /// The weakest directions among the key parameters: eigenvectors of the inverse of their
    /// marginal posterior covariance (the other parameters integrated out), weakest first.
    #[serde(default)]
    pub weakest_key: Vec<Direction>,
    /// Data residuals' sum of squares at the estimate, and their number: with the right σ,
    /// chi2 ≈ n.
    pub data_chi2: f64,
    pub data_n: usize,
    /// The residual variance the Hessian was divided by: 1 with a noise level σ, else
    /// estimated from the fit.
    pub residual_variance: f64,
    /// Forward runs spent (dual passes of 8 tangents with the exact Jacobian).
    pub evaluations: usize,
    /// How J was taken; `None` in records written before this was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jacobian: Option<PosteriorJacobian>,
    /// The χ² tests of the fit (with a noise level σ); their `inflation` has been applied to
    /// every sd and interval here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub misfit: Option<crate::methods::misfit::Misfit>,
    /// Each recording with a free gain: its fitted scale and interval.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gains: Vec<GainPosterior>,
}

/// A recording's fitted scale, stated flow / model flow (1.3: the velocities and the stated
/// diameter, profile and angle give 30% more flow than the model's at the estimate).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GainPosterior {
    pub tracing: String,
    pub scale: f64,
    /// Posterior sd of ln(scale): given the parameters, plus what their uncertainty adds.
    pub sd_log: f64,
    pub interval95: [f64; 2],
    /// The prior's median and sd of ln(scale).
    pub prior_scale: f64,
    pub prior_sd_log: f64,
}

/// How a posterior's Jacobian was taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PosteriorJacobian {
    /// Central differences of step [`STEP`] in ln θ ([`data_jacobian`]): the jobs whose LM
    /// takes a difference stencil.
    Central,
    /// The exact derivative of the discrete scheme ([`exact_data_jacobian`]): the jobs whose
    /// LM takes a dual-number Jacobian (`exact` or `orbit`).
    Exact,
}

impl PosteriorJacobian {
    /// How the posterior of a job whose LM takes `scheme` takes J: exactly under the
    /// dual-number schemes (`orbit` too: the posterior is the run's), else by central
    /// differences.
    pub fn of(scheme: crate::methods::lm::JacobianScheme) -> Self {
        if scheme.is_dual() {
            Self::Exact
        } else {
            Self::Central
        }
    }

    /// The report's words for it.
    pub fn describe(self) -> String {
        match self {
            Self::Central => format!("J by central differences of step {STEP} in log-parameters"),
            Self::Exact => {
                "J exact (the derivative of the discrete scheme by its tangent-linear pass)".into()
            }
        }
    }
}

impl Posterior {
    /// The free parameters whose interval holds `truth`'s value, and how many free there are.
    pub fn coverage(&self, truth: &ParameterSet) -> (usize, usize) {
        let hits = self
            .params
            .iter()
            .filter(|p| {
                let i = crate::model::params::index_of(&p.name).expect("own names");
                let t = truth.get(i);
                p.interval95[0] <= t && t <= p.interval95[1]
            })
            .count();
        (hits, self.params.len())
    }
}

/// H⁻¹ of H = JᵀJ/s² + diag(prior precision) by its eigen-decomposition, with the
/// eigenvalues and vectors of H (ascending). Directions the data and prior leave flat
/// (eigenvalue ≤ 1e-12·largest) get the variance 1e12/largest: "unbounded".
pub fn laplace_covariance(
    jac: &DMatrix<f64>,
    residual_variance: f64,
    prior_precision: Option<&[f64]>,
) -> (DMatrix<f64>, Vec<f64>, DMatrix<f64>) {
    let p = jac.ncols();
    let mut h = jac.transpose() * jac / residual_variance;
    if let Some(pp) = prior_precision {
        for j in 0..p {
            h[(j, j)] += pp[j];
        }
    }
    let eig = SymmetricEigen::new(h);
    let mut order: Vec<usize> = (0..p).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let largest = eig.eigenvalues.iter().fold(0.0f64, |m, v| m.max(*v));
    let floor = (largest * 1e-12).max(f64::MIN_POSITIVE);
    let mut cov = DMatrix::zeros(p, p);
    let mut values = Vec::with_capacity(p);
    let mut vectors = DMatrix::zeros(p, p);
    for (k, &a) in order.iter().enumerate() {
        let lam = eig.eigenvalues[a].max(floor);
        let v = eig.eigenvectors.column(a);
        cov += v * v.transpose() / lam;
        values.push(eig.eigenvalues[a]);
        vectors.set_column(k, &v);
    }
    (cov, values, vectors)
}

/// The Jacobian of the data residuals at log-point `u` (all 72) for the `free` columns,
/// central differences of step [`STEP`] held inside the bounds (one-sided at a bound or
/// where one side diverges; a zero column where both do). Returns J, the residuals at `u`
/// and the forward runs spent.
pub fn data_jacobian(
    evaluator: &dyn Evaluator,
    u: &[f64],
    bounds: &Bounds,
) -> Option<(DMatrix<f64>, Vec<f64>, usize)> {
    let (lo, hi) = (bounds.log_lo(), bounds.log_hi());
    let n_data = evaluator.objective().data_residual_count();
    let mut points = vec![from_log(u, &lo, &hi)];
    let mut steps = Vec::with_capacity(bounds.free.len());
    for &i in &bounds.free {
        let up = (u[i] + STEP).min(hi[i]);
        let down = (u[i] - STEP).max(lo[i]);
        for v in [up, down] {
            let mut w = u.to_vec();
            w[i] = v;
            points.push(from_log(&w, &lo, &hi));
        }
        steps.push((up - u[i], u[i] - down));
    }
    let res = evaluator.residuals(&points);
    let r0: Vec<f64> = res[0].as_ref()?[..n_data].to_vec();
    let mut jac = DMatrix::zeros(n_data, bounds.free.len());
    for (c, &(up, down)) in steps.iter().enumerate() {
        let (a, b) = (&res[1 + 2 * c], &res[2 + 2 * c]);
        let (fa, fb, span) = match (a, b) {
            (Some(a), Some(b)) => (&a[..n_data], &b[..n_data], up + down),
            (Some(a), None) => (&a[..n_data], &r0[..], up),
            (None, Some(b)) => (&r0[..], &b[..n_data], down),
            (None, None) => continue,
        };
        if span <= 0.0 {
            continue;
        }
        for row in 0..n_data {
            jac[(row, c)] = (fa[row] - fb[row]) / span;
        }
    }
    Some((jac, r0, points.len()))
}

/// The Laplace posterior of `evaluator`'s objective at `estimate`, over `bounds.free`;
/// `ensemble_sd` is an EnKF run's final sd of log θ per free parameter. `None` when the
/// estimate's own run diverges.
pub fn laplace(
    evaluator: &dyn Evaluator,
    estimate: &ParameterSet,
    bounds: &Bounds,
    ensemble_sd: Option<&[f64]>,
) -> Option<Posterior> {
    let u = to_log(estimate);
    let (jac, r0, evaluations) = data_jacobian(evaluator, &u, bounds)?;
    Some(laplace_from(
        evaluator.objective(),
        estimate,
        bounds,
        ensemble_sd,
        jac,
        r0,
        evaluations,
        PosteriorJacobian::Central,
    ))
}

/// The data rows of the exact Jacobian (dual numbers, [`crate::fit::jacobian`]) at
/// `estimate`, in the same log units as [`data_jacobian`]: J, the data residuals and the
/// dual passes spent. `None` when the estimate's run diverges.
pub fn exact_data_jacobian(
    objective: &crate::fit::objective::Objective,
    config: &crate::SimConfig,
    estimate: &ParameterSet,
    bounds: &Bounds,
    threads: usize,
) -> Option<(DMatrix<f64>, Vec<f64>, usize)> {
    let n_data = objective.data_residual_count();
    let j =
        crate::fit::jacobian::exact_jacobian(objective, config, estimate, &bounds.free, threads)
            .ok()?;
    let jac = DMatrix::from_fn(n_data, j.columns.len(), |row, c| j.columns[c][row]);
    let passes = bounds.free.len().div_ceil(crate::fit::jacobian::CHUNK);
    Some((jac, j.residuals[..n_data].to_vec(), passes))
}

/// The Laplace posterior from the data Jacobian `jac` (taken as `jacobian` says) and
/// residuals `r0` at `estimate`.
#[allow(clippy::too_many_arguments)]
pub fn laplace_from(
    obj: &crate::fit::objective::Objective,
    estimate: &ParameterSet,
    bounds: &Bounds,
    ensemble_sd: Option<&[f64]>,
    jac: DMatrix<f64>,
    r0: Vec<f64>,
    evaluations: usize,
    jacobian: PosteriorJacobian,
) -> Posterior {
    let u = to_log(estimate);
    let free = &bounds.free;
    let p = free.len();
    let n = r0.len();
    let chi2 = sum_of_squares(&r0);
    let residual_variance = if obj.sigma.is_some() {
        1.0
    } else if n > p {
        (chi2 / (n - p) as f64).max(f64::MIN_POSITIVE)
    } else {
        1.0
    };
    let prior: Option<&Prior> = obj.prior.as_ref();
    let precision: Option<Vec<f64>> =
        prior.map(|pr| free.iter().map(|&i| 1.0 / (pr.sd[i] * pr.sd[i])).collect());
    let (cov, values, vectors) = laplace_covariance(&jac, residual_variance, precision.as_deref());
    let layout = obj.layout();
    let misfit = obj
        .sigma
        .is_some()
        .then(|| crate::methods::misfit::assess(&layout, &jac, &cov, &r0));
    let inflation = misfit.as_ref().map_or(1.0, |m| m.inflation);
    let gains = layout
        .iter()
        .enumerate()
        .filter_map(|(t, l)| {
            let (row, g) = l.gain?;
            let u_hat = g.mean_log + g.sd_log * r0[row];
            let cond = obj.gain_conditional_sd(t, &r0[l.data.clone()])?;
            // du/dθ = τ·(the prior row's derivative).
            let du = jac.row(row).transpose() * g.sd_log;
            let through = (du.transpose() * &cov * &du)[(0, 0)].max(0.0);
            let sd = (cond * cond + through).sqrt() * inflation;
            Some(GainPosterior {
                tracing: crate::TRACING_NAMES[l.tracing].to_string(),
                scale: u_hat.exp(),
                sd_log: sd,
                interval95: [(u_hat - Z95 * sd).exp(), (u_hat + Z95 * sd).exp()],
                prior_scale: g.mean_log.exp(),
                prior_sd_log: g.sd_log,
            })
        })
        .collect();
    let params = free
        .iter()
        .enumerate()
        .map(|(j, &i)| {
            let sd = cov[(j, j)].max(0.0).sqrt() * inflation;
            let prior_sd = prior.map_or(DEFAULT_SD_LOG, |pr| pr.sd[i]);
            let ratio = sd / prior_sd;
            ParamPosterior {
                name: PARAM_NAMES[i].to_string(),
                estimate: estimate.get(i),
                sd_log: sd,
                interval95: [
                    (u[i] - Z95 * sd).exp().max(0.0),
                    (u[i] + Z95 * sd).exp().min(f64::MAX),
                ],
                prior_sd_log: prior_sd,
                ratio,
                verdict: Verdict::of(ratio),
                ensemble_sd_log: ensemble_sd.and_then(|s| s.get(j).copied()),
            }
        })
        .collect();
    let weakest = (0..WEAKEST.min(p))
        .map(|k| direction(vectors.column(k).as_slice(), values[k], free))
        .collect();
    let key: Vec<usize> = KEY_PARAMS
        .iter()
        .filter_map(|k| free.iter().position(|f| f == k))
        .collect();
    let weakest_key = if key.is_empty() {
        Vec::new()
    } else {
        let block = DMatrix::from_fn(key.len(), key.len(), |a, b| cov[(key[a], key[b])]);
        let eig = SymmetricEigen::new(block);
        // Largest marginal variance = weakest marginal precision.
        let mut order: Vec<usize> = (0..key.len()).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let key_free: Vec<usize> = key.iter().map(|&j| free[j]).collect();
        order
            .iter()
            .take(3)
            .map(|&a| {
                direction(
                    eig.eigenvectors.column(a).as_slice(),
                    1.0 / eig.eigenvalues[a].max(f64::MIN_POSITIVE),
                    &key_free,
                )
            })
            .collect()
    };
    Posterior {
        params,
        weakest,
        weakest_key,
        data_chi2: chi2,
        data_n: n,
        residual_variance,
        evaluations,
        jacobian: Some(jacobian),
        misfit,
        gains,
    }
}

/// The posterior at every run's estimate of a job (`None` where the estimate's run
/// diverges), in the order of `runs`.
pub fn of_runs(
    job: &crate::job::Job,
    runs: &[crate::methods::study::RunResult],
    threads: usize,
) -> Vec<Option<Posterior>> {
    let ev = crate::fit::evaluator::LocalEvaluator::new(job.objective.clone(), job.sim, threads);
    let exact = PosteriorJacobian::of(job.lm.jacobian) == PosteriorJacobian::Exact;
    runs.iter()
        .map(|r| {
            let ens = r.enkf.as_ref().map(|e| e.sd.as_slice());
            if exact {
                let (jac, r0, passes) = exact_data_jacobian(
                    &job.objective,
                    &job.sim,
                    &r.estimate,
                    &job.bounds,
                    threads,
                )?;
                Some(laplace_from(
                    &job.objective,
                    &r.estimate,
                    &job.bounds,
                    ens,
                    jac,
                    r0,
                    passes,
                    PosteriorJacobian::Exact,
                ))
            } else {
                laplace(&ev, &r.estimate, &job.bounds, ens)
            }
        })
        .collect()
}

fn direction(v: &[f64], eigenvalue: f64, free: &[usize]) -> Direction {
    let mut c: Vec<(usize, f64)> = v.iter().copied().enumerate().collect();
    c.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
    // Sign: the largest component positive.
    let sign = if c.first().is_some_and(|x| x.1 < 0.0) {
        -1.0
    } else {
        1.0
    };
    let mut components = Vec::new();
    let mut mass = 0.0;
    for &(j, x) in c.iter().take(4) {
        components.push((PARAM_NAMES[free[j]].to_string(), sign * x));
        mass += x * x;
        if mass >= 0.9 {
            break;
        }
    }
    Direction {
        sd_log: 1.0 / eigenvalue.max(f64::MIN_POSITIVE).sqrt(),
        components,
    }
}

/// log det of the key parameters' block of a covariance over `free`.
pub fn key_log_det(cov: &DMatrix<f64>, free: &[usize]) -> f64 {
    let idx: Vec<usize> = KEY_PARAMS
        .iter()
        .filter_map(|k| free.iter().position(|f| f == k))
        .collect();
    let k = idx.len();
    let block = DMatrix::from_fn(k, k, |a, b| cov[(idx[a], idx[b])]);
    match block.cholesky() {
        Some(c) => 2.0 * c.l().diagonal().iter().map(|d| d.ln()).sum::<f64>(),
        None => f64::INFINITY,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A linear-Gaussian problem y = A·x + e, e ~ N(0, σ²I), x ~ N(μ, diag(s²)): the posterior
    /// covariance is (AᵀA/σ² + diag(1/s²))⁻¹ exactly.
    #[test]
    fn laplace_covariance_is_the_linear_gaussian_closed_form() {
        let a = DMatrix::from_row_slice(
            5,
            3,
            &[
                1.0, 0.5, 0.0, //
                0.2, 1.0, 0.3, //
                0.0, 0.4, 1.0, //
                1.0, 1.0, 1.0, //
                0.3, -0.2, 0.1,
            ],
        );
        let sigma = 0.1;
        let s = [0.5, 2.0, 1.0];
        // Residuals divided by σ: J = A/σ, unit residual variance.
        let j = &a / sigma;
        let prec: Vec<f64> = s.iter().map(|v| 1.0 / (v * v)).collect();
        let (cov, values, _) = laplace_covariance(&j, 1.0, Some(&prec));
        let mut h = a.transpose() * &a / (sigma * sigma);
        for k in 0..3 {
            h[(k, k)] += prec[k];
        }
        let want = h.clone().try_inverse().unwrap();
        for r in 0..3 {
            for c in 0..3 {
                assert!(
                    (cov[(r, c)] - want[(r, c)]).abs() < 1e-12 * want[(r, r)].abs(),
                    "{r},{c}: {} vs {}",
                    cov[(r, c)],
                    want[(r, c)]
                );
            }
        }
        assert!(values.windows(2).all(|w| w[0] <= w[1]));
        // The same through an estimated residual variance: J unscaled, σ² given.
        let (cov2, _, _) = laplace_covariance(&a, sigma * sigma, Some(&prec));
        assert!((cov2 - want).abs().max() < 1e-12);
        // Without a prior, a direction the data do not see is unbounded, not NaN.
        let flat = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 2.0, 2.0]);
        let (c, v, vec) = laplace_covariance(&flat, 1.0, None);
        assert!(c[(0, 0)] > 1e9 && c[(0, 0)].is_finite());
        assert!(v[0].abs() < 1e-9);
        let d = direction(vec.column(0).as_slice(), v[0], &[0, 1]);
        assert_eq!(d.components.len(), 2);
        assert!((d.components[0].1.abs() - 0.5f64.sqrt()).abs() < 1e-9);
        assert!(d.components[0].1 * d.components[1].1 < 0.0, "{d:?}");
    }

    #[test]
    fn verdicts() {
        assert_eq!(Verdict::of(0.1), Verdict::Identified);
        assert_eq!(Verdict::of(0.7), Verdict::WeaklyIdentified);
        assert_eq!(Verdict::of(0.95), Verdict::NotIdentified);
    }
}
