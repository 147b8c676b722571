//! Placement params (those that translate a periodic pattern: a board or
//! brick pattern's row `offset`, a stripe pattern's `phase`) chosen by trial
//! rather than by gradient.
//!
//! A thin feature (a board joint, a mortar line) that sits more than its own
//! width from where the reference has it gets no gradient from the pixel
//! term: the loss is flat until the two overlap, and the statistics and Gram
//! terms do not see where it is. On a thin part (a table leg) one joint in
//! the wrong place costs several dB, so the fit tries moves of each
//! placement param on a grid and keeps the best, and its gradient steps
//! then only refine it (the prior of [`super::prior`] is recentred on the
//! value found, so Adam's normalised steps do not walk it off again).

use super::fit::{FitError, FitPart, FitView, score_parts};
use super::loss::{LossWeights, Score};
use crate::features::FeatureExtractor;
use crate::material::graph::Graph;
use crate::render::texture::Texture;

/// Suffixes of the names of placement params.
const PLACEMENT_SUFFIXES: [&str; 2] = [".offset", ".phase"];

/// Indices of `graph`'s placement params.
pub fn placement_params(graph: &Graph) -> Vec<usize> {
    graph
        .param_info()
        .iter()
        .enumerate()
        .filter(|(_, i)| PLACEMENT_SUFFIXES.iter().any(|s| i.name.ends_with(s)))
        .map(|(k, _)| k)
        .collect()
}

/// Moves each fitted part's placement params, one at a time, by `k * step`
/// for `k` up to `steps` either way, and keeps the value of lowest pixel
/// and statistics score ([`super::loss::part_scores`] in the part's own view, with
/// `radiance`). Parts are scored from the same renders (their masks do not
/// overlap, so their scores do not depend on each other). Returns, per
/// part, the indices of the params it moved.
#[allow(clippy::too_many_arguments)]
pub fn search_placements(
    views: &[FitView],
    parts: &[FitPart],
    graphs: &mut [Graph],
    scales: &[f32],
    radiance: &[[f32; 3]],
    extractor: &dyn FeatureExtractor,
    weights: &LossWeights,
    (steps, step, map_size): (usize, f32, usize),
) -> Result<Vec<Vec<usize>>, FitError> {
    let mut moved = vec![Vec::new(); parts.len()];
    let placements: Vec<Vec<usize>> = parts
        .iter()
        .zip(graphs.iter())
        .map(|(p, g)| {
            if p.view.is_some() {
                placement_params(g)
            } else {
                Vec::new()
            }
        })
        .collect();
    let rounds = placements.iter().map(Vec::len).max().unwrap_or(0);
    if steps == 0 || step <= 0.0 || rounds == 0 || views.is_empty() {
        return Ok(moved);
    }
    // Where a pattern is does not change its statistics, nor much its Gram
    // matrices; the CNN would only cost time.
    let weights = LossWeights {
        gram: 0.0,
        ..*weights
    };
    let evaluate = |g: &Graph| Texture::from_maps(&g.evaluate(map_size));
    let mut textures: Vec<Texture> = graphs.iter().map(evaluate).collect();
    let score = |textures: &[Texture]| {
        score_parts(
            views,
            parts,
            textures,
            scales,
            radiance,
            extractor,
            &weights,
            Score::Full,
        )
    };
    let mut best = score(&textures)?;
    let graph_error = |p: usize, e: crate::material::graph::GraphError| FitError::Graph {
        part: p,
        reason: e.to_string(),
    };
    for round in 0..rounds {
        let moving: Vec<(usize, usize)> = (0..parts.len())
            .filter_map(|p| placements[p].get(round).map(|&k| (p, k)))
            .collect();
        let base: Vec<Vec<f32>> = graphs.iter().map(Graph::params).collect();
        let mut chosen: Vec<Option<f32>> = vec![None; parts.len()];
        for k in 1..=steps {
            for sign in [-1.0f32, 1.0] {
                let delta = sign * k as f32 * step;
                let mut trial = textures.clone();
                let mut values = vec![0.0f32; parts.len()];
                for &(p, i) in &moving {
                    let mut params = base[p].clone();
                    params[i] = (params[i] + delta).clamp(0.0, 1.0);
                    values[p] = params[i];
                    let mut g = graphs[p].clone();
                    g.set_params(&params).map_err(|e| graph_error(p, e))?;
                    trial[p] = evaluate(&g);
                }
                let scores = score(&trial)?;
                for &(p, _) in &moving {
                    if scores[p] < best[p] {
                        best[p] = scores[p];
                        chosen[p] = Some(values[p]);
                        textures[p] = trial[p].clone();
                    }
                }
            }
        }
        // Every move was made from the round's base, and `textures` holds
        // each part's best: the base of the next round.
        for &(p, i) in &moving {
            if let Some(v) = chosen[p] {
                let mut params = base[p].clone();
                params[i] = v;
                graphs[p]
                    .set_params(&params)
                    .map_err(|e| graph_error(p, e))?;
                moved[p].push(i);
            }
        }
    }
    Ok(moved)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Builtin;
    use crate::material::library::Library;
    use crate::optim::loss::{PartMask, ViewTarget};
    use crate::render::scene::{RoomOptions, Scene};
    use crate::render::scene_renderer::DisplayImage;
    use crate::render::shade::tests::{fixture, three_part_cube};
    use crate::render::shade::{PartMaterial, shade};

    #[test]
    fn a_moved_board_joint_is_found_again() {
        let fx = fixture(96);
        let library = Library::embedded().unwrap();
        let start = library.get("painted_wood").unwrap().graph.clone();
        let offset = start
            .param_info()
            .iter()
            .position(|i| i.name == "boards.offset")
            .unwrap();
        assert!(placement_params(&start).contains(&offset));
        let mut truth = start.clone();
        let mut params = start.params();
        params[offset] += 0.05;
        truth.set_params(&params).unwrap();
        let map_size = 64;
        let scale = 2.0;
        let radiance = Scene::adaptive(
            &three_part_cube().bounds().unwrap(),
            &RoomOptions::default(),
        )
        .radiances();
        let texture = Texture::from_maps(&truth.evaluate(map_size));
        let materials = [PartMaterial {
            texture: &texture,
            uv_scale: scale,
        }; 3];
        let mut reference = DisplayImage::filled(96, 96, [0.2; 3]);
        shade(&fx.view, &materials, &radiance, None, false)
            .write_display(&fx.view, &mut reference.data);
        let masks: Vec<PartMask> = (0..3)
            .filter_map(|p| {
                let inside = fx.view.part_ids.iter().map(|&id| id == p + 1).collect();
                PartMask::new(p as usize, inside, 96)
            })
            .collect();
        assert!(!masks.is_empty());
        let seen: Vec<usize> = masks.iter().map(|m| m.part).collect();
        let extractor = Builtin::new();
        let target = ViewTarget::new(reference, masks, &extractor, 64).unwrap();
        let views = [FitView {
            view: fx.view,
            target,
        }];
        let parts: Vec<FitPart> = (0..3)
            .map(|p| FitPart {
                graph: start.clone(),
                uv_scale: scale,
                view: seen.contains(&p).then_some(0),
            })
            .collect();
        let mut graphs: Vec<Graph> = parts.iter().map(|p| p.graph.clone()).collect();
        let moved = search_placements(
            &views,
            &parts,
            &mut graphs,
            &[scale; 3],
            &radiance,
            &extractor,
            &LossWeights::default(),
            (8, 0.01, map_size),
        )
        .unwrap();
        for &p in &seen {
            assert!(moved[p].contains(&offset), "part {p}: {:?}", moved[p]);
            let found = graphs[p].params()[offset];
            assert!((found - params[offset]).abs() < 0.015, "part {p}: {found}");
            // The other placement param was already right and stays.
            for &i in placement_params(&start).iter().filter(|&&i| i != offset) {
                assert_eq!(graphs[p].params()[i], start.params()[i]);
            }
        }
    }
}
