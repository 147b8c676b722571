//! The run ledger: one JSON line per item x stage event, appended as it
//! happens, under `runs/<workflow>/<run>.jsonl`. `status` and `report` read it;
//! shards on other hosts write their own files beside it.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::stage::{ErrorClass, Usage};

/// One line of the ledger.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LedgerEvent {
    /// Seconds since the Unix epoch.
    pub time: u64,
    pub item: String,
    pub stage: String,
    /// `started`, `ran`, `cached`, `failed` or `skipped`.
    pub event: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class: Option<ErrorClass>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_ms: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub usage: Option<Usage>,
}

/// An open ledger file.
pub struct Ledger {
    path: PathBuf,
    file: Mutex<Option<File>>,
}

impl Ledger {
    /// Opens a new ledger for a run of `workflow`.
    pub fn create(cache: &Path, workflow: &str, run_id: &str) -> Ledger {
        let dir = cache.join("runs").join(workflow);
        let _ = std::fs::create_dir_all(&dir);
        let path = dir.join(format!("{run_id}.jsonl"));
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .ok();
        Ledger {
            path,
            file: Mutex::new(file),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one event as one write, so concurrent appends never interleave.
    pub fn record(&self, event: &LedgerEvent) {
        let mut line = serde_json::to_vec(event).expect("events serialise");
        line.push(b'\n');
        let mut file = self.file.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(file) = file.as_mut() {
            let _ = file.write_all(&line);
        }
    }

    /// Every event of every run of `workflow`, oldest run first.
    pub fn read_all(cache: &Path, workflow: &str) -> Vec<(String, Vec<LedgerEvent>)> {
        let dir = cache.join("runs").join(workflow);
        let mut runs: Vec<(String, Vec<LedgerEvent>)> = std::fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|entry| {
                let name = entry.file_name().to_string_lossy().into_owned();
                let run = name.strip_suffix(".jsonl")?.to_string();
                let text = std::fs::read_to_string(entry.path()).ok()?;
                let events = text
                    .lines()
                    .filter_map(|line| serde_json::from_str(line).ok())
                    .collect();
                Some((run, events))
            })
            .collect();
        runs.sort_by(|a, b| a.0.cmp(&b.0));
        runs
    }
}

/// Seconds since the Unix epoch.
pub fn now_secs() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}
