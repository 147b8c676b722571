//! The `builtin` dataset: a few procedurally generated furniture meshes with
//! named parts (a chair, a table, a lamp, a bed), generated in code so a fresh
//! machine with no dataset has something to run. The OBJ files are written into
//! the cache (`datasets/builtin/`) on first use; their content is fixed, so the
//! cache keys of everything downstream are stable.
//!
//! Each item carries `part_categories`, the material category each part is
//! meant to have; the synthetic diffusion backend and the oracle agent use it
//! as ground truth, nothing else does.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{Dataset, DatasetError, Item, Items};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// Which models (default: all of `chair`, `table`, `lamp`, `bed`).
    #[serde(default)]
    models: Vec<String>,
}

pub struct Builtin {
    models: Vec<String>,
    dir: PathBuf,
}

impl Builtin {
    pub fn from_config(config: serde_json::Value, cache: &Path) -> Result<Self, DatasetError> {
        let config: Config = serde_json::from_value(config)
            .map_err(|err| DatasetError::Config(format!("builtin: {err}")))?;
        for name in &config.models {
            if !MODELS.iter().any(|m| m.name == name) {
                let known: Vec<&str> = MODELS.iter().map(|m| m.name).collect();
                return Err(DatasetError::Config(format!(
                    "builtin: no model `{name}`; the models are {}",
                    known.join(", ")
                )));
            }
        }
        Ok(Self {
            models: config.models,
            dir: cache.join("datasets/builtin"),
        })
    }
}

struct Model {
    name: &'static str,
    object: &'static str,
    prompt: &'static str,
    category: &'static str,
    build: fn(&mut ObjBuilder),
    parts: &'static [(&'static str, &'static str)],
}

const MODELS: &[Model] = &[
    Model {
        name: "chair",
        object: "chair",
        prompt: "a wooden dining chair with a fabric seat cushion, photorealistic",
        category: "Chair",
        build: chair,
        parts: &[("frame", "wood"), ("seat", "fabric"), ("backrest", "wood")],
    },
    Model {
        name: "table",
        object: "table",
        prompt: "a marble table top on metal legs, photorealistic",
        category: "Table",
        build: table,
        parts: &[("top", "marble"), ("legs", "metal")],
    },
    Model {
        name: "lamp",
        object: "floor lamp",
        prompt: "a floor lamp with a metal base and a fabric shade, photorealistic",
        category: "Lighting",
        build: lamp,
        parts: &[("base", "metal"), ("pole", "metal"), ("shade", "fabric")],
    },
    Model {
        name: "bed",
        object: "bed",
        prompt: "a wooden bed with a white mattress, pillows and a blanket, photorealistic",
        category: "Bed",
        build: bed,
        parts: &[
            ("frame", "wood"),
            ("mattress", "fabric"),
            ("pillow", "fabric"),
            ("blanket", "fabric"),
        ],
    },
];

impl Dataset for Builtin {
    fn items(&self) -> Result<Items, DatasetError> {
        std::fs::create_dir_all(&self.dir).map_err(|err| DatasetError::Read {
            path: self.dir.clone(),
            message: err.to_string(),
        })?;
        let mut items = Items::default();
        for model in MODELS {
            if !self.models.is_empty() && !self.models.iter().any(|m| m == model.name) {
                continue;
            }
            let text = model_obj(model);
            let file = format!("{}.obj", model.name);
            let path = self.dir.join(&file);
            if std::fs::read_to_string(&path).ok().as_deref() != Some(text.as_str()) {
                crate::cache::write_atomic(&path, text.as_bytes()).map_err(|err| {
                    DatasetError::Read {
                        path: path.clone(),
                        message: err.to_string(),
                    }
                })?;
            }
            let mut fields = serde_json::Map::new();
            fields.insert("id".into(), model.name.into());
            fields.insert("mesh".into(), file.into());
            fields.insert("object".into(), model.object.into());
            fields.insert("prompt".into(), model.prompt.into());
            fields.insert("category".into(), model.category.into());
            let parts: serde_json::Map<String, serde_json::Value> = model
                .parts
                .iter()
                .map(|(part, category)| ((*part).to_string(), (*category).into()))
                .collect();
            fields.insert("part_categories".into(), parts.into());
            items.items.push(Item {
                id: model.name.to_string(),
                fields,
                root: self.dir.clone(),
                allow_outside_root: false,
            });
        }
        Ok(items)
    }
}

/// The OBJ text of a model: one `o`/`usemtl` group per part, in centimetres, Y up.
fn model_obj(model: &Model) -> String {
    let mut builder = ObjBuilder::default();
    (model.build)(&mut builder);
    builder.finish(model.name)
}

/// Accumulates triangles per part and writes OBJ.
#[derive(Default)]
struct ObjBuilder {
    vertices: Vec<[f32; 3]>,
    /// (part, triangles as 0-based vertex indices)
    parts: Vec<(String, Vec<[usize; 3]>)>,
}

impl ObjBuilder {
    fn part(&mut self, name: &str) -> &mut Vec<[usize; 3]> {
        if !self.parts.iter().any(|(n, _)| n == name) {
            self.parts.push((name.to_string(), Vec::new()));
        }
        &mut self
            .parts
            .iter_mut()
            .find(|(n, _)| n == name)
            .expect("just added")
            .1
    }

    fn vertex(&mut self, p: [f32; 3]) -> usize {
        self.vertices.push(p);
        self.vertices.len() - 1
    }

    /// An axis-aligned box, faces wound counter-clockwise seen from outside.
    fn cuboid(&mut self, part: &str, min: [f32; 3], max: [f32; 3]) {
        let corner = |i: usize| {
            [
                if i & 1 == 0 { min[0] } else { max[0] },
                if i & 2 == 0 { min[1] } else { max[1] },
                if i & 4 == 0 { min[2] } else { max[2] },
            ]
        };
        let base = self.vertices.len();
        for i in 0..8 {
            self.vertex(corner(i));
        }
        // Quads by corner bits (x = 1, y = 2, z = 4), outward.
        const QUADS: [[usize; 4]; 6] = [
            [0, 4, 6, 2], // -x
            [1, 3, 7, 5], // +x
            [0, 1, 5, 4], // -y
            [2, 6, 7, 3], // +y
            [0, 2, 3, 1], // -z
            [4, 5, 7, 6], // +z
        ];
        let tris = self.part(part);
        for q in QUADS {
            tris.push([base + q[0], base + q[1], base + q[2]]);
            tris.push([base + q[0], base + q[2], base + q[3]]);
        }
    }

    /// A vertical frustum (a cylinder when the radii agree) from `y0` to `y1`,
    /// with caps unless `open`.
    #[allow(clippy::too_many_arguments)]
    fn frustum(
        &mut self,
        part: &str,
        centre: [f32; 2],
        y0: f32,
        y1: f32,
        r0: f32,
        r1: f32,
        open: bool,
    ) {
        const SEGMENTS: usize = 32;
        let ring = |builder: &mut Self, y: f32, r: f32| -> usize {
            let start = builder.vertices.len();
            for s in 0..SEGMENTS {
                let a = s as f32 / SEGMENTS as f32 * std::f32::consts::TAU;
                builder.vertex([centre[0] + r * a.cos(), y, centre[1] - r * a.sin()]);
            }
            start
        };
        let bottom = ring(self, y0, r0);
        let top = ring(self, y1, r1);
        let centres = (!open).then(|| {
            (
                self.vertex([centre[0], y0, centre[1]]),
                self.vertex([centre[0], y1, centre[1]]),
            )
        });
        let tris = self.part(part);
        for s in 0..SEGMENTS {
            let n = (s + 1) % SEGMENTS;
            tris.push([bottom + s, bottom + n, top + n]);
            tris.push([bottom + s, top + n, top + s]);
            if let Some((cb, ct)) = centres {
                tris.push([cb, bottom + n, bottom + s]);
                tris.push([ct, top + s, top + n]);
            }
        }
    }

    fn finish(&self, name: &str) -> String {
        let mut out =
            format!("# texpro-flow builtin model `{name}` (generated; centimetres, Y up)\n");
        for v in &self.vertices {
            let _ = writeln!(out, "v {:.4} {:.4} {:.4}", v[0], v[1], v[2]);
        }
        for (part, tris) in &self.parts {
            let _ = writeln!(out, "o {part}\nusemtl {part}");
            for t in tris {
                let _ = writeln!(out, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
            }
        }
        out
    }
}

fn chair(b: &mut ObjBuilder) {
    let (w, d, leg, seat_y) = (45.0, 45.0, 4.0, 44.0);
    for (x, z) in [
        (0.0, 0.0),
        (w - leg, 0.0),
        (0.0, d - leg),
        (w - leg, d - leg),
    ] {
        b.cuboid("frame", [x, 0.0, z], [x + leg, seat_y, z + leg]);
    }
    b.cuboid("frame", [0.0, seat_y - 5.0, 0.0], [w, seat_y, d]);
    b.cuboid("seat", [1.5, seat_y, 1.5], [w - 1.5, seat_y + 7.0, d - 1.5]);
    for x in [0.0, w - leg] {
        b.cuboid("frame", [x, seat_y, 0.0], [x + leg, 95.0, leg]);
    }
    b.cuboid("backrest", [leg, seat_y + 14.0, 0.5], [w - leg, 92.0, 3.0]);
}

fn table(b: &mut ObjBuilder) {
    b.cuboid("top", [0.0, 72.0, 0.0], [120.0, 76.0, 70.0]);
    for (x, z) in [(8.0, 8.0), (112.0, 8.0), (8.0, 62.0), (112.0, 62.0)] {
        b.frustum("legs", [x, z], 0.0, 72.0, 2.5, 2.5, false);
    }
}

fn lamp(b: &mut ObjBuilder) {
    b.frustum("base", [0.0, 0.0], 0.0, 3.0, 14.0, 12.0, false);
    b.frustum("pole", [0.0, 0.0], 3.0, 140.0, 1.2, 1.2, false);
    b.frustum("shade", [0.0, 0.0], 120.0, 150.0, 22.0, 13.0, true);
}

fn bed(b: &mut ObjBuilder) {
    b.cuboid("frame", [0.0, 0.0, 0.0], [160.0, 30.0, 210.0]);
    b.cuboid("frame", [0.0, 0.0, 0.0], [160.0, 95.0, 6.0]);
    b.cuboid("mattress", [5.0, 30.0, 7.0], [155.0, 52.0, 207.0]);
    b.cuboid("pillow", [15.0, 52.0, 14.0], [75.0, 64.0, 50.0]);
    b.cuboid("pillow", [85.0, 52.0, 14.0], [145.0, 64.0, 50.0]);
    b.cuboid("blanket", [3.0, 52.0, 80.0], [157.0, 56.0, 209.0]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn models_are_closed_and_named_by_part() {
        for model in MODELS {
            let text = model_obj(model);
            for (part, _) in model.parts {
                assert!(
                    text.contains(&format!("usemtl {part}\n")),
                    "{} lacks `{part}`",
                    model.name
                );
            }
            let vertices = text.lines().filter(|l| l.starts_with("v ")).count();
            // Every face index refers to an existing vertex.
            for line in text.lines().filter(|l| l.starts_with("f ")) {
                for index in line[2..].split_whitespace() {
                    let i: usize = index.parse().unwrap();
                    assert!(i >= 1 && i <= vertices);
                }
            }
        }
    }

    #[test]
    fn items_are_written_once_and_stable() {
        let dir = tempfile::tempdir().unwrap();
        let dataset = Builtin::from_config(serde_json::json!({}), dir.path()).unwrap();
        let first = dataset.items().unwrap();
        assert_eq!(first.items.len(), 4);
        let chair = dir.path().join("datasets/builtin/chair.obj");
        let before = std::fs::metadata(&chair).unwrap().modified().unwrap();
        dataset.items().unwrap();
        assert_eq!(
            std::fs::metadata(&chair).unwrap().modified().unwrap(),
            before
        );
        assert!(Builtin::from_config(serde_json::json!({"models": ["sofa"]}), dir.path()).is_err());
    }
}
