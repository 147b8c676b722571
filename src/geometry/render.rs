//! Ray-cast render passes of a mesh from a camera: part-id masks, a primary-hit
//! G-buffer, depth and normal maps in ControlNet's conventions, and a
//! white-material render under soft indoor light.
//!
//! One ray per pixel through its centre, no anti-aliasing: a mask pixel belongs
//! to exactly one part, so pixel counts are exact. Images are split into bands
//! of [`TILE`] rows for rayon and walked in `TILE` x `TILE` tiles inside a band,
//! so neighbouring rays (which visit the same BVH nodes) run back to back.
//!
//! Conventions of the images (what the services that read them expect):
//! - mask: 16-bit grey, 0 = background, part `k` = `k + 1`;
//! - depth: 8-bit grey, MiDaS / ControlNet-depth style: brighter is nearer;
//!   inverse depth is mapped linearly over the visible range, the nearest point
//!   to 255 and the farthest to [`DEPTH_FAR_LEVEL`], background 0;
//! - normal: 8-bit RGB in the convention of ControlNet 1.1's `normalbae` model
//!   (Bae et al.): camera-space normal, red = towards the left, green = up,
//!   blue = towards the viewer, each mapped from `[-1, 1]` to `[0, 255]`;
//!   the background is the normal facing the viewer, `(128, 128, 255)`;
//! - white render: 8-bit sRGB, a white Lambertian surface lit by a soft sky
//!   dome (brighter above, like a ceiling-lit room) with ambient occlusion.

use glam::{Vec2, Vec3};
use image::{GrayImage, ImageBuffer, Luma, Rgb, RgbImage};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::bvh::{Bvh, Hit, Ray};
use super::camera::Camera;
use super::error::GeometryError;
use super::mesh::Mesh;
use super::primary::primary_hits;
use crate::util::Rng;

/// Side of the square pixel tiles traced together.
pub const TILE: u32 = 8;

/// The grey level of the farthest visible point in depth maps: above 0 so the
/// silhouette never melts into the background.
pub const DEPTH_FAR_LEVEL: u8 = 24;

/// The triangle id of pixels that see no surface.
pub const NO_HIT: u32 = u32::MAX;

/// Evaluates `shade(x, y)` for every pixel, in parallel, row-major from the top.
pub fn render_pixels<T, F>(width: u32, height: u32, shade: F) -> Vec<T>
where
    T: Send + Clone + Default,
    F: Fn(u32, u32) -> T + Sync,
{
    let w = width as usize;
    let mut out = vec![T::default(); w * height as usize];
    if w == 0 {
        return out;
    }
    out.par_chunks_mut(w * TILE as usize)
        .enumerate()
        .for_each(|(band, rows)| {
            let y0 = band as u32 * TILE;
            let band_height = (rows.len() / w) as u32;
            for x0 in (0..width).step_by(TILE as usize) {
                for dy in 0..band_height {
                    for x in x0..(x0 + TILE).min(width) {
                        rows[dy as usize * w + x as usize] = shade(x, y0 + dy);
                    }
                }
            }
        });
    out
}

/// Per pixel, the primary hit through its centre (exact; see [`super::primary`]).
pub fn trace_primary(bvh: &Bvh, camera: &Camera) -> Vec<Option<Hit>> {
    primary_hits(bvh, camera)
}

/// The same as [`trace_primary`], one BVH query per pixel ray: the reference
/// the benchmark compares against.
pub fn trace_primary_rays(bvh: &Bvh, camera: &Camera) -> Vec<Option<Hit>> {
    let frame = camera.ray_frame();
    render_pixels(camera.width, camera.height, |x, y| {
        bvh.closest_hit(&frame.ray(x as f32 + 0.5, y as f32 + 0.5))
    })
}

/// Per pixel, the index of the triangle seen through its centre, or [`NO_HIT`].
pub fn trace_triangle_ids(bvh: &Bvh, camera: &Camera) -> Vec<u32> {
    trace_primary(bvh, camera)
        .into_iter()
        .map(|h| h.map_or(NO_HIT, |h| h.triangle))
        .collect()
}

/// Per pixel, 0 for background or `part + 1`.
pub fn part_ids(mesh: &Mesh, triangle_ids: &[u32]) -> Vec<u16> {
    triangle_ids
        .iter()
        .map(|&t| {
            if t == NO_HIT {
                0
            } else {
                // Parts are at most `u16::MAX - 1` (checked on load).
                (mesh.triangle_parts[t as usize] + 1).min(u32::from(u16::MAX)) as u16
            }
        })
        .collect()
}

/// Renders the part-id mask of `mesh` seen by `camera`.
pub fn part_mask(mesh: &Mesh, bvh: &Bvh, camera: &Camera) -> Vec<u16> {
    part_ids(mesh, &trace_triangle_ids(bvh, camera))
}

/// Pixels per part in a part-id mask (index `p` counts id `p + 1`).
pub fn part_pixel_counts(ids: &[u16], part_count: usize) -> Vec<u64> {
    let mut counts = vec![0u64; part_count];
    for &id in ids {
        if id > 0 && (id as usize) <= part_count {
            counts[id as usize - 1] += 1;
        }
    }
    counts
}

/// A mask as a 16-bit grey image.
pub fn mask_image(ids: &[u16], width: u32, height: u32) -> ImageBuffer<Luma<u16>, Vec<u16>> {
    ImageBuffer::from_fn(width, height, |x, y| Luma([ids[(y * width + x) as usize]]))
}

/// A mask in colour for people to look at: background black, each part a
/// distinct, stable hue (golden-angle steps around the colour wheel).
pub fn mask_preview(ids: &[u16], width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| match ids[(y * width + x) as usize] {
        0 => Rgb([0, 0, 0]),
        id => {
            let hue = (f32::from(id - 1) * 137.508).rem_euclid(360.0) / 60.0;
            let c = |n: f32| {
                let k = (n + hue).rem_euclid(6.0);
                let v = 1.0 - (k.min(4.0 - k).clamp(0.0, 1.0)) * 0.75;
                (v * 255.0).round() as u8
            };
            Rgb([c(5.0), c(3.0), c(1.0)])
        }
    })
}

/// What a primary ray sees at one pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceHit {
    /// Mesh triangle index.
    pub triangle: u32,
    /// Part index (not `+ 1`).
    pub part: u32,
    /// Distance from the camera along the ray (unit ray directions).
    pub t: f32,
    /// Barycentrics as in [`super::Hit`].
    pub barycentric: Vec2,
    /// World position.
    pub position: Vec3,
    /// Unit face normal, flipped to face the camera.
    pub geometric_normal: Vec3,
    /// Unit interpolated vertex normal, on the camera side of the face.
    pub shading_normal: Vec3,
    /// Interpolated UV in the part's atlas.
    pub uv: Vec2,
}

/// Primary hits of every pixel of one camera, row-major from the top.
#[derive(Debug, Clone)]
pub struct GBuffer {
    pub camera: Camera,
    pub pixels: Vec<Option<SurfaceHit>>,
}

impl GBuffer {
    pub fn width(&self) -> u32 {
        self.camera.width
    }

    pub fn height(&self) -> u32 {
        self.camera.height
    }

    pub fn get(&self, x: u32, y: u32) -> Option<&SurfaceHit> {
        self.pixels[(y * self.camera.width + x) as usize].as_ref()
    }

    /// The part-id mask (0 = background, part `k` = `k + 1`).
    pub fn part_ids(&self) -> Vec<u16> {
        self.pixels
            .iter()
            .map(|p| p.map_or(0, |h| (h.part + 1).min(u32::from(u16::MAX)) as u16))
            .collect()
    }

    /// Per pixel, the depth along the viewing direction; infinite for background.
    pub fn view_depths(&self) -> Vec<f32> {
        self.pixels
            .iter()
            .map(|p| p.map_or(f32::INFINITY, |h| self.camera.view_depth(h.position)))
            .collect()
    }
}

/// Traces the G-buffer of `mesh` seen by `camera`.
pub fn trace_gbuffer(mesh: &Mesh, bvh: &Bvh, camera: &Camera) -> GBuffer {
    let frame = camera.ray_frame();
    let hits = trace_primary(bvh, camera);
    let pixels = hits
        .par_iter()
        .enumerate()
        .map(|(i, hit)| {
            let hit = (*hit)?;
            let (x, y) = (i as u32 % camera.width, i as u32 / camera.width);
            let ray = frame.ray(x as f32 + 0.5, y as f32 + 0.5);
            let tri = mesh.triangles[hit.triangle as usize];
            let corners = tri.map(|i| mesh.positions[i as usize]);
            let mut geometric = (corners[1] - corners[0])
                .cross(corners[2] - corners[0])
                .normalize_or_zero();
            let mut shading = hit
                .interpolate(tri.map(|i| mesh.normals[i as usize]))
                .normalize_or_zero();
            if geometric.dot(ray.direction) > 0.0 {
                geometric = -geometric;
                shading = -shading;
            }
            if shading == Vec3::ZERO {
                shading = geometric;
            }
            Some(SurfaceHit {
                triangle: hit.triangle,
                part: mesh.triangle_parts[hit.triangle as usize],
                t: hit.t,
                barycentric: hit.barycentric,
                position: ray.at(hit.t),
                geometric_normal: geometric,
                shading_normal: shading,
                uv: hit.interpolate(tri.map(|i| mesh.uvs[i as usize])),
            })
        })
        .collect();
    GBuffer {
        camera: *camera,
        pixels,
    }
}

/// The depth map (see the module docs for the encoding) and the view-depth range
/// `(nearest, farthest)` it spans, `None` when nothing is visible.
pub fn depth_image(gbuffer: &GBuffer) -> (GrayImage, Option<(f32, f32)>) {
    let depths = gbuffer.view_depths();
    let visible = depths.iter().copied().filter(|d| d.is_finite());
    let range = visible.fold(None, |r: Option<(f32, f32)>, d| {
        Some(r.map_or((d, d), |(lo, hi)| (lo.min(d), hi.max(d))))
    });
    let (w, h) = (gbuffer.width(), gbuffer.height());
    let image = GrayImage::from_fn(w, h, |x, y| {
        let d = depths[(y * w + x) as usize];
        let Some((near, far)) = range.filter(|_| d.is_finite()) else {
            return Luma([0]);
        };
        let span = 1.0 / near - 1.0 / far;
        let closeness = if span > 0.0 {
            (1.0 / d - 1.0 / far) / span
        } else {
            1.0
        };
        let level = f32::from(DEPTH_FAR_LEVEL)
            + closeness.clamp(0.0, 1.0) * f32::from(255 - DEPTH_FAR_LEVEL);
        Luma([level.round() as u8])
    });
    (image, range)
}

/// The normal map in ControlNet `normalbae` convention (see the module docs).
pub fn normal_image(gbuffer: &GBuffer) -> RgbImage {
    let view = gbuffer.camera.view_matrix();
    let (w, h) = (gbuffer.width(), gbuffer.height());
    RgbImage::from_fn(w, h, |x, y| {
        let n = gbuffer.get(x, y).map_or(Vec3::Z, |hit| {
            view.transform_vector3(hit.shading_normal)
                .normalize_or_zero()
        });
        let encode = |c: f32| ((c * 0.5 + 0.5).clamp(0.0, 1.0) * 255.0).round() as u8;
        Rgb([encode(-n.x), encode(n.y), encode(n.z)])
    })
}

/// Settings of the white-material render.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WhiteRenderOptions {
    /// Hemisphere samples per pixel (stratified, cosine-weighted).
    pub samples: u32,
    /// Diffuse albedo of the white material.
    pub albedo: f32,
    /// Sky radiance straight up (the ceiling).
    pub zenith: f32,
    /// Sky radiance straight down (the floor); the dome blends linearly in between.
    pub nadir: f32,
    /// Background colour (sRGB).
    pub background: [u8; 3],
    /// Seed of the sample jitter.
    pub seed: u64,
}

impl Default for WhiteRenderOptions {
    fn default() -> Self {
        WhiteRenderOptions {
            samples: 32,
            albedo: 0.8,
            zenith: 1.0,
            nadir: 0.7,
            background: [48, 48, 48],
            seed: 0,
        }
    }
}

/// Renders the white-material image: for each visible point, the radiance of
/// the sky dome over the unoccluded part of its hemisphere, cosine-weighted.
pub fn white_render(bvh: &Bvh, gbuffer: &GBuffer, options: &WhiteRenderOptions) -> RgbImage {
    let (w, h) = (gbuffer.width(), gbuffer.height());
    let samples = options.samples.max(1);
    // Strata: as square as the sample count allows.
    let columns = (samples as f32).sqrt().floor().max(1.0) as u32;
    let rows = samples.div_ceil(columns);
    let radiance = render_pixels(w, h, |x, y| {
        let hit = gbuffer.get(x, y)?;
        let n = hit.shading_normal;
        let (tangent, bitangent) = orthonormal_basis(n);
        let origin = hit.position + hit.geometric_normal * ray_offset(hit);
        let mut rng = Rng::new(
            options.seed ^ (u64::from(y) << 32 | u64::from(x)).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        let mut sum = 0.0f32;
        for s in 0..samples {
            let (i, j) = (s % columns, s / columns);
            let u1 = (i as f32 + rng.next_f32()) / columns as f32;
            let u2 = (j as f32 + rng.next_f32()) / rows as f32;
            let r = u1.sqrt();
            let phi = std::f32::consts::TAU * u2;
            let d = tangent * (r * phi.cos())
                + bitangent * (r * phi.sin())
                + n * (1.0 - u1).max(0.0).sqrt();
            // Directions below the actual face are blocked by it.
            if d.dot(hit.geometric_normal) <= 0.0 {
                continue;
            }
            if !bvh.occluded(&Ray::new(origin, d)) {
                sum += options.nadir + (options.zenith - options.nadir) * (0.5 + 0.5 * d.y);
            }
        }
        Some(options.albedo * sum / samples as f32)
    });
    RgbImage::from_fn(w, h, |x, y| match radiance[(y * w + x) as usize] {
        Some(l) => {
            let v = linear_to_srgb(l);
            Rgb([v, v, v])
        }
        None => Rgb(options.background),
    })
}

/// How far secondary rays start off the surface: enough to clear rounding
/// error at this distance from the origin and the camera.
pub fn ray_offset(hit: &SurfaceHit) -> f32 {
    1e-4 * (1.0 + hit.position.abs().max_element()) + 1e-5 * hit.t
}

/// Two unit vectors completing `n` to a right-handed orthonormal basis
/// (Duff et al., "Building an orthonormal basis, revisited").
pub fn orthonormal_basis(n: Vec3) -> (Vec3, Vec3) {
    let sign = 1.0f32.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    (
        Vec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
        Vec3::new(b, sign + n.y * n.y * a, -n.y),
    )
}

/// Linear light to an sRGB display value in [0, 1], clipped at black and
/// white: the encoding of photographs and of every image this crate writes.
pub fn srgb_encode(l: f32) -> f32 {
    let l = l.clamp(0.0, 1.0);
    if l <= 0.003_130_8 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    }
}

/// An sRGB display value (clamped to [0, 1]) to linear light: the inverse
/// of [`srgb_encode`].
pub fn srgb_decode(s: f32) -> f32 {
    let s = s.clamp(0.0, 1.0);
    if s <= 0.040_45 {
        s / 12.92
    } else {
        ((s + 0.055) / 1.055).powf(2.4)
    }
}

/// Rec. 709 luminance of a linear RGB colour.
pub fn luma(c: [f32; 3]) -> f32 {
    0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]
}

/// Linear [0, 1] to an 8-bit sRGB level.
pub fn linear_to_srgb(l: f32) -> u8 {
    (srgb_encode(l) * 255.0).round() as u8
}

/// An 8-bit sRGB level to linear [0, 1]; the inverse of [`linear_to_srgb`]
/// up to rounding.
pub fn srgb_to_linear(level: u8) -> f32 {
    srgb_decode(f32::from(level) / 255.0)
}

/// Encodes an image as PNG bytes.
pub fn encode_png<P, C>(image: &ImageBuffer<P, C>, name: &str) -> Result<Vec<u8>, GeometryError>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| GeometryError::Image {
            name: name.to_owned(),
            reason: e.to_string(),
        })?;
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::cube;

    #[test]
    fn the_srgb_curve_has_its_published_values_and_inverts() {
        // Mid-grey display 0.5 is 21.4% linear light; below the knee the
        // curve is linear with slope 12.92.
        assert!((srgb_decode(0.5) - 0.214_041).abs() < 1e-5);
        assert!((srgb_decode(10.0 / 255.0) - 10.0 / 255.0 / 12.92).abs() < 1e-7);
        for level in [0u8, 5, 10, 11, 60, 128, 200, 255] {
            let v = f32::from(level) / 255.0;
            assert!((srgb_encode(srgb_decode(v)) - v).abs() < 1e-5, "{level}");
            assert_eq!(linear_to_srgb(srgb_to_linear(level)), level);
        }
        // Clipped at white and at black.
        assert!((srgb_encode(1.5) - 1.0).abs() < 1e-6 && srgb_encode(-0.1) == 0.0);
        assert_eq!(srgb_decode(1.2), 1.0);
    }

    #[test]
    fn mask_pixels_plus_background_fill_the_image() {
        let mesh = crate::geometry::mesh::test_meshes::random_soup(3, 400, 5);
        let bvh = Bvh::new(&mesh);
        let camera = Camera::look_at(Vec3::new(0.4, 0.8, 2.5), Vec3::ZERO, 40.0, 67, 45);
        let ids = part_mask(&mesh, &bvh, &camera);
        let counts = part_pixel_counts(&ids, mesh.parts.len());
        let background = ids.iter().filter(|&&i| i == 0).count() as u64;
        assert_eq!(counts.iter().sum::<u64>() + background, 67 * 45);
        assert!(counts.iter().all(|&c| c > 0), "{counts:?}");
        // The G-buffer agrees with the fast path, pixel for pixel.
        let gbuffer = trace_gbuffer(&mesh, &bvh, &camera);
        assert_eq!(gbuffer.part_ids(), ids);
    }

    /// The projected area of a cube, computed analytically: the image of its
    /// silhouette polygon (the convex hull of the projected corners), in pixels.
    fn projected_cube_area(camera: &Camera, h: f32) -> f64 {
        let mut corners: Vec<Vec2> = Vec::new();
        for i in 0..8 {
            let c = Vec3::new(
                if i & 1 == 0 { -h } else { h },
                if i & 2 == 0 { -h } else { h },
                if i & 4 == 0 { -h } else { h },
            );
            corners.push(camera.project(c).unwrap());
        }
        corners.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
        let cross = |o: Vec2, a: Vec2, b: Vec2| f64::from((a - o).perp_dot(b - o));
        let mut hull: Vec<Vec2> = Vec::new();
        for pass in 0..2 {
            let start = hull.len();
            let points: Vec<Vec2> = if pass == 0 {
                corners.clone()
            } else {
                corners.iter().rev().copied().collect()
            };
            for p in points {
                while hull.len() >= start + 2
                    && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
                {
                    hull.pop();
                }
                hull.push(p);
            }
            hull.pop();
        }
        let n = hull.len();
        (0..n)
            .map(|i| f64::from(hull[i].perp_dot(hull[(i + 1) % n])))
            .sum::<f64>()
            .abs()
            / 2.0
    }

    #[test]
    fn cube_mask_has_the_analytic_pixel_count() {
        let mesh = cube(0.5);
        let bvh = Bvh::new(&mesh);
        for (eye, size) in [
            (Vec3::new(0.0, 0.0, 3.0), 128),
            (Vec3::new(1.6, 1.2, 2.1), 200),
        ] {
            let camera = Camera::look_at(eye, Vec3::ZERO, 40.0, size, size);
            let ids = part_mask(&mesh, &bvh, &camera);
            let pixels = part_pixel_counts(&ids, 1)[0] as f64;
            let area = projected_cube_area(&camera, 0.5);
            // Pixel centres inside the silhouette: the area, up to the pixels its
            // outline crosses (about its perimeter in pixels).
            let perimeter = 4.0 * area.sqrt() * 1.5;
            assert!(
                (pixels - area).abs() <= perimeter,
                "{pixels} pixels vs area {area}"
            );
            assert!((pixels - area).abs() / area < 0.02, "{pixels} vs {area}");
        }
        // Head-on, the silhouette is the front square: exactly computable.
        let camera = Camera::look_at(Vec3::new(0.0, 0.0, 3.0), Vec3::ZERO, 40.0, 128, 128);
        let side = camera.project(Vec3::new(0.5, 0.5, 0.5)).unwrap().x
            - camera.project(Vec3::new(-0.5, 0.5, 0.5)).unwrap().x;
        let ids = part_mask(&mesh, &bvh, &camera);
        let rows_hit = (0..128).filter(|&y| ids[y * 128 + 64] != 0).count() as f32;
        assert!((rows_hit - side).abs() <= 1.0, "{rows_hit} vs {side}");
    }

    #[test]
    fn closed_mesh_has_no_cracks() {
        // Every ray towards the inside of a closed, welded mesh must hit it:
        // a miss would be a crack between triangles sharing an edge.
        let (mesh, _) = crate::geometry::load::process(
            icosphere_source(3),
            std::path::Path::new("sphere"),
            &crate::geometry::LoadOptions::default(),
        )
        .unwrap();
        let bvh = Bvh::new(&mesh);
        let camera = Camera::look_at(
            Vec3::new(0.1, 0.1, 0.1),
            Vec3::new(0.0, 0.1, -0.3),
            120.0,
            200,
            200,
        );
        // The camera is inside the sphere: every pixel must see the surface.
        let ids = part_mask(&mesh, &bvh, &camera);
        let misses = ids.iter().filter(|&&i| i == 0).count();
        assert_eq!(misses, 0, "{misses} pixels see through the surface");
    }

    /// An icosphere of radius 0.5 as a source mesh (unwelded corners).
    fn icosphere_source(subdivisions: u32) -> crate::geometry::source::SourceMesh {
        let t = (1.0 + 5f32.sqrt()) / 2.0;
        let mut v: Vec<Vec3> = [
            [-1.0, t, 0.0],
            [1.0, t, 0.0],
            [-1.0, -t, 0.0],
            [1.0, -t, 0.0],
            [0.0, -1.0, t],
            [0.0, 1.0, t],
            [0.0, -1.0, -t],
            [0.0, 1.0, -t],
            [t, 0.0, -1.0],
            [t, 0.0, 1.0],
            [-t, 0.0, -1.0],
            [-t, 0.0, 1.0],
        ]
        .iter()
        .map(|p| Vec3::from_array(*p).normalize() * 0.5)
        .collect();
        let mut f: Vec<[u32; 3]> = vec![
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ];
        for _ in 0..subdivisions {
            let mut next = Vec::new();
            let mut mid = std::collections::HashMap::new();
            let mut midpoint = |a: u32, b: u32, v: &mut Vec<Vec3>| {
                *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                    v.push(((v[a as usize] + v[b as usize]) * 0.5).normalize() * 0.5);
                    v.len() as u32 - 1
                })
            };
            for [a, b, c] in f {
                let (ab, bc, ca) = (
                    midpoint(a, b, &mut v),
                    midpoint(b, c, &mut v),
                    midpoint(c, a, &mut v),
                );
                next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
            }
            f = next;
        }
        let mut source = crate::geometry::source::SourceMesh {
            material_names: vec!["sphere".into()],
            group_names: vec!["sphere".into()],
            ..Default::default()
        };
        // Unshared corners, as a soup: welding must restore the topology.
        for tri in f {
            let base = source.positions.len() as u32;
            source.positions.extend(tri.map(|i| v[i as usize]));
            source.push_polygon(&[base, base + 1, base + 2], None, 0, 0);
        }
        source
    }

    #[test]
    fn normal_and_depth_maps_follow_their_conventions() {
        let mesh = cube(0.5);
        let bvh = Bvh::new(&mesh);
        // Looking at the +Z face, slightly from the right: the face is nearer on the right.
        let camera = Camera::look_at(Vec3::new(0.0, 0.0, 3.0), Vec3::ZERO, 40.0, 64, 64);
        let gbuffer = trace_gbuffer(&mesh, &bvh, &camera);
        let normals = normal_image(&gbuffer);
        assert_eq!(normals.get_pixel(32, 32).0, [128, 128, 255]);
        assert_eq!(normals.get_pixel(0, 0).0, [128, 128, 255]);
        let side = Camera::look_at(Vec3::new(3.0, 0.0, 3.0), Vec3::ZERO, 40.0, 64, 64);
        let gbuffer = trace_gbuffer(&mesh, &bvh, &side);
        let normals = normal_image(&gbuffer);
        // From front-right, the +Z face is on the left of the image and faces
        // left (red up in the BAE convention); the +X face is on the right.
        let left = normals.get_pixel(20, 32).0;
        let right = normals.get_pixel(44, 32).0;
        assert!(left[0] > 200 && right[0] < 60, "{left:?} {right:?}");
        assert!(left[1] == 128 && right[1] == 128);
        let (depth, range) = depth_image(&gbuffer);
        let (near, far) = range.unwrap();
        // The nearest pixel centre is within a pixel (about 0.04 here) of the edge.
        assert!((near - 2.5 * 2f32.sqrt()).abs() < 0.04, "{near}");
        assert!(far > near);
        // The nearest edge (centre column) is brightest; background is black.
        assert!(depth.get_pixel(32, 32).0[0] > depth.get_pixel(20, 32).0[0]);
        assert_eq!(depth.get_pixel(0, 0).0[0], 0);
    }

    #[test]
    fn white_render_is_bright_in_the_open_and_dark_in_corners() {
        // A box corner seen from inside: three faces meeting at the corner are
        // mutually occluding near it.
        let mut mesh = cube(0.5);
        let bvh = Bvh::new(&mesh);
        let camera = Camera::look_at(Vec3::new(1.5, 1.2, 2.0), Vec3::ZERO, 40.0, 48, 48);
        let gbuffer = trace_gbuffer(&mesh, &bvh, &camera);
        let image = white_render(&bvh, &gbuffer, &WhiteRenderOptions::default());
        // Outside of a convex cube nothing occludes: the top face sees the whole
        // upper dome (mean radiance over a cosine-weighted hemisphere of +Y).
        let options = WhiteRenderOptions::default();
        let top = options.nadir + (options.zenith - options.nadir) * (0.5 + 0.5 * 2.0 / 3.0);
        let expected = linear_to_srgb(options.albedo * top);
        let centre_top = camera.project(Vec3::new(0.0, 0.5, 0.0)).unwrap();
        let got = image.get_pixel(centre_top.x as u32, centre_top.y as u32).0[0];
        assert!(
            (i32::from(got) - i32::from(expected)).abs() <= 3,
            "{got} vs {expected}"
        );
        assert_eq!(image.get_pixel(0, 0).0, options.background);

        // Inside the cube (camera within it, faces seen from the back): every
        // hemisphere is blocked by the other faces, so all is black.
        mesh.positions.iter_mut().for_each(|p| *p *= 5.0);
        let bvh = Bvh::new(&mesh);
        let gbuffer = trace_gbuffer(&mesh, &bvh, &camera);
        let image = white_render(&bvh, &gbuffer, &options);
        assert!(image.pixels().all(|p| p.0[0] == 0));
    }
}
