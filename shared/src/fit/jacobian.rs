//! The exact Jacobian of an objective's residuals with respect to the log-parameters, by
//! forward-mode dual numbers through the model kernel (see [`crate::model::dual`]).
//!
//! A pass carries the tangents of [`CHUNK`] parameters; 72 free parameters take
//! ⌈72/CHUNK⌉ passes, spread over threads (or, on the farm, over tasks: a chunk of columns
//! each, [`jacobian_columns`]). The derivative is that of the discrete scheme the residuals
//! come from, not of the ODE it approximates, so it is what LM's linear model needs; the
//! residuals of the passes are bit for bit those of a plain run.

use crate::fit::objective::Objective;
use crate::model::{ConfigOrDiverged, DualTrace};
use crate::{Diverged, ParameterSet, Record, SimConfig, Simulator};

/// Residuals and the columns of a chunk of parameters.
type Columns = (Vec<f64>, Vec<Vec<f64>>);

/// Tangents per dual pass.
pub const CHUNK: usize = 8;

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

/// The columns of the parameters `chunk` (at most [`CHUNK`]) at `point`: one dual pass.
/// Returns the residuals too.
pub fn jacobian_columns(
    objective: &Objective,
    sim: &Simulator,
    point: &ParameterSet,
    chunk: &[usize],
) -> Result<Columns, Diverged> {
    assert!(chunk.len() <= CHUNK, "at most {CHUNK} columns per pass");
    // d p / d ln p = p.
    let seeds: Vec<(usize, f64)> = chunk.iter().map(|&i| (i, point.get(i))).collect();
    let trace: DualTrace<CHUNK> = sim.run_dual(point, &seeds, &objective.tracings())?;
    let (mut r, dr) = objective.residuals_with_tangents(&trace);
    let mut columns: Vec<Vec<f64>> = (0..chunk.len())
        .map(|s| dr.iter().map(|d| d[s]).collect())
        .collect();
    // The prior's rows, (ln p − μ)/s after the data's: ∂/∂ln p_j is 1/s_j on p_j's own row.
    if let Some(prior) = &objective.prior {
        prior.append_residuals(point, &mut r);
        for (col, &j) in columns.iter_mut().zip(chunk) {
            col.extend(
                prior
                    .free
                    .iter()
                    .map(|&i| if i == j { 1.0 / prior.sd[i] } else { 0.0 }),
            );
        }
    }
    Ok((r, columns))
}

/// The exact Jacobian of `objective`'s residuals at `point` with respect to the logarithms
/// of the parameters `free`, on `threads` threads. The result does not depend on the number
/// of threads or on the kernel.
pub fn exact_jacobian(
    objective: &Objective,
    config: &SimConfig,
    point: &ParameterSet,
    free: &[usize],
    threads: usize,
) -> Result<Jacobian, ConfigOrDiverged> {
    let sim = Simulator::new(SimConfig {
        record: Record::LastCycle,
        ..*config
    })?;
    Ok(jacobian_on(objective, &sim, point, free, threads)?)
}

/// [`exact_jacobian`] with a simulator at hand.
pub fn jacobian_on(
    objective: &Objective,
    sim: &Simulator,
    point: &ParameterSet,
    free: &[usize],
    threads: usize,
) -> Result<Jacobian, Diverged> {
    let chunks: Vec<&[usize]> = free.chunks(CHUNK).collect();
    if chunks.is_empty() {
        // No free parameter: the residuals alone.
        let r = sim.run(point)?;
        return Ok(Jacobian {
            residuals: objective.residuals_at(point, &r),
            free: Vec::new(),
            columns: Vec::new(),
        });
    }
    let threads = threads.clamp(1, chunks.len());
    let per = chunks.len().div_ceil(threads);
    let results: Vec<Result<Columns, Diverged>> = if threads == 1 {
        chunks
            .iter()
            .map(|c| jacobian_columns(objective, sim, point, c))
            .collect()
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = chunks
                .chunks(per)
                .map(|share| {
                    s.spawn(move || {
                        share
                            .iter()
                            .map(|c| jacobian_columns(objective, sim, point, c))
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().expect("a dual pass never panics"))
                .collect()
        })
    };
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
