//! Stage `matches`: guided matching of the candidate pairs under the POS prior, and the
//! frames whose POS heading the matches show 180° off.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use super::{frame_geometry, Ctx, Stage, StageId, StageOutput};
use crate::artifacts::StoredMatches;
use crate::frontend::headings::{heading_flips, pair_agrees_with_headings};
use crate::frontend::matching::{match_pairs_of_loaded, MatchStats, PairMatches, PosPrior, TerrainRange};
use crate::frontend::pairs::{FrameGeometry, ImagePair};
use crate::shard::ShardedStage;
use crate::warnings::{Warning, WarningKind};
use crate::workspace::Dependencies;

pub struct MatchesStage;

impl Stage for MatchesStage {
    fn upstream(&self) -> &'static [StageId] {
        &[StageId::Ingest, StageId::Features, StageId::Pairs]
    }

    fn needs_frames(&self) -> bool {
        true
    }

    fn reads(&self, ctx: &Ctx, d: &mut Dependencies) -> Result<()> {
        let c = &ctx.cfg.config;
        d.config_value("matching", &c.matching);
        d.config_value("frames.height_range_m", &c.frames.height_range_m);
        // The POS accuracy sizes the coarse search.
        d.config_value("sigma.pos_position_m", &c.sigma.pos_position_m);
        d.config_value("sigma.pos_attitude_arcsec", &c.sigma.pos_attitude_arcsec);
        d.config_value("mounting.boresight_sigma_arcsec", &c.mounting.boresight_sigma_arcsec);
        // A rig's cameras and nominal mountings predict its frames.
        super::rig_keys(c, d);
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<StageOutput> {
        crate::shard::run_in_process(self, ctx, StageId::Matches)
    }
}

/// What every shard and the merge derive alike from the upstream artifacts: the frames'
/// geometry under the nominal mounting, the candidate pairs, the terrain range searched and
/// the POS prior.
struct MatchSetup {
    index: crate::artifacts::FeatureIndex,
    frames: Vec<FrameGeometry>,
    pairs: Vec<ImagePair>,
    terrain: TerrainRange,
    prior: PosPrior,
}

impl MatchSetup {
    fn load(ctx: &Ctx) -> Result<Self> {
        let index = ctx.ws.load_feature_index()?;
        let inputs = ctx.ws.load_inputs()?;
        let priors = ctx.ws.load_priors()?;
        let frames =
            frame_geometry(&index, &inputs, &ctx.frame_cameras(&inputs, (priors.lever_arm_m, priors.boresight_deg))?)?;
        let z = priors.terrain_height_m;
        let [below, above] = ctx.cfg.config.frames.height_range_m;
        let stored = ctx.ws.load_pairs()?;
        let pairs: Vec<ImagePair> = stored.pairs.iter().map(|&(a, b, overlap)| ImagePair { a, b, overlap }).collect();
        if let Some(p) = pairs.iter().find(|p| p.a >= frames.len() || p.b >= frames.len()) {
            bail!(
                "{}: pair ({}, {}) names a frame beyond the {} indexed ones; rerun `isopipe run --from pairs`",
                ctx.ws.pairs_json().display(),
                p.a,
                p.b,
                frames.len()
            );
        }
        // A range top near or above a camera would send its rays past the plane (no prediction):
        // it is kept at most half way from the terrain up to the lowest camera.
        let lowest_camera_m = frames.iter().map(|f| f.pose.center_m[2]).fold(f64::INFINITY, f64::min);
        let mut terrain = TerrainRange { z_min_m: z + below, z_max_m: z + above };
        if lowest_camera_m.is_finite() && lowest_camera_m > z {
            terrain.z_max_m = terrain.z_max_m.min(z + 0.5 * (lowest_camera_m - z));
        }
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
        Ok(Self { index, frames, pairs, terrain, prior })
    }
}

/// A tile's outcome: `(pair index in pairs.json, its matches and statistics)`, and the
/// matching time.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MatchesTile {
    pub pairs: Vec<(usize, PairMatches)>,
    pub match_seconds: f64,
}

impl ShardedStage for MatchesStage {
    /// Pair indices into `pairs/pairs.json`.
    type Work = Vec<usize>;
    type Outcome = MatchesTile;

    /// Tiles of pairs by where their POS footprints meet (the midpoint of the two camera
    /// centres): a tile's pairs share most of their frames, so a shard loads the features of
    /// few frames beyond its own.
    fn split(&self, ctx: &Ctx, shards: usize) -> Result<Vec<Vec<usize>>> {
        let setup = MatchSetup::load(ctx)?;
        let points: Vec<[f64; 2]> = setup
            .pairs
            .iter()
            .map(|p| {
                let (a, b) = (&setup.frames[p.a].pose.center_m, &setup.frames[p.b].pose.center_m);
                [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])]
            })
            .collect();
        crate::shard::spatial_tiles(&points, shards, "pairs")
    }

    fn run_shard(&self, ctx: &Ctx, work: &Vec<usize>, _dir: &Path) -> Result<MatchesTile> {
        let setup = MatchSetup::load(ctx)?;
        if let Some(&i) = work.iter().find(|&&i| i >= setup.pairs.len()) {
            bail!("pair {i} of the shard is not among the {} candidate pairs", setup.pairs.len());
        }
        let pairs: Vec<ImagePair> = work.iter().map(|&i| setup.pairs[i]).collect();
        let mut wanted = vec![false; setup.frames.len()];
        for p in &pairs {
            wanted[p.a] = true;
            wanted[p.b] = true;
        }
        let feats = ctx.ws.load_features_of(&setup.index, &wanted)?;
        let loaded: Vec<Option<&crate::frontend::features::Features>> = feats.iter().map(Option::as_ref).collect();
        let t0 = std::time::Instant::now();
        let progress = crate::progress::Items::new(ctx.quiet, pairs.len() as u64, "matches: pairs");
        let res = match_pairs_of_loaded(
            &loaded,
            &setup.frames,
            &pairs,
            &setup.terrain,
            Some(&setup.prior),
            &ctx.cfg.config.matching,
            &|| progress.inc(),
        )?;
        progress.finish();
        Ok(MatchesTile { pairs: work.iter().copied().zip(res).collect(), match_seconds: t0.elapsed().as_secs_f64() })
    }

    fn shard_files(&self, _outcome: &MatchesTile) -> Vec<(String, String)> {
        Vec::new()
    }

    fn merge(&self, ctx: &Ctx, tiles: Vec<MatchesTile>) -> Result<StageOutput> {
        let setup = MatchSetup::load(ctx)?;
        let frames = &setup.frames;
        let terrain = setup.terrain;
        let secs: f64 = tiles.iter().map(|t| t.match_seconds).sum();
        let mut indexed: Vec<(usize, PairMatches)> = tiles.into_iter().flat_map(|t| t.pairs).collect();
        indexed.sort_by_key(|(i, _)| *i);
        if indexed.len() != setup.pairs.len() || indexed.iter().enumerate().any(|(k, (i, _))| k != *i) {
            bail!(
                "the shards' pairs do not cover the {} candidate pairs once each: plan the stage again",
                setup.pairs.len()
            );
        }
        let res: Vec<PairMatches> = indexed.into_iter().map(|(_, m)| m).collect();
        // A rig's frames of one exposure share one POS attitude: a heading flip of one of its
        // frames is not a POS blunder. No frame of a rig is turned; its pairs matched under a
        // turned heading are left out below as chance alignments.
        let flips = if ctx.cfg.config.rig.is_empty() {
            heading_flips(frames, &res, &ctx.cfg.config.matching)
        } else {
            crate::frontend::headings::HeadingFlips::default()
        };
        // Pairs matched under a relative heading that the frames turn out not to have are chance
        // alignments: their matches are left out.
        let disagreeing: Vec<bool> =
            res.iter().map(|m| m.stats.verified && !pair_agrees_with_headings(m, frames, &flips)).collect();
        let verified: Vec<&PairMatches> =
            res.iter().zip(&disagreeing).filter(|(m, d)| m.stats.verified && !**d).map(|(m, _)| m).collect();
        let out = StoredMatches { pairs: verified.iter().map(|m| (m.a, m.b, m.matches.clone())).collect() };
        let mut artifacts = BTreeMap::new();
        ctx.ws.save_matches(&out, &mut artifacts)?;
        ctx.ws.write_json_artifact("matches", "heading_flips.json", &flips, true, &mut artifacts)?;
        let mut warnings = Vec::new();
        if !flips.undecided.is_empty() {
            warnings.push(Warning::new(
                WarningKind::HeadingFlip,
                format!(
                    "the pairs of {} frame(s) disagree about their heading; left as given: {}",
                    flips.undecided.len(),
                    flips.undecided.join(", ")
                ),
            ));
        }
        if !flips.flipped.is_empty() {
            warnings.push(Warning::new(
                WarningKind::HeadingFlip,
                format!(
                    "the POS heading of {} frame(s) disagrees with the image content by about 180°: {}",
                    flips.flipped.len(),
                    flips.flipped.join(", ")
                ),
            ));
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
        let mut report = serde_json::json!({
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
        crate::warnings::add_to_report(&mut report, ctx.quiet, &warnings);
        Ok(StageOutput { artifacts, report, skipped: false })
    }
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
