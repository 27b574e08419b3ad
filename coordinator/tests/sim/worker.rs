//! The simulated workers: the real worker's session (register, heartbeat on a timer, lease
//! while a slot is free, report each task, register again when the coordinator no longer
//! knows it, reconnect with backoff when an RPC fails) as a state machine of the world's
//! events. A task's answer is the stand-in objective of its parameter vectors.

use std::collections::{BTreeMap, HashMap};
use std::time::Duration;

use fetalfarm_coordinator::farm::service::VERSION;
use fetalfarm_proto::v1 as pb;
use fetalfarm_shared::NUM_PARAMS;
use fetalfarm_shared::limits;
use rand::Rng;
use tonic::Code;

use super::world::{Caller, Ev, Req, Resp, World};

/// The stand-in for a forward run: the objective of one parameter vector, the same bits on
/// every worker and in the reference run.
pub fn objective(p: &[f64]) -> f64 {
    p.iter()
        .enumerate()
        .map(|(i, x)| {
            let d = x.ln() - 0.01 * i as f64;
            d * d
        })
        .sum()
}

/// A worker's timers.
#[derive(Debug)]
pub enum Wake {
    /// Heartbeat of session `n`.
    Heartbeat(u32),
    Reconnect,
    /// The task's run is over.
    TaskDone(String, u32),
    /// The RPC's deadline.
    Deadline(u64),
    /// Send this report (of a task with these parameters) again, its `tries`-th time.
    Report(pb::CompleteRequest, Vec<u64>, u32),
}

impl Wake {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Heartbeat(_) => "heartbeat timer",
            Self::Reconnect => "reconnect",
            Self::TaskDone(..) => "task done",
            Self::Deadline(_) => "deadline",
            Self::Report(..) => "report again",
        }
    }
}

/// An RPC waiting for its answer.
enum Pending {
    Register,
    Lease,
    Heartbeat,
    /// A report, its task's parameters (the key of an acknowledged answer) and its tries.
    Complete(pb::CompleteRequest, Vec<u64>, u32),
}

pub struct SimWorker {
    name: String,
    slots: u32,
    /// The process: a crash starts a new life, and what was sent to the old one is lost.
    pub life: u32,
    up: bool,
    /// Stopped until then.
    pub paused_until: Duration,
    /// The id the coordinator gave it last.
    pub id: String,
    registered: bool,
    registering: bool,
    leasing: bool,
    beating: bool,
    /// Sessions so far (each has its heartbeat timer).
    session: u32,
    failures: u32,
    running: BTreeMap<(String, u32), pb::Task>,
    pending: HashMap<u64, Pending>,
}

impl SimWorker {
    pub fn new(name: String, slots: u32) -> Self {
        Self {
            name,
            slots,
            life: 0,
            up: false,
            paused_until: Duration::ZERO,
            id: String::new(),
            registered: false,
            registering: false,
            leasing: false,
            beating: false,
            session: 0,
            failures: 0,
            running: BTreeMap::new(),
            pending: HashMap::new(),
        }
    }

    /// The process dies: nothing of it is left.
    pub fn crash(&mut self) {
        let (name, slots, life) = (std::mem::take(&mut self.name), self.slots, self.life);
        *self = Self::new(name, slots);
        self.life = life + 1;
    }

    fn running_tasks(&self) -> Vec<pb::RunningTask> {
        self.running
            .keys()
            .map(|(task_id, attempt)| pb::RunningTask {
                task_id: task_id.clone(),
                attempt: *attempt,
            })
            .collect()
    }
}

/// The key of a task's answer: its parameter vectors, bit for bit.
fn key(task: &pb::Task) -> Vec<u64> {
    task.params.iter().map(|x| x.to_bits()).collect()
}

impl World {
    fn request(&mut self, w: usize, req: Req, pending: Pending) {
        let rpc = self.rpc();
        let life = self.workers[w].life;
        self.workers[w].pending.insert(rpc, pending);
        self.after(limits::RPC_DEADLINE, Ev::Wake(w, life, Wake::Deadline(rpc)));
        let from = Caller {
            worker: w,
            life,
            rpc,
        };
        self.send(from, req);
    }

    pub fn worker_up(&mut self, w: usize) {
        if self.workers[w].up {
            return;
        }
        self.workers[w].up = true;
        self.register(w);
    }

    fn register(&mut self, w: usize) {
        let me = &mut self.workers[w];
        if me.registering {
            return;
        }
        me.registering = true;
        let req = pb::RegisterRequest {
            name: me.name.clone(),
            slots: me.slots,
            version: VERSION.to_string(),
            previous_id: me.id.clone(),
            running: me.running_tasks(),
        };
        self.request(w, Req::Register(req), Pending::Register);
    }

    /// The session failed: reconnect after a backoff (0.2 s doubling to 10 s, ±50%).
    fn session_lost(&mut self, w: usize) {
        let me = &mut self.workers[w];
        me.registered = false;
        me.failures += 1;
        let base = (200u64 << me.failures.min(6)).min(10_000);
        let life = me.life;
        let d = Duration::from_millis(self.rng.random_range(base / 2..=base * 3 / 2));
        self.after(d, Ev::Wake(w, life, Wake::Reconnect));
    }

    fn try_lease(&mut self, w: usize) {
        let me = &mut self.workers[w];
        let free = me.slots as usize - me.running.len().min(me.slots as usize);
        if !me.registered || me.leasing || free == 0 {
            return;
        }
        me.leasing = true;
        let req = pb::LeaseRequest {
            worker_id: me.id.clone(),
            max_tasks: free as u32,
            wait_ms: limits::LEASE_WAIT.as_millis() as u64,
        };
        self.request(w, Req::Lease(req), Pending::Lease);
    }

    fn report(&mut self, w: usize, req: pb::CompleteRequest, key: Vec<u64>, tries: u32) {
        self.request(
            w,
            Req::Complete(req.clone()),
            Pending::Complete(req, key, tries),
        );
    }

    pub fn wake(&mut self, w: usize, wake: Wake) {
        let life = self.workers[w].life;
        match wake {
            Wake::Heartbeat(session) => {
                let me = &mut self.workers[w];
                if session != me.session || !me.registered {
                    return; // a timer of an ended session
                }
                if !me.beating {
                    me.beating = true;
                    let req = pb::HeartbeatRequest {
                        worker_id: me.id.clone(),
                        running: me.running_tasks(),
                    };
                    self.request(w, Req::Heartbeat(req), Pending::Heartbeat);
                }
                let every = self.config.scheduler.heartbeat_interval;
                self.after(every, Ev::Wake(w, life, Wake::Heartbeat(session)));
            }
            Wake::Reconnect => {
                if !self.workers[w].registered {
                    self.register(w);
                }
            }
            Wake::TaskDone(task_id, attempt) => {
                let Some(task) = self.workers[w].running.remove(&(task_id, attempt)) else {
                    return; // cancelled meanwhile
                };
                let outcome = self.run(&task);
                let req = pb::CompleteRequest {
                    worker_id: self.workers[w].id.clone(),
                    task_id: task.task_id.clone(),
                    attempt: task.attempt,
                    outcome: Some(outcome),
                };
                // The slot is free before the report goes, as in the real worker.
                self.report(w, req, key(&task), 1);
                self.try_lease(w);
            }
            Wake::Deadline(rpc) => {
                if let Some(p) = self.workers[w].pending.remove(&rpc) {
                    self.failed(w, p, Code::DeadlineExceeded);
                }
            }
            Wake::Report(req, key, tries) => self.report(w, req, key, tries),
        }
    }

    /// A task's answer: the stand-in objective of each parameter vector.
    fn run(&mut self, task: &pb::Task) -> pb::complete_request::Outcome {
        if task.kind != pb::TaskKind::Eval as i32 {
            self.checks.fail(format!(
                "a task of kind {} was leased: the simulated job is a PSI job",
                task.kind
            ));
        }
        let values = task.params.chunks(NUM_PARAMS).map(objective).collect();
        pb::complete_request::Outcome::Output(pb::TaskOutput {
            values,
            ..Default::default()
        })
    }

    /// An RPC failed (an error answer, or no answer by its deadline).
    fn failed(&mut self, w: usize, p: Pending, code: Code) {
        match p {
            Pending::Register => {
                self.workers[w].registering = false;
                self.session_lost(w);
            }
            Pending::Lease => {
                self.workers[w].leasing = false;
                self.session_lost(w);
            }
            Pending::Heartbeat => {
                self.workers[w].beating = false;
                self.session_lost(w);
            }
            // As the real worker: a report the coordinator could not take is sent again
            // (100 ms, doubling, 6 tries); one refused, or that timed out, is given up:
            // the lease will expire and the task run again.
            Pending::Complete(req, key, tries) => {
                if matches!(code, Code::Unavailable | Code::Unknown) && tries < 6 {
                    let life = self.workers[w].life;
                    let d = Duration::from_millis(100 << (tries - 1));
                    self.after(d, Ev::Wake(w, life, Wake::Report(req, key, tries + 1)));
                }
            }
        }
    }

    /// An answer of the coordinator reaches the worker.
    pub fn answered(&mut self, to: Caller, resp: Result<Resp, Code>) {
        let w = to.worker;
        let Some(p) = self.workers[w].pending.remove(&to.rpc) else {
            return; // its deadline passed: nobody waits for it
        };
        let resp = match resp {
            Ok(r) => r,
            Err(code) => return self.failed(w, p, code),
        };
        let life = self.workers[w].life;
        match (p, resp) {
            (Pending::Register, Resp::Register(r)) => {
                let me = &mut self.workers[w];
                me.registering = false;
                me.registered = true;
                me.failures = 0;
                me.beating = false;
                me.id = r.worker_id;
                me.session += 1;
                let session = me.session;
                let every = self.config.scheduler.heartbeat_interval;
                self.after(every, Ev::Wake(w, life, Wake::Heartbeat(session)));
                self.try_lease(w);
            }
            (Pending::Lease, Resp::Lease(r)) => {
                self.workers[w].leasing = false;
                if r.reregister {
                    self.workers[w].registered = false;
                    self.register(w);
                    return;
                }
                for task in r.tasks {
                    let run = if self.rng.random_bool(0.03) {
                        Duration::from_millis(self.rng.random_range(300..3000)) // a straggler
                    } else {
                        Duration::from_millis(self.rng.random_range(5..40))
                    };
                    let done = Wake::TaskDone(task.task_id.clone(), task.attempt);
                    self.workers[w]
                        .running
                        .insert((task.task_id.clone(), task.attempt), task);
                    self.after(run, Ev::Wake(w, life, done));
                }
                self.try_lease(w);
            }
            (Pending::Heartbeat, Resp::Heartbeat(r)) => {
                self.workers[w].beating = false;
                if r.reregister {
                    self.workers[w].registered = false;
                    self.register(w);
                    return;
                }
                for c in r.cancel {
                    self.workers[w].running.remove(&(c.task_id, c.attempt));
                }
                self.try_lease(w);
            }
            (Pending::Complete(req, key, _), Resp::Complete(r)) => {
                if r.accepted {
                    self.checks.acknowledged(key, &req.task_id, self.now);
                    self.stats.count("answer acknowledged");
                } else {
                    self.stats.count("answer not used");
                }
            }
            _ => self.checks.fail("an answer of another RPC's kind".into()),
        }
    }
}
