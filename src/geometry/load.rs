//! From a mesh file to a clean [`Mesh`]: parts, normalisation, welding,
//! degenerate-triangle removal, UVs and crease-angle normals.
//!
//! Every format reader produces a [`SourceMesh`]; [`process`] is the one place
//! where it becomes a [`Mesh`], so OBJ and glTF inputs are treated identically.
//! The result is Y-up, front towards +Z, centred at the origin and scaled so its
//! longest bounding-box side is 1.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use glam::{Mat3, Vec2, Vec3};
use serde::{Deserialize, Serialize};

use super::error::GeometryError;
use super::labels::read_labels;
use super::mesh::{Bounds, Mesh, Part, UvSource};
use super::source::{MaterialInfo, NameTable, SourceMesh};
use super::uv::{SmartUvOptions, smart_uv_project};

/// The most parts a 16-bit mask can tell apart (0 is the background).
pub const MAX_PARTS: usize = u16::MAX as usize;

/// How faces are grouped into material parts.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PartBy {
    /// One part per distinct material name (`usemtl`, glTF material), wherever
    /// its faces are; a file with one material but several named groups gets
    /// one part per group instead.
    #[default]
    Material,
    /// One part per distinct `o`/`g` name (OBJ) or node / mesh name (glTF).
    Group,
    /// One part per distinct label in a per-face label file (see [`super::labels`]).
    Labels(PathBuf),
    /// By material, and a mesh that is then one part is split automatically
    /// (see [`super::segment`]).
    Auto,
}

/// The axis that points up in the source file; it becomes +Y.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum UpAxis {
    #[serde(rename = "+x", alias = "x")]
    PosX,
    #[serde(rename = "-x")]
    NegX,
    /// Sweet Home 3D, 3D-FUTURE, glTF.
    #[default]
    #[serde(rename = "+y", alias = "y")]
    PosY,
    #[serde(rename = "-y")]
    NegY,
    /// Blender, 3ds Max: the rotation also turns Blender's front (-Y) into our front (+Z).
    #[serde(rename = "+z", alias = "z")]
    PosZ,
    #[serde(rename = "-z")]
    NegZ,
}

impl UpAxis {
    /// The proper rotation taking this axis to +Y.
    pub fn to_y_up(self) -> Mat3 {
        // Columns are the images of the source x, y and z axes.
        let (x, y, z) = match self {
            UpAxis::PosY => (Vec3::X, Vec3::Y, Vec3::Z),
            UpAxis::NegY => (Vec3::X, Vec3::NEG_Y, Vec3::NEG_Z),
            UpAxis::PosZ => (Vec3::X, Vec3::NEG_Z, Vec3::Y),
            UpAxis::NegZ => (Vec3::X, Vec3::Z, Vec3::NEG_Y),
            UpAxis::PosX => (Vec3::Y, Vec3::NEG_X, Vec3::Z),
            UpAxis::NegX => (Vec3::NEG_Y, Vec3::X, Vec3::Z),
        };
        Mat3::from_cols(x, y, z)
    }
}

/// Which parts get UVs from [`smart_uv_project`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UvMode {
    /// Parts whose faces do not all have source UVs.
    #[default]
    Missing,
    /// Every part (source UVs are replaced).
    Always,
    /// None: parts without source UVs keep zero UVs.
    Never,
}

/// Default crease angle in degrees. The paper does not give one; 45 degrees keeps
/// the 8-sided cylinders common in furniture models smooth and box edges sharp.
pub const DEFAULT_CREASE_ANGLE_DEG: f32 = 45.0;

/// Default welding distance, in units of the normalised (unit) bounding box.
pub const DEFAULT_WELD_EPSILON: f32 = 1e-5;

/// Default triangle limit: larger meshes are refused, not slowly rendered.
pub const DEFAULT_MAX_TRIANGLES: usize = 2_000_000;

/// How to turn a mesh file into a [`Mesh`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoadOptions {
    /// How faces are grouped into parts.
    pub parts: PartBy,
    /// The source's up axis.
    pub up_axis: UpAxis,
    /// A 3x3 matrix, row by row, applied to the source points before `up_axis`
    /// (`p' = M p`): Sweet Home 3D's `modelRotation`, which turns a model that is
    /// not stored Y-up into Sweet Home 3D's frame. A mirroring matrix also flips
    /// the faces' winding so they still face out.
    pub model_rotation: Option<[f32; 9]>,
    /// Vertices closer than this (in the unit box) are merged.
    pub weld_epsilon: f32,
    /// Normals are smoothed across edges whose faces meet at less than this angle (degrees).
    pub crease_angle_deg: f32,
    /// Which parts are unwrapped.
    pub uv: UvMode,
    /// Unwrapping settings.
    pub smart_uv: SmartUvOptions,
    /// More triangles than this is an error.
    pub max_triangles: usize,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            parts: PartBy::Material,
            up_axis: UpAxis::PosY,
            model_rotation: None,
            weld_epsilon: DEFAULT_WELD_EPSILON,
            crease_angle_deg: DEFAULT_CREASE_ANGLE_DEG,
            uv: UvMode::Missing,
            smart_uv: SmartUvOptions::default(),
            max_triangles: DEFAULT_MAX_TRIANGLES,
        }
    }
}

/// What loading did, for the summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoadReport {
    /// Bounding box in source units and axes (after the up-axis rotation).
    pub source_bounds: Bounds,
    /// Source units per unit of the normalised mesh.
    pub source_scale: f32,
    /// Triangles after triangulation, before cleaning.
    pub source_triangles: usize,
    /// Triangles dropped as degenerate (zero area or repeated vertex after welding).
    pub dropped_degenerate: usize,
    /// Per part (aligned with `Mesh::parts`): what the source says about its material.
    pub materials: Vec<MaterialInfo>,
    /// Per part: the number of UV islands when its UVs were generated.
    pub uv_islands: Vec<Option<usize>>,
    /// Things worth telling the user that did not stop loading.
    pub warnings: Vec<String>,
}

/// Reads a mesh file (by extension: `.obj`, `.gltf`, `.glb`) and processes it.
pub fn load(path: &Path, options: &LoadOptions) -> Result<(Mesh, LoadReport), GeometryError> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let source = match extension.as_deref() {
        Some("obj") => super::obj::read_obj(path)?,
        Some("gltf" | "glb") => super::gltf_mesh::read_gltf(path)?,
        _ => {
            return Err(GeometryError::UnsupportedFormat {
                path: path.to_owned(),
            });
        }
    };
    process(source, path, options)
}

/// Turns a [`SourceMesh`] into a clean [`Mesh`]; `path` names it in errors.
pub fn process(
    mut source: SourceMesh,
    path: &Path,
    options: &LoadOptions,
) -> Result<(Mesh, LoadReport), GeometryError> {
    let mut warnings = source.warnings.clone();
    if source.triangles.is_empty() {
        return Err(GeometryError::NoFaces {
            path: path.to_owned(),
            detail: String::new(),
        });
    }
    if source.triangles.len() > options.max_triangles {
        return Err(GeometryError::TooManyTriangles {
            path: path.to_owned(),
            count: source.triangles.len(),
            limit: options.max_triangles,
        });
    }
    for (t, tri) in source.triangles.iter().enumerate() {
        if let Some(&i) = tri.iter().find(|&&i| i as usize >= source.positions.len()) {
            return Err(GeometryError::IndexOutOfRange {
                path: path.to_owned(),
                face: source.faces.get(t).map_or(t, |&f| f as usize) + 1,
                index: u64::from(i),
                count: source.positions.len(),
            });
        }
    }
    if let Some(index) = source.positions.iter().position(|p| !p.is_finite()) {
        return Err(GeometryError::NonFinite {
            path: path.to_owned(),
            index,
            value: source.positions[index].to_array(),
        });
    }

    // Parts, named in order of first use.
    let (part_of_triangle, part_names, part_info) =
        assign_parts(&source, path, &options.parts, &mut warnings)?;

    // Orientation and normalisation, from the vertices faces actually use.
    let mut rotation = options.up_axis.to_y_up();
    if let Some(rows) = options.model_rotation {
        let model = Mat3::from_cols_array(&rows).transpose();
        if !(model.is_finite() && model.determinant().abs() > 1e-6) {
            return Err(GeometryError::BadRotation {
                path: path.to_owned(),
                rows,
            });
        }
        if model.determinant() < 0.0 {
            for tri in &mut source.triangles {
                tri.swap(1, 2);
            }
            for uvs in source.corner_uvs.iter_mut().flatten() {
                uvs.swap(1, 2);
            }
        }
        rotation *= model;
    }
    let rotated: Vec<Vec3> = source.positions.iter().map(|&p| rotation * p).collect();
    let used = source
        .triangles
        .iter()
        .flatten()
        .map(|&i| rotated[i as usize]);
    let source_bounds = Bounds::of_points(used).expect("triangles exist");
    let extent = source_bounds.extent().max_element();
    if extent <= 0.0 || !extent.is_finite() {
        return Err(GeometryError::NoFaces {
            path: path.to_owned(),
            detail: format!(" (all {} faces are degenerate)", source.face_count),
        });
    }
    let center = source_bounds.center();
    let normalised: Vec<Vec3> = rotated.iter().map(|&p| (p - center) / extent).collect();

    // Welding, then dropping what welding made degenerate.
    let (weld_positions, weld_of_vertex) = weld(&normalised, options.weld_epsilon);
    let mut kept = Vec::with_capacity(source.triangles.len());
    for (t, tri) in source.triangles.iter().enumerate() {
        let w = tri.map(|i| weld_of_vertex[i as usize]);
        if w[0] == w[1] || w[1] == w[2] || w[0] == w[2] {
            continue;
        }
        let [a, b, c] = w.map(|i| weld_positions[i as usize]);
        // Area below ~1e-12 of the unit box: no pixel or texel will ever see it,
        // and its normal is noise.
        if (b - a).cross(c - a).length() <= 2e-12 {
            continue;
        }
        kept.push((t, w));
    }
    let dropped_degenerate = source.triangles.len() - kept.len();
    if kept.is_empty() {
        return Err(GeometryError::NoFaces {
            path: path.to_owned(),
            detail: format!(" (all {} faces are degenerate)", source.face_count),
        });
    }

    // One part under `auto`: split it by geometry.
    let single = kept
        .iter()
        .all(|&(t, _)| part_of_triangle[t] == part_of_triangle[kept[0].0]);
    let (part_of_triangle, part_names, part_info) = if options.parts == PartBy::Auto && single {
        let original = part_of_triangle[kept[0].0] as usize;
        let welded: Vec<[u32; 3]> = kept.iter().map(|&(_, w)| w).collect();
        let seg = super::segment::segment(&weld_positions, &welded);
        let mut relabelled = part_of_triangle;
        for (k, &(t, _)) in kept.iter().enumerate() {
            relabelled[t] = seg.labels[k];
        }
        warnings.push(format!(
            "`{}` loads as one part: split automatically into {} ({})",
            path.display(),
            seg.names.len(),
            seg.names.join(", ")
        ));
        let info = part_info[original].clone();
        let count = seg.names.len();
        (relabelled, seg.names, vec![info; count])
    } else {
        (part_of_triangle, part_names, part_info)
    };

    // Parts that lost every face are dropped; the rest are renumbered in order.
    let mut part_remap = vec![u32::MAX; part_names.len()];
    let mut parts: Vec<(String, MaterialInfo)> = Vec::new();
    for &(t, _) in &kept {
        let p = part_of_triangle[t] as usize;
        if part_remap[p] == u32::MAX {
            part_remap[p] = parts.len() as u32;
            parts.push((part_names[p].clone(), part_info[p].clone()));
        }
    }
    for (p, name) in part_names.iter().enumerate() {
        if part_remap[p] == u32::MAX {
            warnings.push(format!(
                "part `{name}` has only degenerate faces and was dropped"
            ));
        }
    }
    if parts.len() > MAX_PARTS {
        return Err(GeometryError::TooManyParts {
            path: path.to_owned(),
            count: parts.len(),
            limit: MAX_PARTS,
        });
    }
    if parts.len() == 1 {
        warnings.push(format!(
            "`{}` has a single part (`{}`): every face gets the same material",
            path.display(),
            parts[0].0
        ));
    }
    let triangles: Vec<[u32; 3]> = kept.iter().map(|&(_, w)| w).collect();
    let triangle_parts: Vec<u32> = kept
        .iter()
        .map(|&(t, _)| part_remap[part_of_triangle[t] as usize])
        .collect();
    let source_uvs: Vec<Option<[Vec2; 3]>> =
        kept.iter().map(|&(t, _)| source.corner_uvs[t]).collect();

    // UVs per part: from the source, or unwrapped.
    let mut corner_uvs = vec![[Vec2::ZERO; 3]; triangles.len()];
    let mut uv_sources = Vec::with_capacity(parts.len());
    let mut uv_islands = Vec::with_capacity(parts.len());
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); parts.len()];
    for (t, &p) in triangle_parts.iter().enumerate() {
        members[p as usize].push(t);
    }
    for part_triangles in &members {
        let has_source = part_triangles.iter().all(|&t| source_uvs[t].is_some());
        let generate = match options.uv {
            UvMode::Always => true,
            UvMode::Missing => !has_source,
            UvMode::Never => false,
        };
        if generate {
            let tris: Vec<[u32; 3]> = part_triangles.iter().map(|&t| triangles[t]).collect();
            let unwrap = smart_uv_project(&weld_positions, &tris, &options.smart_uv);
            for (&t, uv) in part_triangles.iter().zip(&unwrap.corner_uvs) {
                corner_uvs[t] = *uv;
            }
            uv_sources.push(UvSource::Generated);
            uv_islands.push(Some(unwrap.island_count));
        } else if has_source {
            for &t in part_triangles {
                corner_uvs[t] = source_uvs[t].unwrap_or_default();
            }
            uv_sources.push(UvSource::Source);
            uv_islands.push(None);
        } else {
            uv_sources.push(UvSource::Missing);
            uv_islands.push(None);
        }
    }

    let corner_normals = crease_normals(&weld_positions, &triangles, options.crease_angle_deg);

    // Vertices: one per distinct (welded position, normal, uv).
    let mut mesh = Mesh {
        triangle_parts,
        parts: parts
            .iter()
            .zip(&uv_sources)
            .map(|((name, _), &uv)| Part {
                name: name.clone(),
                uv,
            })
            .collect(),
        ..Default::default()
    };
    let mut vertex_of: HashMap<(u32, [u32; 3], [u32; 2]), u32> = HashMap::new();
    mesh.triangles = triangles
        .iter()
        .enumerate()
        .map(|(t, tri)| {
            std::array::from_fn(|k| {
                let n = corner_normals[t][k];
                let uv = corner_uvs[t][k];
                let key = (
                    tri[k],
                    n.to_array().map(f32::to_bits),
                    uv.to_array().map(f32::to_bits),
                );
                *vertex_of.entry(key).or_insert_with(|| {
                    mesh.positions.push(weld_positions[tri[k] as usize]);
                    mesh.normals.push(n);
                    mesh.uvs.push(uv);
                    (mesh.positions.len() - 1) as u32
                })
            })
        })
        .collect();

    let report = LoadReport {
        source_bounds,
        source_scale: extent,
        source_triangles: source.triangles.len(),
        dropped_degenerate,
        materials: parts.into_iter().map(|(_, info)| info).collect(),
        uv_islands,
        warnings,
    };
    Ok((mesh, report))
}

type PartAssignment = (Vec<u32>, Vec<String>, Vec<MaterialInfo>);

fn assign_parts(
    source: &SourceMesh,
    path: &Path,
    by: &PartBy,
    warnings: &mut Vec<String>,
) -> Result<PartAssignment, GeometryError> {
    let material_info = |m: u32| {
        source
            .material_info
            .get(m as usize)
            .cloned()
            .unwrap_or_default()
    };
    match by {
        // One material shared by several named groups (3D-FUTURE's raw OBJs:
        // `g solid_001`, `g glass_001` under one `usemtl wire_...`): the groups
        // are the only parts the file has, so they are used.
        PartBy::Material | PartBy::Auto
            if source.material_names.len() == 1
                && source.group_names.len() > 1
                && source
                    .group_names
                    .iter()
                    .any(|g| g != super::obj::DEFAULT_NAME) =>
        {
            warnings.push(format!(
                "`{}` has one material (`{}`) for {} groups: one part per group",
                path.display(),
                source.material_names[0],
                source.group_names.len()
            ));
            let info = material_info(0);
            Ok((
                source.groups.clone(),
                source.group_names.clone(),
                vec![info; source.group_names.len()],
            ))
        }
        PartBy::Material | PartBy::Auto => Ok((
            source.materials.clone(),
            source.material_names.clone(),
            (0..source.material_names.len() as u32)
                .map(material_info)
                .collect(),
        )),
        PartBy::Group => Ok((
            source.groups.clone(),
            source.group_names.clone(),
            vec![MaterialInfo::default(); source.group_names.len()],
        )),
        PartBy::Labels(file) => {
            // A relative label file is relative to the mesh.
            let file = path.parent().map_or(file.clone(), |dir| dir.join(file));
            let labels = read_labels(&file, source.face_count)?;
            let mut names = NameTable::default();
            let parts = source
                .faces
                .iter()
                .map(|&f| names.intern(&labels[f as usize]))
                .collect();
            let count = names.names.len();
            Ok((parts, names.names, vec![MaterialInfo::default(); count]))
        }
    }
}

/// Merges points closer than `epsilon`: returns the merged points and, per input
/// point, its merged index. The first point of a cluster represents it, so the
/// result does not depend on anything but the input order.
pub fn weld(points: &[Vec3], epsilon: f32) -> (Vec<Vec3>, Vec<u32>) {
    let epsilon = epsilon.max(f32::MIN_POSITIVE);
    let cell = |p: Vec3| (p / epsilon).floor().as_ivec3();
    let mut grid: HashMap<glam::IVec3, Vec<u32>> = HashMap::new();
    let mut merged: Vec<Vec3> = Vec::new();
    let mut index = Vec::with_capacity(points.len());
    for &p in points {
        let c = cell(p);
        let mut found = None;
        'search: for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let near =
                        grid.get(&(c + glam::IVec3::new(dx, dy, dz)))
                            .and_then(|candidates| {
                                candidates.iter().find(|&&m| {
                                    merged[m as usize].distance_squared(p) <= epsilon * epsilon
                                })
                            });
                    if let Some(&m) = near {
                        found = Some(m);
                        break 'search;
                    }
                }
            }
        }
        let m = found.unwrap_or_else(|| {
            merged.push(p);
            let m = (merged.len() - 1) as u32;
            grid.entry(c).or_default().push(m);
            m
        });
        index.push(m);
    }
    (merged, index)
}

/// Per-corner normals: the angle-weighted average of the normals of the faces
/// around the corner's vertex that meet the corner's own face at less than the
/// crease angle. (Per corner, not per smoothing group, so a vertex where a
/// smooth region meets a sharp edge gets one normal per side.)
pub fn crease_normals(
    positions: &[Vec3],
    triangles: &[[u32; 3]],
    crease_angle_deg: f32,
) -> Vec<[Vec3; 3]> {
    let cos_crease = crease_angle_deg.to_radians().cos();
    let face_normals: Vec<Vec3> = triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| positions[i as usize]);
            (b - a).cross(c - a).normalize_or_zero()
        })
        .collect();
    let corner_angles: Vec<[f32; 3]> = triangles
        .iter()
        .map(|t| {
            let p = t.map(|i| positions[i as usize]);
            std::array::from_fn(|k| {
                let (a, b, c) = (p[k], p[(k + 1) % 3], p[(k + 2) % 3]);
                (b - a).angle_between(c - a)
            })
        })
        .collect();
    // Corners around each vertex, as a compressed adjacency list.
    let mut start = vec![0u32; positions.len() + 1];
    for t in triangles {
        for &v in t {
            start[v as usize + 1] += 1;
        }
    }
    for v in 0..positions.len() {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    let mut corners = vec![(0u32, 0u8); triangles.len() * 3];
    for (t, tri) in triangles.iter().enumerate() {
        for (k, &v) in tri.iter().enumerate() {
            corners[fill[v as usize] as usize] = (t as u32, k as u8);
            fill[v as usize] += 1;
        }
    }
    triangles
        .iter()
        .enumerate()
        .map(|(t, tri)| {
            let own = face_normals[t];
            std::array::from_fn(|k| {
                let v = tri[k] as usize;
                let mut sum = Vec3::ZERO;
                for &(u, j) in &corners[start[v] as usize..start[v + 1] as usize] {
                    let n = face_normals[u as usize];
                    if n.dot(own) >= cos_crease {
                        sum += n * corner_angles[u as usize][j as usize];
                    }
                }
                let n = sum.normalize_or_zero();
                if n == Vec3::ZERO { own } else { n }
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn soup(
        positions: &[[f32; 3]],
        triangles: &[[u32; 3]],
        materials: &[u32],
        names: &[&str],
    ) -> SourceMesh {
        let mut s = SourceMesh {
            positions: positions.iter().map(|&p| Vec3::from_array(p)).collect(),
            material_names: names.iter().map(|s| s.to_string()).collect(),
            group_names: vec!["g".into()],
            ..Default::default()
        };
        for (t, tri) in triangles.iter().enumerate() {
            s.push_polygon(tri, None, materials[t], 0);
        }
        s
    }

    #[test]
    fn up_axis_rotations_are_proper_and_map_up_to_y() {
        for (axis, up) in [
            (UpAxis::PosX, Vec3::X),
            (UpAxis::NegX, Vec3::NEG_X),
            (UpAxis::PosY, Vec3::Y),
            (UpAxis::NegY, Vec3::NEG_Y),
            (UpAxis::PosZ, Vec3::Z),
            (UpAxis::NegZ, Vec3::NEG_Z),
        ] {
            let m = axis.to_y_up();
            assert!((m.determinant() - 1.0).abs() < 1e-6, "{axis:?}");
            assert!((m * up - Vec3::Y).length() < 1e-6, "{axis:?}");
        }
        // Blender's front (-Y when Z is up) becomes our front (+Z).
        assert!((UpAxis::PosZ.to_y_up() * Vec3::NEG_Y - Vec3::Z).length() < 1e-6);
    }

    #[test]
    fn normalises_welds_and_drops_degenerates() {
        // Two triangles of a 200 x 100 quad in centimetres, with its shared edge
        // duplicated (as per-object OBJ vertices are), plus a sliver and a
        // triangle that welding collapses.
        let s = soup(
            &[
                [100.0, 0.0, 0.0],
                [300.0, 0.0, 0.0],
                [300.0, 100.0, 0.0],
                [100.0, 0.0, 0.0],
                [300.0, 100.0, 0.0],
                [100.0, 100.0, 0.0],
                [100.0, 0.0, 0.0],
                [200.0, 0.0, 0.0],
                [100.0000001, 0.0, 0.0],
            ],
            &[[0, 1, 2], [3, 4, 5], [0, 7, 1], [6, 7, 8]],
            &[0, 0, 1, 1],
            &["top", "edge"],
        );
        let (mesh, report) = process(s, Path::new("q.obj"), &LoadOptions::default()).unwrap();
        assert_eq!(mesh.triangle_count(), 2);
        assert_eq!(report.dropped_degenerate, 2);
        assert_eq!(report.source_scale, 200.0);
        // The part of the dropped faces is gone, and we say so.
        assert_eq!(mesh.parts.len(), 1);
        assert!(report.warnings.iter().any(|w| w.contains("`edge`")));
        assert!(report.warnings.iter().any(|w| w.contains("single part")));
        let b = mesh.bounds().unwrap();
        assert!((b.min - Vec3::new(-0.5, -0.25, 0.0)).length() < 1e-6);
        assert!((b.max - Vec3::new(0.5, 0.25, 0.0)).length() < 1e-6);
        // Welded: the flat quad shares its diagonal vertices, 4 in all.
        assert_eq!(mesh.vertex_count(), 4);
        assert!(mesh.normals.iter().all(|n| (*n - Vec3::Z).length() < 1e-6));
        assert_eq!(mesh.parts[0].uv, UvSource::Generated);
        assert!(mesh.check().is_ok());
    }

    #[test]
    fn crease_angle_splits_sharp_edges_only() {
        // A roof: two faces meeting at a ridge, at 90 degrees to each other.
        let positions = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(1.0, 1.0, 1.0),
            Vec3::new(2.0, 0.0, 0.0),
            Vec3::new(2.0, 0.0, 1.0),
        ];
        let triangles = [[0, 1, 3], [0, 3, 2], [2, 3, 5], [2, 5, 4]];
        let sharp = crease_normals(&positions, &triangles, 45.0);
        let left = Vec3::new(-1.0, 1.0, 0.0).normalize();
        assert!((sharp[1][2] - left).length() < 1e-5, "{:?}", sharp[1][2]);
        let smooth = crease_normals(&positions, &triangles, 100.0);
        // Both sides contribute; the ridge normal points straight up.
        assert!(
            (smooth[1][2] - Vec3::Y).length() < 1e-5,
            "{:?}",
            smooth[1][2]
        );
        assert!((smooth[0][0] - left).length() < 1e-5);
    }

    #[test]
    fn weld_merges_within_epsilon_across_cell_borders() {
        let e = 1e-3;
        let points = [
            Vec3::new(0.00099, 0.0, 0.0),
            Vec3::new(0.00101, 0.0, 0.0), // other cell, 2e-5 away
            Vec3::new(0.0035, 0.0, 0.0),
        ];
        let (merged, index) = weld(&points, e);
        assert_eq!(merged.len(), 2);
        assert_eq!(index, [0, 0, 1]);
    }

    #[test]
    fn bad_input_is_refused_with_a_reason() {
        let s = soup(
            &[[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            &[[0, 1, 2]],
            &[0],
            &["m"],
        );
        let limit = LoadOptions {
            max_triangles: 0,
            ..Default::default()
        };
        let err = process(s.clone(), Path::new("t.obj"), &limit).unwrap_err();
        assert!(
            err.to_string().contains("more than the limit of 0"),
            "{err}"
        );
        let mut nan = s.clone();
        nan.positions[1].y = f32::NAN;
        assert!(matches!(
            process(nan, Path::new("t.obj"), &LoadOptions::default()),
            Err(GeometryError::NonFinite { index: 1, .. })
        ));
        let flat = soup(
            &[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
            &[[0, 1, 2]],
            &[0],
            &["m"],
        );
        let err = process(flat, Path::new("t.obj"), &LoadOptions::default()).unwrap_err();
        assert!(
            err.to_string()
                .contains("no faces (all 1 faces are degenerate)"),
            "{err}"
        );
        let empty = SourceMesh::default();
        assert!(matches!(
            process(empty, Path::new("t.obj"), &LoadOptions::default()),
            Err(GeometryError::NoFaces { .. })
        ));
        let mut out_of_range = s;
        out_of_range.triangles[0][2] = 9;
        assert!(matches!(
            process(out_of_range, Path::new("t.obj"), &LoadOptions::default()),
            Err(GeometryError::IndexOutOfRange { index: 9, .. })
        ));
    }

    #[test]
    fn missing_file_and_unknown_format_are_errors() {
        let err = load(Path::new("/nonexistent/chair.obj"), &LoadOptions::default()).unwrap_err();
        assert!(
            err.to_string().contains("`/nonexistent/chair.obj`"),
            "{err}"
        );
        let err = load(Path::new("chair.fbx"), &LoadOptions::default()).unwrap_err();
        assert!(matches!(err, GeometryError::UnsupportedFormat { .. }));
    }

    /// A tetrahedron's signed volume from its outward-wound faces (positive).
    fn signed_volume(mesh: &Mesh) -> f32 {
        mesh.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }

    #[test]
    fn model_rotation_applies_before_up_axis_and_keeps_faces_outward() {
        // A tetrahedron 4 long along X, wound outward.
        let tetra = || {
            soup(
                &[
                    [0.0, 0.0, 0.0],
                    [4.0, 0.0, 0.0],
                    [0.0, 1.0, 0.0],
                    [0.0, 0.0, 1.0],
                ],
                &[[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
                &[0, 0, 0, 0],
                &["m"],
            )
        };
        let (plain, _) = process(tetra(), Path::new("t.obj"), &LoadOptions::default()).unwrap();
        assert!(signed_volume(&plain) > 0.0);
        // Sweet Home 3D's `modelRotation#69` of Scopia, rows `0 0 1 / -1 0 0 / 0 -1 0`:
        // p' = (z, -x, -y), so the long X side becomes the (negative) Y side.
        let options = LoadOptions {
            model_rotation: Some([0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0]),
            ..Default::default()
        };
        let (rotated, report) = process(tetra(), Path::new("t.obj"), &options).unwrap();
        let size = report.source_bounds.extent();
        assert!((size - Vec3::new(1.0, 4.0, 1.0)).length() < 1e-5, "{size}");
        assert!(signed_volume(&rotated) > 0.0);
        // Then the up axis: +Z up turns source Y into -Z.
        let options = LoadOptions {
            up_axis: UpAxis::PosZ,
            ..options
        };
        let (_, report) = process(tetra(), Path::new("t.obj"), &options).unwrap();
        assert!((report.source_bounds.extent() - Vec3::new(1.0, 1.0, 4.0)).length() < 1e-5);
        // A mirror flips the winding back, so faces still face out.
        let mirror = LoadOptions {
            model_rotation: Some([-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
            ..Default::default()
        };
        let (mirrored, _) = process(tetra(), Path::new("t.obj"), &mirror).unwrap();
        assert!(signed_volume(&mirrored) > 0.0);
        let singular = LoadOptions {
            model_rotation: Some([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]),
            ..Default::default()
        };
        let err = process(tetra(), Path::new("t.obj"), &singular).unwrap_err();
        assert!(err.to_string().contains("singular"), "{err}");
    }

    #[test]
    fn one_material_over_named_groups_gives_one_part_per_group() {
        // 3D-FUTURE's OBJ style: unnamed groups sharing one `wire_` material.
        let text = "mtllib model.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\ng solid_001\nusemtl wire_153228184\nf 1 3 2\nf 1 2 4\ng glass_001\nf 1 4 3\nf 2 3 4\n";
        let source =
            super::super::obj::parse_obj(text.as_bytes(), Path::new("raw_model.obj")).unwrap();
        let (mesh, report) =
            process(source, Path::new("raw_model.obj"), &LoadOptions::default()).unwrap();
        let names: Vec<&str> = mesh.parts.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["solid_001", "glass_001"]);
        assert!(
            report
                .warnings
                .iter()
                .any(|w| w.contains("one material (`wire_153228184`) for 2 groups")),
            "{:?}",
            report.warnings
        );
        // With one material and no groups, one part stays one part.
        let text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl wire_1\nf 1 2 3\n";
        let source = super::super::obj::parse_obj(text.as_bytes(), Path::new("m.obj")).unwrap();
        let (mesh, _) = process(source, Path::new("m.obj"), &LoadOptions::default()).unwrap();
        assert_eq!(mesh.parts.len(), 1);
    }
}

#[cfg(test)]
mod sweethome3d_tests {
    use super::*;
    use crate::geometry::mesh::test_data::{SWEETHOME3D, sweethome3d_dir};
    use crate::geometry::uv::{find_uv_overlap, texel_density};

    #[test]
    fn the_seven_models_load_with_their_parts() {
        let dir = sweethome3d_dir();
        for (file, names) in SWEETHOME3D {
            let (mesh, report) = load(&dir.join(file), &LoadOptions::default()).unwrap();
            let got: Vec<&str> = mesh.parts.iter().map(|p| p.name.as_str()).collect();
            assert_eq!(got, names, "{file}");
            assert!(mesh.check().is_ok(), "{file}");
            assert!(report.warnings.is_empty(), "{file}: {:?}", report.warnings);
            // Unit box, centred, longest side 1.
            let b = mesh.bounds().unwrap();
            assert!(b.center().length() < 1e-5, "{file}");
            assert!((b.extent().max_element() - 1.0).abs() < 1e-5, "{file}");
            // Every part has triangles and area; generated UVs never overlap.
            for (p, part) in mesh.parts.iter().enumerate() {
                assert!(
                    mesh.part_triangle_counts()[p] > 0 && mesh.part_areas()[p] > 0.0,
                    "{file}"
                );
                if part.uv == UvSource::Generated {
                    let uvs: Vec<[Vec2; 3]> = (0..mesh.triangle_count())
                        .filter(|&t| mesh.triangle_parts[t] == p as u32)
                        .map(|t| mesh.triangles[t].map(|i| mesh.uvs[i as usize]))
                        .collect();
                    assert_eq!(find_uv_overlap(&uvs), None, "{file} part {}", part.name);
                    let density = texel_density(&mesh, p as u32).unwrap();
                    assert!(
                        density.spread < 1.6,
                        "{file} part {}: {density:?}",
                        part.name
                    );
                }
            }
        }
    }
}

#[cfg(test)]
mod segment_tests {
    use super::*;
    use crate::geometry::mesh::test_data::{SWEETHOME3D, sweethome3d_dir};
    use crate::geometry::segment::part_iou;

    /// The real Sweet Home 3D models with their parts merged on purpose (one
    /// material, one group), split again by `parts = "auto"`: the recovered
    /// parts' face-area IoU with the true (`usemtl`) parts. Figures in
    /// `docs/segmentation.md`.
    #[test]
    fn auto_parts_recover_merged_sweet_home_3d_parts() {
        let dir = sweethome3d_dir();
        let mut means = (0.0f32, 0.0f32);
        for (file, _) in SWEETHOME3D {
            let path = dir.join(file);
            let (truth, _) = load(&path, &LoadOptions::default()).unwrap();
            let mut merged = super::super::obj::read_obj(&path).unwrap();
            merged.materials.iter_mut().for_each(|m| *m = 0);
            merged.material_names = vec!["merged".into()];
            merged.groups.iter_mut().for_each(|g| *g = 0);
            merged.group_names = vec!["merged".into()];
            let auto = LoadOptions {
                parts: PartBy::Auto,
                ..Default::default()
            };
            let (found, report) = process(merged, &path, &auto).unwrap();
            assert_eq!(found.triangle_count(), truth.triangle_count(), "{file}");
            let areas: Vec<f32> = (0..truth.triangle_count())
                .map(|t| {
                    let [a, b, c] = truth.triangles[t].map(|i| truth.positions[i as usize]);
                    0.5 * (b - a).cross(c - a).length()
                })
                .collect();
            let iou = part_iou(&areas, &truth.triangle_parts, &found.triangle_parts);
            let one = part_iou(&areas, &truth.triangle_parts, &vec![0; areas.len()]);
            eprintln!(
                "{file}: {} true parts, {} found ({}), IoU {iou:.3} (one part: {one:.3})",
                truth.parts.len(),
                found.parts.len(),
                found
                    .parts
                    .iter()
                    .map(|p| p.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            assert!(
                report
                    .warnings
                    .iter()
                    .any(|w| w.contains("split automatically"))
            );
            means.0 += iou / SWEETHOME3D.len() as f32;
            means.1 += one / SWEETHOME3D.len() as f32;
        }
        eprintln!("mean IoU {:.3}, one part {:.3}", means.0, means.1);
        assert!(means.0 > means.1, "auto parts beat one part: {means:?}");
    }
}
