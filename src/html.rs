//! `report/index.html`: the quality report, one self-contained page (inline CSS and SVG, no
//! script, nothing fetched). Each number of its tables carries `data-key`, its path in
//! `report/report.json`, and `data-value`, the number as written there, so that a test (or a
//! reader's script) can check the page against the JSON.

use std::fmt::Write;

use crate::artifacts::{Report, RunSummary};
use crate::plot::esc;
use crate::quality::Figures;

const STYLE: &str = "body{font-family:sans-serif;margin:2em;max-width:1100px;color:#222}\
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}\
th{background:#f0f0f0}td.name{text-align:left}figure{margin:1em 0 2em}figcaption{color:#555;margin-top:0.3em}\
.flag{color:#b00}svg{max-width:100%;height:auto}";

/// A table cell holding the number at `key` of `report.json`, shown with `prec` decimals.
fn num(key: &str, v: f64, prec: usize) -> String {
    format!("<td data-key=\"{}\" data-value=\"{v}\">{v:.prec$}</td>", esc(key))
}

fn opt3(key: &str, v: &Option<[f64; 3]>, prec: usize) -> String {
    match v {
        Some(x) => (0..3).map(|a| num(&format!("{key}.{a}"), x[a], prec)).collect(),
        None => "<td>–</td><td>–</td><td>–</td>".into(),
    }
}

fn mounting_table(rep: &Report) -> String {
    let mut s = String::from(
        "<table id=\"mounting\"><tr><th>run</th><th>σ̂0 (mm)</th><th colspan=3>lever arm (m)</th><th colspan=3>σ (m)</th><th colspan=3>boresight ω φ κ (°)</th><th colspan=3>σ (″)</th></tr>\n",
    );
    for name in &rep.order {
        let Some(r) = rep.runs.get(name) else { continue };
        let k = format!("runs.{name}");
        let _ = write!(s, "<tr><td class=\"name\">{}</td>", esc(name));
        s += &num(&format!("{k}.sigma0_mm"), r.sigma0_mm, 4);
        s += &(0..3).map(|a| num(&format!("{k}.lever_arm_m.{a}"), r.lever_arm_m[a], 4)).collect::<String>();
        s += &opt3(&format!("{k}.lever_arm_sigma_m"), &r.lever_arm_sigma_m, 4);
        s += &(0..3).map(|a| num(&format!("{k}.boresight_deg.{a}"), r.boresight_deg[a], 5)).collect::<String>();
        s += &opt3(&format!("{k}.boresight_sigma_arcsec"), &r.boresight_sigma_arcsec, 1);
        s += "</tr>\n";
    }
    s + "</table>\n"
}

/// A rig: one mounting table per camera (the paper's Table 1 layout, every run), from the
/// runs' `cameras`; empty for a single camera.
fn rig_mounting_tables(rep: &Report) -> String {
    let mut names: Vec<&str> = Vec::new();
    for r in rep.order.iter().filter_map(|n| rep.runs.get(n)) {
        for c in &r.cameras {
            if !names.contains(&c.camera.as_str()) {
                names.push(&c.camera);
            }
        }
    }
    let mut s = String::new();
    for cam in names {
        let _ = write!(
            s,
            "<h3>Camera {}</h3>\n<table class=\"camera-mounting\" data-camera=\"{}\"><tr><th>run</th><th colspan=3>lever arm (m)</th><th colspan=3>σ (m)</th><th colspan=3>boresight ω φ κ (°)</th><th colspan=3>σ (″)</th></tr>\n",
            esc(cam),
            esc(cam)
        );
        for name in &rep.order {
            let Some(r) = rep.runs.get(name) else { continue };
            let Some(i) = r.cameras.iter().position(|c| c.camera == cam) else { continue };
            let (c, k) = (&r.cameras[i], format!("runs.{name}.cameras.{i}"));
            let _ = write!(s, "<tr><td class=\"name\">{}</td>", esc(name));
            s += &(0..3).map(|a| num(&format!("{k}.lever_arm_m.{a}"), c.lever_arm_m[a], 4)).collect::<String>();
            s += &opt3(&format!("{k}.lever_arm_sigma_m"), &c.lever_arm_sigma_m, 4);
            s += &(0..3).map(|a| num(&format!("{k}.boresight_deg.{a}"), c.boresight_deg[a], 5)).collect::<String>();
            s += &opt3(&format!("{k}.boresight_sigma_arcsec"), &c.boresight_sigma_arcsec, 1);
            s += "</tr>\n";
        }
        s += "</table>\n";
    }
    // Relative orientation of each camera to the reference camera, per ISO run.
    for name in &rep.order {
        let Some(r) = rep.runs.get(name) else { continue };
        if r.relative_orientation.is_empty() {
            continue;
        }
        let _ = write!(
            s,
            "<h3>Relative orientation to the reference camera: {}</h3>\n<table class=\"relative-orientation\" data-run=\"{}\"><tr><th>camera</th><th>reference</th><th colspan=3>rotation ω φ κ (°)</th><th colspan=3>σ (″)</th><th colspan=3>offset (m)</th><th colspan=3>σ (m)</th></tr>\n",
            esc(name),
            esc(name)
        );
        for (i, ro) in r.relative_orientation.iter().enumerate() {
            let k = format!("runs.{name}.relative_orientation.{i}");
            let _ = write!(
                s,
                "<tr><td class=\"name\">{}</td><td class=\"name\">{}</td>",
                esc(&ro.camera),
                esc(&ro.reference)
            );
            s += &(0..3).map(|a| num(&format!("{k}.rotation_deg.{a}"), ro.rotation_deg[a], 5)).collect::<String>();
            s += &opt3(&format!("{k}.rotation_sigma_arcsec"), &ro.rotation_sigma_arcsec, 1);
            s += &(0..3).map(|a| num(&format!("{k}.offset_m.{a}"), ro.offset_m[a], 4)).collect::<String>();
            s += &opt3(&format!("{k}.offset_sigma_m"), &ro.offset_sigma_m, 4);
            s += "</tr>\n";
        }
        s += "</table>\n";
    }
    s
}

fn check_table(rep: &Report) -> String {
    let mut s = String::from(
        "<table id=\"checks\"><tr><th>run</th><th>n</th><th colspan=3>RMSE X Y Z (m)</th><th colspan=3>mean (m)</th><th colspan=3>max |e| (m)</th><th>image RMS (px)</th><th>flags</th></tr>\n",
    );
    for name in &rep.order {
        let Some(r) = rep.runs.get(name) else { continue };
        let k = format!("runs.{name}");
        let _ = write!(s, "<tr><td class=\"name\">{}</td>", esc(name));
        s += &num(&format!("{k}.check_count"), r.check_count as f64, 0);
        for (field, v) in
            [("check_rmse_m", &r.check_rmse_m), ("check_mean_m", &r.check_mean_m), ("check_max_m", &r.check_max_m)]
        {
            s += &(0..3).map(|a| num(&format!("{k}.{field}.{a}"), v[a], 3)).collect::<String>();
        }
        s += &num(&format!("{k}.image_residual_rms_px"), r.image_residual_rms_px, 3);
        let _ = writeln!(s, "<td class=\"name flag\">{}</td></tr>", esc(&flags(r)));
    }
    s + "</table>\n"
}

fn flags(r: &RunSummary) -> String {
    r.flags.join("; ")
}

fn figure(id: &str, caption: &str, svg: &str) -> String {
    format!("<figure id=\"{id}\" data-figure=\"{id}\">\n{svg}<figcaption>{}</figcaption></figure>\n", esc(caption))
}

/// The whole page.
pub fn page(rep: &Report, figs: &Figures) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>isopipe quality report</title><style>{STYLE}</style></head><body>"
    );
    let _ = writeln!(
        s,
        "<h1>Quality report</h1>\n<p>isopipe {} · <span data-key=\"images\" data-value=\"{}\">{}</span> images · <span data-key=\"control_points\" data-value=\"{}\">{}</span> control and <span data-key=\"check_points\" data-value=\"{}\">{}</span> check points. The same numbers are in <code>report.json</code>.</p>",
        esc(&rep.tool_version),
        rep.images,
        rep.images,
        rep.control_points,
        rep.control_points,
        rep.check_points,
        rep.check_points
    );
    s += "<h2>Mounting parameters</h2>\n";
    s += &mounting_table(rep);
    s += &rig_mounting_tables(rep);
    s += "<h2>Check points</h2>\n<p>Estimated − surveyed, per run: DG with the nominal mounting, DG with the calibrated mounting, ISO.</p>\n";
    s += &check_table(rep);
    s += "<h2>Block</h2>\n";
    s += &figure(
        "overlap",
        "Footprints and the number of frames that see each cell: gaps and cells seen once have no tie and no check.",
        &crate::plot::overlap_map(&figs.layout),
    );
    s += &figure(
        "tie-points",
        "Tie points observed per frame: a frame far below its neighbours is weakly tied.",
        &crate::plot::frame_bars("Tie points per frame", "tie points", &figs.tie_points_per_frame),
    );
    type Errors = Vec<([f64; 3], [f64; 3])>;
    let errors: Vec<(String, Errors)> = figs
        .check_errors
        .iter()
        .map(|r| (r.run.clone(), r.points.iter().map(|p| (p.surveyed_m, p.error_m)).collect()))
        .collect();
    s += &figure(
        "check-errors",
        "Check-point errors per run: horizontal arrows and vertical bars, exaggerated by a common factor.",
        &crate::plot::check_errors(&errors),
    );
    for run in &figs.runs {
        let id = run.run.replace(|c: char| !c.is_ascii_alphanumeric(), "-");
        let _ = writeln!(s, "<h2>{}</h2>", esc(&run.run));
        s += &figure(
            &format!("{id}-residuals-per-frame"),
            "RMS of the image residuals per frame (observed − projected).",
            &crate::plot::frame_bars(
                &format!("{}: image residual RMS per frame", run.run),
                "px",
                &run.residual_rms_per_frame_px,
            ),
        );
        s += &figure(
            &format!("{id}-image-plane"),
            "Mean image residual per cell of the frame: a radial or one-sided pattern shows an interior-orientation error the model does not carry.",
            &crate::plot::residual_field(&format!("{}: residuals over the image plane", run.run), &run.image_plane),
        );
        s += &figure(
            &format!("{id}-correlation"),
            "Correlations of the mounting parameters and the estimated interior orientation.",
            &crate::plot::correlation_matrix(
                &format!("{}: correlation of mounting and IOP", run.run),
                &run.correlation,
            ),
        );
        let with_sigma0: Vec<(String, f64)> =
            run.groups.iter().filter_map(|g| g.sigma0.map(|v| (g.group.clone(), v))).collect();
        if !with_sigma0.is_empty() {
            s += &figure(
                &format!("{id}-sigma0"),
                "σ̂0 per observation group (variance components): 1 where the a-priori σ were right.",
                &crate::plot::group_bars(&format!("{}: σ̂0 per observation group", run.run), &with_sigma0, 1.0),
            );
        }
        s += "<table class=\"groups\"><tr><th>group</th><th>count</th><th>RMS per component</th><th>σ̂0</th></tr>\n";
        for g in &run.groups {
            let rms: Vec<String> = g.rms.iter().map(|v| format!("{v:.4}")).collect();
            let _ = writeln!(
                s,
                "<tr><td class=\"name\">{}</td><td>{}</td><td>{} {}</td><td>{}</td></tr>",
                esc(&g.group),
                g.count,
                rms.join(" / "),
                esc(&g.unit),
                g.sigma0.map_or("– (set [iso] variance_components)".to_string(), |v| format!("{v:.3}"))
            );
        }
        s += "</table>\n";
        let _ = writeln!(s, "<h3>Rejected observations: {}</h3>", run.rejected.len());
        if !run.rejected.is_empty() {
            s += "<table class=\"rejected\"><tr><th>image</th><th>point</th><th>w or τ</th><th>test</th><th>residual (px)</th></tr>\n";
            for x in &run.rejected {
                let _ = writeln!(
                    s,
                    "<tr><td class=\"name\">{}</td><td class=\"name\">{}</td><td>{:.2}</td><td class=\"name\">{}</td><td>{:.2}, {:.2}</td></tr>",
                    esc(&x.image),
                    esc(&x.point),
                    x.statistic,
                    esc(&x.test),
                    x.residual_px[0],
                    x.residual_px[1]
                );
            }
            s += "</table>\n";
        }
    }
    s += "</body></html>\n";
    s
}
