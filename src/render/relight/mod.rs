//! Relighting: renders a textured mesh under lighting the fit never saw —
//! an environment map and point lights — with the exemplar's GGX model, so a
//! fitted material can be judged (and scored: `eval` computes relit PSNR with
//! [`render`] and [`masked_psnr`]) away from the lighting it was fitted under.
//!
//! The renderer is a direct-lighting ray tracer over the mesh's BVH:
//! - every pixel takes `samples` jittered rays (stratified in the pixel);
//! - at a hit it builds the shading frame from the interpolated normal and
//!   the UV tangents of [`crate::export::tangents`], fetches the part's maps
//!   ([`texture`], trilinear, with a level of detail from the ray footprint)
//!   and bends the normal by the normal map;
//! - the environment is sampled by multiple importance sampling (one draw from
//!   the map's luminance, one from the BRDF, power heuristic), each point
//!   light once; every light path gets a shadow ray through the BVH;
//! - an optional floor under the object acts as a shadow catcher: it shows
//!   the background darkened by the fraction of light the object blocks, and
//!   it blocks nothing itself (so undersides still see the lower environment,
//!   standing in for the floor's bounce light).
//!
//! Radiance is linear; [`RelitImage::to_rgb8`] applies exposure, clamps and
//! encodes with the exemplar's display gamma. Rows run in parallel (rayon).
//! [`render_all`] renders several lightings of one view at once, sharing
//! all the work their environment draws have in common (bit-identical to
//! [`render`] per lighting); rays that miss the mesh's bounding box skip
//! the BVH. Where the time goes: `docs/relight-speed.md`.
//! [`setups`] holds the built-in environments, the north-east and south-east
//! point lights and the default views of the `preview.relight` stage.

pub mod brdf;
pub mod environment;
pub mod preview;
pub mod setups;
pub mod texture;

use std::f32::consts::PI;
use std::sync::Arc;

use glam::{Vec2, Vec3, Vec4};
use image::{Rgb, RgbImage};
use rayon::prelude::*;

use crate::export::parts::texture_uv;
use crate::export::tangents::vertex_tangents;
use crate::geometry::camera::Camera;
use crate::geometry::render::orthonormal_basis;
use crate::geometry::{Bvh, Mesh, Ray};
use crate::material::graph::{Graph, Maps};
use crate::util::Rng;
use brdf::Surface;
pub use environment::{Environment, EnvironmentError};
use texture::{GAMMA, SurfaceTexture};

/// One part's material as the renderer uses it.
#[derive(Debug, Clone)]
pub struct PartMaterial {
    pub texture: Arc<SurfaceTexture>,
    /// Texture repeats per unit of the part's UV atlas.
    pub uv_scale: f32,
}

impl PartMaterial {
    pub fn from_maps(maps: &Maps, uv_scale: f32) -> Self {
        Self {
            texture: Arc::new(SurfaceTexture::from_maps(maps)),
            uv_scale,
        }
    }

    /// Evaluates `graph` at `size x size` and builds its texture.
    pub fn from_graph(graph: &Graph, uv_scale: f32, size: usize) -> Self {
        Self::from_maps(&graph.evaluate(size), uv_scale)
    }
}

/// Why a scene could not be built.
#[derive(Debug, thiserror::Error)]
pub enum RelightError {
    #[error("{materials} materials for a mesh of {parts} parts")]
    Materials { materials: usize, parts: usize },
    #[error("part `{part}` has texture scale {scale}; expected a positive number")]
    Scale { part: String, scale: f32 },
    #[error(transparent)]
    Environment(#[from] EnvironmentError),
    #[error("unknown environment `{0}` (expected `sky`, `indoor`, `night` or a `.hdr` file)")]
    UnknownEnvironment(String),
}

/// A mesh with its BVH and a material per part, ready to render.
pub struct Scene<'a> {
    mesh: &'a Mesh,
    bvh: &'a Bvh,
    materials: Vec<PartMaterial>,
    tangents: Vec<Vec4>,
    /// Per triangle, UV units per world unit (square root of the area ratio).
    uv_density: Vec<f32>,
    /// Height of the shadow-catching floor, if any.
    floor: Option<f32>,
    /// The mesh's bounding box, grown a little: a ray that misses it misses
    /// every triangle, so it skips the BVH (most floor shadow rays and
    /// background rays do).
    bounds: Option<(Vec3, Vec3)>,
}

impl<'a> Scene<'a> {
    /// A scene of `mesh` (whose BVH is `bvh`) with `materials` aligned with its parts.
    pub fn new(
        mesh: &'a Mesh,
        bvh: &'a Bvh,
        materials: Vec<PartMaterial>,
    ) -> Result<Self, RelightError> {
        if materials.len() != mesh.parts.len() {
            return Err(RelightError::Materials {
                materials: materials.len(),
                parts: mesh.parts.len(),
            });
        }
        if let Some((p, m)) = mesh
            .parts
            .iter()
            .zip(&materials)
            .find(|(_, m)| !(m.uv_scale.is_finite() && m.uv_scale > 0.0))
        {
            return Err(RelightError::Scale {
                part: p.name.clone(),
                scale: m.uv_scale,
            });
        }
        let uv_density = (0..mesh.triangle_count())
            .map(|t| {
                let [a, b, c] = mesh.triangles[t].map(|i| mesh.uvs[i as usize]);
                let uv_area = 0.5 * (b - a).perp_dot(c - a).abs();
                let area = mesh.triangle_area(t);
                if area > 0.0 {
                    (uv_area / area).sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        Ok(Self {
            mesh,
            bvh,
            materials,
            tangents: vertex_tangents(mesh),
            uv_density,
            floor: None,
            bounds: mesh.bounds().map(|b| {
                let margin = 1e-3
                    * (1.0 + b.extent().max_element() + b.min.abs().max(b.max.abs()).max_element());
                (b.min - Vec3::splat(margin), b.max + Vec3::splat(margin))
            }),
        })
    }

    /// Adds (or removes) the shadow-catching floor just under the mesh.
    pub fn with_floor(mut self, on: bool) -> Self {
        self.floor = if on {
            self.mesh.bounds().map(|b| {
                let below = 1e-4 * (1.0 + b.extent().max_element());
                b.min.y - below
            })
        } else {
            None
        };
        self
    }

    pub fn mesh(&self) -> &Mesh {
        self.mesh
    }
}

/// A point light.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointLight {
    pub position: Vec3,
    /// Radiant intensity per RGB channel (radiance times area per steradian).
    pub intensity: Vec3,
}

/// The lights of one render.
#[derive(Debug, Clone, Default)]
pub struct Lighting {
    pub environment: Option<Arc<Environment>>,
    /// Multiplies the environment's radiance.
    pub environment_scale: f32,
    pub points: Vec<PointLight>,
}

/// How to render.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Rays per pixel.
    pub samples: u32,
    pub seed: u64,
    /// Jitter rays inside the pixel (off: every ray through the pixel centre).
    pub jitter: bool,
    /// Filter textures by the ray footprint (off: always the finest level).
    pub mipmaps: bool,
    /// Display value (after exposure and gamma) of pixels that see no object.
    pub background: Vec3,
    /// The exposure the background is meant for (see [`RelitImage::to_rgb8`]).
    pub exposure: f32,
    /// Radius in pixels of the box filter over the floor's shadow (0: none).
    pub shadow_radius: u32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            samples: 16,
            seed: 0,
            jitter: true,
            mipmaps: true,
            background: Vec3::splat(0.8),
            exposure: 1.0,
            shadow_radius: 2,
        }
    }
}

/// A rendered image: linear radiance, with the background composited.
#[derive(Debug, Clone)]
pub struct RelitImage {
    pub width: u32,
    pub height: u32,
    /// Linear radiance per pixel, row-major from the top.
    pub radiance: Vec<Vec3>,
    /// The fraction of a pixel's rays that hit the object.
    pub coverage: Vec<f32>,
    /// The part seen through each pixel's centre: 0 = none, part `k` = `k + 1`.
    pub part_ids: Vec<u16>,
}

/// Linear radiance to a display value in `[0, 1]` (the exemplar's encoding).
pub fn display(radiance: Vec3, exposure: f32) -> Vec3 {
    (radiance * exposure)
        .clamp(Vec3::ZERO, Vec3::ONE)
        .powf(1.0 / GAMMA)
}

impl RelitImage {
    /// Display values in `[0, 1]` per pixel.
    pub fn display(&self, exposure: f32) -> Vec<Vec3> {
        self.radiance
            .iter()
            .map(|&r| display(r, exposure))
            .collect()
    }

    /// An 8-bit image for people.
    pub fn to_rgb8(&self, exposure: f32) -> RgbImage {
        let values = self.display(exposure);
        RgbImage::from_fn(self.width, self.height, |x, y| {
            let v = values[(y * self.width + x) as usize];
            Rgb(v.to_array().map(|c| (c * 255.0).round() as u8))
        })
    }
}

/// PSNR in dB between two images' display values over the pixels where
/// `mask` is true (peak 1); infinite for identical pixels, `None` if the mask
/// is empty or the images differ in size.
pub fn masked_psnr(a: &RelitImage, b: &RelitImage, exposure: f32, mask: &[bool]) -> Option<f64> {
    if a.radiance.len() != b.radiance.len() || mask.len() != a.radiance.len() {
        return None;
    }
    let (mut sum, mut count) = (0.0f64, 0usize);
    for ((ra, rb), _) in a
        .radiance
        .iter()
        .zip(&b.radiance)
        .zip(mask)
        .filter(|(_, m)| **m)
    {
        let d = display(*ra, exposure) - display(*rb, exposure);
        sum += f64::from(d.length_squared()) / 3.0;
        count += 1;
    }
    if count == 0 {
        return None;
    }
    let mse = sum / count as f64;
    Some(if mse == 0.0 {
        f64::INFINITY
    } else {
        -10.0 * mse.log10()
    })
}

/// Environment draws (of each kind) per floor hit. One is enough: the
/// shadow catcher's ratio is box-filtered over the neighbouring pixels'
/// floor rays ([`floor_shadows`]), hundreds of draws per pixel.
const FLOOR_ENV_SAMPLES: u32 = 1;

/// Power heuristic weight of a sample with density `a` against `b`.
fn mis(a: f32, b: f32) -> f32 {
    let (a2, b2) = (a * a, b * b);
    if a2 + b2 > 0.0 { a2 / (a2 + b2) } else { 0.0 }
}

/// Visibility bookkeeping of one pixel, shared by the lightings of a pass.
#[derive(Debug, Clone, Default)]
struct PixelSum {
    part_id: u16,
    objects: u32,
    background: u32,
    /// Rays that met the floor.
    floors: u32,
}

/// Radiance bookkeeping of one pixel under one lighting.
#[derive(Debug, Clone, Copy, Default)]
struct LightSum {
    object: Vec3,
    /// Light the floor rays receive with and without the object in the way.
    floor_lit: f32,
    floor_open: f32,
}

/// Lightings rendered in one pass. They share one environment (or none), so
/// they consume the same random numbers: the primary rays, the texture
/// lookups, the environment and BRDF draws and the shadow rays of those
/// draws are computed once and serve them all; only the point lights and
/// the environment's scale are per lighting.
struct Pass<'l> {
    environment: Option<&'l Environment>,
    lightings: Vec<&'l Lighting>,
}

impl Scene<'_> {
    /// How far secondary rays start off a surface at `p` reached after `t`.
    fn offset(p: Vec3, t: f32) -> f32 {
        1e-4 * (1.0 + p.abs().max_element()) + 1e-5 * t
    }

    /// Whether the ray from `origin` along `dir` may meet the bounding box
    /// within `[0, t_max]` (a slab test; undecided cases count as a hit).
    fn may_hit(&self, origin: Vec3, dir: Vec3, t_max: f32) -> bool {
        let Some((lo, hi)) = self.bounds else {
            return false;
        };
        let inv = dir.recip();
        let (t0, t1) = ((lo - origin) * inv, (hi - origin) * inv);
        let near = t0.min(t1).max_element().max(0.0);
        let far = t0.max(t1).min_element().min(t_max);
        near.partial_cmp(&far) != Some(std::cmp::Ordering::Greater)
    }

    /// [`Bvh::closest_hit`], skipping rays that miss the bounding box.
    fn closest_hit(&self, ray: &Ray) -> Option<crate::geometry::Hit> {
        if self.may_hit(ray.origin, ray.direction, ray.t_max) {
            self.bvh.closest_hit(ray)
        } else {
            None
        }
    }

    fn visible(&self, origin: Vec3, dir: Vec3, t_max: f32) -> bool {
        if !self.may_hit(origin, dir, t_max) {
            return true;
        }
        !self.bvh.occluded(&Ray {
            origin,
            direction: dir,
            t_min: 0.0,
            t_max,
        })
    }

    /// Radiance leaving the object towards the camera at a ray hit, under
    /// each lighting of `pass` (into `out`, one per lighting).
    #[allow(clippy::too_many_arguments)]
    fn shade(
        &self,
        ray: &Ray,
        hit: &crate::geometry::Hit,
        pass: &Pass<'_>,
        footprint: f32,
        mipmaps: bool,
        rng: &mut Rng,
        out: &mut [Vec3],
    ) {
        let mesh = self.mesh;
        let tri = hit.triangle as usize;
        let corners = mesh.triangles[tri].map(|i| i as usize);
        let p = ray.at(hit.t);
        let mut ng = mesh.face_normal(tri);
        let mut ns = hit
            .interpolate(corners.map(|v| mesh.normals[v]))
            .normalize_or_zero();
        if ns == Vec3::ZERO {
            ns = ng;
        }
        let tw = hit.interpolate(corners.map(|v| self.tangents[v].truncate()));
        let handed = self.tangents[corners[0]].w;
        let t_axis = tw - ns * ns.dot(tw);
        let t_axis = if t_axis.length_squared() > 1e-12 {
            t_axis.normalize()
        } else {
            orthonormal_basis(ns).0
        };
        let b_axis = ns.cross(t_axis) * handed;
        // Seen from behind: the surface's back side, with its normals reversed.
        if ng.dot(ray.direction) > 0.0 {
            ng = -ng;
            ns = -ns;
        }
        let part = mesh.triangle_parts[tri] as usize;
        let material = &self.materials[part];
        let uv = hit.interpolate(corners.map(|v| mesh.uvs[v]));
        let tex = &material.texture;
        let lod = if mipmaps {
            let cos = ng.dot(-ray.direction).abs().max(0.05);
            let texels_per_unit = self.uv_density[tri] * material.uv_scale * tex.size() as f32;
            (footprint * hit.t / cos.sqrt() * texels_per_unit)
                .max(1e-12)
                .log2()
        } else {
            0.0
        };
        let texel = tex.sample(texture_uv(uv, material.uv_scale), lod);
        let n = (t_axis * texel.normal.x + b_axis * texel.normal.y + ns * texel.normal.z)
            .normalize_or(ns);
        let surface = Surface {
            albedo: texel.albedo,
            roughness: texel.roughness,
            metallic: texel.metallic,
        };
        let v = -ray.direction;
        let origin = p + ng * Self::offset(p, hit.t);
        for (o, lighting) in out.iter_mut().zip(&pass.lightings) {
            let mut sum = Vec3::ZERO;
            for light in &lighting.points {
                let to = light.position - p;
                let d2 = to.length_squared();
                let l = to / d2.sqrt();
                if ng.dot(l) <= 0.0 {
                    continue;
                }
                let f = brdf::eval(n, v, l, &surface);
                if f != Vec3::ZERO && self.visible(origin, l, d2.sqrt()) {
                    sum += f * light.intensity / d2;
                }
            }
            *o = sum;
        }
        let Some(env) = pass.environment else {
            return;
        };
        if let Some(s) = env.sample([rng.next_f32(), rng.next_f32(), rng.next_f32()])
            && ng.dot(s.direction) > 0.0
        {
            let f = brdf::eval(n, v, s.direction, &surface);
            if f != Vec3::ZERO && self.visible(origin, s.direction, f32::INFINITY) {
                let w = mis(s.pdf, brdf::pdf(n, v, s.direction, &surface));
                for (o, lighting) in out.iter_mut().zip(&pass.lightings) {
                    *o += f * s.radiance * (lighting.environment_scale * w / s.pdf);
                }
            }
        }
        let u = [rng.next_f32(), rng.next_f32(), rng.next_f32()];
        if let Some(l) = brdf::sample(n, v, &surface, u)
            && ng.dot(l) > 0.0
        {
            let pdf = brdf::pdf(n, v, l, &surface);
            let f = brdf::eval(n, v, l, &surface);
            if pdf > 0.0 && f != Vec3::ZERO && self.visible(origin, l, f32::INFINITY) {
                let (radiance, env_pdf) = env.lookup(l);
                let w = mis(pdf, env_pdf);
                for (o, lighting) in out.iter_mut().zip(&pass.lightings) {
                    *o += f * radiance * (lighting.environment_scale * w / pdf);
                }
            }
        }
    }

    /// The light reaching a floor point with and without the object in the
    /// way (luminance of irradiance), for the shadow catcher, under each
    /// lighting of `pass` (into `out`, `(lit, open)` per lighting); the
    /// environment gets [`FLOOR_ENV_SAMPLES`] draws of each kind.
    fn floor_light(&self, p: Vec3, pass: &Pass<'_>, rng: &mut Rng, out: &mut [(f32, f32)]) {
        let n = Vec3::Y;
        let origin = p + n * Self::offset(p, 0.0);
        for (o, lighting) in out.iter_mut().zip(&pass.lightings) {
            let (mut lit, mut open) = (0.0, 0.0);
            for light in &lighting.points {
                let to = light.position - p;
                let d2 = to.length_squared();
                let l = to / d2.sqrt();
                if l.y <= 0.0 {
                    continue;
                }
                let e = environment::luminance(light.intensity) * l.y / d2;
                open += e;
                if self.visible(origin, l, d2.sqrt()) {
                    lit += e;
                }
            }
            *o = (lit, open);
        }
        let Some(env) = pass.environment else {
            return;
        };
        let cosine_pdf = |l: Vec3| l.y.max(0.0) / PI;
        for _ in 0..FLOOR_ENV_SAMPLES {
            if let Some(s) = env.sample([rng.next_f32(), rng.next_f32(), rng.next_f32()])
                && s.direction.y > 0.0
            {
                let w = mis(s.pdf, cosine_pdf(s.direction));
                let visible = self.visible(origin, s.direction, f32::INFINITY);
                let base = environment::luminance(s.radiance) * s.direction.y;
                for (o, lighting) in out.iter_mut().zip(&pass.lightings) {
                    let scale = lighting.environment_scale / FLOOR_ENV_SAMPLES as f32;
                    let e = base * scale * w / s.pdf;
                    o.1 += e;
                    if visible {
                        o.0 += e;
                    }
                }
            }
            let (r, phi) = (rng.next_f32().sqrt(), 2.0 * PI * rng.next_f32());
            let l = Vec3::new(r * phi.cos(), (1.0 - r * r).max(0.0).sqrt(), r * phi.sin());
            let pdf = cosine_pdf(l);
            if pdf > 0.0 {
                let (radiance, env_pdf) = env.lookup(l);
                let w = mis(pdf, env_pdf);
                let visible = self.visible(origin, l, f32::INFINITY);
                let base = environment::luminance(radiance) * l.y;
                for (o, lighting) in out.iter_mut().zip(&pass.lightings) {
                    let scale = lighting.environment_scale / FLOOR_ENV_SAMPLES as f32;
                    let e = base * scale * w / pdf;
                    o.1 += e;
                    if visible {
                        o.0 += e;
                    }
                }
            }
        }
    }

    /// Where a ray meets the floor, if it does before `t_max`.
    fn floor_hit(&self, ray: &Ray, t_max: f32) -> Option<f32> {
        let y = self.floor?;
        if ray.direction.y >= 0.0 || ray.origin.y <= y {
            return None;
        }
        let t = (y - ray.origin.y) / ray.direction.y;
        (t > 0.0 && t < t_max).then_some(t)
    }
}

/// The fraction of light the object leaves to each pixel's floor under
/// lighting `k` of `stride`, averaged over the floor rays of the pixels
/// within `radius` (a box filter that trades a little softness of the shadow
/// for much less noise).
fn floor_shadows(
    sums: &[PixelSum],
    lights: &[LightSum],
    (k, stride): (usize, usize),
    (w, h): (usize, usize),
    radius: u32,
) -> Vec<f32> {
    let r = radius as isize;
    let ratio = |t: usize| {
        let s = &lights[t * stride + k];
        if s.floor_open > 0.0 {
            (s.floor_lit / s.floor_open).clamp(0.0, 1.0)
        } else {
            1.0
        }
    };
    (0..w * h)
        .into_par_iter()
        .map(|t| {
            if sums[t].floors == 0 {
                return 1.0;
            }
            let (x, y) = ((t % w) as isize, (t / w) as isize);
            let (mut acc, mut weight) = (0.0f32, 0.0f32);
            for ny in (y - r).max(0)..=(y + r).min(h as isize - 1) {
                for nx in (x - r).max(0)..=(x + r).min(w as isize - 1) {
                    let n = ny as usize * w + nx as usize;
                    let s = &sums[n];
                    if s.floors > 0 {
                        acc += s.floors as f32 * ratio(n);
                        weight += s.floors as f32;
                    }
                }
            }
            acc / weight
        })
        .collect()
}

/// Renders `scene` from `camera` under `lighting`.
pub fn render(
    scene: &Scene<'_>,
    camera: &Camera,
    lighting: &Lighting,
    options: &RenderOptions,
) -> RelitImage {
    render_pass(
        scene,
        camera,
        &Pass {
            environment: lighting.environment.as_deref(),
            lightings: vec![lighting],
        },
        options,
    )
    .pop()
    .expect("one image per lighting")
}

/// Renders `scene` from `camera` under each of `lightings`: bit for bit the
/// images [`render`] makes under each, for much less work when lightings
/// share their environment (the same `Arc`, or none), as the point-light
/// setups of [`setups::standard_setups`] share the first one. Those are
/// rendered in one pass that traces the primary rays, samples the textures
/// and draws the environment (with its shadow rays) once for all of them;
/// only each lighting's point lights add rays.
pub fn render_all(
    scene: &Scene<'_>,
    camera: &Camera,
    lightings: &[Lighting],
    options: &RenderOptions,
) -> Vec<RelitImage> {
    let same = |a: &Lighting, b: &Lighting| match (&a.environment, &b.environment) {
        (None, None) => true,
        (Some(x), Some(y)) => Arc::ptr_eq(x, y),
        _ => false,
    };
    let mut images: Vec<Option<RelitImage>> = vec![None; lightings.len()];
    for first in 0..lightings.len() {
        if images[first].is_some() {
            continue;
        }
        let members: Vec<usize> = (first..lightings.len())
            .filter(|&k| images[k].is_none() && same(&lightings[first], &lightings[k]))
            .collect();
        let pass = Pass {
            environment: lightings[first].environment.as_deref(),
            lightings: members.iter().map(|&k| &lightings[k]).collect(),
        };
        for (k, image) in members
            .into_iter()
            .zip(render_pass(scene, camera, &pass, options))
        {
            images[k] = Some(image);
        }
    }
    images.into_iter().flatten().collect()
}

/// Renders one [`Pass`]: an image per lighting.
fn render_pass(
    scene: &Scene<'_>,
    camera: &Camera,
    pass: &Pass<'_>,
    options: &RenderOptions,
) -> Vec<RelitImage> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let count = pass.lightings.len();
    let frame = camera.ray_frame();
    let samples = options.samples.max(1);
    let columns = (samples as f32).sqrt().floor().max(1.0) as u32;
    let rows = samples.div_ceil(columns);
    // The angle one pixel spans, shared by the rays of a pixel.
    let pixel_angle = 2.0 * (camera.fov_y_deg.to_radians() * 0.5).tan() / h.max(1) as f32;
    let footprint = pixel_angle / (samples as f32).sqrt();
    let background =
        options.background.clamp(Vec3::ZERO, Vec3::ONE).powf(GAMMA) / options.exposure.max(1e-6);
    let mut sums = vec![PixelSum::default(); w * h];
    let mut lights = vec![LightSum::default(); w * h * count];
    sums.par_chunks_mut(w.max(1))
        .zip(lights.par_chunks_mut((w * count).max(1)))
        .enumerate()
        .for_each(|(y, (row, row_lights))| {
            let mut shaded = vec![Vec3::ZERO; count];
            let mut floor = vec![(0.0, 0.0); count];
            for (x, (sum, light)) in row.iter_mut().zip(row_lights.chunks_mut(count)).enumerate() {
                let mut rng = Rng::new(
                    options.seed
                        ^ ((y as u64) << 32 | x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                );
                let centre = frame.ray(x as f32 + 0.5, y as f32 + 0.5);
                sum.part_id = scene.closest_hit(&centre).map_or(0, |hit| {
                    (scene.mesh.triangle_parts[hit.triangle as usize] + 1).min(u32::from(u16::MAX))
                        as u16
                });
                for s in 0..samples {
                    let offset = if options.jitter {
                        let (i, j) = (s % columns, s / columns);
                        Vec2::new(
                            (i as f32 + rng.next_f32()) / columns as f32,
                            (j as f32 + rng.next_f32()) / rows as f32,
                        )
                    } else {
                        Vec2::splat(0.5)
                    };
                    let ray = frame.ray(x as f32 + offset.x, y as f32 + offset.y);
                    let hit = scene.closest_hit(&ray);
                    let t_hit = hit.map_or(f32::INFINITY, |h| h.t);
                    if let Some(t) = scene.floor_hit(&ray, t_hit) {
                        scene.floor_light(ray.at(t), pass, &mut rng, &mut floor);
                        for (l, &(lit, open)) in light.iter_mut().zip(&floor) {
                            l.floor_lit += lit;
                            l.floor_open += open;
                        }
                        sum.floors += 1;
                    } else if let Some(hit) = hit {
                        scene.shade(
                            &ray,
                            &hit,
                            pass,
                            footprint,
                            options.mipmaps,
                            &mut rng,
                            &mut shaded,
                        );
                        for (l, s) in light.iter_mut().zip(&shaded) {
                            l.object += *s;
                        }
                        sum.objects += 1;
                    } else {
                        sum.background += 1;
                    }
                }
            }
        });
    let part_ids: Vec<u16> = sums.iter().map(|s| s.part_id).collect();
    let coverage: Vec<f32> = sums
        .iter()
        .map(|s| s.objects as f32 / samples as f32)
        .collect();
    (0..count)
        .map(|k| {
            let shadows = floor_shadows(&sums, &lights, (k, count), (w, h), options.shadow_radius);
            let radiance = sums
                .iter()
                .zip(&shadows)
                .enumerate()
                .map(|(t, (sum, shadow))| {
                    let plain = sum.background as f32 + sum.floors as f32 * shadow;
                    (lights[t * count + k].object + background * plain) / samples as f32
                })
                .collect();
            RelitImage {
                width: camera.width,
                height: camera.height,
                radiance,
                coverage: coverage.clone(),
                part_ids: part_ids.clone(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests;
