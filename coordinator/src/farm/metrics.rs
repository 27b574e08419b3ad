//! Prometheus metrics, encoded by `prometheus-client` (OpenMetrics text).
//!
//! Most figures already live in the scheduler and the store, so they are read at scrape time
//! by a [`Collector`] rather than mirrored into separate metric objects; the task latency is
//! a real histogram the scheduler observes.

use std::sync::Arc;

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;

use super::Farm;
use super::store::JobState;

/// The content type of [`render`]'s text.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Reads the farm's figures on each scrape.
struct FarmCollector(Arc<Farm>);

impl std::fmt::Debug for FarmCollector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("FarmCollector")
    }
}

/// A gauge of a count.
fn gauge(enc: &mut DescriptorEncoder<'_>, name: &str, help: &str, v: usize) -> std::fmt::Result {
    let v = i64::try_from(v).unwrap_or(i64::MAX);
    let g = ConstGauge::new(v);
    g.encode(enc.encode_descriptor(name, help, None, g.metric_type())?)
}

/// A counter; the exposition adds `_total` to `name`.
fn counter(enc: &mut DescriptorEncoder<'_>, name: &str, help: &str, v: u64) -> std::fmt::Result {
    let c = ConstCounter::new(v);
    c.encode(enc.encode_descriptor(name, help, None, c.metric_type())?)
}

impl Collector for FarmCollector {
    fn encode(&self, mut enc: DescriptorEncoder<'_>) -> std::fmt::Result {
        let farm = &self.0;
        let snap = farm.scheduler.snapshot();
        let jobs = farm.store.jobs().unwrap_or_default();
        for st in [
            JobState::Queued,
            JobState::Running,
            JobState::Done,
            JobState::Failed,
            JobState::Cancelled,
            JobState::Parked,
        ] {
            let n = jobs.iter().filter(|j| j.state == st).count();
            gauge(
                &mut enc,
                &format!("fetalfarm_jobs_{}", st.as_str()),
                "Jobs in this state.",
                n,
            )?;
        }
        gauge(
            &mut enc,
            "fetalfarm_tasks_queued",
            "Tasks waiting for a worker.",
            snap.queued,
        )?;
        gauge(
            &mut enc,
            "fetalfarm_tasks_running",
            "Tasks leased to a worker.",
            snap.running,
        )?;
        gauge(
            &mut enc,
            "fetalfarm_workers_alive",
            "Workers seen within a lease time.",
            snap.workers.len(),
        )?;
        let g = ConstGauge::new(farm.scheduler.no_worker_seconds());
        g.encode(enc.encode_descriptor(
            "fetalfarm_no_worker_seconds",
            "Seconds with no worker alive while work waits (0: none waits, or workers are alive).",
            None,
            g.metric_type(),
        )?)?;
        let c = &snap.counters;
        for (name, help, v) in [
            (
                "fetalfarm_tasks_submitted",
                "Tasks submitted.",
                c.tasks_submitted,
            ),
            ("fetalfarm_tasks_done", "Tasks completed.", c.tasks_done),
            (
                "fetalfarm_tasks_failed",
                "Tasks failed for good.",
                c.tasks_failed,
            ),
            (
                "fetalfarm_attempts_retried",
                "Attempts started again after an infrastructure failure.",
                c.attempts_retried,
            ),
            (
                "fetalfarm_attempts_speculative",
                "Straggler attempts started again elsewhere.",
                c.attempts_speculative,
            ),
            (
                "fetalfarm_results_refused",
                "Worker answers refused (wrong count, guess or stage; NaN or negative values).",
                c.results_refused,
            ),
            (
                "fetalfarm_store_write_failures",
                "Store writes that failed (a full disk, a locked file) and were tried again.",
                farm.store_write_failures
                    .load(std::sync::atomic::Ordering::Relaxed),
            ),
            (
                "fetalfarm_evaluations",
                "Forward runs completed by workers.",
                c.evaluations,
            ),
        ] {
            counter(&mut enc, name, help, v)?;
        }
        let g = ConstGauge::new(0.0);
        let mut family = enc.encode_descriptor(
            "fetalfarm_worker_last_seen_seconds",
            "Seconds since a worker was last heard from.",
            None,
            g.metric_type(),
        )?;
        for (id, name, slots, ago) in &snap.workers {
            let labels = [
                ("worker", id.clone()),
                ("name", name.clone()),
                ("slots", slots.to_string()),
            ];
            ConstGauge::new(*ago).encode(family.encode_family(&labels)?)?;
        }
        Ok(())
    }
}

/// The registry of a farm: the collector above and the scheduler's latency histogram.
pub fn registry(farm: Arc<Farm>) -> Registry {
    let mut r = Registry::default();
    r.register(
        "fetalfarm_task_latency_seconds",
        "Run time of completed tasks",
        farm.scheduler.latency.clone(),
    );
    r.register_collector(Box::new(FarmCollector(farm)));
    r
}

/// The metrics text of `registry`.
pub fn render(registry: &Registry) -> String {
    let mut s = String::new();
    prometheus_client::encoding::text::encode(&mut s, registry)
        .expect("writing to a String cannot fail");
    s
}
