//! What the format readers produce: a triangle soup in the file's own units and
//! axes, with every way of cutting it into parts kept side by side.
//!
//! Readers ([`super::obj`], [`super::gltf_mesh`]) only parse; choosing the parts,
//! normalising, welding, unwrapping and computing normals happen once for every
//! format in [`super::load()`].

use glam::{Vec2, Vec3};
use serde::Serialize;

/// What the source says about one material (for the summary; nothing renders it).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MaterialInfo {
    /// Diffuse / base colour, linear RGB.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub diffuse: Option<[f32; 3]>,
    /// The diffuse / base-colour texture, relative to the mesh file, with `/` separators.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub texture: Option<String>,
}

/// A mesh as read from a file, before any processing.
#[derive(Debug, Clone, Default)]
pub struct SourceMesh {
    /// Positions in file units and axes.
    pub positions: Vec<Vec3>,
    /// Triangles indexing `positions`.
    pub triangles: Vec<[u32; 3]>,
    /// Per triangle, the UVs of its three corners when the file has them.
    pub corner_uvs: Vec<Option<[Vec2; 3]>>,
    /// Per triangle, its material (index into `material_names`).
    pub materials: Vec<u32>,
    /// Distinct material names in order of first use.
    pub material_names: Vec<String>,
    /// What the source says about each material, aligned with `material_names`.
    pub material_info: Vec<MaterialInfo>,
    /// Per triangle, its group / object / node (index into `group_names`).
    pub groups: Vec<u32>,
    /// Distinct group names in order of first use.
    pub group_names: Vec<String>,
    /// Per triangle, the source face it was cut from (label files index faces).
    pub faces: Vec<u32>,
    /// The number of source faces.
    pub face_count: usize,
    /// Things worth telling the user that did not stop loading.
    pub warnings: Vec<String>,
}

/// Interns names in order of first appearance.
#[derive(Debug, Default)]
pub(crate) struct NameTable {
    pub names: Vec<String>,
    index: std::collections::HashMap<String, u32>,
}

impl NameTable {
    pub fn intern(&mut self, name: &str) -> u32 {
        if let Some(&i) = self.index.get(name) {
            return i;
        }
        let i = self.names.len() as u32;
        self.names.push(name.to_owned());
        self.index.insert(name.to_owned(), i);
        i
    }
}

impl SourceMesh {
    /// Appends a polygon (fan-triangulated: source polygons are convex in
    /// practice, and a fan keeps every triangle inside a convex polygon).
    pub(crate) fn push_polygon(
        &mut self,
        corners: &[u32],
        uvs: Option<&[Vec2]>,
        material: u32,
        group: u32,
    ) {
        let face = self.face_count as u32;
        self.face_count += 1;
        for k in 1..corners.len().saturating_sub(1) {
            self.triangles
                .push([corners[0], corners[k], corners[k + 1]]);
            self.corner_uvs
                .push(uvs.map(|uv| [uv[0], uv[k], uv[k + 1]]));
            self.materials.push(material);
            self.groups.push(group);
            self.faces.push(face);
        }
    }
}
