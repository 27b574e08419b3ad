//! Parameter Space Investigation (the paper's §2.4.1) as an ask/tell state machine.
//!
//! Works in log-parameters: a box of half-width `w` around the current best point, clipped
//! to the global bounds, is sampled by improved distributed hypercube sampling (IHS); the
//! block's best point, if better, becomes the new centre; the box shrinks; the search stops
//! at a minimum width or when the evaluation budget is spent. `ask` gives the next block,
//! `tell` takes its objective values: no threads, no I/O, so the same code runs locally, in
//! tests and on the farm, and its state can be stored and resumed.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::fit::bounds::{Bounds, from_log, to_log};
use crate::{ParameterSet, methods::seeds};

/// Settings of a PSI search.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PsiConfig {
    /// Points per block.
    pub block: usize,
    /// Forward runs at most (the start point included).
    pub budget: usize,
    /// Initial half-width of the box, in natural-log units (0.5: a factor e^±0.5).
    pub initial_width: f64,
    /// Width factor after a block that improved the best point.
    pub shrink_success: f64,
    /// Width factor after a block that did not.
    pub shrink_failure: f64,
    /// The search stops below this half-width.
    pub min_width: f64,
    /// IHS candidates per point (the duplication factor).
    pub candidates: usize,
}

impl Default for PsiConfig {
    fn default() -> Self {
        Self {
            block: 200,
            budget: 4001,
            initial_width: 0.5,
            shrink_success: 0.9,
            shrink_failure: 0.7,
            min_width: 1e-3,
            candidates: 5,
        }
    }
}

impl PsiConfig {
    /// The first field that makes no sense, and why.
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        let bad = |f: &'static str, m: &str| Err((f, m.to_string()));
        if self.block < 2 {
            return bad("psi.block", "must be at least 2");
        }
        if self.budget < self.block + 1 {
            return bad(
                "psi.budget",
                "must allow at least one block after the start point",
            );
        }
        if !(self.initial_width > 0.0 && self.initial_width.is_finite()) {
            return bad("psi.initial_width", "must be positive");
        }
        for (f, v) in [
            ("psi.shrink_success", self.shrink_success),
            ("psi.shrink_failure", self.shrink_failure),
        ] {
            if !(v > 0.0 && v <= 1.0) {
                return bad(f, "must be in (0, 1]");
            }
        }
        if self.shrink_failure == 1.0 && self.shrink_success == 1.0 {
            return bad("psi.shrink_failure", "the box must shrink at some point");
        }
        if !(self.min_width > 0.0 && self.min_width < self.initial_width) {
            return bad("psi.min_width", "must be positive and below initial_width");
        }
        if self.candidates == 0 {
            return bad("psi.candidates", "must be at least 1");
        }
        Ok(())
    }
}

/// The state of one PSI search (serialisable: it can be stored and resumed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Psi {
    config: PsiConfig,
    seed: u64,
    guess: u32,
    lo: Vec<f64>,
    hi: Vec<f64>,
    free: Vec<usize>,
    centre: Vec<f64>,
    best_value: f64,
    width: f64,
    iteration: u32,
    evaluations: usize,
    /// The block asked and not yet told.
    pending: Option<Vec<Vec<f64>>>,
    /// Best objective after each block.
    pub trace: Vec<f64>,
}

impl Psi {
    /// A search from `start` (which the first block evaluates alone).
    pub fn new(
        config: PsiConfig,
        start: &ParameterSet,
        bounds: &Bounds,
        seed: u64,
        guess: u32,
    ) -> Self {
        Self {
            config,
            seed,
            guess,
            lo: bounds.log_lo(),
            hi: bounds.log_hi(),
            free: bounds.free.clone(),
            centre: to_log(start),
            best_value: f64::INFINITY,
            width: config.initial_width,
            iteration: 0,
            evaluations: 0,
            pending: None,
            trace: Vec::new(),
        }
    }

    /// The next block to evaluate, or `None` when the search is over. Asking again before
    /// telling gives the same block.
    pub fn ask(&mut self) -> Option<Vec<ParameterSet>> {
        if self.pending.is_none() {
            if self.is_done() {
                return None;
            }
            let block = if self.evaluations == 0 {
                vec![self.centre.clone()]
            } else {
                let n = self.config.block.min(self.config.budget - self.evaluations);
                self.sample(n)
            };
            self.pending = Some(block);
        }
        let p = self.pending.as_ref().expect("set above");
        // The coordinates that are the centre's (every one not free) have the centre's
        // exponential: taken once, not once per point. The same values as `from_log`'s.
        let at_centre = from_log(&self.centre, &self.lo, &self.hi);
        Some(
            p.iter()
                .map(|u| {
                    let mut v = *at_centre.values();
                    for (i, x) in v.iter_mut().enumerate() {
                        if u[i].to_bits() != self.centre[i].to_bits() {
                            *x = u[i].clamp(self.lo[i], self.hi[i]).exp();
                        }
                    }
                    ParameterSet::from_values(v).expect("exp of a finite number is positive")
                })
                .collect(),
        )
    }

    /// The objective values of the block last asked (+∞ for diverged runs).
    pub fn tell(&mut self, values: &[f64]) {
        let block = self.pending.take().expect("tell follows ask");
        assert_eq!(
            values.len(),
            block.len(),
            "one value per point of the block"
        );
        self.evaluations += block.len();
        let first = self.iteration == 0 && self.best_value.is_infinite() && block.len() == 1;
        // The lowest value; ties go to the earliest point, so the pick is deterministic.
        let mut best: Option<(usize, f64)> = None;
        for (k, &v) in values.iter().enumerate() {
            if !v.is_nan() && best.is_none_or(|(_, b)| v < b) {
                best = Some((k, v));
            }
        }
        let improved = match best {
            Some((k, v)) if v < self.best_value => {
                self.centre = block[k]
                    .iter()
                    .zip(self.lo.iter().zip(&self.hi))
                    .map(|(u, (l, h))| u.clamp(*l, *h))
                    .collect();
                self.best_value = v;
                true
            }
            _ => false,
        };
        if !first {
            self.width *= if improved {
                self.config.shrink_success
            } else {
                self.config.shrink_failure
            };
            self.iteration += 1;
        }
        self.trace.push(self.best_value);
    }

    pub fn is_done(&self) -> bool {
        self.pending.is_none()
            && self.evaluations > 0
            && (self.width < self.config.min_width || self.evaluations >= self.config.budget)
    }

    /// The best point so far and its objective.
    pub fn best(&self) -> (ParameterSet, f64) {
        (from_log(&self.centre, &self.lo, &self.hi), self.best_value)
    }

    pub fn evaluations(&self) -> usize {
        self.evaluations
    }
    pub fn iteration(&self) -> u32 {
        self.iteration
    }
    pub fn width(&self) -> f64 {
        self.width
    }
    /// Fraction of the budget used, for progress bars.
    pub fn progress(&self) -> f64 {
        if self.is_done() {
            return 1.0;
        }
        let by_budget = self.evaluations as f64 / self.config.budget as f64;
        let by_width = (self.config.initial_width / self.width).ln()
            / (self.config.initial_width / self.config.min_width).ln();
        by_budget.max(by_width).clamp(0.0, 1.0)
    }

    /// `n` points of the current box by IHS, from the stream of (seed, guess, iteration).
    fn sample(&self, n: usize) -> Vec<Vec<f64>> {
        let mut rng = seeds::rng(
            self.seed,
            seeds::PSI + ((self.guess as u64) << 20) + self.iteration as u64,
        );
        let (lo, hi): (Vec<f64>, Vec<f64>) = self
            .free
            .iter()
            .map(|&i| {
                let l = (self.centre[i] - self.width).max(self.lo[i]);
                let h = (self.centre[i] + self.width).min(self.hi[i]);
                (l, h.max(l))
            })
            .unzip();
        ihs(n, self.free.len(), self.config.candidates, &mut rng)
            .into_iter()
            .map(|x| {
                let mut u = self.centre.clone();
                for (j, &i) in self.free.iter().enumerate() {
                    u[i] = lo[j] + x[j] * (hi[j] - lo[j]);
                }
                u
            })
            .collect()
    }
}

/// Improved distributed hypercube sampling (Beachkofski & Grandhi 2002): a Latin hypercube
/// of `n` points in [0, 1]^d, built point by point; each point is the one of `candidates`
/// random Latin candidates whose distance to its nearest chosen point is closest to the
/// ideal spacing n / n^(1/d).
///
/// Points are bins until the end, so distances between them are whole numbers: their
/// squares are summed in integers (exact, as the sums of squares in floating point were,
/// so the points are the same bit for bit), a dimension at a time over all chosen points
/// (a loop the compiler vectorises), and no candidate allocates.
pub fn ihs(n: usize, d: usize, candidates: usize, rng: &mut impl Rng) -> Vec<Vec<f64>> {
    if d == 0 {
        return vec![Vec::new(); n];
    }
    let n32 = u32::try_from(n).expect("a block of fewer than 2³² points");
    // Free bins per dimension.
    let mut free: Vec<Vec<u32>> = (0..d).map(|_| (0..n32).collect()).collect();
    // The chosen points' bins, a column per dimension.
    let mut columns: Vec<Vec<u32>> = (0..d).map(|_| Vec::with_capacity(n)).collect();
    let ideal = n as f64 / (n as f64).powf(1.0 / d as f64);
    let mut cand = vec![0usize; d];
    let mut point = vec![0u32; d];
    let mut best = vec![0usize; d];
    let mut squares: Vec<u64> = Vec::with_capacity(n);
    for k in 0..n {
        let remaining = n - k;
        let mut best_score: Option<f64> = None;
        let tries = if k == 0 || remaining == 1 {
            1
        } else {
            candidates
        };
        for _ in 0..tries {
            for (j, c) in cand.iter_mut().enumerate() {
                *c = rng.random_range(0..remaining);
                point[j] = free[j][*c];
            }
            let nearest = nearest_squared(&columns, &point, &mut squares)
                .map_or(f64::INFINITY, |s| (s as f64).sqrt());
            let score = (nearest - ideal).abs();
            if best_score.is_none_or(|s| score < s) {
                best_score = Some(score);
                best.copy_from_slice(&cand);
            }
        }
        for (j, &c) in best.iter().enumerate() {
            columns[j].push(free[j].swap_remove(c));
        }
    }
    (0..n)
        .map(|k| {
            columns
                .iter()
                .map(|col| (col[k] as f64 + rng.random::<f64>()) / n as f64)
                .collect()
        })
        .collect()
}

/// The least squared distance from `point` to the chosen points (`columns[j]`: their bins
/// in dimension j), or `None` if there are none; `squares` is room for the sums.
fn nearest_squared(columns: &[Vec<u32>], point: &[u32], squares: &mut Vec<u64>) -> Option<u64> {
    squares.clear();
    squares.resize(columns[0].len(), 0);
    for (col, &p) in columns.iter().zip(point) {
        for (s, &a) in squares.iter_mut().zip(col) {
            let d = u64::from(a.abs_diff(p));
            *s += d * d;
        }
    }
    squares.iter().copied().min()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ihs_is_a_latin_hypercube() {
        let mut rng = seeds::rng(1, 2);
        let pts = ihs(50, 7, 5, &mut rng);
        assert_eq!(pts.len(), 50);
        for j in 0..7 {
            let mut bins: Vec<usize> = pts.iter().map(|p| (p[j] * 50.0) as usize).collect();
            bins.sort();
            assert_eq!(bins, (0..50).collect::<Vec<_>>(), "dimension {j}");
        }
    }

    /// IHS as it was first written, with its distances summed in floating point: the
    /// reference the integer sums must match bit for bit.
    fn ihs_in_floating_point(
        n: usize,
        d: usize,
        candidates: usize,
        rng: &mut impl Rng,
    ) -> Vec<Vec<f64>> {
        let mut free: Vec<Vec<usize>> = (0..d).map(|_| (0..n).collect()).collect();
        let mut bins: Vec<Vec<usize>> = Vec::with_capacity(n);
        let ideal = n as f64 / (n as f64).powf(1.0 / d as f64);
        for k in 0..n {
            let remaining = n - k;
            let mut best: Option<(Vec<usize>, f64)> = None;
            let tries = if k == 0 || remaining == 1 {
                1
            } else {
                candidates
            };
            for _ in 0..tries {
                let cand: Vec<usize> = (0..d).map(|_| rng.random_range(0..remaining)).collect();
                let point: Vec<usize> = cand.iter().enumerate().map(|(j, &c)| free[j][c]).collect();
                let nearest = bins
                    .iter()
                    .map(|b| {
                        b.iter()
                            .zip(&point)
                            .map(|(&a, &p)| (a as f64 - p as f64).powi(2))
                            .sum::<f64>()
                    })
                    .fold(f64::INFINITY, f64::min)
                    .sqrt();
                let score = (nearest - ideal).abs();
                if best.as_ref().is_none_or(|(_, s)| score < *s) {
                    best = Some((cand, score));
                }
            }
            let (cand, _) = best.expect("at least one candidate");
            let point: Vec<usize> = cand
                .iter()
                .enumerate()
                .map(|(j, &c)| free[j].swap_remove(c))
                .collect();
            bins.push(point);
        }
        bins.into_iter()
            .map(|b| {
                b.into_iter()
                    .map(|bin| (bin as f64 + rng.random::<f64>()) / n as f64)
                    .collect()
            })
            .collect()
    }

    #[test]
    fn ihs_in_integers_gives_the_floating_point_points_bit_for_bit() {
        let bits = |pts: &[Vec<f64>]| -> Vec<Vec<u64>> {
            pts.iter()
                .map(|p| p.iter().map(|v| v.to_bits()).collect())
                .collect()
        };
        for (seed, n, d, candidates) in [
            (1, 1, 1, 5),
            (2, 2, 3, 5),
            (3, 7, 1, 5),
            (4, 50, 4, 5),
            (5, 50, 7, 1),
            (6, 200, 4, 5),
            (7, 200, 12, 10),
            (8, 333, 72, 5),
            (9, 1000, 4, 5),
            (10, 2000, 3, 50),
        ] {
            let mut a = seeds::rng(seed, 17);
            let mut b = seeds::rng(seed, 17);
            let fast = ihs(n, d, candidates, &mut a);
            let reference = ihs_in_floating_point(n, d, candidates, &mut b);
            assert_eq!(fast.len(), n);
            assert!(fast.iter().all(|p| p.len() == d));
            assert_eq!(bits(&fast), bits(&reference), "seed {seed}, n {n}, d {d}");
            // Both drew the same numbers: the streams are at the same place after.
            assert_eq!(a.random::<u64>(), b.random::<u64>(), "seed {seed}");
        }
    }

    #[test]
    fn a_block_asked_is_its_points_exp_bit_for_bit() {
        let reference = ParameterSet::reference();
        let mut bounds = Bounds::around(&reference, 10.0);
        bounds.free = vec![0, 5, 17, 40];
        let cfg = PsiConfig {
            block: 30,
            ..PsiConfig::default()
        };
        let mut psi = Psi::new(cfg, &reference, &bounds, 4, 2);
        for round in 0..3 {
            let block = psi.ask().unwrap();
            let pending = psi.pending.clone().unwrap();
            assert_eq!(block.len(), pending.len());
            for (ps, u) in block.iter().zip(&pending) {
                let want = from_log(u, &psi.lo, &psi.hi);
                let bits = |p: &ParameterSet| p.values().map(f64::to_bits);
                assert_eq!(bits(ps), bits(&want), "round {round}");
            }
            // The second block moves the centre (a lower value), the third does not.
            let values: Vec<f64> = (0..block.len())
                .map(|k| 10.0 - (round * k) as f64 * 0.1)
                .collect();
            psi.tell(&values);
        }
    }

    #[test]
    fn psi_finds_the_minimum_of_a_bowl() {
        // f = Σ (ln p_i − ln q_i)² over the first two parameters, q = 1.3·reference.
        let reference = ParameterSet::reference();
        let bounds = Bounds::around(&reference, 10.0);
        let target: Vec<f64> = to_log(&reference).iter().map(|u| u + 1.3f64.ln()).collect();
        let cfg = PsiConfig {
            block: 50,
            budget: 5001,
            ..PsiConfig::default()
        };
        let mut psi = Psi::new(cfg, &reference, &bounds, 3, 0);
        while let Some(block) = psi.ask() {
            let values: Vec<f64> = block
                .iter()
                .map(|ps| {
                    let u = to_log(ps);
                    (0..2).map(|i| (u[i] - target[i]).powi(2)).sum()
                })
                .collect();
            psi.tell(&values);
        }
        let (best, v) = psi.best();
        assert!(v < 1e-4, "{v}");
        for i in 0..2 {
            let rel = best.get(i) / (1.3 * reference.get(i)) - 1.0;
            assert!(rel.abs() < 0.01, "parameter {i}: {rel}");
        }
        assert!(psi.evaluations() <= 5001);
        assert!(psi.trace.windows(2).all(|w| w[1] <= w[0]));
    }
}
