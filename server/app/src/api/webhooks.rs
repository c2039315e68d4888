//! A room's webhook subscriptions (admin only: they hold URLs and secrets) and
//! their deliveries, dead letters included. Sending is [`crate::webhooks`].

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::{Principal, random_hex};
use super::body;
use super::error::{ApiError, ApiResult, Problem};
use super::rooms::room_or_404;
use crate::store::now_rfc3339;
use crate::store::webhooks::{DeliveryRow, DeliveryState, WebhookRow};

/// Most subscriptions a room may have.
pub const MAX_WEBHOOKS_PER_ROOM: usize = 16;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_webhook, list_webhooks))
        .routes(routes!(delete_webhook))
        .routes(routes!(list_deliveries))
}

/// A new subscription.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WebhookCreate {
    /// Where to POST each zone event: an `http://` URL of at most 2000 characters.
    pub url: String,
}

/// A subscription; `secret` only in the answer that created it.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Webhook {
    pub id: String,
    pub room_id: String,
    pub url: String,
    /// The HMAC-SHA256 key of `X-Lidarspace-Signature`; shown once, at creation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub secret: Option<String>,
    /// RFC 3339.
    pub created_at: String,
    /// Deliveries waiting (for their first attempt or a retry).
    pub pending: i64,
    /// Deliveries acknowledged (kept an hour).
    pub delivered: i64,
    /// Deliveries given up after every attempt failed (dead letters; the newest 10000 kept).
    pub dead: i64,
}

/// A room's subscriptions.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct WebhookList {
    pub webhooks: Vec<Webhook>,
}

/// One event's delivery to one subscription.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Delivery {
    pub id: i64,
    /// The zone event's id, sent as `Idempotency-Key`.
    pub event_id: String,
    /// `pending`, `delivered` or `dead`.
    pub state: String,
    pub attempts: i64,
    /// The last failure, e.g. `answered 500` or `not reached: ...`.
    pub last_error: Option<String>,
    /// Unix seconds of the next attempt (pending ones).
    pub next_attempt_at: Option<f64>,
}

impl From<DeliveryRow> for Delivery {
    fn from(d: DeliveryRow) -> Self {
        Self {
            id: d.id,
            event_id: d.event_id,
            state: d.state.as_str().to_string(),
            attempts: d.attempts,
            last_error: d.last_error,
            next_attempt_at: (d.state == DeliveryState::Pending).then_some(d.next_attempt_at),
        }
    }
}

/// A subscription's deliveries, newest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct DeliveryList {
    pub deliveries: Vec<Delivery>,
}

/// Which deliveries.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct DeliveryParams {
    /// `pending`, `delivered` or `dead`; all when absent.
    pub state: Option<String>,
    /// At most this many, 1 to 1000 (default 100).
    pub limit: Option<i64>,
}

async fn webhook_out(state: &AppState, row: WebhookRow, secret: bool) -> ApiResult<Webhook> {
    let counts = state.store.delivery_counts(&row.id).await?;
    Ok(Webhook {
        id: row.id,
        room_id: row.room_id,
        url: row.url,
        secret: secret.then_some(row.secret),
        created_at: row.created_at,
        pending: counts.pending,
        delivered: counts.delivered,
        dead: counts.dead,
    })
}

#[utoipa::path(post, path = "/api/v1/rooms/{room_id}/webhooks", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path)), request_body = WebhookCreate,
    description = "Subscribes a URL to the room's zone events. Each event is POSTed as \
        `{\"room_id\", \"session_id\", \"event\"}` with `Idempotency-Key: <event id>`, `X-Lidarspace-Timestamp: <unix s>` and \
        `X-Lidarspace-Signature: sha256=<hex HMAC-SHA256 of \"{timestamp}.{body}\" with the secret>`; any 2xx acknowledges it. \
        Failures are retried with exponential backoff until the delivery is dead.",
    responses((status = 201, body = Webhook, description = "Created; the secret is shown only here"),
        (status = 400, body = Problem), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 409, body = Problem), (status = 415, body = Problem), (status = 422, body = Problem)))]
async fn create_webhook(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<Webhook>)> {
    principal.require_admin()?;
    room_or_404(&state, &room_id).await?;
    let create: WebhookCreate =
        body::json(&headers, &raw.read(state.config.max_body_bytes).await?)?;
    let url = reqwest::Url::parse(&create.url)
        .map_err(|e| ApiError::invalid("/url", format!("is not a URL: {e}")))?;
    // Only plain HTTP: the server is built without TLS (see the README).
    if url.scheme() != "http" || url.host_str().is_none() || create.url.len() > 2000 {
        return Err(ApiError::invalid(
            "/url",
            "must be an http:// URL with a host, at most 2000 characters",
        ));
    }
    if state.store.webhooks(&room_id).await?.len() >= MAX_WEBHOOKS_PER_ROOM {
        return Err(ApiError::Conflict(format!(
            "the room already has the maximum of {MAX_WEBHOOKS_PER_ROOM} webhooks"
        )));
    }
    let row = WebhookRow {
        id: format!("whk_{}", random_hex(10)?),
        room_id,
        url: create.url,
        secret: format!("whsec_{}", random_hex(24)?),
        created_at: now_rfc3339(),
    };
    state.store.create_webhook(&row).await?;
    Ok((
        StatusCode::CREATED,
        Json(webhook_out(&state, row, true).await?),
    ))
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/webhooks", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path)),
    responses((status = 200, body = WebhookList), (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn list_webhooks(
    State(state): State<AppState>,
    principal: Principal,
    Path(room_id): Path<String>,
) -> ApiResult<Json<WebhookList>> {
    principal.require_admin()?;
    room_or_404(&state, &room_id).await?;
    let mut webhooks = Vec::new();
    for row in state.store.webhooks(&room_id).await? {
        webhooks.push(webhook_out(&state, row, false).await?);
    }
    Ok(Json(WebhookList { webhooks }))
}

#[utoipa::path(delete, path = "/api/v1/rooms/{room_id}/webhooks/{webhook_id}", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path), ("webhook_id" = String, Path)),
    responses((status = 204, description = "Deleted with its outbox"), (status = 401, body = Problem),
        (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn delete_webhook(
    State(state): State<AppState>,
    principal: Principal,
    Path((room_id, webhook_id)): Path<(String, String)>,
) -> ApiResult<StatusCode> {
    principal.require_admin()?;
    if state.store.delete_webhook(&room_id, &webhook_id).await? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound(format!(
            "no webhook `{webhook_id}` in room `{room_id}`"
        )))
    }
}

#[utoipa::path(get, path = "/api/v1/rooms/{room_id}/webhooks/{webhook_id}/deliveries", tag = "zones", security(("bearer" = [])),
    params(("room_id" = String, Path), ("webhook_id" = String, Path), DeliveryParams),
    responses((status = 200, body = DeliveryList), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 422, body = Problem)))]
async fn list_deliveries(
    State(state): State<AppState>,
    principal: Principal,
    Path((room_id, webhook_id)): Path<(String, String)>,
    params: Result<Query<DeliveryParams>, QueryRejection>,
) -> ApiResult<Json<DeliveryList>> {
    principal.require_admin()?;
    let Query(params) = params.map_err(|e| ApiError::invalid("", e.body_text()))?;
    if state.store.webhook(&room_id, &webhook_id).await?.is_none() {
        return Err(ApiError::NotFound(format!(
            "no webhook `{webhook_id}` in room `{room_id}`"
        )));
    }
    let wanted = match params.state.as_deref() {
        None => None,
        Some(s) => Some(DeliveryState::parse(s).ok_or_else(|| {
            ApiError::invalid("/state", "must be `pending`, `delivered` or `dead`")
        })?),
    };
    let limit = params.limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(ApiError::invalid("/limit", "must be 1 to 1000"));
    }
    let deliveries = state
        .store
        .deliveries(&webhook_id, wanted, limit)
        .await?
        .into_iter()
        .map(Delivery::from)
        .collect();
    Ok(Json(DeliveryList { deliveries }))
}
