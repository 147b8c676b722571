//! Environment lighting: an equirectangular map of linear radiance, read
//! from a Radiance `.hdr` file or built in code, with importance sampling
//! proportional to its luminance.
//!
//! Directions: Y up; the map's top row is straight up, its centre column
//! looks along -Z (north, the way the front camera looks), and longitude
//! grows towards +X (east). [`Environment::rotated`] turns the map about +Y.
//!
//! The map is piecewise constant per texel, and so is the sampling density in
//! texel space: texel `(i, j)` is chosen with probability proportional to its
//! luminance times `sin(theta)` of its row (its solid angle), then a point
//! uniformly inside it. Converted to solid angle the density is
//! `p(w) = P(i, j) W H / (2 pi^2 sin theta)` — exactly the density the
//! samples have, so the estimator stays unbiased; see [`Environment::pdf`].

use std::f32::consts::PI;
use std::path::{Path, PathBuf};

use glam::Vec3;

/// Widest map kept in memory; larger files are box-filtered down to this.
pub const MAX_WIDTH: usize = 1024;

/// Why an environment could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum EnvironmentError {
    #[error("cannot read environment `{}`: {reason}", path.display())]
    Read { path: PathBuf, reason: String },
    #[error(
        "environment `{}` is {width}x{height}; expected an equirectangular map twice as wide as high",
        path.display()
    )]
    Shape {
        path: PathBuf,
        width: u32,
        height: u32,
    },
    #[error("environment `{}` has non-finite or negative radiance", path.display())]
    Values { path: PathBuf },
}

/// A direction drawn from the environment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvSample {
    pub direction: Vec3,
    pub radiance: Vec3,
    /// Density w.r.t. solid angle.
    pub pdf: f32,
}

/// An equirectangular environment with its sampling tables.
#[derive(Debug, Clone)]
pub struct Environment {
    /// A name for reports (`sky`, a file name, ...).
    pub name: String,
    width: usize,
    height: usize,
    texels: Vec<Vec3>,
    /// Sine and cosine of the map's turn about +Y (every sample turns a
    /// direction, so they are kept rather than the angle).
    rotation_sin_cos: (f32, f32),
    /// Probability of each texel (empty when the map is dark).
    prob: Vec<f32>,
    /// Walker's alias table over the texels, for O(1) sampling: texel `k`
    /// keeps a draw that lands in it with probability `.0`, and hands the
    /// rest to texel `.1` (one entry, so a draw costs one memory access).
    alias: Vec<(f32, u32)>,
}

impl Environment {
    /// A map of `width x height` texels of linear RGB radiance, row-major from the top.
    pub fn new(name: impl Into<String>, width: usize, height: usize, texels: Vec<Vec3>) -> Self {
        assert_eq!(texels.len(), width * height, "texel count");
        let mut env = Self {
            name: name.into(),
            width,
            height,
            texels,
            rotation_sin_cos: (0.0, 1.0),
            prob: Vec::new(),
            alias: Vec::new(),
        };
        env.build_tables();
        env
    }

    /// A map baked from a radiance function of the direction.
    pub fn from_fn(
        name: impl Into<String>,
        width: usize,
        height: usize,
        radiance: impl Fn(Vec3) -> Vec3,
    ) -> Self {
        let mut texels = Vec::with_capacity(width * height);
        for j in 0..height {
            for i in 0..width {
                let u = (i as f32 + 0.5) / width as f32;
                let v = (j as f32 + 0.5) / height as f32;
                texels.push(radiance(direction_of(u, v)));
            }
        }
        Self::new(name, width, height, texels)
    }

    /// Reads an equirectangular Radiance `.hdr` (or any image the `image`
    /// crate decodes; 8-bit files are taken as sRGB-ish display values).
    pub fn load(path: &Path) -> Result<Self, EnvironmentError> {
        let img = image::open(path)
            .map_err(|e| EnvironmentError::Read {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })?
            .into_rgb32f();
        let (w, h) = img.dimensions();
        if h == 0 || w.abs_diff(2 * h) > w / 50 {
            return Err(EnvironmentError::Shape {
                path: path.to_path_buf(),
                width: w,
                height: h,
            });
        }
        if img.as_raw().iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(EnvironmentError::Values {
                path: path.to_path_buf(),
            });
        }
        let factor = (w as usize).div_ceil(MAX_WIDTH);
        let (width, height) = (w as usize / factor, h as usize / factor);
        let mut texels = vec![Vec3::ZERO; width * height];
        for (j, row) in texels.chunks_mut(width).enumerate() {
            for (i, t) in row.iter_mut().enumerate() {
                let mut sum = Vec3::ZERO;
                for dy in 0..factor {
                    for dx in 0..factor {
                        let p = img.get_pixel((i * factor + dx) as u32, (j * factor + dy) as u32);
                        sum += Vec3::from_array(p.0);
                    }
                }
                *t = sum / (factor * factor) as f32;
            }
        }
        let name = path
            .file_name()
            .map_or_else(|| "hdr".into(), |n| n.to_string_lossy().into_owned());
        Ok(Self::new(name, width, height, texels))
    }

    /// The same map turned by `degrees` about +Y (counter-clockwise seen from above).
    pub fn rotated(mut self, degrees: f32) -> Self {
        self.rotation_sin_cos = degrees.to_radians().sin_cos();
        self
    }

    /// The same map with every texel multiplied by `k`.
    pub fn scaled(mut self, k: f32) -> Self {
        for t in &mut self.texels {
            *t *= k;
        }
        self
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The luminance of the irradiance on a surface facing straight up
    /// (`integral of L cos` over the upper hemisphere), used to set exposure.
    pub fn upward_irradiance(&self) -> f32 {
        let mut sum = 0.0f64;
        for j in 0..self.height {
            let (theta, d_omega) = self.row_geometry(j);
            let cos = theta.cos().max(0.0);
            let row: f64 = self.texels[j * self.width..(j + 1) * self.width]
                .iter()
                .map(|t| f64::from(luminance(*t)))
                .sum();
            sum += row * f64::from(cos * d_omega);
        }
        sum as f32
    }

    /// Polar angle of row `j`'s centre and the solid angle of one of its texels.
    fn row_geometry(&self, j: usize) -> (f32, f32) {
        let theta = PI * (j as f32 + 0.5) / self.height as f32;
        let d_theta = PI / self.height as f32;
        let d_phi = 2.0 * PI / self.width as f32;
        (theta, theta.sin() * d_theta * d_phi)
    }

    fn build_tables(&mut self) {
        let (w, h) = (self.width, self.height);
        let mut weights = vec![0.0f64; w * h];
        for j in 0..h {
            let sin = f64::from(self.row_geometry(j).0.sin());
            for i in 0..w {
                weights[j * w + i] = f64::from(luminance(self.texels[j * w + i]).max(0.0)) * sin;
            }
        }
        let total: f64 = weights.iter().sum();
        if total <= 0.0 || !total.is_finite() {
            return;
        }
        self.prob = weights.iter().map(|&x| (x / total) as f32).collect();
        self.alias = alias_table(&weights, total);
    }

    /// Whether the map has any light to sample.
    pub fn is_dark(&self) -> bool {
        self.prob.is_empty()
    }

    fn to_local(&self, d: Vec3) -> Vec3 {
        let (s, c) = self.rotation_sin_cos;
        Vec3::new(c * d.x - s * d.z, d.y, s * d.x + c * d.z)
    }

    fn to_world(&self, d: Vec3) -> Vec3 {
        let (s, c) = self.rotation_sin_cos;
        Vec3::new(c * d.x + s * d.z, d.y, -s * d.x + c * d.z)
    }

    /// The texel a world direction falls in.
    fn texel_of(&self, d: Vec3) -> (usize, usize, f32) {
        let l = self.to_local(d);
        let (u, v) = uv_of(l);
        let i = ((u * self.width as f32) as usize).min(self.width - 1);
        let j = ((v * self.height as f32) as usize).min(self.height - 1);
        let sin = (1.0 - l.y * l.y).max(0.0).sqrt();
        (i, j, sin)
    }

    /// Radiance arriving from direction `d` (unit, pointing away from the receiver).
    pub fn radiance(&self, d: Vec3) -> Vec3 {
        let (i, j, _) = self.texel_of(d);
        self.texels[j * self.width + i]
    }

    /// The solid-angle density with which [`Environment::sample`] returns `d`.
    pub fn pdf(&self, d: Vec3) -> f32 {
        self.lookup(d).1
    }

    /// [`Environment::radiance`] and [`Environment::pdf`] of `d` from one
    /// texel lookup (the renderer needs both for every BRDF draw).
    pub fn lookup(&self, d: Vec3) -> (Vec3, f32) {
        let (i, j, sin) = self.texel_of(d);
        let k = j * self.width + i;
        let pdf = if sin < 1e-6 || self.is_dark() {
            0.0
        } else {
            self.prob[k] * (self.width * self.height) as f32 / (2.0 * PI * PI * sin)
        };
        (self.texels[k], pdf)
    }

    /// Draws a direction from three uniform numbers in `[0, 1)`; `None` when
    /// the map is dark or the sample lands on a pole.
    pub fn sample(&self, u: [f32; 3]) -> Option<EnvSample> {
        if self.is_dark() {
            return None;
        }
        let w = self.width;
        let n = self.alias.len();
        // `u[0]` picks the table slot; `u[1]` keeps it or takes its alias
        // and, rescaled, places the draw across the texel; `u[2]` down it.
        let slot = ((u[0] * n as f32) as usize).min(n - 1);
        let f = u[1].clamp(0.0, 1.0);
        let (keep, alias) = self.alias[slot];
        let (texel, du) = if f < keep {
            (slot, f / keep)
        } else {
            (
                alias as usize,
                (f - keep) / (1.0 - keep).max(f32::MIN_POSITIVE),
            )
        };
        let (i, j) = (texel % w, texel / w);
        let map_v = (j as f32 + u[2].clamp(0.0, 0.999_999)) / self.height as f32;
        let map_u = (i as f32 + du.clamp(0.0, 0.999_999)) / w as f32;
        let local = direction_of(map_u, map_v);
        let sin = (1.0 - local.y * local.y).max(0.0).sqrt();
        let p = self.prob[j * w + i];
        if sin < 1e-6 || p <= 0.0 {
            return None;
        }
        Some(EnvSample {
            direction: self.to_world(local),
            radiance: self.texels[j * w + i],
            pdf: p * (w * self.height) as f32 / (2.0 * PI * PI * sin),
        })
    }
}

/// Walker's alias table (Vose's construction) for the distribution
/// `weights / total`: per slot, the probability of keeping it and the slot
/// that takes the rest.
fn alias_table(weights: &[f64], total: f64) -> Vec<(f32, u32)> {
    let n = weights.len();
    let mut scaled: Vec<f64> = weights.iter().map(|&x| x * n as f64 / total).collect();
    let mut keep = vec![1.0f32; n];
    let mut alias: Vec<u32> = (0..n as u32).collect();
    let (mut small, mut large): (Vec<usize>, Vec<usize>) = (0..n).partition(|&k| scaled[k] < 1.0);
    while let (Some(&s), Some(&l)) = (small.last(), large.last()) {
        small.pop();
        keep[s] = scaled[s] as f32;
        alias[s] = l as u32;
        scaled[l] -= 1.0 - scaled[s];
        if scaled[l] < 1.0 {
            large.pop();
            small.push(l);
        }
    }
    // What is left holds (up to rounding) exactly one slot's worth each.
    for k in small.into_iter().chain(large) {
        keep[k] = 1.0;
    }
    keep.into_iter().zip(alias).collect()
}

/// The local direction at map coordinates `(u, v)` in `[0, 1]^2`.
pub fn direction_of(u: f32, v: f32) -> Vec3 {
    let theta = PI * v;
    let phi = 2.0 * PI * (u - 0.5);
    let s = theta.sin();
    Vec3::new(s * phi.sin(), theta.cos(), -s * phi.cos())
}

/// The map coordinates of a local unit direction.
pub fn uv_of(d: Vec3) -> (f32, f32) {
    let theta = d.y.clamp(-1.0, 1.0).acos();
    let phi = d.x.atan2(-d.z);
    (
        (phi / (2.0 * PI) + 0.5).rem_euclid(1.0),
        (theta / PI).clamp(0.0, 1.0),
    )
}

/// Rec. 709 luminance of linear RGB.
pub fn luminance(c: Vec3) -> f32 {
    0.2126 * c.x + 0.7152 * c.y + 0.0722 * c.z
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    /// A sky with a bright sun: a hard case for sampling.
    fn test_env() -> Environment {
        let sun = Vec3::new(0.5, 0.6, 0.3).normalize();
        Environment::from_fn("test", 64, 32, |d| {
            let sky = Vec3::new(0.3, 0.5, 0.9) * (0.2 + d.y.max(0.0));
            let s = if d.dot(sun) > 0.995 { 40.0 } else { 0.0 };
            sky + Vec3::splat(s)
        })
        .rotated(30.0)
    }

    #[test]
    fn directions_and_map_coordinates_invert() {
        for (u, v) in [(0.1, 0.2), (0.5, 0.5), (0.9, 0.7), (0.26, 0.01)] {
            let (u2, v2) = uv_of(direction_of(u, v));
            assert!((u - u2).abs() < 1e-5 && (v - v2).abs() < 1e-5, "{u} {v}");
        }
        assert!((direction_of(0.5, 0.5) - Vec3::NEG_Z).length() < 1e-6);
        assert!((direction_of(0.75, 0.5) - Vec3::X).length() < 1e-6);
        assert!((direction_of(0.3, 0.0) - Vec3::Y).length() < 1e-6);
    }

    #[test]
    fn pdf_integrates_to_one_and_matches_the_samples() {
        let env = test_env();
        // Integral of the pdf over the sphere, by a fine midpoint rule.
        let (nu, nv) = (512, 256);
        let mut integral = 0.0f64;
        for j in 0..nv {
            for i in 0..nu {
                let (u, v) = ((i as f32 + 0.5) / nu as f32, (j as f32 + 0.5) / nv as f32);
                let d_omega = (PI * v).sin() * (PI / nv as f32) * (2.0 * PI / nu as f32);
                integral += f64::from(env.pdf(env.to_world(direction_of(u, v))) * d_omega);
            }
        }
        assert!((integral - 1.0).abs() < 0.01, "{integral}");
        // Monte Carlo estimates of the integral of L over the sphere by the
        // importance sampler agree with the quadrature of the map.
        let mut exact = Vec3::ZERO;
        for j in 0..env.height {
            let (_, d_omega) = env.row_geometry(j);
            for i in 0..env.width {
                exact += env.texels[j * env.width + i] * d_omega;
            }
        }
        let mut rng = Rng::new(5);
        let n = 20_000;
        let mut estimate = Vec3::ZERO;
        for _ in 0..n {
            let s = env
                .sample([rng.next_f32(), rng.next_f32(), rng.next_f32()])
                .unwrap();
            assert!(
                (env.pdf(s.direction) - s.pdf).abs() <= 1e-3 * s.pdf,
                "pdf mismatch"
            );
            assert_eq!(env.radiance(s.direction), s.radiance);
            estimate += s.radiance / s.pdf;
        }
        estimate /= n as f32;
        assert!(
            (estimate - exact).abs().max_element() < 0.02 * exact.max_element(),
            "{estimate} vs {exact}"
        );
    }

    #[test]
    fn the_alias_table_draws_each_slot_with_its_probability() {
        let weights = [1.0, 0.0, 2.0, 3.0, 0.25, 4.0, 0.0, 9.75];
        let total: f64 = weights.iter().sum();
        let table = alias_table(&weights, total);
        // Exact: each slot's own share plus what other slots hand it.
        let n = weights.len();
        let mut exact = vec![0.0f64; n];
        for (k, &(keep, alias)) in table.iter().enumerate() {
            exact[k] += f64::from(keep) / n as f64;
            exact[alias as usize] += f64::from(1.0 - keep) / n as f64;
        }
        for (k, w) in weights.iter().enumerate() {
            assert!(
                (exact[k] - w / total).abs() < 1e-6,
                "slot {k}: {} vs {}",
                exact[k],
                w / total
            );
        }
    }

    #[test]
    fn hdr_files_load_and_bad_shapes_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("env.hdr");
        let img =
            image::Rgb32FImage::from_fn(16, 8, |x, y| image::Rgb([x as f32, y as f32 * 0.5, 2.0]));
        image::DynamicImage::ImageRgb32F(img).save(&path).unwrap();
        let env = Environment::load(&path).unwrap();
        assert_eq!((env.width(), env.height()), (16, 8));
        let t = env.radiance(env.to_world(direction_of(3.5 / 16.0, 5.5 / 8.0)));
        assert!(
            (t - Vec3::new(3.0, 2.5, 2.0)).abs().max_element() < 0.1,
            "{t}"
        );
        let square = dir.path().join("square.hdr");
        let img = image::Rgb32FImage::from_fn(8, 8, |_, _| image::Rgb([1.0, 1.0, 1.0]));
        image::DynamicImage::ImageRgb32F(img).save(&square).unwrap();
        let err = Environment::load(&square).unwrap_err().to_string();
        assert!(err.contains("8x8") && err.contains("square.hdr"), "{err}");
        let err = Environment::load(&dir.path().join("none.hdr"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("none.hdr"), "{err}");
    }

    #[test]
    fn upward_irradiance_of_a_uniform_sky_is_pi() {
        let env = Environment::from_fn("white", 64, 32, |_| Vec3::ONE);
        assert!(
            (env.upward_irradiance() - PI).abs() < 0.01,
            "{}",
            env.upward_irradiance()
        );
    }
}
