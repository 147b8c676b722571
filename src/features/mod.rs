//! CNN feature extractors for material matching (eq. 1) and the Gram loss
//! L_gram of the optimisation (eq. 6), behind one trait with a backward pass
//! (vector-Jacobian product) so losses on features can reach the image.
//!
//! Two implementations, both small sequential networks run by `net`:
//! [`Builtin`], a fixed-seed multi-scale bank of random filters that needs no
//! download (random convolutional features describe textures well), and
//! [`Vgg`], the pretrained VGG16/19 convolution stack read from a user's
//! weights file. The helpers of [`gram`](mod@gram) turn feature maps into the quantities
//! the losses compare.
//!
//! VGG runs on our own convolution (im2col plus `matrixmultiply`) rather than
//! on candle: the built-in extractor needs the same hand-written forward and
//! adjoint anyway, the losses only need the gradient with respect to the input
//! image (no weight gradients, no general autodiff), and a tensor framework
//! would add minutes of build time on every machine for one code path.

mod builtin;
pub mod eval;
pub mod gram;
pub mod matching;
mod net;
mod vgg;
mod weights;

pub use builtin::{BUILTIN_SEED, Builtin};
pub use gram::{gram, gram_l1, gram_vjp, normalised_distance};
pub use net::Trace;
pub use vgg::{DEFAULT_VGG_LAYERS, IMAGENET_MEAN, IMAGENET_STD, Vgg, VggDepth};
pub use weights::{Tensor, read_weights};

use crate::imaging::Planar;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;

/// What can go wrong extracting features.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// The image has the wrong number of channels.
    #[error("feature extractor expects {expected} channels, the image has {found}")]
    Channels {
        /// Channels the extractor takes.
        expected: usize,
        /// Channels of the image.
        found: usize,
    },
    /// The image is too small for the network's pooling.
    #[error(
        "image of {width}x{height} is too small for the feature extractor (at least {min}x{min})"
    )]
    TooSmall {
        /// Image width.
        width: usize,
        /// Image height.
        height: usize,
        /// Smallest side the network takes.
        min: usize,
    },
    /// The backward pass got the wrong number of gradients.
    #[error("backward pass expects {expected} layer gradients, got {found}")]
    Gradients {
        /// Tapped layers.
        expected: usize,
        /// Gradients given.
        found: usize,
    },
    /// A gradient is not shaped like its feature map.
    #[error("a layer gradient is not shaped like its feature map")]
    GradientShape,
    /// A mask is not one channel the size of its image.
    #[error("a mask must have one channel and its image's size")]
    MaskShape,
    /// Two feature lists that must match do not.
    #[error("feature lists differ in layers or shapes")]
    LayerMismatch,
    /// A weights file could not be read or does not hold a VGG stack.
    #[error("weights file `{path}`: {reason}")]
    Weights {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// An unknown layer name was asked for.
    #[error("unknown layer `{name}` (expected one of: {known})")]
    UnknownLayer {
        /// The name asked for.
        name: String,
        /// The names that exist.
        known: String,
    },
}

/// A CNN feature extractor: feature maps of an RGB image with values in
/// `[0, 1]`, and the gradient of a loss on them with respect to the image.
pub trait FeatureExtractor: Send + Sync {
    /// A stable identity for cache keys: kind, layers and a digest of the weights.
    fn id(&self) -> &str;

    /// The names of the layers whose maps are returned, in order.
    fn layer_names(&self) -> Vec<String>;

    /// The feature maps, one per layer (cheaper than [`FeatureExtractor::forward`]).
    fn features(&self, image: &Planar) -> Result<Vec<Planar>, FeatureError>;

    /// The feature maps of `image` seen only through `mask` (one channel, the
    /// image's size, weights in `[0, 1]`), as eq. 1 compares a masked part with
    /// masked exemplar rectangles. By default the features of `mask * image`;
    /// an extractor whose features pool over a wide window may pool over the
    /// mask's pixels only, so that what lies off the part does not count.
    fn masked_features(&self, image: &Planar, mask: &Planar) -> Result<Vec<Planar>, FeatureError> {
        let masked = image.masked(mask).map_err(|_| FeatureError::MaskShape)?;
        self.features(&masked)
    }

    /// The forward pass, keeping what [`FeatureExtractor::backward`] needs.
    fn forward(&self, image: &Planar) -> Result<Trace, FeatureError>;

    /// dL/dimage, given dL/dfeatures for every layer of `trace`.
    fn backward(&self, trace: &Trace, grads: &[Planar]) -> Result<Planar, FeatureError>;
}

/// Which extractor to use, as written in a workflow's stage params.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct FeatureSpec {
    /// `builtin`, `unpooled`, `vgg16` or `vgg19`.
    #[serde(default)]
    pub kind: FeatureKind,
    /// The weights file for VGG (safetensors or npz, torchvision names).
    #[serde(default)]
    pub weights: Option<PathBuf>,
    /// Layer names (e.g. `relu2_2`); empty for the kind's defaults.
    #[serde(default)]
    pub layers: Vec<String>,
}

/// The extractor families.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum FeatureKind {
    /// The built-in random filter bank.
    #[default]
    Builtin,
    /// The built-in filters without their energy blurs ([`Builtin::unpooled`]).
    Unpooled,
    /// Pretrained VGG16.
    Vgg16,
    /// Pretrained VGG19.
    Vgg19,
}

impl FeatureSpec {
    /// Builds the extractor.
    pub fn build(&self) -> Result<Arc<dyn FeatureExtractor>, FeatureError> {
        let depth = match self.kind {
            FeatureKind::Builtin => return Ok(Arc::new(Builtin::new())),
            FeatureKind::Unpooled => return Ok(Arc::new(Builtin::unpooled())),
            FeatureKind::Vgg16 => VggDepth::Vgg16,
            FeatureKind::Vgg19 => VggDepth::Vgg19,
        };
        let path = self.weights.as_ref().ok_or_else(|| FeatureError::Weights {
            path: PathBuf::new(),
            reason: format!("`{depth}` features need `weights`, a safetensors or npz file of torchvision's `{depth}.features`"),
        })?;
        let layers: Vec<&str> = if self.layers.is_empty() {
            DEFAULT_VGG_LAYERS.to_vec()
        } else {
            self.layers.iter().map(String::as_str).collect()
        };
        Ok(Arc::new(Vgg::load(path, depth, &layers)?))
    }
}
