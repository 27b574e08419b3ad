//! A velocity recording's level as a nuisance parameter (docs/RECORDINGS.md, "Gains").
//!
//! A velocity turns into a flow by π·d²/4 × profile / cos θ, and the diameter, the profile
//! and the angle are each uncertain: a caliper 6% off makes the flow 12% off. Each such
//! recording has a scale κ = (stated flow)/(true flow), u = ln κ with a normal prior, and its
//! residuals are (κ·m(x + s) − y)·w: the trial cycle m, read at the recording's shift s,
//! against the data y in the data's own noise units. At every evaluation (s, u) are fitted
//! together (the profile likelihood), so the residuals are continuous in the parameters; the
//! prior adds the row (u − μ)/τ, and the Jacobian is that of the variable projection (as
//! for the shift alone), so the posterior's intervals carry the level's uncertainty.

use serde::{Deserialize, Serialize};

use crate::fit::objective::{cubic_weights, dot4, search_shifts, taps};

/// The prior of a recording's log scale u = ln(stated flow / true flow): N(mean_log, sd_log²).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GainPrior {
    pub mean_log: f64,
    pub sd_log: f64,
}

/// Nodes and weights of the standard normal for the angle's moments: the trapezoid rule on
/// ±8 sd with 4001 points (Σw = 1 to 1e-15, exact enough for smooth integrands).
fn normal_nodes() -> Vec<(f64, f64)> {
    let n = 4001;
    let h = 16.0 / (n - 1) as f64;
    let c = 1.0 / (2.0 * std::f64::consts::PI).sqrt();
    (0..n)
        .map(|i| {
            let z = -8.0 + i as f64 * h;
            (z, c * (-0.5 * z * z).exp() * h)
        })
        .collect()
}

impl GainPrior {
    /// The prior of the scale from what the job states: the diameter d ± sd_d (cm), the
    /// profile p ± sd_p and the angle θ ± sd_θ (degrees) at which the velocities were taken.
    /// Flow ∝ d²·p/cos θ, so ln(true/stated) has mean E[ln(cos θ_s / cos θ)] and variance
    /// (2·sd_d/d)² + (sd_p/p)² + Var[ln cos θ], the angle's moments taken by quadrature over
    /// its normal (truncated below 89°): at θ = 0 the angle's first-order effect vanishes and
    /// only this second-order one is left. `None` when every sd is 0 (the gain is exact).
    pub fn from_stated(
        diameter_cm: f64,
        diameter_sd_cm: f64,
        profile: f64,
        profile_sd: f64,
        angle_deg: f64,
        angle_sd_deg: f64,
    ) -> Option<Self> {
        let rd = diameter_sd_cm / diameter_cm;
        let rp = profile_sd / profile;
        let (mut mean, mut var) = (0.0, 0.0);
        if angle_sd_deg > 0.0 {
            let lim = 89f64.to_radians();
            let (t0, sd) = (angle_deg.to_radians(), angle_sd_deg.to_radians());
            let ln_cos0 = t0.cos().ln();
            let (mut m1, mut m2, mut mass) = (0.0, 0.0, 0.0);
            for (z, w) in normal_nodes() {
                let t = t0 + sd * z;
                if t.abs() >= lim {
                    continue;
                }
                // ln(true/stated) from the angle: ln cos θ_s − ln cos θ.
                let x = ln_cos0 - t.cos().ln();
                m1 += w * x;
                m2 += w * x * x;
                mass += w;
            }
            mean = m1 / mass;
            var = (m2 / mass - mean * mean).max(0.0);
        }
        let var = 4.0 * rd * rd + rp * rp + var;
        (var > 0.0).then(|| Self {
            // u = ln(stated/true) = −ln(true/stated).
            mean_log: -mean,
            sd_log: var.sqrt(),
        })
    }
}

/// The whole-step circular shift that fits best once the scale is profiled out: the one
/// maximising (Σ m·y)²/Σ m² over the compared samples (where Σ m·y > 0), searched as
/// [`search_shifts`] does.
pub fn best_shift_scaled(cycle: &[f64], samples: &[usize], target: &[f64]) -> usize {
    let n = cycle.len();
    let crit = |s: usize| -> f64 {
        let (mut a, mut b) = (0.0, 0.0);
        for (&k, &y) in samples.iter().zip(target) {
            let mut i = k + s;
            if i >= n {
                i -= n;
            }
            a += cycle[i] * y;
            b += cycle[i] * cycle[i];
        }
        if a > 0.0 && b > 0.0 { -a * a / b } else { 0.0 }
    };
    search_shifts(n, crit)
}

/// E(s, u) = Σ w²(e^u·m(x + s) − y)² + ((u − μ)/τ)², the gradient of E/2 in (s, u) and its
/// Hessian, in full and in the Gauss–Newton form ([ss, su, uu]).
#[derive(Debug, Clone, Copy)]
struct Local {
    e: f64,
    g: [f64; 2],
    h: [f64; 3],
    gn: [f64; 3],
}

/// The points of one recording: positions (model steps), weights and values.
#[derive(Debug, Clone, Copy)]
pub struct Points<'a> {
    pub pos: &'a [f64],
    pub w: &'a [f64],
    pub y: &'a [f64],
}

fn local(cycle: &[f64], pts: Points<'_>, prior: &GainPrior, s: f64, u: f64) -> Local {
    let n = cycle.len();
    let k = u.exp();
    let mut l = Local {
        e: 0.0,
        g: [0.0; 2],
        h: [0.0; 3],
        gn: [0.0; 3],
    };
    for ((&x, &wp), &y) in pts.pos.iter().zip(pts.w).zip(pts.y) {
        let (ix, t) = taps(x + s, n);
        let (a, b, c) = cubic_weights(t);
        let m = dot4(&a, cycle, &ix);
        let d = dot4(&b, cycle, &ix);
        let dd = dot4(&c, cycle, &ix);
        let ww = wp * wp;
        let r = k * m - y;
        let (km, kd) = (k * m, k * d);
        l.e += ww * r * r;
        l.g[0] += ww * r * kd;
        l.g[1] += ww * r * km;
        l.gn[0] += ww * kd * kd;
        l.gn[1] += ww * kd * km;
        l.gn[2] += ww * km * km;
        l.h[0] += ww * (kd * kd + r * k * dd);
        l.h[1] += ww * (kd * km + r * kd);
        l.h[2] += ww * (km * km + r * km);
    }
    let z = (u - prior.mean_log) / prior.sd_log;
    let pp = 1.0 / (prior.sd_log * prior.sd_log);
    l.e += z * z;
    l.g[1] += z / prior.sd_log;
    l.h[2] += pp;
    l.gn[2] += pp;
    l
}

/// x solving [ss su; su uu]·x = b, when that matrix is positive definite.
fn solve2(h: [f64; 3], b: [f64; 2]) -> Option<[f64; 2]> {
    let det = h[0] * h[2] - h[1] * h[1];
    (h[0] > 0.0 && det > 0.0 && det.is_finite()).then(|| {
        [
            (h[2] * b[0] - h[1] * b[1]) / det,
            (h[0] * b[1] - h[1] * b[0]) / det,
        ]
    })
}

/// The (shift, log scale) that minimise E near the whole-step shift `s0`: started at the
/// scale that fits there (kept within 4 prior sd), then Newton steps on both (Gauss–Newton
/// where the Hessian is not positive definite), each limited to a step and 0.25 in u and
/// halved until E does not grow, to convergence. A function of the numbers only, continuous
/// in the cycle's values wherever the best whole-step shift stays in the same valley.
pub fn refine(cycle: &[f64], pts: Points<'_>, prior: &GainPrior, s0: usize) -> (f64, f64) {
    let nf = cycle.len() as f64;
    let mut s = s0 as f64;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for ((&x, &wp), &y) in pts.pos.iter().zip(pts.w).zip(pts.y) {
        let (ix, t) = taps(x + s, cycle.len());
        let m = dot4(&cubic_weights(t).0, cycle, &ix);
        sxy += wp * wp * m * y;
        sxx += wp * wp * m * m;
    }
    let lim = 4.0 * prior.sd_log;
    let mut u = if sxy > 0.0 && sxx > 0.0 {
        (sxy / sxx)
            .ln()
            .clamp(prior.mean_log - lim, prior.mean_log + lim)
    } else {
        prior.mean_log
    };
    let mut cur = local(cycle, pts, prior, s, u);
    for _ in 0..60 {
        let Some(step) = solve2(cur.h, cur.g).or_else(|| solve2(cur.gn, cur.g)) else {
            break;
        };
        let f = step[0].abs().max(step[1].abs() / 0.25).max(1.0);
        let mut step = [-step[0] / f, -step[1] / f];
        let mut moved = false;
        for _ in 0..30 {
            let next = local(cycle, pts, prior, s + step[0], u + step[1]);
            if next.e <= cur.e {
                s += step[0];
                u += step[1];
                cur = next;
                moved = true;
                break;
            }
            step = [0.5 * step[0], 0.5 * step[1]];
        }
        if !moved || (step[0].abs() < 1e-11 && step[1].abs() < 1e-13) {
            break;
        }
    }
    let s = s.rem_euclid(nf);
    (if s >= nf { 0.0 } else { s }, u)
}

/// The residuals (κ·m(x + s) − y)·w then (u − μ)/τ at the fitted (s, u), bit for bit those
/// of the plain evaluation, and their total derivatives along the `K` tangents:
/// dr/dθ = ∂r/∂θ + ∂r/∂s·ds/dθ + ∂r/∂u·du/dθ with (ds, du)/dθ = −H⁻¹·∂g/∂θ from the
/// stationarity g = ∇(E/2) = 0 (H the full Hessian, Gauss–Newton where it is not positive
/// definite).
#[allow(clippy::too_many_arguments)]
pub fn residuals_with_tangents<const K: usize>(
    cycle: &[f64],
    tangents: &[[f64; K]],
    pts: Points<'_>,
    prior: &GainPrior,
    (s, u): (f64, f64),
    r: &mut Vec<f64>,
    dr: &mut Vec<[f64; K]>,
) {
    let n = cycle.len();
    let k = u.exp();
    let m = pts.y.len();
    let (mut js, mut ju) = (Vec::with_capacity(m), Vec::with_capacity(m));
    let mut jt: Vec<[f64; K]> = Vec::with_capacity(m);
    let mut gt = [[0.0; K]; 2];
    for ((&x, &wp), &y) in pts.pos.iter().zip(pts.w).zip(pts.y) {
        let (ix, t) = taps(x + s, n);
        let (a, b, _) = cubic_weights(t);
        let mv = dot4(&a, cycle, &ix);
        let d = dot4(&b, cycle, &ix);
        let ww = wp * wp;
        let rr = k * mv - y;
        let mut row = [0.0; K];
        for (l, out) in row.iter_mut().enumerate() {
            let at = |q: usize| tangents[ix[q]][l];
            let tl = a[0] * at(0) + a[1] * at(1) + a[2] * at(2) + a[3] * at(3);
            let td = b[0] * at(0) + b[1] * at(1) + b[2] * at(2) + b[3] * at(3);
            gt[0][l] += ww * (k * tl * k * d + rr * k * td);
            gt[1][l] += ww * (k * tl * (2.0 * k * mv - y));
            *out = k * tl * wp;
        }
        r.push(rr * wp);
        js.push(k * d * wp);
        ju.push(k * mv * wp);
        jt.push(row);
    }
    let loc = local(cycle, pts, prior, s, u);
    let h = if solve2(loc.h, [0.0, 0.0]).is_some() {
        loc.h
    } else {
        loc.gn
    };
    let mut dz = [[0.0; K]; 2];
    for l in 0..K {
        if let Some(x) = solve2(h, [gt[0][l], gt[1][l]]) {
            dz[0][l] = -x[0];
            dz[1][l] = -x[1];
        }
    }
    for ((row, &a), &b) in jt.iter_mut().zip(&js).zip(&ju) {
        for (l, x) in row.iter_mut().enumerate() {
            *x += a * dz[0][l] + b * dz[1][l];
        }
    }
    dr.extend(jt);
    r.push((u - prior.mean_log) / prior.sd_log);
    dr.push(dz[1].map(|d| d / prior.sd_log));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_exact_gain_has_no_prior_and_the_angle_widens_it_at_second_order() {
        assert_eq!(GainPrior::from_stated(1.0, 0.0, 0.5, 0.0, 0.0, 0.0), None);
        let d = GainPrior::from_stated(1.0, 0.05, 0.5, 0.0, 0.0, 0.0).unwrap();
        assert!((d.sd_log - 0.1).abs() < 1e-12 && d.mean_log == 0.0);
        // θ ~ N(0, 10°): ln(1/cos θ) ≈ θ²/2 has mean s²/2 and sd s²/√2.
        let a = GainPrior::from_stated(1.0, 0.0, 0.5, 0.0, 0.0, 10.0).unwrap();
        let s = 10f64.to_radians();
        assert!(
            (a.mean_log + s * s / 2.0).abs() < 0.1 * s * s / 2.0,
            "{a:?}"
        );
        assert!(
            (a.sd_log - s * s / 2f64.sqrt()).abs() < 0.15 * s * s,
            "{a:?}"
        );
        // Stated 20° when it was 20° ± 10°: first-order now, sd ≈ tan 20°·s.
        let b = GainPrior::from_stated(1.0, 0.0, 0.5, 0.0, 20.0, 10.0).unwrap();
        assert!(
            (b.sd_log - 20f64.to_radians().tan() * s).abs() < 0.02,
            "{b:?}"
        );
    }

    #[test]
    fn the_scale_and_shift_of_a_scaled_shifted_cycle_are_found() {
        let n = 400;
        let cycle: Vec<f64> = (0..n)
            .map(|k| {
                let x = k as f64 / n as f64 * std::f64::consts::TAU;
                1.0 + x.sin() + 0.3 * (2.0 * x).cos()
            })
            .collect();
        // Data: 1.3 × the cycle at shift 37.4 steps, read at 80 positions.
        let pos: Vec<f64> = (0..80).map(|p| p as f64 * 5.0 + 0.25).collect();
        let y: Vec<f64> = pos
            .iter()
            .map(|&x| 1.3 * crate::fit::objective::cycle_at(&cycle, x + 37.4))
            .collect();
        let w = vec![10.0; 80];
        let samples: Vec<usize> = pos.iter().map(|x| x.floor() as usize).collect();
        let prior = GainPrior {
            mean_log: 0.0,
            sd_log: 10.0,
        };
        let s0 = best_shift_scaled(&cycle, &samples, &y);
        let pts = Points {
            pos: &pos,
            w: &w,
            y: &y,
        };
        let (s, u) = refine(&cycle, pts, &prior, s0);
        assert!((s - 37.4).abs() < 1e-6, "{s}");
        assert!((u.exp() - 1.3).abs() < 1e-4, "{}", u.exp());
    }
}
