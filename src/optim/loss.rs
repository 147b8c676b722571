//! The objective of the material and lighting fit (section 3.5, eq. 2-6),
//! each term with its gradient w.r.t. the rendered display image, and the
//! masked PSNR the fit is judged by.
//!
//! With `R_i` the render and `I_i` the reference of view `i` (display values
//! in `[0, 1]`), `M_ij` the mask of part `j` in view `i` and `m = sum_i m_i`
//! the number of (view, part) pairs:
//! - `L_resized = sum_i L1(R_i', I_i')`, `'` being the 1/8-size box average
//!   (eq. 3);
//! - `L_pixel = 1/m sum_ij L1(M_ij R_i, M_ij I_i)` (eq. 4);
//! - `L_stat = 1/m sum_ij |mu(M_ij R_i) - mu(M_ij I_i)| + |var(M_ij R_i) - var(M_ij I_i)|`
//!   (eq. 5);
//! - `L_gram = 1/m sum_ij L1(T_g(M_ij R_i), T_g(M_ij I_i))` (eq. 6), `T_g`
//!   the Gram matrices (Gatys et al.) of CNN features, compared per layer
//!   and averaged over layers.
//!
//! Readings of the paper fixed here: every L1 is a mean absolute difference
//! over pixels and channels; a masked L1 and the statistics are taken over
//! the mask's pixels only (so that small parts count as much as large ones,
//! which is what averaging over parts asks for); mean and variance are per
//! RGB channel, their differences averaged over channels; the masked image
//! given to the CNN is the mask's bounding box, zero outside the mask, box
//! filtered by an integer factor until its longer side is at most
//! [`DEFAULT_GRAM_SIZE`] pixels (the matching stage's working size).

use serde::{Deserialize, Serialize};

use crate::features::{FeatureError, FeatureExtractor, gram, gram_vjp};
use crate::imaging::Planar;
use crate::render::scene_renderer::DisplayImage;

/// Side factor of the downsized images of L_resized (section 3.5: 1/8).
pub const RESIZE_FACTOR: usize = 8;

/// Longest side of the masked crops given to the CNN of L_gram.
pub const DEFAULT_GRAM_SIZE: usize = 128;

/// The smallest side a crop is padded to, so every extractor can pool it.
const MIN_CROP: usize = 32;

/// The weights lambda_1..4 of eq. 2 (the paper gives no values).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossWeights {
    /// lambda_1, on L_resized.
    pub resized: f32,
    /// lambda_2, on L_pixel.
    pub pixel: f32,
    /// lambda_3, on L_stat.
    pub stat: f32,
    /// lambda_4, on L_gram.
    pub gram: f32,
}

/// Pixel terms weigh alike: at a typical start they are of one size (a few
/// hundredths), so each pulls as hard. The Gram term of the built-in
/// extractor is about ten times larger at a start and falls slower (it does
/// not see misplaced texture), so it gets a tenth: enough to steer texture
/// statistics without outvoting the pixels the PSNR is measured on.
impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            resized: 1.0,
            pixel: 1.0,
            stat: 1.0,
            gram: 0.1,
        }
    }
}

/// The value of each term and of the weighted total.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LossTerms {
    pub total: f64,
    pub resized: f64,
    pub pixel: f64,
    pub stat: f64,
    pub gram: f64,
    /// The fit's priors ([`super::prior`]; 0 from [`combine`], which sees
    /// only images).
    pub prior: f64,
}

/// A binary mask of one part in one view, with its bounding box.
#[derive(Debug, Clone, PartialEq)]
pub struct PartMask {
    /// The part's index in the mesh.
    pub part: usize,
    /// Row-major flags, the view's size.
    pub inside: Vec<bool>,
    /// Pixels set.
    pub count: usize,
    /// `(x0, y0, x1, y1)`, exclusive ends.
    pub bbox: (usize, usize, usize, usize),
}

impl PartMask {
    /// A mask of `width` columns; `None` when nothing is set.
    pub fn new(part: usize, inside: Vec<bool>, width: usize) -> Option<PartMask> {
        let mut bbox = (usize::MAX, usize::MAX, 0, 0);
        let mut count = 0;
        for (i, _) in inside.iter().enumerate().filter(|(_, v)| **v) {
            let (x, y) = (i % width, i / width);
            bbox = (
                bbox.0.min(x),
                bbox.1.min(y),
                bbox.2.max(x + 1),
                bbox.3.max(y + 1),
            );
            count += 1;
        }
        (count > 0).then_some(PartMask {
            part,
            inside,
            count,
            bbox,
        })
    }
}

/// What one view is compared with: its reference, the masks of the parts it
/// is assigned, and their reference Gram matrices.
#[derive(Debug, Clone)]
pub struct ViewTarget {
    pub reference: DisplayImage,
    pub masks: Vec<PartMask>,
    /// Per mask, per layer, the reference's Gram matrix.
    grams: Vec<Vec<Vec<f32>>>,
    gram_size: usize,
}

impl ViewTarget {
    /// Prepares a view's target (the reference's Gram matrices are computed
    /// once here).
    pub fn new(
        reference: DisplayImage,
        masks: Vec<PartMask>,
        extractor: &dyn FeatureExtractor,
        gram_size: usize,
    ) -> Result<ViewTarget, FeatureError> {
        let grams = masks
            .iter()
            .map(|m| {
                let crop = masked_crop(&reference, m, gram_size);
                Ok(extractor.features(&crop.image)?.iter().map(gram).collect())
            })
            .collect::<Result<_, FeatureError>>()?;
        Ok(ViewTarget {
            reference,
            masks,
            grams,
            gram_size,
        })
    }
}

/// A masked crop as the CNN sees it, and how it was made.
struct Crop {
    image: Planar,
    /// Box-filter factor.
    factor: usize,
}

fn masked_crop(img: &DisplayImage, mask: &PartMask, gram_size: usize) -> Crop {
    let (x0, y0, x1, y1) = mask.bbox;
    let (w, h) = (x1 - x0, y1 - y0);
    let factor = w.max(h).div_ceil(gram_size.max(1)).max(1);
    let (cw, ch) = (
        w.div_ceil(factor).max(MIN_CROP),
        h.div_ceil(factor).max(MIN_CROP),
    );
    let mut image = Planar::zeros(3, cw, ch);
    let norm = 1.0 / (factor * factor) as f32;
    for y in y0..y1 {
        for x in x0..x1 {
            let i = y * img.width + x;
            if !mask.inside[i] {
                continue;
            }
            let (cx, cy) = ((x - x0) / factor, (y - y0) / factor);
            for c in 0..3 {
                image.data[(c * ch + cy) * cw + cx] += norm * img.data[3 * i + c];
            }
        }
    }
    Crop { image, factor }
}

/// Adds the transpose of [`masked_crop`] applied to `g` into `out`.
fn masked_crop_adjoint(g: &Planar, factor: usize, mask: &PartMask, width: usize, out: &mut [f32]) {
    let (x0, y0, x1, y1) = mask.bbox;
    let norm = 1.0 / (factor * factor) as f32;
    for y in y0..y1 {
        for x in x0..x1 {
            let i = y * width + x;
            if !mask.inside[i] {
                continue;
            }
            let (cx, cy) = ((x - x0) / factor, (y - y0) / factor);
            for c in 0..3 {
                out[3 * i + c] += norm * g.data[(c * g.height + cy) * g.width + cx];
            }
        }
    }
}

/// The four terms of one view before the division by `m`, and their
/// gradients (unweighted) w.r.t. the render.
pub struct ViewLoss {
    pub resized: f64,
    pub pixel: f64,
    pub stat: f64,
    pub gram: f64,
    /// Per term: d term / d render (display values), `width * height * 3`.
    pub d_resized: Vec<f32>,
    pub d_pixel: Vec<f32>,
    pub d_stat: Vec<f32>,
    pub d_gram: Vec<f32>,
}

/// L1 between 1/8-size box averages, and its gradient (eq. 3, one view).
pub fn resized_l1(render: &DisplayImage, reference: &DisplayImage) -> (f64, Vec<f32>) {
    let (w, h) = (render.width, render.height);
    let f = RESIZE_FACTOR;
    let (bw, bh) = (w.div_ceil(f), h.div_ceil(f));
    let mut sums = vec![0.0f64; bw * bh * 3];
    let mut counts = vec![0usize; bw * bh];
    for y in 0..h {
        for x in 0..w {
            let b = (y / f) * bw + x / f;
            counts[b] += 1;
            for c in 0..3 {
                let i = 3 * (y * w + x) + c;
                sums[3 * b + c] += f64::from(render.data[i] - reference.data[i]);
            }
        }
    }
    let n = (bw * bh * 3) as f64;
    let mut loss = 0.0;
    let mut sign = vec![0.0f32; bw * bh * 3];
    for b in 0..bw * bh {
        for c in 0..3 {
            let d = sums[3 * b + c] / counts[b] as f64;
            loss += d.abs() / n;
            sign[3 * b + c] = (d.signum() * f64::from(u8::from(d != 0.0)) / n) as f32;
        }
    }
    let mut grad = vec![0.0f32; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let b = (y / f) * bw + x / f;
            for c in 0..3 {
                grad[3 * (y * w + x) + c] = sign[3 * b + c] / counts[b] as f32;
            }
        }
    }
    (loss, grad)
}

/// Masked L1 over the mask's pixels (eq. 4, one part), added into `grad`.
pub fn masked_l1(
    render: &DisplayImage,
    reference: &DisplayImage,
    mask: &PartMask,
    grad: &mut [f32],
) -> f64 {
    let n = (mask.count * 3) as f64;
    let mut loss = 0.0;
    for (i, _) in mask.inside.iter().enumerate().filter(|(_, v)| **v) {
        for c in 0..3 {
            let d = render.data[3 * i + c] - reference.data[3 * i + c];
            loss += f64::from(d.abs()) / n;
            grad[3 * i + c] += (f64::from(d.signum() * f32::from(u8::from(d != 0.0))) / n) as f32;
        }
    }
    loss
}

/// A normalised Gaussian of standard deviation `sigma` pixels, cut at three
/// of them.
fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    let r = (3.0 * sigma).ceil().max(1.0) as i64;
    let k: Vec<f32> = (-r..=r)
        .map(|i| (-0.5 * (i as f32 / sigma).powi(2)).exp())
        .collect();
    let sum: f32 = k.iter().sum();
    k.into_iter().map(|v| v / sum).collect()
}

/// `data` (interleaved RGB, `width` columns) convolved with `kernel` along
/// rows and then columns, zero outside the image. With a symmetric kernel
/// and zero padding the operator is symmetric, so it is its own adjoint.
fn blur_rgb(data: &[f32], width: usize, kernel: &[f32]) -> Vec<f32> {
    let height = data.len() / (3 * width).max(1);
    let r = (kernel.len() / 2) as i64;
    let pass = |src: &[f32], along_x: bool| {
        let mut out = vec![0.0f32; src.len()];
        for y in 0..height as i64 {
            for x in 0..width as i64 {
                let mut acc = [0.0f32; 3];
                for (k, &w) in kernel.iter().enumerate() {
                    let d = k as i64 - r;
                    let (sx, sy) = if along_x { (x + d, y) } else { (x, y + d) };
                    if sx < 0 || sy < 0 || sx >= width as i64 || sy >= height as i64 {
                        continue;
                    }
                    let j = 3 * (sy as usize * width + sx as usize);
                    for c in 0..3 {
                        acc[c] += w * src[j + c];
                    }
                }
                let i = 3 * (y as usize * width + x as usize);
                out[i..i + 3].copy_from_slice(&acc);
            }
        }
        out
    };
    pass(&pass(data, true), false)
}

/// A coarse copy of L_pixel (eq. 4) for one view: over every mask, the mean
/// absolute value of the render's difference from the reference blurred by
/// a Gaussian of `sigma` pixels, summed over masks; its gradient w.r.t. the
/// render is added into `grad`.
///
/// A thin feature (a board joint, a mortar line) moved by more than its
/// width from where the reference has it gets no gradient from the plain
/// L1: the loss is flat until the two overlap. Blurred, both become wide
/// bumps that overlap, so the descent can slide the feature into place.
pub fn coarse_pixel_l1(
    render: &DisplayImage,
    reference: &DisplayImage,
    masks: &[PartMask],
    sigma: f32,
    grad: &mut [f32],
) -> f64 {
    if masks.is_empty() || sigma.is_nan() || sigma <= 0.0 {
        return 0.0;
    }
    let kernel = gaussian_kernel(sigma);
    let diff: Vec<f32> = render
        .data
        .iter()
        .zip(&reference.data)
        .map(|(a, b)| a - b)
        .collect();
    let blurred = blur_rgb(&diff, render.width, &kernel);
    let mut sign = vec![0.0f32; diff.len()];
    let mut loss = 0.0;
    for mask in masks {
        let n = (mask.count * 3) as f64;
        for (i, _) in mask.inside.iter().enumerate().filter(|(_, v)| **v) {
            for c in 0..3 {
                let d = blurred[3 * i + c];
                loss += f64::from(d.abs()) / n;
                sign[3 * i + c] +=
                    (f64::from(d.signum() * f32::from(u8::from(d != 0.0))) / n) as f32;
            }
        }
    }
    for (g, s) in grad.iter_mut().zip(blur_rgb(&sign, render.width, &kernel)) {
        *g += s;
    }
    loss
}

/// Per-channel mean and variance over the mask's pixels.
fn moments(img: &DisplayImage, mask: &PartMask) -> ([f64; 3], [f64; 3]) {
    let n = mask.count as f64;
    let mut mean = [0.0f64; 3];
    for (i, _) in mask.inside.iter().enumerate().filter(|(_, v)| **v) {
        for (c, m) in mean.iter_mut().enumerate() {
            *m += f64::from(img.data[3 * i + c]) / n;
        }
    }
    let mut var = [0.0f64; 3];
    for (i, _) in mask.inside.iter().enumerate().filter(|(_, v)| **v) {
        for c in 0..3 {
            var[c] += (f64::from(img.data[3 * i + c]) - mean[c]).powi(2) / n;
        }
    }
    (mean, var)
}

/// The statistics term (eq. 5, one part), its gradient added into `grad`.
pub fn stat_l1(
    render: &DisplayImage,
    reference: &DisplayImage,
    mask: &PartMask,
    grad: &mut [f32],
) -> f64 {
    let (mr, vr) = moments(render, mask);
    let (mi, vi) = moments(reference, mask);
    let n = mask.count as f64;
    let mut loss = 0.0;
    let sign = |d: f64| {
        if d > 0.0 {
            1.0
        } else if d < 0.0 {
            -1.0
        } else {
            0.0
        }
    };
    let (sm, sv): ([f64; 3], [f64; 3]) = (
        std::array::from_fn(|c| sign(mr[c] - mi[c])),
        std::array::from_fn(|c| sign(vr[c] - vi[c])),
    );
    for c in 0..3 {
        loss += ((mr[c] - mi[c]).abs() + (vr[c] - vi[c]).abs()) / 3.0;
    }
    for (i, _) in mask.inside.iter().enumerate().filter(|(_, v)| **v) {
        for c in 0..3 {
            let x = f64::from(render.data[3 * i + c]);
            grad[3 * i + c] += ((sm[c] + sv[c] * 2.0 * (x - mr[c])) / (3.0 * n)) as f32;
        }
    }
    loss
}

/// The four terms of one view (see [`ViewLoss`]).
pub fn view_loss(
    render: &DisplayImage,
    target: &ViewTarget,
    extractor: &dyn FeatureExtractor,
    with_gram: bool,
) -> Result<ViewLoss, FeatureError> {
    let len = render.data.len();
    let (resized, d_resized) = resized_l1(render, &target.reference);
    let mut out = ViewLoss {
        resized,
        pixel: 0.0,
        stat: 0.0,
        gram: 0.0,
        d_resized,
        d_pixel: vec![0.0; len],
        d_stat: vec![0.0; len],
        d_gram: vec![0.0; len],
    };
    for (mask, ref_grams) in target.masks.iter().zip(&target.grams) {
        out.pixel += masked_l1(render, &target.reference, mask, &mut out.d_pixel);
        out.stat += stat_l1(render, &target.reference, mask, &mut out.d_stat);
        if !with_gram {
            continue;
        }
        let crop = masked_crop(render, mask, target.gram_size);
        let trace = extractor.forward(&crop.image)?;
        let layers = trace.maps.len().max(1) as f32;
        let mut grads = Vec::with_capacity(trace.maps.len());
        for (map, gb) in trace.maps.iter().zip(ref_grams) {
            let ga = gram(map);
            let n = ga.len().max(1) as f32;
            let mut dg = vec![0.0f32; ga.len()];
            let mut l = 0.0f64;
            for ((a, b), d) in ga.iter().zip(gb).zip(&mut dg) {
                l += f64::from((a - b).abs() / n);
                *d = if a > b {
                    1.0
                } else if a < b {
                    -1.0
                } else {
                    0.0
                } / (n * layers);
            }
            out.gram += l / f64::from(layers);
            grads.push(gram_vjp(map, &dg)?);
        }
        let d_crop = extractor.backward(&trace, &grads)?;
        masked_crop_adjoint(&d_crop, crop.factor, mask, render.width, &mut out.d_gram);
    }
    Ok(out)
}

/// What [`part_scores`] compares of a part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Score {
    /// Everything the loss sees.
    Full,
    /// The pattern: the render with the part's mean colour (per channel)
    /// first moved to the reference's, so that only how the colours vary
    /// over the part counts.
    Pattern,
}

/// Per mask of `target`, `(part, lambda_2 L_pixel + lambda_3 L_stat +
/// lambda_4 L_gram)` of that part alone, without gradients: the score
/// that compares alternatives for one part (e.g. its UV scale), of what
/// `score` says.
pub fn part_scores(
    render: &DisplayImage,
    target: &ViewTarget,
    extractor: &dyn FeatureExtractor,
    w: &LossWeights,
    score: Score,
) -> Result<Vec<(usize, f64)>, FeatureError> {
    let mut scratch = vec![0.0f32; render.data.len()];
    let mut shifted = render.clone();
    let mut out = Vec::with_capacity(target.masks.len());
    for (mask, ref_grams) in target.masks.iter().zip(&target.grams) {
        let render = match score {
            Score::Full => render,
            Score::Pattern => {
                shifted.data.copy_from_slice(&render.data);
                let (mr, _) = moments(render, mask);
                let (mi, _) = moments(&target.reference, mask);
                for (i, _) in mask.inside.iter().enumerate().filter(|(_, v)| **v) {
                    for c in 0..3 {
                        shifted.data[3 * i + c] += (mi[c] - mr[c]) as f32;
                    }
                }
                &shifted
            }
        };
        let pixel = masked_l1(render, &target.reference, mask, &mut scratch);
        let stat = stat_l1(render, &target.reference, mask, &mut scratch);
        let mut gram_l1 = 0.0;
        if w.gram != 0.0 {
            let crop = masked_crop(render, mask, target.gram_size);
            let maps = extractor.features(&crop.image)?;
            let layers = maps.len().max(1) as f64;
            for (map, gb) in maps.iter().zip(ref_grams) {
                let ga = gram(map);
                let n = ga.len().max(1) as f64;
                gram_l1 += ga
                    .iter()
                    .zip(gb)
                    .map(|(a, b)| f64::from((a - b).abs()))
                    .sum::<f64>()
                    / (n * layers);
            }
        }
        out.push((
            mask.part,
            f64::from(w.pixel) * pixel + f64::from(w.stat) * stat + f64::from(w.gram) * gram_l1,
        ));
    }
    Ok(out)
}

/// Sums the view losses into eq. 2 and the total gradient of every view.
pub fn combine(views: &[ViewLoss], pairs: usize, w: &LossWeights) -> (LossTerms, Vec<Vec<f32>>) {
    let m = pairs.max(1) as f64;
    let mut t = LossTerms::default();
    for v in views {
        t.resized += v.resized;
        t.pixel += v.pixel / m;
        t.stat += v.stat / m;
        t.gram += v.gram / m;
    }
    t.total = f64::from(w.resized) * t.resized
        + f64::from(w.pixel) * t.pixel
        + f64::from(w.stat) * t.stat
        + f64::from(w.gram) * t.gram;
    let (kp, ks, kg) = (
        (f64::from(w.pixel) / m) as f32,
        (f64::from(w.stat) / m) as f32,
        (f64::from(w.gram) / m) as f32,
    );
    let grads = views
        .iter()
        .map(|v| {
            (0..v.d_resized.len())
                .map(|i| {
                    w.resized * v.d_resized[i]
                        + kp * v.d_pixel[i]
                        + ks * v.d_stat[i]
                        + kg * v.d_gram[i]
                })
                .collect()
        })
        .collect();
    (t, grads)
}

/// PSNR in dB over the mask's pixels (peak 1), infinite when they agree.
pub fn masked_psnr(a: &DisplayImage, b: &DisplayImage, mask: &PartMask) -> f64 {
    let mut se = 0.0f64;
    for (i, _) in mask.inside.iter().enumerate().filter(|(_, v)| **v) {
        for c in 0..3 {
            se += f64::from(a.data[3 * i + c] - b.data[3 * i + c]).powi(2);
        }
    }
    let mse = se / (mask.count * 3).max(1) as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        -10.0 * mse.log10()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Builtin;
    use crate::util::Rng;

    /// `render + s dir`: a step along a direction, for finite differences.
    fn nudged(render: &DisplayImage, dir: &[f32], s: f32) -> DisplayImage {
        DisplayImage {
            data: render
                .data
                .iter()
                .zip(dir)
                .map(|(a, d)| a + s * d)
                .collect(),
            ..render.clone()
        }
    }

    fn random_image(w: usize, h: usize, seed: u64, lo: f32, hi: f32) -> DisplayImage {
        let mut rng = Rng::new(seed);
        DisplayImage {
            width: w,
            height: h,
            data: (0..w * h * 3).map(|_| rng.range_f32(lo, hi)).collect(),
        }
    }

    fn blob(w: usize, h: usize, part: usize, cx: f32, cy: f32, r: f32) -> PartMask {
        let inside = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                (x - cx).powi(2) + (y - cy).powi(2) < r * r
            })
            .collect();
        PartMask::new(part, inside, w).unwrap()
    }

    /// Every term's gradient against central differences along a random direction.
    #[test]
    fn term_gradients_match_finite_differences() {
        let (w, h) = (44, 36);
        // Distinct ranges, so no Gram entry sits near the kink of the L1.
        let reference = random_image(w, h, 1, 0.0, 0.4);
        let render = random_image(w, h, 2, 0.3, 0.9);
        let extractor = Builtin::new();
        let masks = vec![
            blob(w, h, 0, 14.0, 15.0, 11.0),
            blob(w, h, 2, 33.0, 20.0, 8.0),
        ];
        let target = ViewTarget::new(reference, masks, &extractor, 16).unwrap();
        let v = view_loss(&render, &target, &extractor, true).unwrap();
        let mut rng = Rng::new(3);
        let dir: Vec<f32> = (0..w * h * 3).map(|_| rng.range_f32(-1.0, 1.0)).collect();
        let at = |s: f32| view_loss(&nudged(&render, &dir, s), &target, &extractor, true).unwrap();
        let eps = 1e-3f32;
        let (p, m) = (at(eps), at(-eps));
        let dot = |g: &[f32]| {
            g.iter()
                .zip(&dir)
                .map(|(a, b)| f64::from(a * b))
                .sum::<f64>()
        };
        let checks = [
            ("resized", p.resized - m.resized, dot(&v.d_resized)),
            ("pixel", p.pixel - m.pixel, dot(&v.d_pixel)),
            ("stat", p.stat - m.stat, dot(&v.d_stat)),
            ("gram", p.gram - m.gram, dot(&v.d_gram)),
        ];
        for (name, diff, an) in checks {
            let fd = diff / (2.0 * f64::from(eps));
            assert!(
                (fd - an).abs() <= 0.02 * fd.abs().max(an.abs()) + 1e-7,
                "{name}: fd {fd} vs analytic {an}"
            );
            assert!(an.abs() > 1e-5, "{name} has no gradient");
        }
    }

    #[test]
    fn coarse_pixel_gradient_matches_finite_differences_and_sees_a_moved_line() {
        let (w, h) = (40, 30);
        let reference = random_image(w, h, 4, 0.0, 0.4);
        let render = random_image(w, h, 5, 0.3, 0.9);
        let masks = vec![
            blob(w, h, 0, 12.0, 14.0, 10.0),
            blob(w, h, 1, 30.0, 15.0, 7.0),
        ];
        let mut grad = vec![0.0f32; w * h * 3];
        coarse_pixel_l1(&render, &reference, &masks, 2.0, &mut grad);
        let mut rng = Rng::new(6);
        let dir: Vec<f32> = (0..w * h * 3).map(|_| rng.range_f32(-1.0, 1.0)).collect();
        let at = |s: f32| {
            coarse_pixel_l1(
                &nudged(&render, &dir, s),
                &reference,
                &masks,
                2.0,
                &mut vec![0.0; w * h * 3],
            )
        };
        let eps = 1e-3f32;
        let fd = (at(eps) - at(-eps)) / (2.0 * f64::from(eps));
        let an: f64 = grad.iter().zip(&dir).map(|(a, b)| f64::from(a * b)).sum();
        assert!(
            (fd - an).abs() <= 0.02 * fd.abs().max(an.abs()),
            "fd {fd} vs {an}"
        );
        // A one-pixel dark line a few pixels right of the reference's: the
        // plain L1 is the same at every such distance, the coarse one falls as
        // the line comes closer.
        let line = |x0: usize| {
            let mut img = DisplayImage::filled(w, h, [0.8; 3]);
            for y in 0..h {
                img.data[3 * (y * w + x0)..3 * (y * w + x0) + 3].fill(0.1);
            }
            img
        };
        let all = PartMask::new(0, vec![true; w * h], w).unwrap();
        let reference = line(20);
        let coarse = |x0: usize| {
            coarse_pixel_l1(
                &line(x0),
                &reference,
                std::slice::from_ref(&all),
                3.0,
                &mut vec![0.0; w * h * 3],
            )
        };
        let plain = |x0: usize| masked_l1(&line(x0), &reference, &all, &mut vec![0.0; w * h * 3]);
        assert!((plain(24) - plain(22)).abs() < 1e-9);
        assert!(coarse(22) < coarse(23) && coarse(23) < coarse(24));
    }

    #[test]
    fn terms_have_their_analytic_values() {
        let (w, h) = (16, 16);
        let reference = DisplayImage::filled(w, h, [0.5; 3]);
        // A render 0.1 brighter everywhere: every L1 is 0.1, the means differ by
        // 0.1 and the variances not at all; Gram matrices of a constant image
        // shifted differ, so only check they are positive.
        let render = DisplayImage::filled(w, h, [0.6; 3]);
        let extractor = Builtin::new();
        let mask = blob(w, h, 0, 8.0, 8.0, 5.0);
        let target =
            ViewTarget::new(reference.clone(), vec![mask.clone()], &extractor, 16).unwrap();
        let v = view_loss(&render, &target, &extractor, true).unwrap();
        assert!((v.resized - 0.1).abs() < 1e-6, "{}", v.resized);
        assert!((v.pixel - 0.1).abs() < 1e-6);
        assert!((v.stat - 0.1).abs() < 1e-6);
        assert!(v.gram > 0.0);
        // PSNR of a uniform error of 0.1 is 20 dB.
        assert!((masked_psnr(&render, &reference, &mask) - 20.0).abs() < 1e-4);
        assert!(masked_psnr(&reference, &reference, &mask).is_infinite());
        let (terms, grads) = combine(&[v], 1, &LossWeights::default());
        assert!((terms.total - (0.3 + 0.1 * terms.gram)).abs() < 1e-6);
        assert_eq!(grads[0].len(), w * h * 3);
    }

    #[test]
    fn the_pattern_score_ignores_a_parts_mean_colour_but_not_its_pattern() {
        let (w, h) = (24, 24);
        // A reference of vertical stripes two pixels wide; two parts.
        let stripes = |lo: f32, hi: f32| DisplayImage {
            width: w,
            height: h,
            data: (0..w * h)
                .flat_map(|i| [if (i % w) / 2 % 2 == 0 { lo } else { hi }; 3])
                .collect(),
        };
        let reference = stripes(0.2, 0.6);
        let extractor = Builtin::new();
        let masks = vec![blob(w, h, 0, 7.0, 7.0, 6.0), blob(w, h, 1, 16.0, 16.0, 6.0)];
        let target = ViewTarget::new(reference.clone(), masks, &extractor, 16).unwrap();
        let weights = LossWeights::default();
        let score = |render: &DisplayImage, score: Score| {
            part_scores(render, &target, &extractor, &weights, score).unwrap()
        };
        // The same stripes 0.15 brighter: the full score sees the colour,
        // the pattern score sees nothing at all.
        let brighter = stripes(0.35, 0.75);
        for ((_, full), (_, pattern)) in score(&brighter, Score::Full)
            .into_iter()
            .zip(score(&brighter, Score::Pattern))
        {
            assert!(full > 0.3, "{full}");
            assert!(pattern < 1e-6, "{pattern}");
        }
        // Both parts flat at their mean colour (a pattern too fine to
        // resolve, filtered to its mean) lose to the brighter stripes under
        // the pattern score, and beat them under the full one: the
        // blur-free choice.
        let flat = DisplayImage::filled(w, h, [0.4; 3]);
        for (k, (_, f)) in score(&flat, Score::Pattern).into_iter().enumerate() {
            assert!(f > 0.15, "{k}: {f}");
            assert!(score(&flat, Score::Full)[k].1 < score(&brighter, Score::Full)[k].1);
        }
    }
}
