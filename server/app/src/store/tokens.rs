//! The `tokens` and `live_tickets` tables (hashes only, never a secret).

use sqlx::Row;

use super::{Store, StoreResult, StoreRow, now_rfc3339};

/// A token as stored (never the secret).
#[derive(Clone, Debug)]
pub struct TokenRow {
    pub id: String,
    pub scope: String,
    pub room_id: String,
    pub name: String,
    pub created_at: String,
    pub revoked_at: Option<String>,
}

impl Store {
    /// Stores a ticket for `room_id`, bound to the token that asked for it (None: the
    /// admin token), after deleting the tickets that have expired by `now` (only those:
    /// the others are valid whatever the TTL).
    pub async fn create_ticket(
        &self,
        ticket_hash: &[u8],
        room_id: &str,
        token_id: Option<&str>,
        now: f64,
        expires_at: f64,
    ) -> StoreResult<()> {
        on_pool!(self, |pool| {
            sqlx::query("DELETE FROM live_tickets WHERE expires_at < $1")
                .bind(now)
                .execute(pool)
                .await?;
            sqlx::query(
            "INSERT INTO live_tickets (ticket_hash, room_id, token_id, expires_at) VALUES ($1, $2, $3, $4)",
        )
        .bind(ticket_hash)
        .bind(room_id)
        .bind(token_id)
        .bind(expires_at)
        .execute(pool)
        .await?;
            Ok(())
        })
    }

    /// A ticket's room and token, like [`Store::redeem_ticket`] but without spending it:
    /// a handshake checks everything else first, so only an upgrade spends a ticket.
    pub async fn peek_ticket(
        &self,
        ticket_hash: &[u8],
        now: f64,
    ) -> StoreResult<Option<(String, Option<String>)>> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
            "SELECT room_id, token_id FROM live_tickets WHERE ticket_hash = $1 AND expires_at >= $2              AND (token_id IS NULL OR EXISTS (SELECT 1 FROM tokens t                  WHERE t.id = live_tickets.token_id AND t.revoked_at IS NULL))",
        )
        .bind(ticket_hash)
        .bind(now)
        .fetch_optional(pool)
        .await?;
            match row {
                Some(r) => Ok(Some((r.try_get(0)?, r.try_get(1)?))),
                None => Ok(None),
            }
        })
    }

    /// Redeems a ticket once: returns its room and token (None: the admin's) when it
    /// exists, has not expired and its token is not revoked, and deletes it.
    pub async fn redeem_ticket(
        &self,
        ticket_hash: &[u8],
        now: f64,
    ) -> StoreResult<Option<(String, Option<String>)>> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "DELETE FROM live_tickets WHERE ticket_hash = $1 \
             RETURNING room_id, expires_at, token_id, \
             token_id IS NULL OR EXISTS (SELECT 1 FROM tokens t \
                 WHERE t.id = live_tickets.token_id AND t.revoked_at IS NULL)",
            )
            .bind(ticket_hash)
            .fetch_optional(pool)
            .await?;
            match row {
                Some(r) => {
                    let expires_at: f64 = r.try_get(1)?;
                    let token_live: bool = r.try_get(3)?;
                    if expires_at < now || !token_live {
                        return Ok(None);
                    }
                    Ok(Some((r.try_get(0)?, r.try_get(2)?)))
                }
                None => Ok(None),
            }
        })
    }

    /// Whether the token with this id exists and is not revoked.
    pub async fn token_is_live(&self, id: &str) -> StoreResult<bool> {
        on_pool!(self, |pool| {
            let row = sqlx::query("SELECT 1 FROM tokens WHERE id = $1 AND revoked_at IS NULL")
                .bind(id)
                .fetch_optional(pool)
                .await?;
            Ok(row.is_some())
        })
    }

    // ---- tokens ----

    pub async fn create_token(&self, token: &TokenRow, token_hash: &[u8]) -> StoreResult<()> {
        on_pool!(self, |pool| {
            sqlx::query("INSERT INTO tokens (id, scope, room_id, name, token_hash, created_at) VALUES ($1, $2, $3, $4, $5, $6)")
            .bind(&token.id)
            .bind(&token.scope)
            .bind(&token.room_id)
            .bind(&token.name)
            .bind(token_hash)
            .bind(&token.created_at)
            .execute(pool)
            .await?;
            Ok(())
        })
    }

    pub async fn list_tokens(&self) -> StoreResult<Vec<TokenRow>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query("SELECT id, scope, room_id, name, created_at, revoked_at FROM tokens ORDER BY created_at, id")
            .fetch_all(pool)
            .await?;
            rows.iter().map(token_from_row).collect()
        })
    }

    /// Revokes a token; false when there is no such token.
    pub async fn revoke_token(&self, id: &str) -> StoreResult<bool> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            let done = sqlx::query(
                "UPDATE tokens SET revoked_at = COALESCE(revoked_at, $1) WHERE id = $2",
            )
            .bind(now_rfc3339())
            .bind(id)
            .execute(&mut *tx)
            .await?;
            // Its tickets die with it.
            sqlx::query("DELETE FROM live_tickets WHERE token_id = $1")
                .bind(id)
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
            Ok(done.rows_affected() > 0)
        })
    }

    /// The live (not revoked) token with this hash, with its stored hash for a constant-time check.
    pub async fn token_by_hash(
        &self,
        token_hash: &[u8],
    ) -> StoreResult<Option<(TokenRow, Vec<u8>)>> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT id, scope, room_id, name, created_at, revoked_at, token_hash FROM tokens \
             WHERE token_hash = $1 AND revoked_at IS NULL",
            )
            .bind(token_hash)
            .fetch_optional(pool)
            .await?;
            match row {
                Some(r) => Ok(Some((token_from_row(&r)?, r.try_get(6)?))),
                None => Ok(None),
            }
        })
    }
}

fn token_from_row(r: &impl StoreRow) -> StoreResult<TokenRow> {
    Ok(TokenRow {
        id: r.col(0)?,
        scope: r.col(1)?,
        room_id: r.col(2)?,
        name: r.col(3)?,
        created_at: r.col(4)?,
        revoked_at: r.col(5)?,
    })
}
