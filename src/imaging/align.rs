//! The `masks.align` algorithm (section 3.4, appendix "Smoothing Matcher
//! Masks"): smooth a Matcher mask M_I with a median filter, a binary erosion and
//! the removal of connected regions smaller than beta * P_r, where P_r is the
//! pixel count of the smallest connected region of the rendered part mask M_R;
//! then M_ij = M_R AND M_I.

use super::{
    ImagingError, Mask, and, connected_components, erode, median_filter, remove_small_regions,
    same_size,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Fraction of the smallest rendered region below which a Matcher region is
/// dropped (appendix "Smoothing Matcher Masks", beta = 0.5).
pub const DEFAULT_BETA: f32 = 0.5;

/// Median window radius: the paper gives no size; a 5x5 window removes the
/// speckle and pinholes of Matcher masks at 512 px without rounding off thin parts.
pub const DEFAULT_MEDIAN_RADIUS: u32 = 2;

/// Erosion radius: the paper gives no size; a 3x3 element cuts the thin
/// bridges and fringes that Matcher leaves along part borders.
pub const DEFAULT_EROSION_RADIUS: u32 = 1;

/// Parameters of the mask smoothing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlignParams {
    /// Median filter window radius in pixels (side `2r + 1`); 0 skips the step.
    pub median_radius: u32,
    /// Erosion structuring element radius in pixels (side `2r + 1`); 0 skips it.
    pub erosion_radius: u32,
    /// Regions of the smoothed Matcher mask with fewer than `beta * P_r` pixels
    /// are dropped, P_r being the smallest connected region of the rendered mask.
    pub beta: f32,
}

impl Default for AlignParams {
    fn default() -> Self {
        Self {
            median_radius: DEFAULT_MEDIAN_RADIUS,
            erosion_radius: DEFAULT_EROSION_RADIUS,
            beta: DEFAULT_BETA,
        }
    }
}

/// P_r: the pixel count of the smallest connected region of `mask` (0 if empty).
pub fn smallest_region_pixels(mask: &Mask) -> u32 {
    connected_components(mask).smallest().unwrap_or(0)
}

/// The aligned mask M_ij of one part: the smoothed Matcher mask AND the rendered
/// part mask. Both masks must have the same size.
pub fn align(rendered: &Mask, matcher: &Mask, params: &AlignParams) -> Result<Mask, ImagingError> {
    same_size("masks.align", rendered.dimensions(), matcher.dimensions())?;
    let smoothed = erode(
        &median_filter(matcher, params.median_radius),
        params.erosion_radius,
    );
    let min_pixels = (params.beta.max(0.0) * smallest_region_pixels(rendered) as f32).ceil() as u32;
    and(rendered, &remove_small_regions(&smoothed, min_pixels))
}

/// [`align`] for many parts at once, in parallel: `(rendered, matcher)` pairs in,
/// aligned masks out in the same order.
pub fn align_parts(
    pairs: &[(&Mask, &Mask)],
    params: &AlignParams,
) -> Result<Vec<Mask>, ImagingError> {
    pairs.par_iter().map(|(r, m)| align(r, m, params)).collect()
}

#[cfg(test)]
mod tests {
    use super::super::{count_set, iou, is_set, testutil};
    use super::*;
    use crate::util::Rng;
    use image::Luma;

    /// A clean part mask: a seat-like ellipse and two leg-like bars.
    fn clean(w: u32, h: u32) -> Mask {
        let mut m = testutil::ellipses(w, h, &[(64.0, 50.0, 40.0, 22.0)]);
        for y in 70..120 {
            for x in (30..42).chain(86..98) {
                m.put_pixel(x, y, Luma([255]));
            }
        }
        m
    }

    /// `mask` under a smooth warp and a small shift, as a generated reference
    /// disagrees with the rendered geometry.
    fn warped(mask: &Mask, seed: u64) -> Mask {
        let mut rng = Rng::new(seed);
        let (w, h) = mask.dimensions();
        let (ax, ay) = (rng.range_f32(1.0, 2.5), rng.range_f32(1.0, 2.5));
        let (tx, ty) = (rng.range_f32(-2.0, 2.0), rng.range_f32(-2.0, 2.0));
        Mask::from_fn(w, h, |x, y| {
            let sx = x as f32 + tx + ax * (y as f32 * 0.05).sin();
            let sy = y as f32 + ty + ay * (x as f32 * 0.04).cos();
            let sx = sx.round().clamp(0.0, w as f32 - 1.0);
            let sy = sy.round().clamp(0.0, h as f32 - 1.0);
            Luma([if is_set(mask, sx as u32, sy as u32) {
                255
            } else {
                0
            }])
        })
    }

    /// What Matcher gives back for `truth`: a border that overshoots by a
    /// pixel, speckle, holes and spurious blobs.
    fn noisy(truth: &Mask, seed: u64) -> Mask {
        let mut rng = Rng::new(seed ^ 0x5eed);
        let (w, h) = truth.dimensions();
        let mut m = super::super::dilate(truth, 1);
        for _ in 0..(w * h / 12) {
            let (x, y) = (rng.below(w as u64) as u32, rng.below(h as u64) as u32);
            let v = if rng.next_f32() < 0.5 { 0 } else { 255 };
            m.put_pixel(x, y, Luma([v]));
        }
        for _ in 0..12 {
            let (cx, cy) = (rng.below(w as u64) as i64, rng.below(h as u64) as i64);
            for y in (cy - 2).max(0)..(cy + 3).min(h as i64) {
                for x in (cx - 2).max(0)..(cx + 3).min(w as i64) {
                    m.put_pixel(x as u32, y as u32, Luma([255]));
                }
            }
        }
        m
    }

    #[test]
    fn smoothing_raises_iou_with_the_clean_mask() {
        let rendered = clean(128, 128);
        for seed in 0..5 {
            // The part as it really appears in the reference, and Matcher's noisy view of it.
            let truth = and(&rendered, &warped(&rendered, seed)).unwrap();
            let matcher = noisy(&warped(&rendered, seed), seed);
            let before = iou(&and(&rendered, &matcher).unwrap(), &truth).unwrap();
            let aligned = align(&rendered, &matcher, &AlignParams::default()).unwrap();
            let after = iou(&aligned, &truth).unwrap();
            assert!(
                after > before + 0.05,
                "seed {seed}: iou {before:.3} -> {after:.3}"
            );
            assert!(after > 0.95, "seed {seed}: iou {after:.3}");
        }
    }

    #[test]
    fn regions_below_beta_times_smallest_rendered_region_are_dropped() {
        // Rendered: two regions of 100 and 400 pixels, so P_r = 100 and the cut is 50.
        let mut rendered = Mask::new(60, 30);
        let mut matcher = Mask::new(60, 30);
        for y in 0..10 {
            for x in 0..10 {
                rendered.put_pixel(x, y, Luma([255]));
            }
        }
        for y in 0..20 {
            for x in 30..50 {
                rendered.put_pixel(x, y, Luma([255]));
            }
        }
        // Matcher: a 7x7 blob (49 < 50, dropped) and an 8x8 blob (64, kept).
        for y in 1..8 {
            for x in 1..8 {
                matcher.put_pixel(x, y, Luma([255]));
            }
        }
        for y in 2..10 {
            for x in 32..40 {
                matcher.put_pixel(x, y, Luma([255]));
            }
        }
        let params = AlignParams {
            median_radius: 0,
            erosion_radius: 0,
            beta: 0.5,
        };
        assert_eq!(smallest_region_pixels(&rendered), 100);
        let out = align(&rendered, &matcher, &params).unwrap();
        assert_eq!(count_set(&out), 64);
        assert!(is_set(&out, 35, 5) && !is_set(&out, 4, 4));
    }

    #[test]
    fn result_lies_inside_the_rendered_mask_and_sizes_must_match() {
        let truth = clean(128, 128);
        let rendered = erode(&truth, 4);
        let out = align(&rendered, &noisy(&truth, 9), &AlignParams::default()).unwrap();
        assert_eq!(and(&out, &rendered).unwrap(), out);
        assert!(align(&rendered, &Mask::new(5, 5), &AlignParams::default()).is_err());
        let many = align_parts(
            &[(&rendered, &truth), (&truth, &truth)],
            &AlignParams::default(),
        )
        .unwrap();
        assert_eq!(many.len(), 2);
        assert_eq!(
            many[1],
            align(&truth, &truth, &AlignParams::default()).unwrap()
        );
    }
}
