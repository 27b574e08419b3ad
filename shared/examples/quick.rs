use fetalfarm_shared::*;
fn main() {
    let sim = Simulator::new(SimConfig::default()).unwrap();
    let ps = ParameterSet::reference();
    let n = 200;
    let t0 = std::time::Instant::now();
    let mut out = None;
    for _ in 0..n {
        out = Some(sim.run(&ps).unwrap());
    }
    println!(
        "single ms/run {}",
        t0.elapsed().as_secs_f64() * 1e3 / n as f64
    );
    let sets: Vec<ParameterSet> = (0..n)
        .map(|i| {
            let mut p = ps;
            p.set(0, 0.05 * (1.0 + i as f64 * 1e-3)).unwrap();
            p
        })
        .collect();
    let t0 = std::time::Instant::now();
    let res = sim.run_batch(&sets);
    println!(
        "batch ms/run {}",
        t0.elapsed().as_secs_f64() * 1e3 / n as f64
    );
    let t = out.unwrap();
    let single = sim.run(&sets[7]).unwrap();
    println!("identical: {}", res[7].as_ref().unwrap() == &single);
    println!(
        "p_AA mean {}",
        t.series(21).iter().sum::<f64>() / t.samples as f64
    );
}
