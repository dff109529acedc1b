//! The pipeline stages, one module each, and the runner that decides which are stale.
//!
//! A stage is fresh when its manifest's fingerprint (the configuration keys it reads, the input
//! files it reads itself, its upstream stages' output digests and the tool version) matches;
//! `run` redoes only stale or missing stages unless told otherwise, and a stage whose upstream
//! reran with the same output stays fresh.

pub mod dg;
pub mod frontend;
pub mod ingest;
pub mod iso;
pub mod report;

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::block::{AssemblyReport, Block, DefaultSigmas};
use crate::config::LoadedConfig;
pub use crate::workspace::StageId;
use crate::workspace::{Dependencies, StageState, Workspace};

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
    /// The geoid grid (its key and its content) for the stages that read it: ingest (heights
    /// above it) and the stages writing `H` into the `*_crs.csv` tables.
    fn geoid_file(&self, d: &mut Dependencies) -> Result<()> {
        d.config_value("crs.geoid", &self.cfg.config.crs.geoid);
        if let Some(g) = &self.cfg.config.crs.geoid {
            let g = self.cfg.resolve(g);
            d.input_file(&g).with_context(|| format!("reading geoid grid {}", g.display()))?;
        }
        Ok(())
    }

    /// upstream stage reran, only a change of its output makes this one stale).
    pub fn dependencies(&self, stage: StageId) -> Result<Dependencies> {
        let c = &self.cfg.config;
        let mut d = Dependencies::default();
        match stage {
            StageId::Ingest => {
                d.config_value("input.images", &c.input.images);
                d.config_value("input.pos", &c.input.pos);
                d.config_value("pos_format", &c.pos_format);
                d.config_value("crs.pos", &c.crs.pos);
                d.config_value("crs.control", &c.crs.control());
                d.config_value("crs.pos_heights", &c.crs.pos_heights);
                d.config_value("crs.control_heights", &c.crs.control_heights());
                self.geoid_file(&mut d)?;
                d.config_value("camera", &c.camera);
                // Name matching, unreadable frames, attitude source; the terrain height only
                // for the height-plausibility warnings (the inputs it stores do not hold it).
                d.config_value("frames", &c.frames);
                if c.input.pos != ingest::POS_FROM_EXIF {
                    let pos = self.cfg.resolve(&c.input.pos);
                    d.input_file(&pos).with_context(|| format!("reading POS file {}", pos.display()))?;
                }
                if let Some(dir) = &c.input.images {
                    d.frame_files(&self.cfg.resolve(dir))?;
                }
                if let Some(p) = &c.input.control {
                    let p = self.cfg.resolve(p);
                    d.input_file(&p).with_context(|| format!("reading control file {}", p.display()))?;
                }
                for p in &c.input.observations {
                    let p = self.cfg.resolve(p);
                    let files = if p.is_dir() { vec![p.join("images.txt"), p.join("points3D.txt")] } else { vec![p] };
                    for f in files {
                        d.input_file(&f).with_context(|| format!("reading observation file {}", f.display()))?;
                    }
                }
            }
            StageId::Features => {
                d.config_value("features", &c.features);
                d.config_value("frames.on_unreadable", &c.frames.on_unreadable);
                // It decodes the frames itself.
                if let Some(dir) = &c.input.images {
                    d.frame_files(&self.cfg.resolve(dir))?;
                }
            }
            StageId::Pairs => {
                d.config_value("pairs", &c.pairs);
                d.config_value("mounting.lever_arm_m", &c.mounting.lever_arm_m);
                d.config_value("mounting.boresight_deg", &c.mounting.boresight_deg);
                d.config_value("mounting.detect_turn", &c.mounting.detect_turn);
                d.config_value("frames.terrain_height_m", &c.frames.terrain_height_m);
                // The probe's unguided matching (mount turn, terrain height).
                let m = &c.matching;
                d.config_value("matching.ratio", &m.ratio);
                d.config_value("matching.mutual", &m.mutual);
                d.config_value("matching.verify", &m.verify);
                d.config_value("matching.ransac_threshold_px", &m.ransac_threshold_px);
                d.config_value("matching.ransac_confidence", &m.ransac_confidence);
                d.config_value("matching.ransac_max_iters", &m.ransac_max_iters);
                d.config_value("matching.min_inliers", &m.min_inliers);
            }
            StageId::Matches => {
                d.config_value("matching", &c.matching);
                d.config_value("frames.height_range_m", &c.frames.height_range_m);
                // The POS accuracy sizes the coarse search.
                d.config_value("sigma.pos_position_m", &c.sigma.pos_position_m);
                d.config_value("sigma.pos_attitude_arcsec", &c.sigma.pos_attitude_arcsec);
                d.config_value("mounting.boresight_sigma_arcsec", &c.mounting.boresight_sigma_arcsec);
            }
            StageId::Tracks => {
                d.config_value("tracks", &c.tracks);
            }
            StageId::Dg => {
                d.config_value("camera", &c.camera);
                d.config_value("sigma", &c.sigma);
                d.config_value("mounting.lever_arm_m", &c.mounting.lever_arm_m);
                d.config_value("mounting.boresight_deg", &c.mounting.boresight_deg);
                // The nominal mounting's σ enter the DG points' σ.
                d.config_value("mounting.lever_arm_sigma_m", &c.mounting.lever_arm_sigma_m);
                d.config_value("mounting.boresight_sigma_arcsec", &c.mounting.boresight_sigma_arcsec);
                d.config_value("dg", &c.dg);
                d.config_value("frames.fix_heading_flips", &c.frames.fix_heading_flips);
                d.config_value("crs.output", &c.crs.output());
                self.geoid_file(&mut d)?;
            }
            StageId::Iso => {
                d.config_value("frames.fix_heading_flips", &c.frames.fix_heading_flips);
                // The terrain range screens the start points of frame tie points.
                d.config_value("frames.height_range_m", &c.frames.height_range_m);
                d.config_value("camera", &c.camera);
                d.config_value("sigma", &c.sigma);
                d.config_value("mounting", &c.mounting);
                d.config_value("iso", &c.iso);
                d.config_value("dg", &c.dg);
                d.config_value("crs.output", &c.crs.output());
                self.geoid_file(&mut d)?;
            }
            StageId::Report => {
                // The block (layout plot) and which runs to tabulate.
                d.config_value("camera", &c.camera);
                d.config_value("sigma", &c.sigma);
                d.config_value("frames.fix_heading_flips", &c.frames.fix_heading_flips);
                d.config_value("iso.methods", &c.iso.methods);
            }
        }
        for up in stage.upstream() {
            d.upstream.insert(up.name().to_string(), self.ws.output_digest(up.name()));
        }
        Ok(d)
    }

    /// A stage's state given its upstream stages' (`known`): its own fingerprint against its
    /// manifest; a fresh stage whose upstream is not fresh is `Waiting` (that one reruns first).
    fn state_given(&self, stage: StageId, known: &BTreeMap<StageId, StageState>) -> Result<StageState> {
        let own = self.ws.state(stage.name(), &self.dependencies(stage)?);
        if own != StageState::Fresh {
            return Ok(own);
        }
        let pending: Vec<String> = stage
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

/// Assembles the block from inputs plus extra observations (automatic tie points).
pub fn assemble(
    cfg: &LoadedConfig,
    inputs: &crate::artifacts::Inputs,
    extra: &[crate::io::observations::ImageObservation],
) -> Result<(Block, AssemblyReport)> {
    let c = &cfg.config;
    let Some(camera) = inputs.camera.clone() else {
        bail!("{}: no [camera] section, and no frames to guess it from: add [camera] with width_px, height_px, pixel_size_mm, focal_mm", cfg.path.display());
    };
    let sig = DefaultSigmas {
        image_px: c.sigma.image_px,
        pos_position_m: c.sigma.pos_position_m,
        pos_attitude_arcsec: c.sigma.pos_attitude_arcsec,
    };
    let mut all = inputs.observations.clone();
    all.extend_from_slice(extra);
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
                    inputs.warnings.push(format!(
                        "POS heading turned by 180° for {} frame(s) (frames.fix_heading_flips): {}",
                        flips.flipped.len(),
                        flips.flipped.join(", ")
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
}

#[derive(Clone, Debug, Serialize)]
pub struct StageRun {
    pub stage: String,
    pub action: String,
    pub seconds: f64,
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
            runs.push(StageRun { stage: name.into(), action: "fresh".into(), seconds: 0.0 });
            known.insert(stage, StageState::Fresh);
            bar.inc(1);
            continue;
        }
        // Upstream stages must be complete and fresh.
        for &up in stage.upstream() {
            if known.get(&up) != Some(&StageState::Fresh) {
                bail!("stage `{stage}` needs stage `{up}`, which is not complete and fresh: run `isopipe run --from {up}` first (or without --only)");
            }
        }
        let t0 = Instant::now();
        ctx.ws.begin_stage(name).with_context(|| format!("preparing {}", ctx.ws.stage_dir(name).display()))?;
        let out = if stage.needs_frames() && !ctx.has_images() {
            Ok(skipped_image_stage())
        } else {
            match stage {
                StageId::Ingest => ingest::run(ctx),
                StageId::Features => frontend::features(ctx),
                StageId::Pairs => frontend::pairs(ctx),
                StageId::Matches => frontend::matches(ctx),
                StageId::Tracks => frontend::tracks(ctx),
                StageId::Dg => dg::run(ctx),
                StageId::Iso => iso::run(ctx),
                StageId::Report => report::run(ctx),
            }
        }
        .with_context(|| format!("stage `{stage}` failed"))?;
        let seconds = t0.elapsed().as_secs_f64();
        let mut report = out.report;
        if let serde_json::Value::Object(m) = &mut report {
            m.insert("stage".into(), name.into());
            m.insert("wall_seconds".into(), seconds.into());
            m.insert("skipped".into(), out.skipped.into());
        }
        let mut artifacts = out.artifacts;
        ctx.ws.write_json_artifact(name, "report.json", &report, true, &mut artifacts)?;
        ctx.ws.finish_stage(name, d, artifacts, out.skipped)?;
        known.insert(stage, StageState::Fresh);
        runs.push(StageRun {
            stage: name.into(),
            action: if out.skipped { "skipped".into() } else { "ran".into() },
            seconds,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(runs)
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
    if c.input.pos != ingest::POS_FROM_EXIF {
        inputs.push(ctx.cfg.resolve(&c.input.pos));
    }
    inputs.extend(c.input.control.iter().map(|p| ctx.cfg.resolve(p)));
    inputs.extend(c.input.observations.iter().map(|p| ctx.cfg.resolve(p)));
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
