//! The exact (dual-number) Jacobian against finite differences, and its invariances.

use fetalfarm_shared::fit::jacobian::{CHUNK, exact_jacobian, jacobian_on};
use fetalfarm_shared::fit::objective::{Metric, Objective, Targets};
use fetalfarm_shared::model::params::index_of;
use fetalfarm_shared::model::simd::Kernel;
use fetalfarm_shared::*;

/// A growth-restricted fetus: placental resistance doubled, placental compliance down a
/// third, a stiffer, weaker left ventricle. Not the reference fetus, not a case's truth.
fn restricted_fetus() -> ParameterSet {
    let mut ps = ParameterSet::reference();
    for (name, f) in [
        ("R_PLAC", 2.0),
        ("C_PLAC", 0.67),
        ("E_diaL", 1.2),
        ("E_sysL", 0.9),
        ("R_DV", 1.3),
    ] {
        let i = index_of(name).unwrap();
        ps.set(i, ps.get(i) * f).unwrap();
    }
    ps
}

/// A trial point away from the patient: every parameter off by a deterministic ±(0…8)%.
fn trial_point() -> ParameterSet {
    let mut ps = restricted_fetus();
    for i in 0..NUM_PARAMS {
        let f = 1.0 + 0.08 * (((i * 37) % 17) as f64 / 8.0 - 1.0);
        ps.set(i, ps.get(i) * f).unwrap();
    }
    ps
}

fn objective(metric: Metric) -> Objective {
    let set = ObservationSet::from_case("B").unwrap();
    let targets = Targets::synthetic(&restricted_fetus(), &set, &SimConfig::default()).unwrap();
    Objective::new(targets, metric)
}

/// Central differences in ln p with step h.
fn central_column(
    obj: &Objective,
    sim: &Simulator,
    at: &ParameterSet,
    i: usize,
    h: f64,
) -> Vec<f64> {
    let mut up = *at;
    up.set(i, at.get(i) * h.exp()).unwrap();
    let mut down = *at;
    down.set(i, at.get(i) * (-h).exp()).unwrap();
    let ru = obj.residuals(&sim.run(&up).unwrap());
    let rd = obj.residuals(&sim.run(&down).unwrap());
    ru.iter()
        .zip(&rd)
        .map(|(a, b)| (a - b) / (2.0 * h))
        .collect()
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn check_against_central(metric: Metric, tolerance: f64) {
    let obj = objective(metric);
    let sim = Simulator::new(SimConfig::default()).unwrap();
    let at = trial_point();
    let free: Vec<usize> = (0..NUM_PARAMS).collect();
    let jac = exact_jacobian(&obj, &SimConfig::default(), &at, &free, 2).unwrap();
    // The residuals of the dual passes are those of a plain run, bit for bit.
    let plain = obj.residuals(&sim.run(&at).unwrap());
    assert_eq!(jac.residuals, plain);
    let mut worst = (0.0, "");
    let mut total = 0.0;
    for (j, &i) in free.iter().enumerate() {
        let fd = central_column(&obj, &sim, &at, i, 1e-6);
        let diff: Vec<f64> = jac.columns[j].iter().zip(&fd).map(|(a, b)| a - b).collect();
        // Relative to the column's size, or to the Jacobian's typical column for the
        // parameters the tracings hardly see.
        let rel = norm(&diff) / norm(&fd).max(1e-3);
        total += norm(&fd);
        if rel > worst.0 {
            worst = (rel, PARAM_NAMES[i]);
        }
    }
    assert!(total > 1.0, "a Jacobian of substance: Σ|column| = {total}");
    assert!(
        worst.0 < tolerance,
        "{metric:?}: worst column {} off by {:.2e} (relative)",
        worst.1,
        worst.0
    );
}

#[test]
fn exact_jacobian_matches_central_differences_l2() {
    check_against_central(Metric::L2, 1e-3);
}

#[test]
fn exact_jacobian_matches_central_differences_fft() {
    check_against_central(Metric::Fft, 1e-3);
}

#[test]
fn exact_jacobian_is_the_same_on_any_threads_kernel_and_chunking() {
    let obj = objective(Metric::L2);
    let at = trial_point();
    let free: Vec<usize> = [
        "R_PLAC", "C_PLAC", "K_FO", "beta_FO", "E_sysL", "R_DV", "K_DV", "L_Li", "R_vL", "C_aR",
        "U_LO",
    ]
    .iter()
    .map(|n| index_of(n).unwrap())
    .collect();
    assert!(free.len() > CHUNK, "more than one pass");
    let base = jacobian_on(
        &obj,
        &Simulator::new(SimConfig::default()).unwrap(),
        &at,
        &free,
        1,
    )
    .unwrap();
    for kernel in Kernel::supported() {
        let sim = Simulator::new(SimConfig::default())
            .unwrap()
            .with_kernel(kernel)
            .unwrap();
        for threads in [1, 2, 3] {
            let j = jacobian_on(&obj, &sim, &at, &free, threads).unwrap();
            assert_eq!(j, base, "kernel {kernel}, {threads} threads");
        }
        // A column alone in its pass is the same as beside others.
        let single = jacobian_on(&obj, &sim, &at, &free[3..4], 1).unwrap();
        assert_eq!(single.columns[0], base.columns[3], "kernel {kernel}");
    }
}

/// With a noise model and a prior the Jacobian has the prior's rows too: the data rows
/// scaled by 1/σ, and 1/s on each free parameter's own prior row.
#[test]
fn exact_jacobian_carries_the_noise_weights_and_the_prior_rows() {
    use fetalfarm_shared::fit::prior::Prior;
    let set = ObservationSet::from_case("B").unwrap();
    let targets = Targets::synthetic(&restricted_fetus(), &set, &SimConfig::default()).unwrap();
    let free: Vec<usize> = ["R_PLAC", "C_PLAC", "E_diaL", "R_DV", "K_DV"]
        .iter()
        .map(|n| index_of(n).unwrap())
        .collect();
    let prior = Prior::around(&ParameterSet::reference(), 0.5, &free);
    let sigma = vec![0.02; targets.observed.len()];
    let obj = Objective::bayesian(targets, Metric::L2, Some(sigma), Some(prior));
    let sim = Simulator::new(SimConfig::default()).unwrap();
    let at = trial_point();
    let jac = exact_jacobian(&obj, &SimConfig::default(), &at, &free, 2).unwrap();
    let plain = obj.residuals_at(&at, &sim.run(&at).unwrap());
    assert_eq!(jac.residuals, plain);
    assert_eq!(jac.residuals.len(), obj.residual_count());
    let data = obj.data_residual_count();
    for (j, &i) in free.iter().enumerate() {
        let h = 1e-6;
        let mut up = at;
        up.set(i, at.get(i) * f64::exp(h)).unwrap();
        let mut down = at;
        down.set(i, at.get(i) * f64::exp(-h)).unwrap();
        let ru = obj.residuals_at(&up, &sim.run(&up).unwrap());
        let rd = obj.residuals_at(&down, &sim.run(&down).unwrap());
        let fd: Vec<f64> = ru
            .iter()
            .zip(&rd)
            .map(|(a, b)| (a - b) / (2.0 * h))
            .collect();
        let col = &jac.columns[j];
        let diff: Vec<f64> = col[..data]
            .iter()
            .zip(&fd[..data])
            .map(|(a, b)| a - b)
            .collect();
        let rel = norm(&diff) / norm(&fd[..data]).max(1e-3);
        assert!(rel < 1e-3, "{}: data rows off by {rel:.2e}", PARAM_NAMES[i]);
        for (k, (&a, &b)) in col[data..].iter().zip(&fd[data..]).enumerate() {
            let expect = if k == j { 2.0 } else { 0.0 }; // 1/s with s = 0.5
            assert_eq!(a, expect, "prior row {k} of {}", PARAM_NAMES[i]);
            assert!(
                (b - expect).abs() < 1e-6,
                "finite difference {b} on prior row {k}"
            );
        }
    }
}
