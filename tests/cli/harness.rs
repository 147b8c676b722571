//! Shared pieces of the stress tests (kills, races, disk faults, fuzzing):
//! how hard to push, reading what a cache holds, and waiting on children with
//! a deadline instead of hanging.
//!
//! By default every stress test runs a reduced count so that the whole suite
//! stays within a few minutes on two cores; `TEXPRO_FULL_STRESS=1` runs the
//! full counts the hardening issue asks for (see `tests/README.md`).

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, ExitStatus};
use std::time::{Duration, Instant};

/// Whether `TEXPRO_FULL_STRESS=1` asks for the long runs.
pub fn full_stress() -> bool {
    std::env::var("TEXPRO_FULL_STRESS").is_ok_and(|v| v == "1")
}

/// `ci` normally, `full` under `TEXPRO_FULL_STRESS=1`.
pub fn scaled(ci: usize, full: usize) -> usize {
    if full_stress() { full } else { ci }
}

/// What one finished stage left in a cache: its outputs' bytes by name (a
/// folder output as one entry per file, `output/relative/path`).
pub type StageOutputs = BTreeMap<String, Vec<u8>>;

/// Every stage output of the latest run of `workflow` in the cache at `cache`,
/// by `(item, stage)`, read through the refs, the entries and the blobs
/// exactly as they are on disk. Two caches built from the same workflow
/// compare equal exactly when their results are byte-identical.
pub fn cached_outputs(cache: &Path, workflow: &str) -> BTreeMap<(String, String), StageOutputs> {
    let mut all = BTreeMap::new();
    let refs = cache.join("refs").join(workflow);
    let mut files: Vec<_> = std::fs::read_dir(&refs)
        .unwrap_or_else(|err| panic!("no refs in `{}`: {err}", refs.display()))
        .flatten()
        .map(|e| e.path())
        // `.run.json` holds the per-run stages; other dot files are the
        // temp files of writes a kill interrupted.
        .filter(|p| {
            let name = p.file_name().unwrap().to_string_lossy();
            name == ".run.json" || !name.starts_with('.')
        })
        .collect();
    files.sort();
    for file in files {
        let item = file.file_stem().unwrap().to_string_lossy().into_owned();
        let keys: BTreeMap<String, String> =
            serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
        for (stage, key) in keys {
            all.insert((item.clone(), stage), entry_outputs(cache, &key));
        }
    }
    all
}

/// The outputs of the entry of `key`, as bytes.
pub fn entry_outputs(cache: &Path, key: &str) -> StageOutputs {
    let entry = read_entry(cache, key);
    let mut out = BTreeMap::new();
    for (name, artifact) in entry["outputs"].as_object().unwrap() {
        let digest = artifact["digest"].as_str().unwrap();
        let bytes = blob(cache, digest);
        match artifact["type"].as_str().unwrap() {
            "dir" | "images" => {
                let manifest: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                for file in manifest["files"].as_array().unwrap() {
                    let path = file["path"].as_str().unwrap();
                    let digest = file["digest"].as_str().unwrap();
                    out.insert(format!("{name}/{path}"), blob(cache, digest));
                }
            }
            _ => {
                out.insert(name.clone(), bytes);
            }
        }
    }
    out
}

/// The entry of `key` as JSON.
pub fn read_entry(cache: &Path, key: &str) -> serde_json::Value {
    let path = cache
        .join("actions")
        .join(&key[..2])
        .join(format!("{key}.json"));
    let bytes =
        std::fs::read(&path).unwrap_or_else(|err| panic!("entry `{}`: {err}", path.display()));
    serde_json::from_slice(&bytes).unwrap()
}

/// The bytes of the blob `digest`.
pub fn blob(cache: &Path, digest: &str) -> Vec<u8> {
    let path = blob_path(cache, digest);
    std::fs::read(&path).unwrap_or_else(|err| panic!("blob `{}`: {err}", path.display()))
}

pub fn blob_path(cache: &Path, digest: &str) -> std::path::PathBuf {
    cache
        .join("cas/sha256")
        .join(&digest[..2])
        .join(&digest[2..])
}

/// Waits for a child, killing it and failing the test after `limit`: a
/// deadlock must show up as a failure, not as a CI job that never ends.
pub fn wait_or_fail(child: &mut Child, limit: Duration, what: &str) -> ExitStatus {
    let started = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what} did not finish within {limit:?}: a deadlock?");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Every file under `dir` whose bytes contain `needle`, as relative paths.
pub fn files_containing(dir: &Path, needle: &[u8]) -> Vec<String> {
    crate::support::tree(dir)
        .into_iter()
        .filter(|(_, bytes)| bytes.windows(needle.len()).any(|w| w == needle))
        .map(|(path, _)| path)
        .collect()
}

/// A process id that is certainly not running: a child that has exited.
pub fn dead_pid() -> u32 {
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let pid = child.id();
    child.wait().unwrap();
    pid
}

/// This machine's host name, as the cache's locks record it.
pub fn hostname() -> String {
    texpro_flow::cache::hostname()
}
