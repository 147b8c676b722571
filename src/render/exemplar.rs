//! The exemplar renderer: DiffMat's flat-plane render of a material's maps,
//! and its adjoint (image gradients to map gradients).
//!
//! A square plane of side `S` (default 30) lies at `z = 0`; the camera looks
//! straight down from `(0, 0, H)` (default `H = 25`) and a point light sits at
//! the camera (DiffMat's default; both are settable). Pixel `(i, j)` shows the
//! plane point `p = ((u - 1/2) S, (1/2 - v) S, 0)`. With `l` and `v` the unit
//! vectors from `p` to the light and the camera, `h = normalize(l + v)`, the
//! map's normal `n`, linear albedo `a = basecolor^2.2`, metalness `m` and GGX
//! `alpha = roughness^2`:
//!
//! ```text
//! D  = alpha^2 / (pi ((n.h)^2 (alpha^2 - 1) + 1)^2)
//! F  = F0 + (1 - F0) (1 - v.h)^5,           F0 = 0.04 (1 - m) + a m
//! G  = G1(n.l) G1(n.v),  G1(x) = x / (x (1 - k) + k),  k = alpha / 2
//! f  = (1 - m) a / pi + D F G / (4 (n.l) (n.v))
//! L  = f I (n.l) / |light - p|^2 + E ((1 - m) (a + 0.04) + m a)
//! T  = L                                  for L <= K
//!      K + (1 - K) s / (1 + s),  s = (L - K) / (1 - K)    above
//! px = T^(1/2.2)
//! ```
//!
//! Two deliberate departures from DiffMat, both because its render washes
//! whites out: the default intensity `I` is [`DEFAULT_INTENSITY`] rather than
//! DiffMat's 3300 (at 3300 an albedo above about 0.6 clips at the plane's
//! centre, so white paper, plaster and glaze all render as the same blank
//! disc), and radiance above the knee `K` ([`SHOULDER_KNEE`]) rolls off
//! smoothly towards 1 instead of clipping, so highlights keep their shape and
//! every pixel keeps a gradient for the fits. Below the knee the render is
//! DiffMat's exactly.
//!
//! An optional uniform environment of radiance `E` (`ambient`, 0 by default,
//! which is DiffMat's render) adds about what such an environment reflects
//! whatever the normal and roughness: the diffuse albedo plus F0. Under the
//! point light alone a metal is black but for the highlight at the centre;
//! with it, metals and glossy materials show their colour, as they do in a
//! room.
//!
//! The adjoint differentiates this per pixel in forward mode (a dual number
//! carrying the 8 partials w.r.t. base colour, normal, roughness and
//! metalness), which keeps the formula written once.

use crate::material::graph::{MapGrads, Maps};
use crate::material::image::Image;
use std::ops::{Add, Div, Mul, Sub};

/// Camera, light and plane of the exemplar render.
#[derive(Debug, Clone, PartialEq)]
pub struct ExemplarLight {
    /// Side of the rendered plane, in scene units.
    pub plane_size: f32,
    /// Height of the camera above the plane's centre.
    pub camera_height: f32,
    /// Position of the point light.
    pub light_position: [f32; 3],
    /// Radiant intensity of the light per RGB channel.
    pub intensity: [f32; 3],
    /// Radiance `E` of a uniform environment added to the light (see the
    /// module docs), relative to a white diffuse plane's; 0 is DiffMat's.
    pub ambient: f32,
}

/// Light intensity of the default exemplar: a white albedo (0.8 linear) at
/// the plane's centre renders at 0.8 instead of clipping, as it does at
/// DiffMat's 3300 (see the module docs).
pub const DEFAULT_INTENSITY: f32 = 2000.0;

/// Linear radiance above which the render rolls off towards 1 rather than
/// clipping.
pub const SHOULDER_KNEE: f32 = 0.75;

/// DiffMat's renderer geometry (a 30-unit plane seen from 25 units up, the
/// light at the camera), with the light at [`DEFAULT_INTENSITY`].
impl Default for ExemplarLight {
    fn default() -> Self {
        Self {
            plane_size: 30.0,
            camera_height: 25.0,
            light_position: [0.0, 0.0, 25.0],
            intensity: [DEFAULT_INTENSITY; 3],
            ambient: 0.0,
        }
    }
}

/// The display value of linear radiance `x` and its derivative: the
/// shoulder `T` of the module docs, then the display gamma.
#[inline]
fn display(x: f32) -> (f32, f32) {
    if x <= 0.0 {
        return (0.0, 0.0);
    }
    let (t, dt) = if x <= SHOULDER_KNEE {
        (x, 1.0)
    } else {
        let s = (x - SHOULDER_KNEE) / (1.0 - SHOULDER_KNEE);
        (
            SHOULDER_KNEE + (1.0 - SHOULDER_KNEE) * s / (1.0 + s),
            1.0 / ((1.0 + s) * (1.0 + s)),
        )
    };
    let y = t.powf(1.0 / GAMMA);
    (y, y / (GAMMA * t) * dt)
}

/// Display gamma of the exemplar (and of sRGB-ish base colours).
const GAMMA: f32 = 2.2;
/// Fresnel reflectance of dielectrics at normal incidence.
const F0_DIELECTRIC: f32 = 0.04;
/// Floor on cosines and roughness that keeps the BRDF finite.
const EPS: f32 = 1e-4;

trait Scalar:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self>
{
    fn c(v: f32) -> Self;
    fn val(self) -> f32;
    fn powf(self, e: f32) -> Self;
}

impl Scalar for f32 {
    fn c(v: f32) -> Self {
        v
    }
    fn val(self) -> f32 {
        self
    }
    fn powf(self, e: f32) -> Self {
        f32::powf(self, e)
    }
}

/// A value with its partials w.r.t. the 8 map inputs of one pixel.
#[derive(Clone, Copy)]
struct Dual {
    v: f32,
    d: [f32; 8],
}

impl Dual {
    fn var(v: f32, k: usize) -> Self {
        let mut d = [0.0; 8];
        d[k] = 1.0;
        Self { v, d }
    }
}

impl Add for Dual {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self {
            v: self.v + o.v,
            d: std::array::from_fn(|k| self.d[k] + o.d[k]),
        }
    }
}

impl Sub for Dual {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self {
            v: self.v - o.v,
            d: std::array::from_fn(|k| self.d[k] - o.d[k]),
        }
    }
}

#[allow(clippy::suspicious_arithmetic_impl)] // the product rule adds
impl Mul for Dual {
    type Output = Self;
    fn mul(self, o: Self) -> Self {
        Self {
            v: self.v * o.v,
            d: std::array::from_fn(|k| self.d[k] * o.v + self.v * o.d[k]),
        }
    }
}

impl Div for Dual {
    type Output = Self;
    fn div(self, o: Self) -> Self {
        let inv = 1.0 / o.v;
        Self {
            v: self.v * inv,
            d: std::array::from_fn(|k| (self.d[k] - self.v * inv * o.d[k]) * inv),
        }
    }
}

impl Scalar for Dual {
    fn c(v: f32) -> Self {
        Self { v, d: [0.0; 8] }
    }
    fn val(self) -> f32 {
        self.v
    }
    fn powf(self, e: f32) -> Self {
        let y = self.v.powf(e);
        let k = if self.v > 0.0 { e * y / self.v } else { 0.0 };
        Self {
            v: y,
            d: self.d.map(|x| x * k),
        }
    }
}

/// `max(x, lo)` keeping the derivative only where `x` is the larger.
fn at_least<T: Scalar>(x: T, lo: f32) -> T {
    if x.val() > lo { x } else { T::c(lo) }
}

/// Linear radiance of one pixel (before clamping and gamma).
fn shade<T: Scalar>(
    light: &ExemplarLight,
    p: [f32; 3],
    bc: [T; 3],
    n: [T; 3],
    rough: T,
    metal: T,
) -> [T; 3] {
    let cam = [0.0, 0.0, light.camera_height];
    let unit = |a: [f32; 3]| {
        let l = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        (a.map(|x| x / l), l * l)
    };
    let (l, dist2) = unit([
        light.light_position[0] - p[0],
        light.light_position[1] - p[1],
        light.light_position[2] - p[2],
    ]);
    let (v, _) = unit([cam[0] - p[0], cam[1] - p[1], cam[2] - p[2]]);
    let (h, _) = unit([l[0] + v[0], l[1] + v[1], l[2] + v[2]]);
    let dot = |a: [T; 3], b: [f32; 3]| a[0] * T::c(b[0]) + a[1] * T::c(b[1]) + a[2] * T::c(b[2]);
    let one = T::c(1.0);
    let albedo = bc.map(|b| b.powf(GAMMA));
    // Skipped when off: in the adjoint every operation costs a dual number.
    let ambient = |c: usize| {
        if light.ambient == 0.0 {
            return T::c(0.0);
        }
        let reflected = (one - metal) * (albedo[c] + T::c(F0_DIELECTRIC)) + albedo[c] * metal;
        reflected * T::c(light.ambient)
    };
    let nl = dot(n, l);
    if nl.val() <= 0.0 {
        return std::array::from_fn(ambient);
    }
    let nl = at_least(nl, EPS);
    let nv = at_least(dot(n, v), EPS);
    let nh = at_least(dot(n, h), 0.0);
    let vh = (v[0] * h[0] + v[1] * h[1] + v[2] * h[2]).max(0.0);
    let alpha = at_least(rough * rough, EPS);
    let a2 = alpha * alpha;
    let den = nh * nh * (a2 - one) + one;
    let d = a2 / (T::c(std::f32::consts::PI) * den * den);
    let k = alpha * T::c(0.5);
    let g1 = |x: T| x / (x * (one - k) + k);
    let g = g1(nl) * g1(nv);
    let fw = (1.0 - vh).powi(5);
    let spec_common = d * g / (T::c(4.0) * nl * nv);
    let irr = nl / T::c(dist2);
    std::array::from_fn(|c| {
        let f0 = T::c(F0_DIELECTRIC) * (one - metal) + albedo[c] * metal;
        let f = f0 + (one - f0) * T::c(fw);
        let diffuse = (one - metal) * albedo[c] / T::c(std::f32::consts::PI);
        (diffuse + f * spec_common) * irr * T::c(light.intensity[c]) + ambient(c)
    })
}

fn plane_point(light: &ExemplarLight, i: usize, j: usize, n: usize) -> [f32; 3] {
    let s = light.plane_size;
    let u = (i as f32 + 0.5) / n as f32;
    let v = (j as f32 + 0.5) / n as f32;
    [(u - 0.5) * s, (0.5 - v) * s, 0.0]
}

fn pixel_inputs(maps: &Maps, t: usize) -> ([f32; 3], [f32; 3], f32, f32) {
    let bc = [0, 1, 2].map(|k| maps.basecolor.data[3 * t + k].clamp(0.0, 1.0));
    let n = [0, 1, 2].map(|k| maps.normal.data[3 * t + k]);
    (bc, n, maps.roughness.data[t], maps.metallic.data[t])
}

/// Renders `maps` as DiffMat's flat exemplar: display-encoded RGB in `[0, 1]`.
pub fn render_exemplar(maps: &Maps, light: &ExemplarLight) -> Image {
    use rayon::prelude::*;
    let mut img = exemplar_radiance(maps, light);
    img.data.par_iter_mut().for_each(|v| *v = display(*v).0);
    img
}

/// The linear radiance that [`render_exemplar`] displays, before its shoulder
/// and gamma: for callers that add up several lights or tone-map the render
/// as another image was (`library.exemplars`).
pub fn exemplar_radiance(maps: &Maps, light: &ExemplarLight) -> Image {
    let n = maps.size;
    Image::from_rows(n, 3, |j, row| {
        for i in 0..n {
            let (bc, nrm, r, m) = pixel_inputs(maps, j * n + i);
            let rad = shade(light, plane_point(light, i, j, n), bc, nrm, r, m);
            row[i * 3..i * 3 + 3].copy_from_slice(&rad);
        }
    })
}

/// The adjoint of [`render_exemplar`]: gradients w.r.t. the maps from the
/// gradient `d_image` w.r.t. the rendered pixels.
pub fn render_exemplar_adjoint(maps: &Maps, light: &ExemplarLight, d_image: &Image) -> MapGrads {
    let n = maps.size;
    let mut g = MapGrads::zeros(n);
    let rows: Vec<Vec<f32>> = {
        use rayon::prelude::*;
        (0..n)
            .into_par_iter()
            .map(|j| {
                let mut out = vec![0.0f32; 8 * n];
                for i in 0..n {
                    let t = j * n + i;
                    let (bc, nrm, r, m) = pixel_inputs(maps, t);
                    let bcd = [0, 1, 2].map(|k| Dual::var(bc[k], k));
                    let nd = [0, 1, 2].map(|k| Dual::var(nrm[k], 3 + k));
                    let rad = shade(
                        light,
                        plane_point(light, i, j, n),
                        bcd,
                        nd,
                        Dual::var(r, 6),
                        Dual::var(m, 7),
                    );
                    #[allow(clippy::needless_range_loop)] // several arrays share the index
                    for c in 0..3 {
                        let dpx = display(rad[c].v).1 * d_image.data[3 * t + c];
                        if dpx == 0.0 {
                            continue;
                        }
                        for k in 0..8 {
                            out[8 * i + k] += dpx * rad[c].d[k];
                        }
                    }
                    // The base colour is clamped to [0, 1] before shading.
                    for k in 0..3 {
                        let b = maps.basecolor.data[3 * t + k];
                        if !(0.0..=1.0).contains(&b) {
                            out[8 * i + k] = 0.0;
                        }
                    }
                }
                out
            })
            .collect()
    };
    for (j, row) in rows.iter().enumerate() {
        for i in 0..n {
            let t = j * n + i;
            let px = &row[8 * i..8 * i + 8];
            g.basecolor.data[3 * t..3 * t + 3].copy_from_slice(&px[0..3]);
            g.normal.data[3 * t..3 * t + 3].copy_from_slice(&px[3..6]);
            g.roughness.data[t] = px[6];
            g.metallic.data[t] = px[7];
        }
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    fn random_maps(n: usize, rng: &mut Rng) -> Maps {
        let mut normal = Image::zeros(n, 3);
        for px in normal.data.chunks_mut(3) {
            let (x, y) = (rng.range_f32(-0.4, 0.4), rng.range_f32(-0.4, 0.4));
            let l = (x * x + y * y + 1.0).sqrt();
            px.copy_from_slice(&[x / l, y / l, 1.0 / l]);
        }
        let grey = |rng: &mut Rng, lo, hi| Image {
            n,
            c: 1,
            data: (0..n * n).map(|_| rng.range_f32(lo, hi)).collect(),
        };
        Maps {
            size: n,
            basecolor: Image {
                n,
                c: 3,
                data: (0..n * n * 3).map(|_| rng.range_f32(0.1, 0.9)).collect(),
            },
            normal,
            roughness: grey(rng, 0.2, 0.9),
            metallic: grey(rng, 0.0, 1.0),
            height: None,
        }
    }

    #[test]
    fn a_flat_white_diffuse_plane_matches_the_formula_at_its_centre() {
        let n = 9;
        let mut maps = random_maps(n, &mut Rng::new(1));
        maps.basecolor = Image::filled(n, &[0.5, 0.5, 0.5]);
        maps.normal = Image::filled(n, &[0.0, 0.0, 1.0]);
        maps.roughness = Image::filled(n, &[1.0]);
        maps.metallic = Image::filled(n, &[0.0]);
        let light = ExemplarLight::default();
        let img = render_exemplar(&maps, &light);
        // Centre pixel: l = v = h = n, so n.l = n.v = n.h = 1, v.h = 1 (F = F0),
        // alpha = 1: D = 1/pi, k = 1/2, G = 1.
        let a = 0.5f32.powf(2.2);
        let f = a / std::f32::consts::PI + (1.0 / std::f32::consts::PI) * 0.04 / 4.0;
        let expect = (f * DEFAULT_INTENSITY / (25.0 * 25.0)).powf(1.0 / 2.2);
        assert!(f * DEFAULT_INTENSITY / (25.0 * 25.0) < SHOULDER_KNEE);
        let got = img.at(4, 4, 0);
        assert!((got - expect).abs() < 1e-4, "{got} vs {expect}");
    }

    #[test]
    fn whites_stay_distinct_and_highlights_roll_off_smoothly() {
        // Above the knee the render still rises with radiance (no clip) and
        // never reaches 1; the shoulder joins the straight part without a kink.
        let (a, da) = display(SHOULDER_KNEE);
        let (b, db) = display(SHOULDER_KNEE + 1e-4);
        assert!(b > a);
        assert!((a - SHOULDER_KNEE.powf(1.0 / GAMMA)).abs() < 1e-6);
        assert!((da - db).abs() < 1e-3 * da, "{da} vs {db}");
        let (w1, w2, w3) = (display(0.9).0, display(1.5).0, display(50.0).0);
        assert!(w1 < w2 && w2 < w3 && w3 < 1.0, "{w1} {w2} {w3}");
        // A white and a light-grey plane render apart at the centre.
        let n = 9;
        let mut maps = random_maps(n, &mut Rng::new(2));
        maps.normal = Image::filled(n, &[0.0, 0.0, 1.0]);
        maps.roughness = Image::filled(n, &[0.8]);
        maps.metallic = Image::filled(n, &[0.0]);
        let centre = |bc: f32, maps: &mut Maps| {
            maps.basecolor = Image::filled(n, &[bc; 3]);
            render_exemplar(maps, &ExemplarLight::default()).at(4, 4, 0)
        };
        let (white, grey) = (centre(0.95, &mut maps), centre(0.85, &mut maps));
        assert!(white - grey > 0.03, "white {white} vs light grey {grey}");
    }

    #[test]
    fn the_ambient_term_shows_a_metal_in_its_colour() {
        // A metal facing away from the light (normal down) gets nothing from
        // the point light, so what it shows is the environment alone: its
        // linear albedo times `ambient`, through the display curve.
        let n = 2;
        let mut maps = random_maps(n, &mut Rng::new(3));
        maps.basecolor = Image::filled(n, &[0.5, 0.6, 0.7]);
        maps.normal = Image::filled(n, &[0.0, 0.0, -1.0]);
        maps.metallic = Image::filled(n, &[1.0]);
        let dark = render_exemplar(&maps, &ExemplarLight::default());
        assert!(dark.data.iter().all(|&v| v == 0.0), "{:?}", dark.data);
        let light = ExemplarLight {
            ambient: 0.5,
            ..Default::default()
        };
        let lit = render_exemplar(&maps, &light);
        for (t, px) in lit.data.chunks(3).enumerate() {
            for (c, bc) in [0.5f32, 0.6, 0.7].into_iter().enumerate() {
                let expected = display(0.5 * bc.powf(GAMMA)).0;
                assert!((px[c] - expected).abs() < 1e-6, "pixel {t} {c}: {px:?}");
            }
        }
    }

    #[test]
    fn adjoint_matches_finite_differences() {
        let n = 6;
        let mut rng = Rng::new(9);
        let maps = random_maps(n, &mut rng);
        // Uneven channels put pixels both below and on the shoulder.
        // An ambient term too, so that its gradients are checked.
        let light = ExemplarLight {
            intensity: [4000.0, 1500.0, 600.0],
            ambient: 0.2,
            ..Default::default()
        };
        let w = Image {
            n,
            c: 3,
            data: (0..n * n * 3).map(|_| rng.normal() as f32).collect(),
        };
        let loss = |m: &Maps| -> f64 {
            render_exemplar(m, &light)
                .data
                .iter()
                .zip(&w.data)
                .map(|(a, b)| (*a * *b) as f64)
                .sum()
        };
        let g = render_exemplar_adjoint(&maps, &light, &w);
        let h = 1e-3f32;
        let mut worst = 0.0f64;
        for t in 0..n * n {
            type Entry<'a> = (&'a dyn Fn(&mut Maps) -> &mut f32, f32);
            let checks: [Entry<'_>; 8] = [
                (
                    &|m: &mut Maps| &mut m.basecolor.data[3 * t],
                    g.basecolor.data[3 * t],
                ),
                (
                    &|m: &mut Maps| &mut m.basecolor.data[3 * t + 1],
                    g.basecolor.data[3 * t + 1],
                ),
                (
                    &|m: &mut Maps| &mut m.basecolor.data[3 * t + 2],
                    g.basecolor.data[3 * t + 2],
                ),
                (
                    &|m: &mut Maps| &mut m.normal.data[3 * t],
                    g.normal.data[3 * t],
                ),
                (
                    &|m: &mut Maps| &mut m.normal.data[3 * t + 1],
                    g.normal.data[3 * t + 1],
                ),
                (
                    &|m: &mut Maps| &mut m.normal.data[3 * t + 2],
                    g.normal.data[3 * t + 2],
                ),
                (
                    &|m: &mut Maps| &mut m.roughness.data[t],
                    g.roughness.data[t],
                ),
                (&|m: &mut Maps| &mut m.metallic.data[t], g.metallic.data[t]),
            ];
            for (get, an) in checks {
                let mut p = maps.clone();
                *get(&mut p) += h;
                let mut q = maps.clone();
                *get(&mut q) -= h;
                let fd = (loss(&p) - loss(&q)) / (2.0 * h as f64);
                let err = (fd - an as f64).abs() / fd.abs().max(an.abs() as f64).max(0.05);
                worst = worst.max(err);
            }
        }
        assert!(worst < 1e-2, "worst relative error {worst}");
    }
}
