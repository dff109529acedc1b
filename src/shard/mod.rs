//! Sharded stages: a data-parallel stage (features per chunk of frames, matches per tile of
//! pairs) split into deterministic, file-backed shards that any number of processes or
//! machines sharing the workspace folder run, then merged into the stage's artifacts and
//! manifest exactly as a run in one process writes them.
//!
//! ```text
//! WORKSPACE/shards/<stage>/
//!   plan.json             the stage's fingerprint and each shard's work (written atomically)
//!   0003/result.json      a done shard: its outcome, the fingerprint and plan it ran under
//!   0003/…                files the shard produced for the stage (features: NNNNN.feat)
//!   .0003.tmp-PID-N/      a shard being run (renamed to 0003/ when complete)
//!   logs/                 executor logs (local: NNNN.log, Slurm: slurm-JOB_TASK.log)
//!   slurm.sh  k8s-job.yaml
//! ```
//! A stage's single-process run is one shard run into the stage folder and merged
//! ([`run_in_process`]), so both paths share one code path.

pub mod executor;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::stages::{complete_stage, state_text, unfresh_upstream, Ctx, Stage, StageId, StageOutput};
use crate::workspace::TOOL_VERSION;

/// A stage whose work splits into independent shards.
pub trait ShardedStage: Stage {
    /// One shard's work (frame indices, pair indices), stored in the plan.
    type Work: Serialize + DeserializeOwned;
    /// What a shard produced, stored in its `result.json`.
    type Outcome: Serialize + DeserializeOwned;

    /// The stage's work split into `shards` non-empty parts, the same for the same inputs.
    fn split(&self, ctx: &Ctx, shards: usize) -> Result<Vec<Self::Work>>;

    /// Does one shard's work; files for the stage go into `dir`.
    fn run_shard(&self, ctx: &Ctx, work: &Self::Work, dir: &Path) -> Result<Self::Outcome>;

    /// The files of `dir` an outcome lists (relative name, blake3 hex): they become the
    /// stage's artifacts under the same names.
    fn shard_files(&self, outcome: &Self::Outcome) -> Vec<(String, String)>;

    /// The stage's artifacts (written into its folder) and report from every shard's outcome,
    /// in shard order.
    fn merge(&self, ctx: &Ctx, outcomes: Vec<Self::Outcome>) -> Result<StageOutput>;
}

/// The stage's run in this process: all its work as one shard written straight into the stage
/// folder, merged as a sharded run is.
pub fn run_in_process<S: ShardedStage>(stage: &S, ctx: &Ctx, id: StageId) -> Result<StageOutput> {
    let mut work = stage.split(ctx, 1)?;
    let outcome = stage.run_shard(ctx, &work.remove(0), &ctx.ws.stage_dir(id.name()))?;
    stage.merge(ctx, vec![outcome])
}

/// `WORKSPACE/shards/<stage>/plan.json`.
#[derive(Serialize, Deserialize)]
struct Plan<W> {
    stage: String,
    tool_version: String,
    /// The stage's fingerprint when planned: shards and merge refuse to run under another.
    fingerprint: String,
    shards: Vec<W>,
}

/// `WORKSPACE/shards/<stage>/NNNN/result.json`.
#[derive(Serialize, Deserialize)]
struct ShardResult<O> {
    stage: String,
    index: usize,
    fingerprint: String,
    /// blake3 of the plan.json the shard ran from: a re-plan with other shard boundaries
    /// makes earlier shards stale even under the same fingerprint.
    plan_digest: String,
    seconds: f64,
    /// The shard's peak resident memory (MiB), where the system reports it: the process's
    /// high-water mark reset when the shard started. Absent in results of earlier versions.
    #[serde(default)]
    peak_rss_mib: Option<f64>,
    outcome: O,
}

/// The shardable stages.
pub const SHARDABLE: [StageId; 2] = [StageId::Features, StageId::Matches];

pub fn shards_dir(ctx: &Ctx, stage: StageId) -> PathBuf {
    ctx.ws.root.join("shards").join(stage.name())
}
fn plan_path(ctx: &Ctx, stage: StageId) -> PathBuf {
    shards_dir(ctx, stage).join("plan.json")
}
fn shard_dir(ctx: &Ctx, stage: StageId, index: usize) -> PathBuf {
    shards_dir(ctx, stage).join(format!("{index:04}"))
}
pub fn logs_dir(ctx: &Ctx, stage: StageId) -> PathBuf {
    shards_dir(ctx, stage).join("logs")
}

/// What `plan` did.
pub struct PlanSummary {
    pub shards: usize,
    pub fingerprint: String,
    /// An identical plan was there: kept with its done shards.
    pub kept: bool,
    pub path: PathBuf,
}

/// A shard's state against the current plan.
#[derive(Clone, Debug, PartialEq)]
pub enum ShardState {
    Done,
    Missing,
    /// Its result is unreadable (`why`).
    Damaged(String),
    /// Produced under another fingerprint or plan.
    Stale {
        fingerprint: String,
    },
}

/// Calls `f` with the stage's [`ShardedStage`] implementation.
macro_rules! with_sharded {
    ($id:expr, |$s:ident| $body:expr) => {
        match $id {
            StageId::Features => {
                let $s = &crate::stages::features::FeaturesStage;
                $body
            }
            StageId::Matches => {
                let $s = &crate::stages::matches::MatchesStage;
                $body
            }
            other => bail!(
                "stage `{other}` is not sharded: the data-parallel stages are {}",
                SHARDABLE.map(|s| s.name()).join(", ")
            ),
        }
    };
}

/// The stage's current fingerprint, its upstream stages complete and fresh (else an error
/// saying which to rerun).
fn fresh_fingerprint(ctx: &Ctx, stage: StageId, what: &str) -> Result<(crate::workspace::Dependencies, String)> {
    if !SHARDABLE.contains(&stage) {
        bail!(
            "stage `{stage}` is not sharded: the data-parallel stages are {}",
            SHARDABLE.map(|s| s.name()).join(", ")
        );
    }
    let pending = unfresh_upstream(ctx, stage)?;
    if !pending.is_empty() {
        let list: Vec<String> = pending.iter().map(|(s, st)| format!("`{s}` is {}", state_text(st))).collect();
        bail!(
            "cannot {what} stage `{stage}`: its upstream stages must be complete and fresh, but {}: run `isopipe run --until {}` first",
            list.join(", "),
            pending.last().map(|(s, _)| s.name()).unwrap_or("ingest")
        );
    }
    if crate::stages::stage(stage).needs_frames() && !ctx.has_images() {
        bail!("stage `{stage}` has nothing to shard: the configuration has no [input] images");
    }
    let deps = ctx.dependencies(stage)?;
    let fp = deps.fingerprint(stage.name());
    Ok((deps, fp))
}

/// `isopipe shard plan`: splits the stage into `shards` and writes the plan atomically. An
/// identical plan already there is kept, with its done shards; another replaces it and every
/// shard of the old one.
pub fn plan(ctx: &Ctx, stage: StageId, shards: usize) -> Result<PlanSummary> {
    if shards == 0 {
        bail!("--shards must be at least 1");
    }
    let (_, fingerprint) = fresh_fingerprint(ctx, stage, "plan")?;
    with_sharded!(stage, |s| {
        let work = s.split(ctx, shards)?;
        let plan = Plan { stage: stage.name().into(), tool_version: TOOL_VERSION.into(), fingerprint, shards: work };
        let bytes = serde_json::to_vec_pretty(&plan).context("serialising the plan")?;
        let path = plan_path(ctx, stage);
        let kept = std::fs::read(&path).is_ok_and(|old| old == bytes);
        if !kept {
            let dir = shards_dir(ctx, stage);
            // The old plan's shards would be stale anyway; removing them frees the space.
            match std::fs::remove_dir_all(&dir) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(e).with_context(|| format!("removing the old shards in {}", dir.display())),
            }
            crate::io::write_atomic(&path, &bytes).with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(PlanSummary { shards, fingerprint: plan.fingerprint, kept, path })
    })
}

fn read_plan<W: DeserializeOwned>(ctx: &Ctx, stage: StageId) -> Result<(Plan<W>, String)> {
    let path = plan_path(ctx, stage);
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            bail!(
                "no shard plan for stage `{stage}` ({}): run `isopipe shard plan --stage {stage} --shards N` first",
                path.display()
            )
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let plan: Plan<W> = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: damaged; plan again with `isopipe shard plan`", path.display()))?;
    if plan.stage != stage.name() {
        bail!("{}: a plan of stage `{}`, not `{stage}`", path.display(), plan.stage);
    }
    Ok((plan, blake3::hash(&bytes).to_hex().to_string()))
}

/// The plan, checked against the stage's fingerprint now.
fn current_plan<W: DeserializeOwned>(ctx: &Ctx, stage: StageId, what: &str) -> Result<(Plan<W>, String)> {
    let (plan, digest) = read_plan::<W>(ctx, stage)?;
    let deps = ctx.dependencies(stage)?;
    if deps.fingerprint(stage.name()) != plan.fingerprint {
        bail!(
            "cannot {what}: the shard plan of stage `{stage}` ({}) was made under fingerprint {}, but the stage's inputs or configuration changed since: plan again with `isopipe shard plan --stage {stage} --shards {}`",
            plan_path(ctx, stage).display(),
            short(&plan.fingerprint),
            plan.shards.len()
        );
    }
    Ok((plan, digest))
}

fn short(h: &str) -> &str {
    &h[..h.len().min(12)]
}

fn read_result<O: DeserializeOwned>(
    ctx: &Ctx,
    stage: StageId,
    index: usize,
    plan_fp: &str,
    plan_digest: &str,
) -> (ShardState, Option<ShardResult<O>>) {
    let path = shard_dir(ctx, stage, index).join("result.json");
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return (ShardState::Missing, None),
        Err(e) => return (ShardState::Damaged(format!("{}: {e}", path.display())), None),
    };
    match serde_json::from_slice::<ShardResult<O>>(&bytes) {
        Err(e) => (ShardState::Damaged(format!("{}: {e}", path.display())), None),
        Ok(r) if r.fingerprint != plan_fp || r.plan_digest != plan_digest || r.index != index => {
            (ShardState::Stale { fingerprint: r.fingerprint }, None)
        }
        Ok(r) => (ShardState::Done, Some(r)),
    }
}

/// Each shard's state against the current plan (which must exist).
pub fn shard_states(ctx: &Ctx, stage: StageId) -> Result<Vec<ShardState>> {
    with_sharded!(stage, |s| states_of(s, ctx, stage))
}

fn states_of<S: ShardedStage>(_s: &S, ctx: &Ctx, stage: StageId) -> Result<Vec<ShardState>> {
    let (plan, digest) = read_plan::<S::Work>(ctx, stage)?;
    Ok((0..plan.shards.len())
        .map(|i| read_result::<serde::de::IgnoredAny>(ctx, stage, i, &plan.fingerprint, &digest).0)
        .collect())
}

/// The number of shards of the stage's current plan and the plan's digest, the plan checked
/// against the stage's fingerprint now.
pub fn current_plan_info(ctx: &Ctx, stage: StageId) -> Result<(usize, String)> {
    with_sharded!(stage, |s| plan_info_of(s, ctx, stage))
}

fn plan_info_of<S: ShardedStage>(_s: &S, ctx: &Ctx, stage: StageId) -> Result<(usize, String)> {
    let (plan, digest) = current_plan::<S::Work>(ctx, stage, "run the shards")?;
    Ok((plan.shards.len(), digest))
}

/// What `run_one` did.
#[derive(Debug, PartialEq)]
pub enum RunOutcome {
    Ran {
        seconds: f64,
        /// Peak resident memory of the shard's run (MiB), where known.
        peak_rss_mib: Option<f64>,
    },
    /// The shard was done under the current plan: nothing to do.
    AlreadyDone,
}

/// `isopipe shard run --index I`: runs one shard in a private folder and renames it into place
/// when complete; a shard already done under the current plan is left as it is.
pub fn run_one(ctx: &Ctx, stage: StageId, index: usize) -> Result<RunOutcome> {
    with_sharded!(stage, |s| run_one_of(s, ctx, stage, index))
}

fn run_one_of<S: ShardedStage>(s: &S, ctx: &Ctx, stage: StageId, index: usize) -> Result<RunOutcome> {
    let (mut plan, digest) = current_plan::<S::Work>(ctx, stage, &format!("run shard {index}"))?;
    let n = plan.shards.len();
    if index >= n {
        bail!("--index {index}: the plan of stage `{stage}` has {n} shards (indices 0 to {})", n - 1);
    }
    let done = |ctx: &Ctx| read_result::<serde::de::IgnoredAny>(ctx, stage, index, &plan.fingerprint, &digest).0;
    if done(ctx) == ShardState::Done {
        return Ok(RunOutcome::AlreadyDone);
    }
    let root = shards_dir(ctx, stage);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
    let tmp = root.join(format!(".{index:04}.tmp-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let t0 = Instant::now();
    let peak_known = crate::memory::reset_peak();
    let work = plan.shards.swap_remove(index);
    let outcome = match s.run_shard(ctx, &work, &tmp) {
        Ok(o) => o,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e.context(format!("shard {index} of stage `{stage}` failed")));
        }
    };
    let result = ShardResult {
        stage: stage.name().into(),
        index,
        fingerprint: plan.fingerprint.clone(),
        plan_digest: digest.clone(),
        seconds: t0.elapsed().as_secs_f64(),
        peak_rss_mib: crate::memory::peak_rss_mib().filter(|_| peak_known).map(|p| (p * 10.0).round() / 10.0),
        outcome,
    };
    let bytes = crate::io::json::to_json(&result, false)
        .with_context(|| format!("shard {index} of stage `{stage}`: serialising its result"))?;
    crate::io::write_atomic(&tmp.join("result.json"), &bytes)
        .with_context(|| format!("writing {}", tmp.join("result.json").display()))?;
    let dest = shard_dir(ctx, stage, index);
    if dest.exists() {
        if done(ctx) == ShardState::Done {
            // Another process finished the same shard meanwhile: its result is as good.
            let _ = std::fs::remove_dir_all(&tmp);
            return Ok(RunOutcome::AlreadyDone);
        }
        // A stale or damaged result of an earlier plan: moved aside first, since a folder
        // cannot be renamed onto a non-empty one.
        let old = root.join(format!(".{index:04}.old-{}-{nanos}", std::process::id()));
        std::fs::rename(&dest, &old).with_context(|| format!("moving {} aside", dest.display()))?;
        let _ = std::fs::remove_dir_all(&old);
    }
    if let Err(e) = std::fs::rename(&tmp, &dest) {
        let _ = std::fs::remove_dir_all(&tmp);
        if done(ctx) == ShardState::Done {
            return Ok(RunOutcome::AlreadyDone);
        }
        return Err(e).with_context(|| format!("renaming the finished shard into {}", dest.display()));
    }
    Ok(RunOutcome::Ran { seconds: result.seconds, peak_rss_mib: result.peak_rss_mib })
}

/// What `merge` did.
pub struct MergeSummary {
    pub shards: usize,
    pub seconds: f64,
    /// The largest peak resident memory of any shard (MiB), where the shards report one.
    pub max_shard_peak_rss_mib: Option<f64>,
}

/// `isopipe shard merge`: every shard done under the current plan (else an error naming the
/// missing, damaged and stale ones), their files checked and linked into the stage folder, and
/// the stage's artifacts, report and manifest written as a run in one process writes them.
pub fn merge(ctx: &Ctx, stage: StageId) -> Result<MergeSummary> {
    with_sharded!(stage, |s| merge_of(s, ctx, stage))
}

fn merge_of<S: ShardedStage>(s: &S, ctx: &Ctx, stage: StageId) -> Result<MergeSummary> {
    let t0 = Instant::now();
    let (deps, _) = fresh_fingerprint(ctx, stage, "merge")?;
    let (plan, digest) = current_plan::<S::Work>(ctx, stage, "merge")?;
    let n = plan.shards.len();
    let mut results = Vec::with_capacity(n);
    let mut missing = Vec::new();
    let mut damaged = Vec::new();
    let mut stale = Vec::new();
    for i in 0..n {
        match read_result::<S::Outcome>(ctx, stage, i, &plan.fingerprint, &digest) {
            (ShardState::Done, Some(r)) => results.push(r),
            (ShardState::Missing, _) => missing.push(i.to_string()),
            (ShardState::Damaged(why), _) => damaged.push(format!("{i} ({why})")),
            (ShardState::Stale { fingerprint }, _) => stale.push(format!(
                "{i} (produced under fingerprint {} or another plan; the plan's is {})",
                short(&fingerprint),
                short(&plan.fingerprint)
            )),
            (ShardState::Done, None) => unreachable!("a done shard has its result"),
        }
    }
    if !(missing.is_empty() && damaged.is_empty() && stale.is_empty()) {
        let mut parts = Vec::new();
        if !missing.is_empty() {
            parts.push(format!("not run or not finished: {}", missing.join(", ")));
        }
        if !damaged.is_empty() {
            parts.push(format!("damaged: {}", damaged.join("; ")));
        }
        if !stale.is_empty() {
            parts.push(format!("stale: {}", stale.join("; ")));
        }
        bail!(
            "cannot merge stage `{stage}`: {} of {n} shards are not complete under the current plan ({}); run them with `isopipe shard run --stage {stage} --index I` (or `isopipe shard run --stage {stage}` for all)",
            missing.len() + damaged.len() + stale.len(),
            parts.join("; ")
        );
    }
    // Every listed file must be there as the shard hashed it before the stage folder goes.
    let mut files = Vec::new();
    for r in &results {
        let dir = shard_dir(ctx, stage, r.index);
        for (rel, hash) in s.shard_files(&r.outcome) {
            // A plain file name: a damaged result must not reach outside the two folders.
            let plain =
                matches!(Path::new(&rel).components().collect::<Vec<_>>()[..], [std::path::Component::Normal(_)]);
            if !plain || rel.starts_with('.') || rel == "manifest.json" || rel == "report.json" {
                bail!(
                    "shard {}: {}: lists the file `{rel}`, not a plain artifact name; rerun the shard",
                    r.index,
                    dir.join("result.json").display()
                );
            }
            let src = dir.join(&rel);
            let bytes = std::fs::read(&src).with_context(|| format!("shard {}: reading {}", r.index, src.display()))?;
            if blake3::hash(&bytes).to_hex().as_str() != hash {
                bail!(
                    "shard {}: {} changed since the shard wrote it: rerun it (remove {} and `isopipe shard run --stage {stage} --index {}`)",
                    r.index,
                    src.display(),
                    dir.display(),
                    r.index
                );
            }
            files.push((src, rel));
        }
    }
    let stage_dir = ctx
        .ws
        .begin_stage(stage.name())
        .with_context(|| format!("preparing {}", ctx.ws.stage_dir(stage.name()).display()))?;
    for (src, rel) in &files {
        link_or_copy(src, &stage_dir.join(rel))?;
    }
    let shard_seconds: Vec<f64> = results.iter().map(|r| r.seconds).collect();
    let shard_peaks: Vec<Option<f64>> = results.iter().map(|r| r.peak_rss_mib).collect();
    let mut out = s
        .merge(ctx, results.into_iter().map(|r| r.outcome).collect())
        .with_context(|| format!("merging stage `{stage}`"))?;
    if let serde_json::Value::Object(m) = &mut out.report {
        m.insert(
            "shards".into(),
            serde_json::json!({ "count": n, "seconds": shard_seconds, "peak_rss_mib": shard_peaks }),
        );
    }
    let seconds = t0.elapsed().as_secs_f64();
    complete_stage(ctx, stage, deps, out, seconds)?;
    let max_shard_peak_rss_mib = shard_peaks.iter().flatten().copied().reduce(f64::max);
    Ok(MergeSummary { shards: n, seconds, max_shard_peak_rss_mib })
}

/// A hard link where the file system allows one (no second copy of every feature file), a
/// copy otherwise; the shard keeps its file, so a failed merge can be repeated.
fn link_or_copy(src: &Path, dest: &Path) -> Result<()> {
    if std::fs::hard_link(src, dest).is_ok() {
        return Ok(());
    }
    let bytes = std::fs::read(src).with_context(|| format!("reading {}", src.display()))?;
    crate::io::write_atomic(dest, &bytes).with_context(|| format!("writing {}", dest.display()))
}

/// `0..n` in `parts` contiguous, non-empty runs of sizes differing by at most one.
pub fn contiguous_chunks(n: usize, parts: usize, what: &str) -> Result<Vec<Vec<usize>>> {
    if parts == 0 {
        bail!("at least one shard");
    }
    if n == 0 && parts == 1 {
        // Nothing to split: the stage's own run decides what no work means.
        return Ok(vec![Vec::new()]);
    }
    if parts > n {
        bail!("{parts} shards for {n} {what}: at most {n} (one {} per shard)", what.trim_end_matches('s'));
    }
    let mut out = Vec::with_capacity(parts);
    let mut start = 0;
    for k in 0..parts {
        let len = n / parts + usize::from(k < n % parts);
        out.push((start..start + len).collect());
        start += len;
    }
    Ok(out)
}

/// Items at 2-D points split into `parts` compact tiles of nearly equal counts: recursive
/// bisection along the wider extent, with ties broken by item index so the tiling depends on
/// the points alone. Each tile's indices are sorted.
pub fn spatial_tiles(points: &[[f64; 2]], parts: usize, what: &str) -> Result<Vec<Vec<usize>>> {
    if parts == 0 {
        bail!("at least one shard");
    }
    if points.is_empty() && parts == 1 {
        return Ok(vec![Vec::new()]);
    }
    if parts > points.len() {
        bail!("{parts} shards for {} {what}: at most {}", points.len(), points.len());
    }
    if let Some(i) = points.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
        bail!("{what} {i} has no finite position to tile by");
    }
    let mut out = Vec::with_capacity(parts);
    bisect(points, (0..points.len()).collect(), parts, &mut out);
    for t in &mut out {
        t.sort_unstable();
    }
    Ok(out)
}

fn bisect(points: &[[f64; 2]], mut items: Vec<usize>, parts: usize, out: &mut Vec<Vec<usize>>) {
    if parts == 1 {
        out.push(items);
        return;
    }
    let extent = |axis: usize| {
        let (lo, hi) = items.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &i| {
            (lo.min(points[i][axis]), hi.max(points[i][axis]))
        });
        hi - lo
    };
    let axis = if extent(0) >= extent(1) { 0 } else { 1 };
    items.sort_by(|&a, &b| points[a][axis].total_cmp(&points[b][axis]).then(a.cmp(&b)));
    let left_parts = parts / 2;
    // Items in proportion to the parts on each side, every side at least one item per part.
    let cut = (items.len() * left_parts / parts).clamp(left_parts, items.len() - (parts - left_parts));
    let right = items.split_off(cut);
    bisect(points, items, left_parts, out);
    bisect(points, right, parts - left_parts, out);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_everything_once_in_order() {
        let c = contiguous_chunks(11, 4, "frames").unwrap();
        assert_eq!(c.iter().map(Vec::len).collect::<Vec<_>>(), vec![3, 3, 3, 2]);
        assert_eq!(c.concat(), (0..11).collect::<Vec<_>>());
        assert!(contiguous_chunks(3, 4, "frames").unwrap_err().to_string().contains("at most 3"));
        // The single-process run of an empty stage is one empty shard.
        assert_eq!(contiguous_chunks(0, 1, "frames").unwrap(), vec![Vec::<usize>::new()]);
        assert_eq!(spatial_tiles(&[], 1, "pairs").unwrap(), vec![Vec::<usize>::new()]);
    }

    #[test]
    fn tiles_are_compact_balanced_and_deterministic() {
        // Two strips of 10 points: 4 tiles are the strips' halves.
        let pts: Vec<[f64; 2]> = (0..20).map(|i| [(i % 10) as f64 * 100.0, (i / 10) as f64 * 50.0]).collect();
        let t = spatial_tiles(&pts, 4, "pairs").unwrap();
        assert_eq!(t, spatial_tiles(&pts, 4, "pairs").unwrap());
        assert_eq!(t.iter().map(Vec::len).collect::<Vec<_>>(), vec![5, 5, 5, 5]);
        let mut all = t.concat();
        all.sort_unstable();
        assert_eq!(all, (0..20).collect::<Vec<_>>());
        for tile in &t {
            let xs: Vec<f64> = tile.iter().map(|&i| pts[i][0]).collect();
            let span =
                xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - xs.iter().cloned().fold(f64::INFINITY, f64::min);
            assert!(span <= 400.0, "tile {tile:?} spans {span} m");
        }
        // Uneven counts still give non-empty tiles.
        let t = spatial_tiles(&pts[..7], 7, "pairs").unwrap();
        assert!(t.iter().all(|x| x.len() == 1));
        assert!(spatial_tiles(&[[f64::NAN, 0.0]], 1, "pairs").is_err());
    }
}
