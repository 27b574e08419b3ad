//! Recordings as a scanner gives them: one tracing per file, its own start time and sampling
//! rate, a few beats, a velocity envelope in cm/s or a flow or pressure; and clinical indices
//! (PI, RI, S/D, mean, peak) when no tracing was exported. docs/RECORDINGS.md describes the
//! whole path from the job file to the report.
//!
//! A recording is read (the `csv` crate: byte-order marks, quoted headers, CRLF), converted
//! to the model's unit, its beat period found by autocorrelation, cut into beats at the heart
//! period and averaged onto one model cycle. The averaged cycle is a target like any other,
//! except that its start is unknown: the objective aligns it with each trial run by the
//! continuous circular shift that fits best (`Objective::with_alignment`).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::model::tracings::{TRACING_NAMES, TRACING_UNITS, tracing_index};

/// Clinical names accepted besides the model's own (MODEL.md §5 names these sites).
pub const ALIASES: [(&str, &str); 2] = [("Q_UA", "Q_AOM"), ("Q_DV", "Q_VDUC")];

/// Heart periods searched for, s (240 down to 60 bpm).
pub const PERIOD_RANGE: (f64, f64) = (0.25, 1.0);
/// The normalised autocorrelation a recording's beat period must reach to count: a
/// periodic signal of variance S under noise of variance N peaks at S/(S + N), so 0.6 asks
/// for S ≥ 1.5·N. Below it (a nearly flat venous flow under 3% correlated noise peaks at
/// 0.15–0.42, at lags up to 27% off its period) the peak's place is the noise's.
pub const CLEAR_PEAK: f64 = 0.6;
/// A recording whose own beat period differs from the heart period by more than this
/// fraction is refused.
pub const PERIOD_TOLERANCE: f64 = 0.04;
/// A recording counts a beat as whole when at most this fraction of it is missing at the
/// end (240 samples at 200 Hz end one sample short of 3 beats of 0.4 s, and an estimated
/// period may be a little longer).
pub const BEAT_SLACK: f64 = 0.05;
/// Default ratio of the mean velocity across the vessel to the envelope (maximum) velocity:
/// 0.5 for a parabolic profile.
pub const DEFAULT_PROFILE: f64 = 0.5;

/// The tracing index of a model or clinical name.
pub fn resolve_tracing(name: &str) -> Option<usize> {
    tracing_index(name).or_else(|| {
        ALIASES
            .iter()
            .find(|(a, _)| *a == name)
            .and_then(|(_, m)| tracing_index(m))
    })
}

/// Default sd of a stated vessel diameter, as a fraction of it: repeated caliper
/// measurements of the umbilical vein and ductus venosus have a within-subject sd of
/// 0.23 mm on 2–8 mm and 0.17 mm on 0.3–2.3 mm (Kiserud & Rasmussen 1998), 5–11% of a
/// typical diameter (docs/RECORDINGS.md, "Gains").
pub const DEFAULT_DIAMETER_SD: f64 = 0.08;
/// Default sd of the profile (mean over envelope velocity): 0.5 for a parabolic profile,
/// up to 0.7–0.8 for the blunt ones of the fetal veins.
pub const DEFAULT_PROFILE_SD: f64 = 0.1;
/// Default sd of the insonation angle, degrees: clinical practice keeps it within 30°
/// (ISUOG 2013) and the operator's estimate of the vessel's axis is good to about 10°.
pub const DEFAULT_ANGLE_SD_DEG: f64 = 10.0;

/// A noise level given as a number or measured from the beats (`"auto"`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SigmaRaw", into = "SigmaRaw")]
pub enum SigmaSpec {
    /// Relative to the recording's (or tracing's) largest |value|.
    Level(f64),
    /// Measured from the beat-to-beat spread of a recording ([`estimate_noise`]).
    Auto,
}

impl SigmaSpec {
    /// The level given, `None` for `"auto"`.
    pub fn level(self) -> Option<f64> {
        match self {
            Self::Level(v) => Some(v),
            Self::Auto => None,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
enum SigmaRaw {
    Number(f64),
    Word(String),
}

impl TryFrom<SigmaRaw> for SigmaSpec {
    type Error = String;
    fn try_from(r: SigmaRaw) -> Result<Self, String> {
        match r {
            SigmaRaw::Number(v) => Ok(Self::Level(v)),
            SigmaRaw::Word(w) if w == "auto" => Ok(Self::Auto),
            SigmaRaw::Word(w) => Err(format!(
                "sigma must be a relative noise level or \"auto\", got \"{}\"",
                crate::files::excerpt(&w, 40)
            )),
        }
    }
}

impl From<SigmaSpec> for SigmaRaw {
    fn from(s: SigmaSpec) -> Self {
        match s {
            SigmaSpec::Level(v) => Self::Number(v),
            SigmaSpec::Auto => Self::Word("auto".into()),
        }
    }
}

/// One `[[recording]]` of a job file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingSpec {
    /// The model tracing it observes (or a clinical alias, [`ALIASES`]).
    pub tracing: String,
    /// CSV with header `t,value`: t in s, any start, any sampling rate, at least two beats.
    pub file: PathBuf,
    /// `ml/s`, `cm/s` (needs `diameter_cm`) or `mmHg`.
    pub unit: String,
    /// Vessel diameter, cm (velocities only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diameter_cm: Option<f64>,
    /// Mean velocity / envelope velocity (velocities only; default 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profile: Option<f64>,
    /// The sd of `diameter_cm`, cm (default [`DEFAULT_DIAMETER_SD`] of it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diameter_sd_cm: Option<f64>,
    /// The sd of `profile` (default [`DEFAULT_PROFILE_SD`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profile_sd: Option<f64>,
    /// The angle between the beam and the flow at which the velocities were taken, not
    /// corrected by the scanner, degrees (default 0: aligned, or angle-corrected).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_deg: Option<f64>,
    /// The sd of `angle_deg`, degrees (default [`DEFAULT_ANGLE_SD_DEG`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_sd_deg: Option<f64>,
    /// `free` (the default for cm/s): the velocity-to-flow gain is fitted under the prior
    /// its diameter, profile and angle give; `fixed`: taken as exact (ml/s and mmHg always).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<String>,
    /// Noise sd relative to the recording's largest |value|, or `"auto"` (the default when
    /// the job gives no σ): measured from the beat-to-beat spread.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<SigmaSpec>,
    /// The file's contents, filled in by a client that ships the job to a coordinator (a
    /// job file leaves it out).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub content: Option<String>,
    /// Line of the job file where this `[[recording]]` starts (errors name it).
    #[serde(skip)]
    pub job_line: Option<usize>,
}

/// A clinical index of one tracing's cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum IndexKind {
    /// Pulsatility index (max − min)/mean.
    #[serde(rename = "PI")]
    Pi,
    /// Resistance index (max − min)/max.
    #[serde(rename = "RI")]
    Ri,
    /// Systolic/diastolic ratio max/min.
    #[serde(rename = "SD")]
    Sd,
    /// Mean over the cycle, in the tracing's unit.
    #[serde(rename = "mean")]
    Mean,
    /// Maximum over the cycle, in the tracing's unit.
    #[serde(rename = "peak")]
    Peak,
}

impl IndexKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Pi => "PI",
            Self::Ri => "RI",
            Self::Sd => "SD",
            Self::Mean => "mean",
            Self::Peak => "peak",
        }
    }

    /// The index of a cycle, and the weights of max, min and mean in its derivative:
    /// dI = w_max·d(max) + w_min·d(min) + w_mean·d(mean).
    pub fn of(self, cycle: &[f64]) -> (f64, [f64; 3], usize, usize) {
        let (mut kmax, mut kmin) = (0, 0);
        let mut sum = 0.0;
        for (k, &v) in cycle.iter().enumerate() {
            if v > cycle[kmax] {
                kmax = k;
            }
            if v < cycle[kmin] {
                kmin = k;
            }
            sum += v;
        }
        let (hi, lo) = (cycle[kmax], cycle[kmin]);
        let mean = sum / cycle.len() as f64;
        let (v, w) = match self {
            Self::Pi => (
                (hi - lo) / mean,
                [1.0 / mean, -1.0 / mean, -(hi - lo) / (mean * mean)],
            ),
            Self::Ri => ((hi - lo) / hi, [lo / (hi * hi), -1.0 / hi, 0.0]),
            Self::Sd => (hi / lo, [1.0 / lo, -hi / (lo * lo), 0.0]),
            Self::Mean => (mean, [0.0, 0.0, 1.0]),
            Self::Peak => (hi, [1.0, 0.0, 0.0]),
        };
        (v, w, kmax, kmin)
    }
}

/// One `[[index]]` of a job file: a clinician's measured index with its sd.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexSpec {
    pub tracing: String,
    pub kind: String,
    pub value: f64,
    pub sd: f64,
    #[serde(skip)]
    pub job_line: Option<usize>,
}

/// A bad recording: the file, the line and what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}{}: {message}", .line.map_or(String::new(), |l| format!(", line {l}")))]
pub struct RecordingError {
    pub file: String,
    pub line: Option<usize>,
    pub message: String,
}

/// A unit a recording may come in, and how it turns into the model's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Unit {
    MlPerS,
    /// Envelope velocity: Q = profile · v · π·d²/4.
    CmPerS {
        diameter_cm: f64,
        profile: f64,
    },
    MmHg,
}

impl Unit {
    /// The factor that turns a value in this unit into the model's unit.
    pub fn factor(self) -> f64 {
        match self {
            Self::MlPerS | Self::MmHg => 1.0,
            Self::CmPerS {
                diameter_cm,
                profile,
            } => profile * std::f64::consts::PI * diameter_cm * diameter_cm / 4.0,
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            Self::MlPerS => "ml/s",
            Self::CmPerS { .. } => "cm/s",
            Self::MmHg => "mmHg",
        }
    }
}

/// A recording read and converted: its samples in the model's unit.
#[derive(Debug, Clone, PartialEq)]
pub struct Loaded {
    /// Tracing index.
    pub tracing: usize,
    /// The file, as named in errors.
    pub file: String,
    pub unit: Unit,
    pub sigma: Option<SigmaSpec>,
    /// The angle the velocities were taken at, degrees (their flow divided by its cosine).
    pub angle_deg: f64,
    /// A free gain's prior (`None`: the gain is fixed).
    pub gain: Option<crate::fit::gain::GainPrior>,
    /// Sample times, s, increasing.
    pub t: Vec<f64>,
    /// Values in the model's unit.
    pub v: Vec<f64>,
    /// The file line of each sample.
    pub lines: Vec<usize>,
}

impl Loaded {
    fn err(&self, line: Option<usize>, message: impl Into<String>) -> RecordingError {
        RecordingError {
            file: self.file.clone(),
            line,
            message: message.into(),
        }
    }

    /// The lines of the data, e.g. `lines 2–241`, for errors about the whole series.
    fn data_lines(&self) -> String {
        format!(
            "{}–{}",
            self.lines.first().copied().unwrap_or(2),
            self.lines.last().copied().unwrap_or(2)
        )
    }

    /// The median spacing of the samples, s.
    pub fn spacing(&self) -> f64 {
        let mut d: Vec<f64> = self.t.windows(2).map(|w| w[1] - w[0]).collect();
        d.sort_by(f64::total_cmp);
        d[d.len() / 2]
    }

    /// The largest |value|.
    pub fn peak(&self) -> f64 {
        self.v.iter().fold(0.0f64, |m, v| m.max(v.abs()))
    }

    /// Linear interpolation at `time`, held at the first or last value outside the samples.
    fn at(&self, time: f64) -> f64 {
        let hi = self.t.partition_point(|&x| x <= time);
        if hi == 0 {
            return self.v[0];
        }
        if hi == self.t.len() {
            return self.v[hi - 1];
        }
        let (ta, tb) = (self.t[hi - 1], self.t[hi]);
        let w = (time - ta) / (tb - ta);
        self.v[hi - 1] + w * (self.v[hi] - self.v[hi - 1])
    }
}

/// Where a recording spec is named in errors about the job file: its line there.
fn spec_err(spec: &RecordingSpec, job_file: &str, k: usize, message: String) -> RecordingError {
    RecordingError {
        file: format!(
            "{job_file} ([[recording]] {} of {})",
            k + 1,
            spec.file.display()
        ),
        line: spec.job_line,
        message,
    }
}

/// Checks the `[[recording]]` entries (tracings known and not given twice, units that fit
/// the tracing, a diameter for velocities) and reads each file: `read(path)` gives its text
/// unless the spec carries it. `job_file` names the job file in errors.
pub fn load_all(
    specs: &[RecordingSpec],
    job_file: &str,
    read: &dyn Fn(&std::path::Path) -> Result<String, String>,
) -> Result<Vec<Loaded>, RecordingError> {
    let mut out: Vec<Loaded> = Vec::with_capacity(specs.len());
    for (k, spec) in specs.iter().enumerate() {
        let e = |m: String| spec_err(spec, job_file, k, m);
        let tracing = spec_tracing(spec, &out).map_err(e)?;
        let unit = spec_unit(spec, tracing).map_err(e)?;
        let (angle, gain) = spec_gain(spec, unit).map_err(e)?;
        let mut rec = read_recording(spec, tracing, unit, angle, read)?;
        rec.gain = gain;
        out.push(rec);
    }
    Ok(out)
}

/// The tracing a `[[recording]]` names: a model name or an alias, not given by an
/// `earlier` recording.
fn spec_tracing(spec: &RecordingSpec, earlier: &[Loaded]) -> Result<usize, String> {
    let Some(tracing) = resolve_tracing(&spec.tracing) else {
        return Err(format!(
            "unknown tracing `{}` (the 59 model names of docs/MODEL.md, or {})",
            spec.tracing,
            ALIASES
                .iter()
                .map(|(a, m)| format!("{a} = {m}"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    };
    if let Some(prev) = earlier.iter().find(|l| l.tracing == tracing) {
        return Err(format!(
            "tracing {} is given twice (also by {})",
            TRACING_NAMES[tracing], prev.file
        ));
    }
    Ok(tracing)
}

/// The unit of a `[[recording]]` of `tracing`: one that can observe it (mmHg for a
/// pressure; ml/s, or cm/s with the vessel's diameter, for a flow).
fn spec_unit(spec: &RecordingSpec, tracing: usize) -> Result<Unit, String> {
    let unit = match spec.unit.as_str() {
        "ml/s" => Unit::MlPerS,
        "mmHg" => Unit::MmHg,
        "cm/s" => velocity_unit(spec, tracing)?,
        other => {
            return Err(format!(
                "unknown unit `{other}` (expected ml/s, cm/s or mmHg)"
            ));
        }
    };
    let model_unit = TRACING_UNITS[tracing];
    let wanted = match unit {
        Unit::MmHg => "mmHg",
        _ => "ml/s",
    };
    if model_unit != wanted {
        return Err(format!(
            "{} is in {model_unit}; a recording in {} cannot observe it",
            TRACING_NAMES[tracing],
            unit.label()
        ));
    }
    if !matches!(unit, Unit::CmPerS { .. })
        && (spec.diameter_cm.is_some() || spec.profile.is_some())
    {
        return Err("diameter_cm and profile go with unit = \"cm/s\" only".to_string());
    }
    Ok(unit)
}

/// A velocity recording's unit: its vessel's diameter (cm) and velocity profile.
fn velocity_unit(spec: &RecordingSpec, tracing: usize) -> Result<Unit, String> {
    let Some(d) = spec.diameter_cm else {
        return Err(format!(
            "unit cm/s is a velocity: give the vessel's diameter_cm to turn it into \
             the flow {} (Q = profile · v · π·d²/4)",
            TRACING_NAMES[tracing]
        ));
    };
    if !(d.is_finite() && d > 0.0 && d <= 5.0) {
        return Err(format!("diameter_cm must be in (0, 5] cm, got {d}"));
    }
    let profile = spec.profile.unwrap_or(DEFAULT_PROFILE);
    if !(profile.is_finite() && profile > 0.0 && profile <= 1.0) {
        return Err(format!("profile must be in (0, 1], got {profile}"));
    }
    Ok(Unit::CmPerS {
        diameter_cm: d,
        profile,
    })
}

/// The angle of a `[[recording]]` and its gain's prior (`None`: fixed), its fields checked.
fn spec_gain(
    spec: &RecordingSpec,
    unit: Unit,
) -> Result<(f64, Option<crate::fit::gain::GainPrior>), String> {
    let Unit::CmPerS {
        diameter_cm,
        profile,
    } = unit
    else {
        let given = [
            ("diameter_sd_cm", spec.diameter_sd_cm.is_some()),
            ("profile_sd", spec.profile_sd.is_some()),
            ("angle_deg", spec.angle_deg.is_some()),
            ("angle_sd_deg", spec.angle_sd_deg.is_some()),
        ];
        if let Some((f, _)) = given.iter().find(|g| g.1) {
            return Err(format!("{f} goes with unit = \"cm/s\" only"));
        }
        return match spec.gain.as_deref() {
            None | Some("fixed") => Ok((0.0, None)),
            Some("free") => Err(format!(
                "gain = \"free\" goes with unit = \"cm/s\": a recording in {} has no \
                 diameter or angle to be uncertain",
                unit.label()
            )),
            Some(other) => Err(gain_word(other)),
        };
    };
    let nonneg = |field: &str, v: Option<f64>, default: f64, max: f64| match v {
        None => Ok(default),
        Some(x) if x.is_finite() && (0.0..=max).contains(&x) => Ok(x),
        Some(x) => Err(format!("{field} must be in [0, {max}], got {x}")),
    };
    let d_sd = nonneg(
        "diameter_sd_cm",
        spec.diameter_sd_cm,
        DEFAULT_DIAMETER_SD * diameter_cm,
        diameter_cm,
    )?;
    let p_sd = nonneg("profile_sd", spec.profile_sd, DEFAULT_PROFILE_SD, profile)?;
    let a_sd = nonneg(
        "angle_sd_deg",
        spec.angle_sd_deg,
        DEFAULT_ANGLE_SD_DEG,
        45.0,
    )?;
    let angle = match spec.angle_deg {
        None => 0.0,
        Some(a) if a.is_finite() && (0.0..90.0).contains(&a) => a,
        Some(a) => {
            return Err(format!(
                "angle_deg must be in [0, 90) degrees (at 90° the beam sees no velocity), got {a}"
            ));
        }
    };
    let free = match spec.gain.as_deref() {
        None | Some("free") => true,
        Some("fixed") => false,
        Some(other) => return Err(gain_word(other)),
    };
    let prior = free
        .then(|| {
            crate::fit::gain::GainPrior::from_stated(diameter_cm, d_sd, profile, p_sd, angle, a_sd)
        })
        .flatten();
    Ok((angle, prior))
}

fn gain_word(w: &str) -> String {
    format!(
        "gain must be \"free\" or \"fixed\", got \"{}\"",
        crate::files::excerpt(w, 40)
    )
}

/// Reads a checked `[[recording]]`'s samples (its own content, or its file through
/// `read`) and converts them to the model's unit.
fn read_recording(
    spec: &RecordingSpec,
    tracing: usize,
    unit: Unit,
    angle_deg: f64,
    read: &dyn Fn(&std::path::Path) -> Result<String, String>,
) -> Result<Loaded, RecordingError> {
    let file = spec.file.display().to_string();
    let text = match &spec.content {
        Some(c) => c.clone(),
        None => read(&spec.file).map_err(|m| RecordingError {
            file: file.clone(),
            line: None,
            message: m,
        })?,
    };
    let (t, raw, lines) = parse_csv(&text, &file, &spec.tracing)?;
    let f = if angle_deg == 0.0 {
        unit.factor()
    } else {
        unit.factor() / angle_deg.to_radians().cos()
    };
    Ok(Loaded {
        tracing,
        file,
        unit,
        sigma: spec.sigma,
        angle_deg,
        gain: None,
        t,
        v: raw.iter().map(|v| v * f).collect(),
        lines,
    })
}

/// Reads a recording CSV: header `t,value` (the second column may also be named after the
/// tracing), then one sample a line; a byte-order mark, quoted fields, spaces and CRLF line
/// ends are accepted. Returns the times, values and file lines.
#[allow(clippy::type_complexity)]
pub fn parse_csv(
    text: &str,
    file: &str,
    tracing: &str,
) -> Result<(Vec<f64>, Vec<f64>, Vec<usize>), RecordingError> {
    let err = |line: Option<usize>, message: String| RecordingError {
        file: file.to_string(),
        line,
        message,
    };
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut rdr = csv::ReaderBuilder::new()
        .has_headers(true)
        .trim(csv::Trim::All)
        .from_reader(text.as_bytes());
    let header = rdr
        .headers()
        .map_err(|e| err(Some(1), format!("the header does not parse: {e}")))?;
    check_header(header, tracing).map_err(|m| err(Some(1), m))?;
    let (mut t, mut v, mut lines) = (Vec::new(), Vec::new(), Vec::new());
    for rec in rdr.records() {
        let rec = rec.map_err(|e| {
            let line = e.position().map(|p| line_at(text, p.byte()));
            let msg = match e.kind() {
                csv::ErrorKind::UnequalLengths { len, .. } => {
                    format!("{len} fields, the header has 2")
                }
                _ => e.to_string(),
            };
            err(line, msg)
        })?;
        // The file's own line: 1 + the line ends before the record (the reader's count
        // leaves out blank lines).
        let line = rec.position().map_or(0, |p| line_at(text, p.byte()));
        let num = |s: &str, col: &str| sample_value(s, col).map_err(|m| err(Some(line), m));
        let time = num(&rec[0], "the time")?;
        let value = num(&rec[1], "the value")?;
        if let Some(&last) = t.last()
            && time <= last
        {
            return Err(err(
                Some(line),
                format!("time does not increase: {time} s after {last} s"),
            ));
        }
        t.push(time);
        v.push(value);
        lines.push(line);
    }
    if t.len() < 8 {
        return Err(err(
            None,
            format!("{} samples: too few for a recording of beats", t.len()),
        ));
    }
    Ok((t, v, lines))
}

/// Checks a recording's header: `t` (or `time`), then `value` or the tracing's name.
fn check_header(header: &csv::StringRecord, tracing: &str) -> Result<(), String> {
    let names: Vec<String> = header
        .iter()
        .map(|h| h.trim_start_matches('\u{feff}').to_string())
        .collect();
    let time_ok = names
        .first()
        .is_some_and(|h| h.eq_ignore_ascii_case("t") || h.eq_ignore_ascii_case("time"));
    let value_ok = names
        .get(1)
        .is_some_and(|h| h.eq_ignore_ascii_case("value") || h == tracing);
    if names.len() != 2 || !time_ok || !value_ok {
        return Err(format!(
            "the header must be `t,value` (time in s, then the value), got `{}`",
            names.join(",")
        ));
    }
    Ok(())
}

/// A sample's field `s` of column `col` (named in errors): a finite number.
fn sample_value(s: &str, col: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(x) if x.is_nan() => Err(format!("{col} is NaN")),
        Ok(x) if !x.is_finite() => Err(format!("{col} is `{s}`")),
        Ok(x) => Ok(x),
        Err(_) if s.is_empty() => Err(format!("{col} is empty")),
        Err(_) => Err(format!("{col} `{s}` is not a number")),
    }
}

/// The file line of the record the reader places at byte `byte`: the line of the first
/// character there that is not a line end (the reader's own count leaves out blank lines,
/// and its positions may sit on the line end before a record).
fn line_at(text: &str, byte: u64) -> usize {
    let bytes = text.as_bytes();
    let mut at = (byte as usize).min(bytes.len());
    while at < bytes.len() && (bytes[at] == b'\r' || bytes[at] == b'\n') {
        at += 1;
    }
    1 + bytes[..at].iter().filter(|&&b| b == b'\n').count()
}

/// A recording's own beat period.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PeriodEstimate {
    /// s.
    pub period: f64,
    /// The normalised autocorrelation at that lag (1: identical beats).
    pub correlation: f64,
}

/// The beat period of a recording: the first strong peak of its normalised autocorrelation
/// (at least 0.9 of the highest) among lags in [`PERIOD_RANGE`] and at most half the
/// recording, refined to a fraction of a sample by a parabola through the peak and its
/// neighbours. The series is first put on a uniform grid of its median spacing. `None` when
/// the recording is too short for two beats of the shortest period, or has no peak.
pub fn estimate_period(rec: &Loaded) -> Option<PeriodEstimate> {
    let h = rec.spacing();
    let span = rec.t[rec.t.len() - 1] - rec.t[0];
    let m = (span / h).floor() as usize + 1;
    let mut x: Vec<f64> = (0..m).map(|i| rec.at(rec.t[0] + i as f64 * h)).collect();
    let mean = x.iter().sum::<f64>() / m as f64;
    for v in &mut x {
        *v -= mean;
    }
    let lo = (PERIOD_RANGE.0 / h).ceil() as usize;
    let hi = ((PERIOD_RANGE.1.min(span / 2.0)) / h).floor() as usize;
    if hi < lo + 2 || lo < 2 {
        return None;
    }
    let r = |lag: usize| -> f64 {
        let (mut xy, mut xx, mut yy) = (0.0, 0.0, 0.0);
        for i in 0..m - lag {
            let (a, b) = (x[i], x[i + lag]);
            xy += a * b;
            xx += a * a;
            yy += b * b;
        }
        if xx > 0.0 && yy > 0.0 {
            xy / (xx * yy).sqrt()
        } else {
            0.0
        }
    };
    let rs: Vec<f64> = (lo - 1..=hi + 1).map(r).collect();
    let at = |lag: usize| rs[lag + 1 - lo];
    let best = (lo..=hi).map(at).fold(f64::NEG_INFINITY, f64::max);
    if best < CLEAR_PEAK {
        return None;
    }
    let lag =
        (lo..=hi).find(|&l| at(l) >= 0.9 * best && at(l) >= at(l - 1) && at(l) >= at(l + 1))?;
    let (a, b, c) = (at(lag - 1), at(lag), at(lag + 1));
    let denom = a - 2.0 * b + c;
    let delta = if denom < 0.0 {
        (0.5 * (a - c) / denom).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some(PeriodEstimate {
        period: (lag as f64 + delta) * h,
        correlation: b,
    })
}

/// The heart rate of a set of recordings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeartRateEstimate {
    /// bpm.
    pub bpm: f64,
    /// Each recording's own period, s (as the recordings; `None`: no clear beat, e.g. a
    /// nearly flat venous pressure under noise).
    pub periods: Vec<Option<f64>>,
    /// The sd of the per-recording rates over √(their number), bpm.
    pub standard_error_bpm: f64,
}

/// Each recording's period ([`estimate_period`]), combined: the mean of the periods of the
/// recordings long enough for two beats, which must lie within [`PERIOD_TOLERANCE`] of their
/// median (a recording further away is refused: its beats do not match the others').
/// Recordings without a clear period do not vote.
pub fn estimate_heart_rate(recs: &[Loaded]) -> Result<HeartRateEstimate, RecordingError> {
    let found: Vec<Option<f64>> = recs
        .iter()
        .map(|r| estimate_period(r).map(|p| p.period))
        .collect();
    let mut sorted: Vec<f64> = found.iter().flatten().copied().collect();
    if sorted.is_empty() {
        let rec = &recs[0];
        return Err(rec.err(
            None,
            format!(
                "lines {}: no beat period between {} and {} s found in any recording (each \
                 needs at least two beats; or give heart_rate in the job)",
                rec.data_lines(),
                PERIOD_RANGE.0,
                PERIOD_RANGE.1
            ),
        ));
    }
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    // Recordings too short for two beats at the median period are left to the beat cutting,
    // which refuses them; the others must agree with the median.
    let mut periods = Vec::new();
    for (rec, p) in recs.iter().zip(&found) {
        let Some(p) = *p else { continue };
        let span = rec.t[rec.t.len() - 1] - rec.t[0] + rec.spacing();
        if span < 2.0 * median * (1.0 - PERIOD_TOLERANCE) {
            continue;
        }
        if ((p - median) / median).abs() > PERIOD_TOLERANCE {
            return Err(rec.err(
                None,
                format!(
                    "lines {}: its beats repeat every {p:.3} s ({:.1} bpm), the other \
                     recordings' every {median:.3} s ({:.1} bpm)",
                    rec.data_lines(),
                    60.0 / p,
                    60.0 / median
                ),
            ));
        }
        periods.push(p);
    }
    if periods.is_empty() {
        periods = sorted;
    }
    let mean = periods.iter().sum::<f64>() / periods.len() as f64;
    let rates: Vec<f64> = periods.iter().map(|p| 60.0 / p).collect();
    let rm = rates.iter().sum::<f64>() / rates.len() as f64;
    let sd = if rates.len() > 1 {
        (rates.iter().map(|r| (r - rm).powi(2)).sum::<f64>() / (rates.len() - 1) as f64).sqrt()
    } else {
        0.0
    };
    Ok(HeartRateEstimate {
        bpm: 60.0 / mean,
        periods: found,
        standard_error_bpm: sd / (rates.len() as f64).sqrt(),
    })
}

/// A recording averaged onto one model cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Averaged {
    /// The mean beat on the model's grid: sample k at phase k/n of the heart period after
    /// the recording's first sample.
    pub cycle: Vec<f64>,
    /// Whole beats used.
    pub beats: usize,
    /// Samples within those beats.
    pub samples_used: usize,
    /// Beat-to-beat sd about the mean beat, relative to its largest |value|.
    pub spread: f64,
}

/// Cuts `rec` into whole beats of `period` from its first sample and averages them onto `n`
/// phases (linear interpolation of the samples at each phase of each beat). Refused with
/// fewer than two beats, or when the recording's own period does not match `period`.
pub fn average_beats(rec: &Loaded, period: f64, n: usize) -> Result<Averaged, RecordingError> {
    let h = rec.spacing();
    let t0 = rec.t[0];
    let span = rec.t[rec.t.len() - 1] - t0;
    // A sample stands for the spacing after it: 240 samples at 200 Hz are 1.2 s.
    let beats = ((span + h) / period + BEAT_SLACK).floor() as usize;
    if beats < 2 {
        let line = rec.lines.last().copied();
        return Err(rec.err(
            line,
            format!(
                "the recording ends after {:.3} s, {:.2} beats of {period:.4} s ({:.1} bpm): \
                 at least two beats are needed",
                span + h,
                (span + h) / period,
                60.0 / period
            ),
        ));
    }
    if let Some(own) = estimate_period(rec) {
        // Sub-harmonics aside: the own period may be a whole multiple of a half period.
        if ((own.period - period) / period).abs() > PERIOD_TOLERANCE {
            return Err(rec.err(
                None,
                format!(
                    "lines {}: its beats repeat every {:.3} s ({:.1} bpm), which does not \
                     match the heart rate {:.1} bpm ({period:.3} s)",
                    rec.data_lines(),
                    own.period,
                    60.0 / own.period,
                    60.0 / period
                ),
            ));
        }
    }
    // Phase k of beat b at t0 + (b + k/n)·period; phases past the last sample (at most
    // BEAT_SLACK of the last beat) are left out of that beat.
    let t_end = rec.t[rec.t.len() - 1];
    let mut per_beat = vec![vec![f64::NAN; n]; beats];
    for (b, beat) in per_beat.iter_mut().enumerate() {
        for (k, v) in beat.iter_mut().enumerate() {
            let time = t0 + (b as f64 + k as f64 / n as f64) * period;
            if time <= t_end {
                *v = rec.at(time);
            }
        }
    }
    let mut cycle = vec![0.0; n];
    let (mut ss, mut dof) = (0.0, 0usize);
    for k in 0..n {
        let vals: Vec<f64> = per_beat
            .iter()
            .map(|c| c[k])
            .filter(|v| !v.is_nan())
            .collect();
        let m = vals.iter().sum::<f64>() / vals.len() as f64;
        cycle[k] = m;
        ss += vals.iter().map(|v| (v - m) * (v - m)).sum::<f64>();
        dof += vals.len() - 1;
    }
    let peak = cycle.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let spread = (ss / dof.max(1) as f64).sqrt() / peak.max(f64::MIN_POSITIVE);
    let end = t0 + beats as f64 * period;
    let samples_used = rec.t.partition_point(|&x| x < end - 1e-9 * period);
    Ok(Averaged {
        cycle,
        beats,
        samples_used,
        spread,
    })
}

/// A recording's samples within its whole beats, folded onto one cycle by their phase and
/// averaged within bins one sample spacing wide: (position in model steps, 0 ≤ · < n, the
/// mean value, the number of samples). When the sampling is a whole number of samples per
/// beat (200 Hz at 150 bpm) every bin holds the same phase of each beat, so the mean is the
/// beats' plain average at that phase, untouched by interpolation. Bins whose mean is within
/// `ZERO_FRACTION` of the peak are left out (closed valves), as the L2 metric does.
pub fn phase_points(rec: &Loaded, period: f64, n: usize, beats: usize) -> Vec<(f64, f64, usize)> {
    let h = rec.spacing();
    let bins = ((period / h).round() as usize).max(1);
    let t0 = rec.t[0];
    let end = t0 + beats as f64 * period;
    let mut acc = vec![(0.0f64, 0.0f64, 0usize); bins];
    for (&t, &v) in rec.t.iter().zip(&rec.v) {
        if t >= end - 1e-9 * period {
            break;
        }
        let phase = ((t - t0) / period).rem_euclid(1.0);
        let b = ((phase * bins as f64 + 0.5).floor() as usize) % bins;
        // Phases just below 1 belong to the bin of phase 0: carry them as phase − 1.
        let ph = if b == 0 && phase > 0.5 {
            phase - 1.0
        } else {
            phase
        };
        acc[b].0 += ph;
        acc[b].1 += v;
        acc[b].2 += 1;
    }
    let peak = rec.peak();
    acc.into_iter()
        .filter(|a| a.2 > 0)
        .map(|(ph, v, c)| {
            let pos = (ph / c as f64).rem_euclid(1.0) * n as f64;
            (pos.min(n as f64 - 1e-9), v / c as f64, c)
        })
        .filter(|p| p.1.abs() > crate::fit::objective::ZERO_FRACTION * peak)
        .collect()
}

/// A recording's noise, measured from its beats ([`estimate_noise`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoiseEstimate {
    /// sd relative to the recording's largest |value|.
    pub sigma: f64,
    /// Lag-one correlation of the noise from sample to sample (clamped to [0, 0.95]).
    pub rho: f64,
    /// Correlation time −h/ln ρ, s (0 for white noise).
    pub correlation_time_s: f64,
    /// Degrees of freedom of the variance.
    pub dof: usize,
}

impl NoiseEstimate {
    /// The effective-samples factor (1 − ρ)/(1 + ρ): n samples of AR(1) noise tell about a
    /// slowly varying signal what n·(1 − ρ)/(1 + ρ) independent ones would.
    pub fn effective_fraction(&self) -> f64 {
        (1.0 - self.rho) / (1.0 + self.rho)
    }
}

/// The noise of a recording from the beat-to-beat spread of its own samples: within its
/// whole `beats`, the samples are folded onto one cycle into bins one sample spacing wide
/// (as [`phase_points`]), and each sample's deviation from its bin's mean, corrected to its
/// own phase by the bin's slope (the central difference of the neighbouring bins' means),
/// is noise. σ² = Σe²/Σ(count − 1) (each bin's mean takes one degree of freedom), and the
/// correlation ρ is the lag-one autocorrelation of the deviations of consecutive samples
/// (its bias from the bin means cancels between the lag-one and the zero-lag sums). Bins
/// where the cycle bends too sharply for the slope's correction are left out. `None` when
/// no bin holds two beats' samples.
pub fn estimate_noise(rec: &Loaded, period: f64, beats: usize) -> Option<NoiseEstimate> {
    let h = rec.spacing();
    let bins = ((period / h).round() as usize).max(1);
    let nb = bins as f64;
    let t0 = rec.t[0];
    let end = t0 + beats as f64 * period;
    let mut folded: Vec<(usize, f64, f64)> = Vec::with_capacity(rec.t.len());
    for (&t, &v) in rec.t.iter().zip(&rec.v) {
        if t >= end - 1e-9 * period {
            break;
        }
        let x = ((t - t0) / period).rem_euclid(1.0) * nb;
        let b = ((x + 0.5).floor() as usize) % bins;
        let x = if b == 0 && x > 0.5 * nb { x - nb } else { x };
        folded.push((b, x, v));
    }
    let mut acc = vec![(0.0f64, 0.0f64, 0usize); bins];
    for &(b, x, v) in &folded {
        acc[b].0 += x;
        acc[b].1 += v;
        acc[b].2 += 1;
    }
    let mean: Vec<Option<(f64, f64)>> = acc
        .iter()
        .map(|&(x, v, c)| (c > 0).then(|| (x / c as f64, v / c as f64)))
        .collect();
    let slope: Vec<f64> = (0..bins)
        .map(|b| {
            let (lo, hi) = ((b + bins - 1) % bins, (b + 1) % bins);
            match (mean[lo], mean[hi]) {
                (Some((xl, yl)), Some((xh, yh))) if bins >= 3 => {
                    let xl = if lo > b { xl - nb } else { xl };
                    let xh = if hi < b { xh + nb } else { xh };
                    if xh > xl { (yh - yl) / (xh - xl) } else { 0.0 }
                }
                _ => 0.0,
            }
        })
        .collect();
    // Where the cycle bends sharply within a bin (a valve opening or closing), the slope's
    // correction leaves part of the signal in the deviations: such bins are left out, those
    // whose second difference of means exceeds 3 sd of what the noise alone would give
    // (√(6/count)·σ, σ first taken over every bin).
    let deviations = |keep: &dyn Fn(usize) -> bool| -> (Vec<Option<f64>>, usize) {
        let dev = folded
            .iter()
            .map(|&(b, x, v)| {
                let (xm, ym) = mean[b].expect("a sample's bin has it");
                (acc[b].2 >= 2 && keep(b)).then(|| v - ym - slope[b] * (x - xm))
            })
            .collect();
        let dof = (0..bins)
            .filter(|&b| acc[b].2 >= 2 && keep(b))
            .map(|b| acc[b].2 - 1)
            .sum();
        (dev, dof)
    };
    let (dev, dof) = deviations(&|_| true);
    if dof == 0 {
        return None;
    }
    let sd0 = (dev.iter().flatten().map(|e| e * e).sum::<f64>() / dof as f64).sqrt();
    let bend: Vec<bool> = (0..bins)
        .map(|b| {
            let (lo, hi) = ((b + bins - 1) % bins, (b + 1) % bins);
            match (mean[lo], mean[b], mean[hi]) {
                (Some((_, yl)), Some((_, ym)), Some((_, yh))) if bins >= 3 => {
                    let c = acc[b].2.max(1) as f64;
                    (yh - 2.0 * ym + yl).abs() > 3.0 * (6.0 / c).sqrt() * sd0
                }
                _ => false,
            }
        })
        .collect();
    let smooth = |b: usize| !bend[b];
    let (dev, dof) = match deviations(&smooth) {
        // Keep the smooth bins when they hold at least half of the degrees of freedom.
        (d, n) if 2 * n >= dof => (d, n),
        _ => (dev, dof),
    };
    let (mut ss, mut n0) = (0.0, 0usize);
    for e in dev.iter().flatten() {
        ss += e * e;
        n0 += 1;
    }
    let (mut s1, mut n1) = (0.0, 0usize);
    for w in dev.windows(2) {
        if let (Some(a), Some(b)) = (w[0], w[1]) {
            s1 += a * b;
            n1 += 1;
        }
    }
    let peak = rec.peak().max(f64::MIN_POSITIVE);
    let var = ss / dof as f64;
    let rho = if ss > 0.0 && n1 > 0 {
        ((s1 / n1 as f64) / (ss / n0 as f64)).clamp(0.0, 0.95)
    } else {
        0.0
    };
    Some(NoiseEstimate {
        sigma: var.sqrt() / peak,
        rho,
        correlation_time_s: if rho > 0.0 { -h / rho.ln() } else { 0.0 },
        dof,
    })
}

/// The σ of an averaged cycle, relative to its largest |value|, for the objective's rule
/// (residual / (σ·peak)) when the recording's samples have noise sd `sigma` relative to
/// their largest |value|: the mean of `beats` beats has sd σ/√beats at a phase, and the
/// `compared` residuals of the metric should carry no more information than the
/// `samples_used` samples they come from, so the sd is at least σ·√(compared/samples_used).
pub fn averaged_sigma(sigma: f64, rec_peak: f64, avg: &Averaged, compared: usize) -> f64 {
    let cycle_peak = avg.cycle.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let abs = sigma * rec_peak;
    let per_phase = (1.0 / avg.beats as f64).sqrt();
    let info = (compared as f64 / avg.samples_used.max(1) as f64).sqrt();
    abs * per_phase.max(info) / cycle_peak.max(f64::MIN_POSITIVE)
}

/// What a report shows of each recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingSummary {
    pub tracing: String,
    pub file: String,
    pub unit: String,
    /// Factor from the file's unit to the model's.
    pub factor: f64,
    pub samples: usize,
    /// Median sampling rate, Hz.
    pub sampling_hz: f64,
    /// The recording's own beat period, s (`None` when too short to tell).
    pub own_period_s: Option<f64>,
    pub beats: usize,
    pub samples_used: usize,
    /// Beat-to-beat sd relative to the mean beat's largest |value|.
    pub spread: f64,
    /// σ of the samples, as given (relative).
    pub sigma: Option<f64>,
    /// σ of the averaged cycle the objective uses (relative).
    pub sigma_averaged: Option<f64>,
    /// The noise measured from the beats (`sigma = "auto"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<NoiseEstimate>,
    /// Velocities: the stated diameter, cm, and the angle they were taken at, degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diameter_cm: Option<f64>,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub angle_deg: f64,
    /// A free gain's prior on ln(stated flow / true flow).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain_prior: Option<crate::fit::gain::GainPrior>,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl RecordingSummary {
    pub fn of(
        rec: &Loaded,
        avg: &Averaged,
        sigma: Option<f64>,
        sigma_averaged: Option<f64>,
    ) -> Self {
        Self {
            tracing: TRACING_NAMES[rec.tracing].to_string(),
            file: rec.file.clone(),
            unit: rec.unit.label().to_string(),
            factor: rec.unit.factor(),
            samples: rec.t.len(),
            sampling_hz: 1.0 / rec.spacing(),
            own_period_s: estimate_period(rec).map(|p| p.period),
            beats: avg.beats,
            samples_used: avg.samples_used,
            spread: avg.spread,
            sigma,
            sigma_averaged,
            noise: None,
            diameter_cm: match rec.unit {
                Unit::CmPerS { diameter_cm, .. } => Some(diameter_cm),
                _ => None,
            },
            angle_deg: rec.angle_deg,
            gain_prior: rec.gain,
        }
    }
}

/// Parses an index spec: (tracing, kind), errors naming the job file and line.
pub fn check_index(
    spec: &IndexSpec,
    job_file: &str,
    k: usize,
) -> Result<(usize, IndexKind), RecordingError> {
    let e = |m: String| RecordingError {
        file: format!("{job_file} ([[index]] {})", k + 1),
        line: spec.job_line,
        message: m,
    };
    let tracing = resolve_tracing(&spec.tracing)
        .ok_or_else(|| e(format!("unknown tracing `{}`", spec.tracing)))?;
    let kind = match spec.kind.as_str() {
        "PI" => IndexKind::Pi,
        "RI" => IndexKind::Ri,
        "SD" => IndexKind::Sd,
        "mean" => IndexKind::Mean,
        "peak" => IndexKind::Peak,
        other => {
            return Err(e(format!(
                "unknown kind `{other}` (expected PI, RI, SD, mean or peak)"
            )));
        }
    };
    if !spec.value.is_finite() {
        return Err(e(format!("value must be finite, got {}", spec.value)));
    }
    if !(spec.sd.is_finite() && spec.sd > 0.0) {
        return Err(e(format!("sd must be positive, got {}", spec.sd)));
    }
    Ok((tracing, kind))
}

/// The line of each `[[NAME]]` header in a TOML text, in order.
pub fn table_lines(text: &str, name: &str) -> Vec<usize> {
    let header = format!("[[{name}]]");
    text.lines()
        .enumerate()
        .filter(|(_, l)| l.trim_start().starts_with(&header))
        .map(|(i, _)| i + 1)
        .collect()
}

/// How a synthetic recording is taken (for studies, tests and the worked example).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Take {
    /// Time of the first sample, s (on the series' clock).
    pub start: f64,
    /// Sampling rate, Hz.
    pub rate_hz: f64,
    /// Number of samples.
    pub samples: usize,
    /// White noise sd relative to the recording's largest |value| (in the file's unit).
    pub noise: f64,
}

/// A synthetic recording of the series (`t`, `v` in the model's unit) as a scanner would
/// export it: samples at `take.start + i/rate` by linear interpolation, converted to `unit`
/// (a flow as the envelope velocity v = Q/(profile·π·d²/4)), plus white noise from `rng`;
/// the CSV text `t,value`.
pub fn synthesize(
    t: &[f64],
    v: &[f64],
    unit: Unit,
    take: &Take,
    rng: &mut impl rand::Rng,
) -> String {
    use rand_distr::{Distribution, StandardNormal};
    let series = Loaded {
        tracing: 0,
        file: String::new(),
        unit,
        sigma: None,
        angle_deg: 0.0,
        gain: None,
        t: t.to_vec(),
        v: v.to_vec(),
        lines: Vec::new(),
    };
    let f = unit.factor();
    let last = take.start + (take.samples.max(1) - 1) as f64 / take.rate_hz;
    assert!(
        take.start >= t[0] && last <= t[t.len() - 1],
        "the take [{}, {last}] s lies outside the series [{}, {}] s",
        take.start,
        t[0],
        t[t.len() - 1]
    );
    let times: Vec<f64> = (0..take.samples)
        .map(|i| take.start + i as f64 / take.rate_hz)
        .collect();
    let clean: Vec<f64> = times.iter().map(|&x| series.at(x) / f).collect();
    let peak = clean.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let mut out = String::from("t,value\n");
    for (x, y) in times.iter().zip(&clean) {
        let z: f64 = StandardNormal.sample(rng);
        out.push_str(&format!("{x:.6},{:.6}\n", y + take.noise * peak * z));
    }
    out
}

/// Effective vessel diameters (cm) the scanner studies and the worked example assume for
/// the flow sites: chosen so that the reference fetus's peak flows at 150 bpm give envelope
/// velocities of typical fetal Doppler peaks (30–100 cm/s) with profile 0.5. The model's
/// flows are those of whole lumped beds (its Q_MCA is the cerebral inflow), so these are
/// larger than the anatomical vessels; the conversion is exact both ways.
pub fn site_diameter_cm(tracing: usize) -> f64 {
    use crate::model::tracings::tr;
    match tracing {
        tr::Q_AA => 1.27,
        tr::Q_APOL => 1.32,
        tr::Q_ADUC => 0.86,
        tr::Q_MITR => 1.25,
        tr::Q_TRIC => 1.29,
        tr::Q_ARCO => 0.78,
        tr::Q_AODT => 0.93,
        tr::Q_MCA => 0.57,
        tr::Q_SVC => 0.89,
        tr::Q_IVC => 1.0,
        tr::Q_KID => 0.57,
        tr::Q_AOM => 0.57,
        tr::Q_VDUC => 0.25,
        tr::Q_FO => 1.32,
        _ => 0.5,
    }
}
