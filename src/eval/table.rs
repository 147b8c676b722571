//! `texpro-flow eval run WF`: how well a finished run recovered the hidden
//! materials of its synthetic references, per item and part.
//!
//! Everything is read from the run's own records, the way `report` and `show`
//! read them: each item's refs (the entries of its latest run) and the
//! outputs of those entries in the store. Stages are found by kind, not by
//! name, so a renamed stage still counts. The columns:
//! - `category_top1` / `category_top3`: the part's hidden category (the
//!   `truth` output of `references.generate`, written only by the `synthetic`
//!   backend) is the agent's first answer / among its first three
//!   (`agent.classify`'s `answers`);
//! - `material_top1`: `materials.match` picked the hidden material itself;
//! - `fit_psnr`: masked PSNR of the fit in its view, as `materials.optimize`
//!   recorded it in `fitted.json`;
//! - `relit_psnr`: the hidden and the fitted materials rendered by
//!   [`crate::render::relight`] under lighting and from views the fit never
//!   saw ([`relit_psnrs`]), compared over the part's pixels;
//! - `start_relit_psnr`: the same for the unfitted start (the matched
//!   library material at its defaults and at the matched UV scale, which
//!   `fitted.json` records), the baseline the fit must improve on, rendered
//!   in the same pass; `relit_gain` is `relit_psnr - start_relit_psnr`.
//!
//! A column that cannot be computed (no ground truth because the references
//! came from a real diffusion service, no optimize stage, a stage that has not
//! run or failed) is `None`, printed `-`, and the reason is kept in
//! [`EvalTable::notes`]; no number is ever made up.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use glam::Vec3;
use serde_json::Value;

use crate::cache::Store;
use crate::exec::{RunOptions, Session};
use crate::export::fitted::FittedModel;
use crate::geometry::camera::Camera;
use crate::geometry::{Bvh, Mesh};
use crate::material::library::Library;
use crate::render::relight::setups::{self, PointLightOptions};
use crate::render::relight::{self, PartMaterial, RenderOptions, Scene};
use crate::services::synthetic::{GroundTruth, PartTruth};
use crate::workflow::Workflow;

/// The CSV header: the scores first, then what they were computed from.
pub const CSV_HEADER: &str = "item,part,category_top1,category_top3,material_top1,fit_psnr,relit_psnr,start_relit_psnr,relit_gain,true_category,agent_categories,true_material,matched_material";

/// Azimuths (degrees, 0 = front) of the held-out views: between the 45-degree
/// steps of `views.select`'s candidate grid, so no evaluated view is one the
/// fit used.
pub const HELD_OUT_AZIMUTHS: [f32; 3] = [-30.0, 30.0, 160.0];

/// Elevation (degrees) of the held-out views, between the grid's 15 and 45.
pub const HELD_OUT_ELEVATION: f32 = 30.0;

/// How the relit comparison is rendered.
#[derive(Debug, Clone, PartialEq)]
pub struct RelitOptions {
    /// Width and height of each image.
    pub resolution: u32,
    /// Rays per pixel; both renders share their seed, so their noise agrees.
    pub samples: u32,
    /// Side of the maps each graph is evaluated at.
    pub map_size: usize,
    /// Built-in environment of the held-out lighting (see [`setups`]).
    pub environment: String,
}

impl Default for RelitOptions {
    fn default() -> Self {
        Self {
            resolution: 160,
            samples: 4,
            map_size: 256,
            environment: "sky".into(),
        }
    }
}

/// Why an evaluation could not run at all.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{0}")]
    Session(#[from] crate::exec::SessionError),
    #[error("the embedded material library: {0}")]
    Library(String),
    #[error("cannot write `{}`: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// One part of one item.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PartRow {
    pub item: String,
    pub part: String,
    pub category_top1: Option<bool>,
    pub category_top3: Option<bool>,
    pub material_top1: Option<bool>,
    pub fit_psnr: Option<f64>,
    pub relit_psnr: Option<f64>,
    /// Relit PSNR of the unfitted start (see the module docs).
    pub start_relit_psnr: Option<f64>,
    pub true_category: Option<String>,
    /// The agent's ranked categories, most likely first.
    pub agent_categories: Vec<String>,
    pub true_material: Option<String>,
    pub matched_material: Option<String>,
}

/// The table of a run, with the reasons for every missing column.
#[derive(Debug, Clone, Default)]
pub struct EvalTable {
    pub workflow: String,
    pub rows: Vec<PartRow>,
    /// `(item, why)`: what could not be evaluated, once per item and cause.
    pub notes: Vec<(String, String)>,
}

/// Means over the rows that have a value; `None` where no row has one.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Means {
    pub category_top1: Option<f64>,
    pub category_top3: Option<f64>,
    pub material_top1: Option<f64>,
    pub fit_psnr: Option<f64>,
    pub relit_psnr: Option<f64>,
    pub start_relit_psnr: Option<f64>,
    /// Mean of [`PartRow::relit_gain`] over the parts that have one.
    pub relit_gain: Option<f64>,
}

impl PartRow {
    /// What the fit gained over its start under held-out light (dB); `None`
    /// unless both are finite.
    pub fn relit_gain(&self) -> Option<f64> {
        match (self.relit_psnr, self.start_relit_psnr) {
            (Some(a), Some(b)) if a.is_finite() && b.is_finite() => Some(a - b),
            _ => None,
        }
    }
}

fn mean(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let known: Vec<f64> = values.flatten().filter(|v| v.is_finite()).collect();
    (!known.is_empty()).then(|| known.iter().sum::<f64>() / known.len() as f64)
}

impl EvalTable {
    /// Rates (fractions in `[0, 1]`) and mean PSNRs.
    pub fn means(&self) -> Means {
        let rate = |f: fn(&PartRow) -> Option<bool>| {
            mean(
                self.rows
                    .iter()
                    .map(|r| f(r).map(|b| f64::from(u8::from(b)))),
            )
        };
        Means {
            category_top1: rate(|r| r.category_top1),
            category_top3: rate(|r| r.category_top3),
            material_top1: rate(|r| r.material_top1),
            fit_psnr: mean(self.rows.iter().map(|r| r.fit_psnr)),
            relit_psnr: mean(self.rows.iter().map(|r| r.relit_psnr)),
            start_relit_psnr: mean(self.rows.iter().map(|r| r.start_relit_psnr)),
            relit_gain: mean(self.rows.iter().map(PartRow::relit_gain)),
        }
    }

    fn note(&mut self, item: &str, why: impl Into<String>) {
        let why = why.into();
        if !self.notes.iter().any(|(i, w)| i == item && *w == why) {
            self.notes.push((item.to_string(), why));
        }
    }
}

/// The first stage of `kind` in the workflow, by name.
fn stage_of_kind<'w>(workflow: &'w Workflow, kind: &str) -> Option<&'w str> {
    workflow
        .stages
        .iter()
        .find(|s| s.kind.kind() == kind)
        .map(|s| s.name.as_str())
}

/// Reads an item's cached outputs through its refs.
struct Outputs<'a> {
    store: &'a Store,
    refs: BTreeMap<String, crate::cache::ActionKey>,
}

impl Outputs<'_> {
    /// The path of `output` of `stage`, if the stage has a cached entry.
    fn path(&self, stage: Option<&str>, output: &str) -> Result<PathBuf, String> {
        let stage = stage.ok_or_else(|| "the workflow has no such stage".to_string())?;
        let entry = self
            .refs
            .get(stage)
            .and_then(|key| self.store.read_entry(key))
            .ok_or_else(|| format!("stage `{stage}` has not run (or failed)"))?;
        let artifact = entry
            .outputs
            .get(output)
            .ok_or_else(|| format!("stage `{stage}` has no output `{output}`"))?;
        self.store
            .materialize(artifact)
            .map_err(|e| format!("stage `{stage}` output `{output}`: {e}"))
    }

    fn json(&self, stage: Option<&str>, output: &str) -> Result<Value, String> {
        let path = self.path(stage, output)?;
        let bytes =
            std::fs::read(&path).map_err(|e| format!("cannot read `{}`: {e}", path.display()))?;
        serde_json::from_slice(&bytes).map_err(|e| format!("`{}`: {e}", path.display()))
    }
}

/// `parts[].name -> parts[]` of an answers or matches document.
fn parts_by_name(doc: &Value) -> BTreeMap<String, Value> {
    doc["parts"]
        .as_array()
        .map(|parts| {
            parts
                .iter()
                .filter_map(|p| Some((p["name"].as_str()?.to_string(), p.clone())))
                .collect()
        })
        .unwrap_or_default()
}

/// Whether the workflow's agent stage uses the `mock` agent in `oracle` mode.
fn agent_is_oracle(workflow: &Workflow) -> bool {
    use crate::services::config::{MockAgentConfig, MockMode};
    workflow
        .stages
        .iter()
        .filter(|s| s.kind.kind() == "agent.classify")
        .filter_map(|s| workflow.services.get(s.service.as_deref()?))
        .any(|spec| {
            matches!(
                spec.parsed.backend,
                crate::services::BackendConfig::Mock(MockAgentConfig {
                    mode: MockMode::Oracle,
                    ..
                })
            )
        })
}

/// The library the references were drawn from: embedded plus the workflow's folders.
fn library(workflow: &Workflow) -> Result<Library, EvalError> {
    let mut library = Library::embedded().map_err(|e| EvalError::Library(e.to_string()))?;
    for dir in &workflow.material_dirs {
        library = Library::with_user_dir_onto(library, dir)
            .map_err(|e| EvalError::Library(e.to_string()))?;
    }
    Ok(library)
}

/// Evaluates the latest run of `workflow` (see the module docs).
pub fn evaluate(workflow: &Workflow, relit: &RelitOptions) -> Result<EvalTable, EvalError> {
    let session = Session::open(workflow, &RunOptions::default())?;
    let library = library(workflow)?;
    let references = stage_of_kind(workflow, "references.generate");
    let agent = stage_of_kind(workflow, "agent.classify");
    let matcher = stage_of_kind(workflow, "materials.match");
    let optimize = stage_of_kind(workflow, "materials.optimize");
    let load = stage_of_kind(workflow, "mesh.load");
    let mut table = EvalTable {
        workflow: workflow.name.clone(),
        ..Default::default()
    };
    if agent_is_oracle(workflow) {
        table.note(
            "*",
            "the agent is the `mock` oracle, which reads the ground truth: category_top1/3 check the wiring, not an agent",
        );
    }
    if optimize.is_none() {
        table.note(
            "*",
            "the workflow has no `materials.optimize` stage: no fit_psnr or relit_psnr",
        );
    }
    for item in &session.items {
        let outputs = Outputs {
            store: &session.store,
            refs: session.store.read_refs(&workflow.name, &item.id),
        };
        let truth: Option<GroundTruth> = match outputs.json(references, "truth") {
            Ok(Value::Null) => {
                table.note(
                    &item.id,
                    "its references came from a real diffusion service: no ground truth for category_top1/3, material_top1, relit_psnr",
                );
                None
            }
            Ok(value) => match serde_json::from_value(value) {
                Ok(truth) => Some(truth),
                Err(e) => {
                    table.note(&item.id, format!("unreadable ground truth: {e}"));
                    None
                }
            },
            Err(why) => {
                table.note(&item.id, format!("no ground truth: {why}"));
                None
            }
        };
        let answers = outputs
            .json(agent, "answers")
            .map(|d| parts_by_name(&d))
            .map_err(|why| table.note(&item.id, format!("no agent answers: {why}")))
            .ok();
        let matches = outputs
            .json(matcher, "matches")
            .map(|d| parts_by_name(&d))
            .map_err(|why| table.note(&item.id, format!("no matches: {why}")))
            .ok();
        let fitted = match optimize {
            Some(_) => outputs
                .path(optimize, "fitted")
                .and_then(|dir| FittedModel::read(&dir).map_err(|e| e.to_string()))
                .map_err(|why| table.note(&item.id, format!("no fit: {why}")))
                .ok(),
            None => None,
        };
        // The part list: the truth's, else the answers', else the fit's.
        let names: Vec<String> = match (&truth, &answers, &fitted) {
            (Some(t), _, _) => t.parts.iter().map(|p| p.part.clone()).collect(),
            (None, Some(a), _) => a.keys().cloned().collect(),
            (None, None, Some(f)) => f.parts.iter().map(|p| p.name.clone()).collect(),
            _ => {
                table.note(
                    &item.id,
                    "nothing to evaluate: no stage output of this item",
                );
                continue;
            }
        };
        let relit = match (&truth, &fitted) {
            (Some(truth), Some(fitted)) => {
                let mut notes = Vec::new();
                let scored = outputs
                    .path(load, "mesh")
                    .and_then(|p| {
                        crate::geometry::meshfile::read_mesh_file(&p).map_err(|e| e.to_string())
                    })
                    .and_then(|mesh| {
                        item_relit_psnr(&mesh, truth, fitted, &library, relit, &mut |n| {
                            notes.push(n)
                        })
                    });
                for why in notes {
                    table.note(&item.id, why);
                }
                scored
                    .map_err(|why| table.note(&item.id, format!("no relit_psnr: {why}")))
                    .ok()
            }
            _ => None,
        };
        for name in names {
            let hidden: Option<&PartTruth> = truth
                .as_ref()
                .and_then(|t| t.parts.iter().find(|p| p.part == name));
            let ranked: Vec<String> = answers
                .as_ref()
                .and_then(|a| a.get(&name))
                .and_then(|p| p["categories"].as_array())
                .map(|c| {
                    c.iter()
                        .filter_map(|v| v.as_str().map(str::to_string))
                        .collect()
                })
                .unwrap_or_default();
            let matched = matches
                .as_ref()
                .and_then(|m| m.get(&name))
                .and_then(|p| p["material"].as_str())
                .map(str::to_string);
            let fit = fitted
                .as_ref()
                .and_then(|f| f.parts.iter().find(|p| p.name == name));
            let answered = answers.as_ref().is_some_and(|a| a.contains_key(&name));
            table.rows.push(PartRow {
                item: item.id.clone(),
                part: name.clone(),
                category_top1: hidden
                    .filter(|_| answered)
                    .map(|h| ranked.first() == Some(&h.category)),
                category_top3: hidden
                    .filter(|_| answered)
                    .map(|h| ranked.iter().take(3).any(|c| *c == h.category)),
                material_top1: hidden.zip(matched.as_ref()).map(|(h, m)| *m == h.material),
                fit_psnr: fit.and_then(|f| f.fit_psnr).map(f64::from),
                relit_psnr: relit
                    .as_ref()
                    .and_then(|r| r.get(&name))
                    .and_then(|p| p.fitted),
                start_relit_psnr: relit
                    .as_ref()
                    .and_then(|r| r.get(&name))
                    .and_then(|p| p.start),
                true_category: hidden.map(|h| h.category.clone()),
                agent_categories: ranked,
                true_material: hidden.map(|h| h.material.clone()),
                matched_material: matched,
            });
        }
    }
    Ok(table)
}

/// The hidden material of a part as the relighting renderer uses it.
fn hidden_material(
    truth: &PartTruth,
    library: &Library,
    map_size: usize,
) -> Result<PartMaterial, String> {
    let entry = library.get(&truth.material).ok_or_else(|| {
        format!(
            "hidden material `{}` of part `{}` is not in the library",
            truth.material, truth.part
        )
    })?;
    let mut graph = entry.graph.clone();
    let values: Vec<f32> = truth.params["values"]
        .as_array()
        .map(|v| {
            v.iter()
                .filter_map(|x| x.as_f64())
                .map(|x| x as f32)
                .collect()
        })
        .unwrap_or_default();
    graph
        .set_params(&values)
        .map_err(|e| format!("hidden material `{}`: {e}", truth.material))?;
    let uv_scale = truth.params["uv_scale"].as_f64().unwrap_or(1.0) as f32;
    Ok(PartMaterial::from_graph(&graph, uv_scale, map_size))
}

/// A part's relit PSNRs: fitted and unfitted start (`None` for a part no
/// held-out view sees, or a start the fit did not record).
#[derive(Debug, Clone, Copy, Default)]
struct RelitPart {
    fitted: Option<f64>,
    start: Option<f64>,
}

/// One item's relit PSNRs per part name. The start of every part is its fitted
/// part's library material at the library's defaults and its recorded
/// `start_uv_scale`; when any part lacks one (a fit by an older stage
/// version), no start is scored for the item and a note says so.
fn item_relit_psnr(
    mesh: &Mesh,
    truth: &GroundTruth,
    fitted: &FittedModel,
    library: &Library,
    options: &RelitOptions,
    note: &mut dyn FnMut(String),
) -> Result<BTreeMap<String, RelitPart>, String> {
    let hidden = mesh
        .parts
        .iter()
        .map(|p| {
            let t = truth
                .parts
                .iter()
                .find(|t| t.part == p.name)
                .ok_or_else(|| format!("mesh part `{}` has no hidden material", p.name))?;
            hidden_material(t, library, options.map_size)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let fitted_parts = fitted.for_mesh(mesh).map_err(|e| e.to_string())?;
    let mut sets = vec![
        fitted_parts
            .iter()
            .map(|p| PartMaterial::from_graph(&p.graph, p.uv_scale, options.map_size))
            .collect(),
    ];
    match start_materials(&fitted_parts, library, options.map_size) {
        Ok(start) => sets.push(start),
        Err(why) => note(format!("no start_relit_psnr: {why}")),
    }
    let psnr = relit_psnrs(mesh, hidden, sets, options)?;
    Ok(mesh
        .parts
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let part = RelitPart {
                fitted: psnr[0][k],
                start: psnr.get(1).and_then(|s| s[k]),
            };
            (p.name.clone(), part)
        })
        .collect())
}

/// The unfitted start of every part: its library material at the defaults,
/// at the UV scale the fit started from.
fn start_materials(
    parts: &[&crate::export::fitted::FittedPart],
    library: &Library,
    map_size: usize,
) -> Result<Vec<PartMaterial>, String> {
    parts
        .iter()
        .map(|p| {
            let scale = p.start_uv_scale.ok_or_else(|| {
                format!(
                    "part `{}` has no `start_uv_scale` in fitted.json (fitted by an older `materials.optimize`)",
                    p.name
                )
            })?;
            let entry = library.get(&p.material).ok_or_else(|| {
                format!(
                    "part `{}` started from `{}`, which is not in the library",
                    p.name, p.material
                )
            })?;
            Ok(PartMaterial::from_graph(&entry.graph, scale, map_size))
        })
        .collect()
}

/// Masked PSNR per part between two material sets on `mesh`: [`relit_psnrs`]
/// with one candidate.
pub fn relit_psnr(
    mesh: &Mesh,
    reference: Vec<PartMaterial>,
    candidate: Vec<PartMaterial>,
    options: &RelitOptions,
) -> Result<Vec<Option<f64>>, String> {
    Ok(relit_psnrs(mesh, reference, vec![candidate], options)?.remove(0))
}

/// Masked PSNR per part of every candidate material set against `reference`
/// on `mesh` (one vector per candidate), all rendered
/// with [`relight::render`] from [`HELD_OUT_AZIMUTHS`] at
/// [`HELD_OUT_ELEVATION`] under the relighting preview's held-out lightings
/// (`options.environment` alone, then the north-east and south-east point
/// lights over it), every ray through its pixel's centre. Squared errors of display values are pooled over every
/// view and lighting before the PSNR (peak 1) is taken; a part no view sees
/// gets `None`.
pub fn relit_psnrs(
    mesh: &Mesh,
    reference: Vec<PartMaterial>,
    candidates: Vec<Vec<PartMaterial>>,
    options: &RelitOptions,
) -> Result<Vec<Vec<Option<f64>>>, String> {
    let environment = setups::builtin_environment(&options.environment).ok_or_else(|| {
        format!(
            "unknown environment `{}` (expected one of {})",
            options.environment,
            setups::BUILTIN_ENVIRONMENTS.join(", ")
        )
    })?;
    let lightings = setups::standard_setups(
        mesh,
        &[Arc::new(environment)],
        &PointLightOptions::default(),
    );
    let cameras: Vec<Camera> = HELD_OUT_AZIMUTHS
        .iter()
        .map(|&az| setups::orbit_camera(mesh, az, HELD_OUT_ELEVATION, options.resolution))
        .collect();
    let bvh = Bvh::new(mesh);
    let reference = Scene::new(mesh, &bvh, reference).map_err(|e| e.to_string())?;
    let candidates = candidates
        .into_iter()
        .map(|c| Scene::new(mesh, &bvh, c).map_err(|e| e.to_string()))
        .collect::<Result<Vec<_>, _>>()?;
    // Rays through pixel centres: each pixel then shows exactly the part its
    // id names, and no neighbour's material leaks into a part's score.
    let render_options = RenderOptions {
        samples: options.samples,
        jitter: false,
        background: Vec3::splat(0.8),
        ..Default::default()
    };
    let parts = mesh.parts.len();
    let mut sums = vec![vec![0.0f64; parts]; candidates.len()];
    let mut counts = vec![0usize; parts];
    for camera in &cameras {
        for setup in &lightings {
            let a = relight::render(&reference, camera, &setup.lighting, &render_options);
            for (c, candidate) in candidates.iter().enumerate() {
                let b = relight::render(candidate, camera, &setup.lighting, &render_options);
                for ((ra, rb), &id) in a.radiance.iter().zip(&b.radiance).zip(&a.part_ids) {
                    let Some(k) = (id as usize).checked_sub(1).filter(|k| *k < parts) else {
                        continue;
                    };
                    let d = relight::display(*ra, render_options.exposure)
                        - relight::display(*rb, render_options.exposure);
                    sums[c][k] += f64::from(d.length_squared()) / 3.0;
                }
            }
            for &id in &a.part_ids {
                if let Some(k) = (id as usize).checked_sub(1).filter(|k| *k < parts) {
                    counts[k] += 1;
                }
            }
        }
    }
    Ok(sums
        .iter()
        .map(|sums| {
            sums.iter()
                .zip(&counts)
                .map(|(&sum, &n)| {
                    (n > 0).then(|| {
                        let mse = sum / n as f64;
                        if mse == 0.0 {
                            f64::INFINITY
                        } else {
                            -10.0 * mse.log10()
                        }
                    })
                })
                .collect()
        })
        .collect())
}

fn yes_no(v: Option<bool>) -> String {
    v.map_or("-".into(), |b| if b { "yes" } else { "no" }.into())
}

fn db(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.2}"))
}

fn gain(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:+.2}"))
}

fn percent(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{:.0}%", 100.0 * x))
}

/// Prints the table, its means, and why columns are missing.
pub fn print_table(table: &EvalTable, out: &mut dyn Write) -> std::io::Result<()> {
    let item_w = table
        .rows
        .iter()
        .map(|r| r.item.len())
        .max()
        .unwrap_or(4)
        .max(4);
    let part_w = table
        .rows
        .iter()
        .map(|r| r.part.len())
        .max()
        .unwrap_or(4)
        .max(4);
    let truth = |r: &PartRow| match (&r.true_category, &r.true_material) {
        (Some(c), Some(m)) => format!("{c}/{m}"),
        _ => "-".into(),
    };
    let truth_w = table
        .rows
        .iter()
        .map(|r| truth(r).len())
        .max()
        .unwrap_or(5)
        .max(5);
    let matched_w = table
        .rows
        .iter()
        .map(|r| r.matched_material.as_deref().map_or(1, str::len))
        .max()
        .unwrap_or(7)
        .max(7);
    writeln!(
        out,
        "{:item_w$}  {:part_w$}  {:>5} {:>5} {:>8} {:>8} {:>10} {:>10} {:>6}  {:truth_w$}  {:matched_w$}  agent (first 3)",
        "item",
        "part",
        "cat@1",
        "cat@3",
        "material",
        "fit_psnr",
        "relit_psnr",
        "start_relit",
        "gain",
        "truth",
        "matched",
    )?;
    for r in &table.rows {
        writeln!(
            out,
            "{:item_w$}  {:part_w$}  {:>5} {:>5} {:>8} {:>8} {:>10} {:>10} {:>6}  {:truth_w$}  {:matched_w$}  {}",
            r.item,
            r.part,
            yes_no(r.category_top1),
            yes_no(r.category_top3),
            yes_no(r.material_top1),
            db(r.fit_psnr),
            db(r.relit_psnr),
            db(r.start_relit_psnr),
            gain(r.relit_gain()),
            truth(r),
            r.matched_material.as_deref().unwrap_or("-"),
            if r.agent_categories.is_empty() {
                "-".to_string()
            } else {
                r.agent_categories
                    .iter()
                    .take(3)
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(" > ")
            },
        )?;
    }
    let m = table.means();
    writeln!(
        out,
        "{:item_w$}  {:part_w$}  {:>5} {:>5} {:>8} {:>8} {:>10} {:>10} {:>6}",
        "mean",
        format!("{} parts", table.rows.len()),
        percent(m.category_top1),
        percent(m.category_top3),
        percent(m.material_top1),
        db(m.fit_psnr),
        db(m.relit_psnr),
        db(m.start_relit_psnr),
        gain(m.relit_gain),
    )?;
    let gains: Vec<f64> = table.rows.iter().filter_map(PartRow::relit_gain).collect();
    if !gains.is_empty() {
        let worse = gains.iter().filter(|g| **g < -1.0).count();
        let better = gains.iter().filter(|g| **g > 1.0).count();
        writeln!(
            out,
            "the fit against its unfitted start, relit: {better} of {} parts more than 1 dB better, {worse} more than 1 dB worse",
            gains.len()
        )?;
    }
    for (item, why) in &table.notes {
        let whom = if item == "*" {
            "every item".to_string()
        } else {
            format!("`{item}`")
        };
        writeln!(out, "- for {whom}: {why}")?;
    }
    Ok(())
}

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// The CSV text: [`CSV_HEADER`], one row per part, empty cells where a
/// value is unavailable, and a last `mean` row (rates as fractions).
pub fn csv(table: &EvalTable) -> String {
    let flag = |v: Option<bool>| v.map_or(String::new(), |b| u8::from(b).to_string());
    let num = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.4}"));
    let mut out = format!("{CSV_HEADER}\n");
    for r in &table.rows {
        let cells = [
            csv_field(&r.item),
            csv_field(&r.part),
            flag(r.category_top1),
            flag(r.category_top3),
            flag(r.material_top1),
            num(r.fit_psnr),
            num(r.relit_psnr),
            num(r.start_relit_psnr),
            num(r.relit_gain()),
            csv_field(r.true_category.as_deref().unwrap_or("")),
            csv_field(&r.agent_categories.join(" ")),
            csv_field(r.true_material.as_deref().unwrap_or("")),
            csv_field(r.matched_material.as_deref().unwrap_or("")),
        ];
        out.push_str(&cells.join(","));
        out.push('\n');
    }
    let m = table.means();
    out.push_str(&format!(
        "mean,,{},{},{},{},{},{},{},,,,\n",
        num(m.category_top1),
        num(m.category_top3),
        num(m.material_top1),
        num(m.fit_psnr),
        num(m.relit_psnr),
        num(m.start_relit_psnr),
        num(m.relit_gain)
    ));
    out
}

/// Writes [`csv`] to `path`, creating its folder.
pub fn write_csv(table: &EvalTable, path: &Path) -> Result<(), EvalError> {
    let io = |source| EvalError::Write {
        path: path.to_path_buf(),
        source,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    std::fs::write(path, csv(table)).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::load::{LoadOptions, process};

    fn row(top1: Option<bool>, fit: Option<f64>) -> PartRow {
        PartRow {
            item: "chair, 1".into(),
            part: "seat".into(),
            category_top1: top1,
            fit_psnr: fit,
            ..Default::default()
        }
    }

    #[test]
    fn means_skip_missing_values_and_csv_leaves_them_empty() {
        let table = EvalTable {
            workflow: "w".into(),
            rows: vec![
                row(Some(true), Some(30.0)),
                row(Some(false), None),
                row(None, Some(20.0)),
            ],
            notes: Vec::new(),
        };
        let m = table.means();
        assert_eq!(m.category_top1, Some(0.5));
        assert_eq!(m.fit_psnr, Some(25.0));
        assert_eq!(m.relit_psnr, None);
        let text = csv(&table);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], CSV_HEADER);
        assert_eq!(lines[2], "\"chair, 1\",seat,0,,,,,,,,,,");
        assert_eq!(lines[4], "mean,,0.5000,,,25.0000,,,,,,,");
    }

    /// A unit cube as two parts (the top face and the other five), with UVs.
    fn cube() -> Mesh {
        let obj = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n\
                   vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
                   usemtl sides\nf 1/1 4/4 3/3 2/2\nf 5/1 6/2 7/3 8/4\nf 1/1 2/2 6/3 5/4\n\
                   f 2/1 3/2 7/3 6/4\nf 1/1 5/2 8/3 4/4\n\
                   usemtl top\nf 4/1 8/2 7/3 3/4\n";
        let source = crate::geometry::obj::parse_obj(obj.as_bytes(), Path::new("cube.obj"))
            .expect("the cube parses");
        process(source, Path::new("cube.obj"), &LoadOptions::default())
            .unwrap()
            .0
    }

    #[test]
    fn relit_psnr_is_infinite_for_equal_materials_and_falls_with_the_difference() {
        let mesh = cube();
        let library = Library::embedded().unwrap();
        let graph = |name: &str| library.get(name).unwrap().graph.clone();
        let options = RelitOptions {
            resolution: 48,
            samples: 2,
            map_size: 32,
            ..Default::default()
        };
        let materials = |names: [&str; 2]| -> Vec<PartMaterial> {
            names
                .iter()
                .map(|n| PartMaterial::from_graph(&graph(n), 1.0, options.map_size))
                .collect()
        };
        let names: Vec<&str> = mesh.parts.iter().map(|p| p.name.as_str()).collect();
        let same = relit_psnr(
            &mesh,
            materials(["oak", "oak"]),
            materials(["oak", "oak"]),
            &options,
        )
        .unwrap();
        assert!(same.iter().all(|p| *p == Some(f64::INFINITY)), "{same:?}");
        let sides = names.iter().position(|n| *n == "sides").unwrap();
        let top = 1 - sides;
        let mut first = ["oak", "oak"];
        let mut second = ["oak", "oak"];
        first[top] = "oak";
        second[top] = "brushed_steel";
        let changed = relit_psnr(&mesh, materials(first), materials(second), &options).unwrap();
        assert_eq!(changed[sides], Some(f64::INFINITY), "{changed:?}");
        let psnr = changed[top].unwrap();
        assert!(psnr.is_finite() && psnr < 25.0, "{changed:?}");
    }
}
