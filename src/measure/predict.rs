//! Where each control and check point should show: its direct-georeferencing pixel in every
//! frame, from the frame's POS record and the nominal mounting.

use crate::geometry::{rotation_opk, Camera, CameraPose, Vec3};
use crate::io::control::ControlPoint;
use crate::io::pos::PosFile;

/// One point in one frame.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Prediction {
    pub point: String,
    pub frame: String,
    /// The DG pixel `(col, row)`.
    pub col_px: f64,
    pub row_px: f64,
    /// Ground size of one pixel at the point (m), from its depth.
    pub gsd_m: f64,
}

/// For each control point (in the order given) and each of `frames` (names with a POS
/// record; others are left out), the DG pixel, kept where it lies at least `margin_px` inside
/// the frame. `mounting`: `(lever_arm_m, boresight_deg)`.
pub fn predict(
    camera: &Camera,
    pos: &PosFile,
    control: &[ControlPoint],
    frames: &[String],
    (lever_arm_m, boresight_deg): ([f64; 3], [f64; 3]),
    margin_px: f64,
) -> Vec<Prediction> {
    let r_cb = rotation_opk(&Vec3::from(boresight_deg.map(f64::to_radians)));
    let lever = Vec3::from(lever_arm_m);
    let by_name = pos.index();
    let poses: Vec<(&String, CameraPose)> = frames
        .iter()
        .filter_map(|f| {
            let rec = &pos.records[*by_name.get(f.as_str())?];
            Some((f, CameraPose::from_pos(&rec.position_m, &rec.body_to_ground, &lever, &r_cb)))
        })
        .collect();
    let (w, h) = (camera.width_px as f64, camera.height_px as f64);
    let mut out = Vec::new();
    for cp in control {
        for (frame, pose) in &poses {
            let Some((c, r)) = camera.project(&pose.center_m, &pose.cam_to_ground, &cp.position_m) else { continue };
            if !(c >= margin_px && r >= margin_px && c <= w - margin_px && r <= h - margin_px) {
                continue;
            }
            let depth = -(pose.cam_to_ground.transpose() * (cp.position_m - pose.center_m))[2];
            out.push(Prediction {
                point: cp.name.clone(),
                frame: (*frame).clone(),
                col_px: c,
                row_px: r,
                gsd_m: depth * camera.pixel_size_mm / camera.focal_mm,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::control::ControlRole;
    use crate::io::pos::PosRecord;

    fn camera() -> Camera {
        Camera::pinhole(1000, 800, 0.01, 50.0)
    }

    fn point(name: &str, x: f64, y: f64) -> ControlPoint {
        ControlPoint {
            name: name.into(),
            line: 2,
            position_m: Vec3::new(x, y, 0.0),
            sigma_m: Vec3::repeat(0.01),
            role: ControlRole::Full,
            sigma_axes: None,
        }
    }

    #[test]
    fn a_nadir_frame_sees_the_point_below_it_at_the_centre_and_leaves_out_what_is_outside() {
        // Camera looking down: body level, no boresight (the camera looks along −z).
        let rec =
            PosRecord::in_ground_frame("a".into(), 1, Vec3::new(0.0, 0.0, 500.0), crate::geometry::Mat3::identity());
        let pos = PosFile {
            records: vec![rec],
            frame: None,
            attitude_frame: crate::io::pos::AttitudeFrame::Ground,
            warnings: vec![],
        };
        let ctl = [point("below", 0.0, 0.0), point("east", 20.0, 0.0), point("far", 500.0, 0.0)];
        let p = predict(&camera(), &pos, &ctl, &["a".into(), "no_pos".into()], ([0.0; 3], [0.0; 3]), 10.0);
        assert_eq!(p.iter().map(|p| p.point.as_str()).collect::<Vec<_>>(), ["below", "east"]);
        assert!((p[0].col_px - 500.0).abs() < 1e-9 && (p[0].row_px - 400.0).abs() < 1e-9, "{p:?}");
        // 20 m at 500 m with f/pixel = 5000: 200 px off the centre along the columns.
        assert!(((p[1].col_px - 500.0).abs() - 200.0).abs() < 1e-6 && (p[1].row_px - 400.0).abs() < 1e-6, "{p:?}");
        assert!((p[0].gsd_m - 0.1).abs() < 1e-12);
    }
}
