//! Writers of the result tables (one per file format): ISO exterior orientations and points,
//! DG points. The column names are relied on by users' scripts (README, Formats).

use crate::adjust::iso::IsoResult;
use crate::adjust::model::Method;
use crate::dg::DgRun;

/// EOPs as an omega-phi-kappa CSV (the form photogrammetric suites import).
pub fn iso_eop_csv(r: &IsoResult) -> Vec<u8> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "image",
        "x",
        "y",
        "z",
        "omega",
        "phi",
        "kappa",
        "sx",
        "sy",
        "sz",
        "s_omega_arcsec",
        "s_phi_arcsec",
        "s_kappa_arcsec",
    ])
    .expect("in-memory CSV");
    for im in &r.images {
        let mut row = vec![im.image.clone()];
        row.extend(im.center_m.iter().map(|v| format!("{v:.4}")));
        row.extend(im.opk_deg.iter().map(|v| format!("{v:.7}")));
        // σ of the EOP are the unknowns' σ in Method 1; in Method 2 the unknowns are the POS.
        let (sp, sa) = match r.method {
            Method::Method1 => (im.sigma_position_m, im.sigma_attitude_arcsec),
            Method::Method2 => (None, None),
        };
        row.extend((0..3).map(|i| sp.map(|s| format!("{:.4}", s[i])).unwrap_or_default()));
        row.extend((0..3).map(|i| sa.map(|s| format!("{:.2}", s[i])).unwrap_or_default()));
        w.write_record(&row).expect("in-memory CSV");
    }
    w.into_inner().expect("in-memory CSV")
}

pub fn iso_points_csv(r: &IsoResult) -> Vec<u8> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["point", "role", "x", "y", "z", "sx", "sy", "sz", "rays"]).expect("in-memory CSV");
    for p in &r.points {
        let mut row = vec![p.point.clone(), p.role.clone()];
        row.extend(p.position_m.iter().map(|v| format!("{v:.4}")));
        row.extend((0..3).map(|i| p.sigma_m.map(|s| format!("{:.4}", s[i])).unwrap_or_default()));
        row.push(p.rays.to_string());
        w.write_record(&row).expect("in-memory CSV");
    }
    w.into_inner().expect("in-memory CSV")
}

/// DG points as CSV (`dg/dg_nominal_points.csv`, `iso/dg_*_points.csv`).
pub fn dg_points_csv(run: &DgRun) -> Vec<u8> {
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
