//! The JSON summary `mesh.load` writes next to the mesh file: what the mesh
//! is made of, for people and for later stages that need names without
//! reading the mesh.

use serde::Serialize;

use super::load::LoadReport;
use super::mesh::{Bounds, Mesh, UvSource};
use super::source::MaterialInfo;
use super::uv::{DensityStats, texel_density};

/// One part in the summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PartSummary {
    pub index: usize,
    /// The value of this part in part-id masks (`index + 1`).
    pub mask_id: usize,
    pub name: String,
    pub triangles: usize,
    /// Surface area in the normalised (unit box) mesh.
    pub area: f64,
    /// Whether the source file had UVs for every face of the part.
    pub has_uv: bool,
    pub uv: UvSource,
    /// UV islands, when the UVs were generated.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub uv_islands: Option<usize>,
    /// Texel-density spread of the part's UVs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub texel_density: Option<DensityStats>,
    /// What the source says about the material.
    pub source_material: MaterialInfo,
}

/// The whole summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MeshSummary {
    pub vertices: usize,
    pub triangles: usize,
    pub parts: Vec<PartSummary>,
    /// Bounding box of the normalised mesh (unit box, centred).
    pub bounds: Bounds,
    /// Bounding box in source units (after the up-axis rotation).
    pub source_bounds: Bounds,
    /// Source units per normalised unit.
    pub source_scale: f32,
    pub source_triangles: usize,
    pub dropped_degenerate: usize,
    pub warnings: Vec<String>,
}

/// Summarises a loaded mesh.
pub fn summarize(mesh: &Mesh, report: &LoadReport) -> MeshSummary {
    let counts = mesh.part_triangle_counts();
    let areas = mesh.part_areas();
    let parts = mesh
        .parts
        .iter()
        .enumerate()
        .map(|(p, part)| PartSummary {
            index: p,
            mask_id: p + 1,
            name: part.name.clone(),
            triangles: counts[p],
            area: areas[p],
            has_uv: part.uv == UvSource::Source,
            uv: part.uv,
            uv_islands: report.uv_islands.get(p).copied().flatten(),
            texel_density: texel_density(mesh, p as u32),
            source_material: report.materials.get(p).cloned().unwrap_or_default(),
        })
        .collect();
    MeshSummary {
        vertices: mesh.vertex_count(),
        triangles: mesh.triangle_count(),
        parts,
        bounds: mesh.bounds().unwrap_or(Bounds {
            min: glam::Vec3::ZERO,
            max: glam::Vec3::ZERO,
        }),
        source_bounds: report.source_bounds,
        source_scale: report.source_scale,
        source_triangles: report.source_triangles,
        dropped_degenerate: report.dropped_degenerate,
        warnings: report.warnings.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::load::{LoadOptions, load};
    use crate::geometry::mesh::test_data::sweethome3d_dir;

    #[test]
    fn summary_of_a_real_model() {
        let path = sweethome3d_dir().join("table/table.obj");
        let (mesh, report) = load(&path, &LoadOptions::default()).unwrap();
        let summary = summarize(&mesh, &report);
        let json = serde_json::to_value(&summary).unwrap();
        assert_eq!(json["parts"][0]["name"], "TableTop");
        assert_eq!(json["parts"][1]["mask_id"], 2);
        assert_eq!(json["parts"][0]["has_uv"], true);
        assert_eq!(
            json["parts"][0]["source_material"]["texture"],
            "Wood_013_COLOR.jpg"
        );
        let total: usize = summary.parts.iter().map(|p| p.triangles).sum();
        assert_eq!(total, summary.triangles);
        // The table is about 1 m wide in centimetres.
        assert!(
            summary.source_scale > 50.0 && summary.source_scale < 300.0,
            "{}",
            summary.source_scale
        );
        assert!((summary.bounds.extent().max_element() - 1.0).abs() < 1e-5);
    }
}
