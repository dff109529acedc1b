//! Stages `features`, `pairs`, `matches`, `tracks`: the image front end on the frames
//! matched at ingest, with the POS as prior (footprints for pairs, predicted positions for
//! matching). The algorithms live in `crate::frontend`; these functions read and write the
//! workspace.

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::Serialize;

use super::{Ctx, StageOutput};
use crate::artifacts::{BlockPriors, FeatureIndex, Inputs, StoredMatches, StoredPairs};
use crate::config::{DetectTurn, OnUnreadable};
use crate::frontend::features::{detect_adaptive, encode_features, Features};
use crate::frontend::headings::{heading_flips, pair_agrees_with_headings};
use crate::frontend::matching::{match_pairs_with_prior, MatchStats, PairMatches, PosPrior, TerrainRange};
use crate::frontend::pairs::{select_pairs, FrameGeometry, ImagePair};
use crate::frontend::probe::{probe_block, probe_pairs, turn_mounting, ProbeConfig, MOUNT_TURNS_DEG};
use crate::frontend::tracks::{build_tracks, to_observations};
use crate::frontend::FrontendError;
use crate::geometry::{rotation_opk, CameraPose, Vec3};

/// Frame geometry from the POS and a nominal mounting `(lever_arm_m, boresight_deg)`, for
/// the indexed frames.
fn frame_geometry(
    index: &FeatureIndex,
    inputs: &Inputs,
    (lever_arm_m, boresight_deg): ([f64; 3], [f64; 3]),
) -> Result<Vec<FrameGeometry>> {
    let camera = inputs.camera.clone().context("no camera: add [camera] to the configuration")?;
    let r_cb = rotation_opk(&Vec3::from(boresight_deg.map(f64::to_radians)));
    let by_name = inputs.pos.index();
    index
        .frames
        .iter()
        .map(|(name, _, _)| {
            let rec = &inputs.pos.records[*by_name.get(name.as_str()).context("frame without POS record")?];
            Ok(FrameGeometry {
                name: name.clone(),
                camera: camera.clone(),
                pose: CameraPose::from_pos(&rec.position_m, &rec.body_to_ground, &Vec3::from(lever_arm_m), &r_cb),
            })
        })
        .collect()
}

/// Mean terrain height and where it came from: configured, from metadata (heights above
/// take-off), from the images (`from_images`: the probe's intersections), from the control
/// points; else 0 (the `bool` is false then).
pub fn terrain_height(ctx: &Ctx, inputs: &Inputs, from_images: Option<(f64, String)>) -> (f64, String, bool) {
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
    let given = (m.lever_arm_m, m.boresight_deg);
    let frames = frame_geometry(index, inputs, given)?;
    let cfg = ProbeConfig::default();
    let pairs = probe_pairs(&frames, cfg.pairs);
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
                    .is_some_and(|s| s >= crate::frontend::exif::LEVEL_ATTITUDE_SIGMA_ARCSEC)
            })
        })
        .collect();
    let probe = probe_block(&feats, &sub_frames, &attitude_unknown, &sub_pairs, &cfg, &ctx.cfg.config.matching)?;
    let mut warnings = Vec::new();
    let votes = |t: f64| {
        let k = MOUNT_TURNS_DEG.iter().position(|x| *x == t).unwrap_or(0);
        format!("{} of {} probe pairs", probe.votes[k], probe.pairs.len())
    };
    let apply = match m.detect_turn {
        DetectTurn::On => true,
        DetectTurn::Off => false,
        DetectTurn::Auto => inputs.mount_unknown,
    };
    let (turn, turn_from) = match probe.turn_deg {
        Some(t) if apply => (t, format!("images ({})", votes(t))),
        Some(t) => {
            if t != 0.0 {
                warnings.push(format!(
                    "the images say the camera is turned {t:.0}° in its mount relative to the POS attitude ({}), not applied ([mounting] detect_turn = {:?}, the attitude is the camera's): check [mounting] boresight_deg",
                    votes(t),
                    m.detect_turn
                ));
            }
            (0.0, "configuration".into())
        }
        None => {
            if apply {
                warnings.push(format!(
                    "the camera's turn in its mount is not determined by the images (votes for 0/90/180/270°: {:?} of {} probe pairs): the configured boresight is kept",
                    probe.votes,
                    probe.pairs.len()
                ));
            }
            (0.0, "configuration".into())
        }
    };
    let (lever_arm_m, boresight_deg) = turn_mounting(m.lever_arm_m, m.boresight_deg, turn);
    if turn != 0.0 {
        warnings.push(format!(
            "the camera is turned {turn:.0}° in its mount ({turn_from}): nominal boresight [{:.4}, {:.4}, {:.4}]° (ω φ κ), which ISO estimates from; put it in [mounting] boresight_deg to skip the detection",
            boresight_deg[0], boresight_deg[1], boresight_deg[2]
        ));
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
            heights.sort_by(f64::total_cmp);
            let flying = heights.get(heights.len() / 2).map_or(0.0, |h| h - hi);
            if (z - hi).abs() > (0.2 * flying).max(10.0) {
                warnings.push(format!(
                    "terrain height {z:.1} m ({z_from}) disagrees with {hi:.1} m intersected from the images (frames ≈ {flying:.0} m above it): check [frames] terrain_height_m and the POS height datum"
                ));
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

pub fn features(ctx: &Ctx) -> Result<StageOutput> {
    let inputs = ctx.ws.load_inputs()?;
    let cfg = &ctx.cfg.config.features;
    crate::cv::set_opencv_threads(1);
    let t0 = std::time::Instant::now();
    // Frames are streamed: each task decodes, detects, encodes, writes and drops its frame, so
    // that peak memory does not grow with the number of frames.
    let dir = ctx.ws.stage_dir("features");
    type Detected = (String, String, usize, crate::frontend::features::DetectionInfo);
    let results: Vec<(usize, Result<Detected, FrontendError>)> = inputs
        .frames
        .par_iter()
        .enumerate()
        .map(|(i, f)| {
            let r = detect_adaptive(&f.path, cfg).and_then(|(mut feats, info)| {
                feats.image = f.name.clone();
                let n = feats.keypoints.len();
                let bytes = encode_features(&feats);
                drop(feats);
                let rel = format!("{i:05}.feat");
                let path = dir.join(&rel);
                crate::io::write_atomic(&path, &bytes).map_err(|e| FrontendError::Io { file: path, source: e })?;
                Ok((rel, blake3::hash(&bytes).to_hex().to_string(), n, info))
            });
            (i, r)
        })
        .collect();
    let mut artifacts = BTreeMap::new();
    let mut index = FeatureIndex { frames: Vec::new(), skipped: Vec::new() };
    let mut total = 0;
    let mut lowered = Vec::new();
    for (i, r) in results {
        let f = &inputs.frames[i];
        match r {
            Ok((rel, hash, n, info)) => {
                artifacts.insert(rel.clone(), hash);
                index.frames.push((f.name.clone(), rel, n));
                total += n;
                if info.lowered > 0 {
                    lowered.push(serde_json::json!({ "frame": f.name, "threshold": info.threshold, "keypoints": n }));
                }
            }
            Err(e @ FrontendError::Decode { .. }) => {
                if ctx.cfg.config.frames.on_unreadable == OnUnreadable::Fail {
                    return Err(e).context("unreadable frame (frames.on_unreadable = \"fail\")");
                }
                crate::progress::warn(ctx.quiet, &format!("skipping unreadable frame: {e}"));
                index.skipped.push((f.name.clone(), e.to_string()));
            }
            Err(e) => return Err(e.into()),
        }
    }
    if index.frames.len() < 2 {
        bail!("fewer than 2 readable frames: nothing to match");
    }
    ctx.ws.save_feature_index(&index, &mut artifacts)?;
    let report = serde_json::json!({
        "frames": index.frames.len(),
        "skipped_unreadable": index.skipped,
        "keypoints": total,
        "keypoints_per_frame": total as f64 / index.frames.len() as f64,
        "detector": cfg.detector,
        "frames_with_lowered_threshold": lowered,
        "detect_seconds": t0.elapsed().as_secs_f64(),
    });
    Ok(StageOutput { artifacts, report, skipped: false })
}

pub fn pairs(ctx: &Ctx) -> Result<StageOutput> {
    let index = ctx.ws.load_feature_index()?;
    let inputs = ctx.ws.load_inputs()?;
    let priors = settle_priors(ctx, &index, &inputs)?;
    for w in &priors.warnings {
        crate::progress::warn(ctx.quiet, w);
    }
    let frames = frame_geometry(&index, &inputs, (priors.lever_arm_m, priors.boresight_deg))?;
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
    let report = serde_json::json!({
        "pairs": sel.pairs.len(),
        "exhaustive_pairs": sel.exhaustive_pairs,
        "pair_fraction_of_exhaustive": sel.pairs.len() as f64 / sel.exhaustive_pairs.max(1) as f64,
        "terrain_height_m": z,
        "terrain_height_from": priors.terrain_height_from,
        "mount_turn_deg": priors.mount_turn_deg,
        "mount_turn_from": priors.mount_turn_from,
        "nominal_boresight_deg": priors.boresight_deg,
        "probe": priors.probe,
        "warnings": priors.warnings,
        "frames_without_footprint": no_fp,
    });
    Ok(StageOutput { artifacts, report, skipped: false })
}

fn stats_json(s: &MatchStats) -> serde_json::Value {
    serde_json::json!({
        "candidates_compared": s.candidates_compared,
        "exhaustive_comparisons": s.exhaustive_comparisons,
        "putative": s.putative,
        "inliers": s.inliers,
        "verified": s.verified,
        "median_segment_offset_px": s.median_segment_offset_px,
        "coarse_pass": s.coarse_pass,
        "heading_flipped": s.heading_flipped,
        "prediction_correction": s.prediction_correction,
        "coarse_inliers_same": s.coarse_inliers_same,
        "coarse_inliers_turned": s.coarse_inliers_turned,
        "parallax_rejected": s.parallax_rejected,
        "coarse_radius_px": s.coarse_radius_px,
    })
}

pub fn matches(ctx: &Ctx) -> Result<StageOutput> {
    let index = ctx.ws.load_feature_index()?;
    let feats = ctx.ws.load_features(&index)?;
    let inputs = ctx.ws.load_inputs()?;
    let priors = ctx.ws.load_priors()?;
    let frames = frame_geometry(&index, &inputs, (priors.lever_arm_m, priors.boresight_deg))?;
    let z = priors.terrain_height_m;
    let [below, above] = ctx.cfg.config.frames.height_range_m;
    let stored = ctx.ws.load_pairs()?;
    let pairs: Vec<ImagePair> = stored.pairs.iter().map(|&(a, b, overlap)| ImagePair { a, b, overlap }).collect();
    // A range top near or above a camera would send its rays past the plane (no prediction):
    // it is kept at most half way from the terrain up to the lowest camera.
    let lowest_camera_m = frames.iter().map(|f| f.pose.center_m[2]).fold(f64::INFINITY, f64::min);
    let mut terrain = TerrainRange { z_min_m: z + below, z_max_m: z + above };
    if lowest_camera_m.is_finite() && lowest_camera_m > z {
        terrain.z_max_m = terrain.z_max_m.min(z + 0.5 * (lowest_camera_m - z));
    }
    let t0 = std::time::Instant::now();
    // The POS accuracy sizes the coarse search: degrees of consumer-grade attitude need more
    // than the default radius. The nominal boresight's σ adds when the mounting has a prior.
    let sig = &ctx.cfg.config.sigma;
    let boresight_rad = ctx
        .cfg
        .config
        .mounting
        .boresight_sigma_arcsec
        .map_or(0.0, |s| s.iter().cloned().fold(0.0f64, f64::max) / crate::geometry::ARCSEC_PER_RAD);
    let prior = PosPrior {
        position_sigma_m: sig.pos_position_m,
        attitude_sigma_rad: (sig.pos_attitude_arcsec.max_arcsec() / crate::geometry::ARCSEC_PER_RAD)
            .hypot(boresight_rad),
    };
    let res: Vec<PairMatches> =
        match_pairs_with_prior(&feats, &frames, &pairs, &terrain, Some(&prior), &ctx.cfg.config.matching)?;
    let secs = t0.elapsed().as_secs_f64();
    let flips = heading_flips(&frames, &res, &ctx.cfg.config.matching);
    // Pairs matched under a relative heading that the frames turn out not to have are chance
    // alignments: their matches are left out.
    let disagreeing: Vec<bool> =
        res.iter().map(|m| m.stats.verified && !pair_agrees_with_headings(m, &frames, &flips)).collect();
    let verified: Vec<&PairMatches> =
        res.iter().zip(&disagreeing).filter(|(m, d)| m.stats.verified && !**d).map(|(m, _)| m).collect();
    let out = StoredMatches { pairs: verified.iter().map(|m| (m.a, m.b, m.matches.clone())).collect() };
    let mut artifacts = BTreeMap::new();
    ctx.ws.save_matches(&out, &mut artifacts)?;
    ctx.ws.write_json_artifact("matches", "heading_flips.json", &flips, true, &mut artifacts)?;
    if !flips.undecided.is_empty() {
        crate::progress::warn(
            ctx.quiet,
            &format!(
                "the pairs of {} frame(s) disagree about their heading; left as given: {}",
                flips.undecided.len(),
                flips.undecided.join(", ")
            ),
        );
    }
    if !flips.flipped.is_empty() {
        crate::progress::warn(
            ctx.quiet,
            &format!(
                "the POS heading of {} frame(s) disagrees with the image content by about 180°: {}",
                flips.flipped.len(),
                flips.flipped.join(", ")
            ),
        );
    }
    let compared: u64 = res.iter().map(|m| m.stats.candidates_compared).sum();
    let exhaustive: u64 = res.iter().map(|m| m.stats.exhaustive_comparisons).sum();
    let per_pair: Vec<serde_json::Value> = res
        .iter()
        .zip(&disagreeing)
        .map(|(m, d)| {
            let mut v = stats_json(&m.stats);
            v["a"] = frames[m.a].name.clone().into();
            v["b"] = frames[m.b].name.clone().into();
            v["left_out_heading_disagrees"] = (*d).into();
            v
        })
        .collect();
    let report = serde_json::json!({
        "pairs": res.len(),
        "verified_pairs": verified.len(),
        "pairs_left_out_heading_disagrees": disagreeing.iter().filter(|d| **d).count(),
        "parallax_rejected_matches": res.iter().map(|m| m.stats.parallax_rejected).sum::<usize>(),
        "verified_matches": verified.iter().map(|m| m.matches.len()).sum::<usize>(),
        "descriptor_comparisons": compared,
        "exhaustive_descriptor_comparisons": exhaustive,
        "comparison_fraction": compared as f64 / exhaustive.max(1) as f64,
        "match_seconds": secs,
        "height_range_searched_m": [terrain.z_min_m, terrain.z_max_m],
        "heading_flips": flips,
        "per_pair": per_pair,
    });
    Ok(StageOutput { artifacts, report, skipped: false })
}

pub fn tracks(ctx: &Ctx) -> Result<StageOutput> {
    let index = ctx.ws.load_feature_index()?;
    let feats = ctx.ws.load_features(&index)?;
    let stored = ctx.ws.load_matches()?;
    let pairs: Vec<PairMatches> = stored
        .pairs
        .into_iter()
        .map(|(a, b, matches)| PairMatches {
            a,
            b,
            matches,
            stats: MatchStats { verified: true, ..Default::default() },
        })
        .collect();
    let cfg = &ctx.cfg.config.tracks;
    let set = build_tracks(&feats, &pairs, cfg)?;
    let obs = to_observations(&set, &feats, cfg);
    let mut artifacts = BTreeMap::new();
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["image", "point", "x_px", "y_px", "sigma_px"])?;
    for o in &obs {
        w.write_record([
            o.image.clone(),
            o.point.clone(),
            format!("{:.3}", o.col_px),
            format!("{:.3}", o.row_px),
            o.sigma_px.map(|s| s.to_string()).unwrap_or_default(),
        ])?;
    }
    ctx.ws.write_artifact("tracks", "observations.csv", &w.into_inner()?, &mut artifacts)?;
    let mut colours = String::from("point,r,g,b\n");
    for t in &set.tracks {
        colours.push_str(&format!("{},{},{},{}\n", t.name, t.rgb[0], t.rgb[1], t.rgb[2]));
    }
    ctx.ws.write_artifact("tracks", "colours.csv", colours.as_bytes(), &mut artifacts)?;
    let mut lengths: BTreeMap<usize, usize> = BTreeMap::new();
    for t in &set.tracks {
        *lengths.entry(t.observations.len()).or_default() += 1;
    }
    let mut per_image = vec![0usize; feats.len()];
    for t in &set.tracks {
        for &(im, _) in &t.observations {
            per_image[im] += 1;
        }
    }
    let untied: Vec<&str> =
        per_image.iter().enumerate().filter(|(_, n)| **n == 0).map(|(i, _)| feats[i].image.as_str()).collect();
    let candidates = ctx.ws.load_pairs()?;
    let few = few_ties(&feats, &per_image, &candidates.pairs, &pairs);
    if !few.is_empty() {
        crate::progress::warn(
            ctx.quiet,
            &format!(
                "{} frame(s) with few tie points: {}",
                few.len(),
                few.iter()
                    .map(|f| format!("{} ({}: {})", f.frame, f.tie_points, f.reason))
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
        );
    }
    // Per pair and per frame: links refused because they would have joined two tracks seen in
    // the same image (one of the two matches is a wrong partner).
    let mut refused_per_image = vec![0usize; feats.len()];
    let refused_pairs: Vec<serde_json::Value> = pairs
        .iter()
        .zip(&set.refused_links)
        .filter(|(_, n)| **n > 0)
        .map(|(p, n)| {
            refused_per_image[p.a] += n;
            refused_per_image[p.b] += n;
            serde_json::json!({
                "a": feats[p.a].image, "b": feats[p.b].image, "refused": n,
                "share": *n as f64 / p.matches.len().max(1) as f64,
            })
        })
        .collect();
    let per_frame: Vec<serde_json::Value> = (0..feats.len())
        .map(|i| serde_json::json!({ "frame": feats[i].image, "tie_points": per_image[i], "refused_links": refused_per_image[i] }))
        .collect();
    let report = serde_json::json!({
        "tracks": set.tracks.len(),
        "observations": obs.len(),
        "refused_links": set.refused_links.iter().sum::<usize>(),
        "refused_links_per_pair": refused_pairs,
        "per_frame": per_frame,
        "dropped_conflicting": set.dropped_conflicting,
        "dropped_short": set.dropped_short,
        "track_length_histogram": lengths,
        "frames_without_tie_points": untied,
        "frames_with_few_tie_points": few,
    });
    Ok(StageOutput { artifacts, report, skipped: false })
}

/// A frame with few tie points, and why (`tracks/report.json` `frames_with_few_tie_points`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FewTies {
    pub frame: String,
    pub tie_points: usize,
    pub keypoints: usize,
    /// Pairs with this frame selected from the POS footprints, and verified by matching.
    pub candidate_pairs: usize,
    pub verified_pairs: usize,
    pub reason: String,
}

/// Frames with fewer tie points than max(20, a tenth of the block's median per frame), each
/// with the first reason that applies: too few keypoints (low texture even after the adaptive
/// threshold), no overlapping frame by the POS footprints, no pair verified, few pairs verified.
pub fn few_ties(
    feats: &[Features],
    ties_per_frame: &[usize],
    candidates: &[(usize, usize, f64)],
    verified: &[PairMatches],
) -> Vec<FewTies> {
    let mut sorted = ties_per_frame.to_vec();
    sorted.sort_unstable();
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0);
    let threshold = (median / 10).max(20);
    let count = |i: usize, it: &mut dyn Iterator<Item = (usize, usize)>| it.filter(|&(a, b)| a == i || b == i).count();
    let mut keypoints_sorted: Vec<usize> = feats.iter().map(|f| f.len()).collect();
    keypoints_sorted.sort_unstable();
    let median_keypoints = keypoints_sorted.get(keypoints_sorted.len() / 2).copied().unwrap_or(0);
    (0..feats.len())
        .filter(|&i| ties_per_frame[i] < threshold)
        .map(|i| {
            let cand = count(i, &mut candidates.iter().map(|&(a, b, _)| (a, b)));
            let ver = count(i, &mut verified.iter().map(|m| (m.a, m.b)));
            let kp = feats[i].len();
            let reason = if kp < 100 || 10 * kp < median_keypoints {
                format!("low texture: {kp} keypoints after the adaptive threshold (block median {median_keypoints})")
            } else if cand == 0 {
                "no overlapping frame by the POS footprints (check its POS record and [pairs] min_overlap)".to_string()
            } else if ver == 0 {
                format!("none of its {cand} candidate pair(s) verified by matching (see matches/report.json per_pair)")
            } else {
                format!("{ver} of {cand} candidate pair(s) verified, with few matches")
            };
            FewTies {
                frame: feats[i].image.clone(),
                tie_points: ties_per_frame[i],
                keypoints: kp,
                candidate_pairs: cand,
                verified_pairs: ver,
                reason,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frontend::headings::tests::pair;

    #[test]
    fn frames_with_few_ties_are_listed_with_the_first_reason_that_applies() {
        use crate::frontend::features::{Detector, Keypoint};
        let feat = |name: &str, n: usize| Features {
            image: name.into(),
            width_px: 100,
            height_px: 100,
            detector: Detector::Sift,
            descriptor_len: 1,
            keypoints: vec![
                Keypoint {
                    col_px: 1.0,
                    row_px: 1.0,
                    size_px: 1.0,
                    angle_deg: 0.0,
                    response: 1.0,
                    rgb: [0; 3]
                };
                n
            ],
            descriptors: vec![0; n],
        };
        let feats: Vec<Features> = ["a", "b", "c", "d", "e", "f"]
            .iter()
            .zip([5000, 5000, 5000, 40, 5000, 5000])
            .map(|(n, k)| feat(n, k))
            .collect();
        let ties = [900, 900, 30, 10, 0, 500];
        // a–b, a–c, b–c verified; c–e candidate only; f paired with nothing; d low texture.
        let candidates = [(0, 1, 0.6), (0, 2, 0.5), (1, 2, 0.4), (2, 4, 0.3), (0, 3, 0.5)];
        let verified: Vec<PairMatches> =
            [(0, 1), (0, 2), (1, 2)].iter().map(|&(a, b)| pair(a, b, false, 100, None)).collect();
        let few = few_ties(&feats, &ties, &candidates, &verified);
        // Threshold max(20, 500/10 = 50): c (30), d (10), e (0).
        let got: Vec<(&str, usize, usize)> =
            few.iter().map(|f| (f.frame.as_str(), f.candidate_pairs, f.verified_pairs)).collect();
        assert_eq!(got, [("c", 3, 2), ("d", 1, 0), ("e", 1, 0)]);
        assert!(few[0].reason.contains("2 of 3 candidate pair(s) verified"), "{}", few[0].reason);
        assert!(few[1].reason.starts_with("low texture: 40 keypoints"), "{}", few[1].reason);
        assert!(few[2].reason.contains("none of its 1 candidate pair(s) verified"), "{}", few[2].reason);
        let f_only = few_ties(&feats[..1], &[0], &[], &[]);
        assert!(f_only[0].reason.starts_with("no overlapping frame"), "{}", f_only[0].reason);
    }
}
