//! Determinism: given the workflow's seed, outputs do not depend on the
//! thread count, the scheduling, or which run computed them.
//!
//! Where the pipeline could differ (see `tests/README.md`): parallel float
//! reductions, which rayon groups by how work was split. The material
//! adjoints (`par_rows_sum`, `par_rows_multi`, `par_scatter`) now reduce in
//! a fixed order; the tests below prove it over the whole library, and prove
//! that two runs of the available pipeline stages from empty caches, with
//! different `-j`, write byte-identical outputs.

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
