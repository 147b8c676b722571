//! Action entries and artefact records.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::{ActionKey, BlobDigest};
use crate::stage::{ArtifactType, ErrorClass, Usage};

/// A stored artefact: a file blob, or a folder's manifest blob.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Artifact {
    #[serde(rename = "type")]
    pub ty: ArtifactType,
    pub digest: BlobDigest,
    /// Size of the blob (for folders: of the manifest).
    pub size: u64,
    /// Number of files, for folders.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub files: Option<usize>,
    /// Total size of the files, for folders.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_size: Option<u64>,
}

/// A folder artefact: its files' relative paths and blobs (like DVC's `.dir`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DirManifest {
    pub files: Vec<ManifestFile>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ManifestFile {
    pub path: String,
    pub digest: BlobDigest,
    pub size: u64,
}

/// The record of a finished stage. Its existence means the stage finished.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Entry {
    pub key: ActionKey,
    /// The canonical key description, so `explain` can diff it field by field.
    pub description: serde_json::Value,
    pub outputs: BTreeMap<String, Artifact>,
    /// Logs kept with the entry (a command's stdout and stderr).
    #[serde(default)]
    pub logs: BTreeMap<String, Artifact>,
    pub duration_ms: u64,
    /// Seconds since the Unix epoch.
    pub finished_at: u64,
    #[serde(default)]
    pub usage: Usage,
    #[serde(default)]
    pub notes: serde_json::Map<String, serde_json::Value>,
    pub host: String,
    /// The stage and item that computed it first (others may share it).
    pub stage: String,
    pub item: String,
}

/// A failure as the ledger and the failure table keep it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Failure {
    pub item: String,
    pub stage: String,
    pub class: ErrorClass,
    pub error: String,
}
