//! The generic `command` stage: any external program as a stage.
//!
//! ```toml
//! [stage.b]
//! kind = "command"
//! inputs = { src = "a.result" }
//! params = { argv = ["sh", "-c", "cat {input.src} > {output.result}"], outputs = ["result"] }
//! ```
//!
//! Placeholders in `argv` are `{item.FIELD}`, `{input.NAME}` (read-only path of
//! an input), `{output.NAME}` (the path the program must write) and
//! `{param.NAME}` (any extra key of `params`); `{{` and `}}` are literal braces.
//! Other braces (`awk '{print $1}'`) are left alone. The program is run directly,
//! without a shell unless argv names one, so item fields stay plain text.

use std::collections::{BTreeMap, BTreeSet};
use std::process::{Command as Process, Stdio};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::stage::{
    ArtifactType, ErrorClass, ParamDoc, Params, Port, StageContext, StageError, StageKind, Wiring,
};

/// The `command` stage kind.
pub struct Command;

/// Params of `command`. Keys other than the documented ones are user params,
/// available to argv as `{param.NAME}`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CommandParams {
    /// The program and its arguments, with placeholders.
    pub argv: Vec<String>,
    /// The names of the outputs the program writes.
    #[serde(default)]
    pub outputs: Vec<String>,
    /// The artefact type of each output (`file` unless listed: `json`, `image`, `mesh`, `dir`, `images`).
    #[serde(default)]
    pub output_types: BTreeMap<String, String>,
    /// Seconds before the program is killed.
    #[serde(default = "default_timeout")]
    pub timeout_s: f64,
    /// Extra environment variables for the program.
    #[serde(default)]
    pub env: BTreeMap<String, String>,
    /// User params for `{param.NAME}`.
    #[serde(flatten)]
    pub vars: BTreeMap<String, serde_json::Value>,
}

fn default_timeout() -> f64 {
    600.0
}

impl Default for CommandParams {
    fn default() -> Self {
        Self {
            argv: Vec::new(),
            outputs: Vec::new(),
            output_types: BTreeMap::new(),
            timeout_s: default_timeout(),
            env: BTreeMap::new(),
            vars: BTreeMap::new(),
        }
    }
}

impl Params for CommandParams {
    fn docs() -> Vec<ParamDoc> {
        let doc = |name, ty, default, doc: &str| ParamDoc {
            name,
            ty,
            default,
            doc: doc.to_string(),
        };
        vec![
            doc(
                "argv",
                "Vec<String>",
                serde_json::json!([]),
                "The program and its arguments, with placeholders `{item.F}`, `{input.N}`, `{output.N}`, `{param.N}`.",
            ),
            doc(
                "outputs",
                "Vec<String>",
                serde_json::json!([]),
                "The names of the outputs the program writes.",
            ),
            doc(
                "output_types",
                "Map<String, String>",
                serde_json::json!({}),
                "Artefact type per output (`file` unless listed).",
            ),
            doc(
                "timeout_s",
                "f64",
                serde_json::json!(600.0),
                "Seconds before the program is killed.",
            ),
            doc(
                "env",
                "Map<String, String>",
                serde_json::json!({}),
                "Extra environment variables for the program.",
            ),
            doc(
                "(other keys)",
                "any",
                serde_json::Value::Null,
                "User params, substituted for `{param.NAME}`; each must be used in argv.",
            ),
        ]
    }
}

/// One piece of a parsed argv word.
#[derive(Debug, PartialEq)]
enum Piece<'a> {
    Text(String),
    Item(&'a str),
    Input(&'a str),
    Output(&'a str),
    Param(&'a str),
}

fn parse_word(word: &str) -> Vec<Piece<'_>> {
    let mut pieces = Vec::new();
    let mut text = String::new();
    let mut rest = word;
    while !rest.is_empty() {
        if let Some(tail) = rest.strip_prefix("{{") {
            text.push('{');
            rest = tail;
            continue;
        }
        if let Some(tail) = rest.strip_prefix("}}") {
            text.push('}');
            rest = tail;
            continue;
        }
        if rest.starts_with('{')
            && let Some(end) = rest.find('}')
        {
            let inner = &rest[1..end];
            let placeholder = inner.split_once('.').and_then(|(scope, name)| {
                let ok = !name.is_empty()
                    && name
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
                match scope {
                    _ if !ok => None,
                    "item" => Some(Piece::Item(name)),
                    "input" => Some(Piece::Input(name)),
                    "output" => Some(Piece::Output(name)),
                    "param" => Some(Piece::Param(name)),
                    _ => None,
                }
            });
            if let Some(piece) = placeholder {
                if !text.is_empty() {
                    pieces.push(Piece::Text(std::mem::take(&mut text)));
                }
                pieces.push(piece);
                rest = &rest[end + 1..];
                continue;
            }
        }
        let mut chars = rest.chars();
        if let Some(c) = chars.next() {
            text.push(c);
        }
        rest = chars.as_str();
    }
    if !text.is_empty() {
        pieces.push(Piece::Text(text));
    }
    pieces
}

fn output_type(params: &CommandParams, name: &str) -> ArtifactType {
    params
        .output_types
        .get(name)
        .and_then(|t| ArtifactType::from_name(t))
        .unwrap_or(ArtifactType::File)
}

impl StageKind for Command {
    type Params = CommandParams;

    const KIND: &'static str = "command";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Runs an external program. Inputs are any artefacts; outputs are the files (or folders) the program writes at `{output.NAME}`. No shell unless argv names one; stdout and stderr are kept with the entry.";

    fn inputs(_params: &CommandParams) -> Option<Vec<Port>> {
        None
    }

    fn outputs(params: &CommandParams) -> Vec<Port> {
        params
            .outputs
            .iter()
            .map(|name| {
                Port::new(
                    name.clone(),
                    output_type(params, name),
                    "written by the program",
                )
            })
            .collect()
    }

    fn item_fields(params: &CommandParams) -> Vec<String> {
        let mut fields = BTreeSet::new();
        for word in &params.argv {
            for piece in parse_word(word) {
                if let Piece::Item(name) = piece {
                    fields.insert(name.to_string());
                }
            }
        }
        fields.into_iter().collect()
    }

    fn validate(params: &CommandParams, wiring: &Wiring<'_>) -> Result<(), String> {
        if params.argv.is_empty() {
            return Err("`argv` is empty; expected the program and its arguments".into());
        }
        if !(params.timeout_s > 0.0 && params.timeout_s.is_finite()) {
            return Err(format!(
                "`timeout_s` is {}; expected a positive number of seconds",
                params.timeout_s
            ));
        }
        let mut seen = BTreeSet::new();
        for name in &params.outputs {
            let valid = !name.is_empty()
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
            if !valid {
                return Err(format!(
                    "output name `{name}` must be letters, digits, `_` or `-`"
                ));
            }
            if !seen.insert(name) {
                return Err(format!("output `{name}` is listed twice"));
            }
        }
        for (name, ty) in &params.output_types {
            if !params.outputs.contains(name) {
                return Err(format!(
                    "`output_types` names `{name}`, which is not in `outputs`"
                ));
            }
            if ArtifactType::from_name(ty).is_none() {
                return Err(format!(
                    "output `{name}` has unknown type `{ty}`; expected one of mesh, json, image, images, dir, file"
                ));
            }
        }
        let mut used_vars = BTreeSet::new();
        for word in &params.argv {
            for piece in parse_word(word) {
                match piece {
                    Piece::Input(name) if !wiring.inputs.contains(name) => {
                        return Err(format!(
                            "argv uses `{{input.{name}}}`, but no input `{name}` is wired in `inputs`"
                        ));
                    }
                    Piece::Output(name) if !params.outputs.iter().any(|o| o == name) => {
                        return Err(format!(
                            "argv uses `{{output.{name}}}`, but `outputs` does not list `{name}`"
                        ));
                    }
                    Piece::Param(name) => {
                        if !params.vars.contains_key(name) {
                            return Err(format!(
                                "argv uses `{{param.{name}}}`, but params has no key `{name}`"
                            ));
                        }
                        used_vars.insert(name.to_string());
                    }
                    _ => {}
                }
            }
        }
        if let Some(unused) = params.vars.keys().find(|k| !used_vars.contains(*k)) {
            return Err(format!(
                "unknown param `{unused}`: it is not one of argv, outputs, output_types, timeout_s, env, and no `{{param.{unused}}}` in argv uses it"
            ));
        }
        Ok(())
    }

    fn run(params: &CommandParams, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let mut argv = Vec::with_capacity(params.argv.len());
        for word in &params.argv {
            let mut out = String::new();
            for piece in parse_word(word) {
                match piece {
                    Piece::Text(text) => out.push_str(&text),
                    Piece::Item(name) => {
                        let item = ctx.item()?;
                        let value = item.field_text(name).ok_or_else(|| {
                            StageError::input(format!("item `{}` has no field `{name}`", item.id))
                        })?;
                        out.push_str(&value);
                    }
                    Piece::Input(name) => out.push_str(&ctx.input(name)?.to_string_lossy()),
                    Piece::Output(name) => out.push_str(&ctx.output(name)?.to_string_lossy()),
                    Piece::Param(name) => match params.vars.get(name) {
                        Some(serde_json::Value::String(s)) => out.push_str(s),
                        Some(other) => out.push_str(&other.to_string()),
                        None => {}
                    },
                }
            }
            argv.push(out);
        }
        let scratch = ctx.scratch()?;
        let stdout_path = scratch.join("stdout");
        let stderr_path = scratch.join("stderr");
        let open = |path: &std::path::Path| {
            std::fs::File::create(path)
                .map_err(|err| StageError::io(format!("cannot create `{}`: {err}", path.display())))
        };
        let mut process = Process::new(&argv[0]);
        process
            .args(&argv[1..])
            .envs(&params.env)
            .current_dir(&scratch)
            .stdin(Stdio::null())
            .stdout(open(&stdout_path)?)
            .stderr(open(&stderr_path)?);
        crate::exec::process::own_group(&mut process);
        let mut child = process.spawn().map_err(|err| {
            StageError::new(
                ErrorClass::Command,
                format!("cannot start `{}`: {err}", argv[0]),
            )
        })?;
        let started = Instant::now();
        // Saturating: `timeout_s = 1e300` means "never", not a panic.
        let timeout = Duration::try_from_secs_f64(params.timeout_s).unwrap_or(Duration::MAX);
        let status = loop {
            match child.try_wait() {
                Ok(Some(status)) => break status,
                Ok(None) => {}
                Err(err) => {
                    return Err(StageError::internal(format!(
                        "waiting for `{}`: {err}",
                        argv[0]
                    )));
                }
            }
            let cancelled = ctx.check_cancelled().is_err();
            if cancelled || started.elapsed() > timeout {
                crate::exec::process::kill_group(&mut child);
                let _ = child.wait();
                return Err(if cancelled {
                    StageError::new(ErrorClass::Cancelled, "interrupted")
                } else {
                    StageError::new(
                        ErrorClass::Command,
                        format!("`{}` timed out after {} s", argv[0], params.timeout_s),
                    )
                });
            }
            let waited = started.elapsed();
            let pause = if waited < Duration::from_millis(20) {
                1
            } else {
                10
            };
            std::thread::sleep(Duration::from_millis(pause));
        };
        ctx.logs.insert("stdout".into(), stdout_path);
        ctx.logs.insert("stderr".into(), stderr_path.clone());
        if !status.success() {
            let stderr = std::fs::read(&stderr_path).unwrap_or_default();
            let tail = String::from_utf8_lossy(&stderr[stderr.len().saturating_sub(600)..])
                .trim()
                .to_string();
            let how = match status.code() {
                Some(code) => format!("exited with code {code}"),
                None => "was killed by a signal".to_string(),
            };
            let detail = if tail.is_empty() {
                String::new()
            } else {
                format!("; stderr: {tail}")
            };
            return Err(StageError::new(
                ErrorClass::Command,
                format!("`{}` {how}{detail}", argv[0]),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_placeholders_and_leaves_other_braces() {
        assert_eq!(
            parse_word("a{item.id}-{output.r}"),
            vec![
                Piece::Text("a".into()),
                Piece::Item("id"),
                Piece::Text("-".into()),
                Piece::Output("r")
            ]
        );
        assert_eq!(
            parse_word("awk '{print $1}'"),
            vec![Piece::Text("awk '{print $1}'".into())]
        );
        assert_eq!(
            parse_word("{{item.id}}"),
            vec![Piece::Text("{item.id}".into())]
        );
    }

    #[test]
    fn validation_names_the_bad_placeholder() {
        let inputs: BTreeSet<String> = ["src".to_string()].into();
        let wiring = Wiring {
            inputs: &inputs,
            has_service: false,
        };
        let mut params = CommandParams {
            argv: vec!["cat".into(), "{input.nope}".into()],
            ..Default::default()
        };
        assert!(
            Command::validate(&params, &wiring)
                .unwrap_err()
                .contains("`nope`")
        );
        params.argv = vec!["echo".into(), "{param.n}".into()];
        assert!(
            Command::validate(&params, &wiring)
                .unwrap_err()
                .contains("no key `n`")
        );
        params.vars.insert("n".into(), serde_json::json!(3));
        assert!(Command::validate(&params, &wiring).is_ok());
        params
            .vars
            .insert("output".into(), serde_json::json!(["x"]));
        assert!(
            Command::validate(&params, &wiring)
                .unwrap_err()
                .contains("unknown param `output`")
        );
    }
}
