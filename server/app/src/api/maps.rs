//! The line map of a session's static surroundings.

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
        tokio::task::spawn_blocking(move || kmeans_map(&points, k, KMEANS_SEED))
            .await
            .map_err(|e| ApiError::Internal(format!("k-means: {e}")))?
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
