//! Timing of forward runs, shared by `fetalfarm bench` and the criterion benchmark.

use std::time::Instant;

use crate::model::lanes::LANES;
use crate::{ParameterSet, SimConfig, Simulator, model::params::p};

/// What a timing of forward runs measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    /// Forward runs timed.
    pub runs: usize,
    /// Threads that shared them.
    pub threads: usize,
    /// Steps per run.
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

/// Times `runs` default forward runs (20 cycles, last cycle recorded) spread over
/// `threads` threads, each stepping its share in SIMD batches as calibration does; then
/// times `latency_runs` lone runs on one thread.
pub fn bench(runs: usize, threads: usize, latency_runs: usize) -> BenchReport {
    let threads = threads.max(1);
    let runs = runs.max(threads);
    let sim = Simulator::new(SimConfig::default()).expect("the default configuration is valid");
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
                for batch in chunk.chunks(LANES) {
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
    for ps in sets.iter().cycle().take(latency_runs) {
        std::hint::black_box(sim.run(ps).expect("reference-like runs converge"));
    }
    let latency = start.elapsed().as_secs_f64() / latency_runs as f64;
    BenchReport {
        runs,
        threads,
        steps_per_run: sim.total_steps(),
        seconds,
        ms_per_run: seconds * 1e3 / runs as f64,
        runs_per_s: runs as f64 / seconds,
        latency_ms: latency * 1e3,
    }
}
