//! The two-stage fit of section 3.5: Adam over every part's normalised graph
//! parameters (kept in `[0, 1]`) and, in the second stage, the log RGB
//! intensities of the scene's lights, against references through the
//! differentiable scene renderer and the loss of [`super::loss`].
//!
//! One iteration: evaluate each fitted part's graph with its tape, pack the
//! maps into textures, shade every view with Jacobians, compare with the
//! references, run the renderer's adjoint into texel and light gradients,
//! the graphs' adjoints into parameter gradients, and step. Each part is
//! fitted in the one view `views.select` assigned it (appendix A.1): in a
//! view, only the parts assigned to it are shaded; every other pixel is the
//! reference's own, so it neither adds loss nor passes gradient. Parts that no
//! view shows keep their initial parameters.
//!
//! The fit returns the iterate of lowest total loss (the loss is measured
//! before each step, so the last step is never evaluated; the best iterate
//! is the honest result).

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::adam::{Adam, AdamConfig};
use super::loss::{
    LossTerms, LossWeights, Score, ViewTarget, coarse_pixel_l1, combine, part_scores, view_loss,
};
use super::placement::search_placements;
use super::prior::{self, PriorOptions};
use super::schedule::Schedule;
use crate::features::{FeatureError, FeatureExtractor};
use crate::material::graph::{Graph, MapGrads};
use crate::render::prepare::PreparedView;
use crate::render::scene_renderer::DisplayImage;
use crate::render::shade::{PartMaterial, ShadeGrads, shade};
use crate::render::texture::Texture;

/// Settings of a fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitOptions {
    /// Side of the material maps evaluated every iteration.
    pub map_size: usize,
    /// Stage 1: iterations over the materials alone.
    pub material_iters: usize,
    /// Stage 2: iterations over materials and lights.
    pub joint_iters: usize,
    /// Adam step size of the normalised material parameters.
    pub material_lr: f32,
    /// Adam step size of the log light intensities.
    pub light_lr: f32,
    /// Decay of both step sizes (the materials' over the whole fit, the
    /// lights' over stage 2).
    pub schedule: Schedule,
    pub adam: AdamConfig,
    /// lambda_1..4 of eq. 2.
    pub weights: LossWeights,
    /// Longest side of the masked crops of L_gram.
    pub gram_size: usize,
    /// Multipliers of each part's initial UV scale tried before the fit
    /// (see [`search_uv_scales`]); empty to keep the initial scales.
    pub uv_scale_factors: Vec<f32>,
    /// Of those, the best this many per part (scored with the graphs of a
    /// short fit at the initial scale) get short fits of their own against
    /// it; 0 decides by the scores with the initial graphs alone.
    pub uv_scale_trials: usize,
    /// Stage-1 iterations of each trial fit.
    pub uv_scale_trial_iters: usize,
    /// Adam step size of the normalised material parameters in trial fits.
    pub uv_scale_trial_lr: f32,
    /// A scale replaces the initial one only when its score is lower by at
    /// least this fraction.
    pub uv_scale_margin: f32,
    /// Stage 0: iterations over the lights alone, with the initial
    /// materials, before the UV-scale search and stage 1 (0: none).
    pub light_warmup_iters: usize,
    /// Blur of the coarse pixel term ([`coarse_pixel_l1`]) at the start of
    /// stage 1, as a Gaussian's standard deviation in units of the view's
    /// longer side; it shrinks linearly to nothing by the end of stage 1
    /// (0: no coarse term).
    pub coarse_sigma: f32,
    /// Weak priors toward the initial materials and lights (see
    /// [`super::prior`]).
    pub prior: PriorOptions,
    /// Whether the lights move in stage 1 too (their step size then decays
    /// over the whole fit; false: the paper's stage 1, lights held). The
    /// UV-scale trial fits hold them either way.
    pub stage1_lights: bool,
    /// Moves of each placement param tried either way at the start of
    /// stage 2 (see [`super::placement`]; 0: none).
    pub placement_steps: usize,
    /// Their size, in normalised units.
    pub placement_step: f32,
    /// Step size, as a fraction of `material_lr`, of a parameter whose
    /// effect one view cannot show (gloss, metalness, relief, a metal's
    /// colour; see [`super::visibility`]): a parameter moves at
    /// `held_step + (1 - held_step) * share` of the step, `share` being how
    /// much of its effect is diffuse colour. Below 1, metal parts (see
    /// [`super::visibility::is_metal`]) are also left as matched: not
    /// fitted, not searched for another scale or placement, and their
    /// pixels do not move the lights. 1 moves every parameter alike.
    pub held_step: f32,
    /// Whether the references' white balance and exposure are taken into
    /// the lights before the fit (see [`super::balance`]).
    pub white_balance: bool,
}

/// 60 + 60 iterations on 128^2 maps: a three-part chair at the default
/// working resolution fits in well under a minute on two cores, and the loss
/// has flattened by then. Trial fits of the initial scale and of two others
/// take twenty iterations each at twice the step size, with the schedule's
/// decay about 0.2 in all: twice the recovery check's perturbation of a
/// tenth of each parameter's range, so that a trial can settle a start that
/// far off (ten steps of 0.01 could not; the scale whose texture settled
/// faster then won). They add half to the fit's iterations; a 5% margin
/// keeps the matched scale against candidates that only tie it. Stage 0
/// and the coarse term are off (see [`fit`] for what they trade; 20
/// iterations and a blur of 1/32 of the view, 8 pixels at 256^2, are the
/// settings measured). A step of 0.01 in normalised units is a percent of
/// each parameter's range. Lights move from the first iteration, at 0.015
/// in log units (1.5% of intensity a step, up to about a factor of 3 over
/// the fit), under their prior (see [`fit`]): fast enough to take a cast of
/// the recovery check's size (0.17 in log intensity) in stage 1, slow
/// enough that a wrong material does not go into them first (at 0.1, the
/// step of the paper's stage 2 measured before, it did: see the report of
/// issue 5). Placements are tried a percent of their range apart (about a
/// texel of a 128^2 map for a board a tile long), up to 0.12 either way:
/// past the recovery check's perturbation of a tenth of the range.
impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            map_size: 128,
            material_iters: 60,
            joint_iters: 60,
            material_lr: 0.01,
            light_lr: 0.015,
            schedule: Schedule::default(),
            adam: AdamConfig::default(),
            weights: LossWeights::default(),
            gram_size: super::loss::DEFAULT_GRAM_SIZE,
            uv_scale_factors: DEFAULT_UV_SCALE_FACTORS.to_vec(),
            uv_scale_trials: 2,
            uv_scale_trial_iters: 20,
            uv_scale_trial_lr: 0.02,
            uv_scale_margin: 0.05,
            light_warmup_iters: 0,
            coarse_sigma: 0.0,
            prior: PriorOptions::default(),
            stage1_lights: true,
            placement_steps: 12,
            placement_step: 0.01,
            held_step: 0.0,
            white_balance: true,
        }
    }
}

impl FitOptions {
    /// The fit for references rendered in the fit's own room (`eval
    /// recover`): there gloss, relief and metals show as the fit renders
    /// them, so every parameter moves alike and no white balance comes
    /// first; the default is for references lit by lights the room does not
    /// know (a diffusion model's, a photograph's, the synthetic backend's).
    pub fn known_room() -> Self {
        FitOptions {
            held_step: 1.0,
            white_balance: false,
            ..Self::default()
        }
    }

    /// The placement search's `(steps, step, map_size)` (see
    /// [`search_placements`]; no steps: no search).
    fn placement_grid(&self) -> (usize, f32, usize) {
        (self.placement_steps, self.placement_step, self.map_size)
    }
}

/// Half-octave steps over four octaves around the initial scale: the
/// matching stage's scale is a coarse estimate (three scales an octave
/// apart, read through a footprint), and a periodic texture's scale has no
/// wide basin for gradients to find, so the fit first picks the best of these.
pub const DEFAULT_UV_SCALE_FACTORS: [f32; 9] = [
    0.25,
    std::f32::consts::FRAC_1_SQRT_2 * 0.5,
    0.5,
    std::f32::consts::FRAC_1_SQRT_2,
    1.0,
    std::f32::consts::SQRT_2,
    2.0,
    std::f32::consts::SQRT_2 * 2.0,
    4.0,
];

/// A part as the fit sees it.
#[derive(Debug, Clone)]
pub struct FitPart {
    /// Its initial graph (and, after the fit, the fitted one).
    pub graph: Graph,
    /// Tiles of the material per unit of UV.
    pub uv_scale: f32,
    /// The index (into the fit's views) of the one view it is fitted in.
    pub view: Option<usize>,
}

/// A view as the fit sees it: its rays and what it is compared with.
pub struct FitView {
    pub view: PreparedView,
    pub target: ViewTarget,
}

/// The loss of every iteration, per term.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LossCurve {
    pub total: Vec<f64>,
    pub resized: Vec<f64>,
    pub pixel: Vec<f64>,
    pub stat: Vec<f64>,
    pub gram: Vec<f64>,
    pub prior: Vec<f64>,
}

impl LossCurve {
    fn push(&mut self, t: &LossTerms) {
        self.total.push(t.total);
        self.resized.push(t.resized);
        self.pixel.push(t.pixel);
        self.stat.push(t.stat);
        self.gram.push(t.gram);
        self.prior.push(t.prior);
    }
}

/// Where an iteration's time goes.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FitTimings {
    /// Graph evaluation with tapes and texture packing.
    pub materials: Duration,
    /// Shading with Jacobians.
    pub shading: Duration,
    /// Losses and their gradients (the CNN included).
    pub losses: Duration,
    /// The renderer's and the graphs' adjoints.
    pub backward: Duration,
    pub iterations: usize,
}

/// What a fit found.
#[derive(Debug, Clone)]
pub struct FitResult {
    /// The fitted graphs, one per part.
    pub graphs: Vec<Graph>,
    /// The fitted light radiances.
    pub radiance: Vec<[f32; 3]>,
    /// The UV scale of each part (after [`search_uv_scales`]).
    pub uv_scales: Vec<f32>,
    pub curve: LossCurve,
    /// The iteration whose parameters were kept, and its loss.
    pub best_iteration: usize,
    pub best: LossTerms,
    pub timings: FitTimings,
}

/// Why a fit cannot run.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("part {part} is assigned view {view}, but the fit has {views} views")]
    NoSuchView {
        part: usize,
        view: usize,
        views: usize,
    },
    #[error("{lights} light intensities given for a scene of {expected} lights")]
    Lights { lights: usize, expected: usize },
    #[error("feature extractor: {0}")]
    Features(#[from] FeatureError),
    #[error("part {part}: {reason}")]
    Graph { part: usize, reason: String },
}

/// The [`part_scores`] of every part rendered with `textures` at `scales`
/// in its own view (infinite for parts no view shows).
#[allow(clippy::too_many_arguments)]
pub(super) fn score_parts(
    views: &[FitView],
    parts: &[FitPart],
    textures: &[Texture],
    scales: &[f32],
    radiance: &[[f32; 3]],
    extractor: &dyn FeatureExtractor,
    weights: &LossWeights,
    score: Score,
) -> Result<Vec<f64>, FitError> {
    let mut scores = vec![f64::INFINITY; parts.len()];
    let materials: Vec<PartMaterial<'_>> = textures
        .iter()
        .zip(scales)
        .map(|(texture, &uv_scale)| PartMaterial { texture, uv_scale })
        .collect();
    for (v, fv) in views.iter().enumerate() {
        let active: Vec<bool> = parts.iter().map(|p| p.view == Some(v)).collect();
        let shaded = shade(&fv.view, &materials, radiance, Some(&active), false);
        let mut img = fv.target.reference.clone();
        shaded.write_display(&fv.view, &mut img.data);
        for (part, score) in part_scores(&img, &fv.target, extractor, weights, score)? {
            scores[part] = score;
        }
    }
    Ok(scores)
}

/// Sets each fitted part's graph params from its slice of `flat`.
fn load_params(
    graphs: &mut [Graph],
    fitted: &[usize],
    ranges: &[std::ops::Range<usize>],
    flat: &[f32],
) -> Result<(), FitError> {
    for (&p, range) in fitted.iter().zip(ranges) {
        graphs[p]
            .set_params(&flat[range.clone()])
            .map_err(|e| FitError::Graph {
                part: p,
                reason: e.to_string(),
            })?;
    }
    Ok(())
}

/// The logarithms of RGB light intensities (floored at `1e-8`): the
/// inverse of [`lights_from_log`].
fn log_from_lights(radiance: &[[f32; 3]]) -> Vec<f32> {
    radiance
        .iter()
        .flat_map(|r| r.map(|v| v.max(1e-8).ln()))
        .collect()
}

/// RGB light intensities from their logarithms (what Adam moves).
fn lights_from_log(log_light: &[f32]) -> Vec<[f32; 3]> {
    log_light
        .chunks(3)
        .map(|c| [c[0].exp(), c[1].exp(), c[2].exp()])
        .collect()
}

/// The UV scale of every part, refined from `parts[p].uv_scale`.
///
/// A periodic texture's scale has no wide basin for gradients, so scales are
/// compared, not descended. Scores at the start also measure how far the
/// colours are from the reference (wrong lights, perturbed parameters),
/// which can favour a wrong scale whose texture averages out closer to the
/// mean; so the initial scale first gets a short materials-only fit (the
/// colours settle), every `uv_scale * f` of the factors is scored
/// ([`part_scores`] in the part's view) with those fitted graphs, and the
/// best [`FitOptions::uv_scale_trials`] per part get a short fit of their
/// own, then their pattern's placement (see [`super::placement`]). A scale
/// replaces the initial one only when its score after its fit beats the
/// initial scale's by [`FitOptions::uv_scale_margin`].
///
/// Every score here is of the pattern alone ([`Score::Pattern`]): each
/// part's mean colour is moved to the reference's before comparing. The
/// mean is not the scale's to decide (the mip pyramid keeps a texture's
/// mean at any scale, and the full fit settles it), but short trials settle
/// it at different speeds at different scales: on the real table's painted
/// legs, a dense board pattern four times too fine took the paint's colour
/// faster than the true scale, and won by it. Without
/// trials, the scores with the initial graphs decide. Parts no view shows
/// keep theirs.
pub fn search_uv_scales(
    views: &[FitView],
    parts: &[FitPart],
    radiance: &[[f32; 3]],
    extractor: &dyn FeatureExtractor,
    options: &FitOptions,
) -> Result<Vec<f32>, FitError> {
    let initial: Vec<f32> = parts.iter().map(|p| p.uv_scale).collect();
    let factors: Vec<f32> = options
        .uv_scale_factors
        .iter()
        .copied()
        .filter(|&f| f.is_finite() && f > 0.0 && f != 1.0)
        .collect();
    if factors.is_empty() || views.is_empty() {
        return Ok(initial);
    }
    let evaluate = |graphs: &mut dyn Iterator<Item = &Graph>| -> Vec<Texture> {
        graphs
            .map(|g| Texture::from_maps(&g.evaluate(options.map_size)))
            .collect()
    };
    let score = |scales: &[f32], textures: &[Texture]| {
        score_parts(
            views,
            parts,
            textures,
            scales,
            radiance,
            extractor,
            &options.weights,
            Score::Pattern,
        )
    };
    let trial_options = FitOptions {
        material_iters: options.uv_scale_trial_iters,
        material_lr: options.uv_scale_trial_lr,
        joint_iters: 0,
        uv_scale_factors: Vec::new(),
        light_warmup_iters: 0,
        // Trial fits are scored under `radiance`, so they hold it.
        stage1_lights: false,
        white_balance: false,
        ..options.clone()
    };
    let trials_on = options.uv_scale_trials > 0 && options.uv_scale_trial_iters > 0;
    // A short fit of every part at its scale in `scales` at once (the parts'
    // materials-only losses are independent of each other): the fitted
    // textures and their scores.
    let trial = |scales: &[f32]| -> Result<(Vec<Texture>, Vec<f64>), FitError> {
        let trial_parts: Vec<FitPart> = parts
            .iter()
            .zip(scales)
            .map(|(p, &uv_scale)| FitPart {
                uv_scale,
                ..p.clone()
            })
            .collect();
        let mut graphs = fit(
            views,
            &trial_parts,
            radiance,
            extractor,
            &trial_options,
            |_, _| true,
        )?
        .graphs;
        // Each candidate with its pattern in its best place: a pattern of
        // sparse features (a board's joints) misplaced at the right scale
        // scores worse than one twice as dense, which has a joint wherever
        // the reference has one.
        search_placements(
            views,
            &trial_parts,
            &mut graphs,
            scales,
            radiance,
            extractor,
            &options.weights,
            options.placement_grid(),
        )?;
        let textures = evaluate(&mut graphs.iter());
        let scores = score(scales, &textures)?;
        Ok((textures, scores))
    };
    let (base, base_scores) = if trials_on {
        trial(&initial)?
    } else {
        let textures = evaluate(&mut parts.iter().map(|p| &p.graph));
        let scores = score(&initial, &textures)?;
        (textures, scores)
    };
    // Per part, (scale, score), the initial scale first.
    let mut scored: Vec<Vec<(f32, f64)>> = initial
        .iter()
        .zip(&base_scores)
        .map(|(&s, &v)| vec![(s, v)])
        .collect();
    for &f in &factors {
        let scales: Vec<f32> = initial.iter().map(|s| s * f).collect();
        for (p, v) in score(&scales, &base)?.into_iter().enumerate() {
            scored[p].push((scales[p], v));
        }
    }
    let margin = f64::from(options.uv_scale_margin.clamp(0.0, 1.0));
    let pick = |scored: &[(f32, f64)]| {
        let (s0, v0) = scored[0];
        scored[1..]
            .iter()
            .filter(|c| c.1 < v0 * (1.0 - margin))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(s0, |c| c.0)
    };
    if !trials_on {
        return Ok(scored.iter().map(|c| pick(c)).collect());
    }
    let shortlists: Vec<Vec<f32>> = scored
        .iter()
        .map(|c| {
            let mut others = c[1..].to_vec();
            others.sort_by(|a, b| a.1.total_cmp(&b.1));
            others
                .iter()
                .take(options.uv_scale_trials)
                .map(|o| o.0)
                .collect()
        })
        .collect();
    let mut decided: Vec<Vec<(f32, f64)>> = scored.iter().map(|c| vec![c[0]]).collect();
    for r in 0..options.uv_scale_trials {
        let scales: Vec<f32> = shortlists
            .iter()
            .zip(&initial)
            .map(|(l, &s)| l.get(r).copied().unwrap_or(s))
            .collect();
        let (_, scores) = trial(&scales)?;
        for (p, v) in scores.into_iter().enumerate() {
            if r < shortlists[p].len() {
                decided[p].push((scales[p], v));
            }
        }
    }
    Ok(decided.iter().map(|t| pick(t)).collect())
}

/// Runs the fit; `progress(iteration, terms)` is called every iteration and
/// stops the fit early (keeping the best iterate so far) by returning `false`.
///
/// The objective is eq. 2 plus the weak priors of [`super::prior`], so the
/// fit is a MAP estimate. A per-channel scale of every light and its
/// inverse on every albedo render alike (up to the weak white specular of
/// dielectrics), so the images cannot say how a colour cast splits between
/// lights and materials; if the materials went first with the lights held
/// (the paper's stage 1), each part's albedo would take the whole cast, and
/// a near-white part would show it under any other light. So, by default,
/// the lights move in stage 1 too ([`FitOptions::stage1_lights`]): a cast
/// on every part is cheaper in the lights' prior than in every part's,
/// while one part's own colour stays its own, being cheaper there. Their
/// steps are small ([`FitOptions::light_lr`]), because a start from a wrong
/// material is explained faster by the lights (one step moves every pixel
/// of a part) than by the material, and lights that took one part's colour
/// then tint every other part. At the start of
/// stage 2 the placement params are chosen by trial (see
/// [`super::placement`]), with the materials and lights of stage 1.
///
/// Two aids are off by default. Before the paper's two stages,
/// [`FitOptions::light_warmup_iters`] fit the lights alone to the references
/// with the initial materials (stage 0): when the initial material is a
/// wrong one (another of its category), that turns the difference into
/// wrong lights, which every other part then sees.
///
/// With [`FitOptions::coarse_sigma`], stage 1's pixel-term gradient also
/// gets a coarse copy of it ([`coarse_pixel_l1`], its blur fading out over
/// the stage), so that thin features have a basin to find their places in;
/// the recorded loss (and so the choice of the best iterate) is always eq.
/// 2's. On the recovery check it placed painted boards' joints in some runs
/// and not in others of nearly the same settings, so it is not on either.
pub fn fit(
    views: &[FitView],
    parts: &[FitPart],
    initial_radiance: &[[f32; 3]],
    extractor: &dyn FeatureExtractor,
    options: &FitOptions,
    mut progress: impl FnMut(usize, &LossTerms) -> bool,
) -> Result<FitResult, FitError> {
    fit_dyn(
        views,
        parts,
        initial_radiance,
        extractor,
        options,
        &mut progress,
    )
}

/// [`fit`], not generic (it calls itself for stage 0).
fn fit_dyn(
    views: &[FitView],
    parts: &[FitPart],
    initial_radiance: &[[f32; 3]],
    extractor: &dyn FeatureExtractor,
    options: &FitOptions,
    progress: &mut dyn FnMut(usize, &LossTerms) -> bool,
) -> Result<FitResult, FitError> {
    for (p, part) in parts.iter().enumerate() {
        if let Some(v) = part.view.filter(|&v| v >= views.len()) {
            return Err(FitError::NoSuchView {
                part: p,
                view: v,
                views: views.len(),
            });
        }
    }
    if let Some(v) = views
        .first()
        .filter(|v| v.view.lights != initial_radiance.len())
    {
        return Err(FitError::Lights {
            lights: initial_radiance.len(),
            expected: v.view.lights,
        });
    }
    // With the visibility rule on, metal parts are left as matched (see
    // [`super::visibility::is_metal`]).
    let metal_parts: Vec<bool> = if options.held_step < 1.0 {
        parts
            .iter()
            .map(|p| super::visibility::is_metal(&p.graph))
            .collect()
    } else {
        vec![false; parts.len()]
    };
    let balanced;
    let initial_radiance = match options
        .white_balance
        .then(|| {
            let textures: Vec<Texture> = parts
                .iter()
                .map(|p| Texture::from_maps(&p.graph.evaluate(options.map_size)))
                .collect();
            let scales: Vec<f32> = parts.iter().map(|p| p.uv_scale).collect();
            super::balance::white_balance(
                views,
                parts,
                &textures,
                &scales,
                initial_radiance,
                &metal_parts,
            )
        })
        .flatten()
    {
        Some(gain) => {
            balanced = initial_radiance
                .iter()
                .map(|r| [r[0] * gain[0], r[1] * gain[1], r[2] * gain[2]])
                .collect::<Vec<_>>();
            &balanced[..]
        }
        None => initial_radiance,
    };
    // The lights' prior is centred on the balanced room's, before any stage 0.
    let room_log = log_from_lights(initial_radiance);
    let warmed;
    let initial_radiance =
        if options.light_warmup_iters > 0 && options.material_iters + options.joint_iters > 0 {
            let warmup = FitOptions {
                material_iters: 0,
                joint_iters: options.light_warmup_iters,
                material_lr: 0.0,
                uv_scale_factors: Vec::new(),
                light_warmup_iters: 0,
                coarse_sigma: 0.0,
                placement_steps: 0,
                white_balance: false,
                ..options.clone()
            };
            warmed = fit_dyn(
                views,
                parts,
                initial_radiance,
                extractor,
                &warmup,
                &mut |_, _| true,
            )?
            .radiance;
            &warmed[..]
        } else {
            initial_radiance
        };
    // A metal part is not fitted at all, so that neither its parameters,
    // its scale and placement nor the lights chase its reflections; it
    // keeps its matched material.
    let unblind: Vec<FitPart>;
    let parts = if metal_parts.iter().any(|b| *b) {
        unblind = parts
            .iter()
            .zip(&metal_parts)
            .map(|(p, &blind)| FitPart {
                view: if blind { None } else { p.view },
                ..p.clone()
            })
            .collect();
        &unblind[..]
    } else {
        parts
    };
    let uv_scales = search_uv_scales(views, parts, initial_radiance, extractor, options)?;
    let fitted: Vec<usize> = (0..parts.len())
        .filter(|&p| parts[p].view.is_some())
        .collect();
    let mut graphs: Vec<Graph> = parts.iter().map(|p| p.graph.clone()).collect();
    // All fitted parts' params in one vector for Adam; part `fitted[k]`
    // owns `flat[ranges[k]]`.
    let mut flat: Vec<f32> = Vec::new();
    let ranges: Vec<std::ops::Range<usize>> = fitted
        .iter()
        .map(|&p| {
            let start = flat.len();
            flat.extend(graphs[p].params());
            start..flat.len()
        })
        .collect();
    let total_params = flat.len();
    let mut start_params = flat.clone();
    let held = options.held_step.clamp(0.0, 1.0);
    let step_scales: Option<Vec<f32>> = (held < 1.0).then(|| {
        fitted
            .iter()
            .flat_map(|&p| super::visibility::diffuse_shares(&parts[p].graph))
            .map(|share| held + (1.0 - held) * share)
            .collect()
    });
    let mut log_light = log_from_lights(initial_radiance);
    let mut adam_m = Adam::new(total_params, options.adam);
    let mut adam_l = Adam::new(log_light.len(), options.adam);
    let active: Vec<Vec<bool>> = (0..views.len())
        .map(|v| parts.iter().map(|p| p.view == Some(v)).collect())
        .collect();
    let pairs: usize = views.iter().map(|v| v.target.masks.len()).sum();
    // Flat textures stand in for parts that are not fitted in any view.
    let blank = Texture::from_maps(&crate::render::texture::flat_maps(1, [0.5; 3], 0.5, 0.0));
    let iters = options.material_iters + options.joint_iters;
    let mut curve = LossCurve::default();
    let mut timings = FitTimings::default();
    let mut best = (
        usize::MAX,
        LossTerms {
            total: f64::INFINITY,
            ..Default::default()
        },
    );
    let mut best_params = flat.clone();
    let mut best_light = log_light.clone();
    for it in 0..iters.max(1) {
        load_params(&mut graphs, &fitted, &ranges, &flat)?;
        if it == options.material_iters && it > 0 && options.material_lr != 0.0 {
            let moved = search_placements(
                views,
                parts,
                &mut graphs,
                &uv_scales,
                &lights_from_log(&log_light),
                extractor,
                &options.weights,
                options.placement_grid(),
            )?;
            for (k, &p) in fitted.iter().enumerate() {
                let values = graphs[p].params();
                for &i in &moved[p] {
                    let j = ranges[k].start + i;
                    flat[j] = values[i];
                    start_params[j] = values[i];
                    adam_m.reset(j);
                }
            }
        }
        let t0 = Instant::now();
        let evaluated: Vec<Option<(Texture, crate::material::graph::Tape)>> = (0..parts.len())
            .map(|p| {
                parts[p].view.map(|_| {
                    let (maps, tape) = graphs[p].evaluate_with_tape(options.map_size);
                    (Texture::from_maps(&maps), tape)
                })
            })
            .collect();
        let materials: Vec<PartMaterial<'_>> = evaluated
            .iter()
            .zip(&uv_scales)
            .map(|(e, &uv_scale)| PartMaterial {
                texture: e.as_ref().map_or(&blank, |(t, _)| t),
                uv_scale,
            })
            .collect();
        let radiance = lights_from_log(&log_light);
        let t1 = Instant::now();
        let shaded: Vec<_> = views
            .iter()
            .zip(&active)
            .map(|(v, a)| shade(&v.view, &materials, &radiance, Some(a), true))
            .collect();
        let renders: Vec<DisplayImage> = views
            .iter()
            .zip(&shaded)
            .map(|(v, s)| {
                let mut img = v.target.reference.clone();
                s.write_display(&v.view, &mut img.data);
                img
            })
            .collect();
        let t2 = Instant::now();
        let with_gram = options.weights.gram != 0.0;
        let mut losses = views
            .iter()
            .zip(&renders)
            .map(|(v, r)| view_loss(r, &v.target, extractor, with_gram))
            .collect::<Result<Vec<_>, _>>()?;
        if it < options.material_iters && options.coarse_sigma > 0.0 {
            let fade = 1.0 - it as f32 / options.material_iters as f32;
            for ((v, r), l) in views.iter().zip(&renders).zip(&mut losses) {
                let sigma = options.coarse_sigma * fade * r.width.max(r.height) as f32;
                // Below half a pixel the blur is the plain term again.
                if sigma >= 0.5 {
                    coarse_pixel_l1(
                        r,
                        &v.target.reference,
                        &v.target.masks,
                        sigma,
                        &mut l.d_pixel,
                    );
                }
            }
        }
        let (mut terms, d_images) = combine(&losses, pairs, &options.weights);
        let mut g_flat = vec![0.0f32; total_params];
        let mut g_prior_light = vec![0.0f32; log_light.len()];
        terms.prior = prior::gaussian(
            &flat,
            &start_params,
            options.prior.material_sigma,
            options.prior.weight,
            &mut g_flat,
        ) + prior::lights(&log_light, &room_log, &options.prior, &mut g_prior_light);
        terms.total += terms.prior;
        let t3 = Instant::now();
        timings.materials += t1 - t0;
        timings.shading += t2 - t1;
        timings.losses += t3 - t2;
        timings.iterations += 1;
        curve.push(&terms);
        let go_on = progress(it, &terms);
        if terms.total < best.1.total {
            best = (it, terms);
            best_params.copy_from_slice(&flat);
            best_light.copy_from_slice(&log_light);
        }
        if !go_on || (it + 1 >= iters.max(1) && iters > 0) {
            // The last step's result would never be measured.
            break;
        }
        let mut grads = ShadeGrads {
            textures: vec![Vec::new(); parts.len()],
            lights: vec![[0.0; 3]; radiance.len()],
        };
        for ((v, s), d) in views.iter().zip(&shaded).zip(&d_images) {
            grads.add(s.backward(&v.view, &materials, d));
        }
        // With the materials held (stage 0), their adjoints are not needed.
        let fitted_materials = if options.material_lr != 0.0 {
            &fitted[..]
        } else {
            &[]
        };
        for (k, &p) in fitted_materials.iter().enumerate() {
            let (texture, tape) = evaluated[p].as_ref().expect("fitted parts are evaluated");
            let buf = std::mem::take(&mut grads.textures[p]);
            let map_grads = if buf.is_empty() {
                MapGrads::zeros(texture.size())
            } else {
                texture.grads_to_maps(buf)
            };
            let g = graphs[p].backward(tape, &map_grads);
            for (a, b) in g_flat[ranges[k].clone()].iter_mut().zip(&g) {
                *a += b;
            }
        }
        timings.backward += t3.elapsed();
        let lr = options.material_lr * options.schedule.factor(it, iters);
        adam_m.step_scaled(
            &mut flat,
            &g_flat,
            lr,
            step_scales.as_deref(),
            Some((0.0, 1.0)),
        );
        if it >= options.material_iters || options.stage1_lights {
            // d/d log I = I d/dI.
            let g_log: Vec<f32> = grads
                .lights
                .iter()
                .zip(&radiance)
                .flat_map(|(g, r)| [0, 1, 2].map(|c| (g[c] * f64::from(r[c])) as f32))
                .zip(&g_prior_light)
                .map(|(g, p)| g + p)
                .collect();
            let (i, n) = if options.stage1_lights {
                (it, iters)
            } else {
                (it - options.material_iters, options.joint_iters)
            };
            let lr = options.light_lr * options.schedule.factor(i, n);
            adam_l.step(&mut log_light, &g_log, lr, Some((-20.0, 20.0)));
        }
    }
    load_params(&mut graphs, &fitted, &ranges, &best_params)?;
    Ok(FitResult {
        graphs,
        radiance: lights_from_log(&best_light),
        uv_scales,
        curve,
        best_iteration: best.0,
        best: best.1,
        timings,
    })
}
