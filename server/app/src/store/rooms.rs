//! The `rooms` table: rooms and their pipeline settings (stored as JSON, handed out as [`Settings`]).

use lidarspace_core::pipeline::Settings;
use lidarspace_model::Room;
use sqlx::Row;

use super::{Store, StoreError, StoreResult};

impl Store {
    pub async fn create_room(&self, room: &Room, settings: &Settings) -> StoreResult<()> {
        let settings_json = settings_json(settings)?;
        sqlx::query("INSERT INTO rooms (id, name, width_m, depth_m, created_at, settings) VALUES (?, ?, ?, ?, ?, ?)")
            .bind(&room.id)
            .bind(&room.name)
            .bind(room.width_m)
            .bind(room.depth_m)
            .bind(&room.created_at)
            .bind(&settings_json)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn list_rooms(&self) -> StoreResult<Vec<Room>> {
        let rows = sqlx::query(
            "SELECT id, name, width_m, depth_m, created_at FROM rooms ORDER BY created_at, id",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(room_from_row).collect()
    }

    pub async fn get_room(&self, room_id: &str) -> StoreResult<Option<Room>> {
        let row =
            sqlx::query("SELECT id, name, width_m, depth_m, created_at FROM rooms WHERE id = ?")
                .bind(room_id)
                .fetch_optional(&self.pool)
                .await?;
        row.as_ref().map(room_from_row).transpose()
    }

    /// The room's pipeline settings (defaults for fields stored before they existed).
    pub async fn room_settings(&self, room_id: &str) -> StoreResult<Option<Settings>> {
        let row = sqlx::query("SELECT settings FROM rooms WHERE id = ?")
            .bind(room_id)
            .fetch_optional(&self.pool)
            .await?;
        row.map(|r| stored_settings(&r.try_get::<String, _>(0)?))
            .transpose()
    }

    pub async fn set_room_settings(&self, room_id: &str, settings: &Settings) -> StoreResult<bool> {
        let done = sqlx::query("UPDATE rooms SET settings = ? WHERE id = ?")
            .bind(settings_json(settings)?)
            .bind(room_id)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() > 0)
    }
}

fn room_from_row(r: &sqlx::sqlite::SqliteRow) -> StoreResult<Room> {
    Ok(Room {
        id: r.try_get(0)?,
        name: r.try_get(1)?,
        width_m: r.try_get(2)?,
        depth_m: r.try_get(3)?,
        created_at: r.try_get(4)?,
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
