//! SVG plots of the report: block layout, check-point error vectors, residual histograms.
//! Written by hand: a few primitives are all these need.

use std::fmt::Write;

use crate::block::Block;
use crate::geometry::{rotation_opk, CameraPose, Vec3};
use crate::io::control::ControlRole;

const COLOURS: [&str; 6] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"];

struct Frame {
    x0: f64,
    y0: f64,
    scale: f64,
    ox: f64,
    oy: f64,
    h: f64,
}

impl Frame {
    fn fit(lo: [f64; 2], hi: [f64; 2], ox: f64, oy: f64, w: f64, h: f64) -> Self {
        let sx = w / (hi[0] - lo[0]).max(1e-9);
        let sy = h / (hi[1] - lo[1]).max(1e-9);
        Frame { x0: lo[0], y0: lo[1], scale: sx.min(sy), ox, oy, h }
    }
    fn p(&self, x: f64, y: f64) -> (f64, f64) {
        (self.ox + (x - self.x0) * self.scale, self.oy + self.h - (y - self.y0) * self.scale)
    }
}

fn header(w: f64, h: f64) -> String {
    format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n")
}

/// Footprints on the mean point height (from POS and nominal mounting), image centres,
/// control and check points.
pub fn block_layout(block: &Block, (lever_arm_m, boresight_deg): ([f64; 3], [f64; 3])) -> String {
    let r_cb = rotation_opk(&Vec3::from(boresight_deg.map(f64::to_radians)));
    let cam = &block.camera;
    let z = block.points.iter().filter_map(|p| p.control.as_ref().map(|c| c.position_m[2])).next().unwrap_or(0.0);
    let mut polys = Vec::new();
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for im in &block.images {
        let pose = CameraPose::from_pos(&im.pos_m, &im.body_to_ground, &Vec3::from(lever_arm_m), &r_cb);
        let corners = [
            (0.0, 0.0),
            (cam.width_px as f64, 0.0),
            (cam.width_px as f64, cam.height_px as f64),
            (0.0, cam.height_px as f64),
        ];
        let mut poly = Vec::new();
        for (c, r) in corners {
            let u = cam.ray(&pose.cam_to_ground, c, r);
            if u[2] >= -1e-6 {
                continue;
            }
            let s = (z - pose.center_m[2]) / u[2];
            let g = pose.center_m + u * s;
            poly.push([g[0], g[1]]);
            for a in 0..2 {
                lo[a] = lo[a].min(g[a]);
                hi[a] = hi[a].max(g[a]);
            }
        }
        polys.push((poly, [im.pos_m[0], im.pos_m[1]], im.name.clone()));
    }
    let (w, h) = (800.0, 800.0);
    let f = Frame::fit(lo, hi, 40.0, 40.0, w - 80.0, h - 80.0);
    let mut s = header(w, h);
    let _ = writeln!(s, "<text x=\"40\" y=\"24\" font-size=\"16\">Block layout: {} images, footprints from POS + nominal mounting</text>", block.images.len());
    for (poly, _, _) in &polys {
        let pts: Vec<String> = poly
            .iter()
            .map(|p| {
                let (x, y) = f.p(p[0], p[1]);
                format!("{x:.1},{y:.1}")
            })
            .collect();
        let _ = writeln!(
            s,
            "<polygon points=\"{}\" fill=\"#1f77b4\" fill-opacity=\"0.06\" stroke=\"#1f77b4\" stroke-width=\"0.7\"/>",
            pts.join(" ")
        );
    }
    for (_, c, name) in &polys {
        let (x, y) = f.p(c[0], c[1]);
        let _ = writeln!(
            s,
            "<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"2.5\" fill=\"#1f77b4\"><title>{name}</title></circle>"
        );
    }
    for p in &block.points {
        let Some(c) = &p.control else { continue };
        let (x, y) = f.p(c.position_m[0], c.position_m[1]);
        let (colour, shape) = match c.role {
            ControlRole::Check => ("#2ca02c", format!("<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"3\"")),
            _ => (
                "#d62728",
                format!(
                    "<polygon points=\"{:.1},{:.1} {:.1},{:.1} {:.1},{:.1}\"",
                    x,
                    y - 7.0,
                    x - 6.0,
                    y + 5.0,
                    x + 6.0,
                    y + 5.0
                ),
            ),
        };
        let _ = writeln!(
            s,
            "{shape} fill=\"{colour}\"><title>{} ({})</title></{}>",
            p.name,
            c.role.name(),
            if c.role == ControlRole::Check { "circle" } else { "polygon" }
        );
    }
    let _ = writeln!(s, "<text x=\"40\" y=\"{}\">● image centre  ▲ control  ● (green) check point</text>", h - 12.0);
    s.push_str("</svg>\n");
    s
}

/// Check-point error vectors, one panel per run, exaggerated by a common factor.
pub fn check_errors(runs: &[(String, Vec<([f64; 3], [f64; 3])>)]) -> String {
    let n = runs.len().max(1);
    let cols = n.min(2);
    let rows = n.div_ceil(cols);
    let (pw, ph) = (420.0, 420.0);
    let (w, h) = (pw * cols as f64, ph * rows as f64 + 30.0);
    let mut s = header(w, h);
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    let mut max_err: f64 = 1e-9;
    for (_, v) in runs {
        for (p, d) in v {
            for a in 0..2 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
            max_err = max_err.max((d[0] * d[0] + d[1] * d[1]).sqrt()).max(d[2].abs());
        }
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1.0);
    let exaggeration = 0.08 * span / max_err;
    let _ = writeln!(s, "<text x=\"10\" y=\"20\" font-size=\"15\">Check-point errors (horizontal arrows, vertical bars; ×{exaggeration:.0})</text>");
    for (i, (name, v)) in runs.iter().enumerate() {
        let (cx, cy) = ((i % cols) as f64 * pw, 30.0 + (i / cols) as f64 * ph);
        let f = Frame::fit(lo, hi, cx + 30.0, cy + 30.0, pw - 60.0, ph - 60.0);
        let colour = COLOURS[i % COLOURS.len()];
        let _ = writeln!(
            s,
            "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#ccc\"/>",
            cx + 5.0,
            cy + 5.0,
            pw - 10.0,
            ph - 10.0
        );
        let _ = writeln!(s, "<text x=\"{}\" y=\"{}\" font-size=\"13\">{name}</text>", cx + 12.0, cy + 22.0);
        for (p, d) in v {
            let (x, y) = f.p(p[0], p[1]);
            let (x2, y2) = f.p(p[0] + d[0] * exaggeration, p[1] + d[1] * exaggeration);
            let _ = writeln!(s, "<line x1=\"{x:.1}\" y1=\"{y:.1}\" x2=\"{x2:.1}\" y2=\"{y2:.1}\" stroke=\"{colour}\" stroke-width=\"1.4\"/>");
            let dz = d[2] * exaggeration * f.scale;
            let _ = writeln!(s, "<line x1=\"{x:.1}\" y1=\"{y:.1}\" x2=\"{x:.1}\" y2=\"{:.1}\" stroke=\"#555\" stroke-width=\"3\" stroke-opacity=\"0.5\"/>", y - dz);
            let _ = writeln!(s, "<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"1.5\" fill=\"black\"/>");
        }
    }
    s.push_str("</svg>\n");
    s
}

/// Histograms of named samples.
pub fn histograms(series: &[(String, Vec<f64>)]) -> String {
    let (pw, ph) = (420.0, 260.0);
    let n = series.len().max(1);
    let mut s = header(pw, ph * n as f64);
    for (i, (name, v)) in series.iter().enumerate() {
        let oy = i as f64 * ph;
        let _ = writeln!(s, "<text x=\"10\" y=\"{}\" font-size=\"13\">{name}</text>", oy + 18.0);
        if v.is_empty() {
            continue;
        }
        let mut sorted: Vec<f64> = v.iter().cloned().filter(|x| x.is_finite()).collect();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let hi = sorted[(sorted.len() as f64 * 0.99) as usize].max(1e-9);
        let bins = 30;
        let mut counts = vec![0usize; bins];
        for x in &sorted {
            let b = ((x / hi) * bins as f64).floor().clamp(0.0, (bins - 1) as f64) as usize;
            counts[b] += 1;
        }
        let cmax = *counts.iter().max().unwrap_or(&1) as f64;
        let (x0, y0, w, h) = (40.0, oy + 30.0, pw - 60.0, ph - 70.0);
        for (b, c) in counts.iter().enumerate() {
            let bh = h * *c as f64 / cmax;
            let _ = writeln!(
                s,
                "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"{}\"/>",
                x0 + b as f64 * w / bins as f64,
                y0 + h - bh,
                w / bins as f64 - 1.0,
                COLOURS[i % COLOURS.len()]
            );
        }
        let _ = writeln!(
            s,
            "<text x=\"{x0}\" y=\"{}\">0</text><text x=\"{}\" y=\"{}\">{hi:.2}</text>",
            y0 + h + 14.0,
            x0 + w - 30.0,
            y0 + h + 14.0
        );
    }
    s.push_str("</svg>\n");
    s
}
