//! The per-run `library.exemplars` stage: renders every library material as a
//! DiffMat flat exemplar, for `materials.match` to compare against.
//!
//! ```toml
//! [stage.exemplars]
//! kind = "library.exemplars"
//! params = { size = 512 }
//! ```
//!
//! Each exemplar shows `tiles` x `tiles` repeats of the material's unit
//! square: the graph is evaluated once at `size / tiles` pixels and its maps
//! are repeated before the render, so the plane and its light are DiffMat's
//! and only the texture is denser. Several tiles are needed because eq. 1's
//! largest rectangle is the whole exemplar, and the synthetic references (and
//! real objects) show one to four tiles across a part: with one tile per
//! exemplar no rectangle has their texture frequency.
//!
//! The light is a soft studio light rather than DiffMat's point light at the
//! camera (see [`exemplar_lights`]), and the render is exposed, clipped and
//! sRGB-encoded the way a photograph, and the synthetic references, are (see
//! [`render_lit`]): eq. 1 compares an exemplar with a photograph of an
//! object, so the two should differ by material, not by the light's hot spot
//! or by their tone curves. On the synthetic Sweet Home 3D references (87
//! parts per three seeds, oracle agent, built-in features) this raised top-1 /
//! top-3 from 57.5% / 83.9% to 57.5% / 88.5% on seeds 0-2, from 57.5% /
//! 78.2% to 63.2% / 82.8% on seeds 3-5 (both used to choose the defaults),
//! and from 65.5% / 88.5% to 67.8% / 88.5% on held-out seeds 6-8.
//!
//! Output `exemplars` is a folder with `<name>.png` per material and
//! `index.json`: an array of `{ name, category, file, tiles, origin,
//! graph_sha256 }` (the digest of the graph text each exemplar was rendered
//! from).

use crate::geometry::render::linear_to_srgb;
use crate::material::graph::Maps;
use crate::material::image::Image;
use crate::material::library::Library;
use crate::material::png::write_png8;
use crate::render::exemplar::{ExemplarLight, exemplar_radiance};
use crate::render::texture::flat_maps;
use crate::services::ServiceConfig;
use crate::services::synthetic::diffusion;
use crate::stage::{ArtifactType, Port, Scope, StageContext, StageError, StageKind, Wiring};

/// Tiles across a default exemplar: a rectangle of a quarter, half or all of
/// the exemplar (eq. 1's 128, 256 and 512 of 512 pixels) then spans one, two
/// or four tiles, the range a part shows in the synthetic references
/// (`uv_scale` in [1.5, 3] over parts of about half a UV unit to one and a half).
pub const DEFAULT_TILES: u32 = 4;

/// Radiance of the uniform environment added to the exemplar lights
/// ([`ExemplarLight::ambient`]), relative to a white diffuse plane's: at 0.4
/// a white plane gets about 0.4 times as much from it as from the lights,
/// about the share of the synthetic references' ambient light in their
/// rooms. Under lights alone a metal is black but where it mirrors them,
/// while a room, or the references, show it in its own colour. On the
/// synthetic Sweet Home 3D references (87 parts per three seeds, oracle
/// agent, the default lights) top-1 / top-3 were 56.3% / 82.8% at 0.1,
/// 57.5% / 87.4% at 0.25, 57.5% / 88.5% at 0.4 and 60.9% / 87.4% at 0.6 on
/// seeds 0-2, and 60.9% / 81.6%, 63.2% / 82.8% and 60.9% / 82.8% at 0.25,
/// 0.4 and 0.6 on seeds 3-5.
pub const DEFAULT_AMBIENT: f32 = 0.4;

/// Distant lights of the default exemplar, at equal steps around the camera
/// axis (see [`exemplar_lights`]): four is the fewest that light rows and
/// columns alike and cancel each other's slopes.
pub const DEFAULT_LIGHTS: u32 = 4;

/// Angle in degrees between each default exemplar light and the camera axis
/// (see [`exemplar_lights`]). At 45 degrees the mirror points lie just past
/// the plane's corners, and polished metals still show hot corners; at 60
/// they lie well off it. On the synthetic Sweet Home 3D references (ambient
/// 0.25, 87 parts per three seeds) 45 and 60 degrees gave top-1 / top-3
/// 58.6% / 86.2% and 57.5% / 87.4% on seeds 0-2, and 58.6% / 79.3% and
/// 60.9% / 81.6% on seeds 3-5, against 57.5% / 83.9% and 57.5% / 78.2%
/// under DiffMat's light (with its 2.2 gamma).
pub const DEFAULT_LIGHT_ANGLE: f32 = 60.0;

/// The `library.exemplars` stage kind.
pub struct LibraryExemplars;

crate::stage_params! {
    /// Params of `library.exemplars`.
    pub struct LibraryExemplarsParams {
        /// Side of each exemplar in pixels (the largest matching scale of eq. 1 is 512).
        pub size: u32 = 512,
        /// Repeats of the material's unit square across each exemplar (see the module docs).
        pub tiles: u32 = DEFAULT_TILES,
        /// Radiance of a uniform environment added to the point light, relative to a white diffuse plane's (0: DiffMat's light alone).
        pub ambient: f32 = DEFAULT_AMBIENT,
        /// Angle in degrees between the lights and the camera axis (0: DiffMat's single point light at the camera; see [`exemplar_lights`]).
        pub light_angle: f32 = DEFAULT_LIGHT_ANGLE,
        /// Distant lights at equal steps around the camera axis, sharing the light (ignored at `light_angle` 0).
        pub lights: u32 = DEFAULT_LIGHTS,
        /// Only these categories (empty: all).
        pub categories: Vec<String> = Vec::new(),
    }
}

impl StageKind for LibraryExemplars {
    type Params = LibraryExemplarsParams;
    const KIND: &'static str = "library.exemplars";
    const VERSION: u32 = 4;
    const DOC: &'static str = "Renders every procedural material of the library (embedded, plus the workflow's material folders) as a flat exemplar: camera above a plane, GGX, `tiles` repeats across, lit by `lights` distant lights `light_angle` degrees off the camera axis (0: DiffMat's point light at the camera) plus a uniform `ambient` environment, exposed, clipped and sRGB-encoded like a photograph. Output `exemplars`: `<name>.png` per material and `index.json`.";
    const SCOPE: Scope = Scope::Run;

    fn inputs(_: &Self::Params) -> Option<Vec<Port>> {
        Some(Vec::new())
    }

    fn reads_library(_: &Self::Params, _: Option<&ServiceConfig>) -> bool {
        true
    }

    fn outputs(_: &Self::Params) -> Vec<Port> {
        vec![Port::new(
            "exemplars",
            ArtifactType::Images,
            "one exemplar PNG per material, and index.json",
        )]
    }

    fn validate(params: &Self::Params, _: &Wiring<'_>) -> Result<(), String> {
        if !(8..=4096).contains(&params.size) {
            return Err(format!(
                "param `size` = {} should be in [8, 4096]",
                params.size
            ));
        }
        if !(params.ambient.is_finite() && params.ambient >= 0.0) {
            return Err(format!(
                "param `ambient` = {} should be >= 0",
                params.ambient
            ));
        }
        if !(params.light_angle.is_finite() && (0.0..=80.0).contains(&params.light_angle)) {
            return Err(format!(
                "param `light_angle` = {} should be in [0, 80] degrees",
                params.light_angle
            ));
        }
        if !(1..=16).contains(&params.lights) {
            return Err(format!(
                "param `lights` = {} should be in [1, 16]",
                params.lights
            ));
        }
        if params.tiles == 0 || params.size % params.tiles != 0 {
            return Err(format!(
                "param `tiles` = {} should be at least 1 and divide `size` = {}",
                params.tiles, params.size
            ));
        }
        Ok(())
    }

    fn run(params: &Self::Params, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let mut lib = Library::embedded().map_err(|e| StageError::internal(e.to_string()))?;
        for dir in ctx.material_dirs {
            lib = Library::with_user_dir_onto(lib, dir)
                .map_err(|e| StageError::input(e.to_string()))?;
        }
        let out = ctx.output("exemplars")?;
        let lights = exemplar_lights(params.ambient, params.light_angle, params.lights);
        let gain = exposure(&lights);
        let mut index = Vec::new();
        for e in lib.materials() {
            let m = &e.graph.meta;
            if !params.categories.is_empty() && !params.categories.contains(&m.category) {
                continue;
            }
            ctx.check_cancelled()?;
            let tile = e.graph.evaluate((params.size / params.tiles) as usize);
            let maps = repeat_maps(&tile, params.tiles as usize);
            let img = render_lit(&maps, &lights, gain);
            let file = format!("{}.png", m.name);
            write_png8(&img, &out.join(&file)).map_err(|e| StageError::io(e.to_string()))?;
            index.push(serde_json::json!({
                "name": m.name,
                "category": m.category,
                "file": file,
                "tiles": params.tiles,
                "origin": e.origin,
                "graph_sha256": crate::util::sha256_hex(e.graph.to_toml().as_bytes()),
            }));
        }
        let text = serde_json::to_string_pretty(&index)
            .map_err(|e| StageError::internal(e.to_string()))?;
        std::fs::write(out.join("index.json"), text)
            .map_err(|e| StageError::io(format!("cannot write `index.json`: {e}")))?;
        ctx.notes.insert("materials".into(), index.len().into());
        Ok(())
    }
}

/// Distance of an off-axis exemplar light, in camera heights: far enough
/// that it lights the plane almost uniformly, as a distant lamp would.
const FAR_LIGHT: f32 = 40.0;

/// The exemplar lights: DiffMat's point light at the camera for `angle` 0;
/// otherwise `count` distant lights, `angle` degrees off the camera axis at
/// equal steps around it (starting half a step off the plane's axes, so that
/// rows and columns are lit alike), sharing the intensity that puts the
/// point light's irradiance on the plane's centre; the uniform environment
/// `ambient` is added once.
///
/// Why several lights off the axis: with the light at the camera, its mirror
/// reflection is the middle of the plane, so glossy materials and metals
/// show a blown hot spot and are dark elsewhere, which no view of them in a
/// room resembles; more than the plane's half-angle (31 degrees to an edge)
/// off the axis, the mirror point lies off the plane and a glossy material
/// shows its colour, a sheen and the glints of its relief. One oblique light
/// deepens every relief into a one-sided shading that a room, lit from
/// several sides, shows less; lights spread evenly around the axis cancel
/// each other's slopes to first order (their summed `n.l` follows the
/// normal's vertical component, as under the camera light), so relief keeps
/// the contrast it has under DiffMat's light.
pub fn exemplar_lights(ambient: f32, angle: f32, count: u32) -> Vec<ExemplarLight> {
    let base = ExemplarLight {
        ambient,
        ..ExemplarLight::default()
    };
    if angle == 0.0 {
        return vec![base];
    }
    let h = base.camera_height;
    let d = FAR_LIGHT * h;
    let (sin, cos) = angle.to_radians().sin_cos();
    let count = count.max(1);
    (0..count)
        .map(|k| {
            let azimuth = std::f32::consts::TAU * (k as f32 + 0.5) / count as f32;
            let (sa, ca) = azimuth.sin_cos();
            ExemplarLight {
                light_position: [d * sin * ca, d * sin * sa, d * cos],
                intensity: base
                    .intensity
                    .map(|i| i * d * d / (h * h * cos * count as f32)),
                ambient: if k == 0 { ambient } else { 0.0 },
                ..base.clone()
            }
        })
        .collect()
}

/// The linear gain that exposes an exemplar under `lights` as the synthetic
/// references are exposed: a flat white diffuse plane
/// ([`diffusion::METER_ALBEDO`]) averages
/// [`diffusion::EXPOSURE_TARGET`], as in a photograph metered on
/// the object. The headroom above it keeps most of a glossy material's sheen
/// from clipping.
pub fn exposure(lights: &[ExemplarLight]) -> f32 {
    let white = flat_maps(16, [diffusion::METER_ALBEDO.powf(1.0 / 2.2); 3], 1.0, 0.0);
    let radiance = total_radiance(&white, lights);
    let mean =
        radiance.data.iter().map(|&v| f64::from(v)).sum::<f64>() / radiance.data.len() as f64;
    if mean > 0.0 {
        (f64::from(diffusion::EXPOSURE_TARGET) / mean) as f32
    } else {
        1.0
    }
}

/// The linear radiance of `maps` under all of `lights`, added up.
fn total_radiance(maps: &Maps, lights: &[ExemplarLight]) -> Image {
    let mut lights = lights.iter();
    let Some(first) = lights.next() else {
        return Image::zeros(maps.size, 3);
    };
    let mut sum = exemplar_radiance(maps, first);
    for light in lights {
        let more = exemplar_radiance(maps, light);
        sum.data
            .iter_mut()
            .zip(&more.data)
            .for_each(|(a, b)| *a += b);
    }
    sum
}

/// The exemplar of `maps` under `lights`, in display values: linear radiance
/// times `gain`, clipped at white and sRGB-encoded, as the synthetic
/// references, the scene renderer and a camera's JPEG are (the matcher reads
/// both through the same sRGB decoding). DiffMat's renderer rolls off above a
/// knee and encodes with a plain 2.2 gamma, which lifts the shadows of dark
/// materials above a photograph's.
pub fn render_lit(maps: &Maps, lights: &[ExemplarLight], gain: f32) -> Image {
    let mut img = total_radiance(maps, lights);
    img.data
        .iter_mut()
        .for_each(|v| *v = f32::from(linear_to_srgb(*v * gain)) / 255.0);
    img
}

/// `maps` repeated `tiles` x `tiles` times (the maps of a tileable material).
fn repeat_maps(maps: &Maps, tiles: usize) -> Maps {
    let repeat = |img: &Image| {
        let (n, c) = (img.n, img.c);
        Image::from_rows(n * tiles, c, |j, row| {
            let src = &img.data[(j % n) * n * c..(j % n + 1) * n * c];
            row.chunks_mut(n * c)
                .for_each(|chunk| chunk.copy_from_slice(src));
        })
    };
    Maps {
        size: maps.size * tiles,
        basecolor: repeat(&maps.basecolor),
        normal: repeat(&maps.normal),
        roughness: repeat(&maps.roughness),
        metallic: repeat(&maps.metallic),
        height: maps.height.as_ref().map(repeat),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::render::{luma, srgb_decode};

    #[test]
    fn lights_spread_evenly_around_the_axis_and_keep_the_irradiance() {
        let lights = exemplar_lights(0.3, 60.0, 4);
        assert_eq!(lights.len(), 4);
        let base = ExemplarLight::default();
        let centre_irradiance = |l: &ExemplarLight| {
            let p = l.light_position;
            let d2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
            l.intensity[0] * p[2] / d2.sqrt() / d2
        };
        let total: f32 = lights.iter().map(centre_irradiance).sum();
        let want = base.intensity[0] / (base.camera_height * base.camera_height);
        assert!((total / want - 1.0).abs() < 1e-4, "{total} against {want}");
        for (k, l) in lights.iter().enumerate() {
            let p = l.light_position;
            let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
            assert!((r.atan2(p[2]).to_degrees() - 60.0).abs() < 1e-3);
            let azimuth = p[1].atan2(p[0]).to_degrees().rem_euclid(360.0);
            assert!(
                (azimuth - (45.0 + 90.0 * k as f32)).abs() < 1e-3,
                "{azimuth}"
            );
            assert_eq!(l.ambient, if k == 0 { 0.3 } else { 0.0 });
        }
        // Angle 0 is DiffMat's light at the camera.
        assert_eq!(
            exemplar_lights(0.3, 0.0, 4),
            vec![ExemplarLight {
                ambient: 0.3,
                ..base
            }]
        );
    }

    #[test]
    fn a_white_plane_is_exposed_as_the_references_meter_it() {
        let lights = exemplar_lights(DEFAULT_AMBIENT, DEFAULT_LIGHT_ANGLE, DEFAULT_LIGHTS);
        let white = diffusion::METER_ALBEDO.powf(1.0 / 2.2);
        let img = render_lit(
            &flat_maps(32, [white; 3], 1.0, 0.0),
            &lights,
            exposure(&lights),
        );
        let lin: Vec<f32> = img.data.iter().map(|&v| srgb_decode(v)).collect();
        let mean = lin.iter().sum::<f32>() / lin.len() as f32;
        assert!((mean - diffusion::EXPOSURE_TARGET).abs() < 0.01, "{mean}");
        // Distant lights light the plane evenly, unlike the point light at the camera.
        let (lo, hi) = lin
            .iter()
            .fold((f32::MAX, 0.0f32), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        assert!(hi / lo < 1.1, "{lo} .. {hi}");
        // A dark grey is encoded by the sRGB curve, not a plain 2.2 gamma.
        let dark = flat_maps(4, [0.1; 3], 1.0, 0.0);
        let radiance = total_radiance(&dark, &lights).data[0] * exposure(&lights);
        let dark = render_lit(&dark, &lights, exposure(&lights));
        let srgb = f32::from(linear_to_srgb(radiance)) / 255.0;
        assert_eq!(dark.data[0], srgb);
        assert!(srgb < radiance.powf(1.0 / 2.2) - 0.01, "{srgb}");
    }

    #[test]
    fn a_polished_metal_shows_its_colour_without_a_hot_spot() {
        // Polished copper: under DiffMat's light it is a blown disc in the
        // middle of a dark plane; under the studio lights, evenly its colour.
        let copper = flat_maps(64, [0.95, 0.64, 0.54], 0.15, 1.0);
        let spread = |lights: &[ExemplarLight]| {
            let img = render_lit(&copper, lights, exposure(lights));
            let lum = |x: usize, y: usize| {
                let t = 3 * (y * 64 + x);
                luma([0, 1, 2].map(|c| srgb_decode(img.data[t + c])))
            };
            let centre = lum(32, 32);
            let corners = [lum(0, 0), lum(63, 0), lum(0, 63), lum(63, 63)];
            let red_over_blue = srgb_decode(img.data[3 * (32 * 64 + 32)])
                / srgb_decode(img.data[3 * (32 * 64 + 32) + 2]).max(1e-6);
            (centre / corners.iter().sum::<f32>() * 4.0, red_over_blue)
        };
        let (camera, _) = spread(&exemplar_lights(DEFAULT_AMBIENT, 0.0, 1));
        let (studio, tint) = spread(&exemplar_lights(
            DEFAULT_AMBIENT,
            DEFAULT_LIGHT_ANGLE,
            DEFAULT_LIGHTS,
        ));
        assert!(camera > 3.0, "{camera}");
        assert!((0.7..1.4).contains(&studio), "{studio}");
        // The centre is copper-coloured, not a white highlight.
        assert!(tint > 1.5, "{tint}");
    }

    #[test]
    fn repeated_maps_are_periodic_copies_of_the_tile() {
        let lib = Library::embedded().unwrap();
        let graph = &lib.materials()[0].graph;
        let tile = graph.evaluate(8);
        let big = repeat_maps(&tile, 3);
        assert_eq!((big.size, big.basecolor.n, big.normal.n), (24, 24, 24));
        for (j, i) in [(0, 0), (5, 17), (23, 9), (16, 23)] {
            for c in 0..3 {
                assert_eq!(
                    big.basecolor.data[(j * 24 + i) * 3 + c],
                    tile.basecolor.data[((j % 8) * 8 + i % 8) * 3 + c]
                );
            }
            assert_eq!(
                big.roughness.data[j * 24 + i],
                tile.roughness.data[(j % 8) * 8 + i % 8]
            );
        }
    }
}
