//! A request names no file on the coordinator: a Submit whose spec names a path in `truth`,
//! `targets` or a `[[recording]]`'s `file` without shipping its content is refused, naming
//! the field, and nothing is opened.
//!
//! The paths named are a FIFO, which blocks whoever opens it for reading until a writer
//! comes (so a coordinator that opened it would hang, and a reader left waiting on it is
//! seen: a non-blocking open for writing succeeds only while a reader has it open), a file
//! holding a canary string that must never appear in any answer, and `/dev/zero`.

mod support;

use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;
use std::time::Duration;

use fetalfarm_coordinator::client;
use fetalfarm_proto::v1 as pb;
use tonic::Code;

const TOKEN: &str = "Zq8v3LkP0wXr7TnB5yHc2MdJ9sFa4GeU";
const CANARY: &str = "CANARY-7f3e9b21-never-echo-me";

/// A file of the coordinator's own that looks like a patient, a targets CSV and a
/// recording, with the canary in each line.
fn canary_file(dir: &Path) -> std::path::PathBuf {
    let p = dir.join("secret.toml");
    let text = format!(
        "# {CANARY}\n[parameters]\nR_PLAC = 5.78 # {CANARY}\nt,{CANARY}\n0.0,1.0\n0.1,2.0\n"
    );
    std::fs::write(&p, text).unwrap();
    p
}

fn fifo(dir: &Path) -> std::path::PathBuf {
    let p = dir.join("pipe");
    let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo");
    p
}

/// Whether some process has the FIFO open for reading (a non-blocking open for writing
/// fails with ENXIO when nobody does).
fn fifo_has_reader(p: &Path) -> bool {
    match std::fs::OpenOptions::new()
        .write(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(p)
    {
        Ok(_) => true,
        Err(e) => {
            assert_eq!(e.raw_os_error(), Some(libc::ENXIO), "{e}");
            false
        }
    }
}

/// A coordinator with its store in `dir`, and a client of it.
async fn coordinator(
    dir: &Path,
) -> (
    fetalfarm_coordinator::server::Running,
    support::StopSwitch,
    client::Client,
) {
    let mut cfg = support::serve_config(dir);
    cfg.client_token = Some(TOKEN.into());
    let (r, stop) = support::serve(cfg).await;
    let c = client::connect(&format!("http://{}", r.addr), Some(TOKEN), None)
        .await
        .unwrap();
    (r, stop, c)
}

/// The specs to try, each with the field its refusal must name and what it ships.
fn attempts(path: &str) -> Vec<(String, &'static str, pb::SubmitRequest)> {
    let patient = "[parameters]\nR_PLAC = 5.78\n".to_string();
    let req = |spec: String, truth: &str, targets: &str| pb::SubmitRequest {
        spec_toml: spec,
        truth_toml: truth.into(),
        targets_csv: targets.into(),
    };
    let small =
        "method = \"psi\"\nguesses = 1\nfree = [\"R_PLAC\"]\n[psi]\nblock = 10\nbudget = 21\n";
    vec![
        (
            format!("truth: nothing shipped, {path}"),
            "truth",
            req(format!("case = \"B\"\ntruth = {path:?}\n{small}"), "", ""),
        ),
        (
            format!("targets: nothing shipped, {path}"),
            "targets",
            req(format!("case = \"B\"\ntargets = {path:?}\n{small}"), "", ""),
        ),
        (
            format!("targets named, the truth shipped, {path}"),
            "targets",
            req(
                format!("case = \"B\"\ntruth = \"p.toml\"\ntargets = {path:?}\n{small}"),
                &patient,
                "",
            ),
        ),
        (
            format!("recording: no content, {path}"),
            "recording[0].file",
            req(
                format!(
                    "{small}[[recording]]\ntracing = \"Q_PLAC\"\nunit = \"ml/s\"\nfile = {path:?}\n"
                ),
                "",
                "",
            ),
        ),
        (
            format!("second recording: no content, {path}"),
            "recording[1].file",
            req(
                format!(
                    "{small}[[recording]]\ntracing = \"Q_PLAC\"\nunit = \"ml/s\"\nfile = \"a.csv\"\n\
                     content = \"t,value\\n0,1\\n0.1,2\\n\"\n\
                     [[recording]]\ntracing = \"p_UV\"\nunit = \"mmHg\"\nfile = {path:?}\n"
                ),
                "",
                "",
            ),
        ),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_submit_naming_a_coordinator_file_is_refused_without_opening_it() {
    let dir = tempfile::tempdir().unwrap();
    let pipe = fifo(dir.path());
    let secret = canary_file(dir.path());
    let (_r, _stop, mut c) = coordinator(dir.path()).await;
    let paths = [
        pipe.display().to_string(),
        secret.display().to_string(),
        "/dev/zero".to_string(),
        "/proc/self/environ".to_string(),
        // Relative to the coordinator's working directory: still nothing is opened.
        "Cargo.toml".to_string(),
    ];
    let mut tried = 0;
    for path in &paths {
        for (what, field, req) in attempts(path) {
            // A coordinator that opened the FIFO would block here: the refusal must come at once.
            let answer = tokio::time::timeout(Duration::from_secs(20), c.submit(req))
                .await
                .unwrap_or_else(|_| panic!("{what}: no answer in 20 s (was the file opened?)"));
            let status = answer.expect_err(&what);
            assert_eq!(status.code(), Code::InvalidArgument, "{what}: {status:?}");
            let msg = status.message();
            assert!(
                msg.starts_with(&format!("job field `{field}`:")),
                "{what}: {msg}"
            );
            assert!(msg.contains("did not come with the job"), "{what}: {msg}");
            assert!(!msg.contains(CANARY), "{what}: the canary came back: {msg}");
            assert!(msg.len() < 600, "{what}: {} bytes", msg.len());
            assert!(!fifo_has_reader(&pipe), "{what}: the FIFO was opened");
            tried += 1;
        }
    }
    assert_eq!(tried, 25);
    // No job was stored for any of them.
    let jobs = c
        .list(pb::ListRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(jobs.jobs.is_empty(), "{:?}", jobs.jobs);
}

/// The caller's own shipped data is quoted in an error at most as a short excerpt, however
/// long the offending line.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_error_quotes_at_most_a_short_excerpt_of_the_callers_data() {
    let dir = tempfile::tempdir().unwrap();
    let (_r, _stop, mut c) = coordinator(dir.path()).await;
    let long = "x".repeat(50_000);
    for (spec, truth, targets, field) in [
        (
            format!("case = \"B\"\nname = {long}\n"),
            String::new(),
            String::new(),
            "job",
        ),
        (
            "case = \"B\"\ntruth = \"p.toml\"\n".to_string(),
            format!("[parameters]\nR_PLAC = {long}\n"),
            String::new(),
            "truth",
        ),
        (
            "case = \"B\"\ntargets = \"t.csv\"\n".to_string(),
            String::new(),
            format!("t,{long}\n0,1\n"),
            "targets",
        ),
    ] {
        let status = c
            .submit(pb::SubmitRequest {
                spec_toml: spec,
                truth_toml: truth,
                targets_csv: targets,
            })
            .await
            .expect_err(field);
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        let msg = status.message();
        assert!(msg.contains(&format!("`{field}`")), "{field}: {msg}");
        assert!(msg.len() < 1000, "{field}: {} bytes: {msg}", msg.len());
    }
}
