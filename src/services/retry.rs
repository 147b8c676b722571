//! When to retry a failed request, and how long to wait first.
//!
//! Transient failures (connection errors, timeouts, 408, 409, 429 and 5xx) are
//! retried up to `max_retries` times with exponential backoff and jitter
//! (`backon`'s schedule), so parallel items that failed together do not retry
//! together. A server's own hint (`retry-after-ms`, then `Retry-After` in
//! seconds or as an HTTP date) replaces the backoff delay. Failures that
//! waiting cannot fix (400, 401, 403, 404, a 429 for an exhausted quota) are
//! never retried. OpenAI's `x-should-retry` header, when present, overrides
//! the status rule either way.

use std::time::{Duration, SystemTime};

use backon::{BackoffBuilder, ExponentialBuilder};
use reqwest::header::HeaderMap;

use super::config::Transport;

/// The retry schedule of one service.
#[derive(Debug, Clone, PartialEq)]
pub struct RetryPolicy {
    /// Retries after the first attempt.
    pub max_retries: u32,
    /// The first backoff delay; it doubles per retry.
    pub base_delay: Duration,
    /// The largest backoff delay before jitter.
    pub max_delay: Duration,
    /// The longest server-requested wait that is honoured.
    pub max_retry_after: Duration,
}

impl RetryPolicy {
    /// The policy a service table configures.
    pub fn from_transport(t: &Transport) -> Self {
        Self {
            max_retries: t.max_retries,
            base_delay: Duration::from_millis(t.retry_base_delay_ms),
            max_delay: Duration::from_millis(t.retry_max_delay_ms),
            max_retry_after: seconds(t.max_retry_after_s),
        }
    }

    /// The backoff delays, one per allowed retry.
    pub fn backoff(&self) -> impl Iterator<Item = Duration> + use<> {
        ExponentialBuilder::default()
            .with_min_delay(self.base_delay)
            .with_max_delay(self.max_delay)
            .with_max_times(self.max_retries as usize)
            .with_jitter()
            .build()
    }
}

/// A non-negative number of seconds as a [`Duration`], saturating: a server
/// may send `Retry-After: 1e300`, and `Duration::from_secs_f64` panics on
/// what does not fit. A wait that long is longer than any honoured one.
pub fn seconds(value: f64) -> Duration {
    Duration::try_from_secs_f64(value).unwrap_or(Duration::MAX)
}

/// What a status code says about trying again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatusVerdict {
    /// 2xx.
    Success,
    /// Worth retrying after a wait.
    Transient,
    /// The account's quota is spent; retrying cannot help.
    Quota,
    /// The request itself is wrong, or the server refuses it for good.
    Permanent,
}

/// Classifies a non-informational response.
pub fn classify(status: u16, headers: &HeaderMap, body: &[u8]) -> StatusVerdict {
    if (200..300).contains(&status) {
        return StatusVerdict::Success;
    }
    if status == 429 && mentions_quota(body) {
        return StatusVerdict::Quota;
    }
    match header_str(headers, "x-should-retry") {
        Some("true") => return StatusVerdict::Transient,
        Some("false") => return StatusVerdict::Permanent,
        _ => {}
    }
    if matches!(status, 408 | 409 | 429) || (500..600).contains(&status) {
        StatusVerdict::Transient
    } else {
        StatusVerdict::Permanent
    }
}

/// OpenAI marks a spent quota with `insufficient_quota` as the error's code or
/// type; other servers that copy the API copy the marker.
fn mentions_quota(body: &[u8]) -> bool {
    body.windows(b"insufficient_quota".len())
        .any(|w| w == b"insufficient_quota")
}

/// The wait the server asked for, if any: `retry-after-ms` (milliseconds,
/// OpenAI's), then `Retry-After` as seconds or as an HTTP date.
pub fn retry_after(headers: &HeaderMap, now: SystemTime) -> Option<Duration> {
    if let Some(ms) = header_str(headers, "retry-after-ms").and_then(|v| v.parse::<f64>().ok())
        && ms.is_finite()
        && ms >= 0.0
    {
        return Some(seconds(ms / 1000.0));
    }
    let value = header_str(headers, "retry-after")?;
    if let Ok(secs) = value.parse::<f64>() {
        return (secs.is_finite() && secs >= 0.0).then(|| seconds(secs));
    }
    let date = httpdate::parse_http_date(value).ok()?;
    // A date in the past means "now".
    Some(date.duration_since(now).unwrap_or(Duration::ZERO))
}

fn header_str<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    headers
        .get(name)
        .and_then(|v| v.to_str().ok())
        .map(str::trim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use reqwest::header::{HeaderName, HeaderValue};

    fn headers(pairs: &[(&str, &str)]) -> HeaderMap {
        let mut map = HeaderMap::new();
        for (k, v) in pairs {
            map.insert(
                HeaderName::from_bytes(k.as_bytes()).unwrap(),
                HeaderValue::from_str(v).unwrap(),
            );
        }
        map
    }

    #[test]
    fn statuses_are_classified_as_documented() {
        let none = HeaderMap::new();
        for s in [200, 201, 204] {
            assert_eq!(classify(s, &none, b""), StatusVerdict::Success, "{s}");
        }
        for s in [408, 409, 429, 500, 502, 503, 504, 599] {
            assert_eq!(classify(s, &none, b""), StatusVerdict::Transient, "{s}");
        }
        for s in [301, 400, 401, 403, 404, 413, 422] {
            assert_eq!(classify(s, &none, b""), StatusVerdict::Permanent, "{s}");
        }
        let quota = br#"{"error":{"message":"You exceeded your current quota","type":"insufficient_quota","code":"insufficient_quota"}}"#;
        assert_eq!(classify(429, &none, quota), StatusVerdict::Quota);
        let rate = br#"{"error":{"message":"Rate limit reached","type":"requests","code":"rate_limit_exceeded"}}"#;
        assert_eq!(classify(429, &none, rate), StatusVerdict::Transient);
        assert_eq!(
            classify(500, &headers(&[("x-should-retry", "false")]), b""),
            StatusVerdict::Permanent
        );
        assert_eq!(
            classify(400, &headers(&[("x-should-retry", "true")]), b""),
            StatusVerdict::Transient
        );
    }

    /// A server controls these headers: absurd values saturate, never panic.
    #[test]
    fn absurd_waits_saturate() {
        let now = SystemTime::UNIX_EPOCH;
        for (name, value) in [("retry-after", "1e300"), ("retry-after-ms", "1.7e308")] {
            assert_eq!(
                retry_after(&headers(&[(name, value)]), now),
                Some(Duration::MAX),
                "{name}: {value}"
            );
        }
        assert_eq!(retry_after(&headers(&[("retry-after", "nan")]), now), None);
        assert_eq!(retry_after(&headers(&[("retry-after", "-5")]), now), None);
    }

    #[test]
    fn retry_after_forms() {
        let now = SystemTime::UNIX_EPOCH + Duration::from_secs(1_700_000_000);
        assert_eq!(
            retry_after(&headers(&[("retry-after", "3")]), now),
            Some(Duration::from_secs(3))
        );
        assert_eq!(
            retry_after(
                &headers(&[("retry-after-ms", "250"), ("retry-after", "9")]),
                now
            ),
            Some(Duration::from_millis(250))
        );
        let in_7s = httpdate::fmt_http_date(now + Duration::from_secs(7));
        assert_eq!(
            retry_after(&headers(&[("retry-after", &in_7s)]), now),
            Some(Duration::from_secs(7))
        );
        let past = httpdate::fmt_http_date(now - Duration::from_secs(60));
        assert_eq!(
            retry_after(&headers(&[("retry-after", &past)]), now),
            Some(Duration::ZERO)
        );
        assert_eq!(retry_after(&headers(&[("retry-after", "soon")]), now), None);
        assert_eq!(retry_after(&headers(&[("retry-after", "-1")]), now), None);
        assert_eq!(retry_after(&HeaderMap::new(), now), None);
    }

    #[test]
    fn backoff_doubles_with_jitter_and_stops_at_the_bound() {
        let policy = RetryPolicy {
            max_retries: 4,
            base_delay: Duration::from_millis(100),
            max_delay: Duration::from_millis(400),
            max_retry_after: Duration::from_secs(1),
        };
        let delays: Vec<Duration> = policy.backoff().collect();
        assert_eq!(delays.len(), 4);
        // Jitter adds up to one more base delay: base*2^k <= d < 2*base*2^k, capped.
        for (k, d) in delays.iter().enumerate() {
            let base = Duration::from_millis(100 * (1 << k)).min(Duration::from_millis(400));
            assert!(*d >= base && *d < base * 2, "retry {k}: {d:?}");
        }
    }
}
