//! `fetalfarm-worker`: a stateless worker for cluster operators.

use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use fetalfarm_worker::{WorkerConfig, run, shutdown_signal, token_from_env};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Pulls calibration tasks from a fetalfarm coordinator and runs them. The bearer token is
/// read from FETALFARM_WORKER_TOKEN (or the file named by FETALFARM_WORKER_TOKEN_FILE).
#[derive(Debug, Parser)]
#[command(name = "fetalfarm-worker", version, about)]
struct Args {
    /// The coordinator, e.g. http://coordinator:7070 (https:// for TLS).
    #[arg(long, env = "FETALFARM_COORDINATOR")]
    coordinator: String,
    /// Tasks run at once.
    #[arg(long, default_value_t = 1)]
    slots: usize,
    /// Threads per task (default: the cores divided by the slots).
    #[arg(long)]
    threads: Option<usize>,
    /// Name shown by the coordinator (default: the host name).
    #[arg(long)]
    name: Option<String>,
    /// CA certificate (PEM) to trust for an https:// coordinator.
    #[arg(long, value_name = "FILE.pem")]
    ca: Option<PathBuf>,
    /// Serve the standard gRPC health service here (for readiness and liveness probes):
    /// SERVING while the worker takes tasks, NOT_SERVING once it drains.
    #[arg(long, value_name = "ADDR")]
    health: Option<std::net::SocketAddr>,
    /// On SIGTERM, seconds running tasks may take before they are handed back.
    #[arg(long, default_value_t = fetalfarm_shared::limits::DRAIN_TIMEOUT.as_secs())]
    drain_timeout: u64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let a = Args::parse();
    anyhow::ensure!(a.slots >= 1, "--slots must be at least 1");
    let mut cfg = WorkerConfig::new(&a.coordinator, a.slots);
    if let Some(t) = a.threads {
        anyhow::ensure!(t >= 1, "--threads must be at least 1");
        cfg.threads = t;
    }
    if let Some(n) = a.name {
        cfg.name = n;
    }
    cfg.token = token_from_env("FETALFARM_WORKER_TOKEN").map_err(anyhow::Error::msg)?;
    if let Some(ca) = &a.ca {
        cfg.ca_pem = Some(std::fs::read(ca).map_err(|e| anyhow::anyhow!("{}: {e}", ca.display()))?);
    }
    cfg.drain_timeout = Duration::from_secs(a.drain_timeout);
    let reporter = match a.health {
        Some(addr) => {
            let (reporter, service) = tonic_health::server::health_reporter();
            reporter
                .set_service_status("", tonic_health::ServingStatus::Serving)
                .await;
            let listener = tokio::net::TcpListener::bind(addr)
                .await
                .map_err(|e| anyhow::anyhow!("--health {addr}: {e}"))?;
            let incoming = tonic::transport::server::TcpIncoming::from(listener);
            tokio::spawn(
                tonic::transport::Server::builder()
                    .add_service(service)
                    .serve_with_incoming(incoming),
            );
            Some(reporter)
        }
        None => None,
    };
    run(cfg, async move {
        shutdown_signal().await;
        if let Some(r) = reporter {
            r.set_service_status("", tonic_health::ServingStatus::NotServing)
                .await;
        }
    })
    .await
}
