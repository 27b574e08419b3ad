//! Synthetic patients that are not the reference fetus, for studies and tests.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::model::params::p;
use crate::{NUM_PARAMS, ParameterSet, methods::seeds};

/// A growth-restricted fetus, drawn from the stream of `seed`: every parameter of the
/// reference fetus moved by a log-normal factor of sd 0.05 (a few % off), then the placental
/// resistance R_PLAC raised by a factor drawn uniformly in [1.5, 2.0], the placental
/// compliance C_PLAC lowered by one in [0.7, 0.9], and brain sparing: the cerebral
/// resistances R_MCA and R_BR lowered by factors in [0.7, 0.85].
pub fn growth_restricted(seed: u64) -> ParameterSet {
    let mut rng = seeds::rng(seed, seeds::PATIENT);
    let mut ps = ParameterSet::reference();
    for i in 0..NUM_PARAMS {
        let z: f64 = StandardNormal.sample(&mut rng);
        ps.set(i, ps.get(i) * (0.05 * z).exp())
            .expect("a positive factor");
    }
    for (i, lo, hi) in [
        (p::R_PLAC, 1.5, 2.0),
        (p::C_PLAC, 0.7, 0.9),
        (p::R_MCA, 0.7, 0.85),
        (p::R_BR, 0.7, 0.85),
    ] {
        let f = rng.random_range(lo..hi);
        ps.set(i, ps.get(i) * f).expect("a positive factor");
    }
    ps
}

/// The patient of the scanner studies (docs/RECORDINGS.md): a growth-restricted fetus
/// ([`growth_restricted`] of `seed + 100`) whose heart works harder, as at a rate of
/// 150 bpm: the ventricles' systolic elastances E_sysL and E_sysR raised by factors drawn in
/// [1.1, 1.25] and the right ventricle's diastolic elastance E_diaR by one in [1.1, 1.3]. The
/// heart rate itself is not a parameter: the studies run this patient at 150 bpm.
pub fn scanner_patient(seed: u64) -> ParameterSet {
    let mut ps = growth_restricted(seed + 100);
    let mut rng = seeds::rng(seed, seeds::PATIENT + 1);
    for (i, lo, hi) in [
        (p::E_sysL, 1.1, 1.25),
        (p::E_sysR, 1.1, 1.25),
        (p::E_diaR, 1.1, 1.3),
    ] {
        let f = rng.random_range(lo..hi);
        ps.set(i, ps.get(i) * f).expect("a positive factor");
    }
    ps
}

/// A patient of the routine-exam study (docs/RESULTS.md, "A routine exam"), with its own
/// heart rate.
#[derive(Debug, Clone, PartialEq)]
pub struct ExamPatient {
    pub params: ParameterSet,
    /// The rate the patient's heart beats at, bpm.
    pub heart_rate: f64,
    /// How far the growth restriction has gone, in [0, 1].
    pub severity: f64,
}

/// The patient of the routine-exam study: a growth-restricted fetus ([`growth_restricted`] of
/// `seed + 200`) of a severity s drawn uniformly in [0, 1], which raises R_PLAC further by
/// the factor 1 + 0.6·s (1.5–3.2× the reference in all), lowers C_PLAC further by 1 − 0.3·s
/// and deepens the brain sparing, R_MCA and R_BR by 1 − 0.25·s; and a heart rate drawn
/// uniformly in [120, 160] bpm.
pub fn exam_patient(seed: u64) -> ExamPatient {
    let mut params = growth_restricted(seed + 200);
    let mut rng = seeds::rng(seed, seeds::PATIENT + 2);
    let severity: f64 = rng.random_range(0.0..1.0);
    for (i, f) in [
        (p::R_PLAC, 1.0 + 0.6 * severity),
        (p::C_PLAC, 1.0 - 0.3 * severity),
        (p::R_MCA, 1.0 - 0.25 * severity),
        (p::R_BR, 1.0 - 0.25 * severity),
    ] {
        params.set(i, params.get(i) * f).expect("a positive factor");
    }
    let heart_rate = rng.random_range(120.0..160.0);
    ExamPatient {
        params,
        heart_rate,
        severity,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patients_differ_from_the_reference_and_each_other_and_run() {
        let r = ParameterSet::reference();
        let a = growth_restricted(1);
        assert_eq!(a, growth_restricted(1));
        assert_ne!(a, growth_restricted(2));
        assert!(a.get(p::R_PLAC) > 1.3 * r.get(p::R_PLAC));
        assert!(a.get(p::R_BR) < 0.95 * r.get(p::R_BR));
        let off = (0..NUM_PARAMS)
            .filter(|&i| (a.get(i) / r.get(i) - 1.0).abs() > 0.005)
            .count();
        assert!(off > 60, "{off}");
        for s in 1..=4 {
            crate::model::simulate(&growth_restricted(s), &crate::SimConfig::default())
                .expect("a growth-restricted patient runs");
        }
    }

    #[test]
    fn exam_patients_have_their_own_heart_rates_and_run() {
        let a = exam_patient(1);
        assert_eq!(a, exam_patient(1));
        let b = exam_patient(2);
        assert_ne!(a.params, b.params);
        assert_ne!(a.heart_rate, b.heart_rate);
        for s in 1..=4 {
            let e = exam_patient(s);
            assert!((120.0..160.0).contains(&e.heart_rate));
            let cfg = crate::SimConfig {
                heart_rate: Some(e.heart_rate),
                ..crate::SimConfig::default()
            };
            crate::model::simulate(&e.params, &cfg).expect("an exam patient runs");
        }
    }
}
