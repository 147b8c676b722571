//! The `sweethome3d` dataset: Sweet Home 3D furniture libraries read directly
//! from their `.sh3f` files (zip archives with a `PluginFurnitureCatalog.properties`
//! catalogue and OBJ/MTL models). Debian's `sweethome3d-furniture` package
//! installs 820 models in five libraries under `/usr/share/sweethome3d/furniture/`.
//!
//! Each model's folder is extracted once into the cache (`datasets/sweethome3d/`),
//! so `mesh.load` reads ordinary files; the extraction is keyed by the library
//! file's digest, so a new library version is extracted afresh.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{Dataset, DatasetError, Item, Items, Problem, check_id, slug};

/// Where Debian's package installs the libraries.
pub const DEBIAN_FURNITURE: &str = "/usr/share/sweethome3d/furniture";

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// A folder of `.sh3f` files, or one `.sh3f` file.
    #[serde(default = "default_root")]
    root: PathBuf,
    /// Only libraries whose file stem is listed (e.g. `BlendSwap-CC-0`); empty = all.
    #[serde(default)]
    libraries: Vec<String>,
    /// A prompt template over item fields, e.g. `"a {name}, {category} furniture"`.
    #[serde(default = "default_prompt")]
    prompt: String,
}

fn default_root() -> PathBuf {
    PathBuf::from(DEBIAN_FURNITURE)
}

fn default_prompt() -> String {
    "a {name}, photorealistic".to_string()
}

pub struct SweetHome3d {
    config: Config,
    cache: PathBuf,
    allow_outside_root: bool,
}

impl SweetHome3d {
    pub fn from_config(
        config: serde_json::Value,
        cache: &Path,
        allow_outside_root: bool,
    ) -> Result<Self, DatasetError> {
        let config: Config = serde_json::from_value(config)
            .map_err(|err| DatasetError::Config(format!("sweethome3d: {err}")))?;
        Ok(Self {
            config,
            cache: cache.join("datasets/sweethome3d"),
            allow_outside_root,
        })
    }

    fn libraries(&self) -> Result<Vec<PathBuf>, DatasetError> {
        let root = &self.config.root;
        if !root.exists() {
            return Err(DatasetError::MissingRoot {
                path: root.clone(),
                hint: format!(
                    "install Debian's furniture libraries with `apt-get install sweethome3d-furniture` (they go to `{DEBIAN_FURNITURE}`), or set SWEETHOME3D_ROOT (or `root`) to a folder of `.sh3f` files"
                ),
            });
        }
        let mut files: Vec<PathBuf> = if root.is_file() {
            vec![root.clone()]
        } else {
            std::fs::read_dir(root)
                .map_err(|err| DatasetError::Read {
                    path: root.clone(),
                    message: err.to_string(),
                })?
                .flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.extension()
                        .is_some_and(|e| e.eq_ignore_ascii_case("sh3f"))
                })
                .collect()
        };
        files.sort();
        if !self.config.libraries.is_empty() {
            files.retain(|f| {
                f.file_stem().is_some_and(|s| {
                    self.config
                        .libraries
                        .iter()
                        .any(|l| *l == s.to_string_lossy())
                })
            });
        }
        Ok(files)
    }
}

impl Dataset for SweetHome3d {
    fn items(&self) -> Result<Items, DatasetError> {
        let mut items = Items::default();
        for library in self.libraries()? {
            match self.read_library(&library, &mut items) {
                Ok(()) => {}
                Err(message) => items.problems.push(Problem {
                    item: library.display().to_string(),
                    message,
                }),
            }
        }
        Ok(items)
    }
}

impl SweetHome3d {
    fn read_library(&self, library: &Path, items: &mut Items) -> Result<(), String> {
        let digest = crate::cache::hash_file(library)
            .map_err(|e| e.to_string())?
            .0;
        let stem = library
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let target = self
            .cache
            .join(format!("{}-{}", slug(&stem), &digest.as_str()[..12]));
        let file = std::fs::File::open(library).map_err(|e| format!("cannot open: {e}"))?;
        let mut archive =
            zip::ZipArchive::new(file).map_err(|e| format!("not a zip archive: {e}"))?;
        let catalogue = {
            let mut entry = archive
                .by_name("PluginFurnitureCatalog.properties")
                .map_err(|_| "has no `PluginFurnitureCatalog.properties`".to_string())?;
            let mut text = String::new();
            entry
                .read_to_string(&mut text)
                .map_err(|e| format!("cannot read the catalogue: {e}"))?;
            text
        };
        let properties = parse_properties(&catalogue);
        if !target.join(".complete").exists() {
            extract(&mut archive, &target)?;
        }
        let mut numbers: Vec<u32> = properties
            .keys()
            .filter_map(|k| k.strip_prefix("id#").and_then(|n| n.parse().ok()))
            .collect();
        numbers.sort_unstable();
        for n in numbers {
            let get = |key: &str| properties.get(&format!("{key}#{n}")).cloned();
            let Some(catalog_id) = get("id") else {
                continue;
            };
            let Some(model) = get("model") else {
                items.problems.push(Problem {
                    item: catalog_id,
                    message: format!("`{}` has no `model#{n}`", library.display()),
                });
                continue;
            };
            let id = slug(&catalog_id);
            if let Err(message) = check_id(&id) {
                items.problems.push(Problem {
                    item: catalog_id,
                    message,
                });
                continue;
            }
            let mesh = model.trim_start_matches('/').to_string();
            let name = get("name").unwrap_or_else(|| id.clone());
            let mut fields = serde_json::Map::new();
            fields.insert("id".into(), id.clone().into());
            fields.insert("mesh".into(), mesh.into());
            fields.insert("object".into(), name.to_lowercase().into());
            fields.insert("name".into(), name.into());
            fields.insert("catalog_id".into(), catalog_id.into());
            fields.insert("library".into(), stem.clone().into());
            for key in ["category", "creator", "tags", "width", "depth", "height"] {
                if let Some(value) = get(key) {
                    fields.insert(key.into(), value.into());
                }
            }
            let prompt = super::render_template(&self.config.prompt, &fields);
            fields.insert("prompt".into(), prompt.into());
            items.items.push(Item {
                id,
                fields,
                root: target.clone(),
                allow_outside_root: self.allow_outside_root,
            });
        }
        Ok(())
    }
}

/// Extracts every regular file of the archive under `target`, refusing entries
/// that would land outside it.
fn extract(archive: &mut zip::ZipArchive<std::fs::File>, target: &Path) -> Result<(), String> {
    let parent = target.parent().ok_or("no parent folder")?;
    std::fs::create_dir_all(parent)
        .map_err(|e| format!("cannot create `{}`: {e}", parent.display()))?;
    let staging = tempfile::Builder::new()
        .prefix(".extract-")
        .tempdir_in(parent)
        .map_err(|e| format!("cannot create a folder in `{}`: {e}", parent.display()))?;
    for index in 0..archive.len() {
        let mut entry = archive
            .by_index(index)
            .map_err(|e| format!("entry {index}: {e}"))?;
        if entry.is_dir() {
            continue;
        }
        let Some(relative) = entry.enclosed_name() else {
            continue; // an unsafe path (`..`, absolute): skipped
        };
        let dest = staging.path().join(relative);
        if let Some(dir) = dest.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| format!("cannot create `{}`: {e}", dir.display()))?;
        }
        let mut out = std::fs::File::create(&dest)
            .map_err(|e| format!("cannot write `{}`: {e}", dest.display()))?;
        std::io::copy(&mut entry, &mut out)
            .map_err(|e| format!("cannot extract `{}`: {e}", dest.display()))?;
    }
    std::fs::write(staging.path().join(".complete"), b"").map_err(|e| e.to_string())?;
    let staged = staging.keep();
    if std::fs::rename(&staged, target).is_err() {
        // Extracted by another process meanwhile.
        let _ = std::fs::remove_dir_all(&staged);
    }
    Ok(())
}

/// Parses Java `.properties` text: `key=value` or `key: value`, `#`/`!`
/// comments, backslash line continuations and `\uXXXX` escapes.
pub fn parse_properties(text: &str) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut logical = String::new();
    for raw in text.lines() {
        let line = raw.trim_start();
        if logical.is_empty() && (line.starts_with('#') || line.starts_with('!') || line.is_empty())
        {
            continue;
        }
        let trailing = line.chars().rev().take_while(|&c| c == '\\').count();
        if trailing % 2 == 1 {
            logical.push_str(&line[..line.len() - 1]);
            continue;
        }
        logical.push_str(line);
        let entry = std::mem::take(&mut logical);
        let split = entry
            .char_indices()
            .find(|&(i, c)| (c == '=' || c == ':') && !entry[..i].ends_with('\\'))
            .map(|(i, _)| i);
        let (key, value) = match split {
            Some(i) => (&entry[..i], &entry[i + 1..]),
            None => (entry.as_str(), ""),
        };
        out.insert(unescape(key.trim()), unescape(value.trim_start()));
    }
    out
}

fn unescape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c != '\\' {
            out.push(c);
            continue;
        }
        match chars.next() {
            Some('n') => out.push('\n'),
            Some('t') => out.push('\t'),
            Some('u') => {
                let hex: String = chars.by_ref().take(4).collect();
                if let Some(ch) = u32::from_str_radix(&hex, 16).ok().and_then(char::from_u32) {
                    out.push(ch);
                }
            }
            Some(other) => out.push(other),
            None => {}
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn properties_parse_like_java() {
        let props = parse_properties(
            "# comment\nid#1=Blend Swap CC-0#armchair\nname#1 = Arm\\u00e9chair\nlong=a \\\n  b\nmodel#1: /x/y.obj\n",
        );
        assert_eq!(props["id#1"], "Blend Swap CC-0#armchair");
        assert_eq!(props["name#1"], "Arméchair");
        assert_eq!(props["long"], "a b");
        assert_eq!(props["model#1"], "/x/y.obj");
    }
}

#[cfg(test)]
mod library_tests {
    use super::*;
    use crate::dataset::Dataset;
    use std::io::Write;

    /// A two-model `.sh3f` built from the real Blend Swap files in `shared/data`.
    fn library(dir: &Path) -> Option<PathBuf> {
        let data =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/sweethome3d/blendswap-cc-0");
        if !data.is_dir() {
            return None;
        }
        let path = dir.join("Test-Lib.sh3f");
        let mut zip = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        zip.start_file("PluginFurnitureCatalog.properties", options)
            .unwrap();
        zip.write_all(
            b"id=Test\nid#1=Blend Swap CC-0#table\nname#1=Table\ncategory#1=Living room\nmodel#1=/lib/table/table.obj\ncreator#1=x\n\nid#2=Blend Swap CC-0#lamp2\nname#2=Lamp\ncategory#2=Lights\nmodel#2=/lib/lamp2/lamp2.obj\n\nid#3=broken\nname#3=No model\n",
        )
        .unwrap();
        for model in ["table", "lamp2"] {
            for entry in std::fs::read_dir(data.join(model)).unwrap().flatten() {
                let name = format!("lib/{model}/{}", entry.file_name().to_string_lossy());
                zip.start_file(name, options).unwrap();
                zip.write_all(&std::fs::read(entry.path()).unwrap())
                    .unwrap();
            }
        }
        zip.start_file("../evil.txt", options).unwrap();
        zip.write_all(b"outside").unwrap();
        zip.finish().unwrap();
        Some(path)
    }

    #[test]
    fn reads_catalogue_and_extracts_models_safely() {
        let dir = tempfile::tempdir().unwrap();
        let Some(lib) = library(dir.path()) else {
            eprintln!("skipped: shared/data is not beside the checkout");
            return;
        };
        let cache = dir.path().join("cache");
        let dataset =
            SweetHome3d::from_config(serde_json::json!({ "root": lib }), &cache, false).unwrap();
        let items = dataset.items().unwrap();
        let ids: Vec<&str> = items.items.iter().map(|i| i.id.as_str()).collect();
        assert_eq!(ids, ["blend-swap-cc-0-table", "blend-swap-cc-0-lamp2"]);
        assert_eq!(items.problems.len(), 1, "{:?}", items.problems);
        let table = &items.items[0];
        assert_eq!(table.str_field("object"), Some("table"));
        assert_eq!(table.str_field("category"), Some("Living room"));
        assert_eq!(table.str_field("prompt"), Some("a Table, photorealistic"));
        let mesh = table.path_field("mesh").unwrap();
        assert!(mesh.is_file(), "{} was not extracted", mesh.display());
        assert!(mesh.with_file_name("table.mtl").is_file());
        assert!(!dir.path().join("evil.txt").exists() && !cache.join("datasets/evil.txt").exists());
    }

    #[test]
    fn a_missing_root_says_how_to_get_the_data() {
        let dataset = SweetHome3d::from_config(
            serde_json::json!({ "root": "/nonexistent/furniture" }),
            Path::new("/tmp"),
            false,
        )
        .unwrap();
        let err = dataset.items().unwrap_err().to_string();
        assert!(
            err.contains("apt-get install sweethome3d-furniture"),
            "{err}"
        );
    }
}
