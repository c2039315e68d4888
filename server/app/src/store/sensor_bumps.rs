//! The `sensor_bumps` table: a session's bump warnings, raised or cleared, as the
//! worker saw them (a replay after a crash gives the same rows: stored once).

use serde::{Deserialize, Serialize};
use sqlx::Row;
use utoipa::ToSchema;

use super::{Store, StoreResult};

/// Most bump entries kept per session; later ones are dropped (a sensor shaking
/// for hours must not fill the disk). Entries come at most one per sensor per
/// two check windows.
pub const MAX_SENSOR_BUMPS: i64 = 1000;

/// A sensor's bump warning raised or cleared in a session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SensorBump {
    /// Scan time of the check that decided, seconds since the Unix epoch.
    pub stamp: f64,
    pub sensor_id: String,
    /// Raised (true) or cleared.
    pub bumped: bool,
    /// Estimated minus registered position along x (room frame), metres.
    pub offset_x_m: f64,
    /// Estimated minus registered position along y (room frame), metres.
    pub offset_y_m: f64,
    /// Estimated minus registered angle, radians.
    pub offset_theta_rad: f64,
}

impl Store {
    /// Stores a bump entry of a session (ignored when already stored or the session
    /// holds [`MAX_SENSOR_BUMPS`]); returns whether it was stored.
    pub async fn insert_sensor_bump(
        &self,
        session_id: &str,
        bump: &SensorBump,
    ) -> StoreResult<bool> {
        on_pool!(self, |pool| {
            // The WHERE also keeps SQLite's parser from reading ON CONFLICT as a join's.
            let done = sqlx::query(
                "INSERT INTO sensor_bumps \
                 (session_id, stamp, sensor_id, bumped, offset_x_m, offset_y_m, offset_theta_rad) \
                 SELECT $1, $2, $3, $4, $5, $6, $7 \
                 WHERE (SELECT COUNT(*) FROM sensor_bumps WHERE session_id = $1) < $8 \
                 ON CONFLICT DO NOTHING",
            )
            .bind(session_id)
            .bind(bump.stamp)
            .bind(&bump.sensor_id)
            .bind(bump.bumped)
            .bind(bump.offset_x_m)
            .bind(bump.offset_y_m)
            .bind(bump.offset_theta_rad)
            .bind(MAX_SENSOR_BUMPS)
            .execute(pool)
            .await?;
            Ok(done.rows_affected() == 1)
        })
    }

    /// A session's bump entries, oldest first.
    pub async fn list_sensor_bumps(&self, session_id: &str) -> StoreResult<Vec<SensorBump>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
                "SELECT stamp, sensor_id, bumped, offset_x_m, offset_y_m, offset_theta_rad \
                 FROM sensor_bumps WHERE session_id = $1 ORDER BY stamp, sensor_id",
            )
            .bind(session_id)
            .fetch_all(pool)
            .await?;
            rows.iter()
                .map(|r| {
                    Ok(SensorBump {
                        stamp: r.try_get(0)?,
                        sensor_id: r.try_get(1)?,
                        bumped: r.try_get(2)?,
                        offset_x_m: r.try_get(3)?,
                        offset_y_m: r.try_get(4)?,
                        offset_theta_rad: r.try_get(5)?,
                    })
                })
                .collect()
        })
    }
}
