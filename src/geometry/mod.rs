//! Meshes, UV unwrapping, the BVH, cameras and ray casting: everything the
//! pipeline knows about shape.
//!
//! [`load()`] reads OBJ/MTL and glTF/GLB files into a segmented, normalised
//! [`Mesh`] (parts from materials, groups or a label file; Smart UV Project for
//! parts without UVs). [`meshfile`] stores it compactly between stages and
//! [`summary`] describes it. [`Bvh`], [`Camera`] and [`render`] cast rays:
//! part-id masks, depth and ControlNet-style normal maps, a white-material
//! render, and a primary-hit G-buffer that the optimisation renderer reuses.
//! [`views`] places the candidate cameras and implements the paper's view
//! selection (appendix "Camera Views Selection").

pub mod bench;
pub mod bvh;
pub mod camera;
pub mod error;
pub mod gltf_mesh;
pub mod labels;
pub mod load;
pub mod mesh;
pub mod meshfile;
pub mod obj;
pub mod primary;
pub mod render;
pub mod segment;
pub mod source;
pub mod summary;
pub mod uv;
pub mod view_set;
pub mod views;

pub use bvh::{Bvh, Hit, Ray};
pub use camera::Camera;
pub use error::GeometryError;
pub use load::{LoadOptions, LoadReport, PartBy, UpAxis, UvMode, load};
pub use mesh::{Bounds, Mesh, Part, UvSource};
