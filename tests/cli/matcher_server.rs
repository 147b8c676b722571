//! The Matcher server of `services/matcher/` under `cargo test`: its Python
//! tests (HTTP layer, decoding, sizes, error replies, against stand-in models),
//! and a run whose `masks.segment` talks to it over the `http` protocol with
//! its `shift` stand-in model, checked mask for mask.
//!
//! The server needs Python with Pillow (and pytest for its tests): `.ci/run`
//! installs `services/matcher/requirements-test.txt` into
//! `target/matcher-venv`. Without it these tests are skipped, loudly, except
//! under CI (`CI` set) or `TEXPRO_REQUIRE_MATCHER_SERVER=1`, where they fail.
//! [`StandInMatcher`] is the helper other tests use to get a server URL.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use crate::support::{Project, sweethome3d};

/// The server's folder in the checkout.
fn server_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("services/matcher")
}

/// Whether a missing Python environment fails the test instead of skipping it.
fn required() -> bool {
    let set =
        |name: &str| std::env::var(name).is_ok_and(|v| !v.is_empty() && v != "0" && v != "false");
    set("CI") || set("TEXPRO_REQUIRE_MATCHER_SERVER")
}

/// A Python that imports `modules`: `TEXPRO_MATCHER_PYTHON`, else the venv
/// `.ci/run` makes, else `python3`. `None` (after a loud skip notice) when
/// there is none and the tests are not required.
fn python(test: &str, modules: &str) -> Option<PathBuf> {
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/matcher-venv/bin/python");
    let candidates: Vec<PathBuf> = match std::env::var_os("TEXPRO_MATCHER_PYTHON") {
        Some(p) => vec![PathBuf::from(p)],
        None => vec![venv, PathBuf::from("python3")],
    };
    let found = candidates.into_iter().find(|python| {
        Command::new(python)
            .args(["-c", &format!("import {modules}")])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    });
    if found.is_none() {
        assert!(
            !required(),
            "{test}: no Python with {modules} for the Matcher server (CI or TEXPRO_REQUIRE_MATCHER_SERVER is set); \
             install it with `python3 -m venv target/matcher-venv && target/matcher-venv/bin/pip install -r services/matcher/requirements-test.txt` (as .ci/run does)"
        );
        eprintln!(
            "\n!!! SKIPPED {test}: no Python with {modules} for the Matcher server.\n\
             !!! Install it with `python3 -m venv target/matcher-venv && target/matcher-venv/bin/pip install -r services/matcher/requirements-test.txt` (as .ci/run does).\n"
        );
    }
    found
}

/// `services/matcher/server.py --stand-in shift` on 127.0.0.1, a free port:
/// a labelled fake model that answers the reference mask moved by the
/// request's `params` `dx`, `dy`. Killed on drop; it also stops by itself
/// when this process dies, since it exits when its standard input closes.
pub struct StandInMatcher {
    url: String,
    child: Child,
    _stdin: ChildStdin,
    _log: tempfile::NamedTempFile,
}

impl StandInMatcher {
    /// The running server, or `None` when Python is missing and the test may
    /// be skipped (the notice names `test`).
    pub fn start(test: &str) -> Option<Self> {
        let python = python(test, "PIL")?;
        let log = tempfile::NamedTempFile::new().unwrap();
        let mut child = Command::new(python)
            .arg(server_dir().join("server.py"))
            .args(["--stand-in", "shift", "--host", "127.0.0.1", "--port", "0"])
            .args(["--exit-on-stdin-eof", "--quiet"])
            .env("PYTHONDONTWRITEBYTECODE", "1")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(log.reopen().unwrap())
            .spawn()
            .expect("the Matcher server starts");
        let stdin = child.stdin.take().unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let Some(url) = line
            .strip_prefix("listening on ")
            .and_then(|rest| rest.split_whitespace().next())
        else {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "the Matcher server did not start: stdout {line:?}, stderr:\n{}",
                std::fs::read_to_string(log.path()).unwrap_or_default()
            );
        };
        Some(Self {
            url: url.to_string(),
            child,
            _stdin: stdin,
            _log: log,
        })
    }

    /// `http://127.0.0.1:PORT`, for `[services.matcher] url`.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The server's `GET /health` answer.
    pub fn health(&self) -> serde_json::Value {
        reqwest::blocking::get(format!("{}/health", self.url))
            .and_then(|r| r.error_for_status())
            .and_then(|r| r.json())
            .expect("GET /health")
    }
}

impl Drop for StandInMatcher {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn the_matcher_servers_python_tests_pass() {
    let test = "the_matcher_servers_python_tests_pass";
    let Some(python) = python(test, "PIL, pytest") else {
        return;
    };
    let output = Command::new(python)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .arg(server_dir().join("tests"))
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "the Matcher server's tests failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    // pytest exits 5 when it collects nothing; make sure something ran.
    assert!(stdout.contains(" passed"), "pytest ran no test:\n{stdout}");
}

/// The shift the test asks the stand-in for, in target pixels.
const SHIFT: (i64, i64) = (3, -2);

fn workflow(url: &str) -> String {
    format!(
        r#"
[workflow]
name = "matcher-http"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "items.jsonl"

[services.diffusion]
protocol = "synthetic"

[services.matcher]
protocol = "http"
url = "{url}"
version = "stand-in-shift"
params = {{ dx = {dx}, dy = {dy} }}

[stage.load]
kind = "mesh.load"

[stage.views]
kind = "views.select"
inputs = {{ mesh = "load.mesh" }}
params = {{ elevations = [30.0], azimuths = 4, resolution = 96, threshold = 20, white_samples = 1 }}

[stage.references]
kind = "references.generate"
service = "diffusion"
inputs = {{ selection = "views.selection", views = "views.views", mesh = "load.mesh" }}

[stage.segment]
kind = "masks.segment"
service = "matcher"
inputs = {{ selection = "views.selection", views = "views.views", references = "references.references" }}

[stage.align]
kind = "masks.align"
inputs = {{ selection = "views.selection", views = "views.views", segment = "segment.masks", references = "references.references" }}
"#,
        dx = SHIFT.0,
        dy = SHIFT.1
    )
}

/// The path `show` lists for `output` of `stage`.
fn shown(project: &Project, stage: &str, output: &str) -> PathBuf {
    let out = project
        .run(&["show", "wf.toml", "--item", "chair", "--stage", stage])
        .success()
        .stdout();
    let path = out
        .lines()
        .find_map(|l| l.strip_prefix(output)?.strip_prefix('\t'))
        .unwrap_or_else(|| panic!("`show` lists no `{output}` for {stage}:\n{out}"));
    PathBuf::from(path.trim())
}

#[test]
fn a_run_with_the_http_matcher_gets_the_servers_masks() {
    let Some(server) = StandInMatcher::start("a_run_with_the_http_matcher_gets_the_servers_masks")
    else {
        return;
    };
    let project = Project::new();
    let model = sweethome3d().join("chairWithCushion");
    for file in ["chairWithCushion.obj", "chairWithCushion.mtl"] {
        std::fs::copy(model.join(file), project.path(file)).unwrap();
    }
    project.file(
        "items.jsonl",
        "{\"id\": \"chair\", \"mesh\": \"chairWithCushion.obj\", \"prompt\": \"a wooden chair with a cushion\"}\n",
    );
    project.file("wf.toml", &workflow(server.url()));
    let run = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(run.counts(), (5, 0, 0, 0), "{}", run.stdout());

    let masks = shown(&project, "segment", "masks");
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(masks.join("masks.json")).unwrap()).unwrap();
    assert_eq!(index["backend"], "http");
    assert_eq!(index["synthetic"], false);
    let entries = index["masks"].as_array().unwrap();
    assert!(entries.len() >= 2, "{index:#}");
    // Every mask is one answer of the server: the server counted them, and
    // each is the part's rendered mask moved by the requested shift.
    assert_eq!(server.health()["served"], entries.len());
    assert_eq!(server.health()["stand_in"], true);
    let selection: serde_json::Value =
        serde_json::from_slice(&std::fs::read(shown(&project, "views", "selection")).unwrap())
            .unwrap();
    let views = shown(&project, "views", "views");
    for entry in entries {
        let (view, part) = (
            entry["view"].as_u64().unwrap(),
            entry["part"].as_u64().unwrap(),
        );
        let mask_id = selection["parts"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["index"] == part)
            .and_then(|p| p["mask_id"].as_u64())
            .unwrap_or_else(|| panic!("no part {part} in the selection"));
        let ids = image::open(views.join(format!("view-{view:02}_mask.png")))
            .unwrap()
            .to_luma16();
        let got = image::open(masks.join(entry["file"].as_str().unwrap()))
            .unwrap()
            .to_luma8();
        assert_eq!(got.dimensions(), ids.dimensions(), "{entry}");
        let (w, h) = (i64::from(ids.width()), i64::from(ids.height()));
        let mut rendered = 0;
        for (x, y, p) in got.enumerate_pixels() {
            let (sx, sy) = (i64::from(x) - SHIFT.0, i64::from(y) - SHIFT.1);
            let inside = (0..w).contains(&sx)
                && (0..h).contains(&sy)
                && u64::from(ids.get_pixel(sx as u32, sy as u32).0[0]) == mask_id;
            assert_eq!(
                p.0[0],
                if inside { 255 } else { 0 },
                "{entry} at ({x}, {y})"
            );
        }
        for p in ids.pixels() {
            rendered += u64::from(u64::from(p.0[0]) == mask_id);
        }
        assert_eq!(entry["rendered_pixels"], rendered, "{entry}");
    }
    // `align` read them: each part's Matcher mask there is the server's
    // answer for the part's assigned view.
    let aligned: serde_json::Value = serde_json::from_slice(
        &std::fs::read(shown(&project, "align", "masks").join("index.json")).unwrap(),
    )
    .unwrap();
    let parts = aligned["parts"].as_array().unwrap();
    assert!(!parts.is_empty(), "{aligned:#}");
    for part in parts {
        let entry = entries
            .iter()
            .find(|e| e["part"] == part["index"] && e["view"] == part["view"])
            .unwrap_or_else(|| panic!("no server mask for {part}"));
        assert_eq!(part["matcher_pixels"], entry["matched_pixels"], "{part}");
    }

    // A rerun is cached: no call reaches the server.
    let rerun = project.run(&["run", "wf.toml", "--json"]).success();
    assert_eq!(rerun.counts(), (0, 5, 0, 0));
    assert_eq!(server.health()["served"], entries.len());
}
