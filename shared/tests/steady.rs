//! The fetus in steady state, fitted with the defaults: noise-free case-B tracings of a
//! patient that is not the reference fetus, made as its periodic orbit at a step 4 times
//! finer than the tool's (RK4, converged to 10⁻¹⁰), given as a targets CSV of every fine
//! sample as a user would give measured tracings; the default job (periodic solver, PSI+LM)
//! recovers the 12 key parameters within 0.5% on average (docs/MODEL.md, "Fitting the fetus
//! in steady state", where `examples/steady_truth.rs` measures more patients).

mod common;

use common::truth_toml;
use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::seeds;
use fetalfarm_shared::methods::study::run_study;
use fetalfarm_shared::model::params::KEY_PARAMS;
use fetalfarm_shared::model::{PERIODIC_DT, PERIODIC_INTEGRATOR};
use fetalfarm_shared::*;
use rand::Rng;

/// Every parameter of the reference moved by a factor e^u, u uniform in ±ln 1.3, from the
/// stream of `seed`.
fn patient(seed: u64) -> ParameterSet {
    let mut rng = seeds::rng(seed, seeds::PATIENT + 11);
    let mut ps = ParameterSet::reference();
    for i in 0..NUM_PARAMS {
        let u: f64 = rng.random_range(-1.0..1.0);
        ps.set(i, ps.get(i) * (u * 1.3f64.ln()).exp()).unwrap();
    }
    ps
}

/// The periodic orbit of `ps` at a quarter of the solver's step, as a targets CSV.
fn fine_orbit_csv(ps: &ParameterSet) -> String {
    let config = SimConfig {
        dt: PERIODIC_DT / 4.0,
        integrator: PERIODIC_INTEGRATOR,
        ..SimConfig::periodic(Periodic {
            tolerance: 1e-10,
            max_cycles: 2000,
        })
    };
    let t = Simulator::new(config).unwrap().run(ps).unwrap();
    let mut csv = format!("t,{}\n", TRACING_NAMES.join(","));
    for k in 0..t.samples_per_cycle {
        let row: Vec<String> = (0..NUM_TRACINGS)
            .map(|i| format!("{:?}", t.last_cycle(i)[k]))
            .collect();
        csv.push_str(&format!("{:?},{}\n", k as f64 * config.dt, row.join(",")));
    }
    csv
}

#[test]
fn a_fine_step_steady_state_patient_is_recovered_with_the_defaults() {
    let ps = patient(5);
    let spec = JobSpec {
        case: Some("B".into()),
        targets: Some("targets.csv".into()),
        truth: Some("truth.toml".into()),
        guesses: 1,
        ..JobSpec::default()
    };
    let job = spec
        .resolve_with(Some(&truth_toml(&ps)), Some(&fine_orbit_csv(&ps)))
        .unwrap();
    assert_eq!(job.sim.solver.name(), "periodic", "the default solver");
    let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
    let runs = run_study(&job, &ev, &|_| {});
    let last = runs.iter().find(|r| r.method == job.method).unwrap();
    let errors: Vec<f64> = KEY_PARAMS
        .iter()
        .map(|&i| (last.estimate.get(i) / ps.get(i) - 1.0).abs())
        .collect();
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    assert!(
        mean <= 0.005,
        "key-12 mean |error| {:.3}% (each: {:?})",
        100.0 * mean,
        errors
    );
}
