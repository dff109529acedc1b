//! Residual blocks of Integrated Sensor Orientation (paper Eq. 1–4), with analytic Jacobians,
//! for one camera or a rig of several on one GNSS/INS.
//!
//! * Method 1: the unknowns of an exposure are the EOP `[X_o, R_c]` of its lead frame (the
//!   frame of its lowest-numbered camera); collinearity (Eq. 1) for every observation; POS
//!   position (Eq. 2) and attitude (Eq. 3) as weighted observation equations tying that EOP
//!   and the lead camera's lever arm and boresight together. The other frames of a rig's
//!   exposure follow through the mountings: `R_c' = R_c·B_ℓᵀ·B_c'`,
//!   `X_o' = X_o + R_c·P_ℓ − R_c'·P_c'`.
//! * Method 2: the unknowns of an exposure are the POS `[X_pos, R_b]` of the body with direct
//!   weighted observations; collinearity written through POS and each camera's lever arm and
//!   boresight (Eq. 4).
//!
//! Both are the same model in two parametrisations, so their minima coincide.
//!
//! Rotations are unknowns on the manifold: a parameter block holds the rotation vector `r` of
//! `R = R_ref·exp(r)` about a fixed reference (its start), a step `δ` composes on the right,
//! `R·exp(δ)` ([`Problem::retract`]), and Jacobians are taken with respect to `δ`. No attitude
//! is singular (a side-looking camera has φ = ±90°); ω, φ, κ are only an input and output
//! format. Attitude residuals are rotation vectors `log(R_obsᵀ R)`, so κ near ±180° cannot
//! wrap.

use nalgebra::SMatrix;

use super::lsq::{Params, Problem, ResidualBlock};
use crate::block::Block;
use crate::geometry::{
    distortion, distortion_derivatives, exp_so3, log_so3, opk_from_rotation, rotation_opk, skew,
    so3_right_jacobian_inv, Mat3, Vec3,
};

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Method1,
    Method2,
}

impl Method {
    pub fn key(self) -> &'static str {
        match self {
            Method::Method1 => "method1",
            Method::Method2 => "method2",
        }
    }
}

/// A prior on a 3-vector parameter: value and σ per component.
#[derive(Clone, Copy, Debug)]
pub struct Prior3 {
    pub value: Vec3,
    pub sigma: Vec3,
}

/// How one camera's mounting parameters and IOP enter.
#[derive(Clone, Debug)]
pub struct Mount {
    /// Nominal lever arm (m, camera frame: from the perspective centre to the POS reference
    /// point) and boresight ω, φ, κ of `R_c^b` (rad): the start, and the prior's value.
    pub lever_arm_m: Vec3,
    pub boresight_rad: Vec3,
    pub estimate_lever_arm: bool,
    pub estimate_boresight: bool,
    /// σ (m) of a lever-arm prior; `None` = free.
    pub lever_arm_sigma_m: Option<Vec3>,
    /// σ (rad) of a boresight prior (a rotation about each camera axis); `None` = free.
    pub boresight_sigma_rad: Option<Vec3>,
    /// Which of `[c, xp, yp, k1, k2, k3, p1, p2]` are unknowns.
    pub estimate_iop: [bool; 8],
}

/// Systematic GNSS position errors estimated in the POS position equations (`[iso]
/// gnss_shift`): `X_obs = X + s + d·(t − t̄)`, per flight or per strip.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GnssShift {
    #[default]
    None,
    /// One shift for the whole flight.
    Flight,
    /// One shift per strip.
    Strip,
    /// A shift and a linear drift in time per strip (`t̄` the strip's mean time).
    StripDrift,
}

impl GnssShift {
    pub fn is_none(&self) -> bool {
        *self == GnssShift::None
    }
}

/// How the mounting parameters and IOP enter.
#[derive(Clone, Debug)]
pub struct ModelOptions {
    pub method: Method,
    /// One per camera of the block, the reference camera first; a single entry serves every
    /// camera.
    pub mounts: Vec<Mount>,
    /// Whether POS observations enter at all (false: classical AT for two-step calibration).
    pub use_pos: bool,
    pub gnss_shift: GnssShift,
    /// Estimate the camera event time offset Δt (s): the frame was exposed Δt after the POS
    /// record's time, so the POS misses `v·Δt` (v from the trajectory).
    pub event_time_offset: bool,
}

impl ModelOptions {
    pub fn single(method: Method, mount: Mount) -> Self {
        Self { method, mounts: vec![mount], use_pos: true, gnss_shift: GnssShift::None, event_time_offset: false }
    }
    /// The mounting options of camera `c`.
    pub fn mount(&self, c: usize) -> &Mount {
        &self.mounts[c.min(self.mounts.len() - 1)]
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResidualKind {
    Image {
        obs: usize,
    },
    /// POS of an exposure, given with its lead frame `image`.
    PosPosition {
        image: usize,
    },
    PosAttitude {
        image: usize,
    },
    Control {
        point: usize,
    },
    LeverArmPrior {
        camera: usize,
    },
    BoresightPrior {
        camera: usize,
    },
}

type M36 = SMatrix<f64, 3, 6>;

/// How a frame's pose moves with one parameter block `block`: `∂X_o/∂θ` and `∂ω/∂θ`, where
/// `R_c·exp(ω)` is the perturbed rotation (the first `dims[block]` columns are used).
struct PosePart {
    block: usize,
    d_center: M36,
    d_rotation: M36,
}

/// The factor of an observation's Jacobian on one pose block that does not depend on the
/// point: with `d = R_cᵀ(X − X_o)`, `∂d/∂θ = [I | [d]×] · M`, `M = [−R_cᵀ·∂X_o/∂θ ; ∂ω/∂θ]`
/// (6 × `dim`). `m_rows[q]` is row `q` of `M`, its columns past `dim` unused (rows, so that an
/// observation's columns `g · M` are six whole-row updates the compiler vectorises).
#[derive(Clone, Debug, PartialEq)]
struct PoseFactor {
    block: usize,
    dim: usize,
    m_rows: [[f64; 6]; 6],
}

/// The pose factors of a frame's pose parts, given `R_cᵀ`.
fn pose_factors(rct: &Mat3, parts: &[PosePart], dims: &[usize]) -> Vec<PoseFactor> {
    parts
        .iter()
        .map(|p| {
            let a = -rct * p.d_center;
            let mut m_rows = [[0.0; 6]; 6];
            for c in 0..a.ncols() {
                for k in 0..3 {
                    m_rows[k][c] = a[(k, c)];
                    m_rows[3 + k][c] = p.d_rotation[(k, c)];
                }
            }
            PoseFactor { block: p.block, dim: dims[p.block], m_rows }
        })
        .collect()
}

/// An image residual's columns `g · M` on the pose block of `f`, from `col` in its two
/// Jacobian rows (`g`: the rows' `∂r/∂d · [I | [d]×]`).
#[inline(always)]
fn put_pose_part(g: &[[f64; 6]; 2], f: &PoseFactor, col: usize, j0: &mut [f64], j1: &mut [f64]) {
    let (mut a, mut b) = ([0.0; 6], [0.0; 6]);
    for (q, m) in f.m_rows.iter().enumerate() {
        for c in 0..6 {
            a[c] += g[0][q] * m[c];
            b[c] += g[1][q] * m[c];
        }
    }
    j0[col..col + f.dim].copy_from_slice(&a[..f.dim]);
    j1[col..col + f.dim].copy_from_slice(&b[..f.dim]);
}

/// A frame's pose at some parameter values and, per pose part, its [`PoseFactor`].
struct FramePoseMemo {
    problem: u64,
    image: usize,
    /// The exact bits of every value the pose depends on; `None` where they do not fit a
    /// [`MemoKey`] (the entry is then made again at every call: right, only slower).
    key: Option<MemoKey>,
    center: Vec3,
    rotation: Mat3,
    parts: Option<Vec<PoseFactor>>,
}

/// Most spans and values a [`MemoKey`] holds: an exposure (6) and up to four mounting
/// blocks (3 each; Method 1's non-lead frames depend on two cameras' mountings).
const MEMO_SPANS: usize = 5;
const MEMO_VALUES: usize = 24;

/// Where the blocks a frame's pose depends on sit in the parameter vector (`start, len`,
/// adjacent blocks merged into one span) and the bits of their values, span after span.
/// Held inline, so that checking an entry (once per observation) reads no heap.
#[derive(Clone, Copy)]
struct MemoKey {
    spans: [(u32, u32); MEMO_SPANS],
    n_spans: usize,
    bits: [u64; MEMO_VALUES],
}

impl MemoKey {
    /// The key of the value runs `runs` (`start..end` in `x.values`), or `None` where they
    /// do not fit.
    fn new(runs: impl Iterator<Item = (usize, usize)>, x: &Params) -> Option<Self> {
        let mut key = MemoKey { spans: [(0, 0); MEMO_SPANS], n_spans: 0, bits: [0; MEMO_VALUES] };
        let mut at = 0;
        for (s, e) in runs {
            let v = x.values.get(s..e)?;
            key.bits.get_mut(at..at + v.len())?.iter_mut().zip(v).for_each(|(k, v)| *k = v.to_bits());
            at += v.len();
            let (s32, len32) = (u32::try_from(s).ok()?, u32::try_from(e - s).ok()?);
            match key.n_spans {
                n if n > 0 && key.spans[n - 1].0 + key.spans[n - 1].1 == s32 => key.spans[n - 1].1 += len32,
                n => {
                    *key.spans.get_mut(n)? = (s32, len32);
                    key.n_spans += 1;
                }
            }
        }
        Some(key)
    }

    /// Whether `x` holds exactly this key's bits. Every value is compared without a branch
    /// on each; a span of six (an exposure, or a lever arm next to its boresight) is
    /// compared at its size known to the compiler.
    #[inline(always)]
    fn matches(&self, x: &Params) -> bool {
        let mut at = 0;
        let mut diff = 0u64;
        for &(s, len) in &self.spans[..self.n_spans.min(MEMO_SPANS)] {
            let (s, len) = (s as usize, len as usize);
            let (Some(v), Some(k)) = (x.values.get(s..s + len), self.bits.get(at..at + len)) else { return false };
            if let (Ok(v), Ok(k)) = (<&[f64; 6]>::try_from(v), <&[u64; 6]>::try_from(k)) {
                for i in 0..6 {
                    diff |= v[i].to_bits() ^ k[i];
                }
            } else {
                for (v, k) in v.iter().zip(k) {
                    diff |= v.to_bits() ^ k;
                }
            }
            at += len;
        }
        diff == 0
    }
}

/// Entries of the per-thread frame-pose memo (direct-mapped by image index).
const FRAME_POSE_MEMO: usize = 16384;

thread_local! {
    /// The frame poses this thread evaluated last. A frame is observed by dozens to hundreds
    /// of points: its pose (two exponential maps) and its pose parts are computed once per
    /// thread and parameter value instead of once per observation. An entry is keyed by the
    /// problem's identity, the image and the exact bits of every block the pose depends on,
    /// so a stale or colliding entry is never used.
    static FRAME_POSES: std::cell::RefCell<Vec<Option<FramePoseMemo>>> = const { std::cell::RefCell::new(Vec::new()) };
}

static FOLD_DISABLED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Switches the folding of Method 2's mounting ([`IsoProblem`]'s `derived_links`) off or
/// back on for this process, for side-by-side timing of one block (`AB=1` in the
/// `iso_scale` example); `ISOPIPE_NO_FOLD` in the environment switches it off too. The results
/// agree either way (to rounding).
pub fn set_fold_enabled(enabled: bool) {
    FOLD_DISABLED.store(!enabled, std::sync::atomic::Ordering::Relaxed);
}

fn fold_enabled() -> bool {
    !FOLD_DISABLED.load(std::sync::atomic::Ordering::Relaxed) && std::env::var_os("ISOPIPE_NO_FOLD").is_none()
}

/// Identities of [`IsoProblem`]s, for the frame-pose memo.
static NEXT_PROBLEM_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// The ISO least-squares problem over a block.
pub struct IsoProblem<'b> {
    pub block: &'b Block,
    pub opts: ModelOptions,
    dims: Vec<usize>,
    elim: Vec<bool>,
    residuals: Vec<ResidualBlock>,
    pub kinds: Vec<ResidualKind>,
    /// Image index → the parameter block of its exposure (None: image not adjusted).
    pub image_block: Vec<Option<usize>>,
    /// Image index → the lead image of its exposure (Method 1's EOP are the lead frame's).
    pub lead_image: Vec<Option<usize>>,
    pub point_block: Vec<usize>,
    /// Per camera.
    pub lever_block: Vec<Option<usize>>,
    pub boresight_block: Vec<Option<usize>>,
    pub iop_block: Vec<Option<usize>>,
    /// Per camera: indices into `[c, xp, yp, k1..p2]` of its IOP block's components.
    pub iop_free: Vec<Vec<usize>>,
    /// Per strip: the block of its GNSS shift (and drift); one block for all with a flight
    /// shift.
    pub shift_block: Vec<Option<usize>>,
    /// Per strip: the mean time of its exposures (s), the origin of its drift.
    strip_mid_time: Vec<f64>,
    /// The event time offset Δt (s).
    pub time_block: Option<usize>,
    /// Per parameter block: where its rotation vector starts, and its reference rotation.
    rotation_at: Vec<Option<usize>>,
    rotation_ref: Vec<Mat3>,
    /// This problem's identity in the frame-pose memo (unique per construction; the problem
    /// does not change after it).
    memo_id: u64,
    /// Per observation whose camera's IOP is not adjusted, its [`MeasuredPhoto`] (the same at
    /// every parameter value, so made once); `None` where the IOP is adjusted.
    measured: Vec<Option<MeasuredPhoto>>,
}

/// An observation's measured photo coordinates (mm) relative to the principal point and
/// corrected for distortion (Eq. 1's `x − x_p − Δx`), and `1/σ` in mm.
#[derive(Clone, Copy, Debug, PartialEq)]
struct MeasuredPhoto {
    x_mm: f64,
    y_mm: f64,
    inv_sigma_mm: f64,
}

/// [`MeasuredPhoto`] of observation `o` on `cam` with the IOP vector `iop`, and the
/// coordinates before the distortion correction (for its derivatives).
fn measured_photo(
    o: &crate::block::BlockObservation,
    cam: &crate::geometry::Camera,
    iop: &[f64; 8],
) -> (MeasuredPhoto, (f64, f64)) {
    let (xm, ym) =
        crate::geometry::photo_from_pixel(cam.width_px, cam.height_px, cam.pixel_size_mm, 0.0, 0.0, o.col_px, o.row_px);
    let (xb, yb) = (xm - iop[1], ym - iop[2]);
    let (dx, dy) = distortion(iop, xb, yb);
    let sigma_mm = o.sigma_px * cam.pixel_size_mm;
    (MeasuredPhoto { x_mm: xb - dx, y_mm: yb - dy, inv_sigma_mm: 1.0 / sigma_mm }, (xb, yb))
}

impl<'b> IsoProblem<'b> {
    pub fn new(block: &'b Block, opts: ModelOptions) -> Self {
        assert!(!opts.mounts.is_empty(), "model options need a mount");
        let n_cam = block.cameras.len();
        let mut dims = Vec::new();
        let mut elim = Vec::new();
        let mut rotation_at = Vec::new();
        let mut rotation_ref = Vec::new();
        let mut observed = vec![false; block.images.len()];
        for o in &block.observations {
            observed[o.image] = true;
        }
        // Exposures with an observed frame, in order of the first; the lead is the exposure's
        // frame of the lowest-numbered camera, observed or not, so that Method 1's unknowns
        // mean the same camera in every round even when snooping empties the lead frame.
        let mut exposure_order = Vec::new();
        let mut seen_exposure = std::collections::HashSet::new();
        for (i, im) in block.images.iter().enumerate() {
            if observed[i] && seen_exposure.insert(im.exposure) {
                exposure_order.push(im.exposure);
            }
        }
        let mut exposure_lead: std::collections::HashMap<usize, usize> = Default::default();
        for (i, im) in block.images.iter().enumerate() {
            if !seen_exposure.contains(&im.exposure) {
                continue;
            }
            let lead = exposure_lead.entry(im.exposure).or_insert(i);
            if block.images[*lead].camera > im.camera {
                *lead = i;
            }
        }
        let mut image_block = vec![None; block.images.len()];
        let mut lead_image = vec![None; block.images.len()];
        let mut exposure_block = std::collections::HashMap::new();
        for e in &exposure_order {
            let lead = exposure_lead[e];
            let im = &block.images[lead];
            let m = opts.mount(im.camera);
            let reference = match opts.method {
                Method::Method1 => im.body_to_ground * rotation_opk(&m.boresight_rad),
                Method::Method2 => im.body_to_ground,
            };
            exposure_block.insert(*e, dims.len());
            dims.push(6);
            elim.push(false);
            rotation_at.push(Some(3));
            rotation_ref.push(reference);
        }
        for (i, im) in block.images.iter().enumerate() {
            let lead = exposure_lead.get(&im.exposure).copied();
            if observed[i] || lead == Some(i) {
                image_block[i] = Some(exposure_block[&im.exposure]);
                lead_image[i] = lead;
            }
        }
        let mut add = |d: usize, rot: Option<Mat3>| {
            dims.push(d);
            elim.push(false);
            rotation_at.push(rot.map(|_| 0));
            rotation_ref.push(rot.unwrap_or_else(Mat3::identity));
            dims.len() - 1
        };
        // Cameras without a frame in the block get no unknowns.
        let mut used = vec![false; n_cam];
        for (i, im) in block.images.iter().enumerate() {
            used[im.camera] |= observed[i];
        }
        let mut lever_block = vec![None; n_cam];
        let mut boresight_block = vec![None; n_cam];
        let mut iop_block = vec![None; n_cam];
        let mut iop_free = vec![Vec::new(); n_cam];
        for c in 0..n_cam {
            if !used[c] {
                continue;
            }
            let m = opts.mount(c);
            lever_block[c] = m.estimate_lever_arm.then(|| add(3, None));
            boresight_block[c] = m.estimate_boresight.then(|| add(3, Some(rotation_opk(&m.boresight_rad))));
            iop_free[c] = (0..8).filter(|&k| m.estimate_iop[k]).collect();
            let free = iop_free[c].len();
            iop_block[c] = (free > 0).then(|| add(free, None));
        }
        // GNSS error models: blocks only for strips with adjusted exposures.
        let n_strips = block.strips.len().max(1);
        let mut strip_used = vec![false; n_strips];
        let mut strip_time = vec![(0.0, 0usize); n_strips];
        for (i, lead) in lead_image.iter().enumerate() {
            if *lead == Some(i) {
                let im = &block.images[i];
                strip_used[im.strip] = true;
                if let Some(t) = im.time_s {
                    strip_time[im.strip].0 += t;
                    strip_time[im.strip].1 += 1;
                }
            }
        }
        let strip_mid_time: Vec<f64> =
            strip_time.iter().map(|(s, n)| if *n > 0 { s / *n as f64 } else { 0.0 }).collect();
        let mut shift_block = vec![None; n_strips];
        if opts.use_pos {
            match opts.gnss_shift {
                GnssShift::None => {}
                GnssShift::Flight => {
                    let b = add(3, None);
                    for (k, used) in strip_used.iter().enumerate() {
                        if *used {
                            shift_block[k] = Some(b);
                        }
                    }
                }
                GnssShift::Strip | GnssShift::StripDrift => {
                    let d = if opts.gnss_shift == GnssShift::Strip { 3 } else { 6 };
                    for (k, used) in strip_used.iter().enumerate() {
                        if *used {
                            shift_block[k] = Some(add(d, None));
                        }
                    }
                }
            }
        }
        let time_block = (opts.use_pos && opts.event_time_offset).then(|| add(1, None));
        let point_block: Vec<usize> = (0..block.points.len()).map(|_| add(3, None)).collect();
        for &b in &point_block {
            elim[b] = true;
        }

        let mut prob = Self {
            block,
            opts,
            dims,
            elim,
            residuals: Vec::new(),
            kinds: Vec::new(),
            image_block,
            lead_image,
            point_block,
            lever_block,
            boresight_block,
            iop_block,
            iop_free,
            shift_block,
            strip_mid_time,
            time_block,
            rotation_at,
            rotation_ref,
            memo_id: NEXT_PROBLEM_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            measured: Vec::new(),
        };
        let fixed_iop: Vec<Option<[f64; 8]>> =
            (0..n_cam).map(|c| prob.iop_block[c].is_none().then(|| block.cameras[c].iop_vector())).collect();
        prob.measured = block
            .observations
            .iter()
            .map(|o| {
                let c = block.images[o.image].camera;
                fixed_iop[c].as_ref().map(|iop| measured_photo(o, &block.cameras[c], iop).0)
            })
            .collect();
        let mut residuals = Vec::new();
        let mut kinds = Vec::new();
        for (k, o) in block.observations.iter().enumerate() {
            let b = prob.image_block[o.image].expect("observed image");
            let mut params = vec![b, prob.point_block[o.point]];
            params.extend(prob.pose_blocks(o.image));
            params.extend(prob.iop_block[block.images[o.image].camera]);
            residuals.push(ResidualBlock { dim: 2, params, robust: true });
            kinds.push(ResidualKind::Image { obs: k });
        }
        if prob.opts.use_pos {
            for (i, lead) in prob.lead_image.iter().enumerate() {
                if *lead != Some(i) {
                    continue;
                }
                let b = prob.image_block[i].unwrap();
                let c = block.images[i].camera;
                let mut pp = vec![b];
                let mut pa = vec![b];
                if prob.opts.method == Method::Method1 {
                    pp.extend(prob.lever_block[c]);
                    pa.extend(prob.boresight_block[c]);
                }
                pp.extend(prob.shift_block[block.images[i].strip]);
                pp.extend(prob.time_block);
                // Correlated with the position: the attitude residual is whitened given the
                // position's, so it depends on the position's unknowns too.
                if block.images[i].pos_att_cov.is_some() {
                    pa.extend(pp[1..].iter().copied());
                }
                residuals.push(ResidualBlock { dim: 3, params: pp, robust: false });
                kinds.push(ResidualKind::PosPosition { image: i });
                residuals.push(ResidualBlock { dim: 3, params: pa, robust: false });
                kinds.push(ResidualKind::PosAttitude { image: i });
            }
        }
        for (p, pt) in block.points.iter().enumerate() {
            if let Some(c) = &pt.control {
                let axes: Vec<usize> = (0..3).filter(|&a| c.role.constrained_axes()[a]).collect();
                if !axes.is_empty() {
                    residuals.push(ResidualBlock { dim: axes.len(), params: vec![prob.point_block[p]], robust: false });
                    kinds.push(ResidualKind::Control { point: p });
                }
            }
        }
        for c in 0..n_cam {
            let m = prob.opts.mount(c);
            if let (Some(b), Some(_)) = (prob.lever_block[c], m.lever_arm_sigma_m) {
                residuals.push(ResidualBlock { dim: 3, params: vec![b], robust: false });
                kinds.push(ResidualKind::LeverArmPrior { camera: c });
            }
            if let (Some(b), Some(_)) = (prob.boresight_block[c], m.boresight_sigma_rad) {
                residuals.push(ResidualBlock { dim: 3, params: vec![b], robust: false });
                kinds.push(ResidualKind::BoresightPrior { camera: c });
            }
        }
        prob.residuals = residuals;
        prob.kinds = kinds;
        prob
    }

    /// The mounting blocks a frame's pose depends on besides its exposure's, in the order of
    /// its residual's parameters: Method 2 its camera's; Method 1 none for the lead frame,
    /// else the lead camera's, then its own.
    fn pose_blocks(&self, image: usize) -> Vec<usize> {
        let c = self.block.images[image].camera;
        let own = [self.lever_block[c], self.boresight_block[c]];
        match self.opts.method {
            Method::Method2 => own.into_iter().flatten().collect(),
            Method::Method1 => {
                let lead = self.lead_image[image].expect("observed image");
                if lead == image {
                    return Vec::new();
                }
                let l = self.block.images[lead].camera;
                [self.lever_block[l], self.boresight_block[l]].into_iter().chain(own).flatten().collect()
            }
        }
    }

    /// The rotation of parameter block `b` at `x`.
    pub fn rotation(&self, b: usize, x: &Params) -> Mat3 {
        let o = self.rotation_at[b].expect("a rotation block");
        let s = x.block(b);
        self.rotation_ref[b] * exp_so3(&Vec3::new(s[o], s[o + 1], s[o + 2]))
    }

    /// Lever arm of camera `c` (m).
    pub fn lever_arm(&self, c: usize, x: &Params) -> Vec3 {
        self.lever_block[c].map(|b| x.vec3(b)).unwrap_or(self.opts.mount(c).lever_arm_m)
    }
    /// Boresight `R_c^b` of camera `c`.
    pub fn boresight_rotation(&self, c: usize, x: &Params) -> Mat3 {
        match self.boresight_block[c] {
            Some(b) => self.rotation(b, x),
            None => rotation_opk(&self.opts.mount(c).boresight_rad),
        }
    }
    /// Boresight ω, φ, κ of camera `c` (rad).
    pub fn boresight(&self, c: usize, x: &Params) -> Vec3 {
        match self.boresight_block[c] {
            Some(_) => opk_from_rotation(&self.boresight_rotation(c, x)),
            None => self.opts.mount(c).boresight_rad,
        }
    }
    pub fn iop(&self, c: usize, x: &Params) -> [f64; 8] {
        let mut v = self.block.cameras[c].iop_vector();
        if let Some(b) = self.iop_block[c] {
            for (j, &k) in self.iop_free[c].iter().enumerate() {
                v[k] = x.block(b)[j];
            }
        }
        v
    }

    /// Translation and rotation of exposure block `b`: the lead frame's `(X_o, R_c)` (Method 1)
    /// or the body's `(X_pos, R_b)` (Method 2).
    pub fn exposure_pose(&self, b: usize, x: &Params) -> (Vec3, Mat3) {
        let s = x.block(b);
        (Vec3::new(s[0], s[1], s[2]), self.rotation(b, x))
    }

    /// Camera pose `(X_o, R_c^G)` of image `image` (adjusted) at `x`.
    pub fn camera_pose(&self, image: usize, x: &Params) -> (Vec3, Mat3) {
        let (xc, rc, _) = self.frame_pose(image, x, false);
        (xc, rc)
    }

    /// The body's POS `(X_pos, R_b^G)` of image `image`'s exposure at `x`.
    pub fn body_pose(&self, image: usize, x: &Params) -> (Vec3, Mat3) {
        let b = self.image_block[image].expect("adjusted image");
        let (t, r) = self.exposure_pose(b, x);
        match self.opts.method {
            Method::Method2 => (t, r),
            Method::Method1 => {
                let l = self.block.images[self.lead_image[image].unwrap()].camera;
                (t + r * self.lever_arm(l, x), r * self.boresight_rotation(l, x).transpose())
            }
        }
    }

    /// A frame's `(X_o, R_c)` and, with `jac`, how they move with each block they depend on
    /// (the exposure's first, then [`Self::pose_blocks`], fixed blocks left out).
    fn frame_pose(&self, image: usize, x: &Params, jac: bool) -> (Vec3, Mat3, Vec<PosePart>) {
        let b = self.image_block[image].expect("adjusted image");
        let c = self.block.images[image].camera;
        let (t, r) = self.exposure_pose(b, x);
        let mut parts = Vec::new();
        let block3 = |m: &Mat3| {
            let mut out = M36::zeros();
            out.fixed_view_mut::<3, 3>(0, 0).copy_from(m);
            out
        };
        let exposure = |d_center_rot: Mat3, d_rotation: Mat3| {
            let mut dc = M36::zeros();
            dc.fixed_view_mut::<3, 3>(0, 0).copy_from(&Mat3::identity());
            dc.fixed_view_mut::<3, 3>(0, 3).copy_from(&d_center_rot);
            let mut dw = M36::zeros();
            dw.fixed_view_mut::<3, 3>(0, 3).copy_from(&d_rotation);
            PosePart { block: b, d_center: dc, d_rotation: dw }
        };
        match self.opts.method {
            Method::Method2 => {
                // R_c = R_b·B, X_o = X_pos − R_c·P.
                let bm = self.boresight_rotation(c, x);
                let p = self.lever_arm(c, x);
                let rc = r * bm;
                let xc = t - rc * p;
                if jac {
                    parts.push(exposure(r * skew(&(bm * p)), bm.transpose()));
                    if let Some(lb) = self.lever_block[c] {
                        parts.push(PosePart { block: lb, d_center: block3(&-rc), d_rotation: M36::zeros() });
                    }
                    if let Some(bb) = self.boresight_block[c] {
                        parts.push(PosePart {
                            block: bb,
                            d_center: block3(&(rc * skew(&p))),
                            d_rotation: block3(&Mat3::identity()),
                        });
                    }
                }
                (xc, rc, parts)
            }
            Method::Method1 => {
                let lead = self.lead_image[image].unwrap();
                if lead == image {
                    if jac {
                        parts.push(exposure(Mat3::zeros(), Mat3::identity()));
                    }
                    return (t, r, parts);
                }
                // Through the lead frame ℓ: R_b = R_ℓ·B_ℓᵀ, X_pos = X_ℓ + R_ℓ·P_ℓ,
                // R_c = R_b·B_c, X_o = X_pos − R_c·P_c.
                let l = self.block.images[lead].camera;
                let (bl, pl) = (self.boresight_rotation(l, x), self.lever_arm(l, x));
                let (bc, pc) = (self.boresight_rotation(c, x), self.lever_arm(c, x));
                let rel = bc.transpose() * bl;
                let rc = r * bl.transpose() * bc;
                let xc = t + r * pl - rc * pc;
                if jac {
                    parts.push(exposure(-r * skew(&pl) + rc * skew(&pc) * rel, rel));
                    if let Some(lb) = self.lever_block[l] {
                        parts.push(PosePart { block: lb, d_center: block3(&r), d_rotation: M36::zeros() });
                    }
                    if let Some(bb) = self.boresight_block[l] {
                        parts.push(PosePart {
                            block: bb,
                            d_center: block3(&(-rc * skew(&pc) * rel)),
                            d_rotation: block3(&-rel),
                        });
                    }
                    if let Some(lb) = self.lever_block[c] {
                        parts.push(PosePart { block: lb, d_center: block3(&-rc), d_rotation: M36::zeros() });
                    }
                    if let Some(bb) = self.boresight_block[c] {
                        parts.push(PosePart {
                            block: bb,
                            d_center: block3(&(rc * skew(&pc))),
                            d_rotation: block3(&Mat3::identity()),
                        });
                    }
                }
                (xc, rc, parts)
            }
        }
    }

    /// Initial parameter vector: exposures from POS and the nominal mounting (Method 1 by DG
    /// of the lead frame), points from `points_m`, mounting and IOP from the options.
    pub fn initial_params(&self, points_m: &[Vec3]) -> Params {
        let mut x = Params::new(&self.dims);
        for (i, lead) in self.lead_image.iter().enumerate() {
            if *lead != Some(i) {
                continue;
            }
            let b = self.image_block[i].unwrap();
            let im = &self.block.images[i];
            let t = match self.opts.method {
                Method::Method1 => {
                    let m = self.opts.mount(im.camera);
                    let r_cb = rotation_opk(&m.boresight_rad);
                    crate::geometry::CameraPose::from_pos(&im.pos_m, &im.body_to_ground, &m.lever_arm_m, &r_cb).center_m
                }
                Method::Method2 => im.pos_m,
            };
            // The rotation starts at its reference: r = 0.
            x.block_mut(b).copy_from_slice(&[t[0], t[1], t[2], 0.0, 0.0, 0.0]);
        }
        for c in 0..self.block.cameras.len() {
            if let Some(b) = self.lever_block[c] {
                x.block_mut(b).copy_from_slice(self.opts.mount(c).lever_arm_m.as_slice());
            }
            if let Some(b) = self.iop_block[c] {
                let v = self.block.cameras[c].iop_vector();
                for (j, &k) in self.iop_free[c].iter().enumerate() {
                    x.block_mut(b)[j] = v[k];
                }
            }
        }
        for (p, &b) in self.point_block.iter().enumerate() {
            x.block_mut(b).copy_from_slice(points_m[p].as_slice());
        }
        x
    }

    /// The camera whose mounting or IOP block `block` is, and which of them it is.
    fn calibration_of(&self, block: usize) -> Option<(usize, &'static str)> {
        (0..self.block.cameras.len()).find_map(|c| {
            if self.lever_block[c] == Some(block) {
                Some((c, "lever"))
            } else if self.boresight_block[c] == Some(block) {
                Some((c, "boresight"))
            } else if self.iop_block[c] == Some(block) {
                Some((c, "iop"))
            } else {
                None
            }
        })
    }

    /// ` (camera)` after a calibration parameter's name in a rig; nothing for one camera.
    fn camera_suffix(&self, c: usize) -> String {
        if self.block.is_rig() {
            format!(" ({})", self.block.camera_names[c])
        } else {
            String::new()
        }
    }

    /// Human name of one scalar parameter, for messages and correlation tables.
    pub fn param_name(&self, block: usize, comp: usize) -> String {
        if let Some((c, what)) = self.calibration_of(block) {
            let suffix = self.camera_suffix(c);
            return match what {
                "lever" => format!("lever arm {}{suffix}", ["x", "y", "z"][comp]),
                "boresight" => format!("boresight {}{suffix}", ["Δω", "Δφ", "Δκ"][comp]),
                _ => format!("IOP {}{suffix}", crate::geometry::IOP_NAMES[self.iop_free[c][comp]]),
            };
        }
        if let Some(i) =
            self.lead_image.iter().enumerate().position(|(i, l)| *l == Some(i) && self.image_block[i] == Some(block))
        {
            let names = match self.opts.method {
                Method::Method1 => ["Xo", "Yo", "Zo", "ω", "φ", "κ"],
                Method::Method2 => ["X_pos", "Y_pos", "Z_pos", "ω_b", "φ_b", "κ_b"],
            };
            return format!("image {} {}", self.block.images[i].name, names[comp]);
        }
        if let Some(p) = self.point_block.iter().position(|b| *b == block) {
            return format!("point {} {}", self.block.points[p].name, ["X", "Y", "Z"][comp]);
        }
        if Some(block) == self.time_block {
            return "event time offset".into();
        }
        if let Some(k) = self.shift_block.iter().position(|b| *b == Some(block)) {
            let what = if comp < 3 { "GNSS shift" } else { "GNSS drift" };
            let axis = ["x", "y", "z"][comp % 3];
            return match self.opts.gnss_shift {
                GnssShift::Flight => format!("{what} {axis}"),
                _ => format!("{what} {axis} (strip {})", self.block.strips[k]),
            };
        }
        format!("block {block}[{comp}]")
    }

    /// What a user can do about an undetermined parameter.
    pub fn param_hint(&self, block: usize, comp: usize) -> &'static str {
        if Some(block) == self.time_block {
            return "fly strips at different speeds, or fix it (a per-strip GNSS shift absorbs it at constant speed)";
        }
        if self.shift_block.contains(&Some(block)) {
            return "add full control points, or fix the lever arm (a per-strip shift absorbs it)";
        }
        match self.calibration_of(block) {
            Some((_, "lever")) if comp == 2 => "add a vertical control point or fix it",
            Some((_, "lever")) => "fly strips in opposite directions, add horizontal control, or fix it",
            Some((_, "boresight")) => "fly strips in opposite directions and at two heights, or fix it",
            Some(_) => "fix it, or fly at two heights with control",
            None => "add observations or control",
        }
    }

    /// Whether parameter block `b` holds a rotation vector from `offset` on (exposures: 3,
    /// boresights: 0), whose covariance is about the rotated frame's axes.
    pub fn rotation_offset(&self, b: usize) -> Option<usize> {
        self.rotation_at[b]
    }

    /// Calls `f` with the frame's pose `(X_o, R_c)` at `x` and, with `jac`, its pose parts
    /// as `(block, −R_cᵀ·∂X_o/∂θ, ∂ω/∂θ)`, from this thread's memo where it holds them.
    /// Inlined whole into its caller, so that the assembly's wide copy compiles the image
    /// residual for the wide vector units too (a closure passed to the thread-local's `with`
    /// stayed a separate, plain function, even marked `#[inline(always)]`: 1,008.0M against
    /// 954.8M instructions for 4 assemblies of ISO scale1000).
    #[inline(always)]
    fn with_frame_pose<T>(
        &self,
        image: usize,
        x: &Params,
        jac: bool,
        f: impl FnOnce(&Vec3, &Mat3, Option<&[PoseFactor]>) -> T,
    ) -> T {
        let cell: *const std::cell::RefCell<Vec<Option<FramePoseMemo>>> = FRAME_POSES.with(|m| m as *const _);
        // SAFETY: a thread-local lives until its thread exits, and this thread is running this
        // call; the RefCell still guards the borrow.
        let mut memo = unsafe { &*cell }.borrow_mut();
        if memo.is_empty() {
            memo.resize_with(FRAME_POSE_MEMO, || None);
        }
        let slot = &mut memo[image % FRAME_POSE_MEMO];
        let hit = slot.as_ref().is_some_and(|e| {
            e.problem == self.memo_id
                && e.image == image
                && (e.parts.is_some() || !jac)
                && e.key.as_ref().is_some_and(|k| k.matches(x))
        });
        if !hit {
            *slot = Some(self.frame_pose_memo(image, x, jac));
        }
        let e = slot.as_ref().unwrap();
        f(&e.center, &e.rotation, if jac { e.parts.as_deref() } else { None })
    }

    /// A new memo entry for the frame's pose at `x` (once per frame and parameter value).
    #[cold]
    #[inline(never)]
    fn frame_pose_memo(&self, image: usize, x: &Params, jac: bool) -> FramePoseMemo {
        let mut deps = vec![self.image_block[image].expect("adjusted image")];
        deps.extend(self.pose_blocks(image));
        let key = MemoKey::new(deps.iter().map(|&b| (x.offsets[b], x.offsets[b + 1])), x);
        let (center, rotation, parts) = self.frame_pose(image, x, jac);
        let parts = jac.then(|| pose_factors(&rotation.transpose(), &parts, &self.dims));
        FramePoseMemo { problem: self.memo_id, image, key, center, rotation, parts }
    }

    #[inline(always)]
    fn image_residual(&self, k: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>, mounting_columns: bool) {
        let o = &self.block.observations[k];
        self.with_frame_pose(
            o.image,
            x,
            jac.is_some(),
            #[inline(always)]
            |xc, rc, parts| self.image_residual_at(k, xc, rc, parts, x, r, jac, mounting_columns),
        )
    }

    /// The image residual of observation `k` from its frame's pose (and pose parts with `jac`);
    /// without `mounting_columns` the columns of the pose's parts after the exposure's (the
    /// mounting) stay zero.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn image_residual_at(
        &self,
        k: usize,
        xc: &Vec3,
        rc: &Mat3,
        parts: Option<&[PoseFactor]>,
        x: &Params,
        r: &mut [f64],
        jac: Option<&mut [f64]>,
        mounting_columns: bool,
    ) {
        let o = &self.block.observations[k];
        let cam_index = self.block.images[o.image].camera;
        let xg = x.vec3(self.point_block[o.point]);
        let rct = rc.transpose();
        let d = rct * (xg - xc);
        // Measured photo coordinates, relative to the principal point, corrected (Eq. 1): made
        // once where the IOP is fixed, else at this IOP.
        let (c, m, free_iop) = match self.measured[k] {
            Some(m) => (self.block.cameras[cam_index].focal_mm, m, None),
            None => {
                let iop = self.iop(cam_index, x);
                let (m, xy) = measured_photo(o, &self.block.cameras[cam_index], &iop);
                (iop[0], m, Some((iop, xy)))
            }
        };
        let inv = m.inv_sigma_mm;
        r[0] = (m.x_mm + c * d[0] / d[2]) * inv;
        r[1] = (m.y_mm + c * d[1] / d[2]) * inv;
        let (Some(jac), Some(parts)) = (jac, parts) else { return };
        // ∂r/∂d, then g = ∂r/∂d · [I | [d]×]: every pose block's columns are g · M.
        let iz = 1.0 / d[2];
        let dr_dd = [[c * iz * inv, 0.0, -c * d[0] * iz * iz * inv], [0.0, c * iz * inv, -c * d[1] * iz * iz * inv]];
        let mut g = [[0.0; 6]; 2];
        for (gr, dr) in g.iter_mut().zip(&dr_dd) {
            gr[..3].copy_from_slice(dr);
            // (dr · [d]×)_j = (dr × d)_j
            gr[3] = dr[1] * d[2] - dr[2] * d[1];
            gr[4] = dr[2] * d[0] - dr[0] * d[2];
            gr[5] = dr[0] * d[1] - dr[1] * d[0];
        }
        // The Jacobian is the residual's 2 × width, row-major (Problem::evaluate).
        let width = jac.len() / 2;
        debug_assert_eq!(width, self.residuals[k].params.iter().map(|&b| self.dims[b]).sum::<usize>());
        // One clearing pass for both rows (a `memset` call each was measurable per observation).
        jac[..2 * width].fill(0.0);
        let (j0, rest) = jac.split_at_mut(width);
        let j1 = &mut rest[..width];
        // The exposure's block first, the point's (∂d/∂X = R_cᵀ) at 6, then the mounting.
        put_pose_part(&g, &parts[0], 0, j0, j1);
        let mut col = 9;
        for part in &parts[1..] {
            if mounting_columns {
                put_pose_part(&g, part, col, j0, j1);
            }
            col += part.dim;
        }
        for a in 0..3 {
            j0[6 + a] = dr_dd[0][0] * rct[(0, a)] + dr_dd[0][1] * rct[(1, a)] + dr_dd[0][2] * rct[(2, a)];
            j1[6 + a] = dr_dd[1][0] * rct[(0, a)] + dr_dd[1][1] * rct[(1, a)] + dr_dd[1][2] * rct[(2, a)];
        }
        if let Some((iop, (xb, yb))) = free_iop {
            let (dxy, dcoef) = distortion_derivatives(&iop, xb, yb);
            for (j, &kk) in self.iop_free[cam_index].iter().enumerate() {
                let (gx, gy) = match kk {
                    0 => (d[0] / d[2], d[1] / d[2]),
                    1 => (-1.0 + dxy[0][0], dxy[1][0]),
                    2 => (dxy[0][1], -1.0 + dxy[1][1]),
                    _ => (-dcoef[0][kk - 3], -dcoef[1][kk - 3]),
                };
                jac[col + j] = gx * inv;
                jac[width + col + j] = gy * inv;
            }
        }
    }

    /// Rotation residual `log(R_obsᵀ · R_b)` / σ of an exposure's body attitude (Method 1:
    /// `R_b = R_ℓ·B_ℓᵀ` through the lead camera's boresight).
    fn attitude_residual(&self, image: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
        let im = &self.block.images[image];
        let b = self.image_block[image].unwrap();
        let (_, ra) = self.exposure_pose(b, x);
        let m1 = self.opts.method == Method::Method1;
        let bl = self.boresight_rotation(im.camera, x);
        let implied = if m1 { ra * bl.transpose() } else { ra };
        let phi = log_so3(&(im.body_to_ground.transpose() * implied));
        // With a position–attitude covariance C the pair is whitened block-lower-triangularly:
        // the position as it is, the attitude given the position, `φ − K·m` with
        // `K = Cᵀ Σ_pos⁻¹` and the conditional covariance `Σ_att − K·C`. The two squared
        // residuals then add up to the record's full 6×6 Mahalanobis distance.
        let conditional = im.pos_att_cov.and_then(|c| {
            let k = c.transpose() * im.sigma_pos.cov().try_inverse()?;
            Some((k, crate::block::Sigma3::from_cov(im.sigma_att.cov() - k * c)?))
        });
        let with_bs = m1 && self.boresight_block[im.camera].is_some();
        let own = if with_bs { 9 } else { 6 };
        let mut pos_jac = conditional.as_ref().map(|_| vec![0.0; 3 * self.position_width(image)]);
        let (v, sigma) = match &conditional {
            Some((k, sc)) => {
                let m = self.position_misfit(image, x, pos_jac.as_deref_mut());
                (phi - k * m, sc)
            }
            None => (phi, &im.sigma_att),
        };
        r[..3].copy_from_slice(sigma.whiten(&v).as_slice());
        let Some(jac) = jac else { return };
        let jinv = so3_right_jacobian_inv(&phi);
        let wp = pos_jac.as_ref().map_or(0, |j| j.len() / 3);
        let width = own + wp.saturating_sub(6);
        jac[..3 * width].iter_mut().for_each(|v| *v = 0.0);
        // R_ℓ·exp(δ)·B_ℓᵀ = implied·exp(B_ℓ·δ); B_ℓ·exp(δ) gives implied·exp(−B_ℓ·δ).
        let g = if m1 { jinv * bl } else { jinv };
        for a in 0..3 {
            for j in 0..3 {
                jac[a * width + 3 + j] = g[(a, j)];
                if with_bs {
                    jac[a * width + 6 + j] = -g[(a, j)];
                }
            }
        }
        if let (Some((k, _)), Some(pj)) = (&conditional, &pos_jac) {
            // −K·∂m/∂θ: the exposure's columns, then the position's own (lever arm, GNSS).
            for a in 0..3 {
                for col in 0..wp {
                    let kj: f64 = (0..3).map(|b| k[(a, b)] * pj[b * wp + col]).sum();
                    let at = if col < 6 { col } else { own + col - 6 };
                    jac[a * width + at] -= kj;
                }
            }
        }
        sigma.whiten_rows(jac, width);
    }

    /// The GNSS error models' part of an exposure's POS position, `s + d·(t − t̄) − v·Δt`:
    /// the POS reads `X_pos = X + s + d·(t − t̄) − v·Δt` for the true position `X` at exposure.
    pub fn gnss_error(&self, image: usize, x: &Params) -> Vec3 {
        let im = &self.block.images[image];
        let mut e = Vec3::zeros();
        if let Some(b) = self.shift_block[im.strip] {
            let v = x.block(b);
            e += Vec3::new(v[0], v[1], v[2]);
            if v.len() == 6 {
                let dt = im.time_s.unwrap_or(0.0) - self.strip_mid_time[im.strip];
                e += Vec3::new(v[3], v[4], v[5]) * dt;
            }
        }
        if let Some(b) = self.time_block {
            e -= im.velocity_mps.unwrap_or_else(Vec3::zeros) * x.block(b)[0];
        }
        e
    }

    /// Position residual of an exposure's POS: Method 1 `X_ℓ + R_ℓ·P_ℓ − X_pos` (Eq. 2),
    /// Method 2 `X_pos(unknown) − X_pos(observed)`, plus the GNSS error models' part.
    fn position_residual(&self, image: usize, x: &Params, r: &mut [f64], mut jac: Option<&mut [f64]>) {
        let im = &self.block.images[image];
        let width = self.position_width(image);
        let misfit = self.position_misfit(image, x, jac.as_deref_mut().map(|j| &mut j[..3 * width]));
        r[..3].copy_from_slice(im.sigma_pos.whiten(&misfit).as_slice());
        if let Some(jac) = jac {
            im.sigma_pos.whiten_rows(jac, width);
        }
    }

    /// Columns of the position residual's Jacobian: the exposure, the lead camera's lever arm
    /// (Method 1), the strip's GNSS shift, the event offset.
    fn position_width(&self, image: usize) -> usize {
        let im = &self.block.images[image];
        let with_la = self.opts.method == Method::Method1 && self.lever_block[im.camera].is_some();
        6 + if with_la { 3 } else { 0 }
            + self.shift_block[im.strip].map(|b| self.dims[b]).unwrap_or(0)
            + usize::from(self.time_block.is_some())
    }

    /// The unwhitened position misfit (m) and, with `jac`, its Jacobian (3 rows of
    /// [`Self::position_width`]).
    fn position_misfit(&self, image: usize, x: &Params, jac: Option<&mut [f64]>) -> Vec3 {
        let im = &self.block.images[image];
        let b = self.image_block[image].unwrap();
        let (t, rc) = self.exposure_pose(b, x);
        let m1 = self.opts.method == Method::Method1;
        let la = self.lever_arm(im.camera, x);
        let model = if m1 { t + rc * la } else { t };
        let misfit = model + self.gnss_error(image, x) - im.pos_m;
        let Some(jac) = jac else { return misfit };
        let with_la = m1 && self.lever_block[im.camera].is_some();
        let shift = self.shift_block[im.strip].map(|b| self.dims[b]).unwrap_or(0);
        let time = usize::from(self.time_block.is_some());
        let width = 6 + if with_la { 3 } else { 0 } + shift + time;
        jac[..3 * width].iter_mut().for_each(|v| *v = 0.0);
        for a in 0..3 {
            jac[a * width + a] = 1.0;
        }
        if m1 {
            // R_ℓ·exp(δ)·P ≈ R_ℓ·P − R_ℓ·[P]×·δ
            let g = -rc * skew(&la);
            for a in 0..3 {
                for j in 0..3 {
                    jac[a * width + 3 + j] = g[(a, j)];
                    if with_la {
                        jac[a * width + 6 + j] = rc[(a, j)];
                    }
                }
            }
        }
        let mut col = if with_la { 9 } else { 6 };
        if shift > 0 {
            let dt = im.time_s.unwrap_or(0.0) - self.strip_mid_time[im.strip];
            for a in 0..3 {
                jac[a * width + col + a] = 1.0;
                if shift == 6 {
                    jac[a * width + col + 3 + a] = dt;
                }
            }
            col += shift;
        }
        if time == 1 {
            let v = im.velocity_mps.unwrap_or_else(Vec3::zeros);
            for a in 0..3 {
                jac[a * width + col] = -v[a];
            }
        }
        misfit
    }
}

impl Problem for IsoProblem<'_> {
    fn param_dims(&self) -> &[usize] {
        &self.dims
    }
    fn eliminated(&self) -> &[bool] {
        &self.elim
    }
    fn residual_blocks(&self) -> &[ResidualBlock] {
        &self.residuals
    }
    /// An image block sits at its POS position (the nested-dissection ordering's layout).
    fn block_positions(&self) -> Vec<Option<[f64; 2]>> {
        let mut out = vec![None; self.dims.len()];
        for (i, b) in self.image_block.iter().enumerate() {
            if let Some(b) = *b {
                let p = self.block.images[i].pos_m;
                out[b].get_or_insert([p[0], p[1]]);
            }
        }
        out
    }
    /// Method 2 with one observed frame per exposure: an image residual sees its camera's
    /// lever arm and boresight only through its frame's pose, so their columns are the
    /// exposure's times `M_e⁻¹ M_m` (the frame's [`PoseFactor`]s). Not for rigs (an
    /// exposure's frames have different factors) nor Method 1 (a rig frame reaches the lead
    /// camera's mounting too).
    fn derived_links(&self) -> Vec<super::lsq::DerivedLink> {
        if self.opts.method != Method::Method2 || !fold_enabled() {
            return Vec::new();
        }
        let mut observed = vec![false; self.block.images.len()];
        for o in &self.block.observations {
            observed[o.image] = true;
        }
        let mut links = Vec::new();
        let mut frame_of_exposure = std::collections::HashMap::new();
        for (i, b) in self.image_block.iter().enumerate() {
            let Some(b) = *b else { continue };
            if !observed[i] {
                continue;
            }
            if *frame_of_exposure.entry(b).or_insert(i) != i {
                // A rig: the exposure's frames see it through different mountings, so its
                // rows of S mix several factors. No folding for the block.
                return Vec::new();
            }
            for d in self.pose_blocks(i) {
                links.push(super::lsq::DerivedLink { base: b, derived: d, tag: i });
            }
        }
        links
    }
    fn derived_factor(&self, link: &super::lsq::DerivedLink, x: &Params, a: &mut [f64]) {
        let mut one = [a.to_vec()];
        self.derived_factors(std::slice::from_ref(link), x, &mut one);
        a.copy_from_slice(&one[0]);
    }
    /// One frame's links together: `A = M₀⁻¹ M_d` for each mounting block `d`, with one LU of
    /// the exposure's factor `M₀` for all (each solve is the one a link alone would do, so the
    /// factors are the same bits).
    fn derived_factors(&self, links: &[super::lsq::DerivedLink], x: &Params, a: &mut [Vec<f64>]) {
        let Some(first) = links.first() else { return };
        assert!(links.iter().all(|l| (l.base, l.tag) == (first.base, first.tag)), "links of one frame's exposure");
        self.with_frame_pose(first.tag, x, true, |_, _, parts| {
            let parts = parts.expect("asked with the Jacobian");
            let base = parts.iter().find(|f| f.block == first.base).expect("the frame's exposure part");
            assert_eq!(base.dim, 6, "an exposure block has six unknowns");
            let lu = nalgebra::Matrix6::from_fn(|r, c| base.m_rows[r][c]).lu();
            for (link, a) in links.iter().zip(a) {
                let derived = parts.iter().find(|f| f.block == link.derived).expect("the frame's mounting part");
                let dd = derived.dim;
                // Each column is solved on its own (the same bits with or without the others):
                // a lever arm or boresight's three at their size, others padded to six.
                let solved = if dd == 3 {
                    let md = nalgebra::Matrix6x3::from_fn(|r, c| derived.m_rows[r][c]);
                    lu.solve(&md).map(|s| (0..6).for_each(|r| (0..3).for_each(|c| a[r * 3 + c] = s[(r, c)])))
                } else {
                    let md = nalgebra::Matrix6::from_fn(|r, c| if c < dd { derived.m_rows[r][c] } else { 0.0 });
                    lu.solve(&md).map(|s| (0..6).for_each(|r| (0..dd).for_each(|c| a[r * dd + c] = s[(r, c)])))
                };
                if solved.is_none() {
                    // Not reached for a rotation's finite parameters; NaN stops the solve.
                    a.fill(f64::NAN);
                }
            }
        })
    }
    /// Rotation vectors compose on the right (`log(exp(r)·exp(δ))`); everything else adds.
    fn retract(&self, b: usize, values: &mut [f64], delta: &[f64]) {
        match self.rotation_at[b] {
            None => values.iter_mut().zip(delta).for_each(|(v, d)| *v += d),
            Some(o) => {
                for i in 0..o {
                    values[i] += delta[i];
                }
                let r = Vec3::new(values[o], values[o + 1], values[o + 2]);
                let d = Vec3::new(delta[o], delta[o + 1], delta[o + 2]);
                let n = log_so3(&(exp_so3(&r) * exp_so3(&d)));
                values[o..o + 3].copy_from_slice(n.as_slice());
            }
        }
    }
    #[inline(always)]
    fn residual(&self, k: usize, x: &Params, r: &mut [f64]) {
        match self.kinds[k] {
            ResidualKind::Image { obs } => self.image_residual(obs, x, r, None, true),
            _ => self.evaluate(k, x, r, None),
        }
    }
    /// The mounting's columns of an image residual are the derived ones (Method 2, see
    /// `derived_links`): the solver takes their damping diagonal from the exposure's.
    #[inline(always)]
    fn evaluate_without_derived(&self, k: usize, x: &Params, r: &mut [f64], jac: &mut [f64]) {
        match self.kinds[k] {
            // Writes every entry of `jac`, the mounting's columns zero.
            ResidualKind::Image { obs } => self.image_residual(obs, x, r, Some(jac), false),
            _ => {
                jac.fill(0.0);
                self.evaluate(k, x, r, Some(jac))
            }
        }
    }
    fn evaluate(&self, k: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
        match self.kinds[k] {
            ResidualKind::Image { obs } => self.image_residual(obs, x, r, jac, true),
            ResidualKind::PosPosition { image } => self.position_residual(image, x, r, jac),
            ResidualKind::PosAttitude { image } => self.attitude_residual(image, x, r, jac),
            ResidualKind::Control { point } => {
                // σ along the point's own axes, turned into the block frame (io::control).
                let c = self.block.points[point].control.as_ref().unwrap();
                let xg = x.vec3(self.point_block[point]);
                c.whitening().whiten(&(xg - c.position_m), r, jac);
            }
            ResidualKind::LeverArmPrior { camera } => {
                let m = self.opts.mount(camera);
                let s = m.lever_arm_sigma_m.unwrap();
                let la = self.lever_arm(camera, x);
                for a in 0..3 {
                    r[a] = (la[a] - m.lever_arm_m[a]) / s[a];
                }
                if let Some(jac) = jac {
                    jac.iter_mut().for_each(|v| *v = 0.0);
                    for a in 0..3 {
                        jac[a * 3 + a] = 1.0 / s[a];
                    }
                }
            }
            ResidualKind::BoresightPrior { camera } => {
                let m = self.opts.mount(camera);
                let s = m.boresight_sigma_rad.unwrap();
                let e = rotation_opk(&m.boresight_rad).transpose() * self.boresight_rotation(camera, x);
                let phi = log_so3(&e);
                for a in 0..3 {
                    r[a] = phi[a] / s[a];
                }
                if let Some(jac) = jac {
                    let jinv = so3_right_jacobian_inv(&phi);
                    for a in 0..3 {
                        for j in 0..3 {
                            jac[a * 3 + j] = jinv[(a, j)] / s[a];
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::block::{BlockImage, BlockObservation, BlockPoint};
    use crate::geometry::{Camera, CameraPose};
    use crate::io::control::{ControlPoint, ControlRole};

    fn lens() -> Camera {
        Camera {
            width_px: 3000,
            height_px: 2000,
            pixel_size_mm: 0.01,
            focal_mm: 35.0,
            xp_mm: 0.05,
            yp_mm: -0.03,
            k1: -2e-5,
            k2: 1e-8,
            k3: 1e-12,
            p1: 3e-6,
            p2: -2e-6,
        }
    }

    /// True mounting of camera `c` of [`rig_block`]: a nadir camera, a forward oblique at 45°
    /// and a side-looking camera whose boresight has φ = 90° (gimbal lock of ω, φ, κ).
    fn true_mount(c: usize) -> (Vec3, Vec3) {
        let d = f64::to_radians;
        match c {
            0 => (Vec3::new(0.5, 0.5, 1.0), Vec3::new(d(0.5), d(0.5), d(181.0))),
            1 => (Vec3::new(0.3, -0.2, 0.9), Vec3::new(d(45.0), d(0.3), d(179.0))),
            _ => (Vec3::new(-0.4, 0.1, 1.1), Vec3::new(d(0.2), d(90.0), d(180.0))),
        }
    }

    /// A two-strip block with distortion, noise-free observations: with `cameras` = 1 the
    /// single camera; with 3 a rig whose frames of one exposure share one POS event.
    fn rig_block(cameras: usize) -> Block {
        let mut images = Vec::new();
        let mut poses = Vec::new();
        for s in 0..2 {
            for k in 0..3 {
                let heading: f64 = if s == 0 { 0.0 } else { std::f64::consts::PI };
                let rb = rotation_opk(&Vec3::new(0.01 * k as f64, -0.01, heading + 0.02 * k as f64));
                let pos = Vec3::new(100.0 * k as f64, 150.0 * s as f64, 800.0 + 10.0 * s as f64);
                // Half the images with full covariances (σ along a turned frame and along
                // the body axes of tilted angles), so that the whitening is checked too.
                let sigma_pos = if k == 1 {
                    crate::block::Sigma3::along(Vec3::new(0.05, 0.08, 0.2), &rotation_opk(&Vec3::new(0.3, -0.2, 0.9)))
                        .unwrap()
                } else {
                    crate::block::Sigma3::isotropic(0.1)
                };
                let sigma_att = if k == 1 {
                    crate::block::Sigma3::along(
                        Vec3::new(5.0, 8.0, 30.0) / crate::geometry::ARCSEC_PER_RAD,
                        &crate::geometry::rph_angle_axes_body(0.2, 0.4),
                    )
                    .unwrap()
                } else {
                    crate::block::Sigma3::isotropic(10.0 / crate::geometry::ARCSEC_PER_RAD)
                };
                let exposure = images.len();
                for c in 0..cameras {
                    let (la, bs) = true_mount(c);
                    poses.push(CameraPose::from_pos(&pos, &rb, &la, &rotation_opk(&bs)));
                    images.push(BlockImage {
                        name: format!("i{s}{k}c{c}"),
                        pos_m: pos,
                        body_to_ground: rb,
                        sigma_pos: sigma_pos.clone(),
                        sigma_att: sigma_att.clone(),
                        camera: c,
                        exposure,
                        time_s: Some(10.0 * exposure as f64),
                        strip: s,
                        velocity_mps: Some(Vec3::new(if s == 0 { 10.0 } else { -10.0 }, 0.5, 0.0)),
                        // Position–attitude correlation on one exposure of the second strip.
                        pos_att_cov: (s == 1 && k == 2).then(|| {
                            Mat3::new(0.3, -0.1, 0.2, 0.1, 0.25, -0.2, -0.15, 0.1, 0.3)
                                * (0.1 * 10.0 / crate::geometry::ARCSEC_PER_RAD)
                        }),
                    });
                }
            }
        }
        let cams: Vec<Camera> = (0..cameras).map(|c| Camera { focal_mm: 35.0 + 5.0 * c as f64, ..lens() }).collect();
        let mut points = Vec::new();
        let mut observations = Vec::new();
        // Ground points on a grid, and (gx = 100, 101) points on two façades west and east of
        // the block, which the side-looking camera sees.
        let ground = (-3..8).flat_map(|gx| (-14..18).map(move |gy| (gx, gy)));
        let facades =
            [100, 101].into_iter().flat_map(|gx| (-3..7).flat_map(move |gy| (0..4).map(move |k| (gx, gy * 4 + k))));
        for (gx, gy) in ground.chain(facades) {
            {
                let p = truth_point(gx as f64, gy as f64);
                let pi = points.len();
                // One control point per whitening: per block axis, and σ along turned axes
                // (a point far from the block centre) for a full and a horizontal point.
                let tilt = rotation_opk(&Vec3::new(0.02, -0.03, 0.4));
                let control = match (gx, gy) {
                    (2, 1) => Some((ControlRole::Full, Vec3::new(0.1, 0.1, 0.1), None)),
                    (0, 0) => Some((ControlRole::Full, Vec3::new(0.03, 0.05, 0.1), Some(tilt))),
                    (4, 3) => Some((ControlRole::Horizontal, Vec3::new(0.04, 0.02, f64::NAN), Some(tilt))),
                    _ => None,
                }
                .map(|(role, sigma_m, sigma_axes)| ControlPoint {
                    name: format!("c{gx}{gy}"),
                    line: 1,
                    position_m: p,
                    sigma_m,
                    role,
                    sigma_axes,
                });
                let mut seen = Vec::new();
                for (i, pose) in poses.iter().enumerate() {
                    let cam = &cams[images[i].camera];
                    if let Some((c, r)) = cam.project(&pose.center_m, &pose.cam_to_ground, &p) {
                        if cam.contains_pixel(c, r) {
                            seen.push(BlockObservation { image: i, point: pi, col_px: c, row_px: r, sigma_px: 0.5 });
                        }
                    }
                }
                if seen.len() >= 2 {
                    points.push(BlockPoint { name: format!("{gx} {gy}"), control });
                    observations.extend(seen);
                }
            }
        }
        let camera_names =
            if cameras == 1 { vec![String::new()] } else { (0..cameras).map(|c| format!("cam{c}")).collect() };
        Block {
            cameras: cams,
            camera_names,
            strips: vec!["1".into(), "2".into()],
            images,
            points,
            observations,
            frame: None,
        }
    }

    /// The true position of the test point `(gx, gy)` of [`rig_block`].
    fn truth_point(gx: f64, gy: f64) -> Vec3 {
        match gx as i32 {
            100 => Vec3::new(-700.0, -40.0 + 15.0 * gy, 700.0 + 12.0 * (gy % 4.0)),
            101 => Vec3::new(900.0, -40.0 + 15.0 * gy, 700.0 + 12.0 * (gy % 4.0)),
            _ => Vec3::new(-50.0 + 60.0 * gx, -40.0 + 60.0 * gy, 5.0 * gx.sin()),
        }
    }

    fn opts(method: Method, cameras: usize) -> ModelOptions {
        let mounts = (0..cameras)
            .map(|c| {
                let (la, bs) = true_mount(c);
                Mount {
                    lever_arm_m: la + Vec3::new(-0.2, 0.1, -0.2),
                    boresight_rad: bs + Vec3::new(-0.1f64.to_radians(), 0.1f64.to_radians(), -0.1f64.to_radians()),
                    estimate_lever_arm: true,
                    estimate_boresight: true,
                    lever_arm_sigma_m: Some(Vec3::repeat(1.0)),
                    boresight_sigma_rad: Some(Vec3::repeat(0.01)),
                    estimate_iop: [true; 8],
                }
            })
            .collect();
        // The GNSS error models on, so that their columns are checked too.
        ModelOptions { method, mounts, use_pos: true, gnss_shift: GnssShift::StripDrift, event_time_offset: true }
    }

    fn start_points(block: &Block, prob: &IsoProblem) -> Vec<Vec3> {
        let poses: Vec<crate::geometry::CameraPose> = (0..block.images.len())
            .map(|i| {
                let m = prob.opts.mount(block.images[i].camera);
                let im = &block.images[i];
                CameraPose::from_pos(&im.pos_m, &im.body_to_ground, &m.lever_arm_m, &rotation_opk(&m.boresight_rad))
            })
            .collect();
        let mut rays = vec![Vec::new(); block.points.len()];
        for o in &block.observations {
            let cam = block.camera_of(o.image);
            rays[o.point].push((
                poses[o.image].center_m,
                cam.ray(&poses[o.image].cam_to_ground, o.col_px, o.row_px),
                1.0,
            ));
        }
        rays.iter().map(|r| crate::geometry::intersect_rays(r).map(|v| v.0).unwrap_or(Vec3::zeros())).collect()
    }

    /// The start values moved a little (rotations too), so that every term is exercised.
    fn moved_start(block: &Block, prob: &IsoProblem) -> Params {
        let mut x = prob.initial_params(&start_points(block, prob));
        for (b, &d) in prob.dims.iter().enumerate() {
            let delta: Vec<f64> = (0..d).map(|c| 1e-3 * (((b * 7 + c) * 7919 % 13) as f64 - 6.0) * 1e-2).collect();
            let mut v = x.block(b).to_vec();
            prob.retract(b, &mut v, &delta);
            x.block_mut(b).copy_from_slice(&v);
        }
        x
    }

    fn check_jacobians(method: Method, cameras: usize) {
        let block = rig_block(cameras);
        let prob = IsoProblem::new(&block, opts(method, cameras));
        let per_camera: Vec<usize> = (0..cameras)
            .map(|c| block.observations.iter().filter(|o| block.images[o.image].camera == c).count())
            .collect();
        assert!(prob.lever_block.iter().all(Option::is_some), "every camera sees points: {per_camera:?}");
        let x = moved_start(&block, &prob);
        let mut kinds_seen = std::collections::HashSet::new();
        for (k, rb) in prob.residual_blocks().iter().enumerate() {
            kinds_seen.insert(std::mem::discriminant(&prob.kinds[k]));
            let width: usize = rb.params.iter().map(|&b| prob.dims[b]).sum();
            let mut r = vec![0.0; rb.dim];
            let mut jac = vec![0.0; rb.dim * width];
            prob.evaluate(k, &x, &mut r, Some(&mut jac));
            let mut col = 0;
            for &b in &rb.params {
                for c in 0..prob.dims[b] {
                    let h =
                        1e-5 * x.block(b)[c].abs().max(1.0).min(if prob.rotation_at[b].is_some() { 1.0 } else { 1e9 });
                    let eval_at = |step: f64| {
                        let mut xs = x.clone();
                        let mut v = xs.block(b).to_vec();
                        let mut delta = vec![0.0; prob.dims[b]];
                        delta[c] = step;
                        if prob.eliminated()[b] {
                            v[c] += step;
                        } else {
                            prob.retract(b, &mut v, &delta);
                        }
                        xs.block_mut(b).copy_from_slice(&v);
                        let mut out = vec![0.0; rb.dim];
                        prob.evaluate(k, &xs, &mut out, None);
                        out
                    };
                    let (rp, rm) = (eval_at(h), eval_at(-h));
                    for row in 0..rb.dim {
                        let fd = (rp[row] - rm[row]) / (2.0 * h);
                        let an = jac[row * width + col + c];
                        let tol = 1e-5 * fd.abs().max(an.abs()).max(1.0);
                        assert!(
                            (fd - an).abs() < tol,
                            "{method:?} {cameras} camera(s) {:?}: ∂r{row}/∂{} analytic {an} vs finite difference {fd}",
                            prob.kinds[k],
                            prob.param_name(b, c)
                        );
                    }
                }
                col += prob.dims[b];
            }
        }
        assert_eq!(kinds_seen.len(), 6, "every residual kind was checked");
    }

    /// The per-thread frame-pose memo serves exactly what a fresh evaluation gives, whatever
    /// was evaluated before in the thread: problems over blocks with the same image indices
    /// and parameter values but another model (another method; another POS attitude, which
    /// only the reference rotations hold), parameter values that change and change back,
    /// residuals without and then with Jacobian.
    #[test]
    fn the_frame_pose_memo_gives_what_a_fresh_evaluation_gives() {
        let block = rig_block(2);
        let mut turned = block.clone();
        for im in &mut turned.images {
            im.body_to_ground *= crate::geometry::rotation_opk(&Vec3::new(0.01, -0.02, 0.03));
        }
        let probs = [
            IsoProblem::new(&block, opts(Method::Method2, 2)),
            IsoProblem::new(&turned, opts(Method::Method2, 2)),
            IsoProblem::new(&block, opts(Method::Method1, 2)),
        ];
        let start = start_points(&block, &probs[0]);
        let fresh = |prob: &IsoProblem, obs: usize, x: &Params| {
            let (xc, rc, parts) = prob.frame_pose(prob.block.observations[obs].image, x, true);
            let parts = pose_factors(&rc.transpose(), &parts, &prob.dims);
            let width: usize = prob.residuals[obs].params.iter().map(|&b| prob.dims[b]).sum();
            let (mut r, mut jac) = (vec![0.0; 2], vec![0.0; 2 * width]);
            prob.image_residual_at(obs, &xc, &rc, Some(&parts), x, &mut r, Some(&mut jac), true);
            (r, jac)
        };
        let xs: Vec<Vec<Params>> = (0..2)
            .map(|step| {
                probs
                    .iter()
                    .map(|prob| {
                        let mut x = prob.initial_params(&start);
                        for (b, &d) in prob.dims.iter().enumerate() {
                            let delta: Vec<f64> = (0..d).map(|c| 1e-4 * step as f64 * ((b + c) % 5) as f64).collect();
                            let mut v = x.block(b).to_vec();
                            prob.retract(b, &mut v, &delta);
                            x.block_mut(b).copy_from_slice(&v);
                        }
                        x
                    })
                    .collect()
            })
            .collect();
        // The turned block's problem starts from the same values: only its model differs.
        assert_eq!(xs[0][0].values, xs[0][1].values);
        let mut checked = 0;
        for (step, jac_first) in [(0, false), (1, true), (0, true), (1, false)] {
            for m in [0, 1, 2, 0] {
                let (prob, x) = (&probs[m], &xs[step][m]);
                for k in 0..prob.residuals.len() {
                    let ResidualKind::Image { obs } = prob.kinds[k] else { continue };
                    let width: usize = prob.residuals[k].params.iter().map(|&b| prob.dims[b]).sum();
                    let (mut r, mut jac) = (vec![0.0; 2], vec![0.0; 2 * width]);
                    if !jac_first {
                        prob.evaluate(k, x, &mut r, None);
                        assert_eq!(r, fresh(prob, obs, x).0, "residual {k} of problem {m} without Jacobian");
                    }
                    prob.evaluate(k, x, &mut r, Some(&mut jac));
                    assert_eq!(
                        (r.clone(), jac.clone()),
                        fresh(prob, obs, x),
                        "residual {k} of problem {m}, values {step}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 100, "{checked}");
    }

    /// A memo key sees a change of any one value it covers, down to the bit (−0.0 against
    /// 0.0), and nothing outside; adjacent blocks share a span; runs that do not fit give no
    /// key (the entry is then never served).
    #[test]
    fn a_memo_key_sees_every_bit_of_its_values_and_only_those() {
        let mut x = Params::new(&[6, 4, 3, 3, 2, 6]);
        for (i, v) in x.values.iter_mut().enumerate() {
            *v = 0.1 * i as f64 - 1.0;
        }
        x.values[6] = 0.0;
        let blocks = [0usize, 2, 3, 5];
        let runs = |x: &Params| blocks.map(|b| (x.offsets[b], x.offsets[b + 1]));
        let key = MemoKey::new(runs(&x).into_iter(), &x).expect("18 values fit");
        // Blocks 2 and 3 are adjacent: one span of six.
        assert_eq!(&key.spans[..key.n_spans], &[(0, 6), (10, 6), (18, 6)]);
        assert!(key.matches(&x));
        let covered: Vec<usize> = blocks.iter().flat_map(|&b| x.offsets[b]..x.offsets[b + 1]).collect();
        for i in 0..x.values.len() {
            let mut y = x.clone();
            y.values[i] = if y.values[i] == 0.0 { -0.0 } else { f64::from_bits(y.values[i].to_bits() ^ 1) };
            assert_eq!(key.matches(&y), !covered.contains(&i), "value {i}");
        }
        let mut nan = x.clone();
        nan.values[0] = f64::NAN;
        assert!(!key.matches(&nan));
        // A shorter vector holds none of the key's last span.
        let short = Params::new(&[6, 4, 3, 3]);
        assert!(!key.matches(&short));
        let wide = Params::new(&[MEMO_VALUES + 1]);
        assert!(MemoKey::new([(0, MEMO_VALUES + 1)].into_iter(), &wide).is_none());
        let many = Params::new(&[1; 2 * MEMO_SPANS]);
        assert!(MemoKey::new((0..MEMO_SPANS + 1).map(|i| (2 * i, 2 * i + 1)), &many).is_none());
    }

    /// The assembly's wide (AVX2) and plain copies give the same bits: a rig block under
    /// Method 2 (residual blocks on several reduced blocks of sizes 3, 6 and 8, so every
    /// kernel runs) and a one-camera block (its mounting folded), five fixed iterations each,
    /// compared value by value.
    #[test]
    fn the_wide_and_the_plain_assembly_give_the_same_bits() {
        use crate::adjust::lsq::{Solver, SolverOptions};
        use crate::adjust::simd;
        let _switch = simd::SWITCH_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        if !simd::wide_available() {
            eprintln!("skipped: this CPU (or ISOPIPE_NO_SIMD) runs the plain copy only");
            return;
        }
        // The rig's system is formed from the observations; one camera's is folded
        // (`Problem::derived_links`), so the fold's two copies are compared too.
        for cameras in [3, 1] {
            let block = rig_block(cameras);
            let prob = IsoProblem::new(&block, opts(Method::Method2, cameras));
            assert_eq!(prob.derived_links().is_empty(), cameras > 1);
            let start = prob.initial_params(&start_points(&block, &prob));
            let run = |wide: bool| {
                simd::set_wide_enabled(wide);
                let mut x = start.clone();
                let mut solver = Solver::new(&prob).unwrap();
                let o = SolverOptions { max_iterations: 5, fixed_iterations: true, ..Default::default() };
                let s = solver.solve(&mut x, &o).unwrap();
                simd::set_wide_enabled(true);
                (x, s)
            };
            let (xw, sw) = run(true);
            let (xp, sp) = run(false);
            assert!(sw.final_cost < sw.initial_cost, "{} → {}", sw.initial_cost, sw.final_cost);
            assert_eq!(sw.final_cost.to_bits(), sp.final_cost.to_bits(), "{} vs {}", sw.final_cost, sp.final_cost);
            let differ = xw.values.iter().zip(&xp.values).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
            assert_eq!(differ, 0, "{cameras} camera(s): {differ} of {} values differ", xw.values.len());
        }
    }

    /// The problem without its derived links: the solver forms every row from the observations.
    struct Unfolded<'a>(&'a IsoProblem<'a>);

    impl Problem for Unfolded<'_> {
        fn param_dims(&self) -> &[usize] {
            self.0.param_dims()
        }
        fn eliminated(&self) -> &[bool] {
            self.0.eliminated()
        }
        fn residual_blocks(&self) -> &[ResidualBlock] {
            self.0.residual_blocks()
        }
        fn evaluate(&self, k: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
            self.0.evaluate(k, x, r, jac)
        }
        fn retract(&self, b: usize, values: &mut [f64], delta: &[f64]) {
            self.0.retract(b, values, delta)
        }
    }

    /// Method 2's mounting folded into the exposures' rows ([`Problem::derived_links`]): each
    /// image residual's lever-arm and boresight columns are its exposure's times the link's
    /// factor, and the folded reduced system, damping diagonal, solution and point covariances
    /// are the ones the observations give directly. One camera with its interior orientation
    /// and the GNSS error models estimated, so that blocks after the mounting and residuals
    /// without a point are in the system too. A rig gets no links.
    #[test]
    fn folding_the_mounting_gives_the_system_the_observations_give() {
        use crate::adjust::lsq::{Solver, SolverOptions};
        assert!(IsoProblem::new(&rig_block(3), opts(Method::Method2, 3)).derived_links().is_empty());
        assert!(IsoProblem::new(&rig_block(1), opts(Method::Method1, 1)).derived_links().is_empty());
        let block = rig_block(1);
        let prob = IsoProblem::new(&block, opts(Method::Method2, 1));
        let links = prob.derived_links();
        let exposures = prob.image_block.iter().flatten().collect::<std::collections::HashSet<_>>().len();
        assert_eq!(links.len(), 2 * exposures, "a lever arm and a boresight link per exposure");
        let x = moved_start(&block, &prob);
        // J_derived = J_base · A, residual by residual.
        let mut checked = 0;
        for (k, rb) in prob.residuals.iter().enumerate() {
            let ResidualKind::Image { .. } = prob.kinds[k] else { continue };
            let width: usize = rb.params.iter().map(|&b| prob.dims[b]).sum();
            let (mut r, mut jac) = (vec![0.0; 2], vec![0.0; 2 * width]);
            prob.evaluate(k, &x, &mut r, Some(&mut jac));
            let col_of = |blk: usize| {
                let at = rb.params.iter().position(|&p| p == blk).unwrap();
                rb.params[..at].iter().map(|&p| prob.dims[p]).sum::<usize>()
            };
            for l in links.iter().filter(|l| l.base == rb.params[0]) {
                let dd = prob.dims[l.derived];
                let mut a = vec![0.0; 6 * dd];
                prob.derived_factor(l, &x, &mut a);
                let (cb, cd) = (col_of(l.base), col_of(l.derived));
                for row in 0..2 {
                    for c in 0..dd {
                        let folded: f64 = (0..6).map(|i| jac[row * width + cb + i] * a[i * dd + c]).sum();
                        let direct = jac[row * width + cd + c];
                        assert!(
                            (folded - direct).abs() <= 1e-10 * direct.abs().max(1.0),
                            "residual {k} row {row}, {}: J_base·A {folded} vs {direct}",
                            prob.param_name(l.derived, c)
                        );
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > 100, "{checked}");
        let plain_problem = Unfolded(&prob);
        let mut folded = Solver::new(&prob).unwrap();
        let mut plain = Solver::new(&plain_problem).unwrap();
        assert_eq!(folded.nnz(), plain.nnz(), "the same pattern of S");
        // Relative to the largest entry: S to rounding; what goes through S⁻¹ to rounding
        // times its condition.
        let close = |a: &[f64], b: &[f64], tol: f64, what: &str| {
            let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let worst = a.iter().zip(b).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(worst <= tol * scale, "{what}: differs by {worst:e} (largest entry {scale:e})");
        };
        let (vf, df) = folded.normal_values(&x).unwrap();
        let (vp, dp) = plain.normal_values(&x).unwrap();
        close(&vf, &vp, 1e-12, "S");
        close(&df, &dp, 1e-12, "the damping diagonal");
        let lin_f = folded.linearize(&x, None).unwrap();
        let lin_p = plain.linearize(&x, None).unwrap();
        for &pb in prob.point_block.iter().step_by(7) {
            let (qf, qp) = (folded.point_covariance_solve(pb, &lin_f), plain.point_covariance_solve(pb, &lin_p));
            close(qf.as_slice(), qp.as_slice(), 1e-8, "a point's covariance");
        }
        // To convergence, on a well-posed version (the test options free all eight interior
        // orientation terms, the GNSS drift and the event offset on a small block: a minimum
        // too flat to compare): two roundings of one system reach one minimum.
        let mut posed_opts = opts(Method::Method2, 1);
        posed_opts.mounts[0].estimate_iop = [true, true, true, false, false, false, false, false];
        (posed_opts.gnss_shift, posed_opts.event_time_offset) = (GnssShift::None, false);
        let prob = IsoProblem::new(&block, posed_opts);
        let plain_problem = Unfolded(&prob);
        let (mut folded, mut plain) = (Solver::new(&prob).unwrap(), Solver::new(&plain_problem).unwrap());
        let o = SolverOptions::default();
        let start = prob.initial_params(&start_points(&block, &prob));
        let (mut xf, mut xp) = (start.clone(), start);
        let sf = folded.solve(&mut xf, &o).unwrap();
        let sp = plain.solve(&mut xp, &o).unwrap();
        assert!(sf.final_cost < 1e-3 * sf.initial_cost, "{} → {}", sf.initial_cost, sf.final_cost);
        assert!(
            (sf.final_cost - sp.final_cost).abs() <= 1e-9 * sp.final_cost,
            "{} vs {}",
            sf.final_cost,
            sp.final_cost
        );
        for (b, &d) in prob.dims.iter().enumerate() {
            let (vf, vp) = (xf.block(b), xp.block(b));
            for c in 0..d {
                assert!(
                    (vf[c] - vp[c]).abs() <= 1e-8 * vp[c].abs().max(1.0),
                    "{}: {} vs {}",
                    prob.param_name(b, c),
                    vf[c],
                    vp[c]
                );
            }
        }
    }

    #[test]
    fn method1_jacobians_match_central_differences() {
        check_jacobians(Method::Method1, 1);
    }

    #[test]
    fn method2_jacobians_match_central_differences() {
        check_jacobians(Method::Method2, 1);
    }

    #[test]
    fn rig_jacobians_match_central_differences_with_a_side_looking_camera() {
        check_jacobians(Method::Method1, 3);
        check_jacobians(Method::Method2, 3);
    }

    /// Where the IOP is fixed, the measured photo coordinates are corrected once, when the
    /// problem is made: its image residuals and their Jacobians on the shared blocks are then
    /// bit for bit those of the same problem with the IOP adjusted, at the same values (a lens
    /// with every distortion term non-zero, and a principal point offset).
    #[test]
    fn the_fixed_iop_correction_made_once_gives_the_adjusted_iop_bits() {
        let block = rig_block(2);
        let free = IsoProblem::new(&block, opts(Method::Method2, 2));
        let mut fixed_opts = opts(Method::Method2, 2);
        fixed_opts.mounts.iter_mut().for_each(|m| m.estimate_iop = [false; 8]);
        let fixed = IsoProblem::new(&block, fixed_opts);
        assert!(free.iop_block.iter().all(Option::is_some) && fixed.iop_block.iter().all(Option::is_none));
        let start = start_points(&block, &free);
        let (xf, xx) = (free.initial_params(&start), fixed.initial_params(&start));
        let mut checked = 0;
        for (k, kind) in fixed.kinds.iter().enumerate() {
            let ResidualKind::Image { obs } = *kind else { continue };
            let kf = free.kinds.iter().position(|q| *q == ResidualKind::Image { obs }).unwrap();
            let width = |p: &IsoProblem, k: usize| p.residuals[k].params.iter().map(|&b| p.dims[b]).sum::<usize>();
            let (wx, wf) = (width(&fixed, k), width(&free, kf));
            let (mut rx, mut rf) = ([0.0; 2], [0.0; 2]);
            let (mut jx, mut jf) = (vec![0.0; 2 * wx], vec![0.0; 2 * wf]);
            fixed.evaluate(k, &xx, &mut rx, Some(&mut jx));
            free.evaluate(kf, &xf, &mut rf, Some(&mut jf));
            assert_eq!(rx.map(f64::to_bits), rf.map(f64::to_bits), "observation {obs}");
            // The fixed problem's columns are the free one's first (the IOP's come last).
            for row in 0..2 {
                let (a, b) = (&jx[row * wx..(row + 1) * wx], &jf[row * wf..row * wf + wx]);
                assert!(a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits()), "observation {obs} row {row}");
            }
            checked += 1;
        }
        assert_eq!(checked, block.observations.len());
    }

    #[test]
    fn the_lead_frame_stays_the_lead_when_its_observations_are_gone() {
        let full = rig_block(3);
        let mut block = full.clone();
        // Every observation of the nadir frame of the first exposure removed.
        block.observations.retain(|o| o.image != 0);
        for method in [Method::Method1, Method::Method2] {
            let a = IsoProblem::new(&full, opts(method, 3));
            let b = IsoProblem::new(&block, opts(method, 3));
            assert_eq!(a.lead_image[1], Some(0));
            assert_eq!(b.lead_image[1], Some(0), "{method:?}: the same lead, so the same unknowns");
            assert_eq!(a.param_dims(), b.param_dims());
            assert!(b.image_block[0].is_some(), "the lead frame keeps its pose");
        }
    }

    #[test]
    fn a_rig_exposure_is_one_pos_observation_and_one_unknown_pose() {
        let block = rig_block(3);
        for method in [Method::Method1, Method::Method2] {
            let prob = IsoProblem::new(&block, opts(method, 3));
            let pos = prob.kinds.iter().filter(|k| matches!(k, ResidualKind::PosPosition { .. })).count();
            assert_eq!(pos, 6, "{method:?}: one POS observation per exposure");
            let exposures: std::collections::HashSet<_> = prob.image_block.iter().flatten().collect();
            assert_eq!(exposures.len(), 6);
            assert!(prob.lever_block.iter().chain(&prob.boresight_block).chain(&prob.iop_block).all(|b| b.is_some()));
        }
    }

    #[test]
    fn residuals_vanish_at_truth_at_any_attitude() {
        for cameras in [1, 3] {
            let block = rig_block(cameras);
            for method in [Method::Method1, Method::Method2] {
                let mut o = opts(method, cameras);
                for (c, m) in o.mounts.iter_mut().enumerate() {
                    (m.lever_arm_m, m.boresight_rad) = true_mount(c);
                }
                let prob = IsoProblem::new(&block, o);
                let truth: Vec<Vec3> = block
                    .points
                    .iter()
                    .map(|p| {
                        let g: Vec<f64> = p.name.split(' ').map(|v| v.parse().unwrap()).collect();
                        truth_point(g[0], g[1])
                    })
                    .collect();
                let x = prob.initial_params(&truth);
                for (k, rb) in prob.residual_blocks().iter().enumerate() {
                    let mut r = vec![0.0; rb.dim];
                    prob.evaluate(k, &x, &mut r, None);
                    assert!(r.iter().all(|v| v.abs() < 1e-6), "{method:?} {cameras}: {:?}: {r:?}", prob.kinds[k]);
                }
                for (i, im) in block.images.iter().enumerate().filter(|(i, _)| prob.image_block[*i].is_some()) {
                    let (la, bs) = true_mount(im.camera);
                    let truth = CameraPose::from_pos(&im.pos_m, &im.body_to_ground, &la, &rotation_opk(&bs));
                    let (xc, rc) = prob.camera_pose(i, &x);
                    assert!((xc - truth.center_m).norm() < 1e-9 && (rc - truth.cam_to_ground).norm() < 1e-12);
                    let (xp, rbody) = prob.body_pose(i, &x);
                    assert!((xp - im.pos_m).norm() < 1e-9 && (rbody - im.body_to_ground).norm() < 1e-12);
                }
            }
        }
    }
}

#[cfg(test)]
mod pos_covariance_tests {
    use super::*;

    /// A record with position–attitude correlations: the position and (conditional) attitude
    /// residuals' squares add up to the full 6×6 Mahalanobis distance of its misfit.
    #[test]
    fn correlated_pos_residuals_give_the_full_mahalanobis_distance() {
        let camera = crate::geometry::Camera::pinhole(1000, 800, 0.01, 20.0);
        let rb = rotation_opk(&Vec3::new(0.02, -0.01, 0.3));
        let sp =
            crate::block::Sigma3::along(Vec3::new(0.05, 0.08, 0.12), &rotation_opk(&Vec3::new(0.1, 0.2, 0.3))).unwrap();
        let sa = crate::block::Sigma3::isotropic(20.0 / crate::geometry::ARCSEC_PER_RAD);
        let c = Mat3::new(0.4, -0.2, 0.1, 0.0, 0.3, -0.25, 0.2, 0.1, 0.35)
            * (0.08 * 20.0 / crate::geometry::ARCSEC_PER_RAD);
        let images: Vec<crate::block::BlockImage> = (0..2)
            .map(|i| crate::block::BlockImage {
                name: format!("i{i}"),
                pos_m: Vec3::new(100.0 * i as f64, 0.0, 500.0),
                body_to_ground: rb,
                sigma_pos: sp.clone(),
                sigma_att: sa.clone(),
                camera: 0,
                exposure: i,
                time_s: None,
                strip: 0,
                velocity_mps: None,
                pos_att_cov: Some(c),
            })
            .collect();
        let points = vec![crate::block::BlockPoint { name: "p".into(), control: None }];
        let observations = (0..2)
            .map(|i| crate::block::BlockObservation { image: i, point: 0, col_px: 500.0, row_px: 400.0, sigma_px: 0.5 })
            .collect();
        let block = Block {
            cameras: vec![camera],
            camera_names: vec![String::new()],
            strips: vec!["1".into()],
            images,
            points,
            observations,
            frame: None,
        };
        let mount = Mount {
            lever_arm_m: Vec3::new(0.1, 0.2, 0.3),
            boresight_rad: Vec3::new(0.0, 0.0, std::f64::consts::PI),
            estimate_lever_arm: false,
            estimate_boresight: false,
            lever_arm_sigma_m: None,
            boresight_sigma_rad: None,
            estimate_iop: [false; 8],
        };
        let prob = IsoProblem::new(&block, ModelOptions::single(Method::Method2, mount));
        let mut x = prob.initial_params(&[Vec3::new(50.0, 0.0, 0.0)]);
        // Move the first exposure's pose off its POS.
        let b = prob.image_block[0].unwrap();
        let mut v = x.block(b).to_vec();
        prob.retract(b, &mut v, &[0.03, -0.05, 0.08, 1e-4, -2e-4, 1.5e-4]);
        x.block_mut(b).copy_from_slice(&v);
        let mut sum = 0.0;
        for (k, kind) in prob.kinds.iter().enumerate() {
            if matches!(kind, ResidualKind::PosPosition { image: 0 } | ResidualKind::PosAttitude { image: 0 }) {
                let mut r = [0.0; 3];
                prob.evaluate(k, &x, &mut r, None);
                sum += r.iter().map(|v| v * v).sum::<f64>();
            }
        }
        let (t, rot) = prob.exposure_pose(b, &x);
        let m = t - block.images[0].pos_m;
        let a = log_so3(&(rb.transpose() * rot));
        let mut full = nalgebra::Matrix6::<f64>::zeros();
        full.fixed_view_mut::<3, 3>(0, 0).copy_from(&sp.cov());
        full.fixed_view_mut::<3, 3>(3, 3).copy_from(&sa.cov());
        full.fixed_view_mut::<3, 3>(0, 3).copy_from(&c);
        full.fixed_view_mut::<3, 3>(3, 0).copy_from(&c.transpose());
        let e = nalgebra::Vector6::new(m[0], m[1], m[2], a[0], a[1], a[2]);
        let d2 = (e.transpose() * full.try_inverse().unwrap() * e)[(0, 0)];
        assert!((sum - d2).abs() < 1e-9 * d2, "{sum} vs {d2}");
        // And without the correlation the two differ: the test can fail.
        let plain = e.fixed_rows::<3>(0).transpose() * sp.cov().try_inverse().unwrap() * e.fixed_rows::<3>(0)
            + e.fixed_rows::<3>(3).transpose() * sa.cov().try_inverse().unwrap() * e.fixed_rows::<3>(3);
        assert!((plain[(0, 0)] - d2).abs() > 1e-3 * d2);
    }
}
