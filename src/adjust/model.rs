//! Residual blocks of Integrated Sensor Orientation (paper Eq. 1–4), with analytic Jacobians.
//!
//! * Method 1: image unknowns are the EOP `[X_o, ω, φ, κ]` of the camera; collinearity
//!   (Eq. 1) for every observation; POS position (Eq. 2) and attitude (Eq. 3) as weighted
//!   observation equations tying EOP, lever arm and boresight together.
//! * Method 2: image unknowns are the POS `[X_pos, ω_b, φ_b, κ_b]` of the body with direct
//!   weighted observations; collinearity written through POS, lever arm and boresight (Eq. 4).
//!
//! Attitude residuals are rotation vectors `log(R_obsᵀ R)`, so κ near ±180° cannot wrap.

use super::lsq::{Params, Problem, ResidualBlock};
use crate::block::Block;
use crate::geometry::{
    distortion, distortion_derivatives, log_so3, rotation_opk, rotation_opk_derivatives, so3_right_jacobian_inv, vee,
    Mat3, Vec3,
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

/// How the mounting parameters and IOP enter.
#[derive(Clone, Debug)]
pub struct ModelOptions {
    pub method: Method,
    pub lever_arm_m: Vec3,
    pub boresight_rad: Vec3,
    pub estimate_lever_arm: bool,
    pub estimate_boresight: bool,
    /// σ (m) of a lever-arm prior; `None` = free.
    pub lever_arm_sigma_m: Option<Vec3>,
    /// σ (rad) of a boresight prior; `None` = free.
    pub boresight_sigma_rad: Option<Vec3>,
    /// Which of `[c, xp, yp, k1, k2, k3, p1, p2]` are unknowns.
    pub estimate_iop: [bool; 8],
    /// Whether POS observations enter at all (false: classical AT for two-step calibration).
    pub use_pos: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResidualKind {
    Image { obs: usize },
    PosPosition { image: usize },
    PosAttitude { image: usize },
    Control { point: usize },
    LeverArmPrior,
    BoresightPrior,
}

/// The ISO least-squares problem over a block.
pub struct IsoProblem<'b> {
    pub block: &'b Block,
    pub opts: ModelOptions,
    dims: Vec<usize>,
    elim: Vec<bool>,
    residuals: Vec<ResidualBlock>,
    pub kinds: Vec<ResidualKind>,
    /// Image index → parameter block (None: image not adjusted).
    pub image_block: Vec<Option<usize>>,
    pub point_block: Vec<usize>,
    pub lever_block: Option<usize>,
    pub boresight_block: Option<usize>,
    pub iop_block: Option<usize>,
    /// Indices into `[c, xp, yp, k1..p2]` of the IOP block's components.
    pub iop_free: Vec<usize>,
}

impl<'b> IsoProblem<'b> {
    pub fn new(block: &'b Block, opts: ModelOptions) -> Self {
        let mut dims = Vec::new();
        let mut elim = Vec::new();
        let mut observed = vec![false; block.images.len()];
        for o in &block.observations {
            observed[o.image] = true;
        }
        let mut image_block = vec![None; block.images.len()];
        for (i, &seen) in observed.iter().enumerate() {
            if seen {
                image_block[i] = Some(dims.len());
                dims.push(6);
                elim.push(false);
            }
        }
        let add = |d: usize, e: bool, dims: &mut Vec<usize>, elim: &mut Vec<bool>| {
            dims.push(d);
            elim.push(e);
            dims.len() - 1
        };
        let lever_block = opts.estimate_lever_arm.then(|| add(3, false, &mut dims, &mut elim));
        let boresight_block = opts.estimate_boresight.then(|| add(3, false, &mut dims, &mut elim));
        let iop_free: Vec<usize> = (0..8).filter(|&k| opts.estimate_iop[k]).collect();
        let iop_block = (!iop_free.is_empty()).then(|| add(iop_free.len(), false, &mut dims, &mut elim));
        let point_block: Vec<usize> = (0..block.points.len()).map(|_| add(3, true, &mut dims, &mut elim)).collect();

        let mut residuals = Vec::new();
        let mut kinds = Vec::new();
        for (k, o) in block.observations.iter().enumerate() {
            let mut params = vec![image_block[o.image].unwrap(), point_block[o.point]];
            if opts.method == Method::Method2 {
                params.extend(lever_block);
                params.extend(boresight_block);
            }
            params.extend(iop_block);
            residuals.push(ResidualBlock { dim: 2, params, robust: true });
            kinds.push(ResidualKind::Image { obs: k });
        }
        if opts.use_pos {
            for (i, b) in image_block.iter().enumerate() {
                let Some(b) = *b else { continue };
                let mut pp = vec![b];
                let mut pa = vec![b];
                if opts.method == Method::Method1 {
                    pp.extend(lever_block);
                    pa.extend(boresight_block);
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
                    residuals.push(ResidualBlock { dim: axes.len(), params: vec![point_block[p]], robust: false });
                    kinds.push(ResidualKind::Control { point: p });
                }
            }
        }
        if let (Some(b), Some(_)) = (lever_block, opts.lever_arm_sigma_m) {
            residuals.push(ResidualBlock { dim: 3, params: vec![b], robust: false });
            kinds.push(ResidualKind::LeverArmPrior);
        }
        if let (Some(b), Some(_)) = (boresight_block, opts.boresight_sigma_rad) {
            residuals.push(ResidualBlock { dim: 3, params: vec![b], robust: false });
            kinds.push(ResidualKind::BoresightPrior);
        }
        Self {
            block,
            opts,
            dims,
            elim,
            residuals,
            kinds,
            image_block,
            point_block,
            lever_block,
            boresight_block,
            iop_block,
            iop_free,
        }
    }

    pub fn lever_arm(&self, x: &Params) -> Vec3 {
        self.lever_block.map(|b| x.vec3(b)).unwrap_or(self.opts.lever_arm_m)
    }
    pub fn boresight(&self, x: &Params) -> Vec3 {
        self.boresight_block.map(|b| x.vec3(b)).unwrap_or(self.opts.boresight_rad)
    }
    pub fn iop(&self, x: &Params) -> [f64; 8] {
        let mut v = self.block.camera.iop_vector();
        if let Some(b) = self.iop_block {
            for (j, &k) in self.iop_free.iter().enumerate() {
                v[k] = x.block(b)[j];
            }
        }
        v
    }

    /// Camera pose (X_o, R_c^G) of image block `b` at `x`.
    pub fn camera_pose(&self, b: usize, x: &Params) -> (Vec3, Mat3) {
        let s = x.block(b);
        let t = Vec3::new(s[0], s[1], s[2]);
        let r = rotation_opk(&Vec3::new(s[3], s[4], s[5]));
        match self.opts.method {
            Method::Method1 => (t, r),
            Method::Method2 => {
                let rc = r * rotation_opk(&self.boresight(x));
                (t - rc * self.lever_arm(x), rc)
            }
        }
    }

    /// Initial parameter vector: images from POS and the initial mounting (Method 1 via DG),
    /// points from `points_m`, mounting and IOP from the options.
    pub fn initial_params(&self, points_m: &[Vec3]) -> Params {
        let mut x = Params::new(&self.dims);
        let r_cb = rotation_opk(&self.opts.boresight_rad);
        for (i, b) in self.image_block.iter().enumerate() {
            let Some(b) = *b else { continue };
            let im = &self.block.images[i];
            let (t, r) = match self.opts.method {
                Method::Method1 => {
                    let pose = crate::geometry::CameraPose::from_pos(
                        &im.pos_m,
                        &im.body_to_ground,
                        &self.opts.lever_arm_m,
                        &r_cb,
                    );
                    (pose.center_m, pose.cam_to_ground)
                }
                Method::Method2 => (im.pos_m, im.body_to_ground),
            };
            let a = crate::geometry::opk_from_rotation(&r);
            x.block_mut(b).copy_from_slice(&[t[0], t[1], t[2], a[0], a[1], a[2]]);
        }
        if let Some(b) = self.lever_block {
            x.block_mut(b).copy_from_slice(self.opts.lever_arm_m.as_slice());
        }
        if let Some(b) = self.boresight_block {
            x.block_mut(b).copy_from_slice(self.opts.boresight_rad.as_slice());
        }
        if let Some(b) = self.iop_block {
            let v = self.block.camera.iop_vector();
            for (j, &k) in self.iop_free.iter().enumerate() {
                x.block_mut(b)[j] = v[k];
            }
        }
        for (p, &b) in self.point_block.iter().enumerate() {
            x.block_mut(b).copy_from_slice(points_m[p].as_slice());
        }
        x
    }

    /// Human name of one scalar parameter, for messages and correlation tables.
    pub fn param_name(&self, block: usize, comp: usize) -> String {
        if Some(block) == self.lever_block {
            return format!("lever arm {}", ["x", "y", "z"][comp]);
        }
        if Some(block) == self.boresight_block {
            return format!("boresight {}", ["Δω", "Δφ", "Δκ"][comp]);
        }
        if Some(block) == self.iop_block {
            return format!("IOP {}", crate::geometry::IOP_NAMES[self.iop_free[comp]]);
        }
        if let Some(i) = self.image_block.iter().position(|b| *b == Some(block)) {
            let names = match self.opts.method {
                Method::Method1 => ["Xo", "Yo", "Zo", "ω", "φ", "κ"],
                Method::Method2 => ["X_pos", "Y_pos", "Z_pos", "ω_b", "φ_b", "κ_b"],
            };
            return format!("image {} {}", self.block.images[i].name, names[comp]);
        }
        if let Some(p) = self.point_block.iter().position(|b| *b == block) {
            return format!("point {} {}", self.block.points[p].name, ["X", "Y", "Z"][comp]);
        }
        format!("block {block}[{comp}]")
    }

    /// What a user can do about an undetermined parameter.
    pub fn param_hint(&self, block: usize, comp: usize) -> &'static str {
        if Some(block) == self.lever_block {
            return if comp == 2 {
                "add a vertical control point or fix it"
            } else {
                "fly strips in opposite directions, add horizontal control, or fix it"
            };
        }
        if Some(block) == self.boresight_block {
            return "fly strips in opposite directions and at two heights, or fix it";
        }
        if Some(block) == self.iop_block {
            return "fix it, or fly at two heights with control";
        }
        "add observations or control"
    }

    fn image_residual(&self, k: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
        let o = &self.block.observations[k];
        let cam = &self.block.camera;
        let b_img = self.image_block[o.image].unwrap();
        let s = x.block(b_img);
        let t = Vec3::new(s[0], s[1], s[2]);
        let angles = Vec3::new(s[3], s[4], s[5]);
        let r_img = rotation_opk(&angles);
        let xg = x.vec3(self.point_block[o.point]);
        let iop = self.iop(x);
        let c = iop[0];
        let (r_c, d, p_cam) = match self.opts.method {
            Method::Method1 => (r_img, r_img.transpose() * (xg - t), None),
            Method::Method2 => {
                let r_cb = rotation_opk(&self.boresight(x));
                let rc = r_img * r_cb;
                let la = self.lever_arm(x);
                (rc, rc.transpose() * (xg - t) + la, Some(r_cb))
            }
        };
        // Measured photo coordinates, relative to the principal point, corrected (Eq. 1).
        let (xc, yc) = crate::geometry::photo_from_pixel(
            cam.width_px,
            cam.height_px,
            cam.pixel_size_mm,
            0.0,
            0.0,
            o.col_px,
            o.row_px,
        );
        let (xb, yb) = (xc - iop[1], yc - iop[2]);
        let (dx, dy) = distortion(&iop, xb, yb);
        let sigma_mm = o.sigma_px * cam.pixel_size_mm;
        let inv = 1.0 / sigma_mm;
        r[0] = (xb - dx + c * d[0] / d[2]) * inv;
        r[1] = (yb - dy + c * d[1] / d[2]) * inv;
        let Some(jac) = jac else { return };
        // ∂r/∂d
        let dr_dd = [
            [c / d[2] * inv, 0.0, -c * d[0] / (d[2] * d[2]) * inv],
            [0.0, c / d[2] * inv, -c * d[1] / (d[2] * d[2]) * inv],
        ];
        let width: usize = self.residuals[k].params.iter().map(|&b| self.dims[b]).sum();
        let mut put = |row: usize, col: usize, v: f64| jac[row * width + col] = v;
        let mul = |m: &Mat3, row: usize, col: usize| -> f64 {
            // (∂r/∂d · M)[row, col]
            dr_dd[row][0] * m[(0, col)] + dr_dd[row][1] * m[(1, col)] + dr_dd[row][2] * m[(2, col)]
        };
        let rct = r_c.transpose();
        let mut col = 0;
        // Image block.
        let derivs = rotation_opk_derivatives(&angles);
        let v = xg - t;
        for row in 0..2 {
            for a in 0..3 {
                put(row, col + a, -mul(&rct, row, a));
            }
        }
        for (j, dr) in derivs.iter().enumerate() {
            let dd = match p_cam {
                None => dr.transpose() * v,
                Some(r_cb) => (dr * r_cb).transpose() * v,
            };
            for row in 0..2 {
                put(row, col + 3 + j, dr_dd[row][0] * dd[0] + dr_dd[row][1] * dd[1] + dr_dd[row][2] * dd[2]);
            }
        }
        col += 6;
        // Point block.
        for row in 0..2 {
            for a in 0..3 {
                put(row, col + a, mul(&rct, row, a));
            }
        }
        col += 3;
        if self.opts.method == Method::Method2 {
            if self.lever_block.is_some() {
                for row in 0..2 {
                    for a in 0..3 {
                        put(row, col + a, dr_dd[row][a]);
                    }
                }
                col += 3;
            }
            if self.boresight_block.is_some() {
                let bd = rotation_opk_derivatives(&self.boresight(x));
                for (j, dr) in bd.iter().enumerate() {
                    let dd = (r_img * dr).transpose() * v;
                    for row in 0..2 {
                        put(row, col + j, dr_dd[row][0] * dd[0] + dr_dd[row][1] * dd[1] + dr_dd[row][2] * dd[2]);
                    }
                }
                col += 3;
            }
        }
        if self.iop_block.is_some() {
            let (dxy, dcoef) = distortion_derivatives(&iop, xb, yb);
            for (j, &kk) in self.iop_free.iter().enumerate() {
                let (gx, gy) = match kk {
                    0 => (d[0] / d[2], d[1] / d[2]),
                    1 => (-1.0 + dxy[0][0], dxy[1][0]),
                    2 => (dxy[0][1], -1.0 + dxy[1][1]),
                    _ => (-dcoef[0][kk - 3], -dcoef[1][kk - 3]),
                };
                put(0, col + j, gx * inv);
                put(1, col + j, gy * inv);
            }
        }
    }

    /// Rotation residual `log(R_obsᵀ · A(θ) · B)` / σ, where the image rotation `A` depends on
    /// the image angles and `B` on the boresight (Method 1: `B = R_cbᵀ`).
    fn attitude_residual(&self, image: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
        let im = &self.block.images[image];
        let b = self.image_block[image].unwrap();
        let s = x.block(b);
        let angles = Vec3::new(s[3], s[4], s[5]);
        let ra = rotation_opk(&angles);
        let m1 = self.opts.method == Method::Method1;
        let beta = self.boresight(x);
        let r_cb = rotation_opk(&beta);
        let implied = if m1 { ra * r_cb.transpose() } else { ra };
        let e = im.body_to_ground.transpose() * implied;
        let phi = log_so3(&e);
        r[..3].copy_from_slice(im.sigma_att.whiten(&phi).as_slice());
        let Some(jac) = jac else { return };
        let jinv = so3_right_jacobian_inv(&phi);
        let with_bs = m1 && self.boresight_block.is_some();
        let width = if with_bs { 9 } else { 6 };
        let derivs = rotation_opk_derivatives(&angles);
        // Right perturbation: Eᵀ dE = (implied)ᵀ d(implied).
        for (j, dr) in derivs.iter().enumerate() {
            let d_implied = if m1 { dr * r_cb.transpose() } else { *dr };
            let g = jinv * vee(&(implied.transpose() * d_implied));
            for a in 0..3 {
                jac[a * width + j] = 0.0;
                jac[a * width + 3 + j] = g[a];
            }
        }
        if with_bs {
            let bd = rotation_opk_derivatives(&beta);
            for (j, dr) in bd.iter().enumerate() {
                let d_implied = ra * dr.transpose();
                let g = jinv * vee(&(implied.transpose() * d_implied));
                for a in 0..3 {
                    jac[a * width + 6 + j] = g[a];
                }
            }
        }
        im.sigma_att.whiten_rows(jac, width);
    }

    fn position_residual(&self, image: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
        let im = &self.block.images[image];
        let b = self.image_block[image].unwrap();
        let s = x.block(b);
        let t = Vec3::new(s[0], s[1], s[2]);
        let angles = Vec3::new(s[3], s[4], s[5]);
        let m1 = self.opts.method == Method::Method1;
        // Method 1: X_o + R_c P − X_pos (Eq. 2); Method 2: X_pos(unknown) − X_pos(observed).
        let la = self.lever_arm(x);
        let rc = rotation_opk(&angles);
        let model = if m1 { t + rc * la } else { t };
        r[..3].copy_from_slice(im.sigma_pos.whiten(&(model - im.pos_m)).as_slice());
        let Some(jac) = jac else { return };
        let with_la = m1 && self.lever_block.is_some();
        let width = if with_la { 9 } else { 6 };
        jac.iter_mut().for_each(|v| *v = 0.0);
        for a in 0..3 {
            jac[a * width + a] = 1.0;
        }
        if m1 {
            let derivs = rotation_opk_derivatives(&angles);
            for (j, dr) in derivs.iter().enumerate() {
                let g = dr * la;
                for a in 0..3 {
                    jac[a * width + 3 + j] = g[a];
                }
            }
            if with_la {
                for a in 0..3 {
                    for c in 0..3 {
                        jac[a * width + 6 + c] = rc[(a, c)];
                    }
                }
            }
        }
        im.sigma_pos.whiten_rows(jac, width);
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
    fn evaluate(&self, k: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
        match self.kinds[k] {
            ResidualKind::Image { obs } => self.image_residual(obs, x, r, jac),
            ResidualKind::PosPosition { image } => self.position_residual(image, x, r, jac),
            ResidualKind::PosAttitude { image } => self.attitude_residual(image, x, r, jac),
            ResidualKind::Control { point } => {
                // σ along the point's own axes, turned into the block frame (io::control).
                let c = self.block.points[point].control.as_ref().unwrap();
                let xg = x.vec3(self.point_block[point]);
                c.whitening().whiten(&(xg - c.position_m), r, jac);
            }
            ResidualKind::LeverArmPrior => {
                let s = self.opts.lever_arm_sigma_m.unwrap();
                let la = self.lever_arm(x);
                for a in 0..3 {
                    r[a] = (la[a] - self.opts.lever_arm_m[a]) / s[a];
                }
                if let Some(jac) = jac {
                    jac.iter_mut().for_each(|v| *v = 0.0);
                    for a in 0..3 {
                        jac[a * 3 + a] = 1.0 / s[a];
                    }
                }
            }
            ResidualKind::BoresightPrior => {
                let s = self.opts.boresight_sigma_rad.unwrap();
                let beta = self.boresight(x);
                let r_cb = rotation_opk(&beta);
                let e = rotation_opk(&self.opts.boresight_rad).transpose() * r_cb;
                let phi = log_so3(&e);
                for a in 0..3 {
                    r[a] = phi[a] / s[a];
                }
                if let Some(jac) = jac {
                    let jinv = so3_right_jacobian_inv(&phi);
                    let bd = rotation_opk_derivatives(&beta);
                    for (j, dr) in bd.iter().enumerate() {
                        let g = jinv * vee(&(r_cb.transpose() * dr));
                        for a in 0..3 {
                            jac[a * 3 + j] = g[a] / s[a];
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

    /// A small two-strip block with distortion, noise-free observations, perturbed start.
    fn small_block() -> Block {
        let camera = Camera {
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
        };
        let la = Vec3::new(0.5, 0.5, 1.0);
        let bs = rotation_opk(&Vec3::new(0.5f64.to_radians(), 0.5f64.to_radians(), 181f64.to_radians()));
        let mut images = Vec::new();
        let mut poses = Vec::new();
        for s in 0..2 {
            for k in 0..3 {
                let heading: f64 = if s == 0 { 0.0 } else { std::f64::consts::PI };
                let rb = rotation_opk(&Vec3::new(0.01 * k as f64, -0.01, heading + 0.02 * k as f64));
                let pos = Vec3::new(100.0 * k as f64, 150.0 * s as f64, 800.0 + 10.0 * s as f64);
                poses.push(CameraPose::from_pos(&pos, &rb, &la, &bs));
                images.push(BlockImage {
                    name: format!("i{s}{k}"),
                    pos_m: pos,
                    body_to_ground: rb,
                    // Half the images with full covariances (σ along a turned frame and along
                    // the body axes of tilted angles), so that the whitening is checked too.
                    sigma_pos: if k == 1 {
                        crate::block::Sigma3::along(
                            Vec3::new(0.05, 0.08, 0.2),
                            &rotation_opk(&Vec3::new(0.3, -0.2, 0.9)),
                        )
                        .unwrap()
                    } else {
                        crate::block::Sigma3::isotropic(0.1)
                    },
                    sigma_att: if k == 1 {
                        crate::block::Sigma3::along(
                            Vec3::new(5.0, 8.0, 30.0) / crate::geometry::ARCSEC_PER_RAD,
                            &crate::geometry::rph_angle_axes_body(0.2, 0.4),
                        )
                        .unwrap()
                    } else {
                        crate::block::Sigma3::isotropic(10.0 / crate::geometry::ARCSEC_PER_RAD)
                    },
                });
            }
        }
        let mut points = Vec::new();
        let mut observations = Vec::new();
        for gx in 0..5 {
            for gy in 0..4 {
                let p = Vec3::new(-50.0 + 60.0 * gx as f64, -40.0 + 60.0 * gy as f64, 5.0 * (gx as f64).sin());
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
                points.push(BlockPoint { name: format!("p{pi}"), control });
                for (i, pose) in poses.iter().enumerate() {
                    if let Some((c, r)) = camera.project(&pose.center_m, &pose.cam_to_ground, &p) {
                        if camera.contains_pixel(c, r) {
                            observations.push(BlockObservation {
                                image: i,
                                point: pi,
                                col_px: c,
                                row_px: r,
                                sigma_px: 0.5,
                            });
                        }
                    }
                }
            }
        }
        Block { camera, images, points, observations, frame: None }
    }

    fn opts(method: Method) -> ModelOptions {
        ModelOptions {
            method,
            lever_arm_m: Vec3::new(0.3, 0.6, 0.8),
            boresight_rad: Vec3::new(0.4f64.to_radians(), 0.6f64.to_radians(), 180.9f64.to_radians()),
            estimate_lever_arm: true,
            estimate_boresight: true,
            lever_arm_sigma_m: Some(Vec3::repeat(1.0)),
            boresight_sigma_rad: Some(Vec3::repeat(0.01)),
            estimate_iop: [true; 8],
            use_pos: true,
        }
    }

    fn check_jacobians(method: Method) {
        let block = small_block();
        let prob = IsoProblem::new(&block, opts(method));
        let pts: Vec<Vec3> = (0..block.points.len())
            .map(|p| Vec3::new(-50.0 + 60.0 * (p / 4) as f64, -40.0 + 60.0 * (p % 4) as f64, 1.0))
            .collect();
        let mut x = prob.initial_params(&pts);
        // Move away from the initial point so every term is exercised.
        for (i, v) in x.values.iter_mut().enumerate() {
            *v += 1e-3 * ((i * 7919 % 13) as f64 - 6.0) * v.abs().max(1e-3) * 1e-2;
        }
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
                    let idx = x.offsets[b] + c;
                    let h = 1e-5 * x.values[idx].abs().max(1.0);
                    let mut xp = x.clone();
                    xp.values[idx] += h;
                    let mut xm = x.clone();
                    xm.values[idx] -= h;
                    let (mut rp, mut rm) = (vec![0.0; rb.dim], vec![0.0; rb.dim]);
                    prob.evaluate(k, &xp, &mut rp, None);
                    prob.evaluate(k, &xm, &mut rm, None);
                    for row in 0..rb.dim {
                        let fd = (rp[row] - rm[row]) / (2.0 * h);
                        let an = jac[row * width + col + c];
                        let tol = 1e-5 * fd.abs().max(an.abs()).max(1.0);
                        assert!(
                            (fd - an).abs() < tol,
                            "{:?} {:?}: ∂r{row}/∂{} analytic {an} vs finite difference {fd}",
                            method,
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

    #[test]
    fn method1_jacobians_match_central_differences() {
        check_jacobians(Method::Method1);
    }

    #[test]
    fn method2_jacobians_match_central_differences() {
        check_jacobians(Method::Method2);
    }

    #[test]
    fn residuals_vanish_at_truth() {
        let block = small_block();
        for method in [Method::Method1, Method::Method2] {
            let mut o = opts(method);
            o.lever_arm_m = Vec3::new(0.5, 0.5, 1.0);
            o.boresight_rad = Vec3::new(0.5f64.to_radians(), 0.5f64.to_radians(), 181f64.to_radians());
            let prob = IsoProblem::new(&block, o);
            let pts: Vec<Vec3> = (0..block.points.len())
                .map(|p| {
                    Vec3::new(
                        -50.0 + 60.0 * (p / 4) as f64,
                        -40.0 + 60.0 * (p % 4) as f64,
                        5.0 * ((p / 4) as f64).sin(),
                    )
                })
                .collect();
            let x = prob.initial_params(&pts);
            for (k, rb) in prob.residual_blocks().iter().enumerate() {
                let mut r = vec![0.0; rb.dim];
                prob.evaluate(k, &x, &mut r, None);
                assert!(r.iter().all(|v| v.abs() < 1e-6), "{method:?} {:?}: {r:?}", prob.kinds[k]);
            }
        }
    }
}
