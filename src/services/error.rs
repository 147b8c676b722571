//! The error type of every service call.
//!
//! Each variant names the service and says what went wrong in words a user can
//! act on: the endpoint (method and URL without credentials or query), the HTTP
//! status, a short excerpt of the body, how many attempts were made. Texts that
//! come from outside (bodies, transport errors) pass through `scrub` first so
//! an API key echoed by a server never reaches a log or a report.

use std::path::PathBuf;

use super::config::ConfigError;

/// Why a service call failed.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The table is unusable.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The environment variable that should hold the credentials is unset or
    /// empty, or does not hold what its field asks for.
    #[error("service `{service}`: environment variable `{var}` (its `{field}`) {what}")]
    MissingApiKey {
        service: String,
        var: String,
        /// `api_key_env` or `basic_auth_env`.
        field: &'static str,
        /// `is not set`, or what the value must look like.
        what: String,
    },
    /// No connection, or the connection broke, on every attempt.
    #[error("service `{service}`: cannot reach `{endpoint}` after {attempts} attempt(s): {detail}")]
    Connect {
        service: String,
        endpoint: String,
        attempts: u32,
        detail: String,
    },
    /// The server did not answer within `request_timeout_s` on every attempt.
    #[error(
        "service `{service}`: `{endpoint}` did not answer within {timeout_s} s, {attempts} attempt(s)"
    )]
    Timeout {
        service: String,
        endpoint: String,
        attempts: u32,
        timeout_s: f64,
    },
    /// A non-success HTTP status that was not retried, or still failed at the
    /// retry bound.
    #[error(
        "service `{service}`: `{endpoint}` answered http {status} after {attempts} attempt(s){}: {excerpt}",
        if *.retried { "" } else { " (not retried)" }
    )]
    Status {
        service: String,
        endpoint: String,
        status: u16,
        attempts: u32,
        /// Whether the status is one that was retried up to the bound.
        retried: bool,
        excerpt: String,
    },
    /// A 429 that says the account's quota is spent: waiting will not help.
    #[error(
        "service `{service}`: `{endpoint}` reports the quota is exhausted (not retried): {excerpt}"
    )]
    QuotaExhausted {
        service: String,
        endpoint: String,
        excerpt: String,
    },
    /// The server asked to wait longer than `max_retry_after_s`.
    #[error(
        "service `{service}`: `{endpoint}` asked to retry after {wait_s:.1} s, more than `max_retry_after_s` = {max_s} s"
    )]
    RetryAfterTooLong {
        service: String,
        endpoint: String,
        wait_s: f64,
        max_s: f64,
    },
    /// A request that starts work on the server (a txt2img, a queued graph)
    /// reached it but got no complete answer; it is not sent again, since the
    /// server may still be doing that work and a second copy would double it.
    #[error(
        "service `{service}`: `{endpoint}` {what} after the request was sent; the server may still be generating, so it was not sent again (that would queue the same GPU work twice){hint}"
    )]
    NotResent {
        service: String,
        endpoint: String,
        /// What happened: `gave no answer within 1800 s`, `lost the connection (...)`.
        what: String,
        /// What the user can do about it.
        hint: String,
    },
    /// A model, module or node the configuration names is not on the server,
    /// which would otherwise go on without it and answer 200 anyway.
    #[error("service `{service}`: {missing}")]
    NotOnServer {
        service: String,
        missing: Box<Missing>,
    },
    /// A 200 answer that did not do what was asked (another model, a
    /// ControlNet unit that did not run); nothing of it is kept.
    #[error("service `{service}`: `{endpoint}` answered, but {what}; the image is discarded")]
    Unfaithful {
        service: String,
        endpoint: String,
        what: String,
    },
    /// A success status whose body is not what the protocol promises.
    #[error("service `{service}`: malformed response from `{endpoint}`: {what}")]
    Malformed {
        service: String,
        endpoint: String,
        what: String,
    },
    /// An image in a response does not decode or has the wrong size.
    #[error("service `{service}`: {what}")]
    BadImage { service: String, what: String },
    /// The caller's request cannot be expressed in the protocol.
    #[error("service `{service}`: cannot send the request: {what}")]
    BadRequest { service: String, what: String },
    /// The model answered without content (a refusal or a filtered answer).
    #[error("service `{service}`: the model returned no content: {what}")]
    NoContent { service: String, what: String },
    /// A queued job (ComfyUI) failed on the server.
    #[error("service `{service}`: job `{job}` failed: {what}")]
    JobFailed {
        service: String,
        job: String,
        what: String,
    },
    /// A queued job did not finish within the bounded wait.
    #[error("service `{service}`: job `{job}` did not finish within {waited_s} s")]
    JobTimeout {
        service: String,
        job: String,
        waited_s: f64,
    },
    /// A matcher program could not run, failed, or wrote no usable mask.
    #[error("service `{service}`: program `{program}` {what}")]
    Command {
        service: String,
        program: String,
        what: String,
    },
    /// A local file operation the call needs failed.
    #[error("service `{service}`: cannot {what} `{}`: {source}", path.display())]
    Io {
        service: String,
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
}

impl ServiceError {
    /// A short stable class for run ledgers and reports.
    pub fn class(&self) -> &'static str {
        match self {
            Self::Config(_) => "config",
            Self::MissingApiKey { .. } => "missing-api-key",
            Self::Connect { .. } => "connect",
            Self::Timeout { .. } => "timeout",
            Self::Status { .. } => "http-status",
            Self::QuotaExhausted { .. } => "quota",
            Self::RetryAfterTooLong { .. } => "rate-limited",
            Self::NotResent { .. } => "not-resent",
            Self::NotOnServer { .. } => "not-on-server",
            Self::Unfaithful { .. } => "unfaithful-response",
            Self::Malformed { .. } => "malformed-response",
            Self::BadImage { .. } => "bad-image",
            Self::BadRequest { .. } => "bad-request",
            Self::NoContent { .. } => "no-content",
            Self::JobFailed { .. } => "job-failed",
            Self::JobTimeout { .. } => "job-timeout",
            Self::Command { .. } => "command",
            Self::Io { .. } => "io",
        }
    }
}

/// What [`ServiceError::NotOnServer`] found missing, and what is there instead.
#[derive(Debug)]
pub struct Missing {
    /// `checkpoint`, `ControlNet model of unit `normal``, ...
    pub what: String,
    /// The configured name.
    pub name: String,
    /// Where the server lists what it has.
    pub endpoint: String,
    /// How many names the server listed.
    pub listed: usize,
    /// The listed names closest to `name`, closest first.
    pub closest: Vec<String>,
}

impl std::fmt::Display for Missing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let listed = match self.listed {
            0 => "none".to_string(),
            1 => "1 entry".to_string(),
            n => format!("{n} entries"),
        };
        write!(
            f,
            "{} `{}` is not on the server (`{}` lists {listed})",
            self.what, self.name, self.endpoint
        )?;
        if !self.closest.is_empty() {
            let quoted: Vec<String> = self.closest.iter().map(|n| format!("`{n}`")).collect();
            write!(f, "; closest: {}", quoted.join(", "))?;
        }
        Ok(())
    }
}

/// The longest body excerpt quoted in an error, in characters.
const EXCERPT_CHARS: usize = 240;

/// A one-line excerpt of a response body, secrets removed. A JSON error body
/// is summarised by its message fields (`message`, `detail`, `msg`, ...,
/// depth first), since the useful sentence of a ComfyUI or FastAPI error
/// often sits past any fixed cut; other bodies are whitespace-collapsed and
/// cut to [`EXCERPT_CHARS`].
pub(crate) fn excerpt(body: &[u8], secrets: &[&str]) -> String {
    let summary = serde_json::from_slice::<serde_json::Value>(body)
        .ok()
        .map(|json| {
            let mut messages = Vec::new();
            collect_messages(&json, &mut messages);
            messages.join("; ")
        })
        .filter(|s| !s.is_empty());
    let text = summary.unwrap_or_else(|| String::from_utf8_lossy(body).into_owned());
    let collapsed = text.split_whitespace().collect::<Vec<_>>().join(" ");
    let scrubbed = scrub(&collapsed, secrets);
    if scrubbed.is_empty() {
        return "(empty body)".into();
    }
    match scrubbed.char_indices().nth(EXCERPT_CHARS) {
        Some((cut, _)) => format!("{}…", &scrubbed[..cut]),
        None => scrubbed,
    }
}

/// The keys under which the error bodies of OpenAI, FastAPI (A1111) and
/// ComfyUI put their human-readable messages.
const MESSAGE_KEYS: [&str; 6] = [
    "error",
    "message",
    "msg",
    "detail",
    "details",
    "exception_message",
];

fn collect_messages(value: &serde_json::Value, into: &mut Vec<String>) {
    use serde_json::Value;
    match value {
        Value::Object(map) => {
            for (key, v) in map {
                match v {
                    Value::String(text) if MESSAGE_KEYS.contains(&key.as_str()) => {
                        let text = text.trim();
                        if !text.is_empty() && !into.iter().any(|m| m == text) {
                            into.push(text.to_string());
                        }
                    }
                    _ => collect_messages(v, into),
                }
            }
        }
        Value::Array(items) => items.iter().for_each(|v| collect_messages(v, into)),
        _ => {}
    }
}

/// `text` with every occurrence of each non-empty secret, and any bearer or
/// basic-auth token, replaced by `[redacted]`.
pub(crate) fn scrub(text: &str, secrets: &[&str]) -> String {
    let mut out = text.to_string();
    for secret in secrets.iter().filter(|s| !s.is_empty()) {
        out = out.replace(secret, "[redacted]");
    }
    redact_tokens(&redact_tokens(&out, "Bearer "), "Basic ")
}

/// Servers sometimes echo the `Authorization` header they got; whatever
/// follows `Bearer ` (or `Basic `) goes, whether or not we know it as ours.
fn redact_tokens(text: &str, mark: &'static str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(at) = rest.find(mark) {
        out.push_str(&rest[..at + mark.len()]);
        let after = &rest[at + mark.len()..];
        let end = after
            .find(|c: char| c.is_whitespace() || c == '"' || c == '\'' || c == ',')
            .unwrap_or(after.len());
        if end > 0 && !after[..end].starts_with("[redacted]") {
            out.push_str("[redacted]");
        } else {
            out.push_str(&after[..end]);
        }
        rest = &after[end..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scrub_removes_known_secrets_and_bearer_tokens() {
        let text = "bad key sk-abc123 in header Authorization: Bearer sk-other, see \"Bearer xyz\"";
        let out = scrub(text, &["sk-abc123", ""]);
        assert_eq!(
            out,
            "bad key [redacted] in header Authorization: Bearer [redacted], see \"Bearer [redacted]\""
        );
        let basic = scrub(
            "got Authorization: Basic dXNlcjpodW50ZXIy for hunter2",
            &["hunter2"],
        );
        assert_eq!(basic, "got Authorization: Basic [redacted] for [redacted]");
    }

    #[test]
    fn excerpt_is_one_short_line() {
        let body = format!("<html>\n  <p>{}</p>\n</html>", "x".repeat(1000));
        let e = excerpt(body.as_bytes(), &[]);
        assert!(!e.contains('\n'));
        assert_eq!(e.chars().count(), EXCERPT_CHARS + 1);
        assert!(e.starts_with("<html> <p>xxx"));
        assert_eq!(excerpt(b"", &[]), "(empty body)");
        // Multi-byte characters are never split.
        let e = excerpt("é".repeat(500).as_bytes(), &[]);
        assert_eq!(e.chars().count(), EXCERPT_CHARS + 1);
    }

    #[test]
    fn json_error_bodies_are_summarised_by_their_messages() {
        let comfy = br#"{"error": {"type": "prompt_outputs_failed_validation", "message": "Prompt outputs failed validation", "details": "", "extra_info": {}}, "node_errors": {"5": {"errors": [{"type": "value_not_in_list", "message": "Value not in list", "details": "control_net_name: 'x.pth' not in []"}], "class_type": "ControlNetLoader"}}}"#;
        assert_eq!(
            excerpt(comfy, &[]),
            "Prompt outputs failed validation; Value not in list; control_net_name: 'x.pth' not in []"
        );
        let fastapi = br#"{"detail": [{"loc": ["body", "steps"], "msg": "value is not a valid integer", "type": "type_error.integer"}]}"#;
        assert_eq!(excerpt(fastapi, &[]), "value is not a valid integer");
        // JSON without message fields is quoted as is.
        assert_eq!(excerpt(br#"{"ok": false}"#, &[]), r#"{"ok": false}"#);
    }
}
