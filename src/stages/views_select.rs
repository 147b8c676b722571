//! The `views.select` stage: ray-casts the part-id masks of 2 x n candidate
//! cameras, selects views as the paper's appendix does, and renders the images
//! of the selected views. A thin wrapper over [`crate::geometry::view_set`].
//!
//! ```toml
//! [stage.views]
//! kind = "views.select"
//! inputs = { mesh = "load.mesh" }
//! params = { elevations = [15.0, 45.0], azimuths = 8, threshold = 500, resolution = 512 }
//! ```
//!
//! Outputs: `selection` (JSON: `views` with `index`, `elevation`, `azimuth`,
//! `eye`, `target`, `up`, `fov`, size and the parts assigned to each; `parts`
//! with `name`, `mask_id`, `view`, `pixels`, `coverage`; `counts[part][view]`
//! over all candidates; the selection steps; warnings for parts under the
//! threshold or invisible) and `views`, a folder with, per selected view `NN`,
//! `view-NN_mask.png` (16-bit part ids, 0 background, part k = k + 1),
//! `view-NN_depth.png`, `view-NN_normal.png` (ControlNet `normalbae`
//! convention) and `view-NN_white.png` (white material, soft indoor light);
//! see [`crate::geometry::render`] for the encodings.

use crate::geometry::bvh::Bvh;
use crate::geometry::meshfile::read_mesh_file;
use crate::geometry::render::WhiteRenderOptions;
use crate::geometry::view_set::{
    ViewSelectOptions, coverage_warnings, select_and_render, selection_json,
};
use crate::geometry::views::{
    DEFAULT_AZIMUTHS, DEFAULT_ELEVATIONS_DEG, DEFAULT_FILL, DEFAULT_FOV_DEG,
    DEFAULT_PIXEL_THRESHOLD, DEFAULT_RESOLUTION, ViewGrid,
};
use crate::stage::{ArtifactType, Port, StageContext, StageError, StageKind, Wiring};
use crate::util::derive_seed;

/// The `views.select` stage kind.
pub struct ViewsSelect;

crate::stage_params! {
    /// Params of `views.select`.
    pub struct ViewsSelectParams {
        /// Elevations of the camera rings in degrees (the paper uses two; their values are ours).
        pub elevations: Vec<f32> = DEFAULT_ELEVATIONS_DEG.to_vec(),
        /// Cameras per ring (the paper's n).
        pub azimuths: u32 = DEFAULT_AZIMUTHS,
        /// Vertical field of view in degrees.
        pub fov: f32 = DEFAULT_FOV_DEG,
        /// Width and height of every image.
        pub resolution: u32 = DEFAULT_RESOLUTION,
        /// Fraction of the field of view the bounding sphere fills.
        pub fill: f32 = DEFAULT_FILL,
        /// Pixels each part needs in its view (appendix "Camera Views Selection").
        pub threshold: u64 = DEFAULT_PIXEL_THRESHOLD,
        /// Hemisphere samples per pixel of the white render.
        pub white_samples: u32 = WhiteRenderOptions::default().samples,
    }
}

impl ViewsSelectParams {
    fn options(&self, seed: u64) -> ViewSelectOptions {
        ViewSelectOptions {
            grid: ViewGrid {
                elevations_deg: self.elevations.clone(),
                azimuths: self.azimuths,
                fov_deg: self.fov,
                resolution: self.resolution,
                fill: self.fill,
            },
            threshold: self.threshold,
            white: WhiteRenderOptions {
                samples: self.white_samples,
                seed,
                ..WhiteRenderOptions::default()
            },
        }
    }
}

impl StageKind for ViewsSelect {
    type Params = ViewsSelectParams;
    const KIND: &'static str = "views.select";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Places 2 x n look-at cameras on rings around the mesh's bounding sphere, ray-casts each one's part-id mask, and selects views as the paper's appendix does: the front view of the higher elevation, then unavoidable views for parts under the threshold (500 pixels) everywhere else, then a minimum set of views giving every other part the threshold, and their union; each part gets exactly one view. Outputs `selection` (JSON) and `views` (per selected view: part mask, depth, ControlNet normal map, white-material render).";

    fn inputs(_: &Self::Params) -> Option<Vec<Port>> {
        Some(vec![Port::new(
            "mesh",
            ArtifactType::Mesh,
            "the mesh of `mesh.load`",
        )])
    }

    fn outputs(_: &Self::Params) -> Vec<Port> {
        vec![
            Port::new(
                "selection",
                ArtifactType::Json,
                "selected views with cameras, each part's view and pixels, counts[part][view], warnings",
            ),
            Port::new(
                "views",
                ArtifactType::Images,
                "view-NN_{mask,depth,normal,white}.png per selected view NN",
            ),
        ]
    }

    fn validate(params: &Self::Params, _: &Wiring<'_>) -> Result<(), String> {
        params
            .options(0)
            .grid
            .validate()
            .map_err(|e| e.to_string())?;
        if params.white_samples == 0 || params.white_samples > 4096 {
            return Err(format!(
                "param `white_samples` = {} should be in [1, 4096]",
                params.white_samples
            ));
        }
        Ok(())
    }

    fn run(params: &Self::Params, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let mesh_path = ctx.input("mesh")?;
        let mesh = read_mesh_file(mesh_path).map_err(|e| StageError::input(e.to_string()))?;
        let seed = derive_seed(&[
            &ctx.seed.to_le_bytes(),
            ctx.item_id().as_bytes(),
            b"views.select",
        ]);
        let options = params.options(seed);
        let bvh = Bvh::new(&mesh);
        ctx.check_cancelled()?;
        let set = select_and_render(&mesh, &bvh, &options)
            .map_err(|e| StageError::input(format!("item `{}`: {e}", ctx.item_id())))?;
        let dir = ctx.output("views")?;
        for view in &set.rendered {
            let i = view.view.index;
            for (kind, bytes) in [
                ("mask", &view.mask_png),
                ("depth", &view.depth_png),
                ("normal", &view.normal_png),
                ("white", &view.white_png),
            ] {
                let path = dir.join(format!("view-{i:02}_{kind}.png"));
                std::fs::write(&path, bytes).map_err(|e| {
                    StageError::io(format!("cannot write `{}`: {e}", path.display()))
                })?;
            }
        }
        let json = selection_json(&mesh, &set, &options);
        let path = ctx.output("selection")?;
        let text =
            serde_json::to_string_pretty(&json).map_err(|e| StageError::internal(e.to_string()))?;
        std::fs::write(&path, text)
            .map_err(|e| StageError::io(format!("cannot write `{}`: {e}", path.display())))?;
        ctx.note("views", set.selection.views.clone());
        ctx.note("mask_ms", set.mask_time.as_secs_f64() * 1e3);
        let warnings = coverage_warnings(&mesh, &set, options.threshold);
        if !warnings.is_empty() {
            ctx.note("warnings", warnings);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;
    use std::sync::atomic::AtomicBool;

    use super::*;
    use crate::geometry::mesh::test_data::sweethome3d_dir;
    use crate::stages::mesh_load::MeshLoadParams;
    use crate::stages::mesh_load::tests::{item, run as run_load};
    use crate::stages::references_generate::{SelectedViews, ViewImage};

    #[test]
    fn selects_and_renders_what_the_later_stages_read() {
        let load = tempfile::tempdir().unwrap();
        let item = item(
            &sweethome3d_dir(),
            "winchesterArmchair/winchesterArmchair.obj",
        );
        let loaded = run_load(&MeshLoadParams::default(), &item, load.path()).unwrap();
        let staging = tempfile::tempdir().unwrap();
        let cancel = AtomicBool::new(false);
        let inputs = BTreeMap::from([("mesh".to_string(), loaded.join("mesh"))]);
        let outputs = BTreeMap::from([
            ("selection".to_string(), ArtifactType::Json),
            ("views".to_string(), ArtifactType::Images),
        ]);
        let mut ctx = StageContext::new(
            "views",
            Some(&item),
            0,
            None,
            &[],
            &cancel,
            inputs,
            outputs,
            staging.path().to_path_buf(),
        );
        let params = ViewsSelectParams {
            resolution: 256,
            threshold: 125,
            white_samples: 2,
            ..Default::default()
        };
        ViewsSelect::run(&params, &mut ctx).unwrap();
        // Read back the way references.generate and masks.segment do.
        let views = SelectedViews::read(
            &staging.path().join("selection"),
            &staging.path().join("views"),
        )
        .unwrap();
        assert_eq!(
            views.views[0].index, 8,
            "the front view of the higher ring comes first"
        );
        assert_eq!(views.parts.len(), 5);
        for view in &views.views {
            let mask = views
                .image(view.index, ViewImage::Mask)
                .unwrap()
                .into_luma16();
            assert_eq!(mask.dimensions(), (256, 256));
            for kind in [ViewImage::Depth, ViewImage::Normal, ViewImage::White] {
                assert_eq!(views.image(view.index, kind).unwrap().width(), 256);
            }
        }
        for part in &views.parts {
            assert_eq!(usize::from(part.mask_id), part.index + 1);
            assert!(
                part.view
                    .is_none_or(|v| views.views.iter().any(|s| s.index == v))
            );
        }
    }

    #[test]
    fn bad_grids_are_refused_before_running() {
        let inputs = std::collections::BTreeSet::new();
        let wiring = Wiring {
            inputs: &inputs,
            has_service: false,
        };
        for bad in [
            ViewsSelectParams {
                elevations: vec![],
                ..Default::default()
            },
            ViewsSelectParams {
                elevations: vec![90.0],
                ..Default::default()
            },
            ViewsSelectParams {
                resolution: 0,
                ..Default::default()
            },
        ] {
            assert!(ViewsSelect::validate(&bad, &wiring).is_err());
        }
        assert!(ViewsSelect::validate(&ViewsSelectParams::default(), &wiring).is_ok());
    }
}
