//! The compact binary mesh file that `mesh.load` writes and later stages read.
//!
//! Layout, all little-endian, no padding (version 1):
//!
//! | bytes | content |
//! |---|---|
//! | 8 | magic `TXPMESH\0` |
//! | 4 | `u32` version (1) |
//! | 4 + 4 + 4 | `u32` vertex count V, triangle count T, part count P |
//! | 12 V | positions, `f32` x y z |
//! | 12 V | unit normals, `f32` x y z |
//! | 8 V | UVs, `f32` u v (origin bottom left) |
//! | 12 T | triangles, `u32` vertex indices, counter-clockwise from the front |
//! | 2 T | triangle part indices, `u16` |
//! | per part | `u32` name length, UTF-8 name, `u8` UV source (0 source, 1 generated, 2 missing) |
//!
//! Reading checks the magic, the version, every length and every index, and
//! that nothing follows: a truncated or foreign file is an error, never a panic.

use std::path::Path;

use glam::{Vec2, Vec3};

use super::error::GeometryError;
use super::mesh::{Mesh, Part, UvSource};

/// The first eight bytes of every mesh file.
pub const MAGIC: &[u8; 8] = b"TXPMESH\0";

/// The version this code writes and reads.
pub const VERSION: u32 = 1;

/// Serialises a mesh (see the module docs for the layout).
pub fn write_mesh(mesh: &Mesh) -> Vec<u8> {
    let (v, t) = (mesh.vertex_count(), mesh.triangle_count());
    let mut out = Vec::with_capacity(24 + 32 * v + 14 * t + 32 * mesh.parts.len());
    out.extend_from_slice(MAGIC);
    for n in [VERSION, v as u32, t as u32, mesh.parts.len() as u32] {
        out.extend_from_slice(&n.to_le_bytes());
    }
    for p in mesh.positions.iter().chain(&mesh.normals) {
        for c in p.to_array() {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    for uv in &mesh.uvs {
        for c in uv.to_array() {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    for tri in &mesh.triangles {
        for i in tri {
            out.extend_from_slice(&i.to_le_bytes());
        }
    }
    for &p in &mesh.triangle_parts {
        out.extend_from_slice(&(p as u16).to_le_bytes());
    }
    for part in &mesh.parts {
        out.extend_from_slice(&(part.name.len() as u32).to_le_bytes());
        out.extend_from_slice(part.name.as_bytes());
        out.push(match part.uv {
            UvSource::Source => 0,
            UvSource::Generated => 1,
            UvSource::Missing => 2,
        });
    }
    out
}

/// Writes a mesh file.
pub fn write_mesh_file(mesh: &Mesh, path: &Path) -> Result<(), GeometryError> {
    std::fs::write(path, write_mesh(mesh)).map_err(|e| GeometryError::io(path, e))
}

/// Reads a mesh file.
pub fn read_mesh_file(path: &Path) -> Result<Mesh, GeometryError> {
    let bytes = std::fs::read(path).map_err(|e| GeometryError::io(path, e))?;
    read_mesh(&bytes, path)
}

/// Parses mesh-file bytes; `path` names them in errors.
pub fn read_mesh(bytes: &[u8], path: &Path) -> Result<Mesh, GeometryError> {
    let error = |reason: String| GeometryError::MeshFile {
        path: path.to_owned(),
        reason,
    };
    let mut r = Reader { bytes, at: 0 };
    let magic = r
        .take(8)
        .ok_or_else(|| error("shorter than its header".into()))?;
    if magic != MAGIC {
        return Err(error("not a texpro mesh file (bad magic)".into()));
    }
    let header: Vec<u32> = (0..4)
        .map(|_| r.u32())
        .collect::<Option<_>>()
        .ok_or_else(|| error("shorter than its header".into()))?;
    let [version, v, t, p] = [header[0], header[1], header[2], header[3]].map(|n| n as usize);
    if version != VERSION as usize {
        return Err(error(format!(
            "version {version}, this program reads version {VERSION}"
        )));
    }
    // Check the fixed-size arrays fit before allocating anything for them.
    let fixed = v
        .checked_mul(32)
        .and_then(|n| n.checked_add(t.checked_mul(14)?))
        .filter(|&n| n <= bytes.len() - r.at);
    if fixed.is_none() {
        return Err(error(format!(
            "truncated: {v} vertices and {t} triangles do not fit in {} bytes",
            bytes.len()
        )));
    }
    let truncated = || error("truncated".into());
    let vec3s = |r: &mut Reader<'_>| -> Option<Vec<Vec3>> {
        (0..v)
            .map(|_| Some(Vec3::new(r.f32()?, r.f32()?, r.f32()?)))
            .collect()
    };
    let positions = vec3s(&mut r).ok_or_else(truncated)?;
    let normals = vec3s(&mut r).ok_or_else(truncated)?;
    let uvs: Vec<Vec2> = (0..v)
        .map(|_| Some(Vec2::new(r.f32()?, r.f32()?)))
        .collect::<Option<_>>()
        .ok_or_else(truncated)?;
    let triangles: Vec<[u32; 3]> = (0..t)
        .map(|_| Some([r.u32()?, r.u32()?, r.u32()?]))
        .collect::<Option<_>>()
        .ok_or_else(truncated)?;
    let triangle_parts: Vec<u32> = (0..t)
        .map(|_| r.u16().map(u32::from))
        .collect::<Option<_>>()
        .ok_or_else(truncated)?;
    let mut parts = Vec::with_capacity(p.min(bytes.len()));
    for i in 0..p {
        let len = r.u32().ok_or_else(truncated)? as usize;
        let name = r.take(len).ok_or_else(truncated)?;
        let name = std::str::from_utf8(name)
            .map_err(|_| error(format!("part {i} has a name that is not UTF-8")))?;
        let uv = match r.take(1).ok_or_else(truncated)?[0] {
            0 => UvSource::Source,
            1 => UvSource::Generated,
            2 => UvSource::Missing,
            other => {
                return Err(error(format!(
                    "part `{name}` has unknown UV source {other}"
                )));
            }
        };
        parts.push(Part {
            name: name.to_owned(),
            uv,
        });
    }
    if r.at != bytes.len() {
        return Err(error(format!(
            "{} unexpected bytes after the parts",
            bytes.len() - r.at
        )));
    }
    let mesh = Mesh {
        positions,
        normals,
        uvs,
        triangles,
        triangle_parts,
        parts,
    };
    mesh.check().map_err(error)?;
    Ok(mesh)
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.at.checked_add(n)?;
        let slice = self.bytes.get(self.at..end)?;
        self.at = end;
        Some(slice)
    }

    fn u32(&mut self) -> Option<u32> {
        self.take(4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u16(&mut self) -> Option<u16> {
        self.take(2).map(|b| u16::from_le_bytes([b[0], b[1]]))
    }

    fn f32(&mut self) -> Option<f32> {
        self.u32().map(f32::from_bits)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::{cube, random_soup};

    #[test]
    fn round_trips_exactly() {
        let mut mesh = random_soup(4, 50, 3);
        mesh.parts[1].uv = UvSource::Generated;
        mesh.parts[2].name = "Stoff – grün".into();
        let bytes = write_mesh(&mesh);
        assert_eq!(&bytes[..8], MAGIC);
        assert_eq!(read_mesh(&bytes, Path::new("m.bin")).unwrap(), mesh);
        let cube = cube(0.5);
        assert_eq!(
            read_mesh(&write_mesh(&cube), Path::new("c.bin")).unwrap(),
            cube
        );
    }

    #[test]
    fn every_truncation_is_an_error() {
        let bytes = write_mesh(&cube(0.5));
        for len in 0..bytes.len() {
            let err = read_mesh(&bytes[..len], Path::new("cut.bin")).unwrap_err();
            assert!(err.to_string().contains("`cut.bin`"), "{err}");
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(read_mesh(&longer, Path::new("x")).is_err());
    }

    #[test]
    fn junk_and_bad_indices_are_errors() {
        let mut rng = crate::util::Rng::new(1);
        let junk: Vec<u8> = (0..300).map(|_| rng.next_u64() as u8).collect();
        assert!(read_mesh(&junk, Path::new("junk")).is_err());
        let mut header_only = MAGIC.to_vec();
        for n in [1u32, u32::MAX, u32::MAX, u32::MAX] {
            header_only.extend_from_slice(&n.to_le_bytes());
        }
        assert!(
            read_mesh(&header_only, Path::new("huge"))
                .unwrap_err()
                .to_string()
                .contains("truncated")
        );
        let mut mesh = cube(0.5);
        mesh.triangles[0][0] = 1000;
        let err = read_mesh(&write_mesh(&mesh), Path::new("bad")).unwrap_err();
        assert!(
            err.to_string().contains("triangle 0 uses vertex 1000"),
            "{err}"
        );
        let mut v2 = write_mesh(&cube(0.5));
        v2[8] = 2;
        assert!(
            read_mesh(&v2, Path::new("v2"))
                .unwrap_err()
                .to_string()
                .contains("version 2")
        );
    }
}
