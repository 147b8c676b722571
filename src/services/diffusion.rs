//! What the reference-generation stage asks of a diffusion backend.
//!
//! The front view is generated from the text prompt conditioned on its normal
//! map; every other view also carries the front reference, so the views agree
//! (section 3.2). Depth is an optional extra condition. The output has the
//! size of the normal map.

use image::{GrayImage, RgbImage};
use serde_json::Value;

use super::error::ServiceError;

/// One text-to-image call.
#[derive(Debug, Clone)]
pub struct DiffusionRequest {
    /// The positive prompt, suffix included.
    pub prompt: String,
    /// The negative prompt.
    pub negative_prompt: String,
    /// The sampling seed; adapters send its low 32 bits, the range every
    /// web UI accepts.
    pub seed: u64,
    /// The normal-map condition; its size is the output size.
    pub normal: RgbImage,
    /// The depth condition, for backends configured to use one.
    pub depth: Option<GrayImage>,
    /// The front view's reference, for every view but the front one.
    pub front_reference: Option<RgbImage>,
}

impl DiffusionRequest {
    /// The output size (that of the normal map).
    pub fn size(&self) -> (u32, u32) {
        self.normal.dimensions()
    }

    /// The seed as sent on the wire.
    pub fn wire_seed(&self) -> u32 {
        (self.seed & 0xffff_ffff) as u32
    }
}

/// A generated reference image.
#[derive(Debug, Clone)]
pub struct DiffusionOutput {
    /// The image, exactly the requested size.
    pub image: RgbImage,
    /// What the server reported about the run (model name and hash, sampler,
    /// ...), for provenance; `null` when it reports nothing.
    pub info: Value,
}

/// A text-to-image backend with ControlNet-style conditions.
pub trait Diffusion: Send + Sync {
    /// Generates one image.
    fn generate(&self, request: &DiffusionRequest) -> Result<DiffusionOutput, ServiceError>;
}
