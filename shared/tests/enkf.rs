//! The Ensemble Kalman Filter on small problems.

use fetalfarm_shared::job::{JobSpec, Method};
use fetalfarm_shared::methods::enkf::{EnkfConfig, run};
use fetalfarm_shared::model::params::index_of;
use fetalfarm_shared::*;
use fetalfarm_shared::{fit::evaluator, methods::study};

fn job(free: &[&str], members: usize, cycles: usize) -> fetalfarm_shared::job::Job {
    let mut s = JobSpec {
        case: Some("B".into()),
        method: "enkf".into(),
        guesses: 1,
        seed: 9,
        free: Some(free.iter().map(|s| s.to_string()).collect()),
        ..JobSpec::default()
    };
    s.enkf.members = members;
    s.enkf.cycles = cycles;
    s.enkf.spread = fetalfarm_shared::methods::enkf::Spread::Lognormal;
    s.enkf.log_sd = 0.3;
    s.resolve().unwrap()
}

fn filter(
    job: &fetalfarm_shared::job::Job,
    threads: usize,
) -> fetalfarm_shared::methods::enkf::EnkfOutcome {
    run(
        &job.objective,
        &job.sim,
        &job.bounds,
        &job.enkf,
        &job.starts[0],
        job.seed,
        0,
        threads,
        None,
    )
}

#[test]
fn the_filter_recovers_two_free_parameters_and_its_spread_shrinks() {
    let free = ["R_PLAC", "E_sysL"];
    let j = job(&free, 40, 2);
    let out = filter(&j, 2);
    for n in free {
        let i = index_of(n).unwrap();
        let truth = ParameterSet::reference().get(i);
        let start_err = (j.starts[0].get(i) / truth - 1.0).abs();
        let err = (out.estimate.get(i) / truth - 1.0).abs();
        assert!(
            err < 0.03,
            "{n}: {:.2}% off (started {:.0}% off)",
            100.0 * err,
            100.0 * start_err
        );
    }
    let first = &out.history[0];
    let last = out.history.last().unwrap();
    for k in 0..2 {
        assert!(
            last.sd[k] < 0.2 * first.sd[k],
            "sd {} -> {}",
            first.sd[k],
            last.sd[k]
        );
    }
    assert_eq!(out.free.len(), 2);
}

#[test]
fn same_seed_same_filter_on_one_or_two_threads() {
    let j = job(&["R_BR", "C_PLAC", "U_RO"], 12, 1);
    let a = filter(&j, 1);
    let b = filter(&j, 2);
    assert_eq!(a.estimate, b.estimate);
    assert_eq!(a.history, b.history);
}

#[test]
fn enkf_plus_lm_runs_as_a_method() {
    let mut s = JobSpec {
        case: Some("C".into()),
        method: "enkf+lm".into(),
        guesses: 1,
        free: Some(vec!["E_diaR".into(), "U_LO".into()]),
        ..JobSpec::default()
    };
    s.enkf.members = 16;
    s.enkf.cycles = 1;
    s.lm.max_iterations = 8;
    let job = s.resolve().unwrap();
    let ev = evaluator::LocalEvaluator::new(job.objective.clone(), job.sim, 2);
    let runs = study::run_study(&job, &ev, &|_| {});
    assert_eq!(
        runs.iter().map(|r| r.method).collect::<Vec<_>>(),
        [Method::Enkf, Method::EnkfLm]
    );
    assert!(runs[0].enkf.is_some());
    for n in ["E_diaR", "U_LO"] {
        let i = index_of(n).unwrap();
        let err = (runs[1].estimate.get(i) / ParameterSet::reference().get(i) - 1.0).abs();
        assert!(err < 1e-4, "{n}: {err:e}");
    }
    // The report gives the settings of the stages this method ran, and no others.
    let posteriors = fetalfarm_shared::methods::posterior::of_runs(&job, &runs, 2);
    let study = fetalfarm_shared::report::study::Study {
        job: job.clone(),
        runs,
        pi_spread: Vec::new(),
        wall_seconds: 1.0,
        threads: 2,
        posteriors,
    };
    let dir = tempfile::tempdir().unwrap();
    fetalfarm_shared::report::study::write_study(dir.path(), &study).unwrap();
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(
        md.contains("EnKF: 16 members, 1 cycle of the target assimilated")
            && md.contains("LM: `exact` Jacobian, at most 8 iterations.")
            && !md.contains("PSI: blocks of"),
        "{md}"
    );
}

#[test]
fn invalid_filter_settings_are_refused() {
    for (cfg, field) in [
        (
            EnkfConfig {
                members: 1,
                ..EnkfConfig::default()
            },
            "enkf.members",
        ),
        (
            EnkfConfig {
                obs_noise: -0.1,
                ..EnkfConfig::default()
            },
            "enkf.obs_noise",
        ),
        (
            EnkfConfig {
                tau: 1.0,
                ..EnkfConfig::default()
            },
            "enkf.tau",
        ),
        (
            EnkfConfig {
                inflation: 0.9,
                ..EnkfConfig::default()
            },
            "enkf.inflation",
        ),
        (
            EnkfConfig {
                cycles: 0,
                ..EnkfConfig::default()
            },
            "enkf.cycles",
        ),
    ] {
        let s = JobSpec {
            case: Some("B".into()),
            method: "enkf".into(),
            guesses: 1,
            enkf: cfg,
            ..JobSpec::default()
        };
        let e = s.resolve().unwrap_err();
        assert_eq!(e.field, field, "{e}");
        assert!(!e.message.is_empty());
    }
}
