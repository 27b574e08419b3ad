//! One coordinator per store: an exclusive lock on a sidecar file `<store>.lock`, taken
//! before the store is opened and held while the coordinator serves.
//!
//! Two coordinators on one store would both resume its unfinished jobs and drive them at
//! once, each overwriting the other's driver states. The lock is an advisory `flock` on the
//! sidecar (not on the SQLite file, whose own locks SQLite manages), so it dies with the
//! process however it ends (a crash, SIGKILL): a stale lock file is harmless and is taken
//! over by the next coordinator. The file says who holds it (pid, host, command, since
//! when), so that the one refused can name the holder. Advisory locks work between
//! processes of one machine; a store on a network file system shared by two machines is not
//! protected (docs/OPERATIONS.md).

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// The lock file of the store at `db`: `<db>.lock`.
pub fn lock_path(db: &Path) -> PathBuf {
    let mut s = db.as_os_str().to_os_string();
    s.push(".lock");
    PathBuf::from(s)
}

/// Why the store's lock was not taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(
        "the job store {store} is in use by another coordinator ({holder}); stop that one first, or give another store (a backup may be taken while it runs: `fetalfarm backup --db {store} --to FILE`)"
    )]
    Held { store: String, holder: String },
    #[error("the lock file {path} of the job store: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// The lock of one store, held until dropped (or the process ends).
#[derive(Debug)]
pub struct StoreLock {
    _file: File,
}

impl StoreLock {
    /// Takes the lock of the store at `db`, or says who holds it.
    pub fn acquire(db: &Path) -> Result<Self, LockError> {
        let path = lock_path(db);
        let io = |source| LockError::Io {
            path: path.display().to_string(),
            source,
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut text = String::new();
                // A holder's note is a few short lines; more is not ours to print.
                let _ = (&file).take(4096).read_to_string(&mut text);
                return Err(LockError::Held {
                    store: db.display().to_string(),
                    holder: describe(&text),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        // Ours now: the note of the previous holder, if any, is replaced.
        file.set_len(0).map_err(io)?;
        file.write_all(note().as_bytes()).map_err(io)?;
        file.flush().map_err(io)?;
        Ok(Self { _file: file })
    }
}

/// What the holder writes into the lock file: one `key=value` a line.
fn note() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "unknown".into());
    let mut command: String = std::env::args().collect::<Vec<_>>().join(" ");
    if command.len() > 300 {
        let mut end = 300;
        while !command.is_char_boundary(end) {
            end -= 1;
        }
        command.truncate(end);
        command.push('…');
    }
    // One line each: a newline in an argument must not forge another key.
    let command = command.replace(['\n', '\r'], " ");
    format!(
        "pid={}\nhost={host}\ncommand={command}\nsince={}\n",
        std::process::id(),
        utc_now()
    )
}

/// The holder named from its note: "pid 12 on host, `command`, since …".
fn describe(note: &str) -> String {
    let get = |key: &str| {
        note.lines()
            .find_map(|l| l.strip_prefix(key)?.strip_prefix('='))
            .map(str::trim)
            .filter(|v| !v.is_empty())
    };
    match get("pid") {
        Some(pid) => format!(
            "pid {pid} on {}, `{}`, since {}",
            get("host").unwrap_or("an unknown host"),
            get("command").unwrap_or("?"),
            get("since").unwrap_or("?")
        ),
        // Between taking the lock and writing its note, or an older holder.
        None => "its holder has not written its name".into(),
    }
}

/// The time now, UTC, as `2026-12-18T15:03:07Z`.
fn utc_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    // Civil from days (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_is_refused_naming_the_holder_and_freed_on_drop() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("s.db");
        let first = StoreLock::acquire(&db).unwrap();
        let e = StoreLock::acquire(&db).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, LockError::Held { .. }), "{msg}");
        assert!(msg.contains(&db.display().to_string()), "{msg}");
        assert!(
            msg.contains(&format!("pid {} on ", std::process::id())),
            "{msg}"
        );
        assert!(msg.contains("since 20"), "{msg}");
        drop(first);
        let _again = StoreLock::acquire(&db).expect("free once dropped");
    }

    #[test]
    fn the_date_is_civil() {
        let t = utc_now();
        assert_eq!(t.len(), 20, "{t}");
        assert!(t.starts_with("20") && t.ends_with('Z'), "{t}");
    }
}
