//! Dry runs: what is cached and what would run and why (`plan`), one key
//! explained field by field (`explain`), a stage's outputs in the store
//! (`show`), and progress from the ledgers (`status`).

use std::collections::BTreeMap;
use std::sync::Arc;

use rayon::prelude::*;
use serde::Serialize;

use super::{Outcome, Session};
use crate::cache::{ActionKey, Entry, KeyDescription, Ledger};
use crate::dataset::Item;
use crate::stage::{Scope, StageError};

/// One stage of one item in a dry run.
#[derive(Debug, Clone, Serialize)]
pub struct Step {
    pub item: String,
    pub stage: String,
    /// `cached`, `run` or `error`.
    pub state: String,
    pub reason: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    #[serde(skip)]
    pub description: Option<KeyDescription>,
    #[serde(skip)]
    pub entry: Option<Arc<Entry>>,
}

impl Session<'_> {
    /// The dry run of one item (or of the per-run stages, with `None`).
    pub fn plan_item(&self, item: Option<&Item>, shared: &[Outcome]) -> (Vec<Step>, Vec<Outcome>) {
        let workflow = self.workflow;
        let scope = if item.is_some() {
            Scope::Item
        } else {
            Scope::Run
        };
        let item_id = item.map_or("-", |i| i.id.as_str()).to_string();
        let mut refs = None;
        let mut outcomes = shared.to_vec();
        let mut steps = Vec::new();
        for (index, stage) in workflow.stages.iter().enumerate() {
            if stage.scope != scope || !self.active[index] {
                continue;
            }
            let mut step = Step {
                item: item_id.clone(),
                stage: stage.name.clone(),
                state: "run".into(),
                reason: String::new(),
                key: None,
                description: None,
                entry: None,
            };
            match self.gather_inputs(stage, &outcomes) {
                Err(Outcome::Skipped(upstream)) => {
                    step.reason = format!("after `{upstream}`");
                    outcomes[index] = Outcome::Skipped(upstream);
                }
                Err(Outcome::Failed(err)) => {
                    step.state = "error".into();
                    step.reason = err.message.clone();
                    outcomes[index] = Outcome::Failed(err);
                }
                Err(_) => outcomes[index] = Outcome::Inactive,
                Ok(inputs) => match self.describe(stage, item, &inputs) {
                    Err(err) => {
                        step.state = "error".into();
                        step.reason = err.message.clone();
                        outcomes[index] = Outcome::Failed(err);
                    }
                    Ok(description) => {
                        let key = description.key();
                        step.key = Some(key.as_str().to_string());
                        match self.store.lookup(&key) {
                            Some(entry) => {
                                let entry = Arc::new(entry);
                                step.state = "cached".into();
                                step.entry = Some(entry.clone());
                                outcomes[index] = Outcome::Done {
                                    entry,
                                    cached: true,
                                };
                            }
                            None => {
                                let refs = refs.get_or_insert_with(|| {
                                    self.store.read_refs(
                                        &workflow.name,
                                        item.map_or(".run", |i| i.id.as_str()),
                                    )
                                });
                                step.reason = self.why(&description, refs.get(&stage.name), &key);
                                // Downstream keys are unknown until this runs.
                                outcomes[index] = Outcome::Skipped(stage.name.clone());
                            }
                        }
                        step.description = Some(description);
                    }
                },
            }
            steps.push(step);
        }
        (steps, outcomes)
    }

    fn why(&self, now: &KeyDescription, previous: Option<&ActionKey>, key: &ActionKey) -> String {
        let Some(previous) = previous else {
            return "never run".into();
        };
        if previous == key {
            return "its entry or a blob is missing or corrupt".into();
        }
        match self.store.read_entry(previous) {
            Some(entry) => {
                let changes = diff_descriptions(&entry.description, now);
                if changes.is_empty() {
                    "key format changed".into()
                } else {
                    changes.join(", ")
                }
            }
            None => "the previous entry is gone (collected by gc)".into(),
        }
    }

    /// Dry-runs every selected item.
    pub fn plan(&self) -> Vec<Step> {
        let empty = vec![Outcome::Inactive; self.workflow.stages.len()];
        let (mut steps, shared) = self.plan_item(None, &empty);
        let per_item: Vec<Vec<Step>> = self
            .items
            .par_iter()
            .map(|item| self.plan_item(Some(item), &shared).0)
            .collect();
        steps.extend(per_item.into_iter().flatten());
        steps
    }

    /// The dry-run step of one stage of one item.
    pub fn step(&self, item_id: &str, stage: &str) -> Result<Step, StageError> {
        let (_, spec) = self
            .workflow
            .stage(stage)
            .ok_or_else(|| StageError::input(format!("the workflow has no stage `{stage}`")))?;
        let empty = vec![Outcome::Inactive; self.workflow.stages.len()];
        let (run_steps, shared) = self.plan_item(None, &empty);
        if spec.scope == Scope::Run {
            return run_steps
                .into_iter()
                .find(|s| s.stage == stage)
                .ok_or_else(|| StageError::input(format!("stage `{stage}` is not active")));
        }
        let item = self
            .items
            .iter()
            .find(|i| i.id == item_id)
            .ok_or_else(|| StageError::input(format!("the dataset has no item `{item_id}`")))?;
        self.plan_item(Some(item), &shared)
            .0
            .into_iter()
            .find(|s| s.stage == stage)
            .ok_or_else(|| StageError::input(format!("stage `{stage}` is not active")))
    }
}

/// Field-by-field differences between two key descriptions, as
/// `params.threshold: 500 -> 400`.
pub fn diff_descriptions(before: &serde_json::Value, after: &KeyDescription) -> Vec<String> {
    let after = serde_json::to_value(after).unwrap_or_default();
    let mut out = Vec::new();
    diff_values("", before, &after, &mut out);
    out
}

fn diff_values(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for key in keys {
                let child = if path.is_empty() {
                    key.clone()
                } else {
                    format!("{path}.{key}")
                };
                match (x.get(key), y.get(key)) {
                    (Some(p), Some(q)) => diff_values(&child, p, q, out),
                    (Some(p), None) => out.push(format!("{child}: {} -> (none)", short(p))),
                    (None, Some(q)) => out.push(format!("{child}: (none) -> {}", short(q))),
                    (None, None) => {}
                }
            }
        }
        _ if a != b => out.push(format!("{path}: {} -> {}", short(a), short(b))),
        _ => {}
    }
}

fn short(value: &serde_json::Value) -> String {
    let text = value.to_string();
    if text.len() > 80 {
        format!("{}...", &text[..77])
    } else {
        text
    }
}

/// Per-stage progress of a workflow from all its ledgers.
#[derive(Debug, Default, Serialize)]
pub struct Status {
    pub runs: usize,
    pub stages: BTreeMap<String, StageStatus>,
    pub usage: crate::stage::Usage,
    pub failures: Vec<crate::cache::Failure>,
}

#[derive(Debug, Default, Clone, Serialize)]
pub struct StageStatus {
    pub done: usize,
    pub running: usize,
    pub failed: usize,
    pub skipped: usize,
}

/// Reads every ledger of the workflow: the latest event of each item x stage wins.
pub fn status(cache: &std::path::Path, workflow: &str) -> Status {
    let runs = Ledger::read_all(cache, workflow);
    let mut latest: BTreeMap<(String, String), crate::cache::LedgerEvent> = BTreeMap::new();
    let mut status = Status {
        runs: runs.len(),
        ..Default::default()
    };
    for (_, events) in &runs {
        for event in events {
            if let Some(usage) = &event.usage {
                status.usage.add(usage);
            }
            let slot = (event.item.clone(), event.stage.clone());
            let replace = latest.get(&slot).is_none_or(|old| old.time <= event.time);
            if replace {
                latest.insert(slot, event.clone());
            }
        }
    }
    for ((item, stage), event) in latest {
        let entry = status.stages.entry(stage.clone()).or_default();
        match event.event.as_str() {
            "ran" | "cached" => entry.done += 1,
            "started" => entry.running += 1,
            "skipped" => entry.skipped += 1,
            "failed" => {
                entry.failed += 1;
                status.failures.push(crate::cache::Failure {
                    item,
                    stage,
                    class: event.class.unwrap_or(crate::stage::ErrorClass::Internal),
                    error: event.error.unwrap_or_default(),
                });
            }
            _ => {}
        }
    }
    status
}
