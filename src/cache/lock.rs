//! Per-key locks that work across threads, processes and hosts sharing a
//! filesystem.
//!
//! A lock is a file that names its holder (host, pid, and the kernel and pid
//! namespace the pid belongs to). It is created by writing the holder to a
//! unique temp file and hard-linking that to the lock's name: `link(2)` is
//! atomic and fails when the name exists, on NFS too, and no reader ever sees a
//! lock without its holder. A heartbeat thread refreshes the mtime of every
//! lock this process holds, so a holder on another host is known alive by its
//! mtime (a pid means nothing there). A lock is stale when its holder is on
//! this node and its pid is gone, or when its mtime is older than
//! [`STALE_AFTER`]. Breaking a stale lock renames it to a unique name first, so
//! two breakers cannot both win.

use std::collections::BTreeSet;
use std::fs::{self, File, OpenOptions};
use std::io::{ErrorKind, Read, Write};
use std::os::unix::fs::MetadataExt;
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
    /// The boot id and pid namespace `pid` lives in: machines and containers
    /// may share a host name, and a pid is only worth checking where it was
    /// issued. Absent in locks written before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    node: Option<String>,
}

/// This process's kernel (boot id) and pid namespace, if Linux says.
fn node_identity() -> Option<&'static str> {
    static NODE: OnceLock<Option<String>> = OnceLock::new();
    NODE.get_or_init(|| {
        let boot = fs::read_to_string("/proc/sys/kernel/random/boot_id").ok()?;
        let namespace = fs::read_link("/proc/self/ns/pid").ok()?;
        Some(format!("{}/{}", boot.trim(), namespace.display()))
    })
    .as_deref()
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
        let holder = Holder {
            host: host.to_string(),
            pid: std::process::id(),
            since: SystemTime::now()
                .duration_since(SystemTime::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            node: node_identity().map(str::to_string),
        };
        let bytes = serde_json::to_vec(&holder).expect("holders serialise");
        let mut pause = Duration::from_millis(5);
        loop {
            match try_create(&path, host, &bytes) {
                Ok(true) => {
                    held()
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .insert(path.clone());
                    return Ok(KeyLock { path });
                }
                Ok(false) => {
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

/// Creates the lock file holding `holder`; `false` when it exists already.
fn try_create(path: &Path, host: &str, holder: &[u8]) -> std::io::Result<bool> {
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let temp = path.with_file_name(format!(
        ".{name}.{}.{}.{}.new",
        host.replace('/', "_"),
        std::process::id(),
        nanos()
    ));
    let mut file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&temp)?;
    // The holder must be on disk (on the server, for NFS) before the lock's
    // name points at it.
    let written = file.write_all(holder).and_then(|()| file.sync_all());
    drop(file);
    if let Err(err) = written {
        let _ = fs::remove_file(&temp);
        return Err(err);
    }
    let result = match fs::hard_link(&temp, path) {
        Ok(()) => Ok(true),
        // NFS may report a failure for a link whose reply was lost and whose
        // retry found the name taken (by itself): the link count tells.
        Err(_) if fs::metadata(&temp).is_ok_and(|m| m.nlink() == 2) => Ok(true),
        Err(err) if err.kind() == ErrorKind::AlreadyExists => Ok(false),
        // A filesystem without hard links: exclusive create, then the holder.
        Err(err)
            if err.kind() == ErrorKind::Unsupported || err.raw_os_error() == Some(libc::EPERM) =>
        {
            match OpenOptions::new().write(true).create_new(true).open(path) {
                Ok(mut file) => file.write_all(holder).map(|()| true),
                Err(err) if err.kind() == ErrorKind::AlreadyExists => Ok(false),
                Err(err) => Err(err),
            }
        }
        Err(err) => Err(err),
    };
    let _ = fs::remove_file(&temp);
    result
}

fn is_stale(path: &Path, host: &str) -> bool {
    // Open, then stat the handle: on NFS an open revalidates the attributes
    // (close-to-open consistency), so this mtime is the holder's latest
    // heartbeat and not one cached for up to `acregmax` (60 s by default).
    let Ok(mut file) = File::open(path) else {
        return false;
    };
    let Ok(meta) = file.metadata() else {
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
    let mut bytes = Vec::new();
    let holder: Option<Holder> = file
        .read_to_end(&mut bytes)
        .ok()
        .and_then(|_| serde_json::from_slice(&bytes).ok());
    match holder {
        Some(holder) if holder.host == host && same_node(&holder) => {
            !crate::exec::process::is_alive(holder.pid)
        }
        Some(_) => false,
        // Being written right now, or garbage: give a writer a moment.
        None => age > Duration::from_secs(2),
    }
}

/// Whether the holder's pid can be checked from here.
fn same_node(holder: &Holder) -> bool {
    match (&holder.node, node_identity()) {
        (Some(theirs), Some(ours)) => theirs == ours,
        // An older lock that did not record it: the host name must do.
        (None, _) => true,
        (Some(_), None) => false,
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::sync::atomic::AtomicUsize;

    fn key(n: u8) -> ActionKey {
        ActionKey::parse(&crate::util::hex(&[n; 32])).unwrap()
    }

    fn write_holder(dir: &Path, key: &ActionKey, holder: &Holder, age: Duration) -> PathBuf {
        let path = dir.join(format!("{}.lock", key.as_str()));
        fs::write(&path, serde_json::to_vec(holder).unwrap()).unwrap();
        let file = OpenOptions::new().append(true).open(&path).unwrap();
        file.set_modified(SystemTime::now() - age).unwrap();
        path
    }

    /// Tries to take a lock for `wait`; whether it was taken.
    fn taken_within(dir: &Path, key: &ActionKey, wait: Duration) -> bool {
        let cancel = Arc::new(AtomicBool::new(false));
        let flag = cancel.clone();
        let (done, finished) = std::sync::mpsc::channel::<()>();
        let timer = std::thread::spawn(move || {
            if finished.recv_timeout(wait).is_err() {
                flag.store(true, Ordering::Relaxed);
            }
        });
        let result = KeyLock::acquire(dir, key, &crate::cache::hostname(), &cancel);
        let _ = done.send(());
        timer.join().unwrap();
        result.is_ok()
    }

    #[test]
    fn one_holder_at_a_time_and_nothing_left_behind() {
        let dir = tempfile::tempdir().unwrap();
        let inside = Arc::new(AtomicBool::new(false));
        let entered = Arc::new(AtomicUsize::new(0));
        let never = Arc::new(AtomicBool::new(false));
        let threads: Vec<_> = (0..4)
            .map(|_| {
                let (dir, inside, entered, never) = (
                    dir.path().to_path_buf(),
                    inside.clone(),
                    entered.clone(),
                    never.clone(),
                );
                std::thread::spawn(move || {
                    for _ in 0..25 {
                        let lock = KeyLock::acquire(&dir, &key(1), "here", &never).unwrap();
                        assert!(!inside.swap(true, Ordering::SeqCst), "two holders at once");
                        let holder: Holder = serde_json::from_slice(&fs::read(&lock.path).unwrap())
                            .expect("a held lock names its holder");
                        assert_eq!(holder.pid, std::process::id());
                        std::thread::sleep(Duration::from_micros(200));
                        inside.store(false, Ordering::SeqCst);
                        entered.fetch_add(1, Ordering::SeqCst);
                    }
                })
            })
            .collect();
        for thread in threads {
            thread.join().unwrap();
        }
        assert_eq!(entered.load(Ordering::SeqCst), 100);
        let left: Vec<_> = fs::read_dir(dir.path()).unwrap().flatten().collect();
        assert!(left.is_empty(), "left behind: {left:?}");
    }

    #[test]
    fn another_hosts_lock_is_kept_while_its_heartbeat_is_fresh() {
        let dir = tempfile::tempdir().unwrap();
        let holder = Holder {
            host: "elsewhere".into(),
            pid: 1,
            since: 0,
            node: None,
        };
        let path = write_holder(dir.path(), &key(2), &holder, Duration::from_secs(5));
        assert!(!taken_within(
            dir.path(),
            &key(2),
            Duration::from_millis(300)
        ));
        let kept: Holder = serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
        assert_eq!(kept.host, "elsewhere");
        // No heartbeat for longer than STALE_AFTER: broken.
        write_holder(
            dir.path(),
            &key(2),
            &holder,
            STALE_AFTER + Duration::from_secs(1),
        );
        assert!(taken_within(dir.path(), &key(2), Duration::from_secs(5)));
    }

    #[test]
    fn a_dead_pid_is_trusted_only_on_the_node_that_issued_it() {
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut holder = Holder {
            host: crate::cache::hostname(),
            pid: dead,
            since: 0,
            node: Some("another-boot/pid:[1]".into()),
        };
        // Same host name, other kernel or container: the pid proves nothing.
        write_holder(dir.path(), &key(3), &holder, Duration::ZERO);
        assert!(!taken_within(
            dir.path(),
            &key(3),
            Duration::from_millis(300)
        ));
        // This node: the holder is gone, the lock is broken at once.
        holder.node = node_identity().map(str::to_string);
        write_holder(dir.path(), &key(3), &holder, Duration::ZERO);
        assert!(taken_within(dir.path(), &key(3), Duration::from_secs(5)));
    }
}
