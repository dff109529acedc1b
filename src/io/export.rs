//! Exports of the oriented block for other photogrammetry software, and the Metashape XML
//! import back. Pure functions (block in, bytes out) plus [`write_export`].
//!
//! isopipe's conventions (src/geometry.rs): `R_c^G = R(ω,φ,κ) = Rx(ω)·Ry(φ)·Rz(κ)` maps the
//! camera frame (x right, y up in the image, z towards the viewer) to the ground frame;
//! pixels `(col,row)` from the top-left corner of the top-left pixel; distortion in photo
//! millimetres, evaluated at the *measured* point and subtracted.
//!
//! * **OPK text** (`imageName X Y Z Omega Phi Kappa`, degrees), the form of Pix4D's
//!   `calibrated_external_camera_parameters.txt` and its image-orientation import. Pix4D
//!   ("How are the Internal and External Camera Parameters defined?", PATB convention; "How
//!   does Pix4Dmapper define Omega, Phi, Kappa?"; the companion note
//!   `Pix4D_Yaw_Pitch_Roll_Omega_to_Phi_Kappa_angles_and_conversion.pdf`) takes `R = Rx(ω)Ry(φ)Rz(κ)`
//!   from the image frame (X right, Y up, Z backwards, out of the image) to the world frame
//!   (X east, Y north, Z up), and extracts `ω = atan2(−R23, R33)`, `φ = asin(R13)`,
//!   `κ = atan2(−R12, R11)`. That is isopipe's camera frame and formula: the angles pass
//!   unchanged. Metashape's "Omega Phi Kappa" reference columns use the same classical frame
//!   (Agisoft support: its own camera frame has Z along the view and differs by diag(1,−1,−1)).
//! * **OpenSfM `reconstruction.json`** (OpenSfM documentation, Geometric Models): camera frame x
//!   right, y down, z forward; a shot's `rotation` (axis-angle) and `translation` take world
//!   points to camera ones, `X_cam = R·X + t`; the world is the topocentric frame of
//!   `reference_lla` (east, north, up), which is isopipe's block frame. `brown` camera:
//!   normalised coordinates (origin at the image centre, the larger side = 1), focal and
//!   principal point in those units, `x_d = x(1 + k1r² + k2r⁴ + k3r⁶) + 2p1xy + p2(r² + 2x²)`,
//!   `y_d = y(…) + 2p2xy + p1(r² + 2y²)` at the ideal point.
//! * **Metashape XML cameras** (Agisoft Metashape User Manual, Appendix "Camera models",
//!   frame cameras): camera frame x right, y down, z along the view; a camera's `transform` is
//!   the 4×4 camera → chunk matrix (row-major); the chunk transform (rotation, translation,
//!   scale) takes the chunk to the world and is written as the identity. Calibration in pixels,
//!   `u = w/2 + cx + x'f + x'B1 + y'B2`, `v = h/2 + cy + y'f` (origin at the top-left corner: the
//!   centre of the top-left pixel is (0.5, 0.5)), `x' = x(1 + K1r² + K2r⁴ + K3r⁶ + K4r⁸) +
//!   P1(r² + 2x²) + 2P2xy`, `y' = y(…) + P2(r² + 2y²) + 2P1xy` at the ideal point `x = X/Z`.
//!   Metashape's P1 multiplies `r² + 2x²` in x: it is OpenCV's/OpenSfM's p2 (and P2 their p1).
//! * **Metashape markers** (the same document, as its "Export Markers" writes it): the labels in
//!   `chunk/markers/marker[id, label]`, their image measurements in
//!   `chunk/frames/frame/markers/marker[marker_id]/location[camera_id, pinned, x, y]`, pixels from
//!   the top-left corner as in the calibration. Only `pinned="true"` locations are an operator's
//!   measurements (green flags); unpinned ones are Metashape's own projections (blue flags) and
//!   are not read. The export writes the block's control and check measurements this way.
//!
//! **Distortion.** isopipe's Brown–Conrady polynomial is a correction evaluated at the measured
//! point (`ideal = measured − d(measured)`); Metashape's and OpenSfM's map the ideal point to the
//! distorted one (`distorted = ideal + d(ideal)`). The two agree to first order with, for a
//! principal distance `c` (mm): `K1 = k1·c²`, `K2 = k2·c⁴`, `K3 = k3·c⁶`, `P1 = p1·c`, `P2 = −p2·c`
//! (the y axis flips: isopipe's y is up, theirs down, which turns the sign of the terms odd in
//! y). They are not the same function, so the export fits the other model's coefficients by
//! least squares to isopipe's exact mapping on a 21 × 21 grid over the frame, and the import
//! fits isopipe's to the inverted Metashape model; each reports its largest misfit in pixels.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{DMatrix, DVector};

use super::observations::ImageObservation;
use super::InputError;
use crate::adjust::iso::{calibrated_camera, IsoResult};
use crate::crs::Crs;
use crate::geometry::{log_so3, opk_from_rotation, Camera, CameraPose, EnuFrame, Mat3, Vec3};

/// The export formats of `isopipe export --format`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// `imageName X Y Z Omega Phi Kappa` (Pix4D, Metashape reference import).
    Opk,
    /// OpenSfM / OpenDroneMap `reconstruction.json`.
    Opensfm,
    /// Agisoft Metashape XML cameras (sensors with calibration, camera transforms).
    MetashapeXml,
}

/// The block as adjusted: calibrated camera, exposures and points in the block frame.
#[derive(Clone, Debug)]
pub struct OrientedBlock {
    /// The (reference) camera, calibrated.
    pub camera: Camera,
    /// A rig's cameras by name, calibrated, the reference first; empty for one camera.
    pub rig: Vec<(String, Camera)>,
    /// A rig: the index in `rig` of each image's camera (same order as `images`).
    pub image_cameras: Vec<usize>,
    pub images: Vec<(String, CameraPose)>,
    pub points: Vec<(String, Vec3)>,
    /// The block frame's geodetic origin; `None` for a block in local coordinates.
    pub frame: Option<EnuFrame>,
    /// Image measurements of the control and check points (Metashape markers).
    pub markers: Vec<ImageObservation>,
}

impl OrientedBlock {
    /// The exposures, points and calibration of an ISO result; `base` is the block's camera
    /// (image size, pixel size and the IOP the run did not estimate).
    pub fn from_iso(base: &Camera, r: &IsoResult, frame: Option<EnuFrame>) -> Self {
        let images = r.images.iter().map(|im| (im.image.clone(), im.pose())).collect();
        let points = r.points.iter().map(|p| (p.point.clone(), Vec3::from(p.position_m))).collect();
        Self {
            camera: calibrated_camera(base, r),
            rig: Vec::new(),
            image_cameras: Vec::new(),
            images,
            points,
            frame,
            markers: Vec::new(),
        }
    }

    /// [`OrientedBlock::from_iso`] for the block `block` of the run: a rig gets each camera
    /// calibrated with its own IOP of the run (`r.cameras`) and each image its camera.
    pub fn from_block_and_iso(block: &crate::block::Block, r: &IsoResult) -> Self {
        let mut b = Self::from_iso(block.camera(), r, block.frame);
        if block.is_rig() {
            b.rig = block
                .cameras
                .iter()
                .zip(&block.camera_names)
                .map(|(cam, name)| {
                    let iop = r.cameras.iter().find(|c| c.camera == *name).map(|c| c.iop.as_slice()).unwrap_or(&[]);
                    (name.clone(), crate::adjust::iso::calibrated_camera_from(cam, iop))
                })
                .collect();
            let by_name: std::collections::HashMap<&str, usize> =
                block.images.iter().map(|im| (im.name.as_str(), im.camera)).collect();
            b.image_cameras =
                b.images.iter().map(|(name, _)| by_name.get(name.as_str()).copied().unwrap_or(0)).collect();
            b.camera = b.rig[0].1.clone();
        }
        b
    }

    /// The cameras to write, by name: the rig's, or the one camera.
    fn sensors(&self) -> Vec<(String, &Camera)> {
        if self.rig.is_empty() {
            vec![("isopipe camera".to_string(), &self.camera)]
        } else {
            self.rig.iter().map(|(n, c)| (n.clone(), c)).collect()
        }
    }

    /// The index into [`OrientedBlock::sensors`] of image `i`'s camera.
    fn sensor_of(&self, i: usize) -> usize {
        self.image_cameras.get(i).copied().unwrap_or(0)
    }

    /// Adds the block's control and check measurements as markers.
    pub fn with_markers_of(mut self, block: &crate::block::Block) -> Self {
        self.markers = block
            .observations
            .iter()
            .filter(|o| block.points[o.point].control.is_some())
            .map(|o| ImageObservation {
                image: block.images[o.image].name.clone(),
                point: block.points[o.point].name.clone(),
                col_px: o.col_px,
                row_px: o.row_px,
                sigma_px: None,
                source: String::new(),
            })
            .collect();
        self
    }
}

/// `diag(1, −1, −1)`: isopipe's camera frame (y up, z back) ↔ the computer-vision one of
/// OpenSfM and Metashape (y down, z forward). Its own inverse.
fn cv_flip() -> Mat3 {
    Mat3::from_diagonal(&Vec3::new(1.0, -1.0, -1.0))
}

/// Pix4D's ω, φ, κ (radians) of a camera → world rotation in isopipe's camera frame. Pix4D's
/// image frame and `R = Rx(ω)Ry(φ)Rz(κ)` are isopipe's, so this is isopipe's own extraction.
pub fn pix4d_opk(cam_to_world: &Mat3) -> Vec3 {
    opk_from_rotation(cam_to_world)
}

/// A number as text that reads back to the same `f64`.
fn num(x: f64) -> String {
    if x == 0.0 {
        "0".to_string()
    } else if (1e-4..1e15).contains(&x.abs()) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

// ---------------------------------------------------------------------------------------------
// OPK text

/// Where the OPK file's coordinates are.
#[derive(Clone, Copy)]
pub enum OpkFrame<'a> {
    /// The block frame (local east, north, up in metres).
    Block,
    /// A projected CRS: easting, northing, height of the CRS; angles relative to the map grid
    /// at each exposure (the frame Pix4D's ω, φ, κ refer to).
    Grid { crs: &'a Crs, frame: &'a EnuFrame },
}

/// `imageName X Y Z Omega Phi Kappa`, space separated, degrees.
pub fn opk_text(b: &OrientedBlock, out: OpkFrame) -> Result<Vec<u8>, String> {
    let mut s = String::from("imageName X Y Z Omega Phi Kappa\n");
    for (name, pose) in &b.images {
        if name.is_empty() || name.chars().any(char::is_whitespace) {
            return Err(format!("image `{name}`: a name with spaces cannot be written in the OPK text format"));
        }
        let (xyz, r) = match out {
            OpkFrame::Block => (pose.center_m, pose.cam_to_ground),
            OpkFrame::Grid { crs, frame } => {
                if crs.is_geographic() {
                    return Err(format!(
                        "OPK angles need a projected CRS or the block frame, not the geographic `{}`",
                        crs.definition
                    ));
                }
                let (lat, lon, h) = frame.geodetic_from_enu(&pose.center_m);
                let (e, n, hh) = crs.from_wgs84_3d(lat, lon, h)?;
                let to_ground = frame.rotation_from_enu_at(lat, lon) * crs.local_level_from_grid(lat, lon)?;
                (Vec3::new(e, n, hh), to_ground.transpose() * pose.cam_to_ground)
            }
        };
        let a = pix4d_opk(&r).map(f64::to_degrees);
        writeln!(s, "{name} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9}", xyz[0], xyz[1], xyz[2], a[0], a[1], a[2])
            .expect("write to String");
    }
    Ok(s.into_bytes())
}

/// One exposure of an OPK file: name, position, ω φ κ (degrees).
pub type OpkRecord = (String, Vec3, Vec3);

/// Reads an OPK text (`name X Y Z Omega Phi Kappa [more columns]`): spaces, tabs or commas;
/// `#` comments and a first header line are skipped. Reads isopipe's export, Pix4D's
/// `calibrated_external_camera_parameters.txt` and Metashape's OPK camera export.
pub fn parse_opk_text(file: &Path, bytes: &[u8]) -> Result<Vec<OpkRecord>, InputError> {
    const COLS: [&str; 7] = ["imageName", "X", "Y", "Z", "Omega", "Phi", "Kappa"];
    let text = std::str::from_utf8(bytes).map_err(|e| InputError::file(file, format!("not valid UTF-8: {e}")))?;
    let mut out = Vec::new();
    let mut first = true;
    for (i, line) in text.lines().enumerate() {
        let line_no = i as u64 + 1;
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = t.split(|c: char| c == ',' || c.is_whitespace()).filter(|s| !s.is_empty()).collect();
        let header = first && f.get(1).is_some_and(|s| s.parse::<f64>().is_err());
        first = false;
        if header {
            continue;
        }
        if f.len() < 7 {
            return Err(InputError::Line {
                file: file.to_path_buf(),
                line: line_no,
                message: format!("expected `name X Y Z Omega Phi Kappa`, found {} field(s)", f.len()),
            });
        }
        let mut v = [0.0; 6];
        for c in 0..6 {
            v[c] = f[c + 1].parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| InputError::Field {
                file: file.to_path_buf(),
                line: line_no,
                column: COLS[c + 1].into(),
                message: format!("expected a finite number, found `{}`", f[c + 1]),
            })?;
        }
        out.push((f[0].to_string(), Vec3::new(v[0], v[1], v[2]), Vec3::new(v[3], v[4], v[5])));
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Distortion fits

/// Coefficients of a Brown model `[K1, K2, K3, P1, P2]` in the form
/// `dx = x(K1r² + K2r⁴ + K3r⁶) + P1(r² + 2x²) + 2P2xy`, `dy = y(…) + P2(r² + 2y²) + 2P1xy`
/// (Metashape's naming; isopipe's k/p in the same places), on normalised coordinates.
type Brown = [f64; 5];

fn brown_rows(x: f64, y: f64) -> ([f64; 5], [f64; 5]) {
    let r2 = x * x + y * y;
    (
        [x * r2, x * r2 * r2, x * r2 * r2 * r2, r2 + 2.0 * x * x, 2.0 * x * y],
        [y * r2, y * r2 * r2, y * r2 * r2 * r2, 2.0 * x * y, r2 + 2.0 * y * y],
    )
}

fn brown_eval(c: &Brown, x: f64, y: f64) -> (f64, f64) {
    let (a, b) = brown_rows(x, y);
    ((0..5).map(|i| a[i] * c[i]).sum(), (0..5).map(|i| b[i] * c[i]).sum())
}

/// Least squares `[K1, K2, K3, P1, P2]` with `brown_eval(c, x, y) ≈ (dx, dy)` for samples
/// `(x, y, dx, dy)`; the largest misfit (normalised units).
fn fit_brown(samples: &[(f64, f64, f64, f64)]) -> Result<(Brown, f64), String> {
    if samples.iter().all(|s| s.2 == 0.0 && s.3 == 0.0) {
        return Ok(([0.0; 5], 0.0));
    }
    let n = samples.len();
    let mut a = DMatrix::<f64>::zeros(2 * n, 5);
    let mut rhs = DVector::<f64>::zeros(2 * n);
    for (i, (x, y, dx, dy)) in samples.iter().enumerate() {
        let (rx, ry) = brown_rows(*x, *y);
        for j in 0..5 {
            a[(2 * i, j)] = rx[j];
            a[(2 * i + 1, j)] = ry[j];
        }
        rhs[2 * i] = *dx;
        rhs[2 * i + 1] = *dy;
    }
    // Columns scaled to unit norm: r⁶ terms are orders of magnitude below r².
    let scale: Vec<f64> = (0..5).map(|j| a.column(j).norm().max(f64::MIN_POSITIVE)).collect();
    for j in 0..5 {
        let s = scale[j];
        a.column_mut(j).iter_mut().for_each(|v| *v /= s);
    }
    let sol = a.clone().svd(true, true).solve(&rhs, 1e-12).map_err(|e| format!("distortion fit: {e}"))?;
    let c: Brown = std::array::from_fn(|j| sol[j] / scale[j]);
    if !c.iter().all(|v| v.is_finite()) {
        return Err("distortion fit: not finite".into());
    }
    let worst = samples
        .iter()
        .map(|(x, y, dx, dy)| {
            let (ex, ey) = brown_eval(&c, *x, *y);
            (ex - dx).hypot(ey - dy)
        })
        .fold(0.0, f64::max);
    Ok((c, worst))
}

/// A 21 × 21 grid of pixels over the frame, corners included.
fn frame_grid(w: u32, h: u32) -> Vec<(f64, f64)> {
    let n = 20;
    (0..=n)
        .flat_map(|i| (0..=n).map(move |j| (w as f64 * i as f64 / n as f64, h as f64 * j as f64 / n as f64)))
        .collect()
}

/// A camera in the pixel terms of Metashape (and, scaled, OpenSfM): focal and principal point
/// offset from the image centre in pixels (y down), Brown coefficients in Metashape's order.
#[derive(Clone, Debug, PartialEq)]
pub struct PixelCalibration {
    pub width_px: u32,
    pub height_px: u32,
    pub f_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub k: [f64; 3],
    /// Metashape's P1, P2 (OpenCV's/OpenSfM's p2, p1).
    pub p: [f64; 2],
    /// Largest misfit of the fitted distortion over the frame (px).
    pub fit_px: f64,
}

/// isopipe's camera in Metashape's pixel terms, the distortion fitted (see the module doc).
pub fn pixel_calibration(cam: &Camera) -> Result<PixelCalibration, String> {
    let c = cam.focal_mm;
    if !(c > 0.0 && cam.pixel_size_mm > 0.0 && cam.width_px > 0 && cam.height_px > 0) {
        return Err(format!("camera has no usable size: {cam:?}"));
    }
    let samples: Vec<_> = frame_grid(cam.width_px, cam.height_px)
        .into_iter()
        .map(|(col, row)| {
            let (x, y) = cam.photo_from_pixel(col, row);
            let (xu, yu) = cam.undistort(x, y);
            // Normalised, y down: ideal (xn, yn), distorted (xd, yd).
            let (xn, yn, xd, yd) = (xu / c, -yu / c, x / c, -y / c);
            (xn, yn, xd - xn, yd - yn)
        })
        .collect();
    let (b, worst) = fit_brown(&samples)?;
    let f_px = c / cam.pixel_size_mm;
    Ok(PixelCalibration {
        width_px: cam.width_px,
        height_px: cam.height_px,
        f_px,
        cx_px: cam.xp_mm / cam.pixel_size_mm,
        cy_px: -cam.yp_mm / cam.pixel_size_mm + 0.0,
        k: [b[0], b[1], b[2]],
        p: [b[3], b[4]],
        fit_px: worst * f_px,
    })
}

impl PixelCalibration {
    /// Metashape's forward distortion at normalised ideal coordinates (y down).
    pub fn distort_normalised(&self, x: f64, y: f64) -> (f64, f64) {
        let b = [self.k[0], self.k[1], self.k[2], self.p[0], self.p[1]];
        let (dx, dy) = brown_eval(&b, x, y);
        (x + dx, y + dy)
    }

    /// The isopipe camera of this calibration for a pixel size (mm), isopipe's distortion
    /// fitted to the inverted model. `fit_px` of the result's second value: its misfit.
    pub fn to_camera(&self, pixel_size_mm: f64) -> Result<(Camera, f64), String> {
        let ps = pixel_size_mm;
        if !(ps > 0.0 && ps.is_finite() && self.f_px > 0.0 && self.f_px.is_finite()) {
            return Err(format!("pixel size {ps} mm and focal {} px must be > 0", self.f_px));
        }
        let c = self.f_px * ps;
        let (w, h) = (self.width_px as f64, self.height_px as f64);
        let mut samples = Vec::new();
        for (u, v) in frame_grid(self.width_px, self.height_px) {
            let xd = (u - w / 2.0 - self.cx_px) / self.f_px;
            let yd = (v - h / 2.0 - self.cy_px) / self.f_px;
            // Ideal point by fixed-point iteration on the forward model.
            let (mut xn, mut yn) = (xd, yd);
            let mut converged = false;
            for _ in 0..100 {
                let (fx, fy) = self.distort_normalised(xn, yn);
                let (ex, ey) = (xd - fx, yd - fy);
                xn += ex;
                yn += ey;
                if !(xn.is_finite() && yn.is_finite()) {
                    break;
                }
                if ex.abs() + ey.abs() < 1e-15 {
                    converged = true;
                    break;
                }
            }
            if !converged {
                return Err(format!("the distortion cannot be inverted at pixel ({u}, {v}): too strong for the frame"));
            }
            // isopipe's normalised photo coordinates (y up): measured (a, b), correction (a − xn, b + yn).
            let (a, b) = (xd, -yd);
            samples.push((a, b, a - xn, b + yn));
        }
        let (k, worst) = fit_brown(&samples)?;
        let cam = Camera {
            width_px: self.width_px,
            height_px: self.height_px,
            pixel_size_mm: ps,
            focal_mm: c,
            xp_mm: self.cx_px * ps,
            yp_mm: -self.cy_px * ps,
            k1: k[0] / (c * c),
            k2: k[1] / c.powi(4),
            k3: k[2] / c.powi(6),
            p1: k[3] / c,
            p2: k[4] / c,
        };
        Ok((cam, worst * self.f_px))
    }
}

// ---------------------------------------------------------------------------------------------
// OpenSfM

/// OpenSfM's `reconstruction.json` (a list of one reconstruction): one `brown` camera, the
/// shots, the points (white), `reference_lla` when the block is geodetic. The second value is
/// the distortion fit's misfit (px).
pub fn opensfm_reconstruction(b: &OrientedBlock) -> Result<(serde_json::Value, f64), String> {
    use serde_json::{json, Map, Value};
    let mut cameras = Map::new();
    let mut ids = Vec::new();
    let mut fit_px: f64 = 0.0;
    for (label, cam) in b.sensors() {
        let pc = pixel_calibration(cam)?;
        fit_px = fit_px.max(pc.fit_px);
        let size = pc.width_px.max(pc.height_px) as f64;
        let cam_id = if b.rig.is_empty() {
            format!("isopipe {} {} brown", pc.width_px, pc.height_px)
        } else {
            format!("isopipe {label} {} {} brown", pc.width_px, pc.height_px)
        };
        let camera = json!({
            "projection_type": "brown",
            "width": pc.width_px,
            "height": pc.height_px,
            "focal_x": pc.f_px / size,
            "focal_y": pc.f_px / size,
            "c_x": pc.cx_px / size,
            "c_y": pc.cy_px / size,
            "k1": pc.k[0],
            "k2": pc.k[1],
            "k3": pc.k[2],
            // OpenSfM's p1 is Metashape's P2 and vice versa.
            "p1": pc.p[1],
            "p2": pc.p[0],
        });
        cameras.insert(cam_id.clone(), camera);
        ids.push(cam_id);
    }
    let mut shots = Map::new();
    for (i, (name, pose)) in b.images.iter().enumerate() {
        let cam_id = &ids[b.sensor_of(i)];
        let r_wc = cv_flip() * pose.cam_to_ground.transpose();
        let t = -(r_wc * pose.center_m);
        let aa = log_so3(&r_wc);
        shots.insert(
            name.clone(),
            json!({
                "rotation": [aa[0], aa[1], aa[2]],
                "translation": [t[0], t[1], t[2]],
                "camera": cam_id,
                "orientation": 1,
                "capture_time": 0.0,
                "gps_dop": 999999.0,
                "gps_position": [pose.center_m[0], pose.center_m[1], pose.center_m[2]],
            }),
        );
    }
    let mut points = Map::new();
    for (name, p) in &b.points {
        points.insert(name.clone(), json!({ "coordinates": [p[0], p[1], p[2]], "color": [255.0, 255.0, 255.0] }));
    }
    let mut rec = Map::new();
    rec.insert("cameras".into(), Value::Object(cameras));
    rec.insert("shots".into(), Value::Object(shots));
    rec.insert("points".into(), Value::Object(points));
    if let Some(f) = &b.frame {
        rec.insert(
            "reference_lla".into(),
            json!({ "latitude": f.origin_lat_deg, "longitude": f.origin_lon_deg, "altitude": f.origin_h_m }),
        );
    }
    Ok((Value::Array(vec![Value::Object(rec)]), fit_px))
}

// ---------------------------------------------------------------------------------------------
// Metashape XML

/// Metashape XML cameras: one sensor with the calibration, the cameras' camera → chunk
/// transforms, an identity chunk transform (chunk = block frame). The second value is the
/// distortion fit's misfit (px).
pub fn metashape_xml(b: &OrientedBlock) -> Result<(String, f64), String> {
    let sensors = b.sensors();
    let calibrations = sensors.iter().map(|(_, c)| pixel_calibration(c)).collect::<Result<Vec<_>, _>>()?;
    let fit_px = calibrations.iter().map(|pc| pc.fit_px).fold(0.0, f64::max);
    let mut s = String::new();
    let w = &mut s;
    let _ = writeln!(w, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(w, r#"<document version="1.5.0">"#);
    let _ = writeln!(
        w,
        "  <!-- written by isopipe: chunk coordinates are the block frame (m); distortion fitted to Metashape's model, largest misfit {fit_px:.4} px over the frame -->"
    );
    let _ = writeln!(w, r#"  <chunk label="isopipe" enabled="true">"#);
    let _ = writeln!(w, r#"    <sensors next_id="{}">"#, sensors.len());
    for (id, ((label, cam), pc)) in sensors.iter().zip(&calibrations).enumerate() {
        let _ = writeln!(w, r#"      <sensor id="{id}" label="{}" type="frame">"#, xml_escape(label));
        let _ = writeln!(w, r#"        <resolution width="{}" height="{}"/>"#, pc.width_px, pc.height_px);
        let _ = writeln!(w, r#"        <property name="pixel_width" value="{}"/>"#, num(cam.pixel_size_mm));
        let _ = writeln!(w, r#"        <property name="pixel_height" value="{}"/>"#, num(cam.pixel_size_mm));
        let _ = writeln!(w, r#"        <property name="focal_length" value="{}"/>"#, num(cam.focal_mm));
        let _ = writeln!(w, r#"        <calibration type="frame" class="adjusted">"#);
        let _ = writeln!(w, r#"          <resolution width="{}" height="{}"/>"#, pc.width_px, pc.height_px);
        for (tag, v) in [
            ("f", pc.f_px),
            ("cx", pc.cx_px),
            ("cy", pc.cy_px),
            ("k1", pc.k[0]),
            ("k2", pc.k[1]),
            ("k3", pc.k[2]),
            ("p1", pc.p[0]),
            ("p2", pc.p[1]),
        ] {
            let _ = writeln!(w, "          <{tag}>{}</{tag}>", num(v));
        }
        let _ = writeln!(w, "        </calibration>");
        let _ = writeln!(w, "      </sensor>");
    }
    let _ = writeln!(w, "    </sensors>");
    let _ = writeln!(w, r#"    <cameras next_id="{}" next_group_id="0">"#, b.images.len());
    for (i, (name, pose)) in b.images.iter().enumerate() {
        let r = pose.cam_to_ground * cv_flip();
        let t = pose.center_m;
        let m = [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t[0],
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t[1],
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t[2],
            0.0,
            0.0,
            0.0,
            1.0,
        ];
        let m: Vec<String> = m.iter().map(|v| num(*v)).collect();
        let _ = writeln!(w, r#"      <camera id="{i}" sensor_id="{}" label="{}">"#, b.sensor_of(i), xml_escape(name));
        let _ = writeln!(w, "        <transform>{}</transform>", m.join(" "));
        let _ = writeln!(w, "      </camera>");
    }
    let _ = writeln!(w, "    </cameras>");
    write_markers(w, b);
    let _ = writeln!(w, "    <transform>");
    let _ = writeln!(w, r#"      <rotation locked="true">1 0 0 0 1 0 0 0 1</rotation>"#);
    let _ = writeln!(w, r#"      <translation locked="true">0 0 0</translation>"#);
    let _ = writeln!(w, r#"      <scale locked="true">1</scale>"#);
    let _ = writeln!(w, "    </transform>");
    let _ = writeln!(w, "  </chunk>");
    let _ = writeln!(w, "</document>");
    Ok((s, fit_px))
}

/// The markers (labels, then their pinned image locations in frame 0), when there are any.
fn write_markers(w: &mut String, b: &OrientedBlock) {
    if b.markers.is_empty() {
        return;
    }
    let mut labels: Vec<&str> = Vec::new();
    for m in &b.markers {
        if !labels.contains(&m.point.as_str()) {
            labels.push(&m.point);
        }
    }
    let _ = writeln!(w, r#"    <markers next_id="{}" next_group_id="0">"#, labels.len());
    for (id, label) in labels.iter().enumerate() {
        let _ = writeln!(w, r#"      <marker id="{id}" label="{}"/>"#, xml_escape(label));
    }
    let _ = writeln!(w, "    </markers>");
    let _ = writeln!(w, r#"    <frames next_id="1">"#);
    let _ = writeln!(w, r#"      <frame id="0">"#);
    let _ = writeln!(w, "        <markers>");
    for (id, label) in labels.iter().enumerate() {
        let _ = writeln!(w, r#"          <marker marker_id="{id}">"#);
        for m in b.markers.iter().filter(|m| m.point == *label) {
            // A measurement of a frame the block does not hold has no camera id: left out.
            let Some(cam) = b.images.iter().position(|(name, _)| *name == m.image) else { continue };
            let _ = writeln!(
                w,
                r#"            <location camera_id="{cam}" pinned="true" x="{}" y="{}"/>"#,
                num(m.col_px),
                num(m.row_px)
            );
        }
        let _ = writeln!(w, "          </marker>");
    }
    let _ = writeln!(w, "        </markers>");
    let _ = writeln!(w, "      </frame>");
    let _ = writeln!(w, "    </frames>");
}

fn child<'a, 'i>(n: roxmltree::Node<'a, 'i>, name: &str) -> Option<roxmltree::Node<'a, 'i>> {
    n.children().find(|c| c.has_tag_name(name))
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;").replace('\'', "&apos;")
}

/// A Metashape sensor read back.
#[derive(Clone, Debug)]
pub struct MetashapeSensor {
    pub id: String,
    pub label: String,
    pub calibration: PixelCalibration,
    pub camera: Camera,
    /// Misfit of isopipe's distortion fitted to the sensor's (px).
    pub fit_px: f64,
}

/// A Metashape camera with a transform.
#[derive(Clone, Debug)]
pub struct MetashapeCamera {
    pub label: String,
    pub sensor_id: String,
    /// In the chunk's world: the chunk transform applied (for a georeferenced chunk that is
    /// geocentric, ECEF).
    pub pose: CameraPose,
}

#[derive(Clone, Debug)]
pub struct MetashapeCameras {
    pub sensors: Vec<MetashapeSensor>,
    pub cameras: Vec<MetashapeCamera>,
    /// Cameras without a transform (not aligned).
    pub unaligned: Vec<String>,
    /// The markers' pinned image locations (the operator's measurements), by camera label.
    pub markers: Vec<ImageObservation>,
}

/// Reads Metashape XML cameras (`document/chunk`: `sensors`, `cameras`, the chunk transform).
/// Only frame sensors of isopipe's model: K4, P3, P4, B1, B2 other than 0 are errors (isopipe's
/// camera has no such terms), as are unequal pixel width and height.
pub fn parse_metashape_xml(file: &Path, text: &str) -> Result<MetashapeCameras, InputError> {
    let doc = roxmltree::Document::parse(text).map_err(|e| InputError::Line {
        file: file.to_path_buf(),
        line: e.pos().row as u64,
        message: format!("not a readable XML file: {e}"),
    })?;
    let line_of = |n: roxmltree::Node| doc.text_pos_at(n.range().start).row as u64;
    let err = |n: roxmltree::Node, column: &str, message: String| InputError::Field {
        file: file.to_path_buf(),
        line: line_of(n),
        column: column.to_string(),
        message,
    };
    let chunk = doc
        .descendants()
        .find(|n| n.has_tag_name("chunk"))
        .ok_or_else(|| InputError::file(file, "no <chunk> element: not a Metashape cameras file"))?;
    let numbers = |n: roxmltree::Node, what: &str, count: usize| -> Result<Vec<f64>, InputError> {
        let t = n.text().unwrap_or("");
        let v: Vec<f64> = t
            .split_whitespace()
            .map(|s| s.parse::<f64>().ok().filter(|x| x.is_finite()))
            .collect::<Option<_>>()
            .ok_or_else(|| err(n, what, format!("expected numbers, found `{}`", t.trim())))?;
        if v.len() != count {
            return Err(err(n, what, format!("expected {count} numbers, found {}", v.len())));
        }
        Ok(v)
    };
    let attr_u32 = |n: roxmltree::Node, a: &str| -> Result<u32, InputError> {
        n.attribute(a)
            .and_then(|s| s.trim().parse::<u32>().ok())
            .filter(|v| *v > 0)
            .ok_or_else(|| err(n, a, format!("expected a positive whole number, found {:?}", n.attribute(a))))
    };

    // Chunk transform (absent: identity).
    let (mut ch_r, mut ch_t, mut ch_s) = (Mat3::identity(), Vec3::zeros(), 1.0);
    if let Some(t) = child(chunk, "transform") {
        if let Some(r) = child(t, "rotation") {
            let v = numbers(r, "rotation", 9)?;
            ch_r = Mat3::from_row_slice(&v);
            if (ch_r.transpose() * ch_r - Mat3::identity()).norm() > 1e-6 || ch_r.determinant() < 0.0 {
                return Err(err(r, "rotation", "the chunk rotation is not a rotation matrix".into()));
            }
        }
        if let Some(tr) = child(t, "translation") {
            ch_t = Vec3::from_row_slice(&numbers(tr, "translation", 3)?);
        }
        if let Some(s) = child(t, "scale") {
            ch_s = numbers(s, "scale", 1)?[0];
            if ch_s <= 0.0 {
                return Err(err(s, "scale", format!("the chunk scale must be > 0, found {ch_s}")));
            }
        }
    }

    let mut sensors = Vec::new();
    for s in chunk.descendants().filter(|n| n.has_tag_name("sensor")) {
        let id = s.attribute("id").ok_or_else(|| err(s, "id", "a sensor without an id".into()))?.to_string();
        let label = s.attribute("label").unwrap_or("").to_string();
        if let Some(t) = s.attribute("type") {
            if t != "frame" {
                return Err(err(s, "type", format!("sensor `{id}` is of type `{t}`: only frame cameras are read")));
            }
        }
        let prop = |name: &str| -> Result<Option<f64>, InputError> {
            match s.children().find(|p| p.has_tag_name("property") && p.attribute("name") == Some(name)) {
                None => Ok(None),
                Some(p) => p
                    .attribute("value")
                    .and_then(|v| v.trim().parse::<f64>().ok())
                    .filter(|v| v.is_finite() && *v > 0.0)
                    .map(Some)
                    .ok_or_else(|| {
                        err(p, name, format!("expected a positive number, found {:?}", p.attribute("value")))
                    }),
            }
        };
        let pw = prop("pixel_width")?;
        let ph = prop("pixel_height")?;
        let ps = match (pw, ph) {
            (Some(a), Some(b)) if (a - b).abs() > 1e-9 * a => {
                return Err(err(
                    s,
                    "pixel_height",
                    format!("sensor `{id}`: pixels of {a} × {b} mm: isopipe's pixels are square"),
                ))
            }
            (Some(a), _) | (None, Some(a)) => a,
            (None, None) => {
                return Err(err(
                    s,
                    "pixel_width",
                    format!("sensor `{id}` has no pixel size: isopipe's camera is in mm"),
                ))
            }
        };
        let cals: Vec<_> = s.children().filter(|c| c.has_tag_name("calibration")).collect();
        let cal = cals
            .iter()
            .find(|c| c.attribute("class") == Some("adjusted"))
            .or_else(|| cals.first())
            .copied()
            .ok_or_else(|| err(s, "calibration", format!("sensor `{id}` has no calibration")))?;
        if let Some(t) = cal.attribute("type") {
            if t != "frame" {
                return Err(err(cal, "type", format!("a `{t}` calibration: only frame cameras are read")));
            }
        }
        let res = child(cal, "resolution")
            .or_else(|| child(s, "resolution"))
            .ok_or_else(|| err(cal, "resolution", format!("sensor `{id}` has no resolution")))?;
        let (width_px, height_px) = (attr_u32(res, "width")?, attr_u32(res, "height")?);
        let value = |tag: &str| -> Result<Option<f64>, InputError> {
            match child(cal, tag) {
                None => Ok(None),
                Some(n) => numbers(n, tag, 1).map(|v| Some(v[0])),
            }
        };
        for tag in ["k4", "p3", "p4", "b1", "b2"] {
            if let Some(v) = value(tag)? {
                if v != 0.0 {
                    let n = child(cal, tag).expect("just read");
                    return Err(err(
                        n,
                        tag,
                        format!("sensor `{id}`: {tag} = {v}: isopipe's camera has no such term, it cannot be read"),
                    ));
                }
            }
        }
        let f_px = match value("f")? {
            Some(f) => f,
            None => prop("focal_length")?
                .map(|f| f / ps)
                .ok_or_else(|| err(cal, "f", format!("sensor `{id}` has neither f nor focal_length")))?,
        };
        if f_px <= 0.0 {
            return Err(err(cal, "f", format!("focal length must be > 0, found {f_px}")));
        }
        let calibration = PixelCalibration {
            width_px,
            height_px,
            f_px,
            cx_px: value("cx")?.unwrap_or(0.0),
            cy_px: value("cy")?.unwrap_or(0.0),
            k: [value("k1")?.unwrap_or(0.0), value("k2")?.unwrap_or(0.0), value("k3")?.unwrap_or(0.0)],
            p: [value("p1")?.unwrap_or(0.0), value("p2")?.unwrap_or(0.0)],
            fit_px: 0.0,
        };
        let (camera, fit_px) = calibration.to_camera(ps).map_err(|e| err(cal, "calibration", e))?;
        sensors.push(MetashapeSensor { id, label, calibration, camera, fit_px });
    }

    let mut cameras = Vec::new();
    let mut unaligned = Vec::new();
    let cams = chunk.children().find(|n| n.has_tag_name("cameras"));
    for c in cams.iter().flat_map(|n| n.descendants()).filter(|n| n.has_tag_name("camera")) {
        let label = c.attribute("label").unwrap_or("").to_string();
        if label.is_empty() {
            return Err(err(c, "label", "a camera without a label".into()));
        }
        let sensor_id = c.attribute("sensor_id").unwrap_or("").to_string();
        if !sensors.iter().any(|s| s.id == sensor_id) {
            return Err(err(c, "sensor_id", format!("camera `{label}`: no sensor with id `{sensor_id}`")));
        }
        let Some(t) = child(c, "transform") else {
            unaligned.push(label);
            continue;
        };
        let m = numbers(t, "transform", 16)?;
        let r = Mat3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
        if (r.transpose() * r - Mat3::identity()).norm() > 1e-6 || r.determinant() < 0.0 {
            return Err(err(t, "transform", format!("camera `{label}`: the rotation part is not a rotation matrix")));
        }
        if m[12] != 0.0 || m[13] != 0.0 || m[14] != 0.0 || m[15] != 1.0 {
            return Err(err(t, "transform", format!("camera `{label}`: the last row must be 0 0 0 1")));
        }
        let pose = CameraPose {
            center_m: ch_s * (ch_r * Vec3::new(m[3], m[7], m[11])) + ch_t,
            cam_to_ground: ch_r * r * cv_flip(),
        };
        cameras.push(MetashapeCamera { label, sensor_id, pose });
    }
    let markers = markers_of_chunk(file, &doc, chunk)?;
    Ok(MetashapeCameras { sensors, cameras, unaligned, markers })
}

/// The pinned marker locations of a chunk. Errors name the line and the attribute: a location
/// of an unknown marker or camera, a missing or non-finite coordinate, a marker measured twice
/// in one camera.
fn markers_of_chunk(
    file: &Path,
    doc: &roxmltree::Document,
    chunk: roxmltree::Node,
) -> Result<Vec<ImageObservation>, InputError> {
    let err = |n: roxmltree::Node, column: &str, message: String| InputError::Field {
        file: file.to_path_buf(),
        line: doc.text_pos_at(n.range().start).row as u64,
        column: column.to_string(),
        message,
    };
    let mut labels: std::collections::HashMap<&str, &str> = std::collections::HashMap::new();
    for m in child(chunk, "markers").iter().flat_map(|n| n.children()).filter(|n| n.has_tag_name("marker")) {
        let (Some(id), Some(label)) = (m.attribute("id"), m.attribute("label")) else {
            return Err(err(m, "label", "a marker needs an id and a label".into()));
        };
        if labels.insert(id, label).is_some() {
            return Err(err(m, "id", format!("marker id `{id}` is given twice")));
        }
    }
    let mut cameras: std::collections::HashMap<&str, &str> = std::collections::HashMap::new();
    for c in child(chunk, "cameras").iter().flat_map(|n| n.descendants()).filter(|n| n.has_tag_name("camera")) {
        if let (Some(id), Some(label)) = (c.attribute("id"), c.attribute("label")) {
            cameras.insert(id, label);
        }
    }
    let mut out: Vec<ImageObservation> = Vec::new();
    let frames = child(chunk, "frames").into_iter().flat_map(|n| n.children()).filter(|n| n.has_tag_name("frame"));
    for frame in frames {
        for m in child(frame, "markers").iter().flat_map(|n| n.children()).filter(|n| n.has_tag_name("marker")) {
            let id = m.attribute("marker_id").unwrap_or("");
            let Some(label) = labels.get(id) else {
                return Err(err(m, "marker_id", format!("no marker with id `{id}` in <markers>")));
            };
            for loc in m.children().filter(|n| n.has_tag_name("location")) {
                if loc.attribute("pinned") != Some("true") {
                    continue;
                }
                let cam = loc.attribute("camera_id").unwrap_or("");
                let Some(image) = cameras.get(cam) else {
                    return Err(err(loc, "camera_id", format!("marker `{label}`: no camera with id `{cam}`")));
                };
                let coord = |a: &str| -> Result<f64, InputError> {
                    loc.attribute(a).and_then(|v| v.trim().parse::<f64>().ok()).filter(|v| v.is_finite()).ok_or_else(
                        || {
                            err(
                                loc,
                                a,
                                format!(
                                    "marker `{label}` in `{image}`: expected a finite number, found {:?}",
                                    loc.attribute(a)
                                ),
                            )
                        },
                    )
                };
                let (x, y) = (coord("x")?, coord("y")?);
                if out.iter().any(|o| o.image == *image && o.point == *label) {
                    return Err(err(loc, "camera_id", format!("marker `{label}` is measured twice in `{image}`")));
                }
                out.push(ImageObservation {
                    image: image.to_string(),
                    point: label.to_string(),
                    col_px: x,
                    row_px: y,
                    sigma_px: None,
                    source: format!("{}:{}", file.display(), doc.text_pos_at(loc.range().start).row),
                });
            }
        }
    }
    Ok(out)
}

/// The pinned marker measurements of a Metashape XML document (`[input] metashape_markers`):
/// cameras by their labels, which name the frames.
pub fn read_metashape_markers(file: &Path) -> Result<Vec<ImageObservation>, InputError> {
    let bytes = std::fs::read(file).map_err(|source| InputError::Io { file: file.to_path_buf(), source })?;
    let text = String::from_utf8(bytes).map_err(|e| InputError::file(file, format!("not valid UTF-8: {e}")))?;
    let doc = roxmltree::Document::parse(&text).map_err(|e| InputError::Line {
        file: file.to_path_buf(),
        line: e.pos().row as u64,
        message: format!("not a readable XML file: {e}"),
    })?;
    let chunk = doc
        .descendants()
        .find(|n| n.has_tag_name("chunk"))
        .ok_or_else(|| InputError::file(file, "no <chunk> element: not a Metashape document"))?;
    let out = markers_of_chunk(file, &doc, chunk)?;
    if out.is_empty() {
        return Err(InputError::file(file, "no pinned marker location: nothing measured in it"));
    }
    Ok(out)
}

/// Reads a Metashape XML cameras file.
pub fn read_metashape_xml(file: &Path) -> Result<MetashapeCameras, InputError> {
    let bytes = std::fs::read(file).map_err(|source| InputError::Io { file: file.to_path_buf(), source })?;
    let text = String::from_utf8(bytes).map_err(|e| InputError::file(file, format!("not valid UTF-8: {e}")))?;
    parse_metashape_xml(file, &text)
}

// ---------------------------------------------------------------------------------------------
// Writing

/// Builds the export of `format` and writes it atomically to `path`; returns a line saying
/// what was written.
pub fn write_export(
    format: ExportFormat,
    b: &OrientedBlock,
    output_crs: Option<&Crs>,
    path: &Path,
) -> anyhow::Result<String> {
    let (bytes, what) = match format {
        ExportFormat::Opk => {
            let (frame, what) = match (output_crs, &b.frame) {
                (Some(c), Some(f)) if !c.is_geographic() => {
                    (OpkFrame::Grid { crs: c, frame: f }, format!("in `{}`, angles to its grid", c.definition))
                }
                _ => (OpkFrame::Block, "in the block frame (local east, north, up)".to_string()),
            };
            (opk_text(b, frame).map_err(anyhow::Error::msg)?, what)
        }
        ExportFormat::Opensfm => {
            let (v, fit) = opensfm_reconstruction(b).map_err(anyhow::Error::msg)?;
            (serde_json::to_vec_pretty(&v)?, format!("brown camera, distortion misfit {fit:.4} px"))
        }
        ExportFormat::MetashapeXml => {
            let (s, fit) = metashape_xml(b).map_err(anyhow::Error::msg)?;
            (s.into_bytes(), format!("chunk = block frame, distortion misfit {fit:.4} px"))
        }
    };
    super::write_atomic(path, &bytes).map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    Ok(format!("{} images, {} points → {} ({what})", b.images.len(), b.points.len(), path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation_opk;

    /// A camera with a strong distortion: 56 px at the corners (the test camera of
    /// geometry.rs), where the two models differ most.
    fn camera(distortion: bool) -> Camera {
        let mut c = Camera::pinhole(8984, 6732, 0.006, 60.0);
        c.xp_mm = 0.012;
        c.yp_mm = -0.021;
        if distortion {
            c.k1 = -1.2e-5;
            c.k2 = 3.0e-9;
            c.p1 = 2.0e-6;
            c.p2 = -1.0e-6;
        }
        c
    }

    /// Misfit allowed between the fitted model and isopipe's (px) with that distortion.
    const FIT_PX: f64 = 0.05;

    fn block(distortion: bool) -> OrientedBlock {
        let poses = [
            (Vec3::new(10.0, -20.0, 800.0), Vec3::new(0.5, -1.2, 93.0)),
            (Vec3::new(310.0, 15.0, 805.0), Vec3::new(-2.0, 0.7, -178.0)),
            (Vec3::new(600.0, 0.0, 790.0), Vec3::new(1.0, 3.0, 181.5)),
        ];
        OrientedBlock {
            camera: camera(distortion),
            rig: Vec::new(),
            image_cameras: Vec::new(),
            images: poses
                .iter()
                .enumerate()
                .map(|(i, (c, a))| {
                    (
                        format!("IMG_{i}.tif"),
                        CameraPose { center_m: *c, cam_to_ground: rotation_opk(&a.map(f64::to_radians)) },
                    )
                })
                .collect(),
            points: vec![("p1".into(), Vec3::new(100.0, 50.0, 12.0)), ("p2".into(), Vec3::new(300.0, -40.0, 3.0))],
            frame: Some(EnuFrame { origin_lat_deg: 46.5, origin_lon_deg: 6.6, origin_h_m: 0.0 }),
            markers: [
                ("IMG_0.tif", "gcp & 1", 1234.5, 987.25),
                ("IMG_2.tif", "gcp & 1", 0.125, 6731.0),
                ("IMG_1.tif", "chk2", 4000.0, 3000.5),
            ]
            .iter()
            .map(|(image, point, col_px, row_px)| ImageObservation {
                image: image.to_string(),
                point: point.to_string(),
                col_px: *col_px,
                row_px: *row_px,
                sigma_px: None,
                source: String::new(),
            })
            .collect(),
        }
    }

    /// Pix4D's rotation written out from its documentation (R = Rx(ω)Ry(φ)Rz(κ), image → world),
    /// element by element, independent of geometry.rs.
    fn pix4d_matrix(o: f64, p: f64, k: f64) -> Mat3 {
        let (so, co) = o.sin_cos();
        let (sp, cp) = p.sin_cos();
        let (sk, ck) = k.sin_cos();
        Mat3::new(
            cp * ck,
            -cp * sk,
            sp,
            co * sk + so * sp * ck,
            co * ck - so * sp * sk,
            -so * cp,
            so * sk - co * sp * ck,
            so * ck + co * sp * sk,
            co * cp,
        )
    }

    #[test]
    fn pix4d_opk_known_values_and_extraction() {
        // The documented matrix is isopipe's R(ω,φ,κ).
        for (o, p, k) in [(10.0, 20.0, 30.0), (-3.0, 1.5, 178.0), (0.2, -0.4, -91.0)] {
            let (o, p, k) = (f64::to_radians(o), f64::to_radians(p), f64::to_radians(k));
            let r = rotation_opk(&Vec3::new(o, p, k));
            assert!((r - pix4d_matrix(o, p, k)).norm() < 1e-15);
            // Pix4D's extraction: ω = atan2(−R23, R33), φ = asin(R13), κ = atan2(−R12, R11).
            let m = pix4d_matrix(o, p, k);
            let doc = Vec3::new((-m[(1, 2)]).atan2(m[(2, 2)]), m[(0, 2)].asin(), (-m[(0, 1)]).atan2(m[(0, 0)]));
            assert!((pix4d_opk(&r) - doc).norm() < 1e-12 && (doc - Vec3::new(o, p, k)).norm() < 1e-12);
        }
        // Nadir, top of the image to the north (Pix4D: yaw 0): all angles 0. Top of the image to
        // the east (yaw 90°): κ = −90° (Pix4D's conversion note: κ = −yaw for a nadir camera).
        let top_east = Mat3::from_columns(&[-Vec3::y(), Vec3::x(), Vec3::z()]);
        assert!((pix4d_opk(&Mat3::identity())).norm() < 1e-15);
        let a = pix4d_opk(&top_east).map(f64::to_degrees);
        assert!((a - Vec3::new(0.0, 0.0, -90.0)).norm() < 1e-12, "{a:?}");
        // In isopipe's frame the camera looks down (−z) and its y axis (image top) points east.
        assert!(
            (top_east * Vec3::y() - Vec3::x()).norm() < 1e-15 && (top_east * -Vec3::z() + Vec3::z()).norm() < 1e-15
        );
    }

    #[test]
    fn opk_text_round_trip() {
        let b = block(true);
        let bytes = opk_text(&b, OpkFrame::Block).unwrap();
        let text = String::from_utf8(bytes.clone()).unwrap();
        assert!(text.starts_with("imageName X Y Z Omega Phi Kappa\nIMG_0.tif 10.000000 -20.000000 800.000000 "));
        let back = parse_opk_text(Path::new("opk.txt"), &bytes).unwrap();
        assert_eq!(back.len(), 3);
        for ((name, pose), (n2, x, a)) in b.images.iter().zip(&back) {
            assert_eq!(name, n2);
            assert!((pose.center_m - x).norm() < 1e-6);
            let r = rotation_opk(&a.map(f64::to_radians));
            assert!((r - pose.cam_to_ground).norm() < 1e-10, "{name}");
        }
        // κ of 181.5° comes back wrapped, the same rotation.
        assert!((back[2].2[2] - (181.5 - 360.0)).abs() < 1e-8);
        // Metashape's OPK export layout (comments, tabs, extra columns) reads too.
        let ms = b"# Cameras (1)\n# PhotoID, X, Y, Z, Omega, Phi, Kappa, r11\nIMG_0\t1\t2\t3\t0.1\t0.2\t0.3\t0.99\n";
        assert_eq!(parse_opk_text(Path::new("m.txt"), ms).unwrap()[0].2, Vec3::new(0.1, 0.2, 0.3));
        let e = parse_opk_text(Path::new("o.txt"), b"imageName X Y Z Omega Phi Kappa\na 1 2 3 4 5 x\n").unwrap_err();
        assert_eq!(e.to_string(), "o.txt:2: column `Kappa`: expected a finite number, found `x`");
        let mut bad = block(false);
        bad.images[0].0 = "IMG 0.tif".into();
        assert!(opk_text(&bad, OpkFrame::Block).unwrap_err().contains("spaces"));
        let wgs = Crs::wgs84();
        let f = b.frame.unwrap();
        assert!(opk_text(&b, OpkFrame::Grid { crs: &wgs, frame: &f }).unwrap_err().contains("projected"));
    }

    /// OpenSfM's projection as its documentation states it (Geometric Models: camera
    /// coordinates, `brown` model, normalised and pixel coordinates), written independently:
    /// Rodrigues' formula for the axis-angle, then the model; the pixel moved to isopipe's
    /// corner origin.
    fn opensfm_project(rec: &serde_json::Value, shot: &str, x: &Vec3) -> (f64, f64) {
        let r0 = &rec[0];
        let s = &r0["shots"][shot];
        let cam = &r0["cameras"][s["camera"].as_str().unwrap()];
        let v =
            |j: &serde_json::Value| Vec3::new(j[0].as_f64().unwrap(), j[1].as_f64().unwrap(), j[2].as_f64().unwrap());
        let (aa, t) = (v(&s["rotation"]), v(&s["translation"]));
        let th = aa.norm();
        let n = aa / th;
        let k = Mat3::new(0.0, -n[2], n[1], n[2], 0.0, -n[0], -n[1], n[0], 0.0);
        let r = Mat3::identity() + th.sin() * k + (1.0 - th.cos()) * k * k;
        let p = r * x + t;
        let (xn, yn) = (p[0] / p[2], p[1] / p[2]);
        let g = |key: &str| cam[key].as_f64().unwrap();
        let r2 = xn * xn + yn * yn;
        let dr = 1.0 + g("k1") * r2 + g("k2") * r2 * r2 + g("k3") * r2 * r2 * r2;
        let dtx = 2.0 * g("p1") * xn * yn + g("p2") * (r2 + 2.0 * xn * xn);
        let dty = 2.0 * g("p2") * xn * yn + g("p1") * (r2 + 2.0 * yn * yn);
        let u = g("focal_x") * (dr * xn + dtx) + g("c_x");
        let vv = g("focal_y") * (dr * yn + dty) + g("c_y");
        let (w, h) = (g("width"), g("height"));
        let size = w.max(h);
        // Normalised → OpenSfM pixel (origin at the centre of the top-left pixel) → corner origin.
        (u * size + (w - 1.0) / 2.0 + 0.5, vv * size + (h - 1.0) / 2.0 + 0.5)
    }

    #[test]
    fn opensfm_shot_reprojects_as_isopipe() {
        for distortion in [false, true] {
            let b = block(distortion);
            let (rec, fit) = opensfm_reconstruction(&b).unwrap();
            assert!(fit < if distortion { FIT_PX } else { 1e-12 }, "fit {fit}");
            let r0 = &rec[0];
            assert_eq!(r0["reference_lla"]["latitude"], 46.5);
            assert_eq!(r0["points"]["p1"]["coordinates"][2], 12.0);
            for (name, pose) in &b.images {
                // Ground points 790 m below the camera seen near the centre and near a corner.
                for (col, row) in [(4600.0, 3300.0), (8500.0, 400.0), (300.0, 6500.0)] {
                    let ray = b.camera.ray(&pose.cam_to_ground, col, row);
                    let g = pose.center_m + ray * (790.0 / -ray[2]);
                    let ours = b.camera.project(&pose.center_m, &pose.cam_to_ground, &g).unwrap();
                    assert!((ours.0 - col).abs() < 1e-6 && (ours.1 - row).abs() < 1e-6, "{ours:?}");
                    let theirs = opensfm_project(&rec, name, &g);
                    let d = (ours.0 - theirs.0).hypot(ours.1 - theirs.1);
                    assert!(d < if distortion { FIT_PX } else { 1e-6 }, "{name} {distortion}: {ours:?} vs {theirs:?}");
                }
            }
        }
    }

    /// Metashape's documented frame-camera projection (Appendix "Camera models"), written
    /// independently, from a camera's XML transform (camera → chunk = world) and calibration.
    fn metashape_project(pc: &PixelCalibration, transform: &[f64; 16], x: &Vec3) -> (f64, f64) {
        let m = transform;
        let r = Mat3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
        let p = r.transpose() * (x - Vec3::new(m[3], m[7], m[11]));
        let (xx, yy) = (p[0] / p[2], p[1] / p[2]);
        let r2 = xx * xx + yy * yy;
        let rad = 1.0 + pc.k[0] * r2 + pc.k[1] * r2 * r2 + pc.k[2] * r2 * r2 * r2;
        let xd = xx * rad + pc.p[0] * (r2 + 2.0 * xx * xx) + 2.0 * pc.p[1] * xx * yy;
        let yd = yy * rad + pc.p[1] * (r2 + 2.0 * yy * yy) + 2.0 * pc.p[0] * xx * yy;
        (pc.width_px as f64 * 0.5 + pc.cx_px + xd * pc.f_px, pc.height_px as f64 * 0.5 + pc.cy_px + yd * pc.f_px)
    }

    fn transforms(xml: &str) -> Vec<[f64; 16]> {
        let doc = roxmltree::Document::parse(xml).unwrap();
        doc.descendants()
            .filter(|n| n.has_tag_name("camera"))
            .map(|c| {
                let t = c.children().find(|n| n.has_tag_name("transform")).unwrap().text().unwrap();
                let v: Vec<f64> = t.split_whitespace().map(|s| s.parse().unwrap()).collect();
                v.try_into().unwrap()
            })
            .collect()
    }

    #[test]
    fn metashape_distortion_mapping_against_isopipe_at_known_points() {
        // First order: K1 = k1·c², P1 = p1·c, P2 = −p2·c (y flips), for a faint distortion.
        let mut cam = Camera::pinhole(6000, 4000, 0.004, 35.0);
        cam.k1 = 1e-8;
        cam.p1 = 1e-9;
        cam.p2 = 2e-9;
        let pc = pixel_calibration(&cam).unwrap();
        let c = 35.0f64;
        assert!((pc.k[0] / (1e-8 * c * c) - 1.0).abs() < 1e-3, "{:?}", pc.k);
        assert!((pc.p[0] / (1e-9 * c) - 1.0).abs() < 1e-3 && (pc.p[1] / (-2e-9 * c) - 1.0).abs() < 1e-3, "{:?}", pc.p);
        // Pixels: f = c / ps, principal point offset (px, y down) from xp, yp (mm, y up).
        let b = block(true);
        let pc = pixel_calibration(&b.camera).unwrap();
        assert_eq!((pc.f_px, pc.cx_px, pc.cy_px), (60.0 / 0.006, 0.012 / 0.006, 0.021 / 0.006));
        assert!(pc.fit_px < FIT_PX, "{}", pc.fit_px);
        // Known points through Metashape's formula and isopipe's projection agree.
        let (xml, _) = metashape_xml(&b).unwrap();
        let ts = transforms(&xml);
        for ((_, pose), t) in b.images.iter().zip(&ts) {
            for off in [Vec3::new(0.0, 0.0, 790.0), Vec3::new(260.0, -160.0, 800.0), Vec3::new(-300.0, 200.0, 780.0)] {
                let g = pose.center_m - off;
                let ours = b.camera.project(&pose.center_m, &pose.cam_to_ground, &g).unwrap();
                let theirs = metashape_project(&pc, t, &g);
                let d = (ours.0 - theirs.0).hypot(ours.1 - theirs.1);
                assert!(d < FIT_PX, "{ours:?} vs {theirs:?}");
            }
        }
        // Without distortion the two are the same function.
        let b0 = block(false);
        let pc0 = pixel_calibration(&b0.camera).unwrap();
        assert_eq!((pc0.k, pc0.p, pc0.fit_px), ([0.0; 3], [0.0; 2], 0.0));
        let ts0 = transforms(&metashape_xml(&b0).unwrap().0);
        let (_, pose) = &b0.images[1];
        let g = pose.center_m - Vec3::new(260.0, -160.0, 800.0);
        let ours = b0.camera.project(&pose.center_m, &pose.cam_to_ground, &g).unwrap();
        let theirs = metashape_project(&pc0, &ts0[1], &g);
        assert!((ours.0 - theirs.0).abs() < 1e-7 && (ours.1 - theirs.1).abs() < 1e-7, "{ours:?} vs {theirs:?}");
    }

    #[test]
    fn metashape_xml_round_trip() {
        for distortion in [false, true] {
            let b = block(distortion);
            let (xml, _) = metashape_xml(&b).unwrap();
            let back = parse_metashape_xml(Path::new("cams.xml"), &xml).unwrap();
            assert!(back.unaligned.is_empty());
            assert_eq!(back.cameras.len(), 3);
            for ((name, pose), c) in b.images.iter().zip(&back.cameras) {
                assert_eq!(&c.label, name);
                assert!((c.pose.center_m - pose.center_m).norm() < 1e-9);
                assert!((c.pose.cam_to_ground - pose.cam_to_ground).norm() < 1e-9);
            }
            let s = &back.sensors[0];
            let (a, e) = (&b.camera, &s.camera);
            assert_eq!((e.width_px, e.height_px, e.pixel_size_mm), (a.width_px, a.height_px, a.pixel_size_mm));
            for (x, y) in [(a.focal_mm, e.focal_mm), (a.xp_mm, e.xp_mm), (a.yp_mm, e.yp_mm)] {
                assert!((x - y).abs() < 1e-12, "{x} vs {y}");
            }
            if !distortion {
                assert_eq!([e.k1, e.k2, e.k3, e.p1, e.p2], [0.0; 5]);
            } else {
                // The distortion went through two fits (whose misfits nearly cancel): the same
                // rays to within 0.01 px.
                let mut worst: f64 = 0.0;
                for (col, row) in frame_grid(a.width_px, a.height_px) {
                    let (x, y) = a.photo_from_pixel(col, row);
                    let (u1, v1) = a.undistort(x, y);
                    let (u2, v2) = e.undistort(x, y);
                    worst = worst.max((u1 - u2).hypot(v1 - v2) / a.pixel_size_mm);
                }
                assert!(worst < 0.01, "round trip moves rays by {worst} px");
                assert!(s.fit_px < FIT_PX, "{}", s.fit_px);
                for (x, y) in [(a.k1, e.k1), (a.k2, e.k2), (a.p1, e.p1), (a.p2, e.p2)] {
                    assert!((y / x - 1.0).abs() < 1e-3, "{x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn metashape_import_chunk_transform_groups_and_unaligned() {
        // Real files: groups of cameras, unaligned cameras, a chunk transform with scale.
        let xml = r#"<?xml version="1.0" encoding="UTF-8"?>
<document version="2.0.0">
  <chunk label="Chunk 1" enabled="true">
    <sensors next_id="1">
      <sensor id="0" label="s" type="frame">
        <resolution width="4000" height="3000"/>
        <property name="pixel_width" value="0.005"/>
        <property name="pixel_height" value="0.005"/>
        <property name="focal_length" value="20"/>
        <calibration type="frame" class="initial"><resolution width="4000" height="3000"/><f>3900</f></calibration>
        <calibration type="frame" class="adjusted"><resolution width="4000" height="3000"/><f>4010.5</f><cx>-3.5</cx><cy>7.25</cy></calibration>
      </sensor>
    </sensors>
    <cameras next_id="3" next_group_id="1">
      <group id="0" label="g">
        <camera id="0" sensor_id="0" label="A"><transform>1 0 0 10 0 -1 0 20 0 0 -1 30 0 0 0 1</transform></camera>
      </group>
      <camera id="1" sensor_id="0" label="B"/>
    </cameras>
    <transform><rotation locked="false">0 -1 0 1 0 0 0 0 1</rotation><translation locked="false">100 200 300</translation><scale locked="true">2</scale></transform>
  </chunk>
</document>"#;
        let m = parse_metashape_xml(Path::new("c.xml"), xml).unwrap();
        assert_eq!(m.unaligned, ["B"]);
        let s = &m.sensors[0];
        assert_eq!(s.calibration.f_px, 4010.5, "the adjusted calibration");
        assert!((s.camera.focal_mm - 4010.5 * 0.005).abs() < 1e-12);
        assert!((s.camera.xp_mm + 3.5 * 0.005).abs() < 1e-15 && (s.camera.yp_mm + 7.25 * 0.005).abs() < 1e-15);
        let a = &m.cameras[0];
        // Camera → chunk is diag(1, −1, −1), a nadir camera in isopipe's frame; the chunk turns by
        // 90° about z, scales by 2 and shifts.
        let rz = Mat3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        assert!(
            (a.pose.center_m - (2.0 * rz * Vec3::new(10.0, 20.0, 30.0) + Vec3::new(100.0, 200.0, 300.0))).norm()
                < 1e-12
        );
        assert!((a.pose.cam_to_ground - rz).norm() < 1e-15);
    }

    #[test]
    fn metashape_import_errors_name_line_and_element() {
        let base = |cal: &str, cam: &str| {
            format!(
                "<document>\n<chunk>\n<sensors>\n<sensor id=\"0\" type=\"frame\">\n<property name=\"pixel_width\" value=\"0.004\"/>\n\
                 <calibration type=\"frame\" class=\"adjusted\">\n<resolution width=\"100\" height=\"80\"/>\n{cal}\n</calibration>\n\
                 </sensor>\n</sensors>\n<cameras>\n{cam}\n</cameras>\n</chunk>\n</document>\n"
            )
        };
        let e = |t: String| parse_metashape_xml(Path::new("c.xml"), &t).unwrap_err().to_string();
        assert_eq!(
            e(base("<f>100</f>\n<b1>0.5</b1>", "")),
            "c.xml:9: column `b1`: sensor `0`: b1 = 0.5: isopipe's camera has no such term, it cannot be read"
        );
        assert_eq!(e(base("<f>abc</f>", "")), "c.xml:8: column `f`: expected numbers, found `abc`");
        assert_eq!(
            e(base("<f>100</f>", "<camera label=\"A\" sensor_id=\"0\"><transform>1 0 0</transform></camera>")),
            "c.xml:13: column `transform`: expected 16 numbers, found 3"
        );
        assert!(e(base(
            "<f>100</f>",
            "<camera label=\"A\" sensor_id=\"0\"><transform>2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1</transform></camera>"
        ))
        .contains("not a rotation matrix"));
        assert!(e(base("<f>100</f>", "<camera label=\"A\" sensor_id=\"7\"/>")).contains("no sensor with id `7`"));
        assert!(e("<document><chunk".into()).starts_with("c.xml:1: not a readable XML file"));
        assert!(e("<document/>".into()).contains("no <chunk> element"));
        let no_px = "<document><chunk><sensors><sensor id=\"0\"><calibration><resolution width=\"1\" height=\"1\"/><f>1</f></calibration></sensor></sensors></chunk></document>";
        assert!(e(no_px.into()).contains("has no pixel size"));
        // Distortion too strong to invert over the frame.
        assert!(e(base("<f>10</f>\n<k1>-5</k1>", "")).contains("cannot be inverted"));
    }

    #[test]
    fn metashape_markers_round_trip_and_only_pinned_locations_are_read() {
        let b = block(false);
        let (xml, _) = metashape_xml(&b).unwrap();
        let back = parse_metashape_xml(Path::new("m.xml"), &xml).unwrap();
        let key = |o: &ImageObservation| (o.image.clone(), o.point.clone(), o.col_px.to_bits(), o.row_px.to_bits());
        let mut a: Vec<_> = b.markers.iter().map(key).collect();
        let mut e: Vec<_> = back.markers.iter().map(key).collect();
        a.sort();
        e.sort();
        assert_eq!(a, e, "the markers read back bit for bit");
        // Through the file reader as well.
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("m.xml"), &xml).unwrap();
        assert_eq!(read_metashape_markers(&d.path().join("m.xml")).unwrap().len(), 3);
        // The structure of Metashape's own export: a group of cameras, Metashape's projections
        // (unpinned) beside an operator's measurement (pinned).
        let doc = r#"<?xml version="1.0" encoding="UTF-8"?>
<document version="1.5.0">
  <chunk label="Chunk 1" enabled="true">
    <cameras next_id="182" next_group_id="1">
      <group id="0" label="Flight 1" type="folder">
        <camera id="180" sensor_id="0" label="DSC_0180"/>
        <camera id="181" sensor_id="0" label="DSC_0181"/>
      </group>
    </cameras>
    <markers next_id="2" next_group_id="0">
      <marker id="1" label="point 1"/>
    </markers>
    <frames next_id="1">
      <frame id="0">
        <markers>
          <marker marker_id="1">
            <location camera_id="180" pinned="true" x="4278" y="2187.5"/>
            <location camera_id="181" pinned="false" x="2094.91284" y="1827.61914"/>
          </marker>
        </markers>
      </frame>
    </frames>
  </chunk>
</document>
"#;
        std::fs::write(d.path().join("ms.xml"), doc).unwrap();
        let m = read_metashape_markers(&d.path().join("ms.xml")).unwrap();
        assert_eq!(m.len(), 1);
        assert_eq!(
            (m[0].image.as_str(), m[0].point.as_str(), m[0].col_px, m[0].row_px),
            ("DSC_0180", "point 1", 4278.0, 2187.5)
        );
        assert_eq!(m[0].source, format!("{}:17", d.path().join("ms.xml").display()));
        // Errors name the line and the attribute.
        let bad = |from: &str, to: &str| {
            std::fs::write(d.path().join("bad.xml"), doc.replace(from, to)).unwrap();
            read_metashape_markers(&d.path().join("bad.xml")).unwrap_err().to_string()
        };
        let f = d.path().join("bad.xml").display().to_string();
        assert_eq!(
            bad(r#"x="4278""#, r#"x="nan""#),
            format!(
                r#"{f}:17: column `x`: marker `point 1` in `DSC_0180`: expected a finite number, found Some("nan")"#
            )
        );
        assert_eq!(
            bad(r#"camera_id="180" pinned"#, r#"camera_id="7" pinned"#),
            format!("{f}:17: column `camera_id`: marker `point 1`: no camera with id `7`")
        );
        assert_eq!(
            bad(r#"marker marker_id="1""#, r#"marker marker_id="4""#),
            format!("{f}:16: column `marker_id`: no marker with id `4` in <markers>")
        );
        assert!(
            bad(r#"pinned="true""#, r#"pinned="false""#).ends_with("no pinned marker location: nothing measured in it")
        );
        assert!(bad(r#"<location camera_id="181" pinned="false""#, r#"<location camera_id="180" pinned="true""#)
            .contains("marker `point 1` is measured twice in `DSC_0180`"));
    }

    #[test]
    fn metashape_import_never_panics_on_garbage() {
        use proptest::prelude::*;
        let (xml, _) = metashape_xml(&block(true)).unwrap();
        proptest!(ProptestConfig::with_cases(64), |(cut in 0usize..2000, byte in any::<u8>())| {
            let mut b = xml.clone().into_bytes();
            let i = cut.min(b.len() - 1);
            b[i] = byte;
            if let Ok(t) = String::from_utf8(b) {
                let _ = parse_metashape_xml(Path::new("c.xml"), &t);
            }
        });
    }

    #[test]
    fn write_export_writes_each_format() {
        let d = tempfile::tempdir().unwrap();
        let b = block(true);
        for (f, name) in
            [(ExportFormat::Opk, "o.txt"), (ExportFormat::Opensfm, "r.json"), (ExportFormat::MetashapeXml, "c.xml")]
        {
            let p = d.path().join(name);
            let line = write_export(f, &b, None, &p).unwrap();
            assert!(line.starts_with("3 images, 2 points"), "{line}");
            assert!(std::fs::metadata(&p).unwrap().len() > 100);
        }
        let r = read_metashape_xml(&d.path().join("c.xml")).unwrap();
        assert_eq!(r.cameras.len(), 3);
    }
}
