//! The uploader: posts the spool's records in order as binary scan batches and frees
//! them on 202. Connection errors, 408, 429, 5xx and auth or room errors (which an
//! operator can fix) are retried with exponential backoff, honouring `Retry-After`; a
//! resend is safe because the server ignores duplicate `(sensor_id, stamp)`. A batch the
//! server rejects as invalid (400, 413, 415, 422) will never be accepted: it is logged,
//! counted and freed so it cannot block the spool.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::histogram::Histogram;
use tokio::sync::{Notify, watch};

use crate::spool::Spool;

/// Bytes of the binary batch header (`LSB1` + u32 scan count) that each spooled
/// one-scan batch starts with.
const BATCH_HEADER_BYTES: usize = 8;

/// Where and how to post.
#[derive(Clone, Debug)]
pub struct UploaderConfig {
    /// e.g. `http://127.0.0.1:8080`.
    pub server: String,
    pub room_id: String,
    /// The ingest token (never logged).
    pub token: String,
    /// Most scans in one POST.
    pub max_scans_per_post: usize,
    /// Payload bytes after which a POST is closed.
    pub max_bytes_per_post: usize,
    /// How long SIGTERM lets the spool drain.
    pub drain_timeout: Duration,
    /// The binary batch media type.
    pub content_type: String,
}

/// The uploader's metrics.
#[derive(Clone, Debug)]
pub struct UploadStats {
    /// Scans the server acknowledged with 202.
    pub scans_posted: Counter,
    /// Scans freed because the server rejected them as invalid.
    pub scans_rejected: Counter,
    /// POSTs that will be retried.
    pub post_retries: Counter,
    /// Seconds from sending a POST to its answer.
    pub post_latency: Histogram,
}

impl Default for UploadStats {
    fn default() -> Self {
        UploadStats {
            scans_posted: Counter::default(),
            scans_rejected: Counter::default(),
            post_retries: Counter::default(),
            post_latency: Histogram::new([
                0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 5.0,
            ]),
        }
    }
}

/// Joins one-scan binary batches into one batch: the layout is a header and the scans
/// one after another, so the scans' bytes are copied unchanged under a new count.
pub fn join_batches(batches: &[Vec<u8>]) -> Option<Vec<u8>> {
    let first = batches.first()?;
    let mut out = Vec::with_capacity(batches.iter().map(Vec::len).sum());
    out.extend_from_slice(first.get(..4)?);
    out.extend_from_slice(&(batches.len() as u32).to_le_bytes());
    for b in batches {
        if b.get(4..8) != Some(&1u32.to_le_bytes()[..]) {
            return None;
        }
        out.extend_from_slice(b.get(BATCH_HEADER_BYTES..)?);
    }
    Some(out)
}

/// What to do after one POST.
enum Outcome {
    Accepted,
    Rejected(String),
    Retry(Option<Duration>, String),
}

/// Posts until `shutdown` is set and then drains for at most `drain_timeout`.
pub async fn run(
    spool: Arc<Mutex<Spool>>,
    pushed: Arc<Notify>,
    config: UploaderConfig,
    stats: UploadStats,
    mut shutdown: watch::Receiver<bool>,
) {
    let client = match reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
    {
        Ok(c) => c,
        Err(e) => {
            tracing::error!("no HTTP client: {e}");
            return;
        }
    };
    let url = format!(
        "{}/api/v1/rooms/{}/scans",
        config.server.trim_end_matches('/'),
        config.room_id
    );
    let mut backoff = Duration::from_millis(100);
    let mut drain_until: Option<Instant> = None;
    loop {
        if drain_until.is_none() && *shutdown.borrow() {
            drain_until = Some(Instant::now() + config.drain_timeout);
        }
        if drain_until.is_some_and(|t| Instant::now() >= t) {
            return;
        }
        let peeked = match spool.lock() {
            Ok(s) => s.peek(config.max_scans_per_post, config.max_bytes_per_post),
            Err(_) => return,
        };
        let peeked = match peeked {
            Ok(p) => p,
            Err(e) => {
                tracing::error!("spool read failed: {e}");
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        let Some(end) = peeked.end else {
            if drain_until.is_some() {
                return;
            }
            tokio::select! {
                _ = pushed.notified() => {}
                _ = tokio::time::sleep(Duration::from_millis(200)) => {}
                _ = shutdown.changed() => {}
            }
            continue;
        };
        let count = peeked.payloads.len() as u64;
        let outcome = match join_batches(&peeked.payloads) {
            None => Outcome::Rejected("a spool record is not a one-scan binary batch".into()),
            Some(body) => post(&client, &url, &config, body, &stats).await,
        };
        match outcome {
            Outcome::Accepted | Outcome::Rejected(_) => {
                if let Outcome::Rejected(detail) = &outcome {
                    tracing::error!("server rejected {count} scans, dropping them: {detail}");
                    stats.scans_rejected.inc_by(count);
                } else {
                    stats.scans_posted.inc_by(count);
                }
                backoff = Duration::from_millis(100);
                let acked = spool.lock().map(|mut s| s.ack(end));
                if let Ok(Err(e)) = acked {
                    tracing::error!("spool acknowledge failed: {e}");
                }
            }
            Outcome::Retry(retry_after, why) => {
                stats.post_retries.inc();
                let wait = retry_after.unwrap_or(backoff).min(Duration::from_secs(60));
                tracing::warn!("post failed ({why}); retrying in {wait:?}");
                tokio::select! {
                    _ = tokio::time::sleep(wait) => {}
                    _ = shutdown.changed() => {}
                }
                backoff = (backoff * 2).min(Duration::from_secs(30));
            }
        }
    }
}

async fn post(
    client: &reqwest::Client,
    url: &str,
    config: &UploaderConfig,
    body: Vec<u8>,
    stats: &UploadStats,
) -> Outcome {
    let started = Instant::now();
    let response = client
        .post(url)
        .bearer_auth(&config.token)
        .header(reqwest::header::CONTENT_TYPE, &config.content_type)
        .body(body)
        .send()
        .await;
    stats.post_latency.observe(started.elapsed().as_secs_f64());
    let response = match response {
        Ok(r) => r,
        Err(e) => return Outcome::Retry(None, format!("connection: {e}")),
    };
    let status = response.status().as_u16();
    let retry_after = response
        .headers()
        .get(reqwest::header::RETRY_AFTER)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        .map(Duration::from_secs);
    let detail = |text: String| {
        serde_json::from_str::<serde_json::Value>(&text)
            .ok()
            .and_then(|v| v.get("detail").and_then(|d| d.as_str()).map(str::to_string))
            .unwrap_or(text)
    };
    match status {
        202 => Outcome::Accepted,
        400 | 413 | 415 | 422 => Outcome::Rejected(format!(
            "{status}: {}",
            detail(response.text().await.unwrap_or_default())
        )),
        _ => Outcome::Retry(
            retry_after,
            format!(
                "{status}: {}",
                detail(response.text().await.unwrap_or_default())
            ),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_scan_batches_join_under_a_new_count() {
        let a = [b"LSB1".as_slice(), &1u32.to_le_bytes(), b"scan-a"].concat();
        let b = [b"LSB1".as_slice(), &1u32.to_le_bytes(), b"scan-bb"].concat();
        let joined = join_batches(&[a, b.clone()]).expect("joined");
        assert_eq!(
            joined,
            [b"LSB1".as_slice(), &2u32.to_le_bytes(), b"scan-ascan-bb"].concat()
        );
        let two = join_batches(&[b.clone(), b]).expect("joined");
        assert!(join_batches(&[two]).is_none(), "only one-scan batches join");
    }
}
