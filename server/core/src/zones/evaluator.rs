//! Evaluating frames against zones, in scan time.
//!
//! [`ZoneEvaluator::evaluate`] takes the pipeline's frames in stamp order and
//! gives, per frame, each zone's occupancy and the ids inside ([`ZoneCount`])
//! and the events of that frame ([`ZoneEvent`]).
//!
//! Rules, all decided from the frames alone:
//! - **Hysteresis.** A track enters a polygon once it is at least half the
//!   band (`hysteresis_m / 2`) inside the border and leaves once it is that far
//!   outside; in between it keeps its state, so a person standing on the
//!   border does not chatter. A counting line has the same band on each side:
//!   a track's side changes only once it is half the band beyond the line.
//! - **Crossings** of a line are counted when a track's side changes and its
//!   last pass over the line (between two consecutive frames) went through the
//!   segment itself; walking round an end of the line changes the side without
//!   counting. Direction `in` is towards the left of the line walking from its
//!   first point to its second.
//! - **Confirmation.** A crossing counts (and its event is raised, at that
//!   frame's stamp) once the track has stayed beyond the band on its new side
//!   for `crossing_confirm_s`. A track that swings over and comes back sooner
//!   is not counted: a tracked position can jump several centimetres for a few
//!   frames when an arm is fitted for the torso, and a band wide enough to hide
//!   that would also hide a person stopping near the line. A track that ends
//!   (is missing from a frame) while beyond the band on its new side is counted
//!   at that frame: its last position is beyond the line.
//! - **Births.** A track id not in the previous frame is born. Born inside a
//!   polygon (beyond the band), it enters with cause `born`. Born on a line's
//!   band, it takes the side it came from — where its velocity puts it
//!   [`BIRTH_LOOKBACK_S`] earlier, if that is beyond the band (a track is
//!   confirmed a few frames after its person appears, by then often inside the
//!   band) — and otherwise has no side until it leaves the band, which is then
//!   not a crossing. A side taken from the velocity is a guess from the track's
//!   first three detections: the crossing it completes counts only if the track
//!   still moves away from the line (at [`MIN_AWAY_SPEED_MPS`] or more) when the
//!   crossing is confirmed, and not if the track ends before.
//! - **Losses.** A track id that was in the previous frame and is not in this
//!   one has ended (the tracker already reports an unseen track for a while
//!   before dropping it): each visit it had exits with cause `lost` at this
//!   frame's stamp. An id that comes back later is a new birth for polygons.
//!   A counting line keeps an unseen track's side for [`UNSEEN_LINE_MEMORY_S`]
//!   (the tracker keeps an id through occlusions that short): a person who
//!   crossed while hidden behind another is counted when seen again beyond the band.
//! - **Dwell** of a visit is the exit stamp minus the enter stamp.
//! - **Loitering** is raised once per visit, at the first frame at which the
//!   visit has lasted the zone's `loitering_s`.
//! - **Over capacity** is raised at the frame where occupancy first exceeds the
//!   zone's capacity, and again only after it has come back within it.
//! - **Definitions** change through [`ZoneEvaluator::set_definitions`] and
//!   apply from the next frame. A zone whose id stays keeps its visits, counters
//!   and line sides (its new border then applies as if people had moved); a new
//!   zone's first frame enters the tracks already inside with cause `defined`;
//!   a removed zone's state is dropped without events.
//! - **Event ids** are made of the frame stamp in milliseconds, the zone, the
//!   track and the event type, so a replay gives the same ids and an
//!   integrator can use them as idempotency keys.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use super::{ZoneDefinition, ZoneKind, polygon_signed_distance};
use crate::pipeline::Frame;

/// How far back a track born on a line's band is traced along its velocity to
/// find the side it came from, seconds: about twice the time the tracker takes to
/// confirm a track (3 detections at 40 frames/s).
pub const BIRTH_LOOKBACK_S: f64 = 0.2;

/// How long a counting line remembers the side of a track that is no longer
/// reported, seconds: the pipeline's default `track_delete_s`, the longest an id
/// stays unseen and then comes back. Ids are never reused, so a returning id is
/// the same person.
pub const UNSEEN_LINE_MEMORY_S: f64 = 2.0;

/// The default [`ZoneSettings::crossing_confirm_s`], seconds: twice the longest
/// swing over a line and back seen from arm-for-torso fits in the crowd
/// simulations, and short beside the time a walker (at 0.5–1.5 m/s) takes to
/// get a step past the band.
pub const CROSSING_CONFIRM_S: f64 = 0.3;

/// Tunables of the evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct ZoneSettings {
    /// Width of the band around a border or line inside which a track keeps its
    /// previous state, metres (half of it on each side).
    pub hysteresis_m: f64,
    /// How long a track must stay beyond a line's band on its new side before
    /// the crossing counts, seconds (0: at once).
    pub crossing_confirm_s: f64,
}

impl Default for ZoneSettings {
    fn default() -> Self {
        Self {
            hysteresis_m: 0.10,
            crossing_confirm_s: CROSSING_CONFIRM_S,
        }
    }
}

impl ZoneSettings {
    /// Checks the band (finite, in [0, 2] m) and the confirmation time (finite, in [0, 10] s).
    pub fn validate(&self) -> Result<(), super::DefinitionError> {
        if !(self.hysteresis_m.is_finite() && (0.0..=2.0).contains(&self.hysteresis_m)) {
            return Err(super::DefinitionError {
                pointer: "/hysteresis_m".into(),
                detail: format!(
                    "must be a finite number of metres in [0, 2], got {}",
                    self.hysteresis_m
                ),
            });
        }
        if !(self.crossing_confirm_s.is_finite() && (0.0..=10.0).contains(&self.crossing_confirm_s))
        {
            return Err(super::DefinitionError {
                pointer: "/crossing_confirm_s".into(),
                detail: format!(
                    "must be a finite number of seconds in [0, 10], got {}",
                    self.crossing_confirm_s
                ),
            });
        }
        Ok(())
    }
}

/// Why a track entered a zone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum EnterCause {
    /// It walked in across the border.
    Crossed,
    /// Its track began inside the zone.
    Born,
    /// The zone was defined (or its kind changed) while it was inside.
    Defined,
}

/// Why a track left a zone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ExitCause {
    /// It walked out across the border.
    Crossed,
    /// Its track ended inside the zone.
    Lost,
}

/// Direction of a line crossing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// From the right to the left of the line (walking from its first point to its second).
    In,
    /// From the left to the right.
    Out,
}

/// What happened.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum EventKind {
    /// A track entered a polygon.
    Enter {
        /// Why.
        cause: EnterCause,
    },
    /// A track left a polygon.
    Exit {
        /// Why.
        cause: ExitCause,
        /// How long the visit lasted, seconds.
        dwell_s: f64,
    },
    /// A track crossed a counting line.
    Crossing {
        /// Which way.
        direction: Direction,
    },
    /// A visit reached the zone's loitering threshold.
    Loitering {
        /// How long the visit has lasted, seconds.
        dwell_s: f64,
    },
    /// Occupancy went above the zone's capacity.
    OverCapacity {
        /// People inside.
        occupancy: u32,
        /// The zone's capacity.
        capacity: u32,
    },
}

impl EventKind {
    /// The event's type as it appears in JSON and in the API's `type` filter.
    pub fn type_name(&self) -> &'static str {
        match self {
            EventKind::Enter { .. } => "enter",
            EventKind::Exit { .. } => "exit",
            EventKind::Crossing { .. } => "crossing",
            EventKind::Loitering { .. } => "loitering",
            EventKind::OverCapacity { .. } => "over_capacity",
        }
    }

    /// Every type name, for validating filters.
    pub const TYPE_NAMES: [&'static str; 5] =
        ["enter", "exit", "crossing", "loitering", "over_capacity"];
}

/// One event at one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ZoneEvent {
    /// Deterministic id: `{stamp_ms}-{zone_id}-{track_id or 0}-{type}`.
    pub id: String,
    /// Scan time of the frame, seconds since the Unix epoch.
    pub stamp: f64,
    /// The zone or line.
    pub zone_id: u64,
    /// The track, for every type but `over_capacity`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track_id: Option<u64>,
    /// What happened, with its details.
    #[serde(flatten)]
    pub kind: EventKind,
}

impl ZoneEvent {
    fn new(stamp: f64, zone_id: u64, track_id: Option<u64>, kind: EventKind) -> Self {
        // Frame stamps are multiples of the frame interval (25 ms by default), so milliseconds are exact.
        let stamp_ms = (stamp * 1000.0).round() as i64;
        let id = format!(
            "{stamp_ms}-{zone_id}-{}-{}",
            track_id.unwrap_or(0),
            kind.type_name()
        );
        Self {
            id,
            stamp,
            zone_id,
            track_id,
            kind,
        }
    }
}

/// One zone's state after a frame.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ZoneCount {
    /// The zone or line.
    pub zone_id: u64,
    /// People inside (0 for a line).
    pub occupancy: u32,
    /// Their track ids, ascending (empty for a line).
    pub track_ids: Vec<u64>,
    /// Enter events since the evaluation started.
    pub entries: u64,
    /// Exit events since the evaluation started.
    pub exits: u64,
    /// Crossings in since the evaluation started (lines).
    pub crossings_in: u64,
    /// Crossings out since the evaluation started (lines).
    pub crossings_out: u64,
}

/// What one frame gave.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ZoneFrame {
    /// Scan time of the frame, seconds since the Unix epoch.
    pub stamp: f64,
    /// Every zone, in ascending id.
    pub counts: Vec<ZoneCount>,
    /// This frame's events: zones in ascending id, within a zone the tracks'
    /// losses, then tracks ascending, then zone-wide events.
    pub events: Vec<ZoneEvent>,
}

/// An open visit of a track to a polygon.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Visit {
    /// Stamp of the enter event, seconds.
    entered: f64,
    /// Whether this visit's loitering event has been raised.
    loitering_raised: bool,
}

/// Side of a counting line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
enum Side {
    /// Left walking from the first point to the second.
    In,
    /// Right.
    Out,
}

/// A track's relation to a counting line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct LineTrack {
    /// The side it was last beyond the band on; None while it has not left the band since birth.
    side: Option<Side>,
    /// Signed distance to the line at the last frame, metres (left positive).
    distance_m: f64,
    /// Position along the line at the last frame, as a fraction of its length.
    along: f64,
    /// Whether its last pass over the line went through the segment.
    passed_through: bool,
    /// Whether `side` came from its birth velocity (born on the band) and no
    /// crossing has been counted since.
    side_from_velocity: bool,
    /// A crossing through the segment not yet counted (see the module doc's confirmation).
    pending: Option<PendingCrossing>,
    /// Stamp of the first frame it was missing from, while it is unseen.
    unseen_since: Option<f64>,
}

/// How fast a track whose side came from its birth velocity must still move
/// away from the line when its crossing is confirmed, m/s: a slow stroll's
/// worth, well below a walker's 0.5–1.5 m/s even at 45° to the line.
pub const MIN_AWAY_SPEED_MPS: f64 = 0.2;

/// Rounding allowed when comparing differences of epoch stamps, seconds.
const STAMP_TOLERANCE_S: f64 = 1e-6;

/// A crossing waiting for its track to stay beyond the band.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct PendingCrossing {
    /// The side it crossed to.
    side: Side,
    /// Stamp of the first frame of its current stay beyond the band on that side;
    /// None while it is back on the band.
    beyond_since: Option<f64>,
}

/// The per-zone state that lives from frame to frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
enum Presence {
    /// A polygon's open visits by track id, and whether it is over capacity.
    Polygon {
        visits: BTreeMap<u64, Visit>,
        over_capacity: bool,
    },
    /// A line's tracks by id.
    Line { tracks: BTreeMap<u64, LineTrack> },
}

/// One zone: its definition, what is in it, and its counters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct ZoneState {
    definition: ZoneDefinition,
    presence: Presence,
    /// Counters since the evaluation started; `occupancy` and `track_ids` are filled per frame.
    totals: ZoneCount,
    /// True until the zone's first frame (tracks inside then enter with cause `defined`).
    fresh: bool,
}

impl ZoneState {
    fn new(definition: ZoneDefinition) -> Self {
        let presence = match definition.kind {
            ZoneKind::Polygon => Presence::Polygon {
                visits: BTreeMap::new(),
                over_capacity: false,
            },
            ZoneKind::Line => Presence::Line {
                tracks: BTreeMap::new(),
            },
        };
        let totals = ZoneCount {
            zone_id: definition.id,
            ..ZoneCount::default()
        };
        Self {
            definition,
            presence,
            totals,
            fresh: true,
        }
    }
}

/// Evaluates frames against a room's zones. Serialisable, so it can be
/// checkpointed with the pipeline and resumed with the same results.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ZoneEvaluator {
    settings: ZoneSettings,
    /// Ascending zone id.
    zones: Vec<ZoneState>,
    /// Track ids of the last frame.
    tracks: BTreeSet<u64>,
    /// Stamp of the last frame evaluated.
    last_stamp: Option<f64>,
}

impl ZoneEvaluator {
    /// An evaluator of `definitions` (each assumed validated; the service
    /// stores only valid ones).
    pub fn new(settings: ZoneSettings, definitions: Vec<ZoneDefinition>) -> Self {
        let mut evaluator = Self {
            settings,
            zones: Vec::new(),
            tracks: BTreeSet::new(),
            last_stamp: None,
        };
        evaluator.set_definitions(definitions);
        evaluator
    }

    /// Replaces the zones from the next frame on (see the module doc for what a zone keeps).
    pub fn set_definitions(&mut self, mut definitions: Vec<ZoneDefinition>) {
        definitions.sort_by_key(|d| d.id);
        definitions.dedup_by_key(|d| d.id);
        let mut old: BTreeMap<u64, ZoneState> =
            self.zones.drain(..).map(|z| (z.definition.id, z)).collect();
        self.zones = definitions
            .into_iter()
            .map(|definition| match old.remove(&definition.id) {
                Some(mut state) if state.definition.kind == definition.kind => {
                    state.definition = definition;
                    state
                }
                _ => ZoneState::new(definition),
            })
            .collect();
    }

    /// The zones evaluated, ascending id.
    pub fn definitions(&self) -> impl Iterator<Item = &ZoneDefinition> {
        self.zones.iter().map(|z| &z.definition)
    }

    /// Stamp of the last frame evaluated.
    pub fn last_stamp(&self) -> Option<f64> {
        self.last_stamp
    }

    /// Evaluates the next frame. Frames must come in increasing stamp order; one
    /// not after the last is ignored (no events, the current counts).
    pub fn evaluate(&mut self, frame: &Frame) -> ZoneFrame {
        let stamp = frame.stamp;
        let in_order = stamp.is_finite() && self.last_stamp.is_none_or(|last| stamp > last);
        let mut events = Vec::new();
        if in_order {
            let current: BTreeSet<u64> = frame.people.iter().map(|p| p.track_id).collect();
            let lost: Vec<u64> = self.tracks.difference(&current).copied().collect();
            for zone in &mut self.zones {
                zone.step(frame, &self.tracks, &lost, &self.settings, &mut events);
            }
            self.tracks = current;
            self.last_stamp = Some(stamp);
        }
        let counts = self.zones.iter().map(ZoneState::count).collect();
        ZoneFrame {
            stamp,
            counts,
            events,
        }
    }
}

impl ZoneState {
    fn count(&self) -> ZoneCount {
        let mut count = self.totals.clone();
        if let Presence::Polygon { visits, .. } = &self.presence {
            count.track_ids = visits.keys().copied().collect();
            count.occupancy = u32::try_from(visits.len()).unwrap_or(u32::MAX);
        }
        count
    }

    /// One frame for one zone: losses first, then every person, then zone-wide events.
    fn step(
        &mut self,
        frame: &Frame,
        previous: &BTreeSet<u64>,
        lost: &[u64],
        settings: &ZoneSettings,
        events: &mut Vec<ZoneEvent>,
    ) {
        let half_band = settings.hysteresis_m / 2.0;
        let stamp = frame.stamp;
        let zone_id = self.definition.id;
        let fresh = std::mem::take(&mut self.fresh);
        match &mut self.presence {
            Presence::Polygon {
                visits,
                over_capacity,
            } => {
                for track_id in lost {
                    if let Some(visit) = visits.remove(track_id) {
                        self.totals.exits += 1;
                        events.push(ZoneEvent::new(
                            stamp,
                            zone_id,
                            Some(*track_id),
                            EventKind::Exit {
                                cause: ExitCause::Lost,
                                dwell_s: stamp - visit.entered,
                            },
                        ));
                    }
                }
                for person in &frame.people {
                    let id = person.track_id;
                    let distance =
                        polygon_signed_distance(&self.definition.points, [person.x, person.y]);
                    let was_inside = visits.contains_key(&id);
                    if !was_inside && distance >= half_band && distance > 0.0 {
                        let cause = if !previous.contains(&id) {
                            EnterCause::Born
                        } else if fresh {
                            EnterCause::Defined
                        } else {
                            EnterCause::Crossed
                        };
                        visits.insert(
                            id,
                            Visit {
                                entered: stamp,
                                loitering_raised: false,
                            },
                        );
                        self.totals.entries += 1;
                        events.push(ZoneEvent::new(
                            stamp,
                            zone_id,
                            Some(id),
                            EventKind::Enter { cause },
                        ));
                    } else if was_inside
                        && distance <= -half_band
                        && distance < 0.0
                        && let Some(visit) = visits.remove(&id)
                    {
                        self.totals.exits += 1;
                        events.push(ZoneEvent::new(
                            stamp,
                            zone_id,
                            Some(id),
                            EventKind::Exit {
                                cause: ExitCause::Crossed,
                                dwell_s: stamp - visit.entered,
                            },
                        ));
                    }
                    if let (Some(threshold), Some(visit)) =
                        (self.definition.loitering_s, visits.get_mut(&id))
                    {
                        let dwell_s = stamp - visit.entered;
                        if !visit.loitering_raised && dwell_s >= threshold {
                            visit.loitering_raised = true;
                            events.push(ZoneEvent::new(
                                stamp,
                                zone_id,
                                Some(id),
                                EventKind::Loitering { dwell_s },
                            ));
                        }
                    }
                }
                let occupancy = u32::try_from(visits.len()).unwrap_or(u32::MAX);
                let over = self.definition.capacity.is_some_and(|c| occupancy > c);
                if over
                    && !*over_capacity
                    && let Some(capacity) = self.definition.capacity
                {
                    events.push(ZoneEvent::new(
                        stamp,
                        zone_id,
                        None,
                        EventKind::OverCapacity {
                            occupancy,
                            capacity,
                        },
                    ));
                }
                *over_capacity = over;
            }
            Presence::Line { tracks } => {
                for track_id in lost {
                    if let Some(track) = tracks.get_mut(track_id) {
                        track.unseen_since.get_or_insert(stamp);
                        // Ended beyond the band on its new side: counted (module doc).
                        if let Some(side) = track.confirm_on_loss() {
                            self.totals.count_crossing(side);
                            events.push(crossing_event(stamp, zone_id, *track_id, side));
                        }
                    }
                }
                tracks.retain(|_, track| {
                    track
                        .unseen_since
                        .is_none_or(|since| stamp - since <= UNSEEN_LINE_MEMORY_S)
                });
                let [from, to] = match self.definition.points.as_slice() {
                    [from, to] => [*from, *to],
                    _ => return, // validation guarantees two points
                };
                let (ex, ey) = (to[0] - from[0], to[1] - from[1]);
                let length = ex.hypot(ey);
                if length <= 0.0 {
                    return;
                }
                for person in &frame.people {
                    let (dx, dy) = (person.x - from[0], person.y - from[1]);
                    // Left of from→to is positive ("in").
                    let distance_m = (ex * dy - ey * dx) / length;
                    let along = (ex * dx + ey * dy) / (length * length);
                    let now = side_of(distance_m, half_band);
                    let track = tracks.entry(person.track_id).or_insert_with(|| {
                        if now.is_some() {
                            return LineTrack {
                                side: now,
                                distance_m,
                                along,
                                passed_through: false,
                                side_from_velocity: false,
                                pending: None,
                                unseen_since: None,
                            };
                        }
                        // Born on the band: the side it came from, where its velocity puts it
                        // BIRTH_LOOKBACK_S earlier, if that is beyond the band.
                        let (bx, by) = (
                            dx - person.vx * BIRTH_LOOKBACK_S,
                            dy - person.vy * BIRTH_LOOKBACK_S,
                        );
                        let back_m = (ex * by - ey * bx) / length;
                        let side = side_of(back_m, half_band);
                        LineTrack {
                            side,
                            distance_m: if side.is_some() { back_m } else { distance_m },
                            along: if side.is_some() {
                                (ex * bx + ey * by) / (length * length)
                            } else {
                                along
                            },
                            passed_through: false,
                            side_from_velocity: side.is_some(),
                            pending: None,
                            unseen_since: None,
                        }
                    });
                    track.unseen_since = None;
                    if (track.distance_m > 0.0) != (distance_m > 0.0) {
                        // Where the step from the last frame met the line, as a fraction of its length.
                        let t = track.distance_m / (track.distance_m - distance_m);
                        let at = track.along + t * (along - track.along);
                        track.passed_through = (0.0..=1.0).contains(&at);
                    }
                    track.distance_m = distance_m;
                    track.along = along;
                    // Speed away from the line towards its left, m/s.
                    let leftward_mps = (ex * person.vy - ey * person.vx) / length;
                    if let Some(side) =
                        track.step_side(now, stamp, leftward_mps, settings.crossing_confirm_s)
                    {
                        self.totals.count_crossing(side);
                        events.push(crossing_event(stamp, zone_id, person.track_id, side));
                    }
                }
            }
        }
    }
}

impl LineTrack {
    /// Takes this frame's side (`now`, None on the band) and the track's velocity
    /// towards the line's left, and gives the side of a crossing that counts at this frame.
    fn step_side(
        &mut self,
        now: Option<Side>,
        stamp: f64,
        leftward_mps: f64,
        confirm_s: f64,
    ) -> Option<Side> {
        let Some(side) = now else {
            // Back on the band: a pending crossing must stay beyond it afresh.
            if let Some(pending) = &mut self.pending {
                pending.beyond_since = None;
            }
            return None;
        };
        let passed_through = std::mem::take(&mut self.passed_through);
        match self.side {
            // Back beyond the band on its own side: a swing over and back, not a crossing.
            Some(old) if old == side => {
                self.pending = None;
                self.side_from_velocity = false;
                None
            }
            Some(_) => {
                if !passed_through && self.pending.as_ref().is_none_or(|p| p.side != side) {
                    // Round an end of the line: the side changes without counting.
                    self.side = Some(side);
                    self.side_from_velocity = false;
                    self.pending = None;
                    return None;
                }
                let pending = self.pending.get_or_insert(PendingCrossing {
                    side,
                    beyond_since: None,
                });
                let since = *pending.beyond_since.get_or_insert(stamp);
                // Epoch stamps carry ~0.2 µs of rounding: a stay of exactly
                // confirm_s frames' worth must count.
                if stamp - since < confirm_s - STAMP_TOLERANCE_S {
                    return None;
                }
                self.side = Some(side);
                self.pending = None;
                // A side taken from a birth velocity (three detections, sometimes
                // wild) stands only if the track is still walking on, away from the line.
                let away_mps = match side {
                    Side::In => leftward_mps,
                    Side::Out => -leftward_mps,
                };
                let walking_on = away_mps >= MIN_AWAY_SPEED_MPS; // false for NaN
                let doubtful = std::mem::take(&mut self.side_from_velocity) && !walking_on;
                (!doubtful).then_some(side)
            }
            None => {
                self.side = Some(side);
                None
            }
        }
    }

    /// The side of a pending crossing whose track ended beyond the band on it, now counted.
    fn confirm_on_loss(&mut self) -> Option<Side> {
        let pending = self.pending.take()?;
        pending.beyond_since?;
        self.side = Some(pending.side);
        // A side from a birth velocity is not evidence enough without the walk on.
        (!std::mem::take(&mut self.side_from_velocity)).then_some(pending.side)
    }
}

impl ZoneCount {
    fn count_crossing(&mut self, side: Side) {
        match side {
            Side::In => self.crossings_in += 1,
            Side::Out => self.crossings_out += 1,
        }
    }
}

/// The event of a crossing to `side`.
fn crossing_event(stamp: f64, zone_id: u64, track_id: u64, side: Side) -> ZoneEvent {
    let direction = match side {
        Side::In => Direction::In,
        Side::Out => Direction::Out,
    };
    ZoneEvent::new(
        stamp,
        zone_id,
        Some(track_id),
        EventKind::Crossing { direction },
    )
}

/// The side of a line a signed distance (left positive) is on, once it is at
/// least half the band beyond it; `None` on the band.
fn side_of(distance_m: f64, half_band: f64) -> Option<Side> {
    if distance_m >= half_band && distance_m > 0.0 {
        Some(Side::In)
    } else if distance_m <= -half_band && distance_m < 0.0 {
        Some(Side::Out)
    } else {
        None
    }
}
