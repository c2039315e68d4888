//! Reading request bodies: content type, size limit, and JSON with pointers to the bad field.

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::http::{HeaderMap, StatusCode, header};
use serde::de::DeserializeOwned;

use super::error::{ApiError, FieldError};
use crate::wire::WireError;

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

/// The raw body, with the size limit and a stalled body turned into problems.
pub fn bytes(body: Result<Bytes, BytesRejection>, limit: usize) -> Result<Bytes, ApiError> {
    body.map_err(|rejection| match rejection.status() {
        StatusCode::PAYLOAD_TOO_LARGE => ApiError::PayloadTooLarge(limit),
        StatusCode::REQUEST_TIMEOUT => ApiError::RequestTimeout,
        _ if timed_out(&rejection) => ApiError::RequestTimeout,
        _ => ApiError::Malformed(format!(
            "the body could not be read: {}",
            rejection.body_text()
        )),
    })
}

/// Whether the body failed because its deadline passed (axum reports that as an unknown body error).
fn timed_out(rejection: &BytesRejection) -> bool {
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(rejection);
    while let Some(e) = cause {
        if e.is::<tower_http::timeout::TimeoutError>() {
            return true;
        }
        cause = e.source();
    }
    false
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

/// Beam values read as `f64` and narrowed to `f32`: a number beyond `f32` becomes
/// infinite, which validation then reports at its pointer together with every other
/// problem of the body. (Read as `f32` directly, exact float parsing would stop the
/// whole body at the first such number.)
pub fn beams_f32<'de, D>(deserializer: D) -> Result<Vec<Option<f32>>, D::Error>
where
    D: serde::Deserializer<'de>,
{
    struct Beams;
    impl<'de> serde::de::Visitor<'de> for Beams {
        type Value = Vec<Option<f32>>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an array of numbers or nulls")
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(
            self,
            mut seq: A,
        ) -> Result<Self::Value, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 16));
            while let Some(v) = seq.next_element::<Option<f64>>()? {
                out.push(v.map(|v| v as f32));
            }
            Ok(out)
        }
    }
    deserializer.deserialize_seq(Beams)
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
