//! What the segmentation stage asks of a matcher backend.
//!
//! Matcher (Liu et al. 2024) segments a target image from one in-context
//! example: here the white-material render of a view and the rendered mask
//! `M_R` of one part in it, with the generated reference of that view as the
//! target (section 3.3, appendix "Smoothing Matcher masks"). The answer is
//! `M_I`, a mask of the reference image.

use image::{GrayImage, RgbImage};

use super::error::ServiceError;

/// One in-context segmentation call.
#[derive(Debug, Clone)]
pub struct MatchRequest {
    /// The example image: the white-material render of the view.
    pub reference_image: RgbImage,
    /// The example mask on it: the part's rendered mask `M_R` (255 inside).
    pub reference_mask: GrayImage,
    /// The image to segment: the generated reference of the view.
    pub target_image: RgbImage,
}

impl MatchRequest {
    /// Fails unless the example image and mask have the same size.
    pub fn check(&self, service: &str) -> Result<(), ServiceError> {
        if self.reference_image.dimensions() != self.reference_mask.dimensions() {
            let (iw, ih) = self.reference_image.dimensions();
            let (mw, mh) = self.reference_mask.dimensions();
            return Err(ServiceError::BadRequest {
                service: service.to_string(),
                what: format!("reference image is {iw}x{ih} but its mask is {mw}x{mh}"),
            });
        }
        Ok(())
    }
}

/// A Matcher-style segmentation backend.
pub trait Matcher: Send + Sync {
    /// The mask `M_I` of the target image (255 inside, 0 outside), of the
    /// target's size.
    fn segment(&self, request: &MatchRequest) -> Result<GrayImage, ServiceError>;
}
