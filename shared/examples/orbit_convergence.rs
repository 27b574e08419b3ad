//! The convergence study of the periodic solver (docs/MODEL.md, "Solvers"): each integrator
//! and step on the periodic orbit against a reference 16 times finer than the finest step
//! studied (RK4 at 0.43/34 400 s, which every step studied divides), on the reference fetus
//! and two growth-restricted ones; the maximum error of the 59 tracings (and of case B's
//! 15) in % of each tracing's range, the cycles to the orbit and the time per run.
//!
//! ```sh
//! cargo run --release -p fetalfarm-shared --example orbit_convergence [-- -v]
//! # -v: the five worst tracings of each patient; ONLY=rk41720 runs one scheme.
//! ```

use std::time::Instant;

use fetalfarm_shared::fit::observation::SET_B;
use fetalfarm_shared::fit::patients::growth_restricted;
use fetalfarm_shared::model::DEFAULT_ORBIT_MAX_CYCLES;
use fetalfarm_shared::model::tracings::NUM_TRACINGS;
use fetalfarm_shared::{Integrator, ParameterSet, Periodic, SimConfig, Simulator, Tracings};

/// Steps per cycle of the reference: a multiple of every `n` below, 16 times the finest.
const N_REF: usize = 34_400;

fn config(integrator: Integrator, n: usize, tolerance: f64) -> SimConfig {
    SimConfig {
        dt: 0.43 / n as f64,
        integrator,
        ..SimConfig::periodic(Periodic {
            tolerance,
            max_cycles: DEFAULT_ORBIT_MAX_CYCLES,
        })
    }
}

/// Max |a − ref| over the samples of `a`, in % of the reference's range, per tracing.
fn errors(a: &Tracings, reference: &Tracings) -> Vec<f64> {
    let every = reference.samples / a.samples;
    (0..NUM_TRACINGS)
        .map(|i| {
            let r = reference.series(i);
            let (lo, hi) = r
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
                    (l.min(v), h.max(v))
                });
            let range = (hi - lo).max(1e-12);
            a.series(i)
                .iter()
                .enumerate()
                .map(|(k, &v)| (v - r[k * every]).abs())
                .fold(0.0, f64::max)
                / range
                * 100.0
        })
        .collect()
}

/// The five worst tracings of `e`.
fn print_worst(label: &str, e: &[f64]) {
    let mut order: Vec<usize> = (0..e.len()).collect();
    order.sort_by(|&a, &b| e[b].total_cmp(&e[a]));
    let top: Vec<String> = order[..5]
        .iter()
        .map(|&i| format!("{} {:.3}", fetalfarm_shared::TRACING_NAMES[i], e[i]))
        .collect();
    println!("  {label}: {}", top.join(", "));
}

fn main() {
    let patients: Vec<(String, ParameterSet)> = vec![
        ("reference".into(), ParameterSet::reference()),
        ("growth_restricted(3)".into(), growth_restricted(3)),
        ("growth_restricted(11)".into(), growth_restricted(11)),
    ];
    let only: Option<String> = std::env::var("ONLY").ok();
    let schemes: Vec<(Integrator, usize)> = vec![
        (Integrator::Euler, 1075),
        (Integrator::Euler, 4300),
        (Integrator::Heun, 430),
        (Integrator::Heun, 860),
        (Integrator::Heun, 1075),
        (Integrator::Heun, 2150),
        (Integrator::Rk4, 430),
        (Integrator::Rk4, 860),
        (Integrator::Rk4, 1075),
        (Integrator::Rk4, 1720),
    ];
    let references: Vec<Tracings> = patients
        .iter()
        .map(|(_, p)| {
            Simulator::new(config(Integrator::Rk4, N_REF, 1e-10))
                .unwrap()
                .run(p)
                .expect("the reference orbit")
        })
        .collect();
    // The paper's scheme against the same reference.
    let paper = Simulator::new(SimConfig::default()).unwrap();
    let verbose = std::env::args().any(|a| a == "-v");
    let mut worst = (0.0f64, 0.0f64);
    for ((name, p), r) in patients.iter().zip(&references) {
        let e = errors(&paper.run(p).unwrap(), r);
        if verbose {
            print_worst(&format!("paper, {name}"), &e);
        }
        worst.0 = worst.0.max(e.iter().cloned().fold(0.0, f64::max));
        worst.1 = worst.1.max(SET_B.iter().map(|&i| e[i]).fold(0.0, f64::max));
    }
    println!(
        "paper (Euler 1075 steps, 20 cycles): max error {:.3}% (case B {:.3}%)",
        worst.0, worst.1
    );
    println!(
        "| scheme | steps per cycle | dt, s | max error, % of range (59) | case B (15) | worst tracing | cycles to orbit | ms per run |"
    );
    println!("|---|---:|---:|---:|---:|---|---:|---:|");
    for &(integrator, n) in &schemes {
        if only
            .as_ref()
            .is_some_and(|o| *o != format!("{}{n}", integrator.name()))
        {
            continue;
        }
        let sim = Simulator::new(config(integrator, n, 1e-6)).unwrap();
        let mut all = 0.0f64;
        let mut b = 0.0f64;
        let mut which = "";
        let mut cycles = Vec::new();
        let mut ms = 0.0;
        for ((_, p), r) in patients.iter().zip(&references) {
            let reps = 5;
            let start = Instant::now();
            let mut t = None;
            for _ in 0..reps {
                t = Some(sim.run(p));
            }
            let t = match t.unwrap() {
                Ok(t) => Some(t),
                Err(d) => {
                    println!("| {} | {n} | {} |", integrator.name(), d);
                    None
                }
            };
            let Some(t) = t else { continue };
            ms += start.elapsed().as_secs_f64() * 1e3 / reps as f64 / patients.len() as f64;
            cycles.push(t.cycles_to_orbit.unwrap());
            let e = errors(&t, r);
            if verbose {
                print_worst(&format!("{} {n}", integrator.name()), &e);
            }
            for (i, &v) in e.iter().enumerate() {
                if v > all {
                    all = v;
                    which = fetalfarm_shared::TRACING_NAMES[i];
                }
            }
            b = b.max(SET_B.iter().map(|&i| e[i]).fold(0.0, f64::max));
        }
        println!(
            "| {} | {n} | {:.3e} | {all:.3} | {b:.3} | {which} | {} | {ms:.2} |",
            integrator.name(),
            0.43 / n as f64,
            cycles
                .iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
}
