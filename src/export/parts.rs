//! What every exporter needs per part: a file-safe name, the part's own
//! vertex list and triangles, and the texture coordinates of its vertices.
//!
//! Each part gets its own copy of the vertices it uses, because the same mesh
//! vertex may sit in two parts with different texture scales.

use std::collections::HashSet;

use glam::Vec2;

use crate::geometry::Mesh;

/// One part's triangles over its own vertex list.
#[derive(Debug, Clone, PartialEq)]
pub struct PartMesh {
    /// The mesh part index.
    pub part: usize,
    /// Mesh vertex indices, in order of first use.
    pub vertices: Vec<u32>,
    /// Triangles as indices into `vertices`.
    pub triangles: Vec<[u32; 3]>,
}

/// Splits a mesh by part; a part without triangles gets empty lists.
pub fn split_parts(mesh: &Mesh) -> Vec<PartMesh> {
    let mut local = vec![u32::MAX; mesh.vertex_count()];
    let mut out: Vec<PartMesh> = (0..mesh.parts.len())
        .map(|part| PartMesh {
            part,
            vertices: Vec::new(),
            triangles: Vec::new(),
        })
        .collect();
    for (p, part) in out.iter_mut().enumerate() {
        for (tri, _) in mesh
            .triangles
            .iter()
            .zip(&mesh.triangle_parts)
            .filter(|(_, tp)| **tp as usize == p)
        {
            let corners = tri.map(|v| {
                let slot = &mut local[v as usize];
                if *slot == u32::MAX {
                    *slot = part.vertices.len() as u32;
                    part.vertices.push(v);
                }
                *slot
            });
            part.triangles.push(corners);
        }
        for &v in &part.vertices {
            local[v as usize] = u32::MAX;
        }
    }
    out
}

/// The texture coordinate of mesh UV `uv` in a part with texture scale
/// `uv_scale`, OpenGL style (v up, origin bottom left), repeating: the map
/// covers `[0, 1]^2` once and tiles beyond it. OBJ files take it as it is.
pub fn texture_uv(uv: Vec2, uv_scale: f32) -> Vec2 {
    uv * uv_scale
}

/// The same texture coordinate in glTF's convention (origin top left).
pub fn gltf_uv(uv: Vec2, uv_scale: f32) -> Vec2 {
    let t = texture_uv(uv, uv_scale);
    Vec2::new(t.x, 1.0 - t.y)
}

/// Where texture coordinate `t` (from [`texture_uv`]) falls in an `n x n` map,
/// in the continuous pixel units of [`crate::material::image::Image::sample`]
/// (pixel centre `(i, j)` at `(i, j)`, rows running down the image).
pub fn texel_position(t: Vec2, n: usize) -> Vec2 {
    let n = n as f32;
    Vec2::new(t.x * n - 0.5, (1.0 - t.y) * n - 0.5)
}

/// File-safe, distinct stems for part names: ASCII letters, digits, `-` and
/// `_` are kept, anything else becomes `_`; names that would collide
/// (ignoring case, as some file systems do) get `_2`, `_3`, ...
pub fn file_stems<'a>(names: impl IntoIterator<Item = &'a str>) -> Vec<String> {
    let mut taken = HashSet::new();
    names
        .into_iter()
        .map(|name| {
            let mut base: String = name
                .chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                        c
                    } else {
                        '_'
                    }
                })
                .collect();
            if base.is_empty() {
                base = "part".into();
            }
            let mut stem = base.clone();
            let mut k = 2;
            while !taken.insert(stem.to_ascii_lowercase()) {
                stem = format!("{base}_{k}");
                k += 1;
            }
            stem
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::random_soup;

    #[test]
    fn split_keeps_every_triangle_once() {
        let mut mesh = random_soup(2, 60, 3);
        // Share a vertex between parts 0 and 1.
        mesh.triangles[1][0] = mesh.triangles[0][0];
        let parts = split_parts(&mesh);
        let mut seen = 0;
        for pm in &parts {
            let mesh_tris: Vec<[u32; 3]> = mesh
                .triangles
                .iter()
                .zip(&mesh.triangle_parts)
                .filter(|(_, p)| **p as usize == pm.part)
                .map(|(t, _)| *t)
                .collect();
            let back: Vec<[u32; 3]> = pm
                .triangles
                .iter()
                .map(|t| t.map(|i| pm.vertices[i as usize]))
                .collect();
            assert_eq!(back, mesh_tris);
            let unique: HashSet<u32> = pm.vertices.iter().copied().collect();
            assert_eq!(unique.len(), pm.vertices.len());
            seen += pm.triangles.len();
        }
        assert_eq!(seen, mesh.triangle_count());
        assert!(parts[1].vertices.contains(&mesh.triangles[0][0]));
    }

    #[test]
    fn stems_are_safe_and_distinct() {
        let stems = file_stems(["Seat", "seat", "Stoff – grün", "", "a/b", "a_b"]);
        assert_eq!(
            stems,
            ["Seat", "seat_2", "Stoff___gr_n", "part", "a_b", "a_b_2"]
        );
    }

    #[test]
    fn gltf_uvs_flip_v_and_land_on_the_same_texel() {
        let n = 64;
        for uv in [Vec2::new(0.1, 0.2), Vec2::new(0.75, 0.9)] {
            let t = texture_uv(uv, 2.0);
            let g = gltf_uv(uv, 2.0);
            // glTF samples the image at (s, t) with t = 0 the top row.
            let from_gltf = Vec2::new(g.x * n as f32 - 0.5, g.y * n as f32 - 0.5);
            assert!((from_gltf - texel_position(t, n)).length() < 1e-4);
        }
        // v = 0 is the bottom row of the map.
        assert_eq!(texel_position(Vec2::new(0.0, 0.0), 4).y, 3.5);
    }
}
