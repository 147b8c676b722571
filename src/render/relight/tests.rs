//! Renderer tests against oracles: the exemplar renderer (same BRDF, UV and
//! normal-map conventions), brute-force integration of the environment,
//! analytic shadows, and the geometry module's part masks.

use super::*;
use crate::geometry::mesh::{Part, UvSource};
use crate::material::image::Image;
use crate::render::exemplar::{ExemplarLight, render_exemplar};

/// A square of side `side` in the plane y = 0 facing +Y, u along +X and v
/// along -Z (so that a camera above with up = -Z sees v up the image).
fn plane(side: f32) -> Mesh {
    let h = side / 2.0;
    let corners = [(-h, h), (h, h), (h, -h), (-h, -h)];
    Mesh {
        positions: corners.iter().map(|&(x, z)| Vec3::new(x, 0.0, z)).collect(),
        normals: vec![Vec3::Y; 4],
        uvs: corners
            .iter()
            .map(|&(x, z)| Vec2::new((x + h) / side, (h - z) / side))
            .collect(),
        triangles: vec![[0, 1, 2], [0, 2, 3]],
        triangle_parts: vec![0, 0],
        parts: vec![Part {
            name: "plane".into(),
            uv: UvSource::Source,
        }],
    }
}

fn random_maps(n: usize, seed: u64) -> Maps {
    let mut rng = Rng::new(seed);
    let mut normal = Image::zeros(n, 3);
    for px in normal.data.chunks_mut(3) {
        let v = Vec3::new(rng.range_f32(-0.4, 0.4), rng.range_f32(-0.4, 0.4), 1.0).normalize();
        px.copy_from_slice(&v.to_array());
    }
    let mut grey = |lo: f32, hi: f32| Image {
        n,
        c: 1,
        data: (0..n * n).map(|_| rng.range_f32(lo, hi)).collect(),
    };
    let roughness = grey(0.2, 0.9);
    let metallic = grey(0.0, 1.0);
    let basecolor = Image {
        n,
        c: 3,
        data: (0..n * n * 3)
            .map(|k| 0.1 + 0.8 * ((k * 7919) % 101) as f32 / 100.0)
            .collect(),
    };
    Maps {
        size: n,
        basecolor,
        normal,
        roughness,
        metallic,
        height: None,
    }
}

fn uniform_maps(n: usize, bc: [f32; 3], rough: f32, metal: f32) -> Maps {
    Maps {
        size: n,
        basecolor: Image::filled(n, &bc),
        normal: Image::filled(n, &[0.0, 0.0, 1.0]),
        roughness: Image::filled(n, &[rough]),
        metallic: Image::filled(n, &[metal]),
        height: None,
    }
}

fn exact_options(samples: u32) -> RenderOptions {
    RenderOptions {
        samples,
        jitter: false,
        mipmaps: false,
        ..Default::default()
    }
}

#[test]
fn a_plane_under_a_point_light_is_the_exemplar_render() {
    let n = 24;
    let maps = random_maps(n, 4);
    let light = ExemplarLight {
        intensity: [900.0, 700.0, 500.0],
        ..Default::default()
    };
    let expected = render_exemplar(&maps, &light);

    let mesh = plane(light.plane_size);
    let bvh = Bvh::new(&mesh);
    let scene = Scene::new(&mesh, &bvh, vec![PartMaterial::from_maps(&maps, 1.0)]).unwrap();
    let half_fov = (0.5 * light.plane_size / light.camera_height).atan();
    let camera = Camera {
        eye: Vec3::new(0.0, light.camera_height, 0.0),
        target: Vec3::ZERO,
        up: Vec3::NEG_Z,
        fov_y_deg: 2.0 * half_fov.to_degrees(),
        width: n as u32,
        height: n as u32,
    };
    let lp = light.light_position;
    let lighting = Lighting {
        environment: None,
        environment_scale: 0.0,
        points: vec![PointLight {
            // The exemplar's z-up frame: its y is our -z.
            position: Vec3::new(lp[0], lp[2], -lp[1]),
            intensity: Vec3::from_array(light.intensity),
        }],
    };
    let image = render(&scene, &camera, &lighting, &exact_options(1));
    let got = image.display(1.0);
    let mut worst = 0.0f32;
    for (t, px) in got.iter().enumerate() {
        for c in 0..3 {
            worst = worst.max((px[c] - expected.data[3 * t + c]).abs());
        }
    }
    assert!(worst < 2e-3, "worst pixel difference {worst}");
    assert!(image.coverage.iter().all(|&c| c == 1.0));
}

#[test]
fn environment_lighting_matches_brute_force_integration() {
    let mesh = plane(2.0);
    let bvh = Bvh::new(&mesh);
    let env = Arc::new(setups::builtin_environment("sky").unwrap());
    for (bc, rough, metal) in [([0.7, 0.5, 0.3], 0.7, 0.0), ([0.9, 0.8, 0.6], 0.35, 1.0)] {
        let maps = uniform_maps(4, bc, rough, metal);
        let scene = Scene::new(&mesh, &bvh, vec![PartMaterial::from_maps(&maps, 1.0)]).unwrap();
        let camera = Camera::look_at(Vec3::new(0.0, 1.5, 2.0), Vec3::ZERO, 30.0, 1, 1);
        let lighting = Lighting {
            environment: Some(env.clone()),
            environment_scale: 1.0,
            points: Vec::new(),
        };
        let image = render(&scene, &camera, &lighting, &exact_options(32768));
        let got = image.radiance[0];
        // The exact integral over the piecewise-constant map: every texel's
        // radiance times the BRDF integrated over it (3 x 3 midpoints).
        let v = -camera.pixel_ray(0, 0).direction;
        let surface = Surface {
            albedo: Vec3::from_array(bc).powf(GAMMA),
            roughness: rough,
            metallic: metal,
        };
        let (w, h) = (env.width(), env.height());
        let mut expect = Vec3::ZERO;
        for j in 0..h / 2 {
            for i in 0..w {
                let mut f = Vec3::ZERO;
                for (a, b) in (0..9).map(|k| (k % 3, k / 3)) {
                    let u = (i as f32 + (a as f32 + 0.5) / 3.0) / w as f32;
                    let vv = (j as f32 + (b as f32 + 0.5) / 3.0) / h as f32;
                    let d_omega =
                        (PI * vv).sin() * (PI / (3 * h) as f32) * (2.0 * PI / (3 * w) as f32);
                    f += brdf::eval(Vec3::Y, v, environment::direction_of(u, vv), &surface)
                        * d_omega;
                }
                let centre = environment::direction_of(
                    (i as f32 + 0.5) / w as f32,
                    (j as f32 + 0.5) / h as f32,
                );
                expect += f * env.radiance(centre);
            }
        }
        let err = (got - expect).abs().max_element() / expect.max_element();
        assert!(err < 0.01, "{got} vs {expect} (metal {metal})");
    }
}

/// A unit cube on the floor, lit from the east by a point light.
fn cube_scene_lighting() -> (Mesh, Lighting) {
    let mesh = crate::geometry::mesh::test_meshes::cube(0.5);
    let lighting = Lighting {
        environment: None,
        environment_scale: 0.0,
        points: vec![PointLight {
            position: Vec3::new(5.0, 3.0, 0.0),
            intensity: Vec3::splat(30.0),
        }],
    };
    (mesh, lighting)
}

#[test]
fn the_floor_catches_the_shadow_the_light_geometry_predicts() {
    let (mesh, lighting) = cube_scene_lighting();
    let bvh = Bvh::new(&mesh);
    let maps = uniform_maps(4, [0.8, 0.8, 0.8], 0.8, 0.0);
    let scene = Scene::new(&mesh, &bvh, vec![PartMaterial::from_maps(&maps, 1.0)])
        .unwrap()
        .with_floor(true);
    let light = lighting.points[0].position;
    let mut rng = Rng::new(1);
    let mut checked = (0, 0);
    for i in 0..40 {
        for k in 0..40 {
            let p = Vec3::new(-3.0 + 0.15 * i as f32, -0.5, -3.0 + 0.15 * k as f32);
            // Analytic: does the segment to the light cross the cube [-0.5, 0.5]^3?
            let d = light - p;
            let (mut lo, mut hi) = (0.0f32, 1.0f32);
            for a in 0..3 {
                let (o, dd) = (p[a], d[a]);
                if dd.abs() < 1e-9 {
                    if o.abs() > 0.5 {
                        hi = -1.0;
                    }
                    continue;
                }
                let (t0, t1) = ((-0.5 - o) / dd, (0.5 - o) / dd);
                lo = lo.max(t0.min(t1));
                hi = hi.min(t0.max(t1));
            }
            let crossing = hi - lo;
            // Skip points whose shadow ray grazes an edge of the cube.
            if crossing.abs() < 0.02 || (p.x.abs() <= 0.6 && p.z.abs() <= 0.6) {
                continue;
            }
            let pass = Pass {
                environment: None,
                lightings: vec![&lighting],
            };
            let mut out = [(0.0, 0.0)];
            scene.floor_light(p, &pass, &mut rng, &mut out);
            let (lit, open) = out[0];
            assert!(open > 0.0);
            if crossing > 0.0 {
                assert_eq!(lit, 0.0, "{p} should be in shadow");
                checked.0 += 1;
            } else {
                assert_eq!(lit, open, "{p} should be lit");
                checked.1 += 1;
            }
        }
    }
    assert!(checked.0 > 20 && checked.1 > 500, "{checked:?}");
    // Through the camera: a shadowed floor pixel is black, an open one is the background.
    let camera = Camera::look_at(Vec3::new(0.0, 8.0, 0.01), Vec3::ZERO, 40.0, 64, 64);
    let options = RenderOptions {
        background: Vec3::splat(0.5),
        shadow_radius: 0,
        ..exact_options(1)
    };
    let image = render(&scene, &camera, &lighting, &options);
    let px = |p: Vec3| {
        let q = camera.project(p).unwrap();
        display(image.radiance[q.y as usize * 64 + q.x as usize], 1.0)
    };
    assert!(px(Vec3::new(-1.5, -0.5, 0.0)).max_element() < 1e-3);
    assert!(
        (px(Vec3::new(0.0, -0.5, 2.0)) - Vec3::splat(0.5))
            .abs()
            .max_element()
            < 1e-3
    );
    // Lit from +X: the cube's east face is bright, its top dimmer (grazing).
    assert!(px(Vec3::new(0.0, 0.5, 0.0)).x > 0.1);
}

#[test]
fn part_ids_match_the_geometry_masks_and_coverage_is_a_fraction() {
    let mesh = crate::geometry::mesh::test_meshes::random_soup(5, 300, 3);
    let bvh = Bvh::new(&mesh);
    let materials = (0..3)
        .map(|k| PartMaterial::from_maps(&random_maps(8, k), 1.0 + k as f32))
        .collect();
    let scene = Scene::new(&mesh, &bvh, materials).unwrap();
    let camera = Camera::look_at(Vec3::new(0.3, 0.6, 2.4), Vec3::ZERO, 40.0, 40, 30);
    let env = Arc::new(setups::builtin_environment("indoor").unwrap());
    let lighting = Lighting {
        environment: Some(env),
        environment_scale: 1.0,
        points: Vec::new(),
    };
    let image = render(
        &scene,
        &camera,
        &lighting,
        &RenderOptions {
            samples: 4,
            ..Default::default()
        },
    );
    assert_eq!(
        image.part_ids,
        crate::geometry::render::part_mask(&mesh, &bvh, &camera)
    );
    assert!(image.coverage.iter().all(|c| (0.0..=1.0).contains(c)));
    assert!(
        image.coverage.iter().any(|&c| c > 0.0 && c < 1.0),
        "no partly covered pixel"
    );
    assert!(
        image
            .radiance
            .iter()
            .all(|r| r.is_finite() && r.min_element() >= 0.0)
    );
    assert!(matches!(
        Scene::new(&mesh, &bvh, Vec::new()),
        Err(RelightError::Materials {
            materials: 0,
            parts: 3
        })
    ));
}

#[test]
fn psnr_of_a_constant_offset_is_analytic() {
    let a = RelitImage {
        width: 2,
        height: 1,
        radiance: vec![Vec3::splat(0.25); 2],
        coverage: vec![1.0; 2],
        part_ids: vec![1; 2],
    };
    let mut b = a.clone();
    // Display 0.25^(1/2.2) + 0.1 in every channel of the first pixel.
    let target = 0.25f32.powf(1.0 / GAMMA) + 0.1;
    b.radiance[0] = Vec3::splat(target.powf(GAMMA));
    b.radiance[1] = Vec3::ONE;
    let psnr = masked_psnr(&a, &b, 1.0, &[true, false]).unwrap();
    assert!((psnr - 20.0).abs() < 1e-3, "{psnr}");
    assert_eq!(masked_psnr(&a, &a, 1.0, &[true, true]), Some(f64::INFINITY));
    assert_eq!(masked_psnr(&a, &b, 1.0, &[false, false]), None);
}

#[test]
fn render_all_gives_each_lighting_the_image_render_gives_it_bit_for_bit() {
    // The chair-like case of the preview: an environment alone, then point
    // lights over the same environment at a lower scale, then another
    // environment and a lighting with none (three passes).
    let mesh = crate::geometry::mesh::test_meshes::random_soup(3, 200, 2);
    let bvh = Bvh::new(&mesh);
    let materials = (0..mesh.parts.len())
        .map(|k| PartMaterial::from_maps(&random_maps(16, 7 + k as u64), 1.5))
        .collect();
    let scene = Scene::new(&mesh, &bvh, materials).unwrap().with_floor(true);
    let sky = Arc::new(setups::builtin_environment("sky").unwrap());
    let night = Arc::new(setups::builtin_environment("night").unwrap());
    let point = |x: f32| PointLight {
        position: Vec3::new(x, 3.0, 2.0),
        intensity: Vec3::splat(20.0),
    };
    let lit = |env: Option<&Arc<Environment>>, scale: f32, points: Vec<PointLight>| Lighting {
        environment: env.cloned(),
        environment_scale: scale,
        points,
    };
    let lightings = vec![
        lit(Some(&sky), 1.0, vec![]),
        lit(Some(&night), 1.0, vec![]),
        lit(Some(&sky), 0.3, vec![point(3.0)]),
        lit(None, 0.0, vec![point(-3.0), point(1.0)]),
        lit(Some(&sky), 0.3, vec![point(-2.0)]),
    ];
    let camera = setups::orbit_camera(&mesh, 30.0, 20.0, 40);
    let options = RenderOptions {
        samples: 4,
        seed: 11,
        ..Default::default()
    };
    let all = render_all(&scene, &camera, &lightings, &options);
    assert_eq!(all.len(), lightings.len());
    for (k, (image, lighting)) in all.iter().zip(&lightings).enumerate() {
        let alone = render(&scene, &camera, lighting, &options);
        assert_eq!(image.radiance, alone.radiance, "lighting {k}");
        assert_eq!(image.coverage, alone.coverage, "lighting {k}");
        assert_eq!(image.part_ids, alone.part_ids, "lighting {k}");
    }
    // The images differ from one another (each lighting was used).
    assert_ne!(all[0].radiance, all[2].radiance);
    assert_ne!(all[2].radiance, all[4].radiance);
    assert!(all[0].coverage.iter().any(|&c| c > 0.0));
}
