//! The `mesh.load` stage: reads the item's mesh (OBJ/MTL, glTF, GLB) into the
//! compact mesh file every later stage uses, plus a JSON summary. A thin
//! wrapper over [`crate::geometry::load()`].
//!
//! ```toml
//! [stage.load]
//! kind = "mesh.load"
//! params = { parts = "material", up_axis = "+y" }
//! ```
//!
//! Outputs: `mesh` (the [`crate::geometry::meshfile`] format: normalised into
//! the unit box, Y up, front +Z; parts, UVs, normals) and `summary` (parts with
//! names, triangle counts, areas, UV source and texel-density spread, bounding
//! boxes, warnings such as a single part).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::geometry::load::{
    DEFAULT_CREASE_ANGLE_DEG, DEFAULT_MAX_TRIANGLES, DEFAULT_WELD_EPSILON, LoadOptions, PartBy,
    UpAxis, UvMode, load,
};
use crate::geometry::meshfile::write_mesh;
use crate::geometry::summary::summarize;
use crate::geometry::uv::{DEFAULT_ANGLE_LIMIT_DEG, DEFAULT_ISLAND_MARGIN, SmartUvOptions};
use crate::stage::{ArtifactType, Item, Port, StageContext, StageError, StageKind, Wiring};

/// The `mesh.load` stage kind.
pub struct MeshLoad;

/// Where parts come from (`parts` param).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PartsFrom {
    /// One part per distinct material name (`usemtl`, glTF material).
    Material,
    /// One part per distinct `o`/`g` name (OBJ) or node / mesh name (glTF).
    Group,
    /// One part per label of the per-face label file in the item's `labels_field`.
    Labels,
    /// By material, and a mesh that is then one part is split automatically
    /// (connected components, copies grouped, named by role where it can be
    /// guessed); the summary's warnings say what was found. `material` turns it off.
    Auto,
}

crate::stage_params! {
    /// Params of `mesh.load`.
    pub struct MeshLoadParams {
        /// The item field holding the mesh path, relative to the dataset root.
        pub field: String = "mesh".to_string(),
        /// Where parts come from: `material`, `group`, `labels` or `auto`.
        pub parts: PartsFrom = PartsFrom::Material,
        /// With `parts = "labels"`: the item field holding the label file path
        /// (one label per face; see `geometry::labels`).
        pub labels_field: String = "labels".to_string(),
        /// The source's up axis (`+y`, `-y`, `+x`, `-x`, `+z`, `-z`); it becomes +Y.
        pub up_axis: UpAxis = UpAxis::PosY,
        /// The item field that may hold a 3x3 matrix (9 numbers, row by row)
        /// applied to the model before `up_axis`, such as Sweet Home 3D's
        /// `modelRotation`; items without the field are not rotated.
        pub rotation_field: String = crate::dataset::MODEL_ROTATION_FIELD.to_string(),
        /// Vertices closer than this (in the unit box) are welded.
        pub weld_epsilon: f32 = DEFAULT_WELD_EPSILON,
        /// Normals are smooth across edges sharper than this angle, in degrees.
        pub crease_angle: f32 = DEFAULT_CREASE_ANGLE_DEG,
        /// Which parts get Smart UV Project UVs: `missing` (parts without UVs), `always`, `never`.
        pub uv: UvMode = UvMode::Missing,
        /// Smart UV Project angle limit in degrees (Blender's default).
        pub uv_angle_limit: f32 = DEFAULT_ANGLE_LIMIT_DEG,
        /// Gap between UV islands, as a fraction of the UV square.
        pub uv_margin: f32 = DEFAULT_ISLAND_MARGIN,
        /// Meshes with more triangles are refused.
        pub max_triangles: usize = DEFAULT_MAX_TRIANGLES,
    }
}

impl MeshLoadParams {
    fn options(&self, item: &Item) -> Result<LoadOptions, StageError> {
        let parts = match self.parts {
            PartsFrom::Material => PartBy::Material,
            PartsFrom::Group => PartBy::Group,
            PartsFrom::Labels => PartBy::Labels(item.path_field(&self.labels_field)?),
            PartsFrom::Auto => PartBy::Auto,
        };
        let model_rotation = match item.fields.get(&self.rotation_field) {
            None | Some(serde_json::Value::Null) => None,
            Some(value) => Some(
                serde_json::from_value::<[f32; 9]>(value.clone()).map_err(|_| {
                    StageError::input(format!(
                        "item `{}`: field `{}` = {value} should be 9 numbers (a 3x3 matrix, row by row)",
                        item.id, self.rotation_field
                    ))
                })?,
            ),
        };
        Ok(LoadOptions {
            parts,
            up_axis: self.up_axis,
            model_rotation,
            weld_epsilon: self.weld_epsilon,
            crease_angle_deg: self.crease_angle,
            uv: self.uv,
            smart_uv: SmartUvOptions {
                angle_limit_deg: self.uv_angle_limit,
                margin: self.uv_margin,
            },
            max_triangles: self.max_triangles,
        })
    }
}

impl StageKind for MeshLoad {
    type Params = MeshLoadParams;
    const KIND: &'static str = "mesh.load";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Reads the item's mesh (OBJ/MTL with tobj, glTF/GLB with node transforms) into parts (by material, group or a per-face label file), applies the item's model rotation if it has one (Sweet Home 3D's `modelRotation`), normalises it into the unit box centred at the origin (Y up), welds vertices, drops degenerate triangles, smooths normals up to a crease angle and gives parts without UVs Smart UV Project UVs (66 degree angle limit, section 3.4). Outputs `mesh` (compact binary mesh) and `summary` (JSON: parts, triangle counts, areas, UVs, bounds, warnings).";

    fn inputs(_: &Self::Params) -> Option<Vec<Port>> {
        Some(Vec::new())
    }

    fn outputs(_: &Self::Params) -> Vec<Port> {
        vec![
            Port::new(
                "mesh",
                ArtifactType::Mesh,
                "the normalised, segmented mesh (geometry::meshfile format)",
            ),
            Port::new(
                "summary",
                ArtifactType::Json,
                "parts (names, triangles, areas, UVs), bounds and warnings",
            ),
        ]
    }

    fn item_fields(params: &Self::Params) -> Vec<String> {
        let mut fields = vec![params.field.clone(), params.rotation_field.clone()];
        if params.parts == PartsFrom::Labels {
            fields.push(params.labels_field.clone());
        }
        fields
    }

    fn external_files(params: &Self::Params, item: &Item) -> Result<Vec<PathBuf>, StageError> {
        let mesh = item.str_field(&params.field).ok_or_else(|| {
            StageError::input(format!(
                "item `{}` has no `{}` field (a mesh path relative to the dataset)",
                item.id, params.field
            ))
        })?;
        let mut files = vec![PathBuf::from(mesh)];
        // Files the mesh names change what loads: MTL libraries, glTF buffers.
        let dir = Path::new(mesh).parent().unwrap_or(Path::new(""));
        for companion in companion_files(&item.resolve(mesh)?) {
            files.push(dir.join(companion));
        }
        if params.parts == PartsFrom::Labels
            && let Some(labels) = item.str_field(&params.labels_field)
        {
            files.push(PathBuf::from(labels));
        }
        Ok(files)
    }

    fn validate(params: &Self::Params, _: &Wiring<'_>) -> Result<(), String> {
        if !(params.crease_angle >= 0.0 && params.crease_angle <= 180.0) {
            return Err(format!(
                "param `crease_angle` = {} should be in [0, 180]",
                params.crease_angle
            ));
        }
        if !(params.uv_angle_limit > 0.0 && params.uv_angle_limit < 90.0) {
            return Err(format!(
                "param `uv_angle_limit` = {} should be in (0, 90)",
                params.uv_angle_limit
            ));
        }
        if !(params.uv_margin >= 0.0 && params.uv_margin < 0.5) {
            return Err(format!(
                "param `uv_margin` = {} should be in [0, 0.5)",
                params.uv_margin
            ));
        }
        if !(params.weld_epsilon >= 0.0 && params.weld_epsilon < 0.1) {
            return Err(format!(
                "param `weld_epsilon` = {} should be in [0, 0.1)",
                params.weld_epsilon
            ));
        }
        if params.max_triangles == 0 {
            return Err("param `max_triangles` should be positive".into());
        }
        Ok(())
    }

    fn run(params: &Self::Params, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let item = ctx.item()?;
        let path = item.path_field(&params.field)?;
        let options = params.options(item)?;
        let (mesh, report) = load(&path, &options)
            .map_err(|e| StageError::input(format!("item `{}`: {e}", item.id)))?;
        let summary = summarize(&mesh, &report);
        let mesh_path = ctx.output("mesh")?;
        std::fs::write(&mesh_path, write_mesh(&mesh))
            .map_err(|e| StageError::io(format!("cannot write `{}`: {e}", mesh_path.display())))?;
        let summary_path = ctx.output("summary")?;
        let text = serde_json::to_string_pretty(&summary)
            .map_err(|e| StageError::internal(e.to_string()))?;
        std::fs::write(&summary_path, text).map_err(|e| {
            StageError::io(format!("cannot write `{}`: {e}", summary_path.display()))
        })?;
        ctx.note("triangles", mesh.triangle_count());
        ctx.note("parts", mesh.parts.len());
        if !report.warnings.is_empty() {
            ctx.note("warnings", report.warnings.clone());
        }
        Ok(())
    }
}

/// Files a mesh file refers to, relative to its folder: `mtllib` libraries of
/// an OBJ, external buffers of a `.gltf`. Unreadable files name none (loading
/// reports the real error).
fn companion_files(mesh: &Path) -> Vec<String> {
    let extension = mesh
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let dir = mesh.parent().unwrap_or(Path::new(""));
    let exists = |name: &String| dir.join(name).is_file();
    match extension.as_deref() {
        Some("obj") => {
            let Ok(bytes) = std::fs::read(mesh) else {
                return Vec::new();
            };
            String::from_utf8_lossy(&bytes)
                .lines()
                .filter(|l| l.split_whitespace().next() == Some("mtllib"))
                .filter_map(|l| {
                    l.split_once(' ')
                        .map(|(_, rest)| rest.trim().replace('\\', "/"))
                })
                .filter(exists)
                .collect()
        }
        Some("gltf") => {
            let Ok(text) = std::fs::read_to_string(mesh) else {
                return Vec::new();
            };
            let Ok(json) = serde_json::from_str::<serde_json::Value>(&text) else {
                return Vec::new();
            };
            json["buffers"]
                .as_array()
                .into_iter()
                .flatten()
                .filter_map(|b| b["uri"].as_str())
                .filter(|uri| !uri.starts_with("data:"))
                .map(str::to_owned)
                .filter(exists)
                .collect()
        }
        _ => Vec::new(),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use std::collections::BTreeMap;
    use std::path::{Path, PathBuf};
    use std::sync::atomic::AtomicBool;

    use serde_json::json;

    use super::*;
    use crate::geometry::mesh::test_data::sweethome3d_dir;
    use crate::geometry::meshfile::read_mesh_file;
    use crate::stage::{ErrorClass, Item};

    pub(crate) fn item(root: &Path, mesh: &str) -> Item {
        let mut fields = serde_json::Map::new();
        fields.insert("id".into(), json!("chair"));
        fields.insert("mesh".into(), json!(mesh));
        Item {
            id: "chair".into(),
            fields,
            root: root.to_path_buf(),
            allow_outside_root: false,
        }
    }

    /// Runs `mesh.load` on `item`; returns the outputs' staging folder.
    pub(crate) fn run(
        params: &MeshLoadParams,
        item: &Item,
        staging: &Path,
    ) -> Result<PathBuf, StageError> {
        let cancel = AtomicBool::new(false);
        let outputs = BTreeMap::from([
            ("mesh".to_string(), ArtifactType::Mesh),
            ("summary".to_string(), ArtifactType::Json),
        ]);
        let mut ctx = StageContext::new(
            "load",
            Some(item),
            0,
            None,
            &[],
            &cancel,
            BTreeMap::new(),
            outputs,
            staging.to_path_buf(),
        );
        MeshLoad::run(params, &mut ctx)?;
        Ok(staging.to_path_buf())
    }

    #[test]
    fn loads_a_real_model_into_the_mesh_file_and_summary() {
        let staging = tempfile::tempdir().unwrap();
        let item = item(&sweethome3d_dir(), "table/table.obj");
        let out = run(&MeshLoadParams::default(), &item, staging.path()).unwrap();
        let mesh = read_mesh_file(&out.join("mesh")).unwrap();
        assert_eq!(mesh.parts.len(), 2);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary")).unwrap()).unwrap();
        assert_eq!(summary["parts"][1]["name"], "TableFeet");
        assert_eq!(summary["triangles"], mesh.triangle_count());
        let files = MeshLoad::external_files(&MeshLoadParams::default(), &item).unwrap();
        assert_eq!(
            files,
            [
                PathBuf::from("table/table.obj"),
                PathBuf::from("table/table.mtl")
            ]
        );
    }

    #[test]
    fn bad_items_fail_with_an_input_error_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("junk.obj"),
            "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n",
        )
        .unwrap();
        std::fs::write(
            dir.path().join("flat.obj"),
            "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n",
        )
        .unwrap();
        for (mesh, expected) in [
            ("missing.obj", "cannot access"),
            ("junk.obj", "refers to vertex 9"),
            ("flat.obj", "degenerate"),
        ] {
            let staging = tempfile::tempdir().unwrap();
            let err = run(
                &MeshLoadParams::default(),
                &item(dir.path(), mesh),
                staging.path(),
            )
            .unwrap_err();
            assert_eq!(err.class, ErrorClass::Input, "{mesh}");
            assert!(
                err.message.contains("item `chair`") && err.message.contains(expected),
                "{}",
                err.message
            );
        }
        let no_field = Item {
            fields: serde_json::Map::new(),
            ..item(dir.path(), "x")
        };
        let staging = tempfile::tempdir().unwrap();
        let err = run(&MeshLoadParams::default(), &no_field, staging.path()).unwrap_err();
        assert!(err.message.contains("no `mesh` field"), "{}", err.message);
    }

    #[test]
    fn labels_and_params_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("two.obj"),
            "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n",
        )
        .unwrap();
        std::fs::write(dir.path().join("two.txt"), "seat\nback\n").unwrap();
        let mut item = item(dir.path(), "two.obj");
        item.fields.insert("labels".into(), json!("two.txt"));
        let params = MeshLoadParams {
            parts: PartsFrom::Labels,
            ..Default::default()
        };
        let staging = tempfile::tempdir().unwrap();
        let out = run(&params, &item, staging.path()).unwrap();
        let mesh = read_mesh_file(&out.join("mesh")).unwrap();
        let names: Vec<&str> = mesh.parts.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["seat", "back"]);
        let inputs = BTreeSet::new();
        let wiring = Wiring {
            inputs: &inputs,
            has_service: false,
        };
        let bad = MeshLoadParams {
            uv_angle_limit: 95.0,
            ..Default::default()
        };
        assert!(
            MeshLoad::validate(&bad, &wiring)
                .unwrap_err()
                .contains("`uv_angle_limit`")
        );
        let parsed: MeshLoadParams =
            serde_json::from_value(json!({"up_axis": "+z", "uv": "always"})).unwrap();
        assert_eq!((parsed.up_axis, parsed.uv), (UpAxis::PosZ, UvMode::Always));
        assert!(serde_json::from_value::<MeshLoadParams>(json!({"up": "+z"})).is_err());
    }

    use std::collections::BTreeSet;
}
