//! The invariants, and the fault-free run they are held to.
//!
//! While a seed runs: no acknowledged answer is asked for again (it was stored: a
//! coordinator that lost it would send its task out again), and no answer is taken on a
//! lease past its deadline (the deadline is the last grant or renewal plus the lease time;
//! the scheduler's tick, every 200 ms, may take that long to see it). Once the job is done:
//! its results are the reference run's bit for bit, every stage result and every piece of
//! every block was stored exactly once (a trigger logs each write), nothing is left of the
//! blocks, and no task is left in the scheduler.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::Duration;

use fetalfarm_shared::codec;
use fetalfarm_shared::job::Job;
use fetalfarm_shared::methods::driver::{GuessDriver, Reply, Request, Step};
use fetalfarm_shared::methods::study::RunResult;

use super::worker::objective;
use super::world::{Req, Resp, World};

/// How late the scheduler may notice an expired lease: its tick's period, and a
/// millisecond for the order of events at one instant.
const TICK: Duration = Duration::from_millis(201);

#[derive(Default)]
pub struct Checks {
    pub violation: Option<String>,
    /// Acknowledged answers by their task's parameters: the task and when.
    acked: HashMap<Vec<u64>, (String, Duration)>,
    /// When each lease (worker id, task, attempt) was last granted or renewed.
    renewed: HashMap<(String, String, u32), Duration>,
}

impl Checks {
    /// The first violation is the seed's.
    pub fn fail(&mut self, why: String) {
        self.violation.get_or_insert(why);
    }

    /// A worker heard that its answer is stored.
    pub fn acknowledged(&mut self, key: Vec<u64>, task: &str, now: Duration) {
        self.acked.entry(key).or_insert((task.to_string(), now));
    }

    /// What the coordinator answered to `req`, which arrived at `at`; it answered at `now`.
    pub fn coordinator_said(
        &mut self,
        req: &Req,
        resp: &Resp,
        at: Duration,
        now: Duration,
        ttl: Duration,
    ) {
        match (req, resp) {
            // A worker the coordinator forgot keeps, under its new id, the leases still
            // held for its old one, renewed.
            (Req::Register(q), Resp::Register(r))
                if !q.previous_id.is_empty() && r.worker_id != q.previous_id =>
            {
                for t in &q.running {
                    let k = (r.worker_id.clone(), t.task_id.clone(), t.attempt);
                    self.renewed.insert(k, at);
                }
            }
            (Req::Lease(q), Resp::Lease(r)) => {
                for t in &r.tasks {
                    let key: Vec<u64> = t.params.iter().map(|x| x.to_bits()).collect();
                    if let Some((task, when)) = self.acked.get(&key) {
                        let why = format!(
                            "an acknowledged answer was lost: the answer to {task}, acknowledged at {:.3} s, was asked for again at {:.3} s ({})",
                            when.as_secs_f64(),
                            now.as_secs_f64(),
                            t.task_id
                        );
                        self.fail(why);
                    }
                    self.renewed
                        .insert((q.worker_id.clone(), t.task_id.clone(), t.attempt), now);
                }
            }
            (Req::Heartbeat(q), Resp::Heartbeat(r)) => {
                let cancelled: BTreeSet<(&str, u32)> = r
                    .cancel
                    .iter()
                    .map(|c| (c.task_id.as_str(), c.attempt))
                    .collect();
                for t in &q.running {
                    if cancelled.contains(&(t.task_id.as_str(), t.attempt)) {
                        continue;
                    }
                    let k = (q.worker_id.clone(), t.task_id.clone(), t.attempt);
                    if let Some(last) = self.renewed.get_mut(&k) {
                        *last = at;
                    }
                }
            }
            (Req::Complete(q), Resp::Complete(r)) if r.accepted => {
                let k = (q.worker_id.clone(), q.task_id.clone(), q.attempt);
                match self.renewed.get(&k) {
                    None => self.fail(format!(
                        "an answer was taken from {} for {} attempt {}, never leased to it",
                        q.worker_id, q.task_id, q.attempt
                    )),
                    Some(&last) if at > last + ttl + TICK => self.fail(format!(
                        "a lease outlived its deadline: {} attempt {} of {}, last renewed at {:.3} s, its answer taken at {:.3} s",
                        q.task_id,
                        q.attempt,
                        q.worker_id,
                        last.as_secs_f64(),
                        at.as_secs_f64()
                    )),
                    Some(_) => {}
                }
            }
            _ => {}
        }
    }
}

/// What the seeds did, summed for the report.
#[derive(Debug, Default, Clone)]
pub struct Stats {
    pub counts: BTreeMap<&'static str, u64>,
    /// Store writes that failed and were tried again (the farm's own count).
    pub store_write_failures: u64,
}

impl Stats {
    pub fn count(&mut self, what: &'static str) {
        *self.counts.entry(what).or_default() += 1;
    }

    pub fn add(&mut self, other: &Self) {
        for (k, v) in &other.counts {
            *self.counts.entry(k).or_default() += v;
        }
        self.store_write_failures += other.store_write_failures;
    }
}

/// The fault-free run of the job in this process (the guess drivers told the stand-in's
/// values directly): its results, with the wall time left out, and the pieces of its
/// blocks (guess, the block's key, piece).
pub struct Reference {
    pub results: Vec<Vec<u8>>,
    pub pieces: BTreeSet<String>,
}

/// A result's bytes without its wall time (the only field that differs between runs).
fn canonical(r: &RunResult) -> Vec<u8> {
    let mut r = r.clone();
    r.seconds = 0.0;
    codec::to_bytes(&r)
}

impl Reference {
    pub fn of(job: &Job, piece: usize) -> Self {
        let mut results = Vec::new();
        let mut pieces = BTreeSet::new();
        for g in 0..job.starts.len() as u32 {
            let mut d = GuessDriver::new(job, g);
            loop {
                match d.next(job) {
                    Step::Evaluate(Request::Objectives(block)) => {
                        let key = d.psi().map_or(0, |p| p.evaluations());
                        for k in 0..block.len().div_ceil(piece) {
                            pieces.insert(format!("{g}/{key}/{k}"));
                        }
                        let v = block.iter().map(|p| objective(p.values())).collect();
                        if let Some(r) = d.tell(job, Reply::Objectives(v), 0.0) {
                            results.push(canonical(&r));
                        }
                    }
                    Step::Done => break,
                    _ => panic!("the simulated job is a PSI job"),
                }
            }
        }
        Self { results, pieces }
    }
}

/// The invariants of a job that is done.
pub fn verify(world: &World, reference: &Reference) -> Result<(), String> {
    let c = world
        .coordinator
        .as_ref()
        .ok_or("no coordinator at the end")?;
    let left = world.tasks_left();
    if left > 0 {
        return Err(format!("{left} tasks left in the scheduler after the job"));
    }
    let mut runs = c
        .farm
        .store
        .results(&world.job_id)
        .map_err(|e| e.to_string())?;
    runs.sort_by_key(|r| r.guess);
    let got: Vec<Vec<u8>> = runs.iter().map(canonical).collect();
    if got != reference.results {
        return Err(format!(
            "the results differ from the fault-free run's ({} results, {} expected)",
            got.len(),
            reference.results.len()
        ));
    }
    let writes = |table: &str| -> Result<BTreeMap<String, u64>, String> {
        let mut st = world
            .sim_db
            .prepare("SELECT k, count(*) FROM sim_writes WHERE tbl = ?1 GROUP BY k")
            .map_err(|e| e.to_string())?;
        let rows = st
            .query_map([table], |r| {
                Ok((r.get::<_, String>(0)?, r.get::<_, u64>(1)?))
            })
            .map_err(|e| e.to_string())?;
        rows.collect::<Result<_, _>>().map_err(|e| e.to_string())
    };
    let results = writes("results")?;
    if results.len() != reference.results.len() || results.values().any(|&n| n != 1) {
        return Err(format!("stage results not stored once each: {results:?}"));
    }
    let pieces = writes("pieces")?;
    if let Some((k, n)) = pieces.iter().find(|(_, n)| **n != 1) {
        return Err(format!("block piece {k} stored {n} times"));
    }
    let stored: BTreeSet<String> = pieces.into_keys().collect();
    if stored != reference.pieces {
        let missing: Vec<_> = reference.pieces.difference(&stored).collect();
        let extra: Vec<_> = stored.difference(&reference.pieces).collect();
        return Err(format!(
            "block pieces stored are not the run's: missing {missing:?}, not of the run {extra:?}"
        ));
    }
    let rows = c
        .farm
        .store
        .rows_of(&world.job_id)
        .map_err(|e| e.to_string())?;
    if let Some((_, n)) = rows.iter().find(|(t, n)| *t == "pieces" && *n > 0) {
        return Err(format!("{n} block pieces left in the store"));
    }
    Ok(())
}

/// The triggers of the simulation on a new store: a log of every write of a stage result
/// and of a block piece, and a switch that makes every write of a piece, a result, a
/// driver state or a job's row fail (as a full disk or an I/O error would, with an SQLite
/// error the store retries).
pub const TRIGGERS: &str = "
    CREATE TABLE sim_writes (tbl TEXT NOT NULL, k TEXT NOT NULL);
    CREATE TABLE sim_fail (fail INTEGER NOT NULL);
    INSERT INTO sim_fail VALUES (0);
    CREATE TRIGGER sim_log_results AFTER INSERT ON results BEGIN
        INSERT INTO sim_writes VALUES ('results', NEW.guess || '/' || NEW.method); END;
    CREATE TRIGGER sim_log_pieces AFTER INSERT ON pieces BEGIN
        INSERT INTO sim_writes VALUES ('pieces', NEW.guess || '/' || NEW.iteration || '/' || NEW.piece); END;
    CREATE TRIGGER sim_fail_results BEFORE INSERT ON results WHEN (SELECT fail FROM sim_fail) BEGIN
        SELECT RAISE(ABORT, 'simulated write failure'); END;
    CREATE TRIGGER sim_fail_pieces BEFORE INSERT ON pieces WHEN (SELECT fail FROM sim_fail) BEGIN
        SELECT RAISE(ABORT, 'simulated write failure'); END;
    CREATE TRIGGER sim_fail_drivers BEFORE INSERT ON drivers WHEN (SELECT fail FROM sim_fail) BEGIN
        SELECT RAISE(ABORT, 'simulated write failure'); END;
    CREATE TRIGGER sim_fail_jobs BEFORE UPDATE ON jobs WHEN (SELECT fail FROM sim_fail) BEGIN
        SELECT RAISE(ABORT, 'simulated write failure'); END;
";
