//! PSI's ask: a block of 200 points sampled by IHS in the box, as the farm's coordinator
//! does once per block of every guess (docs/FARM.md, "Load").

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use fetalfarm_shared::ParameterSet;
use fetalfarm_shared::fit::bounds::Bounds;
use fetalfarm_shared::methods::psi::{Psi, PsiConfig, ihs};
use fetalfarm_shared::methods::seeds;
use std::hint::black_box;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn psi(c: &mut Criterion) {
    let mut g = c.benchmark_group("psi");
    g.throughput(Throughput::Elements(200));
    for d in [4, 12] {
        g.bench_function(format!("ihs_200_points_{d}_dims"), |b| {
            let mut rng = seeds::rng(1, 2);
            b.iter(|| black_box(ihs(200, d, 5, &mut rng)))
        });
        let reference = ParameterSet::reference();
        let mut bounds = Bounds::around(&reference, 10.0);
        bounds.free = (0..d).collect();
        let cfg = PsiConfig {
            block: 200,
            ..PsiConfig::default()
        };
        let mut psi = Psi::new(cfg, &reference, &bounds, 1, 0);
        psi.ask();
        psi.tell(&[1.0]);
        g.bench_function(format!("ask_200_points_{d}_free"), |b| {
            b.iter(|| {
                let mut p = psi.clone();
                black_box(p.ask())
            })
        });
    }
    g.finish();
}

criterion_group!(benches, psi);
criterion_main!(benches);
