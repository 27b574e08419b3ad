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

use crate::farm::auth::{BearerAuth, Side, Tokens};
use crate::farm::lock::StoreLock;
use crate::farm::service::{Clients, WatchCaps, Workers};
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
    /// The single-user tokens (`FETALFARM_WORKER_TOKEN`, `FETALFARM_CLIENT_TOKEN`).
    pub worker_token: Option<String>,
    pub client_token: Option<String>,
    /// A tokens file's users and roles (`--tokens`); the single-user tokens must then be
    /// unset.
    pub tokens: Option<Tokens>,
    /// PEM certificate chain and key for TLS.
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
    /// Serve off loopback without TLS (`--insecure`).
    pub insecure: bool,
    /// Address of the Prometheus endpoint (`/metrics` and `/healthz` only).
    pub metrics: Option<SocketAddr>,
    /// Address of the web page (with its API, `/metrics` and `/healthz`).
    pub http: Option<SocketAddr>,
    /// The token the web page asks for (`fetalfarm serve`: the client token).
    pub http_token: Option<String>,
    /// Caps on open Watch streams, per user and per connection.
    pub watch: WatchCaps,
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
            .field("tokens", &self.tokens)
            .field("tls", &self.tls.as_ref().map(|_| "<certificate and key>"))
            .field("insecure", &self.insecure)
            .field("metrics", &self.metrics)
            .field("http", &self.http)
            .field("http_token", &hidden(&self.http_token))
            .field("watch", &self.watch)
            .field("farm", &self.farm)
            .finish()
    }
}

pub use crate::farm::auth::{MIN_TOKEN_LEN, check_token};

/// Refuses a listener off loopback without TLS, unless `insecure`.
fn check_listen(
    what: &str,
    flag: &str,
    addr: SocketAddr,
    tls: bool,
    insecure: bool,
) -> anyhow::Result<()> {
    if !addr.ip().is_loopback() && !tls && !insecure {
        anyhow::bail!(
            "refusing to serve {what} on {addr} without TLS: give --tls-cert and --tls-key, or --insecure on a network you trust (or {flag} a loopback address)"
        );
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

/// Checks the settings, takes the store's lock (one coordinator per store: held until the
/// server stops), opens the store (resuming unfinished jobs), binds and serves until
/// `shutdown` resolves.
pub async fn start(
    cfg: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<Running> {
    let tokens = match cfg.tokens.clone() {
        Some(t) => {
            anyhow::ensure!(
                cfg.worker_token.is_none() && cfg.client_token.is_none(),
                "a tokens file is given: unset FETALFARM_WORKER_TOKEN and FETALFARM_CLIENT_TOKEN (put the tokens in the file)"
            );
            t
        }
        None => Tokens::single(cfg.worker_token.as_deref(), cfg.client_token.as_deref())?,
    };
    if !cfg.listen.ip().is_loopback()
        && (!tokens.workers_need_token() || !tokens.clients_need_token())
    {
        anyhow::bail!(
            "refusing to serve on {} without tokens: give --tokens FILE, or set FETALFARM_WORKER_TOKEN and FETALFARM_CLIENT_TOKEN (or listen on a loopback address)",
            cfg.listen
        );
    }
    // The web page: the tokens file's users, or the one page token (`fetalfarm serve`: the
    // client token).
    let web_tokens = match &cfg.tokens {
        Some(t) => t.clone(),
        None => Tokens::single(None, cfg.http_token.as_deref())
            .map_err(|e| anyhow::anyhow!("the web page's token: {e}"))?,
    };
    if let Some(h) = cfg.http
        && !h.ip().is_loopback()
        && !web_tokens.clients_need_token()
    {
        anyhow::bail!(
            "refusing to serve the web page on {h} without a client token: give --tokens FILE or set FETALFARM_CLIENT_TOKEN (or use a loopback address)"
        );
    }
    let tls = cfg.tls.is_some();
    check_listen("gRPC", "--listen", cfg.listen, tls, cfg.insecure)?;
    if let Some(m) = cfg.metrics {
        check_listen("metrics", "--metrics", m, tls, cfg.insecure)?;
    }
    if let Some(h) = cfg.http {
        check_listen("the web page", "--http", h, tls, cfg.insecure)?;
    }
    if cfg.insecure && !tls {
        tracing::warn!("--insecure: tokens and job data cross the network in plain text");
    }
    if !tokens.workers_need_token() || !tokens.clients_need_token() {
        tracing::warn!(
            listen = %cfg.listen,
            "serving without {}: anyone who can reach this loopback address may use it",
            match (tokens.workers_need_token(), tokens.clients_need_token()) {
                (false, false) => "tokens",
                (false, true) => "a worker token",
                _ => "a client token",
            }
        );
    }
    for (user, role) in tokens.users() {
        tracing::debug!(%user, role = role.name(), "token");
    }
    let tokens = Arc::new(tokens);
    // The HTTP listeners take the gRPC server's certificate.
    let http_tls = match &cfg.tls {
        Some((cert, key)) => Some(Arc::new(web::tls_server_config(cert, key)?)),
        None => None,
    };
    let lock = StoreLock::acquire(&cfg.db)?;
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
    let serve_http = |l: TcpListener, router: axum::Router| -> anyhow::Result<SocketAddr> {
        let a = l.local_addr()?;
        match &http_tls {
            Some(c) => {
                let l = web::TlsListener::new(l, c.clone())?;
                tokio::spawn(web::serve(l, router, stopped()));
            }
            None => {
                tokio::spawn(web::serve(l, router, stopped()));
            }
        }
        Ok(a)
    };
    let scheme = if http_tls.is_some() { "https" } else { "http" };
    let metrics_addr = match cfg.metrics {
        Some(m) => {
            let l = TcpListener::bind(m)
                .await
                .with_context(|| format!("binding the metrics address {m}"))?;
            let a = serve_http(l, web::metrics_router(farm.clone()))?;
            tracing::info!("metrics on {scheme}://{a}/metrics");
            Some(a)
        }
        None => None,
    };
    let http_addr = match cfg.http {
        Some(h) => {
            let l = TcpListener::bind(h)
                .await
                .with_context(|| format!("binding the web address {h}"))?;
            let router = web::router(
                farm.clone(),
                web::WebConfig {
                    tokens: Arc::new(web_tokens),
                    tls: http_tls.is_some(),
                },
            );
            let a = serve_http(l, router)?;
            tracing::info!("web page on {scheme}://{a}/");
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
    // A damaged store (found at the start or later) is NOT_SERVING, the server as a whole
    // and each service: a probe takes the coordinator out, and an operator looks at its log.
    let mut damage = farm.store.watch_damage();
    let reporter = health_reporter.clone();
    let not_serving = async move {
        if damage.wait_for(Option::is_some).await.is_ok() {
            use tonic_health::ServingStatus::NotServing;
            reporter.set_service_status("", NotServing).await;
            reporter
                .set_not_serving::<WorkerServiceServer<Workers>>()
                .await;
            reporter
                .set_not_serving::<ClientServiceServer<Clients>>()
                .await;
        }
    };
    if farm.store.damage().is_some() {
        not_serving.await;
    } else {
        tokio::spawn(not_serving);
    }
    let workers = WorkerServiceServer::new(Workers { farm: farm.clone() })
        .max_decoding_message_size(MAX_MESSAGE)
        .max_encoding_message_size(MAX_MESSAGE);
    let clients = ClientServiceServer::new(Clients::new(farm.clone(), cfg.watch))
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
            BearerAuth::new(tokens.clone(), Side::Worker),
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            clients,
            BearerAuth::new(tokens.clone(), Side::Client),
        ));
    // Nagle off on every accepted connection: small replies (a lease, an ack) must not wait
    // for delayed ACKs.
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let server = tokio::spawn(async move {
        let served = router
            .serve_with_incoming_shutdown(incoming, shutdown)
            .await;
        drop(lock);
        served
    });
    tracing::info!(%addr, "coordinator serving");
    Ok(Running {
        addr,
        metrics_addr,
        http_addr,
        farm,
        server,
    })
}
