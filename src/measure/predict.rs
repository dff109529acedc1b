//! Where each control and check point should show: its direct-georeferencing pixel in every
//! frame, from the frame's POS record and its camera's nominal mounting.

use crate::frontend::pairs::FrameGeometry;
use crate::io::control::ControlPoint;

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

/// For each control point (in the order given) and each of `frames` (each through its own
/// camera and pose: a rig's frames through their cameras), the DG pixel, kept where it lies at
/// least `margin_px` inside the frame.
pub fn predict(frames: &[FrameGeometry], control: &[ControlPoint], margin_px: f64) -> Vec<Prediction> {
    let mut out = Vec::new();
    for cp in control {
        for f in frames {
            let (camera, pose) = (&f.camera, &f.pose);
            let (w, h) = (camera.width_px as f64, camera.height_px as f64);
            let Some((c, r)) = camera.project(&pose.center_m, &pose.cam_to_ground, &cp.position_m) else { continue };
            if !(c >= margin_px && r >= margin_px && c <= w - margin_px && r <= h - margin_px) {
                continue;
            }
            let depth = -(pose.cam_to_ground.transpose() * (cp.position_m - pose.center_m))[2];
            out.push(Prediction {
                point: cp.name.clone(),
                frame: f.name.clone(),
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
    use crate::geometry::{Camera, Vec3};
    use crate::io::control::ControlRole;
    use crate::io::pos::{PosFile, PosRecord};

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
        let cams = [crate::stages::FrameCamera {
            name: String::new(),
            iop: camera(),
            lever_arm_m: [0.0; 3],
            boresight_deg: [0.0; 3],
        }];
        let frames = crate::stages::frame_geometry_of(["a", "no_pos"].into_iter(), &pos, &cams);
        assert_eq!(frames.len(), 1, "a frame without a POS record is left out");
        let p = predict(&frames, &ctl, 10.0);
        assert_eq!(p.iter().map(|p| p.point.as_str()).collect::<Vec<_>>(), ["below", "east"]);
        assert!((p[0].col_px - 500.0).abs() < 1e-9 && (p[0].row_px - 400.0).abs() < 1e-9, "{p:?}");
        // 20 m at 500 m with f/pixel = 5000: 200 px off the centre along the columns.
        assert!(((p[1].col_px - 500.0).abs() - 200.0).abs() < 1e-6 && (p[1].row_px - 400.0).abs() < 1e-6, "{p:?}");
        assert!((p[0].gsd_m - 0.1).abs() < 1e-12);
    }
}
