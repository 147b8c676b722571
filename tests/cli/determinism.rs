//! Determinism: given the workflow's seed, outputs do not depend on the
//! thread count, the scheduling, or which run computed them. This matters
//! beyond tidiness: a resumed run (after a kill) must give the same bytes
//! as an uninterrupted one, and two machines sharing a cache must agree.
//!
//! Where the pipeline was, or still is, not deterministic given the seed:
//!
//! - **Parallel float reductions** (fixed). A rayon `fold`/`reduce`, or a sum
//!   over "one chunk per thread", groups the additions by how the work was
//!   split, so the last bits depend on the thread count (`-j`, which sizes
//!   the pool item stages run in) and on scheduling. The material adjoints
//!   (`material::image::par_rows_sum`, `par_rows_multi`, `par_scatter`) now
//!   keep one accumulator per row or per one of a fixed number of bands and
//!   add them in order; the scene renderer's adjoint (`render::shade`,
//!   `Shaded::backward`) cut its pixels into `current_num_threads()` bands,
//!   and now into a fixed number (`ADJOINT_BANDS`, on the `optimize`
//!   branch). Everything else parallel writes disjoint pixels or rows
//!   (`par_chunks_mut`) or collects in order, and reduces serially.
//! - **Wall-clock timings in published files** (fixed). `materials.export`
//!   wrote `timings_s` into `provenance.json` and `preview.relight` wrote
//!   each image's render `seconds` into `relight/index.json`, so no two runs
//!   agreed byte for byte. The timings are now notes of the cache entry
//!   (`texpro-flow show`), which is metadata, not an output.
//! - **Random numbers** are drawn only from `util::Rng`, seeded by
//!   `derive_seed(workflow seed, item id, stage or part)`, never from the
//!   thread or the clock; a per-pixel or per-texel stream is seeded by its
//!   index, so it does not matter which thread draws it.
//! - **Hash-map order**: `HashMap`s are used for lookups only; the one that
//!   is iterated (UV edge adjacency) is sorted afterwards.
//! - **Real services are not deterministic** (and cannot be made so here):
//!   an A1111/ComfyUI server on a GPU, or a chat model, may answer the same
//!   request with the same seed differently. The cache is what makes such a
//!   run reproducible: the reply is stored under the request's key, and a
//!   resumed run reuses it rather than asking again. The offline backends
//!   (`synthetic`, `mock`) are deterministic and are what these tests use.
//!
//! The tests below prove the material gradients bit-identical for 1, 2, 3
//! and 8 threads over the whole library; export and relight byte-identical
//! over two runs; and the demo workflow (reduced, see `kill::demo_args`)
//! byte-identical, every stage output and everything published, between
//! `-j 1` and `-j 3` from empty caches.

use crate::harness::cached_outputs;
use crate::support::{Project, tree};

/// The parameter gradients of every library material, evaluated in a rayon
/// pool of `threads` threads.
fn library_gradients(threads: usize, size: usize) -> Vec<(String, Vec<u32>)> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let library = texpro_flow::material::library::Library::embedded().unwrap();
    pool.install(|| {
        library
            .materials()
            .iter()
            .map(|entry| {
                let graph = &entry.graph;
                let (maps, tape) = graph.evaluate_with_tape(size);
                // A loss that weighs every pixel differently, so every
                // reduction has many distinct terms.
                let mut grads = texpro_flow::material::graph::MapGrads::zeros(size);
                for (image, source) in [
                    (&mut grads.basecolor, &maps.basecolor),
                    (&mut grads.normal, &maps.normal),
                    (&mut grads.roughness, &maps.roughness),
                    (&mut grads.metallic, &maps.metallic),
                ] {
                    for (i, (g, v)) in image.data.iter_mut().zip(&source.data).enumerate() {
                        *g = v * (1.0 + (i % 97) as f32 * 0.013) - 0.3;
                    }
                }
                if let (Some(g), Some(h)) = (grads.height.as_mut(), maps.height.as_ref()) {
                    for (g, v) in g.data.iter_mut().zip(&h.data) {
                        *g = v - 0.5;
                    }
                }
                let gradient = graph.backward(&tape, &grads);
                (
                    graph.meta.name.clone(),
                    gradient.iter().map(|v| v.to_bits()).collect(),
                )
            })
            .collect()
    })
}

#[test]
fn material_gradients_do_not_depend_on_the_thread_count() {
    let size = 48;
    let one = library_gradients(1, size);
    assert!(one.len() > 10, "the library is nearly empty");
    assert!(
        one.iter()
            .any(|(_, g)| g.iter().any(|&b| f32::from_bits(b) != 0.0)),
        "all gradients are zero: the test proves nothing"
    );
    for threads in [2, 3, 8] {
        let other = library_gradients(threads, size);
        for ((name, a), (_, b)) in one.iter().zip(&other) {
            assert_eq!(
                a, b,
                "`{name}`: gradients differ between 1 and {threads} threads"
            );
        }
    }
}

/// The demo workflow (reduced in CI, see `kill::demo_args`) from two empty
/// caches, with one and with three worker threads: every output of every
/// stage, and everything published, byte for byte the same.
#[test]
fn two_runs_from_empty_caches_write_identical_outputs() {
    let Some(demo) = crate::kill::demo_workflow() else {
        return;
    };
    let run = |jobs: &str| {
        let project = Project::new();
        let mut args = crate::kill::demo_args(&demo, &project);
        args.extend(["--json", "-j", jobs].map(String::from));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        project.run(&args).success();
        project
    };
    let a = run("1");
    let b = run("3");
    let outputs = cached_outputs(&a.path("cache"), "demo");
    let stages: std::collections::BTreeSet<&str> =
        outputs.keys().map(|(_, stage)| stage.as_str()).collect();
    eprintln!(
        "determinism: {} stage outputs compared, stages {stages:?}",
        outputs.len()
    );
    assert!(
        stages.contains("exemplars") && stages.contains("match"),
        "{stages:?}"
    );
    let other = cached_outputs(&b.path("cache"), "demo");
    for (key, files) in &outputs {
        assert_eq!(
            Some(files),
            other.get(key),
            "{key:?} differs between -j 1 and -j 3"
        );
    }
    assert_eq!(outputs.len(), other.len());
    assert_eq!(tree(&a.path("out")), tree(&b.path("out")));
}

/// A box of two parts (`top` and `sides`, by `usemtl`), as an OBJ file.
const TWO_PART_BOX: &str = "\
v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\n\
usemtl top\nf 4 8 7\nf 4 7 3\n\
usemtl sides\nf 1 2 3\nf 1 3 4\nf 5 7 8\nf 5 6 7\nf 1 5 8\nf 1 8 4\nf 2 3 7\nf 2 7 6\nf 1 2 6\nf 1 6 5\n";

/// `materials.export` and `preview.relight` on a fixed fitted model (what
/// `materials.optimize` would leave), from two empty caches with one and
/// with two worker threads: the published models, maps, previews and their
/// index files are byte-identical. (Wall-clock timings used to be written
/// into `provenance.json` and the preview's `index.json`, so no two runs
/// agreed; they are now notes of the cache entry.)
#[test]
fn export_and_relight_write_identical_outputs_on_every_run() {
    let run = |jobs: &str| {
        let project = Project::new();
        project.file("data/box.obj", TWO_PART_BOX);
        project.file(
            "data/items.jsonl",
            "{\"id\": \"box\", \"mesh\": \"box.obj\", \"prompt\": \"a box\"}\n",
        );
        let library = texpro_flow::material::library::Library::embedded().unwrap();
        for (part, material) in [("top", "walnut"), ("sides", "brushed_steel")] {
            project.file(
                &format!("fitted/graphs/{part}.toml"),
                &library.get(material).unwrap().graph.to_toml(),
            );
        }
        project.file(
            "fitted/fitted.json",
            r#"{"parts": [
                {"name": "top", "material": "walnut", "category": "wood", "graph": "graphs/top.toml", "uv_scale": 2.0},
                {"name": "sides", "material": "brushed_steel", "category": "metal", "graph": "graphs/sides.toml", "uv_scale": 1.0}],
              "lights": [{"name": "top", "rgb": [1.0, 1.0, 1.0]}]}"#,
        );
        project.file(
            "wf.toml",
            &format!(
                r#"
[workflow]
name = "det"
cache = "cache"
out = "out"

[dataset]
kind = "manifest"
path = "data/items.jsonl"

[stage.load]
kind = "mesh.load"

[stage.optimize]
kind = "command"
params = {{ argv = ["cp", "-r", "{fitted}/.", "{{output.fitted}}"], outputs = ["fitted"], output_types = {{ fitted = "dir" }} }}

[stage.export]
kind = "materials.export"
inputs = {{ mesh = "load.mesh", fitted = "optimize.fitted" }}
params = {{ size = 16 }}

[stage.relight]
kind = "preview.relight"
inputs = {{ mesh = "load.mesh", fitted = "optimize.fitted" }}
params = {{ size = 16, resolution = 16, samples = 2, environments = ["indoor"] }}
"#,
                fitted = project.path("fitted").display()
            ),
        );
        let run = project
            .run(&["run", "wf.toml", "--json", "-j", jobs])
            .success();
        assert_eq!(run.counts(), (4, 0, 0, 0), "{}", run.stderr());
        project
    };
    let a = run("1");
    let b = run("2");
    let outputs = cached_outputs(&a.path("cache"), "det");
    assert!(
        outputs.contains_key(&("box".to_string(), "export".to_string()))
            && outputs.contains_key(&("box".to_string(), "relight".to_string())),
        "{:?}",
        outputs.keys()
    );
    let other = cached_outputs(&b.path("cache"), "det");
    for (key, files) in &outputs {
        let theirs = other.get(key).expect("the same stages ran");
        for (name, bytes) in files {
            assert!(
                theirs.get(name) == Some(bytes),
                "{key:?}: `{name}` differs between two runs:\n{}\n---\n{}",
                String::from_utf8_lossy(bytes),
                theirs
                    .get(name)
                    .map_or(String::new(), |b| String::from_utf8_lossy(b).into_owned())
            );
        }
        assert_eq!(files.len(), theirs.len(), "{key:?}");
    }
    assert_eq!(tree(&a.path("out")), tree(&b.path("out")));
}
