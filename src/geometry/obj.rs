//! Reading Wavefront OBJ (and its MTL) into a [`SourceMesh`] with tobj.
//!
//! tobj only starts a new model at a `usemtl` line when the material name is in
//! a material library it could load; with the MTL missing or unreadable it
//! merges consecutive `usemtl` parts into one. We therefore scan the `usemtl`
//! names ourselves and hand tobj a material library built from them (through a
//! `mtllib` line prepended to its input), so parts never depend on the MTL. The
//! real MTL is read separately, with backslashes in texture paths turned into
//! `/`, only to report colours and textures; a broken MTL is a warning.

use std::collections::HashMap;
use std::io::{BufReader, Cursor, Read};
use std::path::{Path, PathBuf};

use glam::{Vec2, Vec3};

use super::error::GeometryError;
use super::source::{MaterialInfo, NameTable, SourceMesh};

/// The name of the material library we inject; no real file can be called this.
const SCANNED_LIBRARY: &str = "\u{1}texpro-usemtl-scan";

/// The part name of faces that come before any `usemtl` (or `o`/`g`) line.
pub const DEFAULT_NAME: &str = "default";

/// Reads an OBJ file and the MTL files it names.
pub fn read_obj(path: &Path) -> Result<SourceMesh, GeometryError> {
    let bytes = std::fs::read(path).map_err(|e| GeometryError::io(path, e))?;
    parse_obj(&bytes, path)
}

/// Parses OBJ text; `path` names it in errors and locates its MTL files.
pub fn parse_obj(bytes: &[u8], path: &Path) -> Result<SourceMesh, GeometryError> {
    let text = String::from_utf8_lossy(bytes);
    let scan = scan(&text);

    let library: Vec<tobj::Material> = scan
        .usemtl
        .iter()
        .map(|name| tobj::Material {
            name: name.clone(),
            ..Default::default()
        })
        .collect();

    let header = format!("mtllib {SCANNED_LIBRARY}\n");
    let mut reader = BufReader::new(Cursor::new(header.into_bytes()).chain(Cursor::new(bytes)));
    let options = tobj::LoadOptions {
        single_index: true,
        triangulate: false,
        ignore_points: true,
        ignore_lines: true,
    };
    let (models, _) = tobj::load_obj_buf(&mut reader, &options, |p| {
        if p == Path::new(SCANNED_LIBRARY) {
            // (tobj's map type is its own; let it be inferred.)
            let index = scan
                .usemtl
                .iter()
                .enumerate()
                .map(|(i, n)| (n.clone(), i))
                .collect();
            Ok((library.clone(), index))
        } else {
            // The real libraries are read by `read_materials`, tolerantly.
            Ok((Vec::new(), Default::default()))
        }
    })
    .map_err(|e| obj_error(&text, path, e))?;

    let mut mesh = SourceMesh::default();
    let mut materials = NameTable::default();
    let mut groups = NameTable::default();
    for model in &models {
        let m = &model.mesh;
        let base = mesh.positions.len() as u32;
        for p in m.positions.chunks_exact(3) {
            let v = Vec3::new(p[0], p[1], p[2]);
            if !v.is_finite() {
                return Err(non_finite_error(&text, path, v));
            }
            mesh.positions.push(v);
        }
        let vertex_count = m.positions.len() / 3;
        // tobj appends a texcoord only for corners that have one, so a model
        // mixing corners with and without `vt` has misaligned texcoords: treat
        // it as having none rather than reading the wrong UVs.
        let uvs: Option<Vec<Vec2>> = (m.texcoords.len() == 2 * vertex_count && vertex_count > 0)
            .then(|| {
                m.texcoords
                    .chunks_exact(2)
                    .map(|t| Vec2::new(t[0], t[1]))
                    .collect()
            });
        let uvs = uvs.filter(|uvs| uvs.iter().all(|uv| uv.is_finite()));
        let material_name = m
            .material_id
            .and_then(|id| scan.usemtl.get(id))
            .map_or(DEFAULT_NAME, String::as_str);
        let material = materials.intern(material_name);
        let group_name = match model.name.as_str() {
            "" | "unnamed_object" => DEFAULT_NAME,
            name => name,
        };
        let group = groups.intern(group_name);

        let arities: Vec<u32> = if m.face_arities.is_empty() {
            vec![3; m.indices.len() / 3]
        } else {
            m.face_arities.clone()
        };
        let mut start = 0usize;
        let mut corners = Vec::new();
        let mut corner_uvs = Vec::new();
        for &arity in &arities {
            let end = start + arity as usize;
            let Some(face) = m.indices.get(start..end) else {
                return Err(GeometryError::Obj {
                    path: path.to_owned(),
                    reason: "face list shorter than its arities".into(),
                });
            };
            start = end;
            corners.clear();
            corners.extend(face.iter().map(|&i| base + i));
            let face_uvs = uvs.as_ref().map(|uvs| {
                corner_uvs.clear();
                corner_uvs.extend(face.iter().map(|&i| uvs[i as usize]));
                corner_uvs.as_slice()
            });
            mesh.push_polygon(&corners, face_uvs, material, group);
        }
    }
    mesh.material_names = materials.names;
    mesh.group_names = groups.names;
    mesh.material_info =
        read_materials(path, &scan.mtllib, &mesh.material_names, &mut mesh.warnings);
    Ok(mesh)
}

/// What our own pass over the OBJ text finds.
struct Scan {
    /// `usemtl` names, in order of first use.
    usemtl: Vec<String>,
    /// `mtllib` arguments, in order.
    mtllib: Vec<String>,
}

fn scan(text: &str) -> Scan {
    let mut usemtl = NameTable::default();
    let mut mtllib = Vec::new();
    for line in text.lines() {
        let mut words = line.split_whitespace();
        match words.next() {
            // Extract the name exactly as tobj does, so the names match its lookups.
            Some("usemtl") => {
                let name = line.split_once(' ').unwrap_or_default().1.trim();
                if !name.is_empty() {
                    usemtl.intern(name);
                }
            }
            Some("mtllib") => {
                let rest = line.split_once(' ').unwrap_or_default().1.trim();
                if !rest.is_empty() {
                    mtllib.push(rest.to_owned());
                }
            }
            _ => {}
        }
    }
    Scan {
        usemtl: usemtl.names,
        mtllib,
    }
}

/// Turns a tobj error into ours; for a bad vertex reference, finds the face
/// and the index so the message can name them.
fn obj_error(text: &str, path: &Path, error: tobj::LoadError) -> GeometryError {
    use tobj::LoadError as E;
    if matches!(
        error,
        E::FaceVertexOutOfBounds
            | E::FaceTexCoordOutOfBounds
            | E::FaceNormalOutOfBounds
            | E::FaceParseError
    ) && let Some(e) = find_bad_face(text, path)
    {
        return e;
    }
    GeometryError::Obj {
        path: path.to_owned(),
        reason: error.to_string(),
    }
}

/// Names the first `v` line with a NaN or infinite coordinate (numbered from 1,
/// as faces refer to it); `fallback` is reported if the scan finds none.
fn non_finite_error(text: &str, path: &Path, fallback: Vec3) -> GeometryError {
    let mut index = 0;
    for line in text.lines() {
        let mut words = line.split_whitespace();
        if words.next() == Some("v") {
            index += 1;
            let xyz: Vec<f32> = words.take(3).filter_map(|w| w.parse().ok()).collect();
            if xyz.iter().any(|c| !c.is_finite()) {
                let mut value = [0.0; 3];
                for (slot, c) in value.iter_mut().zip(&xyz) {
                    *slot = *c;
                }
                return GeometryError::NonFinite {
                    path: path.to_owned(),
                    index,
                    value,
                };
            }
        }
    }
    GeometryError::NonFinite {
        path: path.to_owned(),
        index: 0,
        value: fallback.to_array(),
    }
}

/// Finds the first face with a malformed or out-of-range vertex reference.
/// Faces and vertices are numbered from 1, as in the file.
fn find_bad_face(text: &str, path: &Path) -> Option<GeometryError> {
    let mut vertices = 0usize;
    let mut face = 0usize;
    for line in text.lines() {
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => vertices += 1,
            Some("f") => {
                face += 1;
                for corner in words {
                    let index = corner.split('/').next().unwrap_or("");
                    let Ok(i) = index.parse::<i64>() else {
                        return Some(GeometryError::Obj {
                            path: path.to_owned(),
                            reason: format!("face {face} has a malformed vertex `{corner}`"),
                        });
                    };
                    let resolved = if i < 0 { vertices as i64 + i } else { i - 1 };
                    if resolved < 0 || resolved >= vertices as i64 {
                        return Some(GeometryError::IndexOutOfRange {
                            path: path.to_owned(),
                            face,
                            index: i.unsigned_abs(),
                            count: vertices,
                        });
                    }
                }
            }
            _ => {}
        }
    }
    None
}

/// Reads the MTL files for colours and texture names; never fails.
fn read_materials(
    obj_path: &Path,
    libraries: &[String],
    names: &[String],
    warnings: &mut Vec<String>,
) -> Vec<MaterialInfo> {
    let dir = obj_path.parent().unwrap_or(Path::new(""));
    let mut found: HashMap<String, MaterialInfo> = HashMap::new();
    for library in libraries {
        let Some(file) = locate(dir, library) else {
            warnings.push(format!(
                "material library `{library}` of `{}` not found; parts keep their `usemtl` names",
                obj_path.display()
            ));
            continue;
        };
        let text = match std::fs::read(&file) {
            Ok(bytes) => normalise_texture_paths(&String::from_utf8_lossy(&bytes)),
            Err(e) => {
                warnings.push(format!("cannot read `{}`: {e}", file.display()));
                continue;
            }
        };
        match tobj::load_mtl_buf(&mut Cursor::new(text.as_bytes())) {
            Ok((materials, _)) => {
                for m in materials {
                    let texture = m.diffuse_texture.as_deref().and_then(texture_file);
                    found.insert(
                        m.name.clone(),
                        MaterialInfo {
                            diffuse: m.diffuse,
                            texture,
                        },
                    );
                }
            }
            Err(e) => warnings.push(format!(
                "cannot parse material library `{}` ({e}); parts keep their `usemtl` names",
                file.display()
            )),
        }
    }
    names
        .iter()
        .map(|n| found.get(n).cloned().unwrap_or_default())
        .collect()
}

/// The file name in the argument of a texture statement, after its options
/// (`-s 1 1 1`, `-clamp on`, ...); file names may contain spaces.
fn texture_file(argument: &str) -> Option<String> {
    let mut words = argument.split_whitespace().peekable();
    while let Some(word) = words.peek() {
        let is_option = word.len() > 1
            && word.starts_with('-')
            && !word[1..].starts_with(|c: char| c.is_ascii_digit() || c == '.');
        if !is_option {
            break;
        }
        words.next();
        while let Some(arg) = words.peek() {
            let is_arg = arg.parse::<f32>().is_ok()
                || matches!(*arg, "on" | "off" | "r" | "g" | "b" | "m" | "l" | "z");
            if !is_arg {
                break;
            }
            words.next();
        }
    }
    let rest: Vec<&str> = words.collect();
    (!rest.is_empty()).then(|| rest.join(" "))
}

/// Finds a material library named in an OBJ: as written (with `\` read as `/`),
/// else by its file name next to the OBJ (Windows exporters write absolute paths).
fn locate(dir: &Path, library: &str) -> Option<PathBuf> {
    let relative = library.replace('\\', "/");
    let direct = dir.join(&relative);
    if direct.is_file() {
        return Some(direct);
    }
    let file_name = Path::new(&relative).file_name()?;
    let sibling = dir.join(file_name);
    sibling.is_file().then_some(sibling)
}

/// Rewrites `\` as `/` in the arguments of texture statements (`map_*`, `bump`,
/// `disp`, `decal`, `refl`), leaving material names untouched.
fn normalise_texture_paths(mtl: &str) -> String {
    let mut out = String::with_capacity(mtl.len());
    for line in mtl.lines() {
        let keyword = line.split_whitespace().next().unwrap_or("");
        let is_texture =
            keyword.starts_with("map_") || matches!(keyword, "bump" | "disp" | "decal" | "refl");
        if is_texture {
            out.push_str(&line.replace('\\', "/"));
        } else {
            out.push_str(line);
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<SourceMesh, GeometryError> {
        parse_obj(text.as_bytes(), Path::new("/nonexistent/test.obj"))
    }

    const TWO_QUADS: &str = "\
v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nv 2 1 0\n\
usemtl wood\nf 1 2 3 4\nusemtl metal\nf 2 5 6 3\nusemtl wood\nf 1 3 4\n";

    #[test]
    fn consecutive_usemtl_parts_survive_a_missing_mtl() {
        // No mtllib at all: tobj alone would merge the three runs into one model.
        let mesh = parse(TWO_QUADS).unwrap();
        assert_eq!(mesh.material_names, ["wood", "metal"]);
        assert_eq!(mesh.materials, [0, 0, 1, 1, 0]);
        assert_eq!(mesh.faces, [0, 0, 1, 1, 2]);
        assert_eq!(mesh.face_count, 3);
        let with_missing_lib = format!("mtllib missing.mtl\n{TWO_QUADS}");
        let mesh = parse(&with_missing_lib).unwrap();
        assert_eq!(mesh.materials, [0, 0, 1, 1, 0]);
        assert!(
            mesh.warnings[0].contains("`missing.mtl`"),
            "{:?}",
            mesh.warnings
        );
    }

    #[test]
    fn groups_are_kept_and_repeated_names_merge() {
        let text = "v 0 0 0\nv 1 0 0\nv 0 1 0\no seat\nf 1 2 3\ng leg\nf 1 3 2\no seat\nf 2 3 1\n";
        let mesh = parse(text).unwrap();
        assert_eq!(mesh.group_names, ["seat", "leg"]);
        assert_eq!(mesh.groups, [0, 1, 0]);
        assert_eq!(mesh.material_names, [DEFAULT_NAME]);
    }

    #[test]
    fn polygons_are_fanned_with_their_uvs() {
        let text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n";
        let mesh = parse(text).unwrap();
        assert_eq!(mesh.triangles.len(), 2);
        let uv = mesh.corner_uvs[1].unwrap();
        assert_eq!(
            uv,
            [
                Vec2::new(0.0, 0.0),
                Vec2::new(1.0, 1.0),
                Vec2::new(0.0, 1.0)
            ]
        );
        let [a, b, c] = mesh.triangles[1];
        assert_eq!(mesh.positions[b as usize], Vec3::new(1.0, 1.0, 0.0));
        assert_eq!(mesh.positions[c as usize], Vec3::new(0.0, 1.0, 0.0));
        assert_eq!(mesh.positions[a as usize], Vec3::ZERO);
    }

    #[test]
    fn bad_index_names_face_and_vertex() {
        let err = parse("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 7\n").unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("face 2 refers to vertex 7, but there are only 3"),
            "{msg}"
        );
    }

    #[test]
    fn nan_coordinates_are_an_error() {
        let err = parse("v 0 0 0\nv 1 inf 0\nv 0 1 0\nf 1 2 3\n").unwrap_err();
        assert!(
            matches!(err, GeometryError::NonFinite { index: 2, .. }),
            "{err}"
        );
    }

    #[test]
    fn junk_is_an_error_not_a_panic() {
        assert!(parse("v 0 0\nf 1 2 3\n").is_err());
        assert!(parse("f a b c\n").is_err());
    }

    #[test]
    fn backslash_texture_paths_and_broken_mtl_do_not_stop_loading() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("m.mtl"),
            "newmtl wood\nKd 0.5 0.4 0.3\nmap_Kd -s 2 2 1 textures\\oak wood.jpg\nnewmtl metal\nKd 0.9 0.9 0.9\n",
        )
        .unwrap();
        let obj = dir.path().join("a.obj");
        std::fs::write(&obj, format!("mtllib C:\\models\\m.mtl\n{TWO_QUADS}")).unwrap();
        let mesh = read_obj(&obj).unwrap();
        assert!(mesh.warnings.is_empty(), "{:?}", mesh.warnings);
        assert_eq!(mesh.material_info[0].diffuse, Some([0.5, 0.4, 0.3]));
        assert_eq!(
            mesh.material_info[0].texture.as_deref(),
            Some("textures/oak wood.jpg")
        );

        std::fs::write(dir.path().join("m.mtl"), "newmtl\nmap_Kd\n").unwrap();
        let mesh = read_obj(&obj).unwrap();
        assert_eq!(mesh.materials, [0, 0, 1, 1, 0]);
        assert!(
            mesh.warnings[0].contains("cannot parse"),
            "{:?}",
            mesh.warnings
        );
    }
}
