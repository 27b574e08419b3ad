//! Initial guesses (the paper's §2.3) and how far their tracings are from the target's
//! (the paper's Table 1).

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::{NUM_PARAMS, ParameterSet, TRACING_NAMES, Tracings, methods::seeds, pulsatility_index};

/// Smallest and largest relative perturbation of a guess.
pub const GUESS_RANGE: (f64, f64) = (0.30, 0.40);

/// Guess `g`: every free parameter of `centre` moved by a relative amount drawn uniformly
/// in [30%, 40%], with a random sign, from the stream of (seed, g). The draws are made for
/// all 72 parameters whichever are free, so a parameter's move does not depend on the others.
pub fn initial_guess(centre: &ParameterSet, seed: u64, g: u32, free: &[usize]) -> ParameterSet {
    let mut rng = seeds::rng(seed, seeds::GUESS + g as u64);
    let mut ps = *centre;
    for i in 0..NUM_PARAMS {
        let size = rng.random_range(GUESS_RANGE.0..GUESS_RANGE.1);
        let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        if !free.contains(&i) {
            continue;
        }
        ps.set(i, centre.get(i) * (1.0 + sign * size))
            .expect("a 30-40% change keeps a positive value positive");
    }
    ps
}

/// Table 1 row: the % change of a site's PI over the guesses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PiSpread {
    pub site: String,
    /// Mean over the guesses of 100·|PI_guess − PI_target|/PI_target.
    pub mean: f64,
    /// Standard deviation of the same (n − 1).
    pub sd: f64,
    /// 100·sd/mean.
    pub cv: f64,
}

/// Table 1 for tracings `sites`, from the target run and the runs of the guesses (diverged
/// guesses are left out).
pub fn pi_spread(target: &Tracings, guesses: &[Tracings], sites: &[usize]) -> Vec<PiSpread> {
    sites
        .iter()
        .map(|&i| {
            let p0 = pulsatility_index(target.last_cycle(i));
            let changes: Vec<f64> = guesses
                .iter()
                .map(|t| 100.0 * ((pulsatility_index(t.last_cycle(i)) - p0) / p0).abs())
                .collect();
            let (mean, sd) = mean_sd(&changes);
            PiSpread {
                site: TRACING_NAMES[i].to_string(),
                mean,
                sd,
                cv: 100.0 * sd / mean,
            }
        })
        .collect()
}

/// Mean and sample standard deviation (0 for fewer than two values).
pub fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, 0.0);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guesses_are_30_to_40_percent_off_and_reproducible() {
        let c = ParameterSet::reference();
        let all: Vec<usize> = (0..NUM_PARAMS).collect();
        let a = initial_guess(&c, 7, 3, &all);
        assert_eq!(a, initial_guess(&c, 7, 3, &all));
        assert_ne!(a, initial_guess(&c, 7, 4, &all));
        assert_ne!(a, initial_guess(&c, 8, 3, &all));
        // A subset moves exactly as in the full guess; the rest stays.
        let some = initial_guess(&c, 7, 3, &[2, 40]);
        for i in 0..NUM_PARAMS {
            let want = if i == 2 || i == 40 {
                a.get(i)
            } else {
                c.get(i)
            };
            assert_eq!(some.get(i), want);
        }
        let mut signs = 0;
        for i in 0..NUM_PARAMS {
            let r = a.get(i) / c.get(i) - 1.0;
            assert!((0.30..0.40).contains(&r.abs()), "{r}");
            signs += (r > 0.0) as usize;
        }
        assert!((20..52).contains(&signs), "{signs} of 72 up");
    }
}
