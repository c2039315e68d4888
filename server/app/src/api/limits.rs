//! Limits that protect the server from one client and from overload.
//!
//! - Per token: a token bucket (`rate_limit_per_s`, `rate_limit_burst`) and a
//!   cap on requests served at once (`max_concurrent_per_token`). Both answer
//!   429 with `Retry-After` before anything touches the database. State is per
//!   server, keyed by the SHA-256 of the presented bearer secret (known or not:
//!   checking it would need the database), and bounded: when `limiter_capacity`
//!   keys are tracked, idle ones are evicted first. Requests without a bearer
//!   token (health, metrics, the viewer, live sockets with a single-use ticket)
//!   are not limited per token. The admin token is exempt unless `limit_admin`:
//!   it is the operator's, and a stuck gateway must not lock the operator out.
//! - Per server, for scan ingest only: at most `max_concurrent_ingest` requests
//!   at once and at most `max_ingest_backlog` accepted scans waiting for the
//!   pipeline; beyond either the answer is 503 with `Retry-After`, so under a
//!   flood the server answers quickly instead of queueing without bound.
//! - Request bodies must arrive within `body_timeout` (see [`super::router`]); a
//!   slow or stalled body is a 408.

use std::collections::HashMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use axum::extract::{MatchedPath, Request, State};
use axum::http::{Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::Response;

use super::AppState;
use super::auth::hash_token;
use super::error::problem_response;
use crate::config::Config;

/// A key not seen for this long may be evicted even when its bucket is not full.
const IDLE_EVICT_AFTER: Duration = Duration::from_secs(60);

/// The limiter state of one server.
pub struct Limits {
    per_token: Mutex<HashMap<[u8; 32], TokenState>>,
    ingest_in_flight: AtomicUsize,
}

/// One token's bucket and its requests in flight.
struct TokenState {
    /// Requests that may be made now (up to the burst).
    tokens: f64,
    refilled: Instant,
    in_flight: usize,
}

/// Why a request was refused before being served.
#[derive(Debug, PartialEq)]
pub enum Refusal {
    /// 429, retry after the seconds given.
    TooMany(u64),
    /// 503: the limiter is full of busy tokens.
    Busy,
}

impl Default for Limits {
    fn default() -> Self {
        Limits::new()
    }
}

impl Limits {
    pub fn new() -> Limits {
        Limits {
            per_token: Mutex::new(HashMap::new()),
            ingest_in_flight: AtomicUsize::new(0),
        }
    }

    /// Takes one request of `key` at `now`; on success the caller must call
    /// [`Limits::release`] when the request is done (the guard does).
    fn acquire(&self, config: &Config, key: [u8; 32], now: Instant) -> Result<(), Refusal> {
        let mut map = self.per_token.lock().unwrap_or_else(|e| e.into_inner());
        if !map.contains_key(&key) && map.len() >= config.limiter_capacity.max(1) {
            evict(&mut map, config, now)?;
        }
        let burst = f64::from(config.rate_limit_burst.max(1));
        let state = map.entry(key).or_insert(TokenState {
            tokens: burst,
            refilled: now,
            in_flight: 0,
        });
        if config.max_concurrent_per_token > 0 && state.in_flight >= config.max_concurrent_per_token
        {
            return Err(Refusal::TooMany(1));
        }
        if config.rate_limit_per_s > 0.0 {
            let elapsed = now.saturating_duration_since(state.refilled).as_secs_f64();
            state.tokens = (state.tokens + elapsed * config.rate_limit_per_s).min(burst);
            state.refilled = now;
            if state.tokens < 1.0 {
                let wait_s = (1.0 - state.tokens) / config.rate_limit_per_s;
                return Err(Refusal::TooMany((wait_s.ceil() as u64).max(1)));
            }
            state.tokens -= 1.0;
        }
        state.in_flight += 1;
        Ok(())
    }

    fn release(&self, key: &[u8; 32]) {
        let mut map = self.per_token.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(state) = map.get_mut(key) {
            state.in_flight = state.in_flight.saturating_sub(1);
        }
    }

    /// Number of tokens whose state is kept.
    pub fn tracked(&self) -> usize {
        self.per_token
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .len()
    }
}

/// Makes room for one key: drops every idle key whose bucket is full again or
/// that has not been seen for a while, else the longest-idle key with nothing in flight.
fn evict(
    map: &mut HashMap<[u8; 32], TokenState>,
    config: &Config,
    now: Instant,
) -> Result<(), Refusal> {
    let burst = f64::from(config.rate_limit_burst.max(1));
    map.retain(|_, s| {
        let idle_s = now.saturating_duration_since(s.refilled).as_secs_f64();
        let refilled =
            config.rate_limit_per_s <= 0.0 || s.tokens + idle_s * config.rate_limit_per_s >= burst;
        s.in_flight > 0 || !(refilled || idle_s >= IDLE_EVICT_AFTER.as_secs_f64())
    });
    if map.len() < config.limiter_capacity.max(1) {
        return Ok(());
    }
    let oldest = map
        .iter()
        .filter(|(_, s)| s.in_flight == 0)
        .min_by_key(|(_, s)| s.refilled)
        .map(|(k, _)| *k);
    match oldest {
        Some(key) => {
            map.remove(&key);
            Ok(())
        }
        None => Err(Refusal::Busy),
    }
}

/// Releases a token's slot when its request ends, however it ends.
struct TokenGuard<'a> {
    limits: &'a Limits,
    key: [u8; 32],
}

impl Drop for TokenGuard<'_> {
    fn drop(&mut self) {
        self.limits.release(&self.key);
    }
}

/// The bearer secret of a request, if it presents one.
fn bearer_secret(request: &Request) -> Option<&str> {
    let value = request
        .headers()
        .get(header::AUTHORIZATION)?
        .to_str()
        .ok()?;
    let (scheme, secret) = value.split_once(' ')?;
    let secret = secret.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !secret.is_empty()).then_some(secret)
}

/// Middleware: the per-token rate and concurrency limits.
pub async fn per_token(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let key = match bearer_secret(&request) {
        Some(secret) => hash_token(secret),
        None => return next.run(request).await,
    };
    // Constant-time, like every comparison of a token hash (see `auth`).
    let is_admin = bool::from(subtle::ConstantTimeEq::ct_eq(
        &key[..],
        &state.admin_hash[..],
    ));
    if is_admin && !state.config.limit_admin {
        return next.run(request).await;
    }
    match state.limits.acquire(&state.config, key, Instant::now()) {
        Ok(()) => {
            let _guard = TokenGuard {
                limits: &state.limits,
                key,
            };
            next.run(request).await
        }
        Err(Refusal::TooMany(after)) => refuse(
            StatusCode::TOO_MANY_REQUESTS,
            "too many requests from this token; retry later".into(),
            after,
        ),
        Err(Refusal::Busy) => refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            "the per-token limiter is full of busy tokens; retry later".into(),
            1,
        ),
    }
}

/// A refusal as problem+json with `Retry-After`. Not logged: under a flood that
/// would cost more than the refusal; the request counter has them by status.
fn refuse(status: StatusCode, detail: String, retry_after_s: u64) -> Response {
    let (kind, title) = if status == StatusCode::TOO_MANY_REQUESTS {
        ("too-many-requests", "Too many requests")
    } else {
        ("unavailable", "Service unavailable")
    };
    problem_response(status, kind, title, detail, Vec::new(), Some(retry_after_s))
}

/// Whether a request posts scans.
fn is_ingest(request: &Request) -> bool {
    request.method() == Method::POST
        && request
            .extensions()
            .get::<MatchedPath>()
            .is_some_and(|p| p.as_str().ends_with("/scans"))
}

/// Releases a server-wide ingest slot.
struct IngestGuard<'a>(&'a AtomicUsize);

impl Drop for IngestGuard<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Middleware: sheds scan ingest with 503 when the server is saturated.
pub async fn shed_ingest(State(state): State<AppState>, request: Request, next: Next) -> Response {
    if !is_ingest(&request) {
        return next.run(request).await;
    }
    let backlog = state.metrics.journal_depth.get();
    if state.config.max_ingest_backlog > 0
        && usize::try_from(backlog).unwrap_or(0) >= state.config.max_ingest_backlog
    {
        return refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("{backlog} scans wait for the pipeline; retry later"),
            1,
        );
    }
    let in_flight = state.limits.ingest_in_flight.fetch_add(1, Ordering::AcqRel);
    let _guard = IngestGuard(&state.limits.ingest_in_flight);
    if state.config.max_concurrent_ingest > 0 && in_flight >= state.config.max_concurrent_ingest {
        return refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("{in_flight} ingest requests are being served; retry later"),
            1,
        );
    }
    next.run(request).await
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(rate: f64, burst: u32, concurrent: usize, capacity: usize) -> Config {
        let mut c = Config::new("sqlite::memory:", "admin");
        c.rate_limit_per_s = rate;
        c.rate_limit_burst = burst;
        c.max_concurrent_per_token = concurrent;
        c.limiter_capacity = capacity;
        c
    }

    #[test]
    fn bucket_refills_at_the_rate_and_says_when_to_retry() {
        let limits = Limits::new();
        let c = config(0.5, 2, 0, 10);
        let t0 = Instant::now();
        let key = [1; 32];
        assert_eq!(limits.acquire(&c, key, t0), Ok(()));
        assert_eq!(limits.acquire(&c, key, t0), Ok(()));
        // Empty: one token takes 2 s at 0.5/s.
        assert_eq!(limits.acquire(&c, key, t0), Err(Refusal::TooMany(2)));
        assert_eq!(
            limits.acquire(&c, key, t0 + Duration::from_millis(1500)),
            Err(Refusal::TooMany(1))
        );
        assert_eq!(limits.acquire(&c, key, t0 + Duration::from_secs(2)), Ok(()));
        // Another token has its own bucket.
        assert_eq!(limits.acquire(&c, [2; 32], t0), Ok(()));
    }

    #[test]
    fn concurrency_is_per_token_and_released() {
        let limits = Limits::new();
        let c = config(0.0, 1, 2, 10);
        let t0 = Instant::now();
        let key = [1; 32];
        assert_eq!(limits.acquire(&c, key, t0), Ok(()));
        assert_eq!(limits.acquire(&c, key, t0), Ok(()));
        assert_eq!(limits.acquire(&c, key, t0), Err(Refusal::TooMany(1)));
        limits.release(&key);
        assert_eq!(limits.acquire(&c, key, t0), Ok(()));
    }

    #[test]
    fn the_map_stays_bounded_and_keeps_busy_tokens() {
        let limits = Limits::new();
        let c = config(1.0, 5, 0, 3);
        let t0 = Instant::now();
        for i in 0..100u8 {
            assert_eq!(limits.acquire(&c, [i; 32], t0), Ok(()));
            limits.release(&[i; 32]);
            assert!(limits.tracked() <= 3);
        }
        // Three busy tokens fill it; a fourth cannot evict them.
        let busy = config(1.0, 5, 0, 3);
        let limits = Limits::new();
        for i in 0..3u8 {
            assert_eq!(limits.acquire(&busy, [i; 32], t0), Ok(()));
        }
        assert_eq!(limits.acquire(&busy, [9; 32], t0), Err(Refusal::Busy));
        limits.release(&[0; 32]);
        assert_eq!(limits.acquire(&busy, [9; 32], t0), Ok(()));
    }
}
