//! The precision planner: adjusts the noise-free block of a flight plan and reports the
//! precision the plan can deliver, so that a flight can be judged before it is flown.

use anyhow::Result;
use serde::Serialize;

use super::{simulate, BlockSpec};
use crate::adjust::iso::{run_iso, IsoError, IsoOptions};
use crate::adjust::model::{Method, ModelOptions, Mount};
use crate::geometry::Vec3;

/// IOP estimated by the plan, as a photogrammetrist would self-calibrate in flight.
pub const PLANNED_IOP: [&str; 3] = ["c", "xp", "yp"];

#[derive(Clone, Debug, Serialize)]
pub struct Plan {
    pub block: String,
    pub images: usize,
    pub points: usize,
    pub observations: usize,
    /// Set when the adjustment cannot be done: what the flight does not determine.
    pub not_determined: Vec<String>,
    pub lever_arm_sigma_m: Option<[f64; 3]>,
    pub boresight_sigma_arcsec: Option<[f64; 3]>,
    pub iop_sigma: Vec<(String, f64)>,
    pub calibration_names: Vec<String>,
    pub calibration_correlation: Vec<Vec<f64>>,
    /// RMS over the check points of their predicted σ per axis (m).
    pub check_sigma_rms_m: Option<[f64; 3]>,
    pub warnings: Vec<crate::warnings::Warning>,
    /// A rig: each camera's predicted σ (the keys above are the reference camera's).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<crate::adjust::iso::CameraCalibration>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub relative_orientation: Vec<crate::adjust::iso::RelativeOrientation>,
}

pub fn plan(spec: &BlockSpec) -> Result<Plan> {
    let mut quiet = spec.clone();
    quiet.image_noise_px = 0.0;
    quiet.pos_position_sigma_m = 0.0;
    quiet.pos_attitude_sigma_arcsec = 0.0;
    quiet.blunder_fraction = 0.0;
    for c in &mut quiet.control {
        c.sigma_m = c.sigma_m.max(1e-6);
    }
    let sim = simulate(&quiet);
    // A-priori σ are those of the real flight.
    let block = sim.block(
        spec.image_noise_px.max(0.01),
        spec.pos_position_sigma_m.max(1e-3),
        spec.pos_attitude_sigma_arcsec.max(0.01),
    )?;
    let mut estimate_iop = [false; 8];
    for n in PLANNED_IOP {
        estimate_iop[crate::geometry::IOP_NAMES.iter().position(|x| *x == n).unwrap()] = true;
    }
    // Planned at the true mounting of every camera.
    let mounts = spec
        .cameras()
        .iter()
        .map(|c| Mount {
            lever_arm_m: Vec3::from(c.lever_arm_m),
            boresight_rad: Vec3::from(c.boresight_deg.map(f64::to_radians)),
            estimate_lever_arm: true,
            estimate_boresight: true,
            lever_arm_sigma_m: None,
            boresight_sigma_rad: None,
            estimate_iop,
        })
        .collect();
    let model = ModelOptions {
        method: Method::Method2,
        mounts,
        use_pos: true,
        gnss_shift: spec.gnss_model,
        event_time_offset: spec.estimate_event_offset,
    };
    let mut opts = IsoOptions::new(model);
    opts.huber_sigma = None;
    opts.snooping_critical = None;
    opts.apriori_sigma0 = true;
    let mut p = Plan {
        block: spec.name.clone(),
        images: block.images.len(),
        points: block.points.len(),
        observations: block.observations.len(),
        not_determined: Vec::new(),
        lever_arm_sigma_m: None,
        boresight_sigma_arcsec: None,
        iop_sigma: Vec::new(),
        calibration_names: Vec::new(),
        calibration_correlation: Vec::new(),
        check_sigma_rms_m: None,
        warnings: Vec::new(),
        cameras: Vec::new(),
        relative_orientation: Vec::new(),
    };
    match run_iso(&block, &opts).map_err(IsoError::into_root) {
        Ok(r) => {
            p.lever_arm_sigma_m = r.lever_arm_sigma_m;
            p.boresight_sigma_arcsec = r.boresight_sigma_arcsec;
            p.iop_sigma = r.iop.iter().filter_map(|(n, _, s)| s.map(|s| (n.clone(), s))).collect();
            p.calibration_names = r.calibration_names.clone();
            p.calibration_correlation = r.calibration_correlation.clone();
            let checks: Vec<[f64; 3]> =
                r.points.iter().filter(|q| q.role == "check").filter_map(|q| q.sigma_m).collect();
            if !checks.is_empty() {
                let n = checks.len() as f64;
                p.check_sigma_rms_m =
                    Some([0, 1, 2].map(|a| (checks.iter().map(|s| s[a] * s[a]).sum::<f64>() / n).sqrt()));
            }
            p.warnings = r.warnings.clone();
            p.cameras = r.cameras.clone();
            p.relative_orientation = r.relative_orientation.clone();
            // A parameter predicted far worse than the POS measures the same quantity is,
            // in practice, not determined by this flight: 5× the POS position σ for the lever
            // arm, 10× the POS attitude σ for the boresight.
            let lever_limit = 5.0 * spec.pos_position_sigma_m.max(0.01);
            let bore_limit = 10.0 * spec.pos_attitude_sigma_arcsec.max(1.0);
            // Per camera (one entry, unnamed, for a single camera).
            let cams = r.camera_calibrations();
            for cam in cams.iter() {
                let of = if cam.camera.is_empty() { String::new() } else { format!(" of camera `{}`", cam.camera) };
                if let Some(s) = cam.lever_arm_sigma_m {
                    for (a, v) in s.iter().enumerate() {
                        if *v > lever_limit {
                            let hint = if a == 2 {
                                "add a vertical control point or fix it"
                            } else {
                                "fly strips in opposite directions, add horizontal control, or fix it"
                            };
                            p.not_determined.push(format!(
                                "lever arm {}{of} (predicted σ {v:.2} m > {lever_limit:.2} m): {hint}",
                                ["x", "y", "z"][a]
                            ));
                        }
                    }
                }
                if let Some(s) = cam.boresight_sigma_arcsec {
                    for (a, v) in s.iter().enumerate() {
                        if *v > bore_limit {
                            p.not_determined.push(format!("boresight {}{of} (predicted σ {v:.0}\" > {bore_limit:.0}\"): fly strips in opposite directions, or fix it", ["Δω", "Δφ", "Δκ"][a]));
                        }
                    }
                }
            }
            // A rig: cameras whose offset from the reference camera the tie points resolve no
            // better than its own length (multispectral bands cm apart) have lever arms that
            // only their POS ties apart.
            for ro in &r.relative_orientation {
                let Some(sig) = ro.offset_sigma_m else { continue };
                let length = Vec3::from(ro.offset_m).norm();
                let worst = sig.iter().fold(0.0f64, |m, v| m.max(*v));
                if length < 2.0 * worst {
                    p.not_determined.push(format!(
                        "the offset of camera `{}` from `{}` ({length:.3} m, predicted σ up to {worst:.3} m) is below the tie points' precision: hold the lever arms' differences from a survey of the rig",
                        ro.camera, ro.reference
                    ));
                }
            }
        }
        Err(IsoError::NotDetermined(msgs)) => p.not_determined = msgs,
        Err(e) => return Err(e.into()),
    }
    Ok(p)
}

impl Plan {
    pub fn text(&self) -> String {
        let mut s = format!(
            "plan for `{}`: {} images, {} points, {} observations\n",
            self.block, self.images, self.points, self.observations
        );
        if let Some(l) = self.lever_arm_sigma_m {
            s += &format!("predicted σ lever arm (m):        {:.3} {:.3} {:.3}\n", l[0], l[1], l[2]);
        }
        if let Some(b) = self.boresight_sigma_arcsec {
            s += &format!("predicted σ boresight (arcsec):   {:.1} {:.1} {:.1}\n", b[0], b[1], b[2]);
        }
        for (n, v) in &self.iop_sigma {
            s += &format!("predicted σ IOP {n} (mm):          {v:.4}\n");
        }
        if let Some(c) = self.check_sigma_rms_m {
            s += &format!("expected check-point σ (m):       {:.3} {:.3} {:.3}\n", c[0], c[1], c[2]);
        }
        for c in &self.cameras {
            if let (Some(l), Some(b)) = (c.lever_arm_sigma_m, c.boresight_sigma_arcsec) {
                s += &format!(
                    "camera {:<10} predicted σ lever arm (m) {:.3} {:.3} {:.3}, boresight (arcsec) {:.1} {:.1} {:.1}\n",
                    c.camera, l[0], l[1], l[2], b[0], b[1], b[2]
                );
            }
        }
        for ro in &self.relative_orientation {
            if let (Some(r), Some(o)) = (ro.rotation_sigma_arcsec, ro.offset_sigma_m) {
                s += &format!(
                    "camera {:<10} relative to {}: predicted σ rotation (arcsec) {:.1} {:.1} {:.1}, offset (m) {:.3} {:.3} {:.3}\n",
                    ro.camera, ro.reference, r[0], r[1], r[2], o[0], o[1], o[2]
                );
            }
        }
        // A rig's matrix has dozens of rows: only its strong correlations are listed.
        if !self.cameras.is_empty() {
            let n = &self.calibration_names;
            let strong: Vec<String> = (0..n.len())
                .flat_map(|i| (0..i).map(move |j| (i, j)))
                .filter(|&(i, j)| self.calibration_correlation[i][j].abs() > 0.9)
                .map(|(i, j)| format!("  {} ↔ {}: {:.2}", n[i], n[j], self.calibration_correlation[i][j]))
                .collect();
            if !strong.is_empty() {
                s += "correlations of the calibration parameters above 0.9:\n";
                s += &(strong.join("\n") + "\n");
            }
        } else if !self.calibration_names.is_empty() {
            s += "correlations of the calibration parameters:\n";
            s += &format!("{:>14}", "");
            for n in &self.calibration_names {
                s += &format!("{:>10}", n.replace("lever arm ", "P").replace("boresight ", "").replace("IOP ", ""));
            }
            s += "\n";
            for (i, n) in self.calibration_names.iter().enumerate() {
                s += &format!("{n:>14}");
                for v in &self.calibration_correlation[i] {
                    s += &format!("{v:>10.2}");
                }
                s += "\n";
            }
        }
        if self.not_determined.is_empty() {
            s += "every mounting parameter and planned IOP is determined by this flight\n";
        } else {
            s += "NOT DETERMINED by this flight:\n";
            for m in &self.not_determined {
                s += &format!("  - {m}\n");
            }
        }
        for w in &self.warnings {
            s += &format!("warning: {w}\n");
        }
        s
    }
}
