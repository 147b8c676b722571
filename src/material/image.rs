//! Float image buffers on the tileable unit square, and the row-parallel loops
//! the op kernels are written with.
//!
//! An [`Image`] is `n x n` pixels of `c` interleaved channels (1 = grey, 3 =
//! colour). Pixel `(i, j)` (column, row) samples the unit square at
//! `u = (i + 0.5) / n`, `v = (j + 0.5) / n`, with rows running down the image.
//! Every lookup wraps around, which is what makes the materials tile.

use rayon::prelude::*;

/// An `n x n` float image with `c` interleaved channels.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Side length in pixels.
    pub n: usize,
    /// Channels per pixel: 1 (grey) or 3 (colour).
    pub c: usize,
    /// Row-major, interleaved: `data[(j * n + i) * c + k]`.
    pub data: Vec<f32>,
}

/// The unit-square coordinate of pixel centre `i` of `n`.
#[inline]
pub fn coord(i: usize, n: usize) -> f32 {
    (i as f32 + 0.5) / n as f32
}

/// Linear interpolation weights of a wrapped 1-D lookup at continuous pixel
/// position `x` (pixel centre `i` sits at `x = i`): `(i0, i1, t)` with the value
/// `(1 - t) * a[i0] + t * a[i1]`.
#[inline]
pub fn lerp_taps(x: f32, n: usize) -> (usize, usize, f32) {
    let f = x.floor();
    let t = x - f;
    let (k, m) = (f as i64, n as i64);
    // Most lookups land inside the tile: skip the division there.
    let i0 = if (0..m).contains(&k) {
        k
    } else {
        k.rem_euclid(m)
    } as usize;
    let i1 = if i0 + 1 == n { 0 } else { i0 + 1 };
    (i0, i1, t)
}

impl Image {
    /// A black image.
    pub fn zeros(n: usize, c: usize) -> Self {
        Self {
            n,
            c,
            data: vec![0.0; n * n * c],
        }
    }

    /// An image whose every pixel is `value` (of length `c`).
    pub fn filled(n: usize, value: &[f32]) -> Self {
        let c = value.len();
        let mut data = Vec::with_capacity(n * n * c);
        for _ in 0..n * n {
            data.extend_from_slice(value);
        }
        Self { n, c, data }
    }

    /// Builds an image row by row in parallel; `f(j, row)` fills row `j`.
    pub fn from_rows(n: usize, c: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) -> Self {
        let mut img = Self::zeros(n, c);
        img.data
            .par_chunks_mut(n * c)
            .enumerate()
            .for_each(|(j, row)| f(j, row));
        img
    }

    /// Values per row.
    #[inline]
    pub fn row_len(&self) -> usize {
        self.n * self.c
    }

    /// Channel `k` of pixel `(i, j)`.
    #[inline]
    pub fn at(&self, i: usize, j: usize, k: usize) -> f32 {
        self.data[(j * self.n + i) * self.c + k]
    }

    /// Adds `other` (same shape) into `self`.
    pub fn add_assign(&mut self, other: &Image) {
        debug_assert_eq!((self.n, self.c), (other.n, other.c));
        self.data
            .par_iter_mut()
            .zip(other.data.par_iter())
            .for_each(|(a, b)| *a += *b);
    }

    /// Rows become columns; used to run a horizontal 1-D pass vertically.
    pub fn transpose(&self) -> Image {
        let (n, c) = (self.n, self.c);
        Image::from_rows(n, c, |j, row| {
            for i in 0..n {
                let src = (i * n + j) * c;
                row[i * c..i * c + c].copy_from_slice(&self.data[src..src + c]);
            }
        })
    }

    /// Bilinear, wrapped lookup at continuous pixel position `(x, y)`, written to `out`.
    #[inline]
    pub fn sample(&self, x: f32, y: f32, out: &mut [f32]) {
        let (i0, i1, tx) = lerp_taps(x, self.n);
        let (j0, j1, ty) = lerp_taps(y, self.n);
        let c = self.c;
        let w = [
            (1.0 - tx) * (1.0 - ty),
            tx * (1.0 - ty),
            (1.0 - tx) * ty,
            tx * ty,
        ];
        let idx = [
            (j0 * self.n + i0) * c,
            (j0 * self.n + i1) * c,
            (j1 * self.n + i0) * c,
            (j1 * self.n + i1) * c,
        ];
        #[allow(clippy::needless_range_loop)] // several arrays share the index
        for k in 0..c {
            out[k] = w[0] * self.data[idx[0] + k]
                + w[1] * self.data[idx[1] + k]
                + w[2] * self.data[idx[2] + k]
                + w[3] * self.data[idx[3] + k];
        }
    }

    /// Spatial derivative of [`Image::sample`] at `(x, y)`: writes `d/dx` and
    /// `d/dy` (per pixel unit) of every channel.
    #[inline]
    pub fn sample_grad(&self, x: f32, y: f32, dx: &mut [f32], dy: &mut [f32]) {
        let (i0, i1, tx) = lerp_taps(x, self.n);
        let (j0, j1, ty) = lerp_taps(y, self.n);
        let c = self.c;
        let n = self.n;
        for k in 0..c {
            let a = self.data[(j0 * n + i0) * c + k];
            let b = self.data[(j0 * n + i1) * c + k];
            let d = self.data[(j1 * n + i0) * c + k];
            let e = self.data[(j1 * n + i1) * c + k];
            dx[k] = (1.0 - ty) * (b - a) + ty * (e - d);
            dy[k] = (1.0 - tx) * (d - a) + tx * (e - b);
        }
    }
}

/// The transpose of [`Image::sample`]: adds `g` (one value per channel) into a
/// flat `n x n x c` buffer at the four taps of `(x, y)`.
#[inline]
pub fn splat(buf: &mut [f32], n: usize, c: usize, x: f32, y: f32, g: &[f32]) {
    let (i0, i1, tx) = lerp_taps(x, n);
    let (j0, j1, ty) = lerp_taps(y, n);
    let taps = [
        ((j0 * n + i0) * c, (1.0 - tx) * (1.0 - ty)),
        ((j0 * n + i1) * c, tx * (1.0 - ty)),
        ((j1 * n + i0) * c, (1.0 - tx) * ty),
        ((j1 * n + i1) * c, tx * ty),
    ];
    for (base, w) in taps {
        for k in 0..c {
            buf[base + k] += w * g[k];
        }
    }
}

/// Runs `f(j, acc)` for every row `j < rows` in parallel and sums the `k`
/// accumulators: how adjoints reduce parameter gradients (in f64, so sums over
/// millions of pixels keep their precision).
///
/// Each row gets its own accumulator and the rows are summed in order, so the
/// result is bit-identical whatever the thread count and scheduling (a rayon
/// `fold`/`reduce` groups the additions by how work happened to be split,
/// which made gradients, and so fitted materials, differ from run to run).
pub fn par_rows_sum(rows: usize, k: usize, f: impl Fn(usize, &mut [f64]) + Sync) -> Vec<f64> {
    let per_row: Vec<Vec<f64>> = (0..rows)
        .into_par_iter()
        .map(|j| {
            let mut acc = vec![0.0f64; k];
            f(j, &mut acc);
            acc
        })
        .collect();
    sum_in_order(per_row, k)
}

/// Like [`par_rows_sum`], but `f(j, rows, acc)` also gets row `j` of each image
/// in `images`, to write per-pixel input adjoints in the same sweep.
pub fn par_rows_multi(
    images: &mut [&mut Image],
    k: usize,
    f: impl Fn(usize, &mut [&mut [f32]], &mut [f64]) + Sync,
) -> Vec<f64> {
    let rows = images.first().map_or(0, |img| img.n);
    let mut per_row: Vec<Vec<&mut [f32]>> = (0..rows).map(|_| Vec::new()).collect();
    for img in images.iter_mut() {
        let w = img.row_len();
        for (j, row) in img.data.chunks_mut(w).enumerate() {
            per_row[j].push(row);
        }
    }
    let sums: Vec<Vec<f64>> = per_row
        .into_par_iter()
        .enumerate()
        .map(|(j, mut slices)| {
            let mut acc = vec![0.0f64; k];
            f(j, &mut slices, &mut acc);
            acc
        })
        .collect();
    sum_in_order(sums, k)
}

/// The element-wise sum of `parts`, added in their order (deterministic).
fn sum_in_order(parts: Vec<Vec<f64>>, k: usize) -> Vec<f64> {
    parts.into_iter().fold(vec![0.0f64; k], add_vecs)
}

/// The number of bands [`par_scatter`] cuts rows into. It is fixed, not the
/// thread count: the bands' buffers are summed at the end, and a different
/// number of bands groups the float additions differently, so the result
/// would depend on the machine and on `-j`.
pub const SCATTER_BANDS: usize = 8;

/// Scatter in parallel without races: the rows are cut into
/// [`SCATTER_BANDS`] bands, each band adds into a private buffer of `len`
/// floats (and `k` gradient sums), and the buffers are summed at the end, in
/// band order.
pub fn par_scatter(
    rows: usize,
    len: usize,
    k: usize,
    f: impl Fn(usize, &mut [f32], &mut [f64]) + Sync,
) -> (Vec<f32>, Vec<f64>) {
    let bands = SCATTER_BANDS.clamp(1, rows.max(1));
    let per = rows.div_ceil(bands);
    let parts: Vec<(Vec<f32>, Vec<f64>)> = (0..bands)
        .into_par_iter()
        .map(|b| {
            let mut buf = vec![0.0f32; len];
            let mut acc = vec![0.0f64; k];
            for j in b * per..((b + 1) * per).min(rows) {
                f(j, &mut buf, &mut acc);
            }
            (buf, acc)
        })
        .collect();
    let mut iter = parts.into_iter();
    let (mut buf, mut acc) = iter
        .next()
        .unwrap_or_else(|| (vec![0.0; len], vec![0.0; k]));
    for (b, a) in iter {
        buf.iter_mut().zip(&b).for_each(|(x, y)| *x += *y);
        acc = add_vecs(acc, a);
    }
    (buf, acc)
}

fn add_vecs(mut a: Vec<f64>, b: Vec<f64>) -> Vec<f64> {
    a.iter_mut().zip(&b).for_each(|(x, y)| *x += *y);
    a
}

/// `clamp(z, 0, 1)` eased with `3s^2 - 2s^3`, and its derivative: the smooth
/// step every pattern edge goes through so that edges have gradients.
#[inline]
pub fn smoothstep(z: f32) -> (f32, f32) {
    if z <= 0.0 {
        (0.0, 0.0)
    } else if z >= 1.0 {
        (1.0, 0.0)
    } else {
        (z * z * (3.0 - 2.0 * z), 6.0 * z * (1.0 - z))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splat_is_the_transpose_of_sample() {
        let mut rng = crate::util::Rng::new(3);
        let n = 7;
        let img = Image {
            n,
            c: 2,
            data: (0..n * n * 2).map(|_| rng.next_f32()).collect(),
        };
        let (x, y) = (rng.range_f32(-10.0, 10.0), rng.range_f32(-10.0, 10.0));
        let g = [0.3f32, -1.7];
        let mut s = [0.0f32; 2];
        img.sample(x, y, &mut s);
        let lhs = (s[0] * g[0] + s[1] * g[1]) as f64;
        let mut buf = vec![0.0f32; n * n * 2];
        splat(&mut buf, n, 2, x, y, &g);
        let rhs: f64 = buf
            .iter()
            .zip(&img.data)
            .map(|(a, b)| (*a * *b) as f64)
            .sum();
        assert!((lhs - rhs).abs() < 1e-5, "{lhs} vs {rhs}");
    }

    #[test]
    fn sample_at_pixel_centres_is_exact_and_wraps() {
        let img = Image::from_rows(4, 1, |j, row| {
            for (i, v) in row.iter_mut().enumerate() {
                *v = (j * 4 + i) as f32;
            }
        });
        let mut out = [0.0];
        img.sample(2.0, 1.0, &mut out);
        assert_eq!(out[0], 6.0);
        img.sample(-1.0, 5.0, &mut out);
        assert_eq!(out[0], img.at(3, 1, 0));
        assert_eq!(img.transpose().at(1, 2, 0), img.at(2, 1, 0));
    }
}
