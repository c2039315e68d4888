//! Every database query of the service, one submodule per resource, each handing
//! out typed values (`Settings`, `Vec<f32>`, [`lidarspace_model::MapSnapshot`],
//! [`lidarspace_model::SessionState`]): blobs and JSON columns are encoded and decoded
//! here and nowhere else.
//!
//! Handlers and workers call [`Store`] methods and never write SQL. Two backends,
//! chosen by the database URL: an embedded SQLite file (the default) and PostgreSQL.
//! Each query is written once with `$1`-style parameters and compiled for both drivers
//! ([`on_pool!`]); the fragments the dialects spell differently come from [`Dialect`];
//! the journal writer has a group commit per backend ([`journal`], `journal_pg`).
//! Both schemas have the same migration versions (`migrations/`, `migrations/postgres/`).
//! Rooms share no rows, so they could be spread over several servers. Where the
//! store sits in the data flow: the README's Architecture section.
//! Dynamic SQL here is only ever built from constant fragments, never from input
//! (the only use of `sqlx::AssertSqlSafe`).

/// Runs `$body` with `$pool` bound to the backend's pool. The body is written once
/// and compiled for each driver, so one query text (`$1`-style parameters, which
/// both accept) serves both; where the dialects differ, [`Dialect`] gives the fragment.
macro_rules! on_pool {
    ($store:expr, |$pool:ident| $body:expr) => {
        match &$store.backend {
            $crate::store::Backend::Sqlite { pool: $pool, .. } => $body,
            $crate::store::Backend::Postgres { pool: $pool } => $body,
        }
    };
}

pub mod calibrations;
pub mod checkpoints;
pub mod events;
pub mod journal;
mod journal_pg;
pub mod leases;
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

use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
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
    /// Scans for a session that is closed or closing (checked under its row lock).
    #[error("session `{0}` is closed")]
    SessionClosed(String),
    /// This server no longer holds the session's lease: another runs its worker.
    #[error("the lease of session `{0}` is held by another server")]
    LeaseLost(String),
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

/// The database of one server: an embedded SQLite file (the default), or a
/// PostgreSQL database that several servers can share.
#[derive(Clone)]
pub struct Store {
    backend: Backend,
    /// This process's id among the servers that may share the database (random per
    /// start): the owner named in the leases it holds (`leases`).
    instance_id: std::sync::Arc<str>,
}

#[derive(Clone)]
enum Backend {
    Sqlite {
        pool: SqlitePool,
        /// The database file (or sqlx's shared in-memory name), for the journal writer's connection.
        filename: PathBuf,
    },
    Postgres {
        pool: PgPool,
    },
}

/// The few SQL fragments the two dialects spell differently, by pool.
pub(crate) trait Dialect {
    type Db: sqlx::Database;
    /// The larger of two values (SQLite's scalar `MAX(a, b)`).
    fn greatest(&self) -> &'static str;
    /// `session_id` such that the planner uses no index for it (SQLite's unary `+`),
    /// where walking another index is cheaper.
    fn session_id_unindexed(&self) -> &'static str;
    /// `LIMIT` with no bound, before an `OFFSET`.
    fn no_limit(&self) -> &'static str;
    /// The next session's number (PostgreSQL: a sequence, since several servers may
    /// open sessions at once; SQLite's one writer may take the largest plus one).
    fn next_session_number(&self) -> &'static str;
    /// The number at `key` of the JSON text in `column`.
    fn json_number(&self, column: &str, key: &str) -> String;
    /// `expr` truncated towards zero to a 64-bit integer (PostgreSQL's cast rounds).
    fn truncated(&self, expr: &str) -> String;
    /// A read-then-write transaction: SQLite takes the write lock at once (a deferred
    /// one fails with SQLITE_BUSY when the journal writer commits in between).
    async fn begin_writing(&self) -> Result<sqlx::Transaction<'static, Self::Db>, sqlx::Error>;
}

impl Dialect for SqlitePool {
    type Db = sqlx::Sqlite;
    fn greatest(&self) -> &'static str {
        "MAX"
    }
    fn session_id_unindexed(&self) -> &'static str {
        "+session_id"
    }
    fn no_limit(&self) -> &'static str {
        "LIMIT -1"
    }
    fn next_session_number(&self) -> &'static str {
        "(SELECT COALESCE(MAX(seq), 0) + 1 FROM sessions)"
    }
    fn json_number(&self, column: &str, key: &str) -> String {
        format!("json_extract({column}, '$.{key}')")
    }
    fn truncated(&self, expr: &str) -> String {
        format!("CAST({expr} AS INTEGER)")
    }
    async fn begin_writing(&self) -> Result<sqlx::Transaction<'static, sqlx::Sqlite>, sqlx::Error> {
        self.begin_with("BEGIN IMMEDIATE").await
    }
}

impl Dialect for PgPool {
    type Db = sqlx::Postgres;
    fn greatest(&self) -> &'static str {
        "GREATEST"
    }
    fn session_id_unindexed(&self) -> &'static str {
        "session_id"
    }
    fn no_limit(&self) -> &'static str {
        "LIMIT ALL"
    }
    fn next_session_number(&self) -> &'static str {
        "nextval('session_numbers')"
    }
    fn json_number(&self, column: &str, key: &str) -> String {
        format!("CAST({column}::jsonb ->> '{key}' AS DOUBLE PRECISION)")
    }
    fn truncated(&self, expr: &str) -> String {
        format!("CAST(TRUNC({expr}) AS BIGINT)")
    }
    async fn begin_writing(
        &self,
    ) -> Result<sqlx::Transaction<'static, sqlx::Postgres>, sqlx::Error> {
        self.begin().await
    }
}

/// A value both drivers decode (column types of the two schemas agree).
pub(crate) trait Column:
    for<'r> sqlx::Decode<'r, sqlx::Sqlite>
    + sqlx::Type<sqlx::Sqlite>
    + for<'r> sqlx::Decode<'r, sqlx::Postgres>
    + sqlx::Type<sqlx::Postgres>
{
}
impl<T> Column for T where
    T: for<'r> sqlx::Decode<'r, sqlx::Sqlite>
        + sqlx::Type<sqlx::Sqlite>
        + for<'r> sqlx::Decode<'r, sqlx::Postgres>
        + sqlx::Type<sqlx::Postgres>
{
}

/// A value both drivers bind.
pub(crate) trait Param:
    for<'q> sqlx::Encode<'q, sqlx::Sqlite>
    + sqlx::Type<sqlx::Sqlite>
    + for<'q> sqlx::Encode<'q, sqlx::Postgres>
    + sqlx::Type<sqlx::Postgres>
    + Send
{
}
impl<T> Param for T where
    T: for<'q> sqlx::Encode<'q, sqlx::Sqlite>
        + sqlx::Type<sqlx::Sqlite>
        + for<'q> sqlx::Encode<'q, sqlx::Postgres>
        + sqlx::Type<sqlx::Postgres>
        + Send
{
}

/// A row of either driver, read by column index, for the helpers that turn rows into values.
pub(crate) trait StoreRow {
    fn col<T: Column>(&self, index: usize) -> StoreResult<T>;
}

impl StoreRow for sqlx::sqlite::SqliteRow {
    fn col<T: Column>(&self, index: usize) -> StoreResult<T> {
        Ok(self.try_get(index)?)
    }
}

impl StoreRow for sqlx::postgres::PgRow {
    fn col<T: Column>(&self, index: usize) -> StoreResult<T> {
        Ok(self.try_get(index)?)
    }
}

/// Whether a database URL names PostgreSQL (anything else is SQLite's).
pub fn is_postgres_url(url: &str) -> bool {
    url.starts_with("postgres://") || url.starts_with("postgresql://")
}

impl Store {
    /// Opens (creating when missing) and migrates the database at `url`: PostgreSQL
    /// for `postgres://` URLs (the database must exist), SQLite otherwise.
    pub async fn open(url: &str) -> StoreResult<Store> {
        if is_postgres_url(url) {
            return Self::open_postgres(url).await;
        }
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
        Ok(Store {
            backend: Backend::Sqlite { pool, filename },
            instance_id: new_instance_id(),
        })
    }

    async fn open_postgres(url: &str) -> StoreResult<Store> {
        let instance_id = new_instance_id();
        // Its connections name the instance, so that the others see in
        // `pg_stat_activity` whether it is still there (`leases`).
        let options = PgConnectOptions::from_str(url)?.application_name(&instance_id);
        let pool = PgPoolOptions::new()
            // Kept open: a PostgreSQL connection costs a backend process, which a
            // restarted server's first requests would otherwise wait for.
            .min_connections(4)
            .max_connections(16)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(options)
            .await?;
        // Several servers may start at once: the migrator serialises them with an advisory lock.
        sqlx::migrate!("../../migrations/postgres")
            .run(&pool)
            .await?;
        Ok(Store {
            backend: Backend::Postgres { pool },
            instance_id,
        })
    }

    /// The PostgreSQL pool, when that is the backend (the journal writer's).
    fn postgres_pool(&self) -> Option<&PgPool> {
        match &self.backend {
            Backend::Postgres { pool } => Some(pool),
            Backend::Sqlite { .. } => None,
        }
    }

    /// The SQLite file's name (None on PostgreSQL), for the journal writer's connection.
    fn filename(&self) -> Option<&Path> {
        match &self.backend {
            Backend::Sqlite { filename, .. } => Some(filename),
            Backend::Postgres { .. } => None,
        }
    }

    /// Whether other servers may share this database (PostgreSQL): then each open
    /// session's worker runs under a lease (`leases`) and ingest checks the session
    /// row; a SQLite file belongs to this server alone.
    pub fn is_shared(&self) -> bool {
        matches!(self.backend, Backend::Postgres { .. })
    }

    /// This process's instance id (see the field).
    pub fn instance_id(&self) -> &str {
        &self.instance_id
    }

    /// Which backend this is, for logs and metrics: `sqlite` or `postgres`.
    pub fn backend_name(&self) -> &'static str {
        match &self.backend {
            Backend::Sqlite { .. } => "sqlite",
            Backend::Postgres { .. } => "postgres",
        }
    }

    /// The SQLite database file on disk; None for an in-memory database or PostgreSQL.
    pub fn database_file(&self) -> Option<PathBuf> {
        let filename = self.filename()?;
        let name = filename.to_string_lossy();
        (!name.is_empty() && !name.starts_with("file:") && !name.contains(":memory:"))
            .then(|| filename.to_path_buf())
    }

    pub async fn ping(&self) -> StoreResult<()> {
        on_pool!(self, |pool| {
            sqlx::query("SELECT 1").execute(pool).await?;
        });
        Ok(())
    }

    /// SQLite's `PRAGMA integrity_check` (`ok` when sound); PostgreSQL checks its own
    /// pages (checksums), so there it is `ok` once the database answers.
    pub async fn integrity_check(&self) -> StoreResult<String> {
        match &self.backend {
            Backend::Sqlite { pool, .. } => {
                let row = sqlx::query("PRAGMA integrity_check")
                    .fetch_one(pool)
                    .await?;
                Ok(row.try_get::<String, _>(0)?)
            }
            Backend::Postgres { pool } => {
                sqlx::query("SELECT 1").execute(pool).await?;
                Ok("ok".into())
            }
        }
    }
}

/// A new instance id: `srv_`, the host name's first part (at most 40 characters) and 8
/// hex digits, so that logs and the leases table say which machine holds what; within
/// PostgreSQL's 63 characters of `application_name`.
fn new_instance_id() -> std::sync::Arc<str> {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .and_then(|h| h.trim().split('.').next().map(str::to_string))
        .filter(|h| !h.is_empty() && h.chars().all(|c| c.is_ascii_alphanumeric() || c == '-'))
        .map(|h| h.chars().take(40).collect::<String>())
        .unwrap_or_else(|| "host".into());
    let suffix =
        crate::ids::random_hex(4).unwrap_or_else(|_| format!("{:08x}", std::process::id()));
    format!("srv_{host}_{suffix}").into()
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
