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

use super::{Dataset, DatasetError, Item, Items, Problem, check_id, properties, slug};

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
        let (pieces, problems) = pieces(&mut archive, library, &stem)?;
        items.problems.extend(problems);
        if !target.join(".complete").exists() {
            extract(&mut archive, &target)?;
        }
        for mut fields in pieces {
            let prompt = super::render_template(&self.config.prompt, &fields);
            fields.insert("prompt".into(), prompt.into());
            items.items.push(Item {
                id: fields["id"].as_str().unwrap_or_default().to_string(),
                fields,
                root: target.clone(),
                allow_outside_root: self.allow_outside_root,
            });
        }
        Ok(())
    }
}

/// An item's fields.
type Fields = serde_json::Map<String, serde_json::Value>;

/// The item fields (all but the prompt) of every piece of a library's
/// catalogue, as Sweet Home 3D reads them, and the pieces it cannot use.
fn pieces(
    archive: &mut zip::ZipArchive<std::fs::File>,
    library: &Path,
    stem: &str,
) -> Result<(Vec<Fields>, Vec<Problem>), String> {
    let catalogue = {
        let mut entry = archive
            .by_name(CATALOGUE)
            .map_err(|_| format!("has no `{CATALOGUE}`"))?;
        let mut bytes = Vec::new();
        entry
            .read_to_end(&mut bytes)
            .map_err(|e| format!("cannot read `{CATALOGUE}`: {e}"))?;
        properties::parse(&properties::decode(&bytes)).map_err(|e| format!("`{CATALOGUE}`, {e}"))?
    };
    let mut out = Vec::new();
    let mut problems = Vec::new();
    let mut ids = std::collections::BTreeSet::new();
    // Sweet Home 3D reads `name#1`, `name#2`, ... up to the first missing one.
    let mut n = 1;
    while let Some(name) = catalogue.get(&format!("name#{n}")) {
        match piece(&catalogue, n, name, stem) {
            Ok(mut fields) => {
                let model = fields["mesh"].as_str().unwrap_or_default().to_string();
                if archive.index_for_name(&model).is_none() {
                    problems.push(Problem {
                        item: fields["id"].as_str().unwrap_or_default().to_string(),
                        message: format!(
                            "`{}`: `model#{n}` names `/{model}`, which the library does not hold",
                            library.display()
                        ),
                    });
                    n += 1;
                    continue;
                }
                // Pieces without an `id#N` are named by library and name;
                // homonyms are numbered, as Sweet Home 3D numbers them.
                if !catalogue.contains_key(&format!("id#{n}")) {
                    let base = fields["id"].as_str().unwrap_or_default().to_string();
                    let mut id = base.clone();
                    let mut k = 1;
                    while ids.contains(&id) {
                        k += 1;
                        id = format!("{base}-{k}");
                    }
                    fields.insert("id".into(), id.into());
                }
                ids.insert(fields["id"].as_str().unwrap_or_default().to_string());
                out.push(fields);
            }
            Err((item, message)) => problems.push(Problem {
                item,
                message: format!("`{}`: {message}", library.display()),
            }),
        }
        n += 1;
    }
    let unread: Vec<&str> = catalogue
        .keys()
        .filter(|k| {
            k.strip_prefix("name#")
                .and_then(|i| i.parse::<u32>().ok())
                .is_some_and(|i| i > n)
        })
        .map(String::as_str)
        .collect();
    if !unread.is_empty() {
        problems.push(Problem {
            item: library.display().to_string(),
            message: format!(
                "`{CATALOGUE}` has no `name#{n}`, so Sweet Home 3D reads no further; {} later piece(s) skipped ({}{})",
                unread.len(),
                unread[..unread.len().min(3)].join(", "),
                if unread.len() > 3 { ", ..." } else { "" }
            ),
        });
    }
    Ok((out, problems))
}

/// The catalogue file of a furniture library.
const CATALOGUE: &str = "PluginFurnitureCatalog.properties";

/// The item fields of piece `n` (named `name`) of a catalogue, or the item it
/// would have been and why it cannot be used.
fn piece(
    catalogue: &BTreeMap<String, String>,
    n: u32,
    name: &str,
    library: &str,
) -> Result<Fields, (String, String)> {
    let get = |key: &str| catalogue.get(&format!("{key}#{n}"));
    let catalog_id = get("id").cloned();
    let shown = catalog_id
        .clone()
        .unwrap_or_else(|| format!("{library}#{name}"));
    let fail = |message: String| (shown.clone(), message);
    let id = slug(&shown);
    check_id(&id).map_err(|e| fail(format!("piece `name#{n}`: {e}")))?;
    let model = get("model").ok_or_else(|| fail(format!("piece `name#{n}` has no `model#{n}`")))?;
    let mut fields = serde_json::Map::new();
    fields.insert("id".into(), id.into());
    fields.insert("mesh".into(), model.trim_start_matches('/').into());
    fields.insert("object".into(), name.to_lowercase().into());
    fields.insert("name".into(), name.into());
    if let Some(catalog_id) = catalog_id {
        fields.insert("catalog_id".into(), catalog_id.into());
    }
    fields.insert("library".into(), library.into());
    for key in ["category", "creator", "tags", "width", "depth", "height"] {
        if let Some(value) = get(key) {
            fields.insert(key.into(), value.as_str().into());
        }
    }
    if let Some(text) = get("modelRotation") {
        let rotation = model_rotation(text).ok_or_else(|| {
            fail(format!(
                "`modelRotation#{n}` = `{text}` is not a 3x3 matrix (9 numbers separated by spaces)"
            ))
        })?;
        fields.insert(MODEL_ROTATION_FIELD.into(), rotation.to_vec().into());
    }
    Ok(fields)
}

/// The item field holding a piece's `modelRotation`: 9 numbers, the rows of the
/// matrix Sweet Home 3D applies to the model's points (`p' = M p`) before use.
pub const MODEL_ROTATION_FIELD: &str = "model_rotation";

/// Parses a `modelRotation#N` value: 9 numbers separated by spaces, row by row
/// (`DefaultFurnitureCatalog.getModelRotation` reads them into a row-major
/// `float[3][3]`, which Java3D's `Matrix3f` applies to column vectors).
fn model_rotation(text: &str) -> Option<[f32; 9]> {
    let values: Vec<f32> = text
        .split_whitespace()
        .map(|w| w.parse::<f32>().ok().filter(|v| v.is_finite()))
        .collect::<Option<_>>()?;
    values.try_into().ok()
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

#[cfg(test)]
mod library_tests {
    use super::*;
    use crate::dataset::Dataset;
    use std::io::Write;

    /// The CLI tests' catalogue (real BlendSwap-CC-0 entries in ISO-8859-1,
    /// CRLF) and, after it, a piece without `id#N` whose name has a `\u20ac`
    /// escape and a Latin-1 `ô` (as Scopia's `Bill 10\u20ac` and `Frame Hôi
    /// An`) and a continued `category`, a piece without a model, a bad
    /// `modelRotation`, and a piece after a gap in the numbering.
    fn catalogue() -> Vec<u8> {
        let mut bytes =
            include_bytes!("../../tests/fixtures/PluginFurnitureCatalog.properties").to_vec();
        bytes.extend_from_slice(
            b"\r
name#3=Lamp H\xf4i An 10\\u20ac\r
category  :  Lights\r
category#3 = Lights \\\r
    and lamps\r
model#3=/lamp2/lamp2.obj\r
\r
id#4=broken\r
name#4=No model\r
\r
id#5=Blend Swap CC-0#rotated\r
name#5=Bad rotation\r
model#5=/table/table.obj\r
modelRotation#5=1 0 0 0 1 0\r
\r
id#7=Blend Swap CC-0#after-gap\r
name#7=After the gap\r
model#7=/table/table.obj\r
",
        );
        bytes
    }

    /// A `.sh3f` with that catalogue and the real Blend Swap table and lamp
    /// from `shared/data`, plus an entry that would escape the extraction folder.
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
        zip.start_file(CATALOGUE, options).unwrap();
        zip.write_all(&catalogue()).unwrap();
        for model in ["table", "lamp2"] {
            for entry in std::fs::read_dir(data.join(model)).unwrap().flatten() {
                let name = format!("{model}/{}", entry.file_name().to_string_lossy());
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
    fn reads_a_latin1_catalogue_and_extracts_models_safely() {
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
        assert_eq!(
            ids,
            [
                "blend-swap-cc-0-table",
                "blend-swap-cc-0-lamp2",
                "test-lib-lamp-h-i-an-10"
            ]
        );
        let table = &items.items[0];
        assert_eq!(table.str_field("object"), Some("table"));
        assert_eq!(table.str_field("category"), Some("Living room"));
        assert_eq!(table.str_field("creator"), Some("MZiemys"));
        assert_eq!(table.str_field("prompt"), Some("a Table, photorealistic"));
        assert_eq!(
            table.fields[MODEL_ROTATION_FIELD][4].as_f64().unwrap() as f32,
            0.9998417
        );
        let mesh = table.path_field("mesh").unwrap();
        assert!(mesh.is_file(), "{} was not extracted", mesh.display());
        assert!(mesh.with_file_name("table.mtl").is_file());
        assert!(!dir.path().join("evil.txt").exists() && !cache.join("datasets/evil.txt").exists());

        let lamp = &items.items[2];
        assert_eq!(lamp.str_field("name"), Some("Lamp Hôi An 10€"));
        assert_eq!(lamp.str_field("category"), Some("Lights and lamps"));
        assert!(!lamp.fields.contains_key("catalog_id"));
        assert!(!lamp.fields.contains_key(MODEL_ROTATION_FIELD));

        let problems: Vec<(&str, &str)> = items
            .problems
            .iter()
            .map(|p| (p.item.as_str(), p.message.as_str()))
            .collect();
        assert_eq!(problems.len(), 3, "{problems:?}");
        assert_eq!(problems[0].0, "broken");
        assert!(problems[0].1.contains("has no `model#4`"), "{problems:?}");
        assert_eq!(problems[1].0, "Blend Swap CC-0#rotated");
        assert!(problems[1].1.contains("`modelRotation#5` = `1 0 0 0 1 0`"));
        assert!(
            problems[2].1.contains("no `name#6`") && problems[2].1.contains("name#7"),
            "{problems:?}"
        );
    }

    #[test]
    fn a_malformed_catalogue_names_the_library_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("Bad.sh3f");
        let mut zip = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
        zip.start_file(CATALOGUE, zip::write::SimpleFileOptions::default())
            .unwrap();
        zip.write_all(b"id#1=x\nname#1=Bad \\u20g\n").unwrap();
        zip.finish().unwrap();
        let dataset = SweetHome3d::from_config(
            serde_json::json!({ "root": path }),
            &dir.path().join("cache"),
            false,
        )
        .unwrap();
        let items = dataset.items().unwrap();
        assert!(items.items.is_empty());
        let message = &items.problems[0].message;
        assert!(
            items.problems[0].item.ends_with("Bad.sh3f")
                && message.contains("PluginFurnitureCatalog.properties")
                && message.contains("line 2"),
            "{message}"
        );
    }

    #[test]
    fn model_rotations_are_nine_numbers() {
        assert_eq!(
            model_rotation("0 0 1 -1 0 0 0 -1 0"),
            Some([0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0])
        );
        for bad in [
            "1 0 0 0 1 0 0 0",
            "1 0 0 0 1 0 0 0 1 0",
            "1 0 0 0 x 0 0 0 1",
            "NaN 0 0 0 1 0 0 0 1",
        ] {
            assert_eq!(model_rotation(bad), None, "{bad}");
        }
    }

    /// Debian's five libraries (`apt-get install sweethome3d-furniture`, which
    /// CI does): every piece of every catalogue is read, and its model is in
    /// the library. Only the catalogues are read, nothing is extracted.
    #[test]
    fn every_piece_of_the_debian_libraries_is_read() {
        let root = Path::new(DEBIAN_FURNITURE);
        if !root.is_dir() {
            eprintln!("skipped: `{DEBIAN_FURNITURE}` is not installed");
            return;
        }
        let mut counts = Vec::new();
        for entry in std::fs::read_dir(root).unwrap().flatten() {
            let path = entry.path();
            if path.extension().is_none_or(|e| e != "sh3f") {
                continue;
            }
            let stem = path.file_stem().unwrap().to_string_lossy().into_owned();
            let mut archive = zip::ZipArchive::new(std::fs::File::open(&path).unwrap()).unwrap();
            let (pieces, problems) = pieces(&mut archive, &path, &stem).unwrap();
            assert!(problems.is_empty(), "{stem}: {problems:?}");
            counts.push((stem, pieces.len()));
        }
        counts.sort();
        let expected = [
            ("BlendSwap-CC-0", 175),
            ("BlendSwap-CC-BY", 135),
            ("KatorLegaz", 90),
            ("Reallusion", 25),
            ("Scopia", 395),
        ];
        let counts: Vec<(&str, usize)> = counts.iter().map(|(s, n)| (s.as_str(), *n)).collect();
        assert_eq!(counts, expected, "sweethome3d-furniture 1.8's libraries");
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
