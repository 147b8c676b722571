//! The ComfyUI adapter: upload the conditions, queue a graph, poll, fetch.
//!
//! The graph is an API-format workflow (what ComfyUI's "Save (API)" writes)
//! read from a template file the user can replace. Template strings of the
//! form `{{name}}` are placeholders: a string that is exactly one placeholder
//! becomes the value with its JSON type (a number stays a number); a
//! placeholder inside a longer string is spliced in as text. The shipped
//! templates live in `prompts/`; the names they may use are
//! [`BUILTIN_PLACEHOLDERS`] plus the table's `params`.
//!
//! A call uploads each image the template uses (`POST /upload/image`, named
//! by content digest so a repeated condition is stored once), queues the graph
//! (`POST /prompt`), polls `GET /history/{prompt_id}` at `poll_interval_ms`
//! for at most `max_wait_s`, and downloads the first output image
//! (`GET /view`), which must decode and have the requested size.
//!
//! The other views see the front reference through `ReferenceOnlySimple`
//! (ComfyUI_experiments) when the server has that node, else through a
//! shuffle ControlNet: ComfyUI has no built-in counterpart of A1111's
//! `reference_only`. A queued graph keeps running on the server whatever
//! happens to the connection that queued it, so each call names its job (a
//! `prompt_id` and a `client_id` of its own) and, when the answer to
//! `POST /prompt` is lost, looks the job up in `/history` and `/queue` before
//! queueing it again.

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use image::DynamicImage;
use serde_json::{Map, Value, json};

use super::codec::{decode_image, expect_size, gray_png, rgb_png};
use super::config::{ComfyUiConfig, ReferenceMode, ServiceConfig, Transport};
use super::diffusion::{Diffusion, DiffusionOutput, DiffusionRequest};
use super::error::ServiceError;
use super::http::{FormPart, HttpClient};

/// The adapter's version, in the cache key: 2 since the other views use
/// `ReferenceOnlySimple` when the server has it.
pub const ADAPTER_VERSION: u32 = 2;

/// The ComfyUI_experiments node that conditions on a reference image the way
/// A1111's `reference_only` does.
pub const REFERENCE_ONLY_NODE: &str = "ReferenceOnlySimple";

/// How many recent history entries a lost job is looked for in, on servers
/// that do not take the `prompt_id` it was sent with.
const LOOKUP_HISTORY_ITEMS: &str = "64";

/// The placeholders every template may use.
pub const BUILTIN_PLACEHOLDERS: [&str; 20] = [
    "prompt",
    "negative_prompt",
    "seed",
    "width",
    "height",
    "steps",
    "cfg",
    "sampler_name",
    "scheduler",
    "checkpoint",
    "controlnet_model",
    "controlnet_strength",
    "normal_image",
    "reference_image",
    "reference_controlnet_model",
    "reference_strength",
    "depth_image",
    "depth_controlnet_model",
    "depth_strength",
    "filename_prefix",
];

/// An API-format graph with `{{name}}` placeholders.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphTemplate {
    graph: Value,
    used: BTreeSet<String>,
}

impl GraphTemplate {
    /// Parses and checks a template: a JSON object of nodes, each with a
    /// `class_type` and an `inputs` object, using only known placeholders.
    pub fn parse(text: &str, params: &Map<String, Value>) -> Result<Self, String> {
        let graph: Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
        let nodes = graph
            .as_object()
            .filter(|n| !n.is_empty())
            .ok_or("expected a JSON object of nodes (ComfyUI's API format)")?;
        for (id, node) in nodes {
            if !node.get("class_type").is_some_and(Value::is_string) {
                return Err(format!("node `{id}` has no string `class_type`"));
            }
            if !node.get("inputs").is_some_and(Value::is_object) {
                return Err(format!("node `{id}` has no `inputs` object"));
            }
        }
        if let Some(shadow) = params
            .keys()
            .find(|k| BUILTIN_PLACEHOLDERS.contains(&k.as_str()))
        {
            return Err(format!(
                "`params.{shadow}` would shadow a built-in placeholder"
            ));
        }
        let mut used = BTreeSet::new();
        collect_placeholders(&graph, &mut used);
        if let Some(unknown) = used
            .iter()
            .find(|n| !BUILTIN_PLACEHOLDERS.contains(&n.as_str()) && !params.contains_key(*n))
        {
            return Err(format!(
                "unknown placeholder `{{{{{unknown}}}}}` (add it to `params` or use a built-in one)"
            ));
        }
        Ok(Self { graph, used })
    }

    /// Whether the template uses placeholder `name`.
    pub fn uses(&self, name: &str) -> bool {
        self.used.contains(name)
    }

    /// The graph with every placeholder replaced from `values`.
    pub fn render(&self, values: &Map<String, Value>) -> Result<Value, String> {
        if let Some(missing) = self.used.iter().find(|n| !values.contains_key(*n)) {
            return Err(format!("placeholder `{{{{{missing}}}}}` has no value"));
        }
        Ok(substitute(&self.graph, values))
    }
}

fn placeholders(text: &str) -> Vec<&str> {
    let mut names = Vec::new();
    let mut rest = text;
    while let Some(open) = rest.find("{{") {
        let after = &rest[open + 2..];
        let Some(close) = after.find("}}") else { break };
        names.push(after[..close].trim());
        rest = &after[close + 2..];
    }
    names
}

fn collect_placeholders(value: &Value, into: &mut BTreeSet<String>) {
    match value {
        Value::String(s) => into.extend(placeholders(s).into_iter().map(str::to_string)),
        Value::Array(items) => items.iter().for_each(|v| collect_placeholders(v, into)),
        Value::Object(map) => map.values().for_each(|v| collect_placeholders(v, into)),
        _ => {}
    }
}

fn substitute(value: &Value, values: &Map<String, Value>) -> Value {
    match value {
        Value::String(s) => {
            let names = placeholders(s);
            if names.is_empty() {
                return value.clone();
            }
            let trimmed = s.trim();
            if names.len() == 1 && trimmed.starts_with("{{") && trimmed.ends_with("}}") {
                return values.get(names[0]).cloned().unwrap_or(Value::Null);
            }
            let mut out = s.clone();
            for name in names {
                let text = match values.get(name) {
                    Some(Value::String(v)) => v.clone(),
                    Some(v) => v.to_string(),
                    None => String::new(),
                };
                out = out.replace(&format!("{{{{{name}}}}}"), &text);
            }
            Value::String(out)
        }
        Value::Array(items) => Value::Array(items.iter().map(|v| substitute(v, values)).collect()),
        Value::Object(map) => Value::Object(
            map.iter()
                .map(|(k, v)| (k.clone(), substitute(v, values)))
                .collect(),
        ),
        other => other.clone(),
    }
}

/// A connected ComfyUI service.
#[derive(Debug, Clone)]
pub struct ComfyUi {
    config: ComfyUiConfig,
    http: HttpClient,
    front: GraphTemplate,
    reference: GraphTemplate,
    reference_only: GraphTemplate,
    /// Whether the server has [`REFERENCE_ONLY_NODE`], once asked.
    has_reference_only: Arc<Mutex<Option<bool>>>,
}

impl ComfyUi {
    /// A client for the table `config` of service `name`.
    pub fn new(
        name: &str,
        config: &ComfyUiConfig,
        transport: &Transport,
    ) -> Result<Self, ServiceError> {
        let http = HttpClient::new(name, &config.url, transport, config.api_key_env.as_deref())?;
        Self::with_client(config, http)
    }

    /// An adapter over an existing client (shared limiter, test sleeper).
    pub fn with_client(config: &ComfyUiConfig, http: HttpClient) -> Result<Self, ServiceError> {
        let parse = |text: &str| {
            GraphTemplate::parse(text, &config.params).map_err(|what| ServiceError::BadRequest {
                service: http.service().to_string(),
                what: format!("the graph template {what}"),
            })
        };
        Ok(Self {
            front: parse(&config.templates.front)?,
            reference: parse(&config.templates.reference)?,
            reference_only: parse(&config.templates.reference_only)?,
            has_reference_only: Arc::default(),
            config: config.clone(),
            http,
        })
    }

    /// An adapter that asks the server for its nodes once per service and
    /// process, not once per item.
    pub fn shared(
        service: &ServiceConfig,
        config: &ComfyUiConfig,
        http: HttpClient,
    ) -> Result<Self, ServiceError> {
        Ok(Self {
            has_reference_only: super::shared_once(service),
            ..Self::with_client(config, http)?
        })
    }

    /// Whether the server has [`REFERENCE_ONLY_NODE`] (`GET /object_info/NODE`
    /// answers `{}` for a node it lacks).
    fn server_has_reference_only(&self) -> Result<bool, ServiceError> {
        let mut known = self
            .has_reference_only
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        if let Some(has) = *known {
            return Ok(has);
        }
        let path = format!("object_info/{REFERENCE_ONLY_NODE}");
        let info = self.http.get_json(&path)?;
        let has = info.get(REFERENCE_ONLY_NODE).is_some_and(Value::is_object);
        *known = Some(has);
        Ok(has)
    }

    fn bad_request(&self, what: String) -> ServiceError {
        ServiceError::BadRequest {
            service: self.http.service().to_string(),
            what,
        }
    }

    fn malformed(&self, method: &str, path: &str, what: String) -> ServiceError {
        ServiceError::Malformed {
            service: self.http.service().to_string(),
            endpoint: self.http.endpoint(method, path),
            what,
        }
    }

    /// The graph queued for `request` from `template`, given the names the
    /// uploads got.
    pub fn graph(
        &self,
        request: &DiffusionRequest,
        template: &GraphTemplate,
        uploaded: &Map<String, Value>,
    ) -> Result<Value, ServiceError> {
        let (width, height) = request.size();
        let c = &self.config;
        let mut values = Map::new();
        let mut set = |k: &str, v: Value| {
            values.insert(k.to_string(), v);
        };
        set("prompt", json!(request.prompt));
        set("negative_prompt", json!(request.negative_prompt));
        set("seed", json!(request.wire_seed()));
        set("width", json!(width));
        set("height", json!(height));
        set("steps", json!(c.steps));
        set("cfg", json!(c.cfg));
        set("sampler_name", json!(c.sampler_name));
        set("scheduler", json!(c.scheduler));
        set("checkpoint", json!(c.checkpoint));
        set("controlnet_model", json!(c.controlnet_model));
        set("controlnet_strength", json!(c.controlnet_strength));
        set(
            "reference_controlnet_model",
            json!(c.reference_controlnet_model),
        );
        set("reference_strength", json!(c.reference_strength));
        set("depth_strength", json!(c.depth_strength));
        set("filename_prefix", json!("texpro"));
        if let Some(model) = &c.depth_controlnet_model {
            set("depth_controlnet_model", json!(model));
        }
        for (k, v) in c.params.iter().chain(uploaded) {
            set(k, v.clone());
        }
        template
            .render(&values)
            .map_err(|what| self.bad_request(format!("the graph template's {what}")))
    }

    /// The template for `request` and how it conditions on the front
    /// reference (`none` for the front view, `controlnet`, or the node name).
    pub fn template_for(
        &self,
        request: &DiffusionRequest,
    ) -> Result<(&GraphTemplate, &'static str), ServiceError> {
        if request.front_reference.is_none() {
            return Ok((&self.front, "none"));
        }
        let reference_only = match self.config.reference_mode {
            ReferenceMode::Controlnet => false,
            ReferenceMode::Auto => self.server_has_reference_only()?,
            ReferenceMode::ReferenceOnly => {
                if !self.server_has_reference_only()? {
                    return Err(ServiceError::NotOnServer {
                        service: self.http.service().to_string(),
                        missing: Box::new(super::error::Missing {
                            what: "node (for `reference_mode = \"reference-only\"`; it comes with comfyanonymous/ComfyUI_experiments)".into(),
                            name: REFERENCE_ONLY_NODE.into(),
                            endpoint: self
                                .http
                                .endpoint("GET", &format!("object_info/{REFERENCE_ONLY_NODE}")),
                            listed: 0,
                            closest: Vec::new(),
                        }),
                    });
                }
                true
            }
        };
        Ok(if reference_only {
            (&self.reference_only, REFERENCE_ONLY_NODE)
        } else {
            (&self.reference, "controlnet")
        })
    }

    /// Uploads the images the template uses; returns placeholder -> name.
    fn upload_conditions(
        &self,
        request: &DiffusionRequest,
        template: &GraphTemplate,
    ) -> Result<Map<String, Value>, ServiceError> {
        let mut images: Vec<(&str, Vec<u8>)> = Vec::new();
        if template.uses("normal_image") {
            images.push(("normal_image", rgb_png(&request.normal)));
        }
        if template.uses("reference_image") {
            let front = request.front_reference.as_ref().ok_or_else(|| {
                self.bad_request("the template uses `{{reference_image}}` but the request has no front reference".into())
            })?;
            images.push(("reference_image", rgb_png(front)));
        }
        if template.uses("depth_image") {
            let depth = request.depth.as_ref().ok_or_else(|| {
                self.bad_request(
                    "the template uses `{{depth_image}}` but the request has no depth map".into(),
                )
            })?;
            images.push(("depth_image", gray_png(depth)));
        }
        let mut names = Map::new();
        for (placeholder, png) in images {
            let filename = format!("texpro_{}.png", &crate::util::sha256_hex(&png)[..16]);
            let parts = [
                FormPart {
                    name: "image".into(),
                    filename: Some(filename),
                    content_type: Some("image/png".into()),
                    data: png,
                },
                FormPart {
                    name: "type".into(),
                    filename: None,
                    content_type: None,
                    data: b"input".to_vec(),
                },
                FormPart {
                    name: "overwrite".into(),
                    filename: None,
                    content_type: None,
                    data: b"true".to_vec(),
                },
            ];
            let answer = self.http.post_multipart("upload/image", &parts)?;
            let name = answer.get("name").and_then(Value::as_str).ok_or_else(|| {
                self.malformed("POST", "upload/image", "no `name` in the answer".into())
            })?;
            let subfolder = answer
                .get("subfolder")
                .and_then(Value::as_str)
                .unwrap_or("");
            let stored = if subfolder.is_empty() {
                name.to_string()
            } else {
                format!("{subfolder}/{name}")
            };
            names.insert(placeholder.to_string(), json!(stored));
        }
        Ok(names)
    }

    /// Queues `graph` under a job id of its own; returns the prompt id. When
    /// the answer is lost, the job is looked up before it is queued again.
    fn queue(&self, graph: Value) -> Result<String, ServiceError> {
        let id = job_id(&graph);
        let client_id = format!("texpro-flow-{id}");
        let lookup = || self.find_job(&id, &client_id);
        let answer = self.http.post_job(
            "prompt",
            &json!({ "prompt": graph, "client_id": client_id, "prompt_id": id }),
            Some(&lookup),
        )?;
        if let Some(errors) = answer.get("node_errors").and_then(Value::as_object)
            && !errors.is_empty()
        {
            return Err(ServiceError::JobFailed {
                service: self.http.service().to_string(),
                job: "(not queued)".into(),
                what: format!("node errors: {}", Value::Object(errors.clone())),
            });
        }
        answer
            .get("prompt_id")
            .and_then(Value::as_str)
            .map(str::to_string)
            .ok_or_else(|| self.malformed("POST", "prompt", "no `prompt_id` in the answer".into()))
    }

    /// Whether the server has the job queued as `id` (servers since 2025 take
    /// the `prompt_id` they are sent) or, on older ones that name jobs
    /// themselves, one sent with `client_id`: its `POST /prompt` answer if so.
    fn find_job(&self, id: &str, client_id: &str) -> Result<Option<Value>, ServiceError> {
        let found = |prompt_id: &str| Some(json!({ "prompt_id": prompt_id, "node_errors": {} }));
        let history = self.http.get_json(&format!("history/{id}"))?;
        if history.get(id).is_some() {
            return Ok(found(id));
        }
        // Queue and history items are `[number, prompt_id, graph, extra_data, outputs]`.
        let ours = |item: &Value| {
            item.get(1).and_then(Value::as_str) == Some(id)
                || item
                    .get(3)
                    .and_then(|e| e.get("client_id"))
                    .and_then(Value::as_str)
                    == Some(client_id)
        };
        let queue = self.http.get_json("queue")?;
        for list in ["queue_running", "queue_pending"] {
            let items = queue
                .get(list)
                .and_then(Value::as_array)
                .into_iter()
                .flatten();
            if let Some(item) = items.into_iter().find(|item| ours(item)) {
                return Ok(item.get(1).and_then(Value::as_str).and_then(found));
            }
        }
        let recent = self
            .http
            .get_json_query("history", &[("max_items", LOOKUP_HISTORY_ITEMS)])?;
        let entry = recent
            .as_object()
            .into_iter()
            .flatten()
            .find(|(_, entry)| entry.get("prompt").is_some_and(ours));
        Ok(entry.and_then(|(prompt_id, _)| found(prompt_id)))
    }

    /// Polls the history until the job has an output image; returns its
    /// `(filename, subfolder, type)`.
    fn wait_for_image(&self, job: &str) -> Result<(String, String, String), ServiceError> {
        let interval = std::time::Duration::from_millis(self.config.poll_interval_ms.max(1));
        // Counting polls rather than reading a clock keeps the bound exact
        // however long each poll takes, and testable without waiting.
        let max_polls =
            ((self.config.max_wait_s * 1000.0) / interval.as_millis() as f64).ceil() as u64;
        let path = format!("history/{job}");
        let failed = |what: String| ServiceError::JobFailed {
            service: self.http.service().to_string(),
            job: job.to_string(),
            what,
        };
        for poll in 0..max_polls.max(1) {
            if poll > 0 {
                self.http.pause(interval);
            }
            let history = self.http.get_json(&path)?;
            let Some(entry) = history.get(job) else {
                continue;
            };
            let status = entry.get("status");
            if status
                .and_then(|s| s.get("status_str"))
                .and_then(Value::as_str)
                == Some("error")
            {
                return Err(failed(execution_error(status)));
            }
            if let Some(found) = first_output_image(entry) {
                return Ok(found);
            }
            if status
                .and_then(|s| s.get("completed"))
                .and_then(Value::as_bool)
                == Some(true)
            {
                return Err(failed("finished without an output image".into()));
            }
        }
        Err(ServiceError::JobTimeout {
            service: self.http.service().to_string(),
            job: job.to_string(),
            waited_s: self.config.max_wait_s,
        })
    }
}

/// The first image of the outputs, by node id (numeric ids in numeric
/// order), preferring saved (`output`) images over previews.
fn first_output_image(entry: &Value) -> Option<(String, String, String)> {
    let outputs = entry.get("outputs")?.as_object()?;
    let mut ids: Vec<&String> = outputs.keys().collect();
    ids.sort_by_key(|id| (id.parse::<u64>().unwrap_or(u64::MAX), id.to_string()));
    let mut images = ids.iter().flat_map(|id| {
        outputs[id.as_str()]
            .get("images")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
    });
    let all: Vec<&Value> = images.by_ref().collect();
    let pick = all
        .iter()
        .find(|i| i.get("type").and_then(Value::as_str) == Some("output"))
        .or_else(|| all.first())?;
    let field = |k: &str| {
        pick.get(k)
            .and_then(Value::as_str)
            .unwrap_or("")
            .to_string()
    };
    let filename = field("filename");
    (!filename.is_empty()).then(|| (filename, field("subfolder"), field("type")))
}

/// The `execution_error` message of a failed job, in one line.
fn execution_error(status: Option<&Value>) -> String {
    let messages = status
        .and_then(|s| s.get("messages"))
        .and_then(Value::as_array)
        .into_iter()
        .flatten();
    for message in messages {
        if message.get(0).and_then(Value::as_str) == Some("execution_error") {
            let m = &message[1];
            let text = |k: &str| m.get(k).and_then(Value::as_str).unwrap_or("?").to_string();
            return format!(
                "{} (node {}): {}: {}",
                text("node_type"),
                text("node_id"),
                text("exception_type"),
                text("exception_message")
            );
        }
    }
    "the server reports an error without details".into()
}

/// A job id no other call shares (ComfyUI's own are uuid4): the graph's
/// digest with the process, the time and a counter, laid out as a uuid.
fn job_id(graph: &Value) -> String {
    static CALLS: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let seed = format!(
        "{graph}\u{0}{}\u{0}{nanos}\u{0}{}",
        std::process::id(),
        CALLS.fetch_add(1, Ordering::Relaxed)
    );
    let h = crate::util::sha256_hex(seed.as_bytes());
    format!(
        "{}-{}-4{}-8{}-{}",
        &h[0..8],
        &h[8..12],
        &h[13..16],
        &h[17..20],
        &h[20..32]
    )
}

impl Diffusion for ComfyUi {
    fn generate(&self, request: &DiffusionRequest) -> Result<DiffusionOutput, ServiceError> {
        let (template, reference) = self.template_for(request)?;
        let uploaded = self.upload_conditions(request, template)?;
        let graph = self.graph(request, template, &uploaded)?;
        let job = self.queue(graph)?;
        let (filename, subfolder, kind) = self.wait_for_image(&job)?;
        let png = self.http.get_bytes(
            "view",
            &[
                ("filename", &filename),
                ("subfolder", &subfolder),
                ("type", &kind),
            ],
        )?;
        let service = self.http.service();
        let what = format!("output image `{filename}`");
        let image = decode_image(service, &what, &png)?;
        let (width, height) = request.size();
        expect_size(service, &what, &image, width, height)?;
        Ok(DiffusionOutput {
            image: DynamicImage::to_rgb8(&image),
            info: json!({
                "prompt_id": job,
                "checkpoint": self.config.checkpoint,
                "reference": reference,
            }),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::services::config::{
        BackendConfig, DEFAULT_COMFYUI_REFERENCE_ONLY_TEMPLATE, DEFAULT_COMFYUI_REFERENCE_TEMPLATE,
        DEFAULT_COMFYUI_TEMPLATE, ServiceConfig,
    };
    use crate::services::loopback::{
        Fault, fake_comfyui, fake_comfyui_with, parse_multipart, ramp,
    };
    use image::RgbImage;
    use std::path::Path;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn adapter(url: &str, extra: &str) -> (ComfyUi, Arc<AtomicUsize>) {
        let text = format!(
            "protocol = \"comfyui\"\nurl = \"{url}\"\nmax_retries = 2\nretry_base_delay_ms = 1\n\
             retry_max_delay_ms = 2\npoll_interval_ms = 100\nmax_wait_s = 1.0\n{extra}"
        );
        let config =
            ServiceConfig::from_table("diffusion", &toml::from_str(&text).unwrap(), Path::new("."))
                .unwrap();
        let BackendConfig::Comfyui(comfy) = &config.backend else {
            unreachable!()
        };
        let pauses = Arc::new(AtomicUsize::new(0));
        let count = pauses.clone();
        let http = HttpClient::new("diffusion", url, &config.transport, None)
            .unwrap()
            .with_sleeper(Arc::new(move |_| {
                count.fetch_add(1, Ordering::SeqCst);
            }));
        (ComfyUi::with_client(comfy, http).unwrap(), pauses)
    }

    fn request(front: bool) -> DiffusionRequest {
        DiffusionRequest {
            prompt: "a \"walnut\" chair".into(),
            negative_prompt: "blurry".into(),
            seed: 99,
            normal: ramp(64, 32),
            depth: None,
            front_reference: (!front).then(|| RgbImage::from_pixel(64, 32, image::Rgb([9, 9, 9]))),
        }
    }

    #[test]
    fn the_shipped_templates_are_valid_and_use_the_conditions() {
        let front = GraphTemplate::parse(DEFAULT_COMFYUI_TEMPLATE, &Map::new()).unwrap();
        assert!(front.uses("normal_image") && !front.uses("reference_image"));
        let other = GraphTemplate::parse(DEFAULT_COMFYUI_REFERENCE_TEMPLATE, &Map::new()).unwrap();
        assert!(other.uses("normal_image") && other.uses("reference_image"));
        let only =
            GraphTemplate::parse(DEFAULT_COMFYUI_REFERENCE_ONLY_TEMPLATE, &Map::new()).unwrap();
        assert!(only.uses("normal_image") && only.uses("reference_image"));
    }

    #[test]
    fn placeholders_keep_types_and_splice_into_text() {
        let mut params = Map::new();
        params.insert("lora".into(), json!("detail.safetensors"));
        let t = GraphTemplate::parse(
            r#"{"1": {"class_type": "K", "inputs": {"seed": "{{seed}}", "name": "run-{{seed}}-{{lora}}", "list": ["{{ cfg }}", 1]}}}"#,
            &params,
        )
        .unwrap();
        let mut values = params.clone();
        values.insert("seed".into(), json!(7));
        values.insert("cfg".into(), json!(6.5));
        let g = t.render(&values).unwrap();
        assert_eq!(g["1"]["inputs"]["seed"], json!(7));
        assert_eq!(g["1"]["inputs"]["name"], json!("run-7-detail.safetensors"));
        assert_eq!(g["1"]["inputs"]["list"], json!([6.5, 1]));
        values.remove("cfg");
        assert!(t.render(&values).unwrap_err().contains("`{{cfg}}`"));
    }

    #[test]
    fn bad_templates_are_refused_with_reasons() {
        let none = Map::new();
        assert!(
            GraphTemplate::parse("[]", &none)
                .unwrap_err()
                .contains("object of nodes")
        );
        assert!(
            GraphTemplate::parse(r#"{"1": {"inputs": {}}}"#, &none)
                .unwrap_err()
                .contains("`class_type`")
        );
        let err = GraphTemplate::parse(
            r#"{"1": {"class_type": "X", "inputs": {"a": "{{lora}}"}}}"#,
            &none,
        )
        .unwrap_err();
        assert!(err.contains("unknown placeholder `{{lora}}`"), "{err}");
        let mut shadow = Map::new();
        shadow.insert("seed".into(), json!(1));
        assert!(
            GraphTemplate::parse(r#"{"1": {"class_type": "X", "inputs": {}}}"#, &shadow)
                .unwrap_err()
                .contains("shadow")
        );
    }

    #[test]
    fn uploads_queues_polls_and_fetches() {
        let server = fake_comfyui();
        let (comfy, pauses) = adapter(&server.url(), "checkpoint = \"sd15.safetensors\"");
        let out = comfy.generate(&request(false)).unwrap();
        assert_eq!(out.image, ramp(64, 32));
        assert_eq!(
            pauses.load(Ordering::SeqCst),
            1,
            "one pending poll, one wait"
        );

        let uploads = server.requests_to("/upload/image");
        assert_eq!(uploads.len(), 2, "normal map and front reference");
        let content_type = uploads[0].header("content-type").unwrap();
        let boundary = content_type.split("boundary=").nth(1).unwrap();
        let parts = parse_multipart(&uploads[0].body, boundary);
        let image = parts.iter().find(|p| p.0 == "image").unwrap();
        assert_eq!(
            image::load_from_memory(&image.2).unwrap().to_rgb8(),
            ramp(64, 32)
        );
        assert!(parts.iter().any(|p| p.0 == "overwrite" && p.2 == b"true"));

        let queued = server.requests_to("/prompt");
        assert_eq!(queued.len(), 1);
        let sent = queued[0].json();
        let id = sent["prompt_id"].as_str().unwrap();
        assert_eq!(id.len(), 36, "a uuid of its own: {id}");
        assert_eq!(sent["client_id"], format!("texpro-flow-{id}"));
        assert_eq!(out.info["prompt_id"], id, "the server took it");
        assert_eq!(
            out.info["reference"], "controlnet",
            "no ReferenceOnlySimple here"
        );
        let graph = &sent["prompt"];
        let nodes = graph.as_object().unwrap();
        let by_class = |class: &str| -> Vec<&Value> {
            nodes
                .values()
                .filter(|n| n["class_type"] == class)
                .collect()
        };
        assert_eq!(
            by_class("CheckpointLoaderSimple")[0]["inputs"]["ckpt_name"],
            "sd15.safetensors"
        );
        let sampler = &by_class("KSampler")[0]["inputs"];
        assert_eq!(sampler["seed"], 99);
        assert_eq!(sampler["steps"], 30);
        let latent = &by_class("EmptyLatentImage")[0]["inputs"];
        assert_eq!(
            (latent["width"].as_u64(), latent["height"].as_u64()),
            (Some(64), Some(32))
        );
        let texts: Vec<&str> = by_class("CLIPTextEncode")
            .iter()
            .map(|n| n["inputs"]["text"].as_str().unwrap())
            .collect();
        assert!(texts.contains(&"a \"walnut\" chair") && texts.contains(&"blurry"));
        let loads: Vec<&str> = by_class("LoadImage")
            .iter()
            .map(|n| n["inputs"]["image"].as_str().unwrap())
            .collect();
        assert_eq!(loads.len(), 2);
        assert!(
            loads
                .iter()
                .all(|name| name.starts_with("texpro_") && name.ends_with(".png"))
        );
        let nets: Vec<&str> = by_class("ControlNetLoader")
            .iter()
            .map(|n| n["inputs"]["control_net_name"].as_str().unwrap())
            .collect();
        assert!(
            nets.contains(&"control_v11p_sd15_normalbae.pth")
                && nets.contains(&"control_v11e_sd15_shuffle.pth")
        );

        let views = server.requests_to("/view");
        assert_eq!(views[0].query_param("type").as_deref(), Some("output"));
    }

    #[test]
    fn the_front_view_uploads_only_the_normal_map() {
        let server = fake_comfyui();
        let (comfy, _) = adapter(&server.url(), "");
        comfy.generate(&request(true)).unwrap();
        assert_eq!(server.requests_to("/upload/image").len(), 1);
    }

    #[test]
    fn server_side_failures_are_named() {
        let server = fake_comfyui();
        let (comfy, pauses) = adapter(&server.url(), "");
        // Faults are consumed in request order: the upload is the first request.
        server.inject([Fault::Cue("upload".into()), Fault::Cue("node-error".into())]);
        let err = comfy.generate(&request(true)).unwrap_err();
        assert!(err.to_string().contains("http 400"), "{err}");
        assert!(err.to_string().contains("control_net_name"), "{err}");

        server.inject([Fault::Cue("upload".into()), Fault::Cue("exec-error".into())]);
        let err = comfy.generate(&request(true)).unwrap_err();
        assert_eq!(err.class(), "job-failed");
        assert!(
            err.to_string()
                .contains("KSampler (node 8): torch.OutOfMemoryError: CUDA out of memory"),
            "{err}"
        );

        server.inject([Fault::Cue("upload".into()), Fault::Cue("wrong-size".into())]);
        let err = comfy.generate(&request(true)).unwrap_err();
        assert!(
            err.to_string().contains("is 32x32, expected 64x32"),
            "{err}"
        );

        pauses.store(0, Ordering::SeqCst);
        server.inject([Fault::Cue("upload".into()), Fault::Cue("never".into())]);
        let err = comfy.generate(&request(true)).unwrap_err();
        assert_eq!(err.class(), "job-timeout", "{err}");
        assert_eq!(
            pauses.load(Ordering::SeqCst),
            9,
            "10 polls of 100 ms in 1 s"
        );
    }

    #[test]
    fn polls_survive_transient_faults() {
        let server = fake_comfyui();
        let (comfy, _) = adapter(&server.url(), "");
        server.inject([
            Fault::Status {
                status: 502,
                retry_after: None,
            },
            Fault::Cue("upload".into()),
            Fault::Truncated,
        ]);
        comfy.generate(&request(true)).unwrap();
    }

    /// A queued graph keeps running whatever happens to the connection that
    /// queued it: a lost answer is looked up, not queued again.
    #[test]
    fn a_lost_prompt_answer_is_looked_up_before_queueing_again() {
        for takes_prompt_id in [true, false] {
            let server = fake_comfyui_with(takes_prompt_id, false);
            let (comfy, _) = adapter(&server.url(), "");
            // The answer to `POST /prompt` is cut off after the job was queued.
            server.inject([Fault::Cue("upload".into()), Fault::Truncated]);
            let out = comfy.generate(&request(true)).unwrap();
            assert_eq!(out.image, ramp(64, 32));
            assert_eq!(
                server.requests_to("/prompt").len(),
                1,
                "found by {}, not queued twice",
                if takes_prompt_id {
                    "its prompt_id"
                } else {
                    "its client_id"
                }
            );
            assert_eq!(server.requests_to("/queue").len(), 1, "found running");
        }
        // A gateway error before the job was queued: looked up, not found, queued again once.
        let server = fake_comfyui();
        let (comfy, _) = adapter(&server.url(), "");
        server.inject([
            Fault::Cue("upload".into()),
            Fault::Status {
                status: 502,
                retry_after: None,
            },
        ]);
        comfy.generate(&request(true)).unwrap();
        assert_eq!(server.requests_to("/prompt").len(), 2);
        assert_eq!(server.requests_to("/queue").len(), 1);
    }

    #[test]
    fn the_other_views_use_reference_only_simple_when_the_server_has_it() {
        let server = fake_comfyui_with(true, true);
        let (comfy, _) = adapter(&server.url(), "");
        let out = comfy.generate(&request(false)).unwrap();
        assert_eq!(out.image, ramp(64, 32));
        assert_eq!(out.info["reference"], "ReferenceOnlySimple");
        comfy.generate(&request(false)).unwrap();
        assert_eq!(
            server.requests_to("/object_info/ReferenceOnlySimple").len(),
            1,
            "asked once"
        );
        let graph = server.requests_to("/prompt")[0].json()["prompt"].clone();
        let node = |class: &str| {
            graph
                .as_object()
                .unwrap()
                .values()
                .find(|n| n["class_type"] == class)
                .unwrap_or_else(|| panic!("no {class}"))
                .clone()
        };
        assert_eq!(node("ReferenceOnlySimple")["inputs"]["batch_size"], 1);
        assert_eq!(
            node("LatentFromBatch")["inputs"]["batch_index"],
            1,
            "the generated image, not the reference"
        );
        assert_eq!(node("ImageScale")["inputs"]["width"], 64);
        let nets: Vec<Value> = graph
            .as_object()
            .unwrap()
            .values()
            .filter(|n| n["class_type"] == "ControlNetLoader")
            .cloned()
            .collect();
        assert_eq!(nets.len(), 1, "only the normal-map ControlNet");

        // Forced either way.
        let (comfy, _) = adapter(&server.url(), "reference_mode = \"controlnet\"");
        assert_eq!(
            comfy.generate(&request(false)).unwrap().info["reference"],
            "controlnet"
        );
        let plain = fake_comfyui();
        let (comfy, _) = adapter(&plain.url(), "reference_mode = \"reference-only\"");
        let err = comfy.generate(&request(false)).unwrap_err();
        assert_eq!(err.class(), "not-on-server", "{err}");
        assert!(err.to_string().contains("node (for `reference_mode = \"reference-only\"`; it comes with comfyanonymous/ComfyUI_experiments) `ReferenceOnlySimple` is not on the server"), "{err}");
        assert!(plain.requests_to("/prompt").is_empty());
    }

    #[test]
    fn a_template_without_depth_values_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("depth.json"),
            r#"{"1": {"class_type": "LoadImage", "inputs": {"image": "{{depth_image}}"}}}"#,
        )
        .unwrap();
        let table: toml::Table =
            toml::from_str("protocol = \"comfyui\"\ntemplate = \"depth.json\"").unwrap();
        let config = ServiceConfig::from_table("diffusion", &table, dir.path()).unwrap();
        let BackendConfig::Comfyui(c) = &config.backend else {
            unreachable!()
        };
        let comfy = ComfyUi::new("diffusion", c, &config.transport).unwrap();
        let err = comfy.generate(&request(true)).unwrap_err();
        assert!(err.to_string().contains("no depth map"), "{err}");
    }
}
