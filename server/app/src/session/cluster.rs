//! Several servers on one PostgreSQL database (issue #23): which server runs each
//! open session's worker, and how the others take scans and stream frames for it.
//!
//! - **Leases** (`store::leases`): the server that opens a session takes its lease
//!   and runs its worker; the lease keeper renews its leases every
//!   [`RENEW_EVERY`] for [`LEASE_TTL_S`] and takes up to [`TAKE_PER_TICK`] expired
//!   ones per round (a dead server's sessions), resuming each from its newest
//!   checkpoint. A worker's results carry its lease token and are stored only while
//!   the lease still has it, so a server that paused past its expiry stores nothing
//!   once another has taken over; the keeper stops that worker when its renewal fails.
//! - **Ingest anywhere**: a server that gets scans for a session whose worker runs
//!   elsewhere follows it (a handle without a worker) and journals them; the commit
//!   notifies [`JOURNAL_CHANNEL`] (`instance session count`) and the owner's
//!   listener makes its worker read the journal and counts the scans in its
//!   backlog: the ingest limits (`journal_depth`, a room's share) count the scans
//!   waiting for a server's own workers, wherever they were posted. The append
//!   locks the session's row, so per session the commits come in the order of
//!   their seqs whichever server made them.
//! - **Closing anywhere**: a close sets the session's `close_requested` (no scan
//!   gets in after it); the owner's keeper sees it within a round and closes.
//! - **Live streams anywhere**: the owner relays each chunk's frames on
//!   [`LIVE_CHANNEL`]; a server with a followed handle hands them to its live
//!   clients. Only frames (and the session's close) cross servers; zone events and
//!   counts, maps and points stay on the owner's streams.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use lidarspace_core::pipeline::Frame;
use lidarspace_model::SessionState;
use serde::Deserialize;
use tokio::sync::mpsc;

use super::{CLOSED, CLOSING, SessionHandle, Sessions, recover};
use crate::store::StoreResult;
use crate::store::leases::JOURNAL_CHANNEL;

/// A lease's life after its last renewal, seconds of the database's clock. With a
/// renewal every second, three in a row may fail before the lease goes; a dead
/// server's sessions are taken over within this plus one round plus the restore.
pub const LEASE_TTL_S: f64 = 4.0;
/// How often the keeper renews, takes expired leases and looks for closes.
const RENEW_EVERY: Duration = Duration::from_secs(1);
/// Expired leases one server takes per round, so a dead server's sessions spread
/// over the survivors instead of all going to the first to look. (At its start a
/// server takes every session nobody runs: after a restart of a lone server they
/// are all its own.)
const TAKE_PER_TICK: i64 = 32;
const TAKE_AT_START: i64 = 100_000;
/// Chunks of frames waiting for the relay; beyond it they are dropped and counted.
pub const RELAY_QUEUE: usize = 1024;
/// The channel on which owners relay frames: `{"i": instance, "s": session, "f": [frames]}`.
pub const LIVE_CHANNEL: &str = "lidarspace_live";
/// Largest notification payload PostgreSQL takes is 8000 bytes; a frame too large
/// for one alone (hundreds of people) is not relayed.
const NOTIFY_BYTES: usize = 7900;

/// One chunk's frames of a session this server owns, for other servers' live clients.
pub struct Relayed {
    pub session_id: String,
    pub frames: Vec<Frame>,
}

#[derive(Deserialize)]
struct LivePayload {
    i: String,
    s: String,
    f: Vec<Frame>,
}

/// Takes the leases nobody holds (sessions left open by a previous run) at once,
/// then keeps leases, relays and listens in the background.
pub async fn start(sessions: Sessions, relayed: mpsc::Receiver<Relayed>) -> StoreResult<()> {
    round(&sessions, TAKE_AT_START).await;
    tokio::spawn(keep_leases(sessions.clone()));
    tokio::spawn(relay(sessions.clone(), relayed));
    tokio::spawn(listen(sessions));
    Ok(())
}

async fn keep_leases(sessions: Sessions) {
    let mut every = tokio::time::interval(RENEW_EVERY);
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    every.tick().await;
    loop {
        every.tick().await;
        round(&sessions, TAKE_PER_TICK).await;
    }
}

/// One round of the keeper: renew, stop what was lost, close what was asked,
/// retire followed sessions that closed, take expired leases, follow watched rooms.
async fn round(sessions: &Sessions, take: i64) {
    let inner = &sessions.inner;
    if inner.shutting_down.load(Ordering::Acquire) {
        return;
    }
    let store = &inner.store;
    let metrics = &inner.metrics;
    let owned = sessions.owned_handles();
    let held: Vec<(String, i64)> = owned
        .iter()
        .filter(|h| !h.is_fenced())
        .filter_map(|h| Some((h.id.clone(), h.lease_token?)))
        .collect();
    match store.renew_leases(&held, LEASE_TTL_S).await {
        Ok(renewed) => {
            metrics.lease_renewals.inc_by(renewed.len() as u64);
            let renewed: HashSet<&str> = renewed.iter().map(String::as_str).collect();
            for handle in &owned {
                let lost = handle.lease_token.is_some()
                    && !handle.is_fenced()
                    && !renewed.contains(handle.id.as_str())
                    && handle.state.load(Ordering::Acquire) != CLOSED;
                if lost && sessions.is_active(&handle.id) {
                    lose(sessions, handle);
                }
            }
        }
        Err(e) => {
            tracing::warn!(error = %e, "renewing session leases failed; retrying next round")
        }
    }

    let followed: Vec<Arc<SessionHandle>> = inner
        .followed
        .lock()
        .unwrap_or_else(recover)
        .values()
        .cloned()
        .collect();
    let ids: Vec<String> = owned
        .iter()
        .chain(&followed)
        .map(|h| h.id.clone())
        .collect();
    match store.session_states(&ids).await {
        Ok(states) => {
            let states: HashMap<String, (bool, bool)> = states
                .into_iter()
                .map(|(id, close_requested, closed)| (id, (close_requested, closed)))
                .collect();
            for handle in &owned {
                if states.get(&handle.id).is_some_and(|s| s.0) && handle.is_open() {
                    tracing::info!(session = %handle.id, "closing: asked on another server");
                    let (sessions, handle) = (sessions.clone(), handle.clone());
                    tokio::spawn(async move { sessions.close_owned(&handle).await });
                }
            }
            for handle in &followed {
                match states.get(&handle.id) {
                    None | Some((_, true)) => retire(sessions, handle),
                    Some((true, false)) => handle.set_state(CLOSING),
                    Some((false, false)) => {}
                }
            }
        }
        Err(e) => tracing::warn!(error = %e, "reading session states failed; retrying next round"),
    }

    match store.unleased_open_sessions(take).await {
        Ok(rows) => {
            for row in rows {
                // One of ours whose renewal failed a while: renewing keeps its token.
                if sessions.is_active(&row.id) {
                    continue;
                }
                take_over(sessions, &row.id).await;
            }
        }
        Err(e) => {
            tracing::warn!(error = %e, "looking for unleased sessions failed; retrying next round")
        }
    }

    // Live clients of a room whose session runs elsewhere: follow it here.
    let watched: Vec<String> = inner
        .room_sessions
        .lock()
        .unwrap_or_else(recover)
        .iter()
        .filter(|(_, tx)| tx.receiver_count() > 0 && tx.borrow().is_none())
        .map(|(room, _)| room.clone())
        .collect();
    for room_id in watched {
        match store.open_session_of(&room_id).await {
            Ok(Some(row)) => {
                if let Err(e) = sessions.handle_or_follow(&row).await {
                    tracing::warn!(room = %room_id, error = %e, "following the room's session failed");
                }
            }
            Ok(None) => {}
            Err(e) => {
                tracing::warn!(room = %room_id, error = %e, "reading the room's session failed")
            }
        }
    }
    let owned_now = inner.active.lock().unwrap_or_else(recover).len();
    metrics
        .sessions_owned
        .set(i64::try_from(owned_now).unwrap_or(i64::MAX));
}

/// Takes an expired lease and starts the session's worker from its newest checkpoint.
async fn take_over(sessions: &Sessions, session_id: &str) {
    let store = &sessions.inner.store;
    let token = match store.acquire_lease(session_id, LEASE_TTL_S).await {
        Ok(Some(token)) => token,
        // Another server was faster, or the session closed meanwhile.
        Ok(None) => return,
        Err(e) => {
            tracing::warn!(session = %session_id, error = %e, "taking a lease failed");
            return;
        }
    };
    // Read after the lease is ours: the former owner can store nothing more, so
    // this journal position is final.
    let row = match store.get_session(session_id).await {
        Ok(Some(row)) if row.state == SessionState::Open => row,
        Ok(_) => return,
        Err(e) => {
            // The lease expires again and is taken next round (here or elsewhere).
            tracing::warn!(session = %session_id, error = %e, "reading a taken session failed");
            return;
        }
    };
    if token > 1 {
        sessions.inner.metrics.lease_takeovers.inc();
        tracing::info!(session = %session_id, token, processed_seq = row.processed_seq, "took over the session's worker");
    } else {
        tracing::info!(session = %session_id, processed_seq = row.processed_seq, "resuming open session");
    }
    if let Err(e) = sessions.activate(row, Some(token)).await {
        tracing::warn!(session = %session_id, error = %e, "starting a taken session's worker failed");
    }
}

/// Another server holds the session's lease now: its worker here stops.
fn lose(sessions: &Sessions, handle: &Arc<SessionHandle>) {
    tracing::warn!(session = %handle.id, "the session's lease went to another server; its worker here stops");
    sessions.inner.metrics.leases_lost.inc();
    handle.fence();
    sessions
        .inner
        .active
        .lock()
        .unwrap_or_else(recover)
        .remove(&handle.id);
    sessions.unpublish_room(handle);
    // Its live clients follow the session again, from wherever it runs now.
    handle.superseded.send_replace(true);
}

/// A followed session closed (or went): its live clients are told, the handle goes.
fn retire(sessions: &Sessions, handle: &Arc<SessionHandle>) {
    sessions.closed_here(handle, &sessions.inner.followed);
}

/// Sends owned sessions' frames to the other servers, batching what has queued up.
async fn relay(sessions: Sessions, mut relayed: mpsc::Receiver<Relayed>) {
    let store = sessions.inner.store.clone();
    let prefix = format!(
        "{{\"i\":{},\"s\":",
        serde_json::Value::from(store.instance_id())
    );
    while let Some(first) = relayed.recv().await {
        let mut batch = vec![first];
        while batch.len() < 256 {
            match relayed.try_recv() {
                Ok(next) => batch.push(next),
                Err(_) => break,
            }
        }
        let mut payloads = Vec::new();
        for chunk in batch {
            let head = format!(
                "{prefix}{},\"f\":[",
                serde_json::Value::from(chunk.session_id)
            );
            let mut payload = head.clone();
            for frame in &chunk.frames {
                let Ok(json) = serde_json::to_string(frame) else {
                    continue;
                };
                if head.len() + json.len() + 2 > NOTIFY_BYTES {
                    sessions.inner.metrics.live_relay_dropped.inc();
                    continue;
                }
                if payload.len() + json.len() + 3 > NOTIFY_BYTES {
                    payload.push_str("]}");
                    payloads.push(std::mem::replace(&mut payload, head.clone()));
                }
                if payload.len() > head.len() {
                    payload.push(',');
                }
                payload.push_str(&json);
            }
            if payload.len() > head.len() {
                payload.push_str("]}");
                payloads.push(payload);
            }
        }
        if let Err(e) = store.notify(LIVE_CHANNEL, &payloads).await {
            tracing::warn!(error = %e, "relaying frames to other servers failed; they miss these frames");
        }
    }
}

/// Listens for other servers' journal appends and frames, reconnecting when the
/// connection goes; after a gap every owned worker reads the journal again.
async fn listen(sessions: Sessions) {
    let store = sessions.inner.store.clone();
    loop {
        match store.listen(&[JOURNAL_CHANNEL, LIVE_CHANNEL]).await {
            Ok(Some(mut listener)) => {
                // Appends made before the listening began were never announced.
                sessions.every_journal_has_more();
                loop {
                    match listener.try_recv().await {
                        Ok(Some(n)) => on_notification(&sessions, n.channel(), n.payload()),
                        // Reconnected: what was sent meanwhile is lost.
                        Ok(None) => sessions.every_journal_has_more(),
                        Err(e) => {
                            tracing::warn!(error = %e, "listening to other servers failed; reconnecting");
                            break;
                        }
                    }
                }
            }
            Ok(None) => return,
            Err(e) => tracing::warn!(error = %e, "listening to other servers failed; retrying"),
        }
        tokio::time::sleep(RENEW_EVERY).await;
    }
}

fn on_notification(sessions: &Sessions, channel: &str, payload: &str) {
    let me = sessions.inner.store.instance_id();
    if channel == JOURNAL_CHANNEL {
        let mut fields = payload.split(' ');
        let (Some(sender), Some(session_id)) = (fields.next(), fields.next()) else {
            return;
        };
        let count = fields.next().and_then(|c| c.parse().ok()).unwrap_or(0);
        if sender == me {
            return;
        }
        if let Some(handle) = sessions.owned_handle(session_id) {
            handle.appended_elsewhere(count);
        }
    } else if channel == LIVE_CHANNEL {
        let Ok(live) = serde_json::from_str::<LivePayload>(payload) else {
            tracing::debug!("an unreadable relayed frame; skipped");
            return;
        };
        if live.i == me {
            return;
        }
        let followed = sessions
            .inner
            .followed
            .lock()
            .unwrap_or_else(recover)
            .get(&live.s)
            .cloned();
        if let Some(handle) = followed {
            super::worker::publish_frames(&handle, &live.f);
        }
    }
}
