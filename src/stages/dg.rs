//! Stage `dg`: direct georeferencing with the nominal (a-priori) mounting parameters.

use std::collections::BTreeMap;

use super::{Ctx, Stage, StageId, StageOutput};
use crate::dg::dg_run;
use crate::io::results::{dg_points_csv, points_crs_csv, OutputCrs};
use crate::workspace::Dependencies;
use anyhow::Result;

pub struct DgStage;

impl Stage for DgStage {
    /// The block (inputs, tie points, heading flips) and the pairs stage's nominal mounting.
    fn upstream(&self) -> &'static [StageId] {
        &[StageId::Ingest, StageId::Pairs, StageId::Matches, StageId::Tracks]
    }

    fn reads(&self, ctx: &Ctx, d: &mut Dependencies) -> Result<()> {
        let c = &ctx.cfg.config;
        d.config_value("camera", &c.camera);
        super::rig_keys(c, d);
        d.config_value("sigma", &c.sigma);
        d.config_value("mounting.lever_arm_m", &c.mounting.lever_arm_m);
        d.config_value("mounting.boresight_deg", &c.mounting.boresight_deg);
        // The nominal mounting's σ enter the DG points' σ.
        d.config_value("mounting.lever_arm_sigma_m", &c.mounting.lever_arm_sigma_m);
        d.config_value("mounting.boresight_sigma_arcsec", &c.mounting.boresight_sigma_arcsec);
        d.config_value("dg", &c.dg);
        d.config_value("frames.fix_heading_flips", &c.frames.fix_heading_flips);
        d.config_value("crs.output", &c.crs.output());
        ctx.geoid_file(d)?;
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<StageOutput> {
        let (block, _) = ctx.load_block()?;
        let (lever_arm_m, boresight_deg) = ctx.nominal_mounting()?;
        // The nominal mounting's σ where the configuration gives them ([mounting] *_sigma_*).
        let m = &ctx.cfg.config.mounting;
        let cov = (m.lever_arm_sigma_m.is_some() || m.boresight_sigma_arcsec.is_some()).then(|| {
            let la = m.lever_arm_sigma_m.unwrap_or([0.0; 3]);
            let bs = m.boresight_sigma_arcsec.unwrap_or([0.0; 3]).map(|s| s / crate::geometry::ARCSEC_PER_RAD);
            nalgebra::Matrix6::from_diagonal(&nalgebra::Vector6::new(
                la[0] * la[0],
                la[1] * la[1],
                la[2] * la[2],
                bs[0] * bs[0],
                bs[1] * bs[1],
                bs[2] * bs[2],
            ))
        });
        let rig = &ctx.cfg.config.rig;
        let r = if block.is_rig() {
            // Each [[camera]] with its own nominal mounting (the rig's mounting σ do not
            // enter the DG σ yet).
            let setups: Vec<crate::dg::DgSetup> = rig
                .iter()
                .map(|c| crate::dg::DgSetup {
                    camera: c.iop.clone(),
                    lever_arm_m: c.lever_arm_m,
                    boresight_deg: c.boresight_deg,
                })
                .collect();
            crate::dg::dg_run_rig("dg_nominal", &block, &setups, ctx.cfg.config.dg.min_rays, None)
        } else {
            dg_run(
                "dg_nominal",
                &block,
                block.camera(),
                lever_arm_m,
                boresight_deg,
                ctx.cfg.config.dg.min_rays,
                cov.as_ref(),
            )
        };
        let mut artifacts = BTreeMap::new();
        ctx.ws.write_json_artifact("dg", "dg_nominal.json", &r, false, &mut artifacts)?;
        ctx.ws.write_artifact("dg", "dg_nominal_points.csv", &dg_points_csv(&r), &mut artifacts)?;
        if let (Some(crs), Some(frame)) = (ctx.output_crs(&block)?, block.frame.as_ref()) {
            let pts = r.points.iter().map(|p| (p.point.as_str(), p.role.as_str(), p.position_m, Some(p.sigma_m)));
            let bytes = points_crs_csv(pts, &OutputCrs { crs: &crs, frame })
                .map_err(|e| anyhow::anyhow!("DG points in {}: {e}", crs.definition))?;
            ctx.ws.write_artifact("dg", "dg_nominal_points_crs.csv", &bytes, &mut artifacts)?;
        }
        let report = serde_json::json!({
            "points": r.points.len(),
            "not_intersected": r.not_intersected,
            "rays": r.rays,
            "residual_rms_px": r.residual_rms_px,
            "y_parallax_rms_px": r.y_parallax_rms_px,
        });
        Ok(StageOutput { artifacts, report, skipped: false })
    }
}
