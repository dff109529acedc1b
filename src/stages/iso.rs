//! Stage `iso`: Integrated Sensor Orientation by each configured method.

use crate::adjust::iso::IsoOptions;
use crate::adjust::model::{Method, ModelOptions, Mount};
use crate::config::Config;
use crate::geometry::{Vec3, ARCSEC_PER_RAD};

/// Adjustment options for one method from the configuration and the nominal mounting
/// `(lever_arm_m, boresight_deg)` (the configured one, or as the pairs stage turned it:
/// `stages::Ctx::nominal_mounting`).
pub fn iso_options(cfg: &Config, (lever_arm_m, boresight_deg): ([f64; 3], [f64; 3]), method: Method) -> IsoOptions {
    let m = &cfg.mounting;
    let single = Mount {
        lever_arm_m: Vec3::from(lever_arm_m),
        boresight_rad: Vec3::from(boresight_deg.map(f64::to_radians)),
        estimate_lever_arm: m.estimate_lever_arm,
        estimate_boresight: m.estimate_boresight,
        lever_arm_sigma_m: m.lever_arm_sigma_m.map(Vec3::from),
        boresight_sigma_rad: m.boresight_sigma_arcsec.map(|s| Vec3::from(s) / ARCSEC_PER_RAD),
        estimate_iop: cfg.estimate_iop_flags(),
    };
    // A rig: each [[camera]] its own nominal mounting; what it leaves out, [mounting] gives.
    let mounts = if cfg.rig.is_empty() {
        vec![single]
    } else {
        cfg.rig
            .iter()
            .map(|r| Mount {
                lever_arm_m: Vec3::from(r.lever_arm_m),
                boresight_rad: Vec3::from(r.boresight_deg.map(f64::to_radians)),
                estimate_lever_arm: r.estimate_lever_arm.unwrap_or(m.estimate_lever_arm),
                estimate_boresight: r.estimate_boresight.unwrap_or(m.estimate_boresight),
                lever_arm_sigma_m: r.lever_arm_sigma_m.or(m.lever_arm_sigma_m).map(Vec3::from),
                boresight_sigma_rad: r
                    .boresight_sigma_arcsec
                    .or(m.boresight_sigma_arcsec)
                    .map(|s| Vec3::from(s) / ARCSEC_PER_RAD),
                ..single.clone()
            })
            .collect()
    };
    let model = ModelOptions {
        method,
        mounts,
        use_pos: true,
        gnss_shift: cfg.iso.gnss_shift,
        event_time_offset: cfg.iso.event_time_offset,
    };
    let mut o = IsoOptions::new(model);
    o.max_iterations = cfg.iso.max_iterations;
    o.huber_sigma = (cfg.iso.huber_sigma > 0.0).then_some(cfg.iso.huber_sigma);
    o.snooping_critical = (cfg.iso.snooping_critical > 0.0).then_some(cfg.iso.snooping_critical);
    o.max_snooping_rounds = cfg.iso.max_snooping_rounds;
    o.variance_components = cfg.iso.variance_components;
    o.outlier_test = cfg.iso.outlier_test;
    o.linear_solver = cfg.iso.linear_solver;
    o
}

use std::collections::BTreeMap;

use anyhow::{Context, Result};

use super::{Ctx, Stage, StageId, StageOutput};
use crate::adjust::iso::{calibrated_camera, mounting_covariance, run_iso, IsoResult};
use crate::dg::dg_run;
use crate::io::results::{dg_points_csv, iso_eop_crs_csv, iso_eop_csv, iso_points_csv, points_crs_csv, OutputCrs};
use crate::workspace::Dependencies;

/// σ of the height of a tie point intersected from the POS alone (the start point the terrain
/// range screens): two neighbouring frames' relative attitude error, √2·σ_att, moves it by
/// ≈ √2·σ_att·H²/B — H the median flying height above `terrain_m`, B the median distance to
/// the nearest frame. Metres for survey-grade attitude, tens to hundreds for frames without
/// attitude tags (10°).
pub fn pos_intersection_sigma_z_m(block: &crate::block::Block, terrain_m: f64) -> f64 {
    let ims = &block.images;
    let median = |mut v: Vec<f64>| crate::stats::upper_median(&mut v);
    let h = median(ims.iter().map(|im| im.pos_m[2] - terrain_m).collect());
    // Nearest-frame distances of at most 200 frames spread over the block (O(200·n)).
    let step = (ims.len() / 200).max(1);
    let b = median(
        ims.iter()
            .enumerate()
            .step_by(step)
            .filter_map(|(i, a)| {
                ims.iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, o)| (o.pos_m - a.pos_m).norm())
                    .filter(|d| *d > 0.0)
                    .min_by(f64::total_cmp)
            })
            .collect(),
    );
    let att = median(ims.iter().map(|im| im.sigma_att.rms()).collect());
    match (h, b, att) {
        (Some(h), Some(b), Some(att)) if h > 0.0 && b > 0.0 => std::f64::consts::SQRT_2 * att * h * h / b,
        _ => 0.0,
    }
}

/// DG with the mounting and IOP of an ISO result; its mounting covariance enters the points' σ.
fn dg_with_calibration(name: &str, block: &crate::block::Block, r: &IsoResult, min_rays: usize) -> crate::dg::DgRun {
    if block.is_rig() {
        let setups: Vec<crate::dg::DgSetup> = crate::adjust::iso::calibrated_cameras(block, r)
            .into_iter()
            .zip(&r.cameras)
            .map(|(camera, c)| crate::dg::DgSetup {
                camera,
                lever_arm_m: c.lever_arm_m,
                boresight_deg: c.boresight_deg,
            })
            .collect();
        let cov = crate::adjust::iso::rig_mounting_covariance(r);
        return crate::dg::dg_run_rig(name, block, &setups, min_rays, Some(&cov));
    }
    let cam = calibrated_camera(block.camera(), r);
    dg_run(name, block, &cam, r.lever_arm_m, r.boresight_deg, min_rays, Some(&mounting_covariance(r)))
}

pub struct IsoStage;

impl Stage for IsoStage {
    /// The block (inputs, tie points, heading flips) and the pairs stage's nominal mounting.
    fn upstream(&self) -> &'static [StageId] {
        &[StageId::Ingest, StageId::Pairs, StageId::Matches, StageId::Tracks]
    }

    fn reads(&self, ctx: &Ctx, d: &mut Dependencies) -> Result<()> {
        let c = &ctx.cfg.config;
        d.config_value("frames.fix_heading_flips", &c.frames.fix_heading_flips);
        // The terrain range screens the start points of frame tie points.
        d.config_value("frames.height_range_m", &c.frames.height_range_m);
        d.config_value("camera", &c.camera);
        super::rig_keys(c, d);
        d.config_value("sigma", &c.sigma);
        d.config_value("mounting", &c.mounting);
        d.config_value("iso", &c.iso);
        d.config_value("dg", &c.dg);
        d.config_value("crs.output", &c.crs.output());
        ctx.geoid_file(d)?;
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<StageOutput> {
        let (block, _) = ctx.load_block()?;
        // Tie points from the frames were matched inside the terrain range: one intersected well
        // outside it (10 m, or a fifth of the range, beyond) is a wrong match.
        let height_range_m = if ctx.has_images() {
            let priors = ctx.ws.load_priors()?;
            let z = priors.terrain_height_m;
            let [below, above] = ctx.cfg.config.frames.height_range_m;
            let margin = (0.2 * (above - below)).max(10.0).max(3.0 * pos_intersection_sigma_z_m(&block, z));
            priors.terrain_known.then_some([z + below - margin, z + above + margin])
        } else {
            None
        };
        let nominal = ctx.nominal_mounting()?;
        let output_crs = ctx.output_crs(&block)?;
        let mut artifacts = BTreeMap::new();
        let mut summary = serde_json::Map::new();
        let mut first: Option<IsoResult> = None;
        for &iso_method in &ctx.cfg.config.iso.methods {
            let mut opts = iso_options(&ctx.cfg.config, nominal, iso_method.formulation());
            opts.verbose = std::env::var_os("ISOPIPE_VERBOSE").is_some();
            opts.height_range_m = height_range_m;
            let k = iso_method.key();
            let r = if iso_method == crate::config::IsoMethod::TwoStep {
                let (r, details) = crate::adjust::two_step::run_two_step(
                    &block,
                    &opts,
                    ctx.cfg.config.iso.two_step_leave_out_strip_ends,
                )
                .context("two-step calibration")?;
                ctx.ws.write_json_artifact("iso", "two_step/two_step.json", &details, true, &mut artifacts)?;
                let dgt = dg_with_calibration("dg_two_step", &block, &r, ctx.cfg.config.dg.min_rays);
                ctx.ws.write_json_artifact("iso", "dg_two_step.json", &dgt, false, &mut artifacts)?;
                ctx.ws.write_artifact("iso", "dg_two_step_points.csv", &dg_points_csv(&dgt), &mut artifacts)?;
                r
            } else {
                let progress = std::sync::Arc::new(crate::progress::Iterations::new(
                    ctx.quiet,
                    opts.max_iterations as u64,
                    &format!("iso {k}"),
                ));
                let tell = std::sync::Arc::clone(&progress);
                opts.progress = crate::adjust::iso::IterationProgress::new(move |round, s| {
                    tell.iteration(round, s.iteration, s.cost)
                });
                let res = run_iso(&block, &opts);
                opts.progress = Default::default();
                progress.finish();
                match res {
                    Ok(r) => r,
                    Err(e) => {
                        // Keep the last accepted state for inspection; the stage stays incomplete.
                        if let Some(lg) = e.last_good() {
                            let p = ctx.ws.iso_dir(k).join("last_good.json");
                            crate::io::write_atomic(&p, &crate::io::json::to_json(lg, true)?)?;
                            return Err(anyhow::Error::new(e))
                                .with_context(|| format!("ISO {k} (last good state saved to {})", p.display()));
                        }
                        return Err(anyhow::Error::new(e)).with_context(|| format!("ISO {k}"));
                    }
                }
            };
            let warnings = crate::warnings::report(ctx.quiet, Some(k), &r.warnings);
            ctx.ws.write_json_artifact("iso", &format!("{k}/result.json"), &r, true, &mut artifacts)?;
            ctx.ws.write_artifact("iso", &format!("{k}/eop.csv"), &iso_eop_csv(&r), &mut artifacts)?;
            ctx.ws.write_artifact("iso", &format!("{k}/points.csv"), &iso_points_csv(&r), &mut artifacts)?;
            if let Some(crs) = &output_crs {
                let out = OutputCrs { crs, frame: block.frame.as_ref().expect("an output CRS needs a geodetic frame") };
                let pts = r.points.iter().map(|p| (p.point.as_str(), p.role.as_str(), p.position_m, p.sigma_m));
                let bytes = points_crs_csv(pts, &out)
                    .map_err(|e| anyhow::anyhow!("ISO {k} points in {}: {e}", crs.definition))?;
                ctx.ws.write_artifact("iso", &format!("{k}/points_crs.csv"), &bytes, &mut artifacts)?;
                let bytes =
                    iso_eop_crs_csv(&r, &out).map_err(|e| anyhow::anyhow!("ISO {k} EOP in {}: {e}", crs.definition))?;
                ctx.ws.write_artifact("iso", &format!("{k}/eop_crs.csv"), &bytes, &mut artifacts)?;
            }
            // Per frame: the image observations rejected, by the test that removed them.
            let mut per_image: BTreeMap<&str, BTreeMap<&str, usize>> = BTreeMap::new();
            for x in &r.rejected {
                *per_image.entry(x.image.as_str()).or_default().entry(x.test.key()).or_default() += 1;
            }
            let mut run = serde_json::json!({
                "sigma0": r.sigma0, "dof": r.dof, "iterations": r.iterations, "termination": r.termination,
                "rejected": r.rejected.len(), "rejected_per_image": per_image,
                "solve_ms": r.solve_ms, "ms_per_iteration": r.ms_per_iteration, "solver_phases": r.solver_phases,
                "quality_flags": r.quality_flags,
            });
            if let serde_json::Value::Object(m) = &mut run {
                m.extend(warnings);
            }
            summary.insert(k.into(), run);
            if first.is_none() && iso_method != crate::config::IsoMethod::TwoStep {
                first = Some(r);
            }
        }
        // DG with the calibrated mounting parameters (and IOP) of the first method.
        if let Some(r) = &first {
            let mut dgc = dg_with_calibration("dg_calibrated", &block, r, ctx.cfg.config.dg.min_rays);
            dgc.name = format!("dg_calibrated ({})", r.method.key());
            ctx.ws.write_json_artifact("iso", "dg_calibrated.json", &dgc, false, &mut artifacts)?;
            ctx.ws.write_artifact("iso", "dg_calibrated_points.csv", &dg_points_csv(&dgc), &mut artifacts)?;
        }
        Ok(StageOutput { artifacts, report: serde_json::Value::Object(summary), skipped: false })
    }
}
