//! The workspace: the one place that knows artifact paths, and the stage manifests that make
//! re-runs incremental.
//!
//! ```text
//! WORKSPACE/
//!   ingest/   inputs.json                       (POS, control, operator observations)
//!   features/ pairs/ matches/                   (image front end)
//!   tracks/   observations.csv                  (automatic tie points)
//!   dg/       dg_nominal_points.csv  dg_nominal.json
//!   iso/      method1/result.json eop.csv points.csv  method2/…  dg_calibrated_points.csv …
//!   report/   report.md report.json check_points.csv *.svg
//!   shards/   <stage>/plan.json NNNN/result.json …  (sharded runs, `crate::shard`)
//! ```
//! Every stage folder holds `report.json` (counts, timings, warnings) and, written last and
//! atomically, `manifest.json`: a stage without a valid manifest is incomplete and is redone.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::io::write_atomic;

/// The pipeline's stages, in run order. Each has a folder `WORKSPACE/<name>/`; its upstream
/// stages are the ones whose artifacts it reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, clap::ValueEnum)]
#[value(rename_all = "snake_case")]
pub enum StageId {
    Ingest,
    Features,
    Pairs,
    Matches,
    Tracks,
    Dg,
    Iso,
    Report,
}

impl StageId {
    pub const ALL: [StageId; 8] = [
        StageId::Ingest,
        StageId::Features,
        StageId::Pairs,
        StageId::Matches,
        StageId::Tracks,
        StageId::Dg,
        StageId::Iso,
        StageId::Report,
    ];

    /// The stage's folder and CLI name.
    pub fn name(self) -> &'static str {
        match self {
            StageId::Ingest => "ingest",
            StageId::Features => "features",
            StageId::Pairs => "pairs",
            StageId::Matches => "matches",
            StageId::Tracks => "tracks",
            StageId::Dg => "dg",
            StageId::Iso => "iso",
            StageId::Report => "report",
        }
    }
}

impl std::fmt::Display for StageId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

pub const TOOL_VERSION: &str = env!("CARGO_PKG_VERSION");

#[derive(Clone, Debug)]
pub struct Workspace {
    pub root: PathBuf,
}

/// What a stage's result depends on: named configuration values, input files and upstream
/// fingerprints. Kept in the manifest so that `status` can say what changed.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Dependencies {
    /// Configuration key → canonical JSON of its value.
    pub config: BTreeMap<String, String>,
    /// Input file path → content hash.
    pub inputs: BTreeMap<String, String>,
    /// Upstream stage → digest of the artifacts its manifest lists (its `report.json` aside),
    /// `missing` without one.
    pub upstream: BTreeMap<String, String>,
}

impl Dependencies {
    pub fn fingerprint(&self, stage: &str) -> String {
        let mut h = blake3::Hasher::new();
        h.update(TOOL_VERSION.as_bytes());
        h.update(stage.as_bytes());
        h.update(serde_json::to_string(self).expect("dependencies serialise").as_bytes());
        h.finalize().to_hex().to_string()
    }

    pub fn config_value<T: Serialize>(&mut self, key: &str, value: &T) {
        self.config.insert(key.to_string(), serde_json::to_string(value).expect("config serialises"));
    }

    pub fn input_file(&mut self, path: &Path) -> std::io::Result<()> {
        let bytes = std::fs::read(path)?;
        self.inputs.insert(path.display().to_string(), blake3::hash(&bytes).to_hex().to_string());
        Ok(())
    }

    /// Frames of a folder by name, size and modification time (hashing every frame's bytes
    /// on each `status` would cost minutes on a real block; an edited frame changes its mtime).
    pub fn frame_files(&mut self, dir: &Path) -> std::io::Result<()> {
        let mut entries: Vec<_> = std::fs::read_dir(dir)?.filter_map(|e| e.ok()).collect();
        entries.sort_by_key(|e| e.file_name());
        for e in entries {
            let md = e.metadata()?;
            if !md.is_file() {
                continue;
            }
            let mtime = md
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map(|d| d.as_nanos())
                .unwrap_or(0);
            self.inputs.insert(e.path().display().to_string(), format!("size {} mtime {mtime}", md.len()));
        }
        Ok(())
    }

    /// Human-readable differences from `old` (what made a stage stale).
    pub fn changes_from(&self, old: &Dependencies) -> Vec<String> {
        let mut out = Vec::new();
        let diff = |what: &str, a: &BTreeMap<String, String>, b: &BTreeMap<String, String>, out: &mut Vec<String>| {
            for (k, v) in a {
                match b.get(k) {
                    None => out.push(format!("{what} `{k}` is new")),
                    Some(o) if o != v => out.push(format!("{what} `{k}` changed")),
                    _ => {}
                }
            }
            for k in b.keys() {
                if !a.contains_key(k) {
                    out.push(format!("{what} `{k}` was removed"));
                }
            }
        };
        diff("key", &self.config, &old.config, &mut out);
        diff("input", &self.inputs, &old.inputs, &mut out);
        diff("upstream stage", &self.upstream, &old.upstream, &mut out);
        out
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Manifest {
    pub stage: String,
    pub tool_version: String,
    pub fingerprint: String,
    pub dependencies: Dependencies,
    /// Artifacts the stage wrote (relative to its folder) with content hashes.
    pub artifacts: BTreeMap<String, String>,
    /// True when the stage had nothing to do (e.g. image stages without frames).
    pub skipped: bool,
}

#[derive(Clone, Debug, PartialEq)]
pub enum StageState {
    Fresh,
    Stale(Vec<String>),
    Missing,
    /// Its own keys and inputs are unchanged, but an upstream stage is stale or missing: that
    /// one reruns first, and this one only if the upstream output changes.
    Waiting(Vec<String>),
}

impl Workspace {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    pub fn stage_dir(&self, stage: &str) -> PathBuf {
        self.root.join(stage)
    }
    pub fn manifest_path(&self, stage: &str) -> PathBuf {
        self.stage_dir(stage).join("manifest.json")
    }
    pub fn stage_report_path(&self, stage: &str) -> PathBuf {
        self.stage_dir(stage).join("report.json")
    }
    pub fn inputs_json(&self) -> PathBuf {
        self.stage_dir("ingest").join("inputs.json")
    }
    pub fn features_index(&self) -> PathBuf {
        self.stage_dir("features").join("frames.json")
    }
    pub fn pairs_json(&self) -> PathBuf {
        self.stage_dir("pairs").join("pairs.json")
    }
    pub fn matches_json(&self) -> PathBuf {
        self.stage_dir("matches").join("matches.json")
    }
    pub fn tracks_csv(&self) -> PathBuf {
        self.stage_dir("tracks").join("observations.csv")
    }
    pub fn iso_dir(&self, method: &str) -> PathBuf {
        self.stage_dir("iso").join(method)
    }
    pub fn iso_result_json(&self, method: &str) -> PathBuf {
        self.iso_dir(method).join("result.json")
    }
    pub fn report_dir(&self) -> PathBuf {
        self.stage_dir("report")
    }
    pub fn report_json(&self) -> PathBuf {
        self.report_dir().join("report.json")
    }

    pub fn read_manifest(&self, stage: &str) -> Option<Manifest> {
        let bytes = std::fs::read(self.manifest_path(stage)).ok()?;
        let m: Manifest = serde_json::from_slice(&bytes).ok()?;
        // Artifacts must still be there and unchanged.
        for (rel, hash) in &m.artifacts {
            let bytes = std::fs::read(self.stage_dir(stage).join(rel)).ok()?;
            if blake3::hash(&bytes).to_hex().to_string() != *hash {
                return None;
            }
        }
        Some(m)
    }

    pub fn state(&self, stage: &str, deps: &Dependencies) -> StageState {
        let path = self.manifest_path(stage);
        match self.read_manifest(stage) {
            None if path.exists() => {
                StageState::Stale(vec!["its manifest or an artifact is damaged or was changed".into()])
            }
            None => StageState::Missing,
            Some(m) => {
                if m.fingerprint == deps.fingerprint(stage) {
                    StageState::Fresh
                } else {
                    let mut why = deps.changes_from(&m.dependencies);
                    if m.tool_version != TOOL_VERSION {
                        why.push(format!("tool version {} → {}", m.tool_version, TOOL_VERSION));
                    }
                    if why.is_empty() {
                        why.push("fingerprint differs".into());
                    }
                    StageState::Stale(why)
                }
            }
        }
    }

    /// The manifest as written, without re-hashing the artifacts (for digests and listings;
    /// [`Workspace::state`] verifies).
    fn manifest_unverified(&self, stage: &str) -> Option<Manifest> {
        serde_json::from_slice(&std::fs::read(self.manifest_path(stage)).ok()?).ok()
    }

    /// Digest of a stage's output: the artifacts its manifest lists with their hashes, its
    /// `report.json` (timings, wording) aside; `missing` without a manifest.
    pub fn output_digest(&self, stage: &str) -> String {
        match self.manifest_unverified(stage) {
            None => "missing".into(),
            Some(m) => {
                let mut h = blake3::Hasher::new();
                h.update(if m.skipped { b"skipped\n" } else { b"ran\n" });
                for (rel, hash) in m.artifacts.iter().filter(|(rel, _)| rel.as_str() != "report.json") {
                    h.update(rel.as_bytes());
                    h.update(b" ");
                    h.update(hash.as_bytes());
                    h.update(b"\n");
                }
                h.finalize().to_hex().to_string()
            }
        }
    }

    /// Whether the stage's manifest lists artifact `rel`: a downstream stage reads only what
    /// its upstream wrote in its last complete run.
    pub fn lists(&self, stage: &str, rel: &str) -> bool {
        self.manifest_unverified(stage).is_some_and(|m| m.artifacts.contains_key(rel))
    }

    /// Starts a stage: empties its folder (no artifact of an earlier configuration survives,
    /// and the manifest goes first, so a crash mid-stage leaves the stage incomplete).
    pub fn begin_stage(&self, stage: &str) -> std::io::Result<PathBuf> {
        let dir = self.stage_dir(stage);
        match std::fs::remove_file(self.manifest_path(stage)) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
        match std::fs::remove_dir_all(&dir) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
        std::fs::create_dir_all(&dir)?;
        Ok(dir)
    }

    /// Writes an artifact of a stage atomically; returns its relative name for the manifest.
    pub fn write_artifact(
        &self,
        stage: &str,
        rel: &str,
        bytes: &[u8],
        artifacts: &mut BTreeMap<String, String>,
    ) -> std::io::Result<()> {
        let path = self.stage_dir(stage).join(rel);
        write_atomic(&path, bytes)?;
        artifacts.insert(rel.to_string(), blake3::hash(bytes).to_hex().to_string());
        Ok(())
    }

    /// Writes a JSON artifact through [`crate::io::json::to_json`]: a non-finite number is
    /// refused (naming the artifact and the field), never written as a `null` a reader chokes on.
    pub fn write_json_artifact<T: serde::Serialize + ?Sized>(
        &self,
        stage: &str,
        rel: &str,
        value: &T,
        pretty: bool,
        artifacts: &mut BTreeMap<String, String>,
    ) -> std::io::Result<()> {
        let bytes = crate::io::json::to_json(value, pretty)
            .map_err(|e| std::io::Error::new(e.kind(), format!("{stage}/{rel}: {e}")))?;
        self.write_artifact(stage, rel, &bytes, artifacts)
    }

    /// Completes a stage: the manifest, written last and atomically.
    pub fn finish_stage(
        &self,
        stage: &str,
        deps: Dependencies,
        artifacts: BTreeMap<String, String>,
        skipped: bool,
    ) -> std::io::Result<()> {
        let m = Manifest {
            stage: stage.to_string(),
            tool_version: TOOL_VERSION.to_string(),
            fingerprint: deps.fingerprint(stage),
            dependencies: deps,
            artifacts,
            skipped,
        };
        write_atomic(&self.manifest_path(stage), &serde_json::to_vec_pretty(&m).expect("manifest serialises"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manifest_life_cycle_and_staleness_reasons() {
        let d = tempfile::tempdir().unwrap();
        let ws = Workspace::new(d.path());
        let mut deps = Dependencies::default();
        deps.config_value("sigma.image_px", &0.5);
        assert_eq!(ws.state("dg", &deps), StageState::Missing);
        ws.begin_stage("dg").unwrap();
        let mut arts = BTreeMap::new();
        ws.write_artifact("dg", "a.csv", b"x,y\n", &mut arts).unwrap();
        ws.finish_stage("dg", deps.clone(), arts, false).unwrap();
        assert_eq!(ws.state("dg", &deps), StageState::Fresh);
        let mut changed = deps.clone();
        changed.config_value("sigma.image_px", &0.7);
        assert_eq!(ws.state("dg", &changed), StageState::Stale(vec!["key `sigma.image_px` changed".into()]));
        // A tampered artifact makes the stage incomplete.
        std::fs::write(ws.stage_dir("dg").join("a.csv"), b"other").unwrap();
        assert!(matches!(ws.state("dg", &deps), StageState::Stale(_)));
        // Beginning a stage invalidates it until it finishes, and empties its folder.
        std::fs::write(ws.stage_dir("dg").join("old_method.json"), b"{}").unwrap();
        ws.begin_stage("dg").unwrap();
        assert_eq!(ws.state("dg", &deps), StageState::Missing);
        assert_eq!(std::fs::read_dir(ws.stage_dir("dg")).unwrap().count(), 0);
        assert_eq!(ws.output_digest("dg"), "missing");
        // The output digest follows the artifacts, not the report or the fingerprint.
        let mut arts = BTreeMap::new();
        ws.write_artifact("dg", "a.csv", b"x,y\n", &mut arts).unwrap();
        ws.write_artifact("dg", "report.json", b"{\"wall_seconds\": 1}", &mut arts).unwrap();
        ws.finish_stage("dg", deps.clone(), arts.clone(), false).unwrap();
        let first = ws.output_digest("dg");
        ws.write_artifact("dg", "report.json", b"{\"wall_seconds\": 2}", &mut arts).unwrap();
        ws.finish_stage("dg", changed.clone(), arts.clone(), false).unwrap();
        assert_eq!(ws.output_digest("dg"), first);
        assert!(ws.lists("dg", "a.csv") && !ws.lists("dg", "b.csv"));
        ws.write_artifact("dg", "a.csv", b"x,y\n1,2\n", &mut arts).unwrap();
        ws.finish_stage("dg", changed, arts, false).unwrap();
        assert_ne!(ws.output_digest("dg"), first);
    }
}
