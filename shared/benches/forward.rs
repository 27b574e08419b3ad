//! A default forward run (20 cycles, 21 500 Euler steps, the 59 tracings of the last cycle).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use fetalfarm_shared::bench::sample_sets;
use fetalfarm_shared::model::lanes::LANES;
use fetalfarm_shared::{Integrator, SimConfig, Simulator};
use std::hint::black_box;

// As in the binaries (see docs/MODEL.md, "Making it fast").
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn forward(c: &mut Criterion) {
    let sim = Simulator::new(SimConfig::default()).unwrap();
    let heun = Simulator::new(SimConfig {
        integrator: Integrator::Heun,
        ..SimConfig::default()
    })
    .unwrap();
    let sets = sample_sets(64);
    let mut g = c.benchmark_group("forward");
    g.sample_size(30);
    g.throughput(Throughput::Elements(1));
    g.bench_function("euler_single", |b| {
        b.iter(|| sim.run(black_box(&sets[0])).unwrap())
    });
    g.bench_function("heun_single", |b| {
        b.iter(|| heun.run(black_box(&sets[0])).unwrap())
    });
    g.throughput(Throughput::Elements(64));
    g.bench_function("euler_batch_64", |b| {
        b.iter(|| {
            for batch in sets.chunks(LANES) {
                black_box(sim.run_batch(black_box(batch)));
            }
        })
    });
    g.finish();
    println!("(batches step {LANES} runs together in SIMD lanes)");
}

criterion_group!(benches, forward);
criterion_main!(benches);
