//! Recordings as a scanner gives them (docs/RECORDINGS.md): the worked example's files and
//! the study of docs/RESULTS.md.
//!
//! ```sh
//! cargo run --release -p fetalfarm-shared --example scanner_study -- patient examples/scanner
//! # The worked example: six recordings of examples/scanner/patient.toml at 150 bpm, taken
//! # from `fetalfarm simulate --all-cycles` output, 3 beats at 200 Hz from a random start,
//! # flows as velocity envelopes, 2% noise.
//! fetalfarm simulate --params examples/scanner/patient.toml --heart-rate 150 --cycles 21 \
//!     --all-cycles --out /tmp/sim
//! cargo run --release -p fetalfarm-shared --example scanner_study -- record /tmp/sim/tracings.csv examples/scanner
//! # The study: case B's 15 tracings as separate recordings against clean one-cycle targets
//! # with the same noise, the same patient, PSI+LM with GUESSES guesses per route.
//! cargo run --release -p fetalfarm-shared --example scanner_study -- study [GUESSES] [PATIENT] [NOISE_SEED] [steady]
//! ```

use std::path::Path;
use std::time::Instant;

use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::fit::observation::SET_B;
use fetalfarm_shared::fit::patients::scanner_patient;
use fetalfarm_shared::fit::recordings::{
    RecordingSpec, SigmaSpec, Take, Unit, site_diameter_cm, synthesize,
};
use fetalfarm_shared::job::{Job, JobSpec};
use fetalfarm_shared::methods::posterior;
use fetalfarm_shared::methods::study::run_study;
use fetalfarm_shared::model::params::KEY_PARAMS;
use fetalfarm_shared::model::tracings::{TRACING_UNITS, tr};
use fetalfarm_shared::{PARAM_NAMES, ParameterSet, Record, SimConfig, TRACING_NAMES, model};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const HEART_RATE: f64 = 150.0;
const RATE_HZ: f64 = 200.0;
const BEATS: f64 = 3.0;
const NOISE: f64 = 0.02;
const CYCLES: u32 = 21;

fn truth_toml(ps: &ParameterSet) -> String {
    let mut s = String::from("[parameters]\n");
    for (k, v) in ps.to_map() {
        s.push_str(&format!("{k} = {v:?}\n"));
    }
    s
}

/// The unit a site is recorded in: pressures in mmHg, flows as envelope velocities.
fn unit_of(i: usize) -> Unit {
    if TRACING_UNITS[i] == "mmHg" {
        Unit::MmHg
    } else {
        Unit::CmPerS {
            diameter_cm: site_diameter_cm(i),
            profile: 0.5,
        }
    }
}

/// A random take: 3 beats at 200 Hz starting anywhere in cycle 18 of a 21-cycle run, so
/// that the beats are those of the periodic state a fit's 20th cycle stands for.
fn take(rng: &mut ChaCha8Rng) -> Take {
    let period = 60.0 / HEART_RATE;
    Take {
        start: (17.0 + rng.random::<f64>()) * period,
        rate_hz: RATE_HZ,
        samples: (BEATS * period * RATE_HZ).round() as usize,
        noise: NOISE,
    }
}

fn spec_of(i: usize, file: &str, content: Option<String>) -> RecordingSpec {
    let unit = unit_of(i);
    RecordingSpec {
        tracing: TRACING_NAMES[i].to_string(),
        file: file.into(),
        unit: unit.label().to_string(),
        diameter_cm: match unit {
            Unit::CmPerS { diameter_cm, .. } => Some(diameter_cm),
            _ => None,
        },
        profile: None,
        sigma: Some(SigmaSpec::Level(NOISE)),
        // The study's diameters are exact, and its figures (docs/RESULTS.md) were taken
        // with the gains fixed.
        gain: Some("fixed".into()),
        content,
        ..RecordingSpec::default()
    }
}

/// `record TRACINGS.csv DIR`: the worked example's six recordings and its job file.
fn record(csv_path: &Path, dir: &Path) {
    let sites = [
        (tr::Q_MCA, "mca.csv"),
        (tr::Q_AOM, "umbilical_artery.csv"),
        (tr::Q_VDUC, "ductus_venosus.csv"),
        (tr::Q_AODT, "descending_aorta.csv"),
        (tr::Q_AA, "ascending_aorta.csv"),
        (tr::p_UV, "umbilical_vein_pressure.csv"),
    ];
    let mut rdr = csv::Reader::from_path(csv_path).expect("a tracings.csv");
    let header = rdr.headers().expect("a header").clone();
    let col = |name: &str| header.iter().position(|h| h == name).expect("a column");
    let mut t = Vec::new();
    let mut cols: Vec<Vec<f64>> = vec![Vec::new(); sites.len()];
    for rec in rdr.records() {
        let rec = rec.expect("a row");
        t.push(rec[0].parse::<f64>().expect("a time"));
        for (k, &(i, _)) in sites.iter().enumerate() {
            cols[k].push(rec[col(TRACING_NAMES[i])].parse().expect("a value"));
        }
    }
    std::fs::create_dir_all(dir).expect("the directory");
    let mut rng = ChaCha8Rng::seed_from_u64(150);
    let mut job = String::from(
        "# A 150-bpm patient (patient.toml) seen by a scanner: six recordings, 3 beats each at\n\
         # 200 Hz from random starts, flows as velocity envelopes, 2% noise. The heart rate is\n\
         # left out: it is estimated from the recordings. docs/RECORDINGS.md walks through it.\n\
         name = \"scanner example, 150 bpm\"\n\
         truth = \"patient.toml\"   # known here (synthetic): the report scores the estimates\n\
         method = \"psi+lm\"\n\
         guesses = 2\n\
         sigma = 0.02\n",
    );
    for (k, &(i, file)) in sites.iter().enumerate() {
        let unit = unit_of(i);
        let text = synthesize(&t, &cols[k], unit, &take(&mut rng), &mut rng);
        std::fs::write(dir.join(file), text).expect("write a recording");
        job.push_str(&format!(
            "\n[[recording]]\ntracing = \"{}\"\nfile = \"{file}\"\nunit = \"{}\"\n",
            if i == tr::Q_AOM {
                "Q_UA"
            } else {
                TRACING_NAMES[i]
            },
            unit.label()
        ));
        if let Unit::CmPerS { diameter_cm, .. } = unit {
            job.push_str(&format!("diameter_cm = {diameter_cm}\nprofile = 0.5\n"));
        }
    }
    // A clinician's index for a site whose tracing was not exported: the PI of the main
    // pulmonary artery, from the patient's own cycle with a 5% sd.
    let truth = scanner_patient(1);
    let cfg = SimConfig {
        heart_rate: Some(HEART_RATE),
        ..SimConfig::default()
    };
    let run = model::simulate(&truth, &cfg).expect("the patient runs");
    let pi = fetalfarm_shared::model::tracings::pulsatility_index(run.last_cycle(tr::Q_APOL));
    job.push_str(&format!(
        "\n[[index]]\ntracing = \"Q_APOL\"\nkind = \"PI\"\nvalue = {:.3}\nsd = {:.3}\n",
        pi,
        0.05 * pi
    ));
    std::fs::write(dir.join("job.toml"), job).expect("write the job");
    std::fs::write(dir.join("patient.toml"), truth_toml(&truth)).expect("write the patient");
    println!(
        "wrote {} (job.toml, patient.toml, six recordings)",
        dir.display()
    );
}

fn key_error(job: &Job, est: &ParameterSet) -> (f64, f64, &'static str) {
    let truth = job.truth.expect("synthetic");
    let errs: Vec<f64> = KEY_PARAMS
        .iter()
        .map(|&i| 100.0 * ((est.get(i) - truth.get(i)) / truth.get(i)).abs())
        .collect();
    let (k, max) = errs
        .iter()
        .enumerate()
        .fold((0, 0.0), |a, (k, &v)| if v > a.1 { (k, v) } else { a });
    (
        errs.iter().sum::<f64>() / errs.len() as f64,
        max,
        PARAM_NAMES[KEY_PARAMS[k]],
    )
}

/// What a fit gives: each psi+lm guess's key-12 mean |error| and the estimate with the
/// lowest objective.
fn fit(label: &str, job: &Job) -> (Vec<f64>, Option<ParameterSet>) {
    let t0 = Instant::now();
    let ev = LocalEvaluator::new(
        job.objective.clone(),
        job.sim,
        LocalEvaluator::default_threads(),
    );
    let runs = run_study(job, &ev, &|_| {});
    let posts = posterior::of_runs(job, &runs, LocalEvaluator::default_threads());
    let secs = t0.elapsed().as_secs_f64() / job.starts.len() as f64;
    let mut out = Vec::new();
    let best = runs
        .iter()
        .filter(|r| r.method.name() == "psi+lm")
        .min_by(|a, b| a.objective.total_cmp(&b.objective))
        .map(|r| r.estimate);
    for (r, p) in runs.iter().zip(&posts) {
        if r.method.name() != "psi+lm" {
            continue;
        }
        let (mean, max, at) = key_error(job, &r.estimate);
        let (chi, cov) = p.as_ref().map_or(("–".into(), "–".into()), |p| {
            let (h, n) = p.coverage(&job.truth.expect("synthetic"));
            (
                format!("{:.2}", p.data_chi2 / p.data_n as f64),
                format!("{h}/{n}"),
            )
        });
        println!(
            "| {label} | {:.2} | {} | {mean:.1} | {max:.1} ({at}) | {chi} | {cov} | {secs:.0} |",
            job.sim.timing().expect("valid").bpm(),
            r.guess,
        );
        out.push(mean);
    }
    (out, best)
}

/// `study [GUESSES] [PATIENT] [NOISE_SEED] [steady]`: the must-show comparison. With `steady`
/// the recordings are taken from the model's 20th cycle repeated (the very cycle the
/// one-cycle targets are), instead of the run's cycles 18–21 as they come. NOISE_SEED
/// (default 0) draws other starts and noise for the recordings and other noise for the
/// one-cycle targets.
fn study(guesses: u32, patient: u64, noise_seed: u64, steady: bool) {
    let truth = scanner_patient(patient);
    let text = truth_toml(&truth);
    let cfg = SimConfig {
        heart_rate: Some(HEART_RATE),
        cycles: CYCLES,
        record: Record::AllCycles,
        ..SimConfig::default()
    };
    let run = model::simulate(&truth, &cfg).expect("the patient runs");
    let t: Vec<f64> = (0..run.samples).map(|k| run.time(k)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(1000 + patient + 100 * noise_seed);
    let mut starts = Vec::new();
    let recordings: Vec<RecordingSpec> = SET_B
        .iter()
        .map(|&i| {
            let file = format!("{}.csv", TRACING_NAMES[i].to_lowercase());
            let n = run.samples_per_cycle;
            let series: Vec<f64> = if steady {
                let s = run.series(i);
                (0..run.samples).map(|k| s[19 * n + k % n]).collect()
            } else {
                run.series(i).to_vec()
            };
            let tk = take(&mut rng);
            starts.push(tk.start);
            let text = synthesize(&t, &series, unit_of(i), &tk, &mut rng);
            spec_of(i, &file, Some(text))
        })
        .collect();
    let base = JobSpec {
        method: "psi+lm".into(),
        guesses,
        seed: patient + 100 * noise_seed,
        sigma: Some(SigmaSpec::Level(NOISE)),
        ..JobSpec::default()
    };
    let rec_job = JobSpec {
        recordings,
        ..base.clone()
    }
    .resolve_with(Some(&text), None)
    .expect("the recordings' job");
    let est = rec_job.heart_rate_estimate.as_ref().expect("estimated");
    println!(
        "heart rate estimated {:.3} bpm (true {HEART_RATE}), ± {:.3} (standard error); model period {:.4} s",
        est.bpm,
        est.standard_error_bpm,
        rec_job.sim.timing().expect("valid").t_c
    );
    for r in &rec_job.recordings {
        println!(
            "  {}: {} beats, {} samples used, spread {:.2}% of peak, σ of the mean beat {:.2}%",
            r.tracing,
            r.beats,
            r.samples_used,
            100.0 * r.spread,
            100.0 * r.sigma_averaged.unwrap_or(f64::NAN)
        );
    }
    let clean_job = JobSpec {
        case: Some("B".into()),
        heart_rate: Some(HEART_RATE),
        noise: NOISE,
        ..base
    }
    .resolve_with(Some(&text), None)
    .expect("the one-cycle job");
    println!(
        "\n| targets | model bpm | guess | key-12 mean \\|err\\| % | largest % | χ²/n | 72 intervals hold truth | s per guess |"
    );
    println!("|---|---:|---:|---:|---|---:|---:|---:|");
    let (a, best) = fit("15 recordings, 3 beats, 200 Hz, velocities", &rec_job);
    let (b, _) = fit("one-cycle targets on the model's clock", &clean_job);
    if let Some(best) = best {
        // Each recording's shift at the best estimate against the phase it was taken at.
        let sim = fetalfarm_shared::Simulator::new(rec_job.sim).expect("valid");
        let run = sim.run(&best).expect("the estimate runs");
        let fits = rec_job.objective.fits(&run);
        let period = 60.0 / HEART_RATE;
        println!("\n| recording | start phase ms | shift ms | difference ms | χ²/n |");
        println!("|---|---:|---:|---:|---:|");
        let mut worst: f64 = 0.0;
        for (&i, &start) in SET_B.iter().zip(&starts) {
            let Some(f) = fits.iter().find(|f| f.tracing == TRACING_NAMES[i]) else {
                continue;
            };
            let phase = 1e3 * (start / period).fract() * period;
            let shift = 1e3 * f.shift.unwrap_or(f64::NAN) * rec_job.sim.dt;
            let mut d = shift - phase;
            let p_ms = 1e3 * period;
            d -= p_ms * (d / p_ms).round();
            worst = worst.max(d.abs());
            println!(
                "| {} | {phase:.2} | {shift:.2} | {d:+.2} | {:.2} |",
                TRACING_NAMES[i],
                f.chi2 / f.n.max(1) as f64
            );
        }
        println!("largest |shift − start phase|: {worst:.2} ms");
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!(
        "\nkey-12 mean |error|: recordings {:.1}%, one-cycle {:.1}%, ratio {:.2}",
        mean(&a),
        mean(&b),
        mean(&a) / mean(&b)
    );
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("patient") if args.len() == 2 => {
            let dir = Path::new(&args[1]);
            std::fs::create_dir_all(dir).expect("the directory");
            std::fs::write(dir.join("patient.toml"), truth_toml(&scanner_patient(1)))
                .expect("write the patient");
        }
        Some("record") if args.len() == 3 => record(Path::new(&args[1]), Path::new(&args[2])),
        Some("study") => study(
            args.get(1).map_or(2, |s| s.parse().expect("GUESSES")),
            args.get(2).map_or(1, |s| s.parse().expect("PATIENT")),
            args.get(3)
                .filter(|s| *s != "steady")
                .map_or(0, |s| s.parse().expect("NOISE_SEED")),
            args.iter().skip(3).any(|s| s == "steady"),
        ),
        _ => {
            eprintln!(
                "usage: scanner_study patient DIR | record TRACINGS.csv DIR | study [GUESSES] [PATIENT] [NOISE_SEED] [steady]"
            );
            std::process::exit(2);
        }
    }
}
