//! The material categories the agent may answer, and how loosely written names
//! ("Wooden", "cloth", "ceramics") map onto them.

use serde::{Deserialize, Serialize};

/// The 19 categories of the paper's library (section 3.4), which our
/// procedural library covers: one list, kept by the library.
pub const DEFAULT_CATEGORIES: [&str; 19] = crate::material::library::CATEGORIES;

/// Words a model commonly uses for a category, beyond the category's own name
/// and its singular or plural. Only targets that are in the configured list apply.
const SYNONYMS: &[(&str, &str)] = &[
    ("cloth", "fabric"),
    ("textile", "fabric"),
    ("upholstery", "fabric"),
    ("cotton", "fabric"),
    ("linen", "fabric"),
    ("wool", "fabric"),
    ("woolen", "fabric"),
    ("velvet", "fabric"),
    ("silk", "fabric"),
    ("felt", "fabric"),
    ("polyester", "fabric"),
    ("suede", "leather"),
    ("ceramics", "ceramic"),
    ("porcelain", "ceramic"),
    ("stoneware", "ceramic"),
    ("wooden", "wood"),
    ("timber", "wood"),
    ("oak", "wood"),
    ("walnut", "wood"),
    ("pine", "wood"),
    ("plywood", "wood"),
    ("bamboo", "wood"),
    ("metallic", "metal"),
    ("steel", "metal"),
    ("iron", "metal"),
    ("aluminium", "metal"),
    ("aluminum", "metal"),
    ("chrome", "metal"),
    ("brass", "metal"),
    ("copper", "metal"),
    ("brick", "bricks"),
    ("brickwork", "bricks"),
    ("tile", "tiles"),
    ("tiled", "tiles"),
    ("marbled", "marble"),
    ("plastics", "plastic"),
    ("acrylic", "plastic"),
    ("vinyl", "plastic"),
    ("polymer", "plastic"),
    ("granite", "stone"),
    ("rock", "stone"),
    ("slate", "stone"),
    ("cement", "concrete"),
    ("stucco", "plaster"),
    ("drywall", "plaster"),
    ("clay", "terracotta"),
    ("cardboard", "paper"),
    ("wallpaper", "paper"),
    ("pavement", "paving"),
    ("cobblestone", "paving"),
    ("cobblestones", "paving"),
    ("tarmac", "asphalt"),
    ("soil", "ground"),
    ("dirt", "ground"),
    ("sand", "ground"),
    ("gravel", "ground"),
    ("wicker", "organic"),
    ("rattan", "organic"),
    ("cork", "organic"),
    ("moss", "organic"),
];

/// An ordered list of category names (lower case, unique).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Categories(Vec<String>);

impl Default for Categories {
    fn default() -> Self {
        Self(DEFAULT_CATEGORIES.iter().map(|s| s.to_string()).collect())
    }
}

impl Categories {
    /// A list from any names: lower-cased, trimmed, duplicates and blanks dropped.
    pub fn new<S: AsRef<str>>(names: impl IntoIterator<Item = S>) -> Self {
        let mut out: Vec<String> = Vec::new();
        for name in names {
            let n = name.as_ref().trim().to_lowercase();
            if !n.is_empty() && !out.contains(&n) {
                out.push(n);
            }
        }
        Self(out)
    }

    /// The names, in order.
    pub fn names(&self) -> &[String] {
        &self.0
    }

    /// Whether `name` is one of the categories (exactly).
    pub fn contains(&self, name: &str) -> bool {
        self.0.iter().any(|c| c == name)
    }

    /// The category a loosely written word or phrase means, if any: exact names,
    /// singular/plural forms and synonyms, ignoring case and surrounding
    /// punctuation. For a phrase ("light oak wood") the last word that matches
    /// wins, since English puts the head noun last.
    pub fn resolve(&self, text: &str) -> Option<&str> {
        let cleaned = text.trim().to_lowercase().replace(['_', '-'], " ");
        if let Some(c) = self.resolve_word(cleaned.trim()) {
            return Some(c);
        }
        cleaned
            .split(|ch: char| !ch.is_alphabetic())
            .filter(|w| !w.is_empty())
            .rev()
            .find_map(|w| self.resolve_word(w))
    }

    fn resolve_word(&self, word: &str) -> Option<&str> {
        let word = word.trim_matches(|c: char| !c.is_alphanumeric() && c != ' ');
        if word.is_empty() {
            return None;
        }
        if word == "terra cotta" {
            return self.find("terracotta");
        }
        let forms = [
            word.to_string(),
            format!("{word}s"),
            word.strip_suffix("es").unwrap_or(word).to_string(),
            word.strip_suffix('s').unwrap_or(word).to_string(),
        ];
        for form in &forms {
            if let Some(c) = self.find(form) {
                return Some(c);
            }
        }
        SYNONYMS
            .iter()
            .find(|(alias, _)| forms.iter().any(|f| f == alias))
            .and_then(|(_, target)| self.find(target))
    }

    fn find(&self, name: &str) -> Option<&str> {
        self.0
            .iter()
            .find(|c| c.as_str() == name)
            .map(String::as_str)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolves_case_plurals_synonyms_and_phrases() {
        let c = Categories::default();
        let cases = [
            ("Wood", Some("wood")),
            ("woods", Some("wood")),
            ("Wooden", Some("wood")),
            ("FABRICS", Some("fabric")),
            ("cloth", Some("fabric")),
            ("Ceramics", Some("ceramic")),
            ("brick", Some("bricks")),
            ("tile", Some("tiles")),
            ("Tiles.", Some("tiles")),
            ("stainless steel", Some("metal")),
            ("light oak wood", Some("wood")),
            ("terra-cotta", Some("terracotta")),
            ("glass", None),
            ("", None),
        ];
        for (text, want) in cases {
            assert_eq!(c.resolve(text), want, "{text:?}");
        }
    }

    #[test]
    fn synonyms_only_map_onto_configured_categories() {
        let c = Categories::new(["Wood", "stone", "wood", " "]);
        assert_eq!(c.names(), ["wood", "stone"]);
        assert_eq!(c.resolve("cloth"), None);
        assert_eq!(c.resolve("granite"), Some("stone"));
        assert_eq!(Categories::default().names().len(), 19);
    }
}
