//! The LM search as it was written on the `levenberg-marquardt` crate: the reference the
//! ask/tell machine is tested against, bit for bit.

use std::cell::{Cell, RefCell};

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Owned};

use super::{JacobianScheme, LmConfig, LmOutcome, LmProgress, smoothed_slope};
use crate::fit::bounds::{Bounds, from_log, to_log};
use crate::fit::evaluator::Evaluator;
use crate::fit::objective::sum_of_squares;
use crate::{NUM_PARAMS, ParameterSet};

/// Residual penalty for a diverged trial point (the normalised residuals of a real run are
/// of order 1 at worst).
const DIVERGED_RESIDUAL: f64 = 1e3;

struct Problem<'a> {
    evaluator: &'a dyn Evaluator,
    config: LmConfig,
    lo: Vec<f64>,
    hi: Vec<f64>,
    /// Free parameter indices: the LM variables are their log-values.
    free: Vec<usize>,
    /// Log-values of all 72 (the fixed ones stay as they are).
    base: Vec<f64>,
    /// The current variables (free log-values).
    u: DVector<f64>,
    residuals: Option<DVector<f64>>,
    m: usize,
    evaluations: Cell<usize>,
    iterations: Cell<usize>,
    best: RefCell<(Vec<f64>, f64)>,
    trace: RefCell<Vec<f64>>,
    progress: LmProgress<'a>,
    cancel: Option<&'a std::sync::atomic::AtomicBool>,
}

impl Problem<'_> {
    /// All 72 log-values for variables `x`, clamped into the bounds.
    fn full(&self, x: &[f64]) -> Vec<f64> {
        let mut u = self.base.clone();
        for (j, &i) in self.free.iter().enumerate() {
            u[i] = x[j].clamp(self.lo[i], self.hi[i]);
        }
        u
    }

    fn point(&self, u: &[f64]) -> ParameterSet {
        from_log(u, &self.lo, &self.hi)
    }

    fn eval(&self, points: &[Vec<f64>]) -> Vec<DVector<f64>> {
        let sets: Vec<ParameterSet> = points.iter().map(|u| self.point(u)).collect();
        self.evaluations.set(self.evaluations.get() + sets.len());
        self.evaluator
            .residuals(&sets)
            .into_iter()
            .map(|r| match r {
                Some(r) => DVector::from_vec(r),
                None => DVector::from_element(self.m, DIVERGED_RESIDUAL),
            })
            .collect()
    }
}

impl Problem<'_> {
    /// The exact Jacobian at the clamped point `u`: ∂r/∂ln p of the free parameters is
    /// ∂r/∂u (a parameter at a bound gets its one-sided derivative into the box, the only
    /// side LM's clamped steps can move it).
    fn exact_jacobian(&self, u: &[f64]) -> Option<DMatrix<f64>> {
        let point = self.point(u);
        let orbit = self.config.jacobian == JacobianScheme::Orbit;
        let j = if orbit {
            self.evaluator.orbit_jacobian(&point, &self.free)?
        } else {
            self.evaluator.jacobian(&point, &self.free)?
        };
        self.evaluations
            .set(self.evaluations.get() + super::jacobian_runs(self.free.len(), orbit));
        let n = self.free.len();
        Some(DMatrix::from_fn(self.m, n, |row, col| j.columns[col][row]))
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Problem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        let u = self.full(x.as_slice());
        self.u = DVector::from_vec(self.free.iter().map(|&i| u[i]).collect());
        let r = self
            .eval(std::slice::from_ref(&u))
            .pop()
            .expect("one point");
        let f = sum_of_squares(r.as_slice());
        let mut best = self.best.borrow_mut();
        if f < best.1 {
            *best = (u, f);
        }
        self.residuals = Some(r);
    }

    fn params(&self) -> DVector<f64> {
        self.u.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        self.residuals.clone()
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        let it = self.iterations.get();
        let best = self.best.borrow().1;
        self.trace.borrow_mut().push(best);
        (self.progress)(it, best);
        if it >= self.config.max_iterations {
            return None; // the iteration budget: ends the search with the best point seen
        }
        if self
            .cancel
            .is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed))
        {
            return None;
        }
        self.iterations.set(it + 1);
        let u = self.full(self.u.as_slice());
        if self.config.jacobian.is_dual() {
            return self.exact_jacobian(&u);
        }
        let h = self.config.step;
        let n = self.free.len();
        let offsets: &[i32] = match self.config.jacobian {
            JacobianScheme::Stencil9 => &[-4, -3, -2, -1, 1, 2, 3, 4],
            JacobianScheme::Central => &[-1, 1],
            JacobianScheme::Exact | JacobianScheme::Orbit => unreachable!("handled above"),
        };
        let mut points = Vec::with_capacity(n * offsets.len());
        for &i in &self.free {
            for &k in offsets {
                let mut v = u.clone();
                v[i] += k as f64 * h;
                points.push(v);
            }
        }
        let r = self.eval(&points);
        let r0 = self.residuals.as_ref().expect("set_params comes first");
        // The stencil's Jacobian, written out again rather than calling the machine's
        // `difference_column` (mod.rs, which the workers run): this is the independent
        // reference the machine is tested against bit for bit, so it must not share the code
        // under test.
        let mut jac = DMatrix::zeros(self.m, n);
        let per = offsets.len();
        for (col, &i) in self.free.iter().enumerate() {
            let block = &r[col * per..(col + 1) * per];
            // The clamped step actually taken on each side (bounds can cut it).
            let up = (u[i] + h).min(self.hi[i]) - u[i];
            let down = u[i] - (u[i] - h).max(self.lo[i]);
            for row in 0..self.m {
                jac[(row, col)] = match self.config.jacobian {
                    JacobianScheme::Central => {
                        let span = up + down;
                        if span > 0.0 {
                            (block[1][row] - block[0][row]) / span
                        } else {
                            0.0
                        }
                    }
                    JacobianScheme::Exact | JacobianScheme::Orbit => {
                        unreachable!("handled above")
                    }
                    JacobianScheme::Stencil9 => {
                        // Values at offsets −4…4 (index 4 is the centre).
                        let mut f = [0.0; 9];
                        for (j, k) in offsets.iter().enumerate() {
                            f[(k + 4) as usize] = block[j][row];
                        }
                        f[4] = r0[row];
                        smoothed_slope(&f, h)
                    }
                };
            }
        }
        Some(jac)
    }
}

/// Minimises the evaluator's objective from `start` by LM.
pub fn fit_with_crate(
    evaluator: &dyn Evaluator,
    start: &ParameterSet,
    bounds: &Bounds,
    config: &LmConfig,
    progress: LmProgress<'_>,
    cancel: Option<&std::sync::atomic::AtomicBool>,
) -> LmOutcome {
    let lo = bounds.log_lo();
    let hi = bounds.log_hi();
    let m = evaluator.objective().residual_count();
    let mut u0 = to_log(start);
    for i in 0..NUM_PARAMS {
        u0[i] = u0[i].clamp(lo[i], hi[i]);
    }
    let x0: Vec<f64> = bounds.free.iter().map(|&i| u0[i]).collect();
    let mut problem = Problem {
        evaluator,
        config: *config,
        lo,
        hi,
        free: bounds.free.clone(),
        base: u0.clone(),
        u: DVector::from_vec(x0.clone()),
        residuals: None,
        m,
        evaluations: Cell::new(0),
        iterations: Cell::new(0),
        best: RefCell::new((u0.clone(), f64::INFINITY)),
        trace: RefCell::new(Vec::new()),
        progress,
        cancel,
    };
    problem.set_params(&DVector::from_vec(x0));
    let lm = LevenbergMarquardt::new()
        .with_ftol(config.ftol)
        .with_xtol(config.xtol)
        .with_gtol(config.gtol)
        .with_scale_diag(config.scale_diag)
        .with_stepbound(config.stepbound)
        .with_patience(100);
    let (problem, report) = lm.minimize(problem);
    let (u, f) = problem.best.borrow().clone();
    let termination = match report.termination {
        levenberg_marquardt::TerminationReason::User(_) => "iteration budget".to_string(),
        t => format!("{t:?}"),
    };
    let mut trace = problem.trace.borrow().clone();
    if trace.last() != Some(&f) {
        trace.push(f);
    }
    LmOutcome {
        estimate: problem.point(&u),
        objective: f,
        evaluations: problem.evaluations.get(),
        iterations: problem.iterations.get(),
        termination,
        trace,
    }
}
