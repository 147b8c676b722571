//! The `masks.align` stage: the aligned mask M_ij of every part, from the
//! rendered part mask M_R of the part's view and the Matcher mask M_I
//! (section 3.4, appendix "Smoothing Matcher Masks"); the work is
//! [`crate::imaging::align()`], parts in parallel.
//!
//! Inputs, as `views.select` and `masks.segment` write them:
//! - `selection` (json): `{"parts": [{"name", "view"}, ...]}`, part k (from 0)
//!   being id k + 1 in the view's part-id mask, `view` its assigned view;
//! - `views` (images): per selected view v the part-id mask (8- or 16-bit PNG,
//!   0 = background), found as the first of `view_{v}/mask.png`,
//!   `{v}/mask.png`, `view_{v}_mask.png`, `mask_{v}.png`, `{v}_mask.png`;
//! - `segment` (images): per part the Matcher mask (any PNG, set where >= 128),
//!   found as the first of `part_{k}.png`, `{name}.png`, `view_{v}/part_{k}.png`,
//!   `view_{v}/{name}.png` (k unpadded or padded to 3 digits);
//! - `references` (images, optional): the reference of each selected view, as
//!   `materials.match` reads it, whose object outline helps register M_R.
//!
//! Output `masks` (images): `part_{k:03}.png` (M_ij, 0/255, the view's size) and
//! `index.json`: `{"parts": [{"index", "name", "view", "file", "rendered_pixels",
//! "matcher_pixels", "aligned_pixels", "smallest_rendered_region", "fallback",
//! "reference_file", "reference_pixels", "shift"}]}`.
//! When smoothing leaves nothing of a visible part, M_ij falls back to M_R AND
//! the raw M_I, then to M_R alone, and `fallback` says which, so every visible
//! part keeps a mask for the later stages.
//!
//! M_ij is where render and reference agree, which fitting renders needs; the
//! reference is misaligned with the mesh by several pixels, and of a small or
//! thin part the AND keeps a few pixels. So each part also gets
//! `reference_{k:03}.png`, the part as the reference shows it: M_R moved by
//! the `shift` `[dx, dy]` that lays it over M_I and, given the references,
//! the rendered silhouette over the reference's foreground near the part,
//! then cut by M_I ([`imaging::reference_mask`]); `materials.match` and
//! `agent.classify` read the reference through it.

use std::path::{Path, PathBuf};

use image::{DynamicImage, GrayImage, Luma};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::imaging::{self, AlignParams, Mask};
use crate::stage::{ArtifactType, Port, StageContext, StageError, StageKind};

/// The `masks.align` stage kind.
pub struct MasksAlign;

crate::stage_params! {
    /// Params of `masks.align`.
    pub struct MasksAlignParams {
        /// Median filter window radius in pixels (window side 2r + 1; the paper gives no size).
        pub median_radius: u32 = imaging::align::DEFAULT_MEDIAN_RADIUS,
        /// Erosion radius in pixels (square element of side 2r + 1; the paper gives no size).
        pub erosion_radius: u32 = imaging::align::DEFAULT_EROSION_RADIUS,
        /// Matcher regions smaller than beta * P_r are dropped (appendix "Smoothing Matcher Masks": 0.5).
        pub beta: f32 = imaging::align::DEFAULT_BETA,
        /// Largest shift, as a fraction of the view's width either way, tried when laying M_R over the reference for the reference mask (0: none).
        pub register_range: f32 = imaging::align::DEFAULT_REGISTER_RANGE,
    }
}

/// One part as `views.select` lists it.
#[derive(Debug, Clone, Deserialize)]
pub(crate) struct SelectedPart {
    pub name: String,
    /// The assigned view; `null` for a part no view shows.
    pub view: Option<usize>,
}

#[derive(Debug, Deserialize)]
struct Selection {
    parts: Vec<SelectedPart>,
}

/// One entry of the `masks` index.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct AlignedPart {
    pub index: usize,
    pub name: String,
    pub view: Option<usize>,
    /// The mask file inside the folder; `null` when the part is not visible.
    pub file: Option<String>,
    pub rendered_pixels: u64,
    pub matcher_pixels: u64,
    pub aligned_pixels: u64,
    pub smallest_rendered_region: u32,
    /// `null`, `rendered_and_raw_matcher` or `rendered` (see the module docs).
    pub fallback: Option<String>,
    /// The part as the reference shows it (see the module docs); older indexes have none.
    #[serde(default)]
    pub reference_file: Option<String>,
    #[serde(default)]
    pub reference_pixels: u64,
    /// The shift `[dx, dy]` that lays M_R over M_I.
    #[serde(default)]
    pub shift: [i32; 2],
}

impl AlignedPart {
    /// The mask of the part as the reference shows it, for what reads the
    /// reference only (matching, the agent): the registered mask, or M_ij
    /// in an index that has none.
    pub fn seen_file(&self) -> Option<&String> {
        self.reference_file.as_ref().or(self.file.as_ref())
    }
}

/// The `index.json` of a `masks` folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct MasksIndex {
    pub parts: Vec<AlignedPart>,
}

impl MasksIndex {
    /// Reads the index of a `masks` folder written by this stage.
    pub fn read(dir: &Path) -> Result<Self, StageError> {
        let path = dir.join("index.json");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| StageError::input(format!("cannot read `{}`: {e}", path.display())))?;
        serde_json::from_str(&text).map_err(|e| {
            StageError::input(format!("`{}` is not a masks index: {e}", path.display()))
        })
    }
}

/// Reads the parts of a `views.select` selection.
pub(crate) fn read_selection(path: &Path) -> Result<Vec<SelectedPart>, StageError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        StageError::input(format!("cannot read selection `{}`: {e}", path.display()))
    })?;
    let selection: Selection = serde_json::from_str(&text).map_err(|e| {
        StageError::input(format!(
            "selection `{}` has no valid `parts` list of {{\"name\", \"view\"}}: {e}",
            path.display()
        ))
    })?;
    Ok(selection.parts)
}

/// The first of `candidates` (relative to `dir`) that exists.
pub(crate) fn find_file(
    dir: &Path,
    candidates: &[String],
    what: &str,
) -> Result<PathBuf, StageError> {
    candidates
        .iter()
        .map(|c| dir.join(c))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            StageError::input(format!(
                "no {what} in `{}` (looked for {})",
                dir.display(),
                candidates
                    .iter()
                    .map(|c| format!("`{c}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })
}

/// The part-id mask file of view `v` in a `views` folder.
pub(crate) fn view_file(dir: &Path, v: usize, name: &str) -> Result<PathBuf, StageError> {
    let candidates = [
        format!("view-{v:02}_{name}.png"),
        format!("view_{v}/{name}.png"),
        format!("view_{v:02}/{name}.png"),
        format!("{v}/{name}.png"),
        format!("view_{v}_{name}.png"),
        format!("view_{v:02}_{name}.png"),
        format!("{name}_{v}.png"),
        format!("{v}_{name}.png"),
    ];
    find_file(dir, &candidates, &format!("{name} of view {v}"))
}

fn read_image(path: &Path) -> Result<DynamicImage, StageError> {
    image::open(path)
        .map_err(|e| StageError::input(format!("cannot read image `{}`: {e}", path.display())))
}

/// The binary mask of part id `id` in a part-id image.
pub(crate) fn part_mask(ids: &DynamicImage, id: u32, path: &Path) -> Result<Mask, StageError> {
    let select = |v: u32| Luma([if v == id { 255u8 } else { 0 }]);
    match ids {
        DynamicImage::ImageLuma16(b) => Ok(GrayImage::from_fn(b.width(), b.height(), |x, y| {
            select(u32::from(b.get_pixel(x, y)[0]))
        })),
        DynamicImage::ImageLuma8(b) => Ok(GrayImage::from_fn(b.width(), b.height(), |x, y| {
            select(u32::from(b.get_pixel(x, y)[0]))
        })),
        _ => Err(StageError::input(format!(
            "part-id mask `{}` must be a one-channel 8- or 16-bit PNG",
            path.display()
        ))),
    }
}

fn matcher_file(dir: &Path, k: usize, name: &str, view: usize) -> Result<PathBuf, StageError> {
    let candidates = [
        format!("part_{k}.png"),
        format!("part_{k:03}.png"),
        format!("{name}.png"),
        format!("view_{view}/part_{k}.png"),
        format!("view_{view}/part_{k:03}.png"),
        format!("view_{view}/{name}.png"),
    ];
    find_file(dir, &candidates, &format!("Matcher mask of part `{name}`"))
}

impl StageKind for MasksAlign {
    type Params = MasksAlignParams;

    const KIND: &'static str = "masks.align";
    const VERSION: u32 = 2;
    const DOC: &'static str = "Smooths each part's Matcher mask (median filter, erosion, removal of regions under beta times the smallest region of the rendered mask) and intersects it with the rendered part mask: M_ij = M_R AND M_I (section 3.4, appendix \"Smoothing Matcher Masks\"). Writes one mask per part, the part as the reference shows it (M_R shifted onto M_I, cut by it) and an `index.json`.";

    fn inputs(_params: &MasksAlignParams) -> Option<Vec<Port>> {
        Some(vec![
            Port::new(
                "selection",
                ArtifactType::Json,
                "views.select's selection: parts and their views",
            ),
            Port::new(
                "views",
                ArtifactType::Images,
                "views.select's renders: a part-id mask per selected view",
            ),
            Port::new(
                "segment",
                ArtifactType::Images,
                "masks.segment's Matcher mask per part",
            ),
            Port::new(
                "references",
                ArtifactType::Images,
                "the reference of each selected view, whose outline registers M_R",
            )
            .optional(),
        ])
    }

    fn outputs(_params: &MasksAlignParams) -> Vec<Port> {
        vec![Port::new(
            "masks",
            ArtifactType::Images,
            "M_ij per part (`part_KKK.png`) and `index.json`",
        )]
    }

    fn run(params: &MasksAlignParams, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let parts = read_selection(ctx.input("selection")?)?;
        let views = ctx.input("views")?.to_path_buf();
        let segment = ctx.input("segment")?.to_path_buf();
        let out = ctx.output("masks")?;
        let align = AlignParams {
            median_radius: params.median_radius,
            erosion_radius: params.erosion_radius,
            beta: params.beta,
        };
        let job = Job {
            views: &views,
            segment: &segment,
            references: ctx.input_opt("references"),
            out: &out,
            params: &align,
            register_range: params.register_range,
        };
        let entries: Vec<AlignedPart> = parts
            .par_iter()
            .enumerate()
            .map(|(k, part)| job.align_one(k, part))
            .collect::<Result<_, _>>()?;
        let fallbacks = entries.iter().filter(|e| e.fallback.is_some()).count();
        ctx.note("parts", entries.len());
        ctx.note("fallbacks", fallbacks);
        let index = serde_json::to_vec_pretty(&MasksIndex { parts: entries })
            .map_err(|e| StageError::internal(format!("cannot serialise the masks index: {e}")))?;
        std::fs::write(out.join("index.json"), index).map_err(|e| {
            StageError::io(format!(
                "cannot write `{}`: {e}",
                out.join("index.json").display()
            ))
        })
    }
}

/// What aligning one part reads and writes.
struct Job<'a> {
    views: &'a Path,
    segment: &'a Path,
    references: Option<&'a Path>,
    out: &'a Path,
    params: &'a AlignParams,
    register_range: f32,
}

impl Job<'_> {
    fn align_one(&self, k: usize, part: &SelectedPart) -> Result<AlignedPart, StageError> {
        let (views, segment, out, params) = (self.views, self.segment, self.out, self.params);
        let mut entry = AlignedPart {
            index: k,
            name: part.name.clone(),
            view: part.view,
            file: None,
            rendered_pixels: 0,
            matcher_pixels: 0,
            aligned_pixels: 0,
            smallest_rendered_region: 0,
            fallback: None,
            reference_file: None,
            reference_pixels: 0,
            shift: [0, 0],
        };
        let Some(view) = part.view else {
            return Ok(entry);
        };
        let ids_path = view_file(views, view, "mask")?;
        let ids = read_image(&ids_path)?;
        let rendered = part_mask(&ids, k as u32 + 1, &ids_path)?;
        let matcher_path = matcher_file(segment, k, &part.name, view)?;
        let matcher = imaging::binarize(&read_image(&matcher_path)?.to_luma8(), 128);
        let mismatch = |e: imaging::ImagingError| {
            StageError::input(format!(
                "part `{}`: `{}` and `{}`: {e}",
                part.name,
                ids_path.display(),
                matcher_path.display()
            ))
        };
        let mut aligned = imaging::align(&rendered, &matcher, params).map_err(mismatch)?;
        let outline = match self.references {
            Some(dir) => {
                let reference = super::materials_match::read_reference(dir, view)?;
                let object = object_mask(&ids, &ids_path)?;
                Some((
                    object,
                    imaging::foreground(&reference, imaging::BACKDROP_TOLERANCE),
                ))
            }
            None => None,
        };
        let silhouettes = outline
            .as_ref()
            .map(|(rendered, reference)| imaging::Silhouettes {
                rendered,
                reference,
            });
        let (seen, (dx, dy)) = imaging::reference_mask(
            &rendered,
            &matcher,
            silhouettes,
            params,
            imaging::register_radius(self.register_range, rendered.width()),
        )
        .map_err(mismatch)?;
        entry.rendered_pixels = imaging::count_set(&rendered);
        entry.matcher_pixels = imaging::count_set(&matcher);
        entry.smallest_rendered_region = imaging::smallest_region_pixels(&rendered);
        if imaging::count_set(&aligned) == 0 && entry.rendered_pixels > 0 {
            let raw = imaging::and(&rendered, &matcher)
                .map_err(|e| StageError::internal(e.to_string()))?;
            if imaging::count_set(&raw) > 0 {
                aligned = raw;
                entry.fallback = Some("rendered_and_raw_matcher".into());
            } else {
                aligned = rendered.clone();
                entry.fallback = Some("rendered".into());
            }
        }
        entry.aligned_pixels = imaging::count_set(&aligned);
        let file = format!("part_{k:03}.png");
        aligned.save(out.join(&file)).map_err(|e| {
            StageError::io(format!("cannot write `{}`: {e}", out.join(&file).display()))
        })?;
        entry.file = Some(file);
        let file = format!("reference_{k:03}.png");
        seen.save(out.join(&file)).map_err(|e| {
            StageError::io(format!("cannot write `{}`: {e}", out.join(&file).display()))
        })?;
        entry.reference_pixels = imaging::count_set(&seen);
        entry.reference_file = Some(file);
        entry.shift = [dx, dy];
        Ok(entry)
    }
}

/// Where a part-id image shows any part.
fn object_mask(ids: &DynamicImage, path: &Path) -> Result<Mask, StageError> {
    let luma = match ids {
        DynamicImage::ImageLuma16(_) | DynamicImage::ImageLuma8(_) => ids.to_luma16(),
        _ => {
            return Err(StageError::input(format!(
                "part-id mask `{}` must be a one-channel 8- or 16-bit PNG",
                path.display()
            )));
        }
    };
    Ok(GrayImage::from_fn(luma.width(), luma.height(), |x, y| {
        Luma([if luma.get_pixel(x, y)[0] > 0 { 255 } else { 0 }])
    }))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::stage::Item;
    use std::collections::BTreeMap;
    use std::sync::atomic::AtomicBool;

    /// Runs a stage kind on input paths in a fresh staging folder; returns the staging folder.
    pub fn run_stage<S: StageKind>(
        params: &S::Params,
        inputs: &[(&str, &Path)],
        staging: &Path,
        item: Option<&Item>,
        service: Option<&crate::stage::ServiceHandle>,
    ) -> Result<serde_json::Map<String, serde_json::Value>, StageError> {
        let cancel = AtomicBool::new(false);
        let outputs: BTreeMap<String, ArtifactType> = S::outputs(params)
            .into_iter()
            .map(|p| (p.name, p.ty))
            .collect();
        let inputs = inputs
            .iter()
            .map(|(n, p)| (n.to_string(), p.to_path_buf()))
            .collect();
        let mut ctx = StageContext::new(
            "test",
            item,
            7,
            service,
            &[],
            &cancel,
            inputs,
            outputs,
            staging.to_path_buf(),
        );
        S::run(params, &mut ctx)?;
        Ok(ctx.notes)
    }

    /// A 64x48 view with three parts: a seat (id 1), a back (id 2) and a tiny knob (id 3).
    pub fn write_fixture(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
        let (sel, views, seg) = (
            dir.join("selection.json"),
            dir.join("views"),
            dir.join("segment"),
        );
        std::fs::create_dir_all(views.join("view_0")).unwrap();
        std::fs::create_dir_all(&seg).unwrap();
        std::fs::write(
            &sel,
            r#"{"views": [{"index": 0}], "parts": [{"name": "seat", "view": 0, "pixels": 900}, {"name": "back", "view": 0}, {"name": "knob", "view": 0}, {"name": "hidden", "view": null}]}"#,
        )
        .unwrap();
        let ids = image::ImageBuffer::<Luma<u16>, Vec<u16>>::from_fn(64, 48, |x, y| {
            Luma([if (10..50).contains(&x) && (25..40).contains(&y) {
                1
            } else if (10..50).contains(&x) && (5..25).contains(&y) {
                2
            } else if (55..57).contains(&x) && (5..7).contains(&y) {
                3
            } else {
                0
            }])
        });
        ids.save(views.join("view_0/mask.png")).unwrap();
        // Matcher: the seat shifted by 2 px with a speckle; the back exactly; the knob missed.
        let seat = GrayImage::from_fn(64, 48, |x, y| {
            let inside = (12..52).contains(&x) && (26..41).contains(&y);
            Luma([if inside || (x, y) == (3, 3) { 255 } else { 0 }])
        });
        seat.save(seg.join("part_0.png")).unwrap();
        part_mask(&DynamicImage::ImageLuma16(ids.clone()), 2, Path::new("x"))
            .unwrap()
            .save(seg.join("back.png"))
            .unwrap();
        GrayImage::new(64, 48)
            .save(seg.join("part_002.png"))
            .unwrap();
        (sel, views, seg)
    }

    #[test]
    fn aligns_every_part_and_indexes_them() {
        let dir = tempfile::tempdir().unwrap();
        let (sel, views, seg) = write_fixture(dir.path());
        let staging = dir.path().join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        let notes = run_stage::<MasksAlign>(
            &MasksAlignParams::default(),
            &[("selection", &sel), ("views", &views), ("segment", &seg)],
            &staging,
            None,
            None,
        )
        .unwrap();
        assert_eq!(notes["fallbacks"], 1);
        let index = MasksIndex::read(&staging.join("masks")).unwrap();
        assert_eq!(index.parts.len(), 4);
        let seat = &index.parts[0];
        assert_eq!(
            (seat.rendered_pixels, seat.fallback.as_deref()),
            (600, None)
        );
        let m = image::open(staging.join("masks").join(seat.file.as_ref().unwrap()))
            .unwrap()
            .to_luma8();
        // The shifted seat, eroded by one pixel and cut by the rendered seat:
        // columns 13..50 and rows 27..40, less the corners the median rounds off.
        let bbox = imaging::bounding_box(&m).unwrap();
        assert_eq!((bbox.x, bbox.y, bbox.width, bbox.height), (13, 27, 37, 13));
        let count = imaging::count_set(&m);
        assert!((37 * 13 - 12..=37 * 13).contains(&count), "{count}");
        assert!(!imaging::is_set(&m, 3, 3));
        // As the reference shows it: the seat moved onto the Matcher's, whose
        // whole eroded interior it keeps (columns 13..51, rows 27..40).
        assert_eq!(seat.shift, [2, 1]);
        let seen = image::open(
            staging
                .join("masks")
                .join(seat.reference_file.as_ref().unwrap()),
        )
        .unwrap()
        .to_luma8();
        let bbox = imaging::bounding_box(&seen).unwrap();
        assert_eq!((bbox.x, bbox.y, bbox.width, bbox.height), (13, 27, 38, 13));
        assert_eq!(seat.reference_pixels, imaging::count_set(&seen));
        // The knob the Matcher missed: no shift, the rendered knob itself.
        assert_eq!(
            (index.parts[2].shift, index.parts[2].reference_pixels),
            ([0, 0], 4)
        );
        assert_eq!(index.parts[2].fallback.as_deref(), Some("rendered"));
        assert_eq!(index.parts[2].aligned_pixels, 4);
        assert!(index.parts[3].file.is_none());
    }

    #[test]
    fn the_references_outline_places_a_part_the_matcher_missed() {
        let dir = tempfile::tempdir().unwrap();
        let (sel, views, seg) = write_fixture(dir.path());
        // The reference shows the object 2 right and 1 down on a grey backdrop.
        let ids = image::open(views.join("view_0/mask.png"))
            .unwrap()
            .to_luma16();
        let refs = dir.path().join("refs");
        std::fs::create_dir_all(&refs).unwrap();
        image::RgbImage::from_fn(64, 48, |x, y| {
            let id = (x >= 2 && y >= 1).then(|| ids.get_pixel(x - 2, y - 1)[0]);
            image::Rgb(match id {
                Some(1) => [180, 40, 40],
                Some(2) => [40, 40, 160],
                Some(3) => [20, 20, 20],
                _ => [200, 200, 200],
            })
        })
        .save(refs.join("view_0.png"))
        .unwrap();
        let staging = dir.path().join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        run_stage::<MasksAlign>(
            &MasksAlignParams::default(),
            &[
                ("selection", &sel),
                ("views", &views),
                ("segment", &seg),
                ("references", &refs),
            ],
            &staging,
            None,
            None,
        )
        .unwrap();
        let index = MasksIndex::read(&staging.join("masks")).unwrap();
        // The knob's Matcher mask is empty: only the outline places it.
        let knob = &index.parts[2];
        assert_eq!((knob.shift, knob.reference_pixels), ([2, 1], 4));
        let seen = image::open(staging.join("masks").join(knob.seen_file().unwrap()))
            .unwrap()
            .to_luma8();
        let bbox = imaging::bounding_box(&seen).unwrap();
        assert_eq!((bbox.x, bbox.y, bbox.width, bbox.height), (57, 6, 2, 2));
        // M_ij itself is unchanged: the rendered knob, as without references.
        assert_eq!(
            (knob.fallback.as_deref(), knob.aligned_pixels),
            (Some("rendered"), 4)
        );
        assert_eq!(index.parts[0].shift, [2, 1]);
    }

    #[test]
    fn missing_files_name_what_was_looked_for() {
        let dir = tempfile::tempdir().unwrap();
        let (sel, views, seg) = write_fixture(dir.path());
        std::fs::remove_file(seg.join("back.png")).unwrap();
        let staging = dir.path().join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        let e = run_stage::<MasksAlign>(
            &MasksAlignParams::default(),
            &[("selection", &sel), ("views", &views), ("segment", &seg)],
            &staging,
            None,
            None,
        )
        .unwrap_err();
        assert!(
            e.message.contains("Matcher mask of part `back`") && e.message.contains("`part_1.png`"),
            "{}",
            e.message
        );
    }
}
