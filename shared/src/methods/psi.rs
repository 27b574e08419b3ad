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
        Some(p.iter().map(|u| from_log(u, &self.lo, &self.hi)).collect())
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
pub fn ihs(n: usize, d: usize, candidates: usize, rng: &mut impl Rng) -> Vec<Vec<f64>> {
    // Free bins per dimension.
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
