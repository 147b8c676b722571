//! `texpro-flow bench optimize`: the cost of the fit (not a test). Two
//! figures on one mesh, set up as [`crate::eval::recover`] sets up its
//! synthetic references (known materials, known lights):
//! - the time of one Adam iteration (graphs with tapes, shading with
//!   Jacobians, the four losses with the CNN, both adjoints, the step) with
//!   `views` fitted views at `size^2`, the median over `repeats` runs of
//!   `iterations` iterations each;
//! - the wall time of a whole fit at the defaults ([`FitOptions::default`]
//!   at the default working resolution, every selected view).
//!
//! `--export DIR` writes the iteration benchmark's scene for a peer renderer
//! (`benches/peers/mitsuba_iteration.py`): `scene.json` (cameras, the room,
//! the area lights with their radiances, parts), one OBJ per part with UVs
//! already multiplied by the part's UV scale, and the hidden materials' maps.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde_json::json;

use super::fit::FitOptions;
use crate::eval::recover::{RecoverError, RecoverOptions, RecoverReport, recover};
use crate::features::FeatureExtractor;
use crate::geometry::Mesh;
use crate::material::library::Library;
use crate::material::png::write_png8;
use crate::render::scene::{RoomOptions, Scene};

/// What `bench optimize` measures.
#[derive(Debug, Clone)]
pub struct OptimizeBenchOptions {
    /// Fitted views of the iteration benchmark.
    pub views: usize,
    /// Their side in pixels.
    pub size: u32,
    /// Iterations per timed run.
    pub iterations: usize,
    /// Timed runs; the median is reported.
    pub repeats: usize,
    /// Also time a whole fit at the defaults.
    pub full_fit: bool,
    /// Write the iteration benchmark's scene here.
    pub export: Option<PathBuf>,
}

impl Default for OptimizeBenchOptions {
    fn default() -> Self {
        Self {
            views: 2,
            size: 512,
            iterations: 10,
            repeats: 3,
            full_fit: true,
            export: None,
        }
    }
}

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Recover(#[from] RecoverError),
    #[error("cannot write `{path}`: {reason}")]
    Write { path: PathBuf, reason: String },
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

fn ms(d: Duration, n: usize) -> f64 {
    d.as_secs_f64() * 1000.0 / n.max(1) as f64
}

/// Runs the benchmark on `mesh` and returns its report (plain text).
pub fn bench_optimize(
    mesh: &Mesh,
    library: &Library,
    extractor: &dyn FeatureExtractor,
    options: &OptimizeBenchOptions,
) -> Result<String, BenchError> {
    let mut out = String::new();
    let half = options.iterations / 2;
    let iteration_options = RecoverOptions {
        resolution: options.size,
        max_views: options.views,
        held_out_views: 0,
        fit: FitOptions {
            material_iters: half,
            joint_iters: options.iterations - half,
            uv_scale_factors: Vec::new(),
            // Only the Adam iterations are timed.
            light_warmup_iters: 0,
            placement_steps: 0,
            ..FitOptions::default()
        },
        ..RecoverOptions::default()
    };
    let mut per_iteration = Vec::new();
    let mut breakdown = Vec::new();
    let mut last: Option<RecoverReport> = None;
    for _ in 0..options.repeats.max(1) {
        let report = recover(mesh, library, extractor, &iteration_options, |_, _| {})?;
        let t = report.timings;
        let n = t.iterations;
        per_iteration.push(ms(report.fit_time, n));
        breakdown.push([
            ms(t.materials, n),
            ms(t.shading, n),
            ms(t.losses, n),
            ms(t.backward, n),
        ]);
        last = Some(report);
    }
    let report = last.expect("at least one repeat");
    let fitted_parts = report.parts.iter().filter(|p| p.view.is_some()).count();
    let _ = writeln!(
        out,
        "optimize iteration: {} parts ({} fitted), {} views at {}^2, {} maps at {}^2",
        report.parts.len(),
        fitted_parts,
        report.views.len(),
        options.size,
        report.parts.len(),
        iteration_options.fit.map_size
    );
    let runs: Vec<String> = per_iteration.iter().map(|v| format!("{v:.1}")).collect();
    let _ = writeln!(
        out,
        "  per Adam iteration: median {:.1} ms over {} runs of {} iterations ({} ms)",
        median(per_iteration.clone()),
        per_iteration.len(),
        options.iterations,
        runs.join(", ")
    );
    let col = |k: usize| median(breakdown.iter().map(|b| b[k]).collect());
    let _ = writeln!(
        out,
        "  of which: materials {:.1} ms, shading {:.1} ms, losses {:.1} ms, adjoints {:.1} ms",
        col(0),
        col(1),
        col(2),
        col(3)
    );
    if let Some(dir) = &options.export {
        export_scene(mesh, &report, &iteration_options, dir)?;
        let _ = writeln!(out, "  scene for peers: {}", dir.display());
    }
    if options.full_fit {
        let defaults = RecoverOptions::default();
        let full = recover(mesh, library, extractor, &defaults, |_, _| {})?;
        let _ = writeln!(
            out,
            "default fit: {} views at {}^2, {} + {} + {} iterations (lights alone, stage 1, stage 2; stage 1{}), {}^2 maps, UV-scale search over {} factors ({} trials of {} iterations), placement search of {} steps either way: fit {:.1} s ({:.1} s with references and relighting)",
            full.views.len(),
            defaults.resolution,
            defaults.fit.light_warmup_iters,
            defaults.fit.material_iters,
            defaults.fit.joint_iters,
            if defaults.fit.stage1_lights {
                " with lights"
            } else {
                ""
            },
            defaults.fit.map_size,
            defaults.fit.uv_scale_factors.len(),
            defaults.fit.uv_scale_trials,
            defaults.fit.uv_scale_trial_iters,
            defaults.fit.placement_steps,
            full.fit_time.as_secs_f64(),
            full.total_time.as_secs_f64()
        );
    }
    let _ = writeln!(out, "threads: {}", rayon::current_num_threads());
    Ok(out)
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), BenchError> {
    std::fs::write(path, bytes).map_err(|e| BenchError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// Writes the scene of `report` for a peer (see the module docs).
fn export_scene(
    mesh: &Mesh,
    report: &RecoverReport,
    options: &RecoverOptions,
    dir: &Path,
) -> Result<(), BenchError> {
    std::fs::create_dir_all(dir.join("maps")).map_err(|e| BenchError::Write {
        path: dir.to_path_buf(),
        reason: e.to_string(),
    })?;
    let bounds = mesh.bounds().ok_or(RecoverError::NothingVisible)?;
    let scene = Scene::adaptive(&bounds, &RoomOptions::default());
    let mut parts = Vec::new();
    for (p, part) in mesh.parts.iter().enumerate() {
        // One OBJ per part, every corner its own vertex (simple and exact).
        let mut obj = String::new();
        let mut corners = 0;
        for (t, tri) in mesh.triangles.iter().enumerate() {
            if mesh.triangle_parts[t] as usize != p {
                continue;
            }
            for &v in tri {
                let (x, n, uv) = (
                    mesh.positions[v as usize],
                    mesh.normals[v as usize],
                    mesh.uvs[v as usize] * options.uv_scale,
                );
                let _ = writeln!(obj, "v {} {} {}", x.x, x.y, x.z);
                let _ = writeln!(obj, "vt {} {}", uv.x, uv.y);
                let _ = writeln!(obj, "vn {} {} {}", n.x, n.y, n.z);
            }
            let k = corners + 1;
            let _ = writeln!(obj, "f {k}/{k}/{k} {0}/{0}/{0} {1}/{1}/{1}", k + 1, k + 2);
            corners += 3;
        }
        let file = format!("part_{p}.obj");
        write(&dir.join(&file), obj.as_bytes())?;
        let maps = &report.true_maps[p];
        let mut names = serde_json::Map::new();
        for (key, image) in [
            ("basecolor", &maps.basecolor),
            ("roughness", &maps.roughness),
            ("metallic", &maps.metallic),
        ] {
            let rel = format!("maps/part_{p}_{key}.png");
            write_png8(image, &dir.join(&rel)).map_err(|e| BenchError::Write {
                path: dir.join(&rel),
                reason: e.to_string(),
            })?;
            names.insert(key.into(), rel.into());
        }
        // Normals from [-1, 1] to [0, 1], as normal-map files store them.
        let mut encoded = maps.normal.clone();
        for v in &mut encoded.data {
            *v = 0.5 * (*v + 1.0);
        }
        let rel = format!("maps/part_{p}_normal.png");
        write_png8(&encoded, &dir.join(&rel)).map_err(|e| BenchError::Write {
            path: dir.join(&rel),
            reason: e.to_string(),
        })?;
        names.insert("normal".into(), rel.into());
        parts.push(json!({
            "name": part.name,
            "obj": file,
            "fitted": report.parts[p].view.is_some(),
            "maps": names,
        }));
    }
    let lights: Vec<serde_json::Value> = scene
        .lights
        .iter()
        .zip(&report.true_lights)
        .map(|(l, rgb)| {
            json!({
                "name": l.name, "centre": l.centre.to_array(), "edge_u": l.edge_u.to_array(),
                "edge_v": l.edge_v.to_array(), "radiance": rgb,
            })
        })
        .collect();
    let cameras: Vec<serde_json::Value> = report
        .cameras
        .iter()
        .map(|c| {
            json!({
                "eye": c.eye.to_array(), "target": c.target.to_array(), "up": c.up.to_array(),
                "fov_y_deg": c.fov_y_deg, "width": c.width, "height": c.height,
            })
        })
        .collect();
    let doc = json!({
        "note": "texpro-flow bench optimize: the iteration benchmark's scene (hidden materials, hidden lights)",
        "cameras": cameras,
        "room": {"min": scene.room.min.to_array(), "max": scene.room.max.to_array(), "albedo": scene.room.albedo},
        "lights": lights,
        "parts": parts,
        "map_size": options.fit.map_size,
        "light_samples": options.render.light_samples,
        "bounce_samples": options.render.bounce_samples,
    });
    let text = serde_json::to_vec_pretty(&doc).unwrap_or_default();
    write(&dir.join("scene.json"), &text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(Vec::new()).is_nan());
    }
}
