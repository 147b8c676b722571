//! Reading glTF 2.0 (`.gltf` + buffers, or `.glb`) into a [`SourceMesh`].
//!
//! The scene graph of the default scene (else the first; else every mesh as it
//! is) is flattened with node transforms applied, so instanced meshes appear once
//! per instance. Only buffers are read, never images: a texture in a format the
//! `image` crate lacks must not stop the geometry from loading. glTF puts the UV
//! origin at the top left; we flip `v` to the OBJ / OpenGL convention (origin at
//! the bottom left) used everywhere in this crate.

use std::path::Path;

use glam::{Mat4, Vec2, Vec3};
use gltf::mesh::Mode;

use super::error::GeometryError;
use super::obj::DEFAULT_NAME;
use super::source::{MaterialInfo, NameTable, SourceMesh};

/// Scene graphs deeper than this are treated as malformed (a cycle, in practice).
const MAX_NODE_DEPTH: usize = 256;

/// Reads a `.gltf` or `.glb` file and the buffers it refers to.
pub fn read_gltf(path: &Path) -> Result<SourceMesh, GeometryError> {
    let bytes = std::fs::read(path).map_err(|e| GeometryError::io(path, e))?;
    parse_gltf(&bytes, path)
}

/// Parses glTF / GLB bytes; external buffers are looked up next to `path`.
pub fn parse_gltf(bytes: &[u8], path: &Path) -> Result<SourceMesh, GeometryError> {
    let error = |reason: String| GeometryError::Gltf {
        path: path.to_owned(),
        reason,
    };
    check_glb_header(bytes).map_err(error)?;
    let unchecked =
        gltf::Gltf::from_slice_without_validation(bytes).map_err(|e| error(e.to_string()))?;
    check_attribute_accessors(unchecked.document.as_json()).map_err(error)?;
    let gltf = gltf::Gltf {
        document: gltf::Document::from_json(unchecked.document.into_json())
            .map_err(|e| error(e.to_string()))?,
        blob: unchecked.blob,
    };
    let base = path.parent().unwrap_or(Path::new(""));
    let buffers = gltf::import_buffers(&gltf.document, Some(base), gltf.blob.clone())
        .map_err(|e| error(format!("cannot load buffers: {e}")))?;

    let mut reader = Reader {
        path,
        buffers: &buffers,
        mesh: SourceMesh::default(),
        materials: NameTable::default(),
        material_info: Vec::new(),
        groups: NameTable::default(),
    };
    let scene = gltf
        .document
        .default_scene()
        .or_else(|| gltf.document.scenes().next());
    match scene {
        Some(scene) => {
            for node in scene.nodes() {
                reader.node(&node, Mat4::IDENTITY, 0)?;
            }
        }
        None => {
            for mesh in gltf.document.meshes() {
                let name = mesh
                    .name()
                    .map_or_else(|| format!("mesh_{}", mesh.index()), str::to_owned);
                reader.mesh(&mesh, &name, Mat4::IDENTITY)?;
            }
        }
    }
    let mut mesh = reader.mesh;
    mesh.material_names = reader.materials.names;
    mesh.material_info = reader.material_info;
    mesh.group_names = reader.groups.names;
    Ok(mesh)
}

/// Refuses a GLB whose header declares a total length shorter than the
/// 12-byte header itself: gltf 1.4 subtracts the two unchecked, which
/// overflows (a panic in debug builds; found by fuzzing).
fn check_glb_header(bytes: &[u8]) -> Result<(), String> {
    const HEADER: u32 = 12;
    if let Some(length) = bytes
        .strip_prefix(b"glTF")
        .and_then(|rest| rest.get(4..8))
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        && length < HEADER
    {
        return Err(format!(
            "the GLB header declares a total length of {length} bytes, less than the {HEADER}-byte header"
        ));
    }
    Ok(())
}

/// Refuses a primitive attribute that names an accessor the file does not
/// have. gltf-json 1.4's validator looks up the POSITION accessor before it
/// checks the index and panics on such a file (found by fuzzing), so this
/// runs before the validator.
fn check_attribute_accessors(root: &gltf::json::Root) -> Result<(), String> {
    let count = root.accessors.len();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            if let Some(index) = primitive
                .attributes
                .values()
                .map(|i| i.value())
                .find(|&i| i >= count)
            {
                return Err(format!(
                    "invalid glTF: meshes[{m}].primitives[{p}] has an attribute in accessor {index}, but the file has {count} accessors"
                ));
            }
        }
    }
    Ok(())
}

struct Reader<'a> {
    path: &'a Path,
    buffers: &'a [gltf::buffer::Data],
    mesh: SourceMesh,
    materials: NameTable,
    material_info: Vec<MaterialInfo>,
    groups: NameTable,
}

impl Reader<'_> {
    fn node(
        &mut self,
        node: &gltf::Node<'_>,
        parent: Mat4,
        depth: usize,
    ) -> Result<(), GeometryError> {
        if depth > MAX_NODE_DEPTH {
            return Err(GeometryError::Gltf {
                path: self.path.to_owned(),
                reason: format!("node hierarchy deeper than {MAX_NODE_DEPTH} (a cycle?)"),
            });
        }
        let world = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
        if let Some(mesh) = node.mesh() {
            let name = node
                .name()
                .or(mesh.name())
                .map_or_else(|| format!("mesh_{}", mesh.index()), str::to_owned);
            self.mesh(&mesh, &name, world)?;
        }
        for child in node.children() {
            self.node(&child, world, depth + 1)?;
        }
        Ok(())
    }

    fn mesh(
        &mut self,
        mesh: &gltf::Mesh<'_>,
        group_name: &str,
        world: Mat4,
    ) -> Result<(), GeometryError> {
        let group = self.groups.intern(group_name);
        let flip = world.determinant() < 0.0;
        for primitive in mesh.primitives() {
            let mode = primitive.mode();
            if !matches!(
                mode,
                Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
            ) {
                self.mesh.warnings.push(format!(
                    "mesh `{group_name}` has a {mode:?} primitive, skipped (only triangles are read)"
                ));
                continue;
            }
            let reader = primitive.reader(|b| self.buffers.get(b.index()).map(|d| &d.0[..]));
            let Some(positions) = reader.read_positions() else {
                continue;
            };
            let base = self.mesh.positions.len();
            for p in positions {
                let v = world.transform_point3(Vec3::from_array(p));
                if !v.is_finite() {
                    return Err(GeometryError::NonFinite {
                        path: self.path.to_owned(),
                        index: self.mesh.positions.len(),
                        value: v.to_array(),
                    });
                }
                self.mesh.positions.push(v);
            }
            let count = self.mesh.positions.len() - base;
            let uvs: Option<Vec<Vec2>> = reader
                .read_tex_coords(0)
                .map(|t| t.into_f32().map(|[u, v]| Vec2::new(u, 1.0 - v)).collect());
            let uvs = uvs.filter(|uvs| uvs.len() == count && uvs.iter().all(|uv| uv.is_finite()));
            let indices: Vec<u32> = match reader.read_indices() {
                Some(indices) => indices.into_u32().collect(),
                None => (0..count as u32).collect(),
            };
            let material = self.material(&primitive.material());
            for [a, b, c] in triangles(mode, &indices) {
                for &i in &[a, b, c] {
                    if i as usize >= count {
                        return Err(GeometryError::IndexOutOfRange {
                            path: self.path.to_owned(),
                            face: self.mesh.face_count + 1,
                            index: u64::from(i),
                            count,
                        });
                    }
                }
                let (b, c) = if flip { (c, b) } else { (b, c) };
                let corners = [a, b, c].map(|i| (base + i as usize) as u32);
                let corner_uvs = uvs.as_ref().map(|uvs| [a, b, c].map(|i| uvs[i as usize]));
                self.mesh.push_polygon(
                    &corners,
                    corner_uvs.as_ref().map(|u| &u[..]),
                    material,
                    group,
                );
            }
        }
        Ok(())
    }

    fn material(&mut self, material: &gltf::Material<'_>) -> u32 {
        let name = match (material.name(), material.index()) {
            (Some(name), _) => name.to_owned(),
            (None, Some(index)) => format!("material_{index}"),
            (None, None) => DEFAULT_NAME.to_owned(),
        };
        let id = self.materials.intern(&name);
        if id as usize == self.material_info.len() {
            let pbr = material.pbr_metallic_roughness();
            let [r, g, b, _] = pbr.base_color_factor();
            let texture =
                pbr.base_color_texture()
                    .and_then(|info| match info.texture().source().source() {
                        gltf::image::Source::Uri { uri, .. } => Some(uri.to_owned()),
                        gltf::image::Source::View { .. } => None,
                    });
            self.material_info.push(MaterialInfo {
                diffuse: Some([r, g, b]),
                texture,
            });
        }
        id
    }
}

/// The triangles of an indexed primitive, in the orientation glTF defines for each mode.
fn triangles(mode: Mode, indices: &[u32]) -> Vec<[u32; 3]> {
    match mode {
        Mode::TriangleStrip => (0..indices.len().saturating_sub(2))
            .map(|i| {
                let [a, b, c] = [indices[i], indices[i + 1], indices[i + 2]];
                if i % 2 == 0 { [a, b, c] } else { [b, a, c] }
            })
            .collect(),
        Mode::TriangleFan => (1..indices.len().saturating_sub(1))
            .map(|i| [indices[0], indices[i], indices[i + 1]])
            .collect(),
        _ => indices
            .chunks_exact(3)
            .map(|t| [t[0], t[1], t[2]])
            .collect(),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use base64::Engine;

    /// A glTF (JSON with an embedded buffer) of one triangle per node, so tests
    /// can check transforms and names. `nodes` are (name, translation, scale-x).
    pub(crate) fn gltf_json(nodes: &[(&str, [f32; 3], f32)], material: &str) -> String {
        let mut buffer = Vec::new();
        for p in [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] {
            for c in p {
                buffer.extend_from_slice(&c.to_le_bytes());
            }
        }
        for uv in [[0.0f32, 0.0], [1.0, 0.0], [0.0, 1.0]] {
            for c in uv {
                buffer.extend_from_slice(&c.to_le_bytes());
            }
        }
        let data = base64::engine::general_purpose::STANDARD.encode(&buffer);
        let node_json: Vec<String> = nodes
            .iter()
            .map(|(name, t, sx)| {
                format!(
                    r#"{{"name":"{name}","mesh":0,"translation":[{},{},{}],"scale":[{sx},1,1]}}"#,
                    t[0], t[1], t[2]
                )
            })
            .collect();
        let node_ids: Vec<String> = (0..nodes.len()).map(|i| i.to_string()).collect();
        format!(
            r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[{}]}}],
            "nodes":[{}],
            "meshes":[{{"name":"tri","primitives":[{{"attributes":{{"POSITION":0,"TEXCOORD_0":1}},"material":0}}]}}],
            "materials":[{{"name":"{material}","pbrMetallicRoughness":{{"baseColorFactor":[0.2,0.4,0.6,1]}}}}],
            "accessors":[
              {{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}},
              {{"bufferView":1,"componentType":5126,"count":3,"type":"VEC2"}}],
            "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":36}},{{"buffer":0,"byteOffset":36,"byteLength":24}}],
            "buffers":[{{"byteLength":60,"uri":"data:application/octet-stream;base64,{data}"}}]}}"#,
            node_ids.join(","),
            node_json.join(",")
        )
    }

    #[test]
    fn node_transforms_and_names_are_applied() {
        let json = gltf_json(
            &[
                ("seat", [0.0, 0.0, 5.0], 1.0),
                ("back", [2.0, 0.0, 0.0], -1.0),
            ],
            "oak",
        );
        let mesh = parse_gltf(json.as_bytes(), Path::new("mem.gltf")).unwrap();
        assert_eq!(mesh.triangles.len(), 2);
        assert_eq!(mesh.group_names, ["seat", "back"]);
        assert_eq!(mesh.material_names, ["oak"]);
        assert_eq!(mesh.material_info[0].diffuse, Some([0.2, 0.4, 0.6]));
        let [a, b, c] = mesh.triangles[0].map(|i| mesh.positions[i as usize]);
        assert_eq!(
            (a, b, c),
            (
                Vec3::new(0.0, 0.0, 5.0),
                Vec3::new(1.0, 0.0, 5.0),
                Vec3::new(0.0, 1.0, 5.0)
            )
        );
        // A mirroring node flips the winding back so the normal keeps facing +Z.
        let [a, b, c] = mesh.triangles[1].map(|i| mesh.positions[i as usize]);
        assert!((b - a).cross(c - a).z > 0.0);
        assert!(a.x == 2.0 && (b.x == 1.0 || c.x == 1.0));
        // glTF's v axis points down; ours points up.
        assert_eq!(mesh.corner_uvs[0].unwrap()[0], Vec2::new(0.0, 1.0));
    }

    #[test]
    fn broken_gltf_is_an_error() {
        assert!(parse_gltf(b"{ not json", Path::new("x.gltf")).is_err());
        assert!(parse_gltf(b"glTF\x02\x00\x00\x00\xff", Path::new("x.glb")).is_err());
        let json = gltf_json(&[("a", [0.0; 3], 1.0)], "m")
            .replace("\"byteLength\":60", "\"byteLength\":600");
        let err = parse_gltf(json.as_bytes(), Path::new("x.gltf")).unwrap_err();
        assert!(err.to_string().contains("x.gltf"), "{err}");
    }

    #[test]
    fn strips_and_fans_keep_orientation() {
        let strip = triangles(Mode::TriangleStrip, &[0, 1, 2, 3]);
        assert_eq!(strip, [[0, 1, 2], [2, 1, 3]]);
        let fan = triangles(Mode::TriangleFan, &[0, 1, 2, 3]);
        assert_eq!(fan, [[0, 1, 2], [0, 2, 3]]);
    }
}
