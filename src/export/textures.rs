//! Texture files of an export: each part's maps as `maps/<part>_<map>.png`
//! (base colour 8-bit sRGB, normal 16-bit, roughness and metallic 8-bit grey,
//! height 16-bit when the graph has one), written by the same code as
//! `texpro-flow materials render` so the two agree bit for bit, and the
//! glTF's packed `textures/<part>_metallic_roughness.png` (G = roughness,
//! B = metallic, R = 1: glTF ignores R unless the image is also an occlusion map).

use std::path::Path;

use image::{Rgb, RgbImage};

use super::ExportError;
use crate::material::graph::Maps;
use crate::material::png::write_maps;

/// Where an export's maps live, relative to its folder.
pub const MAPS_DIR: &str = "maps";
/// Where the glTF's packed textures live, relative to the export folder.
pub const TEXTURES_DIR: &str = "textures";

/// The texture files of one part, relative to the export folder (`/`-separated).
#[derive(Debug, Clone, PartialEq)]
pub struct MapFiles {
    pub basecolor: String,
    pub normal: String,
    pub roughness: String,
    pub metallic: String,
    pub height: Option<String>,
    pub metallic_roughness: String,
}

impl MapFiles {
    /// Every file, in a stable order.
    pub fn all(&self) -> Vec<&str> {
        let mut files = vec![
            self.basecolor.as_str(),
            self.normal.as_str(),
            self.roughness.as_str(),
            self.metallic.as_str(),
        ];
        files.extend(self.height.as_deref());
        files.push(self.metallic_roughness.as_str());
        files
    }
}

/// Writes one part's maps and packed texture under `out` (see the module docs).
pub fn write_part_textures(maps: &Maps, stem: &str, out: &Path) -> Result<MapFiles, ExportError> {
    write_maps(maps, &out.join(MAPS_DIR), &format!("{stem}_"))?;
    let rel = |dir: &str, name: &str| format!("{dir}/{stem}_{name}.png");
    let files = MapFiles {
        basecolor: rel(MAPS_DIR, "basecolor"),
        normal: rel(MAPS_DIR, "normal"),
        roughness: rel(MAPS_DIR, "roughness"),
        metallic: rel(MAPS_DIR, "metallic"),
        height: maps.height.as_ref().map(|_| rel(MAPS_DIR, "height")),
        metallic_roughness: rel(TEXTURES_DIR, "metallic_roughness"),
    };
    let dir = out.join(TEXTURES_DIR);
    std::fs::create_dir_all(&dir).map_err(|source| ExportError::Write {
        path: dir.clone(),
        source,
    })?;
    let path = out.join(&files.metallic_roughness);
    pack_metallic_roughness(maps)
        .save(&path)
        .map_err(|e| ExportError::Image {
            path: path.clone(),
            reason: e.to_string(),
        })?;
    Ok(files)
}

/// glTF's metallic-roughness texture: G = roughness, B = metallic, R = 1.
pub fn pack_metallic_roughness(maps: &Maps) -> RgbImage {
    let n = maps.size as u32;
    let level = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    RgbImage::from_fn(n, n, |x, y| {
        let t = (y * n + x) as usize;
        Rgb([
            255,
            level(maps.roughness.data[t]),
            level(maps.metallic.data[t]),
        ])
    })
}

/// The mean of a grey map (for OBJ's scalar fallbacks).
pub fn mean(image: &crate::material::image::Image) -> f32 {
    if image.data.is_empty() {
        return 0.0;
    }
    (image.data.iter().map(|&v| f64::from(v)).sum::<f64>() / image.data.len() as f64) as f32
}
