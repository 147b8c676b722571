//! The `materials.export` stage: the fitted model as files other tools open,
//! published to the workflow's `out/<item>/`. A thin wrapper over
//! [`crate::export`].
//!
//! ```toml
//! [stage.export]
//! kind = "materials.export"
//! inputs = { mesh = "load.mesh", fitted = "optimize.fitted" }
//! params = { size = 1024, glb = true }
//! ```
//!
//! Inputs: `mesh` (the loaded mesh) and `fitted` (`materials.optimize`'s
//! folder: `fitted.json` and `graphs/<part>.toml`, see
//! [`crate::export::fitted`]). Output `model`, a folder with `model.gltf` +
//! `model.bin`, `model.glb` (with `glb = true` or `"glb"` in `formats`),
//! `model.obj` + `model.mtl`, `maps/`, `textures/`, `graphs/` and
//! `provenance.json` (layout in [`crate::export`]).

use std::collections::BTreeMap;

use crate::export::fitted::{FITTED_JSON, FittedModel};
use crate::export::provenance::{InputDigest, Provenance};
use crate::export::{DEFAULT_SIZE, ExportError, ExportOptions, Formats, export_model};
use crate::geometry::meshfile::read_mesh_file;
use crate::stage::{ArtifactType, Port, StageContext, StageError, StageKind, Wiring};

/// The `materials.export` stage kind.
pub struct MaterialsExport;

/// Item fields recorded in `provenance.json` (and so part of the key).
const FIELDS: [&str; 3] = ["prompt", "object", "category"];

crate::stage_params! {
    /// Params of `materials.export`.
    pub struct MaterialsExportParams {
        /// Side of the exported maps in pixels (the graphs are resolution independent).
        pub size: u32 = DEFAULT_SIZE as u32,
        /// Also write the self-contained `model.glb`.
        pub glb: bool = false,
        /// Model formats: `gltf` (model.gltf + model.bin), `obj` (model.obj + model.mtl), `glb`.
        pub formats: Vec<String> = vec!["gltf".into(), "obj".into()],
    }
}

impl MaterialsExportParams {
    fn formats(&self) -> Result<Formats, ExportError> {
        let mut formats = Formats::parse(&self.formats)?;
        formats.glb |= self.glb;
        Ok(formats)
    }
}

/// How an export error is classed for the ledger.
pub(crate) fn stage_error(e: ExportError) -> StageError {
    match e {
        ExportError::Write { .. } | ExportError::Image { .. } | ExportError::Png(_) => {
            StageError::io(e.to_string())
        }
        ExportError::Internal(_) => StageError::internal(e.to_string()),
        _ => StageError::input(e.to_string()),
    }
}

impl StageKind for MaterialsExport {
    type Params = MaterialsExportParams;
    const KIND: &'static str = "materials.export";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Evaluates each part's fitted graph at `size` and writes the model for other tools, published to `out/<item>/`: glTF 2.0 (`model.gltf` + `model.bin`, one metallic-roughness material per part; `model.glb` on request), OBJ/MTL with PBR keys (`Pr`, `Pm`, `map_Pr`, `map_Pm`, `norm`), `maps/<part>_{basecolor,normal,roughness,metallic}.png` (normal 16-bit), the re-editable `graphs/<part>.toml` and `provenance.json`.";

    fn inputs(_: &Self::Params) -> Option<Vec<Port>> {
        Some(vec![
            Port::new("mesh", ArtifactType::Mesh, "the loaded mesh"),
            Port::new(
                "fitted",
                ArtifactType::Dir,
                "materials.optimize's folder: fitted.json and graphs/",
            ),
        ])
    }

    fn outputs(_: &Self::Params) -> Vec<Port> {
        vec![Port::new(
            "model",
            ArtifactType::Dir,
            "model.gltf/.bin/.glb, model.obj/.mtl, maps/, textures/, graphs/, provenance.json",
        )]
    }

    fn item_fields(_: &Self::Params) -> Vec<String> {
        FIELDS.iter().map(|f| f.to_string()).collect()
    }

    fn publish(_: &Self::Params) -> Vec<String> {
        vec!["model".into()]
    }

    fn validate(params: &Self::Params, _: &Wiring<'_>) -> Result<(), String> {
        if !(1..=16384).contains(&params.size) {
            return Err(format!(
                "param `size` = {} should be in [1, 16384]",
                params.size
            ));
        }
        params.formats().map(|_| ()).map_err(|e| e.to_string())
    }

    fn run(params: &Self::Params, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let mesh_path = ctx.input("mesh")?.to_path_buf();
        let fitted_dir = ctx.input("fitted")?.to_path_buf();
        let mesh = read_mesh_file(&mesh_path).map_err(|e| StageError::input(e.to_string()))?;
        let fitted = FittedModel::read(&fitted_dir).map_err(stage_error)?;
        ctx.check_cancelled()?;
        let options = ExportOptions {
            size: params.size as usize,
            formats: params.formats().map_err(stage_error)?,
            name: ctx.item.map_or_else(|| "model".into(), |i| i.id.clone()),
        };
        let out = ctx.output("model")?;
        let report = export_model(&mesh, &fitted, &options, &out).map_err(stage_error)?;
        let mut inputs = BTreeMap::new();
        inputs.insert(
            "mesh".to_string(),
            vec![InputDigest::of(&mesh_path, "").map_err(stage_error)?],
        );
        let mut fitted_files =
            vec![InputDigest::of(&fitted_dir.join(FITTED_JSON), FITTED_JSON).map_err(stage_error)?];
        for part in &fitted.parts {
            let rel = part
                .graph_path
                .strip_prefix(&fitted_dir)
                .unwrap_or(&part.graph_path)
                .to_string_lossy()
                .replace('\\', "/");
            fitted_files.push(InputDigest {
                file: rel,
                sha256: crate::util::sha256_hex(part.graph_text.as_bytes()),
            });
        }
        inputs.insert("fitted".to_string(), fitted_files);
        Provenance::new(
            &fitted, &report, ctx.item, ctx.stage, ctx.seed, &FIELDS, inputs,
        )
        .write(&out)
        .map_err(stage_error)?;
        ctx.note("parts", report.parts.len());
        ctx.note("size", report.size);
        ctx.note("formats", report.formats.clone());
        ctx.note("seconds", report.total_s);
        ctx.note("evaluate_seconds", report.evaluate_s);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::super::masks_align::tests::run_stage;
    use super::*;
    use crate::export::fitted::tests::write_fitted;
    use crate::geometry::meshfile::write_mesh_file;
    use crate::stage::{ErrorClass, Item};

    fn fixture(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf, Item) {
        let (mesh, _) = crate::geometry::load(
            &crate::geometry::mesh::test_data::sweethome3d_dir().join("table/table.obj"),
            &crate::geometry::LoadOptions::default(),
        )
        .unwrap();
        let mesh_file = dir.join("mesh.bin");
        write_mesh_file(&mesh, &mesh_file).unwrap();
        let fitted = dir.join("fitted");
        write_fitted(
            &fitted,
            &[("TableTop", "cherry", 2.0), ("TableFeet", "gold", 1.0)],
        );
        let mut fields = serde_json::Map::new();
        fields.insert("prompt".into(), "a cherry table with gold feet".into());
        fields.insert("object".into(), "table".into());
        fields.insert("api_key".into(), "sk-never".into());
        let item = Item {
            id: "table-1".into(),
            fields,
            root: dir.to_path_buf(),
            allow_outside_root: false,
        };
        (mesh_file, fitted, item)
    }

    #[test]
    fn writes_the_model_folder_with_provenance() {
        let dir = tempfile::tempdir().unwrap();
        let (mesh, fitted, item) = fixture(dir.path());
        let staging = dir.path().join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        let params = MaterialsExportParams {
            size: 16,
            glb: true,
            ..Default::default()
        };
        run_stage::<MaterialsExport>(
            &params,
            &[("mesh", &mesh), ("fitted", &fitted)],
            &staging,
            Some(&item),
            None,
        )
        .unwrap();
        let out = staging.join("model");
        for f in [
            "model.gltf",
            "model.bin",
            "model.glb",
            "model.obj",
            "model.mtl",
            "maps/TableTop_basecolor.png",
            "maps/TableFeet_normal.png",
            "textures/TableTop_metallic_roughness.png",
            "graphs/TableTop.toml",
        ] {
            assert!(out.join(f).is_file(), "{f}");
        }
        let prov: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("provenance.json")).unwrap()).unwrap();
        assert_eq!(prov["prompt"], "a cherry table with gold feet");
        assert_eq!(prov["item"], "table-1");
        assert_eq!(prov["seed"], 7);
        assert_eq!(prov["fit"]["parts"][1]["material"], "gold");
        assert_eq!(prov["fit"]["final_losses"]["total"], 0.5);
        assert_eq!(
            prov["export"]["formats"],
            serde_json::json!(["gltf", "glb", "obj"])
        );
        let mesh_digest = crate::util::sha256_hex(&std::fs::read(&mesh).unwrap());
        assert_eq!(prov["inputs"]["mesh"][0]["sha256"], mesh_digest.as_str());
        assert_eq!(prov["inputs"]["fitted"][1]["file"], "graphs/part_0.toml");
        let text = std::fs::read_to_string(out.join("provenance.json")).unwrap();
        assert!(!text.contains("sk-never"));
    }

    #[test]
    fn bad_inputs_are_input_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let (mesh, fitted, item) = fixture(dir.path());
        std::fs::write(
            fitted.join("fitted.json"),
            r#"{"parts": [{"name": "TableTop"}]}"#,
        )
        .unwrap();
        let staging = dir.path().join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        let err = run_stage::<MaterialsExport>(
            &MaterialsExportParams::default(),
            &[("mesh", &mesh), ("fitted", &fitted)],
            &staging,
            Some(&item),
            None,
        )
        .unwrap_err();
        assert_eq!(err.class, ErrorClass::Input);
        assert!(err.message.contains("fitted.json"), "{}", err.message);
        let bad = MaterialsExportParams {
            formats: vec!["usdz".into()],
            ..Default::default()
        };
        let wiring = Wiring {
            inputs: &Default::default(),
            has_service: false,
        };
        assert!(
            MaterialsExport::validate(&bad, &wiring)
                .unwrap_err()
                .contains("`usdz`")
        );
    }
}
