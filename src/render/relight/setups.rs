//! The lighting and views of the relighting preview (the paper's section 4.4,
//! "Relighting Results"): environment lighting alone, then a point light to
//! the north-east and to the south-east over a dimmed environment, each seen
//! from three views.
//!
//! Compass: the object's front faces +Z and the front camera looks north
//! (-Z), so east is +X, to the right of the front view. The south-east light
//! thus lights the front from the right; the north-east one sits behind the
//! object on the right and shows its shadows and rim highlights.
//!
//! The built-in environments stand in for the paper's three Poly Haven
//! HDRIs: `sky` (daytime outdoor, a sun to the front-left), `indoor` (warm
//! ceiling light and a cool window) and `night` (moonlight and a sodium
//! street lamp). Every environment is normalised so that a white Lambertian
//! surface facing up shows a fixed radiance ([`Environment::upward_irradiance`]),
//! so user `.hdr` files of any exposure give comparable images.

use std::f32::consts::PI;
use std::path::Path;
use std::sync::Arc;

use glam::Vec3;

use super::environment::Environment;
use super::{Lighting, PointLight, RelightError};
use crate::geometry::Mesh;
use crate::geometry::camera::Camera;
use crate::geometry::views::DEFAULT_FOV_DEG;

/// Azimuths of the default views in degrees (0 = front, growing to the right).
pub const DEFAULT_VIEW_AZIMUTHS: [f32; 3] = [-40.0, 0.0, 40.0];

/// Elevation of the default views in degrees.
pub const DEFAULT_VIEW_ELEVATION: f32 = 20.0;

/// Fraction of the field of view the bounding sphere fills: a little room
/// around the object for its shadow.
pub const VIEW_FILL: f32 = 0.85;

/// Azimuth of the north-east point light (behind, right).
pub const NORTH_EAST_AZIMUTH: f32 = 135.0;

/// Azimuth of the south-east point light (front, right).
pub const SOUTH_EAST_AZIMUTH: f32 = 45.0;

/// Side of the built-in environment maps (width; height is half).
const BUILTIN_WIDTH: usize = 512;

/// Built-in environment names.
pub const BUILTIN_ENVIRONMENTS: [&str; 3] = ["sky", "indoor", "night"];

/// The unit direction at `azimuth` and `elevation` (degrees) in the
/// convention of [`crate::geometry::views`].
pub fn direction(azimuth_deg: f32, elevation_deg: f32) -> Vec3 {
    let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    Vec3::new(el.cos() * az.sin(), el.sin(), el.cos() * az.cos())
}

/// A camera on a sphere around `mesh`, looking at its centre.
pub fn orbit_camera(mesh: &Mesh, azimuth_deg: f32, elevation_deg: f32, resolution: u32) -> Camera {
    let (center, radius) = mesh.bounding_sphere();
    let radius = if radius > 0.0 { radius } else { 1.0 };
    let distance = radius / (DEFAULT_FOV_DEG.to_radians() * 0.5 * VIEW_FILL).sin();
    Camera::look_at(
        center + direction(azimuth_deg, elevation_deg) * distance,
        center,
        DEFAULT_FOV_DEG,
        resolution,
        resolution,
    )
}

/// The default three views.
pub fn default_views(mesh: &Mesh, resolution: u32) -> Vec<Camera> {
    DEFAULT_VIEW_AZIMUTHS
        .iter()
        .map(|&az| orbit_camera(mesh, az, DEFAULT_VIEW_ELEVATION, resolution))
        .collect()
}

/// A soft-edged disc of angular radius `radius` (radians) around `centre`.
fn disc(d: Vec3, centre: Vec3, radius: f32) -> f32 {
    let angle = d.dot(centre).clamp(-1.0, 1.0).acos();
    (1.0 - (angle - radius) / (0.25 * radius)).clamp(0.0, 1.0)
}

/// `below` under the horizon, `above` over it, blended over a few degrees.
fn horizon(d: Vec3, below: Vec3, above: Vec3) -> Vec3 {
    below.lerp(above, ((d.y + 0.03) / 0.06).clamp(0.0, 1.0))
}

fn sky(d: Vec3) -> Vec3 {
    let sun = direction(-50.0, 40.0);
    let t = d.y.max(0.0).powf(0.6);
    let blue = Vec3::new(0.85, 0.9, 1.0).lerp(Vec3::new(0.22, 0.42, 0.85), t);
    let angle = d.dot(sun).clamp(-1.0, 1.0).acos();
    let glow = Vec3::new(1.0, 0.95, 0.85) * (2.0 * (-angle / 0.15).exp());
    let above = blue + glow + Vec3::new(1.0, 0.93, 0.82) * (1000.0 * disc(d, sun, 0.045));
    horizon(d, Vec3::new(0.32, 0.29, 0.25) * 0.6, above)
}

fn indoor(d: Vec3) -> Vec3 {
    let walls = Vec3::new(0.6, 0.5, 0.4) * (0.5 * (0.6 + 0.4 * d.y.max(0.0)));
    let ceiling = Vec3::new(1.0, 0.82, 0.6) * (8.0 * disc(d, Vec3::Y, 0.4));
    // A window on the east wall.
    let (az, el) = (d.x.atan2(d.z).to_degrees(), d.y.asin().to_degrees());
    let window = if (60.0..110.0).contains(&az) && (5.0..40.0).contains(&el) {
        Vec3::new(0.85, 0.92, 1.0) * 4.0
    } else {
        Vec3::ZERO
    };
    horizon(
        d,
        Vec3::new(0.4, 0.3, 0.22) * 0.35,
        walls + ceiling + window,
    )
}

fn night(d: Vec3) -> Vec3 {
    let glow = 1.0 - d.y.max(0.0);
    let dark = Vec3::new(0.01, 0.015, 0.035) + Vec3::new(0.02, 0.025, 0.05) * glow;
    let moon = Vec3::new(0.8, 0.85, 1.0) * (150.0 * disc(d, direction(120.0, 35.0), 0.035));
    let lamp = Vec3::new(1.0, 0.55, 0.2) * (60.0 * disc(d, direction(-100.0, 8.0), 0.07));
    horizon(d, Vec3::new(0.01, 0.01, 0.012), dark + moon + lamp)
}

/// The brightness a built-in environment is normalised to: the radiance of a
/// white Lambertian surface facing up.
fn builtin_key(name: &str) -> f32 {
    match name {
        "night" => 0.45,
        "indoor" => 0.9,
        _ => 1.0,
    }
}

/// A built-in environment (see the module docs), normalised.
pub fn builtin_environment(name: &str) -> Option<Environment> {
    let f: fn(Vec3) -> Vec3 = match name {
        "sky" => sky,
        "indoor" => indoor,
        "night" => night,
        _ => return None,
    };
    let env = Environment::from_fn(name, BUILTIN_WIDTH, BUILTIN_WIDTH / 2, f);
    Some(normalise(env, builtin_key(name)))
}

/// `env` scaled so that a white Lambertian surface facing up shows radiance
/// `key` (left as it is when it has no light from above).
pub fn normalise(env: Environment, key: f32) -> Environment {
    let e = env.upward_irradiance();
    if e > 0.0 {
        env.scaled(PI * key / e)
    } else {
        env
    }
}

/// The environment named by `spec`: a built-in name, or a path to an
/// equirectangular `.hdr` (normalised like the built-ins).
pub fn environment(spec: &str, path: Option<&Path>) -> Result<Environment, RelightError> {
    if let Some(env) = builtin_environment(spec) {
        return Ok(env);
    }
    let Some(path) = path else {
        return Err(RelightError::UnknownEnvironment(spec.to_string()));
    };
    Ok(normalise(Environment::load(path)?, 0.9))
}

/// How the point-light setups are built.
#[derive(Debug, Clone, PartialEq)]
pub struct PointLightOptions {
    /// Elevation of the lights in degrees.
    pub elevation_deg: f32,
    /// Distance from the object's centre in bounding-sphere radii.
    pub distance: f32,
    /// Radiance of a white Lambertian surface facing the light at the centre.
    pub key: f32,
    /// Scale of the environment kept as ambient light.
    pub ambient: f32,
}

impl Default for PointLightOptions {
    fn default() -> Self {
        Self {
            elevation_deg: 35.0,
            distance: 3.0,
            key: 1.0,
            ambient: 0.3,
        }
    }
}

/// One lighting of the preview.
#[derive(Debug, Clone)]
pub struct Setup {
    /// `env_<name>`, `point_ne` or `point_se`.
    pub name: String,
    pub lighting: Lighting,
}

/// A point light at `azimuth` around `mesh` (see [`PointLightOptions`]).
pub fn point_light(mesh: &Mesh, azimuth_deg: f32, options: &PointLightOptions) -> PointLight {
    let (center, radius) = mesh.bounding_sphere();
    let d = options.distance * if radius > 0.0 { radius } else { 1.0 };
    PointLight {
        position: center + direction(azimuth_deg, options.elevation_deg) * d,
        intensity: Vec3::new(1.0, 0.95, 0.88) * (PI * options.key * d * d),
    }
}

/// The preview's lightings: each environment alone, then the north-east
/// and the south-east point light over the first environment at
/// `options.ambient`.
pub fn standard_setups(
    mesh: &Mesh,
    environments: &[Arc<Environment>],
    options: &PointLightOptions,
) -> Vec<Setup> {
    let mut out: Vec<Setup> = environments
        .iter()
        .map(|env| Setup {
            name: format!("env_{}", file_safe(&env.name)),
            lighting: Lighting {
                environment: Some(env.clone()),
                environment_scale: 1.0,
                points: Vec::new(),
            },
        })
        .collect();
    for (name, azimuth) in [
        ("point_ne", NORTH_EAST_AZIMUTH),
        ("point_se", SOUTH_EAST_AZIMUTH),
    ] {
        out.push(Setup {
            name: name.to_string(),
            lighting: Lighting {
                environment: environments.first().cloned(),
                environment_scale: options.ambient,
                points: vec![point_light(mesh, azimuth, options)],
            },
        });
    }
    out
}

/// `name` with anything but ASCII letters, digits, `-` and `_` replaced by `_`.
fn file_safe(name: &str) -> String {
    let stem = name.rsplit_once('.').map_or(name, |(s, _)| s);
    stem.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_are_normalised_and_lights_sit_where_the_compass_says() {
        for name in BUILTIN_ENVIRONMENTS {
            let env = builtin_environment(name).unwrap();
            let e = env.upward_irradiance();
            assert!((e / PI - builtin_key(name)).abs() < 1e-3, "{name}: {e}");
        }
        assert!(builtin_environment("dusk").is_none());
        let mesh = crate::geometry::mesh::test_meshes::cube(0.5);
        let ne = point_light(&mesh, NORTH_EAST_AZIMUTH, &PointLightOptions::default());
        let se = point_light(&mesh, SOUTH_EAST_AZIMUTH, &PointLightOptions::default());
        // East is +X, north is -Z (the front camera sits at +Z).
        assert!(ne.position.x > 0.0 && ne.position.z < 0.0 && ne.position.y > 0.0);
        assert!(se.position.x > 0.0 && se.position.z > 0.0);
        let front = orbit_camera(&mesh, 0.0, 0.0, 8);
        assert!(front.eye.z > 0.0 && front.eye.x.abs() < 1e-6);
        // The sky's sun is in front of the object, to the left.
        let sky = builtin_environment("sky").unwrap();
        let sun = direction(-50.0, 40.0);
        assert!(sky.radiance(sun).x > 100.0 * sky.radiance(-sun).x);
        assert!(sun.x < 0.0 && sun.z > 0.0);
        assert_eq!(file_safe("my env.hdr"), "my_env");
    }
}
