//! Control CSV: `point,x,y,z,sx,sy,sz,role` with role `full|horizontal|vertical|check`.
//! With a geographic `[crs] control` the coordinates are `lat,lon,h` (degrees, ellipsoidal m);
//! with a projected one `x,y,z` are easting, northing, ellipsoidal height. Either goes to the
//! block's ENU frame; σ stay along the point's own axes — the local east, north, up of a
//! geographic CRS, the grid's easting, northing and the local up of a projected one — which
//! turn from the block's axes by 32″ per km from its centre (and by the grid convergence):
//! [`ControlPoint::sigma_axes`] keeps that turn, and [`ControlPoint::whitening`] whitens the
//! coordinate observation along them.
//! A check point's coordinates never enter the adjustment; a vertical point constrains z only,
//! a horizontal one x and y. σ columns may be empty for components the role does not use.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{InputError, Table};
use crate::crs::Crs;
use crate::geometry::{EnuFrame, Mat3, Vec3};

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
    /// The axes `sigma_m` are along, in the block frame (columns: the point's first, second
    /// and third axis, `R_{block←point}`); `None`: the block's own axes (control given in it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_axes: Option<Mat3>,
}

/// One whitened row of a control point's coordinate observation.
#[derive(Clone, Copy, Debug, PartialEq)]
enum ControlRow {
    /// Along a block axis: `(X − X₀)[axis] / σ` (the arithmetic of the untilted case).
    Axis { axis: usize, sigma_m: f64 },
    /// Along a turned axis `u` (unit, block frame): `uᵀ(X − X₀) / σ`, stored as `u / σ`.
    Turned { row_per_m: Vec3 },
}

/// The whitening of a control point's constrained coordinates in the block frame: one row
/// per constrained axis of the point's own axes. For a full point `WᵀW = Σ⁻¹` with
/// `Σ = R diag(σ²) Rᵀ` the covariance turned into the block frame; a horizontal or vertical
/// point constrains only its own axes (a vertical point the local up, not the block's z).
#[derive(Clone, Debug, PartialEq)]
pub struct ControlWhitening {
    rows: [ControlRow; 3],
    dim: usize,
}

impl ControlPoint {
    /// The whitening of this point's coordinate observation (see [`ControlWhitening`]). Per
    /// block axis where that is exact: no turn, or a full point with one σ on all three axes
    /// (rotation invariant).
    pub fn whitening(&self) -> ControlWhitening {
        let axes = self.role.constrained_axes();
        let s = self.sigma_m;
        let untilted = match &self.sigma_axes {
            None => true,
            Some(r) => *r == Mat3::identity() || (self.role == ControlRole::Full && s[0] == s[1] && s[1] == s[2]),
        };
        let mut rows = [ControlRow::Axis { axis: 0, sigma_m: 1.0 }; 3];
        let mut dim = 0;
        for a in (0..3).filter(|&a| axes[a]) {
            rows[dim] = match (&self.sigma_axes, untilted) {
                (Some(r), false) => ControlRow::Turned { row_per_m: r.column(a) / s[a] },
                _ => ControlRow::Axis { axis: a, sigma_m: s[a] },
            };
            dim += 1;
        }
        ControlWhitening { rows, dim }
    }

    /// The covariance (m²) of a full point's coordinates in the block frame,
    /// `R diag(σ²) Rᵀ`; `None` for a partial or check point (no full covariance).
    pub fn covariance_block_m2(&self) -> Option<Mat3> {
        if self.role != ControlRole::Full {
            return None;
        }
        let d = Mat3::from_diagonal(&self.sigma_m.component_mul(&self.sigma_m));
        Some(match &self.sigma_axes {
            Some(r) => r * d * r.transpose(),
            None => d,
        })
    }
}

impl ControlWhitening {
    /// Number of constrained coordinates (residual rows).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Writes the whitened residual of `d_m = X − X₀` (block frame) to `r[..dim]` and, when
    /// asked, its Jacobian with respect to `X` (`dim × 3`, row-major).
    pub fn whiten(&self, d_m: &Vec3, r: &mut [f64], jac: Option<&mut [f64]>) {
        for (i, row) in self.rows[..self.dim].iter().enumerate() {
            r[i] = match row {
                ControlRow::Axis { axis, sigma_m } => d_m[*axis] / sigma_m,
                ControlRow::Turned { row_per_m } => row_per_m.dot(d_m),
            };
        }
        if let Some(jac) = jac {
            jac[..3 * self.dim].iter_mut().for_each(|v| *v = 0.0);
            for (i, row) in self.rows[..self.dim].iter().enumerate() {
                match row {
                    ControlRow::Axis { axis, sigma_m } => jac[i * 3 + axis] = 1.0 / sigma_m,
                    ControlRow::Turned { row_per_m } => jac[i * 3..i * 3 + 3].copy_from_slice(row_per_m.as_slice()),
                }
            }
        }
    }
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

/// `R_{block←point}` for a point at `lat, lon` given in `crs`: the local east, north, up there
/// (a geographic CRS), or the grid's easting, northing and the local up (a projected one),
/// turned into the block's axes.
pub fn sigma_axes_in_block(crs: &Crs, frame: &EnuFrame, lat_deg: f64, lon_deg: f64) -> Result<Mat3, String> {
    Ok(frame.rotation_from_enu_at(lat_deg, lon_deg) * crs.local_level_from_grid(lat_deg, lon_deg)?)
}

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
        let mut sigma_axes = None;
        if let Some((c, frame)) = crs {
            let (lat, lon, h) = c.to_wgs84_3d(p[0], p[1], p[2]).map_err(|e| t.field_error(line, cx[0], e))?;
            p = frame.enu_from_geodetic(lat, lon, h);
            sigma_axes = Some(sigma_axes_in_block(c, frame, lat, lon).map_err(|e| t.field_error(line, cx[0], e))?);
        }
        out.push(ControlPoint { name, line, position_m: p, sigma_m: s, role, sigma_axes });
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

    /// A control point 10 km from the block centre, σ along its local east, north, up: its
    /// covariance in the block frame is the one turned by an independently computed rotation
    /// (the two local frames' axes from their geodetic normals, through ECEF), and the
    /// whitening reproduces it (`WᵀW = Σ⁻¹`). Untilted or equal σ of a full point keep the
    /// per-axis arithmetic; a vertical point constrains the local up, not the block's z.
    #[test]
    fn control_sigma_is_turned_into_the_block_frame() {
        let frame = EnuFrame { origin_lat_deg: 46.5, origin_lon_deg: 6.6, origin_h_m: 0.0 };
        // 10 km to the north-east (7.07 km each way).
        let (dlat, dlon) = (7071.0 / 111_150.0, 7071.0 / (111_320.0 * 46.5f64.to_radians().cos()));
        let (lat, lon) = (46.5 + dlat, 6.6 + dlon);
        let text = format!(
            "point,lat,lon,h,sx,sy,sz,role\nf,{lat},{lon},400,0.02,0.03,0.08,full\nh,{lat},{lon},400,0.02,0.02,,horizontal\nv,{lat},{lon},400,,,0.05,vertical\ne,{lat},{lon},400,0.04,0.04,0.04,full\n"
        );
        let t = Table::parse(Path::new("control.csv"), text.as_bytes()).unwrap();
        let c = parse_control(&t, Some((&Crs::wgs84(), &frame))).unwrap();
        let d = c[0].position_m;
        assert!((d.xy().norm() - 10_000.0).abs() < 50.0, "{d:?}");
        // Independent rotation: columns e, n, u of the point's local frame in ECEF, expressed
        // in the block frame's e, n, u (rows).
        let enu_axes = |lat: f64, lon: f64| {
            let (sl, cl) = lat.to_radians().sin_cos();
            let (so, co) = lon.to_radians().sin_cos();
            let e = Vec3::new(-so, co, 0.0);
            let n = Vec3::new(-sl * co, -sl * so, cl);
            let u = Vec3::new(cl * co, cl * so, sl);
            Mat3::from_columns(&[e, n, u])
        };
        let r = enu_axes(46.5, 6.6).transpose() * enu_axes(lat, lon);
        // 10 km: the axes turn by about 0.09° (tilt) and Δλ·sin φ in azimuth.
        let angle = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(angle > 0.08 && angle < 0.2, "turn {angle}°");
        let expected =
            r * Mat3::from_diagonal(&Vec3::new(0.02f64.powi(2), 0.03f64.powi(2), 0.08f64.powi(2))) * r.transpose();
        let cov = c[0].covariance_block_m2().unwrap();
        assert!((cov - expected).norm() < 1e-12 * expected.norm(), "{cov} vs {expected}");
        // Off-diagonal terms of that size matter: σ_z 0.08 m leaks ≈ 0.08 · 0.0016 rad into x, y.
        assert!(cov[(0, 2)].abs() > 1e-6, "{cov}");
        // The whitening: WᵀW = Σ⁻¹ for the full point.
        let w = c[0].whitening();
        assert_eq!(w.dim(), 3);
        let mut jac = [0.0; 9];
        let mut r3 = [0.0; 3];
        w.whiten(&Vec3::zeros(), &mut r3, Some(&mut jac));
        let wm = Mat3::from_row_slice(&jac);
        let info = wm.transpose() * wm;
        assert!((info * expected - Mat3::identity()).norm() < 1e-9, "{}", info * expected);
        // Horizontal: two rows along the local east and north, whatever the block's axes.
        let wh = c[1].whitening();
        assert_eq!(wh.dim(), 2);
        let mut r2 = [0.0; 2];
        let up = r.column(2).into_owned();
        wh.whiten(&(up * 1.0), &mut r2, None);
        assert!(r2[0].abs() < 1e-12 && r2[1].abs() < 1e-12, "a shift along the local up is free: {r2:?}");
        wh.whiten(&(r.column(0) * 0.02), &mut r2, None);
        assert!((r2[0] - 1.0).abs() < 1e-12 && r2[1].abs() < 1e-12, "{r2:?}");
        // Vertical: the local up, not the block's z (which tilts 0.09° from it).
        let wv = c[2].whitening();
        let mut r1 = [0.0];
        wv.whiten(&(up * 0.05), &mut r1, None);
        assert!((r1[0] - 1.0).abs() < 1e-12, "{r1:?}");
        wv.whiten(&Vec3::new(1.0, 0.0, 0.0), &mut r1, None);
        assert!((r1[0] - up[0] / 0.05).abs() < 1e-12 && r1[0].abs() > 1e-3, "{r1:?}");
        // Equal σ on a full point: rotation invariant, so per block axis, bit for bit.
        let we = c[3].whitening();
        let dv = Vec3::new(0.1, -0.2, 0.3);
        we.whiten(&dv, &mut r3, None);
        assert_eq!(r3, [0.1 / 0.04, -0.2 / 0.04, 0.3 / 0.04]);
        // Given in the block's own frame: per axis, bit for bit.
        let local = parse("point,x,y,z,sx,sy,sz,role\nf,1,2,3,0.02,0.03,0.08,full\n").unwrap();
        assert!(local[0].sigma_axes.is_none());
        local[0].whitening().whiten(&dv, &mut r3, None);
        assert_eq!(r3, [0.1 / 0.02, -0.2 / 0.03, 0.3 / 0.08]);
    }
}
