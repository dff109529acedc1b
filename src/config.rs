//! `pipeline.toml`: the run configuration. Parsed in two steps, raw TOML then typed sections,
//! so that every violation (unknown key, wrong type, value out of range) is reported at once,
//! each naming the key, the value and the rule. Paths are relative to the config file.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::adjust::model::Method;

/// An entry of `[iso] methods`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IsoMethod {
    /// Collinearity + POS constraint equations (paper Eq. 1–3).
    Method1,
    /// POS and mounting parameters inside the collinearity equations (Eq. 4).
    Method2,
    /// AT without POS, then per-image mounting estimates averaged (section 3).
    TwoStep,
}

impl IsoMethod {
    pub fn key(self) -> &'static str {
        match self {
            IsoMethod::Method1 => "method1",
            IsoMethod::Method2 => "method2",
            IsoMethod::TwoStep => "two_step",
        }
    }
    /// The residual formulation the method's adjustment uses.
    pub fn formulation(self) -> Method {
        match self {
            IsoMethod::Method2 => Method::Method2,
            IsoMethod::Method1 | IsoMethod::TwoStep => Method::Method1,
        }
    }
}
use crate::block::AttitudeSigma;
use crate::frontend::features::FeatureConfig;
use crate::frontend::matching::MatchConfig;
use crate::frontend::pairs::PairConfig;
use crate::frontend::tracks::TrackConfig;
use crate::geometry::{Camera, IOP_NAMES};
use crate::io::pos::{PosFormat, POS_COLUMNS};

/// The shipped default configuration file (kept equal to [`Config::default`] by a test).
pub const SHIPPED_PIPELINE_TOML: &str = include_str!("../pipeline.toml");

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputConfig {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub images: Option<String>,
    #[serde(default = "default_pos")]
    pub pos: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control: Option<String>,
    #[serde(default)]
    pub observations: Vec<String>,
    /// An OpenDroneMap `gcp_list.txt`: control points in its own CRS and their image
    /// measurements (`io::odm_gcp`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gcp_list: Option<String>,
    /// σ (m) of the `gcp_list` points' east, north and up (the file carries none).
    #[serde(default = "default_gcp_sigma_m", skip_serializing_if = "is_default_gcp_sigma_m")]
    pub gcp_sigma_m: [f64; 3],
    /// Points of the `gcp_list` used as check points (not in the adjustment).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gcp_check_points: Vec<String>,
    /// Pix4D marks files (`image,point,x,y[,accuracy]`, `io::pix4d_marks`): image
    /// measurements of the control/check points, read like `observations`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pix4d_marks: Vec<String>,
    /// Metashape XML documents (an "Export Markers" file or a cameras export with markers,
    /// `io::export`): their pinned marker locations are image measurements of the control and
    /// check points. Cameras are matched to the frames by label, or by file stem when the
    /// label carries no extension.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub metashape_markers: Vec<String>,
    #[serde(default = "default_workspace")]
    pub workspace: String,
}

fn default_gcp_sigma_m() -> [f64; 3] {
    [0.02, 0.02, 0.05]
}

// Written only where it matters: configurations without a gcp_list stay as they were.
fn is_default_gcp_sigma_m(s: &[f64; 3]) -> bool {
    *s == default_gcp_sigma_m()
}

fn default_pos() -> String {
    "pos.csv".into()
}

/// Where the POS comes from: `[input] pos` is a file, or `"exif"` for the frames' EXIF/XMP.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PosSource<'a> {
    Exif,
    File(&'a str),
}

impl InputConfig {
    /// The value of `[input] pos` that reads the POS from the frames' EXIF/XMP.
    pub const POS_FROM_EXIF: &'static str = "exif";

    pub fn pos_source(&self) -> PosSource<'_> {
        if self.pos == Self::POS_FROM_EXIF {
            PosSource::Exif
        } else {
            PosSource::File(&self.pos)
        }
    }

    pub fn pos_from_exif(&self) -> bool {
        self.pos_source() == PosSource::Exif
    }

    /// The POS file, unless the POS comes from the frames.
    pub fn pos_file(&self) -> Option<&str> {
        match self.pos_source() {
            PosSource::File(f) => Some(f),
            PosSource::Exif => None,
        }
    }
}
fn default_workspace() -> String {
    "work".into()
}

impl Default for InputConfig {
    fn default() -> Self {
        Self {
            images: None,
            pos: default_pos(),
            control: None,
            observations: Vec::new(),
            gcp_list: None,
            gcp_sigma_m: default_gcp_sigma_m(),
            gcp_check_points: Vec::new(),
            pix4d_marks: Vec::new(),
            metashape_markers: Vec::new(),
            workspace: default_workspace(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SigmaConfig {
    pub image_px: f64,
    pub pos_position_m: f64,
    /// One σ about each body axis, or `[σ1, σ2, σ3]`: the σ of each POS angle (roll, pitch,
    /// heading or ω, φ, κ as `pos_format.attitude` says).
    pub pos_attitude_arcsec: AttitudeSigma,
}

impl Default for SigmaConfig {
    fn default() -> Self {
        Self { image_px: 0.5, pos_position_m: 0.1, pos_attitude_arcsec: AttitudeSigma::One(10.0) }
    }
}

/// The CRSs of the user's files (the `[crs]` table): EPSG codes (`EPSG:32632`), PROJ strings
/// or WKT. Heights are ellipsoidal. Without the table, `x,y,z` are local Cartesian coordinates
/// and `lat,lon,h` WGS84.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct CrsConfig {
    /// The POS positions' CRS.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pos: Option<String>,
    /// The control file's CRS; absent: as `pos`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub control: Option<String>,
    /// The CRS of the result tables written besides the local ones (`*_crs.csv`); absent: as
    /// `pos`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub output: Option<String>,
    /// A geoid grid (GTX) for heights above the geoid (`H`, with `h = H + N`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub geoid: Option<String>,
    /// The POS heights: `ellipsoidal` (default) or `geoid` (above `geoid`).
    #[serde(skip_serializing_if = "HeightSystem::is_ellipsoidal")]
    pub pos_heights: HeightSystem,
    /// The control heights; absent: as `pos_heights`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub control_heights: Option<HeightSystem>,
}

/// What the heights of a file are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HeightSystem {
    /// Above the ellipsoid.
    #[default]
    Ellipsoidal,
    /// Above the geoid of `[crs] geoid`.
    Geoid,
}

impl HeightSystem {
    pub fn is_ellipsoidal(&self) -> bool {
        *self == HeightSystem::Ellipsoidal
    }
}

impl CrsConfig {
    pub fn is_empty(&self) -> bool {
        *self == CrsConfig::default()
    }
    pub fn control(&self) -> Option<&str> {
        self.control.as_deref().or(self.pos.as_deref())
    }
    pub fn output(&self) -> Option<&str> {
        self.output.as_deref().or(self.pos.as_deref())
    }
    pub fn control_heights(&self) -> HeightSystem {
        self.control_heights.unwrap_or(self.pos_heights)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MountingConfig {
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lever_arm_sigma_m: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub boresight_sigma_arcsec: Option<[f64; 3]>,
    pub estimate_lever_arm: bool,
    pub estimate_boresight: bool,
    /// Whether the camera's turn in its mount (κ in quarter turns) found from a few unguided
    /// pairs is applied to the nominal boresight (`frontend::probe`). Not written when it is
    /// the default (configurations written before the key existed stay byte-identical).
    #[serde(skip_serializing_if = "DetectTurn::is_auto")]
    pub detect_turn: DetectTurn,
}

/// `[mounting] detect_turn`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DetectTurn {
    /// Applied when some frame's attitude is the airframe's or missing (level): the mount is
    /// then known only up to a coarse rotation. Otherwise a disagreement is only warned about.
    Auto,
    /// Always applied (a camera fixed to an airframe whose attitude a CSV POS gives).
    On,
    /// Never applied; the probe's finding is still reported.
    Off,
}

impl DetectTurn {
    pub fn is_auto(&self) -> bool {
        *self == DetectTurn::Auto
    }
}

impl Default for MountingConfig {
    fn default() -> Self {
        Self {
            lever_arm_m: [0.0; 3],
            boresight_deg: [0.0; 3],
            lever_arm_sigma_m: None,
            boresight_sigma_arcsec: None,
            estimate_lever_arm: true,
            estimate_boresight: true,
            detect_turn: DetectTurn::Auto,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IsoConfig {
    pub methods: Vec<IsoMethod>,
    pub estimate_iop: Vec<String>,
    pub max_iterations: usize,
    /// Huber threshold in σ for the first solve; 0 = off.
    pub huber_sigma: f64,
    /// Critical value of Baarda's w-test; 0 = no data snooping.
    pub snooping_critical: f64,
    pub max_snooping_rounds: usize,
    /// Two-step: leave the images at the ends of the strips out of the average.
    pub two_step_leave_out_strip_ends: bool,
    /// Estimate the σ of each observation group (image, POS position, POS attitude, control)
    /// before the outlier test, which is then Pope's τ with the estimated σ. (Written only
    /// when set, so that configurations written before stay byte-identical.)
    #[serde(skip_serializing_if = "is_false")]
    pub variance_components: bool,
    /// `baarda` (a-priori σ) or `pope` (a-posteriori σ̂0); written only when not the default.
    #[serde(skip_serializing_if = "crate::adjust::iso::OutlierTest::is_baarda")]
    pub outlier_test: crate::adjust::iso::OutlierTest,
    /// GNSS position errors estimated with the POS: `none`, `flight` (one shift), `strip` (a
    /// shift per strip) or `strip_drift` (shift and linear drift in time per strip; needs the
    /// POS column `time`). Written only when set.
    #[serde(skip_serializing_if = "crate::adjust::model::GnssShift::is_none")]
    pub gnss_shift: crate::adjust::model::GnssShift,
    /// Estimate the camera event time offset Δt with the velocity from the POS trajectory
    /// (needs the POS column `time`). Written only when set.
    #[serde(skip_serializing_if = "is_false")]
    pub event_time_offset: bool,
    /// The solver of the reduced camera system in each iteration: `direct` (sparse Cholesky)
    /// or `iterative_schur` (preconditioned conjugate gradients, for blocks of many thousand
    /// images). Written only when not the default.
    #[serde(skip_serializing_if = "crate::adjust::lsq::LinearSolver::is_direct")]
    pub linear_solver: crate::adjust::lsq::LinearSolver,
}

fn is_false(b: &bool) -> bool {
    !*b
}

impl Default for IsoConfig {
    fn default() -> Self {
        Self {
            methods: vec![IsoMethod::Method1, IsoMethod::Method2],
            estimate_iop: Vec::new(),
            max_iterations: crate::adjust::iso::DEFAULT_MAX_ITERATIONS,
            huber_sigma: crate::adjust::iso::DEFAULT_HUBER_SIGMA,
            snooping_critical: crate::adjust::iso::DEFAULT_SNOOPING_CRITICAL,
            max_snooping_rounds: crate::adjust::iso::DEFAULT_MAX_SNOOPING_ROUNDS,
            two_step_leave_out_strip_ends: true,
            variance_components: false,
            outlier_test: crate::adjust::iso::OutlierTest::Baarda,
            gnss_shift: crate::adjust::model::GnssShift::None,
            event_time_offset: false,
            linear_solver: crate::adjust::lsq::LinearSolver::Direct,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DgConfig {
    pub min_rays: usize,
}

impl Default for DgConfig {
    fn default() -> Self {
        Self { min_rays: 2 }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnUnreadable {
    /// Skip the frame with a warning in the stage report.
    Skip,
    /// Stop the run.
    Fail,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttitudeSourceConfig {
    /// Per frame the camera's (gimbal) attitude where present, else the airframe's.
    Auto,
    Gimbal,
    Flight,
}

/// How frames are found, named and read (the `[frames]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FramesConfig {
    /// Templates matching a frame file to its POS `image`: `{stem}`, `{name}`.
    pub name_patterns: Vec<String>,
    pub case_sensitive: bool,
    pub on_unreadable: OnUnreadable,
    /// With `[input] pos = "exif"`: the attitude the POS records take from XMP (`auto`: the
    /// camera's where present, else the airframe's).
    pub attitude_source: AttitudeSourceConfig,
    /// Mean terrain height (m) for footprints and guided matching; absent: from the frames'
    /// metadata, else the mean of the control points, else 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub terrain_height_m: Option<f64>,
    /// Terrain range around that height searched by guided matching (m below, m above).
    pub height_range_m: [f64; 2],
    /// Turn the POS heading of frames whose image content shows it 180° off.
    pub fix_heading_flips: bool,
}

impl Default for FramesConfig {
    fn default() -> Self {
        Self {
            name_patterns: vec!["{stem}".into(), "{name}".into()],
            case_sensitive: true,
            on_unreadable: OnUnreadable::Skip,
            attitude_source: AttitudeSourceConfig::Auto,
            terrain_height_m: None,
            height_range_m: [-20.0, 30.0],
            fix_heading_flips: true,
        }
    }
}

/// One `[[camera]]` of a rig: its name, which frames are its, its IOP (`[camera.iop]`, the
/// keys of `[camera]`) and its nominal mounting on the rig's POS. Keys left out take the
/// `[mounting]` values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigCameraConfig {
    pub name: String,
    /// Frames whose file or POS name matches (`*` any run of characters) are this camera's,
    /// where the POS has no `camera` column.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_pattern: Option<String>,
    pub iop: Camera,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lever_arm_sigma_m: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub boresight_sigma_arcsec: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimate_lever_arm: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimate_boresight: Option<bool>,
}

/// Whether `name` matches `pattern`, where `*` stands for any run of characters.
pub fn matches_pattern(pattern: &str, name: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == name;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !name.starts_with(first) || name.len() < first.len() + last.len() || !name.ends_with(last) {
        return false;
    }
    let mut rest = &name[first.len()..name.len() - last.len()];
    for p in &parts[1..parts.len() - 1] {
        match rest.find(p) {
            Some(i) => rest = &rest[i + p.len()..],
            None => return false,
        }
    }
    true
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub input: InputConfig,
    #[serde(default)]
    pub pos_format: PosFormat,
    #[serde(default, skip_serializing_if = "CrsConfig::is_empty")]
    pub crs: CrsConfig,
    /// Absent: a first guess from the frames' EXIF.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<Camera>,
    /// `[[camera]]`: the cameras of a rig on one POS, the reference first (instead of
    /// `[camera]`). Read by [`Config::parse`], which also takes `camera` as an array.
    #[serde(rename = "camera", skip_deserializing, skip_serializing_if = "Vec::is_empty")]
    pub rig: Vec<RigCameraConfig>,
    #[serde(default)]
    pub sigma: SigmaConfig,
    #[serde(default)]
    pub mounting: MountingConfig,
    #[serde(default)]
    pub iso: IsoConfig,
    #[serde(default)]
    pub dg: DgConfig,
    #[serde(default)]
    pub frames: FramesConfig,
    #[serde(default)]
    pub features: FeatureConfig,
    #[serde(default)]
    pub pairs: PairConfig,
    #[serde(default)]
    pub matching: MatchConfig,
    #[serde(default)]
    pub tracks: TrackConfig,
}

/// A violation of the configuration rules.
#[derive(Clone, Debug, PartialEq)]
pub struct Violation {
    pub key: String,
    pub message: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{}: cannot read: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: invalid TOML: {message}", path.display())]
    Syntax { path: PathBuf, message: String },
    #[error("{}: {} problem(s):\n{}", path.display(), violations.len(), violations.iter().map(|v| format!("  {}: {}", v.key, v.message)).collect::<Vec<_>>().join("\n"))]
    Invalid { path: PathBuf, violations: Vec<Violation> },
}

/// A loaded configuration with the folder its relative paths are resolved against.
#[derive(Clone, Debug)]
pub struct LoadedConfig {
    pub config: Config,
    pub path: PathBuf,
    pub base_dir: PathBuf,
}

impl LoadedConfig {
    pub fn resolve(&self, p: &str) -> PathBuf {
        let p = Path::new(p);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        }
    }
    pub fn workspace(&self) -> PathBuf {
        self.resolve(&self.config.input.workspace)
    }
}

/// Every key a `pipeline.toml` may contain, as dotted paths (tables included).
fn known_keys() -> BTreeSet<String> {
    let mut full = Config { camera: Some(Camera::pinhole(1, 1, 1.0, 1.0)), ..Config::default() };
    full.input.images = Some(String::new());
    full.input.control = Some(String::new());
    full.input.gcp_list = Some(String::new());
    full.input.gcp_check_points = vec![String::new()];
    full.input.pix4d_marks = vec![String::new()];
    full.input.metashape_markers = vec![String::new()];
    full.features.max_memory_mb = Some(1);
    full.input.gcp_sigma_m = [1.0; 3];
    full.mounting.lever_arm_sigma_m = Some([1.0; 3]);
    full.mounting.boresight_sigma_arcsec = Some([1.0; 3]);
    full.frames.terrain_height_m = Some(0.0);
    full.tracks.sigma_px = Some(1.0);
    full.mounting.detect_turn = DetectTurn::On;
    full.iso.variance_components = true;
    full.iso.outlier_test = crate::adjust::iso::OutlierTest::Pope;
    full.iso.gnss_shift = crate::adjust::model::GnssShift::StripDrift;
    full.iso.event_time_offset = true;
    full.iso.linear_solver = crate::adjust::lsq::LinearSolver::IterativeSchur;
    full.crs = CrsConfig {
        pos: Some(String::new()),
        control: Some(String::new()),
        output: Some(String::new()),
        geoid: Some(String::new()),
        pos_heights: HeightSystem::Geoid,
        control_heights: Some(HeightSystem::Geoid),
    };
    full.pos_format.attitude_frame = crate::io::pos::AttitudeFrame::Grid;
    let v = toml::Value::try_from(&full).expect("config serialises");
    let mut keys = BTreeSet::new();
    fn walk(prefix: &str, v: &toml::Value, keys: &mut BTreeSet<String>) {
        if let toml::Value::Table(t) = v {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                keys.insert(key.clone());
                walk(&key, v, keys);
            }
        }
    }
    walk("", &v, &mut keys);
    keys.insert("pos_format.columns".into());
    for c in POS_COLUMNS.iter().chain(["sx", "sy", "sz"].iter()) {
        keys.insert(format!("pos_format.columns.{c}"));
    }
    keys
}

fn unknown_keys(v: &toml::Value, known: &BTreeSet<String>, prefix: &str, out: &mut Vec<Violation>) {
    if let toml::Value::Table(t) = v {
        for (k, v) in t {
            let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
            if !known.contains(&key) {
                let near: Vec<&String> = known
                    .iter()
                    .filter(|c| {
                        c.rsplit('.').next() == key.rsplit('.').next()
                            || c.starts_with(&format!("{prefix}.")) && !c[prefix.len() + 1..].contains('.')
                    })
                    .take(12)
                    .collect();
                out.push(Violation {
                    key: key.clone(),
                    message: format!(
                        "unknown key{}",
                        if near.is_empty() {
                            String::new()
                        } else {
                            format!(" (known here: {})", near.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "))
                        }
                    ),
                });
            } else {
                unknown_keys(v, known, &key, out);
            }
        }
    }
}

fn strip_unknown(v: &mut toml::Value, known: &BTreeSet<String>, prefix: &str) {
    if let toml::Value::Table(t) = v {
        t.retain(|k, _| known.contains(&if prefix.is_empty() { k.to_string() } else { format!("{prefix}.{k}") }));
        for (k, v) in t.iter_mut() {
            let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
            strip_unknown(v, known, &key);
        }
    }
}

/// `given` laid over the serialised `default` (tables merged key by key, recursively; any other
/// value replaces the default's).
fn over_defaults<T: Serialize>(default: &T, given: &toml::Value) -> toml::Value {
    fn lay(base: &mut toml::Value, given: &toml::Value) {
        match (base, given) {
            (toml::Value::Table(b), toml::Value::Table(g)) => {
                for (k, v) in g {
                    match b.get_mut(k) {
                        Some(slot) => lay(slot, v),
                        None => {
                            b.insert(k.clone(), v.clone());
                        }
                    }
                }
            }
            (slot, v) => *slot = v.clone(),
        }
    }
    match toml::Value::try_from(default) {
        Ok(mut base) => {
            lay(&mut base, given);
            base
        }
        Err(_) => given.clone(),
    }
}

impl Config {
    /// Parses and validates config text; `path` is only used in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let value: toml::Value = toml::from_str(text)
            .map_err(|e| ConfigError::Syntax { path: path.to_path_buf(), message: e.to_string() })?;
        let mut violations = Vec::new();
        unknown_keys(&value, &known_keys(), "", &mut violations);
        // Unknown keys are reported above; strip them so each section's values are still checked.
        let known = known_keys();
        let mut value = value;
        strip_unknown(&mut value, &known, "");
        let table = value.as_table().cloned().unwrap_or_default();
        // Each section on its own, so type errors in several sections are all reported.
        let mut cfg = Config::default();
        // A section given with some of its keys takes the defaults of the others: its keys are
        // laid over the serialised default section, whatever serde attributes the type has.
        macro_rules! section {
            ($name:literal, $field:ident, $ty:ty) => {
                if let Some(v) = table.get($name) {
                    match <$ty>::deserialize(over_defaults(&cfg.$field, v)) {
                        Ok(s) => cfg.$field = s,
                        Err(e) if !e.to_string().contains("unknown field") => violations
                            .push(Violation { key: $name.into(), message: e.to_string().trim().replace('\n', " ") }),
                        Err(_) => {}
                    }
                }
            };
        }
        section!("input", input, InputConfig);
        section!("pos_format", pos_format, PosFormat);
        section!("crs", crs, CrsConfig);
        section!("sigma", sigma, SigmaConfig);
        section!("mounting", mounting, MountingConfig);
        section!("iso", iso, IsoConfig);
        section!("dg", dg, DgConfig);
        section!("frames", frames, FramesConfig);
        section!("features", features, FeatureConfig);
        section!("pairs", pairs, PairConfig);
        section!("matching", matching, MatchConfig);
        section!("tracks", tracks, TrackConfig);
        match table.get("camera") {
            Some(toml::Value::Array(entries)) => {
                for (i, v) in entries.iter().enumerate() {
                    match RigCameraConfig::deserialize(v.clone()) {
                        Ok(c) => cfg.rig.push(c),
                        Err(e) => violations.push(Violation {
                            key: format!("camera[{i}]"),
                            message: e.to_string().trim().replace('\n', " "),
                        }),
                    }
                }
            }
            Some(v) => match Camera::deserialize(v.clone()) {
                Ok(c) => cfg.camera = Some(c),
                Err(e) if !e.to_string().contains("unknown field") => violations
                    .push(Violation { key: "camera".into(), message: e.to_string().trim().replace('\n', " ") }),
                Err(_) => {}
            },
            None => {}
        }
        violations.extend(cfg.validate());
        if violations.is_empty() {
            Ok(cfg)
        } else {
            Err(ConfigError::Invalid { path: path.to_path_buf(), violations })
        }
    }

    pub fn load(path: &Path) -> Result<LoadedConfig, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: path.to_path_buf(), source })?;
        let config = Config::parse(&text, path)?;
        let base_dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let base_dir = if base_dir.as_os_str().is_empty() { PathBuf::from(".") } else { base_dir };
        Ok(LoadedConfig { config, path: path.to_path_buf(), base_dir })
    }

    /// Range and consistency rules.
    pub fn validate(&self) -> Vec<Violation> {
        let mut v = Vec::new();
        let mut bad = |key: &str, message: String| v.push(Violation { key: key.into(), message });
        let positive = |x: f64| x.is_finite() && x > 0.0;
        let mut names = std::collections::HashSet::new();
        for (i, r) in self.rig.iter().enumerate() {
            if r.name.trim().is_empty() || !names.insert(r.name.as_str()) {
                bad(
                    &format!("camera[{i}].name"),
                    format!("each [[camera]] needs its own non-empty name, found `{}`", r.name),
                );
            }
            let c = &r.iop;
            if c.width_px == 0 || c.height_px == 0 || !positive(c.pixel_size_mm) || !positive(c.focal_mm) {
                bad(&format!("camera[{i}].iop"), "frame size, pixel size and focal length must be > 0".into());
            }
            let finite = r.lever_arm_m.iter().chain(&r.boresight_deg).all(|v| v.is_finite());
            let sig_ok = r.lever_arm_sigma_m.iter().chain(&r.boresight_sigma_arcsec).flatten().all(|v| positive(*v));
            if !finite || !sig_ok {
                bad(&format!("camera[{i}]"), "mounting values must be finite and σ > 0".into());
            }
        }
        if let Some(c) = &self.camera {
            if c.width_px == 0 || c.height_px == 0 {
                bad("camera.width_px", format!("frame size must be positive, found {}×{}", c.width_px, c.height_px));
            }
            for (k, x) in [("camera.pixel_size_mm", c.pixel_size_mm), ("camera.focal_mm", c.focal_mm)] {
                if !positive(x) {
                    bad(k, format!("must be > 0, found {x}"));
                }
            }
            for (k, x) in [
                ("camera.xp_mm", c.xp_mm),
                ("camera.yp_mm", c.yp_mm),
                ("camera.k1", c.k1),
                ("camera.k2", c.k2),
                ("camera.k3", c.k3),
                ("camera.p1", c.p1),
                ("camera.p2", c.p2),
            ] {
                if !x.is_finite() {
                    bad(k, format!("must be finite, found {x}"));
                }
            }
        }
        if !self.input.gcp_sigma_m.iter().all(|s| positive(*s)) {
            bad("input.gcp_sigma_m", format!("every σ must be > 0, found {:?}", self.input.gcp_sigma_m));
        }
        if self.input.gcp_list.is_none() && !self.input.gcp_check_points.is_empty() {
            bad("input.gcp_check_points", "names points of a gcp_list, but [input] gcp_list is not set".into());
        }
        for (k, x) in [("sigma.image_px", self.sigma.image_px), ("sigma.pos_position_m", self.sigma.pos_position_m)]
            .into_iter()
            .chain(self.sigma.pos_attitude_arcsec.values().map(|v| ("sigma.pos_attitude_arcsec", v)))
        {
            if !positive(x) {
                bad(k, format!("a standard deviation must be > 0, found {x}"));
            }
        }
        for (k, v) in [("crs.pos", &self.crs.pos), ("crs.control", &self.crs.control), ("crs.output", &self.crs.output)]
        {
            if let Some(d) = v {
                if let Err(e) = crate::crs::Crs::parse(d) {
                    bad(k, e);
                }
            }
        }
        let local_pos = self.crs.pos.is_none()
            && self.pos_format.position == crate::io::pos::PositionKind::Xyz
            && !self.input.pos_from_exif();
        if self.crs.geoid.is_none()
            && (!self.crs.pos_heights.is_ellipsoidal() || !self.crs.control_heights().is_ellipsoidal())
        {
            bad("crs.geoid", "heights above the geoid ([crs] pos_heights or control_heights = \"geoid\") need a geoid grid: set [crs] geoid = \"<file>.gtx\"".into());
        }
        if self.input.pos_from_exif() && !self.crs.pos_heights.is_ellipsoidal() {
            bad("crs.pos_heights", "the frames' EXIF/XMP heights do not go through the geoid yet: leave pos_heights ellipsoidal (control_heights may be \"geoid\")".into());
        }
        if local_pos && !self.crs.pos_heights.is_ellipsoidal() {
            bad("crs.pos_heights", "local POS x, y, z have no geoid: give the POS in a CRS".into());
        }
        for (k, v) in [("crs.control", &self.crs.control), ("crs.output", &self.crs.output)] {
            if v.is_some() && local_pos {
                bad(k, "the block's frame comes from the POS, whose x, y, z are local (no [crs] pos): this CRS needs geodetic POS positions (pos_format.position = \"lat_lon_h\", [crs] pos, or pos = \"exif\")".into());
            }
        }
        if let Some(s) = self.mounting.lever_arm_sigma_m {
            if !s.iter().all(|x| positive(*x)) {
                bad(
                    "mounting.lever_arm_sigma_m",
                    format!("σ must be > 0, found {s:?} (leave the key out for a free lever arm)"),
                );
            }
        }
        if let Some(s) = self.mounting.boresight_sigma_arcsec {
            if !s.iter().all(|x| positive(*x)) {
                bad(
                    "mounting.boresight_sigma_arcsec",
                    format!("σ must be > 0, found {s:?} (leave the key out for a free boresight)"),
                );
            }
        }
        if !self.mounting.lever_arm_m.iter().chain(self.mounting.boresight_deg.iter()).all(|x| x.is_finite()) {
            bad("mounting", "initial mounting parameters must be finite".into());
        }
        if self.iso.methods.is_empty() {
            bad("iso.methods", "list at least one of \"method1\", \"method2\", \"two_step\"".into());
        }
        let mut seen = BTreeSet::new();
        for m in &self.iso.methods {
            if !seen.insert(m.key()) {
                bad("iso.methods", format!("`{}` is listed twice", m.key()));
            }
        }
        let mut seen = BTreeSet::new();
        for p in &self.iso.estimate_iop {
            if !IOP_NAMES.contains(&p.as_str()) {
                bad("iso.estimate_iop", format!("unknown IOP `{p}`: expected some of {}", IOP_NAMES.join(", ")));
            } else if !seen.insert(p.clone()) {
                bad("iso.estimate_iop", format!("`{p}` is listed twice"));
            }
        }
        if self.iso.max_iterations == 0 {
            bad("iso.max_iterations", "must be ≥ 1, found 0".into());
        }
        if !(self.iso.huber_sigma >= 0.0 && self.iso.huber_sigma.is_finite()) {
            bad("iso.huber_sigma", format!("must be ≥ 0 (0 = off), found {}", self.iso.huber_sigma));
        }
        if !(self.iso.snooping_critical >= 0.0 && self.iso.snooping_critical.is_finite()) {
            bad("iso.snooping_critical", format!("must be ≥ 0 (0 = off), found {}", self.iso.snooping_critical));
        }
        if self.dg.min_rays < 2 {
            bad("dg.min_rays", format!("an intersection needs at least 2 rays, found {}", self.dg.min_rays));
        }
        if self.input.workspace.trim().is_empty() {
            bad("input.workspace", "must name a folder".into());
        }
        if let Err(e) = self.features.validate() {
            bad("features", e.to_string());
        }
        if let Err(e) = self.matching.validate() {
            bad("matching", e.to_string());
        }
        if !(self.pairs.min_overlap > 0.0 && self.pairs.min_overlap < 1.0) {
            bad("pairs.min_overlap", format!("must be in (0, 1), found {}", self.pairs.min_overlap));
        }
        if self.tracks.min_track_length < 2 {
            bad(
                "tracks.min_track_length",
                format!("a track needs at least 2 images, found {}", self.tracks.min_track_length),
            );
        }
        if let Some(s) = self.tracks.sigma_px {
            if !positive(s) {
                bad("tracks.sigma_px", format!("a standard deviation must be > 0, found {s}"));
            }
        }
        let [lo, hi] = self.frames.height_range_m;
        if !(lo.is_finite() && hi.is_finite() && lo <= 0.0 && hi >= 0.0 && hi > lo) {
            bad("frames.height_range_m", format!("expected [below ≤ 0, above ≥ 0], found [{lo}, {hi}]"));
        }
        if self.frames.name_patterns.is_empty()
            || self.frames.name_patterns.iter().any(|p| !p.contains("{stem}") && !p.contains("{name}"))
        {
            bad(
                "frames.name_patterns",
                format!("each pattern needs {{stem}} or {{name}}, found {:?}", self.frames.name_patterns),
            );
        }
        for k in self.pos_format.columns.keys() {
            if !POS_COLUMNS.contains(&k.as_str()) && !["sx", "sy", "sz"].contains(&k.as_str()) {
                bad(
                    &format!("pos_format.columns.{k}"),
                    format!("unknown POS column; expected one of {}", POS_COLUMNS.join(", ")),
                );
            }
        }
        v
    }

    /// IOP estimation flags in the order of [`IOP_NAMES`].
    pub fn estimate_iop_flags(&self) -> [bool; 8] {
        let mut f = [false; 8];
        for (i, n) in IOP_NAMES.iter().enumerate() {
            f[i] = self.iso.estimate_iop.iter().any(|p| p == n);
        }
        f
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_file_equals_built_in_defaults() {
        let c = Config::parse(SHIPPED_PIPELINE_TOML, Path::new("pipeline.toml")).unwrap();
        assert_eq!(c, Config::default());
    }

    #[test]
    fn a_section_with_some_keys_takes_the_defaults_of_the_others() {
        // The case that failed: [pos_format] without angle_unit.
        let c = Config::parse("[pos_format]\nposition = \"lat_lon_h\"\n", Path::new("p.toml")).unwrap();
        assert_eq!(c.pos_format.position, crate::io::pos::PositionKind::LatLonH);
        assert_eq!(c.pos_format.angle_unit, crate::io::pos::AngleUnit::Deg);
        let c = Config::parse("[pos_format.columns]\nimage = \"photo\"\n", Path::new("p.toml")).unwrap();
        assert_eq!(c.pos_format.columns.get("image").map(String::as_str), Some("photo"));
        assert_eq!(c.pos_format.attitude, PosFormat::default().attitude);
        // Every key of every section alone (at its default value) gives the defaults.
        let defaults = toml::Value::try_from(Config::default()).unwrap();
        let mut tried = 0;
        for (section, table) in defaults.as_table().unwrap() {
            let toml::Value::Table(table) = table else { continue };
            for (key, value) in table {
                let mut one = toml::map::Map::new();
                one.insert(key.clone(), value.clone());
                let mut doc = toml::map::Map::new();
                doc.insert(section.clone(), toml::Value::Table(one));
                let text = toml::to_string(&toml::Value::Table(doc)).unwrap();
                let c =
                    Config::parse(&text, Path::new("p.toml")).unwrap_or_else(|e| panic!("{section}.{key} alone: {e}"));
                assert_eq!(c, Config::default(), "{section}.{key} alone");
                tried += 1;
            }
        }
        assert!(tried >= 40, "{tried}");
        // [camera] has no defaults for its size and focal length: those stay required.
        let e = Config::parse("[camera]\nwidth_px = 10\n", Path::new("p.toml")).err().unwrap().to_string();
        assert!(e.contains("camera") && e.contains("height_px"), "{e}");
    }

    #[test]
    fn crs_per_angle_sigma_and_statistics_keys() {
        let c = Config::parse(
            "[pos_format]\nposition = \"lat_lon_h\"\nattitude_frame = \"local_level\"\n[crs]\ncontrol = \"EPSG:4979\"\n[sigma]\npos_attitude_arcsec = [5.0, 5.0, 20.0]\n[iso]\nvariance_components = true\noutlier_test = \"pope\"\n",
            Path::new("p.toml"),
        )
        .unwrap();
        assert_eq!(c.sigma.pos_attitude_arcsec, AttitudeSigma::PerAngle([5.0, 5.0, 20.0]));
        assert_eq!(c.crs.control(), Some("EPSG:4979"));
        assert_eq!(c.crs.output(), None);
        assert!(c.iso.variance_components);
        // Written back only where they differ from the defaults.
        assert!(!toml::to_string(&Config::default()).unwrap().contains("variance_components"));
        let e = Config::parse(
            "[crs]\noutput = \"WGS84\"\n[sigma]\npos_attitude_arcsec = [5.0, -1.0, 2.0]\n",
            Path::new("p.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("crs.output: the block's frame comes from the POS"), "{e}");
        assert!(e.contains("sigma.pos_attitude_arcsec: a standard deviation must be > 0, found -1"), "{e}");
        #[cfg(feature = "proj")]
        {
            let e = Config::parse("[crs]\npos = \"EPSG:999999\"\n", Path::new("p.toml")).unwrap_err().to_string();
            assert!(e.contains("crs.pos: PROJ does not know the CRS `EPSG:999999`"), "{e}");
        }
    }

    #[test]
    fn empty_file_gives_defaults() {
        assert_eq!(Config::parse("", Path::new("p.toml")).unwrap(), Config::default());
    }

    #[test]
    fn all_violations_are_reported_at_once() {
        let text = r#"
[input]
pos = "p.csv"
extra = 1
[sigma]
image_px = -1
pos_position_m = 0
[iso]
methods = []
estimate_iop = ["c", "q"]
[camera]
width_px = 10
height_px = 10
pixel_size_mm = 0.01
focal_mm = 0
[nonsense]
a = 1
"#;
        let e = Config::parse(text, Path::new("p.toml")).err().unwrap();
        let ConfigError::Invalid { violations, .. } = &e else { panic!("{e}") };
        let keys: Vec<&str> = violations.iter().map(|v| v.key.as_str()).collect();
        for k in [
            "input.extra",
            "nonsense",
            "sigma.image_px",
            "sigma.pos_position_m",
            "iso.methods",
            "iso.estimate_iop",
            "camera.focal_mm",
        ] {
            assert!(keys.contains(&k), "missing {k} in {keys:?}");
        }
        let msg = e.to_string();
        assert!(msg.contains("sigma.image_px: a standard deviation must be > 0, found -1"), "{msg}");
        assert!(msg.contains("unknown IOP `q`"), "{msg}");
    }

    #[test]
    fn type_errors_name_the_section_and_value() {
        let e = Config::parse("[sigma]\nimage_px = \"half\"\n[dg]\nmin_rays = 1\n", Path::new("p.toml")).err().unwrap();
        let msg = e.to_string();
        assert!(msg.contains("sigma:") && msg.contains("half"), "{msg}");
        assert!(msg.contains("dg.min_rays"), "{msg}");
        let e = Config::parse("[iso]\nmethods = [\"method3\"]\n", Path::new("p.toml")).err().unwrap();
        assert!(e.to_string().contains("method3"), "{e}");
        assert!(matches!(Config::parse("[sigma\n", Path::new("p.toml")), Err(ConfigError::Syntax { .. })));
    }

    #[test]
    fn paths_resolve_relative_to_the_config_file() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("sub/pipeline.toml");
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(&p, "[input]\npos = \"data/pos.csv\"\nworkspace = \"/abs/work\"\n").unwrap();
        let l = Config::load(&p).unwrap();
        assert_eq!(l.resolve(&l.config.input.pos), d.path().join("sub/data/pos.csv"));
        assert_eq!(l.workspace(), PathBuf::from("/abs/work"));
    }

    #[test]
    fn iop_flags_follow_names() {
        let mut c = Config::default();
        c.iso.estimate_iop = vec!["c".into(), "k1".into()];
        assert_eq!(c.estimate_iop_flags(), [true, false, false, true, false, false, false, false]);
    }
}
