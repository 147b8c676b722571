//! The relighting preview as files: every setup from every view as a PNG,
//! a labelled contact sheet (one row per setup, one column per view) and an
//! `index.json` describing the lights and cameras of each image (no wall
//! times: the files must be byte-identical from run to run; the stage notes
//! the render time in its cache entry).

use std::path::Path;
use std::time::Instant;

use serde_json::json;

use super::setups::Setup;
use super::{RelitImage, RenderOptions, Scene, render_all};
use crate::geometry::camera::Camera;
use crate::material::image::Image;
use crate::material::png::{PngError, write_contact_sheet};

/// The contact sheet's file name.
pub const CONTACT_SHEET: &str = "contact_sheet.png";

/// Largest thumbnail side on the contact sheet.
const THUMB: u32 = 256;

/// Why the preview could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PreviewError {
    #[error("cannot write `{}`: {reason}", path.display())]
    Write {
        path: std::path::PathBuf,
        reason: String,
    },
    #[error(transparent)]
    Sheet(#[from] PngError),
}

/// One written image.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PreviewImage {
    pub setup: String,
    pub view: usize,
    pub file: String,
    /// Wall seconds of the render (a view's setups are rendered together,
    /// [`render_all`]: each gets an equal share of that time).
    pub seconds: f64,
    /// Fraction of the image covered by the object.
    pub coverage: f32,
}

/// Renders every setup from every camera into `dir` (which must exist).
pub fn write_preview(
    scene: &Scene<'_>,
    cameras: &[Camera],
    setups: &[Setup],
    options: &RenderOptions,
    dir: &Path,
) -> Result<Vec<PreviewImage>, PreviewError> {
    let mut written = Vec::new();
    let mut thumbs = Vec::new();
    let mut index = Vec::new();
    let lightings: Vec<_> = setups.iter().map(|s| s.lighting.clone()).collect();
    // Per view, every setup's image (and the share of the view's render time).
    let mut renders: Vec<std::vec::IntoIter<RelitImage>> = Vec::new();
    let mut shares = Vec::new();
    for camera in cameras {
        let start = Instant::now();
        renders.push(render_all(scene, camera, &lightings, options).into_iter());
        shares.push(start.elapsed().as_secs_f64() / setups.len().max(1) as f64);
    }
    for setup in setups {
        for (v, camera) in cameras.iter().enumerate() {
            let image = renders[v].next().expect("one image per setup");
            let seconds = shares[v];
            let rgb = image.to_rgb8(options.exposure);
            let file = format!("{}_view{v}.png", setup.name);
            let path = dir.join(&file);
            rgb.save(&path).map_err(|e| PreviewError::Write {
                path: path.clone(),
                reason: e.to_string(),
            })?;
            let side = camera.width.max(camera.height).clamp(1, THUMB);
            let thumb =
                image::imageops::resize(&rgb, side, side, image::imageops::FilterType::Triangle);
            thumbs.push((
                Image {
                    n: side as usize,
                    c: 3,
                    data: thumb
                        .as_raw()
                        .iter()
                        .map(|&b| f32::from(b) / 255.0)
                        .collect(),
                },
                setup.name.clone(),
                format!("view {v}"),
            ));
            let coverage = image.coverage.iter().sum::<f32>() / image.coverage.len().max(1) as f32;
            index.push(json!({
                "file": file,
                "setup": setup.name,
                "view": v,
                "camera": {
                    "eye": camera.eye.to_array(), "target": camera.target.to_array(),
                    "up": camera.up.to_array(), "fov": camera.fov_y_deg,
                    "width": camera.width, "height": camera.height,
                },
                "environment": setup.lighting.environment.as_ref().map(|e| e.name.clone()),
                "environment_scale": setup.lighting.environment_scale,
                "point_lights": setup.lighting.points.iter().map(|p| json!({
                    "position": p.position.to_array(), "intensity": p.intensity.to_array(),
                })).collect::<Vec<_>>(),
            }));
            written.push(PreviewImage {
                setup: setup.name.clone(),
                view: v,
                file,
                seconds,
                coverage,
            });
        }
    }
    write_contact_sheet(&thumbs, cameras.len().max(1), &dir.join(CONTACT_SHEET))?;
    let doc = json!({
        "samples": options.samples,
        "exposure": options.exposure,
        "images": index,
        "contact_sheet": CONTACT_SHEET,
    });
    let path = dir.join("index.json");
    let text = serde_json::to_string_pretty(&doc).unwrap_or_default();
    std::fs::write(&path, text).map_err(|e| PreviewError::Write {
        path,
        reason: e.to_string(),
    })?;
    Ok(written)
}
