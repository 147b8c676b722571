//! Top-1/top-3 matching accuracy over the whole procedural library with an
//! oracle agent (see `texpro_flow::features::eval`):
//! `cargo run --release --example match_accuracy [-- --rectangles K --size N --scale-pooling sum|min --moments-weight W --rank-pixels N --weights vgg16.safetensors]`.

use std::time::Instant;
use texpro_flow::features::eval::{AccuracyParams, library_accuracy};
use texpro_flow::features::{FeatureKind, FeatureSpec};
use texpro_flow::material::library::Library;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let mut params = AccuracyParams::default();
    if let Some(k) = arg("--rectangles") {
        params.matching.rectangles = k.parse()?;
    }
    if let Some(n) = arg("--size") {
        params.exemplar_size = n.parse()?;
    }
    if let Some(c) = arg("--answered") {
        params.answered_categories = c.parse()?;
    }
    if let Some(p) = arg("--scale-pooling") {
        params.matching.scale_pooling = match p.as_str() {
            "sum" => texpro_flow::features::matching::ScalePooling::Sum,
            "min" => texpro_flow::features::matching::ScalePooling::Min,
            other => anyhow::bail!("--scale-pooling: `{other}` is neither `sum` nor `min`"),
        };
    }
    if let Some(w) = arg("--moments-weight") {
        params.matching.moments_weight = w.parse()?;
    }
    if let Some(n) = arg("--rank-pixels") {
        params.matching.rank_pixels = n.parse()?;
    }
    params.dump = arg("--dump").map(Into::into);
    if let Some(c) = arg("--categories") {
        params.categories = c.split(',').map(str::to_string).collect();
    }
    let spec = match arg("--weights") {
        Some(w) => FeatureSpec {
            kind: FeatureKind::Vgg16,
            weights: Some(w.into()),
            layers: Vec::new(),
        },
        None => FeatureSpec::default(),
    };
    let extractor = spec.build()?;
    let library = Library::embedded()?;
    let start = Instant::now();
    let report = library_accuracy(&library, extractor.as_ref(), &params)?;
    for c in &report.cases {
        let mark = if c.best.first() == Some(&c.truth) {
            "ok "
        } else if c.best.contains(&c.truth) {
            "top3"
        } else {
            "MISS"
        };
        println!(
            "{mark:<4} {:<12} {:<28} -> {:<60} scale {:>4.0} -> {}",
            c.category,
            c.truth,
            c.best.join(", "),
            c.true_scale,
            c.matched_scale
        );
    }
    println!(
        "features {}: {} cases, top-1 {:.1}%, top-3 {:.1}%, category top-1 {:.1}% ({:.1} s)",
        report.features,
        report.cases.len(),
        100.0 * report.top1,
        100.0 * report.top3,
        100.0 * report.category_top1,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
