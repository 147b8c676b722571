//! Pixel-wise mask logic, rectangles and crops, blending, concatenation and
//! area resampling of 8-bit images.

use super::{ImagingError, Mask, Planar, same_size};
use image::{ImageBuffer, Luma, Pixel, Rgb, RgbImage};
use serde::{Deserialize, Serialize};

/// An axis-aligned pixel rectangle: columns `x..x + width`, rows `y..y + height`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rect {
    /// Left column.
    pub x: u32,
    /// Top row.
    pub y: u32,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

/// Whether pixel `(x, y)` of `mask` reads as inside (value of 128 or more).
#[inline]
pub fn is_set(mask: &Mask, x: u32, y: u32) -> bool {
    mask.get_pixel(x, y)[0] >= 128
}

/// A mask from a gray image: set where the value is at least `threshold`.
pub fn binarize(gray: &image::GrayImage, threshold: u8) -> Mask {
    Mask::from_fn(gray.width(), gray.height(), |x, y| {
        Luma([if gray.get_pixel(x, y)[0] >= threshold {
            255
        } else {
            0
        }])
    })
}

/// Pixel-wise AND of two masks of the same size.
pub fn and(a: &Mask, b: &Mask) -> Result<Mask, ImagingError> {
    same_size("mask and", a.dimensions(), b.dimensions())?;
    Ok(Mask::from_fn(a.width(), a.height(), |x, y| {
        Luma([if is_set(a, x, y) && is_set(b, x, y) {
            255
        } else {
            0
        }])
    }))
}

/// Number of set pixels.
pub fn count_set(mask: &Mask) -> u64 {
    mask.as_raw().iter().filter(|&&v| v >= 128).count() as u64
}

/// Intersection over union of two masks of the same size; two empty masks agree
/// perfectly (1.0).
pub fn iou(a: &Mask, b: &Mask) -> Result<f64, ImagingError> {
    same_size("mask iou", a.dimensions(), b.dimensions())?;
    let (mut inter, mut union) = (0u64, 0u64);
    for (&p, &q) in a.as_raw().iter().zip(b.as_raw()) {
        inter += u64::from(p >= 128 && q >= 128);
        union += u64::from(p >= 128 || q >= 128);
    }
    Ok(if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    })
}

/// The tightest rectangle around the set pixels, or `None` for an empty mask.
pub fn bounding_box(mask: &Mask) -> Option<Rect> {
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for (x, y, p) in mask.enumerate_pixels() {
        if p[0] >= 128 {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
    }
    (x0 != u32::MAX).then(|| Rect {
        x: x0,
        y: y0,
        width: x1 - x0 + 1,
        height: y1 - y0 + 1,
    })
}

/// The part of `image` inside `rect`, which must lie inside the image.
pub fn crop<P: Pixel + 'static>(
    image: &ImageBuffer<P, Vec<P::Subpixel>>,
    rect: Rect,
) -> Result<ImageBuffer<P, Vec<P::Subpixel>>, ImagingError> {
    let inside = u64::from(rect.x) + u64::from(rect.width) <= u64::from(image.width())
        && u64::from(rect.y) + u64::from(rect.height) <= u64::from(image.height());
    if !inside {
        return Err(ImagingError::RectOutside {
            rect,
            width: image.width(),
            height: image.height(),
        });
    }
    Ok(image::imageops::crop_imm(image, rect.x, rect.y, rect.width, rect.height).to_image())
}

/// The crop of a mask to its own bounding box, with the box; `None` when empty.
pub fn crop_mask(mask: &Mask) -> Option<(Mask, Rect)> {
    let rect = bounding_box(mask)?;
    crop(mask, rect).ok().map(|m| (m, rect))
}

/// `image` with `color` blended in at opacity `alpha` (0..=1) where `mask` is set.
pub fn blend_mask(
    image: &RgbImage,
    mask: &Mask,
    color: [u8; 3],
    alpha: f32,
) -> Result<RgbImage, ImagingError> {
    same_size("mask blend", image.dimensions(), mask.dimensions())?;
    let a = alpha.clamp(0.0, 1.0);
    Ok(RgbImage::from_fn(image.width(), image.height(), |x, y| {
        let p = image.get_pixel(x, y);
        if !is_set(mask, x, y) {
            return *p;
        }
        let mix = |c: u8, k: u8| ((1.0 - a) * f32::from(c) + a * f32::from(k)).round() as u8;
        Rgb([
            mix(p[0], color[0]),
            mix(p[1], color[1]),
            mix(p[2], color[2]),
        ])
    }))
}

/// `left` and `right` side by side; the shorter one is padded below with black.
pub fn hconcat(left: &RgbImage, right: &RgbImage) -> RgbImage {
    let height = left.height().max(right.height());
    let mut out = RgbImage::new(left.width() + right.width(), height);
    image::imageops::replace(&mut out, left, 0, 0);
    image::imageops::replace(&mut out, right, i64::from(left.width()), 0);
    out
}

/// `image` resampled to `width x height`: an exact box (area) filter along an
/// axis that shrinks, linear interpolation along one that grows.
pub fn resize_area_rgb(
    image: &RgbImage,
    width: u32,
    height: u32,
) -> Result<RgbImage, ImagingError> {
    Ok(Planar::from_rgb(image)
        .resize(width as usize, height as usize)?
        .to_rgb())
}

/// `mask` resampled to `width x height` (area filter), set where at least half
/// of the output pixel's footprint was set.
pub fn resize_mask(mask: &Mask, width: u32, height: u32) -> Result<Mask, ImagingError> {
    let planar = Planar::from_mask(mask).resize(width as usize, height as usize)?;
    Ok(Mask::from_fn(width, height, |x, y| {
        Luma([if planar.get(0, x, y) >= 0.5 { 255 } else { 0 }])
    }))
}

#[cfg(test)]
mod tests {
    use super::super::testutil;
    use super::*;

    #[test]
    fn iou_and_and_agree_with_counts() {
        let a = testutil::ellipses(50, 40, &[(20.0, 20.0, 10.0, 8.0)]);
        let b = testutil::ellipses(50, 40, &[(26.0, 20.0, 10.0, 8.0)]);
        let inter = count_set(&and(&a, &b).unwrap());
        let union = count_set(&a) + count_set(&b) - inter;
        assert!((iou(&a, &b).unwrap() - inter as f64 / union as f64).abs() < 1e-12);
        assert_eq!(iou(&a, &a).unwrap(), 1.0);
        assert!(and(&a, &Mask::new(3, 3)).is_err());
    }

    #[test]
    fn bounding_box_and_crop_keep_every_set_pixel() {
        let mask = testutil::ellipses(64, 48, &[(30.5, 20.5, 6.0, 3.0)]);
        let (cropped, rect) = crop_mask(&mask).unwrap();
        assert_eq!(
            rect,
            Rect {
                x: 24,
                y: 17,
                width: 13,
                height: 7
            }
        );
        assert_eq!(count_set(&cropped), count_set(&mask));
        assert!(bounding_box(&Mask::new(4, 4)).is_none());
        let outside = Rect {
            x: 60,
            y: 0,
            width: 10,
            height: 1,
        };
        assert!(crop(&mask, outside).is_err());
    }

    #[test]
    fn blend_changes_only_masked_pixels() {
        let image = RgbImage::from_pixel(4, 2, Rgb([100, 100, 100]));
        let mut mask = Mask::new(4, 2);
        mask.put_pixel(1, 1, Luma([255]));
        let out = blend_mask(&image, &mask, [255, 0, 0], 0.5).unwrap();
        assert_eq!(*out.get_pixel(1, 1), Rgb([178, 50, 50]));
        assert_eq!(*out.get_pixel(0, 0), Rgb([100, 100, 100]));
    }

    #[test]
    fn hconcat_places_both_images() {
        let a = RgbImage::from_pixel(3, 2, Rgb([1, 2, 3]));
        let b = RgbImage::from_pixel(2, 4, Rgb([9, 9, 9]));
        let c = hconcat(&a, &b);
        assert_eq!(c.dimensions(), (5, 4));
        assert_eq!(*c.get_pixel(2, 1), Rgb([1, 2, 3]));
        assert_eq!(*c.get_pixel(2, 3), Rgb([0, 0, 0]));
        assert_eq!(*c.get_pixel(4, 3), Rgb([9, 9, 9]));
    }

    #[test]
    fn area_downsizing_averages_blocks() {
        // A 4x4 checkerboard of 2x2 blocks halves to the block values exactly.
        let img = RgbImage::from_fn(4, 4, |x, y| {
            let v = if (x / 2 + y / 2) % 2 == 0 { 200 } else { 40 };
            Rgb([v, v / 2, 0])
        });
        let half = resize_area_rgb(&img, 2, 2).unwrap();
        assert_eq!(*half.get_pixel(0, 0), Rgb([200, 100, 0]));
        assert_eq!(*half.get_pixel(1, 0), Rgb([40, 20, 0]));
        let one = resize_area_rgb(&img, 1, 1).unwrap();
        assert_eq!(*one.get_pixel(0, 0), Rgb([120, 60, 0]));
        let mask = testutil::ellipses(40, 40, &[(20.0, 20.0, 12.0, 12.0)]);
        let small = resize_mask(&mask, 10, 10).unwrap();
        let ratio = count_set(&small) as f64 * 16.0 / count_set(&mask) as f64;
        assert!((ratio - 1.0).abs() < 0.15, "{ratio}");
    }
}
