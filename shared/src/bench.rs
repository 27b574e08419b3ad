//! Timing of forward runs, shared by `fetalfarm bench` and the criterion benchmark.

use std::time::Instant;

use crate::fit::jacobian::{jacobian_on, orbit_jacobian_on};
use crate::fit::objective::{Metric, Objective, Targets};
use crate::model::simd::Kernel;
use crate::{ObservationSet, ParameterSet, SimConfig, Simulator, model::params::p};

/// What a timing of forward runs measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    /// `paper` or `periodic` (docs/MODEL.md, "Solvers").
    pub solver: &'static str,
    /// Integrator and step of the runs.
    pub integrator: &'static str,
    pub dt: f64,
    /// Under the periodic solver, the mean cycles to the orbit of the lone runs timed;
    /// `null` under the paper's scheme (its `cycles` are fixed).
    pub cycles_to_orbit: Option<f64>,
    /// The SIMD kernel the batches ran on.
    pub kernel: Kernel,
    /// Runs stepped together in one batch on that kernel.
    pub batch: usize,
    /// Forward runs timed.
    pub runs: usize,
    /// Threads that shared them.
    pub threads: usize,
    /// Steps per run (under the periodic solver, at the mean cycles to the orbit).
    pub steps_per_run: usize,
    /// Wall time of all runs, s.
    pub seconds: f64,
    /// Wall time per run: `seconds / runs`, ms.
    pub ms_per_run: f64,
    /// Runs per second of wall time.
    pub runs_per_s: f64,
    /// Time of one run on its own (not batched with others), ms: what a single
    /// `fetalfarm simulate` waits for.
    pub latency_ms: f64,
    /// One exact 72-column Jacobian of case B's residual vector (dual passes on `threads`
    /// threads), ms; the median of `jacobian_repeats`.
    pub jacobian_ms: f64,
    /// The periodic orbit's 72-column Jacobian of the same residuals
    /// (`fit::jacobian::orbit_jacobian_on`: a run to the last cycle, then 13 one-cycle dual
    /// passes), ms; the median of `jacobian_repeats`, timed alternately with `jacobian_ms`.
    pub orbit_jacobian_ms: f64,
    pub jacobian_repeats: usize,
    /// `jacobian_ms / ms_per_run`: the Jacobian's cost in forward runs (the 9-point stencil
    /// costs 576).
    pub jacobian_runs: f64,
    /// `orbit_jacobian_ms / ms_per_run`.
    pub orbit_jacobian_runs: f64,
}

/// `n` distinct parameter sets near the reference (the umbilical resistance varied by up
/// to ±5%), so that no run can be served from a cache.
pub fn sample_sets(n: usize) -> Vec<ParameterSet> {
    let reference = ParameterSet::reference();
    (0..n)
        .map(|i| {
            let mut ps = reference;
            let f = 1.0 + 0.05 * ((i % 101) as f64 / 50.0 - 1.0);
            ps.set(p::R_PLAC, reference.get(p::R_PLAC) * f)
                .expect("a positive resistance");
            ps
        })
        .collect()
}

/// Times `runs` forward runs of `config` (the default: 20 cycles, last cycle recorded)
/// spread over `threads` threads, each stepping its share in SIMD batches as calibration
/// does; then times `latency_runs` lone runs on one thread, then `jacobian_repeats` exact
/// Jacobians (under the periodic solver, the orbit's, which is its exact one).
pub fn bench(
    config: &SimConfig,
    kernel: Kernel,
    runs: usize,
    threads: usize,
    latency_runs: usize,
    jacobian_repeats: usize,
) -> Result<BenchReport, crate::ConfigError> {
    let threads = threads.max(1);
    let runs = runs.max(threads);
    let sim = Simulator::new(*config)?.with_kernel(kernel)?;
    let lanes = sim.batch_lanes();
    let sets = sample_sets(runs);
    // Warm up (page in code and buffers).
    std::hint::black_box(sim.run_batch(&sets[..threads.min(sets.len())]));
    let per_thread = runs.div_ceil(threads);
    let start = Instant::now();
    std::thread::scope(|s| {
        for chunk in sets.chunks(per_thread) {
            let sim = &sim;
            s.spawn(move || {
                // A batch at a time, so that results are dropped as they come.
                for batch in chunk.chunks(lanes) {
                    for r in sim.run_batch(batch) {
                        std::hint::black_box(r.expect("reference-like runs converge"));
                    }
                }
            });
        }
    });
    let seconds = start.elapsed().as_secs_f64();
    let latency_runs = latency_runs.max(1);
    let start = Instant::now();
    let mut cycles = 0u64;
    for ps in sets.iter().cycle().take(latency_runs) {
        let t = std::hint::black_box(sim.run(ps).expect("reference-like runs converge"));
        cycles += t.cycles_to_orbit.map_or(0, u64::from);
    }
    let latency = start.elapsed().as_secs_f64() / latency_runs as f64;
    let cycles_to_orbit = config
        .solver
        .periodic()
        .map(|_| cycles as f64 / latency_runs as f64);
    let jacobian_repeats = jacobian_repeats.max(1);
    let (objective, point) = case_b_problem(config);
    let free: Vec<usize> = (0..crate::NUM_PARAMS).collect();
    // Alternating, so that both see the same load.
    let (mut times, mut orbit): (Vec<f64>, Vec<f64>) = (0..jacobian_repeats)
        .map(|_| {
            let start = Instant::now();
            std::hint::black_box(
                jacobian_on(&objective, &sim, &point, &free, threads)
                    .expect("a reference-like run converges"),
            );
            let exact = start.elapsed().as_secs_f64() * 1e3;
            let start = Instant::now();
            std::hint::black_box(
                orbit_jacobian_on(&objective, &sim, &point, &free, threads)
                    .expect("a reference-like run converges"),
            );
            (exact, start.elapsed().as_secs_f64() * 1e3)
        })
        .unzip();
    times.sort_by(f64::total_cmp);
    orbit.sort_by(f64::total_cmp);
    let jacobian_ms = times[times.len() / 2];
    let orbit_jacobian_ms = orbit[orbit.len() / 2];
    let ms_per_run = seconds * 1e3 / runs as f64;
    let steps_per_run = match cycles_to_orbit {
        None => sim.total_steps(),
        Some(c) => (c * sim.activation().steps_per_cycle() as f64).round() as usize,
    };
    Ok(BenchReport {
        solver: config.solver.name(),
        integrator: config.integrator.name(),
        dt: config.dt,
        cycles_to_orbit,
        kernel: sim.kernel(),
        batch: lanes,
        runs,
        threads,
        steps_per_run,
        seconds,
        ms_per_run,
        runs_per_s: runs as f64 / seconds,
        latency_ms: latency * 1e3,
        jacobian_ms,
        orbit_jacobian_ms,
        jacobian_repeats,
        jacobian_runs: jacobian_ms / ms_per_run,
        orbit_jacobian_runs: orbit_jacobian_ms / ms_per_run,
    })
}

/// Case B's residual vector (the reference fetus seen through its 15 tracings, L2, made by
/// `config`'s solver) and a trial point 5% off the truth in every parameter (alternately up
/// and down), where the Jacobian of an LM iteration would be taken.
pub fn case_b_problem(config: &SimConfig) -> (Objective, ParameterSet) {
    let set = ObservationSet::from_case("B").expect("case B exists");
    let targets = Targets::synthetic(&ParameterSet::reference(), &set, config)
        .expect("the reference fetus converges");
    let mut point = ParameterSet::reference();
    for i in 0..crate::NUM_PARAMS {
        let f = if i % 2 == 0 { 1.05 } else { 0.95 };
        point
            .set(i, point.get(i) * f)
            .expect("a positive value stays positive");
    }
    (Objective::new(targets, Metric::L2), point)
}
