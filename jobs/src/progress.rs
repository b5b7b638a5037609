//! Progress on a terminal is a bar; in a batch log it is a line every few
//! seconds. Both read the same counters, updated lock-free by the workers.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

pub(crate) struct Progress {
    kind: String,
    total: u64,
    done: AtomicU64,
    failed: AtomicU64,
    rows: AtomicU64,
    items: AtomicU64,
    start: Instant,
    bar: Option<ProgressBar>,
    last_log: Mutex<Instant>,
    log_every: Duration,
}

impl Progress {
    pub fn new(kind: &str, total: u64, show_bar: bool) -> Self {
        let bar = (show_bar && std::io::stderr().is_terminal()).then(|| {
            let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            bar.set_style(
                ProgressStyle::with_template(
                    "{prefix} [{bar:30}] {pos}/{len} units {msg} {elapsed_precise} eta {eta}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            bar.set_prefix(kind.to_string());
            bar
        });
        Progress {
            kind: kind.to_string(),
            total,
            done: AtomicU64::new(0),
            failed: AtomicU64::new(0),
            rows: AtomicU64::new(0),
            items: AtomicU64::new(0),
            start: Instant::now(),
            bar,
            last_log: Mutex::new(Instant::now()),
            log_every: Duration::from_secs(10),
        }
    }

    pub fn add_items(&self, n: u64) {
        self.items.fetch_add(n, Ordering::Relaxed);
    }

    pub fn unit_finished(&self, ok: bool, rows: u64) {
        if ok {
            self.done.fetch_add(1, Ordering::Relaxed);
        } else {
            self.failed.fetch_add(1, Ordering::Relaxed);
        }
        self.rows.fetch_add(rows, Ordering::Relaxed);
        let msg = self.message();
        if let Some(bar) = &self.bar {
            bar.set_message(msg);
            bar.inc(1);
        } else {
            let mut last = self.last_log.lock().expect("progress lock");
            if last.elapsed() >= self.log_every {
                *last = Instant::now();
                let n = self.done.load(Ordering::Relaxed) + self.failed.load(Ordering::Relaxed);
                tracing::info!("{}: {n}/{} units, {msg}", self.kind, self.total);
            }
        }
    }

    fn message(&self) -> String {
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let items = self.items.load(Ordering::Relaxed);
        format!(
            "failed {}, rows {}, {:.0} items/s",
            self.failed.load(Ordering::Relaxed),
            self.rows.load(Ordering::Relaxed),
            items as f64 / secs
        )
    }

    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
