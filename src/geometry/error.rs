//! The one error type of the geometry module.
//!
//! Every variant names the file (or the in-memory item) it is about and what was
//! expected, so that a stage can report it for that item and the run can go on.

use std::path::PathBuf;

/// What can go wrong when loading, converting, storing or rendering a mesh.
#[derive(Debug, thiserror::Error)]
pub enum GeometryError {
    /// The file could not be read or written.
    #[error("cannot access `{}`: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// The file extension names no format we read.
    #[error("`{}` has an unsupported mesh format (expected `.obj`, `.gltf` or `.glb`)", path.display())]
    UnsupportedFormat { path: PathBuf },

    /// An OBJ file that tobj (or our own scan) could not parse.
    #[error("`{}` is not a readable OBJ file: {reason}", path.display())]
    Obj { path: PathBuf, reason: String },

    /// A glTF or GLB file that could not be parsed or whose buffers are missing.
    #[error("`{}` is not a readable glTF file: {reason}", path.display())]
    Gltf { path: PathBuf, reason: String },

    /// A face refers to a vertex that does not exist.
    #[error("`{}`: face {face} refers to vertex {index}, but there are only {count} vertices", path.display())]
    IndexOutOfRange {
        path: PathBuf,
        face: usize,
        index: u64,
        count: usize,
    },

    /// A vertex coordinate is NaN or infinite.
    #[error("`{}`: vertex {index} has a non-finite coordinate {value:?}", path.display())]
    NonFinite {
        path: PathBuf,
        index: usize,
        value: [f32; 3],
    },

    /// A model rotation that is not invertible (it would flatten the model).
    #[error("`{}`: the model rotation {rows:?} (rows of a 3x3 matrix) is singular or not finite", path.display())]
    BadRotation { path: PathBuf, rows: [f32; 9] },

    /// Nothing to render: no faces at all, or only degenerate ones.
    #[error("`{}` has no faces{detail}", path.display())]
    NoFaces { path: PathBuf, detail: String },

    /// More triangles than the configured limit.
    #[error("`{}` has {count} triangles, more than the limit of {limit} (param `max_triangles`)", path.display())]
    TooManyTriangles {
        path: PathBuf,
        count: usize,
        limit: usize,
    },

    /// More parts than a 16-bit part mask can hold.
    #[error("`{}` has {count} parts, more than the {limit} a 16-bit part mask can hold", path.display())]
    TooManyParts {
        path: PathBuf,
        count: usize,
        limit: usize,
    },

    /// A per-face label file that does not fit the mesh.
    #[error("label file `{}`: {reason}", path.display())]
    Labels { path: PathBuf, reason: String },

    /// A binary mesh file that is truncated, corrupt or of another version.
    #[error("mesh file `{}`: {reason}", path.display())]
    MeshFile { path: PathBuf, reason: String },

    /// An image that could not be encoded.
    #[error("cannot encode image `{name}`: {reason}")]
    Image { name: String, reason: String },

    /// Parameters that make no sense (e.g. an empty view grid).
    #[error("invalid parameter `{name}`: {reason}")]
    Param { name: String, reason: String },
}

impl GeometryError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        GeometryError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn param(name: &str, reason: impl Into<String>) -> Self {
        GeometryError::Param {
            name: name.to_owned(),
            reason: reason.into(),
        }
    }
}
