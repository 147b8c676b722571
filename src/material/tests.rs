//! Whole-graph tests: validation messages, TOML round trips, the graph
//! adjoint against finite differences, tiling and resolution independence of
//! every library material, and the self-fit.

use super::fit::{FitOptions, loss_and_grad, self_fit};
use super::graph::{Graph, GraphError, MapGrads};
use super::image::Image;
use super::library::Library;
use crate::render::exemplar::{ExemplarLight, render_exemplar};

const HEAD: &str = "[material]\nname = \"t\"\ncategory = \"wood\"\ndescription = \"d\"\n";
const OUT: &str =
    "\n[output]\nbasecolor = \"c\"\nnormal = [0.5, 0.5, 1.0]\nroughness = 0.5\nmetallic = 0.0\n";

fn err(body: &str) -> String {
    match Graph::from_toml_str(&format!("{HEAD}{body}{OUT}"), "materials/wood/t.toml") {
        Ok(_) => panic!("accepted:\n{body}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn validation_errors_name_the_file_the_node_and_the_reason() {
    let cases = [
        (
            "[[node]]\nid = \"c\"\nop = \"fmb\"\n",
            "`materials/wood/t.toml`: node `c`: unknown op `fmb`",
        ),
        (
            "[[node]]\nid = \"n\"\nop = \"fbm\"\nparams = { persistance = 0.5 }\n[[node]]\nid = \"c\"\nop = \"to_colour\"\ninputs = { input = \"n\" }\n",
            "node `n`: op `fbm` has no param `persistance`",
        ),
        (
            "[[node]]\nid = \"n\"\nop = \"fbm\"\nparams = { persistence = 1.5 }\n[[node]]\nid = \"c\"\nop = \"to_colour\"\ninputs = { input = \"n\" }\n",
            "node `n`: param `persistence` = 1.5 is outside [0, 1]",
        ),
        (
            "[[node]]\nid = \"n\"\nop = \"fbm\"\nparams = { octaves = \"many\" }\n[[node]]\nid = \"c\"\nop = \"to_colour\"\ninputs = { input = \"n\" }\n",
            "node `n`: param `octaves` should be an integer",
        ),
        (
            "[[node]]\nid = \"c\"\nop = \"to_colour\"\n",
            "node `c`: input `input` is not connected",
        ),
        (
            "[[node]]\nid = \"c\"\nop = \"to_colour\"\ninputs = { input = \"ghost\" }\n",
            "node `c`: input `input` refers to `ghost`, which is not a node",
        ),
        (
            "[[node]]\nid = \"k\"\nop = \"colour\"\n[[node]]\nid = \"c\"\nop = \"to_colour\"\ninputs = { input = \"k\" }\n",
            "node `c`: input `input` needs a grey image, but `k` is colour",
        ),
        (
            "[[node]]\nid = \"a\"\nop = \"invert\"\ninputs = { input = \"b\" }\n[[node]]\nid = \"b\"\nop = \"invert\"\ninputs = { input = \"a\" }\n[[node]]\nid = \"c\"\nop = \"colour\"\n",
            "nodes `a`, `b` form a cycle",
        ),
        (
            "[[node]]\nid = \"g\"\nop = \"uniform\"\n[[node]]\nid = \"k\"\nop = \"colour\"\n[[node]]\nid = \"c\"\nop = \"blend\"\ninputs = { foreground = \"g\", background = \"k\" }\n",
            "node `c`: input `background` needs a grey image, but `k` is colour",
        ),
        (
            "[[node]]\nid = \"c\"\nop = \"uniform\"\n",
            "output `basecolor`: input `basecolor` needs a colour image, but `c` is grey",
        ),
    ];
    for (body, want) in cases {
        let got = err(body);
        assert!(got.contains(want), "got `{got}`, want `{want}`");
    }
    assert!(matches!(
        Graph::from_toml_str("[material]\nname = 1", "x.toml"),
        Err(GraphError::Toml { .. })
    ));
}

#[test]
fn toml_round_trip_keeps_params_and_maps() {
    let lib = Library::embedded().expect("library");
    for e in lib.materials().iter().step_by(7) {
        let mut g = e.graph.clone();
        let p: Vec<f32> = g
            .params()
            .iter()
            .enumerate()
            .map(|(k, v)| (v + 0.013 * (k % 5) as f32).min(1.0))
            .collect();
        g.set_params(&p).expect("same length");
        let text = g.to_toml();
        let back =
            Graph::from_toml_str(&text, "round-trip").unwrap_or_else(|err| panic!("{err}\n{text}"));
        assert_eq!(back.params(), g.params(), "`{}`", g.meta.name);
        assert_eq!(back.to_toml(), text);
        let (a, b) = (g.evaluate(32), back.evaluate(32));
        assert_eq!(a.basecolor, b.basecolor, "`{}`", g.meta.name);
        assert_eq!(a.roughness, b.roughness);
    }
}

/// The whole chain (graph -> maps -> exemplar render -> loss) against
/// central differences of the loss, for each param of a few materials.
#[test]
fn graph_gradient_matches_finite_differences_end_to_end() {
    let lib = Library::embedded().expect("library");
    let light = ExemplarLight::default();
    for name in ["red_bricks", "carrara", "denim", "rusted_iron"] {
        let truth = &lib.get(name).expect("material").graph;
        // 64 pixels, not fewer: at 32 the thin veins of carrara are under a
        // pixel wide, and its vein warps (bold and cross veins) and turbulence
        // levels move them across the kinks of the bilinear lookups, where
        // central differences measure neither side.
        let target = render_exemplar(&truth.evaluate(64), &light);
        let mut g = truth.clone();
        let p0: Vec<f32> = truth
            .params()
            .iter()
            .enumerate()
            .map(|(k, v)| (v + if k % 2 == 0 { 0.05 } else { -0.05 }).clamp(0.02, 0.98))
            .collect();
        g.set_params(&p0).expect("len");
        let (_, grad) = loss_and_grad(&g, &target, &light);
        let mut ok = 0;
        let mut total = 0;
        for k in 0..p0.len() {
            let h = 1e-3f32;
            let mut at = |x: f32| {
                let mut p = p0.clone();
                p[k] = x;
                g.set_params(&p).expect("len");
                loss_and_grad(&g, &target, &light).0
            };
            let fd = (at(p0[k] + h) - at(p0[k] - h)) / (2.0 * h as f64);
            let scale = grad
                .iter()
                .map(|v| v.abs() as f64)
                .fold(0.0, f64::max)
                .max(1e-12);
            total += 1;
            if (fd - grad[k] as f64).abs()
                <= 0.02 * fd.abs().max(grad[k].abs() as f64) + 1e-3 * scale
            {
                ok += 1;
            }
        }
        // Patterns are piecewise (pattern edges, clamps, cell borders): a few
        // params may sit on a kink; the vast majority must agree.
        assert!(
            ok * 10 >= total * 9,
            "`{name}`: only {ok} of {total} params agree with finite differences"
        );
    }
}

/// The mean jump across each seam (last column to first, last row to first)
/// and the largest mean jump across any interior column or row line: a
/// pattern edge that falls on the seam also falls inside, so only a broken
/// tiling makes the seam stand out.
fn seam_and_inner_jumps(img: &Image) -> (f32, f32) {
    let (n, c) = (img.n, img.c);
    let line = |a: usize, b: usize, cols: bool| -> f64 {
        let mut s = 0.0f64;
        for j in 0..n {
            for k in 0..c {
                s += if cols {
                    (img.at(a, j, k) - img.at(b, j, k)).abs()
                } else {
                    (img.at(j, a, k) - img.at(j, b, k)).abs()
                } as f64;
            }
        }
        s / (n * c) as f64
    };
    let seam = line(n - 1, 0, true).max(line(n - 1, 0, false));
    let inner = (0..n - 1)
        .map(|i| line(i, i + 1, true).max(line(i, i + 1, false)))
        .fold(0.0, f64::max);
    (seam as f32, inner as f32)
}

#[test]
fn every_library_material_tiles() {
    let lib = Library::embedded().expect("library");
    for e in lib.materials() {
        let m = e.graph.evaluate(128);
        for (map, img) in [
            ("basecolor", &m.basecolor),
            ("normal", &m.normal),
            ("roughness", &m.roughness),
            ("metallic", &m.metallic),
        ] {
            // A broken tiling shows as a seam jump well above the texture's own
            // pixel-to-pixel variation.
            let (seam, inner) = seam_and_inner_jumps(img);
            assert!(
                seam <= 1.25 * inner + 0.003,
                "`{}` {map}: seam jump {seam} vs {inner} inside",
                e.graph.meta.name
            );
        }
    }
}

fn downsample_to(img: &Image, n: usize) -> Image {
    let f = img.n / n;
    Image::from_rows(n, img.c, |j, row| {
        for i in 0..n {
            for k in 0..img.c {
                let mut s = 0.0;
                for b in 0..f {
                    for a in 0..f {
                        s += img.at(i * f + a, j * f + b, k);
                    }
                }
                row[i * img.c + k] = s / (f * f) as f32;
            }
        }
    })
}

fn mean_abs_diff(a: &Image, b: &Image) -> f32 {
    a.data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs())
        .sum::<f32>()
        / a.data.len() as f32
}

/// A map at 512 and the same map at 2048 averaged down to 512 agree (the
/// default run checks a spread of materials; `TEXPRO_FULL_LIBRARY=1` checks
/// them all).
#[test]
fn maps_are_resolution_independent() {
    let lib = Library::embedded().expect("library");
    let full = std::env::var("TEXPRO_FULL_LIBRARY").is_ok();
    let (lo, hi) = if full { (512, 2048) } else { (256, 1024) };
    let step = if full { 1 } else { 9 };
    let mut worst = (0.0f32, String::new());
    for e in lib.materials().iter().step_by(step) {
        let a = e.graph.evaluate(lo);
        let b = e.graph.evaluate(hi);
        for (map, x, y) in [
            ("basecolor", &a.basecolor, &b.basecolor),
            ("roughness", &a.roughness, &b.roughness),
        ] {
            let d = mean_abs_diff(x, &downsample_to(y, lo));
            if d > worst.0 {
                worst = (d, format!("`{}` {map}", e.graph.meta.name));
            }
        }
    }
    assert!(worst.0 < 0.03, "{}: mean difference {}", worst.1, worst.0);
}

/// The self-fit recovers perturbed params: the loss falls at least tenfold
/// for at least 90% of the materials tried (a few by default;
/// `TEXPRO_FULL_LIBRARY=1` fits the whole library and prints each result).
#[test]
fn self_fit_lowers_the_loss_tenfold() {
    let lib = Library::embedded().expect("library");
    let full = std::env::var("TEXPRO_FULL_LIBRARY").is_ok();
    let names: Vec<String> = if full {
        lib.materials()
            .iter()
            .map(|e| e.graph.meta.name.clone())
            .collect()
    } else {
        ["red_bricks", "checker_floor", "glossy_red_plastic"]
            .map(String::from)
            .to_vec()
    };
    let opts = FitOptions {
        iters: if full { 200 } else { 120 },
        size: if full { 128 } else { 64 },
        ..FitOptions::default()
    };
    let mut failed = Vec::new();
    for name in &names {
        let g = &lib.get(name).expect("material").graph;
        let r = self_fit(g, &opts, |_, _, _| {});
        if full {
            eprintln!(
                "{name:<26} {:>9.3e} -> {:>9.3e}  {:>8.1}x  param error {:.3} -> {:.3}",
                r.initial_loss,
                r.best_loss,
                r.reduction(),
                r.initial_param_error,
                r.best_param_error
            );
        }
        if r.reduction() < 10.0 {
            failed.push(format!("{name} ({:.1}x)", r.reduction()));
        }
    }
    eprintln!(
        "self-fit: {} of {} reached 10x; below: {}",
        names.len() - failed.len(),
        names.len(),
        failed.join(", ")
    );
    assert!(
        failed.len() * 10 <= names.len(),
        "too many fits stalled: {}",
        failed.join(", ")
    );
}

#[test]
fn zero_map_gradients_give_zero_param_gradients() {
    let lib = Library::embedded().expect("library");
    let g = &lib.get("oak").expect("oak").graph;
    let (_, tape) = g.evaluate_with_tape(16);
    let d = g.backward(&tape, &MapGrads::zeros(16));
    assert!(d.iter().all(|v| *v == 0.0));
    assert_eq!(d.len(), g.param_info().len());
}
