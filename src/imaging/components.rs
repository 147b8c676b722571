//! Connected components of binary masks, with 8-connectivity: two set pixels
//! belong to one region when they touch by an edge or a corner. Matcher masks
//! are often joined only diagonally along thin parts (chair legs, frames), and
//! 4-connectivity would split those into many tiny regions.

use super::Mask;
use super::ops::{Rect, is_set};

/// One connected region of set pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    /// Number of pixels in the region.
    pub pixels: u32,
    /// Tightest rectangle around the region.
    pub bbox: Rect,
}

/// The labelling of a mask into regions.
#[derive(Debug, Clone)]
pub struct Components {
    width: u32,
    /// Per pixel, row-major: 0 for unset pixels, else the region index + 1.
    labels: Vec<u32>,
    /// The regions, in the order their first pixel appears in row-major scan.
    pub regions: Vec<Region>,
}

impl Components {
    /// The region index of pixel `(x, y)`, or `None` when it is unset.
    pub fn label(&self, x: u32, y: u32) -> Option<usize> {
        let l = self.labels[y as usize * self.width as usize + x as usize];
        (l > 0).then(|| l as usize - 1)
    }

    /// Pixel count of the smallest region, or `None` when there is none.
    pub fn smallest(&self) -> Option<u32> {
        self.regions.iter().map(|r| r.pixels).min()
    }
}

/// Labels the 8-connected regions of set pixels.
pub fn connected_components(mask: &Mask) -> Components {
    let (w, h) = (mask.width(), mask.height());
    let mut labels = vec![0u32; w as usize * h as usize];
    let mut regions = Vec::new();
    let mut stack = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let i = y as usize * w as usize + x as usize;
            if labels[i] != 0 || !is_set(mask, x, y) {
                continue;
            }
            let label = regions.len() as u32 + 1;
            labels[i] = label;
            stack.push((x, y));
            let mut region = Region {
                pixels: 0,
                bbox: Rect {
                    x,
                    y,
                    width: 1,
                    height: 1,
                },
            };
            let (mut x0, mut y0, mut x1, mut y1) = (x, y, x, y);
            while let Some((px, py)) = stack.pop() {
                region.pixels += 1;
                x0 = x0.min(px);
                x1 = x1.max(px);
                y0 = y0.min(py);
                y1 = y1.max(py);
                for ny in py.saturating_sub(1)..=(py + 1).min(h - 1) {
                    for nx in px.saturating_sub(1)..=(px + 1).min(w - 1) {
                        let j = ny as usize * w as usize + nx as usize;
                        if labels[j] == 0 && is_set(mask, nx, ny) {
                            labels[j] = label;
                            stack.push((nx, ny));
                        }
                    }
                }
            }
            region.bbox = Rect {
                x: x0,
                y: y0,
                width: x1 - x0 + 1,
                height: y1 - y0 + 1,
            };
            regions.push(region);
        }
    }
    Components {
        width: w,
        labels,
        regions,
    }
}

/// The mask without its regions of fewer than `min_pixels` pixels.
pub fn remove_small_regions(mask: &Mask, min_pixels: u32) -> Mask {
    let components = connected_components(mask);
    Mask::from_fn(mask.width(), mask.height(), |x, y| {
        let keep = components
            .label(x, y)
            .is_some_and(|r| components.regions[r].pixels >= min_pixels);
        image::Luma([if keep { 255 } else { 0 }])
    })
}

#[cfg(test)]
mod tests {
    use super::super::testutil;
    use super::*;

    /// Brute force: repeatedly merge labels of 8-adjacent set pixels until stable.
    fn oracle_sizes(mask: &Mask) -> Vec<u32> {
        let (w, h) = (mask.width() as i64, mask.height() as i64);
        let mut label: Vec<i64> = (0..w * h).collect();
        loop {
            let mut changed = false;
            for y in 0..h {
                for x in 0..w {
                    if !is_set(mask, x as u32, y as u32) {
                        continue;
                    }
                    for (dx, dy) in [
                        (-1, -1),
                        (0, -1),
                        (1, -1),
                        (-1, 0),
                        (1, 0),
                        (-1, 1),
                        (0, 1),
                        (1, 1),
                    ] {
                        let (nx, ny) = (x + dx, y + dy);
                        if (0..w).contains(&nx)
                            && (0..h).contains(&ny)
                            && is_set(mask, nx as u32, ny as u32)
                        {
                            let m = label[(y * w + x) as usize].min(label[(ny * w + nx) as usize]);
                            if label[(y * w + x) as usize] != m {
                                label[(y * w + x) as usize] = m;
                                changed = true;
                            }
                        }
                    }
                }
            }
            if !changed {
                break;
            }
        }
        let mut sizes = std::collections::BTreeMap::new();
        for y in 0..h {
            for x in 0..w {
                if is_set(mask, x as u32, y as u32) {
                    *sizes.entry(label[(y * w + x) as usize]).or_insert(0u32) += 1;
                }
            }
        }
        let mut v: Vec<u32> = sizes.into_values().collect();
        v.sort_unstable();
        v
    }

    #[test]
    fn region_sizes_match_brute_force() {
        for seed in 0..6 {
            let mask = testutil::random(31, 17, 0.4, seed);
            let mut sizes: Vec<u32> = connected_components(&mask)
                .regions
                .iter()
                .map(|r| r.pixels)
                .collect();
            sizes.sort_unstable();
            assert_eq!(sizes, oracle_sizes(&mask));
        }
    }

    #[test]
    fn diagonal_neighbours_are_connected_and_boxes_are_tight() {
        let mut mask = Mask::new(6, 5);
        for (x, y) in [(0, 0), (1, 1), (2, 2), (5, 4)] {
            mask.put_pixel(x, y, image::Luma([255]));
        }
        let c = connected_components(&mask);
        assert_eq!(c.regions.len(), 2);
        assert_eq!(c.regions[0].pixels, 3);
        assert_eq!(
            c.regions[0].bbox,
            Rect {
                x: 0,
                y: 0,
                width: 3,
                height: 3
            }
        );
        assert_eq!(
            c.regions[1].bbox,
            Rect {
                x: 5,
                y: 4,
                width: 1,
                height: 1
            }
        );
        assert_eq!(c.label(1, 1), Some(0));
        assert_eq!(c.label(1, 0), None);
        assert_eq!(c.smallest(), Some(1));
    }

    #[test]
    fn small_regions_are_dropped_and_large_kept() {
        let mask = testutil::ellipses(60, 30, &[(15.0, 15.0, 10.0, 10.0), (45.0, 15.0, 2.0, 2.0)]);
        let sizes: Vec<u32> = connected_components(&mask)
            .regions
            .iter()
            .map(|r| r.pixels)
            .collect();
        let kept = remove_small_regions(&mask, 50);
        let c = connected_components(&kept);
        assert_eq!(c.regions.len(), 1);
        assert_eq!(c.regions[0].pixels, *sizes.iter().max().unwrap());
    }
}
