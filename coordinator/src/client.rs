//! The client side: submit a job to a coordinator, watch it with progress bars, fetch its
//! results and write the same files as `fetalfarm run`.

use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use fetalfarm_proto::v1 as pb;
use fetalfarm_proto::v1::client_service_client::ClientServiceClient;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::limits;
use fetalfarm_shared::methods::study::method_stats;
use fetalfarm_shared::report::study::{Study, write_study};
use fetalfarm_worker::Token;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use tonic::codegen::InterceptedService;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};

pub type Client = ClientServiceClient<InterceptedService<Channel, Token>>;

/// Connects to a coordinator (`http://…` or `https://…`, trusting `ca_pem` when given).
pub async fn connect(
    url: &str,
    token: Option<&str>,
    ca_pem: Option<&[u8]>,
) -> anyhow::Result<Client> {
    let mut ep = Endpoint::from_shared(url.to_string())
        .with_context(|| format!("coordinator address {url}"))?
        .connect_timeout(fetalfarm_shared::limits::CONNECT_TIMEOUT)
        .http2_keep_alive_interval(Duration::from_secs(20))
        .keep_alive_while_idle(true);
    if url.starts_with("https://") {
        let mut tls = ClientTlsConfig::new().with_enabled_roots();
        if let Some(ca) = ca_pem {
            tls = tls.ca_certificate(tonic::transport::Certificate::from_pem(ca));
        }
        ep = ep.tls_config(tls)?;
    }
    let ch = ep
        .connect()
        .await
        .with_context(|| format!("connecting to {url}"))?;
    Ok(
        ClientServiceClient::with_interceptor(ch, Token::new(token)?)
            .max_decoding_message_size(crate::server::MAX_MESSAGE)
            .max_encoding_message_size(crate::server::MAX_MESSAGE),
    )
}

/// The request for `spec`: the spec as TOML plus the contents of the files it names (the
/// recordings' inside the spec, as each `[[recording]]`'s `content`).
///
/// Each file is read here, on the submitter's machine, capped at the coordinator's limit for
/// its field; an empty or unreadable one is refused, naming the field and the file (an empty
/// file would ship no content, and the coordinator refuses a path without one).
pub fn submit_request(spec: &JobSpec) -> anyhow::Result<pb::SubmitRequest> {
    let read = |p: &Path, field: &str| {
        let cap = match field {
            "truth" => limits::MAX_TRUTH_BYTES,
            _ => limits::MAX_TARGETS_BYTES,
        };
        fetalfarm_shared::files::read_text(p, cap)
            .map_err(|e| anyhow::anyhow!("job field `{field}`: {e}"))
    };
    let mut shipped = spec.clone();
    for (k, r) in shipped.recordings.iter_mut().enumerate() {
        if r.content.is_none() {
            r.content = Some(read(&r.file, &format!("recording[{k}].file"))?);
        }
    }
    Ok(pb::SubmitRequest {
        spec_toml: toml::to_string(&shipped).context("writing the job spec")?,
        truth_toml: match &spec.truth {
            Some(p) => read(p, "truth")?,
            None => String::new(),
        },
        targets_csv: match &spec.targets {
            Some(p) => read(p, "targets")?,
            None => String::new(),
        },
    })
}

/// Submits a job; returns its id. A refused job's error names the field.
pub async fn submit(client: &mut Client, spec: &JobSpec) -> anyhow::Result<String> {
    let req = submit_request(spec)?;
    let r = client
        .submit(req)
        .await
        .map_err(|s| anyhow::anyhow!("{}", s.message()))?;
    Ok(r.into_inner().job_id)
}

/// The lower-case name of a job state as the CLI, the web page and the Python package show it.
pub fn state_name(s: i32) -> &'static str {
    match pb::JobState::try_from(s).unwrap_or(pb::JobState::Unspecified) {
        pb::JobState::Queued => "queued",
        pb::JobState::Running => "running",
        pb::JobState::Done => "done",
        pb::JobState::Failed => "failed",
        pb::JobState::Cancelled => "cancelled",
        pb::JobState::Parked => "parked",
        pb::JobState::Unspecified => "unknown",
    }
}

/// Whether a job in this state will not change any more by itself (done, failed or
/// cancelled; or parked, which waits for an operator).
pub fn is_final(s: i32) -> bool {
    matches!(
        pb::JobState::try_from(s),
        Ok(pb::JobState::Done
            | pb::JobState::Failed
            | pb::JobState::Cancelled
            | pb::JobState::Parked)
    )
}

/// One line of a job's status.
pub fn status_line(s: &pb::JobStatus) -> String {
    let mut line = format!(
        "{}  {:<9}  {:>3}/{:<3} stages  {:>9} runs  {:>8.1} s  {}",
        s.job_id,
        state_name(s.state),
        s.stages_done,
        s.stages_total,
        s.evaluations,
        s.seconds,
        s.name
    );
    if !s.error.is_empty() {
        line.push_str(&format!("  ({})", s.error));
    }
    line
}

/// Follows a job until it ends, with a bar for the job and one per guess in flight; returns
/// its final status.
pub async fn watch(
    client: &mut Client,
    job_id: &str,
    quiet: bool,
) -> anyhow::Result<pb::JobStatus> {
    let mut stream = client
        .watch(pb::WatchRequest {
            job_id: job_id.to_string(),
        })
        .await
        .map_err(|s| anyhow::anyhow!("{}", s.message()))?
        .into_inner();
    let bars = MultiProgress::new();
    if quiet {
        bars.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let overall = bars.add(ProgressBar::new(1));
    overall.set_style(
        ProgressStyle::with_template(
            "{prefix:>10} [{bar:30}] {pos}/{len} stages  {elapsed} (eta {eta})  {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    overall.set_prefix("job");
    let stage_style = ProgressStyle::with_template("{prefix:>10} [{bar:30}] {msg}")
        .expect("valid template")
        .progress_chars("=> ");
    let mut per_guess: std::collections::BTreeMap<u32, ProgressBar> = Default::default();
    let mut lm_seen: std::collections::BTreeMap<u32, u32> = Default::default();
    let mut last = None;
    while let Some(ev) = stream
        .message()
        .await
        .map_err(|s| anyhow::anyhow!("{}", s.message()))?
    {
        let Some(st) = ev.status.clone() else {
            continue;
        };
        overall.set_length(st.stages_total as u64);
        overall.set_position(st.stages_done as u64);
        overall.set_message(format!("{} runs", st.evaluations));
        if !ev.method.is_empty() {
            let bar = per_guess.entry(ev.guess).or_insert_with(|| {
                let b = bars.add(ProgressBar::new(1000));
                b.set_style(stage_style.clone());
                b
            });
            bar.set_prefix(format!("g{} {}", ev.guess, ev.method));
            bar.set_position((ev.fraction * 1000.0) as u64);
            if ev.lm_max_iterations > 0 {
                let msg = format!(
                    "iteration {}/{}  objective {:.3e}  lambda {:.2e}",
                    ev.lm_iteration, ev.lm_max_iterations, ev.best, ev.lm_lambda
                );
                // Off a terminal (no bars), each new iteration is a line.
                let seen = lm_seen.insert(ev.guess, ev.lm_iteration);
                if !quiet && bars.is_hidden() && seen != Some(ev.lm_iteration) {
                    eprintln!("guess {:>3} {:<7} {msg}", ev.guess, ev.method);
                }
                bar.set_message(msg);
            } else {
                bar.set_message(format!("objective {:.3e}", ev.best));
            }
            if ev.stage_finished {
                let msg = format!(
                    "guess {:>3} {:<7} objective {:.3e}",
                    ev.guess, ev.method, ev.best
                );
                if !quiet {
                    bars.suspend(|| eprintln!("{msg}"));
                }
            }
        }
        let done = is_final(st.state);
        last = Some(st);
        if done {
            break;
        }
    }
    for b in per_guess.values() {
        b.finish_and_clear();
    }
    overall.finish_and_clear();
    let st = match last {
        Some(s) => s,
        None => client
            .status(pb::JobRef {
                job_id: job_id.to_string(),
            })
            .await
            .map_err(|s| anyhow::anyhow!("{}", s.message()))?
            .into_inner(),
    };
    Ok(st)
}

/// Fetches a job's results and writes `report.md`, `results.json`, CSVs and figures.
pub async fn results(client: &mut Client, job_id: &str, out: &Path) -> anyhow::Result<Study> {
    let r = client
        .results(pb::JobRef {
            job_id: job_id.to_string(),
        })
        .await
        .map_err(|s| anyhow::anyhow!("{}", s.message()))?
        .into_inner();
    let study: Study = serde_json::from_slice(&r.study_json).context("reading the results")?;
    let s2 = study.clone();
    let out2 = out.to_path_buf();
    tokio::task::spawn_blocking(move || write_study(&out2, &s2))
        .await?
        .map_err(anyhow::Error::msg)?;
    Ok(study)
}

/// The closing summary of a study (key-parameter errors per method).
pub fn summary(study: &Study) -> Vec<String> {
    match study.job.truth {
        Some(truth) => method_stats(&study.runs, &truth)
            .iter()
            .map(|m| {
                format!(
                    "{:<16} key parameters: mean |x̄| {:.2}%, largest {:.2}% ({})",
                    m.method.label(study.job.metric),
                    m.key_mean_abs_xbar,
                    m.key_max_abs_xbar,
                    m.key_max_param
                )
            })
            .collect(),
        None => Vec::new(),
    }
}
