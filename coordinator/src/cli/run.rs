use std::path::{Path, PathBuf};
use std::time::Duration;

use fetalfarm_coordinator::client;
use fetalfarm_coordinator::farm::FarmConfig;
use fetalfarm_coordinator::farm::store::Store;
use fetalfarm_coordinator::server::{Running, ServeConfig, start};
use fetalfarm_proto::v1 as pb;
use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_worker::WorkerConfig;

/// The job flags; each overrides the same field of `--job FILE.toml`.
#[derive(Debug, clap::Args, Clone, Default)]
pub struct JobArgs {
    /// Job file (TOML) with any of the fields below, and PSI/LM settings.
    #[arg(long, value_name = "FILE.toml")]
    pub job: Option<PathBuf>,
    /// Observation set: A (all 59 tracings), B (15) or C (6).
    #[arg(long)]
    pub case: Option<String>,
    /// Parameter file of the synthetic patient (default: the reference fetus).
    #[arg(long, value_name = "FILE.toml")]
    pub truth: Option<PathBuf>,
    /// Measured tracings (CSV in the `simulate` format) instead of a synthetic patient.
    #[arg(long, value_name = "FILE.csv")]
    pub targets: Option<PathBuf>,
    /// psi, psi+lm, enkf or enkf+lm.
    #[arg(long)]
    pub method: Option<String>,
    /// l2 or fft.
    #[arg(long)]
    pub metric: Option<String>,
    /// Number of initial guesses.
    #[arg(long)]
    pub guesses: Option<u32>,
    /// Seed of every random draw.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Relative noise added to the targets.
    #[arg(long)]
    pub noise: Option<f64>,
    /// Observation noise σ of every tracing, relative to its largest |value| (0.02: 2%).
    /// Makes the objective a negative log-likelihood and turns on the default prior.
    #[arg(long, value_name = "S")]
    pub sigma: Option<f64>,
    /// The prior: `default` (log-normal around the reference fetus, sd 0.5 log units) or
    /// `none` (plain least squares); a `[prior]` table in the job file sets it per parameter.
    #[arg(long, value_name = "default|none")]
    pub prior: Option<String>,
    /// The patient's heart rate, bpm (default: the paper's 0.43 s cycle).
    #[arg(long, value_name = "BPM")]
    pub heart_rate: Option<f64>,
    /// periodic (the periodic orbit, the default) or paper (the paper's scheme);
    /// docs/MODEL.md "Solvers".
    #[arg(long, value_name = "paper|periodic")]
    pub solver: Option<String>,
    /// PSI forward runs per guess.
    #[arg(long, value_name = "RUNS")]
    pub psi_budget: Option<usize>,
    /// LM iterations (Jacobians) per guess.
    #[arg(long, value_name = "N")]
    pub lm_iterations: Option<usize>,
    /// EnKF ensemble members.
    #[arg(long, value_name = "N")]
    pub enkf_members: Option<usize>,
    /// EnKF: cycles of the target assimilated.
    #[arg(long, value_name = "N")]
    pub enkf_cycles: Option<usize>,
}

impl JobArgs {
    /// The job: the file's fields, overridden by the flags given.
    pub fn spec(&self) -> anyhow::Result<JobSpec> {
        let mut s = match &self.job {
            Some(p) => JobSpec::from_toml_file(p)?,
            None => JobSpec::default(),
        };
        if let Some(v) = &self.case {
            s.case = Some(v.clone());
        }
        if let Some(v) = &self.truth {
            s.truth = Some(v.clone());
        }
        if let Some(v) = &self.targets {
            s.targets = Some(v.clone());
        }
        if let Some(v) = &self.method {
            s.method = v.clone();
        }
        if let Some(v) = &self.metric {
            s.metric = v.clone();
        }
        if let Some(v) = self.guesses {
            s.guesses = v;
        }
        if let Some(v) = self.seed {
            s.seed = v;
        }
        if let Some(v) = self.noise {
            s.noise = v;
        }
        if let Some(v) = self.sigma {
            s.sigma = Some(fetalfarm_shared::fit::recordings::SigmaSpec::Level(v));
        }
        if let Some(v) = &self.prior {
            s.prior = Some(fetalfarm_shared::fit::prior::PriorSpec::Named(v.clone()));
        }
        if let Some(v) = self.heart_rate {
            s.heart_rate = Some(v);
        }
        if let Some(v) = &self.solver {
            s.solver = v.clone();
        }
        if let Some(v) = self.psi_budget {
            s.psi.budget = v;
        }
        if let Some(v) = self.lm_iterations {
            s.lm.max_iterations = v;
        }
        if let Some(v) = self.enkf_members {
            s.enkf.members = v;
        }
        if let Some(v) = self.enkf_cycles {
            s.enkf.cycles = v;
        }
        Ok(s)
    }
}

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    job: JobArgs,
    /// Local threads (default: all cores; results do not depend on it).
    #[arg(long)]
    threads: Option<usize>,
    /// Serve the web page of the job here while it runs (loopback: open; elsewhere: asks for
    /// FETALFARM_CLIENT_TOKEN, and --insecure since it is plain text). Afterwards,
    /// `fetalfarm serve --db DIR/fetalfarm.db --http ADDR` shows it again.
    #[arg(long, value_name = "ADDR")]
    http: Option<std::net::SocketAddr>,
    /// With --http off loopback: serve the page in plain text, on a network you trust.
    #[arg(long, requires = "http")]
    insecure: bool,
    /// Output directory (created if need be). Its `fetalfarm.db` keeps the job: run the same
    /// command again after a crash and it resumes where it stopped.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

fn random_token() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    h.write_u32(std::process::id());
    format!(
        "{:016x}{:016x}",
        h.finish(),
        std::collections::hash_map::RandomState::new()
            .build_hasher()
            .finish()
    )
}

/// `fetalfarm run`: the coordinator and a worker with the local threads, in this process
/// (over loopback gRPC, exactly the farm's code), the job kept in `DIR/fetalfarm.db`.
pub fn run(a: Args) -> anyhow::Result<()> {
    let local = prepare(&a)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let farm = LocalFarm::start(&a, local.db, local.http_token, local.threads).await?;
        let outcome = farm.follow(local.resume, local.request, &a.out).await;
        farm.stop().await;
        outcome
    })
}

/// A `fetalfarm run` checked before anything starts.
struct Prepared {
    threads: usize,
    /// The token the web page asks for (off loopback).
    http_token: Option<String>,
    db: PathBuf,
    request: pb::SubmitRequest,
    /// The id of a job of the same spec left unfinished in the directory: resumed, not
    /// repeated.
    resume: Option<String>,
}

/// Resolves the job (refusing a bad one, naming the field), creates the output directory
/// and looks there for the same job left unfinished.
fn prepare(a: &Args) -> anyhow::Result<Prepared> {
    let mut spec = a.job.spec()?;
    if let Some(t) = a.threads {
        anyhow::ensure!(t >= 1, "--threads must be at least 1");
        spec.threads = Some(t);
    }
    let job = spec.resolve()?;
    // More threads than cores only adds contention (results never depend on the count).
    let cores = LocalEvaluator::default_threads();
    let threads = match spec.threads {
        Some(t) if t > cores => {
            eprintln!("threads: {t} asked, capped at this machine's {cores} cores");
            cores
        }
        t => t.unwrap_or(cores),
    };
    let http_token = match a.http {
        Some(_) => fetalfarm_coordinator::farm::auth::token_from_env("FETALFARM_CLIENT_TOKEN")
            .map_err(anyhow::Error::msg)?,
        None => None,
    };
    std::fs::create_dir_all(&a.out)?;
    let db = a.out.join("fetalfarm.db");
    let request = client::submit_request(&spec)?;
    // Refused at once if a coordinator (another `run`) holds the store; taken again by
    // the coordinator below.
    let lock = fetalfarm_coordinator::farm::lock::StoreLock::acquire(&db)?;
    let resume = Store::open(&db)?
        .unfinished_jobs()?
        .into_iter()
        .find(|j| j.job == job)
        .map(|j| j.id);
    drop(lock);
    eprintln!(
        "{}: {} guesses, {} observed tracings, {} threads{}",
        job.name,
        job.starts.len(),
        job.objective.targets.observed.len(),
        threads,
        if resume.is_some() { " (resuming)" } else { "" }
    );
    Ok(Prepared {
        threads,
        http_token,
        db,
        request,
        resume,
    })
}

/// The coordinator and its one worker, in this process, with fresh random tokens.
struct LocalFarm {
    server: Running,
    worker: tokio::task::JoinHandle<anyhow::Result<()>>,
    stop: tokio::sync::watch::Sender<bool>,
    url: String,
    client_token: String,
}

impl LocalFarm {
    async fn start(
        a: &Args,
        db: PathBuf,
        http_token: Option<String>,
        threads: usize,
    ) -> anyhow::Result<Self> {
        let (token, client_token) = (random_token(), random_token());
        let (stop, _) = tokio::sync::watch::channel(false);
        let mut farm_cfg = FarmConfig::default();
        farm_cfg.scheduler.heartbeat_interval = Duration::from_millis(500);
        let server = start(
            ServeConfig {
                listen: "127.0.0.1:0".parse().expect("an address"),
                db,
                worker_token: Some(token.clone()),
                client_token: Some(client_token.clone()),
                tokens: None,
                tls: None,
                insecure: a.insecure,
                metrics: None,
                http: a.http,
                http_token,
                watch: Default::default(),
                farm: farm_cfg,
            },
            stopped(&stop),
        )
        .await?;
        if let Some(h) = server.http_addr {
            eprintln!("web page on http://{h}/");
        }
        let url = format!("http://{}", server.addr);
        let mut wcfg = WorkerConfig::new(&url, threads);
        wcfg.threads = threads;
        wcfg.name = "local".into();
        wcfg.token = Some(token);
        wcfg.drain_timeout = Duration::from_secs(1);
        let worker = tokio::spawn(fetalfarm_worker::run(wcfg, stopped(&stop)));
        Ok(Self {
            server,
            worker,
            stop,
            url,
            client_token,
        })
    }

    /// Submits the job (or takes up the unfinished one), follows it to its end and writes
    /// its report into `out`.
    async fn follow(
        &self,
        resume: Option<String>,
        request: pb::SubmitRequest,
        out: &Path,
    ) -> anyhow::Result<()> {
        let mut c = client::connect(&self.url, Some(&self.client_token), None).await?;
        let id = match resume {
            Some(id) => id,
            None => {
                let r = c
                    .submit(request)
                    .await
                    .map_err(|s| anyhow::anyhow!("{}", s.message()))?;
                r.into_inner().job_id
            }
        };
        let status = client::watch(&mut c, &id, false).await?;
        if status.state != pb::JobState::Done as i32 {
            anyhow::bail!("the job ended {}", client::status_line(&status));
        }
        let study = client::results(&mut c, &id, out).await?;
        for line in client::summary(&study) {
            eprintln!("{line}");
        }
        println!(
            "wrote {} (wall time {:.1} s)",
            out.join("report.md").display(),
            study.wall_seconds
        );
        Ok(())
    }

    /// Stops the worker and the coordinator and waits for both.
    async fn stop(self) {
        self.stop.send_replace(true);
        let _ = self.worker.await;
        let _ = self.server.server.await;
    }
}

/// A future that ends when `stop` turns true (or is dropped).
fn stopped(stop: &tokio::sync::watch::Sender<bool>) -> impl Future<Output = ()> + use<> {
    let mut rx = stop.subscribe();
    async move {
        let _ = rx.wait_for(|v| *v).await;
    }
}
