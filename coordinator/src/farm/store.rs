//! The durable job store: SQLite (bundled), WAL journal, one file.
//!
//! What is kept: accepted jobs (spec and resolved job), the PSI state of every guess after
//! each block, the finished pieces of the block in flight, every finished stage result, and
//! content-addressed blobs (objectives). Tasks and leases are not stored: they are derived
//! from this state, so a restarted coordinator re-creates exactly the work still missing.
//! Every write is committed before the RPC that caused it is answered.

use std::path::Path;
use std::sync::Mutex;

use rusqlite::{Connection, OptionalExtension, params};

use fetalfarm_shared::job::{Job, Method};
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
}

impl JobState {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Done => "done",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }
    pub fn parse(s: &str) -> Self {
        match s {
            "running" => Self::Running,
            "done" => Self::Done,
            "failed" => Self::Failed,
            "cancelled" => Self::Cancelled,
            _ => Self::Queued,
        }
    }
    pub fn is_final(self) -> bool {
        matches!(self, Self::Done | Self::Failed | Self::Cancelled)
    }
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

pub struct Store {
    conn: Mutex<Connection>,
}

type Res<T> = Result<T, rusqlite::Error>;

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
            params![id, seq, job.name, spec, serde_json::to_string(job).expect("plain data"), now()],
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

    fn row(r: &rusqlite::Row<'_>) -> Res<JobRow> {
        let job: String = r.get(2)?;
        Ok(JobRow {
            id: r.get(0)?,
            name: r.get(1)?,
            job: serde_json::from_str(&job).map_err(|e| {
                rusqlite::Error::FromSqlConversionFailure(
                    2,
                    rusqlite::types::Type::Text,
                    Box::new(e),
                )
            })?,
            state: JobState::parse(&r.get::<_, String>(3)?),
            error: r.get(4)?,
            created: r.get(5)?,
            finished: r.get(6)?,
            seconds: r.get(7)?,
        })
    }

    const COLS: &'static str = "id, name, job, state, error, created, finished, seconds";

    pub fn job(&self, id: &str) -> Res<Option<JobRow>> {
        self.conn()
            .query_row(
                &format!("SELECT {} FROM jobs WHERE id = ?1", Self::COLS),
                [id],
                Self::row,
            )
            .optional()
    }

    pub fn jobs(&self) -> Res<Vec<JobRow>> {
        let c = self.conn();
        let mut st = c.prepare(&format!("SELECT {} FROM jobs ORDER BY seq", Self::COLS))?;
        st.query_map([], Self::row)?.collect()
    }

    pub fn unfinished_jobs(&self) -> Res<Vec<JobRow>> {
        Ok(self
            .jobs()?
            .into_iter()
            .filter(|j| !j.state.is_final())
            .collect())
    }

    pub fn save_psi(&self, job: &str, guess: u32, psi: &Psi) -> Res<()> {
        let c = self.conn();
        let tx = c.unchecked_transaction()?;
        tx.execute(
            "INSERT OR REPLACE INTO psi (job, guess, state) VALUES (?1, ?2, ?3)",
            params![job, guess, serde_json::to_string(psi).expect("plain data")],
        )?;
        // The block just told is no longer needed piece by piece.
        tx.execute(
            "DELETE FROM pieces WHERE job = ?1 AND guess = ?2",
            params![job, guess],
        )?;
        tx.commit()
    }

    pub fn psi(&self, job: &str, guess: u32) -> Res<Option<Psi>> {
        let s: Option<String> = self
            .conn()
            .query_row(
                "SELECT state FROM psi WHERE job = ?1 AND guess = ?2",
                params![job, guess],
                |r| r.get(0),
            )
            .optional()?;
        Ok(s.and_then(|s| serde_json::from_str(&s).ok()))
    }

    pub fn save_piece(
        &self,
        job: &str,
        guess: u32,
        iteration: u32,
        piece: u32,
        values: &[f64],
    ) -> Res<()> {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.conn().execute(
            "INSERT OR REPLACE INTO pieces (job, guess, iteration, piece, vals) VALUES (?1, ?2, ?3, ?4, ?5)",
            params![job, guess, iteration, piece, bytes],
        )?;
        Ok(())
    }

    pub fn pieces(&self, job: &str, guess: u32, iteration: u32) -> Res<Vec<(u32, Vec<f64>)>> {
        let c = self.conn();
        let mut st = c.prepare(
            "SELECT piece, vals FROM pieces WHERE job = ?1 AND guess = ?2 AND iteration = ?3",
        )?;
        st.query_map(params![job, guess, iteration], |r| {
            let b: Vec<u8> = r.get(1)?;
            let v = b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect();
            Ok((r.get(0)?, v))
        })?
        .collect()
    }

    pub fn save_result(&self, job: &str, r: &RunResult) -> Res<()> {
        self.conn().execute(
            "INSERT OR REPLACE INTO results (job, guess, method, result) VALUES (?1, ?2, ?3, ?4)",
            params![
                job,
                r.guess,
                r.method.name(),
                serde_json::to_string(r).expect("plain data")
            ],
        )?;
        Ok(())
    }

    pub fn result(&self, job: &str, guess: u32, method: Method) -> Res<Option<RunResult>> {
        let s: Option<String> = self
            .conn()
            .query_row(
                "SELECT result FROM results WHERE job = ?1 AND guess = ?2 AND method = ?3",
                params![job, guess, method.name()],
                |r| r.get(0),
            )
            .optional()?;
        Ok(s.and_then(|s| serde_json::from_str(&s).ok()))
    }

    /// Every stage result of a job, by guess then method.
    pub fn results(&self, job: &str) -> Res<Vec<RunResult>> {
        let c = self.conn();
        let mut st = c.prepare("SELECT result FROM results WHERE job = ?1")?;
        let mut v: Vec<RunResult> = st
            .query_map([job], |r| r.get::<_, String>(0))?
            .filter_map(|s| s.ok().and_then(|s| serde_json::from_str(&s).ok()))
            .collect();
        v.sort_by_key(|r| (r.guess, r.method));
        Ok(v)
    }

    pub fn put_blob(&self, hash: &str, data: &[u8]) -> Res<()> {
        self.conn().execute(
            "INSERT OR IGNORE INTO blobs (hash, data) VALUES (?1, ?2)",
            params![hash, data],
        )?;
        Ok(())
    }

    pub fn blob(&self, hash: &str) -> Res<Option<Vec<u8>>> {
        self.conn()
            .query_row("SELECT data FROM blobs WHERE hash = ?1", [hash], |r| {
                r.get(0)
            })
            .optional()
    }
}
