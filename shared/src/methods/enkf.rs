//! The Ensemble Kalman Filter (the paper's §2.5 and appendix): joint estimation of the 29
//! states and the free parameters, the parameters held as logarithms so they stay positive
//! (the paper perturbs and updates them directly; with logarithms an analysis can never make
//! a compliance negative).
//!
//! Each member is spun up with its own parameters, then the target's recorded cycle is
//! assimilated, phase-aligned, over a number of cycles: every step a forecast (Euler ψ, Heun
//! ψ̂ from the same state, γ = ψ̂ − ψ, innovation noise v ~ N(0, τ²·diag(γ²))), every k-th step
//! an analysis with perturbed observations and the gain from the ensemble cross-covariances,
//! computed in the N×m form (never a (29+72)² covariance).

use std::time::Instant;

use nalgebra::DMatrix;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::fit::bounds::Bounds;
use crate::fit::objective::Objective;
use crate::model::tracings::{NUM_OUTPUTS, NUM_STATES};
use crate::model::{ActivationTable, Model, euler_step, heun_step, initial_state};
use crate::{ParameterSet, SimConfig, Simulator, methods::seeds};

/// How the initial ensemble is spread around the guess.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Spread {
    /// The paper's θⁿ = (1 + 0.05·uⁿ + 0.5·Δt·εⁿ)·θ_guess, uⁿ ~ U(0,1), εⁿ ~ N(0,1): a spread
    /// of at most 5%, for guesses 30–40% off.
    Paper,
    /// θⁿ = θ_guess·exp(s·εⁿ), εⁿ ~ N(0,1), with s = `log_sd` (the default: a prior as wide
    /// as the guesses' error, so the ensemble can reach the truth).
    #[default]
    Lognormal,
}

/// Settings of the filter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnkfConfig {
    /// Ensemble members N.
    pub members: usize,
    pub spread: Spread,
    /// s of the log-normal spread (a job with a prior uses the prior's sd instead).
    pub log_sd: f64,
    /// Relative observation noise σ_obs: D = diag((σ_obs·scale)²), scale = the largest |value|
    /// of each observed tracing over its cycle. A job with `sigma` uses its σ instead.
    pub obs_noise: f64,
    /// Safeguard τ > 1 on the integration-error noise.
    pub tau: f64,
    /// Multiplicative inflation δ ≥ 1 of the anomalies before each analysis (1: none).
    pub inflation: f64,
    /// Cycles of the target assimilated.
    pub cycles: usize,
    /// An analysis every this many steps.
    pub every: usize,
}

impl Default for EnkfConfig {
    fn default() -> Self {
        Self {
            members: 500,
            spread: Spread::Lognormal,
            log_sd: 0.3,
            obs_noise: 0.01,
            tau: 1.5,
            inflation: 1.0,
            cycles: 3,
            every: 1,
        }
    }
}

impl EnkfConfig {
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        if self.members < 2 {
            return Err((
                "enkf.members",
                format!("needs at least 2 members, got {}", self.members),
            ));
        }
        if self.members > crate::limits::ENKF_MEMBERS {
            return Err((
                "enkf.members",
                format!("at most {}", crate::limits::ENKF_MEMBERS),
            ));
        }
        if !(self.obs_noise.is_finite() && self.obs_noise > 0.0) {
            return Err((
                "enkf.obs_noise",
                format!("must be a positive relative level, got {}", self.obs_noise),
            ));
        }
        if !(self.tau.is_finite() && self.tau > 1.0) {
            return Err((
                "enkf.tau",
                format!("the safeguard must be above 1, got {}", self.tau),
            ));
        }
        if !(self.inflation.is_finite() && self.inflation >= 1.0) {
            return Err((
                "enkf.inflation",
                format!("must be ≥ 1, got {}", self.inflation),
            ));
        }
        if !(self.log_sd.is_finite() && self.log_sd > 0.0) {
            return Err(("enkf.log_sd", "must be positive".into()));
        }
        if self.cycles == 0 || self.cycles > crate::limits::ENKF_CYCLES {
            return Err((
                "enkf.cycles",
                format!("must be in 1..={}", crate::limits::ENKF_CYCLES),
            ));
        }
        if self.every == 0 {
            return Err(("enkf.every", "must be at least 1".into()));
        }
        Ok(())
    }
}

/// Ensemble mean and sd of the free log-parameters at one time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnkfSnapshot {
    /// Assimilation step.
    pub step: usize,
    /// exp(mean log θ) of each free parameter.
    pub mean: Vec<f64>,
    /// sd of log θ (≈ relative sd) of each free parameter.
    pub sd: Vec<f64>,
}

/// The outcome of a filter run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnkfOutcome {
    /// The ensemble mean.
    pub estimate: ParameterSet,
    /// The free parameters (indices) the snapshots describe.
    pub free: Vec<usize>,
    /// Final sd of log θ per free parameter.
    pub sd: Vec<f64>,
    /// Mean and sd over time (every tenth of a cycle and at the end).
    pub history: Vec<EnkfSnapshot>,
    /// Member-steps, counted as forward runs: N·(spin-up cycles + assimilated cycles).
    pub evaluations: usize,
    pub forecast_seconds: f64,
    pub analysis_seconds: f64,
    /// Members whose spin-up diverged (replaced by copies of the guess).
    pub diverged_members: usize,
}

fn mean_sd(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = v.clone().count() as f64;
    let m = v.clone().sum::<f64>() / n;
    let var = v.map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, var.sqrt())
}

/// Runs the filter for guess `g` from `start`: [`Filter::init`] (the initial ensemble and
/// its spin-up), then per step of the assimilation a [`Filter::forecast`] and, every
/// `every`-th step, a [`Filter::analyse`].
#[allow(clippy::too_many_arguments)]
pub fn run(
    objective: &Objective,
    sim: &SimConfig,
    bounds: &Bounds,
    config: &EnkfConfig,
    start: &ParameterSet,
    seed: u64,
    g: u32,
    threads: usize,
    cancel: Option<&std::sync::atomic::AtomicBool>,
) -> EnkfOutcome {
    let mut f = Filter::init(objective, sim, bounds, config, start, seed, g, threads);
    let n = f.act.steps_per_cycle();
    let steps = config.cycles * n;
    let mut history = vec![f.snapshot(0)];
    let (mut t_forecast, mut t_analysis) = (0.0, 0.0);
    for k in 0..steps {
        if cancel.is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed)) {
            break;
        }
        let t0 = Instant::now();
        let analyse = (k + 1) % config.every == 0;
        f.forecast(k, analyse, threads);
        t_forecast += t0.elapsed().as_secs_f64();
        if !analyse {
            continue;
        }
        let t1 = Instant::now();
        let analysed = f.analyse(k);
        t_analysis += t1.elapsed().as_secs_f64();
        // A degenerate ensemble skips its analysis, and its snapshot.
        if analysed && ((k + 1) % (n / 10).max(1) == 0 || k + 1 == steps) {
            history.push(f.snapshot(k + 1));
        }
    }
    let last = history.last().cloned().expect("the initial snapshot");
    EnkfOutcome {
        estimate: f.estimate(),
        sd: last.sd,
        history,
        evaluations: f.members() * (sim.cycles as usize + config.cycles),
        forecast_seconds: t_forecast,
        analysis_seconds: t_analysis,
        diverged_members: f.diverged_members,
        free: f.space.free,
    }
}

/// The initial ensemble of free log-parameters around the guess: the paper's spread, or
/// log-normal (the prior's sd when the job has a prior).
fn initial_ensemble(
    objective: &Objective,
    config: &EnkfConfig,
    space: &Space,
    seed: u64,
    g: u32,
    dt: f64,
) -> Vec<Vec<f64>> {
    let mut rng = seeds::rng(seed, seeds::ENKF + ((g as u64) << 20));
    let start = &space.start;
    (0..config.members)
        .map(|_| {
            space
                .free
                .iter()
                .map(|&i| {
                    let base = start.get(i);
                    let v = match config.spread {
                        Spread::Paper => {
                            let u: f64 = rng.random();
                            let e: f64 = StandardNormal.sample(&mut rng);
                            base * (1.0 + 0.05 * u + 0.5 * dt * e)
                        }
                        Spread::Lognormal => {
                            // The prior's spread when the job has one.
                            let sd = objective.prior.as_ref().map_or(config.log_sd, |p| p.sd[i]);
                            let e: f64 = StandardNormal.sample(&mut rng);
                            base * (sd * e).exp()
                        }
                    };
                    v.max(f64::MIN_POSITIVE)
                        .ln()
                        .clamp(space.lo[i], space.hi[i])
                })
                .collect()
        })
        .collect()
}

/// Where the members live: the free parameters' log-bounds around the guess.
struct Space {
    start: ParameterSet,
    free: Vec<usize>,
    lo: Vec<f64>,
    hi: Vec<f64>,
}

impl Space {
    /// The guess with its free parameters set from the log-values `t` (clamped).
    fn full(&self, t: &[f64]) -> ParameterSet {
        let mut ps = self.start;
        for (j, &i) in self.free.iter().enumerate() {
            ps.set(i, t[j].clamp(self.lo[i], self.hi[i]).exp())
                .expect("exp is positive");
        }
        ps
    }
}

/// The filter between two steps: every member's states and log-parameters, its random
/// stream, and its predicted observations.
struct Filter<'a> {
    objective: &'a Objective,
    config: &'a EnkfConfig,
    space: Space,
    dt: f64,
    act: ActivationTable,
    /// Free log-parameters per member.
    theta: Vec<Vec<f64>>,
    /// Model states per member.
    states: Vec<[f64; NUM_STATES]>,
    /// One random stream per member, so that draws do not depend on threads.
    rngs: Vec<ChaCha8Rng>,
    /// Each member's observed outputs after the last forecast that preceded an analysis.
    predicted: Vec<Vec<f64>>,
    /// The observation noise sd per observed tracing.
    obs_sd: Vec<f64>,
    diverged_members: usize,
}

impl<'a> Filter<'a> {
    /// The initial ensemble around `start`, each member spun up with its own parameters
    /// (its final state starts the assimilation; a member that diverged restarts from the
    /// guess).
    #[allow(clippy::too_many_arguments)]
    fn init(
        objective: &'a Objective,
        sim: &SimConfig,
        bounds: &Bounds,
        config: &'a EnkfConfig,
        start: &ParameterSet,
        seed: u64,
        g: u32,
        threads: usize,
    ) -> Self {
        let n_members = config.members;
        let space = Space {
            start: *start,
            free: bounds.free.clone(),
            lo: bounds.log_lo(),
            hi: bounds.log_hi(),
        };
        let dt = sim.dt;
        let mut theta = initial_ensemble(objective, config, &space, seed, g, dt);
        let simulator = Simulator::new(SimConfig {
            record: crate::Record::LastCycle,
            ..*sim
        })
        .expect("validated settings");
        let sets: Vec<ParameterSet> = theta.iter().map(|t| space.full(t)).collect();
        let spun = crate::fit::evaluator::map_runs(&simulator, &sets, threads, &|t| t.final_state);
        let guess_state = simulator
            .run(start)
            .map(|t| t.final_state)
            .unwrap_or_else(|_| initial_state());
        let mut diverged_members = 0;
        let states: Vec<[f64; NUM_STATES]> = spun
            .into_iter()
            .enumerate()
            .map(|(k, r)| match r {
                Ok(x) => x,
                Err(_) => {
                    diverged_members += 1;
                    theta[k] = space.free.iter().map(|&i| start.get(i).ln()).collect();
                    guess_state
                }
            })
            .collect();
        // The job's noise level σ per tracing when it has one, else `obs_noise`, relative
        // to the largest value of the tracing's target.
        let obs = &objective.targets;
        let obs_sd: Vec<f64> = obs
            .values
            .iter()
            .map(|c| c.iter().fold(0.0f64, |a, v| a.max(v.abs())).max(1e-9))
            .enumerate()
            .map(|(q, s)| objective.sigma.as_ref().map_or(config.obs_noise, |v| v[q]) * s)
            .collect();
        let rngs: Vec<ChaCha8Rng> = (0..n_members)
            .map(|k| seeds::rng(seed, seeds::ENKF + ((g as u64) << 20) + 1 + k as u64))
            .collect();
        Self {
            objective,
            config,
            space,
            dt,
            act: simulator.activation().clone(),
            theta,
            states,
            rngs,
            predicted: vec![vec![0.0; obs.observed.len()]; n_members],
            obs_sd,
            diverged_members,
        }
    }

    fn members(&self) -> usize {
        self.theta.len()
    }

    /// Step `k` of every member (Euler and Heun from the same state, the innovation noise
    /// from their difference), members in parallel in contiguous shares; before an
    /// analysis, each member's observed outputs too.
    fn forecast(&mut self, k: usize, analyse: bool, threads: usize) {
        let j = k % self.act.steps_per_cycle();
        let (a0, a1) = (self.act.at(j), self.act.at(j + 1));
        let Self {
            objective,
            config,
            space,
            dt,
            theta,
            states,
            rngs,
            predicted,
            ..
        } = self;
        let (dt, observed) = (*dt, &objective.targets.observed);
        let forecast = |states: &mut [[f64; NUM_STATES]],
                        theta: &[Vec<f64>],
                        rngs: &mut [ChaCha8Rng],
                        pred: &mut [Vec<f64>]| {
            let mut y = [0.0; NUM_OUTPUTS];
            for (((x, t), r), py) in states
                .iter_mut()
                .zip(theta)
                .zip(rngs.iter_mut())
                .zip(pred.iter_mut())
            {
                let model = Model::new(&space.full(t), dt);
                let mut euler = *x;
                euler_step(&model, &mut euler, a0, &mut y);
                let mut heun = *x;
                heun_step(&model, &mut heun, a0, a1, &mut y);
                for i in 0..NUM_STATES {
                    let gamma = heun[i] - euler[i];
                    let z: f64 = StandardNormal.sample(r);
                    x[i] = euler[i] + config.tau * gamma.abs() * z;
                    if !x[i].is_finite() {
                        x[i] = heun[i];
                    }
                }
                crate::model::clamp_valves(x);
                if analyse {
                    let outs = model.outputs(x, a1.0, a1.1);
                    for (q, &i) in observed.iter().enumerate() {
                        py[q] = if i < NUM_STATES {
                            x[i]
                        } else {
                            outs[i - NUM_STATES]
                        };
                    }
                }
            }
        };
        let per = states.len().div_ceil(threads.max(1));
        if threads <= 1 {
            forecast(states, theta, rngs, predicted);
        } else {
            std::thread::scope(|s| {
                for (((st, th), rn), pr) in states
                    .chunks_mut(per)
                    .zip(theta.chunks(per))
                    .zip(rngs.chunks_mut(per))
                    .zip(predicted.chunks_mut(per))
                {
                    let f = &forecast;
                    s.spawn(move || f(st, th, rn, pr));
                }
            });
        }
    }

    /// The analysis after step `k`, with perturbed observations of the target at the
    /// phase reached: Z (d×N) augmented states, Y (m×N) predicted observations, the gain
    /// in the N×m form. False when the ensemble is degenerate (the analysis is skipped).
    fn analyse(&mut self, k: usize) -> bool {
        let n_members = self.members();
        let n = self.act.steps_per_cycle();
        let obs = &self.objective.targets;
        let m = obs.observed.len();
        let p = self.space.free.len();
        let d = NUM_STATES + p;
        let j = k % n;
        let target: Vec<f64> = (0..m).map(|q| obs.values[q][(j + 1) % n]).collect();
        let mut zmat = DMatrix::<f64>::zeros(d, n_members);
        let mut ymat = DMatrix::<f64>::zeros(m, n_members);
        for c in 0..n_members {
            for i in 0..NUM_STATES {
                zmat[(i, c)] = self.states[c][i];
            }
            for jj in 0..p {
                zmat[(NUM_STATES + jj, c)] = self.theta[c][jj];
            }
            for q in 0..m {
                ymat[(q, c)] = self.predicted[c][q];
            }
        }
        let zmean = zmat.column_mean();
        let ymean = ymat.column_mean();
        let mut za = zmat.clone();
        let mut ya = ymat.clone();
        for c in 0..n_members {
            let mut col = za.column_mut(c);
            col -= &zmean;
            let mut col = ya.column_mut(c);
            col -= &ymean;
        }
        let inflation = self.config.inflation;
        if inflation > 1.0 {
            za *= inflation;
            ya *= inflation;
            for c in 0..n_members {
                let z = za.column(c) + &zmean;
                zmat.set_column(c, &z);
                let y = ya.column(c) + &ymean;
                ymat.set_column(c, &y);
            }
        }
        let norm = 1.0 / (n_members as f64 - 1.0);
        let pzy = &za * ya.transpose() * norm; // d×m
        let mut pyy = &ya * ya.transpose() * norm; // m×m
        let obs_sd = &self.obs_sd;
        for q in 0..m {
            pyy[(q, q)] += obs_sd[q] * obs_sd[q];
        }
        let Some(chol) = pyy.cholesky() else {
            return false;
        };
        // Innovations with perturbed observations, drawn member by member.
        let mut innov = DMatrix::<f64>::zeros(m, n_members);
        for c in 0..n_members {
            for q in 0..m {
                let e: f64 = StandardNormal.sample(&mut self.rngs[c]);
                innov[(q, c)] = target[q] + obs_sd[q] * e - ymat[(q, c)];
            }
        }
        let w = chol.solve(&innov); // m×N
        let update = pzy * w; // d×N
        let Space { free, lo, hi, .. } = &self.space;
        for c in 0..n_members {
            for i in 0..NUM_STATES {
                let v = zmat[(i, c)] + update[(i, c)];
                if v.is_finite() {
                    self.states[c][i] = v;
                }
            }
            crate::model::clamp_valves(&mut self.states[c]);
            for (jj, &i) in free.iter().enumerate() {
                let v = zmat[(NUM_STATES + jj, c)] + update[(NUM_STATES + jj, c)];
                if v.is_finite() {
                    self.theta[c][jj] = v.clamp(lo[i], hi[i]);
                }
            }
        }
        true
    }

    /// Ensemble mean and sd of the free log-parameters.
    fn snapshot(&self, step: usize) -> EnkfSnapshot {
        let p = self.space.free.len();
        let (mut mean, mut sd) = (Vec::with_capacity(p), Vec::with_capacity(p));
        for j in 0..p {
            let (mu, s) = mean_sd(self.theta.iter().map(|t| t[j]));
            mean.push(mu.exp());
            sd.push(s);
        }
        EnkfSnapshot { step, mean, sd }
    }

    /// The guess with each free parameter at the ensemble's mean.
    fn estimate(&self) -> ParameterSet {
        let Space {
            start,
            free,
            lo,
            hi,
        } = &self.space;
        let mut estimate = *start;
        for (jj, &i) in free.iter().enumerate() {
            let (mu, _) = mean_sd(self.theta.iter().map(|t| t[jj]));
            estimate
                .set(i, mu.clamp(lo[i], hi[i]).exp())
                .expect("positive");
        }
        estimate
    }
}
