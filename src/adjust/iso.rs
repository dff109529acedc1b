//! The ISO driver: initial values by direct georeferencing, a determinability check before
//! iterating, Levenberg–Marquardt with an optional Huber loss, Baarda data snooping on the image
//! observations, and the full statistics of the result.

use std::collections::HashSet;
use std::time::Instant;

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::lsq::{
    CgMatrix, Forcing, IterationSummary, LinearSolver, Linearization, Ordering, Params, PhaseTimes, Problem,
    SolveError, Solver, SolverOptions,
};
use super::model::{IsoProblem, Method, ModelOptions, ResidualKind};
use super::vce::{self, GroupSums, ObsGroup};
use crate::block::Block;
use crate::dg;
use crate::geometry::{opk_from_rotation, wrap_two_pi, Vec3, ARCSEC_PER_RAD, IOP_NAMES};
use crate::warnings::{Warning, WarningKind};
use std::collections::BTreeMap;

#[derive(Clone, Debug)]
pub struct IsoOptions {
    pub model: ModelOptions,
    pub max_iterations: usize,
    /// Huber threshold (in σ) for the first solve; `None` = plain least squares throughout.
    pub huber_sigma: Option<f64>,
    /// Critical value of Baarda's w-test for rejecting image observations; `None` = off.
    pub snooping_critical: Option<f64>,
    pub max_snooping_rounds: usize,
    /// Dense covariance of the reduced parameters is computed up to this dimension; above it
    /// only the mounting/IOP blocks and check points are recovered, and (with
    /// `selected_inverse`) the entries of the reduced covariance in its Cholesky factor's
    /// pattern.
    pub dense_covariance_max_dim: usize,
    /// Above `dense_covariance_max_dim`, compute the selected inverse of the reduced system, so
    /// that redundancy numbers, the outlier test and the reliability are exact at any block
    /// size; off, the image redundancy numbers use the point block alone and the variance
    /// components stochastic traces.
    pub selected_inverse: bool,
    /// Tie points whose rays meet at less than this angle (deg) are left out.
    pub min_intersection_deg: f64,
    /// Scale covariances with the a-priori σ0 = 1 instead of σ̂0 (planning on noise-free data).
    pub apriori_sigma0: bool,
    /// Ground heights (m, ground frame z) a tie point may have; a point intersected outside
    /// is a wrong match and is left out before adjusting. `None`: no limit.
    pub height_range_m: Option<[f64; 2]>,
    /// Robust rounds: with `huber_sigma`, every round solves with the Huber loss and removes
    /// the image observations whose normalised residual exceeds the critical value times the
    /// robust scale of all of them, until a round removes none (or this many rounds ran).
    pub max_robust_rounds: usize,
    /// Estimate the variance of each observation group before testing for outliers
    /// ([`super::vce`]); the outlier test is then Pope's τ with the groups' a-posteriori σ.
    pub variance_components: bool,
    /// The outlier test of the image observations (`variance_components` implies Pope).
    pub outlier_test: OutlierTest,
    /// Return the joint covariance of the image unknowns (dense size only).
    pub keep_eop_covariance: bool,
    /// How each iteration solves the reduced camera system (the covariances after the solve
    /// always come from the direct factorisation).
    pub linear_solver: LinearSolver,
    /// The iterative solver's forcing rule.
    pub forcing: Forcing,
    /// The precision of the iterative solver's copy of the reduced system.
    pub cg_matrix: CgMatrix,
    /// The direct solver's fill-reducing ordering.
    pub ordering: Ordering,
    pub verbose: bool,
    /// Told of every solver iteration (the stage's progress bar); none by default.
    pub progress: IterationProgress,
}

/// A callback told of each solver iteration of a run: the round (0 first; data snooping and
/// robust rounds re-solve) and the iteration's summary.
#[derive(Clone, Default)]
pub struct IterationProgress(Option<std::sync::Arc<IterationCallback>>);

/// What [`IterationProgress`] calls: the round and the iteration's summary.
pub type IterationCallback = dyn Fn(usize, &super::lsq::IterationSummary) + Send + Sync;

impl IterationProgress {
    pub fn new(f: impl Fn(usize, &super::lsq::IterationSummary) + Send + Sync + 'static) -> Self {
        Self(Some(std::sync::Arc::new(f)))
    }
    fn tell(&self, round: usize, s: &super::lsq::IterationSummary) {
        if let Some(f) = &self.0 {
            f(round, s);
        }
    }
}

impl std::fmt::Debug for IterationProgress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() { "IterationProgress(set)" } else { "IterationProgress(none)" })
    }
}

/// How normalised residuals are tested for outliers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutlierTest {
    /// Baarda's w-test: residuals in units of the a-priori σ, normal critical value.
    #[default]
    Baarda,
    /// Pope's τ-test: residuals in units of the a-posteriori σ (σ̂0, or each group's σ̂ after
    /// variance component estimation), critical value of the τ distribution.
    Pope,
}

impl OutlierTest {
    pub fn is_baarda(&self) -> bool {
        *self == OutlierTest::Baarda
    }
}

impl IsoOptions {
    pub fn new(model: ModelOptions) -> Self {
        Self {
            model,
            max_iterations: DEFAULT_MAX_ITERATIONS,
            huber_sigma: Some(DEFAULT_HUBER_SIGMA),
            snooping_critical: Some(DEFAULT_SNOOPING_CRITICAL),
            max_snooping_rounds: DEFAULT_MAX_SNOOPING_ROUNDS,
            dense_covariance_max_dim: 2500,
            selected_inverse: true,
            min_intersection_deg: 2.0,
            apriori_sigma0: false,
            height_range_m: None,
            max_robust_rounds: 10,
            variance_components: false,
            outlier_test: OutlierTest::Baarda,
            keep_eop_covariance: false,
            linear_solver: LinearSolver::Direct,
            forcing: Forcing::Tightening,
            cg_matrix: CgMatrix::default(),
            ordering: Ordering::Amd,
            verbose: false,
            progress: IterationProgress::default(),
        }
    }
}

/// Defaults of the adjustment, the one source of them (`config::IsoConfig::default` and
/// `pipeline.toml` take theirs from here).
pub const DEFAULT_MAX_ITERATIONS: usize = 50;
/// Huber threshold of the first, robust solve (σ).
pub const DEFAULT_HUBER_SIGMA: f64 = 3.0;
/// Critical value of Baarda's w-test (α = 0.001, two-sided).
pub const DEFAULT_SNOOPING_CRITICAL: f64 = 3.29;
pub const DEFAULT_MAX_SNOOPING_ROUNDS: usize = 10;

#[derive(Debug, thiserror::Error)]
pub enum IsoError {
    #[error("the adjustment is not determined:\n{}", .0.join("\n"))]
    NotDetermined(Vec<String>),
    #[error("point `{0}` is not determined: it is seen in fewer than 2 images and not controlled")]
    PointNotDetermined(String),
    #[error("the adjustment diverged: {0}")]
    Diverged(String),
    #[error("the block has no image observations")]
    Empty,
    /// A failure after iterations had started: the last accepted (finite, lowest-cost) state
    /// comes with it so that it can be saved.
    #[error("{error}")]
    AfterIterations { error: Box<IsoError>, last_good: Box<LastGood> },
    #[error("the adjustment has no redundancy ({observations} observations for {unknowns} unknowns): add tie points or control")]
    NoRedundancy { observations: usize, unknowns: usize },
}

/// The last accepted state of a failed adjustment.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LastGood {
    pub method: Method,
    pub round: usize,
    pub iterations: usize,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    /// Image, perspective centre (m), ω φ κ (deg).
    pub images: Vec<(String, [f64; 3], [f64; 3])>,
}

fn last_good(prob: &IsoProblem, x: &Params, round: usize, iterations: usize) -> LastGood {
    let la = prob.lever_arm(0, x);
    let bs = prob.boresight(0, x);
    let images = prob
        .image_block
        .iter()
        .enumerate()
        .filter_map(|(i, b)| {
            b.as_ref()?;
            let (c, r) = prob.camera_pose(i, x);
            let a = opk_from_rotation(&r);
            Some((
                prob.block.images[i].name.clone(),
                [c[0], c[1], c[2]],
                [a[0].to_degrees(), a[1].to_degrees(), a[2].to_degrees()],
            ))
        })
        .collect();
    LastGood {
        method: prob.opts.method,
        round,
        iterations,
        lever_arm_m: [la[0], la[1], la[2]],
        boresight_deg: [bs[0].to_degrees(), bs[1].to_degrees(), wrap_two_pi(bs[2]).to_degrees()],
        images,
    }
}

impl IsoError {
    /// The error itself, without the last-good-state wrapper.
    pub fn into_root(self) -> IsoError {
        match self {
            IsoError::AfterIterations { error, .. } => error.into_root(),
            e => e,
        }
    }

    /// The last good state, when the failure came after iterating.
    pub fn last_good(&self) -> Option<&LastGood> {
        match self {
            IsoError::AfterIterations { last_good, .. } => Some(last_good),
            _ => None,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Rejected {
    pub image: String,
    pub point: String,
    pub residual_px: [f64; 2],
    /// Baarda's normalised residual (the larger of x and y).
    pub w: f64,
    pub round: usize,
    /// The test that removed it.
    pub test: RejectionTest,
    pub reason: String,
}

/// The test that rejected an observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectionTest {
    /// Beyond the critical value times the robust scale (Huber rounds).
    Robust,
    /// Baarda's w-test (a-priori σ).
    WTest,
    /// Pope's τ-test (a-posteriori σ).
    TauTest,
}

impl RejectionTest {
    pub fn key(self) -> &'static str {
        match self {
            RejectionTest::Robust => "robust",
            RejectionTest::WTest => "w_test",
            RejectionTest::TauTest => "tau_test",
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ImageResult {
    pub image: String,
    /// Perspective centre (m) and ω, φ, κ (deg) of `R_c^G`.
    pub center_m: [f64; 3],
    pub opk_deg: [f64; 3],
    /// σ of the image unknowns: EOP (Method 1) or POS (Method 2); m and arcsec.
    pub sigma_position_m: Option<[f64; 3]>,
    pub sigma_attitude_arcsec: Option<[f64; 3]>,
    /// Adjusted POS position (m) and attitude ω, φ, κ of `R_b^G` (deg).
    pub pos_m: [f64; 3],
    pub pos_opk_deg: [f64; 3],
}

impl ImageResult {
    /// The adjusted exterior orientation as a pose.
    pub fn pose(&self) -> crate::geometry::CameraPose {
        crate::geometry::CameraPose {
            center_m: Vec3::from(self.center_m),
            cam_to_ground: crate::geometry::rotation_opk(&Vec3::from(self.opk_deg.map(f64::to_radians))),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PointResult {
    pub point: String,
    pub role: String,
    pub position_m: [f64; 3],
    pub sigma_m: Option<[f64; 3]>,
    pub rays: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GroupStats {
    pub group: String,
    pub count: usize,
    /// RMS of the residuals per component, in the group's unit.
    pub rms: Vec<f64>,
    pub unit: String,
    /// Sum of the redundancy numbers of the group (when computed).
    pub redundancy: Option<f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Correlation {
    pub a: String,
    pub b: String,
    pub r: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct IsoResult {
    pub method: Method,
    pub sigma0: f64,
    /// σ̂0 in mm of image space (σ̂0 × a-priori image σ), as in the paper's Table 1.
    pub sigma0_mm: f64,
    pub dof: usize,
    pub observations: usize,
    pub unknowns: usize,
    pub chi2: f64,
    pub chi2_lower: f64,
    pub chi2_upper: f64,
    pub chi2_pass: bool,
    pub lever_arm_m: [f64; 3],
    pub lever_arm_sigma_m: Option<[f64; 3]>,
    pub boresight_deg: [f64; 3],
    pub boresight_sigma_arcsec: Option<[f64; 3]>,
    pub iop: Vec<(String, f64, Option<f64>)>,
    /// A rig's cameras, the reference first (whose values the keys above repeat); empty for a
    /// single camera.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<CameraCalibration>,
    /// Each other camera of a rig relative to the reference camera, with σ.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub relative_orientation: Vec<RelativeOrientation>,
    /// With `[iso] gnss_shift`: the GNSS shift (and drift) of the flight or of each strip.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gnss_shifts: Vec<GnssShiftEstimate>,
    /// With `[iso] event_time_offset`: the camera event time offset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub event_time_offset: Option<EventTimeOffset>,
    /// Names and correlation matrix of mounting parameters and IOP.
    pub calibration_names: Vec<String>,
    pub calibration_correlation: Vec<Vec<f64>>,
    pub mean_abs_correlation: Option<f64>,
    pub largest_correlations: Vec<Correlation>,
    pub images: Vec<ImageResult>,
    pub points: Vec<PointResult>,
    pub groups: Vec<GroupStats>,
    pub rejected: Vec<Rejected>,
    pub warnings: Vec<Warning>,
    /// Why this run's estimates are suspect (σ̂0 far above 1, many observations rejected);
    /// empty for a run that passed. The report shows them next to the run.
    #[serde(default)]
    pub quality_flags: Vec<String>,
    pub iterations: usize,
    pub termination: String,
    pub solve_ms: f64,
    /// Above the dense size: the time the selected inversion of the reduced system took in the
    /// last round (ms, part of `solve_ms`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selected_inverse_ms: Option<f64>,
    pub ms_per_iteration: f64,
    /// Mean time per iteration of each phase of the solver, over all rounds.
    #[serde(default)]
    pub solver_phases: PhaseTimes,
    /// The outlier test that ran on the image observations.
    #[serde(default)]
    pub outlier_test: OutlierTest,
    /// Per observation group, with `[iso] variance_components`: the factor its a-priori σ were
    /// multiplied by, and its redundancy; empty otherwise.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub variance_components: Vec<super::vce::VarianceComponent>,
    /// Internal and external reliability (with the dense or the selected covariance; `None`
    /// with `selected_inverse` off above the dense size).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reliability: Option<Reliability>,
    /// With [`IsoOptions::keep_eop_covariance`] and the dense covariance: the joint covariance
    /// of the image unknowns (not written).
    #[serde(skip)]
    pub eop_covariance: Option<EopCovariance>,
}

/// A GNSS position shift `s` (m) and drift `d` (m/s) of one strip (or `flight`), with σ: the
/// POS reads `X + s + d·(t − t̄)`, `t̄` the strip's mean time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GnssShiftEstimate {
    pub strip: String,
    pub shift_m: [f64; 3],
    pub shift_sigma_m: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift_m_per_s: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift_sigma_m_per_s: Option<[f64; 3]>,
}

/// The camera event time offset Δt (s): each frame was exposed Δt after its POS record's
/// time (the POS misses `v·Δt`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EventTimeOffset {
    pub value_s: f64,
    pub sigma_s: f64,
}

/// One camera's calibration: mounting (lever arm m, boresight ω φ κ of `R_c^b` deg) and IOP,
/// with σ (m, arcsec, IOP units) where estimated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraCalibration {
    pub camera: String,
    pub lever_arm_m: [f64; 3],
    pub lever_arm_sigma_m: Option<[f64; 3]>,
    pub boresight_deg: [f64; 3],
    pub boresight_sigma_arcsec: Option<[f64; 3]>,
    pub iop: Vec<(String, f64, Option<f64>)>,
}

/// Camera `camera` of a rig relative to camera `reference`: `R = B_refᵀ·B_cam` (the camera's
/// axes in the reference camera's frame) as ω, φ, κ, and the camera's perspective centre in
/// the reference camera's frame, `P_ref − R·P_cam` (m), with σ propagated from the joint
/// covariance of the two mountings (`None` when both are fixed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RelativeOrientation {
    pub camera: String,
    pub reference: String,
    pub rotation_deg: [f64; 3],
    pub rotation_sigma_arcsec: Option<[f64; 3]>,
    pub offset_m: [f64; 3],
    pub offset_sigma_m: Option<[f64; 3]>,
}

/// The joint covariance of the image unknowns `[X, Y, Z (m), ω, φ, κ (rad)]` of `images`, in
/// that order, scaled by σ̂0².
#[derive(Clone, Debug)]
pub struct EopCovariance {
    pub images: Vec<String>,
    pub cov: DMatrix<f64>,
}

/// Non-centrality of the outlier test: α0 = 0.1 % two-sided, power β = 80 %.
pub const RELIABILITY_DELTA0: f64 = 4.13;

/// Reliability of the adjustment (`result.json` `reliability`): how large a single gross error
/// must be to be found, and what one just below that does to the mounting.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Reliability {
    /// The test's non-centrality δ0 (4.13: α0 = 0.1 %, β = 80 %).
    pub delta0: f64,
    pub groups: Vec<GroupReliability>,
    /// Per mounting parameter, the largest shift one undetected POS error of MDB size causes.
    pub mounting_effect: Vec<MountingEffect>,
    /// Per mounting parameter, the largest shift one undetected image observation error of
    /// MDB size (in one image coordinate) causes; `observation` names the image, the point and
    /// the coordinate (`x` or `y`).
    #[serde(default)]
    pub image_mounting_effect: Vec<MountingEffect>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GroupReliability {
    pub group: String,
    pub unit: String,
    /// Minimal detectable bias `δ0·σ/√r` of the group's scalar observations: median, largest.
    pub mdb_median: f64,
    pub mdb_max: f64,
    /// Scalar observations with a redundancy number below 0.1: hardly checked by the others.
    pub poorly_controlled: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MountingEffect {
    pub parameter: String,
    /// The shift (m for the lever arm, arcsec for the boresight) and its ratio to the
    /// parameter's σ.
    pub shift: f64,
    pub shift_over_sigma: f64,
    /// The observation: `image` and component (POS), or `image`, point and coordinate.
    pub observation: String,
    /// That observation's minimal detectable bias, in its group's unit (m, arcsec, px).
    #[serde(default)]
    pub mdb: f64,
}

/// σ̂0 above which a run is flagged as suspect: 1.5 is far outside the χ² band of any block
/// with more than a few dozen degrees of freedom.
pub const SIGMA0_SUSPECT: f64 = 1.5;

/// Share of image observations rejected as blunders above which a run is flagged.
pub const REJECTED_SUSPECT: f64 = 0.1;

/// Quantile of χ²(dof) by the Wilson–Hilferty approximation (relative error < 1e-3 for
/// dof ≥ 10, far below that for the thousands of degrees of freedom of a block).
pub fn chi2_quantile(dof: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * dof);
    dof * (1.0 - a + z * a.sqrt()).powi(3)
}

/// Runs ISO on a block.
pub fn run_iso(block: &Block, opts: &IsoOptions) -> Result<IsoResult, IsoError> {
    if block.observations.is_empty() {
        return Err(IsoError::Empty);
    }
    let t0 = Instant::now();
    let mut warnings = Vec::new();
    // Initial points by DG with the initial mounting parameters; points whose start is
    // degenerate are left out before any check (they would only make the normal matrix
    // singular or pull the first iterations astray).
    let mountings: Vec<dg::Mounting> = (0..block.cameras.len())
        .map(|c| (opts.model.mount(c).lever_arm_m, opts.model.mount(c).boresight_rad))
        .collect();
    let poses = dg::poses_from_pos(block, &mountings);
    let dgp = dg::intersect_all(block, &block.cameras, &poses);
    let screen = screen_start_points(block, &poses, &dgp, opts);
    warnings.extend(screen.warnings());
    let mut initial = screen.initial;
    let mut work = if screen.keep.iter().all(|k| *k) { block.clone() } else { filter_points(block, &screen.keep) };
    let mut rejected: Vec<Rejected> = Vec::new();
    let mut x: Option<Params> = None;
    let mut round = 0;
    let mut total_iters = 0;
    let mut iter_ms = Vec::new();
    let mut termination;
    // Robust phase first (Huber, batch removal by the robust scale), then plain least squares
    // with Baarda's data snooping.
    let mut robust = opts.huber_sigma.is_some();
    let mut robust_rounds = 0;
    let mut snooping_rounds = 0;
    let mut robust_scale = 1.0f64;
    // Variance components: the σ multipliers so far, the last estimate, and the steps taken.
    let mut vce_totals: BTreeMap<ObsGroup, f64> = BTreeMap::new();
    let mut vce_last: Option<(BTreeMap<ObsGroup, GroupSums>, bool)> = None;
    let mut vce_steps = 0;
    let pope = opts.variance_components || opts.outlier_test == OutlierTest::Pope;
    loop {
        let prob = IsoProblem::new(&work, opts.model.clone());
        let mut solver = Solver::with_ordering(&prob, opts.ordering).map_err(|e| map_solve_error(&prob, e))?;
        let mut xx = match &x {
            None => prob.initial_params(&initial),
            Some(prev) => carry_params(&prob, prev, &initial),
        };
        if round == 0 {
            let n_obs: usize = prob.residual_blocks().iter().map(|r| r.dim).sum();
            let n_unk: usize = prob.param_dims().iter().sum();
            if n_obs <= n_unk {
                return Err(IsoError::NoRedundancy { observations: n_obs, unknowns: n_unk });
            }
            // Ok with messages: parameters the check could not judge (numerical breakdown).
            let unchecked = check_determinability(&prob, &mut solver, &xx, opts.dense_covariance_max_dim)?;
            warnings.extend(unchecked.into_iter().map(|m| Warning::new(WarningKind::DeterminabilityUnchecked, m)));
        }
        // The Huber threshold follows the robust scale of the residuals, so that a too small
        // a-priori σ does not turn the robust loss into an L1 fit of everything.
        let huber = if robust { opts.huber_sigma.map(|h| h * robust_scale.max(1.0)) } else { None };
        let mut sopts = SolverOptions {
            max_iterations: opts.max_iterations,
            huber,
            verbose: opts.verbose,
            linear_solver: opts.linear_solver,
            forcing: opts.forcing,
            cg_matrix: opts.cg_matrix,
            ..Default::default()
        };
        if huber.is_some() {
            // A robust pass only has to make the blunders stand out; under Huber the points of
            // blunders slide along their rays for many iterations at a relative cost change of
            // 2e-5 per iteration (measured), which the plain pass that follows finishes in a few.
            sopts.function_tolerance = 1e-4;
        }
        // On failure the solver leaves `xx` at its last accepted (finite, lowest-cost) iterate.
        let summary = match solver.solve_observed(&mut xx, &sopts, &|s| opts.progress.tell(round, s)) {
            Ok(s) => s,
            Err(e) => {
                return Err(IsoError::AfterIterations {
                    error: Box::new(map_solve_error(&prob, e)),
                    last_good: Box::new(last_good(&prob, &xx, round, total_iters)),
                })
            }
        };
        total_iters += summary.iterations.len();
        iter_ms.extend(summary.iterations.iter().cloned());
        termination = summary.termination.clone();
        if !summary.final_cost.is_finite() {
            return Err(IsoError::Diverged("non-finite cost".into()));
        }
        if !summary.converged {
            warnings.push(Warning::new(
                WarningKind::Termination,
                format!("{} (round {round}): {}", prob.opts.method.key(), summary.termination),
            ));
        }
        // Points that drifted to a degenerate geometry (rays almost parallel, or behind a
        // camera) carry no information and make the normal matrix singular: drop, re-solve.
        let weak = weak_points(&prob, &xx, opts.min_intersection_deg);
        if !weak.is_empty() && round < opts.max_snooping_rounds + opts.max_robust_rounds + 5 {
            warnings.push(Warning::new(WarningKind::WeakPoints, format!("round {round}: {} point(s) left out after adjustment (rays meet at < {}° or a camera sees them behind it)", weak.len(), opts.min_intersection_deg)));
            let keep: Vec<bool> = (0..work.points.len()).map(|p| !weak.contains(&p)).collect();
            let prev_points: Vec<Vec3> = prob.point_block.iter().map(|&b| xx.vec3(b)).collect();
            initial = (0..work.points.len()).filter(|&p| keep[p]).map(|p| prev_points[p]).collect();
            x = Some(xx.clone());
            work = filter_points(&work, &keep);
            round += 1;
            continue;
        }
        let lin = solver.linearize(&xx, None).map_err(|e| IsoError::AfterIterations {
            error: Box::new(map_solve_error(&prob, e)),
            last_good: Box::new(last_good(&prob, &xx, round, total_iters)),
        })?;
        // Covariance and redundancy numbers once per round: snooping and the statistics share them.
        let cov = Cov::new(&lin, solver.reduced_dim(), opts.dense_covariance_max_dim, opts.selected_inverse);
        let snooping = opts.snooping_critical.is_some()
            && if robust { robust_rounds < opts.max_robust_rounds } else { snooping_rounds < opts.max_snooping_rounds };
        let redund = (snooping || cov.exact()).then(|| redundancy_numbers(&prob, &solver, &cov, &xx));
        // Variance components first (after the robust phase): rescale the groups and adjust
        // again until the factors settle; then the outlier test uses the a-posteriori σ.
        if opts.variance_components && !robust {
            let exact = redund.as_deref().filter(|_| cov.exact());
            let (sums, was_exact) = group_sums(&prob, &solver, &lin, &xx, exact);
            let (step, converged) = vce::update(&sums, &mut vce_totals);
            vce_last = Some((sums, was_exact));
            if !converged && vce_steps < vce::MAX_ITERATIONS {
                vce_steps += 1;
                x = Some(xx.clone());
                initial = prob.point_block.iter().map(|&b| xx.vec3(b)).collect();
                work = vce::rescale(&work, &step, exact.is_some());
                round += 1;
                continue;
            }
            if !converged {
                warnings.push(Warning::new(WarningKind::VarianceComponents, format!(
                    "variance components did not settle in {} re-adjustments (a group's factor still moves by more than {:.0} %)",
                    vce::MAX_ITERATIONS,
                    100.0 * vce::CONVERGED
                )));
            }
        }
        let mut drop = HashSet::new();
        if let (true, Some(crit), Some(rd)) = (snooping, opts.snooping_critical, redund.as_deref()) {
            let w = normalized_image_residuals(&prob, &xx, rd);
            if robust {
                // Robust round: every observation beyond the critical value of the robust
                // scale goes at once (the Huber solution is not smeared by the blunders).
                let mut abs_w: Vec<f64> = w.iter().map(|(_, w, _)| *w).collect();
                // w is the larger of an observation's two components: for standard normal
                // components its median is 1.0518 (P(max ≤ t) = (2Φ(t) − 1)² = ½).
                let scale = crate::stats::upper_median(&mut abs_w).map_or(1.0, |m| m / 1.0518).max(1.0);
                robust_scale = scale;
                let limit = crit * scale;
                for (k, wk, res) in &w {
                    if *wk > limit {
                        let why = format!(
                            "robust round {robust_rounds}: normalised residual {wk:.2} > {crit:.2} × robust scale {scale:.2}"
                        );
                        rejected.push(rejection(&work, *k, *wk, *res, round, RejectionTest::Robust, why));
                        drop.insert(*k);
                    }
                }
                robust_rounds += 1;
                if drop.is_empty() {
                    // Blunders are out: on to plain least squares and the w-test.
                    robust = false;
                    x = Some(xx.clone());
                    initial = prob.point_block.iter().map(|&b| xx.vec3(b)).collect();
                    round += 1;
                    continue;
                }
            } else {
                // Data snooping: reject the observations above the critical value that are
                // also within a factor 2 of the largest: the largest is the most likely
                // blunder, and well-separated groups of blunders go in one round. Baarda: in
                // units of the a-priori σ. Pope: of the a-posteriori σ (σ̂0, or each group's
                // after the variance components, which leave σ̂0 ≈ 1), against τ's quantile.
                let dof = (prob.residual_blocks().iter().map(|r| r.dim).sum::<usize>() as f64
                    - prob.param_dims().iter().sum::<usize>() as f64)
                    .max(1.0);
                let (scale, limit, test) = if pope {
                    let s0 = if opts.variance_components {
                        1.0
                    } else {
                        (solver.cost(&xx, None).unwrap_or(dof) / dof).sqrt().max(1e-12)
                    };
                    (s0, vce::tau_critical(crit, dof), RejectionTest::TauTest)
                } else {
                    (1.0, crit, RejectionTest::WTest)
                };
                let wmax = w.iter().map(|(_, w, _)| *w / scale).fold(0.0, f64::max);
                if wmax > limit {
                    for (k, wk, res) in &w {
                        let wk = *wk / scale;
                        if wk > limit && wk > 0.5 * wmax {
                            let name = if test == RejectionTest::TauTest { "Pope τ-test" } else { "Baarda w-test" };
                            let why = format!("normalised residual {wk:.2} > critical value {limit:.2} ({name})");
                            rejected.push(rejection(&work, *k, wk, *res, round, test, why));
                            drop.insert(*k);
                        }
                    }
                }
                snooping_rounds += 1;
            }
        } else if robust {
            // No snooping configured: one robust solve, then plain least squares.
            robust = false;
            x = Some(xx.clone());
            initial = prob.point_block.iter().map(|&b| xx.vec3(b)).collect();
            round += 1;
            continue;
        }
        if drop.is_empty() {
            let mut r = finish(
                &prob,
                &solver,
                &cov,
                &xx,
                opts,
                warnings,
                rejected,
                total_iters,
                termination,
                t0,
                &iter_ms,
                redund,
            );
            r.outlier_test = if pope { OutlierTest::Pope } else { OutlierTest::Baarda };
            if let Some((sums, exact)) = vce_last {
                r.variance_components = sums
                    .iter()
                    .map(|(g, s)| vce::VarianceComponent {
                        group: *g,
                        count: s.count,
                        redundancy: s.redundancy,
                        sigma_factor: vce_totals.get(g).copied().unwrap_or(1.0),
                        estimated: s.redundancy >= vce::MIN_REDUNDANCY,
                        redundancy_method: if exact { "exact" } else { "stochastic" }.into(),
                    })
                    .collect();
            }
            return checked(r);
        }
        let prev_points: Vec<Vec3> = prob.point_block.iter().map(|&b| xx.vec3(b)).collect();
        let (next_block, kept_points) = remove_observations(&work, &drop);
        // Carry the solution over (points may drop out).
        initial = kept_points.iter().map(|&p| prev_points[p]).collect();
        x = Some(xx.clone());
        work = next_block;
        round += 1;
    }
}

/// The record of image observation `k` of `block` rejected in `round`.
fn rejection(
    block: &Block,
    k: usize,
    w: f64,
    residual_px: [f64; 2],
    round: usize,
    test: RejectionTest,
    reason: String,
) -> Rejected {
    let o = &block.observations[k];
    Rejected {
        image: block.images[o.image].name.clone(),
        point: block.points[o.point].name.clone(),
        residual_px,
        w,
        round,
        test,
        reason,
    }
}

/// Which start points [`screen_start_points`] kept, and why it left the others out.
struct StartScreen {
    keep: Vec<bool>,
    /// Start positions of the kept points, in order.
    initial: Vec<Vec3>,
    weak_angle: usize,
    not_intersected: usize,
    behind_camera: usize,
    outside_height_range: usize,
    rays_do_not_meet: usize,
    too_far: usize,
    min_intersection_deg: f64,
}

impl StartScreen {
    fn warnings(&self) -> Vec<Warning> {
        let mut w = Vec::new();
        let mut say = |n: usize, why: String| {
            if n > 0 {
                w.push(Warning::new(
                    WarningKind::StartScreening,
                    format!("{n} tie point(s) {why} were left out before adjusting"),
                ));
            }
        };
        say(self.weak_angle, format!("with rays meeting at less than {}°", self.min_intersection_deg));
        say(self.not_intersected, "that could not be intersected from the POS (parallel rays)".into());
        say(self.behind_camera, "intersected behind a camera".into());
        say(self.outside_height_range, "intersected outside the terrain height range".into());
        say(
            self.rays_do_not_meet,
            "whose rays do not meet (reprojection of the POS intersection ≫ the block's)".into(),
        );
        say(self.too_far, "intersected absurdly far from their cameras".into());
        w
    }
}

/// Start points by DG, screened for degenerate geometry: tie points whose rays meet at less
/// than `min_intersection_deg`, that lie behind one of their cameras, outside
/// `height_range_m`, more than 10× the block's median range from their cameras, or whose rays
/// do not meet (DG reprojection RMS above 20 px and 10× the block's median) are left out.
/// Control points stay (full control starts at its coordinates when not intersected).
fn screen_start_points(
    block: &Block,
    poses: &[crate::geometry::CameraPose],
    dgp: &[Option<dg::DgPoint>],
    opts: &IsoOptions,
) -> StartScreen {
    let per_point = block.observations_per_point();
    let mut out = StartScreen {
        keep: vec![true; block.points.len()],
        initial: Vec::new(),
        weak_angle: 0,
        not_intersected: 0,
        behind_camera: 0,
        outside_height_range: 0,
        rays_do_not_meet: 0,
        too_far: 0,
        min_intersection_deg: opts.min_intersection_deg,
    };
    let median = |mut v: Vec<f64>| -> f64 {
        v.retain(|x| x.is_finite());
        crate::stats::upper_median(&mut v).unwrap_or(f64::NAN)
    };
    let median_rms = median(dgp.iter().flatten().map(|d| d.residual_rms_px).collect());
    let range = |p: usize, x: &Vec3| -> f64 {
        per_point[p].iter().map(|&k| (x - poses[block.observations[k].image].center_m).norm()).fold(0.0, f64::max)
    };
    let median_range = median(dgp.iter().flatten().map(|d| range(d.point, &Vec3::from(d.position_m))).collect());
    let cos_min = opts.min_intersection_deg.to_radians().cos();
    for (p, pt) in block.points.iter().enumerate() {
        let control_start = match &pt.control {
            Some(c) if c.role == crate::io::control::ControlRole::Full => Some(c.position_m),
            _ => None,
        };
        let Some(d) = &dgp[p] else {
            match control_start {
                Some(c) => out.initial.push(c),
                None => {
                    out.keep[p] = false;
                    if pt.control.is_none() && per_point[p].len() >= 2 {
                        out.not_intersected += 1;
                    }
                }
            }
            continue;
        };
        let xg = Vec3::from(d.position_m);
        if pt.control.is_some() {
            out.initial.push(xg);
            continue;
        }
        let mut dirs = Vec::with_capacity(per_point[p].len());
        let mut behind = false;
        for &k in &per_point[p] {
            let pose = &poses[block.observations[k].image];
            let v = xg - pose.center_m;
            behind |= (pose.cam_to_ground.transpose() * v)[2] >= 0.0;
            dirs.push(v.normalize());
        }
        let strong = dirs.iter().enumerate().any(|(a, ua)| dirs[a + 1..].iter().any(|ub| ua.dot(ub) < cos_min));
        let reason = if !strong {
            Some(&mut out.weak_angle)
        } else if behind {
            Some(&mut out.behind_camera)
        } else if opts.height_range_m.is_some_and(|[lo, hi]| !(xg[2] >= lo && xg[2] <= hi)) {
            Some(&mut out.outside_height_range)
        } else if median_range.is_finite() && range(p, &xg) > 10.0 * median_range {
            Some(&mut out.too_far)
        } else if median_rms.is_finite() && d.residual_rms_px > (10.0 * median_rms).max(20.0) {
            Some(&mut out.rays_do_not_meet)
        } else {
            None
        };
        match reason {
            Some(n) => {
                *n += 1;
                out.keep[p] = false;
            }
            None => out.initial.push(xg),
        }
    }
    out
}

/// Builds start values for a problem from a previous solution with the same image/mounting
/// layout, points from `points_m`.
/// Non-point blocks come first in the layout, so they carry over as long as the same images
/// are adjusted; otherwise the start is the POS again.
fn carry_params(prob: &IsoProblem, prev: &Params, points_m: &[Vec3]) -> Params {
    let mut x = prob.initial_params(points_m);
    let n_non_point = prob.point_block.first().copied().unwrap_or(x.offsets.len() - 1);
    if x.offsets[n_non_point] <= prev.values.len() && prev.offsets.get(n_non_point) == Some(&x.offsets[n_non_point]) {
        let end = x.offsets[n_non_point];
        x.values[..end].copy_from_slice(&prev.values[..end]);
    }
    x
}

/// Tie points (not control) whose rays at `x` meet at less than `min_deg`, or that lie
/// behind one of their cameras.
fn weak_points(prob: &IsoProblem, x: &Params, min_deg: f64) -> HashSet<usize> {
    let block = prob.block;
    let cos_min = min_deg.to_radians().cos();
    let per_point = block.observations_per_point();
    let mut out = HashSet::new();
    for (p, obs) in per_point.iter().enumerate() {
        if block.points[p].is_control() {
            continue;
        }
        let xg = x.vec3(prob.point_block[p]);
        let mut dirs = Vec::with_capacity(obs.len());
        let mut behind = false;
        for &k in obs {
            let (c, r) = prob.camera_pose(block.observations[k].image, x);
            let v = xg - c;
            behind |= (r.transpose() * v)[2] >= 0.0;
            dirs.push(v.normalize());
        }
        let strong = dirs.iter().enumerate().any(|(a, ua)| dirs[a + 1..].iter().any(|ub| ua.dot(ub) < cos_min));
        if behind || !strong || !xg.iter().all(|v| v.is_finite()) {
            out.insert(p);
        }
    }
    out
}

/// A result with non-finite numbers is never returned (nor written): it is a divergence.
fn checked(r: IsoResult) -> Result<IsoResult, IsoError> {
    match r.warnings.iter().find(|w| w.kind == WarningKind::Diverged) {
        Some(w) => Err(IsoError::Diverged(w.message.clone())),
        None => Ok(r),
    }
}

fn filter_points(block: &Block, keep: &[bool]) -> Block {
    let mut remap = vec![usize::MAX; block.points.len()];
    let mut b = block.clone();
    b.points.clear();
    for (i, p) in block.points.iter().enumerate() {
        if keep[i] {
            remap[i] = b.points.len();
            b.points.push(p.clone());
        }
    }
    b.observations = block
        .observations
        .iter()
        .filter(|o| keep[o.point])
        .map(|o| {
            let mut o = o.clone();
            o.point = remap[o.point];
            o
        })
        .collect();
    b
}

/// Removes observations; points left with fewer than two rays (and not full control) go too.
/// Returns the new block and the old indices of the kept points.
fn remove_observations(block: &Block, drop: &HashSet<usize>) -> (Block, Vec<usize>) {
    let mut b = block.clone();
    b.observations =
        block.observations.iter().enumerate().filter(|(k, _)| !drop.contains(k)).map(|(_, o)| o.clone()).collect();
    let mut count = vec![0; block.points.len()];
    for o in &b.observations {
        count[o.point] += 1;
    }
    let keep: Vec<bool> = block
        .points
        .iter()
        .zip(&count)
        .map(|(p, &n)| {
            n >= 2 || (n >= 1 && matches!(&p.control, Some(c) if c.role == crate::io::control::ControlRole::Full))
        })
        .collect();
    let kept: Vec<usize> = (0..block.points.len()).filter(|&p| keep[p]).collect();
    (filter_points(&b, &keep), kept)
}

fn map_solve_error(prob: &IsoProblem, e: SolveError) -> IsoError {
    match e {
        SolveError::SingularPoint { block } => {
            let p = prob.point_block.iter().position(|&b| b == block);
            IsoError::PointNotDetermined(p.map(|p| prob.block.points[p].name.clone()).unwrap_or_default())
        }
        SolveError::SingularReduced { column } => {
            let (lo, hi) = prob
                .block
                .observations
                .iter()
                .fold((f64::INFINITY, 0.0f64), |(lo, hi), o| (lo.min(o.sigma_px), hi.max(o.sigma_px)));
            IsoError::NotDetermined(vec![format!(
                "the reduced normal matrix is not positive definite in floating point{}: either a parameter is \
                 not determined (add control, POS or tie points), or the weights are too unbalanced for double \
                 precision (image σ here from {lo:.3e} to {hi:.3e} px)",
                column.map(|c| format!(" (factorisation broke down at reduced column {c})")).unwrap_or_default()
            )])
        }
        e => IsoError::Diverged(e.to_string()),
    }
}

/// Before iterating: names the parameters the data cannot determine. Uses the eigenvectors of
/// the Jacobi-scaled reduced normal matrix for blocks small enough for a dense analysis, and
/// a sparse factorisation attempt above that.
fn check_determinability(
    prob: &IsoProblem,
    solver: &mut Solver<IsoProblem>,
    x: &Params,
    dense_max: usize,
) -> Result<Vec<String>, IsoError> {
    let (values, unreduced_diag) = solver.normal_values(x).map_err(|e| map_solve_error(prob, e))?;
    let n = solver.reduced_dim();
    let diag = solver.reduced_diagonal(&values);
    let mut problems = Vec::new();
    let mut lost = Vec::new();
    let mut scale = vec![0.0; n];
    for i in 0..n {
        let d = diag[i];
        let (b, c) = solver.block_of_reduced_column(i);
        match classify_pivot(unreduced_diag[i], d) {
            Pivot::Regular => {}
            Pivot::NoObservation => problems.push(format!(
                "{} is not determined (no observation depends on it): {}",
                prob.param_name(b, c),
                prob.param_hint(b, c)
            )),
            Pivot::Lost => lost.push(format!(
                "{} could not be checked before iterating: its observations give it weight {:.3e}, but after the \
                 tie points are eliminated {:.3e} is left — a numerical breakdown (tie points of degenerate geometry \
                 or of extreme weight absorb it), not a missing observation",
                prob.param_name(b, c),
                unreduced_diag[i],
                d
            )),
        }
        scale[i] = if d > 1e-300 { 1.0 / d.sqrt() } else { 0.0 };
    }
    if !problems.is_empty() {
        return Err(IsoError::NotDetermined(problems));
    }
    if !lost.is_empty() {
        // The eigen-analysis below would only analyse rounding noise: the check is
        // inconclusive, and the damped iterations go on (a real defect still shows there).
        return Ok(lost);
    }
    if n > dense_max {
        return check_determinability_large(prob, solver, x, &values, &scale);
    }
    let m = solver.dense_reduced(&values);
    let scaled = DMatrix::from_fn(n, n, |i, j| m[(i, j)] * scale[i] * scale[j]);
    let eig = scaled.symmetric_eigen();
    let max = eig.eigenvalues.iter().cloned().fold(0.0, f64::max);
    let mut named = HashSet::new();
    for (k, &ev) in eig.eigenvalues.iter().enumerate() {
        if ev >= 1e-10 * max {
            continue;
        }
        let v: Vec<f64> = eig.eigenvectors.column(k).iter().cloned().collect();
        let (first, msg) = name_defect(prob, solver, &v);
        if named.insert(first) {
            problems.push(msg);
        }
    }
    if !problems.is_empty() {
        return Err(IsoError::NotDetermined(problems));
    }
    weakly_determined(prob, solver, x).map(|_| Vec::new())
}

/// The parameters a null vector `v` of the scaled reduced normal matrix moves: its first
/// parameter's name and the message naming the defect.
fn name_defect(prob: &IsoProblem, solver: &Solver<IsoProblem>, v: &[f64]) -> (String, String) {
    let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt().max(1e-300);
    let mut comps: Vec<(usize, f64)> = v.iter().enumerate().map(|(i, a)| (i, a.abs() / norm)).collect();
    comps.sort_by(|a, b| b.1.total_cmp(&a.1));
    let names: Vec<String> = comps
        .iter()
        .take(4)
        .map(|(i, _)| {
            let (b, c) = solver.block_of_reduced_column(*i);
            prob.param_name(b, c)
        })
        .collect();
    let msg = if comps[0].1 < 0.2 {
        // Spread over many images: a free shift, rotation or scale of the whole block.
        format!(
            "the datum is not determined: the whole block can move (shift, rotation or scale of all images, e.g. {}): add control points (full, or horizontal and vertical) or POS observations",
            names.join(", ")
        )
    } else {
        let (b, c) = solver.block_of_reduced_column(comps[0].0);
        let others: Vec<&str> =
            names[1..].iter().zip(&comps[1..]).filter(|(_, c)| c.1 > 0.2).map(|(n, _)| n.as_str()).collect();
        format!(
            "{} is not determined{}: {}",
            names[0],
            if others.is_empty() { String::new() } else { format!(" (it trades off against {})", others.join(", ")) },
            prob.param_hint(b, c)
        )
    };
    (names[0].clone(), msg)
}

/// Inverse iterations for the smallest eigenvalue of the Jacobi-scaled reduced normal matrix.
const RANK_ITERATIONS: usize = 40;
/// The shift of the scaled matrix that lets a singular one factorise (`D S D + τ I`).
const RANK_SHIFT: f64 = 1e-9;

/// The rank check above the dense size: `D S D + τI` (the Jacobi-scaled reduced normal matrix,
/// unit diagonal, so its largest eigenvalue is ≥ 1, shifted by [`RANK_SHIFT`] so that a
/// singular one factorises) is factorised, and inverse iteration with the factor finds its
/// smallest eigenvalue: below 1e-10 the parameters of its eigenvector are named, as the dense
/// eigen-analysis does.
fn check_determinability_large(
    prob: &IsoProblem,
    solver: &mut Solver<IsoProblem>,
    x: &Params,
    values: &[f64],
    scale: &[f64],
) -> Result<Vec<String>, IsoError> {
    use rand::{Rng, SeedableRng};
    let factor = match solver.factorize_shifted(values, RANK_SHIFT) {
        Ok(f) => f,
        Err(SolveError::SingularReduced { .. }) => {
            return Err(IsoError::NotDetermined(vec![
                "the reduced normal matrix is not positive semi-definite (a numerical breakdown): fix mounting or IOP parameters, or add control".into(),
            ]))
        }
        Err(e) => return Err(map_solve_error(prob, e)),
    };
    let n = scale.len();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xdef);
    let mut v: Vec<f64> = (0..n).map(|_| rng.random::<f64>() - 0.5).collect();
    let mut lambda = f64::INFINITY;
    for _ in 0..RANK_ITERATIONS {
        let nv = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        v.iter_mut().for_each(|a| *a /= nv);
        // y = (D S D)⁻¹ v = D⁻¹ S⁻¹ D⁻¹ v, D = diag(scale).
        let mut y: Vec<f64> = v.iter().zip(scale).map(|(a, s)| a / s).collect();
        factor.solve_in_place(&mut y);
        y.iter_mut().zip(scale).for_each(|(a, s)| *a /= s);
        let mu = v.iter().zip(&y).map(|(a, b)| a * b).sum::<f64>();
        let next = 1.0 / mu - RANK_SHIFT;
        let settled = (next - lambda).abs() <= 1e-6 * next.abs();
        lambda = next;
        v = y;
        if settled || !lambda.is_finite() {
            break;
        }
    }
    if !(lambda >= 1e-10) {
        let (_, msg) = name_defect(prob, solver, &v);
        return Err(IsoError::NotDetermined(vec![msg]));
    }
    weakly_determined(prob, solver, x).map(|_| Vec::new())
}

/// What a diagonal entry of the reduced normal matrix says about its parameter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pivot {
    Regular,
    /// No observation depends on the parameter (its column of the Jacobian is zero).
    NoObservation,
    /// Observations depend on it, but eliminating the points left (almost) nothing or a
    /// negative value: cancellation, a numerical failure rather than a datum defect.
    Lost,
}

/// Classifies a reduced diagonal entry `reduced` against the same entry before the points were
/// eliminated (`unreduced`, Σ J² ≥ 0). Schur elimination can only lower a diagonal; in exact
/// arithmetic what is left is ≥ 0, and it is below ~1e-13 of the original only through
/// rounding (the loss of about 13 digits) or an exact dependence — both cases where the
/// parameter is not free of the points, but neither means that nothing observes it.
pub fn classify_pivot(unreduced: f64, reduced: f64) -> Pivot {
    if !(unreduced > 1e-300) {
        Pivot::NoObservation
    } else if !(reduced > 1e-13 * unreduced) {
        Pivot::Lost
    } else {
        Pivot::Regular
    }
}

/// Numerically regular but practically undetermined: a calibration parameter whose a-priori
/// σ at the start exceeds what any use of it could tolerate (lever arm: 10× the POS position
/// σ; boresight: 100× the POS attitude σ; principal distance and point: 0.5 mm).
fn weakly_determined(prob: &IsoProblem, solver: &mut Solver<IsoProblem>, x: &Params) -> Result<(), IsoError> {
    let lin = solver.linearize(x, None).map_err(|e| map_solve_error(prob, e))?;
    let n = solver.reduced_dim();
    let imgs = &prob.block.images;
    let pos_sigma = imgs.iter().map(|i| i.sigma_pos.sigmas().mean()).sum::<f64>() / imgs.len().max(1) as f64;
    let att_sigma = imgs.iter().map(|i| i.sigma_att.rms()).sum::<f64>() / imgs.len().max(1) as f64;
    let mut problems = Vec::new();
    let per_camera = (0..prob.block.cameras.len()).flat_map(|cam| {
        [
            (prob.lever_block[cam], 10.0 * pos_sigma, "m", 1.0, None),
            (prob.boresight_block[cam], 100.0 * att_sigma * ARCSEC_PER_RAD, "\"", ARCSEC_PER_RAD, None),
            (prob.iop_block[cam], 0.5, "mm", 1.0, Some(cam)),
        ]
    });
    // The GNSS models: a shift like a lever arm; the event offset beyond 0.1 s (several metres
    // at survey speeds) is no estimate.
    let shifts: Vec<usize> =
        prob.shift_block.iter().flatten().copied().collect::<std::collections::BTreeSet<_>>().into_iter().collect();
    let gnss = shifts
        .into_iter()
        .map(|b| (Some(b), 10.0 * pos_sigma, "m", 1.0, None))
        .chain(prob.time_block.map(|b| (Some(b), 0.1, "s", 1.0, None)));
    for (b, limit, unit, scale, iop_of) in per_camera.chain(gnss) {
        let Some(b) = b else { continue };
        let o = solver.reduced_offset_of_block(b).expect("reduced block");
        for c in 0..prob.param_dims()[b] {
            if iop_of.is_some_and(|cam| prob.iop_free[cam][c] > 2) {
                continue; // distortion coefficients have no natural bound
            }
            let q = lin.inverse_column(n, o + c)[o + c];
            let sigma = q.max(0.0).sqrt() * scale;
            if !(sigma <= limit) {
                problems.push(format!(
                    "{} is not determined (a-priori σ {sigma:.3}{unit} > {limit:.3}{unit}): {}",
                    prob.param_name(b, c),
                    prob.param_hint(b, c)
                ));
            }
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(IsoError::NotDetermined(problems))
    }
}

/// Covariance of the reduced parameters: dense when small; above that columns on demand (by
/// solves) and, when asked for, the selected inverse (its entries in the pattern of the
/// factor: every pair of columns an observation or a point couples).
struct Cov<'a> {
    dense: Option<DMatrix<f64>>,
    selected: Option<crate::sparse::SelectedInverse>,
    /// Time the selected inversion took (ms).
    selected_ms: Option<f64>,
    lin: &'a Linearization,
    n: usize,
}

impl<'a> Cov<'a> {
    fn new(lin: &'a Linearization, n: usize, max_dense: usize, selected: bool) -> Self {
        let dense = (n <= max_dense).then(|| {
            let cols: Vec<usize> = (0..n).collect();
            DMatrix::from_column_slice(n, n, &lin.inverse_columns(n, &cols))
        });
        let (selected, selected_ms) = if dense.is_none() && selected {
            let t = Instant::now();
            let s = lin.factor.selected_inverse();
            (Some(s), Some(t.elapsed().as_secs_f64() * 1e3))
        } else {
            (None, None)
        };
        Self { dense, selected, selected_ms, lin, n }
    }
    fn column(&self, c: usize) -> Vec<f64> {
        match &self.dense {
            Some(m) => m.column(c).iter().cloned().collect(),
            None => self.lin.inverse_column(self.n, c),
        }
    }
    /// Whether every entry an observation's covariance needs is available exactly.
    fn exact(&self) -> bool {
        self.dense.is_some() || self.selected.is_some()
    }
    /// `Q_rr[a, b]` where [`Cov::exact`]. An entry outside the factor's pattern (never asked
    /// for by the statistics) is solved for instead of failing.
    fn entry(&self, a: usize, b: usize) -> f64 {
        if let Some(m) = &self.dense {
            return m[(a, b)];
        }
        match self.selected.as_ref().and_then(|s| s.get(a, b)) {
            Some(v) => v,
            None => self.lin.inverse_column(self.n, b)[a],
        }
    }
}

/// Normalised residuals `w = r / √(q_vv)` of every image observation, whitened by the
/// a-priori σ, with `q_vv = 1 − (J Q Jᵀ)_ii`. `Q` includes the point–image correlations when the
/// dense reduced covariance is available, and the point block alone otherwise.
fn normalized_image_residuals(prob: &IsoProblem, x: &Params, redund: &[Vec<f64>]) -> Vec<(usize, f64, [f64; 2])> {
    let mut out = Vec::new();
    for (k, kind) in prob.kinds.iter().enumerate() {
        if let ResidualKind::Image { obs } = kind {
            let mut r = [0.0; 2];
            prob.evaluate(k, x, &mut r, None);
            let o = &prob.block.observations[*obs];
            let q = &redund[k];
            let w0 = r[0].abs() / q[0].max(1e-6).sqrt();
            let w1 = r[1].abs() / q[1].max(1e-6).sqrt();
            out.push((*obs, w0.max(w1), [r[0] * o.sigma_px, r[1] * o.sigma_px]));
        }
    }
    out
}

/// The variance group of a residual block (priors on the mounting belong to none). The image
/// observations of control and check points form their own group where `split_image` (exact
/// redundancy numbers), else they are counted with the tie points.
fn obs_group(prob: &IsoProblem, kind: &ResidualKind, split_image: bool) -> Option<ObsGroup> {
    match kind {
        ResidualKind::Image { obs } => {
            let measured = prob.block.points[prob.block.observations[*obs].point].control.is_some();
            Some(if measured && split_image { ObsGroup::ControlImage } else { ObsGroup::Image })
        }
        ResidualKind::PosPosition { .. } => Some(ObsGroup::PosPosition),
        ResidualKind::PosAttitude { .. } => Some(ObsGroup::PosAttitude),
        ResidualKind::Control { .. } => Some(ObsGroup::Control),
        ResidualKind::LeverArmPrior { .. } | ResidualKind::BoresightPrior { .. } => None,
    }
}

/// Random ±1 probes of the stochastic trace estimate.
const TRACE_PROBES: usize = 64;

/// Per variance group at `x`: scalar count, weighted square sum of residuals and redundancy.
/// With the dense covariance the redundancy numbers are exact and summed. Otherwise (large
/// blocks) the groups whose residuals touch only reduced parameters (POS, mounting priors) get
/// `r_g = n_g − tr(J_g S⁻¹ J_gᵀ)` by Hutchinson's estimator with [`TRACE_PROBES`] probes, the
/// control group exactly from its points' covariances, and the image group the rest:
/// `Σ_g tr(J_g Q J_gᵀ)` over all groups is the number of unknowns. Returns whether exact.
fn group_sums(
    prob: &IsoProblem,
    solver: &Solver<IsoProblem>,
    lin: &Linearization,
    x: &Params,
    redund: Option<&[Vec<f64>]>,
) -> (BTreeMap<ObsGroup, GroupSums>, bool) {
    use rand::{Rng, SeedableRng};
    let rbs = prob.residual_blocks();
    let dims = prob.param_dims();
    let mut sums: BTreeMap<ObsGroup, GroupSums> = BTreeMap::new();
    for (k, rb) in rbs.iter().enumerate() {
        let mut r = vec![0.0; rb.dim];
        prob.evaluate(k, x, &mut r, None);
        if let Some(g) = obs_group(prob, &prob.kinds[k], redund.is_some()) {
            let s = sums.entry(g).or_default();
            s.count += rb.dim;
            s.square_sum += r.iter().map(|v| v * v).sum::<f64>();
            if let Some(rd) = redund {
                s.redundancy += rd[k].iter().sum::<f64>();
            }
        }
    }
    if redund.is_some() {
        return (sums, true);
    }
    // tr(J_g Q J_gᵀ) per group, with the priors' share for the identity.
    let n = solver.reduced_dim();
    let mut trace: BTreeMap<Option<ObsGroup>, f64> = BTreeMap::new();
    let reduced_only = |k: usize| rbs[k].params.iter().all(|&b| solver.reduced_offset_of_block(b).is_some());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
    for group in [Some(ObsGroup::PosPosition), Some(ObsGroup::PosAttitude), None] {
        let blocks: Vec<usize> =
            (0..rbs.len()).filter(|&k| obs_group(prob, &prob.kinds[k], false) == group && reduced_only(k)).collect();
        if blocks.is_empty() {
            continue;
        }
        // b = Jᵀ z per probe, column-major n × TRACE_PROBES.
        let mut b = vec![0.0; n * TRACE_PROBES];
        for &k in &blocks {
            let rb = &rbs[k];
            let width: usize = rb.params.iter().map(|&p| dims[p]).sum();
            let mut r = vec![0.0; rb.dim];
            let mut jac = vec![0.0; rb.dim * width];
            prob.evaluate(k, x, &mut r, Some(&mut jac));
            let cols: Vec<usize> = rb
                .params
                .iter()
                .flat_map(|&p| {
                    let o = solver.reduced_offset_of_block(p).expect("reduced");
                    (0..dims[p]).map(move |c| o + c)
                })
                .collect();
            for probe in 0..TRACE_PROBES {
                for row in 0..rb.dim {
                    let z: f64 = if rng.random::<bool>() { 1.0 } else { -1.0 };
                    for (j, &c) in cols.iter().enumerate() {
                        b[probe * n + c] += z * jac[row * width + j];
                    }
                }
            }
        }
        let mut y = b.clone();
        lin.factor.solve_many_in_place(&mut y, TRACE_PROBES);
        let t = b.iter().zip(&y).map(|(u, v)| u * v).sum::<f64>() / TRACE_PROBES as f64;
        trace.insert(group, t);
    }
    // Control: exact, from each control point's covariance (three solves each).
    let mut t_control = 0.0;
    for (k, kind) in prob.kinds.iter().enumerate() {
        if let ResidualKind::Control { point } = kind {
            let rb = &rbs[k];
            let mut r = vec![0.0; rb.dim];
            let mut jac = vec![0.0; rb.dim * 3];
            prob.evaluate(k, x, &mut r, Some(&mut jac));
            let q = solver.point_covariance_solve(prob.point_block[*point], lin);
            for row in 0..rb.dim {
                let j = Vec3::new(jac[row * 3], jac[row * 3 + 1], jac[row * 3 + 2]);
                t_control += j.dot(&(q * j));
            }
        }
    }
    trace.insert(Some(ObsGroup::Control), t_control);
    let unknowns: usize = dims.iter().sum();
    let others: f64 = trace.values().sum();
    trace.insert(Some(ObsGroup::Image), unknowns as f64 - others);
    for (g, s) in sums.iter_mut() {
        s.redundancy = s.count as f64 - trace.get(&Some(*g)).copied().unwrap_or(0.0);
    }
    (sums, false)
}

/// Internal reliability per group (MDB of each scalar observation, in the group's unit) and the
/// external reliability of the POS and the image observations on the mounting: `∇x = Q Jᵀ ∇ℓ`
/// for a bias of MDB size in one whitened component, with `Q`'s mounting columns
/// (`calib_cols`); for an image observation `Q`'s rows include its point's, whose covariance
/// with a mounting column follows from that column by the Schur back-substitution.
fn reliability(
    prob: &IsoProblem,
    solver: &Solver<IsoProblem>,
    x: &Params,
    redund: &[Vec<f64>],
    calib: &[(String, usize, usize)],
    calib_cols: &[Vec<f64>],
    calib_var: &[f64],
) -> Reliability {
    let d0 = RELIABILITY_DELTA0;
    let dims = prob.param_dims();
    let rbs = prob.residual_blocks();
    let mut mdb: BTreeMap<&'static str, (&'static str, Vec<f64>, usize)> = BTreeMap::new();
    // Per calibration parameter: the largest shift, the observation, its MDB.
    let mut effect: Vec<(f64, String, f64)> = vec![(0.0, String::new(), 0.0); calib.len()];
    let mut image_effect: Vec<(f64, String, f64)> = vec![(0.0, String::new(), 0.0); calib.len()];
    // Per point block: its covariance with each calibration column.
    let mut point_calib: std::collections::HashMap<usize, Vec<Vec3>> = std::collections::HashMap::new();
    for (k, kind) in prob.kinds.iter().enumerate() {
        let rb = &rbs[k];
        let (name, unit): (&'static str, &'static str) = match kind {
            ResidualKind::Image { .. } => ("image", "px"),
            ResidualKind::PosPosition { .. } => ("pos_position", "m"),
            ResidualKind::PosAttitude { .. } => ("pos_attitude", "arcsec"),
            ResidualKind::Control { .. } => ("control", "m"),
            _ => continue,
        };
        let e = mdb.entry(name).or_insert((unit, Vec::new(), 0));
        let width: usize = rb.params.iter().map(|&b| dims[b]).sum();
        let mut r = vec![0.0; rb.dim];
        let mut jac = vec![0.0; rb.dim * width];
        let pos = matches!(kind, ResidualKind::PosPosition { .. } | ResidualKind::PosAttitude { .. });
        let image_obs = matches!(kind, ResidualKind::Image { .. });
        if pos || image_obs {
            prob.evaluate(k, x, &mut r, Some(&mut jac));
        }
        for i in 0..rb.dim {
            let ri = redund[k][i];
            if ri < 0.1 {
                e.2 += 1;
            }
            let w = d0 / ri.max(1e-6).sqrt(); // whitened units
            let in_unit = match kind {
                ResidualKind::Image { obs } => w * prob.block.observations[*obs].sigma_px,
                ResidualKind::PosPosition { image } => {
                    let mut v = Vec3::zeros();
                    v[i] = w;
                    prob.block.images[*image].sigma_pos.unwhiten(&v).norm()
                }
                ResidualKind::PosAttitude { image } => {
                    let mut v = Vec3::zeros();
                    v[i] = w;
                    prob.block.images[*image].sigma_att.unwhiten(&v).norm() * ARCSEC_PER_RAD
                }
                ResidualKind::Control { point } => {
                    let c = prob.block.points[*point].control.as_ref().expect("control");
                    let axis = (0..3).filter(|&a| c.role.constrained_axes()[a]).nth(i).unwrap_or(0);
                    w * c.sigma_m[axis]
                }
                _ => continue,
            };
            e.1.push(in_unit);
            if let ResidualKind::Image { obs } = kind {
                // Q[m, ·] over the block's parameters in Jacobian order: reduced columns from
                // the calibration column, the point's three from its cross-covariance.
                let o = &prob.block.observations[*obs];
                let mut at = 0;
                let mut shifts = vec![0.0; calib_cols.len()];
                for &b in &rb.params {
                    let d = dims[b];
                    match solver.reduced_offset_of_block(b) {
                        Some(off) => {
                            for (m, col) in calib_cols.iter().enumerate() {
                                shifts[m] += (0..d).map(|c| col[off + c] * jac[i * width + at + c]).sum::<f64>();
                            }
                        }
                        None => {
                            let qp = point_calib.entry(b).or_insert_with(|| {
                                calib_cols.iter().map(|col| solver.point_covariance_with_column(b, col)).collect()
                            });
                            for (m, v) in qp.iter().enumerate() {
                                shifts[m] += (0..3).map(|c| v[c] * jac[i * width + at + c]).sum::<f64>();
                            }
                        }
                    }
                    at += d;
                }
                for (m, sh) in shifts.iter().enumerate() {
                    let shift = sh * w;
                    if shift.abs() > image_effect[m].0.abs() {
                        image_effect[m] = (
                            shift,
                            format!(
                                "{} point {} {}",
                                prob.block.images[o.image].name,
                                prob.block.points[o.point].name,
                                ["x", "y"][i.min(1)]
                            ),
                            in_unit,
                        );
                    }
                }
                continue;
            }
            if !pos {
                continue;
            }
            // ∇x_m = Σ_j Q[m, col_j] J[i, j] w over the block's (reduced) parameters.
            let mut cols = Vec::with_capacity(width);
            for &b in &rb.params {
                let o = solver.reduced_offset_of_block(b).expect("POS residuals touch reduced parameters");
                cols.extend((0..dims[b]).map(|c| o + c));
            }
            for (m, col) in calib_cols.iter().enumerate() {
                let shift: f64 = cols.iter().enumerate().map(|(j, &c)| col[c] * jac[i * width + j]).sum::<f64>() * w;
                if shift.abs() > effect[m].0.abs() {
                    let img = match kind {
                        ResidualKind::PosPosition { image } | ResidualKind::PosAttitude { image } => *image,
                        _ => unreachable!("POS kinds only"),
                    };
                    let what = if matches!(kind, ResidualKind::PosPosition { .. }) { "position" } else { "attitude" };
                    effect[m] = (shift, format!("{} {what} component {i}", prob.block.images[img].name), in_unit);
                }
            }
        }
    }
    let groups = mdb
        .into_iter()
        .map(|(g, (unit, mut v, poor))| {
            let mdb_median = crate::stats::upper_median(&mut v).unwrap_or(0.0);
            GroupReliability {
                group: g.into(),
                unit: unit.into(),
                mdb_median,
                mdb_max: v.last().copied().unwrap_or(0.0),
                poorly_controlled: poor,
            }
        })
        .collect();
    let summarise = |effect: &[(f64, String, f64)]| -> Vec<MountingEffect> {
        calib
            .iter()
            .zip(effect)
            .zip(calib_var)
            .filter(|(((name, ..), _), _)| name.starts_with("lever arm") || name.starts_with("boresight"))
            .map(|(((name, ..), (shift, obs, mdb)), var)| {
                let scale = if name.starts_with("boresight") { ARCSEC_PER_RAD } else { 1.0 };
                MountingEffect {
                    parameter: name.clone(),
                    shift: shift * scale,
                    shift_over_sigma: shift / var.max(1e-300).sqrt(),
                    observation: obs.clone(),
                    mdb: *mdb,
                }
            })
            .collect()
    };
    let mounting_effect = summarise(&effect);
    let image_mounting_effect = summarise(&image_effect);
    Reliability { delta0: d0, groups, mounting_effect, image_mounting_effect }
}

/// Redundancy numbers (per scalar residual) of every residual block: `r_i = 1 − (J Q Jᵀ)_ii`
/// with `Q` the joint covariance of the block's parameters (point included, through its
/// Schur back-substitution). Exact with the dense or the selected covariance; otherwise the
/// point's conditional covariance `V⁻¹` stands in for the point and the reduced parameters'
/// share is left out (an approximation for snooping on large blocks).
fn redundancy_numbers(prob: &IsoProblem, solver: &Solver<IsoProblem>, cov: &Cov, x: &Params) -> Vec<Vec<f64>> {
    use std::collections::HashMap;
    let dims = prob.param_dims();
    let rbs = prob.residual_blocks();
    let exact = cov.exact();
    // A point's covariance blocks, once per point (its observations share them).
    let mut point_cache: HashMap<usize, (nalgebra::Matrix3<f64>, HashMap<usize, Vec3>)> = HashMap::new();
    let mut out = Vec::with_capacity(rbs.len());
    for (k, rb) in rbs.iter().enumerate() {
        let width: usize = rb.params.iter().map(|&b| dims[b]).sum();
        let mut r = vec![0.0; rb.dim];
        let mut jac = vec![0.0; rb.dim * width];
        prob.evaluate(k, x, &mut r, Some(&mut jac));
        // Joint covariance of the block's parameters in Jacobian column order.
        let mut cols: Vec<Option<usize>> = Vec::with_capacity(width);
        let mut point_at = None;
        for &b in &rb.params {
            match solver.reduced_offset_of_block(b) {
                Some(o) => cols.extend((0..dims[b]).map(|c| Some(o + c))),
                None => {
                    point_at = Some((cols.len(), b));
                    cols.extend([None, None, None]);
                }
            }
        }
        let mut q = DMatrix::<f64>::zeros(width, width);
        if exact {
            for i in 0..width {
                for j in i..width {
                    if let (Some(a), Some(b)) = (cols[i], cols[j]) {
                        q[(i, j)] = cov.entry(a, b);
                        q[(j, i)] = q[(i, j)];
                    }
                }
            }
        }
        if let Some((pc, pb)) = point_at {
            if exact {
                let (qpp, qpr) = point_cache.entry(pb).or_insert_with(|| {
                    let (qpp, qpr) = solver.point_covariance_from_entries(pb, &|a, b| cov.entry(a, b));
                    (qpp, qpr.into_iter().collect())
                });
                for a in 0..3 {
                    for b in 0..3 {
                        q[(pc + a, pc + b)] = qpp[(a, b)];
                    }
                    for j in 0..width {
                        if let Some(cj) = cols[j] {
                            if let Some(v) = qpr.get(&cj) {
                                q[(pc + a, j)] = v[a];
                                q[(j, pc + a)] = v[a];
                            }
                        }
                    }
                }
            } else {
                let qpp = solver.point_conditional_covariance(pb);
                for a in 0..3 {
                    for b in 0..3 {
                        q[(pc + a, pc + b)] = qpp[(a, b)];
                    }
                }
            }
        }
        let j = DMatrix::from_row_slice(rb.dim, width, &jac);
        let jq = &j * &q;
        out.push((0..rb.dim).map(|i| (1.0 - jq.row(i).dot(&j.row(i))).clamp(0.0, 1.0)).collect());
    }
    out
}

#[allow(clippy::too_many_arguments)]
fn finish(
    prob: &IsoProblem,
    solver: &Solver<IsoProblem>,
    cov: &Cov,
    x: &Params,
    opts: &IsoOptions,
    mut warnings: Vec<Warning>,
    rejected: Vec<Rejected>,
    iterations: usize,
    termination: String,
    t0: Instant,
    iter_ms: &[IterationSummary],
    redund: Option<Vec<Vec<f64>>>,
) -> IsoResult {
    let block = prob.block;
    let dims = prob.param_dims();
    let n_obs: usize = prob.residual_blocks().iter().map(|r| r.dim).sum();
    let n_unk: usize = dims.iter().sum();
    let dof = n_obs.saturating_sub(n_unk);
    let cost: f64 = (0..prob.residual_blocks().len())
        .map(|k| {
            let mut r = vec![0.0; prob.residual_blocks()[k].dim];
            prob.evaluate(k, x, &mut r, None);
            r.iter().map(|v| v * v).sum::<f64>()
        })
        .sum();
    let sigma0 = if dof > 0 { (cost / dof as f64).sqrt() } else { f64::NAN };
    let s0 = if opts.apriori_sigma0 || !sigma0.is_finite() { 1.0 } else { sigma0 };
    let sigma_img_mm =
        block.observations.iter().map(|o| o.sigma_px * block.camera_of(o.image).pixel_size_mm).sum::<f64>()
            / block.observations.len() as f64;
    let n = solver.reduced_dim();
    let n_cam = block.cameras.len();
    // Rotations are estimated on the manifold; their covariance is turned into that of ω, φ, κ
    // by T = ∂(ω,φ,κ)/∂δ at the estimate (identity within 0.06° of gimbal lock).
    let rotations = rotation_transforms(prob, solver, x);
    // Calibration parameters: mounting + IOP columns, camera by camera.
    let mut calib: Vec<(String, usize, usize)> = Vec::new();
    for cam in 0..n_cam {
        for b in [prob.lever_block[cam], prob.boresight_block[cam], prob.iop_block[cam]].into_iter().flatten() {
            let o = solver.reduced_offset_of_block(b).unwrap();
            for c in 0..dims[b] {
                calib.push((prob.param_name(b, c), o + c, b));
            }
        }
    }
    // The GNSS error models' parameters, strip by strip, then the event time offset.
    let mut gnss_blocks: Vec<(usize, usize)> = Vec::new();
    for (k, b) in prob.shift_block.iter().enumerate() {
        if let Some(b) = *b {
            if !gnss_blocks.iter().any(|g| g.1 == b) {
                gnss_blocks.push((k, b));
            }
        }
    }
    for b in gnss_blocks.iter().map(|g| g.1).chain(prob.time_block) {
        let o = solver.reduced_offset_of_block(b).unwrap();
        for c in 0..dims[b] {
            calib.push((prob.param_name(b, c), o + c, b));
        }
    }
    let k_cal = calib.len();
    let local_cols: Vec<Vec<f64>> = calib.iter().map(|(_, c, _)| cov.column(*c)).collect();
    let mut t_cal = DMatrix::<f64>::identity(k_cal, k_cal);
    for (o, t) in &rotations {
        if let Some(i0) = calib.iter().position(|c| c.1 == *o) {
            t_cal.view_mut((i0, i0), (3, 3)).copy_from(t);
        }
    }
    let q_local = DMatrix::from_fn(k_cal, k_cal, |i, j| local_cols[i][calib[j].1]);
    let q_cal = &t_cal * &q_local * t_cal.transpose();
    // Columns of the covariance of the calibration parameters (ω, φ, κ for boresights) with
    // every reduced parameter (in the solver's coordinates): what reliability projects.
    let calib_cols: Vec<Vec<f64>> = (0..k_cal)
        .map(|i| {
            let mut v = vec![0.0; n];
            for j in 0..k_cal {
                let w = t_cal[(i, j)];
                if w != 0.0 {
                    v.iter_mut().zip(&local_cols[j]).for_each(|(a, b)| *a += w * b);
                }
            }
            v
        })
        .collect();
    let calib_var: Vec<f64> = (0..k_cal).map(|i| q_cal[(i, i)]).collect();
    let sd = |i: usize| s0 * q_cal[(i, i)].max(0.0).sqrt();
    let at = |b: usize| calib.iter().position(|c| c.2 == b).unwrap();
    let mut cameras: Vec<CameraCalibration> = Vec::with_capacity(n_cam);
    for cam in 0..n_cam {
        let la = prob.lever_arm(cam, x);
        let bs = prob.boresight(cam, x);
        let lever_arm_sigma_m = prob.lever_block[cam].map(|b| [0, 1, 2].map(|a| sd(at(b) + a)));
        let boresight_sigma_arcsec =
            prob.boresight_block[cam].map(|b| [0, 1, 2].map(|a| sd(at(b) + a) * ARCSEC_PER_RAD));
        let iopv = prob.iop(cam, x);
        let iop = IOP_NAMES
            .iter()
            .enumerate()
            .map(|(k, name)| {
                let sigma = prob.iop_block[cam].and_then(|b| {
                    let j = prob.iop_free[cam].iter().position(|&f| f == k)?;
                    Some(sd(at(b) + j))
                });
                (name.to_string(), iopv[k], sigma)
            })
            .collect();
        cameras.push(CameraCalibration {
            camera: block.camera_names[cam].clone(),
            lever_arm_m: [la[0], la[1], la[2]],
            lever_arm_sigma_m,
            boresight_deg: [bs[0].to_degrees(), bs[1].to_degrees(), wrap_two_pi(bs[2]).to_degrees()],
            boresight_sigma_arcsec,
            iop,
        });
    }
    let gnss_shifts: Vec<GnssShiftEstimate> = gnss_blocks
        .iter()
        .map(|&(k, b)| {
            let v = x.block(b);
            let i0 = at(b);
            let flight = prob.opts.gnss_shift == super::model::GnssShift::Flight;
            GnssShiftEstimate {
                strip: if flight { "flight".into() } else { block.strips[k].clone() },
                shift_m: [v[0], v[1], v[2]],
                shift_sigma_m: [0, 1, 2].map(|a| sd(i0 + a)),
                drift_m_per_s: (v.len() == 6).then(|| [v[3], v[4], v[5]]),
                drift_sigma_m_per_s: (v.len() == 6).then(|| [0, 1, 2].map(|a| sd(i0 + 3 + a))),
            }
        })
        .collect();
    let event_time_offset = prob.time_block.map(|b| EventTimeOffset { value_s: x.block(b)[0], sigma_s: sd(at(b)) });
    let calibration_correlation: Vec<Vec<f64>> = (0..k_cal)
        .map(|i| (0..k_cal).map(|j| q_cal[(i, j)] / (q_cal[(i, i)] * q_cal[(j, j)]).sqrt()).collect())
        .collect();
    // Weak parameters.
    for (cam, cal) in cameras.iter().enumerate() {
        let of = if block.is_rig() { format!(" of camera `{}`", block.camera_names[cam]) } else { String::new() };
        if let Some(s) = cal.lever_arm_sigma_m {
            for (a, v) in s.iter().enumerate() {
                if *v > 1.0 {
                    warnings.push(Warning::new(
                        WarningKind::PoorlyDetermined,
                        format!("lever arm {}{of} is poorly determined (σ = {v:.2} m)", ["x", "y", "z"][a]),
                    ));
                }
            }
        }
        if let Some(s) = cal.boresight_sigma_arcsec {
            for (a, v) in s.iter().enumerate() {
                if *v > 600.0 {
                    warnings.push(Warning::new(
                        WarningKind::PoorlyDetermined,
                        format!("boresight {}{of} is poorly determined (σ = {v:.0}\")", ["Δω", "Δφ", "Δκ"][a]),
                    ));
                }
            }
        }
    }
    let relative_orientation =
        if block.is_rig() { relative_orientations(prob, x, &calib, &q_local, s0) } else { Vec::new() };
    // The dense covariance with rotations as ω, φ, κ.
    let dense_opk = cov.dense.as_ref().map(|m| {
        let mut m = m.clone();
        for (o, t) in &rotations {
            let rows = t * m.rows(*o, 3);
            m.rows_mut(*o, 3).copy_from(&rows);
        }
        for (o, t) in &rotations {
            let cols = m.columns(*o, 3) * t.transpose();
            m.columns_mut(*o, 3).copy_from(&cols);
        }
        m
    });
    // Correlations among all reduced parameters (dense only).
    let (mean_abs_correlation, largest_correlations) = match &dense_opk {
        Some(m) => {
            let mut sum = 0.0;
            let mut cnt = 0usize;
            let mut top: Vec<(f64, usize, usize)> = Vec::new();
            for i in 0..n {
                for j in 0..i {
                    let r = m[(i, j)] / (m[(i, i)] * m[(j, j)]).sqrt();
                    sum += r.abs();
                    cnt += 1;
                    if r.abs() > 0.5 {
                        top.push((r, i, j));
                    }
                }
            }
            top.sort_by(|a, b| b.0.abs().total_cmp(&a.0.abs()));
            let named = top
                .iter()
                .take(10)
                .map(|(r, i, j)| {
                    let (bi, ci) = solver.block_of_reduced_column(*i);
                    let (bj, cj) = solver.block_of_reduced_column(*j);
                    Correlation { a: prob.param_name(bi, ci), b: prob.param_name(bj, cj), r: *r }
                })
                .collect();
            (Some(if cnt > 0 { sum / cnt as f64 } else { 0.0 }), named)
        }
        None => (None, Vec::new()),
    };
    // Images.
    let mut images = Vec::new();
    let mut image_offsets = Vec::new();
    for (i, b) in prob.image_block.iter().enumerate() {
        let Some(b) = *b else { continue };
        let (center, rc) = prob.camera_pose(i, x);
        let (pos, rb) = prob.body_pose(i, x);
        let o = solver.reduced_offset_of_block(b).unwrap();
        image_offsets.push(o);
        // The diagonal is in the selected inverse too: σ of every image at any size (its
        // rotation block turned to ω, φ, κ as the dense covariance is).
        let (sp, sa) = match &dense_opk {
            Some(m) => {
                let s = |c: usize| s0 * m[(o + c, o + c)].max(0.0).sqrt();
                (Some([s(0), s(1), s(2)]), Some([s(3) * ARCSEC_PER_RAD, s(4) * ARCSEC_PER_RAD, s(5) * ARCSEC_PER_RAD]))
            }
            None if cov.exact() => {
                let q = |a: usize, c: usize| cov.entry(o + a, o + c);
                let pos = [0, 1, 2].map(|c| s0 * q(c, c).max(0.0).sqrt());
                let q_rot = nalgebra::Matrix3::from_fn(|a, c| q(3 + a, 3 + c));
                let q_opk = match rotations.iter().find(|(ro, _)| *ro == o + 3) {
                    Some((_, t)) => t * q_rot * t.transpose(),
                    None => q_rot,
                };
                (Some(pos), Some([0, 1, 2].map(|a| s0 * q_opk[(a, a)].max(0.0).sqrt() * ARCSEC_PER_RAD)))
            }
            None => (None, None),
        };
        let opk = opk_from_rotation(&rc);
        let popk = opk_from_rotation(&rb);
        images.push(ImageResult {
            image: block.images[i].name.clone(),
            center_m: [center[0], center[1], center[2]],
            opk_deg: [opk[0].to_degrees(), opk[1].to_degrees(), opk[2].to_degrees()],
            sigma_position_m: sp,
            sigma_attitude_arcsec: sa,
            pos_m: [pos[0], pos[1], pos[2]],
            pos_opk_deg: [popk[0].to_degrees(), popk[1].to_degrees(), popk[2].to_degrees()],
        });
    }
    // The joint covariance of all image unknowns, when asked for (the two-step calibration's
    // datum error).
    let eop_covariance = match (&dense_opk, opts.keep_eop_covariance) {
        (Some(m), true) => {
            let n6 = 6 * image_offsets.len();
            let c = DMatrix::from_fn(n6, n6, |i, j| {
                s0 * s0 * m[(image_offsets[i / 6] + i % 6, image_offsets[j / 6] + j % 6)]
            });
            Some(EopCovariance { images: images.iter().map(|im| im.image.clone()).collect(), cov: c })
        }
        _ => None,
    };
    // Points (σ for all points with the dense or selected covariance, for check and control
    // points otherwise).
    let per_point = block.observations_per_point();
    let points: Vec<PointResult> = prob
        .point_block
        .iter()
        .enumerate()
        .map(|(p, &b)| {
            let pt = &block.points[p];
            let want = cov.exact() || pt.control.is_some();
            let sigma = want.then(|| {
                let q = if cov.exact() {
                    solver.point_covariance_from_entries(b, &|a, c| cov.entry(a, c)).0
                } else {
                    solver.point_covariance_solve(b, cov.lin)
                };
                [s0 * q[(0, 0)].sqrt(), s0 * q[(1, 1)].sqrt(), s0 * q[(2, 2)].sqrt()]
            });
            let v = x.vec3(b);
            PointResult {
                point: pt.name.clone(),
                role: pt.control.as_ref().map(|c| c.role.name()).unwrap_or("tie").to_string(),
                position_m: [v[0], v[1], v[2]],
                sigma_m: sigma,
                rays: per_point[p].len(),
            }
        })
        .collect();
    // Residual groups.
    // Group redundancies only where they are exact (dense or selected covariance).
    let redund = redund.filter(|_| cov.exact());
    let reliability = redund.as_deref().map(|rd| reliability(prob, solver, x, rd, &calib, &calib_cols, &calib_var));
    let mut groups: Vec<GroupStats> = Vec::new();
    let mut acc = |name: &str, unit: &str, k: usize, vals: Vec<f64>, dimn: usize| {
        let g = match groups.iter_mut().position(|g| g.group == name) {
            Some(i) => &mut groups[i],
            None => {
                groups.push(GroupStats {
                    group: name.into(),
                    count: 0,
                    rms: vec![0.0; dimn],
                    unit: unit.into(),
                    redundancy: redund.as_ref().map(|_| 0.0),
                });
                groups.last_mut().unwrap()
            }
        };
        g.count += 1;
        for (i, v) in vals.iter().enumerate().take(dimn) {
            g.rms[i] += v * v;
        }
        if let (Some(rd), Some(sum)) = (&redund, g.redundancy.as_mut()) {
            *sum += rd[k].iter().sum::<f64>();
        }
    };
    for (k, kind) in prob.kinds.iter().enumerate() {
        let mut r = vec![0.0; prob.residual_blocks()[k].dim];
        prob.evaluate(k, x, &mut r, None);
        match kind {
            ResidualKind::Image { obs } => {
                let s = block.observations[*obs].sigma_px;
                acc("image", "px", k, vec![r[0] * s, r[1] * s], 2)
            }
            ResidualKind::PosPosition { image } => {
                let v = block.images[*image].sigma_pos.unwhiten(&Vec3::new(r[0], r[1], r[2]));
                acc("pos_position", "m", k, vec![v[0], v[1], v[2]], 3)
            }
            ResidualKind::PosAttitude { image } => {
                let v = block.images[*image].sigma_att.unwhiten(&Vec3::new(r[0], r[1], r[2])) * ARCSEC_PER_RAD;
                acc("pos_attitude", "arcsec", k, vec![v[0], v[1], v[2]], 3)
            }
            ResidualKind::Control { point } => {
                let c = block.points[*point].control.as_ref().unwrap();
                let axes: Vec<usize> = (0..3).filter(|&a| c.role.constrained_axes()[a]).collect();
                let mut v = vec![0.0; 3];
                for (i, &a) in axes.iter().enumerate() {
                    v[a] = r[i] * c.sigma_m[a];
                }
                acc("control", "m", k, v, 3)
            }
            ResidualKind::LeverArmPrior { .. } => acc("lever_arm_prior", "σ", k, r.clone(), 3),
            ResidualKind::BoresightPrior { .. } => acc("boresight_prior", "σ", k, r.clone(), 3),
        }
    }
    for g in &mut groups {
        for v in &mut g.rms {
            *v = (*v / g.count.max(1) as f64).sqrt();
        }
    }
    let chi2 = cost;
    let (lo, hi) = if dof > 0 {
        (chi2_quantile(dof as f64, -1.959964), chi2_quantile(dof as f64, 1.959964))
    } else {
        (f64::NAN, f64::NAN)
    };
    let solve_ms = t0.elapsed().as_secs_f64() * 1e3;
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    if !finite(&[sigma0])
        || cameras.iter().any(|c| !finite(&c.lever_arm_m) || !finite(&c.boresight_deg))
        || points.iter().any(|p| !finite(&p.position_m))
        || images.iter().any(|i| !finite(&i.center_m) || !finite(&i.opk_deg))
    {
        warnings
            .push(Warning::new(WarningKind::Diverged, "non-finite values in the solution: the adjustment diverged"));
    }
    let mut quality_flags = Vec::new();
    if sigma0 > SIGMA0_SUSPECT {
        quality_flags.push(format!(
            "σ̂0 = {sigma0:.2}: the residuals are {sigma0:.1}× the a-priori σ — the a-priori σ are too small or the data hold undetected blunders; the estimates of this run are suspect"
        ));
    }
    let image_obs_before = block.observations.len() + rejected.len();
    if rejected.len() as f64 > REJECTED_SUSPECT * image_obs_before as f64 {
        quality_flags.push(format!(
            "{} of {image_obs_before} image observations ({:.0}%) were rejected as blunders",
            rejected.len(),
            100.0 * rejected.len() as f64 / image_obs_before.max(1) as f64
        ));
    }
    IsoResult {
        method: prob.opts.method,
        sigma0,
        sigma0_mm: sigma0 * sigma_img_mm,
        dof,
        observations: n_obs,
        unknowns: n_unk,
        chi2,
        chi2_lower: lo,
        chi2_upper: hi,
        chi2_pass: chi2 >= lo && chi2 <= hi,
        lever_arm_m: cameras[0].lever_arm_m,
        lever_arm_sigma_m: cameras[0].lever_arm_sigma_m,
        boresight_deg: cameras[0].boresight_deg,
        boresight_sigma_arcsec: cameras[0].boresight_sigma_arcsec,
        iop: cameras[0].iop.clone(),
        cameras: if block.is_rig() { cameras } else { Vec::new() },
        relative_orientation,
        gnss_shifts,
        event_time_offset,
        calibration_names: calib.iter().map(|c| c.0.clone()).collect(),
        calibration_correlation,
        mean_abs_correlation,
        largest_correlations,
        images,
        points,
        groups,
        rejected,
        warnings,
        quality_flags,
        iterations,
        termination,
        solve_ms,
        selected_inverse_ms: cov.selected_ms,
        ms_per_iteration: if iter_ms.is_empty() {
            0.0
        } else {
            iter_ms.iter().map(|i| i.iter_ms).sum::<f64>() / iter_ms.len() as f64
        },
        solver_phases: PhaseTimes::mean(iter_ms),
        outlier_test: OutlierTest::Baarda,
        variance_components: Vec::new(),
        reliability,
        eop_covariance,
    }
}

/// Per rotation block (exposures and boresights): the reduced offset of its rotation vector
/// and `T = ∂(ω,φ,κ)/∂δ` at `x` (identity within 0.06° of gimbal lock).
fn rotation_transforms(
    prob: &IsoProblem,
    solver: &Solver<IsoProblem>,
    x: &Params,
) -> Vec<(usize, nalgebra::Matrix3<f64>)> {
    (0..prob.param_dims().len())
        .filter_map(|b| {
            let ro = prob.rotation_offset(b)?;
            let o = solver.reduced_offset_of_block(b)?;
            let opk = opk_from_rotation(&prob.rotation(b, x));
            let t = crate::geometry::opk_from_right_perturbation(&opk).unwrap_or_else(nalgebra::Matrix3::identity);
            Some((o + ro, t))
        })
        .collect()
}

/// The relative orientation of every other camera of a rig to the reference camera, its σ by
/// central differences through the mountings and their covariance `q_local` (in the solver's
/// coordinates, rows and columns as `calib`), scaled by `s0`.
fn relative_orientations(
    prob: &IsoProblem,
    x: &Params,
    calib: &[(String, usize, usize)],
    q_local: &DMatrix<f64>,
    s0: f64,
) -> Vec<RelativeOrientation> {
    use crate::geometry::{exp_so3, log_so3};
    let block = prob.block;
    let relative = |p0: Vec3, b0: nalgebra::Matrix3<f64>, pc: Vec3, bc: nalgebra::Matrix3<f64>| {
        let r = b0.transpose() * bc;
        (r, p0 - r * pc)
    };
    let used = |c: usize| block.images.iter().zip(&prob.image_block).any(|(im, b)| im.camera == c && b.is_some());
    let mut out = Vec::new();
    for cam in 1..block.cameras.len() {
        if !used(cam) || !used(0) {
            continue;
        }
        let (p0, b0, pc, bc) = (
            prob.lever_arm(0, x),
            prob.boresight_rotation(0, x),
            prob.lever_arm(cam, x),
            prob.boresight_rotation(cam, x),
        );
        let (r, off) = relative(p0, b0, pc, bc);
        // The estimated components: (calib index, which of the four, axis).
        let mut free = Vec::new();
        for (which, b) in
            [prob.lever_block[0], prob.boresight_block[0], prob.lever_block[cam], prob.boresight_block[cam]]
                .iter()
                .enumerate()
        {
            if let Some(b) = b {
                let i0 = calib.iter().position(|c| c.2 == *b).expect("calibration block");
                free.extend((0..3).map(|a| (i0 + a, which, a)));
            }
        }
        let (mut rot_sigma, mut off_sigma) = (None, None);
        if !free.is_empty() {
            let h = 1e-6;
            let mut jac = DMatrix::<f64>::zeros(6, free.len());
            for (j, &(_, which, a)) in free.iter().enumerate() {
                let eval = |sign: f64| {
                    let mut v = Vec3::zeros();
                    v[a] = sign * h;
                    let (mut q0, mut c0, mut qc, mut cc) = (p0, b0, pc, bc);
                    match which {
                        0 => q0 += v,
                        1 => c0 *= exp_so3(&v),
                        2 => qc += v,
                        _ => cc *= exp_so3(&v),
                    }
                    let (rr, oo) = relative(q0, c0, qc, cc);
                    (log_so3(&(r.transpose() * rr)), oo)
                };
                let ((rp, op), (rm, om)) = (eval(1.0), eval(-1.0));
                for i in 0..3 {
                    jac[(i, j)] = (rp[i] - rm[i]) / (2.0 * h);
                    jac[(3 + i, j)] = (op[i] - om[i]) / (2.0 * h);
                }
            }
            let q = DMatrix::from_fn(free.len(), free.len(), |i, j| q_local[(free[i].0, free[j].0)]);
            let c = &jac * q * jac.transpose() * (s0 * s0);
            let t = crate::geometry::opk_from_right_perturbation(&opk_from_rotation(&r))
                .unwrap_or_else(nalgebra::Matrix3::identity);
            let c_rot = t * c.fixed_view::<3, 3>(0, 0) * t.transpose();
            rot_sigma = Some([0, 1, 2].map(|a| c_rot[(a, a)].max(0.0).sqrt() * ARCSEC_PER_RAD));
            off_sigma = Some([0, 1, 2].map(|a| c[(3 + a, 3 + a)].max(0.0).sqrt()));
        }
        let a = opk_from_rotation(&r);
        out.push(RelativeOrientation {
            camera: block.camera_names[cam].clone(),
            reference: block.camera_names[0].clone(),
            rotation_deg: [a[0].to_degrees(), a[1].to_degrees(), a[2].to_degrees()],
            rotation_sigma_arcsec: rot_sigma,
            offset_m: [off[0], off[1], off[2]],
            offset_sigma_m: off_sigma,
        });
    }
    out
}

impl IsoResult {
    /// The mounting of each camera: a rig's `cameras`, or one unnamed entry (without IOP)
    /// holding the top-level mounting of a single-camera result.
    pub fn camera_calibrations(&self) -> std::borrow::Cow<'_, [CameraCalibration]> {
        if !self.cameras.is_empty() {
            return std::borrow::Cow::Borrowed(&self.cameras);
        }
        std::borrow::Cow::Owned(vec![CameraCalibration {
            camera: String::new(),
            lever_arm_m: self.lever_arm_m,
            lever_arm_sigma_m: self.lever_arm_sigma_m,
            boresight_deg: self.boresight_deg,
            boresight_sigma_arcsec: self.boresight_sigma_arcsec,
            iop: Vec::new(),
        }])
    }
}

/// Covariance of the mounting `[lever arm x y z (m), boresight Δω Δφ Δκ (rad)]` of a result,
/// from its σ and the correlation matrix of its calibration parameters; zero rows for
/// parameters held fixed. For propagating the calibration into DG.
pub fn mounting_covariance(r: &IsoResult) -> nalgebra::Matrix6<f64> {
    let m = rig_mounting_covariance(r);
    nalgebra::Matrix6::from_iterator(m.view((0, 0), (6, 6)).iter().copied())
}

/// The joint covariance of every camera's mounting of a rig result (`6 × cameras` square,
/// camera by camera in the order of `r.cameras`), from their σ and the correlations of the
/// calibration parameters (named with the camera, "lever arm x (nir)"); for a single camera
/// that of [`mounting_covariance`]. Zero rows for parameters held fixed.
pub fn rig_mounting_covariance(r: &IsoResult) -> DMatrix<f64> {
    let cams = r.camera_calibrations();
    let n = 6 * cams.len();
    let mut sigma = vec![0.0; n];
    let mut at: Vec<Option<usize>> = vec![None; n];
    let names = ["lever arm x", "lever arm y", "lever arm z", "boresight Δω", "boresight Δφ", "boresight Δκ"];
    for (k, c) in cams.iter().enumerate() {
        let suffix = if r.cameras.is_empty() { String::new() } else { format!(" ({})", c.camera) };
        for (i, name) in names.iter().enumerate() {
            at[6 * k + i] = r.calibration_names.iter().position(|n| *n == format!("{name}{suffix}"));
            sigma[6 * k + i] = match i {
                0..=2 => c.lever_arm_sigma_m.map_or(0.0, |s| s[i]),
                _ => c.boresight_sigma_arcsec.map_or(0.0, |s| s[i - 3] / ARCSEC_PER_RAD),
            };
        }
    }
    DMatrix::from_fn(n, n, |i, j| {
        let rho = match (at[i], at[j]) {
            _ if i == j => 1.0,
            (Some(a), Some(b)) => r.calibration_correlation.get(a).and_then(|row| row.get(b)).copied().unwrap_or(0.0),
            _ => 0.0,
        };
        sigma[i] * sigma[j] * if rho.is_finite() { rho } else { 0.0 }
    })
}

/// The camera with the IOP an ISO run estimated.
pub fn calibrated_camera(base: &crate::geometry::Camera, r: &IsoResult) -> crate::geometry::Camera {
    calibrated_camera_from(base, &r.iop)
}

/// Every camera of `block` with the run's IOP: a rig's each from its `cameras` entry, a single
/// camera from the run's `iop`.
pub fn calibrated_cameras(block: &Block, r: &IsoResult) -> Vec<crate::geometry::Camera> {
    if !block.is_rig() {
        return vec![calibrated_camera(block.camera(), r)];
    }
    block.cameras.iter().zip(&r.cameras).map(|(c, k)| calibrated_camera_from(c, &k.iop)).collect()
}

/// `base` with the IOP values of `iop` (as in [`IsoResult::iop`]).
pub fn calibrated_camera_from(
    base: &crate::geometry::Camera,
    iop: &[(String, f64, Option<f64>)],
) -> crate::geometry::Camera {
    let mut cam = base.clone();
    let mut v = cam.iop_vector();
    for (i, (_, value, _)) in iop.iter().enumerate().take(8) {
        v[i] = *value;
    }
    cam.set_iop_vector(&v);
    cam
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simulate::{iso_options, simulate, BlockSpec};

    /// The nested-dissection ordering from the POS layout gives AMD's solution (a different
    /// elimination order of the same system).
    #[test]
    fn nested_dissection_ordering_gives_the_amd_solution() {
        let spec = BlockSpec::preset("habib2010").unwrap();
        let sim = simulate(&spec);
        let block = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec).unwrap();
        let mut opts = iso_options(&spec, Method::Method2);
        let ra = run_iso(&block, &opts).unwrap();
        opts.ordering = Ordering::NestedDissection;
        let rn = run_iso(&block, &opts).unwrap();
        for a in 0..3 {
            assert!((ra.lever_arm_m[a] - rn.lever_arm_m[a]).abs() < 1e-7, "{:?} {:?}", ra.lever_arm_m, rn.lever_arm_m);
            assert!((ra.boresight_deg[a] - rn.boresight_deg[a]).abs() * 3600.0 < 1e-4);
            let (sa, sn) = (ra.lever_arm_sigma_m.unwrap()[a], rn.lever_arm_sigma_m.unwrap()[a]);
            assert!((sa - sn).abs() < 1e-9 * sa);
        }
        assert!((ra.sigma0 - rn.sigma0).abs() < 1e-9 * ra.sigma0);
        // The order is a permutation of every reduced column (the factorisation checks it).
        let prob = IsoProblem::new(&block, opts.model.clone());
        let s = Solver::with_ordering(&prob, Ordering::NestedDissection).unwrap();
        assert_eq!(s.reduced_dim(), Solver::new(&prob).unwrap().reduced_dim());
    }

    /// The iterative Schur solver (PCG, block-Jacobi, inexact forcing) reaches the direct
    /// solver's minimum on `small` and `habib2010` (both methods; Method 2 with a common IOP
    /// block coupled with every image), and `run_iso` with it gives the direct run's mounting.
    #[test]
    fn iterative_schur_reaches_the_direct_minimum() {
        use crate::adjust::lsq::LinearSolver;
        for (preset, method) in [("small", Method::Method1), ("small", Method::Method2), ("habib2010", Method::Method2)]
        {
            let spec = BlockSpec::preset(preset).unwrap();
            let sim = simulate(&spec);
            let block =
                sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec).unwrap();
            let mut opts = iso_options(&spec, method);
            if method == Method::Method2 {
                opts.model.mounts[0].estimate_iop = [true, true, true, false, false, false, false, false];
            }
            let prob = IsoProblem::new(&block, opts.model.clone());
            let poses =
                dg::poses_from_pos(&block, &[(opts.model.mount(0).lever_arm_m, opts.model.mount(0).boresight_rad)]);
            let start: Vec<Vec3> = dg::intersect_all(&block, &block.cameras, &poses)
                .iter()
                .map(|p| p.as_ref().map(|p| Vec3::from(p.position_m)).unwrap_or(Vec3::zeros()))
                .collect();
            let solve = |linear_solver: LinearSolver, forcing: Forcing, cg_matrix: CgMatrix| {
                let mut solver = Solver::new(&prob).unwrap();
                let mut x = prob.initial_params(&start);
                let o = SolverOptions { linear_solver, forcing, cg_matrix, max_iterations: 200, ..Default::default() };
                let s = solver.solve(&mut x, &o).unwrap();
                (x, s)
            };
            let (xd, sd) = solve(LinearSolver::Direct, Forcing::Tightening, CgMatrix::F64);
            // The CG's products from the f32 copy of S (the default) and from f64.
            for (forcing, cg_matrix) in [
                (Forcing::Tightening, CgMatrix::F32),
                (Forcing::Tightening, CgMatrix::F64),
                (Forcing::Constant, CgMatrix::F32),
            ] {
                let (xi, si) = solve(LinearSolver::IterativeSchur, forcing, cg_matrix);
                let cg: usize = si.iterations.iter().map(|i| i.cg_iterations).sum();
                assert!(si.converged && sd.converged, "{preset}: {} / {}", si.termination, sd.termination);
                assert!(cg > 0 && sd.iterations.iter().all(|i| i.cg_iterations == 0));
                let rel_cost = (si.final_cost - sd.final_cost).abs() / sd.final_cost;
                let scale = xd.values.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                // Relative to each parameter's own size, blocks of ground coordinates counted at the
                // size of the block (a coordinate near 0 has no relative precision of its own).
                let worst = prob
                    .param_dims()
                    .iter()
                    .enumerate()
                    .map(|(b, _)| {
                        let (d, i) = (xd.block(b), xi.block(b));
                        let size = d.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-3 * scale).max(1.0);
                        d.iter().zip(i).map(|(a, c)| (a - c).abs() / size).fold(0.0f64, f64::max)
                    })
                    .fold(0.0f64, f64::max);
                eprintln!(
                    "{preset} {method:?} {forcing:?} {cg_matrix:?}: cost {:.12e} vs {:.12e} (rel {rel_cost:.1e}), \
                     worst parameter rel {worst:.1e}, {} vs {} LM iterations, {cg} CG iterations",
                    si.final_cost,
                    sd.final_cost,
                    si.iterations.len(),
                    sd.iterations.len()
                );
                assert!(
                    rel_cost <= 1e-9,
                    "{preset} {method:?} {forcing:?} {cg_matrix:?}: cost differs by {rel_cost:e}"
                );
                // The constant forcing's last steps stay inexact, so the LM stops (at a relative
                // cost change of 1e-10) a few 1e-6 from the minimum (measured: 2.6e-6 on `small`,
                // Method 2); the tightening one lands within 2e-7. Hence it is the default.
                let tol = if forcing == Forcing::Tightening { 1e-6 } else { 1e-5 };
                assert!(worst <= tol, "{preset} {method:?} {forcing:?} {cg_matrix:?}: parameters differ by {worst:e}");
            }
        }
        let spec = BlockSpec::preset("small").unwrap();
        let sim = simulate(&spec);
        let block = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec).unwrap();
        let mut opts = iso_options(&spec, Method::Method2);
        let rd = run_iso(&block, &opts).unwrap();
        opts.linear_solver = LinearSolver::IterativeSchur;
        let ri = run_iso(&block, &opts).unwrap();
        // run_iso's tolerances (the robust pass stops at a relative cost change of 1e-4, the
        // plain one at 1e-10) leave differences far below the σ.
        let (ld, li) = (rd.lever_arm_m, ri.lever_arm_m);
        let (ls, bs) = (rd.lever_arm_sigma_m.unwrap(), rd.boresight_sigma_arcsec.unwrap());
        for a in 0..3 {
            assert!((ld[a] - li[a]).abs() < 1e-3 * ls[a], "lever arm {ld:?} vs {li:?}, σ {ls:?}");
            assert!((rd.boresight_deg[a] - ri.boresight_deg[a]).abs() * 3600.0 < 1e-3 * bs[a], "boresight");
        }
        assert_eq!(rd.rejected.len(), ri.rejected.len());
    }

    /// The selected inverse of the reduced system gives the dense covariance's redundancy
    /// number for every scalar observation (image, POS, control, priors), so Σ r is the degrees
    /// of freedom at any size; the old large-block path (the point block alone) does not.
    #[test]
    fn selected_inverse_gives_the_dense_redundancy_numbers() {
        for (method, estimate_iop) in [(Method::Method1, false), (Method::Method2, true)] {
            let spec = BlockSpec::preset("small").unwrap();
            let sim = simulate(&spec);
            let block =
                sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec).unwrap();
            let mut opts = iso_options(&spec, method);
            if estimate_iop {
                // c, x_p, y_p: an IOP block coupled with every image.
                opts.model.mounts[0].estimate_iop = [true, true, true, false, false, false, false, false];
                opts.model.mounts[0].lever_arm_sigma_m = Some(Vec3::repeat(1.0));
            }
            let prob = IsoProblem::new(&block, opts.model.clone());
            let mut solver = Solver::new(&prob).unwrap();
            let truth: Vec<Vec3> = block
                .points
                .iter()
                .map(|p| Vec3::from(sim.truth.points.iter().find(|t| t.point == p.name).unwrap().position_m))
                .collect();
            let mut x = prob.initial_params(&truth);
            solver.solve(&mut x, &SolverOptions::default()).unwrap();
            let lin = solver.linearize(&x, None).unwrap();
            let n = solver.reduced_dim();
            let dense = Cov::new(&lin, n, n, true);
            let selected = Cov::new(&lin, n, n - 1, true);
            let approximate = Cov::new(&lin, n, n - 1, false);
            assert!(dense.dense.is_some() && selected.selected.is_some() && !approximate.exact());
            let rd = redundancy_numbers(&prob, &solver, &dense, &x);
            let rs = redundancy_numbers(&prob, &solver, &selected, &x);
            let ra = redundancy_numbers(&prob, &solver, &approximate, &x);
            let mut worst = 0.0f64;
            let mut worst_approx = 0.0f64;
            for k in 0..rd.len() {
                for i in 0..rd[k].len() {
                    worst = worst.max((rd[k][i] - rs[k][i]).abs());
                    worst_approx = worst_approx.max((rd[k][i] - ra[k][i]).abs());
                }
            }
            let n_obs: usize = prob.residual_blocks().iter().map(|r| r.dim).sum();
            let dof = (n_obs - prob.param_dims().iter().sum::<usize>()) as f64;
            let sum = |r: &[Vec<f64>]| r.iter().flatten().sum::<f64>();
            eprintln!(
                "{method:?}: reduced dim {n}, |r_dense − r_selected| ≤ {worst:.2e}, approximate path off by {worst_approx:.3}; Σ r {:.9} / {:.9} (dof {dof})",
                sum(&rd),
                sum(&rs)
            );
            assert!(worst <= 1e-9, "{method:?}: redundancy numbers differ by {worst:e}");
            assert!(worst_approx > 1e-2, "{method:?}: the point-block approximation should differ");
            assert!((sum(&rd) - dof).abs() <= 1e-9 * dof, "dense Σ r {} vs dof {dof}", sum(&rd));
            assert!((sum(&rs) - dof).abs() <= 1e-6 * dof, "selected Σ r {} vs dof {dof}", sum(&rs));
            // The entries themselves: the reduced diagonal and the mounting block.
            let cols: Vec<usize> = (0..n).collect();
            for &a in &cols {
                let d = dense.entry(a, a);
                assert!((selected.entry(a, a) - d).abs() <= 1e-10 * d, "Q[{a},{a}]");
            }
            // Every point's covariance by the forward solve over the factor's reach (the path
            // above the dense size) equals the dense inverse's.
            for &b in &prob.point_block {
                let want = solver.point_covariance_from_entries(b, &|a, c| dense.entry(a, c)).0;
                let got = solver.point_covariance_solve(b, &lin);
                let worst = (got - want).abs().max();
                assert!(worst <= 1e-10 * want.abs().max(), "{method:?}: point block {b}: {got} vs {want}");
            }
        }
    }
}
