//! The saved fuzz corpus of the app's decoders (`fuzz/corpus/<target>/`), run through the
//! same functions the fuzz targets run, on stable Rust. Every target in `fuzz/fuzz_targets/`
//! must have its corpus run here or in `server/core/tests/fuzz_corpus.rs`.
//!
//! Memory limit: a counting allocator measures what each input allocates at its peak,
//! which must stay within 3 × the input plus 2 MiB (a request's memory is bounded by its
//! body, issue #17).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::{Path, PathBuf};

/// Counts this thread's live and peak allocated bytes.
struct Counting;

thread_local! {
    static LIVE: Cell<usize> = const { Cell::new(0) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded to the system allocator unchanged; the counters are
// const-initialised thread-locals, which never allocate.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = LIVE.try_with(|live| {
            live.set(live.get() + layout.size());
            let _ = PEAK.try_with(|peak| peak.set(peak.get().max(live.get())));
        });
        // SAFETY: forwarded as is.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        let _ = LIVE.try_with(|live| live.set(live.get().saturating_sub(layout.size())));
        // SAFETY: forwarded as is.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Bytes `f` allocated at its peak above what was live before it.
fn peak_allocation(f: impl FnOnce()) -> usize {
    let before = LIVE.with(Cell::get);
    PEAK.with(|peak| peak.set(before));
    f();
    PEAK.with(Cell::get).saturating_sub(before)
}

/// A fuzz target's body.
type Target = fn(&[u8]);

/// The app's targets; the core's are listed in `CORE_TARGETS` and run by the core's test.
const APP_TARGETS: &[(&str, Target)] = &[
    ("scan_json", lidarspace::api::decode::fuzz_scan_json),
    ("scan_binary", lidarspace::api::decode::fuzz_scan_binary),
    ("scan_pose", lidarspace::api::decode::fuzz_scan_pose),
    ("room_body", lidarspace::api::rooms::fuzz_room_body),
    ("sensor_body", lidarspace::api::rooms::fuzz_sensor_body),
    ("settings_body", lidarspace::api::rooms::fuzz_settings_body),
    (
        "calibration_body",
        lidarspace::api::calibrations::fuzz_calibration_body,
    ),
    ("token_body", lidarspace::api::tokens::fuzz_token_body),
    ("ticket_body", lidarspace::api::live::fuzz_ticket_body),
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
            let mut outcome = Ok(());
            let peak = peak_allocation(|| outcome = std::panic::catch_unwind(|| body(&data)));
            if outcome.is_err() {
                panic!("{target}: {} fails", file.display());
            }
            let limit = 3 * data.len() + 2 * 1024 * 1024;
            assert!(
                peak <= limit,
                "{target}: {} allocated {peak} bytes for {} bytes of input",
                file.display(),
                data.len()
            );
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
