//! The `fetalfarm-worker` binary as an operator starts it.

use std::process::Command;

fn worker() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fetalfarm-worker"))
}

#[test]
fn bad_flags_are_refused_with_a_clear_message() {
    let o = worker()
        .args(["--coordinator", "http://127.0.0.1:1", "--slots", "0"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--slots"));
    let o = worker()
        .env_remove("FETALFARM_COORDINATOR")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--coordinator"));
}

#[test]
fn a_worker_waits_for_an_absent_coordinator_and_stops_on_sigterm() {
    // Nothing listens on this port: the worker keeps retrying (it never exits on its own),
    // and a SIGTERM ends it cleanly.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut child = worker()
        .args([
            "--coordinator",
            &format!("http://127.0.0.1:{port}"),
            "--drain-timeout",
            "1",
        ])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(800));
    assert!(child.try_wait().unwrap().is_none(), "the worker gave up");
    Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status()
        .unwrap();
    let st = child.wait().unwrap();
    assert!(st.success(), "{st:?}");
}
