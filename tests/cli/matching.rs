//! Matching on real meshes (issue 7): the seven Sweet Home 3D furniture models
//! through the synthetic services up to `materials.match`. Every part must get
//! an initial material from the library, and a rerun must be fully cached.
//! Views, exemplars, rectangles and categories are cut down so the run stays
//! well under a minute in the dev profile.

use super::support::{Project, sweethome3d};
use std::collections::HashMap;

/// The models and the object names the agent's prompt gets.
const MODELS: [(&str, &str); 7] = [
    ("armchair", "armchair"),
    ("bedWithTexture", "bed"),
    ("chairWithCushion", "chair with cushion"),
    ("lamp2", "lamp"),
    ("lbDesk", "desk"),
    ("table", "table"),
    ("winchesterArmchair", "winchester armchair"),
];

/// The categories rendered; the synthetic references draw their hidden
/// materials from the same library, so every part has a true material here.
const CATEGORIES: [&str; 4] = ["wood", "fabric", "metal", "plastic"];

const WORKFLOW: &str = r#"
[workflow]
name = "sh3d-match"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"

[services.diffusion]
protocol = "synthetic"

[services.matcher]
protocol = "synthetic"

[services.agent]
protocol = "mock"
mode = "oracle"

[stage.exemplars]
kind = "library.exemplars"
params = { size = 64, categories = ["wood", "fabric", "metal", "plastic"] }

[stage.load]
kind = "mesh.load"

[stage.views]
kind = "views.select"
inputs = { mesh = "load.mesh" }
params = { elevations = [30.0], azimuths = 4, resolution = 96, threshold = 20, white_samples = 1 }

[stage.references]
kind = "references.generate"
service = "diffusion"
inputs = { selection = "views.selection", views = "views.views", mesh = "load.mesh" }

[stage.segment]
kind = "masks.segment"
service = "matcher"
inputs = { selection = "views.selection", views = "views.views", references = "references.references", truth = "references.truth" }

[stage.align]
kind = "masks.align"
inputs = { selection = "views.selection", views = "views.views", segment = "segment.masks", references = "references.references" }

[stage.agent]
kind = "agent.classify"
service = "agent"
inputs = { masks = "align.masks", references = "references.references", exemplars = "exemplars.exemplars", truth = "references.truth" }

[stage.match]
kind = "materials.match"
inputs = { masks = "align.masks", references = "references.references", answers = "agent.answers", exemplars = "exemplars.exemplars" }
params = { rectangles = 1, scales = [16, 32, 64], work_size = 32 }
"#;

/// The JSON file of output `output` of `stage` (for `item`, or the run's).
fn shown(project: &Project, stage: &str, item: Option<&str>, output: &str) -> serde_json::Value {
    let mut args = vec!["show", "wf.toml", "--stage", stage];
    if let Some(item) = item {
        args.extend(["--item", item]);
    }
    let out = project.run(&args).success().stdout();
    let path = out
        .lines()
        .find_map(|l| l.strip_prefix(output)?.strip_prefix('\t'))
        .unwrap_or_else(|| panic!("`show` lists no `{output}` for {stage}:\n{out}"))
        .trim()
        .to_string();
    let path = if std::path::Path::new(&path).is_dir() {
        std::path::Path::new(&path).join("index.json")
    } else {
        path.into()
    };
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

#[test]
fn the_seven_furniture_models_get_an_initial_material_per_part_and_rerun_cached() {
    let project = Project::new();
    let mut manifest = String::new();
    for (model, object) in MODELS {
        let dir = sweethome3d().join(model);
        std::fs::create_dir_all(project.path(model)).unwrap();
        for file in std::fs::read_dir(&dir).unwrap() {
            let file = file.unwrap().path();
            std::fs::copy(&file, project.path(model).join(file.file_name().unwrap())).unwrap();
        }
        manifest.push_str(&format!(
            "{{\"id\": \"{model}\", \"mesh\": \"{model}/{model}.obj\", \"object\": \"{object}\", \"prompt\": \"a {object}\"}}\n"
        ));
    }
    project.file("items.jsonl", &manifest);
    project.file("wf.toml", WORKFLOW);

    // The exemplars once, then seven stages per item.
    let stages = 1 + 7 * MODELS.len() as u64;
    let first = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(first.counts(), (stages, 0, 0, 0), "{}", first.stdout());
    let again = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(again.counts(), (0, stages, 0, 0), "{}", again.stdout());

    let index = shown(&project, "exemplars", None, "exemplars");
    let index = index.as_array().unwrap();
    // Scales count tiles: a rectangle of 16, 32 or 64 pixels on an exemplar of
    // `tiles` tiles is reported as that many pixels of a one-tile exemplar.
    let tiles = index[0]["tiles"].as_u64().unwrap();
    assert!(index.iter().all(|m| m["tiles"] == tiles));
    let scales = [16, 32, 64].map(|s| s * tiles);
    let library: HashMap<String, String> = index
        .iter()
        .map(|m| {
            (
                m["name"].as_str().unwrap().to_string(),
                m["category"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert!(CATEGORIES.iter().all(|c| library.values().any(|v| v == c)));
    for (model, _) in MODELS {
        let mesh_parts = shown(&project, "views", Some(model), "selection")["parts"]
            .as_array()
            .unwrap()
            .len();
        let matches = shown(&project, "match", Some(model), "matches");
        let parts = matches["parts"].as_array().unwrap();
        assert_eq!(parts.len(), mesh_parts, "{model}: {matches:#}");
        for part in parts {
            let material = part["material"].as_str().unwrap_or_default();
            assert_eq!(
                library.get(material).map(String::as_str),
                part["category"].as_str(),
                "{model}: {part:#}"
            );
            if part["source"] == "unseen" {
                continue;
            }
            assert_eq!(part["source"], "matched", "{model}: {part:#}");
            assert!(
                part["loss"].as_f64().is_some_and(f64::is_finite),
                "{model}: {part:#}"
            );
            assert!(
                scales.contains(&part["scale"].as_u64().unwrap_or_default()),
                "{model}: {part:#}"
            );
            let candidates = part["candidates"].as_array().unwrap();
            assert_eq!(candidates[0]["material"], part["material"], "{part:#}");
        }
        // Every part the views show is matched, not skipped.
        let seen = parts.iter().filter(|p| p["source"] == "matched").count();
        assert!(seen > 0, "{model}: {matches:#}");
    }
}
