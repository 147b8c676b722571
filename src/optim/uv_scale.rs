//! The initial UV scale of a part from the texture scale `materials.match`
//! chose (section 3.4): how many material tiles per unit of the part's UVs
//! make the texture on the mesh as dense as it is in the reference.
//!
//! Matching compares the part's bounding-box crop, of longer side `L`
//! pixels, with an exemplar rectangle of longer side `s` exemplar pixels; an
//! exemplar of `E` pixels shows one tile, so the crop spans `s / E` tiles.
//! On the mesh the same box spans about `L f` UV units, `f` being the part's
//! UV footprint (UV units per pixel, the median over the part's pixels,
//! which ignores grazing outliers). So `k = (s / E) / (L f)`: an estimate
//! that is exact for a flat part facing the camera, which the fit may then
//! refine.

/// The smallest and largest UV scale this estimate returns.
pub const UV_SCALE_RANGE: (f32, f32) = (0.25, 32.0);

/// `k = (s / E) / (L f)` (see the module docs), clamped to
/// [`UV_SCALE_RANGE`]; `None` without footprints or with a degenerate box.
pub fn uv_scale_from_match(
    scale_px: f32,
    exemplar_px: f32,
    bbox_long_px: f32,
    footprints: &[f32],
) -> Option<f32> {
    let mut f: Vec<f32> = footprints
        .iter()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    if f.is_empty() || bbox_long_px <= 0.0 || exemplar_px <= 0.0 || scale_px <= 0.0 {
        return None;
    }
    let mid = f.len() / 2;
    let median = *f.select_nth_unstable_by(mid, f32::total_cmp).1;
    let k = (scale_px / exemplar_px) / (bbox_long_px * median);
    Some(k.clamp(UV_SCALE_RANGE.0, UV_SCALE_RANGE.1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_of_half_a_tile_over_half_a_uv_unit_has_scale_one() {
        // 100 pixels of 0.005 UV units: the box spans 0.5 UV units; 256 of 512
        // exemplar pixels is half a tile, so one tile per UV unit.
        let f = vec![0.005; 9];
        assert!((uv_scale_from_match(256.0, 512.0, 100.0, &f).unwrap() - 1.0).abs() < 1e-6);
        // Outliers at grazing angles do not move the median.
        let mut g = f.clone();
        g.extend([1.0, 1.0, 1.0]);
        assert!((uv_scale_from_match(256.0, 512.0, 100.0, &g).unwrap() - 1.0).abs() < 1e-6);
        assert!(uv_scale_from_match(256.0, 512.0, 100.0, &[]).is_none());
        assert_eq!(
            uv_scale_from_match(512.0, 512.0, 1.0, &f),
            Some(UV_SCALE_RANGE.1)
        );
    }
}
