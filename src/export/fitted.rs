//! Reading `materials.optimize`'s output folder: `fitted.json` and the fitted
//! graph of every part.
//!
//! The folder holds `fitted.json`:
//!
//! ```json
//! {"parts": [{"name": "seat", "material": "oak", "category": "wood",
//!             "graph": "graphs/seat.toml", "uv_scale": 2.0,
//!             "fit_psnr": 31.2, "view": 0}],
//!  "lights": [{"name": "wall_north", "rgb": [1.0, 0.9, 0.8]}],
//!  "loss_curve": {}}
//! ```
//!
//! plus the graph files it names (paths relative to the folder) and renders
//! the exporters do not read. Only `name`, `material` and `graph` are
//! required of a part; fields this reader does not know are kept in
//! [`FittedModel::document`] so provenance can pass them on.

use std::path::{Component, Path, PathBuf};

use serde::Deserialize;

use super::ExportError;
use crate::geometry::Mesh;
use crate::material::graph::Graph;

/// The name of the document inside a `fitted` folder.
pub const FITTED_JSON: &str = "fitted.json";

#[derive(Debug, Deserialize)]
struct FittedDoc {
    parts: Vec<PartDoc>,
    #[serde(default)]
    lights: Vec<LightDoc>,
}

#[derive(Debug, Deserialize)]
struct PartDoc {
    name: String,
    material: String,
    #[serde(default)]
    category: String,
    graph: String,
    #[serde(default = "one")]
    uv_scale: f32,
    #[serde(default)]
    fit_psnr: Option<f32>,
    #[serde(default)]
    view: Option<usize>,
    #[serde(default)]
    start_uv_scale: Option<f32>,
}

fn one() -> f32 {
    1.0
}

#[derive(Debug, Deserialize)]
struct LightDoc {
    name: String,
    rgb: [f32; 3],
}

/// One part's fitted material.
#[derive(Debug, Clone)]
pub struct FittedPart {
    /// The mesh part it belongs to.
    pub name: String,
    /// The library material the fit started from.
    pub material: String,
    pub category: String,
    /// The graph file, inside the fitted folder.
    pub graph_path: PathBuf,
    /// The graph file's text, exactly as the optimiser wrote it.
    pub graph_text: String,
    /// The parsed graph with the fitted parameters.
    pub graph: Graph,
    /// Texture repeats per unit of the part's UV atlas.
    pub uv_scale: f32,
    /// Masked PSNR of the fit in its view, when the optimiser reports it.
    pub fit_psnr: Option<f32>,
    /// The view the part was fitted in.
    pub view: Option<usize>,
    /// The UV scale the fit started from (the matched one, before the
    /// UV-scale search), when the optimiser records it: with `material` at
    /// its library defaults, the unfitted start that evaluations compare with.
    pub start_uv_scale: Option<f32>,
}

/// One fitted room light.
#[derive(Debug, Clone, PartialEq)]
pub struct FittedLight {
    pub name: String,
    pub rgb: [f32; 3],
}

/// A `fitted` folder, read and checked.
#[derive(Debug, Clone)]
pub struct FittedModel {
    /// The folder it was read from.
    pub dir: PathBuf,
    pub parts: Vec<FittedPart>,
    pub lights: Vec<FittedLight>,
    /// The whole `fitted.json`, for provenance.
    pub document: serde_json::Value,
}

impl FittedModel {
    /// Reads `dir/fitted.json` and every graph it names.
    pub fn read(dir: &Path) -> Result<Self, ExportError> {
        let path = dir.join(FITTED_JSON);
        let bytes = std::fs::read(&path).map_err(|source| ExportError::Read {
            path: path.clone(),
            source,
        })?;
        let bad = |reason: String| ExportError::Fitted {
            path: path.clone(),
            reason,
        };
        let document: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
        let doc: FittedDoc = serde_path_to_error::deserialize(&document).map_err(|e| {
            bad(format!(
                "at `{}`: {} (expected {{\"parts\": [{{\"name\", \"material\", \"graph\", ...}}]}})",
                e.path(),
                e.inner()
            ))
        })?;
        let mut parts: Vec<FittedPart> = Vec::with_capacity(doc.parts.len());
        for p in doc.parts {
            if parts.iter().any(|q| q.name == p.name) {
                return Err(bad(format!("part `{}` is listed twice", p.name)));
            }
            if !(p.uv_scale.is_finite() && p.uv_scale > 0.0) {
                return Err(bad(format!(
                    "part `{}` has `uv_scale` = {}, expected a positive number",
                    p.name, p.uv_scale
                )));
            }
            let graph_path = inside(dir, &p.graph).ok_or_else(|| {
                bad(format!(
                    "part `{}` names graph `{}`, expected a relative path inside the folder",
                    p.name, p.graph
                ))
            })?;
            let graph_text =
                std::fs::read_to_string(&graph_path).map_err(|source| ExportError::Read {
                    path: graph_path.clone(),
                    source,
                })?;
            let graph = Graph::from_toml_str(&graph_text, &graph_path.display().to_string())
                .map_err(Box::new)?;
            parts.push(FittedPart {
                name: p.name,
                material: p.material,
                category: p.category,
                graph_path,
                graph_text,
                graph,
                uv_scale: p.uv_scale,
                fit_psnr: p.fit_psnr,
                view: p.view,
                start_uv_scale: p.start_uv_scale.filter(|s| s.is_finite() && *s > 0.0),
            });
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            parts,
            lights: doc
                .lights
                .into_iter()
                .map(|l| FittedLight {
                    name: l.name,
                    rgb: l.rgb,
                })
                .collect(),
            document,
        })
    }

    /// The fitted part of every mesh part, in the mesh's order. Every mesh
    /// part needs one, and every fitted part must be a mesh part: a mismatch
    /// means the two inputs come from different models.
    pub fn for_mesh(&self, mesh: &Mesh) -> Result<Vec<&FittedPart>, ExportError> {
        let path = self.dir.join(FITTED_JSON);
        if let Some(stray) = self
            .parts
            .iter()
            .find(|f| !mesh.parts.iter().any(|p| p.name == f.name))
        {
            return Err(ExportError::Fitted {
                path,
                reason: format!("part `{}` is not a part of the mesh", stray.name),
            });
        }
        mesh.parts
            .iter()
            .map(|p| {
                self.parts
                    .iter()
                    .find(|f| f.name == p.name)
                    .ok_or_else(|| ExportError::Fitted {
                        path: path.clone(),
                        reason: format!("mesh part `{}` has no fitted material", p.name),
                    })
            })
            .collect()
    }
}

/// `dir/relative` when `relative` stays inside `dir`.
fn inside(dir: &Path, relative: &str) -> Option<PathBuf> {
    let path = Path::new(relative);
    let plain = !relative.is_empty()
        && path
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    plain.then(|| dir.join(path))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::material::library::Library;

    /// Writes a `fitted` folder giving each `(part, library material, uv_scale)`
    /// the library graph unchanged.
    pub fn write_fitted(dir: &Path, parts: &[(&str, &str, f32)]) {
        let lib = Library::embedded().unwrap();
        std::fs::create_dir_all(dir.join("graphs")).unwrap();
        let mut doc = Vec::new();
        for (k, (part, material, scale)) in parts.iter().enumerate() {
            let entry = lib.get(material).unwrap();
            let file = format!("graphs/part_{k}.toml");
            std::fs::write(dir.join(&file), entry.graph.to_toml()).unwrap();
            doc.push(serde_json::json!({
                "name": part, "material": material, "category": entry.graph.meta.category,
                "graph": file, "uv_scale": scale, "fit_psnr": 30.5, "view": 0,
            }));
        }
        let json = serde_json::json!({
            "parts": doc,
            "lights": [{"name": "top", "rgb": [1.0, 0.9, 0.8]}],
            "loss_curve": {"total": [1.0, 0.5]},
        });
        std::fs::write(dir.join(FITTED_JSON), json.to_string()).unwrap();
    }

    #[test]
    fn reads_parts_and_lights() {
        let dir = tempfile::tempdir().unwrap();
        write_fitted(
            dir.path(),
            &[("seat", "oak", 2.0), ("legs", "brushed_steel", 1.0)],
        );
        let fitted = FittedModel::read(dir.path()).unwrap();
        assert_eq!(fitted.parts.len(), 2);
        assert_eq!(fitted.parts[0].material, "oak");
        assert_eq!(fitted.parts[0].uv_scale, 2.0);
        assert_eq!(fitted.parts[1].category, "metal");
        assert_eq!(fitted.lights[0].rgb, [1.0, 0.9, 0.8]);
        assert_eq!(fitted.document["loss_curve"]["total"][1], 0.5);
    }

    #[test]
    fn bad_documents_name_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let err = FittedModel::read(dir.path()).unwrap_err().to_string();
        assert!(err.contains("fitted.json"), "{err}");
        let cases = [
            (r#"{"parts": 3}"#, "at `parts`"),
            (
                r#"{"parts": [{"name": "a", "material": "m", "graph": "../x.toml"}]}"#,
                "inside the folder",
            ),
            (
                r#"{"parts": [{"name": "a", "material": "m", "graph": "g.toml", "uv_scale": 0}]}"#,
                "`uv_scale` = 0",
            ),
            (
                r#"{"parts": [{"name": "a", "material": "m", "graph": "missing.toml"}]}"#,
                "missing.toml",
            ),
        ];
        for (text, expect) in cases {
            std::fs::write(dir.path().join(FITTED_JSON), text).unwrap();
            let err = FittedModel::read(dir.path()).unwrap_err().to_string();
            assert!(err.contains(expect), "{text}: {err}");
        }
    }

    #[test]
    fn parts_must_match_the_mesh() {
        let dir = tempfile::tempdir().unwrap();
        let mesh = crate::geometry::mesh::test_meshes::random_soup(1, 10, 2);
        write_fitted(dir.path(), &[("part0", "oak", 1.0)]);
        let fitted = FittedModel::read(dir.path()).unwrap();
        let err = fitted.for_mesh(&mesh).unwrap_err().to_string();
        assert!(
            err.contains("mesh part `part1` has no fitted material"),
            "{err}"
        );
        write_fitted(
            dir.path(),
            &[
                ("part1", "oak", 1.0),
                ("part0", "pine", 1.0),
                ("arm", "oak", 1.0),
            ],
        );
        let fitted = FittedModel::read(dir.path()).unwrap();
        let err = fitted.for_mesh(&mesh).unwrap_err().to_string();
        assert!(err.contains("`arm` is not a part of the mesh"), "{err}");
        write_fitted(dir.path(), &[("part1", "oak", 1.0), ("part0", "pine", 1.0)]);
        let fitted = FittedModel::read(dir.path()).unwrap();
        let order: Vec<&str> = fitted
            .for_mesh(&mesh)
            .unwrap()
            .iter()
            .map(|p| p.material.as_str())
            .collect();
        assert_eq!(order, ["pine", "oak"]);
    }
}
