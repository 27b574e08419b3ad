//! The stages of one guess as a sans-I/O machine: the one definition of PSI→LM and
//! EnKF→LM.
//!
//! [`GuessDriver::next`] says what to do: evaluate a batch of runs (a PSI block, or what LM
//! asks: its start, a trial step, the runs of a Jacobian), run a stage whole (the EnKF,
//! whose analysis at every step needs every member), or nothing more. [`GuessDriver::tell`]
//! takes the answer, and hands back a stage's result when one finishes. The local study
//! (`study::run_guess`) and the coordinator's job driver both run this machine, so a guess
//! takes the same steps, and gives the same bits, on one machine or on a farm; the state is
//! plain data, stored by the coordinator after every tell, so a restart resumes mid-stage.
//! Wall time comes in from the caller with each answer.

use serde::{Deserialize, Serialize};

use crate::ParameterSet;
use crate::fit::evaluator::Evaluator;
use crate::job::{Job, Method};
use crate::methods::lm::{self, Lm, LmAnswer, LmAsk};
use crate::methods::psi::Psi;
use crate::methods::study::{GuessTask, Progress, RunResult, psi_result};

/// What the driver needs next.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Evaluate this batch and tell the answer.
    Evaluate(Request),
    /// Run this stage whole (on an evaluator of the job) and tell its result.
    RunStage(Box<GuessTask>),
    /// Every stage of the guess has finished.
    Done,
}

/// A batch of runs.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Objective values of a PSI block (+∞ for a diverged run).
    Objectives(Vec<ParameterSet>),
    /// What LM asks.
    Lm(LmAsk),
}

impl Request {
    /// Forward runs of the batch.
    pub fn runs(&self) -> usize {
        match self {
            Self::Objectives(p) => p.len(),
            Self::Lm(a) => a.runs(),
        }
    }
}

/// The answer to a [`Step`].
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    Objectives(Vec<f64>),
    Lm(LmAnswer),
    Stage(Box<RunResult>),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
enum State {
    Psi(Box<Psi>),
    /// The EnKF, run whole.
    Enkf,
    /// LM from the previous stage's estimate; `stage` names its result.
    Lm {
        lm: Box<Lm>,
        stage: Method,
        prior_evaluations: u64,
        prior_seconds: f64,
    },
    Done,
}

/// The stages of guess `guess` of a job (serialisable: it can be stored and resumed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GuessDriver {
    method: Method,
    guess: u32,
    /// Residuals per run (for LM).
    residuals: usize,
    /// Wall time of the current stage so far, s.
    seconds: f64,
    state: State,
}

impl GuessDriver {
    /// The first stage of guess `g` of `job`.
    pub fn new(job: &Job, g: u32) -> Self {
        let state = match job.method {
            Method::Enkf | Method::EnkfLm => State::Enkf,
            Method::Psi | Method::PsiLm => State::Psi(Box::new(Psi::new(
                job.psi,
                &job.starts[g as usize],
                &job.bounds,
                job.seed,
                g,
            ))),
        };
        Self {
            method: job.method,
            guess: g,
            residuals: job.objective.residual_count(),
            seconds: 0.0,
            state,
        }
    }

    /// A driver whose PSI stage resumes from a stored PSI state.
    pub fn from_psi(job: &Job, g: u32, psi: Psi) -> Self {
        Self {
            state: State::Psi(Box::new(psi)),
            ..Self::new(job, g)
        }
    }

    pub fn guess(&self) -> u32 {
        self.guess
    }

    /// The stage running now (`None` when done).
    pub fn stage(&self) -> Option<Method> {
        match &self.state {
            State::Psi(_) => Some(Method::Psi),
            State::Enkf => Some(Method::Enkf),
            State::Lm { stage, .. } => Some(*stage),
            State::Done => None,
        }
    }

    /// The PSI search running now, if one is.
    pub fn psi(&self) -> Option<&Psi> {
        match &self.state {
            State::Psi(psi) => Some(psi),
            _ => None,
        }
    }

    /// The LM search running now, if one is.
    pub fn lm(&self) -> Option<&Lm> {
        match &self.state {
            State::Lm { lm, .. } => Some(lm),
            _ => None,
        }
    }

    /// What to do next. Asking again before telling gives the same step.
    pub fn next(&mut self, job: &Job) -> Step {
        match &mut self.state {
            State::Psi(psi) => match psi.ask() {
                Some(block) => Step::Evaluate(Request::Objectives(block)),
                None => unreachable!("a finished PSI stage is left in tell"),
            },
            State::Enkf => Step::RunStage(Box::new(GuessTask::enkf(job, self.guess))),
            State::Lm { lm, .. } => match lm.ask() {
                Some(ask) => Step::Evaluate(Request::Lm(ask)),
                None => unreachable!("a finished LM stage is left in tell"),
            },
            State::Done => Step::Done,
        }
    }

    /// Takes the answer to the last step, which took `seconds` of wall time; returns the
    /// result of the stage it finished, if it did.
    ///
    /// # Panics
    /// If the reply does not answer the step (a caller's bug).
    pub fn tell(&mut self, job: &Job, reply: Reply, seconds: f64) -> Option<RunResult> {
        self.seconds += seconds;
        let state = std::mem::replace(&mut self.state, State::Done);
        let (state, finished) = match (state, reply) {
            (State::Psi(mut psi), Reply::Objectives(values)) => {
                psi.tell(&values);
                if psi.ask().is_some() {
                    (State::Psi(psi), None)
                } else {
                    let r = psi_result(job, self.guess, &psi, self.seconds);
                    (self.after(job, &r), Some(r))
                }
            }
            (State::Enkf, Reply::Stage(r)) => {
                assert_eq!(r.method, Method::Enkf, "the EnKF stage's result");
                self.seconds = r.seconds;
                (self.after(job, &r), Some(*r))
            }
            (
                State::Lm {
                    mut lm,
                    stage,
                    prior_evaluations,
                    prior_seconds,
                },
                Reply::Lm(answer),
            ) => {
                lm.tell(answer);
                if lm.ask().is_some() {
                    let state = State::Lm {
                        lm,
                        stage,
                        prior_evaluations,
                        prior_seconds,
                    };
                    (state, None)
                } else {
                    let fit = lm.outcome();
                    let r = RunResult {
                        method: stage,
                        guess: self.guess,
                        start: job.starts[self.guess as usize],
                        estimate: fit.estimate,
                        objective: fit.objective,
                        evaluations: prior_evaluations + fit.evaluations as u64,
                        seconds: prior_seconds + self.seconds,
                        iterations: fit.iterations as u64,
                        termination: fit.termination,
                        trace: fit.trace,
                        enkf: None,
                    };
                    (State::Done, Some(r))
                }
            }
            (state, reply) => panic!("guess driver: {reply:?} does not answer {state:?}"),
        };
        self.state = state;
        finished
    }

    /// The stage after `prev` (LM after PSI or the EnKF, if the method has it); its clock
    /// starts.
    fn after(&mut self, job: &Job, prev: &RunResult) -> State {
        self.seconds = 0.0;
        let stage = match (prev.method, self.method) {
            (Method::Psi, Method::PsiLm) => Method::PsiLm,
            (Method::Enkf, Method::EnkfLm) => Method::EnkfLm,
            _ => return State::Done,
        };
        State::Lm {
            lm: Box::new(Lm::new(
                &prev.estimate,
                &job.bounds,
                &job.lm,
                self.residuals,
            )),
            stage,
            prior_evaluations: prev.evaluations,
            prior_seconds: prev.seconds,
        }
    }

    /// Progress of the stage running now (`None` when done or in the EnKF).
    pub fn progress(&self) -> Option<Progress> {
        match &self.state {
            State::Psi(psi) => Some(Progress::Psi {
                guess: self.guess,
                evaluations: psi.evaluations(),
                fraction: psi.progress(),
                best: psi.best().1,
            }),
            State::Lm { lm, .. } => Some(Progress::Lm {
                guess: self.guess,
                iteration: lm.iterations(),
                max_iterations: lm.config().max_iterations,
                best: lm.best_objective(),
            }),
            State::Enkf | State::Done => None,
        }
    }
}

/// Answers a step's batch on `evaluator`.
pub fn evaluate(evaluator: &dyn Evaluator, request: &Request) -> Reply {
    match request {
        Request::Objectives(block) => Reply::Objectives(evaluator.objectives(block)),
        Request::Lm(ask) => Reply::Lm(lm::answer(evaluator, ask)),
    }
}

/// Runs guess `g` of `job` on `evaluator` to the end; returns a result per stage.
pub fn run_local(
    job: &Job,
    g: u32,
    evaluator: &dyn Evaluator,
    progress: &(dyn Fn(Progress) + Sync),
) -> Vec<RunResult> {
    let mut driver = GuessDriver::new(job, g);
    let mut out = Vec::new();
    loop {
        let t0 = std::time::Instant::now();
        let reply = match driver.next(job) {
            Step::Evaluate(request) => evaluate(evaluator, &request),
            Step::RunStage(task) => Reply::Stage(Box::new(task.run(evaluator, progress, None))),
            Step::Done => return out,
        };
        let lm_iterations = driver.lm().map(Lm::iterations);
        let finished = driver.tell(job, reply, t0.elapsed().as_secs_f64());
        match finished {
            Some(r) => {
                progress(Progress::Finished(Box::new(r.clone())));
                out.push(r);
            }
            None => {
                // PSI after every block, LM at every new Jacobian.
                let report = match &driver.state {
                    State::Lm { lm, .. } => Some(lm.iterations()) != lm_iterations,
                    _ => true,
                };
                if report && let Some(p) = driver.progress() {
                    progress(p);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::evaluator::LocalEvaluator;
    use crate::job::JobSpec;

    fn job(method: &str) -> Job {
        let mut s = JobSpec {
            case: Some("C".into()),
            method: method.into(),
            guesses: 1,
            seed: 9,
            free: Some(["R_PLAC", "C_PLAC", "E_sysL"].map(String::from).to_vec()),
            ..JobSpec::default()
        };
        s.psi.block = 30;
        s.psi.budget = 91;
        s.lm.max_iterations = 5;
        s.enkf.members = 12;
        s.enkf.cycles = 1;
        s.resolve().unwrap()
    }

    /// Runs the driver, storing and restoring it (through JSON) after every tell.
    fn run_resumed(job: &Job, ev: &dyn Evaluator) -> (Vec<RunResult>, Vec<Method>) {
        let mut d = GuessDriver::new(job, 0);
        let mut out = Vec::new();
        let mut stages = Vec::new();
        loop {
            if let Some(s) = d.stage()
                && stages.last() != Some(&s)
            {
                stages.push(s);
            }
            let reply = match d.next(job) {
                Step::Evaluate(r) => evaluate(ev, &r),
                Step::RunStage(t) => Reply::Stage(Box::new(t.run(ev, &|_| {}, None))),
                Step::Done => return (out, stages),
            };
            out.extend(d.tell(job, reply, 0.0));
            d = serde_json::from_str(&serde_json::to_string(&d).unwrap()).unwrap();
        }
    }

    #[test]
    fn the_stage_sequences_resume_to_the_bit_after_every_tell() {
        for (method, want) in [
            ("psi+lm", [Method::Psi, Method::PsiLm]),
            ("enkf+lm", [Method::Enkf, Method::EnkfLm]),
        ] {
            let job = job(method);
            let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
            let whole = run_local(&job, 0, &ev, &|_| {});
            let (resumed, stages) = run_resumed(&job, &ev);
            assert_eq!(stages, want);
            assert_eq!(whole.len(), 2);
            assert_eq!(resumed.len(), 2);
            for (a, b) in whole.iter().zip(&resumed) {
                assert_eq!(a.method, b.method);
                assert_eq!(a.estimate, b.estimate);
                assert_eq!(a.objective.to_bits(), b.objective.to_bits());
                assert_eq!(a.evaluations, b.evaluations);
                assert_eq!(a.trace, b.trace);
            }
            // LM starts where the first stage ended, and improves on it.
            assert!(whole[1].objective <= whole[0].objective);
            assert!(whole[1].evaluations > whole[0].evaluations);
        }
    }
}
