//! Server configuration: where to listen, which database, and the limits.

use std::path::PathBuf;
use std::time::Duration;

/// Everything `lidarspace serve` can be told.
#[derive(Clone, Debug)]
pub struct Config {
    /// SQLite URL, e.g. `sqlite://lidarspace.db`.
    pub database_url: String,
    /// The admin token (only its hash is kept after start).
    pub admin_token: String,
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// Most scans in one batch.
    pub max_scans_per_batch: usize,
    /// Most beams a sensor may have.
    pub max_beams: usize,
    /// Most sensors in one room.
    pub max_sensors_per_room: usize,
    /// Where the viewer's static files are.
    pub web_dir: PathBuf,
    /// Origins allowed to open WebSockets besides the server's own.
    pub allowed_origins: Vec<String>,
    /// How long a live ticket stays valid.
    pub ticket_ttl: Duration,
}

impl Config {
    /// Defaults for everything but the database and the token.
    pub fn new(database_url: impl Into<String>, admin_token: impl Into<String>) -> Config {
        Config {
            database_url: database_url.into(),
            admin_token: admin_token.into(),
            max_body_bytes: 16 * 1024 * 1024,
            max_scans_per_batch: 400,
            max_beams: 10_000,
            max_sensors_per_room: 64,
            web_dir: PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../web")),
            allowed_origins: Vec::new(),
            ticket_ttl: Duration::from_secs(60),
        }
    }
}
