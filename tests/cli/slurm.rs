//! `texpro-flow slurm`: job-array scripts whose tasks shard a run over one
//! shared cache, their submission through `sbatch`, and progress across shards.
//!
//! Most tests run the written scripts with `bash`, setting the variables Slurm
//! would set, and put a stand-in `sbatch` on `PATH`; the last one submits to a
//! real single-node cluster (`.ci/slurm-setup.sh`) when `TEXPRO_SLURM=1`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use crate::support::{BIN, Project, Run};

const ITEMS: usize = 40;
const TASKS: usize = 4;
/// The item whose `each` stage waits for the gate file, so a test can look at
/// `status` while the array is still running.
const HELD: &str = "i7";
/// A tag full of what a shell would expand, split or stop at.
const TRICKY_TAG: &str = "it's \"quoted\" $HOME `id`; & | > <";

/// `shared` reads no item field, so all items share its key: it must be
/// computed once across every shard. `each` logs every execution outside the
/// cache and holds [`HELD`] until the gate file exists.
fn array_project(hold: bool) -> Project {
    let project = Project::new();
    project.manifest("items.jsonl", ITEMS);
    let path = |name: &str| {
        serde_json::to_string(&project.path(name).display().to_string()).expect("json")
    };
    let each_script = serde_json::to_string(
        "if [ \"$1\" = \"$6\" ]; then while [ ! -e \"$5\" ]; do sleep 0.02; done; fi; \
         echo \"$1\" >> \"$4\"; printf '%s %s\\n' \"$1\" \"$2\" > \"$3\"",
    )
    .expect("json");
    let workflow = format!(
        r#"
[workflow]
name = "t"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"

[stage.shared]
kind = "command"
params = {{ argv = ["sh", "-c", "echo computed >> \"$1\"; echo same > \"$2\"", "sh", "{{param.log}}", "{{output.r}}"], outputs = ["r"], log = {shared_log} }}

[stage.each]
kind = "command"
inputs = {{ s = "shared.r" }}
params = {{ argv = ["sh", "-c", {each_script}, "sh", "{{item.id}}", "{{param.tag}}", "{{output.r}}", "{{param.log}}", "{{param.gate}}", "{{param.hold}}"], outputs = ["r"], tag = "plain", log = {each_log}, gate = {gate}, hold = "{held}" }}
"#,
        shared_log = path("shared.log"),
        each_log = path("each.log"),
        gate = path("gate"),
        held = if hold { HELD } else { "-" },
    );
    project.file("wf.toml", &workflow);
    project
}

fn set_tag() -> String {
    format!("stage.each.params.tag={TRICKY_TAG}")
}

fn lines(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .map(str::to_string)
        .collect()
}

/// Every item ran `each` exactly once and `shared` ran once in all.
#[track_caller]
fn assert_each_item_once(project: &Project) {
    let mut ran = lines(&project.path("each.log"));
    ran.sort();
    let mut expected: Vec<String> = (0..ITEMS).map(|i| format!("i{i}")).collect();
    expected.sort();
    assert_eq!(ran, expected, "each item must run `each` exactly once");
    assert_eq!(
        lines(&project.path("shared.log")),
        ["computed"],
        "`shared` has one key for all items: computed once across shards"
    );
}

fn status(project: &Project) -> serde_json::Value {
    let run = project.run(&["status", "wf.toml", "--json"]).success();
    serde_json::from_str(run.stdout().trim()).expect("status --json prints JSON")
}

fn stage_count(status: &serde_json::Value, stage: &str, what: &str) -> u64 {
    status["stages"][stage][what].as_u64().unwrap_or(0)
}

/// How long `status` must stay the same before [`check_status_mid_run`]
/// reads it as the held item waiting alone.
const SETTLED: Duration = Duration::from_millis(1500);

/// Items of the other shards than the held item's: they can all finish while
/// it waits.
fn items_beside_the_held_shard() -> u64 {
    let held = texpro_flow::exec::shard_of(HELD, TASKS);
    (0..ITEMS)
        .filter(|i| texpro_flow::exec::shard_of(&format!("i{i}"), TASKS) != held)
        .count() as u64
}

/// Polls `status` until the held item is the only `each` still running, the
/// other shards are done and nothing has moved for [`SETTLED`] (a task may run
/// items side by side, so the held shard's other items can still be passing
/// through `running` one after another); checks what it shows then, and opens
/// the gate.
fn check_status_mid_run(project: &Project, deadline: Duration, alive: &mut dyn FnMut() -> bool) {
    let beside = items_beside_the_held_shard();
    let start = Instant::now();
    let mut settled: Option<(u64, Instant)> = None;
    let seen = loop {
        let now = status(project);
        let done = stage_count(&now, "each", "done");
        if stage_count(&now, "each", "running") == 1 && done >= beside {
            match settled {
                Some((before, since)) if before == done => {
                    if since.elapsed() >= SETTLED {
                        break now;
                    }
                }
                _ => settled = Some((done, Instant::now())),
            }
        } else {
            settled = None;
        }
        assert!(
            start.elapsed() < deadline,
            "status never showed the held item running beside {beside} done items: {now}"
        );
        assert!(alive(), "the array ended before the gate opened: {now}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(seen["runs"], TASKS as u64, "one ledger per shard: {seen}");
    assert!(
        stage_count(&seen, "each", "done") < ITEMS as u64,
        "the held shard is not done: {seen}"
    );
    assert_eq!(stage_count(&seen, "each", "failed"), 0, "{seen}");
    let table = project.run(&["status", "wf.toml"]).success().stdout();
    let row = table
        .lines()
        .find(|l| l.trim_start().starts_with("each "))
        .unwrap_or_default()
        .to_string();
    let cells: Vec<&str> = row.split_whitespace().collect();
    assert_eq!(cells.get(2), Some(&"1"), "one `each` running: {table}");
    std::fs::write(project.path("gate"), b"open").expect("gate");
}

fn ledgers(project: &Project) -> BTreeSet<PathBuf> {
    std::fs::read_dir(project.path("cache/runs/t"))
        .map(|dir| dir.flatten().map(|e| e.path()).collect())
        .unwrap_or_default()
}

/// The events of ledgers that are not in `before`: there must be one per
/// shard, and every event must be `cached`.
#[track_caller]
fn assert_only_cached_since(project: &Project, before: &BTreeSet<PathBuf>) {
    let new: Vec<PathBuf> = ledgers(project).difference(before).cloned().collect();
    assert_eq!(new.len(), TASKS, "one new ledger per shard: {new:?}");
    let mut cached = 0;
    for ledger in &new {
        for line in lines(ledger) {
            let event: serde_json::Value = serde_json::from_str(&line).expect("ledger JSON");
            assert_eq!(
                event["event"], "cached",
                "a resubmission ran something: {line}"
            );
            cached += 1;
        }
    }
    assert_eq!(cached, 2 * ITEMS, "both stages of every item, cached");
}

fn slurm_json(run: &Run) -> serde_json::Value {
    serde_json::from_str(run.stdout().trim()).unwrap_or_else(|err| {
        panic!(
            "`slurm --json` printed no JSON ({err}):\n{}\n{}",
            run.stdout(),
            run.stderr()
        )
    })
}

/// Runs task `index` of an array script as Slurm would.
fn spawn_task(project: &Project, script: &str, index: usize) -> Child {
    Command::new("bash")
        .arg(script)
        .env("SLURM_ARRAY_TASK_ID", index.to_string())
        .env("SLURM_CPUS_PER_TASK", "2")
        .current_dir(project.dir.path())
        .spawn()
        .expect("bash runs")
}

fn wait_all(children: &mut [Child], deadline: Duration) {
    let start = Instant::now();
    for child in children.iter_mut() {
        loop {
            if let Some(status) = child.try_wait().expect("wait") {
                assert!(status.success(), "a task failed: {status}");
                break;
            }
            if start.elapsed() > deadline {
                for child in children.iter_mut() {
                    let _ = child.kill();
                }
                panic!("the tasks did not finish within {deadline:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

#[test]
fn array_tasks_shard_the_items_over_one_cache() {
    let project = array_project(true);
    let tag = set_tag();
    let written = project
        .run(&["slurm", "wf.toml", "--array", "4", "--json", "--set", &tag])
        .success();
    let script = slurm_json(&written)["array_script"]
        .as_str()
        .expect("array_script")
        .to_string();
    let text = std::fs::read_to_string(&script).expect("the script exists");
    assert!(text.contains("#SBATCH --array=0-3\n"), "{text}");
    assert!(
        text.contains(&format!("exec {BIN} run ")),
        "absolute binary: {text}"
    );

    let mut tasks: Vec<Child> = (0..TASKS)
        .map(|i| spawn_task(&project, &script, i))
        .collect();
    check_status_mid_run(&project, Duration::from_secs(60), &mut || {
        tasks
            .iter_mut()
            .any(|t| t.try_wait().ok().flatten().is_none())
    });
    wait_all(&mut tasks, Duration::from_secs(60));
    assert_each_item_once(&project);

    // The tricky tag reached the command unchanged through the script's quoting.
    let shown = project
        .run(&[
            "show", "wf.toml", "--item", "i3", "--stage", "each", "--json", "--set", &tag,
        ])
        .success();
    let output =
        serde_json::from_str::<serde_json::Value>(shown.stdout().trim()).unwrap()["outputs"]["r"]
            .as_str()
            .unwrap()
            .to_string();
    assert_eq!(
        std::fs::read_to_string(output).unwrap(),
        format!("i3 {TRICKY_TAG}\n")
    );

    let before = ledgers(&project);
    let mut again: Vec<Child> = (0..TASKS)
        .map(|i| spawn_task(&project, &script, i))
        .collect();
    wait_all(&mut again, Duration::from_secs(60));
    assert_only_cached_since(&project, &before);
    assert_each_item_once(&project);
}

/// A stand-in `sbatch` that records its arguments and prints job ids 101,
/// 102, ...; with `fail_after`, the call after that many fails as a real one
/// does on a bad option.
fn fake_sbatch(project: &Project, fail_after: Option<usize>) -> String {
    let fail = match fail_after {
        Some(n) => format!(
            "if [ \"$n\" -gt {n} ]; then echo 'sbatch: error: invalid partition specified: nope' >&2; exit 1; fi\n"
        ),
        None => String::new(),
    };
    project.file(
        "bin/sbatch",
        &format!(
            "#!/bin/sh\nprintf '%s\\n' \"$*\" >> \"$(dirname \"$0\")/calls\"\n\
             n=$(wc -l < \"$(dirname \"$0\")/calls\")\n{fail}echo \"$((100 + n));fakecluster\"\n"
        ),
    );
    let sbatch = project.path("bin/sbatch");
    Command::new("chmod")
        .arg("+x")
        .arg(&sbatch)
        .status()
        .expect("chmod");
    format!(
        "{}:{}",
        project.path("bin").display(),
        std::env::var("PATH").unwrap_or_default()
    )
}

#[test]
fn submit_queues_the_array_then_a_report_after_it() {
    let project = array_project(false);
    let path = fake_sbatch(&project, None);
    let run = Run {
        output: project
            .command(&["slurm", "wf.toml", "--array", "4", "--submit", "--json"])
            .env("PATH", &path)
            .output()
            .unwrap(),
    }
    .success();
    let json = slurm_json(&run);
    assert_eq!(json["array_job"], "101");
    assert_eq!(json["report_job"], "102");
    let array = json["array_script"].as_str().unwrap();
    let report_script = json["report_script"].as_str().unwrap();
    let report = project.path("cache/slurm/t-report-101.txt");
    assert_eq!(json["report"].as_str(), report.to_str());
    assert_eq!(
        lines(&project.path("bin/calls")),
        [
            format!("--parsable {array}"),
            format!("--parsable --dependency=afterany:101 {report_script} 101"),
        ]
    );

    // What the cluster would then do: the tasks, then the report job.
    let mut tasks: Vec<Child> = (0..TASKS).map(|i| spawn_task(&project, array, i)).collect();
    wait_all(&mut tasks, Duration::from_secs(60));
    let status = Command::new("bash")
        .args([report_script, "101"])
        .current_dir(project.dir.path())
        .output()
        .unwrap();
    assert!(status.status.success(), "{status:?}");
    let written = std::fs::read_to_string(&report).expect("the report job's output");
    assert!(written.contains("index.html (40 items"), "{written}");
    let page =
        std::fs::read_to_string(project.path("out/report/index.html")).expect("the HTML report");
    assert!(
        page.contains("<th>runs recorded</th><td>4</td>"),
        "the report sees all four shards' ledgers"
    );
    assert_each_item_once(&project);
}

#[test]
fn submission_errors_name_the_command() {
    let project = array_project(false);
    let empty = project.path("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let missing = project
        .command(&["slurm", "wf.toml", "--array", "2", "--submit"])
        .env("PATH", &empty)
        .output()
        .unwrap();
    let missing = Run { output: missing };
    assert_eq!(missing.code(), 1, "{}", missing.stderr());
    assert!(
        missing.stderr().contains("`sbatch` not found on PATH"),
        "{}",
        missing.stderr()
    );

    let path = fake_sbatch(&project, Some(0));
    let failed = Run {
        output: project
            .command(&["slurm", "wf.toml", "--array", "2", "--submit"])
            .env("PATH", &path)
            .output()
            .unwrap(),
    };
    assert_eq!(failed.code(), 1);
    let stderr = failed.stderr();
    assert!(
        stderr.starts_with("error: `sbatch --parsable ")
            && stderr.contains(
                ".sbatch` failed (exit status: 1): sbatch: error: invalid partition specified: nope"
            ),
        "{stderr}"
    );

    std::fs::remove_file(project.path("bin/calls")).unwrap();
    let path = fake_sbatch(&project, Some(1));
    let half = Run {
        output: project
            .command(&["slurm", "wf.toml", "--array", "2", "--submit"])
            .env("PATH", &path)
            .output()
            .unwrap(),
    };
    assert_eq!(half.code(), 1);
    assert!(
        half.stderr()
            .contains("array job 101 was submitted, but its report job was not: `sbatch --parsable --dependency=afterany:101 "),
        "{}",
        half.stderr()
    );

    let bad = project.run(&["slurm", "wf.toml", "--array", "2", "--partition", "a b"]);
    assert_eq!(bad.code(), 2);
    assert!(
        bad.stderr()
            .contains("`--partition` value `a b` must hold no whitespace"),
        "{}",
        bad.stderr()
    );
    let zero = project.run(&["slurm", "wf.toml", "--array", "0"]);
    assert_eq!(zero.code(), 2, "{}", zero.stderr());
}

/// Why the real-cluster test cannot run here, or `None` when it can.
fn no_cluster() -> Option<String> {
    if std::env::var("TEXPRO_SLURM").as_deref() == Ok("1") {
        return None;
    }
    let why = std::env::var("TEXPRO_SLURM_WHY").unwrap_or_default();
    Some(if why.is_empty() {
        "TEXPRO_SLURM is not 1 (`.ci/run` sets it after `.ci/slurm-setup.sh` starts a cluster)"
            .to_string()
    } else {
        format!("Slurm could not be started: {why}")
    })
}

fn squeue_lists(jobs: &str) -> bool {
    Command::new("squeue")
        .args(["-h", "-o", "%i %T", "-j", jobs])
        .output()
        .is_ok_and(|o| o.status.success() && !o.stdout.iter().all(u8::is_ascii_whitespace))
}

fn wait_for_jobs(jobs: &str, deadline: Duration) {
    let start = Instant::now();
    while squeue_lists(jobs) {
        assert!(
            start.elapsed() < deadline,
            "jobs {jobs} still queued after {deadline:?}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn job_state(job: &str) -> String {
    let output = Command::new("scontrol")
        .args(["show", "job", job])
        .output()
        .expect("scontrol runs");
    let text = String::from_utf8_lossy(&output.stdout);
    text.split_whitespace()
        .find_map(|w| w.strip_prefix("JobState="))
        .unwrap_or("UNKNOWN")
        .to_string()
}

fn submit_real(project: &Project) -> (String, String, PathBuf) {
    let run = project
        .run(&[
            "slurm", "wf.toml", "--array", "4", "--cpus", "1", "--submit", "--json",
        ])
        .success();
    let json = slurm_json(&run);
    let id = |k: &str| json[k].as_str().expect("job id").to_string();
    (
        id("array_job"),
        id("report_job"),
        PathBuf::from(json["report"].as_str().expect("report")),
    )
}

#[test]
fn a_real_slurm_array_completes_every_item_once_and_a_resubmission_runs_nothing() {
    if let Some(why) = no_cluster() {
        eprintln!("SKIPPED the real-Slurm test: {why}");
        return;
    }
    let project = array_project(true);
    let (array, report_job, report) = submit_real(&project);
    let jobs = format!("{array},{report_job}");
    check_status_mid_run(&project, Duration::from_secs(120), &mut || {
        squeue_lists(&array)
    });
    wait_for_jobs(&jobs, Duration::from_secs(180));
    assert_eq!(job_state(&report_job), "COMPLETED");
    assert_each_item_once(&project);
    let written = std::fs::read_to_string(&report).expect("the report job wrote its file");
    assert!(written.contains("index.html (40 items"), "{written}");
    let page =
        std::fs::read_to_string(project.path("out/report/index.html")).expect("the HTML report");
    assert!(
        page.contains("<th>runs recorded</th><td>4</td>"),
        "the report sees all four shards' ledgers"
    );
    for index in 0..TASKS {
        let log = project.path(&format!("cache/slurm/logs/texpro-t-{array}_{index}.out"));
        assert!(log.exists(), "no task log `{}`", log.display());
    }

    let before = ledgers(&project);
    let (again, again_report, _) = submit_real(&project);
    wait_for_jobs(&format!("{again},{again_report}"), Duration::from_secs(180));
    assert_only_cached_since(&project, &before);
    assert_each_item_once(&project);
}

/// Four shards started together all need the per-run `exemplars` stage: one
/// computes it under its key's lock, the other three wait and read its entry.
#[test]
fn a_per_run_stage_is_computed_once_across_concurrent_shards() {
    let project = Project::new();
    project.manifest("items.jsonl", 8);
    project.file(
        "wf.toml",
        r#"
[workflow]
name = "t"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"

[stage.exemplars]
kind = "library.exemplars"
params = { size = 16, categories = ["bricks"] }

[stage.each]
kind = "command"
params = { argv = ["sh", "-c", "echo {item.id} > {output.r}"], outputs = ["r"] }
"#,
    );
    let mut shards: Vec<Child> = (0..TASKS)
        .map(|i| {
            project
                .command(&["run", "wf.toml", "-q", "--shard", &format!("{i}/{TASKS}")])
                .spawn()
                .expect("the binary runs")
        })
        .collect();
    wait_all(&mut shards, Duration::from_secs(60));
    let mut events = Vec::new();
    for ledger in ledgers(&project) {
        for line in lines(&ledger) {
            let event: serde_json::Value = serde_json::from_str(&line).expect("ledger JSON");
            if event["stage"] == "exemplars" && event["event"] != "started" {
                events.push(event["event"].as_str().unwrap_or("").to_string());
            }
        }
    }
    events.sort();
    assert_eq!(events, ["cached", "cached", "cached", "ran"]);
}
