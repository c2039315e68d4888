//! Errors as RFC 9457 problem details (`application/problem+json`).
//!
//! Internal causes are logged here, once, and never echoed to the client.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::store::StoreError;

pub use lidarspace_model::FieldError;

/// RFC 9457 problem details.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct Problem {
    /// A URI naming the kind of problem.
    #[serde(rename = "type")]
    pub kind: String,
    /// Short summary of the kind of problem.
    pub title: String,
    /// The HTTP status code.
    pub status: u16,
    /// What went wrong in this request.
    pub detail: String,
    /// Invalid fields, for validation errors.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub errors: Vec<FieldError>,
}

#[derive(Debug)]
pub enum ApiError {
    /// 400: the body is not well-formed.
    Malformed(String),
    /// 401: no or bad token.
    Unauthorized(String),
    /// 403: the token lacks the scope or the room.
    Forbidden(String),
    /// 404: no such resource.
    NotFound(String),
    /// 408: the request body did not arrive in time.
    RequestTimeout,
    /// 409: conflict with the resource's state.
    Conflict(String),
    /// 413: the body is larger than allowed.
    PayloadTooLarge(usize),
    /// 415: the content type is not accepted.
    UnsupportedMediaType(String),
    /// 422: well-formed but invalid, with the offending fields.
    Invalid(String, Vec<FieldError>),
    /// 429: too many requests; retry after the given seconds.
    TooManyRequests(u64),
    /// 503: temporarily unable (disk full, overloaded); retry after the given seconds.
    Unavailable(String, u64),
    /// 503 from a load limit (a room over its share): counted in a metric, not logged,
    /// since under a flood logging each would cost more than the refusal.
    Shed(String, u64),
    /// 503: free disk space is under `--min-free-disk`; the detail is shown (it
    /// tells the operator what to do) and not logged per request (the disk guard
    /// logs the change once).
    LowDisk(String, u64),
    /// 500: a bug or an unexpected failure; the cause is logged, not shown.
    Internal(String),
}

impl ApiError {
    pub fn invalid(pointer: impl Into<String>, detail: impl Into<String>) -> Self {
        let detail = detail.into();
        ApiError::Invalid(
            "the request is well-formed but invalid".into(),
            vec![FieldError {
                pointer: pointer.into(),
                detail,
            }],
        )
    }

    fn parts(&self) -> (StatusCode, &'static str, &'static str) {
        use ApiError::*;
        match self {
            Malformed(_) => (StatusCode::BAD_REQUEST, "malformed", "Malformed request"),
            Unauthorized(_) => (
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "Missing or bad token",
            ),
            Forbidden(_) => (StatusCode::FORBIDDEN, "forbidden", "Token lacks the scope"),
            NotFound(_) => (StatusCode::NOT_FOUND, "not-found", "Not found"),
            RequestTimeout => (
                StatusCode::REQUEST_TIMEOUT,
                "request-timeout",
                "Request timeout",
            ),
            Conflict(_) => (StatusCode::CONFLICT, "conflict", "Conflict"),
            PayloadTooLarge(_) => (
                StatusCode::PAYLOAD_TOO_LARGE,
                "payload-too-large",
                "Payload too large",
            ),
            UnsupportedMediaType(_) => (
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported-media-type",
                "Unsupported media type",
            ),
            Invalid(..) => (
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid",
                "Invalid request",
            ),
            TooManyRequests(_) => (
                StatusCode::TOO_MANY_REQUESTS,
                "too-many-requests",
                "Too many requests",
            ),
            Unavailable(..) | Shed(..) => (
                StatusCode::SERVICE_UNAVAILABLE,
                "unavailable",
                "Service unavailable",
            ),
            LowDisk(..) => (
                StatusCode::SERVICE_UNAVAILABLE,
                "low-disk",
                "Free disk space low",
            ),
            Internal(_) => (
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                "Internal error",
            ),
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        if e.is_unavailable() {
            ApiError::Unavailable(format!("the database is unavailable: {e}"), 1)
        } else {
            ApiError::Internal(e.to_string())
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, kind, title) = self.parts();
        let mut errors = Vec::new();
        let mut retry_after = None;
        let detail = match self {
            ApiError::Malformed(d)
            | ApiError::Unauthorized(d)
            | ApiError::Forbidden(d)
            | ApiError::NotFound(d)
            | ApiError::Conflict(d)
            | ApiError::UnsupportedMediaType(d) => d,
            ApiError::RequestTimeout => "the request body did not arrive in time".into(),
            ApiError::PayloadTooLarge(limit) => {
                format!("the body exceeds the limit of {limit} bytes")
            }
            ApiError::Invalid(d, e) => {
                errors = e;
                d
            }
            ApiError::TooManyRequests(after) => {
                retry_after = Some(after);
                "too many requests; retry later".into()
            }
            ApiError::Unavailable(d, after) => {
                tracing::warn!(detail = %d, "answering 503");
                retry_after = Some(after);
                "the service cannot take this request now; retry later".into()
            }
            ApiError::Shed(d, after) | ApiError::LowDisk(d, after) => {
                retry_after = Some(after);
                d
            }
            ApiError::Internal(cause) => {
                tracing::error!(%cause, "internal error");
                "an internal error occurred".into()
            }
        };
        problem_response(status, kind, title, detail, errors, retry_after)
    }
}

pub fn problem_response(
    status: StatusCode,
    kind: &str,
    title: &str,
    detail: String,
    errors: Vec<FieldError>,
    retry_after: Option<u64>,
) -> Response {
    let problem = Problem {
        kind: format!("https://lidarspace.dev/problems/{kind}"),
        title: title.into(),
        status: status.as_u16(),
        detail,
        errors,
    };
    let body = serde_json::to_vec(&problem).unwrap_or_default();
    let mut response = (status, body).into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/problem+json"),
    );
    if let Some(after) = retry_after {
        response
            .headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from(after));
    }
    response
}

pub type ApiResult<T> = Result<T, ApiError>;
