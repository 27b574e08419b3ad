//! Running a job's guesses through its method, and the results of a study.

use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::fit::evaluator::Evaluator;
use crate::job::{Job, Method};
use crate::methods::lm;
use crate::methods::psi::Psi;
use crate::{PARAM_NAMES, ParameterSet};

/// One method's result for one guess.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    pub method: Method,
    pub guess: u32,
    /// The initial guess.
    pub start: ParameterSet,
    pub estimate: ParameterSet,
    /// Sum of squared residuals at the estimate.
    pub objective: f64,
    /// Forward runs, the stages before this one included.
    pub evaluations: u64,
    /// Wall time, the stages before this one included, s. (The only field that differs
    /// between repetitions of a job.)
    pub seconds: f64,
    /// Iterations of the last stage (PSI blocks, LM Jacobians).
    pub iterations: u64,
    /// Why the last stage stopped.
    pub termination: String,
    /// Best objective after each iteration of the last stage.
    pub trace: Vec<f64>,
    /// The filter's ensemble statistics over time (EnKF stages).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub enkf: Option<Box<crate::methods::enkf::EnkfOutcome>>,
}

/// What a running study reports.
#[derive(Debug, Clone)]
pub enum Progress {
    /// PSI of `guess` after a block: evaluations so far, fraction done, best objective.
    Psi {
        guess: u32,
        evaluations: usize,
        fraction: f64,
        best: f64,
    },
    /// LM of `guess` at a Jacobian: iteration, its budget, best objective.
    Lm {
        guess: u32,
        iteration: usize,
        max_iterations: usize,
        best: f64,
    },
    /// A stage of a guess finished.
    Finished(Box<RunResult>),
}

/// The result of a finished PSI search of guess `g`.
pub fn psi_result(job: &Job, g: u32, psi: &Psi, seconds: f64) -> RunResult {
    let (best, value) = psi.best();
    RunResult {
        method: Method::Psi,
        guess: g,
        start: job.starts[g as usize],
        estimate: best,
        objective: value,
        evaluations: psi.evaluations() as u64,
        seconds,
        iterations: psi.iteration() as u64,
        termination: if psi.width() < job.psi.min_width {
            "minimum width".into()
        } else {
            "budget".into()
        },
        trace: psi.trace.clone(),
        enkf: None,
    }
}

/// A per-guess stage that runs as one piece on one evaluator (the EnKF; LM from the
/// previous stage's estimate too, though the drivers run LM ask by ask): everything it needs
/// besides the objective.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GuessTask {
    pub stage: Method,
    pub guess: u32,
    /// The guess's initial point (reported as the run's start).
    pub start: ParameterSet,
    /// Where this stage starts (the previous stage's estimate, or the guess).
    pub from: ParameterSet,
    /// Forward runs and seconds of the stages before.
    pub prior_evaluations: u64,
    pub prior_seconds: f64,
    pub bounds: crate::fit::bounds::Bounds,
    pub lm: lm::LmConfig,
    #[serde(default)]
    pub enkf: crate::methods::enkf::EnkfConfig,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub sim: crate::SimConfig,
}

impl GuessTask {
    fn new(
        job: &Job,
        stage: Method,
        g: u32,
        from: ParameterSet,
        prior: Option<&RunResult>,
    ) -> Self {
        Self {
            stage,
            guess: g,
            start: job.starts[g as usize],
            from,
            prior_evaluations: prior.map_or(0, |r| r.evaluations),
            prior_seconds: prior.map_or(0.0, |r| r.seconds),
            bounds: job.bounds.clone(),
            lm: job.lm,
            enkf: job.enkf,
            seed: job.seed,
            sim: job.sim,
        }
    }

    /// The EnKF stage of guess `g`.
    pub fn enkf(job: &Job, g: u32) -> Self {
        Self::new(job, Method::Enkf, g, job.starts[g as usize], None)
    }

    /// Runs the stage. `cancel`, when set, stops it early (the result is then not used).
    pub fn run(
        &self,
        evaluator: &dyn Evaluator,
        progress: &(dyn Fn(Progress) + Sync),
        cancel: Option<&std::sync::atomic::AtomicBool>,
    ) -> RunResult {
        let t0 = Instant::now();
        let g = self.guess;
        if self.stage == Method::Enkf {
            let out = crate::methods::enkf::run(
                evaluator.objective(),
                &self.sim,
                &self.bounds,
                &self.enkf,
                &self.from,
                self.seed,
                g,
                evaluator.parallelism(),
                cancel,
            );
            let objective = evaluator.objectives(std::slice::from_ref(&out.estimate))[0];
            return RunResult {
                method: Method::Enkf,
                guess: g,
                start: self.start,
                estimate: out.estimate,
                objective,
                evaluations: out.evaluations as u64 + 1,
                seconds: t0.elapsed().as_secs_f64(),
                iterations: self.enkf.cycles as u64,
                termination: format!(
                    "{} cycles assimilated (forecast {:.1} s, analysis {:.1} s)",
                    self.enkf.cycles, out.forecast_seconds, out.analysis_seconds
                ),
                trace: vec![objective],
                enkf: Some(Box::new(out)),
            };
        }
        let max = self.lm.max_iterations;
        let report = |iteration: usize, best: f64| {
            progress(Progress::Lm {
                guess: g,
                iteration,
                max_iterations: max,
                best,
            })
        };
        let fit = lm::fit(
            evaluator,
            &self.from,
            &self.bounds,
            &self.lm,
            &report,
            cancel,
        );
        RunResult {
            method: self.stage,
            guess: g,
            start: self.start,
            estimate: fit.estimate,
            objective: fit.objective,
            evaluations: self.prior_evaluations + fit.evaluations as u64,
            seconds: self.prior_seconds + t0.elapsed().as_secs_f64(),
            iterations: fit.iterations as u64,
            termination: fit.termination,
            trace: fit.trace,
            enkf: None,
        }
    }
}

/// Runs guess `g` of `job` through its method on one evaluator; returns a result per stage
/// (the stages are those of [`crate::methods::driver::GuessDriver`]).
pub fn run_guess(
    job: &Job,
    g: u32,
    evaluator: &dyn Evaluator,
    progress: &(dyn Fn(Progress) + Sync),
) -> Vec<RunResult> {
    crate::methods::driver::run_local(job, g, evaluator, progress)
}

/// Runs every guess of `job`, one after the other (each uses all of the evaluator's
/// parallelism), and returns the results ordered by guess, then method.
pub fn run_study(
    job: &Job,
    evaluator: &dyn Evaluator,
    progress: &(dyn Fn(Progress) + Sync),
) -> Vec<RunResult> {
    (0..job.starts.len() as u32)
        .flat_map(|g| run_guess(job, g, evaluator, progress))
        .collect()
}

/// Per-parameter statistics of one method over the guesses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamStats {
    pub name: String,
    pub truth: f64,
    /// Mean estimate.
    pub mean: f64,
    /// x̄: mean over guesses of the signed % difference from the truth.
    pub xbar: f64,
    /// σ: 100·sd/mean of the estimates.
    pub sigma: f64,
}

/// Statistics of one method: all 72 parameters, in MODEL.md order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodStats {
    pub method: Method,
    pub guesses: usize,
    pub params: Vec<ParamStats>,
    /// Mean |x̄| and mean σ over the 12 key parameters (the tables' Average row).
    pub key_mean_abs_xbar: f64,
    pub key_mean_sigma: f64,
    /// Largest |x̄| over the key parameters, and which.
    pub key_max_abs_xbar: f64,
    pub key_max_param: String,
    /// Largest |x̄| over all 72.
    pub all_max_abs_xbar: f64,
    /// Largest |% difference| of any parameter in any guess.
    pub all_max_abs_error: f64,
}

/// Statistics per method, for the methods that have results (needs the truth).
pub fn method_stats(runs: &[RunResult], truth: &ParameterSet) -> Vec<MethodStats> {
    let mut by: BTreeMap<Method, Vec<&RunResult>> = BTreeMap::new();
    for r in runs {
        by.entry(r.method).or_default().push(r);
    }
    by.into_iter()
        .map(|(method, rs)| {
            let params: Vec<ParamStats> = (0..crate::NUM_PARAMS)
                .map(|i| {
                    let t = truth.get(i);
                    let est: Vec<f64> = rs.iter().map(|r| r.estimate.get(i)).collect();
                    let diffs: Vec<f64> = est.iter().map(|e| 100.0 * (e - t) / t).collect();
                    let (mean, sd) = crate::fit::guesses::mean_sd(&est);
                    ParamStats {
                        name: PARAM_NAMES[i].to_string(),
                        truth: t,
                        mean,
                        xbar: diffs.iter().sum::<f64>() / diffs.len() as f64,
                        sigma: 100.0 * sd / mean,
                    }
                })
                .collect();
            let key = crate::model::params::KEY_PARAMS;
            let (kmax, kname) = key
                .iter()
                .map(|&i| (params[i].xbar.abs(), PARAM_NAMES[i]))
                .fold((0.0, ""), |a, b| if b.0 > a.0 { b } else { a });
            let all_max_abs_error = rs
                .iter()
                .flat_map(|r| {
                    (0..crate::NUM_PARAMS).map(move |i| {
                        100.0 * ((r.estimate.get(i) - truth.get(i)) / truth.get(i)).abs()
                    })
                })
                .fold(0.0, f64::max);
            MethodStats {
                method,
                guesses: rs.len(),
                key_mean_abs_xbar: key.iter().map(|&i| params[i].xbar.abs()).sum::<f64>()
                    / key.len() as f64,
                key_mean_sigma: key.iter().map(|&i| params[i].sigma).sum::<f64>()
                    / key.len() as f64,
                key_max_abs_xbar: kmax,
                key_max_param: kname.to_string(),
                all_max_abs_xbar: params.iter().map(|p| p.xbar.abs()).fold(0.0, f64::max),
                all_max_abs_error,
                params,
            }
        })
        .collect()
}

/// The paper's minimum-variance pick: per parameter, the method with the smallest σ, and
/// its x̄ (what a researcher without the truth would trust).
pub fn min_variance_pick(stats: &[MethodStats]) -> Vec<(Method, f64, f64)> {
    (0..crate::NUM_PARAMS)
        .map(|i| {
            stats
                .iter()
                .map(|s| (s.method, s.params[i].xbar, s.params[i].sigma))
                .fold(None, |best: Option<(Method, f64, f64)>, c| match best {
                    Some(b) if b.2 <= c.2 => Some(b),
                    _ => Some(c),
                })
                .expect("at least one method")
        })
        .collect()
}
