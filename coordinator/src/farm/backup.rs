//! Online backups of a store (`fetalfarm backup`).
//!
//! SQLite's backup API copies every page of the store in one step, under one read
//! transaction: the copy is the store as it was at one commit, while the coordinator goes on
//! writing (WAL lets readers and the writer pass each other). It does not take the store's
//! lock ([`super::lock`]), which only keeps a second coordinator out. The copy is written
//! under a temporary name, checked (`PRAGMA integrity_check`, and that it is a fetalfarm
//! store), flushed to disk and only then renamed into place, so that a failed or damaged copy
//! never takes the place of an earlier good backup.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rusqlite::backup::StepResult;
use rusqlite::{Connection, OpenFlags};

use super::store::{Store, StoreError, check_file, with_suffix};

/// A backup made.
#[derive(Debug, Clone)]
pub struct Backup {
    /// The copy.
    pub path: PathBuf,
    /// Jobs in it, of every state.
    pub jobs: u64,
    pub bytes: u64,
    /// Wall time of the copy and its check, s.
    pub seconds: f64,
}

/// Why no backup was made.
#[derive(Debug, thiserror::Error)]
pub enum BackupError {
    #[error(
        "{0} exists: give another path, or --replace to replace it (only an earlier backup, a fetalfarm store, is replaced)"
    )]
    Exists(String),
    #[error("{0} is the store itself: give another path")]
    SameFile(String),
    #[error("{path} is not replaced: {reason}")]
    NotReplaced { path: String, reason: String },
    #[error(
        "the copy of {store} failed its check ({what}): the store is likely damaged, and nothing was written to {to}; keep the earlier backups (docs/OPERATIONS.md)"
    )]
    BadCopy {
        store: String,
        to: String,
        what: String,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl From<rusqlite::Error> for BackupError {
    fn from(e: rusqlite::Error) -> Self {
        Self::Store(e.into())
    }
}

/// How long the copy waits for the store's locks (a checkpoint in progress) before giving up.
const BUSY_WAIT: Duration = Duration::from_secs(60);

/// Copies the store at `db` to a new file `to` (replacing it only if `replace` and it is an
/// earlier backup), checks the copy and returns what it holds.
pub fn backup(db: &Path, to: &Path, replace: bool) -> Result<Backup, BackupError> {
    let t0 = Instant::now();
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| StoreError::Io { path, source }
    };
    let meta = std::fs::metadata(db).map_err(io(db))?;
    check_file(db, &meta)?;
    // Read-write without create: a read-only connection cannot always open a WAL store whose
    // coordinator is stopped, and nothing is written through this one.
    let src = Connection::open_with_flags(
        db,
        OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )?;
    src.busy_timeout(Duration::from_secs(5))?;
    Store::identify(&src, db)?;
    check_target(db, to, replace)?;

    let tmp = with_suffix(to, &format!(".partial-{}", std::process::id()));
    let remove_tmp = || {
        for suffix in ["", "-wal", "-shm", "-journal"] {
            let _ = std::fs::remove_file(with_suffix(&tmp, suffix));
        }
    };
    remove_tmp();
    let made = copy_and_check(&src, db, &tmp, to);
    drop(src);
    let jobs = match made {
        Ok(jobs) => jobs,
        Err(e) => {
            remove_tmp();
            return Err(e);
        }
    };
    let durable = (|| {
        std::fs::File::open(&tmp)?.sync_all()?;
        std::fs::rename(&tmp, to)?;
        if let Some(dir) = to.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::File::open(dir)?.sync_all()?;
        }
        Ok(())
    })();
    if let Err(e) = durable {
        remove_tmp();
        return Err(io(to)(e).into());
    }
    Ok(Backup {
        path: to.to_path_buf(),
        jobs,
        bytes: std::fs::metadata(to).map_err(io(to))?.len(),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Refuses a target that is the store itself, or an existing file unless `replace` and it
/// is a fetalfarm store closed cleanly.
fn check_target(db: &Path, to: &Path, replace: bool) -> Result<(), BackupError> {
    let shown = to.display().to_string();
    let meta = match std::fs::metadata(to) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            // Its directory must be there: said by name rather than as SQLite's "unable to
            // open database file".
            if let Some(dir) = to.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::metadata(dir).map_err(|source| StoreError::Io {
                    path: dir.display().to_string(),
                    source,
                })?;
            }
            return Ok(());
        }
        Err(source) => {
            return Err(StoreError::Io {
                path: shown,
                source,
            }
            .into());
        }
    };
    let same = match (std::fs::canonicalize(db), std::fs::canonicalize(to)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same {
        return Err(BackupError::SameFile(shown));
    }
    if !replace {
        return Err(BackupError::Exists(shown));
    }
    let not_replaced = |reason: String| BackupError::NotReplaced {
        path: shown.clone(),
        reason,
    };
    check_file(to, &meta).map_err(|e| not_replaced(e.to_string()))?;
    if with_suffix(to, "-wal").exists() {
        return Err(not_replaced(format!(
            "{}-wal is there: the file is open, or was not closed cleanly",
            to.display()
        )));
    }
    let old = Connection::open_with_flags(
        to,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|e| not_replaced(e.to_string()))?;
    Store::identify(&old, to).map_err(|e| not_replaced(e.to_string()))?;
    Ok(())
}

/// Copies every page of `src` into a new file `tmp` and checks it; returns its job count.
fn copy_and_check(src: &Connection, db: &Path, tmp: &Path, to: &Path) -> Result<u64, BackupError> {
    let mut dst = Connection::open(tmp)?;
    {
        let b = rusqlite::backup::Backup::new(src, &mut dst)?;
        let deadline = Instant::now() + BUSY_WAIT;
        loop {
            match b.step(-1)? {
                StepResult::Done => break,
                StepResult::More => {}
                _ if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
                _ => {
                    return Err(StoreError::Io {
                        path: db.display().to_string(),
                        source: std::io::Error::other(format!(
                            "the store stayed locked for {BUSY_WAIT:?}"
                        )),
                    }
                    .into());
                }
            }
        }
    }
    let bad = |what: String| BackupError::BadCopy {
        store: db.display().to_string(),
        to: to.display().to_string(),
        what,
    };
    let found: Vec<String> = {
        let mut st = dst.prepare("PRAGMA integrity_check(10)")?;
        st.query_map([], |r| r.get(0))
            .and_then(|rows| rows.collect::<rusqlite::Result<_>>())
            .map_err(|e| bad(e.to_string()))?
    };
    if found != ["ok"] {
        return Err(bad(format!("PRAGMA integrity_check: {}", found.join("; "))));
    }
    Store::identify(&dst, to).map_err(|e| bad(e.to_string()))?;
    let jobs: u64 = dst
        .query_row("SELECT COUNT(*) FROM jobs", [], |r| r.get(0))
        .map_err(|e| bad(e.to_string()))?;
    dst.close().map_err(|(_, e)| e)?;
    Ok(jobs)
}
