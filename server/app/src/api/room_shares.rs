//! Fairness between rooms: each room's share of scan ingest.
//!
//! The server-wide limits (`max_concurrent_ingest`, `max_ingest_backlog`, see
//! [`super::limits`]) protect the server; these protect the rooms from one
//! another. One room may hold at most `room_ingest_share` of the server's
//! concurrent ingest requests and of its backlog of accepted, unprocessed scans
//! (here), and of the journal writer's queue ([`crate::session::Sessions::ingest`]);
//! beyond that *that room* gets 503 with `Retry-After`, and the rest of the
//! server's capacity stays free for the other rooms. A share of 1 turns this off.
//! The map holds only rooms with a request in flight, so it is bounded by the
//! concurrency limit.

use super::AppState;
use super::error::{ApiError, ApiResult};
use crate::session::room_counts::{RoomHold, share_of};

/// Admits one ingest request of `room_id`, whose open session has `backlog` scans
/// waiting, or refuses it with 503 when the room is over its share.
pub fn admit<'a>(state: &'a AppState, room_id: &str, backlog: usize) -> ApiResult<RoomHold<'a>> {
    let config = &state.config;
    if let Some(cap) = share_of(config.max_ingest_backlog, config.room_ingest_share)
        && backlog >= cap
    {
        state.metrics.room_share_refused.inc();
        return Err(ApiError::Unavailable(
            format!(
                "{backlog} scans of this room wait for the pipeline (its share is {cap}); retry later"
            ),
            1,
        ));
    }
    let cap = share_of(config.max_concurrent_ingest, config.room_ingest_share);
    state.limits.room_shares.try_hold(room_id, cap).map_err(|n| {
        state.metrics.room_share_refused.inc();
        ApiError::Unavailable(
            format!(
                "{n} ingest requests of this room are being served (its share is {}); retry later",
                cap.unwrap_or(n)
            ),
            1,
        )
    })
}
