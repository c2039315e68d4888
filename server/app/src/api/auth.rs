//! Bearer tokens: who is asking, and whether they may.
//!
//! The admin token comes from the command line; `ingest` and `read` tokens are
//! bound to one room and stored only as SHA-256 hashes. Every comparison of a
//! hash is constant-time.

use axum::extract::FromRequestParts;
use axum::http::header;
use axum::http::request::Parts;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use super::AppState;
use super::error::ApiError;

/// The scope of a room-bound token.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scope {
    Ingest,
    Read,
}

impl Scope {
    pub fn parse(s: &str) -> Option<Scope> {
        match s {
            "ingest" => Some(Scope::Ingest),
            "read" => Some(Scope::Read),
            _ => None,
        }
    }
}

/// The caller, authenticated.
#[derive(Clone, Debug)]
pub enum Principal {
    Admin,
    Room {
        token_id: String,
        scope: Scope,
        room_id: String,
    },
}

impl Principal {
    pub fn require_admin(&self) -> Result<(), ApiError> {
        match self {
            Principal::Admin => Ok(()),
            Principal::Room { .. } => Err(ApiError::Forbidden(
                "this route needs the admin token".into(),
            )),
        }
    }

    /// Reading a room: admin, or a read token of that room.
    pub fn require_read(&self, room_id: &str) -> Result<(), ApiError> {
        self.require(Scope::Read, room_id)
    }

    /// Posting scans and opening or closing sessions: admin, or an ingest token of that room.
    pub fn require_ingest(&self, room_id: &str) -> Result<(), ApiError> {
        self.require(Scope::Ingest, room_id)
    }

    fn require(&self, wanted: Scope, room: &str) -> Result<(), ApiError> {
        match self {
            Principal::Admin => Ok(()),
            Principal::Room { scope, room_id, .. } => {
                if *scope != wanted {
                    Err(ApiError::Forbidden(
                        format!("this route needs the {wanted:?} scope").to_lowercase(),
                    ))
                } else if room_id != room {
                    Err(ApiError::Forbidden(
                        "the token belongs to another room".into(),
                    ))
                } else {
                    Ok(())
                }
            }
        }
    }

    /// The room a room-bound token is limited to (None for admin).
    pub fn room_limit(&self) -> Option<&str> {
        match self {
            Principal::Admin => None,
            Principal::Room { room_id, .. } => Some(room_id),
        }
    }
}

pub fn hash_token(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

/// A new secret: 32 random bytes, hex, with a prefix that makes leaked tokens easy to grep for.
pub fn new_secret() -> Result<String, ApiError> {
    Ok(format!("lds_{}", random_hex(32)?))
}

/// Random hex from the operating system's generator (see [`crate::ids`]).
pub fn random_hex(bytes: usize) -> Result<String, ApiError> {
    crate::ids::random_hex(bytes).map_err(|e| ApiError::Internal(format!("random: {e}")))
}

/// Checks a presented secret against the admin token and the stored tokens; an
/// unknown one is remembered with its client address (see `auth_failures`).
pub async fn authenticate(
    state: &AppState,
    secret: &str,
    client: Option<std::net::IpAddr>,
) -> Result<Principal, ApiError> {
    let hash = hash_token(secret);
    if bool::from(hash.ct_eq(&state.admin_hash)) {
        return Ok(Principal::Admin);
    }
    match state.store.token_by_hash(&hash).await? {
        Some((row, stored)) if bool::from(stored.as_slice().ct_eq(&hash)) => {
            let scope = Scope::parse(&row.scope).ok_or_else(|| {
                ApiError::Internal(format!("token {} has scope {}", row.id, row.scope))
            })?;
            Ok(Principal::Room {
                token_id: row.id,
                scope,
                room_id: row.room_id,
            })
        }
        _ => {
            state.metrics.auth_failures.inc();
            state
                .limits
                .auth_failures
                .record(hash, client, std::time::Instant::now());
            state.limits.forget(&hash);
            Err(ApiError::Unauthorized(
                "the token is unknown or revoked".into(),
            ))
        }
    }
}

/// The client address of a request, for `authenticate`.
pub fn client_ip(parts: &Parts) -> Option<std::net::IpAddr> {
    crate::connections::client_of(&parts.extensions).map(|a| a.ip())
}

/// The bearer secret of a request, if any.
pub fn bearer(parts: &Parts) -> Result<Option<&str>, ApiError> {
    let Some(value) = parts.headers.get(header::AUTHORIZATION) else {
        return Ok(None);
    };
    let value = value
        .to_str()
        .map_err(|_| ApiError::Unauthorized("the Authorization header is not text".into()))?;
    match value.split_once(' ') {
        Some((scheme, secret))
            if scheme.eq_ignore_ascii_case("bearer") && !secret.trim().is_empty() =>
        {
            Ok(Some(secret.trim()))
        }
        _ => Err(ApiError::Unauthorized(
            "expected `Authorization: Bearer <token>`".into(),
        )),
    }
}

impl FromRequestParts<AppState> for Principal {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        match bearer(parts)? {
            Some(secret) => authenticate(state, secret, client_ip(parts)).await,
            None => Err(ApiError::Unauthorized(
                "this route needs `Authorization: Bearer <token>`".into(),
            )),
        }
    }
}
