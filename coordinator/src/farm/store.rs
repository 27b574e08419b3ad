//! The durable job store: SQLite (bundled), WAL journal, one file.
//!
//! What is kept: accepted jobs (spec and resolved job), the driver state of every guess
//! (`methods::driver`: PSI or LM mid-stage) after each batch, the finished pieces of the
//! PSI block in flight, every finished stage result, and
//! content-addressed blobs (objectives). Tasks and leases are not stored: they are derived
//! from this state, so a restarted coordinator re-creates exactly the work still missing.
//! Every write is committed before the RPC that caused it is answered.
//!
//! Each job has an owner (the user who submitted it; jobs stored before owners existed
//! belong to [`CLIENT_USER`], the single-token user). Deleting a job removes its rows from
//! every table, and the blobs no other job uses, in one transaction; the writes of a job's
//! driver are made only while its job row exists, so a driver still winding down after a
//! cancel cannot leave rows behind a deleted job.
//!
//! Jobs, PSI states and results are CBOR (`fetalfarm_shared::codec`), which keeps NaN and
//! ±∞; rows written as JSON by earlier versions are still read. A row that cannot be read is
//! an error, never taken for a missing one.
//!
//! A store is marked as fetalfarm's (`PRAGMA application_id`, and its schema version in
//! `user_version`), so that an empty file, another program's database or a store of a newer
//! version is refused by name rather than taken for a new, empty store; a new store is made
//! whole under a temporary name and renamed into place, so that a crash while creating it
//! leaves nothing at its path. Damage to the file itself (a page SQLite cannot read,
//! `SQLITE_CORRUPT` or `SQLITE_NOTADB`, or a failed `PRAGMA quick_check`) is a different
//! thing from a row that does not parse: it is noted once ([`Store::damage`]), logged with the
//! way out (restore a backup, docs/OPERATIONS.md), and from then on nothing more is written
//! into the file.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rusqlite::types::Value;
use rusqlite::{Connection, OpenFlags, OptionalExtension, params};

use fetalfarm_shared::codec;
use fetalfarm_shared::job::{Job, Method};
use fetalfarm_shared::methods::driver::GuessDriver;
use fetalfarm_shared::methods::psi::Psi;
use fetalfarm_shared::methods::study::RunResult;

use super::auth::CLIENT_USER;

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
    /// The file at the store's path is not a fetalfarm store (empty, not SQLite, another
    /// program's database, a store of a newer version): it is left as it is, never taken for
    /// a new store.
    #[error("{path} is not a fetalfarm job store: {reason}")]
    NotAStore { path: String, reason: String },
    /// The file is damaged (SQLite cannot read a page of it, or its integrity check failed):
    /// nothing read from it can be trusted to be whole, and nothing more is written into it.
    #[error(
        "the job store {path} is damaged ({what}); no job is accepted or advanced: stop the coordinator and restore the latest backup (docs/OPERATIONS.md)"
    )]
    Damaged { path: String, what: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

impl StoreError {
    /// Whether another try may succeed.
    pub fn retryable(&self) -> bool {
        matches!(self, Self::Sql(_))
    }

    /// Whether the file itself is damaged (not one row that does not parse).
    pub fn is_damage(&self) -> bool {
        matches!(self, Self::Damaged { .. })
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
    owner: String,
}

/// A job row.
#[derive(Debug, Clone)]
pub struct JobRow {
    pub id: String,
    pub name: String,
    /// The user who submitted it.
    pub owner: String,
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
    path: PathBuf,
    /// What is wrong with the file, once damage was found (see [`Store::damage`]).
    damage: tokio::sync::watch::Sender<Option<String>>,
}

type Res<T> = Result<T, StoreError>;

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// SQLite's application id of a fetalfarm store (`FFS1`): tells it from other SQLite files.
pub const APPLICATION_ID: i32 = 0x4646_5331;

/// The store's schema version (`PRAGMA user_version`). 0: the stores of 0.1.0, before stores
/// were marked; 1: marked (the tables are those of 0.1.0).
pub const SCHEMA_VERSION: i32 = 1;

/// The first 16 bytes of every SQLite database file.
const SQLITE_HEADER: &[u8; 16] = b"SQLite format 3\0";

/// Whether SQLite says the file itself is damaged.
pub(super) fn is_damage_code(e: &rusqlite::Error) -> bool {
    matches!(
        e.sqlite_error_code(),
        Some(rusqlite::ErrorCode::DatabaseCorrupt | rusqlite::ErrorCode::NotADatabase)
    )
}

/// `path` with `suffix` added to its file name.
pub(super) fn with_suffix(path: &Path, suffix: &str) -> PathBuf {
    let mut s = path.as_os_str().to_os_string();
    s.push(suffix);
    PathBuf::from(s)
}

/// Refuses a file at a store's path that cannot be a store: a directory, an empty file, a
/// file that is not SQLite. (Another program's SQLite database is told by
/// [`Store::identify`].)
pub(super) fn check_file(path: &Path, meta: &std::fs::Metadata) -> Res<()> {
    let refuse = |reason: &str| StoreError::NotAStore {
        path: path.display().to_string(),
        reason: reason.to_string(),
    };
    if meta.is_dir() {
        return Err(refuse("it is a directory"));
    }
    if meta.len() == 0 {
        return Err(refuse(
            "the file is empty (0 bytes). A new store is made only where no file exists: if this file holds nothing, delete it, or give another path",
        ));
    }
    let mut head = [0u8; 16];
    let read = std::fs::File::open(path).and_then(|mut f| {
        use std::io::Read;
        f.read_exact(&mut head)
    });
    match read {
        Ok(()) if &head == SQLITE_HEADER => Ok(()),
        Ok(()) => Err(refuse(
            "it is not a SQLite database (its first bytes are not SQLite's header)",
        )),
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => Err(refuse(&format!(
            "it is not a SQLite database ({} bytes, shorter than SQLite's header)",
            meta.len()
        ))),
        Err(source) => Err(StoreError::Io {
            path: path.display().to_string(),
            source,
        }),
    }
}

/// The tables of a store (those of 0.1.0; [`Store::migrate`] adds the later ones).
const SCHEMA: &str = "CREATE TABLE IF NOT EXISTS jobs (
         id TEXT PRIMARY KEY, seq INTEGER NOT NULL, name TEXT NOT NULL,
         spec TEXT NOT NULL, job TEXT NOT NULL, state TEXT NOT NULL,
         error TEXT NOT NULL DEFAULT '', created REAL NOT NULL, finished REAL,
         seconds REAL NOT NULL DEFAULT 0, owner TEXT NOT NULL DEFAULT 'client');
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
     CREATE TABLE IF NOT EXISTS blobs (hash TEXT PRIMARY KEY, data BLOB NOT NULL);";

impl Store {
    /// Opens the store at `path`, creating it if no file is there. A file that is there but
    /// is no fetalfarm store (empty, not SQLite, another program's database, a newer
    /// version's store) is refused, naming the path; a store of an earlier version is brought
    /// up to date. The file is not checked for damage here: [`check`](Self::check) does it.
    pub fn open(path: &Path) -> Res<Self> {
        let shown = || path.display().to_string();
        match std::fs::metadata(path) {
            Ok(meta) => check_file(path, &meta)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Self::create(path)?,
            Err(source) => {
                return Err(StoreError::Io {
                    path: shown(),
                    source,
                });
            }
        }
        // Damage found this early is an error of the opening (there is no store to note it).
        let damaged = |e: StoreError| match e {
            StoreError::Sql(e) if is_damage_code(&e) => StoreError::Damaged {
                path: shown(),
                what: e.to_string(),
            },
            e => e,
        };
        // The file exists now: never created here, whatever happens to it meanwhile.
        let flags = OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let conn = Connection::open_with_flags(path, flags).map_err(|e| damaged(e.into()))?;
        (|| {
            conn.pragma_update(None, "journal_mode", "WAL")?;
            conn.pragma_update(None, "synchronous", "NORMAL")?;
            conn.busy_timeout(std::time::Duration::from_secs(5))?;
            Self::identify(&conn, path)?;
            conn.execute_batch(SCHEMA)?;
            Self::migrate(&conn)
        })()
        .map_err(damaged)?;
        Ok(Self {
            conn: Mutex::new(conn),
            path: path.to_path_buf(),
            damage: tokio::sync::watch::channel(None).0,
        })
    }

    /// Makes a new store at `path`: whole, under a temporary name next to it, then renamed
    /// into place.
    fn create(path: &Path) -> Res<()> {
        let tmp = with_suffix(path, &format!(".creating-{}", std::process::id()));
        let made = (|| {
            let conn = Connection::open(&tmp)?;
            conn.pragma_update(None, "journal_mode", "WAL")?;
            conn.execute_batch(SCHEMA)?;
            Self::migrate(&conn)?;
            // Closing the only connection checkpoints the WAL into the file and removes it.
            conn.close().map_err(|(_, e)| e)?;
            std::fs::rename(&tmp, path).map_err(|source| StoreError::Io {
                path: path.display().to_string(),
                source,
            })
        })();
        if made.is_err() {
            for suffix in ["", "-wal", "-shm"] {
                let _ = std::fs::remove_file(with_suffix(&tmp, suffix));
            }
        }
        made
    }

    /// Refuses a SQLite database that is not a fetalfarm store, or a store of a newer
    /// version (whose rows this version may misread).
    pub(super) fn identify(conn: &Connection, path: &Path) -> Res<()> {
        let refuse = |reason: String| StoreError::NotAStore {
            path: path.display().to_string(),
            reason,
        };
        let app: i32 = conn.query_row("PRAGMA application_id", [], |r| r.get(0))?;
        let version: i32 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        let has_jobs = conn
            .prepare("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'jobs'")?
            .exists([])?;
        match app {
            APPLICATION_ID => {}
            // A store of 0.1.0, before stores were marked.
            0 if has_jobs && version == 0 => {}
            0 => {
                return Err(refuse(
                    "it is a SQLite database without fetalfarm's tables".into(),
                ));
            }
            other => {
                return Err(refuse(format!(
                    "it is another program's SQLite database (application id {other:#x})"
                )));
            }
        }
        if version > SCHEMA_VERSION {
            return Err(refuse(format!(
                "it was written by a newer fetalfarm (store schema {version}, this one knows up to {SCHEMA_VERSION}): use that version, or a backup made before the upgrade"
            )));
        }
        Ok(())
    }

    /// Brings a store written by an earlier version up to date, in one transaction: jobs get
    /// an owner (`client`, the single-token user), the blobs each job uses are recorded, and
    /// the store is marked as fetalfarm's, of this schema version.
    fn migrate(conn: &Connection) -> Res<()> {
        let tx = conn.unchecked_transaction()?;
        let has_owner = tx
            .prepare("SELECT 1 FROM pragma_table_info('jobs') WHERE name = 'owner'")?
            .exists([])?;
        if !has_owner {
            tx.execute_batch(&format!(
                "ALTER TABLE jobs ADD COLUMN owner TEXT NOT NULL DEFAULT '{CLIENT_USER}'"
            ))?;
        }
        let has_refs = tx
            .prepare("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'job_blobs'")?
            .exists([])?;
        if !has_refs {
            tx.execute_batch(
                "CREATE TABLE job_blobs (job TEXT NOT NULL, hash TEXT NOT NULL,
                     PRIMARY KEY (job, hash));
                 CREATE INDEX job_blobs_hash ON job_blobs (hash);
                 CREATE INDEX IF NOT EXISTS jobs_owner ON jobs (owner, state);",
            )?;
            // The objective blob of every job stored so far (its hash follows from the job).
            let jobs: Vec<(String, Job)> = {
                let mut st = tx.prepare("SELECT id, job FROM jobs")?;
                let rows =
                    st.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, Value>(1)?)))?;
                rows.filter_map(Result::ok)
                    .filter_map(|(id, v)| {
                        let what = format!("job {id}");
                        decode::<Job>(v, &what).ok().map(|j| (id, j))
                    })
                    .collect()
            };
            for (id, job) in jobs {
                let hash = super::driver::blob_hash(&fetalfarm_shared::farm_context(&job));
                tx.execute(
                    "INSERT OR IGNORE INTO job_blobs (job, hash) VALUES (?1, ?2)",
                    params![id, hash],
                )?;
            }
        }
        let app: i32 = tx.query_row("PRAGMA application_id", [], |r| r.get(0))?;
        if app != APPLICATION_ID {
            tx.pragma_update(None, "application_id", APPLICATION_ID)?;
        }
        let version: i32 = tx.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        if version != SCHEMA_VERSION {
            tx.pragma_update(None, "user_version", SCHEMA_VERSION)?;
        }
        Ok(tx.commit()?)
    }

    /// The store's file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What is wrong with the file, if damage was found: by [`check`](Self::check), or by
    /// SQLite while reading or writing. Once found it stays (the file does not mend itself):
    /// writes are refused from then on, reads are still tried.
    pub fn damage(&self) -> Option<String> {
        self.damage.borrow().clone()
    }

    /// Follows [`damage`](Self::damage): the receiver sees it change once.
    pub fn watch_damage(&self) -> tokio::sync::watch::Receiver<Option<String>> {
        self.damage.subscribe()
    }

    /// Notes damage to the file (the first note stands), and logs it with the way out.
    pub fn mark_damaged(&self, what: &str) {
        let first = self.damage.send_if_modified(|d| {
            if d.is_some() {
                return false;
            }
            *d = Some(what.to_string());
            true
        });
        if first {
            tracing::error!(
                store = %self.path.display(),
                "the job store is damaged: {what}. Nothing more is written into it and no job is accepted or advanced (gRPC health: NOT_SERVING). Stop the coordinator, restore the latest backup over the store (docs/OPERATIONS.md) and start it again; the jobs resume from the backup."
            );
        }
    }

    /// `Err(Damaged)` once the file is known to be damaged.
    pub fn check_sound(&self) -> Res<()> {
        match self.damage() {
            None => Ok(()),
            Some(what) => Err(StoreError::Damaged {
                path: self.path.display().to_string(),
                what,
            }),
        }
    }

    /// Checks the whole file (`PRAGMA quick_check`: every page, record and free list, not
    /// the indexes against their tables) through a connection of its own, so that the
    /// coordinator's reads and writes go on meanwhile (WAL). Damage found is noted
    /// ([`damage`](Self::damage)) and is the error.
    pub fn check(&self) -> Res<()> {
        let checked = (|| {
            let conn = Connection::open_with_flags(
                &self.path,
                OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
            )?;
            conn.busy_timeout(std::time::Duration::from_secs(5))?;
            let mut st = conn.prepare("PRAGMA quick_check(10)")?;
            let found: Vec<String> = st
                .query_map([], |r| r.get(0))?
                .collect::<rusqlite::Result<_>>()?;
            if found.len() == 1 && found[0] == "ok" {
                return Ok(());
            }
            let what = format!("PRAGMA quick_check: {}", found.join("; "));
            self.mark_damaged(&what);
            self.check_sound()
        })();
        // SQLite may stop the check itself on a page it cannot read.
        if let Err(StoreError::Sql(e)) = &checked
            && is_damage_code(e)
        {
            self.mark_damaged(&format!("PRAGMA quick_check: {e}"));
            return self.check_sound();
        }
        checked
    }

    /// Runs a read, noting damage that SQLite reports.
    fn reading<T>(&self, f: impl FnOnce() -> Res<T>) -> Res<T> {
        f().map_err(|e| match e {
            StoreError::Sql(e) if is_damage_code(&e) => {
                self.mark_damaged(&format!("SQLite: {e}"));
                self.check_sound().err().unwrap_or(StoreError::Sql(e))
            }
            e => e,
        })
    }

    /// Runs a write, unless the file is known to be damaged: writing into a damaged file can
    /// only spread the damage (and a job accepted into it would be lost with it).
    fn writing<T>(&self, f: impl FnOnce() -> Res<T>) -> Res<T> {
        self.check_sound()?;
        self.reading(f)
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.conn.lock().expect("no panics while the store is held")
    }

    /// Stores a job of the single-token user ([`CLIENT_USER`]), with no quota.
    pub fn insert_job(&self, id: &str, spec: &str, job: &Job) -> Res<()> {
        self.insert_job_for(id, CLIENT_USER, spec, job, None)?
            .expect("no quota");
        Ok(())
    }

    /// Stores a job of `owner`, unless `owner` already has `quota` jobs queued or running:
    /// then `Ok(Err(n))` with their number. The count and the insert are one transaction.
    pub fn insert_job_for(
        &self,
        id: &str,
        owner: &str,
        spec: &str,
        job: &Job,
        quota: Option<usize>,
    ) -> Res<Result<(), usize>> {
        self.writing(|| {
        let c = self.conn();
        let tx = c.unchecked_transaction()?;
        if let Some(q) = quota {
            let n: usize = tx.query_row(
                "SELECT COUNT(*) FROM jobs WHERE owner = ?1 AND state IN ('queued', 'running')",
                [owner],
                |r| r.get(0),
            )?;
            if n >= q {
                return Ok(Err(n));
            }
        }
        let seq: i64 = tx.query_row("SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs", [], |r| {
            r.get(0)
        })?;
        tx.execute(
            "INSERT INTO jobs (id, seq, name, spec, job, state, created, owner) VALUES (?1, ?2, ?3, ?4, ?5, 'queued', ?6, ?7)",
            params![id, seq, job.name, spec, codec::to_bytes(job), now(), owner],
        )?;
        tx.commit()?;
        Ok(Ok(()))
        })
    }

    /// Deletes a job: its rows in every table and the blobs no other job uses, in one
    /// transaction (a crash leaves all of it or none). Returns whether the job existed.
    pub fn delete_job(&self, id: &str) -> Res<bool> {
        self.writing(|| {
            let c = self.conn();
            let tx = c.unchecked_transaction()?;
            tx.execute(
                "DELETE FROM blobs WHERE hash IN (SELECT hash FROM job_blobs WHERE job = ?1)
                 AND hash NOT IN (SELECT hash FROM job_blobs WHERE job <> ?1)",
                [id],
            )?;
            for table in ["job_blobs", "results", "pieces", "drivers", "psi"] {
                tx.execute(&format!("DELETE FROM {table} WHERE job = ?1"), [id])?;
            }
            let n = tx.execute("DELETE FROM jobs WHERE id = ?1", [id])?;
            tx.commit()?;
            Ok(n == 1)
        })
    }

    /// The jobs in a final state (done, failed, cancelled) that finished before `cutoff`
    /// (Unix time, s), oldest first.
    pub fn finished_before(&self, cutoff: f64) -> Res<Vec<String>> {
        self.reading(|| {
            let c = self.conn();
            let mut st = c.prepare(
                "SELECT id FROM jobs WHERE state IN ('done', 'failed', 'cancelled')
                 AND finished IS NOT NULL AND finished < ?1 ORDER BY finished",
            )?;
            Ok(st
                .query_map([cutoff], |r| r.get(0))?
                .collect::<rusqlite::Result<_>>()?)
        })
    }

    /// Rows per table that belong to job `id` (blobs: those it uses), for checks.
    pub fn rows_of(&self, id: &str) -> Res<Vec<(&'static str, u64)>> {
        self.reading(|| {
            let c = self.conn();
            let mut out = Vec::new();
            for (table, col) in [
                ("jobs", "id"),
                ("psi", "job"),
                ("drivers", "job"),
                ("pieces", "job"),
                ("results", "job"),
                ("job_blobs", "job"),
            ] {
                let n: u64 = c.query_row(
                    &format!("SELECT COUNT(*) FROM {table} WHERE {col} = ?1"),
                    [id],
                    |r| r.get(0),
                )?;
                out.push((table, n));
            }
            let n: u64 = c.query_row(
            "SELECT COUNT(*) FROM blobs WHERE hash IN (SELECT hash FROM job_blobs WHERE job = ?1)",
            [id],
            |r| r.get(0),
        )?;
            out.push(("blobs", n));
            Ok(out)
        })
    }

    /// Rows in each table, for checks.
    pub fn table_rows(&self) -> Res<Vec<(&'static str, u64)>> {
        self.reading(|| {
            let c = self.conn();
            let mut out = Vec::new();
            for table in [
                "jobs",
                "psi",
                "drivers",
                "pieces",
                "results",
                "job_blobs",
                "blobs",
            ] {
                let n: u64 =
                    c.query_row(&format!("SELECT COUNT(*) FROM {table}"), [], |r| r.get(0))?;
                out.push((table, n));
            }
            Ok(out)
        })
    }

    pub fn set_state(&self, id: &str, state: JobState, error: &str) -> Res<()> {
        self.writing(|| {
        let finished = state.is_final().then(now);
        self.conn().execute(
            "UPDATE jobs SET state = ?2, error = ?3, finished = COALESCE(?4, finished) WHERE id = ?1",
            params![id, state.as_str(), error, finished],
        )?;
        Ok(())
        })
    }

    /// Marks a job running unless it has already ended (a cancel can come before its driver
    /// starts); returns whether it runs.
    pub fn start(&self, id: &str) -> Res<bool> {
        self.writing(|| {
        let n = self.conn().execute(
            "UPDATE jobs SET state = 'running', error = '' WHERE id = ?1 AND state IN ('queued', 'running')",
            params![id],
        )?;
        Ok(n == 1)
        })
    }

    pub fn add_seconds(&self, id: &str, s: f64) -> Res<()> {
        self.writing(|| {
            self.conn().execute(
                "UPDATE jobs SET seconds = seconds + ?2 WHERE id = ?1",
                params![id, s],
            )?;
            Ok(())
        })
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
            owner: r.get(8)?,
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
            owner: raw.owner,
        })
    }

    const COLS: &'static str = "id, name, job, state, error, created, finished, seconds, owner";

    pub fn job(&self, id: &str) -> Res<Option<JobRow>> {
        self.reading(|| {
            self.conn()
                .query_row(
                    &format!("SELECT {} FROM jobs WHERE id = ?1", Self::COLS),
                    [id],
                    Self::raw_row,
                )
                .optional()?
                .map(Self::parse_row)
                .transpose()
        })
    }

    /// Every readable job, in submission order. A row that cannot be read is logged and
    /// left out of the list, so that one bad row does not hide the others; read on its own
    /// ([`Self::job`]) it is an error, and a coordinator starting parks its job with the
    /// reason.
    pub fn jobs(&self) -> Res<Vec<JobRow>> {
        self.jobs_where("ORDER BY seq", params![])
    }

    /// The newest `max` jobs of `owner` (of every owner with `None`), oldest first, as
    /// [`Self::jobs`] reads them: what a `List` may answer with, read with a cap.
    pub fn jobs_visible(&self, owner: Option<&str>, max: usize) -> Res<Vec<JobRow>> {
        let max = i64::try_from(max).unwrap_or(i64::MAX);
        let mut rows = self.jobs_where(
            "WHERE ?1 IS NULL OR owner = ?1 ORDER BY seq DESC LIMIT ?2",
            params![owner, max],
        )?;
        rows.reverse();
        Ok(rows)
    }

    /// The readable jobs of `SELECT … FROM jobs {tail}`; an unreadable row is logged and
    /// left out.
    fn jobs_where(&self, tail: &str, p: impl rusqlite::Params) -> Res<Vec<JobRow>> {
        self.reading(|| {
            let raws: Vec<RawJob> = {
                let c = self.conn();
                let mut st = c.prepare(&format!("SELECT {} FROM jobs {tail}", Self::COLS))?;
                st.query_map(p, Self::raw_row)?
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
        })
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
        self.reading(|| {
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
        })
    }

    /// The value of one column of one row, if the row exists, decoded.
    fn one<T: serde::de::DeserializeOwned>(
        &self,
        sql: &str,
        params: impl rusqlite::Params,
        what: impl FnOnce() -> String,
    ) -> Res<Option<T>> {
        self.reading(|| {
            let v: Option<Value> = self
                .conn()
                .prepare_cached(sql)?
                .query_row(params, |r| r.get(0))
                .optional()?;
            v.map(|v| decode(v, &what())).transpose()
        })
    }

    pub fn save_psi(&self, job: &str, guess: u32, psi: &Psi) -> Res<()> {
        self.writing(|| {
        let c = self.conn();
        let tx = c.unchecked_transaction()?;
        tx.prepare_cached(
            "INSERT OR REPLACE INTO psi (job, guess, state) SELECT ?1, ?2, ?3 WHERE EXISTS (SELECT 1 FROM jobs WHERE id = ?1)",
        )?
        .execute(params![job, guess, codec::to_bytes(psi)])?;
        // The block just told is no longer needed piece by piece.
        tx.prepare_cached("DELETE FROM pieces WHERE job = ?1 AND guess = ?2")?
            .execute(params![job, guess])?;
        Ok(tx.commit()?)
        })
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
        self.writing(|| {
        let c = self.conn();
        let tx = c.unchecked_transaction()?;
        tx.execute(
            "INSERT OR REPLACE INTO drivers (job, guess, state) SELECT ?1, ?2, ?3 WHERE EXISTS (SELECT 1 FROM jobs WHERE id = ?1)",
            params![job, guess, codec::to_bytes(driver)],
        )?;
        tx.execute(
            "DELETE FROM pieces WHERE job = ?1 AND guess = ?2",
            params![job, guess],
        )?;
        Ok(tx.commit()?)
        })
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
        self.writing(|| {
        let c = self.conn();
        let tx = c.unchecked_transaction()?;
        {
            let mut st = tx.prepare_cached(
                "INSERT OR REPLACE INTO pieces (job, guess, iteration, piece, vals) SELECT ?1, ?2, ?3, ?4, ?5 WHERE EXISTS (SELECT 1 FROM jobs WHERE id = ?1)",
            )?;
            for p in pieces {
                st.execute(params![p.job, p.guess, p.iteration, p.piece, p.vals])?;
            }
        }
        Ok(tx.commit()?)
        })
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
        self.reading(|| {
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
        })
    }

    pub fn save_result(&self, job: &str, r: &RunResult) -> Res<()> {
        self.writing(|| {
        self.conn().execute(
            "INSERT OR REPLACE INTO results (job, guess, method, result) SELECT ?1, ?2, ?3, ?4 WHERE EXISTS (SELECT 1 FROM jobs WHERE id = ?1)",
            params![job, r.guess, r.method.name(), codec::to_bytes(r)],
        )?;
        Ok(())
        })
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
        self.reading(|| {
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
        })
    }

    /// Makes the store full, as a full disk would, for fault drills: the file is capped at
    /// its present size (`PRAGMA max_page_count`, on this connection, which every write of
    /// the coordinator goes through), then every free page, and the room left in the
    /// ballast's own pages, is taken up by ballast rows. Writes that fit in the room left in
    /// their own pages still succeed; the first that needs a page fails (`SQLITE_FULL`).
    /// Returns the page count it is capped at. [`unfill`](Self::unfill) gives the space back.
    pub fn fill(&self) -> Res<u64> {
        self.writing(|| {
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
        })
    }

    /// Lifts the cap of [`fill`](Self::fill) and drops its ballast.
    pub fn unfill(&self) -> Res<()> {
        self.writing(|| {
            let c = self.conn();
            c.query_row("PRAGMA max_page_count = 4294967294", [], |r| {
                r.get::<_, u64>(0)
            })?;
            Ok(c.execute_batch("DROP TABLE IF EXISTS ballast")?)
        })
    }

    /// Stores a blob that job `job` uses, recording the use (nothing while the job row is
    /// gone).
    pub fn put_job_blob(&self, job: &str, hash: &str, data: &[u8]) -> Res<()> {
        self.writing(|| {
        let c = self.conn();
        let tx = c.unchecked_transaction()?;
        let n = tx.execute(
            "INSERT OR IGNORE INTO job_blobs (job, hash) SELECT ?1, ?2 WHERE EXISTS (SELECT 1 FROM jobs WHERE id = ?1)",
            params![job, hash],
        )?;
        let used = n == 1
            || tx
                .prepare("SELECT 1 FROM job_blobs WHERE job = ?1 AND hash = ?2")?
                .exists(params![job, hash])?;
        if used {
            tx.execute(
                "INSERT OR IGNORE INTO blobs (hash, data) VALUES (?1, ?2)",
                params![hash, data],
            )?;
        }
        Ok(tx.commit()?)
        })
    }

    pub fn blob(&self, hash: &str) -> Res<Option<Vec<u8>>> {
        self.reading(|| {
            Ok(self
                .conn()
                .query_row("SELECT data FROM blobs WHERE hash = ?1", [hash], |r| {
                    r.get(0)
                })
                .optional()?)
        })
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
    fn a_list_reads_the_newest_jobs_of_its_owner_up_to_its_cap() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("s.db")).unwrap();
        let job = job();
        for (id, owner) in [
            ("a1", "alice"),
            ("b1", "bob"),
            ("a2", "alice"),
            ("a3", "alice"),
        ] {
            store
                .insert_job_for(id, owner, "", &job, None)
                .unwrap()
                .unwrap();
        }
        let ids = |owner, max| -> Vec<String> {
            let rows = store.jobs_visible(owner, max).unwrap();
            rows.into_iter().map(|r| r.id).collect()
        };
        assert_eq!(ids(Some("alice"), 2), ["a2", "a3"]);
        assert_eq!(ids(Some("alice"), 10), ["a1", "a2", "a3"]);
        assert_eq!(ids(Some("bob"), 10), ["b1"]);
        assert!(ids(Some("carol"), 10).is_empty());
        assert_eq!(ids(None, 3), ["b1", "a2", "a3"]);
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

    /// Fills every table for job `id`: a PSI row, a driver, two pieces, a result, and the
    /// blobs `shared` and one of its own.
    fn fill(store: &Store, id: &str, job: &Job) {
        store.insert_job(id, "spec", job).unwrap();
        let psi = Psi::new(job.psi, &job.starts[0], &job.bounds, job.seed, 0);
        {
            // The psi table is only read now (earlier versions wrote it): write it by hand.
            let c = store.conn();
            c.execute(
                "INSERT INTO psi (job, guess, state) VALUES (?1, 1, ?2)",
                params![id, codec::to_bytes(&psi)],
            )
            .unwrap();
        }
        store.save_driver(id, 0, &GuessDriver::new(job, 0)).unwrap();
        store.save_piece(id, 1, 0, 0, &[1.0, 2.0]).unwrap();
        store.save_piece(id, 1, 0, 1, &[3.0]).unwrap();
        store
            .save_result(id, &psi_result(job, 0, &psi, 0.5))
            .unwrap();
        store.put_job_blob(id, "shared", b"objective").unwrap();
        store
            .put_job_blob(id, &format!("own-{id}"), b"own")
            .unwrap();
    }

    #[test]
    fn deleting_a_job_removes_every_row_of_it_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("s.db")).unwrap();
        let job = job();
        fill(&store, "a", &job);
        fill(&store, "b", &job);
        let all = |id: &str| store.rows_of(id).unwrap();
        let want: Vec<(&str, u64)> = vec![
            ("jobs", 1),
            ("psi", 1),
            ("drivers", 1),
            ("pieces", 2),
            ("results", 1),
            ("job_blobs", 2),
            ("blobs", 2),
        ];
        assert_eq!(all("a"), want);
        assert_eq!(all("b"), want);
        let before = store.table_rows().unwrap();
        assert_eq!(before.iter().find(|t| t.0 == "blobs").unwrap().1, 3);

        assert!(store.delete_job("a").unwrap());
        assert!(all("a").iter().all(|(_, n)| *n == 0), "{:?}", all("a"));
        assert_eq!(all("b"), want, "the other job is untouched");
        // Every table lost exactly job a's rows; the shared blob stays for b.
        let after = store.table_rows().unwrap();
        for ((t, n0), (_, n1)) in before.iter().zip(&after) {
            let of_a = want.iter().find(|w| w.0 == *t).unwrap().1;
            let lost = if *t == "blobs" { 1 } else { of_a };
            assert_eq!(n0 - n1, lost, "table {t}");
        }
        assert_eq!(
            store.blob("shared").unwrap().as_deref(),
            Some(&b"objective"[..])
        );
        assert_eq!(store.blob("own-a").unwrap(), None);
        assert!(
            !store.delete_job("a").unwrap(),
            "deleting twice finds nothing"
        );

        // A driver still winding down writes nothing behind a deleted job.
        let psi = Psi::new(job.psi, &job.starts[0], &job.bounds, job.seed, 0);
        store.save_piece("a", 1, 0, 0, &[1.0]).unwrap();
        store
            .save_driver("a", 0, &GuessDriver::new(&job, 0))
            .unwrap();
        store.save_psi("a", 1, &psi).unwrap();
        store
            .save_result("a", &psi_result(&job, 0, &psi, 0.5))
            .unwrap();
        store.put_job_blob("a", "own-a", b"own").unwrap();
        store.set_state("a", JobState::Done, "").unwrap();
        assert!(all("a").iter().all(|(_, n)| *n == 0), "{:?}", all("a"));
        assert_eq!(store.blob("own-a").unwrap(), None);

        assert!(store.delete_job("b").unwrap());
        assert!(store.table_rows().unwrap().iter().all(|(_, n)| *n == 0));
    }

    #[test]
    fn retention_finds_only_jobs_that_finished_before_the_cutoff() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("s.db")).unwrap();
        let job = job();
        let day = 86_400.0;
        let t = now();
        // (id, state, finished days ago)
        let jobs = [
            ("old-done", JobState::Done, Some(10.0)),
            ("old-failed", JobState::Failed, Some(8.0)),
            ("old-cancelled", JobState::Cancelled, Some(30.0)),
            ("new-done", JobState::Done, Some(1.0)),
            ("old-running", JobState::Running, None),
            ("old-parked", JobState::Parked, None),
        ];
        for (id, state, ago) in jobs {
            store.insert_job(id, "", &job).unwrap();
            store.set_state(id, state, "").unwrap();
            let c = store.conn();
            c.execute(
                "UPDATE jobs SET created = ?2, finished = ?3 WHERE id = ?1",
                params![id, t - 40.0 * day, ago.map(|a: f64| t - a * day)],
            )
            .unwrap();
        }
        assert_eq!(
            store.finished_before(t - 7.0 * day).unwrap(),
            ["old-cancelled", "old-done", "old-failed"]
        );
        assert_eq!(
            store.finished_before(t - 60.0 * day).unwrap(),
            Vec::<String>::new()
        );
    }

    #[test]
    fn a_store_of_an_earlier_version_gets_owners_and_blob_uses() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.db");
        let job = job();
        let hash = super::super::driver::blob_hash(&fetalfarm_shared::farm_context(&job));
        {
            // The schema before owners and blob uses.
            let c = Connection::open(&path).unwrap();
            c.execute_batch(
                "CREATE TABLE jobs (
                     id TEXT PRIMARY KEY, seq INTEGER NOT NULL, name TEXT NOT NULL,
                     spec TEXT NOT NULL, job TEXT NOT NULL, state TEXT NOT NULL,
                     error TEXT NOT NULL DEFAULT '', created REAL NOT NULL, finished REAL,
                     seconds REAL NOT NULL DEFAULT 0);
                 CREATE TABLE blobs (hash TEXT PRIMARY KEY, data BLOB NOT NULL);",
            )
            .unwrap();
            c.execute(
                "INSERT INTO jobs (id, seq, name, spec, job, state, created) VALUES ('old', 1, 'n', '', ?1, 'done', 0)",
                [codec::to_bytes(&job)],
            )
            .unwrap();
            c.execute("INSERT INTO blobs (hash, data) VALUES (?1, x'00')", [&hash])
                .unwrap();
        }
        let store = Store::open(&path).unwrap();
        assert_eq!(store.job("old").unwrap().unwrap().owner, CLIENT_USER);
        assert_eq!(store.rows_of("old").unwrap().last(), Some(&("blobs", 1)));
        assert!(store.delete_job("old").unwrap());
        assert_eq!(store.blob(&hash).unwrap(), None);
        // Opening again changes nothing.
        drop(store);
        let store = Store::open(&path).unwrap();
        assert!(store.jobs().unwrap().is_empty());
    }

    #[test]
    fn the_quota_counts_an_owners_queued_and_running_jobs() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("s.db")).unwrap();
        let job = job();
        let ins =
            |id: &str, owner: &str| store.insert_job_for(id, owner, "", &job, Some(2)).unwrap();
        assert_eq!(ins("a1", "alice"), Ok(()));
        assert_eq!(ins("a2", "alice"), Ok(()));
        assert_eq!(ins("a3", "alice"), Err(2));
        assert_eq!(ins("b1", "bob"), Ok(()), "another user's jobs do not count");
        store.set_state("a1", JobState::Done, "").unwrap();
        assert_eq!(ins("a3", "alice"), Ok(()), "a finished job frees its place");
        assert_eq!(store.job("a3").unwrap().unwrap().owner, "alice");
        assert_eq!(store.job("a4").unwrap().map(|r| r.id), None);
    }

    #[test]
    fn an_empty_or_foreign_file_is_refused_by_name_and_a_new_store_is_marked() {
        let dir = tempfile::tempdir().unwrap();
        let refused = |path: &Path| {
            let e = Store::open(path).err().expect("refused");
            assert!(matches!(e, StoreError::NotAStore { .. }), "{e}");
            let msg = e.to_string();
            assert!(msg.contains(&path.display().to_string()), "{msg}");
            msg
        };
        let empty = dir.path().join("empty.db");
        std::fs::write(&empty, b"").unwrap();
        assert!(refused(&empty).contains("empty (0 bytes)"));
        assert_eq!(
            std::fs::metadata(&empty).unwrap().len(),
            0,
            "left as it was"
        );
        let text = dir.path().join("notes.db");
        std::fs::write(&text, "not a database, but longer than a SQLite header").unwrap();
        assert!(refused(&text).contains("not a SQLite database"));
        let short = dir.path().join("short.db");
        std::fs::write(&short, b"SQLite").unwrap();
        assert!(refused(&short).contains("6 bytes"));
        assert!(refused(dir.path()).contains("directory"));
        let other = dir.path().join("other.db");
        Connection::open(&other)
            .unwrap()
            .execute_batch("CREATE TABLE t (x)")
            .unwrap();
        assert!(refused(&other).contains("without fetalfarm's tables"));
        let app = dir.path().join("app.db");
        Connection::open(&app)
            .unwrap()
            .execute_batch("PRAGMA application_id = 42; CREATE TABLE jobs (x)")
            .unwrap();
        assert!(refused(&app).contains("another program's SQLite database (application id 0x2a)"));

        // A new store is marked, and made without a temporary file left behind.
        let fresh = dir.path().join("fresh.db");
        drop(Store::open(&fresh).unwrap());
        let c = Connection::open(&fresh).unwrap();
        let pragma = |name: &str| -> i32 {
            c.query_row(&format!("PRAGMA {name}"), [], |r| r.get(0))
                .unwrap()
        };
        assert_eq!(pragma("application_id"), APPLICATION_ID);
        assert_eq!(pragma("user_version"), SCHEMA_VERSION);
        let left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".creating-"))
            .collect();
        assert!(left.is_empty(), "{left:?}");
        // One of a newer version is refused (its rows may mean something else).
        c.execute_batch("PRAGMA user_version = 99").unwrap();
        drop(c);
        assert!(refused(&fresh).contains("newer fetalfarm (store schema 99"));
    }

    #[test]
    fn damage_sqlite_reports_is_noted_at_once_and_nothing_more_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.db");
        let job = job();
        let root: i64 = {
            let store = Store::open(&path).unwrap();
            store.insert_job("j", "", &job).unwrap();
            store
                .save_driver("j", 0, &GuessDriver::new(&job, 0))
                .unwrap();
            let c = store.conn();
            c.query_row(
                "SELECT rootpage FROM sqlite_master WHERE name = 'drivers'",
                [],
                |r| r.get(0),
            )
            .unwrap()
        };
        // Garbage over the root page of the drivers table (closed: the WAL is in the file).
        {
            use std::io::{Seek, SeekFrom, Write};
            let mut f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
            f.seek(SeekFrom::Start((root as u64 - 1) * 4096)).unwrap();
            f.write_all(&[0xa5; 4096]).unwrap();
        }
        let store = Store::open(&path).unwrap();
        assert_eq!(store.damage(), None, "not looked at yet");
        let e = store.driver("j", 0).unwrap_err();
        assert!(e.is_damage() && !e.retryable(), "{e}");
        let msg = e.to_string();
        assert!(msg.contains(&path.display().to_string()), "{msg}");
        assert!(msg.contains("restore the latest backup"), "{msg}");
        assert!(store.damage().is_some());
        // Nothing more goes into the file; what is readable still is.
        let e = store.insert_job("k", "", &job).unwrap_err();
        assert!(e.is_damage(), "{e}");
        assert!(
            store
                .set_state("j", JobState::Parked, "x")
                .unwrap_err()
                .is_damage()
        );
        assert_eq!(store.job("j").unwrap().unwrap().state, JobState::Queued);
        assert!(store.check().unwrap_err().is_damage());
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
