//! `serve`, `submit`, `watch`, `results`, `cancel`, `delete`, `jobs`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use fetalfarm_coordinator::client;
use fetalfarm_coordinator::farm::FarmConfig;
use fetalfarm_coordinator::farm::auth::{Tokens, token_from_env};
use fetalfarm_coordinator::farm::driver::{DEFAULT_INTEGRITY_CHECK, DEFAULT_MAX_RUNNING_JOBS};
use fetalfarm_coordinator::farm::service::{
    DEFAULT_MAX_WATCH_STREAMS_PER_CONNECTION, DEFAULT_MAX_WATCH_STREAMS_PER_USER, WatchCaps,
};
use fetalfarm_coordinator::server::{ServeConfig, start};
use fetalfarm_proto::v1 as pb;
use fetalfarm_shared::limits;
use fetalfarm_worker::shutdown_signal;

use super::run::JobArgs;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Address to serve gRPC on.
    #[arg(long, default_value = "127.0.0.1:7070")]
    listen: SocketAddr,
    /// The job store (SQLite; created if no file is there, refused if the file is not a
    /// store). Restarting on the same file resumes every unfinished job. One coordinator per
    /// store: a second one on it is refused (the lock is `PATH.lock`).
    #[arg(long, value_name = "PATH", default_value = "fetalfarm.db")]
    db: PathBuf,
    /// Prometheus metrics address (`/metrics` and `/healthz` only).
    #[arg(long, value_name = "ADDR")]
    metrics: Option<SocketAddr>,
    /// Web page address: the jobs, each job's progress, fits and files, the workers, the
    /// JSON API behind them, `/metrics` and `/healthz`. Asks for the client token.
    #[arg(long, value_name = "ADDR")]
    http: Option<SocketAddr>,
    /// TLS certificate chain (PEM); with --tls-key.
    #[arg(long, value_name = "FILE.pem", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, value_name = "FILE.pem", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Serve off loopback without TLS (tokens and jobs cross the network in plain text):
    /// only on a private network you trust.
    #[arg(long)]
    insecure: bool,
    /// The tokens file (TOML): each token's user and role (researcher, admin, worker); see
    /// docs/FARM.md. Without it, FETALFARM_WORKER_TOKEN and FETALFARM_CLIENT_TOKEN are the
    /// tokens of one user.
    #[arg(long, value_name = "FILE")]
    tokens: Option<PathBuf>,
    /// Jobs one user may have queued or running at once (0: no quota).
    #[arg(long, default_value_t = DEFAULT_MAX_RUNNING_JOBS)]
    max_running_jobs: usize,
    /// Watch streams (`fetalfarm watch`, `submit --wait`) one user may have open at once,
    /// over all their connections (0: no cap).
    #[arg(long, default_value_t = DEFAULT_MAX_WATCH_STREAMS_PER_USER)]
    max_watch_streams_per_user: usize,
    /// Watch streams one client connection may have open at once (0: no cap).
    #[arg(long, default_value_t = DEFAULT_MAX_WATCH_STREAMS_PER_CONNECTION)]
    max_watch_streams_per_connection: usize,
    /// Delete finished jobs (done, failed, cancelled) this many days after they finished
    /// (default: keep them until deleted).
    #[arg(long, value_name = "DAYS")]
    retention_days: Option<f64>,
    /// Seconds a lease lasts without a heartbeat.
    #[arg(long, default_value_t = limits::LEASE_TTL.as_secs_f64())]
    lease_ttl: f64,
    /// Seconds with no worker alive while work waits before the coordinator warns (the work
    /// keeps waiting for workers).
    #[arg(long, default_value_t = limits::NO_WORKER_GRACE.as_secs_f64())]
    no_worker_grace: f64,
    /// A task running this many times its kind's median time is started again elsewhere.
    #[arg(long, default_value_t = limits::SPECULATION_FACTOR)]
    speculation_factor: f64,
    /// Parameter vectors per evaluation task.
    #[arg(long, default_value_t = limits::PIECE_RUNS)]
    piece: usize,
    /// Minutes between checks of the store for damage (`PRAGMA quick_check`) while serving;
    /// it is also checked at the start (0: only then).
    #[arg(long, value_name = "MINUTES", default_value_t = DEFAULT_INTEGRITY_CHECK.as_secs_f64() / 60.0)]
    integrity_check_minutes: f64,
}

fn secs(v: f64, name: &str) -> anyhow::Result<Duration> {
    anyhow::ensure!(
        v.is_finite() && v > 0.0,
        "--{name} must be a positive number of seconds"
    );
    Ok(Duration::from_secs_f64(v))
}

pub fn serve(a: ServeArgs) -> anyhow::Result<()> {
    let mut farm = FarmConfig::default();
    farm.scheduler.lease_ttl = secs(a.lease_ttl, "lease-ttl")?;
    farm.scheduler.heartbeat_interval =
        (farm.scheduler.lease_ttl / 4).max(Duration::from_millis(50));
    farm.scheduler.no_worker_grace = secs(a.no_worker_grace, "no-worker-grace")?;
    anyhow::ensure!(
        a.speculation_factor > 1.0,
        "--speculation-factor must be above 1"
    );
    farm.scheduler.speculation_factor = a.speculation_factor;
    anyhow::ensure!(a.piece >= 1, "--piece must be at least 1");
    farm.piece = a.piece;
    farm.max_running_jobs = (a.max_running_jobs > 0).then_some(a.max_running_jobs);
    if let Some(d) = a.retention_days {
        farm.retention = Some(secs(d * 86_400.0, "retention-days")?);
    }
    farm.integrity_check = if a.integrity_check_minutes == 0.0 {
        None
    } else {
        Some(secs(
            a.integrity_check_minutes * 60.0,
            "integrity-check-minutes",
        )?)
    };
    let tokens = match &a.tokens {
        Some(p) => Some(Tokens::from_file(p)?),
        None => None,
    };
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => Some((
            std::fs::read(c).map_err(|e| anyhow::anyhow!("{}: {e}", c.display()))?,
            std::fs::read(k).map_err(|e| anyhow::anyhow!("{}: {e}", k.display()))?,
        )),
        _ => None,
    };
    let client_token = token_from_env("FETALFARM_CLIENT_TOKEN").map_err(anyhow::Error::msg)?;
    let cfg = ServeConfig {
        listen: a.listen,
        db: a.db,
        worker_token: token_from_env("FETALFARM_WORKER_TOKEN").map_err(anyhow::Error::msg)?,
        http_token: client_token.clone(),
        client_token,
        tokens,
        tls,
        insecure: a.insecure,
        metrics: a.metrics,
        http: a.http,
        watch: WatchCaps {
            per_user: a.max_watch_streams_per_user,
            per_connection: a.max_watch_streams_per_connection,
        },
        farm,
    };
    let scheme = if cfg.tls.is_some() { "https" } else { "http" };
    tokio::runtime::Runtime::new()?.block_on(async move {
        let running = start(cfg, shutdown_signal()).await?;
        eprintln!("fetalfarm coordinator on {}", running.addr);
        if let Some(m) = running.metrics_addr {
            eprintln!("metrics on {scheme}://{m}/metrics");
        }
        if let Some(h) = running.http_addr {
            eprintln!("web page on {scheme}://{h}/");
        }
        running.server.await??;
        Ok(())
    })
}

/// Where the coordinator is and how to reach it.
#[derive(Debug, clap::Args, Clone)]
pub struct Remote {
    /// The coordinator (FETALFARM_COORDINATOR); the client token is read from
    /// FETALFARM_CLIENT_TOKEN (or the file named by FETALFARM_CLIENT_TOKEN_FILE).
    #[arg(
        long,
        env = "FETALFARM_COORDINATOR",
        default_value = "http://127.0.0.1:7070"
    )]
    coordinator: String,
    /// CA certificate (PEM) to trust for an https:// coordinator.
    #[arg(long, value_name = "FILE.pem")]
    ca: Option<PathBuf>,
}

impl Remote {
    async fn connect(&self) -> anyhow::Result<client::Client> {
        let token = token_from_env("FETALFARM_CLIENT_TOKEN").map_err(anyhow::Error::msg)?;
        let ca = match &self.ca {
            Some(p) => Some(std::fs::read(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?),
            None => None,
        };
        client::connect(&self.coordinator, token.as_deref(), ca.as_deref()).await
    }
}

#[derive(Debug, clap::Args)]
pub struct SubmitArgs {
    #[command(flatten)]
    remote: Remote,
    #[command(flatten)]
    job: JobArgs,
    /// Wait for the job to end, with progress bars.
    #[arg(long)]
    wait: bool,
    /// With --wait: write the results here.
    #[arg(long, value_name = "DIR", requires = "wait")]
    out: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct JobIdArgs {
    #[command(flatten)]
    remote: Remote,
    /// The job id (see `fetalfarm jobs`).
    job: String,
}

#[derive(Debug, clap::Args)]
pub struct ResultsArgs {
    #[command(flatten)]
    remote: Remote,
    job: String,
    /// Output directory.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct JobsArgs {
    #[command(flatten)]
    remote: Remote,
}

fn rt() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?)
}

pub fn submit(a: SubmitArgs) -> anyhow::Result<()> {
    let spec = a.job.spec()?;
    rt()?.block_on(async move {
        let mut c = a.remote.connect().await?;
        let id = client::submit(&mut c, &spec).await?;
        println!("{id}");
        if a.wait {
            let st = client::watch(&mut c, &id, false).await?;
            eprintln!("{}", client::status_line(&st));
            anyhow::ensure!(
                st.state == pb::JobState::Done as i32,
                "the job did not finish"
            );
            if let Some(out) = a.out {
                let study = client::results(&mut c, &id, &out).await?;
                for line in client::summary(&study) {
                    eprintln!("{line}");
                }
                eprintln!("wrote {}", out.join("report.md").display());
            }
        }
        Ok(())
    })
}

pub fn watch(a: JobIdArgs) -> anyhow::Result<()> {
    rt()?.block_on(async move {
        let mut c = a.remote.connect().await?;
        let st = client::watch(&mut c, &a.job, false).await?;
        println!("{}", client::status_line(&st));
        Ok(())
    })
}

pub fn results(a: ResultsArgs) -> anyhow::Result<()> {
    rt()?.block_on(async move {
        let mut c = a.remote.connect().await?;
        let study = client::results(&mut c, &a.job, &a.out).await?;
        for line in client::summary(&study) {
            eprintln!("{line}");
        }
        println!("wrote {}", a.out.join("report.md").display());
        Ok(())
    })
}

pub fn cancel(a: JobIdArgs) -> anyhow::Result<()> {
    rt()?.block_on(async move {
        let mut c = a.remote.connect().await?;
        let st = c
            .cancel(pb::JobRef { job_id: a.job })
            .await
            .map_err(|s| anyhow::anyhow!("{}", s.message()))?
            .into_inner();
        println!("{}", client::status_line(&st));
        Ok(())
    })
}

pub fn delete(a: JobIdArgs) -> anyhow::Result<()> {
    rt()?.block_on(async move {
        let mut c = a.remote.connect().await?;
        let r = c
            .delete(pb::JobRef { job_id: a.job })
            .await
            .map_err(|s| anyhow::anyhow!("{}", s.message()))?
            .into_inner();
        println!("deleted {}", r.job_id);
        Ok(())
    })
}

pub fn jobs(a: JobsArgs) -> anyhow::Result<()> {
    rt()?.block_on(async move {
        let mut c = a.remote.connect().await?;
        let l = c
            .list(pb::ListRequest {})
            .await
            .map_err(|s| anyhow::anyhow!("{}", s.message()))?
            .into_inner();
        for line in job_lines(&l.jobs) {
            println!("{line}");
        }
        Ok(())
    })
}

/// The `jobs` listing: each job's status line with its owner after the id, in a column as
/// wide as the longest owner (an admin sees every user's jobs, and must tell them apart).
fn job_lines(jobs: &[pb::JobStatus]) -> Vec<String> {
    let width = jobs.iter().map(|j| j.owner.len()).max().unwrap_or(0);
    jobs.iter()
        .map(|j| {
            let line = client::status_line(j);
            // The status line starts with the id; the owner goes right after it.
            let rest = line.strip_prefix(j.job_id.as_str()).unwrap_or(&line);
            format!("{}  {:<width$}{rest}", j.job_id, j.owner)
        })
        .collect()
}
