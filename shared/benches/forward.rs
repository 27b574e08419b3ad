//! A default forward run (20 cycles, 21 500 Euler steps, the 59 tracings of the last cycle)
//! on every SIMD kernel this machine has, the exact 72-column Jacobian of case B, and LM's
//! factorisation of that Jacobian.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use fetalfarm_shared::bench::{case_b_problem, sample_sets};
use fetalfarm_shared::fit::jacobian::{jacobian_on, orbit_jacobian_on};
use fetalfarm_shared::methods::lm::minpack::Lls;
use fetalfarm_shared::model::simd::Kernel;
use fetalfarm_shared::{Integrator, NUM_PARAMS, SimConfig, Simulator};
use nalgebra::{DMatrix, DVector};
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
    for kernel in Kernel::supported() {
        let sim = sim.clone().with_kernel(kernel).unwrap();
        g.bench_function(format!("euler_batch_64_{kernel}"), |b| {
            b.iter(|| black_box(sim.run_batch(black_box(&sets))))
        });
    }
    g.finish();
}

fn jacobian(c: &mut Criterion) {
    let (objective, point) = case_b_problem(&SimConfig::default());
    let free: Vec<usize> = (0..NUM_PARAMS).collect();
    let mut g = c.benchmark_group("jacobian");
    g.sample_size(10);
    for kernel in Kernel::supported() {
        let sim = Simulator::new(SimConfig::default())
            .unwrap()
            .with_kernel(kernel)
            .unwrap();
        g.bench_function(format!("exact_72_one_thread_{kernel}"), |b| {
            b.iter(|| jacobian_on(&objective, &sim, black_box(&point), &free, 1).unwrap())
        });
        g.bench_function(format!("orbit_72_one_thread_{kernel}"), |b| {
            b.iter(|| orbit_jacobian_on(&objective, &sim, black_box(&point), &free, 1).unwrap())
        });
    }
    g.finish();
}

/// LM's factorisation of one Jacobian (the pivoted QR and Qᵀ·r of `Lls::new`): what the
/// coordinator does between two fanned-out Jacobians, on case B's 72 exact columns.
fn lm(c: &mut Criterion) {
    let (objective, point) = case_b_problem(&SimConfig::default());
    let free: Vec<usize> = (0..NUM_PARAMS).collect();
    let sim = Simulator::new(SimConfig::default()).unwrap();
    let jac = jacobian_on(&objective, &sim, &point, &free, 1).unwrap();
    let m = jac.residuals.len();
    let a = DMatrix::from_fn(m, free.len(), |row, col| jac.columns[col][row]);
    let b = DVector::from_vec(jac.residuals.clone());
    let mut g = c.benchmark_group("lm");
    g.sample_size(20);
    g.bench_function(format!("factorise_{m}x{}", free.len()), |bench| {
        bench.iter(|| Lls::new(black_box(a.clone()), black_box(b.clone())))
    });
    g.finish();
}

criterion_group!(benches, forward, jacobian, lm);
criterion_main!(benches);
