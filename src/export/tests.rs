//! Export tests on a real Sweet Home 3D chair with library materials: the
//! files read back (with the `gltf` crate, our own OBJ loader and `tobj`) give
//! the mesh, the texture scale and the maps that went in.

use std::path::Path;

use glam::Vec2;

use super::fitted::tests::write_fitted;
use super::*;
use crate::geometry::mesh::test_data::sweethome3d_dir;
use crate::geometry::{LoadOptions, load};

/// The chair (parts `ChairWood`, `BlackPlastic`, `Cloth`) with oak, black
/// plastic and denim at scales 2, 1 and 3.
pub(crate) fn chair_fixture(dir: &Path) -> (Mesh, FittedModel) {
    let (mesh, _) = load(
        &sweethome3d_dir().join("chairWithCushion/chairWithCushion.obj"),
        &LoadOptions::default(),
    )
    .unwrap();
    let fitted_dir = dir.join("fitted");
    write_fitted(
        &fitted_dir,
        &[
            ("ChairWood", "oak", 2.0),
            ("BlackPlastic", "textured_black_plastic", 1.0),
            ("Cloth", "denim", 3.0),
        ],
    );
    (mesh, FittedModel::read(&fitted_dir).unwrap())
}

fn all_formats(size: usize) -> ExportOptions {
    ExportOptions {
        size,
        formats: Formats {
            gltf: true,
            glb: true,
            obj: true,
        },
        name: "chair".into(),
    }
}

#[test]
fn gltf_reads_back_as_the_mesh_with_scaled_flipped_uvs() {
    let dir = tempfile::tempdir().unwrap();
    let (mesh, fitted) = chair_fixture(dir.path());
    let out = dir.path().join("out");
    let report = export_model(&mesh, &fitted, &all_formats(32), &out).unwrap();
    for f in &report.files {
        assert!(out.join(f).is_file(), "{f} listed but missing");
    }
    for name in [
        "model.gltf",
        "model.bin",
        "model.glb",
        "model.obj",
        "model.mtl",
    ] {
        assert!(report.files.iter().any(|f| f == name), "{name}");
    }
    for glb in [false, true] {
        let (doc, buffers, images) = if glb {
            ::gltf::import_slice(std::fs::read(out.join("model.glb")).unwrap()).unwrap()
        } else {
            ::gltf::import(out.join("model.gltf")).unwrap()
        };
        let prims: Vec<_> = doc.meshes().next().unwrap().primitives().collect();
        assert_eq!(prims.len(), mesh.parts.len());
        let splits = parts::split_parts(&mesh);
        for (prim, split) in prims.iter().zip(&splits) {
            let reader = prim.reader(|b| Some(&buffers[b.index()]));
            let positions: Vec<[f32; 3]> = reader.read_positions().unwrap().collect();
            let uvs: Vec<[f32; 2]> = reader.read_tex_coords(0).unwrap().into_f32().collect();
            let tangents: Vec<[f32; 4]> = reader.read_tangents().unwrap().collect();
            let indices: Vec<u32> = reader.read_indices().unwrap().into_u32().collect();
            let scale = fitted.parts[split.part].uv_scale;
            assert_eq!(positions.len(), split.vertices.len());
            for (k, &v) in split.vertices.iter().enumerate() {
                assert_eq!(positions[k], mesh.positions[v as usize].to_array());
                let expect = mesh.uvs[v as usize] * scale;
                assert_eq!(Vec2::from(uvs[k]), Vec2::new(expect.x, 1.0 - expect.y));
                assert!(tangents[k][3].abs() == 1.0);
            }
            assert_eq!(indices.len(), 3 * split.triangles.len());
            // glTF's min/max are exactly the extremes of the data.
            let bb = prim.bounding_box();
            for c in 0..3 {
                let lo = positions.iter().map(|p| p[c]).fold(f32::INFINITY, f32::min);
                assert_eq!(bb.min[c], lo);
            }
            let material = prim.material();
            assert_eq!(material.name(), Some(mesh.parts[split.part].name.as_str()));
            assert!(material.double_sided());
            let pbr = material.pbr_metallic_roughness();
            let mr = pbr.metallic_roughness_texture().unwrap().texture();
            let img = &images[mr.source().index()];
            // Packed G = roughness, B = metallic: compare with the grey maps.
            let stem = &report.parts[split.part].stem;
            let rough = image::open(out.join(format!("maps/{stem}_roughness.png")))
                .unwrap()
                .into_luma8();
            let metal = image::open(out.join(format!("maps/{stem}_metallic.png")))
                .unwrap()
                .into_luma8();
            assert_eq!((img.width, img.height), (32, 32));
            for t in [0usize, 100, 1023] {
                assert_eq!(img.pixels[3 * t + 1], rough.as_raw()[t]);
                assert_eq!(img.pixels[3 * t + 2], metal.as_raw()[t]);
            }
            let base = pbr.base_color_texture().unwrap().texture();
            assert_eq!(
                images[base.source().index()].format,
                ::gltf::image::Format::R8G8B8
            );
            let normal = material.normal_texture().unwrap().texture();
            assert_eq!(
                images[normal.source().index()].format,
                ::gltf::image::Format::R16G16B16
            );
            assert_eq!(
                base.sampler().wrap_s(),
                ::gltf::texture::WrappingMode::Repeat
            );
        }
    }
}

#[test]
fn obj_reads_back_with_parts_and_pbr_keys() {
    let dir = tempfile::tempdir().unwrap();
    let (mesh, fitted) = chair_fixture(dir.path());
    let out = dir.path().join("out");
    let report = export_model(&mesh, &fitted, &all_formats(16), &out).unwrap();
    let (back, _) = load(&out.join("model.obj"), &LoadOptions::default()).unwrap();
    let names: Vec<&str> = back.parts.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["ChairWood", "BlackPlastic", "Cloth"]);
    assert_eq!(back.part_triangle_counts(), mesh.part_triangle_counts());
    let areas = (mesh.part_areas(), back.part_areas());
    for (a, b) in areas.0.iter().zip(&areas.1) {
        assert!((a - b).abs() < 1e-4 * a.max(1e-3), "{a} vs {b}");
    }
    let (materials, _) = tobj::load_mtl(out.join("model.mtl")).unwrap();
    assert_eq!(materials.len(), 3);
    for (m, p) in materials.iter().zip(&report.parts) {
        assert_eq!(m.name, p.stem);
        assert_eq!(
            m.diffuse_texture.as_deref(),
            Some(p.files.basecolor.as_str())
        );
        let key = |k: &str| m.unknown_param.get(k).map(String::as_str);
        assert_eq!(key("map_Pr"), Some(p.files.roughness.as_str()));
        assert_eq!(key("map_Pm"), Some(p.files.metallic.as_str()));
        assert_eq!(key("norm"), Some(p.files.normal.as_str()));
        let pr: f32 = key("Pr").unwrap().parse().unwrap();
        assert!((pr - p.mean_roughness).abs() < 1e-3);
        for file in p.files.all() {
            assert!(out.join(file).is_file(), "{file}");
        }
    }
    // Scaled UVs, V up: the wood's texture coordinates span twice its atlas.
    let text = std::fs::read_to_string(out.join("model.obj")).unwrap();
    let first_vt = text.lines().find(|l| l.starts_with("vt ")).unwrap();
    let split = &parts::split_parts(&mesh)[0];
    let uv = mesh.uvs[split.vertices[0] as usize] * 2.0;
    assert_eq!(first_vt, format!("vt {} {}", uv.x, uv.y));
}

#[test]
fn exported_maps_are_the_graphs_evaluated_at_the_requested_size() {
    let dir = tempfile::tempdir().unwrap();
    let (mesh, fitted) = chair_fixture(dir.path());
    let out = dir.path().join("out");
    let options = ExportOptions {
        formats: Formats::parse(&["gltf"]).unwrap(),
        ..all_formats(24)
    };
    let report = export_model(&mesh, &fitted, &options, &out).unwrap();
    assert!(!out.join("model.obj").exists() && !out.join("model.glb").exists());
    for (p, f) in report.parts.iter().zip(&fitted.parts) {
        let maps = f.graph.evaluate(24);
        let base = image::open(out.join(&p.files.basecolor))
            .unwrap()
            .into_rgb8();
        assert_eq!(base.dimensions(), (24, 24));
        for (a, b) in base.as_raw().iter().zip(&maps.basecolor.data) {
            assert_eq!(*a, (b.clamp(0.0, 1.0) * 255.0).round() as u8);
        }
        let normal = image::open(out.join(&p.files.normal)).unwrap().into_rgb16();
        for (a, b) in normal.as_raw().iter().zip(&maps.normal.data) {
            assert!((f32::from(*a) / 65535.0 - (0.5 + 0.5 * b)).abs() < 1e-4);
        }
        // The exported graph file parses back to the same parameters.
        let g = crate::material::graph::Graph::load(&out.join(&p.graph_file)).unwrap();
        assert_eq!(g.params(), f.graph.params());
    }
}

#[test]
fn bad_requests_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (mesh, fitted) = chair_fixture(dir.path());
    let err = Formats::parse(&["fbx"]).unwrap_err().to_string();
    assert!(err.contains("unknown format `fbx`"), "{err}");
    let err = export_model(&mesh, &fitted, &all_formats(0), dir.path())
        .unwrap_err()
        .to_string();
    assert!(err.contains("param `size`"), "{err}");
    let empty = Mesh {
        parts: mesh.parts.clone(),
        ..Default::default()
    };
    assert!(matches!(
        export_model(&empty, &fitted, &all_formats(8), dir.path()),
        Err(ExportError::EmptyMesh)
    ));
}
