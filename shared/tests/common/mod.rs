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
