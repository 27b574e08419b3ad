use fetalfarm_shared::evaluator::{Evaluator, LocalEvaluator};
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::psi::Psi;
fn main() {
    let spec = JobSpec {
        case: Some("B".into()),
        guesses: 1,
        ..JobSpec::default()
    };
    let job = spec.resolve().unwrap();
    let mut psi = Psi::new(job.psi, &job.starts[0], &job.bounds, 1, 0);
    let b = psi.ask().unwrap();
    psi.tell(&vec![1.0; b.len()]);
    let block = psi.ask().unwrap();
    for threads in [1, 2, 1, 2] {
        let ev = LocalEvaluator::new(job.objective.clone(), job.sim, threads);
        let t0 = std::time::Instant::now();
        let v = ev.objectives(&block);
        let inf = v.iter().filter(|x| x.is_infinite()).count();
        println!(
            "threads {threads}: {:.3} ms/run, {inf} of {} diverged",
            t0.elapsed().as_secs_f64() * 1e3 / block.len() as f64,
            block.len()
        );
    }
}
