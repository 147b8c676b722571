//! `provenance.json`: where an exported model came from — the tool, the item
//! and its prompt, the seed, digests of the inputs, the fit's summary (with
//! whatever provenance the optimiser recorded: service models, cache keys),
//! and what the export wrote and how long it took.
//!
//! Nothing secret goes in: item fields are only those the stage declares, and
//! any key that looks like a credential is dropped from copied documents.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use super::fitted::FittedModel;
use super::{ExportError, ExportReport};

/// The file name inside the export folder.
pub const PROVENANCE_JSON: &str = "provenance.json";

/// A digest of one input.
#[derive(Debug, Clone, Serialize)]
pub struct InputDigest {
    /// What was hashed, relative to the input (empty for a file input).
    pub file: String,
    pub sha256: String,
}

impl InputDigest {
    /// The sha256 of a file; `file` is how provenance names it.
    pub fn of(path: &Path, file: &str) -> Result<Self, ExportError> {
        let bytes = std::fs::read(path).map_err(|source| ExportError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(Self {
            file: file.to_string(),
            sha256: crate::util::sha256_hex(&bytes),
        })
    }
}

/// The tool that wrote the export.
#[derive(Debug, Clone, Serialize)]
pub struct Tool {
    pub name: &'static str,
    pub version: &'static str,
}

impl Default for Tool {
    fn default() -> Self {
        Self {
            name: env!("CARGO_PKG_NAME"),
            version: env!("CARGO_PKG_VERSION"),
        }
    }
}

/// The whole document.
#[derive(Debug, Clone, Serialize)]
pub struct Provenance {
    pub tool: Tool,
    /// The item id, for per-item runs.
    pub item: Option<String>,
    /// The stage's name in the workflow.
    pub stage: String,
    /// The item's text prompt, when it has one.
    pub prompt: Option<String>,
    /// The item fields the stage reads (they are part of its cache key).
    pub fields: serde_json::Map<String, serde_json::Value>,
    /// The workflow seed.
    pub seed: u64,
    /// Digests of the inputs, by input name.
    pub inputs: BTreeMap<String, Vec<InputDigest>>,
    /// The fit: parts, lights, final losses, and the optimiser's own provenance.
    pub fit: serde_json::Value,
    /// What was exported: resolution, formats, files. (No wall-clock
    /// timings: they differ on every run, and the published files must be
    /// byte-identical given the seed; the stage records them as notes of its
    /// cache entry instead.)
    pub export: serde_json::Value,
}

impl Provenance {
    /// Assembles the document from the fitted model and the export's report.
    pub fn new(
        fitted: &FittedModel,
        report: &ExportReport,
        item: Option<&crate::stage::Item>,
        stage: &str,
        seed: u64,
        fields: &[&str],
        inputs: BTreeMap<String, Vec<InputDigest>>,
    ) -> Self {
        let doc = &fitted.document;
        let final_losses = doc.get("loss_curve").and_then(|curve| {
            let curve = curve.as_object()?;
            let last: serde_json::Map<String, serde_json::Value> = curve
                .iter()
                .filter_map(|(k, v)| Some((k.clone(), v.as_array()?.last()?.clone())))
                .collect();
            Some(serde_json::Value::Object(last))
        });
        let mut fit = serde_json::json!({
            "parts": report.parts.iter().map(|p| serde_json::json!({
                "name": p.name,
                "material": p.material,
                "category": p.category,
                "uv_scale": p.uv_scale,
                "fit_psnr": p.fit_psnr,
                "view": p.view,
                "graph": p.graph_file,
            })).collect::<Vec<_>>(),
            "lights": fitted.lights.iter().map(|l| serde_json::json!({"name": l.name, "rgb": l.rgb})).collect::<Vec<_>>(),
            "final_losses": final_losses,
        });
        // Whatever else the optimiser recorded about itself.
        for key in [
            "provenance",
            "services",
            "cache_keys",
            "timings",
            "params",
            "seed",
        ] {
            if let Some(v) = doc.get(key) {
                fit[key] = scrub(v.clone());
            }
        }
        let item_fields = item.map_or_else(serde_json::Map::new, |item| {
            fields
                .iter()
                .filter_map(|f| Some((f.to_string(), item.fields.get(*f)?.clone())))
                .collect()
        });
        Self {
            tool: Tool::default(),
            item: item.map(|i| i.id.clone()),
            stage: stage.to_string(),
            prompt: item.and_then(|i| i.str_field("prompt")).map(str::to_string),
            fields: item_fields,
            seed,
            inputs,
            fit,
            export: serde_json::json!({
                "size": report.size,
                "formats": report.formats,
                "files": report.files,
            }),
        }
    }

    /// Writes `provenance.json` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), ExportError> {
        let path = dir.join(PROVENANCE_JSON);
        let text =
            serde_json::to_string_pretty(self).map_err(|e| ExportError::Internal(e.to_string()))?;
        std::fs::write(&path, text).map_err(|source| ExportError::Write { path, source })
    }
}

/// Whether a key names a credential (`api_key`, `secret`, `password`,
/// `authorization`, `*_token`): such keys never reach provenance.
fn is_secret_key(key: &str) -> bool {
    let k = key.to_ascii_lowercase();
    k.contains("api_key")
        || k.contains("apikey")
        || k.contains("secret")
        || k.contains("password")
        || k == "authorization"
        || k.ends_with("_token")
        || k == "token"
}

/// `value` without credential-like keys, at any depth.
pub fn scrub(value: serde_json::Value) -> serde_json::Value {
    match value {
        serde_json::Value::Object(map) => serde_json::Value::Object(
            map.into_iter()
                .filter(|(k, _)| !is_secret_key(k))
                .map(|(k, v)| (k, scrub(v)))
                .collect(),
        ),
        serde_json::Value::Array(items) => {
            serde_json::Value::Array(items.into_iter().map(scrub).collect())
        }
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn credentials_are_dropped_at_any_depth() {
        let v = serde_json::json!({
            "services": {"agent": {"model": "gpt-4o", "api_key": "sk-1", "headers": {"Authorization": "Bearer x"}}},
            "usage": {"prompt_tokens": 10, "access_token": "t"},
            "list": [{"secret_value": 1, "keep": 2}],
        });
        let s = scrub(v);
        assert_eq!(
            s,
            serde_json::json!({
                "services": {"agent": {"model": "gpt-4o", "headers": {}}},
                "usage": {"prompt_tokens": 10},
                "list": [{"keep": 2}],
            })
        );
    }
}
