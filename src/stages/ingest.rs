//! Stage `ingest`: reads the POS, control and observation files named by the configuration
//! and assembles the block (frames are listed and matched to POS by the image front end).

use anyhow::{bail, Context, Result};

use crate::block::{AssemblyReport, Block, DefaultSigmas};
use crate::config::LoadedConfig;
use crate::io::control::{read_control, ControlPoint};
use crate::io::observations::{read_observations, ImageObservation};
use crate::io::pos::{read_pos, PosFile};

/// Everything read from the input files.
pub struct Inputs {
    pub pos: PosFile,
    pub control: Vec<ControlPoint>,
    pub observations: Vec<ImageObservation>,
}

pub fn read_inputs(cfg: &LoadedConfig) -> Result<Inputs> {
    let c = &cfg.config;
    let pos = read_pos(&cfg.resolve(&c.input.pos), &c.pos_format)?;
    let control = match &c.input.control {
        Some(p) => read_control(&cfg.resolve(p))?,
        None => Vec::new(),
    };
    let mut observations = Vec::new();
    for p in &c.input.observations {
        observations.extend(read_observations(&cfg.resolve(p))?);
    }
    Ok(Inputs { pos, control, observations })
}

/// Assembles the block from inputs plus extra observations (automatic tie points).
pub fn assemble(cfg: &LoadedConfig, inputs: &Inputs, extra: &[ImageObservation]) -> Result<(Block, AssemblyReport)> {
    let c = &cfg.config;
    let Some(camera) = c.camera.clone() else {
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

/// Stage entry: validates the inputs and stores them in the workspace.
pub fn run(ctx: &super::Ctx) -> Result<super::StageOutput> {
    let inputs = read_inputs(ctx.cfg)?;
    // Assemble once to surface every input error now, not in a later stage.
    let (block, rep) = assemble(ctx.cfg, &inputs, &[])?;
    let mut artifacts = std::collections::BTreeMap::new();
    let json = serde_json::to_vec(&StoredInputs {
        pos: inputs.pos.clone(),
        control: inputs.control.clone(),
        observations: inputs.observations.clone(),
    })?;
    ctx.ws.write_artifact("ingest", "inputs.json", &json, &mut artifacts)?;
    let mut roles = std::collections::BTreeMap::<&str, usize>::new();
    for c in &inputs.control {
        *roles.entry(c.role.name()).or_default() += 1;
    }
    let report = serde_json::json!({
        "pos_records": inputs.pos.records.len(),
        "local_frame": inputs.pos.frame,
        "control_points": roles,
        "operator_observations": inputs.observations.len(),
        "points": block.points.len(),
        "dropped_points": rep.dropped_points,
        "images_without_observations": rep.images_without_observations,
        "warnings": rep.warnings,
    });
    for w in &rep.warnings {
        crate::progress::warn(ctx.quiet, w);
    }
    Ok(super::StageOutput { artifacts, report, skipped: false })
}

#[derive(serde::Serialize, serde::Deserialize)]
struct StoredInputs {
    pos: PosFile,
    control: Vec<ControlPoint>,
    observations: Vec<ImageObservation>,
}

/// The inputs as stored by the ingest stage.
pub fn load_inputs(ws: &crate::workspace::Workspace) -> Result<Inputs> {
    let p = ws.inputs_json();
    let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
    let s: StoredInputs = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: damaged; rerun `isopipe run --from ingest`", p.display()))?;
    Ok(Inputs { pos: s.pos, control: s.control, observations: s.observations })
}

/// The adjustment block: stored inputs plus the automatic tie points, if any.
pub fn load_block(ctx: &super::Ctx) -> Result<(Block, AssemblyReport)> {
    let inputs = load_inputs(&ctx.ws)?;
    let tracks = ctx.ws.tracks_csv();
    let extra = if tracks.exists() { read_observations(&tracks)? } else { Vec::new() };
    assemble(ctx.cfg, &inputs, &extra)
}
