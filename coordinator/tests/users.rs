//! Users and roles from a tokens file, over gRPC and the web API: a researcher sees,
//! watches, cancels and deletes only their own jobs, an admin every job; a worker token
//! cannot submit and a client token cannot lease; the per-user quota; deletion and
//! retention through the farm; the listen rules (no plain text off loopback without
//! `--insecure`) and TLS on the HTTP side.

mod support;

use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::http::StatusCode;
use fetalfarm_coordinator::client;
use fetalfarm_coordinator::farm::auth::Tokens;
use fetalfarm_coordinator::server::{Running, ServeConfig, start};
use fetalfarm_coordinator::web::{WebConfig, router};
use fetalfarm_proto::v1 as pb;
use fetalfarm_proto::v1::worker_service_client::WorkerServiceClient;
use serde_json::Value;
use support::serve;
use tonic::Code;

const ALICE: &str = "alice-token-8afa97912a1ac4dd42f4";
const BOB: &str = "bob-token-e37d108796ce87e49081";
const ROOT: &str = "root-token-9b958d7a48f474da18ec";
const NODE: &str = "node-token-27955f3e72ec343ada10";

fn tokens_file() -> String {
    format!(
        r#"# Two researchers, an admin and the workers.
[[token]]
user = "alice"
role = "researcher"
token = "{ALICE}"

[[token]]
user = "bob"
role = "researcher"
token = "{BOB}"

[[token]]
user = "root"
role = "admin"
token = "{ROOT}"

[[token]]
user = "nodes"
role = "worker"
token = "{NODE}"
"#
    )
}

/// A growth-restricted fetus: placental resistance raised by 70%, cerebral resistance
/// lowered (brain sparing).
const PATIENT: &str = "[parameters]\nR_PLAC = 5.78\nR_BR = 8.1\n";

/// A small job (no worker runs it here: it stays queued until cancelled).
const JOB: &str = r#"
case = "C"
method = "psi"
guesses = 1
seed = 5
truth = "patient.toml"
free = ["R_PLAC", "R_BR"]
[psi]
block = 20
budget = 41
"#;

/// A coordinator with the tokens file's users, at most `quota` running jobs per user.
fn cfg(dir: &std::path::Path, quota: usize) -> ServeConfig {
    let mut c = support::serve_config(dir);
    c.tokens = Some(Tokens::parse(&tokens_file(), "tokens.toml").unwrap());
    c.farm.max_running_jobs = Some(quota);
    c
}

async fn as_user(r: &Running, token: &str) -> client::Client {
    client::connect(&format!("http://{}", r.addr), Some(token), None)
        .await
        .unwrap()
}

async fn submit(c: &mut client::Client) -> Result<String, tonic::Status> {
    c.submit(pb::SubmitRequest {
        spec_toml: JOB.into(),
        truth_toml: PATIENT.into(),
        targets_csv: String::new(),
    })
    .await
    .map(|r| r.into_inner().job_id)
}

async fn list(c: &mut client::Client) -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = c
        .list(pb::ListRequest {})
        .await
        .unwrap()
        .into_inner()
        .jobs
        .into_iter()
        .map(|j| (j.job_id, j.owner))
        .collect();
    v.sort();
    v
}

fn jref(id: &str) -> pb::JobRef {
    pb::JobRef {
        job_id: id.to_string(),
    }
}

async fn call(r: &Router, method: &str, uri: &str, token: &str) -> (StatusCode, Value) {
    let bearer = format!("Bearer {token}");
    let a = support::call(r, method, uri, &[("authorization", &bearer)], "").await;
    (
        a.status,
        serde_json::from_slice(&a.body).unwrap_or(Value::Null),
    )
}

fn web_ids(v: &Value) -> Vec<String> {
    let mut ids: Vec<String> = v["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["id"].as_str().unwrap().to_string())
        .collect();
    ids.sort();
    ids
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn researchers_reach_only_their_own_jobs_and_admins_every_job() {
    let dir = tempfile::tempdir().unwrap();
    let (r, _stop) = serve(cfg(dir.path(), 2)).await;
    let (mut alice, mut bob, mut root) = (
        as_user(&r, ALICE).await,
        as_user(&r, BOB).await,
        as_user(&r, ROOT).await,
    );
    let a1 = submit(&mut alice).await.unwrap();
    let b1 = submit(&mut bob).await.unwrap();

    // Lists: one's own, or all for the admin, with owners.
    assert_eq!(list(&mut alice).await, [(a1.clone(), "alice".to_string())]);
    assert_eq!(list(&mut bob).await, [(b1.clone(), "bob".to_string())]);
    let mut all = vec![
        (a1.clone(), "alice".to_string()),
        (b1.clone(), "bob".to_string()),
    ];
    all.sort();
    assert_eq!(list(&mut root).await, all);

    // Someone else's job is not found, whatever the call.
    let code = |r: Result<tonic::Response<pb::JobStatus>, tonic::Status>| r.unwrap_err().code();
    assert_eq!(code(alice.status(jref(&b1)).await), Code::NotFound);
    assert_eq!(code(alice.cancel(jref(&b1)).await), Code::NotFound);
    assert_eq!(
        alice.results(jref(&b1)).await.unwrap_err().code(),
        Code::NotFound
    );
    assert_eq!(
        alice
            .watch(pb::WatchRequest { job_id: b1.clone() })
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );
    assert_eq!(
        alice.delete(jref(&b1)).await.unwrap_err().code(),
        Code::NotFound
    );
    assert_eq!(
        alice.status(jref(&a1)).await.unwrap().into_inner().owner,
        "alice"
    );
    let mut watch = alice
        .watch(pb::WatchRequest { job_id: a1.clone() })
        .await
        .unwrap()
        .into_inner();
    let first = watch.message().await.unwrap().unwrap();
    assert_eq!(first.status.unwrap().job_id, a1);

    // The admin cancels and deletes bob's job; a queued job is not deleted before a cancel.
    let e = root.delete(jref(&b1)).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("cancel it first"), "{}", e.message());
    let st = root.cancel(jref(&b1)).await.unwrap().into_inner();
    assert_eq!(st.state, pb::JobState::Cancelled as i32);
    assert_eq!(
        root.delete(jref(&b1)).await.unwrap().into_inner().job_id,
        b1
    );
    assert_eq!(code(bob.status(jref(&b1)).await), Code::NotFound);
    assert!(list(&mut bob).await.is_empty());
    assert!(
        r.farm
            .store
            .rows_of(&b1)
            .unwrap()
            .iter()
            .all(|(_, n)| *n == 0)
    );

    // The quota: alice may have two jobs queued or running; the third is refused naming
    // the quota; bob is not held back by alice's jobs.
    let a2 = submit(&mut alice).await.unwrap();
    let e = submit(&mut alice).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert!(
        e.message().contains("max_running_jobs") && e.message().contains("at most 2"),
        "{}",
        e.message()
    );
    submit(&mut bob).await.unwrap();
    // A cancelled job frees its place.
    alice.cancel(jref(&a2)).await.unwrap();
    let a3 = submit(&mut alice).await.unwrap();

    // Roles: a worker token cannot submit or list; a client token (a researcher's or the
    // admin's) cannot act as a worker.
    let mut node = as_user(&r, NODE).await;
    let e = submit(&mut node).await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    assert!(e.message().contains("worker token"), "{}", e.message());
    assert_eq!(
        node.list(pb::ListRequest {}).await.unwrap_err().code(),
        Code::PermissionDenied
    );
    let ch = tonic::transport::Endpoint::from_shared(format!("http://{}", r.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let worker_with = |t: &str| {
        WorkerServiceClient::with_interceptor(
            ch.clone(),
            fetalfarm_worker::Token::new(Some(t)).unwrap(),
        )
    };
    let lease = pb::LeaseRequest {
        worker_id: "w1".into(),
        max_tasks: 1,
        wait_ms: 0,
    };
    for t in [ALICE, ROOT] {
        let e = worker_with(t).lease(lease.clone()).await.unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
        let e = worker_with(t)
            .register(pb::RegisterRequest {
                name: "x".into(),
                slots: 1,
                version: env!("CARGO_PKG_VERSION").into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied);
    }
    let e = worker_with("wrong-token-60f2a3d943a0d873d310")
        .lease(lease.clone())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let reg = worker_with(NODE)
        .register(pb::RegisterRequest {
            name: "n".into(),
            slots: 1,
            version: env!("CARGO_PKG_VERSION").into(),
            ..Default::default()
        })
        .await
        .unwrap();
    assert!(!reg.into_inner().worker_id.is_empty());

    // The web API: the same users and rules.
    let web = router(
        r.farm.clone(),
        WebConfig {
            tokens: Arc::new(Tokens::parse(&tokens_file(), "tokens.toml").unwrap()),
            tls: false,
        },
    );
    let (s, v) = call(&web, "GET", "/api/jobs", ALICE).await;
    assert_eq!(s, StatusCode::OK);
    let mut mine = vec![a1.clone(), a2.clone(), a3.clone()];
    mine.sort();
    assert_eq!(web_ids(&v), mine);
    assert!(
        v["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .all(|j| j["owner"] == "alice")
    );
    let (_, v) = call(&web, "GET", "/api/jobs", ROOT).await;
    assert_eq!(web_ids(&v).len(), 4, "{v}");
    let (_, v) = call(&web, "GET", "/api/jobs", BOB).await;
    let bobs = web_ids(&v);
    assert_eq!(bobs.len(), 1);
    let b2 = &bobs[0];
    for (m, path) in [
        ("GET", format!("/api/jobs/{b2}")),
        ("GET", format!("/api/jobs/{b2}/fit")),
        ("GET", format!("/api/jobs/{b2}/files")),
        ("POST", format!("/api/jobs/{b2}/cancel")),
        ("POST", format!("/api/jobs/{b2}/delete")),
    ] {
        let (s, v) = call(&web, m, &path, ALICE).await;
        assert_eq!(s, StatusCode::NOT_FOUND, "{m} {path}: {v}");
    }
    let (s, v) = call(&web, "GET", &format!("/api/jobs/{b2}"), ROOT).await;
    assert_eq!((s, v["owner"].as_str()), (StatusCode::OK, Some("bob")));
    let (s, _) = call(&web, "POST", &format!("/api/jobs/{b2}/delete"), ROOT).await;
    assert_eq!(s, StatusCode::CONFLICT, "running: cancel first");
    let (s, v) = call(&web, "POST", &format!("/api/jobs/{b2}/cancel"), ROOT).await;
    assert_eq!(
        (s, v["state"].as_str()),
        (StatusCode::OK, Some("cancelled"))
    );
    let (s, v) = call(&web, "POST", &format!("/api/jobs/{b2}/delete"), ROOT).await;
    assert_eq!(
        (s, v["deleted"].as_str()),
        (StatusCode::OK, Some(b2.as_str()))
    );
    let (s, _) = call(&web, "GET", &format!("/api/jobs/{b2}"), BOB).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    // alice deletes her own cancelled job from the page.
    let (s, _) = call(&web, "POST", &format!("/api/jobs/{a2}/delete"), ALICE).await;
    assert_eq!(s, StatusCode::OK);
    let (s, v) = call(&web, "GET", "/api/jobs", NODE).await;
    assert_eq!(s, StatusCode::FORBIDDEN, "{v}");
    let (s, v) = call(&web, "GET", "/api/whoami", ROOT).await;
    assert_eq!(
        (s, v["user"].as_str(), v["role"].as_str()),
        (StatusCode::OK, Some("root"), Some("admin"))
    );

    // What is left: alice's a1 and a3, nothing of the deleted ones.
    let mut left = vec![a1, a3];
    left.sort();
    assert_eq!(
        list(&mut root)
            .await
            .into_iter()
            .map(|j| j.0)
            .collect::<Vec<_>>(),
        left
    );
    for id in [&a2, b2, &b1] {
        assert!(
            r.farm
                .store
                .rows_of(id)
                .unwrap()
                .iter()
                .all(|(_, n)| *n == 0)
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_deletes_only_finished_jobs_older_than_the_setting() {
    let dir = tempfile::tempdir().unwrap();
    let (r, stop) = serve(cfg(dir.path(), 10)).await;
    let farm = r.farm.clone();
    let mut alice = as_user(&r, ALICE).await;
    let old = submit(&mut alice).await.unwrap();
    let queued = submit(&mut alice).await.unwrap();
    alice.cancel(jref(&old)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let recent = submit(&mut alice).await.unwrap();
    alice.cancel(jref(&recent)).await.unwrap();
    // `old` finished 0.3 s before `recent`: a retention of 0.15 s takes it and no other.
    let keep = Duration::from_millis(150);
    let f = farm.clone();
    let gone = tokio::task::spawn_blocking(move || f.delete_finished_before(keep))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(gone, std::slice::from_ref(&old));
    let ids: Vec<String> = list(&mut alice).await.into_iter().map(|j| j.0).collect();
    let mut want = vec![queued.clone(), recent.clone()];
    want.sort();
    assert_eq!(ids, want);
    assert!(
        farm.store
            .rows_of(&old)
            .unwrap()
            .iter()
            .all(|(_, n)| *n == 0)
    );
    // The retention setting sweeps by itself: once `recent` is older than it, it goes; the
    // queued job stays.
    stop.stop();
    let _ = r.server.await;
    let mut c = cfg(dir.path(), 10);
    c.farm.retention = Some(Duration::from_millis(100));
    let (r, _stop2) = serve(c).await;
    let mut alice = as_user(&r, ALICE).await;
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let ids: Vec<String> = list(&mut alice).await.into_iter().map(|j| j.0).collect();
        if ids == [queued.clone()] {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "left: {ids:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn off_loopback_plain_text_is_refused_unless_insecure() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = cfg(dir.path(), 10);
    c.listen = "0.0.0.0:0".parse().unwrap();
    let e = start(c.clone(), std::future::pending())
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("without TLS") && e.contains("--tls-cert") && e.contains("--insecure"),
        "{e}"
    );
    // Metrics and the web page follow the same rule.
    let mut m = cfg(dir.path(), 10);
    m.metrics = Some("0.0.0.0:0".parse().unwrap());
    let e = start(m, std::future::pending())
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("metrics") && e.contains("--insecure"), "{e}");
    let mut h = cfg(dir.path(), 10);
    h.http = Some("0.0.0.0:0".parse().unwrap());
    let e = start(h, std::future::pending())
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("web page") && e.contains("--insecure"), "{e}");
    // Off loopback without tokens stays refused, --insecure or not.
    let mut t = cfg(dir.path(), 10);
    t.listen = "0.0.0.0:0".parse().unwrap();
    t.tokens = None;
    t.insecure = true;
    let e = start(t, std::future::pending())
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("without tokens"), "{e}");
    // --insecure serves.
    c.insecure = true;
    c.metrics = Some("0.0.0.0:0".parse().unwrap());
    let (r, _stop) = serve(c).await;
    let mut alice = client::connect(
        &format!("http://127.0.0.1:{}", r.addr.port()),
        Some(ALICE),
        None,
    )
    .await
    .unwrap();
    assert!(list(&mut alice).await.is_empty());
}

/// `GET path` over TLS trusting `ca`, HTTP/1.1; the status line, headers and body.
async fn https_get(addr: std::net::SocketAddr, ca: &[u8], path: &str) -> std::io::Result<String> {
    https(addr, ca, "GET", path, &[], "").await
}

/// A request over TLS trusting `ca`, HTTP/1.1; the whole answer.
async fn https(
    addr: std::net::SocketAddr,
    ca: &[u8],
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> std::io::Result<String> {
    use rustls::pki_types::pem::PemObject;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut roots = rustls::RootCertStore::empty();
    for c in rustls::pki_types::CertificateDer::pem_slice_iter(ca) {
        roots.add(c.unwrap()).unwrap();
    }
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let config = rustls::ClientConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    let tcp = tokio::net::TcpStream::connect(addr).await?;
    let mut s = tokio_rustls::TlsConnector::from(Arc::new(config))
        .connect("localhost".try_into().unwrap(), tcp)
        .await?;
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    req.push_str(body);
    s.write_all(req.as_bytes()).await?;
    let mut out = String::new();
    s.read_to_string(&mut out).await?;
    Ok(out)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_and_the_web_page_take_the_coordinators_certificate() {
    let certs = support::certs::localhost();
    let dir = tempfile::tempdir().unwrap();
    let mut c = cfg(dir.path(), 10);
    c.tls = Some((certs.cert.into_bytes(), certs.key.into_bytes()));
    c.metrics = Some("127.0.0.1:0".parse().unwrap());
    c.http = Some("127.0.0.1:0".parse().unwrap());
    let (r, _stop) = serve(c).await;
    let ca_pem = certs.ca.into_bytes();
    let m = https_get(r.metrics_addr.unwrap(), &ca_pem, "/metrics")
        .await
        .unwrap();
    assert!(m.starts_with("HTTP/1.1 200"), "{m}");
    assert!(m.contains("fetalfarm_"), "{m}");
    let h = https_get(r.http_addr.unwrap(), &ca_pem, "/healthz")
        .await
        .unwrap();
    assert!(h.starts_with("HTTP/1.1 200") && h.ends_with("ok\n"), "{h}");
    // A client that does not trust the certificate gets nothing.
    assert!(
        https_get(
            r.metrics_addr.unwrap(),
            support::certs::unrelated_authority().as_bytes(),
            "/metrics"
        )
        .await
        .is_err()
    );
    // Plain text to the TLS port gets no HTTP answer.
    let plain = {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut s = tokio::net::TcpStream::connect(r.metrics_addr.unwrap())
            .await
            .unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
            .await
            .unwrap();
        let mut buf = Vec::new();
        let _ = tokio::time::timeout(Duration::from_secs(5), s.read_to_end(&mut buf)).await;
        String::from_utf8_lossy(&buf).into_owned()
    };
    assert!(!plain.contains("HTTP/1.1 200"), "{plain}");
    // gRPC over TLS with the same certificate.
    let mut alice = client::connect(
        &format!("https://localhost:{}", r.addr.port()),
        Some(ALICE),
        Some(&ca_pem),
    )
    .await
    .unwrap();
    assert!(submit(&mut alice).await.is_ok());
}

/// `fetalfarm jobs` as `token` against `r`: its lines.
async fn jobs_command(r: &Running, token: &str) -> Vec<String> {
    let url = format!("http://{}", r.addr);
    let token = token.to_string();
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_fetalfarm"))
            .args(["jobs", "--coordinator", &url])
            .env("FETALFARM_CLIENT_TOKEN", token)
            .env_remove("FETALFARM_CLIENT_TOKEN_FILE")
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_jobs_command_shows_each_jobs_owner() {
    let dir = tempfile::tempdir().unwrap();
    let (r, _stop) = serve(cfg(dir.path(), 10)).await;
    let a = submit(&mut as_user(&r, ALICE).await).await.unwrap();
    let b = submit(&mut as_user(&r, BOB).await).await.unwrap();
    // The admin sees both, each with its owner right after the id, in one column.
    let mut lines = jobs_command(&r, ROOT).await;
    lines.sort();
    let mut want = [(a.clone(), "alice"), (b.clone(), "bob  ")];
    want.sort();
    assert_eq!(lines.len(), 2, "{lines:?}");
    // The id, the owner in its column, then the status line's state.
    let owned_by = |line: &str, id: &str, owner: &str| {
        line.strip_prefix(&format!("{id}  {owner}  "))
            .is_some_and(|rest| rest.starts_with(|c: char| c.is_ascii_lowercase()))
    };
    for (line, (id, owner)) in lines.iter().zip(&want) {
        assert!(owned_by(line, id, owner), "{line:?}");
    }
    // A researcher sees their own only.
    let mine = jobs_command(&r, BOB).await;
    assert_eq!(mine.len(), 1, "{mine:?}");
    assert!(owned_by(&mine[0], &b, "bob"), "{mine:?}");
}

/// The value of header `name` in a raw HTTP/1.1 answer (case-insensitive name).
fn header_of<'a>(answer: &'a str, name: &str) -> Option<&'a str> {
    let head = answer.split("\r\n\r\n").next()?;
    head.lines().skip(1).find_map(|l| {
        let (k, v) = l.split_once(':')?;
        k.trim().eq_ignore_ascii_case(name).then_some(v.trim())
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_tls_the_cookie_is_secure_answers_carry_hsts_and_logout_takes_the_header() {
    let certs = support::certs::localhost();
    let dir = tempfile::tempdir().unwrap();
    let mut c = cfg(dir.path(), 10);
    c.tls = Some((certs.cert.into_bytes(), certs.key.into_bytes()));
    c.http = Some("127.0.0.1:0".parse().unwrap());
    let (r, _stop) = serve(c).await;
    let (addr, ca) = (r.http_addr.unwrap(), certs.ca.into_bytes());
    // Every answer, a refusal included, tells the browser to keep to HTTPS.
    for path in ["/healthz", "/api/jobs", "/"] {
        let a = https_get(addr, &ca, path).await.unwrap();
        assert_eq!(
            header_of(&a, "strict-transport-security"),
            Some(fetalfarm_coordinator::web::HSTS),
            "{path}: {a}"
        );
    }
    let login = format!(r#"{{"token":"{ALICE}"}}"#);
    let a = https(
        addr,
        &ca,
        "POST",
        "/api/login",
        &[("content-type", "application/json")],
        &login,
    )
    .await
    .unwrap();
    assert!(a.starts_with("HTTP/1.1 200"), "{a}");
    let set = header_of(&a, "set-cookie").unwrap();
    let attrs: Vec<&str> = set.split(';').map(str::trim).collect();
    assert!(
        attrs.contains(&"Secure") && attrs.contains(&"HttpOnly"),
        "{set}"
    );
    let cookie = attrs[0].to_string();
    let whoami = |cookie: String| {
        let ca = ca.clone();
        async move {
            https(addr, &ca, "GET", "/api/whoami", &[("cookie", &cookie)], "")
                .await
                .unwrap()
        }
    };
    assert!(whoami(cookie.clone()).await.starts_with("HTTP/1.1 200"));
    // Logout with the cookie alone is refused as any other change is, and the session
    // stays; with the page's header it ends the session, and the cleared cookie is Secure
    // too.
    let a = https(addr, &ca, "POST", "/api/logout", &[("cookie", &cookie)], "")
        .await
        .unwrap();
    assert!(a.starts_with("HTTP/1.1 403"), "{a}");
    assert!(a.contains("x-requested-with"), "{a}");
    assert!(whoami(cookie.clone()).await.starts_with("HTTP/1.1 200"));
    let a = https(
        addr,
        &ca,
        "POST",
        "/api/logout",
        &[("cookie", &cookie), ("x-requested-with", "fetalfarm")],
        "",
    )
    .await
    .unwrap();
    assert!(a.starts_with("HTTP/1.1 204"), "{a}");
    let cleared = header_of(&a, "set-cookie").unwrap();
    assert!(
        cleared.contains("Max-Age=0") && cleared.contains("Secure"),
        "{cleared}"
    );
    assert!(whoami(cookie).await.starts_with("HTTP/1.1 401"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_plain_text_the_cookie_is_not_secure_and_there_is_no_hsts() {
    let dir = tempfile::tempdir().unwrap();
    let (r, _stop) = serve(cfg(dir.path(), 10)).await;
    let web = router(
        r.farm.clone(),
        WebConfig {
            tokens: Arc::new(Tokens::parse(&tokens_file(), "tokens.toml").unwrap()),
            tls: false,
        },
    );
    let a = support::call(
        &web,
        "POST",
        "/api/login",
        &[("content-type", "application/json")],
        &format!(r#"{{"token":"{ALICE}"}}"#),
    )
    .await;
    assert_eq!(a.status, StatusCode::OK);
    let set = a.headers[axum::http::header::SET_COOKIE].to_str().unwrap();
    assert!(!set.contains("Secure"), "{set}");
    assert!(
        a.headers
            .get(axum::http::header::STRICT_TRANSPORT_SECURITY)
            .is_none()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watch_streams_are_capped_per_connection_and_per_user_and_a_closed_one_frees_its_slot() {
    use fetalfarm_coordinator::farm::service::WatchCaps;
    let dir = tempfile::tempdir().unwrap();
    let mut c = cfg(dir.path(), 10);
    c.watch = WatchCaps {
        per_user: 3,
        per_connection: 2,
    };
    let (r, _stop) = serve(c).await;
    let mut first = as_user(&r, ALICE).await;
    let job = submit(&mut first).await.unwrap();
    let b = submit(&mut as_user(&r, BOB).await).await.unwrap();
    let watch = |mut c: client::Client, id: String| async move {
        c.watch(pb::WatchRequest { job_id: id })
            .await
            .map(|s| s.into_inner())
    };
    // A watch refused (a job alice may not see) gives its slot back at once.
    for _ in 0..4 {
        let e = watch(first.clone(), b.clone()).await.unwrap_err();
        assert_eq!(e.code(), Code::NotFound, "{e:?}");
    }
    // Two streams on one connection; the third on it is refused naming the cap.
    let mut on_first = Vec::new();
    for _ in 0..2 {
        let mut s = watch(first.clone(), job.clone()).await.unwrap();
        s.message().await.unwrap().unwrap();
        on_first.push(s);
    }
    let e = watch(first.clone(), job.clone()).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(
        e.message().contains("max_watch_streams_per_connection")
            && e.message().contains("at most 2"),
        "{}",
        e.message()
    );
    // Another connection of alice's takes her third; a fourth is refused per user.
    let second = as_user(&r, ALICE).await;
    let third_stream = watch(second.clone(), job.clone()).await.unwrap();
    let e = watch(second.clone(), job.clone()).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(
        e.message().contains("max_watch_streams_per_user")
            && e.message().contains("user `alice`")
            && e.message().contains("at most 3"),
        "{}",
        e.message()
    );
    // Bob is not held back by alice's streams.
    let bob = as_user(&r, BOB).await;
    let mut bs = watch(bob, b.clone()).await.unwrap();
    bs.message().await.unwrap().unwrap();
    // Closing a stream frees its slot, per user and per connection: once the coordinator
    // has seen it go, the first connection opens another.
    drop(on_first.pop());
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    let again = loop {
        match watch(first.clone(), job.clone()).await {
            Ok(s) => break s,
            Err(e) => {
                assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
                assert!(
                    std::time::Instant::now() < deadline,
                    "the slot stayed taken"
                );
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    };
    drop((again, third_stream, on_first));
    // All closed: the counts go back to nothing.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let mut opened = Vec::new();
        let mut refused = false;
        for _ in 0..3 {
            match watch(as_user(&r, ALICE).await, job.clone()).await {
                Ok(s) => opened.push(s),
                Err(_) => refused = true,
            }
        }
        if !refused {
            break;
        }
        drop(opened);
        assert!(std::time::Instant::now() < deadline, "slots stayed taken");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
