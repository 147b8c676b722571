//! 3DCoMPaT's metadata, for the `3dcompat` dataset ([`super::glb_folder`]), in
//! both releases, which are never mixed:
//!
//! - 3DCoMPaT++ (`Vision-CAIR/3DCoMPaT-v2`, `metadata/`): `classes.json` (42
//!   class names, `bbq_grill` style); a shape id is `XX_YYY`, `XX` the hex
//!   index into it (`compat3D.py`: `int(shape_id[:2], 16)`); part -> material
//!   categories in `pm_map_fine.json` (fine parts, what the `.gltf` nodes are
//!   named) and `pm_map_coarse.json`, with lists as values
//!   (`{"00_001": {"airplane_body": ["metal"]}}`: every category the part takes
//!   across the shape's styles).
//! - The original 3DCoMPaT (`Vision-CAIR/3DCoMPaT`, `metadata/README.md`):
//!   `classes.json` (43 names, `bbq grill` style, with `rug`), `labels.json`
//!   (36-character model id -> class index) and `part_material_map.json` (model
//!   id -> `{part: material category}`, one string per part).

use std::path::{Path, PathBuf};

use serde_json::Value;

use super::DatasetError;

/// Which 3DCoMPaT release a metadata folder belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Release {
    /// The original 3DCoMPaT (ECCV 2022).
    V1,
    /// 3DCoMPaT++ (`3DCoMPaT_ZIP.zip`).
    V2,
}

impl Release {
    /// The release's name, as its authors write it.
    pub fn name(self) -> &'static str {
        match self {
            Release::V1 => "3DCoMPaT",
            Release::V2 => "3DCoMPaT++",
        }
    }

    /// How many classes the release's `classes.json` lists.
    fn class_count(self) -> usize {
        match self {
            Release::V1 => 43,
            Release::V2 => 42,
        }
    }
}

/// The part -> material truth of the 3DCoMPaT++ fine parts.
const V2_TRUTH: &str = "pm_map_fine.json";
/// The original release's part -> material truth.
const V1_TRUTH: &str = "part_material_map.json";
/// The original release's model id -> class index.
const V1_LABELS: &str = "labels.json";

/// The metadata of one release.
#[derive(Debug)]
pub struct CompatMetadata {
    pub release: Release,
    classes: Vec<String>,
    /// V1: model id -> class index.
    labels: serde_json::Map<String, Value>,
    /// Shape id -> its parts' material categories (one for V1, a list for V2).
    truth: serde_json::Map<String, Value>,
    dir: PathBuf,
}

pub(super) fn read_json(path: &Path, expected: &str) -> Result<Value, DatasetError> {
    let bytes = std::fs::read(path).map_err(|err| DatasetError::Read {
        path: path.to_path_buf(),
        message: err.to_string(),
    })?;
    serde_json::from_slice(&bytes).map_err(|err| DatasetError::Read {
        path: path.to_path_buf(),
        message: format!("expected {expected}: {err}"),
    })
}

fn read_object(
    path: &Path,
    expected: &str,
) -> Result<serde_json::Map<String, Value>, DatasetError> {
    match read_json(path, expected)? {
        Value::Object(map) => Ok(map),
        _ => Err(DatasetError::Read {
            path: path.to_path_buf(),
            message: format!("expected {expected}"),
        }),
    }
}

impl CompatMetadata {
    /// Reads a `metadata/` folder, telling the release by its files.
    pub fn read(dir: &Path) -> Result<Self, DatasetError> {
        let has = |file: &str| dir.join(file).is_file();
        let release = match (has(V2_TRUTH), has(V1_TRUTH) || has(V1_LABELS)) {
            (true, true) => {
                return Err(DatasetError::Config(format!(
                    "3dcompat: `{}` mixes the two releases: it has 3DCoMPaT++'s `{V2_TRUTH}` and the original 3DCoMPaT's `{V1_TRUTH}`/`{V1_LABELS}`; use the `metadata/` folder of one release",
                    dir.display()
                )));
            }
            (true, false) => Release::V2,
            (false, true) => Release::V1,
            (false, false) => {
                return Err(DatasetError::Config(format!(
                    "3dcompat: `{}` has neither 3DCoMPaT++'s `{V2_TRUTH}` nor the original 3DCoMPaT's `{V1_LABELS}` and `{V1_TRUTH}`; `metadata` is the release's `metadata/` folder",
                    dir.display()
                )));
            }
        };
        let classes_file = dir.join("classes.json");
        let classes: Vec<String> = match read_json(&classes_file, "a JSON array of class names")? {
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
        if classes.len() != release.class_count() {
            let other = match release {
                Release::V1 => Release::V2,
                Release::V2 => Release::V1,
            };
            let hint = if classes.len() == other.class_count() {
                format!(" (that is {}'s list: the releases are mixed)", other.name())
            } else {
                String::new()
            };
            return Err(DatasetError::Read {
                path: classes_file,
                message: format!(
                    "{} lists {} classes, this file {}{hint}",
                    release.name(),
                    release.class_count(),
                    classes.len()
                ),
            });
        }
        let (labels, truth) = match release {
            Release::V2 => (
                serde_json::Map::new(),
                read_object(
                    &dir.join(V2_TRUTH),
                    "a JSON object of shape id -> {part: [material categories]}",
                )?,
            ),
            Release::V1 => (
                read_object(
                    &dir.join(V1_LABELS),
                    "a JSON object of model id -> class index",
                )?,
                if has(V1_TRUTH) {
                    read_object(
                        &dir.join(V1_TRUTH),
                        "a JSON object of model id -> {part: material category}",
                    )?
                } else {
                    serde_json::Map::new()
                },
            ),
        };
        Ok(Self {
            release,
            classes,
            labels,
            truth,
            dir: dir.to_path_buf(),
        })
    }

    /// The class of a shape, or why it has none.
    pub fn class_of(&self, id: &str) -> Result<&str, String> {
        let index = match self.release {
            Release::V1 => self
                .labels
                .get(id)
                .ok_or_else(|| format!("shape `{id}` is not in `{V1_LABELS}`"))?
                .as_u64()
                .ok_or_else(|| format!("`{V1_LABELS}` gives shape `{id}` no class index"))?
                as usize,
            Release::V2 => id
                .split_once('_')
                .filter(|(prefix, rest)| prefix.len() == 2 && rest.len() == 3)
                .and_then(|(prefix, _)| usize::from_str_radix(prefix, 16).ok())
                .ok_or_else(|| {
                    format!(
                        "no class for shape `{id}`: 3DCoMPaT++ ids are `XX_YYY`, XX a hex index into `classes.json`"
                    )
                })?,
        };
        self.classes.get(index).map(String::as_str).ok_or_else(|| {
            format!(
                "shape `{id}` has class index {index}, but `classes.json` lists {}",
                self.classes.len()
            )
        })
    }

    /// The parts' material categories of a shape: part -> categories (one for
    /// the original release, every category its styles use for 3DCoMPaT++).
    pub fn truth_of(&self, id: &str) -> Result<Option<serde_json::Map<String, Value>>, String> {
        let Some(parts) = self.truth.get(id) else {
            return Ok(None);
        };
        let file = match self.release {
            Release::V1 => V1_TRUTH,
            Release::V2 => V2_TRUTH,
        };
        let bad = |what: &str| {
            format!(
                "`{}` gives shape `{id}` {what}; expected {}",
                self.dir.join(file).display(),
                match self.release {
                    Release::V1 => "{part: \"material category\"}",
                    Release::V2 => "{part: [\"material category\", ...]}",
                }
            )
        };
        let parts = parts.as_object().ok_or_else(|| bad("no object"))?;
        let mut out = serde_json::Map::new();
        for (part, value) in parts {
            let categories: Vec<Value> = match (self.release, value) {
                (Release::V1, Value::String(s)) => vec![Value::String(s.clone())],
                (Release::V2, Value::Array(list))
                    if !list.is_empty() && list.iter().all(Value::is_string) =>
                {
                    list.clone()
                }
                _ => return Err(bad(&format!("`{part}`: {value}"))),
            };
            out.insert(part.clone(), Value::Array(categories));
        }
        Ok(Some(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn folder(files: &[(&str, Value)]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for (name, value) in files {
            std::fs::write(dir.path().join(name), value.to_string()).unwrap();
        }
        dir
    }

    fn classes(n: usize) -> Value {
        json!((0..n).map(|i| format!("class_{i}")).collect::<Vec<_>>())
    }

    #[test]
    fn v2_classes_come_from_the_id_prefix_and_truth_is_lists() {
        let dir = folder(&[
            ("classes.json", classes(42)),
            (
                V2_TRUTH,
                json!({"0c_01a": {"seat": ["fabric", "leather"]}, "0c_bad": {"seat": "wood"}}),
            ),
        ]);
        let meta = CompatMetadata::read(dir.path()).unwrap();
        assert_eq!(meta.release, Release::V2);
        assert_eq!(meta.class_of("0c_01a"), Ok("class_12"));
        assert!(meta.class_of("2f_000").unwrap_err().contains("lists 42"));
        assert!(meta.class_of("chair").unwrap_err().contains("XX_YYY"));
        assert_eq!(
            meta.truth_of("0c_01a").unwrap().unwrap(),
            *json!({"seat": ["fabric", "leather"]}).as_object().unwrap()
        );
        assert!(
            meta.truth_of("0c_bad")
                .unwrap_err()
                .contains("[\"material category\"")
        );
        assert_eq!(meta.truth_of("0c_000"), Ok(None));
    }

    #[test]
    fn v1_classes_come_from_labels_and_truth_is_strings() {
        let id = "deadb33f-dead-b33f-b33f-b33ff0000000";
        let dir = folder(&[
            ("classes.json", classes(43)),
            (V1_LABELS, json!({ id: 29 })),
            (V1_TRUTH, json!({ id: {"base": "metal"} })),
        ]);
        let meta = CompatMetadata::read(dir.path()).unwrap();
        assert_eq!(meta.release, Release::V1);
        assert_eq!(meta.class_of(id), Ok("class_29"));
        assert!(
            meta.class_of("0c_01a")
                .unwrap_err()
                .contains("not in `labels.json`")
        );
        assert_eq!(
            meta.truth_of(id).unwrap().unwrap(),
            *json!({"base": ["metal"]}).as_object().unwrap()
        );
    }

    #[test]
    fn mixed_releases_are_refused() {
        let both = folder(&[
            ("classes.json", classes(42)),
            (V2_TRUTH, json!({})),
            (V1_LABELS, json!({})),
        ]);
        let err = CompatMetadata::read(both.path()).unwrap_err().to_string();
        assert!(err.contains("mixes the two releases"), "{err}");
        let v1_classes = folder(&[("classes.json", classes(43)), (V2_TRUTH, json!({}))]);
        let err = CompatMetadata::read(v1_classes.path())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("3DCoMPaT++ lists 42 classes, this file 43")
                && err.contains("the releases are mixed"),
            "{err}"
        );
        let neither = folder(&[("classes.json", classes(42))]);
        let err = CompatMetadata::read(neither.path())
            .unwrap_err()
            .to_string();
        assert!(err.contains("has neither"), "{err}");
    }
}
