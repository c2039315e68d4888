//! The `webhooks` and `webhook_deliveries` tables: a room's subscriptions and the
//! durable outbox the dispatcher ([`crate::webhooks`]) works off.

use rusqlite::params;
use sqlx::{AssertSqlSafe, Row};

use super::{Dialect, Store, StoreResult, StoreRow};

/// A subscription as stored (with its secret, which only the dispatcher reads).
#[derive(Clone, Debug, PartialEq)]
pub struct WebhookRow {
    pub id: String,
    pub room_id: String,
    pub url: String,
    pub secret: String,
    pub created_at: String,
}

/// Where a delivery stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeliveryState {
    Pending,
    Delivered,
    Dead,
}

impl DeliveryState {
    pub fn as_str(self) -> &'static str {
        match self {
            DeliveryState::Pending => "pending",
            DeliveryState::Delivered => "delivered",
            DeliveryState::Dead => "dead",
        }
    }

    pub fn parse(s: &str) -> Option<DeliveryState> {
        match s {
            "pending" => Some(DeliveryState::Pending),
            "delivered" => Some(DeliveryState::Delivered),
            "dead" => Some(DeliveryState::Dead),
            _ => None,
        }
    }
}

/// One delivery of one event to one subscription.
#[derive(Clone, Debug, PartialEq)]
pub struct DeliveryRow {
    pub id: i64,
    pub webhook_id: String,
    pub event_id: String,
    pub body: String,
    pub state: DeliveryState,
    pub attempts: i64,
    pub next_attempt_at: f64,
    pub last_error: Option<String>,
}

/// Deliveries per state of one subscription.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DeliveryCounts {
    pub pending: i64,
    pub delivered: i64,
    pub dead: i64,
}

/// What one pruning pass did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pruned {
    /// Finished rows deleted.
    pub deleted: u64,
    /// Pending rows declared dead because their subscription's outbox was full.
    pub overflowed: u64,
}

/// Puts a delivery of each event into the outbox of every subscription of the
/// session's room, inside the writer's results transaction.
pub(super) fn outbox_in(
    tx: &rusqlite::Transaction<'_>,
    session_id: &str,
    events: &[(String, String)],
) -> StoreResult<()> {
    if events.is_empty() {
        return Ok(());
    }
    let mut insert = tx.prepare_cached(
        "INSERT INTO webhook_deliveries (webhook_id, event_id, body, state) \
         SELECT w.id, ?1, json_object('room_id', w.room_id, 'session_id', s.id, 'event', json(?2)), 'pending' \
         FROM webhooks w JOIN sessions s ON s.room_id = w.room_id WHERE s.id = ?3 \
         ON CONFLICT DO NOTHING",
    )?;
    for (event_id, event_json) in events {
        insert.execute(params![event_id, event_json, session_id])?;
    }
    Ok(())
}

fn counts_from_rows<R: StoreRow>(rows: &[R]) -> StoreResult<DeliveryCounts> {
    let mut counts = DeliveryCounts::default();
    for r in rows {
        let state: String = r.col(0)?;
        let n: i64 = r.col(1)?;
        match DeliveryState::parse(&state) {
            Some(DeliveryState::Pending) => counts.pending = n,
            Some(DeliveryState::Delivered) => counts.delivered = n,
            Some(DeliveryState::Dead) => counts.dead = n,
            None => {}
        }
    }
    Ok(counts)
}

fn delivery_from_row(r: &impl StoreRow) -> StoreResult<DeliveryRow> {
    let state: String = r.col(4)?;
    Ok(DeliveryRow {
        id: r.col(0)?,
        webhook_id: r.col(1)?,
        event_id: r.col(2)?,
        body: r.col(3)?,
        state: DeliveryState::parse(&state)
            .ok_or_else(|| super::StoreError::Corrupt(format!("delivery state `{state}`")))?,
        attempts: r.col(5)?,
        next_attempt_at: r.col(6)?,
        last_error: r.col(7)?,
    })
}

const DELIVERY_COLUMNS: &str = "SELECT id, webhook_id, event_id, body, state, attempts, next_attempt_at, last_error \
     FROM webhook_deliveries";

impl Store {
    pub async fn create_webhook(&self, webhook: &WebhookRow) -> StoreResult<()> {
        on_pool!(self, |pool| {
            sqlx::query(
            "INSERT INTO webhooks (id, room_id, url, secret, created_at) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(&webhook.id)
        .bind(&webhook.room_id)
        .bind(&webhook.url)
        .bind(&webhook.secret)
        .bind(&webhook.created_at)
        .execute(pool)
        .await?;
            Ok(())
        })
    }

    /// The room's subscriptions, oldest first.
    pub async fn webhooks(&self, room_id: &str) -> StoreResult<Vec<WebhookRow>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
            "SELECT id, room_id, url, secret, created_at FROM webhooks WHERE room_id = $1 ORDER BY created_at, id",
        )
        .bind(room_id)
        .fetch_all(pool)
        .await?;
            rows.iter()
                .map(|r| {
                    Ok(WebhookRow {
                        id: r.try_get(0)?,
                        room_id: r.try_get(1)?,
                        url: r.try_get(2)?,
                        secret: r.try_get(3)?,
                        created_at: r.try_get(4)?,
                    })
                })
                .collect()
        })
    }

    pub async fn webhook(&self, room_id: &str, id: &str) -> StoreResult<Option<WebhookRow>> {
        Ok(self
            .webhooks(room_id)
            .await?
            .into_iter()
            .find(|w| w.id == id))
    }

    /// Deletes a subscription with its outbox; false when there was none.
    pub async fn delete_webhook(&self, room_id: &str, id: &str) -> StoreResult<bool> {
        on_pool!(self, |pool| {
            let done = sqlx::query("DELETE FROM webhooks WHERE id = $1 AND room_id = $2")
                .bind(id)
                .bind(room_id)
                .execute(pool)
                .await?;
            Ok(done.rows_affected() > 0)
        })
    }

    pub async fn delivery_counts(&self, webhook_id: &str) -> StoreResult<DeliveryCounts> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
            "SELECT state, COUNT(*) FROM webhook_deliveries WHERE webhook_id = $1 GROUP BY state",
        )
        .bind(webhook_id)
        .fetch_all(pool)
        .await?;
            counts_from_rows(&rows)
        })
    }

    /// A subscription's deliveries, optionally of one state, newest first.
    pub async fn deliveries(
        &self,
        webhook_id: &str,
        state: Option<DeliveryState>,
        limit: i64,
    ) -> StoreResult<Vec<DeliveryRow>> {
        on_pool!(self, |pool| {
            let rows =
            match state {
                Some(state) => sqlx::query(sqlx::AssertSqlSafe(format!(
                    "{DELIVERY_COLUMNS} WHERE webhook_id = $1 AND state = $2 ORDER BY id DESC LIMIT $3"
                )))
                .bind(webhook_id)
                .bind(state.as_str())
                .bind(limit)
                .fetch_all(pool)
                .await?,
                None => {
                    sqlx::query(sqlx::AssertSqlSafe(format!(
                        "{DELIVERY_COLUMNS} WHERE webhook_id = $1 ORDER BY id DESC LIMIT $2"
                    )))
                    .bind(webhook_id)
                    .bind(limit)
                    .fetch_all(pool)
                    .await?
                }
            };
            rows.iter().map(delivery_from_row).collect()
        })
    }

    /// Subscriptions with a pending delivery due at `now` (Unix seconds).
    pub async fn webhooks_due(&self, now: f64) -> StoreResult<Vec<String>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
                "SELECT w.id FROM webhooks w WHERE EXISTS (SELECT 1 FROM webhook_deliveries d \
             WHERE d.webhook_id = w.id AND d.state = 'pending' AND d.next_attempt_at <= $1)",
            )
            .bind(now)
            .fetch_all(pool)
            .await?;
            rows.iter().map(|r| Ok(r.try_get(0)?)).collect()
        })
    }

    /// A subscription's pending deliveries due at `now` (Unix seconds), longest due first.
    pub async fn due_deliveries(
        &self,
        webhook_id: &str,
        now: f64,
        limit: i64,
    ) -> StoreResult<Vec<DeliveryRow>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "{DELIVERY_COLUMNS} WHERE webhook_id = $1 AND state = 'pending' AND next_attempt_at <= $2 \
             ORDER BY next_attempt_at, id LIMIT $3"
        )))
        .bind(webhook_id)
        .bind(now)
        .bind(limit)
        .fetch_all(pool)
        .await?;
            rows.iter().map(delivery_from_row).collect()
        })
    }

    /// Deliveries per state over every subscription.
    pub async fn outbox_counts(&self) -> StoreResult<DeliveryCounts> {
        on_pool!(self, |pool| {
            let rows = sqlx::query("SELECT state, COUNT(*) FROM webhook_deliveries GROUP BY state")
                .fetch_all(pool)
                .await?;
            counts_from_rows(&rows)
        })
    }

    /// The secret and URL of a subscription, by id (None once deleted).
    pub async fn webhook_target(&self, webhook_id: &str) -> StoreResult<Option<(String, String)>> {
        on_pool!(self, |pool| {
            let row = sqlx::query("SELECT url, secret FROM webhooks WHERE id = $1")
                .bind(webhook_id)
                .fetch_optional(pool)
                .await?;
            row.map(|r| Ok((r.try_get(0)?, r.try_get(1)?))).transpose()
        })
    }

    /// Records an attempt: delivered, failed and due again at `retry_at`, or (None) dead.
    /// A delivery the cap declared dead meanwhile stays dead.
    pub async fn record_attempt(
        &self,
        delivery_id: i64,
        outcome: Result<(), &str>,
        retry_at: Option<f64>,
        now: f64,
    ) -> StoreResult<()> {
        on_pool!(self, |pool| {
            let (state, error, next, finished) = match (outcome, retry_at) {
                (Ok(()), _) => (DeliveryState::Delivered, None, 0.0, Some(now)),
                (Err(e), Some(at)) => (DeliveryState::Pending, Some(e), at, None),
                (Err(e), None) => (DeliveryState::Dead, Some(e), 0.0, Some(now)),
            };
            sqlx::query(
            "UPDATE webhook_deliveries SET state = $1, attempts = attempts + 1, last_error = COALESCE($2, last_error), \
             next_attempt_at = $3, finished_at = $4 WHERE id = $5 AND state = 'pending'",
        )
        .bind(state.as_str())
        .bind(error)
        .bind(next)
        .bind(finished)
        .bind(delivery_id)
        .execute(pool)
        .await?;
            Ok(())
        })
    }

    /// Applies the outbox's bounds: deletes delivered rows finished before `before`
    /// (Unix seconds), keeps at most `keep_finished` delivered and dead rows per
    /// subscription (newest), and declares dead the oldest pending ones beyond
    /// `max_pending` per subscription.
    pub async fn prune_deliveries(
        &self,
        before: f64,
        keep_finished: i64,
        max_pending: i64,
        now: f64,
    ) -> StoreResult<Pruned> {
        on_pool!(self, |pool| {
            let mut pruned = Pruned::default();
            pruned.deleted += sqlx::query(
                "DELETE FROM webhook_deliveries WHERE state = 'delivered' AND finished_at < $1",
            )
            .bind(before)
            .execute(pool)
            .await?
            .rows_affected();
            let ids: Vec<String> = sqlx::query_scalar("SELECT id FROM webhooks")
                .fetch_all(pool)
                .await?;
            for webhook_id in &ids {
                pruned.overflowed += sqlx::query(AssertSqlSafe(format!(
                "UPDATE webhook_deliveries SET state = 'dead', finished_at = $1, \
                 last_error = 'outbox full: dropped unsent' WHERE id IN (SELECT id FROM webhook_deliveries \
                 WHERE webhook_id = $2 AND state = 'pending' ORDER BY id DESC {} OFFSET $3)",
                pool.no_limit()
            )))
            .bind(now)
            .bind(webhook_id)
            .bind(max_pending)
            .execute(pool)
            .await?
            .rows_affected();
                for state in [DeliveryState::Delivered, DeliveryState::Dead] {
                    pruned.deleted += sqlx::query(AssertSqlSafe(format!(
                    "DELETE FROM webhook_deliveries WHERE id IN (SELECT id FROM webhook_deliveries \
                     WHERE webhook_id = $1 AND state = $2 ORDER BY id DESC {} OFFSET $3)",
                    pool.no_limit()
                )))
                .bind(webhook_id)
                .bind(state.as_str())
                .bind(keep_finished)
                .execute(pool)
                .await?
                .rows_affected();
                }
            }
            Ok(pruned)
        })
    }
}
