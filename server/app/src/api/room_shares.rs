//! Fairness between rooms: each room's share of scan ingest.
//!
//! The server-wide limits (`max_concurrent_ingest`, `max_ingest_backlog`, see
//! [`super::limits`]) protect the server; these protect the rooms from one
//! another. One room may hold at most `room_ingest_share` of the server's
//! concurrent ingest requests and of its backlog of accepted, unprocessed scans;
//! beyond that *that room* gets 503 with `Retry-After`, and the rest of the
//! server's capacity stays free for the other rooms. A share of 1 turns this off.
//! The map holds only rooms with a request in flight, so it is bounded by the
//! concurrency limit.

use std::collections::HashMap;
use std::sync::Mutex;

use super::AppState;
use super::error::{ApiError, ApiResult};

/// Ingest requests in flight per room.
#[derive(Default)]
pub struct RoomShares {
    in_flight: Mutex<HashMap<String, usize>>,
}

/// A room's ingest slot, given back on drop.
pub struct RoomSlot<'a> {
    shares: &'a RoomShares,
    room_id: String,
}

impl Drop for RoomSlot<'_> {
    fn drop(&mut self) {
        let mut in_flight = self
            .shares
            .in_flight
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        if let Some(n) = in_flight.get_mut(&self.room_id) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                in_flight.remove(&self.room_id);
            }
        }
    }
}

/// A room's share of `total` (0 = no limit): at least 1.
fn share_of(total: usize, share: f64) -> Option<usize> {
    (total > 0 && share < 1.0).then(|| ((total as f64 * share).floor() as usize).max(1))
}

impl RoomShares {
    /// Rooms with requests in flight.
    pub fn rooms(&self) -> usize {
        self.in_flight
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .len()
    }
}

/// Admits one ingest request of `room_id`, whose open session has `backlog` scans
/// waiting, or refuses it with 503 when the room is over its share.
pub fn admit<'a>(state: &'a AppState, room_id: &str, backlog: usize) -> ApiResult<RoomSlot<'a>> {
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
    let shares = &state.limits.room_shares;
    let mut in_flight = shares.in_flight.lock().unwrap_or_else(|e| e.into_inner());
    let n = in_flight.get(room_id).copied().unwrap_or(0);
    if let Some(cap) = share_of(config.max_concurrent_ingest, config.room_ingest_share)
        && n >= cap
    {
        state.metrics.room_share_refused.inc();
        return Err(ApiError::Unavailable(
            format!(
                "{n} ingest requests of this room are being served (its share is {cap}); retry later"
            ),
            1,
        ));
    }
    in_flight.insert(room_id.to_string(), n + 1);
    Ok(RoomSlot {
        shares,
        room_id: room_id.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_round_down_but_never_to_nothing() {
        assert_eq!(share_of(256, 0.5), Some(128));
        assert_eq!(share_of(3, 0.1), Some(1));
        assert_eq!(share_of(0, 0.5), None);
        assert_eq!(share_of(256, 1.0), None);
    }
}
