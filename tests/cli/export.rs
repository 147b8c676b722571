//! The exported model as other tools see it: the Khronos glTF validator finds
//! no errors in `model.gltf` and `model.glb`, and `texpro-flow materials
//! render graphs/<part>.toml` gives back the exported maps.

use std::path::{Path, PathBuf};
use std::process::Command;

use texpro_flow::export::fitted::FittedModel;
use texpro_flow::export::{ExportOptions, ExportReport, Formats, export_model};
use texpro_flow::geometry::{LoadOptions, load};
use texpro_flow::material::library::Library;

use crate::support::{BIN, sweethome3d};

/// Exports the Sweet Home 3D table (wood top, metal feet) at `size`.
fn export_table(dir: &Path, size: usize) -> ExportReport {
    let (mesh, _) = load(
        &sweethome3d().join("table/table.obj"),
        &LoadOptions::default(),
    )
    .unwrap();
    let lib = Library::embedded().unwrap();
    let fitted = dir.join("fitted");
    std::fs::create_dir_all(fitted.join("graphs")).unwrap();
    let mut parts = Vec::new();
    for (part, material, scale) in [
        ("TableTop", "walnut", 2.0),
        ("TableFeet", "brushed_steel", 1.0),
    ] {
        let file = format!("graphs/{part}.toml");
        std::fs::write(
            fitted.join(&file),
            lib.get(material).unwrap().graph.to_toml(),
        )
        .unwrap();
        parts.push(serde_json::json!({"name": part, "material": material, "graph": file, "uv_scale": scale}));
    }
    std::fs::write(
        fitted.join("fitted.json"),
        serde_json::json!({ "parts": parts }).to_string(),
    )
    .unwrap();
    let model = FittedModel::read(&fitted).unwrap();
    let options = ExportOptions {
        size,
        formats: Formats::parse(&["gltf", "glb", "obj"]).unwrap(),
        name: "table".into(),
    };
    export_model(&mesh, &model, &options, &dir.join("out")).unwrap()
}

#[test]
fn rendering_an_exported_graph_gives_the_exported_maps() {
    let dir = tempfile::tempdir().unwrap();
    let size = 40;
    let report = export_table(dir.path(), size);
    let out = dir.path().join("out");
    for part in &report.parts {
        let rendered = dir.path().join("render").join(&part.stem);
        let run = Command::new(BIN)
            .args([
                "materials",
                "render",
                &part.graph_file,
                "--size",
                "40",
                "--out",
            ])
            .arg(&rendered)
            .current_dir(&out)
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "materials render {}: {}",
            part.graph_file,
            String::from_utf8_lossy(&run.stderr)
        );
        for map in ["basecolor", "normal", "roughness", "metallic"] {
            let exported = image::open(out.join(format!("maps/{}_{map}.png", part.stem))).unwrap();
            let again = image::open(rendered.join(format!("{map}.png"))).unwrap();
            assert_eq!((exported.width(), exported.height()), (40, 40));
            assert_eq!(exported, again, "{} {map}", part.name);
        }
    }
}

/// The validator package folder, if it is installed where CI or a developer
/// puts it: `TEXPRO_GLTF_VALIDATOR`, `target/gltf-validator` or `/tmp/gltf-validator`.
fn validator_package() -> Option<PathBuf> {
    let installed = |prefix: PathBuf| prefix.join("node_modules/gltf-validator");
    std::env::var_os("TEXPRO_GLTF_VALIDATOR")
        .map(PathBuf::from)
        .into_iter()
        .chain([
            installed(Path::new(env!("CARGO_MANIFEST_DIR")).join("target/gltf-validator")),
            installed(PathBuf::from("/tmp/gltf-validator")),
        ])
        .find(|p| p.join("package.json").is_file())
}

/// Validates `files` (glTF or GLB) with the Khronos validator and returns one
/// report per file (`{"file", "errors", "warnings", ...}`), or `None` when node
/// or the validator package is missing and `TEXPRO_REQUIRE_GLTF_VALIDATOR` is
/// not set (the caller's test is then skipped, loudly).
pub fn validate_gltf(test: &str, files: &[PathBuf]) -> Option<Vec<serde_json::Value>> {
    let required = std::env::var_os("TEXPRO_REQUIRE_GLTF_VALIDATOR").is_some();
    let node = Command::new("node").arg("--version").output();
    let package = validator_package();
    let (Ok(node), Some(package)) = (node, package) else {
        assert!(
            !required,
            "TEXPRO_REQUIRE_GLTF_VALIDATOR is set but node or the gltf-validator package is missing"
        );
        eprintln!(
            "\n!!! SKIPPED {test}: node or the gltf-validator package is missing.\n\
             !!! Install it with `npm install --prefix target/gltf-validator gltf-validator` (as .ci/run does).\n"
        );
        return None;
    };
    assert!(node.status.success(), "`node --version` failed");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/cli/gltf_validate.mjs");
    let result = Command::new("node")
        .arg(&script)
        .arg(&package)
        .args(files)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&result.stdout);
    let reports: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert_eq!(
        reports.len(),
        files.len(),
        "stdout:\n{stdout}\nstderr:\n{}",
        String::from_utf8_lossy(&result.stderr)
    );
    Some(reports)
}

#[test]
fn the_khronos_validator_finds_no_errors() {
    let dir = tempfile::tempdir().unwrap();
    export_table(dir.path(), 32);
    let out = dir.path().join("out");
    let files = [out.join("model.gltf"), out.join("model.glb")];
    let Some(reports) = validate_gltf("the_khronos_validator_finds_no_errors", &files) else {
        return;
    };
    for r in &reports {
        eprintln!("{r}");
        assert_eq!(r["errors"], 0, "{r:#}");
        assert_eq!(r["warnings"], 0, "{r:#}");
    }
}

/// Copies a folder's files (one level of subfolders) into `dest`.
fn copy_dir(src: &Path, dest: &Path) {
    std::fs::create_dir_all(dest).unwrap();
    for entry in std::fs::read_dir(src).unwrap().flatten() {
        let target = dest.join(entry.file_name());
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

#[test]
fn export_and_relight_publish_to_the_items_out_folder() {
    let project = crate::support::Project::new();
    copy_dir(&sweethome3d().join("table"), &project.path("data/table"));
    project.file(
        "data/items.jsonl",
        r#"{"id": "table", "mesh": "table/table.obj", "prompt": "a walnut table", "object": "table"}"#,
    );
    // What materials.optimize would leave: fitted.json and the graphs.
    let lib = Library::embedded().unwrap();
    for (part, material) in [("TableTop", "walnut"), ("TableFeet", "brushed_steel")] {
        project.file(
            &format!("fitted/graphs/{part}.toml"),
            &lib.get(material).unwrap().graph.to_toml(),
        );
    }
    project.file(
        "fitted/fitted.json",
        r#"{"parts": [
            {"name": "TableTop", "material": "walnut", "category": "wood", "graph": "graphs/TableTop.toml", "uv_scale": 2.0, "fit_psnr": 31.0, "view": 0},
            {"name": "TableFeet", "material": "brushed_steel", "category": "metal", "graph": "graphs/TableFeet.toml", "uv_scale": 1.0}],
          "lights": [{"name": "top", "rgb": [1.0, 1.0, 1.0]}], "loss_curve": {"total": [0.3, 0.1]}}"#,
    );
    let fitted = project.path("fitted");
    project.file(
        "wf.toml",
        &format!(
            r#"
[workflow]
name = "export"
cache = "cache"
out = "out"
seed = 3

[dataset]
kind = "manifest"
path = "data/items.jsonl"

[stage.load]
kind = "mesh.load"

[stage.optimize]
kind = "command"
params = {{ argv = ["sh", "-c", "cp -r {fitted}/. {{output.fitted}}"], outputs = ["fitted"], output_types = {{ fitted = "dir" }} }}

[stage.export]
kind = "materials.export"
inputs = {{ mesh = "load.mesh", fitted = "optimize.fitted" }}
params = {{ size = 32, glb = true }}

[stage.relight]
kind = "preview.relight"
inputs = {{ mesh = "load.mesh", fitted = "optimize.fitted" }}
params = {{ size = 32, resolution = 24, samples = 2, environments = ["indoor"] }}
"#,
            fitted = fitted.display()
        ),
    );
    let run = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(run.counts(), (4, 0, 0, 0), "{}", run.stderr());
    let out = project.path("out/table");
    for f in [
        "model.gltf",
        "model.bin",
        "model.glb",
        "model.obj",
        "model.mtl",
        "maps/TableTop_basecolor.png",
        "maps/TableFeet_roughness.png",
        "graphs/TableTop.toml",
        "provenance.json",
        "relight/contact_sheet.png",
        "relight/env_indoor_view0.png",
        "relight/point_ne_view2.png",
        "relight/point_se_view1.png",
        "relight/index.json",
    ] {
        assert!(out.join(f).is_file(), "{f} was not published");
    }
    let prov: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("provenance.json")).unwrap()).unwrap();
    assert_eq!(prov["prompt"], "a walnut table");
    assert_eq!(prov["seed"], 3);
    assert_eq!(prov["stage"], "export");
    // A rerun is fully cached.
    let again = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(again.counts(), (0, 4, 0, 0));
}
