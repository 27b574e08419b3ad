//! The exact (dual-number) Jacobian against finite differences, and its invariances.

mod common;

use common::central_difference;
use fetalfarm_shared::fit::jacobian::{
    CHUNK, Jacobian, dual_jacobian_on, exact_jacobian, jacobian_on, orbit_jacobian_on,
};
use fetalfarm_shared::fit::objective::{Metric, Objective, Targets};
use fetalfarm_shared::fit::patients::growth_restricted;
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

/// Case B's tracings of the growth-restricted fetus run with `config`.
fn restricted_targets(config: &SimConfig) -> Targets {
    let set = ObservationSet::from_case("B").unwrap();
    Targets::synthetic(&restricted_fetus(), &set, config).unwrap()
}

fn objective(metric: Metric) -> Objective {
    Objective::new(restricted_targets(&SimConfig::default()), metric)
}

/// Parameter indices by name.
fn indices(names: &[&str]) -> Vec<usize> {
    names.iter().map(|n| index_of(n).unwrap()).collect()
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
        let fd = central_difference(|q| obj.residuals(&sim.run(q).unwrap()), &at, i, 1e-6);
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

/// `jacobian(sim, free, threads)` on every kernel and each of `threads` is the default
/// kernel's on one thread, bit for bit, and a column alone in its pass is the same as beside
/// others.
fn assert_the_same_everywhere(
    what: &str,
    free: &[usize],
    threads: &[usize],
    jacobian: impl Fn(&Simulator, &[usize], usize) -> Jacobian,
) {
    let base = jacobian(&Simulator::new(SimConfig::default()).unwrap(), free, 1);
    for kernel in Kernel::supported() {
        let sim = Simulator::new(SimConfig::default())
            .unwrap()
            .with_kernel(kernel)
            .unwrap();
        for &t in threads {
            let j = jacobian(&sim, free, t);
            assert_eq!(j, base, "{what}: kernel {kernel}, {t} threads");
        }
        let single = jacobian(&sim, &free[3..4], 1);
        assert_eq!(
            single.columns[0], base.columns[3],
            "{what}: kernel {kernel}"
        );
    }
}

#[test]
fn exact_jacobian_is_the_same_on_any_threads_kernel_and_chunking() {
    let obj = objective(Metric::L2);
    let at = trial_point();
    let free = indices(&[
        "R_PLAC", "C_PLAC", "K_FO", "beta_FO", "E_sysL", "R_DV", "K_DV", "L_Li", "R_vL", "C_aR",
        "U_LO",
    ]);
    assert!(free.len() > CHUNK, "more than one pass");
    assert_the_same_everywhere("exact", &free, &[1, 2, 3], |sim, free, threads| {
        jacobian_on(&obj, sim, &at, free, threads).unwrap()
    });
    // The orbit's Jacobian likewise.
    assert_the_same_everywhere("orbit", &free, &[1, 2], |sim, free, threads| {
        orbit_jacobian_on(&obj, sim, &at, free, threads).unwrap()
    });
}

/// The largest relative column difference between two Jacobians (relative to the column's
/// size, or to 10⁻³ for the columns the tracings hardly see), and its parameter.
fn worst_column(a: &[Vec<f64>], b: &[Vec<f64>], free: &[usize]) -> (f64, &'static str) {
    let mut worst = (0.0, "");
    for ((ca, cb), &i) in a.iter().zip(b).zip(free) {
        let diff: Vec<f64> = ca.iter().zip(cb).map(|(x, y)| x - y).collect();
        let rel = norm(&diff) / norm(cb).max(1e-3);
        if rel > worst.0 {
            worst = (rel, PARAM_NAMES[i]);
        }
    }
    worst
}

/// Cycles after which the default run's transient is gone: the cycle map's largest
/// eigenvalues below 1 are ≈ 0.86, and 0.86¹¹⁹ ≈ 2·10⁻⁸.
const SETTLED_CYCLES: u32 = 120;

fn settled() -> SimConfig {
    SimConfig {
        cycles: SETTLED_CYCLES,
        ..SimConfig::default()
    }
}

/// Three objectives and points: a growth-restricted fetus's trial point (L2 and FFT), and
/// two drawn patients at their truth.
fn orbit_cases(config: &SimConfig) -> Vec<(String, Objective, ParameterSet)> {
    let set = ObservationSet::from_case("B").unwrap();
    let targets = restricted_targets(config);
    let mut cases = vec![
        (
            "growth-restricted fetus, trial point, L2".to_string(),
            Objective::new(targets.clone(), Metric::L2),
            trial_point(),
        ),
        (
            "growth-restricted fetus, trial point, FFT".to_string(),
            Objective::new(targets, Metric::Fft),
            trial_point(),
        ),
    ];
    for seed in [3, 11] {
        let patient = growth_restricted(seed);
        let targets = Targets::synthetic(&patient, &set, config).unwrap();
        cases.push((
            format!("growth_restricted({seed}) at the truth"),
            Objective::new(targets, Metric::L2),
            patient,
        ));
    }
    cases
}

/// The orbit's Jacobian and the run's exact one of each of [`orbit_cases`] with `config`, in
/// the free parameters `free`; their residuals are the same, bit for bit.
fn orbit_and_run_jacobians(
    config: &SimConfig,
    free: &[usize],
) -> Vec<(String, Jacobian, Jacobian)> {
    let sim = Simulator::new(*config).unwrap();
    orbit_cases(config)
        .into_iter()
        .map(|(name, obj, at)| {
            let orbit = orbit_jacobian_on(&obj, &sim, &at, free, 2).unwrap();
            let run = jacobian_on(&obj, &sim, &at, free, 2).unwrap();
            assert_eq!(orbit.residuals, run.residuals, "{name}: the same residuals");
            (name, orbit, run)
        })
        .collect()
}

/// Relative differences of each column (as [`worst_column`]), sorted, largest first.
fn column_differences(a: &[Vec<f64>], b: &[Vec<f64>], free: &[usize]) -> Vec<(f64, &'static str)> {
    let mut all: Vec<(f64, &'static str)> = (0..free.len())
        .map(|j| worst_column(&a[j..j + 1], &b[j..j + 1], &free[j..j + 1]))
        .collect();
    all.sort_by(|x, y| y.0.total_cmp(&x.0));
    all
}

/// On a run long enough to have settled on its periodic orbit, the orbit's Jacobian (one
/// cycle's dual passes and the bordered orbit system) is the run's exact derivative, up to
/// the sensitivity of what is left of the transient.
#[test]
fn the_orbit_jacobian_is_the_settled_runs_derivative() {
    let free: Vec<usize> = (0..NUM_PARAMS).collect();
    for (name, orbit, run) in orbit_and_run_jacobians(&settled(), &free) {
        let (rel, which) = worst_column(&orbit.columns, &run.columns, &free);
        eprintln!("{name}: largest column difference {rel:.1e} ({which})");
        // What is left after 119 cycles: 0.86¹¹⁹ ≈ 2·10⁻⁸, amplified by the transient's
        // own sensitivity (∝ the cycle count) — 3·10⁻⁶ at most here, against 0.4 after 19.
        assert!(rel < 5e-5, "{name}: column {which} off by {rel:.2e}");
    }
}

/// After the default 20 cycles the run has not settled (0.86¹⁹ ≈ 6% of the start's offset
/// is left), and the orbit's Jacobian differs from the run's by the sensitivity of that
/// transient: little for most columns, most for the parameters of the slowest modes (the
/// placental and lower-body compliances). docs/MODEL.md quotes these figures.
#[test]
fn after_twenty_cycles_the_orbit_jacobian_differs_by_the_transient() {
    let free: Vec<usize> = (0..NUM_PARAMS).collect();
    for (name, orbit, run) in orbit_and_run_jacobians(&SimConfig::default(), &free) {
        let all = column_differences(&orbit.columns, &run.columns, &free);
        let median = all[all.len() / 2].0;
        eprintln!(
            "{name}: median column {median:.1e}, largest {:?}",
            &all[..4]
        );
        assert!(median < 1e-2, "{name}: median column off by {median:.2e}");
        assert!(
            all[0].0 < 0.6,
            "{name}: column {} off by {:.2e}",
            all[0].1,
            all[0].0
        );
        assert!(all[0].0 > 1e-2, "{name}: the transient is visible");
    }
}

/// A run of one cycle has no transient: its start is the fixed initial state, and the
/// shooting Jacobian is the whole run's, bit for bit with the dual passes (the same
/// arithmetic; the tangent-linear pass agrees to rounding, tested above).
#[test]
fn one_cycle_runs_take_the_whole_runs_derivative() {
    let config = SimConfig {
        cycles: 1,
        ..SimConfig::default()
    };
    let sim = Simulator::new(config).unwrap();
    let obj = Objective::new(restricted_targets(&config), Metric::L2);
    let free: Vec<usize> = (0..NUM_PARAMS).step_by(5).collect();
    let at = trial_point();
    assert_eq!(
        orbit_jacobian_on(&obj, &sim, &at, &free, 1).unwrap(),
        dual_jacobian_on(&obj, &sim, &at, &free, 1).unwrap()
    );
}

/// The premise of the bordered orbit system: every step conserves the blood volume
/// Σ C·p + ΣV (to rounding), so the volume's gradient c is a left eigenvector of the one-cycle
/// map's Jacobian M with eigenvalue 1 (cᵀM = cᵀ), and a settled run's last cycle ends where
/// it started.
#[test]
fn the_cycle_map_conserves_volume() {
    use fetalfarm_shared::model::dual::Dual;
    use fetalfarm_shared::model::tracings::{NUM_STATES, tr};
    use fetalfarm_shared::model::{COMPARTMENTS, Seed, blood_volume, initial_state};
    let sim = Simulator::new(settled()).unwrap();
    for at in [trial_point(), growth_restricted(7)] {
        let x_s = sim.state_before_last_cycle(&at).unwrap();
        let v0 = blood_volume(&at, &initial_state());
        let vs = blood_volume(&at, &x_s);
        assert!((vs - v0).abs() < 1e-12 * v0, "volume {v0} → {vs}");
        let mut c = [0.0; NUM_STATES];
        for &(s, ci) in &COMPARTMENTS {
            c[s] = at.get(ci);
        }
        for s in [tr::V_LV, tr::V_LA, tr::V_RV, tr::V_RA] {
            c[s] = 1.0;
        }
        let mut m = vec![[0.0; NUM_STATES]; NUM_STATES];
        let mut x_end = [0.0; NUM_STATES];
        for first in (0..NUM_STATES).step_by(CHUNK) {
            let seeds: Vec<Seed> = (first..(first + CHUNK).min(NUM_STATES))
                .map(Seed::State)
                .collect();
            let (_, end): (_, [Dual<CHUNK>; NUM_STATES]) =
                sim.last_cycle_dual(&at, &seeds, &x_s, &[0]).unwrap();
            for (slot, &seed) in seeds.iter().enumerate() {
                let Seed::State(k) = seed else { unreachable!() };
                m[k] = std::array::from_fn(|i| end[i].t[slot]);
            }
            x_end = std::array::from_fn(|i| end[i].v);
        }
        // The cycle's end is (nearly) its start: the run has settled.
        let drift = (0..NUM_STATES)
            .map(|i| (x_end[i] - x_s[i]).abs() / x_s[i].abs().max(1.0))
            .fold(0.0, f64::max);
        assert!(drift < 1e-6, "the last cycle drifts by {drift:.1e}");
        for (k, col) in m.iter().enumerate() {
            let ctm: f64 = (0..NUM_STATES).map(|i| c[i] * col[i]).sum();
            assert!(
                (ctm - c[k]).abs() < 1e-9 * (1.0 + c[k].abs()),
                "cᵀM − cᵀ = {:.2e} at {}",
                ctm - c[k],
                TRACING_NAMES[k]
            );
        }
    }
}

/// With a noise model and a prior the Jacobian has the prior's rows too: the data rows
/// scaled by 1/σ, and 1/s on each free parameter's own prior row.
#[test]
fn exact_jacobian_carries_the_noise_weights_and_the_prior_rows() {
    use fetalfarm_shared::fit::prior::Prior;
    let targets = restricted_targets(&SimConfig::default());
    let free = indices(&["R_PLAC", "C_PLAC", "E_diaL", "R_DV", "K_DV"]);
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
        let fd = central_difference(|q| obj.residuals_at(q, &sim.run(q).unwrap()), &at, i, 1e-6);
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

/// The tangent-linear pass ([`jacobian_on`]) against the dual numbers' passes
/// ([`dual_jacobian_on`]): the same derivative by other arithmetic, so equal to rounding, on
/// every column, for the growth-restricted fetus at a trial point and for a second patient
/// of other proportions, with every parameter free and with a few (a partial vector).
#[test]
fn the_tangent_linear_pass_is_the_dual_numbers_derivative() {
    // A second patient: a hyperdynamic fetus (low resistances, stiffer compliances), not the
    // reference and not a case's truth.
    let mut hyper = ParameterSet::reference();
    for i in 0..NUM_PARAMS {
        let f = match PARAM_NAMES[i].chars().next() {
            Some('R') => 0.8,
            Some('C') => 0.85,
            _ => 1.0 + 0.05 * (((i * 11) % 7) as f64 / 3.0 - 1.0),
        };
        hyper.set(i, hyper.get(i) * f).unwrap();
    }
    let config = SimConfig::default();
    let sim = Simulator::new(config).unwrap();
    let set = ObservationSet::from_case("C").unwrap();
    let hyper_objective = Objective::new(
        Targets::synthetic(&hyper, &set, &config).unwrap(),
        Metric::Fft,
    );
    let all: Vec<usize> = (0..NUM_PARAMS).collect();
    let some = indices(&[
        "K_FO", "beta_FO", "R_DV", "E_sysR", "L_Ri", "C_aL", "U_aRO", "R_LA", "K_DA", "C_IVC",
        "R_vR",
    ]);
    for (what, obj, at) in [
        ("restricted", objective(Metric::L2), trial_point()),
        ("hyperdynamic", hyper_objective, hyper),
    ] {
        for free in [&all, &some] {
            let a = jacobian_on(&obj, &sim, &at, free, 1).unwrap();
            let b = dual_jacobian_on(&obj, &sim, &at, free, 1).unwrap();
            assert_eq!(
                a.residuals, b.residuals,
                "{what}: the plain run's residuals"
            );
            let mut total = 0.0;
            for (j, &i) in free.iter().enumerate() {
                let diff: Vec<f64> = a.columns[j]
                    .iter()
                    .zip(&b.columns[j])
                    .map(|(x, y)| x - y)
                    .collect();
                let size = norm(&b.columns[j]);
                total += size;
                let rel = norm(&diff) / size.max(1e-9);
                assert!(
                    rel < 1e-11,
                    "{what}: column {} off by {rel:.2e}",
                    PARAM_NAMES[i]
                );
            }
            assert!(
                total > 0.1,
                "{what}: a Jacobian of substance, Σ|column| = {total}"
            );
        }
    }
}
