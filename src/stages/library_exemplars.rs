//! The per-run `library.exemplars` stage: renders every library material as a
//! DiffMat flat exemplar, for `materials.match` to compare against.
//!
//! ```toml
//! [stage.exemplars]
//! kind = "library.exemplars"
//! params = { size = 512 }
//! ```
//!
//! Output `exemplars` is a folder with `<name>.png` per material and
//! `index.json`: an array of `{ name, category, file, origin, graph_sha256 }`
//! (the digest of the graph text each exemplar was rendered from).

use crate::material::library::Library;
use crate::material::png::write_png8;
use crate::render::exemplar::{ExemplarLight, render_exemplar};
use crate::stage::{ArtifactType, Port, Scope, StageContext, StageError, StageKind, Wiring};

/// The `library.exemplars` stage kind.
pub struct LibraryExemplars;

crate::stage_params! {
    /// Params of `library.exemplars`.
    pub struct LibraryExemplarsParams {
        /// Side of each exemplar in pixels (the largest matching scale of eq. 1 is 512).
        pub size: u32 = 512,
        /// Only these categories (empty: all).
        pub categories: Vec<String> = Vec::new(),
    }
}

impl StageKind for LibraryExemplars {
    type Params = LibraryExemplarsParams;
    const KIND: &'static str = "library.exemplars";
    const VERSION: u32 = 2;
    const DOC: &'static str = "Renders every procedural material of the library (embedded, plus the workflow's material folders) as a flat DiffMat exemplar: camera and point light above a plane, GGX. Output `exemplars`: `<name>.png` per material and `index.json`.";
    const SCOPE: Scope = Scope::Run;

    fn inputs(_: &Self::Params) -> Option<Vec<Port>> {
        Some(Vec::new())
    }

    fn outputs(_: &Self::Params) -> Vec<Port> {
        vec![Port::new(
            "exemplars",
            ArtifactType::Images,
            "one exemplar PNG per material, and index.json",
        )]
    }

    fn validate(params: &Self::Params, _: &Wiring<'_>) -> Result<(), String> {
        if !(8..=4096).contains(&params.size) {
            return Err(format!(
                "param `size` = {} should be in [8, 4096]",
                params.size
            ));
        }
        Ok(())
    }

    fn run(params: &Self::Params, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let mut lib = Library::embedded().map_err(|e| StageError::internal(e.to_string()))?;
        for dir in ctx.material_dirs {
            lib = Library::with_user_dir_onto(lib, dir)
                .map_err(|e| StageError::input(e.to_string()))?;
        }
        let out = ctx.output("exemplars")?;
        let light = ExemplarLight::default();
        let mut index = Vec::new();
        for e in lib.materials() {
            let m = &e.graph.meta;
            if !params.categories.is_empty() && !params.categories.contains(&m.category) {
                continue;
            }
            ctx.check_cancelled()?;
            let img = render_exemplar(&e.graph.evaluate(params.size as usize), &light);
            let file = format!("{}.png", m.name);
            write_png8(&img, &out.join(&file)).map_err(|e| StageError::io(e.to_string()))?;
            index.push(serde_json::json!({
                "name": m.name,
                "category": m.category,
                "file": file,
                "origin": e.origin,
                "graph_sha256": crate::util::sha256_hex(e.graph.to_toml().as_bytes()),
            }));
        }
        let text = serde_json::to_string_pretty(&index)
            .map_err(|e| StageError::internal(e.to_string()))?;
        std::fs::write(out.join("index.json"), text)
            .map_err(|e| StageError::io(format!("cannot write `index.json`: {e}")))?;
        ctx.notes.insert("materials".into(), index.len().into());
        Ok(())
    }
}
