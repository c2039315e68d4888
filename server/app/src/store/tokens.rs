//! The `tokens` and `live_tickets` tables (hashes only, never a secret).

use sqlx::Row;

use super::{Store, StoreResult, now_rfc3339};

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
    pub async fn create_ticket(
        &self,
        ticket_hash: &[u8],
        room_id: &str,
        expires_at: f64,
    ) -> StoreResult<()> {
        sqlx::query("DELETE FROM live_tickets WHERE expires_at < ?")
            .bind(expires_at - 120.0)
            .execute(&self.pool)
            .await?;
        sqlx::query("INSERT INTO live_tickets (ticket_hash, room_id, expires_at) VALUES (?, ?, ?)")
            .bind(ticket_hash)
            .bind(room_id)
            .bind(expires_at)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Redeems a ticket once: returns its room when it exists and has not expired, and deletes it.
    pub async fn redeem_ticket(&self, ticket_hash: &[u8], now: f64) -> StoreResult<Option<String>> {
        let row = sqlx::query(
            "DELETE FROM live_tickets WHERE ticket_hash = ? RETURNING room_id, expires_at",
        )
        .bind(ticket_hash)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(r) => {
                let expires_at: f64 = r.try_get(1)?;
                Ok((expires_at >= now).then(|| r.try_get(0)).transpose()?)
            }
            None => Ok(None),
        }
    }

    // ---- tokens ----

    pub async fn create_token(&self, token: &TokenRow, token_hash: &[u8]) -> StoreResult<()> {
        sqlx::query("INSERT INTO tokens (id, scope, room_id, name, token_hash, created_at) VALUES (?, ?, ?, ?, ?, ?)")
            .bind(&token.id)
            .bind(&token.scope)
            .bind(&token.room_id)
            .bind(&token.name)
            .bind(token_hash)
            .bind(&token.created_at)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn list_tokens(&self) -> StoreResult<Vec<TokenRow>> {
        let rows = sqlx::query("SELECT id, scope, room_id, name, created_at, revoked_at FROM tokens ORDER BY created_at, id")
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(token_from_row).collect()
    }

    /// Revokes a token; false when there is no such token.
    pub async fn revoke_token(&self, id: &str) -> StoreResult<bool> {
        let done =
            sqlx::query("UPDATE tokens SET revoked_at = COALESCE(revoked_at, ?) WHERE id = ?")
                .bind(now_rfc3339())
                .bind(id)
                .execute(&self.pool)
                .await?;
        Ok(done.rows_affected() > 0)
    }

    /// The live (not revoked) token with this hash, with its stored hash for a constant-time check.
    pub async fn token_by_hash(
        &self,
        token_hash: &[u8],
    ) -> StoreResult<Option<(TokenRow, Vec<u8>)>> {
        let row = sqlx::query(
            "SELECT id, scope, room_id, name, created_at, revoked_at, token_hash FROM tokens \
             WHERE token_hash = ? AND revoked_at IS NULL",
        )
        .bind(token_hash)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(r) => Ok(Some((token_from_row(&r)?, r.try_get(6)?))),
            None => Ok(None),
        }
    }
}

fn token_from_row(r: &sqlx::sqlite::SqliteRow) -> StoreResult<TokenRow> {
    Ok(TokenRow {
        id: r.try_get(0)?,
        scope: r.try_get(1)?,
        room_id: r.try_get(2)?,
        name: r.try_get(3)?,
        created_at: r.try_get(4)?,
        revoked_at: r.try_get(5)?,
    })
}
