//! A stand-in AUTOMATIC1111 server on 127.0.0.1 for the CLI tests, and the
//! `views.select`-shaped fixture that `references.generate` reads.
//!
//! The server records every request (path, `Authorization` header, JSON body)
//! and answers through a closure, so a test decides per request whether to
//! answer with an image, an error that echoes the caller's key, or a body from
//! the corpus of bad replies.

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
        let server = Arc::new(tiny_http::Server::http("127.0.0.1:0").unwrap());
        let url = format!("http://{}", server.server_addr().to_ip().unwrap());
        let seen = Arc::new(Mutex::new(Vec::new()));
        let thread = {
            let (server, seen) = (server.clone(), seen.clone());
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
                    let ((status, content_type, bytes), extra) = reply(&record);
                    seen.lock().unwrap().push(record);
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
            server,
            thread: Some(thread),
        }
    }

    pub fn seen(&self) -> Vec<Seen> {
        self.seen.lock().unwrap().clone()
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

/// A successful txt2img answer of the requested size, with `info` as given.
pub fn image_answer(seen: &Seen, info: &serde_json::Value) -> Answer {
    let width = seen.body["width"].as_u64().unwrap_or(64) as u32;
    let height = seen.body["height"].as_u64().unwrap_or(64) as u32;
    let image = base64::engine::general_purpose::STANDARD.encode(ramp_png(width, height));
    let body = serde_json::json!({"images": [image], "info": info.to_string()});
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
