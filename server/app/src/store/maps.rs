//! The `session_maps` table: each session's newest line map, handed out as a [`MapSnapshot`].

use lidarspace_model::MapSnapshot;
use nalgebra::Point2;
use sqlx::Row;

use super::{Store, StoreError, StoreResult, decode_f32s, encode_f32s};

impl Store {
    /// The stored map of a session.
    pub async fn load_map(&self, session_id: &str) -> StoreResult<Option<MapSnapshot>> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT stamp, segments, static_points FROM session_maps WHERE session_id = $1",
            )
            .bind(session_id)
            .fetch_optional(pool)
            .await?;
            let Some(r) = row else {
                return Ok(None);
            };
            let segments: String = r.try_get(1)?;
            let points: Vec<u8> = r.try_get(2)?;
            let corrupt =
                |what: &str| StoreError::Corrupt(format!("session {session_id} map: {what}"));
            Ok(Some(MapSnapshot {
                stamp: r.try_get(0)?,
                segments: serde_json::from_str(&segments).map_err(|e| corrupt(&e.to_string()))?,
                static_points: decode_f32s(&points)
                    .ok_or_else(|| corrupt("ragged static points"))?
                    .chunks_exact(2)
                    .map(|c| Point2::new(c[0] as f64, c[1] as f64))
                    .collect(),
            }))
        })
    }
}

/// A map's segments as their JSON column and its static points as little-endian f32 x, y pairs.
pub(super) fn encode_map(map: &MapSnapshot) -> StoreResult<(String, Vec<u8>)> {
    let segments =
        serde_json::to_string(&map.segments).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    let points = encode_f32s(
        map.static_points
            .iter()
            .flat_map(|p| [p.x as f32, p.y as f32]),
    );
    Ok((segments, points))
}
