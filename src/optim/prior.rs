//! Weak Gaussian priors of the fit (a MAP estimate instead of a plain
//! least-loss one): every normalised material parameter toward the start's
//! (the matched library material), and every light's log RGB intensity
//! toward the room's, the exposure of all, each one's level and its colour
//! apart.
//!
//! They exist for the directions the images cannot decide. Under diffuse
//! shading a per-channel scale of a light and its inverse on the albedo of
//! every part it lights render alike, so how a colour cast splits between
//! the lights and the materials is otherwise left to the optimiser's path
//! (when stage 1 holds the lights, each part's albedo takes the whole cast,
//! and a near-white part shows it under any other light); and placement
//! parameters such as a board pattern's offset have almost no gradient, so
//! Adam's normalised steps walk them off. With the priors, the split is
//! the one that moves both halves least in units of how far each is
//! expected to be from its start, and a parameter the images do not pin
//! stays where the match put it.
//!
//! The prior of a vector `x` with start `x0` and expected spread `sigma` is
//! `weight / 2 * sum_k ((x_k - x0_k) / sigma)^2`, added to eq. 2's loss: a
//! sum, as the negative log of independent Gaussians, so that the split of
//! a cast between one light and the many parts it lights is the posterior's.
//! The lights' log intensities are split into their common exposure, each
//! light's level relative to it and each light's colour, with a spread
//! each: the exposure of a reference is unknown (a diffusion model's, or a
//! renderer's), its white balance and the balance of the room's lights much
//! less so.
//!
//! The same holds in the real pipeline, where the references come from a
//! diffusion model and the start is the matched library material: the
//! match is the best guess of each material, and the room's lights are a
//! construct of the fit that no reference pins, so what is common to every
//! part belongs to the lights, and what one part shows alone to its
//! material.

use serde::{Deserialize, Serialize};

/// Spreads and strength of the priors (a spread that is not a number > 0
/// turns its prior off).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PriorOptions {
    /// Loss of one parameter one `sigma` from its start (0: no priors).
    pub weight: f32,
    /// Expected distance of a normalised material parameter from the start's.
    pub material_sigma: f32,
    /// Expected distance of the lights' log exposure (their log intensities'
    /// mean) from the room's.
    pub light_exposure_sigma: f32,
    /// Expected distance of each light's log level (its channels' mean)
    /// from the room's, the exposure's change taken out.
    pub light_level_sigma: f32,
    /// Expected distance of each channel of a light's log colour (log
    /// intensity less the level) from the room's.
    pub light_colour_sigma: f32,
}

/// The matched material is taken to be within about a tenth of each
/// parameter's range of the truth (the recovery check's perturbation,
/// uniform in +-0.1, has this standard deviation, `0.1 / sqrt(3)`), and a
/// light's colour within the check's jitter (uniform +-0.3 in each log
/// channel: a standard deviation of `0.3 / sqrt(3)` per channel, of which
/// `sqrt(2/3)` is left after the level is taken out; a light's level, the
/// mean of three, has a third of the variance, `0.1`). The exposure is
/// nearly free: a reference's exposure is a guess within a factor of `e`. The
/// weight makes one parameter one sigma off cost `1e-5`, a few thousandths
/// of a typical start's loss (a few hundredths): a part's thirty-odd
/// parameters at their expected distance cost about a percent of it, so the
/// data decide wherever they can (at the end of a fit, with the loss down
/// to about 0.005, the priors are a tenth of it). Five times stronger held
/// wrong starts (another material of the category) measurably harder.
impl Default for PriorOptions {
    fn default() -> Self {
        PriorOptions {
            weight: 2e-5,
            material_sigma: 0.1 / SQRT_3,
            light_exposure_sigma: 1.0,
            light_level_sigma: 0.1,
            light_colour_sigma: 0.3 / SQRT_3 * 0.816_496_6,
        }
    }
}

const SQRT_3: f32 = 1.732_050_8;

/// `weight / 2 * sum ((x - x0) / sigma)^2`; adds its gradient to `grad`
/// (0 without a spread > 0).
pub fn gaussian(x: &[f32], x0: &[f32], sigma: f32, weight: f32, grad: &mut [f32]) -> f64 {
    if weight == 0.0 || sigma.is_nan() || sigma <= 0.0 {
        return 0.0;
    }
    let k = weight / (sigma * sigma);
    let mut value = 0.0f64;
    for ((g, &v), &v0) in grad.iter_mut().zip(x).zip(x0) {
        let d = v - v0;
        value += 0.5 * f64::from(k) * f64::from(d) * f64::from(d);
        *g += k * d;
    }
    value
}

/// The light prior of log RGB intensities `log` (three per light) against
/// `start`; adds its gradient to `grad`.
///
/// With `d = log - start`, it weighs apart the exposure `e` (the mean of
/// `d` over every light and channel), each light's level relative to it
/// (`mean_c d_lc - e`) and each light's colour (`d_lc - mean_c d_lc`): the
/// three are orthogonal parts of `d`, so the gradient is theirs summed.
pub fn lights(log: &[f32], start: &[f32], options: &PriorOptions, grad: &mut [f32]) -> f64 {
    let n = log.len() / 3;
    if options.weight == 0.0 || n == 0 {
        return 0.0;
    }
    let d: Vec<f32> = log.iter().zip(start).map(|(a, b)| a - b).collect();
    let levels: Vec<f32> = d.chunks(3).map(|c| c.iter().sum::<f32>() / 3.0).collect();
    let exposure = levels.iter().sum::<f32>() / n as f32;
    let relative: Vec<f32> = levels.iter().map(|l| l - exposure).collect();
    let colour: Vec<f32> = d
        .chunks(3)
        .zip(&levels)
        .flat_map(|(c, l)| c.iter().map(move |v| v - l))
        .collect();
    let mut g_exposure = [0.0f32];
    let mut g_relative = vec![0.0f32; n];
    let mut g_colour = vec![0.0f32; 3 * n];
    let w = options.weight;
    let value = gaussian(
        &[exposure],
        &[0.0],
        options.light_exposure_sigma,
        w,
        &mut g_exposure,
    ) + gaussian(
        &relative,
        &vec![0.0; n],
        options.light_level_sigma,
        w,
        &mut g_relative,
    ) + gaussian(
        &colour,
        &vec![0.0; 3 * n],
        options.light_colour_sigma,
        w,
        &mut g_colour,
    );
    // The chain rule through the projections: the relative levels and each
    // light's colours sum to zero, so their own gradients need no centring.
    for (k, g) in grad.iter_mut().enumerate().take(3 * n) {
        *g += g_exposure[0] / (3 * n) as f32 + g_relative[k / 3] / 3.0 + g_colour[k];
    }
    value
}

#[cfg(test)]
mod tests {
    use super::*;

    fn finite_difference(f: impl Fn(&[f32]) -> f64, x: &[f32], k: usize) -> f64 {
        let h = 1e-3;
        let mut a = x.to_vec();
        let mut b = x.to_vec();
        a[k] += h;
        b[k] -= h;
        (f(&a) - f(&b)) / (2.0 * f64::from(h))
    }

    #[test]
    fn gaussian_has_its_value_and_gradient() {
        let x0 = [0.5f32, 0.2, 0.9];
        let x = [0.6f32, 0.2, 0.6];
        let mut g = [0.0f32; 3];
        // One sigma off in the first, three in the last: (1 + 9) / 2.
        let v = gaussian(&x, &x0, 0.1, 2.0, &mut g);
        assert!((v - 10.0).abs() < 1e-4, "{v}");
        for (k, gk) in g.iter().enumerate() {
            let fd = finite_difference(|y| gaussian(y, &x0, 0.1, 2.0, &mut [0.0; 3]), &x, k);
            assert!(
                (f64::from(*gk) - fd).abs() < 1e-2 * fd.abs().max(1.0),
                "{k}: {gk} {fd}"
            );
        }
        assert_eq!(gaussian(&x, &x0, 0.1, 0.0, &mut g), 0.0);
    }

    #[test]
    fn light_prior_weighs_exposure_level_and_colour_apart() {
        let options = PriorOptions {
            weight: 1.0,
            material_sigma: 0.1,
            light_exposure_sigma: 1.0,
            light_level_sigma: 0.2,
            light_colour_sigma: 0.1,
        };
        let start = [0.0f32, 0.5, 1.0, 2.0, 2.0, 2.0];
        let value = |x: &[f32]| lights(x, &start, &options, &mut [0.0; 6]);
        // The same offset on every channel of every light is exposure alone.
        let brighter: Vec<f32> = start.iter().map(|v| v + 0.3).collect();
        assert!((value(&brighter) - 0.5 * 0.09).abs() < 1e-5);
        // One light brighter, the other darker: levels alone.
        let apart = [0.3f32, 0.8, 1.3, 1.7, 1.7, 1.7];
        assert!((value(&apart) - 2.0 * 0.5 * (0.3f64 / 0.2).powi(2)).abs() < 1e-4);
        // A tint of the same size costs (1 / 0.1)^2 times as much per unit.
        let tinted = [0.2f32, 0.5, 0.8, 2.0, 2.0, 2.0];
        let colour = [0.2f32, 0.0, -0.2];
        let expected = 0.5 * colour.iter().map(|c| (c / 0.1).powi(2)).sum::<f32>();
        assert!((value(&tinted) as f32 - expected).abs() < 1e-3);
        let x = [0.3f32, -0.1, 0.7, 2.4, 1.9, 2.2];
        let mut g = [0.0f32; 6];
        lights(&x, &start, &options, &mut g);
        for (k, gk) in g.iter().enumerate() {
            let fd = finite_difference(value, &x, k);
            assert!(
                (f64::from(*gk) - fd).abs() < 1e-2 * fd.abs().max(1.0),
                "{k}: {gk} {fd}"
            );
        }
    }
}
