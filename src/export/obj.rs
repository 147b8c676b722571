//! Wavefront OBJ + MTL writer with the PBR extension keys that Blender and
//! most converters read: `map_Kd` (base colour), `Pr`/`map_Pr` (roughness),
//! `Pm`/`map_Pm` (metallic) and `norm` (tangent-space normal map).
//!
//! One group and material per part, each part with its own vertices so its
//! texture scale can be baked into its UVs; OBJ's UV origin is the bottom
//! left, like ours, so V is not flipped. The scalar `Pr`/`Pm` are the maps'
//! means, a fallback for readers that ignore the maps; `Kd` is white because
//! readers multiply it with `map_Kd`. `Ns` mirrors the mean roughness for
//! readers that only know Phong.

use std::fmt::Write as _;
use std::path::Path;

use super::ExportError;
use super::parts::{split_parts, texture_uv};
use super::textures::MapFiles;
use crate::geometry::Mesh;

/// What the writer needs to know of one part's material.
#[derive(Debug, Clone, Copy)]
pub struct ObjPart<'a> {
    /// The material and group name, file-safe (no spaces).
    pub stem: &'a str,
    /// The part's name in the mesh, written as a comment.
    pub name: &'a str,
    pub uv_scale: f32,
    pub files: &'a MapFiles,
    /// Mean perceptual roughness and metalness of the maps.
    pub roughness: f32,
    pub metallic: f32,
}

/// The text of `<stem>.obj` and `<stem>.mtl` for `mesh` (`parts` aligned with
/// `mesh.parts`; parts without triangles are left out).
pub fn obj_text(mesh: &Mesh, stem: &str, parts: &[ObjPart<'_>]) -> (String, String) {
    let mut obj = String::new();
    let mut mtl = String::new();
    // `write!` into a String cannot fail.
    let _ = writeln!(obj, "# texpro-flow {}", env!("CARGO_PKG_VERSION"));
    let _ = writeln!(obj, "mtllib {stem}.mtl");
    let _ = writeln!(obj, "o {stem}");
    let _ = writeln!(mtl, "# texpro-flow {}", env!("CARGO_PKG_VERSION"));
    let mut base = 1usize;
    for split in split_parts(mesh) {
        if split.triangles.is_empty() {
            continue;
        }
        let part = &parts[split.part];
        let _ = writeln!(obj, "# part {}", part.name.replace(['\n', '\r'], " "));
        let _ = writeln!(obj, "g {}", part.stem);
        let _ = writeln!(obj, "usemtl {}", part.stem);
        for &v in &split.vertices {
            let p = mesh.positions[v as usize];
            let _ = writeln!(obj, "v {} {} {}", p.x, p.y, p.z);
        }
        for &v in &split.vertices {
            let t = texture_uv(mesh.uvs[v as usize], part.uv_scale);
            let _ = writeln!(obj, "vt {} {}", t.x, t.y);
        }
        for &v in &split.vertices {
            let n = mesh.normals[v as usize];
            let _ = writeln!(obj, "vn {} {} {}", n.x, n.y, n.z);
        }
        for tri in &split.triangles {
            let [a, b, c] = tri.map(|i| i as usize + base);
            let _ = writeln!(obj, "f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}");
        }
        base += split.vertices.len();

        let alpha = (part.roughness * part.roughness).max(1e-3);
        let shininess = (2.0 / (alpha * alpha) - 2.0).clamp(1.0, 1000.0);
        let f = part.files;
        let _ = writeln!(mtl, "\nnewmtl {}", part.stem);
        let _ = writeln!(mtl, "Ka 0 0 0\nKd 1 1 1\nKs 0.04 0.04 0.04");
        let _ = writeln!(mtl, "Ns {shininess:.3}\nd 1\nillum 2");
        let _ = writeln!(mtl, "map_Kd {}", f.basecolor);
        let _ = writeln!(mtl, "Pr {:.4}\nmap_Pr {}", part.roughness, f.roughness);
        let _ = writeln!(mtl, "Pm {:.4}\nmap_Pm {}", part.metallic, f.metallic);
        let _ = writeln!(mtl, "norm {}", f.normal);
    }
    (obj, mtl)
}

/// Writes `<stem>.obj` and `<stem>.mtl` into `dir`; returns their names.
pub fn write_obj(
    mesh: &Mesh,
    dir: &Path,
    stem: &str,
    parts: &[ObjPart<'_>],
) -> Result<Vec<String>, ExportError> {
    let (obj, mtl) = obj_text(mesh, stem, parts);
    let names = vec![format!("{stem}.obj"), format!("{stem}.mtl")];
    for (name, text) in names.iter().zip([obj, mtl]) {
        let path = dir.join(name);
        std::fs::write(&path, text).map_err(|source| ExportError::Write { path, source })?;
    }
    Ok(names)
}
