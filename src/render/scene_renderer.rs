//! The scene renderer as a library API: a mesh with one material per part in
//! the room of [`super::scene`], seen by any camera, as an image. This is
//! what the fit shows as its final renders, what `eval recover` renders its
//! references with, and what the synthetic diffusion backend can render its
//! references with, so that all of them agree with the renderer the fit
//! differentiates.

use image::{Rgb, RgbImage};

use super::prepare::{PrepareError, PreparedView, RenderOptions, SceneGeometry};
use super::scene::Scene;
use super::shade::{PartMaterial, shade};
use super::texture::Texture;
use crate::geometry::{Camera, Mesh};
use crate::material::graph::Maps;

/// A mesh in its room, ready to render from any camera.
pub struct SceneRenderer<'m> {
    pub mesh: &'m Mesh,
    pub geometry: SceneGeometry,
    pub options: RenderOptions,
}

/// A display-space float image: `width * height * 3` values in `[0, 1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct DisplayImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl DisplayImage {
    /// An image of one colour.
    pub fn filled(width: usize, height: usize, rgb: [f32; 3]) -> Self {
        DisplayImage {
            width,
            height,
            data: rgb
                .iter()
                .copied()
                .cycle()
                .take(width * height * 3)
                .collect(),
        }
    }

    /// From 8-bit RGB, each channel divided by 255.
    pub fn from_rgb8(image: &RgbImage) -> Self {
        DisplayImage {
            width: image.width() as usize,
            height: image.height() as usize,
            data: image
                .as_raw()
                .iter()
                .map(|&v| f32::from(v) / 255.0)
                .collect(),
        }
    }

    /// Rounded to 8-bit RGB.
    pub fn to_rgb8(&self) -> RgbImage {
        RgbImage::from_fn(self.width as u32, self.height as u32, |x, y| {
            let i = 3 * (y as usize * self.width + x as usize);
            let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
            Rgb([q(self.data[i]), q(self.data[i + 1]), q(self.data[i + 2])])
        })
    }
}

impl<'m> SceneRenderer<'m> {
    /// Builds the BVHs and the room's irradiance for `mesh` in `scene`.
    pub fn new(
        mesh: &'m Mesh,
        scene: &Scene,
        options: &RenderOptions,
    ) -> Result<Self, PrepareError> {
        Ok(SceneRenderer {
            mesh,
            geometry: SceneGeometry::new(mesh, scene, options)?,
            options: options.clone(),
        })
    }

    /// Casts the rays of one view.
    pub fn prepare(&self, camera: &Camera) -> PreparedView {
        PreparedView::new(&self.geometry, self.mesh, camera, &self.options)
    }

    /// Renders `view` with `maps[part]` at `uv_scales[part]` and the scene's
    /// light intensities (or `intensity`, when given) over `background`.
    pub fn render(
        &self,
        view: &PreparedView,
        maps: &[&Maps],
        uv_scales: &[f32],
        intensity: Option<&[[f32; 3]]>,
        background: &DisplayImage,
    ) -> DisplayImage {
        let textures: Vec<Texture> = maps.iter().map(|m| Texture::from_maps(m)).collect();
        self.render_textures(view, &textures, uv_scales, intensity, background)
    }

    /// [`SceneRenderer::render`] with prepared textures.
    pub fn render_textures(
        &self,
        view: &PreparedView,
        textures: &[Texture],
        uv_scales: &[f32],
        intensity: Option<&[[f32; 3]]>,
        background: &DisplayImage,
    ) -> DisplayImage {
        let materials: Vec<PartMaterial<'_>> = textures
            .iter()
            .zip(uv_scales)
            .map(|(texture, &uv_scale)| PartMaterial { texture, uv_scale })
            .collect();
        let own = self.geometry.scene.radiances();
        let shaded = shade(view, &materials, intensity.unwrap_or(&own), None, false);
        let mut image = background.clone();
        shaded.write_display(view, &mut image.data);
        image
    }
}

/// One-shot: renders `mesh` with `maps[part]` at `uv_scales[part]` in
/// `scene` from `camera`, over a flat `background`.
pub fn render_scene(
    mesh: &Mesh,
    scene: &Scene,
    camera: &Camera,
    maps: &[&Maps],
    uv_scales: &[f32],
    options: &RenderOptions,
    background: [f32; 3],
) -> Result<RgbImage, PrepareError> {
    let renderer = SceneRenderer::new(mesh, scene, options)?;
    let view = renderer.prepare(camera);
    let bg = DisplayImage::filled(camera.width as usize, camera.height as usize, background);
    Ok(renderer.render(&view, maps, uv_scales, None, &bg).to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::load::{LoadOptions, load};
    use crate::geometry::mesh::test_data::sweethome3d_dir;
    use crate::geometry::views::ViewGrid;
    use crate::material::library::Library;
    use crate::render::scene::RoomOptions;

    #[test]
    #[ignore = "writes /tmp/scene_*.png to look at"]
    fn look_at_a_chair() {
        let (mesh, _) = load(
            &sweethome3d_dir().join("chairWithCushion/chairWithCushion.obj"),
            &LoadOptions::default(),
        )
        .unwrap();
        let lib = Library::embedded().unwrap();
        let names = ["oak_plank_floor", "black_leather", "denim"];
        let maps: Vec<Maps> = names
            .iter()
            .map(|n| lib.get(n).unwrap().graph.evaluate(256))
            .collect();
        let refs: Vec<&Maps> = maps.iter().collect();
        let scene = Scene::adaptive(&mesh.bounds().unwrap(), &RoomOptions::default());
        let (c, r) = mesh.bounding_sphere();
        let grid = ViewGrid::default();
        for v in grid.candidates(c, r).unwrap().iter().take(3) {
            let img = render_scene(
                &mesh,
                &scene,
                &v.camera,
                &refs,
                &[2.0; 3],
                &RenderOptions::default(),
                [0.2; 3],
            )
            .unwrap();
            img.save(format!("/tmp/scene_{}.png", v.index)).unwrap();
        }
    }
}
