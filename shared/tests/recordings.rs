//! Recordings as a scanner gives them: reading (BOM, quoted headers, CRLF), unit
//! conversion, heart-rate estimation, beat averaging, alignment by a continuous circular
//! shift (known whole and fractional shifts recovered, residuals continuous across a change
//! of the best whole-step shift), index
//! targets, every class of bad input named by file and line, and a fit end to end.

mod common;

use std::path::Path;

use common::{central_difference, long_run, times, truth_toml};
use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::fit::objective::{
    Metric, Objective, Targets, best_shift, cycle_at, refine_shift,
};
use fetalfarm_shared::fit::patients::scanner_patient;
use fetalfarm_shared::fit::recordings::{
    self, IndexKind, Loaded, Take, Unit, average_beats, estimate_heart_rate, synthesize,
};
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::posterior;
use fetalfarm_shared::methods::study::run_study;
use fetalfarm_shared::model::tracings::{pulsatility_index, tr};
use fetalfarm_shared::report::study::{Study, results_json};
use fetalfarm_shared::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The default settings at 150 bpm.
fn at_150_bpm() -> SimConfig {
    SimConfig {
        heart_rate: Some(150.0),
        ..SimConfig::default()
    }
}

/// Targets of the tracings `observed`: each `scale` × `run`'s last cycle, started `shift`
/// steps into it.
fn shifted_targets(run: &Tracings, observed: &[usize], shift: usize, scale: f64) -> Targets {
    let n = run.samples_per_cycle;
    Targets {
        observed: observed.to_vec(),
        samples: n,
        values: observed
            .iter()
            .map(|&i| {
                let c = run.last_cycle(i);
                (0..n).map(|k| scale * c[(k + shift) % n]).collect()
            })
            .collect(),
    }
}

fn loaded(t: Vec<f64>, v: Vec<f64>) -> Loaded {
    let lines = (2..t.len() + 2).collect();
    Loaded {
        tracing: tr::Q_MCA,
        file: "test.csv".into(),
        unit: Unit::MlPerS,
        sigma: None,
        angle_deg: 0.0,
        gain: None,
        t,
        v,
        lines,
    }
}

fn cm_per_s(i: usize) -> Unit {
    Unit::CmPerS {
        diameter_cm: recordings::site_diameter_cm(i),
        profile: 0.5,
    }
}

/// How a scanner records tracing `i`: the umbilical vein's pressure in mmHg, a flow as its
/// velocity envelope.
fn scanner_unit(i: usize) -> Unit {
    if i == tr::p_UV {
        Unit::MmHg
    } else {
        cm_per_s(i)
    }
}

#[test]
fn spreadsheet_csv_reads_like_plain_csv() {
    let plain =
        "t,value\n0.0,1.5\n0.005,2.5\n0.01,3.5\n0.015,1\n0.02,2\n0.025,3\n0.03,4\n0.035,5\n";
    let sheet = "\u{feff}\"t\",\"value\"\r\n\"0.0\",1.5\r\n0.005, 2.5\r\n0.01,3.5\r\n0.015,1\r\n\r\n0.02,2\r\n0.025,3\r\n0.03,4\r\n0.035,5\r\n";
    let a = recordings::parse_csv(plain, "a.csv", "Q_MCA").unwrap();
    let b = recordings::parse_csv(sheet, "b.csv", "Q_MCA").unwrap();
    assert_eq!(a.0, b.0);
    assert_eq!(a.1, b.1);
    assert_eq!(a.1[1], 2.5);
    // The lines are the file's: the header is line 1.
    assert_eq!(a.2[0], 2);
    assert_eq!(b.2[4], 7, "after the blank line 6");
    assert_eq!(b.2[7], 10);
    // The value column may be named after the tracing.
    assert!(recordings::parse_csv(&plain.replace("value", "Q_MCA"), "c.csv", "Q_MCA").is_ok());
}

#[test]
fn a_velocity_converts_to_flow_through_the_vessel_area() {
    let u = Unit::CmPerS {
        diameter_cm: 0.3,
        profile: 0.5,
    };
    // Q = 0.5 · v · π·0.3²/4 = 0.0353429 · v.
    assert!((u.factor() - 0.5 * std::f64::consts::PI * 0.09 / 4.0).abs() < 1e-15);
    assert!((u.factor() - 0.035_342_917).abs() < 1e-8);
    assert_eq!(Unit::MlPerS.factor(), 1.0);
    assert_eq!(Unit::MmHg.factor(), 1.0);
    // A recording of the MCA flow taken as its velocity envelope and read back with the same
    // diameter is the flow again.
    let run = long_run(&ParameterSet::reference(), 150.0);
    let t = times(&run);
    let take = Take {
        start: 7.1,
        rate_hz: 200.0,
        samples: 240,
        noise: 0.0,
    };
    let unit = cm_per_s(tr::Q_MCA);
    let text = synthesize(
        &t,
        run.series(tr::Q_MCA),
        unit,
        &take,
        &mut ChaCha8Rng::seed_from_u64(1),
    );
    let (rt, rv, _) = recordings::parse_csv(&text, "mca.csv", "Q_MCA").unwrap();
    let peak_v = rv.iter().fold(0.0f64, |m, v| m.max(*v));
    let peak_q = run
        .last_cycle(tr::Q_MCA)
        .iter()
        .fold(0.0f64, |m, v| m.max(*v));
    // Velocities of a fetal Doppler's scale.
    assert!(peak_v > 20.0 && peak_v < 150.0, "{peak_v}");
    assert!(
        (peak_v * unit.factor() / peak_q - 1.0).abs() < 0.02,
        "{peak_v} cm/s · {} vs {peak_q} ml/s",
        unit.factor()
    );
    assert!((rt[1] - rt[0] - 0.005).abs() < 1e-9);
}

#[test]
fn beats_average_onto_one_cycle_and_the_spread_is_the_noise() {
    // A known periodic shape at 0.4 s, 200 Hz, 3 beats from an arbitrary start.
    let period = 0.4;
    let f = |t: f64| {
        let p = std::f64::consts::TAU * t / period;
        5.0 + 3.0 * p.sin() + (2.0 * p + 0.4).cos()
    };
    let t: Vec<f64> = (0..240).map(|i| 7.3217 + i as f64 / 200.0).collect();
    let v: Vec<f64> = t.iter().map(|&x| f(x)).collect();
    let rec = loaded(t.clone(), v);
    let avg = average_beats(&rec, period, 1000).unwrap();
    assert_eq!(avg.beats, 3);
    assert_eq!(avg.samples_used, 240);
    for (k, &y) in avg.cycle.iter().enumerate() {
        let want = f(7.3217 + k as f64 * period / 1000.0);
        // Linear interpolation at 200 Hz: within h²/8·|f''| ≈ 5e-3.
        assert!((y - want).abs() < 6e-3, "phase {k}: {y} vs {want}");
    }
    assert!(avg.spread < 1e-3, "{}", avg.spread);
    // With 2% noise: the spread is about the noise (interpolation averages some away), and
    // the mean beat is within the noise over √3 of the shape.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let noisy: Vec<f64> = t
        .iter()
        .map(|&x| {
            let z: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
            f(x) + 0.02 * 9.0 * z
        })
        .collect();
    let avg = average_beats(&loaded(t, noisy), period, 1000).unwrap();
    let peak = avg.cycle.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let rel = avg.spread * peak / 9.0;
    assert!(
        (0.01..0.025).contains(&rel),
        "spread {rel} of the noise level 0.02"
    );
    let rms = (avg
        .cycle
        .iter()
        .enumerate()
        .map(|(k, y)| (y - f(7.3217 + k as f64 * period / 1000.0)).powi(2))
        .sum::<f64>()
        / 1000.0)
        .sqrt();
    assert!(rms < 0.02 * 9.0 / 3f64.sqrt(), "{rms}");
}

#[test]
fn the_heart_rate_is_estimated_from_the_recordings() {
    for (hr, seed) in [(150.0, 1), (128.0, 2)] {
        let ps = scanner_patient(seed);
        let run = long_run(&ps, hr);
        let t = times(&run);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let recs: Vec<Loaded> = [
            tr::Q_MCA,
            tr::Q_AOM,
            tr::Q_VDUC,
            tr::Q_AODT,
            tr::p_UV,
            tr::Q_AA,
        ]
        .iter()
        .enumerate()
        .map(|(k, &i)| {
            let unit = scanner_unit(i);
            let take = Take {
                start: 17.0 * 60.0 / hr + 0.0537 * k as f64,
                rate_hz: 200.0,
                samples: (3.0 * 60.0 / hr * 200.0) as usize,
                noise: 0.02,
            };
            let text = synthesize(&t, run.series(i), unit, &take, &mut rng);
            let (t, v, lines) = recordings::parse_csv(&text, "r.csv", "x").unwrap();
            Loaded {
                tracing: i,
                file: format!("r{k}.csv"),
                unit,
                sigma: None,
                angle_deg: 0.0,
                gain: None,
                t,
                v: v.iter().map(|v| v * unit.factor()).collect(),
                lines,
            }
        })
        .collect();
        let e = estimate_heart_rate(&recs).unwrap();
        assert!((e.bpm - hr).abs() < 1.0, "{hr} bpm estimated as {}", e.bpm);
        assert!(e.standard_error_bpm < 1.0, "{e:?}");
    }
}

/// A known shift is recovered: the target is the trial cycle rotated by s, and the
/// objective finds s and fits exactly.
#[test]
fn the_alignment_recovers_a_known_shift() {
    let run = model::simulate(&scanner_patient(3), &at_150_bpm()).unwrap();
    let n = run.samples_per_cycle;
    for s0 in [0usize, 7, 237, 500, 999] {
        let observed = vec![tr::Q_AA, tr::Q_MCA, tr::p_UV, tr::Q_VDUC];
        let targets = shifted_targets(&run, &observed, s0, 1.0);
        let obj = Objective::bayesian(targets.clone(), Metric::L2, Some(vec![0.02; 4]), None)
            .with_alignment(&observed);
        for f in obj.fits(&run) {
            let s = f.shift.unwrap();
            let d = (s - s0 as f64).abs();
            assert!(
                d.min(n as f64 - d) < 1e-6,
                "{}: shift {s} for {s0}",
                f.tracing
            );
            assert!(f.chi2 < 1e-12, "{}", f.chi2);
        }
        // Without alignment the same targets fit badly (unless not shifted).
        let plain = Objective::bayesian(targets, Metric::L2, Some(vec![0.02; 4]), None);
        let chi2 = plain.value(&run);
        assert!(
            !(100..900).contains(&s0) || chi2 > 1e3,
            "shift {s0}: χ² {chi2} unaligned"
        );
        // The shift search on its own: a target sampled every 10th step, rotated.
        let c = run.last_cycle(tr::Q_AA);
        let samples: Vec<usize> = (0..n).step_by(10).collect();
        let target: Vec<f64> = samples.iter().map(|&k| c[(k + s0) % n]).collect();
        assert_eq!(best_shift(c, &samples, &target), s0);
    }
}

/// Points of a recording of tracing `i` of `run`'s cycle (n steps) sampled at 200 Hz from
/// phase `s_true` (in model steps, fractional): 80 points a beat of 1000 steps, each the
/// cycle linearly interpolated at its time, as a scanner export of the run would be.
fn fractional_points(run: &Tracings, i: usize, s_true: f64) -> Vec<(f64, f64, usize)> {
    let c = run.last_cycle(i);
    let n = c.len();
    let spacing = n as f64 / 80.0;
    (0..80)
        .map(|p| {
            let pos = p as f64 * spacing;
            let x = (pos + s_true).rem_euclid(n as f64);
            let (k, f) = (x.floor() as usize % n, x - x.floor());
            (pos, c[k] + f * (c[(k + 1) % n] - c[k]), 3)
        })
        .collect()
}

/// A known fractional shift is recovered to a small fraction of a step: recordings sampled at
/// 200 Hz starting between the model's steps, from the run's own cycle.
#[test]
fn the_alignment_recovers_a_fractional_shift() {
    let run = model::simulate(&scanner_patient(3), &at_150_bpm()).unwrap();
    let n = run.samples_per_cycle;
    let observed = vec![tr::Q_AA, tr::Q_MCA, tr::Q_AOM, tr::Q_VDUC];
    for s_true in [0.5, 7.25, 237.37, 500.81, 999.6] {
        let targets = shifted_targets(&run, &observed, 0, 1.0);
        let mut obj = Objective::bayesian(targets, Metric::L2, Some(vec![0.02; 4]), None)
            .with_alignment(&observed);
        for &i in &observed {
            let pts = fractional_points(&run, i, s_true);
            let peak = run.last_cycle(i).iter().fold(0.0f64, |m, v| m.max(v.abs()));
            obj = obj.with_recording_points(i, &pts, 1.0 / (0.02 * peak));
        }
        for f in obj.fits(&run) {
            let s = f.shift.unwrap();
            let d = (s - s_true).abs();
            let d = d.min(n as f64 - d);
            // The data are the cycle read linearly between steps, the fit reads it by
            // Catmull-Rom: the two differ a little on the steepest stretches.
            assert!(d < 0.05, "{}: shift {s} for {s_true}", f.tracing);
            // The misfit is that interpolation difference only, far below 2% noise.
            assert!(
                f.chi2 / (f.n as f64) < 0.01,
                "{}: χ²/n {}",
                f.tracing,
                f.chi2 / f.n as f64
            );
        }
    }
    // The refinement on its own, on a smooth periodic wave whose value between the steps is
    // known exactly: a steep upstroke (a high power of a cosine) and a second hump.
    let n = 1000;
    let wave = |x: f64| {
        let ph = std::f64::consts::TAU * x / n as f64;
        let up = (0.5 + 0.5 * ph.cos()).powi(12);
        up + 0.3 * (0.5 + 0.5 * (ph - 2.0).cos()).powi(4)
    };
    let cycle: Vec<f64> = (0..n).map(|k| wave(k as f64)).collect();
    let pos: Vec<f64> = (0..80).map(|p| p as f64 * 12.5).collect();
    let w = vec![1.0; pos.len()];
    for s_true in [0.3, 123.45, 640.5, 999.9] {
        let target: Vec<f64> = pos.iter().map(|&x| wave(x + s_true)).collect();
        let whole: Vec<usize> = pos.iter().map(|&x| x.floor() as usize).collect();
        let s0 = best_shift(&cycle, &whole, &target);
        let s = refine_shift(&cycle, &pos, &w, &target, s0);
        let d = (s - s_true).abs();
        assert!(
            d.min(n as f64 - d) < 1e-3,
            "shift {s} for {s_true} (whole {s0})"
        );
        assert!((cycle_at(&cycle, 3.5) - wave(3.5)).abs() < 1e-6);
    }
}

/// The residuals are continuous in the parameters where the best whole-step shift changes:
/// along a line in E_sysL the recording's best whole-step shift moves by steps, while the
/// residuals change smoothly, by about as much from one point to the next at the change as
/// elsewhere. A shift in whole steps jumps there by more than the noise.
#[test]
fn residuals_are_continuous_across_a_change_of_the_whole_step_shift() {
    use fetalfarm_shared::model::params::p;
    let ps = scanner_patient(2);
    let sim = Simulator::new(at_150_bpm()).unwrap();
    let run = sim.run(&ps).unwrap();
    let i = tr::Q_AA;
    let pts = fractional_points(&run, i, 311.4);
    let peak = run.last_cycle(i).iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let obj = Objective::bayesian(
        shifted_targets(&run, &[i], 0, 1.0),
        Metric::L2,
        Some(vec![0.02]),
        None,
    )
    .with_alignment(&[i])
    .with_recording_points(i, &pts, 1.0 / (0.02 * peak));
    let whole: Vec<usize> = pts.iter().map(|q| q.0.floor() as usize).collect();
    let y: Vec<f64> = pts.iter().map(|q| q.1).collect();
    // 41 points over ±4% of E_sysL.
    let mut rows = Vec::new();
    for k in 0..=40 {
        let mut q = ps;
        q.set(
            p::E_sysL,
            ps.get(p::E_sysL) * (1.0 + 0.002 * (k as f64 - 20.0)),
        )
        .unwrap();
        let t = sim.run(&q).unwrap();
        let c = t.last_cycle(i);
        let s0 = best_shift(c, &whole, &y);
        // The same residuals with the shift held at its whole step.
        let at_whole: Vec<f64> = pts
            .iter()
            .map(|q| (cycle_at(c, q.0 + s0 as f64) - q.1) * 3f64.sqrt() / (0.02 * peak))
            .collect();
        rows.push((s0, obj.residuals(&t), at_whole));
    }
    let step = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
    };
    let mut changes = 0;
    for k in 0..40 {
        let (s_a, r_a, w_a) = &rows[k];
        let (s_b, r_b, w_b) = &rows[k + 1];
        let d = step(r_a, r_b);
        if s_a != s_b {
            changes += 1;
            // The neighbouring increments without a change of the whole step.
            let near: f64 = [k.saturating_sub(1), (k + 1).min(39)]
                .iter()
                .filter(|&&j| rows[j].0 == rows[j + 1].0)
                .map(|&j| step(&rows[j].1, &rows[j + 1].1))
                .fold(0.0, f64::max);
            assert!(
                d < 2.0 * near.max(1e-3) && d < 0.1,
                "E_sysL step {k}: whole shift {s_a} → {s_b}, residuals move by {d} (σ), \
                 {near} at the neighbouring steps"
            );
            // Held at whole steps, the residuals jump by more than σ on the upstroke (1.3σ
            // here, against 0.05σ for the continuous shift).
            assert!(step(w_a, w_b) > 0.5, "whole-step jump {}", step(w_a, w_b));
        }
    }
    assert!(
        changes >= 1,
        "no change of the whole-step shift along the line"
    );
}

/// The exact Jacobian of aligned recordings and index targets matches central differences.
#[test]
fn aligned_and_index_residuals_have_exact_derivatives() {
    let ps = scanner_patient(4);
    let cfg = at_150_bpm();
    let run = model::simulate(&ps, &cfg).unwrap();
    let observed = vec![tr::Q_AA, tr::Q_VDUC];
    let obj = Objective::bayesian(
        shifted_targets(&run, &observed, 311, 1.03),
        Metric::L2,
        Some(vec![0.02; 2]),
        None,
    )
    .with_alignment(&observed)
    .with_indices(&[
        (tr::Q_AOM, IndexKind::Pi, 1.0, 0.05),
        (tr::Q_MCA, IndexKind::Ri, 0.8, 0.05),
        (tr::Q_AODT, IndexKind::Sd, 4.0, 0.2),
        (tr::Q_VDUC, IndexKind::Mean, 8.0, 1.0),
        (tr::Q_AA, IndexKind::Peak, 30.0, 2.0),
    ]);
    let free = [
        fetalfarm_shared::model::params::p::R_PLAC,
        fetalfarm_shared::model::params::p::E_sysL,
    ];
    let jac = fetalfarm_shared::fit::jacobian::exact_jacobian(&obj, &cfg, &ps, &free, 1).unwrap();
    let sim = Simulator::new(cfg).unwrap();
    for (c, &i) in free.iter().enumerate() {
        let column = central_difference(|q| obj.residuals(&sim.run(q).unwrap()), &ps, i, 1e-5);
        let rows = obj.data_residual_count();
        // The index rows (the last five) and the aligned rows.
        for r in (0..rows).rev().take(5).chain([3, 40, 90]) {
            let fd = column[r];
            let ex = jac.columns[c][r];
            assert!(
                (fd - ex).abs() < 1e-4 * (1.0 + fd.abs()),
                "row {r}, column {c}: exact {ex} vs differences {fd}"
            );
        }
    }
}

fn write(dir: &Path, name: &str, body: &str) {
    std::fs::write(dir.join(name), body).unwrap();
}

/// Writes six recordings of `ps` at `hr` bpm into `dir` and a job file listing them; returns
/// the job file's path.
fn scanner_job(
    dir: &Path,
    ps: &ParameterSet,
    hr: f64,
    heart_rate_line: &str,
    extra: &str,
) -> std::path::PathBuf {
    let run = long_run(ps, hr);
    let t = times(&run);
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let mut job = format!(
        "guesses = 1\nseed = 2\nsigma = 0.02\nfree = [\"R_PLAC\", \"C_PLAC\", \"R_BR\", \"E_sysL\"]\n{heart_rate_line}\n[psi]\nblock = 40\nbudget = 201\n[lm]\nmax_iterations = 12\n"
    );
    for (k, &i) in [
        tr::Q_MCA,
        tr::Q_AOM,
        tr::Q_VDUC,
        tr::Q_AODT,
        tr::Q_AA,
        tr::p_UV,
    ]
    .iter()
    .enumerate()
    {
        let unit = scanner_unit(i);
        let take = Take {
            start: (17.0 + 0.17 * k as f64) * 60.0 / hr + 0.0123 * k as f64,
            rate_hz: 200.0,
            samples: (3.0 * 60.0 / hr * 200.0).round() as usize,
            noise: 0.02,
        };
        let name = format!("r{k}.csv");
        write(
            dir,
            &name,
            &synthesize(&t, run.series(i), unit, &take, &mut rng),
        );
        job.push_str(&format!(
            "\n[[recording]]\ntracing = \"{}\"\nfile = \"{name}\"\nunit = \"{}\"\n",
            TRACING_NAMES[i],
            unit.label()
        ));
        if let Unit::CmPerS { diameter_cm, .. } = unit {
            job.push_str(&format!("diameter_cm = {diameter_cm}\n"));
        }
    }
    job.push_str(extra);
    let path = dir.join("job.toml");
    write(dir, "job.toml", &job);
    path
}

fn refused(path: &Path) -> String {
    let e = JobSpec::from_toml_file(path)
        .unwrap()
        .resolve()
        .unwrap_err();
    e.to_string()
}

#[test]
fn every_class_of_bad_recording_is_named_by_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ps = scanner_patient(2);
    let job = scanner_job(d, &ps, 150.0, "heart_rate = 150", "");
    assert!(JobSpec::from_toml_file(&job).unwrap().resolve().is_ok());
    // The EnKF is refused, naming the field and saying why.
    for method in ["enkf", "enkf+lm"] {
        let mut spec = JobSpec::from_toml_file(&job).unwrap();
        spec.method = method.into();
        let e = spec.resolve().unwrap_err().to_string();
        assert!(
            e.contains("method") && e.contains("its start is unknown") && e.contains("psi+lm"),
            "{e}"
        );
    }
    let good = std::fs::read_to_string(d.join("r0.csv")).unwrap();
    let lines: Vec<&str> = good.lines().collect();

    // Fewer than two beats: the first 1.5 beats (120 samples at 200 Hz, 150 bpm).
    write(d, "r0.csv", &(lines[..121].join("\n") + "\n"));
    let e = refused(&job);
    assert!(
        e.contains("r0.csv, line 121") && e.contains("at least two beats"),
        "{e}"
    );

    // A period that does not match the heart rate: the job says 120 bpm.
    write(d, "r0.csv", &good);
    let job120 = scanner_job(d, &ps, 150.0, "heart_rate = 120", "");
    let e = refused(&job120);
    assert!(
        e.contains(".csv: lines 2–241") && e.contains("does not match the heart rate 120.0 bpm"),
        "{e}"
    );
    // ... and, without a heart rate, a recording of another patient's rate among the others.
    let job = scanner_job(d, &ps, 150.0, "", "");
    let other = long_run(&ps, 120.0);
    let text = synthesize(
        &times(&other),
        other.series(tr::Q_MCA),
        cm_per_s(tr::Q_MCA),
        &Take {
            start: 8.0,
            rate_hz: 200.0,
            samples: 300,
            noise: 0.02,
        },
        &mut ChaCha8Rng::seed_from_u64(3),
    );
    write(d, "r0.csv", &text);
    let e = refused(&job);
    assert!(
        e.contains("r0.csv: lines 2–301") && e.contains("the other recordings' every 0.400 s"),
        "{e}"
    );
    write(d, "r0.csv", &good);

    // Time that does not increase: line 6 repeats line 5's time.
    let mut bad: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
    let t4 = bad[4].split(',').next().unwrap().to_string();
    bad[5] = format!("{t4},1.0");
    write(d, "r1.csv", &(bad.join("\n") + "\n"));
    let e = refused(&job);
    assert!(
        e.contains("r1.csv, line 6") && e.contains("time does not increase"),
        "{e}"
    );

    // NaN, on line 9 of another file.
    let mut bad: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
    let t8 = bad[8].split(',').next().unwrap().to_string();
    bad[8] = format!("{t8},NaN");
    write(d, "r1.csv", &(bad.join("\n") + "\n"));
    let e = refused(&job);
    assert!(e.contains("r1.csv, line 9") && e.contains("NaN"), "{e}");
    write(d, "r1.csv", &good);

    // The job file's own entries, by the line of their [[recording]]: a velocity without a
    // diameter, an unknown tracing, a tracing given twice.
    let text = std::fs::read_to_string(&job).unwrap();
    let first = text.lines().position(|l| l == "[[recording]]").unwrap() + 1;
    let no_d = text.replacen("diameter_cm = 0.57\n", "", 1);
    write(d, "job.toml", &no_d);
    let e = refused(&job);
    assert!(
        e.contains("job.toml") && e.contains(&format!("line {first}")) && e.contains("diameter_cm"),
        "{e}"
    );
    write(d, "job.toml", &text.replacen("\"Q_MCA\"", "\"Q_MCX\"", 1));
    let e = refused(&job);
    assert!(
        e.contains(&format!("line {first}")) && e.contains("unknown tracing `Q_MCX`"),
        "{e}"
    );
    let twice = text.replacen("\"Q_AOM\"", "\"Q_MCA\"", 1);
    let second = twice
        .lines()
        .enumerate()
        .filter(|(_, l)| *l == "[[recording]]")
        .nth(1)
        .unwrap()
        .0
        + 1;
    write(d, "job.toml", &twice);
    let e = refused(&job);
    assert!(
        e.contains(&format!("line {second}")) && e.contains("given twice"),
        "{e}"
    );
    // A pressure recorded in cm/s.
    write(
        d,
        "job.toml",
        &text.replacen("unit = \"mmHg\"", "unit = \"cm/s\"\ndiameter_cm = 0.3", 1),
    );
    let e = refused(&job);
    assert!(e.contains("p_UV is in mmHg"), "{e}");
    write(d, "job.toml", &text);
    assert!(JobSpec::from_toml_file(&job).unwrap().resolve().is_ok());
}

/// Six recordings of a 150-bpm patient, no heart rate in the job: the rate is estimated,
/// the four free parameters are recovered within their intervals, and results.json and the
/// report show each recording's shift, beats and fit. An index target rides along.
#[test]
fn six_recordings_fit_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let ps = scanner_patient(5);
    let run = model::simulate(&ps, &at_150_bpm()).unwrap();
    let pi = pulsatility_index(run.last_cycle(tr::Q_APOL));
    let index = format!(
        "\n[[index]]\ntracing = \"Q_APOL\"\nkind = \"PI\"\nvalue = {pi}\nsd = {}\n",
        0.05 * pi
    );
    let path = scanner_job(dir.path(), &ps, 150.0, "", &index);
    let spec = JobSpec::from_toml_file(&path).unwrap();
    let job = spec.resolve_with(Some(&truth_toml(&ps)), None).unwrap();
    let est = job.heart_rate_estimate.clone().unwrap();
    assert!((est.bpm - 150.0).abs() < 1.0, "{est:?}");
    assert_eq!(
        job.objective.targets.samples,
        job.sim.steps_per_cycle().unwrap()
    );
    assert_eq!(job.recordings.len(), 6);
    assert!(
        job.recordings.iter().all(|r| r.beats == 3),
        "{:?}",
        job.recordings
    );
    assert_eq!(job.observed_label, "recordings(6)+indices(1)");
    let ev = LocalEvaluator::new(job.objective.clone(), job.sim, 2);
    let runs = run_study(&job, &ev, &|_| {});
    let posts = posterior::of_runs(&job, &runs, 2);
    let post = posts.last().unwrap().as_ref().unwrap();
    let (hits, n) = post.coverage(&ps);
    assert_eq!(n, 4);
    assert!(
        hits >= 3,
        "{hits}/4 intervals hold the truth: {:?}",
        post.params
    );
    let chi2_n = post.data_chi2 / post.data_n as f64;
    assert!((0.5..1.5).contains(&chi2_n), "χ²/n {chi2_n}");
    let study = Study {
        job: job.clone(),
        runs,
        pi_spread: Vec::new(),
        wall_seconds: 1.0,
        threads: 2,
        posteriors: posts,
    };
    let v: serde_json::Value = serde_json::from_str(&results_json(&study)).unwrap();
    assert!((v["heart_rate_bpm"].as_f64().unwrap() - 150.0).abs() < 1.0);
    assert_eq!(
        v["job"]["heart_rate"]["source"],
        "estimated from the recordings"
    );
    let recs = v["recordings"].as_array().unwrap();
    assert_eq!(recs.len(), 6);
    let period = job.sim.timing().unwrap().t_c;
    for r in recs {
        assert_eq!(r["summary"]["beats"], 3);
        // The recording of file r{k} started at (17 + 0.17k) beats + 0.0123k s: the fitted
        // shift is that phase of the cycle (within a few steps).
        let file = r["summary"]["file"].as_str().unwrap();
        let k_file: usize = file[file.len() - 5..file.len() - 4].parse().unwrap();
        let start_k = (17.0 + 0.17 * k_file as f64) * 0.4 + 0.0123 * k_file as f64;
        let phase_k = (start_k / 0.4).fract() * period;
        let shift = r["shift_s"].as_f64().unwrap();
        let d = (shift - phase_k).abs();
        let d = d.min(period - d);
        assert!(
            d < 0.004,
            "{file}: shift {shift} s, start phase {phase_k} s"
        );
        assert!(r["fit_rms"].as_f64().unwrap() < 0.05, "{r}");
    }
    std::fs::create_dir_all(dir.path().join("out")).unwrap();
    fetalfarm_shared::report::study::write_study(&dir.path().join("out"), &study).unwrap();
    let md = std::fs::read_to_string(dir.path().join("out/report.md")).unwrap();
    assert!(
        md.contains("## Recordings") && md.contains("estimated from the recordings"),
        "{md}"
    );
    assert!(md.contains("## Index targets"), "{md}");
    // The report names the Jacobian the posterior took: the exact one, as LM's default.
    assert!(job.lm.jacobian.is_dual());
    assert!(
        md.contains("J exact")
            && !md.contains("central differences")
            && md.contains("LM: `exact` Jacobian, at most")
            && md.contains("PSI: blocks of")
            && !md.contains("EnKF:"),
        "{md}"
    );
    assert_eq!(v["runs"][0]["identifiability"]["jacobian"], "exact", "{v}");
}
