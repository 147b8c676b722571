//! Workflow source text as a tree of values that remember where they came from.
//!
//! Serde alone would lose the locations of values once two files are merged
//! (`extends`) or a value is overridden on the command line (`--set`). So each
//! file is parsed into a [`Node`] tree whose every value carries its [`Origin`];
//! merging keeps the origin of whichever file won, and errors found much later,
//! during validation, can still point at a line and column with a caret.

use std::fmt::Write as _;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use toml::de::{DeTable, DeValue};

/// One workflow file, kept whole so errors can quote its lines.
#[derive(Debug)]
pub struct SourceFile {
    pub path: PathBuf,
    pub text: String,
}

impl SourceFile {
    /// The 1-based line and column of a byte offset.
    pub fn line_col(&self, offset: usize) -> (usize, usize) {
        let offset = offset.min(self.text.len());
        let before = &self.text[..offset];
        let line = before.matches('\n').count() + 1;
        let line_start = before.rfind('\n').map_or(0, |i| i + 1);
        let col = before[line_start..].chars().count() + 1;
        (line, col)
    }

    fn line_text(&self, line: usize) -> &str {
        self.text.lines().nth(line - 1).unwrap_or("")
    }
}

/// Where a value was written.
#[derive(Debug, Clone)]
pub enum Origin {
    /// A span of a workflow file.
    File {
        file: Arc<SourceFile>,
        span: Range<usize>,
    },
    /// A `--set` or `--service` argument on the command line.
    Arg(String),
    /// Filled in by the program (a default).
    Builtin,
}

impl Origin {
    /// The directory relative paths written here are resolved against, made
    /// absolute so paths stay valid for programs run in other folders.
    pub fn base_dir(&self) -> PathBuf {
        let dir = match self {
            Origin::File { file, .. } => file
                .path
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_else(|| PathBuf::from(".")),
            Origin::Arg(_) | Origin::Builtin => PathBuf::from("."),
        };
        crate::util::absolute(&dir)
    }

    /// `file:line:col`, or a description of a non-file origin.
    pub fn short(&self) -> String {
        match self {
            Origin::File { file, span } => {
                let (line, col) = file.line_col(span.start);
                format!("{}:{line}:{col}", file.path.display())
            }
            Origin::Arg(arg) => format!("command line `{arg}`"),
            Origin::Builtin => "built-in default".to_string(),
        }
    }

    /// A rustc-style snippet: the location, the line, and a caret under the span.
    pub fn snippet(&self) -> String {
        let mut out = String::new();
        match self {
            Origin::File { file, span } => {
                let (line, col) = file.line_col(span.start);
                let text = file.line_text(line);
                let width = line.to_string().len();
                let span_chars = file.text
                    [span.start.min(file.text.len())..span.end.min(file.text.len())]
                    .lines()
                    .next()
                    .map_or(1, |s| s.chars().count().max(1));
                let room = text.chars().count().saturating_sub(col - 1).max(1);
                let _ = writeln!(out, "{:width$}--> {}:{line}:{col}", "", file.path.display());
                let _ = writeln!(out, "{:width$} |", "");
                let _ = writeln!(out, "{line} | {text}");
                let _ = write!(
                    out,
                    "{:width$} | {}{}",
                    "",
                    " ".repeat(col - 1),
                    "^".repeat(span_chars.min(room))
                );
            }
            other => {
                let _ = write!(out, "  --> {}", other.short());
            }
        }
        out
    }
}

/// A value with its origin. Tables keep their keys in source order.
#[derive(Debug, Clone)]
pub struct Node {
    pub value: Value,
    pub origin: Origin,
}

/// The value of a [`Node`].
#[derive(Debug, Clone)]
pub enum Value {
    Str(String),
    Int(i64),
    Float(f64),
    Bool(bool),
    Datetime(String),
    Array(Vec<Node>),
    Table(Vec<(String, Node)>),
}

impl Node {
    pub fn new(value: Value, origin: Origin) -> Self {
        Self { value, origin }
    }

    /// The entry `key` of a table node.
    pub fn get(&self, key: &str) -> Option<&Node> {
        match &self.value {
            Value::Table(entries) => entries.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }

    /// The entry `key` of a table node, mutably.
    pub fn get_mut(&mut self, key: &str) -> Option<&mut Node> {
        match &mut self.value {
            Value::Table(entries) => entries.iter_mut().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }

    /// Removes and returns the entry `key` of a table node.
    pub fn remove(&mut self, key: &str) -> Option<Node> {
        match &mut self.value {
            Value::Table(entries) => {
                let index = entries.iter().position(|(k, _)| k == key)?;
                Some(entries.remove(index).1)
            }
            _ => None,
        }
    }

    /// The table entries, or an empty slice for other values.
    pub fn entries(&self) -> &[(String, Node)] {
        match &self.value {
            Value::Table(entries) => entries,
            _ => &[],
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match &self.value {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// A short name of the value's type, for error messages.
    pub fn type_name(&self) -> &'static str {
        match self.value {
            Value::Str(_) => "a string",
            Value::Int(_) => "an integer",
            Value::Float(_) => "a float",
            Value::Bool(_) => "a boolean",
            Value::Datetime(_) => "a datetime",
            Value::Array(_) => "an array",
            Value::Table(_) => "a table",
        }
    }

    /// Merges `over` into `self`: tables merge key by key (recursively), every
    /// other value is replaced. This is how a child workflow overrides its parent.
    pub fn merge(&mut self, over: Node) {
        match (&mut self.value, over.value) {
            (Value::Table(base), Value::Table(top)) => {
                for (key, value) in top {
                    match base.iter_mut().find(|(k, _)| *k == key) {
                        Some((_, existing)) => existing.merge(value),
                        None => base.push((key, value)),
                    }
                }
            }
            (slot, value) => {
                *slot = value;
                self.origin = over.origin;
            }
        }
    }

    /// Sets the value at a dotted path, creating tables on the way.
    pub fn set_path(&mut self, path: &[&str], value: Node) -> Result<(), String> {
        let Some((first, rest)) = path.split_first() else {
            *self = value;
            return Ok(());
        };
        let origin = value.origin.clone();
        let Value::Table(entries) = &mut self.value else {
            return Err(format!(
                "`{first}` cannot be set inside {}",
                self.type_name()
            ));
        };
        if !entries.iter().any(|(k, _)| k == first) {
            entries.push((
                (*first).to_string(),
                Node::new(Value::Table(Vec::new()), origin),
            ));
        }
        let child = entries
            .iter_mut()
            .find(|(k, _)| k == first)
            .map(|(_, v)| v)
            .ok_or_else(|| format!("`{first}` vanished"))?;
        if rest.is_empty() {
            child.merge(value);
            Ok(())
        } else {
            child.set_path(rest, value)
        }
    }

    /// The node at a serde path (as reported by `serde_path_to_error`), or the
    /// deepest node on the way there.
    pub fn find(&self, path: &serde_path_to_error::Path) -> &Node {
        let mut node = self;
        for segment in path.iter() {
            let next = match (segment, &node.value) {
                (serde_path_to_error::Segment::Map { key }, Value::Table(_)) => node.get(key),
                (serde_path_to_error::Segment::Seq { index }, Value::Array(items)) => {
                    items.get(*index)
                }
                _ => None,
            };
            match next {
                Some(next) => node = next,
                None => break,
            }
        }
        node
    }

    /// The plain JSON value (locations dropped), for typed deserialisation and
    /// canonical hashing.
    pub fn to_json(&self) -> serde_json::Value {
        match &self.value {
            Value::Str(s) | Value::Datetime(s) => serde_json::Value::String(s.clone()),
            Value::Int(i) => serde_json::Value::from(*i),
            Value::Float(f) => serde_json::Number::from_f64(*f)
                .map_or(serde_json::Value::Null, serde_json::Value::Number),
            Value::Bool(b) => serde_json::Value::Bool(*b),
            Value::Array(items) => items.iter().map(Node::to_json).collect(),
            Value::Table(entries) => serde_json::Value::Object(
                entries
                    .iter()
                    .map(|(k, v)| (k.clone(), v.to_json()))
                    .collect(),
            ),
        }
    }
}

/// A TOML syntax error, or a value TOML allows but workflows do not.
#[derive(Debug, thiserror::Error)]
#[error("{message}\n{}", origin.snippet())]
pub struct SourceError {
    pub message: String,
    pub origin: Origin,
}

/// Parses a workflow file into a located tree. `${VAR}` and `${VAR:-default}`
/// in strings are expanded from `env` on the way.
pub fn parse_file(
    path: &Path,
    text: String,
    env: &dyn Fn(&str) -> Option<String>,
) -> Result<Node, SourceError> {
    let file = Arc::new(SourceFile {
        path: path.to_path_buf(),
        text,
    });
    let table = DeTable::parse(&file.text).map_err(|err| {
        let span = err.span().unwrap_or(0..0);
        SourceError {
            message: format!("invalid TOML: {}", err.message().trim_end()),
            origin: Origin::File {
                file: file.clone(),
                span,
            },
        }
    })?;
    let span = table.span();
    convert_table(&file, table.into_inner(), span, env)
}

/// Parses a value as written after `=` on the command line (`--set k=v`): a TOML
/// value if it parses as one, otherwise the text itself as a string, so
/// `--set dataset.root=/data` works without quotes.
pub fn parse_arg_value(arg: &str, text: &str) -> Node {
    let origin = Origin::Arg(arg.to_string());
    match DeValue::parse(text) {
        Ok(value) => {
            let file = Arc::new(SourceFile {
                path: PathBuf::from("<command line>"),
                text: text.to_string(),
            });
            match convert_value(&file, value.into_inner(), 0..text.len(), &|_| None) {
                Ok(mut node) => {
                    relocate(&mut node, &origin);
                    node
                }
                Err(_) => Node::new(Value::Str(text.to_string()), origin),
            }
        }
        Err(_) => Node::new(Value::Str(text.to_string()), origin),
    }
}

fn relocate(node: &mut Node, origin: &Origin) {
    node.origin = origin.clone();
    match &mut node.value {
        Value::Array(items) => items.iter_mut().for_each(|n| relocate(n, origin)),
        Value::Table(entries) => entries.iter_mut().for_each(|(_, n)| relocate(n, origin)),
        _ => {}
    }
}

fn convert_table(
    file: &Arc<SourceFile>,
    table: DeTable<'_>,
    span: Range<usize>,
    env: &dyn Fn(&str) -> Option<String>,
) -> Result<Node, SourceError> {
    let mut entries = Vec::with_capacity(table.len());
    for (key, value) in table {
        let value_span = value.span();
        let node = convert_value(file, value.into_inner(), value_span, env)?;
        entries.push((key.into_inner().into_owned(), node));
    }
    Ok(Node::new(
        Value::Table(entries),
        Origin::File {
            file: file.clone(),
            span,
        },
    ))
}

fn convert_value(
    file: &Arc<SourceFile>,
    value: DeValue<'_>,
    span: Range<usize>,
    env: &dyn Fn(&str) -> Option<String>,
) -> Result<Node, SourceError> {
    let origin = Origin::File {
        file: file.clone(),
        span: span.clone(),
    };
    let fail = |message: String| SourceError {
        message,
        origin: origin.clone(),
    };
    let value = match value {
        DeValue::String(s) => Value::Str(expand_env(&s, env).map_err(fail)?),
        DeValue::Integer(i) => {
            let digits = i.as_str().replace('_', "");
            let (negative, digits) = match digits.strip_prefix('-') {
                Some(rest) => (true, rest.to_string()),
                None => (false, digits.trim_start_matches('+').to_string()),
            };
            let digits = match i.radix() {
                10 => digits,
                _ => digits[2.min(digits.len())..].to_string(),
            };
            let magnitude = i64::from_str_radix(&digits, i.radix())
                .map_err(|_| fail(format!("integer `{}` is out of range", i.as_str())))?;
            Value::Int(if negative { -magnitude } else { magnitude })
        }
        DeValue::Float(f) => {
            let text = f.as_str().replace('_', "");
            let parsed: f64 = text
                .parse()
                .map_err(|_| fail(format!("`{text}` is not a number")))?;
            if !parsed.is_finite() {
                return Err(fail(format!(
                    "`{text}` is not a finite number; workflows take finite numbers only"
                )));
            }
            Value::Float(parsed)
        }
        DeValue::Boolean(b) => Value::Bool(b),
        DeValue::Datetime(d) => Value::Datetime(d.to_string()),
        DeValue::Array(items) => {
            let mut nodes = Vec::new();
            for item in items.iter() {
                let item_span = item.span();
                nodes.push(convert_value(file, item.get_ref().clone(), item_span, env)?);
            }
            Value::Array(nodes)
        }
        DeValue::Table(table) => return convert_table(file, table, span, env),
    };
    Ok(Node::new(value, origin))
}

/// Expands `${VAR}` and `${VAR:-default}`; `$$` is a literal `$`. An unset
/// variable without a default is an error, since a silently empty path or URL
/// fails much later and much less clearly.
pub fn expand_env(text: &str, env: &dyn Fn(&str) -> Option<String>) -> Result<String, String> {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(at) = rest.find('$') {
        out.push_str(&rest[..at]);
        let after = &rest[at + 1..];
        if let Some(tail) = after.strip_prefix('$') {
            out.push('$');
            rest = tail;
        } else if let Some(body) = after.strip_prefix('{') {
            let end = body.find('}').ok_or_else(|| {
                format!(
                    "unterminated `${{` in `{text}`; expected `${{VAR}}` or `${{VAR:-default}}`"
                )
            })?;
            let inner = &body[..end];
            let (name, default) = match inner.split_once(":-") {
                Some((name, default)) => (name, Some(default)),
                None => (inner, None),
            };
            let valid = !name.is_empty()
                && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                && !name.starts_with(|c: char| c.is_ascii_digit());
            if !valid {
                return Err(format!(
                    "`${{{inner}}}` is not a valid environment reference; expected `${{VAR}}` or `${{VAR:-default}}` with VAR made of letters, digits and `_`"
                ));
            }
            match (env(name), default) {
                (Some(value), _) if !value.is_empty() || default.is_none() => out.push_str(&value),
                (_, Some(default)) => out.push_str(&expand_env(default, env)?),
                (None, None) => {
                    return Err(format!(
                        "environment variable `{name}` is not set; set it or write `${{{name}:-default}}`"
                    ));
                }
                (Some(value), None) => out.push_str(&value),
            }
            rest = &body[end + 1..];
        } else {
            out.push('$');
            rest = after;
        }
    }
    out.push_str(rest);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(name: &str) -> Option<String> {
        match name {
            "HOME_DIR" => Some("/home/x".into()),
            "EMPTY" => Some(String::new()),
            _ => None,
        }
    }

    #[test]
    fn expands_variables_and_defaults() {
        assert_eq!(expand_env("${HOME_DIR}/a", &env).unwrap(), "/home/x/a");
        assert_eq!(expand_env("${NOPE:-/tmp}/a", &env).unwrap(), "/tmp/a");
        assert_eq!(expand_env("${EMPTY:-d}", &env).unwrap(), "d");
        assert_eq!(expand_env("cost $$5", &env).unwrap(), "cost $5");
        assert_eq!(expand_env("a$b", &env).unwrap(), "a$b");
        assert!(
            expand_env("${NOPE}", &env)
                .unwrap_err()
                .contains("`NOPE` is not set")
        );
        assert!(
            expand_env("${A", &env)
                .unwrap_err()
                .contains("unterminated")
        );
        assert!(
            expand_env("${1A}", &env)
                .unwrap_err()
                .contains("not a valid")
        );
    }

    #[test]
    fn merge_overrides_key_by_key() {
        let none = |_: &str| None;
        let mut base = parse_file(
            Path::new("base.toml"),
            "[a]\nx = 1\ny = [1, 2]\n[b]\nz = 'q'\n".into(),
            &none,
        )
        .unwrap();
        let top = parse_file(
            Path::new("top.toml"),
            "[a]\ny = [3]\nw = true\n".into(),
            &none,
        )
        .unwrap();
        base.merge(top);
        assert_eq!(
            base.to_json(),
            serde_json::json!({"a": {"x": 1, "y": [3], "w": true}, "b": {"z": "q"}})
        );
        let y = base.get("a").unwrap().get("y").unwrap();
        assert!(
            y.origin.short().starts_with("top.toml:2:"),
            "{}",
            y.origin.short()
        );
    }

    #[test]
    fn errors_point_at_line_and_column() {
        let err = parse_file(Path::new("w.toml"), "[a]\nx = = 1\n".into(), &|_| None).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("w.toml:2:"), "{text}");
        assert!(text.contains("x = = 1"), "{text}");
        assert!(text.contains('^'), "{text}");
    }

    #[test]
    fn arg_values_parse_as_toml_or_text() {
        assert_eq!(parse_arg_value("k=3", "3").to_json(), serde_json::json!(3));
        assert_eq!(
            parse_arg_value("k=[1]", "[1, 2]").to_json(),
            serde_json::json!([1, 2])
        );
        assert_eq!(
            parse_arg_value("k=/a/b", "/a/b").to_json(),
            serde_json::json!("/a/b")
        );
    }
}
