//! The coordinator's web side (axum, the HTTP stack tonic already sits on): the pages for
//! researchers and operators, the JSON API behind them, `/metrics` and `/healthz`.
//!
//! The pages are plain HTML, CSS and JavaScript compiled into the binary (no CDN, nothing
//! fetched from elsewhere); they poll the JSON API. Plots of tracings are SVG rendered here
//! with plotters; the objective-over-iterations plots are inline SVG drawn by the page.
//! Access takes the same client token as the gRPC API, as a bearer header or through a login
//! that sets a session cookie. API routes are documented in docs/WEB.md.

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
#[derive(Debug, Clone, Default)]
pub struct WebConfig {
    /// The client token the page and its API ask for (`None`: open, loopback only).
    pub client_token: Option<String>,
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
        sessions: Arc::new(session::Sessions::new(cfg.client_token)),
        files: Arc::new(api::FileCache::default()),
        farm,
    };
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
        .route("/api/jobs/{id}/fit", get(api::fit))
        .route("/api/jobs/{id}/files", get(api::files))
        .route("/api/jobs/{id}/files/{name}", get(api::file))
        .route("/api/workers", get(api::workers))
        .route("/metrics", get(metrics_handler))
        .route("/healthz", get(healthz))
        .fallback(|| async { api::ApiError::new(StatusCode::NOT_FOUND, "no such page") })
        .layer(axum::middleware::map_response(security_headers))
        .with_state(app)
}

/// Only `/metrics` and `/healthz` (the `--metrics` listener).
pub fn metrics_router(farm: Arc<Farm>) -> Router {
    let registry = Arc::new(metrics::registry(farm));
    Router::new()
        .route(
            "/metrics",
            get(move || {
                let r = registry.clone();
                async move { metrics_response(r).await }
            }),
        )
        .route("/healthz", get(healthz))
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

async fn healthz() -> &'static str {
    "ok\n"
}

/// Serves `router` on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(listener, router)
        .with_graceful_shutdown(shutdown)
        .await
}
