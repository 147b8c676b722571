//! How well matching finds library materials: a self-contained benchmark over
//! the whole procedural library, with an oracle agent.
//!
//! For every material (the ground truth) a reference is made the way the
//! synthetic diffusion backend disagrees with the exemplars: the material's
//! maps shaded like the exemplars but under another light (up to 15 degrees
//! off the camera axis, another intensity and tint, and without the
//! exemplar's fall-off and hot spot), shown at a random texture scale between
//! 128 and 512 exemplar pixels across the part, slightly warped, in an
//! elliptical part on a background of another material. The oracle agent
//! answers the true category first, then the next most likely categories of
//! the `mock` heuristic (a real agent lists a few plausible ones). The report
//! gives the fraction of parts whose best match is the true material (top-1)
//! and whose true material is among the three best (top-3).
//!
//! It measures matching alone, not the mesh renders of the full pipeline; the
//! `materials.match` stage reports the same on full synthetic runs.

use super::FeatureExtractor;
use super::matching::{Exemplar, MatchError, MatchParams, match_part, prepare_query};
use crate::imaging::{Mask, Planar};
use crate::material::graph::Maps;
use crate::material::library::Library;
use crate::render::exemplar::{ExemplarLight, render_exemplar};
use crate::services::mock_agent::{ImageStats, rank_heuristic};
use crate::util::{Rng, derive_seed};
use rayon::prelude::*;
use serde::Serialize;

/// Parameters of the benchmark.
#[derive(Debug, Clone)]
pub struct AccuracyParams {
    /// Side of exemplars (and of each material's evaluated maps), in pixels.
    pub exemplar_size: usize,
    /// Side of each reference image, in pixels.
    pub reference_size: u32,
    /// Categories the oracle answers (the true one first).
    pub answered_categories: usize,
    /// Matching parameters.
    pub matching: MatchParams,
    /// Seed of the references and the rectangles.
    pub seed: u64,
    /// Only these categories (empty: all).
    pub categories: Vec<String>,
    /// Write each case's reference beside its exemplar here (for looking at).
    pub dump: Option<std::path::PathBuf>,
}

impl Default for AccuracyParams {
    fn default() -> Self {
        Self {
            exemplar_size: 512,
            reference_size: 384,
            answered_categories: 3,
            matching: MatchParams::default(),
            seed: 1,
            categories: Vec::new(),
            dump: None,
        }
    }
}

/// One case of the benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyCase {
    /// The true material.
    pub truth: String,
    /// Its category.
    pub category: String,
    /// The best three matches, best first.
    pub best: Vec<String>,
    /// The texture scale the reference was made at (exemplar pixels per box side).
    pub true_scale: f64,
    /// The scale the match chose.
    pub matched_scale: u32,
}

/// The benchmark's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyReport {
    /// The extractor's identity.
    pub features: String,
    /// Every case.
    pub cases: Vec<AccuracyCase>,
    /// Fraction with the true material first.
    pub top1: f64,
    /// Fraction with the true material among the best three.
    pub top3: f64,
    /// Fraction whose best match has the true category.
    pub category_top1: f64,
}

fn to_planar(image: &crate::material::image::Image) -> Planar {
    Planar::from_fn(3, image.n, image.n, |c, x, y| {
        image.at(x, y, c.min(image.c - 1))
    })
}

/// The reference of one case and its part mask.
fn reference(
    truth: &Maps,
    background: &Planar,
    size: u32,
    scale: f64,
    rng: &mut Rng,
) -> (image::RgbImage, Mask) {
    // The exemplars' own set-up with the light moved off the camera (up to
    // about 11 degrees) and another intensity.
    let angle = rng.range_f32(0.0, std::f32::consts::TAU);
    let off = rng.range_f32(0.0, 5.0);
    let light = ExemplarLight {
        light_position: [
            off * angle.cos(),
            off * angle.sin(),
            ExemplarLight::default().camera_height,
        ],
        intensity: [rng.range_f32(2500.0, 4300.0); 3],
        ..ExemplarLight::default()
    };
    let lit = to_planar(&render_exemplar(truth, &light));
    let tint = [
        rng.range_f32(0.9, 1.1),
        rng.range_f32(0.9, 1.1),
        rng.range_f32(0.9, 1.1),
    ];
    let s = size as f32;
    let (cx, cy) = (s * rng.range_f32(0.4, 0.6), s * rng.range_f32(0.4, 0.6));
    let (rx, ry) = (s * rng.range_f32(0.22, 0.35), s * rng.range_f32(0.22, 0.35));
    let inside = |x: f32, y: f32| ((x - cx) / rx).powi(2) + ((y - cy) / ry).powi(2) <= 1.0;
    // Exemplar pixels per reference pixel, so that the box's longer side spans `scale`.
    let f = scale as f32 / (2.0 * rx.max(ry));
    // The lit render is not stationary (fall-off, highlight), so the texture
    // window stays inside it rather than wrapping.
    let span = (f * 2.0 * rx.max(ry) + 8.0).min(lit.width as f32);
    let (ox, oy) = (
        rng.range_f32(0.0, lit.width as f32 - span + 1.0),
        rng.range_f32(0.0, lit.height as f32 - span + 1.0),
    );
    let (wa, wp) = (rng.range_f32(1.0, 3.0), rng.range_f32(0.01, 0.03));
    let n = lit.width as f32;
    let mask = Mask::from_fn(size, size, |x, y| {
        image::Luma([if inside(x as f32 + 0.5, y as f32 + 0.5) {
            255
        } else {
            0
        }])
    });
    let img = Planar::from_fn(3, size as usize, size as usize, |c, x, y| {
        let (x, y) = (x as f32, y as f32);
        if inside(x + 0.5, y + 0.5) {
            // A smooth warp, as generated images bend the texture.
            let (wx, wy) = (x + wa * (y * wp).sin(), y + wa * (x * wp).cos());
            let r = rx.max(ry);
            let tx = (ox + (wx - cx + r) * f).clamp(0.0, n - 1.0) as u32;
            let ty = (oy + (wy - cy + r) * f).clamp(0.0, n - 1.0) as u32;
            (lit.get(c, tx, ty) * tint[c]).clamp(0.0, 1.0)
        } else {
            background.get(
                c,
                x as u32 % background.width as u32,
                y as u32 % background.height as u32,
            )
        }
    });
    (img.to_rgb(), mask)
}

/// Runs the benchmark over `library` with `extractor`.
pub fn library_accuracy(
    library: &Library,
    extractor: &dyn FeatureExtractor,
    params: &AccuracyParams,
) -> Result<AccuracyReport, MatchError> {
    let entries: Vec<_> = library
        .materials()
        .iter()
        .filter(|e| {
            params.categories.is_empty() || params.categories.contains(&e.graph.meta.category)
        })
        .collect();
    let maps: Vec<Maps> = entries
        .par_iter()
        .map(|e| e.graph.evaluate(params.exemplar_size))
        .collect();
    let exemplars: Vec<Exemplar> = entries
        .iter()
        .zip(&maps)
        .map(|(e, m)| {
            let image = to_planar(&render_exemplar(m, &ExemplarLight::default()));
            Exemplar::new(
                e.graph.meta.name.clone(),
                e.graph.meta.category.clone(),
                image,
            )
        })
        .collect();
    let categories: Vec<String> = library.categories().to_vec();
    let mut cases = Vec::with_capacity(entries.len());
    for (i, truth) in exemplars.iter().enumerate() {
        let mut rng = Rng::new(derive_seed(&[
            &params.seed.to_le_bytes(),
            truth.material.as_bytes(),
        ]));
        let scale = f64::from(rng.range_f32(128.0, 512.0));
        let background = exemplars
            [(i + 1 + rng.below(exemplars.len() as u64 - 1) as usize) % exemplars.len()]
        .image();
        let (img, mask) = reference(&maps[i], background, params.reference_size, scale, &mut rng);
        let heuristic = rank_heuristic(ImageStats::of(&img, &mask).as_ref(), &categories);
        let answer: Vec<String> = std::iter::once(truth.category.clone())
            .chain(heuristic.into_iter().filter(|c| *c != truth.category))
            .take(params.answered_categories.max(1))
            .collect();
        if let Some(dir) = &params.dump {
            let side = crate::imaging::hconcat(&img, &truth.image().to_rgb());
            // Looking at the cases is a convenience; a failed write does not stop the benchmark.
            let _ = std::fs::create_dir_all(dir)
                .map(|_| side.save(dir.join(format!("{}.png", truth.material))));
        }
        let query = prepare_query(&img, &mask, extractor, &params.matching)?;
        let result = match_part(
            &query,
            &exemplars,
            &answer,
            extractor,
            &params.matching,
            rng.next_u64(),
        )?;
        let best: Vec<String> = result
            .candidates
            .iter()
            .take(3)
            .map(|c| c.material.clone())
            .collect();
        cases.push(AccuracyCase {
            truth: truth.material.clone(),
            category: truth.category.clone(),
            matched_scale: result.best().map_or(0, |b| b.best_scale),
            best,
            true_scale: scale,
        });
    }
    let n = cases.len().max(1) as f64;
    let count =
        |f: &dyn Fn(&AccuracyCase) -> bool| cases.iter().filter(|c| f(c)).count() as f64 / n;
    let top1 = count(&|c| c.best.first() == Some(&c.truth));
    let top3 = count(&|c| c.best.contains(&c.truth));
    let category_top1 = count(&|c| {
        c.best
            .first()
            .and_then(|m| exemplars.iter().find(|e| &e.material == m))
            .is_some_and(|e| e.category == c.category)
    });
    Ok(AccuracyReport {
        features: extractor.id().to_string(),
        cases,
        top1,
        top3,
        category_top1,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Builtin;

    #[test]
    fn a_small_library_is_matched_well() {
        let library = Library::embedded().unwrap();
        let params = AccuracyParams {
            exemplar_size: 128,
            reference_size: 160,
            categories: vec!["metal".into(), "marble".into()],
            matching: MatchParams {
                rectangles: 1,
                scales: vec![64, 128],
                work_size: 64,
                ..MatchParams::default()
            },
            ..AccuracyParams::default()
        };
        let report = library_accuracy(&library, &Builtin::new(), &params).unwrap();
        assert!(report.cases.len() >= 8, "{}", report.cases.len());
        assert!(report.top3 >= report.top1);
        // Chance is about 1 in 5 within a category: matching must do much better.
        assert!(report.top1 >= 0.5, "{:#?}", report.cases);
    }
}
