//! `texpro-flow eval recover` as a library function with plain arguments:
//! the CLI parses flags into [`RecoverArgs`] and calls [`recover_command`].

use std::io::Write;
use std::path::{Path, PathBuf};

use super::recover::{CSV_HEADER, RecoverError, RecoverOptions, csv_rows, print_table, recover};
use crate::features::Builtin;
use crate::geometry::load::{LoadOptions, load};
use crate::material::library::Library;

/// What `eval recover` was asked.
#[derive(Debug, Clone)]
pub struct RecoverArgs {
    pub meshes: Vec<PathBuf>,
    pub options: RecoverOptions,
    /// Write every part's figures here (CSV, one row per part).
    pub csv: Option<PathBuf>,
    /// Write reference, start, fitted and relit images here, per mesh.
    pub out: Option<PathBuf>,
}

/// Why `eval recover` failed.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("`{path}`: {source}")]
    Mesh {
        path: PathBuf,
        source: crate::geometry::GeometryError,
    },
    #[error("`{path}`: {source}")]
    Recover { path: PathBuf, source: RecoverError },
    #[error("cannot write `{path}`: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

fn stem(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "mesh".into())
}

/// Runs the check on every mesh, prints a table per mesh to `out`, and
/// writes the CSV and images when asked.
pub fn recover_command(
    args: &RecoverArgs,
    library: &Library,
    out: &mut dyn Write,
) -> Result<(), EvalError> {
    let extractor = Builtin::new();
    let mut rows = vec![CSV_HEADER.to_string()];
    for path in &args.meshes {
        let (mesh, _) = load(path, &LoadOptions::default()).map_err(|source| EvalError::Mesh {
            path: path.clone(),
            source,
        })?;
        let report =
            recover(&mesh, library, &extractor, &args.options, |_, _| {}).map_err(|source| {
                EvalError::Recover {
                    path: path.clone(),
                    source,
                }
            })?;
        let name = stem(path);
        let io = |source| EvalError::Write {
            path: PathBuf::from("stdout"),
            source,
        };
        print_table(&name, &report, out).map_err(io)?;
        rows.extend(csv_rows(&name, &report));
        if let Some(dir) = &args.out {
            let dir = dir.join(&name);
            std::fs::create_dir_all(&dir).map_err(|source| EvalError::Write {
                path: dir.clone(),
                source,
            })?;
            for (label, image) in &report.images {
                let file = dir.join(format!("{label}.png"));
                image.to_rgb8().save(&file).map_err(|e| EvalError::Write {
                    path: file.clone(),
                    source: std::io::Error::other(e.to_string()),
                })?;
            }
        }
    }
    if let Some(csv) = &args.csv {
        std::fs::write(csv, rows.join("\n") + "\n").map_err(|source| EvalError::Write {
            path: csv.clone(),
            source,
        })?;
    }
    Ok(())
}
