//! Workers on other machines run units of a job without any job-specific
//! code: the driver stores, next to the plan, the command line that built
//! the job and which units each task runs. A worker task re-runs that
//! command with its units named in the environment; the command builds the
//! identical job, and the [`WorkerExecutor`] it then gets makes the runner
//! run just those units and write their markers into the shared job folder.
//! Every other job the command passes through on the way is read, not run.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

use crate::executor::{JobContext, Role};
use crate::state::{read_json, write_json, JobDir};
use crate::{ErrorRecord, Executor, JobError, LocalExecutor, UnitSpec};

/// Folder inside a job folder for the worker plan, submission record and logs.
pub const WORKERS_DIR: &str = "workers";
/// The worker plan, relative to the job folder.
pub const WORKER_PLAN_FILE: &str = "workers/plan.json";
pub const WORKER_PLAN_FORMAT: &str = "pipeline-worker-plan";
pub const WORKER_PLAN_VERSION: u32 = 1;

/// Environment of a worker's job command: which job folder and which units.
pub const ENV_WORKER_JOB_DIR: &str = "PIPELINE_WORKER_JOB_DIR";
pub const ENV_WORKER_UNITS: &str = "PIPELINE_WORKER_UNITS";

/// The command that builds a job: program, arguments and working directory
/// (relative paths in the arguments are resolved against it).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WorkerCommand {
    pub exe: PathBuf,
    /// Arguments after the program name.
    pub args: Vec<String>,
    pub cwd: PathBuf,
}

impl WorkerCommand {
    /// The command line of this process.
    pub fn current() -> Result<Self, JobError> {
        let exe = std::env::current_exe().map_err(|e| JobError::io("current executable", e))?;
        let cwd = std::env::current_dir().map_err(|e| JobError::io("current directory", e))?;
        Ok(WorkerCommand {
            exe,
            args: std::env::args().skip(1).collect(),
            cwd,
        })
    }
}

/// Which units each worker task runs, and the command that rebuilds the job.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WorkerPlan {
    pub format: String,
    pub version: u32,
    pub kind: String,
    pub config_hash: String,
    pub command: WorkerCommand,
    pub units_per_task: usize,
    /// `tasks[i]`: the unit ids task `i` runs.
    pub tasks: Vec<Vec<u32>>,
}

impl WorkerPlan {
    /// Split `pending` into tasks of `units_per_task` units (at least one).
    pub fn new(
        ctx: &JobContext,
        pending: &[&UnitSpec],
        units_per_task: usize,
        command: WorkerCommand,
    ) -> Self {
        let k = units_per_task.max(1);
        WorkerPlan {
            format: WORKER_PLAN_FORMAT.into(),
            version: WORKER_PLAN_VERSION,
            kind: ctx.kind.to_string(),
            config_hash: ctx.config_hash.to_string(),
            command,
            units_per_task: k,
            tasks: pending
                .chunks(k)
                .map(|c| c.iter().map(|u| u.id).collect())
                .collect(),
        }
    }

    pub fn load(job_dir: &Path) -> Result<Self, JobError> {
        let path = job_dir.join(WORKER_PLAN_FILE);
        let plan: WorkerPlan = read_json(&path)?.ok_or_else(|| JobError::State {
            path: path.clone(),
            reason: "no worker plan: no units of this job were submitted to workers".into(),
        })?;
        if plan.format != WORKER_PLAN_FORMAT || plan.version != WORKER_PLAN_VERSION {
            return Err(JobError::State {
                path,
                reason: format!(
                    "unsupported worker plan {} v{} (this build reads {WORKER_PLAN_FORMAT} v{WORKER_PLAN_VERSION})",
                    plan.format, plan.version
                ),
            });
        }
        Ok(plan)
    }

    pub fn write(&self, job_dir: &Path) -> Result<(), JobError> {
        let dir = job_dir.join(WORKERS_DIR);
        std::fs::create_dir_all(&dir).map_err(|e| JobError::io(&dir, e))?;
        write_json(&job_dir.join(WORKER_PLAN_FILE), self)
    }

    /// The units of task `task`, or an error naming the plan's task count.
    pub fn task_units(&self, job_dir: &Path, task: usize) -> Result<&[u32], JobError> {
        self.tasks
            .get(task)
            .map(|t| t.as_slice())
            .ok_or_else(|| JobError::State {
                path: job_dir.join(WORKER_PLAN_FILE),
                reason: format!(
                    "task {task} does not exist: the plan has {} tasks (0-{})",
                    self.tasks.len(),
                    self.tasks.len().saturating_sub(1)
                ),
            })
    }

    /// The task that runs `unit`.
    pub fn task_of(&self, unit: u32) -> Option<usize> {
        self.tasks.iter().position(|t| t.contains(&unit))
    }
}

/// What one worker task achieved, read back from the job folder.
#[derive(Debug, Clone)]
pub struct TaskOutcome {
    pub units: Vec<u32>,
    pub done: usize,
    pub failed: Vec<ErrorRecord>,
    /// Units of the task with no outcome recorded.
    pub missing: Vec<u32>,
    /// The exit status of the job command, as text.
    pub command_status: String,
}

impl TaskOutcome {
    /// Every unit of the task has an outcome (done or failed).
    pub fn complete(&self) -> bool {
        self.missing.is_empty()
    }
}

/// Run task `task` of the worker plan in `job_dir`: re-run the stored job
/// command with the task's units in its environment and read back what it
/// recorded. Unit failures are outcomes, not errors of the task.
pub fn run_task(job_dir: &Path, task: usize) -> Result<TaskOutcome, JobError> {
    let plan = WorkerPlan::load(job_dir)?;
    let units = plan.task_units(job_dir, task)?.to_vec();
    let abs_dir = std::fs::canonicalize(job_dir).map_err(|e| JobError::io(job_dir, e))?;
    let list = units
        .iter()
        .map(|u| u.to_string())
        .collect::<Vec<_>>()
        .join(",");
    tracing::info!(
        "{}: task {task} runs units {list} of {}",
        plan.kind,
        abs_dir.display()
    );
    if !plan.command.cwd.is_dir() {
        return Err(JobError::State {
            path: job_dir.join(WORKER_PLAN_FILE),
            reason: format!(
                "the job command's working directory {} does not exist here: driver and workers must see the same paths",
                plan.command.cwd.display()
            ),
        });
    }
    let status = Command::new(&plan.command.exe)
        .args(&plan.command.args)
        .current_dir(&plan.command.cwd)
        .env(ENV_WORKER_JOB_DIR, &abs_dir)
        .env(ENV_WORKER_UNITS, &list)
        .status()
        .map_err(|e| JobError::io(&plan.command.exe, e))?;
    let jd = JobDir { dir: abs_dir };
    let mut outcome = TaskOutcome {
        units: units.clone(),
        done: 0,
        failed: Vec::new(),
        missing: Vec::new(),
        command_status: status.to_string(),
    };
    for u in units {
        match jd.read_done(u)? {
            Some(rec) if rec.config_hash == plan.config_hash => outcome.done += 1,
            _ => match jd.read_failed(u)? {
                Some(err) if err.config_hash == plan.config_hash => outcome.failed.push(err),
                _ => outcome.missing.push(u),
            },
        }
    }
    Ok(outcome)
}

/// The executor of a worker's job command: runs its units of one job folder
/// on a local pool and passes through every other job.
pub struct WorkerExecutor {
    job_dir: PathBuf,
    units: Vec<u32>,
    local: LocalExecutor,
}

impl WorkerExecutor {
    pub fn new(job_dir: PathBuf, units: Vec<u32>, workers: usize) -> Self {
        WorkerExecutor {
            job_dir,
            units,
            local: LocalExecutor::new(workers),
        }
    }

    /// The worker executor this process was started for, if any
    /// ([`ENV_WORKER_JOB_DIR`], [`ENV_WORKER_UNITS`]). `workers == 0` uses
    /// the CPUs the cluster gave the task (`SLURM_CPUS_PER_TASK`) or all cores.
    pub fn from_env(workers: usize) -> Result<Option<Self>, JobError> {
        let Some(dir) = std::env::var_os(ENV_WORKER_JOB_DIR) else {
            return Ok(None);
        };
        let dir = PathBuf::from(dir);
        let list = std::env::var(ENV_WORKER_UNITS).unwrap_or_default();
        let mut units = Vec::new();
        for part in list.split(',').filter(|p| !p.is_empty()) {
            units.push(part.parse::<u32>().map_err(|_| {
                JobError::Executor(format!(
                    "{ENV_WORKER_UNITS}={list:?}: {part:?} is not a unit id"
                ))
            })?);
        }
        let workers = if workers > 0 {
            workers
        } else {
            std::env::var("SLURM_CPUS_PER_TASK")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(0)
        };
        Ok(Some(WorkerExecutor::new(dir, units, workers)))
    }

    fn is_mine(&self, job_dir: &Path) -> bool {
        match (
            std::fs::canonicalize(job_dir),
            std::fs::canonicalize(&self.job_dir),
        ) {
            (Ok(a), Ok(b)) => a == b,
            _ => job_dir == self.job_dir,
        }
    }
}

impl Executor for WorkerExecutor {
    fn name(&self) -> &str {
        "worker"
    }

    fn execute(
        &self,
        pending: &[&UnitSpec],
        run_one: &(dyn Fn(&UnitSpec) + Sync),
    ) -> Result<(), JobError> {
        self.local.execute(pending, run_one)
    }

    fn role(&self, job_dir: &Path) -> Role {
        if self.is_mine(job_dir) {
            Role::Worker(self.units.clone())
        } else {
            Role::Bystander
        }
    }
}

/// Leaves the running to a scheduler outside the pipeline (a Kubernetes
/// Indexed Job, a hand-written batch script): writes the worker plan and
/// returns. Once every task of that plan has run, the same command run again
/// finds the plan covering every unit still pending, accounts for them from
/// the folder and commits; a unit its task never recorded counts as failed.
/// Removing `workers/plan.json` makes the next run plan the pending units anew.
pub struct ExternalExecutor {
    pub units_per_task: usize,
    pub command: WorkerCommand,
}

impl Executor for ExternalExecutor {
    fn name(&self) -> &str {
        "external"
    }

    fn execute(
        &self,
        pending: &[&UnitSpec],
        _run_one: &(dyn Fn(&UnitSpec) + Sync),
    ) -> Result<(), JobError> {
        Err(JobError::Executor(format!(
            "the external executor only plans; {} units were handed to execute",
            pending.len()
        )))
    }

    fn dispatch(
        &self,
        ctx: &JobContext,
        pending: &[&UnitSpec],
        _run_one: &(dyn Fn(&UnitSpec) + Sync),
    ) -> Result<crate::Dispatch, JobError> {
        let path = ctx.job_dir.join(WORKER_PLAN_FILE);
        if let Some(old) = read_json::<WorkerPlan>(&path)? {
            if old.config_hash == ctx.config_hash
                && pending.iter().all(|u| old.task_of(u.id).is_some())
            {
                return Ok(crate::Dispatch::RanElsewhere);
            }
        }
        let plan = WorkerPlan::new(ctx, pending, self.units_per_task, self.command.clone());
        plan.write(ctx.job_dir)?;
        let dir = std::fs::canonicalize(ctx.job_dir).map_err(|e| JobError::io(ctx.job_dir, e))?;
        Ok(crate::Dispatch::Queued {
            note: format!(
                "{} units planned as {} worker tasks in {}: run `pipeline jobs worker --job-dir {}` with JOB_COMPLETION_INDEX (or --task) 0 to {}, then run this command again to commit",
                pending.len(),
                plan.tasks.len(),
                path.display(),
                dir.display(),
                plan.tasks.len().saturating_sub(1)
            ),
        })
    }
}
