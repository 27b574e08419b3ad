//! Noisy data: the noise model σ, priors, the Laplace posterior's intervals, the design
//! ranking, and the job checks of σ and prior entries.

mod common;

use fetalfarm_shared::fit::recordings::SigmaSpec;
use std::collections::BTreeMap;

use common::truth_toml;
use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::fit::objective::{Metric, Objective, Targets};
use fetalfarm_shared::fit::patients::growth_restricted;
use fetalfarm_shared::fit::prior::{ParamPrior, PriorSpec, PriorTable};
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::posterior;
use fetalfarm_shared::methods::study::run_study;
use fetalfarm_shared::model::params::index_of;
use fetalfarm_shared::report::study::{Study, results_json};
use fetalfarm_shared::*;

#[test]
fn with_the_right_sigma_the_data_residuals_at_the_truth_are_unit_normal() {
    let truth = growth_restricted(5);
    let sim = SimConfig::default();
    let t = Targets::synthetic(&truth, &ObservationSet::B, &sim)
        .unwrap()
        .with_noise(0.03, 9)
        .unwrap();
    let run = model::simulate(&truth, &sim).unwrap();
    for metric in [Metric::L2, Metric::Fft] {
        let obj = Objective::bayesian(t.clone(), metric, Some(vec![0.03; 15]), None);
        let r = obj.residuals(&run);
        let chi2_n = r.iter().map(|v| v * v).sum::<f64>() / r.len() as f64;
        // n ≈ 1600 (L2) or 90 (FFT) residuals: χ²/n within a few of its sd of 1.
        let tol = if metric == Metric::L2 { 0.15 } else { 0.6 };
        assert!((chi2_n - 1.0).abs() < tol, "{metric:?}: χ²/n = {chi2_n}");
    }
    // Wrong by a factor of two, it shows.
    let obj = Objective::bayesian(t, Metric::L2, Some(vec![0.015; 15]), None);
    let r = obj.residuals(&run);
    let chi2_n = r.iter().map(|v| v * v).sum::<f64>() / r.len() as f64;
    assert!(chi2_n > 3.0, "{chi2_n}");
}

fn noisy_spec(seed: u64) -> JobSpec {
    let mut s = JobSpec {
        case: Some("B".into()),
        method: "psi+lm".into(),
        guesses: 1,
        seed,
        noise: 0.02,
        sigma: Some(SigmaSpec::Level(0.02)),
        free: Some(
            ["R_PLAC", "C_PLAC", "R_BR", "E_sysL"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
        ),
        ..JobSpec::default()
    };
    s.psi.block = 40;
    s.psi.budget = 201;
    s.lm.max_iterations = 12;
    s.lm.jacobian = methods::lm::JacobianScheme::Central;
    s
}

/// Eight noise seeds of a growth-restricted patient, four free parameters started 30–40%
/// off the reference fetus: the 95% intervals hold the truth about 95% of the time, and
/// they are narrow (the data identify these four).
#[test]
fn intervals_of_a_cheap_noisy_case_hold_the_truth() {
    let truth = growth_restricted(3);
    let text = truth_toml(&truth);
    let (mut hits, mut total, mut sd_sum) = (0, 0, 0.0);
    for seed in 1..=8u64 {
        let job = noisy_spec(seed).resolve_with(Some(&text), None).unwrap();
        assert!(
            job.objective.prior.is_some(),
            "σ turns the default prior on"
        );
        let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
        let runs = run_study(&job, &ev, &|_| {});
        let posts = posterior::of_runs(&job, &runs, 2);
        let post = posts.last().unwrap().as_ref().unwrap();
        let (h, n) = post.coverage(&truth);
        assert_eq!(n, 4);
        hits += h;
        total += n;
        sd_sum += post.params.iter().map(|p| p.sd_log).sum::<f64>();
        let chi2_n = post.data_chi2 / post.data_n as f64;
        assert!((0.8..1.25).contains(&chi2_n), "seed {seed}: χ²/n {chi2_n}");
        if seed == 1 {
            // results.json carries the intervals and sd of every free parameter.
            let study = Study {
                job: job.clone(),
                runs: runs.clone(),
                pi_spread: Vec::new(),
                wall_seconds: 1.0,
                threads: 2,
                posteriors: posts.clone(),
            };
            let v: serde_json::Value = serde_json::from_str(&results_json(&study)).unwrap();
            let last = v["runs"].as_array().unwrap().last().unwrap().clone();
            for name in ["R_PLAC", "C_PLAC", "R_BR", "E_sysL"] {
                let iv = &last["interval95"][name];
                let (lo, hi) = (iv[0].as_f64().unwrap(), iv[1].as_f64().unwrap());
                let est = last["estimate"][name].as_f64().unwrap();
                assert!(lo < est && est < hi, "{name}: {lo} {est} {hi}");
                assert!(last["sd_log"][name].as_f64().unwrap() > 0.0);
                assert_eq!(
                    last["identifiability"]["params"][name]["verdict"],
                    "identified"
                );
            }
        }
    }
    assert!(
        hits * 100 >= total * 85,
        "{hits}/{total} intervals hold the truth"
    );
    let mean_sd = sd_sum / total as f64;
    eprintln!("{hits}/{total} intervals hold the truth, mean sd {mean_sd:.4} log units");
    assert!(mean_sd < 0.1, "mean posterior sd {mean_sd} log units");
}

#[test]
fn bad_sigma_and_prior_entries_are_refused_naming_the_field() {
    let ok = || JobSpec {
        case: Some("C".into()),
        guesses: 1,
        ..JobSpec::default()
    };
    let table = |name: &str, median: Option<f64>, sd_log: Option<f64>| {
        let mut t = PriorTable::default();
        t.params.insert(name.into(), ParamPrior { median, sd_log });
        PriorSpec::Table(t)
    };
    let per = |name: &str, v: f64| {
        let mut m = BTreeMap::new();
        m.insert(name.to_string(), v);
        m
    };
    for (spec, field) in [
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(0.0)),
                ..ok()
            },
            "sigma",
        ),
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(f64::NAN)),
                ..ok()
            },
            "sigma",
        ),
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(2.0)),
                ..ok()
            },
            "sigma",
        ),
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(0.02)),
                sigma_tracing: per("Q_NOPE", 0.05),
                ..ok()
            },
            "sigma_tracing.Q_NOPE",
        ),
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(0.02)),
                sigma_tracing: per("Q_MCA", 0.05),
                ..ok()
            },
            "sigma_tracing.Q_MCA",
        ),
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(0.02)),
                sigma_tracing: per("Q_AA", -1.0),
                ..ok()
            },
            "sigma_tracing.Q_AA",
        ),
        (
            JobSpec {
                sigma_tracing: per("Q_AA", 0.05),
                ..ok()
            },
            "sigma",
        ),
        (
            JobSpec {
                prior: Some(PriorSpec::Named("default".into())),
                ..ok()
            },
            "prior",
        ),
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(0.02)),
                prior: Some(PriorSpec::Named("uniform".into())),
                ..ok()
            },
            "prior",
        ),
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(0.02)),
                prior: Some(table("R_NOPE", None, None)),
                ..ok()
            },
            "prior.params.R_NOPE",
        ),
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(0.02)),
                prior: Some(table("R_PLAC", Some(0.0), None)),
                ..ok()
            },
            "prior.params.R_PLAC.median",
        ),
        (
            JobSpec {
                sigma: Some(SigmaSpec::Level(0.02)),
                prior: Some(table("R_PLAC", None, Some(-0.5))),
                ..ok()
            },
            "prior.params.R_PLAC.sd_log",
        ),
    ] {
        let e = spec.resolve().unwrap_err();
        assert_eq!(e.field, field, "{e}");
    }
    // A job file with a [prior] table and per-tracing σ reads back as written, and the
    // prior lands in the objective.
    let text = r#"
        case = "C"
        guesses = 1
        sigma = 0.02
        [sigma_tracing]
        p_UV = 0.05
        [prior]
        sd_log = 0.4
        [prior.params]
        R_PLAC = { median = 5.0, sd_log = 0.8 }
    "#;
    let spec: JobSpec = toml::from_str(text).unwrap();
    let again: JobSpec = toml::from_str(&toml::to_string(&spec).unwrap()).unwrap();
    assert_eq!(spec, again);
    let job = spec.resolve().unwrap();
    let prior = job.objective.prior.as_ref().unwrap();
    let i = index_of("R_PLAC").unwrap();
    assert_eq!((prior.mu[i], prior.sd[i]), (5f64.ln(), 0.8));
    assert_eq!(prior.sd[0], 0.4);
    let sig = job.objective.sigma.as_ref().unwrap();
    let uv = job
        .objective
        .targets
        .observed
        .iter()
        .position(|&o| o == model::tracings::tr::p_UV)
        .unwrap();
    assert_eq!(sig[uv], 0.05);
    assert_eq!(sig[(uv + 1) % 6], 0.02);
    // Guesses start around the prior's median (R_PLAC 5.0), 30–40% off.
    let off = (job.starts[0].get(i) / 5.0 - 1.0).abs();
    assert!((0.3..0.4).contains(&off), "{off}");
    // prior = "none" with σ: plain weighted least squares.
    let spec: JobSpec = toml::from_str("case = \"C\"\nsigma = 0.02\nprior = \"none\"").unwrap();
    assert!(spec.resolve().unwrap().objective.prior.is_none());
    // No σ, no noise: the paper's objective, no prior (noise-free studies as before).
    let job = ok().resolve().unwrap();
    assert!(job.objective.prior.is_none() && job.objective.sigma.is_none());
}

#[test]
fn design_ranks_candidates_by_information_and_adding_never_hurts() {
    let all: Vec<usize> = (0..NUM_PARAMS).collect();
    let prior = fit::prior::Prior::around(&ParameterSet::reference(), 0.5, &all);
    use methods::posterior::PosteriorJacobian::{Central, Exact};
    // Case C's tracings at σ 0.02, candidates at `sigma`, J taken as `jacobian` says.
    let design = |sigma: f64, jacobian| {
        methods::design::rank(
            &ParameterSet::reference(),
            &fit::observation::SET_C,
            &|_| 0.02,
            sigma,
            Some(&prior),
            &fit::bounds::Bounds::around(&ParameterSet::reference(), 10.0),
            &SimConfig::default(),
            jacobian,
            2,
        )
        .unwrap()
    };
    let d = design(0.02, Exact);
    assert!(d.candidates.len() >= 50, "{}", d.candidates.len());
    assert!(
        d.candidates
            .windows(2)
            .all(|w| w[0].log_det_reduction >= w[1].log_det_reduction)
    );
    assert!(d.candidates.iter().all(|c| c.log_det_reduction > -1e-6));
    assert!(d.candidates[0].log_det_reduction > 1.0);
    assert!(!d.candidates.iter().any(|c| c.tracing == "Q_AA"));
    // A tracing observed twice over (the same Doppler site, σ halved ~ four times the
    // information) beats once: the ranking responds to σ.
    let d2 = design(0.01, Exact);
    assert!(d2.candidates[0].log_det_reduction > d.candidates[0].log_det_reduction);
    // The exact Jacobian (the default, as the posterior's) and central differences rank
    // alike: the same leading tracing, every reduction within 1% of the larger (0.14% measured).
    let central = design(0.02, Central);
    assert_eq!(d.jacobian, Some(Exact));
    assert_eq!(central.jacobian, Some(Central));
    assert_eq!(d.candidates[0].tracing, central.candidates[0].tracing);
    let mut worst = (0.0f64, String::new());
    for c in &central.candidates {
        let e = d
            .candidates
            .iter()
            .find(|e| e.tracing == c.tracing)
            .unwrap();
        let diff = (e.log_det_reduction - c.log_det_reduction).abs()
            / c.log_det_reduction
                .abs()
                .max(e.log_det_reduction.abs())
                .max(0.1);
        if diff > worst.0 {
            worst = (diff, c.tracing.clone());
        }
    }
    assert!(worst.0 < 0.01, "{worst:?}");
}

/// With `lm.jacobian = "exact"` the posterior takes the exact Jacobian too (one dual pass per
/// 8 free parameters instead of 2 runs each), and its intervals agree with the central
/// differences' to a few parts in a thousand of a log-unit sd.
#[test]
fn the_exact_posterior_agrees_with_central_differences() {
    let truth = growth_restricted(4);
    let text = truth_toml(&truth);
    let central = noisy_spec(3).resolve_with(Some(&text), None).unwrap();
    let mut spec = noisy_spec(3);
    spec.lm.jacobian = methods::lm::JacobianScheme::Exact;
    let exact = spec.resolve_with(Some(&text), None).unwrap();
    let ev = LocalEvaluator::new(central.objective.clone(), central.sim, 2);
    let runs = run_study(&central, &ev, &|_| {});
    let a = posterior::of_runs(&central, &runs, 2);
    let b = posterior::of_runs(&exact, &runs, 2);
    let (a, b) = (
        a.last().unwrap().as_ref().unwrap(),
        b.last().unwrap().as_ref().unwrap(),
    );
    assert_eq!(
        a.evaluations,
        1 + 2 * 4,
        "central: the point and 2 runs per parameter"
    );
    assert_eq!(b.evaluations, 1, "exact: one dual pass for 4 parameters");
    assert_eq!(a.jacobian, Some(posterior::PosteriorJacobian::Central));
    assert_eq!(b.jacobian, Some(posterior::PosteriorJacobian::Exact));
    assert_eq!(
        a.data_chi2.to_bits(),
        b.data_chi2.to_bits(),
        "the same residuals"
    );
    for (p, q) in a.params.iter().zip(&b.params) {
        assert_eq!(p.name, q.name);
        let rel = (p.sd_log - q.sd_log).abs() / p.sd_log;
        assert!(
            rel < 0.01,
            "{}: sd {} (central) vs {} (exact)",
            p.name,
            p.sd_log,
            q.sd_log
        );
        assert_eq!(p.verdict, q.verdict, "{}", p.name);
    }
}
