//! Per-room counts of things held at once, each room capped at its share of a
//! server-wide total (issue #17, fairness between rooms).
//!
//! Used for a room's ingest requests in flight (`api::room_shares`) and for its
//! scan jobs at the journal writer (queued, being committed or waiting for the
//! sync; [`super::Sessions::ingest`]). A map holds only rooms that hold something
//! now, so it is bounded by what the server lets be held at once.

use std::collections::HashMap;
use std::sync::Mutex;

/// How many things each room holds now.
#[derive(Default)]
pub struct RoomCounts {
    held: Mutex<HashMap<String, usize>>,
}

/// One thing a room holds, given back on drop.
pub struct RoomHold<'a> {
    counts: &'a RoomCounts,
    room_id: String,
}

impl Drop for RoomHold<'_> {
    fn drop(&mut self) {
        let mut held = self.counts.held.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(n) = held.get_mut(&self.room_id) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                held.remove(&self.room_id);
            }
        }
    }
}

/// A room's share of `total` (`None`: no limit, when `total` is 0 or `share` is 1
/// or more), rounded down but at least 1.
pub fn share_of(total: usize, share: f64) -> Option<usize> {
    (total > 0 && share < 1.0).then(|| ((total as f64 * share).floor() as usize).max(1))
}

impl RoomCounts {
    /// Takes one more for `room_id` unless it already holds `cap` (`None`: no cap);
    /// the error is how many it holds.
    pub fn try_hold(&self, room_id: &str, cap: Option<usize>) -> Result<RoomHold<'_>, usize> {
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        let n = held.get(room_id).copied().unwrap_or(0);
        if cap.is_some_and(|cap| n >= cap) {
            return Err(n);
        }
        held.insert(room_id.to_string(), n + 1);
        Ok(RoomHold {
            counts: self,
            room_id: room_id.to_string(),
        })
    }

    /// Rooms that hold something now.
    pub fn rooms(&self) -> usize {
        self.held.lock().unwrap_or_else(|e| e.into_inner()).len()
    }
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

    #[test]
    fn a_room_at_its_cap_is_refused_until_it_gives_one_back() {
        let counts = RoomCounts::default();
        let a1 = counts.try_hold("a", Some(2)).expect("first");
        let _a2 = counts.try_hold("a", Some(2)).expect("second");
        assert_eq!(counts.try_hold("a", Some(2)).err(), Some(2));
        // Another room is not held back by the first.
        let b = counts.try_hold("b", Some(2)).expect("another room");
        drop(a1);
        assert!(counts.try_hold("a", Some(2)).is_ok());
        drop(b);
        assert_eq!(counts.rooms(), 1, "a room holding nothing is forgotten");
    }
}
