//! Control CSV: `point,x,y,z,sx,sy,sz,role` with role `full|horizontal|vertical|check`.
//! With a geographic `[crs] control` the coordinates are `lat,lon,h` (degrees, ellipsoidal m);
//! with a projected one `x,y,z` are easting, northing, ellipsoidal height. Either goes to the
//! block's ENU frame; σ stay along the local east, north, up (which turn from the block's axes
//! by 32″ per km from its centre).
//! A check point's coordinates never enter the adjustment; a vertical point constrains z only,
//! a horizontal one x and y. σ columns may be empty for components the role does not use.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{InputError, Table};
use crate::crs::Crs;
use crate::geometry::{EnuFrame, Vec3};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlRole {
    Full,
    Horizontal,
    Vertical,
    Check,
}

impl ControlRole {
    /// Which coordinates enter the adjustment as observations.
    pub fn constrained_axes(self) -> [bool; 3] {
        match self {
            ControlRole::Full => [true, true, true],
            ControlRole::Horizontal => [true, true, false],
            ControlRole::Vertical => [false, false, true],
            ControlRole::Check => [false, false, false],
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            ControlRole::Full => "full",
            ControlRole::Horizontal => "horizontal",
            ControlRole::Vertical => "vertical",
            ControlRole::Check => "check",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControlPoint {
    pub name: String,
    pub line: u64,
    pub position_m: Vec3,
    /// σ per axis (m); `NaN` for axes the role does not constrain and no σ was given
    /// (`null` in JSON).
    #[serde(with = "nan_as_null")]
    pub sigma_m: Vec3,
    pub role: ControlRole,
}

mod nan_as_null {
    use super::Vec3;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};
    pub fn serialize<S: Serializer>(v: &Vec3, s: S) -> Result<S::Ok, S::Error> {
        let a: [Option<f64>; 3] = [0, 1, 2].map(|i| (!v[i].is_nan()).then_some(v[i]));
        a.serialize(s)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec3, D::Error> {
        let a = <[Option<f64>; 3]>::deserialize(d)?;
        Ok(Vec3::new(a[0].unwrap_or(f64::NAN), a[1].unwrap_or(f64::NAN), a[2].unwrap_or(f64::NAN)))
    }
}

/// Where control coordinates go: `None` keeps them as given (the block's own frame).
pub type ControlCrs<'a> = Option<(&'a Crs, &'a EnuFrame)>;

pub fn read_control(file: &Path, crs: ControlCrs) -> Result<Vec<ControlPoint>, InputError> {
    parse_control(&Table::read(file)?, crs)
}

pub fn parse_control(t: &Table, crs: ControlCrs) -> Result<Vec<ControlPoint>, InputError> {
    let cp = t.require("point", "point name")?;
    let names = match crs {
        Some((c, _)) if c.is_geographic() => ["lat", "lon", "h"],
        _ => ["x", "y", "z"],
    };
    let what = match crs {
        Some((c, _)) if c.is_geographic() => format!("coordinate of [crs] control = `{}` (degrees, m)", c.definition),
        Some((c, _)) => format!("coordinate of [crs] control = `{}` (easting, northing, height in m)", c.definition),
        None => "coordinate (m)".to_string(),
    };
    let cx = [t.require(names[0], &what)?, t.require(names[1], &what)?, t.require(names[2], &what)?];
    let cs = [t.column("sx"), t.column("sy"), t.column("sz")];
    let cr = t.require("role", "full|horizontal|vertical|check")?;
    let mut out = Vec::with_capacity(t.rows.len());
    let mut seen: HashMap<String, u64> = HashMap::new();
    for (line, f) in &t.rows {
        let line = *line;
        let name = t.name(line, f, cp)?;
        if let Some(first) = seen.insert(name.clone(), line) {
            return Err(t.field_error(line, cp, format!("point `{name}` is already defined on line {first}")));
        }
        let role = match f[cr].to_ascii_lowercase().as_str() {
            "full" => ControlRole::Full,
            "horizontal" => ControlRole::Horizontal,
            "vertical" => ControlRole::Vertical,
            "check" => ControlRole::Check,
            other => {
                return Err(t.field_error(
                    line,
                    cr,
                    format!("expected one of full|horizontal|vertical|check, found `{other}`"),
                ))
            }
        };
        let mut p = Vec3::zeros();
        let mut s = Vec3::repeat(f64::NAN);
        let axes = role.constrained_axes();
        for i in 0..3 {
            p[i] = t.number(line, f, cx[i])?;
            match t.sigma(line, f, cs[i])? {
                Some(v) => s[i] = v,
                None if axes[i] => {
                    let column = ["sx", "sy", "sz"][i];
                    return Err(InputError::Line {
                        file: t.file.clone(),
                        line,
                        message: format!("column `{column}`: a {} control point needs a σ for this axis", role.name()),
                    });
                }
                None => {}
            }
        }
        if let Some((c, frame)) = crs {
            let (lat, lon, h) = c.to_wgs84_3d(p[0], p[1], p[2]).map_err(|e| t.field_error(line, cx[0], e))?;
            p = frame.enu_from_geodetic(lat, lon, h);
        }
        out.push(ControlPoint { name, line, position_m: p, sigma_m: s, role });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Vec<ControlPoint>, InputError> {
        parse_control(&Table::parse(Path::new("control.csv"), text.as_bytes()).unwrap(), None)
    }

    #[test]
    fn reads_roles_and_sigmas() {
        let c = parse(
            "point,x,y,z,sx,sy,sz,role\nv1,1,2,3,,,0.1,vertical\nc1,4,5,6,,,,check\nf,1,1,1,0.02,0.02,0.03,FULL\n",
        )
        .unwrap();
        assert_eq!(c[0].role, ControlRole::Vertical);
        assert_eq!(c[0].sigma_m[2], 0.1);
        assert!(c[0].sigma_m[0].is_nan());
        assert_eq!(c[1].role, ControlRole::Check);
        assert_eq!(c[2].role, ControlRole::Full);
        assert_eq!(ControlRole::Horizontal.constrained_axes(), [true, true, false]);
    }

    #[test]
    fn rejects_bad_rows_with_position() {
        let e = parse("point,x,y,z,sx,sy,sz,role\np,1,2,3,0.1,0.1,0.1,gcp\n").err().unwrap();
        assert_eq!(
            e.to_string(),
            "control.csv:2: column `role`: expected one of full|horizontal|vertical|check, found `gcp`"
        );
        let e = parse("point,x,y,z,sx,sy,sz,role\np,1,2,3,0.1,,0.1,full\n").err().unwrap();
        assert_eq!(e.to_string(), "control.csv:2: column `sy`: a full control point needs a σ for this axis");
        let e = parse("point,x,y,z,sx,sy,sz,role\np,1,2,3,,,,check\np,1,2,3,,,,check\n").err().unwrap();
        assert!(e.to_string().contains("already defined on line 2"));
        assert!(parse("point,x,y,sx,sy,sz,role\n").is_err());
    }

    #[test]
    fn geographic_control_goes_to_the_block_frame() {
        let frame = EnuFrame { origin_lat_deg: 46.5, origin_lon_deg: 6.6, origin_h_m: 0.0 };
        let wgs = Crs::wgs84();
        let t = Table::parse(
            Path::new("control.csv"),
            b"point,lat,lon,h,sx,sy,sz,role\ng,46.501,6.6,400,0.02,0.02,0.05,full\n",
        )
        .unwrap();
        let c = parse_control(&t, Some((&wgs, &frame))).unwrap();
        assert!((c[0].position_m - frame.enu_from_geodetic(46.501, 6.6, 400.0)).norm() < 1e-9);
        assert!((c[0].position_m[1] - 111.2).abs() < 0.5, "{:?}", c[0].position_m);
        // x,y,z columns under a geographic CRS are named as missing lat.
        let t = Table::parse(Path::new("control.csv"), b"point,x,y,z,sx,sy,sz,role\ng,1,2,3,,,,check\n").unwrap();
        let e = parse_control(&t, Some((&wgs, &frame))).err().unwrap();
        assert!(e.to_string().contains("missing column `lat`") && e.to_string().contains("EPSG:4979"), "{e}");
    }
}
