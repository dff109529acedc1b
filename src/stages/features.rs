//! Stage `features`: keypoints and descriptors of every frame, one file per frame
//! (`crate::frontend::features` detects; this file reads and writes the workspace).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{Ctx, Stage, StageId, StageOutput};
use crate::artifacts::FeatureIndex;
use crate::config::OnUnreadable;
use crate::frontend::features::{detect_adaptive, encode_features, DetectionInfo};
use crate::frontend::FrontendError;
use crate::shard::ShardedStage;
use crate::warnings::{Warning, WarningKind};
use crate::workspace::Dependencies;

pub struct FeaturesStage;

impl Stage for FeaturesStage {
    fn upstream(&self) -> &'static [StageId] {
        &[StageId::Ingest]
    }

    fn needs_frames(&self) -> bool {
        true
    }

    fn reads(&self, ctx: &Ctx, d: &mut Dependencies) -> Result<()> {
        let c = &ctx.cfg.config;
        // The memory cap changes how many frames run at once, not the results.
        let features = crate::frontend::features::FeatureConfig { max_memory_mb: None, ..c.features.clone() };
        d.config_value("features", &features);
        d.config_value("frames.on_unreadable", &c.frames.on_unreadable);
        // It decodes the frames itself.
        if let Some(dir) = &c.input.images {
            d.frame_files(&ctx.cfg.resolve(dir))?;
        }
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<StageOutput> {
        crate::shard::run_in_process(self, ctx, StageId::Features)
    }
}

/// What became of one frame: its feature file (named by its index in ingest order, so any
/// chunking writes the same names) or why it could not be read.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameOutcome {
    Detected { file: String, blake3: String, keypoints: usize, info: DetectionInfo },
    Unreadable { error: String },
}

/// A chunk's outcome: `(frame index, outcome)` in frame order, and its detection time.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FeaturesChunk {
    pub frames: Vec<(usize, FrameOutcome)>,
    pub detect_seconds: f64,
}

impl ShardedStage for FeaturesStage {
    /// Frame indices (ingest order).
    type Work = Vec<usize>;
    type Outcome = FeaturesChunk;

    /// Contiguous chunks of frames in ingest order (along the flight, so a chunk's frames
    /// are neighbours).
    fn split(&self, ctx: &Ctx, shards: usize) -> Result<Vec<Vec<usize>>> {
        let inputs = ctx.ws.load_inputs()?;
        crate::shard::contiguous_chunks(inputs.frames.len(), shards, "frames")
    }

    fn run_shard(&self, ctx: &Ctx, work: &Vec<usize>, dir: &Path) -> Result<FeaturesChunk> {
        let inputs = ctx.ws.load_inputs()?;
        let cfg = &ctx.cfg.config.features;
        if let Some(&i) = work.iter().find(|&&i| i >= inputs.frames.len()) {
            bail!("frame {i} of the shard is not among the {} ingested frames", inputs.frames.len());
        }
        crate::cv::set_opencv_threads(1);
        let t0 = std::time::Instant::now();
        // Frames are streamed: each task decodes, detects, encodes, writes and drops its frame, so
        // that peak memory does not grow with the number of frames.
        let progress = crate::progress::Items::new(ctx.quiet, work.len() as u64, "features: frames");
        // Frames at once: one per thread, fewer under `[features] max_memory_mb`.
        let threads = match cfg.max_memory_mb {
            None => rayon::current_num_threads(),
            Some(cap) => {
                let (w, h) = work
                    .first()
                    .and_then(|&i| image::image_dimensions(&inputs.frames[i].path).ok())
                    .unwrap_or((4000, 3000));
                let per_frame_mb = cfg.frame_memory_mb(w, h);
                ((cap as f64 / per_frame_mb).floor() as usize).clamp(1, rayon::current_num_threads())
            }
        };
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        let results: Vec<Result<(usize, FrameOutcome)>> = pool.install(|| {
            work.par_iter()
                .map(|&i| {
                    let f = &inputs.frames[i];
                    let r = detect_adaptive(&f.path, cfg).and_then(|(mut feats, info)| {
                        feats.image = f.name.clone();
                        let keypoints = feats.keypoints.len();
                        let bytes = encode_features(&feats);
                        drop(feats);
                        let file = format!("{i:05}.feat");
                        let path = dir.join(&file);
                        crate::io::write_atomic(&path, &bytes)
                            .map_err(|e| FrontendError::Io { file: path, source: e })?;
                        Ok(FrameOutcome::Detected {
                            file,
                            blake3: blake3::hash(&bytes).to_hex().to_string(),
                            keypoints,
                            info,
                        })
                    });
                    progress.inc();
                    match r {
                        Ok(o) => Ok((i, o)),
                        // Whether an unreadable frame stops the run is the merge's decision.
                        Err(e @ FrontendError::Decode { .. }) => {
                            Ok((i, FrameOutcome::Unreadable { error: e.to_string() }))
                        }
                        Err(e) => Err(e.into()),
                    }
                })
                .collect()
        });
        progress.finish();
        let frames = results.into_iter().collect::<Result<Vec<_>>>()?;
        Ok(FeaturesChunk { frames, detect_seconds: t0.elapsed().as_secs_f64() })
    }

    fn shard_files(&self, outcome: &FeaturesChunk) -> Vec<(String, String)> {
        outcome
            .frames
            .iter()
            .filter_map(|(_, o)| match o {
                FrameOutcome::Detected { file, blake3, .. } => Some((file.clone(), blake3.clone())),
                FrameOutcome::Unreadable { .. } => None,
            })
            .collect()
    }

    fn merge(&self, ctx: &Ctx, chunks: Vec<FeaturesChunk>) -> Result<StageOutput> {
        let inputs = ctx.ws.load_inputs()?;
        let cfg = &ctx.cfg.config.features;
        let detect_seconds: f64 = chunks.iter().map(|c| c.detect_seconds).sum();
        let mut outcomes: Vec<(usize, FrameOutcome)> = chunks.into_iter().flat_map(|c| c.frames).collect();
        outcomes.sort_by_key(|(i, _)| *i);
        if outcomes.len() != inputs.frames.len() || outcomes.iter().enumerate().any(|(k, (i, _))| k != *i) {
            bail!(
                "the shards' frames do not cover the {} ingested frames once each: plan the stage again",
                inputs.frames.len()
            );
        }
        let mut artifacts = BTreeMap::new();
        let mut index = FeatureIndex { frames: Vec::new(), skipped: Vec::new() };
        let mut total = 0;
        let mut lowered = Vec::new();
        let mut warnings = Vec::new();
        for (i, outcome) in outcomes {
            let f = &inputs.frames[i];
            match outcome {
                FrameOutcome::Detected { file, blake3, keypoints: n, info } => {
                    artifacts.insert(file.clone(), blake3);
                    index.frames.push((f.name.clone(), file, n));
                    total += n;
                    if info.lowered > 0 {
                        lowered
                            .push(serde_json::json!({ "frame": f.name, "threshold": info.threshold, "keypoints": n }));
                    }
                }
                FrameOutcome::Unreadable { error } => {
                    if ctx.cfg.config.frames.on_unreadable == OnUnreadable::Fail {
                        bail!("unreadable frame (frames.on_unreadable = \"fail\"): {error}");
                    }
                    warnings.push(Warning::new(
                        WarningKind::UnreadableFrame,
                        format!("skipping unreadable frame: {error}"),
                    ));
                    index.skipped.push((f.name.clone(), error));
                }
            }
        }
        if index.frames.len() < 2 {
            bail!("fewer than 2 readable frames: nothing to match");
        }
        ctx.ws.save_feature_index(&index, &mut artifacts)?;
        let mut report = serde_json::json!({
            "frames": index.frames.len(),
            "skipped_unreadable": index.skipped,
            "keypoints": total,
            "keypoints_per_frame": total as f64 / index.frames.len() as f64,
            "detector": cfg.detector,
            "frames_with_lowered_threshold": lowered,
            "detect_seconds": detect_seconds,
        });
        crate::warnings::add_to_report(&mut report, ctx.quiet, &warnings);
        Ok(StageOutput { artifacts, report, skipped: false })
    }
}
