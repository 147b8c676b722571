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

/// Side at which [`bench`] times every material to find the most expensive
/// (fine enough that fBm octaves faded out at small sizes count).
const BENCH_PICK_SIZE: usize = 512;

/// `bench materials`: forward and forward+backward time of the library's
/// most expensive graph (the slowest forward at `BENCH_PICK_SIZE`, which
/// is not always the one with the most nodes) at 512^2 and 2048^2: the
/// median of several runs, with the machine's load average (the bench
/// machine is shared, so the load says how far to trust the figures), and
/// where the time goes per node. `only` benchmarks that material instead.
pub fn bench(lib: &Library, only: Option<&str>, out: &mut dyn Write) -> Result<(), CommandError> {
    let time = |f: &mut dyn FnMut()| {
        let t = Instant::now();
        f();
        t.elapsed().as_secs_f64()
    };
    // Wall time and the process's CPU time of one run.
    let time_cpu = |f: &mut dyn FnMut()| {
        let c = cpu_seconds();
        let wall = time(f);
        (wall, cpu_seconds().zip(c).map(|(b, a)| b - a))
    };
    if let Some(name) = only {
        lib.get(name).ok_or_else(|| CommandError::UnknownMaterial {
            name: name.to_string(),
        })?;
    }
    let mut costs: Vec<(f64, &Graph)> = lib
        .materials()
        .iter()
        .filter(|e| only.is_none_or(|n| e.graph.meta.name == n))
        .map(|e| {
            let best = (0..2)
                .map(|_| {
                    time(&mut || {
                        e.graph.evaluate(BENCH_PICK_SIZE);
                    })
                })
                .fold(f64::INFINITY, f64::min);
            (best, &e.graph)
        })
        .collect();
    costs.sort_by(|a, b| b.0.total_cmp(&a.0));
    let &(_, g) = costs.first().ok_or(CommandError::EmptyLibrary)?;
    let runners_up: Vec<String> = costs
        .iter()
        .take(4)
        .map(|(t, g)| format!("{} {:.1} ms", g.meta.name, t * 1e3))
        .collect();
    writeln!(
        out,
        "slowest forward at {BENCH_PICK_SIZE}^2: {}",
        runners_up.join(", ")
    )?;
    writeln!(
        out,
        "benchmarking `{}` ({} nodes, {} params), {} threads, load average {}",
        g.meta.name,
        g.node_count(),
        g.param_info().len(),
        rayon::current_num_threads(),
        load_average()
    )?;
    writeln!(
        out,
        "(wall: median of the runs; cpu: median CPU seconds of the process per run, \
         which a loaded machine does not inflate as much: on idle cores, wall ~ cpu / threads)"
    )?;
    for (size, reps) in [(512usize, 9usize), (2048, 5)] {
        let (mut fwd, mut fwd_cpu) = (Vec::with_capacity(reps), Vec::new());
        let (mut both, mut both_cpu) = (Vec::with_capacity(reps), Vec::new());
        for _ in 0..reps {
            let (w, c) = time_cpu(&mut || {
                g.evaluate(size);
            });
            fwd.push(w);
            fwd_cpu.extend(c);
            let (w, c) = time_cpu(&mut || {
                let (_, tape) = g.evaluate_with_tape(size);
                g.backward(&tape, &unit_grads(size));
            });
            both.push(w);
            both_cpu.extend(c);
        }
        let cpu = |v: &mut Vec<f64>| {
            if v.is_empty() {
                "n/a".to_string()
            } else {
                format!("{:.0} ms", median(v) * 1e3)
            }
        };
        writeln!(
            out,
            "{size:>5}^2  forward {:8.1} ms (cpu {})  forward+backward {:8.1} ms (cpu {})  \
             [{reps} runs; forward min {:.1}, max {:.1}]",
            median(&mut fwd) * 1e3,
            cpu(&mut fwd_cpu),
            median(&mut both) * 1e3,
            cpu(&mut both_cpu),
            fwd[0] * 1e3,
            fwd[reps - 1] * 1e3,
        )?;
    }
    writeln!(out, "per node at 2048^2 (forward, adjoint):")?;
    for t in g.profile(&unit_grads(2048)).iter().take(8) {
        writeln!(
            out,
            "  {:<20} {:<17} {:7.1} ms {:7.1} ms",
            t.id,
            t.op,
            t.forward_s * 1e3,
            t.adjoint_s * 1e3
        )?;
    }
    writeln!(out, "load average after: {}", load_average())?;
    Ok(())
}

/// Gradients of 1 on base colour, roughness and the normal's x: every
/// adjoint that feeds them runs.
fn unit_grads(size: usize) -> super::graph::MapGrads {
    let mut grads = super::graph::MapGrads::zeros(size);
    grads.basecolor.data.fill(1.0);
    grads.roughness.data.fill(1.0);
    grads
        .normal
        .data
        .iter_mut()
        .step_by(3)
        .for_each(|v| *v = 1.0);
    grads
}

/// Sorts `v` and returns its median.
pub(crate) fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// User plus system CPU seconds of this process so far (Linux, from
/// `/proc/self/stat` at the usual 100 ticks per second), or `None`.
fn cpu_seconds() -> Option<f64> {
    proc_stat_seconds(false)
}

/// User plus system CPU seconds from `/proc/self/stat` (100 ticks per
/// second): this process's own, or (`children`) those of the children it
/// has waited for.
pub(crate) fn proc_stat_seconds(children: bool) -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which is in parentheses and may hold
    // spaces): state is field 3, utime and stime are fields 14 and 15,
    // cutime and cstime 16 and 17.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let k = if children { 13 } else { 11 };
    let ticks: f64 = f.get(k)?.parse::<f64>().ok()? + f.get(k + 1)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// The 1, 5 and 15 minute load averages (Linux), or `unknown`.
pub(crate) fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|| "unknown".into())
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
        super::bench(&lib, None, &mut std::io::stdout()).expect("bench");
    }
}
