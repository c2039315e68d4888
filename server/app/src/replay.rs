//! `lidarspace replay FILE`: uploads a recording through the public REST API
//! exactly like a sensor gateway.
//!
//! Each sensor's scans go in their own batches of a few scans, in stamp order,
//! paced by the scans' stamps (`--speed 1` is real time, `N` is N× faster,
//! `max` as fast as the server accepts). A failed request is retried with
//! exponential backoff on connection errors, 5xx and 429 (honouring
//! `Retry-After`); repeating a batch is safe because the server drops repeated
//! `(sensor_id, stamp)` as duplicates. Any other 4xx aborts with the problem's
//! detail.
//!
//! Formats: the project's NDJSON recording (one API scan batch per line, what
//! `GET /api/v1/sessions/{id}/scans` gives) and CARMEN logs (the laser is
//! registered as sensor [`CARMEN_SENSOR_ID`] when the room lacks it).
//!
//! The request body is made by an [`Encoding`], so a second one (a binary scan
//! batch) can be plugged in beside JSON without touching the upload loop.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::io::{BufRead, BufReader, IsTerminal};
use std::path::PathBuf;
use std::str::FromStr;
use std::time::{Duration, Instant};

use anyhow::{Context, bail, ensure};
use indicatif::{ProgressBar, ProgressStyle};
use lidarspace_core::carmen;
use lidarspace_core::sensor::SensorModel;
use lidarspace_model::Pose;
use serde_json::json;

use crate::client::ApiClient;
use crate::wire::{IngestResult, RecordBatch, ScanIn, ScanRecord};

/// The sensor id CARMEN scans are uploaded under (the front laser).
pub const CARMEN_SENSOR_ID: &str = "carmen-front";

/// Scans held back to put a slightly unordered file into stamp order.
const REORDER_WINDOW: usize = 1024;

/// What the file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// By extension (`.ndjson`, `.jsonl` / `.log`, `.clf`), else by the first line.
    Auto,
    /// One API scan batch (`{"scans": [...]}`) per line.
    Ndjson,
    /// A CARMEN log (`FLASER` lines).
    Carmen,
}

/// Playback speed: a factor on the scans' own timing, or as fast as accepted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Speed {
    Factor(f64),
    Max,
}

impl FromStr for Speed {
    type Err = String;
    fn from_str(s: &str) -> Result<Speed, String> {
        if s.eq_ignore_ascii_case("max") {
            return Ok(Speed::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if f.is_finite() && f > 0.0 => Ok(Speed::Factor(f)),
            _ => Err(format!(
                "`{s}` is not a speed: give a positive factor (1 = real time) or `max`"
            )),
        }
    }
}

/// How a batch is put on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoding {
    /// `application/json`, the API's scan batch.
    Json,
    /// The compact binary batch of [`crate::wire::BINARY_CONTENT_TYPE`].
    Binary,
}

impl Encoding {
    pub fn content_type(self) -> &'static str {
        match self {
            Encoding::Json => "application/json",
            Encoding::Binary => crate::wire::BINARY_CONTENT_TYPE,
        }
    }

    pub fn encode(self, batch: &RecordBatch) -> anyhow::Result<Vec<u8>> {
        match self {
            Encoding::Json => Ok(serde_json::to_vec(batch)?),
            Encoding::Binary => {
                let scans: Vec<ScanIn> = batch.scans.iter().map(ScanIn::from).collect();
                Ok(crate::wire::encode_binary(&scans)?)
            }
        }
    }
}

/// Where the scans go.
#[derive(Clone, Debug)]
pub enum Target {
    /// `POST /api/v1/rooms/{id}/scans`: the room's open session (opened if none).
    Room(String),
    /// `POST /api/v1/sessions/{id}/scans`.
    Session(String),
}

pub struct ReplayOptions {
    pub file: PathBuf,
    /// Base URL of the server.
    pub server: String,
    pub token: String,
    pub target: Target,
    pub speed: Speed,
    pub format: Format,
    /// Scans per request (each request holds one sensor's scans).
    pub batch: usize,
    pub encoding: Encoding,
    /// Retries of one request before giving up.
    pub max_retries: u32,
    /// Hide the progress bar (it is hidden anyway when stderr is not a terminal).
    pub quiet: bool,
}

/// What a replay did.
#[derive(Clone, Debug, Default)]
pub struct ReplaySummary {
    /// Scans read from the file.
    pub scans: u64,
    /// Requests that got a 202.
    pub requests: u64,
    /// Requests sent again after a failure.
    pub retries: u64,
    pub accepted: u64,
    pub duplicates: u64,
    pub late: u64,
    /// The session the scans went into (the last one, should the room's session change).
    pub session_id: Option<String>,
    pub elapsed: Duration,
}

/// A CARMEN log with at least one scan.
pub fn read_carmen(file: &std::path::Path) -> anyhow::Result<carmen::CarmenLog> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let log = carmen::parse_str(&text).map_err(|e| anyhow::anyhow!("{e}"))?;
    ensure!(
        !log.scans.is_empty(),
        "{} has no FLASER scans",
        file.display()
    );
    Ok(log)
}

/// Uploads the file; returns the counts.
pub async fn run(options: ReplayOptions) -> anyhow::Result<ReplaySummary> {
    let format = match options.format {
        Format::Auto => detect_format(&options.file)?,
        f => f,
    };
    match format {
        Format::Carmen => {
            let log = read_carmen(&options.file)?;
            if let Target::Room(room_id) = &options.target {
                let api = ApiClient::new(&options.server, &options.token)?;
                ensure_carmen_sensor(&api, room_id, &log.model).await?;
            }
            let total = log.scans.len() as u64;
            let scans = log.scans.into_iter().map(|s| Ok(carmen_record(&s)));
            upload_scans(&options, Some(total), scans).await
        }
        Format::Ndjson | Format::Auto => {
            let file = std::fs::File::open(&options.file)
                .with_context(|| format!("opening {}", options.file.display()))?;
            upload_scans(&options, None, ndjson_scans(BufReader::new(file))).await
        }
    }
}

/// Uploads scans from any source to the options' target, in stamp order within a window,
/// batched per sensor, paced by `speed`, with retries; `total` sizes the progress bar.
pub async fn upload_scans(
    options: &ReplayOptions,
    total: Option<u64>,
    scans: impl Iterator<Item = anyhow::Result<ScanRecord>>,
) -> anyhow::Result<ReplaySummary> {
    ensure!(options.batch >= 1, "--batch must be at least 1");
    let api = ApiClient::new(&options.server, &options.token)?;
    let bar = progress_bar(options.quiet);
    if let Some(total) = total {
        bar.set_length(total);
    }
    let mut uploader = Uploader {
        api: &api,
        url: match &options.target {
            Target::Room(id) => format!("/api/v1/rooms/{id}/scans"),
            Target::Session(id) => format!("/api/v1/sessions/{id}/scans"),
        },
        options,
        bar: bar.clone(),
        started: Instant::now(),
        first_stamp: None,
        pending: HashMap::new(),
        order: Vec::new(),
        summary: ReplaySummary::default(),
    };
    uploader.upload(scans).await?;
    bar.finish_and_clear();
    let mut summary = uploader.summary;
    summary.elapsed = uploader.started.elapsed();
    Ok(summary)
}

/// Registers the CARMEN laser in the room unless it is there (needs the admin token then).
pub async fn ensure_carmen_sensor(
    api: &ApiClient,
    room_id: &str,
    model: &SensorModel,
) -> anyhow::Result<()> {
    if let Ok(list) = api
        .call(
            reqwest::Method::GET,
            &format!("/api/v1/rooms/{room_id}/sensors"),
            None,
        )
        .await
        && list["sensors"]
            .as_array()
            .is_some_and(|s| s.iter().any(|s| s["sensor_id"] == CARMEN_SENSOR_ID))
    {
        return Ok(());
    }
    let angle_max =
        model.angle_min + (model.beam_count.saturating_sub(1)) as f64 * model.angle_increment;
    api.call(
        reqwest::Method::PUT,
        &format!("/api/v1/rooms/{room_id}/sensors/{CARMEN_SENSOR_ID}"),
        Some(json!({
        "model": "SICK LMS (CARMEN)", "angle_min": model.angle_min, "angle_max": angle_max,
        "angle_increment": model.angle_increment, "time_increment": model.time_increment,
        "scan_time": model.scan_time, "range_min": model.range_min, "range_max": model.range_max,
        "pose": {"x": 0.0, "y": 0.0, "theta": 0.0}})),
    )
    .await
    .with_context(|| {
        format!("registering the CARMEN laser `{CARMEN_SENSOR_ID}` in room {room_id}")
    })?;
    Ok(())
}

/// A CARMEN scan as the API takes it: the robot's pose travels with the scan.
pub fn carmen_record(s: &carmen::CarmenScan) -> ScanRecord {
    ScanRecord {
        sensor_id: CARMEN_SENSOR_ID.into(),
        stamp: s.stamp,
        ranges: s
            .ranges
            .iter()
            .map(|r| r.is_finite().then_some(*r))
            .collect(),
        intensities: None,
        pose: Some(Pose {
            x: s.x,
            y: s.y,
            theta: s.theta,
        }),
    }
}

fn detect_format(path: &std::path::Path) -> anyhow::Result<Format> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("ndjson" | "jsonl") => return Ok(Format::Ndjson),
        Some("log" | "clf") => return Ok(Format::Carmen),
        _ => {}
    }
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    for line in BufReader::new(file).lines() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        let line = line.trim_start();
        if !line.is_empty() {
            return Ok(if line.starts_with('{') {
                Format::Ndjson
            } else {
                Format::Carmen
            });
        }
    }
    bail!("{} is empty", path.display())
}

/// The scans of an NDJSON recording, line by line (never the whole file in memory).
fn ndjson_scans(reader: impl BufRead) -> impl Iterator<Item = anyhow::Result<ScanRecord>> {
    reader
        .lines()
        .enumerate()
        .flat_map(|(i, line)| -> Vec<anyhow::Result<ScanRecord>> {
            let parsed = line
                .map_err(anyhow::Error::from)
                .and_then(|line| {
                    if line.trim().is_empty() {
                        return Ok(Vec::new());
                    }
                    Ok(serde_json::from_str::<RecordBatch>(&line)?.scans)
                })
                .with_context(|| format!("line {}", i + 1));
            match parsed {
                Ok(scans) => scans.into_iter().map(Ok).collect(),
                Err(e) => vec![Err(e)],
            }
        })
}

fn progress_bar(quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::no_length();
    bar.set_style(
        ProgressStyle::with_template("{spinner} {pos}/{len} scans  {per_sec}  {elapsed_precise}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// A scan waiting in the reorder window, ordered by (stamp, position in the file).
struct Queued {
    stamp: f64,
    index: u64,
    scan: ScanRecord,
}

impl PartialEq for Queued {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other).is_eq()
    }
}
impl Eq for Queued {}
impl PartialOrd for Queued {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Queued {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.stamp
            .total_cmp(&other.stamp)
            .then(self.index.cmp(&other.index))
    }
}

struct Uploader<'a> {
    api: &'a ApiClient,
    url: String,
    options: &'a ReplayOptions,
    bar: ProgressBar,
    started: Instant,
    /// Stamp of the first scan sent: the recording's time zero for pacing.
    first_stamp: Option<f64>,
    /// Each sensor's scans not sent yet.
    pending: HashMap<String, Vec<ScanRecord>>,
    /// Sensors in order of first appearance, for a deterministic final flush.
    order: Vec<String>,
    summary: ReplaySummary,
}

impl Uploader<'_> {
    async fn upload(
        &mut self,
        scans: impl Iterator<Item = anyhow::Result<ScanRecord>>,
    ) -> anyhow::Result<()> {
        let mut window = BinaryHeap::new();
        for (index, scan) in scans.enumerate() {
            let scan = scan?;
            self.summary.scans += 1;
            window.push(Reverse(Queued {
                stamp: scan.stamp,
                index: index as u64,
                scan,
            }));
            if window.len() > REORDER_WINDOW
                && let Some(Reverse(next)) = window.pop()
            {
                self.dispatch(next.scan).await?;
            }
        }
        while let Some(Reverse(next)) = window.pop() {
            self.dispatch(next.scan).await?;
        }
        let order = std::mem::take(&mut self.order);
        for sensor in order {
            if let Some(scans) = self.pending.remove(&sensor)
                && !scans.is_empty()
            {
                self.send(scans).await?;
            }
        }
        Ok(())
    }

    /// Queues a scan with its sensor's others; a full batch goes out.
    async fn dispatch(&mut self, scan: ScanRecord) -> anyhow::Result<()> {
        if !self.pending.contains_key(&scan.sensor_id) {
            self.order.push(scan.sensor_id.clone());
        }
        let queue = self.pending.entry(scan.sensor_id.clone()).or_default();
        queue.push(scan);
        if queue.len() >= self.options.batch {
            let scans = std::mem::take(queue);
            self.send(scans).await?;
        }
        Ok(())
    }

    /// Waits until the batch's newest scan is due, then posts it.
    async fn send(&mut self, scans: Vec<ScanRecord>) -> anyhow::Result<()> {
        let newest = scans
            .iter()
            .map(|s| s.stamp)
            .fold(f64::NEG_INFINITY, f64::max);
        let first = *self
            .first_stamp
            .get_or_insert_with(|| scans.iter().map(|s| s.stamp).fold(f64::INFINITY, f64::min));
        if let Speed::Factor(speed) = self.options.speed {
            let due = ((newest - first) / speed).max(0.0);
            if due.is_finite() {
                let at = self.started + Duration::from_secs_f64(due);
                tokio::time::sleep_until(at.into()).await;
            }
        }
        let batch = RecordBatch { scans };
        let body = self.options.encoding.encode(&batch)?;
        let (ack, retries): (IngestResult, u32) = self
            .api
            .post_scans(
                &self.url,
                body,
                self.options.encoding.content_type(),
                self.options.max_retries,
            )
            .await?;
        self.summary.requests += 1;
        self.summary.retries += u64::from(retries);
        self.summary.accepted += ack.accepted as u64;
        self.summary.duplicates += ack.duplicates as u64;
        self.summary.late += ack.late as u64;
        self.summary.session_id = Some(ack.session_id);
        self.bar
            .set_length(self.bar.length().unwrap_or(0).max(self.summary.scans));
        self.bar.inc(batch.scans.len() as u64);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speeds_parse() {
        assert_eq!("max".parse::<Speed>(), Ok(Speed::Max));
        assert_eq!("4".parse::<Speed>(), Ok(Speed::Factor(4.0)));
        assert!("0".parse::<Speed>().is_err());
        assert!("-1".parse::<Speed>().is_err());
        assert!("fast".parse::<Speed>().is_err());
    }

    #[test]
    fn ndjson_lines_give_their_scans_and_name_bad_lines() {
        let text = "{\"scans\":[{\"sensor_id\":\"a\",\"stamp\":1.5,\"ranges\":[1.25,null]}]}\n\n\
                    {\"scans\":[{\"sensor_id\":\"b\",\"stamp\":2.0,\"ranges\":[0.1],\"pose\":{\"x\":1,\"y\":2,\"theta\":0.5}}]}\n\
                    {\"scans\": 3}\n";
        let scans: Vec<_> = ndjson_scans(text.as_bytes()).collect();
        assert_eq!(scans.len(), 3);
        let a = scans[0].as_ref().expect("line 1 parses");
        assert_eq!(a.ranges, vec![Some(1.25), None]);
        let b = scans[1].as_ref().expect("line 3 parses");
        assert_eq!(b.pose.map(|p| p.theta), Some(0.5));
        let err = scans[2].as_ref().expect_err("line 4 is bad");
        assert!(format!("{err:#}").starts_with("line 4"), "{err:#}");
    }

    #[test]
    fn f32_ranges_round_trip_through_json_text() {
        let record = ScanRecord {
            sensor_id: "a".into(),
            stamp: 1765000000.025,
            ranges: vec![
                Some(0.1),
                Some(1.0 / 3.0),
                Some(f32::MAX),
                None,
                Some(29.999_998),
            ],
            intensities: None,
            pose: None,
        };
        let text = serde_json::to_string(&record).expect("serialises");
        let back: ScanRecord = serde_json::from_str(&text).expect("parses");
        assert_eq!(back, record);
        assert!(text.contains("0.33333334"), "{text}");
    }
}
