//! The Stable Diffusion web UI (AUTOMATIC1111) adapter, with the ControlNet
//! extension (Mikubill/sd-webui-controlnet).
//!
//! One call is one `POST /sdapi/v1/txt2img`. The conditions travel as
//! ControlNet units in `alwayson_scripts.controlnet.args`: the normal map
//! first, then the front reference for the other views (`reference_only`
//! by default), then depth when the service table configures a depth unit.
//! The answer's first image is the result (the extension appends its detect
//! maps after it); it must decode and have the requested size.

use image::DynamicImage;
use serde_json::{Value, json};

use super::codec::{base64, decode_base64_image, expect_size, gray_png, rgb_png};
use super::config::{A1111Config, ControlNetUnit, Transport};
use super::diffusion::{Diffusion, DiffusionOutput, DiffusionRequest};
use super::error::ServiceError;
use super::http::HttpClient;

/// The txt2img endpoint, relative to the service URL.
pub const TXT2IMG: &str = "sdapi/v1/txt2img";

/// Stable Diffusion resolutions must be multiples of this (the latent's
/// downsampling factor).
const SIZE_MULTIPLE: u32 = 8;

/// A connected A1111 service.
#[derive(Debug, Clone)]
pub struct A1111 {
    config: A1111Config,
    http: HttpClient,
}

impl A1111 {
    /// A client for the table `config` of service `name`.
    pub fn new(
        name: &str,
        config: &A1111Config,
        transport: &Transport,
    ) -> Result<Self, ServiceError> {
        let http = HttpClient::new(name, &config.url, transport, config.api_key_env.as_deref())?;
        Ok(Self::with_client(config, http))
    }

    /// An adapter over an existing client (shared limiter, test sleeper).
    pub fn with_client(config: &A1111Config, http: HttpClient) -> Self {
        Self {
            config: config.clone(),
            http,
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
        let mut units = vec![unit(
            &self.config.normal_unit(),
            base64(&rgb_png(&request.normal)),
        )];
        if let Some(front) = &request.front_reference {
            units.push(unit(&self.config.reference_unit(), base64(&rgb_png(front))));
        }
        if let (Some(depth_unit), Some(depth)) = (self.config.depth_unit(), &request.depth) {
            units.push(unit(&depth_unit, base64(&gray_png(depth))));
        }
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
            "alwayson_scripts": { "controlnet": { "args": units } },
        });
        if let Some(scheduler) = &self.config.scheduler {
            body["scheduler"] = json!(scheduler);
        }
        if let Some(checkpoint) = &self.config.checkpoint {
            body["override_settings"] = json!({ "sd_model_checkpoint": checkpoint });
            body["override_settings_restore_afterwards"] = json!(false);
        }
        Ok(body)
    }
}

fn unit(unit: &ControlNetUnit, image: String) -> Value {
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

impl Diffusion for A1111 {
    fn generate(&self, request: &DiffusionRequest) -> Result<DiffusionOutput, ServiceError> {
        let body = self.request_body(request)?;
        let answer = self.http.post_json(TXT2IMG, &body)?;
        let service = self.http.service();
        let malformed = |what: &str| ServiceError::Malformed {
            service: service.to_string(),
            endpoint: self.http.endpoint("POST", TXT2IMG),
            what: what.to_string(),
        };
        let first = answer
            .get("images")
            .and_then(Value::as_array)
            .ok_or_else(|| malformed("no `images` array"))?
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

    fn adapter(server_url: &str, extra: &str) -> A1111 {
        let text = format!(
            "protocol = \"a1111\"\nurl = \"{server_url}\"\ncheckpoint = \"sd15.safetensors\"\n\
             max_retries = 2\nretry_base_delay_ms = 1\nretry_max_delay_ms = 2\nrequest_timeout_s = 5\n{extra}"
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
        assert_eq!(out.info["sd_model_hash"], "6ce0161689");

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
        let body = server.requests()[0].json();
        let units = body["alwayson_scripts"]["controlnet"]["args"]
            .as_array()
            .unwrap();
        assert_eq!(units.len(), 1);
    }

    #[test]
    fn wrong_sized_and_undecodable_images_are_errors_not_retried() {
        let server = fake_a1111();
        let a = adapter(&server.url(), "");
        server.inject([Fault::Cue("wrong-size".into())]);
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "service `diffusion`: `images[0]` is 56x48, expected 64x48"
        );
        server.inject([Fault::Cue("bad-base64".into())]);
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(err.class(), "bad-image", "{err}");
        assert!(err.to_string().contains("not valid base64"), "{err}");
        assert_eq!(server.requests().len(), 2);
    }

    #[test]
    fn faults_follow_the_retry_rules() {
        let server = fake_a1111();
        let a = adapter(&server.url(), "");
        server.inject([
            Fault::Status {
                status: 503,
                retry_after: Some("0".into()),
            },
            Fault::Truncated,
        ]);
        a.generate(&request(false)).unwrap();
        assert_eq!(server.requests().len(), 3, "retried then succeeded");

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
            3,
        ));
        let before = server.requests().len();
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(server.requests().len() - before, 3, "1 + max_retries 2");
        assert!(
            err.to_string().contains("http 500 after 3 attempt(s)"),
            "{err}"
        );

        server.inject([Fault::Body { status: 422, body: "{\"detail\":[{\"loc\":[\"body\",\"steps\"],\"msg\":\"value is not a valid integer\"}]}".into() }]);
        let before = server.requests().len();
        let err = a.generate(&request(false)).unwrap_err();
        assert_eq!(server.requests().len() - before, 1);
        assert!(
            err.to_string().contains("value is not a valid integer"),
            "{err}"
        );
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
