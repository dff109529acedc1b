//! POS CSV: one record per exposure with the GNSS/INS position and attitude.
//!
//! Columns by (configurable) name: `image`; position `x,y,z` (m) or `lat,lon,h` (degrees,
//! ellipsoidal m, converted to a local ENU frame at the first record, height origin 0);
//! attitude `omega,phi,kappa` (R_b^G = R(ω,φ,κ)) or `roll,pitch,heading` (NED body in ENU);
//! optional per-record σ: `sx,sy,sz` (m) and `s_att` (arcsec).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{InputError, Table};
use crate::geometry::{rotation_opk, rotation_rph, EnuFrame, Mat3, Vec3};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionKind {
    /// Projected or local `x,y,z` in metres.
    Xyz,
    /// Geodetic `lat,lon,h` (WGS84 degrees, ellipsoidal metres).
    LatLonH,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttitudeKind {
    OmegaPhiKappa,
    RollPitchHeading,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AngleUnit {
    Deg,
    Rad,
}

/// How a POS file is laid out (the `[pos_format]` table of `pipeline.toml`); a key left out
/// takes its default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PosFormat {
    pub position: PositionKind,
    pub attitude: AttitudeKind,
    pub angle_unit: AngleUnit,
    /// Renames: canonical column name → the file's column name.
    pub columns: BTreeMap<String, String>,
}

impl Default for PosFormat {
    fn default() -> Self {
        Self {
            position: PositionKind::Xyz,
            attitude: AttitudeKind::OmegaPhiKappa,
            angle_unit: AngleUnit::Deg,
            columns: BTreeMap::new(),
        }
    }
}

/// Canonical POS column names (keys allowed in `[pos_format.columns]`).
pub const POS_COLUMNS: [&str; 14] =
    ["image", "x", "y", "z", "lat", "lon", "h", "omega", "phi", "kappa", "roll", "pitch", "heading", "s_att"];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PosRecord {
    pub image: String,
    pub line: u64,
    /// Position of the POS reference point in the ground frame (m).
    pub position_m: Vec3,
    /// `R_b^G`: body (IMU) frame to ground frame.
    pub body_to_ground: Mat3,
    pub sigma_position_m: Option<Vec3>,
    pub sigma_attitude_arcsec: Option<f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PosFile {
    pub records: Vec<PosRecord>,
    /// Set when positions were geodetic: the local ENU frame they were converted to.
    pub frame: Option<EnuFrame>,
    /// Plausibility warnings (values that look wrong but are not errors).
    pub warnings: Vec<String>,
}

impl PosFile {
    pub fn index(&self) -> HashMap<&str, usize> {
        self.records.iter().enumerate().map(|(i, r)| (r.image.as_str(), i)).collect()
    }
}

pub fn read_pos(file: &Path, fmt: &PosFormat) -> Result<PosFile, InputError> {
    let table = Table::read(file)?;
    parse_pos(&table, fmt)
}

pub fn parse_pos(table: &Table, fmt: &PosFormat) -> Result<PosFile, InputError> {
    let col = |canon: &str| fmt.columns.get(canon).map(String::as_str).unwrap_or(canon).to_string();
    let ci = table.require(&col("image"), "image name")?;
    let (pnames, pwhat) = match fmt.position {
        PositionKind::Xyz => (["x", "y", "z"], "position in metres (pos_format.position = \"xyz\")"),
        PositionKind::LatLonH => (["lat", "lon", "h"], "geodetic position (pos_format.position = \"lat_lon_h\")"),
    };
    let (anames, awhat) = match fmt.attitude {
        AttitudeKind::OmegaPhiKappa => {
            (["omega", "phi", "kappa"], "attitude (pos_format.attitude = \"omega_phi_kappa\")")
        }
        AttitudeKind::RollPitchHeading => {
            (["roll", "pitch", "heading"], "attitude (pos_format.attitude = \"roll_pitch_heading\")")
        }
    };
    let mut pc = [0; 3];
    let mut ac = [0; 3];
    for i in 0..3 {
        pc[i] = table.require(&col(pnames[i]), pwhat)?;
        ac[i] = table.require(&col(anames[i]), awhat)?;
    }
    let sc = [table.column(&col("sx")), table.column(&col("sy")), table.column(&col("sz"))];
    let satt = table.column(&col("s_att"));
    let to_rad = match fmt.angle_unit {
        AngleUnit::Deg => std::f64::consts::PI / 180.0,
        AngleUnit::Rad => 1.0,
    };

    let mut records = Vec::with_capacity(table.rows.len());
    let mut seen: HashMap<String, u64> = HashMap::new();
    let mut frame = None;
    let mut raw_angles: Vec<[f64; 3]> = Vec::new();
    for (line, f) in &table.rows {
        let line = *line;
        let image = table.name(line, f, ci)?;
        if let Some(first) = seen.insert(image.clone(), line) {
            return Err(table.field_error(
                line,
                ci,
                format!("image `{image}` already has a POS record on line {first}"),
            ));
        }
        let mut p = [0.0; 3];
        let mut a = [0.0; 3];
        for i in 0..3 {
            p[i] = table.number(line, f, pc[i])?;
            a[i] = table.number(line, f, ac[i])?;
        }
        let position_m = match fmt.position {
            PositionKind::Xyz => Vec3::new(p[0], p[1], p[2]),
            PositionKind::LatLonH => {
                if !(-90.0..=90.0).contains(&p[0]) {
                    return Err(table.field_error(
                        line,
                        pc[0],
                        format!("latitude must be within ±90°, found {}", p[0]),
                    ));
                }
                if !(-180.0..=360.0).contains(&p[1]) {
                    return Err(table.field_error(
                        line,
                        pc[1],
                        format!("longitude must be within ±180°, found {}", p[1]),
                    ));
                }
                let fr = *frame.get_or_insert(EnuFrame { origin_lat_deg: p[0], origin_lon_deg: p[1], origin_h_m: 0.0 });
                fr.enu_from_geodetic(p[0], p[1], p[2])
            }
        };
        raw_angles.push(a);
        let body_to_ground = match fmt.attitude {
            AttitudeKind::OmegaPhiKappa => rotation_opk(&Vec3::new(a[0] * to_rad, a[1] * to_rad, a[2] * to_rad)),
            AttitudeKind::RollPitchHeading => rotation_rph(a[0] * to_rad, a[1] * to_rad, a[2] * to_rad),
        };
        let mut sig = [None; 3];
        for i in 0..3 {
            sig[i] = table.sigma(line, f, sc[i])?;
        }
        let sigma_position_m = match sig {
            [Some(a), Some(b), Some(c)] => Some(Vec3::new(a, b, c)),
            [None, None, None] => None,
            _ => {
                return Err(InputError::Line {
                    file: table.file.clone(),
                    line,
                    message: "give all three of sx, sy, sz or none".into(),
                })
            }
        };
        let sigma_attitude_arcsec = table.sigma(line, f, satt)?;
        records.push(PosRecord { image, line, position_m, body_to_ground, sigma_position_m, sigma_attitude_arcsec });
    }
    if records.is_empty() {
        return Err(InputError::file(&table.file, "no POS records"));
    }
    let mut warnings = Vec::new();
    if fmt.angle_unit == AngleUnit::Deg && records.len() >= 3 {
        // Headings of a block vary over tens of degrees; all within ±π with a spread looks
        // like radians written into a degree column.
        for (i, name) in anames.iter().enumerate() {
            let vals: Vec<f64> = raw_angles.iter().map(|a| a[i]).collect();
            let max_abs = vals.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let spread = vals.iter().cloned().fold(f64::MIN, f64::max) - vals.iter().cloned().fold(f64::MAX, f64::min);
            if *name != "omega"
                && *name != "roll"
                && *name != "phi"
                && *name != "pitch"
                && max_abs <= std::f64::consts::PI
                && spread > 1.0
            {
                warnings.push(format!(
                    "{}: column `{}` is declared in degrees but every value lies within ±π with a spread of {:.2}: are these radians? (set pos_format.angle_unit = \"rad\")",
                    table.file.display(),
                    col(name),
                    spread
                ));
            }
        }
    }
    Ok(PosFile { records, frame, warnings })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::opk_from_rotation;

    fn parse(text: &str, fmt: &PosFormat) -> Result<PosFile, InputError> {
        parse_pos(&Table::parse(Path::new("pos.csv"), text.as_bytes()).unwrap(), fmt)
    }

    #[test]
    fn reads_xyz_opk_in_degrees() {
        let p = parse("image,x,y,z,omega,phi,kappa\nimg1,100,200,550,1,2,181\n", &PosFormat::default()).unwrap();
        let r = &p.records[0];
        assert_eq!(r.image, "img1");
        assert_eq!(r.position_m, Vec3::new(100.0, 200.0, 550.0));
        let opk = opk_from_rotation(&r.body_to_ground);
        assert!((opk[0].to_degrees() - 1.0).abs() < 1e-9);
        assert!((opk[2].to_degrees() + 179.0).abs() < 1e-9, "181° wraps to −179°");
        assert!(p.frame.is_none());
    }

    #[test]
    fn reads_renamed_columns_sigmas_and_rph() {
        let mut fmt = PosFormat { attitude: AttitudeKind::RollPitchHeading, ..Default::default() };
        fmt.columns.insert("image".into(), "photo".into());
        let p = parse("photo,x,y,z,roll,pitch,heading,sx,sy,sz,s_att\na,0,0,0,0,0,90,0.1,0.1,0.2,10\n", &fmt).unwrap();
        let r = &p.records[0];
        assert_eq!(r.sigma_position_m, Some(Vec3::new(0.1, 0.1, 0.2)));
        assert_eq!(r.sigma_attitude_arcsec, Some(10.0));
        assert!((r.body_to_ground * Vec3::x() - Vec3::x()).norm() < 1e-12, "heading 90 = east");
    }

    #[test]
    fn geodetic_positions_go_to_enu_at_first_record() {
        let fmt = PosFormat { position: PositionKind::LatLonH, ..Default::default() };
        let p = parse("image,lat,lon,h,omega,phi,kappa\na,50.0,8.0,300,0,0,0\nb,50.001,8.0,300,0,0,0\n", &fmt).unwrap();
        assert_eq!(p.frame.unwrap().origin_lat_deg, 50.0);
        assert!((p.records[0].position_m - Vec3::new(0.0, 0.0, 300.0)).norm() < 1e-6);
        assert!((p.records[1].position_m[1] - 111.2).abs() < 0.5);
    }

    #[test]
    fn malformed_input_names_file_line_and_column() {
        let fmt = PosFormat::default();
        let e = parse("image,x,y,z,omega,phi,kappa\na,1,2,three,0,0,0\n", &fmt).err().unwrap();
        assert_eq!(e.to_string(), "pos.csv:2: column `z`: expected a number, found `three`");
        let e = parse("image,x,y,omega,phi,kappa\na,1,2,0,0,0\n", &fmt).err().unwrap();
        assert!(e.to_string().starts_with("pos.csv: missing column `z`"), "{e}");
        let e = parse("image,x,y,z,omega,phi,kappa\na,1,2,3,0,0,0\na,1,2,3,0,0,0\n", &fmt).err().unwrap();
        assert_eq!(e.to_string(), "pos.csv:3: column `image`: image `a` already has a POS record on line 2");
        let e = parse("image,x,y,z,omega,phi,kappa,sx\na,1,2,3,0,0,0,-1\n", &fmt).err().unwrap();
        assert!(e.to_string().contains("column `sx`: a standard deviation must be > 0"), "{e}");
        let e = parse("image,x,y,z,omega,phi,kappa\n", &fmt).err().unwrap();
        assert_eq!(e.to_string(), "pos.csv: no POS records");
        let fmt = PosFormat { position: PositionKind::LatLonH, ..Default::default() };
        let e = parse("image,lat,lon,h,omega,phi,kappa\na,95,8,3,0,0,0\n", &fmt).err().unwrap();
        assert!(e.to_string().contains("column `lat`: latitude"), "{e}");
    }

    #[test]
    fn warns_about_radians_in_a_degree_column() {
        let p = parse(
            "image,x,y,z,omega,phi,kappa\na,0,0,0,0,0,0.1\nb,0,0,0,0,0,3.1\nc,0,0,0,0,0,-3.0\n",
            &PosFormat::default(),
        )
        .unwrap();
        assert_eq!(p.warnings.len(), 1);
        assert!(p.warnings[0].contains("`kappa`"), "{:?}", p.warnings);
    }
}
