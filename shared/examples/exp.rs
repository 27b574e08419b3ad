use std::sync::Arc;
use fetalfarm_shared::*;
use fetalfarm_shared::bounds::Bounds;
use fetalfarm_shared::evaluator::{Evaluator, LocalEvaluator};
use fetalfarm_shared::objective::{Metric, Objective, Targets};
use fetalfarm_shared::params::KEY_PARAMS;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let case = args.get(1).map(|s| s.as_str()).unwrap_or("B");
    let g: u32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0);
    let budget: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(4001);
    let metric = Metric::parse(args.get(4).map(|s| s.as_str()).unwrap_or("l2")).unwrap();
    let truth = ParameterSet::reference();
    let set = ObservationSet::from_case(case).unwrap();
    let targets = Targets::synthetic(&truth, &set, &SimConfig::default()).unwrap();
    let obj = Arc::new(Objective::new(targets, metric));
    let ev = LocalEvaluator::new(obj.clone(), SimConfig::default(), 2);
    let start = guesses::initial_guess(&truth, 1, g);
    let bounds = Bounds::around(&truth, 10.0);
    let t0 = std::time::Instant::now();
    let mut psi = psi::Psi::new(psi::PsiConfig { budget, ..Default::default() }, &start, &bounds, 1, g);
    while let Some(b) = psi.ask() {
        let v = ev.objectives(&b);
        psi.tell(&v);
    }
    let (pb, pv) = psi.best();
    println!("psi: f {:.3e} -> {pv:.3e} evals {} width {:.4} t {:.1}s", psi.trace[0], psi.evaluations(), psi.width(), t0.elapsed().as_secs_f64());
    let t1 = std::time::Instant::now();
    let out = lm::fit(&ev, &pb, &bounds, &lm::LmConfig {
        max_iterations: std::env::var("ITS").ok().and_then(|v| v.parse().ok()).unwrap_or(40),
        step: std::env::var("STEP").ok().and_then(|v| v.parse().ok()).unwrap_or(1e-3),
        scale_diag: std::env::var("SCALE").is_ok(),
        jacobian: if std::env::var("CENTRAL").is_ok() { lm::JacobianScheme::Central } else { lm::JacobianScheme::Stencil9 },
        ..Default::default() }, &|it, f| eprintln!("  lm it {it} f {f:.3e}"));
    println!("lm: f {:.3e} evals {} its {} term {} t {:.1}s", out.objective, out.evaluations, out.iterations, out.termination, t1.elapsed().as_secs_f64());
    let mut s = 0.0; let mut mx: f64 = 0.0;
    for &k in KEY_PARAMS.iter() {
        let e = 100.0 * (out.estimate.get(k) / truth.get(k) - 1.0);
        let e0 = 100.0 * (pb.get(k) / truth.get(k) - 1.0);
        print!("{}: {e0:.1}->{e:.2}  ", PARAM_NAMES[k]);
        s += e.abs(); mx = mx.max(e.abs());
    }
    let all: f64 = (0..72).map(|i| (out.estimate.get(i)/truth.get(i)-1.0).abs()).fold(0.0, f64::max);
    println!("\nmean |err| key {:.2}% max key {:.2}% max all {:.2}%", s / 12.0, mx, all*100.0);
}
