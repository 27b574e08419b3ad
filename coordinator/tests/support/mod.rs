//! What the coordinator's integration tests share: a coordinator served in this process on
//! loopback with a stop switch, calls to the web API, and test certificates. Each test file
//! uses a part of it.
#![allow(dead_code)]

pub mod certs;

use std::path::Path;

use axum::Router;
use axum::body::Body;
use axum::http::{HeaderMap, Request, StatusCode};
use fetalfarm_coordinator::farm::FarmConfig;
use fetalfarm_coordinator::server::{Running, ServeConfig, start};
use http_body_util::BodyExt;
use serde_json::Value;
use tower::ServiceExt;

/// A coordinator on `127.0.0.1:0` with its store in `dir`: no tokens, no TLS, no metrics or
/// web listener, the default farm settings. Tests set what they need on top.
pub fn serve_config(dir: &Path) -> ServeConfig {
    ServeConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        db: dir.join("fetalfarm.db"),
        worker_token: None,
        client_token: None,
        tokens: None,
        tls: None,
        insecure: false,
        metrics: None,
        http: None,
        http_token: None,
        watch: Default::default(),
        farm: FarmConfig::default(),
    }
}

/// Stops what was started with its [`signal`](Self::signal) once [`stop`](Self::stop) is
/// called or the switch is dropped.
pub struct StopSwitch(tokio::sync::watch::Sender<bool>);

impl Default for StopSwitch {
    fn default() -> Self {
        Self(tokio::sync::watch::channel(false).0)
    }
}

impl StopSwitch {
    /// A future that ends when the switch is thrown.
    pub fn signal(&self) -> impl Future<Output = ()> + Send + use<> {
        let mut rx = self.0.subscribe();
        async move {
            let _ = rx.wait_for(|v| *v).await;
        }
    }

    pub fn stop(&self) {
        self.0.send_replace(true);
    }
}

/// Starts a coordinator in this process; it serves until the switch is thrown or dropped.
pub async fn serve(cfg: ServeConfig) -> (Running, StopSwitch) {
    let stop = StopSwitch::default();
    let r = start(cfg, stop.signal()).await.unwrap();
    (r, stop)
}

/// A web API answer.
pub struct Answer {
    pub status: StatusCode,
    pub headers: HeaderMap,
    pub body: Vec<u8>,
}

impl Answer {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

/// One request to the web router, in this process.
pub async fn call(
    r: &Router,
    method: &str,
    uri: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> Answer {
    let mut req = Request::builder().method(method).uri(uri);
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    let resp = r
        .clone()
        .oneshot(req.body(Body::from(body.to_string())).unwrap())
        .await
        .unwrap();
    let status = resp.status();
    let headers = resp.headers().clone();
    let body = resp
        .into_body()
        .collect()
        .await
        .unwrap()
        .to_bytes()
        .to_vec();
    Answer {
        status,
        headers,
        body,
    }
}
