//! Generators without inputs: uniform values and colours, value and gradient
//! noise, fBm, cellular (Worley) noise and white noise.
//!
//! Lattices are periodic with an integer number of cells per tile, which is
//! what makes them tile; their random tables come from the crate's seeded
//! [`Rng`], so a seed gives the same texture forever. Octaves finer than about
//! two pixels per cell fade to their mean, so a low-resolution evaluation
//! approximates a downsampled high-resolution one instead of aliasing.

use super::{G, Image, OpSpec, OutKind, P, ParamKind, ParamSpec, SEED, choice, float, int};
use crate::material::image::{coord, par_rows_sum};
use crate::util::Rng;
use std::f32::consts::TAU;

pub static UNIFORM: OpSpec = OpSpec {
    name: "uniform",
    doc: "a constant grey value",
    inputs: &[],
    params: &[float("value", 0.0, 1.0, 0.5, "the value")],
    output: OutKind::Grey,
    forward: |p, _, n| Image::filled(n, &[p.f("value")]),
    adjoint: |_, _, _, d, g| {
        g.add("value", d.data.iter().map(|&x| x as f64).sum());
        vec![]
    },
};

pub static COLOUR: OpSpec = OpSpec {
    name: "colour",
    doc: "a constant colour",
    inputs: &[],
    params: &[ParamSpec {
        name: "colour",
        kind: ParamKind::Colour {
            default: [0.5, 0.5, 0.5],
            diff: true,
        },
        doc: "RGB in [0, 1] (sRGB-encoded when it ends up as base colour)",
    }],
    output: OutKind::Colour,
    forward: |p, _, n| Image::filled(n, &p.colour("colour")),
    adjoint: |_, _, _, d, g| {
        for k in 0..3 {
            g.add_at(
                "colour",
                k,
                d.data.iter().skip(k).step_by(3).map(|&x| x as f64).sum(),
            );
        }
        vec![]
    },
};

const NOISE_KINDS: &[&str] = &["value", "gradient"];

const NOISE_PARAMS: [ParamSpec; 4] = [
    choice(
        "kind",
        NOISE_KINDS,
        "`value` (smooth blobs) or `gradient` (Perlin)",
    ),
    int("scale", 1, 1024, 8, "lattice cells per tile along u"),
    int(
        "scale_y",
        0,
        1024,
        0,
        "cells per tile along v (0: same as `scale`); stretches the noise",
    ),
    SEED,
];

pub static NOISE: OpSpec = OpSpec {
    name: "noise",
    doc: "tileable value or gradient noise in [0, 1]",
    inputs: &[],
    params: &NOISE_PARAMS,
    output: OutKind::Grey,
    forward: noise_forward,
    adjoint: |_, _, _, _, _| vec![],
};

pub static FBM: OpSpec = OpSpec {
    name: "fbm",
    doc: "fractal sum of noise octaves (each twice as fine), normalised to [0, 1]",
    inputs: &[],
    params: &[
        NOISE_PARAMS[0],
        NOISE_PARAMS[1],
        NOISE_PARAMS[2],
        int("octaves", 1, 12, 5, "number of octaves"),
        float(
            "persistence",
            0.0,
            1.0,
            0.5,
            "amplitude ratio of successive octaves",
        ),
        SEED,
    ],
    output: OutKind::Grey,
    forward: fbm_forward,
    adjoint: fbm_adjoint,
};

/// One periodic lattice: random values (value noise) or unit gradients
/// (gradient noise) on an `sx x sy` grid.
struct Lattice {
    sx: usize,
    sy: usize,
    gradient: bool,
    /// Value noise: one value per cell; gradient noise: (gx, gy) per cell.
    table: Vec<f32>,
    /// Per-column taps: (i0, i1, fade(t), t).
    cols: Vec<(u32, u32, f32, f32)>,
    /// Fades the octave to its mean when its cells are too small to resolve.
    weight: f32,
}

#[inline]
fn fade(t: f32) -> f32 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

impl Lattice {
    fn new(sx: usize, sy: usize, gradient: bool, seed: u64, n: usize) -> Self {
        let px_per_cell = n as f32 / sx.max(sy) as f32;
        let weight = ((px_per_cell - 1.0) / 2.0).clamp(0.0, 1.0);
        if weight == 0.0 {
            // Fully faded: the octave is its mean, 0.5, and needs no table.
            return Self {
                sx,
                sy,
                gradient,
                table: Vec::new(),
                cols: Vec::new(),
                weight,
            };
        }
        let mut rng = Rng::new(seed);
        let table = if gradient {
            (0..sx * sy)
                .flat_map(|_| {
                    let a = rng.next_f32() * TAU;
                    [a.cos(), a.sin()]
                })
                .collect()
        } else {
            (0..sx * sy).map(|_| rng.next_f32()).collect()
        };
        let cols = (0..n)
            .map(|i| {
                let x = coord(i, n) * sx as f32;
                let f = x.floor();
                let t = x - f;
                let i0 = (f as usize) % sx;
                (i0 as u32, ((i0 + 1) % sx) as u32, fade(t), t)
            })
            .collect();
        Self {
            sx,
            sy,
            gradient,
            table,
            cols,
            weight,
        }
    }

    /// Whether the octave is faded out entirely (constant 0.5).
    fn faded(&self) -> bool {
        self.weight == 0.0
    }

    /// Writes row `j` of this octave's noise, in [0, 1], into `out`.
    fn row(&self, j: usize, n: usize, out: &mut [f32]) {
        if self.faded() {
            out.fill(0.5);
            return;
        }
        let y = coord(j, n) * self.sy as f32;
        let fy = y.floor();
        let ty = y - fy;
        let j0 = (fy as usize) % self.sy;
        let j1 = (j0 + 1) % self.sy;
        let sy = fade(ty);
        let (r0, r1) = (j0 * self.sx, j1 * self.sx);
        let w = self.weight;
        for (o, &(i0, i1, sx, tx)) in out.iter_mut().zip(&self.cols) {
            let (i0, i1) = (i0 as usize, i1 as usize);
            let v = if self.gradient {
                let t = &self.table;
                let dot = |c: usize, dx: f32, dy: f32| t[2 * c] * dx + t[2 * c + 1] * dy;
                let a = dot(r0 + i0, tx, ty);
                let b = dot(r0 + i1, tx - 1.0, ty);
                let c = dot(r1 + i0, tx, ty - 1.0);
                let d = dot(r1 + i1, tx - 1.0, ty - 1.0);
                let top = a + sx * (b - a);
                let bottom = c + sx * (d - c);
                0.5 + std::f32::consts::FRAC_1_SQRT_2 * (top + sy * (bottom - top))
            } else {
                let t = &self.table;
                let top = t[r0 + i0] + sx * (t[r0 + i1] - t[r0 + i0]);
                let bottom = t[r1 + i0] + sx * (t[r1 + i1] - t[r1 + i0]);
                top + sy * (bottom - top)
            };
            *o = 0.5 + w * (v - 0.5);
        }
    }
}

fn scales(p: &P<'_>) -> (usize, usize) {
    let sx = p.int("scale").max(1) as usize;
    let sy = match p.int("scale_y") {
        0 => sx,
        s => s.max(1) as usize,
    };
    (sx, sy)
}

fn noise_forward(p: &P<'_>, _: &[Option<&Image>], n: usize) -> Image {
    let (sx, sy) = scales(p);
    let lat = Lattice::new(sx, sy, p.choice("kind") == 1, p.seed("seed", 0), n);
    Image::from_rows(n, 1, |j, row| lat.row(j, n, row))
}

fn octaves(p: &P<'_>, n: usize) -> Vec<Lattice> {
    let (sx, sy) = scales(p);
    let gradient = p.choice("kind") == 1;
    (0..p.int("octaves").max(1) as usize)
        .map(|o| {
            // Cap the lattice so a deep octave count cannot allocate without bound;
            // such octaves are invisible anyway (faded below two pixels per cell).
            let f = 1usize << o.min(12);
            Lattice::new(
                (sx * f).min(8192),
                (sy * f).min(8192),
                gradient,
                p.seed("seed", o as u64),
                n,
            )
        })
        .collect()
}

fn fbm_forward(p: &P<'_>, _: &[Option<&Image>], n: usize) -> Image {
    let lats = octaves(p, n);
    let pers = p.f("persistence");
    let amps: Vec<f32> = (0..lats.len()).map(|o| pers.powi(o as i32)).collect();
    let total: f32 = amps.iter().sum();
    // Faded octaves are the constant 0.5: fold them into the starting value.
    let base: f32 = lats
        .iter()
        .zip(&amps)
        .filter(|(lat, _)| lat.faded())
        .map(|(_, a)| 0.5 * a)
        .sum();
    Image::from_rows(n, 1, |j, row| {
        let mut tmp = vec![0.0f32; n];
        row.fill(base);
        for (lat, a) in lats.iter().zip(&amps).filter(|(lat, _)| !lat.faded()) {
            lat.row(j, n, &mut tmp);
            row.iter_mut().zip(&tmp).for_each(|(r, t)| *r += a * t);
        }
        let inv = 1.0 / total;
        row.iter_mut().for_each(|r| *r *= inv);
    })
}

fn fbm_adjoint(
    p: &P<'_>,
    _: &[Option<&Image>],
    _: &Image,
    d: &Image,
    g: &mut G,
) -> Vec<Option<Image>> {
    // out = A / B with A = sum p^o n_o, B = sum p^o.
    let lats = octaves(p, d.n);
    let pers = p.f("persistence") as f64;
    let m = lats.len();
    let amps: Vec<f64> = (0..m).map(|o| pers.powi(o as i32)).collect();
    let damps: Vec<f64> = (0..m)
        .map(|o| {
            if o == 0 {
                0.0
            } else {
                o as f64 * pers.powi(o as i32 - 1)
            }
        })
        .collect();
    let b: f64 = amps.iter().sum();
    let db: f64 = damps.iter().sum();
    let n = d.n;
    let faded = |o: &usize| lats[*o].faded();
    let a0: f64 = (0..m).filter(faded).map(|o| 0.5 * amps[o]).sum();
    let da0: f64 = (0..m).filter(faded).map(|o| 0.5 * damps[o]).sum();
    let sums = par_rows_sum(n, 1, |j, acc| {
        let mut tmp = vec![0.0f32; n];
        let mut a = vec![a0; n];
        let mut da = vec![da0; n];
        for (o, lat) in lats.iter().enumerate().filter(|(o, _)| !faded(o)) {
            lat.row(j, n, &mut tmp);
            for i in 0..n {
                a[i] += amps[o] * tmp[i] as f64;
                da[i] += damps[o] * tmp[i] as f64;
            }
        }
        let drow = &d.data[j * n..(j + 1) * n];
        for i in 0..n {
            acc[0] += drow[i] as f64 * (da[i] * b - a[i] * db) / (b * b);
        }
    });
    g.add("persistence", sums[0]);
    vec![]
}

const CELL_MODES: &[&str] = &["f1", "f2", "f2_f1", "random"];

pub static CELLS: OpSpec = OpSpec {
    name: "cells",
    doc: "cellular (Worley) noise: distance to the nearest (f1) or second nearest (f2) feature point in cell units, their difference, or the nearest cell's random value",
    inputs: &[],
    params: &[
        int("scale", 1, 256, 8, "cells per tile along u"),
        int(
            "scale_y",
            0,
            256,
            0,
            "cells per tile along v (0: same as `scale`); more cells along v squash them into long cells along u",
        ),
        float(
            "jitter",
            0.0,
            1.0,
            0.9,
            "how far feature points stray from their cell centres",
        ),
        choice(
            "mode",
            CELL_MODES,
            "`f1`, `f2`, `f2_f1` (cracks at cell borders) or `random`",
        ),
        SEED,
    ],
    output: OutKind::Grey,
    forward: |p, _, n| {
        let cells = Cells::new(p);
        let mode = p.choice("mode");
        Image::from_rows(n, 1, |j, row| {
            for (i, o) in row.iter_mut().enumerate() {
                let near = cells.nearest(coord(i, n), coord(j, n));
                *o = match mode {
                    0 => near.d1,
                    1 => near.d2,
                    2 => near.d2 - near.d1,
                    _ => near.value,
                };
            }
        })
    },
    adjoint: |p, _, _, d, g| {
        let cells = Cells::new(p);
        let mode = p.choice("mode");
        let n = d.n;
        let s = par_rows_sum(n, 1, |j, acc| {
            for i in 0..n {
                let near = cells.nearest(coord(i, n), coord(j, n));
                let dd = match mode {
                    0 => near.dd1,
                    1 => near.dd2,
                    2 => near.dd2 - near.dd1,
                    _ => 0.0,
                };
                acc[0] += (d.data[j * n + i] * dd) as f64;
            }
        });
        g.add("jitter", s[0]);
        vec![]
    },
};

struct Cells {
    /// Cells per tile along u and along v.
    sx: usize,
    sy: usize,
    jitter: f32,
    /// Per cell: the feature point's offset from the cell centre before
    /// jitter (in [-1/2, 1/2)^2) and a random value.
    table: Vec<CellPoint>,
}

struct CellPoint {
    offset: [f32; 2],
    value: f32,
}

struct Nearest {
    d1: f32,
    d2: f32,
    /// d(d1)/d(jitter) and d(d2)/d(jitter).
    dd1: f32,
    dd2: f32,
    value: f32,
}

impl Cells {
    fn new(p: &P<'_>) -> Self {
        let sx = p.int("scale").max(1) as usize;
        let sy = match p.int("scale_y") {
            0 => sx,
            k => k as usize,
        };
        let jitter = p.f("jitter");
        let mut rng = Rng::new(p.seed("seed", 0));
        let table = (0..sx * sy)
            .map(|_| {
                let (a, b, value) = (rng.next_f32(), rng.next_f32(), rng.next_f32());
                CellPoint {
                    offset: [a - 0.5, b - 0.5],
                    value,
                }
            })
            .collect();
        Self {
            sx,
            sy,
            jitter,
            table,
        }
    }

    /// The two nearest feature points among the 3x3 neighbouring cells (the
    /// usual approximation; exact for f1 since points stay inside their cells).
    /// Compares squared distances and takes the two square roots at the end.
    fn nearest(&self, u: f32, v: f32) -> Nearest {
        let (sx, sy) = (self.sx, self.sy);
        // In cell units, where distances are measured: a cell is square there,
        // so unequal counts stretch the pattern in the tile.
        let (x, y) = (u * sx as f32, v * sy as f32);
        let (cx, cy) = (x.floor(), y.floor());
        // Wrapped cell index of `c + o` for o in -1..=1 on an axis of `s`
        // cells, without a division (c is within one cell of [0, s) since u,
        // v are).
        let wrap = |c: f32, o: i64, s: usize| {
            let k = c as i64 + o;
            let n = s as i64;
            (if k < 0 {
                k + n
            } else if k >= n {
                k - n
            } else {
                k
            }) as usize
        };
        let xs = [wrap(cx, -1, sx), wrap(cx, 0, sx), wrap(cx, 1, sx)];
        let mut best = [(f32::INFINITY, 0usize, 0.0f32, 0.0f32); 2];
        for oy in 0..3 {
            let row = wrap(cy, oy as i64 - 1, sy) * sx;
            let gy = cy + (oy as f32 - 1.0);
            for (ox, &col) in xs.iter().enumerate() {
                let t = &self.table[row + col];
                let dx = (cx + (ox as f32 - 1.0) + 0.5 + self.jitter * t.offset[0]) - x;
                let dy = (gy + 0.5 + self.jitter * t.offset[1]) - y;
                let d2 = dx * dx + dy * dy;
                if d2 < best[0].0 {
                    best[1] = best[0];
                    best[0] = (d2, row + col, dx, dy);
                } else if d2 < best[1].0 {
                    best[1] = (d2, row + col, dx, dy);
                }
            }
        }
        let finish = |(d2, k, dx, dy): (f32, usize, f32, f32)| {
            let dist = d2.sqrt();
            let o = &self.table[k].offset;
            let dd = if dist > 1e-12 {
                (dx * o[0] + dy * o[1]) / dist
            } else {
                0.0
            };
            (dist, dd)
        };
        let ((d1, dd1), (d2, dd2)) = (finish(best[0]), finish(best[1]));
        Nearest {
            d1,
            d2,
            dd1,
            dd2,
            value: self.table[best[0].1].value,
        }
    }
}

pub static WHITE_NOISE: OpSpec = OpSpec {
    name: "white_noise",
    doc: "an independent random value per cell of a fine grid, box-filtered over each pixel (so it is resolution independent, unlike per-pixel noise)",
    inputs: &[],
    params: &[int("scale", 1, 2048, 256, "cells per tile"), SEED],
    output: OutKind::Grey,
    forward: |p, _, n| {
        let s = p.int("scale").max(1) as usize;
        let mut rng = Rng::new(p.seed("seed", 0));
        let table: Vec<f32> = (0..s * s).map(|_| rng.next_f32()).collect();
        let taps: Vec<Vec<(usize, f32)>> = (0..n).map(|i| box_taps(i, n, s)).collect();
        Image::from_rows(n, 1, |j, row| {
            for (i, o) in row.iter_mut().enumerate() {
                let mut acc = 0.0;
                for &(cy, wy) in &taps[j] {
                    for &(cx, wx) in &taps[i] {
                        acc += wy * wx * table[cy * s + cx];
                    }
                }
                *o = acc;
            }
        })
    },
    adjoint: |_, _, _, _, _| vec![],
};

/// The cells of an `s`-cell grid that pixel `i` of `n` overlaps, with the
/// fraction of the pixel each covers.
fn box_taps(i: usize, n: usize, s: usize) -> Vec<(usize, f32)> {
    let (a, b) = (
        i as f64 * s as f64 / n as f64,
        (i + 1) as f64 * s as f64 / n as f64,
    );
    let mut taps = Vec::new();
    let mut k = a.floor();
    while k < b {
        let w = (b.min(k + 1.0) - a.max(k)) / (b - a);
        if w > 0.0 {
            taps.push(((k as usize).min(s - 1), w as f32));
        }
        k += 1.0;
    }
    taps
}
