//! Pair selection from POS footprints: each frame's corners and edge midpoints are projected
//! to the horizontal plane `z = terrain height`; frames whose footprint polygons overlap by
//! more than a fraction of the smaller footprint are paired.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::{Camera, CameraPose, Vec3};
use crate::spatial::PointIndex2;

/// A frame's interior and exterior orientation (exterior from the POS by
/// `CameraPose::from_pos`).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameGeometry {
    pub name: String,
    pub camera: Camera,
    pub pose: CameraPose,
}

impl FrameGeometry {
    /// The same frame with its heading turned by 180° about the vertical through the
    /// perspective centre: the hypothesis that the POS heading is wrong by half a turn.
    pub fn heading_flipped(&self) -> Self {
        Self {
            name: self.name.clone(),
            camera: self.camera.clone(),
            pose: CameraPose {
                center_m: self.pose.center_m,
                cam_to_ground: crate::geometry::half_turn_z() * self.pose.cam_to_ground,
            },
        }
    }
}

/// Pair selection settings (the `[pairs]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PairConfig {
    /// Minimum overlap: intersection area / area of the smaller footprint (default 0.2).
    pub min_overlap: f64,
}

impl Default for PairConfig {
    fn default() -> Self {
        Self { min_overlap: 0.2 }
    }
}

/// Ground point (m) where the ray through pixel `(col, row)` meets the plane `z = z_m`;
/// `None` when the ray does not reach the plane in front of the camera.
pub fn ray_plane_point(camera: &Camera, pose: &CameraPose, col: f64, row: f64, z_m: f64) -> Option<Vec3> {
    let d = camera.ray(&pose.cam_to_ground, col, row);
    if d[2].abs() < 1e-12 {
        return None;
    }
    let t = (z_m - pose.center_m[2]) / d[2];
    (t > 0.0).then(|| pose.center_m + t * d)
}

/// The footprint on `z = terrain_z_m`: the 4 corners and 4 edge midpoints of the frame,
/// projected, as a convex polygon (counter-clockwise). `None` when a ray misses the plane
/// (camera below the plane or looking above the horizon).
pub fn footprint(camera: &Camera, pose: &CameraPose, terrain_z_m: f64) -> Option<Vec<[f64; 2]>> {
    let (w, h) = (camera.width_px as f64, camera.height_px as f64);
    let border = [(0.0, 0.0), (w / 2.0, 0.0), (w, 0.0), (w, h / 2.0), (w, h), (w / 2.0, h), (0.0, h), (0.0, h / 2.0)];
    let mut pts = Vec::with_capacity(8);
    for (c, r) in border {
        let p = ray_plane_point(camera, pose, c, r, terrain_z_m)?;
        pts.push([p[0], p[1]]);
    }
    Some(convex_hull(&pts))
}

fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Convex hull (Andrew's monotone chain), counter-clockwise, no repeated end point.
pub fn convex_hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p: Vec<[f64; 2]> = points.iter().copied().filter(|q| q[0].is_finite() && q[1].is_finite()).collect();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> =
            if pass == 0 { Box::new(p.iter()) } else { Box::new(p.iter().rev()) };
        for &q in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

/// Area of a simple polygon (absolute shoelace).
pub fn polygon_area(poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    if n < 3 {
        return 0.0;
    }
    let s: f64 = (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum();
    0.5 * s.abs()
}

/// Intersection of two convex counter-clockwise polygons (Sutherland–Hodgman).
pub fn clip_convex(subject: &[[f64; 2]], clip: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut out = subject.to_vec();
    let m = clip.len();
    for i in 0..m {
        if out.is_empty() {
            break;
        }
        let (c0, c1) = (clip[i], clip[(i + 1) % m]);
        let input = std::mem::take(&mut out);
        let inside = |p: [f64; 2]| cross(c0, c1, p) >= 0.0;
        let n = input.len();
        for j in 0..n {
            let (p, q) = (input[j], input[(j + 1) % n]);
            let (pi, qi) = (inside(p), inside(q));
            if pi != qi {
                // Edge p→q crosses the clip line c0→c1.
                let (dp, dq) = (cross(c0, c1, p), cross(c0, c1, q));
                let t = dp / (dp - dq);
                let x = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])];
                if pi {
                    out.push(x);
                } else {
                    out.push(x);
                    out.push(q);
                }
            } else if qi {
                out.push(q);
            }
        }
    }
    out
}

/// Overlap of two convex footprints: intersection area / area of the smaller one.
pub fn overlap_fraction(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    let smaller = polygon_area(a).min(polygon_area(b));
    if !(smaller > 0.0) {
        return 0.0;
    }
    (polygon_area(&clip_convex(a, b)) / smaller).clamp(0.0, 1.0)
}

/// Two frames to match, `a < b` (indices into the frame list).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImagePair {
    pub a: usize,
    pub b: usize,
    pub overlap: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct PairSelection {
    /// Sorted by `(a, b)`.
    pub pairs: Vec<ImagePair>,
    /// `n(n−1)/2`: what exhaustive matching would take.
    pub exhaustive_pairs: usize,
    pub footprints: Vec<Option<Vec<[f64; 2]>>>,
    /// Frames whose footprint could not be formed (they get no pairs).
    pub frames_without_footprint: Vec<usize>,
}

/// Selects the pairs whose footprints on `z = terrain_z_m` overlap by more than
/// `cfg.min_overlap`. Candidates come from a spatial index over footprint centroids, so the
/// cost grows with the number of neighbours, not with n².
pub fn select_pairs(frames: &[FrameGeometry], terrain_z_m: f64, cfg: &PairConfig) -> PairSelection {
    let footprints: Vec<Option<Vec<[f64; 2]>>> =
        frames.par_iter().map(|f| footprint(&f.camera, &f.pose, terrain_z_m).filter(|p| p.len() >= 3)).collect();
    let centre_radius: Vec<Option<([f64; 2], f64)>> = footprints
        .iter()
        .map(|fp| {
            let fp = fp.as_ref()?;
            let n = fp.len() as f64;
            let c = [fp.iter().map(|p| p[0]).sum::<f64>() / n, fp.iter().map(|p| p[1]).sum::<f64>() / n];
            let r = fp.iter().map(|p| (p[0] - c[0]).hypot(p[1] - c[1])).fold(0.0, f64::max);
            Some((c, r))
        })
        .collect();
    let centres: Vec<[f64; 2]> = centre_radius.iter().map(|cr| cr.map(|(c, _)| c).unwrap_or([f64::NAN; 2])).collect();
    let max_r = centre_radius.iter().flatten().map(|(_, r)| *r).fold(0.0, f64::max);
    let index = PointIndex2::new(&centres);
    let mut pairs: Vec<ImagePair> = (0..frames.len())
        .into_par_iter()
        .flat_map_iter(|i| {
            let mut out = Vec::new();
            if let (Some((c, r)), Some(fi)) = (centre_radius[i], &footprints[i]) {
                for j in index.within_radius(c, r + max_r) {
                    if j <= i {
                        continue;
                    }
                    if let Some(fj) = &footprints[j] {
                        let ov = overlap_fraction(fi, fj);
                        if ov > cfg.min_overlap {
                            out.push(ImagePair { a: i, b: j, overlap: ov });
                        }
                    }
                }
            }
            out
        })
        .collect();
    pairs.sort_by(|x, y| (x.a, x.b).cmp(&(y.a, y.b)));
    let frames_without_footprint = (0..frames.len()).filter(|&i| footprints[i].is_none()).collect();
    let n = frames.len();
    PairSelection { pairs, exhaustive_pairs: n * n.saturating_sub(1) / 2, footprints, frames_without_footprint }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::rotation_opk;

    pub(crate) fn nadir_camera() -> Camera {
        Camera::pinhole(4000, 3000, 0.005, 20.0)
    }

    pub(crate) fn nadir_frame(name: &str, x: f64, y: f64, z: f64, kappa_deg: f64) -> FrameGeometry {
        FrameGeometry {
            name: name.into(),
            camera: nadir_camera(),
            pose: CameraPose {
                center_m: Vec3::new(x, y, z),
                cam_to_ground: rotation_opk(&Vec3::new(0.0, 0.0, kappa_deg.to_radians())),
            },
        }
    }

    #[test]
    fn nadir_footprint_is_the_scaled_sensor() {
        // 20 mm × 15 mm sensor, c = 20 mm, 100 m above the plane: 100 m × 75 m.
        let f = nadir_frame("a", 10.0, 20.0, 105.0, 0.0);
        let fp = footprint(&f.camera, &f.pose, 5.0).unwrap();
        assert_eq!(fp.len(), 4, "midpoints are on the edges: hull keeps the corners");
        assert!((polygon_area(&fp) - 7500.0).abs() < 1e-6);
        let xs: Vec<f64> = fp.iter().map(|p| p[0]).collect();
        assert!((xs.iter().cloned().fold(f64::MIN, f64::max) - 60.0).abs() < 1e-9);
        // Top-left pixel corner looks north-west (camera y up = north at κ = 0).
        let p = ray_plane_point(&f.camera, &f.pose, 0.0, 0.0, 5.0).unwrap();
        assert!((p - Vec3::new(-40.0, 57.5, 5.0)).norm() < 1e-9, "{p:?}");
        // Below the plane or looking up: no footprint.
        assert!(footprint(&f.camera, &f.pose, 200.0).is_none());
    }

    #[test]
    fn synthetic_nadir_pair_overlap() {
        // Second camera 40 m east: overlap (100 − 40)/100 of the 100 m wide footprint.
        let frames = vec![
            nadir_frame("a", 0.0, 0.0, 100.0, 0.0),
            nadir_frame("b", 40.0, 0.0, 100.0, 0.0),
            nadir_frame("c", 95.0, 0.0, 100.0, 0.0),
            nadir_frame("d", 500.0, 0.0, 100.0, 0.0),
            // Rotated 90°: 75 m (east) × 100 m (north) centred 20 m north of a.
            nadir_frame("e", 0.0, 20.0, 100.0, 90.0),
        ];
        let sel = select_pairs(&frames, 0.0, &PairConfig { min_overlap: 0.1 });
        assert_eq!(sel.exhaustive_pairs, 10);
        let find = |a: usize, b: usize| sel.pairs.iter().find(|p| p.a == a && p.b == b).map(|p| p.overlap);
        assert!((find(0, 1).unwrap() - 0.6).abs() < 1e-9);
        assert!(find(0, 2).is_none(), "5 % overlap is below the threshold");
        assert!((find(1, 2).unwrap() - 0.45).abs() < 1e-9);
        assert!(find(0, 3).is_none() && find(2, 3).is_none());
        // a ∩ e: x ∈ [−37.5, 37.5], y ∈ [−30, 37.5] → 75 × 67.5; smaller area 7500.
        assert!((find(0, 4).unwrap() - 75.0 * 67.5 / 7500.0).abs() < 1e-9);
        assert!(sel.frames_without_footprint.is_empty());
    }

    #[test]
    fn polygon_clipping_basics() {
        let sq = |x0: f64, y0: f64, s: f64| vec![[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s]];
        assert!((polygon_area(&clip_convex(&sq(0.0, 0.0, 2.0), &sq(1.0, 1.0, 2.0))) - 1.0).abs() < 1e-12);
        assert_eq!(overlap_fraction(&sq(0.0, 0.0, 1.0), &sq(5.0, 5.0, 1.0)), 0.0);
        assert!((overlap_fraction(&sq(0.0, 0.0, 4.0), &sq(1.0, 1.0, 1.0)) - 1.0).abs() < 1e-12, "contained");
        let hull = convex_hull(&[[0.0, 0.0], [1.0, 0.0], [0.5, 0.2], [1.0, 1.0], [0.0, 1.0], [0.5, 1.0]]);
        assert_eq!(hull.len(), 4);
        assert_eq!(overlap_fraction(&[[0.0, 0.0], [1.0, 1.0]], &sq(0.0, 0.0, 1.0)), 0.0, "degenerate");
    }
}
