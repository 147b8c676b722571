//! The offline `synthetic` backends: stand-ins for diffusion and Matcher whose
//! errors are known, for tests, the demo and benchmarks.
//!
//! A synthetic reference is the item's mesh rendered with hidden ground-truth
//! materials under random room lighting ([`lighting`]), then misaligned and
//! colour-jittered ([`warp`]) the way generated images disagree with the mesh.
//! The synthetic matcher answers the part mask warped by the same
//! misalignment, corrupted ([`noise`]) for `masks.align` to clean. Everything
//! is drawn from seeds through [`crate::util::Rng`], so results are cached and
//! reproducible; everything drawn is recorded in a [`GroundTruth`] that only
//! evaluation (and the synthetic matcher) reads.

pub mod diffusion;
pub mod lighting;
pub mod noise;
pub mod warp;

use serde::{Deserialize, Serialize};

pub use lighting::{AreaLight, RoomLighting};
pub use noise::{MaskNoise, corrupt};
pub use warp::{ColourJitter, Misalignment};

/// The label every synthetic artefact and log line carries.
pub const LABEL: &str = "synthetic";

/// What was drawn for one view's synthetic reference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewTruth {
    /// The view's index among the candidate views.
    pub view: usize,
    pub lighting: RoomLighting,
    pub misalignment: Misalignment,
    pub colour: ColourJitter,
}

/// The hidden material of one part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartTruth {
    /// The part's name in the mesh.
    pub part: String,
    /// The library material's name.
    pub material: String,
    /// Its category (what a perfect agent answers first).
    pub category: String,
    /// Its parameters as rendered (normalised values).
    pub params: serde_json::Value,
}

/// Everything a synthetic reference was made from; never read by the method
/// itself, only by evaluation and the synthetic matcher.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    /// Always [`LABEL`].
    pub backend: String,
    pub parts: Vec<PartTruth>,
    pub views: Vec<ViewTruth>,
}
