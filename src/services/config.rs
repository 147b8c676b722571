//! The typed `[services.NAME]` tables of a workflow.
//!
//! A table names its `protocol`, which selects the backend and the fields it
//! accepts; every field has a documented default, so `--service NAME=PROTOCOL`
//! (a table holding only `protocol`) is always a complete configuration. The
//! transport fields shared by the network protocols (timeouts, retries,
//! concurrency) are split off before the protocol's own fields are read, so
//! both halves keep `deny_unknown_fields`.
//!
//! [`ServiceConfig::identity`] is what goes into cache keys: everything that
//! changes a result (protocol, model and checkpoint names, request parameters,
//! template digests, an endpoint *class*), never a secret, never a raw URL.

use std::path::{Path, PathBuf};

use reqwest::Url;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::imaging::graphcut::GraphcutParams;
use crate::util::sha256_hex;

/// The default ComfyUI graph for the front view (API format), shipped in
/// `prompts/` and embedded so the binary works from any folder.
pub const DEFAULT_COMFYUI_TEMPLATE: &str = include_str!("../../prompts/comfyui_controlnet.json");

/// The default ComfyUI graph for the other views: the front template plus a
/// second ControlNet (shuffle) that carries the front reference.
pub const DEFAULT_COMFYUI_REFERENCE_TEMPLATE: &str =
    include_str!("../../prompts/comfyui_controlnet_reference.json");

/// The default ComfyUI graph for the other views on a server with
/// `ReferenceOnlySimple` (comfyanonymous/ComfyUI_experiments): the front
/// reference steers the self-attention, as A1111's `reference_only` does.
pub const DEFAULT_COMFYUI_REFERENCE_ONLY_TEMPLATE: &str =
    include_str!("../../prompts/comfyui_reference_only.json");

/// A configuration problem in one `[services.NAME]` table.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The table does not deserialise (missing `protocol`, unknown field, wrong type).
    #[error("service `{service}`: {message}")]
    Invalid { service: String, message: String },
    /// A field has a value outside what the protocol accepts.
    #[error("service `{service}`: field `{field}` {expected}")]
    BadValue {
        service: String,
        field: &'static str,
        expected: String,
    },
    /// A template or other file named by the table cannot be read.
    #[error("service `{service}`: cannot read `{}`: {source}", path.display())]
    Read {
        service: String,
        path: PathBuf,
        source: std::io::Error,
    },
    /// A stage uses a service whose protocol cannot play the stage's role.
    #[error(
        "service `{service}` uses protocol `{protocol}`, which cannot act as {role}; use one of {}",
        role.protocols().join(", ")
    )]
    WrongRole {
        service: String,
        protocol: &'static str,
        role: ServiceRole,
    },
}

/// What a service does for the pipeline; each stage that calls a service needs one role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ServiceRole {
    /// Text-to-image with ControlNet conditions (`references.generate`).
    Diffusion,
    /// In-context segmentation, Matcher-style (`masks.segment`).
    Matcher,
    /// A multimodal chat model (`agent.classify`).
    Agent,
}

impl ServiceRole {
    /// The protocols that can play this role.
    pub fn protocols(self) -> &'static [&'static str] {
        match self {
            Self::Diffusion => &["a1111", "comfyui", "synthetic"],
            Self::Matcher => &["http", "command", "graphcut", "synthetic"],
            Self::Agent => &["openai-chat", "mock"],
        }
    }
}

impl std::fmt::Display for ServiceRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Diffusion => "a diffusion service",
            Self::Matcher => "a matcher service",
            Self::Agent => "an agent service",
        })
    }
}

/// One parsed and checked `[services.NAME]` table.
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceConfig {
    /// The table's name (`diffusion` in `[services.diffusion]`).
    pub name: String,
    /// The protocol and its own fields.
    pub backend: BackendConfig,
    /// Timeouts, retries and the concurrency limit.
    pub transport: Transport,
}

/// The protocol-specific half of a service table, selected by `protocol`.
#[derive(Debug, Clone, PartialEq)]
pub enum BackendConfig {
    /// An OpenAI-compatible chat completions endpoint (OpenAI, vLLM, Ollama, LM Studio).
    OpenaiChat(OpenAiChatConfig),
    /// The offline material agent.
    Mock(MockAgentConfig),
    /// Stable Diffusion web UI (AUTOMATIC1111) with the ControlNet extension.
    A1111(A1111Config),
    /// ComfyUI, driven by an API-format graph template.
    Comfyui(ComfyUiConfig),
    /// A matcher behind the small JSON-over-HTTP protocol of `docs/services.md`.
    Http(HttpMatcherConfig),
    /// A matcher run as a local program with file arguments.
    Command(CommandMatcherConfig),
    /// The offline diffusion or matcher backend built from the ground truth.
    Synthetic(SyntheticConfig),
    /// The built-in model-free matcher: the registered rendered mask refined
    /// by a colour-model graph cut on the reference ([`crate::imaging::graphcut`]).
    Graphcut(GraphcutParams),
}

/// Timeouts, retries and concurrency shared by the network protocols.
///
/// Offline protocols (`mock`, `synthetic`, `command`, `graphcut`) accept only
/// `max_concurrency`; `command` has its own `timeout_s`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Transport {
    /// The most calls in flight at once to this service, across all items and
    /// threads of a run. Defaults: 4 for `openai-chat`, 1 for the local GPU
    /// servers and matchers (they queue anyway), the number of CPUs for the
    /// offline backends.
    pub max_concurrency: usize,
    /// Seconds to wait for a TCP/TLS connection (default 10).
    pub connect_timeout_s: f64,
    /// Seconds one request may take, response body included (default 300;
    /// 1800 for `a1111`, whose txt2img answers only when the image is done and
    /// is never sent twice once it reached the server).
    pub request_timeout_s: f64,
    /// Retries after the first attempt on transient failures (default 4).
    pub max_retries: u32,
    /// The first backoff delay in milliseconds; it doubles per retry, with
    /// jitter (default 500).
    pub retry_base_delay_ms: u64,
    /// The largest backoff delay in milliseconds, before jitter (default 30000).
    pub retry_max_delay_ms: u64,
    /// The longest `Retry-After` the client will honour, in seconds; a server
    /// asking for more fails the call at once (default 120).
    pub max_retry_after_s: f64,
}

/// The transport fields as written; `None` takes the protocol's default.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTransport {
    max_concurrency: Option<usize>,
    connect_timeout_s: Option<f64>,
    request_timeout_s: Option<f64>,
    max_retries: Option<u32>,
    retry_base_delay_ms: Option<u64>,
    retry_max_delay_ms: Option<u64>,
    max_retry_after_s: Option<f64>,
}

/// The names of [`Transport`]'s fields, split off a table before the protocol's
/// own fields are deserialised.
const TRANSPORT_FIELDS: [&str; 7] = [
    "max_concurrency",
    "connect_timeout_s",
    "request_timeout_s",
    "max_retries",
    "retry_base_delay_ms",
    "retry_max_delay_ms",
    "max_retry_after_s",
];

/// `openai-chat`: `POST {url}/chat/completions`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenAiChatConfig {
    /// The API base, up to and including `/v1` (default `https://api.openai.com/v1`;
    /// Ollama `http://127.0.0.1:11434/v1`, LM Studio `http://127.0.0.1:1234/v1`,
    /// vLLM `http://127.0.0.1:8000/v1`).
    #[serde(default = "defaults::openai_url")]
    pub url: String,
    /// The model name sent as `model` (default `gpt-4o`).
    #[serde(default = "defaults::openai_model")]
    pub model: String,
    /// The environment variable holding the API key, read at call time. Defaults
    /// to `OPENAI_API_KEY` when `url` is OpenAI's, and to none (no
    /// `Authorization` header) otherwise; `""` also means none.
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// Sampling temperature; not sent when absent (the server's default).
    #[serde(default)]
    pub temperature: Option<f64>,
    /// `max_tokens` for the completion; not sent when absent.
    #[serde(default)]
    pub max_tokens: Option<u32>,
    /// Send the request's seed as `seed`, for servers that honour it (default true).
    #[serde(default = "defaults::yes")]
    pub send_seed: bool,
    /// Ask for structured output (`response_format` with a JSON schema) when the
    /// caller supplies a schema (default true).
    #[serde(default = "defaults::yes")]
    pub structured_output: bool,
    /// The `detail` of image parts (`low`, `high`, `auto`); not sent when absent.
    #[serde(default)]
    pub image_detail: Option<String>,
    /// Extra top-level fields merged into every request body (vendor options).
    #[serde(default)]
    pub extra_body: serde_json::Map<String, Value>,
    /// Cost in US dollars per 1000 prompt tokens, for usage accounting.
    #[serde(default)]
    pub cost_per_1k_prompt_tokens: Option<f64>,
    /// Cost in US dollars per 1000 completion tokens, for usage accounting.
    #[serde(default)]
    pub cost_per_1k_completion_tokens: Option<f64>,
}

/// How the offline material agent ranks categories.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum MockMode {
    /// The ground-truth category first (needs the synthetic ground truth);
    /// measures the later stages with a perfect agent.
    Oracle,
    /// Ranked from colour and texture statistics of the masked reference,
    /// without the ground truth.
    Heuristic,
}

/// `mock`: the offline material agent.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MockAgentConfig {
    /// `oracle` or `heuristic` (default `heuristic`, which needs no ground truth).
    #[serde(default = "defaults::mock_mode")]
    pub mode: MockMode,
    /// How many categories the answer names, most likely first (0: all of
    /// them). A real agent names the few plausible ones (the paper's prompt
    /// asks for "all plausible" categories, typically one to three), so the
    /// default is 3; an answer listing every category would let eq. 1 pick a
    /// far-ranked category whose exemplars happen to fit.
    #[serde(default = "defaults::mock_answer_len")]
    pub answer_len: usize,
}

/// One ControlNet unit as configured; absent fields take the unit's defaults.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlNetUnitFields {
    /// The preprocessor (`none` when the condition image is already a normal/depth map).
    pub module: Option<String>,
    /// The ControlNet model name as the server lists it (`None` for `reference_only`).
    pub model: Option<String>,
    /// Condition weight.
    pub weight: Option<f64>,
    /// `Just Resize`, `Crop and Resize` or `Resize and Fill`.
    pub resize_mode: Option<String>,
    /// `Balanced`, `My prompt is more important` or `ControlNet is more important`.
    pub control_mode: Option<String>,
    /// Fraction of the sampling steps where the condition starts.
    pub guidance_start: Option<f64>,
    /// Fraction of the sampling steps where the condition ends.
    pub guidance_end: Option<f64>,
    /// Let the extension pick the preprocessor resolution.
    pub pixel_perfect: Option<bool>,
}

/// A resolved ControlNet unit, as sent in `alwayson_scripts.controlnet.args`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControlNetUnit {
    pub module: String,
    pub model: String,
    pub weight: f64,
    pub resize_mode: String,
    pub control_mode: String,
    pub guidance_start: f64,
    pub guidance_end: f64,
    pub pixel_perfect: bool,
}

impl ControlNetUnit {
    /// The normal-map unit: the rendered normal map is the condition itself,
    /// so no preprocessor runs (section 3.2 conditions on normal maps).
    pub fn normal_default() -> Self {
        Self {
            module: "none".into(),
            model: "control_v11p_sd15_normalbae".into(),
            weight: 1.0,
            resize_mode: "Crop and Resize".into(),
            control_mode: "Balanced".into(),
            guidance_start: 0.0,
            guidance_end: 1.0,
            pixel_perfect: false,
        }
    }

    /// The front-reference unit for the other views (`reference_only` needs no model).
    pub fn reference_default() -> Self {
        Self {
            module: "reference_only".into(),
            model: "None".into(),
            weight: 0.8,
            ..Self::normal_default()
        }
    }

    /// The depth unit, used only when configured.
    pub fn depth_default() -> Self {
        Self {
            model: "control_v11f1p_sd15_depth".into(),
            weight: 0.6,
            ..Self::normal_default()
        }
    }

    fn with(mut self, fields: &ControlNetUnitFields) -> Self {
        let f = fields.clone();
        self.module = f.module.unwrap_or(self.module);
        self.model = f.model.unwrap_or(self.model);
        self.weight = f.weight.unwrap_or(self.weight);
        self.resize_mode = f.resize_mode.unwrap_or(self.resize_mode);
        self.control_mode = f.control_mode.unwrap_or(self.control_mode);
        self.guidance_start = f.guidance_start.unwrap_or(self.guidance_start);
        self.guidance_end = f.guidance_end.unwrap_or(self.guidance_end);
        self.pixel_perfect = f.pixel_perfect.unwrap_or(self.pixel_perfect);
        self
    }
}

/// `a1111`: `POST {url}/sdapi/v1/txt2img` with ControlNet units.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct A1111Config {
    /// The web UI, started with `--api` (default `http://127.0.0.1:7860`).
    #[serde(default = "defaults::a1111_url")]
    pub url: String,
    /// Environment variable with a bearer token, for a server behind an
    /// authenticating proxy; none by default.
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// Environment variable holding `user:password` for a web UI started with
    /// `--api-auth` (HTTP Basic); none by default. Not with `api_key_env`.
    #[serde(default)]
    pub basic_auth_env: Option<String>,
    /// The checkpoint, sent as `override_settings.sd_model_checkpoint` and
    /// checked against `GET /sdapi/v1/sd-models` before the first call (the
    /// web UI silently uses its loaded model for a name it does not know), and
    /// against each answer's `info`. The server's loaded model when absent
    /// (then it is not in the cache key, so name it for reproducible caches).
    #[serde(default)]
    pub checkpoint: Option<String>,
    /// `sampler_name` (default `Euler a`).
    #[serde(default = "defaults::a1111_sampler")]
    pub sampler_name: String,
    /// `scheduler` (web UI 1.9 and later); not sent when absent.
    #[serde(default)]
    pub scheduler: Option<String>,
    /// Sampling steps (default 30).
    #[serde(default = "defaults::steps")]
    pub steps: u32,
    /// Classifier-free guidance scale (default 7).
    #[serde(default = "defaults::cfg_scale")]
    pub cfg_scale: f64,
    /// The normal-map unit (defaults: [`ControlNetUnit::normal_default`]).
    #[serde(default)]
    pub normal: ControlNetUnitFields,
    /// The front-reference unit for the other views (defaults:
    /// [`ControlNetUnit::reference_default`]).
    #[serde(default)]
    pub reference: ControlNetUnitFields,
    /// The depth unit; a depth condition is sent only when this table is present.
    #[serde(default)]
    pub depth: Option<ControlNetUnitFields>,
}

impl A1111Config {
    /// The normal unit with the table's overrides applied.
    pub fn normal_unit(&self) -> ControlNetUnit {
        ControlNetUnit::normal_default().with(&self.normal)
    }

    /// The front-reference unit with the table's overrides applied.
    pub fn reference_unit(&self) -> ControlNetUnit {
        ControlNetUnit::reference_default().with(&self.reference)
    }

    /// The depth unit, when depth is configured.
    pub fn depth_unit(&self) -> Option<ControlNetUnit> {
        self.depth
            .as_ref()
            .map(|fields| ControlNetUnit::depth_default().with(fields))
    }
}

/// `comfyui`: upload, queue a graph built from a template, poll, fetch.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComfyUiConfig {
    /// The ComfyUI server (default `http://127.0.0.1:8188`).
    #[serde(default = "defaults::comfyui_url")]
    pub url: String,
    /// Environment variable with a bearer token; none by default.
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// The API-format graph for the front view, relative to the workflow file;
    /// the shipped `prompts/comfyui_controlnet.json` when absent.
    #[serde(default)]
    pub template: Option<PathBuf>,
    /// The graph for the other views that feeds the front reference through
    /// a ControlNet; the shipped `prompts/comfyui_controlnet_reference.json`
    /// (shuffle) when absent.
    #[serde(default)]
    pub reference_template: Option<PathBuf>,
    /// The graph for the other views with `ReferenceOnlySimple`; the shipped
    /// `prompts/comfyui_reference_only.json` when absent.
    #[serde(default)]
    pub reference_only_template: Option<PathBuf>,
    /// How the other views see the front reference: `auto` (default) uses
    /// `reference_only_template` when the server has the `ReferenceOnlySimple`
    /// node (`GET /object_info/ReferenceOnlySimple`) and `reference_template`
    /// otherwise; `reference-only` requires the node; `controlnet` never uses it.
    #[serde(default)]
    pub reference_mode: ReferenceMode,
    /// `{{checkpoint}}` (default `v1-5-pruned-emaonly.safetensors`).
    #[serde(default = "defaults::comfyui_checkpoint")]
    pub checkpoint: String,
    /// `{{controlnet_model}}`, the normal-map ControlNet (default
    /// `control_v11p_sd15_normalbae.pth`).
    #[serde(default = "defaults::comfyui_controlnet")]
    pub controlnet_model: String,
    /// `{{controlnet_strength}}` (default 1).
    #[serde(default = "defaults::one")]
    pub controlnet_strength: f64,
    /// `{{reference_controlnet_model}}`, the ControlNet fed the front reference
    /// (default `control_v11e_sd15_shuffle.pth`).
    #[serde(default = "defaults::comfyui_reference_controlnet")]
    pub reference_controlnet_model: String,
    /// `{{reference_strength}}` (default 0.6).
    #[serde(default = "defaults::reference_strength")]
    pub reference_strength: f64,
    /// `{{depth_controlnet_model}}`, for templates that use `{{depth_image}}`.
    #[serde(default)]
    pub depth_controlnet_model: Option<String>,
    /// `{{depth_strength}}` (default 0.6).
    #[serde(default = "defaults::reference_strength")]
    pub depth_strength: f64,
    /// `{{sampler_name}}` (default `euler`).
    #[serde(default = "defaults::comfyui_sampler")]
    pub sampler_name: String,
    /// `{{scheduler}}` (default `normal`).
    #[serde(default = "defaults::comfyui_scheduler")]
    pub scheduler: String,
    /// `{{steps}}` (default 30).
    #[serde(default = "defaults::steps")]
    pub steps: u32,
    /// `{{cfg}}` (default 7).
    #[serde(default = "defaults::cfg_scale")]
    pub cfg: f64,
    /// Extra placeholders for a custom template: `{{NAME}}` becomes the value.
    #[serde(default)]
    pub params: serde_json::Map<String, Value>,
    /// Longest wait for a queued job, in seconds (default 600).
    #[serde(default = "defaults::comfyui_max_wait_s")]
    pub max_wait_s: f64,
    /// Milliseconds between `GET /history` polls (default 500).
    #[serde(default = "defaults::comfyui_poll_ms")]
    pub poll_interval_ms: u64,
    /// The template texts, read while the table is parsed.
    #[serde(skip)]
    pub templates: ComfyUiTemplates,
}

/// How a `comfyui` service conditions the other views on the front reference.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReferenceMode {
    /// `ReferenceOnlySimple` when the server has it, the ControlNet graph otherwise.
    #[default]
    Auto,
    /// Always `ReferenceOnlySimple`; a server without it is an error.
    ReferenceOnly,
    /// Always the ControlNet graph (`reference_template`).
    Controlnet,
}

/// The graph templates of a `comfyui` service, as text.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ComfyUiTemplates {
    /// The front-view graph.
    pub front: String,
    /// The other-view graph with the front reference through a ControlNet.
    pub reference: String,
    /// The other-view graph with `ReferenceOnlySimple`.
    pub reference_only: String,
}

/// `http` matcher: `POST {url}/match` (protocol in `docs/services.md`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HttpMatcherConfig {
    /// The matcher server (default `http://127.0.0.1:8090`).
    #[serde(default = "defaults::matcher_url")]
    pub url: String,
    /// Environment variable with a bearer token; none by default.
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// Free-form parameters sent as `params` with every request (and keyed).
    #[serde(default)]
    pub params: serde_json::Map<String, Value>,
    /// A label for the server's model; change it to invalidate cached masks
    /// after changing the server.
    #[serde(default)]
    pub version: Option<String>,
}

/// `command` matcher: a local program called with file paths.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandMatcherConfig {
    /// The program and its arguments, run without a shell. Placeholders:
    /// `{reference_image}`, `{reference_mask}`, `{target_image}` (PNG files
    /// written for the call) and `{output_mask}` (where the program writes the
    /// mask PNG); `{output_mask}` and `{target_image}` are required.
    pub argv: Vec<String>,
    /// Seconds before the program is killed (default 300).
    #[serde(default = "defaults::command_timeout_s")]
    pub timeout_s: f64,
    /// A label for the program's model; change it to invalidate cached masks.
    #[serde(default)]
    pub version: Option<String>,
}

/// The placeholders a matcher `command` may use.
pub const COMMAND_PLACEHOLDERS: [&str; 4] = [
    "reference_image",
    "reference_mask",
    "target_image",
    "output_mask",
];

/// `synthetic`: the labelled offline diffusion and matcher backends.
///
/// The diffusion role reads the `warp_*`, `shift`, `scale`, `colour_jitter`
/// and `lights` fields; the matcher role reads the noise fields.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SyntheticConfig {
    /// Diffusion: peak displacement of the smooth warp, as a fraction of the
    /// image width (default 0.015).
    #[serde(default = "defaults::warp_amplitude")]
    pub warp_amplitude: f64,
    /// Diffusion: wavelengths of the warp across the image (default 2).
    #[serde(default = "defaults::warp_frequency")]
    pub warp_frequency: f64,
    /// Diffusion: largest shift, as a fraction of the image width (default 0.02).
    #[serde(default = "defaults::shift")]
    pub shift: f64,
    /// Diffusion: largest relative scale change (default 0.03).
    #[serde(default = "defaults::scale")]
    pub scale: f64,
    /// Diffusion: largest per-channel gain change (default 0.08).
    #[serde(default = "defaults::colour_jitter")]
    pub colour_jitter: f64,
    /// Diffusion: area lights of the random room, at most (default 4).
    #[serde(default = "defaults::lights")]
    pub lights: u32,
    /// Matcher: fraction of pixels flipped at random (default 0.01).
    #[serde(default = "defaults::speckle")]
    pub speckle: f64,
    /// Matcher: holes cut into the mask (default 3).
    #[serde(default = "defaults::holes")]
    pub holes: u32,
    /// Matcher: spurious blobs added outside it (default 3).
    #[serde(default = "defaults::blobs")]
    pub blobs: u32,
    /// Matcher: radius of holes and blobs, as a fraction of the image width
    /// (default 0.02).
    #[serde(default = "defaults::blob_radius")]
    pub blob_radius: f64,
}

impl ServiceConfig {
    /// Parses one `[services.NAME]` table. `base_dir` is the folder of the
    /// workflow file, against which template paths are resolved.
    pub fn from_table(
        name: &str,
        table: &toml::Table,
        base_dir: &Path,
    ) -> Result<Self, ConfigError> {
        let json = serde_json::to_value(table).map_err(|e| ConfigError::Invalid {
            service: name.to_string(),
            message: format!("cannot read the table: {e}"),
        })?;
        Self::from_json(name, &json, base_dir)
    }

    /// Parses a service table already converted to JSON (as the workflow
    /// loader stores it, after env expansion and `--service`).
    pub fn from_json(name: &str, table: &Value, base_dir: &Path) -> Result<Self, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid {
            service: name.to_string(),
            message,
        };
        let Some(table) = table.as_object() else {
            return Err(invalid("must be a table with at least `protocol`".into()));
        };
        let mut rest = table.clone();
        let mut transport_table = serde_json::Map::new();
        for field in TRANSPORT_FIELDS {
            if let Some(value) = rest.remove(field) {
                transport_table.insert(field.to_string(), value);
            }
        }
        let protocol = match rest.get("protocol") {
            Some(Value::String(p)) => p.clone(),
            Some(_) => return Err(invalid("`protocol` must be a string".into())),
            None => return Err(invalid("missing field `protocol`".into())),
        };
        rest.remove("protocol");
        let mut backend = BackendConfig::deserialize(&protocol, rest).map_err(invalid)?;
        let transport_keys: Vec<String> = transport_table.keys().cloned().collect();
        let raw: RawTransport = deserialize(transport_table).map_err(invalid)?;
        if !backend.is_network()
            && let Some(field) = transport_keys
                .iter()
                .find(|k| k.as_str() != "max_concurrency")
        {
            return Err(invalid(format!(
                "field `{field}` does not apply to protocol `{protocol}`"
            )));
        }
        let transport = Transport::resolve(raw, &backend);
        backend.check(name, base_dir)?;
        transport.check(name)?;
        Ok(Self {
            name: name.to_string(),
            backend,
            transport,
        })
    }

    /// The table `--service NAME=PROTOCOL` stands for: the protocol with every
    /// other field at its default.
    pub fn with_protocol(name: &str, protocol: &str, base_dir: &Path) -> Result<Self, ConfigError> {
        Self::from_json(name, &json!({ "protocol": protocol }), base_dir)
    }

    /// The protocol name as written in workflows.
    pub fn protocol(&self) -> &'static str {
        self.backend.protocol()
    }

    /// Fails unless this service's protocol can play `role`.
    pub fn check_role(&self, role: ServiceRole) -> Result<(), ConfigError> {
        if role.protocols().contains(&self.protocol()) {
            Ok(())
        } else {
            Err(ConfigError::WrongRole {
                service: self.name.clone(),
                protocol: self.protocol(),
                role,
            })
        }
    }

    /// Whether results come from an offline stand-in rather than a real model;
    /// such results are labelled synthetic in outputs and logs.
    pub fn is_offline(&self) -> bool {
        matches!(
            self.backend,
            BackendConfig::Mock(_) | BackendConfig::Synthetic(_)
        )
    }

    /// Everything about this service that changes its results, for cache keys:
    /// never a secret, never a raw URL. The service's name is not included, so
    /// renaming a table keeps its cache.
    pub fn identity(&self) -> Value {
        let mut id = self.backend.identity();
        if let (Some(map), Some(url)) = (id.as_object_mut(), self.backend.url()) {
            map.insert("endpoint".into(), Value::String(endpoint_class(url)));
        }
        id
    }
}

impl Transport {
    fn resolve(raw: RawTransport, backend: &BackendConfig) -> Self {
        let default_concurrency = match backend {
            BackendConfig::OpenaiChat(_) => 4,
            BackendConfig::Mock(_) | BackendConfig::Synthetic(_) | BackendConfig::Graphcut(_) => {
                std::thread::available_parallelism().map_or(1, |n| n.get())
            }
            _ => 1,
        };
        let default_timeout = match backend {
            BackendConfig::A1111(_) => 1800.0,
            _ => 300.0,
        };
        Self {
            max_concurrency: raw.max_concurrency.unwrap_or(default_concurrency),
            connect_timeout_s: raw.connect_timeout_s.unwrap_or(10.0),
            request_timeout_s: raw.request_timeout_s.unwrap_or(default_timeout),
            max_retries: raw.max_retries.unwrap_or(4),
            retry_base_delay_ms: raw.retry_base_delay_ms.unwrap_or(500),
            retry_max_delay_ms: raw.retry_max_delay_ms.unwrap_or(30_000),
            max_retry_after_s: raw.max_retry_after_s.unwrap_or(120.0),
        }
    }

    fn check(&self, service: &str) -> Result<(), ConfigError> {
        let bad = |field, expected: &str| ConfigError::BadValue {
            service: service.to_string(),
            field,
            expected: expected.to_string(),
        };
        if self.max_concurrency == 0 {
            return Err(bad("max_concurrency", "must be at least 1"));
        }
        for (field, value) in [
            ("connect_timeout_s", self.connect_timeout_s),
            ("request_timeout_s", self.request_timeout_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(bad(field, "must be a positive number of seconds"));
            }
        }
        if !(self.max_retry_after_s.is_finite() && self.max_retry_after_s >= 0.0) {
            return Err(bad("max_retry_after_s", "must be a number of seconds >= 0"));
        }
        if self.retry_max_delay_ms < self.retry_base_delay_ms {
            return Err(bad(
                "retry_max_delay_ms",
                "must not be smaller than `retry_base_delay_ms`",
            ));
        }
        Ok(())
    }
}

impl BackendConfig {
    /// The protocol name as written in workflows.
    pub fn protocol(&self) -> &'static str {
        match self {
            Self::OpenaiChat(_) => "openai-chat",
            Self::Mock(_) => "mock",
            Self::A1111(_) => "a1111",
            Self::Comfyui(_) => "comfyui",
            Self::Http(_) => "http",
            Self::Command(_) => "command",
            Self::Synthetic(_) => "synthetic",
            Self::Graphcut(_) => "graphcut",
        }
    }

    /// The protocols, as written in workflows.
    pub const PROTOCOLS: [&'static str; 8] = [
        "openai-chat",
        "mock",
        "a1111",
        "comfyui",
        "http",
        "command",
        "graphcut",
        "synthetic",
    ];

    /// Reads the fields of `protocol` (the table without `protocol` and the
    /// transport fields). Variants are read one by one rather than through a
    /// serde-tagged enum, which would lose the path of a bad field.
    fn deserialize(protocol: &str, fields: serde_json::Map<String, Value>) -> Result<Self, String> {
        Ok(match protocol {
            "openai-chat" => Self::OpenaiChat(deserialize(fields)?),
            "mock" => Self::Mock(deserialize(fields)?),
            "a1111" => Self::A1111(deserialize(fields)?),
            "comfyui" => Self::Comfyui(deserialize(fields)?),
            "http" => Self::Http(deserialize(fields)?),
            "command" => Self::Command(deserialize(fields)?),
            "synthetic" => Self::Synthetic(deserialize(fields)?),
            "graphcut" => Self::Graphcut(deserialize(fields)?),
            other => {
                return Err(format!(
                    "unknown protocol `{other}`, expected one of {}",
                    Self::PROTOCOLS.map(|p| format!("`{p}`")).join(", ")
                ));
            }
        })
    }

    fn is_network(&self) -> bool {
        self.url().is_some()
    }

    /// The base URL of a network protocol (checked to parse by `check`).
    pub fn url(&self) -> Option<&str> {
        match self {
            Self::OpenaiChat(c) => Some(&c.url),
            Self::A1111(c) => Some(&c.url),
            Self::Comfyui(c) => Some(&c.url),
            Self::Http(c) => Some(&c.url),
            Self::Mock(_) | Self::Command(_) | Self::Synthetic(_) | Self::Graphcut(_) => None,
        }
    }

    /// The environment variable holding this service's key, if it uses one.
    pub fn api_key_env(&self) -> Option<&str> {
        let var = match self {
            Self::OpenaiChat(c) => c.api_key_env.as_deref(),
            Self::A1111(c) => c.api_key_env.as_deref(),
            Self::Comfyui(c) => c.api_key_env.as_deref(),
            Self::Http(c) => c.api_key_env.as_deref(),
            Self::Mock(_) | Self::Command(_) | Self::Synthetic(_) | Self::Graphcut(_) => None,
        };
        var.filter(|v| !v.is_empty())
    }

    /// The environment variable holding `user:password` for HTTP Basic auth.
    pub fn basic_auth_env(&self) -> Option<&str> {
        match self {
            Self::A1111(c) => c.basic_auth_env.as_deref().filter(|v| !v.is_empty()),
            _ => None,
        }
    }

    /// Validates fields whose type alone does not say enough, fills defaults
    /// that depend on other fields, and reads template files.
    fn check(&mut self, service: &str, base_dir: &Path) -> Result<(), ConfigError> {
        let bad = |field, expected: String| ConfigError::BadValue {
            service: service.to_string(),
            field,
            expected,
        };
        if let Some(url) = self.url() {
            check_url(url).map_err(|e| bad("url", e))?;
        }
        match self {
            Self::OpenaiChat(c) => {
                if c.api_key_env.is_none() && endpoint_class(&c.url) == "openai" {
                    c.api_key_env = Some(defaults::OPENAI_KEY_ENV.to_string());
                }
                if c.model.trim().is_empty() {
                    return Err(bad("model", "must name a model".into()));
                }
                if let Some(detail) = &c.image_detail
                    && !["low", "high", "auto"].contains(&detail.as_str())
                {
                    return Err(bad(
                        "image_detail",
                        "must be `low`, `high` or `auto`".into(),
                    ));
                }
                for (field, cost) in [
                    ("cost_per_1k_prompt_tokens", c.cost_per_1k_prompt_tokens),
                    (
                        "cost_per_1k_completion_tokens",
                        c.cost_per_1k_completion_tokens,
                    ),
                ] {
                    if cost.is_some_and(|x| !(x.is_finite() && x >= 0.0)) {
                        return Err(bad(field, "must be a cost >= 0".into()));
                    }
                }
            }
            Self::A1111(c) => {
                if c.steps == 0 {
                    return Err(bad("steps", "must be at least 1".into()));
                }
                if c.api_key_env.as_deref().is_some_and(|v| !v.is_empty())
                    && c.basic_auth_env.as_deref().is_some_and(|v| !v.is_empty())
                {
                    return Err(bad(
                        "basic_auth_env",
                        "cannot be combined with `api_key_env`: both set the `Authorization` header"
                            .into(),
                    ));
                }
                let units = [
                    Some(c.normal_unit()),
                    Some(c.reference_unit()),
                    c.depth_unit(),
                ];
                for unit in units.iter().flatten() {
                    if !(0.0 <= unit.guidance_start
                        && unit.guidance_start <= unit.guidance_end
                        && unit.guidance_end <= 1.0)
                    {
                        return Err(bad(
                            "guidance_start",
                            "and `guidance_end` must satisfy 0 <= start <= end <= 1".into(),
                        ));
                    }
                }
            }
            Self::Comfyui(c) => {
                if c.steps == 0 {
                    return Err(bad("steps", "must be at least 1".into()));
                }
                if !(c.max_wait_s.is_finite() && c.max_wait_s > 0.0) {
                    return Err(bad(
                        "max_wait_s",
                        "must be a positive number of seconds".into(),
                    ));
                }
                let read = |path: &Option<PathBuf>, default: &str| match path {
                    None => Ok(default.to_string()),
                    Some(p) => {
                        let path = base_dir.join(p);
                        std::fs::read_to_string(&path).map_err(|source| ConfigError::Read {
                            service: service.to_string(),
                            path,
                            source,
                        })
                    }
                };
                c.templates = ComfyUiTemplates {
                    front: read(&c.template, DEFAULT_COMFYUI_TEMPLATE)?,
                    reference: read(&c.reference_template, DEFAULT_COMFYUI_REFERENCE_TEMPLATE)?,
                    reference_only: read(
                        &c.reference_only_template,
                        DEFAULT_COMFYUI_REFERENCE_ONLY_TEMPLATE,
                    )?,
                };
                for (field, text) in [
                    ("template", &c.templates.front),
                    ("reference_template", &c.templates.reference),
                    ("reference_only_template", &c.templates.reference_only),
                ] {
                    crate::services::comfyui::GraphTemplate::parse(text, &c.params)
                        .map_err(|e| bad(field, format!("is not a usable graph: {e}")))?;
                }
            }
            Self::Command(c) => {
                check_argv(&c.argv).map_err(|e| bad("argv", e))?;
                if !(c.timeout_s.is_finite() && c.timeout_s > 0.0) {
                    return Err(bad(
                        "timeout_s",
                        "must be a positive number of seconds".into(),
                    ));
                }
            }
            Self::Synthetic(c) => {
                for (field, value, hi) in [
                    ("warp_amplitude", c.warp_amplitude, 0.25),
                    ("shift", c.shift, 0.25),
                    ("scale", c.scale, 0.5),
                    ("colour_jitter", c.colour_jitter, 1.0),
                    ("speckle", c.speckle, 0.5),
                    ("blob_radius", c.blob_radius, 0.5),
                ] {
                    if !(value.is_finite() && (0.0..=hi).contains(&value)) {
                        return Err(bad(field, format!("must lie in [0, {hi}]")));
                    }
                }
                if !(c.warp_frequency.is_finite() && c.warp_frequency > 0.0) {
                    return Err(bad("warp_frequency", "must be positive".into()));
                }
            }
            Self::Graphcut(c) => {
                c.check()
                    .map_err(|(field, expected)| bad(field, expected.into()))?;
            }
            Self::Http(_) | Self::Mock(_) => {}
        }
        Ok(())
    }

    fn identity(&self) -> Value {
        let protocol = self.protocol();
        match self {
            Self::OpenaiChat(c) => json!({
                "protocol": protocol,
                "model": c.model,
                "temperature": c.temperature,
                "max_tokens": c.max_tokens,
                "send_seed": c.send_seed,
                "structured_output": c.structured_output,
                "image_detail": c.image_detail,
                "extra_body": c.extra_body,
            }),
            Self::Mock(c) => {
                json!({ "protocol": protocol, "mode": c.mode, "answer_len": c.answer_len })
            }
            Self::A1111(c) => json!({
                "protocol": protocol,
                "adapter": crate::services::a1111::ADAPTER_VERSION,
                "checkpoint": c.checkpoint,
                "sampler_name": c.sampler_name,
                "scheduler": c.scheduler,
                "steps": c.steps,
                "cfg_scale": c.cfg_scale,
                "normal": c.normal_unit(),
                "reference": c.reference_unit(),
                "depth": c.depth_unit(),
            }),
            Self::Comfyui(c) => json!({
                "protocol": protocol,
                "template_sha256": sha256_hex(c.templates.front.as_bytes()),
                "reference_template_sha256": sha256_hex(c.templates.reference.as_bytes()),
                "reference_only_template_sha256": sha256_hex(c.templates.reference_only.as_bytes()),
                "reference_mode": c.reference_mode,
                "adapter": crate::services::comfyui::ADAPTER_VERSION,
                "checkpoint": c.checkpoint,
                "controlnet_model": c.controlnet_model,
                "controlnet_strength": c.controlnet_strength,
                "reference_controlnet_model": c.reference_controlnet_model,
                "reference_strength": c.reference_strength,
                "depth_controlnet_model": c.depth_controlnet_model,
                "depth_strength": c.depth_strength,
                "sampler_name": c.sampler_name,
                "scheduler": c.scheduler,
                "steps": c.steps,
                "cfg": c.cfg,
                "params": c.params,
            }),
            Self::Http(c) => json!({
                "protocol": protocol,
                "params": c.params,
                "version": c.version,
            }),
            Self::Command(c) => json!({
                "protocol": protocol,
                "argv": c.argv,
                "version": c.version,
            }),
            Self::Synthetic(c) => {
                let mut id = serde_json::to_value(c).unwrap_or_default();
                if let Some(map) = id.as_object_mut() {
                    map.insert("protocol".into(), Value::String(protocol.into()));
                }
                id
            }
            Self::Graphcut(c) => json!({
                "protocol": protocol,
                "params": c,
                "version": crate::imaging::graphcut::VERSION,
            }),
        }
    }
}

fn deserialize<T: DeserializeOwned>(table: serde_json::Map<String, Value>) -> Result<T, String> {
    serde_path_to_error::deserialize(Value::Object(table)).map_err(|e| {
        let path = e.path().to_string();
        let message = e.into_inner().to_string();
        if path == "." || message.contains("unknown field") || message.contains("unknown variant") {
            message
        } else {
            format!("field `{path}`: {message}")
        }
    })
}

/// Checks a service URL: http or https, a host, and no credentials (those
/// belong in the environment variable named by `api_key_env`).
fn check_url(url: &str) -> Result<(), String> {
    let parsed = Url::parse(url).map_err(|e| format!("must be an http(s) URL ({e})"))?;
    if !matches!(parsed.scheme(), "http" | "https") {
        return Err(format!("must be an http(s) URL, not `{}`", parsed.scheme()));
    }
    if parsed.host().is_none() {
        return Err("must name a host".into());
    }
    if !parsed.username().is_empty() || parsed.password().is_some() {
        return Err(
            "must not hold credentials; name an environment variable in `api_key_env`".into(),
        );
    }
    if parsed.query().is_some() {
        return Err("must not have a query string".into());
    }
    Ok(())
}

fn check_argv(argv: &[String]) -> Result<(), String> {
    if argv.first().is_none_or(|p| p.trim().is_empty()) {
        return Err("must name a program".into());
    }
    for arg in argv {
        for name in placeholders_in(arg) {
            if !COMMAND_PLACEHOLDERS.contains(&name) {
                return Err(format!(
                    "has unknown placeholder `{{{name}}}`; known: {}",
                    COMMAND_PLACEHOLDERS
                        .map(|p| format!("`{{{p}}}`"))
                        .join(", ")
                ));
            }
        }
    }
    for required in ["target_image", "output_mask"] {
        let token = format!("{{{required}}}");
        if !argv.iter().any(|a| a.contains(&token)) {
            return Err(format!("must contain `{token}`"));
        }
    }
    Ok(())
}

/// The names inside `{...}` in `arg` (identifier characters only, so JSON or
/// shell-like braces elsewhere are left alone).
pub(crate) fn placeholders_in(arg: &str) -> Vec<&str> {
    let mut names = Vec::new();
    let mut rest = arg;
    while let Some(open) = rest.find('{') {
        let after = &rest[open + 1..];
        match after.find('}') {
            Some(close)
                if close > 0
                    && after[..close]
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '_') =>
            {
                names.push(&after[..close]);
                rest = &after[close + 1..];
            }
            _ => rest = after,
        }
    }
    names
}

/// The class of an endpoint for cache keys: `openai` for OpenAI's API, `local`
/// for loopback and private addresses (whose port or address changes nothing),
/// otherwise the lower-case host name. Never the URL itself.
pub fn endpoint_class(url: &str) -> String {
    use std::net::IpAddr;
    let Ok(parsed) = Url::parse(url) else {
        return "invalid".into();
    };
    let ip_class = |ip: IpAddr| {
        let local = match ip {
            IpAddr::V4(v4) => v4.is_loopback() || v4.is_private() || v4.is_link_local(),
            IpAddr::V6(v6) => v6.is_loopback() || v6.is_unique_local(),
        };
        if local {
            "local".into()
        } else {
            ip.to_string()
        }
    };
    let Some(host) = parsed.host_str() else {
        return "invalid".into();
    };
    let bare = host.trim_start_matches('[').trim_end_matches(']');
    if let Ok(ip) = bare.parse::<IpAddr>() {
        return ip_class(ip);
    }
    let domain = host.to_ascii_lowercase();
    if domain == "localhost" || domain.ends_with(".localhost") || domain.ends_with(".local") {
        "local".into()
    } else if domain == "api.openai.com" {
        "openai".into()
    } else {
        domain
    }
}

/// Defaults of the service tables, one function per serde default.
mod defaults {
    use super::MockMode;

    pub const OPENAI_KEY_ENV: &str = "OPENAI_API_KEY";

    pub fn openai_url() -> String {
        "https://api.openai.com/v1".into()
    }
    /// The paper used GPT-4V (section 3.3); `gpt-4o` is its current successor.
    pub fn openai_model() -> String {
        "gpt-4o".into()
    }
    pub fn yes() -> bool {
        true
    }
    pub fn one() -> f64 {
        1.0
    }
    pub fn mock_mode() -> MockMode {
        MockMode::Heuristic
    }
    pub fn mock_answer_len() -> usize {
        3
    }
    pub fn a1111_url() -> String {
        "http://127.0.0.1:7860".into()
    }
    pub fn a1111_sampler() -> String {
        "Euler a".into()
    }
    pub fn steps() -> u32 {
        30
    }
    pub fn cfg_scale() -> f64 {
        7.0
    }
    pub fn comfyui_url() -> String {
        "http://127.0.0.1:8188".into()
    }
    pub fn comfyui_checkpoint() -> String {
        "v1-5-pruned-emaonly.safetensors".into()
    }
    pub fn comfyui_controlnet() -> String {
        "control_v11p_sd15_normalbae.pth".into()
    }
    pub fn comfyui_reference_controlnet() -> String {
        "control_v11e_sd15_shuffle.pth".into()
    }
    pub fn reference_strength() -> f64 {
        0.6
    }
    pub fn comfyui_sampler() -> String {
        "euler".into()
    }
    pub fn comfyui_scheduler() -> String {
        "normal".into()
    }
    pub fn comfyui_max_wait_s() -> f64 {
        600.0
    }
    pub fn comfyui_poll_ms() -> u64 {
        500
    }
    pub fn matcher_url() -> String {
        "http://127.0.0.1:8090".into()
    }
    pub fn command_timeout_s() -> f64 {
        300.0
    }
    pub fn warp_amplitude() -> f64 {
        0.015
    }
    pub fn warp_frequency() -> f64 {
        2.0
    }
    pub fn shift() -> f64 {
        0.02
    }
    pub fn scale() -> f64 {
        0.03
    }
    pub fn colour_jitter() -> f64 {
        0.08
    }
    pub fn lights() -> u32 {
        4
    }
    pub fn speckle() -> f64 {
        0.01
    }
    pub fn holes() -> u32 {
        3
    }
    pub fn blobs() -> u32 {
        3
    }
    pub fn blob_radius() -> f64 {
        0.02
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<ServiceConfig, ConfigError> {
        let table: toml::Table = toml::from_str(text).expect("test toml parses");
        ServiceConfig::from_table("svc", &table, Path::new("."))
    }

    #[test]
    fn every_protocol_parses_from_its_name_alone() {
        for protocol in [
            "openai-chat",
            "mock",
            "a1111",
            "comfyui",
            "http",
            "graphcut",
            "synthetic",
        ] {
            let config = ServiceConfig::with_protocol("svc", protocol, Path::new("."))
                .unwrap_or_else(|e| panic!("{protocol}: {e}"));
            assert_eq!(config.protocol(), protocol);
            assert_eq!(config.identity()["protocol"], protocol);
        }
        // `command` has no sensible default program.
        let err = ServiceConfig::with_protocol("svc", "command", Path::new(".")).unwrap_err();
        assert!(err.to_string().contains("`argv`"), "{err}");
    }

    #[test]
    fn unknown_fields_and_protocols_are_rejected_by_name() {
        let err = parse("protocol = \"a1111\"\nstepz = 3").unwrap_err();
        assert!(err.to_string().contains("unknown field `stepz`"), "{err}");
        let err = parse("protocol = \"dall-e\"").unwrap_err();
        assert!(err.to_string().contains("dall-e"), "{err}");
        let err = parse("protocol = \"a1111\"\n[normal]\nweight = \"heavy\"").unwrap_err();
        assert!(
            err.to_string()
                .contains("field `normal.weight`: invalid type"),
            "{err}"
        );
        let err = parse("url = \"http://x\"").unwrap_err();
        assert!(
            err.to_string().contains("missing field `protocol`"),
            "{err}"
        );
        let err = parse("protocol = \"a1111\"\n[normal]\nweigth = 1.0").unwrap_err();
        assert!(err.to_string().contains("weigth"), "{err}");
    }

    #[test]
    fn transport_fields_are_shared_and_checked() {
        let c = parse("protocol = \"openai-chat\"\nmax_retries = 7\nmax_concurrency = 2").unwrap();
        assert_eq!(c.transport.max_retries, 7);
        assert_eq!(c.transport.max_concurrency, 2);
        assert_eq!(c.transport.request_timeout_s, 300.0);
        let err = parse("protocol = \"synthetic\"\nmax_retries = 2").unwrap_err();
        assert!(
            err.to_string().contains("`max_retries` does not apply"),
            "{err}"
        );
        assert!(parse("protocol = \"synthetic\"\nmax_concurrency = 2").is_ok());
        let err = parse("protocol = \"http\"\nmax_concurrency = 0").unwrap_err();
        assert!(err.to_string().contains("`max_concurrency`"), "{err}");
    }

    #[test]
    fn transport_field_list_matches_the_struct() {
        let value = serde_json::to_value(Transport::resolve(
            RawTransport::default(),
            &BackendConfig::Mock(MockAgentConfig {
                mode: MockMode::Oracle,
                answer_len: 3,
            }),
        ))
        .unwrap();
        let keys: Vec<&str> = value
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        assert_eq!(keys, TRANSPORT_FIELDS);
    }

    #[test]
    fn a1111_takes_basic_auth_and_waits_longer() {
        let c = parse("protocol = \"a1111\"\nbasic_auth_env = \"A1111_AUTH\"").unwrap();
        assert_eq!(c.backend.basic_auth_env(), Some("A1111_AUTH"));
        assert_eq!(
            c.transport.request_timeout_s, 1800.0,
            "a txt2img is never sent twice"
        );
        assert_eq!(
            parse("protocol = \"comfyui\"")
                .unwrap()
                .transport
                .request_timeout_s,
            300.0
        );
        let err =
            parse("protocol = \"a1111\"\nbasic_auth_env = \"A1111_AUTH\"\napi_key_env = \"KEY\"")
                .unwrap_err();
        assert!(
            err.to_string()
                .contains("`basic_auth_env` cannot be combined with `api_key_env`"),
            "{err}"
        );
        let a = parse("protocol = \"a1111\"").unwrap();
        assert_eq!(a.identity(), c.identity(), "credentials are not results");
    }

    #[test]
    fn openai_key_env_defaults_only_for_openai() {
        let c = parse("protocol = \"openai-chat\"").unwrap();
        assert_eq!(c.backend.api_key_env(), Some("OPENAI_API_KEY"));
        let c = parse("protocol = \"openai-chat\"\nurl = \"http://127.0.0.1:11434/v1\"").unwrap();
        assert_eq!(c.backend.api_key_env(), None);
        let c = parse("protocol = \"openai-chat\"\napi_key_env = \"\"").unwrap();
        assert_eq!(c.backend.api_key_env(), None);
    }

    #[test]
    fn urls_with_credentials_are_refused_without_echoing_them() {
        let err = parse("protocol = \"http\"\nurl = \"http://bob:hunter2@host:1\"").unwrap_err();
        let text = err.to_string();
        assert!(text.contains("api_key_env"), "{text}");
        assert!(!text.contains("hunter2"), "{text}");
        assert!(parse("protocol = \"http\"\nurl = \"ftp://host\"").is_err());
    }

    #[test]
    fn identity_holds_what_changes_results_and_nothing_else() {
        let a = parse("protocol = \"a1111\"\ncheckpoint = \"sd15.safetensors\"").unwrap();
        let b = parse(
            "protocol = \"a1111\"\ncheckpoint = \"sd15.safetensors\"\n\
             url = \"http://192.168.1.20:7861\"\nmax_retries = 9\nrequest_timeout_s = 5",
        )
        .unwrap();
        assert_eq!(
            a.identity(),
            b.identity(),
            "address and transport are not results"
        );
        assert_eq!(a.identity()["endpoint"], "local");
        let c = parse("protocol = \"a1111\"\ncheckpoint = \"sdxl.safetensors\"").unwrap();
        assert_ne!(a.identity(), c.identity());
        let d = parse(
            "protocol = \"a1111\"\ncheckpoint = \"sd15.safetensors\"\n[normal]\nweight = 0.5",
        )
        .unwrap();
        assert_ne!(a.identity(), d.identity());
        assert_eq!(d.identity()["normal"]["weight"], 0.5);
        assert_eq!(
            d.identity()["normal"]["model"],
            "control_v11p_sd15_normalbae"
        );

        let chat = parse("protocol = \"openai-chat\"\napi_key_env = \"MY_KEY\"").unwrap();
        let text = chat.identity().to_string();
        assert!(
            !text.contains("MY_KEY") && !text.contains("https://"),
            "{text}"
        );
        assert_eq!(chat.identity()["endpoint"], "openai");
    }

    #[test]
    fn endpoint_classes() {
        assert_eq!(endpoint_class("https://api.openai.com/v1"), "openai");
        assert_eq!(endpoint_class("http://localhost:11434/v1"), "local");
        assert_eq!(endpoint_class("http://10.0.0.3:8000/v1"), "local");
        assert_eq!(endpoint_class("http://[::1]:8000/v1"), "local");
        assert_eq!(
            endpoint_class("https://Gpu.Example.org/v1"),
            "gpu.example.org"
        );
    }

    #[test]
    fn command_argv_placeholders_are_checked() {
        let ok = parse(
            "protocol = \"command\"\nargv = [\"m\", \"--t={target_image}\", \"{output_mask}\", \"{\\\"json\\\": 1}\"]",
        );
        assert!(ok.is_ok(), "{ok:?}");
        let err = parse("protocol = \"command\"\nargv = [\"m\", \"{target_image}\", \"{out}\"]")
            .unwrap_err();
        assert!(
            err.to_string().contains("unknown placeholder `{out}`"),
            "{err}"
        );
        let err = parse("protocol = \"command\"\nargv = [\"m\", \"{target_image}\"]").unwrap_err();
        assert!(err.to_string().contains("`{output_mask}`"), "{err}");
        assert_eq!(placeholders_in("a{b}c{d_1}{}{x y}"), vec!["b", "d_1"]);
    }

    #[test]
    fn roles_accept_their_protocols_only() {
        let matcher = parse("protocol = \"http\"").unwrap();
        assert!(matcher.check_role(ServiceRole::Matcher).is_ok());
        let err = matcher.check_role(ServiceRole::Diffusion).unwrap_err();
        assert!(
            err.to_string().contains("a1111, comfyui, synthetic"),
            "{err}"
        );
        let synthetic = parse("protocol = \"synthetic\"").unwrap();
        assert!(synthetic.check_role(ServiceRole::Diffusion).is_ok());
        assert!(synthetic.check_role(ServiceRole::Matcher).is_ok());
        assert!(synthetic.check_role(ServiceRole::Agent).is_err());
        assert!(synthetic.is_offline());
    }

    #[test]
    fn comfyui_templates_are_read_relative_to_the_workflow() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("mine.json"),
            r#"{"1": {"class_type": "SaveImage", "inputs": {"filename_prefix": "{{filename_prefix}}", "images": ["2", 0]}}}"#,
        )
        .unwrap();
        let table: toml::Table =
            toml::from_str("protocol = \"comfyui\"\ntemplate = \"mine.json\"").unwrap();
        let c = ServiceConfig::from_table("svc", &table, dir.path()).unwrap();
        let default = ServiceConfig::with_protocol("svc", "comfyui", dir.path()).unwrap();
        assert_ne!(
            c.identity()["template_sha256"],
            default.identity()["template_sha256"]
        );
        assert_eq!(
            c.identity()["reference_template_sha256"],
            default.identity()["reference_template_sha256"]
        );
        let table: toml::Table =
            toml::from_str("protocol = \"comfyui\"\ntemplate = \"missing.json\"").unwrap();
        let err = ServiceConfig::from_table("svc", &table, dir.path()).unwrap_err();
        assert!(err.to_string().contains("missing.json"), "{err}");
    }
}
