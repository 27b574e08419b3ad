//! Noise-free case-B fits of patients whose tracings are their periodic orbit at a fine step
//! (docs/MODEL.md, "Fitting the fetus in steady state"): the truth is RK4 at 4 × the
//! periodic solver's steps per cycle (3 440), converged to 10⁻¹⁰, written as a targets CSV
//! of all its samples (the tool resamples it onto its own grid) and fitted with the job's
//! defaults. Printed: each guess's key-12 mean |error| and time.
//!
//! ```sh
//! # Patients: `gr:K` is fit::patients::growth_restricted(K); `rnd:K` every parameter of
//! # the reference moved by a factor e^u, u uniform in ±ln 1.3, from the stream of K.
//! cargo run --release -p fetalfarm-shared --example steady_truth -- [GUESSES] PATIENT…
//! # the side-by-side cost: the same fits with `--solver paper`
//! cargo run --release -p fetalfarm-shared --example steady_truth -- --solver paper 3 gr:7
//! # other settings of the job: --dt S, --lm-iterations N
//! ```

use std::time::Instant;

use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::fit::patients::growth_restricted;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::seeds;
use fetalfarm_shared::methods::study::run_study;
use fetalfarm_shared::model::params::KEY_PARAMS;
use fetalfarm_shared::model::{PERIODIC_DT, PERIODIC_INTEGRATOR};
use fetalfarm_shared::{
    NUM_PARAMS, NUM_TRACINGS, ParameterSet, Periodic, SimConfig, Simulator, TRACING_NAMES, Tracings,
};
use rand::Rng;

/// The truth's refinement of the periodic solver's step.
const REFINE: usize = 4;

/// The patient named `spec` (`gr:K` or `rnd:K`).
fn patient(spec: &str) -> ParameterSet {
    let (kind, k) = spec.split_once(':').expect("a patient is gr:K or rnd:K");
    let k: u64 = k.parse().expect("a patient's K is a number");
    match kind {
        "gr" => growth_restricted(k),
        "rnd" => {
            let mut rng = seeds::rng(k, seeds::PATIENT + 7);
            let mut ps = ParameterSet::reference();
            for i in 0..NUM_PARAMS {
                let u: f64 = rng.random_range(-1.0..1.0);
                ps.set(i, ps.get(i) * (u * 1.3f64.ln()).exp()).unwrap();
            }
            ps
        }
        other => panic!("unknown patient kind `{other}` (gr or rnd)"),
    }
}

/// The truth's periodic orbit at the fine step, and as a targets CSV of its recorded cycle.
fn fine_targets(ps: &ParameterSet) -> (Tracings, String) {
    let config = SimConfig {
        dt: PERIODIC_DT / REFINE as f64,
        integrator: PERIODIC_INTEGRATOR,
        ..SimConfig::periodic(Periodic {
            tolerance: 1e-10,
            max_cycles: 2000,
        })
    };
    let t = Simulator::new(config).unwrap().run(ps).unwrap();
    let mut csv = String::from("t");
    for name in TRACING_NAMES {
        csv.push(',');
        csv.push_str(name);
    }
    csv.push('\n');
    for k in 0..t.samples_per_cycle {
        csv.push_str(&format!("{:?}", k as f64 * config.dt));
        for i in 0..NUM_TRACINGS {
            csv.push_str(&format!(",{:?}", t.last_cycle(i)[k]));
        }
        csv.push('\n');
    }
    (t, csv)
}

/// The largest difference of any of the 59 tracings between `coarse` and the fine truth at
/// the coarse samples, in % of the tracing's range over the fine cycle, and its tracing.
fn step_error(coarse: &Tracings, fine: &Tracings) -> (f64, &'static str) {
    let refine = fine.samples_per_cycle / coarse.samples_per_cycle;
    let mut worst = (0.0, TRACING_NAMES[0]);
    for (i, name) in TRACING_NAMES.iter().enumerate() {
        let f = fine.last_cycle(i);
        let (lo, hi) = f
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
                (l.min(v), h.max(v))
            });
        let range = (hi - lo).max(1e-12 * hi.abs().max(lo.abs()));
        for (k, c) in coarse.last_cycle(i).iter().enumerate() {
            let e = 100.0 * (c - f[k * refine]).abs() / range;
            if e > worst.0 {
                worst = (e, name);
            }
        }
    }
    worst
}

fn truth_toml(ps: &ParameterSet) -> String {
    let mut s = String::from("[parameters]\n");
    for (k, v) in ps.to_map() {
        s.push_str(&format!("{k} = {v:?}\n"));
    }
    s
}

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut option = |flag: &str| {
        let i = args.iter().position(|a| a == flag)?;
        let v = args[i + 1].clone();
        args.drain(i..i + 2);
        Some(v)
    };
    let solver = option("--solver");
    let dt: Option<f64> = option("--dt").map(|v| v.parse().expect("--dt is a number"));
    let lm_iterations: Option<usize> =
        option("--lm-iterations").map(|v| v.parse().expect("--lm-iterations is a number"));
    let guesses: u32 = match args.first().and_then(|a| a.parse().ok()) {
        Some(g) => {
            args.remove(0);
            g
        }
        None => 3,
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    for name in &args {
        let ps = patient(name);
        let (fine, csv) = fine_targets(&ps);
        let mut spec = JobSpec {
            case: Some("B".into()),
            targets: Some("targets.csv".into()),
            truth: Some("truth.toml".into()),
            guesses,
            ..JobSpec::default()
        };
        if let Some(s) = &solver {
            spec.solver = s.clone();
        }
        if let Some(dt) = dt {
            spec.dt = dt;
        }
        if let Some(n) = lm_iterations {
            spec.lm.max_iterations = n;
        }
        let job = spec
            .resolve_with(Some(&truth_toml(&ps)), Some(&csv))
            .unwrap();
        if fine.samples_per_cycle % job.objective.targets.samples == 0 {
            let coarse = Simulator::new(job.sim).unwrap().run(&ps).unwrap();
            let (e, tracing) = step_error(&coarse, &fine);
            println!(
                "{name}: the job's step is off the truth's by {e:.3}% of range at most ({tracing})"
            );
        }
        let ev = LocalEvaluator::new(job.objective.clone(), job.sim, threads);
        let start = Instant::now();
        let runs = run_study(&job, &ev, &|_| {});
        let wall = start.elapsed().as_secs_f64();
        let mut errors = Vec::new();
        for r in runs.iter().filter(|r| r.method == job.method) {
            let e = KEY_PARAMS
                .iter()
                .map(|&i| (r.estimate.get(i) / ps.get(i) - 1.0).abs())
                .sum::<f64>()
                / KEY_PARAMS.len() as f64;
            errors.push(e);
            println!(
                "{name} guess {}: key-12 mean |error| {:.3}%, objective {:.3e}, {} ({} runs)",
                r.guess,
                100.0 * e,
                r.objective,
                r.termination,
                r.evaluations
            );
        }
        let mean = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
        let worst = errors.iter().fold(0.0f64, |m, &e| m.max(e));
        println!(
            "{name} ({}): mean {:.3}%, worst {:.3}%, wall {wall:.1} s on {threads} threads",
            job.sim.solver.name(),
            100.0 * mean,
            100.0 * worst
        );
    }
}
