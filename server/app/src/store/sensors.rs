//! The `sensors` table and the history of their poses (`sensor_pose_history`).

use lidarspace_model::{Pose, Sensor};
use sqlx::Row;

use super::{Dialect, Store, StoreResult, now_rfc3339};

/// Adds a pose to `sensor_pose_history` inside the transaction `$tx` (of either driver):
/// `(tx, room_id, sensor_id, pose, source, now)`.
macro_rules! insert_pose_history {
    ($tx:expr, $room_id:expr, $sensor_id:expr, $pose:expr, $source:expr, $now:expr) => {{
        let lidarspace_model::Pose { x, y, theta } = $pose;
        sqlx::query(
            "INSERT INTO sensor_pose_history (room_id, sensor_id, pose_x, pose_y, pose_theta, source, changed_at) \
             VALUES ($1, $2, $3, $4, $5, $6, $7)",
        )
        .bind($room_id)
        .bind($sensor_id)
        .bind(x)
        .bind(y)
        .bind(theta)
        .bind($source)
        .bind($now)
        .execute(&mut *$tx)
        .await
    }};
}
pub(super) use insert_pose_history;

impl Store {
    /// Creates or replaces a sensor; returns true when it was created. The pose joins the history.
    pub async fn upsert_sensor(&self, room_id: &str, sensor: &Sensor) -> StoreResult<bool> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin_writing().await?;
            let existed =
                sqlx::query("SELECT 1 FROM sensors WHERE room_id = $1 AND sensor_id = $2")
                    .bind(room_id)
                    .bind(&sensor.sensor_id)
                    .fetch_optional(&mut *tx)
                    .await?
                    .is_some();
            let now = now_rfc3339();
            sqlx::query(
            "INSERT INTO sensors (room_id, sensor_id, model, angle_min, angle_max, angle_increment, time_increment, \
             scan_time, range_min, range_max, pose_x, pose_y, pose_theta, updated_at) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14) \
             ON CONFLICT (room_id, sensor_id) DO UPDATE SET model = excluded.model, angle_min = excluded.angle_min, \
             angle_max = excluded.angle_max, angle_increment = excluded.angle_increment, \
             time_increment = excluded.time_increment, scan_time = excluded.scan_time, range_min = excluded.range_min, \
             range_max = excluded.range_max, pose_x = excluded.pose_x, pose_y = excluded.pose_y, \
             pose_theta = excluded.pose_theta, updated_at = excluded.updated_at",
        )
        .bind(room_id)
        .bind(&sensor.sensor_id)
        .bind(&sensor.model)
        .bind(sensor.angle_min)
        .bind(sensor.angle_max)
        .bind(sensor.angle_increment)
        .bind(sensor.time_increment)
        .bind(sensor.scan_time)
        .bind(sensor.range_min)
        .bind(sensor.range_max)
        .bind(sensor.pose.x)
        .bind(sensor.pose.y)
        .bind(sensor.pose.theta)
        .bind(&now)
        .execute(&mut *tx)
        .await?;
            insert_pose_history!(tx, room_id, &sensor.sensor_id, sensor.pose, "put", &now)?;
            tx.commit().await?;
            Ok(!existed)
        })
    }

    pub async fn list_sensors(&self, room_id: &str) -> StoreResult<Vec<Sensor>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
            "SELECT sensor_id, model, angle_min, angle_max, angle_increment, time_increment, scan_time, range_min, \
             range_max, pose_x, pose_y, pose_theta FROM sensors WHERE room_id = $1 ORDER BY sensor_id",
        )
        .bind(room_id)
        .fetch_all(pool)
        .await?;
            rows.iter()
                .map(|r| {
                    Ok(Sensor {
                        sensor_id: r.try_get(0)?,
                        model: r.try_get(1)?,
                        angle_min: r.try_get(2)?,
                        angle_max: r.try_get(3)?,
                        angle_increment: r.try_get(4)?,
                        time_increment: r.try_get(5)?,
                        scan_time: r.try_get(6)?,
                        range_min: r.try_get(7)?,
                        range_max: r.try_get(8)?,
                        pose: Pose {
                            x: r.try_get(9)?,
                            y: r.try_get(10)?,
                            theta: r.try_get(11)?,
                        },
                    })
                })
                .collect()
        })
    }
}
