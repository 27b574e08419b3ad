//! A calibration job: what the researcher asks for (a [`JobSpec`], from a TOML file or the
//! command line), checked and resolved into a [`Job`] that carries everything the methods
//! need — targets, objective, bounds, truth — as plain data.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::fit::bounds::Bounds;
use crate::fit::guesses::initial_guess;
use crate::fit::objective::{Metric, Objective, Targets};
use crate::fit::prior::{Prior, PriorSpec};
use crate::fit::recordings::{
    self, HeartRateEstimate, IndexSpec, RecordingError, RecordingSpec, RecordingSummary, SigmaSpec,
};
use crate::methods::lm::LmConfig;
use crate::methods::psi::PsiConfig;
use crate::model::params::index_of;
use crate::model::tracings::{TRACING_NAMES, tracing_index};
use crate::{ObservationSet, ParameterSet, SimConfig, files, model};

/// A calibration method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Method {
    /// PSI alone.
    #[serde(rename = "psi")]
    Psi,
    /// PSI, then LM from PSI's best.
    #[serde(rename = "psi+lm")]
    PsiLm,
    /// The Ensemble Kalman Filter alone.
    #[serde(rename = "enkf")]
    Enkf,
    /// The EnKF, then LM from its estimate.
    #[serde(rename = "enkf+lm")]
    EnkfLm,
}

impl Method {
    pub const ALL: [Method; 4] = [Method::Psi, Method::PsiLm, Method::Enkf, Method::EnkfLm];

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s.to_ascii_lowercase())
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Psi => "psi",
            Self::PsiLm => "psi+lm",
            Self::Enkf => "enkf",
            Self::EnkfLm => "enkf+lm",
        }
    }
    /// The methods whose results a run of this one yields (PSI+LM reports PSI's stage too).
    pub fn stages(self) -> &'static [Method] {
        match self {
            Self::Psi => &[Method::Psi],
            Self::PsiLm => &[Method::Psi, Method::PsiLm],
            Self::Enkf => &[Method::Enkf],
            Self::EnkfLm => &[Method::Enkf, Method::EnkfLm],
        }
    }
    /// The label of the paper's tables, e.g. `PSI_L2+LM_L2`.
    pub fn label(self, metric: Metric) -> String {
        let m = metric.label();
        match self {
            Self::Psi => format!("PSI_{m}"),
            Self::PsiLm => format!("PSI_{m}+LM_{m}"),
            Self::Enkf => "EnKF".to_string(),
            Self::EnkfLm => format!("EnKF+LM_{m}"),
        }
    }
}

/// What a researcher asks for. Every field has a default, so a job file names only what it
/// changes; unknown fields are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JobSpec {
    /// A name for the job (reports and the farm show it).
    pub name: Option<String>,
    /// Observation set: `A`, `B` or `C`. With `targets`, the case picks which of the CSV's
    /// columns are fitted; without, it is required.
    pub case: Option<String>,
    /// The synthetic patient's parameter file (default: the reference fetus). With `targets`,
    /// only used to score the estimates.
    pub truth: Option<PathBuf>,
    /// Measured tracings (CSV in the `fetalfarm simulate` format) instead of a synthetic patient.
    pub targets: Option<PathBuf>,
    /// `psi`, `psi+lm`, `enkf` or `enkf+lm`.
    pub method: String,
    /// `l2` or `fft`.
    pub metric: String,
    /// Initial guesses.
    pub guesses: u32,
    /// Seed of every random draw of the job.
    pub seed: u64,
    /// Relative noise level added to the targets (0: none).
    pub noise: f64,
    /// Local threads (default: all cores). Does not change results.
    pub threads: Option<usize>,
    /// Global bounds [centre/f, centre·f] for every parameter.
    pub bounds_factor: f64,
    /// The parameters to calibrate, by name (default: all 72); the others stay at the truth
    /// (or the reference fetus).
    pub free: Option<Vec<String>>,
    /// Cardiac cycles per forward run.
    pub cycles: u32,
    /// Time step, s.
    pub dt: f64,
    /// Observation noise: the sd of each tracing's measurement error relative to its largest
    /// |value| (0.02: 2%). Residuals are divided by it, so the objective is −2·log-likelihood
    /// and the posterior has a scale. Default: `noise` when targets are made noisy, else none
    /// (plain least squares as in the paper). Recordings may also say `"auto"`, which is
    /// their default: measured from their beats.
    pub sigma: Option<SigmaSpec>,
    /// `prior = "default"` or `"none"`, or a `[prior]` table (see `fit::prior`). Left out: the
    /// default prior when the job has a σ, none otherwise.
    pub prior: Option<PriorSpec>,
    /// The patient's heart rate, bpm: the model runs at period 60/HR (rounded to whole steps
    /// `dt`) with the activation timings scaled to it. Left out: the paper's 0.43 s cycle.
    pub heart_rate: Option<f64>,
    /// `periodic` (the default: the periodic orbit at the solver's own scheme; a `dt` other
    /// than the paper's 4e-4 sets its step) or `paper` (the paper's scheme: `cycles` cycles
    /// of Euler at `dt` from the fixed initial state, the last recorded). docs/MODEL.md,
    /// "Solvers".
    #[serde(skip_serializing_if = "model::Solver::is_default_name")]
    pub solver: String,
    // Tables last (TOML writes them after the plain values).
    /// The periodic solver's `tolerance` and `max_cycles` (`[periodic]`).
    #[serde(skip_serializing_if = "model::Periodic::is_default")]
    pub periodic: model::Periodic,
    /// Per-tracing σ, `NAME = 0.05`, overriding `sigma` for that tracing.
    pub sigma_tracing: BTreeMap<String, f64>,
    /// Per-parameter bounds, `NAME = [lo, hi]`, overriding `bounds_factor`.
    pub bounds: BTreeMap<String, [f64; 2]>,
    pub psi: PsiConfig,
    pub lm: LmConfig,
    pub enkf: crate::methods::enkf::EnkfConfig,
    /// Recordings from a scanner, one tracing per file (`[[recording]]`, fit::recordings).
    #[serde(rename = "recording", skip_serializing_if = "Vec::is_empty")]
    pub recordings: Vec<RecordingSpec>,
    /// Clinical index targets (`[[index]]`): PI, RI, SD, mean or peak of a tracing, with sd.
    #[serde(rename = "index", skip_serializing_if = "Vec::is_empty")]
    pub indices: Vec<IndexSpec>,
    /// The job file this spec was read from (errors name it).
    #[serde(skip)]
    pub source: Option<PathBuf>,
}

impl Default for JobSpec {
    fn default() -> Self {
        Self {
            name: None,
            case: None,
            truth: None,
            targets: None,
            method: "psi+lm".into(),
            metric: "l2".into(),
            guesses: 10,
            seed: 1,
            noise: 0.0,
            threads: None,
            bounds_factor: 10.0,
            free: None,
            cycles: model::DEFAULT_CYCLES,
            dt: model::DEFAULT_DT,
            sigma: None,
            prior: None,
            heart_rate: None,
            solver: model::DEFAULT_SOLVER.into(),
            periodic: model::Periodic::default(),
            sigma_tracing: BTreeMap::new(),
            bounds: BTreeMap::new(),
            psi: PsiConfig::default(),
            lm: LmConfig::default(),
            enkf: crate::methods::enkf::EnkfConfig::default(),
            recordings: Vec::new(),
            indices: Vec::new(),
            source: None,
        }
    }
}

/// Per-job caps: what one job may ask of the farm. A job beyond any of them is refused when
/// it is submitted (and by `fetalfarm run` before anything starts), naming the field; a
/// stored job beyond them (the caps were lowered, or the store came from elsewhere) is
/// parked instead of resumed. Every cap is an upper bound except `min_dt`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JobLimits {
    /// Initial guesses.
    pub max_guesses: u32,
    /// Forward runs of the whole job, as the methods count them (PSI's budget, LM's
    /// Jacobians and trial points, the EnKF's member-cycles), over every guess.
    pub max_forward_runs: u64,
    /// Estimated memory of one task or PSI block at its peak, bytes.
    pub max_memory_bytes: u64,
    /// Points per PSI block (sampling a block costs block² · candidates · parameters).
    pub max_psi_block: usize,
    /// Forward runs of PSI per guess.
    pub max_psi_budget: usize,
    /// IHS candidates per point.
    pub max_psi_candidates: usize,
    /// LM iterations (Jacobians) per guess.
    pub max_lm_iterations: usize,
    /// Cardiac cycles per forward run.
    pub max_cycles: u32,
    /// Smallest time step, s.
    pub min_dt: f64,
    /// EnKF ensemble members.
    pub max_enkf_members: usize,
    /// EnKF assimilated cycles.
    pub max_enkf_cycles: usize,
}

impl Default for JobLimits {
    fn default() -> Self {
        crate::limits::JOB
    }
}

/// Bytes of an f64 or a usize.
const WORD: u64 = 8;

impl JobLimits {
    /// Checks the settings that need no resolving (the synthetic patient is run only once
    /// these pass, so `cycles` and `dt` are bounded before it).
    #[allow(clippy::too_many_arguments)]
    fn check_settings(
        &self,
        method: Option<Method>,
        guesses: u32,
        sim: &SimConfig,
        psi: &PsiConfig,
        lm: &LmConfig,
        enkf: &crate::methods::enkf::EnkfConfig,
        free: usize,
    ) -> Result<(), JobError> {
        // (field, value, this farm's cap), refused at the first one beyond its cap.
        let check = |caps: &[(&str, u64, u64)]| {
            for &(field, got, cap) in caps {
                if got > cap {
                    return bad::<()>(field, format!("{got} is beyond this farm's cap of {cap}"));
                }
            }
            Ok(())
        };
        check(&[
            ("guesses", guesses as u64, self.max_guesses as u64),
            ("cycles", sim.cycles as u64, self.max_cycles as u64),
        ])?;
        if sim.dt.is_nan() || sim.dt < self.min_dt {
            return bad(
                "dt",
                format!(
                    "{} is below this farm's smallest step of {}",
                    sim.dt, self.min_dt
                ),
            );
        }
        let uses_psi = method.is_none_or(|m| matches!(m, Method::Psi | Method::PsiLm));
        let uses_lm = method.is_none_or(|m| matches!(m, Method::PsiLm | Method::EnkfLm));
        let uses_enkf = method.is_none_or(|m| matches!(m, Method::Enkf | Method::EnkfLm));
        if uses_psi {
            check(&[
                ("psi.block", psi.block as u64, self.max_psi_block as u64),
                ("psi.budget", psi.budget as u64, self.max_psi_budget as u64),
                (
                    "psi.candidates",
                    psi.candidates as u64,
                    self.max_psi_candidates as u64,
                ),
            ])?;
        }
        if uses_lm {
            check(&[(
                "lm.max_iterations",
                lm.max_iterations as u64,
                self.max_lm_iterations as u64,
            )])?;
        }
        if uses_enkf {
            check(&[
                (
                    "enkf.members",
                    enkf.members as u64,
                    self.max_enkf_members as u64,
                ),
                (
                    "enkf.cycles",
                    enkf.cycles as u64,
                    self.max_enkf_cycles as u64,
                ),
            ])?;
        }
        let Some(method) = method else {
            return Ok(());
        };
        let runs = forward_runs(method, guesses, sim, psi, lm, enkf, free);
        if runs > self.max_forward_runs as f64 {
            return bad(
                "guesses",
                format!(
                    "the job asks for about {runs:.3e} forward runs ({guesses} guesses of {}), \
                     beyond this farm's cap of {:.3e}: fewer guesses, or a smaller psi.budget, \
                     lm.max_iterations or enkf.members",
                    method.name(),
                    self.max_forward_runs as f64
                ),
            );
        }
        self.check_memory(uses_psi.then_some(psi), uses_enkf.then_some(enkf))
    }

    /// Peak memory of a PSI block (IHS keeps d free bins and d chosen bins per point, then
    /// the points) and of an EnKF ensemble, against the cap.
    fn check_memory(
        &self,
        psi: Option<&PsiConfig>,
        enkf: Option<&crate::methods::enkf::EnkfConfig>,
    ) -> Result<(), JobError> {
        if let Some(psi) = psi {
            let bytes = psi.block as u64 * crate::NUM_PARAMS as u64 * WORD * 4;
            if bytes > self.max_memory_bytes {
                return bad(
                    "psi.block",
                    format!(
                        "a block of {} points needs about {} MiB, beyond this farm's cap of {} MiB",
                        psi.block,
                        bytes >> 20,
                        self.max_memory_bytes >> 20
                    ),
                );
            }
        }
        if let Some(enkf) = enkf {
            let per_member = (crate::model::tracings::NUM_STATES
                + crate::NUM_PARAMS
                + crate::model::tracings::NUM_OUTPUTS) as u64;
            let bytes = enkf.members as u64 * per_member * WORD * 4;
            if bytes > self.max_memory_bytes {
                return bad(
                    "enkf.members",
                    format!(
                        "{} members need about {} MiB, beyond this farm's cap of {} MiB",
                        enkf.members,
                        bytes >> 20,
                        self.max_memory_bytes >> 20
                    ),
                );
            }
        }
        Ok(())
    }

    /// Checks a spec before it is resolved: every cap that its fields alone decide.
    pub fn check_spec(&self, spec: &JobSpec) -> Result<(), JobError> {
        let sim = SimConfig {
            cycles: spec.cycles,
            dt: spec.dt,
            heart_rate: spec.heart_rate,
            ..SimConfig::default()
        };
        let free = spec.free.as_ref().map_or(crate::NUM_PARAMS, |f| f.len());
        self.check_settings(
            Method::parse(&spec.method),
            spec.guesses,
            &sim,
            &spec.psi,
            &spec.lm,
            &spec.enkf,
            free.min(crate::NUM_PARAMS),
        )
    }

    /// Checks a resolved job: every cap, the memory of an LM Jacobian included (it needs the
    /// residual count, known once the targets are read).
    pub fn check_job(&self, job: &Job) -> Result<(), JobError> {
        self.check_settings(
            Some(job.method),
            job.starts.len().try_into().unwrap_or(u32::MAX),
            &job.sim,
            &job.psi,
            &job.lm,
            &job.enkf,
            job.bounds.free.len(),
        )?;
        if matches!(job.method, Method::PsiLm | Method::EnkfLm) {
            let (runs, words) = jacobian_words(job);
            let bytes = words * WORD;
            if bytes > self.max_memory_bytes {
                return bad(
                    "lm.jacobian",
                    format!(
                        "one Jacobian ({runs} vectors of {} residuals, and the tangents of the \
                         recorded cycle for an exact one) needs about {} MiB, beyond this \
                         farm's cap of {} MiB: fewer observed samples, or a coarser dt",
                        job.objective.residual_count(),
                        bytes >> 20,
                        self.max_memory_bytes >> 20
                    ),
                );
            }
        }
        Ok(())
    }
}

/// The memory of one LM Jacobian, in words, and the residual vectors it holds: a difference
/// scheme's runs; for `exact` and `orbit`, the Jacobian's columns and the tangents of every
/// observed tracing along the recorded cycle (a pass's trace holds all 72).
fn jacobian_words(job: &Job) -> (u64, u64) {
    use crate::methods::lm::JacobianScheme;
    let m = job.objective.residual_count() as u64;
    let free = job.bounds.free.len() as u64;
    match job.lm.jacobian {
        JacobianScheme::Stencil9 | JacobianScheme::Central => {
            let runs = jacobian_runs(&job.lm, job.bounds.free.len()) as u64;
            (runs, runs * m)
        }
        JacobianScheme::Exact | JacobianScheme::Orbit => {
            let steps = job.sim.steps_per_cycle().unwrap_or(0) as u64;
            let rows = job.objective.targets.observed.len() as u64;
            (
                free + 1,
                (free + 1) * m + rows * steps * crate::NUM_PARAMS as u64,
            )
        }
    }
}

/// Forward runs of one LM Jacobian with `free` parameters (an exact one: its passes, counted as
/// dual passes of 8 columns).
fn jacobian_runs(lm: &LmConfig, free: usize) -> usize {
    use crate::methods::lm::JacobianScheme;
    match lm.jacobian {
        JacobianScheme::Stencil9 => 8 * free + 1,
        JacobianScheme::Central => 2 * free + 1,
        JacobianScheme::Exact => crate::methods::lm::jacobian_runs(free, false) + 1,
        JacobianScheme::Orbit => crate::methods::lm::jacobian_runs(free, true) + 1,
    }
}

/// Forward runs a job asks for at most, as the methods count them.
fn forward_runs(
    method: Method,
    guesses: u32,
    sim: &SimConfig,
    psi: &PsiConfig,
    lm: &LmConfig,
    enkf: &crate::methods::enkf::EnkfConfig,
    free: usize,
) -> f64 {
    let first = match method {
        Method::Psi | Method::PsiLm => psi.budget as f64,
        Method::Enkf | Method::EnkfLm => {
            enkf.members as f64 * (sim.cycles as f64 + enkf.cycles as f64)
        }
    };
    let second = match method {
        Method::PsiLm | Method::EnkfLm => {
            lm.max_iterations as f64 * (jacobian_runs(lm, free) as f64 + 1.0)
        }
        _ => 0.0,
    };
    guesses as f64 * (first + second)
}

/// Checks a loaded recording before its beats are analysed: every value within
/// [`MAX_SAMPLE_MAGNITUDE`](crate::limits::MAX_SAMPLE_MAGNITUDE) once in the model's unit
/// (beyond, the averages overflow to NaN), and a span of at most
/// [`MAX_RECORDING_STEPS_PER_SAMPLE`](crate::limits::MAX_RECORDING_STEPS_PER_SAMPLE) steps
/// of its median spacing per sample (the analysis's grid: a gap of a year would be 10⁹
/// points, and a pass over them per lag of the heart rate's estimate).
pub fn check_recording(rec: &recordings::Loaded) -> Result<(), RecordingError> {
    use crate::limits::{MAX_RECORDING_STEPS_PER_SAMPLE, MAX_SAMPLE_MAGNITUDE};
    let err = |line: Option<usize>, message: String| RecordingError {
        file: rec.file.clone(),
        line,
        message,
    };
    if let Some((k, v)) = rec
        .v
        .iter()
        .enumerate()
        .find(|(_, v)| v.is_nan() || v.abs() > MAX_SAMPLE_MAGNITUDE)
    {
        return Err(err(
            rec.lines.get(k).copied(),
            format!(
                "the value is {v:e} {} in the model's unit, beyond any measurement (at most                  {MAX_SAMPLE_MAGNITUDE:e} in size)",
                crate::model::tracings::TRACING_UNITS[rec.tracing]
            ),
        ));
    }
    let n = rec.t.len();
    if n < 2 {
        return Ok(());
    }
    let (span, h) = (rec.t[n - 1] - rec.t[0], rec.spacing());
    let steps = span / h;
    if steps.is_nan() || steps > (MAX_RECORDING_STEPS_PER_SAMPLE * n) as f64 {
        return Err(err(
            None,
            format!(
                "lines {}–{}: {n} samples span {span:.4e} s at a median spacing of {h:.4e} s,                  {steps:.3e} steps: a gap in the recording (at most                  {MAX_RECORDING_STEPS_PER_SAMPLE} steps a sample; send beats recorded in one                  go)",
                rec.lines.first().copied().unwrap_or(2),
                rec.lines.last().copied().unwrap_or(2),
            ),
        ));
    }
    Ok(())
}

/// Checks targets read from a CSV: every value finite and within
/// [`MAX_SAMPLE_MAGNITUDE`](crate::limits::MAX_SAMPLE_MAGNITUDE) (values near the largest
/// `f64` are finite but their differences are not, so a resampled cycle would hold ±∞ or NaN).
/// `label` names the file.
pub fn check_targets(t: &Targets, label: &str) -> Result<(), String> {
    use crate::limits::MAX_SAMPLE_MAGNITUDE;
    for (&i, cycle) in t.observed.iter().zip(&t.values) {
        if let Some(v) = cycle
            .iter()
            .find(|v| v.is_nan() || v.abs() > MAX_SAMPLE_MAGNITUDE)
        {
            return Err(format!(
                "{label}: column `{}`: a value of {v:e} in its last cycle, beyond any                  measurement (at most {MAX_SAMPLE_MAGNITUDE:e} in size)",
                TRACING_NAMES[i]
            ));
        }
    }
    Ok(())
}

fn recording_bad<T>(field: &str, e: RecordingError) -> Result<T, JobError> {
    bad(field, e.to_string())
}

/// A job refused: the field at fault and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("job field `{field}`: {message}")]
pub struct JobError {
    pub field: String,
    pub message: String,
}

fn bad<T>(field: impl Into<String>, message: impl Into<String>) -> Result<T, JobError> {
    Err(JobError {
        field: field.into(),
        message: message.into(),
    })
}

impl JobSpec {
    /// The free parameter indices, ascending (all 72 when `free` is left out).
    fn free_indices(&self) -> Result<Vec<usize>, JobError> {
        let Some(names) = &self.free else {
            return Ok((0..crate::NUM_PARAMS).collect());
        };
        if names.is_empty() {
            return bad("free", "name at least one parameter");
        }
        let mut free = Vec::new();
        for name in names {
            let Some(i) = index_of(name) else {
                return bad("free", format!("unknown parameter `{name}`"));
            };
            if free.contains(&i) {
                return bad("free", format!("`{name}` is named twice"));
            }
            free.push(i);
        }
        free.sort_unstable();
        Ok(free)
    }

    /// σ of every observed tracing (`targets.observed` order), or `None` without a noise
    /// model. A σ must be a relative level in (0, 1].
    fn noise_levels(&self, targets: &Targets) -> Result<Option<Vec<f64>>, JobError> {
        let check = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 && v <= 1.0 {
                Ok(v)
            } else {
                bad(
                    field,
                    format!("must be a relative noise level in (0, 1], got {v}"),
                )
            }
        };
        let default = match self.sigma {
            Some(SigmaSpec::Level(v)) => Some(check("sigma", v)?),
            Some(SigmaSpec::Auto) if self.recordings.is_empty() => {
                return bad(
                    "sigma",
                    "\"auto\" measures the noise from the beats of [[recording]]s; these \
                     targets need a number",
                );
            }
            Some(SigmaSpec::Auto) => None,
            None if self.noise > 0.0 => Some(self.noise),
            None => None,
        };
        let mut per = BTreeMap::new();
        for (name, &v) in &self.sigma_tracing {
            let field = format!("sigma_tracing.{name}");
            let Some(i) = tracing_index(name) else {
                return bad(field, format!("unknown tracing `{name}`"));
            };
            if !targets.observed.contains(&i) {
                return bad(field, format!("{name} is not observed in this job"));
            }
            per.insert(i, check(&field, v)?);
        }
        if default.is_none() && per.is_empty() {
            return Ok(None);
        }
        targets
            .observed
            .iter()
            .map(|i| match (per.get(i), default) {
                (Some(&v), _) => Ok(v),
                (None, Some(v)) => Ok(v),
                (None, None) => bad(
                    "sigma",
                    format!(
                        "{} has no σ: give `sigma` for the tracings not in sigma_tracing",
                        TRACING_NAMES[*i]
                    ),
                ),
            })
            .collect::<Result<Vec<_>, _>>()
            .map(Some)
    }

    /// Parses a job file (TOML). Paths in it are relative to the file's directory.
    pub fn from_toml_file(path: &Path) -> Result<Self, JobError> {
        let cap = crate::limits::MAX_SPEC_BYTES + crate::limits::MAX_TARGETS_BYTES;
        let text = files::read_text(path, cap).map_err(|message| JobError {
            field: "job".into(),
            message,
        })?;
        let text = files::strip_bom(&text);
        let mut spec: Self = toml::from_str(text).map_err(|e| JobError {
            field: "job".into(),
            message: format!("{}: {e}", path.display()),
        })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        for p in [&mut spec.truth, &mut spec.targets].into_iter().flatten() {
            if p.is_relative() {
                *p = dir.join(&*p);
            }
        }
        let lines = recordings::table_lines(text, "recording");
        for (k, r) in spec.recordings.iter_mut().enumerate() {
            if r.file.is_relative() && r.content.is_none() {
                r.file = dir.join(&r.file);
            }
            r.job_line = lines.get(k).copied();
        }
        let lines = recordings::table_lines(text, "index");
        for (k, r) in spec.indices.iter_mut().enumerate() {
            r.job_line = lines.get(k).copied();
        }
        spec.source = Some(path.to_path_buf());
        Ok(spec)
    }

    /// Checks every field and resolves the job: reads the truth and targets, runs the
    /// synthetic patient, builds the objective and bounds, and checks that every initial
    /// guess lies inside the bounds. Nothing is computed for a job that is refused.
    pub fn resolve(&self) -> Result<Job, JobError> {
        self.resolve_with(None, None)
    }

    /// [`resolve`](Self::resolve) with the contents of the `truth` (TOML) and `targets`
    /// (CSV) files given instead of read from their paths (a coordinator gets them from
    /// the client).
    pub fn resolve_with(
        &self,
        truth_text: Option<&str>,
        targets_text: Option<&str>,
    ) -> Result<Job, JobError> {
        self.resolve_limited(&JobLimits::default(), truth_text, targets_text)
    }

    /// [`resolve_with`](Self::resolve_with) under the caps `limits`: the caps that the
    /// fields alone decide are checked first, before the synthetic patient runs; the others
    /// once the job is resolved.
    pub fn resolve_limited(
        &self,
        limits: &JobLimits,
        truth_text: Option<&str>,
        targets_text: Option<&str>,
    ) -> Result<Job, JobError> {
        let job = self.resolve_inner(limits, truth_text, targets_text, Disk::Read)?;
        limits.check_job(&job)?;
        Ok(job)
    }

    /// [`resolve_limited`](Self::resolve_limited) of a spec that came over the network,
    /// as a coordinator resolves it: only from what came with it. Every field that names a
    /// file (`truth`, `targets`, each `[[recording]]`'s `file`) must come with its content,
    /// else it is refused, naming the field, and nothing is opened: a path is only a label
    /// here. A coordinator's own files are never the caller's to name.
    pub fn resolve_shipped(
        &self,
        limits: &JobLimits,
        truth_text: Option<&str>,
        targets_text: Option<&str>,
    ) -> Result<Job, JobError> {
        let unshipped = |field: &str, path: &Path| {
            bad(
                field,
                format!(
                    "names the file `{}` but its content did not come with the job: a \
                     coordinator opens no file on its own disk; send the file's content (the \
                     `fetalfarm` command line and the Python client do)",
                    files::excerpt(&path.display().to_string(), files::MAX_PATH_SHOWN)
                ),
            )
        };
        if let (Some(p), None) = (&self.truth, truth_text) {
            return unshipped("truth", p);
        }
        if let (Some(p), None) = (&self.targets, targets_text) {
            return unshipped("targets", p);
        }
        if let Some((k, r)) = self
            .recordings
            .iter()
            .enumerate()
            .find(|(_, r)| r.content.is_none())
        {
            return unshipped(&format!("recording[{k}].file"), &r.file);
        }
        let job = self.resolve_inner(limits, truth_text, targets_text, Disk::Refuse)?;
        limits.check_job(&job)?;
        Ok(job)
    }

    fn resolve_inner(
        &self,
        limits: &JobLimits,
        truth_text: Option<&str>,
        targets_text: Option<&str>,
        disk: Disk,
    ) -> Result<Job, JobError> {
        let (method, metric) = self.check_fields()?;
        let job_file = self
            .source
            .as_ref()
            .map_or("the job".to_string(), |p| p.display().to_string());
        let (loaded, index_targets) = self.measurements(&job_file, disk)?;
        let measured = !loaded.is_empty() || !index_targets.is_empty();
        if measured && matches!(method, Method::Enkf | Method::EnkfLm) {
            return bad(
                "method",
                "the EnKF assimilates target tracings sample by sample on the model's clock, \
                 and a recording has no place on it (its start is unknown: its shift is fitted \
                 with the parameters at every evaluation) nor has an index (one number of a \
                 whole cycle); recordings and indices are fitted by psi or psi+lm",
            );
        }
        let (sim, heart_rate_estimate) = self.settings(&loaded, limits)?;
        let (case, truth) = self.case_and_truth(truth_text, disk)?;
        let targets_path = match (targets_text, &self.targets) {
            (Some(_), p) => Some(p.clone().unwrap_or_else(|| "targets.csv".into())),
            (None, p) => p.clone(),
        };
        let sources = Sources {
            disk,
            targets_text,
            targets_path: targets_path.as_deref(),
            case: case.as_ref(),
            loaded: &loaded,
            index_targets: &index_targets,
            truth,
            sim: &sim,
        };
        let (targets, averaged) = self.targets(&sources)?;
        let targets = targets
            .with_noise(self.noise, self.seed)
            .or_else(|e| bad("noise", e.to_string()))?;
        let observed_label = observed_label(&sources, &targets);
        let (sigma, noise, summaries) = self.sigma(&sources, &targets, &averaged, metric)?;
        // Synthetic patients: guesses around the truth, as in the paper; measured targets:
        // around the reference fetus (or the given truth). With a prior: around its median.
        let free = self.free_indices()?;
        let (prior, centre) = self.prior_and_centre(&sigma, &free, truth)?;
        let objective = objective(&sources, targets, metric, sigma, prior, &averaged, &noise)?;
        let (bounds, starts) = self.bounds_and_starts(&centre, free)?;
        Ok(Job {
            name: self.name.clone().unwrap_or_else(|| {
                format!(
                    "case {observed_label}, {}, {}",
                    method.name(),
                    metric.label()
                )
            }),
            method,
            metric,
            observed_label,
            seed: self.seed,
            truth: if targets_path.is_some() || measured {
                truth
            } else {
                Some(truth.unwrap_or_else(ParameterSet::reference))
            },
            starts,
            bounds,
            sim,
            psi: self.psi,
            lm: self.lm,
            enkf: self.enkf,
            objective: Arc::new(objective),
            recordings: summaries,
            heart_rate_estimate,
        })
    }

    /// The fields checked on their own: method, metric, guesses, noise, threads and
    /// bounds_factor.
    fn check_fields(&self) -> Result<(Method, Metric), JobError> {
        let method = Method::parse(&self.method).map_or_else(
            || {
                bad(
                    "method",
                    format!(
                        "unknown method `{}` (expected psi, psi+lm, enkf or enkf+lm)",
                        self.method
                    ),
                )
            },
            Ok,
        )?;
        let metric = Metric::parse(&self.metric).map_or_else(
            || {
                bad(
                    "metric",
                    format!("unknown metric `{}` (expected l2 or fft)", self.metric),
                )
            },
            Ok,
        )?;
        if self.guesses == 0 {
            return bad("guesses", "must be at least 1");
        }
        if !(self.noise.is_finite() && self.noise >= 0.0 && self.noise < 1.0) {
            return bad(
                "noise",
                format!("must be a relative level in [0, 1), got {}", self.noise),
            );
        }
        match self.threads {
            Some(0) => return bad("threads", "must be at least 1"),
            Some(t) if t > crate::limits::MAX_THREADS => {
                return bad(
                    "threads",
                    format!("{t} threads: at most {}", crate::limits::MAX_THREADS),
                );
            }
            _ => {}
        }
        if !(self.bounds_factor.is_finite() && self.bounds_factor > 1.0) {
            return bad(
                "bounds_factor",
                format!("must be above 1, got {}", self.bounds_factor),
            );
        }
        Ok((method, metric))
    }

    /// The recordings (read, by tracing) and the index targets of the job.
    fn measurements(
        &self,
        job_file: &str,
        disk: Disk,
    ) -> Result<(Vec<recordings::Loaded>, Vec<IndexTarget>), JobError> {
        let mut loaded = recordings::load_all(&self.recordings, job_file, &|p| match disk {
            Disk::Read => files::read_text(p, crate::limits::MAX_TARGETS_BYTES),
            Disk::Refuse => Err(Disk::REFUSED.to_string()),
        })
        .or_else(|e| recording_bad("recording", e))?;
        for rec in &loaded {
            check_recording(rec).or_else(|e| recording_bad("recording", e))?;
        }
        loaded.sort_by_key(|r| r.tracing);
        let mut index_targets = Vec::new();
        for (k, spec) in self.indices.iter().enumerate() {
            let (tracing, kind) = recordings::check_index(spec, job_file, k)
                .or_else(|e| recording_bad("index", e))?;
            if index_targets
                .iter()
                .any(|&(t, k2, _, _)| t == tracing && k2 == kind)
            {
                return bad(
                    "index",
                    format!(
                        "{job_file}{}: the {} of {} is given twice",
                        spec.job_line
                            .map_or(String::new(), |l| format!(", line {l}")),
                        kind.name(),
                        TRACING_NAMES[tracing]
                    ),
                );
            }
            index_targets.push((tracing, kind, spec.value, spec.sd));
        }
        Ok((loaded, index_targets))
    }

    /// The simulation settings (the heart rate given, else estimated from the recordings),
    /// then the methods' settings and the caps that the fields alone decide.
    fn settings(
        &self,
        loaded: &[recordings::Loaded],
        limits: &JobLimits,
    ) -> Result<(SimConfig, Option<HeartRateEstimate>), JobError> {
        let heart_rate_estimate = match (self.heart_rate, loaded.is_empty()) {
            (None, false) => Some(
                recordings::estimate_heart_rate(loaded)
                    .or_else(|e| recording_bad("recording", e))?,
            ),
            _ => None,
        };
        let sim = SimConfig {
            cycles: self.cycles,
            heart_rate: self
                .heart_rate
                .or(heart_rate_estimate.as_ref().map(|e| e.bpm)),
            ..model::SimConfig::for_solver(&self.solver, self.periodic, self.dt)
                .or_else(|(f, m)| bad(f, m))?
        };
        if self.cycles < 2 {
            return bad("cycles", "at least 2 (the recorded cycle is the last)");
        }
        match sim.validate() {
            Err(e @ crate::error::ConfigError::HeartRate(_)) => {
                return bad("heart_rate", e.to_string());
            }
            Err(e) => return bad("dt", e.to_string()),
            Ok(()) => {}
        }
        // The caps first: a block of 10⁹ points is the block's fault, not the budget's that
        // cannot hold it.
        limits.check_spec(self)?;
        self.psi.check().or_else(|(f, m)| bad(f, m))?;
        self.lm.check().or_else(|(f, m)| bad(f, m))?;
        self.enkf.check().or_else(|(f, m)| bad(f, m))?;
        Ok((sim, heart_rate_estimate))
    }

    /// The case observed, if one is named, and the true parameters, if given.
    fn case_and_truth(
        &self,
        truth_text: Option<&str>,
        disk: Disk,
    ) -> Result<(Option<ObservationSet>, Option<ParameterSet>), JobError> {
        let case = match &self.case {
            Some(c) => Some(ObservationSet::from_case(c).map_or_else(
                || bad("case", format!("unknown case `{c}` (expected A, B or C)")),
                Ok,
            )?),
            None => None,
        };
        let truth = match (truth_text, &self.truth) {
            (Some(text), p) => Some(ParameterSet::from_toml_str(text).or_else(|e| {
                let label = p
                    .as_ref()
                    .map_or("truth".into(), |p| p.display().to_string());
                bad("truth", format!("{label}: {e}"))
            })?),
            (None, Some(_)) if disk == Disk::Refuse => return bad("truth", Disk::REFUSED),
            (None, Some(p)) => {
                let text = files::read_text(p, crate::limits::MAX_TRUTH_BYTES)
                    .or_else(|e| bad("truth", e))?;
                Some(
                    ParameterSet::from_toml_str(files::strip_bom(&text)).or_else(|e| {
                        let label = files::excerpt(&p.display().to_string(), files::MAX_PATH_SHOWN);
                        bad("truth", format!("{label}: {e}"))
                    })?,
                )
            }
            (None, None) => None,
        };
        Ok((case, truth))
    }

    /// The target cycles: the recordings' averaged beats, a targets CSV (the case's
    /// tracings of it, when a case is named), the synthetic patient's, or none (index
    /// targets alone); and the recordings' averaged beats.
    fn targets(&self, s: &Sources<'_>) -> Result<(Targets, Vec<recordings::Averaged>), JobError> {
        let mut averaged = Vec::new();
        let targets = match (s.targets_path, s.case) {
            _ if !s.loaded.is_empty() => self.recorded_targets(s, &mut averaged)?,
            (None, None) if !s.index_targets.is_empty() => Targets {
                observed: Vec::new(),
                samples: s
                    .sim
                    .steps_per_cycle()
                    .or_else(|e| bad("dt", e.to_string()))?,
                values: Vec::new(),
            },
            (Some(path), case) => {
                let label = files::excerpt(&path.display().to_string(), files::MAX_PATH_SHOWN);
                let t = match (s.targets_text, s.disk) {
                    (Some(text), _) => Targets::from_csv_str(text, &label, s.sim),
                    (None, Disk::Refuse) => return bad("targets", Disk::REFUSED),
                    (None, Disk::Read) => Targets::from_csv(path, s.sim),
                }
                .or_else(|e| bad("targets", e.to_string()))?;
                check_targets(&t, &label).or_else(|m| bad("targets", m))?;
                match case {
                    None => t,
                    Some(set) => {
                        let mut want = set.indices();
                        want.sort_unstable();
                        if let Some(&m) = want.iter().find(|i| !t.observed.contains(i)) {
                            return bad(
                                "targets",
                                format!(
                                    "case {} observes {}, which the CSV lacks",
                                    set.label(),
                                    TRACING_NAMES[m]
                                ),
                            );
                        }
                        let values = want
                            .iter()
                            .map(|i| {
                                t.values[t.observed.iter().position(|j| j == i).unwrap()].clone()
                            })
                            .collect();
                        Targets {
                            observed: want,
                            samples: t.samples,
                            values,
                        }
                    }
                }
            }
            (None, Some(set)) => {
                let patient = s.truth.unwrap_or_else(ParameterSet::reference);
                Targets::synthetic(&patient, set, s.sim).or_else(|e| bad("truth", e.to_string()))?
            }
            (None, None) => {
                return bad(
                    "case",
                    "give a case (A, B or C), a targets CSV, [[recording]]s or [[index]] targets",
                );
            }
        };
        Ok((targets, averaged))
    }

    /// The targets from recordings: each recording's beats averaged over its cycle.
    fn recorded_targets(
        &self,
        s: &Sources<'_>,
        averaged: &mut Vec<recordings::Averaged>,
    ) -> Result<Targets, JobError> {
        if s.targets_path.is_some() {
            return bad(
                "recording",
                "give either a targets CSV or recordings, not both",
            );
        }
        if let Some(c) = &self.case {
            return bad(
                "case",
                format!(
                    "case {c} with recordings: the recordings name what is observed; \
                     leave case out"
                ),
            );
        }
        if self.noise > 0.0 {
            return bad(
                "noise",
                "noise is added to synthetic targets; recordings are measured",
            );
        }
        let n = s
            .sim
            .steps_per_cycle()
            .or_else(|e| bad("dt", e.to_string()))?;
        let period = 60.0 / s.sim.heart_rate.expect("given or estimated");
        for rec in s.loaded {
            let avg = recordings::average_beats(rec, period, n).or_else(|e| {
                if self.sigma_is_auto(rec) {
                    bad(
                        format!("recording[{}].sigma", self.spec_index(rec)),
                        format!(
                            "{e}; sigma = \"auto\" (the default without a σ) measures the \
                             noise from the spread between beats"
                        ),
                    )
                } else {
                    recording_bad("recording", e)
                }
            })?;
            averaged.push(avg);
        }
        Ok(Targets {
            observed: s.loaded.iter().map(|r| r.tracing).collect(),
            samples: n,
            values: averaged.iter().map(|a| a.cycle.clone()).collect(),
        })
    }

    /// The noise level σ per observed tracing (the job's, or each recording's turned into
    /// its averaged cycle's), each recording's noise model, and the recordings' summaries.
    #[allow(clippy::type_complexity)]
    fn sigma(
        &self,
        sources: &Sources<'_>,
        targets: &Targets,
        averaged: &[recordings::Averaged],
        metric: Metric,
    ) -> Result<(Option<Vec<f64>>, Vec<NoiseModel>, Vec<RecordingSummary>), JobError> {
        let loaded = sources.loaded;
        let mut sigma = self.noise_levels(targets)?;
        let mut summaries = Vec::new();
        let mut noise: Vec<NoiseModel> = Vec::with_capacity(loaded.len());
        if !loaded.is_empty() {
            // Each recording's σ (its own, else the job's, else measured from its beats),
            // turned into the averaged cycle's.
            let period = 60.0 / sources.sim.heart_rate.expect("given or estimated");
            for (j, (rec, avg)) in loaded.iter().zip(averaged).enumerate() {
                let level = match rec.sigma {
                    Some(SigmaSpec::Level(v)) if v.is_finite() && v > 0.0 && v <= 1.0 => Some(v),
                    Some(SigmaSpec::Level(v)) => {
                        return bad(
                            format!("recording[{}].sigma", self.spec_index(rec)),
                            format!(
                                "{}: sigma must be a relative noise level in (0, 1] or \
                                 \"auto\", got {v}",
                                rec.file
                            ),
                        );
                    }
                    Some(SigmaSpec::Auto) => None,
                    None => sigma.as_ref().map(|s| s[j]),
                };
                let model = match level {
                    Some(v) => NoiseModel {
                        sigma: v,
                        rho: 0.0,
                        measured: None,
                    },
                    None => {
                        let Some(e) = recordings::estimate_noise(rec, period, avg.beats) else {
                            return bad(
                                format!("recording[{}].sigma", self.spec_index(rec)),
                                format!(
                                    "{}: no phase of the cycle holds samples of two beats, so \
                                     sigma = \"auto\" cannot measure the noise; give a number",
                                    rec.file
                                ),
                            );
                        };
                        if !(e.sigma > 0.0 && e.sigma.is_finite()) {
                            return bad(
                                format!("recording[{}].sigma", self.spec_index(rec)),
                                format!(
                                    "{}: its beats are identical, so sigma = \"auto\" finds \
                                     no noise; give a number",
                                    rec.file
                                ),
                            );
                        }
                        NoiseModel {
                            sigma: e.sigma,
                            rho: e.rho,
                            measured: Some(e),
                        }
                    }
                };
                noise.push(model);
            }
            let eff: Vec<f64> = loaded
                .iter()
                .zip(averaged)
                .zip(noise.iter())
                .map(|((rec, avg), nm)| {
                    // L2 compares the recording's own samples (their σ as given); the
                    // FFT metric the mean beat's spectrum.
                    let compared = match metric {
                        Metric::L2 => 0,
                        Metric::Fft => avg.cycle.len(),
                    };
                    recordings::averaged_sigma(nm.effective_sigma(), rec.peak(), avg, compared)
                })
                .collect();
            for (j, (rec, avg)) in loaded.iter().zip(averaged).enumerate() {
                let nm = &noise[j];
                let mut summary = RecordingSummary::of(rec, avg, Some(nm.sigma), Some(eff[j]));
                summary.noise = nm.measured;
                summaries.push(summary);
            }
            sigma = Some(eff);
        }
        let sigma = match sigma {
            None if !sources.index_targets.is_empty() && targets.observed.is_empty() => {
                Some(Vec::new())
            }
            None if !sources.index_targets.is_empty() => {
                return bad(
                    "sigma",
                    "[[index]] targets are weighed by their sd: the tracings fitted with \
                     them need a noise level σ too",
                );
            }
            sigma => sigma,
        };
        Ok((sigma, noise, summaries))
    }

    /// The `[[recording]]` index of a loaded recording (they are read in the job's order and
    /// then kept by tracing).
    fn spec_index(&self, rec: &recordings::Loaded) -> usize {
        self.recordings
            .iter()
            .position(|r| r.file.display().to_string() == rec.file)
            .unwrap_or(0)
    }

    /// Whether recording `rec`'s σ is measured from its beats: its own `"auto"`, or no σ
    /// for it in the job.
    fn sigma_is_auto(&self, rec: &recordings::Loaded) -> bool {
        match rec.sigma {
            Some(s) => s == SigmaSpec::Auto,
            None => {
                self.sigma.and_then(SigmaSpec::level).is_none()
                    && !self.sigma_tracing.contains_key(TRACING_NAMES[rec.tracing])
            }
        }
    }

    /// The prior (the job's, or the default one when σ is given) and the centre of the
    /// guesses: the truth or the reference fetus, with the free parameters at the prior's
    /// median.
    fn prior_and_centre(
        &self,
        sigma: &Option<Vec<f64>>,
        free: &[usize],
        truth: Option<ParameterSet>,
    ) -> Result<(Option<Prior>, ParameterSet), JobError> {
        let prior_spec = match (&self.prior, sigma) {
            (Some(p), _) => Some(p.clone()),
            (None, Some(_)) => Some(PriorSpec::Named("default".into())),
            (None, None) => None,
        };
        let prior = match prior_spec {
            Some(p) => p
                .resolve(&ParameterSet::reference(), free)
                .or_else(|(f, m)| bad(f, m))?,
            None => None,
        };
        if prior.is_some() && sigma.is_none() {
            return bad(
                "prior",
                "a prior needs the noise level `sigma` to be weighed against the data \
                 (give sigma, or prior = \"none\")",
            );
        }
        let mut centre = truth.unwrap_or_else(ParameterSet::reference);
        if let Some(p) = &prior {
            for &i in free {
                centre
                    .set(i, p.mu[i].exp())
                    .or_else(|e| bad("prior", e.to_string()))?;
            }
        }
        Ok((prior, centre))
    }

    /// The bounds (around `centre`, with the job's own per parameter), and the initial
    /// guesses, each checked to lie inside them.
    fn bounds_and_starts(
        &self,
        centre: &ParameterSet,
        free: Vec<usize>,
    ) -> Result<(Bounds, Vec<ParameterSet>), JobError> {
        let mut bounds = Bounds::around(centre, self.bounds_factor);
        for (name, [lo, hi]) in &self.bounds {
            let field = format!("bounds.{name}");
            let Some(i) = index_of(name) else {
                return bad(field, format!("unknown parameter `{name}`"));
            };
            if !(lo.is_finite() && hi.is_finite() && *lo > 0.0 && lo < hi) {
                return bad(field, format!("needs 0 < lo < hi, got [{lo}, {hi}]"));
            }
            bounds.lo[i] = *lo;
            bounds.hi[i] = *hi;
        }
        bounds.free = free;
        let starts: Vec<ParameterSet> = (0..self.guesses)
            .map(|g| initial_guess(centre, self.seed, g, &bounds.free))
            .collect();
        for (g, s) in starts.iter().enumerate() {
            if let Some(name) = bounds.first_outside(s) {
                let field = if self.bounds.contains_key(name) {
                    format!("bounds.{name}")
                } else {
                    "bounds_factor".to_string()
                };
                return bad(
                    field,
                    format!(
                        "initial guess {g} has {name} = {} outside the bounds [{}, {}]",
                        s.get(index_of(name).unwrap()),
                        bounds.lo[index_of(name).unwrap()],
                        bounds.hi[index_of(name).unwrap()]
                    ),
                );
            }
        }
        Ok((bounds, starts))
    }
}

/// A recording's noise: its σ (relative to its largest |value|, given or measured) and the
/// lag-one correlation ρ (0 when given).
#[derive(Debug, Clone, Copy, PartialEq)]
struct NoiseModel {
    sigma: f64,
    rho: f64,
    measured: Option<recordings::NoiseEstimate>,
}

impl NoiseModel {
    /// σ·√((1 + ρ)/(1 − ρ)): the sd that makes n correlated samples weigh as their
    /// effective number of independent ones (σ itself for white noise).
    fn effective_sigma(&self) -> f64 {
        if self.rho == 0.0 {
            self.sigma
        } else {
            self.sigma * ((1.0 + self.rho) / (1.0 - self.rho)).sqrt()
        }
    }
}

/// An [[index]] target: tracing, kind, value and sd.
type IndexTarget = (usize, recordings::IndexKind, f64, f64);

/// Whether resolving a job may read the files its spec names from this machine's disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Disk {
    /// The user's own machine: the command line, the Python package's local calibration.
    Read,
    /// A coordinator: only what came with the request (`resolve_shipped`).
    Refuse,
}

impl Disk {
    const REFUSED: &'static str =
        "its content did not come with the job, and a coordinator opens no file on its disk";
}

/// What the targets of a job are made from.
struct Sources<'a> {
    disk: Disk,
    targets_text: Option<&'a str>,
    targets_path: Option<&'a std::path::Path>,
    case: Option<&'a ObservationSet>,
    loaded: &'a [recordings::Loaded],
    index_targets: &'a [IndexTarget],
    truth: Option<ParameterSet>,
    sim: &'a SimConfig,
}

/// How a report names what was observed: the case, custom(n), recordings(n), with
/// +indices(n).
fn observed_label(s: &Sources<'_>, targets: &Targets) -> String {
    let mut observed_label = match (s.case, s.targets_path) {
        _ if !s.loaded.is_empty() => format!("recordings({})", s.loaded.len()),
        (Some(c), _) => c.label(),
        (None, Some(_)) => format!("custom({})", targets.observed.len()),
        (None, None) => String::new(),
    };
    if !s.index_targets.is_empty() {
        if !observed_label.is_empty() {
            observed_label.push('+');
        }
        observed_label.push_str(&format!("indices({})", s.index_targets.len()));
    }
    observed_label
}

/// The objective: the targets weighed by σ with the prior, each recording aligned by its
/// best shift (and, under L2, fitted at its own samples), and the index targets.
fn objective(
    s: &Sources<'_>,
    targets: Targets,
    metric: Metric,
    sigma: Option<Vec<f64>>,
    prior: Option<Prior>,
    averaged: &[recordings::Averaged],
    noise: &[NoiseModel],
) -> Result<Objective, JobError> {
    let aligned: Vec<usize> = s.loaded.iter().map(|r| r.tracing).collect();
    let n_cycle = targets.samples;
    let mut objective = Objective::bayesian(targets, metric, sigma, prior).with_alignment(&aligned);
    if metric == Metric::L2 && !s.loaded.is_empty() {
        let period = 60.0 / s.sim.heart_rate.expect("given or estimated");
        for (j, (rec, avg)) in s.loaded.iter().zip(averaged).enumerate() {
            let points = recordings::phase_points(rec, period, n_cycle, avg.beats);
            let count: usize = points.iter().map(|p| p.2).sum();
            let weight = match noise.get(j) {
                Some(nm) => 1.0 / (nm.effective_sigma() * rec.peak()),
                None => 1.0 / (rec.peak() * (count.max(1) as f64).sqrt()),
            };
            objective = objective
                .with_recording_points(rec.tracing, &points, weight)
                .with_recording_noise(rec.tracing, rec.gain, noise.get(j).map_or(0.0, |n| n.rho));
        }
    }
    let objective = objective.with_indices(s.index_targets);
    if objective.data_residual_count() == 0 {
        return bad(
            "targets",
            "the observed tracings are zero throughout: nothing to fit",
        );
    }
    Ok(objective)
}

/// A checked, resolved job: plain data, everything the methods need.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Job {
    pub name: String,
    pub method: Method,
    pub metric: Metric,
    /// `A`, `B`, `C` or `custom(n)`.
    pub observed_label: String,
    pub seed: u64,
    /// The true parameters when known (synthetic patients).
    pub truth: Option<ParameterSet>,
    /// Initial guess of each guess index.
    pub starts: Vec<ParameterSet>,
    pub bounds: Bounds,
    pub sim: SimConfig,
    pub psi: PsiConfig,
    pub lm: LmConfig,
    #[serde(default)]
    pub enkf: crate::methods::enkf::EnkfConfig,
    pub objective: Arc<Objective>,
    /// The recordings fitted, as a report shows them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub recordings: Vec<RecordingSummary>,
    /// The heart rate estimated from the recordings, when the job did not give it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heart_rate_estimate: Option<HeartRateEstimate>,
}

/// What every task of a job needs besides its own numbers: the objective (with the target
/// tracings) and the run settings. Sent to a worker once, by content hash.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskContext {
    pub objective: Objective,
    pub sim: SimConfig,
}

/// The [`TaskContext`] of a job, serialised.
pub fn farm_context(job: &Job) -> Vec<u8> {
    serde_json::to_vec(&TaskContext {
        objective: (*job.objective).clone(),
        sim: job.sim,
    })
    .expect("plain data serialises")
}
