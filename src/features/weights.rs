//! Reading named float tensors from safetensors and npz files, the two formats
//! in which torchvision's VGG weights are commonly converted and shared.
//!
//! Both parsers are small and strict: they check every length against the file
//! and name the tensor and the file in every error, since the file is the user's.

use super::FeatureError;
use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

/// A dense float tensor, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values.
    pub data: Vec<f32>,
}

/// Every tensor of a safetensors or npz file, by name (npz names lose `.npy`).
pub fn read_weights(path: &Path) -> Result<BTreeMap<String, Tensor>, FeatureError> {
    let fail = |reason: String| FeatureError::Weights {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| fail(format!("cannot read: {e}")))?;
    if bytes.starts_with(b"PK") {
        read_npz(&bytes).map_err(fail)
    } else {
        read_safetensors(&bytes).map_err(fail)
    }
}

fn read_safetensors(bytes: &[u8]) -> Result<BTreeMap<String, Tensor>, String> {
    let len_bytes: [u8; 8] = bytes
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .ok_or("too short for a safetensors header")?;
    let header_len = u64::from_le_bytes(len_bytes) as usize;
    let header = bytes.get(8..8usize.saturating_add(header_len)).ok_or(
        "not a safetensors file (header length runs past the end; npz files must be zip archives)",
    )?;
    let data = &bytes[8 + header_len..];
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(header)
        .map_err(|e| format!("safetensors header is not JSON: {e}"))?;
    let mut out = BTreeMap::new();
    for (name, info) in header {
        if name == "__metadata__" {
            continue;
        }
        let dtype = info["dtype"]
            .as_str()
            .ok_or(format!("tensor `{name}` has no dtype"))?;
        let shape: Vec<usize> = info["shape"]
            .as_array()
            .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect())
            .ok_or(format!("tensor `{name}` has no shape"))?;
        let offsets: Vec<usize> = info["data_offsets"]
            .as_array()
            .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect())
            .filter(|o: &Vec<usize>| o.len() == 2 && o[0] <= o[1])
            .ok_or(format!("tensor `{name}` has no valid data_offsets"))?;
        let raw = data
            .get(offsets[0]..offsets[1])
            .ok_or(format!("tensor `{name}` runs past the end of the file"))?;
        let values = decode(raw, dtype).map_err(|e| format!("tensor `{name}`: {e}"))?;
        check_count(&name, &shape, values.len())?;
        out.insert(
            name,
            Tensor {
                shape,
                data: values,
            },
        );
    }
    Ok(out)
}

fn read_npz(bytes: &[u8]) -> Result<BTreeMap<String, Tensor>, String> {
    let mut archive = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| format!("not a valid npz (zip) file: {e}"))?;
    let mut out = BTreeMap::new();
    for i in 0..archive.len() {
        let mut entry = archive
            .by_index(i)
            .map_err(|e| format!("npz entry {i}: {e}"))?;
        let name = entry
            .name()
            .map_err(|e| format!("npz entry {i} has no readable name: {e}"))?
            .trim_end_matches(".npy")
            .to_string();
        let mut buf = Vec::new();
        entry
            .read_to_end(&mut buf)
            .map_err(|e| format!("npz entry `{name}`: {e}"))?;
        let tensor = read_npy(&buf).map_err(|e| format!("array `{name}`: {e}"))?;
        out.insert(name, tensor);
    }
    Ok(out)
}

/// One `.npy` array: magic, version, a Python-dict header, then the data.
fn read_npy(bytes: &[u8]) -> Result<Tensor, String> {
    if !bytes.starts_with(b"\x93NUMPY") || bytes.len() < 10 {
        return Err("not an npy array".into());
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(format!("unsupported npy version {v}")),
    };
    let header = bytes
        .get(start..start + header_len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or("npy header is cut off or not text")?;
    let field = |key: &str| -> Option<&str> {
        let at = header.find(&format!("'{key}'"))? + key.len() + 2;
        Some(
            header[at..]
                .trim_start()
                .trim_start_matches(':')
                .trim_start(),
        )
    };
    let descr = field("descr")
        .and_then(|s| s.strip_prefix('\''))
        .and_then(|s| s.split('\'').next())
        .ok_or("npy header has no descr")?;
    if field("fortran_order").is_some_and(|s| s.starts_with("True")) {
        return Err("Fortran-ordered arrays are not supported; save with C order".into());
    }
    let shape_text = field("shape")
        .and_then(|s| s.strip_prefix('('))
        .and_then(|s| s.split(')').next())
        .ok_or("npy header has no shape")?;
    let shape: Vec<usize> = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| format!("bad shape `({shape_text})`")))
        .collect::<Result<_, _>>()?;
    let dtype = match descr {
        "<f4" => "F32",
        "<f8" => "F64",
        "<f2" => "F16",
        other => {
            return Err(format!(
                "unsupported dtype `{other}` (expected <f4, <f8 or <f2)"
            ));
        }
    };
    let values = decode(&bytes[start + header_len..], dtype)?;
    check_count("array", &shape, values.len())?;
    Ok(Tensor {
        shape,
        data: values,
    })
}

fn check_count(name: &str, shape: &[usize], count: usize) -> Result<(), String> {
    let expected: usize = shape.iter().product();
    if expected == count {
        Ok(())
    } else {
        Err(format!("`{name}` has shape {shape:?} but {count} values"))
    }
}

/// Little-endian values of a safetensors dtype, as f32.
fn decode(raw: &[u8], dtype: &str) -> Result<Vec<f32>, String> {
    let size = match dtype {
        "F32" => 4,
        "F64" => 8,
        "F16" | "BF16" => 2,
        other => {
            return Err(format!(
                "unsupported dtype `{other}` (expected F32, F64, F16 or BF16)"
            ));
        }
    };
    if !raw.len().is_multiple_of(size) {
        return Err(format!(
            "{} bytes is not a whole number of {dtype} values",
            raw.len()
        ));
    }
    Ok(raw
        .chunks_exact(size)
        .map(|c| match dtype {
            "F32" => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
            "F64" => f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32,
            "BF16" => f32::from_bits(u32::from(u16::from_le_bytes([c[0], c[1]])) << 16),
            _ => f16_to_f32(u16::from_le_bytes([c[0], c[1]])),
        })
        .collect())
}

/// IEEE half to single precision.
fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = i32::from((h >> 10) & 0x1f);
    let frac = f32::from(h & 0x3ff);
    sign * match exp {
        0 => frac * 2f32.powi(-24),
        31 if frac == 0.0 => f32::INFINITY,
        31 => f32::NAN,
        e => (1.0 + frac / 1024.0) * 2f32.powi(e - 15),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::io::Write;

    /// Writes tensors as a safetensors file (F32).
    pub fn write_safetensors(path: &Path, tensors: &[(String, Tensor)]) {
        let mut header = serde_json::Map::new();
        let mut data = Vec::new();
        for (name, t) in tensors {
            let begin = data.len();
            t.data
                .iter()
                .for_each(|v| data.extend_from_slice(&v.to_le_bytes()));
            header.insert(
                name.clone(),
                serde_json::json!({"dtype": "F32", "shape": t.shape, "data_offsets": [begin, data.len()]}),
            );
        }
        header.insert("__metadata__".into(), serde_json::json!({"format": "pt"}));
        let header = serde_json::to_vec(&header).unwrap();
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(&header);
        bytes.extend_from_slice(&data);
        std::fs::write(path, bytes).unwrap();
    }

    /// Writes tensors as an npz archive of `<f4` npy arrays.
    pub fn write_npz(path: &Path, tensors: &[(String, Tensor)]) {
        let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
        for (name, t) in tensors {
            let dims: Vec<String> = t.shape.iter().map(|d| d.to_string()).collect();
            let shape = if dims.len() == 1 {
                format!("({},)", dims[0])
            } else {
                format!("({})", dims.join(", "))
            };
            let mut header =
                format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
            while (10 + header.len() + 1) % 64 != 0 {
                header.push(' ');
            }
            header.push('\n');
            let mut npy = b"\x93NUMPY\x01\x00".to_vec();
            npy.extend_from_slice(&(header.len() as u16).to_le_bytes());
            npy.extend_from_slice(header.as_bytes());
            t.data
                .iter()
                .for_each(|v| npy.extend_from_slice(&v.to_le_bytes()));
            let options = zip::write::SimpleFileOptions::default()
                .compression_method(zip::CompressionMethod::Stored);
            zip.start_file(format!("{name}.npy"), options).unwrap();
            zip.write_all(&npy).unwrap();
        }
        zip.finish().unwrap();
    }

    #[test]
    fn both_formats_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let tensors = vec![
            (
                "features.0.weight".to_string(),
                Tensor {
                    shape: vec![2, 1, 1, 3],
                    data: vec![1.0, -2.0, 3.5, 0.0, 1e-3, 7.0],
                },
            ),
            (
                "features.0.bias".to_string(),
                Tensor {
                    shape: vec![2],
                    data: vec![0.25, -0.5],
                },
            ),
        ];
        let st = dir.path().join("w.safetensors");
        let npz = dir.path().join("w.npz");
        write_safetensors(&st, &tensors);
        write_npz(&npz, &tensors);
        for path in [&st, &npz] {
            let read = read_weights(path).unwrap();
            assert_eq!(read.len(), 2, "{path:?}");
            for (name, t) in &tensors {
                assert_eq!(&read[name], t, "{path:?} {name}");
            }
        }
    }

    #[test]
    fn broken_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.safetensors");
        std::fs::write(&p, [200, 0, 0, 0, 0, 0, 0, 0, b'{']).unwrap();
        let e = read_weights(&p).unwrap_err().to_string();
        assert!(e.contains("bad.safetensors") && e.contains("header"), "{e}");
        assert!(
            read_weights(&dir.path().join("missing.npz"))
                .unwrap_err()
                .to_string()
                .contains("cannot read")
        );
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(decode(&[0x80, 0x3f], "BF16").unwrap(), [1.0]);
    }
}
