//! One worker per open session: its scans (from the inbox, or the journal after a
//! restart or lag) → the pipeline → results to the writer and frames to live clients.
//! The whole data flow: the README's Architecture section.
//!
//! Checkpoints: at least every checkpoint interval of scan time the worker hands
//! the writer its whole state (pipeline, map builder, its own bookkeeping) with
//! the results of the rows it covers, in the same transaction. A restart restores
//! the newest checkpoint it can read and replays only the journal after it; one it
//! cannot read (another format version, corrupt) is logged and counted, and the
//! journal is replayed from the start instead.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use lidarspace_core::mapping::{MapBuilder, MapSettings};
use lidarspace_core::pipeline::{Frame, RoomPipeline, Settings, bump};
use lidarspace_core::sensor::{Scan, Sensor, SensorModel};
use lidarspace_core::snapshot::{self, Kind, SnapshotError};
use lidarspace_core::zones::{ZoneDefinition, ZoneEvaluator, ZoneEvent, ZoneKind, ZoneSettings};
use serde::{Deserialize, Serialize};

use lidarspace_model::MapSnapshot;

use super::{IngestError, LiveEvent, NextRows, SessionHandle, Sessions, ZoneCounts, recover};
use crate::metrics::SessionLabels;
use crate::store::events::{add_occupancy, merge_occupancy};
use crate::store::{Checkpoint, JournalRow, Occupancy, ResultsCommit, SessionRow, Store};

/// Journal rows read and processed per step.
const CHUNK: i64 = 512;
/// Chunks up to this many rows are processed on the worker's own task (about 15 µs a scan).
const INLINE_ROWS: usize = 8;
/// On a shared database, how long an idle worker waits before it looks at the journal
/// anyway (other servers' appends are announced; this covers a lost announcement).
const JOURNAL_POLL: Duration = Duration::from_secs(1);

/// What the pipeline made of one chunk of journal rows.
#[derive(Default)]
struct ChunkOutput {
    frames: Vec<Frame>,
    late_seqs: Vec<i64>,
    processed: i64,
    points: Vec<LiveEvent>,
    /// Sensors declared down or back up ([`LiveEvent::Sensor`]), bump warnings
    /// raised or cleared ([`LiveEvent::SensorBump`]).
    sensor_changes: Vec<LiveEvent>,
    /// The map, when it changed and is due to be published.
    map: Option<MapSnapshot>,
    /// The state after this chunk, when a checkpoint was due.
    checkpoint: Option<StateBytes>,
    zones: ZoneOutput,
}

/// A worker's whole state as snapshot bytes (a [`Checkpoint`] without its place).
struct StateBytes {
    /// Scan time of the newest scan in the state.
    stamp: f64,
    pipeline: Vec<u8>,
    map: Vec<u8>,
    worker: Vec<u8>,
}

/// The worker's own bookkeeping in a checkpoint, beside the pipeline's and the map's.
const WORKER_KIND: Kind = Kind {
    name: "worker",
    magic: *b"LSWK",
    // Bump when the fields of WorkerState (the zone evaluator's included) change;
    // 3: counting lines remember unseen tracks; 4: they confirm crossings.
    version: 4,
};

/// What [`Pipeline`] holds besides the pipeline and the map builder.
#[derive(Serialize, Deserialize)]
struct WorkerState {
    newest: Vec<f64>,
    background_sent: Vec<f64>,
    map_published: (u64, f64),
    /// The zone evaluator's state (its definitions are re-read at restore).
    zones: ZoneEvaluator,
}

/// What the zones made of some frames.
#[derive(Default)]
struct ZoneOutput {
    events: Vec<ZoneEvent>,
    /// Every zone's counts after each frame at which they changed.
    counts: Vec<ZoneCounts>,
    occupancy: Occupancy,
}

/// Scan time between a fixed sensor's background updates of the map, seconds.
const BACKGROUND_TO_MAP_S: f64 = 1.0;
/// Scan time between published map versions, seconds.
const MAP_PUBLISH_S: f64 = 2.0;

/// The pipeline and what the worker must remember between chunks.
struct Pipeline {
    pipeline: RoomPipeline,
    /// Sensor index by id, for turning journal rows into scans.
    index: HashMap<String, usize>,
    /// Newest processed stamp per sensor index.
    newest: Vec<f64>,
    /// The line map of the static surroundings.
    map: MapBuilder,
    /// When each fixed sensor's background last went into the map (scan time).
    background_sent: Vec<f64>,
    /// Map version and scan time of the last published map.
    map_published: (u64, f64),
    /// Scan time of the last checkpoint (of the first scan before there is one).
    checkpointed_at: f64,
    /// Scan time between checkpoints, seconds.
    checkpoint_every_s: f64,
    /// The room's zones evaluated on the frames (its state belongs with the pipeline's).
    zones: ZoneEvaluator,
    /// Ids of the polygons among them, ascending (lines have no occupancy).
    polygons: Vec<u64>,
    /// The counts last reported, to report only changes.
    counts_reported: Option<ZoneCounts>,
}

/// The session's sensors in pipeline order.
fn session_sensors(handle: &SessionHandle) -> Vec<Sensor> {
    let mut slots: Vec<_> = handle.sensors.values().collect();
    slots.sort_by_key(|s| s.index);
    slots
        .iter()
        .map(|s| Sensor {
            id: s.sensor.sensor_id.clone(),
            model: s.sensor.sensor_model().unwrap_or(SensorModel {
                beam_count: 0,
                ..SensorModel::utm30lx()
            }),
            room_from_sensor: s.sensor.pose.room_from_sensor(),
        })
        .collect()
}

/// The session's pipeline with its room's configuration: bump checks shifted by
/// a phase of the room's id, the same on every server and restart, so that the
/// rooms of a server spread their checks over the window.
fn room_pipeline(handle: &SessionHandle, mut pipeline: RoomPipeline) -> RoomPipeline {
    pipeline.set_bump_phase(bump::phase_of(&handle.room_id));
    pipeline
}

impl Pipeline {
    fn new(handle: &SessionHandle, settings: Settings) -> Pipeline {
        let sensors = session_sensors(handle);
        Pipeline {
            index: handle
                .sensors
                .values()
                .map(|s| (s.sensor.sensor_id.clone(), s.index))
                .collect(),
            newest: vec![f64::NEG_INFINITY; sensors.len()],
            background_sent: vec![f64::NEG_INFINITY; sensors.len()],
            map: MapBuilder::new(MapSettings::default()),
            map_published: (0, f64::NEG_INFINITY),
            checkpointed_at: f64::NEG_INFINITY,
            checkpoint_every_s: f64::INFINITY,
            pipeline: room_pipeline(handle, RoomPipeline::new(sensors, settings)),
            zones: ZoneEvaluator::new(ZoneSettings::default(), Vec::new()),
            polygons: Vec::new(),
            counts_reported: None,
        }
    }

    /// The room's zones from the next frame on.
    fn set_zones(&mut self, definitions: Vec<ZoneDefinition>) {
        let mut polygons: Vec<u64> = definitions
            .iter()
            .filter(|d| d.kind == ZoneKind::Polygon)
            .map(|d| d.id)
            .collect();
        polygons.sort_unstable();
        self.polygons = polygons;
        self.zones.set_definitions(definitions);
    }

    /// Evaluates frames against the zones, in order.
    fn evaluate_zones(&mut self, frames: &[Frame], out: &mut ZoneOutput) {
        for frame in frames {
            let zone_frame = self.zones.evaluate(frame);
            add_occupancy(&mut out.occupancy, &zone_frame, &self.polygons);
            out.events.extend(zone_frame.events);
            let counts = ZoneCounts {
                stamp: zone_frame.stamp,
                zones: zone_frame.counts,
            };
            let changed = self
                .counts_reported
                .as_ref()
                .is_none_or(|last| last.zones != counts.zones);
            if changed {
                self.counts_reported = Some(counts.clone());
                out.counts.push(counts);
            }
        }
    }

    /// The worker as it was when `checkpoint` was taken, for this session's sensors
    /// and settings; refuses snapshots of another format version, other sensors or
    /// settings, and corrupt ones.
    fn restore(
        handle: &SessionHandle,
        settings: Settings,
        checkpoint: &Checkpoint,
    ) -> Result<Pipeline, SnapshotError> {
        let sensors = session_sensors(handle);
        let count = sensors.len();
        let pipeline = RoomPipeline::restore(sensors, settings.clone(), &checkpoint.pipeline)?;
        let map = MapBuilder::restore(MapSettings::default(), &checkpoint.map)?;
        let worker: WorkerState = snapshot::decode(WORKER_KIND, &checkpoint.worker)?;
        if worker.newest.len() != count || worker.background_sent.len() != count {
            return Err(SnapshotError::Mismatch {
                kind: WORKER_KIND.name,
                what: "sensors",
            });
        }
        let mut restored = Pipeline::new(handle, settings);
        restored.pipeline = room_pipeline(handle, pipeline);
        restored.map = map;
        restored.newest = worker.newest;
        restored.background_sent = worker.background_sent;
        restored.map_published = worker.map_published;
        restored.zones = worker.zones;
        restored.checkpointed_at = checkpoint.stamp;
        Ok(restored)
    }

    /// The newest processed stamp of any sensor.
    fn newest_stamp(&self) -> f64 {
        self.newest
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// The whole state, when the checkpoint interval of scan time has passed since the last one.
    fn checkpoint_if_due(&mut self) -> Option<StateBytes> {
        let stamp = self.newest_stamp();
        // NaN (no scan yet) is never due.
        let due = stamp - self.checkpointed_at >= self.checkpoint_every_s;
        if !due {
            return None;
        }
        self.checkpointed_at = stamp;
        let worker = WorkerState {
            newest: self.newest.clone(),
            background_sent: self.background_sent.clone(),
            map_published: self.map_published,
            zones: self.zones.clone(),
        };
        Some(StateBytes {
            stamp,
            pipeline: self.pipeline.snapshot(),
            map: self.map.snapshot(),
            worker: snapshot::encode(WORKER_KIND, &worker),
        })
    }

    /// Feeds rows in stamp order; a row older than its sensor's newest processed scan is late.
    fn process(&mut self, mut rows: Vec<JournalRow>, want_points: bool) -> ChunkOutput {
        rows.sort_by(|a, b| a.stamp.total_cmp(&b.stamp).then(a.seq.cmp(&b.seq)));
        let mut out = ChunkOutput::default();
        for row in rows {
            let Some(&sensor) = self.index.get(&row.sensor_id) else {
                out.late_seqs.push(row.seq);
                continue;
            };
            if row.stamp <= self.newest[sensor] {
                out.late_seqs.push(row.seq);
                continue;
            }
            self.newest[sensor] = row.stamp;
            if self.checkpointed_at == f64::NEG_INFINITY {
                // Checkpoints count from the session's first scan.
                self.checkpointed_at = row.stamp;
            }
            let scan = Scan {
                sensor,
                stamp: row.stamp,
                ranges: row.ranges,
                room_from_sensor: row.pose.map(|p| p.room_from_sensor()),
            };
            let result = self.pipeline.process(&scan);
            for change in &result.sensor_changes {
                if let Some(sensor) = self.pipeline.sensors().get(change.sensor) {
                    out.sensor_changes.push(LiveEvent::Sensor {
                        stamp: change.stamp,
                        sensor_id: sensor.id.clone(),
                        down: !change.up,
                    });
                }
            }
            for bump in &result.sensor_bumps {
                if let Some(sensor) = self.pipeline.sensors().get(bump.sensor) {
                    out.sensor_changes.push(LiveEvent::SensorBump {
                        stamp: bump.stamp,
                        sensor_id: sensor.id.clone(),
                        bumped: bump.bumped,
                        offset: [bump.offset_m[0], bump.offset_m[1], bump.offset_rad],
                    });
                }
            }
            self.feed_map(&scan);
            out.processed += 1;
            self.evaluate_zones(&result.frames, &mut out.zones);
            out.frames.extend(result.frames);
            if want_points {
                let flat = |points: &[nalgebra::Point2<f64>]| {
                    points
                        .iter()
                        .flat_map(|p| [p.x as f32, p.y as f32])
                        .collect()
                };
                out.points.push(LiveEvent::Points {
                    stamp: row.stamp,
                    sensor_id: row.sensor_id,
                    foreground: flat(&result.foreground),
                    all: flat(&self.pipeline.points_in_room(&scan)),
                    ranges: scan.ranges.clone(),
                    pose: row.pose,
                });
            }
        }
        out.map = self.map_if_due(false);
        out
    }

    /// Moving sensors map every scan at its own pose; fixed ones contribute their learned background.
    fn feed_map(&mut self, scan: &Scan) {
        let Some(sensor) = self.pipeline.sensors().get(scan.sensor) else {
            return;
        };
        match &scan.room_from_sensor {
            Some(pose) => self
                .map
                .add_scan(&sensor.model, pose, scan.stamp, &scan.ranges),
            None if scan.stamp - self.background_sent[scan.sensor] >= BACKGROUND_TO_MAP_S => {
                if let Some(background) = self.pipeline.background(scan.sensor) {
                    let (model, pose) = (sensor.model.clone(), sensor.room_from_sensor);
                    self.map
                        .set_background(scan.sensor, &model, &pose, &background);
                    self.background_sent[scan.sensor] = scan.stamp;
                }
            }
            None => {}
        }
    }

    /// The map when it changed and (unless `force`) enough scan time has passed since the last one.
    fn map_if_due(&mut self, force: bool) -> Option<MapSnapshot> {
        let stamp = self.newest_stamp();
        let (version, at) = self.map_published;
        if self.map.version() == version || !(force || stamp - at >= MAP_PUBLISH_S) {
            return None;
        }
        self.map_published = (self.map.version(), stamp);
        Some(MapSnapshot {
            stamp,
            segments: self.map.segments(),
            static_points: self.map.static_points(),
        })
    }

    fn newest_by_id(&self) -> HashMap<String, f64> {
        self.index
            .iter()
            .filter(|(_, i)| self.newest[**i].is_finite())
            .map(|(id, i)| (id.clone(), self.newest[*i]))
            .collect()
    }
}

/// However the worker ends, what waited for it no longer counts on this server.
struct BacklogGuard(Arc<SessionHandle>);

impl Drop for BacklogGuard {
    fn drop(&mut self) {
        self.0.clear_backlog();
    }
}

/// Adds to `counter` what a running total gained since it was `counted`.
fn count_since(
    counter: &prometheus_client::metrics::counter::Counter,
    total: u64,
    counted: &mut u64,
) {
    if total > *counted {
        counter.inc_by(total - *counted);
        *counted = total;
    }
}

pub async fn run(sessions: Sessions, handle: Arc<SessionHandle>, row: SessionRow) {
    let store = sessions.store().clone();
    let metrics = sessions.metrics().clone();
    let labels = SessionLabels {
        session_id: handle.id.clone(),
    };
    let max_map_bytes = sessions.limits().max_map_bytes;
    let max_map_lines = sessions.limits().max_map_lines;
    let mut cursor = row.processed_seq;
    // What the last run (here or on another server) left unprocessed waits for this worker.
    let left = row.scans_accepted - row.scans_processed - row.scans_late;
    handle.add_backlog(usize::try_from(left).unwrap_or(0));
    let _backlog = BacklogGuard(handle.clone());
    // Wall-clock time, for the metric only: processing never looks at it.
    let restore_started = std::time::Instant::now();
    let (mut pipeline, checkpoint_seq) = restore_newest(&sessions, &handle, &row).await;
    pipeline.map.set_max_grid_bytes(max_map_bytes);
    pipeline.map.set_max_lines(max_map_lines);
    pipeline.checkpoint_every_s = sessions.checkpoint_interval_s();
    // Zones before the rebuild: it evaluates them too, so their state is where it was.
    refresh_zones(&store, &handle, &mut pipeline).await;
    pipeline = rebuild(&store, &handle, pipeline, checkpoint_seq, cursor).await;
    pipeline.map.set_max_grid_bytes(max_map_bytes);
    pipeline.map.set_max_lines(max_map_lines);
    metrics
        .restore_seconds
        .get_or_create(&labels)
        .set(restore_started.elapsed().as_secs_f64());
    let (mut map_chunks_dropped, mut map_lines_dropped) = (0, 0);
    publish_newest(&handle, &pipeline);

    // Other servers may append to the journal (a shared database).
    let shared = store.is_shared();
    // Rows come from the inbox once the journal has been read up to its end.
    let mut reading_journal = true;
    // A restart's restore, rebuild and catch-up are over once that first happens.
    let mut restarted = row.processed_seq > 0;
    let mut unstored = Unstored::default();
    loop {
        if handle.is_fenced() {
            // Another server runs the session now; what was not stored is made there.
            tracing::info!(session = %handle.id, "the worker stops: its lease is held elsewhere");
            unstored.stored().await;
            return;
        }
        apply_pose_updates(&handle, &mut pipeline);
        refresh_zones(&store, &handle, &mut pipeline).await;
        let rows = match next_rows(&store, &handle, cursor, &mut reading_journal).await {
            Ok(rows) => rows,
            Err(e) => {
                tracing::warn!(session = %handle.id, error = %e, "reading the journal failed; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
        };
        if restarted && !reading_journal {
            // The restore's peak (tens of MB) need not wait for the next periodic trim.
            restarted = false;
            crate::memory::release_freed_heap();
        }
        if rows.is_empty() {
            handle.caught_up();
            // Not merely closing: a group commit of this session's scans may still
            // be under way then, and its rows would arrive after the worker left.
            if handle.close_committed() {
                break;
            }
            match unstored.due_at() {
                Some(due) => {
                    let woken = tokio::time::timeout_at(due, handle.wake.notified()).await;
                    if woken.is_err() {
                        unstored.store(&sessions).await;
                    }
                }
                None if shared => {
                    // Other servers' appends are announced; this catches one whose
                    // notification was lost, a second late at worst.
                    if tokio::time::timeout(JOURNAL_POLL, handle.wake.notified())
                        .await
                        .is_err()
                    {
                        handle.journal_has_more();
                    }
                }
                None => handle.wake.notified().await,
            }
            continue;
        }
        let last_seq = rows.last().map(|r| r.seq).unwrap_or(cursor);
        let want_points = handle
            .points_watchers
            .load(std::sync::atomic::Ordering::Relaxed)
            > 0;
        let inline = rows.len() <= INLINE_ROWS;
        let work = move || {
            let mut out = pipeline.process(rows, want_points);
            out.checkpoint = pipeline.checkpoint_if_due();
            (pipeline, out)
        };
        let processed = if inline {
            // A few scans take tens of microseconds: cheaper here than a hop to
            // the blocking pool and back, which would add to the POST → frame latency.
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(work))
                .map_err(|_| "panic".to_string())
        } else {
            tokio::task::spawn_blocking(work)
                .await
                .map_err(|e| e.to_string())
        };
        let (returned, out) = match processed {
            Ok(done) => done,
            Err(e) => {
                tracing::error!(session = %handle.id, error = %e, "the pipeline panicked; the session stops processing");
                return;
            }
        };
        pipeline = returned;
        count_since(
            &metrics.map_chunks_dropped,
            pipeline.map.dropped_grid_chunks(),
            &mut map_chunks_dropped,
        );
        count_since(
            &metrics.map_lines_dropped,
            pipeline.map.dropped_lines(),
            &mut map_lines_dropped,
        );
        handle.processed(usize::try_from(out.processed).unwrap_or(0) + out.late_seqs.len());
        let map = out.map.map(Arc::new);
        let commit = ResultsCommit {
            session_id: handle.id.clone(),
            processed_seq: last_seq,
            processed: out.processed,
            late_seqs: out.late_seqs,
            frames: out.frames,
            map: map.clone(),
            checkpoint: out.checkpoint.map(|state| Checkpoint {
                session_id: handle.id.clone(),
                seq: last_seq,
                stamp: state.stamp,
                pipeline: state.pipeline,
                map: state.map,
                worker: state.worker,
            }),
            zone_events: out.zones.events,
            occupancy: out.zones.occupancy,
            lease_token: handle.lease_token(),
        };
        let age = pipeline.newest_stamp() - pipeline.checkpointed_at;
        if age.is_finite() {
            metrics
                .checkpoint_age_seconds
                .get_or_create(&labels)
                .set(age);
        }
        // Live clients get frames before they are stored: one fsync less between a POST
        // and its frame. Safe because processing is deterministic: after a crash the
        // rebuilt pipeline makes and stores exactly these frames again.
        for event in out.points {
            let _ = handle.live.send(Arc::new(event));
        }
        for event in out.sensor_changes {
            if let LiveEvent::SensorBump {
                stamp,
                sensor_id,
                bumped,
                offset,
            } = &event
            {
                // Stored with the session; rare (one per sensor per two check windows at most).
                let entry = crate::store::sensor_bumps::SensorBump {
                    stamp: *stamp,
                    sensor_id: sensor_id.clone(),
                    bumped: *bumped,
                    offset_x_m: offset[0],
                    offset_y_m: offset[1],
                    offset_theta_rad: offset[2],
                };
                match sessions
                    .store()
                    .insert_sensor_bump(&handle.id, &entry)
                    .await
                {
                    Ok(true) => {}
                    Ok(false) => {
                        tracing::debug!(session = %handle.id, "bump entry already stored or the session's cap reached")
                    }
                    Err(e) => {
                        tracing::warn!(session = %handle.id, error = %e, "storing a bump entry failed")
                    }
                }
            }
            let _ = handle.live.send(Arc::new(event));
        }
        metrics
            .sensors_down
            .get_or_create(&labels)
            .set(i64::try_from(pipeline.pipeline.sensors_down()).unwrap_or(i64::MAX));
        metrics
            .sensors_bumped
            .get_or_create(&labels)
            .set(i64::try_from(pipeline.pipeline.sensors_bumped()).unwrap_or(i64::MAX));
        publish_frames(&handle, &commit.frames);
        sessions.relay_frames(&handle, &commit.frames);
        publish_zones(&sessions, &handle, &commit.zone_events, out.zones.counts);
        unstored.add(commit);
        if unstored.is_due() {
            unstored.store(&sessions).await;
        }
        cursor = last_seq;
        publish_newest(&handle, &pipeline);
        if let Some(map) = map {
            publish_map(&handle, map);
        }
    }
    unstored.store(&sessions).await;
    unstored.stored().await;

    // Closing and drained: flush the frames still waiting in fusion, store the final map.
    let frames = pipeline.pipeline.finish();
    let mut zones = ZoneOutput::default();
    pipeline.evaluate_zones(&frames, &mut zones);
    let map = pipeline.map_if_due(true).map(Arc::new);
    let commit = ResultsCommit {
        session_id: handle.id.clone(),
        processed_seq: cursor,
        processed: 0,
        late_seqs: Vec::new(),
        frames,
        map: map.clone(),
        checkpoint: None,
        zone_events: zones.events,
        occupancy: zones.occupancy,
        lease_token: handle.lease_token(),
    };
    let Some(commit) = commit_until_stored(&sessions, commit).await else {
        tracing::warn!(session = %handle.id, "the lease went to another server before the close was stored; it closes there");
        return;
    };
    sessions.relay_frames(&handle, &commit.frames);
    if let Some(map) = map {
        publish_map(&handle, map);
    }
    publish_frames(&handle, &commit.frames);
    // A closed session is never rebuilt: its checkpoints go (before it is marked
    // closed, so a client that saw it closed sees them gone; a crash in between
    // leaves an open session without checkpoints, which the journal rebuilds).
    if let Err(e) = store.delete_checkpoints(&handle.id).await {
        tracing::warn!(session = %handle.id, error = %e, "deleting the closing session's checkpoints failed");
    }
    publish_zones(&sessions, &handle, &commit.zone_events, zones.counts);
    loop {
        match sessions.finished(&handle).await {
            Ok(()) => break,
            Err(e) => {
                tracing::warn!(session = %handle.id, error = %e, "marking the session closed failed; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
        }
    }
    metrics.checkpoint_age_seconds.remove(&labels);
    metrics.restore_seconds.remove(&labels);
    metrics.sensors_down.remove(&labels);
    metrics.sensors_bumped.remove(&labels);
}

pub(super) fn publish_frames(handle: &SessionHandle, frames: &[Frame]) {
    for frame in frames {
        let _ = handle.live.send(Arc::new(LiveEvent::Frame(frame.clone())));
    }
    if let Some(newest) = frames.last() {
        *handle.newest_frame.lock().unwrap_or_else(recover) = Some(newest.clone());
    }
}

/// Zone events and changed counts to live clients (events of a frame before its counts).
fn publish_zones(
    sessions: &Sessions,
    handle: &SessionHandle,
    events: &[ZoneEvent],
    counts: Vec<ZoneCounts>,
) {
    sessions.metrics().zone_events.inc_by(events.len() as u64);
    for event in events {
        let _ = handle.live.send(Arc::new(LiveEvent::Zone(event.clone())));
    }
    let mut newest = None;
    for counts in counts {
        let counts = Arc::new(counts);
        let _ = handle
            .live
            .send(Arc::new(LiveEvent::Counts(counts.clone())));
        newest = Some(counts);
    }
    if let Some(newest) = newest {
        *handle.newest_counts.lock().unwrap_or_else(recover) = Some(newest);
    }
}

/// Reads the room's zones again when they changed; they apply from the next frame.
async fn refresh_zones(store: &Store, handle: &SessionHandle, pipeline: &mut Pipeline) {
    if !handle
        .zones_stale
        .swap(false, std::sync::atomic::Ordering::AcqRel)
    {
        return;
    }
    match store.zones(&handle.room_id, None).await {
        Ok(zones) => {
            pipeline.set_zones(zones.iter().map(|z| z.definition.clone()).collect());
            let zones = Arc::new(zones);
            *handle.newest_zones.lock().unwrap_or_else(recover) = Some(zones.clone());
            let _ = handle.live.send(Arc::new(LiveEvent::Zones(zones)));
        }
        Err(e) => {
            // Kept stale, so the next chunk tries again.
            tracing::warn!(session = %handle.id, error = %e, "reading the zones failed; retrying");
            handle
                .zones_stale
                .store(true, std::sync::atomic::Ordering::Release);
        }
    }
}

/// The rows after `cursor`: everything the inbox holds, or the next chunk of the
/// journal while `reading_journal`, which ends with the first short read (the
/// inbox was emptied just before it, so it holds whatever came after).
async fn next_rows(
    store: &Store,
    handle: &SessionHandle,
    cursor: i64,
    reading_journal: &mut bool,
) -> crate::store::StoreResult<Vec<JournalRow>> {
    let taken = handle.take_rows();
    if !*reading_journal {
        match taken {
            NextRows::Inbox(rows) => {
                return Ok(rows.into_iter().filter(|r| r.seq > cursor).collect());
            }
            NextRows::Journal => *reading_journal = true,
        }
    }
    let rows = store.journal_after(&handle.id, cursor, CHUNK).await?;
    if (rows.len() as i64) < CHUNK {
        *reading_journal = false;
    }
    Ok(rows)
}

/// Most wall-clock time results wait before they go to the writer. Storing
/// every chunk of a live room (a scan or two) would cost a commit each; frames
/// reach live clients before they are stored anyway, so only the stored copy
/// (history, `GET .../people` from another server, the journal position) waits.
/// Processing never depends on this timing.
const STORE_EVERY: Duration = Duration::from_millis(100);
/// Results of this many processed rows are stored without waiting.
const STORE_ROWS: i64 = CHUNK;

/// Results made and not yet stored, and the store in flight (at most one, so
/// they reach the writer in order while the next chunks are processed).
#[derive(Default)]
struct Unstored {
    /// The merged results, and when the oldest of them was made.
    commit: Option<(ResultsCommit, tokio::time::Instant)>,
    in_flight: Option<tokio::task::JoinHandle<()>>,
}

impl Unstored {
    fn add(&mut self, next: ResultsCommit) {
        match &mut self.commit {
            None => self.commit = Some((next, tokio::time::Instant::now())),
            Some((commit, _)) => {
                commit.processed_seq = next.processed_seq;
                commit.processed += next.processed;
                commit.late_seqs.extend(next.late_seqs);
                commit.frames.extend(next.frames);
                if next.map.is_some() {
                    commit.map = next.map;
                }
                if next.checkpoint.is_some() {
                    commit.checkpoint = next.checkpoint;
                }
                commit.zone_events.extend(next.zone_events);
                merge_occupancy(&mut commit.occupancy, next.occupancy);
            }
        }
    }

    fn due_at(&self) -> Option<tokio::time::Instant> {
        self.commit.as_ref().map(|(_, since)| *since + STORE_EVERY)
    }

    fn is_due(&self) -> bool {
        let rows = self
            .commit
            .as_ref()
            .map_or(0, |(c, _)| c.processed + c.late_seqs.len() as i64);
        rows >= STORE_ROWS
            || self
                .due_at()
                .is_some_and(|due| tokio::time::Instant::now() >= due)
    }

    /// Hands what is unstored to the writer, after the previous store has finished.
    async fn store(&mut self, sessions: &Sessions) {
        let Some((commit, _)) = self.commit.take() else {
            return;
        };
        self.stored().await;
        self.in_flight = Some(tokio::spawn(store_results(sessions.clone(), commit)));
    }

    /// Waits until the store in flight has finished.
    async fn stored(&mut self) {
        if let Some(previous) = self.in_flight.take() {
            let _ = previous.await;
        }
    }
}

/// Stores one chunk's results and then counts its scans as processed.
async fn store_results(sessions: Sessions, commit: ResultsCommit) {
    let processed = commit.processed;
    let checkpointed = commit.checkpoint.is_some();
    if commit_until_stored(&sessions, commit).await.is_none() {
        return;
    }
    let metrics = sessions.metrics();
    if checkpointed {
        metrics.checkpoints_written.inc();
    }
    metrics.scans_processed.inc_by(processed as u64);
}

/// Stores results through the writer, retrying the very same commit until it works:
/// the pipeline has already consumed these rows, so they must not be read again.
/// None when the session's lease went to another server (which makes them again).
async fn commit_until_stored(
    sessions: &Sessions,
    commit: ResultsCommit,
) -> Option<Arc<ResultsCommit>> {
    let commit = Arc::new(commit);
    let mut backoff = Duration::from_millis(50);
    loop {
        match sessions.commit_results(commit.clone()).await {
            Ok(()) => return Some(commit),
            Err(IngestError::Fenced) => return None,
            Err(e) => {
                tracing::warn!(session = %commit.session_id, error = %e, "storing results failed; retrying");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        }
    }
}

/// At the start: the worker restored from the session's newest checkpoint it can
/// read (with the checkpoint's journal position), or a fresh one at position 0.
async fn restore_newest(
    sessions: &Sessions,
    handle: &Arc<SessionHandle>,
    row: &SessionRow,
) -> (Box<Pipeline>, i64) {
    let fresh = || Box::new(Pipeline::new(handle, row.settings.clone()));
    if row.processed_seq <= 0 {
        return (fresh(), 0);
    }
    let checkpoints = loop {
        match sessions
            .store()
            .checkpoints(&handle.id, row.processed_seq)
            .await
        {
            Ok(checkpoints) => break checkpoints,
            Err(e) => {
                tracing::warn!(session = %handle.id, error = %e, "reading the checkpoints failed; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
        }
    };
    let metrics = sessions.metrics();
    for checkpoint in checkpoints {
        let (settings, seq, stamp) = (row.settings.clone(), checkpoint.seq, checkpoint.stamp);
        let owner = handle.clone();
        let restored = tokio::task::spawn_blocking(move || {
            Pipeline::restore(&owner, settings, &checkpoint).map(Box::new)
        })
        .await;
        match restored {
            Ok(Ok(pipeline)) => {
                metrics.checkpoint_restores.inc();
                tracing::info!(session = %handle.id, seq, stamp, "pipeline restored from a checkpoint");
                return (pipeline, seq);
            }
            Ok(Err(e)) => {
                metrics.checkpoint_restore_failures.inc();
                tracing::warn!(session = %handle.id, seq, error = %e,
                    "a checkpoint this build cannot restore; falling back to an older one or the whole journal");
            }
            Err(e) => {
                metrics.checkpoint_restore_failures.inc();
                tracing::error!(session = %handle.id, seq, error = %e, "restoring a checkpoint panicked");
            }
        }
    }
    (fresh(), 0)
}

/// After a restart: feeds every already-processed scan after `after_seq` (the
/// restored checkpoint's position, 0 for none) again, in stamp order, so the
/// pipeline is exactly where it was. Its frames are already stored.
async fn rebuild(
    store: &Store,
    handle: &SessionHandle,
    mut pipeline: Box<Pipeline>,
    after_seq: i64,
    up_to_seq: i64,
) -> Box<Pipeline> {
    if up_to_seq <= after_seq {
        return pipeline;
    }
    let mut after = None;
    let mut replayed = 0usize;
    loop {
        let read = if after_seq <= 0 {
            store
                .journal_processed_by_stamp(&handle.id, up_to_seq, after, 2048)
                .await
        } else {
            store
                .journal_after_checkpoint(&handle.id, after_seq, up_to_seq, after, 2048)
                .await
        };
        let rows = match read {
            Ok(rows) => rows,
            Err(e) => {
                tracing::warn!(session = %handle.id, error = %e, "reading the journal for rebuild failed; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
        };
        let Some(last) = rows.last() else { break };
        after = Some((last.stamp, last.seq));
        replayed += rows.len();
        pipeline = match tokio::task::spawn_blocking(move || {
            pipeline.process(rows, false);
            pipeline
        })
        .await
        {
            Ok(p) => p,
            Err(e) => {
                tracing::error!(session = %handle.id, error = %e, "the pipeline panicked during rebuild");
                return Box::new(Pipeline::new(handle, Settings::default()));
            }
        };
    }
    tracing::info!(session = %handle.id, after_seq, replayed, "pipeline rebuilt from the journal");
    pipeline
}

/// After the map is stored: keeps it for readers of the open session and tells live clients.
fn publish_map(handle: &SessionHandle, map: Arc<MapSnapshot>) {
    *handle.map.lock().unwrap_or_else(recover) = Some(map.clone());
    let _ = handle.live.send(Arc::new(LiveEvent::Map(map)));
}

fn publish_newest(handle: &SessionHandle, pipeline: &Pipeline) {
    *handle.newest_processed.lock().unwrap_or_else(recover) = pipeline.newest_by_id();
}

fn apply_pose_updates(handle: &SessionHandle, pipeline: &mut Pipeline) {
    let updates: Vec<_> = handle
        .pose_updates
        .lock()
        .unwrap_or_else(recover)
        .drain(..)
        .collect();
    for (index, pose) in updates {
        pipeline
            .pipeline
            .set_room_from_sensor(index, pose.room_from_sensor());
    }
}
