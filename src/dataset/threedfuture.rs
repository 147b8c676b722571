//! The `3dfuture` dataset: the 3D-FUTURE layout, a `model_info.json` array of
//! `{model_id, super-category, category, style, theme, material}` and meshes at
//! `<root>/<model_id>/normalized_model.obj` (or `raw_model.obj` when configured).
//!
//! Checked against loaders of the released `3D-FUTURE-model` folder (ATISS's
//! `ThreedFutureDataset` and its derivatives): `model_info.json` is a JSON
//! array of records keyed `model_id`, `super-category`, `category`, `style`,
//! `theme`, `material`, where any but `model_id` may be `null`; each model's
//! folder holds `raw_model.obj`, `normalized_model.obj`, `model.mtl` and
//! `texture.png`. Records whose mesh is missing are reported and skipped.
//!
//! Categories can be compound (`Lounge Chair / Cafe Chair / Office Chair`,
//! `Corner/Side Table`, `Three-Seat / Multi-seat Sofa`): the item keeps the
//! category as it is and names the object by one reading of it
//! ([`category_name`]), which is what the agent and the prompt see. `Others`,
//! the value for an unknown style or material, becomes empty.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{Dataset, DatasetError, Item, Items, Problem, check_id, render_template};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// The folder holding `model_info.json` and one folder per model.
    root: PathBuf,
    /// `normalized_model.obj` (default) or `raw_model.obj`.
    #[serde(default = "default_mesh")]
    mesh_file: String,
    /// The catalogue file inside `root`.
    #[serde(default = "default_info")]
    info: String,
    /// A prompt template over item fields.
    #[serde(default = "default_prompt")]
    prompt: String,
}

fn default_mesh() -> String {
    "normalized_model.obj".into()
}

fn default_info() -> String {
    "model_info.json".into()
}

fn default_prompt() -> String {
    "a {style} {category_name}, {material}, photorealistic".into()
}

/// One name for a (possibly compound) 3D-FUTURE category: the first of the
/// alternatives a spaced ` / ` separates, with the shared noun of the last one
/// added when the first is only a modifier (`Three-Seat / Multi-seat Sofa` ->
/// `Three-Seat Sofa`); an unspaced `/` joins modifiers of one noun phrase, so
/// its last alternative is kept (`Corner/Side Table` -> `Side Table`).
pub fn category_name(category: &str) -> String {
    let category = category.trim();
    let (alternatives, spaced): (Vec<&str>, bool) = if category.contains(" / ") {
        (category.split(" / ").map(str::trim).collect(), true)
    } else {
        (category.split('/').map(str::trim).collect(), false)
    };
    let alternatives: Vec<&str> = alternatives.into_iter().filter(|a| !a.is_empty()).collect();
    let (Some(first), Some(last)) = (alternatives.first(), alternatives.last()) else {
        return category.to_string();
    };
    if alternatives.len() == 1 {
        return first.to_string();
    }
    let head = last.split_whitespace().last().unwrap_or(last);
    let single = !first.contains(' ');
    if !spaced && single {
        return last.to_string();
    }
    if single && first.contains('-') && !first.eq_ignore_ascii_case(head) {
        return format!("{first} {head}");
    }
    first.to_string()
}

/// The lower-case object name of a category name, keeping acronyms (`TV Stand` -> `TV stand`).
fn object_name(name: &str) -> String {
    name.split_whitespace()
        .map(|w| {
            if w.len() > 1 && w.chars().all(|c| c.is_ascii_uppercase()) {
                w.to_string()
            } else {
                w.to_lowercase()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

#[derive(Debug, Deserialize)]
struct Record {
    model_id: String,
    #[serde(rename = "super-category", default)]
    super_category: Option<String>,
    #[serde(default)]
    category: Option<String>,
    #[serde(default)]
    style: Option<String>,
    #[serde(default)]
    theme: Option<String>,
    #[serde(default)]
    material: Option<String>,
}

pub struct ThreeDFuture {
    config: Config,
    allow_outside_root: bool,
}

impl ThreeDFuture {
    pub fn from_config(
        config: serde_json::Value,
        allow_outside_root: bool,
    ) -> Result<Self, DatasetError> {
        let config: Config = serde_json::from_value(config).map_err(|err| {
            DatasetError::Config(format!(
                "3dfuture: {err} (it takes `root`, `mesh_file`, `info`, `prompt`)"
            ))
        })?;
        Ok(Self {
            config,
            allow_outside_root,
        })
    }
}

pub(super) fn missing_root(root: &Path, how: &str) -> DatasetError {
    DatasetError::MissingRoot {
        path: root.to_path_buf(),
        hint: how.to_string(),
    }
}

impl Dataset for ThreeDFuture {
    fn items(&self) -> Result<Items, DatasetError> {
        let root = &self.config.root;
        if !root.is_dir() {
            return Err(missing_root(
                root,
                "apply for 3D-FUTURE on its official page (tianchi.aliyun.com/specials/promotion/alibaba-3d-scene-dataset), unzip `3D-FUTURE-model.zip`, and set THREEDFUTURE_ROOT (or `root`) to the `3D-FUTURE-model` folder, which holds `model_info.json` and one folder per model",
            ));
        }
        let info = root.join(&self.config.info);
        let text = std::fs::read(&info).map_err(|err| DatasetError::Read {
            path: info.clone(),
            message: err.to_string(),
        })?;
        let records: Vec<serde_json::Value> =
            serde_json::from_slice(&text).map_err(|err| DatasetError::Read {
                path: info.clone(),
                message: format!("expected a JSON array of models: {err}"),
            })?;
        let mut items = Items::default();
        for (index, value) in records.into_iter().enumerate() {
            let record: Record = match serde_json::from_value(value) {
                Ok(record) => record,
                Err(err) => {
                    items.problems.push(Problem {
                        item: format!("{}[{index}]", info.display()),
                        message: format!("not a model record: {err}"),
                    });
                    continue;
                }
            };
            if let Err(message) = check_id(&record.model_id) {
                items.problems.push(Problem {
                    item: format!("{}[{index}]", info.display()),
                    message,
                });
                continue;
            }
            let mesh = format!("{}/{}", record.model_id, self.config.mesh_file);
            if !root.join(&mesh).is_file() {
                items.problems.push(Problem {
                    item: record.model_id.clone(),
                    message: format!("mesh `{mesh}` is missing under `{}`", root.display()),
                });
                continue;
            }
            let mut fields = serde_json::Map::new();
            fields.insert("id".into(), record.model_id.clone().into());
            fields.insert("mesh".into(), mesh.into());
            let name = record
                .category
                .as_deref()
                .map(category_name)
                .filter(|n| !n.is_empty())
                .unwrap_or_else(|| "object".into());
            fields.insert("object".into(), object_name(&name).into());
            fields.insert("category_name".into(), name.into());
            for (key, value) in [
                ("category", record.category),
                ("super_category", record.super_category),
                ("style", record.style),
                ("theme", record.theme),
                ("material", record.material),
            ] {
                let value = value.filter(|v| !v.eq_ignore_ascii_case("others"));
                fields.insert(key.into(), value.unwrap_or_default().into());
            }
            let prompt = render_template(&self.config.prompt, &fields);
            fields.insert("prompt".into(), prompt.into());
            items.items.push(Item {
                id: record.model_id,
                fields,
                root: root.clone(),
                allow_outside_root: self.allow_outside_root,
            });
        }
        Ok(items)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compound_categories_get_one_sensible_name() {
        // Real 3D-FUTURE categories (model_info.json), and what the agent sees.
        for (category, name, object) in [
            (
                "Lounge Chair / Cafe Chair / Office Chair",
                "Lounge Chair",
                "lounge chair",
            ),
            (
                "Lounge Chair / Book-chair / Computer Chair",
                "Lounge Chair",
                "lounge chair",
            ),
            (
                "Footstool / Sofastool / Bed End Stool / Stool",
                "Footstool",
                "footstool",
            ),
            (
                "Three-Seat / Multi-seat Sofa",
                "Three-Seat Sofa",
                "three-seat sofa",
            ),
            (
                "Three-Seat / Multi-person sofa",
                "Three-Seat sofa",
                "three-seat sofa",
            ),
            ("Corner/Side Table", "Side Table", "side table"),
            (
                "Sideboard / Side Cabinet / Console Table",
                "Sideboard",
                "sideboard",
            ),
            (
                "Drawer Chest / Corner cabinet",
                "Drawer Chest",
                "drawer chest",
            ),
            ("Bookcase / jewelry Armoire", "Bookcase", "bookcase"),
            ("TV Stand", "TV Stand", "TV stand"),
            ("King-size Bed", "King-size Bed", "king-size bed"),
            ("armchair", "armchair", "armchair"),
            ("Cabinet/Shelf/Desk", "Desk", "desk"),
        ] {
            assert_eq!(category_name(category), name, "{category}");
            assert_eq!(object_name(name), object, "{category}");
        }
    }
}
