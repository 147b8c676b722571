//! Per-iteration shading of a [`PreparedView`] and its adjoint: the part of
//! the differentiable renderer that runs every Adam step.
//!
//! Each pixel looks up its part's [`Texture`] (trilinear, at its UV times the
//! part's UV scale, mip level from its UV footprint), and shades with the
//! BRDF of [`crate::render::exemplar`]: linear albedo `a = basecolor^2.2`,
//! GGX `D` with `alpha = roughness^2`, Smith-Schlick `G` with `k = alpha / 2`,
//! Schlick Fresnel with `F0 = 0.04 (1 - m) + a m`, and
//! `f = (1 - m) a / pi + D F G / (4 (n.l) (n.v))`, the normal being the
//! normal map's vector in the pixel's tangent frame. The rendered radiance is
//!
//! ```text
//! L_c = sum over lights l of I_lc ( sum over samples s of l: f_c(l_s) (n.l_s) w_s
//!                                  + E_l / pi ((1 - m) a_c + F0_c A + B) )
//! ```
//!
//! with `w_s` the sample's solid-angle measure and `E_l` the bounce
//! irradiance of [`super::prepare`]. The bounce arrives from the whole
//! hemisphere after a diffuse reflection, so it is shaded as uniform incident
//! radiance `E_l / pi`: the diffuse lobe integrates to `(1 - m) a` and the
//! specular lobe to `F0 A + B`, the split-sum directional albedo of GGX in
//! Karis's analytic fit ("Physically based shading on mobile", 2014). The
//! render is linear in each light's RGB intensity `I_l`.
//!
//! Each light sample stands for a cell of its light, of solid angle `w_s`,
//! and its specular term is the lobe's integral over that cell: `D` is
//! aimed at the cell's centre (its half vector is the centre's, see
//! [`super::prepare`]) and evaluated with `alpha^2 + w_s / (4 pi)`, the
//! lobe convolved with the cell (the half vector moves half the cell's
//! angle). Without it, a lobe narrower than a cell (roughness under about
//! 0.2 for the room's lights at 2 x 2 samples) is a spike that each pixel's
//! jittered samples hit or miss, and a glossy part renders as sparkle noise
//! that a fit chases pixel by pixel; with it, the cells' blobs tile the
//! light's mirror image, the same in neighbouring pixels, as a glossy
//! surface shows it. Lobes much wider than a cell are unchanged.
//!
//! The forward pass can record, per pixel, the Jacobian of the three
//! radiance channels w.r.t. the eight texel values it read (base colour,
//! normal, roughness, metalness) and the per-light terms; the adjoint is
//! then a contraction per pixel, a splat into the texel gradients (the
//! transpose of the trilinear lookup), and a sum for the light intensities.
//! The geometric terms go through forward-mode duals in the four inputs they
//! depend on (the normal's three components and the roughness), which keeps
//! each formula written once.

use std::ops::{Add, AddAssign, Div, Mul, Sub};

use rayon::prelude::*;

use super::prepare::{MAX_LIGHTS, PixelGeometry, PreparedView};
use super::texture::{CHANNELS, Texture};

/// Display gamma and the dielectric Fresnel reflectance of the exemplar.
const GAMMA: f32 = 2.2;
const F0_DIELECTRIC: f32 = 0.04;
/// Floor on cosines and GGX alpha, as in the exemplar.
const EPS: f32 = 1e-4;
/// Added to GGX `alpha^2` per steradian of a light sample's patch: a patch of
/// solid angle `w` spans an angle of about `sqrt(w / pi)` around the
/// sample, which moves the half vector half as far, so its lobe is widened
/// by `w / (4 pi)` in `alpha^2`.
const LOBE_WIDENING: f32 = 1.0 / (4.0 * PI);
const PI: f32 = std::f32::consts::PI;

/// Pixel bands of the adjoint, each with its own gradient buffers, summed
/// in band order: enough to keep a few cores busy, few enough that zeroing
/// the buffers stays cheap.
const ADJOINT_BANDS: usize = 8;

/// A part's material as the renderer sees it.
#[derive(Debug, Clone, Copy)]
pub struct PartMaterial<'a> {
    pub texture: &'a Texture,
    /// Tiles of the material per unit of UV.
    pub uv_scale: f32,
}

/// A value and its partials w.r.t. the tangent normal (3) and the roughness.
#[derive(Debug, Clone, Copy, Default)]
struct D4 {
    v: f32,
    d: [f32; 4],
}

impl D4 {
    fn c(v: f32) -> Self {
        D4 { v, d: [0.0; 4] }
    }

    fn scale(self, k: f32) -> Self {
        D4 {
            v: self.v * k,
            d: self.d.map(|x| x * k),
        }
    }

    fn sqrt(self) -> Self {
        let s = self.v.max(0.0).sqrt();
        let k = if s > 0.0 { 0.5 / s } else { 0.0 };
        D4 {
            v: s,
            d: self.d.map(|x| x * k),
        }
    }

    /// `max(self, lo)`, the derivative kept where `self` is larger.
    fn at_least(self, lo: f32) -> Self {
        if self.v > lo { self } else { D4::c(lo) }
    }

    fn min(self, o: D4) -> Self {
        if self.v <= o.v { self } else { o }
    }
}

impl Add for D4 {
    type Output = D4;
    fn add(self, o: D4) -> D4 {
        D4 {
            v: self.v + o.v,
            d: std::array::from_fn(|k| self.d[k] + o.d[k]),
        }
    }
}

impl AddAssign for D4 {
    fn add_assign(&mut self, o: D4) {
        *self = *self + o;
    }
}

impl Add<f32> for D4 {
    type Output = D4;
    fn add(self, o: f32) -> D4 {
        D4 {
            v: self.v + o,
            d: self.d,
        }
    }
}

impl Sub for D4 {
    type Output = D4;
    fn sub(self, o: D4) -> D4 {
        D4 {
            v: self.v - o.v,
            d: std::array::from_fn(|k| self.d[k] - o.d[k]),
        }
    }
}

#[allow(clippy::suspicious_arithmetic_impl)] // the product rule adds
impl Mul for D4 {
    type Output = D4;
    fn mul(self, o: D4) -> D4 {
        D4 {
            v: self.v * o.v,
            d: std::array::from_fn(|k| self.d[k] * o.v + self.v * o.d[k]),
        }
    }
}

impl Mul<f32> for D4 {
    type Output = D4;
    fn mul(self, k: f32) -> D4 {
        self.scale(k)
    }
}

impl Div for D4 {
    type Output = D4;
    fn div(self, o: D4) -> D4 {
        let inv = 1.0 / o.v;
        D4 {
            v: self.v * inv,
            d: std::array::from_fn(|k| (self.d[k] - self.v * inv * o.d[k]) * inv),
        }
    }
}

/// Karis's fit of the GGX split-sum terms `(A, B)` at perceptual roughness
/// `r` and `n.v`.
fn env_brdf(r: D4, nv: D4) -> (D4, D4) {
    let c0 = [-1.0, -0.0275, -0.572, 0.022];
    let c1 = [1.0, 0.0425, 1.04, -0.04];
    let rr: [D4; 4] = std::array::from_fn(|i| r * c0[i] + c1[i]);
    let e = (nv * (-9.28 * std::f32::consts::LN_2)).v.exp();
    let ed = nv.d.map(|x| x * (-9.28 * std::f32::consts::LN_2) * e);
    let a004 = (rr[0] * rr[0]).min(D4 { v: e, d: ed }) * rr[0] + rr[1];
    (a004 * -1.04 + rr[2], a004 * 1.04 + rr[3])
}

/// One shaded pixel: linear radiance, and when asked, its Jacobian.
#[derive(Debug, Clone, Copy)]
struct PixelOut {
    radiance: [f32; 3],
    /// Per channel: d/d(normal x, y, z), d/d roughness, d/d own base colour
    /// channel, d/d metallic.
    jac: [[f32; 6]; 3],
}

/// Linear radiance of record `i` (and its Jacobian and per-light terms when
/// `terms` is given: `terms[l * 3 + c]` is channel `c` at unit intensity of light `l`).
fn shade_pixel(
    view: &PreparedView,
    i: usize,
    p: &PixelGeometry,
    x: &[f32; CHANNELS],
    intensity: &[[f32; 3]],
    terms: Option<&mut [f32]>,
) -> PixelOut {
    let lights = view.lights;
    // The normal from the tangent-space map vector.
    let (t, b, nn) = (p.tangent, p.bitangent, p.normal);
    let w: [D4; 3] = std::array::from_fn(|k| D4 {
        v: t[k] * x[3] + b[k] * x[4] + nn[k] * x[5],
        d: [t[k], b[k], nn[k], 0.0],
    });
    let len = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    let n: [D4; 3] = if len.v > 1e-6 {
        w.map(|c| c / len)
    } else {
        [D4::c(nn.x), D4::c(nn.y), D4::c(nn.z)]
    };
    let dot = |a: glam::Vec3| n[0] * a.x + n[1] * a.y + n[2] * a.z;
    let nv = dot(p.view).at_least(EPS);
    let r = D4 {
        v: x[6],
        d: [0.0, 0.0, 0.0, 1.0],
    };
    let alpha = (r * r).at_least(EPS);
    let a2 = alpha * alpha;
    let k = alpha * 0.5;
    let one_k = D4::c(1.0) - k;
    let g1 = |c: D4| c / (c * one_k + k);
    let common = g1(nv) / (nv * 4.0);
    let mut sd = [D4::default(); MAX_LIGHTS];
    let mut sp = [D4::default(); MAX_LIGHTS];
    let mut sq = [D4::default(); MAX_LIGHTS];
    for s in view.samples_of(p) {
        let nl = dot(s.dir);
        if nl.v <= 0.0 {
            continue;
        }
        let nl = nl.at_least(EPS);
        let nh = dot(s.half).at_least(0.0);
        // The lobe widened by the sample's patch of the light (see the
        // module doc).
        let a2s = a2 + s.weight * LOBE_WIDENING;
        let den = nh * nh * (a2s + -1.0) + 1.0;
        let d = a2s / (den * den * PI);
        let spec = d * g1(nl) * common * s.weight;
        let l = s.light as usize;
        sd[l] += nl * s.weight;
        sp[l] += spec * (1.0 - s.fresnel);
        sq[l] += spec * s.fresnel;
    }
    let (ea, eb) = env_brdf(r, nv);
    let bounce = view.bounce_of(i);
    let m_raw = x[7];
    let m = m_raw.clamp(0.0, 1.0);
    let m_live = if (0.0..=1.0).contains(&m_raw) {
        1.0
    } else {
        0.0
    };
    let mut out = PixelOut {
        radiance: [0.0; 3],
        jac: [[0.0; 6]; 3],
    };
    let mut albedo = [0.0f32; 3];
    for c in 0..3 {
        let mut big_sd = D4::default();
        let mut big_sp = D4::default();
        let mut big_sq = D4::default();
        let mut e = 0.0;
        for l in 0..lights {
            let i_lc = intensity[l][c];
            big_sd += sd[l] * i_lc;
            big_sp += sp[l] * i_lc;
            big_sq += sq[l] * i_lc;
            e += bounce[l] * i_lc;
        }
        let bc_raw = x[c];
        let bc = bc_raw.clamp(0.0, 1.0);
        let a = bc.powf(GAMMA);
        albedo[c] = a;
        let da = if bc_raw > 0.0 && bc_raw < 1.0 {
            GAMMA * a / bc
        } else {
            0.0
        };
        let f0 = F0_DIELECTRIC * (1.0 - m) + a * m;
        let diffuse = (1.0 - m) * a / PI;
        let rad =
            big_sd * diffuse + big_sp * f0 + big_sq + (ea * f0 + eb + (1.0 - m) * a) * (e / PI);
        out.radiance[c] = rad.v;
        let j = &mut out.jac[c];
        j[..4].copy_from_slice(&rad.d);
        let d_a = (1.0 - m) / PI * big_sd.v + m * big_sp.v + e / PI * ((1.0 - m) + m * ea.v);
        j[4] = d_a * da;
        let d_m = -a / PI * big_sd.v
            + (a - F0_DIELECTRIC) * big_sp.v
            + e / PI * (-a + (a - F0_DIELECTRIC) * ea.v);
        j[5] = d_m * m_live;
    }
    if let Some(terms) = terms {
        for l in 0..lights {
            for c in 0..3 {
                let a = albedo[c];
                let f0 = F0_DIELECTRIC * (1.0 - m) + a * m;
                terms[l * 3 + c] = (1.0 - m) * a / PI * sd[l].v
                    + f0 * sp[l].v
                    + sq[l].v
                    + bounce[l] / PI * ((1.0 - m) * a + f0 * ea.v + eb.v);
            }
        }
    }
    out
}

/// The texel values record `p` reads, and where it reads them.
fn lookup(
    p: &PixelGeometry,
    material: &PartMaterial<'_>,
) -> (super::texture::Taps, [f32; CHANNELS]) {
    let k = material.uv_scale;
    let tex = material.texture;
    let taps = tex.taps(p.uv.x * k, p.uv.y * k, p.footprint * k * tex.size() as f32);
    (taps, tex.fetch(&taps))
}

/// The result of shading a view: what is needed for the image and the adjoint.
#[derive(Debug, Clone)]
pub struct Shaded {
    /// Indices into the view's pixel records of the pixels shaded.
    pub records: Vec<u32>,
    /// Linear radiance of each shaded record.
    pub radiance: Vec<[f32; 3]>,
    /// Per shaded record, when recorded: its Jacobian (see [`PixelOut`]).
    jac: Vec<[[f32; 6]; 3]>,
    /// Per shaded record, `lights * 3` per-light terms.
    terms: Vec<f32>,
    lights: usize,
}

/// Gradients of a loss w.r.t. the texel values of every part (per level, as
/// [`Texture::grads_to_maps`] takes them) and the light intensities.
#[derive(Debug, Clone)]
pub struct ShadeGrads {
    /// One buffer per part; empty for parts that got no gradient.
    pub textures: Vec<Vec<f32>>,
    /// d loss / d intensity, per light and channel.
    pub lights: Vec<[f64; 3]>,
}

impl ShadeGrads {
    /// Adds `other` into `self`.
    pub fn add(&mut self, other: ShadeGrads) {
        for (a, b) in self.textures.iter_mut().zip(other.textures) {
            if a.is_empty() {
                *a = b;
            } else if !b.is_empty() {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += *y);
            }
        }
        for (a, b) in self.lights.iter_mut().zip(other.lights) {
            for c in 0..3 {
                a[c] += b[c];
            }
        }
    }
}

/// Shades the records of `view` whose part is `active` (all when `None`),
/// with `materials[part]` and the lights' RGB `intensity`; records the
/// Jacobians when `jacobian` is set.
pub fn shade(
    view: &PreparedView,
    materials: &[PartMaterial<'_>],
    intensity: &[[f32; 3]],
    active: Option<&[bool]>,
    jacobian: bool,
) -> Shaded {
    let records: Vec<u32> = (0..view.pixels.len() as u32)
        .filter(|&i| {
            let part = view.pixels[i as usize].part as usize;
            part < materials.len() && active.is_none_or(|a| a.get(part).copied().unwrap_or(false))
        })
        .collect();
    let lights = view.lights;
    let stride = if jacobian { lights * 3 } else { 0 };
    let mut terms = vec![0.0f32; records.len() * stride];
    let outs: Vec<PixelOut> = if jacobian {
        records
            .par_iter()
            .zip(terms.par_chunks_mut(stride.max(1)))
            .map(|(&i, t)| {
                let p = &view.pixels[i as usize];
                let (_, x) = lookup(p, &materials[p.part as usize]);
                shade_pixel(view, i as usize, p, &x, intensity, Some(t))
            })
            .collect()
    } else {
        records
            .par_iter()
            .map(|&i| {
                let p = &view.pixels[i as usize];
                let (_, x) = lookup(p, &materials[p.part as usize]);
                shade_pixel(view, i as usize, p, &x, intensity, None)
            })
            .collect()
    };
    Shaded {
        radiance: outs.iter().map(|o| o.radiance).collect(),
        jac: if jacobian {
            outs.iter().map(|o| o.jac).collect()
        } else {
            Vec::new()
        },
        records,
        terms,
        lights,
    }
}

/// Display value of linear radiance, and its derivative.
#[inline]
pub fn display(l: f32) -> (f32, f32) {
    if l <= 0.0 {
        (0.0, 0.0)
    } else if l >= 1.0 {
        (1.0, 0.0)
    } else {
        let v = l.powf(1.0 / GAMMA);
        (v, v / (GAMMA * l))
    }
}

/// Linear radiance of a display value in `[0, 1)`: the inverse of
/// [`display`] below its clip.
#[inline]
pub fn linear(v: f32) -> f32 {
    v.max(0.0).powf(GAMMA)
}

impl Shaded {
    /// Writes the display values of the shaded pixels into `image`
    /// (`width * height * 3`, row-major RGB), leaving the others as they are.
    pub fn write_display(&self, view: &PreparedView, image: &mut [f32]) {
        for (&i, rad) in self.records.iter().zip(&self.radiance) {
            let px = view.pixels[i as usize].index as usize;
            for c in 0..3 {
                image[3 * px + c] = display(rad[c]).0;
            }
        }
    }

    /// The adjoint: from `d_image`, the gradient w.r.t. the display image
    /// (`width * height * 3`), the gradients w.r.t. every part's texels and
    /// every light intensity. Needs a [`shade`] with `jacobian` set.
    pub fn backward(
        &self,
        view: &PreparedView,
        materials: &[PartMaterial<'_>],
        d_image: &[f32],
    ) -> ShadeGrads {
        assert!(
            self.jac.len() == self.records.len(),
            "backward needs a shade with jacobians"
        );
        let parts = materials.len();
        let offsets: Vec<Vec<usize>> = materials
            .iter()
            .map(|m| m.texture.level_offsets())
            .collect();
        let lens: Vec<usize> = materials.iter().map(|m| m.texture.grad_len()).collect();
        let mut used = vec![false; parts];
        for &i in &self.records {
            used[view.pixels[i as usize].part as usize] = true;
        }
        let lights = self.lights;
        let n = self.records.len();
        // A fixed band count, not the thread count: the float sums then run
        // in the same order on every machine, so gradients are reproducible.
        let bands = ADJOINT_BANDS.clamp(1, n.max(1));
        let per = n.div_ceil(bands).max(1);
        let band_grads: Vec<(Vec<Vec<f32>>, Vec<f64>)> = (0..bands)
            .into_par_iter()
            .map(|band| {
                let mut tex: Vec<Vec<f32>> = (0..parts)
                    .map(|p| {
                        if used[p] {
                            vec![0.0; lens[p]]
                        } else {
                            Vec::new()
                        }
                    })
                    .collect();
                let mut dl = vec![0.0f64; lights * 3];
                for r in band * per..((band + 1) * per).min(n) {
                    let p = &view.pixels[self.records[r] as usize];
                    let px = p.index as usize;
                    let rad = self.radiance[r];
                    let g: [f32; 3] =
                        std::array::from_fn(|c| d_image[3 * px + c] * display(rad[c]).1);
                    if g == [0.0; 3] {
                        continue;
                    }
                    let j = &self.jac[r];
                    let mut gx = [0.0f32; CHANNELS];
                    for c in 0..3 {
                        gx[c] = g[c] * j[c][4];
                        for k in 0..3 {
                            gx[3 + k] += g[c] * j[c][k];
                        }
                        gx[6] += g[c] * j[c][3];
                        gx[7] += g[c] * j[c][5];
                    }
                    let part = p.part as usize;
                    let (taps, _) = lookup(p, &materials[part]);
                    Texture::splat(&mut tex[part], &offsets[part], &taps, &gx);
                    let t = &self.terms[r * lights * 3..(r + 1) * lights * 3];
                    for (k, v) in dl.iter_mut().enumerate() {
                        *v += f64::from(g[k % 3] * t[k]);
                    }
                }
                (tex, dl)
            })
            .collect();
        let mut out = ShadeGrads {
            textures: vec![Vec::new(); parts],
            lights: vec![[0.0; 3]; lights],
        };
        for (tex, dl) in band_grads {
            out.add(ShadeGrads {
                textures: tex,
                lights: (0..lights)
                    .map(|l| [dl[3 * l], dl[3 * l + 1], dl[3 * l + 2]])
                    .collect(),
            });
        }
        out
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::cube;
    use crate::geometry::{Camera, Mesh, Part, UvSource};
    use crate::material::graph::{MapGrads, Maps};
    use crate::render::prepare::{RenderOptions, SceneGeometry};
    use crate::render::scene::{RoomOptions, Scene};
    use crate::render::texture::flat_maps;
    use crate::util::Rng;
    use glam::Vec3;

    /// A cube whose faces belong to three parts (opposite faces share one).
    pub fn three_part_cube() -> Mesh {
        let mut mesh = cube(0.4);
        mesh.triangle_parts = (0..12).map(|t| (t / 4) as u32).collect();
        mesh.parts = ["a", "b", "c"]
            .iter()
            .map(|n| Part {
                name: n.to_string(),
                uv: UvSource::Source,
            })
            .collect();
        mesh
    }

    pub struct Fixture {
        pub geometry: SceneGeometry,
        pub view: PreparedView,
    }

    pub fn fixture(size: u32) -> Fixture {
        let mesh = three_part_cube();
        let scene = Scene::adaptive(&mesh.bounds().unwrap(), &RoomOptions::default());
        let options = RenderOptions::default();
        let geometry = SceneGeometry::new(&mesh, &scene, &options).unwrap();
        let camera = Camera::look_at(Vec3::new(1.2, 0.9, 1.5), Vec3::ZERO, 40.0, size, size);
        let view = PreparedView::new(&geometry, &mesh, &camera, &options);
        Fixture { geometry, view }
    }

    pub fn random_maps(n: usize, rng: &mut Rng) -> Maps {
        let mut maps = flat_maps(n, [0.5; 3], 0.5, 0.0);
        for v in maps.basecolor.data.iter_mut() {
            *v = rng.range_f32(0.1, 0.9);
        }
        for v in maps.roughness.data.iter_mut() {
            *v = rng.range_f32(0.3, 0.9);
        }
        for v in maps.metallic.data.iter_mut() {
            *v = rng.range_f32(0.0, 1.0);
        }
        for px in maps.normal.data.chunks_mut(3) {
            let (x, y) = (rng.range_f32(-0.3, 0.3), rng.range_f32(-0.3, 0.3));
            let l = (x * x + y * y + 1.0).sqrt();
            px.copy_from_slice(&[x / l, y / l, 1.0 / l]);
        }
        maps
    }

    /// A fixed random linear functional of the display image.
    fn weights(view: &PreparedView, seed: u64) -> Vec<f32> {
        let mut rng = Rng::new(seed);
        (0..view.width() * view.height() * 3)
            .map(|_| rng.range_f32(-1.0, 1.0))
            .collect()
    }

    /// A dimmer light than the default, so few pixels clip at 1.
    fn intensities(f: &Fixture) -> Vec<[f32; 3]> {
        f.geometry
            .scene
            .radiances()
            .iter()
            .map(|r| [r[0] * 0.3, r[1] * 0.25, r[2] * 0.2])
            .collect()
    }

    fn loss(f: &Fixture, maps: &[Maps], scales: &[f32], intensity: &[[f32; 3]], w: &[f32]) -> f64 {
        let textures: Vec<Texture> = maps.iter().map(Texture::from_maps).collect();
        let materials: Vec<PartMaterial<'_>> = textures
            .iter()
            .zip(scales)
            .map(|(t, &k)| PartMaterial {
                texture: t,
                uv_scale: k,
            })
            .collect();
        let shaded = shade(&f.view, &materials, intensity, None, false);
        let mut image = vec![0.0f32; w.len()];
        shaded.write_display(&f.view, &mut image);
        image.iter().zip(w).map(|(a, b)| f64::from(a * b)).sum()
    }

    fn grads(
        f: &Fixture,
        maps: &[Maps],
        scales: &[f32],
        intensity: &[[f32; 3]],
        w: &[f32],
    ) -> (Vec<MapGrads>, Vec<[f64; 3]>) {
        let textures: Vec<Texture> = maps.iter().map(Texture::from_maps).collect();
        let materials: Vec<PartMaterial<'_>> = textures
            .iter()
            .zip(scales)
            .map(|(t, &k)| PartMaterial {
                texture: t,
                uv_scale: k,
            })
            .collect();
        let shaded = shade(&f.view, &materials, intensity, None, true);
        let g = shaded.backward(&f.view, &materials, w);
        let maps = g
            .textures
            .into_iter()
            .zip(&textures)
            .map(|(buf, t)| {
                if buf.is_empty() {
                    MapGrads::zeros(t.size())
                } else {
                    t.grads_to_maps(buf)
                }
            })
            .collect();
        (maps, g.lights)
    }

    #[test]
    fn a_glossy_metal_is_smooth_under_few_light_samples() {
        // Polished metal (roughness 0.1: a GGX lobe far narrower than a
        // quarter of a room light) at 2 x 2 samples per light and at 12 x 12:
        // with the lobes aimed at their cells and widened to them, the image
        // is about as smooth from pixel to pixel as with many samples, and as
        // bright (with jittered, unwidened lobes the steps between
        // neighbours were several times larger).
        let mesh = three_part_cube();
        let scene = Scene::adaptive(&mesh.bounds().unwrap(), &RoomOptions::default());
        let side = 48;
        // From above, the top face mirrors the top light.
        let camera = Camera::look_at(Vec3::new(0.05, 2.0, 0.1), Vec3::ZERO, 30.0, side, side);
        let render = |light_samples| {
            let options = RenderOptions {
                light_samples,
                ..RenderOptions::default()
            };
            let geometry = SceneGeometry::new(&mesh, &scene, &options).unwrap();
            let view = PreparedView::new(&geometry, &mesh, &camera, &options);
            let texture = Texture::from_maps(&flat_maps(4, [0.9; 3], 0.1, 1.0));
            let material = PartMaterial {
                texture: &texture,
                uv_scale: 1.0,
            };
            let shaded = shade(&view, &[material; 3], &scene.radiances(), None, false);
            let image: std::collections::BTreeMap<u32, f32> = shaded
                .records
                .iter()
                .zip(&shaded.radiance)
                .map(|(&r, c)| (view.pixels[r as usize].index, c[0]))
                .collect();
            // The mean level, and the mean step between neighbours in a row.
            let level = image.values().sum::<f32>() / image.len() as f32;
            let steps: Vec<f32> = image
                .iter()
                .filter(|(i, _)| *i % side != side - 1)
                .filter_map(|(i, a)| image.get(&(i + 1)).map(|b| (a - b).abs()))
                .collect();
            (level, steps.iter().sum::<f32>() / steps.len() as f32)
        };
        let ((few_level, few_steps), (many_level, many_steps)) = (render(2), render(12));
        assert!(few_steps < 1.5 * many_steps, "{few_steps} {many_steps}");
        assert!(
            (few_level / many_level - 1.0).abs() < 0.2,
            "{few_level} {many_level}"
        );
    }

    #[test]
    fn texel_gradients_match_finite_differences() {
        let f = fixture(40);
        let mut rng = Rng::new(5);
        let maps: Vec<Maps> = (0..3).map(|_| random_maps(8, &mut rng)).collect();
        let scales = [1.0, 1.5, 0.7];
        let light = intensities(&f);
        let w = weights(&f.view, 6);
        let (g, _) = grads(&f, &maps, &scales, &light, &w);
        let h = 1e-2f32;
        let mut checked = 0;
        for part in 0..3 {
            // The texels with the largest gradients of each map, on every part.
            type Get = fn(&mut Maps) -> &mut Vec<f32>;
            type Read = fn(&MapGrads) -> &Vec<f32>;
            let fields: [(Get, Read); 4] = [
                (|m| &mut m.basecolor.data, |g| &g.basecolor.data),
                (|m| &mut m.normal.data, |g| &g.normal.data),
                (|m| &mut m.roughness.data, |g| &g.roughness.data),
                (|m| &mut m.metallic.data, |g| &g.metallic.data),
            ];
            for (get, grad) in fields {
                let an = grad(&g[part]);
                let best = (0..an.len())
                    .max_by(|&a, &b| an[a].abs().total_cmp(&an[b].abs()))
                    .unwrap();
                let mut plus = maps.clone();
                get(&mut plus[part])[best] += h;
                let mut minus = maps.clone();
                get(&mut minus[part])[best] -= h;
                let fd = (loss(&f, &plus, &scales, &light, &w)
                    - loss(&f, &minus, &scales, &light, &w))
                    / (2.0 * f64::from(h));
                let a = f64::from(an[best]);
                assert!(a.abs() > 1e-3, "part {part}: no gradient at all");
                assert!(
                    (fd - a).abs() <= 0.03 * a.abs().max(fd.abs()),
                    "part {part} texel {best}: fd {fd} vs adjoint {a}"
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 12);
    }

    #[test]
    fn light_gradients_match_finite_differences() {
        let f = fixture(40);
        let mut rng = Rng::new(7);
        let maps: Vec<Maps> = (0..3).map(|_| random_maps(8, &mut rng)).collect();
        let scales = [1.0, 2.0, 1.0];
        let light = intensities(&f);
        let w = weights(&f.view, 8);
        let (_, gl) = grads(&f, &maps, &scales, &light, &w);
        for l in 0..light.len() {
            for c in 0..3 {
                let h = 1e-3 * light[l][c];
                let mut plus = light.clone();
                plus[l][c] += h;
                let mut minus = light.clone();
                minus[l][c] -= h;
                let fd = (loss(&f, &maps, &scales, &plus, &w)
                    - loss(&f, &maps, &scales, &minus, &w))
                    / (2.0 * f64::from(h));
                let a = gl[l][c];
                assert!(
                    (fd - a).abs() <= 0.02 * a.abs().max(fd.abs()) + 1e-6,
                    "light {l} channel {c}: fd {fd} vs adjoint {a}"
                );
            }
        }
    }

    #[test]
    fn graph_param_gradients_match_finite_differences() {
        use crate::material::library::Library;
        let f = fixture(40);
        let lib = Library::embedded().unwrap();
        let graph = lib.get("red_bricks").unwrap().graph.clone();
        let mut rng = Rng::new(9);
        let others: Vec<Maps> = (0..2).map(|_| random_maps(8, &mut rng)).collect();
        let scales = [1.3, 1.0, 1.0];
        let light = intensities(&f);
        let w = weights(&f.view, 10);
        let size = 32;
        let render_loss = |g: &crate::material::graph::Graph| {
            let maps = vec![g.evaluate(size), others[0].clone(), others[1].clone()];
            loss(&f, &maps, &scales, &light, &w)
        };
        let (maps, tape) = graph.evaluate_with_tape(size);
        let all = vec![maps, others[0].clone(), others[1].clone()];
        let (g, _) = grads(&f, &all, &scales, &light, &w);
        let analytic = graph.backward(&tape, &g[0]);
        let p0 = graph.params();
        // The params with the largest gradients, plus a directional derivative
        // along a random direction over all of them.
        // Params at the ends of their range are clamped by `set_params`: skip them.
        let interior = |k: usize| (0.01..=0.99).contains(&p0[k]);
        let mut order: Vec<usize> = (0..p0.len()).filter(|&k| interior(k)).collect();
        order.sort_by(|&a, &b| analytic[b].abs().total_cmp(&analytic[a].abs()));
        let h = 1e-3f32;
        let at = |p: &[f32]| {
            let mut g = graph.clone();
            g.set_params(p).unwrap();
            render_loss(&g)
        };
        for &k in order.iter().take(3) {
            let mut plus = p0.clone();
            plus[k] += h;
            let mut minus = p0.clone();
            minus[k] -= h;
            let fd = (at(&plus) - at(&minus)) / (2.0 * f64::from(h));
            let a = f64::from(analytic[k]);
            assert!(
                (fd - a).abs() <= 0.05 * a.abs().max(fd.abs()),
                "param `{}`: fd {fd} vs adjoint {a}",
                graph.param_info()[k].name
            );
        }
        let dir: Vec<f32> = (0..p0.len())
            .map(|k| {
                if interior(k) {
                    rng.range_f32(-1.0, 1.0)
                } else {
                    0.0
                }
            })
            .collect();
        let step = |s: f32| -> Vec<f32> { p0.iter().zip(&dir).map(|(p, d)| p + s * d).collect() };
        let fd = (at(&step(h)) - at(&step(-h))) / (2.0 * f64::from(h));
        let a: f64 = analytic
            .iter()
            .zip(&dir)
            .map(|(g, d)| f64::from(g * d))
            .sum();
        assert!(
            (fd - a).abs() <= 0.05 * a.abs().max(fd.abs()),
            "fd {fd} vs adjoint {a}"
        );
    }
}
