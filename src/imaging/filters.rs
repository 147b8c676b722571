//! Binary median filter and square-window morphology, all from one summed-area
//! table of set pixels, so each costs O(1) per pixel whatever the window size.
//!
//! Windows are squares of side `2 * radius + 1`, clipped at the image border:
//! pixels outside the image neither count as set nor as unset. So an object that
//! touches the border is not eroded from it, and the median there is the
//! majority of the in-image pixels of the window.

use super::Mask;
use super::ops::is_set;
use image::Luma;
use rayon::prelude::*;

/// Summed-area table of set pixels: `at(x, y)` counts set pixels in `[0, x) x [0, y)`.
struct SetCounts {
    width: usize,
    height: usize,
    table: Vec<u32>,
}

impl SetCounts {
    fn new(mask: &Mask) -> Self {
        let (width, height) = (mask.width() as usize, mask.height() as usize);
        let stride = width + 1;
        let mut table = vec![0u32; stride * (height + 1)];
        let raw = mask.as_raw();
        for y in 0..height {
            let mut row_sum = 0u32;
            for x in 0..width {
                row_sum += u32::from(raw[y * width + x] >= 128);
                table[(y + 1) * stride + x + 1] = table[y * stride + x + 1] + row_sum;
            }
        }
        Self {
            width,
            height,
            table,
        }
    }

    /// Set pixels and window area of the window of `radius` around `(x, y)`,
    /// clipped to the image.
    fn window(&self, x: usize, y: usize, radius: usize) -> (u32, u32) {
        let x0 = x.saturating_sub(radius);
        let y0 = y.saturating_sub(radius);
        let x1 = (x + radius + 1).min(self.width);
        let y1 = (y + radius + 1).min(self.height);
        let s = self.width + 1;
        let t = &self.table;
        let count = t[y1 * s + x1] + t[y0 * s + x0] - t[y0 * s + x1] - t[y1 * s + x0];
        (count, ((x1 - x0) * (y1 - y0)) as u32)
    }
}

/// Applies `rule(set, area) -> inside` to every pixel's clipped window, rows in parallel.
fn window_filter(mask: &Mask, radius: u32, rule: impl Fn(u32, u32) -> bool + Sync) -> Mask {
    let counts = SetCounts::new(mask);
    let (w, h) = (mask.width(), mask.height());
    let mut out = vec![0u8; w as usize * h as usize];
    if w > 0 {
        out.par_chunks_mut(w as usize)
            .enumerate()
            .for_each(|(y, row)| {
                for (x, px) in row.iter_mut().enumerate() {
                    let (set, area) = counts.window(x, y, radius as usize);
                    *px = if rule(set, area) { 255 } else { 0 };
                }
            });
    }
    Mask::from_raw(w, h, out).unwrap_or_else(|| Mask::new(w, h))
}

/// Median filter of a binary mask with a square window of side `2 * radius + 1`:
/// a pixel is set when more than half of its (clipped) window is set. For a
/// binary image this is exactly the median, and it joins nearby fragments and
/// removes isolated speckle and pinholes.
pub fn median_filter(mask: &Mask, radius: u32) -> Mask {
    if radius == 0 {
        return normalised(mask);
    }
    window_filter(mask, radius, |set, area| 2 * set > area)
}

/// Binary erosion with a square structuring element of side `2 * radius + 1`: a
/// pixel stays set only when its whole (clipped) window is set.
pub fn erode(mask: &Mask, radius: u32) -> Mask {
    if radius == 0 {
        return normalised(mask);
    }
    window_filter(mask, radius, |set, area| set == area)
}

/// Binary dilation with a square structuring element of side `2 * radius + 1`: a
/// pixel is set when any pixel of its (clipped) window is set.
pub fn dilate(mask: &Mask, radius: u32) -> Mask {
    if radius == 0 {
        return normalised(mask);
    }
    window_filter(mask, radius, |set, _| set > 0)
}

/// The mask with every pixel mapped to exactly 0 or 255.
fn normalised(mask: &Mask) -> Mask {
    Mask::from_fn(mask.width(), mask.height(), |x, y| {
        Luma([if is_set(mask, x, y) { 255 } else { 0 }])
    })
}

#[cfg(test)]
mod tests {
    use super::super::testutil;
    use super::*;

    /// Brute force: visit every pixel of the clipped window.
    fn oracle(mask: &Mask, radius: i64, rule: impl Fn(u32, u32) -> bool) -> Mask {
        let (w, h) = (mask.width() as i64, mask.height() as i64);
        Mask::from_fn(mask.width(), mask.height(), |x, y| {
            let (mut set, mut area) = (0, 0);
            for yy in (y as i64 - radius)..=(y as i64 + radius) {
                for xx in (x as i64 - radius)..=(x as i64 + radius) {
                    if (0..w).contains(&xx) && (0..h).contains(&yy) {
                        area += 1;
                        set += u32::from(is_set(mask, xx as u32, yy as u32));
                    }
                }
            }
            Luma([if rule(set, area) { 255 } else { 0 }])
        })
    }

    #[test]
    fn filters_match_brute_force_on_random_masks() {
        for (seed, (w, h)) in [(37u32, 23u32), (1, 40), (16, 1), (64, 48)]
            .iter()
            .enumerate()
        {
            let mask = testutil::random(*w, *h, 0.55, seed as u64);
            for radius in 1..4u32 {
                let r = radius as i64;
                assert_eq!(
                    median_filter(&mask, radius),
                    oracle(&mask, r, |s, a| 2 * s > a)
                );
                assert_eq!(erode(&mask, radius), oracle(&mask, r, |s, a| s == a));
                assert_eq!(dilate(&mask, radius), oracle(&mask, r, |s, _| s > 0));
            }
        }
    }

    #[test]
    fn median_removes_speckle_and_fills_pinholes() {
        let mut mask = testutil::ellipses(40, 40, &[(20.0, 20.0, 12.0, 12.0)]);
        mask.put_pixel(20, 20, Luma([0])); // pinhole inside
        mask.put_pixel(2, 2, Luma([255])); // speckle outside
        let clean = median_filter(&mask, 1);
        assert!(is_set(&clean, 20, 20));
        assert!(!is_set(&clean, 2, 2));
    }

    #[test]
    fn erosion_shrinks_a_square_by_its_radius() {
        let square = Mask::from_fn(20, 20, |x, y| {
            Luma([if (5..15).contains(&x) && (5..15).contains(&y) {
                255
            } else {
                0
            }])
        });
        let eroded = erode(&square, 2);
        let expected = Mask::from_fn(20, 20, |x, y| {
            Luma([if (7..13).contains(&x) && (7..13).contains(&y) {
                255
            } else {
                0
            }])
        });
        assert_eq!(eroded, expected);
        // Dilation is erosion's dual on the complement.
        assert_eq!(dilate(&eroded, 2), square);
    }
}
