//! Folders (or zips) of glTF shapes: `3dcompat` (3DCoMPaT's shapes) and
//! `objaverse` (the GLB files the `objaverse` downloader writes, plus an
//! annotations JSON). Part names come from the glTF node/mesh names when
//! `mesh.load` reads them with `parts = "group"` (what `workflows/3dcompat.toml` sets).
//!
//! The layouts, as checked against the datasets' own loaders:
//! - 3DCoMPaT++ (`Vision-CAIR/3DCoMPaT-v2`, `loaders/3D/compat3D.py` and
//!   `utils3D/gltf.py`): the shapes are `models/<XX_YYY>.gltf` inside
//!   `3DCoMPaT_ZIP.zip` (with `textures_map.json` and `styles/`); each part is
//!   a glTF node named by its fine part name (`seat`, `leg`, ...), and the
//!   images are placeholders the loader rewrites per style. The original
//!   3DCoMPaT (`Vision-CAIR/3DCoMPaT`, `compat_api/3D/compat3D.py`) has
//!   `raw_models.zip` with `<36-character model id>.glb` at its root. `root`
//!   is such a zip, or a folder of the unzipped `.gltf`/`.glb` files; from a zip,
//!   the shapes selected after the filters (and the buffers they name) are
//!   extracted into the cache, so nothing else is unpacked. `metadata` names the
//!   release's `metadata/` folder (see [`super::compat`]): classes and the
//!   parts' material truth; without it, the category is the shape's parent
//!   folder name (for folders sorted by class).
//! - Objaverse 1.0 (objaverse.allenai.org, "Objaverse 1.0 API"): the
//!   downloader writes `glbs/<000-NNN>/<uid>.glb` (32 hex digits) and
//!   `objaverse.load_annotations()` returns `uid -> {uid, name, tags: [{name,
//!   slug}], categories: [{name, slug}], ...}`; `annotations` is that mapping
//!   saved as JSON (`json.dump`). Tags given as plain strings are accepted too.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::Value;

use super::compat::{CompatMetadata, read_json};
use super::threedfuture::missing_root;
use super::{Dataset, DatasetError, Item, Items, Problem, check_id, render_template, slug};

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
    /// The folder of `.glb`/`.gltf` files (searched recursively), or (3dcompat)
    /// the release's zip (`3DCoMPaT_ZIP.zip`, `raw_models.zip`).
    root: PathBuf,
    /// Objaverse: the annotations JSON (uid -> {name, tags, categories}).
    #[serde(default)]
    annotations: Option<PathBuf>,
    /// 3DCoMPaT: the release's `metadata/` folder (see [`super::compat`]).
    #[serde(default)]
    metadata: Option<PathBuf>,
    /// A prompt template over item fields.
    #[serde(default)]
    prompt: Option<String>,
}

pub struct GlbFolder {
    flavour: Flavour,
    config: Config,
    /// Where shapes read from a zip are extracted.
    cache: PathBuf,
    allow_outside_root: bool,
}

impl GlbFolder {
    pub fn from_config(
        flavour: Flavour,
        config: Value,
        cache: &Path,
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
            cache: cache.join("datasets").join(name),
            allow_outside_root,
        })
    }
}

/// Whether a file name is a glTF shape (`.glb`, or `.gltf` as 3DCoMPaT++ ships them).
fn is_gltf(name: &Path) -> bool {
    name.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("glb") || e.eq_ignore_ascii_case("gltf"))
}

fn gltf_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            gltf_files(&path, out);
        } else if is_gltf(&path) {
            out.push(path);
        }
    }
}

/// Whether `root` names a zip archive rather than a folder.
fn is_zip(root: &Path) -> bool {
    root.is_file()
        && root
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("zip"))
}

fn open_zip(path: &Path) -> Result<zip::ZipArchive<std::fs::File>, DatasetError> {
    let read = |message: String| DatasetError::Read {
        path: path.to_path_buf(),
        message,
    };
    let file = std::fs::File::open(path).map_err(|e| read(e.to_string()))?;
    zip::ZipArchive::new(file).map_err(|e| read(format!("not a zip archive: {e}")))
}

/// The folder a zip's shapes are extracted to: named by the zip's name, size
/// and modification time (hashing a many-gigabyte archive on every plan would
/// cost more than the extraction saves).
fn extraction_dir(cache: &Path, zip: &Path) -> Result<PathBuf, DatasetError> {
    let meta = std::fs::metadata(zip).map_err(|e| DatasetError::Read {
        path: zip.to_path_buf(),
        message: e.to_string(),
    })?;
    let modified = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_secs());
    let stem = zip
        .file_stem()
        .map(|s| slug(&s.to_string_lossy()))
        .unwrap_or_default();
    Ok(cache.join(format!("{stem}-{}-{modified}", meta.len())))
}

/// The zip member `member` written to `dest` (atomically: a staging file renamed).
fn extract_member(
    archive: &mut zip::ZipArchive<std::fs::File>,
    member: &str,
    dest: &Path,
) -> Result<(), String> {
    if dest.is_file() {
        return Ok(());
    }
    let mut entry = archive
        .by_name(member)
        .map_err(|e| format!("`{member}`: {e}"))?;
    let dir = dest.parent().ok_or("no parent folder")?;
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create `{}`: {e}", dir.display()))?;
    let mut staging = tempfile::NamedTempFile::new_in(dir)
        .map_err(|e| format!("cannot write in `{}`: {e}", dir.display()))?;
    std::io::copy(&mut entry, &mut staging)
        .map_err(|e| format!("cannot extract `{member}`: {e}"))?;
    staging
        .persist(dest)
        .map_err(|e| format!("cannot write `{}`: {e}", dest.display()))?;
    Ok(())
}

/// The external buffers a `.gltf` names (not `data:` URIs), as relative paths.
fn external_buffers(gltf: &Path) -> Result<Vec<String>, String> {
    let text = std::fs::read(gltf).map_err(|e| e.to_string())?;
    let json: Value = serde_json::from_slice(&text).map_err(|e| format!("not glTF JSON: {e}"))?;
    let mut out = Vec::new();
    for uri in json["buffers"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|b| b["uri"].as_str())
        .filter(|uri| !uri.starts_with("data:"))
    {
        let path = Path::new(uri);
        if path.is_absolute()
            || uri.contains("://")
            || path
                .components()
                .any(|c| !matches!(c, std::path::Component::Normal(_)))
        {
            return Err(format!(
                "buffer `{uri}` is not a relative path inside the archive"
            ));
        }
        out.push(uri.to_string());
    }
    Ok(out)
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

impl Dataset for GlbFolder {
    fn items(&self) -> Result<Items, DatasetError> {
        let root = &self.config.root;
        let zipped = self.flavour == Flavour::ThreeDCompat && is_zip(root);
        if !zipped && !root.is_dir() {
            let how = match self.flavour {
                Flavour::ThreeDCompat => {
                    "download 3DCoMPaT++'s 3D shapes (`python download/download.py --outdir DIR --modality 3D_ZIP` from github.com/Vision-CAIR/3DCoMPaT-v2), and set THREEDCOMPAT_ROOT (or `root`) to `3DCoMPaT_ZIP.zip` (or the folder it unzips to) and THREEDCOMPAT_METADATA (`metadata`) to the repository's `metadata/` folder"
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
                    "`metadata` is the `metadata/` folder of github.com/Vision-CAIR/3DCoMPaT-v2 (3DCoMPaT++) or of github.com/Vision-CAIR/3DCoMPaT (the original release)",
                ));
            }
            Some(dir) => Some(CompatMetadata::read(dir)?),
            None => None,
        };
        // Shape paths relative to the item root: the folder, or the extraction folder.
        let (item_root, mut files) = if zipped {
            let archive = open_zip(root)?;
            let files: Vec<String> = archive
                .file_names()
                .filter_map(Result::ok)
                .map(|n| n.into_owned())
                .filter(|n| !n.ends_with('/') && !n.starts_with("__MACOSX/"))
                .filter(|n| is_gltf(Path::new(n)))
                .collect();
            (extraction_dir(&self.cache, root)?, files)
        } else {
            let mut paths = Vec::new();
            gltf_files(root, &mut paths);
            let files = paths
                .iter()
                .map(|p| {
                    p.strip_prefix(root)
                        .unwrap_or(p)
                        .to_string_lossy()
                        .replace('\\', "/")
                })
                .collect();
            (root.clone(), files)
        };
        files.sort();
        let mut items = Items::default();
        for relative in files {
            let id = Path::new(&relative)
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
                    if let Err(message) =
                        compat_fields(metadata.as_ref(), &id, &relative, &mut fields)
                    {
                        items.problems.push(Problem { item: id, message });
                        continue;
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
                root: item_root.clone(),
                allow_outside_root: self.allow_outside_root,
            });
        }
        Ok(items)
    }

    fn prepare(&self, items: Vec<Item>, problems: &mut Vec<Problem>) -> Vec<Item> {
        let root = &self.config.root;
        if !(self.flavour == Flavour::ThreeDCompat && is_zip(root)) || items.is_empty() {
            return items;
        }
        let mut archive = match open_zip(root) {
            Ok(archive) => archive,
            Err(err) => {
                problems.extend(items.iter().map(|item| Problem {
                    item: item.id.clone(),
                    message: err.to_string(),
                }));
                return Vec::new();
            }
        };
        let mut kept = Vec::with_capacity(items.len());
        for item in items {
            match extract_shape(&mut archive, &item) {
                Ok(()) => kept.push(item),
                Err(message) => problems.push(Problem {
                    item: item.id.clone(),
                    message: format!("`{}`: {message}", root.display()),
                }),
            }
        }
        kept
    }
}

/// The 3DCoMPaT fields of shape `id` (at `relative`): its class as `category`
/// and `object`, the release, and the parts' material truth if the metadata
/// has it (`part_categories`: part -> category, the first listed;
/// `part_category_choices`: part -> every listed category).
fn compat_fields(
    metadata: Option<&CompatMetadata>,
    id: &str,
    relative: &str,
    fields: &mut serde_json::Map<String, Value>,
) -> Result<(), String> {
    let category = match metadata {
        Some(metadata) => metadata.class_of(id)?.to_string(),
        None => Path::new(relative)
            .parent()
            .and_then(|p| p.file_name())
            .map_or_else(|| "object".into(), |s| s.to_string_lossy().into_owned()),
    };
    let category = category.replace('_', " ");
    fields.insert("category".into(), category.clone().into());
    fields.insert("object".into(), category.to_lowercase().into());
    if let Some(metadata) = metadata {
        fields.insert("release".into(), metadata.release.name().into());
        if let Some(choices) = metadata.truth_of(id)? {
            let first: serde_json::Map<String, Value> = choices
                .iter()
                .map(|(part, list)| (part.clone(), list[0].clone()))
                .collect();
            fields.insert("part_categories".into(), first.into());
            fields.insert("part_category_choices".into(), choices.into());
        }
    }
    Ok(())
}

/// Extracts an item's shape from the zip into its root, with the external
/// buffers a `.gltf` names: looked up beside it in the archive (the glTF
/// rule), else at the archive's root (where 3DCoMPaT++'s own loader resolves
/// the files a shape names).
fn extract_shape(archive: &mut zip::ZipArchive<std::fs::File>, item: &Item) -> Result<(), String> {
    let member = item.str_field("mesh").ok_or("no `mesh` field")?.to_string();
    let dest = item.root.join(&member);
    extract_member(archive, &member, &dest)?;
    if !member.to_ascii_lowercase().ends_with(".gltf") {
        return Ok(());
    }
    let folder = Path::new(&member).parent().unwrap_or(Path::new(""));
    for uri in external_buffers(&dest).map_err(|e| format!("`{member}`: {e}"))? {
        let beside = folder.join(&uri).to_string_lossy().replace('\\', "/");
        let source = if archive.index_for_name(&beside).is_some() {
            beside
        } else if archive.index_for_name(&uri).is_some() {
            uri.clone()
        } else {
            return Err(format!(
                "`{member}` names buffer `{uri}`, which is neither `{beside}` nor `{uri}` in the archive"
            ));
        };
        extract_member(
            archive,
            &source,
            &dest.parent().unwrap_or(&item.root).join(&uri),
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn annotation_names_accept_objects_and_strings() {
        let value = serde_json::json!([{"name": "chair", "slug": "chair"}, "wood", 3]);
        assert_eq!(names_of(Some(&value)), ["chair", "wood"]);
        assert!(names_of(None).is_empty());
    }

    #[test]
    fn external_buffers_stay_inside_the_archive() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("a.gltf");
        std::fs::write(
            &file,
            r#"{"buffers": [{"uri": "data:application/octet-stream;base64,AAAA"}, {"uri": "a.bin"}, {"byteLength": 4}]}"#,
        )
        .unwrap();
        assert_eq!(external_buffers(&file).unwrap(), ["a.bin"]);
        for bad in ["../x.bin", "/etc/passwd", "http://host/x.bin"] {
            std::fs::write(&file, format!(r#"{{"buffers": [{{"uri": "{bad}"}}]}}"#)).unwrap();
            assert!(external_buffers(&file).is_err(), "{bad}");
        }
    }
}
