//! Sessions at run time: the registry of open sessions ([`Sessions`]), each one's
//! shared state ([`SessionHandle`]: its sensors, inbox, live channel and newest map),
//! the single journal [`writer`], one [`worker`] per open session, and [`retention`].
//! On a database several servers share, [`cluster`] decides which of them runs each
//! session's worker and carries scans and frames between them.
//! How a scan moves through them is told in the README's Architecture section.

pub mod cluster;
pub mod deletion;
pub mod retention;
pub mod room_counts;
pub mod track_retention;
pub mod worker;
pub mod writer;
pub mod zone_retention;

use std::collections::HashMap;
use std::sync::atomic::AtomicBool;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use lidarspace_core::pipeline::Frame;
use lidarspace_core::zones::{ZoneCount, ZoneEvent};
use tokio::sync::{Notify, broadcast, mpsc, oneshot, watch};

use lidarspace_model::{MapSnapshot, Pose, Sensor, SessionState, Zone};

use crate::metrics::Metrics;
use crate::store::{JournalRow, JournalScan, SessionRow, Store, StoreError, StoreResult};

/// What a live client is sent (issue "Live stream").
#[derive(Clone, Debug)]
pub enum LiveEvent {
    Frame(Frame),
    /// One scan while someone watches points (`SessionHandle::watch_points`).
    Points {
        stamp: f64,
        sensor_id: String,
        /// Foreground points in the room frame, x0, y0, x1, … metres.
        foreground: Vec<f32>,
        /// Every valid beam's point in the room frame.
        all: Vec<f32>,
        /// The scan as received, metres per beam (NaN = no return), for Foxglove's LaserScan.
        ranges: Vec<f32>,
        /// The scan's own pose (moving sensors); else the sensor's registered one holds.
        pose: Option<lidarspace_model::Pose>,
    },
    /// The line map changed.
    Map(Arc<MapSnapshot>),
    Session {
        session_id: String,
        state: SessionState,
    },
    /// A zone event of a frame.
    Zone(ZoneEvent),
    /// Every zone's counts after a frame, when they changed.
    Counts(Arc<ZoneCounts>),
    /// A sensor declared down (silent for `sensor_down_s`) or back up, in scan time.
    Sensor {
        stamp: f64,
        sensor_id: String,
        down: bool,
    },
    /// A sensor's bump warning raised or cleared, in scan time (see `pipeline::bump`).
    SensorBump {
        stamp: f64,
        sensor_id: String,
        bumped: bool,
        /// Estimated minus registered pose: x, y metres (room frame), θ radians.
        offset: [f64; 3],
    },
    /// The room's current zones and lines, each time the worker reads them (when the session
    /// starts and after each change); for Foxglove's `/zones` (our JSON stream has no such message).
    Zones(Arc<Vec<Zone>>),
}

/// Every zone's occupancy and counters after the frame at `stamp`.
#[derive(Clone, Debug, PartialEq)]
pub struct ZoneCounts {
    pub stamp: f64,
    pub zones: Vec<ZoneCount>,
}

const OPEN: u8 = 0;
const CLOSING: u8 = 1;
const CLOSED: u8 = 2;

/// A sensor as a session knows it: its index in the pipeline and its beam count.
#[derive(Clone, Debug)]
pub struct SensorSlot {
    pub index: usize,
    pub beam_count: usize,
    pub sensor: Sensor,
}

/// A sensor's new pose, with the sensor's index in the pipeline.
pub type PoseUpdate = (usize, Pose);

/// One open session's shared state. A server sharing its database with others
/// (PostgreSQL) holds an *owned* handle for the sessions whose worker it runs and a
/// *followed* one for sessions it takes scans for or streams while another server
/// runs the worker ([`cluster`]).
pub struct SessionHandle {
    id: String,
    room_id: String,
    /// Whether this server runs the session's worker.
    owned: bool,
    /// The lease token the worker runs under on a shared database (None on SQLite).
    lease_token: Option<i64>,
    /// The lease was lost to another server: the worker stops without storing more.
    fenced: AtomicBool,
    /// Whether this server's commits are all there is (SQLite): then the inbox holds
    /// every new row in order. On a shared database it only wakes the worker.
    inbox_complete: bool,
    /// Another handle of this server now stands for the session (a followed one became
    /// owned, or an owned one lost its lease): live streams move over to it.
    superseded: watch::Sender<bool>,
    /// The room's (width_m, depth_m), for checking the poses scans carry.
    room_extent: Option<(f64, f64)>,
    /// The room's sensors when the session opened, by id.
    sensors: HashMap<String, SensorSlot>,
    /// Open, closing or closed.
    state: AtomicU8,
    /// Newest processed stamp per sensor id: a scan older than this is late.
    newest_processed: Mutex<HashMap<String, f64>>,
    /// Journal rows committed and not yet taken by the worker (see [`Inbox`]).
    inbox: Mutex<Inbox>,
    /// Wakes the worker when new journal rows are committed or the session closes.
    wake: Notify,
    /// Set once a close has begun and every scan accepted before it is committed:
    /// from then on the worker's empty inbox means it has everything.
    close_committed: std::sync::atomic::AtomicBool,
    /// Becomes true once the worker has drained and stored everything after close.
    closed: watch::Sender<bool>,
    /// Sensor poses changed since the worker last looked (sensor index, x, y, theta).
    pose_updates: Mutex<Vec<PoseUpdate>>,
    /// Frames and other live events, newest kept; slow receivers skip ahead.
    live: broadcast::Sender<Arc<LiveEvent>>,
    /// Live clients that asked for `points`: the worker makes them only when one listens.
    points_watchers: std::sync::atomic::AtomicUsize,
    /// The newest line map while the session is open.
    map: Mutex<Option<Arc<MapSnapshot>>>,
    /// The newest frame sent to live clients (it may not be stored yet).
    newest_frame: Mutex<Option<Frame>>,
    /// Scans waiting for this server's worker (0 on a followed handle): the room's share
    /// of the server's ingest backlog (`api::room_shares`). Always changed together with
    /// `depth`; deliveries and the idle reset take the inbox's lock, so neither loses the other.
    backlog: std::sync::atomic::AtomicUsize,
    /// The server's `journal_depth` gauge: the sum of its owned handles' backlogs.
    depth: prometheus_client::metrics::gauge::Gauge,
    /// The room's zones changed since the worker last read them (true at first).
    zones_stale: AtomicBool,
    /// The newest zone counts sent to live clients, for clients that join later.
    newest_counts: Mutex<Option<Arc<ZoneCounts>>>,
    /// The zones the worker read last, for clients that join later (at most
    /// `MAX_ZONES_PER_ROOM` of at most 256 points).
    newest_zones: Mutex<Option<Arc<Vec<Zone>>>>,
}

/// Journal rows on their way from the writer to the worker, so the worker need
/// not read back what was just written. Bounded: when the worker lags, the writer
/// drops what does not fit and says so, and the worker reads the journal instead
/// until it has caught up. It also starts that way, since after a restart the
/// journal may hold rows the inbox never saw.
struct Inbox {
    rows: Vec<JournalRow>,
    /// Rows were dropped (or never delivered) since the worker last emptied it.
    incomplete: bool,
}

/// Most rows an inbox holds (about 4.4 MB of 1081-beam scans).
const INBOX_ROWS: usize = 1024;

/// Where a worker's next rows come from.
pub enum NextRows {
    /// Every row committed after the worker's position, in commit order.
    Inbox(Vec<JournalRow>),
    /// The inbox has been emptied and may miss rows: read the journal.
    Journal,
}

impl SessionHandle {
    /// Called by the writer once `rows` (in commit order) are durable.
    pub(crate) fn deliver(&self, rows: Vec<JournalRow>) {
        if rows.is_empty() {
            return;
        }
        {
            let mut inbox = self.inbox.lock().unwrap_or_else(recover);
            // A followed handle's scans wait for another server's worker, which counts
            // them when it is told of them.
            if self.owned {
                self.add_backlog(rows.len());
            }
            // On a shared database another server may have appended rows with smaller
            // seqs that are not here: the worker reads the journal, which has them all.
            if !self.inbox_complete
                || inbox.incomplete
                || inbox.rows.len() + rows.len() > INBOX_ROWS
            {
                inbox.incomplete = true;
                inbox.rows = Vec::new();
            } else {
                inbox.rows.extend(rows);
            }
        }
        self.wake.notify_one();
    }

    /// The worker's next rows. After [`NextRows::Journal`] every row committed from
    /// then on is delivered again, so a journal read made after it, followed by the
    /// inbox, misses nothing (rows in both are told apart by their seq).
    pub(crate) fn take_rows(&self) -> NextRows {
        let mut inbox = self.inbox.lock().unwrap_or_else(recover);
        if inbox.incomplete {
            inbox.incomplete = false;
            inbox.rows = Vec::new();
            NextRows::Journal
        } else {
            NextRows::Inbox(std::mem::take(&mut inbox.rows))
        }
    }

    pub fn is_open(&self) -> bool {
        self.state.load(Ordering::Acquire) == OPEN
    }

    /// Makes the worker read the journal before the inbox again: rows were appended
    /// that the inbox never saw (by another server, or while notifications were lost).
    pub(crate) fn journal_has_more(&self) {
        self.inbox.lock().unwrap_or_else(recover).incomplete = true;
        self.wake.notify_one();
    }

    /// Another server appended `count` scans for this server's worker.
    pub(crate) fn appended_elsewhere(&self, count: usize) {
        let mut inbox = self.inbox.lock().unwrap_or_else(recover);
        inbox.incomplete = true;
        if self.owned {
            self.add_backlog(count);
        }
        drop(inbox);
        self.wake.notify_one();
    }

    /// `count` more scans wait for this server's worker.
    pub(crate) fn add_backlog(&self, count: usize) {
        self.backlog
            .fetch_add(count, std::sync::atomic::Ordering::Relaxed);
        self.depth.inc_by(count as i64);
    }

    /// The worker found nothing to read: unless rows came in since (the inbox has
    /// them, or says to read the journal), nothing waits for it. This heals what
    /// counting misses or repeats (a notification lost, or racing a takeover's read).
    pub(crate) fn caught_up(&self) {
        let inbox = self.inbox.lock().unwrap_or_else(recover);
        if inbox.rows.is_empty() && !inbox.incomplete {
            self.clear_backlog();
        }
    }

    /// The worker stops here: what waited for it is no longer this server's.
    pub(crate) fn clear_backlog(&self) {
        let before = self.backlog.swap(0, std::sync::atomic::Ordering::Relaxed);
        self.depth.dec_by(before as i64);
    }

    /// Whether the session's lease went to another server (see [`cluster`]).
    pub fn is_fenced(&self) -> bool {
        self.fenced.load(Ordering::Acquire)
    }

    pub(crate) fn fence(&self) {
        self.fenced.store(true, Ordering::Release);
        self.wake.notify_one();
    }

    /// Whether another handle now stands for the session ([`Sessions::handle`] has it).
    pub fn is_superseded(&self) -> bool {
        *self.superseded.borrow()
    }

    /// Waits until another handle stands for the session.
    pub async fn superseded(&self) {
        let mut superseded = self.superseded.subscribe();
        let _ = superseded.wait_for(|s| *s).await;
    }

    /// The lease token the worker's results carry.
    pub fn lease_token(&self) -> Option<i64> {
        self.lease_token
    }

    /// Whether this server runs the session's worker.
    pub fn is_owned(&self) -> bool {
        self.owned
    }
    pub fn is_closing(&self) -> bool {
        self.state.load(Ordering::Acquire) != OPEN
    }
    /// A close has begun and nothing accepted before it is still being committed.
    pub fn close_committed(&self) -> bool {
        self.close_committed.load(Ordering::Acquire)
    }
    fn set_state(&self, state: u8) {
        self.state.store(state, Ordering::Release);
    }
    pub fn newest_processed(&self, sensor_id: &str) -> Option<f64> {
        self.newest_processed
            .lock()
            .unwrap_or_else(recover)
            .get(sensor_id)
            .copied()
    }

    /// The session's id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Scans waiting for this server's worker (0 when another server runs it).
    pub fn backlog(&self) -> usize {
        self.backlog.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The worker processed (or found late) `count` scans.
    pub(crate) fn processed(&self, count: usize) {
        let before = self
            .backlog
            .fetch_update(
                std::sync::atomic::Ordering::Relaxed,
                std::sync::atomic::Ordering::Relaxed,
                |n| Some(n.saturating_sub(count)),
            )
            .unwrap_or(0);
        self.depth.dec_by(before.min(count) as i64);
    }

    pub fn room_extent(&self) -> Option<(f64, f64)> {
        self.room_extent
    }

    pub fn room_id(&self) -> &str {
        &self.room_id
    }

    /// A sensor of the room as the session knows it, by id.
    pub fn sensor(&self, sensor_id: &str) -> Option<&SensorSlot> {
        self.sensors.get(sensor_id)
    }

    /// Closed, with everything it accepted processed and stored.
    pub fn is_closed(&self) -> bool {
        self.is_closing() && *self.closed.borrow()
    }

    /// Follows the session's live events from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<Arc<LiveEvent>> {
        self.live.subscribe()
    }

    /// Counts a live client that wants `points` for as long as the guard lives.
    pub fn watch_points(&self) -> PointsWatch<'_> {
        self.points_watchers.fetch_add(1, Ordering::Relaxed);
        PointsWatch(self)
    }

    /// The newest frame sent to live clients (it may not be stored yet).
    pub fn newest_frame(&self) -> Option<Frame> {
        self.newest_frame.lock().unwrap_or_else(recover).clone()
    }

    /// The newest line map while the session is open.
    pub fn map(&self) -> Option<Arc<MapSnapshot>> {
        self.map.lock().unwrap_or_else(recover).clone()
    }

    /// The newest zone counts sent to live clients.
    pub fn newest_counts(&self) -> Option<Arc<ZoneCounts>> {
        self.newest_counts.lock().unwrap_or_else(recover).clone()
    }

    /// The zones the worker read last (None before it first read them).
    pub fn newest_zones(&self) -> Option<Arc<Vec<Zone>>> {
        self.newest_zones.lock().unwrap_or_else(recover).clone()
    }
}

/// A live client that wants `points` (see [`SessionHandle::watch_points`]).
pub struct PointsWatch<'a>(&'a SessionHandle);

impl Drop for PointsWatch<'_> {
    fn drop(&mut self) {
        self.0.points_watchers.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The one poison policy of the session layer: a lock poisoned by a panic is a bug,
/// logged (the first time in the process) and recovered, never skipped: the value
/// a panicking holder left is still the newest there is.
pub(crate) fn recover<T>(poisoned: PoisonError<T>) -> T {
    static LOGGED: AtomicBool = AtomicBool::new(false);
    if !LOGGED.swap(true, Ordering::Relaxed) {
        tracing::error!(
            "a lock was poisoned by a panicking thread (a bug); carrying on with its value"
        );
    }
    poisoned.into_inner()
}

/// Per-request counts of an ingest.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct IngestCounts {
    pub accepted: usize,
    pub duplicates: usize,
    pub late: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("the session is closed")]
    Closed,
    #[error("the journal writer is overloaded")]
    Overloaded,
    /// The room holds its whole share of the writer's queue (`held` jobs).
    #[error(
        "{held} ingest requests of this room wait for the journal writer (its share is {share})"
    )]
    RoomOverloaded { held: usize, share: usize },
    /// The database cannot take writes now (disk full, locked); retry later.
    #[error("the database is unavailable: {0}")]
    Unavailable(String),
    #[error("the journal write failed: {0}")]
    Failed(String),
    /// A worker's results, refused: another server holds the session's lease now.
    #[error("the session's lease is held by another server")]
    Fenced,
}

impl IngestError {
    pub fn from_store(e: &StoreError) -> IngestError {
        if let StoreError::SessionClosed(_) = e {
            IngestError::Closed
        } else if let StoreError::LeaseLost(_) = e {
            IngestError::Fenced
        } else if e.is_unavailable() {
            IngestError::Unavailable(e.to_string())
        } else {
            IngestError::Failed(e.to_string())
        }
    }
}

/// The registry of open sessions of one server.
#[derive(Clone)]
pub struct Sessions {
    inner: Arc<Inner>,
}

struct Inner {
    store: Store,
    metrics: Metrics,
    writer: mpsc::Sender<writer::WriteJob>,
    active: Mutex<HashMap<String, Arc<SessionHandle>>>,
    /// Open sessions whose worker runs on another server sharing the database, followed
    /// here for ingest and live streams (see [`cluster`]); empty on SQLite.
    followed: Mutex<HashMap<String, Arc<SessionHandle>>>,
    /// Frames for the other servers' live clients (shared database only).
    relay: Option<mpsc::Sender<cluster::Relayed>>,
    /// Set by a graceful shutdown: the lease keeper neither renews nor takes leases.
    shutting_down: AtomicBool,
    /// Serialises opening and closing per room, so a room never has two open sessions.
    room_locks: Mutex<HashMap<String, Arc<tokio::sync::Mutex<()>>>>,
    /// Follows each room's open session, for room-level live streams.
    room_sessions: Mutex<HashMap<String, watch::Sender<Option<Arc<SessionHandle>>>>>,
    workers: Mutex<Vec<tokio::task::JoinHandle<()>>>,
    /// Each room's scan jobs at the writer (queued, committing or syncing), capped
    /// at its share of the queue so one room's flood cannot fill it for all.
    writer_holds: room_counts::RoomCounts,
    limits: SessionLimits,
    /// How the workers keep their state (issue 16).
    durability: Durability,
}

/// What one session may hold, against hostile clients (issue #17).
#[derive(Clone, Copy, Debug)]
pub struct SessionLimits {
    /// Memory of a session's map evidence grid, bytes; beyond it the least-seen parts go.
    pub max_map_bytes: usize,
    /// Lines one session's map keeps; beyond it the least-seen go.
    pub max_map_lines: usize,
    /// Jobs the journal writer's queue holds (ingest requests and workers' results).
    pub writer_queue_jobs: usize,
    /// Most of the writer's queue one room's ingest requests may hold (0 to 1; 1 = no share).
    pub room_writer_share: f64,
}

impl Default for SessionLimits {
    fn default() -> Self {
        SessionLimits {
            max_map_bytes: 128 * 1024 * 1024,
            max_map_lines: 50_000,
            writer_queue_jobs: 1024,
            room_writer_share: 0.5,
        }
    }
}

/// How workers checkpoint their state, so a restart replays little of the journal.
#[derive(Clone, Copy, Debug)]
pub struct Durability {
    /// Scan time between a worker's checkpoints, seconds (> 0).
    pub checkpoint_interval_s: f64,
}

impl Default for Durability {
    fn default() -> Self {
        Durability {
            checkpoint_interval_s: 20.0,
        }
    }
}

impl Sessions {
    /// Starts the writer and a worker for every session left open by a previous run.
    pub async fn start(store: Store, metrics: Metrics) -> StoreResult<Sessions> {
        Sessions::start_with(
            store,
            metrics,
            SessionLimits::default(),
            Durability::default(),
        )
        .await
    }

    /// [`Sessions::start`] with these limits, workers checkpointing as `durability` says.
    pub async fn start_with(
        store: Store,
        metrics: Metrics,
        limits: SessionLimits,
        durability: Durability,
    ) -> StoreResult<Sessions> {
        let tx = writer::start(&store, metrics.clone(), limits.writer_queue_jobs.max(1))?;
        let (relay, relayed) = if store.is_shared() {
            let (relay, relayed) = mpsc::channel(cluster::RELAY_QUEUE);
            (Some(relay), Some(relayed))
        } else {
            (None, None)
        };
        let sessions = Sessions {
            inner: Arc::new(Inner {
                store: store.clone(),
                metrics,
                writer: tx,
                active: Mutex::new(HashMap::new()),
                followed: Mutex::new(HashMap::new()),
                relay,
                shutting_down: AtomicBool::new(false),
                room_locks: Mutex::new(HashMap::new()),
                room_sessions: Mutex::new(HashMap::new()),
                workers: Mutex::new(Vec::new()),
                writer_holds: room_counts::RoomCounts::default(),
                limits,
                durability,
            }),
        };
        if let Some(relayed) = relayed {
            // Sessions left open are resumed by whichever server takes their lease first.
            cluster::start(sessions.clone(), relayed).await?;
            return Ok(sessions);
        }
        for row in store.open_sessions().await? {
            tracing::info!(session = %row.id, processed_seq = row.processed_seq, "resuming open session");
            sessions.activate(row, None).await?;
        }
        Ok(sessions)
    }

    pub fn store(&self) -> &Store {
        &self.inner.store
    }

    pub fn limits(&self) -> SessionLimits {
        self.inner.limits
    }

    /// Scan time between a worker's checkpoints, seconds.
    pub fn checkpoint_interval_s(&self) -> f64 {
        self.inner.durability.checkpoint_interval_s
    }

    fn room_lock(&self, room_id: &str) -> Arc<tokio::sync::Mutex<()>> {
        let mut locks = self.inner.room_locks.lock().unwrap_or_else(recover);
        locks.entry(room_id.to_string()).or_default().clone()
    }

    /// The handle of a session whose worker runs on this server.
    pub(crate) fn owned_handle(&self, session_id: &str) -> Option<Arc<SessionHandle>> {
        self.inner
            .active
            .lock()
            .unwrap_or_else(recover)
            .get(session_id)
            .cloned()
    }

    /// The handle of an open session, if it is open on this server (owned or followed).
    pub fn handle(&self, session_id: &str) -> Option<Arc<SessionHandle>> {
        self.owned_handle(session_id).or_else(|| {
            self.inner
                .followed
                .lock()
                .unwrap_or_else(recover)
                .get(session_id)
                .cloned()
        })
    }

    /// The handle of an open session from its row: this server's, or on a shared
    /// database a followed one when another server runs its worker.
    pub async fn handle_or_follow(
        &self,
        row: &SessionRow,
    ) -> StoreResult<Option<Arc<SessionHandle>>> {
        if let Some(handle) = self.handle(&row.id) {
            return Ok(Some(handle));
        }
        if !self.inner.store.is_shared() || row.state != SessionState::Open {
            return Ok(None);
        }
        self.follow(row.clone()).await.map(Some)
    }

    /// Every session open on this server.
    pub fn open_handles(&self) -> Vec<Arc<SessionHandle>> {
        let active = self.inner.active.lock().unwrap_or_else(recover);
        active.values().filter(|h| h.is_open()).cloned().collect()
    }

    /// Follows a room's open session (None while the room has none).
    pub fn watch_room(&self, room_id: &str) -> watch::Receiver<Option<Arc<SessionHandle>>> {
        let mut rooms = self.inner.room_sessions.lock().unwrap_or_else(recover);
        rooms
            .entry(room_id.to_string())
            .or_insert_with(|| watch::channel(None).0)
            .subscribe()
    }

    /// Clears the room's published session if it is still this one.
    fn unpublish_room(&self, handle: &Arc<SessionHandle>) {
        let rooms = self.inner.room_sessions.lock().unwrap_or_else(recover);
        if let Some(sender) = rooms.get(&handle.room_id) {
            sender.send_if_modified(|current| {
                let same = current.as_ref().is_some_and(|c| Arc::ptr_eq(c, handle));
                if same {
                    *current = None;
                }
                same
            });
        }
    }

    /// Whether this server runs the session's worker now.
    fn is_active(&self, session_id: &str) -> bool {
        self.inner
            .active
            .lock()
            .unwrap_or_else(recover)
            .contains_key(session_id)
    }

    /// The handles of the sessions whose worker runs here.
    fn owned_handles(&self) -> Vec<Arc<SessionHandle>> {
        let active = self.inner.active.lock().unwrap_or_else(recover);
        active.values().cloned().collect()
    }

    /// Makes every owned worker read the journal (notifications may have been lost).
    fn every_journal_has_more(&self) {
        for handle in self.owned_handles() {
            handle.journal_has_more();
        }
    }

    fn publish_room(&self, room_id: &str, handle: Option<Arc<SessionHandle>>) {
        let mut rooms = self.inner.room_sessions.lock().unwrap_or_else(recover);
        let sender = rooms
            .entry(room_id.to_string())
            .or_insert_with(|| watch::channel(None).0);
        sender.send_replace(handle);
    }

    /// Builds the handle of an open session and starts its worker (under `lease_token`
    /// on a shared database).
    async fn activate(
        &self,
        row: SessionRow,
        lease_token: Option<i64>,
    ) -> StoreResult<Arc<SessionHandle>> {
        let handle = Arc::new(self.build_handle(&row, true, lease_token).await?);
        let followed = self
            .inner
            .followed
            .lock()
            .unwrap_or_else(recover)
            .remove(&row.id);
        self.inner
            .active
            .lock()
            .unwrap_or_else(recover)
            .insert(row.id.clone(), handle.clone());
        let task = tokio::spawn(worker::run(self.clone(), handle.clone(), row));
        {
            let mut workers = self.inner.workers.lock().unwrap_or_else(recover);
            // The workers of closed sessions have finished: keep one handle per open session.
            workers.retain(|worker| !worker.is_finished());
            workers.push(task);
            self.inner
                .metrics
                .session_workers
                .set(i64::try_from(workers.len()).unwrap_or(i64::MAX));
        }
        self.publish_room(&handle.room_id, Some(handle.clone()));
        if let Some(followed) = followed {
            followed.superseded.send_replace(true);
        }
        Ok(handle)
    }

    /// Follows an open session whose worker runs on another server: a handle that
    /// takes scans (journaled here, processed there) and carries the frames that
    /// server relays (see [`cluster`]).
    async fn follow(&self, row: SessionRow) -> StoreResult<Arc<SessionHandle>> {
        let handle = Arc::new(self.build_handle(&row, false, None).await?);
        let handle = {
            let mut followed = self.inner.followed.lock().unwrap_or_else(recover);
            followed.entry(row.id.clone()).or_insert(handle).clone()
        };
        self.publish_room(&handle.room_id, Some(handle.clone()));
        Ok(handle)
    }

    async fn build_handle(
        &self,
        row: &SessionRow,
        owned: bool,
        lease_token: Option<i64>,
    ) -> StoreResult<SessionHandle> {
        let sensor_rows = self.inner.store.list_sensors(&row.room_id).await?;
        let mut sensors = HashMap::new();
        for (index, sensor) in sensor_rows.into_iter().enumerate() {
            let beam_count = sensor.sensor_model().map(|m| m.beam_count).unwrap_or(0);
            sensors.insert(
                sensor.sensor_id.clone(),
                SensorSlot {
                    index,
                    beam_count,
                    sensor,
                },
            );
        }
        let room_extent = self
            .inner
            .store
            .get_room(&row.room_id)
            .await?
            .map(|room| (room.width_m, room.depth_m));
        Ok(SessionHandle {
            id: row.id.clone(),
            room_id: row.room_id.clone(),
            owned,
            lease_token,
            fenced: AtomicBool::new(false),
            inbox_complete: !self.inner.store.is_shared(),
            superseded: watch::channel(false).0,
            room_extent,
            sensors,
            state: AtomicU8::new(OPEN),
            newest_processed: Mutex::new(HashMap::new()),
            inbox: Mutex::new(Inbox {
                rows: Vec::new(),
                incomplete: true,
            }),
            wake: Notify::new(),
            close_committed: std::sync::atomic::AtomicBool::new(false),
            closed: watch::channel(false).0,
            pose_updates: Mutex::new(Vec::new()),
            live: broadcast::channel(64).0,
            points_watchers: std::sync::atomic::AtomicUsize::new(0),
            map: Mutex::new(None),
            newest_frame: Mutex::new(None),
            backlog: std::sync::atomic::AtomicUsize::new(0),
            depth: self.inner.metrics.journal_depth.clone(),
            zones_stale: AtomicBool::new(true),
            newest_counts: Mutex::new(None),
            newest_zones: Mutex::new(None),
        })
    }

    /// Opens a new session in a room with the room's stored settings, closing the room's
    /// open one first; `None` when there is no such room.
    pub async fn open_in_room(&self, room_id: &str) -> StoreResult<Option<SessionRow>> {
        let lock = self.room_lock(room_id);
        let _guard = lock.lock().await;
        let Some(settings) = self.inner.store.room_settings(room_id).await? else {
            return Ok(None);
        };
        if let Some(previous) = self.inner.store.open_session_of(room_id).await? {
            self.close_locked(&previous.id).await?;
        }
        let row = self
            .inner
            .store
            .create_session(&crate::ids::new_session_id(), room_id, &settings)
            .await?;
        let handle = self.start_created(row.clone()).await?;
        let _ = handle.live.send(Arc::new(LiveEvent::Session {
            session_id: row.id.clone(),
            state: SessionState::Open,
        }));
        Ok(Some(row))
    }

    /// Starts the worker of a session this server has just created (taking its lease
    /// on a shared database, where nobody else can hold it yet).
    async fn start_created(&self, row: SessionRow) -> StoreResult<Arc<SessionHandle>> {
        if !self.inner.store.is_shared() {
            return self.activate(row, None).await;
        }
        match self
            .inner
            .store
            .acquire_lease(&row.id, cluster::LEASE_TTL_S)
            .await?
        {
            Some(token) => self.activate(row, Some(token)).await,
            None => self.follow(row).await,
        }
    }

    /// The room's open session, opening one with the room's stored settings when there is
    /// none; `None` when there is no such room.
    pub async fn open_or_create(&self, room_id: &str) -> StoreResult<Option<Arc<SessionHandle>>> {
        if let Some(handle) = self.open_handle_of(room_id) {
            return Ok(Some(handle));
        }
        let lock = self.room_lock(room_id);
        let _guard = lock.lock().await;
        if let Some(handle) = self.open_handle_of(room_id) {
            return Ok(Some(handle));
        }
        let Some(settings) = self.inner.store.room_settings(room_id).await? else {
            return Ok(None);
        };
        if self.inner.store.is_shared()
            && let Some(row) = self.inner.store.open_session_of(room_id).await?
        {
            // Opened by another server: its worker runs there (or is about to be taken over).
            return self.follow(row).await.map(Some);
        }
        let created = self
            .inner
            .store
            .create_session(&crate::ids::new_session_id(), room_id, &settings)
            .await;
        match created {
            Ok(row) => self.start_created(row).await.map(Some),
            // Another server opened the room's session meanwhile (the one-open-session index).
            Err(e) if self.inner.store.is_shared() => {
                match self.inner.store.open_session_of(room_id).await? {
                    Some(row) => self.follow(row).await.map(Some),
                    None => Err(e),
                }
            }
            Err(e) => Err(e),
        }
    }

    /// The room's open session on this server, owned or followed, if any (no database access).
    pub fn open_handle_of(&self, room_id: &str) -> Option<Arc<SessionHandle>> {
        let find = |handles: &HashMap<String, Arc<SessionHandle>>| {
            handles
                .values()
                .find(|h| h.room_id == room_id && h.is_open())
                .cloned()
        };
        let owned = find(&self.inner.active.lock().unwrap_or_else(recover));
        owned.or_else(|| find(&self.inner.followed.lock().unwrap_or_else(recover)))
    }

    /// Closes a session: refuses new scans, waits until every accepted scan is
    /// processed and stored, then marks it closed. Closing a closed session is a no-op.
    pub async fn close(&self, session_id: &str, room_id: &str) -> StoreResult<()> {
        let lock = self.room_lock(room_id);
        let _guard = lock.lock().await;
        self.close_locked(session_id).await
    }

    async fn close_locked(&self, session_id: &str) -> StoreResult<()> {
        if self.inner.store.is_shared() {
            // From this commit on no server journals scans into it.
            self.inner.store.request_close(session_id).await?;
            let owned = self
                .inner
                .active
                .lock()
                .unwrap_or_else(recover)
                .get(session_id)
                .cloned();
            return match owned {
                Some(handle) => {
                    self.close_owned(&handle).await;
                    Ok(())
                }
                // The owner sees the request within a lease renewal and closes it.
                None => self.closed_elsewhere(session_id).await,
            };
        }
        let Some(handle) = self.handle(session_id) else {
            // Not active here: closed already (or open in a database no worker serves).
            if let Some(row) = self.inner.store.get_session(session_id).await?
                && row.state == SessionState::Open
            {
                self.inner.store.mark_session_closed(session_id).await?;
            }
            return Ok(());
        };
        self.close_owned(&handle).await;
        Ok(())
    }

    /// Closes a session whose worker runs here, once nothing more can be journaled into it.
    pub(crate) async fn close_owned(&self, handle: &SessionHandle) {
        handle.set_state(CLOSING);
        // Everything queued before this barrier is committed (and delivered) when it answers.
        self.barrier().await;
        if self.inner.store.is_shared() {
            // Other servers' last rows may not have been announced yet: read the journal.
            handle.journal_has_more();
        }
        handle.close_committed.store(true, Ordering::Release);
        handle.wake.notify_one();
        let mut closed = handle.closed.subscribe();
        while !*closed.borrow_and_update() {
            if closed.changed().await.is_err() {
                break;
            }
        }
    }

    /// Waits until the server running the session's worker has closed it.
    async fn closed_elsewhere(&self, session_id: &str) -> StoreResult<()> {
        loop {
            match self.inner.store.get_session(session_id).await? {
                Some(row) if row.state == SessionState::Open => {}
                _ => return Ok(()),
            }
            // Taken over by this server meanwhile, it is closed by this server's keeper.
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
    }

    /// Called by the worker once it has stored everything of a closing session.
    pub(crate) async fn finished(&self, handle: &Arc<SessionHandle>) -> StoreResult<()> {
        self.inner.store.mark_session_closed(&handle.id).await?;
        if self.inner.store.is_shared() {
            self.inner.store.delete_lease(&handle.id).await?;
        }
        self.closed_here(handle, &self.inner.active);
        Ok(())
    }

    /// The session is closed: `handle` leaves `handles` (owned or followed) and its
    /// room, and its live clients and whoever waits for the close are told.
    pub(crate) fn closed_here(
        &self,
        handle: &Arc<SessionHandle>,
        handles: &Mutex<HashMap<String, Arc<SessionHandle>>>,
    ) {
        handle.set_state(CLOSED);
        handles.lock().unwrap_or_else(recover).remove(&handle.id);
        let _ = handle.live.send(Arc::new(LiveEvent::Session {
            session_id: handle.id.clone(),
            state: SessionState::Closed,
        }));
        self.unpublish_room(handle);
        handle.closed.send_replace(true);
    }

    /// Waits until every write queued before now is committed.
    async fn barrier(&self) {
        let (tx, rx) = oneshot::channel();
        if self
            .inner
            .writer
            .send(writer::WriteJob::Barrier(tx))
            .await
            .is_ok()
        {
            let _ = rx.await;
        }
    }

    /// Journals scans of an open session; answers once they are durable.
    pub async fn ingest(
        &self,
        handle: Arc<SessionHandle>,
        scans: Vec<JournalScan>,
    ) -> Result<IngestCounts, IngestError> {
        if !handle.is_open() {
            return Err(IngestError::Closed);
        }
        // Held until the answer: queued, being committed and waiting for the sync.
        let share = room_counts::share_of(
            self.inner.limits.writer_queue_jobs,
            self.inner.limits.room_writer_share,
        );
        let _hold = match self.inner.writer_holds.try_hold(&handle.room_id, share) {
            Ok(hold) => hold,
            Err(held) => {
                self.inner.metrics.room_share_refused.inc();
                return Err(IngestError::RoomOverloaded {
                    held,
                    share: share.unwrap_or(held),
                });
            }
        };
        let (reply, answer) = oneshot::channel();
        let job = writer::WriteJob::Scans {
            session: handle,
            scans,
            reply,
        };
        match self.inner.writer.try_send(job) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => return Err(IngestError::Overloaded),
            Err(mpsc::error::TrySendError::Closed(_)) => return Err(IngestError::Overloaded),
        }
        match answer.await {
            Ok(result) => result,
            Err(_) => Err(IngestError::Overloaded),
        }
    }

    /// Stores a worker's results through the writer, in its next group commit.
    /// Waits for room in the queue rather than failing: results are never dropped.
    pub(crate) async fn commit_results(
        &self,
        commit: Arc<crate::store::ResultsCommit>,
    ) -> Result<(), IngestError> {
        let (reply, answer) = oneshot::channel();
        self.inner
            .writer
            .send(writer::WriteJob::Results { commit, reply })
            .await
            .map_err(|_| IngestError::Overloaded)?;
        answer.await.unwrap_or(Err(IngestError::Overloaded))
    }

    /// A sensor's pose changed: the room's open session uses it from its next scan.
    pub async fn sensor_pose_changed(&self, room_id: &str, sensor_id: &str, pose: Pose) {
        if let Some(handle) = self.open_handle_of(room_id)
            && let Some(slot) = handle.sensors.get(sensor_id)
        {
            handle
                .pose_updates
                .lock()
                .unwrap_or_else(recover)
                .push((slot.index, pose));
            handle.wake.notify_one();
        }
    }

    /// The room's zones were changed in the store: its open session's worker reads
    /// them again before its next frames, so a change applies from the next frame.
    pub fn zones_changed(&self, room_id: &str) {
        if let Some(handle) = self.open_handle_of(room_id) {
            handle.zones_stale.store(true, Ordering::Release);
            // So the worker reads them now, not with the next scans (live `/zones` at once).
            handle.wake.notify_one();
        }
    }

    /// Calibrated poses were stored for some of the room's sensors: its open session
    /// uses them from its next scans.
    pub async fn apply_calibrated_poses(&self, room_id: &str, poses: &[(String, Pose)]) {
        for (sensor_id, pose) in poses {
            self.sensor_pose_changed(room_id, sensor_id, *pose).await;
        }
    }

    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }

    /// Hands a chunk's frames to the relay for other servers' live clients
    /// (shared database only; dropped and counted when the relay lags).
    pub(crate) fn relay_frames(&self, handle: &SessionHandle, frames: &[Frame]) {
        let Some(relay) = &self.inner.relay else {
            return;
        };
        if frames.is_empty() {
            return;
        }
        let relayed = cluster::Relayed {
            session_id: handle.id.clone(),
            frames: frames.to_vec(),
        };
        if relay.try_send(relayed).is_err() {
            self.inner.metrics.live_relay_dropped.inc();
        }
    }

    /// Number of sessions with a running worker.
    pub fn active_count(&self) -> usize {
        self.inner.active.lock().unwrap_or_else(recover).len()
    }

    /// Stops accepting scans and waits (up to `deadline`) until every worker has drained its journal.
    pub async fn drain(&self, deadline: std::time::Duration) {
        let handles = self.owned_handles();
        let held: Vec<(String, i64)> = handles
            .iter()
            .filter_map(|h| Some((h.id.clone(), h.lease_token?)))
            .collect();
        self.barrier().await;
        let wait = async {
            for handle in handles {
                while let Ok(Some(row)) = self.inner.store.get_session(&handle.id).await {
                    if self.journal_drained(&row).await {
                        break;
                    }
                    handle.wake.notify_one();
                    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                }
            }
        };
        if tokio::time::timeout(deadline, wait).await.is_err() {
            tracing::warn!(
                "shutdown: sessions not drained before the deadline; they resume from the journal at the next start"
            );
        }
        if self.inner.store.is_shared() {
            // Handed over at once rather than after the lease's expiry.
            self.inner.shutting_down.store(true, Ordering::Release);
            for (session_id, token) in held {
                if let Err(e) = self.inner.store.release_lease(&session_id, token).await {
                    tracing::warn!(session = %session_id, error = %e, "releasing a lease failed; it expires by itself");
                }
            }
        }
    }

    async fn journal_drained(&self, row: &SessionRow) -> bool {
        matches!(self.inner.store.journal_after(&row.id, row.processed_seq, 1).await, Ok(rows) if rows.is_empty())
    }
}
