//! Stage `ingest`: reads the POS, control and observation files named by the configuration
//! and assembles the block (frames are listed and matched to POS by the image front end).

use anyhow::{bail, Context, Result};

use crate::config::LoadedConfig;
use crate::io::control::read_control;
use crate::io::observations::read_observations;
use crate::io::pos::read_pos;

use super::{Ctx, Stage, StageId, StageOutput};
use crate::artifacts::{FrameRecord, Inputs, LeftOutFrame, MetadataReport};
use crate::warnings::{Warning, WarningKind};
use crate::workspace::Dependencies;

/// Reads every frame's metadata in parallel. Unreadable frames stop the run under
/// `[frames] on_unreadable = "fail"`; otherwise they are warned about and get no metadata (the
/// features stage then skips them as unreadable, or they have no POS).
fn read_all_metadata(
    files: &[std::path::PathBuf],
    on_unreadable: crate::config::OnUnreadable,
    warnings: &mut Vec<Warning>,
) -> Result<Vec<crate::io::exif::FrameMetadata>> {
    use rayon::prelude::*;
    let read: Vec<_> = files.par_iter().map(|f| crate::io::exif::read_metadata(f)).collect();
    let mut metas = Vec::with_capacity(files.len());
    for r in read {
        match r {
            Ok(m) => metas.push(m),
            Err(e) if on_unreadable == crate::config::OnUnreadable::Fail => {
                return Err(e).context("reading the frames' metadata ([frames] on_unreadable = \"fail\")")
            }
            Err(e) => warnings
                .push(Warning::new(WarningKind::UnreadableFrame, format!("cannot read the metadata of a frame: {e}"))),
        }
    }
    Ok(metas)
}

/// Counts per value.
fn histogram<'a>(it: impl Iterator<Item = &'a str>) -> std::collections::BTreeMap<String, usize> {
    let mut h = std::collections::BTreeMap::new();
    for k in it {
        *h.entry(k.to_string()).or_default() += 1;
    }
    h
}

pub fn read_inputs(cfg: &LoadedConfig) -> Result<Inputs> {
    use crate::frontend::ingest;
    use crate::io::exif;
    let c = &cfg.config;
    let mut warnings = Vec::new();
    let from_exif = c.input.pos_from_exif();
    let mut frame_files = match &c.input.images {
        Some(dir) => {
            let dir = cfg.resolve(dir);
            let f = ingest::list_frames(&dir)?;
            if f.is_empty() {
                bail!("{}: no frames (jpg, png, tif) in the images folder", dir.display());
            }
            f
        }
        None if from_exif => bail!("[input] pos = \"exif\" needs [input] images"),
        None => Vec::new(),
    };
    // Every frame's metadata: the POS of each, and the camera of the block from all of them.
    let is_rig = !c.rig.is_empty();
    let need_metadata = from_exif || (c.camera.is_none() && !is_rig && !frame_files.is_empty());
    let mut metas = if need_metadata {
        read_all_metadata(&frame_files, c.frames.on_unreadable, &mut warnings)?
    } else {
        Vec::new()
    };
    let mut report = MetadataReport::default();
    let mut left_out = Vec::new();
    let camera = match &c.camera {
        // A rig: each frame's camera is known only once the frame has its POS record (the
        // POS column `camera` or an image_pattern); sizes are checked then, in `rig_frames`.
        _ if is_rig => {
            report.camera_source = Some(format!("[[camera]]: a rig of {} cameras", c.rig.len()));
            Some(c.rig[0].iop.clone())
        }
        Some(cam) => {
            // The block has one camera: frames of another size cannot be its frames. Frames
            // whose size cannot be read are left to the features stage (skipped as unreadable).
            use rayon::prelude::*;
            let sizes: Vec<Option<(u32, u32)>> = if need_metadata {
                frame_files
                    .iter()
                    .map(|f| metas.iter().find(|m| &m.file == f).map(|m| (m.width_px, m.height_px)))
                    .collect()
            } else {
                frame_files.par_iter().map(|f| image::image_dimensions(f).ok()).collect()
            };
            for (f, size) in frame_files.iter().zip(sizes) {
                if let Some((w, h)) = size.filter(|s| *s != (cam.width_px, cam.height_px)) {
                    left_out.push(LeftOutFrame {
                        file: f.clone(),
                        reason: format!("{w}×{h} px differs from [camera] {}×{} px", cam.width_px, cam.height_px),
                    });
                }
            }
            report.camera_source = Some("[camera]".into());
            Some(cam.clone())
        }
        None if !metas.is_empty() => {
            let groups = ingest::group_by_camera(&metas);
            for (i, reason) in groups.left_out() {
                left_out.push(LeftOutFrame { file: metas[i].file.clone(), reason });
            }
            let (key, members) = groups.block().expect("frames with metadata form a group");
            let (cam, note) = exif::group_camera_guess(&metas, members)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("{}: no [camera] section", cfg.path.display()))?;
            let note = format!("from the EXIF of the {} frame(s) of {} ({note})", members.len(), key.describe());
            if groups.tied() {
                warnings.push(Warning::new(
                    WarningKind::Camera,
                    format!(
                        "two cameras have {} frames each; the block camera is {}, the one of the earliest frame",
                        members.len(),
                        key.describe()
                    ),
                ));
            }
            warnings.push(Warning::new(WarningKind::Camera, format!("no [camera] section: first guess {note}")));
            report.camera_groups = groups.groups.iter().map(|(k, m)| (k.describe(), m.len())).collect();
            report.camera_source = Some(note);
            Some(cam)
        }
        None => None,
    };
    if !left_out.is_empty() {
        warnings.push(Warning::new(
            WarningKind::Camera,
            format!(
                "{} frame(s) of another camera are left out (the block has one camera): {}",
                left_out.len(),
                listed(&left_out)
            ),
        ));
        let out: std::collections::HashSet<&std::path::Path> = left_out.iter().map(|l| l.file.as_path()).collect();
        frame_files.retain(|f| !out.contains(f.as_path()));
        metas.retain(|m| !out.contains(m.file.as_path()));
    }
    let mut mount_unknown = false;
    let geoid = super::load_geoid(cfg)?;
    let mut pos = if from_exif {
        let source = match c.frames.attitude_source {
            crate::config::AttitudeSourceConfig::Auto => exif::AttitudeSource::Auto,
            crate::config::AttitudeSourceConfig::Gimbal => exif::AttitudeSource::Gimbal,
            crate::config::AttitudeSourceConfig::Flight => exif::AttitudeSource::Flight,
        };
        let md = exif::pos_from_metadata_detailed(&metas, source);
        if !md.without_position.is_empty() {
            warnings.push(Warning::new(
                WarningKind::FrameMetadata,
                format!(
                    "{} frame(s) carry no GPS position (EXIF GPS, drone-dji or sensefly XMP) and get no POS: {}",
                    md.without_position.len(),
                    md.without_position.join(", ")
                ),
            ));
        }
        if !md.level.is_empty() {
            warnings.push(Warning::new(WarningKind::FrameMetadata, format!(
                "{} frame(s) have a position but no attitude of the kind chosen ([frames] attitude_source): level, heading from the course or the neighbouring frames, σ {:.0}″: {}",
                md.level.len(),
                exif::LEVEL_ATTITUDE_SIGMA_ARCSEC,
                md.level.join(", ")
            )));
        }
        if !md.airframe.is_empty() {
            warnings.push(Warning::new(WarningKind::FrameMetadata, format!(
                "{} frame(s) carry only the airframe's attitude ({}): the camera is taken as fixed with the top of the image towards the nose, so the mounting is known only up to a coarse rotation",
                md.airframe.len(),
                histogram(md.frames.iter().filter(|f| f.attitude_is_airframe).filter_map(|f| f.attitude_source.as_deref()))
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        let not_fixed: Vec<&str> =
            md.frames.iter().filter(|f| matches!(f.rtk_flag, Some(x) if x != 50)).map(|f| f.image.as_str()).collect();
        if !not_fixed.is_empty() {
            warnings.push(Warning::new(
                WarningKind::FrameMetadata,
                format!(
                    "{} frame(s) without an RTK fixed solution (drone-dji RtkFlag ≠ 50): {}",
                    not_fixed.len(),
                    not_fixed.join(", ")
                ),
            ));
        }
        report.position_dialects = histogram(md.frames.iter().filter_map(|f| f.position_source.as_deref()));
        report.attitude_dialects = histogram(md.frames.iter().filter_map(|f| f.attitude_source.as_deref()));
        report.attitude_is_airframe = !md.airframe.is_empty();
        mount_unknown = !md.airframe.is_empty() || !md.level.is_empty();
        report.frames_metadata = md.frames;
        md.pos.context("no frame carries a GPS position (EXIF GPS, drone-dji or sensefly XMP)")?
    } else {
        let crs = super::file_crs(c.crs.pos.as_deref(), c.crs.pos_heights, &geoid, "[crs] pos")?;
        read_pos(&cfg.resolve(&c.input.pos), &c.pos_format, crs.as_ref())?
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
            warnings.push(Warning::new(
                WarningKind::FrameNames,
                format!("{} frame(s) have no POS record and are not used: {}", names.len(), names.join(", ")),
            ));
        }
        if !m.pos_without_frames.is_empty() {
            warnings.push(Warning::new(
                WarningKind::FrameNames,
                format!(
                    "{} POS record(s) have no frame: {}",
                    m.pos_without_frames.len(),
                    m.pos_without_frames.join(", ")
                ),
            ));
        }
        frames = m
            .matched
            .iter()
            .map(|f| FrameRecord { name: pos.records[f.pos_index].image.clone(), path: f.path.clone() })
            .collect();
    }
    // A rig's frames of no camera of the rig: left out, with their POS records (the block has
    // no camera to put them through) and, further down, the measurements made in them.
    let mut not_in_rig = std::collections::HashSet::new();
    if is_rig {
        let (out, dropped) = rig_frames(&c.rig, &mut pos, &mut frames);
        not_in_rig = dropped;
        if !out.is_empty() {
            warnings.push(Warning::new(
                WarningKind::Camera,
                format!("{} frame(s) are left out, not frames of a [[camera]] of the rig: {}", out.len(), listed(&out)),
            ));
            left_out.extend(out);
        }
    }
    // Heights above take-off are in the height system of the metadata positions: only then.
    let terrain = if from_exif { exif::terrain_from_metadata(&metas) } else { None };
    let metadata_terrain_m = terrain.as_ref().map(|t| t.height_m);
    report.terrain = terrain;
    let control_crs = super::file_crs(c.crs.control(), c.crs.control_heights(), &geoid, "[crs] control")?;
    let control = match &c.input.control {
        Some(p) => {
            let to_block = match (&control_crs, &pos.frame) {
                (Some(crs), Some(frame)) => Some((crs, frame)),
                (Some(crs), None) => bail!(
                    "[crs] control = `{}`: the POS positions are local x,y,z, so there is no geodetic frame to put the control points in (give the POS in a CRS too)",
                    crs.definition
                ),
                (None, _) => None,
            };
            read_control(&cfg.resolve(p), to_block)?
        }
        None => Vec::new(),
    };
    let mut observations = Vec::new();
    let mut control = control;
    if let Some(p) = &c.input.gcp_list {
        let (gcp_control, gcp_obs) = read_gcp_list(cfg, &cfg.resolve(p), &geoid, pos.frame.as_ref(), &mut warnings)?;
        control.extend(gcp_control);
        observations.extend(gcp_obs);
    }
    for p in &c.input.observations {
        let p = cfg.resolve(p);
        // A folder is a COLMAP text model: its tracks become observations.
        if p.is_dir() {
            observations.extend(crate::io::colmap::read_colmap_tracks(&p)?);
        } else {
            observations.extend(read_observations(&p)?);
        }
    }
    for p in &c.input.pix4d_marks {
        observations.extend(crate::io::pix4d_marks::read_pix4d_marks(&cfg.resolve(p))?);
    }
    for p in &c.input.metashape_markers {
        let mut markers = crate::io::export::read_metashape_markers(&cfg.resolve(p))?;
        names_by_stem(&mut markers, &pos);
        observations.extend(markers);
    }
    if !not_in_rig.is_empty() {
        let before = observations.len();
        observations.retain(|o| !not_in_rig.contains(&o.image));
        if observations.len() < before {
            warnings.push(Warning::new(
                WarningKind::Camera,
                format!(
                    "{} image measurement(s) are in frames of no [[camera]] of the rig and are not used",
                    before - observations.len()
                ),
            ));
        }
    }
    let assumed = match (c.frames.terrain_height_m, metadata_terrain_m) {
        (Some(h), _) => Some((h, "frames.terrain_height_m")),
        (None, Some(h)) => Some((h, "the frames' heights above take-off")),
        _ => None,
    };
    warnings.extend(crate::io::pos::height_plausibility(&pos, &control, assumed));
    Ok(Inputs {
        pos,
        control,
        observations,
        frames,
        camera,
        metadata_terrain_m,
        mount_unknown,
        warnings,
        left_out,
        metadata: need_metadata.then_some(report),
    })
}

/// Frames left out, each with its reason, for a warning.
fn listed(left_out: &[LeftOutFrame]) -> String {
    left_out.iter().map(|l| format!("{} ({})", l.file.display(), l.reason)).collect::<Vec<_>>().join(", ")
}

/// A rig's frames: names each POS record's camera (the POS column `camera`, else the first
/// `[[camera]]` whose image_pattern matches the POS image name or the frame's file name) and
/// leaves out the frames of no camera or of another size than their camera's, so that every
/// later stage sees each frame with its own camera. The POS records of the frames of no camera
/// are removed too; their names are returned with the frames left out.
fn rig_frames(
    rig: &[crate::config::RigCameraConfig],
    pos: &mut crate::io::pos::PosFile,
    frames: &mut Vec<FrameRecord>,
) -> (Vec<LeftOutFrame>, std::collections::HashSet<String>) {
    use rayon::prelude::*;
    let by_name = pos.index();
    let file_name = |f: &FrameRecord| f.path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
    // (record index, camera index or why none)
    let resolved: Vec<(usize, Result<usize, String>)> = frames
        .iter()
        .map(|f| {
            let r = by_name[f.name.as_str()];
            let rec = &pos.records[r];
            let cam = match &rec.camera {
                Some(name) => rig.iter().position(|k| &k.name == name).ok_or_else(|| {
                    format!(
                        "POS column camera = `{name}` names no [[camera]] (the rig has {})",
                        rig.iter().map(|k| k.name.as_str()).collect::<Vec<_>>().join(", ")
                    )
                }),
                None => {
                    let file = file_name(f);
                    rig.iter()
                        .position(|k| {
                            k.image_pattern.as_deref().is_some_and(|p| {
                                crate::config::matches_pattern(p, &rec.image)
                                    || crate::config::matches_pattern(p, &file)
                            })
                        })
                        .ok_or_else(|| {
                            "no POS column camera and no [[camera]] image_pattern matches the frame".to_string()
                        })
                }
            };
            (r, cam)
        })
        .collect();
    let sizes: Vec<Option<(u32, u32)>> = frames.par_iter().map(|f| image::image_dimensions(&f.path).ok()).collect();
    let mut left_out = Vec::new();
    let mut no_camera = std::collections::HashSet::new();
    let mut keep = Vec::with_capacity(frames.len());
    for ((f, (r, cam)), size) in frames.iter().zip(resolved).zip(sizes) {
        let k = match cam {
            Ok(k) => k,
            Err(reason) => {
                left_out.push(LeftOutFrame { file: f.path.clone(), reason });
                no_camera.insert(pos.records[r].image.clone());
                keep.push(false);
                continue;
            }
        };
        let iop = &rig[k].iop;
        // Frames whose size cannot be read are left to the features stage (skipped as unreadable).
        if let Some((w, h)) = size.filter(|s| *s != (iop.width_px, iop.height_px)) {
            left_out.push(LeftOutFrame {
                file: f.path.clone(),
                reason: format!(
                    "{w}×{h} px differs from [[camera]] `{}` {}×{} px",
                    rig[k].name, iop.width_px, iop.height_px
                ),
            });
            keep.push(false);
            continue;
        }
        pos.records[r].camera = Some(rig[k].name.clone());
        keep.push(true);
    }
    let mut it = keep.into_iter();
    frames.retain(|_| it.next().unwrap_or(false));
    pos.records.retain(|r| !no_camera.contains(&r.image));
    (left_out, no_camera)
}

/// Metashape labels its cameras by the file name without extension: a measurement whose image
/// is not a POS image takes the POS image of that stem, when exactly one has it.
fn names_by_stem(observations: &mut [crate::io::observations::ImageObservation], pos: &crate::io::pos::PosFile) {
    let stem = |n: &str| std::path::Path::new(n).file_stem().and_then(|s| s.to_str()).unwrap_or(n).to_string();
    let names: std::collections::HashSet<&str> = pos.records.iter().map(|r| r.image.as_str()).collect();
    let mut by_stem: std::collections::HashMap<String, Vec<&str>> = std::collections::HashMap::new();
    for r in &pos.records {
        by_stem.entry(stem(&r.image)).or_default().push(&r.image);
    }
    for o in observations.iter_mut().filter(|o| !names.contains(o.image.as_str())) {
        if let Some([only]) = by_stem.get(&stem(&o.image)).map(Vec::as_slice) {
            o.image = only.to_string();
        }
    }
}

/// The control points of an ODM `gcp_list.txt` in the block frame (its own CRS; heights above
/// the geoid with `[crs] control_heights = "geoid"`), those named in `[input]
/// gcp_check_points` as check points, and their image measurements.
fn read_gcp_list(
    cfg: &LoadedConfig,
    file: &std::path::Path,
    geoid: &Option<std::sync::Arc<crate::io::geoid::GeoidGrid>>,
    frame: Option<&crate::geometry::EnuFrame>,
    warnings: &mut Vec<Warning>,
) -> Result<(Vec<crate::io::control::ControlPoint>, Vec<crate::io::observations::ImageObservation>)> {
    let c = &cfg.config;
    let list = crate::io::odm_gcp::read_odm_gcp(file, crate::geometry::Vec3::from(c.input.gcp_sigma_m))?;
    let Some(frame) = frame else {
        bail!(
            "{}: its points are in `{}`, but the POS positions are local x,y,z: there is no geodetic frame to put them in (give the POS in a CRS)",
            file.display(),
            list.crs
        );
    };
    let crs =
        super::file_crs(Some(&list.crs), c.crs.control_heights(), geoid, &format!("{} (CRS line)", file.display()))?
            .context("a gcp_list always names its CRS")?;
    let mut points = list.control_points(Some((&crs, frame)))?;
    for name in &c.input.gcp_check_points {
        match points.iter_mut().find(|p| &p.name == name) {
            Some(p) => p.role = crate::io::control::ControlRole::Check,
            None => bail!("[input] gcp_check_points: `{name}` is not a point of {}", file.display()),
        }
    }
    warnings.extend(list.warnings.iter().map(|w| Warning::new(WarningKind::ControlMeasurement, w.clone())));
    Ok((points, list.observations))
}

/// The reference frames the inputs were read in and the block is adjusted in
/// (`ingest/report.json` `reference_frames`).
fn reference_frames(cfg: &LoadedConfig, inputs: &Inputs) -> serde_json::Value {
    let c = &cfg.config;
    let geodetic = inputs.pos.frame.is_some();
    let pos = match (&c.crs.pos, c.input.pos_from_exif(), geodetic) {
        (Some(d), _, _) => d.clone(),
        (None, true, _) => "EPSG:4979 (WGS84 from the frames' EXIF/XMP)".into(),
        (None, false, true) => "EPSG:4979 (WGS84 lat, lon, ellipsoidal h)".into(),
        (None, false, false) => "local Cartesian x, y, z (no [crs])".into(),
    };
    let adjustment = match inputs.pos.frame {
        Some(f) => format!(
            "topocentric ENU (x east, y north, z up) at latitude {:.8}°, longitude {:.8}°, origin on the WGS84 ellipsoid",
            f.origin_lat_deg, f.origin_lon_deg
        ),
        None => "the POS file's x, y, z".into(),
    };
    serde_json::json!({
        "pos": pos,
        "control": c.crs.control().map(str::to_string).unwrap_or_else(|| "the adjustment frame (no [crs] control)".into()),
        "output": c.crs.output(),
        "adjustment": adjustment,
        "attitude": inputs.pos.attitude_frame,
    })
}

/// Validates the inputs and stores them in the workspace.
pub struct IngestStage;

impl Stage for IngestStage {
    fn upstream(&self) -> &'static [StageId] {
        &[]
    }

    fn reads(&self, ctx: &Ctx, d: &mut Dependencies) -> Result<()> {
        let c = &ctx.cfg.config;
        d.config_value("input.images", &c.input.images);
        d.config_value("input.pos", &c.input.pos);
        d.config_value("pos_format", &c.pos_format);
        d.config_value("crs.pos", &c.crs.pos);
        d.config_value("crs.control", &c.crs.control());
        d.config_value("crs.pos_heights", &c.crs.pos_heights);
        d.config_value("crs.control_heights", &c.crs.control_heights());
        ctx.geoid_file(d)?;
        d.config_value("camera", &c.camera);
        // A rig's frames are checked against their camera's size (rig_frames).
        super::rig_keys(c, d);
        // Name matching, unreadable frames, attitude source; the terrain height only for the
        // height-plausibility warnings (the inputs it stores do not hold it).
        d.config_value("frames", &c.frames);
        if let Some(pos) = c.input.pos_file() {
            let pos = ctx.cfg.resolve(pos);
            d.input_file(&pos).with_context(|| format!("reading POS file {}", pos.display()))?;
        }
        if let Some(dir) = &c.input.images {
            d.frame_files(&ctx.cfg.resolve(dir))?;
        }
        if let Some(p) = &c.input.control {
            let p = ctx.cfg.resolve(p);
            d.input_file(&p).with_context(|| format!("reading control file {}", p.display()))?;
        }
        if let Some(p) = &c.input.gcp_list {
            d.config_value("input.gcp_list", &c.input.gcp_list);
            d.config_value("input.gcp_sigma_m", &c.input.gcp_sigma_m);
            d.config_value("input.gcp_check_points", &c.input.gcp_check_points);
            let p = ctx.cfg.resolve(p);
            d.input_file(&p).with_context(|| format!("reading GCP file {}", p.display()))?;
        }
        for p in &c.input.pix4d_marks {
            let p = ctx.cfg.resolve(p);
            d.input_file(&p).with_context(|| format!("reading Pix4D marks file {}", p.display()))?;
        }
        for p in &c.input.metashape_markers {
            let p = ctx.cfg.resolve(p);
            d.input_file(&p).with_context(|| format!("reading Metashape markers file {}", p.display()))?;
        }
        for p in &c.input.observations {
            let p = ctx.cfg.resolve(p);
            let files = if p.is_dir() { vec![p.join("images.txt"), p.join("points3D.txt")] } else { vec![p] };
            for f in files {
                d.input_file(&f).with_context(|| format!("reading observation file {}", f.display()))?;
            }
        }
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<StageOutput> {
        let inputs = read_inputs(ctx.cfg)?;
        // Assemble once to surface every input error now, not in a later stage.
        let (block, mut rep) = super::assemble(ctx.cfg, &inputs, &[])?;
        if !inputs.frames.is_empty() {
            // Tie points come later from the frames: an image without operator measurements is
            // normal here, and points with one ray may gain more from the tracks.
            rep.warnings.retain(|w| !matches!(w.kind, WarningKind::ImageWithoutObservations | WarningKind::FewRays));
        }
        let mut artifacts = std::collections::BTreeMap::new();
        ctx.ws.save_inputs(&inputs, &mut artifacts)?;
        let mut roles = std::collections::BTreeMap::<&str, usize>::new();
        for c in &inputs.control {
            *roles.entry(c.role.name()).or_default() += 1;
        }
        let mut report = serde_json::json!({
            "pos_records": inputs.pos.records.len(),
            "local_frame": inputs.pos.frame,
            "reference_frames": reference_frames(ctx.cfg, &inputs),
            "control_points": roles,
            "operator_observations": inputs.observations.len(),
            "frames": inputs.frames.len(),
            "frames_left_out": inputs.left_out,
            "camera": inputs.camera,
            "points": block.points.len(),
            "dropped_points": rep.dropped_points,
            "images_without_observations": rep.images_without_observations,
        });
        let warnings: Vec<Warning> = inputs.warnings.iter().chain(rep.warnings.iter()).cloned().collect();
        if let (Some(md), Some(obj)) = (&inputs.metadata, report.as_object_mut()) {
            if let Ok(serde_json::Value::Object(m)) = serde_json::to_value(md) {
                obj.extend(m);
            }
        }
        crate::warnings::add_to_report(&mut report, ctx.quiet, &warnings);
        Ok(super::StageOutput { artifacts, report, skipped: false })
    }
}
