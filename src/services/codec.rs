//! Images on the wire: PNG bytes, base64 strings and data URLs, and the checks
//! on what comes back (it decodes, it has the size that was asked for).

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD;
use image::{DynamicImage, GrayImage, RgbImage};

use super::error::ServiceError;

/// PNG bytes of an RGB image.
pub fn rgb_png(image: &RgbImage) -> Vec<u8> {
    encode_png(&DynamicImage::ImageRgb8(image.clone()))
}

/// PNG bytes of a grey image (masks, depth).
pub fn gray_png(image: &GrayImage) -> Vec<u8> {
    encode_png(&DynamicImage::ImageLuma8(image.clone()))
}

fn encode_png(image: &DynamicImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    // Encoding an in-memory 8-bit image to PNG cannot fail.
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .expect("png encoding of an 8-bit buffer");
    out.into_inner()
}

/// Base64 (standard alphabet, padded) of some bytes.
pub fn base64(bytes: &[u8]) -> String {
    STANDARD.encode(bytes)
}

/// A `data:image/png;base64,...` URL.
pub fn png_data_url(png: &[u8]) -> String {
    format!("data:image/png;base64,{}", base64(png))
}

/// Decodes a base64 image as servers send it: plain base64, possibly wrapped
/// in a data URL, possibly with line breaks. `what` names the image in errors.
pub fn decode_base64_image(
    service: &str,
    what: &str,
    text: &str,
) -> Result<DynamicImage, ServiceError> {
    let payload = match text.split_once(";base64,") {
        Some((prefix, rest)) if prefix.starts_with("data:") => rest,
        _ => text,
    };
    let cleaned: String = payload
        .chars()
        .filter(|c| !c.is_ascii_whitespace())
        .collect();
    let bytes = STANDARD
        .decode(cleaned.as_bytes())
        .map_err(|e| ServiceError::BadImage {
            service: service.to_string(),
            what: format!("{what} is not valid base64 ({e})"),
        })?;
    decode_image(service, what, &bytes)
}

/// Decodes image bytes (PNG, JPEG).
pub fn decode_image(service: &str, what: &str, bytes: &[u8]) -> Result<DynamicImage, ServiceError> {
    image::load_from_memory(bytes).map_err(|e| ServiceError::BadImage {
        service: service.to_string(),
        what: format!("{what} does not decode as an image ({e})"),
    })
}

/// Fails unless `image` is `width` x `height`.
pub fn expect_size(
    service: &str,
    what: &str,
    image: &DynamicImage,
    width: u32,
    height: u32,
) -> Result<(), ServiceError> {
    if (image.width(), image.height()) == (width, height) {
        Ok(())
    } else {
        Err(ServiceError::BadImage {
            service: service.to_string(),
            what: format!(
                "{what} is {}x{}, expected {width}x{height}",
                image.width(),
                image.height()
            ),
        })
    }
}

/// A binary mask from any decoded image: luma above half is inside (255).
pub fn binary_mask(image: &DynamicImage) -> GrayImage {
    let mut mask = image.to_luma8();
    for p in mask.pixels_mut() {
        p.0[0] = if p.0[0] > 127 { 255 } else { 0 };
    }
    mask
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Luma, Rgb};

    #[test]
    fn png_base64_round_trips_exactly() {
        let img = RgbImage::from_fn(13, 7, |x, y| {
            Rgb([x as u8 * 19, y as u8 * 31, (x * y) as u8])
        });
        let text = base64(&rgb_png(&img));
        let back = decode_base64_image("s", "image", &text).unwrap().to_rgb8();
        assert_eq!(back, img);
        let url = png_data_url(&rgb_png(&img));
        assert!(url.starts_with("data:image/png;base64,iVBORw0KGgo"));
        let back = decode_base64_image("s", "image", &url).unwrap().to_rgb8();
        assert_eq!(back, img);
        // Servers that wrap base64 at 76 columns.
        let wrapped: String = text
            .as_bytes()
            .chunks(76)
            .map(|c| format!("{}\n", std::str::from_utf8(c).unwrap()))
            .collect();
        assert_eq!(
            decode_base64_image("s", "image", &wrapped)
                .unwrap()
                .to_rgb8(),
            img
        );
    }

    #[test]
    fn bad_images_are_named_errors() {
        let err = decode_base64_image("diffusion", "image 0", "!!!").unwrap_err();
        assert_eq!(
            err.to_string(),
            "service `diffusion`: image 0 is not valid base64 (Invalid symbol 33, offset 0.)"
        );
        let err = decode_base64_image("diffusion", "image 0", &base64(b"not a png")).unwrap_err();
        assert!(err.to_string().contains("does not decode"), "{err}");
        let img = DynamicImage::ImageRgb8(RgbImage::new(4, 3));
        let err = expect_size("d", "image 0", &img, 4, 4).unwrap_err();
        assert_eq!(err.to_string(), "service `d`: image 0 is 4x3, expected 4x4");
    }

    #[test]
    fn masks_threshold_at_half() {
        let g = GrayImage::from_fn(4, 1, |x, _| Luma([[0, 127, 128, 255][x as usize]]));
        let mask = binary_mask(&DynamicImage::ImageLuma8(g));
        assert_eq!(mask.into_raw(), vec![0, 0, 255, 255]);
    }
}
