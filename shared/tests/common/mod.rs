//! Builders the library's integration tests share: a synthetic patient's parameter file,
//! parameter sets stepped in ln p, and central differences of residuals. Each test file uses
//! a part of it.
#![allow(dead_code)]

use fetalfarm_shared::{ParameterSet, Record, SimConfig, Tracings, model};

/// The `[parameters]` table of a truth file that gives every parameter of `ps` exactly.
pub fn truth_toml(ps: &ParameterSet) -> String {
    let mut s = String::from("[parameters]\n");
    for (k, v) in ps.to_map() {
        s.push_str(&format!("{k} = {v:?}\n"));
    }
    s
}

/// `ps` with parameter `i` multiplied by e^`step`: a step of `step` in ln p_i.
pub fn log_stepped(ps: &ParameterSet, i: usize, step: f64) -> ParameterSet {
    let mut q = *ps;
    q.set(i, ps.get(i) * step.exp()).unwrap();
    q
}

/// The derivative of `residuals` in ln p_i at `at` by central differences with step `h`.
pub fn central_difference(
    residuals: impl Fn(&ParameterSet) -> Vec<f64>,
    at: &ParameterSet,
    i: usize,
    h: f64,
) -> Vec<f64> {
    let up = residuals(&log_stepped(at, i, h));
    let down = residuals(&log_stepped(at, i, -h));
    up.iter()
        .zip(&down)
        .map(|(a, b)| (a - b) / (2.0 * h))
        .collect()
}

/// A run of `ps` at `hr` bpm over 21 cycles, every cycle recorded: recordings are taken
/// from its later cycles, about the periodic state whose 20th cycle a fit compares.
pub fn long_run(ps: &ParameterSet, hr: f64) -> Tracings {
    model::simulate(
        ps,
        &SimConfig {
            heart_rate: Some(hr),
            cycles: 21,
            record: Record::AllCycles,
            ..SimConfig::default()
        },
    )
    .unwrap()
}

/// The sample times of a run, s.
pub fn times(run: &Tracings) -> Vec<f64> {
    (0..run.samples).map(|k| run.time(k)).collect()
}

/// A long stretch of the fetus in steady state: the periodic orbit of `ps` at `hr` bpm, at a
/// quarter of the periodic solver's step (RK4, converged to 10⁻¹⁰), repeated over 21 cycles.
/// Recordings taken from it are what a scanner sees of a fetus beating for months: the
/// continuous model's cycle, not any scheme's transient.
pub struct SteadyRun {
    /// The sample times, s.
    pub t: Vec<f64>,
    series: Vec<Vec<f64>>,
}

impl SteadyRun {
    /// The samples of tracing `i`.
    pub fn series(&self, i: usize) -> &[f64] {
        &self.series[i]
    }
}

pub fn steady_run(ps: &ParameterSet, hr: f64) -> SteadyRun {
    use fetalfarm_shared::{NUM_TRACINGS, Periodic, Simulator};
    let config = SimConfig {
        dt: model::PERIODIC_DT / 4.0,
        integrator: model::PERIODIC_INTEGRATOR,
        heart_rate: Some(hr),
        ..SimConfig::periodic(Periodic {
            tolerance: 1e-10,
            max_cycles: 2000,
        })
    };
    let orbit = Simulator::new(config).unwrap().run(ps).unwrap();
    let n = orbit.samples_per_cycle;
    let cycles = 21;
    SteadyRun {
        t: (0..cycles * n).map(|k| k as f64 * config.dt).collect(),
        series: (0..NUM_TRACINGS)
            .map(|i| orbit.last_cycle(i).repeat(cycles))
            .collect(),
    }
}

/// [`long_run`] (the paper's scheme from the fixed initial state) as a [`SteadyRun`]'s
/// stretch: recordings for a fit under `solver = "paper"`, whose model it is exactly.
pub fn paper_run(ps: &ParameterSet, hr: f64) -> SteadyRun {
    let run = long_run(ps, hr);
    SteadyRun {
        t: times(&run),
        series: (0..fetalfarm_shared::NUM_TRACINGS)
            .map(|i| run.series(i).to_vec())
            .collect(),
    }
}
