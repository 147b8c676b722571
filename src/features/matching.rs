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
//! the K rectangles, taken at the material's best scale (eq. 1 as printed sums
//! over the scales, which favours plain materials: see [`ScalePooling`]), then
//! weighted by alpha^(rank - 1), rank being the place of the material's
//! category in the agent's answer. The argmin is the part's initial material,
//! and its best scale sets the initial texture scale.
//!
//! To the pixel-by-pixel distance of eq. 1 is added, by default, a distance
//! of the two maps' statistics, each feature channel's mean and standard
//! deviation over the part ([`MatchParams::moments_weight`]): a rectangle
//! drawn at random shows the true material's pattern at another phase than
//! the part, which the pixel term charges it for and a plain material escapes.
//!
//! A small region trusts the agent more ([`MatchParams::rank_pixels`]): below
//! [`DEFAULT_RANK_PIXELS`] reference pixels, the exponent of alpha^(rank - 1)
//! grows as that count over the region's, since a region of a few dozen
//! pixels shows its mean colour and little texture, and its features see
//! mostly its neighbours.
//!
//! A part in several pieces (four feet, the caps of a lamp's tubes) is
//! compared on its largest piece, in that piece's box
//! ([`MatchParams::largest_region`]): the box of all the pieces spans the
//! object, and each piece would shrink to a few working pixels in it. The
//! scales keep their meaning, exemplar pixels along the whole part's box
//! ([`Query::span`]), so a small piece is compared with a small rectangle
//! brought to the piece's own resolution.
//!
//! An exemplar may show several tiles of its material ([`Exemplar::with_tiles`];
//! `library.exemplars` renders four): parts show one to four tiles across, and
//! on a one-tile exemplar even the largest rectangle shows at most one, so no
//! rectangle would have the texture frequency of most parts. Scales stay in
//! rendered pixels; the reported best scale counts tiles (see
//! [`Candidate::best_scale`]).
//!
//! Two readings of the paper are fixed here: the crop is masked like the
//! rectangles (pixels of other parts in the box would otherwise count against
//! every material alike, but not equally), and a rectangle larger than the
//! exemplar wraps around its edges (library materials are evaluated on the
//! tileable unit square), while one that fits is placed inside it. Crops are resampled so that their
//! longer side is at most [`DEFAULT_WORK_SIZE`] pixels, which bounds the cost.
//!
//! Two more choices the paper leaves open. Features are pooled over the
//! part's pixels only ([`FeatureExtractor::masked_features`]): the built-in
//! extractor's wide blurs would otherwise average the black around a thin
//! part (a chair leg, a frame) into every feature, the same black for every
//! material, and wash their differences out. And "normalized feature map" is
//! read by default as [`Normalisation::Layer`], each layer's squared
//! differences relative to the part's own energy on it, rather than as unit
//! feature vectors per pixel ([`Normalisation::Pixel`], which drops how
//! strongly the filters respond, i.e. contrast); on synthetic references of
//! the Sweet Home 3D models the two differ by a few parts in a hundred.

use super::net::normalised_blur;
use super::{FeatureError, FeatureExtractor};
use crate::geometry::render::{srgb_decode, srgb_encode};
use crate::imaging::{Mask, Planar, Rect, bounding_box, connected_components, count_set};
use crate::render::exemplar::ExemplarLight;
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

/// How far, as a linear factor either way, a rectangle's exposure may be moved
/// to the crop's (see [`MatchParams::exposure_range`]): one photographic stop.
/// A generated reference is exposed however its lighting came out, and a
/// part may lie in the shade or in a lamp's light, while the exemplars are
/// all lit alike, so some compensation is needed. But brightness is
/// much of what tells near-duplicates apart (white paper from kraft paper,
/// road from worn asphalt), and two stops, which cover a white albedo against
/// a mid grey one, measured worse on the synthetic Sweet Home 3D references
/// (top-1 39% / top-3 78% against 43% / 80% for one stop, 87 parts).
pub const DEFAULT_EXPOSURE_RANGE: f64 = 2.0;

/// Radius, in working pixels, of the window feature maps are averaged over
/// before they are compared ([`MatchParams::feature_window`]); 0 compares the
/// extractor's maps as they are. Eq. 1 compares a crop with a rectangle placed
/// at random, pixel by pixel, so a texture with structure wider than the
/// features' windows differs from itself at another phase by its own spatial
/// variance, and a plainer material of the same colour can beat it; averaging
/// the maps keeps their local statistics and drops the phase. The window
/// covers the same stretch of the crop on every layer (a layer at half
/// resolution gets half the radius). Off by default, for extractors that pool
/// themselves ([`crate::features::Builtin`]'s 17-pixel energy windows);
/// `materials.match` pairs [`UNPOOLED_FEATURE_WINDOW`] with
/// [`crate::features::Builtin::unpooled`].
pub const DEFAULT_FEATURE_WINDOW: usize = 0;

/// The window `materials.match` uses with the unpooled built-in filters.
/// Measured on the synthetic Sweet Home 3D references (87 parts per three
/// seeds, oracle agent): against the pooled built-in bank, radius 8 gave
/// top-1 / top-3 52.9% / 86.2% for 51.7% / 83.9% on seeds 0-2 and 47.1% /
/// 77.0% for 44.8% / 78.2% on held-out seeds 3-5; radius 16, 32 and 64 (the
/// whole crop) lost top-3 step by step (81.6%, 79.3%, 81.6%) and 64 lost
/// top-1 (47.1%). Wider windows do not help because the losses of the true
/// material are higher at every scale and every window: what separates it
/// from the winner is not placement but appearance: the colour of the room's
/// lights on the object, and (since fixed in `library.exemplars`) the hot
/// spot of DiffMat's light on glossy ones.
pub const UNPOOLED_FEATURE_WINDOW: usize = 8;

/// Weight of the feature-statistics term added to eq. 1's pixel-by-pixel
/// distance ([`MatchParams::moments_weight`]). Eq. 1 compares the crop with
/// rectangles placed at random, so even the true material's rectangles
/// differ from the part by the phase of its pattern: the expected squared
/// difference of two views of one texture is twice its feature variance,
/// while a plain material of the same mean colour pays the variance only once.
/// Comparing, per layer and channel, the mean and standard deviation of the
/// extractor's maps over the part ([`masked_moments_distance`]) does not
/// depend on where the rectangle lies, and charges too busy and too plain
/// materials alike. Measured on the synthetic Sweet Home 3D references
/// (oracle agent, 29 parts per seed), top-1 / top-3 / category: on seeds
/// 0-23, 61.4 / 87.9 / 87.8 with the pixel term alone, 62.4 / 87.8 / 87.4 at
/// weight 1, 62.8 / 87.5 / 87.1 at weight 3, and 63.3 / 86.9 / 85.1 with the
/// statistics alone (which lose the layout that tells a plain material from
/// a patterned one of another category); on seeds 24-35, not looked at
/// before the weight was chosen, 63.8 / 84.5 / 86.5 alone against 64.4 /
/// 84.8 / 86.5 at weight 3 (seeds 24-29: 64.4 / 84.5 against 66.1 / 85.1;
/// seeds 30-35: 63.2 / 84.5 against 62.6 / 84.5). On the library benchmark
/// (`examples/match_accuracy.rs`, 81 cases, pooled built-in features):
/// 69.1 / 93.8 / 95.1 alone, 72.8 / 91.4 / 92.6 at weight 3.
pub const DEFAULT_MOMENTS_WEIGHT: f64 = 3.0;

/// Below this many reference pixels in the compared region, the category
/// rank weighs more ([`MatchParams::rank_pixels`]). A region of a few dozen
/// pixels shows a mean colour and hardly any texture, and its features see
/// mostly the neighbours around it; eq. 1's fixed alpha^(rank - 1) then lets a
/// material of the agent's second category win on colour alone (the feet of
/// the Sweet Home 3D desk took the beige of the panels around them). 500
/// pixels is about 22 x 22. Measured on the synthetic Sweet Home 3D
/// references with the oracle agent (29 parts per seed), top-1 / top-3 /
/// category against eq. 1's weight (0): on seeds 0-23, 62.8 / 87.5 / 87.1 at
/// 0, 63.9 / 91.8 / 93.1 at 250, 64.8 / 92.5 / 94.4 at 500, 65.1 / 93.0 /
/// 95.3 at 1000; on seeds 36-47, not looked at before the value was chosen,
/// 63.2 / 85.1 / 87.4 at 0 against 65.2 / 91.1 / 94.3 at 500. The oracle's
/// first category is always right, so on these figures more trust in the
/// agent is always better; 500 is chosen on what a region that small can
/// show, not on that trend. With the heuristic mock agent, whose categories
/// are mostly wrong, it costs next to nothing on seeds 36-47: 14.7 / 25.6 /
/// 19.5 at 0 against 14.7 / 25.3 / 19.5 at 500. The library benchmark
/// (`examples/match_accuracy.rs`), whose regions are all larger, is
/// unchanged: 72.8 / 91.4 / 92.6 at both.
pub const DEFAULT_RANK_PIXELS: usize = 500;

/// How far, as a linear factor either way, each colour channel of a
/// rectangle may be moved relative to its luminance towards the crop's
/// balance ([`MatchParams::cast_range`]). The backdrop shows a reference's
/// overall colour cast, not that of the lights on the object: a room lit by
/// warm lamps turns grey render yellow and white paper cream, where a
/// beige material of the same texture family then wins. Allowing a bounded
/// cast per rectangle discounts it, while hues further apart than the bound
/// (terracotta against grey) still count. Off by default: on the synthetic
/// Sweet Home 3D references 1.25 raised the category rate on seeds 0-2
/// (85.1% against 79.3%) but not top-1 (50.6% against 51.7%), and on
/// held-out seeds 3-5 it lost top-3 (73.6% against 78.2%): near-duplicates
/// told apart by their tint (white against crumpled paper, kraft against
/// corrugated board) lose what separates them.
pub const DEFAULT_CAST_RANGE: f64 = 1.0;

/// Bounds of the white-balance gains read from the backdrop: a backdrop further
/// from grey than this is taken as coloured on purpose, not as a colour cast.
const WHITE_BALANCE_LIMITS: (f32, f32) = (0.8, 1.25);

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
    /// Each rectangle's linear exposure is scaled to the crop's mean luminance
    /// under the mask, by at most this factor either way (1: no compensation).
    pub exposure_range: f64,
    /// Neutralise the reference's colour cast, measured on its backdrop (the
    /// image border), before matching.
    pub white_balance: bool,
    /// Each rectangle's colour balance follows the crop's, every channel's
    /// gain relative to luminance bounded by this factor either way (1: off).
    /// See [`DEFAULT_CAST_RANGE`].
    pub cast_range: f64,
    /// Pool features over the part's pixels only (see
    /// [`FeatureExtractor::masked_features`]) rather than over the masked image.
    pub masked_pooling: bool,
    /// How each layer's feature maps are normalised before they are compared.
    pub normalisation: Normalisation,
    /// Weight of the colour term: the local mean colour of the part against
    /// the rectangle's, as one more layer of eq. 1's sum (0: off).
    pub colour_weight: f64,
    /// Radius, in working pixels, of a window over which every feature map
    /// is averaged (over the part's pixels) before eq. 1's differences, the
    /// same stretch of the crop on every layer (0: off). See
    /// [`DEFAULT_FEATURE_WINDOW`].
    pub feature_window: usize,
    /// Compare only the part's largest connected region, in its own box
    /// (see [`Query::span`]), rather than the box of all its pieces.
    pub largest_region: bool,
    /// How the per-scale losses make a material's loss (see [`ScalePooling`]).
    pub scale_pooling: ScalePooling,
    /// Weight of the feature statistics (each channel's mean and standard
    /// deviation over the part, before the feature window) added to the
    /// pixel-by-pixel distance (0: eq. 1 alone). See
    /// [`DEFAULT_MOMENTS_WEIGHT`].
    pub moments_weight: f64,
    /// Regions of fewer reference pixels than this weigh the category rank
    /// more: the exponent of alpha^(rank - 1) is multiplied by this count
    /// over the region's (0, or a region at least this large: eq. 1's
    /// weight). See [`DEFAULT_RANK_PIXELS`].
    pub rank_pixels: usize,
}

/// How a material's per-scale losses are combined into its eq. 1 loss.
///
/// Eq. 1 as printed sums over the three scales, and the winning scale then
/// sets the part's UV scale. But a part shows its texture at one density:
/// the sum charges the true material for the two scales that are not the
/// part's, 2x and 4x off, where its pattern disagrees with the part, while a
/// plain material looks the same at every scale and pays nothing for them.
/// So the sum favours plain materials over the part's own (black leather over
/// black marble, cork over autumn leaves). Judging every material at its best
/// scale, the joint argmin over material and scale, measured better on the
/// synthetic Sweet Home 3D references (seeds 0-11, 348 parts, oracle agent):
/// top-1 64.9% against 64.1%, top-3 89.4% against 87.9%, category 89.7%
/// against 88.2%; and on the library benchmark (`examples/match_accuracy.rs`,
/// 81 cases): top-1 69.1% against 67.9%, top-3 93.8% against 92.6%.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScalePooling {
    /// Eq. 1 as printed: the sum over the scales.
    Sum,
    /// The best scale's loss: each material is judged at the scale that
    /// suits it, the scale the match reports (the default).
    Min,
}

/// The normalisation of eq. 1's feature maps ("normalized VGG feature map";
/// the paper does not say over what).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Normalisation {
    /// Each pixel's feature vector scaled to unit length (as LPIPS does): only
    /// the direction counts, not how strongly the filters respond.
    Pixel,
    /// Each layer's squared differences divided by the part's own squared
    /// feature energy on that layer: layers weigh alike, and contrast and
    /// brightness, which set the energy, still count.
    Layer,
    /// None: the squared differences themselves, averaged over the part.
    Plain,
}

impl Default for MatchParams {
    fn default() -> Self {
        Self {
            alpha: DEFAULT_ALPHA,
            scales: DEFAULT_SCALES.to_vec(),
            rectangles: DEFAULT_RECTANGLES,
            work_size: DEFAULT_WORK_SIZE,
            exposure_range: DEFAULT_EXPOSURE_RANGE,
            white_balance: true,
            cast_range: DEFAULT_CAST_RANGE,
            masked_pooling: true,
            normalisation: Normalisation::Layer,
            colour_weight: 0.0,
            feature_window: DEFAULT_FEATURE_WINDOW,
            largest_region: true,
            scale_pooling: ScalePooling::Min,
            moments_weight: DEFAULT_MOMENTS_WEIGHT,
            rank_pixels: DEFAULT_RANK_PIXELS,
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
    /// Repeats of the material's unit square across the rendering.
    tiles: u32,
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
            tiles: 1,
        }
    }

    /// The same exemplar, known to show `tiles` x `tiles` repeats of the
    /// material (at least 1): the scale reported for it counts tiles, not
    /// rendered pixels (see [`Candidate::best_scale`]).
    pub fn with_tiles(mut self, tiles: u32) -> Self {
        self.tiles = tiles.max(1);
        self
    }

    /// Repeats of the material's unit square across the rendering.
    pub fn tiles(&self) -> u32 {
        self.tiles
    }

    /// The exemplar with the fall-off of the exemplar renderer's point light
    /// divided out (see [`flatten_point_light`]); only for exemplars rendered
    /// under DiffMat's light at the camera (`library.exemplars` with
    /// `light_angle` 0), whose distant default lights have no fall-off.
    pub fn flattened(&self) -> Self {
        Self::new(
            self.material.clone(),
            self.category.clone(),
            flatten_point_light(self.image()),
        )
        .with_tiles(self.tiles)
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

/// An exemplar render (display values) with the diffuse fall-off of the
/// default exemplar light divided out, in linear light, keeping the mean.
/// The light sits at the camera above the plane's centre, so a flat diffuse
/// plane receives `cos / d^2 = H / d^3` of it: a white plane renders over twice
/// as bright at the centre as in the corners. A reference has no such hot
/// middle, and a rectangle's colour would otherwise depend on where it was
/// drawn. (The specular lobe of glossy materials stays.)
pub fn flatten_point_light(image: &Planar) -> Planar {
    let light = ExemplarLight::default();
    let (w, h) = (image.width, image.height);
    let height = f64::from(light.camera_height);
    let falloff = |x: usize, y: usize| {
        let px = ((x as f64 + 0.5) / w as f64 - 0.5) * f64::from(light.plane_size);
        let py = ((y as f64 + 0.5) / h as f64 - 0.5) * f64::from(light.plane_size);
        let d = (px * px + py * py + height * height).sqrt();
        (height / d).powi(3)
    };
    let mean = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| falloff(x, y))
        .sum::<f64>()
        / (w * h).max(1) as f64;
    Planar::from_fn(image.channels, w, h, |c, x, y| {
        let gain = (mean / falloff(x, y)) as f32;
        srgb_encode(srgb_decode(image.data[(c * h + y) * w + x]) * gain)
    })
}

/// A part prepared for matching: the masked crop, the crop mask and their features.
#[derive(Debug, Clone)]
pub struct Query {
    /// The bounding box, in the reference, of what is compared: the part, or
    /// its largest region ([`MatchParams::largest_region`]).
    pub bbox: Rect,
    /// How many times longer the whole part's box is than `bbox` (its longer
    /// sides; 1 when `bbox` is the part's). A scale `s` stays what eq. 1
    /// makes it, `s` exemplar pixels along the whole part's box, so the
    /// rectangle laid over `bbox` is `s / span` long: the texture density
    /// each scale stands for, and the scale reported, do not depend on which
    /// region is compared.
    pub span: f64,
    /// M'_ij resampled to the working size, as weights in `[0, 1]`.
    pub mask: Planar,
    /// The mask resampled to each feature layer's size: the loss weights.
    pub layer_masks: Vec<Planar>,
    /// Mean linear luminance of C_ij under M'_ij.
    pub luminance: f64,
    /// Mean linear colour of C_ij under M'_ij.
    pub linear_colour: [f64; 3],
    /// Features of M'_ij * C_ij, over the feature window.
    pub features: Vec<Planar>,
    /// The same before the feature window (what the moments compare).
    pub raw_features: Vec<Planar>,
    /// The local mean colour of C_ij under M'_ij (see `local_colour`).
    pub colour: Planar,
    /// The compared region's pixels in the reference (before resampling).
    pub pixels: usize,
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
    /// Eq. 1 before the rank weight: the per-scale means over rectangles,
    /// pooled over the scales ([`MatchParams::scale_pooling`]).
    pub raw_loss: f64,
    /// Eq. 1: `alpha^(rank - 1) * raw_loss`.
    pub loss: f64,
    /// The mean loss at each scale, in the order of `MatchParams::scales`.
    pub scale_losses: Vec<f64>,
    /// The scale with the lowest mean loss, in pixels of a one-tile exemplar
    /// of the same size: the rectangle's side times the exemplar's tiles, so
    /// that `best_scale / side` is how many tiles the part's box spans
    /// whatever the exemplar shows (what [`crate::optim::uv_scale`] reads).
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
        if !(self.cast_range.is_finite() && self.cast_range >= 1.0) {
            return Err(MatchError::Params("`cast_range` must be at least 1".into()));
        }
        if !(self.moments_weight.is_finite() && self.moments_weight >= 0.0) {
            return Err(MatchError::Params(
                "`moments_weight` must be zero or more".into(),
            ));
        }
        if !(self.exposure_range.is_finite() && self.exposure_range >= 1.0) {
            return Err(MatchError::Params(
                "`exposure_range` must be at least 1".into(),
            ));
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
    let part_box = bounding_box(mask).ok_or(MatchError::EmptyMask)?;
    let region = if params.largest_region {
        largest_region(mask)
    } else {
        None
    };
    let (mask, bbox) = match &region {
        Some((m, b)) => (m, *b),
        None => (mask, part_box),
    };
    let pixels = count_set(mask) as usize;
    let span = f64::from(part_box.width.max(part_box.height))
        / f64::from(bbox.width.max(bbox.height).max(1));
    let (ww, wh) = work_dims(bbox, params.work_size);
    let mut full = Planar::from_rgb(reference);
    if params.white_balance {
        let gains = backdrop_gains(&full);
        for (plane, g) in full.data.chunks_mut(full.width * full.height).zip(gains) {
            plane
                .iter_mut()
                .for_each(|v| *v = srgb_encode(srgb_decode(*v) * g));
        }
    }
    let crop = full.crop(bbox).map_err(|_| MatchError::EmptyMask)?;
    let crop_mask = Planar::from_mask(mask)
        .crop(bbox)
        .map_err(|_| MatchError::EmptyMask)?;
    let resize = |p: &Planar, w, h| p.resize(w, h).map_err(|_| MatchError::EmptyMask);
    let (crop, crop_mask) = (resize(&crop, ww, wh)?, resize(&crop_mask, ww, wh)?);
    let (raw_features, features) = part_features(&crop, &crop_mask, extractor, params)?;
    let layer_masks = features
        .iter()
        .map(|f| resize(&crop_mask, f.width, f.height))
        .collect::<Result<_, _>>()?;
    Ok(Query {
        bbox,
        span,
        luminance: masked_luminance(&crop, &crop_mask),
        linear_colour: masked_linear_mean(&crop, &crop_mask),
        colour: local_colour(&crop, &crop_mask),
        features,
        raw_features,
        layer_masks,
        mask: crop_mask,
        pixels,
    })
}

/// The largest 8-connected region of a mask of several, alone, and its box;
/// `None` for a mask of one region. A part in several pieces (four feet, the
/// caps of a lamp's tubes) has a box that spans the object, mostly black, in
/// which each piece shrinks to a few working pixels; one piece in its own
/// box keeps its pixels and the texture's scale on it.
fn largest_region(mask: &Mask) -> Option<(Mask, Rect)> {
    let components = connected_components(mask);
    if components.regions.len() < 2 {
        return None;
    }
    let (index, region) = components
        .regions
        .iter()
        .enumerate()
        .max_by_key(|(i, r)| (r.pixels, std::cmp::Reverse(*i)))?;
    let only = Mask::from_fn(mask.width(), mask.height(), |x, y| {
        image::Luma([if components.label(x, y) == Some(index) {
            255
        } else {
            0
        }])
    });
    Some((only, region.bbox))
}

/// The features of `image` under `mask`: the extractor's maps, and the same
/// averaged over the feature window (the two are one when it is off).
fn part_features(
    image: &Planar,
    mask: &Planar,
    extractor: &dyn FeatureExtractor,
    params: &MatchParams,
) -> Result<(Vec<Planar>, Vec<Planar>), MatchError> {
    let raw = if params.masked_pooling {
        extractor.masked_features(image, mask)?
    } else {
        extractor.features(&image.masked(mask).map_err(|_| MatchError::EmptyMask)?)?
    };
    if params.feature_window == 0 {
        return Ok((raw.clone(), raw));
    }
    let windowed = raw
        .iter()
        .map(|f| {
            let m = mask
                .resize(f.width, f.height)
                .map_err(|_| MatchError::EmptyMask)?;
            let radius = window_radius(params.feature_window, f.width, mask.width);
            Ok(normalised_blur(f, &m, radius))
        })
        .collect::<Result<_, MatchError>>()?;
    Ok((raw, windowed))
}

/// A window radius of `radius` working pixels in a layer `layer_width`
/// pixels wide (the crop being `work_width` wide): the same stretch of the
/// image on every layer, and at least one pixel.
fn window_radius(radius: usize, layer_width: usize, work_width: usize) -> usize {
    ((radius * layer_width) as f64 / work_width.max(1) as f64)
        .round()
        .max(1.0) as usize
}

/// Radius, in working pixels, of the window of [`local_colour`]: that of
/// the built-in extractor's first layer, so colour is compared at the scale
/// texture energy is.
const COLOUR_RADIUS: usize = 8;

/// The mean colour of `image` over the masked pixels of a window around
/// each pixel: what a texture looks like from a step back, its colour and
/// brightness without its detail.
fn local_colour(image: &Planar, mask: &Planar) -> Planar {
    normalised_blur(image, mask, COLOUR_RADIUS)
}

/// Mean linear colour of an RGB image under a weight mask.
fn masked_linear_mean(image: &Planar, mask: &Planar) -> [f64; 3] {
    let n = image.width * image.height;
    let (mut sum, mut weight) = ([0.0f64; 3], 0.0f64);
    for (i, &m) in mask.data[..n].iter().enumerate() {
        if m <= 0.0 {
            continue;
        }
        for (c, s) in sum.iter_mut().enumerate() {
            *s += f64::from(m * srgb_decode(image.data[c * n + i]));
        }
        weight += f64::from(m);
    }
    if weight > 0.0 {
        sum.map(|s| s / weight)
    } else {
        [0.0; 3]
    }
}

/// Rec. 709 luminance of a linear colour.
fn luma(c: [f64; 3]) -> f64 {
    0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]
}

/// Moves `rect`'s colour balance (in linear light) towards `target`'s, each
/// channel's gain relative to luminance bounded by `range` either way, the
/// luminance kept: the part of a colour cast that the backdrop did not
/// reveal (see [`MatchParams::cast_range`]).
fn balance_like(rect: &mut Planar, mask: &Planar, target: [f64; 3], range: f64) {
    if range <= 1.0 {
        return;
    }
    let current = masked_linear_mean(rect, mask);
    let (lc, lt) = (luma(current), luma(target));
    if lc <= 0.0 || lt <= 0.0 || current.iter().any(|&c| c <= 0.0) {
        return;
    }
    let raw: [f64; 3] =
        std::array::from_fn(|c| ((target[c] / lt) / (current[c] / lc)).clamp(1.0 / range, range));
    // Renormalised so that the mean luminance does not move.
    let keep = lc / luma(std::array::from_fn(|c| raw[c] * current[c]));
    let n = rect.width * rect.height;
    for (c, plane) in rect.data.chunks_mut(n).enumerate() {
        let g = (raw[c] * keep) as f32;
        plane
            .iter_mut()
            .for_each(|v| *v = srgb_encode(srgb_decode(*v) * g));
    }
}

/// Mean linear (Rec. 709) luminance of an RGB image under a weight mask.
fn masked_luminance(image: &Planar, mask: &Planar) -> f64 {
    let n = image.width * image.height;
    let (mut sum, mut weight) = (0.0f64, 0.0f64);
    for (i, &m) in mask.data[..n].iter().enumerate() {
        if m <= 0.0 {
            continue;
        }
        let l = 0.2126 * srgb_decode(image.data[i])
            + 0.7152 * srgb_decode(image.data[n + i])
            + 0.0722 * srgb_decode(image.data[2 * n + i]);
        sum += f64::from(m * l);
        weight += f64::from(m);
    }
    if weight > 0.0 { sum / weight } else { 0.0 }
}

/// Per-channel linear gains that make the reference's backdrop grey. The
/// prompt asks for a plain light grey backdrop and the object sits in the
/// middle, so the median colour of the image border is the backdrop's, and how
/// far it is from grey is the image's colour cast (exposure is left alone: the
/// backdrop is not lit like the object).
fn backdrop_gains(image: &Planar) -> [f32; 3] {
    let (w, h) = (image.width, image.height);
    let border: Vec<usize> = (0..w)
        .flat_map(|x| [x, (h - 1) * w + x])
        .chain((1..h.saturating_sub(1)).flat_map(|y| [y * w, y * w + w - 1]))
        .collect();
    let median = |c: usize| {
        let mut v: Vec<f32> = border
            .iter()
            .map(|&i| srgb_decode(image.data[c * w * h + i]))
            .collect();
        let mid = v.len() / 2;
        *v.select_nth_unstable_by(mid, f32::total_cmp).1
    };
    let colour = [median(0), median(1), median(2)];
    let grey = 0.2126 * colour[0] + 0.7152 * colour[1] + 0.0722 * colour[2];
    if grey <= 0.0 {
        return [1.0; 3];
    }
    colour.map(|c| (grey / c.max(1e-6)).clamp(WHITE_BALANCE_LIMITS.0, WHITE_BALANCE_LIMITS.1))
}

/// Moves `rect`'s exposure (in linear light) so that its mean luminance under
/// `mask` is `target`, by at most `range` either way.
fn expose_like(rect: &mut Planar, mask: &Planar, target: f64, range: f64) {
    let current = masked_luminance(rect, mask);
    if range <= 1.0 || current <= 0.0 || target <= 0.0 {
        return;
    }
    let gain = (target / current).clamp(1.0 / range, range) as f32;
    rect.data
        .iter_mut()
        .for_each(|v| *v = srgb_encode(srgb_decode(*v) * gain));
}

/// The layers of two feature stacks with the part's mask on each, an error
/// unless the stacks have as many layers as there are masks and every layer
/// agrees in shape with its counterpart and its mask.
fn paired_layers<'a>(
    a: &'a [Planar],
    b: &'a [Planar],
    masks: &'a [Planar],
) -> Result<Vec<(&'a Planar, &'a Planar, &'a Planar)>, MatchError> {
    if a.len() != b.len() || a.len() != masks.len() {
        return Err(FeatureError::LayerMismatch.into());
    }
    a.iter()
        .zip(b)
        .zip(masks)
        .map(|((fa, fb), m)| {
            if (fa.channels, fa.width, fa.height) != (fb.channels, fb.width, fb.height)
                || (m.width, m.height) != (fa.width, fa.height)
            {
                Err(FeatureError::LayerMismatch.into())
            } else {
                Ok((fa, fb, m))
            }
        })
        .collect()
}

/// Eq. 1's distance restricted to the part: per layer, the squared
/// difference of the normalised feature maps (see [`Normalisation`]) averaged
/// over the layer's pixels weighted by the part's mask there; summed over
/// layers. Pixels off the part are black on both sides and would only dilute
/// the loss by the box's emptiness, which differs from part to part.
pub fn masked_distance(
    a: &[Planar],
    b: &[Planar],
    masks: &[Planar],
    normalisation: Normalisation,
) -> Result<f64, MatchError> {
    let mut total = 0.0f64;
    for (fa, fb, m) in paired_layers(a, b, masks)? {
        let p = fa.width * fa.height;
        let norm = |f: &Planar, i: usize| match normalisation {
            Normalisation::Pixel => {
                (0..f.channels)
                    .map(|c| f.data[c * p + i].powi(2))
                    .sum::<f32>()
                    .sqrt()
                    + 1e-10
            }
            Normalisation::Layer | Normalisation::Plain => 1.0,
        };
        let (mut layer, mut weight, mut energy) = (0.0f64, 0.0f64, 0.0f64);
        for (i, &w) in m.data[..p].iter().enumerate() {
            if w <= 0.0 {
                continue;
            }
            let (na, nb) = (norm(fa, i), norm(fb, i));
            let (mut d, mut e) = (0.0f32, 0.0f32);
            for c in 0..fa.channels {
                let va = fa.data[c * p + i] / na;
                d += (va - fb.data[c * p + i] / nb).powi(2);
                e += va * va;
            }
            layer += f64::from(w * d);
            weight += f64::from(w);
            energy += f64::from(w * e);
        }
        total += match normalisation {
            Normalisation::Pixel | Normalisation::Plain if weight > 0.0 => layer / weight,
            Normalisation::Layer if energy > 0.0 => layer / energy,
            _ => 0.0,
        };
    }
    Ok(total)
}

/// The distance of two images' feature statistics over the part: per layer,
/// the squared differences of every channel's mean and standard deviation
/// over the masked pixels (weighted by the mask), relative to the part's own
/// mean squared feature on the layer (as [`Normalisation::Layer`] does);
/// summed over layers. Unlike [`masked_distance`] it does not depend on
/// where a pattern lies, only on how much of what the filters see there is.
pub fn masked_moments_distance(
    a: &[Planar],
    b: &[Planar],
    masks: &[Planar],
) -> Result<f64, MatchError> {
    let mut total = 0.0f64;
    for (fa, fb, m) in paired_layers(a, b, masks)? {
        let p = fa.width * fa.height;
        let weights = &m.data[..p];
        let weight: f64 = weights.iter().map(|&w| f64::from(w.max(0.0))).sum();
        if weight <= 0.0 {
            continue;
        }
        // (mean, standard deviation, mean square) of one channel over the part.
        let moments = |f: &Planar, c: usize| {
            let values = &f.data[c * p..(c + 1) * p];
            let (mut sum, mut squares) = (0.0f64, 0.0f64);
            for (&v, &w) in values.iter().zip(weights) {
                if w > 0.0 {
                    let (v, w) = (f64::from(v), f64::from(w));
                    sum += w * v;
                    squares += w * v * v;
                }
            }
            let (mean, square) = (sum / weight, squares / weight);
            (mean, (square - mean * mean).max(0.0).sqrt(), square)
        };
        let (mut layer, mut energy) = (0.0f64, 0.0f64);
        for c in 0..fa.channels {
            let (mean_a, sd_a, square_a) = moments(fa, c);
            let (mean_b, sd_b, _) = moments(fb, c);
            layer += (mean_a - mean_b).powi(2) + (sd_a - sd_b).powi(2);
            energy += square_a;
        }
        if energy > 0.0 {
            total += layer / energy;
        }
    }
    Ok(total)
}

/// A `width x height` window of a tileable image starting at `(x0, y0)`,
/// wrapping around the edges.
fn wrapped_window(image: &Planar, x0: usize, y0: usize, width: usize, height: usize) -> Planar {
    Planar::from_fn(image.channels, width, height, |c, x, y| {
        image.data
            [(c * image.height + (y0 + y) % image.height) * image.width + (x0 + x) % image.width]
    })
}

/// An exemplar rectangle resampled to the working size `work` with no more
/// detail than the crop it is compared with, which was `native` pixels in
/// the reference: a crop too small for the extractor is enlarged
/// ([`work_dims`]), and holds no detail finer than its own pixels, so the
/// rectangle is first shrunk to that size and then enlarged the same way.
/// (A rectangle shrunk straight to the working size would show texture the
/// crop never can, and the flattest material would win small parts.)
fn at_crop_resolution(
    rect: &Planar,
    native: (usize, usize),
    work: (usize, usize),
) -> Result<Planar, crate::imaging::ImagingError> {
    if work.0 > native.0 || work.1 > native.1 {
        rect.resize(native.0.max(1), native.1.max(1))?
            .resize(work.0, work.1)
    } else {
        rect.resize(work.0, work.1)
    }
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
        // The whole part's box spans `s` exemplar pixels; the compared box, `s / span`.
        let s = f64::from(s) / query.span.max(1.0);
        let rw = ((f64::from(query.bbox.width) / long * s).round() as usize).max(1);
        let rh = ((f64::from(query.bbox.height) / long * s).round() as usize).max(1);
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
            let native = (query.bbox.width as usize, query.bbox.height as usize);
            let mut rect =
                at_crop_resolution(&wrapped_window(level, lx, ly, lw, lh), native, (ww, wh))
                    .map_err(|_| MatchError::EmptyMask)?;
            balance_like(
                &mut rect,
                &query.mask,
                query.linear_colour,
                params.cast_range,
            );
            expose_like(
                &mut rect,
                &query.mask,
                query.luminance,
                params.exposure_range,
            );
            let (raw, features) = part_features(&rect, &query.mask, extractor, params)?;
            sum += masked_distance(
                &query.features,
                &features,
                &query.layer_masks,
                params.normalisation,
            )?;
            if params.moments_weight > 0.0 {
                sum += params.moments_weight
                    * masked_moments_distance(&query.raw_features, &raw, &query.layer_masks)?;
            }
            if params.colour_weight > 0.0 {
                sum += params.colour_weight
                    * masked_distance(
                        std::slice::from_ref(&query.colour),
                        &[local_colour(&rect, &query.mask)],
                        std::slice::from_ref(&query.mask),
                        Normalisation::Plain,
                    )?;
            }
        }
        per_scale.push(sum / params.rectangles as f64);
    }
    let total = match params.scale_pooling {
        ScalePooling::Sum => per_scale.iter().sum(),
        ScalePooling::Min => per_scale.iter().copied().fold(f64::INFINITY, f64::min),
    };
    Ok((total, per_scale))
}

/// The factor on the exponent of eq. 1's alpha^(rank - 1) for a region of
/// `pixels` reference pixels: 1 from `rank_pixels` up (and when it is 0),
/// `rank_pixels / pixels` below, so that the agent's ranking counts the more,
/// the less of the texture the region shows.
fn rank_exponent(pixels: usize, rank_pixels: usize) -> f64 {
    (rank_pixels as f64 / pixels.max(1) as f64).max(1.0)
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
    let rank_exponent = rank_exponent(query.pixels, params.rank_pixels);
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
                loss: params.alpha.powf(rank_exponent * (rank - 1) as f64) * raw_loss,
                best_scale: params.scales[best] * e.tiles,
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

    /// `tile` repeated `tiles` x `tiles` times.
    fn repeat(tile: &Planar, tiles: usize) -> Planar {
        let (w, h) = (tile.width, tile.height);
        Planar::from_fn(3, w * tiles, h * tiles, |c, x, y| {
            tile.data[(c * h + y % h) * w + x % w]
        })
    }

    #[test]
    fn a_multi_tile_exemplar_finds_the_tiles_a_part_spans() {
        // One tile of eight stripes: the stripe frequency in the reference
        // tells how many tiles its box spans.
        let tile = Planar::from_fn(3, 64, 64, |c, x, _| {
            let t = x as f32 * std::f32::consts::TAU / 8.0;
            [0.7, 0.5, 0.3][c] * (0.5 + 0.4 * t.sin())
        });
        let tiles = 4;
        let lib = vec![
            Exemplar::new("banded", "fabric", repeat(&tile, tiles)).with_tiles(tiles as u32),
            Exemplar::new("checker", "tiles", checker(16, [0.7, 0.5, 0.3])),
        ];
        assert_eq!((lib[0].tiles(), lib[1].tiles()), (4, 1));
        let params = MatchParams {
            rectangles: 2,
            scales: vec![64, 128, 256],
            alpha: 1.0,
            ..MatchParams::default()
        };
        let side = lib[0].image().width as u32;
        for spanned in [1u32, 2, 4] {
            // The box spans `spanned` tiles: 64 exemplar pixels per tile.
            let (img, mask) = reference(lib[0].image(), (64 * spanned) as f32);
            let query = prepare_query(&img, &mask, &Builtin::new(), &params).unwrap();
            let result = match_part(
                &query,
                &lib,
                &categories(&["fabric", "tiles"]),
                &Builtin::new(),
                &params,
                3,
            )
            .unwrap();
            let best = result.best().unwrap();
            assert_eq!(best.material, "banded", "{:#?}", result.candidates);
            // Reported in pixels of a one-tile exemplar: scale / side = tiles spanned.
            assert_eq!(best.best_scale, spanned * side, "{:?}", best.scale_losses);
        }
    }

    #[test]
    fn a_part_in_pieces_is_compared_on_its_largest_and_scaled_to_all() {
        let lib = library();
        let texture = lib[0].image();
        // Two exemplar pixels per reference pixel: a 64-pixel piece, and a
        // 16-pixel one 48 pixels to its right, so that the whole part's box
        // is 128 pixels long and spans 256 exemplar pixels.
        let (w, h) = (176u32, 96u32);
        let piece = |x: u32, y: u32| {
            ((16..80).contains(&x) && (16..80).contains(&y))
                || ((128..144).contains(&x) && (40..56).contains(&y))
        };
        let mask = Mask::from_fn(w, h, |x, y| {
            image::Luma([if piece(x, y) { 255 } else { 0 }])
        });
        let image = Planar::from_fn(3, w as usize, h as usize, |c, x, y| {
            if piece(x as u32, y as u32) {
                texture.data[(c * 256 + (y * 2) % 256) * 256 + (x * 2) % 256]
            } else {
                0.5
            }
        })
        .to_rgb();
        let params = MatchParams {
            rectangles: 2,
            alpha: 1.0,
            ..MatchParams::default()
        };
        let builtin = Builtin::new();
        let query = prepare_query(&image, &mask, &builtin, &params).unwrap();
        assert_eq!(
            query.bbox,
            Rect {
                x: 16,
                y: 16,
                width: 64,
                height: 64
            }
        );
        assert_eq!(query.span, 2.0);
        let all = categories(&["fabric", "tiles", "wood"]);
        let pieces = match_part(&query, &lib, &all, &builtin, &params, 5).unwrap();
        // The large piece alone is a part whose box spans 128 exemplar pixels.
        let alone = Mask::from_fn(w, h, |x, y| {
            image::Luma([if piece(x, y) && x < 100 { 255 } else { 0 }])
        });
        let single = prepare_query(&image, &alone, &builtin, &params).unwrap();
        assert_eq!((single.bbox, single.span), (query.bbox, 1.0));
        let one = match_part(&single, &lib, &all, &builtin, &params, 5).unwrap();
        let (a, b) = (pieces.best().unwrap(), one.best().unwrap());
        assert_eq!(
            (a.material.as_str(), b.material.as_str()),
            ("fine_stripes", "fine_stripes")
        );
        assert_eq!(
            (a.best_scale, b.best_scale),
            (256, 128),
            "{:?} {:?}",
            a.scale_losses,
            b.scale_losses
        );
        // Off, the box of all the pieces is compared.
        let whole = prepare_query(
            &image,
            &mask,
            &builtin,
            &MatchParams {
                largest_region: false,
                ..params
            },
        )
        .unwrap();
        assert_eq!((whole.bbox.width, whole.span), (128, 1.0));
    }

    #[test]
    fn a_rectangle_for_a_small_crop_keeps_only_the_crops_detail() {
        // 8-pixel checker cells: a crop 4 pixels across that spans the
        // rectangle sees two cells per pixel, i.e. their mean.
        let rect = checker(8, [1.0, 1.0, 1.0])
            .crop(Rect {
                x: 0,
                y: 0,
                width: 64,
                height: 64,
            })
            .unwrap();
        let mean = 0.55;
        let small = at_crop_resolution(&rect, (4, 4), (16, 16)).unwrap();
        assert_eq!((small.width, small.height), (16, 16));
        assert!(
            small.data.iter().all(|&v| (v - mean).abs() < 1e-5),
            "{:?}",
            &small.data[..16]
        );
        // Shrunk straight to the working size, the cells would still show.
        let direct = rect.resize(16, 16).unwrap();
        assert!(direct.data.iter().any(|&v| (v - mean).abs() > 0.3));
        // A crop at least the working size: one plain resize.
        assert_eq!(
            at_crop_resolution(&rect, (32, 40), (16, 20)).unwrap(),
            rect.resize(16, 20).unwrap()
        );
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

    /// A 200x160 grey reference with a flat `side`-pixel square of `rgb`.
    fn flat_square(side: u32, rgb: [f32; 3]) -> (RgbImage, Mask) {
        let inside = |x: u32, y: u32| (90..90 + side).contains(&x) && (70..70 + side).contains(&y);
        let mask = Mask::from_fn(200, 160, |x, y| {
            image::Luma([if inside(x, y) { 255 } else { 0 }])
        });
        let img = Planar::from_fn(3, 200, 160, |c, x, y| {
            if inside(x as u32, y as u32) {
                rgb[c]
            } else {
                0.5
            }
        });
        (img.to_rgb(), mask)
    }

    #[test]
    fn a_small_region_follows_the_agents_first_category() {
        // A flat patch near the fabric's mean colour, the agent putting tiles
        // first: on colour alone the fabric wins at eq. 1's weight, however
        // large the patch; with `rank_pixels`, a patch of fewer pixels gives
        // the ranking the last word, and a larger one is judged as before.
        let builtin = Builtin::new();
        let lib = library();
        let ranked = categories(&["tiles", "fabric"]);
        let winner = |side: u32, rank_pixels: usize| {
            let params = MatchParams {
                rectangles: 1,
                scales: vec![256],
                rank_pixels,
                ..MatchParams::default()
            };
            let (img, mask) = flat_square(side, [0.41, 0.184, 0.179]);
            let query = prepare_query(&img, &mask, &builtin, &params).unwrap();
            assert_eq!(query.pixels, (side * side) as usize);
            let result = match_part(&query, &lib, &ranked, &builtin, &params, 5).unwrap();
            let exponent = rank_exponent(query.pixels, rank_pixels);
            for c in &result.candidates {
                let weight = DEFAULT_ALPHA.powf(exponent * (c.rank - 1) as f64);
                assert!((c.loss - weight * c.raw_loss).abs() <= 1e-9 * c.loss.abs());
            }
            result.best().unwrap().category.clone()
        };
        assert_eq!(winner(8, 0), "fabric");
        assert_eq!(winner(40, 0), "fabric");
        assert_eq!(winner(8, 1000), "tiles");
        assert_eq!(winner(40, 1000), "fabric");
        assert_eq!(rank_exponent(64, 1000), 1000.0 / 64.0);
        assert_eq!(rank_exponent(1600, 1000), 1.0);
        assert_eq!(rank_exponent(0, 0), 1.0);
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
    fn windows_cover_the_same_stretch_on_every_layer() {
        assert_eq!(window_radius(8, 128, 128), 8);
        assert_eq!(window_radius(8, 64, 128), 4);
        assert_eq!(window_radius(8, 16, 128), 1);
        // At least one pixel, however coarse the layer.
        assert_eq!(window_radius(8, 5, 128), 1);
    }

    #[test]
    fn colour_balance_follows_a_bounded_cast_and_keeps_luminance() {
        let mask = Planar::from_fn(1, 8, 8, |_, x, _| if x < 6 { 1.0 } else { 0.0 });
        let grey = Planar::from_fn(3, 8, 8, |_, _, _| 0.6);
        let chroma = |c: [f64; 3]| c.map(|v| v / luma(c));
        // A warm cast of 1.2 / 1.0 / 0.7 relative to luminance.
        let warm = {
            let g = masked_linear_mean(&grey, &mask);
            let k = [1.2, 1.0, 0.7];
            let c: [f64; 3] = std::array::from_fn(|i| g[i] * k[i]);
            let l = luma(c) / luma(g);
            c.map(|v| v / l)
        };
        let before = masked_luminance(&grey, &mask);
        let mut rect = grey.clone();
        balance_like(&mut rect, &mask, warm, 2.0);
        let got = chroma(masked_linear_mean(&rect, &mask));
        for (a, b) in got.iter().zip(chroma(warm)) {
            assert!((a - b).abs() < 1e-3, "{got:?} against {:?}", chroma(warm));
        }
        assert!((masked_luminance(&rect, &mask) - before).abs() < 1e-3 * before);
        // Bounded: blue may fall by at most 1/1.1 relative to the others' mean.
        let mut rect = grey.clone();
        balance_like(&mut rect, &mask, warm, 1.1);
        let got = chroma(masked_linear_mean(&rect, &mask));
        assert!(got[2] > 0.85 && got[2] < 1.0, "{got:?}");
        assert!((masked_luminance(&rect, &mask) - before).abs() < 1e-3 * before);
        // Off at 1.
        let mut rect = grey.clone();
        balance_like(&mut rect, &mask, warm, 1.0);
        assert_eq!(rect, grey);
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

    /// A constant RGB image.
    fn flat(w: usize, h: usize, rgb: [f32; 3]) -> Planar {
        Planar::from_fn(3, w, h, |c, _, _| rgb[c])
    }

    #[test]
    fn exposure_follows_the_crop_within_its_range() {
        let mask = Planar::from_fn(1, 8, 8, |_, x, _| if x < 4 { 1.0 } else { 0.0 });
        let grey = |v: f32| {
            let mut p = flat(8, 8, [v; 3]);
            // Off the mask the rectangle is white: it must not count.
            for y in 0..8 {
                for c in 0..3 {
                    p.data[(c * 8 + y) * 8 + 6] = 1.0;
                }
            }
            p
        };
        let lum = |v: f32| f64::from(srgb_decode(v));
        assert!((masked_luminance(&grey(0.5), &mask) - lum(0.5)).abs() < 1e-6);
        // Half the luminance is within two stops: matched exactly.
        let mut rect = grey(0.5);
        expose_like(&mut rect, &mask, lum(0.5) / 2.0, 4.0);
        assert!((masked_luminance(&rect, &mask) - lum(0.5) / 2.0).abs() < 1e-6);
        // A hundredth is not: the gain stops at a quarter.
        let mut rect = grey(0.5);
        expose_like(&mut rect, &mask, lum(0.5) / 100.0, 4.0);
        assert!((masked_luminance(&rect, &mask) - lum(0.5) / 4.0).abs() < 1e-6);
        // Brightening clips at white; a range of 1 changes nothing.
        let mut rect = grey(0.9);
        expose_like(&mut rect, &mask, 1.0, 4.0);
        assert!(rect.data.iter().all(|&v| v <= 1.0));
        let mut rect = grey(0.5);
        expose_like(&mut rect, &mask, lum(0.5) / 2.0, 1.0);
        assert_eq!(rect, grey(0.5));
    }

    #[test]
    fn the_backdrop_sets_the_white_balance() {
        // A reddish backdrop around a blue object: the gains make the backdrop grey.
        let backdrop = [0.85, 0.75, 0.74];
        let mut img = flat(40, 30, backdrop);
        for y in 10..20 {
            for x in 10..30 {
                img.data[(2 * 30 + y) * 40 + x] = 0.9;
            }
        }
        let g = backdrop_gains(&img);
        let balanced: Vec<f32> = (0..3).map(|c| srgb_decode(backdrop[c]) * g[c]).collect();
        assert!((balanced[0] - balanced[1]).abs() < 1e-4, "{balanced:?}");
        assert!((balanced[1] - balanced[2]).abs() < 1e-4, "{balanced:?}");
        assert!(g[0] < 1.0 && g[1] > 1.0);
        // A grey backdrop needs nothing; a saturated one is left mostly alone.
        assert!(
            backdrop_gains(&flat(20, 20, [0.6; 3]))
                .iter()
                .all(|v| (v - 1.0).abs() < 1e-5)
        );
        let green = backdrop_gains(&flat(20, 20, [0.1, 0.9, 0.1]));
        assert_eq!(
            green,
            [
                WHITE_BALANCE_LIMITS.1,
                WHITE_BALANCE_LIMITS.0,
                WHITE_BALANCE_LIMITS.1
            ]
        );
    }

    #[test]
    fn flattening_removes_the_exemplar_lights_fall_off() {
        use crate::material::graph::Maps;
        use crate::material::image::Image;
        use crate::render::exemplar::render_exemplar;
        // A rough grey diffuse plane, rendered as the exemplars are: over twice
        // as bright in the middle as in the corners, and flat once flattened.
        let n = 64;
        let maps = Maps {
            size: n,
            basecolor: Image::filled(n, &[0.5, 0.5, 0.5]),
            normal: Image::filled(n, &[0.0, 0.0, 1.0]),
            roughness: Image::filled(n, &[1.0]),
            metallic: Image::filled(n, &[0.0]),
            height: None,
        };
        let render = render_exemplar(&maps, &ExemplarLight::default());
        let image = Planar::from_fn(3, n, n, |c, x, y| render.data[3 * (y * n + x) + c]);
        let ratio = |p: &Planar| {
            let lin = |x: usize, y: usize| f64::from(srgb_decode(p.data[y * n + x]));
            lin(0, 0) / lin(n / 2, n / 2)
        };
        assert!(ratio(&image) < 0.5, "{}", ratio(&image));
        let flat = flatten_point_light(&image);
        assert!((ratio(&flat) - 1.0).abs() < 0.06, "{}", ratio(&flat));
        // The mean linear value stays.
        let mean = |p: &Planar| {
            p.data
                .iter()
                .map(|&v| f64::from(srgb_decode(v)))
                .sum::<f64>()
        };
        assert!((mean(&flat) / mean(&image) - 1.0).abs() < 0.03);
    }

    #[test]
    fn window_means_match_brute_force() {
        let image = Planar::from_fn(2, 13, 9, |c, x, y| {
            ((x * 31 + y * 17 + c * 7) % 11) as f32 / 10.0
        });
        let mask = Planar::from_fn(1, 13, 9, |_, x, y| ((x * 7 + y * 3) % 4) as f32 / 3.0);
        let r = 3usize;
        let fast = normalised_blur(&image, &mask, r);
        for (c, x, y) in [(0usize, 0usize, 0usize), (1, 6, 4), (0, 12, 8), (1, 2, 7)] {
            let (mut sum, mut weight) = (0.0f64, 0.0f64);
            for yy in y.saturating_sub(r)..=(y + r).min(8) {
                for xx in x.saturating_sub(r)..=(x + r).min(12) {
                    let m = f64::from(mask.data[yy * 13 + xx]);
                    sum += m * f64::from(image.data[(c * 9 + yy) * 13 + xx]);
                    weight += m;
                }
            }
            let v = fast.data[(c * 9 + y) * 13 + x];
            assert!(
                (f64::from(v) - sum / weight).abs() < 1e-5,
                "({c}, {x}, {y}) {v}"
            );
        }
    }

    /// A checker of `cell`-pixel cells and a library of it beside a flat
    /// material of its mean colour, both `tiles`.
    fn checker_against_flat(cell: usize) -> (Planar, Vec<Exemplar>) {
        let checkered = checker(cell, [0.8, 0.6, 0.4]);
        let flat = Planar::from_fn(3, 256, 256, |c, _, _| [0.8, 0.6, 0.4][c] * 0.55);
        let lib = vec![
            Exemplar::new("checker", "tiles", checkered.clone()),
            Exemplar::new("flat", "tiles", flat),
        ];
        (checkered, lib)
    }

    /// The weighted loss of `material` in a match.
    fn loss_of(result: &PartMatch, material: &str) -> f64 {
        result
            .candidates
            .iter()
            .find(|c| c.material == material)
            .unwrap()
            .loss
    }

    #[test]
    fn feature_windows_keep_a_structured_texture_ahead_of_its_flat_mean() {
        // Cells wider than the features' windows: at a random phase the
        // checker differs from itself by its own spatial variance.
        let (checkered, lib) = checker_against_flat(64);
        let ratio = |window: usize| {
            let params = MatchParams {
                rectangles: 4,
                scales: vec![256],
                feature_window: window,
                // The windows alone, without the statistics that also favour the checker.
                moments_weight: 0.0,
                ..MatchParams::default()
            };
            let (img, mask) = reference(&checkered, 256.0);
            let query = prepare_query(&img, &mask, &Builtin::new(), &params).unwrap();
            let tiles = categories(&["tiles"]);
            let result = match_part(&query, &lib, &tiles, &Builtin::new(), &params, 11).unwrap();
            loss_of(&result, "checker") / loss_of(&result, "flat")
        };
        let (without, with) = (ratio(0), ratio(4));
        assert!(with < 1.0 && with < without, "{without} -> {with}");
    }

    #[test]
    fn feature_moments_do_not_depend_on_where_the_pattern_lies() {
        let extractor = Builtin::unpooled();
        let tint = [0.8, 0.3, 0.3];
        let texture = stripes(16.0, 0.0, tint);
        let window = |x| {
            texture
                .crop(Rect {
                    x,
                    y: 0,
                    width: 64,
                    height: 64,
                })
                .unwrap()
        };
        let flat = Planar::from_fn(3, 64, 64, |c, _, _| tint[c] * 0.5);
        let part = extractor.features(&window(0)).unwrap();
        // Half a period along: the same texture at the opposite phase.
        let shifted = extractor.features(&window(8)).unwrap();
        let plain = extractor.features(&flat).unwrap();
        let ones: Vec<Planar> = part
            .iter()
            .map(|f| Planar::from_fn(1, f.width, f.height, |_, _, _| 1.0))
            .collect();
        let pixel = |b: &[Planar]| masked_distance(&part, b, &ones, Normalisation::Layer).unwrap();
        let moments = |b: &[Planar]| masked_moments_distance(&part, b, &ones).unwrap();
        // Pixel by pixel, the texture at another phase is further from the
        // part than a flat material of its mean colour; its statistics are not.
        assert!(
            pixel(&shifted) > pixel(&plain),
            "{} {}",
            pixel(&shifted),
            pixel(&plain)
        );
        assert!(
            moments(&shifted) < 0.2 * moments(&plain),
            "{} {}",
            moments(&shifted),
            moments(&plain)
        );
        assert!(masked_moments_distance(&part, &part, &ones).unwrap() < 1e-12);
        assert!(masked_moments_distance(&part, &plain, &ones[..2]).is_err());
    }

    #[test]
    fn feature_moments_keep_a_coarse_pattern_ahead_of_its_flat_mean() {
        let (checkered, lib) = checker_against_flat(64);
        let ratio = |moments_weight: f64| {
            let params = MatchParams {
                rectangles: 4,
                scales: vec![256],
                moments_weight,
                ..MatchParams::default()
            };
            let (img, mask) = reference(&checkered, 256.0);
            let query = prepare_query(&img, &mask, &Builtin::unpooled(), &params).unwrap();
            let tiles = categories(&["tiles"]);
            let result =
                match_part(&query, &lib, &tiles, &Builtin::unpooled(), &params, 11).unwrap();
            loss_of(&result, "checker") / loss_of(&result, "flat")
        };
        // Cells wider than the feature window: on eq. 1's pixel term alone
        // the flat material wins; the statistics put the checker ahead.
        let (none, some, default) = (ratio(0.0), ratio(1.0), ratio(DEFAULT_MOMENTS_WEIGHT));
        assert!(none > 1.0, "{none}");
        assert!(default < some && some < none, "{none} {some} {default}");
        assert!(default < 1.0, "{default}");
    }

    #[test]
    fn a_material_judged_at_its_best_scale_beats_a_plain_one() {
        // The part shows four checker cells across; rectangles at 2x and 4x
        // the scale show eight and sixteen, which disagree with it, while a
        // flat material of its mean colour looks the same at every scale.
        let (checkered, lib) = checker_against_flat(32);
        let (img, mask) = reference(&checkered, 128.0);
        let run = |scale_pooling: ScalePooling| {
            let params = MatchParams {
                rectangles: 4,
                scales: vec![128, 256, 512],
                scale_pooling,
                // The pooling alone, without the statistics that also favour the checker.
                moments_weight: 0.0,
                ..MatchParams::default()
            };
            let query = prepare_query(&img, &mask, &Builtin::new(), &params).unwrap();
            let tiles = categories(&["tiles"]);
            match_part(&query, &lib, &tiles, &Builtin::new(), &params, 3).unwrap()
        };
        let (sum, min) = (run(ScalePooling::Sum), run(ScalePooling::Min));
        for (result, pooling) in [(&sum, ScalePooling::Sum), (&min, ScalePooling::Min)] {
            for c in &result.candidates {
                let expected = match pooling {
                    ScalePooling::Sum => c.scale_losses.iter().sum::<f64>(),
                    ScalePooling::Min => c.scale_losses.iter().copied().fold(f64::MAX, f64::min),
                };
                assert!((c.raw_loss - expected).abs() <= 1e-12, "{c:?}");
            }
        }
        let ratio = |result: &PartMatch| loss_of(result, "checker") / loss_of(result, "flat");
        assert_eq!(min.best().unwrap().material, "checker", "{min:#?}");
        assert!(
            ratio(&min) < ratio(&sum),
            "{} -> {}",
            ratio(&sum),
            ratio(&min)
        );
    }

    #[test]
    fn local_colour_is_the_window_mean_over_the_part() {
        let image = Planar::from_fn(
            3,
            40,
            30,
            |c, x, _| if x < 20 { 0.2 } else { 0.1 * c as f32 + 0.5 },
        );
        let mask = Planar::from_fn(
            1,
            40,
            30,
            |_, x, y| if x >= 20 && y < 15 { 1.0 } else { 0.0 },
        );
        let colour = local_colour(&image, &mask);
        // Next to the part's left edge the window also covers the 0.2 side,
        // which is off the part and must not count.
        for (x, y) in [(20, 3), (25, 14), (39, 0)] {
            for c in 0..3 {
                let v = colour.data[(c * 30 + y) * 40 + x];
                assert!(
                    (v - (0.1 * c as f32 + 0.5)).abs() < 1e-5,
                    "({x}, {y}) {c}: {v}"
                );
            }
        }
        // Far from the part the window is empty.
        assert_eq!(colour.data[(30 + 29) * 40], 0.0);
    }

    #[test]
    fn layer_normalisation_keeps_what_pixel_normalisation_drops() {
        // Two maps that differ only by a factor: the same direction at every
        // pixel, so the per-pixel normalised distance is zero, while the
        // per-layer one is the relative energy difference, (1 - 3)^2 / 1.
        let a = Planar::from_fn(4, 8, 8, |c, x, y| 0.1 + (c + x + 2 * y) as f32 * 0.01);
        let b = a.clone().map_data(|v| 3.0 * v);
        let ones = [Planar::from_fn(1, 8, 8, |_, _, _| 1.0)];
        let (a, b) = ([a], [b]);
        assert!(masked_distance(&a, &b, &ones, Normalisation::Pixel).unwrap() < 1e-9);
        let layer = masked_distance(&a, &b, &ones, Normalisation::Layer).unwrap();
        assert!((layer - 4.0).abs() < 1e-5, "{layer}");
        let plain = masked_distance(&a, &b, &ones, Normalisation::Plain).unwrap();
        let energy: f64 = a[0].data.iter().map(|&v| f64::from(v * v)).sum::<f64>() / 64.0;
        assert!((plain - 4.0 * energy).abs() < 1e-5 * plain, "{plain}");
    }

    #[test]
    fn the_masked_distance_only_sees_the_part() {
        let builtin = Builtin::new();
        let a = stripes(8.0, 0.0, [0.8, 0.3, 0.3])
            .crop(Rect {
                x: 0,
                y: 0,
                width: 48,
                height: 40,
            })
            .unwrap();
        let b = checker(8, [0.3, 0.3, 0.9])
            .crop(Rect {
                x: 0,
                y: 0,
                width: 48,
                height: 40,
            })
            .unwrap();
        let fa = builtin.features(&a).unwrap();
        let fb = builtin.features(&b).unwrap();
        let ones: Vec<Planar> = fa
            .iter()
            .map(|f| Planar::from_fn(1, f.width, f.height, |_, _, _| 1.0))
            .collect();
        // With the whole image as the part, it is eq. 1's normalised distance.
        let full = masked_distance(&fa, &fb, &ones, Normalisation::Pixel).unwrap();
        let plain = super::super::normalised_distance(&fa, &fb).unwrap();
        assert!((full - plain).abs() < 1e-6 * plain, "{full} vs {plain}");
        // With the left quarter of each map as the part, the rest of `b`'s maps can be anything.
        let left: Vec<Planar> = fa
            .iter()
            .map(|f| {
                Planar::from_fn(1, f.width, f.height, |_, x, _| {
                    if x < f.width / 4 { 1.0 } else { 0.0 }
                })
            })
            .collect();
        let scrambled: Vec<Planar> = fb
            .iter()
            .map(|f| {
                let mut g = f.clone();
                let (w, n) = (f.width, f.width * f.height);
                for (i, v) in g.data.iter_mut().enumerate() {
                    if (i % n) % w >= w / 4 {
                        *v = (i % 7) as f32;
                    }
                }
                g
            })
            .collect();
        let d1 = masked_distance(&fa, &fb, &left, Normalisation::Pixel).unwrap();
        let d2 = masked_distance(&fa, &scrambled, &left, Normalisation::Pixel).unwrap();
        assert!(d1 > 0.0 && (d1 - d2).abs() < 1e-9 * d1, "{d1} vs {d2}");
        assert!(masked_distance(&fa, &scrambled, &ones, Normalisation::Pixel).unwrap() > full);
        assert!(masked_distance(&fa, &fb, &left[..2], Normalisation::Pixel).is_err());
    }

    #[test]
    fn a_darker_reference_still_finds_its_material() {
        // The reference shows `bright` stripes at half their linear
        // exposure; `dim` has the darker colour but another texture. Without
        // exposure compensation the darker material is closer.
        let bright = Exemplar::new(
            "bright_stripes",
            "fabric",
            stripes(8.0, 0.0, [0.95, 0.9, 0.85]),
        );
        let dim_colour = [0.95f32, 0.9, 0.85].map(|c| srgb_encode(srgb_decode(c) / 2.0));
        let dim = Exemplar::new("dim_checker", "fabric", checker(32, dim_colour));
        let dark =
            stripes(8.0, 0.0, [0.95, 0.9, 0.85]).map_data(|v| srgb_encode(srgb_decode(v) / 2.0));
        let (img, mask) = reference(&dark, 256.0);
        let builtin = Builtin::new();
        let lib = [bright, dim];
        let cats = categories(&["fabric"]);
        let run = |exposure_range: f64| {
            let params = MatchParams {
                rectangles: 2,
                scales: vec![256],
                exposure_range,
                ..MatchParams::default()
            };
            let query = prepare_query(&img, &mask, &builtin, &params).unwrap();
            match_part(&query, &lib, &cats, &builtin, &params, 5).unwrap()
        };
        let on = run(DEFAULT_EXPOSURE_RANGE);
        assert_eq!(
            on.best().unwrap().material,
            "bright_stripes",
            "{:#?}",
            on.candidates
        );
        let off = run(1.0);
        assert_eq!(
            off.best().unwrap().material,
            "dim_checker",
            "{:#?}",
            off.candidates
        );
    }
}
