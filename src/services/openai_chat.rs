//! The OpenAI-compatible chat completions adapter (`openai-chat`).
//!
//! One call is one `POST {url}/chat/completions` with `messages` made of text
//! and `image_url` parts (images as `data:image/png;base64,...` URLs), and,
//! when the caller supplies a JSON schema, `response_format` of type
//! `json_schema`. The answer is `choices[0].message.content` with `usage`.
//! The same shape serves OpenAI, vLLM, Ollama and LM Studio; what differs
//! between them is described in `docs/services.md`. Text-only messages are
//! sent with a plain string `content`, which every one of these servers
//! accepts, even those that reject part arrays outside `user` messages.

use serde_json::{Map, Value, json};

use super::codec::png_data_url;
use super::config::{OpenAiChatConfig, Transport};
use super::error::ServiceError;
use super::http::HttpClient;
use super::usage::{Pricing, Usage};

/// The chat endpoint, relative to the service URL.
pub const CHAT_COMPLETIONS: &str = "chat/completions";

/// Who speaks a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    System,
    User,
    Assistant,
}

impl Role {
    fn as_str(self) -> &'static str {
        match self {
            Self::System => "system",
            Self::User => "user",
            Self::Assistant => "assistant",
        }
    }
}

/// One piece of a message.
#[derive(Debug, Clone, PartialEq)]
pub enum Part {
    /// Text.
    Text(String),
    /// A PNG image, as bytes.
    Png(Vec<u8>),
}

/// One message of the conversation.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatMessage {
    pub role: Role,
    pub parts: Vec<Part>,
}

impl ChatMessage {
    /// A system message.
    pub fn system(text: impl Into<String>) -> Self {
        Self {
            role: Role::System,
            parts: vec![Part::Text(text.into())],
        }
    }

    /// A user message of text and images.
    pub fn user(parts: Vec<Part>) -> Self {
        Self {
            role: Role::User,
            parts,
        }
    }
}

/// A JSON schema the answer must follow (structured output).
#[derive(Debug, Clone, PartialEq)]
pub struct ResponseSchema {
    /// The schema's name (letters, digits, `_` and `-`).
    pub name: String,
    /// The JSON schema itself.
    pub schema: Value,
}

/// One chat call.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatRequest {
    pub messages: Vec<ChatMessage>,
    /// Ask for structured output following this schema.
    pub schema: Option<ResponseSchema>,
    /// A sampling seed, sent (low 32 bits) when the table's `send_seed` is on.
    pub seed: Option<u64>,
}

/// The model's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatResponse {
    /// `choices[0].message.content`.
    pub content: String,
    /// Tokens (and cost, when priced) of this call.
    pub usage: Usage,
    /// The model version the server says answered, for provenance.
    pub model: Option<String>,
    /// `choices[0].finish_reason` (`stop`, `length`, ...).
    pub finish_reason: Option<String>,
}

/// A connected `openai-chat` service.
#[derive(Debug, Clone)]
pub struct OpenAiChat {
    config: OpenAiChatConfig,
    http: HttpClient,
}

impl OpenAiChat {
    /// A client for the table `config` of service `name`.
    pub fn new(
        name: &str,
        config: &OpenAiChatConfig,
        transport: &Transport,
    ) -> Result<Self, ServiceError> {
        let http = HttpClient::new(name, &config.url, transport, config.api_key_env.as_deref())?;
        Ok(Self::with_client(config, http))
    }

    /// An adapter over an existing client (shared limiter, test sleeper).
    pub fn with_client(config: &OpenAiChatConfig, http: HttpClient) -> Self {
        Self {
            config: config.clone(),
            http,
        }
    }

    /// The JSON body of `request`, exactly as sent.
    pub fn request_body(&self, request: &ChatRequest) -> Value {
        let messages: Vec<Value> = request.messages.iter().map(|m| self.message(m)).collect();
        let mut body = Map::new();
        body.insert("model".into(), json!(self.config.model));
        body.insert("messages".into(), Value::Array(messages));
        if let Some(t) = self.config.temperature {
            body.insert("temperature".into(), json!(t));
        }
        if let Some(n) = self.config.max_tokens {
            body.insert("max_tokens".into(), json!(n));
        }
        if let (true, Some(seed)) = (self.config.send_seed, request.seed) {
            body.insert("seed".into(), json!(seed & 0xffff_ffff));
        }
        if let (true, Some(schema)) = (self.config.structured_output, &request.schema) {
            body.insert(
                "response_format".into(),
                json!({
                    "type": "json_schema",
                    "json_schema": { "name": schema.name, "strict": true, "schema": schema.schema },
                }),
            );
        }
        for (k, v) in &self.config.extra_body {
            body.insert(k.clone(), v.clone());
        }
        Value::Object(body)
    }

    fn message(&self, message: &ChatMessage) -> Value {
        let role = message.role.as_str();
        let only_text = message.parts.iter().all(|p| matches!(p, Part::Text(_)));
        if only_text {
            let text: Vec<&str> = message
                .parts
                .iter()
                .filter_map(|p| match p {
                    Part::Text(t) => Some(t.as_str()),
                    Part::Png(_) => None,
                })
                .collect();
            return json!({ "role": role, "content": text.join("\n\n") });
        }
        let parts: Vec<Value> = message
            .parts
            .iter()
            .map(|p| match p {
                Part::Text(text) => json!({ "type": "text", "text": text }),
                Part::Png(png) => {
                    let mut image = json!({ "url": png_data_url(png) });
                    if let Some(detail) = &self.config.image_detail {
                        image["detail"] = json!(detail);
                    }
                    json!({ "type": "image_url", "image_url": image })
                }
            })
            .collect();
        json!({ "role": role, "content": parts })
    }

    /// Sends `request` and reads the first choice.
    pub fn chat(&self, request: &ChatRequest) -> Result<ChatResponse, ServiceError> {
        let answer = self
            .http
            .post_json(CHAT_COMPLETIONS, &self.request_body(request))?;
        let service = self.http.service();
        let malformed = |what: &str| ServiceError::Malformed {
            service: service.to_string(),
            endpoint: self.http.endpoint("POST", CHAT_COMPLETIONS),
            what: what.to_string(),
        };
        let choice = answer
            .get("choices")
            .and_then(Value::as_array)
            .ok_or_else(|| malformed("no `choices` array"))?
            .first()
            .ok_or_else(|| malformed("`choices` is empty"))?;
        let message = choice
            .get("message")
            .ok_or_else(|| malformed("`choices[0]` has no `message`"))?;
        let finish_reason = choice
            .get("finish_reason")
            .and_then(Value::as_str)
            .map(str::to_string);
        let content = match message.get("content") {
            Some(Value::String(text)) => text.clone(),
            // A few servers answer content parts even for plain text.
            Some(Value::Array(parts)) => parts
                .iter()
                .filter_map(|p| p.get("text").and_then(Value::as_str))
                .collect::<Vec<_>>()
                .join(""),
            Some(Value::Null) | None => String::new(),
            Some(_) => return Err(malformed("`choices[0].message.content` is not text")),
        };
        if content.is_empty() {
            let what = match message.get("refusal").and_then(Value::as_str) {
                Some(refusal) => format!("refusal: {refusal}"),
                None => format!(
                    "empty content (finish_reason `{}`)",
                    finish_reason.as_deref().unwrap_or("none")
                ),
            };
            return Err(ServiceError::NoContent {
                service: service.to_string(),
                what,
            });
        }
        let tokens = |field: &str| {
            answer
                .get("usage")
                .and_then(|u| u.get(field))
                .and_then(Value::as_u64)
                .unwrap_or(0)
        };
        let pricing = Pricing {
            per_1k_prompt: self.config.cost_per_1k_prompt_tokens,
            per_1k_completion: self.config.cost_per_1k_completion_tokens,
        };
        Ok(ChatResponse {
            content,
            usage: pricing.call(tokens("prompt_tokens"), tokens("completion_tokens")),
            model: answer
                .get("model")
                .and_then(Value::as_str)
                .map(str::to_string),
            finish_reason,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::services::config::{BackendConfig, ServiceConfig};
    use crate::services::loopback::{Fault, decode_b64_png, fake_openai, png, ramp};
    use std::path::Path;
    use std::sync::Arc;

    const KEY_VAR: &str = "TEXPRO_TEST_OPENAI_KEY";
    const KEY: &str = "sk-proj-TEST-9f8e7d6c5b4a39281706";

    fn adapter(url: &str, extra: &str) -> OpenAiChat {
        let text = format!(
            "protocol = \"openai-chat\"\nurl = \"{url}/v1\"\nmodel = \"gpt-4o\"\napi_key_env = \"{KEY_VAR}\"\n\
             max_retries = 2\nretry_base_delay_ms = 1\nretry_max_delay_ms = 2\n{extra}"
        );
        let config =
            ServiceConfig::from_table("agent", &toml::from_str(&text).unwrap(), Path::new("."))
                .unwrap();
        let BackendConfig::OpenaiChat(chat) = &config.backend else {
            unreachable!()
        };
        let http = HttpClient::new(
            "agent",
            &chat.url,
            &config.transport,
            chat.api_key_env.as_deref(),
        )
        .unwrap()
        .with_sleeper(Arc::new(|_| {}))
        .with_env(Arc::new(|v| (v == KEY_VAR).then(|| KEY.to_string())));
        OpenAiChat::with_client(chat, http)
    }

    fn request() -> ChatRequest {
        ChatRequest {
            messages: vec![
                ChatMessage::system("You are a material expert."),
                ChatMessage::user(vec![
                    Part::Text("Which materials are in the highlighted part of this chair?".into()),
                    Part::Png(png(&ramp(16, 8))),
                ]),
            ],
            schema: Some(ResponseSchema {
                name: "materials".into(),
                schema: json!({"type": "object", "properties": {"categories": {"type": "array", "items": {"type": "string"}}}, "required": ["categories"], "additionalProperties": false}),
            }),
            seed: Some(42),
        }
    }

    #[test]
    fn sends_text_and_image_parts_and_the_schema() {
        let server = fake_openai("{\"categories\": [\"wood\", \"metal\"]}");
        let chat = adapter(
            &server.url(),
            "temperature = 0.0\nimage_detail = \"high\"\ncost_per_1k_prompt_tokens = 2.5\ncost_per_1k_completion_tokens = 10.0",
        );
        let answer = chat.chat(&request()).unwrap();
        assert_eq!(answer.content, "{\"categories\": [\"wood\", \"metal\"]}");
        assert_eq!(answer.model.as_deref(), Some("gpt-4o-2024-08-06"));
        assert_eq!(answer.finish_reason.as_deref(), Some("stop"));
        assert_eq!(answer.usage.prompt_tokens, 1117);
        assert_eq!(answer.usage.completion_tokens, 46);
        let cost = answer.usage.cost_usd;
        assert!((cost - (1.117 * 2.5 + 0.046 * 10.0)).abs() < 1e-9, "{cost}");

        let sent = server.requests_to("/v1/chat/completions");
        assert_eq!(sent.len(), 1);
        assert_eq!(
            sent[0].header("authorization").as_deref(),
            Some(&*format!("Bearer {KEY}"))
        );
        assert_eq!(
            sent[0].header("content-type").as_deref(),
            Some("application/json")
        );
        let body = sent[0].json();
        assert_eq!(body["model"], "gpt-4o");
        assert_eq!(body["temperature"], 0.0);
        assert_eq!(body["seed"], 42);
        assert_eq!(
            body["messages"][0],
            json!({"role": "system", "content": "You are a material expert."})
        );
        let parts = body["messages"][1]["content"].as_array().unwrap();
        assert_eq!(parts[0]["type"], "text");
        assert_eq!(parts[1]["type"], "image_url");
        assert_eq!(parts[1]["image_url"]["detail"], "high");
        let url = parts[1]["image_url"]["url"].as_str().unwrap();
        let b64 = url
            .strip_prefix("data:image/png;base64,")
            .expect("a png data url");
        assert_eq!(decode_b64_png(b64).to_rgb8(), ramp(16, 8));
        assert_eq!(body["response_format"]["type"], "json_schema");
        assert_eq!(body["response_format"]["json_schema"]["name"], "materials");
        assert_eq!(body["response_format"]["json_schema"]["strict"], true);
        assert_eq!(
            body["response_format"]["json_schema"]["schema"]["required"],
            json!(["categories"])
        );
    }

    #[test]
    fn optional_fields_stay_out_unless_configured() {
        let server = fake_openai("ok");
        let chat = adapter(
            &server.url(),
            "send_seed = false\nstructured_output = false\n[extra_body]\nkeep_alive = \"5m\"",
        );
        chat.chat(&request()).unwrap();
        let body = server.requests()[0].json();
        for absent in ["temperature", "max_tokens", "seed", "response_format"] {
            assert!(body.get(absent).is_none(), "`{absent}` sent: {body}");
        }
        assert_eq!(body["keep_alive"], "5m");
        assert!(
            body["messages"][1]["content"][1]["image_url"]
                .get("detail")
                .is_none()
        );
    }

    #[test]
    fn faults_follow_the_retry_rules() {
        let server = fake_openai("wood");
        let chat = adapter(&server.url(), "");
        server.inject([
            Fault::RetryAfterMs { status: 429, ms: 5 },
            Fault::Status {
                status: 500,
                retry_after: None,
            },
        ]);
        assert_eq!(chat.chat(&request()).unwrap().content, "wood");
        assert_eq!(server.requests().len(), 3);

        server.inject([Fault::Body {
            status: 429,
            body: r#"{"error": {"message": "You exceeded your current quota, please check your plan and billing details.", "type": "insufficient_quota", "param": null, "code": "insufficient_quota"}}"#.into(),
        }]);
        let err = chat.chat(&request()).unwrap_err();
        assert_eq!(err.class(), "quota");
        assert_eq!(server.requests().len(), 4, "quota is not retried");

        server.inject([Fault::Body {
            status: 401,
            body: format!(r#"{{"error": {{"message": "Incorrect API key provided: {KEY}.", "type": "invalid_request_error", "code": "invalid_api_key"}}}}"#),
        }]);
        let err = chat.chat(&request()).unwrap_err();
        assert_eq!(server.requests().len(), 5, "401 is not retried");
        let text = format!("{err} {err:?}");
        assert!(
            text.contains("Incorrect API key provided: [redacted]"),
            "{text}"
        );
        assert!(!text.contains(KEY), "{text}");

        server.inject([Fault::Truncated, Fault::Truncated, Fault::Truncated]);
        let err = chat.chat(&request()).unwrap_err();
        assert_eq!(err.class(), "connect", "{err}");
        assert_eq!(server.requests().len(), 8, "retried to the bound");

        server.inject([Fault::Body {
            status: 200,
            body: "data: {\"choices\":".into(),
        }]);
        let err = chat.chat(&request()).unwrap_err();
        assert_eq!(err.class(), "malformed-response", "{err}");

        server.inject([Fault::Cue("no-content".into())]);
        let err = chat.chat(&request()).unwrap_err();
        assert_eq!(
            err.to_string(),
            "service `agent`: the model returned no content: refusal: I can't help with that."
        );
    }

    #[test]
    fn a_missing_key_fails_before_sending() {
        let server = fake_openai("x");
        let chat = adapter(&server.url(), "");
        let chat = OpenAiChat {
            http: chat.http.clone().with_env(Arc::new(|_| None)),
            ..chat
        };
        let err = chat.chat(&request()).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!(
                "service `agent`: environment variable `{KEY_VAR}` (its `api_key_env`) is not set"
            )
        );
        assert!(server.requests().is_empty());
    }
}
