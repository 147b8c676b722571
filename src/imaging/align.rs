//! The `masks.align` algorithm (section 3.4, appendix "Smoothing Matcher
//! Masks"): smooth a Matcher mask M_I with a median filter, a binary erosion and
//! the removal of connected regions smaller than beta * P_r, where P_r is the
//! pixel count of the smallest connected region of the rendered part mask M_R;
//! then M_ij = M_R AND M_I.
//!
//! M_ij is where the render and the reference agree, which is what a fit of
//! renders to the reference needs; but a generated reference is misaligned
//! with the mesh by several pixels, and of a thin or small part (a lamp tube,
//! a desk's rubber feet) the AND keeps a handful of pixels or none. What the
//! reference shows of the part is found by [`register_shift`], the shift
//! that lays M_R over M_I, and [`reference_mask`], M_R so shifted and
//! intersected with M_I: the pixels a material is matched on.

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

/// Largest shift, as a fraction of the image width either way, that
/// [`register_shift`] tries (24 pixels at 512): the misalignment of the
/// synthetic references (a shift of up to 2% of the width, a 3%
/// magnification about the centre and a 1.5% warp) stays within it.
pub const DEFAULT_REGISTER_RANGE: f32 = 0.047;

/// The shift radius, in pixels, of `range` (a fraction of the width) in an
/// image `width` pixels wide.
pub fn register_radius(range: f32, width: u32) -> u32 {
    (range.max(0.0) * width as f32).round() as u32
}

/// Width, in pixels, of the ring around the shifted part in which Matcher
/// pixels count against a shift: a Matcher blob larger than the part would
/// otherwise hold it as well as the part's true place does.
const REGISTER_RING: u32 = 2;

/// The outline's window is sampled every this many pixels each way.
const OUTLINE_STRIDE: usize = 2;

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

/// The object's outline near a part, as the render and the reference show
/// it: the rendered silhouette (every part of the view) and the reference's
/// foreground ([`foreground`]), both the view's size.
#[derive(Debug, Clone, Copy)]
pub struct Silhouettes<'a> {
    /// Set where the view's render shows any part.
    pub rendered: &'a Mask,
    /// Set where the reference shows the object.
    pub reference: &'a Mask,
}

/// Largest colour difference, in 8-bit sRGB steps on any channel, from the
/// backdrop that [`foreground`] still counts as backdrop.
pub const BACKDROP_TOLERANCE: u8 = 12;

/// Where `reference` shows the object rather than its plain backdrop: the
/// pixels whose colour differs from the median colour of the image border by
/// more than `tolerance` on some channel (the prompt asks for a plain backdrop
/// and the object sits in the middle).
pub fn foreground(reference: &image::RgbImage, tolerance: u8) -> Mask {
    let (w, h) = reference.dimensions();
    let mut border: Vec<[u8; 3]> = Vec::new();
    for x in 0..w {
        border.push(reference.get_pixel(x, 0).0);
        border.push(reference.get_pixel(x, h.saturating_sub(1)).0);
    }
    for y in 0..h {
        border.push(reference.get_pixel(0, y).0);
        border.push(reference.get_pixel(w.saturating_sub(1), y).0);
    }
    let backdrop: [u8; 3] = std::array::from_fn(|c| {
        let mut v: Vec<u8> = border.iter().map(|p| p[c]).collect();
        let mid = v.len() / 2;
        v.select_nth_unstable(mid);
        v.get(mid).copied().unwrap_or(0)
    });
    Mask::from_fn(w, h, |x, y| {
        let p = reference.get_pixel(x, y).0;
        let far = (0..3).any(|c| p[c].abs_diff(backdrop[c]) > tolerance);
        image::Luma([if far { 255 } else { 0 }])
    })
}

/// The shift `(dx, dy)`, each within `radius`, that best lays `rendered`
/// over what the reference shows of the part. Two pieces of evidence count,
/// as pixels that agree. The part's Matcher mask: the pixels of the shifted
/// part it covers, less those of a thin ring just outside it (a Matcher blob
/// on a neighbour, larger than the part, covers it as fully, but only the
/// part's true place has background around it). And, given `silhouettes`,
/// the object's outline around the part (its box grown by `radius`): the
/// pixels where the shifted render and the reference agree on object or
/// backdrop. The outline is what places a small part whose Matcher mask holes
/// have emptied, and it pins the shift along every edge near the part; the
/// Matcher mask places a part deep inside the silhouette. Among equal scores
/// the smallest shift wins. Every mask must have the same size; an empty
/// `rendered` gives `(0, 0)`.
pub fn register_shift(
    rendered: &Mask,
    matcher: &Mask,
    silhouettes: Option<Silhouettes<'_>>,
    radius: u32,
) -> Result<(i32, i32), ImagingError> {
    same_size(
        "mask registration",
        rendered.dimensions(),
        matcher.dimensions(),
    )?;
    if let Some(s) = silhouettes {
        same_size(
            "mask registration",
            rendered.dimensions(),
            s.rendered.dimensions(),
        )?;
        same_size(
            "mask registration",
            rendered.dimensions(),
            s.reference.dimensions(),
        )?;
    }
    let Some(bbox) = super::bounding_box(rendered) else {
        return Ok((0, 0));
    };
    let set = |m: &Mask| -> Vec<(i32, i32)> {
        m.enumerate_pixels()
            .filter(|(_, _, p)| p[0] >= 128)
            .map(|(x, y, _)| (x as i32, y as i32))
            .collect()
    };
    let inside = set(rendered);
    let ring: Vec<(i32, i32)> = set(&super::dilate(rendered, REGISTER_RING))
        .into_iter()
        .filter(|&(x, y)| !super::is_set(rendered, x as u32, y as u32))
        .collect();
    let (w, h) = (matcher.width() as i32, matcher.height() as i32);
    // Straight on the pixel bytes: this runs for every pixel at every shift.
    let at = |m: &Mask, x: i32, y: i32| {
        x >= 0 && y >= 0 && x < w && y < h && m.as_raw()[(y * w + x) as usize] >= 128
    };
    let hits = |pixels: &[(i32, i32)], dx: i32, dy: i32| -> i64 {
        pixels
            .iter()
            .filter(|&&(x, y)| at(matcher, x + dx, y + dy))
            .count() as i64
    };
    let r = radius as i32;
    // The outline's window, sampled every `stride` pixels each way, with
    // whether the render shows the object there.
    let window = |stride: usize| -> Vec<(i32, i32, bool)> {
        let Some(s) = silhouettes else {
            return Vec::new();
        };
        let (x0, y0) = ((bbox.x as i32 - r).max(0), (bbox.y as i32 - r).max(0));
        let x1 = (bbox.x as i32 + bbox.width as i32 + r).min(w);
        let y1 = (bbox.y as i32 + bbox.height as i32 + r).min(h);
        (y0..y1)
            .step_by(stride)
            .flat_map(|y| (x0..x1).step_by(stride).map(move |x| (x, y)))
            .map(|(x, y)| (x, y, at(s.rendered, x, y)))
            .collect()
    };
    let outline = |window: &[(i32, i32, bool)], stride: usize, dx: i32, dy: i32| -> i64 {
        let Some(s) = silhouettes else { return 0 };
        window
            .iter()
            .filter(|&&(x, y, object)| at(s.reference, x + dx, y + dy) == object)
            .count() as i64
            * (stride * stride) as i64
    };
    let search = |window: &[(i32, i32, bool)], stride: usize, shifts: Vec<(i32, i32)>| {
        shifts
            .par_iter()
            .map(|&(dx, dy)| {
                let score =
                    hits(&inside, dx, dy) - hits(&ring, dx, dy) + outline(window, stride, dx, dy);
                // Ties go to the smallest shift, then the lowest row and column.
                (score, -(dx * dx + dy * dy), -dy, -dx)
            })
            .max()
            .map_or((0, 0), |(_, _, neg_dy, neg_dx)| (-neg_dx, -neg_dy))
    };
    let square = |cx: i32, cy: i32, half: i32| -> Vec<(i32, i32)> {
        let (lo_y, hi_y) = ((cy - half).max(-r), (cy + half).min(r));
        let (lo_x, hi_x) = ((cx - half).max(-r), (cx + half).min(r));
        (lo_y..=hi_y)
            .flat_map(|dy| (lo_x..=hi_x).map(move |dx| (dx, dy)))
            .collect()
    };
    // Every shift on the outline sampled every other pixel (a quarter of the
    // cost), then the shifts around the best on every pixel: a sampled edge
    // moves the count only every other shift.
    let (cx, cy) = search(&window(OUTLINE_STRIDE), OUTLINE_STRIDE, square(0, 0, r));
    if silhouettes.is_none() {
        return Ok((cx, cy));
    }
    Ok(search(&window(1), 1, square(cx, cy, OUTLINE_STRIDE as i32)))
}

/// `mask` moved by `(dx, dy)` pixels, what leaves the image dropped.
pub fn shifted(mask: &Mask, dx: i32, dy: i32) -> Mask {
    let (w, h) = (mask.width() as i32, mask.height() as i32);
    Mask::from_fn(mask.width(), mask.height(), |x, y| {
        let (sx, sy) = (x as i32 - dx, y as i32 - dy);
        let inside = sx >= 0 && sy >= 0 && sx < w && sy < h;
        image::Luma([if inside && super::is_set(mask, sx as u32, sy as u32) {
            255
        } else {
            0
        }])
    })
}

/// The part as the reference shows it: `rendered` moved by
/// [`register_shift`] and intersected with the smoothed Matcher mask, as
/// [`align`] does; or with the raw Matcher mask when smoothing keeps less
/// than half of that (a median window wider than a thin part removes it);
/// or, when the Matcher mask covers less than half of the moved part (its
/// holes emptied a small one), the moved `rendered` alone. Returns the mask
/// and the shift.
pub fn reference_mask(
    rendered: &Mask,
    matcher: &Mask,
    silhouettes: Option<Silhouettes<'_>>,
    params: &AlignParams,
    radius: u32,
) -> Result<(Mask, (i32, i32)), ImagingError> {
    let (dx, dy) = register_shift(rendered, matcher, silhouettes, radius)?;
    let moved = shifted(rendered, dx, dy);
    let smoothed = align(&moved, matcher, params)?;
    let raw = and(&moved, matcher)?;
    let (nm, ns, nr) = (
        super::count_set(&moved),
        super::count_set(&smoothed),
        super::count_set(&raw),
    );
    let mask = if 2 * nr < nm {
        moved
    } else if 2 * ns < nr {
        raw
    } else {
        smoothed
    };
    Ok((mask, (dx, dy)))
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

    /// A thin bar, as a lamp tube or a table leg shows at 512 px.
    fn bar(w: u32, h: u32, x0: u32, y0: u32, bw: u32, bh: u32) -> Mask {
        Mask::from_fn(w, h, |x, y| {
            Luma([
                if (x0..x0 + bw).contains(&x) && (y0..y0 + bh).contains(&y) {
                    255
                } else {
                    0
                },
            ])
        })
    }

    #[test]
    fn registration_finds_a_thin_part_next_to_a_larger_blob() {
        let rendered = bar(96, 96, 40, 30, 3, 20);
        // The reference shows the bar 7 right and 5 down; a Matcher blob that
        // could hold the whole bar lies 12 pixels to its left.
        let blob = testutil::ellipses(96, 96, &[(34.0, 35.0, 8.0, 14.0)]);
        let part = shifted(&rendered, 7, -5);
        let matcher = Mask::from_fn(96, 96, |x, y| {
            Luma([if is_set(&part, x, y) || is_set(&blob, x, y) {
                255
            } else {
                0
            }])
        });
        assert_eq!(
            register_shift(&rendered, &matcher, None, 16).unwrap(),
            (7, -5)
        );
        // The plain AND keeps nothing of the bar; the reference mask keeps it whole.
        assert_eq!(
            count_set(&and(&rendered, &shifted(&rendered, 7, -5)).unwrap()),
            0
        );
        let (mask, shift) =
            reference_mask(&rendered, &matcher, None, &AlignParams::default(), 16).unwrap();
        assert_eq!(shift, (7, -5));
        assert_eq!(
            mask,
            shifted(&rendered, 7, -5),
            "the median removes a 3-pixel bar; the raw AND keeps it"
        );
        // Nothing to register against: no shift, and the rendered mask itself.
        let (alone, none) = reference_mask(
            &rendered,
            &Mask::new(96, 96),
            None,
            &AlignParams::default(),
            16,
        )
        .unwrap();
        assert_eq!((alone, none), (rendered.clone(), (0, 0)));
        assert!(register_shift(&rendered, &Mask::new(5, 5), None, 4).is_err());
    }

    #[test]
    fn the_outline_places_a_part_the_matcher_missed() {
        // A body (id 1) with a small foot (id 2) under its corner; the
        // reference shows the object 5 right and 3 up, on a grey backdrop.
        let id = |x: u32, y: u32| {
            if (20..60).contains(&x) && (20..50).contains(&y) {
                1
            } else if (22..26).contains(&x) && (50..56).contains(&y) {
                2
            } else {
                0
            }
        };
        let (dx, dy) = (5i32, -3i32);
        let reference = image::RgbImage::from_fn(96, 80, |x, y| {
            let (sx, sy) = (x as i32 - dx, y as i32 - dy);
            match (sx >= 0 && sy >= 0).then(|| id(sx as u32, sy as u32)) {
                Some(1) => image::Rgb([120, 60, 40]),
                Some(2) => image::Rgb([30, 30, 30]),
                _ => image::Rgb([200, 198, 205]),
            }
        });
        let object = Mask::from_fn(96, 80, |x, y| Luma([if id(x, y) > 0 { 255 } else { 0 }]));
        let foot = Mask::from_fn(96, 80, |x, y| Luma([if id(x, y) == 2 { 255 } else { 0 }]));
        let seen = foreground(&reference, BACKDROP_TOLERANCE);
        assert_eq!(seen, shifted(&object, dx, dy));
        // The foot's Matcher mask: a blob beside it, the foot itself holed away.
        let matcher = testutil::ellipses(96, 80, &[(40.0, 62.0, 6.0, 6.0)]);
        let outline = Silhouettes {
            rendered: &object,
            reference: &seen,
        };
        assert_ne!(register_shift(&foot, &matcher, None, 12).unwrap(), (dx, dy));
        assert_eq!(
            register_shift(&foot, &matcher, Some(outline), 12).unwrap(),
            (dx, dy)
        );
        let (mask, _) =
            reference_mask(&foot, &matcher, Some(outline), &AlignParams::default(), 12).unwrap();
        assert_eq!(
            mask,
            shifted(&foot, dx, dy),
            "the Matcher covers none of it: the moved foot"
        );
    }

    #[test]
    fn registration_of_a_large_part_keeps_the_smoothed_and() {
        let rendered = clean(128, 128);
        let matcher = noisy(&shifted(&rendered, -4, 3), 3);
        let (mask, shift) =
            reference_mask(&rendered, &matcher, None, &AlignParams::default(), 12).unwrap();
        // The Matcher overshoots by a pixel, so a pixel either way fits as well.
        assert!(
            (shift.0 + 4).abs() <= 1 && (shift.1 - 3).abs() <= 1,
            "{shift:?}"
        );
        let truth = shifted(&rendered, -4, 3);
        assert_eq!(
            and(&mask, &super::super::dilate(&truth, 1)).unwrap(),
            mask,
            "inside the part as the reference shows it"
        );
        let plain = align(&rendered, &matcher, &AlignParams::default()).unwrap();
        let (registered, unregistered) =
            (iou(&mask, &truth).unwrap(), iou(&plain, &truth).unwrap());
        assert!(
            registered > 0.8 && registered > unregistered + 0.1,
            "{registered:.3} against {unregistered:.3}"
        );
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
