//! Ray casting against a mesh: an eight-wide compressed BVH from `obvhs`, with
//! closest-hit and any-hit queries.
//!
//! Triangles are stored in the BVH's leaf order (as `obvhs::RtTriangle`, its
//! fastest CPU layout), so a leaf's triangles sit together in memory; [`Hit`]
//! reports the mesh's own triangle index. Barycentrics come from
//! `RtTriangle::compute_barycentric` (`Triangle::compute_barycentric` is wrong in
//! obvhs 0.4.0).

use std::time::{Duration, Instant};

use glam::{Vec2, Vec3, Vec3A};
use obvhs::BvhBuildParams;
use obvhs::cwbvh::CwBvh;
use obvhs::cwbvh::builder::build_cwbvh_from_tris;
use obvhs::ray::RayHit;
use obvhs::rt_triangle::RtTriangle;
use obvhs::triangle::Triangle;

use super::mesh::Mesh;

/// A ray `origin + t * direction` for `t` in `[t_min, t_max]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    pub origin: Vec3,
    /// Unit length for `t` to be a distance (not required for hits).
    pub direction: Vec3,
    pub t_min: f32,
    pub t_max: f32,
}

impl Ray {
    /// A ray from `origin` to infinity.
    pub fn new(origin: Vec3, direction: Vec3) -> Ray {
        Ray {
            origin,
            direction,
            t_min: 0.0,
            t_max: f32::INFINITY,
        }
    }

    pub fn at(&self, t: f32) -> Vec3 {
        self.origin + self.direction * t
    }

    fn to_obvhs(self) -> obvhs::ray::Ray {
        obvhs::ray::Ray::new(
            Vec3A::from(self.origin),
            Vec3A::from(self.direction),
            self.t_min,
            self.t_max,
        )
    }
}

/// Where a ray hits a triangle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// The mesh's triangle index.
    pub triangle: u32,
    /// Ray parameter of the hit.
    pub t: f32,
    /// `(u, v)` with the hit at `(1 - u - v) * p0 + u * p1 + v * p2` for the
    /// triangle's corners `p0, p1, p2` in mesh order.
    pub barycentric: Vec2,
}

impl Hit {
    /// The weights of the triangle's three corners.
    pub fn weights(&self) -> [f32; 3] {
        let Vec2 { x: u, y: v } = self.barycentric;
        [1.0 - u - v, u, v]
    }

    /// Interpolates a per-corner attribute.
    pub fn interpolate<T>(&self, corners: [T; 3]) -> T
    where
        T: std::ops::Mul<f32, Output = T> + std::ops::Add<Output = T>,
    {
        let [w0, w1, w2] = self.weights();
        let [a, b, c] = corners;
        a * w0 + b * w1 + c * w2
    }
}

/// A BVH over a triangle set, ready for ray queries from many threads.
pub struct Bvh {
    /// `None` when there are no triangles.
    pub(super) tree: Option<CwBvh>,
    /// Triangles in the tree's primitive order.
    pub(super) triangles: Vec<RtTriangle>,
    /// For each entry of `triangles`, the caller's triangle index.
    pub(super) ids: Vec<u32>,
    /// Shared vertex positions and, for each entry of `triangles`, its corners
    /// in them: lets per-vertex work (projection) be done once per vertex.
    pub(super) positions: Vec<Vec3>,
    pub(super) corners: Vec<[u32; 3]>,
    /// Time spent building (for benchmarks).
    build_time: Duration,
}

impl Bvh {
    /// Builds over a mesh's triangles.
    pub fn new(mesh: &Mesh) -> Bvh {
        Bvh::from_indexed(mesh.positions.clone(), &mesh.triangles)
    }

    /// Builds over triangles given by their corners; hits report indices into `corners`.
    pub fn from_triangles(corners: &[[Vec3; 3]]) -> Bvh {
        let positions = corners.iter().flatten().copied().collect();
        let triangles: Vec<[u32; 3]> = (0..corners.len() as u32)
            .map(|t| [3 * t, 3 * t + 1, 3 * t + 2])
            .collect();
        Bvh::from_indexed(positions, &triangles)
    }

    /// Builds over indexed triangles; hits report indices into `triangles`.
    /// Every index must be in range.
    pub fn from_indexed(positions: Vec<Vec3>, triangles: &[[u32; 3]]) -> Bvh {
        let start = Instant::now();
        let tris: Vec<Triangle> = triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| Vec3A::from(positions[i as usize]));
                Triangle {
                    v0: a,
                    v1: b,
                    v2: c,
                }
            })
            .collect();
        if tris.is_empty() {
            return Bvh {
                tree: None,
                triangles: Vec::new(),
                ids: Vec::new(),
                positions,
                corners: Vec::new(),
                build_time: start.elapsed(),
            };
        }
        let tree = build_cwbvh_from_tris(
            &tris,
            BvhBuildParams::medium_build(),
            &mut Duration::default(),
        );
        let ids = tree.primitive_indices.clone();
        let rt = ids
            .iter()
            .map(|&i| RtTriangle::from(&tris[i as usize]))
            .collect();
        let corners = ids.iter().map(|&i| triangles[i as usize]).collect();
        Bvh {
            tree: Some(tree),
            triangles: rt,
            ids,
            positions,
            corners,
            build_time: start.elapsed(),
        }
    }

    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// Wall time of the build, including the conversion to the traversal layout.
    pub fn build_time(&self) -> Duration {
        self.build_time
    }

    /// The nearest hit in `[t_min, t_max]`, if any.
    #[inline]
    pub fn closest_hit(&self, ray: &Ray) -> Option<Hit> {
        let tree = self.tree.as_ref()?;
        let obvhs_ray = ray.to_obvhs();
        let mut hit = RayHit::none();
        let triangles = &self.triangles;
        if !tree.ray_traverse(obvhs_ray, &mut hit, |r, id| triangles[id].intersect(r)) {
            return None;
        }
        let slot = hit.primitive_id as usize;
        Some(Hit {
            triangle: self.ids[slot],
            t: hit.t,
            barycentric: triangles[slot].compute_barycentric(&obvhs_ray),
        })
    }

    /// Whether anything is hit in `[t_min, t_max]` (stops at the first hit).
    #[inline]
    pub fn occluded(&self, ray: &Ray) -> bool {
        let Some(tree) = self.tree.as_ref() else {
            return false;
        };
        let triangles = &self.triangles;
        !tree.ray_traverse_miss(ray.to_obvhs(), |r, id| triangles[id].intersect(r))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::random_soup;
    use crate::util::Rng;

    /// The brute-force oracle: every triangle, closest t.
    fn brute_force(corners: &[[Vec3; 3]], ray: &Ray) -> Option<(u32, f32)> {
        let r = ray.to_obvhs();
        let mut best: Option<(u32, f32)> = None;
        for (i, c) in corners.iter().enumerate() {
            let tri = RtTriangle::new(c[0].into(), c[1].into(), c[2].into());
            let t = tri.intersect(&r);
            if t.is_finite() && best.is_none_or(|(_, bt)| t < bt) {
                best = Some((i as u32, t));
            }
        }
        best
    }

    fn random_ray(rng: &mut Rng) -> Ray {
        let origin = Vec3::new(
            rng.range_f32(-1.0, 1.0),
            rng.range_f32(-1.0, 1.0),
            rng.range_f32(-1.0, 1.0),
        ) * 1.5;
        // Aim near the centre so most rays hit something.
        let target = Vec3::new(
            rng.range_f32(-0.5, 0.5),
            rng.range_f32(-0.5, 0.5),
            rng.range_f32(-0.5, 0.5),
        );
        Ray::new(origin, (target - origin).normalize())
    }

    #[test]
    fn closest_hit_matches_brute_force_on_random_meshes() {
        for seed in 0..4 {
            let mesh = random_soup(seed, 300 + 200 * seed as usize, 3);
            let corners: Vec<[Vec3; 3]> = (0..mesh.triangle_count())
                .map(|t| mesh.triangle_positions(t))
                .collect();
            let bvh = Bvh::new(&mesh);
            let mut rng = Rng::new(100 + seed);
            let mut hits = 0;
            for _ in 0..2000 {
                let ray = random_ray(&mut rng);
                let expected = brute_force(&corners, &ray);
                let got = bvh.closest_hit(&ray);
                assert_eq!(got.is_some(), expected.is_some(), "seed {seed} ray {ray:?}");
                if let (Some(got), Some((tri, t))) = (got, expected) {
                    hits += 1;
                    assert!((got.t - t).abs() <= 1e-6 * t.max(1.0), "t {} vs {t}", got.t);
                    // Equal distances (shared edges) may pick either triangle.
                    if got.triangle != tri {
                        let other = brute_force(
                            &corners[got.triangle as usize..=got.triangle as usize],
                            &ray,
                        );
                        assert!(
                            other.is_some_and(|(_, ot)| (ot - t).abs() <= 1e-6),
                            "seed {seed}"
                        );
                    }
                    // The barycentrics reproduce the hit point.
                    let p = got.interpolate(corners[got.triangle as usize]);
                    assert!(
                        (p - ray.at(got.t)).length() < 1e-4,
                        "{p} vs {}",
                        ray.at(got.t)
                    );
                    assert!(got.weights().iter().all(|&w| w > -1e-4));
                }
                assert_eq!(bvh.occluded(&ray), expected.is_some());
            }
            assert!(hits > 500, "only {hits} hits: the test rays miss too often");
        }
    }

    #[test]
    fn ray_range_is_respected() {
        let tri = [[
            Vec3::new(-1.0, -1.0, 0.0),
            Vec3::new(1.0, -1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ]];
        let bvh = Bvh::from_triangles(&tri);
        let mut ray = Ray::new(Vec3::new(0.0, 0.0, 2.0), Vec3::NEG_Z);
        let hit = bvh.closest_hit(&ray).unwrap();
        assert!((hit.t - 2.0).abs() < 1e-6);
        // The back side is hit too: no culling.
        assert!(
            bvh.closest_hit(&Ray::new(Vec3::new(0.0, 0.0, -2.0), Vec3::Z))
                .is_some()
        );
        ray.t_max = 1.9;
        assert!(bvh.closest_hit(&ray).is_none());
        assert!(!bvh.occluded(&ray));
        assert!(Bvh::from_triangles(&[]).closest_hit(&ray).is_none());
    }
}
