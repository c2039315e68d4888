//! Room-bound `ingest` and `read` tokens (admin only).

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::{Principal, Scope, hash_token, new_secret, random_hex};
use super::body;
use super::error::{ApiError, ApiResult, FieldError, Problem};
use crate::store::{TokenRow, now_rfc3339};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_token, list_tokens))
        .routes(routes!(revoke_token))
}

/// A new token.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TokenCreate {
    /// `ingest` (post scans, open and close sessions of the room) or `read` (read the room).
    pub scope: String,
    pub room_id: String,
    /// What the token is for, 1–200 characters.
    pub name: String,
}

/// A token, without its secret.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TokenInfo {
    pub id: String,
    pub scope: String,
    pub room_id: String,
    pub name: String,
    pub created_at: String,
    /// RFC 3339, once revoked.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub revoked_at: Option<String>,
}

/// A token just made: the secret is shown this once.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TokenCreated {
    pub id: String,
    /// The secret, for `Authorization: Bearer <token>`. Only its hash is stored.
    pub token: String,
    pub scope: String,
    pub room_id: String,
    pub name: String,
    pub created_at: String,
}

/// Every token, without secrets.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TokenList {
    pub tokens: Vec<TokenInfo>,
}

impl From<TokenRow> for TokenInfo {
    fn from(t: TokenRow) -> Self {
        TokenInfo {
            id: t.id,
            scope: t.scope,
            room_id: t.room_id,
            name: t.name,
            created_at: t.created_at,
            revoked_at: t.revoked_at,
        }
    }
}

/// The scope of a token to be made, and what is wrong with it (its room aside, which
/// needs the store).
pub fn validate_token(create: &TokenCreate) -> (Option<Scope>, Vec<FieldError>) {
    let mut errors = Vec::new();
    let scope = Scope::parse(&create.scope);
    if scope.is_none() {
        errors.push(FieldError {
            pointer: "/scope".into(),
            detail: "must be `ingest` or `read`".into(),
        });
    }
    if create.name.trim().is_empty() || create.name.chars().count() > 200 {
        errors.push(FieldError {
            pointer: "/name".into(),
            detail: "must be 1 to 200 characters".into(),
        });
    }
    (scope, errors)
}

/// `token_body`: `POST /api/v1/tokens` on arbitrary bytes.
#[doc(hidden)]
pub fn fuzz_token_body(data: &[u8]) {
    let outcome = body::parse_json::<TokenCreate>(data).and_then(|create| {
        body::invalid_unless_empty("the token request is invalid", validate_token(&create).1)
    });
    body::fuzz_check_outcome(data, outcome);
}

/// Makes and stores a token; returns it with its secret. Shared by the API and `lidarspace token create`.
pub async fn make_token(
    store: &crate::store::Store,
    scope: Scope,
    room_id: &str,
    name: &str,
) -> ApiResult<TokenCreated> {
    let secret = new_secret()?;
    let row = TokenRow {
        id: format!("tok_{}", random_hex(8)?),
        scope: if scope == Scope::Ingest {
            "ingest"
        } else {
            "read"
        }
        .into(),
        room_id: room_id.into(),
        name: name.into(),
        created_at: now_rfc3339(),
        revoked_at: None,
    };
    store.create_token(&row, &hash_token(&secret)).await?;
    Ok(TokenCreated {
        id: row.id,
        token: secret,
        scope: row.scope,
        room_id: row.room_id,
        name: row.name,
        created_at: row.created_at,
    })
}

#[utoipa::path(post, path = "/api/v1/tokens", tag = "tokens", security(("bearer" = [])), request_body = TokenCreate,
    responses((status = 201, body = TokenCreated), (status = 400, body = Problem), (status = 401, body = Problem),
        (status = 403, body = Problem), (status = 415, body = Problem), (status = 422, body = Problem)))]
async fn create_token(
    State(state): State<AppState>,
    principal: Principal,
    headers: HeaderMap,
    raw: body::UnreadBody,
) -> ApiResult<(StatusCode, Json<TokenCreated>)> {
    principal.require_admin()?;
    let create: TokenCreate = body::json(&headers, &raw.read(state.config.max_body_bytes).await?)?;
    let (scope, mut errors) = validate_token(&create);
    if state.store.get_room(&create.room_id).await?.is_none() {
        errors.push(FieldError {
            pointer: "/room_id".into(),
            detail: format!("no room `{}`", create.room_id),
        });
    }
    let (Some(scope), true) = (scope, errors.is_empty()) else {
        return Err(ApiError::Invalid(
            "the token request is invalid".into(),
            errors,
        ));
    };
    let created = make_token(&state.store, scope, &create.room_id, &create.name).await?;
    Ok((StatusCode::CREATED, Json(created)))
}

#[utoipa::path(get, path = "/api/v1/tokens", tag = "tokens", security(("bearer" = [])),
    responses((status = 200, body = TokenList), (status = 401, body = Problem), (status = 403, body = Problem)))]
async fn list_tokens(
    State(state): State<AppState>,
    principal: Principal,
) -> ApiResult<Json<TokenList>> {
    principal.require_admin()?;
    let tokens = state.store.list_tokens().await?;
    Ok(Json(TokenList {
        tokens: tokens.into_iter().map(TokenInfo::from).collect(),
    }))
}

#[utoipa::path(delete, path = "/api/v1/tokens/{token_id}", tag = "tokens", security(("bearer" = [])),
    params(("token_id" = String, Path)),
    responses((status = 204, description = "Revoked"), (status = 401, body = Problem), (status = 403, body = Problem), (status = 404, body = Problem)))]
async fn revoke_token(
    State(state): State<AppState>,
    principal: Principal,
    Path(token_id): Path<String>,
) -> ApiResult<StatusCode> {
    principal.require_admin()?;
    if state.store.revoke_token(&token_id).await? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound(format!("no token `{token_id}`")))
    }
}
