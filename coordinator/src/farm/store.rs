//! The durable job store: SQLite (bundled), WAL journal, one file.
//!
//! What is kept: accepted jobs (spec and resolved job), the driver state of every guess
//! (`methods::driver`: PSI or LM mid-stage) after each batch, the finished pieces of the
//! PSI block in flight, every finished stage result, and
//! content-addressed blobs (objectives). Tasks and leases are not stored: they are derived
//! from this state, so a restarted coordinator re-creates exactly the work still missing.
//! Every write is committed before the RPC that caused it is answered.
//!
//! Jobs, PSI states and results are CBOR (`fetalfarm_shared::codec`), which keeps NaN and
//! ±∞; rows written as JSON by earlier versions are still read. A row that cannot be read is
//! an error, never taken for a missing one.

use std::path::Path;
use std::sync::Mutex;

use rusqlite::types::Value;
use rusqlite::{Connection, OptionalExtension, params};

use fetalfarm_shared::codec;
use fetalfarm_shared::job::{Job, Method};
use fetalfarm_shared::methods::driver::GuessDriver;
use fetalfarm_shared::methods::psi::Psi;
use fetalfarm_shared::methods::study::RunResult;

/// State of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobState {
    Queued,
    Running,
    Done,
    Failed,
    Cancelled,
    /// Not run, with its reason in `error`: beyond the farm's caps, or its driver kept
    /// failing. Looked at again when the coordinator starts.
    Parked,
}

impl JobState {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Done => "done",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
            Self::Parked => "parked",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "queued" => Self::Queued,
            "running" => Self::Running,
            "done" => Self::Done,
            "failed" => Self::Failed,
            "cancelled" => Self::Cancelled,
            "parked" => Self::Parked,
            _ => return None,
        })
    }
    pub fn is_final(self) -> bool {
        matches!(self, Self::Done | Self::Failed | Self::Cancelled)
    }
    /// Final, or parked: nothing happens to it until someone acts.
    pub fn is_idle(self) -> bool {
        self.is_final() || self == Self::Parked
    }
}

/// Why the store could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// SQLite failed (a locked or full file, an I/O error): worth another try.
    #[error("store: {0}")]
    Sql(rusqlite::Error),
    /// A stored row does not parse: trying again cannot help, and taking it for a missing
    /// row would silently start its work over.
    #[error("store: a stored row cannot be read: {0}")]
    Corrupt(#[from] codec::DecodeError),
}

impl StoreError {
    /// Whether another try may succeed.
    pub fn retryable(&self) -> bool {
        matches!(self, Self::Sql(_))
    }

    fn corrupt(what: &str, message: impl std::fmt::Display) -> Self {
        Self::Corrupt(codec::DecodeError {
            what: what.to_string(),
            message: message.to_string(),
        })
    }
}

impl From<rusqlite::Error> for StoreError {
    fn from(e: rusqlite::Error) -> Self {
        match e {
            // A column of the wrong type is a row that does not parse.
            rusqlite::Error::FromSqlConversionFailure(col, ty, e) => {
                Self::corrupt(&format!("column {col} ({ty})"), e)
            }
            rusqlite::Error::InvalidColumnType(col, name, ty) => {
                Self::corrupt(&format!("column {col} ({name})"), format!("a {ty}"))
            }
            e => Self::Sql(e),
        }
    }
}

/// A value of a column: CBOR when a blob, JSON (earlier versions) when text.
fn decode<T: serde::de::DeserializeOwned>(v: Value, what: &str) -> Res<T> {
    match v {
        Value::Blob(b) => Ok(codec::from_bytes(&b, what)?),
        Value::Text(t) => serde_json::from_str(&t).map_err(|e| StoreError::corrupt(what, e)),
        other => Err(StoreError::corrupt(
            what,
            format!("a {} where CBOR or JSON was stored", other.data_type()),
        )),
    }
}

/// The columns of a job row, before they are parsed.
struct RawJob {
    id: String,
    name: String,
    job: Value,
    state: String,
    error: String,
    created: f64,
    finished: Option<f64>,
    seconds: f64,
}

/// A job row.
#[derive(Debug, Clone)]
pub struct JobRow {
    pub id: String,
    pub name: String,
    pub job: Job,
    pub state: JobState,
    pub error: String,
    pub created: f64,
    pub finished: Option<f64>,
    /// Wall time of the run so far, s (summed over coordinator lifetimes).
    pub seconds: f64,
}

/// A finished piece of a PSI block: its objective values (little-endian f64).
#[derive(Debug, Clone)]
pub struct Piece {
    pub job: String,
    pub guess: u32,
    /// The guess's evaluation count when the block was asked (its key).
    pub iteration: u32,
    pub piece: u32,
    pub vals: Vec<u8>,
}

impl Piece {
    pub fn new(job: &str, guess: u32, iteration: u32, piece: u32, values: &[f64]) -> Self {
        Self {
            job: job.to_string(),
            guess,
            iteration,
            piece,
            vals: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }
}

pub struct Store {
    conn: Mutex<Connection>,
}

type Res<T> = Result<T, StoreError>;

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl Store {
    /// Opens (creating if need be) the store at `path`.
    pub fn open(path: &Path) -> Res<Self> {
        let conn = Connection::open(path)?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        conn.execute_batch(
            "CREATE TABLE IF NOT EXISTS jobs (
                 id TEXT PRIMARY KEY, seq INTEGER NOT NULL, name TEXT NOT NULL,
                 spec TEXT NOT NULL, job TEXT NOT NULL, state TEXT NOT NULL,
                 error TEXT NOT NULL DEFAULT '', created REAL NOT NULL, finished REAL,
                 seconds REAL NOT NULL DEFAULT 0);
             CREATE TABLE IF NOT EXISTS psi (
                 job TEXT NOT NULL, guess INTEGER NOT NULL, state TEXT NOT NULL,
                 PRIMARY KEY (job, guess));
             CREATE TABLE IF NOT EXISTS drivers (
                 job TEXT NOT NULL, guess INTEGER NOT NULL, state BLOB NOT NULL,
                 PRIMARY KEY (job, guess));
             CREATE TABLE IF NOT EXISTS pieces (
                 job TEXT NOT NULL, guess INTEGER NOT NULL, iteration INTEGER NOT NULL,
                 piece INTEGER NOT NULL, vals BLOB NOT NULL,
                 PRIMARY KEY (job, guess, iteration, piece));
             CREATE TABLE IF NOT EXISTS results (
                 job TEXT NOT NULL, guess INTEGER NOT NULL, method TEXT NOT NULL,
                 result TEXT NOT NULL, PRIMARY KEY (job, guess, method));
             CREATE TABLE IF NOT EXISTS blobs (hash TEXT PRIMARY KEY, data BLOB NOT NULL);",
        )?;
        Ok(Self {
            conn: Mutex::new(conn),
        })
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.conn.lock().expect("no panics while the store is held")
    }

    pub fn insert_job(&self, id: &str, spec: &str, job: &Job) -> Res<()> {
        let c = self.conn();
        let seq: i64 = c.query_row("SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs", [], |r| {
            r.get(0)
        })?;
        c.execute(
            "INSERT INTO jobs (id, seq, name, spec, job, state, created) VALUES (?1, ?2, ?3, ?4, ?5, 'queued', ?6)",
            params![id, seq, job.name, spec, codec::to_bytes(job), now()],
        )?;
        Ok(())
    }

    pub fn set_state(&self, id: &str, state: JobState, error: &str) -> Res<()> {
        let finished = state.is_final().then(now);
        self.conn().execute(
            "UPDATE jobs SET state = ?2, error = ?3, finished = COALESCE(?4, finished) WHERE id = ?1",
            params![id, state.as_str(), error, finished],
        )?;
        Ok(())
    }

    /// Marks a job running unless it has already ended (a cancel can come before its driver
    /// starts); returns whether it runs.
    pub fn start(&self, id: &str) -> Res<bool> {
        let n = self.conn().execute(
            "UPDATE jobs SET state = 'running', error = '' WHERE id = ?1 AND state IN ('queued', 'running')",
            params![id],
        )?;
        Ok(n == 1)
    }

    pub fn add_seconds(&self, id: &str, s: f64) -> Res<()> {
        self.conn().execute(
            "UPDATE jobs SET seconds = seconds + ?2 WHERE id = ?1",
            params![id, s],
        )?;
        Ok(())
    }

    /// The columns of a job row as stored; [`Self::parse_row`] reads them.
    fn raw_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<RawJob> {
        Ok(RawJob {
            id: r.get(0)?,
            name: r.get(1)?,
            job: r.get(2)?,
            state: r.get(3)?,
            error: r.get(4)?,
            created: r.get(5)?,
            finished: r.get(6)?,
            seconds: r.get(7)?,
        })
    }

    fn parse_row(raw: RawJob) -> Res<JobRow> {
        let what = format!("job {}", raw.id);
        Ok(JobRow {
            job: decode(raw.job, &what)?,
            state: JobState::parse(&raw.state).ok_or_else(|| {
                StoreError::corrupt(&what, format!("unknown state `{}`", raw.state))
            })?,
            id: raw.id,
            name: raw.name,
            error: raw.error,
            created: raw.created,
            finished: raw.finished,
            seconds: raw.seconds,
        })
    }

    const COLS: &'static str = "id, name, job, state, error, created, finished, seconds";

    pub fn job(&self, id: &str) -> Res<Option<JobRow>> {
        self.conn()
            .query_row(
                &format!("SELECT {} FROM jobs WHERE id = ?1", Self::COLS),
                [id],
                Self::raw_row,
            )
            .optional()?
            .map(Self::parse_row)
            .transpose()
    }

    /// Every readable job, in submission order. A row that cannot be read is logged and
    /// left out of the list, so that one bad row does not hide the others; read on its own
    /// ([`Self::job`]) it is an error, and a coordinator starting parks its job with the
    /// reason.
    pub fn jobs(&self) -> Res<Vec<JobRow>> {
        let raws: Vec<RawJob> = {
            let c = self.conn();
            let mut st = c.prepare(&format!("SELECT {} FROM jobs ORDER BY seq", Self::COLS))?;
            st.query_map([], Self::raw_row)?
                .collect::<rusqlite::Result<_>>()?
        };
        let mut out = Vec::with_capacity(raws.len());
        for raw in raws {
            match Self::parse_row(raw) {
                Ok(r) => out.push(r),
                Err(e @ StoreError::Corrupt(_)) => tracing::error!("{e}"),
                Err(e) => return Err(e),
            }
        }
        Ok(out)
    }

    /// Every job not in a final state; the first row that cannot be read is the error.
    pub fn unfinished_jobs(&self) -> Res<Vec<JobRow>> {
        self.unfinished()?
            .into_iter()
            .map(|r| r.map_err(|(_, e)| e))
            .collect()
    }

    /// Every job not in a final state (parked ones included), each read on its own: a row
    /// that cannot be read is its id and the error, and does not hide the others.
    pub fn unfinished(&self) -> Res<Vec<Result<JobRow, (String, StoreError)>>> {
        let ids: Vec<(String, String)> = {
            let c = self.conn();
            let mut st = c.prepare("SELECT id, state FROM jobs ORDER BY seq")?;
            st.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?
                .collect::<rusqlite::Result<_>>()?
        };
        Ok(ids
            .into_iter()
            .filter(|(_, state)| JobState::parse(state).is_none_or(|s| !s.is_final()))
            .filter_map(|(id, _)| match self.job(&id) {
                Ok(Some(row)) => Some(Ok(row)),
                Ok(None) => None,
                Err(e) => Some(Err((id, e))),
            })
            .collect())
    }

    /// The value of one column of one row, if the row exists, decoded.
    fn one<T: serde::de::DeserializeOwned>(
        &self,
        sql: &str,
        params: impl rusqlite::Params,
        what: impl FnOnce() -> String,
    ) -> Res<Option<T>> {
        let v: Option<Value> = self
            .conn()
            .prepare_cached(sql)?
            .query_row(params, |r| r.get(0))
            .optional()?;
        v.map(|v| decode(v, &what())).transpose()
    }

    pub fn save_psi(&self, job: &str, guess: u32, psi: &Psi) -> Res<()> {
        let c = self.conn();
        let tx = c.unchecked_transaction()?;
        tx.prepare_cached("INSERT OR REPLACE INTO psi (job, guess, state) VALUES (?1, ?2, ?3)")?
            .execute(params![job, guess, codec::to_bytes(psi)])?;
        // The block just told is no longer needed piece by piece.
        tx.prepare_cached("DELETE FROM pieces WHERE job = ?1 AND guess = ?2")?
            .execute(params![job, guess])?;
        Ok(tx.commit()?)
    }

    /// The PSI state of a guess in its PSI stage: its driver's, or a PSI row stored by an
    /// earlier version.
    pub fn psi(&self, job: &str, guess: u32) -> Res<Option<Psi>> {
        if let Some(d) = self.driver(job, guess)? {
            return Ok(d.psi().cloned());
        }
        self.one(
            "SELECT state FROM psi WHERE job = ?1 AND guess = ?2",
            params![job, guess],
            || format!("PSI state of job {job} guess {guess}"),
        )
    }

    /// Stores the state of a guess's driver (after a tell), and forgets the pieces of the
    /// batch it answered.
    pub fn save_driver(&self, job: &str, guess: u32, driver: &GuessDriver) -> Res<()> {
        let c = self.conn();
        let tx = c.unchecked_transaction()?;
        tx.execute(
            "INSERT OR REPLACE INTO drivers (job, guess, state) VALUES (?1, ?2, ?3)",
            params![job, guess, codec::to_bytes(driver)],
        )?;
        tx.execute(
            "DELETE FROM pieces WHERE job = ?1 AND guess = ?2",
            params![job, guess],
        )?;
        Ok(tx.commit()?)
    }

    /// The stored driver of a guess. A row that does not parse is an error, not a miss:
    /// starting the guess over would hide it.
    pub fn driver(&self, job: &str, guess: u32) -> Res<Option<GuessDriver>> {
        self.one(
            "SELECT state FROM drivers WHERE job = ?1 AND guess = ?2",
            params![job, guess],
            || format!("driver state of job {job} guess {guess}"),
        )
    }

    /// Stores finished pieces of PSI blocks, all in one transaction (the hottest write of a
    /// PSI job, one piece per evaluation task: the farm's piece writer gathers the pieces
    /// that wait and commits them together).
    pub fn save_pieces<'a>(&self, pieces: impl IntoIterator<Item = &'a Piece>) -> Res<()> {
        let c = self.conn();
        let tx = c.unchecked_transaction()?;
        {
            let mut st = tx.prepare_cached(
                "INSERT OR REPLACE INTO pieces (job, guess, iteration, piece, vals) VALUES (?1, ?2, ?3, ?4, ?5)",
            )?;
            for p in pieces {
                st.execute(params![p.job, p.guess, p.iteration, p.piece, p.vals])?;
            }
        }
        Ok(tx.commit()?)
    }

    pub fn save_piece(
        &self,
        job: &str,
        guess: u32,
        iteration: u32,
        piece: u32,
        values: &[f64],
    ) -> Res<()> {
        self.save_pieces([&Piece::new(job, guess, iteration, piece, values)])
    }

    /// The stored pieces of a PSI block. A piece whose bytes are not whole f64 values is
    /// an error, not a shorter piece.
    pub fn pieces(&self, job: &str, guess: u32, iteration: u32) -> Res<Vec<(u32, Vec<f64>)>> {
        let rows: Vec<(u32, Vec<u8>)> = {
            let c = self.conn();
            let mut st = c.prepare_cached(
                "SELECT piece, vals FROM pieces WHERE job = ?1 AND guess = ?2 AND iteration = ?3",
            )?;
            st.query_map(params![job, guess, iteration], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })?
            .collect::<rusqlite::Result<_>>()?
        };
        rows.into_iter()
            .map(|(k, b)| {
                if !b.len().is_multiple_of(8) {
                    return Err(StoreError::corrupt(
                        &format!("piece {k} of job {job} guess {guess} block {iteration}"),
                        format!("{} bytes are not whole f64 values", b.len()),
                    ));
                }
                let v = b
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                    .collect();
                Ok((k, v))
            })
            .collect()
    }

    pub fn save_result(&self, job: &str, r: &RunResult) -> Res<()> {
        self.conn().execute(
            "INSERT OR REPLACE INTO results (job, guess, method, result) VALUES (?1, ?2, ?3, ?4)",
            params![job, r.guess, r.method.name(), codec::to_bytes(r)],
        )?;
        Ok(())
    }

    pub fn result(&self, job: &str, guess: u32, method: Method) -> Res<Option<RunResult>> {
        self.one(
            "SELECT result FROM results WHERE job = ?1 AND guess = ?2 AND method = ?3",
            params![job, guess, method.name()],
            || format!("result of job {job} guess {guess} {}", method.name()),
        )
    }

    /// Every stage result of a job, by guess then method.
    pub fn results(&self, job: &str) -> Res<Vec<RunResult>> {
        let rows: Vec<(u32, String, Value)> = {
            let c = self.conn();
            let mut st =
                c.prepare_cached("SELECT guess, method, result FROM results WHERE job = ?1")?;
            st.query_map([job], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?
                .collect::<rusqlite::Result<_>>()?
        };
        let mut v: Vec<RunResult> = rows
            .into_iter()
            .map(|(g, m, v)| decode(v, &format!("result of job {job} guess {g} {m}")))
            .collect::<Res<_>>()?;
        v.sort_by_key(|r| (r.guess, r.method));
        Ok(v)
    }

    /// Makes the store full, as a full disk would, for fault drills: the file is capped at
    /// its present size (`PRAGMA max_page_count`, on this connection, which every write of
    /// the coordinator goes through), then every free page, and the room left in the
    /// ballast's own pages, is taken up by ballast rows. Writes that fit in the room left in
    /// their own pages still succeed; the first that needs a page fails (`SQLITE_FULL`).
    /// Returns the page count it is capped at. [`unfill`](Self::unfill) gives the space back.
    pub fn fill(&self) -> Res<u64> {
        let c = self.conn();
        c.execute_batch("CREATE TABLE IF NOT EXISTS ballast (data BLOB NOT NULL)")?;
        let pages: u64 = c.query_row("PRAGMA page_count", [], |r| r.get(0))?;
        c.query_row(&format!("PRAGMA max_page_count = {pages}"), [], |r| {
            r.get::<_, u64>(0)
        })?;
        let mut st = c.prepare("INSERT INTO ballast (data) VALUES (zeroblob(?1))")?;
        for size in [1 << 16, 1 << 12, 1 << 9, 1 << 6] {
            loop {
                match st.execute([size]) {
                    Ok(_) => {}
                    Err(rusqlite::Error::SqliteFailure(e, _))
                        if e.code == rusqlite::ErrorCode::DiskFull =>
                    {
                        break;
                    }
                    Err(e) => return Err(e.into()),
                }
            }
        }
        Ok(pages)
    }

    /// Lifts the cap of [`fill`](Self::fill) and drops its ballast.
    pub fn unfill(&self) -> Res<()> {
        let c = self.conn();
        c.query_row("PRAGMA max_page_count = 4294967294", [], |r| {
            r.get::<_, u64>(0)
        })?;
        Ok(c.execute_batch("DROP TABLE IF EXISTS ballast")?)
    }

    pub fn put_blob(&self, hash: &str, data: &[u8]) -> Res<()> {
        self.conn().execute(
            "INSERT OR IGNORE INTO blobs (hash, data) VALUES (?1, ?2)",
            params![hash, data],
        )?;
        Ok(())
    }

    pub fn blob(&self, hash: &str) -> Res<Option<Vec<u8>>> {
        Ok(self
            .conn()
            .query_row("SELECT data FROM blobs WHERE hash = ?1", [hash], |r| {
                r.get(0)
            })
            .optional()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fetalfarm_shared::job::JobSpec;
    use fetalfarm_shared::methods::study::psi_result;

    fn job() -> Job {
        JobSpec {
            case: Some("C".into()),
            guesses: 2,
            method: "psi".into(),
            ..JobSpec::default()
        }
        .resolve()
        .unwrap()
    }

    #[test]
    fn nan_and_infinities_survive_the_store_and_a_bad_row_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("s.db")).unwrap();
        let job = job();
        store.insert_job("j1", "", &job).unwrap();
        assert_eq!(store.job("j1").unwrap().unwrap().job, job);
        // A PSI state before its first block has an infinite best; a diverged start point
        // keeps it.
        let psi = Psi::new(job.psi, &job.starts[1], &job.bounds, job.seed, 1);
        assert_eq!(psi.best().1, f64::INFINITY);
        store.save_psi("j1", 1, &psi).unwrap();
        assert_eq!(store.psi("j1", 1).unwrap(), Some(psi.clone()));
        let mut r = psi_result(&job, 1, &psi, 0.5);
        r.objective = f64::INFINITY;
        r.trace = vec![f64::INFINITY, f64::NAN, 3.0];
        store.save_result("j1", &r).unwrap();
        let back = store.result("j1", 1, Method::Psi).unwrap().unwrap();
        assert_eq!(back.objective, f64::INFINITY);
        assert!(back.trace[1].is_nan());
        assert_eq!((back.trace[0], back.trace[2]), (f64::INFINITY, 3.0));
        assert_eq!(store.results("j1").unwrap().len(), 1);
        // Rows that do not parse are errors, never "missing".
        {
            let c = store.conn();
            c.execute("UPDATE psi SET state = x'ff'", []).unwrap();
            c.execute("UPDATE results SET result = '{\"not\": 1}'", [])
                .unwrap();
        }
        let e = store.psi("j1", 1).unwrap_err();
        assert!(e.to_string().contains("PSI state of job j1 guess 1"), "{e}");
        let e = store.result("j1", 1, Method::Psi).unwrap_err();
        assert!(
            e.to_string().contains("result of job j1 guess 1 psi"),
            "{e}"
        );
        assert!(store.results("j1").is_err());
        assert_eq!(store.psi("j1", 0).unwrap(), None, "absent is still absent");
    }

    #[test]
    fn rows_written_as_json_by_earlier_versions_are_read() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("s.db")).unwrap();
        let job = job();
        let psi = Psi::new(job.psi, &job.starts[0], &job.bounds, job.seed, 0);
        let r = psi_result(&job, 0, &psi, 0.5);
        {
            let c = store.conn();
            c.execute(
                "INSERT INTO jobs (id, seq, name, spec, job, state, created) VALUES ('j', 1, 'n', '', ?1, 'running', 0)",
                [serde_json::to_string(&job).unwrap()],
            )
            .unwrap();
            let mut finite = r.clone();
            finite.objective = 2.0;
            finite.trace = vec![2.0];
            c.execute(
                "INSERT INTO results (job, guess, method, result) VALUES ('j', 0, 'psi', ?1)",
                [serde_json::to_string(&finite).unwrap()],
            )
            .unwrap();
        }
        assert_eq!(store.job("j").unwrap().unwrap().job, job);
        assert_eq!(store.results("j").unwrap()[0].objective, 2.0);
    }
}
