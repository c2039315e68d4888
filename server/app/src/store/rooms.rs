//! The `rooms` table: rooms and their pipeline settings (stored as JSON, handed out as [`Settings`]).

use lidarspace_core::pipeline::Settings;
use lidarspace_model::Room;
use sqlx::Row;

use super::{Store, StoreError, StoreResult, StoreRow};

impl Store {
    pub async fn create_room(&self, room: &Room, settings: &Settings) -> StoreResult<()> {
        on_pool!(self, |pool| {
            let settings_json = settings_json(settings)?;
            sqlx::query("INSERT INTO rooms (id, name, width_m, depth_m, created_at, settings) VALUES ($1, $2, $3, $4, $5, $6)")
            .bind(&room.id)
            .bind(&room.name)
            .bind(room.width_m)
            .bind(room.depth_m)
            .bind(&room.created_at)
            .bind(&settings_json)
            .execute(pool)
            .await?;
            Ok(())
        })
    }

    pub async fn list_rooms(&self) -> StoreResult<Vec<Room>> {
        on_pool!(self, |pool| {
            let rows = sqlx::query(
                "SELECT id, name, width_m, depth_m, created_at FROM rooms ORDER BY created_at, id",
            )
            .fetch_all(pool)
            .await?;
            rows.iter().map(room_from_row).collect()
        })
    }

    pub async fn get_room(&self, room_id: &str) -> StoreResult<Option<Room>> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT id, name, width_m, depth_m, created_at FROM rooms WHERE id = $1",
            )
            .bind(room_id)
            .fetch_optional(pool)
            .await?;
            row.as_ref().map(room_from_row).transpose()
        })
    }

    /// The room's pipeline settings (defaults for fields stored before they existed).
    pub async fn room_settings(&self, room_id: &str) -> StoreResult<Option<Settings>> {
        on_pool!(self, |pool| {
            let row = sqlx::query("SELECT settings FROM rooms WHERE id = $1")
                .bind(room_id)
                .fetch_optional(pool)
                .await?;
            row.map(|r| stored_settings(&r.try_get::<String, _>(0)?))
                .transpose()
        })
    }

    pub async fn set_room_settings(&self, room_id: &str, settings: &Settings) -> StoreResult<bool> {
        on_pool!(self, |pool| {
            let done = sqlx::query("UPDATE rooms SET settings = $1 WHERE id = $2")
                .bind(settings_json(settings)?)
                .bind(room_id)
                .execute(pool)
                .await?;
            Ok(done.rows_affected() > 0)
        })
    }
}

fn room_from_row(r: &impl StoreRow) -> StoreResult<Room> {
    Ok(Room {
        id: r.col(0)?,
        name: r.col(1)?,
        width_m: r.col(2)?,
        depth_m: r.col(3)?,
        created_at: r.col(4)?,
    })
}

/// Pipeline settings as their JSON column.
pub(super) fn settings_json(settings: &Settings) -> StoreResult<String> {
    serde_json::to_string(settings).map_err(|e| StoreError::Corrupt(e.to_string()))
}

/// Pipeline settings read back; fields stored before they existed take their defaults.
pub(super) fn stored_settings(json: &str) -> StoreResult<Settings> {
    serde_json::from_str(json).map_err(|e| StoreError::Corrupt(format!("stored settings: {e}")))
}
