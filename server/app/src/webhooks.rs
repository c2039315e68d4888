//! The webhook dispatcher: sends the durable outbox (`store::webhooks`) to each
//! room's subscribers, at least once, with exponential backoff, until a delivery
//! is acknowledged (any 2xx) or dead after the configured number of attempts.
//!
//! Each request carries the event's id as `Idempotency-Key` (the same on every
//! retry and every replay), `X-Lidarspace-Timestamp` (Unix seconds) and
//! `X-Lidarspace-Signature: sha256=<hex>`, the HMAC-SHA256 with the subscription's
//! secret over `{timestamp}.{body}`, so a receiver can check both origin and
//! freshness. The dispatcher runs on its own tasks, one per subscription with
//! deliveries due, and reads only the database: a slow or dead receiver delays
//! its own deliveries, never another's and never the pipeline (the worker only
//! inserts outbox rows in its results transaction).
//!
//! The outbox is bounded: delivered rows go after [`DELIVERED_KEPT`], dead ones
//! beyond the newest [`DEAD_KEPT`] per subscription, and a subscription with more
//! than `max_pending` waiting has its oldest declared dead (`outbox full`).
//! Backoff and retention are wall-clock matters (operational), unlike the events.

use std::collections::HashMap;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use futures_util::StreamExt;
use hmac::{Hmac, KeyInit, Mac};
use sha2::Sha256;

use crate::metrics::Metrics;
use crate::store::Store;
use crate::store::webhooks::DeliveryRow;

/// How the dispatcher retries and how much it keeps (the `--webhook-*` flags).
#[derive(Clone, Copy, Debug, clap::Args)]
pub struct WebhookSettings {
    /// Attempts of a webhook delivery before it is dead (dead letters are listed in the API).
    #[arg(long = "webhook-max-attempts", value_name = "WEBHOOK_MAX_ATTEMPTS", env = "LIDARSPACE_WEBHOOK_MAX_ATTEMPTS", default_value_t = 8, value_parser = clap::value_parser!(i64).range(1..=100))]
    pub max_attempts: i64,
    /// Wait after a webhook delivery's first failure, doubled after each further one (up to 10 min).
    #[arg(long = "webhook-backoff", value_name = "WEBHOOK_BACKOFF", env = "LIDARSPACE_WEBHOOK_BACKOFF", default_value = "1s", value_parser = crate::config::positive_duration)]
    pub backoff: Duration,
    /// Longest wait between attempts.
    #[arg(skip = Duration::from_secs(600))]
    pub max_backoff: Duration,
    /// Deadline of one request.
    #[arg(skip = Duration::from_secs(5))]
    pub timeout: Duration,
    /// Deliveries one webhook may have waiting; its oldest are declared dead (`outbox full`) beyond.
    #[arg(long = "webhook-max-pending", value_name = "WEBHOOK_MAX_PENDING", env = "LIDARSPACE_WEBHOOK_MAX_PENDING", default_value_t = 100_000, value_parser = clap::value_parser!(i64).range(1..))]
    pub max_pending: i64,
    /// How often the webhook outbox is pruned and its cap applied.
    #[arg(long = "webhook-prune-interval", value_name = "WEBHOOK_PRUNE_INTERVAL", env = "LIDARSPACE_WEBHOOK_PRUNE_INTERVAL", default_value = "10s", value_parser = crate::config::positive_duration, hide = true)]
    pub prune_interval: Duration,
}

impl Default for WebhookSettings {
    fn default() -> Self {
        crate::config::defaults()
    }
}

/// Deliveries one subscription's task takes per pass.
const BATCH: i64 = 64;
/// Requests in flight at once per subscription.
const CONCURRENCY: usize = 4;
/// Pause between two looks at the outbox.
const IDLE: Duration = Duration::from_millis(100);
/// Delivered rows are kept this long; dead ones up to [`DEAD_KEPT`] per subscription.
pub const DELIVERED_KEPT: Duration = Duration::from_secs(3600);
pub const DEAD_KEPT: i64 = 10_000;

/// The signature header's value for `body` sent at `timestamp`.
pub fn signature(secret: &str, timestamp: u64, body: &[u8]) -> String {
    // HMAC takes keys of any length: new_from_slice cannot fail for it.
    let mut mac = match Hmac::<Sha256>::new_from_slice(secret.as_bytes()) {
        Ok(mac) => mac,
        Err(_) => return String::new(),
    };
    mac.update(timestamp.to_string().as_bytes());
    mac.update(b".");
    mac.update(body);
    let tag = mac.finalize().into_bytes();
    let hex: String = tag.iter().map(|b| format!("{b:02x}")).collect();
    format!("sha256={hex}")
}

/// The wait before attempt `attempts + 1` after `attempts` failures.
fn backoff(settings: &WebhookSettings, attempts: i64) -> Duration {
    let doublings = attempts.saturating_sub(1).clamp(0, 30) as u32;
    settings
        .backoff
        .saturating_mul(2u32.saturating_pow(doublings))
        .min(settings.max_backoff)
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// Starts the dispatcher of one server; it runs until the runtime stops.
pub fn spawn(
    store: Store,
    metrics: Metrics,
    settings: WebhookSettings,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let http = match reqwest::Client::builder()
            .timeout(settings.timeout)
            .redirect(reqwest::redirect::Policy::none())
            .build()
        {
            Ok(http) => http,
            Err(e) => {
                tracing::error!(error = %e, "the webhook client could not be built; webhooks are not sent");
                return;
            }
        };
        // One task per subscription with work; at most one each (bounded by the subscriptions).
        let mut busy: HashMap<String, tokio::task::JoinHandle<()>> = HashMap::new();
        let mut pruned_at: Option<tokio::time::Instant> = None;
        loop {
            if pruned_at.is_none_or(|at| at.elapsed() >= settings.prune_interval) {
                pruned_at = Some(tokio::time::Instant::now());
                prune(&store, &metrics, &settings).await;
            }
            busy.retain(|_, task| !task.is_finished());
            match store.webhooks_due(unix_now()).await {
                Ok(due) => {
                    for webhook_id in due {
                        if busy.contains_key(&webhook_id) {
                            continue;
                        }
                        let task = tokio::spawn(send_due(
                            store.clone(),
                            metrics.clone(),
                            http.clone(),
                            settings,
                            webhook_id.clone(),
                        ));
                        busy.insert(webhook_id, task);
                    }
                }
                Err(e) => tracing::warn!(error = %e, "reading the webhook outbox failed; retrying"),
            }
            tokio::time::sleep(IDLE).await;
        }
    })
}

/// Applies the outbox's retention and cap, and refreshes its gauges.
async fn prune(store: &Store, metrics: &Metrics, settings: &WebhookSettings) {
    let before = unix_now() - DELIVERED_KEPT.as_secs_f64();
    match store
        .prune_deliveries(before, DEAD_KEPT, settings.max_pending, unix_now())
        .await
    {
        Ok(pruned) => {
            metrics.webhook_overflowed.inc_by(pruned.overflowed);
            metrics.webhook_dead.inc_by(pruned.overflowed);
        }
        Err(e) => tracing::warn!(error = %e, "pruning webhook deliveries failed"),
    }
    match store.outbox_counts().await {
        Ok(counts) => {
            metrics.webhook_pending.set(counts.pending);
            metrics
                .webhook_outbox_rows
                .set(counts.pending + counts.delivered + counts.dead);
        }
        Err(e) => tracing::warn!(error = %e, "counting the webhook outbox failed"),
    }
}

/// Sends one subscription's due deliveries, oldest first.
async fn send_due(
    store: Store,
    metrics: Metrics,
    http: reqwest::Client,
    settings: WebhookSettings,
    webhook_id: String,
) {
    let target = match store.webhook_target(&webhook_id).await {
        Ok(Some(target)) => target,
        // Deleted meanwhile: its outbox went with it.
        Ok(None) => return,
        Err(e) => {
            tracing::warn!(error = %e, "reading a webhook failed; retrying later");
            return;
        }
    };
    let due = match store.due_deliveries(&webhook_id, unix_now(), BATCH).await {
        Ok(due) => due,
        Err(e) => {
            tracing::warn!(error = %e, "reading the webhook outbox failed; retrying later");
            return;
        }
    };
    let (url, secret) = (&target.0, &target.1);
    futures_util::stream::iter(due)
        .for_each_concurrent(CONCURRENCY, |delivery| {
            attempt(&store, &metrics, &http, &settings, url, secret, delivery)
        })
        .await;
}

/// Sends one delivery and records the outcome.
async fn attempt(
    store: &Store,
    metrics: &Metrics,
    http: &reqwest::Client,
    settings: &WebhookSettings,
    url: &str,
    secret: &str,
    delivery: DeliveryRow,
) {
    let timestamp = unix_now() as u64;
    let body = delivery.body.into_bytes();
    let sent = http
        .post(url)
        .header("content-type", "application/json")
        .header("idempotency-key", &delivery.event_id)
        .header("x-lidarspace-timestamp", timestamp.to_string())
        .header(
            "x-lidarspace-signature",
            signature(secret, timestamp, &body),
        )
        .body(body)
        .send()
        .await;
    let outcome = match sent {
        Ok(resp) if resp.status().is_success() => Ok(()),
        Ok(resp) => Err(format!("answered {}", resp.status().as_u16())),
        Err(e) => Err(format!("not reached: {e}")),
    };
    let attempts = delivery.attempts + 1;
    let now = unix_now();
    let retry_at = match &outcome {
        Ok(()) => None,
        Err(_) if attempts >= settings.max_attempts => None,
        Err(_) => Some(now + backoff(settings, attempts).as_secs_f64()),
    };
    match &outcome {
        Ok(()) => metrics.webhook_delivered.inc(),
        Err(_) if retry_at.is_some() => metrics.webhook_failed_attempts.inc(),
        Err(_) => {
            metrics.webhook_failed_attempts.inc();
            metrics.webhook_dead.inc()
        }
    };
    let recorded = store
        .record_attempt(
            delivery.id,
            outcome.as_ref().map(|_| ()).map_err(String::as_str),
            retry_at,
            now,
        )
        .await;
    if let Err(e) = recorded {
        // Sent again at the next pass (at least once): the receiver dedupes by key.
        tracing::warn!(error = %e, delivery = delivery.id, "recording a webhook attempt failed");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_its_cap() {
        let settings = WebhookSettings {
            backoff: Duration::from_secs(1),
            max_backoff: Duration::from_secs(10),
            ..WebhookSettings::default()
        };
        let waits: Vec<u64> = (1..=6).map(|a| backoff(&settings, a).as_secs()).collect();
        assert_eq!(waits, [1, 2, 4, 8, 10, 10]);
    }

    #[test]
    fn the_signature_is_hmac_sha256_over_timestamp_dot_body() {
        // Computed independently: Python's hmac.new(b"whsec_test", b'1700000000.{"a":1}', sha256).
        assert_eq!(
            signature("whsec_test", 1_700_000_000, br#"{"a":1}"#),
            "sha256=38877139021993b830af32feea6e18a8da83eb2f6e49ee50bd9e4cf4ca4d3789"
        );
    }
}
