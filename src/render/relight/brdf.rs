//! The BRDF of the relighting renderer — the exemplar's GGX model, term for
//! term (see [`crate::render::exemplar`]: Trowbridge-Reitz D with
//! `alpha = roughness^2`, Schlick Fresnel with `F0 = 0.04 (1 - m) + a m`,
//! Schlick-Smith G with `k = alpha / 2`, Lambertian diffuse `(1 - m) a / pi`)
//! — and the importance sampling that goes with it: a mixture of
//! cosine-weighted directions (diffuse) and GGX half vectors (specular).

use std::f32::consts::PI;

use glam::Vec3;

use crate::geometry::render::orthonormal_basis;

/// Fresnel reflectance of dielectrics at normal incidence (as the exemplar).
const F0_DIELECTRIC: f32 = 0.04;
/// Floor on cosines and alpha that keeps the BRDF finite (as the exemplar).
const EPS: f32 = 1e-4;

/// The material at a shading point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    /// Linear base colour.
    pub albedo: Vec3,
    pub roughness: f32,
    pub metallic: f32,
}

impl Surface {
    fn alpha(&self) -> f32 {
        (self.roughness * self.roughness).max(EPS)
    }

    /// The probability of drawing a specular (GGX) rather than a diffuse
    /// direction: metals and smooth dielectrics lean specular.
    fn specular_probability(&self) -> f32 {
        let m = self.metallic.clamp(0.0, 1.0);
        (m + (1.0 - m) * 0.6 * (1.0 - self.roughness.clamp(0.0, 1.0))).clamp(0.1, 0.9)
    }
}

/// `f(l, v) (n . l)`: reflected radiance per unit radiance arriving from `l`.
/// Zero when `l` is below the shading normal.
pub fn eval(n: Vec3, v: Vec3, l: Vec3, s: &Surface) -> Vec3 {
    let nl = n.dot(l);
    if nl <= 0.0 {
        return Vec3::ZERO;
    }
    let nl = nl.max(EPS);
    let nv = n.dot(v).max(EPS);
    let h = (l + v).normalize_or_zero();
    let nh = n.dot(h).max(0.0);
    let vh = v.dot(h).max(0.0);
    let alpha = s.alpha();
    let d = ggx_d(nh, alpha);
    let k = alpha * 0.5;
    let g1 = |x: f32| x / (x * (1.0 - k) + k);
    let g = g1(nl) * g1(nv);
    let fw = (1.0 - vh).powi(5);
    let f0 = Vec3::splat(F0_DIELECTRIC) * (1.0 - s.metallic) + s.albedo * s.metallic;
    let f = f0 + (Vec3::ONE - f0) * fw;
    let diffuse = (1.0 - s.metallic) * s.albedo / PI;
    (diffuse + f * (d * g / (4.0 * nl * nv))) * nl
}

/// The solid-angle density with which [`sample`] returns `l`.
pub fn pdf(n: Vec3, v: Vec3, l: Vec3, s: &Surface) -> f32 {
    let nl = n.dot(l);
    if nl <= 0.0 {
        return 0.0;
    }
    let p_spec = s.specular_probability();
    let h = (l + v).normalize_or_zero();
    let nh = n.dot(h);
    let vh = v.dot(h);
    let spec = if nh > 0.0 && vh > 0.0 {
        ggx_d(nh, s.alpha()) * nh / (4.0 * vh)
    } else {
        0.0
    };
    (1.0 - p_spec) * nl / PI + p_spec * spec
}

/// Trowbridge-Reitz normal distribution. The denominator
/// `(n.h)^2 (alpha^2 - 1) + 1` is summed as `(n.h)^2 alpha^2 + (1 - n.h)(1 + n.h)`:
/// for the smallest alpha, `alpha^2 - 1` rounds to `-1` in `f32`, and a
/// sampled mirror direction (`n.h = 1`) would divide by zero.
fn ggx_d(nh: f32, alpha: f32) -> f32 {
    let a2 = alpha * alpha;
    let den = nh * nh * a2 + (1.0 - nh) * (1.0 + nh);
    a2 / (PI * den * den)
}

/// Draws an incident direction from three uniform numbers; `None` when the
/// draw falls below the shading normal (it still counts as a sample).
pub fn sample(n: Vec3, v: Vec3, s: &Surface, u: [f32; 3]) -> Option<Vec3> {
    let (t, b) = orthonormal_basis(n);
    let l = if u[0] < s.specular_probability() {
        let alpha = s.alpha();
        let cos2 = (1.0 - u[1]) / (1.0 + (alpha * alpha - 1.0) * u[1]);
        let cos = cos2.max(0.0).sqrt();
        let sin = (1.0 - cos2).max(0.0).sqrt();
        let phi = 2.0 * PI * u[2];
        let h = t * (sin * phi.cos()) + b * (sin * phi.sin()) + n * cos;
        2.0 * v.dot(h) * h - v
    } else {
        let r = u[1].sqrt();
        let phi = 2.0 * PI * u[2];
        t * (r * phi.cos()) + b * (r * phi.sin()) + n * (1.0 - u[1]).max(0.0).sqrt()
    };
    (n.dot(l) > 0.0).then(|| l.normalize())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    fn surfaces() -> [Surface; 3] {
        [
            Surface {
                albedo: Vec3::new(0.6, 0.4, 0.2),
                roughness: 0.8,
                metallic: 0.0,
            },
            Surface {
                albedo: Vec3::new(0.9, 0.8, 0.5),
                roughness: 0.3,
                metallic: 1.0,
            },
            Surface {
                albedo: Vec3::new(0.2, 0.3, 0.8),
                roughness: 0.45,
                metallic: 0.3,
            },
        ]
    }

    /// Uniform directions on the hemisphere around +Z.
    fn uniform_hemisphere(rng: &mut Rng) -> Vec3 {
        let z = rng.next_f32();
        let r = (1.0 - z * z).max(0.0).sqrt();
        let phi = 2.0 * PI * rng.next_f32();
        Vec3::new(r * phi.cos(), r * phi.sin(), z)
    }

    #[test]
    fn a_mirror_smooth_surface_stays_finite_in_its_mirror_direction() {
        // Roughness 0 (a fit can reach it) and the sampled mirror direction,
        // where `n.h = 1` exactly: the BRDF and the density must be finite.
        let n = Vec3::Z;
        let v = Vec3::new(0.3, 0.0, 1.0).normalize();
        let mirror = Vec3::new(-v.x, -v.y, v.z);
        for metallic in [0.0, 1.0] {
            let s = Surface {
                albedo: Vec3::splat(0.9),
                roughness: 0.0,
                metallic,
            };
            let l = sample(n, v, &s, [0.0, 0.5, 0.25]).unwrap();
            assert!((l - mirror).length() < 1e-5, "{l} vs {mirror}");
            for l in [l, mirror] {
                let f = eval(n, v, l, &s);
                let p = pdf(n, v, l, &s);
                assert!(f.is_finite() && p.is_finite() && p > 0.0, "{f} {p}");
                assert!((f / p).is_finite());
            }
        }
    }

    #[test]
    fn sampling_density_integrates_to_the_fraction_above_the_surface() {
        let n = Vec3::Z;
        let v = Vec3::new(0.3, -0.2, 0.9).normalize();
        let mut rng = Rng::new(2);
        for s in surfaces() {
            // Integral of the pdf over the hemisphere: midpoint rule in
            // (cos theta, phi), where the solid angle element is constant.
            let steps = 1500;
            let mut integral = 0.0f64;
            for a in 0..steps {
                let z = (a as f32 + 0.5) / steps as f32;
                let r = (1.0 - z * z).max(0.0).sqrt();
                for b in 0..steps {
                    let phi = 2.0 * PI * (b as f32 + 0.5) / steps as f32;
                    let l = Vec3::new(r * phi.cos(), r * phi.sin(), z);
                    integral += f64::from(pdf(n, v, l, &s));
                }
            }
            integral *= 2.0 * std::f64::consts::PI / (steps * steps) as f64;
            let count = 200_000;
            // Specular draws that reflect below the horizon are lost.
            let mut valid = 0;
            for _ in 0..count {
                valid += usize::from(
                    sample(n, v, &s, [rng.next_f32(), rng.next_f32(), rng.next_f32()]).is_some(),
                );
            }
            let fraction = valid as f64 / count as f64;
            assert!(
                (integral - fraction).abs() < 0.005,
                "{s:?}: {integral} vs {fraction}"
            );
        }
    }

    #[test]
    fn importance_sampled_albedo_matches_brute_force() {
        // The directional albedo, integral of f cos, two ways.
        let n = Vec3::Z;
        let v = Vec3::new(-0.4, 0.1, 0.8).normalize();
        let mut rng = Rng::new(3);
        for s in surfaces() {
            let count = 400_000;
            let mut brute = Vec3::ZERO;
            for _ in 0..count {
                let l = uniform_hemisphere(&mut rng);
                brute += eval(n, v, l, &s) * 2.0 * PI;
            }
            brute /= count as f32;
            let mut sampled = Vec3::ZERO;
            for _ in 0..count / 4 {
                if let Some(l) = sample(n, v, &s, [rng.next_f32(), rng.next_f32(), rng.next_f32()])
                {
                    sampled += eval(n, v, l, &s) / pdf(n, v, l, &s);
                }
            }
            sampled /= (count / 4) as f32;
            let err = (brute - sampled).abs().max_element() / brute.max_element();
            assert!(err < 0.02, "{s:?}: {brute} vs {sampled}");
        }
    }
}
