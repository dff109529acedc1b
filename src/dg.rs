//! Direct georeferencing: every point intersected from POS + mounting parameters alone, with
//! no adjustment (the paper's DG). Per point: coordinates, σ, number of rays and the
//! image-space residuals that remain (the y-parallax of DG models).
//!
//! A DG point's σ holds what DG depends on: the image measurements (the ray geometry), each
//! ray's POS position and attitude, and the mounting (where its covariance is known), each
//! propagated through the intersection by central differences.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::block::Block;
use crate::geometry::{intersect_rays, rotation_opk, Camera, CameraPose, Mat3, Vec3};

#[derive(Clone, Debug, Serialize)]
pub struct DgPoint {
    pub point: usize,
    pub position_m: [f64; 3],
    /// σ per axis from the ray geometry and the image σ (m).
    pub sigma_m: [f64; 3],
    /// Weighted rays `(image, col, row, weight)` of the intersection, for the propagation.
    #[serde(skip)]
    pub rays_used: Vec<(usize, f64, f64, f64)>,
    pub rays: usize,
    /// RMS of the reprojection residuals over its rays (px).
    pub residual_rms_px: f64,
    /// RMS of the residual component across the base direction (px): the y-parallax.
    pub y_parallax_rms_px: f64,
}

/// One camera's mounting: lever arm (m) and boresight ω, φ, κ (rad).
pub type Mounting = (Vec3, Vec3);

/// The entry of camera `c` in a per-camera list; a single entry serves every camera.
pub fn of_camera<T>(list: &[T], c: usize) -> &T {
    &list[c.min(list.len() - 1)]
}

/// Poses of all images from POS and each camera's mounting parameters (paper Eq. 2–3,
/// inverted).
pub fn poses_from_pos(block: &Block, mountings: &[Mounting]) -> Vec<CameraPose> {
    let r_cb: Vec<Mat3> = mountings.iter().map(|m| rotation_opk(&m.1)).collect();
    block
        .images
        .iter()
        .map(|im| {
            let (la, _) = of_camera(mountings, im.camera);
            CameraPose::from_pos(&im.pos_m, &im.body_to_ground, la, of_camera(&r_cb, im.camera))
        })
        .collect()
}

/// Multi-ray least-squares intersection of every point of the block; `cameras`: per camera
/// of the block (one serves all). Points whose rays are (nearly) parallel or behind a camera
/// are left out (`None`).
pub fn intersect_all(block: &Block, cameras: &[Camera], poses: &[CameraPose]) -> Vec<Option<DgPoint>> {
    let cam = |i: usize| of_camera(cameras, block.images[i].camera);
    let per_point = block.observations_per_point();
    per_point
        .par_iter()
        .enumerate()
        .map(|(p, obs)| {
            let mut rays = Vec::with_capacity(obs.len());
            for &k in obs {
                let o = &block.observations[k];
                let pose = &poses[o.image];
                let u = cam(o.image).ray(&pose.cam_to_ground, o.col_px, o.row_px);
                rays.push((pose.center_m, u, o.sigma_px, o.image));
            }
            if rays.len() < 2 {
                return None;
            }
            // First pass unweighted to get ranges, then weight by 1/(range·σ_angle)².
            let unweighted: Vec<(Vec3, Vec3, f64)> = rays.iter().map(|r| (r.0, r.1, 1.0)).collect();
            let (x0, _) = intersect_rays(&unweighted)?;
            let weighted: Vec<(Vec3, Vec3, f64)> = rays
                .iter()
                .map(|r| {
                    let range = (x0 - r.0).norm().max(1e-3);
                    let camera = cam(r.3);
                    let sigma_ang = r.2 * camera.pixel_size_mm / camera.focal_mm;
                    (r.0, r.1, 1.0 / (range * sigma_ang).powi(2))
                })
                .collect();
            let (x, n) = intersect_rays(&weighted)?;
            let cov: Mat3 = n.try_inverse()?;
            let mut sum2 = 0.0;
            let mut sum2_y = 0.0;
            let mut count = 0usize;
            for (i, &k) in obs.iter().enumerate() {
                let o = &block.observations[k];
                let pose = &poses[rays[i].3];
                let (c, r) = cam(rays[i].3).project(&pose.center_m, &pose.cam_to_ground, &x)?;
                let (dc, dr) = (c - o.col_px, r - o.row_px);
                sum2 += dc * dc + dr * dr;
                // Across-base component: the base of an aerial pair runs along the flight, which
                // for the image is the direction to the other rays' centres projected into it.
                let other = rays.iter().enumerate().filter(|(j, _)| *j != i).map(|(_, r)| r.0).sum::<Vec3>()
                    / (rays.len() - 1) as f64;
                let base_cam = pose.cam_to_ground.transpose() * (other - pose.center_m);
                let b2 = nalgebra::Vector2::new(base_cam[0], -base_cam[1]);
                let across = if b2.norm() > 0.0 {
                    nalgebra::Vector2::new(-b2[1], b2[0]).normalize()
                } else {
                    nalgebra::Vector2::new(0.0, 1.0)
                };
                let e = across.dot(&nalgebra::Vector2::new(dc, dr));
                sum2_y += e * e;
                count += 1;
            }
            let rays_used = obs
                .iter()
                .zip(&weighted)
                .map(|(&k, w)| {
                    let o = &block.observations[k];
                    (o.image, o.col_px, o.row_px, w.2)
                })
                .collect();
            let d = DgPoint {
                point: p,
                position_m: [x[0], x[1], x[2]],
                sigma_m: [cov[(0, 0)].sqrt(), cov[(1, 1)].sqrt(), cov[(2, 2)].sqrt()],
                rays_used,
                rays: rays.len(),
                residual_rms_px: (sum2 / (2 * count) as f64).sqrt(),
                y_parallax_rms_px: (sum2_y / count as f64).sqrt(),
            };
            // A degenerate intersection (rays nearly parallel: a covariance that is not
            // positive, a point at infinity) is not an intersection.
            let finite = d.position_m.iter().chain(&d.sigma_m).all(|v| v.is_finite())
                && d.residual_rms_px.is_finite()
                && d.y_parallax_rms_px.is_finite();
            finite.then_some(d)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::block::{BlockImage, BlockObservation, BlockPoint};

    /// Two frames `base_m` apart, level, both seeing pixel `(c, r)` and `(c + dc, r)`: rays
    /// from nearly parallel to skew. Every intersection is either finite in every number or
    /// absent — never NaN or ∞ (which would reach the DG artifacts as `null`).
    #[test]
    fn degenerate_intersections_are_finite_or_absent() {
        let camera = Camera::pinhole(1000, 800, 0.01, 10.0);
        let mut rng_state = 12345u64;
        let mut next = || {
            rng_state = rng_state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (rng_state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut seen = [0usize; 2];
        for _ in 0..400 {
            let base_m = 10f64.powf(-9.0 + 12.0 * next());
            let dc = 10f64.powf(-12.0 + 14.0 * next()) * if next() < 0.5 { -1.0 } else { 1.0 };
            let tilt = 1e-9 * next();
            let images = (0..2)
                .map(|i| BlockImage {
                    name: format!("i{i}"),
                    pos_m: Vec3::new(i as f64 * base_m, 0.0, 500.0),
                    body_to_ground: crate::geometry::rot_x(tilt * i as f64),
                    sigma_pos: crate::block::Sigma3::isotropic(0.1),
                    sigma_att: crate::block::Sigma3::isotropic(1e-4),
                    camera: 0,
                    exposure: i,
                    time_s: None,
                    strip: 0,
                    velocity_mps: None,
                    pos_att_cov: None,
                })
                .collect();
            let block = Block {
                cameras: vec![camera.clone()],
                camera_names: vec![String::new()],
                strips: vec!["1".into()],
                images,
                points: vec![BlockPoint { name: "p".into(), control: None }],
                observations: (0..2)
                    .map(|i| BlockObservation {
                        image: i,
                        point: 0,
                        col_px: 500.0 + 0.37 + if i == 1 { dc } else { 0.0 },
                        row_px: 400.0 - 0.21,
                        sigma_px: 0.5,
                    })
                    .collect(),
                frame: None,
            };
            let poses = poses_from_pos(&block, &[(Vec3::zeros(), Vec3::zeros())]);
            match &intersect_all(&block, &block.cameras, &poses)[0] {
                Some(d) => {
                    seen[0] += 1;
                    let all = d.position_m.iter().chain(&d.sigma_m).chain([&d.residual_rms_px, &d.y_parallax_rms_px]);
                    assert!(all.into_iter().all(|v| v.is_finite()), "{d:?} (base {base_m}, dc {dc})");
                }
                None => seen[1] += 1,
            }
        }
        assert!(seen[0] > 0 && seen[1] > 0, "both outcomes occur: {seen:?}");
    }
}

/// Covariance of a DG point's position from the POS of its rays and from the mounting
/// (`[lever arm m, boresight rad]` per camera, if known): `Σ Jᵢ Σ_POS,i Jᵢᵀ + J_m Σ_m J_mᵀ`, the
/// Jacobians of the weighted intersection by central differences (the weights held).
/// `cameras` and `mountings` per camera of the block (one serves all); `mounting_cov` is the
/// joint covariance of the mountings, `6 × mountings.len()` square, camera by camera (a rig's
/// cameras are correlated through the POS they share).
pub fn pos_and_mounting_cov(
    block: &Block,
    cameras: &[Camera],
    d: &DgPoint,
    mountings: &[Mounting],
    mounting_cov: Option<&nalgebra::DMatrix<f64>>,
) -> Option<Mat3> {
    use crate::geometry::exp_so3;
    let mounting_cov = mounting_cov.filter(|m| m.nrows() == 6 * mountings.len() && m.ncols() == m.nrows());
    let intersect = |pos: &dyn Fn(usize) -> (Vec3, Mat3), mounts: &[Mounting]| -> Option<Vec3> {
        let rays: Vec<(Vec3, Vec3, f64)> = d
            .rays_used
            .iter()
            .map(|&(i, c, r, w)| {
                let (p, rb) = pos(i);
                let cam = block.images[i].camera;
                let (la, bs) = of_camera(mounts, cam);
                let pose = CameraPose::from_pos(&p, &rb, la, &rotation_opk(bs));
                (pose.center_m, of_camera(cameras, cam).ray(&pose.cam_to_ground, c, r), w)
            })
            .collect();
        intersect_rays(&rays).map(|(x, _)| x)
    };
    let nominal = |i: usize| (block.images[i].pos_m, block.images[i].body_to_ground);
    let (hp, ha) = (1e-3, 1e-6);
    let mut cov = Mat3::zeros();
    for &(img, ..) in &d.rays_used {
        let im = &block.images[img];
        // Columns: position x y z, then the attitude's body-frame rotation vector.
        let mut j = nalgebra::Matrix3x6::<f64>::zeros();
        for a in 0..6 {
            let shifted = |sign: f64| {
                move |i: usize| {
                    let (mut p, mut rb) = nominal(i);
                    if i == img {
                        if a < 3 {
                            p[a] += sign * hp;
                        } else {
                            let mut v = Vec3::zeros();
                            v[a - 3] = sign * ha;
                            rb *= exp_so3(&v);
                        }
                    }
                    (p, rb)
                }
            };
            let h = if a < 3 { hp } else { ha };
            let xp = intersect(&shifted(1.0), mountings)?;
            let xm = intersect(&shifted(-1.0), mountings)?;
            j.set_column(a, &((xp - xm) / (2.0 * h)));
        }
        let mut s = nalgebra::Matrix6::<f64>::zeros();
        s.fixed_view_mut::<3, 3>(0, 0).copy_from(&im.sigma_pos.cov());
        s.fixed_view_mut::<3, 3>(3, 3).copy_from(&im.sigma_att.cov());
        if let Some(c) = im.pos_att_cov {
            s.fixed_view_mut::<3, 3>(0, 3).copy_from(&c);
            s.fixed_view_mut::<3, 3>(3, 0).copy_from(&c.transpose());
        }
        cov += j * s * j.transpose();
    }
    if let Some(m) = mounting_cov {
        // Only the cameras whose rays the point uses have a non-zero column.
        let used: Vec<usize> = {
            let mut u: Vec<usize> =
                d.rays_used.iter().map(|&(i, ..)| block.images[i].camera.min(mountings.len() - 1)).collect();
            u.sort_unstable();
            u.dedup();
            u
        };
        let mut j = nalgebra::DMatrix::<f64>::zeros(3, m.nrows());
        for &cam in &used {
            for a in 0..6 {
                let h = if a < 3 { hp } else { ha };
                let moved = |sign: f64| {
                    let mut mounts = mountings.to_vec();
                    let (la, bs) = &mut mounts[cam];
                    if a < 3 {
                        la[a] += sign * h;
                    } else {
                        bs[a - 3] += sign * h;
                    }
                    mounts
                };
                let xp = intersect(&nominal, &moved(1.0))?;
                let xm = intersect(&nominal, &moved(-1.0))?;
                j.set_column(6 * cam + a, &((xp - xm) / (2.0 * h)));
            }
        }
        let jm = &j * m * j.transpose();
        cov += Mat3::from_iterator(jm.iter().copied());
    }
    cov.iter().all(|v| v.is_finite()).then_some(cov)
}

/// One DG run: mounting used and every intersected point.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DgRun {
    pub name: String,
    /// The mounting and camera used (of the reference camera of a rig).
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    pub camera: Camera,
    /// A rig's cameras, each with the mounting used; empty for a single camera.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<DgCamera>,
    pub points: Vec<DgRunPoint>,
    /// σ̂0 of the intersections (image residuals over their redundancy), unitless and in mm.
    pub sigma0: f64,
    pub sigma0_mm: f64,
    pub residual_rms_px: f64,
    pub y_parallax_rms_px: f64,
    pub rays: usize,
    pub not_intersected: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DgRunPoint {
    pub point: String,
    pub role: String,
    pub position_m: [f64; 3],
    /// σ per axis (m): image measurements, POS and (where known) mounting.
    pub sigma_m: [f64; 3],
    /// The part of `sigma_m` from the image measurements alone (the ray geometry).
    #[serde(default)]
    pub sigma_from_rays_m: [f64; 3],
    pub rays: usize,
    pub residual_rms_px: f64,
    pub y_parallax_rms_px: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DgCamera {
    pub camera: String,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    pub calibration: Camera,
}

/// One camera's setup for DG: its IOP, lever arm (m) and boresight ω, φ, κ (deg).
#[derive(Clone, Debug)]
pub struct DgSetup {
    pub camera: Camera,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
}

/// DG of a block with given mounting parameters and camera; `mounting_cov` (lever arm m,
/// boresight rad) enters the points' σ where known.
pub fn dg_run(
    name: &str,
    block: &Block,
    camera: &Camera,
    lever_arm_m: [f64; 3],
    boresight_deg: [f64; 3],
    min_rays: usize,
    mounting_cov: Option<&nalgebra::Matrix6<f64>>,
) -> DgRun {
    let setup = DgSetup { camera: camera.clone(), lever_arm_m, boresight_deg };
    let cov = mounting_cov.map(|m| nalgebra::DMatrix::from_iterator(6, 6, m.iter().copied()));
    dg_run_rig(name, block, std::slice::from_ref(&setup), min_rays, cov.as_ref())
}

/// DG of a block with each camera's setup (one entry serves every camera); `mounting_cov`,
/// the joint covariance of the setups' mountings (lever arm m, boresight rad, camera by
/// camera), enters the points' σ.
pub fn dg_run_rig(
    name: &str,
    block: &Block,
    setups: &[DgSetup],
    min_rays: usize,
    mounting_cov: Option<&nalgebra::DMatrix<f64>>,
) -> DgRun {
    let mountings: Vec<Mounting> =
        setups.iter().map(|s| (Vec3::from(s.lever_arm_m), Vec3::from(s.boresight_deg.map(f64::to_radians)))).collect();
    let cameras: Vec<Camera> = setups.iter().map(|s| s.camera.clone()).collect();
    let (camera, lever_arm_m, boresight_deg) = (&setups[0].camera, setups[0].lever_arm_m, setups[0].boresight_deg);
    let poses = poses_from_pos(block, &mountings);
    let pts: Vec<Option<DgPoint>> = intersect_all(block, &cameras, &poses);
    let extra: Vec<Option<Mat3>> = pts
        .par_iter()
        .map(|d| d.as_ref().and_then(|d| pos_and_mounting_cov(block, &cameras, d, &mountings, mounting_cov)))
        .collect();
    let mut points = Vec::new();
    let (mut ss, mut ssy, mut rays, mut redundancy, mut missing) = (0.0, 0.0, 0usize, 0usize, 0usize);
    let sigma_px = block.observations.iter().map(|o| o.sigma_px).sum::<f64>() / block.observations.len().max(1) as f64;
    for (p, d) in pts.iter().enumerate() {
        let Some(d) = d.as_ref().filter(|d| d.rays >= min_rays) else {
            missing += 1;
            continue;
        };
        let bp = &block.points[p];
        ss += d.residual_rms_px.powi(2) * (2 * d.rays) as f64;
        ssy += d.y_parallax_rms_px.powi(2) * d.rays as f64;
        rays += d.rays;
        redundancy += 2 * d.rays - 3;
        let total = extra[p].map_or(d.sigma_m, |c| [0, 1, 2].map(|a| (d.sigma_m[a].powi(2) + c[(a, a)]).sqrt()));
        points.push(DgRunPoint {
            point: bp.name.clone(),
            role: bp.control.as_ref().map(|c| c.role.name()).unwrap_or("tie").into(),
            position_m: d.position_m,
            sigma_m: total,
            sigma_from_rays_m: d.sigma_m,
            rays: d.rays,
            residual_rms_px: d.residual_rms_px,
            y_parallax_rms_px: d.y_parallax_rms_px,
        });
    }
    let sigma0 = (ss / redundancy.max(1) as f64).sqrt() / sigma_px;
    DgRun {
        name: name.into(),
        lever_arm_m,
        boresight_deg,
        camera: camera.clone(),
        cameras: if block.is_rig() {
            (0..block.cameras.len())
                .map(|c| {
                    let s = of_camera(setups, c);
                    DgCamera {
                        camera: block.camera_names[c].clone(),
                        lever_arm_m: s.lever_arm_m,
                        boresight_deg: s.boresight_deg,
                        calibration: s.camera.clone(),
                    }
                })
                .collect()
        } else {
            Vec::new()
        },
        points,
        sigma0,
        sigma0_mm: sigma0 * sigma_px * camera.pixel_size_mm,
        residual_rms_px: (ss / (2 * rays).max(1) as f64).sqrt(),
        y_parallax_rms_px: (ssy / rays.max(1) as f64).sqrt(),
        rays,
        not_intersected: missing,
    }
}
