//! Property-based fuzzing of the library's input parsers: a recording CSV (and the beat
//! analysis it feeds), a targets CSV, a parameter (truth) file and a job spec's fields. Each
//! target takes random text and structure-aware mutations of valid inputs, a fixed count of
//! cases from a fixed seed (`mutate`), and checks that nothing panics, that an accepted input
//! is sound (finite values, the counts it promises), and that a refusal is an error whose
//! message, as a coordinator sends it back, quotes at most a short excerpt of the input
//! (docs/SECURITY.md). The counts and the time they take are in docs/FARM.md, "Fuzzing".

#[macro_use]
mod mutate;

use fetalfarm_shared::files::bounded_message;
use fetalfarm_shared::fit::objective::Targets;
use fetalfarm_shared::fit::recordings::{self, RecordingSpec};
use fetalfarm_shared::job::{JobLimits, JobSpec, check_recording, check_targets};
use fetalfarm_shared::limits::MAX_ERROR_CHARS;
use fetalfarm_shared::{ParameterSet, SimConfig, TRACING_NAMES, model};
use proptest::test_runner::TestCaseError;

use mutate::{check_bounded, fuzz, input};

// Cases per target (docs/FARM.md, "Fuzzing").
const RECORDING_CSV_CASES: u32 = 30_000;
const RECORDING_BEATS_CASES: u32 = 6_000;
const TARGETS_CSV_CASES: u32 = 6_000;
const TRUTH_TOML_CASES: u32 = 12_000;
const JOB_SPEC_CASES: u32 = 16_000;

/// The message of a refusal as it leaves a coordinator: bounded, and within the caps.
fn refused(msg: &str) -> Result<(), TestCaseError> {
    check_bounded(&bounded_message(msg, MAX_ERROR_CHARS), MAX_ERROR_CHARS)
}

// ---- Recordings ----

const SCANNER: [&str; 6] = [
    include_str!("../../examples/scanner/mca.csv"),
    include_str!("../../examples/scanner/umbilical_artery.csv"),
    include_str!("../../examples/scanner/ductus_venosus.csv"),
    include_str!("../../examples/scanner/descending_aorta.csv"),
    include_str!("../../examples/scanner/ascending_aorta.csv"),
    include_str!("../../examples/scanner/umbilical_vein_pressure.csv"),
];

/// Valid recordings: the scanner example's, one with a byte-order mark, CRLF, quotes and
/// spaces, and a short one of a sine at 150 bpm.
fn recording_bases() -> Vec<String> {
    let mut v: Vec<String> = SCANNER.iter().map(|s| s.to_string()).collect();
    let crlf: String = SCANNER[0]
        .lines()
        .enumerate()
        .map(|(k, l)| {
            if k == 0 {
                "\u{feff}\"time\" , Q_MCA\r\n".to_string()
            } else {
                format!(" {} \r\n", l.replace(',', " , "))
            }
        })
        .collect();
    v.push(crlf);
    let mut sine = String::from("t,value\n");
    for k in 0..300 {
        let t = 0.123 + k as f64 * 0.005;
        let v = 40.0 + 20.0 * (2.0 * std::f64::consts::PI * t / 0.4).sin();
        sine.push_str(&format!("{t},{v}\n"));
    }
    v.push(sine);
    v
}

fn recording_spec(content: &str) -> RecordingSpec {
    RecordingSpec {
        tracing: "Q_MCA".into(),
        file: "mca.csv".into(),
        unit: "cm/s".into(),
        diameter_cm: Some(0.57),
        profile: Some(0.5),
        content: Some(content.to_string()),
        ..RecordingSpec::default()
    }
}

#[test]
fn recording_csv() {
    fuzz(
        "recording_csv",
        RECORDING_CSV_CASES,
        input(recording_bases(), 6, 4),
        |text| {
            match recordings::parse_csv(&text, "rec.csv", "Q_MCA") {
                Ok((t, v, lines)) => {
                    check!(t.len() >= 8, "{} samples accepted", t.len());
                    check!(
                        t.len() == v.len() && v.len() == lines.len(),
                        "{} times, {} values, {} lines",
                        t.len(),
                        v.len(),
                        lines.len()
                    );
                    check!(
                        t.iter().chain(&v).all(|x| x.is_finite()),
                        "a value not finite accepted"
                    );
                    check!(t.windows(2).all(|w| w[0] < w[1]), "times not increasing");
                    let text_lines = text.split('\n').count();
                    check!(
                        // Not strictly: a lone CR ends a record but not a line.
                        lines.windows(2).all(|w| w[0] <= w[1])
                            && lines.iter().all(|&l| l >= 2 && l <= text_lines),
                        "sample lines {:?}… of a text of {text_lines} lines",
                        &lines[..lines.len().min(5)]
                    );
                }
                Err(e) => refused(&e.to_string())?,
            }
            Ok(())
        },
    );
}

/// A recording's whole analysis as a job runs it: loaded as a `[[recording]]` (the unit
/// turns its values into flows), the heart rate estimated from it, and its beats averaged
/// and their noise measured at that rate and at a given one.
#[test]
fn recording_beats() {
    let steps = |bpm: f64| {
        SimConfig {
            heart_rate: Some(bpm),
            ..SimConfig::default()
        }
        .steps_per_cycle()
        .unwrap()
    };
    fuzz(
        "recording_beats",
        RECORDING_BEATS_CASES,
        (input(recording_bases(), 4, 8), 60.0f64..240.0),
        |(text, given_bpm)| {
            let loaded = match recordings::load_all(&[recording_spec(&text)], "job.toml", &|_| {
                Err("no file is read".into())
            }) {
                Ok(l) => l,
                Err(e) => return refused(&e.to_string()),
            };
            check!(
                loaded.len() == 1,
                "{} recordings loaded of one",
                loaded.len()
            );
            let rec = &loaded[0];
            // As a job checks it before the analysis.
            if let Err(e) = check_recording(rec) {
                return refused(&e.to_string());
            }
            check!(
                rec.v.iter().all(|x| x.is_finite()),
                "a recording loaded with a value not finite: {:?}",
                rec.v.iter().find(|x| !x.is_finite())
            );
            let mut rates = vec![given_bpm];
            match recordings::estimate_heart_rate(&loaded) {
                Ok(hr) => {
                    check!(
                        hr.bpm.is_finite() && hr.bpm > 0.0,
                        "heart rate {} bpm",
                        hr.bpm
                    );
                    if (20.0..=300.0).contains(&hr.bpm) {
                        rates.push(hr.bpm);
                    }
                }
                Err(e) => refused(&e.to_string())?,
            }
            for bpm in rates {
                let period = 60.0 / bpm;
                let n = steps(bpm);
                match recordings::average_beats(rec, period, n) {
                    Ok(avg) => {
                        check!(avg.beats >= 2, "{} beats averaged", avg.beats);
                        check!(avg.cycle.len() == n, "a cycle of {}", avg.cycle.len());
                        check!(
                            avg.cycle.iter().all(|x| x.is_finite()) && avg.spread.is_finite(),
                            "an averaged cycle not finite"
                        );
                        if let Some(noise) = recordings::estimate_noise(rec, period, avg.beats) {
                            check!(
                                noise.sigma.is_finite() && noise.sigma >= 0.0,
                                "noise σ {}",
                                noise.sigma
                            );
                        }
                        let points = recordings::phase_points(rec, period, n, avg.beats);
                        check!(
                            points
                                .iter()
                                .all(|p| p.0 >= 0.0 && p.0 < n as f64 && p.1.is_finite()),
                            "a phase point out of the cycle"
                        );
                    }
                    Err(e) => refused(&e.to_string())?,
                }
            }
            Ok(())
        },
    );
}

// ---- Targets ----

/// Valid targets: the reference fetus's last cycle of three tracings on the model's grid, a
/// resampled one (every third sample, columns reordered, a byte-order mark, CRLF and
/// spaces), and two cycles at 150 bpm.
fn targets_bases() -> Vec<(String, SimConfig)> {
    let paper = SimConfig::default();
    let hr = SimConfig {
        heart_rate: Some(150.0),
        ..SimConfig::default()
    };
    let csv = |cfg: &SimConfig, cols: &[&str], every: usize, bom_crlf: bool| {
        let run = model::simulate(&ParameterSet::reference(), cfg).unwrap();
        let idx: Vec<usize> = cols
            .iter()
            .map(|c| TRACING_NAMES.iter().position(|n| n == c).unwrap())
            .collect();
        let end = if bom_crlf { "\r\n" } else { "\n" };
        let mut s = String::new();
        if bom_crlf {
            s.push('\u{feff}');
        }
        s.push_str(&format!("t, {}{end}", cols.join(" ,")));
        for k in (0..run.samples).step_by(every) {
            s.push_str(&format!("{}", run.time(k)));
            for &i in &idx {
                s.push_str(&format!(",{}", run.series(i)[k]));
            }
            s.push_str(end);
        }
        s
    };
    let two = SimConfig {
        record: fetalfarm_shared::Record::AllCycles,
        cycles: 2,
        ..hr
    };
    vec![
        (csv(&paper, &["Q_AA", "p_UV", "Q_APOL"], 1, false), paper),
        (csv(&paper, &["p_UV", "Q_MITR"], 3, true), paper),
        (csv(&two, &["Q_TRIC", "Q_AA"], 2, false), hr),
    ]
}

#[test]
fn targets_csv() {
    let bases = targets_bases();
    let configs: Vec<SimConfig> = bases.iter().map(|b| b.1).collect();
    let texts: Vec<String> = bases.into_iter().map(|b| b.0).collect();
    let n = configs.len();
    fuzz(
        "targets_csv",
        TARGETS_CSV_CASES,
        (input(texts, 6, 4), 0..n),
        |(text, c)| {
            let cfg = &configs[c];
            match Targets::from_csv_str(&text, "targets.csv", cfg) {
                Ok(t) => {
                    // As a job checks them.
                    if let Err(e) = check_targets(&t, "targets.csv") {
                        return refused(&e);
                    }
                    let steps = cfg.steps_per_cycle().unwrap();
                    check!(t.samples == steps, "{} samples of {steps}", t.samples);
                    check!(
                        !t.observed.is_empty()
                            && t.observed.windows(2).all(|w| w[0] < w[1])
                            && t.observed.len() == t.values.len(),
                        "observed {:?}",
                        t.observed
                    );
                    check!(
                        t.values.iter().all(|v| v.len() == steps),
                        "a cycle of another length"
                    );
                    check!(
                        t.values.iter().flatten().all(|x| x.is_finite()),
                        "a target not finite accepted: {:?}",
                        t.values.iter().flatten().find(|x| !x.is_finite())
                    );
                }
                Err(e) => refused(&e.to_string())?,
            }
            Ok(())
        },
    );
}

// ---- Parameter files ----

fn truth_bases() -> Vec<String> {
    let mut all = String::from("# every parameter\n[parameters]\n");
    for (k, v) in ParameterSet::reference().to_map() {
        all.push_str(&format!("{k} = {v:?}\n"));
    }
    vec![
        include_str!("../../examples/scanner/patient.toml").to_string(),
        all,
        "R_PLAC = 5.78\nC_PLAC = 2\nE_sysL = 3.5e1 # a comment\n".to_string(),
    ]
}

#[test]
fn truth_toml() {
    fuzz(
        "truth_toml",
        TRUTH_TOML_CASES,
        input(truth_bases(), 6, 4),
        |text| {
            match ParameterSet::from_toml_str(&text) {
                Ok(ps) => check!(
                    ps.values().iter().all(|v| v.is_finite() && *v > 0.0),
                    "a parameter not finite and positive accepted: {:?}",
                    ps.values().iter().find(|v| !(v.is_finite() && **v > 0.0))
                ),
                Err(e) => refused(&e.to_string())?,
            }
            Ok(())
        },
    );
}

// ---- Job specs ----

/// Valid job specs: every table and most fields, in several methods and solvers.
pub fn job_bases() -> Vec<String> {
    vec![
        r#"name = "case B, two guesses"
case = "B"
method = "psi+lm"
metric = "l2"
guesses = 2
seed = 7
noise = 0.01
bounds_factor = 5.0
free = ["R_PLAC", "C_PLAC", "E_sysL", "R_DV"]
cycles = 20
dt = 0.0004
sigma = 0.02
prior = "default"

[sigma_tracing]
Q_AA = 0.05

[bounds]
R_PLAC = [1.0, 20.0]

[psi]
budget = 2000
block = 100
candidates = 5

[lm]
max_iterations = 20
jacobian = "central"
"#
        .to_string(),
        r#"case = "A"
method = "enkf+lm"
guesses = 1
threads = 2
free = ["R_PLAC", "R_UA"]
heart_rate = 140.5

[prior]
sd_log = 0.4
params = { R_PLAC = { median = 5.0, sd_log = 0.3 }, R_UA = { sd_log = 0.2 } }

[enkf]
members = 50
cycles = 10
spread = "paper"

[lm]
max_iterations = 5
"#
        .to_string(),
        r#"case = "C"
method = "psi"
metric = "fft"
guesses = 3
solver = "periodic"
prior = "none"

[periodic]
tolerance = 1e-6
max_cycles = 60

[psi]
budget = 500
block = 50
"#
        .to_string(),
        r#"name = "recorded"
method = "psi+lm"
guesses = 1
heart_rate = 150
sigma = "auto"
free = ["R_PLAC"]

[[recording]]
tracing = "Q_UA"
file = "ua.csv"
unit = "cm/s"
diameter_cm = 0.57
profile = 0.5
angle_deg = 20
gain = "free"
content = """
t,value
0.0,1.0
0.005,2.0
"""

[[recording]]
tracing = "p_UV"
file = "uv.csv"
unit = "mmHg"
sigma = 0.05

[[index]]
tracing = "Q_APOL"
kind = "PI"
value = 3.386
sd = 0.169
"#
        .to_string(),
    ]
}

#[test]
fn job_spec() {
    let limits = JobLimits::default();
    fuzz(
        "job_spec",
        JOB_SPEC_CASES,
        input(job_bases(), 6, 4),
        |text| {
            match toml::from_str::<JobSpec>(&text) {
                Ok(spec) => {
                    if let Err(e) = limits.check_spec(&spec) {
                        check!(!e.field.is_empty(), "a refusal naming no field: {e}");
                        refused(&e.to_string())?;
                    }
                }
                Err(e) => refused(&format!("job field `job`: {e}"))?,
            }
            Ok(())
        },
    );
}

/// Every base input of the targets above is valid, so that their mutations start from
/// inputs that reach the parsers' deepest checks.
#[test]
fn the_fuzz_bases_are_valid() {
    for (k, b) in recording_bases().iter().enumerate() {
        let (t, ..) =
            recordings::parse_csv(b, "rec.csv", "Q_MCA").unwrap_or_else(|e| panic!("{k}: {e}"));
        assert!(t.len() >= 200, "{k}");
        let loaded =
            recordings::load_all(&[recording_spec(b)], "job.toml", &|_| Err(String::new()))
                .unwrap();
        // The venous pressure is nearly flat: no clear beat of its own.
        if k != 5 {
            recordings::estimate_heart_rate(&loaded).unwrap_or_else(|e| panic!("{k}: {e}"));
        }
    }
    for (k, (text, cfg)) in targets_bases().iter().enumerate() {
        Targets::from_csv_str(text, "t.csv", cfg).unwrap_or_else(|e| panic!("{k}: {e}"));
    }
    for (k, b) in truth_bases().iter().enumerate() {
        ParameterSet::from_toml_str(b).unwrap_or_else(|e| panic!("{k}: {e}"));
    }
    let limits = JobLimits::default();
    for (k, b) in job_bases().iter().enumerate() {
        let spec: JobSpec = toml::from_str(b).unwrap_or_else(|e| panic!("{k}: {e}"));
        limits
            .check_spec(&spec)
            .unwrap_or_else(|e| panic!("{k}: {e}"));
    }
}

// ---- Found by the targets above ----

/// A job of one recording (`content`), heart rate given or not.
fn recorded_job(content: &str, heart_rate: Option<f64>) -> JobSpec {
    JobSpec {
        method: "psi".into(),
        guesses: 1,
        free: Some(vec!["R_PLAC".into()]),
        heart_rate,
        recordings: vec![recording_spec(content)],
        ..JobSpec::default()
    }
}

/// A recording of 240 samples at 200 Hz whose last sample comes `gap` s later.
fn gapped(gap: f64) -> String {
    let mut lines: Vec<String> = SCANNER[0].lines().take(241).map(str::to_string).collect();
    let last = lines.pop().unwrap();
    let (t, v) = last.split_once(',').unwrap();
    lines.push(format!("{},{v}", t.parse::<f64>().unwrap() + gap));
    lines.join("\n")
}

#[test]
fn a_recording_with_a_long_gap_is_refused_before_its_analysis() {
    // On a grid of its median spacing, a sample a year later is 6·10⁹ points (48 GB) and
    // the autocorrelation of the heart rate's estimate a pass over them per lag: the
    // analysis must not start.
    let limits = JobLimits::default();
    for heart_rate in [None, Some(140.0)] {
        for gap in [3.2e7, 1e9, 1e300] {
            let e = recorded_job(&gapped(gap), heart_rate)
                .resolve_shipped(&limits, None, None)
                .unwrap_err();
            assert_eq!(e.field, "recording", "{e}");
            assert!(e.message.contains("gap"), "{e}");
        }
    }
    // A few missing samples are no gap to refuse.
    let mut lines: Vec<&str> = SCANNER[0].lines().collect();
    lines.drain(50..60);
    recorded_job(&lines.join("\n"), None)
        .resolve_shipped(&limits, None, None)
        .unwrap();
}

#[test]
fn a_recording_or_targets_of_values_beyond_any_measurement_are_refused() {
    // Finite, but their sums overflow: the averaged beat would be NaN.
    let limits = JobLimits::default();
    let mut lines: Vec<String> = SCANNER[0].lines().map(str::to_string).collect();
    lines[26] = "7.146423,-2.9e236".into();
    let e = recorded_job(&lines.join("\n"), Some(140.0))
        .resolve_shipped(&limits, None, None)
        .unwrap_err();
    assert_eq!(e.field, "recording", "{e}");
    assert!(e.message.contains("line 27"), "{e}");

    let (text, _) = &targets_bases()[0];
    let mut rows: Vec<String> = text.lines().map(str::to_string).collect();
    for (k, v) in [(10, "1.7e308"), (11, "-1.7e308")] {
        let mut f: Vec<&str> = rows[k].split(',').collect();
        f[1] = v;
        rows[k] = f.join(",");
    }
    let spec = JobSpec {
        targets: Some("targets.csv".into()),
        method: "psi".into(),
        guesses: 1,
        free: Some(vec!["R_PLAC".into()]),
        ..JobSpec::default()
    };
    let e = spec
        .resolve_shipped(&limits, None, Some(&rows.join("\n")))
        .unwrap_err();
    assert_eq!(e.field, "targets", "{e}");
    assert!(e.message.contains("Q_AA"), "{e}");
}

#[test]
fn targets_whose_last_time_is_far_beyond_the_others_are_refused_not_a_panic() {
    // The samples then lie further apart on average than a cycle, and none was left in
    // the last cycle: its first sample was read past the end.
    let (text, cfg) = &targets_bases()[0];
    let mut rows: Vec<String> = text.lines().map(str::to_string).collect();
    let last = rows.pop().unwrap();
    let (_, values) = last.split_once(',').unwrap();
    for t in ["1000000", "1e300", "1000"] {
        let csv = format!("{}\n{t},{values}\n", rows.join("\n"));
        let e = Targets::from_csv_str(&csv, "targets.csv", cfg).unwrap_err();
        assert!(
            e.to_string().contains("too few for a cardiac cycle"),
            "{t}: {e}"
        );
    }
}
