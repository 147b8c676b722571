//! The offline `mock` material agent, for tests, the demo and benchmarks.
//!
//! A real agent (a multimodal LLM, section 3.3) looks at the masked reference
//! and ranks the library's material categories. The mock does it without a
//! model: `oracle` puts the ground-truth category first (a perfect agent, to
//! measure the later stages on their own), `heuristic` ranks categories by the
//! distance between simple statistics of the masked pixels (colour, contrast,
//! edge density, orientation, highlights) and a hand-written prototype per
//! category. The heuristic is deliberately crude; it is a stand-in whose
//! answers depend on the image, not a classifier to be proud of.

use image::{GrayImage, RgbImage};
use serde::{Deserialize, Serialize};

/// Statistics of the pixels of one part in a reference image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImageStats {
    /// Hue of the mean colour, in degrees.
    pub hue: f64,
    /// Mean HSV saturation, 0..1.
    pub saturation: f64,
    /// Mean HSV value, 0..1.
    pub value: f64,
    /// Standard deviation of luma, 0..1.
    pub contrast: f64,
    /// Mean luma gradient magnitude per pixel, 0..1.
    pub edges: f64,
    /// Coherence of gradient orientations (0 isotropic, 1 all parallel).
    pub anisotropy: f64,
    /// Fraction of bright, unsaturated outliers (specular highlights).
    pub highlights: f64,
}

impl ImageStats {
    /// Statistics of the pixels of `image` where `mask` is above 127; `None`
    /// when the mask selects fewer than 16 pixels.
    pub fn of(image: &RgbImage, mask: &GrayImage) -> Option<Self> {
        let (w, h) = image.dimensions();
        let inside = |x: u32, y: u32| x < w && y < h && mask.get_pixel(x, y).0[0] > 127;
        let luma = |x: u32, y: u32| {
            let p = image.get_pixel(x, y).0;
            (0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2])) / 255.0
        };
        let mut n = 0.0;
        let (mut sum_rgb, mut sum_s, mut sum_v, mut sum_l, mut sum_l2) =
            ([0.0; 3], 0.0, 0.0, 0.0, 0.0);
        for (x, y, p) in image.enumerate_pixels() {
            if !inside(x, y) {
                continue;
            }
            let rgb = p.0.map(|c| f64::from(c) / 255.0);
            let (_, s, v) = hsv(rgb);
            let l = luma(x, y);
            n += 1.0;
            (0..3).for_each(|k| sum_rgb[k] += rgb[k]);
            sum_s += s;
            sum_v += v;
            sum_l += l;
            sum_l2 += l * l;
        }
        if n < 16.0 {
            return None;
        }
        let mean_l = sum_l / n;
        let contrast = (sum_l2 / n - mean_l * mean_l).max(0.0).sqrt();
        let (mut edges, mut samples) = (0.0, 0.0);
        let (mut jxx, mut jxy, mut jyy) = (0.0, 0.0, 0.0);
        let mut highlights = 0.0;
        for y in 0..h {
            for x in 0..w {
                if !inside(x, y) {
                    continue;
                }
                let p = image.get_pixel(x, y).0.map(|c| f64::from(c) / 255.0);
                if luma(x, y) > mean_l + 2.0 * contrast.max(0.02) && hsv(p).1 < 0.25 {
                    highlights += 1.0;
                }
                if x == 0
                    || y == 0
                    || !inside(x - 1, y)
                    || !inside(x + 1, y)
                    || !inside(x, y - 1)
                    || !inside(x, y + 1)
                {
                    continue;
                }
                let gx = (luma(x + 1, y) - luma(x - 1, y)) / 2.0;
                let gy = (luma(x, y + 1) - luma(x, y - 1)) / 2.0;
                edges += gx.hypot(gy);
                jxx += gx * gx;
                jxy += gx * gy;
                jyy += gy * gy;
                samples += 1.0;
            }
        }
        // Coherence of the summed structure tensor: (l1 - l2) / (l1 + l2).
        let trace = jxx + jyy;
        let anisotropy = if trace > 1e-12 {
            ((jxx - jyy).powi(2) + 4.0 * jxy * jxy).sqrt() / trace
        } else {
            0.0
        };
        let mean_rgb = sum_rgb.map(|c| c / n);
        Some(Self {
            hue: hsv(mean_rgb).0,
            saturation: sum_s / n,
            value: sum_v / n,
            contrast,
            edges: if samples > 0.0 { edges / samples } else { 0.0 },
            anisotropy,
            highlights: highlights / n,
        })
    }
}

/// HSV of an RGB triple in 0..1: hue in degrees, saturation and value in 0..1.
fn hsv([r, g, b]: [f64; 3]) -> (f64, f64, f64) {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let delta = max - min;
    let hue = if delta <= 1e-12 {
        0.0
    } else if max == r {
        60.0 * ((g - b) / delta).rem_euclid(6.0)
    } else if max == g {
        60.0 * ((b - r) / delta + 2.0)
    } else {
        60.0 * ((r - g) / delta + 4.0)
    };
    let saturation = if max <= 1e-12 { 0.0 } else { delta / max };
    (hue, saturation, max)
}

/// A category's typical statistics: (category, hue, saturation, value,
/// contrast, edges, anisotropy, highlights).
type Prototype = (&'static str, f64, f64, f64, f64, f64, f64, f64);

/// One prototype per default library category, hand-written from what each
/// material looks like in photographs.
#[rustfmt::skip]
const PROTOTYPES: [Prototype; 19] = [
    ("asphalt",     0.0, 0.05, 0.25, 0.08, 0.06, 0.1, 0.00),
    ("bricks",     15.0, 0.50, 0.45, 0.12, 0.05, 0.3, 0.00),
    ("ceramic",    40.0, 0.15, 0.80, 0.05, 0.01, 0.1, 0.04),
    ("concrete",    0.0, 0.05, 0.60, 0.06, 0.03, 0.1, 0.00),
    ("fabric",    220.0, 0.35, 0.50, 0.07, 0.05, 0.4, 0.00),
    ("ground",     30.0, 0.35, 0.35, 0.10, 0.07, 0.1, 0.00),
    ("leather",    25.0, 0.45, 0.30, 0.05, 0.02, 0.1, 0.02),
    ("marble",      0.0, 0.05, 0.85, 0.06, 0.02, 0.2, 0.02),
    ("metal",       0.0, 0.05, 0.60, 0.15, 0.02, 0.4, 0.05),
    ("organic",   100.0, 0.40, 0.40, 0.10, 0.07, 0.2, 0.00),
    ("paper",       0.0, 0.04, 0.90, 0.02, 0.01, 0.1, 0.00),
    ("parquet",    30.0, 0.50, 0.50, 0.10, 0.04, 0.7, 0.01),
    ("paving",     35.0, 0.10, 0.55, 0.09, 0.04, 0.3, 0.00),
    ("plaster",    40.0, 0.07, 0.80, 0.03, 0.02, 0.1, 0.00),
    ("plastic",   200.0, 0.60, 0.60, 0.05, 0.01, 0.1, 0.03),
    ("stone",      35.0, 0.10, 0.50, 0.12, 0.05, 0.2, 0.00),
    ("terracotta", 18.0, 0.55, 0.55, 0.06, 0.02, 0.1, 0.00),
    ("tiles",      40.0, 0.20, 0.70, 0.10, 0.03, 0.4, 0.02),
    ("wood",       30.0, 0.55, 0.45, 0.09, 0.03, 0.8, 0.01),
];

/// The squared, weighted distance between statistics and a prototype. Hue
/// counts in proportion to saturation: the hue of a grey means nothing.
fn distance(stats: &ImageStats, p: &Prototype) -> f64 {
    let hue_gap = {
        let d = (stats.hue - p.1).rem_euclid(360.0);
        d.min(360.0 - d) / 180.0
    };
    let chroma = stats.saturation.min(p.2).min(0.5) * 2.0;
    let terms = [
        (hue_gap * chroma, 1.5),
        (stats.saturation - p.2, 2.0),
        (stats.value - p.3, 1.5),
        ((stats.contrast - p.4) * 4.0, 1.0),
        ((stats.edges - p.5) * 8.0, 1.0),
        (stats.anisotropy - p.6, 1.0),
        ((stats.highlights - p.7) * 10.0, 0.5),
    ];
    terms.iter().map(|(d, w)| w * d * d).sum()
}

/// `categories` ranked by how well `stats` fit their prototypes. Categories
/// without a prototype (a custom library's) keep their given order after the
/// known ones; without statistics the order is the given one.
pub fn rank_heuristic(stats: Option<&ImageStats>, categories: &[String]) -> Vec<String> {
    let Some(stats) = stats else {
        return categories.to_vec();
    };
    let mut scored: Vec<(usize, Option<f64>, &String)> = categories
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let prototype = PROTOTYPES.iter().find(|p| p.0 == c.as_str());
            (i, prototype.map(|p| distance(stats, p)), c)
        })
        .collect();
    scored.sort_by(|a, b| match (a.1, b.1) {
        (Some(x), Some(y)) => x.total_cmp(&y).then(a.0.cmp(&b.0)),
        (Some(_), None) => std::cmp::Ordering::Less,
        (None, Some(_)) => std::cmp::Ordering::Greater,
        (None, None) => a.0.cmp(&b.0),
    });
    scored.into_iter().map(|(_, _, c)| c.clone()).collect()
}

/// The oracle's ranking: the ground-truth category first, then the others in
/// the heuristic's order.
pub fn rank_oracle(truth: &str, heuristic: &[String]) -> Vec<String> {
    std::iter::once(truth.to_string())
        .chain(heuristic.iter().filter(|c| c.as_str() != truth).cloned())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;
    use image::{Luma, Rgb};

    fn categories() -> Vec<String> {
        PROTOTYPES.iter().map(|p| p.0.to_string()).collect()
    }

    fn full_mask(w: u32, h: u32) -> GrayImage {
        GrayImage::from_pixel(w, h, Luma([255]))
    }

    /// Brown planks: warm, saturated, with grain along one axis.
    fn wood(seed: u64) -> RgbImage {
        let mut rng = Rng::new(seed);
        let rows: Vec<f64> = (0..96).map(|_| rng.range_f32(-1.0, 1.0) as f64).collect();
        RgbImage::from_fn(96, 96, |_, y| {
            let grain = 0.5 + 0.5 * (y as f64 * 0.9).sin() * 0.6 + 0.15 * rows[y as usize];
            let v = 0.35 + 0.2 * grain;
            Rgb([
                (v * 255.0) as u8,
                (v * 0.62 * 255.0) as u8,
                (v * 0.35 * 255.0) as u8,
            ])
        })
    }

    #[test]
    fn stats_of_a_flat_colour() {
        let img = RgbImage::from_pixel(20, 20, Rgb([255, 0, 0]));
        let s = ImageStats::of(&img, &full_mask(20, 20)).unwrap();
        assert_eq!((s.hue, s.saturation, s.value), (0.0, 1.0, 1.0));
        assert!(s.contrast < 1e-9 && s.edges < 1e-9 && s.anisotropy == 0.0 && s.highlights == 0.0);
        assert!(ImageStats::of(&img, &GrayImage::new(20, 20)).is_none());
    }

    #[test]
    fn stripes_are_anisotropic_and_noise_is_not() {
        let stripes = RgbImage::from_fn(64, 64, |x, _| {
            if (x / 3) % 2 == 0 {
                Rgb([200; 3])
            } else {
                Rgb([50; 3])
            }
        });
        let s = ImageStats::of(&stripes, &full_mask(64, 64)).unwrap();
        assert!(s.anisotropy > 0.99, "{s:?}");
        let mut rng = Rng::new(1);
        let noise = RgbImage::from_fn(64, 64, |_, _| Rgb([rng.below(256) as u8; 3]));
        let n = ImageStats::of(&noise, &full_mask(64, 64)).unwrap();
        assert!(n.anisotropy < 0.1, "{n:?}");
        assert!(n.edges > s.edges * 0.5);
    }

    #[test]
    fn rankings_are_permutations_and_depend_on_the_image() {
        let cats = categories();
        let wood_rank =
            rank_heuristic(ImageStats::of(&wood(3), &full_mask(96, 96)).as_ref(), &cats);
        let mut sorted = wood_rank.clone();
        sorted.sort();
        let mut expected = cats.clone();
        expected.sort();
        assert_eq!(sorted, expected);
        assert!(
            ["wood", "parquet"].contains(&wood_rank[0].as_str()),
            "{wood_rank:?}"
        );

        let paper = RgbImage::from_pixel(40, 40, Rgb([235, 233, 228]));
        let paper_rank = rank_heuristic(ImageStats::of(&paper, &full_mask(40, 40)).as_ref(), &cats);
        assert!(
            ["paper", "plaster", "marble", "ceramic"].contains(&paper_rank[0].as_str()),
            "{paper_rank:?}"
        );
        assert_ne!(wood_rank[0], paper_rank[0]);
    }

    #[test]
    fn unknown_categories_follow_in_their_order_and_oracle_leads_with_truth() {
        let cats: Vec<String> = ["velvet", "wood", "glass", "metal"]
            .map(String::from)
            .to_vec();
        let rank = rank_heuristic(ImageStats::of(&wood(1), &full_mask(96, 96)).as_ref(), &cats);
        assert_eq!(rank, ["wood", "metal", "velvet", "glass"]);
        assert_eq!(rank_heuristic(None, &cats), cats);
        assert_eq!(
            rank_oracle("metal", &rank),
            ["metal", "wood", "velvet", "glass"]
        );
    }
}
