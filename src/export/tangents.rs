//! Tangent frames from UVs, shared by the glTF writer (its `TANGENT`
//! attribute) and the relighting renderer (to apply normal maps), so that a
//! viewer of the exported file and our own previews bend normals the same way.
//!
//! Normal maps follow the OpenGL convention (x along +u, y along +v, v up the
//! image). A vertex tangent `t` points along increasing u; its handedness `w`
//! says on which side the v direction lies: the bitangent is
//! `w * normal x tangent`, which is also glTF's definition, so the frame
//! survives the exporter's V flip unchanged.

use glam::{Vec3, Vec4};

use crate::geometry::Mesh;
use crate::geometry::render::orthonormal_basis;

/// Per vertex, a unit tangent (xyz, orthogonal to the vertex normal) and its
/// handedness (w = +1 or -1).
///
/// Each triangle contributes its UV-space u and v directions weighted by its
/// area, so a sliver with near-singular UVs cannot dominate a vertex. Vertices
/// whose triangles have no usable UVs get an arbitrary frame around the normal.
pub fn vertex_tangents(mesh: &Mesh) -> Vec<Vec4> {
    let n = mesh.vertex_count();
    let mut tan = vec![Vec3::ZERO; n];
    let mut bit = vec![Vec3::ZERO; n];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let [a, b, c] = tri.map(|i| i as usize);
        let (e1, e2) = (
            mesh.positions[b] - mesh.positions[a],
            mesh.positions[c] - mesh.positions[a],
        );
        let (d1, d2) = (mesh.uvs[b] - mesh.uvs[a], mesh.uvs[c] - mesh.uvs[a]);
        let det = d1.x * d2.y - d2.x * d1.y;
        if det.abs() < 1e-12 {
            continue;
        }
        let area = mesh.triangle_area(t);
        let u_dir = ((e1 * d2.y - e2 * d1.y) / det).normalize_or_zero() * area;
        let v_dir = ((e2 * d1.x - e1 * d2.x) / det).normalize_or_zero() * area;
        for v in [a, b, c] {
            tan[v] += u_dir;
            bit[v] += v_dir;
        }
    }
    (0..n)
        .map(|v| {
            let normal = mesh.normals[v];
            let t = tan[v] - normal * normal.dot(tan[v]);
            if t.length_squared() < 1e-20 {
                return orthonormal_basis(normal).0.extend(1.0);
            }
            let t = t.normalize();
            let w = if normal.cross(t).dot(bit[v]) < 0.0 {
                -1.0
            } else {
                1.0
            };
            t.extend(w)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::{cube, random_soup};

    #[test]
    fn tangents_follow_u_and_bitangents_follow_v() {
        let mesh = cube(0.5);
        let tangents = vertex_tangents(&mesh);
        for (t, tri) in mesh.triangles.iter().enumerate() {
            let [a, b, c] = tri.map(|i| i as usize);
            // Finite differences of position along u and v inside the face.
            let (e1, e2) = (
                mesh.positions[b] - mesh.positions[a],
                mesh.positions[c] - mesh.positions[a],
            );
            let (d1, d2) = (mesh.uvs[b] - mesh.uvs[a], mesh.uvs[c] - mesh.uvs[a]);
            let det = d1.x * d2.y - d2.x * d1.y;
            let dpdu = ((e1 * d2.y - e2 * d1.y) / det).normalize();
            let dpdv = ((e2 * d1.x - e1 * d2.x) / det).normalize();
            for v in [a, b, c] {
                let tw = tangents[v];
                let bitangent = mesh.normals[v].cross(tw.truncate()) * tw.w;
                assert!((tw.truncate() - dpdu).length() < 1e-5, "triangle {t}");
                assert!((bitangent - dpdv).length() < 1e-5, "triangle {t}");
            }
        }
    }

    #[test]
    fn mirrored_uvs_flip_the_handedness() {
        let mut mesh = cube(0.5);
        let plain = vertex_tangents(&mesh);
        for uv in &mut mesh.uvs {
            uv.x = 1.0 - uv.x;
        }
        let mirrored = vertex_tangents(&mesh);
        for (p, m) in plain.iter().zip(&mirrored) {
            assert!((p.truncate() + m.truncate()).length() < 1e-5);
            // u reversed and v kept: the bitangent stays, so w changes sign.
            assert_eq!(p.w, -m.w);
        }
        let mesh = random_soup(3, 40, 2);
        for (t, n) in vertex_tangents(&mesh).iter().zip(&mesh.normals) {
            assert!((t.truncate().length() - 1.0).abs() < 1e-5);
            assert!(t.truncate().dot(*n).abs() < 1e-5);
            assert!(t.w == 1.0 || t.w == -1.0);
        }
    }
}
