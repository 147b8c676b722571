//! The `materials.match` stage: each part's initial material and texture
//! scale by multi-scale weighted feature matching (section 3.4, eq. 1), over
//! the library materials of the categories the agent named; the work is
//! [`crate::features::matching`].
//!
//! Inputs:
//! - `masks` (images): `masks.align`'s aligned masks and `index.json`;
//! - `references` (images): the reference image of each selected view v, found
//!   as the first of `view_{v}.png`, `view_{v}/reference.png`, `reference_{v}.png`,
//!   `{v}.png` (any RGB(A) PNG or JPEG, the size of the view's masks);
//! - `answers` (json): `agent.classify`'s `{"parts": [{"name", "categories"}]}`;
//! - `exemplars` (images, per run): `library.exemplars`' rendered library,
//!   listed by its `index.json` (`[{"name", "category", "file"}]`), or laid
//!   out as `CATEGORY/NAME.png`.
//!
//! Output `matches` (json): `{"features", "parts": [{"name", "material",
//! "category", "loss", "scale", "source", "candidates": [{"material",
//! "category", "rank", "loss", "raw_loss", "scale"}]}]}`. A `scale` is the
//! winning rectangle's longer side in pixels of a one-tile exemplar of the
//! same size (the rectangle's pixels times the exemplar's `tiles`), so that
//! scale / exemplar side is how many tiles the part's box spans. A part that no view
//! shows gets the first library material of its first category (or of the
//! library), with `"source": "unseen"` and no loss.
//!
//! Exemplars are decoded once per process and the feature extractor is built
//! once per process (both shared by every item of a run), keyed by the
//! exemplars' path in the content-addressed store and by the feature spec.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::masks_align::{MasksIndex, find_file};
use crate::features::matching::{self, Exemplar, MatchParams};
use crate::features::{FeatureExtractor, FeatureKind, FeatureSpec};
use crate::imaging::{self, Planar};
use crate::stage::{ArtifactType, Port, Scope, StageContext, StageError, StageKind};
use crate::util::derive_seed;

/// The `materials.match` stage kind.
pub struct MaterialsMatch;

crate::stage_params! {
    /// Params of `materials.match`.
    pub struct MaterialsMatchParams {
        /// Weight base per category rank, alpha^(rank - 1) (section 3.4, eq. 1: 5/3).
        pub alpha: f64 = matching::DEFAULT_ALPHA,
        /// Rectangle sizes on the exemplars in exemplar pixels (section 3.4: 128, 256, 512).
        pub scales: Vec<u32> = matching::DEFAULT_SCALES.to_vec(),
        /// Rectangles per scale, K (the paper does not give it).
        pub rectangles: usize = matching::DEFAULT_RECTANGLES,
        /// Longest side, in pixels, of the crop given to the feature extractor.
        pub work_size: usize = matching::DEFAULT_WORK_SIZE,
        /// Feature extractor: `{kind = "unpooled"}` (the built-in random filters without their energy blurs, pooled by `feature_window`), `{kind = "builtin"}` or `{kind = "vgg16", weights = "PATH"}` (`vgg19`; optional `layers`).
        pub features: FeatureSpec = FeatureSpec { kind: FeatureKind::Unpooled, ..FeatureSpec::default() },
        /// Each rectangle's linear exposure follows the crop's mean luminance by at most this factor either way (1: off).
        pub exposure_range: f64 = matching::DEFAULT_EXPOSURE_RANGE,
        /// Neutralise the reference's colour cast, read on its backdrop (the image border).
        pub white_balance: bool = true,
        /// Each rectangle's colour balance follows the crop's, every channel's gain relative to luminance bounded by this factor either way (1: off).
        pub cast_range: f64 = matching::DEFAULT_CAST_RANGE,
        /// Divide the fall-off of DiffMat's point light (`library.exemplars` at `light_angle` 0) out of the exemplars, so that a rectangle's brightness does not depend on where it lies (off: on the synthetic Sweet Home 3D references it measured a few parts in a hundred worse; the default distant lights have no fall-off).
        pub flatten_exemplars: bool = false,
        /// Pool the features over the part's pixels only, not over the black around it.
        pub masked_pooling: bool = true,
        /// Feature-map normalisation before eq. 1's differences: `pixel` (unit feature vectors), `layer` (by the part's energy per layer) or `plain`.
        pub normalisation: matching::Normalisation = matching::Normalisation::Layer,
        /// Weight of the local-mean-colour term added to eq. 1's layers (0: off).
        pub colour_weight: f64 = 0.0,
        /// Radius, in working pixels, over which feature maps are averaged before they are compared, the same stretch of the crop on every layer (0: off; 8 suits `unpooled` features, 0 `builtin` ones, which pool themselves).
        pub feature_window: usize = matching::UNPOOLED_FEATURE_WINDOW,
        /// Compare only the largest connected piece of a part in several, in its own box, with rectangles shortened in proportion (scales stay exemplar pixels along the whole part's box).
        pub largest_region: bool = true,
        /// Only the agent's first N categories compete (0: all it named, as in the paper); a cap bounds the cost when an agent lists every category.
        pub max_categories: usize = 0,
        /// How a material's per-scale losses combine: `min` (each material judged at its best scale, the one reported) or `sum` (eq. 1 as printed, which favours plain materials: see `ScalePooling`).
        pub scale_pooling: matching::ScalePooling = matching::ScalePooling::Min,
        /// Weight of the feature statistics (every channel's mean and standard deviation over the part) added to eq. 1's pixel-by-pixel distance, which charges a patterned material for the phase of its random rectangles (0: eq. 1 alone; see `DEFAULT_MOMENTS_WEIGHT`).
        pub moments_weight: f64 = matching::DEFAULT_MOMENTS_WEIGHT,
        /// Regions of fewer reference pixels than this weigh the agent's category ranking more: alpha^(rank - 1)'s exponent grows as this count over the region's (0: eq. 1's weight for every part; see `DEFAULT_RANK_PIXELS`).
        pub rank_pixels: usize = matching::DEFAULT_RANK_PIXELS,
    }
}

impl MaterialsMatchParams {
    fn matching(&self) -> MatchParams {
        MatchParams {
            alpha: self.alpha,
            scales: self.scales.clone(),
            rectangles: self.rectangles,
            work_size: self.work_size,
            exposure_range: self.exposure_range,
            white_balance: self.white_balance,
            cast_range: self.cast_range,
            masked_pooling: self.masked_pooling,
            normalisation: self.normalisation,
            colour_weight: self.colour_weight,
            feature_window: self.feature_window,
            largest_region: self.largest_region,
            scale_pooling: self.scale_pooling,
            moments_weight: self.moments_weight,
            rank_pixels: self.rank_pixels,
        }
    }
}

/// One part of `agent.classify`'s answers.
#[derive(Debug, Clone, Deserialize)]
pub(crate) struct AnsweredPart {
    pub name: String,
    #[serde(default)]
    pub categories: Vec<String>,
}

#[derive(Debug, Deserialize)]
struct Answers {
    parts: Vec<AnsweredPart>,
}

/// One candidate in the output.
#[derive(Debug, Clone, Serialize)]
struct CandidateOut {
    material: String,
    category: String,
    rank: usize,
    loss: f64,
    raw_loss: f64,
    scale: u32,
}

/// One part in the output.
#[derive(Debug, Clone, Serialize)]
struct PartOut {
    name: String,
    material: String,
    category: String,
    loss: Option<f64>,
    scale: u32,
    /// `matched` or `unseen`.
    source: &'static str,
    candidates: Vec<CandidateOut>,
}

/// `library.exemplars` writes a bare array; `{"materials": [...]}` is accepted too.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum ExemplarIndex {
    List(Vec<ExemplarEntry>),
    Object { materials: Vec<ExemplarEntry> },
}

#[derive(Debug, Deserialize)]
struct ExemplarEntry {
    name: String,
    category: String,
    file: String,
    /// Repeats of the material across the exemplar (older indexes: one).
    #[serde(default = "one")]
    tiles: u32,
}

fn one() -> u32 {
    1
}

/// Reads a rendered library folder (see the module docs).
pub(crate) fn read_exemplars(dir: &Path) -> Result<Vec<Exemplar>, StageError> {
    let index = dir.join("index.json");
    let mut entries: Vec<(String, String, PathBuf, u32)> = Vec::new();
    if index.is_file() {
        let text = std::fs::read_to_string(&index)
            .map_err(|e| StageError::input(format!("cannot read `{}`: {e}", index.display())))?;
        let parsed: ExemplarIndex = serde_json::from_str(&text).map_err(|e| {
            StageError::input(format!(
                "`{}` is not an exemplar index (a list of {{\"name\", \"category\", \"file\"}}): {e}",
                index.display()
            ))
        })?;
        let (ExemplarIndex::List(list) | ExemplarIndex::Object { materials: list }) = parsed;
        entries.extend(
            list.into_iter()
                .map(|m| (m.name, m.category, dir.join(m.file), m.tiles)),
        );
    } else {
        let read = |d: &Path| {
            std::fs::read_dir(d)
                .map_err(|e| StageError::input(format!("cannot list `{}`: {e}", d.display())))
        };
        for category in read(dir)? {
            let category = category.map_err(|e| StageError::io(e.to_string()))?.path();
            if !category.is_dir() {
                continue;
            }
            for file in read(&category)? {
                let file = file.map_err(|e| StageError::io(e.to_string()))?.path();
                if file.extension().is_some_and(|e| e == "png") {
                    let name = file
                        .file_stem()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default();
                    let cat = category
                        .file_name()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default();
                    entries.push((name, cat, file, 1));
                }
            }
        }
    }
    entries.sort();
    if entries.is_empty() {
        return Err(StageError::input(format!(
            "exemplar folder `{}` lists no materials (expected `index.json` or `CATEGORY/NAME.png`)",
            dir.display()
        )));
    }
    entries
        .into_iter()
        .map(|(material, category, path, tiles)| {
            let image = image::open(&path)
                .map_err(|e| {
                    StageError::input(format!("cannot read exemplar `{}`: {e}", path.display()))
                })?
                .to_rgb8();
            Ok(Exemplar::new(material, category, Planar::from_rgb(&image)).with_tiles(tiles))
        })
        .collect()
}

/// The exemplars of a store folder, decoded once per process.
pub(crate) fn shared_exemplars(dir: &Path) -> Result<Arc<Vec<Exemplar>>, StageError> {
    shared_exemplars_lit(dir, false)
}

/// The exemplars of a store folder, decoded once per process, as rendered
/// or with the exemplar light's fall-off divided out (`flatten`).
fn shared_exemplars_lit(dir: &Path, flatten: bool) -> Result<Arc<Vec<Exemplar>>, StageError> {
    type Cache = Mutex<HashMap<(PathBuf, bool), Arc<Vec<Exemplar>>>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let cache = CACHE.get_or_init(Mutex::default);
    let key = (dir.to_path_buf(), flatten);
    if let Some(hit) = cache
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .get(&key)
    {
        return Ok(hit.clone());
    }
    let loaded = if flatten {
        Arc::new(
            shared_exemplars(dir)?
                .iter()
                .map(Exemplar::flattened)
                .collect(),
        )
    } else {
        Arc::new(read_exemplars(dir)?)
    };
    cache
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .insert(key, loaded.clone());
    Ok(loaded)
}

/// The feature extractor of a spec, built once per process.
pub(crate) fn shared_extractor(
    spec: &FeatureSpec,
) -> Result<Arc<dyn FeatureExtractor>, StageError> {
    static CACHE: OnceLock<Mutex<HashMap<String, Arc<dyn FeatureExtractor>>>> = OnceLock::new();
    let key = serde_json::to_string(spec).unwrap_or_default();
    let cache = CACHE.get_or_init(Mutex::default);
    if let Some(hit) = cache
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .get(&key)
    {
        return Ok(hit.clone());
    }
    let built = spec.build().map_err(|e| StageError::input(e.to_string()))?;
    cache
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .insert(key, built.clone());
    Ok(built)
}

/// The reference image of view `v` in a `references` folder.
pub(crate) fn reference_file(dir: &Path, v: usize) -> Result<PathBuf, StageError> {
    let candidates = [
        format!("view_{v}.png"),
        format!("view_{v:02}.png"),
        format!("view_{v}/reference.png"),
        format!("reference_{v}.png"),
        format!("{v}.png"),
        format!("view_{v}.jpg"),
    ];
    find_file(dir, &candidates, &format!("reference of view {v}"))
}

/// Reads the reference of view `v` as RGB.
pub(crate) fn read_reference(dir: &Path, v: usize) -> Result<RgbImage, StageError> {
    let path = reference_file(dir, v)?;
    Ok(image::open(&path)
        .map_err(|e| StageError::input(format!("cannot read reference `{}`: {e}", path.display())))?
        .to_rgb8())
}

/// Reads an aligned mask of a `masks` folder.
pub(crate) fn read_mask(dir: &Path, file: &str) -> Result<imaging::Mask, StageError> {
    let path = dir.join(file);
    Ok(imaging::binarize(
        &image::open(&path)
            .map_err(|e| StageError::input(format!("cannot read mask `{}`: {e}", path.display())))?
            .to_luma8(),
        128,
    ))
}

impl StageKind for MaterialsMatch {
    type Params = MaterialsMatchParams;

    const KIND: &'static str = "materials.match";
    const VERSION: u32 = 10;
    const DOC: &'static str = "Picks each part's initial procedural material and texture scale by multi-scale weighted feature matching (section 3.4, eq. 1): K random rectangles per scale (128/256/512) on the rendered exemplars of the agent's categories, masked by the part's cropped mask, compared with the reference crop on normalised CNN features (pixel by pixel, plus each feature channel's mean and standard deviation over the part), weighted by alpha^(rank-1) (alpha = 5/3), the exponent growing for regions of fewer than `rank_pixels` pixels.";
    const SCOPE: Scope = Scope::Item;

    fn inputs(_params: &MaterialsMatchParams) -> Option<Vec<Port>> {
        Some(vec![
            Port::new(
                "masks",
                ArtifactType::Images,
                "masks.align's aligned masks and index",
            ),
            Port::new(
                "references",
                ArtifactType::Images,
                "the reference image of each selected view",
            ),
            Port::new(
                "answers",
                ArtifactType::Json,
                "agent.classify's ranked categories per part",
            ),
            Port::new(
                "exemplars",
                ArtifactType::Images,
                "the rendered library (per-run stage)",
            ),
        ])
    }

    fn outputs(_params: &MaterialsMatchParams) -> Vec<Port> {
        vec![Port::new(
            "matches",
            ArtifactType::Json,
            "the initial material, scale and candidates per part",
        )]
    }

    fn validate(
        params: &MaterialsMatchParams,
        _wiring: &crate::stage::Wiring<'_>,
    ) -> Result<(), String> {
        if params.scales.is_empty() || params.scales.contains(&0) {
            return Err("`scales` must list positive sizes".into());
        }
        if params.rectangles == 0 {
            return Err("`rectangles` must be at least 1".into());
        }
        if !(params.alpha.is_finite() && params.alpha > 0.0) {
            return Err("`alpha` must be positive".into());
        }
        if !(params.exposure_range.is_finite() && params.exposure_range >= 1.0) {
            return Err("`exposure_range` must be at least 1".into());
        }
        Ok(())
    }

    fn run(params: &MaterialsMatchParams, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let masks_dir = ctx.input("masks")?.to_path_buf();
        let index = MasksIndex::read(&masks_dir)?;
        let refs = ctx.input("references")?.to_path_buf();
        let answers = read_answers(ctx.input("answers")?)?;
        let exemplars = shared_exemplars_lit(ctx.input("exemplars")?, params.flatten_exemplars)?;
        let extractor = shared_extractor(&params.features)?;
        let mp = params.matching();
        let item = ctx.item_id().to_string();
        let mut parts = Vec::with_capacity(index.parts.len());
        for part in &index.parts {
            ctx.check_cancelled()?;
            let ranked = answers
                .iter()
                .find(|a| a.name == part.name)
                .map(|a| a.categories.clone())
                .unwrap_or_default();
            let (Some(view), Some(file)) = (part.view, part.seen_file()) else {
                parts.push(unseen(&part.name, &ranked, &exemplars, &mp));
                continue;
            };
            let fail =
                |e: matching::MatchError| StageError::input(format!("part `{}`: {e}", part.name));
            let reference = read_reference(&refs, view)?;
            let mask = read_mask(&masks_dir, file)?;
            let query = matching::prepare_query(&reference, &mask, extractor.as_ref(), &mp)
                .map_err(fail)?;
            // Categories the library lacks cannot match; with none left, every category competes.
            let known: Vec<String> = ranked
                .iter()
                .filter(|c| exemplars.iter().any(|e| &e.category == *c))
                .take(if params.max_categories == 0 {
                    usize::MAX
                } else {
                    params.max_categories
                })
                .cloned()
                .collect();
            let pool = if known.is_empty() {
                all_categories(&exemplars)
            } else {
                known
            };
            let seed = derive_seed(&[
                &ctx.seed.to_le_bytes(),
                item.as_bytes(),
                part.name.as_bytes(),
            ]);
            let result =
                matching::match_part(&query, &exemplars, &pool, extractor.as_ref(), &mp, seed)
                    .map_err(fail)?;
            let best = result
                .best()
                .ok_or_else(|| fail(matching::MatchError::NoCandidates(pool.clone())))?;
            parts.push(PartOut {
                name: part.name.clone(),
                material: best.material.clone(),
                category: best.category.clone(),
                loss: Some(best.loss),
                scale: best.best_scale,
                source: "matched",
                candidates: result
                    .candidates
                    .iter()
                    .map(|c| CandidateOut {
                        material: c.material.clone(),
                        category: c.category.clone(),
                        rank: c.rank,
                        loss: c.loss,
                        raw_loss: c.raw_loss,
                        scale: c.best_scale,
                    })
                    .collect(),
            });
        }
        ctx.note("features", extractor.id());
        let doc = serde_json::json!({ "features": extractor.id(), "parts": parts });
        let out = ctx.output("matches")?;
        let text =
            serde_json::to_vec_pretty(&doc).map_err(|e| StageError::internal(e.to_string()))?;
        std::fs::write(&out, text)
            .map_err(|e| StageError::io(format!("cannot write `{}`: {e}", out.display())))
    }
}

/// Reads `agent.classify`'s answers.
pub(crate) fn read_answers(path: &Path) -> Result<Vec<AnsweredPart>, StageError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| StageError::input(format!("cannot read answers `{}`: {e}", path.display())))?;
    let answers: Answers = serde_json::from_str(&text).map_err(|e| {
        StageError::input(format!(
            "answers `{}` have no `parts` list of {{\"name\", \"categories\"}}: {e}",
            path.display()
        ))
    })?;
    Ok(answers.parts)
}

fn all_categories(exemplars: &[Exemplar]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for e in exemplars {
        if !out.contains(&e.category) {
            out.push(e.category.clone());
        }
    }
    out
}

fn unseen(name: &str, ranked: &[String], exemplars: &[Exemplar], mp: &MatchParams) -> PartOut {
    let pick = ranked
        .iter()
        .find_map(|c| exemplars.iter().find(|e| &e.category == c))
        .or_else(|| exemplars.first());
    PartOut {
        name: name.to_string(),
        material: pick.map(|e| e.material.clone()).unwrap_or_default(),
        category: pick.map(|e| e.category.clone()).unwrap_or_default(),
        loss: None,
        scale: mp
            .scales
            .iter()
            .copied()
            .min()
            .unwrap_or(matching::DEFAULT_SCALES[0]),
        source: "unseen",
        candidates: Vec::new(),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::super::masks_align::tests::{run_stage, write_fixture};
    use super::super::masks_align::{MasksAlign, MasksAlignParams};
    use super::*;

    /// A tiny rendered library: striped fabric, checkered tiles, plain metal, as `CATEGORY/NAME.png`.
    pub fn write_exemplars(dir: &Path) {
        let write = |cat: &str, name: &str, f: &dyn Fn(u32, u32) -> [u8; 3]| {
            std::fs::create_dir_all(dir.join(cat)).unwrap();
            RgbImage::from_fn(128, 128, |x, y| image::Rgb(f(x, y)))
                .save(dir.join(cat).join(format!("{name}.png")))
                .unwrap();
        };
        write("fabric", "red_stripes", &|x, _| {
            if (x / 4) % 2 == 0 {
                [200, 40, 40]
            } else {
                [90, 20, 20]
            }
        });
        write("tiles", "white_tiles", &|x, y| {
            if x % 32 < 2 || y % 32 < 2 {
                [60, 60, 60]
            } else {
                [230, 230, 220]
            }
        });
        write("metal", "steel", &|x, y| {
            [150 + ((x * 7 + y * 3) % 9) as u8, 155, 160]
        });
    }

    /// A reference for the masks fixture: the seat striped like `red_stripes`, the back tiled.
    pub fn write_references(dir: &Path) {
        std::fs::create_dir_all(dir).unwrap();
        RgbImage::from_fn(64, 48, |x, y| {
            if y >= 24 {
                if (x / 2) % 2 == 0 {
                    image::Rgb([200, 40, 40])
                } else {
                    image::Rgb([90, 20, 20])
                }
            } else if x % 16 < 1 || y % 16 < 1 {
                image::Rgb([60, 60, 60])
            } else {
                image::Rgb([230, 230, 220])
            }
        })
        .save(dir.join("view_0.png"))
        .unwrap();
    }

    #[test]
    fn reads_what_library_exemplars_writes() {
        use super::super::library_exemplars::{LibraryExemplars, LibraryExemplarsParams};
        let dir = tempfile::tempdir().unwrap();
        let params = LibraryExemplarsParams {
            size: 32,
            categories: vec!["wood".into(), "metal".into()],
            ..Default::default()
        };
        run_stage::<LibraryExemplars>(&params, &[], dir.path(), None, None).unwrap();
        let lib = read_exemplars(&dir.path().join("exemplars")).unwrap();
        assert!(!lib.is_empty());
        assert!(
            lib.iter()
                .all(|e| ["wood", "metal"].contains(&e.category.as_str()))
        );
        assert!(
            lib.iter()
                .all(|e| e.image().width == 32 && e.image().channels == 3)
        );
        assert!(
            lib.iter()
                .all(|e| e.tiles() == super::super::library_exemplars::DEFAULT_TILES)
        );
    }

    #[test]
    fn matches_every_part_within_the_agents_categories() {
        let dir = tempfile::tempdir().unwrap();
        let (sel, views, seg) = write_fixture(dir.path());
        let align = dir.path().join("align");
        std::fs::create_dir_all(&align).unwrap();
        run_stage::<MasksAlign>(
            &MasksAlignParams::default(),
            &[("selection", &sel), ("views", &views), ("segment", &seg)],
            &align,
            None,
            None,
        )
        .unwrap();
        let (exemplars, refs) = (dir.path().join("exemplars"), dir.path().join("refs"));
        write_exemplars(&exemplars);
        write_references(&refs);
        let answers = dir.path().join("answers.json");
        std::fs::write(
            &answers,
            r#"{"parts": [{"name": "seat", "categories": ["fabric", "tiles", "metal"]}, {"name": "back", "categories": ["glass", "tiles", "fabric"]}, {"name": "knob", "categories": []}, {"name": "hidden", "categories": ["metal"]}]}"#,
        )
        .unwrap();
        let staging = dir.path().join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        let params = MaterialsMatchParams {
            rectangles: 2,
            ..Default::default()
        };
        run_stage::<MaterialsMatch>(
            &params,
            &[
                ("masks", &align.join("masks")),
                ("references", &refs),
                ("answers", &answers),
                ("exemplars", &exemplars),
            ],
            &staging,
            None,
            None,
        )
        .unwrap();
        let out: serde_json::Value =
            serde_json::from_slice(&std::fs::read(staging.join("matches")).unwrap()).unwrap();
        let parts = out["parts"].as_array().unwrap();
        let material = |i: usize| parts[i]["material"].as_str().unwrap().to_string();
        assert_eq!(parts.len(), 4);
        assert_eq!(material(0), "red_stripes", "{:#}", parts[0]);
        assert_eq!(parts[0]["candidates"].as_array().unwrap().len(), 3);
        assert_eq!(material(1), "white_tiles", "{:#}", parts[1]);
        // `glass` is not in the library: the back competes over tiles (rank 1) and fabric (rank 2).
        assert_eq!(parts[1]["candidates"].as_array().unwrap().len(), 2);
        // No categories for the knob: the whole library competes.
        assert_eq!(parts[2]["candidates"].as_array().unwrap().len(), 3);
        assert_eq!(
            (material(3).as_str(), parts[3]["source"].as_str()),
            ("steel", Some("unseen"))
        );
        assert_eq!(out["features"], "builtin-random-filters-unpooled-v1");
    }
}
