//! Calibration methods on small problems with known answers, determinism, and job checks.

use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::job::{JobSpec, Method};
use fetalfarm_shared::methods::lm::JacobianScheme;
use fetalfarm_shared::methods::study::{RunResult, run_study};
use fetalfarm_shared::model::params::index_of;
use fetalfarm_shared::*;

fn spec(case: &str, method: &str, free: &[&str]) -> JobSpec {
    let mut s = JobSpec {
        case: Some(case.into()),
        method: method.into(),
        guesses: 2,
        seed: 11,
        free: Some(free.iter().map(|s| s.to_string()).collect()),
        ..JobSpec::default()
    };
    s.psi.block = 40;
    s.psi.budget = 601;
    s.lm.max_iterations = 15;
    s
}

fn study(spec: &JobSpec, threads: usize) -> Vec<RunResult> {
    let job = spec.resolve().unwrap();
    let ev = LocalEvaluator::new(job.objective.clone(), job.sim, threads);
    run_study(&job, &ev, &|_| {})
}

fn rel_error(r: &RunResult, name: &str) -> f64 {
    let i = index_of(name).unwrap();
    let truth = ParameterSet::reference().get(i);
    (r.estimate.get(i) - truth).abs() / truth
}

#[test]
fn psi_recovers_two_free_parameters() {
    let free = ["R_PLAC", "C_BR"];
    let runs = study(&spec("B", "psi", &free), 2);
    assert_eq!(runs.len(), 2);
    for r in &runs {
        assert_eq!(r.method, Method::Psi);
        // Started 30-40% off.
        for n in free {
            let i = index_of(n).unwrap();
            let off = (r.start.get(i) / ParameterSet::reference().get(i) - 1.0).abs();
            assert!((0.3..0.4).contains(&off));
        }
        for n in free {
            assert!(
                rel_error(r, n) < 0.02,
                "guess {} {n}: {}",
                r.guess,
                rel_error(r, n)
            );
        }
        // The fixed parameters stay at the truth.
        assert_eq!(
            r.estimate.get(index_of("R_BR").unwrap()),
            ParameterSet::reference().get(index_of("R_BR").unwrap())
        );
        assert!(r.evaluations <= 601);
    }
}

#[test]
fn psi_lm_recovers_two_free_parameters_exactly() {
    let free = ["E_sysL", "K_DV"];
    let mut s = spec("C", "psi+lm", &free);
    s.psi.budget = 81; // a short global stage: LM must do the work
    let runs = study(&s, 2);
    assert_eq!(runs.len(), 4);
    for r in runs.iter().filter(|r| r.method == Method::PsiLm) {
        for n in free {
            assert!(
                rel_error(r, n) < 1e-4,
                "guess {} {n}: {:e}",
                r.guess,
                rel_error(r, n)
            );
        }
        assert!(r.objective < 1e-10, "{}", r.objective);
    }
}

#[test]
fn psi_lm_with_fft_and_central_differences_converges() {
    let mut s = spec("B", "psi+lm", &["R_DV", "C_PLAC", "U_RO"]);
    s.metric = "fft".into();
    s.lm.jacobian = JacobianScheme::Central;
    s.guesses = 1;
    let runs = study(&s, 2);
    let r = runs.iter().find(|r| r.method == Method::PsiLm).unwrap();
    for n in ["R_DV", "C_PLAC", "U_RO"] {
        assert!(rel_error(r, n) < 1e-3, "{n}: {:e}", rel_error(r, n));
    }
}

#[test]
fn psi_lm_with_the_exact_jacobian_recovers_four_parameters() {
    let free = ["R_PLAC", "C_PLAC", "R_DV", "E_sysL"];
    let mut s = spec("B", "psi+lm", &free);
    s.psi.budget = 81; // a short global stage: LM must do the work
    s.lm.jacobian = JacobianScheme::Exact;
    s.guesses = 1;
    let runs = study(&s, 2);
    let r = runs.iter().find(|r| r.method == Method::PsiLm).unwrap();
    for n in free {
        assert!(rel_error(r, n) < 1e-4, "{n}: {:e}", rel_error(r, n));
    }
    // One dual pass (4 ≤ 8 tangents) per Jacobian, counted as one run.
    assert!(
        r.evaluations < 81 + 2 * r.iterations + 60,
        "{} runs for {} Jacobians",
        r.evaluations,
        r.iterations
    );
}

#[test]
fn same_seed_gives_bit_identical_results_on_one_or_two_threads() {
    let mut s = spec("C", "psi+lm", &["R_BR", "R_PLAC", "C_PLAC", "E_diaR"]);
    s.lm.max_iterations = 4;
    let one = study(&s, 1);
    let two = study(&s, 2);
    assert_eq!(one.len(), two.len());
    for (a, b) in one.iter().zip(&two) {
        assert_eq!(a.estimate, b.estimate);
        assert_eq!(a.objective.to_bits(), b.objective.to_bits());
        assert_eq!(a.evaluations, b.evaluations);
        assert_eq!(a.trace, b.trace);
    }
    // A different seed gives different guesses.
    s.seed += 1;
    let other = study(&s, 2);
    assert_ne!(other[0].start, one[0].start);
}

#[test]
fn bad_jobs_are_refused_naming_the_field() {
    let ok = || JobSpec {
        case: Some("B".into()),
        guesses: 1,
        ..JobSpec::default()
    };
    let cases: Vec<(JobSpec, &str)> = vec![
        (
            JobSpec {
                case: Some("D".into()),
                ..ok()
            },
            "case",
        ),
        (JobSpec { case: None, ..ok() }, "case"),
        (
            JobSpec {
                method: "annealing".into(),
                ..ok()
            },
            "method",
        ),
        (
            JobSpec {
                metric: "l1".into(),
                ..ok()
            },
            "metric",
        ),
        (JobSpec { guesses: 0, ..ok() }, "guesses"),
        (
            JobSpec {
                noise: -0.1,
                ..ok()
            },
            "noise",
        ),
        (JobSpec { dt: 3.3e-4, ..ok() }, "dt"),
        (
            JobSpec {
                free: Some(vec!["R_NOPE".into()]),
                ..ok()
            },
            "free",
        ),
        (
            JobSpec {
                truth: Some("/nonexistent.toml".into()),
                ..ok()
            },
            "truth",
        ),
        (
            JobSpec {
                bounds_factor: 1.2,
                ..ok()
            },
            "bounds_factor",
        ),
        (
            JobSpec {
                bounds: [("R_NOPE".to_string(), [1.0, 2.0])].into(),
                ..ok()
            },
            "bounds.R_NOPE",
        ),
        (
            // The guesses move R_BR by 30-40%: bounds of ±5% exclude them.
            JobSpec {
                bounds: [("R_BR".to_string(), [8.0, 9.0])].into(),
                ..ok()
            },
            "bounds.R_BR",
        ),
    ];
    for (spec, field) in cases {
        let e = spec.resolve().unwrap_err();
        assert_eq!(e.field, field, "{e}");
        assert!(e.to_string().contains(field));
    }
    // Unknown fields in a job file are refused too.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("job.toml");
    std::fs::write(&p, "case = \"B\"\nguesess = 3\n").unwrap();
    let e = JobSpec::from_toml_file(&p).unwrap_err();
    assert!(e.to_string().contains("guesess"), "{e}");
    std::fs::write(&p, "case = \"B\"\nguesses = 3\n[psi]\nbudget = 5\n").unwrap();
    let e = JobSpec::from_toml_file(&p).unwrap().resolve().unwrap_err();
    assert_eq!(e.field, "psi.budget");
}

#[test]
fn measured_targets_from_a_csv_are_fitted() {
    // Write the truth's tracings as `simulate` would, on a coarser, shifted time grid, and
    // fit one parameter to them.
    let mut truth = ParameterSet::reference();
    truth.set_by_name("R_PLAC", 4.0).unwrap();
    let t = Simulator::new(SimConfig::default())
        .unwrap()
        .run(&truth)
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.csv");
    let cols = ["Q_AOM", "Q_AA", "p_UV"];
    let mut csv = format!("t,{}\n", cols.join(","));
    for k in (0..t.samples).step_by(2) {
        csv.push_str(&format!("{}", t.time(k) + 0.01));
        for c in cols {
            csv.push_str(&format!(",{}", t.by_name(c).unwrap()[k]));
        }
        csv.push('\n');
    }
    std::fs::write(&path, csv).unwrap();
    let mut s = JobSpec {
        targets: Some(path),
        guesses: 1,
        free: Some(vec!["R_PLAC".into()]),
        ..JobSpec::default()
    };
    s.psi.block = 20;
    s.psi.budget = 201;
    s.lm.max_iterations = 10;
    let job = s.resolve().unwrap();
    assert_eq!(job.objective.targets.observed.len(), 3);
    assert!(job.truth.is_none());
    let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
    let runs = run_study(&job, &ev, &|_| {});
    let est = runs.last().unwrap().estimate.get_by_name("R_PLAC").unwrap();
    // Resampling the half-rate grid costs a little accuracy.
    assert!((est - 4.0).abs() / 4.0 < 0.01, "R_PLAC = {est}");
}

#[test]
fn case_a_psi_lm_recovers_all_72_parameters() {
    // From this start LM's early steps throw R_DA beyond its upper bound; without the
    // projection of each step onto the bounds the exact and central Jacobians stalled there
    // (objective 2.3e-4, K_DA 29% off).
    for scheme in [JacobianScheme::Exact, JacobianScheme::Stencil9] {
        let mut s = JobSpec {
            case: Some("A".into()),
            guesses: 1,
            seed: 5,
            ..JobSpec::default()
        };
        s.psi.budget = 401;
        s.lm.jacobian = scheme;
        let runs = study(&s, 2);
        let r = runs.iter().find(|r| r.method == Method::PsiLm).unwrap();
        let worst = (0..NUM_PARAMS)
            .map(|i| (r.estimate.get(i) / ParameterSet::reference().get(i) - 1.0).abs())
            .fold(0.0, f64::max);
        assert!(
            worst < 0.01,
            "{scheme:?}: worst relative error {worst:e} ({})",
            r.termination
        );
    }
}
