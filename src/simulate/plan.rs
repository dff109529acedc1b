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
    let model = ModelOptions { method: Method::Method2, mounts, use_pos: true };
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
            p.warnings = r.warnings;
            // A parameter predicted far worse than the POS measures the same quantity is,
            // in practice, not determined by this flight: 5× the POS position σ for the lever
            // arm, 10× the POS attitude σ for the boresight.
            let lever_limit = 5.0 * spec.pos_position_sigma_m.max(0.01);
            let bore_limit = 10.0 * spec.pos_attitude_sigma_arcsec.max(1.0);
            if let Some(s) = r.lever_arm_sigma_m {
                for (a, v) in s.iter().enumerate() {
                    if *v > lever_limit {
                        let hint = if a == 2 {
                            "add a vertical control point or fix it"
                        } else {
                            "fly strips in opposite directions, add horizontal control, or fix it"
                        };
                        p.not_determined.push(format!(
                            "lever arm {} (predicted σ {v:.2} m > {lever_limit:.2} m): {hint}",
                            ["x", "y", "z"][a]
                        ));
                    }
                }
            }
            if let Some(s) = r.boresight_sigma_arcsec {
                for (a, v) in s.iter().enumerate() {
                    if *v > bore_limit {
                        p.not_determined.push(format!("boresight {} (predicted σ {v:.0}\" > {bore_limit:.0}\"): fly strips in opposite directions, or fix it", ["Δω", "Δφ", "Δκ"][a]));
                    }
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
        if !self.calibration_names.is_empty() {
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
