//! The `http` matcher protocol: one JSON request, one mask back.
//!
//! Matcher (aim-uofa/Matcher) ships no server, so texpro-flow defines this
//! small protocol (documented with an example in `docs/services.md`):
//!
//! `POST {url}/match` with
//! `{"reference_image": PNG, "reference_mask": PNG, "target_image": PNG, "params": {...}}`,
//! every PNG base64-encoded, answered by `{"mask": PNG}`: a mask of the
//! target's size where luma above 127 is inside. Extra answer fields are
//! ignored, so a server may add scores or timings.

use serde_json::{Value, json};

use super::codec::{base64, binary_mask, decode_base64_image, expect_size, gray_png, rgb_png};
use super::config::{HttpMatcherConfig, Transport};
use super::error::ServiceError;
use super::http::HttpClient;
use super::matcher::{MatchRequest, Matcher};

/// The match endpoint, relative to the service URL.
pub const MATCH: &str = "match";

/// A connected `http` matcher.
#[derive(Debug, Clone)]
pub struct HttpMatcher {
    config: HttpMatcherConfig,
    http: HttpClient,
}

impl HttpMatcher {
    /// A client for the table `config` of service `name`.
    pub fn new(
        name: &str,
        config: &HttpMatcherConfig,
        transport: &Transport,
    ) -> Result<Self, ServiceError> {
        let http = HttpClient::new(name, &config.url, transport, config.api_key_env.as_deref())?;
        Ok(Self::with_client(config, http))
    }

    /// An adapter over an existing client (shared limiter, test sleeper).
    pub fn with_client(config: &HttpMatcherConfig, http: HttpClient) -> Self {
        Self {
            config: config.clone(),
            http,
        }
    }

    /// The JSON body of `request`, exactly as sent.
    pub fn request_body(&self, request: &MatchRequest) -> Value {
        json!({
            "reference_image": base64(&rgb_png(&request.reference_image)),
            "reference_mask": base64(&gray_png(&request.reference_mask)),
            "target_image": base64(&rgb_png(&request.target_image)),
            "params": self.config.params,
        })
    }
}

impl Matcher for HttpMatcher {
    fn segment(&self, request: &MatchRequest) -> Result<image::GrayImage, ServiceError> {
        let service = self.http.service();
        request.check(service)?;
        let answer = self.http.post_json(MATCH, &self.request_body(request))?;
        let mask =
            answer
                .get("mask")
                .and_then(Value::as_str)
                .ok_or_else(|| ServiceError::Malformed {
                    service: service.to_string(),
                    endpoint: self.http.endpoint("POST", MATCH),
                    what: "no string `mask` in the answer".into(),
                })?;
        let image = decode_base64_image(service, "`mask`", mask)?;
        let (width, height) = request.target_image.dimensions();
        expect_size(service, "`mask`", &image, width, height)?;
        Ok(binary_mask(&image))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::services::config::{BackendConfig, ServiceConfig};
    use crate::services::loopback::{Fault, decode_b64_png, fake_matcher};
    use image::{GrayImage, Luma, Rgb, RgbImage};
    use std::path::Path;
    use std::sync::Arc;

    fn adapter(url: &str) -> HttpMatcher {
        let text = format!(
            "protocol = \"http\"\nurl = \"{url}\"\nmax_retries = 1\nretry_base_delay_ms = 1\nretry_max_delay_ms = 1\n\
             [params]\npoints = 64"
        );
        let config =
            ServiceConfig::from_table("matcher", &toml::from_str(&text).unwrap(), Path::new("."))
                .unwrap();
        let BackendConfig::Http(m) = &config.backend else {
            unreachable!()
        };
        let http = HttpClient::new("matcher", url, &config.transport, None)
            .unwrap()
            .with_sleeper(Arc::new(|_| {}));
        HttpMatcher::with_client(m, http)
    }

    /// A target whose left half is bright: the fake server's mask is that half.
    fn request() -> MatchRequest {
        MatchRequest {
            reference_image: RgbImage::from_pixel(20, 10, Rgb([240, 240, 240])),
            reference_mask: GrayImage::from_fn(20, 10, |x, _| Luma([if x < 5 { 255 } else { 0 }])),
            target_image: RgbImage::from_fn(20, 10, |x, _| {
                if x < 10 {
                    Rgb([250, 200, 200])
                } else {
                    Rgb([10, 10, 10])
                }
            }),
        }
    }

    #[test]
    fn sends_three_pngs_and_reads_the_mask() {
        let server = fake_matcher();
        let m = adapter(&server.url());
        let mask = m.segment(&request()).unwrap();
        assert_eq!(mask.dimensions(), (20, 10));
        for (x, _, p) in mask.enumerate_pixels() {
            assert_eq!(p.0[0], if x < 10 { 255 } else { 0 });
        }
        let body = server.requests_to("/match")[0].json();
        assert_eq!(
            decode_b64_png(body["reference_image"].as_str().unwrap()).to_rgb8(),
            request().reference_image
        );
        assert_eq!(
            decode_b64_png(body["reference_mask"].as_str().unwrap()).to_luma8(),
            request().reference_mask
        );
        assert_eq!(
            decode_b64_png(body["target_image"].as_str().unwrap()).to_rgb8(),
            request().target_image
        );
        assert_eq!(body["params"]["points"], 64);
    }

    #[test]
    fn bad_answers_and_faults() {
        let server = fake_matcher();
        let m = adapter(&server.url());
        server.inject([Fault::Cue("wrong-size".into())]);
        let err = m.segment(&request()).unwrap_err();
        assert_eq!(
            err.to_string(),
            "service `matcher`: `mask` is 21x10, expected 20x10"
        );
        server.inject([Fault::Cue("no-mask".into())]);
        let err = m.segment(&request()).unwrap_err();
        assert!(err.to_string().contains("no string `mask`"), "{err}");
        server.inject([Fault::Status {
            status: 503,
            retry_after: Some("0".into()),
        }]);
        m.segment(&request()).unwrap();
        server.inject([
            Fault::Stall(std::time::Duration::from_millis(10)),
            Fault::Body {
                status: 200,
                body: "mask".into(),
            },
        ]);
        m.segment(&request()).unwrap();
        let err = m.segment(&request()).unwrap_err();
        assert_eq!(err.class(), "malformed-response", "{err}");
    }

    #[test]
    fn mismatched_example_is_refused_before_sending() {
        let server = fake_matcher();
        let m = adapter(&server.url());
        let mut r = request();
        r.reference_mask = GrayImage::new(19, 10);
        let err = m.segment(&r).unwrap_err();
        assert!(
            err.to_string().contains("20x10 but its mask is 19x10"),
            "{err}"
        );
        assert!(server.requests().is_empty());
    }
}
