//! Anonymous floods: failed authentications, remembered so that they cost little.
//!
//! Two small bounded maps of one server:
//! - a negative cache of bearer secrets (by SHA-256) the store did not know, kept
//!   [`NEGATIVE_TTL`]: presenting one again is a 401 with no database query;
//! - a failure budget per client address (a token bucket of [`FAIL_BURST`]
//!   refilled at [`FAIL_PER_S`]): an address that has spent it gets 429 for any
//!   secret the server has not seen authenticate (the per-token limiter's keys),
//!   again with no database query and no per-token bucket.
//!
//! The admin token is recognised in memory and never refused here. Both maps
//! evict expired or refilled entries first, then the oldest eighth. Counted in
//! `lidarspace_auth_failures_total` (store lookups that failed) and
//! `lidarspace_auth_refused_unchecked_total` (refused from memory).

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// How long an unknown secret is answered from memory.
pub const NEGATIVE_TTL: Duration = Duration::from_secs(30);
/// Unknown secrets remembered at most.
pub const NEGATIVE_CAPACITY: usize = 4096;
/// Client addresses whose failure budget is kept at most.
pub const ADDRESS_CAPACITY: usize = 4096;
/// Failed authentications an address may make at once.
pub const FAIL_BURST: f64 = 20.0;
/// Failed authentications an address may make per second on average.
pub const FAIL_PER_S: f64 = 1.0;

#[derive(Default)]
pub struct AuthFailures {
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    /// Unknown secret hash → when it was found unknown.
    unknown: HashMap<[u8; 32], Instant>,
    /// Client address → (failures it may still make, when that was computed).
    budget: HashMap<IpAddr, (f64, Instant)>,
}

/// What to do with a presented secret before asking the store.
#[derive(Debug, PartialEq)]
pub enum Precheck {
    /// Ask the store.
    Lookup,
    /// Found unknown moments ago: 401.
    KnownBad,
    /// The address has used up its failures: 429 after this many seconds.
    AddressBlocked(u64),
}

impl AuthFailures {
    /// `seen_ok`: the secret has authenticated before (it has a limiter bucket).
    pub fn precheck(
        &self,
        hash: &[u8; 32],
        client: Option<IpAddr>,
        seen_ok: bool,
        now: Instant,
    ) -> Precheck {
        let state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if state
            .unknown
            .get(hash)
            .is_some_and(|at| now.saturating_duration_since(*at) < NEGATIVE_TTL)
        {
            return Precheck::KnownBad;
        }
        if seen_ok {
            return Precheck::Lookup;
        }
        if let Some((left, at)) = client.and_then(|c| state.budget.get(&c)) {
            let left = refill(*left, *at, now);
            if left < 1.0 {
                let wait_s = ((1.0 - left) / FAIL_PER_S).ceil() as u64;
                return Precheck::AddressBlocked(wait_s.max(1));
            }
        }
        Precheck::Lookup
    }

    /// The store did not know `hash`, presented from `client`.
    pub fn record(&self, hash: [u8; 32], client: Option<IpAddr>, now: Instant) {
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if !state.unknown.contains_key(&hash) && state.unknown.len() >= NEGATIVE_CAPACITY {
            state
                .unknown
                .retain(|_, at| now.saturating_duration_since(*at) < NEGATIVE_TTL);
            if state.unknown.len() >= NEGATIVE_CAPACITY {
                evict_oldest_eighth(&mut state.unknown, |at| *at);
            }
        }
        state.unknown.insert(hash, now);
        let Some(client) = client else { return };
        if !state.budget.contains_key(&client) && state.budget.len() >= ADDRESS_CAPACITY {
            state
                .budget
                .retain(|_, (left, at)| refill(*left, *at, now) < FAIL_BURST);
            if state.budget.len() >= ADDRESS_CAPACITY {
                evict_oldest_eighth(&mut state.budget, |(_, at)| *at);
            }
        }
        let (left, at) = state.budget.entry(client).or_insert((FAIL_BURST, now));
        *left = (refill(*left, *at, now) - 1.0).max(0.0);
        *at = now;
    }

    /// Entries kept: (unknown secrets, client addresses).
    pub fn entries(&self) -> (usize, usize) {
        let state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        (state.unknown.len(), state.budget.len())
    }
}

/// Drops the eighth of `map` with the oldest stamps (at least one entry), so that a
/// full map is not scanned for every insert.
fn evict_oldest_eighth<K: Copy + Eq + std::hash::Hash, V>(
    map: &mut HashMap<K, V>,
    stamp: impl Fn(&V) -> Instant,
) {
    let mut by_age: Vec<(Instant, K)> = map.iter().map(|(k, v)| (stamp(v), *k)).collect();
    let count = (by_age.len() / 8).max(1).min(by_age.len());
    by_age.select_nth_unstable_by_key(count - 1, |(at, _)| *at);
    for (_, key) in &by_age[..count] {
        map.remove(key);
    }
}

fn refill(left: f64, at: Instant, now: Instant) -> f64 {
    (left + now.saturating_duration_since(at).as_secs_f64() * FAIL_PER_S).min(FAIL_BURST)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_secrets_are_remembered_and_addresses_run_out() {
        let failures = AuthFailures::default();
        let t0 = Instant::now();
        let client = Some(IpAddr::from([10, 0, 0, 1]));
        let other = Some(IpAddr::from([10, 0, 0, 2]));
        for i in 0..FAIL_BURST as u32 {
            let mut hash = [0u8; 32];
            hash[..4].copy_from_slice(&i.to_le_bytes());
            assert_eq!(
                failures.precheck(&hash, client, false, t0),
                Precheck::Lookup
            );
            failures.record(hash, client, t0);
            assert_eq!(
                failures.precheck(&hash, other, false, t0),
                Precheck::KnownBad
            );
        }
        let fresh = [0xff; 32];
        assert_eq!(
            failures.precheck(&fresh, client, false, t0),
            Precheck::AddressBlocked(1)
        );
        // A secret that authenticated before still goes to the store; other addresses too.
        assert_eq!(
            failures.precheck(&fresh, client, true, t0),
            Precheck::Lookup
        );
        assert_eq!(
            failures.precheck(&fresh, other, false, t0),
            Precheck::Lookup
        );
        // The budget refills, and the negative cache forgets.
        let later = t0 + NEGATIVE_TTL;
        assert_eq!(
            failures.precheck(&fresh, client, false, later),
            Precheck::Lookup
        );
        assert_eq!(
            failures.precheck(&[0; 32], client, false, later),
            Precheck::Lookup
        );
    }

    #[test]
    fn both_maps_stay_bounded() {
        let failures = AuthFailures::default();
        let t0 = Instant::now();
        for i in 0..(NEGATIVE_CAPACITY.max(ADDRESS_CAPACITY) + 100) as u32 {
            let mut hash = [0u8; 32];
            hash[..4].copy_from_slice(&i.to_le_bytes());
            let client = IpAddr::from((i as u128 + 1).to_be_bytes());
            failures.record(hash, Some(client), t0);
        }
        let (unknown, addresses) = failures.entries();
        assert!(unknown <= NEGATIVE_CAPACITY && addresses <= ADDRESS_CAPACITY);
    }
}
