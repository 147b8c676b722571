//! Workflow files: the TOML schema, and its validation into an immutable DAG.
//!
//! Loading is parse, then validate. [`source`] turns each file into a located
//! tree, follows `extends` (the child's tables merged over the parent's, key by
//! key) and applies `--set`/`--service` overrides. `validate` checks the merged
//! tree against the schema and the stage registry and produces a [`Workflow`]:
//! stages in topological order with resolved params, inputs and services. Every
//! problem is reported, each with its file, line and column.

pub mod source;
mod validate;

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use crate::stage::{AnyParams, ArtifactType, ErasedStage, Port, Scope};
pub use source::Origin;
use source::{Node, Value};

/// Overrides from the command line.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// `--set a.b.c=value`, in order, after `services`. Setting a stage's
    /// `kind` or a service's `protocol` to a new value replaces its table.
    pub set: Vec<String>,
    /// `--service NAME=PROTOCOL`: replaces the service's table by `{ protocol = PROTOCOL }`
    /// (applied before `set`).
    pub services: Vec<String>,
}

/// A validated workflow: immutable, with stages in topological order.
#[derive(Debug)]
pub struct Workflow {
    /// The file that was loaded.
    pub path: PathBuf,
    pub name: String,
    pub cache_dir: PathBuf,
    pub out_dir: PathBuf,
    pub seed: u64,
    /// Extra procedural-material folders (`[workflow] materials`).
    pub material_dirs: Vec<PathBuf>,
    /// The `[dataset]` table, with relative paths resolved.
    pub dataset: serde_json::Value,
    pub services: BTreeMap<String, ServiceSpec>,
    /// Stages in topological order.
    pub stages: Vec<StageSpec>,
}

/// A `[services.NAME]` table.
#[derive(Debug, Clone)]
pub struct ServiceSpec {
    pub name: String,
    pub config: serde_json::Value,
    /// The table parsed and checked by the service layer.
    pub parsed: crate::services::ServiceConfig,
}

/// A validated stage.
pub struct StageSpec {
    pub name: String,
    pub kind: &'static dyn ErasedStage,
    pub params: Box<dyn AnyParams>,
    /// Input name -> the output feeding it.
    pub inputs: BTreeMap<String, InputRef>,
    pub outputs: Vec<Port>,
    pub service: Option<String>,
    pub scope: Scope,
    /// Indices (into `Workflow::stages`) of the stages this one reads from.
    pub deps: Vec<usize>,
}

impl fmt::Debug for StageSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StageSpec")
            .field("name", &self.name)
            .field("kind", &self.kind.kind())
            .field("params", &self.params.canonical())
            .field("inputs", &self.inputs)
            .field("service", &self.service)
            .finish()
    }
}

/// Where an input comes from.
#[derive(Debug, Clone)]
pub struct InputRef {
    pub stage: String,
    pub stage_index: usize,
    pub output: String,
    pub ty: ArtifactType,
}

impl Workflow {
    /// Loads, merges and validates a workflow file.
    pub fn load(path: &Path, overrides: &Overrides) -> Result<Workflow, WorkflowErrors> {
        Self::load_with_env(path, overrides, &|name| std::env::var(name).ok())
    }

    /// [`Workflow::load`] with an explicit environment (for tests).
    pub fn load_with_env(
        path: &Path,
        overrides: &Overrides,
        env: &dyn Fn(&str) -> Option<String>,
    ) -> Result<Workflow, WorkflowErrors> {
        let mut tree = load_tree(path, env, &mut Vec::new())?;
        apply_overrides(&mut tree, overrides)?;
        validate::validate(path, tree)
    }

    /// The stage named `name`.
    pub fn stage(&self, name: &str) -> Option<(usize, &StageSpec)> {
        self.stages
            .iter()
            .enumerate()
            .find(|(_, stage)| stage.name == name)
    }

    /// The stages `target` needs (itself included), as a mask over `stages`.
    pub fn needed_by(&self, target: usize) -> Vec<bool> {
        let mut needed = vec![false; self.stages.len()];
        let mut stack = vec![target];
        while let Some(index) = stack.pop() {
            if !needed[index] {
                needed[index] = true;
                stack.extend(&self.stages[index].deps);
            }
        }
        needed
    }

    /// The stage graph in Graphviz DOT.
    pub fn to_dot(&self) -> String {
        let mut out = format!("digraph \"{}\" {{\n  rankdir=LR;\n", escape_dot(&self.name));
        for stage in &self.stages {
            let shape = match stage.scope {
                Scope::Item => "box",
                Scope::Run => "box3d",
            };
            out.push_str(&format!(
                "  \"{}\" [shape={shape}, label=\"{}\\n{}\"];\n",
                escape_dot(&stage.name),
                escape_dot(&stage.name),
                escape_dot(stage.kind.kind())
            ));
        }
        for stage in &self.stages {
            for (input, from) in &stage.inputs {
                out.push_str(&format!(
                    "  \"{}\" -> \"{}\" [label=\"{} -> {}\"];\n",
                    escape_dot(&from.stage),
                    escape_dot(&stage.name),
                    escape_dot(&from.output),
                    escape_dot(input)
                ));
            }
        }
        out.push_str("}\n");
        out
    }
}

fn escape_dot(text: &str) -> String {
    text.replace('\\', "\\\\").replace('"', "\\\"")
}

/// One problem with a workflow, located.
#[derive(Debug, Clone)]
pub struct WorkflowError {
    pub message: String,
    pub stage: Option<String>,
    pub origin: Option<Origin>,
}

impl WorkflowError {
    pub fn new(message: impl Into<String>, origin: Option<Origin>) -> Self {
        Self {
            message: message.into(),
            stage: None,
            origin,
        }
    }

    pub fn in_stage(mut self, stage: &str) -> Self {
        self.stage = Some(stage.to_string());
        self
    }
}

impl fmt::Display for WorkflowError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.stage {
            Some(stage) => write!(f, "stage `{stage}`: {}", self.message)?,
            None => write!(f, "{}", self.message)?,
        }
        if let Some(origin) = &self.origin {
            write!(f, "\n{}", origin.snippet())?;
        }
        Ok(())
    }
}

/// Every problem found with a workflow.
#[derive(Debug, Clone)]
pub struct WorkflowErrors(pub Vec<WorkflowError>);

impl fmt::Display for WorkflowErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, err) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "invalid workflow: {err}")?;
        }
        Ok(())
    }
}

impl std::error::Error for WorkflowErrors {}

impl From<WorkflowError> for WorkflowErrors {
    fn from(err: WorkflowError) -> Self {
        WorkflowErrors(vec![err])
    }
}

/// The largest workflow file read, so a mistaken path to a huge file fails fast.
const MAX_WORKFLOW_BYTES: u64 = 4 << 20;

fn load_tree(
    path: &Path,
    env: &dyn Fn(&str) -> Option<String>,
    chain: &mut Vec<PathBuf>,
) -> Result<Node, WorkflowError> {
    let canonical = path.canonicalize().map_err(|err| {
        WorkflowError::new(
            format!("cannot read workflow `{}`: {err}", path.display()),
            None,
        )
    })?;
    if chain.contains(&canonical) {
        let names: Vec<String> = chain
            .iter()
            .chain(std::iter::once(&canonical))
            .map(|p| format!("`{}`", p.display()))
            .collect();
        return Err(WorkflowError::new(
            format!("`extends` forms a cycle: {}", names.join(" -> ")),
            None,
        ));
    }
    let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    if size > MAX_WORKFLOW_BYTES {
        return Err(WorkflowError::new(
            format!(
                "workflow `{}` is {size} bytes; a workflow file is at most {MAX_WORKFLOW_BYTES} bytes",
                path.display()
            ),
            None,
        ));
    }
    let bytes = std::fs::read(path).map_err(|err| {
        WorkflowError::new(
            format!("cannot read workflow `{}`: {err}", path.display()),
            None,
        )
    })?;
    let text = String::from_utf8(bytes).map_err(|_| {
        WorkflowError::new(
            format!("workflow `{}` is not UTF-8 text", path.display()),
            None,
        )
    })?;
    let mut tree = source::parse_file(path, text, env)
        .map_err(|err| WorkflowError::new(err.message, Some(err.origin)))?;
    if !matches!(tree.value, Value::Table(_)) {
        return Err(WorkflowError::new(
            "a workflow is a TOML table",
            Some(tree.origin),
        ));
    }
    let Some(extends) = tree.remove("extends") else {
        return Ok(tree);
    };
    let Some(parent) = extends.as_str() else {
        return Err(WorkflowError::new(
            format!(
                "`extends` is {}; expected the path of a parent workflow, relative to this file",
                extends.type_name()
            ),
            Some(extends.origin),
        ));
    };
    let parent_path = extends.origin.base_dir().join(parent);
    chain.push(canonical);
    let mut base = load_tree(&parent_path, env, chain).map_err(|mut err| {
        if err.origin.is_none() {
            err.origin = Some(extends.origin.clone());
        }
        err
    })?;
    chain.pop();
    drop_switched(&mut base, &tree);
    base.merge(tree);
    Ok(base)
}

/// The key that says what a table of each section is: a stage's `kind`, a
/// service's `protocol`.
const SWITCH_KEYS: &[(&str, &str)] = &[("stage", "kind"), ("services", "protocol")];

/// Drops each table of `base` that `over` gives another `kind` (a stage) or
/// `protocol` (a service), so that merging `over` replaces it whole: the old
/// kind's `service`, `inputs` and `params`, or the old protocol's fields,
/// mean nothing to the new one. A table that keeps its kind or protocol (or
/// does not name one) merges key by key as usual.
fn drop_switched(base: &mut Node, over: &Node) {
    for (section, key) in SWITCH_KEYS {
        let (Some(base_section), Some(over_section)) = (base.get_mut(section), over.get(section))
        else {
            continue;
        };
        for (name, table) in over_section.entries() {
            let Some(new) = table.get(key).and_then(Node::as_str) else {
                continue;
            };
            let old = base_section
                .get(name)
                .and_then(|t| t.get(key))
                .and_then(Node::as_str);
            if old.is_some_and(|old| old != new) {
                base_section.remove(name);
            }
        }
    }
}

/// `value` at the dotted path `keys`, as a tree of one-entry tables.
fn nest(keys: &[&str], value: Node) -> Node {
    keys.iter().rev().fold(value, |inner, key| {
        let origin = inner.origin.clone();
        Node::new(Value::Table(vec![((*key).to_string(), inner)]), origin)
    })
}

/// Applies `--service` (each replaces its service's table), then `--set` in
/// order, so `--set services.NAME.FIELD=...` lands on the replaced table.
fn apply_overrides(tree: &mut Node, overrides: &Overrides) -> Result<(), WorkflowErrors> {
    let mut errors = Vec::new();
    for arg in &overrides.services {
        let Some((name, protocol)) = arg.split_once('=') else {
            errors.push(WorkflowError::new(
                format!("`--service {arg}`: expected `NAME=PROTOCOL`, e.g. `agent=mock`"),
                None,
            ));
            continue;
        };
        let origin = Origin::Arg(format!("--service {arg}"));
        let table = Node::new(
            Value::Table(vec![(
                "protocol".to_string(),
                Node::new(Value::Str(protocol.to_string()), origin.clone()),
            )]),
            origin.clone(),
        );
        if tree.get("services").is_none() {
            let _ = tree.set_path(
                &["services"],
                Node::new(Value::Table(Vec::new()), origin.clone()),
            );
        }
        if let Some(services) = tree.get_mut("services") {
            let _ = services.remove(name);
            if let Value::Table(entries) = &mut services.value {
                entries.push((name.to_string(), table));
            }
        }
    }
    for arg in &overrides.set {
        let Some((path, value)) = arg.split_once('=') else {
            errors.push(WorkflowError::new(
                format!("`--set {arg}`: expected `KEY.PATH=VALUE`, e.g. `stage.views.params.threshold=400`"),
                None,
            ));
            continue;
        };
        let keys: Vec<&str> = path.split('.').collect();
        if keys.iter().any(|k| k.is_empty()) {
            errors.push(WorkflowError::new(
                format!("`--set {arg}`: `{path}` has an empty key"),
                None,
            ));
            continue;
        }
        let node = source::parse_arg_value(&format!("--set {arg}"), value);
        drop_switched(tree, &nest(&keys, node.clone()));
        if let Err(message) = tree.set_path(&keys, node) {
            errors.push(WorkflowError::new(
                format!("`--set {arg}`: {message}"),
                None,
            ));
        }
    }
    if errors.is_empty() {
        Ok(())
    } else {
        Err(WorkflowErrors(errors))
    }
}

impl ServiceSpec {
    /// What goes into cache keys: the protocol and every result-changing
    /// setting (model, sampler, ...), never a secret or an endpoint address;
    /// see [`crate::services::ServiceConfig::identity`].
    pub fn identity(&self) -> serde_json::Value {
        self.parsed.identity()
    }
}

#[cfg(test)]
mod tests;
