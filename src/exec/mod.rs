//! The scheduler: items x stages in DAG order, in parallel, with failure
//! isolation and progress.
//!
//! A [`Session`] is a validated workflow opened against its store and dataset.
//! `run` computes per-run stages once, then every item in parallel (rayon, one
//! item per task, its stages in topological order). For each stage it builds the
//! [`KeyDescription`] from the stage's kind, version, params, input digests,
//! declared item fields, external files and service identity; a usable entry is
//! a hit; otherwise the stage runs under the key's lock in a staging folder and
//! its outputs are stored, then the entry is written last. A failure fails its
//! item's dependants (skipped) and nothing else.

pub mod plan;
pub mod process;
mod progress;

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use crate::cache::{
    ActionKey, Artifact, BlobDigest, Entry, Failure, InputKey, KeyDescription, Ledger, LedgerEvent,
    Store, now_secs,
};
use crate::dataset::{self, Item};
use crate::stage::{ErrorClass, Scope, ServiceHandle, StageContext, StageError};
use crate::workflow::{StageSpec, Workflow};
pub use progress::ProgressMode;

/// Set by the Ctrl-C handler: no new stage starts, running ones are told.
pub fn cancel_flag() -> &'static AtomicBool {
    static CANCEL: AtomicBool = AtomicBool::new(false);
    &CANCEL
}

/// Options of `run` (and of `plan`, which shares item selection).
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Worker threads (default: the number of cores).
    pub jobs: Option<usize>,
    /// Only these item ids.
    pub items: Vec<String>,
    /// At most this many items.
    pub limit: Option<usize>,
    /// Run this stage and what it needs, nothing after it.
    pub until: Option<String>,
    /// `(index, count)`: only items whose id hashes to `index` modulo `count`.
    pub shard: Option<(usize, usize)>,
    /// Stop starting new stages after the first failure.
    pub fail_fast: bool,
    pub progress: ProgressMode,
}

/// Counts of item x stage executions, and the failures.
#[derive(Debug, Default, Clone, Serialize)]
pub struct RunSummary {
    pub items: usize,
    pub ran: usize,
    pub cached: usize,
    pub failed: usize,
    pub skipped: usize,
    pub failures: Vec<Failure>,
    pub duration_s: f64,
    pub ledger: String,
}

/// How one stage of one item ended.
#[derive(Debug, Clone)]
pub enum Outcome {
    Done {
        entry: Arc<Entry>,
        cached: bool,
    },
    Failed(StageError),
    /// An upstream stage failed or was skipped.
    Skipped(String),
    /// Not asked for (`--until`).
    Inactive,
}

/// An error that stops a whole command (not one item).
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("{0}")]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error("cache: {0}")]
    Store(#[from] crate::cache::StoreError),
    #[error("{0}")]
    Usage(String),
}

/// A workflow opened against its store and dataset.
pub struct Session<'w> {
    pub workflow: &'w Workflow,
    pub store: Store,
    pub items: Vec<Item>,
    /// Dataset records that could not be used.
    pub problems: Vec<dataset::Problem>,
    pub services: BTreeMap<String, ServiceHandle>,
    /// Which stages are asked for (`--until`).
    pub active: Vec<bool>,
    /// The material library's digest, read once, when a stage that reads
    /// the library is first keyed (an error names the unreadable folder).
    library: OnceLock<Result<BlobDigest, String>>,
}

impl<'w> Session<'w> {
    /// Opens the store and reads the dataset, applying item selection.
    pub fn open(workflow: &'w Workflow, options: &RunOptions) -> Result<Self, SessionError> {
        let store = Store::open(&workflow.cache_dir)?;
        let needs_items = workflow.stages.iter().any(|s| s.scope == Scope::Item);
        let (mut items, problems) = if needs_items {
            let loaded = dataset::load(&workflow.dataset, &workflow.cache_dir)?;
            (loaded.items, loaded.problems)
        } else {
            (Vec::new(), Vec::new())
        };
        if !options.items.is_empty() {
            let missing: Vec<&String> = options
                .items
                .iter()
                .filter(|id| !items.iter().any(|i| &i.id == *id))
                .collect();
            if !missing.is_empty() {
                let names: Vec<String> = missing.iter().map(|m| format!("`{m}`")).collect();
                return Err(SessionError::Usage(format!(
                    "`--items`: no item {} in the dataset",
                    names.join(", ")
                )));
            }
            items.retain(|i| options.items.contains(&i.id));
        }
        if let Some((index, count)) = options.shard {
            items.retain(|i| shard_of(&i.id, count) == index);
        }
        if let Some(limit) = options.limit {
            items.truncate(limit);
        }
        let active = match &options.until {
            Some(name) => match workflow.stage(name) {
                Some((index, _)) => workflow.needed_by(index),
                None => {
                    return Err(SessionError::Usage(format!(
                        "`--until {name}`: the workflow has no stage `{name}`"
                    )));
                }
            },
            None => vec![true; workflow.stages.len()],
        };
        let services = workflow
            .services
            .iter()
            .map(|(name, spec)| {
                (
                    name.clone(),
                    ServiceHandle::new(name.clone(), spec.config.clone())
                        .with_parsed(spec.parsed.clone()),
                )
            })
            .collect();
        Ok(Session {
            workflow,
            store,
            items,
            problems,
            services,
            active,
            library: OnceLock::new(),
        })
    }

    /// The key description of a stage for an item, given its inputs.
    pub fn describe(
        &self,
        stage: &StageSpec,
        item: Option<&Item>,
        inputs: &BTreeMap<String, Artifact>,
    ) -> Result<KeyDescription, StageError> {
        let mut item_fields = BTreeMap::new();
        let mut files = BTreeMap::new();
        if let Some(item) = item {
            for field in stage.kind.item_fields(&*stage.params) {
                let value = item
                    .fields
                    .get(&field)
                    .cloned()
                    .unwrap_or(serde_json::Value::Null);
                item_fields.insert(field, value);
            }
            for relative in stage.kind.external_files(&*stage.params, item)? {
                let shown = relative.to_string_lossy().replace('\\', "/");
                let path = item.resolve(&shown)?;
                let digest = self
                    .store
                    .digest_external(&path)
                    .map_err(|err| StageError::input(format!("item `{}`: {err}", item.id)))?;
                files.insert(shown, digest);
            }
        }
        let service_spec = stage
            .service
            .as_ref()
            .and_then(|name| self.workflow.services.get(name));
        let library = if stage
            .kind
            .reads_library(&*stage.params, service_spec.map(|spec| &spec.parsed))
        {
            let digest = self.library.get_or_init(|| {
                crate::material::library::Library::digest(&self.workflow.material_dirs)
                    .map_err(|err| err.to_string())
            });
            Some(digest.clone().map_err(|err| {
                StageError::input(format!(
                    "stage `{}`: the material library: {err}",
                    stage.name
                ))
            })?)
        } else {
            None
        };
        let service = service_spec.map(|spec| spec.identity());
        Ok(KeyDescription {
            format: KeyDescription::FORMAT,
            kind: stage.kind.kind().to_string(),
            version: stage.kind.version(),
            params: stage.params.canonical(),
            inputs: inputs
                .iter()
                .map(|(name, a)| {
                    (
                        name.clone(),
                        InputKey {
                            ty: a.ty,
                            digest: a.digest.clone(),
                        },
                    )
                })
                .collect(),
            item: item_fields,
            files,
            service,
            seed: self.workflow.seed,
            library,
        })
    }

    /// The input artefacts of a stage from its upstream outcomes, or why not.
    pub fn gather_inputs(
        &self,
        stage: &StageSpec,
        outcomes: &[Outcome],
    ) -> Result<BTreeMap<String, Artifact>, Outcome> {
        let mut inputs = BTreeMap::new();
        for (name, from) in &stage.inputs {
            match &outcomes[from.stage_index] {
                Outcome::Done { entry, .. } => match entry.outputs.get(&from.output) {
                    Some(artifact) => {
                        inputs.insert(name.clone(), artifact.clone());
                    }
                    None => {
                        return Err(Outcome::Failed(StageError::internal(format!(
                            "stage `{}` has no output `{}` in its entry",
                            from.stage, from.output
                        ))));
                    }
                },
                Outcome::Failed(_) | Outcome::Skipped(_) => {
                    return Err(Outcome::Skipped(from.stage.clone()));
                }
                Outcome::Inactive => return Err(Outcome::Inactive),
            }
        }
        Ok(inputs)
    }
}

/// Which of `count` shards an id belongs to.
pub fn shard_of(id: &str, count: usize) -> usize {
    (crate::util::derive_seed(&[b"shard", id.as_bytes()]) % count.max(1) as u64) as usize
}

/// Runs a workflow.
pub fn run(workflow: &Workflow, options: &RunOptions) -> Result<RunSummary, SessionError> {
    let started = Instant::now();
    let session = Session::open(workflow, options)?;
    let run_id = format!(
        "{}-{}-{}",
        now_secs(),
        sanitize(session.store.host()),
        std::process::id()
    );
    let ledger = Ledger::create(&workflow.cache_dir, &workflow.name, &run_id);
    let progress = progress::Progress::new(options.progress, session.items.len());
    let runner = Runner {
        session: &session,
        ledger: &ledger,
        progress: &progress,
        failures: Mutex::new(Vec::new()),
        fail_fast: options.fail_fast,
        stop: AtomicBool::new(false),
    };
    for problem in &session.problems {
        runner.fail(
            "dataset",
            &problem.item,
            &StageError::input(problem.message.clone()),
        );
    }

    // Per-run stages, once.
    let stages = &workflow.stages;
    let mut shared: Vec<Outcome> = vec![Outcome::Inactive; stages.len()];
    for (index, stage) in stages.iter().enumerate() {
        if stage.scope == Scope::Run && session.active[index] {
            shared[index] = runner.run_stage(index, None, &shared);
        }
    }
    let mut run_refs = BTreeMap::new();
    for (index, outcome) in shared.iter().enumerate() {
        if let Outcome::Done { entry, .. } = outcome {
            run_refs.insert(stages[index].name.clone(), entry.key.clone());
        }
    }
    if !run_refs.is_empty() {
        let _ = session.store.write_refs(&workflow.name, ".run", &run_refs);
    }

    // Items, in parallel.
    let has_item_stages = stages
        .iter()
        .enumerate()
        .any(|(i, s)| s.scope == Scope::Item && session.active[i]);
    if has_item_stages {
        let threads = options
            .jobs
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .thread_name(|i| format!("item-{i}"))
            .build()
            .map_err(|err| SessionError::Usage(format!("cannot start {threads} threads: {err}")))?;
        pool.install(|| {
            session.items.par_iter().for_each(|item| {
                if runner.stopped() {
                    return;
                }
                progress.item_started(&item.id);
                let mut outcomes = shared.clone();
                let mut refs = BTreeMap::new();
                for (index, stage) in stages.iter().enumerate() {
                    if stage.scope == Scope::Run || !session.active[index] {
                        continue;
                    }
                    if runner.stopped() {
                        break;
                    }
                    outcomes[index] = runner.run_stage(index, Some(item), &outcomes);
                    if let Outcome::Done { entry, .. } = &outcomes[index] {
                        refs.insert(stage.name.clone(), entry.key.clone());
                    }
                }
                if !refs.is_empty() {
                    let mut all = session.store.read_refs(&workflow.name, &item.id);
                    all.extend(refs);
                    let _ = session.store.write_refs(&workflow.name, &item.id, &all);
                }
                progress.item_finished(&item.id);
            });
        });
    }
    session.store.save_stat();
    progress.finish();
    let counts = progress.counts();
    let failures = runner
        .failures
        .into_inner()
        .unwrap_or_else(|p| p.into_inner());
    Ok(RunSummary {
        items: session.items.len(),
        ran: counts.ran,
        cached: counts.cached,
        failed: failures.len(),
        skipped: counts.skipped,
        failures,
        duration_s: started.elapsed().as_secs_f64(),
        ledger: ledger.path().display().to_string(),
    })
}

fn sanitize(text: &str) -> String {
    text.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

struct Runner<'a> {
    session: &'a Session<'a>,
    ledger: &'a Ledger,
    progress: &'a progress::Progress,
    failures: Mutex<Vec<Failure>>,
    fail_fast: bool,
    stop: AtomicBool,
}

impl Runner<'_> {
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed) || cancel_flag().load(Ordering::Relaxed)
    }

    fn event(&self, item: &str, stage: &str, event: &str) -> LedgerEvent {
        LedgerEvent {
            time: now_secs(),
            item: item.to_string(),
            stage: stage.to_string(),
            event: event.to_string(),
            key: None,
            class: None,
            error: None,
            duration_ms: None,
            usage: None,
        }
    }

    fn fail(&self, stage: &str, item: &str, err: &StageError) {
        let mut event = self.event(item, stage, "failed");
        event.class = Some(err.class);
        event.error = Some(err.message.clone());
        self.ledger.record(&event);
        self.progress.failed(item, stage, &err.message);
        self.failures
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(Failure {
                item: item.to_string(),
                stage: stage.to_string(),
                class: err.class,
                error: err.message.clone(),
            });
        if self.fail_fast {
            self.stop.store(true, Ordering::Relaxed);
        }
    }

    fn run_stage(&self, index: usize, item: Option<&Item>, outcomes: &[Outcome]) -> Outcome {
        let session = self.session;
        let stage = &session.workflow.stages[index];
        let item_id = item.map_or("-", |i| i.id.as_str());
        let inputs = match session.gather_inputs(stage, outcomes) {
            Ok(inputs) => inputs,
            Err(Outcome::Skipped(upstream)) => {
                let mut event = self.event(item_id, &stage.name, "skipped");
                event.error = Some(format!("upstream stage `{upstream}` did not finish"));
                self.ledger.record(&event);
                self.progress.skipped();
                return Outcome::Skipped(stage.name.clone());
            }
            Err(Outcome::Failed(err)) => {
                self.fail(&stage.name, item_id, &err);
                return Outcome::Failed(err);
            }
            Err(other) => return other,
        };
        match self.execute(stage, item, &inputs) {
            Ok((entry, cached)) => {
                let mut event =
                    self.event(item_id, &stage.name, if cached { "cached" } else { "ran" });
                event.key = Some(entry.key.as_str().to_string());
                if !cached {
                    event.duration_ms = Some(entry.duration_ms);
                    if !entry.usage.is_empty() {
                        event.usage = Some(entry.usage.clone());
                    }
                }
                self.ledger.record(&event);
                if let Some(item) = item
                    && let Err(err) = self.publish(stage, item, &entry)
                {
                    self.fail(&stage.name, item_id, &err);
                    return Outcome::Failed(err);
                }
                self.progress.done(&stage.name, cached);
                Outcome::Done {
                    entry: Arc::new(entry),
                    cached,
                }
            }
            Err(err) => {
                self.fail(&stage.name, item_id, &err);
                Outcome::Failed(err)
            }
        }
    }

    /// A hit, or the stage run under its key's lock.
    fn execute(
        &self,
        stage: &StageSpec,
        item: Option<&Item>,
        inputs: &BTreeMap<String, Artifact>,
    ) -> Result<(Entry, bool), StageError> {
        let session = self.session;
        let store = &session.store;
        let description = session.describe(stage, item, inputs)?;
        let key = description.key();
        if let Some(entry) = store.lookup(&key) {
            return Ok((entry, true));
        }
        let cancel = cancel_flag();
        let _lock = store.lock(&key, cancel).map_err(|err| {
            if cancel.load(Ordering::Relaxed) {
                StageError::new(ErrorClass::Cancelled, "interrupted")
            } else {
                StageError::io(err.to_string())
            }
        })?;
        // Another thread or process may have finished it while we waited.
        if let Some(entry) = store.lookup(&key) {
            return Ok((entry, true));
        }
        if cancel.load(Ordering::Relaxed) {
            return Err(StageError::new(ErrorClass::Cancelled, "interrupted"));
        }
        let item_id = item.map_or("-", |i| i.id.as_str());
        let mut started_event = self.event(item_id, &stage.name, "started");
        started_event.key = Some(key.as_str().to_string());
        self.ledger.record(&started_event);
        self.progress.stage_started(&stage.name);
        let result = self.compute(stage, item, inputs, key, description);
        self.progress.stage_stopped(&stage.name);
        result.map(|entry| (entry, false))
    }

    fn compute(
        &self,
        stage: &StageSpec,
        item: Option<&Item>,
        inputs: &BTreeMap<String, Artifact>,
        key: ActionKey,
        description: KeyDescription,
    ) -> Result<Entry, StageError> {
        let session = self.session;
        let store = &session.store;
        let io = |err: crate::cache::StoreError| StageError::io(err.to_string());
        let mut input_paths = BTreeMap::new();
        for (name, artifact) in inputs {
            input_paths.insert(name.clone(), store.materialize(artifact).map_err(io)?);
        }
        let staging = store.staging().map_err(io)?;
        let outputs: BTreeMap<String, crate::stage::ArtifactType> = stage
            .outputs
            .iter()
            .map(|p| (p.name.clone(), p.ty))
            .collect();
        let service = stage
            .service
            .as_ref()
            .and_then(|name| session.services.get(name));
        let mut ctx = StageContext::new(
            &stage.name,
            item,
            session.workflow.seed,
            service,
            &session.workflow.material_dirs,
            cancel_flag(),
            input_paths,
            outputs.clone(),
            staging.path().to_path_buf(),
        );
        let started = Instant::now();
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
            stage.kind.run(&*stage.params, &mut ctx)
        }))
        .unwrap_or_else(|panic| {
            let message = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Err(StageError::internal(format!("stage panicked: {message}")))
        });
        let duration_ms = started.elapsed().as_millis() as u64;
        let store_logs = |ctx: &StageContext<'_>| -> BTreeMap<String, Artifact> {
            let mut logs = BTreeMap::new();
            for (name, path) in &ctx.logs {
                if path.is_file()
                    && let Ok(artifact) = store.put_artifact(path, crate::stage::ArtifactType::File)
                {
                    logs.insert(name.clone(), artifact);
                }
            }
            logs
        };
        result?;
        let mut stored = BTreeMap::new();
        for (name, ty) in &outputs {
            let path = staging.path().join(name);
            let present = if ty.is_dir() {
                path.is_dir()
            } else {
                path.is_file()
            };
            if !present {
                let what = if ty.is_dir() { "folder" } else { "file" };
                let class = if stage.kind.kind() == "command" {
                    ErrorClass::Command
                } else {
                    ErrorClass::Internal
                };
                return Err(StageError::new(
                    class,
                    format!(
                        "stage `{}` of item `{}` did not write output `{name}` (a {what} at `{{output.{name}}}`)",
                        stage.name,
                        item.map_or("-", |i| i.id.as_str()),
                    ),
                ));
            }
            stored.insert(name.clone(), store.put_artifact(&path, *ty).map_err(io)?);
        }
        let logs = store_logs(&ctx);
        let entry = Entry {
            key,
            description: serde_json::to_value(&description).unwrap_or_default(),
            outputs: stored,
            logs,
            duration_ms,
            finished_at: now_secs(),
            usage: ctx.usage.clone(),
            notes: ctx.notes.clone(),
            host: store.host().to_string(),
            stage: stage.name.clone(),
            item: item.map_or("-", |i| i.id.as_str()).to_string(),
        };
        store.write_entry(&entry).map_err(io)?;
        Ok(entry)
    }

    /// Copies published outputs to `out/<item>/`, unless they are there already.
    fn publish(&self, stage: &StageSpec, item: &Item, entry: &Entry) -> Result<(), StageError> {
        let names = stage.kind.publish(&*stage.params);
        if names.is_empty() {
            return Ok(());
        }
        let store = &self.session.store;
        let dest = self.session.workflow.out_dir.join(&item.id);
        let marker = dest.join(format!(".texpro-{}.json", stage.name));
        let stamp = entry.key.as_str().as_bytes();
        if std::fs::read(&marker).is_ok_and(|m| m == stamp) {
            return Ok(());
        }
        let io = |err: std::io::Error, path: &Path| {
            StageError::io(format!("cannot publish to `{}`: {err}", path.display()))
        };
        std::fs::create_dir_all(&dest).map_err(|e| io(e, &dest))?;
        for name in names {
            let Some(artifact) = entry.outputs.get(&name) else {
                continue;
            };
            let source = store
                .materialize(artifact)
                .map_err(|err| StageError::io(err.to_string()))?;
            if artifact.ty.is_dir() {
                copy_tree(&source, &dest).map_err(|e| io(e, &dest))?;
            } else {
                let target = dest.join(&name);
                let bytes = std::fs::read(&source).map_err(|e| io(e, &source))?;
                crate::cache::write_atomic(&target, &bytes)
                    .map_err(|err| StageError::io(err.to_string()))?;
            }
        }
        crate::cache::write_atomic(&marker, stamp).map_err(|err| StageError::io(err.to_string()))
    }
}

fn copy_tree(source: &Path, dest: &Path) -> std::io::Result<()> {
    for entry in std::fs::read_dir(source)? {
        let entry = entry?;
        let name = entry.file_name();
        if name == ".complete" {
            continue;
        }
        let target: PathBuf = dest.join(&name);
        if entry.file_type()?.is_dir() {
            std::fs::create_dir_all(&target)?;
            copy_tree(&entry.path(), &target)?;
        } else {
            let bytes = std::fs::read(entry.path())?;
            crate::cache::write_atomic(&target, &bytes).map_err(|e| e.source)?;
        }
    }
    Ok(())
}
