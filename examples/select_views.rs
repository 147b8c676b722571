//! Loads a mesh, selects views as `views.select` does and writes the images of
//! the selected views and the `selection` JSON to a folder.
//!
//!     cargo run --release --example select_views -- MESH OUT_DIR

use std::path::PathBuf;

use texpro_flow::geometry::render::mask_preview;
use texpro_flow::geometry::view_set::{ViewSelectOptions, select_and_render, selection_json};
use texpro_flow::geometry::{Bvh, LoadOptions, load};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args_os().skip(1);
    let (Some(mesh_path), Some(out)) = (args.next(), args.next()) else {
        anyhow::bail!("usage: select_views MESH OUT_DIR");
    };
    let (mesh_path, out) = (PathBuf::from(mesh_path), PathBuf::from(out));
    let (mesh, report) = load(&mesh_path, &LoadOptions::default())?;
    for warning in &report.warnings {
        eprintln!("warning: {warning}");
    }
    let bvh = Bvh::new(&mesh);
    let options = ViewSelectOptions::default();
    let set = select_and_render(&mesh, &bvh, &options)?;
    std::fs::create_dir_all(&out)?;
    for view in &set.rendered {
        let i = view.view.index;
        std::fs::write(out.join(format!("view{i:02}_mask.png")), &view.mask_png)?;
        let mask = image::load_from_memory(&view.mask_png)?.into_luma16();
        let preview = mask_preview(mask.as_raw(), mask.width(), mask.height());
        preview.save(out.join(format!("view{i:02}_mask_preview.png")))?;
        std::fs::write(out.join(format!("view{i:02}_depth.png")), &view.depth_png)?;
        std::fs::write(out.join(format!("view{i:02}_normal.png")), &view.normal_png)?;
        std::fs::write(out.join(format!("view{i:02}_white.png")), &view.white_png)?;
    }
    let json = selection_json(&mesh, &set, &options);
    std::fs::write(
        out.join("selection.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    println!(
        "{}: {} triangles, {} parts, views {:?}, masks in {:.2?}",
        mesh_path.display(),
        mesh.triangle_count(),
        mesh.parts.len(),
        set.selection.views,
        set.mask_time
    );
    Ok(())
}
