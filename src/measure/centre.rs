//! Automatic centring of signalised ground targets, proposed to the operator: pure functions on
//! a grey image. Pixel coordinates `(col, row)` with the origin at the top-left corner of the
//! top-left pixel (pixel `(i, j)` covers `[i, i+1) × [j, j+1)`, its centre at `i + 0.5`).
//!
//! Two target kinds:
//! * a dark disk in a bright ring (the simulator's targets, `src/simulate/render.rs`, and the
//!   usual round panels): found by a disk-in-ring contrast score over a few radii, then the
//!   darkness-weighted centroid inside a soft circular window, iterated to its fixed point;
//! * a black-and-white checkerboard or bow-tie panel: found by the second angular harmonic of
//!   a ring of samples (two dark and two bright sectors, point-symmetric), then the centre of
//!   point symmetry (`I(c + d) = I(c − d)`) by Gauss–Newton.

use image::GrayImage;

/// Which pattern a proposal centred.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetKind {
    /// Dark disk in a bright ring.
    Disk,
    /// Checkerboard or bow-tie: a saddle point.
    Saddle,
}

/// A proposed centre.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Proposal {
    pub col_px: f64,
    pub row_px: f64,
    pub kind: TargetKind,
    /// Contrast score of the detection (grey levels); larger is clearer.
    pub score: f64,
}

/// Disk radii (px) the detector tries.
const RADII: [f64; 7] = [0.8, 1.1, 1.5, 2.0, 2.8, 4.0, 5.6];

/// The image as floats around a window, `None` outside the image.
struct Patch<'a> {
    img: &'a GrayImage,
}

impl Patch<'_> {
    fn px(&self, c: i64, r: i64) -> Option<f64> {
        let (w, h) = self.img.dimensions();
        (c >= 0 && r >= 0 && c < w as i64 && r < h as i64).then(|| self.img.get_pixel(c as u32, r as u32)[0] as f64)
    }
    /// Bilinear value at continuous pixel coordinates (pixel centres at `i + 0.5`).
    fn bilinear(&self, x: f64, y: f64) -> Option<f64> {
        let (u, v) = (x - 0.5, y - 0.5);
        let (c0, r0) = (u.floor(), v.floor());
        let (fu, fv) = (u - c0, v - r0);
        let (c0, r0) = (c0 as i64, r0 as i64);
        let a = self.px(c0, r0)?;
        let b = self.px(c0 + 1, r0)?;
        let c = self.px(c0, r0 + 1)?;
        let d = self.px(c0 + 1, r0 + 1)?;
        Some((a * (1.0 - fu) + b * fu) * (1.0 - fv) + (c * (1.0 - fu) + d * fu) * fv)
    }
}

/// Proposes the centre of the target nearest in pattern to `predicted` within
/// `search_radius_px`: the clearer of the disk and the saddle detection (scores discounted
/// with the distance from the prediction), refined to sub-pixel.
/// `None` when neither pattern shows (a uniform or clipped window).
pub fn propose(img: &GrayImage, predicted: (f64, f64), search_radius_px: f64) -> Option<Proposal> {
    let disk = detect_disk(img, predicted, search_radius_px);
    let saddle = detect_saddle(img, predicted, search_radius_px);
    let best = match (disk, saddle) {
        (Some(d), Some(s)) => {
            if s.score > d.score {
                s
            } else {
                d
            }
        }
        (Some(d), None) => d,
        (None, Some(s)) => s,
        (None, None) => return None,
    };
    Some(best)
}

/// Proposals for several points of one frame: the DG error of a frame is nearly one shift for
/// all its points, so each is searched first alone, then again, within a quarter of the
/// radius, about its prediction moved by the median shift of the first proposals (which keeps
/// a neighbouring target from being taken for the point's own).
pub fn propose_frame(img: &GrayImage, predicted: &[(f64, f64)], search_radius_px: f64) -> Vec<Option<Proposal>> {
    use rayon::prelude::*;
    let first: Vec<Option<Proposal>> = predicted.par_iter().map(|p| propose(img, *p, search_radius_px)).collect();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let shifts: Vec<(f64, f64)> =
        first.iter().zip(predicted).filter_map(|(q, p)| q.map(|q| (q.col_px - p.0, q.row_px - p.1))).collect();
    if shifts.len() < 3 {
        return first;
    }
    let (dx, dy) = (median(shifts.iter().map(|s| s.0).collect()), median(shifts.iter().map(|s| s.1).collect()));
    predicted.par_iter().map(|p| propose(img, (p.0 + dx, p.1 + dy), 0.25 * search_radius_px)).collect()
}

/// Integer pixel centres within `radius` of `p`.
fn centres(p: (f64, f64), radius: f64) -> impl Iterator<Item = (i64, i64)> {
    let (c0, c1) = ((p.0 - radius).floor() as i64, (p.0 + radius).ceil() as i64);
    let (r0, r1) = ((p.1 - radius).floor() as i64, (p.1 + radius).ceil() as i64);
    (r0..=r1).flat_map(move |r| (c0..=c1).map(move |c| (c, r))).filter(move |&(c, r)| {
        let (x, y) = (c as f64 + 0.5, r as f64 + 0.5);
        (x - p.0).powi(2) + (y - p.1).powi(2) <= radius * radius
    })
}

/// The pixel offsets `(dc, dr)` whose centres lie at distances `[lo, hi]` from a pixel centre.
fn annulus_offsets(lo: f64, hi: f64) -> Vec<(i64, i64)> {
    let k = hi.ceil() as i64;
    let mut out = Vec::new();
    for dr in -k..=k {
        for dc in -k..=k {
            let d = ((dc * dc + dr * dr) as f64).sqrt();
            if d >= lo && d <= hi {
                out.push((dc, dr));
            }
        }
    }
    out
}

/// Mean and standard deviation of the pixels at `offsets` from pixel `(c, r)`; `None` when a
/// pixel is outside the image or the set is empty.
fn annulus_stats(p: &Patch, c: i64, r: i64, offsets: &[(i64, i64)]) -> Option<(f64, f64, usize)> {
    let (mut s, mut s2) = (0.0, 0.0);
    for &(dc, dr) in offsets {
        let v = p.px(c + dc, r + dr)?;
        s += v;
        s2 += v * v;
    }
    let n = offsets.len();
    if n == 0 {
        return None;
    }
    let m = s / n as f64;
    Some((m, (s2 / n as f64 - m * m).max(0.0).sqrt(), n))
}

/// The inner and ring radii of the detector for disk radius `r`.
fn disk_sets(r: f64) -> ((f64, f64), (f64, f64)) {
    let inner = (0.0, (0.7 * r).max(0.5));
    let lo = 1.3 * r + 0.6;
    let hi = (2.5 * r - 0.4).max(lo + 0.9);
    (inner, (lo, hi))
}

/// Disk-in-ring detection and refinement.
pub fn detect_disk(img: &GrayImage, predicted: (f64, f64), search_radius_px: f64) -> Option<Proposal> {
    let p = Patch { img };
    let mut best: Option<(f64, i64, i64, f64)> = None;
    let sets: Vec<(f64, Vec<(i64, i64)>, Vec<(i64, i64)>)> = RADII
        .iter()
        .map(|&rad| {
            let ((a0, a1), (b0, b1)) = disk_sets(rad);
            (rad, annulus_offsets(a0, a1), annulus_offsets(b0, b1))
        })
        .collect();
    for (c, r) in centres(predicted, search_radius_px) {
        for (rad, inner, ring) in &sets {
            let rad = *rad;
            let Some((mi, si, _)) = annulus_stats(&p, c, r, inner) else { continue };
            let Some((mr, sr, _)) = annulus_stats(&p, c, r, ring) else { continue };
            // Nearer the prediction is likelier: up to 40 % off the score at the search edge.
            let d2 = ((c as f64 + 0.5 - predicted.0).powi(2) + (r as f64 + 0.5 - predicted.1).powi(2))
                / (search_radius_px * search_radius_px);
            let score = (mr - mi - sr - si) * (1.0 - 0.4 * d2);
            if best.is_none_or(|b| score > b.0) {
                best = Some((score, c, r, rad));
            }
        }
    }
    let (score, c, r, rad) = best?;
    if score < 20.0 {
        return None;
    }
    let (col_px, row_px) = refine_disk(img, (c as f64 + 0.5, r as f64 + 0.5), rad)?;
    let moved = ((col_px - predicted.0).powi(2) + (row_px - predicted.1).powi(2)).sqrt();
    (moved <= search_radius_px + 2.0 * rad + 1.0).then_some(Proposal { col_px, row_px, kind: TargetKind::Disk, score })
}

/// Darkness-weighted centroid of a disk of radius about `rad` px near `start`: weights
/// `white − I` (white: the bright ring's level), times a soft circular window of radius
/// `1.75 rad` about the estimate, iterated to the fixed point.
pub fn refine_disk(img: &GrayImage, start: (f64, f64), rad: f64) -> Option<(f64, f64)> {
    let p = Patch { img };
    // The ring's level: the upper quartile of the ring pixels.
    let (c, r) = (start.0.floor() as i64, start.1.floor() as i64);
    let (_, (lo, hi)) = disk_sets(rad);
    let mut ring =
        annulus_offsets(lo, hi).into_iter().map(|(dc, dr)| p.px(c + dc, r + dr)).collect::<Option<Vec<f64>>>()?;
    ring.sort_by(f64::total_cmp);
    let white = ring[(3 * ring.len()) / 4];
    let window = 1.75 * rad;
    let mut e = start;
    for _ in 0..50 {
        let (mut sw, mut sc, mut sr) = (0.0, 0.0, 0.0);
        let reach = window + 0.5;
        for (pc, pr) in centres(e, reach) {
            let (x, y) = (pc as f64 + 0.5, pr as f64 + 0.5);
            let d = ((x - e.0).powi(2) + (y - e.1).powi(2)).sqrt();
            let soft = (window + 0.5 - d).clamp(0.0, 1.0);
            let wt = soft * (white - p.px(pc, pr)?).max(0.0);
            sw += wt;
            sc += wt * x;
            sr += wt * y;
        }
        if sw <= 0.0 {
            return None;
        }
        let n = (sc / sw, sr / sw);
        let done = (n.0 - e.0).abs() + (n.1 - e.1).abs() < 1e-7;
        e = n;
        if done {
            break;
        }
    }
    ((e.0 - start.0).abs() <= window && (e.1 - start.1).abs() <= window).then_some(e)
}

/// Samples on a ring: `n` values at radius `rad` about `(x, y)`.
fn ring_samples(p: &Patch, x: f64, y: f64, rad: f64, n: usize) -> Option<Vec<f64>> {
    (0..n)
        .map(|k| {
            let t = std::f64::consts::TAU * k as f64 / n as f64;
            p.bilinear(x + rad * t.cos(), y + rad * t.sin())
        })
        .collect()
}

/// Saddle score of a ring: second angular harmonic minus the first and minus the point
/// asymmetry (grey levels).
fn saddle_score(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    let harmonic = |h: f64| {
        let (mut re, mut im) = (0.0, 0.0);
        for (k, x) in v.iter().enumerate() {
            let t = std::f64::consts::TAU * h * k as f64 / n;
            re += x * t.cos();
            im += x * t.sin();
        }
        2.0 * (re * re + im * im).sqrt() / n
    };
    let half = v.len() / 2;
    let asym = (0..half).map(|k| (v[k] - v[k + half]).abs()).sum::<f64>() / half as f64;
    harmonic(2.0) - harmonic(1.0) - asym
}

/// Checkerboard / bow-tie detection and refinement.
pub fn detect_saddle(img: &GrayImage, predicted: (f64, f64), search_radius_px: f64) -> Option<Proposal> {
    let p = Patch { img };
    let mut best: Option<(f64, f64, f64, f64)> = None;
    for (c, r) in centres(predicted, search_radius_px) {
        // Candidates at pixel corners and centres.
        for (x, y) in [(c as f64, r as f64), (c as f64 + 0.5, r as f64 + 0.5)] {
            let mut s = f64::INFINITY;
            let mut rad_used = 0.0;
            // The pattern must hold at two radii (a texture corner rarely does).
            for rad in [2.5, 5.0] {
                match ring_samples(&p, x, y, rad, 16) {
                    Some(v) => {
                        let sc = saddle_score(&v);
                        if sc < s {
                            s = sc;
                            rad_used = rad;
                        }
                    }
                    None => s = f64::NEG_INFINITY,
                }
            }
            let d2 = ((x - predicted.0).powi(2) + (y - predicted.1).powi(2)) / (search_radius_px * search_radius_px);
            let s = s * (1.0 - 0.4 * d2);
            if best.is_none_or(|b| s > b.0) {
                best = Some((s, x, y, rad_used));
            }
        }
    }
    let (score, x, y, _) = best?;
    if !(score >= 20.0) {
        return None;
    }
    let (col_px, row_px) = refine_symmetric(img, (x, y), 4.0)?;
    let moved = ((col_px - predicted.0).powi(2) + (row_px - predicted.1).powi(2)).sqrt();
    (moved <= search_radius_px + 3.0).then_some(Proposal { col_px, row_px, kind: TargetKind::Saddle, score })
}

/// The centre of point symmetry near `start`: minimises `Σ (I(c + d) − I(c − d))²` over the
/// offsets `d` within `radius` (half-pixel steps) by Gauss–Newton, bilinear sampling.
pub fn refine_symmetric(img: &GrayImage, start: (f64, f64), radius: f64) -> Option<(f64, f64)> {
    let p = Patch { img };
    let offsets: Vec<(f64, f64)> = {
        let k = (2.0 * radius).ceil() as i64;
        let mut o = Vec::new();
        for j in -k..=k {
            for i in -k..=k {
                let (dx, dy) = (0.5 * i as f64, 0.5 * j as f64);
                // One of each ± pair.
                if (j > 0 || (j == 0 && i > 0)) && dx * dx + dy * dy <= radius * radius {
                    o.push((dx, dy));
                }
            }
        }
        o
    };
    let h = 0.25;
    let mut e = start;
    for _ in 0..30 {
        let (mut a11, mut a12, mut a22, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for &(dx, dy) in &offsets {
            let res =
                |x: f64, y: f64| -> Option<f64> { Some(p.bilinear(x + dx, y + dy)? - p.bilinear(x - dx, y - dy)?) };
            let r0 = res(e.0, e.1)?;
            let jx = (res(e.0 + h, e.1)? - res(e.0 - h, e.1)?) / (2.0 * h);
            let jy = (res(e.0, e.1 + h)? - res(e.0, e.1 - h)?) / (2.0 * h);
            a11 += jx * jx;
            a12 += jx * jy;
            a22 += jy * jy;
            b1 += jx * r0;
            b2 += jy * r0;
        }
        let det = a11 * a22 - a12 * a12;
        if !(det > 1e-9) {
            return None;
        }
        let sx = -(a22 * b1 - a12 * b2) / det;
        let sy = -(a11 * b2 - a12 * b1) / det;
        let (sx, sy) = (sx.clamp(-1.0, 1.0), sy.clamp(-1.0, 1.0));
        e = (e.0 + sx, e.1 + sy);
        if sx.abs() + sy.abs() < 1e-6 {
            break;
        }
    }
    ((e.0 - start.0).abs() <= radius && (e.1 - start.1).abs() <= radius).then_some(e)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// An image rendered by `f(x, y) ∈ [0, 1]` (albedo at continuous pixel coordinates),
    /// 8 × 8 samples a pixel, on a noisy mid-grey texture where `f` is `None`.
    fn render(w: u32, h: u32, seed: u64, f: impl Fn(f64, f64) -> Option<f64>) -> GrayImage {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // Blotchy texture: a coarse random grid, bilinear.
        let gw = (w / 6 + 2) as usize;
        let grid: Vec<f64> = (0..gw * (h as usize / 6 + 2)).map(|_| rng.random_range(0.25..0.7)).collect();
        let tex = |x: f64, y: f64| {
            let (u, v) = (x / 6.0, y / 6.0);
            let (i, j) = (u.floor() as usize, v.floor() as usize);
            let (fu, fv) = (u.fract(), v.fract());
            let g = |a: usize, b: usize| grid[b * gw + a];
            (g(i, j) * (1.0 - fu) + g(i + 1, j) * fu) * (1.0 - fv)
                + (g(i, j + 1) * (1.0 - fu) + g(i + 1, j + 1) * fu) * fv
        };
        GrayImage::from_fn(w, h, |c, r| {
            let mut s = 0.0;
            for j in 0..8 {
                for i in 0..8 {
                    let (x, y) = (c as f64 + (i as f64 + 0.5) / 8.0, r as f64 + (j as f64 + 0.5) / 8.0);
                    s += f(x, y).unwrap_or_else(|| tex(x, y));
                }
            }
            let v = 255.0 * s / 64.0 + rng.random_range(-2.0..2.0);
            image::Luma([v.round().clamp(0.0, 255.0) as u8])
        })
    }

    fn disk_target(cx: f64, cy: f64, r: f64) -> impl Fn(f64, f64) -> Option<f64> {
        move |x, y| {
            let d2 = (x - cx).powi(2) + (y - cy).powi(2);
            if d2 < r * r {
                Some(0.03)
            } else if d2 < (2.5 * r).powi(2) {
                Some(0.97)
            } else {
                None
            }
        }
    }

    #[test]
    fn disk_targets_of_several_sizes_are_centred_from_a_distant_prediction() {
        for (k, &(r, cx, cy)) in [(0.95, 40.3, 37.81), (2.0, 52.77, 44.2), (4.5, 47.5, 50.05)].iter().enumerate() {
            let img = render(100, 90, k as u64, disk_target(cx, cy, r));
            let p = propose(&img, (cx - 14.0, cy + 9.0), 25.0).expect("a proposal");
            assert_eq!(p.kind, TargetKind::Disk);
            let err = ((p.col_px - cx).powi(2) + (p.row_px - cy).powi(2)).sqrt();
            assert!(err < 0.1, "r {r}: {p:?} vs ({cx}, {cy}): {err}");
        }
    }

    #[test]
    fn checkerboard_and_bow_tie_panels_are_centred_at_their_saddle() {
        let (cx, cy) = (45.37, 41.62);
        let t = 0.35f64; // panel turned by 20°
        let checker = move |x: f64, y: f64| {
            let (dx, dy) = (x - cx, y - cy);
            let (u, v) = (dx * t.cos() + dy * t.sin(), -dx * t.sin() + dy * t.cos());
            (u.abs() < 9.0 && v.abs() < 9.0).then_some(if (u > 0.0) == (v > 0.0) { 0.05 } else { 0.95 })
        };
        let bow_tie = move |x: f64, y: f64| {
            let (dx, dy) = (x - cx, y - cy);
            let (u, v) = (dx * t.cos() + dy * t.sin(), -dx * t.sin() + dy * t.cos());
            (u.abs() < 9.0 && v.abs() < 9.0).then_some(if v.abs() < u.abs() { 0.05 } else { 0.95 })
        };
        for (name, img) in [("checkerboard", render(90, 85, 7, checker)), ("bow-tie", render(90, 85, 8, bow_tie))] {
            let p = propose(&img, (cx + 11.0, cy - 7.0), 20.0).expect("a proposal");
            assert_eq!(p.kind, TargetKind::Saddle, "{name}");
            let err = ((p.col_px - cx).powi(2) + (p.row_px - cy).powi(2)).sqrt();
            assert!(err < 0.15, "{name}: {p:?} vs ({cx}, {cy}): {err}");
        }
    }

    #[test]
    fn a_plain_or_clipped_window_gives_no_proposal_and_no_panic() {
        let flat = GrayImage::from_pixel(40, 30, image::Luma([120]));
        assert!(propose(&flat, (20.0, 15.0), 10.0).is_none());
        // Prediction at and beyond the border: nothing read outside the image.
        let img = render(30, 30, 3, disk_target(2.0, 2.0, 1.5));
        let _ = propose(&img, (0.0, 0.0), 8.0);
        let _ = propose(&img, (-50.0, 500.0), 8.0);
        let tiny = GrayImage::new(1, 1);
        assert!(propose(&tiny, (0.5, 0.5), 3.0).is_none());
    }
}
