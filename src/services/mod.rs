//! Adapters to the external AI services and their labelled offline backends.
//!
//! Stages reach models only through this module. A workflow's
//! `[services.NAME]` tables parse into [`ServiceConfig`] ([`config`]); the
//! stage asks for the role it needs and gets a backend behind a small trait:
//! [`Diffusion`] (references), [`Matcher`] (masks), or the chat adapter
//! [`OpenAiChat`] (the material agent). The network adapters ([`a1111`],
//! [`comfyui`], [`openai_chat`], [`matcher_http`]) speak the real wire
//! protocols through one client ([`http`]) that owns timeouts, bounded
//! retries with backoff and jitter ([`retry`]), the per-service concurrency
//! limit ([`limiter`]) and API keys read from the environment at call time.
//! [`matcher_command`] runs a local program instead. Errors are one typed
//! enum ([`ServiceError`]) that names the service and never holds a secret;
//! paid calls report [`Usage`].
//!
//! Results from offline backends (`synthetic`, `mock`) are labelled as such
//! ([`ServiceConfig::is_offline`]) and keyed apart from real ones, since the
//! protocol is part of [`ServiceConfig::identity`].

pub mod a1111;
pub mod codec;
pub mod comfyui;
pub mod config;
pub mod diffusion;
pub mod error;
pub mod http;
pub mod limiter;
pub mod matcher;
pub mod matcher_command;
pub mod matcher_http;
pub mod mock_agent;
pub mod openai_chat;
pub mod retry;
pub mod synthetic;
pub mod usage;

#[cfg(test)]
pub(crate) mod loopback;

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

pub use a1111::A1111;
pub use comfyui::ComfyUi;
pub use config::{BackendConfig, ConfigError, ServiceConfig, ServiceRole};
pub use diffusion::{Diffusion, DiffusionOutput, DiffusionRequest};
pub use error::ServiceError;
pub use http::HttpClient;
pub use limiter::Limiter;
pub use matcher::{MatchRequest, Matcher};
pub use matcher_command::CommandMatcher;
pub use matcher_http::HttpMatcher;
pub use openai_chat::{ChatMessage, ChatRequest, ChatResponse, OpenAiChat, Part, ResponseSchema};
pub use usage::{Pricing, Usage};

/// The process-wide limiter of a service, so that every item, thread and
/// stage of a run that calls the same service shares its `max_concurrency`,
/// however many clients they build. Keyed by name, protocol, address and the
/// limit itself (two runs in one process with different limits get their own).
pub fn shared_limiter(config: &ServiceConfig) -> Arc<Limiter> {
    static LIMITERS: OnceLock<Mutex<HashMap<String, Arc<Limiter>>>> = OnceLock::new();
    let key = format!(
        "{}\u{0}{}\u{0}{}\u{0}{}",
        config.name,
        config.protocol(),
        config.backend.url().unwrap_or(""),
        config.transport.max_concurrency
    );
    let mut map = LIMITERS
        .get_or_init(Mutex::default)
        .lock()
        .unwrap_or_else(PoisonError::into_inner);
    map.entry(key)
        .or_insert_with(|| Limiter::new(config.transport.max_concurrency))
        .clone()
}

/// A slot for what an adapter learns about its server once (the models it
/// has, the nodes it offers), shared by every adapter of the same service in
/// this process: keyed by name, address and [`ServiceConfig::identity`], so a
/// run checks once, not once per item, and a changed table checks again.
pub(crate) fn shared_once<T: Send + 'static>(config: &ServiceConfig) -> Arc<Mutex<Option<T>>> {
    type Slots = HashMap<(String, std::any::TypeId), Box<dyn std::any::Any + Send>>;
    static SLOTS: OnceLock<Mutex<Slots>> = OnceLock::new();
    let key = format!(
        "{}\u{0}{}\u{0}{}",
        config.name,
        config.backend.url().unwrap_or(""),
        config.identity()
    );
    let mut slots = SLOTS
        .get_or_init(Mutex::default)
        .lock()
        .unwrap_or_else(PoisonError::into_inner);
    slots
        .entry((key, std::any::TypeId::of::<T>()))
        .or_insert_with(|| Box::new(Arc::new(Mutex::new(None::<T>))))
        .downcast_ref::<Arc<Mutex<Option<T>>>>()
        .expect("slots are keyed by type")
        .clone()
}

/// A network client for `config` sharing the service's process-wide limiter.
fn client(config: &ServiceConfig, url: &str) -> Result<HttpClient, ServiceError> {
    let client = HttpClient::new(
        &config.name,
        url,
        &config.transport,
        config.backend.api_key_env(),
    )?
    .with_limiter(shared_limiter(config));
    Ok(match config.backend.basic_auth_env() {
        Some(var) => client.with_basic_auth(var),
        None => client,
    })
}

/// The diffusion backend of a network protocol (`a1111`, `comfyui`).
///
/// `synthetic` is not built here: it renders the item's own mesh, so the
/// stage constructs it with the item's data. Other protocols are a role error.
pub fn connect_diffusion(config: &ServiceConfig) -> Result<Box<dyn Diffusion>, ServiceError> {
    config.check_role(ServiceRole::Diffusion)?;
    match &config.backend {
        BackendConfig::A1111(c) => Ok(Box::new(A1111::shared(config, c, client(config, &c.url)?))),
        BackendConfig::Comfyui(c) => Ok(Box::new(ComfyUi::shared(
            config,
            c,
            client(config, &c.url)?,
        )?)),
        _ => Err(offline_here(config)),
    }
}

/// The matcher backend of `http` or `command`; `synthetic` is built by the
/// stage from the item's ground truth.
pub fn connect_matcher(config: &ServiceConfig) -> Result<Box<dyn Matcher>, ServiceError> {
    config.check_role(ServiceRole::Matcher)?;
    match &config.backend {
        BackendConfig::Http(c) => Ok(Box::new(HttpMatcher::with_client(
            c,
            client(config, &c.url)?,
        ))),
        BackendConfig::Command(c) => Ok(Box::new(
            CommandMatcher::new(&config.name, c, &config.transport)
                .with_limiter(shared_limiter(config)),
        )),
        _ => Err(offline_here(config)),
    }
}

/// The chat adapter of an `openai-chat` service.
pub fn connect_chat(config: &ServiceConfig) -> Result<OpenAiChat, ServiceError> {
    config.check_role(ServiceRole::Agent)?;
    match &config.backend {
        BackendConfig::OpenaiChat(c) => Ok(OpenAiChat::with_client(c, client(config, &c.url)?)),
        _ => Err(offline_here(config)),
    }
}

fn offline_here(config: &ServiceConfig) -> ServiceError {
    ServiceError::BadRequest {
        service: config.name.clone(),
        what: format!(
            "protocol `{}` is an offline backend that the stage builds from the item's data",
            config.protocol()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn limiters_are_shared_per_service() {
        let a = ServiceConfig::with_protocol("limiter-test-a", "a1111", Path::new(".")).unwrap();
        let b = ServiceConfig::with_protocol("limiter-test-b", "a1111", Path::new(".")).unwrap();
        assert!(Arc::ptr_eq(
            &shared_limiter(&a),
            &shared_limiter(&a.clone())
        ));
        assert!(!Arc::ptr_eq(&shared_limiter(&a), &shared_limiter(&b)));
    }

    #[test]
    fn connecting_checks_the_role() {
        let http = ServiceConfig::with_protocol("m", "http", Path::new(".")).unwrap();
        assert!(connect_matcher(&http).is_ok());
        let err = connect_diffusion(&http).err().unwrap();
        assert_eq!(err.class(), "config", "{err}");
        let synthetic = ServiceConfig::with_protocol("m", "synthetic", Path::new(".")).unwrap();
        assert_eq!(
            connect_matcher(&synthetic).err().unwrap().class(),
            "bad-request"
        );
    }
}
