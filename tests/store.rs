//! The store's two backends side by side (the queries themselves run in the API,
//! crash, zones, webhooks, history and replay tests on both).

use std::collections::BTreeMap;
use std::path::Path;

/// Version → name of every migration in `dir` (`<version>_<name>.sql`).
fn migrations(dir: &Path) -> BTreeMap<String, String> {
    std::fs::read_dir(dir)
        .expect("the migrations directory")
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_file())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let stem = name.strip_suffix(".sql")?;
            let (version, what) = stem.split_once('_')?;
            Some((version.to_string(), what.to_string()))
        })
        .collect()
}

#[test]
fn postgres_migrations_keep_in_step_with_sqlite() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../migrations");
    let sqlite = migrations(&root);
    let postgres = migrations(&root.join("postgres"));
    assert!(sqlite.len() >= 16, "{sqlite:?}");
    assert_eq!(
        sqlite, postgres,
        "every SQLite migration needs its PostgreSQL twin (same version and name) in migrations/postgres"
    );
}
