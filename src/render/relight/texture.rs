//! A part's material maps as the renderer samples them: one interleaved
//! texel of linear albedo, tangent-space normal, roughness and metalness,
//! in a mip pyramid (2x2 box filter) for trilinear lookups that do not
//! alias when a texture is seen small.
//!
//! Lookups take texture coordinates as [`crate::export::parts::texture_uv`]
//! makes them (V up, repeating) — the same convention the exported files use.

use glam::{Vec2, Vec3};

use crate::export::parts::texel_position;
use crate::material::graph::Maps;
use crate::material::image::lerp_taps;

/// The display gamma that base colours are decoded with (as the exemplar).
pub const GAMMA: f32 = 2.2;

/// Channels per texel: albedo rgb, normal xyz, roughness, metallic.
const C: usize = 8;

/// The material at one point of a texture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Texel {
    /// Linear albedo.
    pub albedo: Vec3,
    /// Unit tangent-space normal (OpenGL convention).
    pub normal: Vec3,
    pub roughness: f32,
    pub metallic: f32,
}

#[derive(Debug, Clone)]
struct Level {
    n: usize,
    data: Vec<[f32; C]>,
}

/// A mip-mapped material texture.
#[derive(Debug, Clone)]
pub struct SurfaceTexture {
    levels: Vec<Level>,
}

impl SurfaceTexture {
    /// Builds the pyramid from a graph's maps. Base colour is clamped to
    /// `[0, 1]` and linearised, roughness and metalness are clamped to
    /// `[0, 1]`, as the exported 8-bit files hold them.
    pub fn from_maps(maps: &Maps) -> Self {
        let n = maps.size;
        let data = (0..n * n)
            .map(|t| {
                let bc = |k: usize| maps.basecolor.data[3 * t + k].clamp(0.0, 1.0).powf(GAMMA);
                let nm =
                    Vec3::from_slice(&maps.normal.data[3 * t..3 * t + 3]).normalize_or(Vec3::Z);
                [
                    bc(0),
                    bc(1),
                    bc(2),
                    nm.x,
                    nm.y,
                    nm.z,
                    maps.roughness.data[t].clamp(0.0, 1.0),
                    maps.metallic.data[t].clamp(0.0, 1.0),
                ]
            })
            .collect();
        let mut levels = vec![Level { n, data }];
        while let Some(last) = levels.last() {
            if last.n < 2 || !last.n.is_multiple_of(2) {
                break;
            }
            let m = last.n / 2;
            let mut data = vec![[0.0; C]; m * m];
            for j in 0..m {
                for i in 0..m {
                    let mut sum = [0.0f32; C];
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let src = &last.data[(2 * j + dy) * last.n + 2 * i + dx];
                        for k in 0..C {
                            sum[k] += src[k] * 0.25;
                        }
                    }
                    data[j * m + i] = sum;
                }
            }
            levels.push(Level { n: m, data });
        }
        Self { levels }
    }

    /// Side of the finest level.
    pub fn size(&self) -> usize {
        self.levels[0].n
    }

    /// The number of mip levels.
    pub fn level_count(&self) -> usize {
        self.levels.len()
    }

    /// The material at texture coordinate `t`, filtered at mip level `lod`
    /// (0 = finest; fractional levels blend the two nearest).
    pub fn sample(&self, t: Vec2, lod: f32) -> Texel {
        let top = (self.levels.len() - 1) as f32;
        let lod = if lod.is_finite() {
            lod.clamp(0.0, top)
        } else {
            0.0
        };
        let k = lod.floor() as usize;
        let f = lod - k as f32;
        let mut texel = self.bilinear(k, t);
        if f > 0.0 && k + 1 < self.levels.len() {
            let coarse = self.bilinear(k + 1, t);
            for c in 0..C {
                texel[c] += (coarse[c] - texel[c]) * f;
            }
        }
        Texel {
            albedo: Vec3::new(texel[0], texel[1], texel[2]),
            normal: Vec3::new(texel[3], texel[4], texel[5]).normalize_or(Vec3::Z),
            roughness: texel[6],
            metallic: texel[7],
        }
    }

    fn bilinear(&self, level: usize, t: Vec2) -> [f32; C] {
        let l = &self.levels[level];
        let p = texel_position(t, l.n);
        let (i0, i1, tx) = lerp_taps(p.x, l.n);
        let (j0, j1, ty) = lerp_taps(p.y, l.n);
        let w = [
            (1.0 - tx) * (1.0 - ty),
            tx * (1.0 - ty),
            (1.0 - tx) * ty,
            tx * ty,
        ];
        let taps = [
            &l.data[j0 * l.n + i0],
            &l.data[j0 * l.n + i1],
            &l.data[j1 * l.n + i0],
            &l.data[j1 * l.n + i1],
        ];
        let mut out = [0.0f32; C];
        for (wk, tap) in w.iter().zip(taps) {
            for c in 0..C {
                out[c] += wk * tap[c];
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::material::image::Image;

    fn checker_maps(n: usize) -> Maps {
        let grey = |f: &dyn Fn(usize, usize) -> f32| Image {
            n,
            c: 1,
            data: (0..n * n).map(|t| f(t % n, t / n)).collect(),
        };
        let mut basecolor = Image::zeros(n, 3);
        for t in 0..n * n {
            let v = if (t % n + t / n).is_multiple_of(2) {
                1.0
            } else {
                0.0
            };
            basecolor.data[3 * t..3 * t + 3].copy_from_slice(&[v, 0.5, 0.0]);
        }
        Maps {
            size: n,
            basecolor,
            normal: Image::filled(n, &[0.0, 0.0, 1.0]),
            roughness: grey(&|i, _| i as f32 / n as f32),
            metallic: grey(&|_, j| if j < n / 2 { 1.0 } else { 0.0 }),
            height: None,
        }
    }

    #[test]
    fn texel_centres_return_the_maps_and_coarse_levels_average() {
        let n = 8;
        let maps = checker_maps(n);
        let tex = SurfaceTexture::from_maps(&maps);
        assert_eq!(tex.level_count(), 4);
        for (i, j) in [(0, 0), (3, 5), (7, 7)] {
            // Texel (i, j) sits at u = (i + 0.5) / n, v = 1 - (j + 0.5) / n.
            let t = Vec2::new(
                (i as f32 + 0.5) / n as f32,
                1.0 - (j as f32 + 0.5) / n as f32,
            );
            let s = tex.sample(t, 0.0);
            let k = j * n + i;
            assert!((s.albedo.x - maps.basecolor.data[3 * k].powf(GAMMA)).abs() < 1e-6);
            assert!((s.albedo.y - 0.5f32.powf(GAMMA)).abs() < 1e-6);
            assert!((s.roughness - maps.roughness.data[k]).abs() < 1e-6);
            assert!((s.metallic - maps.metallic.data[k]).abs() < 1e-6);
            // Repeating: one tile over gives the same texel.
            assert_eq!(tex.sample(t + Vec2::new(1.0, -2.0), 0.0), s);
        }
        // The coarsest level is the mean of everything.
        let top = tex.sample(Vec2::new(0.3, 0.8), 10.0);
        assert!((top.albedo.x - 0.5).abs() < 1e-6);
        assert!((top.metallic - 0.5).abs() < 1e-6);
        assert!(
            (top.roughness - (0..n).map(|i| i as f32 / n as f32).sum::<f32>() / n as f32).abs()
                < 1e-6
        );
        // Half way between two texels in a row, bilinear blends them.
        let mid = tex.sample(Vec2::new(1.0 / n as f32, 1.0 - 0.5 / n as f32), 0.0);
        assert!((mid.albedo.x - 0.5).abs() < 1e-6);
    }
}
