//! The stat cache: (path, size, mtime, inode) -> the digest verified for it, so
//! large inputs and intact blobs are not re-hashed on every run.

use std::collections::HashMap;
use std::fs::Metadata;
use std::os::unix::fs::MetadataExt;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::BlobDigest;

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Record {
    size: u64,
    mtime_ns: i128,
    inode: u64,
    digest: BlobDigest,
}

impl Record {
    fn of(meta: &Metadata, digest: &BlobDigest) -> Self {
        Self {
            size: meta.len(),
            mtime_ns: meta.mtime() as i128 * 1_000_000_000 + meta.mtime_nsec() as i128,
            inode: meta.ino(),
            digest: digest.clone(),
        }
    }

    fn matches(&self, meta: &Metadata) -> bool {
        let now = Record::of(meta, &self.digest);
        now == *self
    }
}

#[derive(Debug, Default)]
pub(super) struct StatCache {
    records: HashMap<String, Record>,
    dirty: bool,
}

impl StatCache {
    pub fn load(path: &Path) -> Self {
        let records = std::fs::read(path)
            .ok()
            .and_then(|bytes| serde_json::from_slice(&bytes).ok())
            .unwrap_or_default();
        Self {
            records,
            dirty: false,
        }
    }

    fn key(path: &Path) -> String {
        path.to_string_lossy().into_owned()
    }

    /// The recorded digest of a file whose stat still matches.
    pub fn lookup(&self, path: &Path, meta: &Metadata) -> Option<BlobDigest> {
        self.records
            .get(&Self::key(path))
            .filter(|r| r.matches(meta))
            .map(|r| r.digest.clone())
    }

    /// Whether `path` was verified to hold `digest` and has not changed since.
    pub fn verified(&self, path: &Path, meta: &Metadata, digest: &BlobDigest) -> bool {
        self.lookup(path, meta).as_ref() == Some(digest)
    }

    pub fn record(&mut self, path: &Path, meta: &Metadata, digest: &BlobDigest) {
        let record = Record::of(meta, digest);
        if self.records.get(&Self::key(path)) != Some(&record) {
            self.records.insert(Self::key(path), record);
            self.dirty = true;
        }
    }

    pub fn forget(&mut self, path: &Path) {
        if self.records.remove(&Self::key(path)).is_some() {
            self.dirty = true;
        }
    }

    /// Saves, merged over what is on disk (another process may have saved).
    /// The stat cache is only an accelerator: a failed save loses nothing.
    pub fn save(&mut self, path: &Path) {
        if !self.dirty {
            return;
        }
        let mut merged: HashMap<String, Record> = std::fs::read(path)
            .ok()
            .and_then(|bytes| serde_json::from_slice(&bytes).ok())
            .unwrap_or_default();
        merged.extend(self.records.iter().map(|(k, v)| (k.clone(), v.clone())));
        // Forget files that are gone, so the cache does not grow without bound.
        merged.retain(|k, _| Path::new(k).exists());
        if let Ok(bytes) = serde_json::to_vec(&merged)
            && super::write_atomic(path, &bytes).is_ok()
        {
            self.dirty = false;
        }
    }
}
