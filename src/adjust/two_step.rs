//! Two-step mounting calibration (paper section 3), the industry baseline the single-step
//! methods are judged against: an aerial triangulation without POS gives every image's EOP;
//! each image's EOP and POS then give one lever-arm and boresight estimate through Eq. 2 and
//! Eq. 3, and the estimates are combined by a weighted average (Skaloud), optionally leaving out
//! the images at the ends of the strips.

use serde::{Deserialize, Serialize};

use super::iso::{run_iso, IsoError, IsoOptions, IsoResult};
use crate::block::Block;
use crate::geometry::{exp_so3, log_so3, opk_from_rotation, rotation_opk, wrap_two_pi, Mat3, Vec3, ARCSEC_PER_RAD};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PerImageEstimate {
    pub image: String,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    /// Weight of the image in the average (inverse σ² of its EOP position / attitude).
    pub weight_position: f64,
    pub weight_attitude: f64,
    pub used: bool,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TwoStepDetails {
    pub per_image: Vec<PerImageEstimate>,
    pub left_out: Vec<String>,
    /// Weighted standard deviation of the per-image estimates around their mean.
    pub lever_arm_spread_m: [f64; 3],
    pub boresight_spread_arcsec: [f64; 3],
    /// The σ the AT's datum gives the mean: the part of its EOP errors common to the images,
    /// which does not average out (propagated from the AT's covariance between different
    /// images; negative where those cross terms are: the errors partly cancel in the mean).
    /// `None` above the dense size, where the σ are the spread's alone.
    #[serde(default)]
    pub lever_arm_datum_sigma_m: Option<[f64; 3]>,
    #[serde(default)]
    pub boresight_datum_sigma_arcsec: Option<[f64; 3]>,
}

/// Images at the two ends of every strip. Strips are runs of consecutive images (POS order)
/// flown at a similar heading with a regular spacing.
pub fn strip_ends(block: &Block, images: &[usize]) -> Vec<usize> {
    let heading = |i: usize| {
        let x = block.images[i].body_to_ground * Vec3::x();
        x[1].atan2(x[0])
    };
    let mut ends = Vec::new();
    let mut start = 0;
    // Exposure spacing of the current strip, set by its first step.
    let mut strip_step: Option<f64> = None;
    for k in 1..=images.len() {
        let breaks = k == images.len() || {
            let (a, b) = (images[k - 1], images[k]);
            let dh = (heading(b) - heading(a) + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            let step = (block.images[b].pos_m - block.images[a].pos_m).norm();
            let jump = strip_step.is_some_and(|s| step > 1.8 * s || step < 0.5 * s);
            if strip_step.is_none() && dh.abs() <= 20f64.to_radians() {
                strip_step = Some(step);
            }
            dh.abs() > 20f64.to_radians() || jump
        };
        if breaks {
            ends.push(images[start]);
            if k - 1 > start {
                ends.push(images[k - 1]);
            }
            start = k;
            strip_step = None;
        }
    }
    ends
}

/// Runs the two-step calibration. `opts.model` gives the IOP to estimate in the AT; mounting
/// and POS do not enter the AT.
pub fn run_two_step(
    block: &Block,
    opts: &IsoOptions,
    leave_out_strip_ends: bool,
) -> Result<(IsoResult, TwoStepDetails), IsoError> {
    let mut at_opts = opts.clone();
    at_opts.model.use_pos = false;
    for m in &mut at_opts.model.mounts {
        m.estimate_lever_arm = false;
        m.estimate_boresight = false;
    }
    at_opts.model.method = super::model::Method::Method1;
    at_opts.keep_eop_covariance = true;
    let mut at = run_iso(block, &at_opts).map_err(|e| match e.into_root() {
        IsoError::NotDetermined(mut m) => {
            m.push("two-step calibration needs an aerial triangulation without POS: add full control points (at least 3, well spread) or use method1/method2".into());
            IsoError::NotDetermined(m)
        }
        e => e,
    })?;
    let index: std::collections::HashMap<&str, usize> =
        block.images.iter().enumerate().map(|(i, im)| (im.name.as_str(), i)).collect();
    let adjusted: Vec<usize> = at.images.iter().map(|r| index[r.image.as_str()]).collect();
    let ends = if leave_out_strip_ends { strip_ends(block, &adjusted) } else { Vec::new() };
    let mut per_image = Vec::new();
    let mut est_la = Vec::new();
    let mut est_rot: Vec<(Mat3, f64, f64)> = Vec::new();
    // Per used image: its row in the AT's EOP covariance and the Jacobians of its lever-arm
    // and boresight estimates with respect to its EOP `[X, Y, Z, ω, φ, κ]`.
    let mut sensitivity: Vec<(usize, nalgebra::Matrix3x6<f64>, nalgebra::Matrix3x6<f64>)> = Vec::new();
    for (k, r) in at.images.iter().enumerate() {
        let i = adjusted[k];
        let im = &block.images[i];
        let r_c = rotation_opk(&Vec3::from(r.opk_deg.map(f64::to_radians)));
        let x_o = Vec3::from(r.center_m);
        // Eq. 2: X_pos = X_o + R_c P  →  P = R_cᵀ (X_pos − X_o); Eq. 3: R_c^b = R_bᵀ R_c.
        let la = r_c.transpose() * (im.pos_m - x_o);
        let r_cb = im.body_to_ground.transpose() * r_c;
        let sp = r.sigma_position_m.map(|s| (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]) / 3.0).unwrap_or(1.0);
        let sa = r.sigma_attitude_arcsec.map(|s| (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]) / 3.0).unwrap_or(1.0);
        let used = !ends.contains(&i);
        let bs = opk_from_rotation(&r_cb);
        per_image.push(PerImageEstimate {
            image: r.image.clone(),
            lever_arm_m: [la[0], la[1], la[2]],
            boresight_deg: [bs[0].to_degrees(), bs[1].to_degrees(), wrap_two_pi(bs[2]).to_degrees()],
            weight_position: 1.0 / sp,
            weight_attitude: 1.0 / sa,
            used,
        });
        if used {
            est_la.push((la, 1.0 / sp));
            est_rot.push((r_cb, 1.0 / sa, 0.0));
            // P = R_cᵀ(X_pos − X_o): δP = −R_cᵀ δX_o + [P]× δθ, δθ = J δ(ω,φ,κ) the camera's
            // right perturbation, which is also the boresight's (R_c^b = R_bᵀ R_c).
            if let Some(row) = at.eop_covariance.as_ref().and_then(|c| c.images.iter().position(|n| *n == r.image)) {
                let j = crate::geometry::opk_angle_axes_body(&Vec3::from(r.opk_deg.map(f64::to_radians)));
                let mut g_la = nalgebra::Matrix3x6::zeros();
                g_la.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-r_c.transpose()));
                g_la.fixed_view_mut::<3, 3>(0, 3).copy_from(&(crate::geometry::skew(&la) * j));
                let mut g_bs = nalgebra::Matrix3x6::zeros();
                g_bs.fixed_view_mut::<3, 3>(0, 3).copy_from(&j);
                sensitivity.push((row, g_la, g_bs));
            }
        }
    }
    if est_la.len() < 2 {
        return Err(IsoError::NotDetermined(vec![
            "two-step calibration needs at least two adjusted images outside the strip ends".into(),
        ]));
    }
    // Weighted mean lever arm; weighted mean rotation (iterated in the tangent space).
    let wsum: f64 = est_la.iter().map(|e| e.1).sum();
    let la_mean = est_la.iter().map(|(v, w)| v * *w).sum::<Vec3>() / wsum;
    let mut mean = est_rot[0].0;
    for _ in 0..10 {
        let ws: f64 = est_rot.iter().map(|e| e.1).sum();
        let d = est_rot.iter().map(|(r, w, _)| log_so3(&(mean.transpose() * r)) * *w).sum::<Vec3>() / ws;
        mean *= exp_so3(&d);
        if d.norm() < 1e-15 {
            break;
        }
    }
    // Spread of the per-image estimates and the σ of their mean (n_eff from the weights).
    let n = est_la.len() as f64;
    let spread = |devs: &[(Vec3, f64)]| -> Vec3 {
        let ws: f64 = devs.iter().map(|d| d.1).sum();
        Vec3::from_iterator(
            (0..3).map(|a| (devs.iter().map(|(d, w)| w * d[a] * d[a]).sum::<f64>() / ws * n / (n - 1.0)).sqrt()),
        )
    };
    let la_dev: Vec<(Vec3, f64)> = est_la.iter().map(|(v, w)| (v - la_mean, *w)).collect();
    let bs_dev: Vec<(Vec3, f64)> = est_rot.iter().map(|(r, w, _)| (log_so3(&(mean.transpose() * r)), *w)).collect();
    let la_spread = spread(&la_dev);
    let bs_spread = spread(&bs_dev);
    // The AT's datum error: the weighted means' covariance from the EOP covariances between
    // different images (the same image's part is in the spread already). Each estimate's weight
    // is its share of the weighted mean.
    let datum = at.eop_covariance.as_ref().filter(|_| sensitivity.len() == est_la.len()).map(|c| {
        let (wl, wr): (f64, f64) = (est_la.iter().map(|e| e.1).sum(), est_rot.iter().map(|e| e.1).sum());
        let mut v_la = Mat3::zeros();
        let mut v_bs = Mat3::zeros();
        for (a, (ra, ga_la, ga_bs)) in sensitivity.iter().enumerate() {
            for (b, (rb, gb_la, gb_bs)) in sensitivity.iter().enumerate() {
                if a == b {
                    continue;
                }
                let cab: nalgebra::Matrix6<f64> = c.cov.fixed_view::<6, 6>(6 * ra, 6 * rb).into_owned();
                v_la += ga_la * cab * gb_la.transpose() * (est_la[a].1 * est_la[b].1 / (wl * wl));
                v_bs += ga_bs * cab * gb_bs.transpose() * (est_rot[a].1 * est_rot[b].1 / (wr * wr));
            }
        }
        // The cross terms may be negative (neighbouring images' EOP errors anticorrelated):
        // then the mean is better than the spread says.
        (v_la.diagonal(), v_bs.diagonal())
    });
    let (datum_la, datum_bs) = datum.unwrap_or((Vec3::zeros(), Vec3::zeros()));
    let bs = opk_from_rotation(&mean);
    at.lever_arm_m = [la_mean[0], la_mean[1], la_mean[2]];
    // (At least a tenth of the spread's variance stays: the cross terms rest on the a-priori
    // model, the spread on the data.)
    let total = |spread: f64, cross: f64| (spread * spread / n + cross).max(0.1 * spread * spread / n).sqrt();
    at.lever_arm_sigma_m = Some([0, 1, 2].map(|a| total(la_spread[a], datum_la[a])));
    at.boresight_deg = [bs[0].to_degrees(), bs[1].to_degrees(), wrap_two_pi(bs[2]).to_degrees()];
    at.boresight_sigma_arcsec = Some([0, 1, 2].map(|a| total(bs_spread[a], datum_bs[a]) * ARCSEC_PER_RAD));
    // The AT estimated no mounting parameters: its calibration correlations are of the IOP only.
    let left_out: Vec<String> = ends.iter().map(|&i| block.images[i].name.clone()).collect();
    let details = TwoStepDetails {
        per_image,
        left_out,
        lever_arm_spread_m: [la_spread[0], la_spread[1], la_spread[2]],
        boresight_spread_arcsec: [0, 1, 2].map(|a| bs_spread[a] * ARCSEC_PER_RAD),
        lever_arm_datum_sigma_m: datum.map(|(l, _)| [0, 1, 2].map(|a| l[a].signum() * l[a].abs().sqrt())),
        boresight_datum_sigma_arcsec: datum
            .map(|(_, b)| [0, 1, 2].map(|a| b[a].signum() * b[a].abs().sqrt() * ARCSEC_PER_RAD)),
    };
    Ok((at, details))
}
