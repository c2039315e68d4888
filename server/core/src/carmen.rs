//! CARMEN laser logs: `FLASER` lines parsed into scans with their poses.
//!
//! A CARMEN log is text, one message per line. Only `FLASER` lines matter for
//! mapping:
//! `FLASER n r_1 … r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp`.
//! The first pose triple is the laser's pose in the world frame (in the
//! SLAM-corrected logs both triples are equal). FLASER carries no beam angles:
//! CARMEN assumes a SICK LMS with beam `i` at `−90° + i·180°/n`, and ranges at
//! or beyond 80 m mean "no return" (they hold the sensor's maximum), so they
//! become NaN here.
//!
//! [`parse_line`] handles one line, so an importer can stream a log;
//! [`Scans`] iterates a `BufRead`, and [`parse_str`] reads a whole text and
//! also derives the scan period from the stamps.

use std::io::BufRead;

use nalgebra::Isometry2;

use crate::sensor::{SensorModel, pose};

/// Ranges at or beyond this are "no return" in CARMEN logs, metres.
pub const NO_RETURN_RANGE_M: f32 = 80.0;

/// Scan period used when a log's stamps say nothing (one scan, or all equal), seconds.
/// CARMEN's SICK LMS driver logs at up to 75 Hz, but corrected logs keep far fewer scans.
pub const DEFAULT_SCAN_TIME_S: f64 = 1.0 / 75.0;

/// The longest beam count accepted; real logs have 180–361 beams.
const MAX_BEAMS: usize = 100_000;

/// One `FLASER` scan of a CARMEN log.
#[derive(Clone, Debug, PartialEq)]
pub struct CarmenScan {
    /// 1-based line number in the log, for messages.
    pub line: usize,
    /// `ipc_timestamp`, seconds.
    pub stamp: f64,
    /// Ranges in metres, one per beam; NaN where the log says no return (≥ 80 m) or gives a
    /// non-positive or non-finite value.
    pub ranges: Vec<f32>,
    /// Laser position in the world frame, metres.
    pub x: f64,
    /// Laser position in the world frame, metres.
    pub y: f64,
    /// Laser heading in the world frame, radians counter-clockwise from +x.
    pub theta: f64,
}

impl CarmenScan {
    /// The laser's pose as a `room_from_sensor` isometry.
    pub fn room_from_sensor(&self) -> Isometry2<f64> {
        pose(self.x, self.y, self.theta)
    }
}

/// A line that is not a well-formed message.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CarmenError {
    /// The line could not be parsed; `line` is 1-based.
    #[error("line {line}: {detail}")]
    Malformed { line: usize, detail: String },
    /// Reading the input failed (only from a `BufRead`).
    #[error("line {line}: read error: {detail}")]
    Io { line: usize, detail: String },
}

/// The sensor model CARMEN assumes for an `n`-beam FLASER scan: a SICK LMS
/// covering 180° from −90°, in `180°/n` steps, up to 80 m.
pub fn sensor_model(beam_count: usize, scan_time: f64) -> SensorModel {
    let n = beam_count.max(1);
    SensorModel {
        angle_min: -std::f64::consts::FRAC_PI_2,
        angle_increment: std::f64::consts::PI / n as f64,
        beam_count: n,
        time_increment: 0.0,
        scan_time: if scan_time.is_finite() && scan_time > 0.0 {
            scan_time
        } else {
            DEFAULT_SCAN_TIME_S
        },
        // The logs' shortest ranges are about 0.12 m; anything shorter is not a real return.
        range_min: 0.01,
        range_max: NO_RETURN_RANGE_M as f64,
    }
}

fn malformed(line: usize, detail: impl Into<String>) -> CarmenError {
    CarmenError::Malformed {
        line,
        detail: detail.into(),
    }
}

fn parse_f64(line: usize, token: Option<&str>, what: &str) -> Result<f64, CarmenError> {
    let token = token.ok_or_else(|| malformed(line, format!("FLASER: missing {what}")))?;
    let value: f64 = token
        .parse()
        .map_err(|_| malformed(line, format!("FLASER: {what} {token:?} is not a number")))?;
    if value.is_finite() {
        Ok(value)
    } else {
        Err(malformed(line, format!("FLASER: {what} is not finite")))
    }
}

/// Parses one line of a CARMEN log. `line_number` is 1-based and only used in
/// errors. Returns `Ok(None)` for every line that is not a `FLASER` message
/// (comments, `PARAM`, `ODOM`, `NEFF`, blank lines).
pub fn parse_line(line_number: usize, line: &str) -> Result<Option<CarmenScan>, CarmenError> {
    let mut tokens = line.split_ascii_whitespace();
    if tokens.next() != Some("FLASER") {
        return Ok(None);
    }
    let count_token = tokens
        .next()
        .ok_or_else(|| malformed(line_number, "FLASER: missing beam count"))?;
    let beam_count: usize = count_token.parse().map_err(|_| {
        malformed(
            line_number,
            format!("FLASER: beam count {count_token:?} is not a count"),
        )
    })?;
    if beam_count == 0 || beam_count > MAX_BEAMS {
        return Err(malformed(
            line_number,
            format!("FLASER: beam count {beam_count} is not in 1..={MAX_BEAMS}"),
        ));
    }
    let mut ranges = Vec::with_capacity(beam_count);
    for i in 0..beam_count {
        let token = tokens.next().ok_or_else(|| {
            malformed(
                line_number,
                format!("FLASER: {beam_count} ranges announced, only {i} present"),
            )
        })?;
        let range: f32 = token.parse().map_err(|_| {
            malformed(
                line_number,
                format!("FLASER: range {i} {token:?} is not a number"),
            )
        })?;
        let valid = range.is_finite() && range > 0.0 && range < NO_RETURN_RANGE_M;
        ranges.push(if valid { range } else { f32::NAN });
    }
    let x = parse_f64(line_number, tokens.next(), "x")?;
    let y = parse_f64(line_number, tokens.next(), "y")?;
    let theta = parse_f64(line_number, tokens.next(), "theta")?;
    for what in ["odom_x", "odom_y", "odom_theta"] {
        parse_f64(line_number, tokens.next(), what)?;
    }
    let stamp = parse_f64(line_number, tokens.next(), "ipc_timestamp")?;
    Ok(Some(CarmenScan {
        line: line_number,
        stamp,
        ranges,
        x,
        y,
        theta,
    }))
}

/// Streams the `FLASER` scans of a log from a reader, line by line.
pub struct Scans<R> {
    reader: R,
    line_number: usize,
    buffer: String,
    done: bool,
}

impl<R: BufRead> Scans<R> {
    pub fn new(reader: R) -> Self {
        Self {
            reader,
            line_number: 0,
            buffer: String::new(),
            done: false,
        }
    }
}

impl<R: BufRead> Iterator for Scans<R> {
    type Item = Result<CarmenScan, CarmenError>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done {
            self.buffer.clear();
            self.line_number += 1;
            match self.reader.read_line(&mut self.buffer) {
                Ok(0) => self.done = true,
                Ok(_) => match parse_line(self.line_number, &self.buffer) {
                    Ok(Some(scan)) => return Some(Ok(scan)),
                    Ok(None) => {}
                    Err(e) => return Some(Err(e)),
                },
                Err(e) => {
                    self.done = true;
                    return Some(Err(CarmenError::Io {
                        line: self.line_number,
                        detail: e.to_string(),
                    }));
                }
            }
        }
        None
    }
}

/// Iterates the `FLASER` scans of a log held in memory.
pub fn scans_in(text: &str) -> impl Iterator<Item = Result<CarmenScan, CarmenError>> + '_ {
    text.lines()
        .enumerate()
        .filter_map(|(i, line)| parse_line(i + 1, line).transpose())
}

/// A whole log: its scans and the sensor model they share.
#[derive(Clone, Debug, PartialEq)]
pub struct CarmenLog {
    /// The scans in log order.
    pub scans: Vec<CarmenScan>,
    /// The model of the first scan's beam count, with `scan_time` the median stamp step.
    pub model: SensorModel,
}

/// Parses a whole log. Every scan must have the same beam count; the first
/// malformed line is returned as the error.
pub fn parse_str(text: &str) -> Result<CarmenLog, CarmenError> {
    let scans = scans_in(text).collect::<Result<Vec<_>, _>>()?;
    let beam_count = scans.first().map_or(1, |s| s.ranges.len());
    if let Some(odd) = scans.iter().find(|s| s.ranges.len() != beam_count) {
        return Err(malformed(
            odd.line,
            format!(
                "FLASER: {} beams, the log's first scan has {beam_count}",
                odd.ranges.len()
            ),
        ));
    }
    let mut steps: Vec<f64> = scans
        .windows(2)
        .map(|w| w[1].stamp - w[0].stamp)
        .filter(|d| *d > 0.0)
        .collect();
    steps.sort_by(f64::total_cmp);
    let scan_time = steps
        .get(steps.len() / 2)
        .copied()
        .unwrap_or(DEFAULT_SCAN_TIME_S);
    Ok(CarmenLog {
        scans,
        model: sensor_model(beam_count, scan_time),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const LOG: &str = "# message formats defined: PARAM SYNC ODOM FLASER\n\
PARAM robot_frontlaser_offset 0.0 nohost 0\n\
ODOM 0 0 0 0 0 0 0.000246 pippo 0.000246\n\
FLASER 4 1.0 2.5 81.83 0.5 0.6 -0.03 0.1 0.6 -0.03 0.1 32.9 pippo 32.9\n\
NEFF 30\n\
FLASER 4 1.0 2.0 3.0 4.0 1.0 2.0 0.5 1.0 2.0 0.5 33.4 pippo 33.4\r\n";

    #[test]
    fn parses_flaser_lines_with_no_returns_as_nan() {
        let log = parse_str(LOG).unwrap();
        assert_eq!(log.scans.len(), 2);
        let s = &log.scans[0];
        assert_eq!(s.line, 4);
        assert_eq!(s.stamp, 32.9);
        assert_eq!(&s.ranges[..2], &[1.0, 2.5]);
        assert!(s.ranges[2].is_nan());
        assert_eq!((s.x, s.y, s.theta), (0.6, -0.03, 0.1));
        assert_eq!(log.scans[1].ranges, vec![1.0, 2.0, 3.0, 4.0]);
        assert!((log.scans[1].theta - 0.5).abs() < 1e-12);
        let m = &log.model;
        assert_eq!(m.beam_count, 4);
        assert!((m.angle_min + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((m.angle_increment - std::f64::consts::PI / 4.0).abs() < 1e-12);
        assert!((m.scan_time - 0.5).abs() < 1e-9);
        // Beam i sits at -90° + i·180°/n.
        assert!(m.beam_angle(2).abs() < 1e-12);
    }

    #[test]
    fn reader_and_str_agree() {
        let from_reader: Vec<_> = Scans::new(LOG.as_bytes())
            .collect::<Result<_, _>>()
            .unwrap();
        // NaN ranges compare unequal, so compare the printed form.
        assert_eq!(
            format!("{from_reader:?}"),
            format!("{:?}", parse_str(LOG).unwrap().scans)
        );
    }

    #[test]
    fn malformed_lines_report_their_line_number() {
        let cases = [
            "FLASER",
            "FLASER x 1 2",
            "FLASER 0 1 2 3 4 5 6 7",
            "FLASER 3 1.0 2.0",
            "FLASER 2 1.0 abc 0 0 0 0 0 0 1.0 h 1.0",
            "FLASER 2 1.0 2.0 0 nan 0 0 0 0 1.0 h 1.0",
            "FLASER 2 1.0 2.0 0 0 0 0 0 0",
            "FLASER 99999999999999999999 1",
            "FLASER 2 1.0 2.0 0 0 0 0 0 0 inf h 1",
        ];
        for case in cases {
            let text = format!("# header\n{case}\n");
            match parse_str(&text) {
                Err(CarmenError::Malformed { line, .. }) => assert_eq!(line, 2, "{case}"),
                other => panic!("{case}: {other:?}"),
            }
        }
    }

    #[test]
    fn mixed_beam_counts_are_an_error() {
        let text = "FLASER 1 1.0 0 0 0 0 0 0 1 h 1\nFLASER 2 1.0 1.0 0 0 0 0 0 0 2 h 2\n";
        assert!(matches!(
            parse_str(text),
            Err(CarmenError::Malformed { line: 2, .. })
        ));
    }

    #[test]
    fn real_logs_parse_completely() {
        for (file, scans, beams) in [
            ("intel-corrected.log", 910, 180),
            ("freiburg-079-corrected.log", 4791, 360),
        ] {
            let path = format!(
                "{}/../../../shared/datasets/{file}",
                env!("CARGO_MANIFEST_DIR")
            );
            let Ok(text) = std::fs::read_to_string(&path) else {
                panic!("dataset missing: {path}");
            };
            let log = parse_str(&text).unwrap();
            assert_eq!(log.scans.len(), scans);
            assert_eq!(log.model.beam_count, beams);
        }
    }
}
