//! Primary visibility by screen-space binning: the exact closest hit of every
//! pixel ray of a pinhole camera, found without walking the BVH per ray.
//!
//! Every primary ray leaves the eye, so a triangle can only be hit by the rays
//! of the pixels inside its projected bounding box. Each triangle is therefore
//! binned into the image bands its (padded) box overlaps, and each band tests
//! its triangles against the rays of the pixels in their boxes, with the same
//! ray-triangle arithmetic as [`Bvh::closest_hit`] and the same ray
//! directions as [`Camera::ray_frame`]. The result is what casting every ray
//! against every triangle gives (up to which of two equally distant triangles
//! is reported), at a cost of about one triangle test per covered pixel rather
//! than a tree walk per pixel. This is what makes the masks of all candidate
//! views cheap; the BVH serves every other ray.

use glam::{Vec2, Vec3, Vec3A};
use rayon::prelude::*;

use super::bvh::{Bvh, Hit};
use super::camera::Camera;

/// How far (in pixels) a projected bounding box is widened: far more than the
/// rounding error of the projection, far less than a pixel.
const BOX_PAD: f32 = 0.01;

/// Rows per band: the unit of parallel work and of binning.
const BAND_ROWS: u32 = 8;

/// The projected bounds of a triangle in pixel indices, inclusive.
#[derive(Clone, Copy)]
struct PixelBox {
    x0: u32,
    x1: u32,
    y0: u32,
    y1: u32,
}

/// The closest hit of the ray through the centre of every pixel, row-major
/// from the top (see the module docs).
pub fn primary_hits(bvh: &Bvh, camera: &Camera) -> Vec<Option<Hit>> {
    let (width, height) = (camera.width, camera.height);
    let pixel_count = width as usize * height as usize;
    if pixel_count == 0 || bvh.triangles.is_empty() {
        return vec![None; pixel_count];
    }
    let frame = camera.ray_frame();
    let eye = Vec3A::from(camera.eye);
    let projector = Projector::new(camera);
    let projected: Vec<Vec2> = bvh
        .positions
        .par_iter()
        .map(|&p| projector.project(p))
        .collect();
    let boxes: Vec<Option<PixelBox>> = bvh
        .corners
        .par_iter()
        .map(|c| projector.pixel_box(c.map(|i| projected[i as usize])))
        .collect();

    // Bin triangle slots by band: count, prefix-sum, fill.
    let bands = height.div_ceil(BAND_ROWS) as usize;
    let mut start = vec![0u32; bands + 1];
    for b in boxes.iter().flatten() {
        for band in (b.y0 / BAND_ROWS)..=(b.y1 / BAND_ROWS) {
            start[band as usize + 1] += 1;
        }
    }
    for band in 0..bands {
        start[band + 1] += start[band];
    }
    let mut fill = start.clone();
    let mut binned = vec![0u32; start[bands] as usize];
    for (slot, b) in boxes.iter().enumerate() {
        if let Some(b) = b {
            for band in (b.y0 / BAND_ROWS)..=(b.y1 / BAND_ROWS) {
                binned[fill[band as usize] as usize] = slot as u32;
                fill[band as usize] += 1;
            }
        }
    }

    let w = width as usize;
    let mut out = vec![None; pixel_count];
    out.par_chunks_mut(w * BAND_ROWS as usize)
        .enumerate()
        .for_each(|(band, rows)| {
            let band_y0 = band as u32 * BAND_ROWS;
            let band_y1 = band_y0 + (rows.len() / w) as u32 - 1;
            // The exact directions the per-pixel ray caster would use.
            let directions: Vec<Vec3A> = (0..rows.len())
                .map(|k| {
                    let (x, y) = ((k % w) as f32, (band_y0 as usize + k / w) as f32);
                    Vec3A::from(frame.ray(x + 0.5, y + 0.5).direction)
                })
                .collect();
            let mut best_t = vec![f32::INFINITY; rows.len()];
            let mut best = vec![(u32::MAX, Vec2::ZERO); rows.len()];
            for &slot in &binned[start[band] as usize..start[band + 1] as usize] {
                let Some(b) = boxes[slot as usize] else {
                    continue;
                };
                let tri = &bvh.triangles[slot as usize];
                let c = tri.v0 - eye;
                let ng_dot_c = tri.ng.dot(c);
                for y in b.y0.max(band_y0)..=b.y1.min(band_y1) {
                    let row = (y - band_y0) as usize * w;
                    for x in b.x0..=b.x1 {
                        let d = directions[row + x as usize];
                        // As `RtTriangle::intersect`, term for term.
                        let r = d.cross(c);
                        let inv_det = 1.0 / tri.ng.dot(d);
                        let u = r.dot(tri.e2) * inv_det;
                        let v = r.dot(tri.e1) * inv_det;
                        let w_ = 1.0 - u - v;
                        let inside = (u.to_bits() | v.to_bits() | w_.to_bits()) & 0x8000_0000 == 0;
                        if inside && inv_det != 0.0 {
                            let t = ng_dot_c * inv_det;
                            let k = row + x as usize;
                            if t >= 0.0 && t < best_t[k] {
                                best_t[k] = t;
                                best[k] = (slot, Vec2::new(u, v));
                            }
                        }
                    }
                }
            }
            for (k, pixel) in rows.iter_mut().enumerate() {
                let (slot, barycentric) = best[k];
                if slot != u32::MAX {
                    *pixel = Some(Hit {
                        triangle: bvh.ids[slot as usize],
                        t: best_t[k],
                        barycentric,
                    });
                }
            }
        });
    out
}

/// World points to continuous pixel coordinates (pixel `i` spans `[i, i + 1)`).
struct Projector {
    eye: Vec3A,
    right: Vec3A,
    up: Vec3A,
    forward: Vec3A,
    scale: Vec2,
    half: Vec2,
    width: u32,
    height: u32,
}

impl Projector {
    fn new(camera: &Camera) -> Self {
        let forward = camera.forward();
        let right = forward.cross(camera.up.normalize()).normalize();
        let up = right.cross(forward);
        let half_h = (camera.fov_y_deg.to_radians() * 0.5).tan();
        let half = Vec2::new(half_h * camera.aspect(), half_h);
        Projector {
            eye: camera.eye.into(),
            right: right.into(),
            up: up.into(),
            forward: forward.into(),
            scale: Vec2::new(camera.width as f32, camera.height as f32) / (2.0 * half),
            half,
            width: camera.width,
            height: camera.height,
        }
    }

    /// The continuous pixel position of `p`; NaN unless it is in front of the
    /// eye (NaN rather than `Option`: this runs per vertex per view).
    fn project(&self, p: Vec3) -> Vec2 {
        let d = Vec3A::from(p) - self.eye;
        let z = d.dot(self.forward);
        if z > 0.0 && z * z > 1e-12 * d.length_squared() {
            (Vec2::new(d.dot(self.right), -d.dot(self.up)) * (1.0 / z) + self.half) * self.scale
        } else {
            Vec2::NAN
        }
    }

    /// The pixels whose centres a triangle with these projected corners may
    /// cover, padded so rounding in the projection never loses one; `None`
    /// when it cannot be hit (behind the eye, between pixel centres, or off
    /// the image).
    fn pixel_box(&self, corners: [Vec2; 3]) -> Option<PixelBox> {
        let in_front = corners.iter().filter(|c| !c.x.is_nan()).count();
        let lo = corners[0].min(corners[1]).min(corners[2]);
        let hi = corners[0].max(corners[1]).max(corners[2]);
        let (w, h) = (self.width as i32, self.height as i32);
        let (lo, hi) = match in_front {
            0 => return None,
            // Crossing the eye plane: the projection is unbounded; test everything.
            1 | 2 => (Vec2::ZERO, Vec2::new(w as f32, h as f32)),
            _ => (lo, hi),
        };
        // Pixel i's centre is i + 0.5; the pad absorbs the projection's rounding
        // (about 1e-6 of the image size).
        let x0 = ceil(lo.x - 0.5 - BOX_PAD).max(0);
        let y0 = ceil(lo.y - 0.5 - BOX_PAD).max(0);
        let x1 = floor(hi.x - 0.5 + BOX_PAD).min(w - 1);
        let y1 = floor(hi.y - 0.5 + BOX_PAD).min(h - 1);
        if x0 > x1 || y0 > y1 {
            return None;
        }
        Some(PixelBox {
            x0: x0 as u32,
            x1: x1 as u32,
            y0: y0 as u32,
            y1: y1 as u32,
        })
    }
}

/// `ceil` and `floor` to integers, saturating; without SSE4.1 the float
/// versions are library calls, and this runs per triangle.
fn ceil(v: f32) -> i32 {
    let i = v as i32;
    if (i as f32) < v {
        i.saturating_add(1)
    } else {
        i
    }
}

fn floor(v: f32) -> i32 {
    let i = v as i32;
    if (i as f32) > v {
        i.saturating_sub(1)
    } else {
        i
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::random_soup;
    use crate::util::Rng;

    #[test]
    fn binned_hits_equal_per_ray_casting() {
        let mut rng = Rng::new(77);
        for seed in 0..4 {
            let mesh = random_soup(seed, 1500, 3);
            let bvh = Bvh::new(&mesh);
            let eye = Vec3::new(
                rng.range_f32(-2.0, 2.0),
                rng.range_f32(-2.0, 2.0),
                rng.range_f32(1.0, 2.0),
            );
            // Seed 3 puts the eye inside the soup: triangles straddle the eye plane.
            let eye = if seed == 3 {
                Vec3::new(0.05, 0.0, 0.1)
            } else {
                eye
            };
            let camera = Camera::look_at(eye, Vec3::new(0.0, 0.0, -0.2), 50.0, 71, 53);
            let binned = primary_hits(&bvh, &camera);
            let frame = camera.ray_frame();
            let mut hits = 0;
            for (i, got) in binned.iter().enumerate() {
                let (x, y) = (i as u32 % 71, i as u32 / 71);
                let expected = bvh.closest_hit(&frame.ray(x as f32 + 0.5, y as f32 + 0.5));
                match (got, expected) {
                    (None, None) => {}
                    (Some(g), Some(e)) => {
                        hits += 1;
                        assert!(
                            g.triangle == e.triangle || g.t == e.t,
                            "pixel {i}: {g:?} vs {e:?}"
                        );
                        assert_eq!(g.t, e.t, "pixel {i}");
                        if g.triangle == e.triangle {
                            assert!((g.barycentric - e.barycentric).length() < 1e-5);
                        }
                    }
                    _ => panic!("seed {seed} pixel ({x}, {y}): binned {got:?} vs ray {expected:?}"),
                }
            }
            assert!(hits > 500, "seed {seed}: {hits}");
        }
    }
}
