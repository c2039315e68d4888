//! Every database query of the service, one submodule per resource, each handing
//! out typed values (`Settings`, `Vec<f32>`, [`lidarspace_model::MapSnapshot`],
//! [`lidarspace_model::SessionState`]): blobs and JSON columns are encoded and decoded
//! here and nowhere else.
//!
//! Handlers and workers call [`Store`] methods and never write SQL, so a
//! PostgreSQL backend can take this module's place without touching them.
//! Rooms share no rows, so they could be spread over several servers. Where the
//! store sits in the data flow: the README's Architecture section.
//! Dynamic SQL here is only ever built from constant fragments, never from input
//! (the only use of `sqlx::AssertSqlSafe`).

pub mod calibrations;
pub mod checkpoints;
pub mod events;
pub mod journal;
pub mod maps;
pub mod results;
pub mod rooms;
pub mod scans;
pub mod sensor_bumps;
pub mod sensors;
pub mod sessions;
pub mod tokens;
pub mod webhooks;
pub mod zones;

pub use checkpoints::Checkpoint;
pub use events::{EventCursor, EventQuery, Occupancy, StatsBucket};
pub use results::{ResultsCommit, TrackCursor, TrackPointRow, TrackQuery, TrackRow, TrackScope};
pub use scans::{AppendRequest, JournalRow, JournalScan, RecordedScan};
pub use sessions::SessionRow;
pub use tokens::TokenRow;

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Row, SqlitePool};

pub type StoreResult<T> = Result<T, StoreError>;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    #[error("database: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("starting the journal writer: {0}")]
    Thread(std::io::Error),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
}

impl StoreError {
    /// Whether the failure is the disk or the database being unavailable
    /// (full, locked, read-only), which clients should retry later.
    pub fn is_unavailable(&self) -> bool {
        match self {
            StoreError::Database(sqlx::Error::Database(e)) => {
                let msg = e.message().to_ascii_lowercase();
                msg.contains("full")
                    || msg.contains("locked")
                    || msg.contains("busy")
                    || msg.contains("readonly")
                    || msg.contains("disk i/o")
            }
            StoreError::Database(sqlx::Error::PoolTimedOut | sqlx::Error::Io(_)) => true,
            StoreError::Sqlite(rusqlite::Error::SqliteFailure(e, _)) => matches!(
                e.code,
                rusqlite::ErrorCode::DiskFull
                    | rusqlite::ErrorCode::DatabaseBusy
                    | rusqlite::ErrorCode::DatabaseLocked
                    | rusqlite::ErrorCode::ReadOnly
                    | rusqlite::ErrorCode::SystemIoFailure
                    | rusqlite::ErrorCode::CannotOpen
            ),
            _ => false,
        }
    }
}

/// Page size of a new database. A journal row is about 1.1 kB (a 1081-beam scan in
/// the codec): 4 KiB pages hold three and leave a quarter of each page empty (about
/// 300 B a scan); 16 KiB pages hold about fifteen and leave some 35 B a scan.
const PAGE_BYTES: u32 = 16 * 1024;

pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string()
}

/// The SQLite database of one server.
#[derive(Clone)]
pub struct Store {
    pool: SqlitePool,
    /// The database file (or sqlx's shared in-memory name), for the journal writer's connection.
    filename: PathBuf,
}

impl Store {
    /// Opens (creating when missing) and migrates the database at `url`.
    pub async fn open(url: &str) -> StoreResult<Store> {
        let options = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            // Takes effect for a new database only (an existing one in WAL mode keeps its own).
            .page_size(PAGE_BYTES)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a committed transaction survives power loss, which a 202 promises.
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(Duration::from_secs(5))
            .foreign_keys(true);
        let filename = options.get_filename().to_path_buf();
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(options)
            .await?;
        sqlx::migrate!("../../migrations").run(&pool).await?;
        Ok(Store { pool, filename })
    }

    fn filename(&self) -> &Path {
        &self.filename
    }

    /// The database file on disk; None for an in-memory database.
    pub fn database_file(&self) -> Option<PathBuf> {
        let name = self.filename.to_string_lossy();
        (!name.is_empty() && !name.starts_with("file:") && !name.contains(":memory:"))
            .then(|| self.filename.clone())
    }

    pub async fn ping(&self) -> StoreResult<()> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    pub async fn integrity_check(&self) -> StoreResult<String> {
        let row = sqlx::query("PRAGMA integrity_check")
            .fetch_one(&self.pool)
            .await?;
        Ok(row.try_get::<String, _>(0)?)
    }
}

/// Encodes ranges as little-endian f32 (NaN = no return), the journal's compact form.
fn encode_f32s(values: impl IntoIterator<Item = f32>) -> Vec<u8> {
    values.into_iter().flat_map(f32::to_le_bytes).collect()
}

/// Decodes little-endian f32s; None when the length is not a multiple of 4.
fn decode_f32s(bytes: &[u8]) -> Option<Vec<f32>> {
    bytes.len().is_multiple_of(4).then(|| {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    })
}
