//! Renders a mesh with library materials under the relighting preview's
//! lightings (environments, north-east and south-east point lights) from
//! three views, and prints the time of each image: a quick way to look at
//! materials on real furniture, and the relighting benchmark.
//!
//!     cargo run --release --example relight -- MESH OUT_DIR PART=MATERIAL[@SCALE]... \
//!         [--size 512] [--resolution 512] [--samples 16] [--env sky,indoor,night]
//!
//! Parts not named get the first material named.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use texpro_flow::geometry::{Bvh, LoadOptions, load};
use texpro_flow::material::library::Library;
use texpro_flow::render::relight::preview::write_preview;
use texpro_flow::render::relight::setups::{self, PointLightOptions};
use texpro_flow::render::relight::{PartMaterial, RenderOptions, Scene};

fn main() -> anyhow::Result<()> {
    let mut positional = Vec::new();
    let (mut size, mut resolution, mut samples) = (512usize, 512u32, 16u32);
    let mut envs = vec!["sky".to_string()];
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        let mut value = || args.next().context("missing value");
        match arg.as_str() {
            "--size" => size = value()?.parse()?,
            "--resolution" => resolution = value()?.parse()?,
            "--samples" => samples = value()?.parse()?,
            "--env" => envs = value()?.split(',').map(str::to_string).collect(),
            _ => positional.push(arg),
        }
    }
    if positional.len() < 3 {
        bail!(
            "usage: relight MESH OUT_DIR PART=MATERIAL[@SCALE]... [--size N] [--resolution N] [--samples N] [--env a,b]"
        );
    }
    let (mesh, _) = load(&PathBuf::from(&positional[0]), &LoadOptions::default())?;
    let out = PathBuf::from(&positional[1]);
    std::fs::create_dir_all(&out)?;
    let lib = Library::embedded()?;
    let mut assigned = Vec::new();
    for spec in &positional[2..] {
        let (part, rest) = spec.split_once('=').context("expected PART=MATERIAL")?;
        let (material, scale) = rest.split_once('@').unwrap_or((rest, "1"));
        let graph = &lib
            .get(material)
            .with_context(|| format!("no material `{material}`"))?
            .graph;
        assigned.push((part.to_string(), graph.clone(), scale.parse::<f32>()?));
    }
    let start = Instant::now();
    let materials = mesh
        .parts
        .iter()
        .map(|p| {
            let (_, graph, scale) = assigned
                .iter()
                .find(|a| a.0 == p.name)
                .unwrap_or(&assigned[0]);
            PartMaterial::from_graph(graph, *scale, size)
        })
        .collect();
    println!("maps: {:.2} s", start.elapsed().as_secs_f64());
    let bvh = Bvh::new(&mesh);
    let scene = Scene::new(&mesh, &bvh, materials)?.with_floor(true);
    let environments = envs
        .iter()
        .map(|e| setups::environment(e, Some(std::path::Path::new(e))).map(Arc::new))
        .collect::<Result<Vec<_>, _>>()?;
    let lightings = setups::standard_setups(&mesh, &environments, &PointLightOptions::default());
    let cameras = setups::default_views(&mesh, resolution);
    let options = RenderOptions {
        samples,
        ..Default::default()
    };
    let images = write_preview(&scene, &cameras, &lightings, &options, &out)?;
    for im in &images {
        println!("{}: {:.2} s", im.file, im.seconds);
    }
    let total: f64 = images.iter().map(|i| i.seconds).sum();
    println!(
        "{} images at {resolution}^2, {samples} spp: {total:.2} s ({:.2} s each)",
        images.len(),
        total / images.len() as f64
    );
    Ok(())
}
