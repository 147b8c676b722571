//! What the scene renderer computes once per scene and once per view, before
//! any material is known: geometry and light positions stay fixed during the
//! optimisation, so every ray is cast here and never again.
//!
//! [`SceneGeometry`] holds two BVHs (the object alone, for primary rays, and
//! the object plus the room, for shadow and bounce rays) and the room's
//! irradiance from each light at unit radiance on a grid over each surface
//! (shadowed by the object), which is what the room reflects back.
//!
//! [`PreparedView`] holds, for every pixel that sees the object: its part,
//! UV, UV footprint (UV units per pixel, from ray differentials against the
//! hit triangle's plane), a shading frame (tangent and bitangent from the
//! UVs, Gram-Schmidt against the interpolated normal), the unit direction to
//! the camera, and per light
//! - a fixed set of `n x n` stratified, jittered samples on the light, each
//!   with its direction, half vector (toward the centre of the sample's
//!   cell, where the specular lobe is aimed), Fresnel weight `(1 - v.h)^5` and
//!   measure `cos_light A / (n^2 d^2)`, kept only when unoccluded and above
//!   the surface (the shadow ray runs through the object and the room);
//! - the second bounce, light -> floor or wall -> object: the irradiance the
//!   pixel receives from the room lit by that light at unit radiance,
//!   estimated from stratified cosine-weighted directions around the shading
//!   normal (`E = albedo / K * sum over hits of E_room`; directions escaping
//!   through the open ceiling or hitting the object bring nothing).
//!
//! Everything a pixel draws comes from a generator seeded by the pixel index
//! and the options' seed, so a prepared view is reproducible.

use glam::{Vec2, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::scene::{RoomSurface, Scene};
use crate::geometry::render::{SurfaceHit, orthonormal_basis, ray_offset, trace_gbuffer};
use crate::geometry::{Bvh, Camera, Mesh, Ray};
use crate::util::Rng;

/// The most lights a scene may have (per-pixel sums live on the stack).
pub const MAX_LIGHTS: usize = 16;

/// Sampling settings of the precomputation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderOptions {
    /// Samples per area light along each of its edges (`n x n` per light).
    pub light_samples: u32,
    /// Cosine-weighted directions per pixel for the second bounce.
    pub bounce_samples: u32,
    /// Texels along each side of a room surface in its irradiance grid.
    pub room_grid: u32,
    /// Samples per light edge for each texel of the room grid.
    pub room_light_samples: u32,
    /// Seed of every jitter.
    pub seed: u64,
}

/// 2 x 2 samples per light give soft shadows whose noise the fit does not
/// chase (it is the same every iteration); 32 bounce directions keep the
/// indirect term smooth; a 32 x 32 grid resolves the object's shadow on the
/// floor well enough for light that arrives after a diffuse bounce.
impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            light_samples: 2,
            bounce_samples: 32,
            room_grid: 32,
            room_light_samples: 2,
            seed: 0,
        }
    }
}

/// Why a scene cannot be prepared.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PrepareError {
    #[error("the scene has {0} lights; at most {MAX_LIGHTS} are supported")]
    TooManyLights(usize),
    #[error("the scene has no lights")]
    NoLights,
    #[error("the mesh has no triangles")]
    EmptyMesh,
}

/// The object, the room and the room's irradiance (see the module docs).
pub struct SceneGeometry {
    pub scene: Scene,
    /// The object alone: what primary rays see.
    pub mesh_bvh: Bvh,
    /// Object then room triangles: what secondary rays hit.
    pub full_bvh: Bvh,
    mesh_triangles: usize,
    surfaces: [RoomSurface; 5],
    grid: usize,
    /// `irradiance[(surface * lights + light) * grid^2 + b * grid + a]`.
    irradiance: Vec<f32>,
}

impl SceneGeometry {
    /// Builds the BVHs and the room's irradiance grids.
    pub fn new(
        mesh: &Mesh,
        scene: &Scene,
        options: &RenderOptions,
    ) -> Result<SceneGeometry, PrepareError> {
        if scene.lights.is_empty() {
            return Err(PrepareError::NoLights);
        }
        if scene.lights.len() > MAX_LIGHTS {
            return Err(PrepareError::TooManyLights(scene.lights.len()));
        }
        if mesh.triangle_count() == 0 {
            return Err(PrepareError::EmptyMesh);
        }
        let mesh_bvh = Bvh::new(mesh);
        let mut corners: Vec<[Vec3; 3]> = (0..mesh.triangle_count())
            .map(|t| mesh.triangle_positions(t))
            .collect();
        corners.extend(scene.room.triangles());
        let full_bvh = Bvh::from_triangles(&corners);
        let mut geometry = SceneGeometry {
            scene: scene.clone(),
            mesh_bvh,
            full_bvh,
            mesh_triangles: mesh.triangle_count(),
            surfaces: scene.room.surfaces(),
            grid: options.room_grid.max(1) as usize,
            irradiance: Vec::new(),
        };
        geometry.irradiance = geometry.room_irradiance(options);
        Ok(geometry)
    }

    pub fn light_count(&self) -> usize {
        self.scene.lights.len()
    }

    fn room_irradiance(&self, options: &RenderOptions) -> Vec<f32> {
        let (g, lights) = (self.grid, self.scene.lights.len());
        let ns = options.room_light_samples.max(1);
        let texels: Vec<(usize, usize)> = (0..5)
            .flat_map(|s| (0..g * g).map(move |t| (s, t)))
            .collect();
        let values: Vec<Vec<f32>> = texels
            .par_iter()
            .map(|&(s, t)| {
                let surface = &self.surfaces[s];
                let (a, b) = ((t % g) as f32 + 0.5, (t / g) as f32 + 0.5);
                let p = surface.point(a / g as f32, b / g as f32);
                let scale = 1.0 + p.abs().max_element();
                let origin = p + surface.normal * (1e-4 * scale);
                let mut rng = Rng::new(options.seed ^ 0x5eed_0000 ^ (s * g * g + t) as u64);
                (0..lights)
                    .map(|l| {
                        let mut e = 0.0;
                        for_light_samples(&self.scene.lights[l], ns, &mut rng, |y, _, w| {
                            let d = y - origin;
                            let dist = d.length();
                            let dir = d / dist;
                            let cos_x = dir.dot(surface.normal);
                            let cos_l = -dir.dot(self.scene.lights[l].normal());
                            if cos_x <= 0.0 || cos_l <= 0.0 || self.blocked(origin, dir, dist) {
                                return;
                            }
                            e += w * cos_x * cos_l / (dist * dist);
                        });
                        e
                    })
                    .collect()
            })
            .collect();
        let mut out = vec![0.0f32; 5 * lights * g * g];
        for (&(s, t), v) in texels.iter().zip(&values) {
            for (l, e) in v.iter().enumerate() {
                out[(s * lights + l) * g * g + t] = *e;
            }
        }
        out
    }

    /// Whether the segment from `origin` along `dir` for `dist` hits anything.
    fn blocked(&self, origin: Vec3, dir: Vec3, dist: f32) -> bool {
        self.full_bvh.occluded(&Ray {
            origin,
            direction: dir,
            t_min: 0.0,
            t_max: dist * (1.0 - 1e-4),
        })
    }

    /// Irradiance at room point `p` of `surface` from light `l` at unit
    /// radiance (bilinear in the grid, clamped at the edges).
    fn room_irradiance_at(&self, surface: usize, p: Vec3, l: usize) -> f32 {
        let g = self.grid;
        let (a, b) = self.surfaces[surface].coords(p);
        let x = (a * g as f32 - 0.5).clamp(0.0, (g - 1) as f32);
        let y = (b * g as f32 - 0.5).clamp(0.0, (g - 1) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(g - 1), (y0 + 1).min(g - 1));
        let (tx, ty) = (x - x0 as f32, y - y0 as f32);
        let base = (surface * self.scene.lights.len() + l) * g * g;
        let at = |i: usize, j: usize| self.irradiance[base + j * g + i];
        (1.0 - ty) * ((1.0 - tx) * at(x0, y0) + tx * at(x1, y0))
            + ty * ((1.0 - tx) * at(x0, y1) + tx * at(x1, y1))
    }
}

/// Calls `f(point, centre, area / n^2)` for `n x n` stratified, jittered
/// points of `light` and the centres of their cells.
fn for_light_samples(
    light: &super::scene::AreaLight,
    n: u32,
    rng: &mut Rng,
    mut f: impl FnMut(Vec3, Vec3, f32),
) {
    let w = light.area() / (n * n) as f32;
    for j in 0..n {
        for i in 0..n {
            let a = (i as f32 + rng.next_f32()) / n as f32;
            let b = (j as f32 + rng.next_f32()) / n as f32;
            let centre = light.point((i as f32 + 0.5) / n as f32, (j as f32 + 0.5) / n as f32);
            f(light.point(a, b), centre, w);
        }
    }
}

/// One sample of one light as a pixel sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LightSample {
    /// Unit direction to the sample point.
    pub dir: Vec3,
    /// `normalize(c + view)`, `c` the direction to the centre of the sample's
    /// cell of the light: where the specular lobe is aimed (see
    /// [`super::shade`]).
    pub half: Vec3,
    /// `cos_light * area / (n^2 d^2)`: the sample's share of solid angle.
    pub weight: f32,
    /// `(1 - view.half)^5`, Schlick's Fresnel weight.
    pub fresnel: f32,
    /// Index of the light.
    pub light: u32,
}

/// Everything shading needs about one pixel that sees the object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelGeometry {
    /// Row-major index of the pixel in the image.
    pub index: u32,
    pub part: u32,
    /// The mesh UV (OBJ style, v up).
    pub uv: Vec2,
    /// UV units per pixel (the larger of the two screen directions).
    pub footprint: f32,
    /// Unit tangent (along +u), bitangent (along +v) and shading normal.
    pub tangent: Vec3,
    pub bitangent: Vec3,
    pub normal: Vec3,
    /// Unit direction to the camera.
    pub view: Vec3,
    /// This pixel's samples are `samples[start..start + count]`.
    pub start: u32,
    pub count: u32,
}

/// The precomputed view: see the module docs.
pub struct PreparedView {
    pub camera: Camera,
    pub pixels: Vec<PixelGeometry>,
    pub samples: Vec<LightSample>,
    /// `bounce[pixel * lights + light]`: irradiance from the room lit by the
    /// light at unit radiance.
    pub bounce: Vec<f32>,
    pub lights: usize,
    /// Per image pixel, the part it shows plus one, 0 for background.
    pub part_ids: Vec<u16>,
}

impl PreparedView {
    /// Casts every ray of one view.
    pub fn new(
        geometry: &SceneGeometry,
        mesh: &Mesh,
        camera: &Camera,
        options: &RenderOptions,
    ) -> PreparedView {
        let gbuffer = trace_gbuffer(mesh, &geometry.mesh_bvh, camera);
        let part_ids = gbuffer.part_ids();
        let frame = camera.ray_frame();
        let width = camera.width as usize;
        let hits: Vec<(usize, SurfaceHit)> = gbuffer
            .pixels
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.map(|h| (i, h)))
            .collect();
        let lights = geometry.light_count();
        let per_pixel: Vec<(PixelGeometry, Vec<LightSample>, Vec<f32>)> = hits
            .par_iter()
            .map(|&(index, hit)| {
                let (x, y) = ((index % width) as f32 + 0.5, (index / width) as f32 + 0.5);
                let ray = frame.ray(x, y);
                let footprint =
                    uv_footprint(mesh, &hit, [frame.ray(x + 1.0, y), frame.ray(x, y + 1.0)]);
                let (tangent, bitangent) = tangent_frame(mesh, &hit);
                let view = -ray.direction;
                let origin = hit.position + hit.geometric_normal * ray_offset(&hit);
                let mut rng = Rng::new(
                    options.seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x11,
                );
                let samples = light_samples(geometry, &hit, origin, view, options, &mut rng);
                let bounce = bounce_irradiance(geometry, &hit, origin, options, &mut rng);
                let px = PixelGeometry {
                    index: index as u32,
                    part: hit.part,
                    uv: hit.uv,
                    footprint,
                    tangent,
                    bitangent,
                    normal: hit.shading_normal,
                    view,
                    start: 0,
                    count: samples.len() as u32,
                };
                (px, samples, bounce)
            })
            .collect();
        let mut pixels = Vec::with_capacity(per_pixel.len());
        let mut samples = Vec::new();
        let mut bounce = Vec::with_capacity(per_pixel.len() * lights);
        for (mut px, s, b) in per_pixel {
            px.start = samples.len() as u32;
            samples.extend(s);
            bounce.extend(b);
            pixels.push(px);
        }
        PreparedView {
            camera: *camera,
            pixels,
            samples,
            bounce,
            lights,
            part_ids,
        }
    }

    pub fn width(&self) -> usize {
        self.camera.width as usize
    }

    pub fn height(&self) -> usize {
        self.camera.height as usize
    }

    /// The samples of pixel record `p`.
    pub fn samples_of(&self, p: &PixelGeometry) -> &[LightSample] {
        &self.samples[p.start as usize..(p.start + p.count) as usize]
    }

    /// The bounce irradiance of record `i`, one value per light.
    pub fn bounce_of(&self, i: usize) -> &[f32] {
        &self.bounce[i * self.lights..(i + 1) * self.lights]
    }
}

fn light_samples(
    geometry: &SceneGeometry,
    hit: &SurfaceHit,
    origin: Vec3,
    view: Vec3,
    options: &RenderOptions,
    rng: &mut Rng,
) -> Vec<LightSample> {
    let n = options.light_samples.max(1);
    let mut out = Vec::with_capacity((n * n) as usize * geometry.light_count());
    for (l, light) in geometry.scene.lights.iter().enumerate() {
        let ln = light.normal();
        for_light_samples(light, n, rng, |y, centre, w| {
            let d = y - origin;
            let dist = d.length();
            let dir = d / dist;
            let cos_l = -dir.dot(ln);
            if cos_l <= 0.0 || dir.dot(hit.geometric_normal) <= 0.0 {
                return;
            }
            if geometry.blocked(origin, dir, dist) {
                return;
            }
            // The specular lobe is aimed at the cell's centre (the
            // shading widens it to the cell), so that neighbouring pixels
            // see one highlight instead of their own jitter.
            let half = ((centre - origin).normalize_or_zero() + view).normalize_or_zero();
            out.push(LightSample {
                dir,
                half,
                weight: w * cos_l / (dist * dist),
                fresnel: (1.0 - view.dot(half).max(0.0)).powi(5),
                light: l as u32,
            });
        });
    }
    out
}

fn bounce_irradiance(
    geometry: &SceneGeometry,
    hit: &SurfaceHit,
    origin: Vec3,
    options: &RenderOptions,
    rng: &mut Rng,
) -> Vec<f32> {
    let lights = geometry.light_count();
    let mut e = vec![0.0f32; lights];
    let k = options.bounce_samples;
    if k == 0 {
        return e;
    }
    let n = hit.shading_normal;
    let (t, b) = orthonormal_basis(n);
    let columns = (k as f32).sqrt().floor().max(1.0) as u32;
    let rows = k.div_ceil(columns);
    for s in 0..k {
        let u1 = ((s % columns) as f32 + rng.next_f32()) / columns as f32;
        let u2 = ((s / columns) as f32 + rng.next_f32()) / rows as f32;
        let r = u1.sqrt();
        let phi = std::f32::consts::TAU * u2;
        let d = t * (r * phi.cos()) + b * (r * phi.sin()) + n * (1.0 - u1).max(0.0).sqrt();
        if d.dot(hit.geometric_normal) <= 0.0 {
            continue;
        }
        let ray = Ray::new(origin, d);
        let Some(h) = geometry.full_bvh.closest_hit(&ray) else {
            continue;
        };
        let tri = h.triangle as usize;
        if tri < geometry.mesh_triangles {
            continue;
        }
        let surface = (tri - geometry.mesh_triangles) / 2;
        let p = ray.at(h.t);
        for (l, v) in e.iter_mut().enumerate() {
            *v += geometry.room_irradiance_at(surface, p, l);
        }
    }
    let scale = geometry.scene.room.albedo / k as f32;
    e.iter_mut().for_each(|v| *v *= scale);
    e
}

/// Tangent (along +u) and bitangent (along +v) at a hit, orthonormalised
/// against the shading normal; an arbitrary frame where the UVs are degenerate.
fn tangent_frame(mesh: &Mesh, hit: &SurfaceHit) -> (Vec3, Vec3) {
    let n = hit.shading_normal;
    let tri = mesh.triangles[hit.triangle as usize];
    let [p0, p1, p2] = tri.map(|i| mesh.positions[i as usize]);
    let [w0, w1, w2] = tri.map(|i| mesh.uvs[i as usize]);
    let (e1, e2) = (p1 - p0, p2 - p0);
    let (d1, d2) = (w1 - w0, w2 - w0);
    let det = d1.x * d2.y - d2.x * d1.y;
    if det.abs() > 1e-12 {
        let t = (e1 * d2.y - e2 * d1.y) / det;
        let b = (e2 * d1.x - e1 * d2.x) / det;
        let t = (t - n * n.dot(t)).normalize_or_zero();
        if t != Vec3::ZERO {
            let nt = n.cross(t);
            let sign = if nt.dot(b) < 0.0 { -1.0 } else { 1.0 };
            return (t, nt * sign);
        }
    }
    orthonormal_basis(n)
}

/// UV units per pixel: where the rays through the next pixel to the right
/// and below meet the hit triangle's plane, and the UVs there.
fn uv_footprint(mesh: &Mesh, hit: &SurfaceHit, neighbours: [Ray; 2]) -> f32 {
    /// Grazing views: at most this many UV units per pixel.
    const MAX_FOOTPRINT: f32 = 1.0;
    let tri = mesh.triangles[hit.triangle as usize];
    let [p0, p1, p2] = tri.map(|i| mesh.positions[i as usize]);
    let [w0, w1, w2] = tri.map(|i| mesh.uvs[i as usize]);
    let (e1, e2) = (p1 - p0, p2 - p0);
    let ng = hit.geometric_normal;
    let (d00, d01, d11) = (e1.dot(e1), e1.dot(e2), e2.dot(e2));
    let denom = d00 * d11 - d01 * d01;
    if denom.abs() < 1e-20 {
        return MAX_FOOTPRINT;
    }
    let mut worst = 0.0f32;
    for ray in neighbours {
        let dn = ray.direction.dot(ng);
        if dn.abs() < 1e-6 {
            return MAX_FOOTPRINT;
        }
        let t = (hit.position - ray.origin).dot(ng) / dn;
        let delta = ray.at(t) - hit.position;
        let (a, b) = (delta.dot(e1), delta.dot(e2));
        let beta = (d11 * a - d01 * b) / denom;
        let gamma = (d00 * b - d01 * a) / denom;
        let duv = (w1 - w0) * beta + (w2 - w0) * gamma;
        worst = worst.max(duv.length());
    }
    worst.min(MAX_FOOTPRINT)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::cube;
    use crate::render::scene::{AreaLight, RoomOptions};

    #[test]
    fn a_lone_light_gives_the_analytic_irradiance_of_a_small_square() {
        // A cube far from a small light facing its top: the top face centre
        // receives E = L A / d^2 (the light is small against d).
        let mesh = cube(0.1);
        let mut scene = Scene::adaptive(&mesh.bounds().unwrap(), &RoomOptions::default());
        scene.lights = vec![AreaLight::square(
            "top",
            Vec3::new(0.0, 2.1, 0.0),
            Vec3::NEG_Y,
            0.05,
            [1.0; 3],
        )];
        let options = RenderOptions::default();
        let geometry = SceneGeometry::new(&mesh, &scene, &options).unwrap();
        let camera = Camera::look_at(Vec3::new(0.0, 1.0, 0.01), Vec3::ZERO, 20.0, 33, 33);
        let view = PreparedView::new(&geometry, &mesh, &camera, &options);
        let centre = view
            .pixels
            .iter()
            .find(|p| p.index == 16 * 33 + 16)
            .expect("the centre pixel sees the top face");
        let e: f32 = view
            .samples_of(centre)
            .iter()
            .map(|s| s.weight * s.dir.dot(centre.normal))
            .sum();
        let expect = 0.05 * 0.05 / (2.0 * 2.0);
        assert!((e - expect).abs() < 0.01 * expect, "{e} vs {expect}");
        // UVs of a cube face span [0, 1] over 0.2 units: the footprint is the
        // pixel's size on the face over 0.2.
        let pixel = 2.0 * (10f32.to_radians()).tan() * 0.9 / 33.0;
        assert!((centre.footprint - pixel / 0.2).abs() < 0.02 * pixel / 0.2);
        // The frame follows the UVs: +u along +x on the top face.
        assert!(
            centre.tangent.dot(Vec3::X).abs() > 0.99 || centre.tangent.dot(Vec3::Z).abs() > 0.99
        );
        assert!(centre.tangent.dot(centre.normal).abs() < 1e-5);
        assert!((centre.bitangent.length() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn occluded_samples_are_dropped_and_the_floor_bounce_reaches_the_underside() {
        // Looking up at the underside of a box standing on the floor, lit from above:
        // no direct light reaches it, the bounce from the floor does.
        let mesh = cube(0.3);
        let mut bounds = mesh.bounds().unwrap();
        // Lift the floor a little below the box so the bottom face is visible.
        bounds.min.y -= 0.4;
        let scene = Scene::adaptive(&bounds, &RoomOptions::default());
        let options = RenderOptions::default();
        let geometry = SceneGeometry::new(&mesh, &scene, &options).unwrap();
        let camera = Camera::look_at(Vec3::new(0.0, -0.69, 0.9), Vec3::ZERO, 50.0, 32, 32);
        let view = PreparedView::new(&geometry, &mesh, &camera, &options);
        let under: Vec<usize> = (0..view.pixels.len())
            .filter(|&i| view.pixels[i].normal.y < -0.9)
            .collect();
        assert!(!under.is_empty());
        for &i in &under {
            let p = &view.pixels[i];

            assert!(view.samples_of(p).is_empty(), "{:?}", view.samples_of(p));
            assert!(
                view.bounce_of(i)[0] > 0.0,
                "the floor lit from the top reflects onto it"
            );
        }
    }
}
