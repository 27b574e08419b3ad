//! The exact Jacobian of an objective's residuals with respect to the log-parameters, by
//! forward-mode dual numbers through the model kernel (see [`crate::model::dual`]), and the
//! cheaper Jacobian of the periodic orbit.
//!
//! [`jacobian_on`] differentiates the whole run: a pass carries the tangents of [`CHUNK`]
//! parameters through every cycle; 72 free parameters take ⌈72/CHUNK⌉ passes, spread over
//! threads. The derivative is that of the discrete scheme the residuals come from, not of
//! the ODE it approximates, so it is what LM's linear model needs.
//!
//! [`orbit_jacobian_on`] differentiates the periodic orbit the run tends to, by shooting: a
//! plain run to the start of the last cycle (state `x_s`), then one-cycle dual passes from
//! `x_s` that carry, [`CHUNK`] at a time, the tangents of the 29 start-state components
//! (the monodromy matrix `M = ∂x_end/∂x_s` and `∂r/∂x_s`) and of the free parameters with
//! `x_s` held fixed (`G = ∂x_end/∂p`, `∂r/∂p`). The start state's sensitivity on the orbit
//! solves `(I − M) s = G`, bordered by the conservation of blood volume (the loop is closed,
//! so `M` has the eigenvalue 1), and `dr/dp = ∂r/∂p + ∂r/∂x_s · s`. It differs from the
//! run's derivative by the sensitivity of what is left of the start's transient, which after
//! 20 cycles is not small (docs/MODEL.md, "Exact Jacobians": the cycle map's second
//! eigenvalue is ≈ 0.86, and 0.86¹⁹ ≈ 6%).
//!
//! Either way the residuals are bit for bit those of a plain run, and the result does not
//! depend on the threads, the kernel or which other columns are asked for.

use nalgebra::{DMatrix, DVector};

use crate::fit::objective::Objective;
use crate::model::tracings::{NUM_STATES, tr};
use crate::model::{COMPARTMENTS, ConfigOrDiverged, DualTrace, Seed, State, initial_state};
use crate::{Diverged, ParameterSet, Record, SimConfig, Simulator};

/// Residuals and the columns of a chunk of parameters.
type Columns = (Vec<f64>, Vec<Vec<f64>>);

/// Tangents per dual pass (the orbit's passes and [`dual_jacobian_on`]).
pub const CHUNK: usize = crate::model::CHUNK_DUAL;

/// Residuals at a point (the data's, then the prior's) and their derivatives with respect to
/// the logarithms of the free parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Jacobian {
    pub residuals: Vec<f64>,
    /// The free parameter of each column (indices into the 72).
    pub free: Vec<usize>,
    /// `columns[j][row]` = ∂ residual_row / ∂ ln p_free[j].
    pub columns: Vec<Vec<f64>>,
}

/// The exact Jacobian of `objective`'s residuals at `point` with respect to the logarithms
/// of the parameters `free`, on `threads` threads ([`jacobian_on`]). The result does not
/// depend on the number of threads or on the kernel.
pub fn exact_jacobian(
    objective: &Objective,
    config: &SimConfig,
    point: &ParameterSet,
    free: &[usize],
    threads: usize,
) -> Result<Jacobian, ConfigOrDiverged> {
    let sim = last_cycle_simulator(config)?;
    Ok(jacobian_on(objective, &sim, point, free, threads)?)
}

/// [`orbit_jacobian_on`] with the settings `config`.
pub fn orbit_jacobian(
    objective: &Objective,
    config: &SimConfig,
    point: &ParameterSet,
    free: &[usize],
    threads: usize,
) -> Result<Jacobian, ConfigOrDiverged> {
    let sim = last_cycle_simulator(config)?;
    Ok(orbit_jacobian_on(objective, &sim, point, free, threads)?)
}

fn last_cycle_simulator(config: &SimConfig) -> Result<Simulator, crate::ConfigError> {
    Simulator::new(SimConfig {
        record: Record::LastCycle,
        ..*config
    })
}

/// `f` of every item, on up to `threads` threads, in the items' order.
fn map_threads<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: &(dyn Fn(&T) -> R + Sync),
) -> Vec<R> {
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(f).collect();
    }
    let per = items.len().div_ceil(threads);
    std::thread::scope(|s| {
        let handles: Vec<_> = items
            .chunks(per)
            .map(|share| s.spawn(move || share.iter().map(f).collect::<Vec<_>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("a dual pass never panics"))
            .collect()
    })
}

/// The residuals alone, for a Jacobian of no column.
fn no_columns(
    objective: &Objective,
    sim: &Simulator,
    point: &ParameterSet,
) -> Result<Jacobian, Diverged> {
    let r = sim.run(point)?;
    Ok(Jacobian {
        residuals: objective.residuals_at(point, &r),
        free: Vec::new(),
        columns: Vec::new(),
    })
}

/// Appends the prior's rows, (ln p − μ)/s after the data's, to the residuals and to the
/// columns of `free`: ∂/∂ln p_j is 1/s_j on p_j's own row.
fn append_prior(
    objective: &Objective,
    point: &ParameterSet,
    free: &[usize],
    r: &mut Vec<f64>,
    columns: &mut [Vec<f64>],
) {
    if let Some(prior) = &objective.prior {
        prior.append_residuals(point, r);
        for (col, &j) in columns.iter_mut().zip(free) {
            col.extend(
                prior
                    .free
                    .iter()
                    .map(|&i| if i == j { 1.0 / prior.sd[i] } else { 0.0 }),
            );
        }
    }
}

/// One one-cycle pass from `x_s`: the data residuals, their tangent along each seed, and the
/// end state's tangent along each seed.
type CyclePass = (Vec<f64>, Vec<Vec<f64>>, Vec<State>);

fn cycle_pass(
    objective: &Objective,
    sim: &Simulator,
    point: &ParameterSet,
    x_s: &State,
    seeds: &[Seed],
    tracings: &[usize],
) -> Result<CyclePass, Diverged> {
    let (trace, end): (DualTrace<CHUNK>, _) = sim.last_cycle_dual(point, seeds, x_s, tracings)?;
    let (r, dr) = objective.residuals_with_tangents(&trace);
    let columns = (0..seeds.len())
        .map(|s| dr.iter().map(|d| d[s]).collect())
        .collect();
    let ends = (0..seeds.len())
        .map(|s| std::array::from_fn(|i| end[i].t[s]))
        .collect();
    Ok((r, columns, ends))
}

/// The Jacobian of the periodic orbit's residuals at `point` with respect to the logarithms
/// of the parameters `free`, by shooting on the last cycle (see the module's text):
/// ⌈(29 + free)/[`CHUNK`]⌉ one-cycle dual passes after a plain run to the last cycle's start,
/// spread over `threads` threads. The result does not depend on the number of threads, on
/// the kernel, or on which other columns are asked for. A run of one cycle has no
/// transient to differentiate through: its start is the fixed initial state.
pub fn orbit_jacobian_on(
    objective: &Objective,
    sim: &Simulator,
    point: &ParameterSet,
    free: &[usize],
    threads: usize,
) -> Result<Jacobian, Diverged> {
    if free.is_empty() {
        return no_columns(objective, sim, point);
    }
    let cycles = sim.config().cycles as usize;
    let periodic = sim.config().solver.periodic().is_some();
    let x0 = initial_state();
    let (x_s, states) = if cycles > 1 || periodic {
        (sim.state_before_last_cycle(point)?, NUM_STATES)
    } else {
        (x0, 0)
    };
    let seeds: Vec<Seed> = (0..states)
        .map(Seed::State)
        .chain(free.iter().map(|&i| Seed::Param(i, point.get(i))))
        .collect();
    let tracings = objective.tracings();
    let passes: Vec<&[Seed]> = seeds.chunks(CHUNK).collect();
    let results = map_threads(&passes, threads, &|chunk: &&[Seed]| {
        cycle_pass(objective, sim, point, &x_s, chunk, &tracings)
    });
    let mut residuals = Vec::new();
    let mut dr: Vec<Vec<f64>> = Vec::with_capacity(seeds.len());
    let mut ends: Vec<State> = Vec::with_capacity(seeds.len());
    for res in results {
        let (r, d, e) = res?;
        residuals = r;
        dr.extend(d);
        ends.extend(e);
    }
    let mut columns = dr.split_off(states);
    if states > 0 {
        let (m, g) = ends.split_at(states);
        let Some(sens) = orbit_sensitivities(point, &x0, &x_s, m, g, free) else {
            // The bordered system is singular (never seen): under the paper's scheme, the
            // whole run's derivative; the periodic solver's answer then has none.
            if periodic {
                return Err(singular_orbit(sim));
            }
            return jacobian_on(objective, sim, point, free, threads);
        };
        // dr/dp_j = ∂r/∂p_j + Σ_k ∂r/∂x_k · s_jk, k in order.
        for (col, s) in columns.iter_mut().zip(&sens) {
            for (drx, &a) in dr.iter().zip(s) {
                for (c, &d) in col.iter_mut().zip(drx) {
                    *c += d * a;
                }
            }
        }
    }
    append_prior(objective, point, free, &mut residuals, &mut columns);
    Ok(Jacobian {
        residuals,
        free: free.to_vec(),
        columns,
    })
}

/// The periodic orbit whose monodromy leaves `I − M` singular beyond the volume's direction
/// (never seen): reported as an orbit not found.
fn singular_orbit(sim: &Simulator) -> Diverged {
    let p = sim.config().solver.periodic().copied().unwrap_or_default();
    Diverged {
        step: 0,
        time: 0.0,
        variable: "the orbit's monodromy",
        value: f64::INFINITY,
        no_orbit: Some(crate::model::NoOrbit {
            cycles: 0,
            tolerance: p.tolerance,
        }),
    }
}

/// The sensitivities `s_j = dx_s/d ln p_j` of the last cycle's start state on the periodic
/// orbit, from the one-cycle map's Jacobian columns `m[k] = ∂x_end/∂x_s,k` and
/// `g[j] = ∂x_end/∂ln p_j`. The orbit condition `(I − M) s = G` is singular: the volume
/// `V(p, x) = c·x` (c = the compliances on the vascular pressures, 1 on the heart's
/// volumes) is conserved by every step, so `cᵀ M = cᵀ`. The run fixes the volume at the
/// initial state's, `c·x_s = V(p, x0)`, so `cᵀ s_j = ∂/∂ln p_j (V(p, x0) − V(p, x_s))|x
/// = C_j·(x0 − x_s)` on C_j's compartment, 0 for any other parameter. The bordered system
/// `(I − M + c cᵀ/cᵀc) s = G + c (b − cᵀG)/cᵀc` has that solution: its rank-one term
/// lifts the null direction and imposes the volume, while the projection of `G` drops what
/// the transient leaves of `cᵀG` (zero on an exactly periodic orbit). Solved by LU with
/// partial pivoting, one right-hand side at a time, in a fixed order of operations.
fn orbit_sensitivities(
    point: &ParameterSet,
    x0: &State,
    x_s: &State,
    m: &[State],
    g: &[State],
    free: &[usize],
) -> Option<Vec<State>> {
    let mut c = [0.0; NUM_STATES];
    for &(s, ci) in &COMPARTMENTS {
        c[s] = point.get(ci);
    }
    for s in [tr::V_LV, tr::V_LA, tr::V_RV, tr::V_RA] {
        c[s] = 1.0;
    }
    let dot = |a: &State, b: &State| -> f64 {
        let mut acc = 0.0;
        for i in 0..NUM_STATES {
            acc += a[i] * b[i];
        }
        acc
    };
    let cc = dot(&c, &c);
    let a = DMatrix::from_fn(NUM_STATES, NUM_STATES, |r, k| {
        let identity = if r == k { 1.0 } else { 0.0 };
        identity - m[k][r] + c[r] * c[k] / cc
    });
    let lu = a.lu();
    if !lu.is_invertible() {
        return None;
    }
    free.iter()
        .zip(g)
        .map(|(&j, gj)| {
            let b = COMPARTMENTS
                .iter()
                .find(|&&(_, ci)| ci == j)
                .map_or(0.0, |&(s, ci)| point.get(ci) * (x0[s] - x_s[s]));
            let lift = (b - dot(&c, gj)) / cc;
            let rhs = DVector::from_fn(NUM_STATES, |r, _| gj[r] + c[r] * lift);
            let s = lu.solve(&rhs)?;
            s.iter()
                .all(|v| v.is_finite())
                .then(|| std::array::from_fn(|i| s[i]))
        })
        .collect()
}

/// The columns of the parameters `chunk` (any number, at most the 72) at `point` by one
/// tangent-linear pass of the whole run (every cycle from the fixed initial state,
/// [`Simulator::run_tangents`]). Returns the residuals too.
pub fn jacobian_columns(
    objective: &Objective,
    sim: &Simulator,
    point: &ParameterSet,
    chunk: &[usize],
) -> Result<Columns, Diverged> {
    if sim.config().solver.periodic().is_some() {
        // The periodic answer's exact derivative is its orbit's (the columns do not depend
        // on which others are asked for).
        let j = orbit_jacobian_on(objective, sim, point, chunk, 1)?;
        return Ok((j.residuals, j.columns));
    }
    // d p / d ln p = p.
    let seeds: Vec<(usize, f64)> = chunk.iter().map(|&i| (i, point.get(i))).collect();
    let trace = sim.run_tangents(point, &seeds, &objective.tracings())?;
    Ok(columns_of(objective, point, chunk, &trace))
}

/// The residuals and the columns of `chunk` from a pass's recorded cycle.
fn columns_of<const K: usize>(
    objective: &Objective,
    point: &ParameterSet,
    chunk: &[usize],
    trace: &DualTrace<K>,
) -> Columns {
    let (mut r, dr) = objective.residuals_with_tangents(trace);
    let mut columns: Vec<Vec<f64>> = (0..chunk.len())
        .map(|s| dr.iter().map(|d| d[s]).collect())
        .collect();
    append_prior(objective, point, chunk, &mut r, &mut columns);
    (r, columns)
}

/// The exact derivative of the whole run's residuals: the free parameters cut into one
/// tangent-linear pass per thread ([`jacobian_columns`]). The columns do not depend on the
/// cut, so the result does not depend on `threads`.
pub fn jacobian_on(
    objective: &Objective,
    sim: &Simulator,
    point: &ParameterSet,
    free: &[usize],
    threads: usize,
) -> Result<Jacobian, Diverged> {
    if sim.config().solver.periodic().is_some() {
        // The periodic answer's exact derivative is its orbit's.
        return orbit_jacobian_on(objective, sim, point, free, threads);
    }
    if free.is_empty() {
        return no_columns(objective, sim, point);
    }
    let per = free.len().div_ceil(threads.clamp(1, free.len()));
    let chunks: Vec<&[usize]> = free.chunks(per).collect();
    collect_columns(
        free,
        map_threads(&chunks, threads, &|c: &&[usize]| {
            jacobian_columns(objective, sim, point, c)
        }),
    )
}

/// [`jacobian_on`] by dual passes of [`CHUNK`] tangents (each pass recomputing the run's
/// values): the same derivative by other arithmetic, the reference the tangent-linear step
/// is tested against.
pub fn dual_jacobian_on(
    objective: &Objective,
    sim: &Simulator,
    point: &ParameterSet,
    free: &[usize],
    threads: usize,
) -> Result<Jacobian, Diverged> {
    if free.is_empty() {
        return no_columns(objective, sim, point);
    }
    let chunks: Vec<&[usize]> = free.chunks(CHUNK).collect();
    collect_columns(
        free,
        map_threads(&chunks, threads, &|c: &&[usize]| {
            let seeds: Vec<(usize, f64)> = c.iter().map(|&i| (i, point.get(i))).collect();
            let trace: DualTrace<CHUNK> = sim.run_dual(point, &seeds, &objective.tracings())?;
            Ok(columns_of(objective, point, c, &trace))
        }),
    )
}

fn collect_columns(
    free: &[usize],
    results: Vec<Result<Columns, Diverged>>,
) -> Result<Jacobian, Diverged> {
    let mut residuals = Vec::new();
    let mut columns = Vec::with_capacity(free.len());
    for r in results {
        let (res, cols) = r?;
        residuals = res;
        columns.extend(cols);
    }
    Ok(Jacobian {
        residuals,
        free: free.to_vec(),
        columns,
    })
}
