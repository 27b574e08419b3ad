//! What a calibration fits: the target tracings, and the two distances of the paper (§2.2)
//! between them and a trial run's tracings.
//!
//! An [`Objective`] is plain data (serde), so that it can be shipped once to a worker and
//! evaluated there: everything a residual needs is inside it.

use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::fit::gain::{self, GainPrior};
use crate::fit::prior::Prior;
use crate::fit::recordings::IndexKind;
use crate::model::tracings::{TRACING_NAMES, tracing_index};
use crate::model::{ConfigOrDiverged, DualTrace};
use crate::{ObservationSet, ParameterSet, SimConfig, Tracings};

/// The distance between target and trial tracings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Metric {
    /// Samples compared one by one (every 10th of the recorded cycle, naturally-zero stretches
    /// left out, every tracing weighing alike).
    #[default]
    L2,
    /// Amplitudes of the low harmonics of the recorded cycle.
    Fft,
}

impl Metric {
    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "l2" => Some(Self::L2),
            "fft" => Some(Self::Fft),
            _ => None,
        }
    }
    pub fn label(self) -> &'static str {
        match self {
            Self::L2 => "L2",
            Self::Fft => "FFT",
        }
    }
}

/// Every `L2_STRIDE`-th sample of the recorded cycle is compared (the paper: one in ten).
pub const L2_STRIDE: usize = 10;
/// A target sample with |value| ≤ this fraction of its tracing's largest |value| is
/// "naturally zero" (a closed valve) and left out of the L2 distance.
pub const ZERO_FRACTION: f64 = 0.01;
/// Spectral components compared by the FFT metric: the mean (k = 0) and the first five
/// harmonics (k = 1…5).
pub const FFT_COMPONENTS: usize = 6;

/// The target tracings on the model's time grid: one recorded cycle per observed tracing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Targets {
    /// Observed tracing indices (MODEL.md §3 order), ascending.
    pub observed: Vec<usize>,
    /// Samples per cycle (the model's steps per cycle).
    pub samples: usize,
    /// `values[j]` is the cycle of tracing `observed[j]`.
    pub values: Vec<Vec<f64>>,
}

/// Why targets could not be built.
#[derive(Debug, thiserror::Error)]
pub enum TargetError {
    #[error("the synthetic patient's run failed: {0}")]
    Run(#[from] ConfigOrDiverged),
    #[error("{path}: {msg}")]
    Csv { path: String, msg: String },
    #[error("noise must be a finite relative level ≥ 0, got {0}")]
    Noise(f64),
}

impl Targets {
    /// A synthetic patient: the run of `truth`, observed through `set`.
    pub fn synthetic(
        truth: &ParameterSet,
        set: &ObservationSet,
        config: &SimConfig,
    ) -> Result<Self, TargetError> {
        let mut cfg = *config;
        cfg.record = crate::Record::LastCycle;
        let t = crate::model::simulate(truth, &cfg)?;
        Ok(Self::from_tracings(&t, set))
    }

    /// The recorded cycle of `t`, observed through `set`.
    pub fn from_tracings(t: &Tracings, set: &ObservationSet) -> Self {
        let mut observed = set.indices();
        observed.sort_unstable();
        let values = observed.iter().map(|&i| t.last_cycle(i).to_vec()).collect();
        Self {
            observed,
            samples: t.samples_per_cycle,
            values,
        }
    }

    /// Measured tracings from a CSV in the `fetalfarm simulate` format: a `t` column (s) and
    /// any subset of the 59 tracing columns, covering at least one cardiac cycle (the model's
    /// period, [`SimConfig::timing`]). The last cycle is taken; when its times are not the model's grid it is resampled onto it by
    /// periodic linear interpolation in the cycle phase.
    pub fn from_csv(path: &Path, config: &SimConfig) -> Result<Self, TargetError> {
        let label =
            crate::files::excerpt(&path.display().to_string(), crate::files::MAX_PATH_SHOWN);
        let text =
            crate::files::read_text(path, crate::limits::MAX_TARGETS_BYTES).map_err(|msg| {
                TargetError::Csv {
                    path: label.clone(),
                    msg,
                }
            })?;
        Self::from_csv_str(&text, &label, config)
    }

    /// [`from_csv`](Self::from_csv) of the file's contents; `label` names it in errors.
    pub fn from_csv_str(text: &str, label: &str, config: &SimConfig) -> Result<Self, TargetError> {
        let err = |msg: String| TargetError::Csv {
            path: label.to_string(),
            msg,
        };
        // A spreadsheet's byte-order mark is not part of the first column's name.
        let text = crate::files::strip_bom(text);
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let header: Vec<&str> = lines
            .next()
            .ok_or_else(|| err("empty file".into()))?
            .split(',')
            .map(str::trim)
            .collect();
        let cols = csv_columns(&header).map_err(err)?;
        let (t, data) = csv_rows(lines, &header).map_err(err)?;
        last_cycle_targets(&t, &data, &cols, config).map_err(err)
    }

    /// Adds white noise to every target sample: level·peak·z, z standard normal from a
    /// ChaCha8 stream seeded by `seed`, peak the tracing's largest |value| over its cycle
    /// (the noise model that `sigma` describes). Reproducible.
    pub fn with_noise(mut self, level: f64, seed: u64) -> Result<Self, TargetError> {
        if !(level.is_finite() && level >= 0.0) {
            return Err(TargetError::Noise(level));
        }
        if level == 0.0 {
            return Ok(self);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(crate::methods::seeds::NOISE);
        for cycle in self.values.iter_mut() {
            let peak = cycle.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for v in cycle.iter_mut() {
                let z: f64 = StandardNormal.sample(&mut rng);
                *v += level * peak * z;
            }
        }
        Ok(self)
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.observed.iter().map(|&i| TRACING_NAMES[i]).collect()
    }
}

/// The tracings of a measured CSV's header `t,NAME,…`, in column order.
fn csv_columns(header: &[&str]) -> Result<Vec<usize>, String> {
    if header.first() != Some(&"t") {
        return Err("the first column must be `t` (seconds)".into());
    }
    let mut cols = Vec::new();
    for name in &header[1..] {
        let i = tracing_index(name).ok_or_else(|| format!("unknown tracing column `{name}`"))?;
        if cols.contains(&i) {
            return Err(format!("column `{name}` appears twice"));
        }
        cols.push(i);
    }
    if cols.is_empty() {
        return Err("no tracing columns".into());
    }
    Ok(cols)
}

/// The rows after a measured CSV's header: the times (s, increasing) and each tracing
/// column's values. Rows are numbered in errors as the file's lines, the header being 1.
fn csv_rows<'a>(
    lines: impl Iterator<Item = &'a str>,
    header: &[&str],
) -> Result<(Vec<f64>, Vec<Vec<f64>>), String> {
    let mut t = Vec::new();
    let mut data: Vec<Vec<f64>> = vec![Vec::new(); header.len() - 1];
    for (n, line) in lines.enumerate() {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != header.len() {
            return Err(format!(
                "row {}: {} fields, the header has {}",
                n + 2,
                fields.len(),
                header.len()
            ));
        }
        let parse = |s: &str, col: &str| {
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("row {}, column `{col}`: `{s}` is not a number", n + 2))
        };
        let time = parse(fields[0], "t")?;
        if let Some(&last) = t.last()
            && time <= last
        {
            return Err(format!("row {}: times must increase", n + 2));
        }
        t.push(time);
        for (j, f) in fields[1..].iter().enumerate() {
            data[j].push(parse(f, header[j + 1])?);
        }
    }
    Ok((t, data))
}

/// Targets of tracings `cols` sampled at times `t` (`data`, a column each): the last
/// cycle of the model's period, taken as it is when on the model's step grid and
/// resampled onto it otherwise.
fn last_cycle_targets(
    t: &[f64],
    data: &[Vec<f64>],
    cols: &[usize],
    config: &SimConfig,
) -> Result<Targets, String> {
    let steps = config
        .steps_per_cycle()
        .map_err(|e| format!("settings: {e}"))?;
    let tc = config.timing().map_err(|e| format!("settings: {e}"))?.t_c;
    let dt = config.dt;
    if t.len() < 4 {
        return Err(format!("{} samples: too few for a cardiac cycle", t.len()));
    }
    let spacing = (t[t.len() - 1] - t[0]) / (t.len() - 1) as f64;
    if t[t.len() - 1] - t[0] < tc - 1.5 * spacing {
        return Err(format!(
            "the samples cover {:.4} s, less than one {tc} s cardiac cycle",
            t[t.len() - 1] - t[0]
        ));
    }
    // The last cycle: samples with t > t_end − t_c (+ half a spacing for rounding).
    let t_end = t[t.len() - 1];
    let start = t.partition_point(|&x| x < t_end - tc + 0.5 * spacing);
    // Samples further apart than a cycle (a last time far beyond the others) leave none in
    // the last one: as many as for any cycle are needed.
    if t.len() - start < 4 {
        return Err(format!(
            "{} samples in the last {tc} s cardiac cycle (the samples are {spacing:.4e} s              apart on average): too few for a cardiac cycle",
            t.len() - start
        ));
    }
    let on_grid = t.len() - start == steps
        && t[start..]
            .iter()
            .enumerate()
            .all(|(k, &x)| (x - (t[start] + k as f64 * dt)).abs() < 1e-6 * dt.max(1e-12));
    let mut observed: Vec<(usize, Vec<f64>)> = Vec::new();
    for (j, &i) in cols.iter().enumerate() {
        let cycle = if on_grid {
            data[j][start..].to_vec()
        } else {
            resample_periodic(&t[start..], &data[j][start..], tc, steps, t[start])
        };
        observed.push((i, cycle));
    }
    observed.sort_by_key(|(i, _)| *i);
    Ok(Targets {
        observed: observed.iter().map(|(i, _)| *i).collect(),
        samples: steps,
        values: observed.into_iter().map(|(_, v)| v).collect(),
    })
}

/// `values` sampled at times `t` (within one cycle from `t0`), resampled at `t0 + k·T/n`
/// by linear interpolation in the phase, wrapping around the cycle.
fn resample_periodic(t: &[f64], values: &[f64], period: f64, n: usize, t0: f64) -> Vec<f64> {
    let phase: Vec<f64> = t.iter().map(|&x| (x - t0).rem_euclid(period)).collect();
    let m = t.len();
    (0..n)
        .map(|k| {
            let p = k as f64 * period / n as f64;
            // The first sample with phase > p (phases increase within the cycle).
            let hi = phase.partition_point(|&x| x <= p);
            let (a, b) = if hi == 0 || hi == m {
                // Between the last sample and the first of the next cycle.
                (m - 1, 0)
            } else {
                (hi - 1, hi)
            };
            let (pa, mut pb) = (phase[a], phase[b]);
            if pb <= pa {
                pb += period;
            }
            let mut pp = p;
            if pp < pa {
                pp += period;
            }
            let w = if pb > pa { (pp - pa) / (pb - pa) } else { 0.0 };
            values[a] + w * (values[b] - values[a])
        })
        .collect()
}

/// The samples of a target cycle the L2 metric compares: every `L2_STRIDE`-th, leaving out
/// the naturally-zero ones.
pub fn compared_samples(cycle: &[f64]) -> Vec<usize> {
    let peak = cycle.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    (0..cycle.len())
        .step_by(L2_STRIDE)
        .filter(|&k| cycle[k].abs() > ZERO_FRACTION * peak)
        .collect()
}

/// Per observed tracing: what its residuals compare.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Term {
    /// Tracing index.
    tracing: usize,
    /// L2: the compared sample indices; FFT: unused.
    samples: Vec<usize>,
    /// L2: target samples; FFT: target amplitudes.
    target: Vec<f64>,
    /// Without a noise level: 1/(scale·√count), each tracing's squares sum to a mean squared
    /// relative error. With σ: 1/(σ·scale) (L2), so the squares sum to −2·log-likelihood.
    weight: f64,
    /// FFT with σ: the weight of the mean (k = 0), whose noise sd is half a harmonic's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    dc_weight: Option<f64>,
    /// L2 of a recording whose start is unknown: the trial cycle is read at each point's
    /// position plus the continuous shift that fits the target best ([`refine_shift`]),
    /// through its Catmull-Rom interpolant.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    align: bool,
    /// A clinical index of the trial cycle against `target[0]`, weighed by 1/sd.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    index: Option<IndexKind>,
    /// Recordings: each compared point lies this fraction of a step after its sample.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    frac: Vec<f64>,
    /// Recordings: each point's own weight factor (√ of the samples averaged into it).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    point_weight: Vec<f64>,
    /// A recording whose level is uncertain: its log scale's prior ([`gain`]); the scale is
    /// fitted with the shift at every evaluation and its prior adds one row after the data's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    gain: Option<GainPrior>,
    /// A recording whose σ was measured from its beats: the lag-one correlation of its noise
    /// (0: white). Its weight already carries the effective-samples factor √((1−ρ)/(1+ρ)).
    #[serde(default, skip_serializing_if = "is_zero")]
    rho: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Term {
    /// Rows of the residual vector: the compared points, then the gain's prior row.
    fn rows(&self) -> usize {
        self.target.len() + usize::from(self.gain.is_some())
    }

    /// The shift and log scale of a recording with a free gain against the trial `cycle`
    /// ([`gain::best_shift_scaled`], then [`gain::refine`]).
    fn shift_gain(&self, cycle: &[f64], prior: &GainPrior) -> (f64, f64) {
        let s0 = gain::best_shift_scaled(cycle, &self.samples, &self.target);
        let pos: Vec<f64> = (0..self.target.len()).map(|p| self.position(p)).collect();
        let w: Vec<f64> = (0..self.target.len()).map(|p| self.point_w(p)).collect();
        let pts = gain::Points {
            pos: &pos,
            w: &w,
            y: &self.target,
        };
        gain::refine(cycle, pts, prior, s0)
    }

    /// The shift and scale of an aligned term against the trial `cycle` (scale 1 with a
    /// fixed gain).
    fn alignment(&self, cycle: &[f64]) -> (f64, f64) {
        match &self.gain {
            Some(g) => {
                let (s, u) = self.shift_gain(cycle, g);
                (s, u.exp())
            }
            None => (self.shift(cycle), 1.0),
        }
    }

    /// Point `p`'s position in the cycle, model steps (its sample plus its fraction).
    #[inline]
    fn position(&self, p: usize) -> f64 {
        self.samples[p] as f64 + self.frac.get(p).copied().unwrap_or(0.0)
    }

    /// Point `p`'s weight (its own factor times the term's).
    #[inline]
    fn point_w(&self, p: usize) -> f64 {
        self.point_weight.get(p).copied().unwrap_or(1.0) * self.weight
    }

    /// The continuous shift of an aligned term against the trial `cycle` ([`best_shift`],
    /// then [`refine_shift`]).
    fn shift(&self, cycle: &[f64]) -> f64 {
        let s0 = best_shift(cycle, &self.samples, &self.target);
        let pos: Vec<f64> = (0..self.target.len()).map(|p| self.position(p)).collect();
        let w: Vec<f64> = (0..self.target.len()).map(|p| self.point_w(p)).collect();
        refine_shift(cycle, &pos, &w, &self.target, s0)
    }

    /// An aligned term's residuals (bit for bit those of `Objective::residuals`) and their
    /// total derivatives along the `K` tangents: the shift s*(θ) moves with the parameters
    /// (∂g/∂s·ds* + ∂g/∂θ = 0 at the minimum, g the misfit's derivative in s), so
    /// dr/dθ = ∂r/∂θ + ∂r/∂s·ds*/dθ, with ds*/dθ = −(∂g/∂θ)/(∂g/∂s). This is the Jacobian
    /// of the variable projection, J_θ − J_s (J_sᵀJ_s)⁻¹ J_sᵀ J_θ up to the residuals'
    /// second-order terms: the direction of the unknown start taken out of every column.
    fn aligned_with_tangents<const K: usize>(
        &self,
        cycle: &[f64],
        tangents: &[[f64; K]],
        r: &mut Vec<f64>,
        dr: &mut Vec<[f64; K]>,
    ) {
        let n = cycle.len();
        let s = self.shift(cycle);
        let m = self.target.len();
        let mut js = Vec::with_capacity(m);
        let mut jt: Vec<[f64; K]> = Vec::with_capacity(m);
        // ∂g/∂θ (g = Σ w²·r·m′) and ∂g/∂s, full and Gauss-Newton.
        let mut gt = [0.0; K];
        let (mut h, mut gn) = (0.0, 0.0);
        for (p, &y) in self.target.iter().enumerate() {
            let (ix, t) = taps(self.position(p) + s, n);
            let (a, b, c) = cubic_weights(t);
            let w = self.point_w(p);
            let v = dot4(&a, cycle, &ix) - y;
            let d = dot4(&b, cycle, &ix);
            let dd = dot4(&c, cycle, &ix);
            let ww = w * w;
            h += ww * (d * d + v * dd);
            gn += ww * d * d;
            let mut tv = [0.0; K];
            for (l, (tl, gl)) in tv.iter_mut().zip(gt.iter_mut()).enumerate() {
                let at = |q: usize| tangents[ix[q]][l];
                *tl = a[0] * at(0) + a[1] * at(1) + a[2] * at(2) + a[3] * at(3);
                let td = b[0] * at(0) + b[1] * at(1) + b[2] * at(2) + b[3] * at(3);
                *gl += ww * (*tl * d + v * td);
            }
            r.push(v * w);
            js.push(d * w);
            jt.push(tv.map(|x| x * w));
        }
        let curv = if h > 0.0 { h } else { gn };
        let ds: [f64; K] = if curv > 0.0 {
            gt.map(|g| -g / curv)
        } else {
            [0.0; K]
        };
        for (row, &j) in jt.iter_mut().zip(&js) {
            for (x, &d) in row.iter_mut().zip(&ds) {
                *x += j * d;
            }
        }
        dr.extend(jt);
    }
}

/// Catmull-Rom weights of the four samples around fraction `t` ∈ [0, 1) of a step (the
/// samples before, at, after and two after): for the value, its first and its second
/// derivative with respect to the position (per step). The interpolant passes through the
/// samples and is continuously differentiable, so a residual read at a shifted position is
/// smooth in the shift and in the parameters.
#[inline]
pub(crate) fn cubic_weights(t: f64) -> ([f64; 4], [f64; 4], [f64; 4]) {
    let t2 = t * t;
    let t3 = t2 * t;
    (
        [
            0.5 * (-t + 2.0 * t2 - t3),
            0.5 * (2.0 - 5.0 * t2 + 3.0 * t3),
            0.5 * (t + 4.0 * t2 - 3.0 * t3),
            0.5 * (t3 - t2),
        ],
        [
            0.5 * (-1.0 + 4.0 * t - 3.0 * t2),
            0.5 * (9.0 * t2 - 10.0 * t),
            0.5 * (1.0 + 8.0 * t - 9.0 * t2),
            0.5 * (3.0 * t2 - 2.0 * t),
        ],
        [2.0 - 3.0 * t, 9.0 * t - 5.0, 4.0 - 9.0 * t, 3.0 * t - 1.0],
    )
}

/// The four samples of a periodic cycle of `n` around position `x` (model steps, any real)
/// and the fraction of a step past the second.
#[inline]
pub(crate) fn taps(x: f64, n: usize) -> ([usize; 4], f64) {
    let nf = n as f64;
    // x.rem_euclid(n), without the division for the usual −n ≤ x < 2n (x − n is exact there,
    // and x + n is what rem_euclid computes for −n ≤ x < 0).
    let x = if (0.0..nf).contains(&x) {
        x
    } else if (nf..2.0 * nf).contains(&x) {
        x - nf
    } else if (-nf..0.0).contains(&x) {
        x + nf
    } else {
        x.rem_euclid(nf)
    };
    let mut i = x.floor() as usize;
    let mut t = x - i as f64;
    if i >= n {
        // x within rounding of n.
        i = 0;
        t = 0.0;
    }
    let wrap = |j: usize| if j >= n { j - n } else { j };
    (
        [
            if i == 0 { n - 1 } else { i - 1 },
            i,
            wrap(i + 1),
            wrap(i + 2),
        ],
        t,
    )
}

#[inline]
pub(crate) fn dot4(w: &[f64; 4], c: &[f64], ix: &[usize; 4]) -> f64 {
    w[0] * c[ix[0]] + w[1] * c[ix[1]] + w[2] * c[ix[2]] + w[3] * c[ix[3]]
}

/// The periodic cycle's Catmull-Rom interpolant at position `x` (model steps).
pub fn cycle_at(cycle: &[f64], x: f64) -> f64 {
    let (ix, t) = taps(x, cycle.len());
    dot4(&cubic_weights(t).0, cycle, &ix)
}

/// Σ w²·(m(x + s) − y)² of points at positions `pos` against the cycle's interpolant, and
/// the first and second derivative of its half with respect to s (the second both in full
/// and in the Gauss-Newton form Σ w²·m′²).
fn shift_misfit(cycle: &[f64], pos: &[f64], w: &[f64], target: &[f64], s: f64) -> [f64; 4] {
    let n = cycle.len();
    let (mut e, mut g, mut h, mut gn) = (0.0, 0.0, 0.0, 0.0);
    for ((&x, &wp), &y) in pos.iter().zip(w).zip(target) {
        let (ix, t) = taps(x + s, n);
        let (a, b, c) = cubic_weights(t);
        let r = dot4(&a, cycle, &ix) - y;
        let d = dot4(&b, cycle, &ix);
        let dd = dot4(&c, cycle, &ix);
        let ww = wp * wp;
        e += ww * r * r;
        g += ww * r * d;
        h += ww * (d * d + r * dd);
        gn += ww * d * d;
    }
    [e, g, h, gn]
}

/// The continuous shift (model steps, 0 ≤ s < n) that minimises Σ w²·(m(x + s) − y)² near
/// the whole-step shift `s0`, with m the Catmull-Rom interpolant of the periodic cycle: a
/// parabola through the misfits at s0 − 1, s0 and s0 + 1, then Newton steps (Gauss-Newton
/// where the curvature is not positive), each halved until the misfit does not grow, to
/// convergence. A function of the numbers only; continuous in the cycle's values wherever
/// the best whole-step shift stays in the same valley.
pub fn refine_shift(cycle: &[f64], pos: &[f64], w: &[f64], target: &[f64], s0: usize) -> f64 {
    let n = cycle.len();
    let s0 = s0 as f64;
    let f = |s: f64| shift_misfit(cycle, pos, w, target, s);
    let (em, e0, ep) = (f(s0 - 1.0)[0], f(s0)[0], f(s0 + 1.0)[0]);
    let denom = em - 2.0 * e0 + ep;
    let mut s = if denom > 0.0 {
        s0 + (0.5 * (em - ep) / denom).clamp(-1.0, 1.0)
    } else {
        s0
    };
    let mut cur = f(s);
    if cur[0] > e0 {
        s = s0;
        cur = f(s);
    }
    for _ in 0..40 {
        let [e, g, h, gn] = cur;
        let curv = if h > 0.0 { h } else { gn };
        if curv.is_nan() || curv <= 0.0 {
            break;
        }
        let mut step = (-g / curv).clamp(-1.0, 1.0);
        let mut moved = false;
        for _ in 0..20 {
            let next = f(s + step);
            if next[0] <= e {
                s += step;
                cur = next;
                moved = true;
                break;
            }
            step *= 0.5;
        }
        if !moved || step.abs() < 1e-11 {
            break;
        }
    }
    let s = s.rem_euclid(n as f64);
    if s >= n as f64 { 0.0 } else { s }
}

/// The circular shift s (in samples) that minimises Σ_k (cycle[(k + s) mod n] − target_k)²
/// over the compared samples k: every `L2_STRIDE`-th shift first, then every shift within a
/// stride of the best two. Ties go to the smaller shift, so the result is a function of the
/// numbers only.
pub fn best_shift(cycle: &[f64], samples: &[usize], target: &[f64]) -> usize {
    let n = cycle.len();
    let sse = |s: usize| -> f64 {
        let mut e = 0.0;
        for (&k, &y) in samples.iter().zip(target) {
            let mut i = k + s;
            if i >= n {
                i -= n;
            }
            let d = cycle[i] - y;
            e += d * d;
        }
        e
    };
    search_shifts(n, sse)
}

/// The whole-step circular shift of a cycle of `n` that minimises `crit`: every
/// `L2_STRIDE`-th shift, then every shift within a stride of the best two; ties go to the
/// smaller shift, so the result is a function of the numbers only.
pub(crate) fn search_shifts(n: usize, crit: impl Fn(usize) -> f64) -> usize {
    let better = |a: (f64, usize), b: (f64, usize)| a.0 < b.0 || (a.0 == b.0 && a.1 < b.1);
    let mut top = [(f64::INFINITY, 0usize); 2];
    for s in (0..n).step_by(L2_STRIDE) {
        let c = (crit(s), s);
        if better(c, top[0]) {
            top[1] = top[0];
            top[0] = c;
        } else if better(c, top[1]) {
            top[1] = c;
        }
    }
    let mut best = (f64::INFINITY, 0usize);
    for &(_, centre) in &top {
        for d in 0..=2 * L2_STRIDE {
            let s = (centre + n + d - L2_STRIDE) % n;
            let c = (crit(s), s);
            if better(c, best) {
                best = c;
            }
        }
    }
    best.1
}

/// How one compared target fits a trial run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TermFit {
    pub tracing: &'static str,
    /// `tracing`, `recording` or the index kind (`PI`, …).
    pub kind: String,
    /// Recordings: the continuous circular shift of the trial cycle that fits best, in
    /// model steps (0 ≤ shift < steps per cycle).
    pub shift: Option<f64>,
    /// Recordings with a free gain: the fitted scale, stated flow / model flow.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<f64>,
    /// Sum of squared residuals and their number.
    pub chi2: f64,
    pub n: usize,
    /// RMS of (trial − target) over the compared samples relative to the target's largest
    /// |value| (indices: the trial's index).
    pub rms: f64,
}

/// One term of an objective as the posterior sees it ([`Objective::layout`]).
#[derive(Debug, Clone, PartialEq)]
pub struct TermLayout {
    pub tracing: usize,
    /// `tracing`, `recording` or the index kind.
    pub kind: String,
    /// Its data rows.
    pub data: std::ops::Range<usize>,
    /// A free gain: the row of its prior, and the prior.
    pub gain: Option<(usize, GainPrior)>,
    /// Lag-one correlation of its noise (0: white).
    pub rho: f64,
}

/// A calibration objective: targets and metric, as residuals; with a noise level σ per
/// tracing and a prior, the residuals' sum of squares is −2·log-posterior (up to a constant).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Objective {
    pub metric: Metric,
    pub targets: Targets,
    terms: Vec<Term>,
    residual_count: usize,
    /// Noise sd of each observed tracing (as `targets.observed`), relative to its largest
    /// |value|; `None`: no noise model (plain least squares, every tracing weighing alike).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<Vec<f64>>,
    /// The prior, whose residuals follow the data's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior: Option<Prior>,
}

impl Objective {
    /// Plain least squares: no noise level, no prior.
    pub fn new(targets: Targets, metric: Metric) -> Self {
        Self::bayesian(targets, metric, None, None)
    }

    /// With the noise sd `sigma[j]` of tracing `targets.observed[j]` (relative to its
    /// largest |value|) and a prior.
    pub fn bayesian(
        targets: Targets,
        metric: Metric,
        sigma: Option<Vec<f64>>,
        prior: Option<Prior>,
    ) -> Self {
        let n_samples = targets.samples.max(1) as f64;
        let mut terms = Vec::new();
        for (j, &tracing) in targets.observed.iter().enumerate() {
            let cycle = &targets.values[j];
            let s = sigma.as_ref().map(|s| s[j]);
            let term = match metric {
                Metric::L2 => {
                    let peak = cycle.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                    let samples = compared_samples(cycle);
                    if samples.is_empty() {
                        continue; // a tracing that is zero throughout carries no shape
                    }
                    let target = samples.iter().map(|&k| cycle[k]).collect();
                    let weight = match s {
                        Some(s) => 1.0 / (s * peak),
                        None => 1.0 / (peak * (samples.len() as f64).sqrt()),
                    };
                    Term {
                        tracing,
                        samples,
                        target,
                        weight,
                        dc_weight: None,
                        align: false,
                        index: None,
                        frac: Vec::new(),
                        point_weight: Vec::new(),
                        gain: None,
                        rho: 0.0,
                    }
                }
                Metric::Fft => {
                    let amp = harmonic_amplitudes(cycle);
                    let peak = amp.iter().fold(0.0f64, |m, v| m.max(*v));
                    if peak == 0.0 {
                        continue;
                    }
                    // White noise of sd σ·scale on n samples: the mean's sd is σ·scale/√n,
                    // a harmonic amplitude's σ·scale·√(2/n).
                    let scale = cycle.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                    let (weight, dc_weight) = match s {
                        Some(s) => (
                            (n_samples / 2.0).sqrt() / (s * scale),
                            Some(n_samples.sqrt() / (s * scale)),
                        ),
                        None => (1.0 / (peak * (FFT_COMPONENTS as f64).sqrt()), None),
                    };
                    Term {
                        tracing,
                        samples: Vec::new(),
                        target: amp.to_vec(),
                        weight,
                        dc_weight,
                        align: false,
                        index: None,
                        frac: Vec::new(),
                        point_weight: Vec::new(),
                        gain: None,
                        rho: 0.0,
                    }
                }
            };
            terms.push(term);
        }
        let residual_count = terms.iter().map(Term::rows).sum();
        Self {
            metric,
            targets,
            terms,
            residual_count,
            sigma,
            prior,
        }
    }

    /// Marks the L2 terms of `tracings` as recordings of unknown start: each is compared
    /// after the continuous circular shift of the trial cycle that fits it best, found
    /// afresh at every evaluation ([`best_shift`] to the step, [`refine_shift`] within it),
    /// so that the residuals are continuous in the parameters (the FFT metric's amplitudes
    /// do not depend on the shift).
    pub fn with_alignment(mut self, tracings: &[usize]) -> Self {
        for t in &mut self.terms {
            if self.metric == Metric::L2 && tracings.contains(&t.tracing) {
                t.align = true;
            }
        }
        self
    }

    /// Compares tracing `tracing` (L2) at the phases of a recording's own samples instead of
    /// the model's grid: `points` are (position in model steps within the cycle, value,
    /// number of samples averaged into it); residual (m(position + shift) − value) ·
    /// √count · `weight`, with m the trial cycle's Catmull-Rom interpolant between steps and
    /// the continuous shift fitted at each evaluation. No interpolation of the data: its own sampling
    /// neither smooths the peaks nor biases the fit.
    pub fn with_recording_points(
        mut self,
        tracing: usize,
        points: &[(f64, f64, usize)],
        weight: f64,
    ) -> Self {
        if self.metric != Metric::L2 {
            return self;
        }
        let n = self.targets.samples;
        if let Some(t) = self.terms.iter_mut().find(|t| t.tracing == tracing) {
            t.samples = points
                .iter()
                .map(|p| (p.0.floor() as usize).min(n - 1))
                .collect();
            t.frac = points
                .iter()
                .map(|p| (p.0 - p.0.floor()).clamp(0.0, 1.0))
                .collect();
            t.target = points.iter().map(|p| p.1).collect();
            t.point_weight = points.iter().map(|p| (p.2 as f64).sqrt()).collect();
            t.weight = weight;
            t.align = true;
        }
        self.residual_count = self.terms.iter().map(Term::rows).sum();
        self
    }

    /// Gives the recording of `tracing` (after [`Self::with_recording_points`]) a free gain
    /// under `gain`'s prior (`None`: fixed) and its noise's lag-one correlation `rho` (the
    /// weight given must already carry the effective-samples factor).
    pub fn with_recording_noise(
        mut self,
        tracing: usize,
        gain: Option<GainPrior>,
        rho: f64,
    ) -> Self {
        if let Some(t) = self
            .terms
            .iter_mut()
            .find(|t| t.tracing == tracing && t.align)
        {
            t.gain = gain;
            t.rho = rho;
        }
        self.residual_count = self.terms.iter().map(Term::rows).sum();
        self
    }

    /// Adds clinical index targets: (tracing, kind, value, sd); residual (I − value)/sd.
    pub fn with_indices(mut self, indices: &[(usize, IndexKind, f64, f64)]) -> Self {
        for &(tracing, kind, value, sd) in indices {
            self.terms.push(Term {
                tracing,
                samples: Vec::new(),
                target: vec![value],
                weight: 1.0 / sd,
                dc_weight: None,
                align: false,
                index: Some(kind),
                frac: Vec::new(),
                point_weight: Vec::new(),
                gain: None,
                rho: 0.0,
            });
        }
        self.residual_count = self.terms.iter().map(Term::rows).sum();
        self
    }

    /// Whether any target is a recording aligned at each evaluation.
    pub fn has_alignment(&self) -> bool {
        self.terms.iter().any(|t| t.align)
    }

    /// How each target fits the run `t`: shifts, χ² and RMS, in the order of the terms.
    pub fn fits(&self, t: &Tracings) -> Vec<TermFit> {
        let r = self.residuals(t);
        let mut at = 0;
        self.terms
            .iter()
            .map(|term| {
                let m = term.target.len();
                let rows = &r[at..at + m];
                at += term.rows();
                let cycle = t.last_cycle(term.tracing);
                let chi2 = sum_of_squares(rows);
                let mut scale = None;
                let (kind, shift, rms) = match term.index {
                    Some(kind) => (kind.name().to_string(), None, kind.of(cycle).0),
                    None => {
                        let aligned = term.align.then(|| term.alignment(cycle));
                        let shift = aligned.map(|a| a.0);
                        let k = aligned.map_or(1.0, |a| a.1);
                        scale = term.gain.map(|_| k);
                        let j = self
                            .targets
                            .observed
                            .iter()
                            .position(|&o| o == term.tracing)
                            .expect("a term of an observed tracing");
                        let target = &self.targets.values[j];
                        let peak = target.iter().fold(0.0f64, |a, v| a.max(v.abs()));
                        let n = cycle.len();
                        let ss: f64 = (0..n)
                            .map(|q| {
                                let m = match shift {
                                    Some(s) => cycle_at(cycle, q as f64 + s),
                                    None => cycle[q],
                                };
                                let d = k * m - target[q];
                                d * d
                            })
                            .sum();
                        let kind = if term.align { "recording" } else { "tracing" };
                        (kind.to_string(), shift, (ss / n as f64).sqrt() / peak)
                    }
                };
                TermFit {
                    tracing: TRACING_NAMES[term.tracing],
                    kind,
                    shift,
                    scale,
                    chi2,
                    n: m,
                    rms,
                }
            })
            .collect()
    }

    /// The targets on the clock of run `t`: each recording shifted by its best shift (read
    /// through its Catmull-Rom interpolant; for plots of target against fit).
    pub fn targets_on_run(&self, t: &Tracings) -> Targets {
        let mut out = self.targets.clone();
        for term in self.terms.iter().filter(|t| t.align) {
            let cycle = t.last_cycle(term.tracing);
            let (s, scale) = term.alignment(cycle);
            if let Some(j) = out.observed.iter().position(|&o| o == term.tracing) {
                let src = &self.targets.values[j];
                out.values[j] = (0..src.len())
                    .map(|k| cycle_at(src, k as f64 - s) / scale)
                    .collect();
            }
        }
        out
    }

    /// Length of the residual vector (the data's, then the prior's).
    pub fn residual_count(&self) -> usize {
        self.residual_count + self.prior.as_ref().map_or(0, Prior::len)
    }

    /// Length of the data part of the residual vector.
    pub fn data_residual_count(&self) -> usize {
        self.residual_count
    }

    /// Which rows of the data residuals each compared tracing fills: (tracing, rows).
    pub fn term_rows(&self) -> Vec<(usize, std::ops::Range<usize>)> {
        let mut at = 0;
        self.terms
            .iter()
            .map(|t| {
                let r = at..at + t.rows();
                at = r.end;
                (t.tracing, r)
            })
            .collect()
    }

    /// Each term's place in the residual vector and its noise model, for the posterior's
    /// misfit tests and gain intervals.
    pub fn layout(&self) -> Vec<TermLayout> {
        let mut at = 0;
        self.terms
            .iter()
            .map(|t| {
                let data = at..at + t.target.len();
                at += t.rows();
                TermLayout {
                    tracing: t.tracing,
                    kind: match t.index {
                        Some(k) => k.name().to_string(),
                        None if t.align => "recording".into(),
                        None => "tracing".into(),
                    },
                    gain: t.gain.map(|g| (data.end, g)),
                    data,
                    rho: t.rho,
                }
            })
            .collect()
    }

    /// The sd of term `i`'s log scale given the parameters, from its data residuals `r`
    /// (κ·m·w = r + y·w): 1/√(Σ(κ·m·w)² + 1/τ²), the shift's coupling left out. `None`
    /// with a fixed gain.
    pub fn gain_conditional_sd(&self, i: usize, r: &[f64]) -> Option<f64> {
        let t = self.terms.get(i)?;
        let g = t.gain?;
        let info: f64 = r
            .iter()
            .zip(&t.target)
            .enumerate()
            .map(|(p, (&rp, &y))| {
                let x = rp + y * t.point_w(p);
                x * x
            })
            .sum();
        Some(1.0 / (info + 1.0 / (g.sd_log * g.sd_log)).sqrt())
    }

    /// Residuals of parameters `ps` whose run gave `t`: the data's, then the prior's.
    pub fn residuals_at(&self, ps: &ParameterSet, t: &Tracings) -> Vec<f64> {
        let mut r = self.residuals(t);
        if let Some(p) = &self.prior {
            p.append_residuals(ps, &mut r);
        }
        r
    }

    /// Data residuals of a trial run (its recorded cycle against the targets).
    pub fn residuals(&self, t: &Tracings) -> Vec<f64> {
        let mut r = Vec::with_capacity(self.residual_count);
        for term in &self.terms {
            let cycle = t.last_cycle(term.tracing);
            if let Some(kind) = term.index {
                r.push((kind.of(cycle).0 - term.target[0]) * term.weight);
                continue;
            }
            match self.metric {
                Metric::L2 if term.align => match &term.gain {
                    Some(g) => {
                        let (s, u) = term.shift_gain(cycle, g);
                        let k = u.exp();
                        for (p, &y) in term.target.iter().enumerate() {
                            let m = cycle_at(cycle, term.position(p) + s);
                            r.push((k * m - y) * term.point_w(p));
                        }
                        r.push((u - g.mean_log) / g.sd_log);
                    }
                    None => {
                        let s = term.shift(cycle);
                        for (p, &y) in term.target.iter().enumerate() {
                            r.push((cycle_at(cycle, term.position(p) + s) - y) * term.point_w(p));
                        }
                    }
                },
                Metric::L2 => {
                    if term.frac.is_empty() {
                        for (&k, &y) in term.samples.iter().zip(&term.target) {
                            r.push((cycle[k] - y) * term.weight);
                        }
                    } else {
                        let n = cycle.len();
                        for (p, &y) in term.target.iter().enumerate() {
                            let (i, f, w) = (term.samples[p], term.frac[p], term.point_w(p));
                            let j = if i + 1 == n { 0 } else { i + 1 };
                            r.push((cycle[i] + f * (cycle[j] - cycle[i]) - y) * w);
                        }
                    }
                }
                Metric::Fft => {
                    let amp = harmonic_amplitudes(cycle);
                    for (k, (a, y)) in amp.iter().zip(&term.target).enumerate() {
                        let w = match (k, term.dc_weight) {
                            (0, Some(w)) => w,
                            _ => term.weight,
                        };
                        r.push((a - y) * w);
                    }
                }
            }
        }
        r
    }

    /// The tracings the residuals read, in the order of their terms.
    pub fn tracings(&self) -> Vec<usize> {
        self.terms.iter().map(|t| t.tracing).collect()
    }

    /// Data residuals of a dual pass (bit for bit [`Self::residuals`] of the same run) and their
    /// derivatives along its `K` tangent slots. `trace` must record [`Self::tracings`].
    pub fn residuals_with_tangents<const K: usize>(
        &self,
        trace: &DualTrace<K>,
    ) -> (Vec<f64>, Vec<[f64; K]>) {
        let mut r = Vec::with_capacity(self.residual_count);
        let mut dr = Vec::with_capacity(self.residual_count);
        for term in &self.terms {
            let row = trace
                .tracings
                .iter()
                .position(|&i| i == term.tracing)
                .expect("the pass records every tracing of the objective");
            let (cycle, tangents) = (&trace.values[row], &trace.tangents[row]);
            if let Some(kind) = term.index {
                let (v, [wmax, wmin, wmean], kmax, kmin) = kind.of(cycle);
                let n = cycle.len() as f64;
                let mut d = [0.0; K];
                for (l, dl) in d.iter_mut().enumerate() {
                    let mean: f64 = tangents.iter().map(|t| t[l]).sum::<f64>() / n;
                    *dl = (wmax * tangents[kmax][l] + wmin * tangents[kmin][l] + wmean * mean)
                        * term.weight;
                }
                r.push((v - term.target[0]) * term.weight);
                dr.push(d);
                continue;
            }
            match self.metric {
                Metric::L2 if term.align => match &term.gain {
                    Some(g) => {
                        let z = term.shift_gain(cycle, g);
                        let pos: Vec<f64> =
                            (0..term.target.len()).map(|p| term.position(p)).collect();
                        let w: Vec<f64> = (0..term.target.len()).map(|p| term.point_w(p)).collect();
                        let pts = gain::Points {
                            pos: &pos,
                            w: &w,
                            y: &term.target,
                        };
                        gain::residuals_with_tangents(cycle, tangents, pts, g, z, &mut r, &mut dr);
                    }
                    None => term.aligned_with_tangents(cycle, tangents, &mut r, &mut dr),
                },
                Metric::L2 => {
                    if term.frac.is_empty() {
                        for (&k, &y) in term.samples.iter().zip(&term.target) {
                            r.push((cycle[k] - y) * term.weight);
                            dr.push(tangents[k].map(|d| d * term.weight));
                        }
                    } else {
                        let n = cycle.len();
                        for (p, &y) in term.target.iter().enumerate() {
                            let (i, f, w) = (term.samples[p], term.frac[p], term.point_w(p));
                            let j = if i + 1 == n { 0 } else { i + 1 };
                            r.push((cycle[i] + f * (cycle[j] - cycle[i]) - y) * w);
                            let mut d = [0.0; K];
                            for (l, dl) in d.iter_mut().enumerate() {
                                *dl = (tangents[i][l] + f * (tangents[j][l] - tangents[i][l])) * w;
                            }
                            dr.push(d);
                        }
                    }
                }
                Metric::Fft => {
                    let (amp, damp) = harmonic_amplitudes_with_tangents(cycle, tangents);
                    for (k, ((a, da), y)) in amp.iter().zip(&damp).zip(&term.target).enumerate() {
                        let w = match (k, term.dc_weight) {
                            (0, Some(w)) => w,
                            _ => term.weight,
                        };
                        r.push((a - y) * w);
                        dr.push(da.map(|d| d * w));
                    }
                }
            }
        }
        (r, dr)
    }

    /// Sum of squared data residuals.
    pub fn value(&self, t: &Tracings) -> f64 {
        sum_of_squares(&self.residuals(t))
    }

    /// Sum of squared residuals, the prior's included.
    pub fn value_at(&self, ps: &ParameterSet, t: &Tracings) -> f64 {
        let mut v = self.value(t);
        if let Some(p) = &self.prior {
            let mut r = Vec::with_capacity(p.len());
            p.append_residuals(ps, &mut r);
            v += sum_of_squares(&r);
        }
        v
    }
}

pub fn sum_of_squares(r: &[f64]) -> f64 {
    r.iter().map(|v| v * v).sum()
}

/// One-sided amplitudes of spectral components k = 0…5 of one cycle: |X_0|/n and 2|X_k|/n.
///
/// Computed as a direct DFT of the six bins (6·n multiply-adds), not a full FFT: only six
/// of the n = 1075 bins are wanted, and 1075 = 5²·43 makes a full transform several times
/// dearer. Checked against `rustfft` in the tests.
pub fn harmonic_amplitudes(cycle: &[f64]) -> [f64; FFT_COMPONENTS] {
    let n = cycle.len();
    let tw = twiddles(n);
    let mut out = [0.0; FFT_COMPONENTS];
    for (k, o) in out.iter_mut().enumerate() {
        let (mut re, mut im) = (0.0, 0.0);
        for (j, &x) in cycle.iter().enumerate() {
            // (k·j) mod n indexes the table of e^(−2πi·m/n).
            let (c, s) = tw[(k * j) % n];
            re += x * c;
            im += x * s;
        }
        let mag = (re * re + im * im).sqrt() / n as f64;
        *o = if k == 0 { mag } else { 2.0 * mag };
    }
    out
}

/// [`harmonic_amplitudes`] (the same values, bit for bit) and their tangents.
fn harmonic_amplitudes_with_tangents<const K: usize>(
    cycle: &[f64],
    tangents: &[[f64; K]],
) -> ([f64; FFT_COMPONENTS], [[f64; K]; FFT_COMPONENTS]) {
    let n = cycle.len();
    let tw = twiddles(n);
    let mut out = [0.0; FFT_COMPONENTS];
    let mut dout = [[0.0; K]; FFT_COMPONENTS];
    for k in 0..FFT_COMPONENTS {
        let (mut re, mut im) = (0.0, 0.0);
        let (mut dre, mut dim) = ([0.0; K], [0.0; K]);
        for (j, (&x, dx)) in cycle.iter().zip(tangents).enumerate() {
            let (c, s) = tw[(k * j) % n];
            re += x * c;
            im += x * s;
            for l in 0..K {
                dre[l] += dx[l] * c;
                dim[l] += dx[l] * s;
            }
        }
        let norm = (re * re + im * im).sqrt();
        let mag = norm / n as f64;
        let f = if k == 0 { 1.0 } else { 2.0 };
        out[k] = if k == 0 { mag } else { 2.0 * mag };
        if norm > 0.0 {
            for l in 0..K {
                dout[k][l] = f * (re * dre[l] + im * dim[l]) / (norm * n as f64);
            }
        }
    }
    (out, dout)
}

/// cos and sin of −2π·m/n for m < n, computed once per n.
fn twiddles(n: usize) -> std::sync::Arc<Vec<(f64, f64)>> {
    use std::collections::HashMap;
    use std::sync::{Arc, Mutex, OnceLock};
    type Table = Arc<Vec<(f64, f64)>>;
    static CACHE: OnceLock<Mutex<HashMap<usize, Table>>> = OnceLock::new();
    let cache = CACHE.get_or_init(|| Mutex::new(HashMap::new()));
    let mut c = cache.lock().expect("no panics while held");
    c.entry(n)
        .or_insert_with(|| {
            let w = -2.0 * std::f64::consts::PI / n as f64;
            Arc::new(
                (0..n)
                    .map(|m| ((w * m as f64).cos(), (w * m as f64).sin()))
                    .collect(),
            )
        })
        .clone()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rustfft::{FftPlanner, num_complex::Complex};

    #[test]
    fn harmonic_amplitudes_match_rustfft() {
        let n = 1075;
        let x: Vec<f64> = (0..n)
            .map(|j| {
                let t = j as f64 / n as f64 * std::f64::consts::TAU;
                3.0 + 2.0 * t.sin() + 0.5 * (3.0 * t + 0.3).cos() + 0.1 * (j % 7) as f64
            })
            .collect();
        let mut buf: Vec<Complex<f64>> = x.iter().map(|&v| Complex::new(v, 0.0)).collect();
        FftPlanner::new().plan_fft_forward(n).process(&mut buf);
        let ours = harmonic_amplitudes(&x);
        for k in 0..FFT_COMPONENTS {
            let want = buf[k].norm() / n as f64 * if k == 0 { 1.0 } else { 2.0 };
            assert!(
                (ours[k] - want).abs() < 1e-12,
                "k={k}: {} vs {want}",
                ours[k]
            );
        }
        assert!(
            (ours[1] - 2.0).abs() < 1e-2 && (ours[3] - 0.5).abs() < 1e-2,
            "{ours:?}"
        );
    }

    #[test]
    fn periodic_resampling_is_exact_for_linear_pieces_and_wraps() {
        // A triangle wave sampled at 7 uneven points of a period of 1.
        let t = [0.05, 0.2, 0.35, 0.5, 0.62, 0.8, 0.93];
        let f = |p: f64| if p < 0.5 { p } else { 1.0 - p };
        let v: Vec<f64> = t.iter().map(|&x| f(x)).collect();
        let r = resample_periodic(&t, &v, 1.0, 10, 0.05);
        for (k, got) in r.iter().enumerate() {
            let p = 0.05 + k as f64 * 0.1;
            let p = p % 1.0;
            // Inside the sampled stretch, between peaks, interpolation is exact.
            if (0.2..=0.5).contains(&p) || (0.5..=0.93).contains(&p) {
                assert!((got - f(p)).abs() < 1e-12, "p={p}: {got}");
            }
        }
        // The wrap-around stretch: between 0.93 (0.07) and 1.05 (0.05).
        let want = 0.07 + (0.05 - 0.07) * ((1.0 - 0.93 + 0.05 - 0.05 - 0.0) / 0.12);
        assert!((r[0] - v[0]).abs() < 1e-12 || (r[0] - want).abs() < 1e-12);
    }
}
