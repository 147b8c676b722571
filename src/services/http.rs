//! The shared HTTP client of every network adapter.
//!
//! [`HttpClient`] owns a blocking `reqwest` client (rustls) with the service's
//! connect and request timeouts, the retry loop of [`super::retry`], the
//! service's concurrency [`Limiter`] (one slot per attempt, so a waiting retry
//! does not hold a slot), and the credentials (a bearer key, or HTTP Basic
//! `user:password`) read from the environment at call time. Adapters call
//! [`HttpClient::post_json`], [`HttpClient::get_json`],
//! [`HttpClient::get_bytes`] and [`HttpClient::post_multipart`] and never see
//! retries, keys or transport errors.
//!
//! A request that starts GPU work ([`HttpClient::post_job`]) is retried more
//! carefully: only when nothing reached the server (no connection), or after
//! asking the server whether the first copy arrived; a server error (5xx,
//! such as CUDA out of memory) is retried at most once.
//!
//! The blocking client runs its own runtime thread and must not be used from
//! inside an async context; stages run on plain (rayon) threads.

use std::sync::Arc;
use std::time::{Duration, SystemTime};

use reqwest::Url;
use reqwest::blocking::{Client, RequestBuilder};
use serde_json::Value;

use super::config::Transport;
use super::error::{ServiceError, excerpt, scrub};
use super::limiter::Limiter;
use super::retry::{RetryPolicy, StatusVerdict, classify, retry_after};

/// How the client sleeps between attempts; tests swap in a recorder.
pub type Sleeper = Arc<dyn Fn(Duration) + Send + Sync>;

/// How the client reads an environment variable. The process environment in
/// production; tests pass a map, since changing the real environment of a
/// threaded test binary is unsound (and `unsafe` in edition 2024).
pub type EnvLookup = Arc<dyn Fn(&str) -> Option<String> + Send + Sync>;

/// Where a service's credentials come from: the name of an environment
/// variable, read at call time and never stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Credentials {
    /// `Authorization: Bearer <key>`.
    Bearer(String),
    /// HTTP Basic auth (A1111's `--api-auth`); the variable holds `user:password`.
    Basic(String),
}

/// Asks a server whether a job request whose answer was lost arrived after
/// all; `Some` is the answer the request would have had.
pub type Lookup<'a> = &'a dyn Fn() -> Result<Option<Value>, ServiceError>;

/// A service's connection: base URL, timeouts, retries, limiter, credentials.
#[derive(Clone)]
pub struct HttpClient {
    service: String,
    base: Url,
    client: Client,
    policy: RetryPolicy,
    request_timeout: Duration,
    limiter: Arc<Limiter>,
    credentials: Option<Credentials>,
    sleeper: Sleeper,
    env: EnvLookup,
}

impl std::fmt::Debug for HttpClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HttpClient")
            .field("service", &self.service)
            .field("base", &redacted_url(&self.base))
            .field("policy", &self.policy)
            .field("credentials", &self.credentials)
            .finish_non_exhaustive()
    }
}

/// One part of a `multipart/form-data` body.
#[derive(Debug, Clone)]
pub struct FormPart {
    /// The form field name.
    pub name: String,
    /// A file name, which makes the part a file upload.
    pub filename: Option<String>,
    /// The part's content type (`image/png` for uploads).
    pub content_type: Option<String>,
    /// The content.
    pub data: Vec<u8>,
}

/// A request body, built once and re-sent unchanged by each attempt.
enum Body {
    Empty,
    Json(Vec<u8>),
    Multipart { boundary: String, bytes: Vec<u8> },
}

/// How a request may be repeated.
#[derive(Clone, Copy)]
enum Mode<'a> {
    /// Safe to repeat (reads, uploads, chat completions).
    Plain,
    /// Starts work on the server: repeated only when it cannot have arrived,
    /// or when the lookup (if any) says it did not; 5xx at most once.
    Job(Option<Lookup<'a>>),
}

/// Why one attempt failed, before the retry loop decides what to do.
enum Failure {
    /// `sent` is false when no connection was made, so nothing reached the
    /// server; true when it broke after the request went out.
    Connect {
        detail: String,
        sent: bool,
    },
    Timeout {
        sent: bool,
    },
    Status {
        status: u16,
        verdict: StatusVerdict,
        excerpt: String,
        wait: Option<Duration>,
    },
}

impl HttpClient {
    /// A client for `base_url` with the table's transport settings and a
    /// limiter of its own; use [`Self::with_limiter`] to share one.
    pub fn new(
        service: &str,
        base_url: &str,
        transport: &Transport,
        api_key_env: Option<&str>,
    ) -> Result<Self, ServiceError> {
        let bad = |what: String| ServiceError::BadRequest {
            service: service.to_string(),
            what,
        };
        let base = Url::parse(base_url).map_err(|e| bad(format!("invalid url: {e}")))?;
        let request_timeout = super::retry::seconds(transport.request_timeout_s);
        let mut builder = Client::builder()
            .connect_timeout(super::retry::seconds(transport.connect_timeout_s))
            .timeout(request_timeout)
            .user_agent(concat!("texpro-flow/", env!("CARGO_PKG_VERSION")));
        if is_loopback(&base) {
            // A proxy configured for the internet must not capture local servers.
            builder = builder.no_proxy();
        }
        let client = builder
            .build()
            .map_err(|e| bad(format!("cannot build the http client: {}", error_chain(&e))))?;
        Ok(Self {
            service: service.to_string(),
            base,
            client,
            policy: RetryPolicy::from_transport(transport),
            request_timeout,
            limiter: Limiter::new(transport.max_concurrency),
            credentials: api_key_env
                .filter(|v| !v.is_empty())
                .map(|v| Credentials::Bearer(v.to_string())),
            sleeper: Arc::new(std::thread::sleep),
            env: Arc::new(|var| std::env::var(var).ok()),
        })
    }

    /// Shares `limiter` with other clients of the same service.
    pub fn with_limiter(mut self, limiter: Arc<Limiter>) -> Self {
        self.limiter = limiter;
        self
    }

    /// Replaces how the client waits between attempts (tests record instead).
    pub fn with_sleeper(mut self, sleeper: Sleeper) -> Self {
        self.sleeper = sleeper;
        self
    }

    /// Sends HTTP Basic credentials from the variable `var` (`user:password`)
    /// instead of any bearer key.
    pub fn with_basic_auth(mut self, var: &str) -> Self {
        self.credentials = Some(Credentials::Basic(var.to_string()));
        self
    }

    /// Replaces where the API key variable is looked up (tests use a map).
    pub fn with_env(mut self, env: EnvLookup) -> Self {
        self.env = env;
        self
    }

    /// Waits `duration` the way retries do (adapters that poll use it, so
    /// tests can record instead of sleeping).
    pub fn pause(&self, duration: Duration) {
        (self.sleeper)(duration);
    }

    /// The service's name, for adapters' own errors.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The limiter bounding this client's calls.
    pub fn limiter(&self) -> &Arc<Limiter> {
        &self.limiter
    }

    /// The endpoint `path` (relative to the base URL) as errors show it.
    pub fn endpoint(&self, method: &str, path: &str) -> String {
        match self.url(path, &[]) {
            Ok(url) => format!("{method} {}", redacted_url(&url)),
            Err(_) => format!("{method} {path}"),
        }
    }

    /// `POST` a JSON body and parse a JSON answer.
    pub fn post_json(&self, path: &str, body: &Value) -> Result<Value, ServiceError> {
        let bytes = serde_json::to_vec(body).map_err(|e| ServiceError::BadRequest {
            service: self.service.clone(),
            what: format!("cannot encode the request body: {e}"),
        })?;
        let reply = self.send("POST", path, &[], Body::Json(bytes), Mode::Plain)?;
        self.parse_json("POST", path, &reply)
    }

    /// `POST` a JSON body that starts work on the server (a generation or a
    /// queued job) and parse a JSON answer. A failure after the request went
    /// out (a timeout, a broken connection, an answer cut off) is retried only
    /// when `lookup` is given and finds no trace of the first copy; without
    /// one it fails with [`ServiceError::NotResent`]. A 5xx is retried at
    /// most once (after the lookup, when there is one).
    pub fn post_job(
        &self,
        path: &str,
        body: &Value,
        lookup: Option<Lookup<'_>>,
    ) -> Result<Value, ServiceError> {
        let bytes = serde_json::to_vec(body).map_err(|e| ServiceError::BadRequest {
            service: self.service.clone(),
            what: format!("cannot encode the request body: {e}"),
        })?;
        let reply = self.send("POST", path, &[], Body::Json(bytes), Mode::Job(lookup))?;
        self.parse_json("POST", path, &reply)
    }

    /// `GET` a JSON document.
    pub fn get_json(&self, path: &str) -> Result<Value, ServiceError> {
        self.get_json_query(path, &[])
    }

    /// `GET` a JSON document, with query parameters (encoded here).
    pub fn get_json_query(
        &self,
        path: &str,
        query: &[(&str, &str)],
    ) -> Result<Value, ServiceError> {
        let reply = self.send("GET", path, query, Body::Empty, Mode::Plain)?;
        self.parse_json("GET", path, &reply)
    }

    /// `GET` raw bytes, with query parameters (encoded here).
    pub fn get_bytes(&self, path: &str, query: &[(&str, &str)]) -> Result<Vec<u8>, ServiceError> {
        self.send("GET", path, query, Body::Empty, Mode::Plain)
    }

    /// `POST` a `multipart/form-data` body and parse a JSON answer.
    pub fn post_multipart(&self, path: &str, parts: &[FormPart]) -> Result<Value, ServiceError> {
        let (boundary, bytes) = encode_multipart(parts);
        let reply = self.send(
            "POST",
            path,
            &[],
            Body::Multipart { boundary, bytes },
            Mode::Plain,
        )?;
        self.parse_json("POST", path, &reply)
    }

    fn parse_json(&self, method: &str, path: &str, body: &[u8]) -> Result<Value, ServiceError> {
        serde_json::from_slice(body).map_err(|e| ServiceError::Malformed {
            service: self.service.clone(),
            endpoint: self.endpoint(method, path),
            what: format!("body is not JSON ({e}): {}", excerpt(body, &[])),
        })
    }

    fn url(&self, path: &str, query: &[(&str, &str)]) -> Result<Url, url_error::Invalid> {
        let joined = format!(
            "{}/{}",
            self.base.as_str().trim_end_matches('/'),
            path.trim_start_matches('/')
        );
        let mut url = Url::parse(&joined).map_err(|_| url_error::Invalid)?;
        if !query.is_empty() {
            url.query_pairs_mut().extend_pairs(query);
        }
        Ok(url)
    }

    /// The retry loop: attempts until success, a permanent failure, or the bound.
    fn send(
        &self,
        method: &str,
        path: &str,
        query: &[(&str, &str)],
        body: Body,
        mode: Mode<'_>,
    ) -> Result<Vec<u8>, ServiceError> {
        let endpoint = self.endpoint(method, path);
        let url = self
            .url(path, query)
            .map_err(|_| ServiceError::BadRequest {
                service: self.service.clone(),
                what: format!("`{path}` does not form a url with the service's base"),
            })?;
        let auth = self.authorization()?;
        let secrets: Vec<&str> = auth.iter().flat_map(|a| a.secrets()).collect();
        let mut backoff = self.policy.backoff();
        let mut attempts = 0u32;
        let mut server_errors = 0u32;
        loop {
            attempts += 1;
            let failure = {
                let _permit = self.limiter.acquire();
                match self.attempt(method, &url, &body, auth.as_ref(), &secrets) {
                    Ok(bytes) => return Ok(bytes),
                    Err(failure) => failure,
                }
            };
            let server_error = matches!(&failure, Failure::Status { status, .. } if *status >= 500);
            server_errors += u32::from(server_error);
            let retryable = match (&failure, mode) {
                (Failure::Connect { sent, .. } | Failure::Timeout { sent }, Mode::Job(lookup)) => {
                    if *sent && lookup.is_none() {
                        return Err(self.not_resent(failure, &endpoint));
                    }
                    true
                }
                (Failure::Connect { .. } | Failure::Timeout { .. }, Mode::Plain) => true,
                (Failure::Status { verdict, .. }, Mode::Job(_)) if server_error => {
                    *verdict == StatusVerdict::Transient && server_errors <= 1
                }
                (Failure::Status { verdict, .. }, _) => *verdict == StatusVerdict::Transient,
            };
            // Before sending a job again, ask whether the first copy arrived.
            let ambiguous = server_error
                || matches!(
                    failure,
                    Failure::Connect { sent: true, .. } | Failure::Timeout { sent: true }
                );
            if let (true, true, Mode::Job(Some(lookup))) = (retryable, ambiguous, mode)
                && let Some(found) = lookup()?
            {
                tracing::warn!(
                    service = %self.service,
                    %endpoint,
                    "the answer was lost but the server has the job; not sent again: {}",
                    self.describe(&failure),
                );
                return serde_json::to_vec(&found).map_err(|e| ServiceError::Malformed {
                    service: self.service.clone(),
                    endpoint: endpoint.clone(),
                    what: format!("cannot re-encode the job found by the lookup: {e}"),
                });
            }
            let delay = if retryable { backoff.next() } else { None };
            let Some(delay) = delay else {
                let retried = retryable || attempts > 1;
                return Err(self.give_up(failure, &endpoint, attempts, retried));
            };
            let delay = match &failure {
                Failure::Status {
                    wait: Some(wait), ..
                } => {
                    if *wait > self.policy.max_retry_after {
                        return Err(ServiceError::RetryAfterTooLong {
                            service: self.service.clone(),
                            endpoint,
                            wait_s: wait.as_secs_f64(),
                            max_s: self.policy.max_retry_after.as_secs_f64(),
                        });
                    }
                    *wait
                }
                _ => delay,
            };
            tracing::warn!(
                service = %self.service,
                %endpoint,
                attempt = attempts,
                delay_ms = delay.as_millis() as u64,
                "transient failure, retrying: {}",
                self.describe(&failure),
            );
            (self.sleeper)(delay);
        }
    }

    fn attempt(
        &self,
        method: &str,
        url: &Url,
        body: &Body,
        auth: Option<&Authorization>,
        secrets: &[&str],
    ) -> Result<Vec<u8>, Failure> {
        let mut request: RequestBuilder = match method {
            "POST" => self.client.post(url.clone()),
            _ => self.client.get(url.clone()),
        };
        match auth {
            Some(Authorization::Bearer(key)) => request = request.bearer_auth(key),
            Some(Authorization::Basic { user, password, .. }) => {
                request = request.basic_auth(user, Some(password));
            }
            None => {}
        }
        request = match body {
            Body::Empty => request,
            Body::Json(bytes) => request
                .header(reqwest::header::CONTENT_TYPE, "application/json")
                .body(bytes.clone()),
            Body::Multipart { boundary, bytes } => request
                .header(
                    reqwest::header::CONTENT_TYPE,
                    format!("multipart/form-data; boundary={boundary}"),
                )
                .body(bytes.clone()),
        };
        // A connect error means no connection was made, so nothing was sent;
        // anything later may have reached the server.
        let transport = |e: reqwest::Error, sent: bool| {
            let sent = sent || !e.is_connect();
            if e.is_timeout() {
                Failure::Timeout { sent }
            } else {
                Failure::Connect {
                    detail: scrub(&error_chain(&e), secrets),
                    sent,
                }
            }
        };
        let response = request.send().map_err(|e| transport(e, false))?;
        let status = response.status().as_u16();
        let headers = response.headers().clone();
        // A body cut off mid-way is a broken connection, retried like one.
        let bytes = response.bytes().map_err(|e| transport(e, true))?.to_vec();
        match classify(status, &headers, &bytes) {
            StatusVerdict::Success => Ok(bytes),
            verdict => Err(Failure::Status {
                status,
                verdict,
                excerpt: excerpt(&bytes, secrets),
                wait: retry_after(&headers, SystemTime::now()),
            }),
        }
    }

    fn give_up(
        &self,
        failure: Failure,
        endpoint: &str,
        attempts: u32,
        retried: bool,
    ) -> ServiceError {
        let service = self.service.clone();
        let endpoint = endpoint.to_string();
        match failure {
            Failure::Connect { detail, .. } => ServiceError::Connect {
                service,
                endpoint,
                attempts,
                detail,
            },
            Failure::Timeout { .. } => ServiceError::Timeout {
                service,
                endpoint,
                attempts,
                timeout_s: self.request_timeout.as_secs_f64(),
            },
            Failure::Status {
                verdict: StatusVerdict::Quota,
                excerpt,
                ..
            } => ServiceError::QuotaExhausted {
                service,
                endpoint,
                excerpt,
            },
            Failure::Status {
                status, excerpt, ..
            } => ServiceError::Status {
                service,
                endpoint,
                status,
                attempts,
                retried,
                excerpt,
            },
        }
    }

    /// The error of a job request that reached the server and will not be
    /// sent again.
    fn not_resent(&self, failure: Failure, endpoint: &str) -> ServiceError {
        let timeout_s = self.request_timeout.as_secs_f64();
        let (what, hint) = match failure {
            Failure::Timeout { .. } => (
                format!("gave no answer within {timeout_s} s"),
                "; raise `request_timeout_s` if generations take longer".to_string(),
            ),
            other => (
                format!("lost the connection ({})", self.describe(&other)),
                String::new(),
            ),
        };
        ServiceError::NotResent {
            service: self.service.clone(),
            endpoint: endpoint.to_string(),
            what,
            hint,
        }
    }

    fn describe(&self, failure: &Failure) -> String {
        match failure {
            Failure::Connect { detail, .. } => detail.clone(),
            Failure::Timeout { .. } => format!("no answer within {:?}", self.request_timeout),
            Failure::Status {
                status, excerpt, ..
            } => format!("http {status}: {excerpt}"),
        }
    }

    /// The credentials, read from the environment now so a rotated key takes
    /// effect without a restart.
    fn authorization(&self) -> Result<Option<Authorization>, ServiceError> {
        let (var, field) = match &self.credentials {
            None => return Ok(None),
            Some(Credentials::Bearer(var)) => (var, "api_key_env"),
            Some(Credentials::Basic(var)) => (var, "basic_auth_env"),
        };
        let missing = |what: &str| ServiceError::MissingApiKey {
            service: self.service.clone(),
            var: var.clone(),
            field,
            what: what.to_string(),
        };
        let value = match (self.env)(var) {
            Some(value) if !value.trim().is_empty() => value.trim().to_string(),
            _ => return Err(missing("is not set")),
        };
        Ok(Some(match &self.credentials {
            Some(Credentials::Basic(_)) => {
                let (user, password) = value
                    .split_once(':')
                    .filter(|(user, _)| !user.is_empty())
                    .ok_or_else(|| {
                    missing("must hold `user:password`, as given to `--api-auth`")
                })?;
                use base64::Engine as _;
                let token = base64::engine::general_purpose::STANDARD.encode(&value);
                Authorization::Basic {
                    user: user.to_string(),
                    password: password.to_string(),
                    token,
                }
            }
            _ => Authorization::Bearer(value),
        }))
    }
}

/// Credentials as read for one call; never stored beyond it.
enum Authorization {
    Bearer(String),
    Basic {
        user: String,
        password: String,
        /// `user:password` in base64, as the header carries it.
        token: String,
    },
}

impl Authorization {
    /// What must never appear in an error: the key, or the password and the
    /// header's token.
    fn secrets(&self) -> Vec<&str> {
        match self {
            Self::Bearer(key) => vec![key.as_str()],
            Self::Basic {
                password, token, ..
            } => vec![password.as_str(), token.as_str()],
        }
    }
}

/// Keeps `Url` parse failures out of the public error type (the message would
/// echo the URL).
mod url_error {
    pub struct Invalid;
}

/// The URL without credentials or query, for messages.
fn redacted_url(url: &Url) -> String {
    let mut shown = url.clone();
    let _ = shown.set_username("");
    let _ = shown.set_password(None);
    shown.set_query(None);
    shown.set_fragment(None);
    shown.to_string()
}

fn is_loopback(url: &Url) -> bool {
    match url.host_str() {
        Some("localhost") => true,
        Some(host) => host
            .trim_start_matches('[')
            .trim_end_matches(']')
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback()),
        None => false,
    }
}

/// A transport error and its causes on one line, without the URL (which
/// `reqwest` would include, credentials and all).
fn error_chain(error: &reqwest::Error) -> String {
    use std::error::Error as _;
    let mut text = error.to_string();
    if let Some(url) = error.url() {
        text = text.replace(&format!(" for url ({url})"), "");
        text = text.replace(url.as_str(), "");
    }
    let mut source = error.source();
    while let Some(cause) = source {
        text.push_str(": ");
        text.push_str(&cause.to_string());
        source = cause.source();
    }
    text
}

/// Encodes form parts with a boundary derived from their content, so it cannot
/// occur inside them (and the body is reproducible).
fn encode_multipart(parts: &[FormPart]) -> (String, Vec<u8>) {
    let mut hasher_input = Vec::new();
    for part in parts {
        hasher_input.extend_from_slice(part.name.as_bytes());
        hasher_input.extend_from_slice(&part.data);
    }
    let boundary = format!("texpro-{}", &crate::util::sha256_hex(&hasher_input)[..32]);
    let mut body = Vec::new();
    for part in parts {
        body.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        let mut disposition = format!("Content-Disposition: form-data; name=\"{}\"", part.name);
        if let Some(filename) = &part.filename {
            disposition.push_str(&format!("; filename=\"{filename}\""));
        }
        body.extend_from_slice(disposition.as_bytes());
        body.extend_from_slice(b"\r\n");
        if let Some(content_type) = &part.content_type {
            body.extend_from_slice(format!("Content-Type: {content_type}\r\n").as_bytes());
        }
        body.extend_from_slice(b"\r\n");
        body.extend_from_slice(&part.data);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (boundary, body)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::services::loopback::{Fault, Loopback, Reply};
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicUsize, Ordering};

    pub(crate) fn fast_transport() -> Transport {
        Transport {
            max_concurrency: 8,
            connect_timeout_s: 2.0,
            request_timeout_s: 2.0,
            max_retries: 3,
            retry_base_delay_ms: 1,
            retry_max_delay_ms: 4,
            max_retry_after_s: 5.0,
        }
    }

    /// A client whose sleeps are recorded, not slept.
    fn client(server: &Loopback, transport: &Transport) -> (HttpClient, Arc<Mutex<Vec<Duration>>>) {
        let slept = Arc::new(Mutex::new(Vec::new()));
        let record = slept.clone();
        let client = HttpClient::new("svc", &server.url(), transport, None)
            .unwrap()
            .with_sleeper(Arc::new(move |d| record.lock().unwrap().push(d)));
        (client, slept)
    }

    /// An echo server whose next answer stalls for `stall_ms`, and a client
    /// that gives up after `timeout_s`.
    fn stalled(
        stall_ms: u64,
        timeout_s: f64,
    ) -> (Loopback, HttpClient, Arc<Mutex<Vec<Duration>>>, Transport) {
        let server = echo();
        server.inject([Fault::Stall(Duration::from_millis(stall_ms))]);
        let transport = Transport {
            request_timeout_s: timeout_s,
            ..fast_transport()
        };
        let (client, slept) = client(&server, &transport);
        (server, client, slept, transport)
    }

    /// A client of a port nobody listens on (a listener bound, then
    /// dropped), counting its sleeps.
    fn refused_client() -> (HttpClient, Arc<AtomicUsize>) {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let slept = Arc::new(AtomicUsize::new(0));
        let count = slept.clone();
        let client = HttpClient::new(
            "svc",
            &format!("http://127.0.0.1:{port}"),
            &fast_transport(),
            None,
        )
        .unwrap()
        .with_sleeper(Arc::new(move |_| {
            count.fetch_add(1, Ordering::SeqCst);
        }));
        (client, slept)
    }

    fn echo() -> Loopback {
        Loopback::start(|req| {
            Reply::json(
                200,
                &serde_json::json!({"path": req.path, "n": req.body.len()}),
            )
        })
    }

    #[test]
    fn transient_statuses_are_retried_then_succeed() {
        let server = echo();
        server.inject([
            Fault::Status {
                status: 500,
                retry_after: None,
            },
            Fault::Status {
                status: 503,
                retry_after: None,
            },
            Fault::Status {
                status: 408,
                retry_after: None,
            },
        ]);
        let (client, slept) = client(&server, &fast_transport());
        let value = client
            .post_json("/x", &serde_json::json!({"a": 1}))
            .unwrap();
        assert_eq!(value["path"], "/x");
        assert_eq!(server.requests().len(), 4);
        assert_eq!(slept.lock().unwrap().len(), 3);
    }

    #[test]
    fn retry_after_replaces_the_backoff() {
        let server = echo();
        server.inject([
            Fault::Status {
                status: 429,
                retry_after: Some("2".into()),
            },
            Fault::RetryAfterMs {
                status: 503,
                ms: 1500,
            },
        ]);
        let (client, slept) = client(&server, &fast_transport());
        client.get_json("/y").unwrap();
        assert_eq!(
            *slept.lock().unwrap(),
            vec![Duration::from_secs(2), Duration::from_millis(1500)]
        );
    }

    #[test]
    fn retries_stop_at_the_bound_with_a_clear_error() {
        let server = echo();
        server.inject(std::iter::repeat_n(
            Fault::Status {
                status: 502,
                retry_after: None,
            },
            10,
        ));
        let (client, slept) = client(&server, &fast_transport());
        let err = client.get_json("/z").unwrap_err();
        assert_eq!(server.requests().len(), 4, "1 attempt + max_retries 3");
        assert_eq!(slept.lock().unwrap().len(), 3);
        let text = err.to_string();
        assert!(text.contains("service `svc`"), "{text}");
        assert!(text.contains("http 502 after 4 attempt(s)"), "{text}");
        assert!(text.contains("/z"), "{text}");
        assert!(text.contains("injected 502"), "the body excerpt: {text}");
    }

    #[test]
    fn permanent_statuses_and_quota_are_not_retried() {
        for (status, body, class) in [
            (400, "{\"error\":\"bad field\"}", "http-status"),
            (401, "{\"error\":\"no key\"}", "http-status"),
            (404, "not here", "http-status"),
            (
                429,
                "{\"error\":{\"type\":\"insufficient_quota\",\"code\":\"insufficient_quota\"}}",
                "quota",
            ),
        ] {
            let server = echo();
            server.inject([Fault::Body {
                status,
                body: body.into(),
            }]);
            let (client, slept) = client(&server, &fast_transport());
            let err = client.get_json("/p").unwrap_err();
            assert_eq!(server.requests().len(), 1, "{status}");
            assert!(slept.lock().unwrap().is_empty());
            assert_eq!(err.class(), class, "{status}: {err}");
            if class == "http-status" {
                assert!(err.to_string().contains("(not retried)"), "{err}");
            }
        }
    }

    #[test]
    fn a_retry_after_beyond_the_limit_fails_at_once() {
        let server = echo();
        server.inject([Fault::Status {
            status: 429,
            retry_after: Some("3600".into()),
        }]);
        let (client, slept) = client(&server, &fast_transport());
        let err = client.get_json("/q").unwrap_err();
        assert_eq!(err.class(), "rate-limited", "{err}");
        assert!(err.to_string().contains("3600.0 s"), "{err}");
        assert!(slept.lock().unwrap().is_empty());
    }

    #[test]
    fn a_stalled_server_times_out_then_recovers() {
        let (server, client, _, transport) = stalled(900, 0.25);
        client.get_json("/s").unwrap();
        assert_eq!(server.requests().len(), 2);

        server.inject([
            Fault::Stall(Duration::from_millis(900)),
            Fault::Stall(Duration::from_millis(900)),
        ]);
        let transport = Transport {
            max_retries: 1,
            ..transport
        };
        let (client, _) = self::client(&server, &transport);
        let err = client.get_json("/s").unwrap_err();
        assert_eq!(err.class(), "timeout", "{err}");
        assert!(err.to_string().contains("2 attempt(s)"), "{err}");
    }

    #[test]
    fn a_truncated_body_is_retried_and_garbage_is_malformed() {
        let server = echo();
        server.inject([Fault::Truncated]);
        let (client, _) = client(&server, &fast_transport());
        client.get_json("/t").unwrap();
        assert_eq!(server.requests().len(), 2);

        server.inject([Fault::Body {
            status: 200,
            body: "<html>oops</html>".into(),
        }]);
        let err = client.get_json("/t").unwrap_err();
        assert_eq!(err.class(), "malformed-response", "{err}");
        assert!(err.to_string().contains("<html>oops</html>"), "{err}");
        assert_eq!(
            server.requests().len(),
            3,
            "a 200 with a bad body is not retried"
        );
    }

    #[test]
    fn connection_refused_is_retried_to_the_bound() {
        let (client, slept) = refused_client();
        let err = client.get_json("/").unwrap_err();
        assert_eq!(err.class(), "connect", "{err}");
        assert!(err.to_string().contains("4 attempt(s)"), "{err}");
        assert_eq!(slept.load(Ordering::SeqCst), 3);
    }

    #[test]
    fn the_key_comes_from_the_environment_and_never_shows() {
        let var = "TEXPRO_TEST_HTTP_KEY_7F3A";
        let secret = "sk-test-0123456789abcdef";
        let server = Loopback::start(move |req| {
            // A careless server that echoes the credentials it got.
            let auth = req.header("authorization").unwrap_or_default();
            Reply::text(401, &format!("invalid key {auth}; key was {secret}"))
        });
        let transport = fast_transport();
        let client = HttpClient::new("svc", &server.url(), &transport, Some(var)).unwrap();
        let err = client.get_json("/k").unwrap_err();
        assert_eq!(err.class(), "missing-api-key");
        assert!(err.to_string().contains(var));
        assert!(
            server.requests().is_empty(),
            "nothing is sent without the key"
        );

        let client = client.with_env(Arc::new(move |v| (v == var).then(|| secret.to_string())));
        let err = client.get_json("/k").unwrap_err();
        let sent = server.requests();
        assert_eq!(
            sent[0].header("authorization").as_deref(),
            Some(&*format!("Bearer {secret}"))
        );
        let shown = format!("{err} {err:?} {client:?}");
        assert!(!shown.contains(secret), "{shown}");
        assert!(!shown.contains("0123456789abcdef"), "{shown}");
    }

    #[test]
    fn concurrency_is_bounded_across_threads() {
        let current = Arc::new(AtomicUsize::new(0));
        let peak = Arc::new(AtomicUsize::new(0));
        let (c, p) = (current.clone(), peak.clone());
        let server = Loopback::start(move |_| {
            let now = c.fetch_add(1, Ordering::SeqCst) + 1;
            p.fetch_max(now, Ordering::SeqCst);
            std::thread::sleep(Duration::from_millis(40));
            c.fetch_sub(1, Ordering::SeqCst);
            Reply::json(200, &serde_json::json!({}))
        });
        let transport = Transport {
            max_concurrency: 2,
            ..fast_transport()
        };
        let (client, _) = client(&server, &transport);
        std::thread::scope(|s| {
            for _ in 0..8 {
                let client = client.clone();
                s.spawn(move || client.get_json("/c").unwrap());
            }
        });
        assert_eq!(server.requests().len(), 8);
        let peak = peak.load(Ordering::SeqCst);
        assert!((1..=2).contains(&peak), "peak {peak}");
    }

    #[test]
    fn basic_credentials_come_from_the_environment_and_never_show() {
        let var = "TEXPRO_TEST_A1111_AUTH";
        let server = Loopback::start(|req| {
            // Echoes the header and the decoded password, as careless servers do.
            let auth = req.header("authorization").unwrap_or_default();
            Reply::text(
                401,
                &format!("Incorrect username or password: {auth} (hunter2-pw)"),
            )
        });
        let env = |value: &'static str| -> EnvLookup {
            Arc::new(move |v| (v == var).then(|| value.to_string()))
        };
        let client = HttpClient::new("svc", &server.url(), &fast_transport(), None)
            .unwrap()
            .with_basic_auth(var);
        let err = client.get_json("/a").unwrap_err();
        assert_eq!(err.class(), "missing-api-key");
        assert!(err.to_string().contains("`basic_auth_env`"), "{err}");
        let err = client
            .clone()
            .with_env(env("no-colon"))
            .get_json("/a")
            .unwrap_err();
        assert!(
            err.to_string().contains("must hold `user:password`"),
            "{err}"
        );
        assert!(server.requests().is_empty(), "nothing is sent without them");

        let client = client.with_env(env("texpro:hunter2-pw"));
        let err = client.get_json("/a").unwrap_err();
        let sent = server.requests();
        // base64("texpro:hunter2-pw")
        assert_eq!(
            sent[0].header("authorization").as_deref(),
            Some("Basic dGV4cHJvOmh1bnRlcjItcHc=")
        );
        let shown = format!("{err} {err:?} {client:?}");
        assert!(!shown.contains("hunter2-pw"), "{shown}");
        assert!(!shown.contains("dGV4cHJvOmh1bnRlcjItcHc"), "{shown}");
        assert!(shown.contains("Basic [redacted]"), "{shown}");
    }

    #[test]
    fn a_job_that_timed_out_after_sending_is_not_sent_again() {
        let (server, client, slept, _) = stalled(800, 0.2);
        let err = client
            .post_job("/sdapi/v1/txt2img", &serde_json::json!({"a": 1}), None)
            .unwrap_err();
        assert_eq!(err.class(), "not-resent", "{err}");
        let text = err.to_string();
        assert!(text.contains("gave no answer within 0.2 s"), "{text}");
        assert!(text.contains("not sent again"), "{text}");
        assert!(text.contains("raise `request_timeout_s`"), "{text}");
        assert_eq!(server.requests().len(), 1, "sent once, not 1 + max_retries");
        assert!(slept.lock().unwrap().is_empty());

        // An answer cut off after the request went out: the same.
        server.inject([Fault::Truncated]);
        let err = client
            .post_job("/sdapi/v1/txt2img", &serde_json::json!({"a": 1}), None)
            .unwrap_err();
        assert_eq!(err.class(), "not-resent", "{err}");
        assert!(err.to_string().contains("lost the connection"), "{err}");
        assert_eq!(server.requests().len(), 2);
    }

    #[test]
    fn a_job_is_retried_when_nothing_was_sent_and_5xx_at_most_once() {
        let (client, _) = refused_client();
        let err = client
            .post_job("/x", &serde_json::json!({}), None)
            .unwrap_err();
        assert_eq!(err.class(), "connect", "refused: nothing was sent: {err}");
        assert!(err.to_string().contains("4 attempt(s)"), "{err}");

        let server = echo();
        server.inject(std::iter::repeat_n(
            Fault::Status {
                status: 500,
                retry_after: None,
            },
            2,
        ));
        let (client, _) = self::client(&server, &fast_transport());
        let err = client
            .post_job("/x", &serde_json::json!({}), None)
            .unwrap_err();
        assert!(
            err.to_string().contains("http 500 after 2 attempt(s)"),
            "{err}"
        );
        assert_eq!(server.requests().len(), 2, "one retry of a server error");
        // A 429 is not work done: the usual bound applies.
        server.inject(std::iter::repeat_n(
            Fault::Status {
                status: 429,
                retry_after: Some("0".into()),
            },
            2,
        ));
        client.post_job("/x", &serde_json::json!({}), None).unwrap();
        assert_eq!(server.requests().len(), 2 + 3);
    }

    #[test]
    fn a_lost_job_is_looked_up_before_it_is_sent_again() {
        let (server, client, _, _) = stalled(800, 0.2);
        let lookups = AtomicUsize::new(0);
        let found = || {
            lookups.fetch_add(1, Ordering::SeqCst);
            Ok(Some(serde_json::json!({"prompt_id": "p-1"})))
        };
        let answer = client
            .post_job("/prompt", &serde_json::json!({}), Some(&found))
            .unwrap();
        assert_eq!(answer["prompt_id"], "p-1");
        assert_eq!(server.requests().len(), 1, "found, so not queued again");
        assert_eq!(lookups.load(Ordering::SeqCst), 1);

        server.inject([Fault::Truncated]);
        let absent = || Ok(None);
        let answer = client
            .post_job("/prompt", &serde_json::json!({}), Some(&absent))
            .unwrap();
        assert_eq!(answer["path"], "/prompt", "not found, so sent again");
        assert_eq!(server.requests().len(), 3);
    }

    #[test]
    fn multipart_bodies_are_well_formed() {
        let parts = [
            FormPart {
                name: "image".into(),
                filename: Some("a.png".into()),
                content_type: Some("image/png".into()),
                data: vec![0, 1, 2, 255],
            },
            FormPart {
                name: "overwrite".into(),
                filename: None,
                content_type: None,
                data: b"true".to_vec(),
            },
        ];
        let (boundary, body) = encode_multipart(&parts);
        let decoded = crate::services::loopback::parse_multipart(&body, &boundary);
        assert_eq!(decoded.len(), 2);
        assert_eq!(decoded[0].0, "image");
        assert_eq!(decoded[0].1.as_deref(), Some("a.png"));
        assert_eq!(decoded[0].2, vec![0, 1, 2, 255]);
        assert_eq!(decoded[1].0, "overwrite");
        assert_eq!(decoded[1].2, b"true");
    }
}
