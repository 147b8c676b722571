//! Per-key locks that work across threads, processes and hosts sharing a
//! filesystem.
//!
//! A lock is a file created with `O_EXCL` that names its holder (host, pid). A
//! heartbeat thread refreshes the mtime of every lock this process holds, so a
//! holder on another host is known alive by its mtime (a pid means nothing
//! there). A lock is stale when its holder is on this host and its pid is gone,
//! or when its mtime is older than [`STALE_AFTER`]. Breaking a stale lock
//! renames it to a unique name first, so two breakers cannot both win.

use std::collections::BTreeSet;
use std::fs::{self, OpenOptions};
use std::io::{ErrorKind, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, SystemTime};

use serde::{Deserialize, Serialize};

use super::{ActionKey, StoreError, ctx};

/// A lock whose mtime is older than this is stale, wherever its holder is.
pub const STALE_AFTER: Duration = Duration::from_secs(60);
/// How often held locks are refreshed.
const HEARTBEAT: Duration = Duration::from_secs(5);

#[derive(Debug, Serialize, Deserialize)]
struct Holder {
    host: String,
    pid: u32,
    since: u64,
}

/// A held lock; released on drop.
#[derive(Debug)]
pub struct KeyLock {
    path: PathBuf,
}

fn held() -> &'static Mutex<BTreeSet<PathBuf>> {
    static HELD: OnceLock<Mutex<BTreeSet<PathBuf>>> = OnceLock::new();
    HELD.get_or_init(|| {
        std::thread::Builder::new()
            .name("lock-heartbeat".into())
            .spawn(|| {
                loop {
                    std::thread::sleep(HEARTBEAT);
                    let paths: Vec<PathBuf> = held()
                        .lock()
                        .map(|set| set.iter().cloned().collect())
                        .unwrap_or_default();
                    for path in paths {
                        if let Ok(file) = OpenOptions::new().append(true).open(&path) {
                            let _ = file.set_modified(SystemTime::now());
                        }
                    }
                }
            })
            .ok();
        Mutex::new(BTreeSet::new())
    })
}

impl KeyLock {
    pub(super) fn acquire(
        dir: &Path,
        key: &ActionKey,
        host: &str,
        cancel: &AtomicBool,
    ) -> Result<KeyLock, StoreError> {
        let path = dir.join(format!("{}.lock", key.as_str()));
        let mut pause = Duration::from_millis(5);
        loop {
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut file) => {
                    let holder = Holder {
                        host: host.to_string(),
                        pid: std::process::id(),
                        since: SystemTime::now()
                            .duration_since(SystemTime::UNIX_EPOCH)
                            .map_or(0, |d| d.as_secs()),
                    };
                    let bytes = serde_json::to_vec(&holder).expect("holders serialise");
                    ctx("cannot write lock", &path, file.write_all(&bytes))?;
                    held()
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .insert(path.clone());
                    return Ok(KeyLock { path });
                }
                Err(err) if err.kind() == ErrorKind::AlreadyExists => {
                    if is_stale(&path, host) {
                        break_lock(&path);
                        continue;
                    }
                }
                Err(err) => return ctx("cannot create lock", &path, Err(err)),
            }
            if cancel.load(Ordering::Relaxed) {
                return ctx(
                    "interrupted while waiting for lock",
                    &path,
                    Err(std::io::Error::new(ErrorKind::Interrupted, "interrupted")),
                );
            }
            std::thread::sleep(pause);
            pause = (pause * 2).min(Duration::from_millis(200));
        }
    }
}

impl Drop for KeyLock {
    fn drop(&mut self) {
        held()
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&self.path);
        let _ = fs::remove_file(&self.path);
    }
}

fn is_stale(path: &Path, host: &str) -> bool {
    let Ok(meta) = fs::metadata(path) else {
        return false;
    };
    let age = meta
        .modified()
        .ok()
        .and_then(|m| SystemTime::now().duration_since(m).ok())
        .unwrap_or_default();
    if age > STALE_AFTER {
        return true;
    }
    let holder: Option<Holder> = fs::read(path)
        .ok()
        .and_then(|bytes| serde_json::from_slice(&bytes).ok());
    match holder {
        Some(holder) if holder.host == host => !crate::exec::process::is_alive(holder.pid),
        Some(_) => false,
        // Being written right now, or garbage: give a writer a moment.
        None => age > Duration::from_secs(2),
    }
}

fn break_lock(path: &Path) {
    let aside = path.with_extension(format!("stale-{}-{}", std::process::id(), nanos()));
    if fs::rename(path, &aside).is_err() {
        return;
    }
    // Between our staleness check and the rename, another breaker may have
    // removed the stale lock and a live holder taken a fresh one: if what we
    // moved aside is live, put it back (hard_link fails if the name is taken).
    if !is_stale(&aside, &crate::cache::hostname()) {
        let _ = fs::hard_link(&aside, path);
    } else {
        tracing::warn!("broke stale lock `{}`", path.display());
    }
    let _ = fs::remove_file(&aside);
}

fn nanos() -> u128 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos())
}
