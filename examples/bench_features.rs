//! Times the imaging filters and the feature extractors on this machine:
//! `cargo run --example bench_features [--release]`.

use std::time::Instant;
use texpro_flow::features::matching::{Exemplar, MatchParams, match_part, prepare_query};
use texpro_flow::features::{Builtin, FeatureExtractor, gram, gram_vjp};
use texpro_flow::imaging::{AlignParams, Mask, Planar, align};
use texpro_flow::util::Rng;

fn time<T>(label: &str, runs: u32, mut f: impl FnMut() -> T) -> T {
    let mut out = f();
    let start = Instant::now();
    for _ in 0..runs {
        out = f();
    }
    println!(
        "{label:<44} {:>9.2} ms",
        start.elapsed().as_secs_f64() * 1e3 / f64::from(runs)
    );
    out
}

fn main() {
    let mut rng = Rng::new(1);
    let size = 256;
    let image = Planar::from_fn(3, size, size, |_, _, _| 0.0);
    let image = Planar {
        data: image.data.iter().map(|_| rng.next_f32()).collect(),
        ..image
    };
    let builtin = Builtin::new();
    time("builtin features 256x256", 5, || {
        builtin.features(&image).unwrap()
    });
    let trace = time("builtin forward (kept) 256x256", 5, || {
        builtin.forward(&image).unwrap()
    });
    let grads: Vec<Planar> = trace.maps.clone();
    time("builtin backward 256x256", 5, || {
        builtin.backward(&trace, &grads).unwrap()
    });
    time("gram + vjp of every builtin layer 256x256", 5, || {
        for m in &trace.maps {
            let g = gram(m);
            gram_vjp(m, &g).unwrap();
        }
    });
    let mask = Mask::from_fn(512, 512, |x, y| {
        let (dx, dy) = (x as f32 - 256.0, y as f32 - 256.0);
        image::Luma([
            if dx * dx + dy * dy < 150.0 * 150.0 || rng.next_f32() < 0.05 {
                255
            } else {
                0
            },
        ])
    });
    time("masks.align 512x512", 10, || {
        align(&mask, &mask, &AlignParams::default()).unwrap()
    });

    // Matching one 300x200 part against 8 exemplars of 512x512 (3 scales, K = 4).
    let exemplars: Vec<Exemplar> = (0..8)
        .map(|i| {
            let image = Planar::from_fn(3, 512, 512, |c, x, y| {
                (((x * (i + 1) + y * (c + 2)) % 17) as f32 / 17.0).min(1.0)
            });
            Exemplar::new(format!("m{i}"), "wood", image)
        })
        .collect();
    let reference = image::RgbImage::from_fn(512, 512, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, 90])
    });
    let part = Mask::from_fn(512, 512, |x, y| {
        image::Luma([if (100..400).contains(&x) && (150..350).contains(&y) {
            255
        } else {
            0
        }])
    });
    let params = MatchParams::default();
    let query = time("matching: prepare query", 3, || {
        prepare_query(&reference, &part, &builtin, &params).unwrap()
    });
    time("matching: one part, 8 materials", 1, || {
        match_part(
            &query,
            &exemplars,
            &["wood".to_string()],
            &builtin,
            &params,
            1,
        )
        .unwrap()
    });
}
