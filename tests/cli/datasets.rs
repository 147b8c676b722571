//! Dataset fixtures in the real layouts of 3D-FUTURE, 3DCoMPaT++ and
//! Objaverse (and a Sweet Home 3D `.sh3f`), built from the Blend Swap
//! furniture in `shared/data/sweethome3d/`, each read through its adapter and
//! through the CLI; and every shipped dataset workflow validated against them
//! with the services swapped for the offline ones.
//!
//! The layouts (see the adapters' module docs for what was checked):
//! - 3D-FUTURE: `<root>/model_info.json` (an array of `{model_id,
//!   super-category, category, style, theme, material}`, `null` allowed) and
//!   `<root>/<model_id>/{raw_model.obj, normalized_model.obj, model.mtl}`
//!   plus the textures the MTL names;
//! - 3DCoMPaT++: `3DCoMPaT_ZIP.zip` with `models/<XX_YYY>.gltf` (XX: hex
//!   class index into `metadata/classes.json`, 42 classes), one glTF node per
//!   part named by the part, embedded or external buffers, per-part
//!   placeholder images; `pm_map_fine.json` with lists of categories. The
//!   original release: `raw_models.zip` with `<36-character id>.glb`, 43
//!   classes, `labels.json` and `part_material_map.json` (strings);
//! - Objaverse: `glbs/000-023/<uid>.glb` and `annotations.json` =
//!   `uid -> {uid, name, tags: [{name, slug}], categories: [{name, slug}], ...}`.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::support::{Project, Run, sweethome3d as furniture};

/// The OBJ of a furniture model, e.g. `table` -> `.../table/table.obj`.
fn obj_of(model: &str) -> PathBuf {
    furniture().join(model).join(format!("{model}.obj"))
}

// ---------------------------------------------------------------- 3D-FUTURE

/// The OBJ text with every `v` line moved and scaled by `f`.
fn map_vertices(text: &str, f: impl Fn([f64; 3]) -> [f64; 3]) -> String {
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        let mut words = line.split_whitespace();
        if words.next() == Some("v") {
            let v: Vec<f64> = words.take(3).map(|w| w.parse().unwrap()).collect();
            let [x, y, z] = f([v[0], v[1], v[2]]);
            out.push_str(&format!("v {x:.6} {y:.6} {z:.6}\n"));
        } else if line.starts_with("mtllib ") {
            out.push_str("mtllib model.mtl\n");
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

/// Bounds of the `v` lines of an OBJ.
fn obj_bounds(text: &str) -> ([f64; 3], [f64; 3]) {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for line in text.lines().filter(|l| l.starts_with("v ")) {
        for (k, w) in line.split_whitespace().skip(1).take(3).enumerate() {
            let x: f64 = w.parse().unwrap();
            lo[k] = lo[k].min(x);
            hi[k] = hi[k].max(x);
        }
    }
    (lo, hi)
}

/// A furniture OBJ rewritten the way 3D-FUTURE's OBJs are: no `o` names,
/// unnamed `g solid_NNN` groups where the source switched material, and one
/// shared `usemtl wire_RRRGGGBBB` (the appearance is in `texture.png`).
fn future_style(text: &str) -> String {
    let mut out = String::new();
    let mut groups: Vec<String> = Vec::new();
    let mut wire = false;
    for line in text.lines() {
        if line.starts_with("o ") || line.starts_with("g ") {
            continue;
        }
        if let Some(material) = line.strip_prefix("usemtl ") {
            let k = groups
                .iter()
                .position(|g| g == material)
                .unwrap_or_else(|| {
                    groups.push(material.to_string());
                    groups.len() - 1
                });
            out.push_str(&format!("g solid_{:03}\n", k + 1));
            if !wire {
                out.push_str("usemtl wire_153228184\n");
                wire = true;
            }
            continue;
        }
        out.push_str(line);
        out.push('\n');
    }
    out
}

/// One 3D-FUTURE model folder from a furniture OBJ: `raw_model.obj` in the
/// source units, `normalized_model.obj` centred in a unit box (as the
/// released normalised models are), `model.mtl` and its textures. With
/// `future_obj`, the OBJs are in 3D-FUTURE's own style ([`future_style`]) and
/// the MTL names one `wire_` material whose `map_Kd` is `texture.png`.
fn future_model(root: &Path, id: &str, model: &str, future_obj: bool) {
    let dir = root.join(id);
    std::fs::create_dir_all(&dir).unwrap();
    let mut text = std::fs::read_to_string(obj_of(model)).unwrap();
    if future_obj {
        text = future_style(&text);
    }
    std::fs::write(dir.join("raw_model.obj"), map_vertices(&text, |v| v)).unwrap();
    let (lo, hi) = obj_bounds(&text);
    let centre: Vec<f64> = (0..3).map(|k| 0.5 * (lo[k] + hi[k])).collect();
    let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
    let normalized = map_vertices(&text, |v| [0, 1, 2].map(|k| (v[k] - centre[k]) / extent));
    std::fs::write(dir.join("normalized_model.obj"), normalized).unwrap();
    let mtl_name = format!("{model}.mtl");
    let mtl = std::fs::read_to_string(furniture().join(model).join(&mtl_name)).unwrap();
    let mut textures = Vec::new();
    for line in mtl.lines() {
        if let Some(texture) = line.trim().strip_prefix("map_Kd ") {
            textures.push(texture.trim().to_string());
        }
    }
    if future_obj {
        std::fs::copy(
            furniture().join(model).join(&textures[0]),
            dir.join("texture.png"),
        )
        .unwrap();
        std::fs::write(
            dir.join("model.mtl"),
            "newmtl wire_153228184\nKa 0.6 0.89 0.72\nKd 0.6 0.89 0.72\nmap_Kd texture.png\n",
        )
        .unwrap();
        return;
    }
    for texture in textures {
        std::fs::copy(furniture().join(model).join(&texture), dir.join(&texture)).unwrap();
    }
    std::fs::write(dir.join("model.mtl"), mtl).unwrap();
}

/// A 3D-FUTURE folder with three models (the chair in 3D-FUTURE's own OBJ
/// style, with a compound category and the `Others` material; the table with
/// a `null` theme) and a record whose folder is missing.
fn future_fixture(root: &Path) {
    future_model(
        root,
        "0a1b2c3d-chair-4e5f-8a9b-000000000001",
        "chairWithCushion",
        true,
    );
    future_model(
        root,
        "0a1b2c3d-table-4e5f-8a9b-000000000002",
        "table",
        false,
    );
    future_model(
        root,
        "0a1b2c3d-lamp0-4e5f-8a9b-000000000003",
        "lamp2",
        false,
    );
    let info = json!([
        {"model_id": "0a1b2c3d-chair-4e5f-8a9b-000000000001", "style": "Modern", "theme": "Texture Mark",
         "material": "Others", "category": "Lounge Chair / Cafe Chair / Office Chair", "super-category": "Chair"},
        {"model_id": "0a1b2c3d-table-4e5f-8a9b-000000000002", "style": "Nordic", "theme": null,
         "material": "Wood", "category": "Dining Table", "super-category": "Table"},
        {"model_id": "0a1b2c3d-lamp0-4e5f-8a9b-000000000003", "style": "Industrial", "theme": "Smooth Net",
         "material": "Metal", "category": "Floor Lamp", "super-category": "Lighting"},
        {"model_id": "0a1b2c3d-gone0-4e5f-8a9b-000000000004", "style": null, "theme": null,
         "material": null, "category": "Wardrobe", "super-category": "Cabinet/Shelf/Desk"},
    ]);
    std::fs::write(root.join("model_info.json"), info.to_string()).unwrap();
}

// ---------------------------------------------------------------- GLB files

/// One glTF primitive: positions in metres, UVs if any, triangle indices.
struct Primitive {
    material: usize,
    positions: Vec<[f32; 3]>,
    uvs: Option<Vec<[f32; 2]>>,
    indices: Vec<u32>,
}

/// A node with its mesh, both named `name`.
struct Node {
    name: String,
    primitives: Vec<Primitive>,
}

/// The OBJ's triangles grouped by `usemtl` material: `(material name, primitive)`.
fn obj_by_material(path: &Path) -> Vec<(String, Primitive)> {
    let (models, materials) = tobj::load_obj(path, &tobj::GPU_LOAD_OPTIONS).unwrap();
    let materials = materials.unwrap();
    let mut groups: BTreeMap<String, Primitive> = BTreeMap::new();
    for model in &models {
        let mesh = &model.mesh;
        let name = mesh
            .material_id
            .map_or("default".to_string(), |m| materials[m].name.clone());
        let group = groups.entry(name).or_insert_with(|| Primitive {
            material: 0,
            positions: Vec::new(),
            uvs: Some(Vec::new()),
            indices: Vec::new(),
        });
        let base = group.positions.len() as u32;
        let count = mesh.positions.len() / 3;
        // Sweet Home 3D models are in centimetres; glTF is in metres.
        group.positions.extend(
            mesh.positions
                .chunks(3)
                .map(|p| [p[0] * 0.01, p[1] * 0.01, p[2] * 0.01]),
        );
        if mesh.texcoords.len() == 2 * count {
            if let Some(uvs) = &mut group.uvs {
                // glTF's V runs downwards.
                uvs.extend(mesh.texcoords.chunks(2).map(|t| [t[0], 1.0 - t[1]]));
            }
        } else {
            group.uvs = None;
        }
        group.indices.extend(mesh.indices.iter().map(|i| i + base));
    }
    groups.into_iter().collect()
}

/// A glTF document with one node and mesh per `Node`, materials named
/// `materials` (`None`: unnamed), and its one binary buffer (no `uri` yet).
fn gltf_document(nodes: &[Node], materials: &[Option<&str>]) -> (Value, Vec<u8>) {
    let mut bin: Vec<u8> = Vec::new();
    let mut views = Vec::new();
    let mut accessors = Vec::new();
    let mut push = |bytes: Vec<u8>,
                    ty: &str,
                    component: u32,
                    count: usize,
                    bounds: Option<Value>| {
        while !bin.len().is_multiple_of(4) {
            bin.push(0);
        }
        views.push(json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": bytes.len()}));
        bin.extend_from_slice(&bytes);
        let mut accessor = json!({"bufferView": views.len() - 1, "componentType": component, "count": count, "type": ty});
        if let Some(Value::Array(b)) = bounds {
            accessor["min"] = b[0].clone();
            accessor["max"] = b[1].clone();
        }
        accessors.push(accessor);
        accessors.len() - 1
    };
    let f32s = |values: &mut dyn Iterator<Item = f32>| -> Vec<u8> {
        values.flat_map(f32::to_le_bytes).collect()
    };
    let mut meshes = Vec::new();
    for node in nodes {
        let mut primitives = Vec::new();
        for p in &node.primitives {
            let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
            for v in &p.positions {
                for k in 0..3 {
                    lo[k] = lo[k].min(v[k]);
                    hi[k] = hi[k].max(v[k]);
                }
            }
            let position = push(
                f32s(&mut p.positions.iter().flatten().copied()),
                "VEC3",
                5126,
                p.positions.len(),
                Some(json!([lo, hi])),
            );
            let mut attributes = json!({"POSITION": position});
            if let Some(uvs) = &p.uvs {
                attributes["TEXCOORD_0"] = json!(push(
                    f32s(&mut uvs.iter().flatten().copied()),
                    "VEC2",
                    5126,
                    uvs.len(),
                    None
                ));
            }
            let indices = push(
                p.indices.iter().flat_map(|i| i.to_le_bytes()).collect(),
                "SCALAR",
                5125,
                p.indices.len(),
                None,
            );
            primitives.push(json!({"attributes": attributes, "indices": indices, "material": p.material, "mode": 4}));
        }
        meshes.push(json!({"name": node.name, "primitives": primitives}));
    }
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let doc = json!({
        "asset": {"version": "2.0", "generator": "texpro-flow test fixture"},
        "scene": 0,
        "scenes": [{"nodes": (0..nodes.len()).collect::<Vec<_>>()}],
        "nodes": nodes.iter().enumerate().map(|(i, n)| json!({"name": n.name, "mesh": i})).collect::<Vec<_>>(),
        "meshes": meshes,
        "materials": materials.iter().map(|m| m.map_or_else(|| json!({}), |m| json!({"name": m}))).collect::<Vec<_>>(),
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": bin.len()}],
    });
    (doc, bin)
}

/// Writes a GLB: one node and mesh per `Node`, materials named `materials`.
fn write_glb(path: &Path, nodes: &[Node], materials: &[&str]) {
    let named: Vec<Option<&str>> = materials.iter().map(|m| Some(*m)).collect();
    let (doc, bin) = gltf_document(nodes, &named);
    let mut text = serde_json::to_vec(&doc).unwrap();
    while !text.len().is_multiple_of(4) {
        text.push(b' ');
    }
    let total = 12 + 8 + text.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    for word in [
        0x4654_6C67u32,
        2,
        total as u32,
        text.len() as u32,
        0x4E4F_534A,
    ] {
        out.extend_from_slice(&word.to_le_bytes());
    }
    out.extend_from_slice(&text);
    for word in [bin.len() as u32, 0x004E_4942] {
        out.extend_from_slice(&word.to_le_bytes());
    }
    out.extend_from_slice(&bin);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, out).unwrap();
}

// ---------------------------------------------------------------- 3DCoMPaT

/// 3DCoMPaT++'s `metadata/classes.json` (its 42 classes, in order).
const COMPAT_CLASSES: [&str; 42] = [
    "airplane",
    "bag",
    "basket",
    "bbq_grill",
    "bed",
    "bench",
    "bicycle",
    "bird_house",
    "boat",
    "cabinet",
    "candle_holder",
    "car",
    "chair",
    "clock",
    "coat_rack",
    "curtain",
    "dishwasher",
    "dresser",
    "fan",
    "faucet",
    "garbage_bin",
    "gazebo",
    "jug",
    "ladder",
    "lamp",
    "love_seat",
    "ottoman",
    "parasol",
    "planter",
    "shelf",
    "shower",
    "sinks",
    "skateboard",
    "sofa",
    "sports_table",
    "stool",
    "sun_lounger",
    "table",
    "toilet",
    "tray",
    "trolley",
    "vase",
];

/// The original 3DCoMPaT's `metadata/classes.json` (43 classes, spaced names, with `rug`).
const COMPAT_V1_CLASSES: [&str; 43] = [
    "airplane",
    "bags",
    "basket",
    "bbq grill",
    "bed",
    "bench",
    "bicycle",
    "bird house",
    "boat",
    "cabinet",
    "candle holder",
    "car",
    "chair",
    "clock",
    "coat racks",
    "curtains",
    "dishwasher",
    "dresser",
    "fans",
    "faucets",
    "garbage bin",
    "gazebos",
    "jug",
    "ladder",
    "lamp",
    "love seat",
    "ottoman",
    "parasol",
    "planter",
    "rug",
    "shelf",
    "shower",
    "sinks",
    "skateboard",
    "sofa",
    "sports table",
    "stool",
    "sun loungers",
    "table",
    "toilet",
    "tray",
    "trolley",
    "vase",
];

/// A 3DCoMPaT shape's nodes: the furniture's materials renamed to part
/// names, one node per part, each part on its own unnamed material (whose
/// texture the release's loader swaps per style).
fn compat_nodes(model: &str, parts: &[(&str, &str)]) -> Vec<Node> {
    obj_by_material(&obj_of(model))
        .into_iter()
        .enumerate()
        .map(|(k, (material, mut primitive))| {
            let name = parts
                .iter()
                .find(|(m, _)| *m == material)
                .map(|(_, p)| p.to_string())
                .unwrap_or_else(|| panic!("no part name for material `{material}`"));
            primitive.material = k;
            Node {
                name,
                primitives: vec![primitive],
            }
        })
        .collect()
}

/// A 3DCoMPaT++ `models/<id>.gltf`: JSON with the buffer embedded as a
/// `data:` URI, or (`external`) in `<id>.bin` beside it; one placeholder image
/// per part, named by the part (what `utils3D/gltf.py` rewrites per style).
/// Returns the files written, relative to `dir`.
fn write_compat_gltf(dir: &Path, id: &str, nodes: &[Node], external: bool) -> Vec<String> {
    use base64::Engine as _;
    let unnamed = vec![None; nodes.len()];
    let (mut doc, bin) = gltf_document(nodes, &unnamed);
    let mut written = vec![format!("{id}.gltf")];
    if external {
        doc["buffers"][0]["uri"] = json!(format!("{id}.bin"));
        std::fs::write(dir.join(format!("{id}.bin")), &bin).unwrap();
        written.push(format!("{id}.bin"));
    } else {
        doc["buffers"][0]["uri"] = json!(format!(
            "data:application/octet-stream;base64,{}",
            base64::engine::general_purpose::STANDARD.encode(&bin)
        ));
    }
    doc["images"] = json!(
        nodes
            .iter()
            .map(|n| json!({"name": n.name, "uri": "albedo"}))
            .collect::<Vec<_>>()
    );
    doc["textures"] = json!(
        (0..nodes.len())
            .map(|i| json!({"source": i}))
            .collect::<Vec<_>>()
    );
    doc["materials"] = json!(
        (0..nodes.len())
            .map(|i| json!({"pbrMetallicRoughness": {"baseColorTexture": {"index": i}}}))
            .collect::<Vec<_>>()
    );
    std::fs::write(
        dir.join(format!("{id}.gltf")),
        serde_json::to_vec_pretty(&doc).unwrap(),
    )
    .unwrap();
    written
}

/// Writes a zip of `files` (paths relative to `dir`, stored under the same names).
fn write_zip(path: &Path, dir: &Path, files: &[String]) {
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for file in files {
        zip.start_file(file.as_str(), options).unwrap();
        zip.write_all(&std::fs::read(dir.join(file)).unwrap())
            .unwrap();
    }
    zip.finish().unwrap();
}

/// The chair's parts (fine 3DCoMPaT++ names) by the furniture's materials.
const CHAIR_PARTS: [(&str, &str); 3] = [
    ("BlackPlastic", "glides"),
    ("ChairWood", "frame"),
    ("Cloth", "seat_cushion"),
];
const TABLE_PARTS: [(&str, &str); 2] = [("TableTop", "top"), ("TableFeet", "leg")];

/// 3DCoMPaT++ as distributed: `3DCoMPaT_ZIP.zip` holding `models/0c_01a.gltf`
/// (a chair, class 0x0c; buffer embedded), `models/25_003.gltf` (a table,
/// class 0x25; buffer in `models/25_003.bin`), `models/stray.gltf` (no class)
/// and `textures_map.json`; the same tree unzipped in `<root>/unzipped`; and
/// the repository's `metadata/` with the 42 classes and `pm_map_fine.json` /
/// `pm_map_coarse.json` (lists of material categories). Returns
/// `(zip, unzipped models folder, metadata)`.
fn compat_v2_fixture(root: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let tree = root.join("unzipped");
    let models = tree.join("models");
    std::fs::create_dir_all(&models).unwrap();
    let mut files = Vec::new();
    for (id, model, parts, external) in [
        ("0c_01a", "chairWithCushion", &CHAIR_PARTS[..], false),
        ("25_003", "table", &TABLE_PARTS[..], true),
        ("stray", "table", &TABLE_PARTS[..], false),
    ] {
        for file in write_compat_gltf(&models, id, &compat_nodes(model, parts), external) {
            files.push(format!("models/{file}"));
        }
    }
    std::fs::write(
        tree.join("textures_map.json"),
        json!({"placeholder": {"albedo": ["textures/placeholder/albedo.png", ".png"]}}).to_string(),
    )
    .unwrap();
    files.push("textures_map.json".into());
    let zip = root.join("3DCoMPaT_ZIP.zip");
    write_zip(&zip, &tree, &files);

    let metadata = root.join("metadata");
    std::fs::create_dir_all(&metadata).unwrap();
    std::fs::write(
        metadata.join("classes.json"),
        serde_json::to_string_pretty(&json!(COMPAT_CLASSES.to_vec())).unwrap(),
    )
    .unwrap();
    let fine = json!({
        "0c_01a": {"glides": ["plastic"], "frame": ["wood", "metal"], "seat_cushion": ["fabric", "leather"]},
        "25_003": {"top": ["wood", "marble"], "leg": ["metal"]},
    });
    std::fs::write(
        metadata.join("pm_map_fine.json"),
        serde_json::to_string_pretty(&fine).unwrap(),
    )
    .unwrap();
    let coarse = json!({
        "0c_01a": {"leg": ["plastic", "wood", "metal"], "seat": ["fabric", "leather"]},
        "25_003": {"top": ["wood", "marble"], "leg": ["metal"]},
    });
    std::fs::write(
        metadata.join("pm_map_coarse.json"),
        serde_json::to_string_pretty(&coarse).unwrap(),
    )
    .unwrap();
    (zip, models, metadata)
}

const COMPAT_V1_ID: &str = "deadb33f-0000-4a4a-b33f-0123456789ab";

/// The original 3DCoMPaT: `raw_models.zip` with `<36-character id>.glb` at its
/// root (a lamp, class 24 in `labels.json`), the same GLB unzipped in
/// `<root>/raw_models`, and `metadata/` with the 43 classes, `labels.json`
/// and `part_material_map.json` (one category string per part). Returns
/// `(zip, folder, metadata)`.
fn compat_v1_fixture(root: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let folder = root.join("raw_models");
    let glb = format!("{COMPAT_V1_ID}.glb");
    let mut nodes = compat_nodes(
        "lamp2",
        &[("Chandelier", "base"), ("Lamp", "shade"), ("Glass", "bulb")],
    );
    for node in &mut nodes {
        for primitive in &mut node.primitives {
            primitive.material = 0;
        }
    }
    write_glb(&folder.join(&glb), &nodes, &["placeholder"]);
    let zip = root.join("raw_models.zip");
    write_zip(&zip, &folder, &[glb]);
    let metadata = root.join("metadata");
    std::fs::create_dir_all(&metadata).unwrap();
    std::fs::write(
        metadata.join("classes.json"),
        json!(COMPAT_V1_CLASSES.to_vec()).to_string(),
    )
    .unwrap();
    std::fs::write(
        metadata.join("labels.json"),
        json!({ COMPAT_V1_ID: 24 }).to_string(),
    )
    .unwrap();
    std::fs::write(
        metadata.join("part_material_map.json"),
        json!({ COMPAT_V1_ID: {"base": "metal", "shade": "fabric", "bulb": "glass"} }).to_string(),
    )
    .unwrap();
    (zip, folder, metadata)
}

// ---------------------------------------------------------------- Objaverse

const UID_ARMCHAIR: &str = "8476c4170df24cf5bbe6967222d1a42d";
const UID_DESK: &str = "0d3a7b6e2f1c4a8e9b5d6c7f8e9a0b1c";

/// Objaverse: two objects in the downloader's `glbs/<000-NNN>/<uid>.glb`
/// layout, one mesh each with a primitive per material; the annotations name
/// only the armchair.
fn objaverse_fixture(root: &Path) -> PathBuf {
    for (uid, model) in [(UID_ARMCHAIR, "winchesterArmchair"), (UID_DESK, "lbDesk")] {
        let groups = obj_by_material(&obj_of(model));
        let names: Vec<String> = groups.iter().map(|(m, _)| m.clone()).collect();
        let primitives = groups
            .into_iter()
            .enumerate()
            .map(|(k, (_, mut p))| {
                p.material = k;
                p
            })
            .collect();
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        write_glb(
            &root.join("glbs/000-023").join(format!("{uid}.glb")),
            &[Node {
                name: "Sketchfab_model".into(),
                primitives,
            }],
            &names,
        );
    }
    let annotations = root.join("annotations.json");
    let doc = json!({
        UID_ARMCHAIR: {
            "uri": format!("https://api.sketchfab.com/v3/models/{UID_ARMCHAIR}"),
            "uid": UID_ARMCHAIR,
            "name": "Winchester Armchair",
            "viewCount": 311,
            "tags": [{"name": "leather", "slug": "leather"}, {"name": "chesterfield", "slug": "chesterfield"}],
            "categories": [{"name": "Furniture & Home", "slug": "furniture-home"}],
            "license": "by",
        }
    });
    std::fs::write(&annotations, doc.to_string()).unwrap();
    annotations
}

// ---------------------------------------------------------------- Sweet Home 3D

/// A `.sh3f` with the table and the lamp and the catalogue
/// `tests/fixtures/PluginFurnitureCatalog.properties`: the real
/// `BlendSwap-CC-0.sh3f` entries (`id#134`, `id#121`, renumbered 1 and 2), in
/// the real files' encoding, ISO-8859-1 (the `©` of the license line is the
/// byte 0xA9, as in `KatorLegaz.sh3f`), with CRLF line ends, a `\u20ac`
/// escape and a real `modelRotation` (BlendSwap-CC-0's `#65`) on the table
/// (also the library of `real_protocols`).
pub fn sweethome3d_fixture(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join("BlendSwap-CC-0.sh3f");
    let mut zip = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file("PluginFurnitureCatalog.properties", options)
        .unwrap();
    let catalogue = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/PluginFurnitureCatalog.properties"),
    )
    .unwrap();
    zip.write_all(&catalogue).unwrap();
    for model in ["table", "lamp2"] {
        for entry in std::fs::read_dir(furniture().join(model))
            .unwrap()
            .flatten()
        {
            zip.start_file(
                format!("{model}/{}", entry.file_name().to_string_lossy()),
                options,
            )
            .unwrap();
            zip.write_all(&std::fs::read(entry.path()).unwrap())
                .unwrap();
        }
    }
    zip.finish().unwrap();
    path
}

// ---------------------------------------------------------------- helpers

fn load(table: Value, cache: &Path) -> texpro_flow::dataset::Items {
    texpro_flow::dataset::load(&table, cache).unwrap()
}

fn field<'a>(item: &'a texpro_flow::dataset::Item, name: &str) -> &'a str {
    item.fields
        .get(name)
        .and_then(Value::as_str)
        .unwrap_or_else(|| panic!("item `{}` has no text field `{name}`", item.id))
}

/// A workflow over `dataset` with `mesh.load` (params `load`), a small
/// `views.select` and a `command` stage that writes the item's `object` and
/// `prompt` fields, as the agent and diffusion stages read them.
fn small_workflow(project: &Project, dataset: &str, load: &str) {
    project.file(
        "wf.toml",
        &format!(
            r#"[workflow]
name = "fixture"
[dataset]
{dataset}
[stage.load]
kind = "mesh.load"
params = {{ {load} }}
[stage.views]
kind = "views.select"
inputs = {{ mesh = "load.mesh" }}
params = {{ elevations = [15.0], azimuths = 4, resolution = 96, threshold = 20 }}
[stage.fields]
kind = "command"
params = {{ argv = ["sh", "-c", "printf '%s\n%s\n' \"$1\" \"$2\" > \"$3\"", "sh", "{{item.object}}", "{{item.prompt}}", "{{output.fields}}"], outputs = ["fields"] }}
"#
        ),
    );
}

/// Runs the small workflow and returns, per item, its part names (from
/// `load`'s summary), its number of selected views and its fields text. The
/// only failures allowed are the dataset records named in `bad_records`.
fn run_small(
    project: &Project,
    bad_records: &[&str],
) -> BTreeMap<String, (Vec<String>, usize, String)> {
    let run = project.run(&["run", "wf.toml", "--json", "-j", "2"]);
    let summary = run.summary();
    let failed: Vec<(&str, &str)> = summary["failures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["item"].as_str().unwrap(), f["stage"].as_str().unwrap()))
        .collect();
    let expected: Vec<(&str, &str)> = bad_records.iter().map(|r| (*r, "dataset")).collect();
    assert_eq!(failed, expected, "{}", run.stderr());
    assert_eq!(run.code(), i32::from(!bad_records.is_empty()));
    let mut out = BTreeMap::new();
    let plan = project.run(&["plan", "wf.toml", "--json"]).success();
    let steps: Value = serde_json::from_str(plan.stdout().trim()).unwrap();
    let items: std::collections::BTreeSet<String> = steps["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["item"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        steps["cached"],
        steps["steps"].as_array().unwrap().len(),
        "rerun is cached"
    );
    for item in items {
        let show = |stage: &str| -> Value {
            let run = project
                .run(&[
                    "show", "wf.toml", "--item", &item, "--stage", stage, "--json",
                ])
                .success();
            serde_json::from_str(run.stdout().trim()).unwrap()
        };
        let read = |value: &Value| std::fs::read_to_string(value.as_str().unwrap()).unwrap();
        let summary: Value =
            serde_json::from_str(&read(&show("load")["outputs"]["summary"])).unwrap();
        let mut parts: Vec<String> = summary["parts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["name"].as_str().unwrap().to_string())
            .collect();
        parts.sort();
        let selection: Value =
            serde_json::from_str(&read(&show("views")["outputs"]["selection"])).unwrap();
        let views = selection["views"].as_array().map_or(0, Vec::len);
        let fields = read(&show("fields")["outputs"]["fields"]);
        out.insert(item, (parts, views, fields));
    }
    out
}

fn sorted(names: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    v.sort();
    v
}

// ---------------------------------------------------------------- tests

#[test]
fn threedfuture_fixture_loads_through_its_adapter_and_the_cli() {
    let project = Project::new();
    let root = project.path("3D-FUTURE-model");
    future_fixture(&root);

    let items = load(
        json!({"kind": "3dfuture", "root": root, "prompt": "a {style} {category}, {material}, {theme}"}),
        &project.path("cache"),
    );
    let ids: Vec<&str> = items.items.iter().map(|i| i.id.as_str()).collect();
    assert_eq!(
        ids,
        [
            "0a1b2c3d-chair-4e5f-8a9b-000000000001",
            "0a1b2c3d-table-4e5f-8a9b-000000000002",
            "0a1b2c3d-lamp0-4e5f-8a9b-000000000003"
        ]
    );
    assert_eq!(items.problems.len(), 1);
    assert_eq!(
        items.problems[0].item,
        "0a1b2c3d-gone0-4e5f-8a9b-000000000004"
    );
    assert!(items.problems[0].message.contains("normalized_model.obj"));
    let chair = &items.items[0];
    assert_eq!(
        field(chair, "category"),
        "Lounge Chair / Cafe Chair / Office Chair"
    );
    assert_eq!(field(chair, "category_name"), "Lounge Chair");
    assert_eq!(field(chair, "object"), "lounge chair");
    assert_eq!(field(chair, "material"), "", "`Others` is no material");
    let table = &items.items[1];
    assert_eq!(field(table, "object"), "dining table");
    assert_eq!(field(table, "super_category"), "Table");
    assert_eq!(field(table, "theme"), "", "a null theme is empty");
    assert_eq!(field(table, "prompt"), "a Nordic Dining Table, Wood");
    assert_eq!(
        field(table, "mesh"),
        "0a1b2c3d-table-4e5f-8a9b-000000000002/normalized_model.obj"
    );
    let raw = load(
        json!({"kind": "3dfuture", "root": root, "mesh_file": "raw_model.obj", "categories": ["floor lamp"]}),
        &project.path("cache"),
    );
    assert_eq!(raw.items.len(), 1);
    assert_eq!(
        field(&raw.items[0], "mesh"),
        "0a1b2c3d-lamp0-4e5f-8a9b-000000000003/raw_model.obj"
    );
    assert_eq!(
        field(&raw.items[0], "prompt"),
        "a Industrial Floor Lamp, Metal, photorealistic",
        "the default template"
    );

    small_workflow(
        &project,
        &format!(
            "kind = \"3dfuture\"\nroot = \"{}\"\nids = [\"0a1b2c3d-chair-4e5f-8a9b-000000000001\", \"0a1b2c3d-table-4e5f-8a9b-000000000002\"]",
            root.display()
        ),
        "",
    );
    let seen = run_small(&project, &["0a1b2c3d-gone0-4e5f-8a9b-000000000004"]);
    let (parts, views, fields) = &seen["0a1b2c3d-chair-4e5f-8a9b-000000000001"];
    assert_eq!(
        parts,
        &sorted(&["solid_001", "solid_002", "solid_003"]),
        "one shared `wire_` material: the groups are the parts"
    );
    assert!(*views >= 1);
    assert_eq!(
        fields,
        "lounge chair\na Modern Lounge Chair, photorealistic\n"
    );
    let (parts, _, _) = &seen["0a1b2c3d-table-4e5f-8a9b-000000000002"];
    assert_eq!(parts, &sorted(&["TableFeet", "TableTop"]));
}

/// The chair's and the table's truth, as `pm_map_fine.json` lists it.
fn v2_choices() -> (Value, Value) {
    (
        json!({"glides": ["plastic"], "frame": ["wood", "metal"], "seat_cushion": ["fabric", "leather"]}),
        json!({"top": ["wood", "marble"], "leg": ["metal"]}),
    )
}

#[test]
fn threedcompat_v2_reads_gltf_shapes_from_the_folder_and_the_zip() {
    let project = Project::new();
    let root = project.path("3DCoMPaT");
    let (zip, models, metadata) = compat_v2_fixture(&root);
    let (chair_truth, table_truth) = v2_choices();

    for shapes in [&models, &zip] {
        let items = load(
            json!({"kind": "3dcompat", "root": shapes, "metadata": metadata}),
            &project.path("cache"),
        );
        let ids: Vec<&str> = items.items.iter().map(|i| i.id.as_str()).collect();
        assert_eq!(ids, ["0c_01a", "25_003"], "{}", shapes.display());
        let categories: Vec<&str> = items.items.iter().map(|i| field(i, "category")).collect();
        assert_eq!(categories, ["chair", "table"]);
        let chair = &items.items[0];
        assert_eq!(field(chair, "release"), "3DCoMPaT++");
        assert_eq!(chair.fields["part_category_choices"], chair_truth);
        assert_eq!(
            chair.fields["part_categories"],
            json!({"glides": "plastic", "frame": "wood", "seat_cushion": "fabric"}),
            "the first listed category of each part"
        );
        assert_eq!(items.items[1].fields["part_category_choices"], table_truth);
        assert_eq!(field(&items.items[1], "prompt"), "a table, photorealistic");
        assert_eq!(items.problems.len(), 1, "{:?}", items.problems);
        assert!(
            items.problems[0]
                .message
                .contains("no class for shape `stray`"),
            "{:?}",
            items.problems
        );
        let table = items.items[1].path_field("mesh").unwrap();
        assert!(table.is_file() && table.with_extension("bin").is_file());
        if shapes == &zip {
            assert!(
                table.starts_with(project.path("cache")),
                "extracted into the cache"
            );
        }
    }
    // From the zip, only the selected shapes are extracted.
    let items = load(
        json!({"kind": "3dcompat", "root": zip, "metadata": metadata, "ids": ["0c_01a"], "allow_outside_root": false}),
        &project.path("cache2"),
    );
    assert_eq!(items.items.len(), 1);
    let extracted = items.items[0].root.join("models");
    let mut names: Vec<String> = std::fs::read_dir(&extracted)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["0c_01a.gltf"]);

    let dataset = format!(
        "kind = \"3dcompat\"\nroot = \"{}\"\nmetadata = \"{}\"\nprompt = \"a {{category}} made of several materials\"",
        zip.display(),
        metadata.display()
    );
    small_workflow(&project, &dataset, "parts = \"group\"");
    let seen = run_small(&project, &["stray"]);
    assert_eq!(seen.len(), 2);
    let (parts, views, fields) = &seen["0c_01a"];
    assert_eq!(parts, &sorted(&["frame", "glides", "seat_cushion"]));
    assert!(*views >= 1);
    assert_eq!(fields, "chair\na chair made of several materials\n");
    assert_eq!(
        seen["25_003"].0,
        sorted(&["leg", "top"]),
        "external buffer read"
    );
}

#[test]
fn threedcompat_v1_reads_glb_shapes_and_string_truth() {
    let project = Project::new();
    let root = project.path("3DCoMPaT-v1");
    let (zip, folder, metadata) = compat_v1_fixture(&root);
    for shapes in [&folder, &zip] {
        let items = load(
            json!({"kind": "3dcompat", "root": shapes, "metadata": metadata}),
            &project.path("cache"),
        );
        assert!(items.problems.is_empty(), "{:?}", items.problems);
        let ids: Vec<&str> = items.items.iter().map(|i| i.id.as_str()).collect();
        assert_eq!(ids, [COMPAT_V1_ID]);
        let lamp = &items.items[0];
        assert_eq!(field(lamp, "category"), "lamp");
        assert_eq!(field(lamp, "release"), "3DCoMPaT");
        assert_eq!(
            lamp.fields["part_categories"],
            json!({"base": "metal", "shade": "fabric", "bulb": "glass"}),
            "the original release's part materials are the item's ground truth"
        );
        assert_eq!(
            lamp.fields["part_category_choices"],
            json!({"base": ["metal"], "shade": ["fabric"], "bulb": ["glass"]})
        );
        assert!(lamp.path_field("mesh").unwrap().is_file());
    }
    let dataset = format!(
        "kind = \"3dcompat\"\nroot = \"{}\"\nmetadata = \"{}\"",
        zip.display(),
        metadata.display()
    );
    // By group, and by material: all parts share the placeholder material,
    // so the node names are the parts either way.
    for parts in ["parts = \"group\"", "parts = \"material\""] {
        small_workflow(&project, &dataset, parts);
        let seen = run_small(&project, &[]);
        assert_eq!(
            seen[COMPAT_V1_ID].0,
            sorted(&["base", "bulb", "shade"]),
            "{parts}"
        );
    }
}

#[test]
fn threedcompat_releases_are_not_mixed() {
    let project = Project::new();
    let (_, models, v2_metadata) = compat_v2_fixture(&project.path("v2"));
    let (_, _, v1_metadata) = compat_v1_fixture(&project.path("v1"));
    let refusal = || {
        texpro_flow::dataset::load(
            &json!({"kind": "3dcompat", "root": models, "metadata": v2_metadata}),
            &project.path("cache"),
        )
        .unwrap_err()
        .to_string()
    };
    // 3DCoMPaT++ truth with the original release's 43 classes: refused.
    std::fs::copy(
        v1_metadata.join("classes.json"),
        v2_metadata.join("classes.json"),
    )
    .unwrap();
    let err = refusal();
    assert!(
        err.contains("classes.json")
            && err.contains("3DCoMPaT++ lists 42 classes, this file 43")
            && err.contains("mixed"),
        "{err}"
    );
    // Both releases' truth files in one folder: refused.
    std::fs::copy(
        v1_metadata.join("labels.json"),
        v2_metadata.join("labels.json"),
    )
    .unwrap();
    let err = refusal();
    assert!(err.contains("mixes the two releases"), "{err}");
    // 3DCoMPaT++ shapes with the original metadata: every shape is reported.
    let items = load(
        json!({"kind": "3dcompat", "root": models, "metadata": v1_metadata}),
        &project.path("cache"),
    );
    assert!(items.items.is_empty());
    assert_eq!(items.problems.len(), 3);
    assert!(items.problems[0].message.contains("not in `labels.json`"));
}

#[test]
fn objaverse_fixture_reads_names_and_tags() {
    let project = Project::new();
    let root = project.path("hf-objaverse-v1");
    let annotations = objaverse_fixture(&root);
    let glbs = root.join("glbs");

    let items = load(
        json!({"kind": "objaverse", "root": glbs, "annotations": annotations, "prompt": "a {name}, {tags}"}),
        &project.path("cache"),
    );
    let ids: Vec<&str> = items.items.iter().map(|i| i.id.as_str()).collect();
    assert_eq!(ids, [UID_DESK, UID_ARMCHAIR], "sorted by path");
    let armchair = &items.items[1];
    assert_eq!(field(armchair, "name"), "Winchester Armchair");
    assert_eq!(field(armchair, "object"), "winchester armchair");
    assert_eq!(field(armchair, "tags"), "leather, chesterfield");
    assert_eq!(field(armchair, "categories"), "Furniture & Home");
    assert_eq!(
        field(armchair, "prompt"),
        "a Winchester Armchair, leather, chesterfield"
    );
    assert_eq!(
        field(armchair, "mesh"),
        format!("000-023/{UID_ARMCHAIR}.glb")
    );
    let desk = &items.items[0];
    assert_eq!(field(desk, "object"), "object", "no annotation");
    assert_eq!(field(desk, "prompt"), "a object");

    small_workflow(
        &project,
        &format!(
            "kind = \"objaverse\"\nroot = \"{}\"\nannotations = \"{}\"",
            glbs.display(),
            annotations.display()
        ),
        "",
    );
    let seen = run_small(&project, &[]);
    let (parts, views, fields) = &seen[UID_ARMCHAIR];
    let expected: Vec<String> = obj_by_material(&obj_of("winchesterArmchair"))
        .into_iter()
        .map(|(m, _)| m)
        .collect();
    assert_eq!(parts, &expected, "one part per glTF material");
    assert!(*views >= 1);
    assert_eq!(
        fields,
        "winchester armchair\na Winchester Armchair, photorealistic\n"
    );
    assert_eq!(seen[UID_DESK].2, "object\na object, photorealistic\n");
}

/// A shipped workflow, the environment that points it at a fixture, and its item count.
type Case = (&'static str, Vec<(&'static str, PathBuf)>, usize);

/// Every shipped dataset workflow, with its services swapped for offline ones
/// and its dataset pointed (through its environment variables) at a fixture.
#[test]
fn shipped_workflows_validate_against_the_fixtures() {
    let project = Project::new();
    let future = project.path("future");
    future_fixture(&future);
    let (compat_zip, _, metadata) = compat_v2_fixture(&project.path("compat"));
    let objaverse = project.path("objaverse");
    let annotations = objaverse_fixture(&objaverse);
    let sh3f = sweethome3d_fixture(&project.path("furniture"));
    let workflows = Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows");
    let cases: [Case; 4] = [
        ("3dfuture", vec![("THREEDFUTURE_ROOT", future)], 3),
        (
            "3dcompat",
            vec![
                ("THREEDCOMPAT_ROOT", compat_zip),
                ("THREEDCOMPAT_METADATA", metadata),
            ],
            2,
        ),
        (
            "objaverse",
            vec![
                ("OBJAVERSE_ROOT", objaverse.join("glbs")),
                ("OBJAVERSE_ANNOTATIONS", annotations),
            ],
            2,
        ),
        (
            "sweethome3d",
            vec![("SWEETHOME3D_ROOT", sh3f.parent().unwrap().to_path_buf())],
            2,
        ),
    ];
    for (name, env, items) in cases {
        let file = workflows.join(format!("{name}.toml"));
        let cache = project.path(&format!("cache-{name}"));
        let args = [
            "plan",
            file.to_str().unwrap(),
            "--json",
            "--set",
            &format!("workflow.cache={}", cache.display()),
            "--service",
            "diffusion=synthetic",
            "--service",
            "matcher=synthetic",
            "--service",
            "agent=mock",
        ];
        let mut command = project.command(&args);
        for (var, value) in &env {
            command.env(var, value);
        }
        let run = Run {
            output: command.output().unwrap(),
        }
        .success();
        let plan: Value = serde_json::from_str(run.stdout().trim()).unwrap();
        assert_eq!(plan["errors"], 0, "{name}: {}", run.stdout());
        let ids: std::collections::BTreeSet<&str> = plan["steps"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|s| s["item"].as_str())
            .filter(|i| *i != "-")
            .collect();
        assert_eq!(ids.len(), items, "{name}: {ids:?}");

        // As shipped, the services are real ones, and validate too.
        let mut command = project.command(&[
            "plan",
            file.to_str().unwrap(),
            "--set",
            &format!("workflow.cache={}", cache.display()),
        ]);
        for (var, value) in &env {
            command.env(var, value);
        }
        command.env_remove("OPENAI_API_KEY");
        Run {
            output: command.output().unwrap(),
        }
        .success();
    }
}

/// A missing dataset root stops `plan` (exit 2) with how to get the dataset.
#[test]
fn missing_dataset_roots_say_how_to_get_the_data() {
    let project = Project::new();
    let workflows = Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows");
    let missing = project.path("nowhere");
    for (name, var, hint) in [
        ("3dfuture", "THREEDFUTURE_ROOT", "model_info.json"),
        ("3dcompat", "THREEDCOMPAT_ROOT", "3DCoMPaT_ZIP.zip"),
        ("objaverse", "OBJAVERSE_ROOT", "objaverse.load_objects"),
        (
            "sweethome3d",
            "SWEETHOME3D_ROOT",
            "apt-get install sweethome3d-furniture",
        ),
    ] {
        let file = workflows.join(format!("{name}.toml"));
        let mut command = project.command(&[
            "plan",
            file.to_str().unwrap(),
            "--set",
            &format!("workflow.cache={}", project.path("cache").display()),
        ]);
        command.env(var, &missing);
        let run = Run {
            output: command.output().unwrap(),
        };
        assert_eq!(run.code(), 2, "{name}: {}", run.stderr());
        let stderr = run.stderr();
        assert!(
            stderr.contains(&format!(
                "dataset root `{}` does not exist",
                missing.display()
            )),
            "{name}: {stderr}"
        );
        assert!(
            stderr.contains(var) && stderr.contains(hint),
            "{name}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
    }
}
