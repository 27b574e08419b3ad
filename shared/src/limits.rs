//! Every named limit of the farm and of a job, in one place: message and input sizes, the
//! default caps of a job, task sizes, and the timeouts of coordinator and worker. The
//! settings structs (`JobLimits`, the coordinator's `FarmConfig` and `SchedulerConfig`, the
//! worker's `WorkerConfig`) take their defaults from here; command-line flags override
//! some of them.

use std::time::Duration;

use crate::job::JobLimits;

// ---- Sizes of messages and inputs ----

/// Largest gRPC message, either way, on every channel (coordinator, worker, client).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// Largest job spec a coordinator accepts, recordings aside, bytes.
pub const MAX_SPEC_BYTES: usize = 64 << 10;
/// Largest targets CSV (and, apart, the sum of the recordings in a spec), bytes.
pub const MAX_TARGETS_BYTES: usize = 16 << 20;
/// Largest parameter file (`truth`), bytes: the 72 parameters with comments take about 4 KiB.
pub const MAX_TRUTH_BYTES: usize = 64 << 10;
/// Largest |value| of a sample of a targets CSV or a recording, in the model's units (ml/s,
/// mmHg; a velocity once turned into a flow): far beyond any measurement, and small enough
/// that no sum of the samples can overflow.
pub const MAX_SAMPLE_MAGNITUDE: f64 = 1e9;
/// Most steps of a recording's median spacing that its span may hold per sample: the beat
/// analysis puts the samples on that grid, so a gap (a sample hours after the others) would
/// make it of billions of points. A few missing samples are far within it.
pub const MAX_RECORDING_STEPS_PER_SAMPLE: usize = 4;
/// Longest error message a coordinator sends back, characters (each line of it at most
/// `files::MAX_EXCERPT`): an error quotes only a short excerpt of the caller's own data.
pub const MAX_ERROR_CHARS: usize = 2000;
/// Most threads a job may ask for (`threads`); `fetalfarm run` also caps it at the
/// machine's cores.
pub const MAX_THREADS: usize = 1024;
/// Tasks a worker may run at once.
pub const MAX_WORKER_SLOTS: u32 = 1024;
/// Longest worker name, bytes.
pub const MAX_WORKER_NAME_BYTES: usize = 200;
/// Longest version string a worker sends, bytes.
pub const MAX_VERSION_BYTES: usize = 64;
/// Longest worker id a re-registering worker sends, bytes.
pub const MAX_WORKER_ID_BYTES: usize = 300;
/// Most running tasks a worker may list.
pub const MAX_RUNNING_LISTED: usize = 4096;
/// Longest job id, bytes.
pub const MAX_JOB_ID_BYTES: usize = 64;
/// Longest task id a worker sends back, bytes.
pub const MAX_TASK_ID_BYTES: usize = 300;
/// Longest failure message a worker sends that the coordinator keeps, characters.
pub const MAX_FAILURE_CHARS: usize = 2000;
/// Most jobs one `List` (and `/api/jobs`) answers with: the newest the caller may see.
pub const MAX_JOBS_LISTED: usize = 1000;
/// Longest blob hash, bytes.
pub const MAX_HASH_BYTES: usize = 128;
/// Most tasks in one lease.
pub const MAX_TASKS_PER_LEASE: usize = 64;

// ---- What one job may ask ----

/// The default caps of one job (a coordinator's flags and `fetalfarm run` may change
/// them).
pub const JOB: JobLimits = JobLimits {
    max_guesses: 1000,
    max_forward_runs: 200_000_000,
    max_memory_bytes: 4 << 30,
    max_psi_block: 2000,
    max_psi_budget: 2_000_000,
    max_psi_candidates: 50,
    max_lm_iterations: 10_000,
    max_cycles: 200,
    min_dt: 1e-5,
    max_enkf_members: 20_000,
    max_enkf_cycles: 200,
};
/// EnKF members any EnKF configuration may have (the farm's cap, [`JOB`], is lower).
pub const ENKF_MEMBERS: usize = 100_000;
/// EnKF cycles any EnKF configuration may have.
pub const ENKF_CYCLES: usize = 1000;

// ---- Task sizes ----

/// Parameter vectors per evaluation task (a PSI block's piece, LM's runs), by default.
pub const PIECE_RUNS: usize = 50;

// ---- Timeouts and retries of the coordinator ----

/// A lease not renewed for this long is lost.
pub const LEASE_TTL: Duration = Duration::from_secs(10);
/// How often workers heartbeat.
pub const HEARTBEAT_INTERVAL: Duration = Duration::from_secs(2);
/// Infrastructure failures tolerated per task.
pub const TASK_ATTEMPTS: u32 = 3;
/// A task running this many times the median of its kind is started again elsewhere.
pub const SPECULATION_FACTOR: f64 = 4.0;
/// No worker for this long while work waits: a warning.
pub const NO_WORKER_GRACE: Duration = Duration::from_secs(60);
/// Restarts of a job's drivers after infrastructure failures before it is parked.
pub const DRIVER_RESTARTS: u32 = 3;
/// Wait before the n-th restart: n times this.
pub const RESTART_DELAY: Duration = Duration::from_secs(2);
/// Longest wait between two tries of a failed store write.
pub const STORE_RETRY_MAX: Duration = Duration::from_secs(5);
/// Longest wait for a result to be stored before the worker's report is answered.
pub const ACK_WAIT: Duration = Duration::from_secs(20);
/// Longest wait of a lease for work.
pub const MAX_LEASE_WAIT: Duration = Duration::from_secs(30);

// ---- Timeouts of the worker ----

/// Every call but a lease's wait ends within this.
pub const RPC_DEADLINE: Duration = Duration::from_secs(30);
/// Connecting to the coordinator.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a worker's lease waits for work before it asks again.
pub const LEASE_WAIT: Duration = Duration::from_secs(1);
/// On shutdown, how long running tasks may take before they are handed back.
pub const DRAIN_TIMEOUT: Duration = Duration::from_secs(60);
