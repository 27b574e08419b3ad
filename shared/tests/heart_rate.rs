//! The patient's heart rate: the model's period 60/HR in whole steps, activation timings
//! scaled with it, the job field, and results.json's `heart_rate_bpm`.

mod common;

use common::truth_toml;
use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::fit::patients::growth_restricted;
use fetalfarm_shared::fit::recordings::SigmaSpec;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::posterior;
use fetalfarm_shared::methods::study::run_study;
use fetalfarm_shared::model::tracings::tr;
use fetalfarm_shared::model::{ActivationTable, Simulator, T_C, T_S, T_SA, TAU, Timing};
use fetalfarm_shared::report::study::{Study, results_json};
use fetalfarm_shared::*;

fn at(hr: Option<f64>) -> SimConfig {
    SimConfig {
        heart_rate: hr,
        ..SimConfig::default()
    }
}

#[test]
fn the_period_is_whole_steps_and_the_timings_scale_with_it() {
    // 150 bpm: 0.4 s, exactly 1000 steps of 4e-4 s.
    let c = at(Some(150.0));
    assert_eq!(c.steps_per_cycle().unwrap(), 1000);
    let t = c.timing().unwrap();
    assert!((t.t_c - 0.4).abs() < 1e-15);
    assert!((t.t_s - T_S * 0.4 / T_C).abs() < 1e-15);
    assert!((t.t_sa - T_SA * 0.4 / T_C).abs() < 1e-15);
    assert!((t.tau - TAU * 0.4 / T_C).abs() < 1e-15);
    // 145 bpm: 60/145/4e-4 = 1034.48 steps, rounded to 1034: 0.4136 s, 145.07 bpm.
    let c = at(Some(145.0));
    assert_eq!(c.steps_per_cycle().unwrap(), 1034);
    let bpm = c.timing().unwrap().bpm();
    assert!((bpm - 145.07).abs() < 0.01, "{bpm}");
    // Any step goes with a heart rate (no need to divide 0.43 s).
    let c = SimConfig {
        dt: 3e-4,
        ..at(Some(150.0))
    };
    assert_eq!(c.steps_per_cycle().unwrap(), 1333);
    assert!(
        SimConfig {
            dt: 3e-4,
            ..at(None)
        }
        .validate()
        .is_err()
    );
    for bad in [0.0, 30.0, 400.0, f64::NAN] {
        assert!(at(Some(bad)).validate().is_err(), "{bad}");
    }
}

#[test]
fn without_a_heart_rate_everything_is_as_before() {
    let c = at(None);
    assert_eq!(c.timing().unwrap(), Timing::REFERENCE);
    assert_eq!(c.steps_per_cycle().unwrap(), 1075);
    let sim = Simulator::new(c).unwrap();
    assert_eq!(
        sim.activation().phases(),
        ActivationTable::new(c.dt, 1075).phases()
    );
    // The settings serialise as before (farm contexts and their hashes are unchanged).
    let json = serde_json::to_string(&c).unwrap();
    assert!(!json.contains("heart_rate"), "{json}");
    let back: SimConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, c);
}

/// At 150 bpm the aortic valve is open for the same fraction of the (shorter) cycle as at
/// the reference rate, and the run is periodic.
#[test]
fn a_run_at_150_bpm_has_its_own_cycle() {
    let p = ParameterSet::reference();
    let open = |hr: Option<f64>| {
        let cfg = SimConfig {
            record: Record::AllCycles,
            ..at(hr)
        };
        let t = model::simulate(&p, &cfg).unwrap();
        let n = t.samples_per_cycle;
        let s = t.series(tr::Q_LV);
        let (prev, last) = (&s[s.len() - 2 * n..s.len() - n], &s[s.len() - n..]);
        let peak = last.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let change = prev
            .iter()
            .zip(last)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
            / peak;
        assert!(change < 1e-3, "{hr:?}: cycle-to-cycle change {change}");
        (
            n,
            last.iter().filter(|&&q| q > 1e-9).count() as f64 / n as f64,
        )
    };
    let (n_ref, f_ref) = open(None);
    let (n_150, f_150) = open(Some(150.0));
    assert_eq!((n_ref, n_150), (1075, 1000));
    assert!(
        (f_ref - f_150).abs() < 0.03,
        "ejection fraction of the cycle: {f_ref} vs {f_150}"
    );
    assert!(f_150 > 0.2 && f_150 < 0.6, "{f_150}");
}

fn spec(heart_rate: Option<f64>, targets: Option<&str>) -> JobSpec {
    let mut s = JobSpec {
        case: Some("B".into()),
        guesses: 1,
        seed: 4,
        noise: if targets.is_some() { 0.0 } else { 0.02 },
        sigma: Some(SigmaSpec::Level(0.02)),
        heart_rate,
        targets: targets.map(Into::into),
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
    s
}

/// A growth-restricted patient at 150 bpm, fitted at 150 bpm: the four free parameters are
/// recovered within their intervals and results.json says 150. The same recorded cycle
/// fitted on the 0.43 s clock (resampled onto it, as a user without `heart_rate` gets) fits
/// far worse.
#[test]
fn a_150_bpm_patient_is_fitted_at_its_own_rate() {
    let truth = growth_restricted(11);
    let text = truth_toml(&truth);
    let job = spec(Some(150.0), None)
        .resolve_with(Some(&text), None)
        .unwrap();
    // 0.4 s in steps of the periodic solver's 2.5e-4 s.
    assert_eq!(job.objective.targets.samples, 1600);
    let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
    let runs = run_study(&job, &ev, &|_| {});
    let posts = posterior::of_runs(&job, &runs, 2);
    let post = posts.last().unwrap().as_ref().unwrap();
    let (hits, n) = post.coverage(&truth);
    assert_eq!(n, 4);
    assert!(hits >= 3, "{hits} of 4 intervals hold the truth");
    let chi2_right = post.data_chi2 / post.data_n as f64;
    assert!((0.8..1.25).contains(&chi2_right), "χ²/n {chi2_right}");
    let study = Study {
        job: job.clone(),
        runs: runs.clone(),
        pi_spread: Vec::new(),
        wall_seconds: 1.0,
        threads: 2,
        posteriors: posts.clone(),
    };
    let v: serde_json::Value = serde_json::from_str(&results_json(&study)).unwrap();
    assert_eq!(v["heart_rate_bpm"].as_f64().unwrap(), 150.0);
    assert_eq!(v["job"]["heart_rate"]["steps_per_cycle"], 1600);

    // The same noisy cycle as a CSV of two beats, fitted without the heart rate: its last
    // 0.43 s are taken as the cycle.
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("patient.csv");
    let t = &job.objective.targets;
    let mut body = String::from("t");
    for name in t.names() {
        body.push(',');
        body.push_str(name);
    }
    body.push('\n');
    for k in 0..2 * t.samples {
        body.push_str(&format!("{}", k as f64 * job.sim.dt));
        for c in &t.values {
            body.push_str(&format!(",{}", c[k % t.samples]));
        }
        body.push('\n');
    }
    std::fs::write(&csv, body).unwrap();
    let wrong = spec(None, Some(csv.to_str().unwrap()))
        .resolve_with(Some(&text), None)
        .unwrap();
    assert_eq!(wrong.objective.targets.samples, 1720); // 0.43 s in steps of 2.5e-4 s
    let ev = LocalEvaluator::new(wrong.objective.clone(), wrong.sim, 2);
    let runs = run_study(&wrong, &ev, &|_| {});
    let posts = posterior::of_runs(&wrong, &runs, 2);
    let post = posts.last().unwrap().as_ref().unwrap();
    let chi2_wrong = post.data_chi2 / post.data_n as f64;
    eprintln!("χ²/n at 150 bpm {chi2_right:.3}, the same data at 139.5 bpm {chi2_wrong:.3}");
    assert!(
        chi2_wrong > 5.0 * chi2_right,
        "χ²/n at 140 bpm {chi2_wrong}, at 150 bpm {chi2_right}"
    );
}

#[test]
fn the_job_names_a_bad_heart_rate() {
    let e = spec(Some(20.0), None).resolve().unwrap_err();
    assert_eq!(e.field, "heart_rate");
    let job = spec(Some(150.0), None).resolve().unwrap();
    assert_eq!(job.sim.steps_per_cycle().unwrap(), 1600);
}
