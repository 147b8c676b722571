//! `texpro-flow eval run`: the table of a small demo run, checked against the
//! run's own ground truth, answers and matches read back with `show`.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::Value;

use crate::support::Project;

/// The demo reduced to one item, low resolutions and a small matching search
/// (seconds in a debug build), its cache and out in `project`.
fn demo_args(project: &Project) -> Vec<String> {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows/demo.toml");
    let mut args = vec![demo.display().to_string()];
    for set in [
        format!("workflow.cache={}", project.path("cache").display()),
        format!("workflow.out={}", project.path("out").display()),
        "dataset.limit=1".into(),
        "stage.views.params.resolution=128".into(),
        "stage.exemplars.params.size=64".into(),
        "stage.match.params.rectangles=2".into(),
        "stage.match.params.scales=[128]".into(),
        "stage.match.params.max_categories=2".into(),
        "stage.optimize.params.resolution=64".into(),
        "stage.optimize.params.map_size=32".into(),
        "stage.optimize.params.material_iters=6".into(),
        "stage.optimize.params.joint_iters=4".into(),
        "stage.optimize.params.uv_scale_factors=[0.5, 1.0, 2.0]".into(),
    ] {
        args.push("--set".into());
        args.push(set);
    }
    args
}

fn run(project: &Project, command: &[&str], args: &[String]) -> crate::support::Run {
    let mut all: Vec<&str> = command.to_vec();
    all.extend(args.iter().map(String::as_str));
    project.run(&all)
}

/// The path of a stage's output for `item`, through `show`.
fn shown_path(project: &Project, args: &[String], item: &str, stage: &str, output: &str) -> String {
    let mut all = vec!["show".to_string()];
    all.extend(args.iter().cloned());
    all.extend(["--item", item, "--stage", stage, "--json"].map(String::from));
    let all: Vec<&str> = all.iter().map(String::as_str).collect();
    let show = project.run(&all).success();
    let doc: Value = serde_json::from_str(show.stdout().trim()).unwrap();
    doc["outputs"][output].as_str().unwrap().to_string()
}

/// A stage's JSON output for `item`.
fn shown(project: &Project, args: &[String], item: &str, stage: &str, output: &str) -> Value {
    let path = shown_path(project, args, item, stage, output);
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn eval_scores_a_demo_run_against_its_ground_truth() {
    let project = Project::new();
    let args = demo_args(&project);
    let before = run(&project, &["eval", "run"], &args).success();
    assert!(
        before.stdout().contains("has not run"),
        "before the run nothing is evaluated: {}",
        before.stdout()
    );
    run(&project, &["run", "--json", "--until", "optimize"], &args).success();
    let eval = run(
        &project,
        &["eval", "run", "--resolution", "48", "--samples", "1"],
        &args,
    )
    .success();
    let stdout = eval.stdout();

    let csv = std::fs::read_to_string(project.path("out/eval.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(
        header[..9],
        [
            "item",
            "part",
            "category_top1",
            "category_top3",
            "material_top1",
            "fit_psnr",
            "relit_psnr",
            "start_relit_psnr",
            "relit_gain"
        ]
    );
    let rows: Vec<BTreeMap<&str, &str>> = lines
        .map(|line| header.iter().copied().zip(line.split(',')).collect())
        .collect();
    let (mean, parts) = rows.split_last().unwrap();
    assert_eq!(mean["item"], "mean");

    let item = parts[0]["item"];
    let truth = shown(&project, &args, item, "references", "truth");
    assert_eq!(truth["backend"], "synthetic");
    let answers = shown(&project, &args, item, "agent", "answers");
    let matches = shown(&project, &args, item, "match", "matches");
    let hidden = truth["parts"].as_array().unwrap();
    assert_eq!(parts.len(), hidden.len(), "one row per part:\n{csv}");
    let mut material_hits = 0;
    for (row, hidden) in parts.iter().zip(hidden) {
        let part = row["part"];
        assert_eq!(part, hidden["part"]);
        let ranked = answers["parts"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == part)
            .unwrap()["categories"]
            .clone();
        let top1 = ranked[0] == hidden["category"];
        let top3 = ranked
            .as_array()
            .unwrap()
            .iter()
            .take(3)
            .any(|c| *c == hidden["category"]);
        assert_eq!(row["category_top1"], if top1 { "1" } else { "0" }, "{part}");
        assert_eq!(row["category_top3"], if top3 { "1" } else { "0" }, "{part}");
        let matched = matches["parts"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == part)
            .unwrap()["material"]
            .clone();
        let hit = matched == hidden["material"];
        material_hits += usize::from(hit);
        assert_eq!(row["material_top1"], if hit { "1" } else { "0" }, "{part}");
        assert_eq!(row["true_material"], hidden["material"].as_str().unwrap());
    }
    let rate: f64 = mean["material_top1"].parse().unwrap();
    assert!((rate - material_hits as f64 / parts.len() as f64).abs() < 1e-4);
    // The demo's agent is the oracle, and says so.
    assert_eq!(mean["category_top1"], "1.0000");
    assert!(stdout.contains("`mock` oracle"), "{stdout}");

    let has_optimize = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows/pipeline.toml"),
    )
    .unwrap()
    .contains("materials.optimize");
    if has_optimize {
        // fit_psnr is the fit's own record; relit_psnr a finite PSNR of every
        // part the held-out views see.
        let dir = shown_path(&project, &args, item, "optimize", "fitted");
        let fitted: Value =
            serde_json::from_slice(&std::fs::read(Path::new(&dir).join("fitted.json")).unwrap())
                .unwrap();
        for row in parts {
            let recorded = fitted["parts"]
                .as_array()
                .unwrap()
                .iter()
                .find(|p| p["name"] == row["part"])
                .unwrap()["fit_psnr"]
                .as_f64()
                .unwrap();
            let listed: f64 = row["fit_psnr"].parse().unwrap();
            assert!(
                (listed - recorded).abs() < 1e-3,
                "{}: {listed} vs {recorded}",
                row["part"]
            );
            let relit: f64 = row["relit_psnr"].parse().unwrap();
            assert!(
                relit.is_finite() && relit > 5.0,
                "{}: relit {relit}",
                row["part"]
            );
            // The unfitted start is scored beside the fit, and the gain is
            // the difference of the two.
            let start: f64 = row["start_relit_psnr"].parse().unwrap();
            let gain: f64 = row["relit_gain"].parse().unwrap();
            assert!(
                start.is_finite() && start > 5.0,
                "{}: start {start}",
                row["part"]
            );
            assert!((gain - (relit - start)).abs() < 1e-3, "{}", row["part"]);
        }
    } else {
        // Without a fit, its columns are empty and the table says why.
        assert!(
            parts
                .iter()
                .all(|r| r["fit_psnr"].is_empty() && r["relit_psnr"].is_empty())
        );
        assert!(stdout.contains("no `materials.optimize` stage"), "{stdout}");
        let table_row = stdout
            .lines()
            .find(|l| l.starts_with(item) && l.contains(parts[0]["part"]))
            .unwrap();
        assert!(
            table_row.split_whitespace().filter(|w| *w == "-").count() >= 2,
            "{table_row}"
        );
    }
}

/// References from a real diffusion server (a stand-in A1111) carry no ground
/// truth: the table has no numbers and says why.
#[test]
fn eval_of_a_real_service_run_invents_nothing() {
    use crate::fake_a1111::{FakeA1111, image_answer, references_workflow, write_views};
    let server = FakeA1111::start(|seen| image_answer(seen, &serde_json::json!({})));
    let project = Project::new();
    write_views(&project.path("fixture"), None);
    project.file(
        "items.jsonl",
        "{\"id\": \"chair\", \"prompt\": \"a chair\"}\n",
    );
    project.file(
        "wf.toml",
        &references_workflow(&project.path("fixture"), &server.url, None),
    );
    project.run(&["run", "wf.toml"]).success();
    let eval = project
        .run(&["eval", "run", "wf.toml", "--csv", "table.csv"])
        .success();
    let stdout = eval.stdout();
    assert!(stdout.contains("real diffusion service"), "{stdout}");
    let csv = std::fs::read_to_string(project.path("table.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 2, "header and an empty mean row: {csv}");
    assert_eq!(lines[1], "mean,,,,,,,,,,,,");
}

/// With the fit switched off, the exported material is the start itself, so
/// the baseline column must score exactly what the fitted column scores: the
/// start is rebuilt from the run's records, not from a second run.
#[test]
fn eval_scores_the_unfitted_start_as_the_fit_when_nothing_is_fitted() {
    let project = Project::new();
    let mut args = demo_args(&project);
    for set in [
        "stage.optimize.params.material_iters=0",
        "stage.optimize.params.joint_iters=0",
        "stage.optimize.params.uv_scale_factors=[]",
        "stage.optimize.params.placement_steps=0",
    ] {
        args.push("--set".into());
        args.push(set.into());
    }
    run(&project, &["run", "--until", "optimize"], &args).success();
    run(
        &project,
        &["eval", "run", "--resolution", "48", "--samples", "1"],
        &args,
    )
    .success();
    let csv = std::fs::read_to_string(project.path("out/eval.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (relit, start) = (column("relit_psnr"), column("start_relit_psnr"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert!(rows.len() > 1, "{csv}");
    for row in &rows {
        let (a, b): (f64, f64) = (row[relit].parse().unwrap(), row[start].parse().unwrap());
        assert!(
            (a - b).abs() < 0.01,
            "{}: fitted {a} vs start {b}\n{csv}",
            row[1]
        );
    }
}

#[test]
fn recover_names_an_unknown_fit_setting() {
    let project = Project::new();
    let mesh = crate::support::sweethome3d().join("table/table.obj");
    let mesh = mesh.display().to_string();
    let run = project.run(&[
        "eval",
        "recover",
        "--mesh",
        &mesh,
        "--fit",
        "prior.wieght=1",
    ]);
    assert_eq!(run.code(), 2, "{}", run.stderr());
    let stderr = run.stderr();
    assert!(
        stderr.contains("--fit") && stderr.contains("wieght"),
        "{stderr}"
    );
}
