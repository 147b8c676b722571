//! Channel-major `f32` images: the input and output format of the CNN feature
//! extractors, and the working format of resampling.

use super::{ImagingError, Mask, Rect};
use image::{Rgb, RgbImage};
use rayon::prelude::*;

/// A `channels x height x width` float image, stored plane after plane, each
/// plane row-major. 8-bit images map to `[0, 1]` (sRGB values, not linearised).
#[derive(Debug, Clone, PartialEq)]
pub struct Planar {
    /// Number of channels (planes).
    pub channels: usize,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `channels * height * width` values.
    pub data: Vec<f32>,
}

impl Planar {
    /// An all-zero image.
    pub fn zeros(channels: usize, width: usize, height: usize) -> Self {
        Self {
            channels,
            width,
            height,
            data: vec![0.0; channels * width * height],
        }
    }

    /// An image from a closure of `(channel, x, y)`.
    pub fn from_fn(
        channels: usize,
        width: usize,
        height: usize,
        f: impl Fn(usize, usize, usize) -> f32,
    ) -> Self {
        let mut out = Self::zeros(channels, width, height);
        for c in 0..channels {
            for y in 0..height {
                for x in 0..width {
                    out.data[(c * height + y) * width + x] = f(c, x, y);
                }
            }
        }
        out
    }

    /// The RGB image, each channel divided by 255.
    pub fn from_rgb(image: &RgbImage) -> Self {
        Self::from_fn(
            3,
            image.width() as usize,
            image.height() as usize,
            |c, x, y| f32::from(image.get_pixel(x as u32, y as u32)[c]) / 255.0,
        )
    }

    /// A one-channel image: 1 where the mask is set, else 0.
    pub fn from_mask(mask: &Mask) -> Self {
        Self::from_fn(
            1,
            mask.width() as usize,
            mask.height() as usize,
            |_, x, y| f32::from(u8::from(super::is_set(mask, x as u32, y as u32))),
        )
    }

    /// The first three channels as an 8-bit RGB image (clamped to `[0, 1]`).
    pub fn to_rgb(&self) -> RgbImage {
        let q = |c: usize, x: u32, y: u32| {
            let c = c.min(self.channels.saturating_sub(1));
            (self.get(c, x, y).clamp(0.0, 1.0) * 255.0).round() as u8
        };
        RgbImage::from_fn(self.width as u32, self.height as u32, |x, y| {
            Rgb([q(0, x, y), q(1, x, y), q(2, x, y)])
        })
    }

    /// The value of channel `c` at `(x, y)`.
    #[inline]
    pub fn get(&self, c: usize, x: u32, y: u32) -> f32 {
        self.data[(c * self.height + y as usize) * self.width + x as usize]
    }

    /// One channel's plane, row-major.
    pub fn plane(&self, c: usize) -> &[f32] {
        let n = self.width * self.height;
        &self.data[c * n..(c + 1) * n]
    }

    /// The part inside `rect`, which must lie inside the image.
    pub fn crop(&self, rect: Rect) -> Result<Self, ImagingError> {
        let (x, y, w, h) = (
            rect.x as usize,
            rect.y as usize,
            rect.width as usize,
            rect.height as usize,
        );
        if x + w > self.width || y + h > self.height {
            return Err(ImagingError::RectOutside {
                rect,
                width: self.width as u32,
                height: self.height as u32,
            });
        }
        Ok(Self::from_fn(self.channels, w, h, |c, xx, yy| {
            self.data[(c * self.height + y + yy) * self.width + x + xx]
        }))
    }

    /// Every channel multiplied by a one-channel weight image of the same size.
    pub fn masked(&self, weight: &Planar) -> Result<Self, ImagingError> {
        super::same_size(
            "masking",
            (self.width as u32, self.height as u32),
            (weight.width as u32, weight.height as u32),
        )?;
        let n = self.width * self.height;
        let mut out = self.clone();
        for plane in out.data.chunks_mut(n) {
            for (v, w) in plane.iter_mut().zip(&weight.data[..n]) {
                *v *= w;
            }
        }
        Ok(out)
    }

    /// Resampled to `width x height`: an exact box (area) filter along an axis
    /// that shrinks, linear interpolation between pixel centres along one that
    /// grows. Rows are split over threads.
    pub fn resize(&self, width: usize, height: usize) -> Result<Self, ImagingError> {
        if width == 0 || height == 0 || self.width == 0 || self.height == 0 {
            return Err(ImagingError::Empty { what: "resize" });
        }
        if (width, height) == (self.width, self.height) {
            return Ok(self.clone());
        }
        let wx = resample_weights(self.width, width);
        let wy = resample_weights(self.height, height);
        // Horizontal pass into (channels x source rows) x width, then vertical.
        let mut tmp = vec![0.0f32; self.channels * self.height * width];
        tmp.par_chunks_mut(width)
            .enumerate()
            .for_each(|(row, out)| {
                let src = &self.data[row * self.width..(row + 1) * self.width];
                for (o, taps) in out.iter_mut().zip(&wx) {
                    *o = taps.iter().map(|&(i, w)| src[i] * w).sum();
                }
            });
        let mut out = Self::zeros(self.channels, width, height);
        out.data
            .par_chunks_mut(width)
            .enumerate()
            .for_each(|(row, dst)| {
                let (c, y) = (row / height, row % height);
                dst.fill(0.0);
                for &(i, w) in &wy[y] {
                    let src =
                        &tmp[(c * self.height + i) * width..(c * self.height + i + 1) * width];
                    for (d, s) in dst.iter_mut().zip(src) {
                        *d += w * s;
                    }
                }
            });
        Ok(out)
    }
}

/// For each output index, the input indices and weights (summing to 1) of a
/// resampling from `src` to `dst` samples.
fn resample_weights(src: usize, dst: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|o| {
            if scale >= 1.0 {
                // Box: overlap of the output footprint [o, o+1) * scale with each input pixel.
                let (a, b) = (o as f64 * scale, (o + 1) as f64 * scale);
                let (first, last) = (a.floor() as usize, (b.ceil() as usize).min(src));
                (first..last)
                    .map(|i| {
                        let overlap = (b.min(i as f64 + 1.0) - a.max(i as f64)).max(0.0);
                        (i, (overlap / scale) as f32)
                    })
                    .filter(|&(_, w)| w > 0.0)
                    .collect()
            } else {
                let centre = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f64);
                let i = (centre.floor() as usize).min(src - 1);
                let t = (centre - i as f64) as f32;
                if i + 1 < src && t > 0.0 {
                    vec![(i, 1.0 - t), (i + 1, t)]
                } else {
                    vec![(i, 1.0)]
                }
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_preserve_mean_when_shrinking() {
        for (src, dst) in [(10, 3), (7, 7), (3, 10), (1, 5), (512, 96)] {
            for taps in resample_weights(src, dst) {
                let s: f32 = taps.iter().map(|t| t.1).sum();
                assert!((s - 1.0).abs() < 1e-5, "{src}->{dst}: {s}");
            }
        }
        let img = Planar::from_fn(2, 13, 9, |c, x, y| (c * 7 + x * 3 + y * y) as f32 % 5.0);
        let small = img.resize(5, 3).unwrap();
        let mean = |p: &Planar| p.data.iter().sum::<f32>() / p.data.len() as f32;
        assert!((mean(&img) - mean(&small)).abs() < 1e-4);
    }

    #[test]
    fn growing_interpolates_linearly() {
        let ramp = Planar::from_fn(1, 4, 1, |_, x, _| x as f32);
        let big = ramp.resize(8, 1).unwrap();
        // Output centres map to 0.25-steps between input centres, clamped at the ends.
        let expected = [0.0, 0.25, 0.75, 1.25, 1.75, 2.25, 2.75, 3.0];
        for (v, e) in big.data.iter().zip(expected) {
            assert!((v - e).abs() < 1e-6, "{:?}", big.data);
        }
    }
}
