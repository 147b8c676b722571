//! The pipeline's last three stages through the CLI: `workflows/pipeline.toml`
//! on the built-in chair with the offline backends, reduced with `--set` so
//! it takes seconds, from the mesh through `optimize` to the exported model
//! and the relit previews; then a rerun that runs nothing.

use std::path::{Path, PathBuf};

use crate::support::Project;

/// Settings that keep every stage small: one item, low resolutions, a few
/// iterations on small maps, one sample per pixel in the previews.
const REDUCED: [&str; 12] = [
    "stage.views.params.resolution=128",
    "stage.exemplars.params.size=64",
    "stage.optimize.params.resolution=64",
    "stage.optimize.params.map_size=32",
    "stage.optimize.params.material_iters=6",
    "stage.optimize.params.joint_iters=4",
    "stage.optimize.params.uv_scale_factors=[0.5, 1.0, 2.0]",
    "stage.optimize.params.uv_scale_trial_iters=2",
    "stage.export.params.size=32",
    "stage.relight.params.resolution=48",
    "stage.relight.params.size=32",
    "stage.relight.params.samples=1",
];

fn pipeline() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("workflows/pipeline.toml")
        .display()
        .to_string()
}

/// `--set` arguments: the project's cache and out folder and [`REDUCED`].
fn sets(project: &Project) -> Vec<String> {
    let mut args = Vec::new();
    for set in [
        format!("workflow.cache={}", project.path("cache").display()),
        format!("workflow.out={}", project.path("out").display()),
    ]
    .into_iter()
    .chain(REDUCED.map(String::from))
    {
        args.extend(["--set".to_string(), set]);
    }
    args
}

fn run_args(project: &Project) -> Vec<String> {
    let mut args = vec![
        "run".to_string(),
        pipeline(),
        "--json".into(),
        "--limit".into(),
        "1".into(),
    ];
    args.extend(sets(project));
    args
}

/// The path `show` prints for one output of one stage of the item.
fn output_path(project: &Project, item: &str, stage: &str, output: &str) -> PathBuf {
    let mut args = vec!["show".to_string(), pipeline()];
    args.extend(sets(project));
    args.extend(["--item", item, "--stage", stage].map(String::from));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let shown = project.run(&args).success();
    let stdout = shown.stdout();
    let line = stdout
        .lines()
        .find(|l| l.starts_with(output))
        .unwrap_or_else(|| panic!("`show` lists no `{output}`:\n{stdout}"));
    PathBuf::from(line.split('\t').nth(1).unwrap().trim())
}

fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read `{}`: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("`{}`: {e}", path.display()))
}

#[test]
fn the_pipeline_fits_exports_and_relights_the_chair_and_reruns_cached() {
    let project = Project::new();
    let args = run_args(&project);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let first = project.run(&args).success();
    let (ran, cached, failed, skipped) = first.counts();
    assert_eq!((cached, failed, skipped), (0, 0, 0), "{}", first.stdout());
    // exemplars, load, views, references, segment, align, agent, match,
    // optimize, export, relight.
    assert_eq!(ran, 11, "{}", first.stdout());

    let item = "chair";
    let fitted = output_path(&project, item, "optimize", "fitted");
    let doc = read_json(&fitted.join("fitted.json"));
    let parts = doc["parts"].as_array().expect("`parts` is a list");
    let names: Vec<&str> = parts.iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(names.len(), 3, "{names:?}");
    let selection = read_json(&output_path(&project, item, "views", "selection"));
    let mut fitted_parts = 0;
    for part in parts {
        let graph = part["graph"].as_str().unwrap();
        assert!(
            graph.starts_with("graphs/") && graph.ends_with(".toml"),
            "{part}"
        );
        assert!(fitted.join(graph).is_file(), "{part}");
        assert!(part["uv_scale"].as_f64().unwrap() > 0.0, "{part}");
        assert!(!part["material"].as_str().unwrap().is_empty(), "{part}");
        assert!(!part["category"].as_str().unwrap().is_empty(), "{part}");
        // The view is the one `views.select` assigned the part.
        let chosen = selection["parts"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == part["name"])
            .map(|p| p["view"].clone());
        if let Some(view) = part["view"].as_u64() {
            fitted_parts += 1;
            assert_eq!(chosen, Some(view.into()), "{part}");
            let psnr = part["fit_psnr"].as_f64().unwrap();
            assert!(psnr.is_finite() && psnr > 5.0, "{part}");
            assert!(fitted.join(format!("renders/view_{view}.png")).is_file());
            assert!(fitted.join(format!("renders/compare_{view}.png")).is_file());
        }
    }
    assert!(fitted_parts >= 2, "{doc:#}");
    let lights = doc["lights"].as_array().unwrap();
    assert_eq!(lights.len(), 5, "four walls and the top");
    for light in lights {
        let rgb = light["rgb"].as_array().unwrap();
        assert!(rgb.iter().all(|v| v.as_f64().unwrap() > 0.0), "{light}");
    }
    // The curve has every term for every iteration, and the fit kept an
    // iterate better than where it started.
    let curve = &doc["loss_curve"];
    let total: Vec<f64> = curve["total"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(total.len(), 10);
    for term in ["resized", "pixel", "stat", "gram"] {
        assert_eq!(curve[term].as_array().unwrap().len(), 10, "{term}");
    }
    let best = doc["best_iteration"].as_u64().unwrap() as usize;
    assert!(best > 0, "the fit never improved on its start: {total:?}");
    assert!(total[best] < total[0], "{total:?}");

    // Export and relight publish under out/<item>/.
    let out = project.path("out").join(item);
    for file in crate::support::EXPORT_FILES {
        assert!(out.join(file).is_file(), "out/{item}/{file}");
    }
    let gltf = read_json(&out.join("model.gltf"));
    assert_eq!(gltf["materials"].as_array().unwrap().len(), 3);
    for name in &names {
        for map in ["basecolor", "normal", "roughness", "metallic"] {
            let file = out.join(format!("maps/{name}_{map}.png"));
            let image = image::open(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            assert_eq!((image.width(), image.height()), (32, 32));
        }
    }
    let relit = std::fs::read_dir(out.join("relight"))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".png"))
        .count();
    // Three views under the sky and two point lights, and the contact sheet.
    assert_eq!(relit, 10);

    let again = project.run(&args).success();
    assert_eq!(again.counts(), (0, 11, 0, 0), "{}", again.stdout());
}
