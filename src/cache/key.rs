//! Digests as newtypes, and the action key: the sha256 of a canonical
//! serialisation of everything that changes a stage's outputs.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The sha256 of a blob's content, as 64 hex digits.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct BlobDigest(String);

impl BlobDigest {
    pub fn of(bytes: &[u8]) -> Self {
        Self(crate::util::sha256_hex(bytes))
    }

    pub(crate) fn from_hex(hex: String) -> Self {
        Self(hex)
    }

    /// Parses a digest read from somewhere untrusted.
    pub fn parse(text: &str) -> Option<Self> {
        (text.len() == 64
            && text
                .bytes()
                .all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase()))
        .then(|| Self(text.to_string()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

/// The key of an action (a stage applied to its inputs): not a blob digest.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ActionKey(String);

impl ActionKey {
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Parses a key read from somewhere untrusted.
    pub fn parse(text: &str) -> Option<Self> {
        BlobDigest::parse(text).map(|d| Self(d.0))
    }

    /// A short prefix for display.
    pub fn short(&self) -> &str {
        &self.0[..12]
    }
}

/// Everything that determines a stage's outputs. Never a secret, never an
/// absolute path (dataset files are named relative to the dataset root).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct KeyDescription {
    /// Version of this struct's meaning.
    pub format: u32,
    pub kind: String,
    pub version: u32,
    /// Params with defaults filled in.
    pub params: serde_json::Value,
    /// Input name -> type and digest of the artefact.
    pub inputs: BTreeMap<String, InputKey>,
    /// Item fields the stage declared it reads.
    pub item: BTreeMap<String, serde_json::Value>,
    /// Files outside the store, relative to the dataset root -> content digest.
    pub files: BTreeMap<String, BlobDigest>,
    /// Service identity (protocol, models, request params; no secret).
    pub service: Option<serde_json::Value>,
    pub seed: u64,
    /// Digest of the material library (embedded graphs and the workflow's
    /// material folders), for stages that read it. Absent for the others,
    /// whose keys are then what they were before the field existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub library: Option<BlobDigest>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct InputKey {
    #[serde(rename = "type")]
    pub ty: crate::stage::ArtifactType,
    pub digest: BlobDigest,
}

impl KeyDescription {
    pub const FORMAT: u32 = 1;

    /// The key: sha256 of the canonical JSON of this description.
    pub fn key(&self) -> ActionKey {
        let value = serde_json::to_value(self).expect("key descriptions serialise");
        ActionKey(crate::util::sha256_hex(&canonical_json(&value)))
    }
}

/// JSON with object keys sorted at every level and no whitespace: equal values
/// give equal bytes whatever order their maps were built in.
pub fn canonical_json(value: &serde_json::Value) -> Vec<u8> {
    fn sorted(value: &serde_json::Value) -> serde_json::Value {
        match value {
            serde_json::Value::Object(map) => {
                let ordered: BTreeMap<&String, serde_json::Value> =
                    map.iter().map(|(k, v)| (k, sorted(v))).collect();
                let mut out = serde_json::Map::new();
                for (k, v) in ordered {
                    out.insert(k.clone(), v);
                }
                serde_json::Value::Object(out)
            }
            serde_json::Value::Array(items) => {
                serde_json::Value::Array(items.iter().map(sorted).collect())
            }
            other => other.clone(),
        }
    }
    serde_json::to_vec(&sorted(value)).expect("JSON values serialise")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_json_ignores_key_order() {
        let a = serde_json::json!({"b": 1, "a": {"y": [1, {"q": 2, "p": 1}], "x": null}});
        let b = serde_json::json!({"a": {"x": null, "y": [1, {"p": 1, "q": 2}]}, "b": 1});
        assert_eq!(canonical_json(&a), canonical_json(&b));
        assert_eq!(
            canonical_json(&a),
            br#"{"a":{"x":null,"y":[1,{"p":1,"q":2}]},"b":1}"#
        );
    }

    #[test]
    fn every_field_changes_the_key() {
        let base = KeyDescription {
            format: 1,
            kind: "k".into(),
            version: 1,
            params: serde_json::json!({"t": 500}),
            inputs: BTreeMap::new(),
            item: BTreeMap::new(),
            files: BTreeMap::new(),
            service: None,
            seed: 0,
            library: None,
        };
        let key = base.key();
        let mut changed = base.clone();
        changed.params = serde_json::json!({"t": 400});
        assert_ne!(changed.key(), key);
        let mut changed = base.clone();
        changed.seed = 1;
        assert_ne!(changed.key(), key);
        let mut changed = base.clone();
        changed.service = Some(serde_json::json!({"protocol": "mock"}));
        assert_ne!(changed.key(), key);
        let mut changed = base.clone();
        changed.version = 2;
        assert_ne!(changed.key(), key);
        let mut changed = base.clone();
        changed.library = Some(BlobDigest::of(b"a library"));
        assert_ne!(changed.key(), key);
        assert_eq!(base.clone().key(), key);
        // Without a library the field is left out, so keys of stages that do
        // not read it are unchanged by its existence.
        let text =
            String::from_utf8(canonical_json(&serde_json::to_value(&base).unwrap())).unwrap();
        assert!(!text.contains("library"), "{text}");
    }
}
