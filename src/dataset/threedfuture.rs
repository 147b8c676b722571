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
    "a {style} {category}, {material}, photorealistic".into()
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
            let category = record.category.clone().unwrap_or_else(|| "object".into());
            fields.insert("object".into(), category.to_lowercase().into());
            for (key, value) in [
                ("category", record.category),
                ("super_category", record.super_category),
                ("style", record.style),
                ("theme", record.theme),
                ("material", record.material),
            ] {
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
