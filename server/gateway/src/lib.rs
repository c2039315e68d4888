//! The lidarspace sensor gateway: the process on the small computer next to the laser
//! range finders. It reads each sensor, stamps its scans in host time, keeps them in a
//! bounded on-disk spool and posts them to the server in order.
//!
//! Layout, in data-flow order:
//! - [`scip`]: the Hokuyo SCIP 2.0 codec (pure).
//! - [`clock`]: the sensor's 24-bit millisecond counter mapped to host time (pure).
//! - [`driver`]: the SCIP 2.0 session with one sensor (connect, specs, clock sync, stream, recover).
//! - [`spool`]: the bounded on-disk store-and-forward queue.
//! - [`uploader`]: posts the spool in order as binary batches, frees on 202.
//! - [`config`], [`run`]: `gateway.toml` and the process tying them together (metrics, SIGTERM).
//! - [`emulator`]: SCIP 2.0 devices streaming the simulator's scans, for tests and the demo.

pub mod clock;
pub mod config;
pub mod driver;
pub mod emulator;
pub mod run;
pub mod scip;
pub mod spool;
pub mod uploader;
