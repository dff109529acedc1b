//! The pipeline stages, one module each, and the runner that decides which are stale.
//!
//! A stage is fresh when its manifest's fingerprint (the configuration keys it reads, the input
//! files it reads itself, its upstream stages' output digests and the tool version) matches;
//! `run` redoes only stale or missing stages unless told otherwise, and a stage whose upstream
//! reran with the same output stays fresh.

pub mod dg;
pub mod features;
pub mod ingest;
pub mod iso;
pub mod matches;
pub mod pairs;
pub mod report;
pub mod tracks;

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::block::{AssemblyReport, Block, DefaultSigmas};
use crate::config::LoadedConfig;
pub use crate::workspace::StageId;
use crate::workspace::{Dependencies, StageState, Workspace};

/// One pipeline stage: the stages it reads from, the configuration keys and input files it
/// reads (its fingerprint's input, declared next to the code that reads them), and its run.
/// A new stage is one file implementing this plus one [`StageId`] variant; [`stage`] maps
/// every variant to its implementation, so a missing piece does not compile.
pub trait Stage: Sync {
    /// The stages whose artifacts this one reads (its fingerprint holds their output digest,
    /// so it reruns when their output changes, not merely because they reran).
    fn upstream(&self) -> &'static [StageId];

    /// An image front-end stage: skipped (with a manifest) when the block has no frames.
    fn needs_frames(&self) -> bool {
        false
    }

    /// Adds the configuration keys and the input files the stage reads itself to `d`.
    fn reads(&self, ctx: &Ctx, d: &mut Dependencies) -> Result<()>;

    fn run(&self, ctx: &Ctx) -> Result<StageOutput>;
}

/// The implementation of each stage.
pub fn stage(id: StageId) -> &'static dyn Stage {
    match id {
        StageId::Ingest => &ingest::IngestStage,
        StageId::Features => &features::FeaturesStage,
        StageId::Pairs => &pairs::PairsStage,
        StageId::Matches => &matches::MatchesStage,
        StageId::Tracks => &tracks::TracksStage,
        StageId::Dg => &dg::DgStage,
        StageId::Iso => &iso::IsoStage,
        StageId::Report => &report::ReportStage,
    }
}

/// What a stage produced: artifacts (for the manifest) and its report.
pub struct StageOutput {
    pub artifacts: BTreeMap<String, String>,
    pub report: serde_json::Value,
    pub skipped: bool,
}

/// Shared context of a run.
pub struct Ctx<'a> {
    pub cfg: &'a LoadedConfig,
    pub ws: Workspace,
    pub quiet: bool,
}

/// Which stages to run.
#[derive(Clone, Debug, Default)]
pub struct Selection {
    pub only: Option<StageId>,
    pub from: Option<StageId>,
    pub until: Option<StageId>,
    pub force: bool,
}

impl Ctx<'_> {
    pub fn has_images(&self) -> bool {
        self.cfg.config.input.images.is_some()
    }

    /// What `stage` depends on now: the configuration keys it reads, the input files it reads
    /// itself, and its upstream stages' output digests as they are on disk (so that after an
    /// upstream stage reran, only a change of its output makes this one stale).
    pub fn dependencies(&self, id: StageId) -> Result<Dependencies> {
        let mut d = Dependencies::default();
        let st = stage(id);
        st.reads(self, &mut d)?;
        // Input files are keyed relative to the configuration's folder, so that `-c
        // pipeline.toml` from that folder and `-c /abs/path/pipeline.toml` from elsewhere
        // see the same dependencies (they did not: every input read as new and removed).
        d.inputs = std::mem::take(&mut d.inputs)
            .into_iter()
            .map(|(k, v)| match std::path::Path::new(&k).strip_prefix(&self.cfg.base_dir) {
                Ok(rel) => (rel.display().to_string(), v),
                Err(_) => (k, v),
            })
            .collect();
        for up in st.upstream() {
            d.upstream.insert(up.name().to_string(), self.ws.output_digest(up.name()));
        }
        Ok(d)
    }

    /// The geoid grid (its key and its content) for the stages that read it: ingest (heights
    /// above it) and the stages writing `H` into the `*_crs.csv` tables.
    pub fn geoid_file(&self, d: &mut Dependencies) -> Result<()> {
        d.config_value("crs.geoid", &self.cfg.config.crs.geoid);
        if let Some(g) = &self.cfg.config.crs.geoid {
            let g = self.cfg.resolve(g);
            d.input_file(&g).with_context(|| format!("reading geoid grid {}", g.display()))?;
        }
        Ok(())
    }

    /// A stage's state given its upstream stages' (`known`): its own fingerprint against its
    /// manifest; a fresh stage whose upstream is not fresh is `Waiting` (that one reruns first).
    fn state_given(&self, stage: StageId, known: &BTreeMap<StageId, StageState>) -> Result<StageState> {
        let own = self.ws.state(stage.name(), &self.dependencies(stage)?);
        if own != StageState::Fresh {
            return Ok(own);
        }
        let pending: Vec<String> = self::stage(stage)
            .upstream()
            .iter()
            .filter(|up| known.get(up).is_some_and(|s| *s != StageState::Fresh))
            .map(|up| format!("upstream `{up}` runs first; this stage reruns if its output changes"))
            .collect();
        Ok(if pending.is_empty() { StageState::Fresh } else { StageState::Waiting(pending) })
    }

    /// Every stage's state, in run order (each manifest verified once).
    pub fn states(&self) -> Result<BTreeMap<StageId, StageState>> {
        let mut known = BTreeMap::new();
        for s in StageId::ALL {
            let st = self.state_given(s, &known)?;
            known.insert(s, st);
        }
        Ok(known)
    }
}

/// The geoid grid of `[crs] geoid`, read once per call.
pub fn load_geoid(cfg: &LoadedConfig) -> Result<Option<std::sync::Arc<crate::io::geoid::GeoidGrid>>> {
    match &cfg.config.crs.geoid {
        Some(p) => Ok(Some(std::sync::Arc::new(crate::io::geoid::GeoidGrid::read(&cfg.resolve(p))?))),
        None => Ok(None),
    }
}

/// The CRS of a file from its `[crs]` key (`what` names it in errors) and its height system:
/// heights above the geoid without a CRS are WGS84 latitude and longitude.
pub fn file_crs(
    def: Option<&str>,
    heights: crate::config::HeightSystem,
    geoid: &Option<std::sync::Arc<crate::io::geoid::GeoidGrid>>,
    what: &str,
) -> Result<Option<crate::crs::Crs>> {
    let above_geoid = heights == crate::config::HeightSystem::Geoid;
    let crs = match def {
        Some(d) => Some(crate::crs::Crs::parse(d).map_err(|e| anyhow::anyhow!("{what}: {e}"))?),
        None if above_geoid => Some(crate::crs::Crs::wgs84()),
        None => None,
    };
    Ok(crs.map(|c| c.with_geoid(if above_geoid { geoid.clone() } else { None })))
}

/// A camera the frames were taken with, under its nominal mounting on the POS: a rig's
/// `[[camera]]` (named), or the block's one camera (unnamed).
#[derive(Clone, Debug)]
pub struct FrameCamera {
    pub name: String,
    pub iop: crate::geometry::Camera,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
}

/// Frame geometry from the POS and each frame's camera under its nominal mounting, for the
/// indexed frames. With one camera every frame is its; a rig's frames carry their camera's name
/// in the POS record (ingest names it).
pub fn frame_geometry(
    index: &crate::artifacts::FeatureIndex,
    inputs: &crate::artifacts::Inputs,
    cameras: &[FrameCamera],
) -> Result<Vec<crate::frontend::pairs::FrameGeometry>> {
    if cameras.is_empty() {
        bail!("no camera: add [camera] to the configuration");
    }
    let by_name = inputs.pos.index();
    if let Some((name, _, _)) = index.frames.iter().find(|(n, _, _)| !by_name.contains_key(n.as_str())) {
        bail!("frame `{name}` has no POS record; rerun `isopipe run --from ingest`");
    }
    let frames = frame_geometry_of(index.frames.iter().map(|(n, _, _)| n.as_str()), &inputs.pos, cameras);
    if frames.len() < index.frames.len() {
        let known: std::collections::HashSet<&str> = frames.iter().map(|f| f.name.as_str()).collect();
        let (name, _, _) = index.frames.iter().find(|(n, _, _)| !known.contains(n.as_str())).expect("one is missing");
        let cam = inputs.pos.records[by_name[name.as_str()]].camera.as_deref().unwrap_or_default();
        bail!("frame `{name}`: camera `{cam}` is not a [[camera]] of the rig; rerun `isopipe run --from ingest`");
    }
    Ok(frames)
}

/// The geometry of the named frames (those with a POS record and, in a rig, a camera of
/// `cameras`; the others are left out), each through its camera under its nominal mounting.
pub fn frame_geometry_of<'a>(
    names: impl Iterator<Item = &'a str>,
    pos: &crate::io::pos::PosFile,
    cameras: &[FrameCamera],
) -> Vec<crate::frontend::pairs::FrameGeometry> {
    use crate::geometry::Vec3;
    let r_cb: Vec<crate::geometry::Mat3> = cameras
        .iter()
        .map(|c| crate::geometry::rotation_opk(&Vec3::from(c.boresight_deg.map(f64::to_radians))))
        .collect();
    let by_name = pos.index();
    names
        .filter_map(|name| {
            let rec = &pos.records[*by_name.get(name)?];
            let k = match cameras.len() {
                0 => return None,
                1 => 0,
                _ => cameras.iter().position(|c| Some(c.name.as_str()) == rec.camera.as_deref())?,
            };
            let c = &cameras[k];
            Some(crate::frontend::pairs::FrameGeometry {
                name: name.to_string(),
                camera: c.iop.clone(),
                pose: crate::geometry::CameraPose::from_pos(
                    &rec.position_m,
                    &rec.body_to_ground,
                    &Vec3::from(c.lever_arm_m),
                    &r_cb[k],
                ),
            })
        })
        .collect()
}

/// The `[[camera]]` entries of a rig into a fingerprint (nothing for a single camera, so
/// that workspaces of single-camera blocks stay fresh).
pub fn rig_keys(c: &crate::config::Config, d: &mut Dependencies) {
    if !c.rig.is_empty() {
        d.config_value("camera.rig", &c.rig);
    }
}

/// Assembles the block from inputs plus extra observations (automatic tie points).
pub fn assemble(
    cfg: &LoadedConfig,
    inputs: &crate::artifacts::Inputs,
    extra: &[crate::io::observations::ImageObservation],
) -> Result<(Block, AssemblyReport)> {
    let c = &cfg.config;
    let sig = DefaultSigmas {
        image_px: c.sigma.image_px,
        pos_position_m: c.sigma.pos_position_m,
        pos_attitude_arcsec: c.sigma.pos_attitude_arcsec,
    };
    let mut all = inputs.observations.clone();
    all.extend_from_slice(extra);
    if !c.rig.is_empty() {
        // A rig: each frame's camera from the POS column `camera`, else the first [[camera]]
        // whose image_pattern matches its name.
        let cameras: Vec<(String, crate::geometry::Camera)> =
            c.rig.iter().map(|r| (r.name.clone(), r.iop.clone())).collect();
        let mut pos = inputs.pos.clone();
        for r in pos.records.iter_mut().filter(|r| r.camera.is_none()) {
            r.camera = c
                .rig
                .iter()
                .find(|k| k.image_pattern.as_deref().is_some_and(|p| crate::config::matches_pattern(p, &r.image)))
                .map(|k| k.name.clone());
        }
        return Block::assemble_rig(&cameras, &pos, &inputs.control, &all, sig).context("assembling the block");
    }
    let Some(camera) = inputs.camera.clone() else {
        bail!("{}: no [camera] section, and no frames to guess it from: add [camera] with width_px, height_px, pixel_size_mm, focal_mm", cfg.path.display());
    };
    let (block, report) =
        Block::assemble(camera, &inputs.pos, &inputs.control, &all, sig).context("assembling the block")?;
    Ok((block, report))
}

impl Ctx<'_> {
    /// The adjustment block: stored inputs (POS headings turned where the matches stage found
    /// them 180° off) plus the automatic tie points, if any.
    pub fn load_block(&self) -> Result<(crate::block::Block, crate::block::AssemblyReport)> {
        let mut inputs = self.ws.load_inputs()?;
        if self.cfg.config.frames.fix_heading_flips && self.has_images() {
            if let Some(flips) = self.ws.load_heading_flips() {
                // A POS heading 180° off is a blunder of the POS record, not noise: turn the
                // body about the vertical and say so.
                let rz = crate::geometry::rot_z(std::f64::consts::PI);
                for r in inputs.pos.records.iter_mut().filter(|r| flips.flipped.contains(&r.image)) {
                    r.body_to_ground = rz * r.body_to_ground;
                }
                if !flips.flipped.is_empty() {
                    inputs.warnings.push(crate::warnings::Warning::new(
                        crate::warnings::WarningKind::HeadingFlip,
                        format!(
                            "POS heading turned by 180° for {} frame(s) (frames.fix_heading_flips): {}",
                            flips.flipped.len(),
                            flips.flipped.join(", ")
                        ),
                    ));
                }
            }
        }
        let extra = self.ws.load_tie_observations()?;
        let (block, mut rep) = assemble(self.cfg, &inputs, &extra)?;
        rep.warnings.splice(0..0, inputs.warnings);
        Ok((block, rep))
    }

    /// The CRS of the `*_crs.csv` tables: `[crs] output` (or `pos`), else WGS84 where the
    /// block's frame is geodetic; `None` for a block in local coordinates.
    pub fn output_crs(&self, block: &Block) -> Result<Option<crate::crs::Crs>> {
        let c = &self.cfg.config.crs;
        let def = match (c.output(), block.frame) {
            (_, None) => return Ok(None),
            (Some(d), Some(_)) => d.to_string(),
            (None, Some(_)) => "EPSG:4979".to_string(),
        };
        // With a geoid the tables carry the height above it (`H`) besides `h`.
        let crs = crate::crs::Crs::parse(&def).map_err(|e| anyhow::anyhow!("[crs] output: {e}"))?;
        Ok(Some(crs.with_geoid(load_geoid(self.cfg)?)))
    }

    /// The nominal mounting `(lever_arm_m, boresight_deg)`: the configured one, turned as the
    /// pairs stage found when the block has frames.
    pub fn nominal_mounting(&self) -> Result<([f64; 3], [f64; 3])> {
        if self.has_images() {
            let p = self.ws.load_priors()?;
            return Ok((p.lever_arm_m, p.boresight_deg));
        }
        let m = &self.cfg.config.mounting;
        Ok((m.lever_arm_m, m.boresight_deg))
    }

    /// The cameras of the frames under their nominal mountings: a rig's `[[camera]]` entries,
    /// else the block's camera under `mounting` (`(lever_arm_m, boresight_deg)`, the pairs
    /// stage's priors once settled).
    pub fn frame_cameras(
        &self,
        inputs: &crate::artifacts::Inputs,
        (lever_arm_m, boresight_deg): ([f64; 3], [f64; 3]),
    ) -> Result<Vec<FrameCamera>> {
        let rig = &self.cfg.config.rig;
        if rig.is_empty() {
            let iop = inputs.camera.clone().context("no camera: add [camera] to the configuration")?;
            return Ok(vec![FrameCamera { name: String::new(), iop, lever_arm_m, boresight_deg }]);
        }
        Ok(rig
            .iter()
            .map(|c| FrameCamera {
                name: c.name.clone(),
                iop: c.iop.clone(),
                lever_arm_m: c.lever_arm_m,
                boresight_deg: c.boresight_deg,
            })
            .collect())
    }

    /// The nominal mounting of each camera: a rig's `[[camera]]` entries, else the one of
    /// [`Ctx::nominal_mounting`].
    pub fn nominal_mountings(&self) -> Result<Vec<([f64; 3], [f64; 3])>> {
        if self.cfg.config.rig.is_empty() {
            return Ok(vec![self.nominal_mounting()?]);
        }
        Ok(self.cfg.config.rig.iter().map(|c| (c.lever_arm_m, c.boresight_deg)).collect())
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct StageRun {
    pub stage: String,
    pub action: String,
    pub seconds: f64,
    /// Peak resident memory of the process while the stage ran (MiB; Linux only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak_rss_mib: Option<f64>,
}

/// Runs the pipeline: stale stages in the selection, in order. Each stage's dependencies are
/// taken when its turn comes, after its upstream stages ran.
pub fn run(ctx: &Ctx, sel: &Selection) -> Result<Vec<StageRun>> {
    guard_inputs(ctx)?;
    let (lo, hi) = match (sel.only, sel.from, sel.until) {
        (Some(_), Some(_), _) | (Some(_), _, Some(_)) => {
            bail!("--only cannot be combined with --from or --until")
        }
        (Some(o), _, _) => (o, o),
        (None, f, u) => (f.unwrap_or(StageId::Ingest), u.unwrap_or(StageId::Report)),
    };
    if lo > hi {
        bail!("--from {lo} comes after --until {hi}");
    }
    let selected: Vec<StageId> = StageId::ALL.iter().copied().filter(|s| (lo..=hi).contains(s)).collect();
    let bar = crate::progress::stage_bar(ctx.quiet, selected.len() as u64);
    let mut runs = Vec::new();
    // States of the stages before the selection; the selected ones become fresh as they run.
    let mut known: BTreeMap<StageId, StageState> = BTreeMap::new();
    for s in StageId::ALL.into_iter().filter(|s| *s < lo) {
        let st = ctx.state_given(s, &known)?;
        known.insert(s, st);
    }
    for stage in selected {
        let name = stage.name();
        bar.set_message(name);
        let d = ctx.dependencies(stage)?;
        let state = ctx.ws.state(name, &d);
        let forced = sel.force || sel.only.is_some();
        if state == StageState::Fresh && !forced {
            runs.push(StageRun { stage: name.into(), action: "fresh".into(), seconds: 0.0, peak_rss_mib: None });
            known.insert(stage, StageState::Fresh);
            bar.inc(1);
            continue;
        }
        // Upstream stages must be complete and fresh.
        let st = self::stage(stage);
        for &up in st.upstream() {
            if known.get(&up) != Some(&StageState::Fresh) {
                bail!("stage `{stage}` needs stage `{up}`, which is not complete and fresh: run `isopipe run --from {up}` first (or without --only)");
            }
        }
        let t0 = Instant::now();
        crate::progress::log(&format!("stage {name}: started ({})", state_text(&state)));
        ctx.ws.begin_stage(name).with_context(|| format!("preparing {}", ctx.ws.stage_dir(name).display()))?;
        // Without a reset the high-water mark would be the process's so far: not reported.
        let peak_known = crate::memory::reset_peak();
        let mut out = if st.needs_frames() && !ctx.has_images() { Ok(skipped_image_stage()) } else { st.run(ctx) }
            .with_context(|| format!("stage `{stage}` failed"))?;
        let seconds = t0.elapsed().as_secs_f64();
        // The stage's peak resident memory (the process's, from the stage's start).
        let peak_rss_mib = crate::memory::peak_rss_mib().filter(|_| peak_known);
        if let (serde_json::Value::Object(m), Some(p)) = (&mut out.report, peak_rss_mib) {
            m.insert("peak_rss_mib".into(), ((p * 10.0).round() / 10.0).into());
        }
        let skipped = out.skipped;
        complete_stage(ctx, stage, d, out, seconds)?;
        known.insert(stage, StageState::Fresh);
        let action = if skipped { "skipped" } else { "ran" };
        let peak = peak_rss_mib.map(|p| format!(", peak resident memory {p:.0} MiB")).unwrap_or_default();
        crate::progress::log(&format!("stage {name}: {action} in {seconds:.2} s{peak}"));
        runs.push(StageRun { stage: name.into(), action: action.into(), seconds, peak_rss_mib });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(runs)
}

/// Completes a stage that produced `out` under the dependencies `deps`: its `report.json`
/// (with the stage name, wall time and whether it was skipped), then its manifest, last. The
/// one ending of a stage, whether it ran in this process or was merged from shards.
pub fn complete_stage(ctx: &Ctx, stage: StageId, deps: Dependencies, out: StageOutput, seconds: f64) -> Result<()> {
    let name = stage.name();
    let mut report = out.report;
    if let serde_json::Value::Object(m) = &mut report {
        m.insert("stage".into(), name.into());
        m.insert("wall_seconds".into(), seconds.into());
        m.insert("skipped".into(), out.skipped.into());
    }
    let mut artifacts = out.artifacts;
    ctx.ws.write_json_artifact(name, "report.json", &report, true, &mut artifacts)?;
    ctx.ws.finish_stage(name, deps, artifacts, out.skipped)?;
    Ok(())
}

/// The stages `stage` reads from that are not complete and fresh now, with their states.
pub fn unfresh_upstream(ctx: &Ctx, stage: StageId) -> Result<Vec<(StageId, StageState)>> {
    let states = ctx.states()?;
    Ok(self::stage(stage)
        .upstream()
        .iter()
        .filter_map(|up| states.get(up).filter(|s| **s != StageState::Fresh).map(|s| (*up, s.clone())))
        .collect())
}

/// A stage state in words, for log lines and error messages.
pub fn state_text(s: &StageState) -> String {
    match s {
        StageState::Fresh => "fresh, forced".into(),
        StageState::Missing => "missing".into(),
        StageState::Stale(why) => format!("stale: {}", why.join("; ")),
        StageState::Waiting(why) => format!("waiting: {}", why.join("; ")),
    }
}

/// What a re-run would redo: the stages that are not fresh, what they took the last time they
/// ran (`None` if one never finished), and the frames the image stages among them read.
#[derive(Clone, Debug, PartialEq)]
pub struct RerunCost {
    pub stages: Vec<StageId>,
    pub last_seconds: Option<f64>,
    pub frames: usize,
}

pub fn rerun_cost(ctx: &Ctx, states: &[(StageId, StageState)]) -> RerunCost {
    let stages: Vec<StageId> = states.iter().filter(|(_, s)| *s != StageState::Fresh).map(|(id, _)| *id).collect();
    let last = |id: StageId| -> Option<f64> {
        let bytes = std::fs::read(ctx.ws.stage_dir(id.name()).join("report.json")).ok()?;
        serde_json::from_slice::<serde_json::Value>(&bytes).ok()?["wall_seconds"].as_f64()
    };
    let last_seconds = stages.iter().map(|&id| last(id)).sum::<Option<f64>>();
    let image_stages = stages.iter().any(|&id| stage(id).needs_frames());
    let frames = if image_stages && ctx.has_images() {
        match ctx.ws.load_inputs() {
            Ok(i) => i.frames.len(),
            // Ingest has not run: every frame of the folder.
            Err(_) => ctx
                .cfg
                .config
                .input
                .images
                .as_ref()
                .and_then(|d| crate::frontend::ingest::list_frames(&ctx.cfg.resolve(d)).ok())
                .map_or(0, |f| f.len()),
        }
    } else {
        0
    };
    RerunCost { stages, last_seconds, frames }
}

/// The image front-end stages without frames have nothing to do.
fn skipped_image_stage() -> StageOutput {
    StageOutput {
        artifacts: BTreeMap::new(),
        report: serde_json::json!({ "note": "no [input] images: stage skipped; the adjustment uses the given observations" }),
        skipped: true,
    }
}

/// isopipe writes only below `WORKSPACE/<stage>/`. Refuse to run when an input (after
/// resolving symlinks and `..`) lies there, so a run can never overwrite its own inputs.
fn guard_inputs(ctx: &Ctx) -> Result<()> {
    let c = &ctx.cfg.config;
    let ws = ctx.ws.root.canonicalize().unwrap_or_else(|_| ctx.ws.root.clone());
    let stage_dirs: Vec<std::path::PathBuf> = StageId::ALL.iter().map(|s| ws.join(s.name())).collect();
    let mut inputs: Vec<std::path::PathBuf> = Vec::new();
    if let Some(pos) = c.input.pos_file() {
        inputs.push(ctx.cfg.resolve(pos));
    }
    inputs.extend(c.input.control.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.extend(c.input.gcp_list.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.extend(c.input.observations.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.extend(c.input.pix4d_marks.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.extend(c.input.metashape_markers.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.extend(c.input.images.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.push(ctx.cfg.path.clone());
    for p in inputs {
        let Ok(real) = p.canonicalize() else { continue };
        if real == ws || stage_dirs.iter().any(|d| real.starts_with(d)) || ws.starts_with(&real) && real.is_file() {
            bail!(
                "input {} resolves to {}, inside the workspace folders isopipe writes ({}): move the input or choose another [input] workspace",
                p.display(),
                real.display(),
                ws.display()
            );
        }
    }
    Ok(())
}

/// Per-stage state for `isopipe status`.
pub fn status(ctx: &Ctx) -> Result<Vec<(StageId, StageState)>> {
    Ok(ctx.states()?.into_iter().collect())
}
