//! The live stream: WebSockets per session and per room, and single-use tickets for browsers.
//!
//! Each client has its own task reading from the session's broadcast channel.
//! A client that falls behind skips to the newest events (the channel is
//! bounded and lagging receivers jump ahead), and a client that does not take
//! a message within the send deadline is closed: no client can slow the
//! pipeline or another client.
//!
//! Every socket is pinged each `ws_ping_interval` and closed (1001) when nothing,
//! not even a pong, has come from the client for `ws_idle_timeout`. Sockets are
//! capped per room token and per server (`api::limits::Sockets`), and a socket
//! opened with a bearer token holds that token's concurrency slot while it lives.

use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use axum::Json;
use axum::body::Bytes;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{FromRequestParts, Path, Query, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::Response;
use lidarspace_model::live::{LiveMessage, SensorStatus};
use lidarspace_model::{Room, Sensor, SessionState, Zone};
use serde::{Deserialize, Serialize};
use tokio::sync::broadcast;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::{Principal, authenticate, bearer, client_ip, hash_token, random_hex};
use super::body;
use super::error::{ApiError, ApiResult, Problem};
use super::limits::{TokenSlot, refuse_socket};
use super::rooms::room_or_404;
use super::sessions::session_or_404;
use crate::session::{LiveEvent, SessionHandle, ZoneCounts};

mod foxglove;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(foxglove::room_foxglove))
        .routes(routes!(foxglove::session_foxglove))
        .routes(routes!(create_ticket))
        .routes(routes!(session_live))
        .routes(routes!(room_live))
        .routes(routes!(room_zone_events_live))
}

/// Which messages a live socket carries besides `hello` and `session`.
#[derive(Clone, Copy, PartialEq)]
enum Carries {
    /// Frames, maps, zone events and counts, and points when asked for.
    Everything(PointsMode),
    /// Zone events and counts only (the integrators' stream).
    ZoneEvents,
}

/// What a live socket makes of a session's events: our JSON messages ([`Carries`]) or the
/// Foxglove protocol's ([`foxglove::FoxgloveOutput`]).
trait LiveOutput: Send + 'static {
    /// The WebSocket subprotocol the socket speaks, when it is not our own JSON.
    fn subprotocol(&self) -> Option<&'static str> {
        None
    }
    /// The first messages: the room, its sensors and the session followed (none yet for a room's stream).
    fn opening(
        &mut self,
        room: Room,
        sensors: Vec<Sensor>,
        session_id: Option<&str>,
    ) -> Vec<Message>;
    /// Whether the socket needs each scan (the worker only makes them while someone watches).
    fn wants_scans(&self) -> bool;
    /// Messages when a session opens or closes.
    fn session(&mut self, session_id: &str, state: SessionState) -> Vec<Message>;
    /// Messages for one event of the session.
    fn event(&mut self, event: &LiveEvent) -> Vec<Message>;
    /// Messages for the zone counts as they stand when a session's stream begins.
    fn counts(&mut self, counts: &ZoneCounts) -> Vec<Message>;
    /// Whether the socket shows the room's zones (read from the store when it opens).
    fn wants_zones(&self) -> bool {
        false
    }
    /// Messages for the room's zones as they stand: when the socket opens, when a session's
    /// stream begins or skips ahead, and on each [`LiveEvent::Zones`].
    fn zones(&mut self, _zones: &Arc<Vec<Zone>>) -> Vec<Message> {
        Vec::new()
    }
    /// The replies to a text or binary message from the client.
    fn client(&mut self, message: &Message) -> Vec<Message>;
}

impl LiveOutput for Carries {
    fn opening(
        &mut self,
        room: Room,
        sensors: Vec<Sensor>,
        session_id: Option<&str>,
    ) -> Vec<Message> {
        let hello = LiveMessage::Hello {
            session_id: session_id.map(str::to_string),
            room,
            sensors,
        };
        vec![text(hello.to_json())]
    }

    fn wants_scans(&self) -> bool {
        matches!(self, Carries::Everything(mode) if *mode != PointsMode::None)
    }

    fn session(&mut self, session_id: &str, state: SessionState) -> Vec<Message> {
        let message = LiveMessage::Session {
            session_id: session_id.to_string(),
            state,
        };
        vec![text(message.to_json())]
    }

    fn event(&mut self, event: &LiveEvent) -> Vec<Message> {
        render(event, *self).map(text).into_iter().collect()
    }

    fn counts(&mut self, counts: &ZoneCounts) -> Vec<Message> {
        vec![text(counts_message(counts).to_json())]
    }

    fn client(&mut self, _: &Message) -> Vec<Message> {
        Vec::new()
    }
}

fn text(json: String) -> Message {
    Message::Text(json.into())
}

/// How long a client may take to accept one message before it is dropped.
const SEND_DEADLINE: Duration = Duration::from_secs(2);

/// Largest ticket request body: any authenticated caller may post one before its
/// room is known, so it gets no more than a room id needs.
const TICKET_BODY_BYTES: usize = 4096;

/// A ticket request.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TicketCreate {
    pub room_id: String,
}

/// `ticket_body`: `POST /api/v1/live-tickets` on arbitrary bytes.
#[doc(hidden)]
pub fn fuzz_ticket_body(data: &[u8]) {
    let outcome = body::parse_json::<TicketCreate>(data).map(|_| ());
    body::fuzz_check_outcome(data, outcome);
}

/// A single-use ticket for `?ticket=` on a live WebSocket.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Ticket {
    pub ticket: String,
    /// RFC 3339; valid for one connection until then (60 s by default, `--ticket-ttl`).
    pub expires_at: String,
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

#[utoipa::path(post, path = "/api/v1/live-tickets", tag = "live", security(("bearer" = [])), request_body = TicketCreate,
    responses((status = 201, body = Ticket), (status = 400, body = Problem), (status = 401, body = Problem),
        (status = 403, body = Problem), (status = 404, body = Problem), (status = 415, body = Problem), (status = 422, body = Problem)))]
async fn create_ticket(
    State(state): State<AppState>,
    principal: Principal,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<Ticket>)> {
    let create: TicketCreate = body::json(&headers, &raw.read(TICKET_BODY_BYTES).await?)?;
    principal.require_read(&create.room_id)?;
    room_or_404(&state, &create.room_id).await?;
    let ticket = format!("ltk_{}", random_hex(24)?);
    let now = unix_now();
    let expires = now + state.config.ticket_ttl.as_secs_f64();
    let token_id = match &principal {
        Principal::Admin => None,
        Principal::Room { token_id, .. } => Some(token_id.as_str()),
    };
    state
        .store
        .create_ticket(
            &hash_token(&ticket),
            &create.room_id,
            token_id,
            now,
            expires,
        )
        .await?;
    let expires_at =
        humantime::format_rfc3339_millis(UNIX_EPOCH + Duration::from_secs_f64(expires)).to_string();
    Ok((StatusCode::CREATED, Json(Ticket { ticket, expires_at })))
}

/// Query of a live connection.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct LiveParams {
    /// A ticket from `POST /api/v1/live-tickets`, for browsers (which cannot set headers).
    pub ticket: Option<String>,
    /// `foreground` or `all` to also receive `points` messages.
    pub points: Option<String>,
}

#[derive(Clone, Copy, PartialEq)]
enum PointsMode {
    None,
    Foreground,
    All,
}

/// Who may watch which room: from the bearer header, or from a ticket (bound to the
/// token that asked for it; None: the admin's).
enum Viewer {
    Principal(Principal),
    Ticket {
        room_id: String,
        token_id: Option<String>,
    },
}

impl Viewer {
    /// The room token behind the connection, whose revocation closes it.
    fn token_id(&self) -> Option<String> {
        match self {
            Viewer::Principal(Principal::Room { token_id, .. }) => Some(token_id.clone()),
            Viewer::Principal(Principal::Admin) => None,
            Viewer::Ticket { token_id, .. } => token_id.clone(),
        }
    }

    fn require_read(&self, room_id: &str) -> ApiResult<()> {
        match self {
            Viewer::Principal(p) => p.require_read(room_id),
            Viewer::Ticket { room_id: r, .. } if r == room_id => Ok(()),
            Viewer::Ticket { .. } => Err(ApiError::Forbidden(
                "the ticket belongs to another room".into(),
            )),
        }
    }
}

/// Who is asking, from the bearer header or a ticket. A ticket is only looked at
/// here; [`spend_ticket`] spends it once every other check has passed.
async fn viewer(state: &AppState, parts: &Parts, params: &LiveParams) -> ApiResult<Viewer> {
    if let Some(secret) = bearer(parts)? {
        return Ok(Viewer::Principal(
            authenticate(state, secret, client_ip(parts)).await?,
        ));
    }
    match &params.ticket {
        Some(ticket) => match state
            .store
            .peek_ticket(&hash_token(ticket), unix_now())
            .await?
        {
            Some((room_id, token_id)) => Ok(Viewer::Ticket { room_id, token_id }),
            None => Err(ApiError::Unauthorized(
                "the ticket is unknown, used or expired".into(),
            )),
        },
        None => Err(ApiError::Unauthorized(
            "needs `Authorization: Bearer <token>` or `?ticket=`".into(),
        )),
    }
}

/// Spends the ticket of a handshake about to be upgraded (a concurrent handshake
/// with the same ticket may have spent it since [`viewer`] looked).
async fn spend_ticket(state: &AppState, params: &LiveParams, viewer: &Viewer) -> ApiResult<()> {
    let (Viewer::Ticket { .. }, Some(ticket)) = (viewer, &params.ticket) else {
        return Ok(());
    };
    match state
        .store
        .redeem_ticket(&hash_token(ticket), unix_now())
        .await?
    {
        Some(_) => Ok(()),
        None => Err(ApiError::Unauthorized(
            "the ticket is unknown, used or expired".into(),
        )),
    }
}

/// A browser's `Origin` must be the server's own or on the allow-list; no `Origin` means not a browser.
fn check_origin(state: &AppState, headers: &HeaderMap) -> ApiResult<()> {
    let Some(origin) = headers.get(header::ORIGIN) else {
        return Ok(());
    };
    let origin = origin.to_str().unwrap_or("");
    let host = headers
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .unwrap_or("");
    let own = [format!("http://{host}"), format!("https://{host}")];
    if own.iter().any(|o| o == origin) || state.config.allowed_origins.iter().any(|o| o == origin) {
        Ok(())
    } else {
        Err(ApiError::Forbidden(format!(
            "origin `{origin}` is not allowed"
        )))
    }
}

fn points_mode(params: &LiveParams) -> ApiResult<PointsMode> {
    match params.points.as_deref() {
        None => Ok(PointsMode::None),
        Some("foreground") => Ok(PointsMode::Foreground),
        Some("all") => Ok(PointsMode::All),
        Some(_) => Err(ApiError::invalid(
            "/points",
            "must be `foreground` or `all`",
        )),
    }
}

/// The request's parts, for authenticating before the upgrade.
struct RequestParts(Parts);

impl<S: Send + Sync> FromRequestParts<S> for RequestParts {
    type Rejection = std::convert::Infallible;
    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(RequestParts(parts.clone()))
    }
}

/// A live socket's read buffer, bytes: clients send little (a subscription, a
/// ping), and tungstenite's default of 128 KiB per socket was a tenth of a live
/// room's memory. Larger messages are read in several pieces.
const LIVE_READ_BUFFER_BYTES: usize = 4 * 1024;
/// Outgoing messages are written once this much is buffered (each send flushes anyway).
const LIVE_WRITE_BUFFER_BYTES: usize = 16 * 1024;

/// The upgrade, with the incoming message size limited to `max_bytes` and small buffers.
fn upgrade_or_problem(
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
    max_bytes: usize,
) -> ApiResult<WebSocketUpgrade> {
    upgrade
        .map(|u| {
            u.max_message_size(max_bytes)
                .max_frame_size(max_bytes)
                .read_buffer_size(LIVE_READ_BUFFER_BYTES)
                .write_buffer_size(LIVE_WRITE_BUFFER_BYTES)
        })
        .map_err(|r| {
            ApiError::Malformed(format!("expected a WebSocket upgrade: {}", r.body_text()))
        })
}

/// The origin rule and the upgrade (size-limited, with the output's subprotocol), before any
/// credential or lookup: credentials come before lookups (401 before 404), and a ticket is only
/// spent by an upgrade.
fn accept_upgrade(
    state: &AppState,
    parts: &Parts,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
    out: &impl LiveOutput,
) -> ApiResult<WebSocketUpgrade> {
    check_origin(state, &parts.headers)?;
    let upgrade = upgrade_or_problem(upgrade, state.config.ws_max_message_bytes)?;
    Ok(match out.subprotocol() {
        Some(protocol) => upgrade.protocols([protocol]),
        None => upgrade,
    })
}

/// A client sent a message over the size limit: tell it so (1009) before hanging up.
async fn close_if_too_big(socket: &mut WebSocket, error: &axum::Error) {
    use tokio_tungstenite::tungstenite::Error as WsError;
    let too_big = std::error::Error::source(error)
        .and_then(|e| e.downcast_ref::<WsError>())
        .is_some_and(|e| matches!(e, WsError::Capacity(_)));
    if too_big {
        let frame = axum::extract::ws::CloseFrame {
            code: axum::extract::ws::close_code::SIZE,
            reason: "message too big".into(),
        };
        let _ = tokio::time::timeout(SEND_DEADLINE, socket.send(Message::Close(Some(frame)))).await;
    }
}

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/live", tag = "live", security(("bearer" = [])),
    params(("session_id" = String, Path), LiveParams),
    description = "WebSocket. Text frames of JSON, each with `type`: `hello` first, then `frame` per fused frame, \
        `event` per zone event and `counts` when any zone's counts changed (and once after `hello`), `map` when \
        the line map changed, `points` when asked with `?points=`, `session` when the session closes.",
    responses((status = 101, description = "Switching to the WebSocket protocol"), (status = 400, body = Problem),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem), (status = 422, body = Problem),
        (status = 429, body = Problem, description = "The token has as many live sockets open as it may (`--max-sockets-per-token`)"),
        (status = 503, body = Problem, description = "The server has as many live sockets open as it may (`--max-sockets`)")))]
async fn session_live(
    State(state): State<AppState>,
    Path(session_id): Path<String>,
    Query(params): Query<LiveParams>,
    RequestParts(parts): RequestParts,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    let mode = points_mode(&params)?;
    session_stream(
        state,
        session_id,
        params,
        parts,
        upgrade,
        Carries::Everything(mode),
    )
    .await
}

/// A socket following one session until it closes.
async fn session_stream(
    state: AppState,
    session_id: String,
    params: LiveParams,
    parts: Parts,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
    mut out: impl LiveOutput,
) -> ApiResult<Response> {
    let upgrade = accept_upgrade(&state, &parts, upgrade, &out)?;
    let viewer = viewer(&state, &parts, &params).await?;
    let row = session_or_404(&state, &session_id).await?;
    viewer.require_read(&row.room_id)?;
    let slot = match LiveSlot::acquire(&state, viewer.token_id()) {
        Ok(slot) => slot,
        Err(refused) => return Ok(refused),
    };
    let hello = hello(&state, &row.room_id, Some(&row.id), &mut out).await?;
    spend_ticket(&state, &params, &viewer).await?;
    let handle = state.sessions.handle_or_follow(&row).await?;
    let revoked = token_revoked(state.clone(), viewer.token_id());
    let token_slot = parts.extensions.get::<TokenSlot>().cloned();
    let mut keepalive = Keepalive::new(&state);
    Ok(upgrade.on_upgrade(move |socket| async move {
        let _held = (slot, token_slot);
        let mut socket = socket;
        let streaming = async {
            if send_all(&mut socket, hello).await.is_err() {
                return;
            }
            match handle {
                Some(mut handle) => {
                    while stream_session(&mut socket, &handle, &mut out, &mut keepalive)
                        .await
                        .is_ok()
                        && handle.is_superseded()
                    {
                        match state.sessions.handle_or_follow(&row).await {
                            Ok(Some(next)) => handle = next,
                            _ => break,
                        }
                    }
                }
                None => {
                    let _ = send_all(&mut socket, out.session(&row.id, row.state)).await;
                }
            }
            let _ = socket.send(Message::Close(None)).await;
        };
        let was_revoked = tokio::select! {
            () = streaming => false,
            () = revoked => true,
        };
        if was_revoked {
            close_revoked(&mut socket).await;
        }
    }))
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/live", tag = "live", security(("bearer" = [])),
    params(("room_id" = String, Path), LiveParams),
    description = "WebSocket following the room's open session from session to session; messages as for a session, \
        with a `session` message whenever a session opens or closes.",
    responses((status = 101, description = "Switching to the WebSocket protocol"), (status = 400, body = Problem),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem), (status = 422, body = Problem),
        (status = 429, body = Problem, description = "The token has as many live sockets open as it may (`--max-sockets-per-token`)"),
        (status = 503, body = Problem, description = "The server has as many live sockets open as it may (`--max-sockets`)")))]
async fn room_live(
    State(state): State<AppState>,
    Path(room_id): Path<String>,
    Query(params): Query<LiveParams>,
    RequestParts(parts): RequestParts,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    let mode = points_mode(&params)?;
    room_stream(
        state,
        room_id,
        params,
        parts,
        upgrade,
        Carries::Everything(mode),
    )
    .await
}

/// A socket following a room's open session from session to session.
async fn room_stream(
    state: AppState,
    room_id: String,
    params: LiveParams,
    parts: Parts,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
    mut out: impl LiveOutput,
) -> ApiResult<Response> {
    let upgrade = accept_upgrade(&state, &parts, upgrade, &out)?;
    let viewer = viewer(&state, &parts, &params).await?;
    viewer.require_read(&room_id)?;
    room_or_404(&state, &room_id).await?;
    let slot = match LiveSlot::acquire(&state, viewer.token_id()) {
        Ok(slot) => slot,
        Err(refused) => return Ok(refused),
    };
    let mut current = state.sessions.watch_room(&room_id);
    let open = state.store.open_session_of(&room_id).await?;
    let hello = hello(
        &state,
        &room_id,
        open.as_ref().map(|s| s.id.as_str()),
        &mut out,
    )
    .await?;
    spend_ticket(&state, &params, &viewer).await?;
    let revoked = token_revoked(state.clone(), viewer.token_id());
    let token_slot = parts.extensions.get::<TokenSlot>().cloned();
    let mut keepalive = Keepalive::new(&state);
    Ok(upgrade.on_upgrade(move |socket| async move {
        let _held = (slot, token_slot);
        let mut socket = socket;
        let streaming = async {
            if send_all(&mut socket, hello).await.is_err() {
                return;
            }
            follow_room(&mut socket, &mut current, &mut out, &mut keepalive).await;
        };
        let was_revoked = tokio::select! {
            () = streaming => false,
            () = revoked => true,
        };
        if was_revoked {
            close_revoked(&mut socket).await;
        }
    }))
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/zones/live", tag = "live", security(("bearer" = [])),
    params(("room_id" = String, Path), ("ticket" = Option<String>, Query, description = "A ticket from `POST /api/v1/live-tickets`, for browsers")),
    description = "WebSocket for integrators: the room's zone `event` and `counts` messages only, following its open \
        session from session to session (`hello` first, `session` when one opens or closes).",
    responses((status = 101, description = "Switching to the WebSocket protocol"), (status = 400, body = Problem),
        (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem),
        (status = 429, body = Problem, description = "The token has as many live sockets open as it may (`--max-sockets-per-token`)"),
        (status = 503, body = Problem, description = "The server has as many live sockets open as it may (`--max-sockets`)")))]
async fn room_zone_events_live(
    State(state): State<AppState>,
    Path(room_id): Path<String>,
    Query(params): Query<LiveParams>,
    RequestParts(parts): RequestParts,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    room_stream(state, room_id, params, parts, upgrade, Carries::ZoneEvents).await
}

/// How often a live socket checks that its token is still valid: a revoked token's
/// sockets close within this (plus one query).
const REVOCATION_CHECK: Duration = Duration::from_secs(2);

/// Resolves once the room token `token_id` is revoked (never for the admin token). Asks
/// the database, so revocations by another server or by `lidarspace token revoke` count.
async fn token_revoked(state: AppState, token_id: Option<String>) {
    let Some(id) = token_id else {
        return std::future::pending().await;
    };
    let mut tick = tokio::time::interval(REVOCATION_CHECK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        match state.store.token_is_live(&id).await {
            Ok(true) => {}
            Ok(false) => return,
            // Checked again at the next tick; a database fault does not close sockets.
            Err(e) => tracing::warn!(error = %e, token_id = %id, "token check failed"),
        }
    }
}

/// Closes a socket whose token was revoked: policy violation (1008).
async fn close_revoked(socket: &mut WebSocket) {
    let frame = axum::extract::ws::CloseFrame {
        code: axum::extract::ws::close_code::POLICY,
        reason: "the token was revoked".into(),
    };
    let _ = tokio::time::timeout(SEND_DEADLINE, socket.send(Message::Close(Some(frame)))).await;
}

/// Follows the room's open session from session to session until the client goes.
async fn follow_room(
    socket: &mut WebSocket,
    current: &mut tokio::sync::watch::Receiver<Option<Arc<SessionHandle>>>,
    out: &mut impl LiveOutput,
    keepalive: &mut Keepalive,
) {
    loop {
        let handle = current.borrow_and_update().clone();
        match handle {
            Some(handle) => {
                let opened = out.session(handle.id(), SessionState::Open);
                if send_all(socket, opened).await.is_err()
                    || stream_session(socket, &handle, out, keepalive)
                        .await
                        .is_err()
                {
                    return;
                }
            }
            None => {
                // Wait for the next session, but notice a client that has gone away.
                tokio::select! {
                    changed = current.changed() => if changed.is_err() { return },
                    msg = socket.recv() => match msg {
                        Some(Err(e)) => return close_if_too_big(socket, &e).await,
                        Some(Ok(Message::Close(_))) | None => return,
                        Some(Ok(message)) => {
                            keepalive.heard();
                            if send_all(socket, out.client(&message)).await.is_err() {
                                return;
                            }
                        }
                    },
                    _ = keepalive.ping.tick() => if keepalive.ping_or_close(socket).await.is_err() {
                        return;
                    },
                }
            }
        }
    }
}

/// The opening messages of a socket on a room (and the session it follows).
async fn hello(
    state: &AppState,
    room_id: &str,
    session_id: Option<&str>,
    out: &mut impl LiveOutput,
) -> ApiResult<Vec<Message>> {
    let room = room_or_404(state, room_id).await?;
    let sensors = state.store.list_sensors(room_id).await?;
    let mut messages = out.opening(room, sensors, session_id);
    if out.wants_zones() {
        let zones = Arc::new(state.store.zones(room_id, None).await?);
        messages.extend(out.zones(&zones));
    }
    Ok(messages)
}

struct Gone;

/// A live socket's share of the socket caps, given back when the socket ends.
struct LiveSlot {
    state: AppState,
    token_id: Option<String>,
}

impl LiveSlot {
    fn acquire(state: &AppState, token_id: Option<String>) -> Result<LiveSlot, Response> {
        match state
            .limits
            .sockets
            .acquire(&state.config, token_id.as_deref())
        {
            Ok(()) => {
                state.metrics.live_sockets.inc();
                Ok(LiveSlot {
                    state: state.clone(),
                    token_id,
                })
            }
            Err(refusal) => {
                state.metrics.live_sockets_refused.inc();
                Err(refuse_socket(refusal))
            }
        }
    }
}

impl Drop for LiveSlot {
    fn drop(&mut self) {
        self.state.limits.sockets.release(self.token_id.as_deref());
        self.state.metrics.live_sockets.dec();
    }
}

/// Pings a socket and closes it once the client has been silent too long.
struct Keepalive {
    ping: tokio::time::Interval,
    idle_after: Duration,
    last_heard: Instant,
    idle_closed: prometheus_client::metrics::counter::Counter,
}

impl Keepalive {
    fn new(state: &AppState) -> Keepalive {
        let every = state.config.ws_ping_interval;
        let mut ping = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
        ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        Keepalive {
            ping,
            idle_after: state.config.ws_idle_timeout,
            last_heard: Instant::now(),
            idle_closed: state.metrics.live_sockets_idle_closed.clone(),
        }
    }

    /// Something (a pong, any message) came from the client.
    fn heard(&mut self) {
        self.last_heard = Instant::now();
    }

    /// At a ping tick: closes a silent socket (1001), else pings it.
    async fn ping_or_close(&mut self, socket: &mut WebSocket) -> Result<(), Gone> {
        if self.last_heard.elapsed() >= self.idle_after {
            self.idle_closed.inc();
            let frame = axum::extract::ws::CloseFrame {
                code: axum::extract::ws::close_code::AWAY,
                reason: "no pong within the idle timeout".into(),
            };
            let _ =
                tokio::time::timeout(SEND_DEADLINE, socket.send(Message::Close(Some(frame)))).await;
            return Err(Gone);
        }
        match tokio::time::timeout(SEND_DEADLINE, socket.send(Message::Ping(Bytes::new()))).await {
            Ok(Ok(())) => Ok(()),
            _ => Err(Gone),
        }
    }
}

async fn send_message(socket: &mut WebSocket, message: Message) -> Result<(), Gone> {
    match tokio::time::timeout(SEND_DEADLINE, socket.send(message)).await {
        Ok(Ok(())) => Ok(()),
        _ => Err(Gone),
    }
}

async fn send_all(socket: &mut WebSocket, messages: Vec<Message>) -> Result<(), Gone> {
    for message in messages {
        send_message(socket, message).await?;
    }
    Ok(())
}

/// Forwards a session's events until it closes (Ok) or the client goes (Err).
async fn stream_session(
    socket: &mut WebSocket,
    handle: &Arc<SessionHandle>,
    out: &mut impl LiveOutput,
    keepalive: &mut Keepalive,
) -> Result<(), Gone> {
    let mut events = handle.subscribe();
    let _watching = out.wants_scans().then(|| handle.watch_points());
    if handle.is_superseded() {
        return Ok(());
    }
    if handle.is_closed() {
        let closed = out.session(handle.id(), SessionState::Closed);
        return send_all(socket, closed).await;
    }
    // The counts as they stand, so a client need not wait for the next change.
    if let Some(counts) = handle.newest_counts() {
        send_all(socket, out.counts(&counts)).await?;
    }
    if let Some(zones) = handle.newest_zones() {
        send_all(socket, out.zones(&zones)).await?;
    }
    loop {
        let event = tokio::select! {
            event = events.recv() => event,
            msg = socket.recv() => match msg {
                Some(Err(e)) => {
                    close_if_too_big(socket, &e).await;
                    return Err(Gone);
                }
                Some(Ok(Message::Close(_))) | None => return Err(Gone),
                Some(Ok(message)) => {
                    keepalive.heard();
                    send_all(socket, out.client(&message)).await?;
                    continue;
                }
            },
            _ = keepalive.ping.tick() => {
                keepalive.ping_or_close(socket).await?;
                continue;
            }
            // Another handle stands for the session now (several servers): the caller
            // moves on to it.
            () = handle.superseded() => return Ok(()),
        };
        match event {
            Ok(event) => {
                send_all(socket, out.event(&event)).await?;
                if let LiveEvent::Session {
                    state: SessionState::Closed,
                    ..
                } = *event
                {
                    return Ok(());
                }
            }
            // Too slow: skip to the newest events rather than queue; a zone change skipped
            // is caught up with here.
            Err(broadcast::error::RecvError::Lagged(_)) => {
                if let Some(zones) = handle.newest_zones() {
                    send_all(socket, out.zones(&zones)).await?;
                }
            }
            Err(broadcast::error::RecvError::Closed) => return Ok(()),
        }
    }
}

fn counts_message(counts: &ZoneCounts) -> LiveMessage {
    LiveMessage::Counts {
        stamp: counts.stamp,
        zones: counts.zones.clone(),
    }
}

fn render(event: &LiveEvent, carries: Carries) -> Option<String> {
    let mode = match (carries, event) {
        (
            Carries::ZoneEvents,
            LiveEvent::Frame(_) | LiveEvent::Points { .. } | LiveEvent::Map(_),
        ) => return None,
        (Carries::ZoneEvents, _) => PointsMode::None,
        (Carries::Everything(mode), _) => mode,
    };
    let message = match event {
        LiveEvent::Frame(frame) => LiveMessage::Frame {
            stamp: frame.stamp,
            people: frame.people.clone(),
        },
        LiveEvent::Points {
            stamp,
            sensor_id,
            foreground,
            all,
            ..
        } => {
            let xy = match mode {
                PointsMode::None => return None,
                PointsMode::Foreground => foreground,
                PointsMode::All => all,
            };
            LiveMessage::Points {
                stamp: *stamp,
                sensor_id: sensor_id.clone(),
                xy: xy.clone(),
            }
        }
        LiveEvent::Map(map) => LiveMessage::Map {
            stamp: map.stamp,
            segments: map.segments.clone(),
        },
        LiveEvent::Session { session_id, state } => LiveMessage::Session {
            session_id: session_id.clone(),
            state: *state,
        },
        LiveEvent::Zone(event) => LiveMessage::Event {
            event: event.clone(),
        },
        LiveEvent::Counts(counts) => counts_message(counts),
        LiveEvent::Sensor {
            stamp,
            sensor_id,
            down,
        } => LiveMessage::Sensor {
            stamp: *stamp,
            sensor_id: sensor_id.clone(),
            state: if *down {
                SensorStatus::Down
            } else {
                SensorStatus::Up
            },
        },
        LiveEvent::SensorBump {
            stamp,
            sensor_id,
            bumped,
            offset,
        } => LiveMessage::SensorBump {
            stamp: *stamp,
            sensor_id: sensor_id.clone(),
            bumped: *bumped,
            offset_x_m: offset[0],
            offset_y_m: offset[1],
            offset_theta_rad: offset[2],
        },
        LiveEvent::Zones(_) => return None,
    };
    Some(message.to_json())
}
