//! The coordinator's web side (axum, the HTTP stack tonic already sits on): the pages for
//! researchers and operators, the JSON API behind them, `/metrics` and `/healthz`.
//!
//! The pages are plain HTML, CSS and JavaScript compiled into the binary (no CDN, nothing
//! fetched from elsewhere); they poll the JSON API. Plots of tracings are SVG rendered here
//! with plotters; the objective-over-iterations plots are inline SVG drawn by the page.
//! Access takes the same client tokens as the gRPC API (a researcher sees their own jobs, an
//! admin every job, a worker token nothing), as a bearer header or through a login that sets
//! a session cookie. API routes are documented in docs/WEB.md.

mod api;
mod live;
mod plots;
mod session;

use std::future::Future;
use std::sync::Arc;

use axum::Router;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use tokio::net::TcpListener;

use crate::farm::Farm;
use crate::farm::metrics;

/// How the page is reached.
#[derive(Debug, Clone)]
pub struct WebConfig {
    /// The client tokens the page and its API take (open ones: loopback only).
    pub tokens: Arc<crate::farm::auth::Tokens>,
    /// The page is served over TLS: the session cookie is `Secure`, and every answer
    /// carries `Strict-Transport-Security` so that a browser never falls back to plain text.
    pub tls: bool,
}

impl WebConfig {
    /// One client token (`None`: open, loopback only).
    pub fn single(client_token: Option<&str>) -> anyhow::Result<Self> {
        Ok(Self {
            tokens: Arc::new(crate::farm::auth::Tokens::single(None, client_token)?),
            tls: false,
        })
    }
}

/// Shared state of the handlers.
#[derive(Clone)]
struct App {
    farm: Arc<Farm>,
    sessions: Arc<session::Sessions>,
    live: Arc<live::Live>,
    files: Arc<api::FileCache>,
    metrics: Arc<prometheus_client::registry::Registry>,
}

const INDEX_HTML: &str = include_str!("assets/index.html");
const JOB_HTML: &str = include_str!("assets/job.html");
const WORKERS_HTML: &str = include_str!("assets/workers.html");
const LOGIN_HTML: &str = include_str!("assets/login.html");
const APP_JS: &str = include_str!("assets/app.js");
const APP_CSS: &str = include_str!("assets/app.css");

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

fn html(body: &'static str) -> Response {
    asset("text/html; charset=utf-8", body)
}

/// The page, its API, `/metrics` and `/healthz`.
pub fn router(farm: Arc<Farm>, cfg: WebConfig) -> Router {
    let app = App {
        live: live::Live::follow(&farm),
        metrics: Arc::new(metrics::registry(farm.clone())),
        sessions: Arc::new(session::Sessions::new(cfg.tokens, cfg.tls)),
        files: Arc::new(api::FileCache::default()),
        farm,
    };
    let r =
        Router::new()
            .route("/", get(|| async { html(INDEX_HTML) }))
            .route("/jobs/{id}", get(|| async { html(JOB_HTML) }))
            .route("/workers", get(|| async { html(WORKERS_HTML) }))
            .route("/login", get(|| async { html(LOGIN_HTML) }))
            .route(
                "/static/app.js",
                get(|| async { asset("text/javascript; charset=utf-8", APP_JS) }),
            )
            .route(
                "/static/app.css",
                get(|| async { asset("text/css; charset=utf-8", APP_CSS) }),
            )
            .route("/api/login", post(session::login))
            .route("/api/logout", post(session::logout))
            .route("/api/whoami", get(session::whoami))
            .route("/api/jobs", get(api::jobs))
            .route("/api/jobs/{id}", get(api::job))
            .route("/api/jobs/{id}/cancel", post(api::cancel))
            .route("/api/jobs/{id}/delete", post(api::delete))
            .route("/api/jobs/{id}/fit", get(api::fit))
            .route("/api/jobs/{id}/files", get(api::files))
            .route("/api/jobs/{id}/files/{name}", get(api::file))
            .route("/api/workers", get(api::workers))
            .route("/metrics", get(metrics_handler))
            .route(
                "/healthz",
                get(
                    |axum::extract::State(app): axum::extract::State<App>| async move {
                        healthz(&app.farm)
                    },
                ),
            )
            .fallback(|| async { api::ApiError::new(StatusCode::NOT_FOUND, "no such page") })
            .layer(axum::middleware::map_response(security_headers));
    let r = if cfg.tls {
        r.layer(axum::middleware::map_response(hsts))
    } else {
        r
    };
    r.with_state(app)
}

/// How long a browser keeps to HTTPS for this host after an answer over TLS: a year.
pub const HSTS: &str = "max-age=31536000";

async fn hsts(mut r: Response) -> Response {
    r.headers_mut().insert(
        header::STRICT_TRANSPORT_SECURITY,
        HeaderValue::from_static(HSTS),
    );
    r
}

/// Only `/metrics` and `/healthz` (the `--metrics` listener).
pub fn metrics_router(farm: Arc<Farm>) -> Router {
    let registry = Arc::new(metrics::registry(farm.clone()));
    Router::new()
        .route(
            "/metrics",
            get(move || {
                let r = registry.clone();
                async move { metrics_response(r).await }
            }),
        )
        .route("/healthz", get(move || async move { healthz(&farm) }))
}

async fn security_headers(mut r: Response) -> Response {
    let h = r.headers_mut();
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; frame-ancestors 'none'",
        ),
    );
    r
}

/// The metrics text, rendered off the async threads (it reads the store).
async fn metrics_response(r: Arc<prometheus_client::registry::Registry>) -> Response {
    match tokio::task::spawn_blocking(move || metrics::render(&r)).await {
        Ok(text) => ([(header::CONTENT_TYPE, metrics::CONTENT_TYPE)], text).into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
    }
}

async fn metrics_handler(axum::extract::State(app): axum::extract::State<App>) -> Response {
    metrics_response(app.metrics.clone()).await
}

/// `ok`, or 503 with the reason once the store is known to be damaged (the same state in
/// which gRPC health says NOT_SERVING).
fn healthz(farm: &Farm) -> Response {
    match farm.store.check_sound() {
        Ok(()) => "ok\n".into_response(),
        Err(e) => (StatusCode::SERVICE_UNAVAILABLE, format!("{e}\n")).into_response(),
    }
}

/// Serves `router` on `listener` (a [`TcpListener`] or a [`TlsListener`]) until `shutdown`
/// resolves.
pub async fn serve<L>(
    listener: L,
    router: Router,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()>
where
    L: axum::serve::Listener,
    L::Addr: std::fmt::Debug,
{
    axum::serve(listener, router)
        .with_graceful_shutdown(shutdown)
        .await
}

/// The rustls settings of a PEM certificate chain and key (ring, TLS 1.2 and 1.3, HTTP/2
/// and HTTP/1.1 by ALPN).
pub fn tls_server_config(cert_pem: &[u8], key_pem: &[u8]) -> anyhow::Result<rustls::ServerConfig> {
    use anyhow::Context;
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let certs = CertificateDer::pem_slice_iter(cert_pem)
        .collect::<Result<Vec<_>, _>>()
        .context("the TLS certificate (--tls-cert)")?;
    anyhow::ensure!(
        !certs.is_empty(),
        "the TLS certificate (--tls-cert): no certificate in the file"
    );
    let key = PrivateKeyDer::from_pem_slice(key_pem).context("the TLS key (--tls-key)")?;
    // ring, the provider tonic's TLS uses here too (deprecated by rustls for lacking
    // post-quantum key exchange; aws-lc-rs would need a C toolchain at build time).
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let mut c = rustls::ServerConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .context("TLS settings")?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .context("the TLS certificate and key")?;
    c.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(c)
}

type TlsStream = tokio_rustls::server::TlsStream<tokio::net::TcpStream>;

/// A TLS listener for the HTTP side (the web page, `/metrics`). Handshakes run in tasks of
/// their own, each bounded in time, so that a slow or silent client holds up no other.
pub struct TlsListener {
    rx: tokio::sync::mpsc::Receiver<(TlsStream, std::net::SocketAddr)>,
    addr: std::net::SocketAddr,
}

/// Longest TLS handshake.
const HANDSHAKE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

impl TlsListener {
    pub fn new(tcp: TcpListener, config: Arc<rustls::ServerConfig>) -> std::io::Result<Self> {
        let addr = tcp.local_addr()?;
        let acceptor = tokio_rustls::TlsAcceptor::from(config);
        let (tx, rx) = tokio::sync::mpsc::channel(64);
        tokio::spawn(async move {
            loop {
                let (s, peer) = tokio::select! {
                    _ = tx.closed() => return,
                    a = tcp.accept() => match a {
                        Ok(a) => a,
                        Err(e) => {
                            tracing::debug!("accepting: {e}");
                            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                            continue;
                        }
                    },
                };
                let _ = s.set_nodelay(true);
                let (acceptor, tx) = (acceptor.clone(), tx.clone());
                tokio::spawn(async move {
                    match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(s)).await {
                        Ok(Ok(t)) => {
                            let _ = tx.send((t, peer)).await;
                        }
                        Ok(Err(e)) => tracing::debug!(%peer, "TLS handshake failed: {e}"),
                        Err(_) => tracing::debug!(%peer, "TLS handshake timed out"),
                    }
                });
            }
        });
        Ok(Self { rx, addr })
    }
}

impl axum::serve::Listener for TlsListener {
    type Io = TlsStream;
    type Addr = std::net::SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.rx.recv().await {
            Some(v) => v,
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.addr)
    }
}
