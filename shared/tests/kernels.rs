//! Every SIMD kernel gives bit-identical runs, whatever the batch size and the neighbours.

use fetalfarm_shared::model::params::p;
use fetalfarm_shared::model::simd::Kernel;
use fetalfarm_shared::*;

/// 13 distinct sets (a whole batch of 8 and a short one on the wide kernels, three batches
/// and a lone run of 4 lanes), one of which diverges and one of which shuts the foramen
/// ovale (a raised left-atrial pressure), with varied exponents of its power law.
fn sets() -> Vec<ParameterSet> {
    (0..13)
        .map(|k| {
            let mut ps = ParameterSet::reference();
            for i in 0..NUM_PARAMS {
                let f = 1.0 + 0.04 * ((((i + 3 * k) * 29) % 13) as f64 / 6.0 - 1.0);
                ps.set(i, ps.get(i) * f).unwrap();
            }
            if k == 5 {
                ps.set(p::C_AA, 1e-5).unwrap(); // diverges
            }
            if k == 9 {
                ps.set(p::C_aL, ps.get(p::C_aL) * 0.3).unwrap();
            }
            ps
        })
        .collect()
}

fn bits(r: &Result<Tracings, Diverged>) -> Result<Vec<u64>, Diverged> {
    r.as_ref()
        .map(|t| {
            (0..NUM_TRACINGS)
                .flat_map(|i| t.series(i).iter().map(|v| v.to_bits()))
                .collect()
        })
        .map_err(|d| *d)
}

fn check(config: SimConfig) {
    let sets = sets();
    let base = Simulator::new(config).unwrap();
    let alone: Vec<_> = sets.iter().map(|s| bits(&base.run(s))).collect();
    assert!(alone[5].is_err(), "set 5 diverges");
    assert!(alone.iter().filter(|r| r.is_ok()).count() == 12);
    let kernels = Kernel::supported();
    assert!(!kernels.is_empty());
    for &kernel in &kernels {
        let sim = Simulator::new(config).unwrap().with_kernel(kernel).unwrap();
        assert_eq!(sim.kernel(), kernel);
        for size in [2, 3, sim.batch_lanes(), 13] {
            let mut got = Vec::new();
            for chunk in sets.chunks(size) {
                got.extend(sim.run_batch(chunk).iter().map(bits));
            }
            for (k, (g, a)) in got.iter().zip(&alone).enumerate() {
                assert!(
                    g == a,
                    "kernel {kernel}, batches of {size}: set {k} differs"
                );
            }
        }
    }
}

#[test]
fn euler_runs_are_bit_identical_on_every_kernel_and_batch_size() {
    check(SimConfig::default());
}

#[test]
fn heun_runs_are_bit_identical_on_every_kernel_and_batch_size() {
    check(SimConfig {
        integrator: Integrator::Heun,
        cycles: 4,
        record: Record::AllCycles,
        ..SimConfig::default()
    });
}

#[test]
fn a_kernel_the_machine_lacks_is_refused_by_name() {
    for k in Kernel::ALL {
        let sim = Simulator::new(SimConfig::default()).unwrap().with_kernel(k);
        if k.is_supported() {
            assert_eq!(sim.unwrap().kernel(), k);
        } else {
            let e = sim.unwrap_err().to_string();
            assert!(e.contains(k.name()), "{e}");
        }
    }
    assert!(Kernel::best().is_supported());
}

/// The samples go through a staging block on their way to the tracing-major buffers: the last
/// cycle comes out the same, bit for bit, whether every cycle (4 · 1075 samples) or only the
/// last (1075) is recorded, alone and in batches, neither count being a multiple of the block.
#[test]
fn the_last_cycle_is_the_same_whether_one_or_every_cycle_is_recorded() {
    let last = SimConfig {
        cycles: 4,
        ..SimConfig::default()
    };
    let every = SimConfig {
        record: Record::AllCycles,
        ..last
    };
    let sets: Vec<ParameterSet> = sets()
        .into_iter()
        .filter(|s| s.get(p::C_AA) > 1e-4)
        .collect();
    for &kernel in &Kernel::supported() {
        let one = Simulator::new(last).unwrap().with_kernel(kernel).unwrap();
        let all = Simulator::new(every).unwrap().with_kernel(kernel).unwrap();
        let a = one.run_batch(&sets);
        let b = all.run_batch(&sets);
        let c: Vec<_> = sets.iter().map(|s| all.run(s)).collect();
        for (k, ((a, b), c)) in a.iter().zip(&b).zip(&c).enumerate() {
            let (a, b, c) = (
                a.as_ref().unwrap(),
                b.as_ref().unwrap(),
                c.as_ref().unwrap(),
            );
            assert_eq!(b.cycles(), 4);
            for i in 0..NUM_TRACINGS {
                assert_eq!(a.series(i).len(), 1075);
                let bits = |s: &[f64]| s.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(a.series(i)),
                    bits(b.last_cycle(i)),
                    "{kernel} set {k} tracing {i}"
                );
                assert_eq!(
                    bits(b.series(i)),
                    bits(c.series(i)),
                    "{kernel} set {k} tracing {i}"
                );
            }
        }
    }
}
