//! From a merged, located tree to a validated [`Workflow`]: the schema, the
//! stage registry, references between stages, types, services and cycles.
//! Every problem is collected, so one run of `plan` shows them all.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use petgraph::algo::{tarjan_scc, toposort};
use petgraph::graph::DiGraph;
use serde::Deserialize;

use super::source::{Node, Origin};
use super::{InputRef, ServiceSpec, StageSpec, Workflow, WorkflowError, WorkflowErrors};
use crate::stage::{Scope, Wiring};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTop {
    #[serde(default)]
    workflow: RawHeader,
    #[serde(default)]
    dataset: Option<serde_json::Value>,
    #[serde(default)]
    services: BTreeMap<String, serde_json::Value>,
    /// Read from the located tree instead, to keep each stage's origin.
    #[serde(default, rename = "stage")]
    _stage: serde_json::Map<String, serde_json::Value>,
}

/// `[workflow]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHeader {
    /// Defaults to the file's stem.
    name: Option<String>,
    /// The cache folder, relative to the file that sets it (default `cache` beside the workflow).
    cache: Option<String>,
    /// The export folder, relative to the file that sets it (default `out` beside the workflow).
    out: Option<String>,
    #[serde(default)]
    seed: u64,
    /// Extra procedural-material folders.
    #[serde(default)]
    materials: Vec<String>,
}

/// `[stage.NAME]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStage {
    kind: String,
    #[serde(default)]
    inputs: BTreeMap<String, String>,
    #[serde(default = "empty_table")]
    params: serde_json::Value,
    #[serde(default)]
    service: Option<String>,
}

fn empty_table() -> serde_json::Value {
    serde_json::Value::Object(serde_json::Map::new())
}

struct Parsed {
    name: String,
    raw: RawStage,
    node: Node,
}

/// The protocols each service role accepts.
pub(crate) const PROTOCOLS: &[(&str, &[&str])] = &[
    ("diffusion", &["a1111", "comfyui", "synthetic"]),
    ("matcher", &["http", "command", "graphcut", "synthetic"]),
    ("agent", &["openai-chat", "mock"]),
];

/// Keys of `[dataset]` that hold paths, resolved against the file that sets them.
const DATASET_PATH_KEYS: &[&str] = &[
    "path",
    "root",
    "annotations",
    "labels",
    "catalog",
    "metadata",
];

/// Locates a serde error inside `node`.
fn locate(node: &Node, err: &serde_path_to_error::Error<serde_json::Error>) -> Origin {
    let found = node.find(err.path());
    let message = err.inner().to_string();
    if let Some(field) = message
        .strip_prefix("unknown field `")
        .and_then(|rest| rest.split('`').next())
        && let Some(child) = found.get(field)
    {
        return child.origin.clone();
    }
    found.origin.clone()
}

/// The entry of `node` named by the first backquoted name in `message` that is
/// one of its keys (or a dotted path of keys), so that an error about a field
/// points at the line that set it, in whichever file of an `extends` chain
/// (or `--set`) that was, rather than at the table the field was merged into.
fn named_field<'a>(node: &'a Node, message: &str) -> Option<&'a Node> {
    message
        .split('`')
        .skip(1)
        .step_by(2)
        .find_map(|name| name.split('.').try_fold(node, |n, key| n.get(key)))
}

fn describe(err: &serde_path_to_error::Error<serde_json::Error>, section: &str) -> String {
    let path = err.path().to_string();
    let inner = err.inner().to_string();
    let inner = inner
        .split(" at line ")
        .next()
        .unwrap_or(&inner)
        .to_string();
    if path == "." || path.is_empty() {
        format!("{section}: {inner}")
    } else {
        format!("{section}: `{path}`: {inner}")
    }
}

fn is_identifier(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

/// The closest of `candidates` to `name`, if it is close enough to suggest.
fn suggest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> String {
    let best = candidates
        .into_iter()
        .map(|c| (crate::util::edit_distance(name, c), c))
        .min();
    match best {
        Some((d, c)) if d <= 2.max(name.len() / 3) => format!("; did you mean `{c}`?"),
        _ => String::new(),
    }
}

pub(super) fn validate(path: &Path, tree: Node) -> Result<Workflow, WorkflowErrors> {
    let mut errors = Vec::new();
    let top: RawTop = match serde_path_to_error::deserialize(tree.to_json()) {
        Ok(top) => top,
        Err(err) => {
            let origin = locate(&tree, &err);
            let message = describe(&err, "workflow");
            let message = if message.contains("unknown field") {
                format!(
                    "{message} (sections are `[workflow]`, `[dataset]`, `[services.NAME]`, `[stage.NAME]`)"
                )
            } else {
                message
            };
            return Err(WorkflowError::new(message, Some(origin)).into());
        }
    };
    let header_node = tree.get("workflow");
    let resolve = |key: &str, value: &str| -> PathBuf {
        let base = header_node
            .and_then(|h| h.get(key))
            .map_or_else(|| default_base(path), |n| n.origin.base_dir());
        crate::util::absolute(&base.join(value))
    };
    let name = top.workflow.name.clone().unwrap_or_else(|| {
        path.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "workflow".into())
    });
    if !is_identifier(&name) {
        errors.push(WorkflowError::new(
            format!("workflow name `{name}` must be letters, digits, `_` or `-`, at most 64 of them (it names files in the cache)"),
            header_node.and_then(|h| h.get("name")).map(|n| n.origin.clone()),
        ));
    }
    let cache_dir = resolve("cache", top.workflow.cache.as_deref().unwrap_or("cache"));
    let out_dir = resolve("out", top.workflow.out.as_deref().unwrap_or("out"));
    let material_dirs = top
        .workflow
        .materials
        .iter()
        .map(|dir| resolve("materials", dir))
        .collect();

    // [dataset]
    let dataset = match (top.dataset, tree.get("dataset")) {
        (Some(serde_json::Value::Object(mut table)), Some(node)) => {
            for key in DATASET_PATH_KEYS {
                if let (Some(serde_json::Value::String(value)), Some(origin)) =
                    (table.get(*key), node.get(key).map(|n| n.origin.clone()))
                    && !value.is_empty()
                {
                    let resolved = crate::util::absolute(&origin.base_dir().join(value));
                    table.insert(
                        (*key).to_string(),
                        serde_json::Value::String(resolved.to_string_lossy().into_owned()),
                    );
                }
            }
            serde_json::Value::Object(table)
        }
        (Some(_), node) => {
            errors.push(WorkflowError::new(
                "`[dataset]` must be a table with at least `kind`",
                node.map(|n| n.origin.clone()),
            ));
            serde_json::Value::Null
        }
        (None, _) => serde_json::Value::Null,
    };

    // [services.NAME]
    let services_node = tree.get("services");
    let mut services = BTreeMap::new();
    for (service_name, config) in top.services {
        let node = services_node.and_then(|s| s.get(&service_name));
        let origin = node.map(|n| n.origin.clone());
        let protocol = config.get("protocol").and_then(|p| p.as_str());
        if !config.is_object() {
            errors.push(WorkflowError::new(
                format!("service `{service_name}` must be a table with at least `protocol`"),
                origin,
            ));
            continue;
        }
        if protocol.is_none() {
            errors.push(WorkflowError::new(
                format!("service `{service_name}` has no `protocol`; expected e.g. `protocol = \"openai-chat\"`"),
                origin,
            ));
            continue;
        }
        // Templates named by the table are relative to the file that sets it.
        let base_dir = origin
            .as_ref()
            .map_or_else(|| PathBuf::from("."), |o| o.base_dir());
        let parsed =
            match crate::services::ServiceConfig::from_json(&service_name, &config, &base_dir) {
                Ok(parsed) => parsed,
                Err(err) => {
                    let text = err.to_string();
                    let detail = text
                        .strip_prefix(&format!("service `{service_name}`"))
                        .unwrap_or(&text);
                    let origin = node
                        .and_then(|n| named_field(n, detail))
                        .map(|n| n.origin.clone())
                        .or(origin);
                    errors.push(WorkflowError::new(text, origin));
                    continue;
                }
            };
        services.insert(
            service_name.clone(),
            ServiceSpec {
                name: service_name,
                config,
                parsed,
            },
        );
    }

    // [stage.NAME]
    let registry = crate::stages::registry();
    let stage_nodes: Vec<(String, Node)> = tree
        .get("stage")
        .map(|s| s.entries().to_vec())
        .unwrap_or_default();
    let mut parsed = Vec::new();
    for (stage_name, node) in stage_nodes {
        if !is_identifier(&stage_name) {
            errors.push(
                WorkflowError::new(
                    format!("stage name `{stage_name}` must be letters, digits, `_` or `-`, at most 64 of them"),
                    Some(node.origin.clone()),
                )
                .in_stage(&stage_name),
            );
            continue;
        }
        match serde_path_to_error::deserialize::<_, RawStage>(node.to_json()) {
            Ok(raw) => parsed.push(Parsed {
                name: stage_name,
                raw,
                node,
            }),
            Err(err) => {
                let origin = locate(&node, &err);
                let mut message = describe(&err, "stage table");
                if message.contains("unknown field") {
                    message.push_str(" (a stage has `kind`, `inputs`, `params`, `service`)");
                }
                errors.push(WorkflowError::new(message, Some(origin)).in_stage(&stage_name));
            }
        }
    }
    let index_of: BTreeMap<String, usize> = parsed
        .iter()
        .enumerate()
        .map(|(i, p)| (p.name.clone(), i))
        .collect();

    // Kinds and params first, so outputs are known when inputs are checked.
    let mut kinds = Vec::new();
    for stage in &parsed {
        let kind_origin = stage.node.get("kind").map(|n| n.origin.clone());
        let Some(kind) = registry.get(&stage.raw.kind) else {
            errors.push(
                WorkflowError::new(
                    format!(
                        "unknown stage kind `{}`{}; known kinds: {}",
                        stage.raw.kind,
                        suggest(&stage.raw.kind, registry.names()),
                        registry.names().join(", ")
                    ),
                    kind_origin,
                )
                .in_stage(&stage.name),
            );
            kinds.push(None);
            continue;
        };
        let params_node = stage.node.get("params");
        if !stage.raw.params.is_object() {
            errors.push(
                WorkflowError::new(
                    "`params` must be a table",
                    params_node.map(|n| n.origin.clone()),
                )
                .in_stage(&stage.name),
            );
            kinds.push(None);
            continue;
        }
        match kind.parse_params(stage.raw.params.clone()) {
            Ok(params) => kinds.push(Some((kind, params))),
            Err(err) => {
                let node = params_node.unwrap_or(&stage.node);
                let found = node.find(&err.path);
                let origin = err
                    .message
                    .strip_prefix("unknown field `")
                    .and_then(|rest| rest.split('`').next())
                    .and_then(|field| found.get(field))
                    .unwrap_or(found)
                    .origin
                    .clone();
                let path = err.path.to_string();
                let at = if path == "." || path.is_empty() {
                    String::new()
                } else {
                    format!(" `{path}`")
                };
                let message = err
                    .message
                    .split(" at line ")
                    .next()
                    .unwrap_or(&err.message);
                errors.push(
                    WorkflowError::new(
                        format!("params{at} of kind `{}`: {message}", kind.kind()),
                        Some(origin),
                    )
                    .in_stage(&stage.name),
                );
                kinds.push(None);
            }
        }
    }

    // Inputs, services, scope rules.
    let declared_outputs: Vec<_> = kinds
        .iter()
        .map(|k| {
            k.as_ref()
                .map(|(kind, params)| (*kind, kind.outputs(&**params)))
        })
        .collect();
    let mut graph = DiGraph::<usize, ()>::new();
    let nodes: Vec<_> = (0..parsed.len()).map(|i| graph.add_node(i)).collect();
    let mut specs: Vec<Option<StageSpec>> = Vec::new();
    for (i, stage) in parsed.iter().enumerate() {
        let Some((kind, params)) = kinds[i].take() else {
            specs.push(None);
            continue;
        };
        let inputs_node = stage.node.get("inputs");
        let origin_of_input = |input: &str| {
            inputs_node
                .and_then(|n| n.get(input))
                .or(inputs_node)
                .map(|n| n.origin.clone())
                .or_else(|| Some(stage.node.origin.clone()))
        };
        let declared = kind.inputs(&*params);
        let scope = kind.scope();
        let mut inputs = BTreeMap::new();
        let mut deps = BTreeSet::new();
        let mut ok = true;
        for (input, reference) in &stage.raw.inputs {
            let fail = |message: String| {
                WorkflowError::new(message, origin_of_input(input)).in_stage(&stage.name)
            };
            let port = match &declared {
                Some(ports) => match ports.iter().find(|p| &p.name == input) {
                    Some(port) => Some(port.clone()),
                    None => {
                        let names: Vec<&str> = ports.iter().map(|p| p.name.as_str()).collect();
                        errors.push(fail(format!(
                            "kind `{}` has no input `{input}`{}; its inputs are: {}",
                            kind.kind(),
                            suggest(input, names.iter().copied()),
                            if names.is_empty() {
                                "(none)".to_string()
                            } else {
                                names.join(", ")
                            }
                        )));
                        ok = false;
                        continue;
                    }
                },
                None => None,
            };
            let Some((from_stage, from_output)) = reference.split_once('.') else {
                errors.push(fail(format!(
                    "input `{input}` = `{reference}`; expected `STAGE.OUTPUT`, e.g. `load.mesh`"
                )));
                ok = false;
                continue;
            };
            let Some(&from_index) = index_of.get(from_stage) else {
                errors.push(fail(format!(
                    "input `{input}` refers to stage `{from_stage}`, which does not exist{}",
                    suggest(from_stage, index_of.keys().map(String::as_str))
                )));
                ok = false;
                continue;
            };
            let Some((from_kind, from_outputs)) = &declared_outputs[from_index] else {
                // The upstream stage is itself invalid and already reported.
                ok = false;
                continue;
            };
            let Some(output) = from_outputs.iter().find(|o| o.name == from_output) else {
                let names: Vec<&str> = from_outputs.iter().map(|o| o.name.as_str()).collect();
                errors.push(fail(format!(
                    "input `{input}` refers to output `{from_output}` of stage `{from_stage}`, which has outputs: {}",
                    if names.is_empty() { "(none)".to_string() } else { names.join(", ") }
                )));
                ok = false;
                continue;
            };
            if let Some(port) = &port
                && !output.ty.fits(port.ty)
            {
                errors.push(fail(format!(
                    "input `{input}` expects {} but `{from_stage}.{from_output}` is {}",
                    port.ty.name(),
                    output.ty.name()
                )));
                ok = false;
                continue;
            }
            if scope == Scope::Run && from_kind.scope() == Scope::Item {
                errors.push(fail(format!(
                    "per-run stage cannot read `{from_stage}.{from_output}`, which is computed per item"
                )));
                ok = false;
                continue;
            }
            deps.insert(from_index);
            graph.add_edge(nodes[from_index], nodes[i], ());
            inputs.insert(
                input.clone(),
                InputRef {
                    stage: from_stage.to_string(),
                    stage_index: from_index,
                    output: from_output.to_string(),
                    ty: output.ty,
                },
            );
        }
        if let Some(ports) = &declared {
            for port in ports.iter().filter(|p| !p.optional) {
                if !stage.raw.inputs.contains_key(&port.name) {
                    errors.push(
                        WorkflowError::new(
                            format!(
                                "required input `{}` ({}) is not wired; add it to `inputs`, e.g. `inputs = {{ {} = \"STAGE.OUTPUT\" }}`",
                                port.name,
                                port.ty.name(),
                                port.name
                            ),
                            inputs_node.map_or_else(|| Some(stage.node.origin.clone()), |n| Some(n.origin.clone())),
                        )
                        .in_stage(&stage.name),
                    );
                    ok = false;
                }
            }
        }
        let service_origin = stage.node.get("service").map(|n| n.origin.clone());
        match (&stage.raw.service, kind.service_role()) {
            (Some(service), Some(role)) => match services.get(service) {
                None => {
                    errors.push(
                        WorkflowError::new(
                            format!(
                                "service `{service}` is not declared; add a `[services.{service}]` table{}",
                                suggest(service, services.keys().map(String::as_str))
                            ),
                            service_origin,
                        )
                        .in_stage(&stage.name),
                    );
                    ok = false;
                }
                Some(spec) => {
                    let protocol = spec
                        .config
                        .get("protocol")
                        .and_then(|p| p.as_str())
                        .unwrap_or("");
                    if let Some((_, allowed)) = PROTOCOLS.iter().find(|(r, _)| *r == role)
                        && !allowed.contains(&protocol)
                    {
                        errors.push(
                            WorkflowError::new(
                                format!(
                                    "service `{service}` has protocol `{protocol}`, which cannot serve as `{role}`; expected one of: {}",
                                    allowed.join(", ")
                                ),
                                services_node
                                    .and_then(|s| s.get(service))
                                    .and_then(|s| s.get("protocol"))
                                    .map(|n| n.origin.clone()),
                            )
                            .in_stage(&stage.name),
                        );
                        ok = false;
                    }
                }
            },
            (None, Some(role)) => {
                errors.push(
                    WorkflowError::new(
                        format!("kind `{}` calls a `{role}` service; name one with `service = \"NAME\"`", kind.kind()),
                        stage
                            .node
                            .get("kind")
                            .map(|n| n.origin.clone())
                            .or_else(|| Some(stage.node.origin.clone())),
                    )
                    .in_stage(&stage.name),
                );
                ok = false;
            }
            (Some(service), None) => {
                errors.push(
                    WorkflowError::new(
                        format!(
                            "kind `{}` uses no service, but `service = \"{service}\"` is set",
                            kind.kind()
                        ),
                        service_origin,
                    )
                    .in_stage(&stage.name),
                );
                ok = false;
            }
            (None, None) => {}
        }
        let wired: BTreeSet<String> = stage.raw.inputs.keys().cloned().collect();
        let wiring = Wiring {
            inputs: &wired,
            has_service: stage.raw.service.is_some(),
        };
        if let Err(message) = kind.validate(&*params, &wiring) {
            let params_node = stage.node.get("params");
            let origin = params_node
                .and_then(|n| named_field(n, &message))
                .or(params_node)
                .unwrap_or(&stage.node)
                .origin
                .clone();
            errors.push(WorkflowError::new(message, Some(origin)).in_stage(&stage.name));
            ok = false;
        }
        if !ok {
            specs.push(None);
            continue;
        }
        let outputs = kind.outputs(&*params);
        specs.push(Some(StageSpec {
            name: stage.name.clone(),
            kind,
            params,
            inputs,
            outputs,
            service: stage.raw.service.clone(),
            scope,
            deps: deps.into_iter().collect(),
        }));
    }

    // Cycles.
    let order = match toposort(&graph, None) {
        Ok(order) => order.into_iter().map(|n| graph[n]).collect::<Vec<_>>(),
        Err(_) => {
            for component in tarjan_scc(&graph) {
                let is_cycle =
                    component.len() > 1 || graph.contains_edge(component[0], component[0]);
                if is_cycle {
                    let mut names: Vec<&str> = component
                        .iter()
                        .map(|n| parsed[graph[*n]].name.as_str())
                        .collect();
                    names.reverse();
                    let first = names[0];
                    let listed: Vec<String> = names
                        .iter()
                        .chain(std::iter::once(&first))
                        .map(|n| format!("`{n}`"))
                        .collect();
                    errors.push(WorkflowError::new(
                        format!("the stages form a cycle: {}", listed.join(" -> ")),
                        parsed
                            .iter()
                            .find(|p| p.name == first)
                            .map(|p| p.node.origin.clone()),
                    ));
                }
            }
            Vec::new()
        }
    };

    if !errors.is_empty() {
        return Err(WorkflowErrors(errors));
    }
    // Renumber stages in topological order.
    let mut position = vec![0; parsed.len()];
    for (new, &old) in order.iter().enumerate() {
        position[old] = new;
    }
    let mut stages: Vec<Option<StageSpec>> = (0..order.len()).map(|_| None).collect();
    for (old, spec) in specs.into_iter().enumerate() {
        let mut spec = spec.expect("no errors means every stage validated");
        spec.deps = spec.deps.iter().map(|d| position[*d]).collect();
        for input in spec.inputs.values_mut() {
            input.stage_index = position[input.stage_index];
        }
        stages[position[old]] = Some(spec);
    }
    Ok(Workflow {
        path: path.to_path_buf(),
        name,
        cache_dir,
        out_dir,
        seed: top.workflow.seed,
        material_dirs,
        dataset,
        services,
        stages: stages
            .into_iter()
            .map(|s| s.expect("every slot filled"))
            .collect(),
    })
}

fn default_base(path: &Path) -> PathBuf {
    let dir = path
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    crate::util::absolute(&dir)
}
