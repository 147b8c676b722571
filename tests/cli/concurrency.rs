//! Races on one cache: four processes on one workflow, two workflows sharing
//! their common stages, locks left by killed processes, and `gc` under a size
//! cap while another run reads. Every stage appends a line to an execution
//! log, so "computed once" is counted, not assumed; every wait has a deadline,
//! so a deadlock fails the test instead of hanging it.

use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant, SystemTime};

use crate::harness::{cached_outputs, dead_pid, hostname, scaled, wait_or_fail};
use crate::support::{Project, tree};

/// Two logged stages under workflow `name`, and optionally a third one of
/// its own, `own`, writing `text`.
fn logged_workflow(name: &str, log: &str, own: Option<&str>) -> String {
    let mut wf = format!(
        r#"
[workflow]
name = "{name}"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"

[stage.a]
kind = "command"
params = {{ argv = ["sh", "-c", "echo a {{item.id}} >> {{param.log}}; echo {{item.id}} > {{output.r}}"], outputs = ["r"], log = "{log}" }}

[stage.b]
kind = "command"
inputs = {{ x = "a.r" }}
params = {{ argv = ["sh", "-c", "echo b {{item.id}} >> {{param.log}}; sha256sum < {{input.x}} > {{output.r}}"], outputs = ["r"], log = "{log}" }}
"#
    );
    if let Some(text) = own {
        wf.push_str(&format!(
            r#"
[stage.own]
kind = "command"
inputs = {{ x = "b.r" }}
params = {{ argv = ["sh", "-c", "echo own-{text} {{item.id}} >> {{param.log}}; cat {{input.x}} > {{output.r}}; echo {text} >> {{output.r}}"], outputs = ["r"], log = "{log}" }}
"#
        ));
    }
    wf
}

fn spawn_run(project: &Project, workflow: &str) -> Child {
    project
        .command(&["run", workflow, "--json", "-j", "2"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for a `run --json` child; its summary, after checking it succeeded.
fn finished(mut child: Child, what: &str) -> serde_json::Value {
    wait_or_fail(&mut child, Duration::from_secs(180), what);
    let output = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{what} failed:\n{stderr}");
    serde_json::from_str(stdout.lines().last().unwrap_or(""))
        .unwrap_or_else(|err| panic!("{what}: no summary ({err}):\n{stdout}\n{stderr}"))
}

/// How often each line of the execution log occurs.
fn executions(project: &Project) -> BTreeMap<String, usize> {
    let text = std::fs::read_to_string(project.path("executions.log")).unwrap_or_default();
    let mut counts = BTreeMap::new();
    for line in text.lines() {
        *counts.entry(line.to_string()).or_insert(0) += 1;
    }
    counts
}

#[test]
fn four_processes_on_one_workflow_compute_each_key_once() {
    let items = scaled(40, 300);
    let project = Project::new();
    project.manifest("items.jsonl", items);
    let log = project.path("executions.log").display().to_string();
    project.file("wf.toml", &logged_workflow("four", &log, None));
    let children: Vec<Child> = (0..4).map(|_| spawn_run(&project, "wf.toml")).collect();
    let mut ran = 0;
    for (i, child) in children.into_iter().enumerate() {
        let summary = finished(child, &format!("process {i}"));
        assert_eq!(summary["failed"], 0, "{summary}");
        ran += summary["ran"].as_u64().unwrap();
    }
    let counts = executions(&project);
    let repeated: Vec<_> = counts.iter().filter(|(_, n)| **n > 1).collect();
    assert!(repeated.is_empty(), "computed more than once: {repeated:?}");
    assert_eq!(counts.len(), 2 * items, "every key computed");
    assert_eq!(ran as usize, 2 * items, "the processes' counts add up");
    eprintln!(
        "concurrency: 4 processes on one workflow and cache, {items} items, {} keys each computed once",
        counts.len()
    );
    project.run(&["verify", "wf.toml"]).success();
    let again = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(again.counts(), (0, 2 * items as u64, 0, 0));
    assert!(
        tree(&project.path("cache/locks")).is_empty(),
        "locks left behind"
    );
}

#[test]
fn two_workflows_share_one_cache_and_their_common_stages() {
    let items = scaled(30, 200);
    let project = Project::new();
    project.manifest("items.jsonl", items);
    let log = project.path("executions.log").display().to_string();
    project.file("one.toml", &logged_workflow("one", &log, Some("first")));
    project.file("two.toml", &logged_workflow("two", &log, Some("second")));
    let children = vec![
        spawn_run(&project, "one.toml"),
        spawn_run(&project, "two.toml"),
        spawn_run(&project, "one.toml"),
        spawn_run(&project, "two.toml"),
    ];
    let mut ran = 0;
    for (i, child) in children.into_iter().enumerate() {
        ran += finished(child, &format!("process {i}"))["ran"]
            .as_u64()
            .unwrap();
    }
    let counts = executions(&project);
    for i in 0..items {
        for stage in ["a", "b", "own-first", "own-second"] {
            let line = format!("{stage} i{i}");
            assert_eq!(
                counts.get(&line),
                Some(&1),
                "`{line}` ran {:?} times",
                counts.get(&line)
            );
        }
    }
    assert_eq!(ran as usize, 4 * items, "a and b once for both workflows");
    eprintln!(
        "concurrency: 2 workflows x 2 processes on one cache, {items} items, {} keys each computed once",
        counts.len()
    );
    project.run(&["verify", "one.toml"]).success();
    // A size cap of zero keeps what the latest run of either workflow needs.
    project
        .run(&["gc", "one.toml", "--max-size", "0"])
        .success();
    for wf in ["one.toml", "two.toml"] {
        let rerun = project.run(&["run", wf, "--json"]).success();
        assert_eq!(rerun.counts(), (0, 3 * items as u64, 0, 0), "{wf}");
    }
}

fn plant_lock(project: &Project, key: &str, holder: serde_json::Value, age: Duration) {
    let path = project.path(&format!("cache/locks/{key}.lock"));
    std::fs::write(&path, holder.to_string()).unwrap();
    let file = OpenOptions::new().append(true).open(&path).unwrap();
    file.set_modified(SystemTime::now() - age).unwrap();
}

#[test]
fn locks_of_dead_holders_are_broken_at_once() {
    let project = Project::new();
    project.manifest("items.jsonl", 1);
    let log = project.path("executions.log").display().to_string();
    project.file("wf.toml", &logged_workflow("stale", &log, None));
    project.run(&["run", "wf.toml", "--json"]).success();
    let refs: BTreeMap<String, String> =
        serde_json::from_slice(&std::fs::read(project.path("cache/refs/stale/i0.json")).unwrap())
            .unwrap();
    // Forget the results, and leave locks as a killed process would: one
    // whose pid is gone on this host, one from another host whose heartbeat
    // stopped long ago.
    std::fs::remove_dir_all(project.path("cache/actions")).unwrap();
    plant_lock(
        &project,
        &refs["a"],
        serde_json::json!({"host": hostname(), "pid": dead_pid(), "since": 0}),
        Duration::ZERO,
    );
    plant_lock(
        &project,
        &refs["b"],
        serde_json::json!({"host": "a-node-that-died", "pid": 1, "since": 0}),
        Duration::from_secs(600),
    );
    let started = Instant::now();
    let mut child = spawn_run(&project, "wf.toml");
    // The staleness limit for a silent lock is 60 s: well before it, the
    // run must have broken both locks by their evidence, not waited them out.
    wait_or_fail(
        &mut child,
        Duration::from_secs(45),
        "the run behind stale locks",
    );
    let summary = finished(child, "the run behind stale locks");
    assert_eq!(summary["ran"], 2, "{summary}");
    assert!(started.elapsed() < Duration::from_secs(45));
    assert!(tree(&project.path("cache/locks")).is_empty());
}

#[test]
fn a_lock_left_by_a_sigkilled_run_does_not_block_the_next() {
    let project = Project::new();
    project.manifest("items.jsonl", 1);
    project.file(
        "wf.toml",
        r#"
[workflow]
name = "killed"
cache = "cache"
[dataset]
kind = "manifest"
path = "items.jsonl"
[stage.slow]
kind = "command"
params = { argv = ["sh", "-c", "sleep 1; echo done > {output.r}"], outputs = ["r"] }
"#,
    );
    let mut child = project
        .command(&["run", "wf.toml", "-q"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    while tree(&project.path("cache/locks")).is_empty() {
        assert!(Instant::now() < deadline, "the run never took its lock");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert_eq!(
        tree(&project.path("cache/locks")).len(),
        1,
        "the lock outlives its holder"
    );
    let mut rerun = spawn_run(&project, "wf.toml");
    wait_or_fail(
        &mut rerun,
        Duration::from_secs(45),
        "the run after a SIGKILL",
    );
    let summary = finished(rerun, "the run after a SIGKILL");
    assert_eq!(summary["ran"], 1, "{summary}");
    project.run(&["verify", "wf.toml"]).success();
}

/// Sets the mtime of every file under `dir` `age` into the past, so `gc`'s
/// grace period for fresh blobs does not shield anything.
pub fn age_files(dir: &std::path::Path, age: Duration) {
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if path.is_dir() {
            age_files(&path, age);
        } else if let Ok(file) = OpenOptions::new().read(true).open(&path) {
            let _ = file.set_modified(SystemTime::now() - age);
        }
    }
}

#[test]
fn gc_under_a_size_cap_never_takes_what_a_running_reader_needs() {
    let items = scaled(20, 100);
    let project = Project::new();
    project.manifest("items.jsonl", items);
    let log = project.path("executions.log").display().to_string();
    project.file("wf.toml", &logged_workflow("gc", &log, Some("x")));
    // An older variant of the workflow leaves entries that only it needs...
    let old = "stage.own.params.argv=[\"sh\", \"-c\", \"echo own-old {item.id} >> {param.log}; cat {input.x} > {output.r}; echo old >> {output.r}\"]";
    project
        .run(&["run", "wf.toml", "--json", "--set", old])
        .success();
    // ...and the latest run is the one the reader repeats.
    project.run(&["run", "wf.toml", "--json"]).success();
    let expected = cached_outputs(&project.path("cache"), "gc");
    age_files(&project.path("cache/cas"), Duration::from_secs(7200));
    age_files(&project.path("cache/actions"), Duration::from_secs(7200));

    // gc rounds and reader runs overlap until each side has done at least
    // three: one gc before the readers start, or after they finish, would
    // prove nothing about running beside them.
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let stop = Arc::new(AtomicBool::new(false));
    let gc_rounds = Arc::new(AtomicUsize::new(0));
    let collector = {
        let (stop, gc_rounds) = (stop.clone(), gc_rounds.clone());
        let dir = project.dir.path().to_path_buf();
        std::thread::spawn(move || {
            let mut removed = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let out = std::process::Command::new(crate::support::BIN)
                    .args(["gc", "wf.toml", "--max-size", "0"])
                    .current_dir(&dir)
                    .output()
                    .unwrap();
                assert!(
                    out.status.success(),
                    "{}",
                    String::from_utf8_lossy(&out.stderr)
                );
                let text = String::from_utf8_lossy(&out.stdout);
                removed += text
                    .split("removed ")
                    .nth(1)
                    .and_then(|t| t.split(' ').next())
                    .and_then(|n| n.parse::<u64>().ok())
                    .unwrap_or(0);
                gc_rounds.fetch_add(1, Ordering::SeqCst);
            }
            removed
        })
    };
    let mut readers = 0;
    while readers < 3 || gc_rounds.load(Ordering::SeqCst) < 3 {
        assert!(
            readers < 500,
            "gc never finished a round beside the readers"
        );
        let reader = spawn_run(&project, "wf.toml");
        let summary = finished(reader, &format!("reader {readers}"));
        assert_eq!(
            summary["ran"], 0,
            "the reader lost cached work to gc: {summary}"
        );
        readers += 1;
    }
    stop.store(true, Ordering::Relaxed);
    let removed = collector.join().unwrap();
    eprintln!(
        "gc ran {} times beside {readers} reader runs, removing {removed} entries",
        gc_rounds.load(Ordering::SeqCst)
    );
    assert!(
        removed > 0,
        "gc had nothing to collect: the test proves nothing"
    );
    project.run(&["verify", "wf.toml"]).success();
    assert_eq!(cached_outputs(&project.path("cache"), "gc"), expected);
}
