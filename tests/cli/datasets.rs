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
//! - 3DCoMPaT++: `models/<XX_YYY>.glb` (XX: hex class index into
//!   `metadata/classes.json`), one glTF node per part named by the part, all
//!   sharing a placeholder material; the original release's 36-character ids
//!   with `labels.json` and `part_material_map.json`;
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

/// One 3D-FUTURE model folder from a furniture OBJ: `raw_model.obj` in the
/// source units, `normalized_model.obj` centred in a unit box (as the
/// released normalised models are), `model.mtl` and its textures.
fn future_model(root: &Path, id: &str, model: &str) {
    let dir = root.join(id);
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(obj_of(model)).unwrap();
    std::fs::write(dir.join("raw_model.obj"), map_vertices(&text, |v| v)).unwrap();
    let (lo, hi) = obj_bounds(&text);
    let centre: Vec<f64> = (0..3).map(|k| 0.5 * (lo[k] + hi[k])).collect();
    let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
    let normalized = map_vertices(&text, |v| [0, 1, 2].map(|k| (v[k] - centre[k]) / extent));
    std::fs::write(dir.join("normalized_model.obj"), normalized).unwrap();
    let mtl_name = format!("{model}.mtl");
    let mtl = std::fs::read_to_string(furniture().join(model).join(&mtl_name)).unwrap();
    for line in mtl.lines() {
        if let Some(texture) = line.trim().strip_prefix("map_Kd ") {
            std::fs::copy(
                furniture().join(model).join(texture.trim()),
                dir.join(texture.trim()),
            )
            .unwrap();
        }
    }
    std::fs::write(dir.join("model.mtl"), mtl).unwrap();
}

/// A 3D-FUTURE folder with three models (one with a `null` theme) and a
/// record whose folder is missing.
fn future_fixture(root: &Path) {
    future_model(
        root,
        "0a1b2c3d-chair-4e5f-8a9b-000000000001",
        "chairWithCushion",
    );
    future_model(root, "0a1b2c3d-table-4e5f-8a9b-000000000002", "table");
    future_model(root, "0a1b2c3d-lamp0-4e5f-8a9b-000000000003", "lamp2");
    let info = json!([
        {"model_id": "0a1b2c3d-chair-4e5f-8a9b-000000000001", "style": "Modern", "theme": "Texture Mark",
         "material": "Solid Wood", "category": "Dining Chair", "super-category": "Chair"},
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

/// Writes a GLB: one node and mesh per `Node`, materials named `materials`.
fn write_glb(path: &Path, nodes: &[Node], materials: &[&str]) {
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
        "materials": materials.iter().map(|m| json!({"name": m})).collect::<Vec<_>>(),
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": bin.len()}],
    });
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

/// A 3DCoMPaT shape: the furniture's materials renamed to part names, one
/// node per part, every primitive on the same placeholder material.
fn compat_shape(path: &Path, model: &str, parts: &[(&str, &str)]) {
    let nodes = obj_by_material(&obj_of(model))
        .into_iter()
        .map(|(material, primitive)| {
            let name = parts
                .iter()
                .find(|(m, _)| *m == material)
                .map(|(_, p)| p.to_string())
                .unwrap_or_else(|| panic!("no part name for material `{material}`"));
            Node {
                name,
                primitives: vec![primitive],
            }
        })
        .collect::<Vec<_>>();
    write_glb(path, &nodes, &["placeholder"]);
}

const COMPAT_V1_ID: &str = "deadb33f-0000-4a4a-b33f-0123456789ab";

/// 3DCoMPaT: two 3DCoMPaT++ shapes (`0c_` chair, `25_` table) and one of the
/// original release (a 36-character id classed by `labels.json`, its parts'
/// materials in `part_material_map.json`), plus an unclassifiable file.
fn compat_fixture(root: &Path) -> PathBuf {
    let models = root.join("models");
    compat_shape(
        &models.join("0c_01a.glb"),
        "chairWithCushion",
        &[
            ("BlackPlastic", "glides"),
            ("ChairWood", "frame"),
            ("Cloth", "seat_cushion"),
        ],
    );
    compat_shape(
        &models.join("25_003.glb"),
        "table",
        &[("TableTop", "top"), ("TableFeet", "leg")],
    );
    compat_shape(
        &models.join(format!("{COMPAT_V1_ID}.glb")),
        "lamp2",
        &[("Chandelier", "base"), ("Lamp", "shade"), ("Glass", "bulb")],
    );
    compat_shape(
        &models.join("stray.glb"),
        "table",
        &[("TableTop", "top"), ("TableFeet", "leg")],
    );
    let metadata = root.join("metadata");
    std::fs::create_dir_all(&metadata).unwrap();
    std::fs::write(
        metadata.join("classes.json"),
        json!(COMPAT_CLASSES.to_vec()).to_string(),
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
    metadata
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

/// A `BlendSwap-CC-0.sh3f` with the table and the lamp (also the library of
/// `real_protocols`).
pub fn sweethome3d_fixture(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join("BlendSwap-CC-0.sh3f");
    let mut zip = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file("PluginFurnitureCatalog.properties", options)
        .unwrap();
    zip.write_all(b"id=BlendSwap-CC-0\nid#1=Blend Swap CC-0#table\nname#1=Table\ncategory#1=Living room\nmodel#1=/table/table.obj\n\nid#2=Blend Swap CC-0#lamp2\nname#2=Lamp\ncategory#2=Lights\nmodel#2=/lamp2/lamp2.obj\n")
        .unwrap();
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
    assert_eq!(parts, &sorted(&["BlackPlastic", "ChairWood", "Cloth"]));
    assert!(*views >= 1);
    assert_eq!(
        fields,
        "dining chair\na Modern Dining Chair, Solid Wood, photorealistic\n"
    );
    let (parts, _, _) = &seen["0a1b2c3d-table-4e5f-8a9b-000000000002"];
    assert_eq!(parts, &sorted(&["TableFeet", "TableTop"]));
}

#[test]
fn threedcompat_fixture_names_parts_by_node() {
    let project = Project::new();
    let root = project.path("3DCoMPaT");
    let metadata = compat_fixture(&root);
    let models = root.join("models");

    let items = load(
        json!({"kind": "3dcompat", "root": models, "metadata": metadata}),
        &project.path("cache"),
    );
    let ids: Vec<&str> = items.items.iter().map(|i| i.id.as_str()).collect();
    assert_eq!(ids, ["0c_01a", "25_003", COMPAT_V1_ID]);
    let categories: Vec<&str> = items.items.iter().map(|i| field(i, "category")).collect();
    assert_eq!(categories, ["chair", "table", "lamp"]);
    assert_eq!(field(&items.items[1], "prompt"), "a table, photorealistic");
    assert_eq!(
        items.items[2].fields["part_categories"],
        json!({"base": "metal", "shade": "fabric", "bulb": "glass"}),
        "the original release's part materials are the item's ground truth"
    );
    assert_eq!(items.problems.len(), 1);
    assert!(
        items.problems[0]
            .message
            .contains("no class for shape `stray`")
    );

    let dataset = format!(
        "kind = \"3dcompat\"\nroot = \"{}\"\nmetadata = \"{}\"\nprompt = \"a {{category}} made of several materials\"\ncategories = [\"chair\", \"lamp\"]",
        models.display(),
        metadata.display()
    );
    small_workflow(&project, &dataset, "parts = \"group\"");
    let seen = run_small(&project, &["stray"]);
    assert_eq!(seen.len(), 2);
    let (parts, views, fields) = &seen["0c_01a"];
    assert_eq!(parts, &sorted(&["frame", "glides", "seat_cushion"]));
    assert!(*views >= 1);
    assert_eq!(fields, "chair\na chair made of several materials\n");
    assert_eq!(seen[COMPAT_V1_ID].0, sorted(&["base", "bulb", "shade"]));

    // By material, all parts share the placeholder: what `parts = "group"` is for.
    small_workflow(&project, &dataset, "parts = \"material\"");
    assert_eq!(run_small(&project, &["stray"])["0c_01a"].0, ["placeholder"]);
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
    let compat = project.path("compat");
    let metadata = compat_fixture(&compat);
    let objaverse = project.path("objaverse");
    let annotations = objaverse_fixture(&objaverse);
    let sh3f = sweethome3d_fixture(&project.path("furniture"));
    let workflows = Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows");
    let cases: [Case; 4] = [
        ("3dfuture", vec![("THREEDFUTURE_ROOT", future)], 3),
        (
            "3dcompat",
            vec![
                ("THREEDCOMPAT_ROOT", compat.join("models")),
                ("THREEDCOMPAT_METADATA", metadata),
            ],
            3,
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
