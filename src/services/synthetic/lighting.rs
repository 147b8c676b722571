//! Random room lighting for synthetic references.
//!
//! A generated reference is lit however the diffusion model liked; the
//! synthetic backend imitates that with a random room around the object (in
//! the unit box centred at the origin, Y up, resting on the floor): one to
//! `lights` square area lights on the ceiling and the walls, each with its own
//! colour temperature and strength, plus a dim ambient term. The lighting is
//! recorded in the ground truth, so evaluation can tell material errors from
//! lighting ones.

use serde::{Deserialize, Serialize};

use crate::util::Rng;

/// Half the width of the room (the object spans `[-0.5, 0.5]`).
const ROOM_HALF_WIDTH: f32 = 2.0;
/// Floor and ceiling heights.
const FLOOR_Y: f32 = -0.5;
const CEILING_Y: f32 = 2.0;

/// A square emitter facing `normal`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AreaLight {
    pub position: [f32; 3],
    /// Unit normal, pointing into the room.
    pub normal: [f32; 3],
    /// Side length.
    pub size: f32,
    /// Emitted radiance per channel (linear).
    pub radiance: [f32; 3],
}

/// The lights of one synthetic reference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoomLighting {
    /// Uniform ambient light (linear RGB).
    pub ambient: [f32; 3],
    pub lights: Vec<AreaLight>,
}

impl RoomLighting {
    /// One to `max_lights` lights (at least one even if `max_lights` is 0).
    pub fn sample(rng: &mut Rng, max_lights: u32) -> Self {
        let count = 1 + rng.below(u64::from(max_lights.max(1))) as usize;
        let lights = (0..count)
            .map(|_| {
                let (position, normal) = match rng.below(5) {
                    0 => (
                        [
                            rng.range_f32(-1.0, 1.0),
                            CEILING_Y,
                            rng.range_f32(-1.0, 1.0),
                        ],
                        [0.0, -1.0, 0.0],
                    ),
                    wall => {
                        let sign = if wall % 2 == 0 { 1.0 } else { -1.0 };
                        let along = rng.range_f32(-1.2, 1.2);
                        let height = rng.range_f32(0.2, 1.6);
                        if wall <= 2 {
                            ([sign * ROOM_HALF_WIDTH, height, along], [-sign, 0.0, 0.0])
                        } else {
                            ([along, height, sign * ROOM_HALF_WIDTH], [0.0, 0.0, -sign])
                        }
                    }
                };
                let tint = colour_temperature(rng.range_f32(0.0, 1.0));
                let strength = rng.range_f32(2.0, 6.0) / count as f32;
                AreaLight {
                    position,
                    normal,
                    size: rng.range_f32(0.5, 1.2),
                    radiance: tint.map(|c| c * strength),
                }
            })
            .collect();
        let ambient_level = rng.range_f32(0.04, 0.12);
        let ambient = colour_temperature(rng.range_f32(0.3, 0.7)).map(|c| c * ambient_level);
        Self { ambient, lights }
    }

    /// Whether `p` lies inside the room (a sanity check for renderers).
    pub fn contains(p: [f32; 3]) -> bool {
        p[0].abs() <= ROOM_HALF_WIDTH
            && p[2].abs() <= ROOM_HALF_WIDTH
            && (FLOOR_Y..=CEILING_Y).contains(&p[1])
    }
}

/// A light colour from warm (`t = 0`, about 2700 K) to cool (`t = 1`, about
/// 6500 K), normalised to unit luminance.
fn colour_temperature(t: f32) -> [f32; 3] {
    let warm = [1.0, 0.72, 0.42];
    let cool = [0.93, 0.97, 1.0];
    let c: [f32; 3] = std::array::from_fn(|k| warm[k] + (cool[k] - warm[k]) * t);
    let luminance = crate::geometry::render::luma(c);
    c.map(|v| v / luminance)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lights_sit_on_the_room_and_face_the_object() {
        for seed in 0..50 {
            let lighting = RoomLighting::sample(&mut Rng::new(seed), 4);
            assert!((1..=4).contains(&lighting.lights.len()));
            assert_eq!(lighting, RoomLighting::sample(&mut Rng::new(seed), 4));
            for light in &lighting.lights {
                assert!(RoomLighting::contains(light.position));
                let n = light.normal;
                assert!(((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) - 1.0).abs() < 1e-6);
                // The object (the origin) is in front of the emitter.
                let to_origin: f32 = (0..3).map(|k| -light.position[k] * n[k]).sum();
                assert!(to_origin > 0.0, "seed {seed}: {light:?}");
                assert!(light.radiance.iter().all(|&c| c > 0.0));
            }
        }
    }

    #[test]
    fn temperatures_have_unit_luminance_and_go_warm_to_cool() {
        for t in [0.0, 0.5, 1.0] {
            let c = colour_temperature(t);
            assert!((0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2] - 1.0).abs() < 1e-5);
        }
        let (warm, cool) = (colour_temperature(0.0), colour_temperature(1.0));
        assert!(warm[0] / warm[2] > 2.0 && cool[2] >= cool[0]);
    }
}
