//! Per-face part label files: parts given by a segmentation stored beside the
//! mesh instead of by its materials or groups.
//!
//! Two forms are read. Text: one label per source face, in file order (for OBJ,
//! every `f` line with at least three vertices; for glTF, every triangle in
//! scene order); blank lines and lines starting with `#` are skipped. JSON: an
//! array with one string or integer per face. A label is a part name; integer
//! labels name parts by their decimal form.

use std::path::Path;

use super::error::GeometryError;

/// Reads a label file and checks it has one label per face.
pub fn read_labels(path: &Path, face_count: usize) -> Result<Vec<String>, GeometryError> {
    let bytes = std::fs::read(path).map_err(|e| GeometryError::io(path, e))?;
    parse_labels(&String::from_utf8_lossy(&bytes), path, face_count)
}

/// Parses label text; `path` names it in errors.
pub fn parse_labels(
    text: &str,
    path: &Path,
    face_count: usize,
) -> Result<Vec<String>, GeometryError> {
    let error = |reason: String| GeometryError::Labels {
        path: path.to_owned(),
        reason,
    };
    let labels: Vec<String> = if text.trim_start().starts_with('[') {
        let values: Vec<serde_json::Value> = serde_json::from_str(text)
            .map_err(|e| error(format!("not a JSON array of labels: {e}")))?;
        values
            .into_iter()
            .enumerate()
            .map(|(i, v)| match v {
                serde_json::Value::String(s) => Ok(s),
                serde_json::Value::Number(n) if n.is_u64() || n.is_i64() => Ok(n.to_string()),
                other => Err(error(format!(
                    "label {i} is `{other}`, expected a string or an integer"
                ))),
            })
            .collect::<Result<_, _>>()?
    } else {
        text.lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(str::to_owned)
            .collect()
    };
    if labels.len() != face_count {
        return Err(error(format!(
            "has {} labels but the mesh has {face_count} faces (one label per face expected)",
            labels.len()
        )));
    }
    Ok(labels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_and_json_forms_agree() {
        let p = Path::new("l.txt");
        let text = parse_labels("# parts\nseat\n\nleg\nseat\n", p, 3).unwrap();
        assert_eq!(text, ["seat", "leg", "seat"]);
        let json = parse_labels(r#"["seat", 2, "seat"]"#, p, 3).unwrap();
        assert_eq!(json, ["seat", "2", "seat"]);
    }

    #[test]
    fn wrong_count_and_bad_values_are_errors() {
        let p = Path::new("l.txt");
        let err = parse_labels("a\nb\n", p, 3).unwrap_err().to_string();
        assert!(
            err.contains("`l.txt`") && err.contains("2 labels") && err.contains("3 faces"),
            "{err}"
        );
        assert!(parse_labels("[1.5]", p, 1).is_err());
        assert!(parse_labels("[1, ", p, 1).is_err());
    }
}
