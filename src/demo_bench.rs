//! `texpro-flow bench demo`: the whole demo (or any workflow) run by two
//! binaries side by side on the same machine — this one and a baseline (say
//! a build of the previous `main`) — each in a fresh cache and out folder,
//! alternating which goes first, `runs` times. It prints, per stage and
//! item, the median of the stage's own time (from the run's ledger) for
//! both and their ratio, the medians of the whole runs' wall times, and the
//! PSNR of every `relight/*.png` preview of the last run against the
//! baseline's (8-bit RGB over the whole image; infinite when identical).
//!
//! Timings on a shared machine are noisy: the ratio of two binaries run in
//! turn under the same load is the figure to read, not either time alone.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use crate::material::commands::{load_average, median, proc_stat_seconds};

/// What `bench demo` runs.
#[derive(Debug, Clone)]
pub struct DemoBenchOptions {
    /// The binary measured against (run first in even rounds).
    pub baseline: PathBuf,
    /// The binary measured (this one by default).
    pub candidate: PathBuf,
    pub workflow: PathBuf,
    /// Rounds; each runs both binaries once.
    pub runs: usize,
    /// `--jobs` of every run (all cores when unset).
    pub jobs: Option<usize>,
    /// `--set` overrides passed to both binaries.
    pub set: Vec<String>,
    /// Keep the runs' caches and outputs here (a temporary folder otherwise).
    pub keep: Option<PathBuf>,
}

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum DemoBenchError {
    #[error("cannot run `{binary}`: {reason}")]
    Spawn { binary: PathBuf, reason: String },
    #[error("`{binary}` failed on `{workflow}` (exit {code:?}): {stderr}")]
    Failed {
        binary: PathBuf,
        workflow: PathBuf,
        code: Option<i32>,
        stderr: String,
    },
    #[error("`{path}`: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("`{path}` and `{other}` differ in size ({a:?} vs {b:?})")]
    Size {
        path: PathBuf,
        other: PathBuf,
        a: (u32, u32),
        b: (u32, u32),
    },
}

fn io(path: &Path, e: impl std::fmt::Display) -> DemoBenchError {
    DemoBenchError::Io {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// One run's figures: its wall and CPU seconds and each (stage, item)'s
/// seconds.
#[derive(Debug, Clone, Default)]
pub struct RunTimes {
    pub wall: f64,
    /// User plus system seconds of the run's process (NaN where unknown):
    /// a loaded machine inflates it much less than the wall time.
    pub cpu: f64,
    pub stages: BTreeMap<(String, String), f64>,
}

/// Runs `binary run workflow` with its cache and out folder under `dir`.
fn run_once(
    binary: &Path,
    options: &DemoBenchOptions,
    dir: &Path,
) -> Result<RunTimes, DemoBenchError> {
    let mut command = Command::new(binary);
    command
        .arg("run")
        .arg(&options.workflow)
        .args(["-q", "--json", "--set"])
        .arg(format!("workflow.cache={}", dir.join("cache").display()))
        .arg("--set")
        .arg(format!("workflow.out={}", dir.join("out").display()));
    if let Some(jobs) = options.jobs {
        command.arg("--jobs").arg(jobs.to_string());
    }
    for set in &options.set {
        command.arg("--set").arg(set);
    }
    let start = Instant::now();
    let cpu_before = proc_stat_seconds(true);
    let output = command.output().map_err(|e| DemoBenchError::Spawn {
        binary: binary.to_path_buf(),
        reason: e.to_string(),
    })?;
    let wall = start.elapsed().as_secs_f64();
    let cpu = match (cpu_before, proc_stat_seconds(true)) {
        (Some(a), Some(b)) => b - a,
        _ => f64::NAN,
    };
    let stdout = String::from_utf8_lossy(&output.stdout);
    let summary = stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok());
    let failed = summary
        .as_ref()
        .and_then(|s| s["failed"].as_u64())
        .is_none_or(|n| n > 0);
    if !output.status.success() || failed {
        let stderr = String::from_utf8_lossy(&output.stderr);
        return Err(DemoBenchError::Failed {
            binary: binary.to_path_buf(),
            workflow: options.workflow.clone(),
            code: output.status.code(),
            stderr: stderr.lines().rev().take(8).collect::<Vec<_>>().join(" | "),
        });
    }
    let ledger = summary
        .as_ref()
        .and_then(|s| s["ledger"].as_str())
        .map(PathBuf::from)
        .ok_or_else(|| io(binary, "the run's JSON summary names no ledger"))?;
    let text = std::fs::read_to_string(&ledger).map_err(|e| io(&ledger, e))?;
    Ok(RunTimes {
        wall,
        cpu,
        stages: ledger_times(&text),
    })
}

/// The seconds of every stage that ran, per (stage, item), from a ledger.
pub fn ledger_times(text: &str) -> BTreeMap<(String, String), f64> {
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let Ok(event) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        if event["event"] != "ran" {
            continue;
        }
        if let (Some(stage), Some(item), Some(ms)) = (
            event["stage"].as_str(),
            event["item"].as_str(),
            event["duration_ms"].as_f64(),
        ) {
            *out.entry((stage.to_string(), item.to_string()))
                .or_insert(0.0) += ms / 1000.0;
        }
    }
    out
}

/// PSNR in dB of two 8-bit images over all pixels and channels (peak 255);
/// infinite when identical.
pub fn psnr_rgb8(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    let sum: f64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
        .sum();
    let mse = sum / a.as_raw().len().max(1) as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    }
}

/// One preview compared with the baseline's.
#[derive(Debug, Clone)]
pub struct PreviewPsnr {
    pub item: String,
    pub file: String,
    pub psnr: f64,
}

/// Every `<item>/relight/*.png` under `candidate` (an out folder) but the
/// contact sheet, against the same file under `baseline`.
pub fn compare_previews(
    baseline: &Path,
    candidate: &Path,
) -> Result<Vec<PreviewPsnr>, DemoBenchError> {
    let mut out = Vec::new();
    let mut items: Vec<PathBuf> = std::fs::read_dir(candidate)
        .map_err(|e| io(candidate, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("relight").is_dir())
        .collect();
    items.sort();
    for item_dir in items {
        let item = item_dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let relight = item_dir.join("relight");
        let mut files: Vec<String> = std::fs::read_dir(&relight)
            .map_err(|e| io(&relight, e))?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|f| f.ends_with(".png") && f != crate::render::relight::preview::CONTACT_SHEET)
            .collect();
        files.sort();
        for file in files {
            let new_path = relight.join(&file);
            let old_path = baseline.join(&item).join("relight").join(&file);
            let load = |p: &Path| image::open(p).map(|i| i.into_rgb8()).map_err(|e| io(p, e));
            let (a, b) = (load(&old_path)?, load(&new_path)?);
            if a.dimensions() != b.dimensions() {
                return Err(DemoBenchError::Size {
                    path: old_path,
                    other: new_path,
                    a: a.dimensions(),
                    b: b.dimensions(),
                });
            }
            out.push(PreviewPsnr {
                item: item.clone(),
                file,
                psnr: psnr_rgb8(&a, &b),
            });
        }
    }
    Ok(out)
}

/// The PSNR table of [`compare_previews`] with its minimum and median.
pub fn format_psnr(rows: &[PreviewPsnr]) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "previews against the baseline's (PSNR, 8-bit RGB):");
    for r in rows {
        let _ = writeln!(out, "  {:<8} {:<22} {:>7.2} dB", r.item, r.file, r.psnr);
    }
    let mut v: Vec<f64> = rows.iter().map(|r| r.psnr).collect();
    if !v.is_empty() {
        let min = v.iter().copied().fold(f64::INFINITY, f64::min);
        let _ = writeln!(
            out,
            "  {} images: min {min:.2} dB, median {:.2} dB",
            v.len(),
            median(&mut v)
        );
    }
    out
}

/// Runs the benchmark and returns its report (plain text). `progress` hears
/// of each run as it ends.
pub fn bench_demo(
    options: &DemoBenchOptions,
    mut progress: impl FnMut(&str),
) -> Result<String, DemoBenchError> {
    let temp;
    let root = match &options.keep {
        Some(dir) => dir.clone(),
        None => {
            temp = tempfile::tempdir().map_err(|e| io(&std::env::temp_dir(), e))?;
            temp.path().to_path_buf()
        }
    };
    let binaries = [
        ("baseline", &options.baseline),
        ("candidate", &options.candidate),
    ];
    let mut times: [Vec<RunTimes>; 2] = [Vec::new(), Vec::new()];
    let mut last_out = [PathBuf::new(), PathBuf::new()];
    for round in 0..options.runs.max(1) {
        let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
        for which in order {
            let (label, binary) = binaries[which];
            let dir = root.join(format!("run{round}-{label}"));
            if dir.exists() {
                std::fs::remove_dir_all(&dir).map_err(|e| io(&dir, e))?;
            }
            let t = run_once(binary, options, &dir)?;
            progress(&format!(
                "round {round}: {label} {:.1} s wall, {:.1} s cpu",
                t.wall, t.cpu
            ));
            times[which].push(t);
            last_out[which] = dir.join("out");
        }
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "bench demo: `{}`, {} rounds (medians), baseline `{}`, candidate `{}`, \
         {} threads available, load average at the end {}",
        options.workflow.display(),
        options.runs.max(1),
        options.baseline.display(),
        options.candidate.display(),
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        load_average()
    );
    let _ = writeln!(
        out,
        "{:<12} {:<8} {:>11} {:>11} {:>8}",
        "stage", "item", "baseline s", "candidate s", "ratio"
    );
    let keys: std::collections::BTreeSet<(String, String)> = times
        .iter()
        .flatten()
        .flat_map(|t| t.stages.keys().cloned())
        .collect();
    let med = |which: usize, key: &(String, String)| {
        let mut v: Vec<f64> = times[which]
            .iter()
            .filter_map(|t| t.stages.get(key).copied())
            .collect();
        (!v.is_empty()).then(|| median(&mut v))
    };
    let mut totals: BTreeMap<String, [f64; 2]> = BTreeMap::new();
    for key in &keys {
        let (a, b) = (med(0, key), med(1, key));
        let total = totals.entry(key.0.clone()).or_default();
        total[0] += a.unwrap_or(0.0);
        total[1] += b.unwrap_or(0.0);
        let show = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{x:.2}"));
        let ratio = match (a, b) {
            (Some(a), Some(b)) if b > 0.0 => format!("{:.1}x", a / b),
            _ => "-".into(),
        };
        let _ = writeln!(
            out,
            "{:<12} {:<8} {:>11} {:>11} {:>8}",
            key.0,
            key.1,
            show(a),
            show(b),
            ratio
        );
    }
    let _ = writeln!(out, "stage totals (sum over items):");
    for (stage, [a, b]) in &totals {
        let ratio = if *b > 0.0 {
            format!("{:.1}x", a / b)
        } else {
            "-".into()
        };
        let _ = writeln!(out, "  {stage:<19} {a:>11.2} {b:>11.2} {ratio:>8}");
    }
    for (what, pick) in [("wall", 0), ("cpu", 1)] {
        let m = |which: usize| {
            median(
                &mut times[which]
                    .iter()
                    .map(|t| if pick == 0 { t.wall } else { t.cpu })
                    .collect::<Vec<_>>(),
            )
        };
        let (a, b) = (m(0), m(1));
        let _ = writeln!(
            out,
            "whole run ({what}): baseline {a:.2} s, candidate {b:.2} s, ratio {:.2}x",
            a / b
        );
    }
    let psnr = compare_previews(&last_out[0], &last_out[1])?;
    if !psnr.is_empty() {
        out.push_str(&format_psnr(&psnr));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ledger_times_sum_the_ran_events_per_stage_and_item() {
        let text = [
            r#"{"time":1,"item":"chair","stage":"relight","event":"started","key":"a"}"#,
            r#"{"time":2,"item":"chair","stage":"relight","event":"ran","key":"a","duration_ms":2500}"#,
            r#"{"time":2,"item":"bed","stage":"relight","event":"cached","key":"b"}"#,
            r#"{"time":3,"item":"-","stage":"exemplars","event":"ran","key":"c","duration_ms":40}"#,
            "not json",
        ]
        .join("\n");
        let t = ledger_times(&text);
        assert_eq!(t.len(), 2);
        assert_eq!(t[&("relight".into(), "chair".into())], 2.5);
        assert_eq!(t[&("exemplars".into(), "-".into())], 0.04);
    }

    #[test]
    fn previews_are_compared_file_by_file_with_the_psnr_of_their_difference() {
        let dir = tempfile::tempdir().unwrap();
        let write = |root: &str, item: &str, file: &str, v: u8| {
            let d = dir.path().join(root).join(item).join("relight");
            std::fs::create_dir_all(&d).unwrap();
            image::RgbImage::from_pixel(4, 4, image::Rgb([v, v, v]))
                .save(d.join(file))
                .unwrap();
        };
        write("old", "chair", "env_sky_view0.png", 100);
        write("new", "chair", "env_sky_view0.png", 100);
        // An offset of 1 level everywhere: 10 log10(255^2) dB.
        write("old", "chair", "point_ne_view0.png", 100);
        write("new", "chair", "point_ne_view0.png", 101);
        write("new", "chair", "contact_sheet.png", 0);
        let rows = compare_previews(&dir.path().join("old"), &dir.path().join("new")).unwrap();
        assert_eq!(rows.len(), 2);
        assert!(rows[0].psnr.is_infinite());
        assert!((rows[1].psnr - 20.0 * 255f64.log10()).abs() < 1e-9);
        assert!(format_psnr(&rows).contains("2 images: min 48.13 dB"));
        // A preview the baseline lacks is an error naming it.
        write("new", "bed", "env_sky_view0.png", 1);
        let err = compare_previews(&dir.path().join("old"), &dir.path().join("new"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bed") && err.contains("env_sky_view0.png"),
            "{err}"
        );
    }
}
