//! SVG plots of the report: block layout and overlap, check-point error vectors, residual
//! histograms and fields, bars per frame or group, the correlation matrix.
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
    /// A ground polygon as an SVG `points` attribute.
    fn points(&self, poly: &[[f64; 2]]) -> String {
        let pts: Vec<String> = poly
            .iter()
            .map(|q| {
                let (x, y) = self.p(q[0], q[1]);
                format!("{x:.1},{y:.1}")
            })
            .collect();
        pts.join(" ")
    }
}

fn header(w: f64, h: f64) -> String {
    format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n")
}

/// Footprints on the mean point height (from POS and nominal mounting), image centres,
/// control and check points.
pub fn block_layout(block: &Block, nominal: &[([f64; 3], [f64; 3])]) -> String {
    let z = block.points.iter().filter_map(|p| p.control.as_ref().map(|c| c.position_m[2])).next().unwrap_or(0.0);
    let mut polys = Vec::new();
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for (i, im) in block.images.iter().enumerate() {
        // Each frame through its camera and that camera's nominal mounting (a rig's own).
        let (lever_arm_m, boresight_deg) = crate::dg::of_camera(nominal, im.camera);
        let r_cb = rotation_opk(&Vec3::from(boresight_deg.map(f64::to_radians)));
        let pose = CameraPose::from_pos(&im.pos_m, &im.body_to_ground, &Vec3::from(*lever_arm_m), &r_cb);
        // The frame's border on the control height (empty when a border ray misses it).
        let poly = crate::frontend::pairs::footprint(block.camera_of(i), &pose, z).unwrap_or_default();
        for g in &poly {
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
        let _ = writeln!(
            s,
            "<polygon points=\"{}\" fill=\"#1f77b4\" fill-opacity=\"0.06\" stroke=\"#1f77b4\" stroke-width=\"0.7\"/>",
            f.points(poly)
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

/// Escapes text for SVG/HTML content and attributes.
pub fn esc(t: &str) -> String {
    t.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// Fill of an overlap count: white for none, then darker blues up to 9 and more.
fn overlap_colour(n: u32) -> &'static str {
    const RAMP: [&str; 10] =
        ["#ffffff", "#deebf7", "#c6dbef", "#9ecae1", "#6baed6", "#4292c6", "#2171b5", "#08519c", "#08306b", "#041a3c"];
    RAMP[(n as usize).min(RAMP.len() - 1)]
}

/// The overlap count map with the footprints, image centres and control over it.
pub fn overlap_map(layout: &crate::quality::Layout) -> String {
    let o = &layout.overlap;
    let (w, h) = (800.0, 800.0);
    let mut s = header(w, h);
    let _ = writeln!(
        s,
        "<text x=\"40\" y=\"24\" font-size=\"16\">Overlap: frames seeing each cell ({} footprints at {:.1} m, poses from {})</text>",
        layout.footprints.len(),
        layout.plane_height_m,
        esc(&layout.poses_from)
    );
    if o.cols == 0 || o.rows == 0 {
        let _ = writeln!(s, "<text x=\"40\" y=\"60\">no footprint meets the plane</text>");
        s.push_str("</svg>\n");
        return s;
    }
    let lo = o.origin_m;
    let hi = [lo[0] + o.cols as f64 * o.cell_m, lo[1] + o.rows as f64 * o.cell_m];
    let f = Frame::fit(lo, hi, 40.0, 40.0, w - 80.0, h - 120.0);
    let cell_px = o.cell_m * f.scale;
    for row in 0..o.rows {
        for col in 0..o.cols {
            let n = o.counts[row * o.cols + col];
            if n == 0 {
                continue;
            }
            let (x, y) = f.p(lo[0] + col as f64 * o.cell_m, lo[1] + (row + 1) as f64 * o.cell_m);
            let _ = writeln!(
                s,
                "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{:.2}\" height=\"{:.2}\" fill=\"{}\"><title>{n}</title></rect>",
                cell_px + 0.3,
                cell_px + 0.3,
                overlap_colour(n)
            );
        }
    }
    for fp in &layout.footprints {
        let _ = writeln!(
            s,
            "<polygon points=\"{}\" fill=\"none\" stroke=\"#d62728\" stroke-opacity=\"0.35\" stroke-width=\"0.6\"><title>{}</title></polygon>",
            f.points(&fp.polygon_m),
            esc(&fp.image)
        );
    }
    for m in &layout.control {
        let (x, y) = f.p(m.position_m[0], m.position_m[1]);
        let colour = if m.role == "check" { "#2ca02c" } else { "#ff7f0e" };
        let _ = writeln!(
            s,
            "<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"3.5\" fill=\"{colour}\" stroke=\"black\" stroke-width=\"0.5\"><title>{} ({})</title></circle>",
            esc(&m.name),
            esc(&m.role)
        );
    }
    // Legend: the colour of each count.
    let ly = h - 60.0;
    for n in 0..10u32 {
        let x = 40.0 + n as f64 * 44.0;
        let _ = writeln!(
            s,
            "<rect x=\"{x}\" y=\"{ly}\" width=\"40\" height=\"14\" fill=\"{}\" stroke=\"#999\"/><text x=\"{}\" y=\"{}\">{}{}</text>",
            overlap_colour(n),
            x + 12.0,
            ly + 30.0,
            n,
            if n == 9 { "+" } else { "" }
        );
    }
    let _ = writeln!(s, "<text x=\"500\" y=\"{}\">● orange: control  ● green: check</text>", ly + 12.0);
    s.push_str("</svg>\n");
    s
}

/// One bar per frame (`unit` on the axis); the frame's name and value in each bar's tooltip.
pub fn frame_bars(title: &str, unit: &str, values: &[crate::quality::FrameValue]) -> String {
    let (w, h) = (800.0, 300.0);
    let mut s = header(w, h);
    let _ = writeln!(s, "<text x=\"40\" y=\"20\" font-size=\"15\">{}</text>", esc(title));
    let (x0, y0, pw, ph) = (60.0, 35.0, w - 80.0, h - 80.0);
    let vmax = values.iter().map(|v| v.value).filter(|v| v.is_finite()).fold(0.0f64, f64::max).max(1e-9);
    let n = values.len().max(1) as f64;
    let bw = pw / n;
    let _ = writeln!(s, "<line x1=\"{x0}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"#333\"/>", y0 + ph, x0 + pw, y0 + ph);
    let _ = writeln!(s, "<line x1=\"{x0}\" y1=\"{y0}\" x2=\"{x0}\" y2=\"{}\" stroke=\"#333\"/>", y0 + ph);
    for (i, v) in values.iter().enumerate() {
        let val = if v.value.is_finite() { v.value } else { 0.0 };
        let bh = ph * val / vmax;
        let _ = writeln!(
            s,
            "<rect x=\"{:.2}\" y=\"{:.2}\" width=\"{:.2}\" height=\"{bh:.2}\" fill=\"#1f77b4\"><title>{}: {}</title></rect>",
            x0 + i as f64 * bw,
            y0 + ph - bh,
            (bw - 0.5).max(0.5),
            esc(&v.frame),
            fmt_value(val)
        );
    }
    let _ = writeln!(s, "<text x=\"4\" y=\"{}\">{}</text>", y0 + 10.0, fmt_value(vmax));
    let _ = writeln!(s, "<text x=\"40\" y=\"{}\">0</text>", y0 + ph);
    let _ = writeln!(
        s,
        "<text x=\"{x0}\" y=\"{}\">{} frames, in block order; {}</text>",
        y0 + ph + 20.0,
        values.len(),
        esc(unit)
    );
    s.push_str("</svg>\n");
    s
}

fn fmt_value(v: f64) -> String {
    if v == v.round() && v.abs() < 1e9 {
        format!("{v:.0}")
    } else {
        format!("{v:.3}")
    }
}

/// Mean image residual per cell of the frame, as arrows from the cell centres (exaggerated so
/// that the longest spans most of a cell); the frame drawn with its aspect.
pub fn residual_field(title: &str, field: &crate::quality::ImagePlaneField) -> String {
    let (w, h) = (640.0, 560.0);
    let mut s = header(w, h);
    let _ = writeln!(s, "<text x=\"20\" y=\"20\" font-size=\"15\">{}</text>", esc(title));
    let aspect = field.height_px.max(1) as f64 / field.width_px.max(1) as f64;
    let fw = (w - 60.0).min((h - 90.0) / aspect);
    let fh = fw * aspect;
    let (x0, y0) = (30.0, 35.0);
    let _ = writeln!(
        s,
        "<rect x=\"{x0}\" y=\"{y0}\" width=\"{fw:.1}\" height=\"{fh:.1}\" fill=\"#f7f7f7\" stroke=\"#333\"/>"
    );
    let (cw, ch) = (fw / field.cols.max(1) as f64, fh / field.rows.max(1) as f64);
    let longest = field.cells.iter().map(|c| c.mean_px[0].hypot(c.mean_px[1])).fold(0.0f64, f64::max).max(1e-12);
    let gain = 0.45 * cw.min(ch) / longest;
    for (k, c) in field.cells.iter().enumerate() {
        let (col, row) = (k % field.cols.max(1), k / field.cols.max(1));
        let (cx, cy) = (x0 + (col as f64 + 0.5) * cw, y0 + (row as f64 + 0.5) * ch);
        let _ = writeln!(
            s,
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{cw:.1}\" height=\"{ch:.1}\" fill=\"none\" stroke=\"#ddd\"><title>{} observations, mean ({:.3}, {:.3}) px, RMS {:.3} px</title></rect>",
            x0 + col as f64 * cw,
            y0 + row as f64 * ch,
            c.count,
            c.mean_px[0],
            c.mean_px[1],
            c.rms_px
        );
        if c.count == 0 {
            continue;
        }
        let (ex, ey) = (cx + c.mean_px[0] * gain, cy + c.mean_px[1] * gain);
        let _ = writeln!(
            s,
            "<line x1=\"{cx:.1}\" y1=\"{cy:.1}\" x2=\"{ex:.1}\" y2=\"{ey:.1}\" stroke=\"#d62728\" stroke-width=\"2\"/><circle cx=\"{cx:.1}\" cy=\"{cy:.1}\" r=\"2\" fill=\"#333\"/>"
        );
    }
    let _ = writeln!(
        s,
        "<text x=\"{x0}\" y=\"{:.1}\">{}×{} px frame, {}×{} cells; longest mean residual {:.3} px (arrows ×{:.0})</text>",
        y0 + fh + 20.0,
        field.width_px,
        field.height_px,
        field.cols,
        field.rows,
        longest,
        gain
    );
    s.push_str("</svg>\n");
    s
}

/// The correlation matrix as a blue (−1) – white – red (+1) grid with the values.
pub fn correlation_matrix(title: &str, m: &crate::quality::CorrelationMatrix) -> String {
    let n = m.names.len();
    let cell = if n > 10 { 36.0 } else { 48.0 };
    let (w, h) = (120.0 + cell * n as f64 + 20.0, 60.0 + cell * n as f64 + 20.0);
    let mut s = header(w.max(300.0), h);
    let _ = writeln!(s, "<text x=\"10\" y=\"20\" font-size=\"15\">{}</text>", esc(title));
    if n == 0 {
        let _ = writeln!(s, "<text x=\"10\" y=\"45\">no estimated calibration parameters</text>");
    }
    let (x0, y0) = (120.0, 40.0);
    for (i, name) in m.names.iter().enumerate() {
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>",
            x0 - 6.0,
            y0 + (i as f64 + 0.6) * cell,
            esc(name)
        );
        for j in 0..n {
            let r = m.matrix.get(i).and_then(|row| row.get(j)).copied().unwrap_or(0.0);
            let r = if r.is_finite() { r.clamp(-1.0, 1.0) } else { 0.0 };
            let t = r.abs();
            let (cr, cg, cb) = if r >= 0.0 {
                (255.0, 255.0 * (1.0 - t), 255.0 * (1.0 - t))
            } else {
                (255.0 * (1.0 - t), 255.0 * (1.0 - t), 255.0)
            };
            let _ = writeln!(
                s,
                "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{cell}\" height=\"{cell}\" fill=\"rgb({:.0},{:.0},{:.0})\" stroke=\"#eee\"><title>{} ↔ {}: {r:.3}</title></rect><text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\">{r:.2}</text>",
                x0 + j as f64 * cell,
                y0 + i as f64 * cell,
                cr,
                cg,
                cb,
                esc(name),
                esc(&m.names[j]),
                x0 + (j as f64 + 0.5) * cell,
                y0 + (i as f64 + 0.6) * cell
            );
        }
    }
    s.push_str("</svg>\n");
    s
}

/// Bars of a value per named group with a reference line (σ̂0 per observation group: 1).
pub fn group_bars(title: &str, groups: &[(String, f64)], reference: f64) -> String {
    let (w, row) = (640.0, 28.0);
    let h = 50.0 + row * groups.len().max(1) as f64 + 20.0;
    let mut s = header(w, h);
    let _ = writeln!(s, "<text x=\"10\" y=\"20\" font-size=\"15\">{}</text>", esc(title));
    let vmax = groups.iter().map(|g| g.1).filter(|v| v.is_finite()).fold(reference, f64::max) * 1.1;
    let (x0, y0, pw) = (200.0, 40.0, w - 260.0);
    for (i, (name, v)) in groups.iter().enumerate() {
        let y = y0 + i as f64 * row;
        let v = if v.is_finite() { *v } else { 0.0 };
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text><rect x=\"{x0}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"#9467bd\"><title>{}: {v:.3}</title></rect><text x=\"{:.1}\" y=\"{:.1}\">{v:.3}</text>",
            x0 - 6.0,
            y + 15.0,
            esc(name),
            pw * v / vmax,
            row - 8.0,
            esc(name),
            x0 + pw * v / vmax + 4.0,
            y + 15.0
        );
    }
    let xr = x0 + pw * reference / vmax;
    let _ = writeln!(
        s,
        "<line x1=\"{xr:.1}\" y1=\"{}\" x2=\"{xr:.1}\" y2=\"{:.1}\" stroke=\"#333\" stroke-dasharray=\"4 3\"/>",
        y0 - 5.0,
        y0 + row * groups.len().max(1) as f64
    );
    s.push_str("</svg>\n");
    s
}
