//! Prometheus metrics in the text exposition format, on a plain HTTP endpoint.
//!
//! One GET route and a fixed body: a few lines over a TCP listener serve it, with no web
//! framework to carry.

use std::fmt::Write as _;
use std::sync::Arc;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

use super::Farm;
use super::store::JobState;

/// The metrics text.
pub fn render(farm: &Farm) -> String {
    let snap = farm.scheduler.snapshot();
    let mut s = String::new();
    let mut gauge = |name: &str, help: &str, v: f64| {
        writeln!(s, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}").unwrap();
    };
    let jobs = farm.store.jobs().unwrap_or_default();
    for st in [
        JobState::Queued,
        JobState::Running,
        JobState::Done,
        JobState::Failed,
        JobState::Cancelled,
    ] {
        let n = jobs.iter().filter(|j| j.state == st).count();
        gauge(
            &format!("fetalfarm_jobs_{}", st.as_str()),
            "Jobs in this state.",
            n as f64,
        );
    }
    gauge(
        "fetalfarm_tasks_queued",
        "Tasks waiting for a worker.",
        snap.queued as f64,
    );
    gauge(
        "fetalfarm_tasks_running",
        "Tasks leased to a worker.",
        snap.running as f64,
    );
    gauge(
        "fetalfarm_workers_alive",
        "Workers seen within a lease time.",
        snap.workers.len() as f64,
    );
    let c = &snap.counters;
    let mut counter = |name: &str, help: &str, v: f64| {
        writeln!(s, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}").unwrap();
    };
    counter(
        "fetalfarm_tasks_submitted_total",
        "Tasks submitted.",
        c.tasks_submitted as f64,
    );
    counter(
        "fetalfarm_tasks_done_total",
        "Tasks completed.",
        c.tasks_done as f64,
    );
    counter(
        "fetalfarm_tasks_failed_total",
        "Tasks failed for good.",
        c.tasks_failed as f64,
    );
    counter(
        "fetalfarm_attempts_retried_total",
        "Attempts started again after an infrastructure failure.",
        c.attempts_retried as f64,
    );
    counter(
        "fetalfarm_attempts_speculative_total",
        "Straggler attempts started again elsewhere.",
        c.attempts_speculative as f64,
    );
    counter(
        "fetalfarm_evaluations_total",
        "Forward runs completed by workers.",
        c.evaluations as f64,
    );
    counter(
        "fetalfarm_task_latency_seconds_sum",
        "Sum of task run times.",
        c.latency_sum,
    );
    counter(
        "fetalfarm_task_latency_seconds_count",
        "Completed tasks timed.",
        c.latency_count as f64,
    );
    writeln!(s, "# HELP fetalfarm_worker_last_seen_seconds Seconds since a worker was last heard from.\n# TYPE fetalfarm_worker_last_seen_seconds gauge").unwrap();
    for (id, name, slots, ago) in &snap.workers {
        writeln!(s, "fetalfarm_worker_last_seen_seconds{{worker=\"{id}\",name=\"{name}\",slots=\"{slots}\"}} {ago:.3}").unwrap();
    }
    s
}

/// Serves `GET /metrics` on `listener` until the process ends.
pub async fn serve(listener: TcpListener, farm: Arc<Farm>) {
    loop {
        let Ok((mut sock, _)) = listener.accept().await else {
            continue;
        };
        let farm = farm.clone();
        tokio::spawn(async move {
            let mut buf = [0u8; 2048];
            let n =
                match tokio::time::timeout(std::time::Duration::from_secs(5), sock.read(&mut buf))
                    .await
                {
                    Ok(Ok(n)) => n,
                    _ => return,
                };
            let head = String::from_utf8_lossy(&buf[..n]);
            let (status, body) = if head.starts_with("GET /metrics") {
                ("200 OK", render(&farm))
            } else if head.starts_with("GET /healthz") {
                ("200 OK", "ok\n".to_string())
            } else {
                ("404 Not Found", "not found\n".to_string())
            };
            let resp = format!(
                "HTTP/1.1 {status}\r\ncontent-type: text/plain; version=0.0.4\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
                body.len()
            );
            let _ = sock.write_all(resp.as_bytes()).await;
        });
    }
}
