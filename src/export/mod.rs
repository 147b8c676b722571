//! Exporters: a fitted model as files other tools open — texture maps, glTF
//! 2.0 (and GLB), OBJ/MTL with PBR keys, the re-editable fitted graphs, and
//! provenance.
//!
//! [`export_model`] evaluates each part's fitted graph (read by [`fitted`]
//! from `materials.optimize`'s folder) at any resolution and writes one
//! folder, which the `materials.export` stage publishes to `out/<item>/`:
//!
//! ```text
//! model.gltf, model.bin      glTF 2.0, one metallic-roughness material per part
//! model.glb                  the same, self-contained (on request)
//! model.obj, model.mtl       OBJ with map_Kd, Pr/map_Pr, Pm/map_Pm, norm
//! maps/<part>_{basecolor,normal,roughness,metallic}.png   (normal 16-bit)
//! textures/<part>_metallic_roughness.png                  (glTF's packed map)
//! graphs/<part>.toml         the fitted graph: `texpro-flow materials render
//!                            graphs/<part>.toml --size N` gives the maps again
//! provenance.json            written by the stage (see [`provenance`])
//! ```
//!
//! Texture coordinates follow one convention everywhere (see
//! [`parts::texture_uv`]): the part's texture scale is baked into the written
//! UVs, V up for OBJ and flipped for glTF, and the maps repeat. The tangent
//! frames of [`tangents`] are the ones the relighting renderer uses.

pub mod fitted;
pub mod gltf;
pub mod obj;
pub mod parts;
pub mod provenance;
pub mod tangents;
pub mod textures;

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use crate::geometry::Mesh;
use crate::material::graph::GraphError;
use crate::material::png::PngError;
use fitted::FittedModel;
use textures::MapFiles;

/// Why an export failed; every variant names the file or item concerned.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("cannot read `{}`: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write `{}`: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write image `{}`: {reason}", path.display())]
    Image { path: PathBuf, reason: String },
    #[error("`{}` is not a usable fitted-materials document: {reason}", path.display())]
    Fitted { path: PathBuf, reason: String },
    #[error(transparent)]
    Graph(#[from] Box<GraphError>),
    #[error(transparent)]
    Png(#[from] PngError),
    #[error("the mesh has no triangles to export")]
    EmptyMesh,
    #[error("param `{name}`: {reason}")]
    Param { name: &'static str, reason: String },
    #[error("internal error: {0}")]
    Internal(String),
}

/// Default side of the exported maps in pixels (any size works: the graphs
/// are resolution independent).
pub const DEFAULT_SIZE: usize = 1024;

/// The base name of the model files.
pub const MODEL_STEM: &str = "model";

/// The folder of the exported graph files.
pub const GRAPHS_DIR: &str = "graphs";

/// Which model formats to write (maps and graphs are always written).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Formats {
    /// `model.gltf` + `model.bin`.
    pub gltf: bool,
    /// `model.glb`.
    pub glb: bool,
    /// `model.obj` + `model.mtl`.
    pub obj: bool,
}

impl Formats {
    /// Parses format names (`gltf`, `glb`, `obj`).
    pub fn parse<S: AsRef<str>>(names: &[S]) -> Result<Self, ExportError> {
        let mut f = Formats {
            gltf: false,
            glb: false,
            obj: false,
        };
        for name in names {
            match name.as_ref() {
                "gltf" => f.gltf = true,
                "glb" => f.glb = true,
                "obj" => f.obj = true,
                other => {
                    return Err(ExportError::Param {
                        name: "formats",
                        reason: format!(
                            "unknown format `{other}` (expected `gltf`, `glb` or `obj`)"
                        ),
                    });
                }
            }
        }
        Ok(f)
    }

    /// The names of the enabled formats.
    pub fn names(&self) -> Vec<&'static str> {
        [("gltf", self.gltf), ("glb", self.glb), ("obj", self.obj)]
            .into_iter()
            .filter_map(|(n, on)| on.then_some(n))
            .collect()
    }
}

/// What to export.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// Side of the maps in pixels.
    pub size: usize,
    pub formats: Formats,
    /// The asset's name inside the glTF (node, mesh, scene).
    pub name: String,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            size: DEFAULT_SIZE,
            formats: Formats {
                gltf: true,
                glb: false,
                obj: true,
            },
            name: MODEL_STEM.to_string(),
        }
    }
}

/// What was exported for one part.
#[derive(Debug, Clone, Serialize)]
pub struct PartReport {
    pub name: String,
    /// The file-safe name used in file names and OBJ materials.
    pub stem: String,
    pub material: String,
    pub category: String,
    pub uv_scale: f32,
    pub fit_psnr: Option<f32>,
    pub view: Option<usize>,
    /// `graphs/<stem>.toml`.
    pub graph_file: String,
    #[serde(skip)]
    pub files: MapFiles,
    pub mean_roughness: f32,
    pub mean_metallic: f32,
}

/// What [`export_model`] wrote.
#[derive(Debug, Clone, Serialize)]
pub struct ExportReport {
    pub size: usize,
    pub formats: Vec<&'static str>,
    /// Every file written, relative to the folder, sorted.
    pub files: Vec<String>,
    pub parts: Vec<PartReport>,
    /// Seconds spent evaluating graphs, summed over parts (which run in parallel).
    pub evaluate_s: f64,
    /// Wall seconds of the whole export.
    pub total_s: f64,
}

/// Exports `mesh` with the fitted materials into `out` (created if needed).
pub fn export_model(
    mesh: &Mesh,
    fitted: &FittedModel,
    options: &ExportOptions,
    out: &Path,
) -> Result<ExportReport, ExportError> {
    if options.size == 0 || options.size > 16384 {
        return Err(ExportError::Param {
            name: "size",
            reason: format!("{} is not in 1..=16384", options.size),
        });
    }
    if mesh.triangle_count() == 0 {
        return Err(ExportError::EmptyMesh);
    }
    let start = Instant::now();
    let bound = fitted.for_mesh(mesh)?;
    let stems = parts::file_stems(mesh.parts.iter().map(|p| p.name.as_str()));
    for dir in [out.to_path_buf(), out.join(GRAPHS_DIR)] {
        std::fs::create_dir_all(&dir).map_err(|source| ExportError::Write { path: dir, source })?;
    }
    let results: Vec<Result<(PartReport, f64), ExportError>> = bound
        .par_iter()
        .zip(stems.par_iter())
        .map(|(fp, stem)| {
            let t = Instant::now();
            let maps = fp.graph.evaluate(options.size);
            let evaluate = t.elapsed().as_secs_f64();
            let files = textures::write_part_textures(&maps, stem, out)?;
            let graph_file = format!("{GRAPHS_DIR}/{stem}.toml");
            let header = format!(
                "# Fitted material of part `{}` (from library material `{}`, category `{}`).\n\
                 # Re-render its maps: texpro-flow materials render {graph_file} --size {} --out DIR\n",
                one_line(&fp.name),
                one_line(&fp.material),
                one_line(&fp.category),
                options.size,
            );
            let path = out.join(&graph_file);
            std::fs::write(&path, header + &fp.graph_text)
                .map_err(|source| ExportError::Write { path, source })?;
            Ok((
                PartReport {
                    name: fp.name.clone(),
                    stem: stem.clone(),
                    material: fp.material.clone(),
                    category: fp.category.clone(),
                    uv_scale: fp.uv_scale,
                    fit_psnr: fp.fit_psnr,
                    view: fp.view,
                    graph_file,
                    files,
                    mean_roughness: textures::mean(&maps.roughness),
                    mean_metallic: textures::mean(&maps.metallic),
                },
                evaluate,
            ))
        })
        .collect();
    let mut reports = Vec::with_capacity(results.len());
    let mut evaluate_s = 0.0;
    for r in results {
        let (report, seconds) = r?;
        evaluate_s += seconds;
        reports.push(report);
    }
    let mut files: Vec<String> = Vec::new();
    for r in &reports {
        files.push(r.graph_file.clone());
        files.extend(r.files.all().into_iter().map(str::to_string));
    }
    let f = options.formats;
    if f.gltf || f.glb {
        let tangents = tangents::vertex_tangents(mesh);
        let gltf_parts: Vec<gltf::GltfPart<'_>> = reports
            .iter()
            .map(|r| gltf::GltfPart {
                name: &r.name,
                uv_scale: r.uv_scale,
                files: &r.files,
            })
            .collect();
        let asset = gltf::build_gltf(mesh, &options.name, &gltf_parts, &tangents)?;
        if f.gltf {
            files.extend(asset.write_gltf(out, MODEL_STEM)?);
        }
        if f.glb {
            files.push(asset.write_glb(out, MODEL_STEM)?);
        }
    }
    if f.obj {
        let obj_parts: Vec<obj::ObjPart<'_>> = reports
            .iter()
            .map(|r| obj::ObjPart {
                stem: &r.stem,
                name: &r.name,
                uv_scale: r.uv_scale,
                files: &r.files,
                roughness: r.mean_roughness,
                metallic: r.mean_metallic,
            })
            .collect();
        files.extend(obj::write_obj(mesh, out, MODEL_STEM, &obj_parts)?);
    }
    files.sort();
    Ok(ExportReport {
        size: options.size,
        formats: f.names(),
        files,
        parts: reports,
        evaluate_s,
        total_s: start.elapsed().as_secs_f64(),
    })
}

/// `text` on one line (for TOML comments).
fn one_line(text: &str) -> String {
    text.replace(['\n', '\r'], " ")
}

#[cfg(test)]
mod tests;
