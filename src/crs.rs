//! Coordinate reference systems (the `[crs]` table) and the block's local Cartesian frame.
//!
//! The user's positions come in a geographic CRS (latitude, longitude, ellipsoidal height) or a
//! projected one (easting, northing, ellipsoidal height). Neither is Cartesian, so collinearity
//! does not hold in them. Every position goes to WGS84 latitude and longitude and from there
//! into one topocentric ENU frame at the block centre ([`block_frame`]), where the adjustment
//! runs. Results go back the same way.
//!
//! Heights are ellipsoidal, or above the geoid of a GTX grid attached to the CRS
//! ([`Crs::with_geoid`], `[crs] geoid`): vertical CRSs of PROJ are not read. WGS84 itself (`EPSG:4326`, `EPSG:4979`, `WGS84`, `OGC:CRS84`) needs nothing else. Every
//! other CRS goes through PROJ (cargo feature `proj`, default on). This is the only module
//! that names the `proj` crates.

use crate::geometry::{rot_z, EnuFrame, Mat3};

/// What a CRS's coordinates are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CrsKind {
    /// Latitude, longitude (degrees).
    Geographic,
    /// Easting, northing (metres) of a map projection.
    Projected,
}

/// A CRS of the user's files, ready to convert to and from WGS84 latitude and longitude.
pub struct Crs {
    pub definition: String,
    pub kind: CrsKind,
    /// The heights of this file are above this geoid (`h = H + N`); `None`: ellipsoidal.
    pub geoid: Option<std::sync::Arc<crate::io::geoid::GeoidGrid>>,
    /// PROJ's conversions to and from WGS84 (normalised order: longitude/easting first);
    /// `None` for WGS84 itself.
    #[cfg(feature = "proj")]
    proj: Option<(proj::Proj, proj::Proj)>,
}

impl std::fmt::Debug for Crs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Crs({}, {:?})", self.definition, self.kind)
    }
}

/// Spellings of WGS84 geographic coordinates handled without PROJ.
const WGS84_NAMES: [&str; 4] = ["EPSG:4326", "EPSG:4979", "WGS84", "OGC:CRS84"];

impl Crs {
    /// WGS84 latitude, longitude, ellipsoidal height.
    pub fn wgs84() -> Crs {
        Crs {
            definition: "EPSG:4979".into(),
            kind: CrsKind::Geographic,
            geoid: None,
            #[cfg(feature = "proj")]
            proj: None,
        }
    }

    /// An EPSG code (`EPSG:32632`), a PROJ string or WKT.
    pub fn parse(definition: &str) -> Result<Crs, String> {
        let d = definition.trim();
        if WGS84_NAMES.iter().any(|n| n.eq_ignore_ascii_case(d)) {
            return Ok(Crs { definition: d.to_string(), ..Crs::wgs84() });
        }
        Self::parse_with_proj(d)
    }

    #[cfg(feature = "proj")]
    fn parse_with_proj(d: &str) -> Result<Crs, String> {
        let kind = match crs_type(d)? {
            t if t == proj_sys::PJ_TYPE_PJ_TYPE_PROJECTED_CRS => CrsKind::Projected,
            t if t == proj_sys::PJ_TYPE_PJ_TYPE_GEOGRAPHIC_2D_CRS
                || t == proj_sys::PJ_TYPE_PJ_TYPE_GEOGRAPHIC_3D_CRS =>
            {
                CrsKind::Geographic
            }
            t if t == proj_sys::PJ_TYPE_PJ_TYPE_COMPOUND_CRS => {
                return Err(format!(
                    "`{d}` is a compound CRS with a vertical part: give its horizontal CRS and ellipsoidal heights (geoid grids are not applied yet)"
                ))
            }
            _ => return Err(format!("`{d}` is neither a geographic nor a projected CRS")),
        };
        let to = proj::Proj::new_known_crs(d, "EPSG:4326", None)
            .map_err(|e| format!("PROJ cannot convert `{d}` to WGS84: {e}"))?;
        let from = proj::Proj::new_known_crs("EPSG:4326", d, None)
            .map_err(|e| format!("PROJ cannot convert WGS84 to `{d}`: {e}"))?;
        Ok(Crs { definition: d.to_string(), kind, geoid: None, proj: Some((to, from)) })
    }

    #[cfg(not(feature = "proj"))]
    fn parse_with_proj(d: &str) -> Result<Crs, String> {
        Err(format!(
            "`{d}`: isopipe was built without PROJ (cargo feature `proj`), so only WGS84 ({}) is known",
            WGS84_NAMES.join(", ")
        ))
    }

    pub fn is_geographic(&self) -> bool {
        self.kind == CrsKind::Geographic
    }

    /// The same CRS with heights above `geoid`.
    pub fn with_geoid(mut self, geoid: Option<std::sync::Arc<crate::io::geoid::GeoidGrid>>) -> Crs {
        self.geoid = geoid;
        self
    }

    /// WGS84 latitude, longitude (degrees) and ellipsoidal height of a position in this CRS
    /// ([`Crs::to_wgs84`] for the first two; the height through the geoid where there is one).
    pub fn to_wgs84_3d(&self, first: f64, second: f64, height: f64) -> Result<(f64, f64, f64), String> {
        let (lat, lon) = self.to_wgs84(first, second)?;
        let n = match &self.geoid {
            Some(g) => g.undulation_m(lat, lon)?,
            None => 0.0,
        };
        Ok((lat, lon, height + n))
    }

    /// Inverse of [`Crs::to_wgs84_3d`]: the two coordinates and the height of this CRS.
    pub fn from_wgs84_3d(&self, lat_deg: f64, lon_deg: f64, h_m: f64) -> Result<(f64, f64, f64), String> {
        let (a, b) = self.from_wgs84(lat_deg, lon_deg)?;
        let n = match &self.geoid {
            Some(g) => g.undulation_m(lat_deg, lon_deg)?,
            None => 0.0,
        };
        Ok((a, b, h_m - n))
    }

    /// The names of this CRS's two horizontal coordinates, in the order files give them.
    pub fn axis_names(&self) -> [&'static str; 2] {
        match self.kind {
            CrsKind::Geographic => ["lat", "lon"],
            CrsKind::Projected => ["easting", "northing"],
        }
    }

    /// WGS84 latitude and longitude (degrees) of a horizontal position in this CRS, given as
    /// (latitude, longitude) for a geographic CRS and (easting, northing) for a projected one.
    pub fn to_wgs84(&self, first: f64, second: f64) -> Result<(f64, f64), String> {
        if !(first.is_finite() && second.is_finite()) {
            return Err(format!("not a finite coordinate: ({first}, {second})"));
        }
        if self.kind == CrsKind::Geographic {
            check_lat_lon(first, second)?;
        }
        #[cfg(feature = "proj")]
        if let Some((to, _)) = &self.proj {
            let (a, b) = if self.is_geographic() { (second, first) } else { (first, second) };
            let (lon, lat) =
                to.convert((a, b)).map_err(|e| format!("PROJ cannot convert ({first}, {second}) to WGS84: {e}"))?;
            return Ok((lat, lon));
        }
        Ok((first, second))
    }

    /// Inverse of [`Crs::to_wgs84`].
    pub fn from_wgs84(&self, lat_deg: f64, lon_deg: f64) -> Result<(f64, f64), String> {
        #[cfg(feature = "proj")]
        if let Some((_, from)) = &self.proj {
            let (a, b) = from
                .convert((lon_deg, lat_deg))
                .map_err(|e| format!("PROJ cannot convert ({lat_deg}, {lon_deg}) to `{}`: {e}", self.definition))?;
            return Ok(if self.is_geographic() { (b, a) } else { (a, b) });
        }
        Ok((lat_deg, lon_deg))
    }

    /// `R_{local level ← grid}` at a point: the projection's grid (x east, y north, z up)
    /// turned by the grid convergence into the local ENU frame there. Identity for a
    /// geographic CRS.
    pub fn local_level_from_grid(&self, lat_deg: f64, lon_deg: f64) -> Result<Mat3, String> {
        if self.is_geographic() {
            return Ok(Mat3::identity());
        }
        Ok(rot_z(-self.grid_convergence_rad(lat_deg, lon_deg)?))
    }

    /// The azimuth of grid north from true north (radians, positive towards east): from two
    /// grid points 10 m either side along the grid's north axis.
    pub fn grid_convergence_rad(&self, lat_deg: f64, lon_deg: f64) -> Result<f64, String> {
        let (e, n) = self.from_wgs84(lat_deg, lon_deg)?;
        let (lat_n, lon_n) = self.to_wgs84(e, n + 10.0)?;
        let (lat_s, lon_s) = self.to_wgs84(e, n - 10.0)?;
        let here = EnuFrame { origin_lat_deg: lat_deg, origin_lon_deg: lon_deg, origin_h_m: 0.0 };
        let d = here.enu_from_geodetic(lat_n, lon_n, 0.0) - here.enu_from_geodetic(lat_s, lon_s, 0.0);
        Ok(d[0].atan2(d[1]))
    }
}

fn check_lat_lon(lat: f64, lon: f64) -> Result<(), String> {
    if !(-90.0..=90.0).contains(&lat) {
        return Err(format!("latitude must be within ±90°, found {lat}"));
    }
    if !(-180.0..=360.0).contains(&lon) {
        return Err(format!("longitude must be within ±180°, found {lon}"));
    }
    Ok(())
}

/// PROJ's type of a CRS definition.
#[cfg(feature = "proj")]
fn crs_type(definition: &str) -> Result<proj_sys::PJ_TYPE, String> {
    let c = std::ffi::CString::new(definition).map_err(|_| format!("`{definition}` holds a NUL byte"))?;
    // SAFETY: a fresh context and object, both destroyed before returning; PROJ returns NULL
    // (checked) for a definition it cannot parse.
    unsafe {
        let ctx = proj_sys::proj_context_create();
        let pj = proj_sys::proj_create(ctx, c.as_ptr());
        let out = if pj.is_null() {
            Err(format!("PROJ does not know the CRS `{definition}`"))
        } else {
            let t = proj_sys::proj_get_type(pj);
            proj_sys::proj_destroy(pj);
            Ok(t)
        };
        proj_sys::proj_context_destroy(ctx);
        out
    }
}

/// The block's local frame: topocentric ENU at the median latitude and longitude of the given
/// positions, origin on the ellipsoid (so that `z` is close to the ellipsoidal height). The
/// median keeps a far record (the take-off, a ferry leg) from pulling the origin off the block.
pub fn block_frame(lat_lon_deg: &[(f64, f64)]) -> Option<EnuFrame> {
    if lat_lon_deg.is_empty() {
        return None;
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        }
    };
    Some(EnuFrame {
        origin_lat_deg: median(lat_lon_deg.iter().map(|p| p.0).collect()),
        origin_lon_deg: median(lat_lon_deg.iter().map(|p| p.1).collect()),
        origin_h_m: 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wgs84_needs_no_proj_and_checks_ranges() {
        let c = Crs::parse("epsg:4326").unwrap();
        assert!(c.is_geographic());
        assert_eq!(c.to_wgs84(46.5, 6.6).unwrap(), (46.5, 6.6));
        assert!(c.to_wgs84(95.0, 6.6).unwrap_err().contains("latitude"));
        assert!(c.to_wgs84(f64::NAN, 6.6).is_err());
        assert_eq!(c.local_level_from_grid(46.5, 6.6).unwrap(), Mat3::identity());
    }

    #[test]
    fn block_frame_is_the_median_position() {
        let f = block_frame(&[(46.0, 6.0), (46.1, 6.1), (46.2, 6.2), (47.0, 9.0)]).unwrap();
        assert!((f.origin_lat_deg - 46.15).abs() < 1e-12 && (f.origin_lon_deg - 6.15).abs() < 1e-12);
        assert!(block_frame(&[]).is_none());
    }

    /// Known values from an independent source: the UTM formulas (Snyder, Map Projections, a
    /// Working Manual, pp. 60–63; Krüger series to the order given there).
    #[cfg(feature = "proj")]
    #[test]
    fn utm_against_the_textbook_series_and_round_trip() {
        let utm = Crs::parse("EPSG:32632").unwrap();
        assert_eq!(utm.kind, CrsKind::Projected);
        // On the central meridian (9° E): easting 500 000 m, northing = 0.9996 · meridian arc.
        let (e, n) = utm.from_wgs84(48.0, 9.0).unwrap();
        assert!((e - 500_000.0).abs() < 1e-6, "{e}");
        let arc = meridian_arc_m(48f64.to_radians());
        assert!((n - 0.9996 * arc).abs() < 1e-3, "{n} vs {}", 0.9996 * arc);
        // Round trip to 1e-9° (0.1 mm).
        let (lat, lon) = utm.to_wgs84(e + 12_345.6, n - 7_654.3).unwrap();
        let (e2, n2) = utm.from_wgs84(lat, lon).unwrap();
        assert!((e2 - e - 12_345.6).abs() < 1e-4 && (n2 - n + 7_654.3).abs() < 1e-4);
        // Grid convergence γ = Δλ·sin φ·(1 + Δλ²cos²φ(1 + 3η² + 2η⁴)/3): east of the central
        // meridian the meridians lean towards it, so grid north lies east of true north.
        for (lat, lon) in [(48.0, 10.5), (48.0, 7.2), (60.0, 11.9)] {
            let phi = f64::to_radians(lat);
            let dl = f64::to_radians(lon - 9.0);
            let e2 = 6.694_379_990_14e-3;
            let eta2 = e2 / (1.0 - e2) * phi.cos().powi(2);
            let gamma =
                dl * phi.sin() * (1.0 + dl * dl * phi.cos().powi(2) * (1.0 + 3.0 * eta2 + 2.0 * eta2 * eta2) / 3.0);
            let got = utm.grid_convergence_rad(lat, lon).unwrap();
            assert!((got - gamma).abs() < 2e-7, "({lat}, {lon}): {got} vs {gamma}");
        }
        // An unknown code and a compound CRS are named.
        assert!(Crs::parse("EPSG:999999").unwrap_err().contains("EPSG:999999"));
        assert!(Crs::parse("EPSG:7415").unwrap_err().contains("compound"), "Amersfoort / RD New + NAP height");
    }

    /// Meridian arc length from the equator (WGS84), Helmert's series to e⁸.
    #[cfg(feature = "proj")]
    fn meridian_arc_m(phi: f64) -> f64 {
        let a = 6_378_137.0;
        let f = 1.0 / 298.257_223_563;
        let n = f / (2.0 - f);
        let (n2, n3, n4) = (n * n, n * n * n, n * n * n * n);
        let a0 = a / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0);
        a0 * (phi - (3.0 * n / 2.0 - 9.0 * n3 / 16.0) * (2.0 * phi).sin()
            + (15.0 * n2 / 16.0 - 15.0 * n4 / 32.0) * (4.0 * phi).sin()
            - (35.0 * n3 / 48.0) * (6.0 * phi).sin()
            + (315.0 * n4 / 512.0) * (8.0 * phi).sin())
    }
}
