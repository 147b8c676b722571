//! The errors of a synthetic matcher: what `masks.align` has to clean.
//!
//! A real Matcher mask is roughly right but noisy (appendix "Smoothing Matcher
//! Masks"): isolated wrong pixels, holes where the part has texture or
//! shadow, and spurious regions on neighbouring parts. [`corrupt`] adds the
//! three to a clean mask: holes cut inside it, blobs added next to it, then
//! speckle around it (its bounding box grown by a quarter on each side), so
//! the noise scales with the part instead of drowning a small one.

use image::{GrayImage, Luma};
use serde::{Deserialize, Serialize};

use crate::services::config::SyntheticConfig;
use crate::util::Rng;

/// How strongly a clean mask is corrupted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MaskNoise {
    /// Probability that a pixel is flipped.
    pub speckle: f64,
    /// Holes cut inside the mask.
    pub holes: u32,
    /// Blobs added outside it.
    pub blobs: u32,
    /// Mean radius of holes and blobs, in image widths.
    pub radius: f64,
}

impl MaskNoise {
    /// The noise of a `synthetic` matcher table.
    pub fn from_config(config: &SyntheticConfig) -> Self {
        Self {
            speckle: config.speckle,
            holes: config.holes,
            blobs: config.blobs,
            radius: config.blob_radius,
        }
    }
}

/// `clean` (255 inside) with holes, blobs and speckle drawn from `rng`.
pub fn corrupt(clean: &GrayImage, noise: &MaskNoise, rng: &mut Rng) -> GrayImage {
    let width = clean.width();
    let mut mask = clean.clone();
    let inside: Vec<(u32, u32)> = clean
        .enumerate_pixels()
        .filter(|(_, _, p)| p.0[0] > 127)
        .map(|(x, y, _)| (x, y))
        .collect();
    let base_radius = noise.radius * f64::from(width);
    let radius = |rng: &mut Rng| base_radius * (0.5 + rng.next_f64());

    if !inside.is_empty() {
        for _ in 0..noise.holes {
            let (cx, cy) = inside[rng.below(inside.len() as u64) as usize];
            let r = radius(rng);
            paint_disk(&mut mask, f64::from(cx) + 0.5, f64::from(cy) + 0.5, r, 0);
        }
    }
    for _ in 0..noise.blobs {
        let r = radius(rng);
        let Some((cx, cy)) = blob_centre(clean, &inside, r, rng) else {
            continue;
        };
        paint_disk(&mut mask, cx, cy, r, 255);
    }
    if noise.speckle > 0.0 {
        let (x0, y0, x1, y1) = speckle_region(&inside, clean.width(), clean.height());
        for y in y0..y1 {
            for x in x0..x1 {
                if rng.next_f64() < noise.speckle {
                    let p = mask.get_pixel_mut(x, y);
                    p.0[0] = 255 - p.0[0];
                }
            }
        }
    }
    mask
}

/// The part's bounding box grown by a quarter of its size on each side
/// (the whole image for an empty part), as `x0, y0, x1, y1` (exclusive).
fn speckle_region(inside: &[(u32, u32)], width: u32, height: u32) -> (u32, u32, u32, u32) {
    if inside.is_empty() {
        return (0, 0, width, height);
    }
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for &(x, y) in inside {
        (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1));
    }
    let (mx, my) = ((x1 - x0).div_ceil(4), (y1 - y0).div_ceil(4));
    (
        x0.saturating_sub(mx),
        y0.saturating_sub(my),
        (x1 + mx).min(width),
        (y1 + my).min(height),
    )
}

/// A blob centre outside `clean`: a few radii away from a random pixel of the
/// part (where Matcher's false positives are, on neighbouring parts), or
/// anywhere when the part is empty.
fn blob_centre(
    clean: &GrayImage,
    inside: &[(u32, u32)],
    r: f64,
    rng: &mut Rng,
) -> Option<(f64, f64)> {
    let (w, h) = (f64::from(clean.width()), f64::from(clean.height()));
    for _ in 0..16 {
        let (cx, cy) = if inside.is_empty() {
            (rng.next_f64() * w, rng.next_f64() * h)
        } else {
            let (px, py) = inside[rng.below(inside.len() as u64) as usize];
            let angle = rng.next_f64() * std::f64::consts::TAU;
            let distance = r * (1.5 + 3.0 * rng.next_f64());
            (
                f64::from(px) + 0.5 + distance * angle.cos(),
                f64::from(py) + 0.5 + distance * angle.sin(),
            )
        };
        if cx < 0.0 || cy < 0.0 || cx >= w || cy >= h {
            continue;
        }
        if clean.get_pixel(cx as u32, cy as u32).0[0] <= 127 {
            return Some((cx, cy));
        }
    }
    None
}

fn paint_disk(mask: &mut GrayImage, cx: f64, cy: f64, r: f64, value: u8) {
    let (w, h) = mask.dimensions();
    let x0 = (cx - r).floor().max(0.0) as u32;
    let y0 = (cy - r).floor().max(0.0) as u32;
    let x1 = ((cx + r).ceil().max(0.0) as u32).min(w);
    let y1 = ((cy + r).ceil().max(0.0) as u32).min(h);
    for y in y0..y1 {
        for x in x0..x1 {
            let (dx, dy) = (f64::from(x) + 0.5 - cx, f64::from(y) + 0.5 - cy);
            if dx * dx + dy * dy <= r * r {
                mask.put_pixel(x, y, Luma([value]));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disk(w: u32, h: u32, r: f64) -> GrayImage {
        let mut m = GrayImage::new(w, h);
        paint_disk(&mut m, f64::from(w) / 2.0, f64::from(h) / 2.0, r, 255);
        m
    }

    fn count(m: &GrayImage) -> usize {
        m.pixels().filter(|p| p.0[0] == 255).count()
    }

    const QUIET: MaskNoise = MaskNoise {
        speckle: 0.0,
        holes: 0,
        blobs: 0,
        radius: 0.05,
    };

    #[test]
    fn no_noise_changes_nothing() {
        let clean = disk(80, 60, 20.0);
        assert_eq!(corrupt(&clean, &QUIET, &mut Rng::new(1)), clean);
    }

    #[test]
    fn speckle_flips_the_expected_fraction_around_the_part() {
        let clean = disk(200, 200, 60.0);
        let noisy = corrupt(
            &clean,
            &MaskNoise {
                speckle: 0.01,
                ..QUIET
            },
            &mut Rng::new(2),
        );
        let flipped: Vec<(u32, u32)> = clean
            .enumerate_pixels()
            .zip(noisy.pixels())
            .filter(|((_, _, a), b)| a != b)
            .map(|((x, y, _), _)| (x, y))
            .collect();
        // The disk spans 120 px; grown by 30 px a side, 180 x 180 px at
        // p = 0.01 flip 324 on average (standard deviation 18).
        assert!((250..400).contains(&flipped.len()), "{}", flipped.len());
        assert!(
            flipped
                .iter()
                .all(|&(x, y)| (10..190).contains(&x) && (10..190).contains(&y))
        );
    }

    #[test]
    fn holes_only_remove_and_blobs_only_add_outside() {
        let clean = disk(120, 90, 30.0);
        let holed = corrupt(&clean, &MaskNoise { holes: 3, ..QUIET }, &mut Rng::new(3));
        assert!(count(&holed) < count(&clean));
        for (a, b) in clean.pixels().zip(holed.pixels()) {
            assert!(b.0[0] <= a.0[0], "a hole added a pixel");
        }
        let blobbed = corrupt(&clean, &MaskNoise { blobs: 3, ..QUIET }, &mut Rng::new(4));
        assert!(count(&blobbed) > count(&clean));
        for (a, b) in clean.pixels().zip(blobbed.pixels()) {
            assert!(b.0[0] >= a.0[0], "a blob removed a pixel");
        }
        // Blobs start outside the part, so some of each lies outside it.
        let added = clean
            .pixels()
            .zip(blobbed.pixels())
            .filter(|(a, b)| a != b)
            .count();
        assert!(added > 0);
    }

    #[test]
    fn empty_masks_get_blobs_anywhere_and_no_holes() {
        let empty = GrayImage::new(50, 50);
        let noisy = corrupt(
            &empty,
            &MaskNoise {
                holes: 5,
                blobs: 2,
                ..QUIET
            },
            &mut Rng::new(5),
        );
        assert!(count(&noisy) > 0);
        assert_eq!(
            corrupt(&empty, &MaskNoise { holes: 5, ..QUIET }, &mut Rng::new(5)),
            empty
        );
    }

    #[test]
    fn corruption_is_reproducible() {
        let clean = disk(64, 64, 16.0);
        let noise = MaskNoise {
            speckle: 0.02,
            holes: 2,
            blobs: 2,
            radius: 0.04,
        };
        assert_eq!(
            corrupt(&clean, &noise, &mut Rng::new(9)),
            corrupt(&clean, &noise, &mut Rng::new(9))
        );
        assert_ne!(
            corrupt(&clean, &noise, &mut Rng::new(9)),
            corrupt(&clean, &noise, &mut Rng::new(10))
        );
    }
}
