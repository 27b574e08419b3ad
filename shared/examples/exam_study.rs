//! A routine Doppler exam of patients that are not the reference fetus (docs/RESULTS.md,
//! "A routine exam"): the nine vessels of a routine scan, each recording on its own clock,
//! AR(1) noise, the calipers' and the insonation angle's errors, and the truth the periodic
//! orbit of a run at a 4× finer step than the tool's.
//!
//! ```sh
//! # One patient's files: truth.toml, nine recordings, job.toml (as a user would write it)
//! # and gains.json (what was stated, what was true).
//! cargo run --release -p fetalfarm-shared --example exam_study -- make DIR PATIENT_SEED NOISE_SEED [GUESSES]
//! # Patients 1..=N (patient seed = noise seed), three fits each on the same data: before
//! # (σ 0.03, gains fixed), the defaults (the job as written), the true gains. Rows are
//! # printed and appended to OUT/exam_study.md (OUT default out/exam).
//! cargo run --release -p fetalfarm-shared --example exam_study -- study N [GUESSES] [--out OUT] [--first K] [--fits before,defaults,true]
//! ```

use std::f64::consts::PI;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::fit::patients::{ExamPatient, exam_patient};
use fetalfarm_shared::fit::recordings::site_diameter_cm;
use fetalfarm_shared::job::{Job, JobSpec};
use fetalfarm_shared::methods::posterior;
use fetalfarm_shared::methods::study::run_study;
use fetalfarm_shared::model::params::KEY_PARAMS;
use fetalfarm_shared::model::tracings::tr;
use fetalfarm_shared::report::study::Study;
use fetalfarm_shared::report::warnings;
use fetalfarm_shared::{PARAM_NAMES, ParameterSet, Record, SimConfig, Simulator, TRACING_NAMES};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The truth's step: 4× finer than the tool's default 4e-4 s.
const DT_TRUTH: f64 = 1e-4;
/// The truth runs at least this many cycles, and on in pairs until the last two cycles of
/// every recorded vessel differ by less than `PERIODIC_TOL` of its range.
const MIN_CYCLES: u32 = 80;
const MAX_CYCLES: u32 = 2000;
const PERIODIC_TOL: f64 = 1e-5;
/// Noise: AR(1) with this correlation from sample to sample, marginal sd NOISE of the
/// recording's peak |value|.
const RHO: f64 = 0.7;
const NOISE: f64 = 0.03;
/// Calipers: each stated diameter is the true one times exp(CALIPER_SD·z), but for one
/// recording (drawn) stated WIDE times too wide.
const CALIPER_SD: f64 = 0.06;
const WIDE: f64 = 1.16;
/// The umbilical artery is insonated at this angle; the job states 0.
const UA_ANGLE_DEG: f64 = 20.0;
/// Mean velocity / envelope velocity, true and assumed.
const PROFILE: f64 = 0.5;
/// Beats, sampling rate and start of each recording, drawn uniformly in these ranges.
const BEATS: (f64, f64) = (3.0, 5.0);
const RATE_HZ: (f64, f64) = (150.0, 250.0);
const START_S: (f64, f64) = (0.0, 30.0);
const DEFAULT_GUESSES: u32 = 3;

/// The nine vessels of a routine scan: the model tracing and the file.
const VESSELS: [(usize, &str); 9] = [
    (tr::Q_PLAC, "umbilical_artery.csv"),
    (tr::Q_MCA, "mca.csv"),
    (tr::Q_VDUC, "ductus_venosus.csv"),
    (tr::Q_UV1, "umbilical_vein.csv"),
    (tr::Q_ARCO, "aortic_isthmus.csv"),
    (tr::Q_MITR, "mitral.csv"),
    (tr::Q_TRIC, "tricuspid.csv"),
    (tr::Q_AA, "aortic_outflow.csv"),
    (tr::Q_APOL, "pulmonary_outflow.csv"),
];
/// Which of them is insonated at UA_ANGLE_DEG.
const UA: usize = 0;

fn truth_toml(ps: &ParameterSet) -> String {
    let mut s = String::from("[parameters]\n");
    for (k, v) in ps.to_map() {
        s.push_str(&format!("{k} = {v:?}\n"));
    }
    s
}

/// One cycle of the patient's periodic orbit.
struct Steady {
    /// `cycle[j]`: vessel j's flow over one cycle, ml/s, one sample per step.
    cycle: Vec<Vec<f64>>,
    /// The model's period: 60/HR rounded to whole steps of DT_TRUTH.
    period: f64,
    /// Cycles run.
    cycles: u32,
    /// The largest difference between the last two cycles, % of the vessel's range, and the
    /// vessel.
    diff_pct: f64,
    diff_at: usize,
}

impl Steady {
    /// The flow of vessel j at time t (s), t = 0 the start of a cycle: linear between steps.
    fn at(&self, j: usize, t: f64) -> f64 {
        let c = &self.cycle[j];
        let n = c.len();
        let x = (t / self.period).rem_euclid(1.0) * n as f64;
        let k = (x.floor() as usize).min(n - 1);
        let f = x - k as f64;
        c[k] * (1.0 - f) + c[(k + 1) % n] * f
    }
}

fn steady(ps: &ParameterSet, heart_rate: f64) -> Steady {
    let cfg = SimConfig {
        dt: DT_TRUTH,
        cycles: MIN_CYCLES - 2,
        heart_rate: Some(heart_rate),
        record: Record::LastCycle,
        ..SimConfig::default()
    };
    let mut x = Simulator::new(cfg)
        .expect("a valid configuration")
        .run(ps)
        .expect("the patient runs")
        .final_state;
    let two = Simulator::new(SimConfig {
        cycles: 2,
        record: Record::AllCycles,
        ..cfg
    })
    .expect("a valid configuration");
    let mut cycles = MIN_CYCLES - 2;
    loop {
        let run = two.run_from(ps, &x).expect("the patient runs");
        cycles += 2;
        x = run.final_state;
        let n = run.samples_per_cycle;
        let (mut diff, mut at) = (0.0f64, 0);
        for (j, &(i, _)) in VESSELS.iter().enumerate() {
            let (a, b) = run.series(i).split_at(n);
            let range = b.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v))
                - b.iter().fold(f64::INFINITY, |m, &v| m.min(v));
            let d = a
                .iter()
                .zip(b)
                .fold(0.0f64, |m, (u, v)| m.max((u - v).abs()))
                / range;
            if d > diff {
                (diff, at) = (d, j);
            }
        }
        if diff < PERIODIC_TOL || cycles >= MAX_CYCLES {
            return Steady {
                cycle: VESSELS
                    .iter()
                    .map(|&(i, _)| run.series(i)[n..].to_vec())
                    .collect(),
                period: n as f64 * DT_TRUTH,
                cycles,
                diff_pct: 100.0 * diff,
                diff_at: at,
            };
        }
    }
}

/// One recording as made: its clock, its noise and what the job states about it.
struct Made {
    tracing: usize,
    file: &'static str,
    beats: f64,
    rate_hz: f64,
    start: f64,
    samples: usize,
    peak: f64,
    true_diameter: f64,
    true_angle: f64,
    stated_diameter: f64,
    wide: bool,
}

impl Made {
    /// Flow from the stated geometry over the true flow: also the recorded velocity over the
    /// velocity the stated geometry gives for the true flow, (d_s/d)² · (p_s/p) · cos θ/cos θ_s.
    fn gain_ratio(&self) -> f64 {
        (self.stated_diameter / self.true_diameter).powi(2) * self.true_angle.to_radians().cos()
    }
}

/// What `make` wrote.
struct Exam {
    dir: PathBuf,
    patient_seed: u64,
    noise_seed: u64,
    patient: ExamPatient,
    steady: Steady,
    made: Vec<Made>,
}

impl Exam {
    fn bpm(&self) -> f64 {
        60.0 / self.steady.period
    }
}

/// A job's text: `extra(k)` adds lines to the k-th recording, `diameter(k)` its diameter.
fn job_text(
    exam: &Exam,
    head: &str,
    guesses: u32,
    diameter: impl Fn(&Made) -> f64,
    extra: impl Fn(usize, &Made) -> String,
) -> String {
    let mut s = format!(
        "{head}# truth = \"truth.toml\"   # known here (synthetic): uncomment to score the report\n\
         name = \"routine exam, patient {} (noise seed {})\"\n\
         method = \"psi+lm\"\n\
         guesses = {guesses}\n",
        exam.patient_seed, exam.noise_seed
    );
    for (k, m) in exam.made.iter().enumerate() {
        s.push_str(&format!(
            "\n[[recording]]\ntracing = \"{}\"\nfile = \"{}\"\nunit = \"cm/s\"\ndiameter_cm = {:.4}\n{}",
            TRACING_NAMES[m.tracing],
            m.file,
            diameter(m),
            extra(k, m)
        ));
    }
    s
}

/// `make DIR PATIENT_SEED NOISE_SEED [GUESSES]`.
fn make(dir: &Path, patient_seed: u64, noise_seed: u64, guesses: u32) -> Exam {
    let patient = exam_patient(patient_seed);
    let steady = steady(&patient.params, patient.heart_rate);
    std::fs::create_dir_all(dir).expect("the directory");
    std::fs::write(dir.join("truth.toml"), truth_toml(&patient.params)).expect("write truth");
    let stream = |s: u64| {
        let mut r = ChaCha8Rng::seed_from_u64(noise_seed);
        r.set_stream(2600 + s);
        r
    };
    let (mut calipers, mut clocks, mut noise) = (stream(1), stream(2), stream(3));
    let z: Vec<f64> = (0..VESSELS.len())
        .map(|_| StandardNormal.sample(&mut calipers))
        .collect();
    let wide = calipers.random_range(0..VESSELS.len());
    let mut made = Vec::new();
    for (j, &(i, file)) in VESSELS.iter().enumerate() {
        let true_diameter = site_diameter_cm(i);
        let stated = if j == wide {
            WIDE * true_diameter
        } else {
            true_diameter * (CALIPER_SD * z[j]).exp()
        };
        // As the job writes it.
        let stated_diameter: f64 = format!("{stated:.4}").parse().expect("a number");
        let true_angle = if j == UA { UA_ANGLE_DEG } else { 0.0 };
        let beats = clocks.random_range(BEATS.0..BEATS.1);
        let rate_hz = clocks.random_range(RATE_HZ.0..RATE_HZ.1);
        let start = clocks.random_range(START_S.0..START_S.1);
        let samples = (beats * steady.period * rate_hz).round() as usize;
        let to_v = true_angle.to_radians().cos() / (PROFILE * PI * true_diameter.powi(2) / 4.0);
        let times: Vec<f64> = (0..samples).map(|k| start + k as f64 / rate_hz).collect();
        let clean: Vec<f64> = times.iter().map(|&t| to_v * steady.at(j, t)).collect();
        let peak = clean.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let mut text = String::from("t,value\n");
        let mut e: f64 = StandardNormal.sample(&mut noise);
        for (k, (t, v)) in times.iter().zip(&clean).enumerate() {
            if k > 0 {
                let w: f64 = StandardNormal.sample(&mut noise);
                e = RHO * e + (1.0 - RHO * RHO).sqrt() * w;
            }
            text.push_str(&format!("{t:.6},{:.6}\n", v + NOISE * peak * e));
        }
        std::fs::write(dir.join(file), text).expect("write a recording");
        made.push(Made {
            tracing: i,
            file,
            beats,
            rate_hz,
            start,
            samples,
            peak,
            true_diameter,
            true_angle,
            stated_diameter,
            wide: j == wide,
        });
    }
    let exam = Exam {
        dir: dir.to_path_buf(),
        patient_seed,
        noise_seed,
        patient,
        steady,
        made,
    };
    let head = format!(
        "# A routine exam (docs/RESULTS.md, \"A routine exam\"): patient seed {patient_seed}, noise \
         seed {noise_seed}.\n# The nine vessels of a routine scan as velocity envelopes, the \
         diameters as the calipers gave them,\n# the heart rate left out (estimated from the \
         recordings): the defaults.\n"
    );
    let job = job_text(
        &exam,
        &head,
        guesses,
        |m| m.stated_diameter,
        |_, _| String::new(),
    );
    std::fs::write(dir.join("job.toml"), job).expect("write the job");
    let gains: Vec<serde_json::Value> = exam
        .made
        .iter()
        .map(|m| {
            serde_json::json!({
                "tracing": TRACING_NAMES[m.tracing],
                "file": m.file,
                "beats": m.beats,
                "rate_hz": m.rate_hz,
                "start_s": m.start,
                "samples": m.samples,
                "peak_cm_s": m.peak,
                "noise_sd_cm_s": NOISE * m.peak,
                "noise_rho": RHO,
                "stated": {"diameter_cm": m.stated_diameter, "angle_deg": 0.0, "profile": PROFILE},
                "true": {"diameter_cm": m.true_diameter, "angle_deg": m.true_angle, "profile": PROFILE},
                "stated_too_wide_16pct": m.wide,
                "gain_ratio": m.gain_ratio(),
            })
        })
        .collect();
    let json = serde_json::json!({
        "patient_seed": patient_seed,
        "noise_seed": noise_seed,
        "heart_rate_drawn_bpm": exam.patient.heart_rate,
        "heart_rate_bpm": exam.bpm(),
        "period_s": exam.steady.period,
        "severity": exam.patient.severity,
        "truth_dt_s": DT_TRUTH,
        "truth_cycles": exam.steady.cycles,
        "last_two_cycles_max_diff_pct_of_range": exam.steady.diff_pct,
        "gain_ratio_means": "flow from the stated geometry / true flow = recorded velocity / velocity the stated geometry gives for the true flow = (d_stated/d_true)^2 * (profile_stated/profile_true) * cos(angle_true)/cos(angle_stated)",
        "recordings": gains,
    });
    std::fs::write(
        dir.join("gains.json"),
        serde_json::to_string_pretty(&json).expect("json") + "\n",
    )
    .expect("write gains.json");
    println!(
        "{}: patient {patient_seed} (severity {:.2}), {:.2} bpm (drawn {:.2}), noise seed {noise_seed}; \
         truth at dt {DT_TRUTH} s, {} cycles, last two differ by {:.2e}% of range at most ({})",
        dir.display(),
        exam.patient.severity,
        exam.bpm(),
        exam.patient.heart_rate,
        exam.steady.cycles,
        exam.steady.diff_pct,
        TRACING_NAMES[VESSELS[exam.steady.diff_at].0]
    );
    for m in &exam.made {
        println!(
            "  {:7} {:24} {:.2} beats {:5.1} Hz from {:6.3} s, {:3} samples, peak {:6.1} cm/s, d {:.3} stated {:.4} cm{}{}, gain ratio {:.3}",
            TRACING_NAMES[m.tracing],
            m.file,
            m.beats,
            m.rate_hz,
            m.start,
            m.samples,
            m.peak,
            m.true_diameter,
            m.stated_diameter,
            if m.wide { " (16% wide)" } else { "" },
            if m.true_angle > 0.0 {
                format!(", at {}°", m.true_angle)
            } else {
                String::new()
            },
            m.gain_ratio()
        );
    }
    exam
}

fn key_error(truth: &ParameterSet, est: &ParameterSet) -> (f64, f64, &'static str) {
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

/// The three fits of the study.
#[derive(Clone, Copy, PartialEq)]
enum Fit {
    /// Today's treatment: σ 0.03 on every recording, gains fixed at the stated diameters.
    Before,
    /// job.toml as written.
    Defaults,
    /// The true diameters and angle, gains fixed, σ the default.
    TrueGains,
}

impl Fit {
    const ALL: [Fit; 3] = [Fit::Before, Fit::Defaults, Fit::TrueGains];

    fn name(self) -> &'static str {
        match self {
            Fit::Before => "before",
            Fit::Defaults => "defaults",
            Fit::TrueGains => "true gains",
        }
    }

    fn key(self) -> &'static str {
        match self {
            Fit::Before => "before",
            Fit::Defaults => "defaults",
            Fit::TrueGains => "true",
        }
    }

    fn file(self) -> &'static str {
        match self {
            Fit::Before => "job_before.toml",
            Fit::Defaults => "job.toml",
            Fit::TrueGains => "job_true_gains.toml",
        }
    }
}

/// Writes the job of `fit` into the exam's directory (job.toml is `make`'s).
fn write_job(exam: &Exam, fit: Fit, guesses: u32, gain_field: bool) -> PathBuf {
    let path = exam.dir.join(fit.file());
    let gain = if gain_field { "gain = \"fixed\"\n" } else { "" };
    let text = match fit {
        Fit::Defaults => return path,
        Fit::Before => job_text(
            exam,
            &format!(
                "# The exam of job.toml as fitted before gains were free: σ 0.03 on every \
                 recording{}.\n",
                if gain_field {
                    ", gains fixed"
                } else {
                    " (no `gain` field: this library fixes every gain)"
                }
            ),
            guesses,
            |m| m.stated_diameter,
            |_, _| format!("sigma = {NOISE}\n{gain}"),
        ),
        Fit::TrueGains => job_text(
            exam,
            "# The exam of job.toml with the true diameters and angle, gains fixed.\n",
            guesses,
            |m| m.true_diameter,
            |k, _| {
                let angle = if k == UA {
                    format!("angle_deg = {UA_ANGLE_DEG:?}\n")
                } else {
                    String::new()
                };
                format!("{angle}{gain}")
            },
        ),
    };
    std::fs::write(&path, text).expect("write a job");
    path
}

/// What one fit gave.
struct Outcome {
    per_guess: Vec<f64>,
    best_key: f64,
    covered: (usize, usize),
    covered_best: (usize, usize),
    chi2_n: f64,
    /// The median half-width of the key-12 95% intervals at the best guess, as a factor
    /// (the interval is estimate ×/÷ this).
    key_width: f64,
    seconds: f64,
    /// Free gains whose 95% interval holds the true scale, and how many were fitted (best
    /// guess).
    gains: (usize, usize),
    /// The warnings of the best guess: kind, and the recording a misfit names.
    warnings: String,
}

fn resolve(exam: &Exam, fit: Fit, guesses: u32) -> Result<(Job, String), String> {
    let truth = truth_toml(&exam.patient.params);
    let read = |path: &Path| {
        JobSpec::from_toml_file(path).and_then(|s| s.resolve_with(Some(&truth), None))
    };
    let path = write_job(exam, fit, guesses, true);
    match read(&path) {
        Ok(job) => Ok((job, String::new())),
        // This library does not know `gain` yet: its gains are all fixed, so `before` is
        // the same job without the field.
        Err(e) if fit == Fit::Before && e.to_string().contains("unknown field `gain`") => {
            let path = write_job(exam, fit, guesses, false);
            read(&path)
                .map(|job| (job, " (no `gain` field yet)".into()))
                .map_err(|e| e.to_string())
        }
        Err(e) => Err(e.to_string()),
    }
}

fn run_fit(job: &Job, exam: &Exam) -> Outcome {
    let t0 = Instant::now();
    let threads = LocalEvaluator::default_threads();
    let ev = LocalEvaluator::new(job.objective.clone(), job.sim, threads);
    let runs = run_study(job, &ev, &|_| {});
    let posts = posterior::of_runs(job, &runs, threads);
    let seconds = t0.elapsed().as_secs_f64();
    let truth = job.truth.expect("synthetic");
    let mut out = Outcome {
        per_guess: Vec::new(),
        best_key: f64::NAN,
        covered: (0, 0),
        covered_best: (0, 0),
        chi2_n: f64::NAN,
        key_width: f64::NAN,
        seconds,
        gains: (0, 0),
        warnings: String::new(),
    };
    let study = Study {
        job: job.clone(),
        runs: runs.clone(),
        pi_spread: Vec::new(),
        wall_seconds: seconds,
        threads,
        posteriors: posts.clone(),
    };
    out.warnings = warnings::warnings(&study)
        .iter()
        .map(|w| match &w.tracing {
            Some(t) => format!("{} {t}", w.kind),
            None if w.kind == "fit" => format!(
                "fit ×{:.2}",
                warnings::best_posterior(&study)
                    .and_then(|p| p.misfit.as_ref())
                    .map_or(1.0, |m| m.inflation)
            ),
            None => w.kind.to_string(),
        })
        .collect::<Vec<_>>()
        .join(", ");
    if let Some(p) = warnings::best_posterior(&study) {
        for g in &p.gains {
            if let Some(m) = exam
                .made
                .iter()
                .find(|m| TRACING_NAMES[m.tracing] == g.tracing)
            {
                let r = m.gain_ratio();
                out.gains.1 += 1;
                if g.interval95[0] <= r && r <= g.interval95[1] {
                    out.gains.0 += 1;
                }
            }
        }
    }
    let mut best = f64::INFINITY;
    for (r, p) in runs.iter().zip(&posts) {
        if r.method.name() != "psi+lm" {
            continue;
        }
        let (key, max, at) = key_error(&truth, &r.estimate);
        out.per_guess.push(key);
        let cov = p.as_ref().map(|p| p.coverage(&truth));
        if let Some((h, n)) = cov {
            out.covered.0 += h;
            out.covered.1 += n;
        }
        eprintln!(
            "    guess {}: objective {:.4e}, key-12 {key:.1}% (largest {max:.1}% {at}), {} iterations, {}",
            r.guess, r.objective, r.iterations, r.termination
        );
        if r.objective < best {
            best = r.objective;
            out.best_key = key;
            out.covered_best = cov.unwrap_or((0, 0));
            out.chi2_n = p
                .as_ref()
                .map_or(f64::NAN, |p| p.data_chi2 / p.data_n as f64);
            out.key_width = p.as_ref().map_or(f64::NAN, key_width);
        }
    }
    out
}

/// The median over the key 12 of exp(1.96·sd of log θ): each interval is the estimate ×/÷
/// this factor.
fn key_width(p: &posterior::Posterior) -> f64 {
    let mut sd: Vec<f64> = p
        .params
        .iter()
        .filter(|q| KEY_PARAMS.iter().any(|&i| PARAM_NAMES[i] == q.name))
        .map(|q| q.sd_log)
        .collect();
    if sd.is_empty() {
        return f64::NAN;
    }
    sd.sort_by(f64::total_cmp);
    let m = sd.len();
    let median = if m % 2 == 1 {
        sd[m / 2]
    } else {
        0.5 * (sd[m / 2 - 1] + sd[m / 2])
    };
    (1.96 * median).exp()
}

/// χ²/n: plainly, or in full where it is far below 1 (a fit without σ, in relative units).
fn chi2(v: f64) -> String {
    if v.is_finite() && v < 0.01 {
        format!("{v:.2e}")
    } else {
        format!("{v:.3}")
    }
}

/// An interval's factor: plainly, or in powers of ten where it says nothing.
fn factor(v: f64) -> String {
    if v.is_finite() && v >= 100.0 {
        format!("{v:.1e}")
    } else {
        format!("{v:.2}")
    }
}

fn pct(h: usize, n: usize) -> String {
    if n == 0 {
        "–".into()
    } else {
        format!("{h}/{n} ({:.0}%)", 100.0 * h as f64 / n as f64)
    }
}

/// `study N [GUESSES] [--out OUT] [--first K] [--fits before,defaults,true]`.
fn study(n: u64, guesses: u32, out: &Path, first: u64, fits: &[Fit]) {
    std::fs::create_dir_all(out).expect("the output directory");
    let md_path = out.join("exam_study.md");
    let mut md = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&md_path)
        .expect("open exam_study.md");
    let mut emit = |line: &str| {
        println!("{line}");
        writeln!(md, "{line}").expect("write exam_study.md");
        md.flush().expect("flush exam_study.md");
    };
    emit(&format!(
        "\n`exam_study study {n} {guesses} --first {first}`: patients {first}..={}, {guesses} guesses\n",
        first + n - 1
    ));
    emit(
        "| patient | bpm true (estimated) | fit | key-12 mean \\|err\\| % per guess | mean | best guess | 95% intervals hold truth, all guesses | best guess | key-12 intervals ×/÷ (median, best) | χ²/n (best) | gain intervals hold the true scale | warnings | s |",
    );
    emit("|---:|---|---|---|---:|---:|---|---|---:|---:|---|---|---:|");
    let mut sums: Vec<Vec<Outcome>> = fits.iter().map(|_| Vec::new()).collect();
    for seed in first..first + n {
        let exam = make(&out.join(format!("patient-{seed}")), seed, seed, guesses);
        for (f, &fit) in fits.iter().enumerate() {
            eprintln!("  patient {seed}, {}:", fit.name());
            let row = match resolve(&exam, fit, guesses) {
                Ok((job, note)) => {
                    let est = job
                        .heart_rate_estimate
                        .as_ref()
                        .map_or("given".into(), |e| format!("{:.2}", e.bpm));
                    let o = run_fit(&job, &exam);
                    let mean = o.per_guess.iter().sum::<f64>() / o.per_guess.len() as f64;
                    let row = format!(
                        "| {seed} | {:.2} ({est}) | {}{note} | {} | {mean:.1} | {:.1} | {} | {} | {} | {} | {} | {} | {:.0} |",
                        exam.bpm(),
                        fit.name(),
                        o.per_guess
                            .iter()
                            .map(|v| format!("{v:.1}"))
                            .collect::<Vec<_>>()
                            .join(" / "),
                        o.best_key,
                        pct(o.covered.0, o.covered.1),
                        pct(o.covered_best.0, o.covered_best.1),
                        factor(o.key_width),
                        chi2(o.chi2_n),
                        if o.gains.1 == 0 {
                            "–".to_string()
                        } else {
                            format!("{}/{}", o.gains.0, o.gains.1)
                        },
                        if o.warnings.is_empty() {
                            "–"
                        } else {
                            &o.warnings
                        },
                        o.seconds
                    );
                    sums[f].push(o);
                    row
                }
                Err(e) => format!(
                    "| {seed} | {:.2} | {} | refused: {} | | | | | | | | | |",
                    exam.bpm(),
                    fit.name(),
                    e.split_whitespace()
                        .collect::<Vec<_>>()
                        .join(" ")
                        .replace('|', "\\|")
                ),
            };
            emit(&row);
        }
    }
    emit("");
    let mut means = Vec::new();
    for (f, &fit) in fits.iter().enumerate() {
        let os = &sums[f];
        if os.is_empty() {
            emit(&format!("- {}: no fit ran", fit.name()));
            means.push(f64::NAN);
            continue;
        }
        let k = os.len() as f64;
        let per_guess = os
            .iter()
            .map(|o| o.per_guess.iter().sum::<f64>() / o.per_guess.len() as f64)
            .sum::<f64>()
            / k;
        let (h, m) = os
            .iter()
            .fold((0, 0), |a, o| (a.0 + o.covered.0, a.1 + o.covered.1));
        emit(&format!(
            "- {} ({} patients): key-12 mean |error| per guess {per_guess:.1}%, at the best guess {:.1}%; \
             intervals holding the truth {}, key-12 intervals ×/÷ {} (median at the best guess); \
             χ²/n {}; {:.0} s a fit",
            fit.name(),
            os.len(),
            os.iter().map(|o| o.best_key).sum::<f64>() / k,
            pct(h, m),
            factor(os.iter().map(|o| o.key_width).sum::<f64>() / k),
            chi2(os.iter().map(|o| o.chi2_n).sum::<f64>() / k),
            os.iter().map(|o| o.seconds).sum::<f64>() / k,
        ));
        means.push(per_guess);
    }
    let at = |fit: Fit| fits.iter().position(|&f| f == fit).map(|f| means[f]);
    if let (Some(d), Some(t)) = (at(Fit::Defaults), at(Fit::TrueGains))
        && d.is_finite()
        && t.is_finite()
    {
        emit(&format!(
            "- defaults / true gains, key-12 per guess: {:.2}",
            d / t
        ));
    }
    println!("rows appended to {}", md_path.display());
}

fn usage() -> ! {
    eprintln!(
        "usage: exam_study make DIR PATIENT_SEED NOISE_SEED [GUESSES]\n       \
         exam_study study N [GUESSES] [--out OUT] [--first K] [--fits before,defaults,true]"
    );
    std::process::exit(2);
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let num = |s: &String| s.parse::<u64>().unwrap_or_else(|_| usage());
    match args.first().map(String::as_str) {
        Some("make") if (4..=5).contains(&args.len()) => {
            make(
                Path::new(&args[1]),
                num(&args[2]),
                num(&args[3]),
                args.get(4).map_or(DEFAULT_GUESSES, |s| num(s) as u32),
            );
        }
        Some("study") if args.len() >= 2 => {
            let n = num(&args[1]);
            let mut rest = args[2..].iter();
            let mut guesses = DEFAULT_GUESSES;
            let mut out = PathBuf::from("out/exam");
            let mut first = 1;
            let mut fits = Fit::ALL.to_vec();
            while let Some(a) = rest.next() {
                let mut value = || rest.next().unwrap_or_else(|| usage());
                match a.as_str() {
                    "--out" => out = PathBuf::from(value()),
                    "--first" => first = num(value()),
                    "--fits" => {
                        fits = value()
                            .split(',')
                            .map(|k| {
                                *Fit::ALL
                                    .iter()
                                    .find(|f| f.key() == k)
                                    .unwrap_or_else(|| usage())
                            })
                            .collect()
                    }
                    g if !g.starts_with("--") => guesses = num(a) as u32,
                    _ => usage(),
                }
            }
            if n == 0 {
                usage();
            }
            study(n, guesses, &out, first, &fits);
        }
        _ => usage(),
    }
}
