//! The figures of the quality report (`report/index.html`) as data. Each is also written to
//! `report/report.json` under `figures`, so a script reads the numbers the page draws.
//!
//! Image residuals are `observed − projected` in pixels (col, row), the projection through the
//! run's adjusted EOP, points and calibrated camera; rejected observations are left out.

use std::collections::{BTreeMap, HashSet};

use serde::{Deserialize, Serialize};

use crate::adjust::iso::IsoResult;
use crate::block::Block;
use crate::geometry::{rotation_opk, CameraPose, Vec3};

/// Cells of the image-plane residual field (columns × rows).
pub const IMAGE_PLANE_CELLS: (usize, usize) = (8, 6);
/// Cells of the overlap map along its longer side.
pub const OVERLAP_CELLS_LONG_SIDE: usize = 60;

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Figures {
    pub layout: Layout,
    /// Tie points (points other than control) observed per frame.
    pub tie_points_per_frame: Vec<FrameValue>,
    /// Per run (DG and ISO): check-point errors, estimated − surveyed (m).
    pub check_errors: Vec<RunCheckErrors>,
    /// Per ISO run.
    pub runs: Vec<RunFigures>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Layout {
    /// Height of the plane the footprints are cut at (m): the mean of the control points, else
    /// of the adjusted points, else 0.
    pub plane_height_m: f64,
    /// How the footprints were placed: `iso_<method>` EOP, or `pos` (POS + nominal mounting).
    pub poses_from: String,
    pub footprints: Vec<Footprint>,
    pub overlap: OverlapMap,
    pub control: Vec<MarkedPoint>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Footprint {
    pub image: String,
    pub centre_m: [f64; 2],
    /// Ground polygon (x, y) of the frame's border on the plane, convex and counter-clockwise
    /// (`frontend::pairs::footprint`); empty where a border ray misses the plane (an oblique
    /// frame seeing the horizon).
    pub polygon_m: Vec<[f64; 2]>,
}

/// Footprints covering each cell centre; row 0 is the southern (lowest y) row.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct OverlapMap {
    pub origin_m: [f64; 2],
    pub cell_m: f64,
    pub cols: usize,
    pub rows: usize,
    pub counts: Vec<u32>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct MarkedPoint {
    pub name: String,
    pub role: String,
    pub position_m: [f64; 2],
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct FrameValue {
    pub frame: String,
    pub value: f64,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct RunCheckErrors {
    pub run: String,
    pub points: Vec<CheckError>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct CheckError {
    pub point: String,
    pub surveyed_m: [f64; 3],
    pub error_m: [f64; 3],
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct RunFigures {
    pub run: String,
    /// RMS of the 2-D image residual per frame (px).
    pub residual_rms_per_frame_px: Vec<FrameValue>,
    pub image_plane: ImagePlaneField,
    pub correlation: CorrelationMatrix,
    pub groups: Vec<GroupSigma>,
    pub rejected: Vec<RejectedObservation>,
}

/// Mean image residual per cell of the image plane: a systematic pattern (radial, a shift)
/// shows an interior-orientation error the model does not carry.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct ImagePlaneField {
    pub width_px: u32,
    pub height_px: u32,
    pub cols: usize,
    pub rows: usize,
    /// Row-major from the top-left cell.
    pub cells: Vec<ResidualCell>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct ResidualCell {
    pub count: usize,
    pub mean_px: [f64; 2],
    pub rms_px: f64,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct CorrelationMatrix {
    pub names: Vec<String>,
    pub matrix: Vec<Vec<f64>>,
}

/// Per observation group: the RMS of its residuals and, with `[iso] variance_components`, the
/// estimated factor of its a-priori σ (the group's σ̂0).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct GroupSigma {
    pub group: String,
    pub unit: String,
    pub count: usize,
    pub rms: Vec<f64>,
    pub sigma0: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct RejectedObservation {
    pub image: String,
    pub point: String,
    /// The normalised residual the test compared (w or τ).
    pub statistic: f64,
    pub test: String,
    pub residual_px: [f64; 2],
}

/// The block's layout: footprints of the first ISO run's EOP (else POS + the `nominal`
/// mounting of each frame's camera, one entry serving all) on the control (or point) mean
/// height, each through its frame's camera (a rig's own), and the overlap map.
pub fn layout(block: &Block, nominal: &[([f64; 3], [f64; 3])], iso: Option<(&str, &IsoResult)>) -> Layout {
    let control: Vec<f64> = block.points.iter().filter_map(|p| p.control.as_ref().map(|c| c.position_m[2])).collect();
    let all: Vec<f64> = iso.map(|(_, r)| r.points.iter().map(|p| p.position_m[2]).collect()).unwrap_or_default();
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let z = mean(&control).or_else(|| mean(&all)).unwrap_or(0.0);
    let index: BTreeMap<&str, usize> = block.images.iter().enumerate().map(|(i, im)| (im.name.as_str(), i)).collect();
    let camera_of = |name: &str| index.get(name).map_or(block.camera(), |&i| block.camera_of(i));
    let (poses, poses_from): (Vec<(String, CameraPose)>, String) = match iso {
        Some((name, r)) => (r.images.iter().map(|im| (im.image.clone(), im.pose())).collect(), name.to_string()),
        None => {
            let poses = block
                .images
                .iter()
                .map(|im| {
                    let (lever_arm_m, boresight_deg) = crate::dg::of_camera(nominal, im.camera);
                    let r_cb = rotation_opk(&Vec3::from(boresight_deg.map(f64::to_radians)));
                    let pose = CameraPose::from_pos(&im.pos_m, &im.body_to_ground, &Vec3::from(*lever_arm_m), &r_cb);
                    (im.name.clone(), pose)
                })
                .collect();
            (poses, "pos".to_string())
        }
    };
    // The pair selection's footprint (corners and edge midpoints, convex); empty where a ray
    // misses the plane (a frame seeing the horizon).
    let footprints: Vec<Footprint> = poses
        .iter()
        .map(|(name, pose)| Footprint {
            image: name.clone(),
            centre_m: [pose.center_m[0], pose.center_m[1]],
            polygon_m: crate::frontend::pairs::footprint(camera_of(name), pose, z).unwrap_or_default(),
        })
        .collect();
    let control_marks = block
        .points
        .iter()
        .filter_map(|p| {
            p.control.as_ref().map(|c| MarkedPoint {
                name: p.name.clone(),
                role: c.role.name().to_string(),
                position_m: [c.position_m[0], c.position_m[1]],
            })
        })
        .collect();
    let overlap = overlap_map(&footprints);
    Layout { plane_height_m: z, poses_from, footprints, overlap, control: control_marks }
}

/// Counts, per cell centre, the footprints (convex polygons) that cover it.
pub fn overlap_map(footprints: &[Footprint]) -> OverlapMap {
    let quads: Vec<&Vec<[f64; 2]>> = footprints.iter().map(|f| &f.polygon_m).filter(|p| p.len() >= 3).collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in quads.iter().flat_map(|q| q.iter()) {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    if quads.is_empty() || !(hi[0] > lo[0] && hi[1] > lo[1]) {
        return OverlapMap::default();
    }
    let cell = (hi[0] - lo[0]).max(hi[1] - lo[1]) / OVERLAP_CELLS_LONG_SIDE as f64;
    let cols = ((hi[0] - lo[0]) / cell).ceil().max(1.0) as usize;
    let rows = ((hi[1] - lo[1]) / cell).ceil().max(1.0) as usize;
    let mut counts = vec![0u32; cols * rows];
    for q in quads {
        let (mut qlo, mut qhi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in q.iter() {
            for a in 0..2 {
                qlo[a] = qlo[a].min(p[a]);
                qhi[a] = qhi[a].max(p[a]);
            }
        }
        let c0 = (((qlo[0] - lo[0]) / cell).floor().max(0.0) as usize).min(cols - 1);
        let c1 = (((qhi[0] - lo[0]) / cell).ceil().max(0.0) as usize).min(cols);
        let r0 = (((qlo[1] - lo[1]) / cell).floor().max(0.0) as usize).min(rows - 1);
        let r1 = (((qhi[1] - lo[1]) / cell).ceil().max(0.0) as usize).min(rows);
        for row in r0..r1 {
            for col in c0..c1 {
                let p = [lo[0] + (col as f64 + 0.5) * cell, lo[1] + (row as f64 + 0.5) * cell];
                if inside_convex(q, p) {
                    counts[row * cols + col] += 1;
                }
            }
        }
    }
    OverlapMap { origin_m: lo, cell_m: cell, cols, rows, counts }
}

/// Point in a convex polygon of either orientation.
fn inside_convex(poly: &[[f64; 2]], p: [f64; 2]) -> bool {
    let mut sign = 0.0;
    for i in 0..poly.len() {
        let a = poly[i];
        let b = poly[(i + 1) % poly.len()];
        let cross = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
        if cross != 0.0 {
            if sign != 0.0 && cross.signum() != sign {
                return false;
            }
            sign = cross.signum();
        }
    }
    true
}

/// Tie points (points without control) observed per frame.
pub fn tie_points_per_frame(block: &Block) -> Vec<FrameValue> {
    let mut n = vec![0usize; block.images.len()];
    for o in &block.observations {
        if block.points[o.point].control.is_none() {
            n[o.image] += 1;
        }
    }
    block.images.iter().zip(n).map(|(im, k)| FrameValue { frame: im.name.clone(), value: k as f64 }).collect()
}

/// Check-point errors of a run's estimated points against the surveyed ones.
pub fn check_errors(
    run: &str,
    estimated: &BTreeMap<String, [f64; 3]>,
    surveyed: &BTreeMap<String, [f64; 3]>,
) -> RunCheckErrors {
    let points = surveyed
        .iter()
        .filter_map(|(name, s)| {
            let e = estimated.get(name)?;
            Some(CheckError { point: name.clone(), surveyed_m: *s, error_m: [e[0] - s[0], e[1] - s[1], e[2] - s[2]] })
        })
        .collect();
    RunCheckErrors { run: run.to_string(), points }
}

/// The figures of one ISO run.
pub fn run_figures(run: &str, block: &Block, r: &IsoResult) -> RunFigures {
    // Each frame's camera with the run's IOP (a rig's per camera).
    let cams = crate::adjust::iso::calibrated_cameras(block, r);
    let poses: BTreeMap<&str, CameraPose> = r.images.iter().map(|im| (im.image.as_str(), im.pose())).collect();
    let points: BTreeMap<&str, Vec3> = r.points.iter().map(|p| (p.point.as_str(), Vec3::from(p.position_m))).collect();
    let rejected: HashSet<(&str, &str)> = r.rejected.iter().map(|x| (x.image.as_str(), x.point.as_str())).collect();
    let (cols, rows) = IMAGE_PLANE_CELLS;
    let mut cells = vec![(0usize, [0.0f64; 2], 0.0f64); cols * rows];
    let mut per_frame = vec![(0usize, 0.0f64); block.images.len()];
    for o in &block.observations {
        let (image, point) = (block.images[o.image].name.as_str(), block.points[o.point].name.as_str());
        if rejected.contains(&(image, point)) {
            continue;
        }
        let (Some(pose), Some(x)) = (poses.get(image), points.get(point)) else { continue };
        let cam = crate::dg::of_camera(&cams, block.images[o.image].camera);
        let Some((pc, pr)) = cam.project(&pose.center_m, &pose.cam_to_ground, x) else { continue };
        let v = [o.col_px - pc, o.row_px - pr];
        if !(v[0].is_finite() && v[1].is_finite()) {
            continue;
        }
        let v2 = v[0] * v[0] + v[1] * v[1];
        per_frame[o.image].0 += 1;
        per_frame[o.image].1 += v2;
        let ci = ((o.col_px / cam.width_px as f64 * cols as f64).floor().max(0.0) as usize).min(cols - 1);
        let ri = ((o.row_px / cam.height_px as f64 * rows as f64).floor().max(0.0) as usize).min(rows - 1);
        let cell = &mut cells[ri * cols + ci];
        cell.0 += 1;
        cell.1[0] += v[0];
        cell.1[1] += v[1];
        cell.2 += v2;
    }
    let residual_rms_per_frame_px = block
        .images
        .iter()
        .zip(&per_frame)
        .filter(|(_, (n, _))| *n > 0)
        .map(|(im, (n, s))| FrameValue { frame: im.name.clone(), value: (s / *n as f64).sqrt() })
        .collect();
    let cells = cells
        .into_iter()
        .map(|(n, s, s2)| {
            let k = n.max(1) as f64;
            ResidualCell { count: n, mean_px: [s[0] / k, s[1] / k], rms_px: (s2 / k).sqrt() }
        })
        .collect();
    let factors: BTreeMap<&str, f64> = r.variance_components.iter().map(|v| (v.group.name(), v.sigma_factor)).collect();
    let groups = r
        .groups
        .iter()
        .map(|g| GroupSigma {
            group: g.group.clone(),
            unit: g.unit.clone(),
            count: g.count,
            rms: g.rms.clone(),
            sigma0: factors.get(g.group.as_str()).copied(),
        })
        .collect();
    RunFigures {
        run: run.to_string(),
        residual_rms_per_frame_px,
        image_plane: ImagePlaneField { width_px: cams[0].width_px, height_px: cams[0].height_px, cols, rows, cells },
        correlation: CorrelationMatrix {
            names: r.calibration_names.clone(),
            matrix: r.calibration_correlation.clone(),
        },
        groups,
        rejected: r
            .rejected
            .iter()
            .map(|x| RejectedObservation {
                image: x.image.clone(),
                point: x.point.clone(),
                statistic: x.w,
                test: x.test.key().to_string(),
                residual_px: x.residual_px,
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x0: f64, y0: f64, side: f64) -> Footprint {
        let polygon_m = vec![[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]];
        Footprint { image: format!("{x0}"), centre_m: [x0 + side / 2.0, y0 + side / 2.0], polygon_m }
    }

    #[test]
    fn the_overlap_map_counts_the_footprints_over_each_cell() {
        // Two 10 m squares overlapping by half, and a frame whose footprint missed the plane.
        let fps = [square(0.0, 0.0, 10.0), square(5.0, 0.0, 10.0), Footprint::default()];
        let m = overlap_map(&fps);
        assert_eq!((m.cols, m.rows), (OVERLAP_CELLS_LONG_SIDE, OVERLAP_CELLS_LONG_SIDE * 10 / 15));
        let area = |n: u32| m.counts.iter().filter(|c| **c == n).count() as f64 * m.cell_m * m.cell_m;
        assert!((area(2) - 50.0).abs() < 1e-9, "{}", area(2));
        assert!((area(1) - 100.0).abs() < 1e-9, "{}", area(1));
        assert_eq!(m.counts.iter().filter(|c| **c > 2).count(), 0);
        // Row 0 is the southern row: the cell at (12 m, 1 m) is seen by the second frame only.
        let at = |x: f64, y: f64| {
            m.counts[((y - m.origin_m[1]) / m.cell_m) as usize * m.cols + ((x - m.origin_m[0]) / m.cell_m) as usize]
        };
        assert_eq!((at(2.0, 1.0), at(7.0, 9.0), at(12.0, 1.0)), (1, 2, 1));
        assert_eq!(overlap_map(&[Footprint::default()]), OverlapMap::default());
    }
}
