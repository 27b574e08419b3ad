//! Starting a coordinator: the gRPC services, health, the web page, metrics, tokens and TLS.

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use fetalfarm_proto::v1::client_service_server::ClientServiceServer;
use fetalfarm_proto::v1::worker_service_server::WorkerServiceServer;
use tokio::net::TcpListener;
use tonic::transport::{Identity, Server, ServerTlsConfig};

use crate::farm::auth::BearerAuth;
use crate::farm::service::{Clients, Workers};
use crate::farm::store::Store;
use crate::farm::{Farm, FarmConfig};
use crate::web;

/// Largest gRPC message accepted, bytes.
pub const MAX_MESSAGE: usize = fetalfarm_shared::limits::MAX_MESSAGE_BYTES;

/// How to serve.
#[derive(Clone)]
pub struct ServeConfig {
    pub listen: SocketAddr,
    pub db: PathBuf,
    pub worker_token: Option<String>,
    pub client_token: Option<String>,
    /// PEM certificate chain and key for TLS.
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
    /// Address of the Prometheus endpoint (`/metrics` and `/healthz` only).
    pub metrics: Option<SocketAddr>,
    /// Address of the web page (with its API, `/metrics` and `/healthz`).
    pub http: Option<SocketAddr>,
    /// The token the web page asks for (`fetalfarm serve`: the client token).
    pub http_token: Option<String>,
    pub farm: FarmConfig,
}

/// The tokens and the TLS key are never printed.
impl std::fmt::Debug for ServeConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let hidden = |t: &Option<String>| t.as_ref().map(|_| "<redacted>");
        f.debug_struct("ServeConfig")
            .field("listen", &self.listen)
            .field("db", &self.db)
            .field("worker_token", &hidden(&self.worker_token))
            .field("client_token", &hidden(&self.client_token))
            .field("tls", &self.tls.as_ref().map(|_| "<certificate and key>"))
            .field("metrics", &self.metrics)
            .field("http", &self.http)
            .field("http_token", &hidden(&self.http_token))
            .field("farm", &self.farm)
            .finish()
    }
}

/// Shortest token accepted.
pub const MIN_TOKEN_LEN: usize = 16;

/// Refuses a token that is empty, short, or one of the examples shipped in `deploy/`.
pub fn check_token(name: &str, token: &str) -> anyhow::Result<()> {
    if token.trim().is_empty() {
        anyhow::bail!("{name} is empty");
    }
    if token.len() < MIN_TOKEN_LEN {
        anyhow::bail!(
            "{name} is {} characters long: use at least {MIN_TOKEN_LEN} (e.g. `openssl rand -hex 16`)",
            token.len()
        );
    }
    if token.to_ascii_lowercase().starts_with("change-me") {
        anyhow::bail!("{name} is the example token of deploy/: set a secret of your own");
    }
    Ok(())
}

/// A started coordinator.
pub struct Running {
    pub addr: SocketAddr,
    pub metrics_addr: Option<SocketAddr>,
    pub http_addr: Option<SocketAddr>,
    pub farm: Arc<Farm>,
    pub server: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
}

/// Checks the settings, opens the store (resuming unfinished jobs), binds and serves until
/// `shutdown` resolves.
pub async fn start(
    cfg: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<Running> {
    if !cfg.listen.ip().is_loopback() && (cfg.worker_token.is_none() || cfg.client_token.is_none())
    {
        anyhow::bail!(
            "refusing to serve on {} without tokens: set FETALFARM_WORKER_TOKEN and FETALFARM_CLIENT_TOKEN (or listen on a loopback address)",
            cfg.listen
        );
    }
    for (name, t) in [
        ("FETALFARM_WORKER_TOKEN", &cfg.worker_token),
        ("FETALFARM_CLIENT_TOKEN", &cfg.client_token),
        ("the web page's token", &cfg.http_token),
    ] {
        if let Some(t) = t {
            check_token(name, t)?;
        }
    }
    if cfg.worker_token.is_none() || cfg.client_token.is_none() {
        tracing::warn!(
            listen = %cfg.listen,
            "serving without {}: anyone who can reach this loopback address may use it",
            match (&cfg.worker_token, &cfg.client_token) {
                (None, None) => "tokens",
                (None, Some(_)) => "a worker token",
                _ => "a client token",
            }
        );
    }
    if let Some(h) = cfg.http
        && !h.ip().is_loopback()
        && cfg.http_token.is_none()
    {
        anyhow::bail!(
            "refusing to serve the web page on {h} without a client token: set FETALFARM_CLIENT_TOKEN (or use a loopback address)"
        );
    }
    let store = Store::open(&cfg.db)
        .with_context(|| format!("opening the job store {}", cfg.db.display()))?;
    let farm = Farm::start(store, cfg.farm);
    let listener = TcpListener::bind(cfg.listen)
        .await
        .with_context(|| format!("binding {}", cfg.listen))?;
    let addr = listener.local_addr()?;
    // The HTTP listeners stop with the gRPC server.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stopped = move || {
        let mut rx = stop_rx.clone();
        async move {
            let _ = rx.wait_for(|v| *v).await;
        }
    };
    let shutdown = async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    };
    let metrics_addr = match cfg.metrics {
        Some(m) => {
            let l = TcpListener::bind(m)
                .await
                .with_context(|| format!("binding the metrics address {m}"))?;
            let a = l.local_addr()?;
            tokio::spawn(web::serve(l, web::metrics_router(farm.clone()), stopped()));
            Some(a)
        }
        None => None,
    };
    let http_addr = match cfg.http {
        Some(h) => {
            let l = TcpListener::bind(h)
                .await
                .with_context(|| format!("binding the web address {h}"))?;
            let a = l.local_addr()?;
            let router = web::router(
                farm.clone(),
                web::WebConfig {
                    client_token: cfg.http_token.clone(),
                },
            );
            tokio::spawn(web::serve(l, router, stopped()));
            tracing::info!(%a, "web page serving");
            Some(a)
        }
        None => None,
    };
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<WorkerServiceServer<Workers>>()
        .await;
    health_reporter
        .set_serving::<ClientServiceServer<Clients>>()
        .await;
    let workers = WorkerServiceServer::new(Workers { farm: farm.clone() })
        .max_decoding_message_size(MAX_MESSAGE)
        .max_encoding_message_size(MAX_MESSAGE);
    let clients = ClientServiceServer::new(Clients { farm: farm.clone() })
        .max_decoding_message_size(MAX_MESSAGE)
        .max_encoding_message_size(MAX_MESSAGE);
    let mut builder = Server::builder()
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(20)))
        .http2_keepalive_timeout(Some(std::time::Duration::from_secs(20)))
        .tcp_nodelay(true);
    if let Some((cert, key)) = &cfg.tls {
        builder = builder
            .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))
            .context("TLS settings")?;
    }
    let router = builder
        .add_service(health)
        .add_service(tonic::service::interceptor::InterceptedService::new(
            workers,
            BearerAuth::new(cfg.worker_token.clone()),
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            clients,
            BearerAuth::new(cfg.client_token.clone()),
        ));
    // Nagle off on every accepted connection: small replies (a lease, an ack) must not wait
    // for delayed ACKs.
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let server = tokio::spawn(router.serve_with_incoming_shutdown(incoming, shutdown));
    tracing::info!(%addr, "coordinator serving");
    Ok(Running {
        addr,
        metrics_addr,
        http_addr,
        farm,
        server,
    })
}
