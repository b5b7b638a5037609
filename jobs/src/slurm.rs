//! Slurm runs the units of one machine's job on many: the driver writes the
//! worker plan, submits it as job arrays of `pipeline jobs worker` tasks and
//! either waits for them and commits (the default) or leaves the commit to a
//! dependent job that re-runs the same command. The job folder, which must be
//! on a filesystem every node shares, stays the only state: the markers the
//! workers write are what the driver accounts for, so a resubmission skips
//! finished units exactly as a local resume does.
//!
//! Job arrays are capped by the cluster's `MaxArraySize`, so a plan with more
//! tasks is split into several arrays; how many units a task runs is chosen
//! independently (`units_per_task`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::executor::{Dispatch, JobContext};
use crate::state::{read_json, write_json, JobDir};
use crate::worker::{WorkerCommand, WorkerPlan, WORKERS_DIR};
use crate::{Executor, JobError, UnitSpec};

/// The submission record, relative to the job folder.
pub const SUBMISSION_FILE: &str = "workers/submission.json";
/// Worker logs (`<array job id>_<task>.out`), relative to the job folder.
pub const LOGS_DIR: &str = "workers/logs";
/// Set in the environment of a dependent commit job: the submission it
/// follows, so it commits that submission instead of submitting it again.
pub const ENV_INVOCATION: &str = "PIPELINE_SLURM_INVOCATION";
/// Slurm's default `MaxArraySize`, used when `scontrol` cannot tell.
pub const DEFAULT_MAX_ARRAY_SIZE: usize = 1001;

/// How units are submitted.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    /// `--time` of each task (Slurm syntax, e.g. `2:00:00`).
    pub time: Option<String>,
    pub cpus_per_task: Option<u32>,
    /// At most this many tasks of an array run at once (`--array=...%N`).
    pub array_concurrency: Option<u32>,
    /// More `sbatch` flags, passed as given (`--account=x`, `--mem=8G`).
    pub extra: Vec<String>,
    /// Units per array task (0 counts as 1).
    pub units_per_task: usize,
    /// Submit the commit as a dependent job and return instead of waiting.
    pub no_wait: bool,
}

/// One submitted array: tasks `offset .. offset + tasks` of the worker plan.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SubmittedArray {
    pub job_id: String,
    pub offset: usize,
    pub tasks: usize,
}

/// What the last submission of a job folder sent to Slurm.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Submission {
    pub invocation: String,
    pub config_hash: String,
    pub arrays: Vec<SubmittedArray>,
    /// The dependent job that commits (`--no-wait`).
    pub commit_job: Option<String>,
}

impl Submission {
    pub fn load(job_dir: &Path) -> Result<Option<Self>, JobError> {
        read_json(&job_dir.join(SUBMISSION_FILE))
    }

    /// The log file of the task that runs `unit`.
    pub fn log_of(&self, job_dir: &Path, plan: &WorkerPlan, unit: u32) -> Option<PathBuf> {
        let task = plan.task_of(unit)?;
        let a = self
            .arrays
            .iter()
            .find(|a| task >= a.offset && task < a.offset + a.tasks)?;
        Some(
            job_dir
                .join(LOGS_DIR)
                .join(format!("{}_{}.out", a.job_id, task - a.offset)),
        )
    }
}

/// Submits units as Slurm job arrays of `pipeline jobs worker` tasks.
pub struct SlurmExecutor {
    opts: SlurmOptions,
    command: WorkerCommand,
    invocation: String,
    /// Started as the dependent commit job of `invocation`.
    follow_up: bool,
}

/// Quote one word for `sh`.
pub fn shell_quote(s: &str) -> String {
    if !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_./=:,+@%".contains(&b))
    {
        return s.to_string();
    }
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn command_line(program: &str, args: &[String]) -> String {
    std::iter::once(program.to_string())
        .chain(args.iter().map(|a| shell_quote(a)))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Run a Slurm client command, logging it; its stdout on success.
fn slurm_cmd(program: &str, args: &[String]) -> Result<String, JobError> {
    let line = command_line(program, args);
    tracing::info!("slurm: {line}");
    let out = Command::new(program)
        .args(args)
        .output()
        .map_err(|e| JobError::Executor(format!("{line}: cannot run {program}: {e}")))?;
    let stdout = String::from_utf8_lossy(&out.stdout).trim().to_string();
    if !out.status.success() {
        return Err(JobError::Executor(format!(
            "{line}: {} ({})",
            String::from_utf8_lossy(&out.stderr).trim(),
            out.status
        )));
    }
    Ok(stdout)
}

/// The job id in `sbatch --parsable` output (`id` or `id;cluster`).
fn parse_job_id(line: &str, out: &str) -> Result<String, JobError> {
    let id = out
        .lines()
        .last()
        .unwrap_or("")
        .split(';')
        .next()
        .unwrap_or("");
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
        return Err(JobError::Executor(format!(
            "{line}: expected a job id, sbatch printed {out:?}"
        )));
    }
    Ok(id.to_string())
}

/// `MaxArraySize` from `scontrol show config` output.
pub fn parse_max_array_size(config: &str) -> Option<usize> {
    config.lines().find_map(|l| {
        let (k, v) = l.split_once('=')?;
        (k.trim() == "MaxArraySize")
            .then(|| v.trim().parse().ok())
            .flatten()
    })
}

/// Slurm job states after which a job never runs again.
const TERMINAL: &[&str] = &[
    "COMPLETED",
    "FAILED",
    "CANCELLED",
    "TIMEOUT",
    "NODE_FAIL",
    "OUT_OF_MEMORY",
    "PREEMPTED",
    "BOOT_FAIL",
    "DEADLINE",
];

/// The states in `scontrol show job -o` output, one per job record.
pub fn parse_job_states(out: &str) -> Vec<String> {
    out.lines()
        .filter_map(|l| {
            l.split_whitespace()
                .find_map(|w| w.strip_prefix("JobState="))
                .map(str::to_string)
        })
        .collect()
}

impl SlurmExecutor {
    /// `command` is the job command the workers re-run (normally
    /// [`WorkerCommand::current`]).
    pub fn new(opts: SlurmOptions, command: WorkerCommand) -> Self {
        let (invocation, follow_up) = match std::env::var(ENV_INVOCATION) {
            Ok(v) if !v.is_empty() => (v, true),
            _ => {
                let nanos = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_nanos())
                    .unwrap_or(0);
                (format!("{}-{nanos}", std::process::id()), false)
            }
        };
        SlurmExecutor {
            opts,
            command,
            invocation,
            follow_up,
        }
    }

    fn max_array_size(&self) -> usize {
        match slurm_cmd("scontrol", &["show".into(), "config".into()]) {
            Ok(out) => parse_max_array_size(&out).unwrap_or(DEFAULT_MAX_ARRAY_SIZE),
            Err(e) => {
                tracing::warn!("{e}; assuming MaxArraySize={DEFAULT_MAX_ARRAY_SIZE}");
                DEFAULT_MAX_ARRAY_SIZE
            }
        }
    }

    /// Flags every submission shares: where it runs and with what limits.
    fn common_flags(&self, job_name: String) -> Vec<String> {
        let mut a = vec![
            "--parsable".to_string(),
            format!("--job-name={job_name}"),
            format!("--chdir={}", self.command.cwd.display()),
        ];
        if let Some(p) = &self.opts.partition {
            a.push(format!("--partition={p}"));
        }
        if let Some(t) = &self.opts.time {
            a.push(format!("--time={t}"));
        }
        a.extend(self.opts.extra.iter().cloned());
        a
    }

    /// Poll `scontrol show job` until every task of `ids` has ended.
    fn wait_for(&self, ids: &[String]) -> Result<(), JobError> {
        let start = Instant::now();
        let mut sleep = Duration::from_millis(500);
        let mut last = String::new();
        loop {
            let mut states = Vec::new();
            for id in ids {
                let args = vec!["show".into(), "job".into(), "-o".into(), id.clone()];
                let out = Command::new("scontrol").args(&args).output().map_err(|e| {
                    JobError::Executor(format!("scontrol show job {id}: cannot run scontrol: {e}"))
                })?;
                let stderr = String::from_utf8_lossy(&out.stderr);
                if !out.status.success() {
                    if stderr.contains("Invalid job id") {
                        // Purged from the controller: long finished.
                        continue;
                    }
                    return Err(JobError::Executor(format!(
                        "scontrol show job -o {id}: {} ({})",
                        stderr.trim(),
                        out.status
                    )));
                }
                states.extend(parse_job_states(&String::from_utf8_lossy(&out.stdout)));
            }
            let mut counts = std::collections::BTreeMap::<&str, usize>::new();
            for s in &states {
                *counts.entry(s.as_str()).or_default() += 1;
            }
            let summary = counts
                .iter()
                .map(|(s, n)| format!("{n} {s}"))
                .collect::<Vec<_>>()
                .join(", ");
            if summary != last {
                tracing::info!(
                    "slurm: scontrol show job -o {}: {summary} after {:.0} s",
                    ids.join(","),
                    start.elapsed().as_secs_f64()
                );
                last = summary;
            }
            if states.iter().all(|s| TERMINAL.contains(&s.as_str())) {
                return Ok(());
            }
            std::thread::sleep(sleep);
            sleep = (sleep * 2).min(Duration::from_secs(10));
        }
    }
}

impl Executor for SlurmExecutor {
    fn name(&self) -> &str {
        "slurm"
    }

    /// Units cannot run in this process under this executor.
    fn execute(
        &self,
        pending: &[&UnitSpec],
        _run_one: &(dyn Fn(&UnitSpec) + Sync),
    ) -> Result<(), JobError> {
        Err(JobError::Executor(format!(
            "the slurm executor submits units through dispatch; {} units were handed to execute",
            pending.len()
        )))
    }

    fn dispatch(
        &self,
        ctx: &JobContext,
        pending: &[&UnitSpec],
        _run_one: &(dyn Fn(&UnitSpec) + Sync),
    ) -> Result<Dispatch, JobError> {
        let dir = ctx.job_dir;
        if self.follow_up {
            if let Some(sub) = Submission::load(dir)? {
                if sub.invocation == self.invocation && sub.config_hash == ctx.config_hash {
                    tracing::info!(
                        "{}: committing the units of Slurm arrays {}",
                        ctx.kind,
                        sub.arrays
                            .iter()
                            .map(|a| a.job_id.as_str())
                            .collect::<Vec<_>>()
                            .join(",")
                    );
                    return Ok(Dispatch::RanElsewhere);
                }
            }
        }
        let abs_dir = std::fs::canonicalize(dir).map_err(|e| JobError::io(dir, e))?;
        let logs = abs_dir.join(LOGS_DIR);
        std::fs::create_dir_all(&logs).map_err(|e| JobError::io(&logs, e))?;
        // A resubmitted unit's old error must not outlive a worker that dies
        // before recording a new outcome.
        let jd = JobDir {
            dir: abs_dir.clone(),
        };
        for u in pending {
            jd.clear_failed(u.id)?;
        }
        let plan = WorkerPlan::new(ctx, pending, self.opts.units_per_task, self.command.clone());
        plan.write(&abs_dir)?;
        let max = self.max_array_size().max(1);
        let worker_exe = self.command.exe.display().to_string();
        let mut arrays = Vec::new();
        for (i, chunk) in plan.tasks.chunks(max).enumerate() {
            let offset = i * max;
            let mut spec = format!("--array=0-{}", chunk.len() - 1);
            if let Some(n) = self.opts.array_concurrency {
                spec.push_str(&format!("%{n}"));
            }
            let mut args = self.common_flags(format!("pipeline-{}", ctx.kind));
            args.push(spec);
            args.push(format!("--output={}/%A_%a.out", logs.display()));
            if let Some(c) = self.opts.cpus_per_task {
                args.push(format!("--cpus-per-task={c}"));
            }
            let wrap = command_line(
                &shell_quote(&worker_exe),
                &[
                    "jobs".into(),
                    "worker".into(),
                    "--job-dir".into(),
                    abs_dir.display().to_string(),
                    "--task-offset".into(),
                    offset.to_string(),
                ],
            );
            args.push(format!("--wrap={wrap}"));
            let out = slurm_cmd("sbatch", &args)?;
            let id = parse_job_id(&command_line("sbatch", &args), &out)?;
            tracing::info!(
                "{}: Slurm array {id}: tasks {offset}-{} of {} ({} units, {} per task)",
                ctx.kind,
                offset + chunk.len() - 1,
                plan.tasks.len(),
                pending.len(),
                plan.units_per_task
            );
            arrays.push(SubmittedArray {
                job_id: id,
                offset,
                tasks: chunk.len(),
            });
        }
        let ids: Vec<String> = arrays.iter().map(|a| a.job_id.clone()).collect();
        let mut sub = Submission {
            invocation: self.invocation.clone(),
            config_hash: ctx.config_hash.to_string(),
            arrays,
            commit_job: None,
        };
        write_json(&abs_dir.join(SUBMISSION_FILE), &sub)?;
        if !self.opts.no_wait {
            self.wait_for(&ids)?;
            return Ok(Dispatch::RanElsewhere);
        }
        let mut args = self.common_flags(format!("pipeline-{}-commit", ctx.kind));
        args.push(format!("--dependency=afterok:{}", ids.join(":")));
        args.push(format!("--output={}/commit-%j.out", logs.display()));
        args.push(format!("--export=ALL,{ENV_INVOCATION}={}", self.invocation));
        args.push(format!(
            "--wrap={}",
            command_line(&shell_quote(&worker_exe), &self.command.args)
        ));
        let out = slurm_cmd("sbatch", &args)?;
        let commit = parse_job_id(&command_line("sbatch", &args), &out)?;
        sub.commit_job = Some(commit.clone());
        write_json(&abs_dir.join(SUBMISSION_FILE), &sub)?;
        Ok(Dispatch::Queued {
            note: format!(
                "{} units in {} tasks submitted as Slurm job array{} {}; job {commit} commits once they all succeed (logs: {}; follow with: scontrol show job {commit})",
                pending.len(),
                plan.tasks.len(),
                if ids.len() > 1 { "s" } else { "" },
                ids.join(", "),
                abs_dir.join(WORKERS_DIR).join("logs").display()
            ),
        })
    }

    fn unit_log(&self, job_dir: &Path, unit: u32) -> Option<PathBuf> {
        let abs = std::fs::canonicalize(job_dir).ok()?;
        let plan = WorkerPlan::load(&abs).ok()?;
        let sub = Submission::load(&abs).ok()??;
        sub.log_of(&abs, &plan, unit)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoting_round_trips_through_sh() {
        for s in ["plain", "with space", "it's", "", "$HOME", "a\"b"] {
            let out = Command::new("sh")
                .arg("-c")
                .arg(format!("printf %s {}", shell_quote(s)))
                .output()
                .unwrap();
            assert_eq!(String::from_utf8(out.stdout).unwrap(), s);
        }
    }

    #[test]
    fn parses_scontrol_output() {
        let cfg =
            "AccountingStorageType   = (null)\nMaxArraySize            = 5\nMaxJobCount = 10000\n";
        assert_eq!(parse_max_array_size(cfg), Some(5));
        assert_eq!(parse_max_array_size("MaxJobCount = 3"), None);
        let jobs = "JobId=7 ArrayJobId=7 ArrayTaskId=4 JobName=wrap JobState=COMPLETED Reason=None\n\
                    JobId=8 ArrayJobId=7 ArrayTaskId=0-3%2 JobState=PENDING Reason=JobArrayTaskLimit\n";
        assert_eq!(parse_job_states(jobs), vec!["COMPLETED", "PENDING"]);
        assert_eq!(parse_job_id("sbatch", "42;cluster\n").unwrap(), "42");
        assert!(parse_job_id("sbatch", "Submitted batch job 42").is_err());
    }

    #[test]
    fn log_paths_follow_array_splits() {
        let units: Vec<UnitSpec> = (0..7)
            .map(|id| UnitSpec {
                id,
                label: format!("u{id}"),
                weight: 1,
                payload: serde_json::Value::Null,
            })
            .collect();
        let pending: Vec<&UnitSpec> = units.iter().collect();
        let ctx = JobContext {
            job_dir: Path::new("/j"),
            kind: "k",
            config_hash: "h",
            planned: 7,
        };
        let cmd = WorkerCommand {
            exe: "/bin/pipeline".into(),
            args: vec![],
            cwd: "/".into(),
        };
        let plan = WorkerPlan::new(&ctx, &pending, 2, cmd);
        assert_eq!(
            plan.tasks,
            vec![vec![0, 1], vec![2, 3], vec![4, 5], vec![6]]
        );
        let sub = Submission {
            invocation: "i".into(),
            config_hash: "h".into(),
            arrays: vec![
                SubmittedArray {
                    job_id: "10".into(),
                    offset: 0,
                    tasks: 3,
                },
                SubmittedArray {
                    job_id: "11".into(),
                    offset: 3,
                    tasks: 1,
                },
            ],
            commit_job: None,
        };
        let j = Path::new("/j");
        assert_eq!(
            sub.log_of(j, &plan, 5),
            Some(PathBuf::from("/j/workers/logs/10_2.out"))
        );
        assert_eq!(
            sub.log_of(j, &plan, 6),
            Some(PathBuf::from("/j/workers/logs/11_0.out"))
        );
        assert_eq!(sub.log_of(j, &plan, 9), None);
    }
}
