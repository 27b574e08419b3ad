//! A routine exam's recordings: velocity gains as nuisance parameters (a recording scaled by
//! 1.3 comes back at 1.3), σ measured from the beats (`sigma = "auto"`, white and AR(1)
//! noise), misfits named (a recording of another patient, or one scaled by 1.5 with its gain
//! fixed), and the new fields' bad values refused by name.

mod common;

use std::path::Path;

use common::{SteadyRun, paper_run, steady_run, truth_toml};
use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::fit::patients::scanner_patient;
use fetalfarm_shared::fit::recordings::{self, Loaded, Take, Unit, estimate_noise, synthesize};
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::posterior;
use fetalfarm_shared::methods::study::run_study;
use fetalfarm_shared::model::tracings::tr;
use fetalfarm_shared::report::study::{Study, results_json};
use fetalfarm_shared::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

const HR: f64 = 140.0;

fn velocity(i: usize) -> Unit {
    Unit::CmPerS {
        diameter_cm: recordings::site_diameter_cm(i),
        profile: 0.5,
    }
}

/// A recording's CSV: `take` of the series (no noise from `synthesize`), times `scale`, plus
/// AR(1) noise of lag-one correlation `rho` and marginal sd `noise` of the clean peak.
fn record(
    run: &SteadyRun,
    i: usize,
    unit: Unit,
    take: &Take,
    scale: f64,
    rho: f64,
    rng: &mut ChaCha8Rng,
) -> String {
    let clean = synthesize(
        &run.t,
        run.series(i),
        unit,
        &Take {
            noise: 0.0,
            ..*take
        },
        rng,
    );
    let rows: Vec<(f64, f64)> = clean
        .lines()
        .skip(1)
        .map(|l| {
            let (a, b) = l.split_once(',').unwrap();
            (a.parse().unwrap(), scale * b.parse::<f64>().unwrap())
        })
        .collect();
    let peak = rows.iter().fold(0.0f64, |m, r| m.max(r.1.abs()));
    let mut e = 0.0;
    let mut out = String::from("t,value\n");
    for (k, (t, v)) in rows.iter().enumerate() {
        let z: f64 = StandardNormal.sample(rng);
        e = if k == 0 {
            z
        } else {
            rho * e + (1.0 - rho * rho).sqrt() * z
        };
        out.push_str(&format!("{t:.6},{:.6}\n", v + take.noise * peak * e));
    }
    out
}

fn take(k: usize, beats: f64, rate_hz: f64, noise: f64) -> Take {
    let period = 60.0 / HR;
    Take {
        start: (15.0 + 0.23 * k as f64) * period + 0.0071 * k as f64,
        rate_hz,
        samples: (beats * period * rate_hz).round() as usize,
        noise,
    }
}

#[test]
fn sigma_auto_measures_white_and_ar1_noise_within_20_percent() {
    let ps = scanner_patient(7);
    let run = steady_run(&ps, HR);
    let period = 60.0 / HR;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for (rho, label) in [(0.0, "white"), (0.7, "AR(1)")] {
        for (k, &i) in [tr::Q_MITR, tr::Q_AA, tr::Q_VDUC, tr::Q_MCA, tr::Q_TRIC]
            .iter()
            .enumerate()
        {
            // Own clocks: 3–5 beats at 150–250 Hz, never a whole number of samples a beat.
            let rate = [153.0, 251.0, 187.5, 211.0, 173.0][k];
            let beats = [3.2, 4.6, 3.9, 5.0, 3.4][k];
            let unit = velocity(i);
            let text = record(
                &run,
                i,
                unit,
                &take(k, beats, rate, 0.03),
                1.0,
                rho,
                &mut rng,
            );
            let (t, v, lines) = recordings::parse_csv(&text, "r.csv", "x").unwrap();
            let rec = Loaded {
                tracing: i,
                file: "r.csv".into(),
                unit,
                sigma: None,
                angle_deg: 0.0,
                gain: None,
                t,
                v,
                lines,
            };
            let avg = recordings::average_beats(&rec, period, 1000).unwrap();
            let e = estimate_noise(&rec, period, avg.beats).unwrap();
            // The noise was 3% of the clean peak; σ is relative to the noisy one.
            let clean_peak =
                run.series(i).iter().fold(0.0f64, |m, x| m.max(x.abs())) / unit.factor();
            let truth = 0.03 * clean_peak / rec.peak();
            assert!(
                (e.sigma / truth - 1.0).abs() < 0.2,
                "{label} noise on {}: σ {:.4} measured, {truth:.4} true ({e:?})",
                TRACING_NAMES[i],
                e.sigma
            );
            assert!(
                (e.rho - rho).abs() < 0.15,
                "{label} noise on {}: ρ {:.3} measured, {rho} true",
                TRACING_NAMES[i],
                e.rho
            );
        }
    }
}

fn write(dir: &Path, name: &str, body: &str) {
    std::fs::write(dir.join(name), body).unwrap();
}

/// Six velocity recordings of `ps` taken from `source`'s stretch (3–5 beats, 150–250 Hz,
/// AR(1) noise 3%), recording `k`
/// scaled by `scale[k]`; `extra[k]` is appended to its `[[recording]]`, `foreign` replaces
/// the ductus venosus' recording by another patient's. Returns the job file.
fn exam_job(
    source: fn(&ParameterSet, f64) -> SteadyRun,
    dir: &Path,
    ps: &ParameterSet,
    scale: [f64; 6],
    extra: [&str; 6],
    foreign: Option<&ParameterSet>,
    head: &str,
) -> std::path::PathBuf {
    let run = source(ps, HR);
    let other = foreign.map(|q| source(q, HR));
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let mut job = format!(
        "guesses = 1\nseed = 2\nheart_rate = {HR}\nfree = [\"R_PLAC\", \"C_PLAC\", \"R_BR\", \"E_sysL\"]\n{head}\n[psi]\nblock = 40\nbudget = 201\n[lm]\nmax_iterations = 15\n"
    );
    let sites = [
        tr::Q_MCA,
        tr::Q_AOM,
        tr::Q_VDUC,
        tr::Q_AODT,
        tr::Q_AA,
        tr::Q_MITR,
    ];
    for (k, &i) in sites.iter().enumerate() {
        let unit = velocity(i);
        let rate = [153.0, 251.0, 187.5, 211.0, 173.0, 199.0][k];
        let beats = [3.2, 4.6, 3.9, 5.0, 3.4, 4.1][k];
        let src = match (&other, i) {
            (Some(o), tr::Q_VDUC) => o,
            _ => &run,
        };
        let name = format!("r{k}.csv");
        let text = record(
            src,
            i,
            unit,
            &take(k, beats, rate, 0.03),
            scale[k],
            0.7,
            &mut rng,
        );
        write(dir, &name, &text);
        job.push_str(&format!(
            "\n[[recording]]\ntracing = \"{}\"\nfile = \"{name}\"\nunit = \"cm/s\"\ndiameter_cm = {}\n{}\n",
            TRACING_NAMES[i],
            recordings::site_diameter_cm(i),
            extra[k]
        ));
    }
    let path = dir.join("job.toml");
    write(dir, "job.toml", &job);
    path
}

fn fit(path: &Path, ps: &ParameterSet) -> (Study, serde_json::Value) {
    let spec = JobSpec::from_toml_file(path).unwrap();
    let job = spec.resolve_with(Some(&truth_toml(ps)), None).unwrap();
    let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
    let runs = run_study(&job, &ev, &|_| {});
    let posteriors = posterior::of_runs(&job, &runs, 2);
    let study = Study {
        job,
        runs,
        pi_spread: Vec::new(),
        wall_seconds: 1.0,
        threads: 2,
        posteriors,
    };
    let v = serde_json::from_str(&results_json(&study)).unwrap();
    (study, v)
}

fn recording<'a>(v: &'a serde_json::Value, tracing: &str) -> &'a serde_json::Value {
    v["recordings"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["summary"]["tracing"] == tracing)
        .unwrap()
}

/// One recording 30% high (its stated flow is 1.3 × the true one): with the default free
/// gains its scale comes back with an interval holding 1.3, the others' hold 1, the free
/// parameters are recovered, and no recording is named a misfit.
#[test]
fn a_recording_scaled_by_1_3_comes_back_with_its_gain_interval_holding_1_3() {
    let dir = tempfile::tempdir().unwrap();
    let ps = scanner_patient(6);
    // The paper's scheme, data and fit alike (its model is the data's exactly): the gains'
    // own coverage, free of the solver's step error.
    let path = exam_job(
        paper_run,
        dir.path(),
        &ps,
        [1.0, 1.0, 1.0, 1.0, 1.3, 1.0],
        [""; 6],
        None,
        "solver = \"paper\"",
    );
    let (study, v) = fit(&path, &ps);
    let aa = recording(&v, "Q_AA");
    let g = &aa["gain"];
    let [lo, hi] = [
        g["interval95"][0].as_f64().unwrap(),
        g["interval95"][1].as_f64().unwrap(),
    ];
    assert!(lo <= 1.3 && 1.3 <= hi, "Q_AA scale {g}");
    // The implied diameter, the one that gives the flow the model sees, is the stated one
    // over √1.3, within its interval.
    let d = recordings::site_diameter_cm(tr::Q_AA) / 1.3f64.sqrt();
    let di = &g["implied_diameter_interval95_cm"];
    assert!(
        di[0].as_f64().unwrap() <= d && d <= di[1].as_f64().unwrap(),
        "{di} against {d}"
    );
    let mut held = 0;
    for r in v["recordings"].as_array().unwrap() {
        let i = &r["gain"]["interval95"];
        if r["summary"]["tracing"] != "Q_AA"
            && i[0].as_f64().unwrap() <= 1.0
            && 1.0 <= i[1].as_f64().unwrap()
        {
            held += 1;
        }
        // σ was measured (3% AR(1) of ρ 0.7).
        let noise = &r["summary"]["noise"];
        assert!(
            (noise["rho"].as_f64().unwrap() - 0.7).abs() < 0.15,
            "{noise}"
        );
    }
    let gains: Vec<String> = v["recordings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| format!("{} {}", r["summary"]["tracing"], r["gain"]["interval95"]))
        .collect();
    assert!(
        held >= 4,
        "{held} of 5 unscaled recordings' intervals hold 1: {gains:?}"
    );
    let post = study.posteriors.last().unwrap().as_ref().unwrap();
    let (hits, n) = post.coverage(&ps);
    assert!(hits >= 3, "{hits}/{n}: {:?}", post.params);
    assert!(
        !v["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w["kind"] == "misfit"),
        "{}",
        v["warnings"]
    );
}

/// A recording of another patient, and one 1.5× too high with its gain fixed, are named as
/// misfits (in results.json's warnings and report.md's first lines).
#[test]
fn a_foreign_or_misscaled_fixed_recording_is_named_as_a_misfit() {
    let dir = tempfile::tempdir().unwrap();
    let ps = scanner_patient(6);
    let other = fetalfarm_shared::fit::patients::growth_restricted(40);
    let path = exam_job(
        steady_run,
        dir.path(),
        &ps,
        [1.0, 1.0, 1.0, 1.0, 1.5, 1.0],
        ["", "", "", "", "gain = \"fixed\"", ""],
        Some(&other),
        "",
    );
    let (study, v) = fit(&path, &ps);
    let named: Vec<&str> = v["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|w| w["kind"] == "misfit")
        .map(|w| w["tracing"].as_str().unwrap())
        .collect();
    assert!(
        named.contains(&"Q_AA") && named.contains(&"Q_VDUC"),
        "misfits named: {named:?}; {}",
        v["warnings"]
    );
    std::fs::create_dir_all(dir.path().join("out")).unwrap();
    fetalfarm_shared::report::study::write_study(&dir.path().join("out"), &study).unwrap();
    let md = std::fs::read_to_string(dir.path().join("out/report.md")).unwrap();
    let head: String = md.lines().take(8).collect::<Vec<_>>().join("\n");
    assert!(
        head.contains("## Warnings") && head.contains("Q_AA (recording) does not fit"),
        "{head}"
    );
}

#[test]
fn bad_gain_and_noise_fields_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let ps = scanner_patient(6);
    let refused = |extra: [&str; 6], head: &str| {
        let path = exam_job(steady_run, dir.path(), &ps, [1.0; 6], extra, None, head);
        JobSpec::from_toml_file(&path)
            .and_then(|s| s.resolve())
            .unwrap_err()
            .to_string()
    };
    let e = refused(["diameter_sd_cm = -0.1", "", "", "", "", ""], "");
    assert!(
        e.contains("diameter_sd_cm must be in [0,") && e.contains("-0.1"),
        "{e}"
    );
    let e = refused(["", "angle_deg = 90", "", "", "", ""], "");
    assert!(e.contains("angle_deg must be in [0, 90)"), "{e}");
    let e = refused(["", "", "gain = \"loose\"", "", "", ""], "");
    assert!(e.contains("gain must be \"free\" or \"fixed\""), "{e}");
    let e = refused(["", "", "", "sigma = \"manual\"", "", ""], "");
    assert!(e.contains("sigma") && e.contains("\"auto\""), "{e}");
    // One beat, σ measured from the beats: refused naming the recording's sigma.
    let path = exam_job(steady_run, dir.path(), &ps, [1.0; 6], [""; 6], None, "");
    let text = std::fs::read_to_string(dir.path().join("r0.csv")).unwrap();
    let one_beat: Vec<&str> = text.lines().take(60).collect();
    write(dir.path(), "r0.csv", &(one_beat.join("\n") + "\n"));
    let e = JobSpec::from_toml_file(&path)
        .unwrap()
        .resolve()
        .unwrap_err();
    assert_eq!(e.field, "recording[0].sigma", "{e}");
    assert!(e.message.contains("sigma = \"auto\""), "{e}");
}

/// Guesses that end in minima whose objectives differ by more than the χ² threshold get the
/// several-modes warning, listing each minimum with its objective and key estimates and
/// saying where LM stopped at its budget; guesses at one minimum get none.
#[test]
fn guesses_in_distinct_minima_get_the_several_modes_warning() {
    use fetalfarm_shared::fit::evaluator::Evaluator;
    use fetalfarm_shared::methods::study::RunResult;
    use fetalfarm_shared::report::warnings::{MODE_GAP, warnings};
    let truth = scanner_patient(3);
    let spec = JobSpec {
        case: Some("B".into()),
        method: "psi+lm".into(),
        guesses: 2,
        noise: 0.02,
        free: Some(vec!["R_PLAC".into(), "E_sysL".into()]),
        ..JobSpec::default()
    };
    let job = spec.resolve_with(Some(&truth_toml(&truth)), None).unwrap();
    let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 1);
    let mut other = truth;
    other
        .set(
            model::params::p::R_PLAC,
            1.3 * truth.get(model::params::p::R_PLAC),
        )
        .unwrap();
    let objectives = ev.objectives(&[truth, other]);
    let (f0, f1) = (objectives[0], objectives[1]);
    assert!(f1 - f0 > MODE_GAP, "{f0} {f1}");
    let run = |guess: u32, estimate: ParameterSet, objective: f64, termination: &str| RunResult {
        method: job.method,
        guess,
        start: estimate,
        estimate,
        objective,
        evaluations: 1,
        seconds: 0.0,
        iterations: 1,
        termination: termination.into(),
        trace: vec![objective],
        enkf: None,
    };
    let study = |runs: Vec<RunResult>| Study {
        job: job.clone(),
        runs,
        pi_spread: Vec::new(),
        wall_seconds: 1.0,
        threads: 1,
        posteriors: vec![None, None],
    };
    let w = warnings(&study(vec![
        run(0, truth, f0, "converged (ftol)"),
        run(1, other, f1, "iteration budget"),
    ]));
    let modes = w
        .iter()
        .find(|w| w.kind == "modes")
        .expect("a modes warning");
    assert!(
        modes.message.contains("several modes")
            && modes
                .message
                .contains(&format!("guess 0 objective {f0:.2}"))
            && modes.message.contains(&format!(
                "guess 1 objective {f1:.2}, LM stopped at its budget"
            ))
            && modes.message.contains("R_PLAC"),
        "{}",
        modes.message
    );
    assert!(w.iter().any(|w| w.kind == "budget"), "{w:?}");
    let w = warnings(&study(vec![
        run(0, truth, f0, "converged (ftol)"),
        run(1, truth, f0 + 0.5, "converged (ftol)"),
    ]));
    // (The paper's scheme's own numerical error may be warned about; not modes.)
    assert!(w.iter().all(|w| w.kind == "numerics"), "{w:?}");
}

/// The exact Jacobian of a recording with a free gain (the variable projection through the
/// shift and the scale, and the gain prior's row) matches central differences.
#[test]
fn a_free_gain_has_exact_derivatives() {
    use fetalfarm_shared::fit::gain::GainPrior;
    use fetalfarm_shared::fit::objective::{Metric, Objective, Targets};
    let ps = scanner_patient(4);
    let cfg = SimConfig {
        heart_rate: Some(HR),
        ..SimConfig::default()
    };
    let run = model::simulate(&ps, &cfg).unwrap();
    let n = run.samples_per_cycle;
    let observed = vec![tr::Q_AA, tr::Q_VDUC];
    // Each 1.2 × the cycle, started 311 steps in.
    let targets = Targets {
        observed: observed.clone(),
        samples: n,
        values: observed
            .iter()
            .map(|&i| {
                let c = run.last_cycle(i);
                (0..n).map(|k| 1.2 * c[(k + 311) % n]).collect()
            })
            .collect(),
    };
    let prior = GainPrior {
        mean_log: 0.05,
        sd_log: 0.25,
    };
    let obj = Objective::bayesian(targets, Metric::L2, Some(vec![0.02; 2]), None)
        .with_alignment(&observed)
        .with_recording_noise(tr::Q_AA, Some(prior), 0.0)
        .with_recording_noise(tr::Q_VDUC, Some(prior), 0.7);
    let rows = obj.data_residual_count();
    assert_eq!(
        rows,
        obj.layout().iter().map(|l| l.data.len() + 1).sum::<usize>()
    );
    let free = [model::params::p::R_PLAC, model::params::p::E_sysL];
    let jac = fetalfarm_shared::fit::jacobian::exact_jacobian(&obj, &cfg, &ps, &free, 1).unwrap();
    let sim = Simulator::new(cfg).unwrap();
    let gain_rows: Vec<usize> = obj.layout().iter().map(|l| l.gain.unwrap().0).collect();
    for (c, &i) in free.iter().enumerate() {
        let column =
            common::central_difference(|q| obj.residuals(&sim.run(q).unwrap()), &ps, i, 1e-5);
        for r in [3, 40, 90, 150]
            .into_iter()
            .chain(gain_rows.iter().copied())
        {
            let (fd, ex) = (column[r], jac.columns[c][r]);
            assert!(
                (fd - ex).abs() < 1e-4 * (1.0 + fd.abs()),
                "row {r}, column {c}: exact {ex} vs differences {fd}"
            );
        }
        // The gain moves with the parameters: its prior row's derivative is not zero.
        assert!(jac.columns[c][gain_rows[0]].abs() > 1e-6);
    }
    // The scale found is the data's 1.2 (the prior pulls it a little towards e^0.05).
    let fits = obj.fits(&run);
    let scale = fits[0].scale.unwrap();
    assert!((scale - 1.2).abs() < 0.01, "{scale}");
}
