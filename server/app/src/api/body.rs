//! Reading request bodies: content type, size limit, and JSON with pointers to the bad field.

use axum::body::Bytes;
use axum::http::{HeaderMap, header};
use serde::de::DeserializeOwned;

use super::error::{ApiError, FieldError};
use crate::wire::WireError;

pub use lidarspace_model::wire::beams_f32;

/// Whether the request declares a JSON body (`application/json` or any `+json`).
pub fn is_json(headers: &HeaderMap) -> bool {
    content_type(headers).is_some_and(|ct| ct == "application/json" || ct.ends_with("+json"))
}

/// The media type of the request without parameters, lower-case.
pub fn content_type(headers: &HeaderMap) -> Option<String> {
    let value = headers.get(header::CONTENT_TYPE)?.to_str().ok()?;
    Some(
        value
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase(),
    )
}

/// A request body not read yet. Handlers read it after checking the caller's scope,
/// so a token without the scope (or a room's) cannot make the server read megabytes.
pub struct UnreadBody(axum::body::Body);

impl<S: Send + Sync> axum::extract::FromRequest<S> for UnreadBody {
    type Rejection = std::convert::Infallible;

    async fn from_request(request: axum::extract::Request, _: &S) -> Result<Self, Self::Rejection> {
        Ok(UnreadBody(request.into_body()))
    }
}

impl UnreadBody {
    /// The whole body, at most `limit` bytes (413 beyond; 408 when it stalls).
    pub async fn read(self, limit: usize) -> Result<Bytes, ApiError> {
        axum::body::to_bytes(self.0, limit).await.map_err(|e| {
            let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(&e);
            while let Some(c) = cause {
                if c.is::<http_body_util::LengthLimitError>() {
                    return ApiError::PayloadTooLarge(limit);
                }
                if c.is::<tower_http::timeout::TimeoutError>() {
                    return ApiError::RequestTimeout;
                }
                cause = c.source();
            }
            ApiError::Malformed(format!("the body could not be read: {e}"))
        })
    }
}

/// Parses a JSON body. Syntax errors (including `NaN`) are 400; a well-formed body of
/// the wrong shape is 422 with a JSON Pointer to the field.
pub fn json<T: DeserializeOwned>(headers: &HeaderMap, body: &[u8]) -> Result<T, ApiError> {
    if !is_json(headers) {
        return Err(ApiError::UnsupportedMediaType(
            "expected `Content-Type: application/json`".into(),
        ));
    }
    parse_json(body)
}

pub fn parse_json<T: DeserializeOwned>(body: &[u8]) -> Result<T, ApiError> {
    crate::wire::parse_json(body).map_err(ApiError::from)
}

/// A fuzz target's check of what a request body came to: accepted, a 400 with a
/// message, or a 422 whose pointers lead into the body (or, for a missing field, to
/// its parent); never another status, never a panic.
#[doc(hidden)]
pub fn fuzz_check_outcome(data: &[u8], outcome: Result<(), ApiError>) {
    match outcome {
        Ok(()) => {}
        Err(ApiError::Malformed(detail)) => assert!(!detail.is_empty()),
        Err(ApiError::Invalid(detail, errors)) => {
            assert!(!detail.is_empty() && !errors.is_empty());
            let Ok(value) = serde_json::from_slice::<serde_json::Value>(data) else {
                return;
            };
            // serde also reads a struct from an array; pointers then name the object form.
            if !value.is_object() {
                return;
            }
            for e in &errors {
                let parent = e.pointer.rsplit_once('/').map_or("", |(p, _)| p);
                assert!(
                    value.pointer(&e.pointer).is_some() || value.pointer(parent).is_some(),
                    "pointer {} is not in the body: {}",
                    e.pointer,
                    e.detail
                );
            }
        }
        Err(other) => panic!("a body can only be 400 or 422, got {other:?}"),
    }
}

/// Field errors as a 422, or nothing.
pub fn invalid_unless_empty(title: &str, errors: Vec<FieldError>) -> Result<(), ApiError> {
    if errors.is_empty() {
        Ok(())
    } else {
        Err(ApiError::Invalid(title.into(), errors))
    }
}

impl From<WireError> for ApiError {
    fn from(e: WireError) -> ApiError {
        match e {
            WireError::Malformed(detail) => ApiError::Malformed(detail),
            WireError::Invalid { pointer, detail } => ApiError::Invalid(
                "the body does not match the schema".into(),
                vec![FieldError { pointer, detail }],
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize, Debug)]
    #[allow(dead_code)]
    struct Batch {
        scans: Vec<Item>,
    }
    #[derive(serde::Deserialize, Debug)]
    #[allow(dead_code)]
    struct Item {
        ranges: Vec<Option<f32>>,
    }

    #[test]
    fn nan_is_malformed_and_wrong_types_point_at_the_field() {
        assert!(matches!(
            parse_json::<Batch>(br#"{"scans":[{"ranges":[NaN]}]}"#),
            Err(ApiError::Malformed(_))
        ));
        match parse_json::<Batch>(br#"{"scans":[{"ranges":[1]},{"ranges":["x"]}]}"#) {
            Err(ApiError::Invalid(_, errors)) => assert_eq!(errors[0].pointer, "/scans/1/ranges/0"),
            other => panic!("expected 422, got {other:?}"),
        }
    }
}
