//! The numerical error of the model's answer at the estimate (docs/MODEL.md, "Solvers"):
//! the observed tracings at the job's step against half of it, and under the periodic
//! solver against a tolerance 100 times tighter, in % of each tracing's range and in units
//! of its noise σ. report.md and results.json (`numerics`) state it; a warning names a
//! tracing whose numerical error is not small against its noise.

use serde::Serialize;

use crate::model::{Periodic, SimConfig, Simulator, Solver};
use crate::{ParameterSet, TRACING_NAMES, Tracings};

/// A numerical error larger than this many σ of a tracing's noise is warned about: it is
/// no longer small against what the data can tell.
pub const WARN_SIGMAS: f64 = 0.3;
/// Without a noise model, an error larger than this many % of a tracing's range is.
pub const WARN_PCT: f64 = 1.0;
/// The tighter tolerance is the job's divided by this.
const TIGHTER: f64 = 100.0;

/// How far one observed tracing moves when the numerics are refined.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TracingError {
    pub tracing: &'static str,
    /// max |difference| over the cycle, % of the tracing's range over it.
    pub pct_of_range: f64,
    /// max |difference| over the noise sd of the tracing (σ × its largest |value|); `None`
    /// without a noise model.
    pub over_sigma: Option<f64>,
}

/// One refinement: its settings and the observed tracings' changes, worst first.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Refinement {
    /// What was refined: `half step` or `tighter tolerance`.
    pub what: &'static str,
    pub dt: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tolerance: Option<f64>,
    /// Under the periodic solver, the cycles the refined run took.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cycles_to_orbit: Option<u32>,
    pub tracings: Vec<TracingError>,
}

impl Refinement {
    /// The worst tracing (the first).
    pub fn worst(&self) -> Option<&TracingError> {
        self.tracings.first()
    }
}

/// The numerical error at an estimate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Numerics {
    pub solver: &'static str,
    pub integrator: &'static str,
    pub dt: f64,
    pub steps_per_cycle: usize,
    /// Under the periodic solver, the cycles the run at the estimate took.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cycles_to_orbit: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tolerance: Option<f64>,
    pub refinements: Vec<Refinement>,
}

/// The same scheme at half the step, over the same period (a heart rate is restated as the
/// period's whole steps, so the refined run has exactly twice as many).
fn half_step(sim: &SimConfig, steps: usize) -> SimConfig {
    SimConfig {
        dt: sim.dt / 2.0,
        heart_rate: sim.heart_rate.map(|_| 60.0 / (steps as f64 * sim.dt)),
        ..*sim
    }
}

/// Each observed tracing's largest change from `a` to `b` (`b` has `every` samples to each
/// of `a`'s), worst first.
fn changes(
    a: &Tracings,
    b: &Tracings,
    every: usize,
    observed: &[usize],
    sigma: &dyn Fn(usize) -> Option<f64>,
) -> Vec<TracingError> {
    let mut out: Vec<TracingError> = observed
        .iter()
        .map(|&i| {
            let (sa, sb) = (a.series(i), b.series(i));
            let (mut lo, mut hi, mut big, mut worst) =
                (f64::INFINITY, f64::NEG_INFINITY, 0.0f64, 0.0f64);
            for (k, &v) in sa.iter().enumerate() {
                lo = lo.min(v);
                hi = hi.max(v);
                big = big.max(v.abs());
                worst = worst.max((v - sb[k * every]).abs());
            }
            let range = (hi - lo).max(1e-12);
            TracingError {
                tracing: TRACING_NAMES[i],
                pct_of_range: 100.0 * worst / range,
                over_sigma: sigma(i).map(|s| worst / (s * big).max(1e-300)),
            }
        })
        .collect();
    out.sort_by(|x, y| {
        let key = |t: &TracingError| t.over_sigma.unwrap_or(t.pct_of_range);
        key(y).total_cmp(&key(x))
    });
    out
}

/// Three decimals, or two significant digits below 0.001.
fn small(v: f64) -> String {
    if v >= 1e-3 || v == 0.0 {
        format!("{v:.3}")
    } else {
        format!("{v:.1e}")
    }
}

/// The numerical error of `sim`'s answer at `estimate` on the tracings `observed`, each
/// with its relative noise sd `sigma(i)`; `None` when a run fails (the report says so).
pub fn at_estimate(
    sim: &SimConfig,
    estimate: &ParameterSet,
    observed: &[usize],
    sigma: &dyn Fn(usize) -> Option<f64>,
) -> Option<Numerics> {
    let steps = sim.steps_per_cycle().ok()?;
    let base = Simulator::new(*sim).ok()?.run(estimate).ok()?;
    let mut refinements = Vec::new();
    let fine = half_step(sim, steps);
    let t = Simulator::new(fine).ok()?.run(estimate).ok()?;
    if t.samples != 2 * base.samples {
        return None;
    }
    refinements.push(Refinement {
        what: "half step",
        dt: fine.dt,
        tolerance: sim.solver.periodic().map(|p| p.tolerance),
        cycles_to_orbit: t.cycles_to_orbit,
        tracings: changes(&base, &t, 2, observed, sigma),
    });
    if let Some(p) = sim.solver.periodic() {
        let tighter = SimConfig {
            solver: Solver::Periodic(Periodic {
                tolerance: p.tolerance / TIGHTER,
                // The tighter search needs a few more cycles than the job's cap may allow.
                max_cycles: p.max_cycles.saturating_mul(2),
            }),
            ..*sim
        };
        let t = Simulator::new(tighter).ok()?.run(estimate).ok()?;
        refinements.push(Refinement {
            what: "tighter tolerance",
            dt: sim.dt,
            tolerance: Some(p.tolerance / TIGHTER),
            cycles_to_orbit: t.cycles_to_orbit,
            tracings: changes(&base, &t, 1, observed, sigma),
        });
    }
    Some(Numerics {
        solver: sim.solver.name(),
        integrator: sim.integrator.name(),
        dt: sim.dt,
        steps_per_cycle: steps,
        cycles_to_orbit: base.cycles_to_orbit,
        tolerance: sim.solver.periodic().map(|p| p.tolerance),
        refinements,
    })
}

impl Numerics {
    /// The warnings it calls for: a refinement that moves a tracing by more than
    /// [`WARN_SIGMAS`] σ (or [`WARN_PCT`] % of its range without a noise model).
    pub fn warnings(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        for r in &self.refinements {
            let Some(w) = r.worst() else { continue };
            let (big, size) = match w.over_sigma {
                Some(s) => (s > WARN_SIGMAS, format!("{s:.2} σ of its noise")),
                None => (
                    w.pct_of_range > WARN_PCT,
                    format!("{:.2}% of its range", w.pct_of_range),
                ),
            };
            if big {
                let fix = match (r.what, self.solver) {
                    ("half step", "paper") => {
                        "`solver = \"periodic\"` (the periodic orbit at a converged step) or a smaller `dt`"
                    }
                    ("half step", _) => "a smaller `dt`",
                    _ => "a smaller `periodic.tolerance`",
                };
                out.push((
                    w.tracing,
                    format!(
                        "the model's numerical error is not small at the estimate: with the {} \
                         {} moves by {size}; refit with {fix}",
                        r.what, w.tracing
                    ),
                ));
            }
        }
        out
    }

    /// report.md's section.
    pub fn section(&self) -> String {
        let mut md = String::from("## Numerical error at the estimate\n\n");
        md.push_str(&format!(
            "Solver `{}` ({} at Δt = {:e} s, {} steps per cycle{}). How far the observed \
             tracings move at the best estimate when the numerics are refined (the worst three; \
             every tracing in results.json, `numerics`):\n\n",
            self.solver,
            self.integrator,
            self.dt,
            self.steps_per_cycle,
            match (self.cycles_to_orbit, self.tolerance) {
                (Some(c), Some(t)) => format!(", orbit to {t:e} in {c} cycles"),
                _ => String::new(),
            }
        ));
        md.push_str("| refinement | tracing | max change, % of range | max change / σ |\n");
        md.push_str("|---|---|---:|---:|\n");
        for r in &self.refinements {
            let label = match (r.what, r.tolerance, r.cycles_to_orbit) {
                ("half step", _, _) => format!("half step (Δt = {:e} s)", r.dt),
                (_, Some(t), Some(c)) => format!("tolerance {t:e} ({c} cycles)"),
                (w, _, _) => w.to_string(),
            };
            for t in r.tracings.iter().take(3) {
                md.push_str(&format!(
                    "| {label} | {} | {} | {} |\n",
                    t.tracing,
                    small(t.pct_of_range),
                    t.over_sigma.map_or("–".into(), small)
                ));
            }
        }
        md.push('\n');
        md
    }
}
