//! Executors of a shard plan: local processes, a Slurm array job, a Kubernetes Indexed Job.
//! Each runs `isopipe shard run --index I` per shard with the configuration path as given and
//! from the same working folder, so that every worker computes the same stage fingerprint
//! (input paths are part of it); the workspace folder is the shared storage.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use super::{logs_dir, shard_states, shards_dir, ShardState};
use crate::stages::{Ctx, StageId};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
#[value(rename_all = "snake_case")]
pub enum Executor {
    /// `isopipe shard run` processes on this machine, `--jobs` at a time.
    Local,
    /// An `sbatch --array` job (`SLURM_ARRAY_TASK_ID` picks the shard).
    Slurm,
    /// A Kubernetes Indexed Job manifest (`JOB_COMPLETION_INDEX` picks the shard); written, not
    /// applied.
    K8s,
}

/// How a worker invokes isopipe for one shard.
#[derive(Clone, Debug)]
pub struct Invocation {
    /// The isopipe binary (this one for local and Slurm workers).
    pub exe: PathBuf,
    /// The configuration path exactly as the user gave it (relative to `cwd`).
    pub config: PathBuf,
    /// `--workspace` as given, made absolute.
    pub workspace: Option<PathBuf>,
    /// The folder workers start in.
    pub cwd: PathBuf,
}

impl Invocation {
    /// The arguments of `isopipe shard run` for shard `index` (a number or a shell variable
    /// reference, left to the caller to quote).
    fn args(&self, stage: StageId, index: &str) -> Vec<String> {
        let mut a = vec![
            "-q".to_string(),
            "shard".into(),
            "run".into(),
            "-c".into(),
            self.config.display().to_string(),
            "--stage".into(),
            stage.name().into(),
            "--index".into(),
            index.into(),
        ];
        if let Some(w) = &self.workspace {
            a.push("--workspace".into());
            a.push(w.display().to_string());
        }
        a
    }

    /// The worker's command line for a POSIX shell, the shard index taken from `$var`.
    fn shell_command(&self, exe: &str, stage: StageId, var: &str) -> String {
        let mut words = vec![sh_quote(exe)];
        let marker = "\u{0}INDEX\u{0}";
        for a in self.args(stage, marker) {
            words.push(if a == marker { format!("\"${var}\"") } else { sh_quote(&a) });
        }
        format!("exec {}", words.join(" "))
    }
}

/// `s` as one word for a POSIX shell.
pub fn sh_quote(s: &str) -> String {
    if !s.is_empty() && s.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_./=:@%+,".contains(&b)) {
        return s.to_string();
    }
    format!("'{}'", s.replace('\'', "'\\''"))
}

/// What the local executor did.
pub struct LocalSummary {
    pub ran: usize,
    pub already_done: usize,
    pub seconds: f64,
}

/// Runs every shard not yet done as a child `isopipe shard run`, at most `jobs` at once, each
/// with `threads` worker threads (default: the cores shared among the jobs); a child's output
/// goes to `logs/NNNN.log`. Fails naming each failed shard and its log.
pub fn run_local(
    ctx: &Ctx,
    stage: StageId,
    inv: &Invocation,
    jobs: Option<usize>,
    threads: Option<usize>,
) -> Result<LocalSummary> {
    let t0 = Instant::now();
    let states = shard_states(ctx, stage)?;
    let todo: Vec<usize> = (0..states.len()).filter(|&i| states[i] != ShardState::Done).collect();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let jobs = jobs.unwrap_or(cores).max(1).min(todo.len().max(1));
    let threads = threads.unwrap_or((cores / jobs).max(1));
    let logs = logs_dir(ctx, stage);
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let mut queue = todo.iter().copied();
    let mut running: Vec<(usize, Child)> = Vec::new();
    let mut failed: Vec<String> = Vec::new();
    loop {
        while running.len() < jobs {
            let Some(i) = queue.next() else { break };
            let log = logs.join(format!("{i:04}.log"));
            let out = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
            let err = out.try_clone()?;
            let mut cmd = Command::new(&inv.exe);
            cmd.args(inv.args(stage, &i.to_string()))
                .current_dir(&inv.cwd)
                .stdin(Stdio::null())
                .stdout(out)
                .stderr(err)
                .env("RAYON_NUM_THREADS", threads.to_string());
            let child = cmd.spawn().with_context(|| format!("starting {} for shard {i}", inv.exe.display()))?;
            running.push((i, child));
        }
        if running.is_empty() {
            break;
        }
        let mut k = 0;
        let mut any_ended = false;
        while k < running.len() {
            if let Some(status) = running[k].1.try_wait()? {
                let (i, _) = running.swap_remove(k);
                any_ended = true;
                if !status.success() {
                    let log = logs.join(format!("{i:04}.log"));
                    failed.push(format!("shard {i} ({status}; {}: {})", log.display(), last_error_line(&log)));
                }
            } else {
                k += 1;
            }
        }
        if !any_ended {
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    if !failed.is_empty() {
        bail!("{} of {} shards of stage `{stage}` failed: {}", failed.len(), todo.len(), failed.join("; "));
    }
    Ok(LocalSummary { ran: todo.len(), already_done: states.len() - todo.len(), seconds: t0.elapsed().as_secs_f64() })
}

/// The last line of a log that says why a worker stopped (`error: …` and its causes).
fn last_error_line(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    match lines.iter().position(|l| l.starts_with("error:")) {
        Some(p) => lines[p..].iter().map(|l| l.trim()).collect::<Vec<_>>().join(" "),
        None => lines.last().map_or("(empty log)".to_string(), |l| l.to_string()),
    }
}

/// Options of the Slurm and Kubernetes executors.
#[derive(Clone, Debug, Default)]
pub struct ClusterOptions {
    /// At most this many shards at once (Slurm `--array=…%J`, Kubernetes `parallelism`).
    pub jobs: Option<usize>,
    /// CPUs per shard (Slurm `--cpus-per-task`, Kubernetes CPU request, worker threads).
    pub cpus_per_shard: Option<usize>,
    /// More `#SBATCH` options, e.g. `--partition=short`.
    pub sbatch_args: Vec<String>,
    /// Kubernetes: the container image holding isopipe on its PATH.
    pub image: String,
    /// Kubernetes: the PersistentVolumeClaim holding the project folder.
    pub claim: String,
}

/// Writes `shards/<stage>/slurm.sh`: an array job of one task per shard.
pub fn write_slurm_script(
    ctx: &Ctx,
    stage: StageId,
    inv: &Invocation,
    n: usize,
    opts: &ClusterOptions,
) -> Result<PathBuf> {
    let logs = absolute(&logs_dir(ctx, stage))?;
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let throttle = opts.jobs.map_or(String::new(), |j| format!("%{j}"));
    let mut s = String::new();
    s.push_str("#!/bin/bash\n");
    s.push_str(&format!(
        "# Written by `isopipe shard run --executor slurm`: one array task per shard of stage `{stage}`.\n"
    ));
    s.push_str(&format!("#SBATCH --job-name=isopipe-{stage}\n"));
    s.push_str(&format!("#SBATCH --array=0-{}{throttle}\n", n - 1));
    s.push_str(&format!("#SBATCH --chdir={}\n", inv.cwd.display()));
    s.push_str(&format!("#SBATCH --output={}/slurm-%A_%a.log\n", logs.display()));
    s.push_str(&format!("#SBATCH --cpus-per-task={}\n", opts.cpus_per_shard.unwrap_or(1)));
    for a in &opts.sbatch_args {
        if a.contains('\n') {
            bail!("--sbatch-arg `{a}`: one option per argument, without line breaks");
        }
        s.push_str(&format!("#SBATCH {a}\n"));
    }
    s.push_str("set -eu\n");
    // The worker's threads follow the CPUs Slurm gave the task, not the node's core count.
    s.push_str("export RAYON_NUM_THREADS=\"${SLURM_CPUS_PER_TASK:-1}\"\n");
    s.push_str(&inv.shell_command(&inv.exe.display().to_string(), stage, "SLURM_ARRAY_TASK_ID"));
    s.push('\n');
    let path = shards_dir(ctx, stage).join("slurm.sh");
    crate::io::write_atomic(&path, s.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// Submits the script with `sbatch`; returns the job id.
pub fn submit_slurm(script: &Path, cwd: &Path) -> Result<String> {
    let out = Command::new("sbatch")
        .arg("--parsable")
        .arg(script)
        .current_dir(cwd)
        .output()
        .context("running `sbatch` (is Slurm installed and on the PATH?)")?;
    if !out.status.success() {
        bail!("sbatch {} failed ({}): {}", script.display(), out.status, String::from_utf8_lossy(&out.stderr).trim());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    // `--parsable` prints `JOBID` or `JOBID;CLUSTER`.
    let id = text.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
        bail!("sbatch printed `{}`, not a job id", text.trim());
    }
    Ok(id)
}

/// Polls `squeue` until job `id` has no task left queued or running (at most `timeout`), then
/// checks every shard is done in the workspace, naming those that are not with their logs and,
/// where Slurm keeps accounting, `sacct`'s states.
pub fn wait_slurm(ctx: &Ctx, stage: StageId, id: &str, timeout: Option<Duration>) -> Result<()> {
    let t0 = Instant::now();
    loop {
        let out = Command::new("squeue").args(["-h", "-j", id, "-o", "%i %T"]).output().context("running `squeue`")?;
        let stderr = String::from_utf8_lossy(&out.stderr);
        let listed = String::from_utf8_lossy(&out.stdout).lines().any(|l| !l.trim().is_empty());
        if !out.status.success() && !stderr.contains("Invalid job id") {
            bail!("squeue -j {id} failed ({}): {}", out.status, stderr.trim());
        }
        if !listed {
            break;
        }
        if timeout.is_some_and(|t| t0.elapsed() > t) {
            bail!(
                "Slurm job {id} still queued or running after {:.0} s: see `squeue -j {id}`",
                t0.elapsed().as_secs_f64()
            );
        }
        std::thread::sleep(Duration::from_secs(1));
    }
    let states = shard_states(ctx, stage)?;
    let logs = absolute(&logs_dir(ctx, stage))?;
    let not_done: Vec<String> = states
        .iter()
        .enumerate()
        .filter(|(_, s)| **s != ShardState::Done)
        .map(|(i, s)| format!("{i} ({s:?}; {})", logs.join(format!("slurm-{id}_{i}.log")).display()))
        .collect();
    if !not_done.is_empty() {
        let sacct = Command::new("sacct")
            .args(["-n", "-P", "-j", id, "-o", "JobID,State,ExitCode"])
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).split_whitespace().collect::<Vec<_>>().join(" "))
            .filter(|s| !s.is_empty())
            .map_or(String::new(), |s| format!("; sacct: {s}"));
        bail!(
            "Slurm job {id} ended with {} shard(s) of stage `{stage}` not done: {}{sacct}",
            not_done.len(),
            not_done.join(", ")
        );
    }
    Ok(())
}

/// Writes `shards/<stage>/k8s-job.yaml`: an Indexed Job of one completion per shard. The
/// claim is mounted at the deepest folder holding the working folder, the configuration, the
/// workspace and the frames, at the same path, so that the workers see the paths of this
/// machine.
pub fn write_k8s_job(
    ctx: &Ctx,
    stage: StageId,
    inv: &Invocation,
    n: usize,
    plan_digest: &str,
    opts: &ClusterOptions,
) -> Result<PathBuf> {
    let mut paths = vec![inv.cwd.clone(), absolute(&ctx.ws.root)?];
    paths.push(absolute(&inv.cwd.join(&inv.config))?.parent().map(Path::to_path_buf).unwrap_or_default());
    if let Some(images) = &ctx.cfg.config.input.images {
        paths.push(absolute(&inv.cwd.join(ctx.cfg.resolve(images)))?);
    }
    let mount = common_ancestor(&paths);
    let q = |s: &str| serde_json::to_string(s).expect("strings serialise");
    let name = format!("isopipe-{}-{}", stage.name(), &plan_digest[..plan_digest.len().min(10)]);
    let cpus = opts.cpus_per_shard.unwrap_or(1);
    let command = inv.shell_command("isopipe", stage, "JOB_COMPLETION_INDEX");
    let y = format!(
        "# Written by `isopipe shard run --executor k8s`: one completion per shard of stage `{stage}`.\n\
         # Apply with `kubectl apply -f` this file; then `isopipe shard merge --stage {stage}`.\n\
         # The claim {claim} must hold {mount} as this machine sees it.\n\
         apiVersion: batch/v1\n\
         kind: Job\n\
         metadata:\n  name: {name}\n  labels:\n    app.kubernetes.io/name: isopipe\n    isopipe/stage: {stage}\n\
         spec:\n  completionMode: Indexed\n  completions: {n}\n  parallelism: {par}\n  backoffLimitPerIndex: 2\n  maxFailedIndexes: {n}\n\
         \x20 template:\n    spec:\n      restartPolicy: Never\n      containers:\n        - name: shard\n          image: {image}\n\
         \x20         workingDir: {cwd}\n          command:\n            - \"sh\"\n            - \"-c\"\n            - {cmd}\n\
         \x20         env:\n            - name: RAYON_NUM_THREADS\n              value: \"{cpus}\"\n\
         \x20         resources:\n            requests:\n              cpu: \"{cpus}\"\n\
         \x20         volumeMounts:\n            - name: project\n              mountPath: {mountq}\n\
         \x20     volumes:\n        - name: project\n          persistentVolumeClaim:\n            claimName: {claimq}\n",
        claim = opts.claim,
        mount = mount.display(),
        par = opts.jobs.unwrap_or(n).min(n),
        image = q(&opts.image),
        cwd = q(&inv.cwd.display().to_string()),
        cmd = q(&command),
        mountq = q(&mount.display().to_string()),
        claimq = q(&opts.claim),
    );
    let path = shards_dir(ctx, stage).join("k8s-job.yaml");
    crate::io::write_atomic(&path, y.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

fn absolute(p: &Path) -> Result<PathBuf> {
    let a = std::path::absolute(p).with_context(|| format!("making {} absolute", p.display()))?;
    // Resolve `..` where the folder exists, so the common ancestor is a real folder.
    Ok(a.canonicalize().unwrap_or(a))
}

fn common_ancestor(paths: &[PathBuf]) -> PathBuf {
    let mut it = paths.iter();
    let Some(first) = it.next() else { return PathBuf::from("/") };
    let mut common: Vec<_> = first.components().collect();
    for p in it {
        let c: Vec<_> = p.components().collect();
        let k = common.iter().zip(&c).take_while(|(a, b)| a == b).count();
        common.truncate(k);
    }
    let out: PathBuf = common.iter().collect();
    if out.as_os_str().is_empty() {
        PathBuf::from("/")
    } else {
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shell_words_survive_quoting() {
        assert_eq!(sh_quote("pipeline.toml"), "pipeline.toml");
        assert_eq!(sh_quote("my dir/it's.toml"), "'my dir/it'\\''s.toml'");
        let inv = Invocation {
            exe: "/opt/isopipe".into(),
            config: "a b/pipeline.toml".into(),
            workspace: None,
            cwd: "/w".into(),
        };
        let c = inv.shell_command("/opt/isopipe", StageId::Matches, "SLURM_ARRAY_TASK_ID");
        assert_eq!(
            c,
            "exec /opt/isopipe -q shard run -c 'a b/pipeline.toml' --stage matches --index \"$SLURM_ARRAY_TASK_ID\""
        );
    }

    #[test]
    fn common_ancestor_of_paths() {
        let p = |s: &str| PathBuf::from(s);
        assert_eq!(common_ancestor(&[p("/data/proj/work"), p("/data/proj/frames"), p("/data/proj")]), p("/data/proj"));
        assert_eq!(common_ancestor(&[p("/a/b"), p("/c")]), p("/"));
    }
}
