//! The `materials` subcommands as library functions with plain arguments:
//! `list`, `render`, `sheet`, `fit` and `bench`. They print to a writer and
//! return typed results, so the CLI is a thin wrapper and tests call them
//! directly.

use super::fit::{FitOptions, FitReport, self_fit};
use super::graph::{Graph, GraphError};
use super::library::{Library, LibraryError};
use super::png::{PngError, write_contact_sheet, write_maps, write_png8};
use crate::render::exemplar::{ExemplarLight, render_exemplar};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Why a `materials` command failed.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    #[error("no material called `{name}` in the library (and no such file)")]
    UnknownMaterial { name: String },
    #[error(transparent)]
    Graph(#[from] Box<GraphError>),
    #[error(transparent)]
    Library(#[from] Box<LibraryError>),
    #[error(transparent)]
    Png(#[from] PngError),
    #[error("cannot write output: {0}")]
    Io(#[from] std::io::Error),
    #[error("the library is empty")]
    EmptyLibrary,
}

/// `materials list [--json]`: one line per material, or a JSON array of
/// objects with `name`, `category`, `description`, `origin`, `nodes` and
/// `params`.
pub fn list(lib: &Library, json: bool, out: &mut dyn Write) -> Result<(), CommandError> {
    if json {
        let items: Vec<serde_json::Value> = lib
            .materials()
            .iter()
            .map(|e| {
                serde_json::json!({
                    "name": e.graph.meta.name,
                    "category": e.graph.meta.category,
                    "description": e.graph.meta.description,
                    "origin": e.origin,
                    "nodes": e.graph.node_count(),
                    "params": e.graph.param_info().len(),
                })
            })
            .collect();
        writeln!(
            out,
            "{}",
            serde_json::to_string_pretty(&items).unwrap_or_default()
        )?;
    } else {
        for e in lib.materials() {
            let m = &e.graph.meta;
            writeln!(out, "{:<11} {:<24} {}", m.category, m.name, m.description)?;
        }
    }
    Ok(())
}

/// A library material by name, or a graph file by path.
pub fn resolve(lib: &Library, file_or_name: &str) -> Result<Graph, CommandError> {
    if let Some(e) = lib.get(file_or_name) {
        return Ok(e.graph.clone());
    }
    let path = Path::new(file_or_name);
    if path.is_file() {
        return Graph::load(path).map_err(|e| Box::new(e).into());
    }
    Err(CommandError::UnknownMaterial {
        name: file_or_name.to_string(),
    })
}

/// `materials render FILE|NAME --size N --out DIR`: all maps plus
/// `exemplar.png`; returns the files written.
pub fn render(
    lib: &Library,
    file_or_name: &str,
    size: usize,
    out_dir: &Path,
) -> Result<Vec<PathBuf>, CommandError> {
    let graph = resolve(lib, file_or_name)?;
    let maps = graph.evaluate(size);
    let mut written = write_maps(&maps, out_dir, "")?;
    let ex = out_dir.join("exemplar.png");
    write_png8(&render_exemplar(&maps, &ExemplarLight::default()), &ex)?;
    written.push(ex);
    Ok(written)
}

/// `materials sheet --out sheet.png`: every library material's exemplar and
/// base colour side by side, labelled with name and category.
pub fn sheet(lib: &Library, out: &Path, thumb: usize) -> Result<(), CommandError> {
    let items: Vec<_> = lib
        .materials()
        .iter()
        .map(|e| {
            let maps = e.graph.evaluate(thumb);
            let img = render_exemplar(&maps, &ExemplarLight::default());
            (
                img,
                e.graph.meta.name.clone(),
                e.graph.meta.category.clone(),
            )
        })
        .collect();
    let columns = (items.len() as f64).sqrt().ceil() as usize;
    write_contact_sheet(&items, columns.max(1), out)?;
    Ok(())
}

/// `materials fit NAME --perturb P --iters N`: the self-fit, printing loss
/// and param error per iteration.
pub fn fit(
    lib: &Library,
    name: &str,
    opts: &FitOptions,
    out: &mut dyn Write,
) -> Result<FitReport, CommandError> {
    let graph = resolve(lib, name)?;
    writeln!(
        out,
        "fitting `{}`: {} params, perturbed by up to {}",
        graph.meta.name,
        graph.param_info().len(),
        opts.perturb
    )?;
    let mut io_err = None;
    let report = self_fit(&graph, opts, |it, loss, perr| {
        if let Err(e) = writeln!(out, "iter {it:4}  loss {loss:.6e}  param error {perr:.4}") {
            io_err.get_or_insert(e);
        }
    });
    if let Some(e) = io_err {
        return Err(e.into());
    }
    writeln!(
        out,
        "loss {:.4e} -> {:.4e} ({:.1}x lower), param error {:.4} -> {:.4}",
        report.initial_loss,
        report.best_loss,
        report.reduction(),
        report.initial_param_error,
        report.best_param_error
    )?;
    Ok(report)
}

/// `bench materials`: forward and forward+backward time of the library's
/// largest graph (most nodes) at 512^2 and 2048^2.
pub fn bench(lib: &Library, out: &mut dyn Write) -> Result<(), CommandError> {
    let largest = lib
        .materials()
        .iter()
        .max_by_key(|e| e.graph.node_count())
        .ok_or(CommandError::EmptyLibrary)?;
    let g = &largest.graph;
    writeln!(
        out,
        "largest graph: `{}` ({} nodes, {} params), {} threads",
        g.meta.name,
        g.node_count(),
        g.param_info().len(),
        rayon::current_num_threads()
    )?;
    for size in [512usize, 2048] {
        let reps = if size <= 512 { 5 } else { 2 };
        let mut fwd = f64::INFINITY;
        let mut both = f64::INFINITY;
        for _ in 0..reps {
            let t = Instant::now();
            let maps = g.evaluate(size);
            fwd = fwd.min(t.elapsed().as_secs_f64());
            drop(maps);
            let t = Instant::now();
            let (maps, tape) = g.evaluate_with_tape(size);
            let mut grads = super::graph::MapGrads::zeros(size);
            grads.basecolor.data.iter_mut().for_each(|v| *v = 1.0);
            grads.roughness.data.iter_mut().for_each(|v| *v = 1.0);
            grads
                .normal
                .data
                .iter_mut()
                .step_by(3)
                .for_each(|v| *v = 1.0);
            let d = g.backward(&tape, &grads);
            both = both.min(t.elapsed().as_secs_f64());
            drop((maps, d));
        }
        writeln!(
            out,
            "{size:>5}^2  forward {:8.1} ms  forward+backward {:8.1} ms",
            fwd * 1e3,
            both * 1e3
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes a contact sheet and per-material renders to the folder named by
    /// `TEXPRO_PREVIEW`, for looking at the library.
    #[test]
    #[ignore = "writes pictures for a person to look at"]
    fn preview_library() {
        let dir = PathBuf::from(
            std::env::var("TEXPRO_PREVIEW").unwrap_or_else(|_| "/tmp/texpro-preview".into()),
        );
        std::fs::create_dir_all(&dir).expect("preview dir");
        let lib = Library::embedded().expect("library");
        let only = std::env::var("TEXPRO_PREVIEW_ONLY").unwrap_or_default();
        let size: usize = std::env::var("TEXPRO_PREVIEW_SIZE")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(256);
        for e in lib.materials() {
            if !only.is_empty()
                && !only
                    .split(',')
                    .any(|o| e.graph.meta.category == o || e.graph.meta.name == o)
            {
                continue;
            }
            let maps = e.graph.evaluate(size);
            let ex = render_exemplar(&maps, &ExemplarLight::default());
            let items = vec![
                (ex, e.graph.meta.name.clone(), "exemplar".to_string()),
                (maps.basecolor.clone(), "basecolor".into(), String::new()),
                (
                    super::super::png::encode_normals(&maps.normal),
                    "normal".into(),
                    String::new(),
                ),
                (
                    super::super::image::Image {
                        n: size,
                        c: 3,
                        data: maps.roughness.data.iter().flat_map(|v| [*v; 3]).collect(),
                    },
                    "roughness".into(),
                    String::new(),
                ),
            ];
            write_contact_sheet(&items, 4, &dir.join(format!("{}.png", e.graph.meta.name)))
                .expect("write");
        }
        if only.is_empty() {
            sheet(&lib, &dir.join("sheet.png"), 128).expect("sheet");
        }
    }
}

#[cfg(test)]
mod bench_tests {
    /// `TEXPRO_BENCH=1 cargo test --lib bench_materials -- --ignored --nocapture`
    #[test]
    #[ignore = "a benchmark, not a test"]
    fn bench_materials() {
        let lib = super::Library::embedded().expect("library");
        super::bench(&lib, &mut std::io::stdout()).expect("bench");
    }
}
