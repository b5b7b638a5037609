//! Executors decide where units run. The runner hands an executor the
//! pending units and a closure that runs one unit in this process; a local
//! executor calls it on a bounded pool, a cluster executor may instead launch
//! `pipeline` workers that run the same closure on other machines.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::{JobError, UnitSpec};

/// The job a dispatch is for, as the runner knows it after planning.
#[derive(Debug, Clone, Copy)]
pub struct JobContext<'a> {
    pub job_dir: &'a Path,
    pub kind: &'a str,
    pub config_hash: &'a str,
    pub planned: usize,
}

/// What [`Executor::dispatch`] did with the pending units.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Dispatch {
    /// The units ran in this process through the runner's `run_one`.
    Ran,
    /// The units ran in other processes that have all exited. The runner
    /// re-reads the job folder; a dispatched unit without a marker lost its
    /// worker and is recorded as failed, with the worker's log.
    RanElsewhere,
    /// The units were queued elsewhere and a later process commits; the
    /// runner does not commit now. `note` says where they went.
    Queued { note: String },
}

/// The part this process plays for one job folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Role {
    /// Plan, run what is missing, commit: the normal case.
    Driver,
    /// A worker started by a cluster executor: run exactly these units of
    /// the plan a driver wrote, record their markers, commit nothing.
    Worker(Vec<u32>),
    /// A worker whose units belong to another job folder: this job was
    /// finished by the driver before the worker's job was submitted, so the
    /// folder is read as it is and nothing runs or commits.
    Bystander,
}

pub trait Executor: Sync {
    fn name(&self) -> &str;
    /// Run every unit in `pending` (in any order, concurrently or not) by
    /// calling `run_one`. A unit's failure is recorded by `run_one` itself;
    /// the executor returns an error only when it could not run units at all.
    fn execute(
        &self,
        pending: &[&UnitSpec],
        run_one: &(dyn Fn(&UnitSpec) + Sync),
    ) -> Result<(), JobError>;

    /// Run the pending units of the job described by `ctx`. The default runs
    /// them in this process through [`Executor::execute`]; a cluster executor
    /// submits them to workers that write the same markers into the job
    /// folder, which the runner then re-reads.
    fn dispatch(
        &self,
        ctx: &JobContext,
        pending: &[&UnitSpec],
        run_one: &(dyn Fn(&UnitSpec) + Sync),
    ) -> Result<Dispatch, JobError> {
        let _ = ctx;
        self.execute(pending, run_one)?;
        Ok(Dispatch::Ran)
    }

    /// What this process does for the job in `job_dir`.
    fn role(&self, job_dir: &Path) -> Role {
        let _ = job_dir;
        Role::Driver
    }

    /// The log of the process that ran (or was to run) `unit`, when the
    /// executor keeps one per worker.
    fn unit_log(&self, job_dir: &Path, unit: u32) -> Option<PathBuf> {
        let _ = (job_dir, unit);
        None
    }
}

/// Runs units on a rayon pool of `workers` threads. Work inside a unit that
/// uses rayon runs on the same pool, so the machine is never oversubscribed.
pub struct LocalExecutor {
    pub workers: usize,
}

impl LocalExecutor {
    /// `workers == 0` means one thread per available core.
    pub fn new(workers: usize) -> Self {
        let workers = if workers == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        } else {
            workers
        };
        LocalExecutor { workers }
    }
}

impl Executor for LocalExecutor {
    fn name(&self) -> &str {
        "local"
    }

    fn execute(
        &self,
        pending: &[&UnitSpec],
        run_one: &(dyn Fn(&UnitSpec) + Sync),
    ) -> Result<(), JobError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(self.workers)
            .thread_name(|i| format!("unit-worker-{i}"))
            .build()
            .map_err(|e| JobError::Executor(e.to_string()))?;
        pool.install(|| {
            pending
                .par_iter()
                .with_max_len(1)
                .for_each(|unit| run_one(unit))
        });
        Ok(())
    }
}
