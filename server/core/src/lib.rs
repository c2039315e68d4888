//! # lidarspace-core: the algorithms, with no I/O and no clock
//!
//! Everything here is a pure function of the scans and their stamps, so a
//! recording replayed at any speed gives identical results, and every random
//! choice comes from a fixed seed.
//!
//! ## Layout
//! - [`sensor`]: the laser model (beam angles, range limits, noise) and the
//!   scan type shared by every stage; poses are `room_from_sensor` isometries.
//! - [`pipeline`]: people localization, one module per stage, in data-flow order:
//!   [`pipeline::beam_filter`] → [`pipeline::background`] → [`pipeline::foreground`]
//!   → [`pipeline::cluster`] → [`pipeline::ellipse`] → [`pipeline::fusion`]
//!   → [`pipeline::tracker`]; [`pipeline::RoomPipeline`] runs them for one room.
//! - [`mapping`]: straight-line maps of the static surroundings (the paper's
//!   k-means map and the default line-extraction map).
//! - [`calibration`]: sensor poses from a slender rod.
//! - [`codec`]: the journal's compact, lossless codec for ranges and
//!   intensities (whole millimetres as zig-zag deltas in zstd, raw `f32` otherwise).
//! - [`carmen`]: parsing CARMEN laser logs (text in, scans out).
//! - [`ros`]: `sensor_msgs/LaserScan` bytes in ROS 1 and ROS 2 (CDR) layouts, both ways.
//! - [`sim`]: a ray-casting simulator of rooms, sensors and walking people,
//!   used by tests, benchmarks and the demo.
//! - [`settings`]: the settings tables of the pipeline, the map and calibration,
//!   and the one routine that validates them.
//! - [`snapshot`]: the versioned envelope of pipeline and map snapshots
//!   (`RoomPipeline::snapshot`/`restore`, `MapBuilder::snapshot`/`restore`).
//! - [`summary`]: session analytics over stored tracks (people over time,
//!   distance walked per track).
//! - [`eval`]: scoring tracks against the simulator's ground truth (mean error,
//!   CLEAR-MOT MOTA, IDF1, identity switches).
//! - [`zones`]: polygon zones and counting lines, and their evaluation on
//!   frames (occupancy, enter/exit, dwell, crossings, loitering, capacity).

pub mod calibration;
pub mod carmen;
pub mod codec;
pub mod eval;
#[doc(hidden)]
pub mod fuzzing;
pub mod mapping;
pub mod pipeline;
pub mod ros;
pub mod sensor;
pub mod settings;
pub mod sim;
pub mod snapshot;
pub mod summary;
pub mod zones;
