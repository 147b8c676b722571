//! Property-based fuzzing (proptest; cargo-fuzz needs nightly) of the four
//! parsers that read user and model input: workflow files, OBJ/glTF/GLB
//! meshes, material graphs and agent replies.
//!
//! Each target mutates the seed files under `tests/fuzz/<target>/` (flipped
//! and inserted bytes, deletions, duplicated spans, splices of format
//! tokens) and checks two properties: the parser never panics, and when it
//! refuses the input its message names the input (the file name), so a user
//! can tell which file is bad. What a parser accepts must also be usable
//! (a loaded mesh passes `Mesh::check`, a graph evaluates to finite maps,
//! parsed categories come from the list). The seeds and every regression
//! found are replayed first, unmutated, on every run.
//!
//! Case counts: 96 per target by default (CI, a few seconds), 20 000 under
//! `TEXPRO_FULL_STRESS=1`, or `TEXPRO_FUZZ_CASES=N`.

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};

use proptest::prelude::*;
use proptest::test_runner::{Config, TestCaseError, TestRunner};

/// The seeds (and regressions) of one target.
fn seeds(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fuzz")
        .join(target);
    let mut out = Vec::new();
    for sub in [dir.clone(), dir.join("regressions")] {
        let Ok(entries) = std::fs::read_dir(&sub) else {
            continue;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_file() {
                let name = path.file_name().unwrap().to_string_lossy().into_owned();
                out.push((name, std::fs::read(&path).unwrap()));
            }
        }
    }
    out.sort();
    assert!(!out.is_empty(), "no seeds for `{target}`");
    out
}

fn cases() -> u32 {
    if let Some(n) = std::env::var("TEXPRO_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        return n;
    }
    crate::harness::scaled(96, 20_000) as u32
}

/// One edit of a byte string; positions wrap around its length.
#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Delete(usize, usize),
    Insert(usize, Vec<u8>),
    Duplicate(usize, usize),
    Truncate(usize),
    Token(usize, usize),
}

fn mutation(tokens: &'static [&'static str]) -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Mutation::Flip(p, b)),
        (any::<usize>(), 1usize..64).prop_map(|(p, n)| Mutation::Delete(p, n)),
        (
            any::<usize>(),
            proptest::collection::vec(any::<u8>(), 1..16)
        )
            .prop_map(|(p, b)| Mutation::Insert(p, b)),
        (any::<usize>(), 1usize..200).prop_map(|(p, n)| Mutation::Duplicate(p, n)),
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), 0..tokens.len()).prop_map(|(p, t)| Mutation::Token(p, t)),
    ]
}

fn apply(bytes: &mut Vec<u8>, m: &Mutation, tokens: &[&str]) {
    let at = |p: usize, len: usize| if len == 0 { 0 } else { p % (len + 1) };
    match m {
        Mutation::Flip(p, b) if !bytes.is_empty() => {
            let i = p % bytes.len();
            bytes[i] ^= b.max(&1);
        }
        Mutation::Flip(..) => {}
        Mutation::Delete(p, n) => {
            let start = at(*p, bytes.len());
            let end = (start + n).min(bytes.len());
            bytes.drain(start..end);
        }
        Mutation::Insert(p, b) => {
            let i = at(*p, bytes.len());
            bytes.splice(i..i, b.iter().copied());
        }
        Mutation::Duplicate(p, n) => {
            let start = at(*p, bytes.len());
            let end = (start + n).min(bytes.len());
            let span: Vec<u8> = bytes[start..end].to_vec();
            bytes.splice(end..end, span);
        }
        Mutation::Truncate(p) => {
            let i = at(*p, bytes.len());
            bytes.truncate(i);
        }
        Mutation::Token(p, t) => {
            let i = at(*p, bytes.len());
            bytes.splice(i..i, tokens[*t].bytes());
        }
    }
}

/// A seed index and the edits to make to it.
fn input(
    count: usize,
    tokens: &'static [&'static str],
) -> impl Strategy<Value = (usize, Vec<Mutation>)> {
    (0..count, proptest::collection::vec(mutation(tokens), 0..6))
}

/// Runs `check` on every seed as it is, then on `cases()` mutations of
/// them. `check` returns why a case is wrong; a panic is caught and is a
/// failure too, reported with the input that caused it.
fn fuzz(
    target: &str,
    tokens: &'static [&'static str],
    check: impl Fn(&str, &[u8]) -> Result<(), String>,
) {
    let seeds = seeds(target);
    let run = |name: &str, bytes: &[u8]| -> Result<(), String> {
        match std::panic::catch_unwind(AssertUnwindSafe(|| check(name, bytes))) {
            Ok(result) => result,
            Err(panic) => {
                let text = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                Err(format!("panicked: {text}"))
            }
        }
    };
    for (name, bytes) in &seeds {
        if let Err(why) = run(name, bytes) {
            panic!("{target} seed `{name}`: {why}");
        }
    }
    let mut runner = TestRunner::new(Config {
        cases: cases(),
        failure_persistence: None,
        ..Config::default()
    });
    let executions = std::cell::Cell::new(seeds.len() as u64);
    let result = runner.run(&input(seeds.len(), tokens), |(seed, edits)| {
        let mut bytes = seeds[seed].1.clone();
        for edit in &edits {
            apply(&mut bytes, edit, tokens);
        }
        executions.set(executions.get() + 1);
        run(&seeds[seed].0, &bytes).map_err(|why| {
            TestCaseError::fail(format!(
                "{why}\ninput ({} bytes): {:?}",
                bytes.len(),
                String::from_utf8_lossy(&bytes)
            ))
        })
    });
    eprintln!("fuzz `{target}`: {} executions", executions.get());
    if let Err(err) = result {
        panic!(
            "fuzz `{target}` found a failing input (add it under tests/fuzz/{target}/regressions/):\n{err}"
        );
    }
}

/// A scratch file holding one case, named so messages can be checked for it.
struct Scratch {
    dir: tempfile::TempDir,
}

impl Scratch {
    fn new() -> Self {
        Self {
            dir: tempfile::tempdir().unwrap(),
        }
    }

    fn write(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let path = self.dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        path
    }
}

const TOML_TOKENS: &[&str] = &[
    "[",
    "]",
    "{",
    "}",
    "=",
    "\"",
    "'''",
    "\n",
    ",",
    ".",
    "[[stage.x]]",
    "[stage.a]",
    "[stage.b.params]",
    "kind = \"command\"",
    "inputs = { x = \"a.r\" }",
    "extends = \"diamond.toml\"",
    "${ITEMS}",
    "${",
    "${A:-${B}}",
    "$$",
    "1e400",
    "nan",
    "-1",
    "99999999999999999999",
    "{output.r}",
    "{input.x}",
    "{param.p}",
    "{item.id}",
    "service = \"diffusion\"",
    "protocol = \"mock\"",
    "\u{feff}",
    "\0",
    "[workflow]",
    "name = \"../x\"",
    "seed = ",
    "outputs = [\"r\"]",
    "output_types = { r = \"dir\" }",
];

#[test]
fn fuzz_workflow_parser() {
    let scratch = Scratch::new();
    scratch.write("items.jsonl", b"{\"id\": \"a\"}\n");
    let env = |name: &str| (name == "ITEMS").then(|| "items.jsonl".to_string());
    fuzz("workflows", TOML_TOKENS, |name, bytes| {
        let path = scratch.write(name, bytes);
        let overrides = texpro_flow::workflow::Overrides::default();
        match texpro_flow::workflow::Workflow::load_with_env(&path, &overrides, &env) {
            Ok(workflow) => {
                // What validates must also describe itself.
                let _ = workflow.to_dot();
                Ok(())
            }
            Err(errors) => {
                let text = errors.to_string();
                if errors.0.is_empty() {
                    return Err("an error without a message".into());
                }
                if !text.contains(name) {
                    return Err(format!("the error does not name `{name}`: {text}"));
                }
                Ok(())
            }
        }
    });
}

const OBJ_TOKENS: &[&str] = &[
    "v ",
    "vt ",
    "vn ",
    "f ",
    "o ",
    "g ",
    "usemtl ",
    "mtllib ",
    "s off",
    "\n",
    "/",
    "//",
    " -1",
    " 0",
    " 99999999999999999999",
    " nan",
    " inf",
    " 1e39",
    " -0",
    "\\\n",
    "#",
    "\r\n",
    " 1/1/1",
];

const GLTF_TOKENS: &[&str] = &[
    "{",
    "}",
    "[",
    "]",
    ",",
    ":",
    "\"",
    "null",
    "-1",
    "4294967295",
    "1e308",
    "\"uri\": \"missing.bin\"",
    "\"count\": 99999999",
    "\"byteOffset\": 7",
    "\"componentType\": 5125",
    "\"mode\": 0",
    "glTF",
    "\"extensionsRequired\": [\"KHR_draco_mesh_compression\"]",
];

fn check_mesh(
    scratch: &Scratch,
    name: &str,
    bytes: &[u8],
    parse: fn(
        &[u8],
        &Path,
    ) -> Result<
        texpro_flow::geometry::source::SourceMesh,
        texpro_flow::geometry::GeometryError,
    >,
) -> Result<(), String> {
    let path = scratch.dir.path().join(name);
    let options = texpro_flow::geometry::LoadOptions {
        max_triangles: 20_000,
        ..Default::default()
    };
    let loaded = parse(bytes, &path)
        .and_then(|source| texpro_flow::geometry::load::process(source, &path, &options));
    match loaded {
        Ok((mesh, _)) => mesh
            .check()
            .map_err(|why| format!("a loaded mesh fails its own check: {why}")),
        Err(err) => {
            let text = err.to_string();
            if text.contains(name) {
                Ok(())
            } else {
                Err(format!("the error does not name `{name}`: {text}"))
            }
        }
    }
}

#[test]
fn fuzz_mesh_loading() {
    let scratch = Scratch::new();
    fuzz("meshes", OBJ_TOKENS, |name, bytes| {
        if name.ends_with(".obj") {
            check_mesh(&scratch, name, bytes, texpro_flow::geometry::obj::parse_obj)
        } else {
            Ok(())
        }
    });
    fuzz("meshes", GLTF_TOKENS, |name, bytes| {
        if name.ends_with(".gltf") || name.ends_with(".glb") {
            check_mesh(
                &scratch,
                name,
                bytes,
                texpro_flow::geometry::gltf_mesh::parse_gltf,
            )
        } else {
            Ok(())
        }
    });
}

const GRAPH_TOKENS: &[&str] = &[
    "[[node]]\nid = \"n\"\nop = \"blur\"\ninputs = { input = \"n\" }\n",
    "op = \"noise\"",
    "inputs = { input = \"",
    "params = { ",
    " = 1e308",
    " = -1e308",
    " = nan",
    "\"",
    "}",
    "[output]",
    "basecolor = ",
    "[0.5, 2, 0]",
    "op = \"blend\"",
    "octaves = 4000000000",
    "scale = 0",
    "seed = -1",
    "[[node]]",
    "\n",
];

#[test]
fn fuzz_graph_loader() {
    fuzz("graphs", GRAPH_TOKENS, |name, bytes| {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return Ok(()); // `Graph::load` reads text; non-UTF-8 is refused by the read.
        };
        match texpro_flow::material::graph::Graph::from_toml_str(text, name) {
            Ok(graph) => {
                let maps = graph.evaluate(8);
                let finite = [
                    &maps.basecolor,
                    &maps.normal,
                    &maps.roughness,
                    &maps.metallic,
                ]
                .into_iter()
                .chain(maps.height.as_ref())
                .all(|map| map.data.iter().all(|v| v.is_finite()));
                if finite {
                    Ok(())
                } else {
                    Err("a valid graph evaluates to non-finite maps".into())
                }
            }
            Err(err) => {
                let text = err.to_string();
                if text.contains(name) {
                    Ok(())
                } else {
                    Err(format!("the error does not name `{name}`: {text}"))
                }
            }
        }
    });
}

const REPLY_TOKENS: &[&str] = &[
    "{",
    "}",
    "[",
    "]",
    "\"",
    ",",
    ":",
    "```json\n",
    "```",
    "categories",
    "\"categories\": [",
    "wood",
    "Metal",
    "not wood",
    "no metal",
    "plastics",
    "Materials:",
    "\n",
    "\\u0000",
    "\\ud800",
    "1e999",
    "null",
    "{\"part\": ",
    "confidence",
    "🙂",
    "\u{0301}",
];

#[test]
fn fuzz_agent_reply_parser() {
    let categories = texpro_flow::agent::Categories::new(texpro_flow::agent::DEFAULT_CATEGORIES);
    fuzz("replies", REPLY_TOKENS, |_, bytes| {
        let text = String::from_utf8_lossy(bytes);
        match texpro_flow::agent::parse_reply(&text, &categories) {
            Ok(parsed) => {
                if parsed.categories.is_empty() {
                    return Err("a reply read with no categories".into());
                }
                if let Some(bad) = parsed.categories.iter().find(|c| !categories.contains(c)) {
                    return Err(format!("`{bad}` is not in the category list"));
                }
                let mut unique = parsed.categories.clone();
                unique.sort();
                unique.dedup();
                if unique.len() != parsed.categories.len() {
                    return Err(format!("repeated categories: {:?}", parsed.categories));
                }
                Ok(())
            }
            Err(err) => {
                if err.to_string().is_empty() {
                    Err("an empty error".into())
                } else {
                    Ok(())
                }
            }
        }
    });
}
