//! The store's protection: one coordinator per store, files that are no store refused,
//! damage found (at the start, while serving) and answered with NOT_SERVING and refusals,
//! online backups and their restore, and a store of 0.1.0 taken up where it stopped.

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use fetalfarm_coordinator::client;
use fetalfarm_coordinator::farm::store::{APPLICATION_ID, JobState, SCHEMA_VERSION, Store};
use fetalfarm_coordinator::server::{Running, ServeConfig};
use fetalfarm_proto::v1 as pb;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::driver::GuessDriver;
use fetalfarm_shared::methods::study::psi_result;
use support::StopSwitch;
use tonic_health::pb::health_check_response::ServingStatus;

fn fetalfarm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fetalfarm"))
}

/// `fetalfarm backup --db DB --to TO`, run to its end.
fn backup_cli(db: &Path, to: &Path) -> std::process::Output {
    fetalfarm()
        .args(["backup", "--db"])
        .arg(db)
        .arg("--to")
        .arg(to)
        .output()
        .unwrap()
}

/// A small PSI job: case C, one guess, four free parameters, 161 runs.
fn small_job() -> JobSpec {
    let mut s = JobSpec {
        case: Some("C".into()),
        method: "psi".into(),
        guesses: 1,
        seed: 7,
        free: Some(
            ["R_BR", "R_PLAC", "C_PLAC", "E_sysL"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
        ),
        ..JobSpec::default()
    };
    s.psi.block = 40;
    s.psi.budget = 161;
    s
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// A worker in this process with one thread, until the switch is thrown.
fn worker(url: &str) -> (tokio::task::JoinHandle<anyhow::Result<()>>, StopSwitch) {
    let mut w = fetalfarm_worker::WorkerConfig::new(url, 1);
    w.threads = 1;
    w.name = "w".into();
    w.drain_timeout = Duration::from_millis(200);
    let stop = StopSwitch::default();
    (tokio::spawn(fetalfarm_worker::run(w, stop.signal())), stop)
}

async fn connect(r: &Running) -> client::Client {
    client::connect(&format!("http://{}", r.addr), None, None)
        .await
        .unwrap()
}

/// The gRPC health of `service` ("": the server as a whole).
async fn health(r: &Running, service: &str) -> ServingStatus {
    let ch = tonic::transport::Endpoint::from_shared(format!("http://{}", r.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let s = tonic_health::pb::health_client::HealthClient::new(ch)
        .check(tonic_health::pb::HealthCheckRequest {
            service: service.into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    ServingStatus::try_from(s).unwrap()
}

/// Polls `f` every 20 ms until it is true, for at most `secs` seconds.
async fn until(secs: u64, what: &str, mut f: impl AsyncFnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while !f().await {
        assert!(Instant::now() < deadline, "not within {secs} s: {what}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The PSI evaluations stored in the driver state of guess 0 of job `id`.
fn evaluations(store: &Store, id: &str) -> usize {
    store
        .driver(id, 0)
        .unwrap()
        .and_then(|d| d.psi().map(|p| p.evaluations()))
        .unwrap_or(0)
}

/// Writes seeded random bytes over the middle page of a closed store; returns its number.
fn spoil_middle_page(db: &Path) -> u64 {
    use rand::{RngCore, SeedableRng};
    use std::io::{Seek, SeekFrom, Write};
    let bytes = std::fs::read(db).unwrap();
    let page = match u16::from_be_bytes([bytes[16], bytes[17]]) {
        1 => 65_536,
        n => u64::from(n),
    };
    let pages = bytes.len() as u64 / page;
    assert!(
        pages >= 8,
        "{pages} pages: too small a store to spoil its middle"
    );
    let n = pages / 2 + 1;
    let mut junk = vec![0u8; page as usize];
    rand::rngs::StdRng::seed_from_u64(11).fill_bytes(&mut junk);
    let mut f = std::fs::OpenOptions::new().write(true).open(db).unwrap();
    f.seek(SeekFrom::Start((n - 1) * page)).unwrap();
    f.write_all(&junk).unwrap();
    f.sync_all().unwrap();
    n
}

/// The error a watch ends with (within 10 s), its events before it skipped.
async fn watch_error(stream: &mut tonic::Streaming<pb::JobEvent>) -> tonic::Status {
    tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match stream.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => panic!("the watch ended without an error"),
                Err(s) => break s,
            }
        }
    })
    .await
    .expect("the watch ends")
}

fn cfg_at(db: &Path) -> ServeConfig {
    let mut c = support::serve_config(db.parent().unwrap());
    c.db = db.to_path_buf();
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_coordinator_on_a_store_is_refused_naming_the_store_and_its_holder() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = support::serve_config(dir.path());
    let db = cfg.db.clone();
    let (first, stop) = support::serve(cfg.clone()).await;
    let holder = format!("pid {} on ", std::process::id());

    // In this process...
    let e = fetalfarm_coordinator::server::start(cfg.clone(), std::future::pending())
        .await
        .err()
        .expect("refused")
        .to_string();
    assert!(
        e.contains(&format!("the job store {} is in use", db.display())),
        "{e}"
    );
    assert!(e.contains(&holder) && e.contains("since 20"), "{e}");

    // ... and as `serve` and `run` would be, from another.
    let serve = fetalfarm()
        .args(["serve", "--listen", "127.0.0.1:0", "--db"])
        .arg(&db)
        .output()
        .unwrap();
    let run = fetalfarm()
        .args(["run", "--case", "C", "--guesses", "1", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    for (what, o) in [("serve", serve), ("run", run)] {
        assert!(!o.status.success(), "{what} started");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(&db.display().to_string()), "{what}: {err}");
        assert!(
            err.contains("in use by another coordinator"),
            "{what}: {err}"
        );
        assert!(err.contains(&holder), "{what}: {err}");
        assert!(
            err.contains("deps/store-"),
            "{what}: the holder's command: {err}"
        );
    }

    // The first one is untouched, and once it stops the store is free.
    let mut c = connect(&first).await;
    assert!(c.list(pb::ListRequest {}).await.is_ok());
    stop.stop();
    first.server.await.unwrap().unwrap();
    let (second, _stop) = support::serve(cfg).await;
    assert_eq!(health(&second, "").await, ServingStatus::Serving);
}

#[test]
fn an_empty_or_foreign_file_is_refused_as_a_store() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.db");
    std::fs::write(&empty, b"").unwrap();
    let text = dir.path().join("text.db");
    std::fs::write(
        &text,
        "job,state\nj1,done\n and a few more bytes than a header\n",
    )
    .unwrap();
    for (path, why) in [
        (&empty, "the file is empty (0 bytes)"),
        (&text, "not a SQLite database"),
    ] {
        let o = fetalfarm()
            .args(["serve", "--listen", "127.0.0.1:0", "--db"])
            .arg(path)
            .output()
            .unwrap();
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains(&format!("{} is not a fetalfarm job store", path.display())),
            "{err}"
        );
        assert!(err.contains(why), "{err}");
    }
    assert_eq!(
        std::fs::metadata(&empty).unwrap().len(),
        0,
        "left as it was"
    );
}

/// A store with an unfinished job (a driver state, a stage result, 3000 block pieces),
/// closed.
fn store_with_an_unfinished_job(db: &Path) -> (String, fetalfarm_shared::job::Job) {
    let job = small_job().resolve().unwrap();
    let store = Store::open(db).unwrap();
    store.insert_job("junfinished", "", &job).unwrap();
    store
        .set_state("junfinished", JobState::Running, "")
        .unwrap();
    let driver = GuessDriver::new(&job, 0);
    store.save_driver("junfinished", 0, &driver).unwrap();
    let psi = fetalfarm_shared::methods::psi::Psi::new(job.psi, &job.starts[0], &job.bounds, 1, 0);
    store
        .save_result("junfinished", &psi_result(&job, 0, &psi, 0.1))
        .unwrap();
    let pieces: Vec<_> = (0..3000)
        .map(|k| {
            fetalfarm_coordinator::farm::store::Piece::new("junfinished", 0, 0, k, &[k as f64; 4])
        })
        .collect();
    store.save_pieces(&pieces).unwrap();
    ("junfinished".into(), job)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_damaged_page_makes_the_coordinator_not_serving_and_submits_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("fetalfarm.db");
    let (id, _) = store_with_an_unfinished_job(&db);
    let page = spoil_middle_page(&db);

    let (r, _stop) = support::serve(cfg_at(&db)).await;
    let damage = r.farm.store.damage().expect("found at the start");
    assert!(damage.contains("quick_check"), "{damage}");
    println!("page {page} spoilt: {damage}");
    for service in [
        "",
        "fetalfarm.v1.ClientService",
        "fetalfarm.v1.WorkerService",
    ] {
        assert_eq!(
            health(&r, service).await,
            ServingStatus::NotServing,
            "{service:?}"
        );
    }
    // A submit is refused, saying what is wrong, where, and what to do.
    let mut c = connect(&r).await;
    let e = c
        .submit(client::submit_request(&small_job()).unwrap())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::DataLoss, "{e:?}");
    for part in [
        format!("the job store {} is damaged", db.display()),
        "no job is accepted".into(),
        "restore the latest backup".into(),
    ] {
        assert!(e.message().contains(&part), "{}", e.message());
    }
    // The unfinished job was not resumed, and a watch of it ends with the reason rather
    // than waiting for ever: refused at once when the spoilt page holds the job's own row,
    // else ended after it starts.
    let ended = match c.watch(pb::WatchRequest { job_id: id.clone() }).await {
        Ok(stream) => watch_error(&mut stream.into_inner()).await,
        Err(refused) => refused,
    };
    assert!(ended.message().contains("is damaged"), "{ended:?}");
    assert_eq!(r.farm.scheduler.snapshot().queued, 0, "no task of the job");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn damage_found_while_serving_stops_the_jobs_and_turns_health_off() {
    let dir = tempfile::tempdir().unwrap();
    let (r, _stop) = support::serve(support::serve_config(dir.path())).await;
    assert_eq!(health(&r, "").await, ServingStatus::Serving);
    // The HTTP probe says the same as gRPC health.
    let probe = fetalfarm_coordinator::web::metrics_router(r.farm.clone());
    let ok = support::call(&probe, "GET", "/healthz", &[], "").await;
    assert_eq!((ok.status.as_u16(), ok.text().as_str()), (200, "ok\n"));
    let mut c = connect(&r).await;
    // No worker: the job waits for its first block.
    let id = client::submit(&mut c, &small_job()).await.unwrap();
    let mut stream = c
        .watch(pb::WatchRequest { job_id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert!(stream.message().await.unwrap().is_some());
    until(10, "the job running", async || {
        r.farm.store.job(&id).unwrap().unwrap().state == JobState::Running
    })
    .await;
    // What the periodic check, or SQLite under a driver, notes on finding damage.
    r.farm
        .store
        .mark_damaged("PRAGMA quick_check: Tree 5 page 9: btreeInitPage() returns error code 11");
    until(10, "NOT_SERVING", async || {
        health(&r, "").await == ServingStatus::NotServing
    })
    .await;
    let ended = watch_error(&mut stream).await;
    assert!(ended.message().contains("btreeInitPage"), "{ended:?}");
    let down = support::call(&probe, "GET", "/healthz", &[], "").await;
    assert_eq!(down.status.as_u16(), 503, "{}", down.text());
    assert!(down.text().contains("is damaged"), "{}", down.text());
    let e = client::submit(&mut c, &small_job()).await.unwrap_err();
    assert!(e.to_string().contains("is damaged"), "{e}");
    // The job's driver stopped: its tasks are gone, nothing more was written.
    until(10, "the job's tasks dropped", async || {
        r.farm.scheduler.snapshot().queued == 0
    })
    .await;
    assert_eq!(
        r.farm.store.job(&id).unwrap().unwrap().state,
        JobState::Running,
        "left as the store has it"
    );
}

/// Starts a coordinator on `db` in `rt` (with a worker if `work`), runs `f` on it, and
/// stops both; the runtime is dropped after, and every task with it.
fn with_coordinator<T>(db: &Path, work: bool, f: impl AsyncFnOnce(&Running) -> T) -> T {
    let rt = runtime();
    let out = rt.block_on(async {
        let (r, stop) = support::serve(cfg_at(db)).await;
        let w = work.then(|| worker(&format!("http://{}", r.addr)));
        let out = f(&r).await;
        if let Some((h, s)) = w {
            s.stop();
            let _ = h.await;
        }
        stop.stop();
        let _ = r.server.await;
        out
    });
    drop(rt);
    // Every task was dropped with the runtime; the store is closed once its WAL is gone.
    let wal = PathBuf::from(format!("{}-wal", db.display()));
    let deadline = Instant::now() + Duration::from_secs(10);
    while wal.exists() {
        assert!(Instant::now() < deadline, "the store stays open");
        std::thread::sleep(Duration::from_millis(20));
    }
    out
}

#[test]
fn a_backup_taken_while_serving_restores_and_its_job_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("fetalfarm.db");
    let copy = dir.path().join("backup.db");
    let spec = small_job();
    let (id, at_backup) = with_coordinator(&db, true, async |r| {
        let mut c = connect(r).await;
        let id = client::submit(&mut c, &spec).await.unwrap();
        until(120, "a block stored", async || {
            evaluations(&r.farm.store, &id) >= 40
        })
        .await;
        // Online, beside the coordinator holding the store's lock.
        let o = backup_cli(&db, &copy);
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(
            o.status.success(),
            "{out}{}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            out.contains("1 jobs") && out.contains("integrity check ok"),
            "{out}"
        );
        println!("{}", out.trim());
        let at_backup = Store::open(&copy).map(|s| evaluations(&s, &id)).unwrap();
        assert!(at_backup >= 40, "{at_backup}");
        // An existing file is not overwritten, unless asked, and then only a store.
        let again = backup_cli(&db, &copy);
        assert!(!again.status.success());
        let err = String::from_utf8_lossy(&again.stderr);
        assert!(err.contains(&format!("{} exists", copy.display())), "{err}");
        let notes = dir.path().join("notes.txt");
        std::fs::write(&notes, "keep me").unwrap();
        let e = fetalfarm_coordinator::farm::backup::backup(&db, &notes, true).unwrap_err();
        assert!(e.to_string().contains("is not replaced"), "{e}");
        assert_eq!(std::fs::read_to_string(&notes).unwrap(), "keep me");
        let e = fetalfarm_coordinator::farm::backup::backup(&db, &db, true).unwrap_err();
        assert!(e.to_string().contains("is the store itself"), "{e}");
        (id, at_backup)
    });
    // The store is lost (here: a damaged page). Restore, as docs/OPERATIONS.md says: the
    // coordinator stopped, its WAL files removed, the backup copied over the store.
    spoil_middle_page(&db);
    for suffix in ["-wal", "-shm"] {
        let _ = std::fs::remove_file(PathBuf::from(format!("{}{suffix}", db.display())));
    }
    std::fs::copy(&copy, &db).unwrap();
    let st = with_coordinator(&db, true, async |r| {
        assert_eq!(r.farm.store.damage(), None);
        assert!(evaluations(&r.farm.store, &id) >= at_backup);
        let mut c = connect(r).await;
        client::watch(&mut c, &id, true).await.unwrap()
    });
    assert_eq!(st.state, pb::JobState::Done as i32, "{st:?}");
    assert_eq!((st.stages_done, st.stages_total), (1, 1), "{st:?}");
}

#[test]
fn a_store_of_0_1_0_is_migrated_and_its_job_resumes_to_the_end() {
    // Written by 0.1.0 (before stores were marked): a PSI job of 161 runs, 80 of them
    // told, stopped mid-way.
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/store-0.1.0.db");
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("fetalfarm.db");
    std::fs::copy(&fixture, &db).unwrap();
    let pragma = |name: &str| -> i32 {
        rusqlite::Connection::open(&db)
            .unwrap()
            .query_row(&format!("PRAGMA {name}"), [], |r| r.get(0))
            .unwrap()
    };
    assert_eq!((pragma("application_id"), pragma("user_version")), (0, 0));
    let (id, st) = with_coordinator(&db, false, async |r| {
        let jobs = r.farm.store.jobs().unwrap();
        assert_eq!(jobs.len(), 1);
        let id = jobs[0].id.clone();
        assert_eq!(jobs[0].state, JobState::Running);
        assert!(
            evaluations(&r.farm.store, &id) >= 80,
            "taken up, not started over"
        );
        // A worker now: the job goes on to its end.
        let (h, s) = worker(&format!("http://{}", r.addr));
        let mut c = connect(r).await;
        let st = client::watch(&mut c, &id, true).await.unwrap();
        s.stop();
        let _ = h.await;
        (id, st)
    });
    assert_eq!(st.state, pb::JobState::Done as i32, "{id}: {st:?}");
    assert_eq!((st.stages_done, st.stages_total), (1, 1), "{st:?}");
    assert_eq!(
        (pragma("application_id"), pragma("user_version")),
        (APPLICATION_ID, SCHEMA_VERSION)
    );
}
