//! A part's material maps as the scene renderer samples them: the four PBR
//! maps packed into one 8-channel mip pyramid, trilinear lookups on the
//! tiled unit square, and the transpose of those lookups for the adjoint.
//!
//! Channels, in order: base colour RGB (sRGB-encoded, as painted), the
//! tangent-space normal xyz, roughness, metallic ([`CHANNELS`]). Level 0 is
//! the maps' own resolution; each further level is a 2x2 box average, down to
//! one texel (odd sides stop the pyramid early).
//!
//! Texture coordinates are the mesh's UVs (OBJ style, v up) times the part's
//! UV scale `k`: the unit tile is sampled at `(s, t) = (k u, k v)`, i.e. at
//! image column `s N` and row `(1 - t) N` (image rows go down). This is
//! glTF's `(s, 1 - t)`, so a mesh exported with UVs `(k u, 1 - k v)` shows
//! the same texture.

use crate::material::graph::{MapGrads, Maps};
use crate::material::image::{Image, lerp_taps};

/// Channels per texel: base colour (3), normal (3), roughness, metallic.
pub const CHANNELS: usize = 8;

/// One level of the pyramid: `n x n` texels of [`CHANNELS`] interleaved floats.
#[derive(Debug, Clone)]
pub struct Level {
    pub n: usize,
    pub data: Vec<f32>,
}

/// A part's maps as a packed mip pyramid.
#[derive(Debug, Clone)]
pub struct Texture {
    pub levels: Vec<Level>,
}

/// Where one lookup reads: up to two levels of four texels each, with weights.
#[derive(Debug, Clone, Copy, Default)]
pub struct Taps {
    /// `(level, flat texel index, weight)`; unused entries have weight 0.
    pub taps: [(u8, u32, f32); 8],
}

impl Texture {
    /// Packs `maps` and builds the pyramid.
    pub fn from_maps(maps: &Maps) -> Texture {
        let n = maps.size;
        let mut data = vec![0.0f32; n * n * CHANNELS];
        for (t, px) in data.chunks_mut(CHANNELS).enumerate() {
            px[0..3].copy_from_slice(&maps.basecolor.data[3 * t..3 * t + 3]);
            px[3..6].copy_from_slice(&maps.normal.data[3 * t..3 * t + 3]);
            px[6] = maps.roughness.data[t];
            px[7] = maps.metallic.data[t];
        }
        let mut levels = vec![Level { n, data }];
        loop {
            let last = &levels[levels.len() - 1];
            if last.n < 2 || last.n % 2 != 0 {
                break;
            }
            levels.push(downsample(last));
        }
        Texture { levels }
    }

    /// Side of level 0.
    pub fn size(&self) -> usize {
        self.levels[0].n
    }

    /// The taps of a lookup at texture coordinates `(s, t)` whose footprint
    /// spans `footprint` level-0 texels: bilinear in the two levels around
    /// `log2(footprint)`, blended linearly.
    pub fn taps(&self, s: f32, t: f32, footprint: f32) -> Taps {
        let top = (self.levels.len() - 1) as f32;
        let lambda = footprint.max(1.0).log2().clamp(0.0, top);
        let l0 = lambda.floor() as usize;
        let f = lambda - l0 as f32;
        let mut out = Taps::default();
        let mut put = |slot: usize, level: usize, w: f32| {
            let n = self.levels[level].n;
            let (i0, i1, tx) = lerp_taps(s * n as f32 - 0.5, n);
            let (j0, j1, ty) = lerp_taps((1.0 - t) * n as f32 - 0.5, n);
            let l = level as u8;
            out.taps[slot] = (l, (j0 * n + i0) as u32, w * (1.0 - tx) * (1.0 - ty));
            out.taps[slot + 1] = (l, (j0 * n + i1) as u32, w * tx * (1.0 - ty));
            out.taps[slot + 2] = (l, (j1 * n + i0) as u32, w * (1.0 - tx) * ty);
            out.taps[slot + 3] = (l, (j1 * n + i1) as u32, w * tx * ty);
        };
        put(0, l0, 1.0 - f);
        if f > 0.0 && l0 + 1 < self.levels.len() {
            put(4, l0 + 1, f);
        }
        out
    }

    /// The texel value at `taps`.
    #[inline]
    pub fn fetch(&self, taps: &Taps) -> [f32; CHANNELS] {
        let mut v = [0.0f32; CHANNELS];
        for &(l, i, w) in &taps.taps {
            if w == 0.0 {
                continue;
            }
            let px = &self.levels[l as usize].data[i as usize * CHANNELS..][..CHANNELS];
            for k in 0..CHANNELS {
                v[k] += w * px[k];
            }
        }
        v
    }

    /// Offsets of each level in a flat gradient buffer of [`Texture::grad_len`] floats.
    pub fn level_offsets(&self) -> Vec<usize> {
        let mut at = 0;
        self.levels
            .iter()
            .map(|l| {
                let o = at;
                at += l.n * l.n * CHANNELS;
                o
            })
            .collect()
    }

    /// Floats in a gradient buffer covering every level.
    pub fn grad_len(&self) -> usize {
        self.levels.iter().map(|l| l.n * l.n * CHANNELS).sum()
    }

    /// The transpose of [`Texture::fetch`]: adds `g` at `taps` into `buf`
    /// (laid out by `offsets`).
    #[inline]
    pub fn splat(buf: &mut [f32], offsets: &[usize], taps: &Taps, g: &[f32; CHANNELS]) {
        for &(l, i, w) in &taps.taps {
            if w == 0.0 {
                continue;
            }
            let px = &mut buf[offsets[l as usize] + i as usize * CHANNELS..][..CHANNELS];
            for k in 0..CHANNELS {
                px[k] += w * g[k];
            }
        }
    }

    /// Pushes a per-level gradient buffer down the pyramid (the adjoint of the
    /// box averages) and unpacks it into map gradients.
    pub fn grads_to_maps(&self, mut buf: Vec<f32>) -> MapGrads {
        let offsets = self.level_offsets();
        for l in (1..self.levels.len()).rev() {
            let (fine, coarse) = buf.split_at_mut(offsets[l]);
            let fine = &mut fine[offsets[l - 1]..];
            let m = self.levels[l].n;
            let n = self.levels[l - 1].n;
            for j in 0..n {
                for i in 0..n {
                    let src = &coarse[((j / 2) * m + i / 2) * CHANNELS..][..CHANNELS];
                    let dst = &mut fine[(j * n + i) * CHANNELS..][..CHANNELS];
                    for k in 0..CHANNELS {
                        dst[k] += 0.25 * src[k];
                    }
                }
            }
        }
        let n = self.size();
        let mut g = MapGrads::zeros(n);
        for (t, px) in buf[..n * n * CHANNELS].chunks(CHANNELS).enumerate() {
            g.basecolor.data[3 * t..3 * t + 3].copy_from_slice(&px[0..3]);
            g.normal.data[3 * t..3 * t + 3].copy_from_slice(&px[3..6]);
            g.roughness.data[t] = px[6];
            g.metallic.data[t] = px[7];
        }
        g
    }
}

fn downsample(level: &Level) -> Level {
    let m = level.n / 2;
    let mut data = vec![0.0f32; m * m * CHANNELS];
    let at = |i: usize, j: usize| &level.data[(j * level.n + i) * CHANNELS..][..CHANNELS];
    for j in 0..m {
        for i in 0..m {
            let quad = [
                at(2 * i, 2 * j),
                at(2 * i + 1, 2 * j),
                at(2 * i, 2 * j + 1),
                at(2 * i + 1, 2 * j + 1),
            ];
            let dst = &mut data[(j * m + i) * CHANNELS..][..CHANNELS];
            for k in 0..CHANNELS {
                dst[k] = 0.25 * (quad[0][k] + quad[1][k] + quad[2][k] + quad[3][k]);
            }
        }
    }
    Level { n: m, data }
}

/// Maps of one constant value per channel, for tests and flat materials.
pub fn flat_maps(size: usize, basecolor: [f32; 3], roughness: f32, metallic: f32) -> Maps {
    Maps {
        size,
        basecolor: Image::filled(size, &basecolor),
        normal: Image::filled(size, &[0.0, 0.0, 1.0]),
        roughness: Image::filled(size, &[roughness]),
        metallic: Image::filled(size, &[metallic]),
        height: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    fn random_maps(n: usize, seed: u64) -> Maps {
        let mut rng = Rng::new(seed);
        let mut m = flat_maps(n, [0.5; 3], 0.5, 0.0);
        for v in m
            .basecolor
            .data
            .iter_mut()
            .chain(&mut m.roughness.data)
            .chain(&mut m.metallic.data)
            .chain(&mut m.normal.data)
        {
            *v = rng.next_f32();
        }
        m
    }

    #[test]
    fn level_zero_lookups_hit_texel_centres_and_wrap() {
        let maps = random_maps(8, 1);
        let tex = Texture::from_maps(&maps);
        assert_eq!(
            tex.levels.iter().map(|l| l.n).collect::<Vec<_>>(),
            [8, 4, 2, 1]
        );
        // Texel (i, j) centre: s = (i + 0.5) / n, row j = (1 - t) n - 0.5.
        let (i, j) = (3, 6);
        let s = (i as f32 + 0.5) / 8.0;
        let t = 1.0 - (j as f32 + 0.5) / 8.0;
        let v = tex.fetch(&tex.taps(s, t, 1.0));
        assert!((v[6] - maps.roughness.at(i, j, 0)).abs() < 1e-6);
        assert!((v[1] - maps.basecolor.at(i, j, 1)).abs() < 1e-6);
        let w = tex.fetch(&tex.taps(s + 2.0, t - 3.0, 1.0));
        assert!((w[6] - v[6]).abs() < 1e-5);
        // A footprint of 4 texels reads level 2 only: the mean of a 4x4 block.
        let v = tex.fetch(&tex.taps(0.25, 1.0 - 0.25, 4.0));
        let mean: f32 = (0..4)
            .flat_map(|j| (0..4).map(move |i| (i, j)))
            .map(|(i, j)| maps.metallic.at(i, j, 0))
            .sum::<f32>()
            / 16.0;
        assert!((v[7] - mean).abs() < 1e-5, "{} vs {mean}", v[7]);
    }

    #[test]
    fn splat_then_grads_to_maps_is_the_transpose_of_fetch() {
        let maps = random_maps(16, 2);
        let tex = Texture::from_maps(&maps);
        let mut rng = Rng::new(3);
        let offsets = tex.level_offsets();
        let mut buf = vec![0.0f32; tex.grad_len()];
        let mut lhs = 0.0f64;
        let mut lookups = Vec::new();
        for _ in 0..20 {
            let taps = tex.taps(
                rng.range_f32(-2.0, 2.0),
                rng.range_f32(-2.0, 2.0),
                rng.range_f32(0.5, 12.0),
            );
            let g: [f32; CHANNELS] = std::array::from_fn(|_| rng.range_f32(-1.0, 1.0));
            let v = tex.fetch(&taps);
            lhs += v.iter().zip(&g).map(|(a, b)| f64::from(a * b)).sum::<f64>();
            Texture::splat(&mut buf, &offsets, &taps, &g);
            lookups.push(taps);
        }
        let grads = tex.grads_to_maps(buf);
        let dot = |a: &Image, b: &Image| -> f64 {
            a.data
                .iter()
                .zip(&b.data)
                .map(|(x, y)| f64::from(x * y))
                .sum()
        };
        let rhs = dot(&grads.basecolor, &maps.basecolor)
            + dot(&grads.normal, &maps.normal)
            + dot(&grads.roughness, &maps.roughness)
            + dot(&grads.metallic, &maps.metallic);
        assert!(
            (lhs - rhs).abs() < 1e-3 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
    }
}
