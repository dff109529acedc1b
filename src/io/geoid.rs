//! Geoid grids in the GTX format (NOAA VDatum; what PROJ reads as `.gtx`): heights above the
//! geoid `H` become ellipsoidal heights `h = H + N(φ, λ)`.
//!
//! Layout (big-endian): latitude and longitude of the south-west grid node, the latitude and
//! longitude spacing (f64 degrees each), rows and columns (i32), then rows × columns f32
//! undulations (m), row by row from south to north, west to east in each. −88.8888 marks a
//! node without a value. Longitudes may run 0…360.

use std::path::{Path, PathBuf};

use super::InputError;

/// A node value that means "no data" in GTX grids.
const NODATA: f32 = -88.8888;

#[derive(Clone, Debug)]
pub struct GeoidGrid {
    pub file: PathBuf,
    lat0: f64,
    lon0: f64,
    dlat: f64,
    dlon: f64,
    rows: usize,
    cols: usize,
    values: Vec<f32>,
}

impl GeoidGrid {
    pub fn read(file: &Path) -> Result<Self, InputError> {
        let bytes = std::fs::read(file).map_err(|source| InputError::Io { file: file.to_path_buf(), source })?;
        Self::parse(file, &bytes)
    }

    pub fn parse(file: &Path, b: &[u8]) -> Result<Self, InputError> {
        let bad = |m: String| InputError::file(file, format!("not a GTX geoid grid: {m}"));
        if b.len() < 40 {
            return Err(bad(format!("{} bytes, the header alone has 40", b.len())));
        }
        let f64_at = |o: usize| f64::from_be_bytes(b[o..o + 8].try_into().expect("8 bytes"));
        let i32_at = |o: usize| i32::from_be_bytes(b[o..o + 4].try_into().expect("4 bytes"));
        let (lat0, lon0, dlat, dlon) = (f64_at(0), f64_at(8), f64_at(16), f64_at(24));
        let (rows, cols) = (i32_at(32), i32_at(36));
        if !(rows >= 2 && cols >= 2) {
            return Err(bad(format!("{rows} rows × {cols} columns (at least 2 × 2)")));
        }
        if !(dlat > 0.0 && dlon > 0.0 && dlat.is_finite() && dlon.is_finite()) {
            return Err(bad(format!("spacing {dlat}° × {dlon}°")));
        }
        if !(-90.0..=90.0).contains(&lat0) || !lon0.is_finite() {
            return Err(bad(format!("south-west node at latitude {lat0}°, longitude {lon0}°")));
        }
        let (rows, cols) = (rows as usize, cols as usize);
        let need = 40 + rows * cols * 4;
        if b.len() != need {
            return Err(bad(format!("{rows} × {cols} nodes need {need} bytes, the file has {}", b.len())));
        }
        let values =
            b[40..].chunks_exact(4).map(|c| f32::from_be_bytes(c.try_into().expect("4 bytes"))).collect::<Vec<_>>();
        Ok(Self { file: file.to_path_buf(), lat0, lon0, dlat, dlon, rows, cols, values })
    }

    /// The undulation N (m) at a point, bilinear between the four nodes around it; an error
    /// outside the grid or next to a node without data.
    pub fn undulation_m(&self, lat_deg: f64, lon_deg: f64) -> Result<f64, String> {
        let fr = (lat_deg - self.lat0) / self.dlat;
        // Bring the longitude into the grid's range (grids run −180…180 or 0…360).
        let mut lon = lon_deg;
        while lon < self.lon0 {
            lon += 360.0;
        }
        while lon >= self.lon0 + 360.0 {
            lon -= 360.0;
        }
        let fc = (lon - self.lon0) / self.dlon;
        let outside = || {
            format!(
                "({lat_deg:.6}°, {lon_deg:.6}°) lies outside the geoid grid {} (latitude {}° to {}°, longitude {}° to {}°)",
                self.file.display(),
                self.lat0,
                self.lat0 + self.dlat * (self.rows - 1) as f64,
                self.lon0,
                self.lon0 + self.dlon * (self.cols - 1) as f64
            )
        };
        // A point on the grid's edge is inside (to rounding: 46.6 − 46.4 is not 0.2 × 1).
        let (last_r, last_c) = ((self.rows - 1) as f64, (self.cols - 1) as f64);
        if !(fr >= -1e-9 && fc >= -1e-9 && fr <= last_r + 1e-9 && fc <= last_c + 1e-9) {
            return Err(outside());
        }
        let (fr, fc) = (fr.clamp(0.0, last_r), fc.clamp(0.0, last_c));
        let (r0, c0) = ((fr.floor() as usize).min(self.rows - 2), (fc.floor() as usize).min(self.cols - 2));
        let (tr, tc) = (fr - r0 as f64, fc - c0 as f64);
        let v = |r: usize, c: usize| self.values[r * self.cols + c];
        let nodes = [v(r0, c0), v(r0, c0 + 1), v(r0 + 1, c0), v(r0 + 1, c0 + 1)];
        if nodes.iter().any(|n| (*n - NODATA).abs() < 1e-3 || !n.is_finite()) {
            return Err(format!(
                "the geoid grid {} has no value next to ({lat_deg:.6}°, {lon_deg:.6}°)",
                self.file.display()
            ));
        }
        let [a, b, c, d] = nodes.map(f64::from);
        Ok((1.0 - tr) * ((1.0 - tc) * a + tc * b) + tr * ((1.0 - tc) * c + tc * d))
    }
}

/// The bytes of a GTX grid (tests, the simulator): `values` row by row from the south.
pub fn gtx_bytes(lat0: f64, lon0: f64, dlat: f64, dlon: f64, rows: usize, cols: usize, values: &[f32]) -> Vec<u8> {
    let mut b = Vec::with_capacity(40 + values.len() * 4);
    for v in [lat0, lon0, dlat, dlon] {
        b.extend_from_slice(&v.to_be_bytes());
    }
    b.extend_from_slice(&(rows as i32).to_be_bytes());
    b.extend_from_slice(&(cols as i32).to_be_bytes());
    for v in values {
        b.extend_from_slice(&v.to_be_bytes());
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_undulation_and_errors() {
        // 3 × 3 nodes, 0.1° apart from (46.4°, 6.5°): N = 50 + 10·row + col.
        let v: Vec<f32> = (0..9).map(|k| 50.0 + 10.0 * (k / 3) as f32 + (k % 3) as f32).collect();
        let g = GeoidGrid::parse(Path::new("g.gtx"), &gtx_bytes(46.4, 6.5, 0.1, 0.1, 3, 3, &v)).unwrap();
        assert!((g.undulation_m(46.4, 6.5).unwrap() - 50.0).abs() < 1e-9);
        assert!((g.undulation_m(46.45, 6.55).unwrap() - 55.5).abs() < 1e-5, "centre of the first cell");
        assert!((g.undulation_m(46.6, 6.7).unwrap() - 72.0).abs() < 1e-5, "the north-east node");
        assert!((g.undulation_m(46.5, 366.6).unwrap() - 61.0).abs() < 1e-5, "longitude 0…360");
        assert!(g.undulation_m(46.7, 6.6).unwrap_err().contains("outside the geoid grid g.gtx"));
        let mut holes = v.clone();
        holes[4] = NODATA;
        let g = GeoidGrid::parse(Path::new("g.gtx"), &gtx_bytes(46.4, 6.5, 0.1, 0.1, 3, 3, &holes)).unwrap();
        assert!(g.undulation_m(46.45, 6.55).unwrap_err().contains("no value"));
        let e = GeoidGrid::parse(Path::new("g.gtx"), &gtx_bytes(46.4, 6.5, 0.1, 0.1, 3, 3, &v[..8])).unwrap_err();
        assert!(e.to_string().contains("need 76 bytes, the file has 72"), "{e}");
    }
}
