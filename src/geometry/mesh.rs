//! The segmented triangle mesh every later stage works on.
//!
//! A [`Mesh`] is indexed: vertices carry a position, a shading normal and a UV;
//! each triangle carries the index of its material part. Vertices are split
//! wherever the normal (a crease) or the UV (a seam) is discontinuous, so a
//! vertex attribute is always safe to interpolate inside a triangle. Meshes come
//! out of [`super::load()`] normalised into the unit box centred at the origin,
//! Y up, with the front facing +Z.

use glam::{Vec2, Vec3};
use serde::{Deserialize, Serialize};

/// Where a part's UVs come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UvSource {
    /// Taken from the source file.
    Source,
    /// Made by [`super::uv::smart_uv_project`].
    Generated,
    /// None (all zero): the source had none and unwrapping was switched off.
    Missing,
}

/// One material part: a name and where its UVs come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Part {
    /// The name from the source (material, group or label).
    pub name: String,
    /// Where this part's UVs come from.
    pub uv: UvSource,
}

/// An axis-aligned bounding box.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    pub min: Vec3,
    pub max: Vec3,
}

impl Bounds {
    /// The smallest box holding all `points`, or `None` when there are none.
    pub fn of_points(points: impl IntoIterator<Item = Vec3>) -> Option<Bounds> {
        let mut points = points.into_iter();
        let first = points.next()?;
        let mut bounds = Bounds {
            min: first,
            max: first,
        };
        for p in points {
            bounds.min = bounds.min.min(p);
            bounds.max = bounds.max.max(p);
        }
        Some(bounds)
    }

    pub fn center(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }

    pub fn extent(&self) -> Vec3 {
        self.max - self.min
    }
}

/// A segmented, indexed triangle mesh.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<Vec3>,
    /// Unit shading normals, one per vertex.
    pub normals: Vec<Vec3>,
    /// Texture coordinates, one per vertex; each part has its own `[0, 1]^2` atlas.
    pub uvs: Vec<Vec2>,
    /// Vertex indices, counter-clockwise seen from the front side.
    pub triangles: Vec<[u32; 3]>,
    /// The part index of each triangle.
    pub triangle_parts: Vec<u32>,
    /// The parts; `triangle_parts` indexes into this.
    pub parts: Vec<Part>,
}

impl Mesh {
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// The three corner positions of triangle `t`.
    pub fn triangle_positions(&self, t: usize) -> [Vec3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.positions[a as usize],
            self.positions[b as usize],
            self.positions[c as usize],
        ]
    }

    /// The area of triangle `t`.
    pub fn triangle_area(&self, t: usize) -> f32 {
        let [a, b, c] = self.triangle_positions(t);
        0.5 * (b - a).cross(c - a).length()
    }

    /// The unit geometric normal of triangle `t` (zero for a degenerate one).
    pub fn face_normal(&self, t: usize) -> Vec3 {
        let [a, b, c] = self.triangle_positions(t);
        (b - a).cross(c - a).normalize_or_zero()
    }

    /// The number of triangles of each part.
    pub fn part_triangle_counts(&self) -> Vec<usize> {
        let mut counts = vec![0; self.parts.len()];
        for &p in &self.triangle_parts {
            counts[p as usize] += 1;
        }
        counts
    }

    /// The surface area of each part.
    pub fn part_areas(&self) -> Vec<f64> {
        let mut areas = vec![0.0; self.parts.len()];
        for (t, &p) in self.triangle_parts.iter().enumerate() {
            areas[p as usize] += f64::from(self.triangle_area(t));
        }
        areas
    }

    /// The bounding box of the vertices, `None` for an empty mesh.
    pub fn bounds(&self) -> Option<Bounds> {
        Bounds::of_points(self.positions.iter().copied())
    }

    /// The smallest sphere centred on the bounding-box centre that holds every
    /// vertex: `(centre, radius)`. Cameras are fitted to it.
    pub fn bounding_sphere(&self) -> (Vec3, f32) {
        let center = self.bounds().map_or(Vec3::ZERO, |b| b.center());
        let radius = self
            .positions
            .iter()
            .map(|p| p.distance(center))
            .fold(0.0f32, f32::max);
        (center, radius)
    }

    /// Checks the invariants every consumer relies on; the message says which
    /// one is broken. Used when reading a mesh file written by someone else.
    pub fn check(&self) -> Result<(), String> {
        let n = self.positions.len();
        if self.normals.len() != n || self.uvs.len() != n {
            return Err(format!(
                "{n} positions but {} normals and {} uvs",
                self.normals.len(),
                self.uvs.len()
            ));
        }
        if self.triangle_parts.len() != self.triangles.len() {
            return Err(format!(
                "{} triangles but {} triangle parts",
                self.triangles.len(),
                self.triangle_parts.len()
            ));
        }
        if let Some(i) = self
            .positions
            .iter()
            .chain(&self.normals)
            .position(|v| !v.is_finite())
        {
            return Err(format!("vertex attribute {i} is not finite"));
        }
        if let Some(i) = self.uvs.iter().position(|v| !v.is_finite()) {
            return Err(format!("uv {i} is not finite"));
        }
        for (t, tri) in self.triangles.iter().enumerate() {
            if let Some(&v) = tri.iter().find(|&&v| v as usize >= n) {
                return Err(format!("triangle {t} uses vertex {v} of {n}"));
            }
        }
        if let Some(t) = self
            .triangle_parts
            .iter()
            .position(|&p| p as usize >= self.parts.len())
        {
            return Err(format!(
                "triangle {t} has part {} of {}",
                self.triangle_parts[t],
                self.parts.len()
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod test_meshes {
    //! Small meshes built in code, shared by the geometry tests.

    use super::*;
    use crate::util::Rng;

    /// An axis-aligned cube `[-h, h]^3`, outward-facing, one part, 12 triangles.
    pub fn cube(h: f32) -> Mesh {
        let mut mesh = Mesh::default();
        // (normal axis, sign): each face is a quad of 4 own vertices (flat normals).
        for axis in 0..3 {
            for sign in [-1.0f32, 1.0] {
                let n = Vec3::from_array({
                    let mut a = [0.0; 3];
                    a[axis] = sign;
                    a
                });
                let u = Vec3::from_array({
                    let mut a = [0.0; 3];
                    a[(axis + 1) % 3] = 1.0;
                    a
                });
                let v = n.cross(u);
                let base = mesh.positions.len() as u32;
                for (du, dv) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                    mesh.positions.push((n + u * du + v * dv) * h);
                    mesh.normals.push(n);
                    mesh.uvs.push(Vec2::new((du + 1.0) / 2.0, (dv + 1.0) / 2.0));
                }
                mesh.triangles.push([base, base + 1, base + 2]);
                mesh.triangles.push([base, base + 2, base + 3]);
            }
        }
        mesh.triangle_parts = vec![0; mesh.triangles.len()];
        mesh.parts = vec![Part {
            name: "cube".into(),
            uv: UvSource::Source,
        }];
        mesh
    }

    /// `n` random triangles inside the unit box, spread over `parts` parts.
    pub fn random_soup(seed: u64, n: usize, parts: u32) -> Mesh {
        let mut rng = Rng::new(seed);
        let mut mesh = Mesh::default();
        for t in 0..n {
            let center = Vec3::new(
                rng.range_f32(-0.5, 0.5),
                rng.range_f32(-0.5, 0.5),
                rng.range_f32(-0.5, 0.5),
            );
            let size = rng.range_f32(0.02, 0.2);
            let base = mesh.positions.len() as u32;
            for _ in 0..3 {
                let offset = Vec3::new(
                    rng.range_f32(-1.0, 1.0),
                    rng.range_f32(-1.0, 1.0),
                    rng.range_f32(-1.0, 1.0),
                );
                mesh.positions.push(center + offset * size);
                mesh.uvs.push(Vec2::new(rng.next_f32(), rng.next_f32()));
            }
            let normal = mesh.face_normal_of(base);
            for _ in 0..3 {
                mesh.normals.push(normal);
            }
            mesh.triangles.push([base, base + 1, base + 2]);
            mesh.triangle_parts.push(t as u32 % parts);
        }
        mesh.parts = (0..parts)
            .map(|p| Part {
                name: format!("part{p}"),
                uv: UvSource::Source,
            })
            .collect();
        mesh
    }

    impl Mesh {
        fn face_normal_of(&self, base: u32) -> Vec3 {
            let [a, b, c] = [0, 1, 2].map(|i| self.positions[(base + i) as usize]);
            let n = (b - a).cross(c - a).normalize_or_zero();
            if n == Vec3::ZERO { Vec3::Y } else { n }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::test_meshes::*;

    #[test]
    fn cube_areas_and_bounds_are_analytic() {
        let cube = cube(0.5);
        assert!(cube.check().is_ok());
        assert!((cube.part_areas()[0] - 6.0).abs() < 1e-5);
        let b = cube.bounds().unwrap();
        assert_eq!(b.extent(), glam::Vec3::ONE);
        let (c, r) = cube.bounding_sphere();
        assert!(c.length() < 1e-6);
        assert!((r - 3f32.sqrt() / 2.0).abs() < 1e-6);
        // Outward normals: the face normal points away from the centre.
        for t in 0..cube.triangle_count() {
            let [a, ..] = cube.triangle_positions(t);
            assert!(cube.face_normal(t).dot(a) > 0.0);
        }
    }

    #[test]
    fn check_names_the_broken_invariant() {
        let mut m = cube(1.0);
        m.triangles[3][1] = 99;
        assert!(m.check().unwrap_err().contains("triangle 3 uses vertex 99"));
        let mut m = cube(1.0);
        m.triangle_parts[0] = 4;
        assert!(m.check().unwrap_err().contains("part 4 of 1"));
    }
}

#[cfg(test)]
pub(crate) mod test_data {
    //! The real furniture models of `shared/data/sweethome3d`.

    use std::path::PathBuf;

    /// The seven Sweet Home 3D models: (file, part names in order of first use).
    pub const SWEETHOME3D: [(&str, &[&str]); 7] = [
        (
            "armchair/armchair.obj",
            &["shoe", "armrest", "feet", "seat"],
        ),
        (
            "bedWithTexture/bedWithTexture.obj",
            &[
                "coverlet",
                "leftPillow",
                "rightPillow",
                "mattress",
                "bed_venge",
            ],
        ),
        (
            "chairWithCushion/chairWithCushion.obj",
            &["ChairWood", "BlackPlastic", "Cloth"],
        ),
        ("lamp2/lamp2.obj", &["Chandelier", "Lamp", "Glass"]),
        (
            "lbDesk/lbDesk.obj",
            &[
                "Desk",
                "Metal",
                "PlastLight2",
                "Rubber",
                "Brushed",
                "PlastLightCircle",
                "PlastLight",
            ],
        ),
        ("table/table.obj", &["TableTop", "TableFeet"]),
        (
            "winchesterArmchair/winchesterArmchair.obj",
            &["Buttons", "Surround", "Feet", "Sit", "Back"],
        ),
    ];

    /// `shared/data/sweethome3d/blendswap-cc-0`, found from `TEXPRO_TEST_DATA`
    /// (the `data` folder) or in a parent of the crate. Panics with advice when
    /// it is missing: these tests must not pass vacuously.
    pub fn sweethome3d_dir() -> PathBuf {
        let relative = "sweethome3d/blendswap-cc-0";
        if let Some(dir) = std::env::var_os("TEXPRO_TEST_DATA") {
            return PathBuf::from(dir).join(relative);
        }
        let crate_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        for ancestor in crate_dir.ancestors() {
            let candidate = ancestor.join("shared/data").join(relative);
            if candidate.is_dir() {
                return candidate;
            }
        }
        panic!(
            "test data `shared/data/{relative}` not found above the crate; set TEXPRO_TEST_DATA to the `data` folder"
        );
    }
}
