//! The reference fetus must look like MODEL.md §5 says, and the integrators must behave.

use fetalfarm_shared::model::params::p;
use fetalfarm_shared::model::tracings::{SeriesStats, tr};
use fetalfarm_shared::model::{blood_volume, initial_state};
use fetalfarm_shared::*;

/// ml/s → ml/min per kg of a 3 kg fetus.
fn per_kg(q: f64) -> f64 {
    q * 60.0 / 3.0
}

fn mean(s: &[f64]) -> f64 {
    s.iter().sum::<f64>() / s.len() as f64
}

fn reference_run() -> Tracings {
    Simulator::new(SimConfig::default())
        .unwrap()
        .run(&ParameterSet::reference())
        .unwrap()
}

#[test]
fn recorded_cycle_has_59_tracings_of_one_cycle() {
    let t = reference_run();
    assert_eq!(t.samples, 1075);
    assert_eq!(t.first_step, 19 * 1075);
    assert!((t.time(0) - 19.0 * 0.43).abs() < 1e-12);
    for i in 0..NUM_TRACINGS {
        assert!(
            t.series(i).iter().all(|v| v.is_finite()),
            "{}",
            TRACING_NAMES[i]
        );
    }
}

#[test]
fn mean_pressures_match_the_reference_table() {
    let t = reference_run();
    let x0 = initial_state();
    let pressures = [
        tr::p_AA,
        tr::p_AO1,
        tr::p_AO2,
        tr::p_AO3,
        tr::p_AO4,
        tr::p_PA1,
        tr::p_PA2,
        tr::p_CA,
        tr::p_BR,
        tr::p_SVC,
        tr::p_UB,
        tr::p_HE,
        tr::p_INTE,
        tr::p_VRE,
        tr::p_IVC,
        tr::p_PLAC,
        tr::p_UV,
        tr::p_LEG,
    ];
    for i in pressures {
        let m = mean(t.series(i));
        let rel = (m - x0[i]).abs() / x0[i];
        assert!(
            rel <= 0.15,
            "{}: mean {m:.2} vs table {:.2}",
            TRACING_NAMES[i],
            x0[i]
        );
    }
    let lung = mean(t.series(tr::p_LUNG));
    assert!((7.5..=9.5).contains(&lung), "p_LUNG mean {lung}");
}

#[test]
fn flow_distribution_is_physiological() {
    let t = reference_run();
    let q = |i| mean(t.series(i));
    let cvo = q(tr::Q_LV) + q(tr::Q_RV);
    let cvo_kg = per_kg(cvo);
    assert!((450.0..=550.0).contains(&cvo_kg), "CVO {cvo_kg} ml/min/kg");
    let rv = q(tr::Q_RV) / cvo;
    assert!((0.52..=0.60).contains(&rv), "RV share {rv}");
    let umb = per_kg(q(tr::Q_AOM));
    assert!((80.0..=120.0).contains(&umb), "umbilical {umb} ml/min/kg");
    let dv = q(tr::Q_VDUC) / q(tr::Q_AOM);
    assert!((0.20..=0.40).contains(&dv), "DV share of umbilical {dv}");
    let fo = q(tr::Q_FO) / cvo;
    assert!((0.25..=0.40).contains(&fo), "FO share {fo}");
    let lungs = q(tr::Q_LUNG) / cvo;
    assert!((0.08..=0.25).contains(&lungs), "lung share {lungs}");
}

#[test]
fn pulsatility_indices_are_in_range() {
    let t = reference_run();
    for (i, lo, hi) in [
        (tr::Q_AOM, 0.7, 1.1),
        (tr::Q_MCA, 1.5, 2.2),
        (tr::Q_VDUC, 0.4, 0.8),
        (tr::Q_AODT, 1.4, 2.3),
    ] {
        let pi = pulsatility_index(t.series(i));
        assert!((lo..=hi).contains(&pi), "PI of {} = {pi}", TRACING_NAMES[i]);
    }
    let s = SeriesStats::of(&[1.0, 3.0, 2.0]);
    assert_eq!((s.mean, s.min, s.max), (2.0, 1.0, 3.0));
    assert_eq!(pulsatility_index(&[1.0, 3.0, 2.0]), 1.0);
}

#[test]
fn twentieth_cycle_is_periodic() {
    let cfg = SimConfig {
        record: Record::AllCycles,
        ..SimConfig::default()
    };
    let t = Simulator::new(cfg)
        .unwrap()
        .run(&ParameterSet::reference())
        .unwrap();
    assert_eq!(t.cycles(), 20);
    let n = t.samples_per_cycle;
    let mut worst: f64 = 0.0;
    for i in 0..NUM_TRACINGS {
        let s = t.series(i);
        let (c19, c20) = (&s[18 * n..19 * n], &s[19 * n..]);
        let scale = c20.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let diff = c19
            .iter()
            .zip(c20)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        worst = worst.max(diff / scale);
    }
    assert!(
        worst < 1e-3,
        "relative change from cycle 19 to 20: {worst:e}"
    );
    // The last-cycle recording is exactly the tail of the full one.
    let last = reference_run();
    for i in 0..NUM_TRACINGS {
        assert_eq!(last.series(i), t.last_cycle(i));
    }
}

#[test]
fn blood_volume_is_conserved() {
    let ps = ParameterSet::reference();
    let t = reference_run();
    let v0 = blood_volume(&ps, &initial_state());
    let v1 = blood_volume(&ps, &t.final_state);
    let rel = (v1 - v0).abs() / v0;
    assert!(rel < 1e-9, "volume {v0} -> {v1} (rel {rel:e})");
    // And at every sample of the recorded cycle.
    for k in 0..t.samples {
        let x: [f64; 29] = std::array::from_fn(|i| t.series(i)[k]);
        assert!((blood_volume(&ps, &x) - v0).abs() / v0 < 1e-9);
    }
}

#[test]
fn a_stiff_parameter_set_diverges_with_a_typed_outcome() {
    let mut ps = ParameterSet::reference();
    // A tiny aortic compliance makes the explicit step unstable.
    ps.set(p::C_AA, 1e-5).unwrap();
    let sim = Simulator::new(SimConfig::default()).unwrap();
    let d = sim.run(&ps).unwrap_err();
    assert!(d.step < sim.total_steps(), "{d}");
    assert!(!d.value.is_finite() || d.value.abs() > 1e3, "{d}");
    // Batched runs give the same outcome per lane, whatever their neighbours do.
    let batch = sim.run_batch(&[ParameterSet::reference(), ps, ParameterSet::reference()]);
    assert_eq!(batch[1].as_ref().unwrap_err(), &d);
    assert_eq!(batch[0].as_ref().unwrap(), &reference_run());
    assert_eq!(batch[2].as_ref().unwrap(), &reference_run());
}

#[test]
fn heun_agrees_with_euler_at_a_smaller_step() {
    let ps = ParameterSet::reference();
    let heun = Simulator::new(SimConfig {
        integrator: Integrator::Heun,
        ..SimConfig::default()
    })
    .unwrap()
    .run(&ps)
    .unwrap();
    let fine = Simulator::new(SimConfig {
        dt: 4e-5,
        ..SimConfig::default()
    })
    .unwrap()
    .run(&ps)
    .unwrap();
    let coarse = reference_run();
    for i in [
        tr::p_AA,
        tr::p_PA1,
        tr::p_UV,
        tr::p_IVC,
        tr::Q_AOM,
        tr::Q_LV,
        tr::Q_RV,
    ] {
        let (h, f, e) = (
            mean(heun.series(i)),
            mean(fine.series(i)),
            mean(coarse.series(i)),
        );
        let scale = f.abs().max(1.0);
        assert!(
            (h - f).abs() / scale < 5e-3,
            "{}: Heun {h}, fine Euler {f}",
            TRACING_NAMES[i]
        );
        // Heun at Δt is at least as close to the fine solution as Euler at Δt, up to noise.
        assert!(
            (h - f).abs() <= (e - f).abs() + 1e-3 * scale,
            "{}",
            TRACING_NAMES[i]
        );
    }
}

#[test]
fn bad_configurations_are_rejected() {
    for dt in [0.0, -1e-4, f64::NAN, 3e-4 + 1e-9] {
        let cfg = SimConfig {
            dt,
            ..SimConfig::default()
        };
        assert!(Simulator::new(cfg).is_err(), "dt {dt}");
    }
    let cfg = SimConfig {
        cycles: 0,
        ..SimConfig::default()
    };
    assert!(Simulator::new(cfg).is_err());
}
