//! The `synthetic` diffusion backend: a reference image whose materials,
//! lights and misalignment are known.
//!
//! Each part gets a hidden material from the library ([`choose_materials`]):
//! of the category the dataset item names for it (`part_categories`), or a
//! random one, with its parameters jittered so it is not exactly a library
//! exemplar, evaluated once per item. A view is then rendered
//! ([`render_clean`]) by ray casting the mesh (the geometry G-buffer),
//! shading each visible point with the GGX model of the exemplar renderer
//! under the area lights of a random room ([`super::RoomLighting`]), with
//! shadow rays against the mesh, plus ambient light; exposure is set from the
//! object's brightness, as a photograph's would be. Finally the image is
//! misaligned and colour-jittered ([`super::warp`]). The material's normal
//! map bends the shading normal in the UV tangent frame of
//! [`crate::export::tangents`] (the relighting renderer's): the backend stands
//! in for a photograph of the material, which shows its relief (grout lines,
//! weave, grain) as the rendered exemplars do, and a flat-shaded reference
//! would make every relief material look plainer than its exemplar.

use glam::{Vec2, Vec3, Vec4};
use image::{Rgb, RgbImage};
use serde_json::json;

use super::lighting::RoomLighting;
use super::warp::{ColourJitter, Misalignment};
use super::{PartTruth, ViewTruth};
use crate::export::tangents::vertex_tangents;
use crate::geometry::render::{
    SurfaceHit, linear_to_srgb, luma, orthonormal_basis, ray_offset, render_pixels, srgb_to_linear,
    trace_gbuffer,
};
use crate::geometry::{Bvh, Camera, Mesh, Ray};
use crate::material::graph::Maps;
use crate::material::library::Library;
use crate::services::config::SyntheticConfig;
use crate::util::Rng;

/// The plain light grey backdrop (sRGB) the positive prompt asks for, as it
/// looks under white light; under a room's lights it takes their colour
/// ([`backdrop`]).
pub const BACKGROUND: Rgb<u8> = Rgb([200, 200, 200]);

/// Side of the evaluated material maps.
pub const MAP_SIZE: usize = 256;

/// Standard deviation of the jitter of normalised material parameters. The
/// components of a colour move together (see [`jitter_params`]), so the jitter
/// changes how light or dark a material is, not its hue.
const PARAM_JITTER: f64 = 0.04;

/// Shadow-ray samples per light, as a square grid.
const LIGHT_GRID: u32 = 2;

/// Albedo of the white diffuse reference surface the exposure is metered on.
pub const METER_ALBEDO: f32 = 0.8;

/// The linear value the bright end (90th percentile) of the object would have
/// if it were painted [`METER_ALBEDO`] white. Metering on that, rather than on
/// the rendered colours, keeps the exposure independent of the materials, as a
/// photographer's incident-light meter does: a black marble top stays black
/// instead of being brightened to grey.
pub const EXPOSURE_TARGET: f32 = 0.75;

/// A part's hidden material, evaluated.
#[derive(Debug, Clone)]
pub struct HiddenMaterial {
    pub truth: PartTruth,
    pub maps: Maps,
    /// Material tiles per unit of UV.
    pub uv_scale: f32,
}

/// Draws the hidden material of every part of `mesh`. `part_categories`
/// maps part names to categories (the dataset's ground truth); parts it does
/// not name, or names with a category the library lacks, get a random one.
pub fn choose_materials(
    mesh: &Mesh,
    library: &Library,
    part_categories: Option<&serde_json::Map<String, serde_json::Value>>,
    rng: &mut Rng,
) -> Result<Vec<HiddenMaterial>, String> {
    let categories: Vec<&String> = library
        .categories()
        .iter()
        .filter(|c| library.in_category(c).next().is_some())
        .collect();
    if categories.is_empty() {
        return Err("the material library is empty".into());
    }
    mesh.parts
        .iter()
        .map(|part| {
            let named = part_categories
                .and_then(|m| m.get(&part.name))
                .and_then(|v| v.as_str())
                .filter(|c| library.in_category(c).next().is_some());
            let category = match named {
                Some(c) => c.to_string(),
                None => categories[rng.below(categories.len() as u64) as usize].clone(),
            };
            let entries: Vec<_> = library.in_category(&category).collect();
            let entry = entries[rng.below(entries.len() as u64) as usize];
            let mut graph = entry.graph.clone();
            let params = jitter_params(&graph, rng);
            graph
                .set_params(&params)
                .map_err(|e| format!("material `{}`: {e}", graph.meta.name))?;
            let uv_scale = rng.range_f32(1.5, 3.0);
            Ok(HiddenMaterial {
                truth: PartTruth {
                    part: part.name.clone(),
                    material: graph.meta.name.clone(),
                    category,
                    params: json!({ "values": params, "uv_scale": uv_scale }),
                },
                maps: graph.evaluate(MAP_SIZE),
                uv_scale,
            })
        })
        .collect()
}

/// The graph's normalised parameters, each moved by a normal jitter; the
/// components `name[k]` of one vector parameter share their jitter.
fn jitter_params(graph: &crate::material::graph::Graph, rng: &mut Rng) -> Vec<f32> {
    let mut shared: Vec<(String, f64)> = Vec::new();
    graph
        .params()
        .iter()
        .zip(graph.param_info())
        .map(|(&p, info)| {
            let base = info
                .name
                .split('[')
                .next()
                .unwrap_or(&info.name)
                .to_string();
            let delta = match shared.iter().find(|(name, _)| *name == base) {
                Some((_, d)) => *d,
                None => {
                    let d = PARAM_JITTER * rng.normal();
                    shared.push((base, d));
                    d
                }
            };
            (f64::from(p) + delta).clamp(0.0, 1.0) as f32
        })
        .collect()
}

/// Linear radiance of every pixel (`None` for the background), with the
/// radiance a [`METER_ALBEDO`] white diffuse surface would have there.
fn shade(
    mesh: &Mesh,
    bvh: &Bvh,
    materials: &[HiddenMaterial],
    camera: &Camera,
    lighting: &RoomLighting,
) -> Vec<Option<([f32; 3], f32)>> {
    let gbuffer = trace_gbuffer(mesh, bvh, camera);
    let tangents = vertex_tangents(mesh);
    let eye = camera.eye;
    render_pixels(camera.width, camera.height, |x, y| {
        let hit = gbuffer.get(x, y)?;
        let material = materials.get(hit.part as usize)?;
        let surface = Surface::at(material, hit.uv);
        let n = bent_normal(mesh, &tangents, hit, surface.normal);
        let v = (eye - hit.position).normalize_or_zero();
        let origin = hit.position + hit.geometric_normal * ray_offset(hit);
        // A uniform environment reflects the diffuse albedo plus about F0.
        let m = surface.metallic;
        let mut radiance: [f32; 3] = std::array::from_fn(|k| {
            let a = surface.albedo[k];
            lighting.ambient[k] * ((1.0 - m) * a + 0.04 * (1.0 - m) + a * m)
        });
        let mut white = METER_ALBEDO * luma(lighting.ambient);
        for light in &lighting.lights {
            let ln = Vec3::from_array(light.normal);
            let (t1, t2) = orthonormal_basis(ln);
            let area = light.size * light.size;
            let samples = (LIGHT_GRID * LIGHT_GRID) as f32;
            for i in 0..LIGHT_GRID {
                for j in 0..LIGHT_GRID {
                    let s = (i as f32 + 0.5) / LIGHT_GRID as f32 - 0.5;
                    let t = (j as f32 + 0.5) / LIGHT_GRID as f32 - 0.5;
                    let p = Vec3::from_array(light.position) + (t1 * s + t2 * t) * light.size;
                    let to_light = p - hit.position;
                    let d2 = to_light.length_squared();
                    let l = to_light / d2.sqrt();
                    let cos_light = -l.dot(ln);
                    if cos_light <= 0.0 || l.dot(hit.geometric_normal) <= 0.0 {
                        continue;
                    }
                    if bvh.occluded(&Ray::new(origin, l)) {
                        continue;
                    }
                    let solid = cos_light * area / (d2 * samples);
                    // The meter sees the surface, not its relief.
                    let meter = hit.shading_normal.dot(l).max(0.0) * solid;
                    white += luma(light.radiance) * METER_ALBEDO / std::f32::consts::PI * meter;
                    let n_dot_l = n.dot(l);
                    if n_dot_l <= 0.0 {
                        continue;
                    }
                    let f = surface.brdf(n, v, l);
                    for k in 0..3 {
                        radiance[k] += light.radiance[k] * f[k] * n_dot_l * solid;
                    }
                }
            }
        }
        Some((radiance, white))
    })
}

/// The shading normal at `hit` bent by the tangent-space normal `local`
/// (OpenGL convention: x along +u, y along +v). The normal map cannot turn the
/// surface away from the camera: a bent normal behind the geometric tangent
/// plane, which the map's steepest slopes at grazing views would give, falls
/// back to the unbent one.
fn bent_normal(mesh: &Mesh, tangents: &[Vec4], hit: &SurfaceHit, local: [f32; 3]) -> Vec3 {
    let n = hit.shading_normal;
    let Some(tri) = mesh.triangles.get(hit.triangle as usize) else {
        return n;
    };
    let corners = tri.map(|i| i as usize);
    let weights = {
        let Vec2 { x: u, y: v } = hit.barycentric;
        [1.0 - u - v, u, v]
    };
    let t: Vec3 = corners
        .iter()
        .zip(weights)
        .map(|(&c, w)| tangents[c].truncate() * w)
        .sum();
    let t = t - n * n.dot(t);
    let t = if t.length_squared() > 1e-12 {
        t.normalize()
    } else {
        orthonormal_basis(n).0
    };
    // `n` was turned to face the camera when the triangle is seen from
    // behind; the bitangent keeps the v direction of the unturned frame.
    let facing = if hit
        .geometric_normal
        .dot(mesh.face_normal(hit.triangle as usize))
        < 0.0
    {
        -1.0
    } else {
        1.0
    };
    let b = n.cross(t) * (tangents[corners[0]].w * facing);
    let bent = (t * local[0] + b * local[1] + n * local[2]).normalize_or_zero();
    if bent.dot(hit.geometric_normal) > 0.0 {
        bent
    } else {
        n
    }
}

/// The material at one surface point.
struct Surface {
    /// Linear albedo.
    albedo: [f32; 3],
    roughness: f32,
    metallic: f32,
    /// Tangent-space normal of the normal map.
    normal: [f32; 3],
}

impl Surface {
    fn at(material: &HiddenMaterial, uv: Vec2) -> Self {
        let n = material.maps.size as f32;
        // Maps run down the image; UVs run up (OpenGL).
        let (x, y) = (
            uv.x * material.uv_scale * n - 0.5,
            (1.0 - uv.y) * material.uv_scale * n - 0.5,
        );
        let mut base = [0.0f32; 3];
        material.maps.basecolor.sample(x, y, &mut base);
        let mut rough = [0.0f32];
        material.maps.roughness.sample(x, y, &mut rough);
        let mut metal = [0.0f32];
        material.maps.metallic.sample(x, y, &mut metal);
        let mut normal = [0.0f32; 3];
        material.maps.normal.sample(x, y, &mut normal);
        Self {
            albedo: base.map(|c| c.clamp(0.0, 1.0).powf(2.2)),
            roughness: rough[0].clamp(0.02, 1.0),
            metallic: metal[0].clamp(0.0, 1.0),
            normal,
        }
    }

    /// The GGX BRDF of the exemplar renderer (`crate::render::exemplar`).
    fn brdf(&self, n: Vec3, v: Vec3, l: Vec3) -> [f32; 3] {
        let h = (v + l).normalize_or_zero();
        let (n_l, n_v) = (n.dot(l).max(1e-4), n.dot(v).max(1e-4));
        let (n_h, v_h) = (n.dot(h).max(0.0), v.dot(h).max(0.0));
        let alpha = self.roughness * self.roughness;
        let a2 = alpha * alpha;
        let denom = n_h * n_h * (a2 - 1.0) + 1.0;
        let d = a2 / (std::f32::consts::PI * denom * denom);
        let k = alpha / 2.0;
        let g1 = |x: f32| x / (x * (1.0 - k) + k);
        let g = g1(n_l) * g1(n_v);
        let m = self.metallic;
        std::array::from_fn(|c| {
            let f0 = 0.04 * (1.0 - m) + self.albedo[c] * m;
            let f = f0 + (1.0 - f0) * (1.0 - v_h).powi(5);
            (1.0 - m) * self.albedo[c] / std::f32::consts::PI + d * f * g / (4.0 * n_l * n_v)
        })
    }
}

/// The clean render of one view (sRGB, exposed) and its part ids (0 =
/// background, part `k` = `k + 1`), before any misalignment.
pub fn render_clean(
    mesh: &Mesh,
    bvh: &Bvh,
    materials: &[HiddenMaterial],
    camera: &Camera,
    lighting: &RoomLighting,
) -> RgbImage {
    let radiance = shade(mesh, bvh, materials, camera, lighting);
    let mut peaks: Vec<f32> = radiance.iter().flatten().map(|&(_, white)| white).collect();
    let exposure = if peaks.is_empty() {
        1.0
    } else {
        let at = (peaks.len() - 1) * 9 / 10;
        let (_, p90, _) = peaks.select_nth_unstable_by(at, f32::total_cmp);
        EXPOSURE_TARGET / p90.max(1e-6)
    };
    let backdrop = backdrop(lighting);
    RgbImage::from_fn(camera.width, camera.height, |x, y| {
        match radiance[(y * camera.width + x) as usize] {
            Some((c, _)) => Rgb(c.map(|v| linear_to_srgb(v * exposure))),
            None => backdrop,
        }
    })
}

/// The backdrop under `lighting`: [`BACKGROUND`]'s grey in the colour of the
/// light reaching the object (the irradiance at its centre, ambient
/// included), at the same brightness. The backdrop stands in the room with the
/// object, so a photograph shows the lights' colour cast on it as on the
/// object; a backdrop that stayed neutral under warm lamps would hide the cast
/// that a white balance reads from it.
pub fn backdrop(lighting: &RoomLighting) -> Rgb<u8> {
    let mut irradiance = lighting.ambient.map(|c| c * std::f32::consts::PI);
    for light in &lighting.lights {
        let p = Vec3::from_array(light.position);
        let d2 = p.length_squared().max(1e-6);
        let facing = (-p.normalize_or_zero())
            .dot(Vec3::from_array(light.normal))
            .max(0.0);
        let solid = light.size * light.size * facing / d2;
        for (e, l) in irradiance.iter_mut().zip(light.radiance) {
            *e += l * solid;
        }
    }
    let grey = luma(irradiance);
    if grey <= 0.0 {
        return BACKGROUND;
    }
    let level = srgb_to_linear(BACKGROUND[0]);
    Rgb(irradiance.map(|c| linear_to_srgb(level * c / grey)))
}

/// One synthetic reference: the clean render of `camera` under random room
/// lighting, misaligned and colour-jittered; with what was drawn.
pub fn generate(
    mesh: &Mesh,
    bvh: &Bvh,
    materials: &[HiddenMaterial],
    camera: &Camera,
    view: usize,
    config: &SyntheticConfig,
    rng: &mut Rng,
) -> (RgbImage, ViewTruth) {
    let lighting = RoomLighting::sample(rng, config.lights);
    let clean = render_clean(mesh, bvh, materials, camera, &lighting);
    let misalignment = Misalignment::sample(rng, config);
    let colour = ColourJitter::sample(rng, config);
    let image = colour.apply(&misalignment.warp_rgb(&clean, backdrop(&lighting)));
    (
        image,
        ViewTruth {
            view,
            lighting,
            misalignment,
            colour,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::cube;
    use crate::material::image::Image;

    fn flat_material(part: &str, rgb: [f32; 3], roughness: f32, metallic: f32) -> HiddenMaterial {
        let n = 4;
        HiddenMaterial {
            truth: PartTruth {
                part: part.into(),
                material: "flat".into(),
                category: "plastic".into(),
                params: json!({}),
            },
            maps: Maps {
                size: n,
                basecolor: Image::filled(n, &rgb),
                normal: Image::filled(n, &[0.0, 0.0, 1.0]),
                roughness: Image::filled(n, &[roughness]),
                metallic: Image::filled(n, &[metallic]),
                height: None,
            },
            uv_scale: 1.0,
        }
    }

    fn front_camera() -> Camera {
        Camera::look_at(Vec3::new(0.6, 0.8, 2.5), Vec3::ZERO, 40.0, 64, 64)
    }

    #[test]
    fn the_brdf_conserves_energy_and_is_reciprocal() {
        let s = Surface {
            albedo: [0.8, 0.5, 0.2],
            roughness: 0.5,
            metallic: 0.0,
            normal: [0.0, 0.0, 1.0],
        };
        let n = Vec3::Z;
        let (v, l) = (
            Vec3::new(0.3, 0.1, 1.0).normalize(),
            Vec3::new(-0.5, 0.2, 1.0).normalize(),
        );
        assert_eq!(s.brdf(n, v, l), s.brdf(n, l, v));
        // Directional albedo (integral of f cos over the hemisphere) stays below 1.
        let mut rng = Rng::new(1);
        let samples = 20_000;
        let mut albedo = [0.0f64; 3];
        for _ in 0..samples {
            let (u1, u2) = (rng.next_f32(), rng.next_f32());
            let r = u1.sqrt();
            let phi = std::f32::consts::TAU * u2;
            let l = Vec3::new(r * phi.cos(), r * phi.sin(), (1.0 - u1).sqrt());
            // Cosine-weighted sampling: pdf = cos / pi.
            let f = s.brdf(n, v, l);
            for k in 0..3 {
                albedo[k] += f64::from(f[k] * std::f32::consts::PI) / samples as f64;
            }
        }
        for (k, a) in albedo.iter().enumerate() {
            assert!(*a < 1.0, "channel {k}: {a}");
            assert!(*a > f64::from(s.albedo[k]) * 0.9, "channel {k}: {a}");
        }
    }

    #[test]
    fn normal_maps_bend_the_normal_along_the_uv_axes() {
        // The cube's +z face has u along +x and v along +y.
        let mesh = cube(0.4);
        let bvh = Bvh::new(&mesh);
        let camera = Camera::look_at(Vec3::new(0.0, 0.0, 3.0), Vec3::ZERO, 30.0, 33, 33);
        let gbuffer = trace_gbuffer(&mesh, &bvh, &camera);
        let hit = gbuffer.get(16, 16).unwrap();
        assert!(hit.shading_normal.abs_diff_eq(Vec3::Z, 1e-5));
        let tangents = vertex_tangents(&mesh);
        let (s, c) = (0.6f32, 0.8f32);
        let bent = |local| bent_normal(&mesh, &tangents, hit, local);
        assert!(bent([s, 0.0, c]).abs_diff_eq(Vec3::new(s, 0.0, c), 1e-5));
        assert!(bent([0.0, s, c]).abs_diff_eq(Vec3::new(0.0, s, c), 1e-5));
        assert!(bent([0.0, 0.0, 1.0]).abs_diff_eq(Vec3::Z, 1e-5));
        // A normal turned away from the camera is not used.
        assert!(bent([1.0, 0.0, -0.2]).abs_diff_eq(Vec3::Z, 1e-5));
    }

    #[test]
    fn relief_shows_in_the_reference() {
        // A normal map of alternating slopes along u: without the normal map
        // the render would be that of a flat material.
        let mesh = cube(0.4);
        let bvh = Bvh::new(&mesh);
        let mut ridged = flat_material("cube", [0.6, 0.6, 0.6], 0.8, 0.0);
        let n = 8;
        ridged.maps.size = n;
        ridged.maps.normal = Image::zeros(n, 3);
        for (t, px) in ridged.maps.normal.data.chunks_mut(3).enumerate() {
            let s = if (t % n) / 2 % 2 == 0 { 0.7f32 } else { -0.7 };
            px.copy_from_slice(&[s, 0.0, (1.0 - s * s).sqrt()]);
        }
        let flat = flat_material("cube", [0.6, 0.6, 0.6], 0.8, 0.0);
        // One light in front, to the side: every visible face gets some of it.
        let position = Vec3::new(1.5, 1.2, 1.8);
        let lighting = RoomLighting {
            ambient: [0.02; 3],
            lights: vec![super::super::AreaLight {
                position: position.to_array(),
                normal: (-position).normalize().to_array(),
                size: 0.6,
                radiance: [4.0; 3],
            }],
        };
        let render = |m: &HiddenMaterial| {
            render_clean(
                &mesh,
                &bvh,
                std::slice::from_ref(m),
                &front_camera(),
                &lighting,
            )
        };
        let (a, b) = (render(&ridged), render(&flat));
        let ids = trace_gbuffer(&mesh, &bvh, &front_camera()).part_ids();
        let diffs: Vec<i32> = a
            .pixels()
            .zip(b.pixels())
            .zip(&ids)
            .filter(|(_, id)| **id > 0)
            .map(|((p, q), _)| i32::from(p.0[1]) - i32::from(q.0[1]))
            .collect();
        let changed = diffs.iter().filter(|&&d| d.abs() > 4).count();
        assert!(
            changed > diffs.len() / 2,
            "{changed} of {} pixels changed",
            diffs.len()
        );
    }

    #[test]
    fn the_backdrop_takes_the_colour_of_the_lights_at_the_same_brightness() {
        let lamp = |radiance: [f32; 3]| RoomLighting {
            ambient: [0.0; 3],
            lights: vec![super::super::AreaLight {
                position: [0.0, 2.0, 0.0],
                normal: [0.0, -1.0, 0.0],
                size: 1.0,
                radiance,
            }],
        };
        let luminance = |p: Rgb<u8>| luma(p.0.map(srgb_to_linear));
        assert_eq!(backdrop(&lamp([3.0, 3.0, 3.0])), BACKGROUND);
        let warm = backdrop(&lamp([4.0, 2.9, 1.7]));
        assert!(warm[0] > BACKGROUND[0] && warm[2] < warm[1] && warm[1] < warm[0]);
        let cool = backdrop(&lamp([2.8, 2.9, 3.0]));
        assert!(cool[2] > cool[0]);
        for p in [warm, cool] {
            let ratio = luminance(p) / luminance(BACKGROUND);
            assert!((ratio - 1.0).abs() < 0.02, "{p:?}: {ratio}");
        }
        // With no light at all the prompt's grey is kept.
        assert_eq!(backdrop(&lamp([0.0; 3])), BACKGROUND);
    }

    #[test]
    fn a_lit_cube_shows_its_colour_on_the_backdrop() {
        let mesh = cube(0.4);
        let bvh = Bvh::new(&mesh);
        let red = flat_material("cube", [0.8, 0.1, 0.1], 0.7, 0.0);
        let lighting = RoomLighting::sample(&mut Rng::new(2), 3);
        let image = render_clean(&mesh, &bvh, &[red], &front_camera(), &lighting);
        assert_eq!(*image.get_pixel(0, 0), backdrop(&lighting));
        let ids = trace_gbuffer(&mesh, &bvh, &front_camera()).part_ids();
        let object: Vec<&Rgb<u8>> = image
            .pixels()
            .zip(&ids)
            .filter(|(_, id)| **id > 0)
            .map(|(p, _)| p)
            .collect();
        assert!(object.len() > 200);
        let mean =
            |k: usize| object.iter().map(|p| f64::from(p.0[k])).sum::<f64>() / object.len() as f64;
        assert!(
            mean(0) > 2.0 * mean(1) && mean(0) > 2.0 * mean(2),
            "{} {} {}",
            mean(0),
            mean(1),
            mean(2)
        );
        // Exposure puts the bright end near the target, not clipped everywhere.
        let clipped = object.iter().filter(|p| p.0[0] == 255).count();
        assert!(clipped < object.len() / 4, "{clipped} of {}", object.len());
    }

    #[test]
    fn references_are_reproducible_and_record_their_misalignment() {
        let mesh = cube(0.4);
        let bvh = Bvh::new(&mesh);
        let grey = flat_material("cube", [0.5, 0.5, 0.5], 0.5, 0.0);
        let config = match crate::services::ServiceConfig::with_protocol(
            "s",
            "synthetic",
            std::path::Path::new("."),
        )
        .unwrap()
        .backend
        {
            crate::services::BackendConfig::Synthetic(c) => c,
            _ => unreachable!(),
        };
        let camera = front_camera();
        let (a, truth) = generate(
            &mesh,
            &bvh,
            std::slice::from_ref(&grey),
            &camera,
            3,
            &config,
            &mut Rng::new(9),
        );
        let (b, _) = generate(
            &mesh,
            &bvh,
            std::slice::from_ref(&grey),
            &camera,
            3,
            &config,
            &mut Rng::new(9),
        );
        assert_eq!(a, b);
        assert_eq!(truth.view, 3);
        // The recorded misalignment maps the clean render onto the reference.
        let clean = render_clean(&mesh, &bvh, &[grey], &camera, &truth.lighting);
        let expected = truth.colour.apply(
            &truth
                .misalignment
                .warp_rgb(&clean, backdrop(&truth.lighting)),
        );
        assert_eq!(a, expected);
    }

    #[test]
    fn materials_follow_the_item_categories_when_given() {
        let library = Library::embedded().unwrap();
        let mesh = cube(0.4);
        let mut cats = serde_json::Map::new();
        cats.insert(mesh.parts[0].name.clone(), json!("wood"));
        let chosen = choose_materials(&mesh, &library, Some(&cats), &mut Rng::new(4)).unwrap();
        assert_eq!(chosen.len(), mesh.parts.len());
        assert_eq!(chosen[0].truth.category, "wood");
        assert!(library.get(&chosen[0].truth.material).is_some());
        assert_eq!(chosen[0].maps.size, MAP_SIZE);
        let again = choose_materials(&mesh, &library, Some(&cats), &mut Rng::new(4)).unwrap();
        assert_eq!(again[0].truth, chosen[0].truth);
    }
}
