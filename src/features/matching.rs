//! Multi-scale weighted deep-feature matching (section 3.4, eq. 1): which
//! library material, at which texture scale, looks most like a part of the
//! reference image.
//!
//! From the bounding box of the part's aligned mask M_ij come the crop C_ij of
//! the reference and the cropped mask M'_ij. For every candidate material, K
//! rectangles are drawn at random on its rendered exemplar at each scale s
//! (128, 256, 512 exemplar pixels along the box's longer side, with the box's
//! aspect ratio), resampled to the crop's size and masked by M'_ij. The loss is
//! the eq. 1 feature distance between the crop and each rectangle, averaged over
//! the K rectangles and summed over the scales, then weighted by
//! alpha^(rank - 1), rank being the place of the material's category in the
//! agent's answer. The argmin is the part's initial material, and its best
//! scale sets the initial texture scale.
//!
//! Two readings of the paper are fixed here: the crop is masked like the
//! rectangles (pixels of other parts in the box would otherwise count against
//! every material alike, but not equally), and a rectangle larger than the
//! exemplar wraps around its edges (library materials are evaluated on the
//! tileable unit square), while one that fits is placed inside it. Crops are resampled so that their
//! longer side is at most [`DEFAULT_WORK_SIZE`] pixels, which bounds the cost.

use super::{FeatureError, FeatureExtractor, normalised_distance};
use crate::imaging::{Mask, Planar, Rect, bounding_box};
use crate::util::{Rng, derive_seed};
use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Weight base for the category rank (section 3.4, eq. 1: alpha = 5/3).
pub const DEFAULT_ALPHA: f64 = 5.0 / 3.0;

/// Rectangle sizes on the exemplar, in exemplar pixels (section 3.4: 128, 256, 512).
pub const DEFAULT_SCALES: [u32; 3] = [128, 256, 512];

/// Rectangles per scale, K (the paper does not give it): four already average
/// out most of the placement noise of stationary textures.
pub const DEFAULT_RECTANGLES: usize = 4;

/// The longest side, in pixels, to which crops are resampled for matching.
pub const DEFAULT_WORK_SIZE: usize = 128;

/// The shortest side given to the feature extractor (it pools three or four times).
const MIN_SIDE: usize = 16;

/// Parameters of the matching.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatchParams {
    /// Weight base per category rank, alpha in eq. 1.
    pub alpha: f64,
    /// Rectangle sizes on the exemplar (exemplar pixels along the box's longer side).
    pub scales: Vec<u32>,
    /// Rectangles per scale, K.
    pub rectangles: usize,
    /// Crops larger than this (longer side, pixels) are shrunk to it.
    pub work_size: usize,
}

impl Default for MatchParams {
    fn default() -> Self {
        Self {
            alpha: DEFAULT_ALPHA,
            scales: DEFAULT_SCALES.to_vec(),
            rectangles: DEFAULT_RECTANGLES,
            work_size: DEFAULT_WORK_SIZE,
        }
    }
}

/// What can go wrong matching a part.
#[derive(Debug, thiserror::Error)]
pub enum MatchError {
    /// The part's aligned mask has no pixels.
    #[error("the part's mask is empty")]
    EmptyMask,
    /// The reference and the mask differ in size.
    #[error("reference is {rw}x{rh} but the mask is {mw}x{mh}")]
    SizeMismatch {
        /// Reference width.
        rw: u32,
        /// Reference height.
        rh: u32,
        /// Mask width.
        mw: u32,
        /// Mask height.
        mh: u32,
    },
    /// No candidate material to compare with.
    #[error("no library material in the categories {0:?}")]
    NoCandidates(Vec<String>),
    /// The parameters cannot work.
    #[error("invalid matching params: {0}")]
    Params(String),
    /// Feature extraction failed.
    #[error(transparent)]
    Features(#[from] FeatureError),
}

/// A library material's rendered exemplar (a tileable RGB image in `[0, 1]`),
/// with its box-filtered half-size pyramid so that large rectangles are read
/// from a level near the working resolution instead of being shrunk each time.
#[derive(Debug, Clone)]
pub struct Exemplar {
    /// Material name.
    pub material: String,
    /// Its category.
    pub category: String,
    /// The rendering and its halvings: `levels[0]` is the full image.
    levels: Vec<Planar>,
}

impl Exemplar {
    /// An exemplar and its pyramid (halved while both sides stay even and at least 32).
    pub fn new(material: impl Into<String>, category: impl Into<String>, image: Planar) -> Self {
        let mut levels = vec![image];
        while let Some(last) = levels.last() {
            let (w, h) = (last.width, last.height);
            if w % 2 != 0 || h % 2 != 0 || w < 64 || h < 64 {
                break;
            }
            match last.resize(w / 2, h / 2) {
                Ok(half) => levels.push(half),
                Err(_) => break,
            }
        }
        Self {
            material: material.into(),
            category: category.into(),
            levels,
        }
    }

    /// The full-resolution rendering.
    pub fn image(&self) -> &Planar {
        &self.levels[0]
    }

    /// The coarsest level that still has at least `factor` of the full
    /// resolution (`factor` <= 1), and its size relative to the full image.
    fn level_for(&self, factor: f64) -> (&Planar, f64) {
        let mut best = (&self.levels[0], 1.0);
        for (i, level) in self.levels.iter().enumerate().skip(1) {
            let scale = 0.5f64.powi(i as i32);
            if scale < factor {
                break;
            }
            best = (level, scale);
        }
        best
    }
}

/// A part prepared for matching: the masked crop, the crop mask and their features.
#[derive(Debug, Clone)]
pub struct Query {
    /// The bounding box of the part in the reference.
    pub bbox: Rect,
    /// M'_ij resampled to the working size, as weights in `[0, 1]`.
    pub mask: Planar,
    /// Features of M'_ij * C_ij.
    pub features: Vec<Planar>,
}

/// One material's score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// Material name.
    pub material: String,
    /// Its category.
    pub category: String,
    /// The category's place in the answer, from 1.
    pub rank: usize,
    /// Eq. 1 before the rank weight: per-scale mean over rectangles, summed over scales.
    pub raw_loss: f64,
    /// Eq. 1: `alpha^(rank - 1) * raw_loss`.
    pub loss: f64,
    /// The mean loss at each scale, in the order of `MatchParams::scales`.
    pub scale_losses: Vec<f64>,
    /// The scale with the lowest mean loss.
    pub best_scale: u32,
}

/// The outcome for one part: candidates sorted by weighted loss, best first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartMatch {
    /// All candidates, best first.
    pub candidates: Vec<Candidate>,
}

impl PartMatch {
    /// The winning candidate.
    pub fn best(&self) -> Option<&Candidate> {
        self.candidates.first()
    }
}

impl MatchParams {
    fn check(&self) -> Result<(), MatchError> {
        if self.scales.is_empty() || self.scales.contains(&0) {
            return Err(MatchError::Params(
                "`scales` must be positive and not empty".into(),
            ));
        }
        if self.rectangles == 0 {
            return Err(MatchError::Params("`rectangles` must be at least 1".into()));
        }
        if self.work_size < MIN_SIDE {
            return Err(MatchError::Params(format!(
                "`work_size` must be at least {MIN_SIDE}"
            )));
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            return Err(MatchError::Params("`alpha` must be positive".into()));
        }
        Ok(())
    }
}

/// The working size of a crop: the box shrunk so that its longer side is at
/// most `work_size`, but grown if needed so that its shorter side is at least
/// the extractor's minimum.
fn work_dims(bbox: Rect, work_size: usize) -> (usize, usize) {
    let (w, h) = (bbox.width as f64, bbox.height as f64);
    let mut f = (work_size as f64 / w.max(h)).min(1.0);
    if w.min(h) * f < MIN_SIDE as f64 {
        f = MIN_SIDE as f64 / w.min(h);
    }
    (
        ((w * f).round() as usize).max(MIN_SIDE),
        ((h * f).round() as usize).max(MIN_SIDE),
    )
}

/// Prepares a part: crop C_ij and mask M'_ij from the mask's bounding box,
/// resampled to the working size, and the features of the masked crop.
pub fn prepare_query(
    reference: &RgbImage,
    mask: &Mask,
    extractor: &dyn FeatureExtractor,
    params: &MatchParams,
) -> Result<Query, MatchError> {
    params.check()?;
    if reference.dimensions() != mask.dimensions() {
        return Err(MatchError::SizeMismatch {
            rw: reference.width(),
            rh: reference.height(),
            mw: mask.width(),
            mh: mask.height(),
        });
    }
    let bbox = bounding_box(mask).ok_or(MatchError::EmptyMask)?;
    let (ww, wh) = work_dims(bbox, params.work_size);
    let crop = Planar::from_rgb(reference)
        .crop(bbox)
        .map_err(|_| MatchError::EmptyMask)?;
    let crop_mask = Planar::from_mask(mask)
        .crop(bbox)
        .map_err(|_| MatchError::EmptyMask)?;
    let resize = |p: Planar| p.resize(ww, wh).map_err(|_| MatchError::EmptyMask);
    let (crop, crop_mask) = (resize(crop)?, resize(crop_mask)?);
    let masked = crop.masked(&crop_mask).map_err(|_| MatchError::EmptyMask)?;
    Ok(Query {
        bbox,
        features: extractor.features(&masked)?,
        mask: crop_mask,
    })
}

/// A `width x height` window of a tileable image starting at `(x0, y0)`,
/// wrapping around the edges.
fn wrapped_window(image: &Planar, x0: usize, y0: usize, width: usize, height: usize) -> Planar {
    Planar::from_fn(image.channels, width, height, |c, x, y| {
        image.data
            [(c * image.height + (y0 + y) % image.height) * image.width + (x0 + x) % image.width]
    })
}

/// Eq. 1 for one material before the rank weight: the per-scale means over K
/// rectangles, and their sum.
pub fn material_loss(
    query: &Query,
    exemplar: &Exemplar,
    extractor: &dyn FeatureExtractor,
    params: &MatchParams,
    seed: u64,
) -> Result<(f64, Vec<f64>), MatchError> {
    params.check()?;
    let full = exemplar.image();
    if full.width == 0 || full.height == 0 || full.channels != 3 {
        return Err(MatchError::Features(FeatureError::Channels {
            expected: 3,
            found: full.channels,
        }));
    }
    let (ww, wh) = (query.mask.width, query.mask.height);
    let long = query.bbox.width.max(query.bbox.height) as f64;
    let mut rng = Rng::new(seed);
    let mut per_scale = Vec::with_capacity(params.scales.len());
    for &s in &params.scales {
        // The box's longer side spans `s` exemplar pixels.
        let rw = ((f64::from(query.bbox.width) / long * f64::from(s)).round() as usize).max(1);
        let rh = ((f64::from(query.bbox.height) / long * f64::from(s)).round() as usize).max(1);
        let (level, f) = exemplar.level_for(ww.max(wh) as f64 / rw.max(rh) as f64);
        let (lw, lh) = (
            ((rw as f64 * f).round() as usize).max(1),
            ((rh as f64 * f).round() as usize).max(1),
        );
        let mut sum = 0.0;
        for _ in 0..params.rectangles {
            // Inside the exemplar when the rectangle fits (the lit render is
            // not stationary: its highlight and falloff would seam when wrapped);
            // wrapped over the tileable texture when it does not.
            let place = |len: usize, size: usize, rng: &mut Rng| {
                if len <= size {
                    rng.below((size - len + 1) as u64)
                } else {
                    rng.below(size as u64)
                }
            };
            let x0 = place(rw, full.width, &mut rng) as f64;
            let y0 = place(rh, full.height, &mut rng) as f64;
            let (lx, ly) = ((x0 * f) as usize, (y0 * f) as usize);
            let rect = wrapped_window(level, lx, ly, lw, lh)
                .resize(ww, wh)
                .map_err(|_| MatchError::EmptyMask)?
                .masked(&query.mask)
                .map_err(|_| MatchError::EmptyMask)?;
            sum += normalised_distance(&query.features, &extractor.features(&rect)?)?;
        }
        per_scale.push(sum / params.rectangles as f64);
    }
    Ok((per_scale.iter().sum(), per_scale))
}

/// Matches a part against the exemplars of the ranked categories (most likely
/// first); materials of other categories are not considered. `seed` fixes the
/// rectangles (each material draws its own from it).
pub fn match_part(
    query: &Query,
    exemplars: &[Exemplar],
    ranked_categories: &[String],
    extractor: &dyn FeatureExtractor,
    params: &MatchParams,
    seed: u64,
) -> Result<PartMatch, MatchError> {
    let pool: Vec<(&Exemplar, usize)> = exemplars
        .iter()
        .filter_map(|e| {
            ranked_categories
                .iter()
                .position(|c| *c == e.category)
                .map(|i| (e, i + 1))
        })
        .collect();
    if pool.is_empty() {
        return Err(MatchError::NoCandidates(ranked_categories.to_vec()));
    }
    let mut candidates = pool
        .par_iter()
        .map(|&(e, rank)| {
            let s = derive_seed(&[&seed.to_le_bytes(), e.material.as_bytes()]);
            let (raw_loss, scale_losses) = material_loss(query, e, extractor, params, s)?;
            let best = scale_losses
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(b.1))
                .map_or(0, |(i, _)| i);
            Ok(Candidate {
                material: e.material.clone(),
                category: e.category.clone(),
                rank,
                raw_loss,
                loss: params.alpha.powi(rank as i32 - 1) * raw_loss,
                best_scale: params.scales[best],
                scale_losses,
            })
        })
        .collect::<Result<Vec<_>, MatchError>>()?;
    candidates.sort_by(|a, b| {
        a.loss
            .total_cmp(&b.loss)
            .then_with(|| a.material.cmp(&b.material))
    });
    Ok(PartMatch { candidates })
}

#[cfg(test)]
mod tests {
    use super::super::Builtin;
    use super::*;

    /// Tileable test textures with a period that divides 256.
    fn stripes(period: f32, angle: f32, tint: [f32; 3]) -> Planar {
        let (c, s) = (angle.cos(), angle.sin());
        Planar::from_fn(3, 256, 256, |ch, x, y| {
            let t = (x as f32 * c + y as f32 * s) * std::f32::consts::TAU / period;
            tint[ch] * (0.5 + 0.4 * t.sin())
        })
    }

    fn checker(cell: usize, tint: [f32; 3]) -> Planar {
        Planar::from_fn(3, 256, 256, |ch, x, y| {
            tint[ch]
                * if (x / cell + y / cell).is_multiple_of(2) {
                    0.9
                } else {
                    0.2
                }
        })
    }

    fn library() -> Vec<Exemplar> {
        let e = |m: &str, c: &str, image| Exemplar::new(m, c, image);
        vec![
            e("fine_stripes", "fabric", stripes(8.0, 0.0, [0.8, 0.3, 0.3])),
            e("coarse_checker", "tiles", checker(32, [0.9, 0.9, 0.8])),
            e("fine_checker", "tiles", checker(8, [0.3, 0.3, 0.9])),
            e("diagonal", "wood", stripes(16.0, 0.785, [0.6, 0.4, 0.2])),
        ]
    }

    /// A reference: `texture` seen at `scale` (exemplar pixels per box side)
    /// inside an elliptical part of a 200x160 image, grey around it.
    fn reference(texture: &Planar, scale: f32) -> (RgbImage, Mask) {
        let (w, h) = (200u32, 160u32);
        let inside = |x: u32, y: u32| {
            let (u, v) = ((x as f32 - 100.0) / 80.0, (y as f32 - 80.0) / 60.0);
            u * u + v * v <= 1.0
        };
        let mask = Mask::from_fn(w, h, |x, y| {
            image::Luma([if inside(x, y) { 255 } else { 0 }])
        });
        let f = scale / 161.0; // the box is 161 pixels wide
        let img = Planar::from_fn(3, w as usize, h as usize, |c, x, y| {
            if inside(x as u32, y as u32) {
                let (tx, ty) = ((x as f32 * f) as usize % 256, (y as f32 * f) as usize % 256);
                texture.data[(c * 256 + ty) * 256 + tx]
            } else {
                0.5
            }
        });
        (img.to_rgb(), mask)
    }

    fn categories(names: &[&str]) -> Vec<String> {
        names.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn finds_the_material_and_its_scale() {
        let builtin = Builtin::new();
        let lib = library();
        let params = MatchParams {
            rectangles: 2,
            ..MatchParams::default()
        };
        let all = categories(&["fabric", "tiles", "wood"]);
        for (i, truth) in lib.iter().enumerate() {
            let (img, mask) = reference(truth.image(), 256.0);
            let query = prepare_query(&img, &mask, &builtin, &params).unwrap();
            let result = match_part(
                &query,
                &lib,
                &all,
                &builtin,
                &MatchParams {
                    alpha: 1.0,
                    ..params.clone()
                },
                7,
            )
            .unwrap();
            let best = result.best().unwrap();
            assert_eq!(
                best.material, truth.material,
                "case {i}: {:#?}",
                result.candidates
            );
            // Pixel-wise feature distances favour the finer of two scales when the
            // texture period exceeds the features' pooling (the checkers), so the
            // scale is only checked for the stripes, whose period is small.
            if truth.material.contains("stripes") || truth.material == "diagonal" {
                assert_eq!(best.best_scale, 256, "case {i}: {:?}", best.scale_losses);
            }
        }
    }

    #[test]
    fn rank_weights_follow_alpha_and_other_categories_are_ignored() {
        let builtin = Builtin::new();
        let lib = library();
        let params = MatchParams {
            rectangles: 1,
            scales: vec![256],
            ..MatchParams::default()
        };
        let (img, mask) = reference(lib[0].image(), 256.0);
        let query = prepare_query(&img, &mask, &builtin, &params).unwrap();
        let result = match_part(
            &query,
            &lib,
            &categories(&["tiles", "fabric"]),
            &builtin,
            &params,
            3,
        )
        .unwrap();
        assert_eq!(result.candidates.len(), 3);
        for c in &result.candidates {
            let weight = if c.category == "tiles" {
                1.0
            } else {
                DEFAULT_ALPHA
            };
            assert_eq!(c.rank, if c.category == "tiles" { 1 } else { 2 });
            assert!((c.loss - weight * c.raw_loss).abs() <= 1e-9 * c.loss.abs());
        }
        assert!(result.candidates.windows(2).all(|w| w[0].loss <= w[1].loss));
        assert!(matches!(
            match_part(&query, &lib, &categories(&["metal"]), &builtin, &params, 3),
            Err(MatchError::NoCandidates(_))
        ));
        let empty = Mask::new(200, 160);
        assert!(matches!(
            prepare_query(&img, &empty, &builtin, &params),
            Err(MatchError::EmptyMask)
        ));
    }

    #[test]
    fn pyramid_levels_keep_enough_resolution() {
        let e = Exemplar::new("m", "c", checker(8, [1.0, 0.5, 0.2]));
        let sizes: Vec<usize> = e.levels.iter().map(|l| l.width).collect();
        assert_eq!(sizes, [256, 128, 64, 32]);
        // Halving a tileable checker of 8-pixel cells keeps its mean.
        let mean =
            |p: &Planar| p.data.iter().map(|&v| f64::from(v)).sum::<f64>() / p.data.len() as f64;
        assert!((mean(&e.levels[0]) - mean(&e.levels[3])).abs() < 1e-4);
        for (factor, want) in [
            (1.0, 1.0),
            (0.6, 1.0),
            (0.5, 0.5),
            (0.3, 0.5),
            (0.25, 0.25),
            (0.01, 0.125),
        ] {
            assert_eq!(e.level_for(factor).1, want, "factor {factor}");
        }
    }

    #[test]
    fn work_size_bounds_crops_and_keeps_aspect() {
        let r = |w, h| Rect {
            x: 0,
            y: 0,
            width: w,
            height: h,
        };
        assert_eq!(work_dims(r(400, 200), 128), (128, 64));
        assert_eq!(work_dims(r(60, 30), 128), (60, 30));
        assert_eq!(work_dims(r(100, 4), 128), (400, 16));
    }
}
