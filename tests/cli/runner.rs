//! The runner through the CLI: caching, reruns, failures, kills, corruption,
//! concurrency, `plan`/`explain`/`show`/`status`/`gc`.

use std::time::Duration;

use crate::support::{Project, tree};

const HEADER: &str = r#"
[workflow]
name = "t"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"
"#;

/// a -> b -> c, and a -> d. `b` takes a user param `suffix`.
const DIAMOND: &str = r#"
[stage.a]
kind = "command"
params = { argv = ["sh", "-c", "echo {item.id} > {output.r}"], outputs = ["r"] }

[stage.b]
kind = "command"
inputs = { x = "a.r" }
params = { argv = ["sh", "-c", "cat {input.x} > {output.r}; echo {param.suffix} >> {output.r}"], outputs = ["r"], suffix = "one" }

[stage.c]
kind = "command"
inputs = { x = "b.r" }
params = { argv = ["sh", "-c", "tr a-z A-Z < {input.x} > {output.r}"], outputs = ["r"] }

[stage.d]
kind = "command"
inputs = { x = "a.r" }
params = { argv = ["sh", "-c", "wc -c < {input.x} > {output.r}"], outputs = ["r"] }
"#;

fn diamond(items: usize) -> Project {
    let project = Project::new();
    project.manifest("items.jsonl", items);
    project.file("wf.toml", &format!("{HEADER}{DIAMOND}"));
    project
}

#[test]
fn a_rerun_executes_nothing() {
    let project = diamond(5);
    let first = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(first.counts(), (20, 0, 0, 0));
    let second = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(second.counts(), (0, 20, 0, 0));
    let plan = project.run(&["plan", "wf.toml"]).success();
    assert!(
        plan.stdout().contains("20 cached, 0 to run"),
        "{}",
        plan.stdout()
    );
}

#[test]
fn a_set_reruns_only_the_stage_and_its_dependants() {
    let project = diamond(4);
    project.run(&["run", "wf.toml", "--json"]).success();
    let plan = project
        .run(&["plan", "wf.toml", "--set", "stage.b.params.suffix=two"])
        .success();
    assert!(
        plan.stdout()
            .contains("run     i0 / b  (params.suffix: \"one\" -> \"two\")"),
        "{}",
        plan.stdout()
    );
    assert!(
        plan.stdout().contains("run     i0 / c  (after `b`)"),
        "{}",
        plan.stdout()
    );
    let rerun = project
        .run(&[
            "run",
            "wf.toml",
            "--json",
            "--set",
            "stage.b.params.suffix=two",
        ])
        .success();
    // b and c rerun for every item; a and d are cached.
    assert_eq!(rerun.counts(), (8, 8, 0, 0));
    let shown = project
        .run(&[
            "show",
            "wf.toml",
            "--item",
            "i2",
            "--stage",
            "c",
            "--json",
            "--set",
            "stage.b.params.suffix=two",
        ])
        .success();
    let path = shown.summary()["outputs"]["r"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(std::fs::read_to_string(path).unwrap(), "I2\nTWO\n");
}

#[test]
fn explain_names_the_changed_field() {
    let project = diamond(1);
    project.run(&["run", "wf.toml", "--json"]).success();
    let explained = project
        .run(&[
            "explain",
            "wf.toml",
            "--item",
            "i0",
            "--stage",
            "b",
            "--set",
            "stage.b.params.suffix=2",
        ])
        .success();
    let out = explained.stdout();
    assert!(out.contains("kind: \"command\""), "{out}");
    assert!(out.contains("params.suffix: \"one\" -> 2"), "{out}");
    let cached = project
        .run(&["explain", "wf.toml", "--item", "i0", "--stage", "d"])
        .success();
    assert!(cached.stdout().contains("cached"), "{}", cached.stdout());
}

#[test]
fn a_failing_item_fails_only_its_dependants() {
    let project = diamond(4);
    let failing = format!("{HEADER}{DIAMOND}").replace(
        "cat {input.x} > {output.r}; echo",
        "test {item.id} != i2 || { echo broken >&2; exit 3; }; cat {input.x} > {output.r}; echo",
    );
    project.file("wf.toml", &failing);
    let run = project.run(&["run", "wf.toml", "--json"]);
    assert_eq!(run.code(), 1, "{}", run.stderr());
    // i2: a and d ran, b failed, c skipped; the 3 other items ran fully.
    assert_eq!(run.counts(), (14, 0, 1, 1));
    let summary = run.summary();
    assert_eq!(summary["failures"][0]["item"], "i2");
    assert_eq!(summary["failures"][0]["stage"], "b");
    assert!(
        summary["failures"][0]["error"]
            .as_str()
            .unwrap()
            .contains("exited with code 3; stderr: broken")
    );
    assert!(run.stderr().contains("1 failure(s):"), "{}", run.stderr());
}

#[test]
fn a_missing_output_is_a_clear_error() {
    let project = Project::new();
    project.manifest("items.jsonl", 1);
    project.file(
        "wf.toml",
        &format!(
            "{HEADER}\n[stage.a]\nkind = \"command\"\nparams = {{ argv = [\"true\", \"{{output.r}}\"], outputs = [\"r\"] }}\n"
        ),
    );
    let run = project.run(&["run", "wf.toml", "--json"]);
    assert_eq!(run.code(), 1);
    let error = run.summary()["failures"][0]["error"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(
        error.contains("stage `a` of item `i0` did not write output `r`"),
        "{error}"
    );
}

#[test]
fn item_fields_stay_text_without_a_shell() {
    let project = Project::new();
    project.file(
        "items.jsonl",
        "{\"id\": \"x\", \"name\": \"; touch pwned; echo\"}\n",
    );
    project.file(
        "wf.toml",
        &format!(
            "{HEADER}\n[stage.a]\nkind = \"command\"\nparams = {{ argv = [\"cp\", \"/dev/null\", \"{{output.r}}{{item.name}}\"], outputs = [\"r\"] }}\n"
        ),
    );
    let run = project.run(&["run", "wf.toml", "--json"]);
    assert_eq!(run.code(), 1);
    assert!(!project.path("pwned").exists());
    assert!(walk_has(&project.path("cache"), "pwned").is_none());
}

fn walk_has(dir: &std::path::Path, name: &str) -> Option<std::path::PathBuf> {
    for entry in std::fs::read_dir(dir).ok()?.flatten() {
        let path = entry.path();
        if path.file_name().is_some_and(|n| n == name) {
            return Some(path);
        }
        if path.is_dir()
            && let Some(found) = walk_has(&path, name)
        {
            return Some(found);
        }
    }
    None
}

#[test]
fn until_runs_a_stage_and_what_it_needs() {
    let project = diamond(2);
    let run = project
        .run(&["run", "wf.toml", "--json", "--until", "b"])
        .success();
    assert_eq!(run.counts(), (4, 0, 0, 0));
    let rest = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(rest.counts(), (4, 4, 0, 0));
}

#[test]
fn shards_partition_the_items() {
    let project = diamond(12);
    let mut total = 0;
    for shard in ["0/3", "1/3", "2/3"] {
        let run = project
            .run(&["run", "wf.toml", "--json", "--shard", shard])
            .success();
        total += run.summary()["items"].as_u64().unwrap();
        assert_eq!(
            run.counts().1,
            0,
            "shard {shard} found cached work of another shard"
        );
    }
    assert_eq!(total, 12);
    let all = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(all.counts(), (0, 48, 0, 0));
}

/// Outputs of stage `c` per item, as bytes, through `show`.
fn outputs(project: &Project, items: usize) -> Vec<Vec<u8>> {
    (0..items)
        .map(|i| {
            let item = format!("i{i}");
            let shown = project
                .run(&["show", "wf.toml", "--item", &item, "--stage", "c", "--json"])
                .success();
            let path = shown.summary()["outputs"]["r"]
                .as_str()
                .unwrap()
                .to_string();
            std::fs::read(path).unwrap()
        })
        .collect()
}

#[test]
fn killed_runs_resume_to_byte_identical_outputs() {
    let slow = format!("{HEADER}{DIAMOND}").replace("tr a-z A-Z", "sleep 0.02; tr a-z A-Z");
    let items = 16;
    let reference = Project::new();
    reference.manifest("items.jsonl", items);
    reference.file("wf.toml", &slow);
    reference.run(&["run", "wf.toml", "--json"]).success();
    let expected = outputs(&reference, items);

    let project = Project::new();
    project.manifest("items.jsonl", items);
    project.file("wf.toml", &slow);
    for delay in [150u64, 250, 120] {
        let mut child = project
            .command(&["run", "wf.toml", "-q", "-j", "2"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(delay));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
    }
    project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(outputs(&project, items), expected);
    let verify = project.run(&["verify", "wf.toml"]).success();
    assert!(verify.stdout().contains("clean"), "{}", verify.stdout());
    let again = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(again.counts().0, 0);
}

#[test]
fn a_corrupt_blob_is_found_by_verify_and_healed_by_run() {
    let project = diamond(2);
    project.run(&["run", "wf.toml", "--json"]).success();
    let shown = project
        .run(&["show", "wf.toml", "--item", "i1", "--stage", "c", "--json"])
        .success();
    let path = shown.summary()["outputs"]["r"]
        .as_str()
        .unwrap()
        .to_string();
    let original = std::fs::read(&path).unwrap();
    let mut perms = std::fs::metadata(&path).unwrap().permissions();
    #[allow(clippy::permissions_set_readonly_false)]
    perms.set_readonly(false);
    std::fs::set_permissions(&path, perms).unwrap();
    let mut altered = original.clone();
    altered[0] ^= 0x20;
    std::fs::write(&path, &altered).unwrap();

    let verify = project.run(&["verify", "wf.toml"]);
    assert_eq!(verify.code(), 1, "{}", verify.stdout());
    assert!(
        verify.stdout().contains("corrupt blob"),
        "{}",
        verify.stdout()
    );
    assert!(
        verify.stdout().contains("stage `c` of item `i1`"),
        "{}",
        verify.stdout()
    );

    let healed = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(healed.counts().0, 1, "only the corrupt stage reruns");
    assert_eq!(std::fs::read(&path).unwrap(), original);
    project.run(&["verify", "wf.toml"]).success();
}

#[test]
fn two_processes_on_one_cache_compute_each_key_once() {
    let project = Project::new();
    project.manifest("items.jsonl", 12);
    let log = project.path("executions.log");
    let wf = format!(
        "{HEADER}\n[stage.a]\nkind = \"command\"\nparams = {{ argv = [\"sh\", \"-c\", \"echo a {{item.id}} >> {{param.log}}; sleep 0.03; echo {{item.id}} > {{output.r}}\"], outputs = [\"r\"], log = \"{log}\" }}\n\n[stage.b]\nkind = \"command\"\ninputs = {{ x = \"a.r\" }}\nparams = {{ argv = [\"sh\", \"-c\", \"echo b {{item.id}} >> {{param.log}}; sleep 0.03; cat {{input.x}} > {{output.r}}\"], outputs = [\"r\"], log = \"{log}\" }}\n",
        log = log.display()
    );
    project.file("wf.toml", &wf);
    let children: Vec<_> = (0..2)
        .map(|_| {
            project
                .command(&["run", "wf.toml", "--json", "-j", "2"])
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut ran = 0;
    for child in children {
        let output = child.wait_with_output().unwrap();
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        let stdout = String::from_utf8_lossy(&output.stdout);
        let summary: serde_json::Value =
            serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
        assert_eq!(summary["failed"], 0);
        ran += summary["ran"].as_u64().unwrap();
    }
    let lines = std::fs::read_to_string(&log).unwrap();
    let mut executions: Vec<&str> = lines.lines().collect();
    executions.sort();
    let before = executions.len();
    executions.dedup();
    assert_eq!(
        before, 24,
        "each of the 24 keys computed exactly once:\n{lines}"
    );
    assert_eq!(executions.len(), 24);
    assert_eq!(ran, 24);
}

#[test]
fn status_reads_the_ledger_and_gc_keeps_the_latest_run() {
    let project = diamond(3);
    project.run(&["run", "wf.toml", "--json"]).success();
    project
        .run(&[
            "run",
            "wf.toml",
            "--json",
            "--set",
            "stage.b.params.suffix=two",
        ])
        .success();
    let status = project.run(&["status", "wf.toml", "--json"]).success();
    let value: serde_json::Value = serde_json::from_str(status.stdout().trim()).unwrap();
    assert_eq!(value["runs"], 2);
    assert_eq!(value["stages"]["c"]["done"], 3);

    let before = tree(&project.path("cache/actions")).len();
    let gc = project.run(&["gc", "wf.toml", "--max-size", "0"]).success();
    let after = tree(&project.path("cache/actions")).len();
    assert!(gc.stdout().contains("removed 6 entries"), "{}", gc.stdout());
    assert_eq!(
        before - after,
        6,
        "the old b and c entries go, the latest run's stay"
    );
    let rerun = project
        .run(&[
            "run",
            "wf.toml",
            "--json",
            "--set",
            "stage.b.params.suffix=two",
        ])
        .success();
    assert_eq!(rerun.counts(), (0, 12, 0, 0));
}

#[test]
fn the_graph_and_the_stage_reference_come_from_the_registry() {
    let project = diamond(1);
    let graph = project.run(&["graph", "wf.toml"]).success();
    assert!(
        graph.stdout().contains("\"a\" -> \"b\" [label=\"r -> x\"]"),
        "{}",
        graph.stdout()
    );
    let stages = project.run(&["stages", "--json"]).success();
    let kinds: serde_json::Value = serde_json::from_str(&stages.stdout()).unwrap();
    let command = kinds
        .as_array()
        .unwrap()
        .iter()
        .find(|k| k["kind"] == "command")
        .unwrap();
    assert!(
        command["params"]
            .as_array()
            .unwrap()
            .iter()
            .any(|p| p["name"] == "timeout_s")
    );
}

#[test]
fn extends_merges_the_child_over_the_parent() {
    let project = diamond(2);
    project.file(
        "child.toml",
        "extends = \"wf.toml\"\n[workflow]\nname = \"child\"\n[stage.b.params]\nsuffix = \"child\"\n",
    );
    let run = project
        .run(&["run", "child.toml", "--json", "--until", "c"])
        .success();
    assert_eq!(run.counts(), (6, 0, 0, 0));
    let shown = project
        .run(&[
            "show",
            "child.toml",
            "--item",
            "i0",
            "--stage",
            "c",
            "--json",
        ])
        .success();
    let path = shown.summary()["outputs"]["r"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(std::fs::read_to_string(path).unwrap(), "I0\nCHILD\n");
}

#[test]
fn bad_manifest_lines_fail_alone() {
    let project = diamond(0);
    project.file(
        "items.jsonl",
        "{\"id\": \"good\"}\n{\"name\": \"no id\"}\n{\"id\": \"../escape\"}\n",
    );
    let run = project.run(&["run", "wf.toml", "--json"]);
    assert_eq!(run.code(), 1);
    assert_eq!(run.counts(), (4, 0, 2, 0));
    let errors = run.summary()["failures"].to_string();
    assert!(
        errors.contains("items.jsonl:2") && errors.contains("no `id` field"),
        "{errors}"
    );
    assert!(errors.contains("items.jsonl:3"), "{errors}");
}

/// The interrupt is sent once a stage is running (each stage marks its start
/// in `started/`), not after a fixed delay: on a loaded machine the run may
/// not have reached its stages, or installed its handler, by then.
#[test]
fn ctrl_c_stops_cleanly_and_the_rerun_completes() {
    let project = Project::new();
    project.manifest("items.jsonl", 6);
    let started = project.path("started");
    std::fs::create_dir_all(&started).unwrap();
    project.file(
        "wf.toml",
        &format!(
            "{HEADER}\n[stage.a]\nkind = \"command\"\nparams = {{ argv = [\"sh\", \"-c\", \"touch {}/{{item.id}}; sleep 1; echo {{item.id}} > {{output.r}}\"], outputs = [\"r\"] }}\n",
            started.display()
        ),
    );
    let child = project
        .command(&["run", "wf.toml", "--json", "-j", "2"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while std::fs::read_dir(&started).unwrap().next().is_none() {
        assert!(std::time::Instant::now() < deadline, "no stage started");
        std::thread::sleep(Duration::from_millis(10));
    }
    let status = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let output = child.wait_with_output().unwrap();
    assert_eq!(
        output.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["ran"], 0, "the interrupted stages left no entries");
    assert!(
        tree(&project.path("cache/tmp")).is_empty(),
        "no staging left behind"
    );
    let rerun = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(rerun.counts(), (6, 0, 0, 0));
}

/// A reader that closes the pipe early (`texpro-flow stages --json | head -1`) ends
/// the command quietly with the `SIGPIPE` status, not with a panic, both where
/// the CLI prints lines itself and where a command writes to a stream.
#[test]
fn a_closed_stdout_ends_the_command_without_a_panic() {
    let project = Project::new();
    for command in [&["stages", "--json"][..], &["materials", "list"]] {
        // A pipe whose reader is gone before the command starts: every write fails.
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let output = project.command(command).stdout(writer).output().unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!stderr.contains("panicked"), "{command:?}: {stderr}");
        assert_eq!(output.status.code(), Some(141), "{command:?}: {stderr}");
        assert!(stderr.is_empty(), "{command:?}: {stderr}");
    }
}

/// A user material for [`editing_a_material_reruns_the_stages_that_read_the_library`].
fn user_material(red: f32) -> String {
    format!(
        r#"[material]
name = "user_red"
category = "plastic"
description = "a flat red plastic of the user's"

[[node]]
id = "red"
op = "colour"
params = {{ colour = [{red}, 0.05, 0.04] }}

[output]
basecolor = "red"
normal = [0.5, 0.5, 1.0]
roughness = 0.3
metallic = 0.0
"#
    )
}

#[test]
fn editing_a_material_reruns_the_stages_that_read_the_library() {
    let project = Project::new();
    project.manifest("items.jsonl", 2);
    project.file("mats/user_red.toml", &user_material(0.7));
    project.file(
        "wf.toml",
        &format!(
            "{}{}",
            HEADER.replace("out = \"out\"", "out = \"out\"\nmaterials = [\"mats\"]"),
            r#"
[stage.exemplars]
kind = "library.exemplars"
params = { size = 8, tiles = 1, categories = ["plastic"] }

[stage.a]
kind = "command"
params = { argv = ["sh", "-c", "echo {item.id} > {output.r}"], outputs = ["r"] }
"#
        ),
    );
    let first = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(first.counts(), (3, 0, 0, 0));
    let exemplar = || {
        let shown = project
            .run(&["show", "wf.toml", "--stage", "exemplars"])
            .success()
            .stdout();
        let dir = shown
            .lines()
            .find_map(|l| l.strip_prefix("exemplars\t"))
            .unwrap_or_else(|| panic!("`show` lists no exemplars:\n{shown}"))
            .trim()
            .to_string();
        std::fs::read(std::path::Path::new(&dir).join("user_red.png")).unwrap()
    };
    let before = exemplar();

    // The library is part of the exemplars' key, not of the command's.
    project.file("mats/user_red.toml", &user_material(0.2));
    let edited = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(edited.counts(), (1, 2, 0, 0));
    assert_ne!(exemplar(), before, "the exemplar shows the edited colour");
    let again = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(again.counts(), (0, 3, 0, 0));

    // An unreadable material folder fails the stage that reads it, by name,
    // and not the others.
    std::fs::remove_dir_all(project.path("mats")).unwrap();
    let broken = project.run(&["run", "wf.toml", "--json"]);
    assert_eq!(broken.counts(), (0, 2, 1, 0), "{}", broken.stderr());
    assert!(
        broken.stdout().contains("material library")
            || broken.stderr().contains("material library"),
        "{}\n{}",
        broken.stdout(),
        broken.stderr()
    );
}
