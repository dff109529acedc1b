//! Stage `pairs`: the block priors (mount turn and terrain height, settled by probing a few
//! unguided pairs) and the candidate pairs from the POS footprints.

use std::collections::BTreeMap;

use anyhow::Result;

use super::{frame_geometry, Ctx, Stage, StageId, StageOutput};
use crate::artifacts::{BlockPriors, FeatureIndex, Inputs, StoredPairs};
use crate::config::DetectTurn;
use crate::frontend::pairs::{select_pairs, FrameGeometry};
use crate::frontend::probe::{probe_block, probe_pairs, turn_mounting, ProbeConfig, MOUNT_TURNS_DEG};
use crate::warnings::{Warning, WarningKind};
use crate::workspace::Dependencies;

pub struct PairsStage;

impl Stage for PairsStage {
    fn upstream(&self) -> &'static [StageId] {
        &[StageId::Ingest, StageId::Features]
    }

    fn needs_frames(&self) -> bool {
        true
    }

    fn reads(&self, ctx: &Ctx, d: &mut Dependencies) -> Result<()> {
        let c = &ctx.cfg.config;
        d.config_value("pairs", &c.pairs);
        d.config_value("mounting.lever_arm_m", &c.mounting.lever_arm_m);
        d.config_value("mounting.boresight_deg", &c.mounting.boresight_deg);
        d.config_value("mounting.detect_turn", &c.mounting.detect_turn);
        d.config_value("frames.terrain_height_m", &c.frames.terrain_height_m);
        // A rig's cameras and nominal mountings place its frames' footprints.
        super::rig_keys(c, d);
        // The probe's unguided matching (mount turn, terrain height).
        let m = &c.matching;
        d.config_value("matching.ratio", &m.ratio);
        d.config_value("matching.mutual", &m.mutual);
        d.config_value("matching.verify", &m.verify);
        d.config_value("matching.ransac_threshold_px", &m.ransac_threshold_px);
        d.config_value("matching.ransac_confidence", &m.ransac_confidence);
        d.config_value("matching.ransac_max_iters", &m.ransac_max_iters);
        d.config_value("matching.min_inliers", &m.min_inliers);
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<StageOutput> {
        let index = ctx.ws.load_feature_index()?;
        let inputs = ctx.ws.load_inputs()?;
        let priors = settle_priors(ctx, &index, &inputs)?;
        let frames =
            frame_geometry(&index, &inputs, &ctx.frame_cameras(&inputs, (priors.lever_arm_m, priors.boresight_deg))?)?;
        let z = priors.terrain_height_m;
        let sel = select_pairs(&frames, z, &ctx.cfg.config.pairs);
        let stored = StoredPairs {
            pairs: sel.pairs.iter().map(|p| (p.a, p.b, p.overlap)).collect(),
            exhaustive_pairs: sel.exhaustive_pairs,
        };
        let mut artifacts = BTreeMap::new();
        ctx.ws.save_pairs(&stored, &mut artifacts)?;
        ctx.ws.save_priors(&priors, &mut artifacts)?;
        let no_fp: Vec<&str> = sel.frames_without_footprint.iter().map(|&i| frames[i].name.as_str()).collect();
        let mut report = serde_json::json!({
            "pairs": sel.pairs.len(),
            "exhaustive_pairs": sel.exhaustive_pairs,
            "pair_fraction_of_exhaustive": sel.pairs.len() as f64 / sel.exhaustive_pairs.max(1) as f64,
            "terrain_height_m": z,
            "terrain_height_from": priors.terrain_height_from,
            "mount_turn_deg": priors.mount_turn_deg,
            "mount_turn_from": priors.mount_turn_from,
            "nominal_boresight_deg": priors.boresight_deg,
            "probe": priors.probe,
            "frames_without_footprint": no_fp,
        });
        crate::warnings::add_to_report(&mut report, ctx.quiet, &priors.warnings);
        Ok(StageOutput { artifacts, report, skipped: false })
    }
}

/// Mean terrain height and where it came from: configured, from metadata (heights above
/// take-off), from the images (`from_images`: the probe's intersections), from the control
/// points; else 0 (the `bool` is false then).
fn terrain_height(ctx: &Ctx, inputs: &Inputs, from_images: Option<(f64, String)>) -> (f64, String, bool) {
    if let Some(h) = ctx.cfg.config.frames.terrain_height_m {
        return (h, "frames.terrain_height_m".into(), true);
    }
    if let Some(h) = inputs.metadata_terrain_m {
        return (h, "frame metadata".into(), true);
    }
    if let Some((h, how)) = from_images {
        return (h, how, true);
    }
    if !inputs.control.is_empty() {
        let z = inputs.control.iter().map(|c| c.position_m[2]).sum::<f64>() / inputs.control.len() as f64;
        return (z, "mean of the control points".into(), true);
    }
    (0.0, "default 0".into(), false)
}

/// Settles the block priors: probes a few unguided pairs, then decides the mount turn
/// (`[mounting] detect_turn`) and the terrain height, warning where the images disagree with
/// what is configured.
fn settle_priors(ctx: &Ctx, index: &FeatureIndex, inputs: &Inputs) -> Result<BlockPriors> {
    let m = &ctx.cfg.config.mounting;
    let rig = &ctx.cfg.config.rig;
    // A rig's mountings are its [[camera]] entries; its priors hold the reference camera's.
    let given = match rig.first() {
        Some(r) => (r.lever_arm_m, r.boresight_deg),
        None => (m.lever_arm_m, m.boresight_deg),
    };
    let frames = frame_geometry(index, inputs, &ctx.frame_cameras(inputs, given)?)?;
    let cfg = ProbeConfig::default();
    // A rig is probed on its reference camera's frames: unguided matching across cameras
    // (45° apart for an oblique rig) would test the matcher, not the block's priors.
    let probed: Vec<usize> = match rig.first() {
        Some(r) => {
            let by_name = inputs.pos.index();
            (0..frames.len())
                .filter(|&i| {
                    by_name
                        .get(frames[i].name.as_str())
                        .is_some_and(|&k| inputs.pos.records[k].camera.as_deref() == Some(r.name.as_str()))
                })
                .collect()
        }
        None => (0..frames.len()).collect(),
    };
    let probed_frames: Vec<FrameGeometry> = probed.iter().map(|&i| frames[i].clone()).collect();
    let pairs: Vec<(usize, usize)> =
        probe_pairs(&probed_frames, cfg.pairs).into_iter().map(|(a, b)| (probed[a], probed[b])).collect();
    // Only the probed frames' features are read.
    let mut used: Vec<usize> = pairs.iter().flat_map(|&(a, b)| [a, b]).collect();
    used.sort_unstable();
    used.dedup();
    let sub_index =
        FeatureIndex { frames: used.iter().map(|&i| index.frames[i].clone()).collect(), skipped: Vec::new() };
    let feats = ctx.ws.load_features(&sub_index)?;
    let sub_frames: Vec<FrameGeometry> = used.iter().map(|&i| frames[i].clone()).collect();
    let at = |i: usize| used.binary_search(&i).expect("probed frame");
    let sub_pairs: Vec<(usize, usize)> = pairs.iter().map(|&(a, b)| (at(a), at(b))).collect();
    // Frames without attitude tags carry the level attitude's σ.
    let by_name = inputs.pos.index();
    let attitude_unknown: Vec<bool> = used
        .iter()
        .map(|&i| {
            by_name.get(index.frames[i].0.as_str()).is_some_and(|&r| {
                inputs.pos.records[r]
                    .sigma_attitude_arcsec
                    .is_some_and(|s| s >= crate::io::exif::LEVEL_ATTITUDE_SIGMA_ARCSEC)
            })
        })
        .collect();
    let probe = probe_block(&feats, &sub_frames, &attitude_unknown, &sub_pairs, &cfg, &ctx.cfg.config.matching)?;
    let mut warnings = Vec::new();
    let votes = |t: f64| {
        let k = MOUNT_TURNS_DEG.iter().position(|x| *x == t).unwrap_or(0);
        format!("{} of {} probe pairs", probe.votes[k], probe.pairs.len())
    };
    // A rig's cameras are not turned as one: their boresights are configured per camera.
    let apply = rig.is_empty()
        && match m.detect_turn {
            DetectTurn::On => true,
            DetectTurn::Off => false,
            DetectTurn::Auto => inputs.mount_unknown,
        };
    let (turn, turn_from) = match probe.turn_deg {
        Some(t) if apply => (t, format!("images ({})", votes(t))),
        Some(t) => {
            if t != 0.0 {
                warnings.push(Warning::new(WarningKind::MountTurn, format!(
                    "the images say the camera is turned {t:.0}° in its mount relative to the POS attitude ({}), not applied ([mounting] detect_turn = {:?}, the attitude is the camera's): check [mounting] boresight_deg",
                    votes(t),
                    m.detect_turn
                )));
            }
            (0.0, "configuration".into())
        }
        None => {
            if apply {
                warnings.push(Warning::new(WarningKind::MountTurn, format!(
                    "the camera's turn in its mount is not determined by the images (votes for 0/90/180/270°: {:?} of {} probe pairs): the configured boresight is kept",
                    probe.votes,
                    probe.pairs.len()
                )));
            }
            (0.0, "configuration".into())
        }
    };
    let (lever_arm_m, boresight_deg) = turn_mounting(given.0, given.1, turn);
    if turn != 0.0 {
        warnings.push(Warning::new(WarningKind::MountTurn, format!(
            "the camera is turned {turn:.0}° in its mount ({turn_from}): nominal boresight [{:.4}, {:.4}, {:.4}]° (ω φ κ), which ISO estimates from; put it in [mounting] boresight_deg to skip the detection",
            boresight_deg[0], boresight_deg[1], boresight_deg[2]
        )));
    }
    // The probe's terrain is under the turn it used: the decided one, else 0.
    let images_terrain = probe.terrain_m.filter(|_| probe.turn_deg.unwrap_or(0.0) == turn).map(|h| {
        let n = probe.pairs.iter().filter(|p| p.terrain_m.is_some()).count();
        (h, format!("images: median of {n} probe pairs ({} points intersected)", probe.terrain_points))
    });
    let (z, z_from, known) = terrain_height(ctx, inputs, images_terrain.clone());
    if let Some((hi, _)) = images_terrain {
        if !z_from.starts_with("images") {
            // Disagreement beyond 10 m or a fifth of the flying height: a wrong height datum
            // or terrain height makes footprints and predictions wrong by that fraction.
            let mut heights: Vec<f64> = frames.iter().map(|f| f.pose.center_m[2]).collect();
            let flying = crate::stats::upper_median(&mut heights).map_or(0.0, |h| h - hi);
            if (z - hi).abs() > (0.2 * flying).max(10.0) {
                warnings.push(Warning::new(WarningKind::TerrainHeight, format!(
                    "terrain height {z:.1} m ({z_from}) disagrees with {hi:.1} m intersected from the images (frames ≈ {flying:.0} m above it): check [frames] terrain_height_m and the POS height datum"
                )));
            }
        }
    }
    Ok(BlockPriors {
        lever_arm_m,
        boresight_deg,
        mount_turn_deg: turn,
        mount_turn_from: turn_from,
        terrain_height_m: z,
        terrain_height_from: z_from,
        terrain_known: known,
        probe: Some(probe),
        warnings,
    })
}
