//! The lidarspace sensor gateway: the process on the small computer next to the laser
//! range finders. It reads each sensor, stamps its scans in host time, keeps them in a
//! bounded on-disk spool and posts them to the server in order.
//!
//! Layout, in data-flow order:
//! - [`scip`]: the Hokuyo SCIP 2.0 codec (pure).
//! - [`cola`]: the SICK CoLa-A/CoLa-B codec and `LMDscandata` telegram (pure).
//! - [`clock`]: the sensor's wrapping counter (SCIP: 24-bit ms, CoLa: 32-bit µs) mapped to host time (pure).
//! - [`serial`]: a Hokuyo on USB serial (CDC-ACM) as a byte stream like a TCP connection.
//! - [`driver`]: the session with one sensor (connect, geometry, clock, stream, recover) for either protocol.
//! - [`spool`]: the bounded on-disk store-and-forward queue.
//! - [`uploader`]: posts the spool in order as binary batches, frees on 202.
//! - [`config`], [`run`]: `gateway.toml` and the process tying them together (metrics, SIGTERM).
//! - [`emulator`]: SCIP 2.0 and CoLa devices streaming the simulator's scans, for tests and the demo.

pub mod clock;
pub mod cola;
pub mod config;
pub mod driver;
pub mod emulator;
pub mod run;
pub mod scip;
pub mod serial;
pub mod spool;
pub mod uploader;
