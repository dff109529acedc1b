//! The artifacts the stages hand each other, with their typed loaders and savers on the
//! [`Workspace`]: a stage reads what an upstream stage wrote only through here, never through
//! another stage's module.

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::frontend::headings::HeadingFlips;
use crate::frontend::probe::Probe;
use crate::io::control::ControlPoint;
use crate::io::observations::ImageObservation;
use crate::io::pos::PosFile;
use crate::workspace::Workspace;

/// A frame matched to its POS record.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct FrameRecord {
    /// The POS `image` name.
    pub name: String,
    pub path: std::path::PathBuf,
}

/// A frame the block does not use, and why.
#[derive(Clone, Debug, serde::Serialize)]
pub struct LeftOutFrame {
    pub file: std::path::PathBuf,
    pub reason: String,
}

/// What the frames' metadata gave (for the ingest report; not stored).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct MetadataReport {
    /// Per frame: the dialects of its position and attitude, its σ (`pos = "exif"` only).
    pub frames_metadata: Vec<crate::io::exif::FrameSources>,
    /// Frames per position / attitude dialect.
    pub position_dialects: std::collections::BTreeMap<String, usize>,
    pub attitude_dialects: std::collections::BTreeMap<String, usize>,
    /// Some frame's attitude is the airframe's: the camera mounting is known only up to a
    /// coarse rotation.
    pub attitude_is_airframe: bool,
    /// Camera groups found in the metadata (description and number of frames), block first.
    pub camera_groups: Vec<(String, usize)>,
    /// Where the camera came from.
    pub camera_source: Option<String>,
    pub terrain: Option<crate::io::exif::TerrainEstimate>,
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
    /// Some frame's attitude is the airframe's or missing (`pos = "exif"`): the camera's turn
    /// in its mount is unknown (`[mounting] detect_turn = "auto"` then applies the probe's).
    pub mount_unknown: bool,
    pub warnings: Vec<crate::warnings::Warning>,
    /// Frames left out (another camera); empty when loaded from the workspace.
    pub left_out: Vec<LeftOutFrame>,
    /// What the metadata gave; `None` when loaded from the workspace or not read.
    pub metadata: Option<MetadataReport>,
}

/// `features/frames.json`: the frames that have features, in ingest order.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FeatureIndex {
    /// (POS name, feature file relative to the stage folder, keypoints)
    pub frames: Vec<(String, String, usize)>,
    pub skipped: Vec<(String, String)>,
}

/// `pairs/pairs.json`: the frame pairs selected from the POS footprints (indices into the
/// feature index, overlap fraction).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StoredPairs {
    pub pairs: Vec<(usize, usize, f64)>,
    pub exhaustive_pairs: usize,
}

/// `matches/matches.json`: the verified matches per pair (keypoint indices).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StoredMatches {
    pub pairs: Vec<(usize, usize, Vec<(u32, u32)>)>,
}

type Artifacts = std::collections::BTreeMap<String, String>;

/// Reads a JSON artifact of `stage`, naming the file and the stage to rerun when it is missing
/// or damaged.
fn read_json<T: serde::de::DeserializeOwned>(path: &std::path::Path, stage: &str) -> Result<T> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("reading {}; rerun `isopipe run --from {stage}`", path.display()))?;
    serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: damaged; rerun `isopipe run --from {stage}`", path.display()))
}

/// `ingest/inputs.json`: what [`Inputs`] keeps for the later stages.
#[derive(Serialize, Deserialize)]
struct StoredInputs {
    pos: PosFile,
    control: Vec<ControlPoint>,
    observations: Vec<ImageObservation>,
    frames: Vec<FrameRecord>,
    camera: Option<crate::geometry::Camera>,
    metadata_terrain_m: Option<f64>,
    #[serde(default)]
    mount_unknown: bool,
}

/// `pairs/priors.json`: what the pairs stage settles before the POS predicts anything — the
/// nominal mounting (with the camera's turn in its mount, `frontend::probe`) and the terrain
/// height — with the probe that found them. The later image stages, DG and ISO take the
/// nominal mounting and the terrain height from here when the block has frames.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BlockPriors {
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    /// Turn applied to the configured mounting (deg about the optical axis).
    pub mount_turn_deg: f64,
    pub mount_turn_from: String,
    pub terrain_height_m: f64,
    pub terrain_height_from: String,
    /// False when nothing gave a terrain height (then 0).
    pub terrain_known: bool,
    pub probe: Option<Probe>,
    pub warnings: Vec<crate::warnings::Warning>,
}

impl Workspace {
    pub fn save_feature_index(&self, index: &FeatureIndex, artifacts: &mut Artifacts) -> std::io::Result<()> {
        self.write_json_artifact("features", "frames.json", index, true, artifacts)
    }

    pub fn load_feature_index(&self) -> Result<FeatureIndex> {
        read_json(&self.features_index(), "features")
    }

    /// The feature files of the indexed frames, in index order (decoded in parallel).
    pub fn load_features(&self, index: &FeatureIndex) -> Result<Vec<crate::frontend::features::Features>> {
        use rayon::prelude::*;
        index
            .frames
            .par_iter()
            .map(|(_, file, _)| {
                let p = self.stage_dir("features").join(file);
                let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
                Ok(crate::frontend::features::decode_features(&bytes, &p)?)
            })
            .collect()
    }

    /// The feature files of the frames marked in `wanted` (index order), `None` for the
    /// others: a matches shard reads only the frames of its tile.
    pub fn load_features_of(
        &self,
        index: &FeatureIndex,
        wanted: &[bool],
    ) -> Result<Vec<Option<crate::frontend::features::Features>>> {
        use rayon::prelude::*;
        if wanted.len() != index.frames.len() {
            anyhow::bail!("{} frames asked of a feature index of {}", wanted.len(), index.frames.len());
        }
        index
            .frames
            .par_iter()
            .zip(wanted)
            .map(|((_, file, _), &want)| {
                if !want {
                    return Ok(None);
                }
                let p = self.stage_dir("features").join(file);
                let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
                Ok(Some(crate::frontend::features::decode_features(&bytes, &p)?))
            })
            .collect()
    }

    pub fn save_pairs(&self, pairs: &StoredPairs, artifacts: &mut Artifacts) -> std::io::Result<()> {
        self.write_json_artifact("pairs", "pairs.json", pairs, false, artifacts)
    }

    pub fn load_pairs(&self) -> Result<StoredPairs> {
        read_json(&self.pairs_json(), "pairs")
    }

    pub fn save_matches(&self, matches: &StoredMatches, artifacts: &mut Artifacts) -> std::io::Result<()> {
        self.write_json_artifact("matches", "matches.json", matches, false, artifacts)
    }

    pub fn load_matches(&self) -> Result<StoredMatches> {
        read_json(&self.matches_json(), "matches")
    }

    /// A DG run written by the `dg` stage (`dg_nominal`) or the `iso` stage (`dg_calibrated`,
    /// `dg_two_step`); `None` when that stage's last complete run did not write it.
    pub fn load_dg_run(&self, stage: &str, name: &str) -> Result<Option<crate::dg::DgRun>> {
        let rel = format!("{name}.json");
        if !self.lists(stage, &rel) {
            return Ok(None);
        }
        read_json(&self.stage_dir(stage).join(rel), stage).map(Some)
    }

    /// The result of one ISO method (`iso/<method>/result.json`).
    pub fn load_iso_result(&self, method: &str) -> Result<crate::adjust::iso::IsoResult> {
        read_json(&self.iso_result_json(method), "iso")
    }

    /// Writes `ingest/inputs.json`.
    pub fn save_inputs(&self, inputs: &Inputs, artifacts: &mut Artifacts) -> std::io::Result<()> {
        let stored = StoredInputs {
            pos: inputs.pos.clone(),
            control: inputs.control.clone(),
            observations: inputs.observations.clone(),
            frames: inputs.frames.clone(),
            camera: inputs.camera.clone(),
            metadata_terrain_m: inputs.metadata_terrain_m,
            mount_unknown: inputs.mount_unknown,
        };
        self.write_json_artifact("ingest", "inputs.json", &stored, false, artifacts)
    }

    /// The inputs as the ingest stage stored them (no warnings, no metadata report).
    pub fn load_inputs(&self) -> Result<Inputs> {
        let s: StoredInputs = read_json(&self.inputs_json(), "ingest")?;
        Ok(Inputs {
            pos: s.pos,
            control: s.control,
            observations: s.observations,
            frames: s.frames,
            camera: s.camera,
            metadata_terrain_m: s.metadata_terrain_m,
            mount_unknown: s.mount_unknown,
            warnings: Vec::new(),
            left_out: Vec::new(),
            metadata: None,
        })
    }

    /// Writes `pairs/priors.json`.
    pub fn save_priors(&self, priors: &BlockPriors, artifacts: &mut Artifacts) -> std::io::Result<()> {
        self.write_json_artifact("pairs", "priors.json", priors, true, artifacts)
    }

    /// The priors of the pairs stage (`pairs/priors.json`).
    pub fn load_priors(&self) -> Result<BlockPriors> {
        read_json(&self.stage_dir("pairs").join("priors.json"), "pairs")
    }

    /// The heading flips the matches stage found (`matches/heading_flips.json`), when its last
    /// complete run wrote them.
    pub fn load_heading_flips(&self) -> Option<HeadingFlips> {
        if !self.lists("matches", "heading_flips.json") {
            return None;
        }
        let p = self.stage_dir("matches").join("heading_flips.json");
        serde_json::from_slice(&std::fs::read(p).ok()?).ok()
    }

    /// The automatic tie points as the tracks stage's last complete run listed them (none
    /// without frames).
    pub fn load_tie_observations(&self) -> Result<Vec<ImageObservation>> {
        if !self.lists("tracks", "observations.csv") {
            return Ok(Vec::new());
        }
        Ok(crate::io::observations::read_observations(&self.tracks_csv())?)
    }
}

/// `report/report.json`: the runs side by side (the paper's Tables 1–4) and the figures of the
/// quality report. Written by the report stage; read by `compare` and users' scripts.
/// One run's numbers in `report.json` (`runs.<name>`). Key names are a stable interface.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct RunSummary {
    pub sigma0_mm: f64,
    pub lever_arm_m: [f64; 3],
    pub lever_arm_sigma_m: Option<[f64; 3]>,
    pub boresight_deg: [f64; 3],
    pub boresight_sigma_arcsec: Option<[f64; 3]>,
    pub check_rmse_m: [f64; 3],
    pub check_mean_m: [f64; 3],
    pub check_max_m: [f64; 3],
    pub check_count: usize,
    pub mean_abs_correlation: Option<f64>,
    pub largest_correlations: Vec<(String, String, f64)>,
    pub image_residual_rms_px: f64,
    pub y_parallax_rms_px: Option<f64>,
    pub points: usize,
    pub rays: usize,
    pub rejected_observations: usize,
    /// Why the run's estimates are suspect (ISO quality flags); empty when it passed.
    #[serde(default)]
    pub flags: Vec<String>,
    /// A rig's cameras with their mounting in this run (σ for ISO runs); empty for one camera.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<crate::adjust::iso::CameraCalibration>,
    /// ISO runs of a rig: each camera relative to the reference camera.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub relative_orientation: Vec<crate::adjust::iso::RelativeOrientation>,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Report {
    pub tool_version: String,
    pub images: usize,
    pub check_points: usize,
    pub control_points: usize,
    /// Run name → summary; `dg_nominal`, `dg_calibrated`, `iso_method1`, `iso_method2`.
    pub runs: BTreeMap<String, RunSummary>,
    /// Order in which the runs are tabulated.
    pub order: Vec<String>,
    /// The data of every figure of `report/index.html` (absent in reports of earlier versions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub figures: Option<crate::quality::Figures>,
    /// A rig: each camera's check points intersected from that camera's frames alone, per run
    /// (empty for a single camera).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub camera_checks: Vec<CameraCheck>,
}

/// One rig camera's check points intersected from its own frames only (`report.json`
/// `camera_checks`): with the POS and the nominal mounting (`dg_nominal`), the POS and the
/// calibrated mounting (`dg_calibrated`), and each ISO run's adjusted orientations. A camera
/// whose mounting is off shows it here, where the joint runs average it with the others.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct CameraCheck {
    pub camera: String,
    /// Run name → RMS of estimated − surveyed (m) and the check points intersected (≥ 2 rays
    /// of the camera).
    pub runs: BTreeMap<String, CameraCheckRun>,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct CameraCheckRun {
    pub check_rmse_m: [f64; 3],
    pub check_count: usize,
}
