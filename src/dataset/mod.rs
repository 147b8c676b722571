//! Dataset adapters: turn a `[dataset]` table into items with stable ids.
//!
//! Every adapter implements [`Dataset`]; [`load`] picks one by `kind` and
//! [`Filters`] (`limit`, `ids`, `categories`, `sample`) apply to all of them. A
//! bad record (a manifest line without an id, an unsafe id) is a [`Problem`]
//! reported with its file and line while the good items run; a dataset that
//! cannot be read at all is a [`DatasetError`].

mod builtin;
mod compat;
mod glb_folder;
mod manifest;
pub mod properties;
mod sweethome3d;
mod threedfuture;

use std::collections::BTreeSet;
use std::path::PathBuf;

use serde::Deserialize;

pub use crate::stage::Item;
pub use sweethome3d::MODEL_ROTATION_FIELD;

/// A dataset that cannot be read at all.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("`[dataset]`: {0}")]
    Config(String),
    #[error("dataset root `{path}` does not exist; {hint}")]
    MissingRoot { path: PathBuf, hint: String },
    #[error("cannot read `{path}`: {message}")]
    Read { path: PathBuf, message: String },
}

/// A record that was skipped, with where it is and why.
#[derive(Debug, Clone)]
pub struct Problem {
    /// The item id if one could be read, else a description such as `line 7`.
    pub item: String,
    pub message: String,
}

/// The items of a dataset, and the records that could not be used.
#[derive(Debug, Default)]
pub struct Items {
    pub items: Vec<Item>,
    pub problems: Vec<Problem>,
}

/// A source of items.
pub trait Dataset {
    /// Every item, unfiltered, in a stable order.
    fn items(&self) -> Result<Items, DatasetError>;

    /// Makes the selected items' files readable (after the filters, so only
    /// what runs is unpacked); an item that cannot be prepared becomes a problem.
    fn prepare(&self, items: Vec<Item>, _problems: &mut Vec<Problem>) -> Vec<Item> {
        items
    }
}

/// Filters every adapter accepts.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Filters {
    /// At most this many items (after the other filters); 0 = all.
    #[serde(default)]
    pub limit: usize,
    /// Only these ids.
    #[serde(default)]
    pub ids: Vec<String>,
    /// Only items whose `category` field is one of these.
    #[serde(default)]
    pub categories: Vec<String>,
    /// A deterministic sample of this many items, chosen by a hash of the id; 0 = all.
    #[serde(default)]
    pub sample: usize,
}

impl Filters {
    /// Applies the filters in order: ids, categories, sample, limit.
    pub fn apply(&self, mut items: Vec<Item>) -> Vec<Item> {
        if !self.ids.is_empty() {
            let wanted: BTreeSet<&str> = self.ids.iter().map(String::as_str).collect();
            items.retain(|item| wanted.contains(item.id.as_str()));
        }
        if !self.categories.is_empty() {
            items.retain(|item| {
                item.str_field("category")
                    .is_some_and(|c| self.categories.iter().any(|w| w.eq_ignore_ascii_case(c)))
            });
        }
        if self.sample > 0 && self.sample < items.len() {
            let mut ranked: Vec<(u64, usize)> = items
                .iter()
                .enumerate()
                .map(|(i, item)| {
                    (
                        crate::util::derive_seed(&[b"sample", item.id.as_bytes()]),
                        i,
                    )
                })
                .collect();
            ranked.sort_unstable();
            let keep: BTreeSet<usize> = ranked.iter().take(self.sample).map(|(_, i)| *i).collect();
            items = items
                .into_iter()
                .enumerate()
                .filter(|(i, _)| keep.contains(i))
                .map(|(_, item)| item)
                .collect();
        }
        if self.limit > 0 {
            items.truncate(self.limit);
        }
        items
    }
}

/// Keys of `[dataset]` shared by every adapter.
const COMMON_KEYS: &[&str] = &[
    "kind",
    "limit",
    "ids",
    "categories",
    "sample",
    "allow_outside_root",
];

/// The dataset kinds, for messages.
pub const KINDS: &[&str] = &[
    "3dfuture",
    "3dcompat",
    "objaverse",
    "sweethome3d",
    "manifest",
    "builtin",
];

/// Opens the dataset described by a `[dataset]` table (paths already resolved)
/// and returns its filtered items. `cache` is where adapters that generate or
/// extract meshes (`builtin`, `sweethome3d`, `3dcompat` from a zip) put them.
pub fn load(table: &serde_json::Value, cache: &std::path::Path) -> Result<Items, DatasetError> {
    let serde_json::Value::Object(table) = table else {
        return Err(DatasetError::Config(
            "the workflow has no `[dataset]` table; expected e.g. `[dataset] kind = \"manifest\", path = \"items.jsonl\"`".into(),
        ));
    };
    let kind = table.get("kind").and_then(|k| k.as_str()).ok_or_else(|| {
        DatasetError::Config("`kind` is missing; expected one of: manifest".into())
    })?;
    let common: serde_json::Map<_, _> = table
        .iter()
        .filter(|(k, _)| {
            COMMON_KEYS.contains(&k.as_str()) && *k != "kind" && *k != "allow_outside_root"
        })
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let filters: Filters = serde_json::from_value(serde_json::Value::Object(common))
        .map_err(|err| DatasetError::Config(err.to_string()))?;
    let allow_outside_root = table
        .get("allow_outside_root")
        .and_then(|v| v.as_bool())
        .unwrap_or(false);
    let own: serde_json::Map<_, _> = table
        .iter()
        .filter(|(k, _)| !COMMON_KEYS.contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let own = serde_json::Value::Object(own);
    let adapter: Box<dyn Dataset> = match kind {
        "manifest" => Box::new(manifest::Manifest::from_config(own, allow_outside_root)?),
        "builtin" => Box::new(builtin::Builtin::from_config(own, cache)?),
        "sweethome3d" => Box::new(sweethome3d::SweetHome3d::from_config(
            own,
            cache,
            allow_outside_root,
        )?),
        "3dfuture" => Box::new(threedfuture::ThreeDFuture::from_config(
            own,
            allow_outside_root,
        )?),
        "3dcompat" => Box::new(glb_folder::GlbFolder::from_config(
            glb_folder::Flavour::ThreeDCompat,
            own,
            cache,
            allow_outside_root,
        )?),
        "objaverse" => Box::new(glb_folder::GlbFolder::from_config(
            glb_folder::Flavour::Objaverse,
            own,
            cache,
            allow_outside_root,
        )?),
        other => {
            return Err(DatasetError::Config(format!(
                "unknown dataset kind `{other}`; expected one of: {}",
                KINDS.join(", ")
            )));
        }
    };
    let mut items = adapter.items()?;
    let mut seen = BTreeSet::new();
    let mut unique = Vec::with_capacity(items.items.len());
    for item in std::mem::take(&mut items.items) {
        if seen.insert(item.id.clone()) {
            unique.push(item);
        } else {
            items.problems.push(Problem {
                item: item.id.clone(),
                message: format!(
                    "id `{}` appears more than once; ids must be unique",
                    item.id
                ),
            });
        }
    }
    let selected = filters.apply(unique);
    items.items = adapter.prepare(selected, &mut items.problems);
    Ok(items)
}

/// Fills `{field}` placeholders of a prompt template from item fields; unknown
/// fields become empty, and the doubled spaces and dangling commas that leaves
/// are tidied away.
pub fn render_template(
    template: &str,
    fields: &serde_json::Map<String, serde_json::Value>,
) -> String {
    let mut out = String::new();
    let mut rest = template;
    while let Some(start) = rest.find('{') {
        out.push_str(&rest[..start]);
        match rest[start..].find('}') {
            Some(end) => {
                let name = &rest[start + 1..start + end];
                match fields.get(name) {
                    Some(serde_json::Value::String(s)) => out.push_str(s),
                    Some(serde_json::Value::Null) | None => {}
                    Some(other) => out.push_str(&other.to_string()),
                }
                rest = &rest[start + end + 1..];
            }
            None => {
                out.push_str(&rest[start..]);
                rest = "";
            }
        }
    }
    out.push_str(rest);
    let words: Vec<&str> = out.split_whitespace().collect();
    let mut tidy = words.join(" ");
    while tidy.contains(" ,") || tidy.contains(",,") {
        tidy = tidy.replace(" ,", ",").replace(",,", ",");
    }
    tidy.trim_matches(|c: char| c == ',' || c.is_whitespace())
        .to_string()
}

/// A file-name-safe id from free text: lower case, runs of other characters
/// turned into single `-`.
pub fn slug(text: &str) -> String {
    let mut out = String::new();
    for c in text.chars() {
        if c.is_ascii_alphanumeric() || c == '_' {
            out.push(c.to_ascii_lowercase());
        } else if !out.ends_with('-') {
            out.push('-');
        }
    }
    out.trim_matches('-').to_string()
}

/// Checks that an id is safe as a file name on every platform we write to.
pub fn check_id(id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err("the id is empty".into());
    }
    if id.len() > 200 {
        return Err(format!("the id is {} bytes long; at most 200", id.len()));
    }
    if id == "." || id == ".." {
        return Err(format!("`{id}` is not a usable id"));
    }
    if let Some(bad) = id.chars().find(|c| {
        matches!(c, '/' | '\\' | ':' | '*' | '?' | '"' | '<' | '>' | '|') || c.is_control()
    }) {
        return Err(format!(
            "id `{}` contains `{}`; ids must be safe file names",
            id.escape_default(),
            bad.escape_default()
        ));
    }
    if id.starts_with('-') || id.starts_with('.') {
        return Err(format!("id `{id}` may not start with `-` or `.`"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn item(id: &str, category: &str) -> Item {
        let mut fields = serde_json::Map::new();
        fields.insert("id".into(), id.into());
        fields.insert("category".into(), category.into());
        Item {
            id: id.into(),
            fields,
            root: PathBuf::new(),
            allow_outside_root: false,
        }
    }

    #[test]
    fn templates_and_slugs() {
        let mut fields = serde_json::Map::new();
        fields.insert("style".into(), "Modern".into());
        fields.insert("category".into(), "Armchair".into());
        fields.insert("material".into(), "".into());
        assert_eq!(
            render_template("a {style} {category}, {material}", &fields),
            "a Modern Armchair"
        );
        assert_eq!(
            render_template("a {nope} {category}", &fields),
            "a Armchair"
        );
        assert_eq!(slug("Blend Swap CC-0#armchair"), "blend-swap-cc-0-armchair");
    }

    #[test]
    fn ids_must_be_safe_file_names() {
        assert!(check_id("chair-07").is_ok());
        assert!(check_id("Blend Swap CC-0 armchair").is_ok());
        for bad in ["", "..", "a/b", "a\\b", "-rf", ".hidden", "a\nb"] {
            assert!(check_id(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn sample_is_deterministic_and_independent_of_order() {
        let items: Vec<Item> = (0..50).map(|i| item(&format!("i{i}"), "x")).collect();
        let filters = Filters {
            sample: 10,
            ..Default::default()
        };
        let a: Vec<String> = filters
            .apply(items.clone())
            .into_iter()
            .map(|i| i.id)
            .collect();
        let mut reversed = items;
        reversed.reverse();
        let mut b: Vec<String> = filters.apply(reversed).into_iter().map(|i| i.id).collect();
        b.reverse();
        assert_eq!(a.len(), 10);
        let (mut sa, mut sb) = (a.clone(), b.clone());
        sa.sort();
        sb.sort();
        assert_eq!(sa, sb);
    }

    #[test]
    fn filters_by_ids_categories_and_limit() {
        let items = vec![item("a", "Chair"), item("b", "Table"), item("c", "chair")];
        let f = Filters {
            categories: vec!["chair".into()],
            ..Default::default()
        };
        assert_eq!(f.apply(items.clone()).len(), 2);
        let f = Filters {
            ids: vec!["b".into()],
            ..Default::default()
        };
        assert_eq!(f.apply(items.clone())[0].id, "b");
        let f = Filters {
            limit: 1,
            ..Default::default()
        };
        assert_eq!(f.apply(items).len(), 1);
    }
}
