//! The misalignment of a synthetic reference: how a generated image disagrees
//! with the mesh it was conditioned on.
//!
//! ControlNet follows the normal map only roughly: silhouettes drift by a few
//! pixels, parts bulge or shrink, the whole object sits slightly off (section
//! 3.3 and the Matcher ablation of the paper). [`Misalignment`] models that as
//! a small scale about the image centre, a shift, and a smooth displacement
//! field made of a few low-frequency sinusoids. It maps each *output* pixel to
//! the *source* position it shows, so images are resampled without holes and
//! label maps (part ids, masks) are warped by the very same map.
//!
//! Coordinates are normalised by the image width on both axes, so a warp is
//! isotropic and means the same at any resolution.

use image::{GrayImage, Luma, Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use crate::services::config::SyntheticConfig;
use crate::util::Rng;

/// Sinusoids summed into the displacement field.
const WAVES: usize = 3;

/// One sinusoidal component of the displacement field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Wave {
    /// Unit direction along which the wave varies.
    pub direction: [f64; 2],
    /// Cycles per image width.
    pub frequency: f64,
    /// Phase in radians.
    pub phase: f64,
    /// Peak displacement, in image widths.
    pub displacement: [f64; 2],
}

/// A map from output pixels to source positions (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Misalignment {
    /// Added to the source position, in image widths.
    pub shift: [f64; 2],
    /// Magnification about the image centre (1 = none).
    pub scale: f64,
    /// The smooth displacement field.
    pub waves: Vec<Wave>,
}

impl Misalignment {
    /// No misalignment at all.
    pub fn identity() -> Self {
        Self {
            shift: [0.0, 0.0],
            scale: 1.0,
            waves: Vec::new(),
        }
    }

    /// A random misalignment within the bounds of `config`.
    pub fn sample(rng: &mut Rng, config: &SyntheticConfig) -> Self {
        let shift = [
            (rng.next_f64() * 2.0 - 1.0) * config.shift,
            (rng.next_f64() * 2.0 - 1.0) * config.shift,
        ];
        let scale = 1.0 + (rng.next_f64() * 2.0 - 1.0) * config.scale;
        let weights: Vec<f64> = (0..WAVES).map(|_| 0.2 + rng.next_f64()).collect();
        let total: f64 = weights.iter().sum();
        let waves = weights
            .iter()
            .map(|w| {
                let angle = rng.next_f64() * std::f64::consts::TAU;
                let push = rng.next_f64() * std::f64::consts::TAU;
                let magnitude = config.warp_amplitude * w / total;
                Wave {
                    direction: [angle.cos(), angle.sin()],
                    frequency: config.warp_frequency * (0.5 + rng.next_f64()),
                    phase: rng.next_f64() * std::f64::consts::TAU,
                    displacement: [magnitude * push.cos(), magnitude * push.sin()],
                }
            })
            .collect();
        Self {
            shift,
            scale,
            waves,
        }
    }

    /// An upper bound of how far any pixel moves, in pixels, for a
    /// `width` x `height` image.
    pub fn max_displacement_px(&self, width: u32, height: u32) -> f64 {
        let w = f64::from(width);
        let half_diagonal = 0.5 * (w * w + f64::from(height).powi(2)).sqrt();
        let shift = self.shift[0].hypot(self.shift[1]) * w;
        let scale = (1.0 / self.scale - 1.0).abs() * half_diagonal;
        let waves: f64 = self
            .waves
            .iter()
            .map(|wave| wave.displacement[0].hypot(wave.displacement[1]) * w)
            .sum();
        shift + scale + waves
    }

    /// An upper bound of the local stretch: a one-pixel step in the output
    /// moves the source by between `1 - s` and `1 + s` pixels.
    pub fn max_stretch(&self) -> f64 {
        let waves: f64 = self
            .waves
            .iter()
            .map(|w| {
                std::f64::consts::TAU * w.frequency * w.displacement[0].hypot(w.displacement[1])
            })
            .sum();
        (1.0 / self.scale - 1.0).abs() + waves
    }

    /// The source position (in pixels, continuous, pixel centres at +0.5)
    /// shown at the centre of output pixel `(x, y)`.
    pub fn source(&self, x: u32, y: u32, width: u32, height: u32) -> (f64, f64) {
        let w = f64::from(width);
        let (u, v) = ((f64::from(x) + 0.5) / w, (f64::from(y) + 0.5) / w);
        let (cu, cv) = (0.5, 0.5 * f64::from(height) / w);
        let mut su = cu + (u - cu) / self.scale + self.shift[0];
        let mut sv = cv + (v - cv) / self.scale + self.shift[1];
        for wave in &self.waves {
            let t = std::f64::consts::TAU
                * wave.frequency
                * (wave.direction[0] * u + wave.direction[1] * v)
                + wave.phase;
            let s = t.sin();
            su += wave.displacement[0] * s;
            sv += wave.displacement[1] * s;
        }
        (su * w, sv * w)
    }

    /// `image` resampled through the map (bilinear); source positions off the
    /// image show `background`.
    pub fn warp_rgb(&self, image: &RgbImage, background: Rgb<u8>) -> RgbImage {
        let (width, height) = image.dimensions();
        RgbImage::from_fn(width, height, |x, y| {
            let (sx, sy) = self.source(x, y, width, height);
            bilinear(image, sx - 0.5, sy - 0.5, background)
        })
    }

    /// A label map (part ids, 0 = background) resampled through the map with
    /// nearest-neighbour lookup, so labels are never blended.
    pub fn warp_labels(&self, labels: &[u16], width: u32, height: u32) -> Vec<u16> {
        let mut out = Vec::with_capacity(labels.len());
        for y in 0..height {
            for x in 0..width {
                out.push(match self.nearest(x, y, width, height) {
                    Some((sx, sy)) => labels[(sy * width + sx) as usize],
                    None => 0,
                });
            }
        }
        out
    }

    /// A mask resampled like [`Self::warp_labels`].
    pub fn warp_mask(&self, mask: &GrayImage) -> GrayImage {
        let (width, height) = mask.dimensions();
        GrayImage::from_fn(width, height, |x, y| {
            match self.nearest(x, y, width, height) {
                Some((sx, sy)) => *mask.get_pixel(sx, sy),
                None => Luma([0]),
            }
        })
    }

    /// The source pixel nearest to the source position of `(x, y)`, if on the image.
    fn nearest(&self, x: u32, y: u32, width: u32, height: u32) -> Option<(u32, u32)> {
        let (sx, sy) = self.source(x, y, width, height);
        let (fx, fy) = (sx.floor(), sy.floor());
        (fx >= 0.0 && fy >= 0.0 && fx < f64::from(width) && fy < f64::from(height))
            .then_some((fx as u32, fy as u32))
    }
}

/// Bilinear lookup at continuous pixel coordinates (pixel centres at
/// integers); taps off the image read `background`.
fn bilinear(image: &RgbImage, x: f64, y: f64, background: Rgb<u8>) -> Rgb<u8> {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let tap = |dx: f64, dy: f64| -> [f64; 3] {
        let (px, py) = (x0 + dx, y0 + dy);
        let inside = px >= 0.0
            && py >= 0.0
            && px < f64::from(image.width())
            && py < f64::from(image.height());
        let p = if inside {
            *image.get_pixel(px as u32, py as u32)
        } else {
            background
        };
        p.0.map(f64::from)
    };
    let (a, b, c, d) = (tap(0.0, 0.0), tap(1.0, 0.0), tap(0.0, 1.0), tap(1.0, 1.0));
    let mut out = [0u8; 3];
    for k in 0..3 {
        let top = a[k] + (b[k] - a[k]) * fx;
        let bottom = c[k] + (d[k] - c[k]) * fx;
        out[k] = (top + (bottom - top) * fy).round().clamp(0.0, 255.0) as u8;
    }
    Rgb(out)
}

/// Per-channel gains applied to a synthetic reference, the colour drift of a
/// generated image relative to its prompt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ColourJitter {
    /// Multipliers of R, G, B.
    pub gains: [f64; 3],
}

impl ColourJitter {
    /// Gains drawn uniformly in `1 ± config.colour_jitter`.
    pub fn sample(rng: &mut Rng, config: &SyntheticConfig) -> Self {
        let mut gain = || 1.0 + (rng.next_f64() * 2.0 - 1.0) * config.colour_jitter;
        Self {
            gains: [gain(), gain(), gain()],
        }
    }

    /// `image` with the gains applied (clamped to 8 bits).
    pub fn apply(&self, image: &RgbImage) -> RgbImage {
        let mut out = image.clone();
        for p in out.pixels_mut() {
            for k in 0..3 {
                p.0[k] = (f64::from(p.0[k]) * self.gains[k])
                    .round()
                    .clamp(0.0, 255.0) as u8;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn config() -> SyntheticConfig {
        match crate::services::ServiceConfig::with_protocol("s", "synthetic", Path::new("."))
            .unwrap()
            .backend
        {
            crate::services::BackendConfig::Synthetic(c) => c,
            _ => unreachable!(),
        }
    }

    fn noise_image(seed: u64, w: u32, h: u32) -> RgbImage {
        let mut rng = Rng::new(seed);
        RgbImage::from_fn(w, h, |_, _| {
            Rgb([
                rng.below(256) as u8,
                rng.below(256) as u8,
                rng.below(256) as u8,
            ])
        })
    }

    #[test]
    fn identity_copies_exactly() {
        let img = noise_image(1, 31, 17);
        let id = Misalignment::identity();
        assert_eq!(id.warp_rgb(&img, Rgb([0, 0, 0])), img);
        let labels: Vec<u16> = (0..31 * 17).map(|i| (i % 7) as u16).collect();
        assert_eq!(id.warp_labels(&labels, 31, 17), labels);
    }

    #[test]
    fn an_integer_shift_translates_exactly() {
        let img = noise_image(2, 40, 30);
        let shift = Misalignment {
            shift: [3.0 / 40.0, -2.0 / 40.0],
            ..Misalignment::identity()
        };
        let bg = Rgb([7, 8, 9]);
        let out = shift.warp_rgb(&img, bg);
        for (x, y, p) in out.enumerate_pixels() {
            let (sx, sy) = (x as i64 + 3, y as i64 - 2);
            let expected = if (0..40).contains(&sx) && (0..30).contains(&sy) {
                *img.get_pixel(sx as u32, sy as u32)
            } else {
                bg
            };
            assert_eq!(*p, expected, "pixel ({x}, {y})");
        }
    }

    #[test]
    fn sampled_warps_are_small_smooth_and_reproducible() {
        let cfg = config();
        let (w, h) = (256, 192);
        for seed in 0..20 {
            let m = Misalignment::sample(&mut Rng::new(seed), &cfg);
            assert_eq!(m, Misalignment::sample(&mut Rng::new(seed), &cfg));
            let bound = m.max_displacement_px(w, h);
            // Defaults: 2% shift + 3% scale + 1.5% warp of 256 px.
            assert!(bound < 0.09 * 256.0, "seed {seed}: bound {bound}");
            let mut worst: f64 = 0.0;
            for y in (0..h).step_by(7) {
                for x in (0..w).step_by(7) {
                    let (sx, sy) = m.source(x, y, w, h);
                    let moved = (sx - (f64::from(x) + 0.5)).hypot(sy - (f64::from(y) + 0.5));
                    worst = worst.max(moved);
                    // Smooth: a one-pixel step moves the source by about one pixel.
                    let (nx, ny) = m.source(x + 1, y, w, h);
                    let step = (nx - sx).hypot(ny - sy);
                    let s = m.max_stretch();
                    assert!(s < 0.35, "seed {seed}: stretch {s}");
                    assert!(
                        (1.0 - s..=1.0 + s).contains(&step),
                        "seed {seed}: step {step} at ({x}, {y})"
                    );
                }
            }
            assert!(
                worst <= bound + 1e-9,
                "seed {seed}: moved {worst} > bound {bound}"
            );
            assert!(worst > 0.5, "seed {seed}: a sampled warp moves something");
        }
    }

    #[test]
    fn labels_follow_the_same_map_as_images() {
        let m = Misalignment::sample(&mut Rng::new(5), &config());
        let (w, h) = (64, 48);
        let labels: Vec<u16> = (0..w * h)
            .map(|i| ((i % w) / 8 + 3 * ((i / w) / 8)) as u16 + 1)
            .collect();
        let warped = m.warp_labels(&labels, w, h);
        // Brute force: every output label is the label under its source position.
        for y in 0..h {
            for x in 0..w {
                let (sx, sy) = m.source(x, y, w, h);
                let expected = if sx >= 0.0 && sy >= 0.0 && sx < w as f64 && sy < h as f64 {
                    labels[(sy as u32 * w + sx as u32) as usize]
                } else {
                    0
                };
                assert_eq!(warped[(y * w + x) as usize], expected);
            }
        }
        let mask = GrayImage::from_fn(w, h, |x, y| {
            Luma([if labels[(y * w + x) as usize] == 5 {
                255
            } else {
                0
            }])
        });
        let warped_mask = m.warp_mask(&mask);
        for (i, p) in warped_mask.pixels().enumerate() {
            assert_eq!(p.0[0] == 255, warped[i] == 5);
        }
    }

    #[test]
    fn colour_jitter_scales_channels() {
        let j = ColourJitter {
            gains: [1.1, 0.9, 1.0],
        };
        let img = RgbImage::from_pixel(2, 2, Rgb([100, 100, 250]));
        assert_eq!(j.apply(&img).get_pixel(0, 0).0, [110, 90, 250]);
        let sampled = ColourJitter::sample(&mut Rng::new(3), &config());
        assert!(sampled.gains.iter().all(|g| (0.92..=1.08).contains(g)));
    }
}
