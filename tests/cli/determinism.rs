//! Determinism: given the workflow's seed, outputs do not depend on the
//! thread count, the scheduling, or which run computed them.
//!
//! Where the pipeline could differ (see `tests/README.md`): parallel float
//! reductions, which rayon groups by how work was split. The material
//! adjoints (`par_rows_sum`, `par_rows_multi`, `par_scatter`) now reduce in
//! a fixed order; the tests below prove it over the whole library, and prove
//! that two runs of the available pipeline stages from empty caches, with
//! different `-j`, write byte-identical outputs.

use std::path::Path;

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

#[test]
fn two_runs_from_empty_caches_write_identical_outputs() {
    // The stages available today: the per-run library exemplars, and a
    // command chain over the built-in dataset's items.
    let pipeline = Path::new(env!("CARGO_MANIFEST_DIR")).join("workflows/pipeline.toml");
    let wf = format!(
        "extends = \"{}\"\n[workflow]\nname = \"same\"\ncache = \"cache\"\nout = \"out\"\n\
         [stage.exemplars.params]\nsize = 32\n\
         [stage.ids]\nkind = \"command\"\nparams = {{ argv = [\"sh\", \"-c\", \"echo {{item.id}} > {{output.r}}\"], outputs = [\"r\"] }}\n",
        pipeline.display()
    );
    let run = |jobs: &str| {
        let project = Project::new();
        project.file("wf.toml", &wf);
        project
            .run(&["run", "wf.toml", "--json", "-j", jobs])
            .success();
        project
    };
    let a = run("1");
    let b = run("3");
    let outputs = cached_outputs(&a.path("cache"), "same");
    assert!(
        outputs
            .keys()
            .any(|(item, stage)| item == ".run" && stage == "exemplars"),
        "{:?}",
        outputs.keys().collect::<Vec<_>>()
    );
    assert_eq!(outputs, cached_outputs(&b.path("cache"), "same"));
    assert_eq!(tree(&a.path("out")), tree(&b.path("out")));
}
