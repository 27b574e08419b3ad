//! The docker-compose deployment end to end: the image built from this machine's binaries,
//! a coordinator and two workers in containers, jobs submitted from the host, and faults
//! injected with Docker itself:
//! - one worker killed with `docker kill` mid-job;
//! - one worker cut off the network for 20 s (`docker network disconnect`, then `connect`)
//!   and the coordinator container restarted (`docker restart`) on its store volume.
//!
//! Each ends with results identical to the in-process run, nothing lost or duplicated in the
//! store, and nothing left behind. Needs a Docker engine: `.ci/run` runs these with
//! `--ignored`; without an engine they fail with a clear message.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use fetalfarm_coordinator::client;
use fetalfarm_proto::v1 as pb;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_tests::*;

/// One deployment at a time: the machine has few cores.
static SERIAL: Mutex<()> = Mutex::new(());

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

fn docker(args: &[&str]) -> String {
    run(Command::new("docker").args(args))
}

/// A deployment of deploy/docker-compose.yml under its own project name, image and ports,
/// taken down (volumes too) and its image removed when dropped.
struct Compose {
    project: String,
    image: String,
    env: Vec<(String, String)>,
    dir: tempfile::TempDir,
    client_token: String,
    port: u16,
    metrics_port: u16,
}

impl Compose {
    /// Builds the image and starts the deployment.
    fn up(name: &str) -> Self {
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
        let pid = std::process::id();
        let tag = format!("fetalfarm:e2e-{pid}-{name}");
        let built = run(Command::new(repo().join("deploy/build-image.sh")).arg(&tag));
        assert_eq!(built.trim(), tag);
        let dir = tempfile::tempdir().unwrap();
        let env_file = dir.path().join("fetalfarm.env");
        let client_token = format!("compose-client-{pid}-{name}-4b7f1e08d93c6a25");
        std::fs::write(
            &env_file,
            format!(
                "FETALFARM_WORKER_TOKEN=compose-worker-{pid}-{name}-9d2e7b41c6f08a35\nFETALFARM_CLIENT_TOKEN={client_token}\n"
            ),
        )
        .unwrap();
        let (port, metrics_port) = (free_port(), free_port());
        let compose = Compose {
            project: format!("ffe2e{pid}{name}"),
            image: tag.clone(),
            env: vec![
                ("FETALFARM_IMAGE".into(), tag),
                ("FETALFARM_ENV_FILE".into(), env_file.display().to_string()),
                ("FETALFARM_PORT".into(), port.to_string()),
                ("FETALFARM_METRICS_PORT".into(), metrics_port.to_string()),
            ],
            dir,
            client_token,
            port,
            metrics_port,
        };
        run(compose.cmd().args(["up", "-d"]));
        compose
    }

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

    fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// The container of a service (`worker`, 1 or 2; `coordinator`, 1).
    fn container(&self, service: &str, k: u32) -> String {
        format!("{}_{service}_{k}", self.project)
    }

    /// A client of the coordinator container, waiting for it to answer.
    async fn client(&self) -> client::Client {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            match client::connect(&self.url(), Some(&self.client_token), None).await {
                Ok(c) => return c,
                Err(e) if Instant::now() > deadline => {
                    panic!("coordinator container unreachable: {e:#}")
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            }
        }
    }

    /// Submits `spec` from the host with the CLI, as a researcher would; its job id.
    fn submit(&self, spec: &JobSpec) -> String {
        let job_file = self.dir.path().join("job.toml");
        std::fs::write(&job_file, toml::to_string(spec).unwrap()).unwrap();
        let out = run(Command::new(bin_dir().join("fetalfarm"))
            .args(["submit", "--coordinator", &self.url(), "--job"])
            .arg(&job_file)
            .env("FETALFARM_CLIENT_TOKEN", &self.client_token));
        let id = out.trim().to_string();
        assert!(id.starts_with('j'), "job id {id:?}");
        id
    }

    /// A metric of the coordinator container (0 while it does not answer).
    fn metric(&self, name: &str) -> f64 {
        use std::io::{Read, Write};
        let Ok(mut s) = std::net::TcpStream::connect(("127.0.0.1", self.metrics_port)) else {
            return 0.0;
        };
        let _ = s.write_all(b"GET /metrics HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n");
        let mut out = String::new();
        let _ = s.read_to_string(&mut out);
        out.lines()
            .find_map(|l| l.strip_prefix(&format!("{name} ")))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(0.0)
    }

    /// Stops the coordinator and counts, in a copy of its store, the rows of job `id`:
    /// (stage results, driver states, block pieces left).
    fn stored_rows(&self, id: &str) -> (i64, i64, i64) {
        run(self.cmd().args(["stop", "-t", "10", "coordinator"]));
        let copy = self.dir.path().join("store");
        let from = format!("{}:/data/.", self.container("coordinator", 1));
        docker(&["cp", &from, copy.to_str().unwrap()]);
        let conn = rusqlite::Connection::open(copy.join("fetalfarm.db")).unwrap();
        let count = |table: &str| -> i64 {
            conn.query_row(
                &format!("SELECT COUNT(*) FROM {table} WHERE job = ?1"),
                [id],
                |r| r.get(0),
            )
            .unwrap()
        };
        (count("results"), count("drivers"), count("pieces"))
    }

    /// Takes the deployment down and checks that nothing is left behind.
    fn down(self) {
        let project = self.project.clone();
        drop(self);
        let label = format!("label=com.docker.compose.project={project}");
        for what in [["ps", "-a"], ["network", "ls"], ["volume", "ls"]] {
            let left = run(Command::new("docker")
                .args(what)
                .args(["-q", "--filter", &label]));
            assert!(left.trim().is_empty(), "left behind ({}): {left}", what[0]);
        }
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
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let t0 = Instant::now();
    let compose = Compose::up("kill");
    let spec = small_job();
    let want = reference(&spec);
    runtime().block_on(async {
        let mut c = compose.client().await;
        let id = compose.submit(&spec);
        wait_for(&mut c, &id, Duration::from_secs(120), |s| {
            s.evaluations > 0 || s.stages_done > 0
        })
        .await;
        docker(&["kill", &compose.container("worker", 1)]);
        let st = wait_for(&mut c, &id, Duration::from_secs(300), is_final).await;
        assert_eq!(st.state, pb::JobState::Done as i32, "{st:?}");
        assert_identical(&want, &farm_results(&mut c, &id).await);
    });
    compose.down();
    eprintln!("compose end to end: {:.1} s", t0.elapsed().as_secs_f64());
}

#[test]
#[ignore = "needs a Docker engine; .ci/run runs it"]
fn compose_worker_cut_off_and_coordinator_restarted_identical_results() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let t0 = Instant::now();
    let compose = Compose::up("cut");
    // Long enough to outlast both faults (about 30 s from the first task to the end of the
    // cut): 36 guesses of a PSI box that shrinks slowly, then LM, about a minute of work for
    // the two workers on an idle 2-core machine (six guesses ended in 10 s, before the cut).
    let mut spec = small_job();
    spec.guesses = 36;
    spec.psi.budget = 20_001;
    spec.psi.shrink_failure = 0.9;
    // The library run, in this process while the deployment works.
    let reference_run = {
        let spec = spec.clone();
        std::thread::spawn(move || reference(&spec))
    };
    let stages = spec.guesses as i64 * 2;
    let id = runtime().block_on(async {
        let mut c = compose.client().await;
        let id = compose.submit(&spec);
        let deadline = Instant::now() + Duration::from_secs(120);
        while compose.metric("fetalfarm_tasks_done_total") < 5.0 {
            assert!(Instant::now() < deadline, "no task done");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        // The coordinator container restarted (SIGTERM, then a new process on the same
        // store volume): the job resumes where its store says, the workers reconnect.
        docker(&["restart", "-t", "5", &compose.container("coordinator", 1)]);
        // The published port may accept a connection before the new process listens, so
        // the first calls may be refused: ask again until it answers.
        let (c2, st) = {
            let deadline = Instant::now() + Duration::from_secs(60);
            loop {
                let mut c2 = compose.client().await;
                match c2.status(pb::JobRef { job_id: id.clone() }).await {
                    Ok(st) => break (c2, st.into_inner()),
                    Err(e) => {
                        assert!(
                            Instant::now() < deadline,
                            "the restarted coordinator does not answer: {e}"
                        );
                        tokio::time::sleep(Duration::from_millis(500)).await;
                    }
                }
            }
        };
        assert!(!is_final(&st), "the job ended before the restart: {st:?}");
        drop(c);
        c = c2;
        let deadline = Instant::now() + Duration::from_secs(120);
        let done_before = compose.metric("fetalfarm_tasks_done_total");
        while compose.metric("fetalfarm_tasks_done_total") < done_before + 5.0 {
            assert!(Instant::now() < deadline, "no task done after the restart");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        // One worker cut off the network for 20 s: its leases expire and its tasks go to
        // the other; its late answers are not used, and it comes back by itself.
        let network = format!("{}_default", compose.project);
        let victim = compose.container("worker", 1);
        docker(&["network", "disconnect", &network, &victim]);
        tokio::time::sleep(Duration::from_secs(20)).await;
        docker(&["network", "connect", &network, &victim]);
        let st = status(&mut c, &id).await;
        assert!(
            !is_final(&st),
            "the job ended while the worker was cut off: {st:?}"
        );
        let st = wait_for(&mut c, &id, Duration::from_secs(400), is_final).await;
        assert_eq!(st.state, pb::JobState::Done as i32, "{st:?}");
        let got = farm_results(&mut c, &id).await;
        assert_eq!(got.len() as i64, stages, "one result per guess and stage");
        let want = reference_run.join().unwrap();
        assert_identical(&want, &got);
        id
    });
    // Nothing lost or doubled in the store: one row per guess and stage, one driver state
    // per guess, no piece of a block left behind.
    let (results, drivers, pieces) = compose.stored_rows(&id);
    assert_eq!(
        (results, drivers, pieces),
        (stages, spec.guesses as i64, 0),
        "stored rows of the job: results, driver states, pieces"
    );
    compose.down();
    eprintln!(
        "compose faults (a worker cut off 20 s, the coordinator restarted): {:.1} s",
        t0.elapsed().as_secs_f64()
    );
}
