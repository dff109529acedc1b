//! Stage `report`: DG-nominal, DG-calibrated and the ISO methods side by side, in the layout
//! of the paper's Tables 1–4, as `report.md`, `report.json` (keys relied on by scripts),
//! `check_points.csv` and SVG plots.

use std::collections::BTreeMap;

use anyhow::{Context, Result};

use super::{Ctx, Stage, StageId, StageOutput};
use crate::adjust::iso::IsoResult;
use crate::dg::DgRun;
use crate::io::control::ControlRole;
use crate::workspace::Dependencies;

pub use crate::artifacts::{Report, RunSummary};

/// Per-axis statistics of estimated − surveyed over the check points.
pub fn check_stats(
    estimated: &BTreeMap<String, [f64; 3]>,
    surveyed: &BTreeMap<String, [f64; 3]>,
) -> ([f64; 3], [f64; 3], [f64; 3], usize) {
    let mut sum2 = [0.0; 3];
    let mut sum = [0.0; 3];
    let mut max = [0.0f64; 3];
    let mut n = 0;
    for (name, s) in surveyed {
        if let Some(e) = estimated.get(name) {
            n += 1;
            for a in 0..3 {
                let d = e[a] - s[a];
                sum2[a] += d * d;
                sum[a] += d;
                max[a] = max[a].max(d.abs());
            }
        }
    }
    let k = n.max(1) as f64;
    ([0, 1, 2].map(|a| (sum2[a] / k).sqrt()), [0, 1, 2].map(|a| sum[a] / k), max, n)
}

fn dg_summary(r: &DgRun, surveyed: &BTreeMap<String, [f64; 3]>) -> RunSummary {
    let est: BTreeMap<String, [f64; 3]> = r.points.iter().map(|p| (p.point.clone(), p.position_m)).collect();
    let (rmse, mean, max, n) = check_stats(&est, surveyed);
    RunSummary {
        sigma0_mm: r.sigma0_mm,
        lever_arm_m: r.lever_arm_m,
        lever_arm_sigma_m: None,
        boresight_deg: [r.boresight_deg[0], r.boresight_deg[1], r.boresight_deg[2].rem_euclid(360.0)],
        boresight_sigma_arcsec: None,
        check_rmse_m: rmse,
        check_mean_m: mean,
        check_max_m: max,
        check_count: n,
        mean_abs_correlation: None,
        largest_correlations: Vec::new(),
        image_residual_rms_px: r.residual_rms_px,
        y_parallax_rms_px: Some(r.y_parallax_rms_px),
        points: r.points.len(),
        rays: r.rays,
        rejected_observations: 0,
        flags: Vec::new(),
        cameras: r
            .cameras
            .iter()
            .map(|c| crate::adjust::iso::CameraCalibration {
                camera: c.camera.clone(),
                lever_arm_m: c.lever_arm_m,
                lever_arm_sigma_m: None,
                boresight_deg: [c.boresight_deg[0], c.boresight_deg[1], c.boresight_deg[2].rem_euclid(360.0)],
                boresight_sigma_arcsec: None,
                iop: Vec::new(),
            })
            .collect(),
        relative_orientation: Vec::new(),
    }
}

fn iso_summary(r: &IsoResult, surveyed: &BTreeMap<String, [f64; 3]>) -> RunSummary {
    let est: BTreeMap<String, [f64; 3]> = r.points.iter().map(|p| (p.point.clone(), p.position_m)).collect();
    let (rmse, mean, max, n) = check_stats(&est, surveyed);
    let img = r.groups.iter().find(|g| g.group == "image");
    RunSummary {
        sigma0_mm: r.sigma0_mm,
        lever_arm_m: r.lever_arm_m,
        lever_arm_sigma_m: r.lever_arm_sigma_m,
        boresight_deg: r.boresight_deg,
        boresight_sigma_arcsec: r.boresight_sigma_arcsec,
        check_rmse_m: rmse,
        check_mean_m: mean,
        check_max_m: max,
        check_count: n,
        mean_abs_correlation: r.mean_abs_correlation,
        largest_correlations: r.largest_correlations.iter().take(5).map(|c| (c.a.clone(), c.b.clone(), c.r)).collect(),
        // An ISO run always has image observations (it refuses a block without).
        image_residual_rms_px: img.map(|g| (0.5 * (g.rms[0].powi(2) + g.rms[1].powi(2))).sqrt()).unwrap_or(0.0),
        y_parallax_rms_px: None,
        points: r.points.len(),
        rays: r.points.iter().map(|p| p.rays).sum(),
        rejected_observations: r.rejected.len(),
        flags: r.quality_flags.clone(),
        cameras: r.cameras.clone(),
        relative_orientation: r.relative_orientation.clone(),
    }
}

fn fmt3(v: &[f64; 3], prec: usize) -> String {
    v.iter().map(|x| format!("{x:.prec$}")).collect::<Vec<_>>().join(" / ")
}

/// The tables, as Markdown.
pub fn markdown(rep: &Report) -> String {
    let runs: Vec<(&String, &RunSummary)> = rep.order.iter().filter_map(|n| rep.runs.get_key_value(n)).collect();
    let mut s = String::new();
    s.push_str(&format!(
        "# isopipe report\n\n{} images, {} control points, {} check points.\n\n",
        rep.images, rep.control_points, rep.check_points
    ));
    s.push_str("## Mounting parameters (Table 1 layout)\n\n| | ");
    s.push_str(&runs.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(" | "));
    s.push_str(" |\n|---|");
    s.push_str(&"---|".repeat(runs.len()));
    s.push('\n');
    let row = |label: &str, f: &dyn Fn(&RunSummary) -> String| -> String {
        format!("| {label} | {} |\n", runs.iter().map(|(_, r)| f(r)).collect::<Vec<_>>().join(" | "))
    };
    s.push_str(&row("σ̂0 (mm)", &|r| format!("{:.4}", r.sigma0_mm)));
    for (a, name) in ["ΔX (m ± m)", "ΔY (m ± m)", "ΔZ (m ± m)"].iter().enumerate() {
        s.push_str(&row(name, &|r| match r.lever_arm_sigma_m {
            Some(sg) => format!("{:.4} ± {:.3}", r.lever_arm_m[a], sg[a]),
            None => format!("{:.4}", r.lever_arm_m[a]),
        }));
    }
    for (a, name) in ["Δω (deg ± sec)", "Δφ (deg ± sec)", "Δκ (deg ± sec)"].iter().enumerate() {
        s.push_str(&row(name, &|r| match r.boresight_sigma_arcsec {
            Some(sg) => format!("{:.4} ± {:.1}", r.boresight_deg[a], sg[a]),
            None => format!("{:.4}", r.boresight_deg[a]),
        }));
    }
    s.push_str(&row("mean abs. correlation", &|r| {
        r.mean_abs_correlation.map(|c| format!("{c:.3}")).unwrap_or("–".into())
    }));
    // A suspect run is said so under the table it would otherwise sit in silently.
    for (n, r) in &runs {
        for f in &r.flags {
            s.push_str(&format!("\n**⚠ {n} is suspect:** {f}\n"));
        }
    }
    s.push_str("\n## Check points (Table 2 layout)\n\n| | ");
    s.push_str(&runs.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(" | "));
    s.push_str(" |\n|---|");
    s.push_str(&"---|".repeat(runs.len()));
    s.push('\n');
    let none = |r: &RunSummary| r.check_count == 0;
    for (a, axis) in ["X", "Y", "Z"].iter().enumerate() {
        s.push_str(&row(&format!("RMS_{axis} (m)"), &|r| {
            if none(r) {
                "–".into()
            } else {
                format!("{:.3}", r.check_rmse_m[a])
            }
        }));
    }
    s.push_str(&row("mean X/Y/Z (m)", &|r| if none(r) { "–".into() } else { fmt3(&r.check_mean_m, 3) }));
    s.push_str(&row("max |X/Y/Z| (m)", &|r| if none(r) { "–".into() } else { fmt3(&r.check_max_m, 3) }));
    s.push_str(&row("check points", &|r| r.check_count.to_string()));
    s.push_str("\n## Image space\n\n| | ");
    s.push_str(&runs.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(" | "));
    s.push_str(" |\n|---|");
    s.push_str(&"---|".repeat(runs.len()));
    s.push('\n');
    s.push_str(&row("residual RMS (px)", &|r| format!("{:.3}", r.image_residual_rms_px)));
    s.push_str(&row("y-parallax RMS (px)", &|r| r.y_parallax_rms_px.map(|v| format!("{v:.3}")).unwrap_or("–".into())));
    s.push_str(&row("points", &|r| r.points.to_string()));
    s.push_str(&row("rays", &|r| r.rays.to_string()));
    s.push_str(&row("rejected observations", &|r| r.rejected_observations.to_string()));
    rig_tables(&mut s, &runs);
    camera_check_table(&mut s, &rep.camera_checks, &rep.order);
    let corr: Vec<String> = runs
        .iter()
        .flat_map(|(n, r)| r.largest_correlations.iter().map(move |(a, b, c)| format!("- {n}: {a} ↔ {b}: {c:.3}")))
        .collect();
    if !corr.is_empty() {
        s.push_str("\n## Largest correlations\n\n");
        s.push_str(&corr.join("\n"));
        s.push('\n');
    }
    s
}

/// A rig: the mounting table per camera (the paper's Table 1 layout) and each camera's
/// orientation relative to the reference camera per ISO run.
/// A rig: each camera's check points from its own frames, per run (RMS X / Y / Z).
fn camera_check_table(s: &mut String, checks: &[crate::artifacts::CameraCheck], order: &[String]) {
    let Some(first) = checks.first() else { return };
    let names: Vec<&String> = order.iter().filter(|n| first.runs.contains_key(*n)).collect();
    s.push_str("\n## Check points per camera (intersected from that camera's frames alone; RMS X / Y / Z in m, points)\n\n| camera | ");
    s.push_str(&names.iter().map(|n| n.as_str()).collect::<Vec<_>>().join(" | "));
    s.push_str(" |\n|---|");
    s.push_str(&"---|".repeat(names.len()));
    s.push('\n');
    for c in checks {
        let cells: Vec<String> = names
            .iter()
            .map(|n| match c.runs.get(*n) {
                Some(r) if r.check_count > 0 => format!("{} ({})", fmt3(&r.check_rmse_m, 3), r.check_count),
                _ => "–".into(),
            })
            .collect();
        s.push_str(&format!("| {} | {} |\n", c.camera, cells.join(" | ")));
    }
}

fn rig_tables(s: &mut String, runs: &[(&String, &RunSummary)]) {
    let Some((_, first)) = runs.iter().find(|(_, r)| !r.cameras.is_empty()) else { return };
    let names: Vec<String> = first.cameras.iter().map(|c| c.camera.clone()).collect();
    for (ci, cam) in names.iter().enumerate() {
        s.push_str(&format!("\n## Mounting of camera `{cam}`\n\n| | "));
        s.push_str(&runs.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(" | "));
        s.push_str(" |\n|---|");
        s.push_str(&"---|".repeat(runs.len()));
        s.push('\n');
        let cell = |r: &RunSummary, f: &dyn Fn(&crate::adjust::iso::CameraCalibration) -> String| {
            r.cameras.get(ci).map(f).unwrap_or_else(|| "–".into())
        };
        for (a, label) in ["ΔX (m ± m)", "ΔY (m ± m)", "ΔZ (m ± m)"].iter().enumerate() {
            let cells: Vec<String> = runs
                .iter()
                .map(|(_, r)| {
                    cell(r, &|c| match c.lever_arm_sigma_m {
                        Some(sg) => format!("{:.4} ± {:.3}", c.lever_arm_m[a], sg[a]),
                        None => format!("{:.4}", c.lever_arm_m[a]),
                    })
                })
                .collect();
            s.push_str(&format!("| {label} | {} |\n", cells.join(" | ")));
        }
        for (a, label) in ["Δω (deg ± sec)", "Δφ (deg ± sec)", "Δκ (deg ± sec)"].iter().enumerate() {
            let cells: Vec<String> = runs
                .iter()
                .map(|(_, r)| {
                    cell(r, &|c| match c.boresight_sigma_arcsec {
                        Some(sg) => format!("{:.4} ± {:.1}", c.boresight_deg[a], sg[a]),
                        None => format!("{:.4}", c.boresight_deg[a]),
                    })
                })
                .collect();
            s.push_str(&format!("| {label} | {} |\n", cells.join(" | ")));
        }
    }
    for (n, r) in runs.iter().filter(|(_, r)| !r.relative_orientation.is_empty()) {
        s.push_str(&format!("\n## Relative orientation ({n})\n\n| camera | ω φ κ to `{}` (deg) | σ (\") | offset in `{}` (m) | σ (m) |\n|---|---|---|---|---|\n", r.relative_orientation[0].reference, r.relative_orientation[0].reference));
        for ro in &r.relative_orientation {
            let sig = |v: Option<[f64; 3]>, p: usize| v.map(|v| fmt3(&v, p)).unwrap_or_else(|| "–".into());
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} |\n",
                ro.camera,
                fmt3(&ro.rotation_deg, 4),
                sig(ro.rotation_sigma_arcsec, 1),
                fmt3(&ro.offset_m, 3),
                sig(ro.offset_sigma_m, 3)
            ));
        }
    }
}

/// A rig: per camera, its check points intersected from its own frames alone with the POS and
/// the nominal mounting, the POS and the calibrated mounting (of the first ISO run), and each
/// ISO run's adjusted orientations.
fn camera_checks(
    ctx: &Ctx,
    block: &crate::block::Block,
    iso_runs: &[(String, IsoResult)],
    surveyed: &BTreeMap<String, [f64; 3]>,
) -> Vec<crate::artifacts::CameraCheck> {
    use crate::geometry::{CameraPose, Vec3};
    // The check points' observations only: what is intersected here.
    let mut checks = block.clone();
    checks.observations.retain(|o| block.points[o.point].is_check());
    let rig = &ctx.cfg.config.rig;
    let mounting = |la: [f64; 3], bs: [f64; 3]| (Vec3::from(la), Vec3::from(bs.map(f64::to_radians)));
    let mut runs: Vec<(String, Vec<crate::geometry::Camera>, Vec<CameraPose>)> = Vec::new();
    if rig.len() == block.cameras.len() {
        let m: Vec<_> = rig.iter().map(|c| mounting(c.lever_arm_m, c.boresight_deg)).collect();
        runs.push(("dg_nominal".into(), block.cameras.clone(), crate::dg::poses_from_pos(&checks, &m)));
    }
    let calibrated = |r: &IsoResult| crate::adjust::iso::calibrated_cameras(block, r);
    if let Some((_, r)) = iso_runs.iter().find(|(n, r)| n != "iso_two_step" && r.cameras.len() == block.cameras.len()) {
        let m: Vec<_> = r.cameras.iter().map(|c| mounting(c.lever_arm_m, c.boresight_deg)).collect();
        runs.push(("dg_calibrated".into(), calibrated(r), crate::dg::poses_from_pos(&checks, &m)));
    }
    for (n, r) in iso_runs.iter().filter(|(_, r)| r.cameras.len() == block.cameras.len()) {
        let by_name: BTreeMap<&str, CameraPose> = r.images.iter().map(|im| (im.image.as_str(), im.pose())).collect();
        // A frame the run left out has no adjusted orientation: its rays are not used.
        let Some(poses) =
            checks.images.iter().map(|im| by_name.get(im.name.as_str()).copied()).collect::<Option<Vec<_>>>()
        else {
            continue;
        };
        runs.push((n.clone(), calibrated(r), poses));
    }
    let check_observations = std::mem::take(&mut checks.observations);
    (0..block.cameras.len())
        .map(|c| {
            // The same block, each time with one camera's observations.
            checks.observations =
                check_observations.iter().filter(|o| checks.images[o.image].camera == c).cloned().collect();
            let own = &checks;
            let runs = runs
                .iter()
                .map(|(name, cameras, poses)| {
                    let est: BTreeMap<String, [f64; 3]> = crate::dg::intersect_all(own, cameras, poses)
                        .into_iter()
                        .flatten()
                        .filter(|d| d.rays >= 2)
                        .map(|d| (own.points[d.point].name.clone(), d.position_m))
                        .collect();
                    let (rmse, _, _, n) = check_stats(&est, surveyed);
                    (name.clone(), crate::artifacts::CameraCheckRun { check_rmse_m: rmse, check_count: n })
                })
                .collect();
            crate::artifacts::CameraCheck { camera: block.camera_names[c].clone(), runs }
        })
        .collect()
}

pub struct ReportStage;

impl Stage for ReportStage {
    fn upstream(&self) -> &'static [StageId] {
        &[StageId::Ingest, StageId::Pairs, StageId::Matches, StageId::Tracks, StageId::Dg, StageId::Iso]
    }

    fn reads(&self, ctx: &Ctx, d: &mut Dependencies) -> Result<()> {
        // The block (layout plot) and which runs to tabulate.
        let c = &ctx.cfg.config;
        d.config_value("camera", &c.camera);
        super::rig_keys(c, d);
        d.config_value("sigma", &c.sigma);
        d.config_value("frames.fix_heading_flips", &c.frames.fix_heading_flips);
        d.config_value("iso.methods", &c.iso.methods);
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<StageOutput> {
        let inputs = ctx.ws.load_inputs()?;
        let surveyed: BTreeMap<String, [f64; 3]> = inputs
            .control
            .iter()
            .filter(|c| c.role == ControlRole::Check)
            .map(|c| (c.name.clone(), [c.position_m[0], c.position_m[1], c.position_m[2]]))
            .collect();
        let mut runs = BTreeMap::new();
        let mut order = Vec::new();
        let mut dg_runs: Vec<(String, DgRun)> = Vec::new();
        let dgn = ctx
            .ws
            .load_dg_run("dg", "dg_nominal")?
            .context("dg/dg_nominal.json is not listed: rerun `isopipe run --from dg`")?;
        runs.insert("dg_nominal".to_string(), dg_summary(&dgn, &surveyed));
        order.push("dg_nominal".to_string());
        dg_runs.push(("dg_nominal".into(), dgn));
        if let Some(dgc) = ctx.ws.load_dg_run("iso", "dg_calibrated")? {
            runs.insert("dg_calibrated".to_string(), dg_summary(&dgc, &surveyed));
            order.push("dg_calibrated".to_string());
            dg_runs.push(("dg_calibrated".into(), dgc));
        }
        if ctx.cfg.config.iso.methods.contains(&crate::config::IsoMethod::TwoStep) {
            if let Some(dgt) = ctx.ws.load_dg_run("iso", "dg_two_step")? {
                runs.insert("dg_two_step".to_string(), dg_summary(&dgt, &surveyed));
                order.push("dg_two_step".to_string());
                dg_runs.push(("dg_two_step".into(), dgt));
            }
        }
        let mut iso_runs: Vec<(String, IsoResult)> = Vec::new();
        for m in &ctx.cfg.config.iso.methods {
            let r = ctx.ws.load_iso_result(m.key())?;
            let name = format!("iso_{}", m.key());
            runs.insert(name.clone(), iso_summary(&r, &surveyed));
            order.push(name.clone());
            iso_runs.push((name, r));
        }
        let (block, _) = ctx.load_block()?;
        let camera_checks = if block.is_rig() { camera_checks(ctx, &block, &iso_runs, &surveyed) } else { Vec::new() };
        let mut rep = Report {
            tool_version: crate::workspace::TOOL_VERSION.into(),
            images: inputs.pos.records.len(),
            check_points: surveyed.len(),
            control_points: inputs.control.iter().filter(|c| c.role != ControlRole::Check).count(),
            runs,
            order,
            figures: None,
            camera_checks,
        };
        let mut artifacts = BTreeMap::new();
        let md = markdown(&rep);
        ctx.ws.write_artifact("report", "report.md", md.as_bytes(), &mut artifacts)?;
        // Per check point, per run.
        let mut w = csv::Writer::from_writer(Vec::new());
        w.write_record(["run", "point", "x", "y", "z", "dx", "dy", "dz"])?;
        let mut errors: Vec<(String, Vec<([f64; 3], [f64; 3])>)> = Vec::new();
        let mut check_figures = Vec::new();
        let mut push = |run: &str, est: BTreeMap<String, [f64; 3]>, w: &mut csv::Writer<Vec<u8>>| -> Result<()> {
            check_figures.push(crate::quality::check_errors(run, &est, &surveyed));
            let mut v = Vec::new();
            for (name, s) in &surveyed {
                if let Some(e) = est.get(name) {
                    let d = [e[0] - s[0], e[1] - s[1], e[2] - s[2]];
                    w.write_record([
                        run.to_string(),
                        name.clone(),
                        format!("{:.4}", e[0]),
                        format!("{:.4}", e[1]),
                        format!("{:.4}", e[2]),
                        format!("{:.4}", d[0]),
                        format!("{:.4}", d[1]),
                        format!("{:.4}", d[2]),
                    ])?;
                    v.push((*s, d));
                }
            }
            errors.push((run.to_string(), v));
            Ok(())
        };
        for (n, r) in &dg_runs {
            push(n, r.points.iter().map(|p| (p.point.clone(), p.position_m)).collect(), &mut w)?;
        }
        for (n, r) in &iso_runs {
            push(n, r.points.iter().map(|p| (p.point.clone(), p.position_m)).collect(), &mut w)?;
        }
        ctx.ws.write_artifact("report", "check_points.csv", &w.into_inner()?, &mut artifacts)?;
        // Plots.
        ctx.ws.write_artifact(
            "report",
            "block_layout.svg",
            crate::plot::block_layout(&block, &ctx.nominal_mountings()?).as_bytes(),
            &mut artifacts,
        )?;
        ctx.ws.write_artifact(
            "report",
            "check_errors.svg",
            crate::plot::check_errors(&errors).as_bytes(),
            &mut artifacts,
        )?;
        let hist: Vec<(String, Vec<f64>)> = dg_runs
            .iter()
            .map(|(n, r)| {
                (format!("{n}: y-parallax per point (px)"), r.points.iter().map(|p| p.y_parallax_rms_px).collect())
            })
            .collect();
        ctx.ws.write_artifact("report", "residuals.svg", crate::plot::histograms(&hist).as_bytes(), &mut artifacts)?;
        // The quality report: its figures' data go to report.json too.
        let first_iso = iso_runs.iter().find(|(n, _)| n != "iso_two_step").map(|(n, r)| (n.as_str(), r));
        let figures = crate::quality::Figures {
            layout: crate::quality::layout(&block, &ctx.nominal_mountings()?, first_iso),
            tie_points_per_frame: crate::quality::tie_points_per_frame(&block),
            check_errors: check_figures,
            runs: iso_runs.iter().map(|(n, r)| crate::quality::run_figures(n, &block, r)).collect(),
        };
        let page = crate::html::page(&rep, &figures);
        ctx.ws.write_artifact("report", "index.html", page.as_bytes(), &mut artifacts)?;
        rep.figures = Some(figures);
        // Interchange: the oriented block of the first ISO method as a COLMAP text model and PLY.
        if let Some((name, r)) = iso_runs.iter().find(|(n, _)| n != "iso_two_step") {
            let colours: BTreeMap<String, [u8; 3]> =
                std::fs::read_to_string(ctx.ws.stage_dir("tracks").join("colours.csv"))
                    .unwrap_or_default()
                    .lines()
                    .skip(1)
                    .filter_map(|l| {
                        let f: Vec<&str> = l.split(',').collect();
                        Some((
                            f.first()?.to_string(),
                            [f.get(1)?.parse().ok()?, f.get(2)?.parse().ok()?, f.get(3)?.parse().ok()?],
                        ))
                    })
                    .collect();
            let img_index: BTreeMap<&str, usize> =
                r.images.iter().enumerate().map(|(i, im)| (im.image.as_str(), i)).collect();
            let images: Vec<crate::io::colmap::ExportImage> = r
                .images
                .iter()
                .map(|im| crate::io::colmap::ExportImage {
                    name: &im.image,
                    center_m: crate::geometry::Vec3::from(im.center_m),
                    cam_to_ground: crate::geometry::rotation_opk(&crate::geometry::Vec3::from(
                        im.opk_deg.map(f64::to_radians),
                    )),
                })
                .collect();
            let point_index: BTreeMap<&str, usize> =
                block.points.iter().enumerate().map(|(i, p)| (p.name.as_str(), i)).collect();
            let per_point = block.observations_per_point();
            let cam = crate::adjust::iso::calibrated_camera(block.camera(), r);
            // Observations the adjustment rejected stay out of the exported tracks; each point's
            // error is its mean reprojection error over the kept ones (COLMAP's ERROR column).
            let rejected: std::collections::BTreeSet<(&str, &str)> =
                r.rejected.iter().map(|x| (x.image.as_str(), x.point.as_str())).collect();
            let points: Vec<crate::io::colmap::ExportPoint> = r
                .points
                .iter()
                .filter_map(|p| {
                    let bp = *point_index.get(p.point.as_str())?;
                    let x = crate::geometry::Vec3::from(p.position_m);
                    let mut errors = Vec::new();
                    let track: Vec<(usize, f64, f64)> = per_point[bp]
                        .iter()
                        .filter_map(|&k| {
                            let o = &block.observations[k];
                            let name = block.images[o.image].name.as_str();
                            if rejected.contains(&(name, p.point.as_str())) {
                                return None;
                            }
                            let i = *img_index.get(name)?;
                            let im = &images[i];
                            if let Some((c, rw)) = cam.project(&im.center_m, &im.cam_to_ground, &x) {
                                errors.push((c - o.col_px).hypot(rw - o.row_px));
                            }
                            Some((i, o.col_px, o.row_px))
                        })
                        .collect();
                    (track.len() >= 2).then(|| crate::io::colmap::ExportPoint {
                        position_m: x,
                        rgb: colours.get(&p.point).copied().unwrap_or([128, 128, 128]),
                        track,
                        error_px: if errors.is_empty() {
                            0.0
                        } else {
                            errors.iter().sum::<f64>() / errors.len() as f64
                        },
                    })
                })
                .collect();
            let (c, i, p) = crate::io::colmap::colmap_text(&cam, &images, &points);
            ctx.ws.write_artifact("report", "export/colmap/cameras.txt", c.as_bytes(), &mut artifacts)?;
            ctx.ws.write_artifact("report", "export/colmap/images.txt", i.as_bytes(), &mut artifacts)?;
            ctx.ws.write_artifact("report", "export/colmap/points3D.txt", p.as_bytes(), &mut artifacts)?;
            ctx.ws.write_artifact(
                "report",
                "export/points.ply",
                crate::io::colmap::ply(&points).as_bytes(),
                &mut artifacts,
            )?;
            let eop = crate::io::results::iso_eop_csv(r);
            ctx.ws.write_artifact("report", "export/eop_opk.csv", &eop, &mut artifacts)?;
            let _ = name;
        }
        // Checked first: `to_value` would turn a non-finite number into null silently.
        crate::io::json::to_json(&rep, false).context("report.json")?;
        let json = serde_json::to_value(&rep)?;
        // `report.json` (stage report) carries the same numbers: the runner adds stage keys to it.
        Ok(StageOutput { artifacts, report: json, skipped: false })
    }
}

/// Reads a `report.json` from a workspace folder, a report folder or the file itself.
pub fn load_report(path: &std::path::Path) -> Result<Report> {
    let candidates = [path.to_path_buf(), path.join("report.json"), path.join("report").join("report.json")];
    let p = candidates
        .iter()
        .find(|p| p.is_file())
        .with_context(|| format!("{}: no report.json there (run `isopipe run` first)", path.display()))?;
    let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("{}: not an isopipe report", p.display()))
}
