//! GLB-folder datasets: `3dcompat` (3DCoMPaT's GLB shapes) and `objaverse`
//! (the GLB files the `objaverse` downloader writes, plus an annotations JSON).
//! Part names come from the glTF node/mesh names when `mesh.load` reads them
//! with `parts = "group"` (what `workflows/3dcompat.toml` sets).
//!
//! The layouts, as checked against the datasets' own loaders:
//! - 3DCoMPaT++ (`Vision-CAIR/3DCoMPaT-v2`, `loaders/3D/compat3D.py`): the
//!   shapes are `models/<shape_id>.glb`, a shape id is 6 characters
//!   `XX_YYY` whose first two hex digits index `metadata/classes.json` (an
//!   array of class names such as `chair`). The original 3DCoMPaT
//!   (`Vision-CAIR/3DCoMPaT`, `metadata/README.md`) names GLBs by a 36-character
//!   model id and maps it to a class index in `labels.json`, and to its parts'
//!   material categories in `part_material_map.json`
//!   (`{"<id>": {"<part>": "<material category>"}}`). In both, each part is a
//!   glTF node whose name is the part name (`seat`, `leg`, ...).
//!   `metadata` names the folder with `classes.json` (and, for the original
//!   release, `labels.json` and `part_material_map.json`); without it, the
//!   category is the GLB's parent folder name (for folders sorted by class).
//! - Objaverse 1.0 (objaverse.allenai.org, "Objaverse 1.0 API"): the
//!   downloader writes `glbs/<000-NNN>/<uid>.glb` (32 hex digits) and
//!   `objaverse.load_annotations()` returns `uid -> {name, tags: [{name,
//!   slug}], categories: [{name, slug}], ...}`; `annotations` is that mapping
//!   saved as JSON (`json.dump`). Tags given as plain strings are accepted too.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::Value;

use super::threedfuture::missing_root;
use super::{Dataset, DatasetError, Item, Items, Problem, check_id, render_template};

/// Which layout a GLB folder follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flavour {
    ThreeDCompat,
    Objaverse,
}

impl Flavour {
    fn name(self) -> &'static str {
        match self {
            Self::ThreeDCompat => "3dcompat",
            Self::Objaverse => "objaverse",
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// The folder of GLB files (searched recursively).
    root: PathBuf,
    /// Objaverse: the annotations JSON (uid -> {name, tags, categories}).
    #[serde(default)]
    annotations: Option<PathBuf>,
    /// 3DCoMPaT: the metadata folder (`classes.json`, optionally `labels.json`
    /// and `part_material_map.json`).
    #[serde(default)]
    metadata: Option<PathBuf>,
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
        config: Value,
        allow_outside_root: bool,
    ) -> Result<Self, DatasetError> {
        let name = flavour.name();
        let config: Config = serde_json::from_value(config).map_err(|err| {
            DatasetError::Config(format!(
                "{name}: {err} (it takes `root`, `{}`, `prompt`)",
                match flavour {
                    Flavour::ThreeDCompat => "metadata",
                    Flavour::Objaverse => "annotations",
                }
            ))
        })?;
        match flavour {
            Flavour::ThreeDCompat if config.annotations.is_some() => {
                return Err(DatasetError::Config(
                    "3dcompat: takes no `annotations` (class names come from `metadata`)".into(),
                ));
            }
            Flavour::Objaverse if config.metadata.is_some() => {
                return Err(DatasetError::Config(
                    "objaverse: takes no `metadata` (names and tags come from `annotations`)"
                        .into(),
                ));
            }
            _ => {}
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

/// Tags and categories in Objaverse annotations are `{name, slug}` objects
/// (or plain strings).
fn names_of(value: Option<&Value>) -> Vec<String> {
    value
        .and_then(|v| v.as_array())
        .map(|list| {
            list.iter()
                .filter_map(|t| {
                    t.as_str()
                        .map(str::to_string)
                        .or_else(|| t.get("name")?.as_str().map(str::to_string))
                })
                .collect()
        })
        .unwrap_or_default()
}

fn read_json(path: &Path, expected: &str) -> Result<Value, DatasetError> {
    let bytes = std::fs::read(path).map_err(|err| DatasetError::Read {
        path: path.to_path_buf(),
        message: err.to_string(),
    })?;
    serde_json::from_slice(&bytes).map_err(|err| DatasetError::Read {
        path: path.to_path_buf(),
        message: format!("expected {expected}: {err}"),
    })
}

/// 3DCoMPaT's metadata, as far as the adapter uses it.
#[derive(Debug, Default)]
struct CompatMetadata {
    classes: Vec<String>,
    /// Original release: model id -> class index.
    labels: serde_json::Map<String, Value>,
    /// Original release: model id -> {part -> material category}.
    part_materials: serde_json::Map<String, Value>,
}

impl CompatMetadata {
    fn read(dir: &Path) -> Result<Self, DatasetError> {
        let classes_file = dir.join("classes.json");
        let classes = match read_json(&classes_file, "a JSON array of class names")? {
            Value::Array(names) => names
                .into_iter()
                .map(|n| match n {
                    Value::String(s) => Ok(s),
                    other => Err(DatasetError::Read {
                        path: classes_file.clone(),
                        message: format!("expected class names as strings, found {other}"),
                    }),
                })
                .collect::<Result<_, _>>()?,
            _ => {
                return Err(DatasetError::Read {
                    path: classes_file,
                    message: "expected a JSON array of class names".into(),
                });
            }
        };
        let object = |file: &str, expected: &str| -> Result<serde_json::Map<String, Value>, _> {
            let path = dir.join(file);
            if !path.is_file() {
                return Ok(serde_json::Map::new());
            }
            match read_json(&path, expected)? {
                Value::Object(map) => Ok(map),
                _ => Err(DatasetError::Read {
                    path,
                    message: format!("expected {expected}"),
                }),
            }
        };
        Ok(Self {
            classes,
            labels: object("labels.json", "a JSON object of model id -> class index")?,
            part_materials: object(
                "part_material_map.json",
                "a JSON object of model id -> {part: material category}",
            )?,
        })
    }

    /// The class of a shape: `labels.json` when it names the id, else the
    /// 3DCoMPaT++ id prefix (two hex digits before `_`).
    fn class_of(&self, id: &str) -> Option<&str> {
        let index = match self.labels.get(id) {
            Some(v) => v.as_u64().map(|i| i as usize),
            None => id
                .split_once('_')
                .filter(|(prefix, _)| prefix.len() == 2)
                .and_then(|(prefix, _)| usize::from_str_radix(prefix, 16).ok()),
        }?;
        self.classes.get(index).map(String::as_str)
    }
}

impl Dataset for GlbFolder {
    fn items(&self) -> Result<Items, DatasetError> {
        let root = &self.config.root;
        if !root.is_dir() {
            let how = match self.flavour {
                Flavour::ThreeDCompat => {
                    "download 3DCoMPaT++'s 3D shapes (`python download/download.py --outdir DIR --modality 3D_ZIP` from github.com/Vision-CAIR/3DCoMPaT-v2), unzip `3DCoMPaT_ZIP.zip`, and set THREEDCOMPAT_ROOT (or `root`) to its `models/` folder of `.glb` shapes and THREEDCOMPAT_METADATA (`metadata`) to the repository's `metadata/` folder"
                }
                Flavour::Objaverse => {
                    "download objects with the `objaverse` Python package (`objaverse.load_objects(uids)` writes `~/.objaverse/hf-objaverse-v1/glbs/`), save `objaverse.load_annotations(uids)` with `json.dump`, and set OBJAVERSE_ROOT (or `root`) to the `glbs` folder and OBJAVERSE_ANNOTATIONS (`annotations`) to the JSON file"
                }
            };
            return Err(missing_root(root, how));
        }
        let annotations = match &self.config.annotations {
            Some(path) => match read_json(path, "a JSON object of uid -> annotation")? {
                Value::Object(map) => map,
                _ => {
                    return Err(DatasetError::Read {
                        path: path.clone(),
                        message: "expected a JSON object of uid -> annotation".into(),
                    });
                }
            },
            None => serde_json::Map::new(),
        };
        let metadata = match &self.config.metadata {
            Some(dir) if !dir.is_dir() => {
                return Err(missing_root(
                    dir,
                    "`metadata` is the `metadata/` folder of github.com/Vision-CAIR/3DCoMPaT-v2 (it holds `classes.json`)",
                ));
            }
            Some(dir) => Some(CompatMetadata::read(dir)?),
            None => None,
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
                    let from_metadata = metadata
                        .as_ref()
                        .and_then(|m| m.class_of(&id))
                        .map(str::to_string);
                    if metadata.is_some() && from_metadata.is_none() {
                        items.problems.push(Problem {
                            item: id.clone(),
                            message: format!(
                                "no class for shape `{id}` in `labels.json` or its id prefix (expected `XX_YYY`, XX a hex index into `classes.json`)"
                            ),
                        });
                        continue;
                    }
                    let folder = || {
                        Path::new(&relative)
                            .parent()
                            .and_then(|p| p.file_name())
                            .map(|s| s.to_string_lossy().into_owned())
                    };
                    let category = from_metadata
                        .or_else(folder)
                        .unwrap_or_else(|| "object".into())
                        .replace('_', " ");
                    fields.insert("category".into(), category.clone().into());
                    fields.insert("object".into(), category.to_lowercase().into());
                    if let Some(parts) = metadata
                        .as_ref()
                        .and_then(|m| m.part_materials.get(&id))
                        .filter(|p| p.is_object())
                    {
                        fields.insert("part_categories".into(), parts.clone());
                    }
                    "a {category}, photorealistic"
                }
                Flavour::Objaverse => {
                    let annotation = annotations.get(&id);
                    let name = annotation
                        .and_then(|a| a.get("name"))
                        .and_then(|n| n.as_str())
                        .map(str::trim)
                        .filter(|n| !n.is_empty())
                        .unwrap_or("object")
                        .to_string();
                    let tags = names_of(annotation.and_then(|a| a.get("tags")));
                    let categories = names_of(annotation.and_then(|a| a.get("categories")));
                    fields.insert("name".into(), name.clone().into());
                    fields.insert("object".into(), name.to_lowercase().into());
                    fields.insert("tags".into(), tags.join(", ").into());
                    fields.insert("categories".into(), categories.join(", ").into());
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compat_classes_come_from_labels_or_the_id_prefix() {
        let metadata = CompatMetadata {
            classes: vec!["airplane".into(), "bag".into(), "chair".into()],
            labels: serde_json::json!({"deadb33f-dead-b33f-b33f-b33ff0000000": 1})
                .as_object()
                .cloned()
                .unwrap(),
            part_materials: serde_json::Map::new(),
        };
        assert_eq!(
            metadata.class_of("deadb33f-dead-b33f-b33f-b33ff0000000"),
            Some("bag")
        );
        assert_eq!(metadata.class_of("02_01f"), Some("chair"));
        assert_eq!(metadata.class_of("0f_000"), None, "index past the classes");
        assert_eq!(metadata.class_of("chair"), None);
    }

    #[test]
    fn annotation_names_accept_objects_and_strings() {
        let value = serde_json::json!([{"name": "chair", "slug": "chair"}, "wood", 3]);
        assert_eq!(names_of(Some(&value)), ["chair", "wood"]);
        assert!(names_of(None).is_empty());
    }
}
