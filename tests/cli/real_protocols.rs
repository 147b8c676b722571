//! The shipped Sweet Home 3D workflow from `load` to `relight` with every
//! service on its real protocol (`a1111`, the `http` matcher, `openai-chat`)
//! against stand-in servers on loopback, on a real model of the Blend Swap
//! library packed as Debian ships it (a `.sh3f` zip; the run takes its first
//! item).
//!
//! The stand-ins are labelled as such: no diffusion model, no Matcher, no LLM
//! runs. Each answers in its protocol's real shapes with bodies a real server
//! could send: the diffusion stand-in shades the object the normal map shows
//! and appends one detect map per ControlNet unit, the matcher stand-in
//! answers the rendered part mask, pulled in by a pixel (the target is
//! pixel-aligned with the example here), and the chat stand-in names library
//! categories from the request's own schema. Costs are cut with `--set` as in
//! the demo tests, so the run takes seconds.

use std::path::{Path, PathBuf};

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD;
use serde_json::{Value, json};

use crate::fake_a1111::{Answer, FakeA1111, Seen};
use crate::support::Project;

/// A running stand-in: its base URL and the server kept alive with it.
pub struct StandIn {
    pub url: String,
    pub server: FakeA1111,
}

/// The checkpoint and ControlNet models the diffusion stand-in has installed,
/// as A1111 and the ControlNet extension list them (name, short hash).
const CHECKPOINT: (&str, &str) = ("v1-5-pruned-emaonly", "6ce0161689");
const CONTROLNET_MODELS: &[&str] = &[
    "control_v11p_sd15_normalbae [316696f1]",
    "control_v11f1p_sd15_depth [cfd03158]",
];
const CONTROLNET_MODULES: &[&str] = &[
    "none",
    "normal_bae",
    "depth_midas",
    "reference_only",
    "reference_adain",
];

/// An AUTOMATIC1111 web UI with the ControlNet extension (a stand-in: no model
/// runs). `GET /sdapi/v1/sd-models`, `/controlnet/model_list` and
/// `/controlnet/module_list` answer as the real server does; `POST
/// /sdapi/v1/txt2img` answers the requested size, the object of the normal
/// unit's map shaded over a light backdrop, followed by one detect map per
/// unit, and an `info` naming the checkpoint and every unit.
pub fn diffusion_stand_in() -> StandIn {
    let server = FakeA1111::start(|seen| match seen.path.as_str() {
        "/sdapi/v1/sd-models" => json_answer(&json!([{
            "title": format!("{}.safetensors [{}]", CHECKPOINT.0, CHECKPOINT.1),
            "model_name": CHECKPOINT.0,
            "hash": CHECKPOINT.1,
            "sha256": "6ce0161689b3853acaa03779ec93eafe75a02f4ced659bee03f50797806fa2fa",
            "filename": format!("/stable-diffusion-webui/models/Stable-diffusion/{}.safetensors", CHECKPOINT.0),
            "config": null
        }])),
        "/controlnet/model_list" => json_answer(&json!({ "model_list": CONTROLNET_MODELS })),
        "/controlnet/module_list" => json_answer(&json!({ "module_list": CONTROLNET_MODULES })),
        "/sdapi/v1/txt2img" => txt2img(seen),
        _ => error_answer(404, r#"{"detail":"Not Found"}"#),
    });
    StandIn {
        url: server.url.clone(),
        server,
    }
}

fn json_answer(value: &Value) -> Answer {
    (200, "application/json", value.to_string().into_bytes())
}

/// An error status with its JSON body, as the server words it.
fn error_answer(status: u16, body: &str) -> Answer {
    (status, "application/json", body.as_bytes().to_vec())
}

fn decode_png(text: &str) -> Option<image::DynamicImage> {
    let bytes = STANDARD.decode(text).ok()?;
    image::load_from_memory(&bytes).ok()
}

fn encode_png(image: &image::DynamicImage) -> String {
    let mut bytes = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut bytes, image::ImageFormat::Png)
        .expect("encode png");
    STANDARD.encode(bytes.into_inner())
}

fn txt2img(seen: &Seen) -> Answer {
    let body = &seen.body;
    let (Some(width), Some(height)) = (body["width"].as_u64(), body["height"].as_u64()) else {
        return error_answer(
            422,
            r#"{"detail":[{"loc":["body","width"],"msg":"field required","type":"value_error.missing"}]}"#,
        );
    };
    let (width, height) = (width as u32, height as u32);
    let units = body["alwayson_scripts"]["controlnet"]["args"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let Some(normal) = units
        .first()
        .and_then(|u| u["image"].as_str())
        .and_then(decode_png)
    else {
        return error_answer(
            500,
            r#"{"error":"RuntimeError","detail":"","body":"","errors":"ControlNet unit 0 has no image"}"#,
        );
    };
    let normal = image::imageops::resize(
        &normal.to_rgb8(),
        width,
        height,
        image::imageops::FilterType::Nearest,
    );
    let mut images = vec![encode_png(&image::DynamicImage::ImageRgb8(shade(&normal)))];
    let mut extra = serde_json::Map::new();
    for (n, unit) in units.iter().enumerate() {
        // The extension appends what each unit's preprocessor made of its image.
        let detected = unit["image"]
            .as_str()
            .and_then(decode_png)
            .unwrap_or_else(|| image::DynamicImage::ImageRgb8(normal.clone()));
        images.push(encode_png(&detected));
        extra.insert(
            format!("ControlNet {n}"),
            Value::String(format!(
                "Module: {}, Model: {}, Weight: {}, Resize Mode: {}, Processor Res: 512, Guidance Start: {}, Guidance End: {}, Pixel Perfect: {}, Control Mode: {}",
                unit["module"].as_str().unwrap_or("none"),
                unit["model"].as_str().unwrap_or("None"),
                unit["weight"],
                unit["resize_mode"].as_str().unwrap_or("Crop and Resize"),
                unit["guidance_start"],
                unit["guidance_end"],
                unit["pixel_perfect"],
                unit["control_mode"].as_str().unwrap_or("Balanced"),
            )),
        );
    }
    let seed = body["seed"].as_i64().unwrap_or(-1);
    let info = json!({
        "prompt": body["prompt"],
        "all_prompts": [body["prompt"]],
        "negative_prompt": body["negative_prompt"],
        "seed": seed,
        "all_seeds": [seed],
        "subseed": seed,
        "width": width,
        "height": height,
        "sampler_name": body["sampler_name"],
        "cfg_scale": body["cfg_scale"],
        "steps": body["steps"],
        "batch_size": 1,
        "sd_model_name": CHECKPOINT.0,
        "sd_model_hash": CHECKPOINT.1,
        "extra_generation_params": extra,
        "job_timestamp": "20261224031200",
        "version": "v1.10.1",
    });
    json_answer(&json!({"images": images, "parameters": body, "info": info.to_string()}))
}

/// The object of a `normalbae` map, lit from the upper left in a warm wood
/// tone with a grain, over a light grey backdrop (the map's background is the
/// normal facing the viewer).
fn shade(normal: &image::RgbImage) -> image::RgbImage {
    let light = [-0.4f32, 0.6, 0.7];
    let norm = (light.iter().map(|v| v * v).sum::<f32>()).sqrt();
    image::RgbImage::from_fn(normal.width(), normal.height(), |x, y| {
        let [r, g, b] = normal.get_pixel(x, y).0;
        if r.abs_diff(128) <= 1 && g.abs_diff(128) <= 1 && b >= 254 {
            return image::Rgb([228, 226, 222]);
        }
        let n = [r, g, b].map(|c| f32::from(c) / 127.5 - 1.0);
        let lambert = (n[0] * light[0] + n[1] * light[1] + n[2] * light[2]) / norm;
        let grain = 0.9 + 0.1 * ((x as f32 * 0.7 + y as f32 * 0.11).sin());
        let shade = (0.35 + 0.65 * lambert.max(0.0)) * grain;
        let tone = |c: f32| (c * shade).clamp(0.0, 255.0) as u8;
        image::Rgb([tone(168.0), tone(112.0), tone(66.0)])
    })
}

/// The Matcher the run segments with: `services/matcher/`'s server with its
/// stand-in model where Python with Pillow is there (always in CI, where
/// `TEXPRO_REQUIRE_MATCHER_SERVER` makes its absence a failure), else
/// [`matcher_stand_in`].
enum Matcher {
    Server(crate::matcher_server::StandInMatcher),
    Loopback(StandIn),
}

impl Matcher {
    fn start() -> Matcher {
        match crate::matcher_server::StandInMatcher::start("real_protocols") {
            Some(server) => Matcher::Server(server),
            None => Matcher::Loopback(matcher_stand_in()),
        }
    }

    fn url(&self) -> String {
        match self {
            Matcher::Server(server) => server.url().to_string(),
            Matcher::Loopback(stand_in) => stand_in.url.clone(),
        }
    }

    /// How many `/match` calls it answered.
    fn calls(&self) -> usize {
        match self {
            Matcher::Server(server) => server.health()["served"].as_u64().unwrap_or(0) as usize,
            Matcher::Loopback(stand_in) => stand_in
                .server
                .seen()
                .into_iter()
                .filter(|s| s.path == "/match")
                .count(),
        }
    }
}

/// A stand-in Matcher in Rust speaking the `http` protocol of
/// `docs/services.md`, for machines without the Python server's packages.
pub fn matcher_stand_in() -> StandIn {
    let server = FakeA1111::start(|seen| match seen.path.as_str() {
        "/health" => json_answer(&json!({"status": "ok", "model": "stand-in"})),
        "/match" => segment(&seen.body),
        _ => error_answer(404, r#"{"error":"not found"}"#),
    });
    StandIn {
        url: server.url.clone(),
        server,
    }
}

/// The part's rendered mask, eroded by one pixel, at the target's size.
fn segment(body: &Value) -> Answer {
    let field = |name: &str| body[name].as_str().and_then(decode_png);
    let (Some(_), Some(mask), Some(target)) = (
        field("reference_image"),
        field("reference_mask"),
        field("target_image"),
    ) else {
        return error_answer(
            400,
            r#"{"error":"expected base64 PNGs `reference_image`, `reference_mask`, `target_image`"}"#,
        );
    };
    let mask = image::imageops::resize(
        &mask.to_luma8(),
        target.width(),
        target.height(),
        image::imageops::FilterType::Nearest,
    );
    let inside = |x: i64, y: i64| {
        x >= 0
            && y >= 0
            && (x as u32) < mask.width()
            && (y as u32) < mask.height()
            && mask.get_pixel(x as u32, y as u32)[0] > 127
    };
    let eroded = image::GrayImage::from_fn(mask.width(), mask.height(), |x, y| {
        let (x, y) = (i64::from(x), i64::from(y));
        let keep = inside(x, y)
            && inside(x - 1, y)
            && inside(x + 1, y)
            && inside(x, y - 1)
            && inside(x, y + 1);
        image::Luma([if keep { 255 } else { 0 }])
    });
    json_answer(&json!({
        "mask": encode_png(&image::DynamicImage::ImageLuma8(eroded)),
        "score": 0.91,
    }))
}

/// OpenAI's chat completions API (a stand-in: no model runs). The reply names
/// the part and two categories from the request's own structured-output
/// schema, wood and metal where the library has them, in a completion body
/// with usage as the API reports it.
pub fn chat_stand_in() -> StandIn {
    let server = FakeA1111::start(|seen| {
        if seen.path != "/v1/chat/completions" {
            return error_answer(
                404,
                r#"{"error":{"message":"Invalid URL","type":"invalid_request_error","param":null,"code":null}}"#,
            );
        }
        let body = &seen.body;
        let allowed: Vec<&str> = body["response_format"]["json_schema"]["schema"]["properties"]
            ["categories"]["items"]["enum"]
            .as_array()
            .map(|names| names.iter().filter_map(Value::as_str).collect())
            .unwrap_or_default();
        let mut picked: Vec<&str> = ["wood", "metal"]
            .into_iter()
            .filter(|c| allowed.contains(c))
            .collect();
        if picked.is_empty() {
            picked = allowed.iter().copied().take(2).collect();
        }
        let content = json!({"part": "the marked part", "categories": picked}).to_string();
        json_answer(&json!({
            "id": "chatcmpl-AX3mT4f0sTuQjbyWbM1uUq3c7pKzR",
            "object": "chat.completion",
            "created": 1766545920,
            "model": format!("{}-2024-08-06", body["model"].as_str().unwrap_or("gpt-4o")),
            "choices": [{
                "index": 0,
                "message": {"role": "assistant", "content": content, "refusal": null},
                "logprobs": null,
                "finish_reason": "stop"
            }],
            "usage": {
                "prompt_tokens": 1021,
                "completion_tokens": 17,
                "total_tokens": 1038,
                "prompt_tokens_details": {"cached_tokens": 0, "audio_tokens": 0},
                "completion_tokens_details": {"reasoning_tokens": 0}
            },
            "service_tier": "default",
            "system_fingerprint": "fp_f9f4fb6dbf"
        }))
    });
    StandIn {
        url: server.url.clone(),
        server,
    }
}

/// The per-item stages of the shipped graph (besides the per-run `exemplars`).
const ITEM_STAGES: &[&str] = &[
    "load",
    "views",
    "references",
    "segment",
    "align",
    "agent",
    "match",
    "optimize",
    "export",
    "relight",
];

#[test]
fn the_shipped_workflow_runs_end_to_end_with_every_service_on_its_real_protocol() {
    let project = Project::new();
    let library = crate::datasets::sweethome3d_fixture(&project.path("furniture"));
    let (diffusion, matcher, chat) = (diffusion_stand_in(), Matcher::start(), chat_stand_in());
    let workflow = Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows/sweethome3d.toml");
    let mut args = crate::kill::demo_args(&workflow, &project);
    args.push("--json".into());
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let env = [
        (
            "SWEETHOME3D_ROOT",
            library.parent().unwrap().display().to_string(),
        ),
        ("A1111_URL", diffusion.url.clone()),
        ("MATCHER_URL", matcher.url()),
        ("AGENT_URL", format!("{}/v1", chat.url)),
        ("AGENT_MODEL", "gpt-4o".to_string()),
        ("OPENAI_API_KEY", "sk-stand-in-not-a-key".to_string()),
    ];
    let mut command = project.command(&args);
    command.envs(env.iter().map(|(k, v)| (k, v)));
    let run = crate::support::Run {
        output: command.output().unwrap(),
    }
    .success();
    let summary = run.summary();
    let (ran, cached, failed, skipped) = run.counts();
    // One item: every per-item stage and the per-run exemplars ran, none failed.
    assert_eq!(
        (ran, cached, failed, skipped),
        (ITEM_STAGES.len() as u64 + 1, 0, 0, 0),
        "{summary:#}\n{}",
        run.stderr()
    );

    // The ledger has every stage of the item ran, on the one item.
    let ledger = std::fs::read_to_string(summary["ledger"].as_str().unwrap()).unwrap();
    let events: Vec<Value> = ledger
        .lines()
        .map(|line| serde_json::from_str(line).unwrap())
        .collect();
    let ran = |stage: &str| -> Vec<String> {
        events
            .iter()
            .filter(|e| e["stage"] == stage && e["event"] == "ran")
            .map(|e| e["item"].as_str().unwrap_or("").to_string())
            .collect()
    };
    assert_eq!(ran("exemplars").len(), 1, "{ledger}");
    let items = ran("load");
    assert_eq!(items.len(), 1, "{ledger}");
    let item = items[0].clone();
    for stage in ITEM_STAGES {
        assert_eq!(
            ran(stage),
            std::slice::from_ref(&item),
            "stage `{stage}`:\n{ledger}"
        );
    }

    // What the stages made of the real protocols' answers, through `show`.
    let overrides: Vec<&str> = args
        .windows(2)
        .filter(|w| w[0] == "--set")
        .flat_map(|w| w.iter().copied())
        .collect();
    let output = |stage: &str, name: &str| -> PathBuf {
        let mut show = vec![
            "show",
            args[1],
            "--item",
            item.as_str(),
            "--stage",
            stage,
            "--json",
        ];
        show.extend(&overrides);
        let mut command = project.command(&show);
        command.envs(env.iter().map(|(k, v)| (k, v)));
        let shown = crate::support::Run {
            output: command.output().unwrap(),
        }
        .success();
        PathBuf::from(shown.summary()["outputs"][name].as_str().unwrap())
    };
    let read_json = |path: PathBuf| -> Value {
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
    };
    // Real references have no ground truth, and the stages after them coped.
    assert_eq!(read_json(output("references", "truth")), Value::Null);
    let answers = read_json(output("agent", "answers"));
    assert_eq!(answers["backend"], "openai-chat", "{answers:#}");
    let parts = answers["parts"].as_array().unwrap();
    assert!(!parts.is_empty(), "{answers:#}");
    let asked: Vec<&Value> = parts.iter().filter(|p| p["source"] != "unseen").collect();
    assert!(!asked.is_empty(), "no part was seen: {answers:#}");
    for part in asked {
        assert_eq!(
            part["source"], "agent",
            "the chat reply was not used: {part:#}"
        );
        assert_eq!(part["categories"][0], "wood", "{part:#}");
    }
    let masks = output("segment", "masks");
    let index = read_json(masks.join("masks.json"));
    assert_eq!(
        (&index["backend"], &index["synthetic"]),
        (&json!("http"), &json!(false)),
        "{index:#}"
    );
    for mask in index["masks"].as_array().unwrap() {
        assert!(
            masks.join(mask["file"].as_str().unwrap()).is_file(),
            "{mask}"
        );
    }

    // Every service was called on its real protocol.
    let txt2img = diffusion
        .server
        .seen()
        .into_iter()
        .filter(|s| s.path == "/sdapi/v1/txt2img")
        .count();
    assert!(txt2img >= 1, "no txt2img call");
    let matches = matcher.calls();
    assert!(
        matches >= 2,
        "the table's two parts were not both segmented: {matches} calls"
    );
    let chats: Vec<Seen> = chat
        .server
        .seen()
        .into_iter()
        .filter(|s| s.path == "/v1/chat/completions")
        .collect();
    assert!(!chats.is_empty(), "the agent was never asked");
    assert_eq!(
        chats[0].authorization.as_deref(),
        Some("Bearer sk-stand-in-not-a-key")
    );

    // The export and the relit previews are published.
    let out = project.path("out").join(&item);
    for file in crate::support::EXPORT_FILES
        .iter()
        .chain(&["relight/contact_sheet.png"])
    {
        assert!(out.join(file).is_file(), "out/{item}/{file} is missing");
    }
}
