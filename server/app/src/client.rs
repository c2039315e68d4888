//! The one REST client of every CLI command that talks to a server (`replay`,
//! `import`, `demo` and its simulated gateway): bearer auth, JSON calls, scan
//! batches posted with retries, and one error type, [`ClientError`], that prints a
//! problem+json answer's status, title, detail and field pointers.

use std::time::Duration;

use serde::de::DeserializeOwned;
use serde_json::Value;

/// First retry delay of a scan batch; doubles up to [`MAX_RETRY_DELAY`].
const FIRST_RETRY_DELAY: Duration = Duration::from_millis(200);
const MAX_RETRY_DELAY: Duration = Duration::from_secs(30);
/// Most field errors of a problem printed.
const MAX_POINTERS_SHOWN: usize = 5;

/// Why a call to the server failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No answer (connection refused, reset, timed out).
    #[error("{path}: {source}")]
    Transport {
        path: String,
        #[source]
        source: reqwest::Error,
    },
    /// A non-2xx answer, with the problem it carried (RFC 9457).
    #[error("{path}: {status}: {}", problem_line(.title, .detail, .errors))]
    Problem {
        path: String,
        status: reqwest::StatusCode,
        title: Option<String>,
        detail: String,
        /// (JSON pointer, detail) per invalid field.
        errors: Vec<(String, String)>,
    },
    /// A 2xx answer that is not what the API promises.
    #[error("{path}: unexpected answer: {detail}")]
    Unexpected { path: String, detail: String },
    /// A downloaded body could not be written.
    #[error("{file}: {source}")]
    File {
        file: String,
        #[source]
        source: std::io::Error,
    },
    /// Gave up on a scan batch after retrying.
    #[error("{path}: giving up after {retries} retries: {last}")]
    GaveUp {
        path: String,
        retries: u32,
        last: String,
    },
}

fn problem_line(title: &Option<String>, detail: &str, errors: &[(String, String)]) -> String {
    let mut out = match title {
        Some(title) if !detail.is_empty() => format!("{title}: {detail}"),
        Some(title) => title.clone(),
        None => detail.to_string(),
    };
    for (pointer, detail) in errors.iter().take(MAX_POINTERS_SHOWN) {
        out.push_str(&format!("; {pointer}: {detail}"));
    }
    if errors.len() > MAX_POINTERS_SHOWN {
        out.push_str(&format!("; and {} more", errors.len() - MAX_POINTERS_SHOWN));
    }
    out
}

impl ClientError {
    /// The error of a non-2xx answer whose body is `text` (problem+json, or anything).
    fn from_answer(path: &str, status: reqwest::StatusCode, text: &str) -> ClientError {
        let (title, detail, errors) = match serde_json::from_str::<Value>(text) {
            Ok(problem) if problem.is_object() => (
                problem["title"].as_str().map(str::to_string),
                problem["detail"].as_str().unwrap_or("").to_string(),
                problem["errors"]
                    .as_array()
                    .map(|errors| {
                        errors
                            .iter()
                            .map(|e| {
                                let text = |key: &str| e[key].as_str().unwrap_or("?").to_string();
                                (text("pointer"), text("detail"))
                            })
                            .collect()
                    })
                    .unwrap_or_default(),
            ),
            _ => (None, text.chars().take(300).collect(), Vec::new()),
        };
        ClientError::Problem {
            path: path.to_string(),
            status,
            title,
            detail,
            errors,
        }
    }
}

/// A server and the token to call it with.
#[derive(Clone)]
pub struct ApiClient {
    base: String,
    token: String,
    http: reqwest::Client,
}

impl ApiClient {
    pub fn new(server: &str, token: &str) -> Result<ApiClient, ClientError> {
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(120))
            .build()
            .map_err(|source| ClientError::Transport {
                path: server.to_string(),
                source,
            })?;
        Ok(ApiClient {
            base: server.trim_end_matches('/').to_string(),
            token: token.to_string(),
            http,
        })
    }

    /// The same server with another token.
    pub fn with_token(&self, token: &str) -> ApiClient {
        ApiClient {
            token: token.to_string(),
            ..self.clone()
        }
    }

    /// One JSON request; a non-2xx answer is a [`ClientError::Problem`].
    pub async fn call(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> Result<Value, ClientError> {
        let mut request = self
            .http
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.token);
        if let Some(body) = body {
            request = request.json(&body);
        }
        let transport = |source| ClientError::Transport {
            path: path.to_string(),
            source,
        };
        let answer = request.send().await.map_err(transport)?;
        let status = answer.status();
        let text = answer.text().await.map_err(transport)?;
        if !status.is_success() {
            return Err(ClientError::from_answer(path, status, &text));
        }
        Ok(serde_json::from_str(&text).unwrap_or(Value::Null))
    }

    /// Streams a GET's body into `file` (created or truncated); returns the bytes written.
    /// No overall timeout: an export of a long session takes as long as it takes.
    pub async fn download(&self, path: &str, file: &std::path::Path) -> Result<u64, ClientError> {
        use std::io::Write;
        let transport = |source| ClientError::Transport {
            path: path.to_string(),
            source,
        };
        let io = |source| ClientError::File {
            file: file.display().to_string(),
            source,
        };
        let mut answer = self
            .http
            .get(format!("{}{path}", self.base))
            .bearer_auth(&self.token)
            .timeout(Duration::from_secs(7 * 24 * 3600))
            .send()
            .await
            .map_err(transport)?;
        let status = answer.status();
        if !status.is_success() {
            let text = answer.text().await.map_err(transport)?;
            return Err(ClientError::from_answer(path, status, &text));
        }
        let mut out = std::io::BufWriter::new(std::fs::File::create(file).map_err(io)?);
        let mut written = 0u64;
        while let Some(piece) = answer.chunk().await.map_err(transport)? {
            out.write_all(&piece).map_err(io)?;
            written += piece.len() as u64;
        }
        out.flush().map_err(io)?;
        Ok(written)
    }

    /// Posts one scan batch, retrying connection errors, 5xx and 429 with backoff
    /// (as `Retry-After` says, when it does); returns the answer and the retries it took.
    pub async fn post_scans<T: DeserializeOwned>(
        &self,
        path: &str,
        body: Vec<u8>,
        content_type: &'static str,
        max_retries: u32,
    ) -> Result<(T, u32), ClientError> {
        let body = bytes::Bytes::from(body);
        let mut delay = FIRST_RETRY_DELAY;
        let mut retries = 0u32;
        loop {
            let sent = self
                .http
                .post(format!("{}{path}", self.base))
                .bearer_auth(&self.token)
                .header(reqwest::header::CONTENT_TYPE, content_type)
                .body(body.clone())
                .send()
                .await;
            let (wait, why) = match sent {
                Ok(answer) => {
                    let status = answer.status();
                    let retry_after = answer
                        .headers()
                        .get(reqwest::header::RETRY_AFTER)
                        .and_then(|v| v.to_str().ok())
                        .and_then(|v| v.trim().parse::<u64>().ok())
                        .map(Duration::from_secs);
                    let text = answer.text().await.unwrap_or_default();
                    if status.is_success() {
                        let ack =
                            serde_json::from_str(&text).map_err(|_| ClientError::Unexpected {
                                path: path.to_string(),
                                detail: text.chars().take(300).collect(),
                            })?;
                        return Ok((ack, retries));
                    }
                    let problem = ClientError::from_answer(path, status, &text);
                    if !(status.is_server_error()
                        || status == reqwest::StatusCode::TOO_MANY_REQUESTS)
                    {
                        return Err(problem);
                    }
                    (retry_after.unwrap_or(delay), problem.to_string())
                }
                Err(e) => (delay, e.to_string()),
            };
            if retries >= max_retries {
                return Err(ClientError::GaveUp {
                    path: path.to_string(),
                    retries,
                    last: why,
                });
            }
            retries += 1;
            tracing::warn!(%path, retry = retries, wait_s = wait.as_secs_f64(), %why, "retrying a scan batch");
            tokio::time::sleep(wait).await;
            delay = (delay * 2).min(MAX_RETRY_DELAY);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_problem_prints_its_status_title_detail_and_pointers() {
        let body = r#"{"type":"about:blank","title":"Unprocessable Entity","status":422,
            "detail":"the batch is invalid","errors":[{"pointer":"/scans/0/ranges","detail":"has 3 beams"}]}"#;
        let e =
            ClientError::from_answer("/api/v1/x", reqwest::StatusCode::UNPROCESSABLE_ENTITY, body);
        let text = e.to_string();
        assert!(text.contains("422"), "{text}");
        assert!(
            text.contains("Unprocessable Entity: the batch is invalid"),
            "{text}"
        );
        assert!(text.contains("/scans/0/ranges: has 3 beams"), "{text}");
        let plain =
            ClientError::from_answer("/x", reqwest::StatusCode::BAD_GATEWAY, "upstream down");
        assert!(plain.to_string().ends_with("upstream down"), "{plain}");
    }
}
