//! `references.generate`: one reference image per selected view, from the
//! item's text prompt and the view's normal map (section 3.2).
//!
//! The front view is generated first, conditioned on its normal map; every
//! other view is also conditioned on the front reference, so the views agree.
//! The prompt is the item's prompt plus the positive suffix of `prompts/`,
//! with the negative prompt of `prompts/`; both are params, so editing them
//! reruns the stage. The service is a [`crate::services::diffusion::Diffusion`] backend (`a1111`,
//! `comfyui`) or the labelled offline `synthetic` one, which renders the
//! item's mesh with hidden library materials and also writes the ground
//! truth (the `truth` output) that only evaluation and the synthetic matcher
//! read.

use std::path::{Path, PathBuf};

use image::{DynamicImage, RgbImage};
use serde::Deserialize;
use serde_json::{Value, json};

use crate::services::config::BackendConfig;
use crate::services::{DiffusionRequest, ServiceConfig, ServiceError, codec, synthetic};
use crate::stage::{ArtifactType, ErrorClass, Port, StageContext, StageError, StageKind};
use crate::util::{Rng, derive_seed};

/// The `references.generate` stage kind.
pub struct ReferencesGenerate;

crate::stage_params! {
    /// Params of `references.generate`.
    pub struct ReferencesParams {
        /// The item field holding the text prompt.
        pub prompt_field: String = "prompt".into(),
        /// Appended to the item's prompt (default: `prompts/reference_positive.txt`).
        pub positive_suffix: String = DEFAULT_POSITIVE.trim_end().into(),
        /// The negative prompt (default: `prompts/reference_negative.txt`).
        pub negative_prompt: String = DEFAULT_NEGATIVE.trim().into(),
        /// Send each view's depth map as an extra condition (the service must
        /// configure a depth unit or a template using `{{depth_image}}`).
        pub depth: bool = false,
    }
}

/// The shipped positive prompt suffix.
const DEFAULT_POSITIVE: &str = include_str!("../../prompts/reference_positive.txt");
/// The shipped negative prompt.
const DEFAULT_NEGATIVE: &str = include_str!("../../prompts/reference_negative.txt");

/// The index file written next to the reference images.
pub const INDEX: &str = "references.json";

impl StageKind for ReferencesGenerate {
    type Params = ReferencesParams;

    const KIND: &'static str = "references.generate";
    const VERSION: u32 = 6;
    const DOC: &'static str = "Generates one reference image per selected view with a diffusion service: the front view from the item's prompt and its normal map, the other views also conditioned on the front reference. The `synthetic` service renders the mesh with hidden library materials instead and writes the ground truth to `truth`.";
    const SERVICE: Option<&'static str> = Some("diffusion");

    fn inputs(_params: &ReferencesParams) -> Option<Vec<Port>> {
        Some(vec![
            Port::new(
                "selection",
                ArtifactType::Json,
                "the `selection` of `views.select`",
            ),
            Port::new(
                "views",
                ArtifactType::Images,
                "the view images of `views.select` (normal, depth, mask, white)",
            ),
            Port::new(
                "mesh",
                ArtifactType::Mesh,
                "the mesh (needed by the `synthetic` service only)",
            )
            .optional(),
        ])
    }

    /// Only the `synthetic` backend renders library materials.
    fn reads_library(_: &ReferencesParams, service: Option<&ServiceConfig>) -> bool {
        service.is_some_and(|s| matches!(s.backend, BackendConfig::Synthetic(_)))
    }

    fn outputs(_params: &ReferencesParams) -> Vec<Port> {
        vec![
            Port::new(
                "references",
                ArtifactType::Images,
                "one PNG per selected view and `references.json`",
            ),
            Port::new(
                "truth",
                ArtifactType::Json,
                "the synthetic ground truth (`null` for real services); for evaluation only",
            ),
        ]
    }

    fn item_fields(params: &ReferencesParams) -> Vec<String> {
        vec![params.prompt_field.clone(), "part_categories".into()]
    }

    fn run(params: &ReferencesParams, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let item = ctx.item()?;
        let config = service_config(ctx)?;
        let views = SelectedViews::read(ctx.input("selection")?, ctx.input("views")?)?;
        let prompt = item.field_text(&params.prompt_field).ok_or_else(|| {
            StageError::input(format!(
                "item `{}` has no `{}` field (the text prompt)",
                item.id, params.prompt_field
            ))
        })?;
        let prompt = format!("{prompt}{}", params.positive_suffix);
        let out_dir = ctx.output("references")?;
        let truth = match &config.backend {
            BackendConfig::Synthetic(synthetic_config) => {
                let truth = synthesize(ctx, &views, synthetic_config, &out_dir, &prompt, params)?;
                serde_json::to_value(truth).map_err(|e| {
                    StageError::internal(format!("cannot encode the ground truth: {e}"))
                })?
            }
            _ => {
                let backend = crate::services::connect_diffusion(&config).map_err(service_error)?;
                let mut index = Vec::new();
                let mut front: Option<RgbImage> = None;
                for view in &views.views {
                    ctx.check_cancelled()?;
                    let request = DiffusionRequest {
                        prompt: prompt.clone(),
                        negative_prompt: params.negative_prompt.clone(),
                        seed: seed_of(ctx, view.index),
                        normal: views.image(view.index, ViewImage::Normal)?.to_rgb8(),
                        depth: if params.depth {
                            Some(views.image(view.index, ViewImage::Depth)?.to_luma8())
                        } else {
                            None
                        },
                        front_reference: front.clone(),
                    };
                    let output = backend
                        .generate(&request)
                        .map_err(|e| service_error(e).context(&format!("view {}", view.index)))?;
                    let file = reference_file(view.index);
                    write_png(&out_dir.join(&file), &codec::rgb_png(&output.image))?;
                    index.push(json!({
                        "view": view.index,
                        "file": file,
                        "front": front.is_none(),
                        "seed": request.wire_seed(),
                        "info": output.info,
                    }));
                    front.get_or_insert(output.image);
                    ctx.usage.calls += 1;
                }
                write_json(
                    &out_dir.join(INDEX),
                    &json!({
                        "backend": config.protocol(),
                        "synthetic": false,
                        "prompt": prompt,
                        "negative_prompt": params.negative_prompt,
                        "views": index,
                    }),
                )?;
                Value::Null
            }
        };
        write_json(&ctx.output("truth")?, &truth)?;
        ctx.note("backend", config.protocol());
        if config.is_offline() {
            ctx.note("synthetic", true);
        }
        Ok(())
    }
}

/// The seed of view `view` of the item: every view and item draws its own stream.
fn seed_of(ctx: &StageContext<'_>, view: usize) -> u64 {
    derive_seed(&[
        &ctx.seed.to_le_bytes(),
        ctx.item_id().as_bytes(),
        b"references",
        &(view as u64).to_le_bytes(),
    ])
}

/// The `synthetic` backend: renders every selected view with hidden
/// materials and writes the references; returns the ground truth.
fn synthesize(
    ctx: &StageContext<'_>,
    views: &SelectedViews,
    config: &crate::services::config::SyntheticConfig,
    out_dir: &Path,
    prompt: &str,
    params: &ReferencesParams,
) -> Result<synthetic::GroundTruth, StageError> {
    use crate::geometry::{Bvh, Camera};
    use synthetic::diffusion;

    let item = ctx.item()?;
    let mesh_path = ctx.input_opt("mesh").ok_or_else(|| {
        StageError::input(format!(
            "item `{}`: the synthetic diffusion backend renders the mesh; wire `mesh = \"load.mesh\"`",
            item.id
        ))
    })?;
    let mesh = crate::geometry::meshfile::read_mesh_file(mesh_path)
        .map_err(|e| StageError::input(format!("item `{}`: {e}", item.id)))?;
    let mut library = crate::material::library::Library::embedded()
        .map_err(|e| StageError::internal(format!("the embedded material library: {e}")))?;
    for dir in ctx.material_dirs {
        library = crate::material::library::Library::with_user_dir_onto(library, dir)
            .map_err(|e| StageError::input(e.to_string()))?;
    }
    tracing::info!(item = %item.id, "references from the synthetic backend (offline renders, not a diffusion model)");
    let bvh = Bvh::new(&mesh);
    let mut rng = Rng::new(derive_seed(&[
        &ctx.seed.to_le_bytes(),
        item.id.as_bytes(),
        b"references",
        b"materials",
    ]));
    let materials = diffusion::choose_materials(
        &mesh,
        &library,
        item.fields
            .get("part_categories")
            .and_then(Value::as_object),
        &mut rng,
    )
    .map_err(|e| StageError::input(format!("item `{}`: {e}", item.id)))?;
    let mut index = Vec::new();
    let mut truths = Vec::new();
    for view in &views.views {
        ctx.check_cancelled()?;
        let camera = Camera {
            eye: view.eye.into(),
            target: view.target.into(),
            up: view.up.into(),
            fov_y_deg: view.fov,
            width: view.width,
            height: view.height,
        };
        let seed = seed_of(ctx, view.index);
        let (image, truth) = diffusion::generate(
            &mesh,
            &bvh,
            &materials,
            &camera,
            view.index,
            config,
            &mut Rng::new(seed),
        );
        let file = reference_file(view.index);
        write_png(&out_dir.join(&file), &codec::rgb_png(&image))?;
        index.push(
            json!({ "view": view.index, "file": file, "front": index.is_empty(), "seed": seed }),
        );
        truths.push(truth);
    }
    write_json(
        &out_dir.join(INDEX),
        &json!({
            "backend": synthetic::LABEL,
            "synthetic": true,
            "note": "synthetic references: renders with hidden library materials, not a diffusion model",
            "prompt": prompt,
            "negative_prompt": params.negative_prompt,
            "views": index,
        }),
    )?;
    Ok(synthetic::GroundTruth {
        backend: synthetic::LABEL.into(),
        parts: materials.into_iter().map(|m| m.truth).collect(),
        views: truths,
    })
}

/// The parsed table of the stage's service.
pub(crate) fn service_config(ctx: &StageContext<'_>) -> Result<ServiceConfig, StageError> {
    let handle = ctx
        .service
        .ok_or_else(|| StageError::internal(format!("stage `{}` has no service", ctx.stage)))?;
    match &handle.parsed {
        Some(parsed) => Ok(parsed.clone()),
        None => ServiceConfig::from_json(&handle.name, &handle.config, Path::new("."))
            .map_err(|e| StageError::input(e.to_string())),
    }
}

/// A service failure as a stage error of class `service`.
pub(crate) fn service_error(err: ServiceError) -> StageError {
    let class = match err {
        ServiceError::Io { .. } => ErrorClass::Io,
        ServiceError::Command { .. } => ErrorClass::Command,
        _ => ErrorClass::Service,
    };
    StageError::new(class, err.to_string())
}

trait Context {
    fn context(self, what: &str) -> Self;
}

impl Context for StageError {
    fn context(mut self, what: &str) -> Self {
        self.message = format!("{what}: {}", self.message);
        self
    }
}

/// The file name of view `index`'s reference.
pub(crate) fn reference_file(index: usize) -> String {
    format!("view_{index}.png")
}

pub(crate) fn write_png(path: &Path, png: &[u8]) -> Result<(), StageError> {
    std::fs::write(path, png)
        .map_err(|e| StageError::io(format!("cannot write `{}`: {e}", path.display())))
}

pub(crate) fn write_json(path: &Path, value: &Value) -> Result<(), StageError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| StageError::internal(format!("cannot encode `{}`: {e}", path.display())))?;
    std::fs::write(path, text)
        .map_err(|e| StageError::io(format!("cannot write `{}`: {e}", path.display())))
}

/// The images `views.select` renders per selected view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ViewImage {
    /// 16-bit part ids (0 background, part k is k + 1).
    Mask,
    Depth,
    /// The ControlNet normal map.
    Normal,
    /// The white-material render (Matcher's in-context example).
    White,
}

impl ViewImage {
    fn name(self) -> &'static str {
        match self {
            Self::Mask => "mask",
            Self::Depth => "depth",
            Self::Normal => "normal",
            Self::White => "white",
        }
    }
}

/// One selected view of the `selection` document.
#[derive(Debug, Clone, Deserialize)]
pub(crate) struct SelectedView {
    pub index: usize,
    pub eye: [f32; 3],
    pub target: [f32; 3],
    #[serde(default = "y_up")]
    pub up: [f32; 3],
    pub fov: f32,
    pub width: u32,
    pub height: u32,
}

fn y_up() -> [f32; 3] {
    [0.0, 1.0, 0.0]
}

/// One part of the `selection` document.
#[derive(Debug, Clone, Deserialize)]
pub(crate) struct SelectedPart {
    pub index: usize,
    pub name: String,
    /// Its id in the view masks.
    pub mask_id: u16,
    /// Its assigned view, if visible.
    pub view: Option<usize>,
}

#[derive(Debug, Deserialize)]
struct SelectionDoc {
    views: Vec<SelectedView>,
    parts: Vec<SelectedPart>,
}

/// What these stages read of `views.select`'s outputs.
#[derive(Debug)]
pub(crate) struct SelectedViews {
    /// The selected views, front first.
    pub views: Vec<SelectedView>,
    pub parts: Vec<SelectedPart>,
    dir: PathBuf,
}

impl SelectedViews {
    pub fn read(selection: &Path, images: &Path) -> Result<Self, StageError> {
        let text = std::fs::read_to_string(selection)
            .map_err(|e| StageError::io(format!("cannot read `{}`: {e}", selection.display())))?;
        let doc: SelectionDoc = serde_json::from_str(&text).map_err(|e| {
            StageError::input(format!(
                "`{}` is not a `views.select` selection: {e}",
                selection.display()
            ))
        })?;
        if doc.views.is_empty() {
            return Err(StageError::input(format!(
                "`{}` selects no views",
                selection.display()
            )));
        }
        Ok(Self {
            views: doc.views,
            parts: doc.parts,
            dir: images.to_path_buf(),
        })
    }

    /// The path of one image of view `index`: `views.select` writes
    /// `view-NN_{kind}.png`; the other layouts in use are accepted too
    /// (`view_{v}/{kind}.png`, `view_{v}_{kind}.png`, `{v}/{kind}.png`,
    /// `{v}_{kind}.png`, `{kind}_{v}.png`, `v` plain or zero-padded).
    pub fn path(&self, index: usize, kind: ViewImage) -> Result<PathBuf, StageError> {
        let k = kind.name();
        let mut candidates = vec![format!("view-{index:02}_{k}.png")];
        for v in [index.to_string(), format!("{index:02}")] {
            candidates.extend([
                format!("view_{v}/{k}.png"),
                format!("view_{v}_{k}.png"),
                format!("{v}/{k}.png"),
                format!("{v}_{k}.png"),
                format!("{k}_{v}.png"),
            ]);
        }
        candidates
            .iter()
            .map(|c| self.dir.join(c))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                StageError::input(format!(
                    "`{}` has no {k} image of view {index} (looked for `{}`)",
                    self.dir.display(),
                    candidates[..6].join("`, `")
                ))
            })
    }

    /// One image of view `index`, decoded.
    pub fn image(&self, index: usize, kind: ViewImage) -> Result<DynamicImage, StageError> {
        let path = self.path(index, kind)?;
        let bytes = std::fs::read(&path)
            .map_err(|e| StageError::io(format!("cannot read `{}`: {e}", path.display())))?;
        image::load_from_memory(&bytes)
            .map_err(|e| StageError::input(format!("`{}` is not an image: {e}", path.display())))
    }
}

/// Reads a `references` folder back: view index -> image.
pub(crate) fn read_reference(dir: &Path, index: usize) -> Result<RgbImage, StageError> {
    let path = dir.join(reference_file(index));
    let bytes = std::fs::read(&path)
        .map_err(|e| StageError::io(format!("cannot read `{}`: {e}", path.display())))?;
    image::load_from_memory(&bytes)
        .map(|i| i.to_rgb8())
        .map_err(|e| StageError::input(format!("`{}` is not an image: {e}", path.display())))
}

/// The synthetic ground truth written by this stage, if any.
pub(crate) fn read_truth(path: &Path) -> Result<Option<synthetic::GroundTruth>, StageError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| StageError::io(format!("cannot read `{}`: {e}", path.display())))?;
    let value: Value = serde_json::from_str(&text)
        .map_err(|e| StageError::input(format!("`{}` is not JSON: {e}", path.display())))?;
    if value.is_null() {
        return Ok(None);
    }
    serde_json::from_value(value).map(Some).map_err(|e| {
        StageError::input(format!(
            "`{}` is not a synthetic ground truth: {e}",
            path.display()
        ))
    })
}

/// A hand-made `views.select` output and a stage context over it, for the
/// tests of this stage and of `masks.segment`.
#[cfg(test)]
pub(crate) mod fixture {
    use std::collections::BTreeMap;
    use std::path::{Path, PathBuf};
    use std::sync::atomic::AtomicBool;

    use image::{ImageBuffer, Luma, Rgb, RgbImage};
    use serde_json::json;

    use crate::services::ServiceConfig;
    use crate::stage::{ArtifactType, Item, ServiceHandle, StageContext};

    /// Two selected views (8 front, then 11) of a 64x64 object with two parts:
    /// `seat` (id 1, left half of a disk) and `legs` (id 2, right half).
    pub fn views(dir: &Path) -> (PathBuf, PathBuf) {
        let selection = dir.join("selection.json");
        let camera = |index: usize| {
            json!({"index": index, "elevation": 45.0, "azimuth": 0.0, "eye": [0.0, 1.0, 2.5],
                   "target": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 40.0, "width": 64, "height": 64})
        };
        std::fs::write(
            &selection,
            json!({
                "views": [camera(8), camera(11)],
                "parts": [
                    {"index": 0, "mask_id": 1, "name": "seat", "view": 8, "pixels": 900, "coverage": "ok"},
                    {"index": 1, "mask_id": 2, "name": "legs", "view": 11, "pixels": 900, "coverage": "ok"},
                ],
            })
            .to_string(),
        )
        .unwrap();
        let images = dir.join("views");
        std::fs::create_dir_all(&images).unwrap();
        for view in [8usize, 11] {
            let ids: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(64, 64, |x, y| {
                let inside = (x as f64 - 32.0).powi(2) + (y as f64 - 32.0).powi(2) < 400.0;
                Luma([if !inside {
                    0
                } else if x < 32 {
                    1
                } else {
                    2
                }])
            });
            let normal = RgbImage::from_fn(64, 64, |x, y| {
                Rgb([(x * 4) as u8, (y * 4) as u8, 255 - view as u8])
            });
            let white = RgbImage::from_fn(64, 64, |x, _| Rgb([200 + (x / 2) as u8; 3]));
            let depth = image::GrayImage::from_fn(64, 64, |x, _| Luma([x as u8]));
            let path = |kind: &str| images.join(format!("view-{view:02}_{kind}.png"));
            ids.save(path("mask")).unwrap();
            normal.save(path("normal")).unwrap();
            white.save(path("white")).unwrap();
            depth.save(path("depth")).unwrap();
        }
        (selection, images)
    }

    pub fn item() -> Item {
        let mut fields = serde_json::Map::new();
        fields.insert("id".into(), json!("chair"));
        fields.insert("prompt".into(), json!("a walnut chair"));
        Item {
            id: "chair".into(),
            fields,
            root: PathBuf::from("."),
            allow_outside_root: false,
        }
    }

    pub fn handle(name: &str, table: serde_json::Value) -> ServiceHandle {
        let parsed = ServiceConfig::from_json(name, &table, Path::new(".")).unwrap();
        ServiceHandle::new(name, table).with_parsed(parsed)
    }

    /// Everything a context borrows, owned in one place.
    pub struct Owned {
        pub item: Item,
        pub handle: ServiceHandle,
        pub cancel: AtomicBool,
        pub staging: PathBuf,
    }

    impl Owned {
        pub fn context(
            &self,
            inputs: BTreeMap<String, PathBuf>,
            outputs: &[(&str, ArtifactType)],
        ) -> StageContext<'_> {
            std::fs::create_dir_all(&self.staging).unwrap();
            StageContext::new(
                "stage",
                Some(&self.item),
                7,
                Some(&self.handle),
                &[],
                &self.cancel,
                inputs,
                outputs.iter().map(|(n, t)| (n.to_string(), *t)).collect(),
                self.staging.clone(),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::services::loopback::{decode_b64_png, fake_a1111};
    use crate::stage::ArtifactType;
    use std::collections::BTreeMap;
    use std::sync::atomic::AtomicBool;

    fn run_with(
        table: Value,
        params: &ReferencesParams,
    ) -> (tempfile::TempDir, Result<(), StageError>) {
        let dir = tempfile::tempdir().unwrap();
        let (selection, views) = fixture::views(dir.path());
        let owned = fixture::Owned {
            item: fixture::item(),
            handle: fixture::handle("diffusion", table),
            cancel: AtomicBool::new(false),
            staging: dir.path().join("staging"),
        };
        let inputs = BTreeMap::from([
            ("selection".to_string(), selection),
            ("views".to_string(), views),
        ]);
        let mut ctx = owned.context(
            inputs,
            &[
                ("references", ArtifactType::Images),
                ("truth", ArtifactType::Json),
            ],
        );
        let result = ReferencesGenerate::run(params, &mut ctx);
        (dir, result)
    }

    #[test]
    fn generates_the_front_view_first_then_the_others_with_its_reference() {
        let server = fake_a1111();
        let table =
            json!({"protocol": "a1111", "url": server.url(), "checkpoint": "sd15.safetensors"});
        let (dir, result) = run_with(table, &ReferencesParams::default());
        result.unwrap();
        let sent = server.requests_to("/sdapi/v1/txt2img");
        assert_eq!(sent.len(), 2);
        let (front, other) = (sent[0].json(), sent[1].json());
        assert!(
            front["prompt"]
                .as_str()
                .unwrap()
                .starts_with("a walnut chair, product photograph")
        );
        assert!(
            front["negative_prompt"]
                .as_str()
                .unwrap()
                .starts_with("blurry")
        );
        assert_ne!(front["seed"], other["seed"], "each view has its own seed");
        let units = |b: &Value| {
            b["alwayson_scripts"]["controlnet"]["args"]
                .as_array()
                .unwrap()
                .clone()
        };
        assert_eq!(units(&front).len(), 1);
        assert_eq!(units(&other).len(), 2);
        // The normal unit carries the view's own normal map.
        let normal = decode_b64_png(units(&other)[0]["image"].as_str().unwrap()).to_rgb8();
        assert_eq!(normal.get_pixel(0, 0).0[2], 255 - 11);
        // The reference unit carries the front reference as generated.
        let staging = dir.path().join("staging");
        let front_png = image::open(staging.join("references").join("view_8.png"))
            .unwrap()
            .to_rgb8();
        assert_eq!(
            decode_b64_png(units(&other)[1]["image"].as_str().unwrap()).to_rgb8(),
            front_png
        );
        let index: Value = serde_json::from_str(
            &std::fs::read_to_string(staging.join("references").join(INDEX)).unwrap(),
        )
        .unwrap();
        assert_eq!(index["backend"], "a1111");
        assert_eq!(index["views"][0]["front"], true);
        assert_eq!(index["views"][1]["view"], 11);
        assert_eq!(
            std::fs::read_to_string(staging.join("truth")).unwrap(),
            "null"
        );
    }

    #[test]
    fn a_failing_service_names_the_view_and_the_service() {
        let server = fake_a1111();
        server.inject_at(
            "/sdapi/v1/txt2img",
            [crate::services::loopback::Fault::Cue("wrong-size".into())],
        );
        let table = json!({"protocol": "a1111", "url": server.url()});
        let (_dir, result) = run_with(table, &ReferencesParams::default());
        let err = result.unwrap_err();
        assert_eq!(err.class, ErrorClass::Service);
        assert_eq!(
            err.message,
            "view 8: service `diffusion`: `images[0]` is 56x64, expected 64x64"
        );
    }

    #[test]
    fn depth_is_sent_only_when_asked() {
        let server = fake_a1111();
        let table = json!({"protocol": "a1111", "url": server.url(), "depth": {}});
        let params = ReferencesParams {
            depth: true,
            ..Default::default()
        };
        let (_dir, result) = run_with(table, &params);
        result.unwrap();
        let front = server.requests_to("/sdapi/v1/txt2img")[0].json();
        let units = front["alwayson_scripts"]["controlnet"]["args"]
            .as_array()
            .unwrap();
        assert_eq!(units.len(), 2, "normal + depth on the front view");
        assert_eq!(units[1]["model"], "control_v11f1p_sd15_depth");
    }

    #[test]
    fn missing_view_images_and_prompts_are_input_errors() {
        let dir = tempfile::tempdir().unwrap();
        let (selection, images) = fixture::views(dir.path());
        std::fs::remove_file(images.join("view-11_normal.png")).unwrap();
        let views = SelectedViews::read(&selection, &images).unwrap();
        let err = views.image(11, ViewImage::Normal).unwrap_err();
        assert_eq!(err.class, ErrorClass::Input);
        assert!(
            err.message.contains("no normal image of view 11"),
            "{}",
            err.message
        );
        assert!(views.image(8, ViewImage::Normal).is_ok());

        let server = fake_a1111();
        let params = ReferencesParams {
            prompt_field: "caption".into(),
            ..Default::default()
        };
        let (_dir, result) = run_with(json!({"protocol": "a1111", "url": server.url()}), &params);
        let err = result.unwrap_err();
        assert_eq!(
            err.message,
            "item `chair` has no `caption` field (the text prompt)"
        );
        assert!(server.requests().is_empty());
    }
}
