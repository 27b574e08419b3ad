//! Levenberg–Marquardt local search (the paper's §2.4.2), MINPACK's `lmder` as an ask/tell
//! state machine, in log-parameters held inside the bounds.
//!
//! [`Lm::ask`] names the runs it needs next: the start point, one trial step, or the runs
//! of one Jacobian (all its stencil points at once, or the exact Jacobian at a point);
//! [`Lm::tell`] takes their residuals. No threads, no I/O: the caller runs the batches
//! wherever it likes (local threads, or the farm's workers, a task per piece), and the
//! state is plain data that can be stored after every tell and resumed to the bit. The
//! numerical steps are MINPACK's, as the `levenberg-marquardt` crate writes them
//! ([`minpack`]); the search takes bit for bit the crate's steps (tested against it) until a
//! step would leave the bounds: that one is projected onto them (the crate's is not), with
//! the predicted reduction along the step made (`Lm::trial`).
//!
//! The Jacobian is exact (the default: the run's tangent-linear pass through the model
//! kernel, `fit::jacobian`), or the paper's smoothed 9-point central stencil: for each
//! parameter the
//! residuals at offsets −4h…+4h (8 extra runs), smoothed across the offsets by a Gaussian
//! kernel (¼, ½, ¼), the extreme points dropped, and the slope taken by least squares from
//! the remaining seven; or plain central differences (2 runs per parameter). All the runs of
//! one Jacobian (576 for the stencil) go to the evaluator as one batch ([`StencilAsk`]),
//! which reduces each parameter's runs to its column ([`difference_column`]) where they
//! ran: through the farm, on the workers, so that columns travel back rather than 576
//! residual vectors. A trial point whose
//! run diverges gets a residual vector far above any real one, so LM rejects the step and
//! shrinks its trust region: a diverged run is never a crash.

pub mod minpack;
#[cfg(test)]
mod reference;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::fit::bounds::{Bounds, from_log, to_log};
use crate::fit::evaluator::Evaluator;
use crate::fit::jacobian::{CHUNK, Jacobian};
use crate::fit::objective::sum_of_squares;
use crate::{NUM_PARAMS, ParameterSet};
use minpack::{EPSMCH, Lls, enorm, lmpar};

/// How the Jacobian is estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum JacobianScheme {
    /// The paper's smoothed 9-point stencil (8 runs per parameter).
    Stencil9,
    /// Exact: the derivative of the discrete scheme, by the run's tangent-linear pass (the
    /// default; docs/MODEL.md "Exact Jacobians", docs/RESULTS.md "Exact Jacobians").
    #[default]
    Exact,
    /// The periodic orbit's Jacobian by shooting on the last cycle (one-cycle dual passes,
    /// `fit::jacobian::orbit_jacobian_on`): 3–4× cheaper than `exact`, but not the 20-cycle
    /// run's derivative (docs/MODEL.md, "The periodic orbit's Jacobian").
    Orbit,
    /// Central differences (2 runs per parameter).
    Central,
}

impl JacobianScheme {
    /// The job file's name of the scheme (`lm.jacobian`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Stencil9 => "stencil9",
            Self::Exact => "exact",
            Self::Orbit => "orbit",
            Self::Central => "central",
        }
    }

    /// Whether the Jacobian comes from dual passes (`exact`, `orbit`) rather than runs.
    pub fn is_dual(self) -> bool {
        matches!(self, Self::Exact | Self::Orbit)
    }

    /// The offsets, in steps of ln p, of a difference scheme's runs for one column (the
    /// centre, offset 0, is the current point's run); none for the dual schemes.
    pub fn offsets(self) -> &'static [i32] {
        match self {
            Self::Stencil9 => &[-4, -3, -2, -1, 1, 2, 3, 4],
            Self::Central => &[-1, 1],
            Self::Exact | Self::Orbit => &[],
        }
    }

    /// The difference scheme with `runs` runs per column, if there is one.
    pub fn with_runs(runs: usize) -> Option<Self> {
        [Self::Stencil9, Self::Central]
            .into_iter()
            .find(|s| s.offsets().len() == runs)
    }
}

/// The runs of one difference Jacobian (`stencil9` or `central`) and what turns them into
/// its columns: the evaluator runs the points and reduces each column's runs to its column
/// ([`difference_column`]) where they ran, so that a column, not its runs' residual
/// vectors, is what travels back (8 times less for the stencil).
#[derive(Debug, Clone, PartialEq)]
pub struct StencilAsk {
    pub scheme: JacobianScheme,
    /// The step h in ln p.
    pub step: f64,
    /// The residuals at the centre (the current point, whose run LM already has).
    pub centre: Vec<f64>,
    /// The free parameter of each column.
    pub free: Vec<usize>,
    pub columns: Vec<StencilColumn>,
}

/// One column's runs.
#[derive(Debug, Clone, PartialEq)]
pub struct StencilColumn {
    /// The points at the scheme's offsets, in their order.
    pub points: Vec<ParameterSet>,
    /// The steps actually taken up and down in ln p (the bounds can cut them).
    pub up: f64,
    pub down: f64,
}

impl StencilAsk {
    /// Every column's points, column after column.
    pub fn points(&self) -> Vec<ParameterSet> {
        self.columns
            .iter()
            .flat_map(|c| c.points.iter().cloned())
            .collect()
    }

    /// The Jacobian from the residuals at [`Self::points`], in their order.
    pub fn jacobian(&self, residuals: &[Option<Vec<f64>>]) -> Jacobian {
        let steps: Vec<(f64, f64)> = self.columns.iter().map(|c| (c.up, c.down)).collect();
        Jacobian {
            residuals: self.centre.clone(),
            free: self.free.clone(),
            columns: difference_columns(self.scheme, self.step, &self.centre, &steps, residuals),
        }
    }
}

/// The columns of a difference Jacobian from its runs' residuals, column after column
/// (`None` for a diverged run), given per column the steps actually taken up and down: one
/// [`difference_column`] each, wherever the runs ran (the library, or a farm's worker).
pub fn difference_columns(
    scheme: JacobianScheme,
    h: f64,
    centre: &[f64],
    steps: &[(f64, f64)],
    residuals: &[Option<Vec<f64>>],
) -> Vec<Vec<f64>> {
    let per = scheme.offsets().len();
    assert_eq!(residuals.len(), steps.len() * per, "{scheme:?}: runs");
    steps
        .iter()
        .zip(residuals.chunks(per.max(1)))
        .map(|(&(up, down), r)| {
            let at: Vec<Option<&[f64]>> = r.iter().map(Option::as_deref).collect();
            difference_column(scheme, h, up, down, centre, &at)
        })
        .collect()
}

/// One column of a difference Jacobian, ∂r/∂ln p: from the residuals `at` the scheme's
/// offsets (in order), the centre's, the step `h` and the steps actually taken up and
/// down. A run that diverged (`None`, or NaN anywhere in it) counts as residuals of
/// [`DIVERGED_RESIDUAL`]; a residual vector of the wrong length panics (a caller's bug).
pub fn difference_column(
    scheme: JacobianScheme,
    h: f64,
    up: f64,
    down: f64,
    centre: &[f64],
    at: &[Option<&[f64]>],
) -> Vec<f64> {
    let m = centre.len();
    let offsets = scheme.offsets();
    assert_eq!(at.len(), offsets.len(), "{scheme:?}: runs per column");
    let diverged = vec![DIVERGED_RESIDUAL; m];
    let at: Vec<&[f64]> = at
        .iter()
        .map(|r| match r {
            Some(r) if !r.iter().any(|x| x.is_nan()) => *r,
            _ => &diverged,
        })
        .collect();
    assert!(
        at.iter().all(|r| r.len() == m),
        "{scheme:?}: residual count"
    );
    match scheme {
        JacobianScheme::Central => {
            let span = up + down;
            (0..m)
                .map(|row| {
                    if span > 0.0 {
                        (at[1][row] - at[0][row]) / span
                    } else {
                        0.0
                    }
                })
                .collect()
        }
        JacobianScheme::Stencil9 => (0..m)
            .map(|row| {
                // Values at offsets −4…4 (index 4 is the centre).
                let mut f = [0.0; 9];
                for (j, k) in offsets.iter().enumerate() {
                    f[(k + 4) as usize] = at[j][row];
                }
                f[4] = centre[row];
                smoothed_slope(&f, h)
            })
            .collect(),
        JacobianScheme::Exact | JacobianScheme::Orbit => unreachable!("no stencil"),
    }
}

/// Settings of an LM search.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LmConfig {
    pub jacobian: JacobianScheme,
    /// Stencil step h in log-parameter units (1e-3: 0.1%); unused by `exact`.
    pub step: f64,
    /// Jacobians at most (each is one LM iteration).
    pub max_iterations: usize,
    /// MINPACK's tolerances.
    pub ftol: f64,
    pub xtol: f64,
    pub gtol: f64,
    /// MINPACK's column scaling of the trust region. Off by default: with it, parameters the
    /// tracings hardly see take huge steps and drift to the bounds.
    pub scale_diag: bool,
    /// MINPACK's `factor`: the first trust region is this times the norm of the start
    /// (log-parameters). Small, so the first steps cannot throw parameters to the bounds.
    pub stepbound: f64,
}

impl Default for LmConfig {
    fn default() -> Self {
        Self {
            jacobian: JacobianScheme::Exact,
            step: 1e-3,
            max_iterations: 50,
            ftol: 1e-12,
            xtol: 1e-10,
            gtol: 1e-12,
            scale_diag: false,
            stepbound: 0.01,
        }
    }
}

impl LmConfig {
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        if !(self.step > 0.0 && self.step < 0.1) {
            return Err(("lm.step", "must be in (0, 0.1)".into()));
        }
        if !(self.stepbound > 0.0 && self.stepbound.is_finite()) {
            return Err(("lm.stepbound", "must be positive".into()));
        }
        if self.max_iterations == 0 {
            return Err(("lm.max_iterations", "must be at least 1".into()));
        }
        for (f, v) in [
            ("lm.ftol", self.ftol),
            ("lm.xtol", self.xtol),
            ("lm.gtol", self.gtol),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err((f, "must be a finite number ≥ 0".into()));
            }
        }
        Ok(())
    }
}

/// What an LM search ended with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LmOutcome {
    /// The best point seen.
    pub estimate: ParameterSet,
    /// Its sum of squared residuals.
    pub objective: f64,
    /// Forward runs.
    pub evaluations: usize,
    /// Jacobians computed.
    pub iterations: usize,
    /// Why MINPACK stopped.
    pub termination: String,
    /// Best objective after each Jacobian.
    pub trace: Vec<f64>,
}

/// Progress of an LM search: iteration, best objective so far.
pub type LmProgress<'a> = &'a (dyn Fn(usize, f64) + Sync);

/// Residual penalty for a diverged trial point (the normalised residuals of a real run are
/// of order 1 at worst).
const DIVERGED_RESIDUAL: f64 = 1e3;

/// MINPACK's patience: at most this many trial steps per variable (plus one).
const PATIENCE: usize = 100;

/// What an LM search needs evaluated next.
#[derive(Debug, Clone, PartialEq)]
pub enum LmAsk {
    /// The residual vectors at these points, in order (the start point or a trial step).
    Residuals(Vec<ParameterSet>),
    /// A difference Jacobian's runs, answered by its columns ([`StencilAsk::jacobian`]).
    Stencil(StencilAsk),
    /// The exact Jacobian (or, with `orbit`, the periodic orbit's) at `point` with respect
    /// to the logarithms of `free`.
    Jacobian {
        point: Box<ParameterSet>,
        free: Vec<usize>,
        orbit: bool,
    },
}

impl LmAsk {
    /// Forward runs the ask costs (a dual pass of [`CHUNK`] tangents counts as one).
    pub fn runs(&self) -> usize {
        match self {
            Self::Residuals(p) => p.len(),
            Self::Stencil(s) => s.columns.iter().map(|c| c.points.len()).sum(),
            Self::Jacobian { free, orbit, .. } => jacobian_runs(free.len(), *orbit),
        }
    }
}

/// Forward runs an exact Jacobian of `free` columns counts as: one per dual pass of the
/// whole run; the orbit's, two: its run to the last cycle, and its one-cycle passes (13 for
/// 72 columns, fewer cycles than one run steps).
pub fn jacobian_runs(free: usize, orbit: bool) -> usize {
    if orbit { 2 } else { free.div_ceil(CHUNK) }
}

/// The answer to an [`LmAsk`].
#[derive(Debug, Clone, PartialEq)]
pub enum LmAnswer {
    /// A residual vector per point asked; `None` for a run that diverged.
    Residuals(Vec<Option<Vec<f64>>>),
    /// The Jacobian (exact, the orbit's, or a stencil's); `None` when the run at the point
    /// of an exact one diverged.
    Jacobian(Option<Jacobian>),
}

/// A trial step asked and not yet told.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Trial {
    /// The trial variables, x − p projected onto the bounds (MINPACK's own iterate, held
    /// inside the box).
    x: DVector<f64>,
    pnorm: f64,
    predicted_reduction: f64,
    dir_der: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
enum Phase {
    /// The residuals at the start point.
    Start,
    /// A Jacobian at the current point.
    Jacobian,
    /// Trial steps on the factorised linear problem of the last Jacobian.
    Trial {
        lls: Box<Lls>,
        trial: Trial,
    },
    Done {
        termination: String,
    },
}

/// The state of one LM search (serialisable: it can be stored after any tell and resumed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lm {
    config: LmConfig,
    lo: Vec<f64>,
    hi: Vec<f64>,
    /// Free parameter indices: the LM variables are their log-values.
    free: Vec<usize>,
    /// Log-values of all 72 (the fixed ones stay as they are).
    base: Vec<f64>,
    /// Residuals per run.
    m: usize,
    /// The last point evaluated (all 72 log-values, clamped into the bounds) and its
    /// residuals: a Jacobian is taken there.
    u: Vec<f64>,
    r: DVector<f64>,
    evaluations: usize,
    iterations: usize,
    /// The best point seen (72 log-values) and its objective.
    best: Option<(Vec<f64>, f64)>,
    trace: Vec<f64>,
    // MINPACK's iterate.
    x: DVector<f64>,
    diag: DVector<f64>,
    delta: f64,
    lambda: f64,
    xnorm: f64,
    gnorm: f64,
    residuals_norm: f64,
    first_trust_region_iteration: bool,
    first_update: bool,
    /// Trial steps evaluated, the start point included (MINPACK's `nfev`).
    nfev: usize,
    phase: Phase,
}

/// Why MINPACK stops; the text of a result's `termination` (as the crate spells it).
fn reason(s: &str) -> String {
    s.to_string()
}

impl Lm {
    /// A search from `start` for an objective with `m` residuals per run.
    pub fn new(start: &ParameterSet, bounds: &Bounds, config: &LmConfig, m: usize) -> Self {
        let lo = bounds.log_lo();
        let hi = bounds.log_hi();
        let mut u0 = to_log(start);
        for i in 0..NUM_PARAMS {
            u0[i] = u0[i].clamp(lo[i], hi[i]);
        }
        let n = bounds.free.len();
        Self {
            config: *config,
            lo,
            hi,
            free: bounds.free.clone(),
            base: u0.clone(),
            m,
            x: DVector::from_iterator(n, bounds.free.iter().map(|&i| u0[i])),
            u: u0,
            r: DVector::zeros(0),
            evaluations: 0,
            iterations: 0,
            best: None,
            trace: Vec::new(),
            diag: DVector::from_element(n, 1.0),
            delta: 0.0,
            lambda: 0.0,
            xnorm: 0.0,
            gnorm: 0.0,
            residuals_norm: 0.0,
            first_trust_region_iteration: true,
            first_update: true,
            nfev: 1,
            phase: Phase::Start,
        }
    }

    /// All 72 log-values for variables `x` (inside the bounds; clamped all the same).
    fn full(&self, x: &DVector<f64>) -> Vec<f64> {
        let mut u = self.base.clone();
        for (j, &i) in self.free.iter().enumerate() {
            u[i] = x[j].clamp(self.lo[i], self.hi[i]);
        }
        u
    }

    fn point(&self, u: &[f64]) -> ParameterSet {
        from_log(u, &self.lo, &self.hi)
    }

    /// The stencil offsets of the difference schemes.
    fn offsets(&self) -> &'static [i32] {
        self.config.jacobian.offsets()
    }

    /// The runs of a difference Jacobian at the current point.
    fn stencil(&self) -> StencilAsk {
        let h = self.config.step;
        let u = &self.u;
        let columns = self
            .free
            .iter()
            .map(|&i| {
                let points = self
                    .offsets()
                    .iter()
                    .map(|&k| {
                        let mut v = u.clone();
                        v[i] += k as f64 * h;
                        self.point(&v)
                    })
                    .collect();
                StencilColumn {
                    points,
                    // The clamped step actually taken on each side (bounds can cut it).
                    up: (u[i] + h).min(self.hi[i]) - u[i],
                    down: u[i] - (u[i] - h).max(self.lo[i]),
                }
            })
            .collect();
        StencilAsk {
            scheme: self.config.jacobian,
            step: h,
            centre: self.r.as_slice().to_vec(),
            free: self.free.clone(),
            columns,
        }
    }

    /// What to evaluate next; `None` once the search has ended. Asking twice gives the
    /// same ask.
    pub fn ask(&self) -> Option<LmAsk> {
        match &self.phase {
            Phase::Start => Some(LmAsk::Residuals(vec![self.point(&self.full(&self.x))])),
            Phase::Jacobian if self.config.jacobian.is_dual() => Some(LmAsk::Jacobian {
                point: Box::new(self.point(&self.u)),
                free: self.free.clone(),
                orbit: self.config.jacobian == JacobianScheme::Orbit,
            }),
            Phase::Jacobian => Some(LmAsk::Stencil(self.stencil())),
            Phase::Trial { trial, .. } => {
                Some(LmAsk::Residuals(vec![self.point(&self.full(&trial.x))]))
            }
            Phase::Done { .. } => None,
        }
    }

    /// Takes the answer to the last ask.
    ///
    /// # Panics
    /// If the answer does not fit the ask (its kind, or the number of points): a caller's
    /// bug, not a property of the data.
    pub fn tell(&mut self, answer: LmAnswer) {
        let phase = std::mem::replace(&mut self.phase, Phase::Jacobian);
        match (phase, answer) {
            (Phase::Start, LmAnswer::Residuals(r)) => {
                let r = self.one_run(&self.x.clone(), r);
                self.start(r)
            }
            (Phase::Jacobian, answer) => self.tell_jacobian(answer),
            (Phase::Trial { lls, trial }, LmAnswer::Residuals(r)) => {
                let r = self.one_run(&trial.x, r);
                self.tell_trial(lls, trial, r)
            }
            (phase, answer) => panic!("LM: {answer:?} does not answer {phase:?}"),
        }
    }

    /// The residual vector of a one-point ask at variables `x`, the point's bookkeeping
    /// done (MINPACK's `set_params`: it becomes the current point, and the best if it is).
    fn one_run(&mut self, x: &DVector<f64>, r: Vec<Option<Vec<f64>>>) -> DVector<f64> {
        assert_eq!(r.len(), 1, "LM asked for one run");
        let u = self.full(x);
        let r = self.residual_vector(r.into_iter().next().expect("one run"));
        self.evaluations += 1;
        let f = sum_of_squares(r.as_slice());
        if self.best.as_ref().is_none_or(|b| f < b.1) {
            self.best = Some((u.clone(), f));
        }
        self.u = u;
        self.r = r.clone();
        r
    }

    fn residual_vector(&self, r: Option<Vec<f64>>) -> DVector<f64> {
        match r {
            Some(r) => DVector::from_vec(r),
            None => DVector::from_element(self.m, DIVERGED_RESIDUAL),
        }
    }

    fn finish(&mut self, termination: String) {
        self.phase = Phase::Done { termination };
    }

    /// The start point told: MINPACK's checks, then the first Jacobian.
    fn start(&mut self, r: DVector<f64>) {
        self.residuals_norm = enorm(&r);
        self.x = DVector::from_iterator(self.free.len(), self.free.iter().map(|&i| self.u[i]));
        if self.free.is_empty() {
            return self.finish(reason("NoParameters"));
        }
        if r.nrows() == 0 {
            return self.finish(reason("NoResiduals"));
        }
        if !self.residuals_norm.is_finite() {
            return self.finish(reason("Numerical(\"residuals norm\")"));
        }
        if self.residuals_norm <= f64::MIN_POSITIVE {
            return self.finish(reason("ResidualsZero"));
        }
        self.enter_jacobian();
    }

    /// Before each Jacobian: the trace, and the iteration budget.
    fn enter_jacobian(&mut self) {
        self.trace.push(self.best_objective());
        if self.iterations >= self.config.max_iterations {
            // ends the search with the best point seen
            return self.finish(reason("iteration budget"));
        }
        self.iterations += 1;
        self.phase = Phase::Jacobian;
    }

    fn tell_jacobian(&mut self, answer: LmAnswer) {
        let LmAnswer::Jacobian(j) = answer else {
            panic!("LM: {answer:?} does not answer a Jacobian");
        };
        let Some(j) = j else {
            // The exact Jacobian's run diverged at a point whose plain run did not.
            return self.finish(reason("iteration budget"));
        };
        self.evaluations += match self.config.jacobian {
            JacobianScheme::Exact => jacobian_runs(self.free.len(), false),
            JacobianScheme::Orbit => jacobian_runs(self.free.len(), true),
            JacobianScheme::Stencil9 | JacobianScheme::Central => {
                self.free.len() * self.offsets().len()
            }
        };
        if j.columns.len() != self.free.len()
            || j.columns.iter().any(|c| c.len() != self.m)
            || self.r.nrows() != self.m
        {
            return self.finish(reason("WrongDimensions(\"jacobian\")"));
        }
        let jac = DMatrix::from_fn(self.m, self.free.len(), |row, col| j.columns[col][row]);
        let mut lls = Box::new(Lls::new(jac, self.r.clone()));
        if let Err(t) = self.update_diag(&mut lls) {
            return self.finish(t);
        }
        self.trial(lls);
    }

    /// MINPACK's scaled gradient test and diagonal; the first trust region.
    fn update_diag(&mut self, lls: &mut Lls) -> Result<(), String> {
        self.gnorm = match lls.max_a_t_b_scaled(self.residuals_norm) {
            Some(g) => g,
            None => return Err(reason("Numerical(\"jacobian\")")),
        };
        if self.gnorm <= self.config.gtol {
            return Err(reason("Orthogonal"));
        }
        if self.first_update {
            self.xnorm = if self.config.scale_diag {
                for (d, norm) in self.diag.iter_mut().zip(lls.column_norms.iter()) {
                    *d = if *norm == 0.0 { 1.0 } else { *norm };
                }
                enorm(&self.diag.component_mul(&self.x))
            } else {
                enorm(&self.x)
            };
            if !self.xnorm.is_finite() {
                return Err(reason("Numerical(\"subproblem x\")"));
            }
            self.delta = if self.xnorm == 0.0 {
                self.config.stepbound
            } else {
                self.config.stepbound * self.xnorm
            };
            self.first_update = false;
        } else if self.config.scale_diag {
            for (d, norm) in self.diag.iter_mut().zip(lls.column_norms.iter()) {
                *d = f64::max(*norm, *d);
            }
        }
        Ok(())
    }

    /// The next trial step on `lls`: λ, the step, its predicted reduction.
    fn trial(&mut self, mut lls: Box<Lls>) {
        let step = lmpar(&mut lls, &self.diag, self.delta, self.lambda);
        self.lambda = step.lambda;
        let pnorm = step.dp_norm;
        if !pnorm.is_finite() {
            return self.finish(reason("Numerical(\"subproblem ||Dp||\")"));
        }
        let temp1 = (lls.a_x_norm(&step.step) / self.residuals_norm).powi(2);
        if !temp1.is_finite() {
            return self.finish(reason("Numerical(\"trust-region reduction\")"));
        }
        let temp2 = ((self.lambda.sqrt() * pnorm) / self.residuals_norm).powi(2);
        if !temp2.is_finite() {
            return self.finish(reason("Numerical(\"trust-region reduction\")"));
        }
        let mut predicted_reduction = temp1 + temp2 / 0.5;
        let mut dir_der = -(temp1 + temp2);
        let mut pnorm = pnorm;
        let mut x = self.x.clone();
        x.axpy(-1.0, &step.step, 1.0);
        // Projected onto the bounds (a projected LM step): an iterate beyond a bound would
        // see its residuals flat along that parameter (the runs clamp it), so no step back
        // could be predicted right and the search would stall there.
        let mut projected = false;
        for (j, &i) in self.free.iter().enumerate() {
            let c = x[j].clamp(self.lo[i], self.hi[i]);
            if c != x[j] {
                x[j] = c;
                projected = true;
            }
        }
        if projected {
            // The linear model's reduction along the step actually taken, p = x − x⁺:
            // 1 − ‖r − J·p‖²/‖r‖² = (2·rᵀJp − ‖Jp‖²)/‖r‖².
            let p = &self.x - &x;
            let (jp, rjp) = lls.a_x_norm_and_dot(&p);
            let r2 = self.residuals_norm * self.residuals_norm;
            predicted_reduction = (2.0 * rjp - jp * jp) / r2;
            dir_der = -rjp / r2;
            pnorm = enorm(&self.diag.component_mul(&p));
        }
        if self.first_trust_region_iteration && pnorm < self.delta {
            self.delta = pnorm;
        }
        self.first_trust_region_iteration = false;
        self.phase = Phase::Trial {
            lls,
            trial: Trial {
                x,
                pnorm,
                predicted_reduction,
                dir_der,
            },
        };
    }

    /// A trial step told: accept or reject it, adapt the trust region, test convergence.
    fn tell_trial(&mut self, lls: Box<Lls>, trial: Trial, r: DVector<f64>) {
        const P1: f64 = 0.1;
        const P0001: f64 = 1.0e-4;
        let Trial {
            x,
            pnorm,
            predicted_reduction,
            dir_der,
        } = trial;
        self.nfev += 1;
        if r.nrows() != self.m {
            return self.finish(reason("WrongDimensions(\"residuals\")"));
        }
        let new_residuals_norm = enorm(&r);
        let actual_reduction = if new_residuals_norm * P1 < self.residuals_norm {
            1.0 - (new_residuals_norm / self.residuals_norm).powi(2)
        } else {
            -1.0
        };
        let ratio = if predicted_reduction == 0.0 {
            0.0
        } else {
            actual_reduction / predicted_reduction
        };
        let half = 0.5;
        if ratio <= 0.25 {
            let mut temp = if !actual_reduction.is_sign_negative() {
                half
            } else {
                half * dir_der / (dir_der + half * actual_reduction)
            };
            if new_residuals_norm * P1 >= self.residuals_norm || temp < P1 {
                temp = P1;
            }
            self.delta = temp * f64::min(self.delta, pnorm * 10.0);
            self.lambda /= temp;
        } else if self.lambda == 0.0 || ratio >= 0.75 {
            self.delta = pnorm / 0.5;
            self.lambda *= half;
        }
        let good = ratio >= P0001;
        if good {
            self.x = x;
            self.xnorm = if self.config.scale_diag {
                enorm(&self.diag.component_mul(&self.x))
            } else {
                enorm(&self.x)
            };
            if !self.xnorm.is_finite() {
                return self.finish(reason("Numerical(\"new x\")"));
            }
            self.residuals_norm = new_residuals_norm;
        }
        // Convergence, then termination tests. (MINPACK evaluates the iterate again when
        // it stops on a rejected step; its residuals are known, so that run is skipped.)
        if self.residuals_norm <= f64::MIN_POSITIVE {
            return self.finish(reason("ResidualsZero"));
        }
        let ftol = actual_reduction.abs() <= self.config.ftol
            && predicted_reduction <= self.config.ftol
            && ratio * 0.5 <= 1.0;
        let xtol = self.delta <= self.config.xtol * self.xnorm;
        if ftol || xtol {
            return self.finish(format!("Converged {{ ftol: {ftol}, xtol: {xtol} }}"));
        }
        if self.nfev >= PATIENCE * (self.free.len() + 1) {
            return self.finish(reason("LostPatience"));
        }
        if actual_reduction.abs() <= EPSMCH && predicted_reduction <= EPSMCH && ratio * 0.5 <= 1.0 {
            return self.finish(reason("NoImprovementPossible(\"ftol\")"));
        }
        if self.delta <= EPSMCH * self.xnorm {
            return self.finish(reason("NoImprovementPossible(\"xtol\")"));
        }
        if self.gnorm <= EPSMCH {
            return self.finish(reason("NoImprovementPossible(\"gtol\")"));
        }
        if good {
            self.enter_jacobian();
        } else {
            self.trial(lls);
        }
    }

    /// The best objective so far (+∞ before the first run).
    pub fn best_objective(&self) -> f64 {
        self.best.as_ref().map_or(f64::INFINITY, |b| b.1)
    }

    /// Jacobians so far (the one asked included).
    pub fn iterations(&self) -> usize {
        self.iterations
    }

    /// Forward runs so far.
    pub fn evaluations(&self) -> usize {
        self.evaluations
    }

    /// Best objective before each Jacobian.
    pub fn trace(&self) -> &[f64] {
        &self.trace
    }

    pub fn config(&self) -> &LmConfig {
        &self.config
    }

    /// The current damping λ (0 before the first trial step).
    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    pub fn is_done(&self) -> bool {
        matches!(self.phase, Phase::Done { .. })
    }

    /// The best point seen, however far the search got.
    pub fn outcome(&self) -> LmOutcome {
        let (u, f) = self
            .best
            .clone()
            .unwrap_or_else(|| (self.base.clone(), f64::INFINITY));
        let termination = match &self.phase {
            Phase::Done { termination } => termination.clone(),
            _ => "stopped".to_string(),
        };
        let mut trace = self.trace.clone();
        if trace.last() != Some(&f) {
            trace.push(f);
        }
        LmOutcome {
            estimate: self.point(&u),
            objective: f,
            evaluations: self.evaluations,
            iterations: self.iterations,
            termination,
            trace,
        }
    }
}

/// The slope of nine equally spaced values f(−4h)…f(4h): Gaussian smoothing (¼, ½, ¼) at
/// the seven inner points, then the least-squares slope through them. Exact for lines.
pub fn smoothed_slope(f: &[f64; 9], h: f64) -> f64 {
    let mut num = 0.0;
    for k in -3i32..=3 {
        let c = (k + 4) as usize;
        let s = 0.25 * f[c - 1] + 0.5 * f[c] + 0.25 * f[c + 1];
        num += k as f64 * s;
    }
    num / (28.0 * h) // Σ k² over −3…3 = 28
}

/// Answers an ask on `evaluator`.
pub fn answer(evaluator: &dyn Evaluator, ask: &LmAsk) -> LmAnswer {
    match ask {
        LmAsk::Residuals(points) => LmAnswer::Residuals(evaluator.residuals(points)),
        LmAsk::Stencil(s) => {
            LmAnswer::Jacobian(Some(s.jacobian(&evaluator.residuals(&s.points()))))
        }
        LmAsk::Jacobian { point, free, orbit } => LmAnswer::Jacobian(if *orbit {
            evaluator.orbit_jacobian(point, free)
        } else {
            evaluator.jacobian(point, free)
        }),
    }
}

/// Minimises the evaluator's objective from `start` by LM, every ask on `evaluator`.
pub fn fit(
    evaluator: &dyn Evaluator,
    start: &ParameterSet,
    bounds: &Bounds,
    config: &LmConfig,
    progress: LmProgress<'_>,
    cancel: Option<&std::sync::atomic::AtomicBool>,
) -> LmOutcome {
    let m = evaluator.objective().residual_count();
    let mut lm = Lm::new(start, bounds, config, m);
    let mut reported = 0;
    while let Some(ask) = lm.ask() {
        if cancel.is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed)) {
            break;
        }
        lm.tell(answer(evaluator, &ask));
        if lm.trace().len() > reported {
            reported = lm.trace().len();
            progress(reported - 1, lm.best_objective());
        }
    }
    lm.outcome()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::evaluator::LocalEvaluator;
    use crate::job::{Job, JobSpec};

    #[test]
    fn a_scheme_is_named_as_the_job_file_spells_it() {
        use JacobianScheme::*;
        for s in [Stencil9, Exact, Orbit, Central] {
            assert_eq!(serde_json::to_value(s).unwrap(), s.name());
        }
    }

    #[test]
    fn smoothed_slope_is_exact_for_lines_and_smooths_noise() {
        let f: [f64; 9] = std::array::from_fn(|k| 2.0 + 3.0 * (k as f64 - 4.0) * 0.1);
        assert!((smoothed_slope(&f, 0.1) - 3.0).abs() < 1e-12);
        // A quadratic adds no slope (symmetric weights).
        let q: [f64; 9] = std::array::from_fn(|k| ((k as f64 - 4.0) * 0.1).powi(2));
        assert!(smoothed_slope(&q, 0.1).abs() < 1e-12);
    }

    /// A case-B job with a few free parameters; its guesses start 30–40 % off. It runs on the
    /// paper's scheme: these tests are of LM's own steps, and were measured on it (the periodic solver's fits are tested in tests/steady.rs and
    /// tests/orbit.rs).
    fn job(free: &[&str], scheme: JacobianScheme, iterations: usize) -> Job {
        let mut s = JobSpec {
            case: Some("B".into()),
            method: "psi+lm".into(),
            guesses: 2,
            seed: 5,
            free: Some(free.iter().map(|s| s.to_string()).collect()),
            solver: "paper".into(),
            ..JobSpec::default()
        };
        s.lm.jacobian = scheme;
        s.lm.max_iterations = iterations;
        s.resolve().unwrap()
    }

    fn assert_same(a: &LmOutcome, b: &LmOutcome) {
        assert_eq!(a.estimate, b.estimate);
        assert_eq!(a.objective.to_bits(), b.objective.to_bits());
        assert_eq!(a.iterations, b.iterations);
        assert_eq!(a.trace, b.trace);
        assert_eq!(a.termination, b.termination);
    }

    #[test]
    fn the_machine_takes_the_crates_steps_bit_for_bit() {
        // No step of these searches reaches a bound, where the machine projects and the
        // crate does not.
        let cases = [
            (JacobianScheme::Stencil9, false, 12),
            (JacobianScheme::Central, true, 12),
            (JacobianScheme::Exact, false, 40),
        ];
        for (scheme, scale_diag, iterations) in cases {
            let job = job(&["R_PLAC", "C_PLAC", "R_DV", "E_sysL"], scheme, iterations);
            let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
            let config = LmConfig {
                scale_diag,
                ..job.lm
            };
            for start in &job.starts {
                let ours = fit(&ev, start, &job.bounds, &config, &|_, _| {}, None);
                let crate_ =
                    reference::fit_with_crate(&ev, start, &job.bounds, &config, &|_, _| {}, None);
                assert_same(&ours, &crate_);
                // The crate runs the iterate once more when it stops on a rejected step.
                assert!(
                    crate_.evaluations - ours.evaluations <= 1,
                    "{scheme:?}: {} vs {} runs",
                    ours.evaluations,
                    crate_.evaluations
                );
                assert!(ours.iterations >= 3, "{scheme:?}: {}", ours.termination);
                assert!(ours.objective < 0.5 * ours.trace[0], "{scheme:?}");
            }
        }
    }

    #[test]
    fn a_search_stored_and_resumed_after_every_tell_is_the_same_search() {
        let job = job(&["R_PLAC", "C_BR", "E_sysL"], JacobianScheme::Central, 10);
        let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
        let start = &job.starts[1];
        let whole = fit(&ev, start, &job.bounds, &job.lm, &|_, _| {}, None);
        let m = job.objective.residual_count();
        let mut lm = Lm::new(start, &job.bounds, &job.lm, m);
        let mut tells = 0;
        while let Some(ask) = lm.ask() {
            let json = serde_json::to_string(&lm).unwrap();
            lm = serde_json::from_str(&json).unwrap();
            assert_eq!(
                lm.ask().as_ref(),
                Some(&ask),
                "asking again gives the same ask"
            );
            lm.tell(answer(&ev, &ask));
            tells += 1;
        }
        assert!(tells > 10, "{tells}");
        assert!(lm.is_done());
        assert_same(&lm.outcome(), &whole);
        assert_eq!(lm.outcome().evaluations, whole.evaluations);
    }

    #[test]
    fn a_search_against_a_bound_stays_on_it_and_ends_at_the_truth_there() {
        // The truth of R_PLAC on the upper bound, the start 30–40 % below: the steps towards
        // it overshoot the bound, and are projected back onto it.
        let mut job = job(&["R_PLAC", "C_PLAC"], JacobianScheme::Exact, 30);
        let i = crate::model::params::index_of("R_PLAC").unwrap();
        let truth = ParameterSet::reference().get(i);
        job.bounds.hi[i] = truth;
        let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
        let m = job.objective.residual_count();
        for start in &job.starts {
            let mut lm = Lm::new(start, &job.bounds, &job.lm, m);
            let (lo, hi) = (lm.lo.clone(), lm.hi.clone());
            let ji = lm.free.iter().position(|&k| k == i).unwrap();
            let mut on_bound = 0;
            while let Some(ask) = lm.ask() {
                lm.tell(answer(&ev, &ask));
                for (j, &k) in lm.free.iter().enumerate() {
                    assert!(lo[k] <= lm.x[j] && lm.x[j] <= hi[k], "x[{j}] = {}", lm.x[j]);
                }
                if let Phase::Trial { trial, .. } = &lm.phase {
                    assert!(trial.x[ji] <= hi[i], "a trial beyond the bound");
                    on_bound += usize::from(trial.x[ji] == hi[i]);
                }
            }
            let out = lm.outcome();
            assert!(
                on_bound > 0,
                "no step reached the bound: {}",
                out.termination
            );
            assert_eq!(out.estimate.get(i), truth, "{}", out.termination);
            let c = crate::model::params::index_of("C_PLAC").unwrap();
            let c_truth = ParameterSet::reference().get(c);
            assert!(
                (out.estimate.get(c) / c_truth - 1.0).abs() < 1e-4,
                "C_PLAC {} ({})",
                out.estimate.get(c),
                out.termination
            );
        }
    }

    #[test]
    fn a_diverged_trial_is_a_rejected_step_not_a_crash() {
        // Trial points whose runs diverge (every answer after the start says so).
        let job = job(&["R_PLAC", "C_PLAC"], JacobianScheme::Central, 5);
        let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 1);
        let m = job.objective.residual_count();
        let mut lm = Lm::new(&job.starts[0], &job.bounds, &job.lm, m);
        let first = answer(&ev, &lm.ask().unwrap());
        lm.tell(first);
        let f0 = lm.best_objective();
        // One Jacobian, then every trial diverges.
        let jac = answer(&ev, &lm.ask().unwrap());
        lm.tell(jac);
        let mut trials = 0;
        while let Some(LmAsk::Residuals(p)) = lm.ask() {
            lm.tell(LmAnswer::Residuals(vec![None; p.len()]));
            trials += 1;
            assert!(trials < 1000);
        }
        let out = lm.outcome();
        assert!(trials > 1, "{}", out.termination);
        assert_eq!(out.objective, f0, "the start stays the best point");
        assert_eq!(out.estimate, from_log(&lm.base, &lm.lo, &lm.hi));
    }
}
