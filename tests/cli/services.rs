//! Services through the CLI: a workflow whose `references` stage calls an
//! A1111 server on loopback with an API key. The key must appear nowhere the
//! run writes (cache, out folder, ledger, stdout, stderr), even when the
//! server echoes it in an error; a rerun is cached; switching the service's
//! protocol changes the key. A 200 that did not do what was asked (another
//! model, ControlNet units that did not run) fails the stage and leaves
//! nothing in the cache; a wrong ControlNet model fails before any image.

use std::path::Path;

use crate::fake_a1111::{FakeA1111, image_answer};
use crate::support::{Project, sweethome3d, tree};

const SECRET: &str = "sk-texpro-test-SECRET-5f1e9a77c0d2";
const KEY_VAR: &str = "TEXPRO_TEST_DIFFUSION_KEY";

/// An A1111 stand-in: answers the lists as the web UI does, and a ramp of
/// the requested size with its detect maps and `info`, except for prompts
/// containing `REJECT`, which get a 401 that echoes the key it was sent (as
/// careless servers do).
fn a1111_server() -> FakeA1111 {
    FakeA1111::start(|seen| {
        if seen.body["prompt"]
            .as_str()
            .unwrap_or("")
            .contains("REJECT")
        {
            let auth = seen.authorization.clone().unwrap_or_default();
            let body = format!("{{\"detail\": \"invalid credentials: {auth}\"}}");
            return (401, "application/json", body.into_bytes());
        }
        image_answer(seen, &serde_json::json!({}))
    })
}

/// `views.select`'s outputs for two views, written by a `command` stage.
fn write_views(project: &Project) {
    let dir = project.path("fixture/views");
    std::fs::create_dir_all(&dir).unwrap();
    for view in [8usize, 11] {
        let normal = image::RgbImage::from_fn(32, 32, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 8) as u8, 200])
        });
        normal
            .save(dir.join(format!("view-{view:02}_normal.png")))
            .unwrap();
    }
    let camera = |index: usize| {
        serde_json::json!({"index": index, "eye": [0.0, 1.0, 2.5], "target": [0.0, 0.0, 0.0],
                           "up": [0.0, 1.0, 0.0], "fov": 40.0, "width": 32, "height": 32})
    };
    let selection = serde_json::json!({
        "views": [camera(8), camera(11)],
        "parts": [{"index": 0, "mask_id": 1, "name": "seat", "view": 8}],
    });
    project.file("fixture/selection.json", &selection.to_string());
}

fn workflow(project: &Project, url: &str) {
    let fixture = project.path("fixture");
    project.file(
        "items.jsonl",
        "{\"id\": \"good\", \"prompt\": \"a walnut chair\"}\n{\"id\": \"bad\", \"prompt\": \"REJECT this chair\"}\n",
    );
    project.file(
        "wf.toml",
        &format!(
            r#"
[workflow]
name = "secrets"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"

[services.diffusion]
protocol = "a1111"
url = "{url}"
checkpoint = "v1-5-pruned-emaonly.safetensors"
api_key_env = "{KEY_VAR}"
max_retries = 0

[stage.views]
kind = "command"
params = {{ argv = ["sh", "-c", "cp {fixture}/selection.json \"$1\" && cp {fixture}/views/*.png \"$2\"/", "sh", "{{output.selection}}", "{{output.views}}"], outputs = ["selection", "views"], output_types = {{ selection = "json", views = "images" }} }}

[stage.references]
kind = "references.generate"
inputs = {{ selection = "views.selection", views = "views.views" }}
service = "diffusion"
"#,
            fixture = fixture.display()
        ),
    );
}

fn contains(haystack: &[u8], needle: &str) -> bool {
    haystack
        .windows(needle.len())
        .any(|w| w == needle.as_bytes())
}

fn assert_no_secret(dir: &Path, what: &str) {
    for (file, bytes) in tree(dir) {
        assert!(
            !contains(&bytes, SECRET),
            "the key leaked into {what} `{file}`"
        );
        assert!(
            !contains(&bytes, &SECRET[10..]),
            "part of the key leaked into {what} `{file}`"
        );
    }
}

#[test]
fn the_api_key_never_reaches_the_cache_the_outputs_or_the_logs() {
    let project = Project::new();
    let server = a1111_server();
    write_views(&project);
    workflow(&project, &server.url);

    let run = project
        .command(&["run", "wf.toml", "--json"])
        .env(KEY_VAR, SECRET)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr),
    );
    assert!(
        !stdout.contains(SECRET) && !stderr.contains(SECRET),
        "stdout:\n{stdout}\nstderr:\n{stderr}"
    );
    // `views` ran once (its key does not depend on the item) and `references`
    // ran for `good`; `bad` failed there with the server's words, key redacted.
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(
        (
            summary["ran"].as_u64(),
            summary["cached"].as_u64(),
            summary["failed"].as_u64()
        ),
        (Some(2), Some(1), Some(1)),
        "{stdout}\n{stderr}"
    );
    let error = summary["failures"][0]["error"].as_str().unwrap();
    assert!(
        error.contains("http 401") && error.contains("Bearer [redacted]"),
        "{error}"
    );
    assert_no_secret(&project.path("cache"), "the cache");
    assert_no_secret(&project.path("out"), "the out folder");
    let shown = project
        .run(&["show", "wf.toml", "--item", "good", "--stage", "references"])
        .success();
    assert!(shown.stdout().contains("references"), "{}", shown.stdout());

    // Without the key the stage fails before sending, naming the variable.
    let run = project.run(&["run", "wf.toml", "--json", "--items", "bad"]);
    let summary = run.summary();
    assert!(
        summary["failures"][0]["error"]
            .as_str()
            .unwrap()
            .contains(KEY_VAR),
        "{summary}"
    );

    // A rerun with the key is cached for `good`; another protocol changes the key.
    let rerun = project
        .command(&["run", "wf.toml", "--json", "--items", "good"])
        .env(KEY_VAR, SECRET)
        .output()
        .unwrap();
    let summary: serde_json::Value = serde_json::from_str(
        String::from_utf8_lossy(&rerun.stdout)
            .lines()
            .last()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(
        (summary["ran"].as_u64(), summary["cached"].as_u64()),
        (Some(0), Some(2)),
        "{summary}"
    );
    let plan = project
        .run(&[
            "plan",
            "wf.toml",
            "--items",
            "good",
            "--service",
            "diffusion=synthetic",
        ])
        .success();
    assert!(
        plan.stdout().contains("run     good / references"),
        "{}",
        plan.stdout()
    );
    assert!(
        plan.stdout().contains("cached  good / views"),
        "{}",
        plan.stdout()
    );
}

#[test]
fn the_synthetic_backends_give_every_part_a_reference_and_a_noisy_mask() {
    let project = Project::new();
    let model = sweethome3d().join("chairWithCushion");
    for file in ["chairWithCushion.obj", "chairWithCushion.mtl"] {
        std::fs::copy(model.join(file), project.path(file)).unwrap();
    }
    project.file("items.jsonl", "{\"id\": \"chair\", \"mesh\": \"chairWithCushion.obj\", \"prompt\": \"a wooden chair with a cushion\"}\n");
    project.file(
        "wf.toml",
        r#"
[workflow]
name = "synthetic"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"

[services.diffusion]
protocol = "synthetic"

[services.matcher]
protocol = "synthetic"

[stage.load]
kind = "mesh.load"

[stage.views]
kind = "views.select"
inputs = { mesh = "load.mesh" }
params = { resolution = 128, threshold = 50, white_samples = 2 }

[stage.references]
kind = "references.generate"
service = "diffusion"
inputs = { selection = "views.selection", views = "views.views", mesh = "load.mesh" }

[stage.segment]
kind = "masks.segment"
service = "matcher"
inputs = { selection = "views.selection", views = "views.views", references = "references.references", truth = "references.truth" }
"#,
    );
    let run = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(run.counts(), (4, 0, 0, 0));
    let path_of = |stage: &str, output: &str| -> std::path::PathBuf {
        let shown = project
            .run(&["show", "wf.toml", "--item", "chair", "--stage", stage])
            .success();
        let line = shown
            .stdout()
            .lines()
            .find(|l| l.starts_with(output))
            .unwrap()
            .to_string();
        std::path::PathBuf::from(line.split('\t').nth(1).unwrap().trim())
    };
    let selection: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path_of("views", "selection")).unwrap())
            .unwrap();
    let references = path_of("references", "references");
    let masks = path_of("segment", "masks");
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(masks.join("masks.json")).unwrap()).unwrap();
    assert_eq!(index["synthetic"], true);
    let refs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(references.join("references.json")).unwrap())
            .unwrap();
    assert_eq!(refs["synthetic"], true);
    for part in selection["parts"].as_array().unwrap() {
        let (k, view) = (
            part["index"].as_u64().unwrap(),
            part["view"].as_u64().unwrap(),
        );
        assert!(
            references.join(format!("view_{view}.png")).is_file(),
            "{part}"
        );
        let entry = index["masks"]
            .as_array()
            .unwrap()
            .iter()
            .find(|m| m["part"] == k && m["view"] == view)
            .unwrap_or_else(|| panic!("no mask for {part}"));
        assert!(masks.join(entry["file"].as_str().unwrap()).is_file());
        // Noisy: the matched mask is not the rendered one.
        assert_ne!(entry["matched_pixels"], entry["rendered_pixels"], "{entry}");
    }
    let truth = path_of("references", "truth");
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(truth).unwrap()).unwrap();
    assert_eq!(truth["backend"], "synthetic");
    assert_eq!(
        truth["parts"].as_array().unwrap().len(),
        selection["parts"].as_array().unwrap().len()
    );

    let rerun = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(rerun.counts(), (0, 4, 0, 0));
    let plan = project
        .run(&["plan", "wf.toml", "--service", "diffusion=comfyui"])
        .success();
    assert!(
        plan.stdout().contains("run     chair / references"),
        "{}",
        plan.stdout()
    );
    assert!(
        plan.stdout().contains("run     chair / segment"),
        "{}",
        plan.stdout()
    );
    assert!(
        plan.stdout().contains("cached  chair / views"),
        "{}",
        plan.stdout()
    );
}

/// One item, one view, against `server`, naming a checkpoint the stand-in has.
fn checked_project(server: &FakeA1111) -> Project {
    let project = Project::new();
    crate::fake_a1111::write_views(&project.path("fixture"), None);
    project.file(
        "items.jsonl",
        "{\"id\": \"chair\", \"prompt\": \"a chair\"}\n",
    );
    let wf = crate::fake_a1111::references_workflow(&project.path("fixture"), &server.url, None)
        .replace(
            "max_retries = 0",
            "checkpoint = \"v1-5-pruned-emaonly.safetensors\"\nmax_retries = 0",
        );
    project.file("wf.toml", &wf);
    project
}

/// [`image_answer`] with `info` over the web UI's, without the detect maps:
/// what the web UI answers when the ControlNet units failed.
fn without_detect_maps(
    seen: &crate::fake_a1111::Seen,
    info: serde_json::Value,
) -> crate::fake_a1111::Answer {
    let (status, kind, body) = image_answer(seen, &info);
    let mut body: serde_json::Value = serde_json::from_slice(&body).unwrap();
    body["images"].as_array_mut().unwrap().truncate(1);
    (status, kind, body.to_string().into_bytes())
}

/// Runs the workflow, which must fail; the one failure's error.
fn failed_run(project: &Project) -> String {
    let run = project.run(&["run", "wf.toml", "--json"]);
    assert_eq!(run.code(), 1, "{}", run.stderr());
    run.summary()["failures"][0]["error"]
        .as_str()
        .unwrap()
        .to_string()
}

/// Whether the cache holds an entry for the `references` stage of `chair`.
fn references_cached(project: &Project) -> bool {
    let plan = project.run(&["plan", "wf.toml"]).success();
    plan.stdout().contains("cached  chair / references")
}

#[test]
fn an_unconditioned_200_fails_the_stage_and_caches_nothing() {
    // The web UI's answer when it silently used another model and the
    // ControlNet extension failed: an image of the right size, no detect maps.
    let server = FakeA1111::start(|seen| {
        without_detect_maps(
            seen,
            serde_json::json!({"sd_model_name": "sd_xl_base_1.0", "sd_model_hash": "31e35c80fc"}),
        )
    });
    let project = checked_project(&server);
    let error = failed_run(&project);
    assert!(
        error.contains("view 0: service `diffusion`: `POST")
            && error.contains("/sdapi/v1/txt2img` answered, but it ran checkpoint `sd_xl_base_1.0` (hash `31e35c80fc`), not the configured `v1-5-pruned-emaonly.safetensors`")
            && error.contains("the image is discarded"),
        "{error}"
    );
    assert!(!references_cached(&project), "nothing was cached");

    // The right model, but the units did not run (a ControlNet model of
    // another SD version): the same, for the detect maps.
    let server = FakeA1111::start(|seen| without_detect_maps(seen, serde_json::json!({})));
    let project = checked_project(&server);
    let error = failed_run(&project);
    assert!(
        error.contains("answered, but 0 of its 1 ControlNet unit(s) ran"),
        "{error}"
    );
    assert!(!references_cached(&project));

    // A faithful answer is cached.
    let good = FakeA1111::start(|seen| image_answer(seen, &serde_json::json!({})));
    let project = checked_project(&good);
    project.run(&["run", "wf.toml", "--json"]).success();
    assert!(references_cached(&project));
    assert_eq!(
        good.lists_seen(),
        [
            "/sdapi/v1/sd-models",
            "/controlnet/module_list",
            "/controlnet/model_list"
        ],
        "checked before the first call"
    );
}

#[test]
fn a_wrong_controlnet_model_fails_before_any_generation() {
    let server = FakeA1111::start(|seen| image_answer(seen, &serde_json::json!({})));
    let project = checked_project(&server);
    let wf = std::fs::read_to_string(project.path("wf.toml")).unwrap();
    project.file(
        "wf.toml",
        &format!("{wf}\n[services.diffusion.normal]\nmodel = \"control_v11p_sd21_normalbae\"\n"),
    );
    let error = failed_run(&project);
    assert!(
        error.contains("service `diffusion`: ControlNet model of unit `normal` (module `none`) `control_v11p_sd21_normalbae` is not on the server")
            && error.contains("closest: `control_v11p_sd15_normalbae [316696f1]`"),
        "{error}"
    );
    assert!(
        server.seen().is_empty(),
        "no txt2img was sent: {:?}",
        server.seen()
    );
    assert!(!references_cached(&project));
}

/// A txt2img that reached the server keeps running there: after a timeout it
/// is not sent again (a retry would queue the same GPU work twice).
#[test]
fn a_timed_out_txt2img_is_not_sent_twice() {
    let server = FakeA1111::start(|seen| {
        std::thread::sleep(std::time::Duration::from_millis(1500));
        image_answer(seen, &serde_json::json!({}))
    });
    let project = checked_project(&server);
    let wf = std::fs::read_to_string(project.path("wf.toml"))
        .unwrap()
        .replace(
            "max_retries = 0\nrequest_timeout_s = 20",
            "max_retries = 3\nrequest_timeout_s = 0.5",
        );
    project.file("wf.toml", &wf);
    let error = failed_run(&project);
    assert!(
        error.contains("gave no answer within 0.5 s after the request was sent; the server may still be generating, so it was not sent again"),
        "{error}"
    );
    // The server answers one request at a time: wait for the stalled one.
    std::thread::sleep(std::time::Duration::from_millis(1200));
    let sent: Vec<String> = server.seen().into_iter().map(|s| s.path).collect();
    assert_eq!(
        sent,
        ["/sdapi/v1/txt2img"],
        "sent once, though max_retries = 3"
    );
    assert!(!references_cached(&project));
}
