//! Executors decide where units run. The runner hands an executor the
//! pending units and a closure that runs one unit in this process; a local
//! executor calls it on a bounded pool, a cluster executor may instead launch
//! `pipeline` workers that run the same closure on other machines.

use rayon::prelude::*;

use crate::{JobError, UnitSpec};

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
