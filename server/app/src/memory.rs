//! Handing freed heap back to the system. glibc's malloc keeps pages freed in
//! the middle of its arenas for good; a moment's peak (a restart's restore and
//! rebuild, a retention pass over a large journal) would otherwise stay in the
//! server's RSS until it exits. The longrun bench's restarted server had 53 MB
//! anonymous memory where one never restarted had 15 MB; trimmed, both had 14 MB.
//! A restarted worker trims once it has caught up, and [`spawn_trim`] every minute.

use std::time::Duration;

/// Between two trims: short enough that a peak does not linger, long enough that
/// the trim (a walk over the arenas) and the pages the heap faults in again after
/// it are rare.
pub const TRIM_EVERY: Duration = Duration::from_secs(60);

/// Returns the free pages of every malloc arena to the system (glibc only; other
/// allocators give memory back by themselves or not at all).
pub fn release_freed_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn malloc_trim(pad: usize) -> std::ffi::c_int;
        }
        // SAFETY: malloc_trim takes no pointers and only returns glibc's own free
        // memory to the system; it is safe to call from any thread at any time.
        unsafe {
            malloc_trim(0);
        }
    }
}

/// Trims every [`TRIM_EVERY`], for as long as the runtime runs.
pub fn spawn_trim() -> tokio::task::JoinHandle<()> {
    tokio::spawn(async {
        let mut tick = tokio::time::interval(TRIM_EVERY);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            // The trim walks every arena: off the async threads, so no request waits on it.
            let _ = tokio::task::spawn_blocking(release_freed_heap).await;
        }
    })
}
