//! glTF 2.0 writer: `model.gltf` + `model.bin` with external textures, or one
//! self-contained `model.glb`, written by hand with serde_json (the `gltf`
//! crate only reads).
//!
//! Layout: one node, one mesh, one triangle primitive per part with its own
//! vertices (`POSITION` with min/max, `NORMAL`, `TANGENT`, `TEXCOORD_0`) and
//! `u32` indices; one metallic-roughness material per part (base colour,
//! packed roughness/metallic, normal map; double-sided, as the meshes are
//! rendered). Each accessor has its own buffer view, tightly packed, so no
//! `byteStride` is needed; every view starts on a 4-byte boundary. The part's
//! texture scale is baked into its UVs, with V flipped because glTF's UV
//! origin is the top-left corner of the image; samplers repeat. Units are
//! those of the normalised mesh (it fits the unit box), read by glTF as metres.

use std::path::Path;

use glam::{Vec2, Vec3, Vec4};
use serde_json::{Value, json};

use super::ExportError;
use super::parts::{gltf_uv, split_parts};
use super::textures::MapFiles;
use crate::geometry::Mesh;

const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const LINEAR: u32 = 9729;
const LINEAR_MIPMAP_LINEAR: u32 = 9987;
const REPEAT: u32 = 10497;
const TRIANGLES: u32 = 4;

const GLB_MAGIC: u32 = 0x4654_6C67;
const GLB_JSON: u32 = 0x4E4F_534A;
const GLB_BIN: u32 = 0x004E_4942;

/// What the writer needs to know of one part's material.
#[derive(Debug, Clone, Copy)]
pub struct GltfPart<'a> {
    /// The material name (the part name).
    pub name: &'a str,
    /// Texture repeats per UV unit, baked into the written UVs.
    pub uv_scale: f32,
    /// The part's textures, relative to the export folder.
    pub files: &'a MapFiles,
}

/// A built glTF asset: the JSON with external references, and the geometry buffer.
#[derive(Debug, Clone)]
pub struct GltfAsset {
    json: Value,
    bin: Vec<u8>,
    /// Image files relative to the export folder, by image index.
    images: Vec<String>,
}

/// The geometry buffer and its views as they are appended.
#[derive(Default)]
struct Buffer {
    bytes: Vec<u8>,
    views: Vec<Value>,
}

impl Buffer {
    /// Appends `data` as a new buffer view, 4-byte aligned; returns its index.
    fn view(&mut self, data: &[u8], target: Option<u32>) -> usize {
        while !self.bytes.len().is_multiple_of(4) {
            self.bytes.push(0);
        }
        let mut view =
            json!({ "buffer": 0, "byteOffset": self.bytes.len(), "byteLength": data.len() });
        if let Some(target) = target {
            view["target"] = json!(target);
        }
        self.bytes.extend_from_slice(data);
        self.views.push(view);
        self.views.len() - 1
    }
}

fn push_accessor(
    accessors: &mut Vec<Value>,
    view: usize,
    ty: &str,
    component: u32,
    count: usize,
) -> usize {
    accessors.push(json!({
        "bufferView": view, "componentType": component, "count": count, "type": ty,
    }));
    accessors.len() - 1
}

fn f32_bytes(values: impl IntoIterator<Item = f32>) -> Vec<u8> {
    values.into_iter().flat_map(f32::to_le_bytes).collect()
}

/// Builds the asset of `mesh` with one material per part (`parts` is aligned
/// with `mesh.parts`); `tangents` are the mesh's vertex tangents. Parts
/// without triangles are left out.
pub fn build_gltf(
    mesh: &Mesh,
    name: &str,
    parts: &[GltfPart<'_>],
    tangents: &[Vec4],
) -> Result<GltfAsset, ExportError> {
    if parts.len() != mesh.parts.len() || tangents.len() != mesh.vertex_count() {
        return Err(ExportError::Internal(format!(
            "{} materials and {} tangents for {} parts and {} vertices",
            parts.len(),
            tangents.len(),
            mesh.parts.len(),
            mesh.vertex_count()
        )));
    }
    let mut buffer = Buffer::default();
    let mut accessors: Vec<Value> = Vec::new();
    let mut primitives = Vec::new();
    let mut materials = Vec::new();
    let mut textures = Vec::new();
    let mut images: Vec<String> = Vec::new();
    let mut texture_of = |file: &str, images: &mut Vec<String>| {
        images.push(file.to_string());
        textures.push(json!({ "sampler": 0, "source": images.len() - 1 }));
        textures.len() - 1
    };
    for split in split_parts(mesh) {
        if split.triangles.is_empty() {
            continue;
        }
        let part = &parts[split.part];
        let verts: Vec<usize> = split.vertices.iter().map(|&v| v as usize).collect();
        let positions: Vec<Vec3> = verts.iter().map(|&v| mesh.positions[v]).collect();
        let (lo, hi) = positions.iter().fold(
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        );
        let normals = verts.iter().map(|&v| {
            let n = mesh.normals[v].normalize_or_zero();
            if n == Vec3::ZERO { Vec3::Y } else { n }
        });
        let uvs: Vec<Vec2> = verts
            .iter()
            .map(|&v| gltf_uv(mesh.uvs[v], part.uv_scale))
            .collect();
        let count = verts.len();
        let pos_view = buffer.view(
            &f32_bytes(positions.iter().flat_map(|p| p.to_array())),
            Some(ARRAY_BUFFER),
        );
        let position = push_accessor(&mut accessors, pos_view, "VEC3", FLOAT, count);
        // Exact f32 values as f64, so readers that parse JSON numbers as
        // doubles compare them equal to the buffer's floats.
        accessors[position]["min"] = json!(lo.to_array().map(f64::from));
        accessors[position]["max"] = json!(hi.to_array().map(f64::from));
        let normal_view = buffer.view(
            &f32_bytes(normals.flat_map(|n| n.to_array())),
            Some(ARRAY_BUFFER),
        );
        let normal = push_accessor(&mut accessors, normal_view, "VEC3", FLOAT, count);
        let tangent_view = buffer.view(
            &f32_bytes(verts.iter().flat_map(|&v| tangents[v].to_array())),
            Some(ARRAY_BUFFER),
        );
        let tangent = push_accessor(&mut accessors, tangent_view, "VEC4", FLOAT, count);
        let uv_view = buffer.view(
            &f32_bytes(uvs.iter().flat_map(|t| t.to_array())),
            Some(ARRAY_BUFFER),
        );
        let texcoord = push_accessor(&mut accessors, uv_view, "VEC2", FLOAT, count);
        let index_bytes: Vec<u8> = split
            .triangles
            .iter()
            .flatten()
            .flat_map(|i| i.to_le_bytes())
            .collect();
        let index_view = buffer.view(&index_bytes, Some(ELEMENT_ARRAY_BUFFER));
        let indices = push_accessor(
            &mut accessors,
            index_view,
            "SCALAR",
            UNSIGNED_INT,
            split.triangles.len() * 3,
        );

        let base = texture_of(&part.files.basecolor, &mut images);
        let mr = texture_of(&part.files.metallic_roughness, &mut images);
        let nrm = texture_of(&part.files.normal, &mut images);
        materials.push(json!({
            "name": part.name,
            "pbrMetallicRoughness": {
                "baseColorTexture": { "index": base },
                "metallicRoughnessTexture": { "index": mr },
                "metallicFactor": 1.0,
                "roughnessFactor": 1.0,
            },
            "normalTexture": { "index": nrm },
            "doubleSided": true,
        }));
        primitives.push(json!({
            "attributes": {
                "POSITION": position, "NORMAL": normal, "TANGENT": tangent, "TEXCOORD_0": texcoord,
            },
            "indices": indices,
            "material": materials.len() - 1,
            "mode": TRIANGLES,
        }));
    }
    if primitives.is_empty() {
        return Err(ExportError::EmptyMesh);
    }
    let json = json!({
        "asset": {
            "version": "2.0",
            "generator": concat!("texpro-flow ", env!("CARGO_PKG_VERSION")),
        },
        "scene": 0,
        "scenes": [{ "name": name, "nodes": [0] }],
        "nodes": [{ "name": name, "mesh": 0 }],
        "meshes": [{ "name": name, "primitives": primitives }],
        "materials": materials,
        "textures": textures,
        "samplers": [{
            "magFilter": LINEAR, "minFilter": LINEAR_MIPMAP_LINEAR, "wrapS": REPEAT, "wrapT": REPEAT,
        }],
        "images": [],
        "accessors": accessors,
        "bufferViews": buffer.views,
        "buffers": [{ "byteLength": buffer.bytes.len() }],
    });
    Ok(GltfAsset {
        json,
        bin: buffer.bytes,
        images,
    })
}

impl GltfAsset {
    /// The JSON document with the buffer in `<stem>.bin` and external images.
    pub fn gltf_json(&self, stem: &str) -> Value {
        let mut doc = self.json.clone();
        doc["buffers"][0]["uri"] = json!(format!("{stem}.bin"));
        doc["images"] = self
            .images
            .iter()
            .map(|uri| json!({ "uri": uri }))
            .collect();
        doc
    }

    /// Writes `<stem>.gltf` and `<stem>.bin` into `dir` (whose image files must
    /// exist already); returns the two file names.
    pub fn write_gltf(&self, dir: &Path, stem: &str) -> Result<Vec<String>, ExportError> {
        let text = serde_json::to_string_pretty(&self.gltf_json(stem))
            .map_err(|e| ExportError::Internal(e.to_string()))?;
        let names = vec![format!("{stem}.gltf"), format!("{stem}.bin")];
        write(&dir.join(&names[0]), text.as_bytes())?;
        write(&dir.join(&names[1]), &self.bin)?;
        Ok(names)
    }

    /// The bytes of a self-contained GLB, reading the images from `dir`.
    pub fn glb_bytes(&self, dir: &Path) -> Result<Vec<u8>, ExportError> {
        let mut doc = self.json.clone();
        let mut bin = self.bin.clone();
        let mut views = doc["bufferViews"].as_array().cloned().unwrap_or_default();
        let mut images = Vec::new();
        for file in &self.images {
            let path = dir.join(file);
            let bytes =
                std::fs::read(&path).map_err(|source| ExportError::Read { path, source })?;
            while !bin.len().is_multiple_of(4) {
                bin.push(0);
            }
            views.push(json!({ "buffer": 0, "byteOffset": bin.len(), "byteLength": bytes.len() }));
            bin.extend_from_slice(&bytes);
            images.push(json!({ "bufferView": views.len() - 1, "mimeType": "image/png" }));
        }
        while !bin.len().is_multiple_of(4) {
            bin.push(0);
        }
        doc["bufferViews"] = Value::Array(views);
        doc["images"] = Value::Array(images);
        doc["buffers"] = json!([{ "byteLength": bin.len() }]);
        let mut text =
            serde_json::to_vec(&doc).map_err(|e| ExportError::Internal(e.to_string()))?;
        while !text.len().is_multiple_of(4) {
            text.push(b' ');
        }
        let total = 12 + 8 + text.len() + 8 + bin.len();
        let length = u32::try_from(total)
            .map_err(|_| ExportError::Internal(format!("a GLB of {total} bytes exceeds 4 GiB")))?;
        let mut out = Vec::with_capacity(total);
        for word in [GLB_MAGIC, 2, length, text.len() as u32, GLB_JSON] {
            out.extend_from_slice(&word.to_le_bytes());
        }
        out.extend_from_slice(&text);
        for word in [bin.len() as u32, GLB_BIN] {
            out.extend_from_slice(&word.to_le_bytes());
        }
        out.extend_from_slice(&bin);
        Ok(out)
    }

    /// Writes `<stem>.glb` into `dir`; returns its file name.
    pub fn write_glb(&self, dir: &Path, stem: &str) -> Result<String, ExportError> {
        let name = format!("{stem}.glb");
        write(&dir.join(&name), &self.glb_bytes(dir)?)?;
        Ok(name)
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), ExportError> {
    std::fs::write(path, bytes).map_err(|source| ExportError::Write {
        path: path.to_path_buf(),
        source,
    })
}
