//! The white balance and exposure of the references, taken into the lights
//! before the fit.
//!
//! A reference is exposed and white-balanced however its maker liked (a
//! diffusion model, a photographer, the synthetic backend's random room and
//! meter), and the fit's room knows neither. A colour cast or an exposure
//! common to every part renders alike as a cast in the lights or in every
//! part's colour, and the priors split it only weakly; left to the fit, much
//! of it goes into the materials and shows under any other light. So before
//! the fit one RGB gain on every light is estimated: per channel, the
//! median over the fitted parts of each part's median ratio of reference to
//! render (linear values, with the matched materials under the room's
//! lights), metals left out. Medians, because a part matched to the wrong material, a
//! highlight or a misaligned edge must not set the balance of the others.

use super::fit::{FitPart, FitView};
use crate::render::shade::{PartMaterial, linear, shade};
use crate::render::texture::Texture;

/// Display values at or above this are taken as clipped.
const CLIPPED: f32 = 0.98;

/// Linear radiances below this are too dark to give a ratio.
const DARK: f32 = 1e-3;

/// The per-channel gain (reference over render) of the lights, from the parts
/// rendered with `textures` at `scales` under `radiance` in their own views,
/// less those `skip` names (metals, whose reflections show lights the room
/// does not have); `None` when no part gives a ratio in some channel.
pub fn white_balance(
    views: &[FitView],
    parts: &[FitPart],
    textures: &[Texture],
    scales: &[f32],
    radiance: &[[f32; 3]],
    skip: &[bool],
) -> Option<[f32; 3]> {
    let materials: Vec<PartMaterial<'_>> = textures
        .iter()
        .zip(scales)
        .map(|(texture, &uv_scale)| PartMaterial { texture, uv_scale })
        .collect();
    // Per part, per channel, its pixels' ratios.
    let mut ratios: Vec<[Vec<f32>; 3]> = vec![Default::default(); parts.len()];
    for (v, fv) in views.iter().enumerate() {
        let active: Vec<bool> = parts
            .iter()
            .zip(skip)
            .map(|(p, &skip)| p.view == Some(v) && !skip)
            .collect();
        let shaded = shade(&fv.view, &materials, radiance, Some(&active), false);
        let inside: Vec<Option<&super::loss::PartMask>> = (0..parts.len())
            .map(|p| fv.target.masks.iter().find(|m| m.part == p))
            .collect();
        for (&record, rendered) in shaded.records.iter().zip(&shaded.radiance) {
            let pixel = &fv.view.pixels[record as usize];
            let (p, index) = (pixel.part as usize, pixel.index as usize);
            if !inside
                .get(p)
                .copied()
                .flatten()
                .is_some_and(|m| m.inside[index])
            {
                continue;
            }
            let reference = &fv.target.reference.data[3 * index..3 * index + 3];
            for c in 0..3 {
                if reference[c] < CLIPPED && rendered[c] > DARK && reference[c] > 0.0 {
                    ratios[p][c].push(linear(reference[c]) / rendered[c]);
                }
            }
        }
    }
    let mut gain = [1.0f32; 3];
    for (c, g) in gain.iter_mut().enumerate() {
        let mut per_part: Vec<f32> = ratios
            .iter_mut()
            .filter_map(|r| median(&mut r[c]))
            .collect();
        *g = median(&mut per_part)?;
    }
    Some(gain)
}

/// The median of `values` (the mean of the middle two for an even count);
/// `None` for none.
fn median(values: &mut [f32]) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f32::total_cmp);
    let n = values.len();
    Some(if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    })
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

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(&mut []), None);
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), Some(2.5));
    }

    /// The three-part cube, its reference rendered with `truth[p]` under the
    /// room's lights times `gain`; returns what [`white_balance`] finds from
    /// the start `start[p]` under the room's lights.
    fn balance_of(truth: [&str; 3], start: [&str; 3], gain: [f32; 3], skip: [bool; 3]) -> [f32; 3] {
        let fx = fixture(96);
        let library = Library::embedded().unwrap();
        let texture =
            |name: &str| Texture::from_maps(&library.get(name).unwrap().graph.evaluate(32));
        let room = Scene::adaptive(
            &three_part_cube().bounds().unwrap(),
            &RoomOptions::default(),
        )
        .radiances();
        let lit: Vec<[f32; 3]> = room
            .iter()
            .map(|r| [r[0] * gain[0], r[1] * gain[1], r[2] * gain[2]])
            .collect();
        let hidden: Vec<Texture> = truth.iter().map(|n| texture(n)).collect();
        let materials: Vec<PartMaterial<'_>> = hidden
            .iter()
            .map(|texture| PartMaterial {
                texture,
                uv_scale: 1.0,
            })
            .collect();
        let mut reference = DisplayImage::filled(96, 96, [0.2; 3]);
        shade(&fx.view, &materials, &lit, None, false).write_display(&fx.view, &mut reference.data);
        let masks: Vec<PartMask> = (0..3u16)
            .filter_map(|p| {
                let inside = fx.view.part_ids.iter().map(|&id| id == p + 1).collect();
                PartMask::new(p as usize, inside, 96)
            })
            .collect();
        assert_eq!(masks.len(), 3, "the fixture's view shows every part");
        let target = ViewTarget::new(reference, masks, &Builtin::new(), 64).unwrap();
        let views = [FitView {
            view: fx.view,
            target,
        }];
        let parts: Vec<FitPart> = start
            .iter()
            .map(|n| FitPart {
                graph: library.get(n).unwrap().graph.clone(),
                uv_scale: 1.0,
                view: Some(0),
            })
            .collect();
        let textures: Vec<Texture> = start.iter().map(|n| texture(n)).collect();
        white_balance(&views, &parts, &textures, &[1.0; 3], &room, &skip).unwrap()
    }

    fn assert_near(found: [f32; 3], gain: [f32; 3]) {
        for c in 0..3 {
            assert!(
                (found[c] / gain[c] - 1.0).abs() < 0.03,
                "channel {c}: found {found:?} for {gain:?}"
            );
        }
    }

    #[test]
    fn a_cast_common_to_every_part_is_found() {
        let gain = [1.3, 1.0, 0.6];
        let found = balance_of(
            ["denim", "oak", "white_plaster"],
            ["denim", "oak", "white_plaster"],
            gain,
            [false; 3],
        );
        assert_near(found, gain);
    }

    #[test]
    fn one_wrong_part_does_not_set_the_balance_and_a_skipped_one_counts_for_nothing() {
        let gain = [0.8, 1.0, 1.25];
        // The third part is matched wrong: its ratio is off, the median is not.
        let found = balance_of(
            ["denim", "oak", "cherry"],
            ["denim", "oak", "white_plaster"],
            gain,
            [false; 3],
        );
        assert_near(found, gain);
        // Two parts wrong: the balance follows them, unless they are skipped.
        let truth = ["denim", "red_bricks", "cherry"];
        let start = ["denim", "white_plaster", "white_plaster"];
        let found = balance_of(truth, start, gain, [false, true, true]);
        assert_near(found, gain);
    }
}
