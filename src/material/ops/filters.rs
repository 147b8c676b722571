//! Per-pixel filters: blend modes, levels, gamma, curves, invert, gradient map,
//! hue/saturation/lightness, histogram scan and grey/colour conversion.
//!
//! Pointwise ops have pointwise adjoints: each pixel's input gradient depends
//! only on that pixel, so the adjoints write input gradients and reduce param
//! gradients in one row-parallel sweep.

use super::{
    G, Image, InKind, InputSpec, OpSpec, OutKind, P, ParamKind, ParamSpec, choice, float, input,
};
use crate::material::image::{par_rows_multi, smoothstep};

const BLEND_MODES: &[&str] = &[
    "copy", "add", "subtract", "multiply", "screen", "overlay", "min", "max",
];

/// `f(a, b)` of a blend mode and its partials `(df/da, df/db)`; `a` is the
/// foreground, `b` the background.
#[inline]
fn blend_mode(mode: usize, a: f32, b: f32) -> (f32, f32, f32) {
    match mode {
        0 => (a, 1.0, 0.0),
        1 => {
            let s = a + b;
            if s > 1.0 {
                (1.0, 0.0, 0.0)
            } else {
                (s, 1.0, 1.0)
            }
        }
        2 => {
            let s = b - a;
            if s < 0.0 {
                (0.0, 0.0, 0.0)
            } else {
                (s, -1.0, 1.0)
            }
        }
        3 => (a * b, b, a),
        4 => (1.0 - (1.0 - a) * (1.0 - b), 1.0 - b, 1.0 - a),
        5 => {
            if b < 0.5 {
                (2.0 * a * b, 2.0 * b, 2.0 * a)
            } else {
                (
                    1.0 - 2.0 * (1.0 - a) * (1.0 - b),
                    2.0 * (1.0 - b),
                    2.0 * (1.0 - a),
                )
            }
        }
        6 => {
            if a < b {
                (a, 1.0, 0.0)
            } else {
                (b, 0.0, 1.0)
            }
        }
        _ => {
            if a > b {
                (a, 1.0, 0.0)
            } else {
                (b, 0.0, 1.0)
            }
        }
    }
}

pub static BLEND: OpSpec = OpSpec {
    name: "blend",
    doc: "composites a foreground over a background with a blend mode, an opacity and an optional grey mask",
    inputs: &[
        input("foreground", InKind::Any),
        input("background", InKind::Any),
        InputSpec {
            name: "mask",
            kind: InKind::Grey,
            optional: true,
        },
    ],
    params: &[
        choice(
            "mode",
            BLEND_MODES,
            "copy, add, subtract (background - foreground), multiply, screen, overlay, min or max",
        ),
        float(
            "opacity",
            0.0,
            1.0,
            1.0,
            "how much of the blended result replaces the background",
        ),
    ],
    output: OutKind::AsInput,
    forward: |p, ins, n| {
        let (a, b, mask) = (ins[0].expect("fg"), ins[1].expect("bg"), ins[2]);
        let (mode, op) = (p.choice("mode"), p.f("opacity"));
        let c = a.c;
        Image::from_rows(n, c, |j, row| {
            for i in 0..n {
                let m = mask.map_or(1.0, |m| m.data[j * n + i]) * op;
                for k in 0..c {
                    let idx = (j * n + i) * c + k;
                    let (x, y) = (a.data[idx], b.data[idx]);
                    row[i * c + k] = y + m * (blend_mode(mode, x, y).0 - y);
                }
            }
        })
    },
    adjoint: |p, ins, _, d, g| {
        let (a, b, mask) = (ins[0].expect("fg"), ins[1].expect("bg"), ins[2]);
        let (mode, op) = (p.choice("mode"), p.f("opacity"));
        let (n, c) = (a.n, a.c);
        let mut da = Image::zeros(n, c);
        let mut db = Image::zeros(n, c);
        let mut dm = Image::zeros(n, 1);
        let s = par_rows_multi(&mut [&mut da, &mut db, &mut dm], 1, |j, rows, acc| {
            for i in 0..n {
                let mraw = mask.map_or(1.0, |m| m.data[j * n + i]);
                let m = mraw * op;
                let mut dmask = 0.0f32;
                for k in 0..c {
                    let idx = (j * n + i) * c + k;
                    let (x, y) = (a.data[idx], b.data[idx]);
                    let (f, fa, fb) = blend_mode(mode, x, y);
                    let gi = d.data[idx];
                    rows[0][i * c + k] = gi * m * fa;
                    rows[1][i * c + k] = gi * (1.0 - m + m * fb);
                    dmask += gi * (f - y);
                }
                acc[0] += (dmask * mraw) as f64;
                rows[2][i] = dmask * op;
            }
        });
        g.add("opacity", s[0]);
        vec![Some(da), Some(db), mask.map(|_| dm)]
    },
};

/// Applies a pointwise map `f(x) -> (y, dy/dx, dy/dparams)` to every value of
/// the single input, and its adjoint; `names` pairs the partials with params.
fn pointwise_forward(x: &Image, f: impl Fn(f32) -> (f32, f32, [f32; 5]) + Sync) -> Image {
    let w = x.row_len();
    Image::from_rows(x.n, x.c, |j, row| {
        for (o, &v) in row.iter_mut().zip(&x.data[j * w..(j + 1) * w]) {
            *o = f(v).0;
        }
    })
}

fn pointwise_adjoint(
    x: &Image,
    d: &Image,
    names: &[&str],
    g: &mut G,
    f: impl Fn(f32) -> (f32, f32, [f32; 5]) + Sync,
) -> Vec<Option<Image>> {
    let w = x.row_len();
    let mut dx = Image::zeros(x.n, x.c);
    let sums = par_rows_multi(&mut [&mut dx], 5, |j, rows, acc| {
        #[allow(clippy::needless_range_loop)] // several arrays share the index
        for t in 0..w {
            let gi = d.data[j * w + t];
            let (_, dydx, dp) = f(x.data[j * w + t]);
            rows[0][t] = gi * dydx;
            for k in 0..names.len() {
                acc[k] += (gi * dp[k]) as f64;
            }
        }
    });
    for (k, name) in names.iter().enumerate() {
        g.add(name, sums[k]);
    }
    vec![Some(dx)]
}

/// Below this base, `pow` continues as a straight line to 0, so that its
/// derivative stays finite near black (where `t^(1/gamma)` is vertical).
const POW_LINEAR_BELOW: f32 = 0.02;

/// `t^e` with a linear toe below [`POW_LINEAR_BELOW`]: `(y, dy/dt, dy/de)`.
#[inline]
fn safe_pow(t: f32, e: f32) -> (f32, f32, f32) {
    if t <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if t < POW_LINEAR_BELOW {
        let y0 = POW_LINEAR_BELOW.powf(e);
        let y = y0 * t / POW_LINEAR_BELOW;
        (y, y0 / POW_LINEAR_BELOW, y * POW_LINEAR_BELOW.ln())
    } else if e == 1.0 {
        // The common neutral gamma: no `powf` per pixel (same values).
        (t, 1.0, t * t.ln())
    } else {
        let y = t.powf(e);
        (y, e * y / t, y * t.ln())
    }
}

fn levels_map(p: &P<'_>) -> impl Fn(f32) -> (f32, f32, [f32; 5]) + Sync {
    let (il, ih, gm, ol, oh) = (
        p.f("in_low"),
        p.f("in_high"),
        p.f("gamma"),
        p.f("out_low"),
        p.f("out_high"),
    );
    let den = if (ih - il).abs() < 1e-3 {
        1e-3f32.copysign(ih - il)
    } else {
        ih - il
    };
    move |x| {
        let t = (x - il) / den;
        let e = 1.0 / gm;
        let (y, dy_dt, dy_de) = if t >= 1.0 {
            (1.0, 0.0, 0.0)
        } else {
            safe_pow(t, e)
        };
        let span = oh - ol;
        let out = ol + span * y;
        let dy_dgamma = dy_de * (-1.0 / (gm * gm));
        (
            out,
            span * dy_dt / den,
            [
                span * dy_dt * (x - ih) / (den * den),
                span * dy_dt * -(x - il) / (den * den),
                span * dy_dgamma,
                1.0 - y,
                y,
            ],
        )
    }
}

const LEVELS_NAMES: [&str; 5] = ["in_low", "in_high", "gamma", "out_low", "out_high"];

pub static LEVELS: OpSpec = OpSpec {
    name: "levels",
    doc: "remaps [in_low, in_high] to [out_low, out_high] with a midtone gamma",
    inputs: &[input("input", InKind::Any)],
    params: &[
        float("in_low", 0.0, 1.0, 0.0, "input black point"),
        float("in_high", 0.0, 1.0, 1.0, "input white point"),
        float("gamma", 0.2, 5.0, 1.0, "midtones: above 1 brightens"),
        float("out_low", 0.0, 1.0, 0.0, "output black point"),
        float("out_high", 0.0, 1.0, 1.0, "output white point"),
    ],
    output: OutKind::AsInput,
    forward: |p, ins, _| pointwise_forward(ins[0].expect("input"), levels_map(p)),
    adjoint: |p, ins, _, d, g| {
        pointwise_adjoint(ins[0].expect("input"), d, &LEVELS_NAMES, g, levels_map(p))
    },
};

fn gamma_map(p: &P<'_>) -> impl Fn(f32) -> (f32, f32, [f32; 5]) + Sync {
    let gm = p.f("gamma");
    move |x| {
        let (y, dx, dg) = safe_pow(x, gm);
        (y, dx, [dg, 0.0, 0.0, 0.0, 0.0])
    }
}

pub static GAMMA: OpSpec = OpSpec {
    name: "gamma",
    doc: "raises values to a power",
    inputs: &[input("input", InKind::Any)],
    params: &[float(
        "gamma",
        0.2,
        5.0,
        1.0,
        "the exponent: above 1 darkens",
    )],
    output: OutKind::AsInput,
    forward: |p, ins, _| pointwise_forward(ins[0].expect("input"), gamma_map(p)),
    adjoint: |p, ins, _, d, g| {
        pointwise_adjoint(ins[0].expect("input"), d, &["gamma"], g, gamma_map(p))
    },
};

/// A piecewise-linear ramp through keys `[position, values...]` sorted by
/// position: the segment index and weight of `x`.
#[inline]
fn ramp_segment(keys: &[Vec<f32>], x: f32) -> (usize, usize, f32, f32) {
    let last = keys.len() - 1;
    if x <= keys[0][0] {
        return (0, 0, 0.0, 0.0);
    }
    if x >= keys[last][0] {
        return (last, last, 0.0, 0.0);
    }
    let mut k = 0;
    while k + 1 < last && x >= keys[k + 1][0] {
        k += 1;
    }
    let span = (keys[k + 1][0] - keys[k][0]).max(1e-6);
    (k, k + 1, (x - keys[k][0]) / span, 1.0 / span)
}

pub static CURVE: OpSpec = OpSpec {
    name: "curve",
    doc: "a tone curve through keys `[x, y]` (piecewise linear)",
    inputs: &[input("input", InKind::Any)],
    params: &[ParamSpec {
        name: "keys",
        kind: ParamKind::Keys {
            width: 2,
            default: &[&[0.0, 0.0], &[1.0, 1.0]],
        },
        doc: "`[[x, y], ...]`: x fixed, y differentiable",
    }],
    output: OutKind::AsInput,
    forward: |p, ins, _| {
        let keys = p.keys("keys");
        pointwise_forward(ins[0].expect("input"), |x| {
            let (a, b, t, _) = ramp_segment(keys, x);
            ((1.0 - t) * keys[a][1] + t * keys[b][1], 0.0, [0.0; 5])
        })
    },
    adjoint: |p, ins, _, d, g| ramp_adjoint(p, ins[0].expect("input"), d, g, 1),
};

/// Adjoint of `curve` (1 value per key) and `gradient_map` (3 values per key):
/// gradient w.r.t. the input and w.r.t. every key value.
fn ramp_adjoint(p: &P<'_>, x: &Image, d: &Image, g: &mut G, values: usize) -> Vec<Option<Image>> {
    let keys = p.keys("keys");
    let width = values + 1;
    let nk = keys.len();
    let n = x.n;
    let in_c = x.c;
    let out_c = d.c;
    let mut dx = Image::zeros(n, in_c);
    let sums = par_rows_multi(&mut [&mut dx], nk * width, |j, rows, acc| {
        for i in 0..n {
            for ci in 0..in_c {
                let xv = x.data[(j * n + i) * in_c + ci];
                let (a, b, t, inv) = ramp_segment(keys, xv);
                let mut dxv = 0.0;
                for k in 0..values {
                    // Grey curves map each channel through the ramp; gradient maps
                    // turn one grey value into the three key colour channels.
                    let oc = if values == 1 { ci } else { k };
                    let gi = d.data[(j * n + i) * out_c + oc];
                    acc[a * width + 1 + k] += (gi * (1.0 - t)) as f64;
                    acc[b * width + 1 + k] += (gi * t) as f64;
                    dxv += gi * (keys[b][1 + k] - keys[a][1 + k]) * inv;
                }
                rows[0][i * in_c + ci] = dxv;
            }
        }
    });
    for (k, s) in sums.iter().enumerate() {
        g.add_at("keys", k, *s);
    }
    vec![Some(dx)]
}

pub static INVERT: OpSpec = OpSpec {
    name: "invert",
    doc: "1 - x",
    inputs: &[input("input", InKind::Any)],
    params: &[],
    output: OutKind::AsInput,
    forward: |_, ins, _| pointwise_forward(ins[0].expect("input"), |x| (1.0 - x, 0.0, [0.0; 5])),
    adjoint: |_, ins, _, d, g| {
        pointwise_adjoint(ins[0].expect("input"), d, &[], g, |_| (0.0, -1.0, [0.0; 5]))
    },
};

pub static GRADIENT_MAP: OpSpec = OpSpec {
    name: "gradient_map",
    doc: "colours a grey input through a colour ramp of keys `[position, r, g, b]`",
    inputs: &[input("input", InKind::Grey)],
    params: &[ParamSpec {
        name: "keys",
        kind: ParamKind::Keys {
            width: 4,
            default: &[&[0.0, 0.0, 0.0, 0.0], &[1.0, 1.0, 1.0, 1.0]],
        },
        doc: "`[[position, r, g, b], ...]`: positions fixed, colours differentiable",
    }],
    output: OutKind::Colour,
    forward: |p, ins, n| {
        let x = ins[0].expect("input");
        let keys = p.keys("keys");
        Image::from_rows(n, 3, |j, row| {
            for i in 0..n {
                let (a, b, t, _) = ramp_segment(keys, x.data[j * n + i]);
                for k in 0..3 {
                    row[i * 3 + k] = (1.0 - t) * keys[a][1 + k] + t * keys[b][1 + k];
                }
            }
        })
    },
    adjoint: |p, ins, _, d, g| ramp_adjoint(p, ins[0].expect("input"), d, g, 3),
};

/// RGB -> YIQ. Hue and saturation act on the chroma plane (I, Q): a rotation
/// and a scale, which keeps the op linear in the colour and smooth in its
/// params, unlike the piecewise HSL hexcone.
const YIQ: [[f32; 3]; 3] = [
    [0.299, 0.587, 0.114],
    [0.595_716, -0.274_453, -0.321_263],
    [0.211_456, -0.522_591, 0.311_135],
];

fn inverse3(m: [[f32; 3]; 3]) -> [[f32; 3]; 3] {
    let m = m.map(|r| r.map(|v| v as f64));
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    let mut r = [[0.0f32; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            let (a, b) = ((j + 1) % 3, (j + 2) % 3);
            let (c, d) = ((i + 1) % 3, (i + 2) % 3);
            *v = ((m[a][c] * m[b][d] - m[a][d] * m[b][c]) / det) as f32;
        }
    }
    r
}

fn mat3(a: &[[f32; 3]; 3], b: &[[f32; 3]; 3]) -> [[f32; 3]; 3] {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

/// The colour matrix of (hue, saturation) and its derivatives w.r.t. each.
fn hsl_matrices(hue: f32, sat: f32) -> [[[f32; 3]; 3]; 3] {
    let inv = inverse3(YIQ);
    let th = hue * std::f32::consts::TAU;
    let (s, c) = th.sin_cos();
    let mid = |a: f32, b: f32, cc: f32, d: f32, y: f32| [[y, 0.0, 0.0], [0.0, a, b], [0.0, cc, d]];
    let m = mid(sat * c, -sat * s, sat * s, sat * c, 1.0);
    let dh = mid(-sat * s, -sat * c, sat * c, -sat * s, 0.0)
        .map(|r| r.map(|v| v * std::f32::consts::TAU));
    let ds = mid(c, -s, s, c, 0.0);
    [m, dh, ds].map(|x| mat3(&inv, &mat3(&x, &YIQ)))
}

pub static HSL: OpSpec = OpSpec {
    name: "hsl",
    doc: "hue rotation, saturation scale and lightness shift (in YIQ space), clamped to [0, 1]",
    inputs: &[input("input", InKind::Colour)],
    params: &[
        float("hue", -0.5, 0.5, 0.0, "hue rotation, in turns"),
        float("saturation", 0.0, 2.0, 1.0, "chroma scale: 0 is grey"),
        float("lightness", -0.5, 0.5, 0.0, "added to every channel"),
    ],
    output: OutKind::Colour,
    forward: |p, ins, n| {
        let x = ins[0].expect("input");
        let [m, _, _] = hsl_matrices(p.f("hue"), p.f("saturation"));
        let l = p.f("lightness");
        Image::from_rows(n, 3, |j, row| {
            for i in 0..n {
                let px = &x.data[(j * n + i) * 3..(j * n + i) * 3 + 3];
                for k in 0..3 {
                    let v = m[k][0] * px[0] + m[k][1] * px[1] + m[k][2] * px[2] + l;
                    row[i * 3 + k] = v.clamp(0.0, 1.0);
                }
            }
        })
    },
    adjoint: |p, ins, _, d, g| {
        let x = ins[0].expect("input");
        let [m, mh, ms] = hsl_matrices(p.f("hue"), p.f("saturation"));
        let l = p.f("lightness");
        let n = x.n;
        let mut dx = Image::zeros(n, 3);
        let s = par_rows_multi(&mut [&mut dx], 3, |j, rows, acc| {
            for i in 0..n {
                let b = (j * n + i) * 3;
                let px = &x.data[b..b + 3];
                let mut gk = [0.0f32; 3];
                for k in 0..3 {
                    let v = m[k][0] * px[0] + m[k][1] * px[1] + m[k][2] * px[2] + l;
                    if v > 0.0 && v < 1.0 {
                        gk[k] = d.data[b + k];
                    }
                }
                for c in 0..3 {
                    rows[0][i * 3 + c] = (0..3).map(|k| gk[k] * m[k][c]).sum();
                }
                for k in 0..3 {
                    let h: f32 = (0..3).map(|c| mh[k][c] * px[c]).sum();
                    let sv: f32 = (0..3).map(|c| ms[k][c] * px[c]).sum();
                    acc[0] += (gk[k] * h) as f64;
                    acc[1] += (gk[k] * sv) as f64;
                    acc[2] += gk[k] as f64;
                }
            }
        });
        g.add("hue", s[0]);
        g.add("saturation", s[1]);
        g.add("lightness", s[2]);
        vec![Some(dx)]
    },
};

/// Narrowest transition of a histogram scan (at contrast 1), in value units.
const SCAN_MIN_WIDTH: f32 = 0.01;

fn scan_map(p: &P<'_>) -> impl Fn(f32) -> (f32, f32, [f32; 5]) + Sync {
    let (pos, con) = (p.f("position"), p.f("contrast"));
    let w = SCAN_MIN_WIDTH + (1.0 - SCAN_MIN_WIDTH) * (1.0 - con);
    move |x| {
        let z = (x - pos) / w + 0.5;
        let (y, dy) = smoothstep(z);
        let dz_dw = -(x - pos) / (w * w);
        (
            y,
            dy / w,
            [-dy / w, dy * dz_dw * -(1.0 - SCAN_MIN_WIDTH), 0.0, 0.0, 0.0],
        )
    }
}

pub static HISTOGRAM_SCAN: OpSpec = OpSpec {
    name: "histogram_scan",
    doc: "a soft threshold: values above `position` go to 1, with a transition that narrows as contrast rises",
    inputs: &[input("input", InKind::Grey)],
    params: &[
        float("position", 0.0, 1.0, 0.5, "the threshold"),
        float(
            "contrast",
            0.0,
            1.0,
            0.5,
            "0: identity-like ramp, 1: hard threshold",
        ),
    ],
    output: OutKind::Grey,
    forward: |p, ins, _| pointwise_forward(ins[0].expect("input"), scan_map(p)),
    adjoint: |p, ins, _, d, g| {
        pointwise_adjoint(
            ins[0].expect("input"),
            d,
            &["position", "contrast"],
            g,
            scan_map(p),
        )
    },
};

/// Rec. 709 luminance weights.
const LUMA: [f32; 3] = [0.2126, 0.7152, 0.0722];

pub static TO_GREY: OpSpec = OpSpec {
    name: "to_grey",
    doc: "luminance of a colour",
    inputs: &[input("input", InKind::Colour)],
    params: &[],
    output: OutKind::Grey,
    forward: |_, ins, n| {
        let x = ins[0].expect("input");
        Image::from_rows(n, 1, |j, row| {
            for (i, o) in row.iter_mut().enumerate() {
                let b = (j * n + i) * 3;
                *o = (0..3).map(|k| LUMA[k] * x.data[b + k]).sum();
            }
        })
    },
    adjoint: |_, _, _, d, _| {
        let n = d.n;
        vec![Some(Image::from_rows(n, 3, |j, row| {
            for i in 0..n {
                for k in 0..3 {
                    row[i * 3 + k] = LUMA[k] * d.data[j * n + i];
                }
            }
        }))]
    },
};

pub static TO_COLOUR: OpSpec = OpSpec {
    name: "to_colour",
    doc: "a grey value copied to all three channels",
    inputs: &[input("input", InKind::Grey)],
    params: &[],
    output: OutKind::Colour,
    forward: |_, ins, n| {
        let x = ins[0].expect("input");
        Image::from_rows(n, 3, |j, row| {
            for i in 0..n {
                row[i * 3..i * 3 + 3].fill(x.data[j * n + i]);
            }
        })
    },
    adjoint: |_, _, _, d, _| {
        let n = d.n;
        vec![Some(Image::from_rows(n, 1, |j, row| {
            for (i, o) in row.iter_mut().enumerate() {
                let b = (j * n + i) * 3;
                *o = d.data[b] + d.data[b + 1] + d.data[b + 2];
            }
        }))]
    },
};
