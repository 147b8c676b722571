//! `verify` (re-hash everything, name what is bad) and `gc` (drop what no entry
//! needs, then least-recently-used entries down to a size cap, never what the
//! latest run of a workflow needs).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs;
use std::path::PathBuf;
use std::time::{Duration, SystemTime};

use rayon::prelude::*;

use super::{ActionKey, BlobDigest, Entry, Store, hash_file};

/// Blobs younger than this are never collected: a running stage may have
/// stored its outputs and not yet written the entry that references them.
const GRACE: Duration = Duration::from_secs(3600);

/// What `verify` found.
#[derive(Debug, Default)]
pub struct VerifyReport {
    pub blobs: usize,
    pub entries: usize,
    /// Blobs whose content does not match their name.
    pub corrupt_blobs: Vec<PathBuf>,
    /// Entries that cannot be used: `(key, stage, item, reason)`.
    pub bad_entries: Vec<(String, String, String, String)>,
}

impl VerifyReport {
    pub fn is_clean(&self) -> bool {
        self.corrupt_blobs.is_empty() && self.bad_entries.is_empty()
    }
}

fn blob_files(store: &Store) -> Vec<(BlobDigest, PathBuf)> {
    let cas = store.root().join("cas/sha256");
    let mut out = Vec::new();
    for shard in fs::read_dir(&cas).into_iter().flatten().flatten() {
        let prefix = shard.file_name().to_string_lossy().into_owned();
        for file in fs::read_dir(shard.path()).into_iter().flatten().flatten() {
            let name = file.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') {
                continue; // a temp file being written
            }
            if let Some(digest) = BlobDigest::parse(&format!("{prefix}{name}")) {
                out.push((digest, file.path()));
            }
        }
    }
    out
}

fn entry_files(store: &Store) -> Vec<PathBuf> {
    let actions = store.root().join("actions");
    let mut out = Vec::new();
    for shard in fs::read_dir(&actions).into_iter().flatten().flatten() {
        for file in fs::read_dir(shard.path()).into_iter().flatten().flatten() {
            let name = file.file_name().to_string_lossy().into_owned();
            if name.ends_with(".json") && !name.starts_with('.') {
                out.push(file.path());
            }
        }
    }
    out
}

/// The blobs an entry needs (manifests expanded).
fn entry_blobs(store: &Store, entry: &Entry) -> Vec<(BlobDigest, u64)> {
    let mut out = Vec::new();
    for artifact in entry.outputs.values().chain(entry.logs.values()) {
        out.push((artifact.digest.clone(), artifact.size));
        if artifact.ty.is_dir()
            && let Some(manifest) = store.read_manifest(&artifact.digest)
        {
            out.extend(manifest.files.into_iter().map(|f| (f.digest, f.size)));
        }
    }
    out
}

impl Store {
    /// Re-hashes every blob and checks every entry. Corrupt blobs are reported,
    /// and forgotten by the stat cache so the next run re-hashes and replaces them.
    pub fn verify(&self) -> VerifyReport {
        let blobs = blob_files(self);
        let corrupt: Vec<PathBuf> = blobs
            .par_iter()
            .filter_map(|(digest, path)| match hash_file(path) {
                Ok((actual, _)) if actual == *digest => None,
                _ => Some(path.clone()),
            })
            .collect();
        {
            let mut stat = self.lock_stat();
            for path in &corrupt {
                stat.forget(path);
            }
        }
        self.save_stat();
        let corrupt_set: BTreeSet<&PathBuf> = corrupt.iter().collect();
        let entries = entry_files(self);
        let mut bad_entries = Vec::new();
        for path in &entries {
            let name = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let entry: Option<Entry> = fs::read(path)
                .ok()
                .and_then(|bytes| serde_json::from_slice(&bytes).ok());
            let Some(entry) = entry else {
                bad_entries.push((
                    name,
                    "?".into(),
                    "?".into(),
                    "the entry is not valid JSON".into(),
                ));
                continue;
            };
            let problem = entry.outputs.iter().find_map(|(output, artifact)| {
                let blob = self.blob_path(&artifact.digest);
                if !blob.exists() {
                    return Some(format!(
                        "output `{output}`: blob {} is missing",
                        artifact.digest.as_str()
                    ));
                }
                if corrupt_set.contains(&blob) {
                    return Some(format!(
                        "output `{output}`: blob {} is corrupt",
                        artifact.digest.as_str()
                    ));
                }
                if artifact.ty.is_dir() {
                    let manifest = self.read_manifest(&artifact.digest)?;
                    for file in manifest.files {
                        let blob = self.blob_path(&file.digest);
                        if !blob.exists() || corrupt_set.contains(&blob) {
                            return Some(format!(
                                "output `{output}`: file `{}` (blob {}) is missing or corrupt",
                                file.path,
                                file.digest.as_str()
                            ));
                        }
                    }
                }
                None
            });
            if let Some(reason) = problem {
                bad_entries.push((
                    entry.key.as_str().to_string(),
                    entry.stage,
                    entry.item,
                    reason,
                ));
            }
        }
        VerifyReport {
            blobs: blobs.len(),
            entries: entries.len(),
            corrupt_blobs: corrupt,
            bad_entries,
        }
    }

    /// Every key any workflow's latest run needs.
    pub fn protected_keys(&self) -> BTreeSet<ActionKey> {
        let mut keys = BTreeSet::new();
        let refs = self.root().join("refs");
        for workflow in fs::read_dir(&refs).into_iter().flatten().flatten() {
            for file in fs::read_dir(workflow.path())
                .into_iter()
                .flatten()
                .flatten()
            {
                let parsed: Option<BTreeMap<String, ActionKey>> = fs::read(file.path())
                    .ok()
                    .and_then(|bytes| serde_json::from_slice(&bytes).ok());
                keys.extend(parsed.into_iter().flat_map(|m| m.into_values()));
            }
        }
        keys
    }

    /// Collects garbage; with `max_size`, also evicts least-recently-used
    /// entries (never protected ones) until the blobs fit.
    pub fn gc(&self, max_size: Option<u64>) -> GcReport {
        let now = SystemTime::now();
        let protected = self.protected_keys();
        let mut report = GcReport::default();
        self.clean_staging(now, &mut report);
        self.clean_temp_files(now, &mut report);

        // Entries, with last use (mtime) and the blobs they need.
        struct Live {
            path: PathBuf,
            key: ActionKey,
            used: SystemTime,
            blobs: Vec<BlobDigest>,
        }
        let mut live = Vec::new();
        for path in entry_files(self) {
            let entry: Option<Entry> = fs::read(&path)
                .ok()
                .and_then(|bytes| serde_json::from_slice(&bytes).ok());
            let Some(entry) = entry else {
                continue;
            };
            let used = fs::metadata(&path)
                .and_then(|m| m.modified())
                .unwrap_or(SystemTime::UNIX_EPOCH);
            let blobs = entry_blobs(self, &entry)
                .into_iter()
                .map(|(d, _)| d)
                .collect();
            live.push(Live {
                path,
                key: entry.key,
                used,
                blobs,
            });
        }
        let mut refcount: HashMap<BlobDigest, usize> = HashMap::new();
        for entry in &live {
            for blob in &entry.blobs {
                *refcount.entry(blob.clone()).or_default() += 1;
            }
        }
        let mut sizes: HashMap<BlobDigest, (PathBuf, u64, SystemTime)> = HashMap::new();
        for (digest, path) in blob_files(self) {
            let meta = fs::metadata(&path).ok();
            let size = meta.as_ref().map_or(0, |m| m.len());
            let modified = meta
                .and_then(|m| m.modified().ok())
                .unwrap_or(SystemTime::UNIX_EPOCH);
            sizes.insert(digest, (path, size, modified));
        }
        let young = |modified: SystemTime| now.duration_since(modified).unwrap_or_default() < GRACE;
        let mut total: u64 = sizes.values().map(|(_, s, _)| s).sum();
        let remove_blob = |digest: &BlobDigest, total: &mut u64, report: &mut GcReport| {
            if let Some((path, size, modified)) = sizes.get(digest)
                && !young(*modified)
                && fs::remove_file(path).is_ok()
            {
                *total -= size;
                report.blobs_removed += 1;
                report.bytes_freed += size;
            }
        };
        // Unreferenced blobs first.
        let unreferenced: Vec<BlobDigest> = sizes
            .keys()
            .filter(|d| !refcount.contains_key(*d))
            .cloned()
            .collect();
        for digest in &unreferenced {
            remove_blob(digest, &mut total, &mut report);
        }
        // Then least recently used entries, down to the cap.
        if let Some(cap) = max_size {
            live.sort_by_key(|e| e.used);
            for entry in &live {
                if total <= cap {
                    break;
                }
                if protected.contains(&entry.key) {
                    continue;
                }
                if fs::remove_file(&entry.path).is_err() {
                    continue;
                }
                report.entries_removed += 1;
                for blob in &entry.blobs {
                    if let Some(count) = refcount.get_mut(blob) {
                        *count -= 1;
                        if *count == 0 {
                            remove_blob(blob, &mut total, &mut report);
                        }
                    }
                }
            }
            if total > cap {
                report.over_cap_by = total - cap;
            }
        }
        // Materialised folders whose manifest is gone.
        for dir in fs::read_dir(self.root().join("dirs"))
            .into_iter()
            .flatten()
            .flatten()
        {
            let name = dir.file_name().to_string_lossy().into_owned();
            if let Some(digest) = BlobDigest::parse(&name)
                && !self.blob_path(&digest).exists()
            {
                let _ = fs::remove_dir_all(dir.path());
            }
        }
        report.bytes_kept = total;
        self.save_stat();
        report
    }

    /// Removes the temp files (`.tmp-*`) of atomic writes that a killed
    /// process never renamed into place: a half-written blob can be large,
    /// and nothing else ever names it. Only files older than [`GRACE`] go, so
    /// a write in progress is never touched.
    fn clean_temp_files(&self, now: SystemTime, report: &mut GcReport) {
        let mut dirs = Vec::new();
        for top in ["cas/sha256", "actions", "refs"] {
            for shard in fs::read_dir(self.root().join(top))
                .into_iter()
                .flatten()
                .flatten()
            {
                if shard.file_type().is_ok_and(|t| t.is_dir()) {
                    dirs.push(shard.path());
                }
            }
        }
        for dir in dirs {
            for file in fs::read_dir(&dir).into_iter().flatten().flatten() {
                let name = file.file_name().to_string_lossy().into_owned();
                let old = file
                    .metadata()
                    .and_then(|m| m.modified())
                    .is_ok_and(|m| now.duration_since(m).unwrap_or_default() > GRACE);
                if name.starts_with(".tmp-") && old && fs::remove_file(file.path()).is_ok() {
                    report.temp_files_removed += 1;
                }
            }
        }
        // A lock is refreshed every few seconds while held, so one untouched
        // for the grace period belongs to a dead process; so do the temp
        // files locks are made from, and unfinished materialised folders.
        let aged = |entry: &fs::DirEntry| {
            entry
                .metadata()
                .and_then(|m| m.modified())
                .is_ok_and(|m| now.duration_since(m).unwrap_or_default() > GRACE)
        };
        for file in fs::read_dir(self.root().join("locks"))
            .into_iter()
            .flatten()
            .flatten()
        {
            let name = file.file_name().to_string_lossy().into_owned();
            let leftover =
                name.ends_with(".lock") || (name.starts_with('.') && name.ends_with(".new"));
            if leftover && aged(&file) && fs::remove_file(file.path()).is_ok() {
                report.temp_files_removed += 1;
            }
        }
        for dir in fs::read_dir(self.root().join("dirs"))
            .into_iter()
            .flatten()
            .flatten()
        {
            let name = dir.file_name().to_string_lossy().into_owned();
            let unfinished = name.starts_with(".tmp-") || name.starts_with(".stale-");
            if unfinished && aged(&dir) && fs::remove_dir_all(dir.path()).is_ok() {
                report.temp_files_removed += 1;
            }
        }
    }

    fn clean_staging(&self, now: SystemTime, report: &mut GcReport) {
        for dir in fs::read_dir(self.root().join("tmp"))
            .into_iter()
            .flatten()
            .flatten()
        {
            let old = dir
                .metadata()
                .and_then(|m| m.modified())
                .map(|m| now.duration_since(m).unwrap_or_default() > Duration::from_secs(24 * 3600))
                .unwrap_or(false);
            if old && fs::remove_dir_all(dir.path()).is_ok() {
                report.staging_removed += 1;
            }
        }
    }
}

/// What `gc` did.
#[derive(Debug, Default)]
pub struct GcReport {
    pub entries_removed: usize,
    pub blobs_removed: usize,
    pub bytes_freed: u64,
    pub bytes_kept: u64,
    pub staging_removed: usize,
    /// Temp files of interrupted writes (see `clean_temp_files`).
    pub temp_files_removed: usize,
    /// How far over the cap the store still is (protected entries are kept).
    pub over_cap_by: u64,
}

/// Parses a size such as `20G`, `512M`, `1.5GiB` or `1000` (bytes). Units are
/// binary: `K` = 1024.
pub fn parse_size(text: &str) -> Result<u64, String> {
    let text = text.trim();
    let split = text
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(text.len());
    let (number, unit) = text.split_at(split);
    let number: f64 = number
        .parse()
        .map_err(|_| format!("`{text}` is not a size; expected e.g. `20G`, `512M` or `1000`"))?;
    let unit = unit.trim().to_ascii_uppercase();
    let unit = unit.trim_end_matches('B').trim_end_matches('I');
    let scale: u64 = match unit {
        "" => 1,
        "K" => 1 << 10,
        "M" => 1 << 20,
        "G" => 1 << 30,
        "T" => 1 << 40,
        _ => {
            return Err(format!(
                "`{text}` has an unknown unit; expected K, M, G or T"
            ));
        }
    };
    Ok((number * scale as f64) as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What killed writers leave behind goes once it is older than the grace
    /// period; the same names, fresh, are kept (a writer may be at work).
    #[test]
    fn gc_removes_what_killed_writers_left_behind() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let kept = store.put_bytes(b"a blob").unwrap();
        let plant = |relative: &str, age: Duration, folder: bool| {
            let path = dir.path().join(relative);
            fs::create_dir_all(path.parent().unwrap()).unwrap();
            if folder {
                fs::create_dir_all(&path).unwrap();
            } else {
                fs::write(&path, b"partial").unwrap();
            }
            let when = SystemTime::now() - age;
            fs::File::options()
                .read(true)
                .open(&path)
                .unwrap()
                .set_modified(when)
                .unwrap();
            path
        };
        let old = GRACE + Duration::from_secs(60);
        let leftovers = [
            plant("cas/sha256/ab/.tmp-half", old, false),
            plant("actions/cd/.tmp-entry", old, false),
            plant("refs/wf/.tmp-refs", old, false),
            plant("locks/0123.lock", old, false),
            plant("locks/.0123.lock.host.7.99.new", old, false),
            plant("dirs/.tmp-folder", old, true),
        ];
        let fresh = [
            plant("cas/sha256/ab/.tmp-writing", Duration::ZERO, false),
            plant("locks/4567.lock", Duration::ZERO, false),
        ];
        let report = store.gc(None);
        assert_eq!(report.temp_files_removed, leftovers.len());
        for path in &leftovers {
            assert!(!path.exists(), "`{}` was kept", path.display());
        }
        for path in &fresh {
            assert!(path.exists(), "`{}` was removed", path.display());
        }
        assert_eq!(store.blob_state(&kept, 6), crate::cache::BlobState::Ok);
    }

    #[test]
    fn sizes_parse() {
        assert_eq!(parse_size("20G").unwrap(), 20 << 30);
        assert_eq!(parse_size("512MiB").unwrap(), 512 << 20);
        assert_eq!(parse_size("1.5k").unwrap(), 1536);
        assert_eq!(parse_size("1000").unwrap(), 1000);
        assert!(parse_size("12X").is_err());
        assert!(parse_size("big").is_err());
    }
}
