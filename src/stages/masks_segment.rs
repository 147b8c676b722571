//! `masks.segment`: the matcher mask `M_I` of every part in every selected
//! view where it is visible (section 3.3, appendix "Smoothing Matcher Masks").
//!
//! Each call gives the matcher the in-context example of the view (the white
//! render and the part's rendered mask `M_R`) and the view's reference image
//! as the target. Calls are independent, so they run in parallel; the
//! service's `max_concurrency` bounds how many reach it at once. The
//! `synthetic` matcher needs no server: it warps `M_R` by the misalignment
//! recorded in the synthetic ground truth and corrupts it (speckle, holes,
//! blobs) for `masks.align` to clean. The built-in `graphcut` matcher needs
//! no model either: it registers `M_R` onto the reference and refines it by
//! a colour-model graph cut ([`crate::imaging::graphcut`]); its masks are
//! labelled model-free.

use rayon::prelude::*;
use serde_json::json;

use super::references_generate::{
    SelectedViews, ViewImage, read_reference, read_truth, service_config, service_error,
    write_json, write_png,
};
use crate::imaging::graphcut::{ViewCut, part_mask};
use crate::services::config::BackendConfig;
use crate::services::synthetic::{self, MaskNoise};
use crate::services::{MatchRequest, codec};
use crate::stage::{ArtifactType, ErrorClass, Port, StageContext, StageError, StageKind};
use crate::util::{Rng, derive_seed};

/// The `masks.segment` stage kind.
pub struct MasksSegment;

crate::stage_params! {
    /// Params of `masks.segment`.
    pub struct SegmentParams {
        /// Rendered pixels a part needs in a view to be segmented there.
        pub min_pixels: u64 = 1,
        /// Segment every visible part in every selected view (`true`), or
        /// each part only in its assigned view (`false`).
        pub all_views: bool = true,
    }
}

/// How the masks of the `graphcut` protocol are labelled in `masks.json`,
/// the cache entry and the report.
pub const GRAPHCUT_NOTE: &str =
    "model-free graph cut of the registered rendered mask on the reference (offline, not Matcher)";

/// The index file written next to the masks.
pub const INDEX: &str = "masks.json";

/// The file name of the mask of part `part` in view `view`.
pub fn mask_file(view: usize, part: usize) -> String {
    format!("view_{view}/part_{part:03}.png")
}

/// What answers one call: a matcher service or the synthetic stand-in.
type Segmenter = Box<dyn Fn(&Job, &MatchRequest) -> Result<image::GrayImage, StageError> + Sync>;

/// A finished call: the job's index and the part's pixels before and after.
struct Segmented {
    job: usize,
    rendered: u64,
    matched: u64,
}

/// One call to make.
struct Job {
    view: usize,
    part: usize,
    mask_id: u16,
    name: String,
    assigned: bool,
}

impl StageKind for MasksSegment {
    type Params = SegmentParams;

    const KIND: &'static str = "masks.segment";
    const VERSION: u32 = 2;
    const DOC: &'static str = "Segments every part in the reference images with a matcher service, using the view's white render and the part's rendered mask as the in-context example. The `synthetic` matcher warps the rendered mask by the synthetic ground truth and adds noise; the model-free `graphcut` matcher registers the rendered mask onto the reference and refines it by a colour-model graph cut.";
    const SERVICE: Option<&'static str> = Some("matcher");

    fn inputs(_params: &SegmentParams) -> Option<Vec<Port>> {
        Some(vec![
            Port::new("selection", ArtifactType::Json, "the `selection` of `views.select`"),
            Port::new("views", ArtifactType::Images, "the view images of `views.select`"),
            Port::new("references", ArtifactType::Images, "the references of `references.generate`"),
            Port::new("truth", ArtifactType::Json, "the ground truth of `references.generate` (needed by the `synthetic` matcher only)").optional(),
        ])
    }

    fn outputs(_params: &SegmentParams) -> Vec<Port> {
        vec![Port::new(
            "masks",
            ArtifactType::Images,
            "one mask PNG per part and view, and `masks.json`",
        )]
    }

    fn run(params: &SegmentParams, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let item = ctx.item()?;
        let config = service_config(ctx)?;
        let views = SelectedViews::read(ctx.input("selection")?, ctx.input("views")?)?;
        let references = ctx.input("references")?.to_path_buf();
        let out_dir = ctx.output("masks")?;

        let mut jobs = Vec::new();
        for view in &views.views {
            for part in &views.parts {
                let assigned = part.view == Some(view.index);
                if params.all_views || assigned {
                    jobs.push(Job {
                        view: view.index,
                        part: part.index,
                        mask_id: part.mask_id,
                        name: part.name.clone(),
                        assigned,
                    });
                }
            }
        }

        // Decode each view's images once; the jobs of a view share them.
        let mut view_images = Vec::new();
        for view in &views.views {
            view_images.push((
                view.index,
                views.image(view.index, ViewImage::White)?.to_rgb8(),
                read_reference(&references, view.index)?,
                views.image(view.index, ViewImage::Mask)?.to_luma16(),
            ));
        }

        let backend: Segmenter = match &config.backend {
            BackendConfig::Synthetic(synthetic_config) => {
                let truth = match ctx.input_opt("truth") {
                        Some(path) => read_truth(path)?,
                        None => None,
                    }
                    .ok_or_else(|| {
                        StageError::input(format!(
                            "item `{}`: the synthetic matcher needs the ground truth of synthetic references; wire `truth = \"references.truth\"` and use a `synthetic` diffusion service",
                            item.id
                        ))
                    })?;
                let noise = MaskNoise::from_config(synthetic_config);
                let seed = ctx.seed;
                let id = item.id.clone();
                tracing::info!(item = %item.id, "masks from the synthetic matcher (offline, not Matcher)");
                Box::new(move |job: &Job, request: &MatchRequest| {
                    let view =
                        truth
                            .views
                            .iter()
                            .find(|v| v.view == job.view)
                            .ok_or_else(|| {
                                StageError::input(format!(
                                    "the synthetic ground truth has no view {}",
                                    job.view
                                ))
                            })?;
                    let warped = view.misalignment.warp_mask(&request.reference_mask);
                    let mut rng = Rng::new(derive_seed(&[
                        &seed.to_le_bytes(),
                        id.as_bytes(),
                        b"segment",
                        &(job.view as u64).to_le_bytes(),
                        &(job.part as u64).to_le_bytes(),
                    ]));
                    Ok(synthetic::corrupt(&warped, &noise, &mut rng))
                })
            }
            BackendConfig::Graphcut(params) => {
                tracing::info!(item = %item.id, "masks from the built-in graph cut (model-free, not Matcher)");
                let prepared: Vec<(usize, ViewCut)> = view_images
                    .par_iter()
                    .map(|(view, _, reference, ids)| {
                        ViewCut::new(ids, reference, params)
                            .map(|cut| (*view, cut))
                            .map_err(|e| {
                                StageError::input(format!(
                                    "item `{}`: view {view}: the reference does not fit the render: {e}",
                                    item.id
                                ))
                            })
                    })
                    .collect::<Result<_, _>>()?;
                Box::new(move |job: &Job, _request: &MatchRequest| {
                    let (_, cut) =
                        prepared
                            .iter()
                            .find(|(v, _)| *v == job.view)
                            .ok_or_else(|| {
                                StageError::internal(format!("view {} was not loaded", job.view))
                            })?;
                    cut.segment(job.mask_id)
                        .map_err(|e| StageError::internal(format!("graph cut: {e}")))
                })
            }
            _ => {
                let matcher = crate::services::connect_matcher(&config).map_err(service_error)?;
                Box::new(move |_job: &Job, request: &MatchRequest| {
                    matcher.segment(request).map_err(service_error)
                })
            }
        };

        let cancel = ctx.cancel;
        let results: Vec<Result<Option<Segmented>, StageError>> = jobs
            .par_iter()
            .enumerate()
            .map(|(i, job)| {
                if cancel.load(std::sync::atomic::Ordering::Relaxed) {
                    return Err(StageError::new(ErrorClass::Cancelled, "interrupted"));
                }
                let (_, white, target, ids) = view_images
                    .iter()
                    .find(|(v, ..)| *v == job.view)
                    .ok_or_else(|| {
                        StageError::internal(format!("view {} was not loaded", job.view))
                    })?;
                let reference_mask = part_mask(ids, job.mask_id);
                let rendered = reference_mask.pixels().filter(|p| p.0[0] > 127).count() as u64;
                if rendered < params.min_pixels {
                    return Ok(None);
                }
                let request = MatchRequest {
                    reference_image: white.clone(),
                    reference_mask,
                    target_image: target.clone(),
                };
                let mask = backend(job, &request).map_err(|mut e| {
                    e.message = format!("part `{}` in view {}: {}", job.name, job.view, e.message);
                    e
                })?;
                let matched = mask.pixels().filter(|p| p.0[0] > 127).count() as u64;
                let path = out_dir.join(mask_file(job.view, job.part));
                if let Some(parent) = path.parent() {
                    std::fs::create_dir_all(parent).map_err(|e| {
                        StageError::io(format!("cannot create `{}`: {e}", parent.display()))
                    })?;
                }
                write_png(&path, &codec::gray_png(&mask))?;
                Ok(Some(Segmented {
                    job: i,
                    rendered,
                    matched,
                }))
            })
            .collect();
        let mut index = Vec::new();
        for result in results {
            if let Some(Segmented {
                job,
                rendered,
                matched,
            }) = result?
            {
                let job = &jobs[job];
                index.push(json!({
                    "view": job.view,
                    "part": job.part,
                    "name": job.name,
                    "assigned": job.assigned,
                    "file": mask_file(job.view, job.part),
                    "rendered_pixels": rendered,
                    "matched_pixels": matched,
                }));
            }
        }
        let synthetic = config.is_offline();
        let model_free = matches!(config.backend, BackendConfig::Graphcut(_));
        let calls = index.len() as u64;
        let mut written = json!({
            "backend": config.protocol(),
            "synthetic": synthetic,
            "masks": index,
        });
        if model_free {
            written["model_free"] = json!(true);
            written["note"] = json!(GRAPHCUT_NOTE);
        }
        write_json(&out_dir.join(INDEX), &written)?;
        ctx.note("backend", config.protocol());
        if synthetic {
            ctx.note("synthetic", true);
        } else if model_free {
            ctx.note("model_free", GRAPHCUT_NOTE);
        } else {
            ctx.usage.calls += calls;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::services::loopback::{Fault, decode_b64_png, fake_matcher};
    use crate::services::synthetic::{
        ColourJitter, GroundTruth, Misalignment, RoomLighting, ViewTruth,
    };
    use crate::stages::references_generate::{fixture, reference_file};
    use image::{Rgb, RgbImage};
    use serde_json::Value;
    use std::collections::BTreeMap;
    use std::path::{Path, PathBuf};
    use std::sync::atomic::AtomicBool;

    /// References whose left half is bright (the fake matcher's answer).
    fn references(dir: &Path) -> PathBuf {
        let refs = dir.join("references");
        std::fs::create_dir_all(&refs).unwrap();
        for view in [8, 11] {
            RgbImage::from_fn(64, 64, |x, _| {
                if x < 32 {
                    Rgb([240, 200, 160])
                } else {
                    Rgb([20, 20, 20])
                }
            })
            .save(refs.join(reference_file(view)))
            .unwrap();
        }
        refs
    }

    fn truth(dir: &Path, misalignment: Misalignment) -> PathBuf {
        let view = |v| ViewTruth {
            view: v,
            lighting: RoomLighting {
                ambient: [0.1; 3],
                lights: vec![],
            },
            misalignment: misalignment.clone(),
            colour: ColourJitter { gains: [1.0; 3] },
        };
        let truth = GroundTruth {
            backend: "synthetic".into(),
            parts: vec![],
            views: vec![view(8), view(11)],
        };
        let path = dir.join("truth.json");
        std::fs::write(&path, serde_json::to_string(&truth).unwrap()).unwrap();
        path
    }

    fn run(
        table: Value,
        params: &SegmentParams,
        with_truth: Option<Misalignment>,
    ) -> (tempfile::TempDir, Result<(), StageError>) {
        let dir = tempfile::tempdir().unwrap();
        let (selection, views) = fixture::views(dir.path());
        let mut inputs = BTreeMap::from([
            ("selection".to_string(), selection),
            ("views".to_string(), views),
            ("references".to_string(), references(dir.path())),
        ]);
        if let Some(m) = with_truth {
            inputs.insert("truth".into(), truth(dir.path(), m));
        }
        let owned = fixture::Owned {
            item: fixture::item(),
            handle: fixture::handle("matcher", table),
            cancel: AtomicBool::new(false),
            staging: dir.path().join("staging"),
        };
        let mut ctx = owned.context(inputs, &[("masks", ArtifactType::Images)]);
        let result = MasksSegment::run(params, &mut ctx);
        (dir, result)
    }

    fn mask(dir: &Path, view: usize, part: usize) -> image::GrayImage {
        image::open(dir.join("staging/masks").join(mask_file(view, part)))
            .unwrap()
            .to_luma8()
    }

    fn index(dir: &Path) -> Value {
        serde_json::from_str(
            &std::fs::read_to_string(dir.join("staging/masks").join(INDEX)).unwrap(),
        )
        .unwrap()
    }

    #[test]
    fn calls_the_matcher_per_part_and_view_with_the_in_context_example() {
        let server = fake_matcher();
        let (dir, result) = run(
            json!({"protocol": "http", "url": server.url()}),
            &SegmentParams::default(),
            None,
        );
        result.unwrap();
        let sent = server.requests_to("/match");
        assert_eq!(sent.len(), 4, "2 parts x 2 views");
        for request in &sent {
            let body = request.json();
            let example = decode_b64_png(body["reference_mask"].as_str().unwrap()).to_luma8();
            let white = decode_b64_png(body["reference_image"].as_str().unwrap()).to_rgb8();
            assert_eq!(white.get_pixel(10, 0).0, [205; 3]);
            // The example mask is one half of the disk: one part only.
            let left = example
                .enumerate_pixels()
                .filter(|(x, _, p)| p.0[0] == 255 && *x < 32)
                .count();
            let right = example
                .enumerate_pixels()
                .filter(|(x, _, p)| p.0[0] == 255 && *x >= 32)
                .count();
            assert!((left == 0) != (right == 0), "{left} {right}");
        }
        // The fake matcher answers the bright half of the reference.
        let m = mask(dir.path(), 11, 1);
        assert_eq!(m.get_pixel(5, 5).0, [255]);
        assert_eq!(m.get_pixel(60, 5).0, [0]);
        let index = index(dir.path());
        assert_eq!(index["backend"], "http");
        assert_eq!(index["synthetic"], false);
        let masks = index["masks"].as_array().unwrap();
        assert_eq!(masks.len(), 4);
        let assigned: Vec<(u64, u64)> = masks
            .iter()
            .filter(|m| m["assigned"] == true)
            .map(|m| (m["view"].as_u64().unwrap(), m["part"].as_u64().unwrap()))
            .collect();
        assert_eq!(assigned, [(8, 0), (11, 1)]);
    }

    #[test]
    fn only_assigned_views_when_asked_and_failures_name_the_part() {
        let server = fake_matcher();
        let params = SegmentParams {
            all_views: false,
            ..Default::default()
        };
        let (_dir, result) = run(
            json!({"protocol": "http", "url": server.url()}),
            &params,
            None,
        );
        result.unwrap();
        assert_eq!(server.requests_to("/match").len(), 2);

        let server = fake_matcher();
        server.inject([
            Fault::Cue("wrong-size".into()),
            Fault::Cue("wrong-size".into()),
        ]);
        let (_dir, result) = run(
            json!({"protocol": "http", "url": server.url()}),
            &params,
            None,
        );
        let err = result.unwrap_err();
        assert_eq!(err.class, ErrorClass::Service);
        assert!(
            err.message.contains("` in view ")
                && err.message.contains("`mask` is 65x64, expected 64x64"),
            "{}",
            err.message
        );
    }

    #[test]
    fn the_synthetic_matcher_warps_the_rendered_mask_by_the_ground_truth() {
        let quiet = json!({"protocol": "synthetic", "speckle": 0.0, "holes": 0, "blobs": 0});
        let (dir, result) = run(
            quiet.clone(),
            &SegmentParams::default(),
            Some(Misalignment::identity()),
        );
        result.unwrap();
        // No warp, no noise: the answer is M_R itself (the left half-disk for part 0).
        let clean = mask(dir.path(), 8, 0);
        for (x, y, p) in clean.enumerate_pixels() {
            let inside = (x as f64 - 32.0).powi(2) + (y as f64 - 32.0).powi(2) < 400.0 && x < 32;
            assert_eq!(p.0[0] == 255, inside, "({x}, {y})");
        }
        assert_eq!(index(dir.path())["synthetic"], true);

        let shift = Misalignment {
            shift: [4.0 / 64.0, 0.0],
            ..Misalignment::identity()
        };
        let (dir, result) = run(quiet, &SegmentParams::default(), Some(shift));
        result.unwrap();
        let m = mask(dir.path(), 8, 0);
        // Content moves left by 4 pixels.
        assert_eq!(m.get_pixel(27, 32).0, [255]);
        assert_eq!(m.get_pixel(29, 32).0, [0]);

        let (dir, result) = run(
            json!({"protocol": "synthetic"}),
            &SegmentParams::default(),
            Some(Misalignment::identity()),
        );
        result.unwrap();
        let noisy = mask(dir.path(), 8, 0);
        let differs = noisy
            .pixels()
            .zip(m.pixels())
            .filter(|(a, b)| a != b)
            .count();
        assert!(differs > 0);
    }

    #[test]
    fn the_synthetic_matcher_without_ground_truth_is_a_clear_error() {
        let (_dir, result) = run(
            json!({"protocol": "synthetic"}),
            &SegmentParams::default(),
            None,
        );
        let err = result.unwrap_err();
        assert_eq!(err.class, ErrorClass::Input);
        assert!(
            err.message.contains("wire `truth = \"references.truth\"`"),
            "{}",
            err.message
        );
    }
}

/// `views.select`'s library output on a real model, then the two stages with
/// the synthetic backends: a reference per view, a noisy mask per part.
#[cfg(test)]
mod synthetic_end_to_end {
    use super::*;
    use crate::geometry::view_set::{ViewSelectOptions, select_and_render, selection_json};
    use crate::geometry::{Bvh, load};
    use crate::stages::references_generate::{ReferencesGenerate, ReferencesParams, fixture};
    use std::collections::BTreeMap;
    use std::path::Path;
    use std::sync::atomic::AtomicBool;

    fn iou(a: &image::GrayImage, b: &image::GrayImage) -> f64 {
        let (mut inter, mut union) = (0u64, 0u64);
        for (p, q) in a.pixels().zip(b.pixels()) {
            let (x, y) = (p.0[0] > 127, q.0[0] > 127);
            inter += u64::from(x && y);
            union += u64::from(x || y);
        }
        inter as f64 / union.max(1) as f64
    }

    /// A Sweet Home 3D model's selected views rendered into `dir` at 128 px:
    /// the mesh, the view set, and the `selection`, `views` and `mesh` inputs.
    fn rendered(
        dir: &Path,
        model: &str,
    ) -> (
        crate::geometry::Mesh,
        crate::geometry::view_set::ViewSet,
        std::path::PathBuf,
        std::path::PathBuf,
        std::path::PathBuf,
    ) {
        let model = crate::geometry::mesh::test_data::sweethome3d_dir()
            .join(format!("{model}/{model}.obj"));
        let (mesh, _) = load(&model, &Default::default()).unwrap();
        let mesh_path = dir.join("mesh.bin");
        crate::geometry::meshfile::write_mesh_file(&mesh, &mesh_path).unwrap();
        let mut options = ViewSelectOptions::default();
        options.grid.resolution = 128;
        options.threshold = 50;
        options.white.samples = 4;
        let set = select_and_render(&mesh, &Bvh::new(&mesh), &options).unwrap();
        let selection = dir.join("selection.json");
        std::fs::write(
            &selection,
            selection_json(&mesh, &set, &options).to_string(),
        )
        .unwrap();
        let views = dir.join("views");
        std::fs::create_dir_all(&views).unwrap();
        for r in &set.rendered {
            let v = r.view.index;
            for (kind, png) in [
                ("mask", &r.mask_png),
                ("normal", &r.normal_png),
                ("white", &r.white_png),
                ("depth", &r.depth_png),
            ] {
                let dir = views.join(format!("view_{v}"));
                std::fs::create_dir_all(&dir).unwrap();
                std::fs::write(dir.join(format!("{kind}.png")), png).unwrap();
            }
        }
        (mesh, set, selection, views, mesh_path)
    }

    /// `references.generate` with the synthetic backend into `staging`.
    fn references(staging: &Path, selection: &Path, views: &Path, mesh_path: &Path) {
        let owned = fixture::Owned {
            item: fixture::item(),
            handle: fixture::handle("diffusion", serde_json::json!({"protocol": "synthetic"})),
            cancel: AtomicBool::new(false),
            staging: staging.to_path_buf(),
        };
        let inputs = BTreeMap::from([
            ("selection".to_string(), selection.to_path_buf()),
            ("views".to_string(), views.to_path_buf()),
            ("mesh".to_string(), mesh_path.to_path_buf()),
        ]);
        let mut ctx = owned.context(
            inputs,
            &[
                ("references", ArtifactType::Images),
                ("truth", ArtifactType::Json),
            ],
        );
        ReferencesGenerate::run(&ReferencesParams::default(), &mut ctx).unwrap();
        assert_eq!(ctx.notes.get("synthetic"), Some(&serde_json::json!(true)));
    }

    /// `masks.segment` with the matcher `table` into `staging`; returns the
    /// stage's notes.
    fn segment(
        staging: &Path,
        table: serde_json::Value,
        selection: &Path,
        views: &Path,
        references: &Path,
    ) -> BTreeMap<String, serde_json::Value> {
        let owned = fixture::Owned {
            item: fixture::item(),
            handle: fixture::handle("matcher", table),
            cancel: AtomicBool::new(false),
            staging: staging.to_path_buf(),
        };
        let inputs = BTreeMap::from([
            ("selection".to_string(), selection.to_path_buf()),
            ("views".to_string(), views.to_path_buf()),
            ("references".to_string(), references.join("references")),
            ("truth".to_string(), references.join("truth")),
        ]);
        let mut ctx = owned.context(inputs, &[("masks", ArtifactType::Images)]);
        MasksSegment::run(&SegmentParams::default(), &mut ctx).unwrap();
        ctx.notes.clone().into_iter().collect()
    }

    #[test]
    fn every_part_gets_a_reference_and_a_noisy_mask() {
        let dir = tempfile::tempdir().unwrap();
        let (mesh, set, selection, views, mesh_path) = rendered(dir.path(), "chairWithCushion");
        let first = dir.path().join("first");
        references(&first, &selection, &views, &mesh_path);
        let again = dir.path().join("again");
        references(&again, &selection, &views, &mesh_path);
        let truth_text = std::fs::read_to_string(first.join("truth")).unwrap();
        assert_eq!(
            truth_text,
            std::fs::read_to_string(again.join("truth")).unwrap(),
            "reproducible"
        );
        let truth: synthetic::GroundTruth = serde_json::from_str(&truth_text).unwrap();
        assert_eq!(truth.parts.len(), mesh.parts.len());
        assert_eq!(truth.views.len(), set.rendered.len());
        for r in &set.rendered {
            let file = crate::stages::references_generate::reference_file(r.view.index);
            let a = std::fs::read(first.join("references").join(&file)).unwrap();
            assert_eq!(
                a,
                std::fs::read(again.join("references").join(&file)).unwrap()
            );
            assert_eq!(
                image::load_from_memory(&a).unwrap().to_rgb8().dimensions(),
                (128, 128)
            );
        }

        let staging = dir.path().join("segment");
        let notes = segment(
            &staging,
            serde_json::json!({"protocol": "synthetic"}),
            &selection,
            &views,
            &first,
        );
        assert_eq!(notes.get("synthetic"), Some(&serde_json::json!(true)));
        let index: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(staging.join("masks").join(INDEX)).unwrap(),
        )
        .unwrap();
        let masks = index["masks"].as_array().unwrap();
        for (p, part) in mesh.parts.iter().enumerate() {
            let assigned = masks
                .iter()
                .find(|m| m["part"] == p && m["assigned"] == true)
                .unwrap_or_else(|| panic!("part `{}` has no mask in its view", part.name));
            let view = assigned["view"].as_u64().unwrap() as usize;
            let noisy = image::open(staging.join("masks").join(mask_file(view, p)))
                .unwrap()
                .to_luma8();
            let (rendered, clean) = true_mask(&views, &truth, view, p);
            let score = iou(&noisy, &clean);
            // Parts of a few pixels drown in any noise; judge the others.
            if rendered.pixels().filter(|p| p.0[0] > 0).count() >= 200 {
                assert!(
                    score > 0.6 && score < 1.0,
                    "part `{}`: iou {score}",
                    part.name
                );
            }
        }
    }

    /// The rendered mask of `part` in `view` and the true one: the rendered
    /// mask warped by the view's recorded misalignment.
    fn true_mask(
        views: &Path,
        truth: &synthetic::GroundTruth,
        view: usize,
        part: usize,
    ) -> (image::GrayImage, image::GrayImage) {
        let ids = image::open(views.join(format!("view_{view}/mask.png")))
            .unwrap()
            .to_luma16();
        let rendered = part_mask(&ids, part as u16 + 1);
        let warp = &truth
            .views
            .iter()
            .find(|v| v.view == view)
            .unwrap()
            .misalignment;
        let clean = warp.warp_mask(&rendered);
        (rendered, clean)
    }

    #[test]
    fn the_graph_cut_beats_the_registered_rendered_mask() {
        let dir = tempfile::tempdir().unwrap();
        let (_, _, selection, views, mesh_path) = rendered(dir.path(), "chairWithCushion");
        let refs = dir.path().join("references");
        references(&refs, &selection, &views, &mesh_path);
        let truth: synthetic::GroundTruth =
            serde_json::from_str(&std::fs::read_to_string(refs.join("truth")).unwrap()).unwrap();
        // Mean IoU with the true masks over every (part, view) segmented.
        let mean_iou = |table: serde_json::Value, name: &str| {
            let staging = dir.path().join(name);
            let notes = segment(&staging, table, &selection, &views, &refs);
            assert_eq!(notes.get("backend"), Some(&serde_json::json!("graphcut")));
            assert_eq!(
                notes.get("model_free"),
                Some(&serde_json::json!(GRAPHCUT_NOTE))
            );
            assert_eq!(notes.get("synthetic"), None);
            let index: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(staging.join("masks").join(INDEX)).unwrap(),
            )
            .unwrap();
            assert_eq!(index["model_free"], true);
            assert_eq!(index["synthetic"], false);
            let masks = index["masks"].as_array().unwrap();
            let mut scores = Vec::new();
            for m in masks {
                let (view, part) = (m["view"].as_u64().unwrap(), m["part"].as_u64().unwrap());
                let (_, clean) = true_mask(&views, &truth, view as usize, part as usize);
                let answer = image::open(staging.join("masks").join(m["file"].as_str().unwrap()))
                    .unwrap()
                    .to_luma8();
                if clean.pixels().any(|p| p.0[0] > 0) {
                    scores.push(iou(&answer, &clean));
                }
            }
            assert!(scores.len() > 4, "{} masks", scores.len());
            scores.iter().sum::<f64>() / scores.len() as f64
        };
        let registered = mean_iou(
            serde_json::json!({"protocol": "graphcut", "iterations": 0}),
            "registered",
        );
        let cut = mean_iou(serde_json::json!({"protocol": "graphcut"}), "cut");
        assert!(
            cut > registered + 0.01,
            "graph cut {cut:.4} against the registered mask {registered:.4}"
        );
    }
}
