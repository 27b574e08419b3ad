//! The simulated world of one seed: the coordinator (the real `Farm`: store, scheduler,
//! drivers, and the real worker service, called without sockets), the simulated workers
//! and the network between them, on one thread and tokio's paused clock.
//!
//! Time is simulated: the world's events (a message arriving, a worker's timer, a fault)
//! are taken in the order of their times, and the farm's own timers (the scheduler's
//! ticks, store retries, driver restarts) run on the same paused clock in between, which
//! jumps whenever nothing is ready to run. One coordinator's life is one tokio runtime: a
//! crash drops it, and with it every task, lease and RPC in flight; what is left is the
//! store's file.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use fetalfarm_coordinator::farm::service::Workers;
use fetalfarm_coordinator::farm::store::{JobState, Store};
use fetalfarm_coordinator::farm::{Farm, FarmConfig};
use fetalfarm_proto::v1 as pb;
use fetalfarm_proto::v1::worker_service_server::WorkerService;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::mpsc;
use tonic::{Code, Request};

use super::check::{Checks, Stats};
use super::faults::{Fault, Network, Schedule};
use super::worker::{SimWorker, Wake};

/// A job that has not ended by then never will.
pub const TIME_LIMIT: Duration = Duration::from_secs(600);
/// How often the world looks whether the job ended.
const PROBE: Duration = Duration::from_millis(250);

/// A request from a worker's process (`life`) to the coordinator.
#[derive(Debug, Clone)]
pub enum Req {
    Register(pb::RegisterRequest),
    Lease(pb::LeaseRequest),
    Heartbeat(pb::HeartbeatRequest),
    Complete(pb::CompleteRequest),
}

/// The coordinator's answer.
#[derive(Debug, Clone)]
pub enum Resp {
    Register(pb::RegisterResponse),
    Lease(pb::LeaseResponse),
    Heartbeat(pb::HeartbeatResponse),
    Complete(pb::CompleteResponse),
}

/// Who sent a request, so that its answer finds its way back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Caller {
    pub worker: usize,
    pub life: u32,
    pub rpc: u64,
}

/// A call the coordinator answered: the request, when it arrived, and the answer.
struct Reply {
    from: Caller,
    at: Duration,
    req: Req,
    resp: Result<Resp, Code>,
}

pub enum Ev {
    Fault(Fault),
    CoordinatorUp,
    StoreBack,
    WorkerUp(usize),
    /// A worker's timer, for one life of its process.
    Wake(usize, u32, Wake),
    ToCoordinator(Caller, Req),
    ToWorker(Caller, Result<Resp, Code>),
    Probe,
}

impl Ev {
    /// The worker an event happens in, if any (a hung worker's events wait).
    fn worker(&self) -> Option<usize> {
        match self {
            Self::Wake(w, ..) => Some(*w),
            Self::ToWorker(f, _) => Some(f.worker),
            _ => None,
        }
    }

    fn name(&self) -> &'static str {
        match self {
            Self::Fault(f) => f.kind(),
            Self::CoordinatorUp => "coordinator up",
            Self::StoreBack => "store back",
            Self::WorkerUp(_) => "worker up",
            Self::Wake(_, _, w) => w.name(),
            Self::ToCoordinator(_, r) => match r {
                Req::Register(_) => "register",
                Req::Lease(_) => "lease",
                Req::Heartbeat(_) => "heartbeat",
                Req::Complete(_) => "complete",
            },
            Self::ToWorker(..) => "answer",
            Self::Probe => "probe",
        }
    }
}

/// The coordinator while it runs.
pub struct Coordinator {
    pub farm: Arc<Farm>,
    service: Arc<Workers>,
    replies: mpsc::UnboundedSender<Reply>,
}

/// How a coordinator's life ended.
pub enum Stop {
    Crashed,
    JobEnded,
    Violation(String),
}

pub struct World {
    pub rng: ChaCha8Rng,
    pub schedule: Schedule,
    pub config: FarmConfig,
    pub now: Duration,
    seq: u64,
    queue: BTreeMap<(Duration, u64), Ev>,
    pub workers: Vec<SimWorker>,
    pub coordinator: Option<Coordinator>,
    pub store_path: PathBuf,
    /// The simulation's own connection to the store: it makes writes fail, and reads what
    /// was written.
    pub sim_db: rusqlite::Connection,
    pub job_id: String,
    outages: u32,
    /// The next answer sent is held up until after its lease's deadline, by this much.
    pub slow_answer: Option<Duration>,
    pub next_rpc: u64,
    pub checks: Checks,
    pub stats: Stats,
    /// Every event, as the time, the event and where, when the seed is replayed.
    pub verbose: bool,
    /// A digest of the events taken, in order (the same seed gives the same digest).
    pub digest: u64,
}

impl World {
    pub fn new(
        seed: u64,
        config: FarmConfig,
        store_path: PathBuf,
        job_id: String,
        sim_db: rusqlite::Connection,
        verbose: bool,
    ) -> Self {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let schedule = Schedule::draw(&mut rng);
        let workers = schedule
            .slots
            .iter()
            .enumerate()
            .map(|(i, &slots)| SimWorker::new(format!("sim-{i}"), slots))
            .collect();
        let mut world = Self {
            rng,
            config,
            now: Duration::ZERO,
            seq: 0,
            queue: BTreeMap::new(),
            workers,
            coordinator: None,
            store_path,
            sim_db,
            job_id,
            outages: 0,
            slow_answer: None,
            next_rpc: 0,
            checks: Checks::default(),
            stats: Stats::default(),
            verbose,
            digest: 0xcbf2_9ce4_8422_2325,
            schedule,
        };
        world.at(Duration::ZERO, Ev::CoordinatorUp);
        for w in 0..world.workers.len() {
            world.at(Duration::ZERO, Ev::WorkerUp(w));
        }
        world.at(PROBE, Ev::Probe);
        for (at, f) in world.schedule.faults.clone() {
            world.at(at, Ev::Fault(f));
        }
        world
    }

    /// Schedules `ev` at `at`, after the events already due then.
    pub fn at(&mut self, at: Duration, ev: Ev) {
        self.seq += 1;
        self.queue.insert((at, self.seq), ev);
    }

    pub fn after(&mut self, d: Duration, ev: Ev) {
        self.at(self.now + d, ev);
    }

    /// A message's time on the wire, or `None` if it is lost.
    fn wire(&mut self) -> Option<Duration> {
        let Network { drop, spike, .. } = self.schedule.network;
        if self.rng.random_bool(drop) {
            self.stats.count("message dropped");
            return None;
        }
        let mut d = Duration::from_micros(self.rng.random_range(200..2000));
        if self.rng.random_bool(spike) {
            self.stats.count("message delayed");
            d += Duration::from_millis(self.rng.random_range(50..3000));
        }
        Some(d)
    }

    /// Sends a worker's request (lost, late, or twice, as the network has it); a slow
    /// answer is held up past its lease's deadline.
    pub fn send(&mut self, from: Caller, req: Req) {
        let slow = match (&req, self.slow_answer) {
            (Req::Complete(_), Some(late)) => {
                self.slow_answer = None;
                self.stats.count("answer held past its lease");
                Some(self.config.scheduler.lease_ttl + late)
            }
            _ => None,
        };
        if let Some(d) = slow {
            self.after(d, Ev::ToCoordinator(from, req));
            return;
        }
        if let Some(d) = self.wire() {
            self.after(d, Ev::ToCoordinator(from, req.clone()));
        }
        if self.rng.random_bool(self.schedule.network.duplicate)
            && let Some(d) = self.wire()
        {
            self.stats.count("request duplicated");
            self.after(d, Ev::ToCoordinator(from, req));
        }
    }

    fn answer(&mut self, to: Caller, resp: Result<Resp, Code>) {
        if let Some(d) = self.wire() {
            self.after(d, Ev::ToWorker(to, resp));
        }
    }

    /// One life of the coordinator (and the time before it starts, after a crash), on the
    /// runtime this runs on: until the coordinator crashes, the job ends, or an invariant
    /// fails.
    pub async fn life(&mut self) -> Stop {
        let base = tokio::time::Instant::now();
        let t0 = self.now;
        let (tx, mut rx) = mpsc::unbounded_channel();
        loop {
            if let Some(v) = self.checks.violation.take() {
                return Stop::Violation(v);
            }
            let (at, seq) = *self.queue.first_key_value().expect("the probe is due").0;
            tokio::select! {
                biased;
                Some(reply) = rx.recv() => {
                    self.now = t0 + base.elapsed();
                    self.replied(reply);
                }
                () = tokio::time::sleep_until(base + (at - t0)) => {
                    self.now = at;
                    let ev = self.queue.remove(&(at, seq)).expect("first");
                    if let Some(stop) = self.event(ev, &tx) {
                        return stop;
                    }
                }
            }
        }
    }

    fn note(&mut self, ev: &Ev) {
        let mut h = self.digest;
        let words = [
            self.now.as_nanos() as u64,
            ev.worker().map_or(u64::MAX, |w| w as u64),
        ];
        for b in words
            .iter()
            .flat_map(|w| w.to_le_bytes())
            .chain(ev.name().bytes())
        {
            h = (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
        }
        self.digest = h;
        if self.verbose {
            eprintln!(
                "{:>10.4} s  {:<28} {}",
                self.now.as_secs_f64(),
                ev.name(),
                ev.worker().map_or(String::new(), |w| format!("worker {w}"))
            );
        }
    }

    fn event(&mut self, ev: Ev, replies: &mpsc::UnboundedSender<Reply>) -> Option<Stop> {
        if let Some(w) = ev.worker() {
            let until = self.workers[w].paused_until;
            if self.now < until {
                self.at(until, ev); // the worker is stopped: it takes this when it goes on
                return None;
            }
        }
        self.note(&ev);
        match ev {
            Ev::Fault(f) => return self.fault(f),
            Ev::CoordinatorUp => self.coordinator_up(replies),
            Ev::StoreBack => {
                self.outages -= 1;
                self.set_store_failing(self.outages > 0);
            }
            Ev::WorkerUp(w) => self.worker_up(w),
            Ev::Wake(w, life, wake) => {
                if self.workers[w].life == life {
                    self.wake(w, wake);
                }
            }
            Ev::ToCoordinator(from, req) => self.call(from, req),
            Ev::ToWorker(to, resp) => {
                if self.workers[to.worker].life == to.life {
                    self.answered(to, resp);
                }
            }
            Ev::Probe => return self.probe(),
        }
        None
    }

    fn fault(&mut self, f: Fault) -> Option<Stop> {
        self.stats.count(f.kind());
        match f {
            Fault::WorkerCrash { worker, down } => {
                self.workers[worker].crash();
                self.after(down, Ev::WorkerUp(worker));
            }
            Fault::WorkerHang { worker, pause } => {
                let w = &mut self.workers[worker];
                w.paused_until = w.paused_until.max(self.now + pause);
            }
            Fault::CoordinatorCrash { down } => {
                if let Some(c) = self.coordinator.take() {
                    self.stats.store_write_failures += c
                        .farm
                        .store_write_failures
                        .load(std::sync::atomic::Ordering::Relaxed);
                    self.after(down, Ev::CoordinatorUp);
                    return Some(Stop::Crashed);
                }
            }
            Fault::StoreFails { outage } => {
                self.outages += 1;
                self.set_store_failing(true);
                self.after(outage, Ev::StoreBack);
            }
            Fault::SlowAnswer { late } => self.slow_answer = Some(late),
        }
        None
    }

    fn set_store_failing(&mut self, failing: bool) {
        self.sim_db
            .execute("UPDATE sim_fail SET fail = ?1", [failing])
            .expect("the simulation's own write");
    }

    fn coordinator_up(&mut self, replies: &mpsc::UnboundedSender<Reply>) {
        let store = Store::open(&self.store_path).expect("the store opens again");
        let farm = Farm::start(store, self.config);
        self.coordinator = Some(Coordinator {
            service: Arc::new(Workers { farm: farm.clone() }),
            farm,
            replies: replies.clone(),
        });
    }

    /// A request arrives: the coordinator serves it on a task of its own (a lease may wait
    /// for work), or, while it is down, the worker's connection is refused.
    fn call(&mut self, from: Caller, req: Req) {
        let Some(c) = &self.coordinator else {
            self.answer(from, Err(Code::Unavailable));
            return;
        };
        let (service, replies, at) = (c.service.clone(), c.replies.clone(), self.now);
        tokio::spawn(async move {
            let resp = match req.clone() {
                Req::Register(r) => service
                    .register(Request::new(r))
                    .await
                    .map(|r| Resp::Register(r.into_inner())),
                Req::Lease(r) => service
                    .lease(Request::new(r))
                    .await
                    .map(|r| Resp::Lease(r.into_inner())),
                Req::Heartbeat(r) => service
                    .heartbeat(Request::new(r))
                    .await
                    .map(|r| Resp::Heartbeat(r.into_inner())),
                Req::Complete(r) => service
                    .complete(Request::new(r))
                    .await
                    .map(|r| Resp::Complete(r.into_inner())),
            };
            let _ = replies.send(Reply {
                from,
                at,
                req,
                resp: resp.map_err(|s| s.code()),
            });
        });
    }

    /// The coordinator answered: what it said is checked, and the answer goes back.
    fn replied(&mut self, r: Reply) {
        if let Ok(resp) = &r.resp {
            let ttl = self.config.scheduler.lease_ttl;
            self.checks
                .coordinator_said(&r.req, resp, r.at, self.now, ttl);
        }
        self.answer(r.from, r.resp);
    }

    fn probe(&mut self) -> Option<Stop> {
        if self.now > TIME_LIMIT {
            return Some(Stop::Violation(format!(
                "the job has not ended after {TIME_LIMIT:?} of simulated time"
            )));
        }
        self.after(PROBE, Ev::Probe);
        let c = self.coordinator.as_ref()?;
        // Read on the simulation's connection: the job's state alone, not its whole row.
        let (state, error): (String, String) = self
            .sim_db
            .query_row(
                "SELECT state, error FROM jobs WHERE id = ?1",
                [&self.job_id],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .expect("the job's row");
        match JobState::parse(&state).expect("a state") {
            JobState::Done => {
                self.stats.store_write_failures += c
                    .farm
                    .store_write_failures
                    .load(std::sync::atomic::Ordering::Relaxed);
                Some(Stop::JobEnded)
            }
            JobState::Queued | JobState::Running => None,
            other => Some(Stop::Violation(format!(
                "the job ended {}: {error}",
                other.as_str()
            ))),
        }
    }

    /// The farm's count of tasks queued or running, once the job is done.
    pub fn tasks_left(&self) -> usize {
        self.coordinator.as_ref().map_or(0, |c| {
            let s = c.farm.scheduler.snapshot();
            s.queued + s.running
        })
    }

    pub fn rpc(&mut self) -> u64 {
        self.next_rpc += 1;
        self.next_rpc
    }
}
