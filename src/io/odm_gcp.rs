//! OpenDroneMap / OpenSfM ground control file (`gcp_list.txt`).
//!
//! Format (ODM documentation, "Ground Control Points", GCP file format,
//! <https://docs.opendronemap.org/gcp/>; OpenSfM documentation, "Ground Control Points",
//! <https://opensfm.org/docs/gcp.html>):
//!
//! ```text
//! <projection>
//! geo_x geo_y geo_z im_x im_y image_name [gcp_name] [extra1] [extra2]
//! ```
//!
//! * The first line names the CRS: a PROJ string, `EPSG:<code>`, `WGS84` (OpenSfM) or
//!   `WGS84 UTM <zone>[N|S]`. Lines starting with `#` and blank lines are skipped here.
//! * Fields are separated by tabs or spaces; the 7th (optional) is the point's label, further
//!   ones are ignored. Elevation may be `NaN` ("no value", ODM).
//! * Axis order: `geo_x` is the easting or the **longitude**, `geo_y` the northing or the
//!   latitude (OpenSfM: "In this case `<geo_x> = longitude`, `<geo_y> = latitude`"; ODM's
//!   `EPSG:4326` examples give the longitude first). isopipe's geographic control is
//!   `lat, lon, h`, so the two are swapped for a geographic CRS.
//! * Pixels: `im_x, im_y` are "the pixel coordinates where the GCP is observed" (OpenSfM),
//!   whose pixel coordinates have "the origin at the center of the top-left pixel"
//!   (OpenSfM documentation, Geometric Models, Pixel Coordinates; ODM hands the file to
//!   OpenSfM). isopipe's origin is the top-left corner of that pixel: `col = im_x + 0.5`,
//!   `row = im_y + 0.5`.
//! * Heights are taken as the CRS's heights (ellipsoidal, or above the geoid with
//!   `[crs] control_heights = "geoid"`): the file does not say which.
//!
//! The file carries no σ: the caller gives one per axis. A point whose elevation is `NaN`
//! becomes a horizontal control point, placed at the median height of the points that have one
//! for the conversion to the block frame (said in `warnings`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::control::{ControlCrs, ControlPoint, ControlRole};
use super::observations::ImageObservation;
use super::InputError;
use crate::crs::CrsKind;
use crate::geometry::Vec3;

/// A `gcp_list.txt` read whole.
#[derive(Clone, Debug)]
pub struct OdmGcpList {
    pub file: PathBuf,
    /// The CRS of the coordinates, as [`crate::crs::Crs::parse`] takes it (`WGS84` becomes
    /// `EPSG:4326`, `WGS84 UTM 32N` becomes `EPSG:32632`; a PROJ string stays as written).
    pub crs: String,
    pub kind: CrsKind,
    /// One per point, coordinates in the file's CRS in isopipe's order: `lat, lon, h` for a
    /// geographic CRS, `easting, northing, h` for a projected one. `line` is the first line
    /// naming the point.
    pub points: Vec<ControlPoint>,
    /// `col_px, row_px` from the top-left corner of the top-left pixel.
    pub observations: Vec<ImageObservation>,
    pub warnings: Vec<String>,
}

const COLUMNS: [&str; 6] = ["geo_x", "geo_y", "geo_z", "im_x", "im_y", "image_name"];

pub fn read_odm_gcp(file: &Path, sigma_m: Vec3) -> Result<OdmGcpList, InputError> {
    let bytes = std::fs::read(file).map_err(|source| InputError::Io { file: file.to_path_buf(), source })?;
    parse_odm_gcp(file, &bytes, sigma_m)
}

/// Parses the bytes of a `gcp_list.txt`; `sigma_m` is the σ (m) of the points' east, north and
/// up (all must be > 0).
pub fn parse_odm_gcp(file: &Path, bytes: &[u8], sigma_m: Vec3) -> Result<OdmGcpList, InputError> {
    if !sigma_m.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(InputError::file(file, format!("the GCP σ must be finite and > 0, given {sigma_m:?}")));
    }
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let field_err = |line: u64, col: usize, message: String| InputError::Field {
        file: file.to_path_buf(),
        line,
        column: COLUMNS[col].to_string(),
        message,
    };
    let mut header: Option<(String, CrsKind)> = None;
    // Per row: line, [x, y, z] as given, pixel, image, label.
    struct Row {
        line: u64,
        geo: [f64; 3],
        px: (f64, f64),
        image: String,
        label: Option<String>,
    }
    let mut rows: Vec<Row> = Vec::new();
    for (i, raw) in bytes.split(|b| *b == b'\n').enumerate() {
        let line = i as u64 + 1;
        let text = std::str::from_utf8(raw).map_err(|_| InputError::Line {
            file: file.to_path_buf(),
            line,
            message: "not valid UTF-8".into(),
        })?;
        let text = text.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        if header.is_none() {
            let (def, kind) =
                classify_crs(text).map_err(|message| InputError::Line { file: file.to_path_buf(), line, message })?;
            header = Some((def, kind));
            continue;
        }
        let f: Vec<&str> = text.split_whitespace().collect();
        if f.len() < 6 {
            return Err(InputError::Line {
                file: file.to_path_buf(),
                line,
                message: format!(
                    "expected at least 6 fields (geo_x geo_y geo_z im_x im_y image_name [gcp_name]), found {}",
                    f.len()
                ),
            });
        }
        let mut v = [0.0; 5];
        for c in 0..5 {
            let x: f64 =
                f[c].parse().map_err(|_| field_err(line, c, format!("expected a number, found `{}`", f[c])))?;
            // ODM: "Elevation values can be set to NaN to indicate no value".
            if !(x.is_finite() || (c == 2 && x.is_nan())) {
                return Err(field_err(line, c, format!("expected a finite number, found `{}`", f[c])));
            }
            v[c] = x;
        }
        rows.push(Row {
            line,
            geo: [v[0], v[1], v[2]],
            px: (v[3], v[4]),
            image: f[5].to_string(),
            label: f.get(6).map(|s| s.to_string()),
        });
    }
    let (crs, kind) = header.ok_or_else(|| InputError::file(file, "empty file: expected the CRS on the first line"))?;
    if rows.is_empty() {
        return Err(InputError::file(file, "no GCP rows after the CRS line"));
    }
    let geographic = kind == CrsKind::Geographic;
    if geographic {
        for r in &rows {
            let (lon, lat) = (r.geo[0], r.geo[1]);
            if !(-90.0..=90.0).contains(&lat) {
                let m =
                    format!("latitude must be within ±90° (geo_x is the longitude, geo_y the latitude), found {lat}");
                return Err(field_err(r.line, 1, m));
            }
            if !(-180.0..=360.0).contains(&lon) {
                return Err(field_err(r.line, 0, format!("longitude must be within ±180°, found {lon}")));
            }
        }
    }

    // Names: a label groups rows; unlabelled rows are grouped by identical coordinates and named
    // gcp_1, gcp_2, … in order of first appearance (skipping names the file uses).
    let key = |g: &[f64; 3]| g.map(|x| if x.is_nan() { f64::NAN.to_bits() } else { (x + 0.0).to_bits() });
    let labels: std::collections::HashSet<&str> = rows.iter().filter_map(|r| r.label.as_deref()).collect();
    let mut auto: HashMap<[u64; 3], String> = HashMap::new();
    let mut next = 1usize;
    let mut names = Vec::with_capacity(rows.len());
    for r in &rows {
        let name = match &r.label {
            Some(l) => l.clone(),
            None => auto
                .entry(key(&r.geo))
                .or_insert_with(|| loop {
                    let n = format!("gcp_{next}");
                    next += 1;
                    if !labels.contains(n.as_str()) {
                        break n;
                    }
                })
                .clone(),
        };
        names.push(name);
    }
    // One point per name; the same name with other coordinates is an error naming both lines.
    let mut first: HashMap<&str, usize> = HashMap::new();
    let mut order: Vec<usize> = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        match first.get(names[i].as_str()) {
            Some(&j) if key(&rows[j].geo) != key(&r.geo) => {
                return Err(InputError::Line {
                    file: file.to_path_buf(),
                    line: r.line,
                    message: format!(
                        "GCP `{}` has other coordinates ({} {} {}) than on line {} ({} {} {})",
                        names[i],
                        r.geo[0],
                        r.geo[1],
                        r.geo[2],
                        rows[j].line,
                        rows[j].geo[0],
                        rows[j].geo[1],
                        rows[j].geo[2]
                    ),
                });
            }
            Some(_) => {}
            None => {
                first.insert(names[i].as_str(), i);
                order.push(i);
            }
        }
    }
    let mut warnings = Vec::new();
    let mut heights: Vec<f64> = order.iter().map(|&i| rows[i].geo[2]).filter(|z| !z.is_nan()).collect();
    heights.sort_by(f64::total_cmp);
    let fill_height = match heights.len() {
        0 => 0.0,
        n if n % 2 == 1 => heights[n / 2],
        n => 0.5 * (heights[n / 2 - 1] + heights[n / 2]),
    };
    let mut points = Vec::with_capacity(order.len());
    for &i in &order {
        let r = &rows[i];
        let (mut p, mut role, mut s) = (Vec3::from(r.geo), ControlRole::Full, sigma_m);
        if geographic {
            p = Vec3::new(r.geo[1], r.geo[0], r.geo[2]);
        }
        if p[2].is_nan() {
            p[2] = fill_height;
            role = ControlRole::Horizontal;
            s[2] = f64::NAN;
            warnings.push(format!(
                "{}:{}: GCP `{}` has no elevation (NaN): a horizontal control point, converted at the median height {fill_height} m",
                file.display(),
                r.line,
                names[i]
            ));
        }
        points.push(ControlPoint {
            name: names[i].clone(),
            line: r.line,
            position_m: p,
            sigma_m: s,
            role,
            sigma_axes: None,
        });
    }
    let observations = rows
        .iter()
        .zip(&names)
        .map(|(r, name)| ImageObservation {
            image: r.image.clone(),
            point: name.clone(),
            col_px: r.px.0 + 0.5,
            row_px: r.px.1 + 0.5,
            sigma_px: None,
            source: format!("{}:{}", file.display(), r.line),
        })
        .collect();
    Ok(OdmGcpList { file: file.to_path_buf(), crs, kind, points, observations, warnings })
}

/// The CRS definition of a header line for [`crate::crs::Crs::parse`], and its kind. WGS84
/// spellings and UTM zones are told without PROJ; other EPSG codes and WKT need it.
pub fn classify_crs(header: &str) -> Result<(String, CrsKind), String> {
    let h = header.trim();
    let upper = h.to_ascii_uppercase();
    if ["WGS84", "EPSG:4326", "EPSG:4979", "OGC:CRS84"].contains(&upper.as_str()) {
        return Ok(("EPSG:4326".to_string(), CrsKind::Geographic));
    }
    // `WGS84 UTM 16N` (ODM, OpenSfM).
    let words: Vec<&str> = upper.split_whitespace().collect();
    if words.len() == 3 && words[0] == "WGS84" && words[1] == "UTM" {
        let z = words[2];
        let (zone, hemi) = z.split_at(z.len().saturating_sub(1));
        let zone: u32 = zone.parse().map_err(|_| format!("`{h}`: expected `WGS84 UTM <zone>[N|S]`"))?;
        let base = match hemi {
            "N" => 32600,
            "S" => 32700,
            _ => return Err(format!("`{h}`: expected `WGS84 UTM <zone>[N|S]`")),
        };
        if !(1..=60).contains(&zone) {
            return Err(format!("`{h}`: a UTM zone is 1 to 60"));
        }
        return Ok((format!("EPSG:{}", base + zone), CrsKind::Projected));
    }
    if let Some(code) = upper.strip_prefix("EPSG:").and_then(|c| c.parse::<u32>().ok()) {
        if (32601..=32660).contains(&code) || (32701..=32760).contains(&code) {
            return Ok((format!("EPSG:{code}"), CrsKind::Projected));
        }
    }
    if h.starts_with('+') {
        let proj = h.split_whitespace().find_map(|t| t.strip_prefix("+proj=")).map(str::to_ascii_lowercase);
        return match proj.as_deref() {
            Some("longlat" | "latlong" | "lonlat" | "latlon") => Ok((h.to_string(), CrsKind::Geographic)),
            Some("geocent" | "cart") => Err(format!("`{h}`: a geocentric CRS is not a map CRS for control")),
            Some(_) => Ok((h.to_string(), CrsKind::Projected)),
            None => Err(format!("`{h}`: a PROJ string without `+proj=`")),
        };
    }
    match crate::crs::Crs::parse(h) {
        Ok(c) => Ok((h.to_string(), c.kind)),
        Err(e) => Err(format!("first line: expected the CRS of the coordinates: {e}")),
    }
}

impl OdmGcpList {
    /// The control points in the block frame: converted like a control CSV in this CRS
    /// (`crs` must be the parsed [`OdmGcpList::crs`], with its geoid if heights are above one);
    /// `None` keeps the coordinates as they are.
    pub fn control_points(&self, crs: ControlCrs) -> Result<Vec<ControlPoint>, InputError> {
        let Some((c, frame)) = crs else { return Ok(self.points.clone()) };
        let mut out = self.points.clone();
        for p in &mut out {
            let (lat, lon, h) = c.to_wgs84_3d(p.position_m[0], p.position_m[1], p.position_m[2]).map_err(|e| {
                InputError::Field { file: self.file.clone(), line: p.line, column: "geo_x".into(), message: e }
            })?;
            p.position_m = frame.enu_from_geodetic(lat, lon, h);
            p.sigma_axes = Some(crate::io::control::sigma_axes_in_block(c, frame, lat, lon).map_err(|e| {
                InputError::Field { file: self.file.clone(), line: p.line, column: "geo_x".into(), message: e }
            })?);
        }
        Ok(out)
    }

    /// The points as isopipe's control CSV (`point,lat,lon,h,…` or `point,x,y,z,…`, with σ and
    /// role), to give as `[input] control` with `[crs] control` = [`OdmGcpList::crs`].
    pub fn control_csv(&self) -> Vec<u8> {
        let mut w = csv::Writer::from_writer(Vec::new());
        let xyz = if self.kind == CrsKind::Geographic { ["lat", "lon", "h"] } else { ["x", "y", "z"] };
        w.write_record(["point", xyz[0], xyz[1], xyz[2], "sx", "sy", "sz", "role"]).expect("in-memory CSV");
        for p in &self.points {
            let mut row = vec![p.name.clone()];
            let prec = if self.kind == CrsKind::Geographic { 10 } else { 4 };
            row.push(format!("{:.*}", prec, p.position_m[0]));
            row.push(format!("{:.*}", prec, p.position_m[1]));
            row.push(format!("{:.4}", p.position_m[2]));
            row.extend(p.sigma_m.iter().map(|s| if s.is_nan() { String::new() } else { format!("{s}") }));
            row.push(p.role.name().to_string());
            w.write_record(&row).expect("in-memory CSV");
        }
        w.into_inner().expect("in-memory CSV")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::Table;

    const SIGMA: Vec3 = Vec3::new(0.02, 0.02, 0.03);

    fn parse(text: &str) -> Result<OdmGcpList, InputError> {
        parse_odm_gcp(Path::new("gcp_list.txt"), text.as_bytes(), SIGMA)
    }

    /// ODM's documentation example (fixtures/formats/README.md says where it comes from).
    #[test]
    fn reads_the_odm_documentation_example() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/formats/odm_gcp_list.txt");
        let g = read_odm_gcp(&file, SIGMA).unwrap();
        assert_eq!(g.crs, "+proj=utm +zone=10 +ellps=WGS84 +datum=WGS84 +units=m +no_defs");
        assert_eq!(g.kind, CrsKind::Projected);
        let names: Vec<&str> = g.points.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["gcp_1", "gcp_2", "gcp_3"], "three different coordinates, no labels");
        assert_eq!(g.points[0].position_m, Vec3::new(544256.7, 5320919.9, 5.0));
        assert_eq!(g.points[2].position_m, Vec3::new(544033.4, 5320876.0, 5.0));
        assert!(g.points.iter().all(|p| p.role == ControlRole::Full && p.sigma_m == SIGMA));
        assert_eq!(g.observations.len(), 3);
        let o = &g.observations[1];
        assert_eq!((o.image.as_str(), o.point.as_str()), ("IMG_0585.jpg", "gcp_2"));
        // Pixel centres (OpenSfM) to pixel corners (isopipe).
        assert_eq!((o.col_px, o.row_px), (4193.5, 1552.5));
        assert!(o.source.ends_with("odm_gcp_list.txt:3"), "{}", o.source);
        assert!(g.warnings.is_empty());
    }

    /// OpenSfM's documentation example: WGS84, longitude first; one point seen twice.
    #[test]
    fn wgs84_swaps_to_lat_lon_and_groups_identical_coordinates() {
        let g = parse(
            "WGS84\n13.400740745 52.519134104 12.0792090446 2335.0 1416.7 01.jpg\n\
             13.400740745 52.519134104 12.0792090446 2639.1 938.0 02.jpg\n\
             13.400502446 52.519251158 16.7021233002 766.0 1133.1 01.jpg\n",
        )
        .unwrap();
        assert_eq!((g.crs.as_str(), g.kind), ("EPSG:4326", CrsKind::Geographic));
        assert!(crate::crs::Crs::parse(&g.crs).unwrap().is_geographic(), "the project's parser takes it");
        assert_eq!(g.points.len(), 2);
        assert_eq!(g.points[0].position_m, Vec3::new(52.519134104, 13.400740745, 12.0792090446));
        let pts: Vec<&str> = g.observations.iter().map(|o| o.point.as_str()).collect();
        assert_eq!(pts, ["gcp_1", "gcp_1", "gcp_2"]);
        // Into a block frame at the first point: the first point sits at the origin, 12 m up.
        let wgs = crate::crs::Crs::wgs84();
        let frame =
            crate::geometry::EnuFrame { origin_lat_deg: 52.519134104, origin_lon_deg: 13.400740745, origin_h_m: 0.0 };
        let c = g.control_points(Some((&wgs, &frame))).unwrap();
        assert!((c[0].position_m - Vec3::new(0.0, 0.0, 12.0792090446)).norm() < 1e-6, "{:?}", c[0].position_m);
        // The second point is ≈ 16 m west and 13 m north.
        assert!(c[1].position_m[0] < -15.0 && c[1].position_m[1] > 12.0, "{:?}", c[1].position_m);
        // Control CSV the existing reader takes back.
        let t = Table::parse(Path::new("c.csv"), &g.control_csv()).unwrap();
        let back = crate::io::control::parse_control(&t, Some((&wgs, &frame))).unwrap();
        assert!((back[1].position_m - c[1].position_m).norm() < 1e-4);
    }

    #[test]
    fn labels_utm_zones_nan_heights_and_comments() {
        let g = parse(
            "# made by hand\n\nWGS84 UTM 32N\r\n481367 5782936 100\t1000 500 a.jpg\tP1 extra\n\
             481396 5782940 NaN 10 20 a.jpg P2\n481367 5782936 100 11 12 b.jpg P1\n\
             481400 5782950 90 1 2 c.jpg\n481400 5782950 90 3 4 d.jpg gcp_1\n",
        )
        .unwrap();
        assert_eq!((g.crs.as_str(), g.kind), ("EPSG:32632", CrsKind::Projected));
        let names: Vec<&str> = g.points.iter().map(|p| p.name.as_str()).collect();
        // The unlabelled row is not named `gcp_1`: the file uses that label.
        assert_eq!(names, ["P1", "P2", "gcp_2", "gcp_1"]);
        assert_eq!(g.points[0].line, 4);
        let p2 = &g.points[1];
        assert_eq!(p2.role, ControlRole::Horizontal);
        assert!(p2.sigma_m[2].is_nan() && p2.position_m[2] == 90.0, "median of 100, 90, 90");
        assert_eq!(g.warnings.len(), 1);
        assert!(g.warnings[0].contains("gcp_list.txt:5") && g.warnings[0].contains("P2"), "{}", g.warnings[0]);
        assert_eq!(parse("WGS84 UTM 33S\n1 2 3 4 5 a.jpg\n").unwrap().crs, "EPSG:32733");
        assert_eq!(
            parse("+proj=longlat +datum=WGS84\n6.6 46.5 400 4 5 a.jpg\n").unwrap().points[0].position_m,
            Vec3::new(46.5, 6.6, 400.0)
        );
    }

    #[test]
    fn bad_input_names_file_line_and_field() {
        let e = |t: &str| parse(t).err().unwrap().to_string();
        assert_eq!(e(""), "gcp_list.txt: empty file: expected the CRS on the first line");
        assert_eq!(e("EPSG:32632\n"), "gcp_list.txt: no GCP rows after the CRS line");
        assert_eq!(
            e("EPSG:32632\n1 2 3 4 5\n"),
            "gcp_list.txt:2: expected at least 6 fields (geo_x geo_y geo_z im_x im_y image_name [gcp_name]), found 5"
        );
        assert_eq!(e("EPSG:32632\n1 2 3 x 5 a.jpg\n"), "gcp_list.txt:2: column `im_x`: expected a number, found `x`");
        assert_eq!(
            e("EPSG:32632\nNaN 2 3 4 5 a.jpg\n"),
            "gcp_list.txt:2: column `geo_x`: expected a finite number, found `NaN`"
        );
        assert_eq!(
            e("EPSG:32632\n1 2 3 4 inf a.jpg\n"),
            "gcp_list.txt:2: column `im_y`: expected a finite number, found `inf`"
        );
        // Latitude first by mistake.
        assert!(e("EPSG:4326\n46.5 95.0 400 4 5 a.jpg\n").starts_with("gcp_list.txt:2: column `geo_y`: latitude"));
        assert!(e("WGS84 UTM 61N\n1 2 3 4 5 a.jpg\n").starts_with("gcp_list.txt:1: `WGS84 UTM 61N`"));
        assert!(e("WGS84 UTM 3X\n1 2 3 4 5 a.jpg\n").starts_with("gcp_list.txt:1:"));
        assert!(e("+proj=geocent +datum=WGS84\n1 2 3 4 5 a.jpg\n").contains("geocentric"));
        // The same name with other coordinates names both lines.
        assert_eq!(
            e("EPSG:32632\n1 2 3 4 5 a.jpg P\n\n1 2 3.5 4 5 b.jpg P\n"),
            "gcp_list.txt:4: GCP `P` has other coordinates (1 2 3.5) than on line 2 (1 2 3)"
        );
        let bad = parse_odm_gcp(Path::new("gcp_list.txt"), b"EPSG:32632\n1 2 3 4 5 \xFF.jpg\n", SIGMA).unwrap_err();
        assert_eq!(bad.to_string(), "gcp_list.txt:2: not valid UTF-8");
        assert!(parse_odm_gcp(Path::new("g"), b"WGS84\n1 2 3 4 5 a\n", Vec3::new(0.0, 1.0, 1.0)).is_err());
    }

    #[test]
    fn never_panics_on_arbitrary_bytes() {
        use proptest::prelude::*;
        proptest!(|(bytes in proptest::collection::vec(any::<u8>(), 0..200), header in 0usize..3)| {
            let mut text = ["WGS84\n", "EPSG:32632\n", ""][header].as_bytes().to_vec();
            text.extend(&bytes);
            let _ = parse_odm_gcp(Path::new("g"), &text, SIGMA);
        });
    }
}
