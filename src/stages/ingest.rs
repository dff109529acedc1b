//! Stage `ingest`: reads the POS, control and observation files named by the configuration
//! and assembles the block (frames are listed and matched to POS by the image front end).

use anyhow::{bail, Context, Result};

use crate::config::LoadedConfig;
use crate::io::control::{read_control, ControlPoint};
use crate::io::observations::read_observations;
use crate::io::pos::{read_pos, PosFile};

use crate::artifacts::{FrameRecord, Inputs, LeftOutFrame, MetadataReport};

/// `[input] pos = "exif"`: the POS comes from the frames' EXIF/XMP.
pub const POS_FROM_EXIF: &str = "exif";

/// Reads every frame's metadata in parallel. Unreadable frames stop the run under
/// `[frames] on_unreadable = "fail"`; otherwise they are warned about and get no metadata (the
/// features stage then skips them as unreadable, or they have no POS).
fn read_all_metadata(
    files: &[std::path::PathBuf],
    on_unreadable: crate::config::OnUnreadable,
    warnings: &mut Vec<String>,
) -> Result<Vec<crate::frontend::exif::FrameMetadata>> {
    use rayon::prelude::*;
    let read: Vec<_> = files.par_iter().map(|f| crate::frontend::exif::read_metadata(f)).collect();
    let mut metas = Vec::with_capacity(files.len());
    for r in read {
        match r {
            Ok(m) => metas.push(m),
            Err(e) if on_unreadable == crate::config::OnUnreadable::Fail => {
                return Err(e).context("reading the frames' metadata ([frames] on_unreadable = \"fail\")")
            }
            Err(e) => warnings.push(format!("cannot read the metadata of a frame: {e}")),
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
    use crate::frontend::{exif, ingest};
    let c = &cfg.config;
    let mut warnings = Vec::new();
    let from_exif = c.input.pos == POS_FROM_EXIF;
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
    let need_metadata = from_exif || (c.camera.is_none() && !frame_files.is_empty());
    let mut metas = if need_metadata {
        read_all_metadata(&frame_files, c.frames.on_unreadable, &mut warnings)?
    } else {
        Vec::new()
    };
    let mut report = MetadataReport::default();
    let mut left_out = Vec::new();
    let camera = match &c.camera {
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
                warnings.push(format!(
                    "two cameras have {} frames each; the block camera is {}, the one of the earliest frame",
                    members.len(),
                    key.describe()
                ));
            }
            warnings.push(format!("no [camera] section: first guess {note}"));
            report.camera_groups = groups.groups.iter().map(|(k, m)| (k.describe(), m.len())).collect();
            report.camera_source = Some(note);
            Some(cam)
        }
        None => None,
    };
    if !left_out.is_empty() {
        warnings.push(format!(
            "{} frame(s) of another camera are left out (the block has one camera): {}",
            left_out.len(),
            left_out.iter().map(|l| format!("{} ({})", l.file.display(), l.reason)).collect::<Vec<_>>().join(", ")
        ));
        let out: std::collections::HashSet<&std::path::Path> = left_out.iter().map(|l| l.file.as_path()).collect();
        frame_files.retain(|f| !out.contains(f.as_path()));
        metas.retain(|m| !out.contains(m.file.as_path()));
    }
    let mut mount_unknown = false;
    let geoid = super::load_geoid(cfg)?;
    let pos = if from_exif {
        let source = match c.frames.attitude_source {
            crate::config::AttitudeSourceConfig::Auto => exif::AttitudeSource::Auto,
            crate::config::AttitudeSourceConfig::Gimbal => exif::AttitudeSource::Gimbal,
            crate::config::AttitudeSourceConfig::Flight => exif::AttitudeSource::Flight,
        };
        let md = exif::pos_from_metadata_detailed(&metas, source);
        if !md.without_position.is_empty() {
            warnings.push(format!(
                "{} frame(s) carry no GPS position (EXIF GPS, drone-dji or sensefly XMP) and get no POS: {}",
                md.without_position.len(),
                md.without_position.join(", ")
            ));
        }
        if !md.level.is_empty() {
            warnings.push(format!(
                "{} frame(s) have a position but no attitude of the kind chosen ([frames] attitude_source): level, heading from the course or the neighbouring frames, σ {:.0}″: {}",
                md.level.len(),
                exif::LEVEL_ATTITUDE_SIGMA_ARCSEC,
                md.level.join(", ")
            ));
        }
        if !md.airframe.is_empty() {
            warnings.push(format!(
                "{} frame(s) carry only the airframe's attitude ({}): the camera is taken as fixed with the top of the image towards the nose, so the mounting is known only up to a coarse rotation",
                md.airframe.len(),
                histogram(md.frames.iter().filter(|f| f.attitude_is_airframe).filter_map(|f| f.attitude_source.as_deref()))
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        let not_fixed: Vec<&str> =
            md.frames.iter().filter(|f| matches!(f.rtk_flag, Some(x) if x != 50)).map(|f| f.image.as_str()).collect();
        if !not_fixed.is_empty() {
            warnings.push(format!(
                "{} frame(s) without an RTK fixed solution (drone-dji RtkFlag ≠ 50): {}",
                not_fixed.len(),
                not_fixed.join(", ")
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
    for p in &c.input.observations {
        let p = cfg.resolve(p);
        // A folder is a COLMAP text model: its tracks become observations.
        if p.is_dir() {
            observations.extend(crate::io::colmap::read_colmap_tracks(&p)?);
        } else {
            observations.extend(read_observations(&p)?);
        }
    }
    let assumed = match (c.frames.terrain_height_m, metadata_terrain_m) {
        (Some(h), _) => Some((h, "frames.terrain_height_m")),
        (None, Some(h)) => Some((h, "the frames' heights above take-off")),
        _ => None,
    };
    warnings.extend(height_plausibility(&pos, &control, assumed));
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

/// Plausible median height of a frame-camera block above the terrain (m): from a low drone
/// flight to a high photogrammetric one.
pub const PLAUSIBLE_FLYING_HEIGHT_M: [f64; 2] = [5.0, 3000.0];

/// POS heights that do not fit the block. With a terrain height (given, from the metadata, else
/// the mean of the control points): records at or below it, or far from the typical flying
/// height (a wrong height datum or a unit mix-up in one record). Always: a median height above
/// the terrain (above 0 when nothing is known) outside [`PLAUSIBLE_FLYING_HEIGHT_M`] (heights in
/// feet, a geoid/ellipsoid or local datum mix-up, a wrong terrain height).
fn height_plausibility(pos: &PosFile, control: &[ControlPoint], terrain_m: Option<(f64, &str)>) -> Vec<String> {
    let known = terrain_m.or_else(|| {
        (!control.is_empty()).then(|| {
            (
                control.iter().map(|c| c.position_m[2]).sum::<f64>() / control.len() as f64,
                "the mean of the control points",
            )
        })
    });
    let (terrain, what) = known.unwrap_or((0.0, "0: no terrain height known"));
    let mut h: Vec<f64> = pos.records.iter().map(|r| r.position_m[2] - terrain).collect();
    if h.is_empty() {
        return Vec::new();
    }
    h.sort_by(|a, b| a.total_cmp(b));
    let median = h[h.len() / 2];
    let mut out = Vec::new();
    let [lo, hi] = PLAUSIBLE_FLYING_HEIGHT_M;
    if !(lo..=hi).contains(&median) {
        out.push(format!(
            "the POS records' median height above the assumed terrain ({terrain:.1} m, {what}) is {median:.1} m, implausible for a frame-camera block ({lo:.0} m – {hi:.0} m): heights in feet, a mixed-up height datum, or a wrong terrain height? (set [frames] terrain_height_m)"
        ));
    }
    if known.is_none() {
        return out;
    }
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

/// The reference frames the inputs were read in and the block is adjusted in
/// (`ingest/report.json` `reference_frames`).
fn reference_frames(cfg: &LoadedConfig, inputs: &Inputs) -> serde_json::Value {
    let c = &cfg.config;
    let geodetic = inputs.pos.frame.is_some();
    let pos = match (&c.crs.pos, c.input.pos == POS_FROM_EXIF, geodetic) {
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

/// Stage entry: validates the inputs and stores them in the workspace.
pub fn run(ctx: &super::Ctx) -> Result<super::StageOutput> {
    let inputs = read_inputs(ctx.cfg)?;
    // Assemble once to surface every input error now, not in a later stage.
    let (block, mut rep) = super::assemble(ctx.cfg, &inputs, &[])?;
    if !inputs.frames.is_empty() {
        // Tie points come later from the frames: an image without operator measurements is
        // normal here, and points with one ray may gain more from the tracks.
        rep.warnings.retain(|w| !w.contains("have no observations") && !w.contains("fewer than 2 images"));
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
        "warnings": inputs.warnings.iter().chain(rep.warnings.iter()).collect::<Vec<_>>(),
    });
    if let (Some(md), Some(obj)) = (&inputs.metadata, report.as_object_mut()) {
        if let Ok(serde_json::Value::Object(m)) = serde_json::to_value(md) {
            obj.extend(m);
        }
    }
    for w in inputs.warnings.iter().chain(rep.warnings.iter()) {
        crate::progress::warn(ctx.quiet, w);
    }
    Ok(super::StageOutput { artifacts, report, skipped: false })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Mat3, Vec3};
    use crate::io::pos::PosRecord;

    fn pos(heights: &[f64]) -> PosFile {
        PosFile {
            records: heights
                .iter()
                .enumerate()
                .map(|(i, h)| {
                    PosRecord::in_ground_frame(
                        format!("f{i}"),
                        i as u64 + 2,
                        Vec3::new(i as f64 * 50.0, 0.0, *h),
                        Mat3::identity(),
                    )
                })
                .collect(),
            frame: None,
            attitude_frame: crate::io::pos::AttitudeFrame::Ground,
            warnings: Vec::new(),
        }
    }

    #[test]
    fn height_plausibility_with_and_without_a_terrain_height() {
        // Terrain known: one record far below the others is named; the block itself is fine.
        let w = height_plausibility(&pos(&[600.0, 610.0, 605.0, 150.0]), &[], Some((100.0, "frames.terrain_height_m")));
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("`f3`") && w[0].contains("line 5"), "{w:?}");
        // Nothing known: heights above 0 are judged as a whole only.
        assert!(height_plausibility(&pos(&[550.0, 560.0, 120.0]), &[], None).is_empty());
        // Feet written as metres over a 1 km high plateau: 9000 m above 0.
        let w = height_plausibility(&pos(&[9000.0, 9010.0, 8990.0]), &[], None);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].contains("9000.0 m") && w[0].contains("no terrain height known") && w[0].contains("3000 m"),
            "{w:?}"
        );
        // A drone block whose heights are ellipsoidal while the terrain came as AMSL heights
        // 48 m higher: 2 m above the assumed terrain.
        let w =
            height_plausibility(&pos(&[150.0, 151.0, 149.0]), &[], Some((148.0, "the frames' heights above take-off")));
        assert!(
            w.iter().any(|w| w.contains("median height") && w.contains("2.0 m") && w.contains("take-off")),
            "{w:?}"
        );
        // The mean of the control points stands in for the terrain.
        let ctl = ControlPoint {
            name: "g".into(),
            line: 2,
            position_m: Vec3::new(0.0, 0.0, 400.0),
            sigma_m: Vec3::repeat(0.05),
            role: crate::io::control::ControlRole::Full,
        };
        let w = height_plausibility(&pos(&[401.0, 402.0, 403.0]), &[ctl], None);
        assert!(w.iter().any(|w| w.contains("control points") && w.contains("implausible")), "{w:?}");
    }
}
