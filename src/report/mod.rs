//! `texpro-flow report WF`: one static HTML page (plus its images) per
//! workflow, readable in a browser with no server.
//!
//! The page is built from what the runner recorded, not from stage internals:
//! the ledgers (counts, failures, usage), the refs of each item's latest run,
//! and each stage's cached entry and outputs. Images are copied next to the page
//! under their digest; JSON outputs are shown as tables where their shape is
//! known (agent answers, matches, fitted parts with loss curves as inline SVG)
//! and as text otherwise. Every string that came from an item, a service or a
//! file is HTML-escaped.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::cache::{Artifact, Entry, Store};
use crate::exec::{RunOptions, Session};
use crate::workflow::Workflow;

/// Why a report could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{0}")]
    Session(#[from] crate::exec::SessionError),
    #[error("cannot write the report to `{}`: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// What was written.
#[derive(Debug)]
pub struct ReportSummary {
    pub index: PathBuf,
    pub items: usize,
    pub images: usize,
}

/// Escapes text for HTML element content and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            other => out.push(other),
        }
    }
    out
}

/// At most this many images are shown per stage output folder.
const MAX_IMAGES_PER_OUTPUT: usize = 24;
/// JSON shown as text is cut after this many bytes.
const MAX_JSON_TEXT: usize = 6000;

struct Writer<'a> {
    store: &'a Store,
    dir: PathBuf,
    images: usize,
}

impl Writer<'_> {
    fn io(&self, path: &Path, source: std::io::Error) -> ReportError {
        ReportError::Write {
            path: path.to_path_buf(),
            source,
        }
    }

    /// Copies a blob next to the page (once) and returns its relative path.
    fn copy_blob(
        &mut self,
        digest: &crate::cache::BlobDigest,
        extension: &str,
    ) -> Result<String, ReportError> {
        let relative = format!("files/{}.{extension}", digest.as_str());
        let target = self.dir.join(&relative);
        if !target.exists() {
            let source = self.store.blob_path(digest);
            std::fs::copy(&source, &target).map_err(|e| self.io(&target, e))?;
        }
        self.images += 1;
        Ok(relative)
    }
}

fn extension_of(name: &str) -> Option<&'static str> {
    let lower = name.to_ascii_lowercase();
    if lower.ends_with(".png") {
        Some("png")
    } else if lower.ends_with(".jpg") || lower.ends_with(".jpeg") {
        Some("jpg")
    } else {
        None
    }
}

/// Writes the report of a workflow under `dir` (default `<out>/report`).
pub fn write(workflow: &Workflow, dir: Option<&Path>) -> Result<ReportSummary, ReportError> {
    let session = Session::open(workflow, &RunOptions::default())?;
    let dir = dir
        .map(Path::to_path_buf)
        .unwrap_or_else(|| workflow.out_dir.join("report"));
    let files = dir.join("files");
    std::fs::create_dir_all(&files).map_err(|source| ReportError::Write {
        path: files.clone(),
        source,
    })?;
    let mut writer = Writer {
        store: &session.store,
        dir: dir.clone(),
        images: 0,
    };
    let status = crate::exec::plan::status(&workflow.cache_dir, &workflow.name);
    let mut html = String::new();
    let title = format!("texpro-flow report: {}", workflow.name);
    let _ = write!(
        html,
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title>\n<style>{STYLE}</style></head><body>\n<h1>{}</h1>\n",
        escape(&title),
        escape(&title)
    );

    // Summary.
    let runs = crate::cache::Ledger::read_all(&workflow.cache_dir, &workflow.name);
    let (ran, cached) = runs.last().map_or((0, 0), |(_, events)| {
        (
            events.iter().filter(|e| e.event == "ran").count(),
            events.iter().filter(|e| e.event == "cached").count(),
        )
    });
    let mut stage_time: BTreeMap<String, (u64, usize)> = BTreeMap::new();
    for (_, events) in &runs {
        for event in events.iter().filter(|e| e.event == "ran") {
            let slot = stage_time.entry(event.stage.clone()).or_default();
            slot.0 += event.duration_ms.unwrap_or(0);
            slot.1 += 1;
        }
    }
    let failed_items: std::collections::BTreeSet<&str> =
        status.failures.iter().map(|f| f.item.as_str()).collect();
    let _ = write!(
        html,
        "<section class=\"summary\"><h2>Summary</h2><table>\
         <tr><th>items</th><td>{}</td></tr>\
         <tr><th>items with a failure</th><td>{}</td></tr>\
         <tr><th>latest run</th><td>{ran} ran, {cached} cached</td></tr>\
         <tr><th>runs recorded</th><td>{}</td></tr>\
         <tr><th>paid calls</th><td>{} calls, {} prompt + {} completion tokens, ${:.4}</td></tr></table>",
        session.items.len(),
        failed_items.len(),
        status.runs,
        status.usage.calls,
        status.usage.prompt_tokens,
        status.usage.completion_tokens,
        status.usage.cost_usd,
    );
    html.push_str("<h3>Time per stage (all runs)</h3><table><tr><th>stage</th><th>executions</th><th>total s</th><th>mean s</th></tr>");
    for stage in &workflow.stages {
        if let Some((ms, n)) = stage_time.get(&stage.name) {
            let _ = write!(
                html,
                "<tr><td>{}</td><td>{n}</td><td>{:.2}</td><td>{:.3}</td></tr>",
                escape(&stage.name),
                *ms as f64 / 1000.0,
                *ms as f64 / 1000.0 / (*n).max(1) as f64
            );
        }
    }
    html.push_str("</table>");
    if !status.failures.is_empty() {
        html.push_str("<h3>Failures</h3><table class=\"failures\"><tr><th>item</th><th>stage</th><th>class</th><th>error</th></tr>");
        for failure in &status.failures {
            let _ = write!(
                html,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td><pre>{}</pre></td></tr>",
                escape(&failure.item),
                escape(&failure.stage),
                escape(&format!("{:?}", failure.class).to_lowercase()),
                escape(&failure.error)
            );
        }
        html.push_str("</table>");
    }
    html.push_str("</section>\n<nav><h2>Items</h2><ul>");
    for item in &session.items {
        let _ = write!(
            html,
            "<li><a href=\"#item-{}\">{}</a></li>",
            escape(&anchor(&item.id)),
            escape(&item.id)
        );
    }
    html.push_str("</ul></nav>\n");

    // Per-run stages.
    let run_refs = session.store.read_refs(&workflow.name, ".run");
    if !run_refs.is_empty() {
        html.push_str("<section class=\"item\"><h2>Per-run stages</h2>");
        for stage in &workflow.stages {
            if let Some(entry) = run_refs
                .get(&stage.name)
                .and_then(|k| session.store.read_entry(k))
            {
                stage_section(
                    &mut writer,
                    &mut html,
                    &stage.name,
                    stage.kind.kind(),
                    &entry,
                )?;
            }
        }
        html.push_str("</section>");
    }

    // Items.
    for item in &session.items {
        let _ = write!(
            html,
            "<section class=\"item\" id=\"item-{}\"><h2>{}</h2>",
            escape(&anchor(&item.id)),
            escape(&item.id)
        );
        for key in ["object", "prompt", "category"] {
            if let Some(value) = item.field_text(key) {
                let _ = write!(html, "<p><b>{key}</b>: {}</p>", escape(&value));
            }
        }
        let refs = session.store.read_refs(&workflow.name, &item.id);
        for stage in &workflow.stages {
            if stage.scope == crate::stage::Scope::Run {
                continue;
            }
            match refs
                .get(&stage.name)
                .and_then(|k| session.store.read_entry(k))
            {
                Some(entry) => stage_section(
                    &mut writer,
                    &mut html,
                    &stage.name,
                    stage.kind.kind(),
                    &entry,
                )?,
                None => {
                    let failure = status
                        .failures
                        .iter()
                        .find(|f| f.item == item.id && f.stage == stage.name);
                    let _ = write!(
                        html,
                        "<div class=\"stage missing\"><h3>{}</h3><p>{}</p></div>",
                        escape(&stage.name),
                        escape(&failure.map_or("not run yet".to_string(), |f| format!(
                            "failed: {}",
                            f.error
                        )))
                    );
                }
            }
        }
        html.push_str("</section>\n");
    }
    html.push_str("</body></html>\n");
    let index = dir.join("index.html");
    std::fs::write(&index, html).map_err(|source| ReportError::Write {
        path: index.clone(),
        source,
    })?;
    Ok(ReportSummary {
        index,
        items: session.items.len(),
        images: writer.images,
    })
}

fn anchor(id: &str) -> String {
    id.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn stage_section(
    writer: &mut Writer<'_>,
    html: &mut String,
    name: &str,
    kind: &str,
    entry: &Entry,
) -> Result<(), ReportError> {
    let _ = write!(
        html,
        "<div class=\"stage\"><h3>{} <small>{} · {:.2} s</small>",
        escape(name),
        escape(kind),
        entry.duration_ms as f64 / 1000.0
    );
    for (key, value) in &entry.notes {
        let text = match value {
            serde_json::Value::String(s) => s.clone(),
            other => other.to_string(),
        };
        let class = if ["synthetic", "mock", "model-free"]
            .iter()
            .any(|label| text.contains(label))
        {
            "badge offline"
        } else {
            "badge"
        };
        let _ = write!(
            html,
            " <span class=\"{class}\">{}: {}</span>",
            escape(key),
            escape(&text)
        );
    }
    html.push_str("</h3>");
    for (output, artifact) in &entry.outputs {
        output_section(writer, html, output, artifact)?;
    }
    html.push_str("</div>");
    Ok(())
}

fn output_section(
    writer: &mut Writer<'_>,
    html: &mut String,
    output: &str,
    artifact: &Artifact,
) -> Result<(), ReportError> {
    use crate::stage::ArtifactType;
    let _ = write!(html, "<div class=\"output\"><h4>{}</h4>", escape(output));
    match artifact.ty {
        ArtifactType::Image => {
            let path = writer.copy_blob(&artifact.digest, "png")?;
            let _ = write!(
                html,
                "<figure><img src=\"{}\" alt=\"{}\"></figure>",
                escape(&path),
                escape(output)
            );
        }
        ArtifactType::Json => {
            let bytes = std::fs::read(writer.store.blob_path(&artifact.digest)).unwrap_or_default();
            json_section(html, &bytes);
        }
        ArtifactType::Images | ArtifactType::Dir => {
            let Some(manifest) = writer.store.read_manifest(&artifact.digest) else {
                html.push_str("<p>(folder manifest missing)</p></div>");
                return Ok(());
            };
            html.push_str("<div class=\"gallery\">");
            let mut shown = 0;
            for file in &manifest.files {
                let Some(extension) = extension_of(&file.path) else {
                    continue;
                };
                if shown == MAX_IMAGES_PER_OUTPUT {
                    let _ = write!(html, "<p>… and more images</p>");
                    break;
                }
                let path = writer.copy_blob(&file.digest, extension)?;
                let _ = write!(
                    html,
                    "<figure><img src=\"{}\" alt=\"{}\" loading=\"lazy\"><figcaption>{}</figcaption></figure>",
                    escape(&path),
                    escape(&file.path),
                    escape(&file.path)
                );
                shown += 1;
            }
            html.push_str("</div>");
            for file in manifest.files.iter().filter(|f| f.path.ends_with(".json")) {
                let bytes = std::fs::read(writer.store.blob_path(&file.digest)).unwrap_or_default();
                let _ = write!(html, "<details><summary>{}</summary>", escape(&file.path));
                json_section(html, &bytes);
                html.push_str("</details>");
            }
        }
        ArtifactType::Mesh | ArtifactType::File | ArtifactType::Any => {
            let _ = write!(
                html,
                "<p>{} bytes, sha256 {}</p>",
                artifact.size,
                escape(&artifact.digest.as_str()[..16])
            );
        }
    }
    html.push_str("</div>");
    Ok(())
}

/// Known JSON shapes as tables and curves, anything else as text.
fn json_section(html: &mut String, bytes: &[u8]) {
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(bytes) else {
        let text = String::from_utf8_lossy(&bytes[..bytes.len().min(MAX_JSON_TEXT)]).into_owned();
        let _ = write!(html, "<pre>{}</pre>", escape(&text));
        return;
    };
    if let Some(parts) = value.get("parts").and_then(|p| p.as_array()) {
        parts_table(html, parts);
    }
    if let Some(curves) = value.get("loss_curve").and_then(|c| c.as_object()) {
        html.push_str(&loss_svg(curves));
    }
    let text = serde_json::to_string_pretty(&value).unwrap_or_default();
    let cut = if text.len() > MAX_JSON_TEXT {
        let mut end = MAX_JSON_TEXT;
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        format!("{}\n…", &text[..end])
    } else {
        text
    };
    let _ = write!(
        html,
        "<details><summary>JSON</summary><pre>{}</pre></details>",
        escape(&cut)
    );
}

/// A table of `parts` with the columns they have (name, categories, material, ...).
fn parts_table(html: &mut String, parts: &[serde_json::Value]) {
    const COLUMNS: &[&str] = &[
        "name",
        "categories",
        "source",
        "material",
        "category",
        "loss",
        "scale",
        "uv_scale",
        "fit_psnr",
        "view",
        "pixels",
    ];
    let present: Vec<&str> = COLUMNS
        .iter()
        .copied()
        .filter(|c| parts.iter().any(|p| p.get(*c).is_some()))
        .collect();
    if present.is_empty() {
        return;
    }
    html.push_str("<table class=\"parts\"><tr>");
    for column in &present {
        let _ = write!(html, "<th>{column}</th>");
    }
    html.push_str("</tr>");
    for part in parts {
        html.push_str("<tr>");
        for column in &present {
            let cell = match part.get(*column) {
                Some(serde_json::Value::String(s)) => s.clone(),
                Some(serde_json::Value::Array(items)) => items
                    .iter()
                    .map(|v| v.as_str().map_or_else(|| v.to_string(), str::to_string))
                    .collect::<Vec<_>>()
                    .join(", "),
                Some(serde_json::Value::Number(n)) => n.as_f64().map_or_else(
                    || n.to_string(),
                    |f| {
                        if f.fract() == 0.0 {
                            format!("{f}")
                        } else {
                            format!("{f:.4}")
                        }
                    },
                ),
                Some(other) => other.to_string(),
                None => String::new(),
            };
            let _ = write!(html, "<td>{}</td>", escape(&cell));
        }
        html.push_str("</tr>");
    }
    html.push_str("</table>");
}

/// Loss curves as an inline SVG, log-scaled, one polyline per term.
pub fn loss_svg(curves: &serde_json::Map<String, serde_json::Value>) -> String {
    const W: f64 = 480.0;
    const H: f64 = 200.0;
    const COLOURS: &[&str] = &[
        "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b",
    ];
    let series: Vec<(&String, Vec<f64>)> = curves
        .iter()
        .filter_map(|(name, v)| {
            let values: Vec<f64> = v
                .as_array()?
                .iter()
                .filter_map(|x| x.as_f64())
                .filter(|x| x.is_finite() && *x > 0.0)
                .collect();
            (values.len() >= 2).then_some((name, values))
        })
        .collect();
    if series.is_empty() {
        return String::new();
    }
    let (lo, hi) = series
        .iter()
        .flat_map(|(_, v)| v.iter())
        .fold((f64::MAX, f64::MIN), |(lo, hi), &x| {
            (lo.min(x.ln()), hi.max(x.ln()))
        });
    let span = (hi - lo).max(1e-9);
    let mut svg = format!(
        "<svg class=\"curve\" viewBox=\"0 0 {W} {}\" width=\"{W}\" height=\"{}\" xmlns=\"http://www.w3.org/2000/svg\"><rect width=\"{W}\" height=\"{H}\" fill=\"#fafafa\" stroke=\"#ccc\"/>",
        H + 20.0,
        H + 20.0
    );
    for (index, (name, values)) in series.iter().enumerate() {
        let colour = COLOURS[index % COLOURS.len()];
        let n = values.len() - 1;
        let points: Vec<String> = values
            .iter()
            .enumerate()
            .map(|(i, v)| {
                format!(
                    "{:.1},{:.1}",
                    i as f64 / n as f64 * W,
                    H - (v.ln() - lo) / span * (H - 10.0) - 5.0
                )
            })
            .collect();
        let _ = write!(
            svg,
            "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"1.5\" points=\"{}\"/>",
            points.join(" ")
        );
        let _ = write!(
            svg,
            "<text x=\"{}\" y=\"{}\" font-size=\"11\" fill=\"{colour}\">{}</text>",
            5.0 + index as f64 * 80.0,
            H + 15.0,
            escape(name)
        );
    }
    svg.push_str("</svg>");
    svg
}

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:2em;color:#222;max-width:1400px}\
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ddd;padding:3px 8px;text-align:left;vertical-align:top}\
th{background:#f4f4f4}.item{border-top:2px solid #888;margin-top:2em}.stage{margin:1em 0 1em 1em}\
.stage h3 small{color:#777;font-weight:normal}.missing p{color:#a00}.gallery{display:flex;flex-wrap:wrap;gap:8px}\
figure{margin:0;max-width:260px}figure img{width:256px;height:auto;border:1px solid #ccc}\
figcaption{font-size:11px;color:#555;word-break:break-all}pre{white-space:pre-wrap;max-height:300px;overflow:auto;background:#f8f8f8;padding:4px}\
.badge{font-size:11px;background:#eef;border:1px solid #99c;padding:1px 5px;border-radius:3px;font-weight:normal}\
.badge.offline{background:#fee;border-color:#c99}nav ul{columns:4}";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_markup() {
        assert_eq!(
            escape("<script>alert('x')</script>&\""),
            "&lt;script&gt;alert(&#39;x&#39;)&lt;/script&gt;&amp;&quot;"
        );
    }

    #[test]
    fn loss_curves_become_polylines() {
        let curves =
            serde_json::json!({"total": [1.0, 0.5, 0.25], "pixel": [0.5, 0.4, 0.3], "empty": []});
        let svg = loss_svg(curves.as_object().unwrap());
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(svg.contains(">total<") && svg.contains(">pixel<"));
    }
}
