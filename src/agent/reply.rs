//! A tolerant reader of the agent's replies. Models wrap JSON in code fences,
//! chat before and after it, change case, write plurals and synonyms, answer
//! with lists of objects and confidences, or get cut off; this recovers the
//! ordered categories whenever a human reader could, and says clearly when it
//! cannot, so the caller can ask again with [`corrective_message`].
//!
//! Readings are tried from the most to the least structured: a complete JSON
//! value anywhere in the text, the quoted strings of a truncated JSON list, a
//! labelled line (`Materials: wood, metal`), and finally the categories
//! mentioned in the text, in order.

use super::Categories;
use serde::Serialize;
use serde_json::Value;

/// Keys under which replies put the category list, most specific first.
const LIST_KEYS: &[&str] = &[
    "categories",
    "material_categories",
    "material_types",
    "materials",
    "category",
    "material",
    "types",
    "labels",
    "predictions",
    "answer",
];

/// Keys naming one category inside an object of a list.
const NAME_KEYS: &[&str] = &["category", "material", "name", "type", "label"];

/// Keys holding a confidence inside an object of a list.
const SCORE_KEYS: &[&str] = &["confidence", "probability", "score", "likelihood", "p"];

/// Keys naming the marked part.
const PART_KEYS: &[&str] = &["part", "object_part", "part_name", "object", "marked_part"];

/// A reply that mentions more distinct categories than this in free text is
/// most likely restating the list, not answering.
const MAX_FREE_TEXT_CATEGORIES: usize = 6;

/// How a reply was read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ParseMethod {
    /// A complete JSON value.
    Json,
    /// The complete strings of a JSON list that was cut off.
    TruncatedJson,
    /// A labelled line such as `Materials: wood, metal`.
    Labelled,
    /// Categories mentioned in free text, in order of first mention.
    Mentions,
}

/// What a reply says.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ParsedReply {
    /// The marked part as the agent named it, when it did.
    pub part: Option<String>,
    /// The categories, most likely first, each from the list, without repeats.
    pub categories: Vec<String>,
    /// Answers that are not in the category list (kept for the record).
    pub dropped: Vec<String>,
    /// How the reply was read.
    pub method: ParseMethod,
}

/// A reply that gives no usable answer.
#[derive(Debug, Clone, thiserror::Error, PartialEq, Eq)]
pub enum ReplyError {
    /// Nothing but white space.
    #[error("the agent's reply is empty")]
    Empty,
    /// Text without any category from the list.
    #[error("the agent's reply names no category from the list: `{excerpt}`")]
    NoCategories {
        /// The start of the reply.
        excerpt: String,
    },
}

/// The short message sent after an unusable reply, before falling back.
pub fn corrective_message(categories: &Categories) -> String {
    format!(
        "Your previous answer could not be read. Answer again with exactly one JSON object and \
         nothing else, of the form {{\"part\": \"...\", \"categories\": [\"...\"]}}, using only \
         these category names, most likely first: {}.",
        categories.names().join(", ")
    )
}

/// Reads the ordered categories out of a reply.
pub fn parse_reply(text: &str, categories: &Categories) -> Result<ParsedReply, ReplyError> {
    let text = text.trim();
    if text.is_empty() {
        return Err(ReplyError::Empty);
    }
    let readings = [
        from_json(text, categories),
        from_truncated_json(text, categories),
        from_labelled_line(text, categories),
        from_mentions(text, categories),
    ];
    readings
        .into_iter()
        .flatten()
        .find(|r| !r.categories.is_empty())
        .ok_or_else(|| ReplyError::NoCategories {
            excerpt: text.chars().take(120).collect(),
        })
}

/// Resolves raw answers in order into categories, without repeats.
fn resolve_all(
    raw: Vec<String>,
    categories: &Categories,
    part: Option<String>,
    method: ParseMethod,
) -> ParsedReply {
    let mut out = ParsedReply {
        part,
        categories: Vec::new(),
        dropped: Vec::new(),
        method,
    };
    for item in raw {
        match categories.resolve(&item) {
            Some(c) if !out.categories.iter().any(|k| k == c) => out.categories.push(c.to_string()),
            Some(_) => {}
            None if !item.trim().is_empty() => out.dropped.push(item.trim().to_string()),
            None => {}
        }
    }
    out
}

/// The first JSON value in the text (fenced or not) that holds categories.
fn from_json(text: &str, categories: &Categories) -> Option<ParsedReply> {
    for (i, _) in text.match_indices(['{', '[']) {
        let mut stream = serde_json::Deserializer::from_str(&text[i..]).into_iter::<Value>();
        if let Some(Ok(value)) = stream.next()
            && let Some((raw, part)) = answers_in(&value)
        {
            let parsed = resolve_all(raw, categories, part, ParseMethod::Json);
            if !parsed.categories.is_empty() {
                return Some(parsed);
            }
        }
    }
    None
}

/// Looks a key up ignoring case, spaces and dashes.
fn get<'a>(map: &'a serde_json::Map<String, Value>, keys: &[&str]) -> Option<&'a Value> {
    keys.iter().find_map(|k| {
        map.iter()
            .find(|(name, _)| name.to_lowercase().replace([' ', '-'], "_") == *k)
            .map(|(_, v)| v)
    })
}

/// The raw answers and part name in a JSON value.
fn answers_in(value: &Value) -> Option<(Vec<String>, Option<String>)> {
    match value {
        Value::Object(map) => {
            let part = get(map, PART_KEYS)
                .and_then(Value::as_str)
                .map(str::to_string);
            if let Some(list) = get(map, LIST_KEYS) {
                return Some((items(list), part));
            }
            // `{"parts": [{...}]}` or `{"result": {...}}`: look one level down.
            map.values().find_map(|v| match v {
                Value::Array(a) => a.iter().find_map(answers_in),
                Value::Object(_) => answers_in(v),
                _ => None,
            })
        }
        Value::Array(_) => Some((items(value), None)),
        _ => None,
    }
}

/// The answers of a list-like JSON value, most likely first.
fn items(value: &Value) -> Vec<String> {
    match value {
        Value::String(s) => split_list(s),
        Value::Array(a) => {
            let mut scored: Vec<(Option<f64>, String)> = Vec::new();
            for v in a {
                match v {
                    Value::String(s) => scored.push((None, s.clone())),
                    Value::Object(m) => {
                        if let Some(name) = get(m, NAME_KEYS).and_then(Value::as_str) {
                            let score = get(m, SCORE_KEYS).and_then(score_of);
                            scored.push((score, name.to_string()));
                        }
                    }
                    _ => {}
                }
            }
            // Models often list by confidence but not always: trust the numbers when all have one.
            if scored.iter().all(|(s, _)| s.is_some()) {
                scored.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap_or(std::cmp::Ordering::Equal));
            }
            scored.into_iter().map(|(_, n)| n).collect()
        }
        // `{"fabric": 0.7, "leather": 0.2}`
        Value::Object(m) => {
            let mut scored: Vec<(f64, &String)> = m
                .iter()
                .filter_map(|(k, v)| score_of(v).map(|s| (s, k)))
                .collect();
            scored.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap_or(std::cmp::Ordering::Equal));
            scored.into_iter().map(|(_, k)| k.clone()).collect()
        }
        _ => Vec::new(),
    }
}

/// A confidence written as a number, `"0.8"` or `"80%"`.
fn score_of(v: &Value) -> Option<f64> {
    match v {
        Value::Number(n) => n.as_f64(),
        Value::String(s) => s.trim().trim_end_matches('%').trim().parse().ok(),
        _ => None,
    }
}

/// Splits `"wood, metal and plastic"` into its items.
fn split_list(s: &str) -> Vec<String> {
    s.replace(" and ", ",")
        .replace(" or ", ",")
        .split([',', ';', '/', '|', '\n', '>'])
        .map(|p| {
            p.trim()
                .trim_matches(|c: char| !c.is_alphanumeric())
                .to_string()
        })
        .filter(|p| !p.is_empty())
        .collect()
}

/// The complete quoted strings after a list key, in a JSON text cut off early.
fn from_truncated_json(text: &str, categories: &Categories) -> Option<ParsedReply> {
    let lower = text.to_lowercase();
    let start = LIST_KEYS
        .iter()
        .find_map(|k| lower.find(&format!("\"{k}\"")))?;
    let rest = &text[start..];
    let open = rest.find('[')?;
    let body = &rest[open + 1..];
    let body = &body[..body.find(']').unwrap_or(body.len())];
    // Complete strings are the odd-numbered pieces between quotes that have a closing quote.
    let pieces: Vec<&str> = body.split('"').collect();
    let raw: Vec<String> = pieces
        .iter()
        .enumerate()
        .filter(|(i, _)| i % 2 == 1 && i + 1 < pieces.len())
        .map(|(_, s)| s.to_string())
        .collect();
    Some(resolve_all(
        raw,
        categories,
        None,
        ParseMethod::TruncatedJson,
    ))
}

/// A line such as `**Materials:** wood, metal`.
fn from_labelled_line(text: &str, categories: &Categories) -> Option<ParsedReply> {
    const LABELS: &[&str] = &[
        "categories",
        "category",
        "materials",
        "material",
        "material categories",
        "answer",
    ];
    text.lines().find_map(|line| {
        let (label, rest) = line.split_once(':')?;
        let label = label
            .trim_matches(|c: char| !c.is_alphanumeric())
            .to_lowercase();
        LABELS.contains(&label.as_str()).then(|| {
            let rest = rest.trim_start_matches(|c: char| !c.is_alphanumeric());
            resolve_all(split_list(rest), categories, None, ParseMethod::Labelled)
        })
    })
}

/// Categories mentioned in free text, in order; none when the text lists too
/// many to be an answer. A word right after a negation ("not metal") is skipped.
fn from_mentions(text: &str, categories: &Categories) -> Option<ParsedReply> {
    let words: Vec<String> = text
        .split(|c: char| !c.is_alphanumeric() && c != '\'')
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
        .collect();
    let mut raw = Vec::new();
    for (i, w) in words.iter().enumerate() {
        let negated =
            i > 0 && ["not", "no", "isn't", "non", "never", "nor"].contains(&words[i - 1].as_str());
        if !negated && categories.resolve(w).is_some() {
            raw.push(w.clone());
        }
    }
    let parsed = resolve_all(raw, categories, None, ParseMethod::Mentions);
    (parsed.categories.len() <= MAX_FREE_TEXT_CATEGORIES).then_some(parsed)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Vec<String>, ReplyError> {
        parse_reply(text, &Categories::default()).map(|r| r.categories)
    }

    #[test]
    fn realistic_replies() {
        let cases: &[(&str, &[&str])] = &[
            // 1. The requested format.
            (
                r#"{"part": "seat cushion", "categories": ["fabric", "leather"]}"#,
                &["fabric", "leather"],
            ),
            // 2. Fenced.
            (
                "```json\n{\"part\": \"legs\", \"categories\": [\"wood\", \"metal\"]}\n```",
                &["wood", "metal"],
            ),
            // 3. Chatty around a fence.
            (
                "Sure! Here is my answer:\n```\n{\"part\": \"frame\", \"categories\": [\"metal\"]}\n```\nLet me know if you need more.",
                &["metal"],
            ),
            // 4. Upper case and plurals.
            (
                r#"{"categories": ["Woods", "METALS", "Tile"]}"#,
                &["wood", "metal", "tiles"],
            ),
            // 5. Synonyms.
            (
                r#"{"categories": ["cloth", "ceramics", "wooden", "stainless steel"]}"#,
                &["fabric", "ceramic", "wood", "metal"],
            ),
            // 6. Categories outside the list are dropped.
            (r#"{"categories": ["glass", "wood", "mirror"]}"#, &["wood"]),
            // 7. Extra fields.
            (
                r#"{"part": "tabletop", "reasoning": "flat and grainy", "confidence": 0.9, "categories": ["wood", "marble"], "notes": null}"#,
                &["wood", "marble"],
            ),
            // 8. A list of objects with confidences, out of order.
            (
                r#"[{"category": "leather", "confidence": 0.3}, {"category": "fabric", "confidence": 0.6}]"#,
                &["fabric", "leather"],
            ),
            // 9. Objects under the list key, confidences as percentages.
            (
                r#"{"materials": [{"name": "Plastic", "probability": "20%"}, {"name": "metal", "probability": "75%"}]}"#,
                &["metal", "plastic"],
            ),
            // 10. A map of confidences.
            (
                r#"{"categories": {"stone": 0.2, "concrete": 0.7}}"#,
                &["concrete", "stone"],
            ),
            // 11. A single string.
            (r#"{"part": "pillow", "category": "fabric"}"#, &["fabric"]),
            // 12. A comma-separated string.
            (
                r#"{"categories": "wood, metal and plastic"}"#,
                &["wood", "metal", "plastic"],
            ),
            // 13. A bare JSON list.
            (r#"["marble", "stone"]"#, &["marble", "stone"]),
            // 14. Nested under parts.
            (
                r#"{"parts": [{"name": "seat", "categories": ["leather"]}]}"#,
                &["leather"],
            ),
            // 15. Truncated mid-list.
            (
                r#"{"part": "legs", "categories": ["wood", "metal", "plas"#,
                &["wood", "metal"],
            ),
            // 16. Truncated inside a fence.
            ("```json\n{\"categories\": [\"fabric\",", &["fabric"]),
            // 17. Labelled line in markdown.
            (
                "**Part:** backrest\n**Materials:** leather, fabric",
                &["leather", "fabric"],
            ),
            // 18. Plain prose, with a negation.
            (
                "The marked part is the pillow. It is not metal; it looks like soft fabric, maybe leather.",
                &["fabric", "leather"],
            ),
            // 19. Repeated categories keep their first place.
            (
                r#"{"categories": ["wood", "Wood", "parquet", "wood"]}"#,
                &["wood", "parquet"],
            ),
            // 20. JSON with a wrong key but a list of known words one level down.
            (
                r#"{"result": {"material_types": ["Terra cotta", "bricks"]}}"#,
                &["terracotta", "bricks"],
            ),
            // 21. A first JSON object without categories, then the answer.
            (
                "Example: {\"part\": \"x\"}\nAnswer: {\"categories\": [\"paper\"]}",
                &["paper"],
            ),
            // 22. Snake-case spelling variants.
            (r#"{"Material Categories": ["concrete_tiles"]}"#, &["tiles"]),
        ];
        for (i, (text, want)) in cases.iter().enumerate() {
            let want: Vec<String> = want.iter().map(|s| s.to_string()).collect();
            assert_eq!(parse(text), Ok(want), "case {}: {text}", i + 1);
        }
    }

    #[test]
    fn unusable_replies_are_reported() {
        assert_eq!(parse("   \n"), Err(ReplyError::Empty));
        assert!(matches!(
            parse("I cannot help with that."),
            Err(ReplyError::NoCategories { .. })
        ));
        assert!(matches!(
            parse(r#"{"categories": ["glass", "mirror"]}"#),
            Err(ReplyError::NoCategories { .. })
        ));
        // Restating the whole list is not an answer.
        let restated = "I may choose from asphalt, bricks, ceramic, concrete, fabric, ground, leather, marble.";
        assert!(matches!(
            parse(restated),
            Err(ReplyError::NoCategories { .. })
        ));
        assert!(matches!(
            parse("{\"categories\": ["),
            Err(ReplyError::NoCategories { .. })
        ));
    }

    #[test]
    fn part_method_and_dropped_are_recorded() {
        let r = parse_reply(
            r#"{"part": "seat", "categories": ["glass", "Fabric"]}"#,
            &Categories::default(),
        )
        .unwrap();
        assert_eq!(r.part.as_deref(), Some("seat"));
        assert_eq!(r.dropped, ["glass"]);
        assert_eq!(r.method, ParseMethod::Json);
        let t = parse_reply("{\"categories\": [\"wood\", \"me", &Categories::default()).unwrap();
        assert_eq!(t.method, ParseMethod::TruncatedJson);
        assert!(corrective_message(&Categories::default()).contains("asphalt, bricks"));
    }
}
