//! The shipped offline demo, exactly as a user runs it (`run
//! workflows/demo.toml`), only with its cache and out folder moved into a
//! temporary project: every built-in item ends exported, the glTF files pass
//! the Khronos validator, the export says its references were synthetic, and a
//! second run is fully cached. Its speed is measured in release by hand (the
//! README gives the figure), not here: this is the dev profile.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::support::Project;

/// The built-in dataset's items, as the demo exports them.
const ITEMS: [&str; 4] = ["chair", "table", "lamp", "bed"];

#[test]
fn the_demo_exports_valid_gltf_for_every_item_and_reruns_cached() {
    let project = Project::new();
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows/demo.toml");
    let cache = format!("workflow.cache={}", project.path("cache").display());
    let out = format!("workflow.out={}", project.path("out").display());
    let demo = demo.display().to_string();
    let args = ["run", &demo, "--set", &cache, "--set", &out, "--json"];

    let first = project.run(&args).success();
    let (ran, cached, failed, skipped) = first.counts();
    assert_eq!((failed, skipped), (0, 0), "{}", first.stderr());
    assert!(ran > 0 && cached == 0, "a fresh cache runs everything");
    assert_eq!(first.summary()["items"], ITEMS.len() as u64);

    let mut gltf: Vec<PathBuf> = Vec::new();
    for item in ITEMS {
        let dir = project.path(&format!("out/{item}"));
        for file in crate::support::EXPORT_FILES
            .iter()
            .chain(&["relight/contact_sheet.png"])
        {
            assert!(dir.join(file).is_file(), "{item}: no {file}");
        }
        let provenance: Value =
            serde_json::from_slice(&std::fs::read(dir.join("provenance.json")).unwrap()).unwrap();
        let references = &provenance["fit"]["services"]["references"];
        assert_eq!(references["backend"], "synthetic", "{item}: {references}");
        assert_eq!(references["synthetic"], true, "{item}: {references}");
        let parts = provenance["fit"]["parts"].as_array().unwrap();
        assert!(!parts.is_empty(), "{item}: no fitted parts");
        for part in parts {
            let name = part["name"].as_str().unwrap();
            assert!(
                part["material"].as_str().is_some_and(|m| !m.is_empty()),
                "{item}/{name}: no material"
            );
            assert!(
                dir.join(format!("maps/{name}_basecolor.png")).is_file(),
                "{item}/{name}: no base colour map"
            );
        }
        gltf.push(dir.join("model.gltf"));
    }
    if let Some(reports) =
        crate::export::validate_gltf("the_demo_exports_valid_gltf_for_every_item", &gltf)
    {
        for report in &reports {
            eprintln!("{report}");
            assert_eq!(report["errors"], 0, "{report:#}");
        }
    }

    let again = project.run(&args).success();
    assert_eq!(
        again.counts(),
        (0, ran, 0, 0),
        "a second run is fully cached: {}",
        again.stderr()
    );
}
