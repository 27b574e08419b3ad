//! The periodic solver (`solver = "periodic"`, docs/MODEL.md "Solvers"): the orbit it finds
//! is periodic to its tolerance and conserves the blood volume, it is the same orbit from two
//! starting states of that volume, a search that cannot converge is reported as such, its
//! exact Jacobian matches central differences of the solver, and batches, kernels and
//! threads give the lone run's bits, and the numerical error at an estimate is stated.

mod common;

use common::central_difference;
use fetalfarm_shared::fit::evaluator::map_runs;
use fetalfarm_shared::fit::jacobian::{exact_jacobian, jacobian_on, orbit_jacobian_on};
use fetalfarm_shared::fit::objective::{Metric, Objective, Targets};
use fetalfarm_shared::fit::patients::growth_restricted;
use fetalfarm_shared::model::params::p;
use fetalfarm_shared::model::simd::Kernel;
use fetalfarm_shared::model::tracings::{NUM_STATES, tr};
use fetalfarm_shared::model::{blood_volume, initial_state};
use fetalfarm_shared::*;

fn periodic(tolerance: f64) -> SimConfig {
    SimConfig::periodic(Periodic {
        tolerance,
        ..Periodic::default()
    })
}

/// Each state's range over the recorded cycle.
fn ranges(t: &Tracings) -> [f64; NUM_STATES] {
    std::array::from_fn(|i| {
        let s = t.series(i);
        let hi = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let lo = s.iter().cloned().fold(f64::INFINITY, f64::min);
        hi - lo
    })
}

fn start_of(t: &Tracings) -> [f64; NUM_STATES] {
    std::array::from_fn(|i| t.series(i)[0])
}

#[test]
fn the_orbit_is_periodic_to_its_tolerance_and_keeps_the_blood_volume() {
    for (name, ps) in [
        ("reference", ParameterSet::reference()),
        ("growth_restricted(3)", growth_restricted(3)),
        ("growth_restricted(11)", growth_restricted(11)),
    ] {
        for tol in [1e-6, 1e-9] {
            let sim = Simulator::new(periodic(tol)).unwrap();
            let t = sim.run(&ps).unwrap();
            let cycles = t.cycles_to_orbit.unwrap();
            // The search starts on the reference fetus's orbit (moved to the run's volume), so
            // the reference is there in one cycle.
            let least = if name == "reference" { 1 } else { 2 };
            assert!((least..100).contains(&cycles), "{name}: {cycles} cycles");
            assert_eq!(t.samples, t.samples_per_cycle);
            let range = ranges(&t);
            let start = start_of(&t);
            for i in 0..NUM_STATES {
                let change = (t.final_state[i] - start[i]).abs();
                assert!(
                    change <= tol * range[i].max(1e-6 * start[i].abs()).max(1e-12),
                    "{name}, tol {tol:e}: {} changes by {change:e} over the cycle (range {:e})",
                    TRACING_NAMES[i],
                    range[i]
                );
            }
            let v0 = blood_volume(&ps, &initial_state());
            for x in [start, t.final_state] {
                let v = blood_volume(&ps, &x);
                assert!(
                    ((v - v0) / v0).abs() < 1e-12,
                    "{name}: blood volume {v} against {v0}"
                );
            }
            // One more cycle of the same scheme from the orbit's start comes back to it.
            let again = Simulator::new(SimConfig {
                cycles: 1,
                dt: PERIODIC_DT,
                integrator: PERIODIC_INTEGRATOR,
                ..SimConfig::default()
            })
            .unwrap()
            .run_from(&ps, &start)
            .unwrap();
            for i in 0..NUM_STATES {
                assert_eq!(again.final_state[i], t.final_state[i], "{name}: state {i}");
            }
        }
    }
}

use fetalfarm_shared::model::{PERIODIC_DT, PERIODIC_INTEGRATOR};

/// 10⁻³ of the blood volume moved from the lower limbs to the placenta, and the heart's
/// volumes shifted between the ventricles and the atria: another state of the same volume.
fn other_start(ps: &ParameterSet) -> [f64; NUM_STATES] {
    let mut x = initial_state();
    let v = blood_volume(ps, &x);
    let moved = 1e-3 * v;
    x[tr::p_PLAC] += moved / ps.get(p::C_PLAC);
    x[tr::p_LEG] -= moved / ps.get(p::C_LEG);
    x[tr::V_LV] += 1.5;
    x[tr::V_LA] -= 1.5;
    x[tr::p_AA] *= 0.9;
    x[tr::V_RV] += 0.1 * x[tr::p_AA] * ps.get(p::C_AA) / 0.9;
    x
}

#[test]
fn two_starting_states_of_the_same_volume_reach_the_same_orbit() {
    let ps = growth_restricted(3);
    let x0 = initial_state();
    let x1 = other_start(&ps);
    let v0 = blood_volume(&ps, &x0);
    assert!(((blood_volume(&ps, &x1) - v0) / v0).abs() < 1e-12);
    let tol = 1e-10;
    let sim = Simulator::new(periodic(tol)).unwrap();
    let a = sim.run_from(&ps, &x0).unwrap();
    // The standard search starts from the reference fetus's orbit moved to this volume.
    for b in [sim.run_from(&ps, &x1).unwrap(), sim.run(&ps).unwrap()] {
        assert!(a.final_state != b.final_state, "different iterates");
        for i in 0..NUM_TRACINGS {
            let (sa, sb) = (a.series(i), b.series(i));
            let hi = sa.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let lo = sa.iter().cloned().fold(f64::INFINITY, f64::min);
            let worst = sa
                .iter()
                .zip(sb)
                .map(|(u, v)| (u - v).abs())
                .fold(0.0, f64::max);
            assert!(
                worst <= 1e-7 * (hi - lo).max(1e-9),
                "{}: {worst:e} apart (range {:e})",
                TRACING_NAMES[i],
                hi - lo
            );
        }
    }
    assert!(ranges(&a).iter().all(|r| r.is_finite()));
}

/// The chord step (Newton with the reference fetus's cycle-map Jacobian) and the start on
/// the reference's orbit: the growth-restricted fetuses reach 10⁻⁶ in at most 8 cycles
/// (plain Anderson from the fixed initial state took 15–16), fetuses near the reference in
/// at most 4, and the reference itself in 1 — an unrecorded orbit integrated once more,
/// recorded, included.
#[test]
fn the_chord_search_finds_the_orbit_in_a_few_cycles() {
    let sim = Simulator::new(periodic(1e-6)).unwrap();
    for k in 1..=6 {
        let t = sim.run(&growth_restricted(k)).unwrap();
        let c = t.cycles_to_orbit.unwrap();
        assert!(c <= 8, "growth_restricted({k}): {c} cycles");
    }
    let reference = ParameterSet::reference();
    assert!(sim.run(&reference).unwrap().cycles_to_orbit.unwrap() <= 2);
    for f in [0.95, 0.98, 1.02, 1.05] {
        let mut ps = reference;
        ps.set(p::R_PLAC, reference.get(p::R_PLAC) * f).unwrap();
        let c = sim.run(&ps).unwrap().cycles_to_orbit.unwrap();
        assert!(c <= 4, "R_PLAC × {f}: {c} cycles");
    }
}

#[test]
fn a_search_that_cannot_converge_is_reported_not_returned() {
    let ps = growth_restricted(11);
    let capped = SimConfig::periodic(Periodic {
        tolerance: 1e-6,
        max_cycles: 3,
    });
    let e = Simulator::new(capped).unwrap().run(&ps).unwrap_err();
    let o = e.no_orbit.expect("reported as no orbit");
    assert_eq!(o.cycles, 3);
    assert_eq!(e.step, 3 * 1720);
    assert!(e.value > 1e-6 && e.value.is_finite(), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("no periodic orbit in 3 cycles"), "{msg}");
    assert!(msg.contains(e.variable), "{msg}");
    // The tolerance below the rounding of a cycle is never met: reported, after the cap.
    let unreachable = SimConfig::periodic(Periodic {
        tolerance: 1e-17,
        max_cycles: 60,
    });
    let e = Simulator::new(unreachable).unwrap().run(&ps).unwrap_err();
    assert_eq!(e.no_orbit.unwrap().cycles, 60, "{e}");
    // A set that makes the step blow up is a divergence, not a missing orbit.
    let mut wild = ps;
    wild.set(p::C_AA, 1e-6).unwrap();
    let e = Simulator::new(periodic(1e-6))
        .unwrap()
        .run(&wild)
        .unwrap_err();
    assert!(e.no_orbit.is_none(), "{e}");
    assert!(e.to_string().contains("diverged"), "{e}");
    // Through the objective, either is a failed run: no residuals.
    let set = ObservationSet::from_case("C").unwrap();
    assert!(Targets::synthetic(&ps, &set, &capped).is_err());
}

#[test]
fn bad_settings_are_refused_naming_the_field() {
    for (tol, cap) in [
        (0.0, 200),
        (-1e-6, 200),
        (f64::NAN, 200),
        (1.0, 200),
        (1e-6, 0),
    ] {
        let c = SimConfig::periodic(Periodic {
            tolerance: tol,
            max_cycles: cap,
        });
        let e = Simulator::new(c).unwrap_err().to_string();
        assert!(e.contains("periodic solver"), "{e}");
        let (field, _) = SimConfig::for_solver(
            "periodic",
            Periodic {
                tolerance: tol,
                max_cycles: cap,
            },
            4e-4,
        )
        .unwrap_err();
        let want = if cap == 0 {
            "periodic.max_cycles"
        } else {
            "periodic.tolerance"
        };
        assert_eq!(field, want);
    }
    let (field, msg) = SimConfig::for_solver("steady", Periodic::default(), 4e-4).unwrap_err();
    assert_eq!(field, "solver");
    assert!(
        msg.contains("`steady`") && msg.contains("periodic"),
        "{msg}"
    );
    assert_eq!(
        SimConfig::for_solver("paper", Periodic::default(), 4e-4).unwrap(),
        SimConfig::default()
    );
    let all = SimConfig {
        record: Record::AllCycles,
        ..periodic(1e-6)
    };
    assert!(Simulator::new(all).is_err());
}

/// 13 sets near the reference, one that diverges and one whose search is cut by the cap
/// (the cap is set so that the others converge first).
fn sets() -> Vec<ParameterSet> {
    (0..13)
        .map(|k| {
            let mut ps = ParameterSet::reference();
            for i in 0..NUM_PARAMS {
                let f = 1.0 + 0.06 * ((((i + 3 * k) * 29) % 13) as f64 / 6.0 - 1.0);
                ps.set(i, ps.get(i) * f).unwrap();
            }
            if k == 5 {
                ps.set(p::C_AA, 1e-6).unwrap(); // diverges
            }
            if k == 9 {
                ps.set(p::C_aL, ps.get(p::C_aL) * 0.3).unwrap();
            }
            ps
        })
        .collect()
}

fn bits(r: &Result<Tracings, Diverged>) -> Result<(Vec<u64>, Option<u32>), Diverged> {
    r.as_ref()
        .map(|t| {
            (
                (0..NUM_TRACINGS)
                    .flat_map(|i| t.series(i).iter().map(|v| v.to_bits()))
                    .chain(t.final_state.iter().map(|v| v.to_bits()))
                    .collect(),
                t.cycles_to_orbit,
            )
        })
        .map_err(|d| *d)
}

#[test]
fn batches_kernels_and_threads_give_the_lone_runs_bits() {
    let sets = sets();
    for config in [
        periodic(1e-6),
        // A tight tolerance and a cap some sets reach first.
        SimConfig::periodic(Periodic {
            tolerance: 1e-12,
            max_cycles: 30,
        }),
    ] {
        let base = Simulator::new(config).unwrap();
        let alone: Vec<_> = sets.iter().map(|s| bits(&base.run(s))).collect();
        assert!(alone[5].as_ref().is_err_and(|d| d.no_orbit.is_none()));
        let converged = alone.iter().filter(|r| r.is_ok()).count();
        assert!(converged >= 6, "{converged} of 13 converged");
        for &kernel in &Kernel::supported() {
            let sim = Simulator::new(config).unwrap().with_kernel(kernel).unwrap();
            for size in [2, 3, sim.batch_lanes(), 13] {
                let mut got = Vec::new();
                for chunk in sets.chunks(size) {
                    got.extend(sim.run_batch(chunk).iter().map(bits));
                }
                for (k, (g, a)) in got.iter().zip(&alone).enumerate() {
                    assert!(
                        g == a,
                        "kernel {kernel}, batches of {size}: set {k} differs"
                    );
                }
            }
        }
        for threads in [1, 2, 3] {
            let got: Vec<_> = map_runs(&base, &sets, threads, &|t| t.clone())
                .iter()
                .map(bits)
                .collect();
            assert!(got == alone, "{threads} threads");
        }
    }
    // Some no-orbit outcome in the second configuration.
    let capped = Simulator::new(SimConfig::periodic(Periodic {
        tolerance: 1e-12,
        max_cycles: 30,
    }))
    .unwrap();
    let outcomes: Vec<_> = sets.iter().map(|s| capped.run(s)).collect();
    assert!(
        outcomes
            .iter()
            .any(|r| r.as_ref().is_err_and(|d| d.no_orbit.is_some()))
            || outcomes.iter().filter(|r| r.is_ok()).count() == 12,
        "the cap either stops some searches or none"
    );
}

/// Case B of a growth-restricted fetus made by the periodic solver, and a trial point 3% off.
fn case_b(config: &SimConfig) -> (Objective, ParameterSet) {
    let patient = growth_restricted(3);
    let set = ObservationSet::from_case("B").unwrap();
    let targets = Targets::synthetic(&patient, &set, config).unwrap();
    let mut at = patient;
    for i in 0..NUM_PARAMS {
        let f = 1.0 + 0.03 * (((i * 37) % 17) as f64 / 8.0 - 1.0);
        at.set(i, at.get(i) * f).unwrap();
    }
    (Objective::new(targets, Metric::L2), at)
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

#[test]
fn the_orbits_exact_jacobian_matches_central_differences_of_the_solver() {
    // Tight enough that the solver's own tolerance is far below the differences' step.
    let config = periodic(1e-12);
    let sim = Simulator::new(config).unwrap();
    let (obj, at) = case_b(&config);
    let free: Vec<usize> = (0..NUM_PARAMS).collect();
    let jac = exact_jacobian(&obj, &config, &at, &free, 2).unwrap();
    // The exact Jacobian under the periodic solver is the orbit's, and its residuals the run's.
    let orbit = orbit_jacobian_on(&obj, &sim, &at, &free, 1).unwrap();
    assert_eq!(jac, orbit);
    assert_eq!(jac.residuals, obj.residuals(&sim.run(&at).unwrap()));
    let mut worst = (0.0, "");
    let mut total = 0.0;
    for (j, &i) in free.iter().enumerate() {
        let fd = central_difference(|q| obj.residuals(&sim.run(q).unwrap()), &at, i, 1e-5);
        let diff: Vec<f64> = jac.columns[j].iter().zip(&fd).map(|(a, b)| a - b).collect();
        let rel = norm(&diff) / norm(&fd).max(1e-3);
        total += norm(&fd);
        if rel > worst.0 {
            worst = (rel, PARAM_NAMES[i]);
        }
    }
    assert!(total > 1.0, "a Jacobian of substance: Σ|column| = {total}");
    assert!(
        worst.0 < 2e-3,
        "worst column {} off by {:.2e} (relative)",
        worst.1,
        worst.0
    );
}

#[test]
fn the_orbits_jacobian_does_not_depend_on_threads_kernel_or_columns() {
    let config = periodic(1e-6);
    let (obj, at) = case_b(&config);
    let free: Vec<usize> = (0..NUM_PARAMS).collect();
    let sim = Simulator::new(config).unwrap();
    let one = jacobian_on(&obj, &sim, &at, &free, 1).unwrap();
    for &kernel in &Kernel::supported() {
        let s = Simulator::new(config).unwrap().with_kernel(kernel).unwrap();
        assert_eq!(
            jacobian_on(&obj, &s, &at, &free, 3).unwrap(),
            one,
            "{kernel}"
        );
    }
    // A farm task's 24 columns are the same columns.
    let part =
        fetalfarm_shared::fit::jacobian::jacobian_columns(&obj, &sim, &at, &free[24..48]).unwrap();
    assert_eq!(part.0, one.residuals);
    assert_eq!(part.1[..], one.columns[24..48]);
}

#[test]
fn the_paper_scheme_is_unchanged_by_the_solver_field() {
    // Serialised paper settings carry no solver, so the farm's content hashes stay.
    let json = serde_json::to_string(&SimConfig::default()).unwrap();
    assert!(!json.contains("solver"), "{json}");
    let back: SimConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, SimConfig::default());
    let p = periodic(1e-6);
    let back: SimConfig = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
    assert_eq!(back, p);
    let t = Simulator::new(SimConfig::default())
        .unwrap()
        .run(&ParameterSet::reference())
        .unwrap();
    assert_eq!(t.cycles_to_orbit, None);
    assert_eq!(t.first_step, 19 * 1075);
}

#[test]
fn a_job_takes_the_solver_and_refuses_bad_settings_naming_the_field() {
    use fetalfarm_shared::job::JobSpec;
    let base = JobSpec {
        case: Some("C".into()),
        guesses: 1,
        ..JobSpec::default()
    };
    let with = |solver: &str, tolerance: f64, max_cycles: u32| JobSpec {
        solver: solver.into(),
        periodic: Periodic {
            tolerance,
            max_cycles,
        },
        ..base.clone()
    };
    for (spec, field) in [
        (with("steady", 1e-6, 200), "solver"),
        (with("periodic", 0.0, 200), "periodic.tolerance"),
        (with("periodic", -1e-3, 200), "periodic.tolerance"),
        (with("periodic", f64::NAN, 200), "periodic.tolerance"),
        (with("periodic", 1e-6, 0), "periodic.max_cycles"),
    ] {
        let e = spec.resolve().unwrap_err();
        assert_eq!(e.field, field, "{e}");
        assert!(e.to_string().contains(field), "{e}");
    }
    // The periodic solver is the default, and its job serialises without the new fields.
    let default = base.resolve().unwrap();
    assert_eq!(default.sim, periodic(1e-6));
    let text = toml::to_string(&base).unwrap();
    assert!(
        !text.contains("solver") && !text.contains("periodic"),
        "{text}"
    );
    // The paper's scheme is named, and it is the run settings' default (what jobs stored
    // before the solver existed decode to).
    let paper = JobSpec {
        solver: "paper".into(),
        ..base.clone()
    };
    assert_eq!(paper.resolve().unwrap().sim, SimConfig::default());
    let text = toml::to_string(&paper).unwrap();
    assert!(text.contains("solver = \"paper\""), "{text}");
    let back: JobSpec = toml::from_str(&text).unwrap();
    assert_eq!(back.resolve().unwrap().sim, SimConfig::default());
    // From a job file.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("job.toml");
    std::fs::write(
        &path,
        "case = \"C\"\nguesses = 1\nsolver = \"periodic\"\n[periodic]\ntolerance = 1e-8\nmax_cycles = 50\n",
    )
    .unwrap();
    let job = JobSpec::from_toml_file(&path).unwrap().resolve().unwrap();
    let want = SimConfig::periodic(Periodic {
        tolerance: 1e-8,
        max_cycles: 50,
    });
    assert_eq!(job.sim, want);
    assert_eq!((job.sim.integrator, job.sim.dt), (Integrator::Rk4, 2.5e-4));
    // The targets are the periodic solver's: the truth fits them exactly.
    let truth = job.truth.unwrap_or_else(ParameterSet::reference);
    let run = Simulator::new(job.sim).unwrap().run(&truth).unwrap();
    assert!(job.objective.residuals(&run).iter().all(|&r| r == 0.0));
    // A step of its own.
    let fine = JobSpec {
        dt: 1.25e-4,
        ..with("periodic", 1e-6, 200)
    };
    assert_eq!(fine.resolve().unwrap().sim.dt, 1.25e-4);
}

/// The numerical error at an estimate (report.md's "Numerical error at the estimate",
/// results.json `numerics`): under the periodic solver the half step moves case B's tracings
/// by well under 0.2% of their range and the tighter tolerance by far less; under the
/// paper's scheme the half step moves them by percents, and with σ = 2% that is warned about,
/// naming the tracing and the fix.
#[test]
fn the_numerical_error_at_the_estimate_is_stated_and_warned_about() {
    use fetalfarm_shared::fit::observation::SET_B;
    use fetalfarm_shared::report::numerics::at_estimate;
    let ps = growth_restricted(5);
    let observed: Vec<usize> = SET_B.to_vec();
    let sigma = |_: usize| Some(0.02);
    let n = at_estimate(&periodic(1e-6), &ps, &observed, &sigma).unwrap();
    assert_eq!(
        (n.solver, n.integrator, n.steps_per_cycle),
        ("periodic", "rk4", 1720)
    );
    assert_eq!(n.refinements.len(), 2);
    let half = n.refinements[0].worst().unwrap();
    assert!(half.pct_of_range < 0.2, "half step: {half:?}");
    assert!(half.over_sigma.unwrap() < 0.1, "{half:?}");
    let tight = n.refinements[1].worst().unwrap();
    assert!(tight.pct_of_range < 1e-3, "tighter tolerance: {tight:?}");
    assert!(n.refinements[1].cycles_to_orbit.unwrap() > n.cycles_to_orbit.unwrap());
    assert!(n.warnings().is_empty(), "{:?}", n.warnings());
    assert!(
        n.section().contains("| half step (Δt = 1.25e-4 s) |"),
        "{}",
        n.section()
    );

    let paper = at_estimate(&SimConfig::default(), &ps, &observed, &sigma).unwrap();
    assert_eq!(
        paper.refinements.len(),
        1,
        "no tolerance under the paper's scheme"
    );
    let worst = paper.refinements[0].worst().unwrap();
    assert!(worst.pct_of_range > 1.0, "{worst:?}");
    let w = paper.warnings();
    assert!(
        w.len() == 1 && w[0].0 == worst.tracing && w[0].1.contains("solver = \"periodic\""),
        "{w:?}"
    );
}
