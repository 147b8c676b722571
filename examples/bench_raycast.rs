//! Runs the ray-casting benchmark without the CLI:
//!
//!     cargo run --release --example bench_raycast -- MESH [VIEWS] [SIZE] [EXPORT_DIR]

use texpro_flow::geometry::bench::{RaycastBenchOptions, raycast};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(mesh) = args.first() else {
        anyhow::bail!("usage: bench_raycast MESH [VIEWS] [SIZE] [EXPORT_DIR]");
    };
    let mut options = RaycastBenchOptions::new(mesh);
    if let Some(views) = args.get(1) {
        options.views = views.parse()?;
    }
    if let Some(size) = args.get(2) {
        options.size = size.parse()?;
    }
    options.export = args.get(3).map(Into::into);
    println!("{}", raycast(&options)?);
    Ok(())
}
