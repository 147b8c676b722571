//! Kill anywhere, lose nothing: a 200-item workflow is killed with SIGKILL at
//! seeded random moments, resumed after each kill, and must end complete,
//! `verify`-clean and byte-identical to a run that was never interrupted.
//!
//! Counts: 10 kills by default (CI), 40 with `TEXPRO_FULL_STRESS=1`; the issue
//! asks for at least 20 in a row, which the full run does. The demo workflow
//! (reduced, see [`demo_args`]) gets the same treatment: 3 kills on one item
//! by default, 20 on all four with `TEXPRO_FULL_STRESS=1`.

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use texpro_flow::util::Rng;

use crate::harness::{cached_outputs, scaled};
use crate::support::{Project, tree};

const ITEMS: usize = 200;

/// Three stages per item: a file, a digest of it, and a folder with a
/// subfolder, so entries of both artefact kinds are interrupted.
const WORKFLOW: &str = r#"
[workflow]
name = "kill"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"

[stage.a]
kind = "command"
params = { argv = ["sh", "-c", "printf '%s\n%s\n' \"$0\" \"$1\" > {output.r}", "{item.id}", "{item.object}"], outputs = ["r"] }

[stage.b]
kind = "command"
inputs = { x = "a.r" }
params = { argv = ["sh", "-c", "sha256sum < {input.x} > {output.r}"], outputs = ["r"] }

[stage.c]
kind = "command"
inputs = { x = "b.r", y = "a.r" }
params = { argv = ["sh", "-c", "mkdir -p {output.d}/sub && cat {input.x} {input.y} > {output.d}/sub/both && wc -c < {input.y} > {output.d}/size"], outputs = ["d"], output_types = { d = "dir" } }
"#;

fn project() -> Project {
    let project = Project::new();
    project.manifest("items.jsonl", ITEMS);
    project.file("wf.toml", WORKFLOW);
    project
}

/// How a kill loop went.
#[derive(Debug, Default)]
struct KillStats {
    /// Kills that landed while the run was still going.
    kills: usize,
    /// Attempts that finished before their kill (not counted as kills):
    /// each had completed the work, and the loop started over from an empty
    /// cache and out folder.
    restarts: usize,
}

/// Starts `args` again and again, killing each with SIGKILL after a seeded
/// random delay, until `kills` kills landed on a running process. Delays are
/// drawn so that the kills together cover about the first half of
/// `full_run`, the time of an uninterrupted run.
///
/// An attempt that exits before its kill has completed the work (a run
/// ends only when nothing is left to do), and every attempt after it would
/// only read the cache; so the loop then empties the cache and the out
/// folder and goes on from nothing. That is rare by design, but a machine
/// busy with other tests can run a resumed run faster, relative to
/// `full_run`, than the uninterrupted run was. The loop always ends with a
/// kill, so what the caller checks next is a resume.
fn kill_loop(
    project: &Project,
    args: &[&str],
    kills: usize,
    full_run: Duration,
    seed: u64,
) -> KillStats {
    let mut rng = Rng::new(seed);
    let mut stats = KillStats::default();
    let window = (full_run.as_secs_f64() / kills as f64).max(0.05);
    let mut attempts = 0;
    while stats.kills < kills {
        attempts += 1;
        assert!(
            attempts <= 4 * kills,
            "only {} of {kills} kills landed in {attempts} attempts: the workflow finishes too fast",
            stats.kills
        );
        // From one worker to many: kills land in a single stage and amid
        // several stages writing at once.
        let jobs = [1, 2, 4, 8][rng.below(4) as usize].to_string();
        let mut full_args = args.to_vec();
        full_args.extend(["-q", "-j", jobs.as_str()]);
        let mut child = project
            .command(&full_args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let delay = Duration::from_secs_f64(0.005 + rng.next_f64() * window);
        std::thread::sleep(delay);
        if child.try_wait().unwrap().is_some() {
            stats.restarts += 1;
            for folder in ["cache", "out"] {
                let _ = std::fs::remove_dir_all(project.path(folder));
            }
            continue;
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        stats.kills += 1;
    }
    stats
}

#[test]
fn a_command_workflow_killed_at_random_moments_ends_complete_and_identical() {
    let kills = scaled(10, 40);
    let reference = project();
    let started = Instant::now();
    // Eight workers although CI has two cores: the run waits on fsync (of
    // each blob, entry and lock), not on the CPU, and eight overlap the
    // waits (8.6 s at `-j 2`, 3.3 s at `-j 8` on the 2-core dev machine).
    reference
        .run(&["run", "wf.toml", "--json", "-j", "8"])
        .success();
    let full_run = started.elapsed();
    let expected = cached_outputs(&reference.path("cache"), "kill");
    assert_eq!(expected.len(), ITEMS * 3);

    let project = project();
    let stats = kill_loop(&project, &["run", "wf.toml"], kills, full_run, 20_260_101);
    eprintln!(
        "kill harness: {} SIGKILLs survived ({} attempts finished first and started over), {ITEMS} items, uninterrupted run {:.2} s",
        stats.kills,
        stats.restarts,
        full_run.as_secs_f64()
    );

    let resumed = project
        .run(&["run", "wf.toml", "--json", "-j", "8"])
        .success();
    let (ran, cached, failed, skipped) = resumed.counts();
    assert_eq!((failed, skipped), (0, 0));
    assert_eq!(ran + cached, (ITEMS * 3) as u64);
    assert!(
        cached > 0 || stats.restarts > 0,
        "the interrupted runs left nothing usable behind"
    );
    let verify = project.run(&["verify", "wf.toml"]).success();
    assert!(verify.stdout().contains("clean"), "{}", verify.stdout());
    assert_eq!(
        cached_outputs(&project.path("cache"), "kill"),
        expected,
        "the resumed outputs differ from an uninterrupted run"
    );
    let again = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(again.counts(), (0, (ITEMS * 3) as u64, 0, 0));

    // What the kills left behind (temp files of interrupted writes, staging
    // folders, locks of dead processes, blobs no entry names) is garbage
    // that gc removes once it is old enough; the store stays complete.
    let leftovers = |what: &str| {
        tree(&project.path("cache"))
            .into_iter()
            .filter(|(path, _)| {
                let name = path.rsplit('/').next().unwrap_or("");
                name.starts_with(".tmp-") || path.starts_with("locks/")
            })
            .map(|(path, _)| path)
            .inspect(|path| eprintln!("{what}: {path}"))
            .count()
    };
    let before = leftovers("left by the kills");
    crate::concurrency::age_files(&project.path("cache"), Duration::from_secs(2 * 3600));
    project.run(&["gc", "wf.toml"]).success();
    assert_eq!(leftovers("kept by gc"), 0, "of {before} leftovers");
    project.run(&["verify", "wf.toml"]).success();
    let after_gc = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(after_gc.counts().0, 0, "gc removed something the run needs");
}

/// What the demo is reduced to by default, as `(stage, param=value)`: 128-pixel
/// views, 64-pixel exemplars, a match comparing the agent's first two
/// categories with two rectangles per scale (at its defaults the match alone
/// took 16 of the 18 seconds of one item), a short fit at a low resolution,
/// and small export and relight images. A setting is passed only when the
/// demo has its stage, so the list can name stages still being added.
const DEMO_REDUCTIONS: &[(&str, &str)] = &[
    ("views", "resolution=128"),
    ("exemplars", "size=64"),
    ("match", "max_categories=2"),
    ("match", "rectangles=2"),
    ("optimize", "resolution=64"),
    ("optimize", "map_size=32"),
    ("optimize", "material_iters=4"),
    ("optimize", "joint_iters=2"),
    ("export", "size=32"),
    ("relight", "resolution=48"),
    ("relight", "size=32"),
    ("relight", "samples=1"),
];

/// The run arguments of the demo workflow with its cache and out folder in
/// `project`, reduced by [`DEMO_REDUCTIONS`] so that a run takes seconds in
/// a debug build instead of many minutes. Every stage still runs on real
/// data. By default (CI) one item, the chair; under `TEXPRO_FULL_STRESS=1`
/// all four built-in items.
pub fn demo_args(demo: &Path, project: &Project) -> Vec<String> {
    let mut args = vec![
        "run".to_string(),
        demo.display().to_string(),
        "--set".into(),
        format!("workflow.cache={}", project.path("cache").display()),
        "--set".into(),
        format!("workflow.out={}", project.path("out").display()),
    ];
    let workflow =
        texpro_flow::workflow::Workflow::load(demo, &texpro_flow::workflow::Overrides::default())
            .unwrap_or_else(|err| panic!("the demo workflow does not load: {err}"));
    for (stage, setting) in DEMO_REDUCTIONS {
        if workflow.stages.iter().any(|s| s.name == *stage) {
            args.extend([
                "--set".to_string(),
                format!("stage.{stage}.params.{setting}"),
            ]);
        }
    }
    if !crate::harness::full_stress() {
        args.extend(["--limit", "1"].map(String::from));
    }
    args
}

/// The demo workflow, if it exists yet.
pub fn demo_workflow() -> Option<std::path::PathBuf> {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows/demo.toml");
    if demo.is_file() {
        Some(demo)
    } else {
        eprintln!("skipped: `workflows/demo.toml` does not exist yet");
        None
    }
}

/// The same for the demo workflow: fewer kills (its stages are heavier), the
/// same checks.
#[test]
fn the_demo_workflow_killed_at_random_moments_ends_complete_and_identical() {
    let Some(demo) = demo_workflow() else {
        return;
    };
    let kills = scaled(3, 20);
    let reference = Project::new();
    let args = demo_args(&demo, &reference);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let started = Instant::now();
    let mut json = args.clone();
    json.push("--json");
    reference.run(&json).success();
    let full_run = started.elapsed();
    let name = demo_name(&reference);
    let expected = cached_outputs(&reference.path("cache"), &name);

    let project = Project::new();
    let args = demo_args(&demo, &project);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let stats = kill_loop(&project, &args, kills, full_run, 7);
    eprintln!(
        "demo kill harness: {} SIGKILLs survived ({} attempts finished first and started over), uninterrupted run {:.1} s",
        stats.kills,
        stats.restarts,
        full_run.as_secs_f64()
    );
    let mut json = args.clone();
    json.push("--json");
    let resumed = project.run(&json).success();
    assert_eq!(resumed.counts().2, 0);
    let mut verify = vec!["verify"];
    verify.extend(&args[1..6]);
    let verify = project.run(&verify).success();
    assert!(verify.stdout().contains("clean"), "{}", verify.stdout());
    assert_eq!(cached_outputs(&project.path("cache"), &name), expected);
    assert_eq!(tree(&project.path("out")), tree(&reference.path("out")));
}

/// The workflow name the demo recorded its refs under.
fn demo_name(project: &Project) -> String {
    let refs = project.path("cache/refs");
    let names: Vec<String> = std::fs::read_dir(&refs)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    names[0].clone()
}
