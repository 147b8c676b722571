//! In-process HTTP servers on 127.0.0.1 for the adapter tests.
//!
//! [`Loopback`] is a tiny HTTP/1.1 server (one thread per connection,
//! `Connection: close` on every answer) that records each request and answers
//! through a handler. Faults are queued with [`Loopback::inject`] and consumed
//! one per request, before the handler runs: an error status with or without
//! `Retry-After`, a stall longer than the client's timeout, a body cut off
//! mid-way, a non-JSON body, or a cue passed to the handler (say
//! `wrong-size`) for protocol-specific faults. It is written on `std::net`
//! rather than a server crate because cutting a body off and closing the
//! socket needs control of the raw stream.
//!
//! The `fake_*` functions build servers that speak each protocol with canned
//! but realistic bodies (OpenAI chat completions, the A1111 API, ComfyUI's
//! upload/prompt/history/view, the matcher protocol of `docs/services.md`).

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD;
use image::{GrayImage, Luma, Rgb, RgbImage};
use serde_json::{Value, json};

/// One request as the server received it.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub method: String,
    /// The path without the query.
    pub path: String,
    /// The raw query string (without `?`).
    pub query: String,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
    /// The cue of a [`Fault::Cue`] consumed by this request.
    pub cue: Option<String>,
}

impl Recorded {
    /// A header's value, by case-insensitive name.
    pub fn header(&self, name: &str) -> Option<String> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.clone())
    }

    /// The body as JSON (panics: test helper).
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body).expect("request body is JSON")
    }

    /// A decoded query parameter.
    pub fn query_param(&self, name: &str) -> Option<String> {
        self.query.split('&').find_map(|pair| {
            let (k, v) = pair.split_once('=')?;
            (k == name).then(|| percent_decode(v))
        })
    }
}

/// An answer.
#[derive(Debug, Clone)]
pub struct Reply {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn json(status: u16, value: &Value) -> Self {
        Self::bytes(status, "application/json", value.to_string().into_bytes())
    }

    pub fn text(status: u16, text: &str) -> Self {
        Self::bytes(status, "text/plain", text.as_bytes().to_vec())
    }

    pub fn bytes(status: u16, content_type: &str, body: Vec<u8>) -> Self {
        Self {
            status,
            headers: vec![("Content-Type".into(), content_type.into())],
            body,
        }
    }

    pub fn with_header(mut self, name: &str, value: &str) -> Self {
        self.headers.push((name.into(), value.into()));
        self
    }
}

/// A fault applied to one request.
#[derive(Debug, Clone)]
pub enum Fault {
    /// Answer `status` (with `Retry-After: value` when given) instead of the handler.
    Status {
        status: u16,
        retry_after: Option<String>,
    },
    /// Answer `status` with `retry-after-ms`.
    RetryAfterMs { status: u16, ms: u64 },
    /// Answer `status` with this body instead of the handler.
    Body { status: u16, body: String },
    /// Wait this long, then answer normally (the client should time out first).
    Stall(Duration),
    /// Send the handler's answer with its full `Content-Length` but only half
    /// the body, then close.
    Truncated,
    /// Run the handler with this cue (protocol-specific faults).
    Cue(String),
}

type Handler = dyn Fn(&Recorded) -> Reply + Send + Sync;

struct Shared {
    handler: Box<Handler>,
    faults: Mutex<VecDeque<Fault>>,
    /// Faults for the requests to one path, consumed before `faults`.
    path_faults: Mutex<std::collections::HashMap<String, VecDeque<Fault>>>,
    requests: Mutex<Vec<Recorded>>,
    stop: AtomicBool,
}

/// A running loopback server; stopped on drop.
pub struct Loopback {
    port: u16,
    shared: Arc<Shared>,
    acceptor: Option<JoinHandle<()>>,
}

impl Loopback {
    /// Starts a server answering through `handler`.
    pub fn start(handler: impl Fn(&Recorded) -> Reply + Send + Sync + 'static) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind loopback");
        let port = listener.local_addr().expect("local addr").port();
        let shared = Arc::new(Shared {
            handler: Box::new(handler),
            faults: Mutex::new(VecDeque::new()),
            path_faults: Mutex::default(),
            requests: Mutex::new(Vec::new()),
            stop: AtomicBool::new(false),
        });
        let state = shared.clone();
        let acceptor = std::thread::spawn(move || {
            for stream in listener.incoming() {
                if state.stop.load(Ordering::SeqCst) {
                    break;
                }
                let Ok(stream) = stream else { continue };
                let state = state.clone();
                std::thread::spawn(move || serve(stream, &state));
            }
        });
        Self {
            port,
            shared,
            acceptor: Some(acceptor),
        }
    }

    /// `http://127.0.0.1:PORT`.
    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// Queues faults, applied to the next requests in order.
    pub fn inject(&self, faults: impl IntoIterator<Item = Fault>) {
        self.shared.faults.lock().unwrap().extend(faults);
    }

    /// Queues faults for the next requests to `path` only (the other
    /// requests, such as an adapter's checks, pass by).
    pub fn inject_at(&self, path: &str, faults: impl IntoIterator<Item = Fault>) {
        self.shared
            .path_faults
            .lock()
            .unwrap()
            .entry(path.to_string())
            .or_default()
            .extend(faults);
    }

    /// Every request received so far.
    pub fn requests(&self) -> Vec<Recorded> {
        self.shared.requests.lock().unwrap().clone()
    }

    /// The requests to `path`.
    pub fn requests_to(&self, path: &str) -> Vec<Recorded> {
        self.requests()
            .into_iter()
            .filter(|r| r.path == path)
            .collect()
    }
}

impl Drop for Loopback {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        // Wake the blocking accept so the thread sees the flag.
        let _ = TcpStream::connect(("127.0.0.1", self.port));
        if let Some(acceptor) = self.acceptor.take() {
            let _ = acceptor.join();
        }
    }
}

fn serve(mut stream: TcpStream, state: &Shared) {
    let Some(mut request) = read_request(&stream) else {
        return;
    };
    let targeted = state
        .path_faults
        .lock()
        .unwrap()
        .get_mut(&request.path)
        .and_then(VecDeque::pop_front);
    let fault = targeted.or_else(|| state.faults.lock().unwrap().pop_front());
    if let Some(Fault::Cue(cue)) = &fault {
        request.cue = Some(cue.clone());
    }
    state.requests.lock().unwrap().push(request.clone());
    let reply = match fault {
        Some(Fault::Status {
            status,
            retry_after,
        }) => {
            let reply = Reply::json(
                status,
                &json!({"error": {"message": format!("injected {status}"), "type": "server_error"}}),
            );
            match retry_after {
                Some(value) => reply.with_header("Retry-After", &value),
                None => reply,
            }
        }
        Some(Fault::RetryAfterMs { status, ms }) => {
            Reply::text(status, "slow down").with_header("retry-after-ms", &ms.to_string())
        }
        Some(Fault::Body { status, body }) => {
            Reply::bytes(status, "application/json", body.into_bytes())
        }
        Some(Fault::Stall(wait)) => {
            std::thread::sleep(wait);
            (state.handler)(&request)
        }
        Some(Fault::Truncated) => {
            let reply = (state.handler)(&request);
            let _ = write_reply(&mut stream, &reply, reply.body.len() / 2);
            let _ = stream.shutdown(Shutdown::Both);
            return;
        }
        Some(Fault::Cue(_)) | None => (state.handler)(&request),
    };
    let _ = write_reply(&mut stream, &reply, reply.body.len());
    let _ = stream.shutdown(Shutdown::Both);
}

fn read_request(stream: &TcpStream) -> Option<Recorded> {
    let mut reader = BufReader::new(stream.try_clone().ok()?);
    let mut line = String::new();
    reader.read_line(&mut line).ok()?;
    let mut words = line.split_whitespace();
    let method = words.next()?.to_string();
    let target = words.next()?.to_string();
    let mut headers = Vec::new();
    loop {
        let mut header = String::new();
        reader.read_line(&mut header).ok()?;
        let header = header.trim_end();
        if header.is_empty() {
            break;
        }
        let (k, v) = header.split_once(':')?;
        headers.push((k.trim().to_string(), v.trim().to_string()));
    }
    let length = headers
        .iter()
        .find(|(k, _)| k.eq_ignore_ascii_case("content-length"))
        .and_then(|(_, v)| v.parse::<usize>().ok())
        .unwrap_or(0);
    let mut body = vec![0; length];
    reader.read_exact(&mut body).ok()?;
    let (path, query) = match target.split_once('?') {
        Some((p, q)) => (p.to_string(), q.to_string()),
        None => (target, String::new()),
    };
    Some(Recorded {
        method,
        path,
        query,
        headers,
        body,
        cue: None,
    })
}

fn write_reply(stream: &mut TcpStream, reply: &Reply, send: usize) -> std::io::Result<()> {
    let mut head = format!(
        "HTTP/1.1 {} {}\r\nContent-Length: {}\r\nConnection: close\r\n",
        reply.status,
        reason(reply.status),
        reply.body.len()
    );
    for (k, v) in &reply.headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    stream.write_all(head.as_bytes())?;
    stream.write_all(&reply.body[..send])?;
    stream.flush()
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        404 => "Not Found",
        408 => "Request Timeout",
        429 => "Too Many Requests",
        500 => "Internal Server Error",
        502 => "Bad Gateway",
        503 => "Service Unavailable",
        _ => "Status",
    }
}

fn percent_decode(text: &str) -> String {
    let bytes = text.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b'+' => out.push(b' '),
            b'%' if i + 2 < bytes.len() => {
                let hex = std::str::from_utf8(&bytes[i + 1..i + 3]).unwrap_or("");
                match u8::from_str_radix(hex, 16) {
                    Ok(b) => {
                        out.push(b);
                        i += 2;
                    }
                    Err(_) => out.push(b'%'),
                }
            }
            b => out.push(b),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// Splits a `multipart/form-data` body into (name, filename, data) parts.
pub fn parse_multipart(body: &[u8], boundary: &str) -> Vec<(String, Option<String>, Vec<u8>)> {
    let delimiter = format!("--{boundary}");
    let mut parts = Vec::new();
    let mut sections = split_bytes(body, delimiter.as_bytes());
    sections.remove(0);
    for section in sections {
        if section.starts_with(b"--") {
            break;
        }
        let section = section.strip_prefix(b"\r\n").unwrap_or(section);
        let Some(split) = find(section, b"\r\n\r\n") else {
            continue;
        };
        let head = String::from_utf8_lossy(&section[..split]).into_owned();
        let mut data = section[split + 4..].to_vec();
        if data.ends_with(b"\r\n") {
            data.truncate(data.len() - 2);
        }
        let field = |key: &str| {
            let marker = format!("{key}=\"");
            let start = head.find(&marker)? + marker.len();
            let end = head[start..].find('"')? + start;
            Some(head[start..end].to_string())
        };
        parts.push((field("name").unwrap_or_default(), field("filename"), data));
    }
    parts
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

fn split_bytes<'a>(mut data: &'a [u8], delimiter: &[u8]) -> Vec<&'a [u8]> {
    let mut out = Vec::new();
    while let Some(at) = find(data, delimiter) {
        out.push(&data[..at]);
        data = &data[at + delimiter.len()..];
    }
    out.push(data);
    out
}

/// A PNG of a smooth colour ramp, base64-encoded.
pub fn ramp_png_base64(width: u32, height: u32) -> String {
    STANDARD.encode(png(&ramp(width, height)))
}

/// A smooth colour ramp (easy to recognise in a decoded answer).
pub fn ramp(width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        Rgb([
            (x * 255 / width.max(1)) as u8,
            (y * 255 / height.max(1)) as u8,
            128,
        ])
    })
}

pub fn png(image: &RgbImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .expect("encode png");
    out.into_inner()
}

pub fn gray_png(image: &GrayImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .expect("encode png");
    out.into_inner()
}

/// Decodes a base64 PNG from a request (panics: test helper).
pub fn decode_b64_png(text: &str) -> image::DynamicImage {
    let bytes = STANDARD.decode(text).expect("base64");
    image::load_from_memory(&bytes).expect("png")
}

/// An OpenAI-style chat completions server. It answers `reply_content` and
/// counts tokens the way the API reports them; the cue `no-content` answers a
/// refusal.
pub fn fake_openai(reply_content: &'static str) -> Loopback {
    Loopback::start(move |req| {
        if req.path != "/v1/chat/completions" || req.method != "POST" {
            return Reply::json(
                404,
                &json!({"error": {"message": "Invalid URL", "type": "invalid_request_error"}}),
            );
        }
        let body = req.json();
        let refusal = req.cue.as_deref() == Some("no-content");
        let message = if refusal {
            json!({"role": "assistant", "content": null, "refusal": "I can't help with that."})
        } else {
            json!({"role": "assistant", "content": reply_content, "refusal": null})
        };
        Reply::json(
            200,
            &json!({
                "id": "chatcmpl-B9MBs8CjcvOU2jLn4n570S5qMJKcT",
                "object": "chat.completion",
                "created": 1741569952,
                "model": format!("{}-2024-08-06", body["model"].as_str().unwrap_or("model")),
                "choices": [{
                    "index": 0,
                    "message": message,
                    "logprobs": null,
                    "finish_reason": "stop"
                }],
                "usage": {
                    "prompt_tokens": 1117,
                    "completion_tokens": 46,
                    "total_tokens": 1163,
                    "prompt_tokens_details": {"cached_tokens": 0, "audio_tokens": 0},
                    "completion_tokens_details": {"reasoning_tokens": 0}
                },
                "service_tier": "default",
                "system_fingerprint": "fp_fc9f1d7035"
            }),
        )
    })
}

/// The checkpoints [`fake_a1111`] lists at `GET /sdapi/v1/sd-models`, as the
/// web UI does (`title`, `model_name`, `hash`, `sha256`, `filename`, `config`);
/// the first one is loaded at start.
pub fn a1111_checkpoints() -> Value {
    let dir = "/home/user/stable-diffusion-webui/models/Stable-diffusion";
    json!([
        {"title": "v1-5-pruned-emaonly.safetensors [6ce0161689]", "model_name": "v1-5-pruned-emaonly",
         "hash": "6ce0161689", "sha256": "6ce0161689b3853acaa03779ec93eafe75a02f4ced659bee03f50797806fa2fa",
         "filename": format!("{dir}/v1-5-pruned-emaonly.safetensors"), "config": null},
        {"title": "sd15.safetensors [e1441589a6]", "model_name": "sd15",
         "hash": "e1441589a6", "sha256": "e1441589a6f3c5a53f5f54d0975a18a7feb7cdf0b0dee276dfc3331ae376a053",
         "filename": format!("{dir}/sd15.safetensors"), "config": null},
        {"title": "xl/sd_xl_base_1.0.safetensors [31e35c80fc]", "model_name": "xl_sd_xl_base_1.0",
         "hash": "31e35c80fc", "sha256": "31e35c80fc4829d14f90153f4c74cd59c90b779f6afe05a74cd6120b893f7e5b",
         "filename": format!("{dir}/xl/sd_xl_base_1.0.safetensors"), "config": null},
    ])
}

/// `GET /controlnet/model_list` of [`fake_a1111`]: `name [hash]`, as the
/// extension lists its models.
pub fn a1111_controlnet_models() -> Value {
    json!({"model_list": [
        "control_v11e_sd15_shuffle [526bfdae]",
        "control_v11f1p_sd15_depth [cfd03158]",
        "control_v11p_sd15_canny [d14c016b]",
        "control_v11p_sd15_normalbae [316696f1]",
    ]})
}

/// `GET /controlnet/module_list` of [`fake_a1111`] (names, or the UI labels
/// with `alias_names=true`), with `module_detail`.
pub fn a1111_controlnet_modules(alias_names: bool) -> Value {
    // (name, label, model_free)
    let modules = [
        ("none", "none", false),
        ("canny", "canny", false),
        ("depth_midas", "depth_midas", false),
        ("normal_bae", "normal_bae", false),
        ("shuffle", "shuffle", false),
        ("reference_only", "reference_only", true),
        ("reference_adain", "reference_adain", true),
        ("invert", "invert (from white bg & black line)", false),
    ];
    let pick = |m: &(&'static str, &'static str, bool)| -> &'static str {
        if alias_names { m.1 } else { m.0 }
    };
    let detail: serde_json::Map<String, Value> = modules
        .iter()
        .map(|m| {
            (
                pick(m).to_string(),
                json!({"model_free": m.2, "sliders": []}),
            )
        })
        .collect();
    json!({"module_list": modules.iter().map(pick).collect::<Vec<_>>(), "module_detail": detail})
}

/// An A1111 web UI with the ControlNet extension, answering the way the real
/// ones do, quirks included: `GET /sdapi/v1/sd-models` and the extension's
/// `/controlnet/model_list` and `/controlnet/module_list`; `POST
/// /sdapi/v1/txt2img` answers a ramp of the requested size, then one detect
/// map per unit that ran, and `info` as the web UI's JSON string. An unknown
/// `sd_model_checkpoint` is dropped silently (the loaded model is used), a
/// unit with an unknown module stops every unit (no `ControlNet N` entries,
/// no maps) and a unit whose model is not listed stops them after the
/// entries were written (no maps). Cues: `wrong-size` (an image 8 px
/// narrower), `bad-base64`, `other-model` (runs the loaded model whatever was
/// asked), `no-detect-maps` (the units fail as with a model of another SD
/// version).
pub fn fake_a1111() -> Loopback {
    let loaded = Arc::new(Mutex::new(0usize));
    Loopback::start(move |req| {
        let checkpoints = a1111_checkpoints();
        let checkpoints = checkpoints.as_array().expect("a list");
        match (req.method.as_str(), req.path.as_str()) {
            ("GET", "/sdapi/v1/sd-models") => return Reply::json(200, &json!(checkpoints)),
            ("GET", "/controlnet/model_list") => {
                return Reply::json(200, &a1111_controlnet_models());
            }
            ("GET", "/controlnet/module_list") => {
                let alias = req.query_param("alias_names").as_deref() == Some("true");
                return Reply::json(200, &a1111_controlnet_modules(alias));
            }
            ("POST", "/sdapi/v1/txt2img") => {}
            _ => return Reply::json(404, &json!({"detail": "Not Found"})),
        }
        let body = req.json();
        let width = body["width"].as_u64().unwrap_or(512) as u32;
        let height = body["height"].as_u64().unwrap_or(512) as u32;
        let cue = req.cue.as_deref();
        // The web UI's lookup of `sd_model_checkpoint`: exact aliases only.
        let wanted = body["override_settings"]["sd_model_checkpoint"].as_str();
        let mut loaded = loaded.lock().unwrap();
        if let Some(found) = wanted.and_then(|w| {
            checkpoints.iter().position(|c| {
                let stem = c["filename"]
                    .as_str()
                    .unwrap_or("")
                    .rsplit('/')
                    .next()
                    .unwrap_or("");
                let stem = stem.rsplit_once('.').map_or(stem, |(s, _)| s);
                [&c["title"], &c["model_name"], &c["hash"], &c["sha256"]]
                    .iter()
                    .any(|v| v.as_str() == Some(w))
                    || stem == w
                    || c["title"]
                        .as_str()
                        .and_then(|t| t.rsplit_once(" ["))
                        .map(|(n, _)| n)
                        == Some(w)
            })
        }) && cue != Some("other-model")
        {
            *loaded = found;
        }
        let model = &checkpoints[*loaded];
        let stem = model["filename"]
            .as_str()
            .unwrap_or("")
            .rsplit('/')
            .next()
            .unwrap_or("");
        let stem = stem.rsplit_once('.').map_or(stem, |(s, _)| s).to_string();
        let shown_width = if cue == Some("wrong-size") {
            width - 8
        } else {
            width
        };
        let mut images = vec![if cue == Some("bad-base64") {
            "iVBORw0KGgo!!!not-base64".to_string()
        } else {
            ramp_png_base64(shown_width, height)
        }];
        let units: Vec<Value> = body["alwayson_scripts"]["controlnet"]["args"]
            .as_array()
            .cloned()
            .unwrap_or_default();
        let modules = a1111_controlnet_modules(false);
        let models = a1111_controlnet_models();
        let known_module = |u: &Value| {
            modules["module_list"]
                .as_array()
                .unwrap()
                .contains(&u["module"])
        };
        let model_free = |u: &Value| {
            modules["module_detail"][u["module"].as_str().unwrap_or("")]["model_free"] == true
        };
        let known_model = |u: &Value| {
            let wanted = u["model"].as_str().unwrap_or("").to_lowercase();
            models["model_list"].as_array().unwrap().iter().any(|m| {
                let m = m.as_str().unwrap_or("");
                m.to_lowercase() == wanted
                    || m.rsplit_once(" [").map(|(n, _)| n.to_lowercase()) == Some(wanted.clone())
            })
        };
        let mut extra = serde_json::Map::new();
        if units.iter().all(known_module) {
            for (i, u) in units.iter().enumerate() {
                extra.insert(
                    format!("ControlNet {i}"),
                    json!(format!(
                        "Module: {}, Model: {}, Weight: {}, Resize Mode: {}, Processor Res: 512, Threshold A: 0.5, Threshold B: 0.5, Guidance Start: {}, Guidance End: {}, Pixel Perfect: {}, Control Mode: {}",
                        u["module"].as_str().unwrap_or(""), u["model"].as_str().unwrap_or(""), u["weight"],
                        u["resize_mode"].as_str().unwrap_or(""), u["guidance_start"], u["guidance_end"],
                        if u["pixel_perfect"] == true { "True" } else { "False" },
                        u["control_mode"].as_str().unwrap_or(""),
                    )),
                );
            }
            let ran = units.iter().all(|u| model_free(u) || known_model(u))
                && cue != Some("no-detect-maps")
                && body["override_settings"]["control_net_no_detectmap"] != true;
            if ran {
                images.extend(units.iter().map(|_| ramp_png_base64(width, height)));
            }
        }
        let info = json!({
            "prompt": body["prompt"], "all_prompts": [body["prompt"]],
            "negative_prompt": body["negative_prompt"], "all_negative_prompts": [body["negative_prompt"]],
            "seed": body["seed"], "all_seeds": [body["seed"]], "subseed": 1785541385, "all_subseeds": [1785541385],
            "subseed_strength": 0, "width": width, "height": height,
            "sampler_name": body["sampler_name"], "cfg_scale": body["cfg_scale"], "steps": body["steps"],
            "batch_size": 1, "restore_faces": false, "face_restoration_model": null,
            "sd_model_name": stem, "sd_model_hash": model["hash"],
            "sd_vae_name": null, "sd_vae_hash": null, "seed_resize_from_w": -1, "seed_resize_from_h": -1,
            "denoising_strength": null, "extra_generation_params": extra, "index_of_first_image": 0,
            "infotexts": [format!("{}\nSteps: {}, Model: {stem}", body["prompt"].as_str().unwrap_or(""), body["steps"])],
            "styles": [], "job_timestamp": "20250101120000", "clip_skip": 1,
            "is_using_inpainting_conditioning": false, "version": "v1.10.1",
        });
        Reply::json(
            200,
            &json!({"images": images, "parameters": body, "info": info.to_string()}),
        )
    })
}

/// A ComfyUI server: uploads are stored, a queued graph finishes after one
/// pending poll, its `SaveImage` output is a ramp of the graph's latent size
/// (`EmptyLatentImage`, or the `ImageScale` of a reference-only graph). It
/// takes the `prompt_id` it is sent, as servers since 2025 do (unless made
/// with [`fake_comfyui_with`]`(false, ..)`), lists jobs at `GET /queue` and
/// `GET /history`, and has the `ReferenceOnlySimple` node when asked to.
/// Cues on `POST /prompt`: `node-error` (a 400 with `node_errors`),
/// `exec-error` (the job fails), `never` (the job never finishes),
/// `wrong-size`.
pub fn fake_comfyui() -> Loopback {
    fake_comfyui_with(true, false)
}

/// [`fake_comfyui`], choosing whether it takes the client's `prompt_id` and
/// whether it has `ReferenceOnlySimple`.
pub fn fake_comfyui_with(takes_prompt_id: bool, reference_only: bool) -> Loopback {
    struct Job {
        width: u32,
        height: u32,
        polls: u32,
        cue: Option<String>,
        /// `[number, prompt_id, graph, extra_data, outputs]`, as queue and
        /// history items are.
        item: Value,
    }
    let jobs: Arc<Mutex<std::collections::BTreeMap<String, Job>>> = Arc::default();
    let next = Arc::new(AtomicU64::new(1));
    Loopback::start(move |req| {
        match (req.method.as_str(), req.path.as_str()) {
            ("GET", "/object_info/ReferenceOnlySimple") => {
                let info = if reference_only {
                    json!({"ReferenceOnlySimple": {
                        "input": {"required": {"model": ["MODEL"], "reference": ["LATENT"],
                                  "batch_size": ["INT", {"default": 1, "min": 1, "max": 64}]}},
                        "input_order": {"required": ["model", "reference", "batch_size"]},
                        "output": ["MODEL", "LATENT"], "output_is_list": [false, false],
                        "output_name": ["MODEL", "LATENT"], "name": "ReferenceOnlySimple",
                        "display_name": "ReferenceOnlySimple", "description": "",
                        "python_module": "custom_nodes.ComfyUI_experiments",
                        "category": "custom_node_experiments", "output_node": false}})
                } else {
                    json!({})
                };
                Reply::json(200, &info)
            }
            ("GET", "/queue") => {
                let jobs = jobs.lock().unwrap();
                // A job is running until its second history poll.
                let running = |j: &&Job| j.cue.as_deref() == Some("never") || j.polls < 2;
                let running: Vec<&Value> = jobs.values().filter(running).map(|j| &j.item).collect();
                Reply::json(200, &json!({"queue_running": running, "queue_pending": []}))
            }
            ("GET", "/history") => {
                let jobs = jobs.lock().unwrap();
                let done: serde_json::Map<String, Value> = jobs
                    .iter()
                    .filter(|(_, j)| j.cue.as_deref() != Some("never") && j.polls >= 2)
                    .map(|(id, j)| (id.clone(), json!({"prompt": j.item, "outputs": {}, "status": {"status_str": "success", "completed": true, "messages": []}})))
                    .collect();
                Reply::json(200, &Value::Object(done))
            }
            ("POST", "/upload/image") => {
                let content_type = req.header("content-type").unwrap_or_default();
                let Some(boundary) = content_type.split("boundary=").nth(1) else {
                    return Reply::text(400, "expected multipart");
                };
                let parts = parse_multipart(&req.body, boundary);
                let Some((_, Some(filename), data)) = parts.iter().find(|p| p.0 == "image") else {
                    return Reply::text(400, "no image");
                };
                if image::load_from_memory(data).is_err() {
                    return Reply::text(400, "not an image");
                }
                Reply::json(
                    200,
                    &json!({"name": filename, "subfolder": "", "type": "input"}),
                )
            }
            ("POST", "/prompt") => {
                let body = req.json();
                if req.cue.as_deref() == Some("node-error") {
                    return Reply::json(
                        400,
                        &json!({
                            "error": {"type": "prompt_outputs_failed_validation", "message": "Prompt outputs failed validation", "details": "", "extra_info": {}},
                            "node_errors": {"5": {"errors": [{"type": "value_not_in_list", "message": "Value not in list", "details": "control_net_name: 'missing.pth' not in []"}], "class_type": "ControlNetLoader"}}
                        }),
                    );
                }
                let graph = &body["prompt"];
                let latent = graph
                    .as_object()
                    .and_then(|nodes| {
                        nodes.values().find(|n| {
                            n["class_type"] == "EmptyLatentImage" || n["class_type"] == "ImageScale"
                        })
                    })
                    .map(|n| n["inputs"].clone())
                    .unwrap_or(json!({}));
                let generated = format!(
                    "7b8c1e2a-0000-4000-8000-{:012}",
                    next.fetch_add(1, Ordering::SeqCst)
                );
                let id = match body["prompt_id"].as_str() {
                    Some(id) if takes_prompt_id => id.to_string(),
                    _ => generated,
                };
                let mut extra = body["extra_data"].clone();
                if extra.is_null() {
                    extra = json!({});
                }
                if let Some(client) = body.get("client_id") {
                    extra["client_id"] = client.clone();
                }
                jobs.lock().unwrap().insert(
                    id.clone(),
                    Job {
                        width: latent["width"].as_u64().unwrap_or(512) as u32,
                        height: latent["height"].as_u64().unwrap_or(512) as u32,
                        polls: 0,
                        cue: req.cue.clone(),
                        item: json!([3, id, graph, extra, ["10"]]),
                    },
                );
                Reply::json(
                    200,
                    &json!({"prompt_id": id, "number": 3, "node_errors": {}}),
                )
            }
            ("GET", path) if path.starts_with("/history/") => {
                let id = &path["/history/".len()..];
                let mut jobs = jobs.lock().unwrap();
                let Some(job) = jobs.get_mut(id) else {
                    return Reply::json(200, &json!({}));
                };
                job.polls += 1;
                if job.polls < 2 || job.cue.as_deref() == Some("never") {
                    return Reply::json(200, &json!({}));
                }
                let entry = if job.cue.as_deref() == Some("exec-error") {
                    json!({
                        "prompt": [3, id, {}, {}, ["9"]],
                        "outputs": {},
                        "status": {"status_str": "error", "completed": false, "messages": [
                            ["execution_start", {"prompt_id": id}],
                            ["execution_error", {"prompt_id": id, "node_id": "8", "node_type": "KSampler", "exception_message": "CUDA out of memory", "exception_type": "torch.OutOfMemoryError"}]
                        ]}
                    })
                } else {
                    let width = if job.cue.as_deref() == Some("wrong-size") {
                        job.width / 2
                    } else {
                        job.width
                    };
                    json!({
                        "prompt": [3, id, {}, {}, ["9"]],
                        "outputs": {"9": {"images": [{"filename": format!("texpro_{width}x{}_00001_.png", job.height), "subfolder": "", "type": "output"}]}},
                        "status": {"status_str": "success", "completed": true, "messages": [["execution_start", {"prompt_id": id}], ["execution_success", {"prompt_id": id}]]},
                        "meta": {"9": {"node_id": "9", "display_node": "9"}}
                    })
                };
                Reply::json(200, &json!({ id: entry }))
            }
            ("GET", "/view") => {
                let filename = req.query_param("filename").unwrap_or_default();
                // texpro_{w}x{h}_00001_.png
                let size = filename
                    .strip_prefix("texpro_")
                    .and_then(|rest| rest.split('_').next())
                    .and_then(|wh| wh.split_once('x'))
                    .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)));
                match size {
                    Some((w, h)) if req.query_param("type").as_deref() == Some("output") => {
                        Reply::bytes(200, "image/png", png(&ramp(w, h)))
                    }
                    _ => Reply::text(404, "404: Not Found"),
                }
            }
            _ => Reply::text(404, "404: Not Found"),
        }
    })
}

/// A matcher server for the protocol of `docs/services.md`: the mask is the
/// target's pixels brighter than mid-grey. Cues: `wrong-size`, `no-mask`.
pub fn fake_matcher() -> Loopback {
    Loopback::start(|req| {
        if req.path != "/match" || req.method != "POST" {
            return Reply::json(404, &json!({"error": "not found"}));
        }
        let body = req.json();
        for field in ["reference_image", "reference_mask", "target_image"] {
            if !body[field].is_string() {
                return Reply::json(400, &json!({"error": format!("missing `{field}`")}));
            }
        }
        if req.cue.as_deref() == Some("no-mask") {
            return Reply::json(200, &json!({"masks": []}));
        }
        let target = decode_b64_png(body["target_image"].as_str().unwrap_or_default()).to_luma8();
        let (w, h) = target.dimensions();
        let w = if req.cue.as_deref() == Some("wrong-size") {
            w + 1
        } else {
            w
        };
        let mask = GrayImage::from_fn(w, h, |x, y| {
            let v = target.get_pixel(x.min(target.width() - 1), y)[0];
            Luma([if v > 127 { 255 } else { 0 }])
        });
        Reply::json(
            200,
            &json!({"mask": STANDARD.encode(gray_png(&mask)), "score": 0.93}),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percent_decoding() {
        assert_eq!(percent_decode("a%20b+c%2Fd"), "a b c/d");
        assert_eq!(percent_decode("100%"), "100%");
    }
}
