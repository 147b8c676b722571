//! A stand-in AUTOMATIC1111 server on 127.0.0.1 for the CLI tests, and the
//! `views.select`-shaped fixture that `references.generate` reads.
//!
//! The server records every request (path, `Authorization` header, JSON body)
//! and answers through a closure, so a test decides per request whether to
//! answer with an image, an error that echoes the caller's key, or a body from
//! the corpus of bad replies. The lists `references.generate` reads before its
//! first call (`GET /sdapi/v1/sd-models`, `/controlnet/model_list`,
//! `/controlnet/module_list`) are answered as a real web UI with the
//! ControlNet extension answers them, and recorded in
//! [`FakeA1111::lists_seen`] rather than [`FakeA1111::seen`].

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use base64::Engine as _;

/// One request as the server saw it.
#[derive(Debug, Clone)]
pub struct Seen {
    pub path: String,
    pub authorization: Option<String>,
    pub body: serde_json::Value,
}

/// An answer: status, content type, body.
pub type Answer = (u16, &'static str, Vec<u8>);

pub struct FakeA1111 {
    pub url: String,
    seen: Arc<Mutex<Vec<Seen>>>,
    lists: Arc<Mutex<Vec<String>>>,
    server: Arc<tiny_http::Server>,
    thread: Option<JoinHandle<()>>,
}

impl FakeA1111 {
    pub fn start(reply: impl Fn(&Seen) -> Answer + Send + 'static) -> Self {
        Self::start_with_headers(move |seen| (reply(seen), Vec::new()))
    }

    /// [`Self::start`] with extra response headers per answer.
    pub fn start_with_headers(
        reply: impl Fn(&Seen) -> (Answer, Vec<(&'static str, String)>) + Send + 'static,
    ) -> Self {
        Self::serve(reply)
    }

    fn serve(
        reply: impl Fn(&Seen) -> (Answer, Vec<(&'static str, String)>) + Send + 'static,
    ) -> Self {
        let server = Arc::new(tiny_http::Server::http("127.0.0.1:0").unwrap());
        let url = format!("http://{}", server.server_addr().to_ip().unwrap());
        let seen = Arc::new(Mutex::new(Vec::new()));
        let lists = Arc::new(Mutex::new(Vec::new()));
        let thread = {
            let (server, seen, lists) = (server.clone(), seen.clone(), lists.clone());
            std::thread::spawn(move || {
                for mut request in server.incoming_requests() {
                    let mut body = Vec::new();
                    let _ = request.as_reader().read_to_end(&mut body);
                    let record = Seen {
                        path: request.url().to_string(),
                        authorization: request
                            .headers()
                            .iter()
                            .find(|h| h.field.equiv("Authorization"))
                            .map(|h| h.value.to_string()),
                        body: serde_json::from_slice(&body).unwrap_or(serde_json::Value::Null),
                    };
                    let listed = list_answer(&record.path);
                    let ((status, content_type, bytes), extra) = match listed {
                        Some(body) => {
                            lists.lock().unwrap().push(record.path.clone());
                            ((200, "application/json", body.into_bytes()), Vec::new())
                        }
                        None => {
                            let answer = reply(&record);
                            seen.lock().unwrap().push(record);
                            answer
                        }
                    };
                    let header =
                        tiny_http::Header::from_bytes("Content-Type", content_type).unwrap();
                    let mut response = tiny_http::Response::from_data(bytes)
                        .with_status_code(status)
                        .with_header(header);
                    for (name, value) in extra {
                        response = response
                            .with_header(tiny_http::Header::from_bytes(name, value).unwrap());
                    }
                    let _ = request.respond(response);
                }
            })
        };
        Self {
            url,
            seen,
            lists,
            server,
            thread: Some(thread),
        }
    }

    /// The requests the closure answered.
    pub fn seen(&self) -> Vec<Seen> {
        self.seen.lock().unwrap().clone()
    }

    /// The paths of the list requests answered by the server itself.
    pub fn lists_seen(&self) -> Vec<String> {
        self.lists.lock().unwrap().clone()
    }
}

impl Drop for FakeA1111 {
    fn drop(&mut self) {
        self.server.unblock();
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// A PNG gradient of the given size.
pub fn ramp_png(width: u32, height: u32) -> Vec<u8> {
    let image = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([
            (x * 255 / width.max(1)) as u8,
            (y * 255 / height.max(1)) as u8,
            128,
        ])
    });
    let mut bytes = Vec::new();
    image::DynamicImage::ImageRgb8(image)
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
    bytes
}

/// The lists a web UI with the ControlNet extension answers, by path (with
/// or without a query), as the real ones shape them.
pub fn list_answer(path: &str) -> Option<String> {
    let dir = "/home/user/stable-diffusion-webui/models/Stable-diffusion";
    let path = path.split('?').next().unwrap_or(path);
    let body = match path {
        "/sdapi/v1/sd-models" => serde_json::json!([
            {"title": "v1-5-pruned-emaonly.safetensors [6ce0161689]", "model_name": "v1-5-pruned-emaonly",
             "hash": "6ce0161689", "sha256": "6ce0161689b3853acaa03779ec93eafe75a02f4ced659bee03f50797806fa2fa",
             "filename": format!("{dir}/v1-5-pruned-emaonly.safetensors"), "config": null},
        ]),
        "/controlnet/model_list" => serde_json::json!({"model_list": [
            "control_v11e_sd15_shuffle [526bfdae]",
            "control_v11f1p_sd15_depth [cfd03158]",
            "control_v11p_sd15_normalbae [316696f1]",
        ]}),
        "/controlnet/module_list" => {
            serde_json::json!({
                "module_list": ["none", "depth_midas", "normal_bae", "shuffle", "reference_only"],
                "module_detail": {
                    "none": {"model_free": false, "sliders": []},
                    "depth_midas": {"model_free": false, "sliders": []},
                    "normal_bae": {"model_free": false, "sliders": []},
                    "shuffle": {"model_free": false, "sliders": []},
                    "reference_only": {"model_free": true, "sliders": []},
                },
            })
        }
        _ => return None,
    };
    Some(body.to_string())
}

/// The web UI's `info` for a txt2img request that ran `v1-5-pruned-emaonly`
/// with every ControlNet unit of the request: `ControlNet N` entries in
/// `extra_generation_params`, as the extension writes them.
pub fn a1111_info(seen: &Seen) -> serde_json::Value {
    let units = seen.body["alwayson_scripts"]["controlnet"]["args"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let mut params = serde_json::Map::new();
    for (i, unit) in units.iter().enumerate() {
        params.insert(
            format!("ControlNet {i}"),
            serde_json::json!(format!(
                "Module: {}, Model: {}, Weight: {}, Resize Mode: {}, Processor Res: 512, Threshold A: 0.5, \
                 Threshold B: 0.5, Guidance Start: {}, Guidance End: {}, Pixel Perfect: False, Control Mode: {}",
                unit["module"].as_str().unwrap_or(""),
                unit["model"].as_str().unwrap_or(""),
                unit["weight"],
                unit["resize_mode"].as_str().unwrap_or(""),
                unit["guidance_start"],
                unit["guidance_end"],
                unit["control_mode"].as_str().unwrap_or(""),
            )),
        );
    }
    serde_json::json!({
        "prompt": seen.body["prompt"], "seed": seen.body["seed"],
        "width": seen.body["width"], "height": seen.body["height"],
        "sampler_name": seen.body["sampler_name"], "steps": seen.body["steps"],
        "sd_model_name": "v1-5-pruned-emaonly", "sd_model_hash": "6ce0161689",
        "extra_generation_params": params, "index_of_first_image": 0,
        "version": "v1.10.1",
    })
}

/// A successful txt2img answer of the requested size: the image, one detect
/// map per ControlNet unit, and [`a1111_info`] with the fields of `info`
/// set over it.
pub fn image_answer(seen: &Seen, info: &serde_json::Value) -> Answer {
    let width = seen.body["width"].as_u64().unwrap_or(64) as u32;
    let height = seen.body["height"].as_u64().unwrap_or(64) as u32;
    let image = base64::engine::general_purpose::STANDARD.encode(ramp_png(width, height));
    let units = seen.body["alwayson_scripts"]["controlnet"]["args"]
        .as_array()
        .map_or(0, Vec::len);
    let mut images = vec![image.clone()];
    images.extend(std::iter::repeat_n(image, units));
    let mut full = a1111_info(seen);
    if let (Some(full), Some(given)) = (full.as_object_mut(), info.as_object()) {
        full.extend(given.clone());
    }
    let body = serde_json::json!({"images": images, "info": full.to_string()});
    (200, "application/json", body.to_string().into_bytes())
}

/// Writes a one-view `views.select` output under `dir`: `selection.json`
/// and `views/view-00_normal.png` (the normal map given, or a 64x64 ramp).
pub fn write_views(dir: &Path, normal: Option<&[u8]>) {
    std::fs::create_dir_all(dir.join("views")).unwrap();
    let selection = serde_json::json!({
        "views": [{"index": 0, "eye": [0.0, 1.0, 2.5], "target": [0.0, 0.0, 0.0], "fov": 40.0, "width": 64, "height": 64}],
        "parts": [{"index": 0, "name": "seat", "mask_id": 1, "view": 0}],
    });
    std::fs::write(dir.join("selection.json"), selection.to_string()).unwrap();
    let png = normal.map_or_else(|| ramp_png(64, 64), <[u8]>::to_vec);
    std::fs::write(dir.join("views/view-00_normal.png"), png).unwrap();
}

/// A workflow: a `command` stage publishing the fixture under `fixture` as
/// a `views.select` output, then `references.generate` against `url`.
pub fn references_workflow(fixture: &Path, url: &str, key_env: Option<&str>) -> String {
    let key = key_env.map_or(String::new(), |k| format!("api_key_env = \"{k}\"\n"));
    let f = fixture.display();
    format!(
        r#"
[workflow]
name = "refs"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"

[services.diffusion]
protocol = "a1111"
url = "{url}"
{key}max_retries = 0
request_timeout_s = 20

[stage.views]
kind = "command"
params = {{ argv = ["sh", "-c", "cp {f}/selection.json {{output.selection}} && cp {f}/views/*.png {{output.views}}/"], outputs = ["selection", "views"], output_types = {{ selection = "json", views = "images" }} }}

[stage.references]
kind = "references.generate"
service = "diffusion"
inputs = {{ selection = "views.selection", views = "views.views" }}
"#
    )
}
