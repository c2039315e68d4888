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
//! - A token's request holds its concurrency slot until its response is done:
//!   the slot rides in the response body (an export streams for as long as it
//!   streams) and, for a WebSocket, in the socket's task ([`TokenSlot`] in the
//!   request's extensions), so long-lived responses count while they run.
//! - Live sockets: at most `max_sockets_per_token` per room token (429) and
//!   `max_sockets` on the server (503), counted by [`Sockets`].

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{MatchedPath, Request, State};
use axum::http::{Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::Response;

use axum::response::IntoResponse;

use super::AppState;
use super::auth::hash_token;
use super::auth_failures::Precheck;
use super::error::problem_response;
use crate::config::Config;

/// A key not seen for this long may be evicted even when its bucket is not full.
const IDLE_EVICT_AFTER: Duration = Duration::from_secs(60);

/// The limiter state of one server.
pub struct Limits {
    per_token: Mutex<HashMap<[u8; 32], TokenState>>,
    ingest_in_flight: AtomicUsize,
    /// Live sockets open, per room token and in all.
    pub sockets: Sockets,
    /// Failed authentications: the negative cache and the per-address budget.
    pub auth_failures: super::auth_failures::AuthFailures,
    /// Ingest requests in flight per room (`room_shares`).
    pub room_shares: crate::session::room_counts::RoomCounts,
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
            sockets: Sockets::default(),
            auth_failures: Default::default(),
            room_shares: Default::default(),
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

    /// Whether `key` has limiter state (it has been presented before).
    fn is_tracked(&self, key: &[u8; 32]) -> bool {
        self.per_token
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .contains_key(key)
    }

    /// Forgets a secret the store did not know, so that random secrets keep no
    /// limiter state (see `auth_failures`).
    pub fn forget(&self, key: &[u8; 32]) {
        self.per_token
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(key);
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

/// A token's concurrency slot, released when the last clone goes: the middleware
/// keeps one in the response body, a WebSocket handler moves one into its socket task.
#[derive(Clone)]
pub struct TokenSlot {
    _guard: Arc<TokenGuard>,
}

/// Releases a token's slot when its request ends, however it ends.
struct TokenGuard {
    state: AppState,
    key: [u8; 32],
}

impl Drop for TokenGuard {
    fn drop(&mut self) {
        self.state.limits.release(&self.key);
    }
}

/// A response body that holds its request's [`TokenSlot`] until it is sent or dropped.
struct SlotBody {
    inner: Body,
    _slot: TokenSlot,
}

impl axum::body::HttpBody for SlotBody {
    type Data = bytes::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<hyper::body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> hyper::body::SizeHint {
        self.inner.size_hint()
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
    if !is_admin {
        let client = crate::connections::client_of(request.extensions()).map(|a| a.ip());
        let seen = state.limits.is_tracked(&key);
        match state
            .limits
            .auth_failures
            .precheck(&key, client, seen, Instant::now())
        {
            Precheck::Lookup => {}
            Precheck::KnownBad => {
                state.metrics.auth_refused_unchecked.inc();
                return super::error::ApiError::Unauthorized(
                    "the token is unknown or revoked".into(),
                )
                .into_response();
            }
            Precheck::AddressBlocked(after) => {
                state.metrics.auth_refused_unchecked.inc();
                return refuse(
                    StatusCode::TOO_MANY_REQUESTS,
                    "too many failed authentications from this address; retry later".into(),
                    after,
                );
            }
        }
    }
    match state.limits.acquire(&state.config, key, Instant::now()) {
        Ok(()) => {
            let slot = TokenSlot {
                _guard: Arc::new(TokenGuard {
                    state: state.clone(),
                    key,
                }),
            };
            let mut request = request;
            request.extensions_mut().insert(slot.clone());
            next.run(request)
                .await
                .map(|inner| Body::new(SlotBody { inner, _slot: slot }))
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

/// The room an ingest request posts to, with its open session's backlog, from memory:
/// `/api/v1/rooms/{room_id}/scans` names it, `/api/v1/sessions/{session_id}/scans`
/// through the open session's handle (an unknown or closed session has none: its
/// handler answers 404 or 409).
fn ingest_room(state: &AppState, request: &Request) -> Option<(String, usize)> {
    let mut segments = request.uri().path().trim_start_matches('/').split('/');
    let (api, version, kind, id) = (
        segments.next()?,
        segments.next()?,
        segments.next()?,
        segments.next()?,
    );
    if (api, version) != ("api", "v1") {
        return None;
    }
    match kind {
        "rooms" => {
            let backlog = state
                .sessions
                .open_handle_of(id)
                .map_or(0, |handle| handle.backlog());
            Some((id.to_string(), backlog))
        }
        "sessions" => state
            .sessions
            .handle(id)
            .map(|handle| (handle.room_id().to_string(), handle.backlog())),
        _ => None,
    }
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
    // The room's share first, so that one room's flood never holds the server-wide slots.
    let _room_slot = match ingest_room(&state, &request) {
        Some((room_id, backlog)) => match super::room_shares::admit(&state, &room_id, backlog) {
            Ok(slot) => Some(slot),
            // Not through `ApiError`, which logs every 503: under a flood that costs more than the refusal.
            Err(super::error::ApiError::Unavailable(detail, after)) => {
                return refuse(StatusCode::SERVICE_UNAVAILABLE, detail, after);
            }
            Err(other) => return other.into_response(),
        },
        None => None,
    };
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

/// Live sockets open, per room token (by token id, so bearer and ticket sockets
/// count alike) and on the whole server. The map holds only tokens with an open
/// socket, so it is bounded by `max_sockets`.
#[derive(Default)]
pub struct Sockets {
    open: Mutex<SocketCounts>,
}

#[derive(Default)]
struct SocketCounts {
    total: usize,
    per_token: HashMap<String, usize>,
}

impl Sockets {
    /// Takes a socket for `token_id` (None: the admin's, capped only server-wide);
    /// the caller releases it with [`Sockets::release`].
    pub fn acquire(&self, config: &Config, token_id: Option<&str>) -> Result<(), Refusal> {
        let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        if config.max_sockets > 0 && open.total >= config.max_sockets {
            return Err(Refusal::Busy);
        }
        if let Some(id) = token_id {
            let count = open.per_token.get(id).copied().unwrap_or(0);
            if config.max_sockets_per_token > 0 && count >= config.max_sockets_per_token {
                return Err(Refusal::TooMany(1));
            }
            open.per_token.insert(id.to_string(), count + 1);
        }
        open.total += 1;
        Ok(())
    }

    pub fn release(&self, token_id: Option<&str>) {
        let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        open.total = open.total.saturating_sub(1);
        if let Some(id) = token_id
            && let Some(count) = open.per_token.get_mut(id)
        {
            *count = count.saturating_sub(1);
            if *count == 0 {
                open.per_token.remove(id);
            }
        }
    }
}

/// A socket refusal as problem+json: 429 for the token's cap, 503 for the server's.
pub fn refuse_socket(refusal: Refusal) -> Response {
    match refusal {
        Refusal::TooMany(after) => refuse(
            StatusCode::TOO_MANY_REQUESTS,
            "this token has as many live sockets open as it may; close one first".into(),
            after,
        ),
        Refusal::Busy => refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            "the server has as many live sockets open as it may; retry later".into(),
            1,
        ),
    }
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

    #[test]
    fn sockets_are_capped_per_token_and_per_server() {
        let mut c = config(0.0, 1, 0, 10);
        c.max_sockets_per_token = 2;
        c.max_sockets = 3;
        let sockets = Sockets::default();
        assert_eq!(sockets.acquire(&c, Some("a")), Ok(()));
        assert_eq!(sockets.acquire(&c, Some("a")), Ok(()));
        assert_eq!(sockets.acquire(&c, Some("a")), Err(Refusal::TooMany(1)));
        assert_eq!(sockets.acquire(&c, None), Ok(()));
        assert_eq!(sockets.acquire(&c, Some("b")), Err(Refusal::Busy));
        sockets.release(Some("a"));
        assert_eq!(sockets.acquire(&c, Some("b")), Ok(()));
        for id in [Some("a"), Some("b"), None] {
            sockets.release(id);
        }
        assert!(sockets.open.lock().expect("lock").per_token.is_empty());
    }
}
