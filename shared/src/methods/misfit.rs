//! Whether the fit is as good as the noise says it should be: a χ² test per recording (or
//! tracing, or index) and overall, at the estimate (docs/RECORDINGS.md, "Misfit").
//!
//! With residuals divided by their noise sd, a term of n residuals has, at the truth,
//! E[χ²] = n·c, c = (1 − ρ)/(1 + ρ) the effective-samples factor of AR(1) noise of lag-one
//! correlation ρ (1 for white noise), and Var[χ²] = 2n·c²·(1 + ρ²)/(1 − ρ²). At the
//! estimate the fit has absorbed part of it: the term's leverage h (the trace of the hat
//! matrix J·Σ·Jᵀ over its rows, Σ the posterior covariance) comes off the mean, and the
//! variance shrinks in proportion. χ² is then tested as a·χ²(ν) with the same two moments
//! (Satterthwaite): a = Var/(2·E), ν = 2·E²/Var. A term with p < [`MISFIT_P`] does not fit.
//! Where the whole fit fails the test, the posterior's sds are multiplied by √(χ²/E), the
//! misfit factor (as FOSM tools scale their covariance by the residual variance).

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use statrs::distribution::{ChiSquared, ContinuousCDF};

use crate::fit::objective::TermLayout;
use crate::model::tracings::TRACING_NAMES;

/// A test below this p-value says the term does not fit.
pub const MISFIT_P: f64 = 0.01;

/// One χ² test.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TermMisfit {
    /// The tracing (`all` for the whole fit).
    pub tracing: String,
    /// `recording`, `tracing`, an index kind, or `all`.
    pub kind: String,
    pub chi2: f64,
    /// Residuals tested.
    pub n: usize,
    /// E[χ²] at the estimate, and the effective degrees of freedom ν.
    pub expected: f64,
    pub dof: f64,
    pub p_value: f64,
    /// χ²/E: how much larger the misfit is than the noise explains.
    pub ratio: f64,
}

impl TermMisfit {
    pub fn fails(&self) -> bool {
        self.p_value < MISFIT_P
    }

    fn of(tracing: String, kind: String, chi2: f64, n: usize, mean: f64, var: f64) -> Self {
        let mean = mean.max(f64::MIN_POSITIVE);
        let var = var.max(f64::MIN_POSITIVE);
        let a = var / (2.0 * mean);
        let dof = 2.0 * mean * mean / var;
        let p_value = ChiSquared::new(dof).map_or(f64::NAN, |d| d.sf(chi2 / a));
        Self {
            tracing,
            kind,
            chi2,
            n,
            expected: mean,
            dof,
            p_value,
            ratio: chi2 / mean,
        }
    }
}

/// The tests of one estimate, and the factor its sds are multiplied by.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Misfit {
    pub terms: Vec<TermMisfit>,
    pub overall: TermMisfit,
    /// √(χ²/E) when the whole fit fails its test, else 1.
    pub inflation: f64,
}

/// Each row's leverage J_i·Σ·J_iᵀ.
fn leverages(jac: &DMatrix<f64>, cov: &DMatrix<f64>) -> Vec<f64> {
    let m = jac * cov;
    (0..jac.nrows())
        .map(|i| m.row(i).dot(&jac.row(i)))
        .collect()
}

/// The tests of the data residuals `r0` (Jacobian `jac`, posterior covariance `cov`) laid
/// out as `layout`; a free gain's prior row is not data and is left out.
pub fn assess(layout: &[TermLayout], jac: &DMatrix<f64>, cov: &DMatrix<f64>, r0: &[f64]) -> Misfit {
    let lev = leverages(jac, cov);
    let (mut chi2_all, mut n_all, mut mean_all, mut var_all) = (0.0, 0, 0.0, 0.0);
    let terms = layout
        .iter()
        .map(|t| {
            let n = t.data.len();
            let chi2: f64 = r0[t.data.clone()].iter().map(|r| r * r).sum();
            let h: f64 = lev[t.data.clone()].iter().sum();
            let rho = t.rho.clamp(0.0, 0.95);
            let c = (1.0 - rho) / (1.0 + rho);
            let nc = n as f64 * c;
            // The fit takes at most three quarters of a term's expected misfit.
            let mean = (nc - h).max(0.25 * nc);
            let var = 2.0 * n as f64 * c * c * (1.0 + rho * rho) / (1.0 - rho * rho) * mean / nc;
            chi2_all += chi2;
            n_all += n;
            mean_all += mean;
            var_all += var;
            TermMisfit::of(
                TRACING_NAMES[t.tracing].to_string(),
                t.kind.clone(),
                chi2,
                n,
                mean,
                var,
            )
        })
        .collect();
    let overall = TermMisfit::of(
        "all".into(),
        "all".into(),
        chi2_all,
        n_all,
        mean_all,
        var_all,
    );
    let inflation = if overall.fails() && overall.ratio > 1.0 {
        overall.ratio.sqrt()
    } else {
        1.0
    };
    Misfit {
        terms,
        overall,
        inflation,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_test_is_calibrated_for_white_and_correlated_noise() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for rho in [0.0, 0.7] {
            let c: f64 = (1.0 - rho) / (1.0 + rho);
            let mut fails = 0;
            for _ in 0..400 {
                // AR(1) noise of unit variance, weighed by √c as the objective does.
                let mut e = 0.0;
                let r: Vec<f64> = (0..300)
                    .map(|k| {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        e = if k == 0 {
                            z
                        } else {
                            rho * e + (1.0 - rho * rho).sqrt() * z
                        };
                        e * c.sqrt()
                    })
                    .collect();
                let layout = [TermLayout {
                    tracing: 1,
                    kind: "recording".into(),
                    data: 0..300,
                    gain: None,
                    rho,
                }];
                let jac = DMatrix::zeros(300, 1);
                let cov = DMatrix::identity(1, 1);
                if assess(&layout, &jac, &cov, &r).terms[0].fails() {
                    fails += 1;
                }
            }
            // 1% expected: 4 of 400.
            assert!(fails <= 12, "ρ = {rho}: {fails} of 400 fail");
        }
    }
}
