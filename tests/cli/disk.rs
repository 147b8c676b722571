//! Disk and file faults: a full disk under the blob store, read-only and
//! linked inputs, a cache folder that moved, and blobs and entries damaged
//! by hand.
//!
//! The full disk is real, not simulated: `cas/` is a 256 KiB tmpfs mounted in
//! a private mount namespace (`unshare -rm`, which works as root and, where
//! the kernel allows user namespaces, without it). Where no namespace can be
//! made, a non-root user gets an unwritable `cas/sha256` instead, and root
//! (which ignores permissions) skips the test with a note.

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::Command;

use crate::harness::{blob_path, cached_outputs, files_containing, read_entry};
use crate::support::{BIN, Project, tree};

const HEADER: &str = r#"
[workflow]
name = "disk"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"
"#;

/// Item `big` writes 1 MiB, the others a line.
const SIZED: &str = r#"
[stage.a]
kind = "command"
params = { argv = ["sh", "-c", "if [ {item.id} = big ]; then head -c 1048576 /dev/urandom > {output.r}; else echo {item.id} > {output.r}; fi"], outputs = ["r"] }

[stage.b]
kind = "command"
inputs = { x = "a.r" }
params = { argv = ["sh", "-c", "wc -c < {input.x} > {output.r}"], outputs = ["r"] }
"#;

/// Runs `script` with `sh -e` in a private mount namespace in the project
/// folder; `None` when no namespace can be made here.
fn in_mount_namespace(project: &Project, script: &str) -> Option<std::process::Output> {
    let probe_dir = project.path("probe");
    std::fs::create_dir_all(&probe_dir).unwrap();
    let probe = Command::new("unshare")
        .args(["-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs \"$0\""])
        .arg(&probe_dir)
        .output()
        .ok()?;
    std::fs::remove_dir(&probe_dir).unwrap();
    if !probe.status.success() {
        return None;
    }
    Some(
        Command::new("unshare")
            .args(["-rm", "sh", "-ec", script])
            .current_dir(project.dir.path())
            .env("BIN", BIN)
            .output()
            .unwrap(),
    )
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

fn read(project: &Project, name: &str) -> String {
    std::fs::read_to_string(project.path(name)).unwrap_or_default()
}

#[test]
fn a_full_disk_fails_the_stage_that_hit_it_and_leaves_the_store_clean() {
    let project = Project::new();
    project.file(
        "items.jsonl",
        "{\"id\": \"s1\"}\n{\"id\": \"big\"}\n{\"id\": \"s2\"}\n",
    );
    project.file("wf.toml", &format!("{HEADER}{SIZED}"));
    std::fs::create_dir_all(project.path("cache/cas")).unwrap();
    let script = r#"
mount -t tmpfs -o size=256k tmpfs cache/cas
set +e
"$BIN" run wf.toml --json -j 1 > run1.out 2> run1.err; echo $? > run1.code
"$BIN" verify wf.toml > verify1.out 2>&1; echo $? > verify1.code
set -e
mount -o remount,size=16m cache/cas
set +e
"$BIN" run wf.toml --json > run2.out 2> run2.err; echo $? > run2.code
"$BIN" verify wf.toml > verify2.out 2>&1; echo $? > verify2.code
"#;
    let how = match in_mount_namespace(&project, script) {
        Some(output) => {
            assert!(
                output.status.success(),
                "{}",
                String::from_utf8_lossy(&output.stderr)
            );
            "a 256 KiB tmpfs"
        }
        None if !is_root() => {
            // Without a namespace: a blob store nobody may write to.
            let cas = project.path("cache/cas/sha256");
            std::fs::create_dir_all(&cas).unwrap();
            std::fs::set_permissions(&cas, std::fs::Permissions::from_mode(0o555)).unwrap();
            let run1 = project.run(&["run", "wf.toml", "--json", "-j", "1"]);
            std::fs::write(project.path("run1.out"), run1.stdout()).unwrap();
            std::fs::write(project.path("run1.code"), format!("{}\n", run1.code())).unwrap();
            let verify1 = project.run(&["verify", "wf.toml"]);
            std::fs::write(project.path("verify1.out"), verify1.stdout()).unwrap();
            std::fs::write(
                project.path("verify1.code"),
                format!("{}\n", verify1.code()),
            )
            .unwrap();
            std::fs::set_permissions(&cas, std::fs::Permissions::from_mode(0o755)).unwrap();
            let run2 = project.run(&["run", "wf.toml", "--json"]);
            std::fs::write(project.path("run2.out"), run2.stdout()).unwrap();
            std::fs::write(project.path("run2.code"), format!("{}\n", run2.code())).unwrap();
            let verify2 = project.run(&["verify", "wf.toml"]);
            std::fs::write(project.path("verify2.out"), verify2.stdout()).unwrap();
            std::fs::write(
                project.path("verify2.code"),
                format!("{}\n", verify2.code()),
            )
            .unwrap();
            "an unwritable `cas/sha256`"
        }
        None => {
            eprintln!("skipped: no mount namespace here, and root ignores permissions");
            return;
        }
    };
    eprintln!("write fault injected with {how}");
    let run1: serde_json::Value =
        serde_json::from_str(read(&project, "run1.out").lines().last().unwrap_or(""))
            .unwrap_or_else(|err| panic!("no summary ({err}): {}", read(&project, "run1.err")));
    assert_eq!(read(&project, "run1.code").trim(), "1", "{run1}");
    let failures = run1["failures"].as_array().unwrap();
    let text = run1["failures"].to_string();
    if how.starts_with("a 256") {
        // Only the big item hit the limit; the small ones were stored.
        assert_eq!(failures.len(), 1, "{text}");
        assert_eq!(failures[0]["item"], "big");
        assert_eq!(failures[0]["stage"], "a");
        assert_eq!(run1["ran"], 4, "{run1}");
        assert!(text.contains("No space left on device"), "{text}");
    } else {
        assert!(text.contains("Permission denied"), "{text}");
    }
    for failure in failures {
        assert_eq!(failure["class"], "io", "{failure}");
        assert!(
            failure["error"].as_str().unwrap().contains("cas/sha256"),
            "the message names where the write failed: {failure}"
        );
    }
    assert_eq!(
        read(&project, "verify1.code").trim(),
        "0",
        "{}",
        read(&project, "verify1.out")
    );
    assert!(read(&project, "verify1.out").contains("clean"));
    assert_eq!(
        read(&project, "run2.code").trim(),
        "0",
        "{}",
        read(&project, "run2.err")
    );
    assert_eq!(
        read(&project, "verify2.code").trim(),
        "0",
        "{}",
        read(&project, "verify2.out")
    );
    assert!(
        tree(&project.path("cache/tmp")).is_empty(),
        "the failed stage left its staging folder"
    );
}

/// `path`'s mode bits and bytes.
fn snapshot(dir: &Path) -> Vec<(String, u32, Vec<u8>)> {
    let mut out = Vec::new();
    for (relative, bytes) in tree(dir) {
        let mode = std::fs::metadata(dir.join(&relative))
            .unwrap()
            .permissions()
            .mode();
        out.push((relative, mode & 0o7777, bytes));
    }
    out
}

#[test]
fn read_only_and_linked_inputs_are_read_never_changed_or_moved() {
    let project = Project::new();
    let data = project.path("data");
    std::fs::create_dir_all(data.join("folder/sub")).unwrap();
    std::fs::write(data.join("locked.txt"), "read-only input\n").unwrap();
    std::fs::write(data.join("open.txt"), "writable input\n").unwrap();
    std::fs::write(data.join("folder/one.txt"), "one\n").unwrap();
    std::fs::write(data.join("folder/sub/two.txt"), "two\n").unwrap();
    project.file("items.jsonl", "{\"id\": \"x\"}\n");
    let mode = |path: &Path, mode: u32| {
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap()
    };
    for file in ["locked.txt", "folder/one.txt", "folder/sub/two.txt"] {
        mode(&data.join(file), 0o444);
    }
    mode(&data.join("folder/sub"), 0o555);
    let d = data.display();
    project.file(
        "wf.toml",
        &format!(
            r#"{HEADER}
[stage.copied]
kind = "command"
params = {{ argv = ["cp", "{d}/locked.txt", "{{output.r}}"], outputs = ["r"] }}

[stage.symlinked]
kind = "command"
params = {{ argv = ["ln", "-s", "{d}/open.txt", "{{output.r}}"], outputs = ["r"] }}

[stage.hardlinked]
kind = "command"
params = {{ argv = ["ln", "{d}/open.txt", "{{output.r}}"], outputs = ["r"] }}

[stage.linked_folder]
kind = "command"
params = {{ argv = ["sh", "-c", "rmdir {{output.d}} && ln -s {d}/folder {{output.d}}"], outputs = ["d"], output_types = {{ d = "dir" }} }}
"#
        ),
    );
    mode(&project.path("wf.toml"), 0o444);
    mode(&project.path("items.jsonl"), 0o444);
    let before = snapshot(&data);
    project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(
        snapshot(&data),
        before,
        "an input was changed, moved or re-permissioned"
    );
    let outputs = cached_outputs(&project.path("cache"), "disk");
    let out =
        |stage: &str, name: &str| outputs[&("x".to_string(), stage.to_string())][name].clone();
    assert_eq!(out("copied", "r"), b"read-only input\n");
    assert_eq!(out("symlinked", "r"), b"writable input\n");
    assert_eq!(out("hardlinked", "r"), b"writable input\n");
    assert_eq!(out("linked_folder", "d/sub/two.txt"), b"two\n");
    // The store holds copies: editing the input does not reach the cache.
    mode(&data.join("open.txt"), 0o644);
    std::fs::write(data.join("open.txt"), "edited\n").unwrap();
    project.run(&["verify", "wf.toml"]).success();
    let rerun = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(rerun.counts(), (0, 4, 0, 0));
}

#[test]
fn a_moved_cache_is_still_a_complete_cache() {
    let project = Project::new();
    project.manifest("items.jsonl", 4);
    project.file(
        "wf.toml",
        &format!(
            "{HEADER}{SIZED}\n[stage.c]\nkind = \"command\"\ninputs = {{ x = \"b.r\" }}\nparams = {{ argv = [\"sh\", \"-c\", \"mkdir -p {{output.d}}/s && cp {{input.x}} {{output.d}}/s/n\"], outputs = [\"d\"], output_types = {{ d = \"dir\" }} }}\n"
        ),
    );
    project.run(&["run", "wf.toml", "--json"]).success();
    let expected = cached_outputs(&project.path("cache"), "disk");
    let old_root = project.dir.path().to_string_lossy().into_owned();
    assert!(
        files_containing(&project.path("cache/actions"), old_root.as_bytes()).is_empty()
            && files_containing(&project.path("cache/refs"), old_root.as_bytes()).is_empty(),
        "entries or refs hold absolute paths"
    );

    // The cache alone moves (and is named on the command line)...
    std::fs::rename(project.path("cache"), project.path("moved")).unwrap();
    let run = project
        .run(&["run", "wf.toml", "--json", "--set", "workflow.cache=moved"])
        .success();
    assert_eq!(run.counts(), (0, 12, 0, 0));

    // ...then the whole project moves somewhere else.
    let elsewhere = tempfile::tempdir().unwrap();
    let target = elsewhere.path().join("project");
    std::fs::rename(project.dir.path(), &target).unwrap();
    std::fs::create_dir_all(project.dir.path()).unwrap(); // for the TempDir's cleanup
    let run = Command::new(BIN)
        .args(["run", "wf.toml", "--json", "--set", "workflow.cache=moved"])
        .current_dir(&target)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let last = String::from_utf8_lossy(&run.stdout)
        .lines()
        .last()
        .unwrap_or("")
        .to_string();
    let summary: serde_json::Value = serde_json::from_str(&last).unwrap();
    assert_eq!(summary["ran"], 0, "{summary}");
    let verify = Command::new(BIN)
        .args(["verify", "wf.toml", "--set", "workflow.cache=moved"])
        .current_dir(&target)
        .output()
        .unwrap();
    assert!(verify.status.success());
    assert_eq!(cached_outputs(&target.join("moved"), "disk"), expected);
}

/// Makes a blob writable (the store keeps them read-only) and returns its path.
fn writable_blob(cache: &Path, digest: &str) -> std::path::PathBuf {
    let path = blob_path(cache, digest);
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
    path
}

#[test]
fn damaged_blobs_and_entries_are_named_by_verify_and_healed_by_run() {
    let project = Project::new();
    project.manifest("items.jsonl", 4);
    let stages = r#"
[stage.a]
kind = "command"
params = { argv = ["sh", "-c", "echo {item.id} > {output.r}"], outputs = ["r"] }

[stage.b]
kind = "command"
inputs = { x = "a.r" }
params = { argv = ["sh", "-c", "sha256sum < {input.x} > {output.r}"], outputs = ["r"] }

[stage.c]
kind = "command"
inputs = { x = "b.r" }
params = { argv = ["sh", "-c", "mkdir -p {output.d}/s && tr a-f A-F < {input.x} > {output.d}/s/n && echo id-{item.id} > {output.d}/id"], outputs = ["d"], output_types = { d = "dir" } }

[stage.d]
kind = "command"
inputs = { x = "c.d" }
params = { argv = ["sh", "-c", "cat {input.x}/s/n {input.x}/id > {output.r}; echo {param.v} >> {output.r}"], outputs = ["r"], v = 1 }
"#;
    project.file("wf.toml", &format!("{HEADER}{stages}"));
    project.run(&["run", "wf.toml", "--json"]).success();
    let cache = project.path("cache");
    let expected = cached_outputs(&cache, "disk");
    let refs = |item: &str| -> std::collections::BTreeMap<String, String> {
        serde_json::from_slice(
            &std::fs::read(cache.join(format!("refs/disk/{item}.json"))).unwrap(),
        )
        .unwrap()
    };
    let digest = |item: &str, stage: &str, output: &str| -> String {
        read_entry(&cache, &refs(item)[stage])["outputs"][output]["digest"]
            .as_str()
            .unwrap()
            .to_string()
    };
    // i0: a's blob truncated.
    let truncated = writable_blob(&cache, &digest("i0", "a", "r"));
    std::fs::write(&truncated, b"").unwrap();
    // i1: a file inside c's folder altered, in place (as an editor would).
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(blob_path(&cache, &digest("i1", "c", "d"))).unwrap())
            .unwrap();
    let inner = manifest["files"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["path"] == "id")
        .unwrap()["digest"]
        .as_str()
        .unwrap()
        .to_string();
    std::fs::write(writable_blob(&cache, &inner), b"tampered\n").unwrap();
    // i2: b's blob deleted.
    std::fs::remove_file(blob_path(&cache, &digest("i2", "b", "r"))).unwrap();
    // i3: d's entry overwritten with garbage.
    let key = refs("i3")["d"].clone();
    std::fs::write(
        cache.join(format!("actions/{}/{key}.json", &key[..2])),
        b"{\"key\": tru",
    )
    .unwrap();

    let verify = project.run(&["verify", "wf.toml"]);
    assert_eq!(verify.code(), 1);
    let report = verify.stdout();
    let truncated_name = truncated
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    assert!(
        report
            .lines()
            .any(|l| l.starts_with("corrupt blob: ") && l.ends_with(&truncated_name)),
        "{report}"
    );
    assert!(report.contains("stage `a` of item `i0`"), "{report}");
    assert!(
        report.contains("stage `c` of item `i1`: output `d`: file `id`"),
        "{report}"
    );
    assert!(
        report.contains("stage `b` of item `i2`: output `r`: blob"),
        "{report}"
    );
    assert!(report.contains("is missing"), "{report}");
    assert!(
        report.contains(&format!("bad entry {}", &key[..12])),
        "{report}"
    );
    assert!(report.contains("the entry is not valid JSON"), "{report}");

    let healed = project.run(&["run", "wf.toml", "--json"]).success();
    // Exactly the damaged stages rerun; what they feed has the same key.
    assert_eq!(healed.counts().0, 4, "{}", healed.stdout());
    project.run(&["verify", "wf.toml"]).success();
    assert_eq!(cached_outputs(&cache, "disk"), expected);

    // A stage that must run now reads the healed folder, not a stale copy of
    // the damaged one.
    let rerun = project
        .run(&["run", "wf.toml", "--json", "--set", "stage.d.params.v=2"])
        .success();
    assert_eq!(rerun.counts().0, 4);
    let outputs = cached_outputs(&cache, "disk");
    let folder = &expected[&("i1".to_string(), "c".to_string())];
    let want = [
        folder["d/s/n"].as_slice(),
        folder["d/id"].as_slice(),
        b"2\n",
    ]
    .concat();
    assert_eq!(
        String::from_utf8_lossy(&outputs[&("i1".to_string(), "d".to_string())]["r"]),
        String::from_utf8_lossy(&want),
        "stage d read the tampered folder"
    );
}
