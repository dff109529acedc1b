//! Stage `dg`: direct georeferencing with the nominal (a-priori) mounting parameters.

use std::collections::BTreeMap;

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::{Ctx, StageOutput};
use crate::block::Block;
use crate::dg::{intersect_all, poses_from_pos, DgPoint};
use crate::geometry::{Camera, Vec3};

/// One DG run: mounting used and every intersected point.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DgRun {
    pub name: String,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    pub camera: Camera,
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
    pub sigma_m: [f64; 3],
    pub rays: usize,
    pub residual_rms_px: f64,
    pub y_parallax_rms_px: f64,
}

/// DG of a block with given mounting parameters and camera.
pub fn dg_run(
    name: &str,
    block: &Block,
    camera: &Camera,
    lever_arm_m: [f64; 3],
    boresight_deg: [f64; 3],
    min_rays: usize,
) -> DgRun {
    let bs = Vec3::new(boresight_deg[0].to_radians(), boresight_deg[1].to_radians(), boresight_deg[2].to_radians());
    let poses = poses_from_pos(block, &Vec3::from(lever_arm_m), &bs);
    let pts: Vec<Option<DgPoint>> = intersect_all(block, camera, &poses);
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
        points.push(DgRunPoint {
            point: bp.name.clone(),
            role: bp.control.as_ref().map(|c| c.role.name()).unwrap_or("tie").into(),
            position_m: d.position_m,
            sigma_m: d.sigma_m,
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
        points,
        sigma0,
        sigma0_mm: sigma0 * sigma_px * camera.pixel_size_mm,
        residual_rms_px: (ss / (2 * rays).max(1) as f64).sqrt(),
        y_parallax_rms_px: (ssy / rays.max(1) as f64).sqrt(),
        rays,
        not_intersected: missing,
    }
}

pub fn points_csv(run: &DgRun) -> Vec<u8> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["point", "role", "x", "y", "z", "sx", "sy", "sz", "rays", "residual_rms_px", "y_parallax_rms_px"])
        .expect("in-memory CSV");
    for p in &run.points {
        let mut r = vec![p.point.clone(), p.role.clone()];
        r.extend(p.position_m.iter().map(|v| format!("{v:.4}")));
        r.extend(p.sigma_m.iter().map(|v| format!("{v:.4}")));
        r.push(p.rays.to_string());
        r.push(format!("{:.3}", p.residual_rms_px));
        r.push(format!("{:.3}", p.y_parallax_rms_px));
        w.write_record(&r).expect("in-memory CSV");
    }
    w.into_inner().expect("in-memory CSV")
}

pub fn run(ctx: &Ctx) -> Result<StageOutput> {
    let (block, _) = super::ingest::load_block(ctx)?;
    let (lever_arm_m, boresight_deg) = super::frontend::nominal_mounting(ctx)?;
    let r = dg_run("dg_nominal", &block, &block.camera, lever_arm_m, boresight_deg, ctx.cfg.config.dg.min_rays);
    let mut artifacts = BTreeMap::new();
    ctx.ws.write_json_artifact("dg", "dg_nominal.json", &r, false, &mut artifacts)?;
    ctx.ws.write_artifact("dg", "dg_nominal_points.csv", &points_csv(&r), &mut artifacts)?;
    let report = serde_json::json!({
        "points": r.points.len(),
        "not_intersected": r.not_intersected,
        "rays": r.rays,
        "residual_rms_px": r.residual_rms_px,
        "y_parallax_rms_px": r.y_parallax_rms_px,
    });
    Ok(StageOutput { artifacts, report, skipped: false })
}
