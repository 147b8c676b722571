//! Image buffers and filters for masks and reference images: binary masks,
//! median filtering and morphology, connected components, crops, blending,
//! concatenation and resampling, the `masks.align` smoothing of Matcher masks,
//! and the model-free graph-cut segmenter of the `graphcut` matcher ([`graphcut`]).
//!
//! One convention holds throughout: 8-bit images are the `image` crate's own
//! types (`GrayImage`, `RgbImage`), so stages can load and save them directly,
//! and a [`Mask`] is a `GrayImage` whose pixels are 0 (outside) or 255 (inside);
//! any value of 128 or more reads as inside. Float images for the CNN feature
//! extractors of [`crate::features`] are [`Planar`]: channel-major `f32` planes.
//! Filters are plain loops that rayon splits into rows.

pub mod align;
mod components;
mod filters;
pub mod gmm;
pub mod graphcut;
pub mod maxflow;
mod ops;
mod planar;

pub use align::{
    AlignParams, BACKDROP_TOLERANCE, Silhouettes, align, align_parts, foreground, reference_mask,
    register_radius, register_shift, shifted, smallest_region_pixels,
};
pub use components::{Components, Region, connected_components, remove_small_regions};
pub use filters::{dilate, erode, median_filter};
pub use ops::{
    Rect, and, binarize, blend_mask, bounding_box, count_set, crop, crop_mask, hconcat, iou,
    is_set, resize_area_rgb, resize_mask,
};
pub use planar::Planar;

/// A binary mask: 0 outside, 255 inside (values of 128 or more read as inside).
pub type Mask = image::GrayImage;

/// What can go wrong when combining images.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ImagingError {
    /// Two images that must be the same size are not.
    #[error("{what}: sizes differ ({a_w}x{a_h} vs {b_w}x{b_h})")]
    SizeMismatch {
        /// Which operation, e.g. `masks.align`.
        what: &'static str,
        /// Width of the first image.
        a_w: u32,
        /// Height of the first image.
        a_h: u32,
        /// Width of the second image.
        b_w: u32,
        /// Height of the second image.
        b_h: u32,
    },
    /// A crop rectangle does not lie inside the image.
    #[error("rectangle {rect:?} is not inside the {width}x{height} image")]
    RectOutside {
        /// The rectangle asked for.
        rect: Rect,
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
    },
    /// An image or a target size with no pixels.
    #[error("{what}: image is empty")]
    Empty {
        /// Which operation.
        what: &'static str,
    },
}

/// Checks that two images have the same size.
pub(crate) fn same_size(
    what: &'static str,
    a: (u32, u32),
    b: (u32, u32),
) -> Result<(), ImagingError> {
    if a == b {
        Ok(())
    } else {
        Err(ImagingError::SizeMismatch {
            what,
            a_w: a.0,
            a_h: a.1,
            b_w: b.0,
            b_h: b.1,
        })
    }
}

#[cfg(test)]
pub(crate) mod testutil {
    //! Seeded synthetic masks shared by the imaging tests.
    use super::Mask;
    use crate::util::Rng;

    /// A mask with filled axis-aligned ellipses `(cx, cy, rx, ry)`.
    pub fn ellipses(w: u32, h: u32, shapes: &[(f32, f32, f32, f32)]) -> Mask {
        Mask::from_fn(w, h, |x, y| {
            let inside = shapes.iter().any(|&(cx, cy, rx, ry)| {
                let dx = (x as f32 + 0.5 - cx) / rx;
                let dy = (y as f32 + 0.5 - cy) / ry;
                dx * dx + dy * dy <= 1.0
            });
            image::Luma([if inside { 255 } else { 0 }])
        })
    }

    /// A random mask where each pixel is set with probability `p`.
    pub fn random(w: u32, h: u32, p: f32, seed: u64) -> Mask {
        let mut rng = Rng::new(seed);
        Mask::from_fn(w, h, |_, _| {
            image::Luma([if rng.next_f32() < p { 255 } else { 0 }])
        })
    }
}
