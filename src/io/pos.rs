//! POS CSV: one record per exposure with the GNSS/INS position and attitude.
//!
//! Columns by (configurable) name: `image`; position `x,y,z` (m: local, or easting, northing,
//! ellipsoidal height of the projected `[crs] pos`) or `lat,lon,h` (degrees, ellipsoidal m;
//! WGS84 unless `[crs] pos` names another geographic CRS); attitude `omega,phi,kappa`
//! (R_b = R(ω,φ,κ)) or `roll,pitch,heading` (a NED body in ENU); optional per-record σ:
//! `sx,sy,sz` (m), `s_att` (arcsec, about each body axis) or the σ of each angle
//! (`s_omega,s_phi,s_kappa` or `s_roll,s_pitch,s_heading`, arcsec).
//!
//! Geodetic or projected positions go to the block's topocentric ENU frame
//! ([`crate::crs::block_frame`]). Their attitudes refer to the local level at each exposure (or,
//! for ω,φ,κ with a projected CRS, to the map grid there) and are turned into that frame one
//! by one (`pos_format.attitude_frame`).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{InputError, Table};
use crate::crs::Crs;
use crate::geometry::{opk_angle_axes_body, rotation_opk, rotation_rph, rph_angle_axes_body, EnuFrame, Mat3, Vec3};
use crate::warnings::{Warning, WarningKind};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionKind {
    /// Local `x,y,z`, or easting, northing, height of the projected `[crs] pos` (m).
    Xyz,
    /// Geodetic `lat,lon,h` (degrees, ellipsoidal metres; WGS84 unless `[crs] pos` says).
    LatLonH,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttitudeKind {
    OmegaPhiKappa,
    RollPitchHeading,
}

/// The frame the POS angles refer to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum AttitudeFrame {
    /// `local_level` for geodetic or projected positions, except ω,φ,κ with a projected CRS
    /// (`grid`); `ground` for local positions.
    #[default]
    Auto,
    /// The local level (ENU; NED for roll, pitch, heading) at each exposure: what an INS gives.
    LocalLevel,
    /// The map grid at each exposure (x east, y grid north, z up): ω,φ,κ exported by mapping
    /// software in a projected CRS.
    Grid,
    /// The block's ground frame itself (local positions; for geodetic ones, the frame the
    /// block is adjusted in).
    Ground,
}

impl AttitudeFrame {
    pub fn is_auto(&self) -> bool {
        *self == AttitudeFrame::Auto
    }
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
    /// Which frame the angles refer to (default `auto`; written only when set).
    #[serde(skip_serializing_if = "AttitudeFrame::is_auto")]
    pub attitude_frame: AttitudeFrame,
    /// Renames: canonical column name → the file's column name.
    pub columns: BTreeMap<String, String>,
}

impl Default for PosFormat {
    fn default() -> Self {
        Self {
            position: PositionKind::Xyz,
            attitude: AttitudeKind::OmegaPhiKappa,
            angle_unit: AngleUnit::Deg,
            attitude_frame: AttitudeFrame::Auto,
            columns: BTreeMap::new(),
        }
    }
}

/// Canonical POS column names (keys allowed in `[pos_format.columns]`).
pub const POS_COLUMNS: [&str; 42] = [
    "image",
    "camera",
    "event",
    "time",
    "strip",
    "x",
    "y",
    "z",
    "lat",
    "lon",
    "h",
    "omega",
    "phi",
    "kappa",
    "roll",
    "pitch",
    "heading",
    "s_att",
    "s_omega",
    "s_phi",
    "s_kappa",
    "s_roll",
    "s_pitch",
    "s_heading",
    "r_x_omega",
    "r_x_phi",
    "r_x_kappa",
    "r_x_roll",
    "r_x_pitch",
    "r_x_heading",
    "r_y_omega",
    "r_y_phi",
    "r_y_kappa",
    "r_y_roll",
    "r_y_pitch",
    "r_y_heading",
    "r_z_omega",
    "r_z_phi",
    "r_z_kappa",
    "r_z_roll",
    "r_z_pitch",
    "r_z_heading",
];

fn identity() -> Mat3 {
    Mat3::identity()
}
fn is_identity(m: &Mat3) -> bool {
    *m == Mat3::identity()
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PosRecord {
    pub image: String,
    pub line: u64,
    /// Position of the POS reference point in the ground frame (m).
    pub position_m: Vec3,
    /// `R_b^G`: body (IMU) frame to ground frame.
    pub body_to_ground: Mat3,
    /// σ of the position (m) along the axes of the frame the record was given in (the local
    /// level or grid at the exposure; [`PosRecord::sigma_frame_to_ground`] turns them).
    pub sigma_position_m: Option<Vec3>,
    /// σ of a rotation about each body axis (arcsec), `s_att`.
    pub sigma_attitude_arcsec: Option<f64>,
    /// σ of each of the record's three angles (arcsec), in the order of its attitude kind.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_angles_arcsec: Option<[f64; 3]>,
    /// Body-frame axes of the record's three angles: per-angle σ become the covariance of the
    /// body rotation `J·diag(σ²)·Jᵀ` ([`crate::geometry::opk_angle_axes_body`]).
    #[serde(default = "identity", skip_serializing_if = "is_identity")]
    pub angle_axes_body: Mat3,
    /// Rotation from the frame the record's σ refer to into the ground frame.
    #[serde(default = "identity", skip_serializing_if = "is_identity")]
    pub sigma_frame_to_ground: Mat3,
    /// Column `camera`: the `[[camera]]` of a rig that took this frame (none: the only one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    /// Column `event`: frames of one exposure event of a rig (all cameras triggered at once)
    /// share it, and with it one body pose; none: the frame is an exposure of its own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub event: Option<String>,
    /// Column `time`: the event's time (s, any origin); the GNSS drift and event-offset models
    /// need it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_s: Option<f64>,
    /// Column `strip`: the flight line of the record (else found from headings and time gaps).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strip: Option<String>,
    /// Columns `r_<x|y|z>_<angle>`: correlation of each position σ axis (`sx, sy, sz`) with
    /// each of the three angles' σ; with them the record's covariance is the full 6×6.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pos_att_correlation: Option<[[f64; 3]; 3]>,
}

impl PosRecord {
    /// A record given in the ground frame itself, σ isotropic or absent.
    pub fn in_ground_frame(image: String, line: u64, position_m: Vec3, body_to_ground: Mat3) -> PosRecord {
        PosRecord {
            image,
            line,
            position_m,
            body_to_ground,
            sigma_position_m: None,
            sigma_attitude_arcsec: None,
            sigma_angles_arcsec: None,
            angle_axes_body: Mat3::identity(),
            sigma_frame_to_ground: Mat3::identity(),
            camera: None,
            event: None,
            time_s: None,
            strip: None,
            pos_att_correlation: None,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PosFile {
    pub records: Vec<PosRecord>,
    /// Set when positions were geodetic or projected: the block's ENU frame they went to.
    pub frame: Option<EnuFrame>,
    /// The frame the angles were taken to refer to (`ground` for local positions).
    #[serde(default = "ground_frame")]
    pub attitude_frame: AttitudeFrame,
    /// Plausibility warnings (values that look wrong but are not errors).
    pub warnings: Vec<Warning>,
}

impl PosFile {
    pub fn index(&self) -> HashMap<&str, usize> {
        self.records.iter().enumerate().map(|(i, r)| (r.image.as_str(), i)).collect()
    }
}

fn ground_frame() -> AttitudeFrame {
    AttitudeFrame::Ground
}

/// Reads a POS file; `crs`: the `[crs] pos` CRS, if any.
pub fn read_pos(file: &Path, fmt: &PosFormat, crs: Option<&Crs>) -> Result<PosFile, InputError> {
    let table = Table::read(file)?;
    parse_pos(&table, fmt, crs)
}

/// One POS row as given.
struct Row {
    image: String,
    line: u64,
    position: [f64; 3],
    /// Radians.
    angles: [f64; 3],
    sigma_position_m: Option<Vec3>,
    sigma_attitude_arcsec: Option<f64>,
    sigma_angles_arcsec: Option<[f64; 3]>,
    camera: Option<String>,
    event: Option<String>,
    time_s: Option<f64>,
    strip: Option<String>,
    pos_att_correlation: Option<[[f64; 3]; 3]>,
}

pub fn parse_pos(table: &Table, fmt: &PosFormat, crs: Option<&Crs>) -> Result<PosFile, InputError> {
    let col = |canon: &str| fmt.columns.get(canon).map(String::as_str).unwrap_or(canon).to_string();
    let ci = table.require(&col("image"), "image name")?;
    let (pnames, pwhat) = match fmt.position {
        PositionKind::Xyz => (["x", "y", "z"], "position in metres (pos_format.position = \"xyz\")"),
        PositionKind::LatLonH => (["lat", "lon", "h"], "geodetic position (pos_format.position = \"lat_lon_h\")"),
    };
    let (anames, awhat, snames) = match fmt.attitude {
        AttitudeKind::OmegaPhiKappa => (
            ["omega", "phi", "kappa"],
            "attitude (pos_format.attitude = \"omega_phi_kappa\")",
            ["s_omega", "s_phi", "s_kappa"],
        ),
        AttitudeKind::RollPitchHeading => (
            ["roll", "pitch", "heading"],
            "attitude (pos_format.attitude = \"roll_pitch_heading\")",
            ["s_roll", "s_pitch", "s_heading"],
        ),
    };
    // The CRS the positions are in: none (local), WGS84 for lat/lon without [crs], or the
    // [crs] pos CRS, whose kind must fit the columns.
    let wgs84 = Crs::wgs84();
    let geo: Option<&Crs> = match (fmt.position, crs) {
        (PositionKind::Xyz, None) => None,
        (PositionKind::LatLonH, None) => Some(&wgs84),
        (PositionKind::LatLonH, Some(c)) if c.is_geographic() => Some(c),
        (PositionKind::Xyz, Some(c)) if !c.is_geographic() => Some(c),
        (PositionKind::LatLonH, Some(c)) => {
            return Err(InputError::file(
                &table.file,
                format!("[crs] pos = `{}` is a projected CRS: its positions are x (easting), y (northing), z; set pos_format.position = \"xyz\"", c.definition),
            ))
        }
        (PositionKind::Xyz, Some(c)) => {
            return Err(InputError::file(
                &table.file,
                format!("[crs] pos = `{}` is a geographic CRS: set pos_format.position = \"lat_lon_h\"", c.definition),
            ))
        }
    };
    let attitude_frame = match (fmt.attitude_frame, geo) {
        (AttitudeFrame::Auto, None) => AttitudeFrame::Ground,
        (AttitudeFrame::Auto, Some(c)) if !c.is_geographic() && fmt.attitude == AttitudeKind::OmegaPhiKappa => {
            AttitudeFrame::Grid
        }
        (AttitudeFrame::Auto, Some(_)) => AttitudeFrame::LocalLevel,
        (f @ (AttitudeFrame::LocalLevel | AttitudeFrame::Grid), None) => {
            return Err(InputError::file(
                &table.file,
                format!(
                    "pos_format.attitude_frame = \"{}\" needs geodetic positions (pos_format.position = \"lat_lon_h\") or a projected [crs] pos",
                    if f == AttitudeFrame::Grid { "grid" } else { "local_level" }
                ),
            ))
        }
        (f, Some(_)) => f,
        (f, None) => f,
    };
    let mut pc = [0; 3];
    let mut ac = [0; 3];
    for i in 0..3 {
        pc[i] = table.require(&col(pnames[i]), pwhat)?;
        ac[i] = table.require(&col(anames[i]), awhat)?;
    }
    let sc = [table.column(&col("sx")), table.column(&col("sy")), table.column(&col("sz"))];
    let satt = table.column(&col("s_att"));
    let sang = snames.map(|n| table.column(&col(n)));
    let (cam_col, event_col) = (table.column(&col("camera")), table.column(&col("event")));
    let (time_col, strip_col) = (table.column(&col("time")), table.column(&col("strip")));
    let corr_cols: [[Option<usize>; 3]; 3] =
        ["x", "y", "z"].map(|p| anames.map(|a| table.column(&col(&format!("r_{p}_{a}")))));
    let any_corr = corr_cols.iter().flatten().any(Option::is_some);
    let to_rad = match fmt.angle_unit {
        AngleUnit::Deg => std::f64::consts::PI / 180.0,
        AngleUnit::Rad => 1.0,
    };

    let mut rows = Vec::with_capacity(table.rows.len());
    let mut seen: HashMap<String, u64> = HashMap::new();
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
        let mut position = [0.0; 3];
        let mut angles = [0.0; 3];
        for i in 0..3 {
            position[i] = table.number(line, f, pc[i])?;
            angles[i] = table.number(line, f, ac[i])? * to_rad;
        }
        let all_or_none = |v: [Option<f64>; 3], names: &str| match v {
            [Some(a), Some(b), Some(c)] => Ok(Some([a, b, c])),
            [None, None, None] => Ok(None),
            _ => Err(InputError::Line {
                file: table.file.clone(),
                line,
                message: format!("give all three of {names} or none"),
            }),
        };
        let mut sig = [None; 3];
        let mut sa = [None; 3];
        for i in 0..3 {
            sig[i] = table.sigma(line, f, sc[i])?;
            sa[i] = table.sigma(line, f, sang[i])?;
        }
        let sigma_position_m = all_or_none(sig, "sx, sy, sz")?.map(Vec3::from);
        let sigma_angles_arcsec = all_or_none(sa, &snames.join(", "))?;
        let sigma_attitude_arcsec = table.sigma(line, f, satt)?;
        if sigma_angles_arcsec.is_some() && sigma_attitude_arcsec.is_some() {
            return Err(InputError::Line {
                file: table.file.clone(),
                line,
                message: format!("give either s_att or {}, not both", snames.join(", ")),
            });
        }
        let camera = cam_col.map(|c| table.name(line, f, c)).transpose()?;
        let event = event_col.map(|c| table.name(line, f, c)).transpose()?;
        let time_s = time_col.map(|c| table.number(line, f, c)).transpose()?;
        let strip = strip_col.map(|c| table.name(line, f, c)).transpose()?;
        let mut pos_att_correlation = None;
        if any_corr {
            let mut rho = [[0.0; 3]; 3];
            for (i, row) in corr_cols.iter().enumerate() {
                for (j, c) in row.iter().enumerate() {
                    let v = table.optional_number(line, f, *c)?.unwrap_or(0.0);
                    if v.abs() >= 1.0 {
                        let c = c.expect("a value read from a column");
                        return Err(table.field_error(
                            line,
                            c,
                            format!("a correlation must lie in (−1, 1), found {v}"),
                        ));
                    }
                    rho[i][j] = v;
                }
            }
            if rho.iter().flatten().any(|v| *v != 0.0) {
                if sigma_position_m.is_none() || sigma_angles_arcsec.is_none() {
                    return Err(InputError::Line {
                        file: table.file.clone(),
                        line,
                        message: format!(
                            "position–attitude correlations (r_…) need the record's sx, sy, sz and {}",
                            snames.join(", ")
                        ),
                    });
                }
                pos_att_correlation = Some(rho);
            }
        }
        rows.push(Row {
            image,
            line,
            position,
            angles,
            sigma_position_m,
            sigma_attitude_arcsec,
            sigma_angles_arcsec,
            camera,
            event,
            time_s,
            strip,
            pos_att_correlation,
        });
    }
    if rows.is_empty() {
        return Err(InputError::file(&table.file, "no POS records"));
    }
    // WGS84 latitude, longitude and ellipsoidal height of each record, then the block frame at
    // their median.
    let geodetic: Vec<(f64, f64, f64)> = match geo {
        None => Vec::new(),
        Some(c) => rows
            .iter()
            .map(|r| {
                c.to_wgs84_3d(r.position[0], r.position[1], r.position[2])
                    .map_err(|e| table.field_error(r.line, pc[0], e))
            })
            .collect::<Result<_, _>>()?,
    };
    let lat_lon: Vec<(f64, f64)> = geodetic.iter().map(|g| (g.0, g.1)).collect();
    let frame = crate::crs::block_frame(&lat_lon);
    let mut records = Vec::with_capacity(rows.len());
    for (i, r) in rows.iter().enumerate() {
        let a = r.angles;
        let (native, angle_axes_body) = match fmt.attitude {
            AttitudeKind::OmegaPhiKappa => {
                let v = Vec3::new(a[0], a[1], a[2]);
                (rotation_opk(&v), opk_angle_axes_body(&v))
            }
            AttitudeKind::RollPitchHeading => (rotation_rph(a[0], a[1], a[2]), rph_angle_axes_body(a[0], a[1])),
        };
        let (position_m, to_ground) = match (frame, geo) {
            (Some(fr), Some(c)) => {
                let (lat, lon) = lat_lon[i];
                let local_level = fr.rotation_from_enu_at(lat, lon);
                let to_ground = match attitude_frame {
                    AttitudeFrame::Ground | AttitudeFrame::Auto => Mat3::identity(),
                    AttitudeFrame::LocalLevel => local_level,
                    AttitudeFrame::Grid => {
                        local_level
                            * c.local_level_from_grid(lat, lon).map_err(|e| table.field_error(r.line, pc[0], e))?
                    }
                };
                (fr.enu_from_geodetic(lat, lon, geodetic[i].2), to_ground)
            }
            _ => (Vec3::from(r.position), Mat3::identity()),
        };
        records.push(PosRecord {
            image: r.image.clone(),
            line: r.line,
            position_m,
            body_to_ground: to_ground * native,
            sigma_position_m: r.sigma_position_m,
            sigma_attitude_arcsec: r.sigma_attitude_arcsec,
            sigma_angles_arcsec: r.sigma_angles_arcsec,
            angle_axes_body,
            sigma_frame_to_ground: to_ground,
            camera: r.camera.clone(),
            event: r.event.clone(),
            time_s: r.time_s,
            strip: r.strip.clone(),
            pos_att_correlation: r.pos_att_correlation,
        });
    }
    let mut warnings = Vec::new();
    if fmt.angle_unit == AngleUnit::Deg && rows.len() >= 3 {
        // Headings of a block vary over tens of degrees; all within ±π with a spread looks
        // like radians written into a degree column.
        for (i, name) in anames.iter().enumerate() {
            let vals: Vec<f64> = rows.iter().map(|r| r.angles[i] / to_rad).collect();
            let max_abs = vals.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let spread = vals.iter().cloned().fold(f64::MIN, f64::max) - vals.iter().cloned().fold(f64::MAX, f64::min);
            if *name != "omega"
                && *name != "roll"
                && *name != "phi"
                && *name != "pitch"
                && max_abs <= std::f64::consts::PI
                && spread > 1.0
            {
                warnings.push(Warning::new(WarningKind::PosValue, format!(
                    "{}: column `{}` is declared in degrees but every value lies within ±π with a spread of {:.2}: are these radians? (set pos_format.angle_unit = \"rad\")",
                    table.file.display(),
                    col(name),
                    spread
                )));
            }
        }
    }
    Ok(PosFile { records, frame, attitude_frame, warnings })
}

/// Plausible median height of a frame-camera block above the terrain (m): from a low drone
/// flight to a high photogrammetric one.
pub const PLAUSIBLE_FLYING_HEIGHT_M: [f64; 2] = [5.0, 3000.0];

/// POS heights that do not fit the block. With a terrain height (given, from the metadata, else
/// the mean of the control points): records at or below it, or far from the typical flying
/// height (a wrong height datum or a unit mix-up in one record). Always: a median height above
/// the terrain (above 0 when nothing is known) outside [`PLAUSIBLE_FLYING_HEIGHT_M`] (heights in
/// feet, a geoid/ellipsoid or local datum mix-up, a wrong terrain height).
pub fn height_plausibility(
    pos: &PosFile,
    control: &[crate::io::control::ControlPoint],
    terrain_m: Option<(f64, &str)>,
) -> Vec<Warning> {
    let known = terrain_m.or_else(|| {
        (!control.is_empty()).then(|| {
            (
                control.iter().map(|c| c.position_m[2]).sum::<f64>() / control.len() as f64,
                "the mean of the control points",
            )
        })
    });
    let (terrain, what) = known.unwrap_or((0.0, "0: no terrain height known"));
    let mut h: Vec<f64> = pos.records.iter().map(|r| r.position_m[2] - terrain).collect();
    let Some(median) = crate::stats::upper_median(&mut h) else { return Vec::new() };
    let mut out = Vec::new();
    let [lo, hi] = PLAUSIBLE_FLYING_HEIGHT_M;
    if !(lo..=hi).contains(&median) {
        out.push(Warning::new(WarningKind::Heights, format!(
            "the POS records' median height above the assumed terrain ({terrain:.1} m, {what}) is {median:.1} m, implausible for a frame-camera block ({lo:.0} m – {hi:.0} m): heights in feet, a mixed-up height datum, or a wrong terrain height? (set [frames] terrain_height_m)"
        )));
    }
    if known.is_none() {
        return out;
    }
    for r in &pos.records {
        let hr = r.position_m[2] - terrain;
        if hr <= 0.0 || (median > 0.0 && (hr < 0.3 * median || hr > 3.0 * median)) {
            out.push(Warning::new(WarningKind::Heights, format!(
                "POS record `{}` (line {}): height {:.1} m above the mean terrain ({terrain:.1} m) while the block's median is {median:.1} m",
                r.image, r.line, hr
            )));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::opk_from_rotation;

    fn parse(text: &str, fmt: &PosFormat) -> Result<PosFile, InputError> {
        parse_pos(&Table::parse(Path::new("pos.csv"), text.as_bytes()).unwrap(), fmt, None)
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
    fn position_attitude_correlations_give_a_full_covariance_or_a_clear_error() {
        let fmt = PosFormat { attitude: AttitudeKind::RollPitchHeading, ..Default::default() };
        let head = "image,x,y,z,roll,pitch,heading,sx,sy,sz,s_roll,s_pitch,s_heading,r_x_pitch,r_y_roll";
        let p = parse(&format!("{head}\na,0,0,500,1,2,90,0.05,0.05,0.1,10,10,30,0.6,-0.4\n"), &fmt).unwrap();
        let rho = p.records[0].pos_att_correlation.unwrap();
        assert_eq!(rho[0][1], 0.6);
        assert_eq!(rho[1][0], -0.4);
        assert_eq!(rho[2], [0.0; 3]);
        // Into the block: C = R_p·(ρ ∘ σ_p σ_aᵀ)·Jᵀ, positive definite, the 6×6 checked.
        let sig = crate::block::DefaultSigmas { image_px: 0.5, pos_position_m: 0.1, pos_attitude_arcsec: 10.0.into() };
        let cam = crate::geometry::Camera::pinhole(100, 100, 0.01, 10.0);
        let (b, _) = crate::block::Block::assemble(cam.clone(), &p, &[], &[], sig).unwrap();
        let c = b.images[0].pos_att_cov.unwrap();
        let r = &p.records[0];
        let native = Mat3::from_fn(|i, j| {
            rho[i][j] * [0.05, 0.05, 0.1][i] * [10.0, 10.0, 30.0][j] / crate::geometry::ARCSEC_PER_RAD
        });
        assert!((c - r.sigma_frame_to_ground * native * r.angle_axes_body.transpose()).norm() < 1e-15);
        // |ρ| ≥ 1, correlations without per-axis σ, and a covariance that is not positive
        // definite are errors naming the record.
        let e = parse(&format!("{head}\na,0,0,500,1,2,90,0.05,0.05,0.1,10,10,30,1.2,0\n"), &fmt).unwrap_err();
        assert!(e.to_string().contains("r_x_pitch") && e.to_string().contains("(−1, 1)"), "{e}");
        let e = parse("image,x,y,z,roll,pitch,heading,r_x_roll\na,0,0,0,0,0,0,0.3\n", &fmt).unwrap_err();
        assert!(e.to_string().contains("need the record's sx, sy, sz"), "{e}");
        let bad = "image,x,y,z,roll,pitch,heading,sx,sy,sz,s_roll,s_pitch,s_heading,r_x_roll,r_y_roll,r_z_roll";
        let p = parse(&format!("{bad}\na,0,0,500,0,0,0,0.1,0.1,0.1,10,10,10,0.9,0.9,0.9\n"), &fmt).unwrap();
        let e = crate::block::Block::assemble(cam, &p, &[], &[], sig).unwrap_err();
        assert!(e.to_string().contains("6×6") && e.to_string().contains("`a`"), "{e}");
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
    fn geodetic_positions_go_to_enu_at_the_block_centre() {
        let fmt = PosFormat { position: PositionKind::LatLonH, ..Default::default() };
        let p = parse(
            "image,lat,lon,h,omega,phi,kappa\ntakeoff,50.09,8.0,0,0,0,0\na,50.0,8.0,300,0,0,0\nb,50.001,8.0,300,0,0,0\n",
            &fmt,
        )
        .unwrap();
        // The median, not the far first record (the take-off 10 km away).
        assert_eq!(p.frame.unwrap().origin_lat_deg, 50.001);
        assert!((p.records[2].position_m - Vec3::new(0.0, 0.0, 300.0)).norm() < 1e-6);
        assert!((p.records[1].position_m[1] + 111.2).abs() < 0.5);
        assert_eq!(p.attitude_frame, AttitudeFrame::LocalLevel);
    }

    #[test]
    fn local_level_attitudes_turn_with_the_exposure() {
        // Two level frames heading north, 0.14° of longitude apart (10 km) at 50°: in the block
        // frame their headings differ by the meridian convergence Δλ·sin φ (≈ 386″) and their
        // verticals by the arc between them (≈ 324″).
        let fmt = PosFormat {
            position: PositionKind::LatLonH,
            attitude: AttitudeKind::RollPitchHeading,
            ..Default::default()
        };
        let p = parse("image,lat,lon,h,roll,pitch,heading\na,50,8.0,300,0,0,0\nb,50,8.14,300,0,0,0\n", &fmt).unwrap();
        let rel = p.records[0].body_to_ground.transpose() * p.records[1].body_to_ground;
        let rel_in_ground = p.records[0].body_to_ground * crate::geometry::log_so3(&rel);
        let arcsec = |v: f64| v * crate::geometry::ARCSEC_PER_RAD;
        let convergence = 0.14f64.to_radians() * 50f64.to_radians().sin();
        assert!((arcsec(rel_in_ground[2]) - arcsec(convergence)).abs() < 1.0, "{rel_in_ground:?}");
        let arc = 10_000.0 / 6_383_000.0;
        assert!((arcsec(rel_in_ground[1]).abs() - arcsec(arc)).abs() < 5.0, "{rel_in_ground:?}");
        // Taken as angles in the block frame (the handling before local levels): no turn at all.
        let old = PosFormat { attitude_frame: AttitudeFrame::Ground, ..fmt.clone() };
        let p = parse("image,lat,lon,h,roll,pitch,heading\na,50,8.0,300,0,0,0\nb,50,8.14,300,0,0,0\n", &old).unwrap();
        assert!((p.records[0].body_to_ground - p.records[1].body_to_ground).norm() < 1e-15);
    }

    #[test]
    fn per_angle_sigmas_and_frame_mismatches() {
        let fmt = PosFormat { attitude: AttitudeKind::RollPitchHeading, ..Default::default() };
        let p =
            parse("image,x,y,z,roll,pitch,heading,s_roll,s_pitch,s_heading\na,0,0,0,0,10,30,5,5,20\n", &fmt).unwrap();
        let r = &p.records[0];
        assert_eq!(r.sigma_angles_arcsec, Some([5.0, 5.0, 20.0]));
        assert!((r.angle_axes_body - rph_angle_axes_body(0.0, 10f64.to_radians())).norm() < 1e-15);
        let e = parse("image,x,y,z,roll,pitch,heading,s_roll,s_pitch\na,0,0,0,0,0,0,5,5\n", &fmt).err().unwrap();
        assert!(e.to_string().contains("pos.csv:2: give all three of s_roll, s_pitch, s_heading"), "{e}");
        let e = parse("image,x,y,z,roll,pitch,heading,s_att,s_roll,s_pitch,s_heading\na,0,0,0,0,0,0,5,5,5,5\n", &fmt)
            .err()
            .unwrap();
        assert!(e.to_string().contains("either s_att or"), "{e}");
        let ll = PosFormat { attitude_frame: AttitudeFrame::LocalLevel, ..Default::default() };
        let e = parse("image,x,y,z,omega,phi,kappa\na,0,0,0,0,0,0\n", &ll).err().unwrap();
        assert!(e.to_string().contains("attitude_frame = \"local_level\" needs geodetic positions"), "{e}");
        let wgs = Crs::wgs84();
        let t = Table::parse(Path::new("pos.csv"), b"image,x,y,z,omega,phi,kappa\na,0,0,0,0,0,0\n").unwrap();
        let e = parse_pos(&t, &PosFormat::default(), Some(&wgs)).err().unwrap();
        assert!(e.to_string().contains("is a geographic CRS: set pos_format.position = \"lat_lon_h\""), "{e}");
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
        assert!(p.warnings[0].message.contains("`kappa`"), "{:?}", p.warnings);
        assert_eq!(p.warnings[0].kind, WarningKind::PosValue);
    }
}

#[cfg(test)]
mod height_tests {
    use super::*;
    use crate::geometry::{Mat3, Vec3};
    use crate::io::control::ControlPoint;
    use crate::warnings::WarningKind;

    fn pos(heights: &[f64]) -> PosFile {
        PosFile {
            records: heights
                .iter()
                .enumerate()
                .map(|(i, h)| {
                    PosRecord::in_ground_frame(
                        format!("f{i}"),
                        i as u64 + 2,
                        Vec3::new(i as f64 * 50.0, 0.0, *h),
                        Mat3::identity(),
                    )
                })
                .collect(),
            frame: None,
            attitude_frame: crate::io::pos::AttitudeFrame::Ground,
            warnings: Vec::new(),
        }
    }

    #[test]
    fn height_plausibility_with_and_without_a_terrain_height() {
        // Terrain known: one record far below the others is named; the block itself is fine.
        let w = height_plausibility(&pos(&[600.0, 610.0, 605.0, 150.0]), &[], Some((100.0, "frames.terrain_height_m")));
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].message.contains("`f3`") && w[0].message.contains("line 5"), "{w:?}");
        assert_eq!(w[0].kind, WarningKind::Heights);
        // Nothing known: heights above 0 are judged as a whole only.
        assert!(height_plausibility(&pos(&[550.0, 560.0, 120.0]), &[], None).is_empty());
        // Feet written as metres over a 1 km high plateau: 9000 m above 0.
        let w = height_plausibility(&pos(&[9000.0, 9010.0, 8990.0]), &[], None);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].message.contains("9000.0 m")
                && w[0].message.contains("no terrain height known")
                && w[0].message.contains("3000 m"),
            "{w:?}"
        );
        // A drone block whose heights are ellipsoidal while the terrain came as AMSL heights
        // 48 m higher: 2 m above the assumed terrain.
        let w =
            height_plausibility(&pos(&[150.0, 151.0, 149.0]), &[], Some((148.0, "the frames' heights above take-off")));
        assert!(
            w.iter().any(|w| w.message.contains("median height")
                && w.message.contains("2.0 m")
                && w.message.contains("take-off")),
            "{w:?}"
        );
        // The mean of the control points stands in for the terrain.
        let ctl = ControlPoint {
            name: "g".into(),
            line: 2,
            position_m: Vec3::new(0.0, 0.0, 400.0),
            sigma_m: Vec3::repeat(0.05),
            role: crate::io::control::ControlRole::Full,
            sigma_axes: None,
        };
        let w = height_plausibility(&pos(&[401.0, 402.0, 403.0]), &[ctl], None);
        assert!(w.iter().any(|w| w.message.contains("control points") && w.message.contains("implausible")), "{w:?}");
    }
}
