//! The saved fuzz corpus of the app's decoders (`fuzz/corpus/<target>/`), run through the
//! same functions the fuzz targets run, on stable Rust. Every target in `fuzz/fuzz_targets/`
//! must have its corpus run here or in `server/core/tests/fuzz_corpus.rs`.

use std::path::{Path, PathBuf};

/// A fuzz target's body.
type Target = fn(&[u8]);

/// The app's targets; the core's are listed in `CORE_TARGETS` and run by the core's test.
const APP_TARGETS: &[(&str, Target)] = &[
    ("scan_json", lidarspace::api::decode::fuzz_scan_json),
    ("scan_binary", lidarspace::api::decode::fuzz_scan_binary),
    ("scip_decode", lidarspace_gateway::scip::fuzz_scip_decode),
    ("cola_decode", lidarspace_gateway::cola::fuzz_cola_decode),
];
const CORE_TARGETS: &[&str] = &["carmen_parse", "pipeline_geometry"];

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz")
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.expect("a directory entry").path())
        .collect();
    files.sort();
    files
}

#[test]
fn app_decoder_corpus() {
    for (target, body) in APP_TARGETS {
        let corpus = files(&fuzz_dir().join("corpus").join(target));
        assert!(
            corpus.len() >= 3,
            "{target}: only {} corpus files",
            corpus.len()
        );
        for file in &corpus {
            let data = std::fs::read(file).expect("readable");
            if std::panic::catch_unwind(|| body(&data)).is_err() {
                panic!("{target}: {} fails", file.display());
            }
        }
        println!("{target}: {} inputs", corpus.len());
    }
}

#[test]
fn every_fuzz_target_has_a_corpus_that_runs_as_a_test() {
    for file in files(&fuzz_dir().join("fuzz_targets")) {
        let name = file
            .file_stem()
            .and_then(|s| s.to_str())
            .expect("a target name");
        assert!(
            APP_TARGETS.iter().any(|(t, _)| *t == name) || CORE_TARGETS.contains(&name),
            "fuzz target {name} has no corpus test: add it to APP_TARGETS or to the core's test"
        );
        assert!(
            fuzz_dir().join("corpus").join(name).is_dir(),
            "fuzz target {name} has no corpus"
        );
    }
}
