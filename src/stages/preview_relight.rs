//! The `preview.relight` stage: the fitted model rendered under lighting the
//! fit never saw — each environment alone, then a point light to the
//! north-east and to the south-east over the first environment — from three
//! views, as PNGs and a contact sheet, published to `out/<item>/relight/`.
//! A thin wrapper over [`crate::render::relight`].
//!
//! ```toml
//! [stage.relight]
//! kind = "preview.relight"
//! inputs = { mesh = "load.mesh", fitted = "optimize.fitted", selection = "views.selection" }
//! params = { environments = ["sky", "indoor", "night"], samples = 16 }
//! ```
//!
//! Inputs: `mesh`, `fitted` (see [`crate::export::fitted`]) and, optionally,
//! `selection` (`views.select`'s JSON): its first selected views are used,
//! completed from the `azimuths` param up to `view_count`. Environments are
//! built-in names (`sky`, `indoor`, `night`) or equirectangular `.hdr` files
//! relative to the dataset root (their contents are part of the key).
//! Output `relight`: a folder holding `relight/<setup>_view<k>.png`,
//! `relight/contact_sheet.png` and `relight/index.json` (cameras and lights).

use std::path::PathBuf;
use std::sync::Arc;

use glam::Vec3;
use serde::Deserialize;

use super::materials_export::stage_error;
use crate::export::fitted::FittedModel;
use crate::geometry::bvh::Bvh;
use crate::geometry::camera::Camera;
use crate::geometry::meshfile::read_mesh_file;
use crate::render::relight::preview::write_preview;
use crate::render::relight::setups::{
    self, BUILTIN_ENVIRONMENTS, DEFAULT_VIEW_AZIMUTHS, DEFAULT_VIEW_ELEVATION, PointLightOptions,
};
use crate::render::relight::{PartMaterial, RenderOptions, Scene};
use crate::stage::{ArtifactType, Item, Port, StageContext, StageError, StageKind, Wiring};
use crate::util::derive_seed;

/// The `preview.relight` stage kind.
pub struct PreviewRelight;

crate::stage_params! {
    /// Params of `preview.relight`.
    pub struct PreviewRelightParams {
        /// Side of the maps each fitted graph is evaluated at for rendering.
        pub size: u32 = 512,
        /// Width and height of the images in pixels.
        pub resolution: u32 = 512,
        /// Rays per pixel.
        pub samples: u32 = 16,
        /// Environments: `sky`, `indoor`, `night` (built in) or `.hdr` files relative to the dataset root; the first is also the ambient light of the point-light images.
        pub environments: Vec<String> = vec!["sky".into()],
        /// Degrees the environments are turned about the vertical axis.
        pub rotation: f32 = 0.0,
        /// Exposure multiplier of the images.
        pub exposure: f32 = 1.0,
        /// Scale of the first environment kept as ambient light under the point lights.
        pub ambient: f32 = PointLightOptions::default().ambient,
        /// Elevation of the point lights in degrees.
        pub light_elevation: f32 = PointLightOptions::default().elevation_deg,
        /// Distance of the point lights from the object's centre, in bounding-sphere radii.
        pub light_distance: f32 = PointLightOptions::default().distance,
        /// Number of views.
        pub view_count: usize = 3,
        /// Azimuths of the views in degrees (0 = front, growing to the right), after any selected views.
        pub azimuths: Vec<f32> = DEFAULT_VIEW_AZIMUTHS.to_vec(),
        /// Elevation of those views in degrees.
        pub elevation: f32 = DEFAULT_VIEW_ELEVATION,
        /// A shadow-catching floor under the object.
        pub floor: bool = true,
        /// Grey level of the background (a display value in [0, 1]).
        pub background: f32 = 0.8,
    }
}

impl PreviewRelightParams {
    /// The environments that are files, not built-in names.
    fn files(&self) -> impl Iterator<Item = &String> {
        self.environments
            .iter()
            .filter(|e| !BUILTIN_ENVIRONMENTS.contains(&e.as_str()))
    }
}

#[derive(Debug, Deserialize)]
struct SelectionDoc {
    views: Vec<ViewDoc>,
}

#[derive(Debug, Deserialize)]
struct ViewDoc {
    eye: [f32; 3],
    target: [f32; 3],
    up: [f32; 3],
    fov: f32,
}

/// The cameras of the images (see the module docs).
fn cameras(
    params: &PreviewRelightParams,
    mesh: &crate::geometry::Mesh,
    selection: Option<&std::path::Path>,
) -> Result<Vec<Camera>, StageError> {
    let mut out = Vec::new();
    if let Some(path) = selection {
        let text = std::fs::read_to_string(path).map_err(|e| {
            StageError::input(format!("cannot read selection `{}`: {e}", path.display()))
        })?;
        let doc: SelectionDoc = serde_json::from_str(&text).map_err(|e| {
            StageError::input(format!(
                "selection `{}` has no `views` list of {{\"eye\", \"target\", \"up\", \"fov\"}}: {e}",
                path.display()
            ))
        })?;
        for v in doc.views.into_iter().take(params.view_count) {
            let camera = Camera {
                eye: Vec3::from_array(v.eye),
                target: Vec3::from_array(v.target),
                up: Vec3::from_array(v.up),
                fov_y_deg: v.fov,
                width: params.resolution,
                height: params.resolution,
            };
            let forward = camera.target - camera.eye;
            if !(forward.is_finite() && forward.length() > 0.0)
                || forward.cross(camera.up).length() < 1e-6 * forward.length()
                || !(v.fov > 0.0 && v.fov < 180.0)
            {
                return Err(StageError::input(format!(
                    "selection `{}` has a degenerate camera (eye {:?}, target {:?}, up {:?}, fov {})",
                    path.display(),
                    v.eye,
                    v.target,
                    v.up,
                    v.fov
                )));
            }
            out.push(camera);
        }
    }
    for &az in &params.azimuths {
        if out.len() >= params.view_count {
            break;
        }
        out.push(setups::orbit_camera(
            mesh,
            az,
            params.elevation,
            params.resolution,
        ));
    }
    Ok(out)
}

impl StageKind for PreviewRelight {
    type Params = PreviewRelightParams;
    const KIND: &'static str = "preview.relight";
    const VERSION: u32 = 2;
    const DOC: &'static str = "Renders the fitted model under lighting the fit never saw (section 4.4): each environment (built-in `sky`, `indoor`, `night`, or an `.hdr` file), then a point light to the north-east and to the south-east over the first environment, from three views (the selected views, or orbit views), with BVH shadows and the exemplar's GGX. Output `relight`: `relight/<setup>_view<k>.png`, `relight/contact_sheet.png`, `relight/index.json`, published to `out/<item>/`.";

    fn inputs(_: &Self::Params) -> Option<Vec<Port>> {
        Some(vec![
            Port::new("mesh", ArtifactType::Mesh, "the loaded mesh"),
            Port::new(
                "fitted",
                ArtifactType::Dir,
                "materials.optimize's folder: fitted.json and graphs/",
            ),
            Port::new(
                "selection",
                ArtifactType::Json,
                "views.select's selection: its first views are used",
            )
            .optional(),
        ])
    }

    fn outputs(_: &Self::Params) -> Vec<Port> {
        vec![Port::new(
            "relight",
            ArtifactType::Dir,
            "relight/<setup>_view<k>.png, relight/contact_sheet.png, relight/index.json",
        )]
    }

    fn external_files(params: &Self::Params, _: &Item) -> Result<Vec<PathBuf>, StageError> {
        Ok(params.files().map(PathBuf::from).collect())
    }

    fn publish(_: &Self::Params) -> Vec<String> {
        vec!["relight".into()]
    }

    fn validate(params: &Self::Params, _: &Wiring<'_>) -> Result<(), String> {
        let check = |name: &str, ok: bool, value: String, expected: &str| {
            if ok {
                Ok(())
            } else {
                Err(format!("param `{name}` = {value} should be {expected}"))
            }
        };
        check(
            "size",
            (1..=8192).contains(&params.size),
            params.size.to_string(),
            "in [1, 8192]",
        )?;
        check(
            "resolution",
            (1..=8192).contains(&params.resolution),
            params.resolution.to_string(),
            "in [1, 8192]",
        )?;
        check(
            "samples",
            (1..=4096).contains(&params.samples),
            params.samples.to_string(),
            "in [1, 4096]",
        )?;
        check(
            "environments",
            !params.environments.is_empty(),
            "[]".into(),
            "at least one environment",
        )?;
        if let Some(bad) = params
            .files()
            .find(|f| !f.to_ascii_lowercase().ends_with(".hdr"))
        {
            return Err(format!(
                "param `environments`: `{bad}` is neither a built-in environment ({}) nor a `.hdr` file",
                BUILTIN_ENVIRONMENTS.join(", ")
            ));
        }
        for (name, v) in [
            ("exposure", params.exposure),
            ("light_distance", params.light_distance),
        ] {
            check(name, v.is_finite() && v > 0.0, v.to_string(), "positive")?;
        }
        check(
            "ambient",
            params.ambient.is_finite() && params.ambient >= 0.0,
            params.ambient.to_string(),
            "at least 0",
        )?;
        check(
            "background",
            (0.0..=1.0).contains(&params.background),
            params.background.to_string(),
            "in [0, 1]",
        )?;
        check(
            "view_count",
            params.view_count >= 1,
            params.view_count.to_string(),
            "at least 1",
        )?;
        check(
            "azimuths",
            params.azimuths.len() >= params.view_count,
            format!("{:?}", params.azimuths),
            "at least `view_count` angles (views without a selection)",
        )?;
        check(
            "elevation",
            params.elevation.abs() < 90.0,
            params.elevation.to_string(),
            "strictly between -90 and 90 degrees",
        )
    }

    fn run(params: &Self::Params, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let mesh =
            read_mesh_file(ctx.input("mesh")?).map_err(|e| StageError::input(e.to_string()))?;
        let fitted = FittedModel::read(ctx.input("fitted")?).map_err(stage_error)?;
        let bound = fitted.for_mesh(&mesh).map_err(stage_error)?;
        let mut environments = Vec::new();
        for spec in &params.environments {
            let path = if BUILTIN_ENVIRONMENTS.contains(&spec.as_str()) {
                None
            } else {
                Some(ctx.item()?.resolve(spec)?)
            };
            let env = setups::environment(spec, path.as_deref())
                .map_err(|e| StageError::input(e.to_string()))?
                .rotated(params.rotation);
            environments.push(Arc::new(env));
        }
        ctx.check_cancelled()?;
        let materials = bound
            .iter()
            .map(|p| PartMaterial::from_graph(&p.graph, p.uv_scale, params.size as usize))
            .collect();
        let bvh = Bvh::new(&mesh);
        let scene = Scene::new(&mesh, &bvh, materials)
            .map_err(|e| StageError::input(e.to_string()))?
            .with_floor(params.floor);
        let lights = PointLightOptions {
            elevation_deg: params.light_elevation,
            distance: params.light_distance,
            ambient: params.ambient,
            ..Default::default()
        };
        let lightings = setups::standard_setups(&mesh, &environments, &lights);
        let cameras = cameras(params, &mesh, ctx.input_opt("selection"))?;
        let options = RenderOptions {
            samples: params.samples,
            seed: derive_seed(&[
                &ctx.seed.to_le_bytes(),
                ctx.item_id().as_bytes(),
                b"preview.relight",
            ]),
            background: Vec3::splat(params.background),
            exposure: params.exposure,
            ..Default::default()
        };
        let dir = ctx.output("relight")?.join("relight");
        std::fs::create_dir_all(&dir)
            .map_err(|e| StageError::io(format!("cannot create `{}`: {e}", dir.display())))?;
        ctx.check_cancelled()?;
        let images = write_preview(&scene, &cameras, &lightings, &options, &dir)
            .map_err(|e| StageError::io(e.to_string()))?;
        ctx.note("images", images.len());
        ctx.note(
            "render_seconds",
            images.iter().map(|i| i.seconds).sum::<f64>(),
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::masks_align::tests::run_stage;
    use super::*;
    use crate::export::fitted::tests::write_fitted;
    use crate::geometry::meshfile::write_mesh_file;
    use crate::stage::ErrorClass;

    fn item(dir: &std::path::Path) -> Item {
        Item {
            id: "chair".into(),
            fields: serde_json::Map::new(),
            root: dir.to_path_buf(),
            allow_outside_root: false,
        }
    }

    #[test]
    fn renders_every_setup_from_every_view() {
        let dir = tempfile::tempdir().unwrap();
        let (mesh, _) = crate::geometry::load(
            &crate::geometry::mesh::test_data::sweethome3d_dir()
                .join("chairWithCushion/chairWithCushion.obj"),
            &crate::geometry::LoadOptions::default(),
        )
        .unwrap();
        let mesh_file = dir.path().join("mesh.bin");
        write_mesh_file(&mesh, &mesh_file).unwrap();
        let fitted = dir.path().join("fitted");
        write_fitted(
            &fitted,
            &[
                ("ChairWood", "walnut", 2.0),
                ("BlackPlastic", "white_abs", 1.0),
                ("Cloth", "linen", 2.0),
            ],
        );
        // One selected view (the front, as views.select writes it), two from azimuths.
        let front = setups::orbit_camera(&mesh, 0.0, 15.0, 512);
        let selection = dir.path().join("selection.json");
        std::fs::write(
            &selection,
            serde_json::json!({"views": [{"index": 0, "eye": front.eye.to_array(), "target": front.target.to_array(),
                "up": [0.0, 1.0, 0.0], "fov": 40.0, "width": 512, "height": 512}]})
            .to_string(),
        )
        .unwrap();
        // A tiny user HDR next to the dataset.
        let hdr = image::Rgb32FImage::from_fn(16, 8, |_, y| {
            image::Rgb(if y < 4 {
                [2.0, 2.0, 2.5]
            } else {
                [0.2, 0.2, 0.2]
            })
        });
        image::DynamicImage::ImageRgb32F(hdr)
            .save(dir.path().join("studio.hdr"))
            .unwrap();
        let params = PreviewRelightParams {
            size: 32,
            resolution: 24,
            samples: 2,
            environments: vec!["studio.hdr".into(), "night".into()],
            ..Default::default()
        };
        let wiring = Wiring {
            inputs: &Default::default(),
            has_service: false,
        };
        PreviewRelight::validate(&params, &wiring).unwrap();
        let it = item(dir.path());
        assert_eq!(
            PreviewRelight::external_files(&params, &it).unwrap(),
            vec![PathBuf::from("studio.hdr")]
        );
        let staging = dir.path().join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        let notes = run_stage::<PreviewRelight>(
            &params,
            &[
                ("mesh", &mesh_file),
                ("fitted", &fitted),
                ("selection", &selection),
            ],
            &staging,
            Some(&it),
            None,
        )
        .unwrap();
        assert_eq!(notes["images"], 12);
        let out = staging.join("relight/relight");
        for setup in ["env_studio", "env_night", "point_ne", "point_se"] {
            for v in 0..3 {
                let png = image::open(out.join(format!("{setup}_view{v}.png"))).unwrap();
                assert_eq!((png.width(), png.height()), (24, 24));
            }
        }
        assert!(out.join("contact_sheet.png").is_file());
        let index: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("index.json")).unwrap()).unwrap();
        let first = &index["images"][0];
        assert_eq!(first["environment"], "studio.hdr");
        for (a, b) in first["camera"]["eye"]
            .as_array()
            .unwrap()
            .iter()
            .zip(front.eye.to_array())
        {
            assert!((a.as_f64().unwrap() - f64::from(b)).abs() < 1e-5);
        }
        // The point lights sit east of the object (+X).
        let ne = &index["images"][6]["point_lights"][0]["position"];
        assert!(ne[0].as_f64().unwrap() > 0.0 && ne[2].as_f64().unwrap() < 0.0);
    }

    #[test]
    fn bad_params_and_inputs_are_named() {
        let wiring = Wiring {
            inputs: &Default::default(),
            has_service: false,
        };
        let bad = PreviewRelightParams {
            environments: vec!["sunset".into()],
            ..Default::default()
        };
        let err = PreviewRelight::validate(&bad, &wiring).unwrap_err();
        assert!(err.contains("`sunset`"), "{err}");
        let bad = PreviewRelightParams {
            view_count: 4,
            ..Default::default()
        };
        assert!(
            PreviewRelight::validate(&bad, &wiring)
                .unwrap_err()
                .contains("`azimuths`")
        );
        let dir = tempfile::tempdir().unwrap();
        let mesh = crate::geometry::mesh::test_meshes::cube(0.5);
        let mesh_file = dir.path().join("mesh.bin");
        write_mesh_file(&mesh, &mesh_file).unwrap();
        let fitted = dir.path().join("fitted");
        write_fitted(&fitted, &[("cube", "oak", 1.0)]);
        let staging = dir.path().join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        let params = PreviewRelightParams {
            environments: vec!["missing.hdr".into()],
            resolution: 8,
            size: 8,
            samples: 1,
            ..Default::default()
        };
        let err = run_stage::<PreviewRelight>(
            &params,
            &[("mesh", &mesh_file), ("fitted", &fitted)],
            &staging,
            Some(&item(dir.path())),
            None,
        )
        .unwrap_err();
        assert_eq!(err.class, ErrorClass::Input);
        assert!(err.message.contains("missing.hdr"), "{}", err.message);
    }
}
