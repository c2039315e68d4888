//! The `zones` and `zone_versions` tables: a room's zones and counting lines with
//! every version they had, handed out as [`Zone`] (definitions decoded here only).

use lidarspace_core::zones::{ZoneDefinition, ZoneKind};
use lidarspace_model::Zone;
use serde::{Deserialize, Serialize};
use sqlx::Row;

use super::{Store, StoreError, StoreResult, StoreRow};

/// Versions kept per zone: older ones are deleted when a change adds one.
pub const ZONE_VERSIONS_KEPT: i64 = 100;

/// The definition column: everything but the id, which is the row's.
#[derive(Serialize, Deserialize)]
struct StoredDefinition {
    name: String,
    kind: ZoneKind,
    points: Vec<[f64; 2]>,
    capacity: Option<u32>,
    loitering_s: Option<f64>,
}

fn definition_json(d: &ZoneDefinition) -> StoreResult<String> {
    serde_json::to_string(&StoredDefinition {
        name: d.name.clone(),
        kind: d.kind,
        points: d.points.clone(),
        capacity: d.capacity,
        loitering_s: d.loitering_s,
    })
    .map_err(|e| StoreError::Corrupt(e.to_string()))
}

fn zone_from_row(r: &impl StoreRow) -> StoreResult<Zone> {
    let id: i64 = r.col(0)?;
    let json: String = r.col(3)?;
    let stored: StoredDefinition =
        serde_json::from_str(&json).map_err(|e| StoreError::Corrupt(format!("zone {id}: {e}")))?;
    Ok(Zone {
        definition: ZoneDefinition {
            id: u64::try_from(id).map_err(|_| StoreError::Corrupt(format!("zone id {id}")))?,
            name: stored.name,
            kind: stored.kind,
            points: stored.points,
            capacity: stored.capacity,
            loitering_s: stored.loitering_s,
        },
        room_id: r.col(1)?,
        version: {
            let version: i64 = r.col(2)?;
            u32::try_from(version)
                .map_err(|_| StoreError::Corrupt(format!("zone {id} version {version}")))?
        },
        valid_from: r.col(4)?,
        valid_to: r.col(5)?,
    })
}

const ZONE_COLUMNS: &str = "SELECT z.id, z.room_id, v.version, v.definition, v.valid_from, v.valid_to \
     FROM zones z JOIN zone_versions v ON v.zone_id = z.id";

/// Ends the current version of a live zone at `now` inside the transaction `$tx` (of
/// either driver): `(tx, room_id, zone_id, now)`; its version number, or None.
macro_rules! close_current {
    ($tx:expr, $room_id:expr, $zone_id:expr, $now:expr) => {{
        let row = sqlx::query(
            "UPDATE zone_versions SET valid_to = $1 WHERE valid_to IS NULL AND zone_id = \
             (SELECT id FROM zones WHERE id = $2 AND room_id = $3 AND deleted_at IS NULL) RETURNING version",
        )
        .bind($now)
        .bind($zone_id)
        .bind($room_id)
        .fetch_optional(&mut *$tx)
        .await?;
        row.map(|r| r.try_get::<i64, _>(0))
            .transpose()
            .map_err(StoreError::from)
    }};
}

impl Store {
    /// Zones of the room not deleted.
    pub async fn count_zones(&self, room_id: &str) -> StoreResult<i64> {
        on_pool!(self, |pool| {
            let row =
                sqlx::query("SELECT COUNT(*) FROM zones WHERE room_id = $1 AND deleted_at IS NULL")
                    .bind(room_id)
                    .fetch_one(pool)
                    .await?;
            Ok(row.try_get(0)?)
        })
    }

    /// Creates a zone (the definition's id is ignored) as version 1, current from `now`.
    pub async fn create_zone(
        &self,
        room_id: &str,
        definition: &ZoneDefinition,
        now: &str,
    ) -> StoreResult<Zone> {
        on_pool!(self, |pool| {
            let json = definition_json(definition)?;
            let mut tx = pool.begin().await?;
            let id: i64 =
                sqlx::query("INSERT INTO zones (room_id, created_at) VALUES ($1, $2) RETURNING id")
                    .bind(room_id)
                    .bind(now)
                    .fetch_one(&mut *tx)
                    .await?
                    .try_get(0)?;
            sqlx::query(
            "INSERT INTO zone_versions (zone_id, version, definition, valid_from) VALUES ($1, 1, $2, $3)",
        )
        .bind(id)
        .bind(&json)
        .bind(now)
        .execute(&mut *tx)
        .await?;
            tx.commit().await?;
            self.zone(room_id, id).await?.ok_or_else(|| {
                StoreError::Corrupt(format!("zone {id} vanished after it was created"))
            })
        })
    }

    /// The current version of a zone of the room (None when missing or deleted).
    pub async fn zone(&self, room_id: &str, zone_id: i64) -> StoreResult<Option<Zone>> {
        on_pool!(self, |pool| {
            let sql = format!(
                "{ZONE_COLUMNS} WHERE z.id = $1 AND z.room_id = $2 AND z.deleted_at IS NULL AND v.valid_to IS NULL"
            );
            let row = sqlx::query(sqlx::AssertSqlSafe(sql))
                .bind(zone_id)
                .bind(room_id)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(zone_from_row).transpose()
        })
    }

    /// The room's zones current at `at` (RFC 3339 as [`super::now_rfc3339`] writes it),
    /// or now when None, ascending id.
    pub async fn zones(&self, room_id: &str, at: Option<&str>) -> StoreResult<Vec<Zone>> {
        on_pool!(self, |pool| {
            let rows = match at {
                None => {
                    let sql = format!(
                        "{ZONE_COLUMNS} WHERE z.room_id = $1 AND z.deleted_at IS NULL AND v.valid_to IS NULL ORDER BY z.id"
                    );
                    sqlx::query(sqlx::AssertSqlSafe(sql))
                        .bind(room_id)
                        .fetch_all(pool)
                        .await?
                }
                Some(at) => {
                    let sql = format!(
                        "{ZONE_COLUMNS} WHERE z.room_id = $1 AND v.valid_from <= $2 \
                     AND (v.valid_to IS NULL OR v.valid_to > $3) ORDER BY z.id"
                    );
                    sqlx::query(sqlx::AssertSqlSafe(sql))
                        .bind(room_id)
                        .bind(at)
                        .bind(at)
                        .fetch_all(pool)
                        .await?
                }
            };
            rows.iter().map(zone_from_row).collect()
        })
    }

    /// Every kept version of a zone of the room (also when deleted), oldest first.
    pub async fn zone_versions(&self, room_id: &str, zone_id: i64) -> StoreResult<Vec<Zone>> {
        on_pool!(self, |pool| {
            let sql =
                format!("{ZONE_COLUMNS} WHERE z.id = $1 AND z.room_id = $2 ORDER BY v.version");
            let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
                .bind(zone_id)
                .bind(room_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(zone_from_row).collect()
        })
    }

    /// Replaces a zone's definition from `now` on: closes the current version and adds
    /// the next, keeping the newest [`ZONE_VERSIONS_KEPT`]. None when no such zone.
    pub async fn update_zone(
        &self,
        room_id: &str,
        zone_id: i64,
        definition: &ZoneDefinition,
        now: &str,
    ) -> StoreResult<Option<Zone>> {
        on_pool!(self, |pool| {
            let json = definition_json(definition)?;
            let mut tx = pool.begin().await?;
            let Some(current) = close_current!(tx, room_id, zone_id, now)? else {
                return Ok(None);
            };
            sqlx::query(
            "INSERT INTO zone_versions (zone_id, version, definition, valid_from) VALUES ($1, $2, $3, $4)",
        )
        .bind(zone_id)
        .bind(current + 1)
        .bind(&json)
        .bind(now)
        .execute(&mut *tx)
        .await?;
            sqlx::query("DELETE FROM zone_versions WHERE zone_id = $1 AND version <= $2")
                .bind(zone_id)
                .bind(current + 1 - ZONE_VERSIONS_KEPT)
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
            self.zone(room_id, zone_id).await
        })
    }

    /// Deletes a zone from `now` on (its versions stay); false when no such zone.
    pub async fn delete_zone(&self, room_id: &str, zone_id: i64, now: &str) -> StoreResult<bool> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            if close_current!(tx, room_id, zone_id, now)?.is_none() {
                return Ok(false);
            }
            sqlx::query("UPDATE zones SET deleted_at = $1 WHERE id = $2")
                .bind(now)
                .bind(zone_id)
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
            Ok(true)
        })
    }
}
