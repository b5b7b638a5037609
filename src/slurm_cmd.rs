//! Where a job command's units run (`--executor`), and `pipeline jobs
//! worker`, the task every cluster executor starts. Every job command shares
//! these flags through `RunArgs`, so any job can run on a cluster without
//! code of its own: a worker re-runs the driver's command line, stored in the
//! job folder, as a worker.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExecutorKind {
    /// A thread pool on this machine.
    Local,
    /// Slurm job arrays of `pipeline jobs worker` tasks.
    Slurm,
    /// Only write the worker plan; tasks are started by another scheduler
    /// (e.g. a Kubernetes Indexed Job); run the command again to commit.
    External,
}

#[derive(Args, Clone, Debug)]
pub struct ExecutorArgs {
    /// Where units run.
    #[arg(long, value_enum, default_value_t = ExecutorKind::Local)]
    pub executor: ExecutorKind,
    /// Slurm partition of the worker tasks.
    #[arg(long)]
    pub slurm_partition: Option<String>,
    /// Time limit of each worker task (Slurm syntax, e.g. 2:00:00).
    #[arg(long)]
    pub slurm_time: Option<String>,
    /// CPUs per worker task; a task runs its units on that many threads.
    #[arg(long)]
    pub slurm_cpus_per_task: Option<u32>,
    /// At most this many tasks of an array run at once (`--array=...%N`).
    #[arg(long)]
    pub slurm_array_concurrency: Option<u32>,
    /// More sbatch flags, split on whitespace (e.g. "--account=robots --mem=16G").
    #[arg(long, allow_hyphen_values = true)]
    pub slurm_extra: Option<String>,
    /// Units each worker task runs (also for --executor external).
    #[arg(long, default_value_t = 1)]
    pub slurm_units_per_task: usize,
    /// Submit and return: a dependent Slurm job commits once every task succeeded.
    #[arg(long)]
    pub slurm_no_wait: bool,
}

/// The executor a job command runs with. `workers` is the local pool size
/// (or the per-task pool size of a worker).
pub struct CliExecutor {
    pub workers: usize,
    inner: Box<dyn jobs::Executor>,
}

impl jobs::Executor for CliExecutor {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn execute(
        &self,
        pending: &[&jobs::UnitSpec],
        run_one: &(dyn Fn(&jobs::UnitSpec) + Sync),
    ) -> Result<(), jobs::JobError> {
        self.inner.execute(pending, run_one)
    }
    fn dispatch(
        &self,
        ctx: &jobs::JobContext,
        pending: &[&jobs::UnitSpec],
        run_one: &(dyn Fn(&jobs::UnitSpec) + Sync),
    ) -> Result<jobs::Dispatch, jobs::JobError> {
        self.inner.dispatch(ctx, pending, run_one)
    }
    fn role(&self, job_dir: &Path) -> jobs::Role {
        self.inner.role(job_dir)
    }
    fn unit_log(&self, job_dir: &Path, unit: u32) -> Option<PathBuf> {
        self.inner.unit_log(job_dir, unit)
    }
}

/// The executor for `--workers` and the executor flags. A process started by
/// `pipeline jobs worker` always gets the worker executor, whatever its flags.
pub fn executor(workers: usize, a: &ExecutorArgs) -> Result<CliExecutor> {
    if let Some(w) = jobs::WorkerExecutor::from_env(workers)? {
        return Ok(CliExecutor {
            workers,
            inner: Box::new(w),
        });
    }
    let inner: Box<dyn jobs::Executor> = match a.executor {
        ExecutorKind::Local => {
            let local = jobs::LocalExecutor::new(workers);
            return Ok(CliExecutor {
                workers: local.workers,
                inner: Box::new(local),
            });
        }
        ExecutorKind::Slurm => Box::new(jobs::SlurmExecutor::new(
            jobs::SlurmOptions {
                partition: a.slurm_partition.clone(),
                time: a.slurm_time.clone(),
                cpus_per_task: a.slurm_cpus_per_task,
                array_concurrency: a.slurm_array_concurrency,
                extra: a
                    .slurm_extra
                    .as_deref()
                    .unwrap_or("")
                    .split_whitespace()
                    .map(str::to_string)
                    .collect(),
                units_per_task: a.slurm_units_per_task,
                no_wait: a.slurm_no_wait,
            },
            jobs::WorkerCommand::current()?,
        )),
        ExecutorKind::External => Box::new(jobs::ExternalExecutor {
            units_per_task: a.slurm_units_per_task,
            command: jobs::WorkerCommand::current()?,
        }),
    };
    Ok(CliExecutor { workers, inner })
}

#[derive(Args, Debug)]
pub struct WorkerArgs {
    /// The job folder (on a filesystem shared with the driver).
    #[arg(long)]
    pub job_dir: PathBuf,
    /// Task index; default: SLURM_ARRAY_TASK_ID or JOB_COMPLETION_INDEX.
    #[arg(long)]
    pub task: Option<usize>,
    /// Added to the task index from the environment (one Slurm array of a
    /// plan split into several).
    #[arg(long, default_value_t = 0)]
    pub task_offset: usize,
}

fn task_index(a: &WorkerArgs) -> Result<usize> {
    if let Some(t) = a.task {
        return Ok(t);
    }
    for var in ["SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX"] {
        if let Ok(v) = std::env::var(var) {
            let i: usize = v
                .parse()
                .with_context(|| format!("{var}={v:?} is not a task index"))?;
            return Ok(i + a.task_offset);
        }
    }
    bail!("no task index: pass --task or set SLURM_ARRAY_TASK_ID or JOB_COMPLETION_INDEX")
}

/// `pipeline jobs worker`: run one task of a job folder's worker plan.
/// Exit 0 once every unit of the task has an outcome (a failed unit is an
/// outcome the driver reports), 1 when some unit has none.
pub fn cmd_worker(a: &WorkerArgs) -> Result<ExitCode> {
    let task = task_index(a)?;
    let o = jobs::worker::run_task(&a.job_dir, task)?;
    println!(
        "task {task}: units {:?}: {} done, {} failed, {} without outcome (job command: {})",
        o.units,
        o.done,
        o.failed.len(),
        o.missing.len(),
        o.command_status
    );
    for f in &o.failed {
        println!("  FAILED {f}");
    }
    if !o.complete() {
        bail!(
            "task {task} of {}: units {:?} recorded no outcome (job command: {})",
            a.job_dir.display(),
            o.missing,
            o.command_status
        );
    }
    Ok(ExitCode::SUCCESS)
}
