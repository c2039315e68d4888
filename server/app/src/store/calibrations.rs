//! The `calibrations` table (inputs, settings, poses and placements as JSON columns);
//! applying one writes the sensors' poses in the same transaction.

use lidarspace_model::Pose;
use lidarspace_model::calibration::Calibration;
use serde::Serialize;
use serde::de::DeserializeOwned;
use sqlx::Row;

use super::sensors::insert_pose_history;
use super::{Store, StoreError, StoreResult};

impl Store {
    /// Stores a calibration and writes `poses` (empty unless it is applied) to the room's
    /// sensors, in one transaction: a listed calibration marked applied is always in effect
    /// for the sensors that still exist. Old poses stay in `sensor_pose_history`; the new
    /// ones enter it with source `calibration:<id>`.
    pub async fn insert_calibration(
        &self,
        calibration: &Calibration,
        poses: &[(String, Pose)],
    ) -> StoreResult<()> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            sqlx::query(
            "INSERT INTO calibrations (id, room_id, seq, created_at, applied, rms_m, inputs, settings, poses, placements) \
             VALUES ($1, $2, (SELECT COALESCE(MAX(seq), 0) + 1 FROM calibrations), $3, $4, $5, $6, $7, $8, $9)",
        )
        .bind(&calibration.id)
        .bind(&calibration.room_id)
        .bind(&calibration.created_at)
        .bind(calibration.applied)
        .bind(calibration.rms_m)
        .bind(to_json(&calibration.inputs)?)
        .bind(to_json(&calibration.settings)?)
        .bind(to_json(&calibration.poses)?)
        .bind(to_json(&calibration.placements)?)
        .execute(&mut *tx)
        .await?;
            let source = format!("calibration:{}", calibration.id);
            for (sensor_id, pose) in poses {
                sqlx::query("UPDATE sensors SET pose_x = $1, pose_y = $2, pose_theta = $3, updated_at = $4 WHERE room_id = $5 AND sensor_id = $6")
                .bind(pose.x)
                .bind(pose.y)
                .bind(pose.theta)
                .bind(&calibration.created_at)
                .bind(&calibration.room_id)
                .bind(sensor_id)
                .execute(&mut *tx)
                .await?;
                insert_pose_history!(
                    tx,
                    &calibration.room_id,
                    sensor_id,
                    *pose,
                    &source,
                    &calibration.created_at
                )?;
            }
            tx.commit().await?;
            Ok(())
        })
    }

    /// A room's calibrations, newest first.
    pub async fn list_calibrations(&self, room_id: &str) -> StoreResult<Vec<Calibration>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
            "SELECT id, room_id, created_at, applied, rms_m, inputs, settings, poses, placements \
             FROM calibrations WHERE room_id = $1 ORDER BY seq DESC",
        )
        .bind(room_id)
        .fetch_all(pool)
        .await?;
            rows.iter()
                .map(|r| {
                    let id: String = r.try_get(0)?;
                    let column = |i: usize| -> StoreResult<String> { Ok(r.try_get(i)?) };
                    Ok(Calibration {
                        inputs: from_json(&id, &column(5)?)?,
                        settings: from_json(&id, &column(6)?)?,
                        poses: from_json(&id, &column(7)?)?,
                        placements: from_json(&id, &column(8)?)?,
                        room_id: r.try_get(1)?,
                        created_at: r.try_get(2)?,
                        applied: r.try_get(3)?,
                        rms_m: r.try_get(4)?,
                        id,
                    })
                })
                .collect()
        })
    }
}

fn to_json<T: Serialize>(value: &T) -> StoreResult<String> {
    serde_json::to_string(value).map_err(|e| StoreError::Corrupt(format!("calibration JSON: {e}")))
}

fn from_json<T: DeserializeOwned>(id: &str, json: &str) -> StoreResult<T> {
    serde_json::from_str(json)
        .map_err(|e| StoreError::Corrupt(format!("stored calibration {id}: {e}")))
}
