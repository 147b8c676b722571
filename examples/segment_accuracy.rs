//! Mean IoU of the model-free `graphcut` matcher against the true part masks
//! of synthetic references, next to the registered rendered mask alone (its
//! first step, `iterations = 0`) and the rendered mask as it is:
//!
//!     cargo run --example segment_accuracy -- [--seeds 0,1,2] [--resolution 512]
//!         [--models chair,table,...] [--band 0.012] [--prior 0.5] [--iterations 3]
//!
//! The items are the built-in furniture (`workflows/demo.toml`) and the seven
//! Sweet Home 3D models of the test data. Each goes through what `views.select`,
//! `references.generate` (`synthetic`) and `masks.segment` do in the pipeline
//! (the pipeline's view grid, threshold and every visible part in every
//! selected view); the true mask of a part is its rendered mask warped by the
//! misalignment the synthetic reference recorded. Means are over the (part,
//! view) pairs whose true mask is not empty; `big` is over those with at least
//! 500 rendered pixels, the pipeline's view-selection threshold.

use std::path::PathBuf;

use texpro_flow::geometry::view_set::{ViewSelectOptions, select_and_render};
use texpro_flow::geometry::{Bvh, LoadOptions, load};
use texpro_flow::imaging::graphcut::{GraphcutParams, ViewCut, part_mask, refine};
use texpro_flow::imaging::{count_set, iou};
use texpro_flow::material::library::Library;
use texpro_flow::services::synthetic::diffusion;
use texpro_flow::services::{BackendConfig, ServiceConfig};
use texpro_flow::util::{Rng, derive_seed};

/// Sums of IoUs over (part, view) pairs: rendered, registered, graph cut.
#[derive(Default, Clone, Copy)]
struct Sums {
    pairs: usize,
    rendered: f64,
    registered: f64,
    cut: f64,
}

impl Sums {
    fn add(&mut self, other: &Sums) {
        self.pairs += other.pairs;
        self.rendered += other.rendered;
        self.registered += other.registered;
        self.cut += other.cut;
    }

    fn means(&self) -> String {
        let n = self.pairs.max(1) as f64;
        format!(
            "{:>5} {:>9.4} {:>10.4} {:>9.4}",
            self.pairs,
            self.rendered / n,
            self.registered / n,
            self.cut / n
        )
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let seeds: Vec<u64> = arg("--seeds")
        .unwrap_or_else(|| "0".into())
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let resolution: u32 = arg("--resolution")
        .unwrap_or_else(|| "512".into())
        .parse()?;
    let mut params = GraphcutParams::default();
    if let Some(v) = arg("--band") {
        params.band = v.parse()?;
    }
    if let Some(v) = arg("--prior") {
        params.prior = v.parse()?;
    }
    if let Some(v) = arg("--smoothness") {
        params.smoothness = v.parse()?;
    }
    if let Some(v) = arg("--iterations") {
        params.iterations = v.parse()?;
    }
    if let Some(v) = arg("--part-range") {
        params.part_range = v.parse()?;
    }
    params
        .check()
        .map_err(|(field, expected)| anyhow::anyhow!("--{field}: {expected}"))?;

    let scratch = tempfile::tempdir()?;
    let builtin =
        texpro_flow::dataset::load(&serde_json::json!({"kind": "builtin"}), scratch.path())?;
    let mut models: Vec<(String, PathBuf, Option<serde_json::Value>)> = Vec::new();
    for item in builtin.items {
        let mesh = item
            .root
            .join(item.fields["mesh"].as_str().unwrap_or_default());
        models.push((
            item.id.clone(),
            mesh,
            item.fields.get("part_categories").cloned(),
        ));
    }
    let sh3d = sweethome3d_dir();
    for name in [
        "armchair",
        "bedWithTexture",
        "chairWithCushion",
        "lamp2",
        "lbDesk",
        "table",
        "winchesterArmchair",
    ] {
        models.push((
            format!("sh3d/{name}"),
            sh3d.join(name).join(format!("{name}.obj")),
            None,
        ));
    }
    if let Some(only) = arg("--models") {
        let only: Vec<&str> = only.split(',').collect();
        models.retain(|(id, ..)| only.iter().any(|o| id.ends_with(o)));
    }

    let library = Library::embedded()?;
    let BackendConfig::Synthetic(synthetic) =
        ServiceConfig::with_protocol("diffusion", "synthetic", std::path::Path::new("."))?.backend
    else {
        anyhow::bail!("the synthetic protocol parses to another backend");
    };
    let mut options = ViewSelectOptions::default();
    options.grid.resolution = resolution;
    println!("graphcut params: {}", serde_json::to_string(&params)?);
    println!(
        "{:<28} {:>5} {:>9} {:>10} {:>9}",
        "seed/item", "pairs", "rendered", "registered", "graphcut"
    );
    let (mut all, mut big) = (Sums::default(), Sums::default());
    for &seed in &seeds {
        let (mut seed_all, mut seed_big) = (Sums::default(), Sums::default());
        for (id, path, categories) in &models {
            let (mesh, _) = load(path, &LoadOptions::default())?;
            let bvh = Bvh::new(&mesh);
            let set = select_and_render(&mesh, &bvh, &options)?;
            let mut rng = Rng::new(derive_seed(&[
                &seed.to_le_bytes(),
                id.as_bytes(),
                b"materials",
            ]));
            let materials = diffusion::choose_materials(
                &mesh,
                &library,
                categories.as_ref().and_then(|c| c.as_object()),
                &mut rng,
            )
            .map_err(anyhow::Error::msg)?;
            let (mut item, mut item_big) = (Sums::default(), Sums::default());
            for view in &set.rendered {
                let ids = image::load_from_memory(&view.mask_png)?.to_luma16();
                let mut rng = Rng::new(derive_seed(&[
                    &seed.to_le_bytes(),
                    id.as_bytes(),
                    &(view.view.index as u64).to_le_bytes(),
                ]));
                let (reference, truth) = diffusion::generate(
                    &mesh,
                    &bvh,
                    &materials,
                    &view.view.camera,
                    view.view.index,
                    &synthetic,
                    &mut rng,
                );
                let view_cut = ViewCut::new(&ids, &reference, &params)?;
                for part in 0..mesh.parts.len() {
                    let mask_id = part as u16 + 1;
                    let rendered = part_mask(&ids, mask_id);
                    let pixels = count_set(&rendered);
                    let true_mask = truth.misalignment.warp_mask(&rendered);
                    if pixels == 0 || count_set(&true_mask) == 0 {
                        continue;
                    }
                    // The cut starts from the registered mask: `segment` is
                    // `refine` of `registered`.
                    let (registered, _) = view_cut.registered(mask_id)?;
                    let cut = refine(&reference, &registered, &params);
                    let scores = Sums {
                        pairs: 1,
                        rendered: iou(&rendered, &true_mask)?,
                        registered: iou(&registered, &true_mask)?,
                        cut: iou(&cut, &true_mask)?,
                    };
                    item.add(&scores);
                    if pixels >= 500 {
                        item_big.add(&scores);
                    }
                }
            }
            println!("{:<28} {}", format!("{seed}/{id}"), item.means());
            seed_all.add(&item);
            seed_big.add(&item_big);
        }
        println!("{:<28} {}", format!("{seed}/all"), seed_all.means());
        println!("{:<28} {}", format!("{seed}/big"), seed_big.means());
        all.add(&seed_all);
        big.add(&seed_big);
    }
    println!("{:<28} {}", "overall/all", all.means());
    println!("{:<28} {}", "overall/big", big.means());
    Ok(())
}

/// The Sweet Home 3D test models (`TEXPRO_TEST_DATA` or `shared/data` above the crate).
fn sweethome3d_dir() -> PathBuf {
    let relative = "sweethome3d/blendswap-cc-0";
    if let Some(dir) = std::env::var_os("TEXPRO_TEST_DATA") {
        return PathBuf::from(dir).join(relative);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .map(|a| a.join("shared/data").join(relative))
        .find(|c| c.is_dir())
        .unwrap_or_else(|| PathBuf::from("/work/shared/data").join(relative))
}
