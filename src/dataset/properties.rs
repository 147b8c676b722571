//! Java `.properties` files, read as Java reads them: the format of Sweet Home
//! 3D's `PluginFurnitureCatalog.properties` (see the `sweethome3d` dataset).
//!
//! [`decode`] follows `PropertyResourceBundle` since Java 9 (JEP 226): UTF-8 when
//! the bytes are valid UTF-8, ISO-8859-1 otherwise (the real Debian catalogues are
//! ISO-8859-1, with `©`, `ô` or `°` as single bytes). [`parse`] follows
//! `Properties.load`: `\n`, `\r` or `\r\n` line ends; `#`/`!` comment lines;
//! backslash continuations (leading blanks of the next line dropped); keys ending
//! at the first unescaped `=`, `:` or blank; `\t \n \r \f \uXXXX` escapes, any
//! other escaped character standing for itself; the last of duplicate keys wins.

use std::collections::BTreeMap;

/// A malformed `.properties` file: where and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: {message}")]
pub struct PropertiesError {
    /// The 1-based line where the bad entry starts.
    pub line: usize,
    pub message: String,
}

/// Text of a `.properties` file: UTF-8 if it is valid UTF-8, else ISO-8859-1
/// (every byte is the code point of the same value).
pub fn decode(bytes: &[u8]) -> String {
    match std::str::from_utf8(bytes) {
        Ok(text) => text.to_owned(),
        Err(_) => bytes.iter().map(|&b| char::from(b)).collect(),
    }
}

/// Blanks between keys and values, as `Properties.load` sees them.
fn is_blank(c: char) -> bool {
    matches!(c, ' ' | '\t' | '\u{c}')
}

/// The natural lines of `text` with their 1-based numbers.
fn natural_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    let mut rest = text;
    let mut number = 0;
    std::iter::from_fn(move || {
        if rest.is_empty() {
            return None;
        }
        number += 1;
        let end = rest.find(['\n', '\r']).unwrap_or(rest.len());
        let line = &rest[..end];
        let skip = if rest[end..].starts_with("\r\n") {
            2
        } else {
            usize::from(end < rest.len())
        };
        rest = &rest[end + skip..];
        Some((number, line))
    })
}

/// Whether a line ends in an odd number of backslashes (a continuation).
fn continues(line: &str) -> bool {
    line.bytes().rev().take_while(|&b| b == b'\\').count() % 2 == 1
}

/// Parses `.properties` text into its keys and values.
pub fn parse(text: &str) -> Result<BTreeMap<String, String>, PropertiesError> {
    let mut out = BTreeMap::new();
    let mut lines = natural_lines(text);
    while let Some((number, line)) = lines.next() {
        let line = line.trim_start_matches(is_blank);
        if line.is_empty() || line.starts_with(['#', '!']) {
            continue;
        }
        let mut logical = String::new();
        let mut current = line;
        while continues(current) {
            logical.push_str(&current[..current.len() - 1]);
            match lines.next() {
                Some((_, next)) => current = next.trim_start_matches(is_blank),
                None => {
                    current = "";
                    break;
                }
            }
        }
        logical.push_str(current);
        let (key, value) = split_entry(&logical);
        let error = |message| PropertiesError {
            line: number,
            message,
        };
        out.insert(
            unescape(key).map_err(error)?,
            unescape(value).map_err(error)?,
        );
    }
    Ok(out)
}

/// Splits a logical line into its raw (still escaped) key and value.
fn split_entry(line: &str) -> (&str, &str) {
    let mut escaped = false;
    let mut end = line.len();
    for (i, c) in line.char_indices() {
        if escaped {
            escaped = false;
        } else if c == '\\' {
            escaped = true;
        } else if c == '=' || c == ':' || is_blank(c) {
            end = i;
            break;
        }
    }
    let key = &line[..end];
    let mut value = line[end..].trim_start_matches(is_blank);
    if let Some(rest) = value.strip_prefix(['=', ':']) {
        value = rest.trim_start_matches(is_blank);
    }
    (key, value)
}

/// Resolves the escapes of a key or value.
fn unescape(text: &str) -> Result<String, String> {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    // A UTF-16 high surrogate waiting for its low half (`\ud83d\ude00`).
    let mut high: Option<u32> = None;
    while let Some(c) = chars.next() {
        let unit = if c != '\\' {
            None
        } else {
            match chars.next() {
                Some('u') => {
                    let hex: String = chars.by_ref().take(4).collect();
                    let code = (hex.len() == 4 && hex.chars().all(|h| h.is_ascii_hexdigit()))
                        .then(|| u32::from_str_radix(&hex, 16).ok())
                        .flatten()
                        .ok_or_else(|| {
                            format!("malformed `\\u{hex}` escape: expected `\\u` and 4 hex digits")
                        })?;
                    Some(code)
                }
                Some(other) => {
                    flush_surrogate(&mut out, &mut high);
                    out.push(match other {
                        't' => '\t',
                        'n' => '\n',
                        'r' => '\r',
                        'f' => '\u{c}',
                        other => other,
                    });
                    continue;
                }
                None => continue, // a lone backslash at the very end is dropped
            }
        };
        let Some(code) = unit else {
            flush_surrogate(&mut out, &mut high);
            out.push(c);
            continue;
        };
        match (high.take(), code) {
            (Some(h), 0xDC00..=0xDFFF) => {
                let combined = 0x10000 + ((h - 0xD800) << 10) + (code - 0xDC00);
                out.push(char::from_u32(combined).unwrap_or(char::REPLACEMENT_CHARACTER));
            }
            (previous, 0xD800..=0xDBFF) => {
                if previous.is_some() {
                    out.push(char::REPLACEMENT_CHARACTER);
                }
                high = Some(code);
            }
            (previous, _) => {
                if previous.is_some() {
                    out.push(char::REPLACEMENT_CHARACTER);
                }
                out.push(char::from_u32(code).unwrap_or(char::REPLACEMENT_CHARACTER));
            }
        }
    }
    flush_surrogate(&mut out, &mut high);
    Ok(out)
}

/// A high surrogate with no low half becomes U+FFFD, as Java's UTF-16 would not decode it.
fn flush_surrogate(out: &mut String, high: &mut Option<u32>) {
    if high.take().is_some() {
        out.push(char::REPLACEMENT_CHARACTER);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_split_like_java() {
        let props = parse(concat!(
            "# comment\n",
            "   ! also a comment\n",
            "id#1=Blend Swap CC-0#armchair\n",
            "name#1 = Arm\\u00e9chair\n",
            "model#1: /x/y.obj\n",
            "spaced value with = sign\n",
            "a==b\n",
            "c = = d\n",
            "key\\ with\\:escapes=v\\=1\\\\\n",
            "empty\n",
            "tags#1=\n",
            "trailing=kept  \n",
        ))
        .unwrap();
        assert_eq!(props["id#1"], "Blend Swap CC-0#armchair");
        assert_eq!(props["name#1"], "Arméchair");
        assert_eq!(props["model#1"], "/x/y.obj");
        assert_eq!(props["spaced"], "value with = sign");
        assert_eq!(props["a"], "=b");
        assert_eq!(props["c"], "= d");
        assert_eq!(props["key with:escapes"], "v=1\\");
        assert_eq!(props["empty"], "");
        assert_eq!(props["tags#1"], "");
        assert_eq!(props["trailing"], "kept  ");
        assert_eq!(props.len(), 10);
    }

    #[test]
    fn continuations_line_ends_and_escapes() {
        let props = parse(
            "long=a \\\n    b\\\r\n\tc\rcr=1\r\nescaped=x\\\\\nnext=2\n# c \\\nnot=continued\nlast=end\\",
        )
        .unwrap();
        assert_eq!(props["long"], "a bc");
        assert_eq!(props["cr"], "1");
        assert_eq!(props["escaped"], "x\\", "an even number of backslashes");
        assert_eq!(props["next"], "2");
        assert_eq!(props["not"], "continued", "comments do not continue");
        assert_eq!(props["last"], "end");
        let props = parse("tab=a\\tb\\nc\nemoji=\\ud83d\\ude00\\u20ac\nlone=\\ud83dx\n").unwrap();
        assert_eq!(props["tab"], "a\tb\nc");
        assert_eq!(props["emoji"], "😀€");
        assert_eq!(props["lone"], "\u{fffd}x");
        let err = parse("ok=1\nbad=\\u00zz\n").unwrap_err();
        assert_eq!(err.line, 2);
        assert!(err.message.contains("4 hex digits"), "{err}");
    }

    #[test]
    fn iso_8859_1_and_utf8_decode_as_java_does() {
        // The real KatorLegaz catalogue line, in ISO-8859-1 (`©` is one byte, 0xA9).
        let latin1 = b"license=Copyright \xa9 2003-2008 Andrew Kator & Jennifer Legaz\nname#114=Frame H\xf4i An\n";
        let props = parse(&decode(latin1)).unwrap();
        assert_eq!(
            props["license"],
            "Copyright © 2003-2008 Andrew Kator & Jennifer Legaz"
        );
        assert_eq!(props["name#114"], "Frame Hôi An");
        let utf8 = "name#1=Parking slot 90°\n";
        assert_eq!(
            parse(&decode(utf8.as_bytes())).unwrap()["name#1"],
            "Parking slot 90°"
        );
    }
}
