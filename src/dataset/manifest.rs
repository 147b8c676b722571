//! The `manifest` dataset: a JSONL file, one object per line with at least `id`.
//! Paths in it are relative to the manifest's folder.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{Dataset, DatasetError, Item, Items, Problem, check_id};

/// The largest manifest line, so a binary file fails fast instead of filling memory.
const MAX_LINE_BYTES: usize = 1 << 20;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// The JSONL file (resolved against the workflow file that sets it).
    path: PathBuf,
}

pub struct Manifest {
    path: PathBuf,
    allow_outside_root: bool,
}

impl Manifest {
    pub fn from_config(
        config: serde_json::Value,
        allow_outside_root: bool,
    ) -> Result<Self, DatasetError> {
        let config: Config = serde_json::from_value(config).map_err(|err| {
            DatasetError::Config(format!("manifest: {err} (a manifest dataset takes `path`)"))
        })?;
        Ok(Self {
            path: config.path,
            allow_outside_root,
        })
    }
}

impl Dataset for Manifest {
    fn items(&self) -> Result<Items, DatasetError> {
        let text = std::fs::read(&self.path).map_err(|err| DatasetError::Read {
            path: self.path.clone(),
            message: err.to_string(),
        })?;
        let root = self
            .path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        let shown = self.path.display();
        let mut items = Items::default();
        for (index, line) in text.split(|&b| b == b'\n').enumerate() {
            let number = index + 1;
            let at = format!("{shown}:{number}");
            let line = match std::str::from_utf8(line) {
                Ok(line) => line.trim(),
                Err(_) => {
                    items.problems.push(Problem {
                        item: at,
                        message: "the line is not UTF-8 text".into(),
                    });
                    continue;
                }
            };
            if line.is_empty() {
                continue;
            }
            if line.len() > MAX_LINE_BYTES {
                items.problems.push(Problem {
                    item: at,
                    message: format!("the line is {} bytes; at most {MAX_LINE_BYTES}", line.len()),
                });
                continue;
            }
            let fields = match serde_json::from_str::<serde_json::Value>(line) {
                Ok(serde_json::Value::Object(fields)) => fields,
                Ok(other) => {
                    let what = match other {
                        serde_json::Value::Array(_) => "an array",
                        serde_json::Value::String(_) => "a string",
                        _ => "not an object",
                    };
                    items.problems.push(Problem {
                        item: at,
                        message: format!("expected a JSON object with an `id`, found {what}"),
                    });
                    continue;
                }
                Err(err) => {
                    items.problems.push(Problem {
                        item: at,
                        message: format!("invalid JSON: {err}"),
                    });
                    continue;
                }
            };
            let id = match fields.get("id") {
                Some(serde_json::Value::String(id)) => id.clone(),
                Some(serde_json::Value::Number(n)) => n.to_string(),
                Some(_) => {
                    items.problems.push(Problem {
                        item: at,
                        message: "`id` must be a string".into(),
                    });
                    continue;
                }
                None => {
                    items.problems.push(Problem {
                        item: at,
                        message: "the object has no `id` field".into(),
                    });
                    continue;
                }
            };
            if let Err(message) = check_id(&id) {
                items.problems.push(Problem { item: at, message });
                continue;
            }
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
    fn bad_lines_are_problems_and_good_lines_items() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.jsonl");
        std::fs::write(
            &path,
            "{\"id\": \"a\", \"mesh\": \"a.obj\"}\n\n{\"mesh\": \"b.obj\"}\nnot json\n{\"id\": \"../x\"}\n[1]\n{\"id\": 7}\n",
        )
        .unwrap();
        let manifest = Manifest {
            path: path.clone(),
            allow_outside_root: false,
        };
        let items = manifest.items().unwrap();
        let ids: Vec<&str> = items.items.iter().map(|i| i.id.as_str()).collect();
        assert_eq!(ids, ["a", "7"]);
        assert_eq!(items.items[0].root, dir.path());
        let messages: Vec<String> = items
            .problems
            .iter()
            .map(|p| format!("{}: {}", p.item, p.message))
            .collect();
        assert_eq!(messages.len(), 4, "{messages:?}");
        assert!(
            messages[0].ends_with("m.jsonl:3: the object has no `id` field"),
            "{messages:?}"
        );
        assert!(messages[1].contains(":4: invalid JSON"), "{messages:?}");
        assert!(messages[2].contains(":5: id `../x`"), "{messages:?}");
        assert!(
            messages[3].contains(":6: expected a JSON object"),
            "{messages:?}"
        );
    }
}
