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
    Ok(Inputs {
        pos,
        control,
        observations,
    })
}

/// Assembles the block from inputs plus extra observations (automatic tie points).
pub fn assemble(
    cfg: &LoadedConfig,
    inputs: &Inputs,
    extra: &[ImageObservation],
) -> Result<(Block, AssemblyReport)> {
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
    let (block, report) = Block::assemble(camera, &inputs.pos, &inputs.control, &all, sig)
        .context("assembling the block")?;
    Ok((block, report))
}
