//! The docker-compose deployment end to end: the image built from this machine's binaries,
//! a coordinator and two workers in containers, a job submitted from the host, one worker
//! killed with `docker kill` mid-job, results identical to the in-process run, and nothing
//! left behind. Needs a Docker engine: `.ci/run` runs it with `--ignored`; without an engine
//! it fails with a clear message.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use fetalfarm_coordinator::client;
use fetalfarm_proto::v1 as pb;
use fetalfarm_tests::*;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn run(cmd: &mut Command) -> String {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

struct Compose {
    project: String,
    image: String,
    env: Vec<(String, String)>,
}

impl Compose {
    fn cmd(&self) -> Command {
        let mut c = Command::new("docker-compose");
        c.arg("-p")
            .arg(&self.project)
            .arg("-f")
            .arg(repo().join("deploy/docker-compose.yml"));
        for (k, v) in &self.env {
            c.env(k, v);
        }
        c
    }
}

impl Drop for Compose {
    fn drop(&mut self) {
        let _ = self
            .cmd()
            .args(["down", "-v", "--remove-orphans", "-t", "2"])
            .output();
        let _ = Command::new("docker")
            .args(["rmi", "-f", &self.image])
            .output();
    }
}

#[test]
#[ignore = "needs a Docker engine; .ci/run runs it"]
fn compose_two_workers_one_killed_identical_results() {
    let t0 = Instant::now();
    let info = Command::new("docker")
        .args(["info", "--format", "{{.ServerVersion}}"])
        .output();
    match info {
        Ok(o) if o.status.success() => {}
        Ok(o) => panic!(
            "no Docker engine reachable: {}",
            String::from_utf8_lossy(&o.stderr)
        ),
        Err(e) => panic!("no docker command: {e}"),
    }
    bin_dir(); // the release binaries the image is made of
    let tag = format!("fetalfarm:e2e-{}", std::process::id());
    let built = run(Command::new(repo().join("deploy/build-image.sh")).arg(&tag));
    assert_eq!(built.trim(), tag);
    let dir = tempfile::tempdir().unwrap();
    let env_file = dir.path().join("fetalfarm.env");
    let client_token = format!("compose-client-{}", std::process::id());
    std::fs::write(
        &env_file,
        format!(
            "FETALFARM_WORKER_TOKEN=compose-worker-{}\nFETALFARM_CLIENT_TOKEN={client_token}\n",
            std::process::id()
        ),
    )
    .unwrap();
    let port = free_port();
    let compose = Compose {
        project: format!("ffe2e{}", std::process::id()),
        image: tag.clone(),
        env: vec![
            ("FETALFARM_IMAGE".into(), tag.clone()),
            ("FETALFARM_ENV_FILE".into(), env_file.display().to_string()),
            ("FETALFARM_PORT".into(), port.to_string()),
            ("FETALFARM_METRICS_PORT".into(), free_port().to_string()),
        ],
    };
    run(compose.cmd().args(["up", "-d"]));
    let spec = small_job();
    let want = reference(&spec);
    let url = format!("http://127.0.0.1:{port}");
    runtime().block_on(async {
        let deadline = Instant::now() + Duration::from_secs(60);
        let mut c = loop {
            match client::connect(&url, Some(&client_token), None).await {
                Ok(c) => break c,
                Err(e) if Instant::now() > deadline => {
                    panic!("coordinator container unreachable: {e:#}")
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            }
        };
        // Submitted from the host with the CLI, as a researcher would.
        let job_file = dir.path().join("job.toml");
        std::fs::write(&job_file, toml::to_string(&spec).unwrap()).unwrap();
        let out = run(Command::new(bin_dir().join("fetalfarm"))
            .args(["submit", "--coordinator", &url, "--job"])
            .arg(&job_file)
            .env("FETALFARM_CLIENT_TOKEN", &client_token));
        let id = out.trim().to_string();
        assert!(id.starts_with('j'), "job id {id:?}");
        wait_for(&mut c, &id, Duration::from_secs(120), |s| {
            s.evaluations > 0 || s.stages_done > 0
        })
        .await;
        let victim = format!("{}_worker_1", compose.project);
        run(Command::new("docker").args(["kill", &victim]));
        let st = wait_for(&mut c, &id, Duration::from_secs(300), is_final).await;
        assert_eq!(st.state, pb::JobState::Done as i32, "{st:?}");
        assert_identical(&want, &farm_results(&mut c, &id).await);
    });
    let project = compose.project.clone();
    drop(compose);
    // Nothing left behind.
    let label = format!("label=com.docker.compose.project={project}");
    for what in [["ps", "-a"], ["network", "ls"], ["volume", "ls"]] {
        let left = run(Command::new("docker")
            .args(what)
            .args(["-q", "--filter", &label]));
        assert!(left.trim().is_empty(), "left behind ({}): {left}", what[0]);
    }
    eprintln!("compose end to end: {:.1} s", t0.elapsed().as_secs_f64());
}
