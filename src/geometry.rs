//! Geometry conventions of isopipe, written once. Every other module goes through these
//! functions; nothing else builds a rotation matrix from angles or converts pixels.
//!
//! * `R(ω,φ,κ) = Rx(ω)·Ry(φ)·Rz(κ)` maps camera-frame vectors to the ground frame:
//!   `X_G = X_o + λ R v`. Camera frame: x right, y up in the image, z towards the viewer.
//! * Boresight: `R_c^G = R_b^G · R_c^b(Δω,Δφ,Δκ)` with the same `R(·)`.
//! * Lever arm `P` (the paper's P_G): from the perspective centre to the POS reference point,
//!   in the camera frame: `X_pos = X_o + R_c^G · P`.
//! * POS attitude as `omega,phi,kappa` (R_b^G = R(ω,φ,κ)) or as `roll,pitch,heading` of a NED
//!   body in a local ENU ground frame: `R_b^G = T_ENU←NED · Rz(heading)·Ry(pitch)·Rx(roll)`.
//! * Pixels `(col,row)`, origin at the top-left corner of the top-left pixel, row down.
//!   Photo coordinates (mm, principal point at the origin):
//!   `x = (col − W/2)·ps − xp`, `y = (H/2 − row)·ps − yp`.
//! * Distortion: Brown–Conrady in photo coordinates, subtracted (paper Eq. 1):
//!   `v = [x − dist_x(x,y), y − dist_y(x,y), −c]`.
//!
//! Angles are radians inside the program and degrees in files.

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

pub type Vec3 = Vector3<f64>;
pub type Mat3 = Matrix3<f64>;

pub const ARCSEC_PER_RAD: f64 = 180.0 * 3600.0 / std::f64::consts::PI;

/// Elementary rotation about x (active, right-handed).
pub fn rot_x(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}
pub fn rot_y(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}
pub fn rot_z(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}
/// `rot_z(π)` exactly (no 1e-16 residue): a half turn about z.
pub fn half_turn_z() -> Mat3 {
    Mat3::new(-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0)
}
fn d_rot_x(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::new(0.0, 0.0, 0.0, 0.0, -s, -c, 0.0, c, -s)
}
fn d_rot_y(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::new(-s, 0.0, c, 0.0, 0.0, 0.0, -c, 0.0, -s)
}
fn d_rot_z(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::new(-s, -c, 0.0, c, -s, 0.0, 0.0, 0.0, 0.0)
}

/// `R(ω,φ,κ) = Rx(ω)·Ry(φ)·Rz(κ)`, angles in radians.
pub fn rotation_opk(opk: &Vec3) -> Mat3 {
    rot_x(opk[0]) * rot_y(opk[1]) * rot_z(opk[2])
}

/// The three partial derivatives `∂R/∂ω, ∂R/∂φ, ∂R/∂κ`.
pub fn rotation_opk_derivatives(opk: &Vec3) -> [Mat3; 3] {
    let (rx, ry, rz) = (rot_x(opk[0]), rot_y(opk[1]), rot_z(opk[2]));
    [d_rot_x(opk[0]) * ry * rz, rx * d_rot_y(opk[1]) * rz, rx * ry * d_rot_z(opk[2])]
}

/// Inverse of [`rotation_opk`]: angles with φ in [−90°, 90°] and ω, κ in (−180°, 180°].
/// At φ = ±90° only ω ± κ is defined: κ = 0 there, so that the angles still give `r`.
pub fn opk_from_rotation(r: &Mat3) -> Vec3 {
    // R = Rx Ry Rz: r02 = sin φ, r12 = −sin ω cos φ, r22 = cos ω cos φ,
    // r01 = −cos φ sin κ, r00 = cos φ cos κ.
    let cos_phi = r[(0, 0)].hypot(r[(0, 1)]);
    let phi = r[(0, 2)].clamp(-1.0, 1.0).asin();
    if cos_phi < 1e-12 {
        // Gimbal lock: with κ = 0, r11 = cos ω and r21 = sin ω for either sign of φ.
        return Vec3::new(r[(2, 1)].atan2(r[(1, 1)]), phi, 0.0);
    }
    let omega = (-r[(1, 2)]).atan2(r[(2, 2)]);
    let kappa = (-r[(0, 1)]).atan2(r[(0, 0)]);
    Vec3::new(omega, phi, kappa)
}

/// `∂(ω,φ,κ)/∂δ` at the angles `opk`, for a right perturbation `R(ω,φ,κ)·exp(δ)`: turns the
/// covariance of a rotation estimated on the manifold into that of its three angles. `None`
/// within 0.06° of gimbal lock (φ = ±90°), where the angles have no σ of their own.
pub fn opk_from_right_perturbation(opk: &Vec3) -> Option<Mat3> {
    let r = rotation_opk(opk);
    let d = rotation_opk_derivatives(opk);
    // Column j: the right perturbation that a unit change of angle j makes.
    let m =
        Mat3::from_columns(&[vee(&(r.transpose() * d[0])), vee(&(r.transpose() * d[1])), vee(&(r.transpose() * d[2]))]);
    if m.determinant().abs() < 1e-3 {
        return None;
    }
    m.try_inverse()
}

/// Wraps an angle to (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI {
        w -= two_pi;
    }
    w
}

/// Wraps an angle to [0, 2π): the way boresight κ near 180° is reported.
pub fn wrap_two_pi(a: f64) -> f64 {
    a.rem_euclid(2.0 * std::f64::consts::PI)
}

/// T_ENU←NED: swaps north/east and flips down to up.
pub fn enu_from_ned() -> Mat3 {
    Mat3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

/// `R_b^G` of a NED body (x forward, y right, z down) in a local ENU frame.
pub fn rotation_rph(roll: f64, pitch: f64, heading: f64) -> Mat3 {
    enu_from_ned() * rot_z(heading) * rot_y(pitch) * rot_x(roll)
}

/// Body-frame axes of the three angle rotations of [`rotation_opk`] (columns for ω, φ, κ):
/// `R(a + δa) ≈ R(a)·exp([J·δa]×)`. Turns per-angle σ into the covariance of the body-frame
/// rotation vector that the attitude residual uses: `Σ = J·diag(σ²)·Jᵀ`.
pub fn opk_angle_axes_body(opk: &Vec3) -> Mat3 {
    let (ry, rz) = (rot_y(opk[1]), rot_z(opk[2]));
    let c0 = rz.transpose() * ry.transpose() * Vec3::x();
    let c1 = rz.transpose() * Vec3::y();
    Mat3::from_columns(&[c0, c1, Vec3::z()])
}

/// Body-frame axes of the three angle rotations of [`rotation_rph`] (columns for roll, pitch,
/// heading), as [`opk_angle_axes_body`].
pub fn rph_angle_axes_body(roll: f64, pitch: f64) -> Mat3 {
    let (rx, ry) = (rot_x(roll), rot_y(pitch));
    let c1 = rx.transpose() * Vec3::y();
    let c2 = rx.transpose() * ry.transpose() * Vec3::z();
    Mat3::from_columns(&[Vec3::x(), c1, c2])
}

/// Inverse of [`rotation_rph`].
pub fn rph_from_rotation(r: &Mat3) -> Vec3 {
    // Rz(h)Ry(p)Rx(r) = T^T R; standard ZYX extraction.
    let m = enu_from_ned().transpose() * r;
    let pitch = (-m[(2, 0)]).clamp(-1.0, 1.0).asin();
    let roll = m[(2, 1)].atan2(m[(2, 2)]);
    let heading = m[(1, 0)].atan2(m[(0, 0)]);
    Vec3::new(roll, pitch, heading)
}

/// Skew-symmetric matrix `[v]×`.
pub fn skew(v: &Vec3) -> Mat3 {
    Mat3::new(0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0)
}

/// Rotation vector (axis·angle) of a rotation matrix: the log map. Wrap-around free.
/// Accurate near the identity (where `acos` of the trace loses half the digits) and near π.
pub fn log_so3(r: &Mat3) -> Vec3 {
    let s = vee(&(0.5 * (r - r.transpose())));
    let sin_t = s.norm();
    let cos_t = 0.5 * (r.trace() - 1.0);
    let theta = sin_t.atan2(cos_t);
    if theta < 1e-4 {
        // θ/sinθ = 1 + θ²/6 + O(θ⁴)
        return s * (1.0 + theta * theta / 6.0);
    }
    if theta < std::f64::consts::PI - 1e-3 {
        return s * (theta / sin_t);
    }
    // Near π the antisymmetric part vanishes: take the axis from R + I = 2 n nᵀ + O(π − θ)
    // and its sign from the antisymmetric part (symmetrised, so
    // the O(π − θ) antisymmetric term does not tilt the axis).
    let b = 0.5 * (r + r.transpose()) + Mat3::identity();
    let mut best = 0;
    for j in 1..3 {
        if b.column(j).norm() > b.column(best).norm() {
            best = j;
        }
    }
    let mut n: Vec3 = b.column(best).normalize();
    if n.dot(&s) < 0.0 {
        n = -n;
    }
    n * theta
}

/// Rotation matrix of a rotation vector: the exp map.
pub fn exp_so3(v: &Vec3) -> Mat3 {
    Rotation3::from_scaled_axis(*v).into_inner()
}

/// Inverse of the right Jacobian of SO(3) at `phi`: maps a right perturbation `δ` of
/// `exp(phi)` to the change of `log`, `log(exp(phi)·exp(δ)) ≈ phi + J_r⁻¹(phi)·δ`.
pub fn so3_right_jacobian_inv(phi: &Vec3) -> Mat3 {
    let theta = phi.norm();
    let k = skew(phi);
    if theta < 1e-8 {
        return Mat3::identity() + 0.5 * k + k * k / 12.0;
    }
    let coeff = 1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin());
    Mat3::identity() + 0.5 * k + coeff * k * k
}

/// Vee of a skew-symmetric matrix.
pub fn vee(m: &Mat3) -> Vec3 {
    Vec3::new(0.5 * (m[(2, 1)] - m[(1, 2)]), 0.5 * (m[(0, 2)] - m[(2, 0)]), 0.5 * (m[(1, 0)] - m[(0, 1)]))
}

/// Exterior orientation of one exposure: perspective centre `X_o` and `R_c^G`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraPose {
    pub center_m: Vec3,
    pub cam_to_ground: Mat3,
}

impl CameraPose {
    /// Direct georeferencing of one exposure (paper Eq. 2 and 3 solved for the EOP):
    /// `R_c^G = R_b^G · R_c^b`, `X_o = X_pos − R_c^G · P`.
    pub fn from_pos(pos_m: &Vec3, body_to_ground: &Mat3, lever_arm_m: &Vec3, cam_to_body: &Mat3) -> Self {
        let cam_to_ground = body_to_ground * cam_to_body;
        Self { center_m: pos_m - cam_to_ground * lever_arm_m, cam_to_ground }
    }

    /// The POS position and attitude this pose implies for given mounting parameters.
    pub fn to_pos(&self, lever_arm_m: &Vec3, cam_to_body: &Mat3) -> (Vec3, Mat3) {
        (self.center_m + self.cam_to_ground * lever_arm_m, self.cam_to_ground * cam_to_body.transpose())
    }
}

/// Interior orientation of a frame camera (paper Eq. 1), lengths in mm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    pub width_px: u32,
    pub height_px: u32,
    pub pixel_size_mm: f64,
    pub focal_mm: f64,
    #[serde(default)]
    pub xp_mm: f64,
    #[serde(default)]
    pub yp_mm: f64,
    #[serde(default)]
    pub k1: f64,
    #[serde(default)]
    pub k2: f64,
    #[serde(default)]
    pub k3: f64,
    #[serde(default)]
    pub p1: f64,
    #[serde(default)]
    pub p2: f64,
}

/// Names of the IOP in the order of [`Camera::iop_vector`].
pub const IOP_NAMES: [&str; 8] = ["c", "xp", "yp", "k1", "k2", "k3", "p1", "p2"];

impl Camera {
    /// A camera without distortion, the principal point at the frame centre.
    pub fn pinhole(width_px: u32, height_px: u32, pixel_size_mm: f64, focal_mm: f64) -> Self {
        Self {
            width_px,
            height_px,
            pixel_size_mm,
            focal_mm,
            xp_mm: 0.0,
            yp_mm: 0.0,
            k1: 0.0,
            k2: 0.0,
            k3: 0.0,
            p1: 0.0,
            p2: 0.0,
        }
    }

    pub fn iop_vector(&self) -> [f64; 8] {
        [self.focal_mm, self.xp_mm, self.yp_mm, self.k1, self.k2, self.k3, self.p1, self.p2]
    }
    pub fn set_iop_vector(&mut self, v: &[f64; 8]) {
        self.focal_mm = v[0];
        self.xp_mm = v[1];
        self.yp_mm = v[2];
        self.k1 = v[3];
        self.k2 = v[4];
        self.k3 = v[5];
        self.p1 = v[6];
        self.p2 = v[7];
    }

    /// Pixel `(col,row)` to photo coordinates (mm, principal point at the origin).
    pub fn photo_from_pixel(&self, col: f64, row: f64) -> (f64, f64) {
        photo_from_pixel(self.width_px, self.height_px, self.pixel_size_mm, self.xp_mm, self.yp_mm, col, row)
    }

    /// Photo coordinates (mm) to pixel `(col,row)`.
    pub fn pixel_from_photo(&self, x: f64, y: f64) -> (f64, f64) {
        let col = (x + self.xp_mm) / self.pixel_size_mm + self.width_px as f64 / 2.0;
        let row = self.height_px as f64 / 2.0 - (y + self.yp_mm) / self.pixel_size_mm;
        (col, row)
    }

    /// Brown–Conrady distortion `(dist_x, dist_y)` at photo coordinates `(x, y)`.
    pub fn distortion(&self, x: f64, y: f64) -> (f64, f64) {
        distortion(&self.iop_vector(), x, y)
    }

    /// Undistorted (ideal) photo coordinates of a measured point: `x − dist_x`.
    pub fn undistort(&self, x: f64, y: f64) -> (f64, f64) {
        let (dx, dy) = self.distortion(x, y);
        (x - dx, y - dy)
    }

    /// Inverse of [`Camera::undistort`] by fixed-point iteration: the photo coordinates whose
    /// undistorted position is `(xu, yu)`.
    pub fn distort(&self, xu: f64, yu: f64) -> (f64, f64) {
        let (mut x, mut y) = (xu, yu);
        for _ in 0..20 {
            let (dx, dy) = self.distortion(x, y);
            let (nx, ny) = (xu + dx, yu + dy);
            let done = (nx - x).abs() + (ny - y).abs() < 1e-12;
            x = nx;
            y = ny;
            if done {
                break;
            }
        }
        (x, y)
    }

    /// Projects a ground point with camera pose `(X_o, R_c^G)` to pixel coordinates. `None`
    /// when the point is behind the camera.
    pub fn project(&self, x_o: &Vec3, cam_to_ground: &Mat3, x_g: &Vec3) -> Option<(f64, f64)> {
        let d = cam_to_ground.transpose() * (x_g - x_o);
        if d[2] >= 0.0 {
            return None;
        }
        let xu = -self.focal_mm * d[0] / d[2];
        let yu = -self.focal_mm * d[1] / d[2];
        let (x, y) = self.distort(xu, yu);
        Some(self.pixel_from_photo(x, y))
    }

    /// Unit ray in the ground frame through pixel `(col,row)`.
    pub fn ray(&self, cam_to_ground: &Mat3, col: f64, row: f64) -> Vec3 {
        let (x, y) = self.photo_from_pixel(col, row);
        let (xu, yu) = self.undistort(x, y);
        (cam_to_ground * Vec3::new(xu, yu, -self.focal_mm)).normalize()
    }

    pub fn contains_pixel(&self, col: f64, row: f64) -> bool {
        col >= 0.0 && row >= 0.0 && col <= self.width_px as f64 && row <= self.height_px as f64
    }
}

/// Pixel to photo coordinates with explicit parameters (used by the adjustment, where xp, yp
/// are unknowns).
pub fn photo_from_pixel(w: u32, h: u32, ps: f64, xp: f64, yp: f64, col: f64, row: f64) -> (f64, f64) {
    ((col - w as f64 / 2.0) * ps - xp, (h as f64 / 2.0 - row) * ps - yp)
}

/// Brown–Conrady distortion for IOP vector `[c, xp, yp, k1, k2, k3, p1, p2]` at photo
/// coordinates (relative to the principal point).
pub fn distortion(iop: &[f64; 8], x: f64, y: f64) -> (f64, f64) {
    let (k1, k2, k3, p1, p2) = (iop[3], iop[4], iop[5], iop[6], iop[7]);
    let r2 = x * x + y * y;
    let radial = k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
    (x * radial + p1 * (r2 + 2.0 * x * x) + 2.0 * p2 * x * y, y * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * y * y))
}

/// Partial derivatives of the distortion: `[[∂dx/∂x, ∂dx/∂y], [∂dy/∂x, ∂dy/∂y]]` and
/// `∂(dx,dy)/∂(k1,k2,k3,p1,p2)`.
pub fn distortion_derivatives(iop: &[f64; 8], x: f64, y: f64) -> ([[f64; 2]; 2], [[f64; 5]; 2]) {
    let (k1, k2, k3, p1, p2) = (iop[3], iop[4], iop[5], iop[6], iop[7]);
    let r2 = x * x + y * y;
    let radial = k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
    let dradial_dr2 = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r2 * r2;
    let dxdx = radial + x * dradial_dr2 * 2.0 * x + p1 * 6.0 * x + 2.0 * p2 * y;
    let dxdy = x * dradial_dr2 * 2.0 * y + p1 * 2.0 * y + 2.0 * p2 * x;
    let dydx = y * dradial_dr2 * 2.0 * x + 2.0 * p1 * y + p2 * 2.0 * x;
    let dydy = radial + y * dradial_dr2 * 2.0 * y + 2.0 * p1 * x + p2 * 6.0 * y;
    let d_coef = [
        [x * r2, x * r2 * r2, x * r2 * r2 * r2, r2 + 2.0 * x * x, 2.0 * x * y],
        [y * r2, y * r2 * r2, y * r2 * r2 * r2, 2.0 * x * y, r2 + 2.0 * y * y],
    ];
    ([[dxdx, dxdy], [dydx, dydy]], d_coef)
}

/// WGS84 ellipsoid.
pub const WGS84_A: f64 = 6_378_137.0;
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;

/// Geodetic (lat, lon in radians, ellipsoidal height in m) to ECEF (m).
pub fn ecef_from_geodetic(lat: f64, lon: f64, h: f64) -> Vec3 {
    let e2 = WGS84_F * (2.0 - WGS84_F);
    let (slat, clat) = lat.sin_cos();
    let (slon, clon) = lon.sin_cos();
    let n = WGS84_A / (1.0 - e2 * slat * slat).sqrt();
    Vec3::new((n + h) * clat * clon, (n + h) * clat * slon, (n * (1.0 - e2) + h) * slat)
}

/// ECEF to geodetic (Bowring's iteration, converged to well below a millimetre).
pub fn geodetic_from_ecef(p: &Vec3) -> (f64, f64, f64) {
    let e2 = WGS84_F * (2.0 - WGS84_F);
    let lon = p[1].atan2(p[0]);
    let rho = (p[0] * p[0] + p[1] * p[1]).sqrt();
    let mut lat = p[2].atan2(rho * (1.0 - e2));
    let mut h = 0.0;
    for _ in 0..10 {
        let s = lat.sin();
        let n = WGS84_A / (1.0 - e2 * s * s).sqrt();
        h = rho / lat.cos() - n;
        lat = p[2].atan2(rho * (1.0 - e2 * n / (n + h)));
    }
    (lat, lon, h)
}

/// A local tangent-plane ENU frame at a geodetic origin.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnuFrame {
    pub origin_lat_deg: f64,
    pub origin_lon_deg: f64,
    pub origin_h_m: f64,
}

impl EnuFrame {
    fn enu_from_ecef_rotation(&self) -> Mat3 {
        let (sl, cl) = self.origin_lat_deg.to_radians().sin_cos();
        let (so, co) = self.origin_lon_deg.to_radians().sin_cos();
        Mat3::new(-so, co, 0.0, -sl * co, -sl * so, cl, cl * co, cl * so, sl)
    }
    fn origin_ecef(&self) -> Vec3 {
        ecef_from_geodetic(self.origin_lat_deg.to_radians(), self.origin_lon_deg.to_radians(), self.origin_h_m)
    }
    /// Geodetic (degrees, m) to local ENU (m).
    pub fn enu_from_geodetic(&self, lat_deg: f64, lon_deg: f64, h_m: f64) -> Vec3 {
        let p = ecef_from_geodetic(lat_deg.to_radians(), lon_deg.to_radians(), h_m);
        self.enu_from_ecef_rotation() * (p - self.origin_ecef())
    }
    /// Local ENU (m) to geodetic (degrees, m).
    pub fn geodetic_from_enu(&self, enu: &Vec3) -> (f64, f64, f64) {
        let p = self.origin_ecef() + self.enu_from_ecef_rotation().transpose() * enu;
        let (lat, lon, h) = geodetic_from_ecef(&p);
        (lat.to_degrees(), lon.to_degrees(), h)
    }
    /// `R_{this←local}`: turns vectors given in the local ENU frame at `(lat, lon)` into this
    /// frame's axes. Attitude tags refer to the local level at each exposure, which departs from
    /// the level at this frame's origin by about 32″ per km (meridian convergence and the turn
    /// of the vertical).
    pub fn rotation_from_enu_at(&self, lat_deg: f64, lon_deg: f64) -> Mat3 {
        let local = EnuFrame { origin_lat_deg: lat_deg, origin_lon_deg: lon_deg, origin_h_m: 0.0 };
        self.enu_from_ecef_rotation() * local.enu_from_ecef_rotation().transpose()
    }
}

/// Multi-ray least-squares intersection: the point minimising the sum of squared
/// perpendicular distances to rays `(origin, unit direction)`, each weighted. Returns the point
/// and the normal matrix `Σ w (I − u uᵀ)` (its inverse is the covariance when the weights are
/// inverse variances of the perpendicular distance). `None` when the rays are (near) parallel.
pub fn intersect_rays(rays: &[(Vec3, Vec3, f64)]) -> Option<(Vec3, Mat3)> {
    if rays.len() < 2 {
        return None;
    }
    let mut n = Mat3::zeros();
    let mut b = Vec3::zeros();
    for (o, u, w) in rays {
        let p = Mat3::identity() - u * u.transpose();
        n += *w * p;
        b += *w * (p * o);
    }
    let eig = n.symmetric_eigenvalues();
    let (mn, mx) = (eig.min(), eig.max());
    if !(mn > 1e-12 * mx) {
        return None;
    }
    let x = n.cholesky()?.solve(&b);
    Some((x, n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx_eq::*;
    use proptest::prelude::*;

    mod approx_eq {
        pub fn close(a: f64, b: f64, tol: f64) -> bool {
            (a - b).abs() <= tol
        }
    }

    #[test]
    fn rotation_known_value_from_scipy() {
        // scipy.spatial.transform.Rotation.from_euler('XYZ', [10, 20, 30], degrees=True)
        // .as_matrix() (intrinsic x-y-z = Rx·Ry·Rz), computed independently.
        let expected = [
            [0.813797681349374, -0.469846310392954, 0.342020143325669],
            [0.543838142482326, 0.823172944645501, -0.163175911166535],
            [-0.204874128702862, 0.318795777597168, 0.925416578398323],
        ];
        let r = rotation_opk(&Vec3::new(10f64.to_radians(), 20f64.to_radians(), 30f64.to_radians()));
        for i in 0..3 {
            for j in 0..3 {
                assert!(close(r[(i, j)], expected[i][j], 1e-12), "R[{i}{j}] = {}", r[(i, j)]);
            }
        }
    }

    #[test]
    fn angle_axes_are_the_derivatives_of_the_body_rotation_vector() {
        // R(a)ᵀ·R(a + h·e_i) = exp(h·J·e_i + O(h²)): central differences of the log map.
        let h = 1e-6;
        let a = Vec3::new(0.3, -1.1, 2.4);
        let j = opk_angle_axes_body(&a);
        let rph = |v: &Vec3| rotation_rph(v[0], v[1], v[2]);
        let jr = rph_angle_axes_body(a[0], a[1]);
        for i in 0..3 {
            let mut d = Vec3::zeros();
            d[i] = h;
            let fd = (log_so3(&(rotation_opk(&a).transpose() * rotation_opk(&(a + d))))
                - log_so3(&(rotation_opk(&a).transpose() * rotation_opk(&(a - d)))))
                / (2.0 * h);
            assert!((fd - j.column(i)).norm() < 1e-8, "opk column {i}: {fd:?} vs {:?}", j.column(i));
            let fd = (log_so3(&(rph(&a).transpose() * rph(&(a + d))))
                - log_so3(&(rph(&a).transpose() * rph(&(a - d)))))
                / (2.0 * h);
            assert!((fd - jr.column(i)).norm() < 1e-8, "rph column {i}: {fd:?} vs {:?}", jr.column(i));
        }
        // Level: the axes are the body axes (heading about body z, down).
        assert!((rph_angle_axes_body(0.0, 0.0) - Mat3::identity()).norm() < 1e-15);
    }

    #[test]
    fn kappa_rotates_camera_x_towards_ground_y() {
        let r = rotation_opk(&Vec3::new(0.0, 0.0, 90f64.to_radians()));
        let v = r * Vec3::new(1.0, 0.0, 0.0);
        assert!((v - Vec3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn rph_heading_east_points_body_x_to_east() {
        let r = rotation_rph(0.0, 0.0, 90f64.to_radians());
        assert!((r * Vec3::x() - Vec3::x()).norm() < 1e-12, "forward is east");
        assert!((r * Vec3::z() + Vec3::z()).norm() < 1e-12, "body down is ground down");
        let r0 = rotation_rph(0.0, 0.0, 0.0);
        assert!((r0 * Vec3::x() - Vec3::y()).norm() < 1e-12, "heading 0 flies north");
        // Positive pitch raises the nose.
        let rp = rotation_rph(0.0, 10f64.to_radians(), 0.0);
        assert!((rp * Vec3::x())[2] > 0.0);
    }

    #[test]
    fn wrap_helpers() {
        assert!(close(wrap_pi(3.0 * std::f64::consts::PI), std::f64::consts::PI, 1e-12));
        assert!(close(wrap_pi(-0.1), -0.1, 1e-15));
        assert!(close(wrap_two_pi(-0.1), 2.0 * std::f64::consts::PI - 0.1, 1e-12));
    }

    #[test]
    fn gimbal_lock_angles_still_give_the_rotation_and_angle_rates_match_differences() {
        // φ = ±90°: only ω ± κ is defined; the angles returned must rebuild the rotation.
        for phi in [std::f64::consts::FRAC_PI_2, -std::f64::consts::FRAC_PI_2] {
            let r = rotation_opk(&Vec3::new(0.3, phi, -0.7));
            let a = opk_from_rotation(&r);
            assert!((rotation_opk(&a) - r).norm() < 1e-12, "{a:?}");
        }
        // ∂(ω,φ,κ)/∂δ against central differences of the angles of R·exp(δ).
        let a = Vec3::new(0.4, 0.7, 2.9);
        let t = opk_from_right_perturbation(&a).unwrap();
        let h = 1e-6;
        for j in 0..3 {
            let mut d = Vec3::zeros();
            d[j] = h;
            let ap = opk_from_rotation(&(rotation_opk(&a) * exp_so3(&d)));
            let am = opk_from_rotation(&(rotation_opk(&a) * exp_so3(&-d)));
            let fd = (ap - am) / (2.0 * h);
            assert!((fd - t.column(j)).norm() < 1e-6, "column {j}: {fd:?} vs {:?}", t.column(j));
        }
        assert!(opk_from_right_perturbation(&Vec3::new(0.1, std::f64::consts::FRAC_PI_2, 0.2)).is_none());
    }

    proptest! {
        #[test]
        fn opk_round_trip(o in -3.1f64..3.1, p in -1.5f64..1.5, k in -3.1f64..3.1) {
            let a = Vec3::new(o, p, k);
            let b = opk_from_rotation(&rotation_opk(&a));
            prop_assert!((a - b).norm() < 1e-9, "{a:?} -> {b:?}");
        }

        #[test]
        fn rph_round_trip(r in -3.1f64..3.1, p in -1.5f64..1.5, h in -3.1f64..3.1) {
            let a = Vec3::new(r, p, h);
            let b = rph_from_rotation(&rotation_rph(r, p, h));
            prop_assert!((a - b).norm() < 1e-9, "{a:?} -> {b:?}");
        }

        #[test]
        fn rotation_is_orthonormal(o in -3.1f64..3.1, p in -3.1f64..3.1, k in -3.1f64..3.1) {
            let r = rotation_opk(&Vec3::new(o, p, k));
            prop_assert!((r.transpose() * r - Mat3::identity()).norm() < 1e-12);
            prop_assert!((r.determinant() - 1.0).abs() < 1e-12);
        }

        #[test]
        fn pixel_photo_round_trip(col in 0.0f64..8984.0, row in 0.0f64..6732.0) {
            let cam = test_camera();
            let (x, y) = cam.photo_from_pixel(col, row);
            let (c2, r2) = cam.pixel_from_photo(x, y);
            prop_assert!((col - c2).abs() < 1e-9 && (row - r2).abs() < 1e-9);
        }

        #[test]
        fn distortion_round_trip(x in -27.0f64..27.0, y in -20.0f64..20.0) {
            let cam = test_camera();
            let (xd, yd) = cam.distort(x, y);
            let (xu, yu) = cam.undistort(xd, yd);
            prop_assert!((x - xu).abs() < 1e-9 && (y - yu).abs() < 1e-9);
        }

        #[test]
        fn enu_round_trip(dlat in -0.1f64..0.1, dlon in -0.1f64..0.1, h in -100.0f64..3000.0) {
            let f = EnuFrame { origin_lat_deg: 50.8, origin_lon_deg: -0.15, origin_h_m: 40.0 };
            let enu = f.enu_from_geodetic(50.8 + dlat, -0.15 + dlon, h);
            let (la, lo, hh) = f.geodetic_from_enu(&enu);
            prop_assert!((la - 50.8 - dlat).abs() < 1e-10 && (lo + 0.15 - dlon).abs() < 1e-10);
            prop_assert!((hh - h).abs() < 1e-5);
        }
    }

    fn test_camera() -> Camera {
        Camera {
            width_px: 8984,
            height_px: 6732,
            pixel_size_mm: 0.006,
            focal_mm: 60.0,
            xp_mm: 0.012,
            yp_mm: -0.021,
            k1: -1.2e-5,
            k2: 3.0e-9,
            k3: 0.0,
            p1: 2.0e-6,
            p2: -1.0e-6,
        }
    }

    #[test]
    fn photo_coordinates_follow_the_documented_formula() {
        let cam = test_camera();
        // Image centre is (−xp, −yp); the top-left corner is at (−W/2·ps − xp, H/2·ps − yp).
        let (x, y) = cam.photo_from_pixel(4492.0, 3366.0);
        assert!(close(x, -0.012, 1e-12) && close(y, 0.021, 1e-12));
        let (x, y) = cam.photo_from_pixel(0.0, 0.0);
        assert!(close(x, -26.952 - 0.012, 1e-9) && close(y, 20.196 + 0.021, 1e-9));
    }

    #[test]
    fn geodetic_known_values() {
        // Equator/prime meridian and the pole (semi-minor axis b = a(1−f) = 6356752.314245 m).
        let p = ecef_from_geodetic(0.0, 0.0, 0.0);
        assert!((p - Vec3::new(WGS84_A, 0.0, 0.0)).norm() < 1e-6);
        let p = ecef_from_geodetic(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        assert!(close(p[2], 6_356_752.314_245, 1e-5));
        // pyproj Transformer EPSG:4979 -> EPSG:4978 for (lat 50.8225, lon -0.1372, h 45.0),
        // computed independently.
        let p = ecef_from_geodetic(50.8225f64.to_radians(), (-0.1372f64).to_radians(), 45.0);
        assert!((p - Vec3::new(4_037_373.973_164, -9_667.880_821, 4_921_129.024_975)).norm() < 1e-3, "{p:?}");
    }

    #[test]
    fn enu_axes_point_east_and_north() {
        let f = EnuFrame { origin_lat_deg: 10.0, origin_lon_deg: 20.0, origin_h_m: 0.0 };
        let e = f.enu_from_geodetic(10.0, 20.001, 0.0);
        assert!(e[0] > 100.0 && e[1].abs() < 0.01, "{e:?}");
        let n = f.enu_from_geodetic(10.001, 20.0, 0.0);
        assert!(n[1] > 100.0 && n[0].abs() < 0.01, "{n:?}");
        let u = f.enu_from_geodetic(10.0, 20.0, 12.5);
        assert!((u - Vec3::new(0.0, 0.0, 12.5)).norm() < 1e-6);
    }

    #[test]
    fn local_level_rotation_follows_the_vertical() {
        let f = EnuFrame { origin_lat_deg: 46.5, origin_lon_deg: 6.6, origin_h_m: 0.0 };
        assert!((f.rotation_from_enu_at(46.5, 6.6) - Mat3::identity()).norm() < 1e-15);
        // 1 km east: the local up is the direction from the origin's ellipsoid normal towards
        // the point's, turned by ≈ 1 km / 6.4e6 m about north.
        let (lat, lon, _) = f.geodetic_from_enu(&Vec3::new(1000.0, 0.0, 0.0));
        let r = f.rotation_from_enu_at(lat, lon);
        let up = r * Vec3::z();
        assert!(up[0] > 1.4e-4 && up[0] < 1.7e-4 && up[1].abs() < 2e-6, "{up:?}");
        assert!((r.transpose() * r - Mat3::identity()).norm() < 1e-12);
        // The local up at the point is the ellipsoid normal there: the point 1 m above it
        // lies along it.
        let a = f.enu_from_geodetic(lat, lon, 0.0);
        let b = f.enu_from_geodetic(lat, lon, 1.0);
        assert!(((b - a) - up).norm() < 1e-6, "{:?} vs {up:?}", b - a);
    }

    #[test]
    fn rotation_derivatives_match_finite_differences() {
        let a = Vec3::new(0.1, -0.2, 3.0);
        let d = rotation_opk_derivatives(&a);
        for i in 0..3 {
            let h = 1e-6;
            let mut ap = a;
            ap[i] += h;
            let mut am = a;
            am[i] -= h;
            let fd = (rotation_opk(&ap) - rotation_opk(&am)) / (2.0 * h);
            assert!((fd - d[i]).norm() < 1e-8);
        }
    }

    #[test]
    fn distortion_derivatives_match_finite_differences() {
        let cam = test_camera();
        let iop = cam.iop_vector();
        let (x, y) = (12.3, -7.7);
        let (dxy, dcoef) = distortion_derivatives(&iop, x, y);
        let h = 1e-5;
        let (a, b) = (distortion(&iop, x + h, y), distortion(&iop, x - h, y));
        assert!(close((a.0 - b.0) / (2.0 * h), dxy[0][0], 1e-9));
        assert!(close((a.1 - b.1) / (2.0 * h), dxy[1][0], 1e-9));
        let (a, b) = (distortion(&iop, x, y + h), distortion(&iop, x, y - h));
        assert!(close((a.0 - b.0) / (2.0 * h), dxy[0][1], 1e-9));
        assert!(close((a.1 - b.1) / (2.0 * h), dxy[1][1], 1e-9));
        for k in 0..5 {
            let mut ip = iop;
            let step = 1e-3 * iop[3 + k].abs().max(1e-9);
            ip[3 + k] += step;
            let mut im = iop;
            im[3 + k] -= step;
            let (a, b) = (distortion(&ip, x, y), distortion(&im, x, y));
            assert!(close((a.0 - b.0) / (2.0 * step), dcoef[0][k], 1e-6 * dcoef[0][k].abs().max(1.0)));
            assert!(close((a.1 - b.1) / (2.0 * step), dcoef[1][k], 1e-6 * dcoef[1][k].abs().max(1.0)));
        }
    }

    #[test]
    fn so3_log_exp_and_jacobian() {
        let phi = Vec3::new(0.3, -0.2, 0.5);
        assert!((log_so3(&exp_so3(&phi)) - phi).norm() < 1e-12);
        let jinv = so3_right_jacobian_inv(&phi);
        for i in 0..3 {
            let mut d = Vec3::zeros();
            d[i] = 1e-6;
            let fd = (log_so3(&(exp_so3(&phi) * exp_so3(&d))) - log_so3(&(exp_so3(&phi) * exp_so3(&-d)))) / 2e-6;
            assert!((fd - jinv.column(i)).norm() < 1e-7);
        }
        // Accurate near the identity and near π.
        for phi in [
            Vec3::new(1e-9, -2e-9, 3e-9),
            Vec3::new(0.0, 0.0, std::f64::consts::PI - 1e-5),
            Vec3::new(1.0, 2.0, -0.5).normalize() * 3.14159,
        ] {
            assert!((log_so3(&exp_so3(&phi)) - phi).norm() < 1e-12 * phi.norm().max(1.0) + 1e-15, "{phi:?}");
        }
        // Near 180° the log stays bounded: no wrap-around jump.
        let r = rotation_opk(&Vec3::new(0.0, 0.0, 181f64.to_radians()));
        assert!((log_so3(&r).norm() - 179f64.to_radians()).abs() < 1e-9);
    }

    #[test]
    fn pose_from_pos_round_trip() {
        let la = Vec3::new(0.5, 0.5, 1.0);
        let bs = rotation_opk(&Vec3::new(0.5f64.to_radians(), 0.5f64.to_radians(), 181f64.to_radians()));
        let rb = rotation_opk(&Vec3::new(0.01, -0.02, 1.2));
        let xpos = Vec3::new(100.0, 200.0, 550.0);
        let pose = CameraPose::from_pos(&xpos, &rb, &la, &bs);
        // Paper Eq. 2: X_pos = X_o + R_c^G P.
        assert!((pose.center_m + pose.cam_to_ground * la - xpos).norm() < 1e-12);
        let (x2, r2) = pose.to_pos(&la, &bs);
        assert!((x2 - xpos).norm() < 1e-12 && (r2 - rb).norm() < 1e-12);
    }

    #[test]
    fn intersection_of_two_rays() {
        let target = Vec3::new(10.0, 20.0, 5.0);
        let o1 = Vec3::new(0.0, 0.0, 500.0);
        let o2 = Vec3::new(200.0, 0.0, 500.0);
        let rays = [(o1, (target - o1).normalize(), 1.0), (o2, (target - o2).normalize(), 1.0)];
        let (x, _) = intersect_rays(&rays).unwrap();
        assert!((x - target).norm() < 1e-9);
        assert!(intersect_rays(&rays[..1]).is_none());
    }
}
