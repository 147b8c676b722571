//! What a running stage sees: its item, its input paths, where to write its
//! outputs, its service, a cancel flag, and places to record usage and notes.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex};

use serde::{Deserialize, Serialize};

use super::{ArtifactType, StageError};

/// One dataset item: a stable id and its fields (`mesh`, `object`, `prompt`, ...).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Item {
    pub id: String,
    /// Every field of the item, `id` included.
    pub fields: serde_json::Map<String, serde_json::Value>,
    /// Relative paths in fields are resolved against this folder.
    pub root: PathBuf,
    /// Whether absolute paths and paths leaving `root` are allowed.
    #[serde(default)]
    pub allow_outside_root: bool,
}

impl Item {
    /// A field as text, if it is a string.
    pub fn str_field(&self, name: &str) -> Option<&str> {
        self.fields.get(name).and_then(|v| v.as_str())
    }

    /// The value of a field as it is substituted into text: strings as they
    /// are, other values as JSON.
    pub fn field_text(&self, name: &str) -> Option<String> {
        self.fields.get(name).map(|v| match v {
            serde_json::Value::String(s) => s.clone(),
            other => other.to_string(),
        })
    }

    /// Resolves a path written in the dataset (relative to its root), refusing
    /// paths that leave the root unless the dataset allows it.
    pub fn resolve(&self, relative: &str) -> Result<PathBuf, StageError> {
        let path = Path::new(relative);
        if relative.is_empty() {
            return Err(StageError::input(format!(
                "item `{}` has an empty path",
                self.id
            )));
        }
        if !self.allow_outside_root {
            if path.is_absolute() {
                return Err(StageError::input(format!(
                    "item `{}`: path `{relative}` is absolute; paths must be relative to the dataset root `{}` (set `allow_outside_root = true` in `[dataset]` to allow)",
                    self.id,
                    self.root.display()
                )));
            }
            if path.components().any(|c| matches!(c, Component::ParentDir)) {
                return Err(StageError::input(format!(
                    "item `{}`: path `{relative}` leaves the dataset root with `..`",
                    self.id
                )));
            }
        }
        Ok(self.root.join(path))
    }

    /// Resolves the path held by field `name`.
    pub fn path_field(&self, name: &str) -> Result<PathBuf, StageError> {
        let value = self.str_field(name).ok_or_else(|| {
            StageError::input(format!(
                "item `{}` has no `{name}` field (a path relative to the dataset)",
                self.id
            ))
        })?;
        self.resolve(value)
    }
}

/// Token and cost accounting of paid service calls.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Usage {
    pub calls: u64,
    pub prompt_tokens: u64,
    pub completion_tokens: u64,
    pub cost_usd: f64,
}

impl Usage {
    pub fn add(&mut self, other: &Usage) {
        self.calls += other.calls;
        self.prompt_tokens += other.prompt_tokens;
        self.completion_tokens += other.completion_tokens;
        self.cost_usd += other.cost_usd;
    }

    pub fn is_empty(&self) -> bool {
        self.calls == 0 && self.prompt_tokens == 0 && self.completion_tokens == 0
    }
}

/// A declared service as a stage reaches it: its name, its table from the
/// workflow, and the concurrency limit shared by every item of the run.
#[derive(Debug)]
pub struct ServiceHandle {
    pub name: String,
    /// The `[services.NAME]` table after env expansion and `--service`.
    pub config: serde_json::Value,
    /// The table parsed by the service layer, when the workflow parsed it.
    pub parsed: Option<crate::services::ServiceConfig>,
    limit: usize,
    in_use: Mutex<usize>,
    freed: Condvar,
}

/// Held while a call to a service is in flight.
pub struct ServicePermit<'a> {
    handle: &'a ServiceHandle,
}

impl Drop for ServicePermit<'_> {
    fn drop(&mut self) {
        let mut in_use = self
            .handle
            .in_use
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        *in_use -= 1;
        self.handle.freed.notify_one();
    }
}

impl ServiceHandle {
    pub fn new(name: impl Into<String>, config: serde_json::Value) -> Self {
        let limit = config
            .get("max_concurrency")
            .and_then(|v| v.as_u64())
            .filter(|&n| n > 0)
            .unwrap_or(4) as usize;
        Self {
            name: name.into(),
            config,
            parsed: None,
            limit,
            in_use: Mutex::new(0),
            freed: Condvar::new(),
        }
    }

    /// Attaches the parsed table; its `max_concurrency` (with the protocol's
    /// default) becomes the limit.
    pub fn with_parsed(mut self, parsed: crate::services::ServiceConfig) -> Self {
        self.limit = parsed.transport.max_concurrency.max(1);
        self.parsed = Some(parsed);
        self
    }

    /// The `protocol` of the service table.
    pub fn protocol(&self) -> &str {
        self.config
            .get("protocol")
            .and_then(|v| v.as_str())
            .unwrap_or("")
    }

    /// The `max_concurrency` of the service (default 4).
    pub fn limit(&self) -> usize {
        self.limit
    }

    /// Waits for a free slot under the service's `max_concurrency`.
    pub fn acquire(&self) -> ServicePermit<'_> {
        let mut in_use = self
            .in_use
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        while *in_use >= self.limit {
            in_use = self
                .freed
                .wait(in_use)
                .unwrap_or_else(|poisoned| poisoned.into_inner());
        }
        *in_use += 1;
        ServicePermit { handle: self }
    }
}

/// Everything a stage's `run` may use.
pub struct StageContext<'a> {
    /// The stage's name in the workflow.
    pub stage: &'a str,
    /// The item, for per-item stages; `None` for per-run stages.
    pub item: Option<&'a Item>,
    /// The workflow's seed (it is part of the key).
    pub seed: u64,
    /// The service named by the stage, if any.
    pub service: Option<&'a ServiceHandle>,
    /// Extra folders of procedural materials from the workflow and CLI.
    pub material_dirs: &'a [PathBuf],
    /// Set when the run is interrupted: long stages should check it.
    pub cancel: &'a AtomicBool,
    /// Paid-call accounting, stored with the entry.
    pub usage: Usage,
    /// Free-form facts stored with the entry (e.g. `"backend": "synthetic"`).
    pub notes: serde_json::Map<String, serde_json::Value>,
    /// Log files (e.g. a program's stdout) stored with the entry, by name.
    pub logs: BTreeMap<String, PathBuf>,
    inputs: BTreeMap<String, PathBuf>,
    outputs: BTreeMap<String, ArtifactType>,
    staging: PathBuf,
}

impl<'a> StageContext<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        stage: &'a str,
        item: Option<&'a Item>,
        seed: u64,
        service: Option<&'a ServiceHandle>,
        material_dirs: &'a [PathBuf],
        cancel: &'a AtomicBool,
        inputs: BTreeMap<String, PathBuf>,
        outputs: BTreeMap<String, ArtifactType>,
        staging: PathBuf,
    ) -> Self {
        Self {
            stage,
            item,
            seed,
            service,
            material_dirs,
            cancel,
            usage: Usage::default(),
            notes: serde_json::Map::new(),
            logs: BTreeMap::new(),
            inputs,
            outputs,
            staging,
        }
    }

    /// The item of a per-item stage.
    pub fn item(&self) -> Result<&'a Item, StageError> {
        self.item.ok_or_else(|| {
            StageError::internal(format!(
                "stage `{}` runs per run and has no item",
                self.stage
            ))
        })
    }

    /// The id of the item, or `-` for per-run stages (for messages).
    pub fn item_id(&self) -> &str {
        self.item.map_or("-", |item| item.id.as_str())
    }

    /// The read-only path of input `name` (a file, or a folder for folder types).
    pub fn input(&self, name: &str) -> Result<&Path, StageError> {
        self.inputs.get(name).map(PathBuf::as_path).ok_or_else(|| {
            StageError::internal(format!(
                "stage `{}` asked for input `{name}`, which is not wired",
                self.stage
            ))
        })
    }

    /// The path of input `name` if it is wired.
    pub fn input_opt(&self, name: &str) -> Option<&Path> {
        self.inputs.get(name).map(PathBuf::as_path)
    }

    /// All wired inputs by name.
    pub fn inputs(&self) -> &BTreeMap<String, PathBuf> {
        &self.inputs
    }

    /// Where to write output `name`. For folder types the folder exists already.
    pub fn output(&self, name: &str) -> Result<PathBuf, StageError> {
        let ty = self.outputs.get(name).ok_or_else(|| {
            StageError::internal(format!(
                "stage `{}` wrote undeclared output `{name}`",
                self.stage
            ))
        })?;
        let path = self.staging.join(name);
        if ty.is_dir() {
            std::fs::create_dir_all(&path).map_err(|err| {
                StageError::io(format!("cannot create `{}`: {err}", path.display()))
            })?;
        }
        Ok(path)
    }

    /// A scratch folder inside the staging area, removed with it.
    pub fn scratch(&self) -> Result<PathBuf, StageError> {
        let path = self.staging.join(".scratch");
        std::fs::create_dir_all(&path)
            .map_err(|err| StageError::io(format!("cannot create `{}`: {err}", path.display())))?;
        Ok(path)
    }

    /// Fails with a `cancelled` error if the run was interrupted.
    pub fn check_cancelled(&self) -> Result<(), StageError> {
        if self.cancel.load(Ordering::Relaxed) {
            Err(StageError::new(super::ErrorClass::Cancelled, "interrupted"))
        } else {
            Ok(())
        }
    }

    /// Records a fact with the entry.
    pub fn note(&mut self, key: &str, value: impl Into<serde_json::Value>) {
        self.notes.insert(key.to_string(), value.into());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn item() -> Item {
        Item {
            id: "a".into(),
            fields: serde_json::Map::new(),
            root: PathBuf::from("/data"),
            allow_outside_root: false,
        }
    }

    #[test]
    fn paths_stay_inside_the_root() {
        assert_eq!(
            item().resolve("m/x.obj").unwrap(),
            PathBuf::from("/data/m/x.obj")
        );
        assert!(
            item()
                .resolve("../x.obj")
                .unwrap_err()
                .message
                .contains("`..`")
        );
        assert!(
            item()
                .resolve("/etc/passwd")
                .unwrap_err()
                .message
                .contains("absolute")
        );
        let mut open = item();
        open.allow_outside_root = true;
        assert!(open.resolve("/etc/x").is_ok());
    }

    #[test]
    fn service_permits_bound_concurrency() {
        use std::sync::Arc;
        use std::sync::atomic::AtomicUsize;
        let handle = Arc::new(ServiceHandle::new(
            "s",
            serde_json::json!({"protocol": "mock", "max_concurrency": 2}),
        ));
        let live = Arc::new(AtomicUsize::new(0));
        let peak = Arc::new(AtomicUsize::new(0));
        let threads: Vec<_> = (0..6)
            .map(|_| {
                let (handle, live, peak) = (handle.clone(), live.clone(), peak.clone());
                std::thread::spawn(move || {
                    let _permit = handle.acquire();
                    let now = live.fetch_add(1, Ordering::SeqCst) + 1;
                    peak.fetch_max(now, Ordering::SeqCst);
                    std::thread::sleep(std::time::Duration::from_millis(20));
                    live.fetch_sub(1, Ordering::SeqCst);
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        assert_eq!(peak.load(Ordering::SeqCst), 2);
    }
}
