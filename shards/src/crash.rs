//! Named crash points for fault-injection tests.
//!
//! A SIGKILL at a random moment rarely lands inside the few microseconds
//! between writing a temporary file and renaming it, yet that is exactly
//! where a torn dataset would come from. Each step of a publish therefore
//! passes a named point; with `PIPELINE_CRASH_AT=<point>:<n>` set, the
//! process aborts (no destructors, no flushing, like a kill) the n-th time
//! it reaches that point. `PIPELINE_CRASH_TRACE=1` prints every point
//! reached to stderr, so a harness can count them and choose where to
//! crash. Without either variable a point costs one relaxed atomic load.

use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::Mutex;

/// The points, in the order a publish passes them.
pub const POINTS: &[&str] = &[
    // A shard file's row group was flushed to its `.tmp` file.
    "shard.row_group",
    // A shard `.tmp` is complete and synced, not yet renamed.
    "shard.before_publish",
    // A small file (manifest, marker, stats) `.tmp` is written, not renamed.
    "atomic.before_rename",
    // It was renamed, the directory not yet synced.
    "atomic.after_rename",
    // A training checkpoint folder `step-N.tmp/` is complete, not renamed.
    "checkpoint.before_publish",
];

static MODE: AtomicU8 = AtomicU8::new(0); // 0 unknown, 1 off, 2 on
static HITS: Mutex<Vec<(String, u64)>> = Mutex::new(Vec::new());
static SERIAL: AtomicU64 = AtomicU64::new(0);

fn enabled() -> bool {
    match MODE.load(Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => {
            let on = std::env::var_os("PIPELINE_CRASH_AT").is_some()
                || std::env::var_os("PIPELINE_CRASH_TRACE").is_some();
            MODE.store(if on { 2 } else { 1 }, Ordering::Relaxed);
            on
        }
    }
}

/// Pass the named point (see [`POINTS`]).
pub fn point(name: &str) {
    if !enabled() {
        return;
    }
    let n = {
        let mut hits = HITS
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        match hits.iter_mut().find(|(p, _)| p == name) {
            Some((_, c)) => {
                *c += 1;
                *c
            }
            None => {
                hits.push((name.to_string(), 1));
                1
            }
        }
    };
    if std::env::var_os("PIPELINE_CRASH_TRACE").is_some() {
        let serial = SERIAL.fetch_add(1, Ordering::Relaxed);
        eprintln!("crash-point {name} {n} (#{serial})");
    }
    if let Ok(spec) = std::env::var("PIPELINE_CRASH_AT") {
        if let Some((p, k)) = spec.rsplit_once(':') {
            if p == name && k.parse::<u64>().ok() == Some(n) {
                eprintln!("crash-point {name} {n}: aborting (PIPELINE_CRASH_AT)");
                std::process::abort();
            }
        }
    }
}
