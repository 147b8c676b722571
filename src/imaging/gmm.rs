//! Gaussian mixture colour models for the graph cut of [`super::graphcut`],
//! as GrabCut (Rother et al. 2004) uses: a few full-covariance Gaussians in
//! RGB, fitted by k-means from a deterministic start, so the same pixels
//! always give the same model.

/// Added to the diagonal of every covariance (in squared 8-bit steps): a
/// component of one flat colour would otherwise have no volume.
const REGULARISATION: f64 = 4.0;

/// Lloyd iterations of the k-means fit.
const KMEANS_ITERATIONS: usize = 8;

/// The most samples a model is fitted on; more are taken at an even stride.
pub const MAX_SAMPLES: usize = 6000;

/// One Gaussian of the mixture, with what its density needs precomputed.
#[derive(Debug, Clone, PartialEq)]
struct Component {
    mean: [f64; 3],
    /// The inverse covariance, row-major.
    inverse: [f64; 9],
    /// `ln(weight) - ln(det)/2 - 3/2 ln(2 pi)`.
    log_norm: f64,
}

/// A colour distribution: a mixture of Gaussians in RGB (0-255 per channel).
#[derive(Debug, Clone, PartialEq)]
pub struct ColourModel {
    components: Vec<Component>,
}

impl ColourModel {
    /// Fits at most `k` components to `samples` (taken at an even stride
    /// when there are more than [`MAX_SAMPLES`]); `None` without samples.
    pub fn fit(samples: &[[u8; 3]], k: usize) -> Option<Self> {
        if samples.is_empty() {
            return None;
        }
        let stride = samples.len().div_ceil(MAX_SAMPLES).max(1);
        let points: Vec<[f64; 3]> = samples
            .iter()
            .step_by(stride)
            .map(|p| p.map(f64::from))
            .collect();
        let centres = kmeans(&points, k.max(1));
        let mut groups: Vec<Vec<[f64; 3]>> = vec![Vec::new(); centres.len()];
        for p in &points {
            groups[nearest(&centres, p)].push(*p);
        }
        let total = points.len() as f64;
        let components = groups
            .iter()
            .filter(|g| !g.is_empty())
            .map(|g| Component::of(g, g.len() as f64 / total))
            .collect();
        Some(Self { components })
    }

    /// `-ln p(colour)`, the data cost of giving `colour` this model's label.
    pub fn cost(&self, colour: [u8; 3]) -> f64 {
        let x = colour.map(f64::from);
        let logs: Vec<f64> = self.components.iter().map(|c| c.log_density(&x)).collect();
        let top = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = logs.iter().map(|l| (l - top).exp()).sum();
        -(top + sum.ln())
    }
}

impl Component {
    fn of(points: &[[f64; 3]], weight: f64) -> Self {
        let n = points.len() as f64;
        let mut mean = [0.0; 3];
        for p in points {
            for c in 0..3 {
                mean[c] += p[c] / n;
            }
        }
        let mut cov = [0.0; 9];
        for p in points {
            for i in 0..3 {
                for j in 0..3 {
                    cov[3 * i + j] += (p[i] - mean[i]) * (p[j] - mean[j]) / n;
                }
            }
        }
        for i in 0..3 {
            cov[4 * i] += REGULARISATION;
        }
        let (inverse, det) = invert3(&cov);
        Self {
            mean,
            inverse,
            log_norm: weight.ln() - 0.5 * det.ln() - 1.5 * (std::f64::consts::TAU).ln(),
        }
    }

    fn log_density(&self, x: &[f64; 3]) -> f64 {
        let d = [
            x[0] - self.mean[0],
            x[1] - self.mean[1],
            x[2] - self.mean[2],
        ];
        let mut q = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                q += d[i] * self.inverse[3 * i + j] * d[j];
            }
        }
        self.log_norm - 0.5 * q
    }
}

/// The inverse and determinant of a symmetric positive definite 3x3 matrix.
fn invert3(m: &[f64; 9]) -> ([f64; 9], f64) {
    let [a, b, c, d, e, f, g, h, i] = *m;
    let co = [
        e * i - f * h,
        c * h - b * i,
        b * f - c * e,
        f * g - d * i,
        a * i - c * g,
        c * d - a * f,
        d * h - e * g,
        b * g - a * h,
        a * e - b * d,
    ];
    let det = (a * co[0] + b * co[3] + c * co[6]).max(1e-9);
    (co.map(|x| x / det), det)
}

fn distance2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|c| (a[c] - b[c]).powi(2)).sum()
}

fn nearest(centres: &[[f64; 3]], p: &[f64; 3]) -> usize {
    let mut best = (f64::INFINITY, 0);
    for (k, c) in centres.iter().enumerate() {
        let d = distance2(c, p);
        if d < best.0 {
            best = (d, k);
        }
    }
    best.1
}

/// `k` centres by Lloyd's iterations from a farthest-point start (the first
/// point nearest the mean, then each point farthest from those chosen).
fn kmeans(points: &[[f64; 3]], k: usize) -> Vec<[f64; 3]> {
    let n = points.len() as f64;
    let mut mean = [0.0; 3];
    for p in points {
        for c in 0..3 {
            mean[c] += p[c] / n;
        }
    }
    let mut centres = vec![points[nearest(points, &mean)]];
    let mut gap: Vec<f64> = points.iter().map(|p| distance2(p, &centres[0])).collect();
    while centres.len() < k {
        let (far, &d) = gap
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap_or((0, &0.0));
        if d <= 0.0 {
            break;
        }
        centres.push(points[far]);
        for (g, p) in gap.iter_mut().zip(points) {
            *g = g.min(distance2(p, &points[far]));
        }
    }
    for _ in 0..KMEANS_ITERATIONS {
        let mut sums = vec![[0.0f64; 4]; centres.len()];
        for p in points {
            let s = &mut sums[nearest(&centres, p)];
            for c in 0..3 {
                s[c] += p[c];
            }
            s[3] += 1.0;
        }
        for (centre, s) in centres.iter_mut().zip(&sums) {
            if s[3] > 0.0 {
                *centre = [s[0] / s[3], s[1] / s[3], s[2] / s[3]];
            }
        }
    }
    centres
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mixture_prefers_its_own_colours() {
        // Red and blue pixels, with a little noise.
        let samples: Vec<[u8; 3]> = (0..400u32)
            .map(|i| {
                let n = (i * 37 % 11) as u8;
                if i % 2 == 0 {
                    [200 + n, 20 + n, 30]
                } else {
                    [20, 30 + n, 210 - n]
                }
            })
            .collect();
        let model = ColourModel::fit(&samples, 5).unwrap();
        let green = ColourModel::fit(&[[30, 200, 40]; 50], 5).unwrap();
        for colour in [[205, 25, 30], [20, 35, 205]] {
            assert!(model.cost(colour) < green.cost(colour), "{colour:?}");
        }
        assert!(model.cost([30, 200, 40]) > green.cost([30, 200, 40]));
        assert!(ColourModel::fit(&[], 5).is_none());
        // One flat colour is a proper density, not a spike.
        assert!(green.cost([30, 200, 40]).is_finite());
    }
}
