//! The run loop: reconcile the job folder with the current config and plan,
//! run what is missing, commit when everything is accounted for.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use crate::progress::Progress;
use crate::state::{JobDir, JobFile, PlanFile};
use crate::{
    config_diff, config_hash, ErrorRecord, Executor, Job, JobError, JobReport, UnitContext,
    UnitFailure, UnitRecord, UnitSpec,
};

#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Stop scheduling new units once more than this many have failed, and
    /// do not commit. `None`: no limit (commit the good units, report the bad).
    pub max_failures: Option<usize>,
    /// Discard earlier progress and outputs when the config or plan changed.
    pub force: bool,
    /// Draw a progress bar when stderr is a terminal.
    pub progress: bool,
    /// Sleep before each unit. A fault-injection aid for crash tests (set
    /// from `PIPELINE_UNIT_DELAY_MS`); zero in normal use.
    pub unit_delay: Duration,
    /// Tool name and version recorded in job.json.
    pub tool: String,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            max_failures: None,
            force: false,
            progress: true,
            unit_delay: Duration::ZERO,
            tool: String::new(),
        }
    }
}

fn plan_difference(old: &[UnitSpec], new: &[UnitSpec]) -> Option<String> {
    if old.len() != new.len() {
        return Some(format!(
            "{} units planned before, {} now",
            old.len(),
            new.len()
        ));
    }
    old.iter()
        .zip(new)
        .find(|(a, b)| a != b)
        .map(|(a, b)| format!("unit {} was {:?}, is now {:?}", a.id, a.label, b.label))
}

/// A marker counts only if it was made under the current config and every
/// file it lists is still there with the recorded size.
fn marker_valid(job: &dyn Job, rec: &UnitRecord, hash: &str) -> bool {
    if rec.config_hash != hash {
        return false;
    }
    let root = job.output_root();
    rec.output.files.iter().all(|f| {
        std::fs::metadata(root.join(&f.path))
            .map(|m| m.len() == f.bytes)
            .unwrap_or(false)
    })
}

/// Run `job` with its state in `job_dir`.
pub fn run(
    job: &dyn Job,
    job_dir: &Path,
    executor: &dyn Executor,
    opts: &RunOptions,
) -> Result<JobReport, JobError> {
    let start = Instant::now();
    let jd = JobDir::create(job_dir)?;
    let config = job.config();
    let hash = config_hash(&config);

    if let Some(prev) = jd.read_job()? {
        if prev.config_hash != hash || prev.kind != job.kind() {
            if !opts.force {
                let mut changes = config_diff(&prev.config, &config);
                if prev.kind != job.kind() {
                    changes.insert(0, format!("job kind: {} -> {}", prev.kind, job.kind()));
                }
                return Err(JobError::ConfigChanged {
                    dir: job_dir.to_path_buf(),
                    changes: changes.join("; "),
                });
            }
            tracing::warn!(
                "{}: config changed, --force: discarding earlier progress",
                job.kind()
            );
            jd.reset()?;
            job.clear_outputs()?;
        }
    }
    let units = job.plan()?;
    if let Some(prev) = jd.read_plan()? {
        if prev.config_hash == hash {
            if let Some(reason) = plan_difference(&prev.units, &units) {
                if !opts.force {
                    return Err(JobError::PlanChanged {
                        dir: job_dir.to_path_buf(),
                        reason,
                    });
                }
                tracing::warn!("{}: inputs changed, --force: starting over", job.kind());
                jd.reset()?;
                job.clear_outputs()?;
            }
        }
    }
    jd.write_job(&JobFile {
        kind: job.kind().to_string(),
        config_hash: hash.clone(),
        tool: opts.tool.clone(),
        config: config.clone(),
    })?;
    jd.write_plan(&PlanFile {
        kind: job.kind().to_string(),
        config_hash: hash.clone(),
        units: units.clone(),
    })?;

    let mut pending: Vec<&UnitSpec> = Vec::new();
    let mut skipped = 0usize;
    for u in &units {
        match jd.read_done(u.id)? {
            Some(rec) if marker_valid(job, &rec, &hash) => skipped += 1,
            Some(_) => {
                tracing::warn!("{}: unit {} marker is stale; redoing it", job.kind(), u.id);
                jd.remove_done(u.id)?;
                pending.push(u);
            }
            None => pending.push(u),
        }
    }
    if skipped > 0 {
        tracing::info!(
            "{}: resuming: {skipped} of {} units already complete",
            job.kind(),
            units.len()
        );
    }

    let progress = Progress::new(job.kind(), pending.len() as u64, opts.progress);
    let failures = AtomicUsize::new(0);
    let ran = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let state_error: std::sync::Mutex<Option<JobError>> = std::sync::Mutex::new(None);
    let run_one = |unit: &UnitSpec| {
        if stop.load(Ordering::SeqCst) {
            return;
        }
        if !opts.unit_delay.is_zero() {
            std::thread::sleep(opts.unit_delay);
        }
        ran.fetch_add(1, Ordering::SeqCst);
        let ctx = UnitContext {
            progress: &progress,
        };
        let outcome =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job.run_unit(unit, &ctx)))
                .unwrap_or_else(|panic| {
                    let msg = panic
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_else(|| "unknown panic".into());
                    Err(UnitFailure::new(format!("internal error (panic): {msg}")))
                });
        let written = match outcome {
            Ok(output) => {
                let rows = output.rows;
                let r = jd.write_done(&UnitRecord {
                    unit: unit.id,
                    label: unit.label.clone(),
                    config_hash: hash.clone(),
                    output,
                });
                progress.unit_finished(true, rows);
                r
            }
            Err(error) => {
                tracing::error!(
                    "{}: unit {} ({}) failed: {error}",
                    job.kind(),
                    unit.id,
                    unit.label
                );
                let n = failures.fetch_add(1, Ordering::SeqCst) + 1;
                if opts.max_failures.is_some_and(|max| n > max) {
                    stop.store(true, Ordering::SeqCst);
                }
                progress.unit_finished(false, 0);
                jd.write_failed(&ErrorRecord {
                    unit: unit.id,
                    label: unit.label.clone(),
                    config_hash: hash.clone(),
                    error,
                })
            }
        };
        if let Err(e) = written {
            stop.store(true, Ordering::SeqCst);
            state_error.lock().expect("lock").get_or_insert(e);
        }
    };
    executor.execute(&pending, &run_one)?;
    progress.finish();
    if let Some(e) = state_error.into_inner().expect("lock") {
        return Err(e);
    }

    // Account for every unit from the folder, not from memory: units may
    // have been completed by other processes (cluster workers).
    let mut done = Vec::new();
    let mut failed = Vec::new();
    let mut not_run = 0usize;
    for u in &units {
        match jd.read_done(u.id)? {
            Some(rec) if rec.config_hash == hash => done.push(rec),
            _ => match jd.read_failed(u.id)? {
                Some(err) if err.config_hash == hash => failed.push(err),
                _ => not_run += 1,
            },
        }
    }
    let over_budget = opts.max_failures.is_some_and(|max| failed.len() > max);
    let committed = not_run == 0 && !over_budget;
    if committed {
        job.commit(&done, &failed)?;
    }
    Ok(JobReport {
        kind: job.kind().to_string(),
        planned: units.len(),
        skipped,
        ran: ran.into_inner(),
        done: done.len(),
        rows: done.iter().map(|d| d.output.rows).sum(),
        items: done.iter().map(|d| d.output.items).sum(),
        failed,
        not_run,
        committed,
        elapsed_s: start.elapsed().as_secs_f64(),
    })
}
