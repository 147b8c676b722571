//! Everything `views.select` computes for one mesh: the candidate masks and
//! their part pixel counts, the selection, and the images of the chosen views
//! (part mask, depth, normal, white render), plus the `selection` JSON.
//!
//! Kept apart from the stage so tests and benchmarks run it without a workflow.

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use serde_json::json;

use super::bvh::Bvh;
use super::error::GeometryError;
use super::mesh::Mesh;
use super::render::{
    WhiteRenderOptions, depth_image, encode_png, mask_image, normal_image, part_mask,
    part_pixel_counts, trace_gbuffer, white_render,
};
use super::views::{
    CandidateView, Coverage, DEFAULT_PIXEL_THRESHOLD, Selection, ViewGrid, select_views,
};

/// Settings of view selection and of the images rendered for it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViewSelectOptions {
    /// The candidate cameras.
    pub grid: ViewGrid,
    /// Pixels a part needs in its view.
    pub threshold: u64,
    /// The white-material render.
    pub white: WhiteRenderOptions,
}

impl Default for ViewSelectOptions {
    fn default() -> Self {
        ViewSelectOptions {
            grid: ViewGrid::default(),
            threshold: DEFAULT_PIXEL_THRESHOLD,
            white: WhiteRenderOptions::default(),
        }
    }
}

/// The images of one selected view, as PNG bytes.
#[derive(Debug, Clone)]
pub struct RenderedView {
    pub view: CandidateView,
    pub mask_png: Vec<u8>,
    pub depth_png: Vec<u8>,
    /// The view depth mapped to the darkest and brightest depth levels.
    pub depth_range: Option<(f32, f32)>,
    pub normal_png: Vec<u8>,
    pub white_png: Vec<u8>,
}

/// The outcome of [`select_and_render`].
#[derive(Debug, Clone)]
pub struct ViewSet {
    pub candidates: Vec<CandidateView>,
    /// `counts[part][view]`: pixels of each part in each candidate mask.
    pub counts: Vec<Vec<u64>>,
    pub selection: Selection,
    /// The selected views, in `selection.views` order.
    pub rendered: Vec<RenderedView>,
    /// Time spent tracing the candidate masks.
    pub mask_time: Duration,
}

/// The candidate cameras and `counts[part][view]`, the pixels of each part in
/// each candidate's mask.
pub fn candidate_counts(
    mesh: &Mesh,
    bvh: &Bvh,
    grid: &ViewGrid,
) -> Result<(Vec<CandidateView>, Vec<Vec<u64>>), GeometryError> {
    let (center, radius) = mesh.bounding_sphere();
    let candidates = grid.candidates(center, radius)?;
    let mut counts = vec![vec![0u64; candidates.len()]; mesh.parts.len()];
    for view in &candidates {
        let ids = part_mask(mesh, bvh, &view.camera);
        for (p, c) in part_pixel_counts(&ids, mesh.parts.len())
            .into_iter()
            .enumerate()
        {
            counts[p][view.index] = c;
        }
    }
    Ok((candidates, counts))
}

/// Renders every candidate mask, selects views, renders the selected views.
pub fn select_and_render(
    mesh: &Mesh,
    bvh: &Bvh,
    options: &ViewSelectOptions,
) -> Result<ViewSet, GeometryError> {
    let start = Instant::now();
    let (candidates, counts) = candidate_counts(mesh, bvh, &options.grid)?;
    let mask_time = start.elapsed();
    let selection = select_views(&counts, options.grid.front_index(), options.threshold);
    let mut rendered = Vec::with_capacity(selection.views.len());
    for &v in &selection.views {
        let view = candidates[v];
        let camera = view.camera;
        let gbuffer = trace_gbuffer(mesh, bvh, &camera);
        let name = |kind: &str| format!("view {v} {kind}");
        let mask = mask_image(&gbuffer.part_ids(), camera.width, camera.height);
        let (depth, depth_range) = depth_image(&gbuffer);
        let white = white_render(
            bvh,
            &gbuffer,
            &WhiteRenderOptions {
                seed: options.white.seed ^ v as u64,
                ..options.white
            },
        );
        rendered.push(RenderedView {
            view,
            mask_png: encode_png(&mask, &name("mask"))?,
            depth_png: encode_png(&depth, &name("depth"))?,
            depth_range,
            normal_png: encode_png(&normal_image(&gbuffer), &name("normal"))?,
            white_png: encode_png(&white, &name("white"))?,
        });
    }
    Ok(ViewSet {
        candidates,
        counts,
        selection,
        rendered,
        mask_time,
    })
}

/// Human-readable notes about parts that did not reach the threshold.
pub fn coverage_warnings(mesh: &Mesh, set: &ViewSet, threshold: u64) -> Vec<String> {
    set.selection
        .parts
        .iter()
        .zip(&mesh.parts)
        .filter_map(|(a, part)| match a.coverage {
            Coverage::Ok => None,
            Coverage::BelowThreshold => Some(format!(
                "part `{}` has at most {} pixels in any candidate view (threshold {threshold}); assigned view {}",
                part.name,
                a.pixels,
                a.view.map_or(String::from("none"), |v| v.to_string())
            )),
            Coverage::Invisible => Some(format!("part `{}` is not visible in any candidate view", part.name)),
        })
        .collect()
}

/// The `selection` document: selected views with their cameras, the view of
/// each part, the full count matrix, the candidates and the selection steps.
pub fn selection_json(
    mesh: &Mesh,
    set: &ViewSet,
    options: &ViewSelectOptions,
) -> serde_json::Value {
    let camera_json = |v: &CandidateView| {
        json!({
            "index": v.index,
            "elevation": v.elevation_deg,
            "azimuth": v.azimuth_deg,
            "eye": v.camera.eye.to_array(),
            "target": v.camera.target.to_array(),
            "up": v.camera.up.to_array(),
            "fov": v.camera.fov_y_deg,
            "width": v.camera.width,
            "height": v.camera.height,
        })
    };
    let views: Vec<serde_json::Value> = set
        .rendered
        .iter()
        .map(|r| {
            let mut v = camera_json(&r.view);
            let parts: Vec<&str> = set
                .selection
                .parts
                .iter()
                .zip(&mesh.parts)
                .filter(|(a, _)| a.view == Some(r.view.index))
                .map(|(_, p)| p.name.as_str())
                .collect();
            v["parts"] = json!(parts);
            v["depth_range"] = json!(r.depth_range.map(|(near, far)| [near, far]));
            v
        })
        .collect();
    let parts: Vec<serde_json::Value> = set
        .selection
        .parts
        .iter()
        .zip(&mesh.parts)
        .enumerate()
        .map(|(p, (a, part))| {
            json!({
                "index": p,
                "mask_id": p + 1,
                "name": part.name,
                "view": a.view,
                "pixels": a.pixels,
                "coverage": a.coverage,
            })
        })
        .collect();
    json!({
        "threshold": options.threshold,
        "front": set.selection.front,
        "views": views,
        "parts": parts,
        "counts": set.counts,
        "counts_layout": "counts[part][candidate view]",
        "steps": {
            "front": set.selection.front,
            "unavoidable": set.selection.unavoidable,
            "cover": set.selection.cover,
        },
        "candidates": set.candidates.iter().map(camera_json).collect::<Vec<_>>(),
        "warnings": coverage_warnings(mesh, set, options.threshold),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::load::{LoadOptions, load};
    use crate::geometry::mesh::test_data::{SWEETHOME3D, sweethome3d_dir};

    /// The seven real models at the paper's threshold and resolution: every
    /// part gets a selected view with at least 500 pixels, unless reported.
    #[test]
    fn every_sweethome3d_part_gets_a_view() {
        let dir = sweethome3d_dir();
        let grid = ViewGrid::default();
        for (file, _) in SWEETHOME3D {
            let (mesh, _) = load(&dir.join(file), &LoadOptions::default()).unwrap();
            let bvh = Bvh::new(&mesh);
            let (candidates, counts) = candidate_counts(&mesh, &bvh, &grid).unwrap();
            let pixels = u64::from(grid.resolution).pow(2);
            for v in 0..candidates.len() {
                let total: u64 = counts.iter().map(|c| c[v]).sum();
                assert!(total > 0 && total < pixels, "{file} view {v}");
            }
            let selection = select_views(&counts, grid.front_index(), DEFAULT_PIXEL_THRESHOLD);
            assert_eq!(selection.views[0], grid.front_index());
            for (p, (a, part)) in selection.parts.iter().zip(&mesh.parts).enumerate() {
                let best = counts[p].iter().max().copied();
                match a.coverage {
                    Coverage::Ok => {
                        assert!(a.pixels >= DEFAULT_PIXEL_THRESHOLD, "{file}: {}", part.name)
                    }
                    // Reported only when no candidate reaches the threshold.
                    Coverage::BelowThreshold => assert!(
                        best < Some(DEFAULT_PIXEL_THRESHOLD),
                        "{file}: {}",
                        part.name
                    ),
                    Coverage::Invisible => assert_eq!(best, Some(0), "{file}: {}", part.name),
                }
                if let Some(v) = a.view {
                    assert!(selection.views.contains(&v));
                }
            }
        }
    }

    /// The whole stage computation on real models, at a smaller size: the
    /// images decode, and the mask agrees with the counts.
    #[test]
    fn selected_views_are_rendered_consistently() {
        let dir = sweethome3d_dir();
        let options = ViewSelectOptions {
            grid: ViewGrid {
                resolution: 128,
                ..ViewGrid::default()
            },
            threshold: 32,
            white: WhiteRenderOptions {
                samples: 2,
                ..Default::default()
            },
        };
        for file in ["lbDesk/lbDesk.obj", "chairWithCushion/chairWithCushion.obj"] {
            let (mesh, _) = load(&dir.join(file), &LoadOptions::default()).unwrap();
            let bvh = Bvh::new(&mesh);
            let set = select_and_render(&mesh, &bvh, &options).unwrap();
            let warnings = coverage_warnings(&mesh, &set, options.threshold);
            for (a, part) in set.selection.parts.iter().zip(&mesh.parts) {
                let reported = warnings
                    .iter()
                    .any(|w| w.contains(&format!("`{}`", part.name)));
                assert!(
                    a.pixels >= options.threshold || reported,
                    "{file}: {} {a:?}",
                    part.name
                );
            }
            let json = selection_json(&mesh, &set, &options);
            assert_eq!(json["parts"].as_array().unwrap().len(), mesh.parts.len());
            assert_eq!(json["views"].as_array().unwrap().len(), set.rendered.len());
            for rendered in &set.rendered {
                let mask = image::load_from_memory(&rendered.mask_png)
                    .unwrap()
                    .into_luma16();
                let counted = part_pixel_counts(mask.as_raw(), mesh.parts.len());
                let expected: Vec<u64> =
                    set.counts.iter().map(|c| c[rendered.view.index]).collect();
                assert_eq!(counted, expected, "{file}");
                for png in [
                    &rendered.depth_png,
                    &rendered.normal_png,
                    &rendered.white_png,
                ] {
                    assert_eq!(image::load_from_memory(png).unwrap().width(), 128);
                }
            }
        }
    }
}
