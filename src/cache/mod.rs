//! The content-addressed store: blobs, action entries, keys, locks, the run
//! ledger, gc and verify.
//!
//! Layout under the cache folder:
//!
//! ```text
//! cas/sha256/ab/cdef...        blobs, read-only, written to a temp file then renamed
//! actions/ab/<key>.json        action entries, written last: existence = finished
//! locks/<key>.lock             per-key locks (pid, host; heartbeat by mtime)
//! dirs/<digest>/               folder artefacts materialised from their manifests
//! refs/<workflow>/<item>.json  the keys of the latest run of each item (gc keeps them)
//! runs/<workflow>/<run>.jsonl  the run ledger
//! stat.json                    stat cache: (size, mtime, inode) -> verified digest
//! tmp/                         staging folders of running stages
//! ```
//!
//! A hit is a hit only if every blob it names is present and intact. Intact is
//! checked by the stat cache: a blob whose size, mtime and inode match what was
//! recorded when it was written (or last verified) is trusted; anything else is
//! re-hashed, and a blob with the wrong hash is deleted so the stage runs again.

mod entry;
mod key;
mod ledger;
mod lock;
mod maintenance;
mod stat;

pub use entry::{Artifact, DirManifest, Entry, Failure, ManifestFile};
pub use key::{ActionKey, BlobDigest, InputKey, KeyDescription, canonical_json};
pub use ledger::{Ledger, LedgerEvent, now_secs};
pub use lock::KeyLock;
pub use maintenance::{GcReport, VerifyReport, parse_size};

use std::fs::{self, File};
use std::io::{self, Read, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use sha2::{Digest, Sha256};

use crate::stage::ArtifactType;
use stat::StatCache;

/// The store under one cache folder. Cheap to share between threads.
pub struct Store {
    root: PathBuf,
    stat: Mutex<StatCache>,
    host: String,
}

/// Whether a blob can be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlobState {
    Ok,
    Missing,
    /// Present but its content does not hash to its name (it has been removed).
    Corrupt,
}

/// An I/O error with the path it happened on.
#[derive(Debug, thiserror::Error)]
#[error("{action} `{}`: {source}", path.display())]
pub struct StoreError {
    pub action: &'static str,
    pub path: PathBuf,
    #[source]
    pub source: io::Error,
}

pub type Result<T> = std::result::Result<T, StoreError>;

fn ctx<T>(action: &'static str, path: &Path, result: io::Result<T>) -> Result<T> {
    result.map_err(|source| StoreError {
        action,
        path: path.to_path_buf(),
        source,
    })
}

impl Store {
    /// Opens (creating if needed) the store under `root`.
    pub fn open(root: &Path) -> Result<Store> {
        for sub in [
            "cas/sha256",
            "actions",
            "locks",
            "dirs",
            "refs",
            "runs",
            "tmp",
        ] {
            let dir = root.join(sub);
            ctx("cannot create cache folder", &dir, fs::create_dir_all(&dir))?;
        }
        let stat = StatCache::load(&root.join("stat.json"));
        Ok(Store {
            root: root.to_path_buf(),
            stat: Mutex::new(stat),
            host: hostname(),
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn host(&self) -> &str {
        &self.host
    }

    pub fn blob_path(&self, digest: &BlobDigest) -> PathBuf {
        let hex = digest.as_str();
        self.root.join("cas/sha256").join(&hex[..2]).join(&hex[2..])
    }

    fn entry_path(&self, key: &ActionKey) -> PathBuf {
        let hex = key.as_str();
        self.root
            .join("actions")
            .join(&hex[..2])
            .join(format!("{hex}.json"))
    }

    /// A fresh staging folder under `tmp/`.
    pub fn staging(&self) -> Result<tempfile::TempDir> {
        let tmp = self.root.join("tmp");
        ctx(
            "cannot create a staging folder in",
            &tmp,
            tempfile::Builder::new().prefix("stage-").tempdir_in(&tmp),
        )
    }

    /// Stores a file's content, moving the file into the store. Returns the
    /// digest and size.
    pub fn put_file(&self, path: &Path) -> Result<(BlobDigest, u64)> {
        self.store_file(path, true)
    }

    /// Stores a file's content; moves it when `may_move` and the file is the
    /// stage's own, copies it otherwise.
    ///
    /// A file is the stage's own only if it is a plain file with one link: a
    /// symbolic or hard link to an input or a dataset file (`ln -s`, `ln`, or
    /// `cp -l`) would otherwise be made read-only and moved into the store,
    /// changing a file outside the cache and leaving a blob whose content
    /// depends on it.
    fn store_file(&self, path: &Path, may_move: bool) -> Result<(BlobDigest, u64)> {
        let link = ctx("cannot stat", path, fs::symlink_metadata(path))?;
        let owned = may_move && link.file_type().is_file() && link.nlink() == 1;
        let (digest, size) = hash_file(path)?;
        let target = self.blob_path(&digest);
        if self.blob_state(&digest, size) == BlobState::Ok {
            if owned {
                let _ = fs::remove_file(path);
            }
            return Ok((digest, size));
        }
        if !owned {
            self.write_blob_bytes(&digest, &ctx("cannot read", path, fs::read(path))?)?;
            return Ok((digest, size));
        }
        let parent = target.parent().expect("blob paths have a parent");
        ctx("cannot create", parent, fs::create_dir_all(parent))?;
        // fsync before the rename: the rename must never expose a blob whose
        // content is not on disk yet.
        let file = ctx("cannot open", path, File::open(path))?;
        ctx("cannot sync", path, file.sync_all())?;
        drop(file);
        set_readonly(path);
        match fs::rename(path, &target) {
            Ok(()) => {}
            Err(_) => {
                // Across filesystems (an input outside the cache): copy instead.
                self.write_blob_bytes(&digest, &ctx("cannot read", path, fs::read(path))?)?;
            }
        }
        self.record_stat(&target, &digest);
        Ok((digest, size))
    }

    /// Stores bytes. Returns the digest.
    pub fn put_bytes(&self, bytes: &[u8]) -> Result<BlobDigest> {
        let digest = BlobDigest::of(bytes);
        if self.blob_state(&digest, bytes.len() as u64) != BlobState::Ok {
            self.write_blob_bytes(&digest, bytes)?;
        }
        Ok(digest)
    }

    fn write_blob_bytes(&self, digest: &BlobDigest, bytes: &[u8]) -> Result<()> {
        let target = self.blob_path(digest);
        write_atomic(&target, bytes)?;
        set_readonly(&target);
        self.record_stat(&target, digest);
        Ok(())
    }

    /// Stores a file or folder artefact written by a stage.
    pub fn put_artifact(&self, path: &Path, ty: ArtifactType) -> Result<Artifact> {
        if ty.is_dir() {
            // An output folder that is a link to another folder is listed
            // through the link, but its files belong to someone else: copied.
            let linked = fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink());
            let mut files = Vec::new();
            collect_files(path, path, &mut files)?;
            files.sort();
            let mut manifest = DirManifest { files: Vec::new() };
            let mut total = 0;
            for relative in files {
                let (digest, size) = self.store_file(&path.join(&relative), !linked)?;
                total += size;
                manifest.files.push(ManifestFile {
                    path: relative.to_string_lossy().replace('\\', "/"),
                    digest,
                    size,
                });
            }
            let bytes = serde_json::to_vec(&manifest).expect("manifests serialise");
            let digest = self.put_bytes(&bytes)?;
            Ok(Artifact {
                ty,
                digest,
                size: bytes.len() as u64,
                files: Some(manifest.files.len()),
                total_size: Some(total),
            })
        } else {
            let (digest, size) = self.put_file(path)?;
            Ok(Artifact {
                ty,
                digest,
                size,
                files: None,
                total_size: None,
            })
        }
    }

    /// Checks a blob, re-hashing it unless the stat cache vouches for it. A
    /// corrupt blob is deleted.
    pub fn blob_state(&self, digest: &BlobDigest, size: u64) -> BlobState {
        let path = self.blob_path(digest);
        let Ok(meta) = fs::metadata(&path) else {
            return BlobState::Missing;
        };
        if meta.len() != size {
            self.drop_blob(&path);
            return BlobState::Corrupt;
        }
        if self.lock_stat().verified(&path, &meta, digest) {
            return BlobState::Ok;
        }
        match hash_file(&path) {
            Ok((actual, _)) if actual == *digest => {
                self.record_stat(&path, digest);
                BlobState::Ok
            }
            Ok(_) => {
                self.drop_blob(&path);
                BlobState::Corrupt
            }
            Err(_) => BlobState::Missing,
        }
    }

    fn drop_blob(&self, path: &Path) {
        tracing::warn!("removing corrupt blob `{}`", path.display());
        let _ = fs::remove_file(path);
        self.lock_stat().forget(path);
    }

    /// Whether every blob of an artefact is present and intact.
    pub fn artifact_ok(&self, artifact: &Artifact) -> bool {
        if self.blob_state(&artifact.digest, artifact.size) != BlobState::Ok {
            return false;
        }
        if !artifact.ty.is_dir() {
            return true;
        }
        let intact = match self.read_manifest(&artifact.digest) {
            Some(manifest) => manifest
                .files
                .iter()
                .all(|f| self.blob_state(&f.digest, f.size) == BlobState::Ok),
            None => false,
        };
        if !intact {
            self.drop_materialized(&artifact.digest);
        }
        intact
    }

    /// Forgets the materialised copy of a folder whose files are damaged or
    /// gone. Its files are hard links to the blobs, so an edit to a blob
    /// reached them too; once the folder is stored again, [`Self::materialize`]
    /// must build it afresh instead of handing out the damaged copy.
    fn drop_materialized(&self, digest: &BlobDigest) {
        let dirs = self.root.join("dirs");
        let target = dirs.join(digest.as_str());
        if !target.exists() {
            return;
        }
        // Out of the way first, so no reader sees a half-deleted folder.
        let aside = dirs.join(format!(".stale-{}-{}", digest.as_str(), std::process::id()));
        if fs::rename(&target, &aside).is_ok() {
            let _ = fs::remove_dir_all(&aside);
        }
    }

    /// The manifest of a folder artefact.
    pub fn read_manifest(&self, digest: &BlobDigest) -> Option<DirManifest> {
        let bytes = fs::read(self.blob_path(digest)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    /// A read-only path holding the artefact: the blob itself for files, a
    /// folder of hard links (or copies) for folders.
    pub fn materialize(&self, artifact: &Artifact) -> Result<PathBuf> {
        if !artifact.ty.is_dir() {
            return Ok(self.blob_path(&artifact.digest));
        }
        let target = self.root.join("dirs").join(artifact.digest.as_str());
        if target.join(".complete").exists() {
            return Ok(target);
        }
        let manifest = self
            .read_manifest(&artifact.digest)
            .ok_or_else(|| StoreError {
                action: "cannot read folder manifest",
                path: self.blob_path(&artifact.digest),
                source: io::Error::new(io::ErrorKind::InvalidData, "missing or not a manifest"),
            })?;
        let dirs = self.root.join("dirs");
        let staging = ctx(
            "cannot create a folder in",
            &dirs,
            tempfile::Builder::new().prefix(".tmp-").tempdir_in(&dirs),
        )?;
        for file in &manifest.files {
            if file.path.split('/').any(|c| c == ".." || c.is_empty()) {
                return Err(StoreError {
                    action: "refusing manifest entry",
                    path: PathBuf::from(&file.path),
                    source: io::Error::new(io::ErrorKind::InvalidData, "unsafe path"),
                });
            }
            let dest = staging.path().join(&file.path);
            if let Some(parent) = dest.parent() {
                ctx("cannot create", parent, fs::create_dir_all(parent))?;
            }
            let blob = self.blob_path(&file.digest);
            if fs::hard_link(&blob, &dest).is_err() {
                ctx("cannot copy", &blob, fs::copy(&blob, &dest))?;
            }
        }
        ctx(
            "cannot write",
            staging.path(),
            File::create(staging.path().join(".complete")),
        )?;
        let staged = staging.keep();
        if fs::rename(&staged, &target).is_err() {
            // Another thread or process materialised it first.
            let _ = fs::remove_dir_all(&staged);
        }
        Ok(target)
    }

    /// The entry for a key, if one was written.
    pub fn read_entry(&self, key: &ActionKey) -> Option<Entry> {
        let bytes = fs::read(self.entry_path(key)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    /// The entry for a key if it is a usable hit: present and every blob intact.
    /// A hit refreshes the entry's mtime, which `gc` uses as last use (at most
    /// hourly, so fully cached runs do not write to every entry).
    pub fn lookup(&self, key: &ActionKey) -> Option<Entry> {
        let path = self.entry_path(key);
        let mut file = File::open(&path).ok()?;
        let modified = file.metadata().and_then(|m| m.modified()).ok();
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes).ok()?;
        let entry: Entry = serde_json::from_slice(&bytes).ok()?;
        let ok = entry.outputs.values().all(|a| self.artifact_ok(a));
        if !ok {
            return None;
        }
        let now = std::time::SystemTime::now();
        let stale = modified
            .and_then(|m| now.duration_since(m).ok())
            .is_none_or(|age| age > std::time::Duration::from_secs(3600));
        if stale && let Ok(file) = File::options().append(true).open(&path) {
            let _ = file.set_modified(now);
        }
        Some(entry)
    }

    /// Writes an entry atomically; this is the last step of a stage.
    pub fn write_entry(&self, entry: &Entry) -> Result<()> {
        let path = self.entry_path(&entry.key);
        let bytes = serde_json::to_vec_pretty(entry).expect("entries serialise");
        write_atomic(&path, &bytes)
    }

    /// Takes the lock of a key, waiting for a live holder and breaking a stale one.
    pub fn lock(&self, key: &ActionKey, cancel: &std::sync::atomic::AtomicBool) -> Result<KeyLock> {
        KeyLock::acquire(&self.root.join("locks"), key, &self.host, cancel)
    }

    /// The digest of a file outside the store, through the stat cache.
    pub fn digest_external(&self, path: &Path) -> Result<BlobDigest> {
        let meta = ctx("cannot read", path, fs::metadata(path))?;
        if let Some(digest) = self.lock_stat().lookup(path, &meta) {
            return Ok(digest);
        }
        let (digest, _) = hash_file(path)?;
        self.lock_stat().record(path, &meta, &digest);
        Ok(digest)
    }

    fn record_stat(&self, path: &Path, digest: &BlobDigest) {
        if let Ok(meta) = fs::metadata(path) {
            self.lock_stat().record(path, &meta, digest);
        }
    }

    fn lock_stat(&self) -> std::sync::MutexGuard<'_, StatCache> {
        self.stat.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Saves the stat cache (merged with what other processes saved).
    pub fn save_stat(&self) {
        self.lock_stat().save(&self.root.join("stat.json"));
    }

    /// Records the keys the latest run of `item` used, for `gc` and `explain`.
    pub fn write_refs(
        &self,
        workflow: &str,
        item: &str,
        keys: &std::collections::BTreeMap<String, ActionKey>,
    ) -> Result<()> {
        let path = self.refs_path(workflow, item);
        let bytes = serde_json::to_vec_pretty(keys).expect("refs serialise");
        if fs::read(&path).is_ok_and(|old| old == bytes) {
            return Ok(());
        }
        write_atomic(&path, &bytes)
    }

    /// The keys of the latest run of `item` (`.run` for per-run stages).
    pub fn read_refs(
        &self,
        workflow: &str,
        item: &str,
    ) -> std::collections::BTreeMap<String, ActionKey> {
        fs::read(self.refs_path(workflow, item))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default()
    }

    fn refs_path(&self, workflow: &str, item: &str) -> PathBuf {
        self.root
            .join("refs")
            .join(workflow)
            .join(format!("{item}.json"))
    }
}

fn collect_files(base: &Path, dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let entries = ctx("cannot list", dir, fs::read_dir(dir))?;
    for entry in entries {
        let entry = ctx("cannot list", dir, entry)?;
        let path = entry.path();
        let kind = ctx("cannot stat", &path, entry.file_type())?;
        if kind.is_dir() {
            collect_files(base, &path, out)?;
        } else if kind.is_file() {
            out.push(path.strip_prefix(base).unwrap_or(&path).to_path_buf());
        }
        // Symlinks and other special files are not artefacts: skipped.
    }
    Ok(())
}

/// The sha256 and size of a file.
pub fn hash_file(path: &Path) -> Result<(BlobDigest, u64)> {
    let mut file = ctx("cannot open", path, File::open(path))?;
    let mut hasher = Sha256::new();
    let mut buffer = vec![0u8; 1 << 16];
    let mut size = 0u64;
    loop {
        let n = ctx("cannot read", path, file.read(&mut buffer))?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
        size += n as u64;
    }
    Ok((
        BlobDigest::from_hex(crate::util::hex(&hasher.finalize())),
        size,
    ))
}

/// Writes `bytes` to `path` through a temp file in the same folder, fsynced,
/// then renamed: readers see the old file or the new one, never half of one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let parent = path.parent().expect("store paths have a parent");
    ctx("cannot create", parent, fs::create_dir_all(parent))?;
    let mut temp = ctx(
        "cannot create a temp file in",
        parent,
        tempfile::Builder::new().prefix(".tmp-").tempfile_in(parent),
    )?;
    ctx("cannot write", path, temp.write_all(bytes))?;
    ctx("cannot sync", path, temp.as_file().sync_all())?;
    temp.persist(path).map_err(|err| StoreError {
        action: "cannot rename into",
        path: path.to_path_buf(),
        source: err.error,
    })?;
    Ok(())
}

fn set_readonly(path: &Path) {
    if let Ok(meta) = fs::metadata(path) {
        let mut perms = meta.permissions();
        perms.set_readonly(true);
        let _ = fs::set_permissions(path, perms);
    }
}

/// This machine's host name (for locks on shared filesystems).
pub fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| fs::read_to_string("/etc/hostname"))
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "localhost".to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blobs_round_trip_and_corruption_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let digest = store.put_bytes(b"hello").unwrap();
        assert_eq!(store.blob_state(&digest, 5), BlobState::Ok);
        let path = store.blob_path(&digest);
        let mut perms = fs::metadata(&path).unwrap().permissions();
        #[allow(clippy::permissions_set_readonly_false)]
        perms.set_readonly(false);
        fs::set_permissions(&path, perms).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(10));
        fs::write(&path, b"hellp").unwrap();
        assert_eq!(store.blob_state(&digest, 5), BlobState::Corrupt);
        assert!(!path.exists());
        assert_eq!(store.blob_state(&digest, 5), BlobState::Missing);
    }

    /// A blob edited in place also changes the hard links of a materialised
    /// folder; once the folder is stored again, it is materialised afresh.
    #[test]
    fn a_healed_folder_is_materialised_afresh() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("cache")).unwrap();
        let write = |name: &str| {
            let src = dir.path().join(name);
            fs::create_dir_all(&src).unwrap();
            fs::write(src.join("f.txt"), b"good").unwrap();
            src
        };
        let artifact = store
            .put_artifact(&write("one"), ArtifactType::Dir)
            .unwrap();
        let manifest = store.read_manifest(&artifact.digest).unwrap();
        let blob = store.blob_path(&manifest.files[0].digest);
        let first = store.materialize(&artifact).unwrap();
        let mut perms = fs::metadata(&blob).unwrap().permissions();
        #[allow(clippy::permissions_set_readonly_false)]
        perms.set_readonly(false);
        fs::set_permissions(&blob, perms).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(10));
        fs::write(&blob, b"evil").unwrap();
        assert_eq!(fs::read(first.join("f.txt")).unwrap(), b"evil");
        assert!(!store.artifact_ok(&artifact));
        let again = store
            .put_artifact(&write("two"), ArtifactType::Dir)
            .unwrap();
        assert_eq!(again, artifact);
        let path = store.materialize(&again).unwrap();
        assert_eq!(fs::read(path.join("f.txt")).unwrap(), b"good");
    }

    /// A stage output that links to a file outside the staging folder is
    /// copied: the outside file keeps its place and its permissions.
    #[test]
    fn linked_outputs_are_copied_and_their_targets_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("cache")).unwrap();
        let outside = dir.path().join("dataset");
        fs::create_dir_all(&outside).unwrap();
        fs::write(outside.join("a.txt"), b"user data a").unwrap();
        fs::write(outside.join("b.txt"), b"user data b").unwrap();
        let staging = dir.path().join("staging");
        fs::create_dir_all(&staging).unwrap();
        std::os::unix::fs::symlink(outside.join("a.txt"), staging.join("sym")).unwrap();
        fs::hard_link(outside.join("b.txt"), staging.join("hard")).unwrap();
        std::os::unix::fs::symlink(&outside, staging.join("folder")).unwrap();

        let sym = store
            .put_artifact(&staging.join("sym"), ArtifactType::File)
            .unwrap();
        let hard = store
            .put_artifact(&staging.join("hard"), ArtifactType::File)
            .unwrap();
        let folder = store
            .put_artifact(&staging.join("folder"), ArtifactType::Dir)
            .unwrap();
        for name in ["a.txt", "b.txt"] {
            let meta = fs::metadata(outside.join(name)).unwrap();
            assert!(
                !meta.permissions().readonly(),
                "`{name}` was made read-only"
            );
        }
        assert_eq!(fs::read(outside.join("a.txt")).unwrap(), b"user data a");
        let blob = store.blob_path(&sym.digest);
        let link = fs::symlink_metadata(&blob).unwrap();
        assert!(link.file_type().is_file(), "the blob is a copy, not a link");
        assert_eq!(link.nlink(), 1);
        assert_eq!(fs::read(&blob).unwrap(), b"user data a");
        assert_eq!(
            fs::read(store.blob_path(&hard.digest)).unwrap(),
            b"user data b"
        );
        // The folder's files were copied, not moved out of the dataset.
        assert_eq!(folder.files, Some(2));
        assert!(outside.join("b.txt").is_file());
        fs::write(outside.join("a.txt"), b"edited").unwrap();
        assert!(
            store.artifact_ok(&sym),
            "the blob does not follow the user's file"
        );
    }

    #[test]
    fn folders_are_stored_as_manifests() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("cache")).unwrap();
        let src = dir.path().join("out");
        fs::create_dir_all(src.join("sub")).unwrap();
        fs::write(src.join("a.txt"), b"a").unwrap();
        fs::write(src.join("sub/b.txt"), b"bb").unwrap();
        let artifact = store.put_artifact(&src, ArtifactType::Dir).unwrap();
        assert_eq!(artifact.total_size, Some(3));
        assert!(store.artifact_ok(&artifact));
        let path = store.materialize(&artifact).unwrap();
        assert_eq!(fs::read(path.join("sub/b.txt")).unwrap(), b"bb");
    }
}
