//! Sharded stages: features and matches of a small rendered block split into shards, run by
//! the local, Kubernetes-manifest and Slurm executors, merged, and compared byte for byte with
//! the run in one process (artifacts, the manifests' output digests, the tracks after them).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::util::{isopipe, json, ok};

/// The rendered fixture block at 1/25 of its resolution with fewer keypoints, so that a
/// test's two matchings take seconds.
fn small_block(dir: &Path) -> PathBuf {
    let b = dir.join("blk");
    ok(&isopipe(&[
        "simulate",
        "--preset",
        "rendered_small",
        "--render",
        "--scale",
        "25",
        "--out",
        b.to_str().unwrap(),
        "-q",
    ]));
    let cfg = b.join("pipeline.toml");
    let text = std::fs::read_to_string(&cfg).unwrap();
    let mut t = text.clone();
    for (from, to) in [
        ("max_keypoints = 16000", "max_keypoints = 1500"),
        ("min_keypoints = 2000", "min_keypoints = 600"),
        ("coarse_keypoints = 1500", "coarse_keypoints = 600"),
    ] {
        assert!(t.contains(from), "{from} in {text}");
        t = t.replace(from, to);
    }
    std::fs::write(&cfg, t).unwrap();
    cfg
}

/// Runs isopipe in `cwd` (the executors' workers start there too).
fn isopipe_in(cwd: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_isopipe"));
    c.args(args).current_dir(cwd);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("isopipe runs")
}

fn fails_with(out: &Output, needles: &[&str]) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(
        out.status.code(),
        Some(2),
        "must fail\nstdout: {}\nstderr: {err}",
        String::from_utf8_lossy(&out.stdout)
    );
    for n in needles {
        assert!(err.contains(n), "`{n}` not in:\n{err}");
    }
    err
}

/// Every file of the stages' folders (report.json aside: timings) by relative path.
fn snapshot(ws: &Path, stages: &[&str]) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for s in stages {
        for e in std::fs::read_dir(ws.join(s)).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            if name == "report.json" || name == "manifest.json" {
                continue;
            }
            out.insert(format!("{s}/{name}"), std::fs::read(&p).unwrap());
        }
    }
    out
}

/// A manifest without its report's hash (the report holds timings): what downstream stages
/// and `status` see of it.
fn manifest_sans_report(ws: &Path, stage: &str) -> serde_json::Value {
    let mut m = json(&ws.join(stage).join("manifest.json"));
    m["artifacts"].as_object_mut().unwrap().remove("report.json");
    m
}

fn states(ws_cfg_dir: &Path, c: &str) -> BTreeMap<String, String> {
    ok(&isopipe_in(ws_cfg_dir, &["status", "-c", c], &[]))
        .lines()
        .take(8)
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            Some((w.next()?.to_string(), w.next()?.trim_end_matches(':').to_string()))
        })
        .collect()
}

/// The single-process reference: stages up to tracks, their files and manifests.
struct Reference {
    files: BTreeMap<String, Vec<u8>>,
    manifests: BTreeMap<String, serde_json::Value>,
}

fn reference(blk: &Path) -> Reference {
    ok(&isopipe_in(blk, &["run", "-q", "-c", "pipeline.toml", "--until", "tracks"], &[]));
    let ws = blk.join("work");
    let stages = ["features", "matches", "tracks"];
    let r = Reference {
        files: snapshot(&ws, &stages),
        manifests: stages.iter().map(|s| (s.to_string(), manifest_sans_report(&ws, s))).collect(),
    };
    assert!(r.files.keys().filter(|k| k.ends_with(".feat")).count() == 11, "{:?}", r.files.keys());
    assert!(r.files["tracks/observations.csv"].len() > 1000, "the block has tie points");
    r
}

/// After merging `stage`: its files and manifest are the reference's, and every stage after
/// it up to tracks is still fresh (its output digest did not change).
fn assert_identical(blk: &Path, r: &Reference, stage: &str) {
    let ws = blk.join("work");
    let now = snapshot(&ws, &[stage]);
    let want: BTreeMap<_, _> = r.files.iter().filter(|(k, _)| k.starts_with(&format!("{stage}/"))).collect();
    assert_eq!(now.keys().collect::<Vec<_>>(), want.keys().copied().collect::<Vec<_>>());
    for (k, v) in &now {
        assert!(v == want[k], "{k} differs from the single-process run");
    }
    assert_eq!(manifest_sans_report(&ws, stage), r.manifests[stage], "{stage}/manifest.json");
    let st = states(blk, "pipeline.toml");
    for s in ["ingest", "features", "pairs", "matches", "tracks"] {
        assert_eq!(st[s], "fresh", "{s} after merging {stage}: {st:?}");
    }
}

/// The tracks recomputed from the merged matches are the reference's, byte for byte.
fn assert_tracks_identical(blk: &Path, r: &Reference) {
    ok(&isopipe_in(blk, &["run", "-q", "-c", "pipeline.toml", "--only", "tracks"], &[]));
    let csv = std::fs::read(blk.join("work/tracks/observations.csv")).unwrap();
    assert!(csv == r.files["tracks/observations.csv"], "tracks differ from the single-process run");
}

#[test]
fn shards_run_locally_and_from_the_k8s_manifest_merge_byte_identical_to_one_process() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_block(d.path());
    let blk = cfg.parent().unwrap().to_path_buf();
    let ws = blk.join("work");
    let run = |args: &[&str]| ok(&isopipe_in(&blk, args, &[]));
    let fail = |args: &[&str], needles: &[&str]| fails_with(&isopipe_in(&blk, args, &[]), needles);
    let c = "pipeline.toml";

    // Upstream stages must be fresh before planning.
    fail(&["shard", "plan", "-c", c, "--stage", "features", "--shards", "3"], &["upstream", "`ingest` is missing"]);
    fail(&["shard", "plan", "-c", c, "--stage", "tracks", "--shards", "3"], &["not sharded", "features, matches"]);
    let r = reference(&blk);

    // Features in 3 chunks: one shard by hand (then a no-op), the others by the local executor.
    fail(&["shard", "plan", "-c", c, "--stage", "features", "--shards", "12"], &["at most 11"]);
    run(&["shard", "plan", "-c", c, "--stage", "features", "--shards", "3"]);
    let plan = json(&ws.join("shards/features/plan.json"));
    let chunks: Vec<Vec<u64>> = serde_json::from_value(plan["shards"].clone()).unwrap();
    assert_eq!(chunks, vec![vec![0, 1, 2, 3], vec![4, 5, 6, 7], vec![8, 9, 10]]);
    fail(&["shard", "merge", "-c", c, "--stage", "features"], &["3 of 3 shards", "not run or not finished: 0, 1, 2"]);
    let out = run(&["shard", "run", "-c", c, "--stage", "features", "--index", "1"]);
    assert!(out.contains("shard 1 ran"), "{out}");
    if cfg!(target_os = "linux") {
        assert!(out.contains("peak resident memory"), "{out}");
    }
    let done = std::fs::read(ws.join("shards/features/0001/result.json")).unwrap();
    assert!(run(&["shard", "run", "-c", c, "--stage", "features", "--index", "1"]).contains("done already"));
    assert_eq!(std::fs::read(ws.join("shards/features/0001/result.json")).unwrap(), done, "a no-op");
    fail(&["shard", "run", "-c", c, "--stage", "features", "--index", "3"], &["has 3 shards"]);
    fail(&["shard", "merge", "-c", c, "--stage", "features"], &["2 of 3 shards", "not run or not finished: 0, 2"]);
    let out = run(&["shard", "run", "-c", c, "--stage", "features", "--jobs", "2"]);
    assert!(out.contains("2 shard(s) ran") && out.contains("1 done already"), "{out}");
    assert!(ws.join("shards/features/logs/0000.log").exists() && !ws.join("shards/features/logs/0001.log").exists());
    // Re-planning the same way keeps the done shards.
    assert!(run(&["shard", "plan", "-c", c, "--stage", "features", "--shards", "3"]).contains("kept"));
    assert!(run(&["shard", "status", "-c", c, "--stage", "features"]).contains("3 of 3 shards done"));
    // A configuration change after planning: shards and merge refuse the stale plan.
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("max_keypoints = 1500", "max_keypoints = 1400")).unwrap();
    fail(&["shard", "run", "-c", c, "--stage", "features", "--index", "0"], &["changed since", "plan again"]);
    fail(&["shard", "merge", "-c", c, "--stage", "features"], &["changed since"]);
    std::fs::write(&cfg, &text).unwrap();
    run(&["shard", "merge", "-c", c, "--stage", "features"]);
    assert_identical(&blk, &r, "features");
    let rep = json(&ws.join("features/report.json"));
    assert_eq!(rep["shards"]["count"], 3);
    assert_eq!(rep["frames"], 11);
    // Each shard's own peak resident memory (Linux reports it): a process's, so above 1 MiB.
    let peaks = rep["shards"]["peak_rss_mib"].as_array().expect("peak_rss_mib per shard");
    assert_eq!(peaks.len(), 3);
    if cfg!(target_os = "linux") {
        assert!(peaks.iter().all(|p| p.as_f64().is_some_and(|p| p > 1.0 && p < 64.0 * 1024.0)), "{peaks:?}");
    }

    // Matches in 4 spatial tiles; a shard reads only its tile's frames.
    run(&["shard", "plan", "-c", c, "--stage", "matches", "--shards", "4"]);
    let tiles: Vec<Vec<usize>> =
        serde_json::from_value(json(&ws.join("shards/matches/plan.json"))["shards"].clone()).unwrap();
    let pairs: Vec<(usize, usize, f64)> =
        serde_json::from_value(json(&ws.join("pairs/pairs.json"))["pairs"].clone()).unwrap();
    let mut all: Vec<usize> = tiles.concat();
    all.sort_unstable();
    assert_eq!(all, (0..pairs.len()).collect::<Vec<_>>(), "every pair in one tile");
    for t in &tiles {
        let mut frames: Vec<usize> = t.iter().flat_map(|&i| [pairs[i].0, pairs[i].1]).collect();
        frames.sort_unstable();
        frames.dedup();
        assert!(frames.len() < 11, "tile {t:?} needs frames {frames:?}");
    }
    // A shard left by an earlier plan is stale, and named.
    run(&["shard", "run", "-c", c, "--stage", "matches", "--index", "0"]);
    let old = d.path().join("old_shard");
    crate::util::copy_dir(&ws.join("shards/matches/0000"), &old);
    run(&["shard", "plan", "-c", c, "--stage", "matches", "--shards", "3"]);
    assert!(!ws.join("shards/matches/0000").exists(), "a new plan drops the old shards");
    crate::util::copy_dir(&old, &ws.join("shards/matches/0000"));
    fail(
        &["shard", "merge", "-c", c, "--stage", "matches"],
        &["stale: 0 (produced under", "not run or not finished: 1, 2"],
    );
    // The local executor reruns the stale shard too.
    let out = run(&["shard", "run", "-c", c, "--stage", "matches", "--jobs", "2"]);
    assert!(out.contains("3 shard(s) ran"), "{out}");
    run(&["shard", "merge", "-c", c, "--stage", "matches"]);
    assert_identical(&blk, &r, "matches");
    assert_tracks_identical(&blk, &r);

    // The Kubernetes Indexed Job: its container command, run here for each completion index
    // with isopipe on the PATH, produces the shards.
    run(&["shard", "plan", "-c", c, "--stage", "features", "--shards", "2"]);
    let yaml_path = PathBuf::from(
        run(&["shard", "run", "-c", c, "--stage", "features", "--executor", "k8s", "--jobs", "1"]).trim(),
    );
    let yaml = std::fs::read_to_string(&yaml_path).unwrap();
    for want in ["kind: Job", "completionMode: Indexed", "completions: 2", "parallelism: 1", "JOB_COMPLETION_INDEX"] {
        assert!(yaml.contains(want), "{want} in\n{yaml}");
    }
    let field = |key: &str| -> String {
        let line =
            yaml.lines().map(str::trim).find(|l| l.starts_with(key)).unwrap_or_else(|| panic!("{key} in {yaml}"));
        serde_json::from_str(line[key.len()..].trim()).unwrap()
    };
    let workdir = field("workingDir:");
    let mount = field("mountPath:");
    assert!(Path::new(&workdir).starts_with(&mount) && ws.canonicalize().unwrap().starts_with(&mount), "{yaml}");
    let lines: Vec<&str> = yaml.lines().map(str::trim).collect();
    let k = lines.iter().position(|l| *l == "- \"-c\"").unwrap();
    let script: String = serde_json::from_str(lines[k + 1].trim_start_matches("- ")).unwrap();
    let bin_dir = Path::new(env!("CARGO_BIN_EXE_isopipe")).parent().unwrap();
    let path = format!("{}:{}", bin_dir.display(), std::env::var("PATH").unwrap_or_default());
    for i in 0..2 {
        let out = Command::new("sh")
            .args(["-c", &script])
            .current_dir(&workdir)
            .env("PATH", &path)
            .env("JOB_COMPLETION_INDEX", i.to_string())
            .output()
            .unwrap();
        assert!(out.status.success(), "{script}: {}", String::from_utf8_lossy(&out.stderr));
    }
    run(&["shard", "merge", "-c", c, "--stage", "features"]);
    assert_identical(&blk, &r, "features");

    // Downstream of a changed pairs stage, matches cannot be planned.
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("min_overlap = 0.2", "min_overlap = 0.25")).unwrap();
    fail(
        &["shard", "plan", "-c", c, "--stage", "matches", "--shards", "2"],
        &["`pairs` is stale", "isopipe run --until pairs"],
    );
}

/// The local cluster, stopped when dropped if this test started it (one that was running
/// before is left running).
struct LocalSlurm {
    conf: String,
    started_here: bool,
}

impl Drop for LocalSlurm {
    fn drop(&mut self) {
        if self.started_here {
            let _ = Command::new("bash").arg(slurm_script()).arg("stop").output();
        }
    }
}

fn slurm_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/slurm-local.sh")
}

/// `scripts/slurm-local.sh start`: the cluster, or `None` (with the reason printed) where the
/// packages cannot be installed or the daemons cannot start.
fn local_slurm() -> Option<LocalSlurm> {
    let script = slurm_script();
    let out = Command::new("bash").arg(&script).arg("start").output().expect("bash runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    match out.status.code() {
        Some(0) => {}
        Some(3) => {
            println!("skipping the Slurm test: {}", stderr.trim());
            eprintln!("skipping the Slurm test: {}", stderr.trim());
            return None;
        }
        _ => panic!("{} start failed ({}):\n{stderr}", script.display(), out.status),
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let conf = stdout.lines().find_map(|l| l.strip_prefix("export SLURM_CONF=")).expect("the script prints SLURM_CONF");
    Some(LocalSlurm { conf: conf.trim().to_string(), started_here: !stderr.contains("already running") })
}

#[test]
fn slurm_array_jobs_on_a_local_cluster_merge_byte_identical_to_one_process() {
    let Some(cluster) = local_slurm() else { return };
    let conf = cluster.conf.clone();
    let d = tempfile::tempdir().unwrap();
    let cfg = small_block(d.path());
    let blk = cfg.parent().unwrap().to_path_buf();
    let ws = blk.join("work");
    let env = [("SLURM_CONF", conf.as_str())];
    let run = |args: &[&str]| ok(&isopipe_in(&blk, args, &env));
    let c = "pipeline.toml";
    let r = reference(&blk);
    for (stage, shards) in [("features", "3"), ("matches", "4")] {
        run(&["shard", "plan", "-c", c, "--stage", stage, "--shards", shards]);
        let t0 = std::time::Instant::now();
        let out =
            run(&["shard", "run", "-c", c, "--stage", stage, "--executor", "slurm", "--wait", "--timeout", "240"]);
        let job = out.trim();
        assert!(!job.is_empty() && job.bytes().all(|b| b.is_ascii_digit()), "job id: {out}");
        let script = std::fs::read_to_string(ws.join(format!("shards/{stage}/slurm.sh"))).unwrap();
        let last = shards.parse::<usize>().unwrap() - 1;
        assert!(
            script.contains(&format!("#SBATCH --array=0-{last}\n")) && script.contains("$SLURM_ARRAY_TASK_ID"),
            "{script}"
        );
        for i in 0..=last {
            assert!(ws.join(format!("shards/{stage}/logs/slurm-{job}_{i}.log")).exists(), "task {i}'s log");
        }
        println!("{stage}: {shards} Slurm array tasks in {:.1} s", t0.elapsed().as_secs_f64());
        run(&["shard", "merge", "-c", c, "--stage", stage]);
        assert_identical(&blk, &r, stage);
    }
    assert_tracks_identical(&blk, &r);
}
