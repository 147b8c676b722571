//! The optimisation scene (section 3.5): an adaptive room around the object
//! and the area lights whose RGB intensities the fit optimises.
//!
//! Meshes arrive normalised into the unit box, Y up, front facing +Z. From the
//! object's bounding box (size `s`, its largest extent) [`Scene::adaptive`]
//! builds:
//! - a floor at the bottom of the box, and four walls, each
//!   [`RoomOptions::wall_gap`] `* s` away from the box, rising from the floor
//!   to [`RoomOptions::wall_height`] `* s` above the top of the box; floor and
//!   walls are grey Lambertian ([`RoomOptions::albedo`]); there is no ceiling
//!   (the paper names a floor and four walls);
//! - one square area light on each wall, centred on it horizontally, at the
//!   height of the top of the box, facing the object, and one above the object
//!   ([`RoomOptions::light_height`] `* s` over the top of the box), facing down;
//!   each of side [`RoomOptions::light_size`] `* s`. The initial radiance of
//!   each is set so that it alone gives an irradiance of
//!   [`RoomOptions::top_irradiance`] (top) or [`RoomOptions::wall_irradiance`]
//!   (walls) at the centre of the box, facing it.
//!
//! The walls are invisible to the camera: the cameras of `views.select` stand
//! outside such a room (about three bounding radii from the centre), so the
//! walls are cut away for primary rays, as in a modelling viewport, while they
//! still reflect light onto the object (the second bounce) and cast shadows.
//!
//! Light names say where they are, seen from the front of the object (+Z):
//! `top`, `front` (+Z wall), `back` (-Z), `left` (-X), `right` (+X).

use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::geometry::Bounds;

/// An emitting rectangle `centre + a edge_u + b edge_v`, `a, b` in
/// `[-1/2, 1/2]`, emitting uniformly on the side of `edge_u x edge_v`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AreaLight {
    /// A stable name (`top`, `front`, ...), used in outputs.
    pub name: String,
    pub centre: Vec3,
    pub edge_u: Vec3,
    pub edge_v: Vec3,
    /// Emitted radiance per linear RGB channel.
    pub radiance: [f32; 3],
}

impl AreaLight {
    /// A square of side `size` at `position` facing `normal` (the shape the
    /// synthetic backend's room lights have).
    pub fn square(name: &str, position: Vec3, normal: Vec3, size: f32, radiance: [f32; 3]) -> Self {
        let n = normal.normalize_or_zero();
        let n = if n == Vec3::ZERO { Vec3::NEG_Y } else { n };
        let (t, b) = crate::geometry::render::orthonormal_basis(n);
        // `t x b = n` for this basis, so the light faces `normal`.
        AreaLight {
            name: name.to_string(),
            centre: position,
            edge_u: t * size,
            edge_v: b * size,
            radiance,
        }
    }

    /// The unit normal of the emitting side.
    pub fn normal(&self) -> Vec3 {
        self.edge_u.cross(self.edge_v).normalize_or_zero()
    }

    pub fn area(&self) -> f32 {
        self.edge_u.cross(self.edge_v).length()
    }

    /// The point at `(a, b)` in `[0, 1]^2`.
    pub fn point(&self, a: f32, b: f32) -> Vec3 {
        self.centre + self.edge_u * (a - 0.5) + self.edge_v * (b - 0.5)
    }
}

/// How [`Scene::adaptive`] sizes the room, in units of the object's size `s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RoomOptions {
    /// Gap between the object's bounding box and each wall.
    pub wall_gap: f32,
    /// How far the walls rise above the top of the box.
    pub wall_height: f32,
    /// Grey diffuse albedo of floor and walls.
    pub albedo: f32,
    /// Side of each square light.
    pub light_size: f32,
    /// Height of the top light above the top of the box.
    pub light_height: f32,
    /// Initial irradiance from the top light at the box centre.
    pub top_irradiance: f32,
    /// Initial irradiance from each wall light at the box centre.
    pub wall_irradiance: f32,
}

/// A room one object size away on every side, walls rising 1.5 sizes over
/// the object, mid-grey: close enough that the bounce matters (the paper's two
/// bounces), far enough that the lights are not grazing. The initial lights
/// give a white diffuse top face a display value of about 0.8.
impl Default for RoomOptions {
    fn default() -> Self {
        RoomOptions {
            wall_gap: 1.0,
            wall_height: 1.5,
            albedo: 0.5,
            light_size: 0.5,
            light_height: 1.0,
            top_irradiance: 2.0,
            wall_irradiance: 1.0,
        }
    }
}

/// The floor and the four walls.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Room {
    /// Corner of the room at floor level with the smallest x and z.
    pub min: Vec3,
    /// Opposite corner at the top of the walls.
    pub max: Vec3,
    /// Grey diffuse albedo.
    pub albedo: f32,
}

/// One of the room's surfaces, in [`Room::surfaces`] order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoomSurface {
    /// A corner.
    pub origin: Vec3,
    /// The two edges from `origin`; points are `origin + a e0 + b e1`.
    pub e0: Vec3,
    pub e1: Vec3,
    /// Unit normal pointing into the room.
    pub normal: Vec3,
}

impl RoomSurface {
    /// `(a, b)` of a point on the surface's plane.
    pub fn coords(&self, p: Vec3) -> (f32, f32) {
        let d = p - self.origin;
        (
            d.dot(self.e0) / self.e0.length_squared(),
            d.dot(self.e1) / self.e1.length_squared(),
        )
    }

    pub fn point(&self, a: f32, b: f32) -> Vec3 {
        self.origin + self.e0 * a + self.e1 * b
    }

    pub fn area(&self) -> f32 {
        self.e0.cross(self.e1).length()
    }
}

impl Room {
    /// Floor, then walls at -x, +x, -z, +z, normals pointing inwards.
    pub fn surfaces(&self) -> [RoomSurface; 5] {
        let (lo, hi) = (self.min, self.max);
        let (dx, dy, dz) = (hi.x - lo.x, hi.y - lo.y, hi.z - lo.z);
        [
            RoomSurface {
                origin: lo,
                e0: Vec3::X * dx,
                e1: Vec3::Z * dz,
                normal: Vec3::Y,
            },
            RoomSurface {
                origin: lo,
                e0: Vec3::Z * dz,
                e1: Vec3::Y * dy,
                normal: Vec3::X,
            },
            RoomSurface {
                origin: Vec3::new(hi.x, lo.y, lo.z),
                e0: Vec3::Z * dz,
                e1: Vec3::Y * dy,
                normal: Vec3::NEG_X,
            },
            RoomSurface {
                origin: lo,
                e0: Vec3::X * dx,
                e1: Vec3::Y * dy,
                normal: Vec3::Z,
            },
            RoomSurface {
                origin: Vec3::new(lo.x, lo.y, hi.z),
                e0: Vec3::X * dx,
                e1: Vec3::Y * dy,
                normal: Vec3::NEG_Z,
            },
        ]
    }

    /// Two triangles per surface, in [`Room::surfaces`] order.
    pub fn triangles(&self) -> Vec<[Vec3; 3]> {
        self.surfaces()
            .iter()
            .flat_map(|s| {
                let [a, b, c, d] = [
                    s.origin,
                    s.origin + s.e0,
                    s.origin + s.e0 + s.e1,
                    s.origin + s.e1,
                ];
                [[a, b, c], [a, c, d]]
            })
            .collect()
    }
}

/// The room and its lights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub room: Room,
    pub lights: Vec<AreaLight>,
}

impl Scene {
    /// The adaptive room and lights of an object with these bounds (see the
    /// module docs).
    pub fn adaptive(bounds: &Bounds, options: &RoomOptions) -> Scene {
        let extent = bounds.extent();
        let s = extent.max_element().max(1e-3);
        let centre = bounds.center();
        let gap = options.wall_gap * s;
        let room = Room {
            min: Vec3::new(bounds.min.x - gap, bounds.min.y, bounds.min.z - gap),
            max: Vec3::new(
                bounds.max.x + gap,
                bounds.max.y + options.wall_height * s,
                bounds.max.z + gap,
            ),
            albedo: options.albedo,
        };
        let side = options.light_size * s;
        // Just off the wall, so the wall does not shadow its own light.
        let inset = 1e-3 * s;
        let height = bounds.max.y;
        let mut lights = vec![AreaLight::square(
            "top",
            Vec3::new(centre.x, bounds.max.y + options.light_height * s, centre.z),
            Vec3::NEG_Y,
            side,
            [1.0; 3],
        )];
        let walls = [
            (
                "front",
                Vec3::new(centre.x, height, room.max.z - inset),
                Vec3::NEG_Z,
            ),
            (
                "back",
                Vec3::new(centre.x, height, room.min.z + inset),
                Vec3::Z,
            ),
            (
                "left",
                Vec3::new(room.min.x + inset, height, centre.z),
                Vec3::X,
            ),
            (
                "right",
                Vec3::new(room.max.x - inset, height, centre.z),
                Vec3::NEG_X,
            ),
        ];
        for (name, position, normal) in walls {
            lights.push(AreaLight::square(name, position, normal, side, [1.0; 3]));
        }
        for light in &mut lights {
            let target = if light.name == "top" {
                options.top_irradiance
            } else {
                options.wall_irradiance
            };
            // Small-light approximation: E = L A cos_l cos_x / d^2, facing the light.
            let to_centre = centre - light.centre;
            let d2 = to_centre.length_squared().max(1e-12);
            let cos_l = light.normal().dot(to_centre.normalize_or_zero()).max(1e-3);
            let radiance = target * d2 / (light.area() * cos_l);
            light.radiance = [radiance; 3];
        }
        Scene { room, lights }
    }

    /// The names of the lights, in order.
    pub fn light_names(&self) -> Vec<String> {
        self.lights.iter().map(|l| l.name.clone()).collect()
    }

    /// The radiance of every light.
    pub fn radiances(&self) -> Vec<[f32; 3]> {
        self.lights.iter().map(|l| l.radiance).collect()
    }

    /// Sets the radiance of every light (in order).
    pub fn set_radiances(&mut self, radiances: &[[f32; 3]]) {
        for (light, r) in self.lights.iter_mut().zip(radiances) {
            light.radiance = *r;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_bounds() -> Bounds {
        Bounds {
            min: Vec3::new(-0.5, -0.5, -0.3),
            max: Vec3::new(0.5, 0.4, 0.3),
        }
    }

    #[test]
    fn adaptive_room_encloses_the_object_and_lights_face_it() {
        let b = unit_bounds();
        let scene = Scene::adaptive(&b, &RoomOptions::default());
        assert_eq!(
            scene.light_names(),
            ["top", "front", "back", "left", "right"]
        );
        let room = &scene.room;
        assert_eq!(room.min.y, b.min.y);
        assert!(room.min.x < b.min.x - 0.9 && room.max.z > b.max.z + 0.9);
        let c = b.center();
        for light in &scene.lights {
            // Inside the room, facing the centre of the box.
            assert!(light.centre.cmpge(room.min).all() && light.centre.cmple(room.max).all());
            assert!(light.normal().dot(c - light.centre) > 0.0, "{}", light.name);
            assert!((light.area() - 0.25).abs() < 1e-5);
            // The initial radiance gives the documented irradiance at the centre.
            let d = c - light.centre;
            let e = light.radiance[0] * light.area() * light.normal().dot(d.normalize())
                / d.length_squared();
            let want = if light.name == "top" { 2.0 } else { 1.0 };
            assert!((e - want).abs() < 1e-4, "{}: {e}", light.name);
        }
        // Surfaces face inwards: the room centre is on their normal side.
        let mid = (room.min + room.max) * 0.5;
        for s in room.surfaces() {
            assert!((mid - s.origin).dot(s.normal) > 0.0);
            let (a, b2) = s.coords(s.point(0.25, 0.75));
            assert!((a - 0.25).abs() < 1e-5 && (b2 - 0.75).abs() < 1e-5);
        }
        assert_eq!(room.triangles().len(), 10);
    }

    #[test]
    fn square_lights_face_their_normal() {
        for n in [Vec3::X, Vec3::NEG_Y, Vec3::new(0.3, -0.4, 0.5)] {
            let l = AreaLight::square("l", Vec3::ZERO, n, 2.0, [1.0; 3]);
            assert!((l.normal() - n.normalize()).length() < 1e-5);
            assert!((l.area() - 4.0).abs() < 1e-4);
        }
    }
}
