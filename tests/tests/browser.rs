//! The web page in a real headless browser (Chromium from Debian's packages, which
//! `.ci/run` installs when missing): a coordinator process serving `--http`, a worker
//! process, a small job run to the end; then the jobs page and the job page loaded,
//! their DOM after the scripts ran checked (the job row, the SVG plots, no JavaScript
//! errors), and screenshots written at desktop and phone width.
//!
//! Chromium is driven by its command line (`--headless --dump-dom`, `--screenshot`):
//! nothing to build or install beyond the browser, and the page's own scripts record any
//! error into the DOM as well as the console, which Chromium logs to stderr.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use fetalfarm_tests::*;

fn chromium() -> PathBuf {
    for c in ["chromium", "chromium-browser", "google-chrome"] {
        if let Ok(o) = Command::new("sh")
            .args(["-c", &format!("command -v {c}")])
            .output()
            && o.status.success()
        {
            return PathBuf::from(String::from_utf8_lossy(&o.stdout).trim());
        }
    }
    panic!("no Chromium: install it (apt-get install -y chromium); .ci/run does");
}

/// Runs Chromium headless on `url`; returns stdout and the console lines of stderr.
fn browse(profile: &Path, url: &str, extra: &[String]) -> (String, Vec<String>) {
    let o = Command::new(chromium())
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--hide-scrollbars",
            "--enable-logging=stderr",
            "--v=0",
            // Virtual time: the page's polling and fetches run to a fixed budget.
            "--virtual-time-budget=6000",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(extra)
        .arg(url)
        .stdin(Stdio::null())
        .output()
        .expect("run chromium");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "chromium failed on {url}:\n{err}");
    let console = err
        .lines()
        .filter(|l| l.contains(":CONSOLE") || l.contains("Uncaught"))
        .map(str::to_string)
        .collect();
    (String::from_utf8_lossy(&o.stdout).into_owned(), console)
}

fn count(hay: &str, needle: &str) -> usize {
    hay.matches(needle).count()
}

#[test]
#[ignore = "needs Chromium; .ci/run installs it and runs this"]
fn the_page_shows_a_finished_job_with_its_plots_in_chromium() {
    let dir = tempfile::tempdir().unwrap();
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("browser");
    std::fs::create_dir_all(&out).unwrap();

    // A coordinator without a client token (loopback): the page is open, as for `run --http`.
    let (port, http) = (free_port(), free_port());
    let mut coord = Command::new(bin_dir().join("fetalfarm"))
        .args(["serve", "--listen", &format!("127.0.0.1:{port}"), "--db"])
        .arg(dir.path().join("fetalfarm.db"))
        .args(["--http", &format!("127.0.0.1:{http}")])
        .env("FETALFARM_WORKER_TOKEN", WORKER_TOKEN)
        .env_remove("FETALFARM_CLIENT_TOKEN")
        .stderr(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .map(Proc)
        .expect("start the coordinator");
    let url = format!("http://127.0.0.1:{port}");
    let _w = worker(&url, 1, 2, "browser-test");

    // A growth-restricted patient (placental resistance up 60%, brain sparing), case C.
    let patient = dir.path().join("patient.toml");
    std::fs::write(
        &patient,
        "[parameters]\nR_PLAC = 5.44\nR_BR = 8.4\nC_PLAC = 0.18\n",
    )
    .unwrap();
    let mut spec = small_job();
    spec.truth = Some(patient);
    let rt = runtime();
    let id = rt.block_on(async {
        let mut c = connect(&url).await;
        let id = fetalfarm_coordinator::client::submit(&mut c, &spec)
            .await
            .unwrap();
        let st = wait_for(&mut c, &id, Duration::from_secs(300), is_final).await;
        assert_eq!(
            st.state,
            fetalfarm_proto::v1::JobState::Done as i32,
            "{st:?}"
        );
        id
    });

    let base = format!("http://127.0.0.1:{http}");
    let profile = dir.path().join("profile");

    // The jobs page: the job's row, done.
    let (dom, console) = browse(&profile, &format!("{base}/"), &["--dump-dom".into()]);
    assert!(
        dom.contains(&format!(r#"<tr data-job="{id}" data-state="done">"#)),
        "no done row for {id}:\n{dom}"
    );
    assert!(
        dom.contains(r#"<pre id="console-errors" class="errors" hidden="">"#),
        "{dom}"
    );
    assert!(console.is_empty(), "console output on /: {console:#?}");

    // The job page: a card per guess with its objective plot, a tracing plot per observed
    // tracing, the parameter table and the files.
    let page = format!("{base}/jobs/{id}");
    let (dom, console) = browse(&profile, &page, &["--dump-dom".into()]);
    assert!(
        console.is_empty(),
        "console output on the job page: {console:#?}"
    );
    assert!(
        dom.contains(r#"<pre id="console-errors" class="errors" hidden="">"#),
        "{dom}"
    );
    assert!(dom.contains(r#"data-state="done""#), "{dom}");
    assert_eq!(count(&dom, r#"<div class="guess""#), 2, "{dom}");
    assert_eq!(
        count(&dom, r#"<svg viewBox="0 0 320 110" class="objective""#),
        2,
        "{dom}"
    );
    let fit = dom
        .split(r#"<div id="fit" class="fit">"#)
        .nth(1)
        .expect("the fit section");
    // Case C observes six tracings.
    assert_eq!(
        count(fit.split("</section>").next().unwrap(), "<svg"),
        6,
        "{fit}"
    );
    let params = dom
        .split(r#"<table id="params" class="params">"#)
        .nth(1)
        .unwrap();
    assert_eq!(
        count(params.split("</table>").next().unwrap(), "<tr") - 1,
        72
    );
    assert!(
        dom.contains("results.json</a>") && dom.contains("report.md</a>"),
        "{dom}"
    );

    // Screenshots, desktop and phone width.
    for (name, size) in [
        ("job-desktop.png", "1280,2200"),
        ("job-phone.png", "390,3600"),
    ] {
        let png = out.join(name);
        let _ = std::fs::remove_file(&png);
        browse(
            &profile,
            &page,
            &[
                format!("--window-size={size}"),
                format!("--screenshot={}", png.display()),
            ],
        );
        let bytes = std::fs::read(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
        assert!(
            bytes.starts_with(b"\x89PNG") && bytes.len() > 20_000,
            "{}",
            png.display()
        );
        eprintln!("screenshot: {}", png.display());
    }
    coord.kill();
}
