//! The line map of a session's static surroundings, and the bounded cache of its
//! k-means variant ([`KmeansCache`]: computing one takes a while, and a dashboard
//! asks again and again for the same).

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use lidarspace_core::mapping::{Segment, kmeans_map};
use nalgebra::Point2;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::auth::Principal;
use super::error::{ApiError, ApiResult, Problem};
use super::sessions::session_or_404;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(get_map))
}

/// Which map.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct MapParams {
    /// `lines` (default: split-and-merge line extraction fused across sensors and time) or
    /// `kmeans` (the k-means paper's map: centroids joined into lines).
    pub method: Option<String>,
    /// Clusters for `kmeans`, 1 to 1000 (default 30).
    pub k: Option<usize>,
}

/// One straight piece of the map, room frame, metres.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct MapSegment {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
    /// Supporting evidence: the number of laser points fused into the segment.
    pub support: f64,
}

/// A line map.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct LineMap {
    /// Scan time of the newest scan in the map (null before there is a map).
    pub stamp: Option<f64>,
    /// `lines` or `kmeans`.
    pub method: String,
    pub segments: Vec<MapSegment>,
}

/// The k-means seed: fixed, so the same points always give the same map.
const KMEANS_SEED: u64 = 0x6c69_6461_7273;

/// K-means maps kept at most.
pub const KMEANS_CACHE_ENTRIES: usize = 32;

/// The k-means maps last computed, by (session, map stamp, k): the same map at the
/// same scan time with the same k is the same (fixed seed). Least recently used go
/// first; hits and misses are in `lidarspace_kmeans_cache_{hits,misses}_total`.
#[derive(Default)]
pub struct KmeansCache {
    entries:
        std::sync::Mutex<std::collections::VecDeque<(KmeansKey, std::sync::Arc<Vec<Segment>>)>>,
}

/// Session id, map stamp (bits) and k.
type KmeansKey = (String, u64, usize);

impl KmeansCache {
    fn get(&self, key: &KmeansKey) -> Option<std::sync::Arc<Vec<Segment>>> {
        let mut entries = self.entries.lock().unwrap_or_else(|e| e.into_inner());
        let at = entries.iter().position(|(k, _)| k == key)?;
        let entry = entries.remove(at)?;
        let value = entry.1.clone();
        entries.push_back(entry);
        Some(value)
    }

    fn put(&self, key: KmeansKey, value: std::sync::Arc<Vec<Segment>>) {
        let mut entries = self.entries.lock().unwrap_or_else(|e| e.into_inner());
        entries.retain(|(k, _)| *k != key);
        if entries.len() >= KMEANS_CACHE_ENTRIES {
            entries.pop_front();
        }
        entries.push_back((key, value));
    }

    /// Maps kept.
    pub fn len(&self) -> usize {
        self.entries.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[utoipa::path(get, path = "/api/v1/sessions/{session_id}/map", tag = "results", security(("bearer" = [])),
    params(("session_id" = String, Path), MapParams),
    responses((status = 200, body = LineMap), (status = 401, body = Problem), (status = 403, body = Problem),
        (status = 404, body = Problem), (status = 422, body = Problem)))]
async fn get_map(
    State(state): State<AppState>,
    principal: Principal,
    Path(session_id): Path<String>,
    params: Result<Query<MapParams>, QueryRejection>,
) -> ApiResult<Json<LineMap>> {
    // `k` is the only parameter that can fail to parse (found by schemathesis: was a plain 400).
    let Query(params) = params.map_err(|e| {
        ApiError::invalid(
            "/k",
            format!("must be a whole number 1 to 1000 ({})", e.body_text()),
        )
    })?;
    let row = session_or_404(&state, &session_id).await?;
    principal.require_read(&row.room_id)?;
    let method = params.method.unwrap_or_else(|| "lines".into());
    if method != "lines" && method != "kmeans" {
        return Err(ApiError::invalid("/method", "must be `lines` or `kmeans`"));
    }
    let k = params.k.unwrap_or(30);
    if !(1..=1000).contains(&k) {
        return Err(ApiError::invalid("/k", "must be 1 to 1000"));
    }
    // The open session's newest map from memory, else the stored one.
    let live = state.sessions.handle(&session_id).and_then(|h| h.map());
    let (stamp, segments, points): (Option<f64>, Vec<Segment>, Vec<Point2<f64>>) = match live {
        Some(map) => (
            Some(map.stamp),
            map.segments.clone(),
            if method == "kmeans" {
                map.static_points.clone()
            } else {
                Vec::new()
            },
        ),
        None => match state.store.load_map(&session_id).await? {
            Some(map) => (Some(map.stamp), map.segments, map.static_points),
            None => (None, Vec::new(), Vec::new()),
        },
    };
    let segments = if method == "kmeans" {
        let key = (session_id.clone(), stamp.unwrap_or(f64::NAN).to_bits(), k);
        match state.kmeans_cache.get(&key) {
            Some(cached) => {
                state.metrics.kmeans_cache_hits.inc();
                cached.as_ref().clone()
            }
            None => {
                state.metrics.kmeans_cache_misses.inc();
                let computed =
                    tokio::task::spawn_blocking(move || kmeans_map(&points, k, KMEANS_SEED))
                        .await
                        .map_err(|e| ApiError::Internal(format!("k-means: {e}")))?;
                state
                    .kmeans_cache
                    .put(key, std::sync::Arc::new(computed.clone()));
                computed
            }
        }
    } else {
        segments
    };
    Ok(Json(LineMap {
        stamp,
        method,
        segments: segments
            .into_iter()
            .map(|s| MapSegment {
                x1: s.x1,
                y1: s.y1,
                x2: s.x2,
                y2: s.y2,
                support: s.support,
            })
            .collect(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cache_is_bounded_and_least_recently_used_go() {
        let cache = KmeansCache::default();
        let map = std::sync::Arc::new(Vec::new());
        let key = |k| ("ses".to_string(), 1.5f64.to_bits(), k);
        for k in 0..100 {
            cache.put(key(k), map.clone());
            // Key 0 is asked for all the time, so it stays.
            assert!(cache.get(&key(0)).is_some());
            assert!(cache.len() <= KMEANS_CACHE_ENTRIES);
        }
        assert_eq!(cache.len(), KMEANS_CACHE_ENTRIES);
        assert!(cache.get(&key(99)).is_some());
        assert!(cache.get(&key(50)).is_none());
    }
}
