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
//! Output `exemplars` is a folder with `<name>.png` per material and
//! `index.json`: an array of `{ name, category, file, tiles, origin,
//! graph_sha256 }` (the digest of the graph text each exemplar was rendered
//! from).

use crate::material::graph::Maps;
use crate::material::image::Image;
use crate::material::library::Library;
use crate::material::png::write_png8;
use crate::render::exemplar::{ExemplarLight, render_exemplar};
use crate::services::ServiceConfig;
use crate::stage::{ArtifactType, Port, Scope, StageContext, StageError, StageKind, Wiring};

/// Tiles across a default exemplar: a rectangle of a quarter, half or all of
/// the exemplar (eq. 1's 128, 256 and 512 of 512 pixels) then spans one, two
/// or four tiles, the range a part shows in the synthetic references
/// (`uv_scale` in [1.5, 3] over parts of about half a UV unit to one and a half).
pub const DEFAULT_TILES: u32 = 4;

/// Radiance of the uniform environment added to the exemplar light
/// ([`ExemplarLight::ambient`]), relative to a white diffuse plane's: at 0.25
/// a white plane gets about a quarter as much from it as from the point light
/// at the centre. Under the point light alone a metal is black but for the
/// highlight in the middle, and a glossy dielectric a dark plane with a hot
/// spot, while a room, or the references, show them in their own colour. On
/// the synthetic Sweet Home 3D references (seeds 0-2, 87 parts) 0.15 to 0.35
/// measured best, top-3 85% against 78% without and 80% at 0.5.
pub const DEFAULT_AMBIENT: f32 = 0.25;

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
        /// Angle in degrees between the light and the camera axis (0: DiffMat's light at the camera; otherwise a distant light, see [`exemplar_light`]).
        pub light_angle: f32 = 0.0,
        /// Only these categories (empty: all).
        pub categories: Vec<String> = Vec::new(),
    }
}

impl StageKind for LibraryExemplars {
    type Params = LibraryExemplarsParams;
    const KIND: &'static str = "library.exemplars";
    const VERSION: u32 = 3;
    const DOC: &'static str = "Renders every procedural material of the library (embedded, plus the workflow's material folders) as a flat DiffMat exemplar: camera and point light above a plane, GGX, `tiles` repeats across, plus a uniform `ambient` environment. Output `exemplars`: `<name>.png` per material and `index.json`.";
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
        let light = exemplar_light(params.ambient, params.light_angle);
        let mut index = Vec::new();
        for e in lib.materials() {
            let m = &e.graph.meta;
            if !params.categories.is_empty() && !params.categories.contains(&m.category) {
                continue;
            }
            ctx.check_cancelled()?;
            let tile = e.graph.evaluate((params.size / params.tiles) as usize);
            let maps = repeat_maps(&tile, params.tiles as usize);
            let img = render_exemplar(&maps, &light);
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

/// The exemplar light: DiffMat's point light at the camera for `angle` 0,
/// otherwise a distant light `angle` degrees off the camera axis, as bright
/// at the plane's centre. At the camera the light's mirror reflection is the
/// middle of the plane, so glossy materials and metals show a blown hot spot
/// and are dark elsewhere, which no view of them in a room resembles; off
/// axis by more than the plane's half-angle, the mirror point lies off the
/// plane and a glossy material shows its colour and a sheen. Off by
/// default: on the synthetic Sweet Home 3D references (seeds 0-2, 87 parts)
/// 40 and 60 degrees raised top-3 (85.1% and 87.4% against 83.9%) but lost
/// top-1 (42.5% against 51.7%): the oblique light also deepens every relief,
/// which the references, lit by a room, show less.
pub fn exemplar_light(ambient: f32, angle: f32) -> ExemplarLight {
    let base = ExemplarLight {
        ambient,
        ..ExemplarLight::default()
    };
    if angle == 0.0 {
        return base;
    }
    let h = base.camera_height;
    let d = FAR_LIGHT * h;
    let (sin, cos) = angle.to_radians().sin_cos();
    ExemplarLight {
        light_position: [-d * sin, 0.0, d * cos],
        intensity: base.intensity.map(|i| i * d * d / (h * h * cos)),
        ..base
    }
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
