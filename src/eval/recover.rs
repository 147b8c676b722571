//! The synthetic recovery check (`texpro-flow eval recover`): can the fit
//! find materials it is shown, with no AI service in the loop?
//!
//! For a mesh, every part gets a hidden library material (given, or picked by
//! keywords in the part's name, see [`pick_material`]) whose normalised
//! parameters are moved by up to [`RecoverOptions::perturb`] at random. The
//! hidden materials are rendered with the scene renderer of the fit, in the
//! views `views.select` would choose (at the working resolution), under the
//! adaptive room's lights with random colours and strengths
//! ([`RecoverOptions::light_jitter`] in log intensity per channel). The fit
//! then starts from the unperturbed library material (or from another
//! material of the same category) and from the room's default lights, at the
//! hidden UV scale (or one [`RecoverOptions::start_uv_factor`] off it), and
//! runs its stages (see [`fit`]).
//!
//! Two figures per part, both masked PSNR in display values:
//! - `fit_psnr`: fitted vs reference render, in the part's own view, with the
//!   fitted lights;
//! - `relit_psnr`: fitted vs hidden materials, both rendered in held-out views
//!   (candidates the selection did not choose, or candidates turned half an
//!   azimuth step, chosen so that every fitted part is seen where any of them
//!   shows it) under held-out lights (three free-standing area lights of
//!   other positions, sizes and colours, see [`held_out_lights`]), over every
//!   held-out pixel of the part.

use std::io::Write;
use std::time::{Duration, Instant};

use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::features::FeatureExtractor;
use crate::geometry::Camera;
use crate::geometry::render::{part_mask, part_pixel_counts};
use crate::geometry::views::{DEFAULT_PIXEL_THRESHOLD, ViewGrid, select_views};
use crate::geometry::{Bounds, Mesh};
use crate::material::graph::{Graph, Maps};
use crate::material::library::Library;
use crate::optim::fit::{FitOptions, FitPart, FitTimings, FitView, LossCurve, fit};
use crate::optim::loss::{PartMask, ViewTarget, masked_psnr};
use crate::render::prepare::{PreparedView, RenderOptions};
use crate::render::scene::{AreaLight, RoomOptions, Scene};
use crate::render::scene_renderer::{DisplayImage, SceneRenderer};
use crate::render::texture::Texture;
use crate::util::{Rng, derive_seed};

/// Settings of a recovery check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecoverOptions {
    /// `(part, material)` pairs; parts not listed get [`pick_material`]'s.
    pub assignments: Vec<(String, String)>,
    /// Each hidden normalised parameter is up to this far from the library's.
    pub perturb: f32,
    /// Start from another material of the hidden one's category.
    pub start_from_other: bool,
    /// Log-intensity jitter (per channel) of the reference lights.
    pub light_jitter: f32,
    /// Tiles per UV unit of every part in the references.
    pub uv_scale: f32,
    /// The fit starts from `uv_scale` times this (1: from the hidden scale;
    /// other values check the UV-scale search).
    pub start_uv_factor: f32,
    /// Side of the square views of the fit.
    pub resolution: u32,
    /// Held-out views to relight.
    pub held_out_views: usize,
    /// Fit in at most this many of the selected views (0: all of them);
    /// parts assigned to a later view are not fitted.
    pub max_views: usize,
    pub fit: FitOptions,
    pub render: RenderOptions,
    pub room: RoomOptions,
    pub seed: u64,
}

/// A perturbation of a tenth of each parameter's range keeps every library
/// material recognisably itself (a different stone, not a different kind of
/// stone) while moving every map visibly; 256^2 views are the fit's working
/// resolution.
impl Default for RecoverOptions {
    fn default() -> Self {
        RecoverOptions {
            assignments: Vec::new(),
            perturb: 0.1,
            start_from_other: false,
            light_jitter: 0.3,
            uv_scale: 2.0,
            start_uv_factor: 1.0,
            resolution: 256,
            held_out_views: 3,
            max_views: 0,
            fit: FitOptions::known_room(),
            render: RenderOptions::default(),
            room: RoomOptions::default(),
            seed: 0,
        }
    }
}

/// Why a recovery check failed.
#[derive(Debug, thiserror::Error)]
pub enum RecoverError {
    #[error("no material called `{0}` in the library")]
    UnknownMaterial(String),
    #[error("the mesh has no part called `{0}`")]
    UnknownPart(String),
    #[error("the library has no material for part `{0}`")]
    EmptyLibrary(String),
    #[error("no view of the mesh shows any part")]
    NothingVisible,
    #[error("`{name}` = {value}: expected {expected}")]
    BadOption {
        name: &'static str,
        value: f32,
        expected: &'static str,
    },
    #[error(transparent)]
    Geometry(#[from] crate::geometry::GeometryError),
    #[error(transparent)]
    Prepare(#[from] crate::render::prepare::PrepareError),
    #[error(transparent)]
    Fit(#[from] crate::optim::fit::FitError),
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
}

/// The figures of one part.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PartRecovery {
    pub part: String,
    /// The hidden material.
    pub material: String,
    /// The material the fit started from.
    pub start: String,
    /// Candidate index of its fitted view, if any.
    pub view: Option<usize>,
    /// Its pixels in that view.
    pub pixels: usize,
    /// Masked PSNR at the start and after the fit, in its view.
    pub start_psnr: f64,
    pub fit_psnr: f64,
    /// Masked PSNR in the held-out views under held-out light (NaN if it is
    /// not visible there).
    pub relit_psnr: f64,
    /// The hidden UV scale and the fitted one.
    pub true_uv_scale: f32,
    pub uv_scale: f32,
    /// Mean absolute normalised parameter error before and after.
    pub start_param_error: f64,
    pub param_error: f64,
}

/// Everything a recovery check measured.
#[derive(Debug, Clone, Serialize)]
pub struct RecoverReport {
    pub parts: Vec<PartRecovery>,
    /// Candidate indices of the fitted and the held-out views; a held-out
    /// index `n + i`, `n` being the number of candidates, is candidate `i`
    /// turned half an azimuth step.
    pub views: Vec<usize>,
    pub held_out: Vec<usize>,
    pub curve: LossCurve,
    pub best_iteration: usize,
    /// Wall time of the fit alone, and of everything.
    pub fit_time: Duration,
    pub total_time: Duration,
    /// Hidden and fitted light radiances.
    pub true_lights: Vec<[f32; 3]>,
    pub fitted_lights: Vec<[f32; 3]>,
    /// Where the fit's time went.
    #[serde(skip)]
    pub timings: FitTimings,
    /// The cameras of the fitted views and the hidden materials' maps (for
    /// peers that render the same scene).
    #[serde(skip)]
    pub cameras: Vec<Camera>,
    #[serde(skip)]
    pub true_maps: Vec<Maps>,
    /// Per fitted view, then per held-out view: reference and fitted renders.
    #[serde(skip)]
    pub images: Vec<(String, DisplayImage)>,
}

/// Keywords in part names and the category they suggest (lowercase, first match).
const KEYWORDS: &[(&str, &str)] = &[
    ("wood", "wood"),
    ("venge", "wood"),
    ("desk", "wood"),
    ("table", "wood"),
    ("feet", "wood"),
    ("shoe", "wood"),
    ("leg", "wood"),
    ("plast", "plastic"),
    ("rubber", "plastic"),
    ("metal", "metal"),
    ("brushed", "metal"),
    ("chrome", "metal"),
    ("button", "metal"),
    ("chandelier", "metal"),
    ("glass", "ceramic"),
    ("surround", "leather"),
    ("sit", "leather"),
    ("back", "leather"),
    ("cloth", "fabric"),
    ("cushion", "fabric"),
    ("seat", "fabric"),
    ("armrest", "fabric"),
    ("coverlet", "fabric"),
    ("pillow", "fabric"),
    ("mattress", "fabric"),
    ("lamp", "fabric"),
];

/// Categories drawn from for names no keyword matches.
const FALLBACK: &[&str] = &["wood", "fabric", "leather", "metal", "plastic"];

/// A material for part `name`: a category from `KEYWORDS` (or drawn from
/// `FALLBACK` by the name's hash), then a material of that category drawn
/// by the name's hash.
pub fn pick_material<'l>(library: &'l Library, name: &str, seed: u64) -> Option<&'l Graph> {
    let lower = name.to_lowercase();
    let h = derive_seed(&[&seed.to_le_bytes(), name.as_bytes()]);
    let category = KEYWORDS
        .iter()
        .find(|(k, _)| lower.contains(k))
        .map(|(_, c)| *c)
        .unwrap_or(FALLBACK[(h % FALLBACK.len() as u64) as usize]);
    let pool: Vec<&Graph> = library.in_category(category).map(|e| &e.graph).collect();
    let pool = if pool.is_empty() {
        library.materials().iter().map(|e| &e.graph).collect()
    } else {
        pool
    };
    (!pool.is_empty()).then(|| pool[((h >> 17) % pool.len() as u64) as usize])
}

/// Three free-standing lights the fit never sees, in the adaptive room of
/// `bounds`: a warm key light high at the front right, a cool fill low at the
/// back left, and a small neutral light off-centre above.
pub fn held_out_lights(bounds: &Bounds) -> Vec<AreaLight> {
    let s = bounds.extent().max_element().max(1e-3);
    let c = bounds.center();
    let top = bounds.max.y;
    let specs = [
        (
            "key",
            Vec3::new(0.9, top - c.y + 0.4 * s, 0.7),
            0.4,
            [1.0, 0.78, 0.55],
            2.0,
        ),
        (
            "fill",
            Vec3::new(-0.9, 0.1 * s, -0.6),
            0.6,
            [0.55, 0.7, 1.0],
            0.8,
        ),
        (
            "spot",
            Vec3::new(-0.3, top - c.y + 0.9 * s, 0.4),
            0.2,
            [1.0, 1.0, 1.0],
            1.0,
        ),
    ];
    specs
        .iter()
        .map(|&(name, offset, side, tint, irradiance)| {
            let position = c + Vec3::new(offset.x * s, offset.y, offset.z * s);
            let to_centre = c - position;
            let area = (side * s) * (side * s);
            // The irradiance it alone gives at the centre, facing it.
            let radiance = irradiance * to_centre.length_squared() / area;
            AreaLight::square(
                name,
                position,
                to_centre,
                side * s,
                tint.map(|t| t * radiance),
            )
        })
        .collect()
}

/// The views the fit uses and their part assignment: the selection of
/// `views.select` at the working resolution (its threshold scaled with the
/// image area).
struct Views {
    candidates: Vec<crate::geometry::views::CandidateView>,
    selected: Vec<usize>,
    /// Per part, the index into `selected`.
    assigned: Vec<Option<usize>>,
    /// Indices into [`Views::held_out_cameras`].
    held_out: Vec<usize>,
    /// The unselected candidates (at their own indices) and, at index
    /// `candidates.len() + i`, candidate `i` turned half an azimuth step.
    held_out_cameras: Vec<Option<Camera>>,
}

/// Candidate `c` turned by `degrees` about the vertical through its target.
fn turned(c: &Camera, degrees: f32) -> Camera {
    let offset = glam::Quat::from_rotation_y(degrees.to_radians()) * (c.eye - c.target);
    Camera::look_at(c.target + offset, c.target, c.fov_y_deg, c.width, c.height)
}

/// Held-out views from `pool` (per camera, per part pixel counts; `None`
/// for cameras the fit uses): first, greedily, the camera that brings the
/// most fitted parts to `threshold` pixels (or to the most any camera shows
/// of them, when that is less), so that every part the fit saw is judged
/// under held-out light where any camera allows; then, up to `wanted`, the
/// camera adding the most pixels of the parts shown least so far.
fn pick_held_out(
    pool: &[Option<Vec<u64>>],
    fitted: &[bool],
    threshold: u64,
    wanted: usize,
) -> Vec<usize> {
    let parts = fitted.len();
    let best_seen: Vec<u64> = (0..parts)
        .map(|p| pool.iter().flatten().map(|c| c[p]).max().unwrap_or(0))
        .collect();
    let need: Vec<u64> = (0..parts)
        .map(|p| {
            if fitted[p] {
                threshold.min(best_seen[p])
            } else {
                0
            }
        })
        .collect();
    let mut seen = vec![0u64; parts];
    let mut chosen: Vec<usize> = Vec::new();
    let free = |v: usize, chosen: &[usize]| pool[v].is_some() && !chosen.contains(&v);
    loop {
        let uncovered: Vec<usize> = (0..parts)
            .filter(|&p| need[p] > 0 && seen[p] < need[p])
            .collect();
        let covers = |c: &[u64]| {
            uncovered
                .iter()
                .filter(|&&p| seen[p] + c[p] >= need[p])
                .count()
        };
        let cap = threshold.saturating_mul(4);
        let pixels = |c: &[u64]| {
            (0..parts)
                .map(|p| c[p].min(cap.saturating_sub(seen[p])))
                .sum::<u64>()
        };
        let best = (0..pool.len())
            .filter(|&v| free(v, &chosen))
            .filter_map(|v| pool[v].as_ref().map(|c| (v, c)))
            .max_by_key(|(v, c)| (covers(c), pixels(c), std::cmp::Reverse(*v)));
        let Some((v, c)) = best else { break };
        if chosen.len() >= wanted && covers(c) == 0 {
            break;
        }
        for p in 0..parts {
            seen[p] += c[p];
        }
        chosen.push(v);
    }
    chosen
}

fn choose_views(
    mesh: &Mesh,
    renderer: &SceneRenderer<'_>,
    options: &RecoverOptions,
) -> Result<Views, RecoverError> {
    let grid = ViewGrid {
        resolution: options.resolution,
        ..ViewGrid::default()
    };
    let (centre, radius) = mesh.bounding_sphere();
    let candidates = grid.candidates(centre, radius)?;
    let parts = mesh.parts.len();
    let count = |camera: &Camera| {
        let ids = part_mask(mesh, &renderer.geometry.mesh_bvh, camera);
        part_pixel_counts(&ids, parts)
    };
    let mut counts = vec![vec![0u64; candidates.len()]; parts];
    for v in &candidates {
        for (p, c) in count(&v.camera).into_iter().enumerate() {
            counts[p][v.index] = c;
        }
    }
    let area = f64::from(options.resolution).powi(2)
        / f64::from(crate::geometry::views::DEFAULT_RESOLUTION).powi(2);
    let threshold = ((DEFAULT_PIXEL_THRESHOLD as f64 * area).round() as u64).max(1);
    let selection = select_views(&counts, grid.front_index(), threshold);
    let mut selected = selection.views;
    let mut assigned: Vec<Option<usize>> = selection
        .parts
        .iter()
        .map(|a| a.view.and_then(|v| selected.iter().position(|&s| s == v)))
        .collect();
    if options.max_views > 0 && selected.len() > options.max_views {
        selected.truncate(options.max_views);
        for a in &mut assigned {
            *a = a.filter(|&i| i < options.max_views);
        }
    }
    let mut held_out_cameras: Vec<Option<Camera>> = candidates
        .iter()
        .map(|v| (!selected.contains(&v.index)).then_some(v.camera))
        .collect();
    if options.held_out_views > 0 {
        // A part the selection shows in one view only may be visible in no
        // other candidate; cameras between the grid's are never fitted.
        let step = 360.0 / grid.azimuths.max(1) as f32;
        held_out_cameras.extend(
            candidates
                .iter()
                .map(|v| Some(turned(&v.camera, step / 2.0))),
        );
    }
    let pool: Vec<Option<Vec<u64>>> = held_out_cameras
        .iter()
        .enumerate()
        .map(|(i, c)| {
            c.as_ref().map(|c| {
                if i < candidates.len() {
                    (0..parts).map(|p| counts[p][i]).collect()
                } else {
                    count(c)
                }
            })
        })
        .collect();
    let fitted: Vec<bool> = assigned.iter().map(Option::is_some).collect();
    let held_out = if options.held_out_views == 0 {
        Vec::new()
    } else {
        pick_held_out(&pool, &fitted, threshold, options.held_out_views)
    };
    Ok(Views {
        candidates,
        selected,
        assigned,
        held_out,
        held_out_cameras,
    })
}

/// The normalised params of `graph` moved by up to `amount` each.
fn perturbed(graph: &Graph, amount: f32, rng: &mut Rng) -> Graph {
    let mut g = graph.clone();
    let p: Vec<f32> = graph
        .params()
        .iter()
        .map(|&v| (v + rng.range_f32(-amount, amount)).clamp(0.0, 1.0))
        .collect();
    g.set_params(&p).expect("same graph, same param count");
    g
}

fn param_error(a: &Graph, b: &Graph) -> f64 {
    let (pa, pb) = (a.params(), b.params());
    if pa.len() != pb.len() || pa.is_empty() {
        return f64::NAN;
    }
    pa.iter()
        .zip(&pb)
        .map(|(x, y)| f64::from((x - y).abs()))
        .sum::<f64>()
        / pa.len() as f64
}

/// Masks of every part seen in `view`.
fn part_masks(view: &PreparedView, parts: usize) -> Vec<Option<PartMask>> {
    (0..parts)
        .map(|p| {
            let inside = view
                .part_ids
                .iter()
                .map(|&id| id as usize == p + 1)
                .collect();
            PartMask::new(p, inside, view.width())
        })
        .collect()
}

/// Background of the references (and so of every comparison image).
const BACKGROUND: [f32; 3] = [0.2, 0.2, 0.2];

/// Runs the check on `mesh` (see the module docs).
pub fn recover(
    mesh: &Mesh,
    library: &Library,
    extractor: &dyn FeatureExtractor,
    options: &RecoverOptions,
    mut progress: impl FnMut(usize, f64),
) -> Result<RecoverReport, RecoverError> {
    let start_time = Instant::now();
    let positive = |name, value: f32| {
        (value.is_finite() && value > 0.0)
            .then_some(())
            .ok_or(RecoverError::BadOption {
                name,
                value,
                expected: "a finite number > 0",
            })
    };
    positive("uv_scale", options.uv_scale)?;
    positive("start_uv_factor", options.start_uv_factor)?;
    for (name, value) in [
        ("perturb", options.perturb),
        ("light_jitter", options.light_jitter),
    ] {
        if !(value.is_finite() && value >= 0.0) {
            return Err(RecoverError::BadOption {
                name,
                value,
                expected: "a finite number >= 0",
            });
        }
    }
    let parts = mesh.parts.len();
    for (part, _) in &options.assignments {
        if !mesh.parts.iter().any(|p| &p.name == part) {
            return Err(RecoverError::UnknownPart(part.clone()));
        }
    }
    let mut rng = Rng::new(derive_seed(&[b"recover", &options.seed.to_le_bytes()]));
    let mut library_graphs = Vec::with_capacity(parts);
    for part in &mesh.parts {
        let graph = match options.assignments.iter().find(|(p, _)| *p == part.name) {
            Some((_, m)) => {
                &library
                    .get(m)
                    .ok_or_else(|| RecoverError::UnknownMaterial(m.clone()))?
                    .graph
            }
            None => pick_material(library, &part.name, options.seed)
                .ok_or_else(|| RecoverError::EmptyLibrary(part.name.clone()))?,
        };
        library_graphs.push(graph.clone());
    }
    let truth: Vec<Graph> = library_graphs
        .iter()
        .map(|g| perturbed(g, options.perturb, &mut rng))
        .collect();
    let starts: Vec<Graph> = library_graphs
        .iter()
        .map(|g| {
            if !options.start_from_other {
                return g.clone();
            }
            let others: Vec<&Graph> = library
                .in_category(&g.meta.category)
                .map(|e| &e.graph)
                .filter(|o| o.meta.name != g.meta.name)
                .collect();
            if others.is_empty() {
                g.clone()
            } else {
                others[rng.below(others.len() as u64) as usize].clone()
            }
        })
        .collect();
    let bounds = mesh.bounds().ok_or(RecoverError::NothingVisible)?;
    let scene = Scene::adaptive(&bounds, &options.room);
    let renderer = SceneRenderer::new(mesh, &scene, &options.render)?;
    let views = choose_views(mesh, &renderer, options)?;
    if views.selected.is_empty() {
        return Err(RecoverError::NothingVisible);
    }
    let true_lights: Vec<[f32; 3]> = scene
        .radiances()
        .iter()
        .map(|r| {
            r.map(|v| {
                v * rng
                    .range_f32(-options.light_jitter, options.light_jitter)
                    .exp()
            })
        })
        .collect();
    let size = options.fit.map_size;
    let true_maps: Vec<Maps> = truth.iter().map(|g| g.evaluate(size)).collect();
    let true_tex: Vec<Texture> = true_maps.iter().map(Texture::from_maps).collect();
    let scales = vec![options.uv_scale; parts];
    let res = options.resolution as usize;
    let bg = DisplayImage::filled(res, res, BACKGROUND);
    let mut images = Vec::new();

    let mut fit_views = Vec::with_capacity(views.selected.len());
    let mut masks_of_view = Vec::new();
    for (i, &v) in views.selected.iter().enumerate() {
        let prepared = renderer.prepare(&views.candidates[v].camera);
        let reference =
            renderer.render_textures(&prepared, &true_tex, &scales, Some(&true_lights), &bg);
        let all = part_masks(&prepared, parts);
        let masks: Vec<PartMask> = (0..parts)
            .filter(|&p| views.assigned[p] == Some(i))
            .filter_map(|p| all[p].clone())
            .collect();
        images.push((format!("view_{v}_reference"), reference.clone()));
        let target = ViewTarget::new(reference, masks.clone(), extractor, options.fit.gram_size)?;
        masks_of_view.push(masks);
        fit_views.push(FitView {
            view: prepared,
            target,
        });
    }
    let start_scale = options.uv_scale * options.start_uv_factor;
    let start_scales = vec![start_scale; parts];
    let fit_parts: Vec<FitPart> = (0..parts)
        .map(|p| FitPart {
            graph: starts[p].clone(),
            uv_scale: start_scale,
            view: views.assigned[p],
        })
        .collect();
    let start_tex: Vec<Texture> = starts
        .iter()
        .map(|g| Texture::from_maps(&g.evaluate(size)))
        .collect();
    let fit_start = Instant::now();
    let result = fit(
        &fit_views,
        &fit_parts,
        &scene.radiances(),
        extractor,
        &options.fit,
        |it, t| {
            progress(it, t.total);
            true
        },
    )?;
    let fit_time = fit_start.elapsed();
    let fitted_scales = result.uv_scales.clone();
    let fitted_tex: Vec<Texture> = result
        .graphs
        .iter()
        .map(|g| Texture::from_maps(&g.evaluate(size)))
        .collect();

    let mut reports: Vec<PartRecovery> = (0..parts)
        .map(|p| PartRecovery {
            part: mesh.parts[p].name.clone(),
            material: truth[p].meta.name.clone(),
            start: starts[p].meta.name.clone(),
            view: views.assigned[p].map(|i| views.selected[i]),
            pixels: 0,
            start_psnr: f64::NAN,
            fit_psnr: f64::NAN,
            relit_psnr: f64::NAN,
            true_uv_scale: options.uv_scale,
            uv_scale: fitted_scales[p],
            start_param_error: param_error(&starts[p], &truth[p]),
            param_error: param_error(&result.graphs[p], &truth[p]),
        })
        .collect();
    for (i, fv) in fit_views.iter().enumerate() {
        let v = views.selected[i];
        let fitted = renderer.render_textures(
            &fv.view,
            &fitted_tex,
            &fitted_scales,
            Some(&result.radiance),
            &bg,
        );
        let initial = renderer.render_textures(
            &fv.view,
            &start_tex,
            &start_scales,
            Some(&scene.radiances()),
            &bg,
        );
        for mask in &masks_of_view[i] {
            let r = &mut reports[mask.part];
            r.pixels = mask.count;
            r.fit_psnr = masked_psnr(&fitted, &fv.target.reference, mask);
            r.start_psnr = masked_psnr(&initial, &fv.target.reference, mask);
        }
        images.push((format!("view_{v}_fitted"), fitted));
        images.push((format!("view_{v}_start"), initial));
    }
    // Relighting: squared errors summed over every held-out view per part.
    let mut relit_scene = scene.clone();
    relit_scene.lights = held_out_lights(&bounds);
    let relit_renderer = SceneRenderer::new(mesh, &relit_scene, &options.render)?;
    let mut se = vec![0.0f64; parts];
    let mut n = vec![0usize; parts];
    for &v in &views.held_out {
        let camera = views.held_out_cameras[v].expect("held-out views are in the pool");
        let prepared = relit_renderer.prepare(&camera);
        let truth_img = relit_renderer.render_textures(&prepared, &true_tex, &scales, None, &bg);
        let fitted_img =
            relit_renderer.render_textures(&prepared, &fitted_tex, &fitted_scales, None, &bg);
        for mask in part_masks(&prepared, parts).into_iter().flatten() {
            let psnr = masked_psnr(&fitted_img, &truth_img, &mask);
            let mse = 10f64.powf(-psnr / 10.0);
            se[mask.part] += mse * mask.count as f64;
            n[mask.part] += mask.count;
        }
        images.push((format!("held_out_{v}_truth"), truth_img));
        images.push((format!("held_out_{v}_fitted"), fitted_img));
    }
    for p in 0..parts {
        if n[p] > 0 {
            let mse = se[p] / n[p] as f64;
            reports[p].relit_psnr = if mse > 0.0 {
                -10.0 * mse.log10()
            } else {
                f64::INFINITY
            };
        }
    }
    let cameras = views
        .selected
        .iter()
        .map(|&v| views.candidates[v].camera)
        .collect();
    Ok(RecoverReport {
        parts: reports,
        views: views.selected,
        held_out: views.held_out,
        curve: result.curve,
        best_iteration: result.best_iteration,
        fit_time,
        total_time: start_time.elapsed(),
        true_lights,
        fitted_lights: result.radiance,
        timings: result.timings,
        cameras,
        true_maps,
        images,
    })
}

/// Prints the per-part table.
pub fn print_table(name: &str, report: &RecoverReport, out: &mut dyn Write) -> std::io::Result<()> {
    writeln!(
        out,
        "{name}: views {:?}, held out {:?}, fit {:.1} s (best iteration {}), total {:.1} s",
        report.views,
        report.held_out,
        report.fit_time.as_secs_f64(),
        report.best_iteration,
        report.total_time.as_secs_f64()
    )?;
    writeln!(
        out,
        "  {:<18} {:<24} {:>4} {:>6} {:>5} {:>10} {:>9} {:>11} {:>9}",
        "part",
        "material",
        "view",
        "pixels",
        "uv",
        "start_psnr",
        "fit_psnr",
        "relit_psnr",
        "param_err"
    )?;
    for p in &report.parts {
        writeln!(
            out,
            "  {:<18} {:<24} {:>4} {:>6} {:>5.2} {:>10.2} {:>9.2} {:>11.2} {:>9.3}",
            p.part,
            p.material,
            p.view.map_or("-".into(), |v| v.to_string()),
            p.pixels,
            p.uv_scale,
            p.start_psnr,
            p.fit_psnr,
            p.relit_psnr,
            p.param_error
        )?;
    }
    let rgb = |l: &[[f32; 3]]| {
        l.iter()
            .map(|c| format!("({:.2} {:.2} {:.2})", c[0], c[1], c[2]))
            .collect::<Vec<_>>()
            .join(" ")
    };
    writeln!(out, "  true lights:   {}", rgb(&report.true_lights))?;
    writeln!(out, "  fitted lights: {}", rgb(&report.fitted_lights))?;
    Ok(())
}

/// The CSV header of [`csv_rows`].
pub const CSV_HEADER: &str = "mesh,part,material,start,view,pixels,true_uv_scale,uv_scale,start_psnr,fit_psnr,relit_psnr,start_param_error,param_error,fit_seconds";

/// One CSV row per part.
pub fn csv_rows(mesh: &str, report: &RecoverReport) -> Vec<String> {
    report
        .parts
        .iter()
        .map(|p| {
            format!(
                "{mesh},{},{},{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.4},{:.4},{:.2}",
                p.part,
                p.material,
                p.start,
                p.view.map_or(String::new(), |v| v.to_string()),
                p.pixels,
                p.true_uv_scale,
                p.uv_scale,
                p.start_psnr,
                p.fit_psnr,
                p.relit_psnr,
                p.start_param_error,
                p.param_error,
                report.fit_time.as_secs_f64()
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Builtin;
    use crate::optim::prior::PriorOptions;
    use crate::render::shade::tests::three_part_cube;

    #[test]
    fn held_out_views_cover_every_fitted_part_the_pool_shows() {
        // Part 0 is everywhere, part 1 only in camera 3 (a few pixels), part
        // 2 in no camera, part 3 is not fitted; camera 1 is a fitted view.
        let pool = vec![
            Some(vec![500, 0, 0, 900]),
            None,
            Some(vec![400, 0, 0, 0]),
            Some(vec![100, 7, 0, 0]),
        ];
        let fitted = [true, true, true, false];
        // One view wanted, but only camera 3 shows part 1: it comes first.
        assert_eq!(pick_held_out(&pool, &fitted, 50, 1), vec![3]);
        // Then the most new pixels (camera 0 has more of part 0 than camera 2).
        assert_eq!(pick_held_out(&pool, &fitted, 50, 2), vec![3, 0]);
        // Never a fitted view, never one twice.
        assert_eq!(pick_held_out(&pool, &fitted, 50, 5), vec![3, 0, 2]);
        assert!(pick_held_out(&pool, &fitted, 50, 0).contains(&3));
    }

    /// [`three_part_cube`] with its third part merged into the second.
    fn two_part_cube() -> Mesh {
        let mut mesh = three_part_cube();
        mesh.parts.truncate(2);
        for t in &mut mesh.triangle_parts {
            *t = (*t).min(1);
        }
        mesh
    }

    /// The three-part cube with painted wood, white ABS and `third`, the
    /// hidden materials the start's, at 64^2 with 32^2 maps and no UV-scale
    /// search; `fit` gives the rest of the fit.
    fn cube_options(third: &str, fit: FitOptions) -> RecoverOptions {
        RecoverOptions {
            assignments: vec![
                ("a".into(), "painted_wood".into()),
                ("b".into(), "white_abs".into()),
                ("c".into(), third.into()),
            ],
            perturb: 0.0,
            resolution: 64,
            held_out_views: 1,
            fit: FitOptions {
                map_size: 32,
                uv_scale_factors: Vec::new(),
                ..fit
            },
            ..RecoverOptions::default()
        }
    }

    #[test]
    fn stage_zero_explains_a_colour_cast_by_the_lights() {
        // The hidden materials are the start's, so the start's error is the
        // lights' alone; one fit iteration only measures the loss, so what
        // the fit changed is stage 0's lights.
        let mesh = three_part_cube();
        let library = Library::embedded().unwrap();
        // The white balance is off: it would move the lights before stage 0.
        let options = |warmup, white_balance: bool| {
            cube_options(
                "walnut",
                FitOptions {
                    material_iters: 1,
                    joint_iters: 0,
                    light_warmup_iters: warmup,
                    white_balance,
                    ..FitOptions::default()
                },
            )
        };
        let run = |warmup, balance| {
            recover(
                &mesh,
                &library,
                &Builtin::new(),
                &options(warmup, balance),
                |_, _| {},
            )
            .unwrap()
        };
        let (held, warmed) = (run(0, false), run(30, false));
        let fitted: Vec<_> = warmed.parts.iter().filter(|p| p.view.is_some()).collect();
        assert!(!fitted.is_empty());
        for (h, w) in held
            .parts
            .iter()
            .zip(&warmed.parts)
            .filter(|(h, _)| h.view.is_some())
        {
            assert!((h.fit_psnr - h.start_psnr).abs() < 1e-3, "{h:?}");
            assert!(w.fit_psnr > w.start_psnr + 6.0, "{w:?}");
        }
    }

    #[test]
    fn the_priors_put_a_cast_on_every_part_into_the_lights() {
        // The hidden materials are the start's and the lights are jittered:
        // the images alone cannot say whether the cast is the lights' or the
        // materials', the priors put it where it is expected.
        let mesh = three_part_cube();
        let library = Library::embedded().unwrap();
        let options = |prior: PriorOptions, stage1_lights| {
            cube_options(
                "linen",
                FitOptions {
                    material_iters: 15,
                    joint_iters: 15,
                    prior,
                    stage1_lights,
                    // Thirty iterations in all: steps large enough to get there.
                    light_lr: 0.1,
                    // The priors alone decide the split here: no white
                    // balance first, and every parameter free.
                    white_balance: false,
                    held_step: 1.0,
                    ..FitOptions::default()
                },
            )
        };
        let light_error = |r: &RecoverReport| {
            let errors: Vec<f32> = r
                .true_lights
                .iter()
                .zip(&r.fitted_lights)
                .flat_map(|(t, f)| (0..3).map(move |c| (f[c] / t[c]).ln().abs()))
                .collect();
            errors.iter().sum::<f32>() / errors.len() as f32
        };
        let none = PriorOptions {
            weight: 0.0,
            ..PriorOptions::default()
        };
        let free = recover(
            &mesh,
            &library,
            &Builtin::new(),
            &options(none, false),
            |_, _| {},
        );
        let map = recover(
            &mesh,
            &library,
            &Builtin::new(),
            &options(PriorOptions::default(), true),
            |_, _| {},
        );
        let (free, map) = (free.unwrap(), map.unwrap());
        // Measured: the lights' mean log error halves, parameter errors
        // fall by a sixth to three quarters, relit PSNR rises by 4-14 dB.
        assert!(light_error(&map) < 0.6 * light_error(&free));
        assert!(map.parts.iter().any(|p| p.view.is_some()));
        for (f, m) in free
            .parts
            .iter()
            .zip(&map.parts)
            .filter(|(f, _)| f.view.is_some())
        {
            assert!(m.param_error < 0.9 * f.param_error, "{f:?} {m:?}");
            assert!(m.relit_psnr > f.relit_psnr + 2.0, "{f:?} {m:?}");
        }
    }

    #[test]
    fn the_uv_scale_search_finds_the_hidden_scale_from_half_of_it() {
        let mesh = two_part_cube();
        let library = Library::embedded().unwrap();
        let options = RecoverOptions {
            assignments: vec![
                ("a".into(), "red_bricks".into()),
                ("b".into(), "checker_floor".into()),
            ],
            start_uv_factor: 0.5,
            resolution: 64,
            held_out_views: 1,
            fit: FitOptions {
                map_size: 32,
                material_iters: 4,
                joint_iters: 0,
                uv_scale_trial_iters: 4,
                ..FitOptions::default()
            },
            ..RecoverOptions::default()
        };
        let report = recover(&mesh, &library, &Builtin::new(), &options, |_, _| {}).unwrap();
        for p in report.parts.iter().filter(|p| p.view.is_some()) {
            assert_eq!(p.uv_scale, p.true_uv_scale, "{p:?}");
            assert!(p.fit_psnr > p.start_psnr + 3.0, "{p:?}");
        }
        assert!(report.parts.iter().any(|p| p.view.is_some()));
        let bad = RecoverOptions {
            start_uv_factor: 0.0,
            ..options
        };
        assert!(matches!(
            recover(&mesh, &library, &Builtin::new(), &bad, |_, _| {}),
            Err(RecoverError::BadOption {
                name: "start_uv_factor",
                ..
            })
        ));
    }

    #[test]
    fn the_uv_scale_search_keeps_the_hidden_scale_against_denser_ones() {
        // From the library's materials at the hidden scale, with denser
        // scales to try: they filter the boards' joints and the worn paint
        // toward their mean, which must not outscore the true pattern whose
        // parameters are still a perturbation away. (A guard: the real
        // table's legs, where the full score was fooled, are thinner than
        // a cube's face; `optim::loss`'s tests check the score itself.)
        let mesh = two_part_cube();
        let library = Library::embedded().unwrap();
        let options = RecoverOptions {
            assignments: vec![
                ("a".into(), "painted_wood".into()),
                ("b".into(), "red_bricks".into()),
            ],
            resolution: 96,
            held_out_views: 1,
            fit: FitOptions {
                map_size: 64,
                material_iters: 2,
                joint_iters: 0,
                uv_scale_factors: vec![2.0, 4.0],
                ..FitOptions::default()
            },
            ..RecoverOptions::default()
        };
        let report = recover(&mesh, &library, &Builtin::new(), &options, |_, _| {}).unwrap();
        assert!(report.parts.iter().any(|p| p.view.is_some()));
        for p in report.parts.iter().filter(|p| p.view.is_some()) {
            assert_eq!(p.uv_scale, p.true_uv_scale, "{p:?}");
        }
    }
}
