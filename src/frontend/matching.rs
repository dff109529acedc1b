//! POS-guided matching of a frame pair and geometric verification.
//!
//! For a keypoint in frame A, its ray meets the terrain planes `z_min` and `z_max`; both
//! points projected into frame B bound the POS-predicted epipolar segment on which the
//! match must lie (the epipolar line of the POS relative orientation, cut to the height
//! range). Only B keypoints within `search_radius_px` of that segment are compared (found
//! through `spatial::PointIndex2`), then the Lowe ratio test and a mutual check (the same
//! guided search from B to A) select putative matches, and a fundamental matrix RANSAC
//! (OpenCV, via `cv`) keeps the inliers.
//!
//! POS attitude and a first-guess camera can put the prediction tens to hundreds of pixels
//! off (and consumer-drone metadata can be wrong by 180° in heading: brighton_beach strip 2).
//! With `refine_prediction` a coarse pass (a spread subset of A keypoints, wide radius, ratio
//! test) first fits a robust affine correction from predicted to found
//! positions in B. It tries the POS as given and, when that does not explain the pair well,
//! the hypotheses that A's, B's or both frames' headings are off by 180° (each frame's pose
//! turned exactly, so the affine map only absorbs the remaining, small errors); the
//! hypothesis with most inliers wins. When none fits, brute-force matching of keypoint subsets
//! (`fallback_keypoints` each, when set) may. The fine pass then searches around corrected predictions
//! with the small radius.

use std::borrow::Cow;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::features::Features;
use super::pairs::{ray_plane_point, FrameGeometry, ImagePair};
use super::FrontendError;
use crate::cv::{self, FundamentalMethod};
use crate::spatial::{nearest_on_segment, PointIndex2};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VerifyMethod {
    /// OpenCV `FM_RANSAC`.
    Ransac,
    /// OpenCV `USAC_MAGSAC`.
    Magsac,
}

/// Matching settings (the `[matching]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatchConfig {
    /// Radius around the predicted segment, full-frame px (default 40).
    pub search_radius_px: f64,
    /// Lowe ratio: best distance < ratio × second best (default 0.8).
    pub ratio: f64,
    /// Keep a match only when it is also the best from B to A (default true).
    pub mutual: bool,
    /// Fit an affine correction of the prediction in a coarse pass first (default true).
    pub refine_prediction: bool,
    /// Coarse pass: search radius (default 250 px) and number of A keypoints (default 1500).
    pub coarse_radius_px: f64,
    pub coarse_keypoints: usize,
    /// Also try the coarse pass with either or both frames' headings turned by 180° when the
    /// POS as given does not explain the pair well (default true).
    pub try_heading_flips: bool,
    /// Brute-force fallback when no coarse pass fits: keypoints per frame (default 0 = off;
    /// about 3000 copes with a POS that is wildly off, at ~10⁷ distances per pair).
    pub fallback_keypoints: usize,
    /// Geometric verification (default `ransac`).
    pub verify: VerifyMethod,
    /// RANSAC threshold, full-frame px (default 3).
    pub ransac_threshold_px: f64,
    pub ransac_confidence: f64,
    pub ransac_max_iters: u32,
    /// A pair with fewer inliers is not verified and gives no matches (default 15).
    pub min_inliers: usize,
    /// Local parallax check of the verified matches (default true): a match whose position
    /// along its epipolar segment (its height) disagrees with its neighbours' by more than
    /// `parallax_tolerance_px` — and with fewer than two of them agreeing — is a wrong partner
    /// on a repetitive pattern along the epipolar line, which the fundamental matrix cannot see.
    pub parallax_check: bool,
    /// Smallest tolerance of that check (px; the pair's own robust spread can raise it;
    /// default 2).
    pub parallax_tolerance_px: f64,
    /// Neighbours each match is compared with (default 8).
    pub parallax_neighbours: usize,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            search_radius_px: 40.0,
            ratio: 0.8,
            mutual: true,
            refine_prediction: true,
            coarse_radius_px: 250.0,
            coarse_keypoints: 1500,
            try_heading_flips: true,
            fallback_keypoints: 0,
            verify: VerifyMethod::Ransac,
            ransac_threshold_px: 3.0,
            ransac_confidence: 0.999,
            ransac_max_iters: 10_000,
            min_inliers: 15,
            parallax_check: true,
            parallax_tolerance_px: 2.0,
            parallax_neighbours: 8,
        }
    }
}

impl MatchConfig {
    pub fn validate(&self) -> Result<(), FrontendError> {
        let bad = |m: &str| Err(FrontendError::Config(m.into()));
        if !(self.search_radius_px > 0.0) || !(self.coarse_radius_px > 0.0) {
            return bad("matching radii must be > 0");
        }
        if !(self.ratio > 0.0 && self.ratio <= 1.0) {
            return bad("matching.ratio must be in (0, 1]");
        }
        if !(self.ransac_threshold_px > 0.0) || !(self.ransac_confidence > 0.0 && self.ransac_confidence < 1.0) {
            return bad("matching.ransac_threshold_px must be > 0 and ransac_confidence in (0, 1)");
        }
        if !(self.parallax_tolerance_px > 0.0 && self.parallax_tolerance_px.is_finite()) {
            return bad("matching.parallax_tolerance_px must be > 0");
        }
        if self.parallax_neighbours < 3 {
            return bad("matching.parallax_neighbours must be ≥ 3");
        }
        Ok(())
    }
}

/// Height range of the terrain (ground frame z, m).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TerrainRange {
    pub z_min_m: f64,
    pub z_max_m: f64,
}

impl TerrainRange {
    pub fn mean_m(&self) -> f64 {
        0.5 * (self.z_min_m + self.z_max_m)
    }
}

/// How far off the POS prediction of a pair can be: the a-priori σ of the POS (and of the
/// nominal boresight, when it has one). The coarse pass searches at least three times the
/// predicted error, so that consumer-grade attitudes (degrees) do not fail the pass that the
/// default radius sizes for survey-grade ones.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PosPrior {
    pub position_sigma_m: f64,
    /// Attitude σ per frame, POS and mounting combined (rad).
    pub attitude_sigma_rad: f64,
}

impl PosPrior {
    /// 3σ of the relative prediction error between two frames (px): both frames' tilts move the
    /// prediction by `f·σ`, their headings by `r·σ` at `r` from the centre (half the diagonal
    /// at most), their positions by `f·σ/H` at height `H` above the terrain.
    pub fn search_radius_px(&self, a: &FrameGeometry, b: &FrameGeometry, terrain_m: f64) -> f64 {
        let f_px = a.camera.focal_mm / a.camera.pixel_size_mm;
        let half_diag = 0.5 * (a.camera.width_px as f64).hypot(a.camera.height_px as f64);
        let h = (0.5 * (a.pose.center_m[2] + b.pose.center_m[2]) - terrain_m).max(1.0);
        let att = std::f64::consts::SQRT_2 * self.attitude_sigma_rad * (f_px + half_diag);
        let pos = std::f64::consts::SQRT_2 * self.position_sigma_m * f_px / h;
        3.0 * att.hypot(pos)
    }
}

/// Outcome of the coarse pass that corrects the POS prediction of a pair.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CoarsePass {
    /// `refine_prediction = false`, or an exhaustive match.
    #[default]
    Off,
    /// The guided wide-radius search found the correction.
    Guided,
    /// The brute-force subset match found it.
    BruteForce,
    /// Neither did: the fine pass searched twice the fine radius around the raw prediction.
    Failed,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MatchStats {
    pub keypoints_a: usize,
    pub keypoints_b: usize,
    /// Descriptor distances computed (both directions, coarse pass included).
    pub candidates_compared: u64,
    /// What brute-force matching would compute: `keypoints_a × keypoints_b`.
    pub exhaustive_comparisons: u64,
    /// A keypoints whose prediction fell inside B.
    pub predicted_in_b: usize,
    /// After ratio test and mutual check.
    pub putative: usize,
    /// Fundamental-matrix inliers (0 when not verified).
    pub inliers: usize,
    pub verified: bool,
    /// Affine correction of the prediction (2×3 row-major) when the coarse pass found one.
    pub prediction_correction: Option<[f64; 6]>,
    /// How the coarse pass found the correction.
    pub coarse_pass: CoarsePass,
    /// Heading hypothesis the matches were found under: (A, B) turned by 180°.
    pub heading_flipped: [bool; 2],
    /// Median distance of the inliers from their (corrected) predicted segment, px (`None`
    /// without inliers).
    pub median_segment_offset_px: Option<f64>,
    /// Coarse-pass inliers of the best hypothesis that keeps the two frames' relative heading,
    /// and of the best one that turns it by 180° (`None`: not tried, or no fit).
    pub coarse_inliers_same: Option<usize>,
    pub coarse_inliers_turned: Option<usize>,
    /// Verified matches removed by the local parallax check.
    pub parallax_rejected: usize,
    /// Search radius of the coarse pass (px): `coarse_radius_px`, or 3σ of the POS prediction.
    pub coarse_radius_px: f64,
}

impl MatchStats {
    /// Whether the image content says the two POS headings differ from the truth by 180°
    /// relative to each other: the heading hypothesis, and a half-turn left in the correction.
    pub fn relative_heading_flip(&self) -> Option<bool> {
        let c = self.prediction_correction?;
        Some(relative_flip(self.heading_flipped, &c))
    }

    /// Whether the pair's relative heading is decided by a clear margin: the chosen state's
    /// coarse inliers reach `decisive` ([`decisive_inliers`]) and at least twice those of the
    /// other state (which counts as none when it found no fit or was not needed).
    pub fn heading_decisive(&self, decisive: usize) -> bool {
        let Some(turned) = self.relative_heading_flip() else { return false };
        let (chosen, other) = if turned {
            (self.coarse_inliers_turned, self.coarse_inliers_same)
        } else {
            (self.coarse_inliers_same, self.coarse_inliers_turned)
        };
        let Some(chosen) = chosen else { return false };
        chosen >= decisive && other.is_none_or(|o| chosen >= HEADING_MARGIN * o)
    }
}

/// A turned heading hypothesis must find this many times the coarse inliers of the POS as
/// given (and of the other relative state) to be believed: on repetitive ground a wrong
/// hypothesis always finds some.
pub const HEADING_MARGIN: usize = 2;

/// Coarse inliers from which the POS as given counts as explaining a pair (no other
/// heading hypothesis is tried).
pub fn confident_inliers(cfg: &MatchConfig) -> usize {
    3 * cfg.min_inliers.max(8)
}

/// Coarse inliers a heading state needs (besides the margin over the other state) to count
/// as evidence: a turned hypothesis to replace the POS as given, a pair to vote on its frames'
/// headings.
pub fn decisive_inliers(cfg: &MatchConfig) -> usize {
    2 * cfg.min_inliers.max(8)
}

/// Relative heading state of a hypothesis and its correction: the frames' turns and a
/// half-turn left in the affine map.
fn relative_flip(flip: [bool; 2], c: &[f64; 6]) -> bool {
    let turned = c[3].atan2(c[0]).abs() > std::f64::consts::FRAC_PI_2;
    flip[0] ^ flip[1] ^ turned
}

/// Verified matches of one pair: `(keypoint in a, keypoint in b)`, sorted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairMatches {
    pub a: usize,
    pub b: usize,
    pub matches: Vec<(u32, u32)>,
    pub stats: MatchStats,
}

/// Squared L2 distance of byte descriptors (SIFT). Sixteen independent lanes of i16
/// differences let the compiler use packed multiply-add (about 1.8× faster than a plain loop
/// on SSE2, measured 21 vs 39 ns per 128-byte pair).
#[inline]
pub fn l2_squared(a: &[u8], b: &[u8]) -> u32 {
    let mut acc = [0i32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..16 {
            let d = x[k] as i16 - y[k] as i16;
            acc[k] += d as i32 * d as i32;
        }
    }
    let mut s: i32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        let d = *x as i32 - *y as i32;
        s += d * d;
    }
    s as u32
}

/// Hamming distance of binary descriptors (ORB, AKAZE).
#[inline]
pub fn hamming(a: &[u8], b: &[u8]) -> u32 {
    let mut s = 0u32;
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        let x = u64::from_le_bytes(x.try_into().unwrap_or([0; 8]));
        let y = u64::from_le_bytes(y.try_into().unwrap_or([0; 8]));
        s += (x ^ y).count_ones();
    }
    for (x, y) in ra.iter().zip(rb) {
        s += (x ^ y).count_ones();
    }
    s
}

/// The ratio test on raw distances: squared L2 compares squared, Hamming compares plain.
fn passes_ratio(best: u32, second: Option<u32>, ratio: f64, binary: bool) -> bool {
    match second {
        None => true,
        Some(s) => {
            let r = if binary { ratio } else { ratio * ratio };
            (best as f64) < r * s as f64
        }
    }
}

fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    nearest_on_segment(p, a, b).1.sqrt()
}

fn apply_affine(m: &[f64; 6], p: [f64; 2]) -> [f64; 2] {
    [m[0] * p[0] + m[1] * p[1] + m[2], m[3] * p[0] + m[4] * p[1] + m[5]]
}

/// The POS-predicted segment in `to` of keypoint `(col, row)` of `from`, or `None` when a
/// height-range end does not project into the camera.
fn predicted_segment(
    from: &FrameGeometry,
    to: &FrameGeometry,
    col: f64,
    row: f64,
    terrain: &TerrainRange,
) -> Option<([f64; 2], [f64; 2])> {
    let lo = ray_plane_point(&from.camera, &from.pose, col, row, terrain.z_min_m)?;
    let hi = ray_plane_point(&from.camera, &from.pose, col, row, terrain.z_max_m)?;
    let p = to.camera.project(&to.pose.center_m, &to.pose.cam_to_ground, &lo)?;
    let q = to.camera.project(&to.pose.center_m, &to.pose.cam_to_ground, &hi)?;
    Some(([p.0, p.1], [q.0, q.1]))
}

/// One direction of guided search: for each `from` keypoint in `subset` (all when `None`),
/// the best `to` keypoint passing the ratio test, with its distance from the segment.
struct Directed {
    best: Vec<Option<(u32, f64)>>,
    compared: u64,
    predicted_inside: usize,
}

#[allow(clippy::too_many_arguments)]
fn guided_search(
    fa: &Features,
    ga: &FrameGeometry,
    fb: &Features,
    gb: &FrameGeometry,
    index_b: &PointIndex2,
    terrain: &TerrainRange,
    radius: f64,
    ratio: f64,
    correction: Option<&[f64; 6]>,
    subset: Option<&[usize]>,
) -> Directed {
    let binary = fa.detector.is_binary();
    let mut best = vec![None; fa.len()];
    let mut compared = 0u64;
    let mut predicted_inside = 0usize;
    let all: Vec<usize>;
    let ids = match subset {
        Some(s) => s,
        None => {
            all = (0..fa.len()).collect();
            &all
        }
    };
    let (wb, hb) = (gb.camera.width_px as f64, gb.camera.height_px as f64);
    for &i in ids {
        let k = &fa.keypoints[i];
        let Some((mut p, mut q)) = predicted_segment(ga, gb, k.col_px as f64, k.row_px as f64, terrain) else {
            continue;
        };
        if let Some(m) = correction {
            p = apply_affine(m, p);
            q = apply_affine(m, q);
        }
        let min = [p[0].min(q[0]) - radius, p[1].min(q[1]) - radius];
        let max = [p[0].max(q[0]) + radius, p[1].max(q[1]) + radius];
        if max[0] < 0.0 || max[1] < 0.0 || min[0] > wb || min[1] > hb {
            continue;
        }
        predicted_inside += 1;
        let da = fa.descriptor(i);
        let mut b1: Option<(u32, u32)> = None;
        let mut b2: Option<u32> = None;
        for j in index_b.within_segment(p, q, radius) {
            let d = if binary { hamming(da, fb.descriptor(j)) } else { l2_squared(da, fb.descriptor(j)) };
            compared += 1;
            match b1 {
                Some((bd, _)) if d >= bd => {
                    if b2.is_none_or(|s| d < s) {
                        b2 = Some(d);
                    }
                }
                _ => {
                    if let Some((bd, _)) = b1 {
                        b2 = Some(bd);
                    }
                    b1 = Some((d, j as u32));
                }
            }
        }
        if let Some((d, j)) = b1 {
            if passes_ratio(d, b2, ratio, binary) {
                let off = point_segment_distance(index_b.points()[j as usize], p, q);
                best[i] = Some((j, off));
            }
        }
    }
    Directed { best, compared, predicted_inside }
}

fn keypoint_index(f: &Features) -> PointIndex2 {
    let pts: Vec<[f64; 2]> = f.keypoints.iter().map(|k| [k.col_px as f64, k.row_px as f64]).collect();
    PointIndex2::new(&pts)
}

/// A frame's geometry under a heading hypothesis: as given, or turned by 180°.
fn turned(g: &FrameGeometry, flip: bool) -> Cow<'_, FrameGeometry> {
    if flip {
        Cow::Owned(g.heading_flipped())
    } else {
        Cow::Borrowed(g)
    }
}

/// Heading hypotheses of the coarse pass, (A turned, B turned), in the order tried.
const HEADING_HYPOTHESES: [[bool; 2]; 4] = [[false, false], [true, false], [false, true], [true, true]];

/// A coarse correction and its number of inliers.
struct CoarseFit {
    correction: [f64; 6],
    inliers: usize,
}

/// Inverts a 2×3 affine map; `None` when singular.
fn invert_affine(m: &[f64; 6]) -> Option<[f64; 6]> {
    let det = m[0] * m[4] - m[1] * m[3];
    if det.abs() < 1e-12 {
        return None;
    }
    let (a, b, c, d) = (m[4] / det, -m[1] / det, -m[3] / det, m[0] / det);
    Some([a, b, -(a * m[2] + b * m[5]), c, d, -(c * m[2] + d * m[5])])
}

/// Indices of up to `n` keypoints spread over the list (features are stored strongest-first
/// per bucket, so an even stride keeps the spatial spread).
fn spread_subset(len: usize, n: usize) -> Vec<usize> {
    if len <= n {
        return (0..len).collect();
    }
    (0..n).map(|k| k * len / n).collect()
}

/// Affine map from POS-predicted B positions (mean terrain) to the B positions of coarse
/// matches `(a keypoint, b keypoint)`, fitted robustly; `None` with too few inliers.
fn fit_correction(
    fa: &Features,
    ga: &FrameGeometry,
    fb: &Features,
    gb: &FrameGeometry,
    terrain: &TerrainRange,
    found: &[(usize, usize)],
    cfg: &MatchConfig,
) -> Result<Option<CoarseFit>, FrontendError> {
    let z = terrain.mean_m();
    let mut pred = Vec::with_capacity(found.len());
    let mut obs = Vec::with_capacity(found.len());
    for &(i, j) in found {
        let k = &fa.keypoints[i];
        let Some(g) = ray_plane_point(&ga.camera, &ga.pose, k.col_px as f64, k.row_px as f64, z) else {
            continue;
        };
        let Some(p) = gb.camera.project(&gb.pose.center_m, &gb.pose.cam_to_ground, &g) else {
            continue;
        };
        let kb = &fb.keypoints[j];
        pred.push([p.0, p.1]);
        obs.push([kb.col_px as f64, kb.row_px as f64]);
    }
    // The residual of the affine fit includes the parallax of the relief (trees, buildings),
    // so the threshold is loose; the fine pass searches the whole height range anyway. It
    // does not grow with a wider search: what is left after the affine map is not the POS error.
    let thr = (cfg.coarse_radius_px * 0.25).max(cfg.ransac_threshold_px);
    let fit = cv::estimate_affine(&pred, &obs, thr, 0.999, 5000)
        .map_err(|e| FrontendError::Geometry(format!("{} / {}: {}", fa.image, fb.image, e.0)))?;
    Ok(fit.and_then(|(m, inl)| {
        let inliers = inl.iter().filter(|&&v| v).count();
        (inliers >= cfg.min_inliers.max(8) && plausible_correction(&m)).then_some(CoarseFit { correction: m, inliers })
    }))
}

/// A correction of a POS prediction is close to a similarity: the prediction already holds the
/// perspective of both frames, so what is left (attitude and position errors, a height error)
/// rotates, shifts and scales a little but hardly shears. A fit that shrinks, stretches or
/// mirrors is a chance alignment of wrong matches (on repetitive ground, under a wrong heading
/// hypothesis, such fits reach 0.86 × 1.3 with shear).
pub fn plausible_correction(m: &[f64; 6]) -> bool {
    let (a, b, c, d) = (m[0], m[1], m[3], m[4]);
    // Singular values of the 2×2 linear part.
    let q = (0.5 * (a + d)).hypot(0.5 * (c - b));
    let r = (0.5 * (a - d)).hypot(0.5 * (c + b));
    let (s_max, s_min) = (q + r, (q - r).abs());
    a * d - b * c > 0.0 && s_min > 0.7 && s_max < 1.0 / 0.7 && s_max < 1.2 * s_min
}

/// The coarse pass under one heading hypothesis: guided wide-radius search of a spread subset
/// of A keypoints among all B keypoints, then the robust affine fit.
fn coarse_fit(
    (fa, ga): (&Features, &FrameGeometry),
    (fb, gb, index_b): (&Features, &FrameGeometry, &PointIndex2),
    terrain: &TerrainRange,
    (cfg, radius): (&MatchConfig, f64),
    compared: &mut u64,
) -> Result<Option<CoarseFit>, FrontendError> {
    // A search narrower than the default compares each keypoint with fewer candidates: more
    // keypoints at the same cost (on repetitive ground few of them pass the ratio test).
    let n = if radius < cfg.coarse_radius_px {
        (cfg.coarse_keypoints as f64 * (cfg.coarse_radius_px / radius).min(4.0)) as usize
    } else {
        cfg.coarse_keypoints
    };
    let subset = spread_subset(fa.len(), n);
    let coarse = guided_search(fa, ga, fb, gb, index_b, terrain, radius, cfg.ratio.min(0.75), None, Some(&subset));
    *compared += coarse.compared;
    let found: Vec<(usize, usize)> =
        subset.iter().filter_map(|&i| coarse.best[i].map(|(j, _)| (i, j as usize))).collect();
    fit_correction(fa, ga, fb, gb, terrain, &found, cfg)
}

/// The coarse pass at one radius under the heading hypotheses: the POS as given first, the
/// turned ones when it is not confident. A turned hypothesis replaces a fit of the POS as
/// given only with clearly more support ([`HEADING_MARGIN`]). Records each relative state's
/// inliers.
fn coarse_hypotheses(
    (fa, ga): (&Features, &FrameGeometry),
    (fb, gb, index_b): (&Features, &FrameGeometry, &PointIndex2),
    terrain: &TerrainRange,
    (cfg, radius): (&MatchConfig, f64),
    stats: &mut MatchStats,
) -> Result<Option<([bool; 2], CoarseFit)>, FrontendError> {
    // The POS as given explains the pair this well: its headings are not doubted.
    let confident = confident_inliers(cfg);
    let decisive = decisive_inliers(cfg);
    let mut as_given: Option<CoarseFit> = None;
    let mut best_turned: Option<([bool; 2], CoarseFit)> = None;
    let n_hypotheses = if cfg.try_heading_flips { HEADING_HYPOTHESES.len() } else { 1 };
    for flip in HEADING_HYPOTHESES.into_iter().take(n_hypotheses) {
        let (ga_t, gb_t) = (turned(ga, flip[0]), turned(gb, flip[1]));
        let fit =
            coarse_fit((fa, &ga_t), (fb, &gb_t, index_b), terrain, (cfg, radius), &mut stats.candidates_compared)?;
        let Some(fit) = fit else { continue };
        let slot = if relative_flip(flip, &fit.correction) {
            &mut stats.coarse_inliers_turned
        } else {
            &mut stats.coarse_inliers_same
        };
        *slot = Some(slot.unwrap_or(0).max(fit.inliers));
        if flip == [false, false] {
            let done = fit.inliers >= confident;
            as_given = Some(fit);
            if done {
                break;
            }
        } else if best_turned.as_ref().is_none_or(|(_, b)| fit.inliers > b.inliers) {
            best_turned = Some((flip, fit));
        }
    }
    // Where the POS as given fits nothing, the best turned fit is matched under (its matches
    // are kept only if the frames' final headings agree with it, see the matches stage).
    let given_inliers = as_given.as_ref().map_or(0, |f| f.inliers);
    Ok(match best_turned {
        Some((flip, fit))
            if given_inliers == 0 || (fit.inliers >= decisive && fit.inliers >= HEADING_MARGIN * given_inliers) =>
        {
            Some((flip, fit))
        }
        _ => as_given.map(|f| ([false, false], f)),
    })
}

/// Brute-force ratio-test matching of keypoint subsets: `(a, b)` pairs and the number of
/// descriptor distances computed.
fn brute_force_subset(
    fa: &Features,
    fb: &Features,
    sa: &[usize],
    sb: &[usize],
    ratio: f64,
) -> (Vec<(usize, usize)>, u64) {
    let binary = fa.detector.is_binary();
    let mut out = Vec::new();
    for &i in sa {
        let da = fa.descriptor(i);
        let (mut b1, mut b2, mut arg) = (u32::MAX, u32::MAX, usize::MAX);
        for &j in sb {
            let d = if binary { hamming(da, fb.descriptor(j)) } else { l2_squared(da, fb.descriptor(j)) };
            if d < b1 {
                b2 = b1;
                b1 = d;
                arg = j;
            } else if d < b2 {
                b2 = d;
            }
        }
        if arg != usize::MAX && passes_ratio(b1, (b2 != u32::MAX).then_some(b2), ratio, binary) {
            out.push((i, arg));
        }
    }
    (out, sa.len() as u64 * sb.len() as u64)
}

/// Guided matching and verification of one pair with prebuilt keypoint indices.
#[allow(clippy::too_many_arguments)]
pub fn match_pair_indexed(
    (ia, fa, ga, index_a): (usize, &Features, &FrameGeometry, &PointIndex2),
    (ib, fb, gb, index_b): (usize, &Features, &FrameGeometry, &PointIndex2),
    terrain: &TerrainRange,
    prior: Option<&PosPrior>,
    cfg: &MatchConfig,
) -> Result<PairMatches, FrontendError> {
    if fa.detector != fb.detector {
        return Err(FrontendError::Config(format!(
            "{} and {} were detected with different detectors",
            fa.image, fb.image
        )));
    }
    let mut stats = MatchStats {
        keypoints_a: fa.len(),
        keypoints_b: fb.len(),
        exhaustive_comparisons: fa.len() as u64 * fb.len() as u64,
        ..Default::default()
    };
    // Coarse pass: affine correction of the prediction A→B under the heading hypotheses, else
    // (POS far off) from brute-force matching of keypoint subsets.
    let mut correction: Option<[f64; 6]> = None;
    let mut radius = cfg.search_radius_px;
    // The coarse radius covers 3σ of the POS prediction error, up to a quarter of the frame's
    // diagonal (beyond, the search is brute force and the half-turn hypotheses cover the rest).
    let diag = (gb.camera.width_px as f64).hypot(gb.camera.height_px as f64);
    let coarse_radius = prior
        .map_or(cfg.coarse_radius_px, |p| p.search_radius_px(ga, gb, terrain.mean_m()))
        .min(0.25 * diag)
        .max(cfg.coarse_radius_px);
    if cfg.refine_prediction {
        // The default radius first (the POS is often better than its a-priori σ says); when
        // nothing decisive came of it, the radius of 3σ of the POS prediction (a poor POS),
        // then twice the fine radius: on repetitive ground (crop rows) a wide search finds
        // each keypoint's pattern again and again and the ratio test keeps too few.
        let mut radii = vec![cfg.coarse_radius_px];
        if coarse_radius > 1.5 * cfg.coarse_radius_px {
            radii.push(coarse_radius);
        }
        if 2.0 * cfg.search_radius_px < 0.75 * cfg.coarse_radius_px {
            radii.push(2.0 * cfg.search_radius_px);
        }
        let mut best: Option<([bool; 2], CoarseFit)> = None;
        for &r in &radii {
            let found = coarse_hypotheses((fa, ga), (fb, gb, index_b), terrain, (cfg, r), &mut stats)?;
            if let Some(f) = found {
                if best.as_ref().is_none_or(|(_, b)| f.1.inliers > b.inliers) {
                    stats.coarse_radius_px = r;
                    best = Some(f);
                }
            }
            if best.as_ref().is_some_and(|(_, f)| f.inliers >= decisive_inliers(cfg)) {
                break;
            }
        }
        if best.is_none() {
            stats.coarse_radius_px = *radii.last().unwrap_or(&cfg.coarse_radius_px);
        }
        if let Some((flip, fit)) = best {
            stats.coarse_pass = CoarsePass::Guided;
            stats.heading_flipped = flip;
            correction = Some(fit.correction);
        } else if cfg.fallback_keypoints > 0 {
            stats.coarse_pass = CoarsePass::BruteForce;
            let subset_a = spread_subset(fa.len(), cfg.fallback_keypoints);
            let subset_b = spread_subset(fb.len(), cfg.fallback_keypoints);
            let (found, compared) = brute_force_subset(fa, fb, &subset_a, &subset_b, cfg.ratio.min(0.8));
            stats.candidates_compared += compared;
            correction = fit_correction(fa, ga, fb, gb, terrain, &found, cfg)?.map(|f| f.correction);
        }
        if correction.is_none() {
            // No map from any search: the fine pass looks twice as far around the raw
            // prediction (a full coarse radius with every keypoint cost 3 s per pair of dense
            // 1 MP frames and found little the narrower one misses).
            stats.coarse_pass = CoarsePass::Failed;
            radius = (2.0 * cfg.search_radius_px).min(cfg.coarse_radius_px);
        }
    }
    // The fine pass runs under the heading hypothesis the coarse pass chose.
    let (ga_t, gb_t) = (turned(ga, stats.heading_flipped[0]), turned(gb, stats.heading_flipped[1]));
    let mut fine = fine_pass((fa, &ga_t, index_a), (fb, &gb_t, index_b), terrain, (radius, correction.as_ref()), cfg)?;
    stats.candidates_compared += fine.compared;
    // On repetitive ground a coarse map can be consistently wrong (the whole field shifted by
    // a row period): when its fine pass verifies nothing, the raw POS prediction at twice the
    // fine radius gets its chance.
    if fine.matches.len() < cfg.min_inliers && correction.is_some() {
        let raw = fine_pass((fa, ga, index_a), (fb, gb, index_b), terrain, (2.0 * cfg.search_radius_px, None), cfg)?;
        stats.candidates_compared += raw.compared;
        if raw.matches.len() > fine.matches.len() {
            fine = raw;
            correction = None;
            stats.heading_flipped = [false, false];
            stats.coarse_pass = CoarsePass::Failed;
        }
    }
    stats.prediction_correction = correction;
    stats.predicted_in_b = fine.predicted_inside;
    stats.putative = fine.putative;
    stats.parallax_rejected = fine.parallax_rejected;
    let (mut matches, mut offsets) = (fine.matches, fine.offsets);
    stats.inliers = matches.len();
    stats.verified = matches.len() >= cfg.min_inliers;
    if !stats.verified {
        matches.clear();
    }
    stats.median_segment_offset_px = crate::stats::upper_median(&mut offsets);
    matches.sort_unstable();
    Ok(PairMatches { a: ia, b: ib, matches, stats })
}

/// What one fine pass found: verified matches (fundamental-matrix inliers that pass the
/// parallax check) with their offsets from the predicted segment.
struct FinePass {
    matches: Vec<(u32, u32)>,
    offsets: Vec<f64>,
    putative: usize,
    predicted_inside: usize,
    parallax_rejected: usize,
    compared: u64,
}

/// The fine pass: guided search of every keypoint around its (corrected) prediction, the
/// ratio test, the mutual check, the fundamental matrix and the local parallax check.
fn fine_pass(
    (fa, ga, index_a): (&Features, &FrameGeometry, &PointIndex2),
    (fb, gb, index_b): (&Features, &FrameGeometry, &PointIndex2),
    terrain: &TerrainRange,
    (radius, correction): (f64, Option<&[f64; 6]>),
    cfg: &MatchConfig,
) -> Result<FinePass, FrontendError> {
    let fwd = guided_search(fa, ga, fb, gb, index_b, terrain, radius, cfg.ratio, correction, None);
    let mut compared = fwd.compared;
    let mut putative: Vec<(u32, u32, f64)> = Vec::new();
    if cfg.mutual {
        // B→A: the prediction lives in A's uncorrected frame; correct by the inverse map.
        let inv = correction.and_then(invert_affine);
        // Only B keypoints that some A keypoint chose need the reverse search.
        let mut chosen: Vec<usize> = fwd.best.iter().flatten().map(|(j, _)| *j as usize).collect();
        chosen.sort_unstable();
        chosen.dedup();
        let back = guided_search_reverse(fb, gb, fa, ga, index_a, terrain, radius, cfg.ratio, inv.as_ref(), &chosen);
        compared += back.compared;
        for (i, b) in fwd.best.iter().enumerate() {
            if let Some((j, off)) = b {
                if back.best[*j as usize].map(|(i2, _)| i2 as usize) == Some(i) {
                    putative.push((i as u32, *j, *off));
                }
            }
        }
    } else {
        putative = fwd.best.iter().enumerate().filter_map(|(i, b)| b.map(|(j, off)| (i as u32, j, off))).collect();
    }
    let pa: Vec<[f64; 2]> = putative
        .iter()
        .map(|&(i, _, _)| [fa.keypoints[i as usize].col_px as f64, fa.keypoints[i as usize].row_px as f64])
        .collect();
    let pb: Vec<[f64; 2]> = putative
        .iter()
        .map(|&(_, j, _)| [fb.keypoints[j as usize].col_px as f64, fb.keypoints[j as usize].row_px as f64])
        .collect();
    let method = match cfg.verify {
        VerifyMethod::Ransac => FundamentalMethod::Ransac,
        VerifyMethod::Magsac => FundamentalMethod::Magsac,
    };
    let fund =
        cv::find_fundamental(&pa, &pb, method, cfg.ransac_threshold_px, cfg.ransac_confidence, cfg.ransac_max_iters)
            .map_err(|e| FrontendError::Geometry(format!("{} / {}: {}", fa.image, fb.image, e.0)))?;
    let mut matches = Vec::new();
    let mut offsets = Vec::new();
    if let Some(f) = fund {
        for (k, &(i, j, off)) in putative.iter().enumerate() {
            if f.inliers[k] {
                matches.push((i, j));
                offsets.push(off);
            }
        }
    }
    let mut parallax_rejected = 0;
    if cfg.parallax_check {
        let along: Vec<Option<f64>> = matches
            .iter()
            .map(|&(i, j)| {
                let (ka, kb) = (&fa.keypoints[i as usize], &fb.keypoints[j as usize]);
                let (mut p, mut q) = predicted_segment(ga, gb, ka.col_px as f64, ka.row_px as f64, terrain)?;
                if let Some(m) = correction {
                    p = apply_affine(m, p);
                    q = apply_affine(m, q);
                }
                along_segment_px([kb.col_px as f64, kb.row_px as f64], p, q)
            })
            .collect();
        let pos_a: Vec<[f64; 2]> = matches
            .iter()
            .map(|&(i, _)| [fa.keypoints[i as usize].col_px as f64, fa.keypoints[i as usize].row_px as f64])
            .collect();
        let reject = parallax_outliers(&pos_a, &along, cfg.parallax_neighbours, cfg.parallax_tolerance_px);
        parallax_rejected = reject.iter().filter(|&&r| r).count();
        let keep: Vec<bool> = reject.iter().map(|r| !r).collect();
        let mut k = 0;
        matches.retain(|_| {
            k += 1;
            keep[k - 1]
        });
        let mut k = 0;
        offsets.retain(|_| {
            k += 1;
            keep[k - 1]
        });
    }
    Ok(FinePass {
        matches,
        offsets,
        putative: putative.len(),
        predicted_inside: fwd.predicted_inside,
        parallax_rejected,
        compared,
    })
}

/// Position of `p` along the line through `a`→`b` (px from `a`); `None` for a segment shorter
/// than a hundredth of a pixel (no height information along it).
fn along_segment_px(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> Option<f64> {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = dx.hypot(dy);
    (len > 1e-2).then(|| ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len)
}

/// The local parallax check (see [`MatchConfig::parallax_check`]): `along_px[k]` is match
/// k's position along its epipolar segment, which on smooth ground varies smoothly over the
/// image. A match is rejected when it differs from the median of its `neighbours` nearest
/// matches (in frame A) by more than the tolerance — `min_tolerance_px`, or three times the
/// pair's robust spread of those differences when larger — and fewer than two neighbours lie
/// within the tolerance of it (a roof among ground points keeps its roof neighbours).
pub fn parallax_outliers(
    pos_a: &[[f64; 2]],
    along_px: &[Option<f64>],
    neighbours: usize,
    min_tolerance_px: f64,
) -> Vec<bool> {
    let n = pos_a.len();
    let mut reject = vec![false; n];
    let usable: Vec<usize> = (0..n).filter(|&k| along_px[k].is_some_and(f64::is_finite)).collect();
    if usable.len() < neighbours + 2 {
        return reject;
    }
    let pts: Vec<[f64; 2]> = usable.iter().map(|&k| pos_a[k]).collect();
    let index = PointIndex2::new(&pts);
    let value = |u: usize| along_px[usable[u]].unwrap_or(0.0);
    let median = |v: &mut Vec<f64>| crate::stats::median(v).unwrap_or(0.0);
    let near: Vec<Vec<usize>> = (0..usable.len())
        .map(|u| index.nearest_n(pts[u], neighbours + 1).into_iter().filter(|&w| w != u).take(neighbours).collect())
        .collect();
    let dev: Vec<f64> = (0..usable.len())
        .map(|u| {
            let mut v: Vec<f64> = near[u].iter().map(|&w| value(w)).collect();
            value(u) - median(&mut v)
        })
        .collect();
    let mut abs_dev: Vec<f64> = dev.iter().map(|d| d.abs()).collect();
    let spread = 1.4826 * median(&mut abs_dev);
    let tol = min_tolerance_px.max(3.0 * spread);
    for u in 0..usable.len() {
        if dev[u].abs() > tol {
            let agreeing = near[u].iter().filter(|&&w| (value(w) - value(u)).abs() <= tol).count();
            reject[usable[u]] = agreeing < 2;
        }
    }
    reject
}

/// Reverse search B→A for the keypoints in `subset`; `correction_in_a` maps A's uncorrected
/// predictions (made with the A→B correction's inverse).
#[allow(clippy::too_many_arguments)]
fn guided_search_reverse(
    fb: &Features,
    gb: &FrameGeometry,
    fa: &Features,
    ga: &FrameGeometry,
    index_a: &PointIndex2,
    terrain: &TerrainRange,
    radius: f64,
    ratio: f64,
    correction_in_a: Option<&[f64; 6]>,
    subset: &[usize],
) -> Directed {
    // The A→B correction maps predicted B positions to true B positions. Predicting A from a
    // true B position, first map it back to the POS-consistent B position (inverse), predict
    // in A: the POS predicts A from that consistently. So correct the B keypoint, not the
    // prediction: done by predicting from the corrected coordinates.
    match correction_in_a {
        None => guided_search(fb, gb, fa, ga, index_a, terrain, radius, ratio, None, Some(subset)),
        Some(inv) => {
            let mut moved = fb.clone();
            for k in moved.keypoints.iter_mut() {
                let p = apply_affine(inv, [k.col_px as f64, k.row_px as f64]);
                k.col_px = p[0] as f32;
                k.row_px = p[1] as f32;
            }
            guided_search(&moved, gb, fa, ga, index_a, terrain, radius, ratio, None, Some(subset))
        }
    }
}

/// Guided matching and verification of one pair.
pub fn match_pair(
    (ia, fa, ga): (usize, &Features, &FrameGeometry),
    (ib, fb, gb): (usize, &Features, &FrameGeometry),
    terrain: &TerrainRange,
    cfg: &MatchConfig,
) -> Result<PairMatches, FrontendError> {
    cfg.validate()?;
    let (xa, xb) = (keypoint_index(fa), keypoint_index(fb));
    match_pair_indexed((ia, fa, ga, &xa), (ib, fb, gb, &xb), terrain, None, cfg)
}

/// Matches all selected pairs in parallel (keypoint indices built once per frame). Returns
/// every pair with its stats, verified or not, in the order of `pairs`.
pub fn match_pairs(
    features: &[Features],
    frames: &[FrameGeometry],
    pairs: &[ImagePair],
    terrain: &TerrainRange,
    cfg: &MatchConfig,
) -> Result<Vec<PairMatches>, FrontendError> {
    match_pairs_with_prior(features, frames, pairs, terrain, None, cfg)
}

/// [`match_pairs`] with the POS accuracy, which widens the coarse pass where the POS is poor.
pub fn match_pairs_with_prior(
    features: &[Features],
    frames: &[FrameGeometry],
    pairs: &[ImagePair],
    terrain: &TerrainRange,
    prior: Option<&PosPrior>,
    cfg: &MatchConfig,
) -> Result<Vec<PairMatches>, FrontendError> {
    if features.len() != frames.len() {
        return Err(FrontendError::Config(format!("{} feature sets for {} frames", features.len(), frames.len())));
    }
    let loaded: Vec<Option<&Features>> = features.iter().map(Some).collect();
    match_pairs_of_loaded(&loaded, frames, pairs, terrain, prior, cfg, &|| {})
}

/// [`match_pairs_with_prior`] where only the frames of `pairs` need their features loaded
/// (`features[i]` is `None` for the others): a shard of the matches stage holds only the
/// frames of its tile. Each pair's result depends on its two frames only, so any split of the
/// pairs gives the same per-pair results. `pair_done` is called (from the worker threads) as
/// each pair is finished: the stage's progress.
pub fn match_pairs_of_loaded(
    features: &[Option<&Features>],
    frames: &[FrameGeometry],
    pairs: &[ImagePair],
    terrain: &TerrainRange,
    prior: Option<&PosPrior>,
    cfg: &MatchConfig,
    pair_done: &(dyn Fn() + Sync),
) -> Result<Vec<PairMatches>, FrontendError> {
    cfg.validate()?;
    if features.len() != frames.len() {
        return Err(FrontendError::Config(format!("{} feature slots for {} frames", features.len(), frames.len())));
    }
    let loaded = |i: usize| -> Result<&Features, FrontendError> {
        features
            .get(i)
            .copied()
            .flatten()
            .ok_or_else(|| FrontendError::Config(format!("pair frame {i} has no loaded features")))
    };
    for p in pairs {
        loaded(p.a)?;
        loaded(p.b)?;
    }
    cv::set_opencv_threads(1);
    let indices: Vec<Option<PointIndex2>> = features.par_iter().map(|f| f.map(keypoint_index)).collect();
    pairs
        .par_iter()
        .map(|p| {
            let (fa, fb) = (loaded(p.a)?, loaded(p.b)?);
            let index = |i: usize| indices[i].as_ref().expect("indexed with its features");
            let m = match_pair_indexed(
                (p.a, fa, &frames[p.a], index(p.a)),
                (p.b, fb, &frames[p.b], index(p.b)),
                terrain,
                prior,
                cfg,
            );
            pair_done();
            m
        })
        .collect()
}

/// Brute-force mutual ratio-test matching with the same verification, for comparison
/// (`keypoints_a × keypoints_b` descriptor distances).
pub fn match_pair_exhaustive(
    ia: usize,
    fa: &Features,
    ib: usize,
    fb: &Features,
    cfg: &MatchConfig,
) -> Result<PairMatches, FrontendError> {
    cfg.validate()?;
    let binary = fa.detector.is_binary();
    let dist = |i: usize, j: usize| {
        if binary {
            hamming(fa.descriptor(i), fb.descriptor(j))
        } else {
            l2_squared(fa.descriptor(i), fb.descriptor(j))
        }
    };
    let best_of = |n_from: usize, n_to: usize, d: &(dyn Fn(usize, usize) -> u32 + Sync)| -> Vec<Option<u32>> {
        (0..n_from)
            .into_par_iter()
            .map(|i| {
                let (mut b1, mut b2) = (u32::MAX, u32::MAX);
                let mut arg = None;
                for j in 0..n_to {
                    let v = d(i, j);
                    if v < b1 {
                        b2 = b1;
                        b1 = v;
                        arg = Some(j as u32);
                    } else if v < b2 {
                        b2 = v;
                    }
                }
                arg.filter(|_| passes_ratio(b1, (b2 != u32::MAX).then_some(b2), cfg.ratio, binary))
            })
            .collect()
    };
    let fwd = best_of(fa.len(), fb.len(), &dist);
    let back = best_of(fb.len(), fa.len(), &|j, i| dist(i, j));
    let putative: Vec<(u32, u32)> = fwd
        .iter()
        .enumerate()
        .filter_map(|(i, b)| b.filter(|j| !cfg.mutual || back[*j as usize] == Some(i as u32)).map(|j| (i as u32, j)))
        .collect();
    let pa: Vec<[f64; 2]> = putative
        .iter()
        .map(|&(i, _)| [fa.keypoints[i as usize].col_px as f64, fa.keypoints[i as usize].row_px as f64])
        .collect();
    let pb: Vec<[f64; 2]> = putative
        .iter()
        .map(|&(_, j)| [fb.keypoints[j as usize].col_px as f64, fb.keypoints[j as usize].row_px as f64])
        .collect();
    let method = match cfg.verify {
        VerifyMethod::Ransac => FundamentalMethod::Ransac,
        VerifyMethod::Magsac => FundamentalMethod::Magsac,
    };
    let fund =
        cv::find_fundamental(&pa, &pb, method, cfg.ransac_threshold_px, cfg.ransac_confidence, cfg.ransac_max_iters)
            .map_err(|e| FrontendError::Geometry(format!("{} / {}: {}", fa.image, fb.image, e.0)))?;
    let mut matches: Vec<(u32, u32)> = match fund {
        Some(f) => putative.iter().zip(&f.inliers).filter(|(_, &k)| k).map(|(m, _)| *m).collect(),
        None => Vec::new(),
    };
    let n = fa.len() as u64 * fb.len() as u64;
    let stats = MatchStats {
        keypoints_a: fa.len(),
        keypoints_b: fb.len(),
        candidates_compared: 2 * n,
        exhaustive_comparisons: n,
        predicted_in_b: 0,
        putative: putative.len(),
        inliers: matches.len(),
        verified: matches.len() >= cfg.min_inliers,
        prediction_correction: None,
        coarse_pass: CoarsePass::Off,
        heading_flipped: [false, false],
        median_segment_offset_px: None,
        coarse_inliers_same: None,
        coarse_inliers_turned: None,
        parallax_rejected: 0,
        coarse_radius_px: 0.0,
    };
    if !stats.verified {
        matches.clear();
    }
    matches.sort_unstable();
    Ok(PairMatches { a: ia, b: ib, matches, stats })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptor_distances() {
        let a = [0u8, 10, 255, 3];
        let b = [1u8, 7, 250, 3];
        assert_eq!(l2_squared(&a, &b), 1 + 9 + 25);
        let x: Vec<u8> = (0..61).map(|i| i as u8).collect();
        let mut y = x.clone();
        y[0] ^= 0b1011;
        y[60] ^= 0xff;
        assert_eq!(hamming(&x, &y), 3 + 8);
        assert!(passes_ratio(60, Some(100), 0.8, false), "60 < 0.64·100");
        assert!(!passes_ratio(70, Some(100), 0.8, false));
        assert!(passes_ratio(79, Some(100), 0.8, true) && !passes_ratio(80, Some(100), 0.8, true));
        assert!(passes_ratio(5, None, 0.8, true));
    }

    #[test]
    fn geometry_helpers() {
        assert!((point_segment_distance([0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]) - 1.0).abs() < 1e-12);
        assert!((point_segment_distance([3.0, 4.0], [0.0, 0.0], [0.0, 0.0]) - 5.0).abs() < 1e-12);
        assert!((point_segment_distance([2.0, 0.0], [-1.0, 0.0], [1.0, 0.0]) - 1.0).abs() < 1e-12);
        let m = [1.1, 0.1, 5.0, -0.2, 0.9, -3.0];
        let inv = invert_affine(&m).unwrap();
        let p = apply_affine(&inv, apply_affine(&m, [12.0, -7.0]));
        assert!((p[0] - 12.0).abs() < 1e-9 && (p[1] + 7.0).abs() < 1e-9);
        assert_eq!(spread_subset(10, 3), vec![0, 3, 6]);
    }
}
