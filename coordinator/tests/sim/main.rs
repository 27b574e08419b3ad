//! The farm under simulated faults: coordinator, workers, store and network in one process,
//! on a simulated clock, each seed a schedule of faults, every schedule checked against
//! the invariants (`check`). docs/FARM.md, "Simulation", says what is simulated and what
//! is not.
//!
//! `cargo test --release -p fetalfarm-coordinator --test sim` runs the regression seeds and
//! seeds 0..1000 (`FETALFARM_SIM_SEEDS=N` for another count); a failing seed prints the
//! line that replays it alone, every event shown: `FETALFARM_SIM_SEED=N cargo test
//! --release -p fetalfarm-coordinator --test sim -- --nocapture`.

mod check;
mod faults;
mod worker;
mod world;

use std::path::Path;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use fetalfarm_coordinator::farm::FarmConfig;
use fetalfarm_coordinator::farm::scheduler::SchedulerConfig;
use fetalfarm_coordinator::farm::store::Store;
use fetalfarm_shared::job::{Job, JobSpec};
use fetalfarm_shared::methods::psi::PsiConfig;

use check::{Reference, Stats, TRIGGERS, verify};
use world::{Stop, World};

/// Seeds that found a bug, run first on every run.
const REGRESSION: &[u64] = &[];

/// Seeds run unless `FETALFARM_SIM_SEEDS` says otherwise.
const SEEDS: u64 = 1000;

/// Runs per evaluation task: a block of 20 points is 4 tasks.
const PIECE: usize = 5;

const JOB_ID: &str = "jsim";

/// The simulated job, resolved once: PSI on 3 guesses and 3 free parameters, blocks of 20
/// points, 81 runs each (4 blocks after the start point), 16 tasks per guess.
fn job() -> &'static (String, Arc<Job>, Reference) {
    static JOB: OnceLock<(String, Arc<Job>, Reference)> = OnceLock::new();
    JOB.get_or_init(|| {
        let spec = JobSpec {
            name: Some("simulation".into()),
            case: Some("C".into()),
            method: "psi".into(),
            guesses: 3,
            seed: 11,
            free: Some(["R_PLAC", "C_PLAC", "E_sysL"].map(String::from).to_vec()),
            psi: PsiConfig {
                block: 20,
                budget: 81,
                ..PsiConfig::default()
            },
            ..JobSpec::default()
        };
        let toml = toml::to_string(&spec).expect("a spec");
        let job = spec.resolve().expect("the simulated job");
        let reference = Reference::of(&job, PIECE);
        (toml, Arc::new(job), reference)
    })
}

fn config() -> FarmConfig {
    FarmConfig {
        scheduler: SchedulerConfig {
            lease_ttl: Duration::from_secs(2),
            heartbeat_interval: Duration::from_millis(500),
            ..SchedulerConfig::default()
        },
        piece: PIECE,
        max_running_jobs: None,
        retention: None,
        integrity_check: None,
        inline_blocking: true,
        ..FarmConfig::default()
    }
}

/// What a seed did.
struct Run {
    digest: u64,
    simulated: Duration,
    lives: u32,
    stats: Stats,
}

/// Runs one seed in `dir`: `Err` names the invariant it broke.
fn run_seed(seed: u64, dir: &Path, verbose: bool) -> Result<Run, String> {
    let (toml, job, reference) = job();
    let path = dir.join(format!("seed-{seed}.db"));
    Store::open(&path)
        .and_then(|s| s.insert_job(JOB_ID, toml, job))
        .map_err(|e| format!("the store: {e}"))?;
    let sim_db = rusqlite::Connection::open(&path).map_err(|e| e.to_string())?;
    sim_db.execute_batch(TRIGGERS).map_err(|e| e.to_string())?;
    let mut world = World::new(seed, config(), path.clone(), JOB_ID.into(), sim_db, verbose);
    if verbose {
        eprintln!("seed {seed}: {:#?}", world.schedule);
    }
    let mut lives = 0;
    let outcome = loop {
        lives += 1;
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .start_paused(true)
            .build()
            .map_err(|e| e.to_string())?;
        let stop = rt.block_on(world.life());
        match stop {
            // The runtime goes with everything the coordinator ran.
            Stop::Crashed => drop(rt),
            Stop::JobEnded => break verify(&world, reference),
            Stop::Violation(v) => break Err(v),
        }
    };
    let run = Run {
        digest: world.digest,
        simulated: world.now,
        lives,
        stats: world.stats.clone(),
    };
    drop(world);
    for suffix in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{suffix}", path.display()));
    }
    outcome.map(|()| run)
}

fn replay_line(seed: u64) -> String {
    format!(
        "FETALFARM_SIM_SEED={seed} cargo test --release -p fetalfarm-coordinator --test sim -- --nocapture"
    )
}

fn scratch() -> tempfile::TempDir {
    // In memory where the machine has it: the store's file is real SQLite, its disk is not
    // what is tested here.
    let shm = Path::new("/dev/shm");
    if shm.is_dir() {
        tempfile::tempdir_in(shm).expect("a directory")
    } else {
        tempfile::tempdir().expect("a directory")
    }
}

/// Every seed's schedule, on both cores; the failures, each with its replay line.
#[test]
fn the_farm_keeps_its_invariants_under_simulated_faults() {
    let dir = scratch();
    if let Ok(seed) = std::env::var("FETALFARM_SIM_SEED") {
        let seed: u64 = seed.parse().expect("FETALFARM_SIM_SEED: a number");
        match run_seed(seed, dir.path(), true) {
            Ok(r) => eprintln!(
                "seed {seed}: ok, {:.1} s simulated, {} coordinator lives, {:?}",
                r.simulated.as_secs_f64(),
                r.lives,
                r.stats
            ),
            Err(v) => panic!("seed {seed}: {v}"),
        }
        return;
    }
    let count: u64 = std::env::var("FETALFARM_SIM_SEEDS")
        .map(|n| n.parse().expect("FETALFARM_SIM_SEEDS: a number"))
        .unwrap_or(SEEDS);
    let seeds: Vec<u64> = REGRESSION.iter().copied().chain(0..count).collect();
    let t0 = Instant::now();
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(4);
    let results: Vec<(u64, Result<Run, String>, Duration)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let (seeds, dir) = (&seeds, dir.path());
                s.spawn(move || {
                    seeds
                        .iter()
                        .skip(t)
                        .step_by(threads)
                        .map(|&seed| (seed, run_seed(seed, dir, false), t0.elapsed()))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("no panic"))
            .collect()
    });
    let wall = t0.elapsed();
    let mut stats = Stats::default();
    let mut simulated = Duration::ZERO;
    let mut failures = Vec::new();
    let mut results = results;
    results.sort_by_key(|(seed, ..)| *seed);
    for (seed, r, at) in &results {
        match r {
            Ok(r) => {
                stats.add(&r.stats);
                simulated += r.simulated;
            }
            Err(v) => failures.push(format!(
                "seed {seed} (found after {:.1} s): {v}\n  replay: {}",
                at.as_secs_f64(),
                replay_line(*seed)
            )),
        }
    }
    eprintln!(
        "{} seeds in {:.1} s on {threads} threads, {:.0} s simulated; {} store writes failed; {:?}",
        seeds.len(),
        wall.as_secs_f64(),
        simulated.as_secs_f64(),
        stats.store_write_failures,
        stats.counts
    );
    if let Some((seed, _, at)) = results
        .iter()
        .filter(|(_, r, _)| r.is_err())
        .min_by_key(|(_, _, at)| *at)
    {
        eprintln!(
            "first failure found: seed {seed}, after {:.1} s",
            at.as_secs_f64()
        );
    }
    assert!(
        failures.is_empty(),
        "{} seeds failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
    // The faults were there: a run that met none of them proves nothing.
    if count >= SEEDS {
        for what in [
            "worker crash",
            "worker hang",
            "coordinator crash",
            "store write failures",
            "lease expired mid-answer",
            "message dropped",
            "message delayed",
            "request duplicated",
            "answer not used",
        ] {
            assert!(
                stats.counts.get(what).is_some_and(|&n| n > 0),
                "no seed had a {what}"
            );
        }
        assert!(stats.store_write_failures > 0, "no store write failed");
    }
}

/// The same seed gives the same events in the same order, at the same simulated times.
#[test]
fn a_seed_replays_exactly() {
    let dir = scratch();
    for seed in [1, 2, 3] {
        let a = run_seed(seed, dir.path(), false).expect("the seed passes");
        let b = run_seed(seed, dir.path(), false).expect("the seed passes");
        assert_eq!(a.digest, b.digest, "seed {seed}");
        assert_eq!(
            (a.simulated, a.lives),
            (b.simulated, b.lives),
            "seed {seed}"
        );
    }
}
