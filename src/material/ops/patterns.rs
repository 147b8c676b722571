//! Pattern generators: bricks, tiles, stripes, weave and tileable linear and
//! radial gradients.
//!
//! Each pattern is one per-pixel function returning its value and the partial
//! derivatives w.r.t. its differentiable params, so forward and adjoint share a
//! single definition. Hard edges go through a smooth step of a small width
//! ([`EDGE_WIDTH`]) so that edge positions have gradients.

use super::{G, Image, OpSpec, OutKind, P, SEED, choice, float, int};
use crate::material::image::{coord, par_rows_sum, smoothstep};
use crate::util::Rng;

/// Smallest transition width of a pattern edge, in units of the pattern's own
/// cell (brick height, stripe period): keeps edges differentiable when a bevel
/// or softness is zero.
pub const EDGE_WIDTH: f32 = 0.02;

/// Up to four partials per pixel, paired with param names by the caller.
type Partials = [f32; 4];

fn render(n: usize, f: impl Fn(f32, f32) -> (f32, Partials) + Sync) -> Image {
    Image::from_rows(n, 1, |j, row| {
        let v = coord(j, n);
        for (i, o) in row.iter_mut().enumerate() {
            *o = f(coord(i, n), v).0;
        }
    })
}

fn reduce(d: &Image, names: &[&str], g: &mut G, f: impl Fn(f32, f32) -> (f32, Partials) + Sync) {
    let n = d.n;
    let sums = par_rows_sum(n, 4, |j, acc| {
        let v = coord(j, n);
        for i in 0..n {
            let gi = d.data[j * n + i];
            if gi == 0.0 {
                continue;
            }
            let (_, part) = f(coord(i, n), v);
            for k in 0..4 {
                acc[k] += (gi * part[k]) as f64;
            }
        }
    });
    for (k, name) in names.iter().enumerate() {
        g.add(name, sums[k]);
    }
}

const BRICK_OUTPUTS: &[&str] = &["height", "random"];

/// Rows, columns, per-cell random table of a brick or tile layout.
struct Layout {
    rows: usize,
    cols: usize,
    offset: f32,
    mortar: f32,
    bevel: f32,
    variation: f32,
    random_out: bool,
    table: Vec<f32>,
}

impl Layout {
    fn new(p: &P<'_>, offset: f32) -> Self {
        let rows = p.int("rows").max(1) as usize;
        let cols = p.int("columns").max(1) as usize;
        let mut rng = Rng::new(p.seed("seed", 0));
        Self {
            rows,
            cols,
            offset,
            mortar: p.f("mortar"),
            bevel: p.f("bevel"),
            variation: p.f("variation"),
            random_out: p.choice("output") == 1,
            table: (0..rows * cols).map(|_| rng.next_f32()).collect(),
        }
    }

    /// Value and partials w.r.t. (mortar, bevel, variation, offset).
    fn eval(&self, u: f32, v: f32) -> (f32, Partials) {
        let (r, c) = (self.rows as f32, self.cols as f32);
        let y = v * r;
        let row = y.floor();
        let fy = y - row;
        let odd = (row as i64).rem_euclid(2) as f32;
        let x = u * c + self.offset * odd;
        let col = x.floor();
        let fx = x - col;
        let ri = (row as i64).rem_euclid(self.rows as i64) as usize;
        let ci = (col as i64).rem_euclid(self.cols as i64) as usize;
        let rnd = self.table[ri * self.cols + ci];
        if self.random_out {
            return (rnd, [0.0; 4]);
        }
        // Distances to the brick's border, in brick heights.
        let aspect = r / c;
        let dx = fx.min(1.0 - fx) * aspect;
        let dy = fy.min(1.0 - fy);
        let w = self.bevel + EDGE_WIDTH;
        let (dist, ddist_doff) = if dx < dy {
            (
                dx,
                if fx < 0.5 {
                    aspect * odd
                } else {
                    -aspect * odd
                },
            )
        } else {
            (dy, 0.0)
        };
        let z = (dist - 0.5 * self.mortar) / w;
        let (h, dh) = smoothstep(z);
        let tone = 1.0 - self.variation * rnd;
        (
            h * tone,
            [
                tone * dh * (-0.5 / w),
                tone * dh * (-z / w),
                -h * rnd,
                tone * dh * ddist_doff / w,
            ],
        )
    }
}

pub static BRICKS: OpSpec = OpSpec {
    name: "bricks",
    doc: "running-bond bricks: bevelled height per brick (1 on the face, 0 in the mortar), or a random value per brick",
    inputs: &[],
    params: &[
        int("rows", 1, 128, 8, "brick rows per tile"),
        int("columns", 1, 128, 4, "bricks per row per tile"),
        float(
            "offset",
            0.0,
            1.0,
            0.5,
            "shift of every other row, in brick widths",
        ),
        float("mortar", 0.0, 0.5, 0.1, "mortar width, in brick heights"),
        float(
            "bevel",
            0.0,
            0.5,
            0.05,
            "width of the rounded brick edge, in brick heights",
        ),
        float(
            "variation",
            0.0,
            1.0,
            0.2,
            "how much each brick's face height varies at random",
        ),
        choice(
            "output",
            BRICK_OUTPUTS,
            "`height` or `random` (one random value per brick)",
        ),
        SEED,
    ],
    output: OutKind::Grey,
    forward: |p, _, n| {
        let l = Layout::new(p, p.f("offset"));
        render(n, |u, v| l.eval(u, v))
    },
    adjoint: |p, _, _, d, g| {
        let l = Layout::new(p, p.f("offset"));
        reduce(d, &["mortar", "bevel", "variation", "offset"], g, |u, v| {
            l.eval(u, v)
        });
        vec![]
    },
};

pub static TILES: OpSpec = OpSpec {
    name: "tiles",
    doc: "a grid of bevelled tiles (bricks without offset): height per tile, or a random value per tile",
    inputs: &[],
    params: &[
        int("rows", 1, 128, 4, "tile rows per tile"),
        int("columns", 1, 128, 4, "tile columns per tile"),
        float("mortar", 0.0, 0.5, 0.05, "grout width, in tile heights"),
        float(
            "bevel",
            0.0,
            0.5,
            0.05,
            "width of the rounded tile edge, in tile heights",
        ),
        float(
            "variation",
            0.0,
            1.0,
            0.1,
            "how much each tile's face height varies at random",
        ),
        choice(
            "output",
            BRICK_OUTPUTS,
            "`height` or `random` (one random value per tile)",
        ),
        SEED,
    ],
    output: OutKind::Grey,
    forward: |p, _, n| {
        let l = Layout::new(p, 0.0);
        render(n, |u, v| l.eval(u, v))
    },
    adjoint: |p, _, _, d, g| {
        let l = Layout::new(p, 0.0);
        reduce(d, &["mortar", "bevel", "variation"], g, |u, v| l.eval(u, v));
        vec![]
    },
};

const DIRECTIONS: &[&str] = &["horizontal", "vertical"];

/// The coordinate a pattern varies along: `horizontal` bands vary along v.
fn along(horizontal: bool, u: f32, v: f32) -> f32 {
    if horizontal { v } else { u }
}

/// The params of `stripes`, read once per image rather than per pixel.
struct Stripe {
    horizontal: bool,
    count: f32,
    width: f32,
    soft: f32,
    phase: f32,
}

impl Stripe {
    fn new(p: &P<'_>) -> Self {
        Self {
            horizontal: p.choice("direction") == 0,
            count: p.int("count").max(1) as f32,
            width: p.f("width"),
            soft: p.f("softness") + EDGE_WIDTH,
            phase: p.f("phase"),
        }
    }

    fn eval(&self, u: f32, v: f32) -> (f32, Partials) {
        let (w, s) = (self.width, self.soft);
        let x = along(self.horizontal, u, v) * self.count + self.phase;
        let t = x - x.floor();
        let d = (t - 0.5).abs();
        let z = (0.5 * w - d) / s + 0.5;
        let (h, dh) = smoothstep(z);
        let sign = if t > 0.5 { 1.0 } else { -1.0 };
        (h, [dh * 0.5 / s, dh * -(z - 0.5) / s, dh * -sign / s, 0.0])
    }
}

pub static STRIPES: OpSpec = OpSpec {
    name: "stripes",
    doc: "parallel stripes with soft edges",
    inputs: &[],
    params: &[
        int("count", 1, 512, 8, "stripes per tile"),
        choice(
            "direction",
            DIRECTIONS,
            "`horizontal` bands or `vertical` bands",
        ),
        float(
            "width",
            0.0,
            1.0,
            0.5,
            "stripe width as a fraction of the period",
        ),
        float(
            "softness",
            0.0,
            0.5,
            0.05,
            "edge transition width, in periods",
        ),
        float("phase", 0.0, 1.0, 0.0, "shift, in periods"),
    ],
    output: OutKind::Grey,
    forward: |p, _, n| {
        let s = Stripe::new(p);
        render(n, |u, v| s.eval(u, v))
    },
    adjoint: |p, _, _, d, g| {
        let s = Stripe::new(p);
        reduce(d, &["width", "softness", "phase"], g, |u, v| s.eval(u, v));
        vec![]
    },
};

const WEAVES: &[&str] = &["plain", "twill"];

/// The params of `weave`: thread count, width, twill.
fn weave_params(p: &P<'_>) -> (f32, f32, bool) {
    (
        p.int("threads").max(1) as f32,
        p.f("width"),
        p.choice("pattern") == 1,
    )
}

fn weave((t, w, twill): (f32, f32, bool), u: f32, v: f32) -> (f32, Partials) {
    let (x, y) = (u * t, v * t);
    let (ci, cj) = (x.floor(), y.floor());
    let (fx, fy) = (x - ci, y - cj);
    let (i, j) = (ci as i64, cj as i64);
    let over = if twill {
        (i + j).rem_euclid(4) < 2
    } else {
        (i + j).rem_euclid(2) == 0
    };
    let sgn = if over { 1.0 } else { -1.0 };
    // A thread's cross-section is a parabola of half-width w/2 (profile and
    // its derivative w.r.t. w), and its height undulates over and under.
    let profile = |f: f32| {
        let a = (f - 0.5) * 2.0 / w;
        if a.abs() < 1.0 {
            (1.0 - a * a, 2.0 * a * a / w)
        } else {
            (0.0, 0.0)
        }
    };
    let (pw, dpw) = profile(fx);
    let (pf, dpf) = profile(fy);
    let lift_warp = 0.5 + 0.4 * sgn * (std::f32::consts::PI * fy).sin();
    let lift_weft = 0.5 - 0.4 * sgn * (std::f32::consts::PI * fx).sin();
    let (hw, hf) = (pw * lift_warp, pf * lift_weft);
    if hw >= hf {
        (hw, [dpw * lift_warp, 0.0, 0.0, 0.0])
    } else {
        (hf, [dpf * lift_weft, 0.0, 0.0, 0.0])
    }
}

pub static WEAVE: OpSpec = OpSpec {
    name: "weave",
    doc: "woven threads (height): warp and weft crossing over and under",
    inputs: &[],
    params: &[
        int("threads", 1, 512, 16, "threads per tile in each direction"),
        float(
            "width",
            0.2,
            1.0,
            0.8,
            "thread width as a fraction of the spacing",
        ),
        choice(
            "pattern",
            WEAVES,
            "`plain` (1/1) or `twill` (2/2, diagonal ribs)",
        ),
    ],
    output: OutKind::Grey,
    forward: |p, _, n| {
        let w = weave_params(p);
        render(n, |u, v| weave(w, u, v))
    },
    adjoint: |p, _, _, d, g| {
        let w = weave_params(p);
        reduce(d, &["width"], g, |u, v| weave(w, u, v));
        vec![]
    },
};

/// The params of `linear_gradient`: direction, repeats, phase.
fn linear_params(p: &P<'_>) -> (bool, f32, f32) {
    (
        p.choice("direction") == 0,
        p.int("repeat").max(1) as f32,
        p.f("phase"),
    )
}

fn linear((horizontal, k, phase): (bool, f32, f32), u: f32, v: f32) -> (f32, Partials) {
    let x = along(horizontal, u, v) * k + phase;
    let t = x - x.floor();
    let s = 2.0 * t - 1.0;
    (1.0 - s.abs(), [-2.0 * s.signum(), 0.0, 0.0, 0.0])
}

pub static LINEAR_GRADIENT: OpSpec = OpSpec {
    name: "linear_gradient",
    doc: "a linear ramp 0 -> 1 -> 0 (mirrored so that it tiles)",
    inputs: &[],
    params: &[
        int("repeat", 1, 256, 1, "ramps per tile"),
        choice(
            "direction",
            DIRECTIONS,
            "`horizontal` (varies down the image) or `vertical` (varies across)",
        ),
        float("phase", 0.0, 1.0, 0.0, "shift, in repeats"),
    ],
    output: OutKind::Grey,
    forward: |p, _, n| {
        let l = linear_params(p);
        render(n, |u, v| linear(l, u, v))
    },
    adjoint: |p, _, _, d, g| {
        let l = linear_params(p);
        reduce(d, &["phase"], g, |u, v| linear(l, u, v));
        vec![]
    },
};

/// The params of `radial_gradient`: repeats, centre, radius.
fn radial_params(p: &P<'_>) -> [f32; 4] {
    [
        p.int("repeat").max(1) as f32,
        p.f("centre_x"),
        p.f("centre_y"),
        p.f("radius"),
    ]
}

fn radial([k, cx, cy, r]: [f32; 4], u: f32, v: f32) -> (f32, Partials) {
    let wrap = |a: f32| a - (a + 0.5).floor();
    let (dx, dy) = (wrap(u * k - cx), wrap(v * k - cy));
    let d = (dx * dx + dy * dy).sqrt();
    let h = 1.0 - d / r;
    if h <= 0.0 || d < 1e-9 {
        return (h.max(0.0), [0.0; 4]);
    }
    (h, [dx / (r * d), dy / (r * d), d / (r * r), 0.0])
}

pub static RADIAL_GRADIENT: OpSpec = OpSpec {
    name: "radial_gradient",
    doc: "a cone falling from 1 at the centre to 0 at the radius, repeated on a grid",
    inputs: &[],
    params: &[
        int("repeat", 1, 256, 1, "cones per tile in each direction"),
        float("centre_x", 0.0, 1.0, 0.5, "centre within its cell, across"),
        float("centre_y", 0.0, 1.0, 0.5, "centre within its cell, down"),
        float("radius", 0.01, 1.0, 0.5, "radius, in cells"),
    ],
    output: OutKind::Grey,
    forward: |p, _, n| {
        let r = radial_params(p);
        render(n, |u, v| radial(r, u, v))
    },
    adjoint: |p, _, _, d, g| {
        let r = radial_params(p);
        reduce(d, &["centre_x", "centre_y", "radius"], g, |u, v| {
            radial(r, u, v)
        });
        vec![]
    },
};
