//! GLB-folder datasets: `3dcompat` (3DCoMPaT's GLB models, optionally in one
//! folder per shape category) and `objaverse` (a folder of GLB files, as the
//! `objaverse` downloader lays them out, plus an annotations JSON mapping each
//! uid to its name and tags). Part names come from the glTF mesh/primitive
//! names when `mesh.load` reads them.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::threedfuture::missing_root;
use super::{Dataset, DatasetError, Item, Items, Problem, check_id, render_template};

/// Which layout a GLB folder follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flavour {
    ThreeDCompat,
    Objaverse,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// The folder of GLB files (searched recursively).
    root: PathBuf,
    /// Objaverse: the annotations JSON (uid -> {name, tags}); relative to the workflow.
    #[serde(default)]
    annotations: Option<PathBuf>,
    /// A prompt template over item fields.
    #[serde(default)]
    prompt: Option<String>,
}

pub struct GlbFolder {
    flavour: Flavour,
    config: Config,
    allow_outside_root: bool,
}

impl GlbFolder {
    pub fn from_config(
        flavour: Flavour,
        config: serde_json::Value,
        allow_outside_root: bool,
    ) -> Result<Self, DatasetError> {
        let name = match flavour {
            Flavour::ThreeDCompat => "3dcompat",
            Flavour::Objaverse => "objaverse",
        };
        let config: Config = serde_json::from_value(config).map_err(|err| {
            DatasetError::Config(format!(
                "{name}: {err} (it takes `root`, `annotations`, `prompt`)"
            ))
        })?;
        if flavour == Flavour::ThreeDCompat && config.annotations.is_some() {
            return Err(DatasetError::Config(
                "3dcompat: takes no `annotations`".into(),
            ));
        }
        Ok(Self {
            flavour,
            config,
            allow_outside_root,
        })
    }
}

fn glb_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            glb_files(&path, out);
        } else if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("glb"))
        {
            out.push(path);
        }
    }
}

/// Tags in Objaverse annotations are strings or `{name: ...}` objects.
fn tag_names(value: Option<&serde_json::Value>) -> Vec<String> {
    value
        .and_then(|v| v.as_array())
        .map(|tags| {
            tags.iter()
                .filter_map(|t| {
                    t.as_str()
                        .map(str::to_string)
                        .or_else(|| t.get("name")?.as_str().map(str::to_string))
                })
                .collect()
        })
        .unwrap_or_default()
}

impl Dataset for GlbFolder {
    fn items(&self) -> Result<Items, DatasetError> {
        let root = &self.config.root;
        if !root.is_dir() {
            let how = match self.flavour {
                Flavour::ThreeDCompat => {
                    "download 3DCoMPaT's GLB models (the 3DCoMPaT/3DCoMPaT++ release) and set `root` (or TEXPRO_3DCOMPAT) to the folder that holds them"
                }
                Flavour::Objaverse => {
                    "download the objects with the `objaverse` Python package (`objaverse.load_objects`) and set `root` (or TEXPRO_OBJAVERSE) to the folder of GLB files, and `annotations` to a JSON of `objaverse.load_annotations()`"
                }
            };
            return Err(missing_root(root, how));
        }
        let annotations: serde_json::Map<String, serde_json::Value> = match &self.config.annotations
        {
            Some(path) => {
                let bytes = std::fs::read(path).map_err(|err| DatasetError::Read {
                    path: path.clone(),
                    message: err.to_string(),
                })?;
                serde_json::from_slice(&bytes).map_err(|err| DatasetError::Read {
                    path: path.clone(),
                    message: format!("expected a JSON object of uid -> annotation: {err}"),
                })?
            }
            None => serde_json::Map::new(),
        };
        let mut files = Vec::new();
        glb_files(root, &mut files);
        files.sort();
        let mut items = Items::default();
        for path in files {
            let relative = path
                .strip_prefix(root)
                .unwrap_or(&path)
                .to_string_lossy()
                .replace('\\', "/");
            let id = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            if let Err(message) = check_id(&id) {
                items.problems.push(Problem {
                    item: relative,
                    message,
                });
                continue;
            }
            let mut fields = serde_json::Map::new();
            fields.insert("id".into(), id.clone().into());
            fields.insert("mesh".into(), relative.clone().into());
            let default_prompt = match self.flavour {
                Flavour::ThreeDCompat => {
                    let category = Path::new(&relative)
                        .parent()
                        .and_then(|p| p.file_name())
                        .map(|s| s.to_string_lossy().replace('_', " "))
                        .unwrap_or_else(|| "object".into());
                    fields.insert("category".into(), category.clone().into());
                    fields.insert("object".into(), category.to_lowercase().into());
                    "a {category}, photorealistic"
                }
                Flavour::Objaverse => {
                    let annotation = annotations.get(&id);
                    let name = annotation
                        .and_then(|a| a.get("name"))
                        .and_then(|n| n.as_str())
                        .filter(|n| !n.trim().is_empty())
                        .unwrap_or("object")
                        .to_string();
                    let tags = tag_names(annotation.and_then(|a| a.get("tags")));
                    fields.insert("name".into(), name.clone().into());
                    fields.insert("object".into(), name.to_lowercase().into());
                    fields.insert("tags".into(), tags.join(", ").into());
                    "a {name}, photorealistic"
                }
            };
            let template = self.config.prompt.as_deref().unwrap_or(default_prompt);
            let prompt = render_template(template, &fields);
            fields.insert("prompt".into(), prompt.into());
            items.items.push(Item {
                id,
                fields,
                root: root.clone(),
                allow_outside_root: self.allow_outside_root,
            });
        }
        Ok(items)
    }
}
