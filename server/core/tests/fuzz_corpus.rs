//! The saved fuzz corpus of the core's targets (`fuzz/corpus/<target>/`), run through the
//! same functions the fuzz targets run, on stable Rust: every crash the fuzzer once found
//! stays fixed.

use std::path::PathBuf;

use lidarspace_core::fuzzing;

fn run_corpus(target: &str, body: fn(&[u8])) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/corpus")
        .join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.expect("a directory entry").path())
        .collect();
    files.sort();
    assert!(
        files.len() >= 3,
        "{target}: only {} corpus files",
        files.len()
    );
    for file in &files {
        let data = std::fs::read(file).expect("readable");
        let name = file.display().to_string();
        if std::panic::catch_unwind(|| body(&data)).is_err() {
            panic!("{target}: {name} fails");
        }
    }
    println!("{target}: {} inputs", files.len());
}

#[test]
fn carmen_parse_corpus() {
    run_corpus("carmen_parse", fuzzing::carmen_parse);
}

#[test]
fn pipeline_geometry_corpus() {
    run_corpus("pipeline_geometry", fuzzing::pipeline_geometry);
}
