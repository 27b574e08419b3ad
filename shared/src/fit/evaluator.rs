//! Evaluators: a batch of parameter sets in, residual vectors or objective values out.
//!
//! Methods (PSI, LM, the EnKF) see only this trait; whether the runs happen on local
//! threads or on a farm of workers is the evaluator's business. Results come back in the
//! order of the batch and do not depend on how the batch was cut: every forward run is
//! deterministic and batching is invisible in its results.

use std::sync::Arc;

use crate::fit::jacobian::{Jacobian, jacobian_on, orbit_jacobian_on};
use crate::fit::objective::{Objective, sum_of_squares};
use crate::{Diverged, ParameterSet, SimConfig, Simulator, Tracings};

/// Evaluates parameter sets against one objective.
pub trait Evaluator: Send + Sync {
    /// The objective evaluated.
    fn objective(&self) -> &Objective;

    /// Residual vectors; `None` for a run that diverged.
    fn residuals(&self, batch: &[ParameterSet]) -> Vec<Option<Vec<f64>>>;

    /// Sums of squared residuals; +∞ for a run that diverged.
    fn objectives(&self, batch: &[ParameterSet]) -> Vec<f64> {
        self.residuals(batch)
            .into_iter()
            .map(|r| r.map_or(f64::INFINITY, |r| sum_of_squares(&r)))
            .collect()
    }

    /// The exact Jacobian of the residuals at `point` with respect to the logarithms of the
    /// parameters `free` (dual-number passes, [`crate::fit::jacobian`]); `None` when the run
    /// at `point` diverges.
    fn jacobian(&self, point: &ParameterSet, free: &[usize]) -> Option<Jacobian>;

    /// The periodic orbit's Jacobian ([`crate::fit::jacobian::orbit_jacobian_on`]) at `point`;
    /// `None` when the run diverged.
    fn orbit_jacobian(&self, point: &ParameterSet, free: &[usize]) -> Option<Jacobian>;

    /// Forward runs this evaluator can do at once (a hint for batch sizes).
    fn parallelism(&self) -> usize;
}

/// Runs `f` on the tracings of every set, on `threads` threads, in order.
pub fn map_runs<T: Send>(
    sim: &Simulator,
    sets: &[ParameterSet],
    threads: usize,
    f: &(dyn Fn(&Tracings) -> T + Sync),
) -> Vec<Result<T, Diverged>> {
    let lanes = sim.batch_lanes();
    let run_chunk = |chunk: &[ParameterSet]| -> Vec<Result<T, Diverged>> {
        let mut out = Vec::with_capacity(chunk.len());
        for batch in chunk.chunks(lanes) {
            out.extend(sim.run_batch(batch).into_iter().map(|r| r.map(|t| f(&t))));
        }
        out
    };
    let threads = threads.max(1).min(sets.len().div_ceil(lanes)).max(1);
    if threads == 1 {
        return run_chunk(sets);
    }
    // Contiguous shares, whole SIMD batches each, so that the cut is fixed by the sizes only.
    let per = sets.len().div_ceil(lanes).div_ceil(threads) * lanes;
    std::thread::scope(|s| {
        let handles: Vec<_> = sets
            .chunks(per)
            .map(|chunk| s.spawn(move || run_chunk(chunk)))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("a forward run never panics"))
            .collect()
    })
}

/// Runs on this machine's threads.
pub struct LocalEvaluator {
    objective: Arc<Objective>,
    sim: Simulator,
    threads: usize,
}

impl LocalEvaluator {
    pub fn new(objective: Arc<Objective>, config: SimConfig, threads: usize) -> Self {
        let sim = Simulator::new(SimConfig {
            record: crate::Record::LastCycle,
            ..config
        })
        .expect("settings are validated with the job");
        Self {
            objective,
            sim,
            threads: threads.max(1),
        }
    }

    /// The available cores.
    pub fn default_threads() -> usize {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }
}

impl Evaluator for LocalEvaluator {
    fn objective(&self) -> &Objective {
        &self.objective
    }

    fn residuals(&self, batch: &[ParameterSet]) -> Vec<Option<Vec<f64>>> {
        let obj = &self.objective;
        map_runs(&self.sim, batch, self.threads, &|t| obj.residuals(t))
            .into_iter()
            .zip(batch)
            .map(|(r, ps)| {
                r.ok().map(|mut r| {
                    if let Some(p) = &obj.prior {
                        p.append_residuals(ps, &mut r);
                    }
                    r
                })
            })
            .collect()
    }

    fn objectives(&self, batch: &[ParameterSet]) -> Vec<f64> {
        let obj = &self.objective;
        map_runs(&self.sim, batch, self.threads, &|t| obj.value(t))
            .into_iter()
            .zip(batch)
            .map(|(r, ps)| match (r, &obj.prior) {
                (Ok(v), None) => v,
                (Ok(v), Some(p)) => {
                    let mut pr = Vec::with_capacity(p.len());
                    p.append_residuals(ps, &mut pr);
                    v + sum_of_squares(&pr)
                }
                (Err(_), _) => f64::INFINITY,
            })
            .collect()
    }

    fn jacobian(&self, point: &ParameterSet, free: &[usize]) -> Option<Jacobian> {
        jacobian_on(&self.objective, &self.sim, point, free, self.threads).ok()
    }

    fn orbit_jacobian(&self, point: &ParameterSet, free: &[usize]) -> Option<Jacobian> {
        orbit_jacobian_on(&self.objective, &self.sim, point, free, self.threads).ok()
    }

    fn parallelism(&self) -> usize {
        self.threads
    }
}
