//! Child workflows that swap a stage or a service's protocol, overrides that
//! build on each other, and errors that point at the line a child wrote.

use std::path::{Path, PathBuf};

use super::{Overrides, Workflow, WorkflowErrors};
use crate::services::BackendConfig;
use crate::services::config::MockMode;

/// The shipped Sweet Home 3D workflow, the parent of every child below.
fn sweethome3d() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows/sweethome3d.toml")
}

/// Writes `child.toml` extending `sweethome3d.toml` with `body`.
fn child(dir: &Path, body: &str) -> PathBuf {
    let path = dir.join("child.toml");
    let text = format!(
        "extends = {:?}\n{body}",
        sweethome3d().display().to_string()
    );
    std::fs::write(&path, text).unwrap();
    path
}

fn load(path: &Path, set: &[&str], services: &[&str]) -> Result<Workflow, WorkflowErrors> {
    let overrides = Overrides {
        set: set.iter().map(|s| s.to_string()).collect(),
        services: services.iter().map(|s| s.to_string()).collect(),
    };
    Workflow::load_with_env(path, &overrides, &|_| None)
}

/// The mode of the workflow's `agent` service, if it is the mock.
fn mock_mode(workflow: &Workflow) -> Option<MockMode> {
    match &workflow.services["agent"].parsed.backend {
        BackendConfig::Mock(m) => Some(m.mode),
        _ => None,
    }
}

#[test]
fn a_child_replaces_the_agent_stage_by_a_command_stage() {
    let dir = tempfile::tempdir().unwrap();
    let path = child(
        dir.path(),
        r#"
[stage.agent]
kind = "command"
inputs = { masks = "align.masks" }
params = { argv = ["sh", "-c", "cp {param.answers} {output.answers}"], answers = "answers.json", outputs = ["answers"], output_types = { answers = "json" } }
"#,
    );
    let workflow = load(&path, &[], &[]).unwrap_or_else(|e| panic!("{e}"));
    let (_, agent) = workflow.stage("agent").unwrap();
    assert_eq!(agent.kind.kind(), "command");
    assert_eq!(agent.service, None, "the parent's `service` was inherited");
    // The parent's inputs (references, exemplars, truth) are gone: only the child's.
    assert_eq!(agent.inputs.keys().collect::<Vec<_>>(), ["masks"]);
    // `match` still reads `agent.answers`, now the command's output.
    let (_, matching) = workflow.stage("match").unwrap();
    assert_eq!(matching.inputs["answers"].stage, "agent");
    assert!(matching.deps.contains(&workflow.stage("agent").unwrap().0));

    // The same swap from the command line.
    let workflow = load(
        &sweethome3d(),
        &[
            "stage.agent.kind=command",
            "stage.agent.inputs.masks=align.masks",
            r#"stage.agent.params={ argv = ["true", "{output.answers}"], outputs = ["answers"], output_types = { answers = "json" } }"#,
        ],
        &[],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let (_, agent) = workflow.stage("agent").unwrap();
    assert_eq!(
        (agent.kind.kind(), agent.service.as_deref()),
        ("command", None)
    );
}

#[test]
fn a_stage_that_keeps_its_kind_still_merges_key_by_key() {
    let dir = tempfile::tempdir().unwrap();
    let path = child(
        dir.path(),
        "[stage.views]\nkind = \"views.select\"\nparams = { resolution = 128 }\n",
    );
    let workflow = load(&path, &[], &[]).unwrap_or_else(|e| panic!("{e}"));
    let (_, views) = workflow.stage("views").unwrap();
    let params = views.params.canonical();
    assert_eq!(params["resolution"], 128);
    // The parent's other params and its inputs survive.
    assert_eq!(params["threshold"], 500);
    assert_eq!(views.inputs["mesh"].stage, "load");
}

#[test]
fn a_child_of_sweethome3d_switches_its_agent_to_the_mock_oracle() {
    let dir = tempfile::tempdir().unwrap();
    let path = child(
        dir.path(),
        "[services.agent]\nprotocol = \"mock\"\nmode = \"oracle\"\n",
    );
    let workflow = load(&path, &[], &[]).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(mock_mode(&workflow), Some(MockMode::Oracle));
    let config = &workflow.services["agent"].config;
    assert!(
        config.get("cost_per_1k_completion_tokens").is_none() && config.get("url").is_none(),
        "the parent's openai-chat fields were merged in: {config}"
    );
    // The other services keep their real protocols.
    assert_eq!(workflow.services["diffusion"].parsed.protocol(), "a1111");

    // A child that keeps the protocol merges key by key.
    let path = child(dir.path(), "[services.agent]\ntemperature = 0.5\n");
    let workflow = load(&path, &[], &[]).unwrap_or_else(|e| panic!("{e}"));
    let config = &workflow.services["agent"].config;
    assert_eq!(config["temperature"], 0.5);
    assert_eq!(config["cost_per_1k_completion_tokens"], 0.01);
}

#[test]
fn set_applies_on_top_of_a_swapped_service() {
    let parent = sweethome3d();
    let workflow = load(&parent, &["services.agent.mode=oracle"], &["agent=mock"])
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(mock_mode(&workflow), Some(MockMode::Oracle));
    let workflow = load(&parent, &[], &["agent=mock"]).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(mock_mode(&workflow), Some(MockMode::Heuristic));
    // `--set` of a new protocol replaces the table too, and later sets add to it.
    let workflow = load(
        &parent,
        &["services.agent.protocol=mock", "services.agent.mode=oracle"],
        &[],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(mock_mode(&workflow), Some(MockMode::Oracle));
    // A set the new protocol cannot take is an error, not dropped.
    let err = load(
        &parent,
        &["services.agent.temperature=0.5"],
        &["agent=mock"],
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("temperature") && err.contains("--set services.agent.temperature=0.5"),
        "{err}"
    );
}

#[test]
fn an_error_in_a_field_the_child_sets_points_at_the_child() {
    let dir = tempfile::tempdir().unwrap();
    let path = child(dir.path(), "[services.agent]\n\ntemperature = \"cold\"\n");
    let err = load(&path, &[], &[]).unwrap_err();
    let origin = err.0[0].origin.as_ref().unwrap().short();
    assert!(
        origin.starts_with(&format!("{}:4:", path.display())),
        "{origin}\n{err}"
    );

    let path = child(dir.path(), "[stage.agent.params]\n\ncategories = []\n");
    let err = load(&path, &[], &[]).unwrap_err();
    let origin = err.0[0].origin.as_ref().unwrap().short();
    assert!(
        origin.starts_with(&format!("{}:4:", path.display())),
        "{origin}\n{err}"
    );

    // A stage swapped to a kind that needs a service, without naming one,
    // points at the child's `kind`.
    let path = child(
        dir.path(),
        "[stage.relight]\nkind = \"agent.classify\"\ninputs = { masks = \"align.masks\", references = \"references.references\" }\n",
    );
    let err = load(&path, &[], &[]).unwrap_err();
    let found = err
        .0
        .iter()
        .find(|e| e.message.contains("calls a `agent` service"))
        .unwrap_or_else(|| panic!("{err}"));
    let origin = found.origin.as_ref().unwrap().short();
    assert!(
        origin.starts_with(&format!("{}:3:", path.display())),
        "{origin}\n{err}"
    );
}
