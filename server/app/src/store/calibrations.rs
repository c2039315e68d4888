//! The `calibrations` table; applying one writes the sensors' poses in the same transaction.

use lidarspace_model::Pose;
use sqlx::Row;

use super::sensors::insert_pose_history;
use super::{Store, StoreResult};

/// A calibration as stored; the JSON columns are written and read by `api::calibrations`.
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrationRow {
    pub id: String,
    pub room_id: String,
    pub created_at: String,
    /// Whether the poses were written to the room's sensors.
    pub applied: bool,
    /// RMS distance of the rod sightings to their solved spots, metres.
    pub rms_m: f64,
    /// Summary of the inputs (frame, sensors, scans per placement, known positions).
    pub inputs_json: String,
    /// The calibration settings used.
    pub settings_json: String,
    /// The solved pose per sensor id.
    pub poses_json: String,
    /// The rod centre per placement.
    pub placements_json: String,
}

impl Store {
    /// Stores a calibration and writes `poses` (empty unless it is applied) to the room's
    /// sensors, in one transaction: a listed calibration marked applied is always in effect
    /// for the sensors that still exist. Old poses stay in `sensor_pose_history`; the new
    /// ones enter it with source `calibration:<id>`.
    pub async fn insert_calibration(
        &self,
        calibration: &CalibrationRow,
        poses: &[(String, Pose)],
    ) -> StoreResult<()> {
        let mut tx = self.pool.begin().await?;
        sqlx::query(
            "INSERT INTO calibrations (id, room_id, seq, created_at, applied, rms_m, inputs, settings, poses, placements) \
             VALUES (?, ?, (SELECT COALESCE(MAX(seq), 0) + 1 FROM calibrations), ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&calibration.id)
        .bind(&calibration.room_id)
        .bind(&calibration.created_at)
        .bind(calibration.applied)
        .bind(calibration.rms_m)
        .bind(&calibration.inputs_json)
        .bind(&calibration.settings_json)
        .bind(&calibration.poses_json)
        .bind(&calibration.placements_json)
        .execute(&mut *tx)
        .await?;
        let source = format!("calibration:{}", calibration.id);
        for (sensor_id, pose) in poses {
            sqlx::query("UPDATE sensors SET pose_x = ?, pose_y = ?, pose_theta = ?, updated_at = ? WHERE room_id = ? AND sensor_id = ?")
                .bind(pose.x)
                .bind(pose.y)
                .bind(pose.theta)
                .bind(&calibration.created_at)
                .bind(&calibration.room_id)
                .bind(sensor_id)
                .execute(&mut *tx)
                .await?;
            insert_pose_history(
                &mut tx,
                &calibration.room_id,
                sensor_id,
                *pose,
                &source,
                &calibration.created_at,
            )
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// A room's calibrations, newest first.
    pub async fn list_calibrations(&self, room_id: &str) -> StoreResult<Vec<CalibrationRow>> {
        let rows = sqlx::query(
            "SELECT id, room_id, created_at, applied, rms_m, inputs, settings, poses, placements \
             FROM calibrations WHERE room_id = ? ORDER BY seq DESC",
        )
        .bind(room_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(CalibrationRow {
                    id: r.try_get(0)?,
                    room_id: r.try_get(1)?,
                    created_at: r.try_get(2)?,
                    applied: r.try_get(3)?,
                    rms_m: r.try_get(4)?,
                    inputs_json: r.try_get(5)?,
                    settings_json: r.try_get(6)?,
                    poses_json: r.try_get(7)?,
                    placements_json: r.try_get(8)?,
                })
            })
            .collect()
    }
}
