//! POS-guided control-point measurement (`isopipe measure`): for each control and check point
//! the image chips around its direct-georeferencing prediction in every frame that sees it,
//! an automatic centre proposal per chip ([`centre`]), and the operator's confirmed
//! measurements written to an observation CSV after every click ([`session`]), served as one
//! local page ([`server`]).

pub mod centre;
pub mod predict;
pub mod server;
pub mod session;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::geometry::Camera;
use crate::stages::Ctx;
use crate::workspace::{StageId, StageState};

/// Frames are offered where the DG prediction lies inside the frame grown by this (px): the
/// nominal mounting's error can put a target near the border just outside it (with the
/// fixture's 1° boresight error, up to some 20 px); a chip without target gets no proposal.
pub const MARGIN_PX: f64 = -24.0;
/// How far from the DG prediction the centring searches (px): the nominal mounting's
/// boresight error times the flying height, in pixels, must stay within it.
pub const SEARCH_RADIUS_PX: f64 = 45.0;
/// Half the side of a served chip (px).
pub const CHIP_HALF_PX: i64 = 96;

/// One point in one frame, as offered to the operator.
#[derive(Clone, Debug)]
pub struct Item {
    pub prediction: predict::Prediction,
    pub role: String,
    pub path: PathBuf,
}

/// What the server needs: the camera, the offered chips and the session.
pub struct Project {
    /// The reference camera: the page's frame size (a rig's cameras of another size are not
    /// laid out apart yet).
    pub camera: Camera,
    /// Each frame's camera: where a measurement may lie.
    pub frame_cameras: HashMap<String, Camera>,
    pub items: Vec<Item>,
    pub session: session::Session,
}

/// `measured_observations.csv` next to the configuration.
pub fn default_out(ctx: &Ctx) -> PathBuf {
    ctx.cfg.base_dir.join("measured_observations.csv")
}

/// The output may not lie in the workspace's stage folders (a stage run would delete it).
pub fn guard_out(ctx: &Ctx, out: &Path) -> Result<()> {
    let abs = if out.is_absolute() { out.to_path_buf() } else { std::env::current_dir()?.join(out) };
    let parent = abs.parent().context("--out has no folder")?;
    let parent = parent
        .canonicalize()
        .with_context(|| format!("--out {}: folder {} not found", out.display(), parent.display()))?;
    let ws = ctx.ws.root.canonicalize().unwrap_or_else(|_| ctx.ws.root.clone());
    if StageId::ALL.iter().any(|s| parent.starts_with(ws.join(s.name()))) {
        bail!(
            "--out {}: inside the workspace's stage folders ({}), which the pipeline rewrites; write it next to pipeline.toml",
            out.display(),
            ws.display()
        );
    }
    Ok(())
}

/// Reads the ingested inputs and predicts every control point in every frame.
pub fn prepare(ctx: &Ctx, out: &Path) -> Result<Project> {
    if !ctx.has_images() {
        bail!("{}: no [input] images: measuring needs the frames", ctx.cfg.path.display());
    }
    let hint = "run `isopipe run --until ingest` first";
    let states = ctx.states()?;
    match states.get(&StageId::Ingest) {
        Some(StageState::Fresh) => {}
        Some(StageState::Missing) | None => bail!("the ingest stage has not run: {hint}"),
        Some(StageState::Stale(why)) | Some(StageState::Waiting(why)) => {
            bail!("the ingest stage is stale ({}): {hint}", why.join("; "))
        }
    }
    let mut inputs = ctx.ws.load_inputs().with_context(|| format!("reading the ingested inputs: {hint}"))?;
    let camera =
        inputs.camera.clone().with_context(|| format!("{}: no camera (add [camera])", ctx.cfg.path.display()))?;
    if inputs.control.is_empty() {
        bail!("{}: [input] control lists no control or check points", ctx.cfg.path.display());
    }
    // POS headings the matches stage found 180° off, as the adjustment takes them.
    if ctx.cfg.config.frames.fix_heading_flips {
        if let Some(flips) = ctx.ws.load_heading_flips() {
            let rz = crate::geometry::rot_z(std::f64::consts::PI);
            for r in inputs.pos.records.iter_mut().filter(|r| flips.flipped.contains(&r.image)) {
                r.body_to_ground = rz * r.body_to_ground;
            }
        }
    }
    // The pairs stage's priors (mount turn found from the images) when present, else [mounting].
    let mounting = match ctx.ws.load_priors() {
        Ok(p) => (p.lever_arm_m, p.boresight_deg),
        Err(_) => (ctx.cfg.config.mounting.lever_arm_m, ctx.cfg.config.mounting.boresight_deg),
    };
    let images = ctx.cfg.resolve(ctx.cfg.config.input.images.as_deref().unwrap_or("."));
    let paths: HashMap<String, PathBuf> = inputs
        .frames
        .iter()
        .map(|f| {
            // Ingest stores the path as found (relative to the folder it ran in): else the
            // file of that name in `[input] images`.
            let in_images = images.join(f.path.file_name().unwrap_or_default());
            let p = if f.path.exists() || !in_images.exists() { f.path.clone() } else { in_images };
            (f.name.clone(), p)
        })
        .collect();
    let names: Vec<String> = inputs.frames.iter().map(|f| f.name.clone()).collect();
    let roles: HashMap<&str, &str> = inputs.control.iter().map(|c| (c.name.as_str(), c.role.name())).collect();
    // Each frame through its own camera and nominal mounting (a rig's through its [[camera]]).
    let frames = crate::stages::frame_geometry_of(
        names.iter().map(String::as_str),
        &inputs.pos,
        &ctx.frame_cameras(&inputs, mounting)?,
    );
    let frame_cameras: HashMap<String, Camera> = frames.iter().map(|f| (f.name.clone(), f.camera.clone())).collect();
    let items = predict::predict(&frames, &inputs.control, MARGIN_PX)
        .into_iter()
        .map(|p| Item {
            role: roles.get(p.point.as_str()).copied().unwrap_or("").to_string(),
            path: paths[&p.frame].clone(),
            prediction: p,
        })
        .collect::<Vec<_>>();
    if items.is_empty() {
        bail!("no control point projects into any frame with the nominal mounting: check [mounting] and the control coordinates");
    }
    let session = session::Session::open(out)?;
    Ok(Project { camera, frame_cameras, items, session })
}
