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

/// The output CRS of the `*_crs.csv` tables and the block frame the results are in.
pub struct OutputCrs<'a> {
    pub crs: &'a crate::crs::Crs,
    pub frame: &'a crate::geometry::EnuFrame,
}

impl OutputCrs<'_> {
    /// The two horizontal coordinates in the output CRS (latitude, longitude or easting,
    /// northing) and the ellipsoidal height of a block-frame position.
    /// The two coordinates, the ellipsoidal height and, with a geoid, the height above it.
    fn coords(&self, p: &[f64; 3]) -> Result<Vec<f64>, String> {
        let (lat, lon, h) = self.frame.geodetic_from_enu(&crate::geometry::Vec3::from(*p));
        let (a, b, big_h) = self.crs.from_wgs84_3d(lat, lon, h)?;
        let mut v = vec![a, b, h];
        if self.crs.geoid.is_some() {
            v.push(big_h);
        }
        Ok(v)
    }
    fn header(&self) -> Vec<&'static str> {
        let [a, b] = self.crs.axis_names();
        let mut v = vec![a, b, "h"];
        if self.crs.geoid.is_some() {
            v.push("H");
        }
        v
    }
    fn format(&self, v: &[f64]) -> Vec<String> {
        v.iter()
            .enumerate()
            .map(|(i, x)| if i < 2 && self.crs.is_geographic() { format!("{x:.9}") } else { format!("{x:.4}") })
            .collect()
    }
}

/// Points (ISO or DG) in the output CRS: `point, role, lat, lon, h` or `point, role, easting,
/// northing, h`, then `H` (above the geoid) when `[crs] geoid` is given; σ stay in metres along
/// the block's east, north, up.
pub fn points_crs_csv<'a>(
    points: impl Iterator<Item = (&'a str, &'a str, [f64; 3], Option<[f64; 3]>)>,
    out: &OutputCrs,
) -> Result<Vec<u8>, String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut header = vec!["point", "role"];
    header.extend(out.header());
    header.extend(["sx", "sy", "sz"]);
    w.write_record(&header).expect("in-memory CSV");
    for (name, role, p, s) in points {
        let mut row = vec![name.to_string(), role.to_string()];
        row.extend(out.format(&out.coords(&p)?));
        row.extend((0..3).map(|i| s.map(|s| format!("{:.4}", s[i])).unwrap_or_default()));
        w.write_record(&row).expect("in-memory CSV");
    }
    Ok(w.into_inner().expect("in-memory CSV"))
}

/// ISO exterior orientations in the output CRS: the perspective centre, and ω, φ, κ of the
/// camera (`R(ω,φ,κ)` as everywhere) relative to the local level at the exposure for a
/// geographic CRS, or to the map grid there for a projected one: the attitude a POS file in
/// that CRS gives with `pos_format.attitude_frame = "auto"`.
pub fn iso_eop_crs_csv(r: &IsoResult, out: &OutputCrs) -> Result<Vec<u8>, String> {
    use crate::geometry::{opk_from_rotation, rotation_opk, Vec3};
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut header = vec!["image"];
    header.extend(out.header());
    header.extend(["omega", "phi", "kappa"]);
    w.write_record(&header).expect("in-memory CSV");
    for im in &r.images {
        let (lat, lon, _) = out.frame.geodetic_from_enu(&Vec3::from(im.center_m));
        let to_ground = out.frame.rotation_from_enu_at(lat, lon) * out.crs.local_level_from_grid(lat, lon)?;
        let r_c = rotation_opk(&Vec3::from(im.opk_deg.map(f64::to_radians)));
        let opk = opk_from_rotation(&(to_ground.transpose() * r_c));
        let mut row = vec![im.image.clone()];
        row.extend(out.format(&out.coords(&im.center_m)?));
        row.extend(opk.iter().map(|v| format!("{:.7}", v.to_degrees())));
        w.write_record(&row).expect("in-memory CSV");
    }
    Ok(w.into_inner().expect("in-memory CSV"))
}
