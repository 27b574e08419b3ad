//! A stored row that does not parse is an error that parks its job with the reason, never
//! a missing row whose work silently starts over: a guess's driver state, a piece of a PSI
//! block and a stage result, each spoilt in the file by hand before a coordinator starts.

use std::path::Path;
use std::time::{Duration, Instant};

use fetalfarm_coordinator::farm::store::{JobState, Store, StoreError};
use fetalfarm_coordinator::farm::{Farm, FarmConfig};
use fetalfarm_shared::job::{Job, JobSpec};
use fetalfarm_shared::methods::driver::GuessDriver;

fn job(seed: u64) -> Job {
    JobSpec {
        case: Some("C".into()),
        guesses: 2,
        seed,
        method: "psi".into(),
        ..JobSpec::default()
    }
    .resolve()
    .unwrap()
}

fn sql(db: &Path, statement: &str) {
    let c = rusqlite::Connection::open(db).unwrap();
    assert_eq!(c.execute(statement, []).unwrap(), 1, "{statement}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_row_that_does_not_parse_parks_its_job_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("fetalfarm.db");
    {
        let store = Store::open(&db).unwrap();
        for (id, seed) in [("jdriver", 1), ("jpiece", 2), ("jresult", 3)] {
            let j = job(seed);
            store.insert_job(id, "", &j).unwrap();
            store.save_driver(id, 0, &GuessDriver::new(&j, 0)).unwrap();
        }
    }
    // A driver state that is no CBOR; a piece of the first block 7 bytes long (not whole
    // f64 values); a result that is JSON of something else.
    sql(
        &db,
        "UPDATE drivers SET state = x'ff00' WHERE job = 'jdriver' AND guess = 0",
    );
    sql(&db, "DELETE FROM drivers WHERE job = 'jpiece'");
    sql(
        &db,
        "INSERT INTO pieces (job, guess, iteration, piece, vals) \
         VALUES ('jpiece', 1, 0, 0, x'00000000000000')",
    );
    sql(
        &db,
        "INSERT INTO results (job, guess, method, result) VALUES ('jresult', 1, 'psi', '{\"x\": 1}')",
    );

    // Read directly, each is an error that names the row, not a miss.
    let store = Store::open(&db).unwrap();
    let e = store.driver("jdriver", 0).unwrap_err();
    assert!(matches!(e, StoreError::Corrupt(_)) && !e.retryable(), "{e}");
    assert!(
        e.to_string()
            .contains("driver state of job jdriver guess 0"),
        "{e}"
    );
    let e = store.pieces("jpiece", 1, 0).unwrap_err();
    assert!(
        e.to_string().contains("7 bytes are not whole f64 values"),
        "{e}"
    );
    let e = store
        .result("jresult", 1, fetalfarm_shared::job::Method::Psi)
        .unwrap_err();
    assert!(
        e.to_string().contains("result of job jresult guess 1 psi"),
        "{e}"
    );
    assert!(
        store.unfinished_jobs().is_ok(),
        "the job rows themselves are sound"
    );

    // A coordinator (no workers) parks each job with the reason as soon as its driver
    // reads the row.
    let farm = Farm::start(store, FarmConfig::default());
    let deadline = Instant::now() + Duration::from_secs(60);
    let want = [
        ("jdriver", "driver state of job jdriver guess 0"),
        ("jpiece", "piece 0 of job jpiece guess 1 block 0"),
        ("jresult", "result of job jresult guess 1 psi"),
    ];
    for (id, reason) in want {
        let row = loop {
            let row = farm.store.job(id).unwrap().unwrap();
            if row.state == JobState::Parked || Instant::now() > deadline {
                break row;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        assert_eq!(row.state, JobState::Parked, "{id}: {}", row.error);
        assert!(row.error.contains(reason), "{id}: {}", row.error);
        assert!(row.error.contains("cannot be read"), "{id}: {}", row.error);
    }
    // Nothing was started over: the spoilt driver state is still there, as it was.
    let c = rusqlite::Connection::open(&db).unwrap();
    let state: Vec<u8> = c
        .query_row(
            "SELECT state FROM drivers WHERE job = 'jdriver' AND guess = 0",
            [],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(state, [0xff, 0x00]);
    let e = farm.store.driver("jdriver", 0).unwrap_err();
    assert!(!e.retryable());
}
