//! One worker per open session: journal → pipeline → store and live stream.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use lidarspace_core::pipeline::{Frame, RoomPipeline, Settings};
use lidarspace_core::sensor::{Scan, Sensor, SensorModel, pose};

use super::{LiveEvent, SessionHandle, Sessions};
use crate::store::{JournalRow, ResultsCommit, SessionRow, Store, decode_f32s};

/// Journal rows read and processed per step.
const CHUNK: i64 = 512;

/// What the pipeline made of one chunk of journal rows.
#[derive(Default)]
struct ChunkOutput {
    frames: Vec<Frame>,
    late_seqs: Vec<i64>,
    processed: i64,
    points: Vec<LiveEvent>,
}

/// The pipeline and what the worker must remember between chunks.
struct Pipeline {
    pipeline: RoomPipeline,
    /// Sensor index by id, for turning journal rows into scans.
    index: HashMap<String, usize>,
    /// Newest processed stamp per sensor index.
    newest: Vec<f64>,
}

impl Pipeline {
    fn new(handle: &SessionHandle, settings: Settings) -> Pipeline {
        let mut slots: Vec<_> = handle.sensors.values().collect();
        slots.sort_by_key(|s| s.index);
        let sensors: Vec<Sensor> = slots
            .iter()
            .map(|s| Sensor {
                id: s.row.sensor_id.clone(),
                model: crate::api::rooms::sensor_model(&s.row).unwrap_or(SensorModel {
                    beam_count: 0,
                    ..SensorModel::utm30lx()
                }),
                room_from_sensor: pose(s.row.pose_x, s.row.pose_y, s.row.pose_theta),
            })
            .collect();
        Pipeline {
            index: slots
                .iter()
                .map(|s| (s.row.sensor_id.clone(), s.index))
                .collect(),
            newest: vec![f64::NEG_INFINITY; sensors.len()],
            pipeline: RoomPipeline::new(sensors, settings),
        }
    }

    /// Feeds rows in stamp order; a row older than its sensor's newest processed scan is late.
    fn process(&mut self, mut rows: Vec<JournalRow>, want_points: bool) -> ChunkOutput {
        rows.sort_by(|a, b| a.stamp.total_cmp(&b.stamp).then(a.seq.cmp(&b.seq)));
        let mut out = ChunkOutput::default();
        for row in rows {
            let (Some(&sensor), Some(ranges)) =
                (self.index.get(&row.sensor_id), decode_f32s(&row.ranges))
            else {
                out.late_seqs.push(row.seq);
                continue;
            };
            if row.stamp <= self.newest[sensor] {
                out.late_seqs.push(row.seq);
                continue;
            }
            self.newest[sensor] = row.stamp;
            let scan = Scan {
                sensor,
                stamp: row.stamp,
                ranges,
                room_from_sensor: row.pose.map(|(x, y, theta)| pose(x, y, theta)),
            };
            let result = self.pipeline.process(&scan);
            out.processed += 1;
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
                });
            }
        }
        out
    }

    fn newest_by_id(&self) -> HashMap<String, f64> {
        self.index
            .iter()
            .filter(|(_, i)| self.newest[**i].is_finite())
            .map(|(id, i)| (id.clone(), self.newest[*i]))
            .collect()
    }
}

pub async fn run(sessions: Sessions, handle: Arc<SessionHandle>, row: SessionRow) {
    let store = sessions.store().clone();
    let settings = serde_json::from_str::<Settings>(&row.settings).unwrap_or_else(|e| {
        tracing::warn!(session = %row.id, error = %e, "stored settings unreadable; using defaults");
        Settings::default()
    });
    let mut pipeline = Box::new(Pipeline::new(&handle, settings));
    let mut cursor = row.processed_seq;
    pipeline = rebuild(&store, &handle, pipeline, cursor).await;
    publish_newest(&handle, &pipeline);

    loop {
        apply_pose_updates(&handle, &mut pipeline);
        let rows = match store.journal_after(&handle.id, cursor, CHUNK).await {
            Ok(rows) => rows,
            Err(e) => {
                tracing::warn!(session = %handle.id, error = %e, "reading the journal failed; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
        };
        if rows.is_empty() {
            if handle.is_closing() {
                break;
            }
            handle.wake.notified().await;
            continue;
        }
        let last_seq = rows.last().map(|r| r.seq).unwrap_or(cursor);
        let want_points = handle.live.receiver_count() > 0;
        let (returned, out) = match tokio::task::spawn_blocking(move || {
            let out = pipeline.process(rows, want_points);
            (pipeline, out)
        })
        .await
        {
            Ok(done) => done,
            Err(e) => {
                tracing::error!(session = %handle.id, error = %e, "the pipeline panicked; the session stops processing");
                return;
            }
        };
        pipeline = returned;
        let commit = ResultsCommit {
            session_id: &handle.id,
            processed_seq: last_seq,
            processed: out.processed,
            late_seqs: &out.late_seqs,
            frames: &out.frames,
        };
        commit_until_stored(&store, &commit).await;
        cursor = last_seq;
        let metrics = sessions.metrics();
        metrics
            .journal_depth
            .dec_by(out.processed + out.late_seqs.len() as i64);
        metrics.scans_processed.inc_by(out.processed as u64);
        publish_newest(&handle, &pipeline);
        for event in out.points {
            let _ = handle.live.send(Arc::new(event));
        }
        for frame in out.frames {
            let _ = handle.live.send(Arc::new(LiveEvent::Frame(frame)));
        }
    }

    // Closing and drained: flush the frames still waiting in fusion.
    let frames = pipeline.pipeline.finish();
    let commit = ResultsCommit {
        session_id: &handle.id,
        processed_seq: cursor,
        processed: 0,
        late_seqs: &[],
        frames: &frames,
    };
    commit_until_stored(&store, &commit).await;
    for frame in frames {
        let _ = handle.live.send(Arc::new(LiveEvent::Frame(frame)));
    }
    loop {
        match sessions.finished(&handle).await {
            Ok(()) => break,
            Err(e) => {
                tracing::warn!(session = %handle.id, error = %e, "marking the session closed failed; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
        }
    }
}

/// Stores results, retrying until it works: the pipeline has already consumed
/// these rows, so they must not be read again.
async fn commit_until_stored(store: &Store, commit: &ResultsCommit<'_>) {
    let mut backoff = Duration::from_millis(50);
    while let Err(e) = store.commit_results(commit).await {
        tracing::warn!(session = %commit.session_id, error = %e, "storing results failed; retrying");
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(5));
    }
}

/// After a restart: feeds every already-processed scan again, in stamp order,
/// so the pipeline is exactly where it was. Its frames are already stored.
async fn rebuild(
    store: &Store,
    handle: &SessionHandle,
    mut pipeline: Box<Pipeline>,
    up_to_seq: i64,
) -> Box<Pipeline> {
    if up_to_seq <= 0 {
        return pipeline;
    }
    let mut after = None;
    let mut replayed = 0usize;
    loop {
        let rows = match store
            .journal_processed_by_stamp(&handle.id, up_to_seq, after, 2048)
            .await
        {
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
    tracing::info!(session = %handle.id, replayed, "pipeline rebuilt from the journal");
    pipeline
}

fn publish_newest(handle: &SessionHandle, pipeline: &Pipeline) {
    if let Ok(mut newest) = handle.newest_processed.lock() {
        *newest = pipeline.newest_by_id();
    }
}

fn apply_pose_updates(handle: &SessionHandle, pipeline: &mut Pipeline) {
    let updates: Vec<_> = match handle.pose_updates.lock() {
        Ok(mut updates) => updates.drain(..).collect(),
        Err(_) => return,
    };
    for (index, (x, y, theta)) in updates {
        pipeline
            .pipeline
            .set_room_from_sensor(index, pose(x, y, theta));
    }
}
