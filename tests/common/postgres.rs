//! One real PostgreSQL per test binary run, a database of its own per test.
//!
//! `LIDARSPACE_TEST_POSTGRES` (a URL whose user may create databases) names a running
//! server, as `.ci/run` may provide. Otherwise the first test that asks starts one:
//! `initdb` into a temporary directory and `pg_ctl start` on a free local port (as the
//! `postgres` user when the tests run as root, since PostgreSQL refuses root). A
//! watcher process stops it and removes the directory once this process is gone,
//! however it ends.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU32, Ordering};

/// Where Debian's `postgresql` puts the server binaries (PostgreSQL 15 on this machine).
fn bin(name: &str) -> PathBuf {
    if let Ok(dir) = std::env::var("LIDARSPACE_TEST_PG_BIN") {
        return PathBuf::from(dir).join(name);
    }
    let mut versions: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.path()).collect())
        .unwrap_or_default();
    versions.sort();
    match versions.last() {
        Some(dir) => dir.join("bin").join(name),
        None => PathBuf::from(name),
    }
}

/// The server's base URL (no database), e.g. `postgres://postgres@127.0.0.1:5433`.
struct Cluster {
    base: String,
}

static CLUSTER: OnceLock<Cluster> = OnceLock::new();
static NEXT_DB: AtomicU32 = AtomicU32::new(0);

fn is_root() -> bool {
    static ROOT: OnceLock<bool> = OnceLock::new();
    *ROOT.get_or_init(|| {
        Command::new("id")
            .arg("-u")
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
            .unwrap_or(false)
    })
}

/// Runs `args` as the user PostgreSQL runs as (postgres when we are root).
fn as_pg_user(args: &[String]) -> Command {
    if is_root() {
        let mut c = Command::new("runuser");
        c.args(["-u", "postgres", "--"]).args(args);
        c
    } else {
        let mut c = Command::new(&args[0]);
        c.args(&args[1..]);
        c
    }
}

fn run(mut c: Command, what: &str) -> String {
    let out = c.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

fn start_cluster() -> Cluster {
    if let Ok(url) = std::env::var("LIDARSPACE_TEST_POSTGRES") {
        return Cluster {
            base: url.trim_end_matches('/').to_string(),
        };
    }
    // A directory the server's user owns.
    let dir = run(
        as_pg_user(&[
            "mktemp".into(),
            "-d".into(),
            "/tmp/lidarspace-pg.XXXXXX".into(),
        ]),
        "mktemp",
    );
    let data = format!("{dir}/data");
    run(
        as_pg_user(&[
            bin("initdb").display().to_string(),
            "-D".into(),
            data.clone(),
            "-U".into(),
            "postgres".into(),
            "--auth=trust".into(),
            "--no-sync".into(),
        ]),
        "initdb",
    );
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let options = format!(
        "-c listen_addresses=127.0.0.1 -c port={port} -c unix_socket_directories={dir} \
         -c max_connections=400 -c shared_buffers=64MB"
    );
    run(
        as_pg_user(&[
            bin("pg_ctl").display().to_string(),
            "-D".into(),
            data.clone(),
            "-o".into(),
            options,
            "-l".into(),
            format!("{dir}/log"),
            "-w".into(),
            "start".into(),
        ]),
        "pg_ctl start",
    );
    // Stops the server once this process has gone (the test harness runs no teardown).
    // It runs as this process's user (so that it may signal it), the stop as the server's.
    let script = format!(
        "while kill -0 {pid} 2>/dev/null; do sleep 1; done; \
         {as_pg}{pg_ctl} -D {data} -m immediate stop >/dev/null 2>&1; rm -rf {dir}",
        pid = std::process::id(),
        as_pg = if is_root() {
            "runuser -u postgres -- "
        } else {
            ""
        },
        pg_ctl = bin("pg_ctl").display(),
    );
    let mut watcher = Command::new("setsid")
        .args(["sh", "-c", &script])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the PostgreSQL watcher starts");
    // It outlives this process; the thread only reaps it should it end first.
    std::thread::spawn(move || watcher.wait());
    Cluster {
        base: format!("postgres://postgres@127.0.0.1:{port}"),
    }
}

/// A new, empty database on the test run's PostgreSQL; its URL.
pub fn fresh_database() -> String {
    let cluster = CLUSTER.get_or_init(start_cluster);
    let name = format!(
        "lidarspace_test_{}_{}",
        std::process::id(),
        NEXT_DB.fetch_add(1, Ordering::Relaxed)
    );
    let mut psql = Command::new("psql");
    psql.args([
        "-v",
        "ON_ERROR_STOP=1",
        "-q",
        "-d",
        &format!("{}/postgres", cluster.base),
        "-c",
        &format!("CREATE DATABASE {name}"),
    ]);
    run(psql, "creating a test database");
    format!("{}/{name}", cluster.base)
}
