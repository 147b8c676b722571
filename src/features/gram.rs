//! What the losses compare on feature maps: the Gram matrix (Gatys et al.'s
//! texture descriptor, used by L_gram, eq. 6) with its adjoint, and the
//! distance of channel-normalised feature maps used by matching (eq. 1).

use super::FeatureError;
use crate::imaging::Planar;
use nalgebra::{DMatrixView, DMatrixViewMut};

/// Keeps the normalisation of an all-zero feature vector finite.
const NORM_EPS: f32 = 1e-10;

/// The `C x C` Gram matrix (row-major) of a `C x H x W` feature map, divided by
/// the number of pixels: `G[i][j] = mean over pixels of F_i * F_j`.
pub fn gram(map: &Planar) -> Vec<f32> {
    let (c, p) = (map.channels, map.width * map.height);
    let mut g = vec![0.0f32; c * c];
    if p == 0 {
        return g;
    }
    // Row-major C x P is P x C column-major. Its transpose is copied to contiguous
    // storage: nalgebra's small-matrix path mishandles views with a row stride.
    let f = DMatrixView::from_slice(&map.data, p, c);
    let mut transposed = vec![0.0f32; c * p];
    for i in 0..c {
        for k in 0..p {
            transposed[k * c + i] = map.data[i * p + k];
        }
    }
    let ft = DMatrixView::from_slice(&transposed, c, p);
    DMatrixViewMut::from_slice(&mut g, c, c).gemm(1.0 / p as f32, &ft, &f, 0.0);
    g
}

/// The adjoint of [`gram`]: dL/dF given dL/dG (row-major `C x C`).
pub fn gram_vjp(map: &Planar, grad_gram: &[f32]) -> Result<Planar, FeatureError> {
    let (c, p) = (map.channels, map.width * map.height);
    if grad_gram.len() != c * c {
        return Err(FeatureError::GradientShape);
    }
    // dF = F (dG + dG^T) / P, in the P x C column-major view.
    let mut sym = vec![0.0f32; c * c];
    for i in 0..c {
        for j in 0..c {
            sym[i * c + j] = grad_gram[i * c + j] + grad_gram[j * c + i];
        }
    }
    let mut out = Planar::zeros(c, map.width, map.height);
    if p > 0 {
        let f = DMatrixView::from_slice(&map.data, p, c);
        let s = DMatrixView::from_slice(&sym, c, c);
        DMatrixViewMut::from_slice(&mut out.data, p, c).gemm(1.0 / p as f32, &f, &s, 0.0);
    }
    Ok(out)
}

/// The mean absolute difference of the Gram matrices of `a` and `b`, and its
/// gradient with respect to `a` (L_gram for one layer, eq. 6).
pub fn gram_l1(a: &Planar, b: &Planar) -> Result<(f32, Planar), FeatureError> {
    if a.channels != b.channels {
        return Err(FeatureError::LayerMismatch);
    }
    let (ga, gb) = (gram(a), gram(b));
    let n = ga.len().max(1) as f32;
    let loss = ga.iter().zip(&gb).map(|(x, y)| (x - y).abs()).sum::<f32>() / n;
    let grad: Vec<f32> = ga
        .iter()
        .zip(&gb)
        .map(|(x, y)| (x - y).signum() * f32::from(x != y) / n)
        .collect();
    Ok((loss, gram_vjp(a, &grad)?))
}

/// Eq. 1's distance between two images' features: over layers and pixels, the
/// squared difference of the feature vectors, each scaled to unit length across
/// channels (as in perceptual distances, so that layers of different magnitude
/// compare alike).
pub fn normalised_distance(a: &[Planar], b: &[Planar]) -> Result<f64, FeatureError> {
    if a.len() != b.len() {
        return Err(FeatureError::LayerMismatch);
    }
    let mut total = 0.0f64;
    for (fa, fb) in a.iter().zip(b) {
        if (fa.channels, fa.width, fa.height) != (fb.channels, fb.width, fb.height) {
            return Err(FeatureError::LayerMismatch);
        }
        let p = fa.width * fa.height;
        let norms = |f: &Planar| -> Vec<f32> {
            (0..p)
                .map(|i| {
                    (0..f.channels)
                        .map(|c| f.data[c * p + i].powi(2))
                        .sum::<f32>()
                        .sqrt()
                        + NORM_EPS
                })
                .collect()
        };
        let (na, nb) = (norms(fa), norms(fb));
        let mut layer = 0.0f64;
        for c in 0..fa.channels {
            for i in 0..p {
                let d = fa.data[c * p + i] / na[i] - fb.data[c * p + i] / nb[i];
                layer += f64::from(d * d);
            }
        }
        total += layer / p.max(1) as f64;
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::super::net::tests::random_planar;
    use super::*;

    #[test]
    fn gram_matches_its_definition() {
        let f = random_planar(5, 7, 3, 1);
        let g = gram(&f);
        let p = 21;
        for i in 0..5 {
            for j in 0..5 {
                let direct: f32 = (0..p)
                    .map(|k| f.data[i * p + k] * f.data[j * p + k])
                    .sum::<f32>()
                    / p as f32;
                assert!((g[i * 5 + j] - direct).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn gram_l1_gradient_matches_finite_differences() {
        let a = random_planar(4, 6, 5, 2);
        let b = random_planar(4, 6, 5, 3);
        let (_, grad) = gram_l1(&a, &b).unwrap();
        let v = random_planar(4, 6, 5, 4).map_data(|x| x - 0.5);
        let eps = 1e-3f32;
        let at = |s: f32| {
            let mut x = a.clone();
            x.data
                .iter_mut()
                .zip(&v.data)
                .for_each(|(p, q)| *p += s * q);
            f64::from(gram_l1(&x, &b).unwrap().0)
        };
        let fd = (at(eps) - at(-eps)) / (2.0 * f64::from(eps));
        let an: f64 = grad
            .data
            .iter()
            .zip(&v.data)
            .map(|(g, q)| f64::from(g * q))
            .sum();
        assert!(
            (fd - an).abs() < 0.02 * fd.abs().max(1e-4),
            "fd {fd}, adjoint {an}"
        );
    }

    #[test]
    fn normalised_distance_ignores_scale_and_sees_direction() {
        let a = random_planar(6, 4, 4, 5);
        let scaled = a.clone().map_data(|x| 3.0 * x);
        assert!(normalised_distance(std::slice::from_ref(&a), &[scaled]).unwrap() < 1e-9);
        // Opposite unit vectors differ by 2 in length: squared 4 per pixel.
        let neg = a.clone().map_data(|x| -x);
        let d = normalised_distance(std::slice::from_ref(&a), &[neg]).unwrap();
        assert!((d - 4.0).abs() < 1e-3, "{d}");
        assert!(normalised_distance(std::slice::from_ref(&a), &[]).is_err());
    }
}
