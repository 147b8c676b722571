//! PNG output: the maps of a material (normal and height maps in 16 bits, so
//! that gentle slopes do not band), exemplar renders, and a labelled contact
//! sheet of many materials drawn with a built-in 5x7 bitmap font.

use super::graph::Maps;
use super::image::Image;
use std::path::{Path, PathBuf};

/// Why an image could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PngError {
    #[error("cannot write `{path}`: {source}")]
    Write {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("cannot create folder `{path}`: {source}")]
    Dir {
        path: PathBuf,
        source: std::io::Error,
    },
}

fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

fn to_u16(v: f32) -> u16 {
    (v.clamp(0.0, 1.0) * 65535.0).round() as u16
}

/// 8-bit PNG of a grey or colour image with values in `[0, 1]`.
pub fn write_png8(img: &Image, path: &Path) -> Result<(), PngError> {
    let data: Vec<u8> = img.data.iter().map(|&v| to_u8(v)).collect();
    let n = img.n as u32;
    let err = |source| PngError::Write {
        path: path.to_path_buf(),
        source,
    };
    if img.c == 1 {
        image::GrayImage::from_raw(n, n, data).map_or(Ok(()), |b| b.save(path).map_err(err))
    } else {
        image::RgbImage::from_raw(n, n, data).map_or(Ok(()), |b| b.save(path).map_err(err))
    }
}

/// 16-bit PNG of a grey or colour image with values in `[0, 1]`.
pub fn write_png16(img: &Image, path: &Path) -> Result<(), PngError> {
    let data: Vec<u16> = img.data.iter().map(|&v| to_u16(v)).collect();
    let n = img.n as u32;
    let err = |source| PngError::Write {
        path: path.to_path_buf(),
        source,
    };
    if img.c == 1 {
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(n, n, data)
            .map_or(Ok(()), |b| b.save(path).map_err(err))
    } else {
        image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(n, n, data)
            .map_or(Ok(()), |b| b.save(path).map_err(err))
    }
}

/// The normal map encoded for files: `0.5 + 0.5 n` (OpenGL, +Y up).
pub fn encode_normals(normal: &Image) -> Image {
    Image {
        n: normal.n,
        c: 3,
        data: normal.data.iter().map(|v| 0.5 + 0.5 * v).collect(),
    }
}

/// Writes `<prefix>basecolor.png`, `normal.png` (16-bit), `roughness.png`,
/// `metallic.png` and `height.png` (16-bit, when present) into `dir`; returns
/// the paths written.
pub fn write_maps(maps: &Maps, dir: &Path, prefix: &str) -> Result<Vec<PathBuf>, PngError> {
    std::fs::create_dir_all(dir).map_err(|source| PngError::Dir {
        path: dir.to_path_buf(),
        source,
    })?;
    let p = |name: &str| dir.join(format!("{prefix}{name}.png"));
    let mut written = vec![p("basecolor"), p("normal"), p("roughness"), p("metallic")];
    write_png8(&maps.basecolor, &written[0])?;
    write_png16(&encode_normals(&maps.normal), &written[1])?;
    write_png8(&maps.roughness, &written[2])?;
    write_png8(&maps.metallic, &written[3])?;
    if let Some(h) = &maps.height {
        let path = p("height");
        write_png16(h, &path)?;
        written.push(path);
    }
    Ok(written)
}

/// Rows of 5 bits (high bit left) for the glyphs labels need; upper case is
/// drawn as lower case, anything else as a box.
fn glyph(ch: char) -> [u8; 7] {
    let rows: [&str; 7] = match ch.to_ascii_lowercase() {
        'a' => [
            "     ", "     ", " ### ", "    #", " ####", "#   #", " ####",
        ],
        'b' => [
            "#    ", "#    ", "# ## ", "##  #", "#   #", "#   #", "#### ",
        ],
        'c' => [
            "     ", "     ", " ### ", "#    ", "#    ", "#   #", " ### ",
        ],
        'd' => [
            "    #", "    #", " ## #", "#  ##", "#   #", "#   #", " ####",
        ],
        'e' => [
            "     ", "     ", " ### ", "#   #", "#####", "#    ", " ### ",
        ],
        'f' => [
            "  ## ", " #  #", " #   ", "###  ", " #   ", " #   ", " #   ",
        ],
        'g' => [
            "     ", " ####", "#   #", "#   #", " ####", "    #", " ### ",
        ],
        'h' => [
            "#    ", "#    ", "# ## ", "##  #", "#   #", "#   #", "#   #",
        ],
        'i' => [
            "  #  ", "     ", " ##  ", "  #  ", "  #  ", "  #  ", " ### ",
        ],
        'j' => [
            "   # ", "     ", "  ## ", "   # ", "   # ", "#  # ", " ##  ",
        ],
        'k' => [
            "#    ", "#    ", "#  # ", "# #  ", "##   ", "# #  ", "#  # ",
        ],
        'l' => [
            " ##  ", "  #  ", "  #  ", "  #  ", "  #  ", "  #  ", " ### ",
        ],
        'm' => [
            "     ", "     ", "## # ", "# # #", "# # #", "#   #", "#   #",
        ],
        'n' => [
            "     ", "     ", "# ## ", "##  #", "#   #", "#   #", "#   #",
        ],
        'o' => [
            "     ", "     ", " ### ", "#   #", "#   #", "#   #", " ### ",
        ],
        'p' => [
            "     ", "     ", "#### ", "#   #", "#### ", "#    ", "#    ",
        ],
        'q' => [
            "     ", "     ", " ## #", "#  ##", " ####", "    #", "    #",
        ],
        'r' => [
            "     ", "     ", "# ## ", "##  #", "#    ", "#    ", "#    ",
        ],
        's' => [
            "     ", "     ", " ### ", "#    ", " ### ", "    #", "#### ",
        ],
        't' => [
            " #   ", " #   ", "###  ", " #   ", " #   ", " #  #", "  ## ",
        ],
        'u' => [
            "     ", "     ", "#   #", "#   #", "#   #", "#  ##", " ## #",
        ],
        'v' => [
            "     ", "     ", "#   #", "#   #", "#   #", " # # ", "  #  ",
        ],
        'w' => [
            "     ", "     ", "#   #", "#   #", "# # #", "# # #", " # # ",
        ],
        'x' => [
            "     ", "     ", "#   #", " # # ", "  #  ", " # # ", "#   #",
        ],
        'y' => [
            "     ", "     ", "#   #", "#   #", " ####", "    #", " ### ",
        ],
        'z' => [
            "     ", "     ", "#####", "   # ", "  #  ", " #   ", "#####",
        ],
        '0' => [
            " ### ", "#   #", "#  ##", "# # #", "##  #", "#   #", " ### ",
        ],
        '1' => [
            "  #  ", " ##  ", "  #  ", "  #  ", "  #  ", "  #  ", " ### ",
        ],
        '2' => [
            " ### ", "#   #", "    #", "   # ", "  #  ", " #   ", "#####",
        ],
        '3' => [
            "#####", "   # ", "  #  ", "   # ", "    #", "#   #", " ### ",
        ],
        '4' => [
            "   # ", "  ## ", " # # ", "#  # ", "#####", "   # ", "   # ",
        ],
        '5' => [
            "#####", "#    ", "#### ", "    #", "    #", "#   #", " ### ",
        ],
        '6' => [
            "  ## ", " #   ", "#    ", "#### ", "#   #", "#   #", " ### ",
        ],
        '7' => [
            "#####", "    #", "   # ", "  #  ", " #   ", " #   ", " #   ",
        ],
        '8' => [
            " ### ", "#   #", "#   #", " ### ", "#   #", "#   #", " ### ",
        ],
        '9' => [
            " ### ", "#   #", "#   #", " ####", "    #", "   # ", " ##  ",
        ],
        ' ' => ["     "; 7],
        '_' => [
            "     ", "     ", "     ", "     ", "     ", "     ", "#####",
        ],
        '-' => [
            "     ", "     ", "     ", "#####", "     ", "     ", "     ",
        ],
        '.' => [
            "     ", "     ", "     ", "     ", "     ", " ##  ", " ##  ",
        ],
        '/' => [
            "     ", "    #", "   # ", "  #  ", " #   ", "#    ", "     ",
        ],
        ':' => [
            "     ", " ##  ", " ##  ", "     ", " ##  ", " ##  ", "     ",
        ],
        '(' => [
            "   # ", "  #  ", " #   ", " #   ", " #   ", "  #  ", "   # ",
        ],
        ')' => [
            " #   ", "  #  ", "   # ", "   # ", "   # ", "  #  ", " #   ",
        ],
        _ => [
            "#####", "#   #", "#   #", "#   #", "#   #", "#   #", "#####",
        ],
    };
    rows.map(|r| {
        r.bytes()
            .fold(0u8, |acc, b| (acc << 1) | u8::from(b == b'#'))
    })
}

/// Draws `text` into a colour buffer `width` pixels wide at `(x, y)`, each
/// font pixel `scale` pixels square.
pub fn draw_text(
    buf: &mut [f32],
    width: usize,
    x: usize,
    y: usize,
    text: &str,
    scale: usize,
    colour: [f32; 3],
) {
    let height = buf.len() / (3 * width);
    for (k, ch) in text.chars().enumerate() {
        let g = glyph(ch);
        for (r, bits) in g.iter().enumerate() {
            for c in 0..5 {
                if bits & (1 << (4 - c)) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let px = x + (k * 6 + c) * scale + dx;
                        let py = y + r * scale + dy;
                        if px < width && py < height {
                            buf[3 * (py * width + px)..3 * (py * width + px) + 3]
                                .copy_from_slice(&colour);
                        }
                    }
                }
            }
        }
    }
}

/// A grid of square thumbnails (all the same size), each labelled under it
/// with up to two lines, written as an 8-bit PNG.
pub fn write_contact_sheet(
    items: &[(Image, String, String)],
    columns: usize,
    path: &Path,
) -> Result<(), PngError> {
    let columns = columns.max(1);
    let t = items.first().map_or(64, |i| i.0.n);
    let (pad, label) = (6, 22);
    let cell_w = t + pad;
    let cell_h = t + label + pad;
    let rows = items.len().div_ceil(columns).max(1);
    let (w, h) = (columns * cell_w + pad, rows * cell_h + pad);
    let mut buf = vec![0.12f32; w * h * 3];
    for (k, (img, line1, line2)) in items.iter().enumerate() {
        let (x0, y0) = (pad + (k % columns) * cell_w, pad + (k / columns) * cell_h);
        for j in 0..img.n.min(t) {
            for i in 0..img.n.min(t) {
                for c in 0..3 {
                    let v = img.data[(j * img.n + i) * img.c + c.min(img.c - 1)];
                    buf[3 * ((y0 + j) * w + x0 + i) + c] = v;
                }
            }
        }
        let max_chars = t / 6;
        let clip = |s: &str| s.chars().take(max_chars).collect::<String>();
        draw_text(
            &mut buf,
            w,
            x0,
            y0 + t + 3,
            &clip(line1),
            1,
            [0.95, 0.95, 0.95],
        );
        draw_text(
            &mut buf,
            w,
            x0,
            y0 + t + 12,
            &clip(line2),
            1,
            [0.6, 0.7, 0.8],
        );
    }
    let data: Vec<u8> = buf.iter().map(|&v| to_u8(v)).collect();
    let err = |source| PngError::Write {
        path: path.to_path_buf(),
        source,
    };
    match image::RgbImage::from_raw(w as u32, h as u32, data) {
        Some(b) => b.save(path).map_err(err),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sixteen_bit_normals_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let img = Image {
            n: 2,
            c: 3,
            data: vec![
                0.0, 0.25, 0.5, 0.75, 1.0, 0.123, 0.5, 0.5, 1.0, 0.9, 0.1, 0.3,
            ],
        };
        let path = dir.path().join("n.png");
        write_png16(&img, &path).expect("write");
        let back = image::open(&path).expect("read").into_rgb16();
        for (a, b) in back.as_raw().iter().zip(&img.data) {
            assert!((*a as f32 / 65535.0 - b).abs() < 1e-4);
        }
    }

    #[test]
    fn glyphs_are_distinct_for_label_characters() {
        let chars = "abcdefghijklmnopqrstuvwxyz0123456789_-./:()";
        let glyphs: Vec<[u8; 7]> = chars.chars().map(glyph).collect();
        for (i, a) in glyphs.iter().enumerate() {
            for (j, b) in glyphs.iter().enumerate().skip(i + 1) {
                assert_ne!(
                    a,
                    b,
                    "`{}` and `{}` look the same",
                    &chars[i..i + 1],
                    &chars[j..j + 1]
                );
            }
        }
    }
}
