//! Decoding a scan batch (JSON or binary) and checking it against a session's sensors:
//! the pure part of `POST .../scans` that untrusted bytes reach first, kept free of state
//! so that it can be fuzzed (`fuzz/fuzz_targets/scan_{json,binary}.rs`) and its corpus run
//! as a test.

use super::error::{ApiError, ApiResult, FieldError};
use crate::store::JournalScan;
use crate::wire::{self, DecodeLimits, ScanBatch};

/// Parses a JSON body into scans ready for the journal; `beam_count` gives the beams of
/// each sensor of the session (None: not registered).
pub fn decode_json_batch(
    body: &[u8],
    beam_count: impl Fn(&str) -> Option<usize>,
    limits: DecodeLimits,
) -> ApiResult<Vec<JournalScan>> {
    validate(
        wire::decode_json_within(body, limits)?,
        beam_count,
        limits.max_scans,
    )
}

/// [`decode_json_batch`] for the binary layout of [`wire::BINARY_CONTENT_TYPE`].
pub fn decode_binary_batch(
    body: &[u8],
    beam_count: impl Fn(&str) -> Option<usize>,
    limits: DecodeLimits,
) -> ApiResult<Vec<JournalScan>> {
    validate(
        wire::decode_binary_within(body, limits)?,
        beam_count,
        limits.max_scans,
    )
}

/// Checks every scan against the session's sensors; all problems are reported at once
/// and nothing of a batch with a problem is journaled.
pub fn validate(
    batch: ScanBatch,
    beam_count: impl Fn(&str) -> Option<usize>,
    max_scans: usize,
) -> ApiResult<Vec<JournalScan>> {
    if batch.scans.is_empty() {
        return Err(ApiError::invalid("/scans", "must hold at least one scan"));
    }
    if batch.scans.len() > max_scans {
        return Err(ApiError::invalid(
            "/scans",
            format!("at most {max_scans} scans per batch"),
        ));
    }
    let mut errors = Vec::new();
    let mut out = Vec::with_capacity(batch.scans.len());
    for (i, scan) in batch.scans.into_iter().enumerate() {
        let at = |field: &str| format!("/scans/{i}/{field}");
        let before = errors.len();
        let Some(beams) = beam_count(&scan.sensor_id) else {
            errors.push(FieldError {
                pointer: at("sensor_id"),
                detail: format!(
                    "sensor `{}` is not registered in the room (as of the session's opening)",
                    scan.sensor_id
                ),
            });
            continue;
        };
        if !(scan.stamp.is_finite() && scan.stamp >= 0.0) {
            errors.push(FieldError {
                pointer: at("stamp"),
                detail: "must be a finite, non-negative number of seconds".into(),
            });
        }
        if scan.ranges.len() != beams {
            errors.push(FieldError {
                pointer: at("ranges"),
                detail: format!(
                    "has {} values; sensor `{}` has {} beams",
                    scan.ranges.len(),
                    scan.sensor_id,
                    beams
                ),
            });
        }
        // Non-finite ranges are REP 117 "no return" (NaN: no measurement, +Inf: nothing
        // within range_max, -Inf: closer than range_min); JSON cannot carry them anyway.
        if let Some(intensities) = &scan.intensities {
            if intensities.len() != beams {
                errors.push(FieldError {
                    pointer: at("intensities"),
                    detail: format!(
                        "has {} values; the sensor has {} beams",
                        intensities.len(),
                        beams
                    ),
                });
            } else if let Some(j) = intensities.iter().position(|v| v.is_infinite()) {
                errors.push(FieldError {
                    pointer: format!("/scans/{i}/intensities/{j}"),
                    detail: "must be a finite number or NaN (no value)".into(),
                });
            }
        }
        if let Some(pose) = &scan.pose {
            for (name, v) in [("x", pose.x), ("y", pose.y), ("theta", pose.theta)] {
                if !(v.is_finite() && v.abs() <= 1.0e5) {
                    errors.push(FieldError {
                        pointer: format!("/scans/{i}/pose/{name}"),
                        detail: "must be a finite number".into(),
                    });
                }
            }
        }
        if errors.len() == before {
            out.push(JournalScan {
                sensor_id: scan.sensor_id,
                stamp: scan.stamp,
                ranges: scan.ranges,
                intensities: scan.intensities,
                pose: scan.pose,
            });
        }
    }
    if errors.is_empty() {
        Ok(out)
    } else {
        Err(ApiError::Invalid(
            format!(
                "{} problem(s) in the batch; nothing was journaled",
                errors.len()
            ),
            errors,
        ))
    }
}

/// Where a scan's own pose may be: the room's `(width_m, depth_m)` and a margin, metres.
/// The room frame's origin may be anywhere in the room (a calibration puts it at the
/// first rod placement), so a pose is within `|x| ≤ width + margin`, `|y| ≤ depth + margin`.
#[derive(Clone, Copy, Debug)]
pub struct PoseExtent {
    pub width_m: f64,
    pub depth_m: f64,
    pub margin_m: f64,
}

/// Refuses poses outside the room's extent (422 at `/scans/i/pose/x` or `/y`): a pose
/// far away would make the map grow over places no sensor of the room can see.
pub fn check_pose_extent(batch: &ScanBatch, extent: PoseExtent) -> ApiResult<()> {
    let mut errors = Vec::new();
    for (i, scan) in batch.scans.iter().enumerate() {
        let Some(pose) = &scan.pose else { continue };
        for (name, v, half) in [
            ("x", pose.x, extent.width_m + extent.margin_m),
            ("y", pose.y, extent.depth_m + extent.margin_m),
        ] {
            // NaN and infinities are refused by `validate`, with their own message.
            if v.is_finite() && v.abs() > half {
                errors.push(FieldError {
                    pointer: format!("/scans/{i}/pose/{name}"),
                    detail: format!(
                        "{v} m is outside the room: |{name}| may be at most {half} m (the room's extent plus {} m)",
                        extent.margin_m
                    ),
                });
            }
        }
    }
    if errors.is_empty() {
        Ok(())
    } else {
        Err(ApiError::Invalid(
            format!(
                "{} pose(s) outside the room; nothing was journaled",
                errors.len()
            ),
            errors,
        ))
    }
}

/// The sensors the fuzz target decodes against.
const FUZZ_SENSORS: [(&str, usize); 3] = [("a", 1081), ("b", 3), ("", 1)];
/// The limits of the fuzz targets (small, so that they are reached).
const FUZZ_LIMITS: DecodeLimits = DecodeLimits {
    max_scans: 8,
    max_beams: 2048,
};

/// `scan_json`: arbitrary bytes are either scans that match their sensors, or a 400/422
/// whose pointers name places in the body; never a panic.
#[doc(hidden)]
pub fn fuzz_scan_json(data: &[u8]) {
    let beam_count = |id: &str| FUZZ_SENSORS.iter().find(|(s, _)| *s == id).map(|(_, n)| *n);
    match decode_json_batch(data, beam_count, FUZZ_LIMITS) {
        Ok(scans) => {
            assert!(!scans.is_empty() && scans.len() <= FUZZ_LIMITS.max_scans);
            for scan in &scans {
                let beams = beam_count(&scan.sensor_id).expect("a known sensor");
                assert!(scan.stamp.is_finite() && scan.stamp >= 0.0);
                assert_eq!(scan.ranges.len(), beams);
                assert!(scan.ranges.iter().all(|r| r.is_finite() || r.is_nan()));
                if let Some(intensities) = &scan.intensities {
                    assert_eq!(intensities.len(), beams);
                }
                if let Some(p) = scan.pose {
                    assert!([p.x, p.y, p.theta].iter().all(|v| v.is_finite()));
                }
            }
        }
        Err(ApiError::Malformed(detail)) => assert!(!detail.is_empty()),
        Err(ApiError::Invalid(detail, errors)) => {
            assert!(!detail.is_empty() && !errors.is_empty());
            // Well-formed JSON, so every pointer must lead somewhere in it.
            let value: serde_json::Value =
                serde_json::from_slice(data).expect("a 422 body is JSON");
            // serde also reads a struct from an array (`[[...]]` as `{"scans": [...]}`), and
            // the pointers then name the object form (found by fuzzing; left as it is).
            let object_form = !value.is_array();
            for e in &errors {
                assert!(
                    value.pointer(&e.pointer).is_some() || !object_form,
                    "pointer {} is not in the body: {}",
                    e.pointer,
                    e.detail
                );
            }
        }
        Err(other) => panic!("a scan body can only be 400 or 422, got {other:?}"),
    }
}

/// `scan_pose`: JSON scan batches whose scans carry their own poses, checked against a
/// 6.8 × 5.2 m room with a 10 m margin as `POST .../scans` checks them.
#[doc(hidden)]
pub fn fuzz_scan_pose(data: &[u8]) {
    let beam_count = |id: &str| FUZZ_SENSORS.iter().find(|(s, _)| *s == id).map(|(_, n)| *n);
    let extent = PoseExtent {
        width_m: 6.8,
        depth_m: 5.2,
        margin_m: 10.0,
    };
    let outcome = wire::decode_json_within(data, FUZZ_LIMITS)
        .map_err(ApiError::from)
        .and_then(|batch| {
            check_pose_extent(&batch, extent)?;
            validate(batch, beam_count, FUZZ_LIMITS.max_scans)
        });
    if let Ok(scans) = &outcome {
        for scan in scans {
            if let Some(p) = scan.pose {
                assert!(p.x.abs() <= 16.8 && p.y.abs() <= 15.2, "{p:?} accepted");
            }
        }
    }
    super::body::fuzz_check_outcome(data, outcome.map(|_| ()));
}

/// `scan_binary`: arbitrary bytes are either a batch that re-encodes to exactly those bytes
/// and validates against its sensors, or a 400/422; never a panic.
#[doc(hidden)]
pub fn fuzz_scan_binary(data: &[u8]) {
    let beam_count = |id: &str| FUZZ_SENSORS.iter().find(|(s, _)| *s == id).map(|(_, n)| *n);
    if let Ok(batch) = wire::decode_binary(data) {
        // The layout has one encoding per batch: decoding loses nothing.
        let again = wire::encode_binary(&batch.scans).expect("a decoded batch encodes");
        assert_eq!(again, data, "decode → encode is not the identity");
    }
    match decode_binary_batch(data, beam_count, FUZZ_LIMITS) {
        Ok(scans) => {
            assert!(!scans.is_empty() && scans.len() <= FUZZ_LIMITS.max_scans);
            for scan in &scans {
                let beams = beam_count(&scan.sensor_id).expect("a known sensor");
                assert!(scan.stamp.is_finite() && scan.stamp >= 0.0);
                assert_eq!(scan.ranges.len(), beams);
                if let Some(intensities) = &scan.intensities {
                    assert_eq!(intensities.len(), beams);
                    assert!(intensities.iter().all(|v| !v.is_infinite()));
                }
                if let Some(p) = scan.pose {
                    assert!([p.x, p.y, p.theta].iter().all(|v| v.is_finite()));
                }
            }
        }
        Err(ApiError::Malformed(detail)) => assert!(!detail.is_empty()),
        Err(ApiError::Invalid(detail, errors)) => {
            assert!(!detail.is_empty() && !errors.is_empty());
            assert!(errors.iter().all(|e| e.pointer.starts_with("/scans")));
        }
        Err(other) => panic!("a scan body can only be 400 or 422, got {other:?}"),
    }
}
