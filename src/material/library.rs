//! The material library: the graphs under `materials/<category>/<name>.toml`,
//! embedded in the binary, plus any user folder of graph files.
//!
//! The embedded list lives in [`embedded`](super::embedded) (one
//! `include_str!` per file); a test keeps it in step with the folder.

use super::graph::{Graph, GraphError};
use crate::cache::BlobDigest;
use std::path::{Path, PathBuf};

/// The material categories the agent may answer, as in the paper (section 3.3:
/// "19 categories including asphalt, bricks, ceramics, concrete, fabric, ...").
pub const CATEGORIES: [&str; 19] = [
    "asphalt",
    "bricks",
    "ceramic",
    "concrete",
    "fabric",
    "ground",
    "leather",
    "marble",
    "metal",
    "organic",
    "paper",
    "parquet",
    "paving",
    "plaster",
    "plastic",
    "stone",
    "terracotta",
    "tiles",
    "wood",
];

/// Why the library could not be assembled.
#[derive(Debug, thiserror::Error)]
pub enum LibraryError {
    #[error(transparent)]
    Graph(#[from] Box<GraphError>),
    #[error("cannot read material folder `{path}`: {source}")]
    Dir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("`{origin}`: material `{name}` is also defined by `{other}`")]
    Duplicate {
        origin: String,
        name: String,
        other: String,
    },
}

/// One material of the library.
#[derive(Debug, Clone)]
pub struct Entry {
    pub graph: Graph,
    /// Where it came from: `materials/<category>/<name>.toml` or a user path.
    pub origin: String,
}

/// A set of materials, looked up by name.
#[derive(Debug, Clone)]
pub struct Library {
    entries: Vec<Entry>,
    categories: Vec<String>,
}

impl Library {
    /// The materials embedded in the binary.
    pub fn embedded() -> Result<Self, LibraryError> {
        let mut lib = Self {
            entries: Vec::new(),
            categories: CATEGORIES.iter().map(|c| c.to_string()).collect(),
        };
        for (path, text) in super::embedded::FILES {
            let origin = format!("materials/{path}");
            lib.push(
                Graph::from_toml_str(text, &origin).map_err(Box::new)?,
                origin,
                false,
            )?;
        }
        Ok(lib)
    }

    /// The embedded materials plus every `*.toml` under `dir` (searched one
    /// level of sub-folders deep); a user material with an embedded name
    /// replaces it, and a new category is added to the list.
    pub fn with_user_dir(dir: &Path) -> Result<Self, LibraryError> {
        Self::with_user_dir_onto(Self::embedded()?, dir)
    }

    /// `lib` plus the materials of `dir`, as [`Library::with_user_dir`] adds them.
    pub fn with_user_dir_onto(mut lib: Self, dir: &Path) -> Result<Self, LibraryError> {
        let mut files = Vec::new();
        collect_toml(dir, 1, &mut files)?;
        files.sort();
        let mut seen: Vec<(String, String)> = Vec::new();
        for f in files {
            let graph = Graph::load(&f).map_err(Box::new)?;
            let origin = f.display().to_string();
            if let Some((_, other)) = seen.iter().find(|(n, _)| *n == graph.meta.name) {
                return Err(LibraryError::Duplicate {
                    origin,
                    name: graph.meta.name.clone(),
                    other: other.clone(),
                });
            }
            seen.push((graph.meta.name.clone(), origin.clone()));
            lib.push(graph, origin, true)?;
        }
        Ok(lib)
    }

    fn push(&mut self, graph: Graph, origin: String, replace: bool) -> Result<(), LibraryError> {
        if !self.categories.contains(&graph.meta.category) {
            self.categories.push(graph.meta.category.clone());
        }
        if let Some(e) = self
            .entries
            .iter_mut()
            .find(|e| e.graph.meta.name == graph.meta.name)
        {
            if !replace {
                return Err(LibraryError::Duplicate {
                    origin,
                    name: graph.meta.name.clone(),
                    other: e.origin.clone(),
                });
            }
            *e = Entry { graph, origin };
            return Ok(());
        }
        self.entries.push(Entry { graph, origin });
        Ok(())
    }

    /// Every material, in category then name order for the embedded ones.
    pub fn materials(&self) -> &[Entry] {
        &self.entries
    }

    /// Category names: the 19 built-in ones, then any that user materials add.
    pub fn categories(&self) -> &[String] {
        &self.categories
    }

    /// The digest of the library that [`Library::embedded`] and then
    /// [`Library::with_user_dir_onto`] for each of `user_dirs` assemble: of
    /// every graph file's name and text, embedded ones first, then each
    /// folder's in order (later folders override earlier ones). Names inside
    /// a folder are relative to it, so the digest does not depend on where
    /// the folder lies.
    pub fn digest(user_dirs: &[PathBuf]) -> Result<BlobDigest, LibraryError> {
        // Every field is length-prefixed, so no two libraries serialise alike.
        let mut bytes = Vec::new();
        let mut field = |data: &[u8]| {
            bytes.extend_from_slice(&(data.len() as u64).to_le_bytes());
            bytes.extend_from_slice(data);
        };
        for (path, text) in super::embedded::FILES {
            field(path.as_bytes());
            field(text.as_bytes());
        }
        for dir in user_dirs {
            field(b"user folder");
            let mut files = Vec::new();
            collect_toml(dir, 1, &mut files)?;
            files.sort();
            for file in files {
                let text = std::fs::read(&file).map_err(|source| LibraryError::Dir {
                    path: file.clone(),
                    source,
                })?;
                let name = file.strip_prefix(dir).unwrap_or(&file);
                field(name.to_string_lossy().replace('\\', "/").as_bytes());
                field(&text);
            }
        }
        Ok(BlobDigest::of(&bytes))
    }

    /// The material called `name`.
    pub fn get(&self, name: &str) -> Option<&Entry> {
        self.entries.iter().find(|e| e.graph.meta.name == name)
    }

    /// The materials of one category.
    pub fn in_category<'a>(&'a self, category: &'a str) -> impl Iterator<Item = &'a Entry> + 'a {
        self.entries
            .iter()
            .filter(move |e| e.graph.meta.category == category)
    }
}

fn collect_toml(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<(), LibraryError> {
    let err = |source| LibraryError::Dir {
        path: dir.to_path_buf(),
        source,
    };
    for entry in std::fs::read_dir(dir).map_err(err)? {
        let path = entry.map_err(err)?.path();
        if path.is_dir() {
            if depth > 0 {
                collect_toml(&path, depth - 1, out)?;
            }
        } else if path.extension().is_some_and(|e| e == "toml") {
            out.push(path);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_list_matches_the_materials_folder() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("materials");
        let mut files = Vec::new();
        collect_toml(&root, 1, &mut files).expect("materials folder");
        let mut on_disk: Vec<String> = files
            .iter()
            .map(|f| {
                f.strip_prefix(&root)
                    .expect("under root")
                    .to_string_lossy()
                    .replace('\\', "/")
            })
            .collect();
        on_disk.sort();
        let mut listed: Vec<String> = super::super::embedded::FILES
            .iter()
            .map(|(p, _)| p.to_string())
            .collect();
        listed.sort();
        assert_eq!(listed, on_disk, "regenerate src/material/embedded.rs");
    }

    #[test]
    fn library_covers_every_category_with_three_materials_in_the_right_folders() {
        let lib = Library::embedded().expect("embedded library loads");
        for cat in CATEGORIES {
            let n = lib.in_category(cat).count();
            assert!(n >= 3, "category `{cat}` has {n} materials");
        }
        for e in lib.materials() {
            let m = &e.graph.meta;
            assert!(
                CATEGORIES.contains(&m.category.as_str()),
                "`{}`: unknown category `{}`",
                e.origin,
                m.category
            );
            assert_eq!(
                e.origin,
                format!("materials/{}/{}.toml", m.category, m.name),
                "file name and metadata disagree"
            );
            assert!(
                !m.description.is_empty(),
                "`{}` has no description",
                e.origin
            );
        }
    }

    #[test]
    fn user_dir_adds_and_replaces_materials() {
        let dir = tempfile::tempdir().expect("tempdir");
        let text = "[material]\nname = \"my_blue\"\ncategory = \"paint\"\ndescription = \"d\"\n[output]\nbasecolor = [0.1, 0.2, 0.9]\nnormal = [0.5, 0.5, 1.0]\nroughness = 0.5\nmetallic = 0.0\n";
        std::fs::write(dir.path().join("blue.toml"), text).expect("write");
        let lib = Library::with_user_dir(dir.path()).expect("loads");
        assert!(lib.get("my_blue").is_some());
        assert!(lib.categories().iter().any(|c| c == "paint"));
        assert_eq!(
            lib.materials().len(),
            Library::embedded().expect("loads").materials().len() + 1
        );
    }
}
