//! Spatial filters: Gaussian blur, warps (by a height's gradient, or along a
//! direction by a height), transforms (tiling, quarter turns, offset) and
//! height to normal.
//!
//! All lookups wrap around the tile. Sizes are in tile units (a blur sigma of
//! 0.01 is a hundredth of the tile at any resolution), so a graph evaluated at
//! 512 and at 2048 gives the same picture. Sampling is bilinear; its adjoint
//! scatters gradients back with [`par_scatter`].

use super::{Image, InKind, OpSpec, OutKind, P, choice, float, input, int};
use crate::material::image::{par_rows_multi, par_rows_sum, par_scatter, splat};

/// Largest blur sigma, in pixels, run at full resolution; wider blurs run on a
/// 2x2-box-downsampled copy and are bilinearly upsampled, which costs a few
/// taps per pixel whatever the sigma.
const BLUR_MAX_PX: f32 = 2.0;

/// Variance (in coarse pixels squared) that the box downsampling and the
/// bilinear upsampling add on their own; subtracted from the coarse blur.
const RESAMPLE_VARIANCE: f32 = 0.25;

/// Smallest coarse sigma, in pixels, so the kernel never degenerates.
const BLUR_MIN_PX: f32 = 0.3;

pub static BLUR: OpSpec = OpSpec {
    name: "blur",
    doc: "Gaussian blur (wraps around the tile)",
    inputs: &[input("input", InKind::Any)],
    params: &[float(
        "sigma",
        0.0005,
        0.1,
        0.005,
        "standard deviation, in tiles",
    )],
    output: OutKind::AsInput,
    forward: |p, ins, _| {
        let x = ins[0].expect("input");
        let plan = BlurPlan::new(p.f("sigma"), x.n);
        let z = plan.down(x);
        let (k, _) = kernel(plan.sigma_px);
        let y = blur_y(&blur_x(&z, &k), &k);
        plan.up(&y, x.n)
    },
    adjoint: |p, ins, _, d, g| {
        let x = ins[0].expect("input");
        let plan = BlurPlan::new(p.f("sigma"), x.n);
        let z = plan.down(x);
        let (k, dk) = kernel(plan.sigma_px);
        let gc = plan.up_adjoint(d);
        // d/dsigma of By(Bx z): <gc, By'(Bx z)> + <By gc, Bx' z> (both passes are
        // symmetric convolutions, so each is its own transpose).
        let bxz = blur_x(&z, &k);
        let byg = blur_y(&gc, &k);
        let ds = dot(&gc, &blur_y(&bxz, &dk)) + dot(&byg, &blur_x(&z, &dk));
        g.add("sigma", ds * plan.dsigma as f64);
        vec![Some(plan.down_adjoint(&blur_x(&byg, &k), x.n))]
    },
};

struct BlurPlan {
    levels: usize,
    /// Sigma at the coarse level, in its pixels.
    sigma_px: f32,
    /// d sigma_px / d sigma.
    dsigma: f32,
}

impl BlurPlan {
    fn new(sigma: f32, n: usize) -> Self {
        let (mut levels, mut m) = (0, n);
        while sigma * m as f32 > BLUR_MAX_PX && m % 2 == 0 && m / 2 >= 8 {
            m /= 2;
            levels += 1;
        }
        let s = sigma * m as f32;
        if levels == 0 {
            return Self {
                levels,
                sigma_px: s.max(BLUR_MIN_PX),
                dsigma: if s > BLUR_MIN_PX { m as f32 } else { 0.0 },
            };
        }
        let v = s * s - RESAMPLE_VARIANCE;
        if v > BLUR_MIN_PX * BLUR_MIN_PX {
            let se = v.sqrt();
            Self {
                levels,
                sigma_px: se,
                dsigma: s * m as f32 / se,
            }
        } else {
            Self {
                levels,
                sigma_px: BLUR_MIN_PX,
                dsigma: 0.0,
            }
        }
    }

    fn down(&self, x: &Image) -> Image {
        let mut z = x.clone();
        for _ in 0..self.levels {
            z = downsample(&z);
        }
        z
    }

    fn down_adjoint(&self, g: &Image, n: usize) -> Image {
        let mut z = g.clone();
        while z.n < n {
            z = downsample_adjoint(&z);
        }
        z
    }

    fn up(&self, y: &Image, n: usize) -> Image {
        if self.levels == 0 {
            return y.clone();
        }
        let r = y.n as f32 / n as f32;
        Image::from_rows(n, y.c, |j, row| {
            let yc = (j as f32 + 0.5) * r - 0.5;
            for i in 0..n {
                let xc = (i as f32 + 0.5) * r - 0.5;
                y.sample(xc, yc, &mut row[i * y.c..(i + 1) * y.c]);
            }
        })
    }

    fn up_adjoint(&self, d: &Image) -> Image {
        if self.levels == 0 {
            return d.clone();
        }
        let (n, c) = (d.n, d.c);
        let m = n >> self.levels;
        let r = m as f32 / n as f32;
        let (buf, _) = par_scatter(n, m * m * c, 0, |j, buf, _| {
            let yc = (j as f32 + 0.5) * r - 0.5;
            for i in 0..n {
                let xc = (i as f32 + 0.5) * r - 0.5;
                splat(
                    buf,
                    m,
                    c,
                    xc,
                    yc,
                    &d.data[(j * n + i) * c..(j * n + i + 1) * c],
                );
            }
        });
        Image { n: m, c, data: buf }
    }
}

fn dot(a: &Image, b: &Image) -> f64 {
    let w = a.row_len();
    par_rows_sum(a.n, 1, |j, acc| {
        acc[0] += a.data[j * w..(j + 1) * w]
            .iter()
            .zip(&b.data[j * w..(j + 1) * w])
            .map(|(x, y)| (*x * *y) as f64)
            .sum::<f64>();
    })[0]
}

/// 2x2 box average (the side must be even).
pub(crate) fn downsample(x: &Image) -> Image {
    let (m, c) = (x.n / 2, x.c);
    Image::from_rows(m, c, |j, row| {
        for i in 0..m {
            for k in 0..c {
                let at = |a: usize, b: usize| x.data[((2 * j + b) * x.n + 2 * i + a) * c + k];
                row[i * c + k] = 0.25 * (at(0, 0) + at(1, 0) + at(0, 1) + at(1, 1));
            }
        }
    })
}

/// Transpose of [`downsample`].
pub(crate) fn downsample_adjoint(g: &Image) -> Image {
    let (n, c) = (g.n * 2, g.c);
    Image::from_rows(n, c, |j, row| {
        for i in 0..n {
            for k in 0..c {
                row[i * c + k] = 0.25 * g.data[((j / 2) * g.n + i / 2) * c + k];
            }
        }
    })
}

/// Normalised Gaussian taps for offsets `-r..=r` and their derivative w.r.t. sigma.
fn kernel(s: f32) -> (Vec<f32>, Vec<f32>) {
    let r = (3.0 * s).ceil().max(1.0) as i64;
    let e: Vec<f64> = (-r..=r)
        .map(|k| (-(k * k) as f64 / (2.0 * (s * s) as f64)).exp())
        .collect();
    let z: f64 = e.iter().sum();
    let w: Vec<f64> = e.iter().map(|v| v / z).collect();
    let s3 = (s as f64).powi(3);
    let mean_k2: f64 = (-r..=r).zip(&w).map(|(k, w)| (k * k) as f64 * w).sum();
    let dw = (-r..=r)
        .zip(&w)
        .map(|(k, w)| (w * ((k * k) as f64 - mean_k2) / s3) as f32)
        .collect();
    (w.into_iter().map(|v| v as f32).collect(), dw)
}

fn blur_x(x: &Image, k: &[f32]) -> Image {
    let (n, c) = (x.n, x.c);
    let r = k.len() / 2;
    Image::from_rows(n, c, |j, row| {
        // The row with `r` wrapped pixels on each side, so the taps need no
        // wrapping of their own.
        let src = &x.data[j * n * c..(j + 1) * n * c];
        let padded: Vec<f32> = (0..n + 2 * r)
            .flat_map(|t| {
                let s = (t + n * (r / n + 1) - r) % n;
                src[s * c..s * c + c].iter().copied()
            })
            .collect();
        for (i, px) in row.chunks_mut(c).enumerate() {
            let window = &padded[i * c..(i + k.len()) * c];
            for (w, tap) in k.iter().zip(window.chunks(c)) {
                px.iter_mut().zip(tap).for_each(|(o, v)| *o += w * v);
            }
        }
    })
}

fn blur_y(x: &Image, k: &[f32]) -> Image {
    blur_x(&x.transpose(), k).transpose()
}

/// Pixel step of the warp's height gradient stencil: fixed in tile units
/// (1/512 of the tile) so that the warp does not change with resolution.
fn stencil_step(n: usize) -> usize {
    (n / 512).max(1)
}

/// The neighbours `k` pixels before and after `i` on a wrapped axis of `n`
/// pixels (`k <= n`), without the integer divisions of `%`: this runs for
/// every pixel of every warp.
#[inline]
fn wrapped_neighbours(i: usize, k: usize, n: usize) -> (usize, usize) {
    let before = if i >= k { i - k } else { i + n - k };
    let after = if i + k >= n { i + k - n } else { i + k };
    (before, after)
}

/// Central-difference gradient of a grey image, in tile units, with a stencil
/// of `k` pixels: (d/du, d/dv) per pixel.
fn gradient(h: &Image, k: usize) -> Image {
    let n = h.n;
    let scale = n as f32 / (2 * k) as f32;
    Image::from_rows(n, 2, |j, row| {
        let (jm, jp) = wrapped_neighbours(j, k, n);
        for i in 0..n {
            let (im, ip) = wrapped_neighbours(i, k, n);
            row[2 * i] = (h.data[j * n + ip] - h.data[j * n + im]) * scale;
            row[2 * i + 1] = (h.data[jp * n + i] - h.data[jm * n + i]) * scale;
        }
    })
}

/// Transpose of [`gradient`]: from gradients w.r.t. (d/du, d/dv) per pixel to
/// gradients w.r.t. the height.
fn gradient_adjoint(dg: &Image, k: usize) -> Image {
    let n = dg.n;
    let scale = n as f32 / (2 * k) as f32;
    Image::from_rows(n, 1, |j, row| {
        let (jm, jp) = wrapped_neighbours(j, k, n);
        for (i, o) in row.iter_mut().enumerate() {
            let (im, ip) = wrapped_neighbours(i, k, n);
            *o = (dg.data[2 * (j * n + im)] - dg.data[2 * (j * n + ip)]
                + dg.data[2 * (jm * n + i) + 1]
                - dg.data[2 * (jp * n + i) + 1])
                * scale;
        }
    })
}

/// Shared adjoint of the warps: the output samples `src` at pixel position
/// `pos(i, j) -> (x, y)`. Returns the source gradient and, per pixel,
/// `(dL/dx, dL/dy)`.
fn sample_adjoint(
    src: &Image,
    d: &Image,
    pos: impl Fn(usize, usize) -> (f32, f32) + Sync,
) -> (Image, Image) {
    let (n, c) = (src.n, src.c);
    let (buf, _) = par_scatter(n, n * n * c, 0, |j, buf, _| {
        for i in 0..n {
            let (x, y) = pos(i, j);
            splat(
                buf,
                n,
                c,
                x,
                y,
                &d.data[(j * n + i) * c..(j * n + i + 1) * c],
            );
        }
    });
    let mut dpos = Image::zeros(n, 2);
    par_rows_multi(&mut [&mut dpos], 0, |j, rows, _| {
        let mut gx = [0.0f32; 3];
        let mut gy = [0.0f32; 3];
        for i in 0..n {
            let (x, y) = pos(i, j);
            src.sample_grad(x, y, &mut gx, &mut gy);
            let dd = &d.data[(j * n + i) * c..(j * n + i + 1) * c];
            rows[0][2 * i] = (0..c).map(|k| dd[k] * gx[k]).sum();
            rows[0][2 * i + 1] = (0..c).map(|k| dd[k] * gy[k]).sum();
        }
    });
    (Image { n, c, data: buf }, dpos)
}

fn resample(src: &Image, n: usize, pos: impl Fn(usize, usize) -> (f32, f32) + Sync) -> Image {
    let c = src.c;
    Image::from_rows(n, c, |j, row| {
        for i in 0..n {
            let (x, y) = pos(i, j);
            src.sample(x, y, &mut row[i * c..(i + 1) * c]);
        }
    })
}

pub static WARP: OpSpec = OpSpec {
    name: "warp",
    doc: "displaces the input along the gradient of a height input (swirls, grain, cracks)",
    inputs: &[input("input", InKind::Any), input("height", InKind::Grey)],
    params: &[float(
        "intensity",
        0.0,
        0.05,
        0.01,
        "displacement per unit slope, in tiles",
    )],
    output: OutKind::AsInput,
    forward: |p, ins, n| {
        let (src, h) = (ins[0].expect("input"), ins[1].expect("height"));
        let grad = gradient(h, stencil_step(n));
        let s = p.f("intensity") * n as f32;
        resample(src, n, |i, j| {
            let b = 2 * (j * n + i);
            (i as f32 + s * grad.data[b], j as f32 + s * grad.data[b + 1])
        })
    },
    adjoint: |p, ins, _, d, g| {
        let (src, h) = (ins[0].expect("input"), ins[1].expect("height"));
        let n = src.n;
        let k = stencil_step(n);
        let grad = gradient(h, k);
        let inten = p.f("intensity");
        let s = inten * n as f32;
        let (dsrc, mut dpos) = sample_adjoint(src, d, |i, j| {
            let b = 2 * (j * n + i);
            (i as f32 + s * grad.data[b], j as f32 + s * grad.data[b + 1])
        });
        let di: f64 = dpos
            .data
            .iter()
            .zip(&grad.data)
            .map(|(a, b)| (*a * *b) as f64)
            .sum();
        g.add("intensity", di * n as f64);
        dpos.data.iter_mut().for_each(|v| *v *= s);
        vec![Some(dsrc), Some(gradient_adjoint(&dpos, k))]
    },
};

pub static DIRECTIONAL_WARP: OpSpec = OpSpec {
    name: "directional_warp",
    doc: "displaces the input along a fixed direction, by a distance proportional to a height input",
    inputs: &[input("input", InKind::Any), input("height", InKind::Grey)],
    params: &[
        float(
            "intensity",
            0.0,
            0.2,
            0.05,
            "displacement at height 1, in tiles",
        ),
        float(
            "angle",
            0.0,
            1.0,
            0.0,
            "direction, in turns (0: along u, 0.25: along v)",
        ),
    ],
    output: OutKind::AsInput,
    forward: |p, ins, n| {
        let (src, h) = (ins[0].expect("input"), ins[1].expect("height"));
        let (sn, cs) = (p.f("angle") * std::f32::consts::TAU).sin_cos();
        let s = p.f("intensity") * n as f32;
        resample(src, n, |i, j| {
            let hv = h.data[j * n + i] * s;
            (i as f32 + hv * cs, j as f32 + hv * sn)
        })
    },
    adjoint: |p, ins, _, d, g| {
        let (src, h) = (ins[0].expect("input"), ins[1].expect("height"));
        let n = src.n;
        let th = p.f("angle") * std::f32::consts::TAU;
        let (sn, cs) = th.sin_cos();
        let inten = p.f("intensity");
        let s = inten * n as f32;
        let (dsrc, dpos) = sample_adjoint(src, d, |i, j| {
            let hv = h.data[j * n + i] * s;
            (i as f32 + hv * cs, j as f32 + hv * sn)
        });
        let mut dh = Image::zeros(n, 1);
        let sums = par_rows_multi(&mut [&mut dh], 2, |j, rows, acc| {
            #[allow(clippy::needless_range_loop)] // several arrays share the index
            for i in 0..n {
                let (dx, dy) = (dpos.data[2 * (j * n + i)], dpos.data[2 * (j * n + i) + 1]);
                let hv = h.data[j * n + i];
                let along = dx * cs + dy * sn;
                rows[0][i] = along * s;
                acc[0] += (along * hv) as f64 * n as f64;
                acc[1] += ((-dx * sn + dy * cs) * hv * s) as f64 * std::f64::consts::TAU;
            }
        });
        g.add("intensity", sums[0]);
        g.add("angle", sums[1]);
        vec![Some(dsrc), Some(dh)]
    },
};

const ROTATIONS: &[&str] = &["0", "90", "180", "270"];

/// The pixel position transform samples for output pixel `(i, j)`.
fn transform_pos(p: &P<'_>, n: usize) -> impl Fn(usize, usize) -> (f32, f32) + Sync {
    let (tx, ty) = (p.int("tile_x").max(1) as f32, p.int("tile_y").max(1) as f32);
    let rot = p.choice("rotation");
    let (ox, oy) = (p.f("offset_x"), p.f("offset_y"));
    let nf = n as f32;
    move |i, j| {
        let (qx, qy) = (((i as f32 + 0.5) / nf) * tx, ((j as f32 + 0.5) / nf) * ty);
        let (rx, ry) = match rot {
            0 => (qx, qy),
            1 => (qy, -qx),
            2 => (-qx, -qy),
            _ => (-qy, qx),
        };
        ((rx + ox) * nf - 0.5, (ry + oy) * nf - 0.5)
    }
}

pub static TRANSFORM: OpSpec = OpSpec {
    name: "transform",
    doc: "tiles the input a whole number of times, turns it by quarter turns and offsets it (all keep the tiling)",
    inputs: &[input("input", InKind::Any)],
    params: &[
        int("tile_x", 1, 64, 1, "repeats across"),
        int("tile_y", 1, 64, 1, "repeats down"),
        choice(
            "rotation",
            ROTATIONS,
            "quarter turns: `0`, `90`, `180` or `270`",
        ),
        float("offset_x", 0.0, 1.0, 0.0, "shift across, in tiles"),
        float("offset_y", 0.0, 1.0, 0.0, "shift down, in tiles"),
    ],
    output: OutKind::AsInput,
    forward: |p, ins, n| resample(ins[0].expect("input"), n, transform_pos(p, n)),
    adjoint: |p, ins, _, d, g| {
        let src = ins[0].expect("input");
        let n = src.n;
        let (dsrc, dpos) = sample_adjoint(src, d, transform_pos(p, n));
        let (sx, sy) = dpos.data.chunks(2).fold((0.0f64, 0.0f64), |(a, b), v| {
            (a + v[0] as f64, b + v[1] as f64)
        });
        g.add("offset_x", sx * n as f64);
        g.add("offset_y", sy * n as f64);
        vec![Some(dsrc)]
    },
};

pub static NORMAL: OpSpec = OpSpec {
    name: "normal",
    doc: "tangent-space normal map from a height (OpenGL: +Y up), encoded as 0.5 + 0.5 n",
    inputs: &[input("height", InKind::Grey)],
    params: &[float(
        "intensity",
        0.0,
        0.2,
        0.02,
        "relief depth of height 1, in tiles",
    )],
    output: OutKind::Colour,
    forward: |p, ins, n| {
        let h = ins[0].expect("height");
        let s = p.f("intensity");
        // The central differences of [`gradient`] (stencil 1), inline: this
        // op runs on every material at full size, and the 2-channel gradient
        // image would cost a pass over memory of its own.
        let scale = n as f32 / 2.0;
        Image::from_rows(n, 3, |j, row| {
            let (up, down) = (
                &h.data[((j + n - 1) % n) * n..],
                &h.data[((j + 1) % n) * n..],
            );
            let here = &h.data[j * n..(j + 1) * n];
            for i in 0..n {
                let (im, ip) = (
                    if i == 0 { n - 1 } else { i - 1 },
                    if i + 1 == n { 0 } else { i + 1 },
                );
                let hu = (here[ip] - here[im]) * scale;
                let hv = (down[i] - up[i]) * scale;
                let w = [-s * hu, s * hv, 1.0];
                let l = (w[0] * w[0] + w[1] * w[1] + 1.0).sqrt();
                for k in 0..3 {
                    row[i * 3 + k] = 0.5 + 0.5 * w[k] / l;
                }
            }
        })
    },
    adjoint: |p, ins, _, d, g| {
        let h = ins[0].expect("height");
        let n = h.n;
        let grad = gradient(h, 1);
        let s = p.f("intensity");
        let mut dgrad = Image::zeros(n, 2);
        let sums = par_rows_multi(&mut [&mut dgrad], 1, |j, rows, acc| {
            for i in 0..n {
                let (hu, hv) = (grad.data[2 * (j * n + i)], grad.data[2 * (j * n + i) + 1]);
                let w = [-s * hu, s * hv, 1.0];
                let l = (w[0] * w[0] + w[1] * w[1] + 1.0).sqrt();
                let nv = w.map(|x| x / l);
                let dn: [f32; 3] = std::array::from_fn(|k| 0.5 * d.data[(j * n + i) * 3 + k]);
                let ndot = nv[0] * dn[0] + nv[1] * dn[1] + nv[2] * dn[2];
                let dw: [f32; 3] = std::array::from_fn(|k| (dn[k] - nv[k] * ndot) / l);
                acc[0] += (dw[0] * -hu + dw[1] * hv) as f64;
                rows[0][2 * i] = dw[0] * -s;
                rows[0][2 * i + 1] = dw[1] * s;
            }
        });
        g.add("intensity", sums[0]);
        vec![Some(gradient_adjoint(&dgrad, 1))]
    },
};
