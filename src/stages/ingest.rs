//! Stage `ingest`: reads the POS, control and observation files named by the configuration
//! and assembles the block (frames are listed and matched to POS by the image front end).

use anyhow::{bail, Context, Result};

use crate::block::{AssemblyReport, Block, DefaultSigmas};
use crate::config::LoadedConfig;
use crate::io::control::{read_control, ControlPoint};
use crate::io::observations::{read_observations, ImageObservation};
use crate::io::pos::{read_pos, PosFile};

/// A frame matched to its POS record.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct FrameRecord {
    /// The POS `image` name.
    pub name: String,
    pub path: std::path::PathBuf,
}

/// Everything read from the input files.
pub struct Inputs {
    pub pos: PosFile,
    pub control: Vec<ControlPoint>,
    pub observations: Vec<ImageObservation>,
    /// Frames matched to POS records (empty without `[input] images`).
    pub frames: Vec<FrameRecord>,
    /// The camera from `[camera]`, or a first guess from EXIF.
    pub camera: Option<crate::geometry::Camera>,
    /// Mean terrain height from the frames' metadata, when they carry one.
    pub metadata_terrain_m: Option<f64>,
    pub warnings: Vec<String>,
}

/// `[input] pos = "exif"`: the POS comes from the frames' EXIF/XMP.
pub const POS_FROM_EXIF: &str = "exif";

pub fn read_inputs(cfg: &LoadedConfig) -> Result<Inputs> {
    use crate::frontend::{exif, ingest};
    let c = &cfg.config;
    let mut warnings = Vec::new();
    let frame_files = match &c.input.images {
        Some(dir) => {
            let dir = cfg.resolve(dir);
            let f = ingest::list_frames(&dir)?;
            if f.is_empty() {
                bail!("{}: no frames (jpg, png, tif) in the images folder", dir.display());
            }
            f
        }
        None => Vec::new(),
    };
    let need_metadata = c.input.pos == POS_FROM_EXIF || (c.camera.is_none() && !frame_files.is_empty());
    let metas: Vec<exif::FrameMetadata> = if need_metadata {
        use rayon::prelude::*;
        let files: Vec<_> = if c.input.pos == POS_FROM_EXIF { frame_files.clone() } else { frame_files[..1].to_vec() };
        files.par_iter().map(|f| exif::read_metadata(f)).collect::<Result<_, _>>()?
    } else {
        Vec::new()
    };
    let pos = if c.input.pos == POS_FROM_EXIF {
        if frame_files.is_empty() {
            bail!("[input] pos = \"exif\" needs [input] images");
        }
        let source = match c.frames.attitude_source {
            crate::config::AttitudeSourceConfig::Gimbal => exif::AttitudeSource::Gimbal,
            crate::config::AttitudeSourceConfig::Flight => exif::AttitudeSource::Flight,
        };
        let (pos, missing) = exif::pos_from_metadata(&metas, source);
        if !missing.is_empty() {
            warnings.push(format!(
                "{} frame(s) lack GPS or attitude metadata and get no POS: {}",
                missing.len(),
                missing.join(", ")
            ));
        }
        pos.context("no frame carries both GPS position and attitude metadata")?
    } else {
        read_pos(&cfg.resolve(&c.input.pos), &c.pos_format)?
    };
    let mut frames = Vec::new();
    if !frame_files.is_empty() {
        let nm = ingest::NameMatchConfig {
            patterns: c.frames.name_patterns.clone(),
            case_sensitive: c.frames.case_sensitive,
        };
        let m = ingest::match_frames(&frame_files, &pos, &nm)?;
        if !m.frames_without_pos.is_empty() {
            let names: Vec<String> = m.frames_without_pos.iter().map(|p| p.display().to_string()).collect();
            warnings.push(format!(
                "{} frame(s) have no POS record and are not used: {}",
                names.len(),
                names.join(", ")
            ));
        }
        if !m.pos_without_frames.is_empty() {
            warnings.push(format!(
                "{} POS record(s) have no frame: {}",
                m.pos_without_frames.len(),
                m.pos_without_frames.join(", ")
            ));
        }
        frames = m
            .matched
            .iter()
            .map(|f| FrameRecord { name: pos.records[f.pos_index].image.clone(), path: f.path.clone() })
            .collect();
    }
    let camera = match (&c.camera, metas.first()) {
        (Some(cam), _) => Some(cam.clone()),
        (None, Some(meta)) => {
            let (cam, note) = exif::first_guess_camera(meta)
                .context("no [camera] section and the frames' EXIF lacks a focal length")?;
            warnings.push(format!("no [camera] section: first guess from EXIF of {} ({note})", meta.file.display()));
            Some(cam)
        }
        (None, None) => None,
    };
    let metadata_terrain_m =
        if c.input.pos == POS_FROM_EXIF { exif::terrain_height_from_metadata(&metas) } else { None };
    let control = match &c.input.control {
        Some(p) => read_control(&cfg.resolve(p))?,
        None => Vec::new(),
    };
    let mut observations = Vec::new();
    for p in &c.input.observations {
        let p = cfg.resolve(p);
        // A folder is a COLMAP text model: its tracks become observations.
        if p.is_dir() {
            observations.extend(crate::io::colmap::read_colmap_tracks(&p)?);
        } else {
            observations.extend(read_observations(&p)?);
        }
    }
    warnings.extend(height_plausibility(&pos, &control, metadata_terrain_m.or(c.frames.terrain_height_m)));
    Ok(Inputs { pos, control, observations, frames, camera, metadata_terrain_m, warnings })
}

/// POS heights that do not fit the block: at or below the terrain, or far from the typical
/// flying height (a wrong height datum or a unit mix-up in one record).
fn height_plausibility(pos: &PosFile, control: &[ControlPoint], terrain_m: Option<f64>) -> Vec<String> {
    let terrain = terrain_m.or_else(|| {
        (!control.is_empty()).then(|| control.iter().map(|c| c.position_m[2]).sum::<f64>() / control.len() as f64)
    });
    let Some(terrain) = terrain else { return Vec::new() };
    let mut h: Vec<f64> = pos.records.iter().map(|r| r.position_m[2] - terrain).collect();
    h.sort_by(|a, b| a.total_cmp(b));
    let median = h[h.len() / 2];
    let mut out = Vec::new();
    for r in &pos.records {
        let hr = r.position_m[2] - terrain;
        if hr <= 0.0 || (median > 0.0 && (hr < 0.3 * median || hr > 3.0 * median)) {
            out.push(format!(
                "POS record `{}` (line {}): height {:.1} m above the mean terrain ({terrain:.1} m) while the block's median is {median:.1} m",
                r.image, r.line, hr
            ));
        }
    }
    out
}

/// Assembles the block from inputs plus extra observations (automatic tie points).
pub fn assemble(cfg: &LoadedConfig, inputs: &Inputs, extra: &[ImageObservation]) -> Result<(Block, AssemblyReport)> {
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

/// Stage entry: validates the inputs and stores them in the workspace.
pub fn run(ctx: &super::Ctx) -> Result<super::StageOutput> {
    let inputs = read_inputs(ctx.cfg)?;
    // Assemble once to surface every input error now, not in a later stage.
    let (block, mut rep) = assemble(ctx.cfg, &inputs, &[])?;
    if !inputs.frames.is_empty() {
        // Tie points come later from the frames: an image without operator measurements is
        // normal here, and points with one ray may gain more from the tracks.
        rep.warnings.retain(|w| !w.contains("have no observations") && !w.contains("fewer than 2 images"));
    }
    let mut artifacts = std::collections::BTreeMap::new();
    let json = serde_json::to_vec(&StoredInputs {
        pos: inputs.pos.clone(),
        control: inputs.control.clone(),
        observations: inputs.observations.clone(),
        frames: inputs.frames.clone(),
        camera: inputs.camera.clone(),
        metadata_terrain_m: inputs.metadata_terrain_m,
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
        "frames": inputs.frames.len(),
        "camera": inputs.camera,
        "points": block.points.len(),
        "dropped_points": rep.dropped_points,
        "images_without_observations": rep.images_without_observations,
        "warnings": inputs.warnings.iter().chain(rep.warnings.iter()).collect::<Vec<_>>(),
    });
    for w in inputs.warnings.iter().chain(rep.warnings.iter()) {
        crate::progress::warn(ctx.quiet, w);
    }
    Ok(super::StageOutput { artifacts, report, skipped: false })
}

#[derive(serde::Serialize, serde::Deserialize)]
struct StoredInputs {
    pos: PosFile,
    control: Vec<ControlPoint>,
    observations: Vec<ImageObservation>,
    frames: Vec<FrameRecord>,
    camera: Option<crate::geometry::Camera>,
    metadata_terrain_m: Option<f64>,
}

/// The inputs as stored by the ingest stage.
pub fn load_inputs(ws: &crate::workspace::Workspace) -> Result<Inputs> {
    let p = ws.inputs_json();
    let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
    let s: StoredInputs = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: damaged; rerun `isopipe run --from ingest`", p.display()))?;
    Ok(Inputs {
        pos: s.pos,
        control: s.control,
        observations: s.observations,
        frames: s.frames,
        camera: s.camera,
        metadata_terrain_m: s.metadata_terrain_m,
        warnings: Vec::new(),
    })
}

/// The adjustment block: stored inputs plus the automatic tie points, if any.
pub fn load_block(ctx: &super::Ctx) -> Result<(Block, AssemblyReport)> {
    let mut inputs = load_inputs(&ctx.ws)?;
    if ctx.cfg.config.frames.fix_heading_flips && ctx.has_images() {
        if let Some(flips) = super::frontend::load_heading_flips(&ctx.ws) {
            // A POS heading 180° off is a blunder of the POS record, not noise: turn the body
            // about the vertical and say so.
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
    let tracks = ctx.ws.tracks_csv();
    let extra = if tracks.exists() { read_observations(&tracks)? } else { Vec::new() };
    let (block, mut rep) = assemble(ctx.cfg, &inputs, &extra)?;
    rep.warnings.splice(0..0, inputs.warnings);
    Ok((block, rep))
}
