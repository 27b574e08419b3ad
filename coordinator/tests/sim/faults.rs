//! A seed's fault schedule: the workers, the network's misbehaviour and the faults, with the
//! simulated time at which each strikes, all drawn from the seed.

use std::time::Duration;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Faults strike within this much simulated time from the start (a fault-free job takes
/// about a second).
const HORIZON_MS: u64 = 4000;

/// One fault.
#[derive(Debug, Clone)]
pub enum Fault {
    /// The worker's process dies with its tasks and session; a new process of it starts
    /// after `down` and registers afresh.
    WorkerCrash { worker: usize, down: Duration },
    /// The worker stops (as under SIGSTOP) for `pause`, then goes on where it was: its
    /// timers fire late, the answers sent to it wait.
    WorkerHang { worker: usize, pause: Duration },
    /// The coordinator dies with everything it holds in memory (tasks, leases, the RPCs in
    /// flight); it starts again from the store after `down`.
    CoordinatorCrash { down: Duration },
    /// Every write of a block piece, a stage result, a driver state or a job's row fails
    /// for `outage`.
    StoreFails { outage: Duration },
    /// The next answer a worker sends arrives `late` after the deadline of its lease: the
    /// lease expires while the answer is on its way.
    SlowAnswer { late: Duration },
}

impl Fault {
    /// Its kind, for the counts of what the seeds covered.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::WorkerCrash { .. } => "worker crash",
            Self::WorkerHang { .. } => "worker hang",
            Self::CoordinatorCrash { .. } => "coordinator crash",
            Self::StoreFails { .. } => "store write failures",
            Self::SlowAnswer { .. } => "lease expired mid-answer",
        }
    }
}

/// How the network misbehaves: each message is lost with probability `drop`, a request
/// is delivered twice with probability `duplicate`, and a message is held up by 50 ms to
/// 3 s with probability `spike` (the others take 0.2-2 ms), so that messages overtake
/// each other.
#[derive(Debug, Clone, Copy)]
pub struct Network {
    pub drop: f64,
    pub duplicate: f64,
    pub spike: f64,
}

/// What a seed does to the farm.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// Slots of each worker.
    pub slots: Vec<u32>,
    pub network: Network,
    /// The faults, by the time they strike.
    pub faults: Vec<(Duration, Fault)>,
}

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

impl Schedule {
    pub fn draw(rng: &mut ChaCha8Rng) -> Self {
        let workers = rng.random_range(2..=4);
        let slots = (0..workers).map(|_| rng.random_range(1..=3)).collect();
        let pick = |rng: &mut ChaCha8Rng, v: &[f64]| v[rng.random_range(0..v.len())];
        let network = Network {
            drop: pick(rng, &[0.0, 0.0, 0.01, 0.05]),
            duplicate: pick(rng, &[0.0, 0.02, 0.1]),
            spike: pick(rng, &[0.0, 0.01, 0.05]),
        };
        let mut faults = Vec::new();
        for _ in 0..rng.random_range(1..=6) {
            let at = ms(rng.random_range(0..HORIZON_MS));
            let worker = rng.random_range(0..workers);
            let fault = match rng.random_range(0..6) {
                0 => Fault::WorkerCrash {
                    worker,
                    down: ms(rng.random_range(100..8000)),
                },
                1 => Fault::WorkerHang {
                    worker,
                    pause: ms(rng.random_range(200..6000)),
                },
                2 => Fault::CoordinatorCrash {
                    down: ms(rng.random_range(50..5000)),
                },
                3 => Fault::StoreFails {
                    outage: ms(rng.random_range(50..4000)),
                },
                4 => {
                    // The coordinator dies while its writes fail: between an answer's
                    // arrival and its storing, or between a tell and the state's.
                    let outage = rng.random_range(300..4000);
                    let down = ms(rng.random_range(50..3000));
                    faults.push((
                        at + ms(rng.random_range(1..outage)),
                        Fault::CoordinatorCrash { down },
                    ));
                    Fault::StoreFails { outage: ms(outage) }
                }
                _ => Fault::SlowAnswer {
                    late: ms(rng.random_range(300..3000)),
                },
            };
            faults.push((at, fault));
        }
        faults.sort_by_key(|(at, _)| *at);
        Self {
            slots,
            network,
            faults,
        }
    }
}
