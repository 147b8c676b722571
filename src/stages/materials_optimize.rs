//! The `materials.optimize` stage: fits every part's procedural material and
//! the room's light intensities to the references by differentiable
//! rendering (section 3.5); the work is [`crate::optim::fit`] over the scene
//! renderer of [`crate::render`].
//!
//! ```toml
//! [stage.optimize]
//! kind = "materials.optimize"
//! inputs = { mesh = "load.mesh", selection = "views.selection", references = "references.references", masks = "align.masks", matches = "match.matches" }
//! ```
//!
//! Inputs:
//! - `mesh`: `mesh.load`'s mesh;
//! - `selection` (json): `views.select`'s selection; its `views` give the
//!   cameras (`index`, `eye`, `target`, `up`, `fov`, `width`, `height`);
//! - `references` (images): the reference of each selected view, found as in
//!   `materials.match` (`view_{v}.png`, ...);
//! - `masks` (images): `masks.align`'s aligned masks M_ij and `index.json`,
//!   whose `view` of each part is the one view it is fitted in;
//! - `matches` (json): `materials.match`'s initial `material` and texture
//!   `scale` (exemplar pixels, turned into a UV scale by
//!   [`crate::optim::uv_scale`]) per part.
//!
//! Everything runs at the working `resolution` (references area-filtered,
//! masks area-filtered and thresholded at one half); final renders are made
//! at the views' own size.
//!
//! Output `fitted` (dir), read by `materials.export` and `preview.relight`:
//! - `fitted.json`:
//!   `{"parts": [{"name", "material", "category", "graph", "uv_scale",
//!   "fit_psnr", "view", "start_uv_scale"}], "lights": [{"name", "rgb", "centre", "edge_u",
//!   "edge_v"}], "loss_curve": {"total", "resized", "pixel", "stat", "gram"},
//!   "best_iteration", "resolution", "map_size", "services": {"references":
//!   {"backend", "synthetic", "note"}}}` (no timings: the output is the same
//!   on every run; `services` says which backend made the references, so an
//!   offline fit stays labelled down to the export). `graph` is the
//!   part's file under `graphs/`; `uv_scale` is tiles of the material per UV
//!   unit (the unit tile is sampled at image column `u k N` and row
//!   `(1 - v k) N`, v up: glTF UVs `(u k, 1 - v k)`); `fit_psnr` is the masked
//!   PSNR (dB, display values, at most 99) against the reference in the part's view at
//!   the working resolution, `null` for a part no view shows (which keeps its
//!   initial material); `view` is the part's candidate view index or `null`;
//!   `start_uv_scale` is the UV scale the fit started from (from the
//!   matches, before the UV-scale search), so that the unfitted start (the
//!   matched material at its defaults, at that scale) can be rebuilt;
//!   `rgb` is a light's fitted linear radiance; the light is the rectangle
//!   `centre + a edge_u + b edge_v`, `a, b` in `[-1/2, 1/2]`, emitting on the
//!   side of `edge_u x edge_v`, in the mesh's normalised frame.
//! - `graphs/<part>.toml`: the fitted graph ([`crate::material::graph::Graph::to_toml`]), `<part>`
//!   being the part's name with characters other than letters, digits, `-`
//!   and `_` replaced by `_` (and `-K` appended, K the part index, when two
//!   names collide);
//! - `renders/view_<v>.png`: every part with its fitted material under the
//!   fitted lights, in selected view `v`, at the view's size, and
//!   `renders/compare_<v>.png`: the reference beside it.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use glam::Vec3;
use image::RgbImage;
use serde::Deserialize;
use serde_json::json;

use super::masks_align::MasksIndex;
use super::materials_match::{read_mask, read_reference, shared_extractor};
use crate::features::FeatureSpec;
use crate::geometry::Camera;
use crate::geometry::meshfile::read_mesh_file;
use crate::imaging::{hconcat, resize_area_rgb, resize_mask};
use crate::material::library::Library;
use crate::optim::adam::AdamConfig;
use crate::optim::fit::{DEFAULT_UV_SCALE_FACTORS, FitOptions, FitPart, FitView, fit};
use crate::optim::loss::{DEFAULT_GRAM_SIZE, LossWeights, PartMask, ViewTarget, masked_psnr};
use crate::optim::prior::PriorOptions;
use crate::optim::schedule::Schedule;
use crate::optim::uv_scale::uv_scale_from_match;
use crate::render::prepare::RenderOptions;
use crate::render::scene::{RoomOptions, Scene};
use crate::render::scene_renderer::{DisplayImage, SceneRenderer};
use crate::render::texture::Texture;
use crate::services::ServiceConfig;
use crate::stage::{ArtifactType, Port, StageContext, StageError, StageKind, Wiring};

/// The `materials.optimize` stage kind.
pub struct MaterialsOptimize;

crate::stage_params! {
    /// Params of `materials.optimize`.
    pub struct MaterialsOptimizeParams {
        /// Longer side, in pixels, of the views the fit renders and compares.
        pub resolution: u32 = 256,
        /// Side of the material maps evaluated every iteration.
        pub map_size: usize = FitOptions::default().map_size,
        /// Stage 0 iterations before the paper's two: lights only, with the matched materials.
        pub light_warmup_iters: usize = FitOptions::default().light_warmup_iters,
        /// Stage 1 iterations: materials (section 3.5), and lights unless `stage1_lights` is false.
        pub material_iters: usize = FitOptions::default().material_iters,
        /// Stage 2 iterations: materials and light intensities jointly (section 3.5).
        pub joint_iters: usize = FitOptions::default().joint_iters,
        /// Adam step size of the normalised material parameters.
        pub material_lr: f32 = FitOptions::default().material_lr,
        /// Adam step size of the log RGB light intensities.
        pub light_lr: f32 = FitOptions::default().light_lr,
        /// Step-size decay: `{decay = "cosine" | "linear" | "constant", final_fraction}`.
        pub schedule: Schedule = Schedule::default(),
        /// Adam's `{beta1, beta2, epsilon}`.
        pub adam: AdamConfig = AdamConfig::default(),
        /// lambda_1..4 of eq. 2: `{resized, pixel, stat, gram}` (the paper gives no values).
        pub weights: LossWeights = LossWeights::default(),
        /// Blur of stage 1's coarse pixel term at its start, in view sides (fades to 0 over stage 1; 0: off).
        pub coarse_sigma: f32 = FitOptions::default().coarse_sigma,
        /// Weak priors toward the matched materials and the room's lights: `{weight, material_sigma, light_level_sigma, light_colour_sigma}` (weight 0: none).
        pub prior: PriorOptions = PriorOptions::default(),
        /// Whether the lights move in stage 1 too (false: held, as in the paper).
        pub stage1_lights: bool = FitOptions::default().stage1_lights,
        /// Moves of each placement param (a pattern's `offset` or `phase`) tried either way at the start of stage 2; 0: none.
        pub placement_steps: usize = FitOptions::default().placement_steps,
        /// Their size, in normalised units.
        pub placement_step: f32 = FitOptions::default().placement_step,
        /// Step of a parameter one view cannot show (gloss, metalness, relief, a metal's colour), as a fraction of the step; below 1, metal parts are also left as matched; 1: every parameter alike.
        pub held_step: f32 = FitOptions::default().held_step,
        /// Whether the references' white balance and exposure (one RGB gain, a median over parts) are taken into the lights before the fit.
        pub white_balance: bool = FitOptions::default().white_balance,
        /// Longer side of the masked crops whose CNN features L_gram compares.
        pub gram_size: usize = DEFAULT_GRAM_SIZE,
        /// Feature extractor of L_gram: `{kind = "builtin"}` or `{kind = "vgg16", weights = "PATH"}`.
        pub features: FeatureSpec = FeatureSpec::default(),
        /// Side of `library.exemplars`' images, which `materials.match` scales are in.
        pub exemplar_size: u32 = 512,
        /// Initial UV scale of every part; 0 takes it from the matches.
        pub uv_scale: f32 = 0.0,
        /// Multipliers of the initial UV scale tried before the fit, the best kept per part; `[]` keeps it.
        pub uv_scale_factors: Vec<f32> = DEFAULT_UV_SCALE_FACTORS.to_vec(),
        /// Of those, the best this many per part get a short trial fit against the initial scale; 0: scores at the start decide.
        pub uv_scale_trials: usize = FitOptions::default().uv_scale_trials,
        /// Stage-1 iterations of each trial fit.
        pub uv_scale_trial_iters: usize = FitOptions::default().uv_scale_trial_iters,
        /// Adam step size of the normalised material parameters in trial fits.
        pub uv_scale_trial_lr: f32 = FitOptions::default().uv_scale_trial_lr,
        /// A scale replaces the initial one only when its score is lower by this fraction.
        pub uv_scale_margin: f32 = FitOptions::default().uv_scale_margin,
        /// The adaptive room: `{wall_gap, wall_height, albedo, light_size, light_height, top_irradiance, wall_irradiance}`.
        pub room: RoomOptions = RoomOptions::default(),
        /// Ray-casting: `{light_samples, bounce_samples, room_grid, room_light_samples, seed}`.
        pub render: RenderOptions = RenderOptions::default(),
    }
}

impl MaterialsOptimizeParams {
    fn fit_options(&self) -> FitOptions {
        FitOptions {
            map_size: self.map_size,
            material_iters: self.material_iters,
            joint_iters: self.joint_iters,
            material_lr: self.material_lr,
            light_lr: self.light_lr,
            schedule: self.schedule,
            adam: self.adam,
            weights: self.weights,
            gram_size: self.gram_size,
            uv_scale_factors: self.uv_scale_factors.clone(),
            uv_scale_trials: self.uv_scale_trials,
            uv_scale_trial_iters: self.uv_scale_trial_iters,
            uv_scale_trial_lr: self.uv_scale_trial_lr,
            uv_scale_margin: self.uv_scale_margin,
            light_warmup_iters: self.light_warmup_iters,
            coarse_sigma: self.coarse_sigma,
            prior: self.prior,
            stage1_lights: self.stage1_lights,
            placement_steps: self.placement_steps,
            placement_step: self.placement_step,
            held_step: self.held_step,
            white_balance: self.white_balance,
        }
    }
}

/// One view of the selection, as far as this stage reads it.
#[derive(Debug, Deserialize)]
struct SelectedView {
    index: usize,
    eye: [f32; 3],
    target: [f32; 3],
    up: [f32; 3],
    fov: f32,
    width: u32,
    height: u32,
}

#[derive(Debug, Deserialize)]
struct SelectionDoc {
    views: Vec<SelectedView>,
}

#[derive(Debug, Deserialize)]
struct MatchedPart {
    name: String,
    material: String,
    #[serde(default)]
    scale: Option<f32>,
}

#[derive(Debug, Deserialize)]
struct MatchesDoc {
    parts: Vec<MatchedPart>,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<T, StageError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| StageError::input(format!("cannot read {what} `{}`: {e}", path.display())))?;
    serde_json::from_str(&text)
        .map_err(|e| StageError::input(format!("{what} `{}`: {e}", path.display())))
}

/// A file name for a part (see the module docs).
fn part_file_names(names: &[String]) -> Vec<String> {
    let clean: Vec<String> = names
        .iter()
        .map(|n| {
            let s: String = n
                .chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                        c
                    } else {
                        '_'
                    }
                })
                .collect();
            if s.is_empty() { "part".into() } else { s }
        })
        .collect();
    clean
        .iter()
        .enumerate()
        .map(|(k, s)| {
            if clean.iter().filter(|o| *o == s).count() > 1 {
                format!("{s}-{k}")
            } else {
                s.clone()
            }
        })
        .collect()
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), StageError> {
    std::fs::write(path, bytes)
        .map_err(|e| StageError::io(format!("cannot write `{}`: {e}", path.display())))
}

fn save(image: &RgbImage, path: &Path) -> Result<(), StageError> {
    image
        .save(path)
        .map_err(|e| StageError::io(format!("cannot write `{}`: {e}", path.display())))
}

/// The camera of a selected view, scaled so its longer side is `resolution`.
fn working_camera(v: &SelectedView, resolution: u32) -> (Camera, Camera) {
    let full = Camera {
        eye: Vec3::from_array(v.eye),
        target: Vec3::from_array(v.target),
        up: Vec3::from_array(v.up),
        fov_y_deg: v.fov,
        width: v.width.max(1),
        height: v.height.max(1),
    };
    let long = full.width.max(full.height) as f32;
    let f = resolution as f32 / long;
    let work = Camera {
        width: ((full.width as f32 * f).round() as u32).max(1),
        height: ((full.height as f32 * f).round() as u32).max(1),
        ..full
    };
    (full, work)
}

/// The PSNR written for identical images (JSON has no infinity).
const MAX_PSNR: f64 = 99.0;

/// Background of the final renders.
const BACKGROUND: [f32; 3] = [0.19, 0.19, 0.19];

impl StageKind for MaterialsOptimize {
    type Params = MaterialsOptimizeParams;

    const KIND: &'static str = "materials.optimize";
    // 3: weak priors, lights in stage 1, the placement search; 4: UV-scale
    // trials longer, at larger steps, scored on the pattern alone; 5:
    // specular lobes aimed at and widened to their light cells, placements
    // searched in the UV-scale trials; 6: `start_uv_scale` recorded; 7:
    // white balance into the lights, parameters a view cannot show held,
    // metal parts left as matched.
    const VERSION: u32 = 7;
    const DOC: &'static str = "Fits each part's procedural material, and then jointly the RGB intensities of the adaptive room's five area lights, to the references by differentiable rendering (section 3.5): floor and four grey walls around the object, a light on each wall and one above, two bounces; GGX shading of the graphs' maps; loss l1 L_resized + l2 L_pixel + l3 L_stat + l4 L_gram (eq. 2-6); weak Gaussian priors toward the matched materials and the room's lights (a MAP fit, so that a colour cast the images cannot place is split by what is expected); Adam, stage 1 materials and (at small steps) lights, stage 2 both, the patterns' offsets and phases chosen by trial at the start of stage 2; each part only in its own view. Output `fitted`: `fitted.json`, `graphs/<part>.toml`, `renders/`.";

    fn inputs(_: &Self::Params) -> Option<Vec<Port>> {
        Some(vec![
            Port::new("mesh", ArtifactType::Mesh, "the mesh of `mesh.load`"),
            Port::new(
                "selection",
                ArtifactType::Json,
                "`views.select`'s selection (cameras)",
            ),
            Port::new(
                "references",
                ArtifactType::Images,
                "the reference image of each selected view",
            ),
            Port::new(
                "masks",
                ArtifactType::Images,
                "`masks.align`'s aligned masks and index (each part's view)",
            ),
            Port::new(
                "matches",
                ArtifactType::Json,
                "`materials.match`'s initial material and texture scale per part",
            ),
        ])
    }

    /// It starts each part from its matched library graph.
    fn reads_library(_: &Self::Params, _: Option<&ServiceConfig>) -> bool {
        true
    }

    fn outputs(_: &Self::Params) -> Vec<Port> {
        vec![Port::new(
            "fitted",
            ArtifactType::Dir,
            "fitted.json, graphs/<part>.toml and renders/ (see the stage docs)",
        )]
    }

    fn validate(params: &Self::Params, _: &Wiring<'_>) -> Result<(), String> {
        if !(16..=4096).contains(&params.resolution) {
            return Err(format!(
                "param `resolution` = {} should be in [16, 4096]",
                params.resolution
            ));
        }
        if !(4..=4096).contains(&params.map_size) || !params.map_size.is_power_of_two() {
            return Err(format!(
                "param `map_size` = {} should be a power of two in [4, 4096]",
                params.map_size
            ));
        }
        let w = params.weights;
        if [w.resized, w.pixel, w.stat, w.gram]
            .iter()
            .any(|v| !v.is_finite() || *v < 0.0)
        {
            return Err("param `weights`: every lambda must be finite and >= 0".into());
        }
        if !(params.material_lr >= 0.0 && params.light_lr >= 0.0 && params.uv_scale_trial_lr >= 0.0)
        {
            return Err(
                "params `material_lr`, `light_lr` and `uv_scale_trial_lr` must be >= 0".into(),
            );
        }
        if !(params.uv_scale >= 0.0 && params.uv_scale.is_finite()) {
            return Err("param `uv_scale` must be >= 0 (0: from the matches)".into());
        }
        if !(0.0..1.0).contains(&params.uv_scale_margin) {
            return Err(format!(
                "param `uv_scale_margin` = {} should be in [0, 1)",
                params.uv_scale_margin
            ));
        }
        if params.render.light_samples == 0 || params.render.light_samples > 16 {
            return Err("param `render.light_samples` should be in [1, 16]".into());
        }
        Ok(())
    }

    fn run(params: &Self::Params, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let started = Instant::now();
        let item = ctx.item_id().to_string();
        let mesh_path = ctx.input("mesh")?;
        let mesh = read_mesh_file(mesh_path).map_err(|e| StageError::input(e.to_string()))?;
        let selection: SelectionDoc = read_json(ctx.input("selection")?, "selection")?;
        let masks_dir = ctx.input("masks")?.to_path_buf();
        let index = MasksIndex::read(&masks_dir)?;
        let matches: MatchesDoc = read_json(ctx.input("matches")?, "matches")?;
        let refs_dir = ctx.input("references")?.to_path_buf();
        let mut library = Library::embedded().map_err(|e| StageError::internal(e.to_string()))?;
        for dir in ctx.material_dirs {
            library = Library::with_user_dir_onto(library, dir)
                .map_err(|e| StageError::input(e.to_string()))?;
        }
        let extractor = shared_extractor(&params.features)?;

        // Per mesh part: its initial graph, match scale, view and mask file.
        let names: Vec<String> = mesh.parts.iter().map(|p| p.name.clone()).collect();
        let mut graphs = Vec::with_capacity(names.len());
        let mut match_scales = Vec::with_capacity(names.len());
        for name in &names {
            let m = matches
                .parts
                .iter()
                .find(|m| &m.name == name)
                .ok_or_else(|| {
                    StageError::input(format!("item `{item}`: the matches have no part `{name}`"))
                })?;
            let entry = library.get(&m.material).ok_or_else(|| {
                StageError::input(format!(
                    "item `{item}`: part `{name}` is matched to `{}`, which is not in the library",
                    m.material
                ))
            })?;
            graphs.push(entry.graph.clone());
            match_scales.push(m.scale);
        }
        let aligned: Vec<(Option<usize>, Option<String>)> = names
            .iter()
            .map(|n| {
                index
                    .parts
                    .iter()
                    .find(|p| &p.name == n)
                    .map_or((None, None), |p| (p.view, p.file.clone()))
            })
            .collect();

        let bounds = mesh
            .bounds()
            .ok_or_else(|| StageError::input(format!("item `{item}`: the mesh is empty")))?;
        let scene = Scene::adaptive(&bounds, &params.room);
        let renderer = SceneRenderer::new(&mesh, &scene, &params.render)
            .map_err(|e| StageError::input(format!("item `{item}`: {e}")))?;

        // The fitted views: those some part with a mask is assigned to.
        let mut view_ids: Vec<usize> = aligned
            .iter()
            .filter(|(v, f)| v.is_some() && f.is_some())
            .filter_map(|(v, _)| *v)
            .collect();
        view_ids.sort_unstable();
        view_ids.dedup();
        let mut fit_views = Vec::with_capacity(view_ids.len());
        let mut cameras = Vec::with_capacity(view_ids.len());
        let mut part_view: Vec<Option<usize>> = vec![None; names.len()];
        let mut part_masks: Vec<Option<PartMask>> = vec![None; names.len()];
        for (slot, &v) in view_ids.iter().enumerate() {
            ctx.check_cancelled()?;
            let sel = selection
                .views
                .iter()
                .find(|s| s.index == v)
                .ok_or_else(|| {
                    StageError::input(format!(
                        "item `{item}`: view {v} of the masks is not in the selection"
                    ))
                })?;
            let (full, work) = working_camera(sel, params.resolution);
            let prepared = renderer.prepare(&work);
            let (w, h) = (work.width, work.height);
            let reference = resize_area_rgb(&read_reference(&refs_dir, v)?, w, h)
                .map_err(|e| StageError::input(format!("reference of view {v}: {e}")))?;
            let mut masks = Vec::new();
            for (p, (pv, file)) in aligned.iter().enumerate() {
                let (Some(pv), Some(file)) = (pv, file) else {
                    continue;
                };
                if *pv != v {
                    continue;
                }
                let mask = resize_mask(&read_mask(&masks_dir, file)?, w, h)
                    .map_err(|e| StageError::input(format!("mask `{file}`: {e}")))?;
                let inside = mask.pixels().map(|px| px.0[0] >= 128).collect();
                if let Some(m) = PartMask::new(p, inside, w as usize) {
                    part_view[p] = Some(slot);
                    part_masks[p] = Some(m.clone());
                    masks.push(m);
                }
            }
            let target = ViewTarget::new(
                DisplayImage::from_rgb8(&reference),
                masks,
                extractor.as_ref(),
                params.gram_size,
            )
            .map_err(|e| StageError::input(format!("item `{item}`: view {v}: {e}")))?;
            fit_views.push(FitView {
                view: prepared,
                target,
            });
            cameras.push(full);
        }

        // UV scales: fixed, or from the match scale and the part's footprint.
        let uv_scales: Vec<f32> = (0..names.len())
            .map(|p| {
                if params.uv_scale > 0.0 {
                    return params.uv_scale;
                }
                let (Some(slot), Some(mask), Some(s)) =
                    (part_view[p], part_masks[p].as_ref(), match_scales[p])
                else {
                    return 1.0;
                };
                let view = &fit_views[slot].view;
                let footprints: Vec<f32> = view
                    .pixels
                    .iter()
                    .filter(|px| px.part as usize == p)
                    .map(|px| px.footprint)
                    .collect();
                let (x0, y0, x1, y1) = mask.bbox;
                let long = (x1 - x0).max(y1 - y0) as f32;
                uv_scale_from_match(s, params.exemplar_size as f32, long, &footprints)
                    .unwrap_or(1.0)
            })
            .collect();

        let fit_parts: Vec<FitPart> = (0..names.len())
            .map(|p| FitPart {
                graph: graphs[p].clone(),
                uv_scale: uv_scales[p],
                view: part_view[p],
            })
            .collect();
        let cancel = ctx.cancel;
        let result = fit(
            &fit_views,
            &fit_parts,
            &scene.radiances(),
            extractor.as_ref(),
            &params.fit_options(),
            |_, _| !cancel.load(std::sync::atomic::Ordering::Relaxed),
        )
        .map_err(|e| StageError::input(format!("item `{item}`: {e}")))?;
        ctx.check_cancelled()?;

        // Outputs.
        let out = ctx.output("fitted")?;
        let (graphs_dir, renders_dir) = (out.join("graphs"), out.join("renders"));
        for d in [&graphs_dir, &renders_dir] {
            std::fs::create_dir_all(d)
                .map_err(|e| StageError::io(format!("cannot create `{}`: {e}", d.display())))?;
        }
        let textures: Vec<Texture> = result
            .graphs
            .iter()
            .map(|g| Texture::from_maps(&g.evaluate(params.map_size)))
            .collect();
        let mut fit_psnr: Vec<Option<f64>> = vec![None; names.len()];
        for (slot, fv) in fit_views.iter().enumerate() {
            let bg = DisplayImage::filled(fv.view.width(), fv.view.height(), BACKGROUND);
            let render = renderer.render_textures(
                &fv.view,
                &textures,
                &result.uv_scales,
                Some(&result.radiance),
                &bg,
            );
            for mask in &fv.target.masks {
                fit_psnr[mask.part] = Some(masked_psnr(&render, &fv.target.reference, mask));
            }
            ctx.check_cancelled()?;
            let v = view_ids[slot];
            let full_view = renderer.prepare(&cameras[slot]);
            let bg = DisplayImage::filled(full_view.width(), full_view.height(), BACKGROUND);
            let full = renderer
                .render_textures(
                    &full_view,
                    &textures,
                    &result.uv_scales,
                    Some(&result.radiance),
                    &bg,
                )
                .to_rgb8();
            save(&full, &renders_dir.join(format!("view_{v}.png")))?;
            let reference = read_reference(&refs_dir, v)?;
            let reference = resize_area_rgb(&reference, full.width(), full.height())
                .map_err(|e| StageError::input(format!("reference of view {v}: {e}")))?;
            save(
                &hconcat(&reference, &full),
                &renders_dir.join(format!("compare_{v}.png")),
            )?;
        }
        let files = part_file_names(&names);
        let mut parts_json = Vec::with_capacity(names.len());
        for (p, name) in names.iter().enumerate() {
            let graph = &result.graphs[p];
            let file = format!("graphs/{}.toml", files[p]);
            write(&out.join(&file), graph.to_toml().as_bytes())?;
            parts_json.push(json!({
                "name": name,
                "material": graph.meta.name,
                "category": graph.meta.category,
                "graph": file,
                "uv_scale": result.uv_scales[p],
                "fit_psnr": fit_psnr[p].map(|v| v.min(MAX_PSNR)),
                "view": part_view[p].map(|slot| view_ids[slot]),
                "start_uv_scale": uv_scales[p],
            }));
        }
        let lights: Vec<serde_json::Value> = scene
            .lights
            .iter()
            .zip(&result.radiance)
            .map(|(l, rgb)| {
                json!({
                    "name": l.name,
                    "rgb": rgb,
                    "centre": l.centre.to_array(),
                    "edge_u": l.edge_u.to_array(),
                    "edge_v": l.edge_v.to_array(),
                })
            })
            .collect();
        let seconds = started.elapsed().as_secs_f64();
        let doc = json!({
            "parts": parts_json,
            "lights": lights,
            "services": { "references": references_source(&refs_dir) },
            "loss_curve": result.curve,
            "best_iteration": result.best_iteration,
            "resolution": params.resolution,
            "map_size": params.map_size,
        });
        let text =
            serde_json::to_vec_pretty(&doc).map_err(|e| StageError::internal(e.to_string()))?;
        write(&out.join("fitted.json"), &text)?;
        let curve_len = result.curve.total.len();
        ctx.note("iterations", curve_len);
        ctx.note("best_iteration", result.best_iteration);
        ctx.note("best_loss", result.best.total);
        ctx.note("features", extractor.id());
        ctx.note("seconds", seconds);
        let psnr: BTreeMap<String, f64> = names
            .iter()
            .zip(&fit_psnr)
            .filter_map(|(n, v)| v.map(|v| (n.clone(), v)))
            .collect();
        ctx.note("fit_psnr", serde_json::to_value(psnr).unwrap_or_default());
        Ok(())
    }
}

/// Which backend made the references the fit was made to, as their index
/// (`references.json`) says: `{"backend", "synthetic", "note"}`. Carried into
/// `fitted.json` and from there into the export's `provenance.json`, so a model
/// fitted to offline synthetic references is labelled as such wherever it goes.
fn references_source(refs_dir: &Path) -> serde_json::Value {
    let index = std::fs::read(refs_dir.join(crate::stages::references_generate::INDEX))
        .ok()
        .and_then(|bytes| serde_json::from_slice::<serde_json::Value>(&bytes).ok());
    let Some(index) = index else {
        return json!({ "backend": "unknown" });
    };
    let mut source = serde_json::Map::new();
    for key in ["backend", "synthetic", "note"] {
        if let Some(value) = index.get(key) {
            source.insert(key.into(), value.clone());
        }
    }
    serde_json::Value::Object(source)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::material::graph::Graph;

    #[test]
    fn part_file_names_are_clean_and_unique() {
        let names = ["seat", "back rest", "back/rest", "", "Légs"].map(String::from);
        assert_eq!(
            part_file_names(&names),
            ["seat", "back_rest-1", "back_rest-2", "part", "L_gs"]
        );
    }

    /// The fit leaves parameters at their bounds; the graphs it writes must
    /// read back (a bound like 0.2 once failed the f64 range check).
    #[test]
    fn graphs_with_every_param_at_a_bound_read_back() {
        let library = Library::embedded().unwrap();
        for entry in library.materials() {
            for t in [0.0f32, 1.0] {
                let mut graph = entry.graph.clone();
                let n = graph.params().len();
                graph.set_params(&vec![t; n]).unwrap();
                let text = graph.to_toml();
                let back = Graph::from_toml_str(&text, "fitted")
                    .unwrap_or_else(|e| panic!("`{}` at {t}: {e}", entry.graph.meta.name));
                assert_eq!(back.params(), graph.params(), "`{}`", entry.graph.meta.name);
            }
        }
    }
}
