//! The Stable Diffusion web UI (AUTOMATIC1111) adapter, with the ControlNet
//! extension (Mikubill/sd-webui-controlnet).
//!
//! One call is one `POST /sdapi/v1/txt2img`. The conditions travel as
//! ControlNet units in `alwayson_scripts.controlnet.args`: the normal map
//! first, then the front reference for the other views (`reference_only`
//! by default), then depth when the service table configures a depth unit.
//! The answer's first image is the result; it must decode and have the
//! requested size.
//!
//! Both the web UI and the extension answer 200 with an unconditioned image
//! when a name is wrong: the web UI drops an `sd_model_checkpoint` it does not
//! know and uses its loaded model, and the extension's own errors (a model
//! that is missing or of the wrong SD version, an unknown module) are caught
//! by the web UI's script runner. So before the first call the adapter checks
//! the checkpoint against `GET /sdapi/v1/sd-models` and each unit's module and
//! model against `GET /controlnet/module_list` and `/controlnet/model_list`
//! (once per service and process), and after each call it checks the
//! answer's `info` (`sd_model_name`, `sd_model_hash`, the `ControlNet N`
//! entries of `extra_generation_params`) and that one detect map per unit
//! follows the result, which the extension appends only for units that ran.
//! The txt2img POST is never sent twice once it reached the server.

use std::sync::{Arc, Mutex, PoisonError};

use image::DynamicImage;
use serde_json::{Value, json};

use super::codec::{base64, decode_base64_image, expect_size, gray_png, rgb_png};
use super::config::{A1111Config, ControlNetUnit, ServiceConfig, Transport};
use super::diffusion::{Diffusion, DiffusionOutput, DiffusionRequest};
use super::error::ServiceError;
use super::http::HttpClient;

/// The adapter's version, in the cache key: 2 since answers are checked
/// (images cached by version 1 may be unconditioned).
pub const ADAPTER_VERSION: u32 = 2;

/// The txt2img endpoint, relative to the service URL.
pub const TXT2IMG: &str = "sdapi/v1/txt2img";
/// The checkpoints the web UI can load.
pub const SD_MODELS: &str = "sdapi/v1/sd-models";
/// The ControlNet models the extension can load (`name [hash]`).
pub const CONTROLNET_MODELS: &str = "controlnet/model_list";
/// The ControlNet preprocessors (modules) the extension has.
pub const CONTROLNET_MODULES: &str = "controlnet/module_list";

/// Stable Diffusion resolutions must be multiples of this (the latent's
/// downsampling factor).
const SIZE_MULTIPLE: u32 = 8;

/// How many of the closest names an error suggests.
const SUGGESTIONS: usize = 3;

/// What the server was checked to have, before the first call.
#[derive(Debug, Clone, PartialEq)]
struct Checked {
    /// The configured checkpoint as the server lists it, when one is configured.
    checkpoint: Option<Checkpoint>,
}

/// A checkpoint as `GET /sdapi/v1/sd-models` lists it.
#[derive(Debug, Clone, PartialEq)]
struct Checkpoint {
    /// Its `title` (`name [hash]`).
    title: String,
    /// What a txt2img answer's `info.sd_model_name` reports for it: the file's
    /// name without folder and extension.
    stem: String,
    /// Its short hash (`info.sd_model_hash`), once the server has computed it.
    hash: Option<String>,
}

/// The outcome of the checks, shared by every adapter of one service.
type CheckCell = Arc<Mutex<Option<Checked>>>;

/// A connected A1111 service.
#[derive(Debug, Clone)]
pub struct A1111 {
    config: A1111Config,
    http: HttpClient,
    checked: CheckCell,
}

impl A1111 {
    /// A client for the table `config` of service `name`.
    pub fn new(
        name: &str,
        config: &A1111Config,
        transport: &Transport,
    ) -> Result<Self, ServiceError> {
        let http = HttpClient::new(name, &config.url, transport, config.api_key_env.as_deref())?;
        let http = match config.basic_auth_env.as_deref().filter(|v| !v.is_empty()) {
            Some(var) => http.with_basic_auth(var),
            None => http,
        };
        Ok(Self::with_client(config, http))
    }

    /// An adapter over an existing client (shared limiter, test sleeper), with
    /// checks of its own.
    pub fn with_client(config: &A1111Config, http: HttpClient) -> Self {
        Self {
            config: config.clone(),
            http,
            checked: CheckCell::default(),
        }
    }

    /// An adapter whose server checks are shared by every adapter of the same
    /// service (name, address and configuration) in this process, so a run
    /// checks once, not once per item.
    pub fn shared(service: &ServiceConfig, config: &A1111Config, http: HttpClient) -> Self {
        Self {
            checked: super::shared_once(service),
            ..Self::with_client(config, http)
        }
    }

    /// The JSON body of `request`, exactly as sent.
    pub fn request_body(&self, request: &DiffusionRequest) -> Result<Value, ServiceError> {
        let (width, height) = request.size();
        if width == 0 || height == 0 || width % SIZE_MULTIPLE != 0 || height % SIZE_MULTIPLE != 0 {
            return Err(ServiceError::BadRequest {
                service: self.http.service().to_string(),
                what: format!(
                    "the normal map is {width}x{height}; stable diffusion needs sides that are positive multiples of {SIZE_MULTIPLE}"
                ),
            });
        }
        let units: Vec<Value> = self
            .units_for(request)
            .into_iter()
            .map(|(role, unit)| {
                let image = match (role, &request.front_reference, &request.depth) {
                    ("reference", Some(front), _) => rgb_png(front),
                    ("depth", _, Some(depth)) => gray_png(depth),
                    _ => rgb_png(&request.normal),
                };
                unit_json(&unit, base64(&image))
            })
            .collect();
        let mut overrides = serde_json::Map::new();
        if let Some(checkpoint) = &self.config.checkpoint {
            overrides.insert("sd_model_checkpoint".into(), json!(checkpoint));
        }
        // The detect maps are how an answer shows that its units ran.
        overrides.insert("control_net_no_detectmap".into(), json!(false));
        let mut body = json!({
            "prompt": request.prompt,
            "negative_prompt": request.negative_prompt,
            "seed": request.wire_seed(),
            "steps": self.config.steps,
            "cfg_scale": self.config.cfg_scale,
            "width": width,
            "height": height,
            "sampler_name": self.config.sampler_name,
            "batch_size": 1,
            "n_iter": 1,
            "send_images": true,
            "save_images": false,
            "override_settings": overrides,
            "override_settings_restore_afterwards": false,
            "alwayson_scripts": { "controlnet": { "args": units } },
        });
        if let Some(scheduler) = &self.config.scheduler {
            body["scheduler"] = json!(scheduler);
        }
        Ok(body)
    }

    /// The units a request sends, in order, by role: the normal map, the
    /// front reference (other views), depth (when configured and given).
    fn units_for(&self, request: &DiffusionRequest) -> Vec<(&'static str, ControlNetUnit)> {
        let mut units = vec![("normal", self.config.normal_unit())];
        if request.front_reference.is_some() {
            units.push(("reference", self.config.reference_unit()));
        }
        if let (Some(depth_unit), Some(_)) = (self.config.depth_unit(), &request.depth) {
            units.push(("depth", depth_unit));
        }
        units
    }

    /// Every unit the table configures, by role.
    fn configured_units(&self) -> Vec<(&'static str, ControlNetUnit)> {
        let mut units = vec![
            ("normal", self.config.normal_unit()),
            ("reference", self.config.reference_unit()),
        ];
        units.extend(self.config.depth_unit().map(|u| ("depth", u)));
        units
    }

    /// The server checks, run once and remembered.
    fn checked(&self) -> Result<Checked, ServiceError> {
        let mut cell = self.checked.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(checked) = &*cell {
            return Ok(checked.clone());
        }
        let checkpoint = match &self.config.checkpoint {
            Some(name) => Some(self.check_checkpoint(name)?),
            None => None,
        };
        self.check_units()?;
        let checked = Checked { checkpoint };
        *cell = Some(checked.clone());
        Ok(checked)
    }

    fn not_on_server(
        &self,
        what: String,
        name: &str,
        path: &str,
        listed: &[String],
    ) -> ServiceError {
        ServiceError::NotOnServer {
            service: self.http.service().to_string(),
            missing: Box::new(super::error::Missing {
                what,
                name: name.to_string(),
                endpoint: self.http.endpoint("GET", path),
                listed: listed.len(),
                closest: closest(name, listed),
            }),
        }
    }

    fn malformed(&self, method: &str, path: &str, what: &str) -> ServiceError {
        ServiceError::Malformed {
            service: self.http.service().to_string(),
            endpoint: self.http.endpoint(method, path),
            what: what.to_string(),
        }
    }

    /// Finds `name` among the server's checkpoints the way the web UI looks up
    /// `override_settings.sd_model_checkpoint`: an exact match of any of its
    /// aliases (title, file name with or without folder and extension, short
    /// or full hash).
    fn check_checkpoint(&self, name: &str) -> Result<Checkpoint, ServiceError> {
        let listed = self.http.get_json(SD_MODELS)?;
        let entries = listed.as_array().ok_or_else(|| {
            self.malformed("GET", SD_MODELS, "expected a JSON array of checkpoints")
        })?;
        let mut titles = Vec::new();
        for entry in entries {
            let text = |k: &str| {
                entry
                    .get(k)
                    .and_then(Value::as_str)
                    .filter(|v| !v.is_empty())
            };
            let Some(title) = text("title") else { continue };
            titles.push(title.to_string());
            let hash = text("hash");
            let stem = text("filename").map_or_else(|| file_stem(title), file_stem);
            let plain = hash
                .and_then(|h| title.strip_suffix(&format!(" [{h}]")))
                .unwrap_or(title);
            let mut aliases = vec![title.to_string(), plain.to_string(), stem.clone()];
            aliases.extend(text("model_name").map(str::to_string));
            if let Some(h) = hash {
                aliases.extend([h.to_string(), format!("{stem} [{h}]")]);
            }
            aliases.extend(text("sha256").map(str::to_string));
            if aliases.iter().any(|a| a == name) {
                return Ok(Checkpoint {
                    title: title.to_string(),
                    stem,
                    hash: hash.map(str::to_string),
                });
            }
        }
        Err(self.not_on_server("checkpoint".into(), name, SD_MODELS, &titles))
    }

    /// Checks each configured unit's module, and the model of every module
    /// that needs one, the way the extension resolves them: a module by name
    /// (or by its label), a model by its listed `name [hash]` or by its name
    /// alone, case-insensitively.
    fn check_units(&self) -> Result<(), ServiceError> {
        let modules = self.extension_list(CONTROLNET_MODULES, &[], "module_list")?;
        let mut labels: Option<Value> = None;
        let mut models: Option<Vec<String>> = None;
        for (role, unit) in self.configured_units() {
            let mut detail = modules.1.get(&unit.module).cloned();
            if !modules.0.contains(&unit.module) {
                if labels.is_none() {
                    labels = Some(
                        self.http
                            .get_json_query(CONTROLNET_MODULES, &[("alias_names", "true")])?,
                    );
                }
                let by_label = labels
                    .as_ref()
                    .and_then(|l| l["module_detail"].get(&unit.module));
                match by_label {
                    Some(found) => detail = Some(found.clone()),
                    None => {
                        return Err(self.not_on_server(
                            format!("ControlNet module of unit `{role}`"),
                            &unit.module,
                            CONTROLNET_MODULES,
                            &modules.0,
                        ));
                    }
                }
            }
            let model_free = detail
                .as_ref()
                .and_then(|d| d.get("model_free"))
                .and_then(Value::as_bool);
            // Extensions before `module_detail` do not say; `None` is then
            // left to the extension, which uses no model for such modules.
            if model_free == Some(true)
                || (model_free.is_none() && unit.model.eq_ignore_ascii_case("none"))
            {
                continue;
            }
            if models.is_none() {
                models = Some(self.extension_list(CONTROLNET_MODELS, &[], "model_list")?.0);
            }
            let listed = models.as_deref().unwrap_or_default();
            let wanted = unit.model.to_lowercase();
            let found = listed
                .iter()
                .any(|entry| entry == &unit.model || model_stem(entry).to_lowercase() == wanted);
            if !found {
                return Err(self.not_on_server(
                    format!(
                        "ControlNet model of unit `{role}` (module `{}`)",
                        unit.module
                    ),
                    &unit.model,
                    CONTROLNET_MODELS,
                    listed,
                ));
            }
        }
        Ok(())
    }

    /// A list the extension serves (`{"<field>": [...], "module_detail": {...}}`),
    /// with a clear error when the extension is not installed.
    fn extension_list(
        &self,
        path: &str,
        query: &[(&str, &str)],
        field: &str,
    ) -> Result<(Vec<String>, serde_json::Map<String, Value>), ServiceError> {
        let answer = self.http.get_json_query(path, query).map_err(|err| match err {
            ServiceError::Status { status: 404, .. } => ServiceError::BadRequest {
                service: self.http.service().to_string(),
                what: format!(
                    "`{}` answered 404: the ControlNet extension (Mikubill/sd-webui-controlnet) is not installed",
                    self.http.endpoint("GET", path)
                ),
            },
            other => other,
        })?;
        let names = answer
            .get(field)
            .and_then(Value::as_array)
            .ok_or_else(|| self.malformed("GET", path, &format!("no `{field}` array")))?
            .iter()
            .filter_map(Value::as_str)
            .map(str::to_string)
            .collect();
        let detail = answer
            .get("module_detail")
            .and_then(Value::as_object)
            .cloned()
            .unwrap_or_default();
        Ok((names, detail))
    }

    /// Checks that an answer did what was asked: the configured checkpoint
    /// ran, and every unit ran (one detect map each after the result, and a
    /// `ControlNet N` entry naming its module and model).
    fn check_answer(
        &self,
        checked: &Checked,
        units: &[(&'static str, ControlNetUnit)],
        images: usize,
        info: &Value,
    ) -> Result<(), ServiceError> {
        let unfaithful = |what: String| ServiceError::Unfaithful {
            service: self.http.service().to_string(),
            endpoint: self.http.endpoint("POST", TXT2IMG),
            what,
        };
        if !info.is_object() {
            return Err(unfaithful(
                "its `info` is not the JSON document the web UI writes, so neither the model nor the ControlNet units can be checked".into(),
            ));
        }
        if let Some(checkpoint) = &checked.checkpoint {
            let name = info.get("sd_model_name").and_then(Value::as_str);
            let hash = info.get("sd_model_hash").and_then(Value::as_str);
            let hash_differs = matches!((hash, &checkpoint.hash), (Some(got), Some(want)) if !got.eq_ignore_ascii_case(want));
            if name != Some(checkpoint.stem.as_str()) || hash_differs {
                return Err(unfaithful(format!(
                    "it ran checkpoint `{}` (hash `{}`), not the configured `{}` (`{}`)",
                    name.unwrap_or("?"),
                    hash.unwrap_or("?"),
                    self.config.checkpoint.as_deref().unwrap_or_default(),
                    checkpoint.title,
                )));
            }
        }
        let params = info.get("extra_generation_params");
        for (index, (role, unit)) in units.iter().enumerate() {
            let entry = params
                .and_then(|p| p.get(format!("ControlNet {index}")))
                .and_then(Value::as_str);
            let fields = entry.map(infotext_fields).unwrap_or_default();
            let field = |k: &str| fields.iter().find(|(key, _)| *key == k).map(|(_, v)| *v);
            if field("Module") != Some(unit.module.as_str())
                || field("Model") != Some(unit.model.as_str())
            {
                return Err(unfaithful(format!(
                    "ControlNet unit {index} (`{role}`: module `{}`, model `{}`) is not among the units the extension ran (`extra_generation_params.\"ControlNet {index}\"` is {})",
                    unit.module,
                    unit.model,
                    entry.map_or("absent".to_string(), |e| format!("`{e}`")),
                )));
            }
        }
        let maps = images.saturating_sub(1);
        if maps < units.len() {
            return Err(unfaithful(format!(
                "{} of its {} ControlNet unit(s) ran: the extension appends one detect map per unit that ran, and the answer has {maps} (a model of another SD version than the checkpoint, or another extension error; the web UI's console says which)",
                maps,
                units.len(),
            )));
        }
        Ok(())
    }
}

fn unit_json(unit: &ControlNetUnit, image: String) -> Value {
    json!({
        "enabled": true,
        "image": image,
        "module": unit.module,
        "model": unit.model,
        "weight": unit.weight,
        "resize_mode": unit.resize_mode,
        "control_mode": unit.control_mode,
        "guidance_start": unit.guidance_start,
        "guidance_end": unit.guidance_end,
        "pixel_perfect": unit.pixel_perfect,
    })
}

/// A file's name without folder (either separator) and extension.
fn file_stem(path: &str) -> String {
    let name = path.rsplit(['/', '\\']).next().unwrap_or(path);
    match name.rsplit_once('.') {
        Some((stem, _)) if !stem.is_empty() => stem.to_string(),
        _ => name.to_string(),
    }
}

/// A ControlNet model list entry without its ` [hash]` suffix.
fn model_stem(entry: &str) -> &str {
    match entry.rsplit_once(" [") {
        Some((stem, hash)) if hash.ends_with(']') => stem,
        _ => entry,
    }
}

/// The `Key: value` pairs of a ControlNet unit's infotext
/// (`Module: none, Model: control_v11p_sd15_normalbae [316696f1], Weight: 1.0, ...`).
fn infotext_fields(text: &str) -> Vec<(&str, &str)> {
    text.split(", ")
        .filter_map(|pair| pair.split_once(": "))
        .map(|(k, v)| (k.trim(), v.trim()))
        .collect()
}

/// The listed names closest to `name` (case-insensitive edit distance), at
/// most [`SUGGESTIONS`] of them.
fn closest(name: &str, listed: &[String]) -> Vec<String> {
    let wanted = name.to_lowercase();
    let mut ranked: Vec<(usize, &String)> = listed
        .iter()
        .map(|entry| {
            let candidate = model_stem(entry).to_lowercase();
            (crate::util::edit_distance(&wanted, &candidate), entry)
        })
        .collect();
    ranked.sort();
    ranked
        .into_iter()
        .take(SUGGESTIONS)
        .map(|(_, entry)| entry.clone())
        .collect()
}

impl Diffusion for A1111 {
    fn generate(&self, request: &DiffusionRequest) -> Result<DiffusionOutput, ServiceError> {
        let body = self.request_body(request)?;
        let checked = self.checked()?;
        let answer = self.http.post_job(TXT2IMG, &body, None)?;
        let service = self.http.service();
        let malformed = |what: &str| self.malformed("POST", TXT2IMG, what);
        let images = answer
            .get("images")
            .and_then(Value::as_array)
            .ok_or_else(|| malformed("no `images` array"))?;
        let first = images
            .first()
            .ok_or_else(|| malformed("`images` is empty"))?
            .as_str()
            .ok_or_else(|| malformed("`images[0]` is not a string"))?;
        let image = decode_base64_image(service, "`images[0]`", first)?;
        let (width, height) = request.size();
        expect_size(service, "`images[0]`", &image, width, height)?;
        // `info` is a JSON document inside a string.
        let info = answer
            .get("info")
            .and_then(Value::as_str)
            .and_then(|text| serde_json::from_str(text).ok())
            .unwrap_or(Value::Null);
        self.check_answer(&checked, &self.units_for(request), images.len(), &info)?;
        Ok(DiffusionOutput {
            image: DynamicImage::to_rgb8(&image),
            info,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::services::config::{BackendConfig, ServiceConfig};
    use crate::services::loopback::{Fault, decode_b64_png, fake_a1111, ramp};
    use image::{GrayImage, Luma, RgbImage};
    use std::path::Path;
    use std::sync::Arc;

    const TXT2IMG_PATH: &str = "/sdapi/v1/txt2img";

    fn adapter(server_url: &str, extra: &str) -> A1111 {
        let timeout = if extra.contains("request_timeout_s") {
            ""
        } else {
            "request_timeout_s = 5\n"
        };
        let text = format!(
            "protocol = \"a1111\"\nurl = \"{server_url}\"\ncheckpoint = \"sd15.safetensors\"\n\
             max_retries = 2\nretry_base_delay_ms = 1\nretry_max_delay_ms = 2\n{timeout}{extra}"
        );
        let config =
            ServiceConfig::from_table("diffusion", &toml::from_str(&text).unwrap(), Path::new("."))
                .unwrap();
        let BackendConfig::A1111(a1111) = &config.backend else {
            unreachable!()
        };
        let http = HttpClient::new("diffusion", server_url, &config.transport, None)
            .unwrap()
            .with_sleeper(Arc::new(|_| {}));
        A1111::with_client(a1111, http)
    }

    impl A1111 {
        fn with_checkpoint(mut self, name: &str) -> Self {
            self.config.checkpoint = Some(name.to_string());
            self
        }
    }

    fn request(front: bool) -> DiffusionRequest {
        DiffusionRequest {
            prompt: "a walnut chair, photorealistic".into(),
            negative_prompt: "blurry, lowres".into(),
            seed: (7 << 32) | 1234,
            normal: ramp(64, 48),
            depth: Some(GrayImage::from_fn(64, 48, |x, _| Luma([x as u8 * 3]))),
            front_reference: front
                .then(|| RgbImage::from_pixel(64, 48, image::Rgb([200, 150, 90]))),
        }
    }

    #[test]
    fn sends_the_documented_fields_and_controlnet_units() {
        let server = fake_a1111();
        let a = adapter(&server.url(), "[depth]\nweight = 0.4");
        let out = a.generate(&request(true)).unwrap();
        assert_eq!(out.image.dimensions(), (64, 48));
        assert_eq!(out.image, ramp(64, 48), "the first image, not a detect map");
        assert_eq!(out.info["sd_model_name"], "sd15");
        assert_eq!(out.info["sd_model_hash"], "e1441589a6");

        let sent = server.requests_to("/sdapi/v1/txt2img");
        assert_eq!(sent.len(), 1);
        let body = sent[0].json();
        assert_eq!(body["prompt"], "a walnut chair, photorealistic");
        assert_eq!(body["negative_prompt"], "blurry, lowres");
        assert_eq!(body["seed"], 1234, "the low 32 bits");
        assert_eq!(body["steps"], 30);
        assert_eq!(body["cfg_scale"], 7.0);
        assert_eq!(
            (body["width"].as_u64(), body["height"].as_u64()),
            (Some(64), Some(48))
        );
        assert_eq!(body["sampler_name"], "Euler a");
        assert_eq!(
            body["override_settings"]["sd_model_checkpoint"],
            "sd15.safetensors"
        );
        assert_eq!(
            body["override_settings"]["control_net_no_detectmap"], false,
            "the detect maps show that the units ran"
        );
        let units = body["alwayson_scripts"]["controlnet"]["args"]
            .as_array()
            .unwrap();
        assert_eq!(units.len(), 3);
        for unit in units {
            for field in [
                "enabled",
                "image",
                "module",
                "model",
                "weight",
                "resize_mode",
                "control_mode",
                "guidance_start",
                "guidance_end",
                "pixel_perfect",
            ] {
                assert!(unit.get(field).is_some(), "unit lacks `{field}`: {unit}");
            }
            assert_eq!(unit["enabled"], true);
        }
        assert_eq!(units[0]["module"], "none");
        assert_eq!(units[0]["model"], "control_v11p_sd15_normalbae");
        assert_eq!(
            decode_b64_png(units[0]["image"].as_str().unwrap()).to_rgb8(),
            ramp(64, 48)
        );
        assert_eq!(units[1]["module"], "reference_only");
        assert_eq!(
            decode_b64_png(units[1]["image"].as_str().unwrap())
                .to_rgb8()
                .get_pixel(3, 3)
                .0,
            [200, 150, 90]
        );
        assert_eq!(units[2]["model"], "control_v11f1p_sd15_depth");
        assert_eq!(units[2]["weight"], 0.4);
        let depth = decode_b64_png(units[2]["image"].as_str().unwrap()).to_luma8();
        assert_eq!(depth.get_pixel(10, 0).0, [30]);
    }

    #[test]
    fn the_front_view_has_only_the_normal_unit_and_no_depth_unless_configured() {
        let server = fake_a1111();
        let a = adapter(&server.url(), "");
        a.generate(&request(false)).unwrap();
        let body = server.requests_to("/sdapi/v1/txt2img")[0].json();
        let units = body["alwayson_scripts"]["controlnet"]["args"]
            .as_array()
            .unwrap();
        assert_eq!(units.len(), 1);
    }

    #[test]
    fn wrong_sized_and_undecodable_images_are_errors_not_retried() {
        let server = fake_a1111();
        let a = adapter(&server.url(), "");
        server.inject_at(TXT2IMG_PATH, [Fault::Cue("wrong-size".into())]);
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "service `diffusion`: `images[0]` is 56x48, expected 64x48"
        );
        server.inject_at(TXT2IMG_PATH, [Fault::Cue("bad-base64".into())]);
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(err.class(), "bad-image", "{err}");
        assert!(err.to_string().contains("not valid base64"), "{err}");
        assert_eq!(server.requests_to("/sdapi/v1/txt2img").len(), 2);
    }

    #[test]
    fn faults_follow_the_retry_rules() {
        let server = fake_a1111();
        let a = adapter(&server.url(), "");
        let txt2img = || server.requests_to("/sdapi/v1/txt2img").len();
        // Faults go to the next requests: run the checks (three GETs) first.
        a.checked().unwrap();
        server.inject([Fault::Status {
            status: 503,
            retry_after: Some("0".into()),
        }]);
        a.generate(&request(false)).unwrap();
        assert_eq!(txt2img(), 2, "a server error is retried once");

        server.inject([Fault::Body {
            status: 200,
            body: "{\"images\": [".into(),
        }]);
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(err.class(), "malformed-response", "{err}");

        server.inject([Fault::Body {
            status: 200,
            body: "{\"detail\": \"ok\"}".into(),
        }]);
        let err = a.generate(&request(false)).unwrap_err();
        assert!(err.to_string().contains("no `images` array"), "{err}");

        server.inject(std::iter::repeat_n(
            Fault::Status {
                status: 500,
                retry_after: None,
            },
            2,
        ));
        let before = txt2img();
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(
            txt2img() - before,
            2,
            "5xx (CUDA out of memory...) at most once more"
        );
        assert!(
            err.to_string().contains("http 500 after 2 attempt(s)"),
            "{err}"
        );

        server.inject([Fault::Body { status: 422, body: "{\"detail\":[{\"loc\":[\"body\",\"steps\"],\"msg\":\"value is not a valid integer\"}]}".into() }]);
        let before = txt2img();
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(txt2img() - before, 1);
        assert!(
            err.to_string().contains("value is not a valid integer"),
            "{err}"
        );
    }

    /// A txt2img that reached the server keeps running there: a timeout or a
    /// broken answer is not followed by a second copy of the same work.
    #[test]
    fn a_timed_out_txt2img_is_not_sent_twice() {
        let server = fake_a1111();
        let a = adapter(&server.url(), "request_timeout_s = 0.3");
        a.checked().unwrap();
        server.inject([Fault::Stall(std::time::Duration::from_millis(1200))]);
        let err = a.generate(&request(true)).unwrap_err();
        assert_eq!(err.class(), "not-resent", "{err}");
        assert_eq!(
            err.to_string(),
            format!(
                "service `diffusion`: `POST {}/sdapi/v1/txt2img` gave no answer within 0.3 s after the request was sent; \
                 the server may still be generating, so it was not sent again (that would queue the same GPU work twice); \
                 raise `request_timeout_s` if generations take longer",
                server.url()
            )
        );
        assert_eq!(
            server.requests_to("/sdapi/v1/txt2img").len(),
            1,
            "max_retries = 2, yet sent once"
        );

        server.inject([Fault::Truncated]);
        let err = a.generate(&request(true)).unwrap_err();
        assert_eq!(err.class(), "not-resent", "{err}");
        assert_eq!(server.requests_to("/sdapi/v1/txt2img").len(), 2);
    }

    #[test]
    fn the_checkpoint_is_checked_once_against_the_servers_list() {
        let server = fake_a1111();
        for name in [
            "sd15.safetensors",
            "sd15.safetensors [e1441589a6]",
            "sd15",
            "e1441589a6",
            "e1441589a6f3c5a53f5f54d0975a18a7feb7cdf0b0dee276dfc3331ae376a053",
        ] {
            let a = adapter(&server.url(), "").with_checkpoint(name);
            assert_eq!(
                a.checked().unwrap().checkpoint.unwrap().title,
                "sd15.safetensors [e1441589a6]",
                "{name}"
            );
        }
        // In a folder: the name with the folder, or the file's stem.
        let a = adapter(&server.url(), "").with_checkpoint("sd_xl_base_1.0");
        assert_eq!(
            a.checked().unwrap().checkpoint.unwrap().stem,
            "sd_xl_base_1.0"
        );

        let a = adapter(&server.url(), "").with_checkpoint("sd-15.safetensors");
        let before = server.requests().len();
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(err.class(), "not-on-server", "{err}");
        assert_eq!(
            err.to_string(),
            format!(
                "service `diffusion`: checkpoint `sd-15.safetensors` is not on the server (`GET {}/sdapi/v1/sd-models` lists 3 entries); \
                 closest: `sd15.safetensors [e1441589a6]`, `xl/sd_xl_base_1.0.safetensors [31e35c80fc]`, `v1-5-pruned-emaonly.safetensors [6ce0161689]`",
                server.url()
            )
        );
        assert_eq!(
            server.requests_to("/sdapi/v1/txt2img").len(),
            0,
            "nothing generated"
        );
        assert_eq!(server.requests().len() - before, 1);

        let a = adapter(&server.url(), "");
        a.generate(&request(false)).unwrap();
        a.generate(&request(true)).unwrap();
        assert_eq!(
            server.requests_to("/sdapi/v1/sd-models").len(),
            5 + 1 + 1 + 1,
            "once per adapter, not per call"
        );
    }

    #[test]
    fn a_wrong_controlnet_model_or_module_fails_before_any_generation() {
        let server = fake_a1111();
        let a = adapter(
            &server.url(),
            "[normal]\nmodel = \"control_v11p_sd15_normal\"",
        );
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(err.class(), "not-on-server", "{err}");
        let text = err.to_string();
        assert!(
            text.starts_with("service `diffusion`: ControlNet model of unit `normal` (module `none`) `control_v11p_sd15_normal` is not on the server"),
            "{text}"
        );
        assert!(
            text.contains("/controlnet/model_list` lists 4 entries); closest: `control_v11p_sd15_normalbae [316696f1]`"),
            "{text}"
        );
        let a = adapter(
            &server.url(),
            "[depth]\nmodel = \"control_v11f1p_sd21_depth\"",
        );
        let err = a.generate(&request(false)).unwrap_err();
        assert!(err.to_string().contains("unit `depth`"), "{err}");
        let a = adapter(&server.url(), "[reference]\nmodule = \"reference-only\"");
        let err = a.generate(&request(false)).unwrap_err();
        assert!(
            err.to_string().contains(
                "ControlNet module of unit `reference` `reference-only` is not on the server"
            ) && err.to_string().contains("closest: `reference_only`"),
            "{err}"
        );
        assert!(server.requests_to("/sdapi/v1/txt2img").is_empty());

        // The names the extension resolves: listed, bare, any case; a label.
        for extra in [
            "[normal]\nmodel = \"control_v11p_sd15_normalbae [316696f1]\"",
            "[normal]\nmodel = \"Control_v11p_SD15_NormalBae\"",
            "[normal]\nmodule = \"invert (from white bg & black line)\"\nmodel = \"control_v11p_sd15_canny\"",
        ] {
            let a = adapter(&server.url(), extra);
            a.checked().unwrap_or_else(|e| panic!("{extra}: {e}"));
        }
    }

    #[test]
    fn an_unconditioned_200_is_an_error() {
        let server = fake_a1111();
        let a = adapter(&server.url(), "");
        a.checked().unwrap();
        server.inject([Fault::Cue("other-model".into())]);
        // The fake has `sd15` loaded from nothing yet: the default is v1-5.
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(err.class(), "unfaithful-response", "{err}");
        assert_eq!(
            err.to_string(),
            format!(
                "service `diffusion`: `POST {}/sdapi/v1/txt2img` answered, but it ran checkpoint `v1-5-pruned-emaonly` (hash `6ce0161689`), \
                 not the configured `sd15.safetensors` (`sd15.safetensors [e1441589a6]`); the image is discarded",
                server.url()
            )
        );
        server.inject([Fault::Cue("no-detect-maps".into())]);
        let err = a.generate(&request(true)).unwrap_err();
        assert_eq!(err.class(), "unfaithful-response", "{err}");
        assert!(
            err.to_string().contains("0 of its 2 ControlNet unit(s) ran: the extension appends one detect map per unit that ran"),
            "{err}"
        );
        // An answer without the web UI's `info` cannot be checked.
        server.inject([Fault::Body {
            status: 200,
            body: json!({"images": [crate::services::loopback::ramp_png_base64(64, 48)], "info": "{}"}).to_string(),
        }]);
        let err = a.generate(&request(false)).unwrap_err();
        assert!(err.to_string().contains("it ran checkpoint `?`"), "{err}");
        a.generate(&request(true)).unwrap();
    }

    #[test]
    fn sizes_must_suit_stable_diffusion() {
        let a = adapter("http://127.0.0.1:9", "");
        let mut r = request(false);
        r.normal = RgbImage::new(60, 48);
        let err = a.request_body(&r).unwrap_err();
        assert!(err.to_string().contains("60x48"), "{err}");
    }
}
