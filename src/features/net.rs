//! A small sequential CNN with a hand-written adjoint: zero-padded stride-1
//! convolutions, ReLU, 2x2 max and average pooling and a per-channel affine
//! normalisation. Both extractors (the built-in random bank and VGG) are such
//! networks, so one forward/backward serves matching and the Gram loss.
//!
//! A convolution is computed band by band of image rows: the band's patches are
//! gathered into a matrix (im2col) and multiplied by the weights with
//! `matrixmultiply` (through nalgebra's safe API), bands in parallel. Its adjoint
//! with respect to the input is the convolution of the output gradient with the
//! transposed, flipped kernel, so it reuses the same code.

use super::FeatureError;
use crate::imaging::Planar;
use nalgebra::{DMatrixView, DMatrixViewMut};
use rayon::prelude::*;

/// Pixels per im2col band: large enough for an efficient matrix product, small
/// enough that the patch matrix stays in cache-friendly sizes and bands spread
/// over threads.
const BAND_PIXELS: usize = 4096;

/// A `k x k` convolution (odd `k`), zero padding, stride 1.
#[derive(Debug, Clone)]
pub(crate) struct Conv {
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    /// `cout x cin x k x k`, row-major (torch layout).
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    /// `cin x cout x k x k`: transposed and spatially flipped, for the adjoint.
    flipped: Vec<f32>,
}

impl Conv {
    pub fn new(cin: usize, cout: usize, k: usize, weight: Vec<f32>, bias: Vec<f32>) -> Self {
        let mut flipped = vec![0.0; weight.len()];
        let kk = k * k;
        for co in 0..cout {
            for ci in 0..cin {
                for d in 0..kk {
                    flipped[(ci * cout + co) * kk + (kk - 1 - d)] =
                        weight[(co * cin + ci) * kk + d];
                }
            }
        }
        Self {
            cin,
            cout,
            k,
            weight,
            bias,
            flipped,
        }
    }
}

/// One layer of a network.
#[derive(Debug, Clone)]
pub(crate) enum Op {
    /// `(x - mean[c]) / std[c]`.
    Normalize {
        mean: Vec<f32>,
        std: Vec<f32>,
    },
    Conv(Conv),
    Relu,
    /// 2x2 max pooling, stride 2; an odd last row or column is dropped (as torch does).
    MaxPool2,
    /// 2x2 average pooling, stride 2; an odd last row or column is dropped.
    AvgPool2,
    /// Per-channel mean over a `(2r + 1)^2` window, zero padded (so it is its own adjoint).
    BoxBlur(usize),
}

/// Ops in order, with the outputs that are returned as features.
#[derive(Debug, Clone)]
pub(crate) struct Network {
    pub ops: Vec<Op>,
    /// `(index of the op whose output is tapped, layer name)`, increasing.
    pub taps: Vec<(usize, String)>,
    /// Channels the input must have.
    pub in_channels: usize,
}

/// A forward pass kept for the backward pass.
#[derive(Debug, Clone)]
pub struct Trace {
    /// The tapped feature maps, in layer order.
    pub maps: Vec<Planar>,
    /// The input of every op, then the last op's output.
    acts: Vec<Planar>,
}

impl Network {
    fn check_input(&self, image: &Planar) -> Result<(), FeatureError> {
        if image.channels != self.in_channels {
            return Err(FeatureError::Channels {
                expected: self.in_channels,
                found: image.channels,
            });
        }
        let pools = self
            .ops
            .iter()
            .filter(|o| matches!(o, Op::MaxPool2 | Op::AvgPool2))
            .count();
        let min = 1usize << pools;
        if image.width < min || image.height < min {
            return Err(FeatureError::TooSmall {
                width: image.width,
                height: image.height,
                min,
            });
        }
        Ok(())
    }

    /// The tapped feature maps, without keeping what the backward pass needs.
    pub fn features(&self, image: &Planar) -> Result<Vec<Planar>, FeatureError> {
        self.check_input(image)?;
        let mut maps = Vec::with_capacity(self.taps.len());
        let mut x = image.clone();
        let mut tap = self.taps.iter().peekable();
        for (i, op) in self.ops.iter().enumerate() {
            x = forward_op(op, &x);
            while tap.next_if(|t| t.0 == i).is_some() {
                maps.push(x.clone());
            }
        }
        Ok(maps)
    }

    /// The tapped feature maps of `image` seen through `mask` (one channel,
    /// the image's size, weights in `[0, 1]`): the image is masked, the mask is
    /// pooled along with the activations, and every box blur becomes a
    /// normalised convolution, `blur(x * m) / blur(m)`, the mean over the
    /// masked pixels of its window only. A plain blur would average in the
    /// black around a thin part, the same black for every material compared
    /// with it, and wash their differences out.
    pub fn masked_features(
        &self,
        image: &Planar,
        mask: &Planar,
    ) -> Result<Vec<Planar>, FeatureError> {
        self.check_input(image)?;
        if (mask.channels, mask.width, mask.height) != (1, image.width, image.height) {
            return Err(FeatureError::MaskShape);
        }
        let mut maps = Vec::with_capacity(self.taps.len());
        let mut x = image.masked(mask).map_err(|_| FeatureError::MaskShape)?;
        let mut m = mask.clone();
        let mut tap = self.taps.iter().peekable();
        for (i, op) in self.ops.iter().enumerate() {
            x = match op {
                Op::BoxBlur(r) => normalised_blur(&x, &m, *r),
                Op::MaxPool2 | Op::AvgPool2 => {
                    m = forward_op(&Op::AvgPool2, &m);
                    forward_op(op, &x)
                }
                _ => forward_op(op, &x),
            };
            while tap.next_if(|t| t.0 == i).is_some() {
                maps.push(x.clone());
            }
        }
        Ok(maps)
    }

    /// The forward pass, keeping every activation.
    pub fn forward(&self, image: &Planar) -> Result<Trace, FeatureError> {
        self.check_input(image)?;
        let mut acts = Vec::with_capacity(self.ops.len() + 1);
        acts.push(image.clone());
        for op in &self.ops {
            let next = forward_op(op, acts.last().unwrap_or(image));
            acts.push(next);
        }
        let maps = self.taps.iter().map(|(i, _)| acts[i + 1].clone()).collect();
        Ok(Trace { maps, acts })
    }

    /// dL/dimage from dL/dfeatures (one gradient per tapped layer, shaped like it).
    pub fn backward(&self, trace: &Trace, grads: &[Planar]) -> Result<Planar, FeatureError> {
        if grads.len() != self.taps.len() {
            return Err(FeatureError::Gradients {
                expected: self.taps.len(),
                found: grads.len(),
            });
        }
        for (g, m) in grads.iter().zip(&trace.maps) {
            if (g.channels, g.width, g.height) != (m.channels, m.width, m.height) {
                return Err(FeatureError::GradientShape);
            }
        }
        let last = trace.acts.last().ok_or(FeatureError::GradientShape)?;
        let mut g = Planar::zeros(last.channels, last.width, last.height);
        for (i, op) in self.ops.iter().enumerate().rev() {
            for (t, (_, _)) in self.taps.iter().enumerate().filter(|(_, tap)| tap.0 == i) {
                for (a, b) in g.data.iter_mut().zip(&grads[t].data) {
                    *a += b;
                }
            }
            g = backward_op(op, &trace.acts[i], &trace.acts[i + 1], &g);
        }
        Ok(g)
    }
}

fn forward_op(op: &Op, x: &Planar) -> Planar {
    match op {
        Op::Normalize { mean, std } => {
            let n = x.width * x.height;
            let mut y = x.clone();
            for (c, plane) in y.data.chunks_mut(n).enumerate() {
                let (m, s) = (mean[c % mean.len()], std[c % std.len()]);
                plane.iter_mut().for_each(|v| *v = (*v - m) / s);
            }
            y
        }
        Op::Conv(conv) => convolve(x, conv.cout, conv.k, &conv.weight, Some(&conv.bias)),
        Op::Relu => {
            let mut y = x.clone();
            y.data.par_iter_mut().for_each(|v| *v = v.max(0.0));
            y
        }
        Op::MaxPool2 => pool(x, |a, b, c, d| a.max(b).max(c).max(d)),
        Op::AvgPool2 => pool(x, |a, b, c, d| 0.25 * (a + b + c + d)),
        Op::BoxBlur(r) => box_blur(x, *r),
    }
}

/// `blur(x * m) / blur(m)` per channel, with `m` a one-channel weight map the
/// size of `x`: the `m`-weighted mean over the `(2r + 1)^2` window around
/// each pixel, clipped at the edges; zero where the window holds no weight.
pub(crate) fn normalised_blur(x: &Planar, m: &Planar, r: usize) -> Planar {
    let n = x.width * x.height;
    let weight = box_blur(m, r);
    let mut weighted = x.clone();
    for plane in weighted.data.chunks_mut(n) {
        plane.iter_mut().zip(&m.data).for_each(|(v, w)| *v *= w);
    }
    let mut y = box_blur(&weighted, r);
    for plane in y.data.chunks_mut(n) {
        for (v, &w) in plane.iter_mut().zip(&weight.data) {
            *v = if w > 1e-6 { *v / w } else { 0.0 };
        }
    }
    y
}

/// Separable box filter with zero padding and a fixed `1 / (2r + 1)^2` weight.
pub(crate) fn box_blur(x: &Planar, r: usize) -> Planar {
    let (w, h) = (x.width, x.height);
    let norm = 1.0 / ((2 * r + 1) * (2 * r + 1)) as f32;
    let mut y = Planar::zeros(x.channels, w, h);
    y.data
        .par_chunks_mut(w * h)
        .enumerate()
        .for_each(|(c, plane)| {
            let src = &x.data[c * w * h..(c + 1) * w * h];
            let mut rows = vec![0.0f32; w * h];
            for yy in 0..h {
                let row = &src[yy * w..(yy + 1) * w];
                let mut acc: f32 = row[..r.min(w)].iter().sum();
                for xx in 0..w {
                    if xx + r < w {
                        acc += row[xx + r];
                    }
                    rows[yy * w + xx] = acc;
                    if xx >= r {
                        acc -= row[xx - r];
                    }
                }
            }
            for xx in 0..w {
                let mut acc: f32 = (0..r.min(h)).map(|yy| rows[yy * w + xx]).sum();
                for yy in 0..h {
                    if yy + r < h {
                        acc += rows[(yy + r) * w + xx];
                    }
                    plane[yy * w + xx] = acc * norm;
                    if yy >= r {
                        acc -= rows[(yy - r) * w + xx];
                    }
                }
            }
        });
    y
}

fn backward_op(op: &Op, x: &Planar, y: &Planar, g: &Planar) -> Planar {
    match op {
        Op::Normalize { std, .. } => {
            let n = x.width * x.height;
            let mut out = g.clone();
            for (c, plane) in out.data.chunks_mut(n).enumerate() {
                let s = std[c % std.len()];
                plane.iter_mut().for_each(|v| *v /= s);
            }
            out
        }
        Op::Conv(conv) => convolve(g, conv.cin, conv.k, &conv.flipped, None),
        Op::BoxBlur(r) => box_blur(g, *r),
        Op::Relu => {
            let mut out = g.clone();
            out.data
                .par_iter_mut()
                .zip(&y.data)
                .for_each(|(v, &o)| *v = if o > 0.0 { *v } else { 0.0 });
            out
        }
        Op::MaxPool2 | Op::AvgPool2 => {
            let avg = matches!(op, Op::AvgPool2);
            let mut out = Planar::zeros(x.channels, x.width, x.height);
            let (w, h) = (x.width, x.height);
            let (pw, ph) = (g.width, g.height);
            out.data
                .par_chunks_mut(w * h)
                .enumerate()
                .for_each(|(c, plane)| {
                    let src = &x.data[c * w * h..(c + 1) * w * h];
                    for py in 0..ph {
                        for px in 0..pw {
                            let gv = g.data[(c * ph + py) * pw + px];
                            let idx = [
                                2 * py * w + 2 * px,
                                2 * py * w + 2 * px + 1,
                                (2 * py + 1) * w + 2 * px,
                                (2 * py + 1) * w + 2 * px + 1,
                            ];
                            if avg {
                                idx.iter().for_each(|&i| plane[i] += 0.25 * gv);
                            } else {
                                // The first maximum takes the gradient, as in torch.
                                let best = idx
                                    .iter()
                                    .copied()
                                    .fold(idx[0], |b, i| if src[i] > src[b] { i } else { b });
                                plane[best] += gv;
                            }
                        }
                    }
                });
            out
        }
    }
}

fn pool(x: &Planar, f: impl Fn(f32, f32, f32, f32) -> f32 + Sync) -> Planar {
    let (w, h) = (x.width, x.height);
    let (pw, ph) = (w / 2, h / 2);
    let mut y = Planar::zeros(x.channels, pw, ph);
    y.data
        .par_chunks_mut(pw * ph)
        .enumerate()
        .for_each(|(c, plane)| {
            let src = &x.data[c * w * h..(c + 1) * w * h];
            for py in 0..ph {
                for px in 0..pw {
                    let (a, b) = (src[2 * py * w + 2 * px], src[2 * py * w + 2 * px + 1]);
                    let (cc, d) = (
                        src[(2 * py + 1) * w + 2 * px],
                        src[(2 * py + 1) * w + 2 * px + 1],
                    );
                    plane[py * pw + px] = f(a, b, cc, d);
                }
            }
        });
    y
}

/// `y[co] = bias[co] + sum_ci w[co, ci] * x[ci]` (correlation, zero padding).
fn convolve(x: &Planar, cout: usize, k: usize, weight: &[f32], bias: Option<&[f32]>) -> Planar {
    let (w, h, cin) = (x.width, x.height, x.channels);
    let r = k / 2;
    let taps = cin * k * k;
    let rows_per_band = (BAND_PIXELS / w.max(1)).clamp(1, h.max(1));
    let bands: Vec<(usize, usize)> = (0..h)
        .step_by(rows_per_band)
        .map(|y0| (y0, (y0 + rows_per_band).min(h)))
        .collect();
    let results: Vec<Vec<f32>> = bands
        .par_iter()
        .map(|&(y0, y1)| {
            let p = (y1 - y0) * w;
            // Column-major p x taps: column t holds, for every pixel of the band,
            // the input value under kernel tap t.
            let mut cols = vec![0.0f32; p * taps];
            for ci in 0..cin {
                let plane = &x.data[ci * w * h..(ci + 1) * w * h];
                for ky in 0..k {
                    for kx in 0..k {
                        let col = &mut cols[((ci * k + ky) * k + kx) * p..][..p];
                        let (x_lo, x_hi) =
                            (r.saturating_sub(kx), (w + r).saturating_sub(kx).min(w));
                        if x_lo >= x_hi {
                            continue;
                        }
                        for yy in y0..y1 {
                            let Some(sy) = (yy + ky).checked_sub(r).filter(|&s| s < h) else {
                                continue;
                            };
                            let dst = &mut col[(yy - y0) * w..(yy - y0 + 1) * w];
                            let src = &plane[sy * w..(sy + 1) * w];
                            dst[x_lo..x_hi].copy_from_slice(&src[x_lo + kx - r..x_hi + kx - r]);
                        }
                    }
                }
            }
            let mut out = vec![0.0f32; p * cout];
            let a = DMatrixView::from_slice(&cols, p, taps);
            // The torch layout `cout x taps` row-major is `taps x cout` column-major.
            let b = DMatrixView::from_slice(weight, taps, cout);
            DMatrixViewMut::from_slice(&mut out, p, cout).gemm(1.0, &a, &b, 0.0);
            out
        })
        .collect();
    let mut y = Planar::zeros(cout, w, h);
    y.data
        .par_chunks_mut(w * h)
        .enumerate()
        .for_each(|(co, plane)| {
            let b = bias.map_or(0.0, |b| b[co]);
            for (&(y0, y1), out) in bands.iter().zip(&results) {
                let p = (y1 - y0) * w;
                for (d, s) in plane[y0 * w..y1 * w]
                    .iter_mut()
                    .zip(&out[co * p..(co + 1) * p])
                {
                    *d = s + b;
                }
            }
        });
    y
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::util::Rng;

    pub fn random_planar(c: usize, w: usize, h: usize, seed: u64) -> Planar {
        let mut rng = Rng::new(seed);
        Planar::from_fn(c, w, h, |_, _, _| 0.0).map_data(|_| rng.next_f32())
    }

    impl Planar {
        pub fn map_data(mut self, mut f: impl FnMut(f32) -> f32) -> Self {
            self.data.iter_mut().for_each(|v| *v = f(*v));
            self
        }
    }

    /// Direct evaluation of the convolution sum.
    fn conv_oracle(x: &Planar, conv: &Conv) -> Planar {
        let r = conv.k as i64 / 2;
        Planar::from_fn(conv.cout, x.width, x.height, |co, px, py| {
            let mut s = conv.bias[co];
            for ci in 0..conv.cin {
                for ky in 0..conv.k {
                    for kx in 0..conv.k {
                        let (sx, sy) = (px as i64 + kx as i64 - r, py as i64 + ky as i64 - r);
                        if (0..x.width as i64).contains(&sx) && (0..x.height as i64).contains(&sy) {
                            s += conv.weight[((co * conv.cin + ci) * conv.k + ky) * conv.k + kx]
                                * x.get(ci, sx as u32, sy as u32);
                        }
                    }
                }
            }
            s
        })
    }

    fn random_conv(cin: usize, cout: usize, k: usize, seed: u64) -> Conv {
        let mut rng = Rng::new(seed);
        let w = (0..cout * cin * k * k)
            .map(|_| rng.normal() as f32)
            .collect();
        let b = (0..cout).map(|_| rng.normal() as f32).collect();
        Conv::new(cin, cout, k, w, b)
    }

    #[test]
    fn box_blur_matches_window_means() {
        let x = random_planar(2, 9, 7, 3);
        for r in [1, 2, 4] {
            let fast = box_blur(&x, r);
            let slow = Planar::from_fn(2, 9, 7, |c, px, py| {
                let mut s = 0.0;
                for yy in py.saturating_sub(r)..(py + r + 1).min(7) {
                    for xx in px.saturating_sub(r)..(px + r + 1).min(9) {
                        s += x.get(c, xx as u32, yy as u32);
                    }
                }
                s / ((2 * r + 1) * (2 * r + 1)) as f32
            });
            let worst = fast
                .data
                .iter()
                .zip(&slow.data)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(worst < 1e-5, "radius {r}: {worst}");
        }
    }

    #[test]
    fn normalised_blur_is_the_mean_over_masked_pixels() {
        let x = random_planar(2, 9, 7, 5);
        let m = random_planar(1, 9, 7, 6).map_data(|v| if v < 0.4 { 0.0 } else { v });
        let r = 2;
        let fast = normalised_blur(&x, &m, r);
        let slow = Planar::from_fn(2, 9, 7, |c, px, py| {
            let (mut s, mut w) = (0.0, 0.0);
            for yy in py.saturating_sub(r)..(py + r + 1).min(7) {
                for xx in px.saturating_sub(r)..(px + r + 1).min(9) {
                    let mw = m.get(0, xx as u32, yy as u32);
                    s += mw * x.get(c, xx as u32, yy as u32);
                    w += mw;
                }
            }
            if w > 0.0 { s / w } else { 0.0 }
        });
        for (a, b) in fast.data.iter().zip(&slow.data) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    /// Conv, ReLU, blur; pool; conv, ReLU, blur: the shape of the built-in extractor.
    fn blurred_net() -> Network {
        Network {
            ops: vec![
                Op::Conv(random_conv(3, 4, 3, 7)),
                Op::Relu,
                Op::BoxBlur(3),
                Op::AvgPool2,
                Op::Conv(random_conv(4, 4, 3, 8)),
                Op::Relu,
                Op::BoxBlur(2),
            ],
            taps: vec![(2, "a".into()), (6, "b".into())],
            in_channels: 3,
        }
    }

    #[test]
    fn masked_features_with_a_full_mask_are_the_features() {
        let net = blurred_net();
        let x = random_planar(3, 12, 10, 1);
        let ones = Planar::from_fn(1, 12, 10, |_, _, _| 1.0);
        let plain = net.features(&x).unwrap();
        let masked = net.masked_features(&x, &ones).unwrap();
        for (p, m) in plain.iter().zip(&masked) {
            assert_eq!(
                (p.channels, p.width, p.height),
                (m.channels, m.width, m.height)
            );
            // Zero padding at the image border is not masking: inside, the
            // window sums agree, and at the border a normalised blur divides
            // by the pixels that exist where the plain one divides by the window.
            let (w, h) = (p.width, p.height);
            for c in 0..p.channels {
                for y in 3..h.saturating_sub(3) {
                    for x in 3..w.saturating_sub(3) {
                        let (a, b) = (p.data[(c * h + y) * w + x], m.data[(c * h + y) * w + x]);
                        assert!((a - b).abs() < 1e-4 * (1.0 + a.abs()), "{a} vs {b}");
                    }
                }
            }
        }
        assert!(matches!(
            net.masked_features(&x, &random_planar(1, 5, 5, 1)),
            Err(FeatureError::MaskShape)
        ));
    }

    #[test]
    fn masked_features_of_a_thin_part_do_not_average_in_the_black() {
        // A bright and a dark texture on a 2-pixel-wide part: with the plain
        // blur, most of every window is the black around the part, the same
        // for both, and their features come out much closer.
        let net = blurred_net();
        let mask = Planar::from_fn(
            1,
            24,
            24,
            |_, x, _| if (11..13).contains(&x) { 1.0 } else { 0.0 },
        );
        let texture = |gain: f32| random_planar(3, 24, 24, 3).map_data(|v| gain * v);
        let distance = |a: &[Planar], b: &[Planar]| -> f32 {
            let f = &a[0];
            let n = f.width * f.height;
            (0..f.channels)
                .flat_map(|c| (0..n).map(move |i| (c, i)))
                .filter(|&(_, i)| mask.data[i] > 0.0)
                .map(|(c, i)| (a[0].data[c * n + i] - b[0].data[c * n + i]).powi(2))
                .sum()
        };
        let (bright, dark) = (texture(1.0), texture(0.3));
        let plain = distance(
            &net.features(&bright.masked(&mask).unwrap()).unwrap(),
            &net.features(&dark.masked(&mask).unwrap()).unwrap(),
        );
        let masked = distance(
            &net.masked_features(&bright, &mask).unwrap(),
            &net.masked_features(&dark, &mask).unwrap(),
        );
        assert!(masked > 4.0 * plain, "masked {masked} vs plain {plain}");
        // What lies off the part does not count at all.
        let other = random_planar(3, 24, 24, 9);
        let mixed = Planar::from_fn(3, 24, 24, |c, x, y| {
            if mask.get(0, x as u32, y as u32) > 0.0 {
                bright.get(c, x as u32, y as u32)
            } else {
                other.get(c, x as u32, y as u32)
            }
        });
        assert_eq!(
            net.masked_features(&mixed, &mask).unwrap(),
            net.masked_features(&bright, &mask).unwrap()
        );
    }

    #[test]
    fn convolution_matches_direct_sum_across_band_edges() {
        // Width 70 makes bands of 58 rows, so a 130-row image has three bands.
        for (cin, cout, k, w, h) in [
            (3, 7, 3, 70, 130),
            (2, 6, 5, 9, 4),
            (1, 8, 1, 6, 6),
            (4, 6, 7, 3, 2),
        ] {
            let x = random_planar(cin, w, h, 1);
            let conv = random_conv(cin, cout, k, 2);
            let fast = convolve(&x, cout, k, &conv.weight, Some(&conv.bias));
            let slow = conv_oracle(&x, &conv);
            let worst = fast
                .data
                .iter()
                .zip(&slow.data)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(worst < 1e-4, "{cin}->{cout} k{k} {w}x{h}: {worst}");
        }
    }

    /// `<grad, v>` against the central difference of `L(x) = sum_l <R_l, F_l(x)>`
    /// along random directions `v`. ReLU and max pooling have kinks, and a step
    /// that crosses one spoils that one difference, so 4 of 5 directions must agree.
    pub fn check_directional_derivative(net: &Network, x: &Planar, seed: u64) {
        let trace = net.forward(x).unwrap();
        let probes: Vec<Planar> = trace
            .maps
            .iter()
            .enumerate()
            .map(|(i, m)| {
                random_planar(m.channels, m.width, m.height, seed + i as u64).map_data(|v| v - 0.5)
            })
            .collect();
        let loss = |img: &Planar| -> f64 {
            net.features(img)
                .unwrap()
                .iter()
                .zip(&probes)
                .map(|(f, p)| {
                    f.data
                        .iter()
                        .zip(&p.data)
                        .map(|(a, b)| f64::from(a * b))
                        .sum::<f64>()
                })
                .sum()
        };
        let grad = net.backward(&trace, &probes).unwrap();
        let mut report = Vec::new();
        for trial in 0..5 {
            let v = random_planar(x.channels, x.width, x.height, seed * 31 + trial)
                .map_data(|v| v - 0.5);
            let eps = 2e-4f32;
            let shifted = |s: f32| {
                let mut y = x.clone();
                y.data
                    .iter_mut()
                    .zip(&v.data)
                    .for_each(|(a, b)| *a += s * b);
                y
            };
            let fd = (loss(&shifted(eps)) - loss(&shifted(-eps))) / (2.0 * f64::from(eps));
            let an: f64 = grad
                .data
                .iter()
                .zip(&v.data)
                .map(|(a, b)| f64::from(a * b))
                .sum();
            // f32 rounding in deep sums is absolute, not relative: measure the error
            // against the size of the directional derivative's terms too.
            let norm = |p: &Planar| p.data.iter().map(|a| f64::from(a * a)).sum::<f64>().sqrt();
            let scale = fd.abs().max(an.abs()).max(0.05 * norm(&grad) * norm(&v));
            report.push(((fd - an).abs() / scale < 0.02, fd, an));
        }
        let agree = report.iter().filter(|r| r.0).count();
        assert!(agree >= 4, "finite differences vs adjoint: {report:?}");
    }

    #[test]
    fn adjoint_matches_finite_differences_through_every_op() {
        let net = Network {
            ops: vec![
                Op::Normalize {
                    mean: vec![0.4, 0.5, 0.6],
                    std: vec![0.2, 0.3, 0.25],
                },
                Op::Conv(random_conv(3, 5, 3, 3)),
                Op::Relu,
                Op::MaxPool2,
                Op::Conv(random_conv(5, 4, 5, 4)),
                Op::Relu,
                Op::AvgPool2,
                Op::Conv(random_conv(4, 3, 1, 5)),
                Op::BoxBlur(2),
            ],
            taps: vec![(2, "a".into()), (5, "b".into()), (8, "c".into())],
            in_channels: 3,
        };
        check_directional_derivative(&net, &random_planar(3, 13, 10, 9), 11);
    }
}
