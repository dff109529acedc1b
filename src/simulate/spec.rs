//! Block definitions for the simulator (TOML) and the built-in presets.

use serde::{Deserialize, Serialize};

use crate::geometry::Camera;
use crate::io::control::ControlRole;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LineSpec {
    /// Start and end of the flight line on the ground (m); the direction is start → end.
    pub start_m: [f64; 2],
    pub end_m: [f64; 2],
    /// Flying height above the ground-frame origin (m).
    pub height_m: f64,
    /// Explicit exposure spacing (m); absent = from `forward_overlap`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spacing_m: Option<f64>,
    /// Ground speed (m/s); absent = [`DEFAULT_SPEED_MPS`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_mps: Option<f64>,
}

impl LineSpec {
    /// A line from `start_m` to `end_m` at `height_m`, at the default speed.
    pub fn straight(start_m: [f64; 2], end_m: [f64; 2], height_m: f64, spacing_m: Option<f64>) -> Self {
        Self { start_m, end_m, height_m, spacing_m, speed_mps: None }
    }
}

/// Ground speed of a line that gives none (m/s).
pub const DEFAULT_SPEED_MPS: f64 = 60.0;

/// Systematic GNSS errors and the camera event delay put into the simulated POS: it reads
/// `X + s_flight + s_line + d_line·(t − t̄_line) − v·Δt` for the true position `X` at the
/// exposure, `t` the event's time.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GnssErrorSpec {
    pub flight_shift_m: [f64; 3],
    /// Per line (missing lines: 0).
    pub strip_shift_m: Vec<[f64; 3]>,
    pub strip_drift_m_per_s: Vec<[f64; 3]>,
    /// Δt: the exposure follows the POS event by this (s).
    pub event_delay_s: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum Terrain {
    Flat {
        height_m: f64,
    },
    /// `h + A·sin(2πx/λ)·cos(2πy/λ)`.
    Waves {
        height_m: f64,
        amplitude_m: f64,
        wavelength_m: f64,
    },
    /// A DEM raster in ESRI ASCII grid format (`.asc`), bilinear between cell centres and
    /// clamped at the edges; loaded by [`BlockSpec::resolve`] (path relative to the block file).
    Dem {
        path: String,
        #[serde(skip)]
        grid: Option<std::sync::Arc<DemGrid>>,
    },
}

/// An ESRI ASCII grid: `ncols`, `nrows`, `xllcorner|xllcenter`, `yllcorner|yllcenter`,
/// `cellsize`, optional `nodata_value`, then rows from north to south.
#[derive(Clone, Debug, PartialEq)]
pub struct DemGrid {
    pub ncols: usize,
    pub nrows: usize,
    /// Centre of the south-west cell (m).
    pub x0: f64,
    pub y0: f64,
    pub cell_m: f64,
    /// Row-major from south to north; nodata cells hold the mean.
    pub heights: Vec<f64>,
    pub mean_m: f64,
    pub min_m: f64,
    pub max_m: f64,
}

impl DemGrid {
    pub fn read(path: &std::path::Path) -> Result<Self, crate::io::InputError> {
        use crate::io::InputError;
        let text =
            std::fs::read_to_string(path).map_err(|source| InputError::Io { file: path.to_path_buf(), source })?;
        let bad = |line: usize, m: String| InputError::Line { file: path.to_path_buf(), line: line as u64, message: m };
        let mut header = std::collections::HashMap::new();
        let mut lines = text.lines().enumerate().peekable();
        while let Some((i, l)) = lines.peek() {
            let mut it = l.split_whitespace();
            let (Some(k), Some(v)) = (it.next(), it.next()) else { break };
            if k.parse::<f64>().is_ok() {
                break;
            }
            let v: f64 = v.parse().map_err(|_| bad(i + 1, format!("header `{k}`: expected a number, found `{v}`")))?;
            header.insert(k.to_ascii_lowercase(), v);
            lines.next();
        }
        let get = |k: &str| header.get(k).copied().ok_or_else(|| bad(1, format!("missing header `{k}`")));
        let ncols = get("ncols")? as usize;
        let nrows = get("nrows")? as usize;
        let cell_m = get("cellsize")?;
        if ncols < 2 || nrows < 2 || !(cell_m > 0.0) {
            return Err(bad(1, format!("need ncols, nrows ≥ 2 and cellsize > 0, found {ncols}, {nrows}, {cell_m}")));
        }
        let (x0, y0) = match (header.get("xllcenter"), header.get("yllcenter")) {
            (Some(x), Some(y)) => (*x, *y),
            _ => (get("xllcorner")? + 0.5 * cell_m, get("yllcorner")? + 0.5 * cell_m),
        };
        let nodata = header.get("nodata_value").copied();
        let mut north_first = Vec::with_capacity(ncols * nrows);
        for (i, l) in lines {
            for tok in l.split_whitespace() {
                let v: f64 = tok.parse().map_err(|_| bad(i + 1, format!("expected a height, found `{tok}`")))?;
                north_first.push(if Some(v) == nodata || !v.is_finite() { f64::NAN } else { v });
            }
        }
        if north_first.len() != ncols * nrows {
            return Err(bad(
                0,
                format!("expected {} heights ({ncols}×{nrows}), found {}", ncols * nrows, north_first.len()),
            ));
        }
        let valid: Vec<f64> = north_first.iter().cloned().filter(|v| v.is_finite()).collect();
        if valid.is_empty() {
            return Err(bad(0, "every cell is nodata".into()));
        }
        let mean_m = valid.iter().sum::<f64>() / valid.len() as f64;
        let min_m = valid.iter().cloned().fold(f64::MAX, f64::min);
        let max_m = valid.iter().cloned().fold(f64::MIN, f64::max);
        let mut heights = vec![0.0; ncols * nrows];
        for r in 0..nrows {
            for c in 0..ncols {
                let v = north_first[(nrows - 1 - r) * ncols + c];
                heights[r * ncols + c] = if v.is_finite() { v } else { mean_m };
            }
        }
        Ok(Self { ncols, nrows, x0, y0, cell_m, heights, mean_m, min_m, max_m })
    }

    /// Bilinear height between cell centres, clamped at the edges.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let fx = ((x - self.x0) / self.cell_m).clamp(0.0, (self.ncols - 1) as f64);
        let fy = ((y - self.y0) / self.cell_m).clamp(0.0, (self.nrows - 1) as f64);
        let (c, r) = ((fx.floor() as usize).min(self.ncols - 2), (fy.floor() as usize).min(self.nrows - 2));
        let (tx, ty) = (fx - c as f64, fy - r as f64);
        let h = |r: usize, c: usize| self.heights[r * self.ncols + c];
        (1.0 - ty) * ((1.0 - tx) * h(r, c) + tx * h(r, c + 1)) + ty * ((1.0 - tx) * h(r + 1, c) + tx * h(r + 1, c + 1))
    }
}

impl Terrain {
    fn dem(&self) -> &DemGrid {
        match self {
            Terrain::Dem { grid: Some(g), .. } => g,
            Terrain::Dem { path, .. } => panic!("DEM `{path}` used before BlockSpec::resolve loaded it"),
            _ => unreachable!("not a DEM"),
        }
    }
    pub fn height(&self, x: f64, y: f64) -> f64 {
        match *self {
            Terrain::Flat { height_m } => height_m,
            Terrain::Waves { height_m, amplitude_m, wavelength_m } => {
                let k = std::f64::consts::TAU / wavelength_m;
                height_m + amplitude_m * (k * x).sin() * (k * y).cos()
            }
            Terrain::Dem { .. } => self.dem().height(x, y),
        }
    }
    pub fn mean_height_m(&self) -> f64 {
        match *self {
            Terrain::Flat { height_m } | Terrain::Waves { height_m, .. } => height_m,
            Terrain::Dem { .. } => self.dem().mean_m,
        }
    }
    /// Lowest and highest terrain height.
    pub fn height_range(&self) -> (f64, f64) {
        match *self {
            Terrain::Flat { height_m } => (height_m, height_m),
            Terrain::Waves { height_m, amplitude_m, .. } => {
                (height_m - amplitude_m.abs(), height_m + amplitude_m.abs())
            }
            Terrain::Dem { .. } => (self.dem().min_m, self.dem().max_m),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlSpec {
    pub role: ControlRole,
    /// Wanted location (m); the best-observed ground point near it is used.
    pub at_m: [f64; 2],
    pub sigma_m: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlockSpec {
    pub name: String,
    pub seed: u64,
    pub camera: Camera,
    /// True mounting parameters.
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    /// The a-priori (nominal) mounting written to the generated pipeline.toml.
    pub nominal_lever_arm_m: [f64; 3],
    pub nominal_boresight_deg: [f64; 3],
    pub lines: Vec<LineSpec>,
    pub forward_overlap: f64,
    /// σ of the random body roll/pitch/heading about the nominal attitude (deg).
    pub attitude_jitter_deg: f64,
    pub terrain: Terrain,
    pub pos_position_sigma_m: f64,
    pub pos_attitude_sigma_arcsec: f64,
    pub image_noise_px: f64,
    /// Tie points on a jittered grid of this spacing (m).
    pub tie_spacing_m: f64,
    pub control: Vec<ControlSpec>,
    pub check_points: usize,
    /// Fraction of tie observations displaced by 5–30 px (gross errors).
    #[serde(default)]
    pub blunder_fraction: f64,
    /// The name of `camera` when the block is flown with a rig (the reference camera).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub camera_name: String,
    /// The rig's other cameras, each triggered with the reference camera at every exposure
    /// (one POS event for all of them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rig: Vec<RigCameraSpec>,
    /// GNSS errors and event delay in the POS; with it (or `pos_time`) the POS has a `time`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gnss_errors: Option<GnssErrorSpec>,
    /// Write the event times into the POS (`time` column) even without `gnss_errors`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub pos_time: bool,
    /// The GNSS models the generated pipeline.toml and [`crate::simulate::iso_options`]
    /// estimate (`[iso] gnss_shift`, `event_time_offset`).
    #[serde(default, skip_serializing_if = "crate::adjust::model::GnssShift::is_none")]
    pub gnss_model: crate::adjust::model::GnssShift,
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub estimate_event_offset: bool,
    /// Estimate the lever arms (false: held at their true values, as surveyed).
    #[serde(default = "yes", skip_serializing_if = "Clone::clone")]
    pub estimate_lever_arm: bool,
}

fn yes() -> bool {
    true
}

/// One more camera of a rig: its IOP and its true and nominal mounting on the same POS.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigCameraSpec {
    pub name: String,
    pub camera: Camera,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    pub nominal_lever_arm_m: [f64; 3],
    pub nominal_boresight_deg: [f64; 3],
}

pub const PRESETS: [&str; 15] = [
    "habib2010",
    "habib2010_control",
    "habib2010_one_direction",
    "small",
    "scale1000",
    "scale5000",
    "scale10000",
    "rendered_small",
    "hard36",
    "hard_small",
    "rig_oblique5",
    "rendered_rig_oblique5",
    "rig_multispectral",
    "gnss_strip_errors",
    "gnss_event_delay",
];

/// Rollei P-65 (paper section 4).
pub fn rollei_p65() -> Camera {
    Camera::pinhole(8984, 6732, 0.006, 60.0)
}

/// The four obliques of a five-camera rig on the nadir camera's mount (κ = 180°, its x along
/// the flight): forward, back, left, right, each the nadir camera turned 45° about the body axis
/// across its view direction, focal length `focal_mm + 0.5 i`, its own lever arm, and a nominal
/// mounting a few cm and 0.1–0.3° off the truth.
fn oblique_rig(obl: &Camera, focal_mm: f64) -> Vec<RigCameraSpec> {
    use crate::geometry::{exp_so3, opk_from_rotation, rotation_opk, wrap_two_pi, Vec3};
    // Boresights `R_c^b` = nadir mount · tilt.
    let nadir = rotation_opk(&Vec3::new(0.0, 0.0, std::f64::consts::PI));
    let tilted = |axis: usize, deg: f64| {
        let mut v = Vec3::zeros();
        v[axis] = deg.to_radians();
        let o = opk_from_rotation(&(exp_so3(&v) * nadir));
        [o[0].to_degrees(), o[1].to_degrees(), wrap_two_pi(o[2]).to_degrees()]
    };
    let off = |b: [f64; 3], k: f64| [b[0] + 0.2 * k, b[1] - 0.15 * k, b[2] + 0.25 * k];
    [
        ("forward", 1, 45.0, [0.25, 0.0, 0.1]),
        ("back", 1, -45.0, [-0.25, 0.0, 0.1]),
        ("left", 0, -45.0, [0.0, 0.22, 0.12]),
        ("right", 0, 45.0, [0.0, -0.22, 0.12]),
    ]
    .iter()
    .enumerate()
    .map(|(i, &(name, axis, deg, la))| {
        let boresight_deg = tilted(axis, deg);
        let lever_arm_m = [la[0] + 0.5, la[1] + 0.3, la[2] + 0.8];
        RigCameraSpec {
            name: name.into(),
            camera: Camera { focal_mm: focal_mm + 0.5 * i as f64, ..obl.clone() },
            lever_arm_m,
            boresight_deg,
            nominal_lever_arm_m: [lever_arm_m[0] - 0.05, lever_arm_m[1] + 0.04, lever_arm_m[2] - 0.03],
            nominal_boresight_deg: off(boresight_deg, if i % 2 == 0 { 1.0 } else { -1.0 }),
        }
    })
    .collect()
}

impl BlockSpec {
    /// Every camera of the block, the reference (`camera`) first.
    pub fn cameras(&self) -> Vec<RigCameraSpec> {
        let mut v = vec![RigCameraSpec {
            name: self.camera_name.clone(),
            camera: self.camera.clone(),
            lever_arm_m: self.lever_arm_m,
            boresight_deg: self.boresight_deg,
            nominal_lever_arm_m: self.nominal_lever_arm_m,
            nominal_boresight_deg: self.nominal_boresight_deg,
        }];
        v.extend(self.rig.iter().cloned());
        v
    }

    /// Loads what the definition refers to (a DEM), relative to `base_dir`.
    pub fn resolve(&mut self, base_dir: &std::path::Path) -> Result<(), crate::io::InputError> {
        if let Terrain::Dem { path, grid } = &mut self.terrain {
            let p = base_dir.join(path.as_str());
            *grid = Some(std::sync::Arc::new(DemGrid::read(&p)?));
        }
        Ok(())
    }

    pub fn preset(name: &str) -> Option<BlockSpec> {
        let base = BlockSpec {
            name: name.to_string(),
            seed: 1,
            camera: rollei_p65(),
            lever_arm_m: [0.5, 0.5, 1.0],
            boresight_deg: [0.5, 0.5, 181.0],
            nominal_lever_arm_m: [0.0, 0.0, 0.0],
            nominal_boresight_deg: [0.0, 0.0, 180.0],
            lines: Vec::new(),
            forward_overlap: 0.6,
            attitude_jitter_deg: 1.0,
            terrain: Terrain::Waves { height_m: 0.0, amplitude_m: 5.0, wavelength_m: 600.0 },
            pos_position_sigma_m: 0.1,
            pos_attitude_sigma_arcsec: 10.0,
            image_noise_px: 0.5,
            tie_spacing_m: 45.0,
            control: Vec::new(),
            check_points: 95,
            blunder_fraction: 0.0,
            camera_name: String::new(),
            rig: Vec::new(),
            gnss_errors: None,
            pos_time: false,
            gnss_model: crate::adjust::model::GnssShift::None,
            estimate_event_offset: false,
            estimate_lever_arm: true,
        };
        // E-W lines at 550 m: 6 exposures each (60% overlap → 198 m base), 185 m apart (50%
        // side lap); N-S lines at 1200 m in opposite directions over the same track (100% side
        // lap), 4 exposures each: 32 images as in the paper.
        let ew = |y: f64, east: bool| LineSpec {
            start_m: if east { [0.0, y] } else { [990.0, y] },
            end_m: if east { [990.0, y] } else { [0.0, y] },
            height_m: 550.0,
            spacing_m: None,
            speed_mps: None,
        };
        // The southbound line's exposures fall half a base from the northbound ones, as two
        // independent passes do.
        let ns = |north: bool| LineSpec {
            start_m: if north { [495.0, -369.0] } else { [495.0, 1139.5] },
            end_m: if north { [495.0, 924.0] } else { [495.0, -153.5] },
            height_m: 1200.0,
            spacing_m: None,
            speed_mps: None,
        };
        let centre_vertical = ControlSpec { role: ControlRole::Vertical, at_m: [495.0, 277.5], sigma_m: 0.1 };
        match name {
            "habib2010" => Some(BlockSpec {
                lines: vec![ew(0.0, true), ew(185.0, false), ew(370.0, true), ew(555.0, false), ns(true), ns(false)],
                control: vec![centre_vertical],
                ..base
            }),
            // The same flight over a control field (5 full control points), as the two-step
            // calibration needs.
            "habib2010_control" => Some(BlockSpec {
                lines: vec![ew(0.0, true), ew(185.0, false), ew(370.0, true), ew(555.0, false), ns(true), ns(false)],
                control: [[0.0, 0.0], [990.0, 0.0], [0.0, 555.0], [990.0, 555.0], [495.0, 277.5]]
                    .iter()
                    .map(|&at_m| ControlSpec { role: ControlRole::Full, at_m, sigma_m: 0.05 })
                    .collect(),
                ..base
            }),
            // All strips flown in one direction: lever arm and boresight not separable.
            "habib2010_one_direction" => Some(BlockSpec {
                lines: vec![ew(0.0, true), ew(185.0, true), ew(370.0, true), ew(555.0, true)],
                attitude_jitter_deg: 0.0,
                control: vec![centre_vertical],
                ..base
            }),
            // A quick block for tests: 2 opposite strips at 550 m and one cross strip at 1200 m.
            "small" => Some(BlockSpec {
                lines: vec![ew(0.0, true), ew(185.0, false), ns(true), ns(false)],
                control: vec![ControlSpec { role: ControlRole::Vertical, at_m: [495.0, 90.0], sigma_m: 0.1 }],
                check_points: 30,
                tie_spacing_m: 60.0,
                ..base
            }),
            // A block small enough to render into a repository fixture (`--render`): two
            // opposite strips of 4 exposures at 550 m and a cross strip of 3 at 1200 m (11
            // frames, 60% forward overlap), mild lens distortion, two full and one vertical
            // control point and 10 check points (all signalised in the rendered frames).
            "rendered_small" => Some(BlockSpec {
                camera: Camera { k1: -5.0e-6, p1: 2.0e-6, ..rollei_p65() },
                lines: vec![
                    LineSpec::straight([0.0, 0.0], [594.0, 0.0], 550.0, None),
                    LineSpec::straight([594.0, 185.0], [0.0, 185.0], 550.0, None),
                    LineSpec::straight([297.0, -339.0], [297.0, 523.0], 1200.0, None),
                ],
                control: vec![
                    ControlSpec { role: ControlRole::Full, at_m: [60.0, 20.0], sigma_m: 0.05 },
                    ControlSpec { role: ControlRole::Full, at_m: [534.0, 165.0], sigma_m: 0.05 },
                    ControlSpec { role: ControlRole::Vertical, at_m: [297.0, 92.5], sigma_m: 0.05 },
                ],
                check_points: 10,
                tie_spacing_m: 40.0,
                image_noise_px: 0.3,
                ..base
            }),
            // Blocks for the hard-imagery sets (render them with `--ground crops|nir|water_sand`):
            // strips flown in alternating directions, each strip's exposures staggered by half
            // a base against its neighbours' (short strip-end overlaps), 30% side lap, no cross
            // strip. `hard36`: 6 strips × 6 exposures; `hard_small`: 3 strips × 4, for tests.
            "hard36" | "hard_small" => {
                let (nlines, per_line) = if name == "hard36" { (6, 6) } else { (3, 4) };
                let base_m = 198.0;
                let spacing_m = 259.0;
                let length = (per_line - 1) as f64 * base_m;
                let lines = (0..nlines)
                    .map(|l| {
                        let y = l as f64 * spacing_m;
                        let x0 = if l % 2 == 1 { 0.5 * base_m } else { 0.0 };
                        let east = l % 2 == 0;
                        let (a, b) = ([x0, y], [x0 + length, y]);
                        LineSpec {
                            start_m: if east { a } else { b },
                            end_m: if east { b } else { a },
                            height_m: 550.0,
                            spacing_m: Some(base_m),
                            speed_mps: None,
                        }
                    })
                    .collect();
                let (xmax, ymax) = (length + 0.5 * base_m, (nlines - 1) as f64 * spacing_m);
                let mut control: Vec<ControlSpec> =
                    [[30.0, 30.0], [xmax - 30.0, 30.0], [30.0, ymax - 30.0], [xmax - 30.0, ymax - 30.0]]
                        .iter()
                        .map(|&at_m| ControlSpec { role: ControlRole::Full, at_m, sigma_m: 0.05 })
                        .collect();
                control.push(ControlSpec {
                    role: ControlRole::Vertical,
                    at_m: [0.5 * xmax, 0.5 * ymax],
                    sigma_m: 0.05,
                });
                Some(BlockSpec {
                    camera: Camera { k1: -5.0e-6, p1: 2.0e-6, ..rollei_p65() },
                    lines,
                    control,
                    check_points: if name == "hard36" { 24 } else { 8 },
                    tie_spacing_m: 40.0,
                    image_noise_px: 0.3,
                    terrain: Terrain::Waves { height_m: 0.0, amplitude_m: 3.0, wavelength_m: 700.0 },
                    ..base
                })
            }
            // The control-field flight of `habib2010_control` with a GNSS shift and drift per
            // strip (cm-level, as a float solution that changes between lines), estimated per
            // strip with the lever arm held at its surveyed value.
            "gnss_strip_errors" => Some(BlockSpec {
                lines: vec![ew(0.0, true), ew(185.0, false), ew(370.0, true), ew(555.0, false), ns(true), ns(false)],
                control: [[0.0, 0.0], [990.0, 0.0], [0.0, 555.0], [990.0, 555.0], [495.0, 277.5]]
                    .iter()
                    .map(|&at_m| ControlSpec { role: ControlRole::Full, at_m, sigma_m: 0.05 })
                    .collect(),
                nominal_lever_arm_m: [0.5, 0.5, 1.0],
                estimate_lever_arm: false,
                pos_position_sigma_m: 0.02,
                gnss_errors: Some(GnssErrorSpec {
                    strip_shift_m: vec![
                        [0.15, -0.10, 0.25],
                        [-0.12, 0.08, -0.20],
                        [0.05, 0.18, 0.30],
                        [-0.20, -0.05, 0.10],
                        [0.10, 0.10, -0.25],
                        [-0.08, -0.15, 0.20],
                    ],
                    strip_drift_m_per_s: vec![
                        [0.004, -0.003, 0.006],
                        [-0.002, 0.005, -0.004],
                        [0.003, 0.002, 0.005],
                        [-0.004, -0.002, 0.003],
                        [0.002, -0.004, -0.005],
                        [-0.003, 0.003, 0.004],
                    ],
                    ..Default::default()
                }),
                gnss_model: crate::adjust::model::GnssShift::StripDrift,
                ..base.clone()
            }),
            // The paper's block flown at two speeds (60 m/s low, 80 m/s high), the camera
            // exposing 17 ms after the POS event (≈ 1–1.4 m) and a flight-wide GNSS shift:
            // Δt and the shift are estimated with the lever arm held at its surveyed value.
            "gnss_event_delay" => {
                let mut lines =
                    vec![ew(0.0, true), ew(185.0, false), ew(370.0, true), ew(555.0, false), ns(true), ns(false)];
                for l in &mut lines {
                    l.speed_mps = Some(if l.height_m > 1000.0 { 80.0 } else { 60.0 });
                }
                Some(BlockSpec {
                    lines,
                    // A flight-wide shift is a shift of the whole block: full control fixes it.
                    control: [[0.0, 0.0], [990.0, 0.0], [0.0, 555.0], [990.0, 555.0], [495.0, 277.5]]
                        .iter()
                        .map(|&at_m| ControlSpec { role: ControlRole::Full, at_m, sigma_m: 0.05 })
                        .collect(),
                    nominal_lever_arm_m: [0.5, 0.5, 1.0],
                    estimate_lever_arm: false,
                    pos_position_sigma_m: 0.02,
                    gnss_errors: Some(GnssErrorSpec {
                        flight_shift_m: [0.12, -0.08, 0.15],
                        event_delay_s: 0.017,
                        ..Default::default()
                    }),
                    gnss_model: crate::adjust::model::GnssShift::Flight,
                    estimate_event_offset: true,
                    ..base.clone()
                })
            }
            // An oblique five-camera rig (one nadir, four at 45°: forward, back, left, right,
            // as the aerial industry's oblique systems) on one GNSS/INS: three strips at 800 m
            // in alternating directions and a cross strip, each camera with its own lens,
            // lever arm and boresight, nominal mounting a few cm and 0.1–0.3° off.
            "rig_oblique5" => {
                let obl = Camera { k1: -3.0e-6, ..Camera::pinhole(6000, 4000, 0.006, 80.0) };
                let rig = oblique_rig(&obl, 80.0);
                let lines = vec![
                    LineSpec::straight([0.0, 0.0], [1600.0, 0.0], 800.0, Some(200.0)),
                    LineSpec::straight([1600.0, 300.0], [0.0, 300.0], 800.0, Some(200.0)),
                    LineSpec::straight([0.0, 600.0], [1600.0, 600.0], 800.0, Some(200.0)),
                    LineSpec::straight([800.0, -500.0], [800.0, 1100.0], 1000.0, Some(250.0)),
                ];
                Some(BlockSpec {
                    camera: Camera { k1: -2.0e-6, ..Camera::pinhole(8000, 6000, 0.006, 70.0) },
                    camera_name: "nadir".into(),
                    lever_arm_m: [0.5, 0.3, 0.8],
                    boresight_deg: [0.3, -0.2, 180.5],
                    nominal_lever_arm_m: [0.45, 0.34, 0.77],
                    nominal_boresight_deg: [0.0, 0.0, 180.0],
                    rig,
                    lines,
                    terrain: Terrain::Waves { height_m: 0.0, amplitude_m: 8.0, wavelength_m: 900.0 },
                    control: vec![ControlSpec { role: ControlRole::Vertical, at_m: [800.0, 300.0], sigma_m: 0.05 }],
                    check_points: 60,
                    tie_spacing_m: 45.0,
                    image_noise_px: 0.5,
                    ..base
                })
            }
            // `rig_oblique5` small enough to render for the image stages' tests: the same five
            // cameras' mounts on 6000 × 4000 px, 50 mm lenses (rendered at `--scale 10`: 600 ×
            // 400 px), two opposite strips of 5 exposures at 300 m, 60 m apart along and 150 m
            // across, so that each oblique sees the ground the nadir camera sees from the next
            // exposures or the other strip (50 frames).
            "rendered_rig_oblique5" => {
                let obl = Camera { k1: -4.0e-6, ..Camera::pinhole(6000, 4000, 0.006, 50.0) };
                let rig = oblique_rig(&obl, 50.0);
                Some(BlockSpec {
                    camera: Camera { k1: -3.0e-6, ..Camera::pinhole(6000, 4000, 0.006, 50.0) },
                    camera_name: "nadir".into(),
                    lever_arm_m: [0.5, 0.3, 0.8],
                    boresight_deg: [0.3, -0.2, 180.5],
                    nominal_lever_arm_m: [0.45, 0.34, 0.77],
                    nominal_boresight_deg: [0.0, 0.0, 180.0],
                    rig,
                    lines: vec![
                        LineSpec::straight([0.0, 0.0], [240.0, 0.0], 300.0, Some(60.0)),
                        LineSpec::straight([240.0, 150.0], [0.0, 150.0], 300.0, Some(60.0)),
                    ],
                    terrain: Terrain::Waves { height_m: 0.0, amplitude_m: 4.0, wavelength_m: 400.0 },
                    control: vec![
                        ControlSpec { role: ControlRole::Full, at_m: [30.0, 20.0], sigma_m: 0.03 },
                        ControlSpec { role: ControlRole::Full, at_m: [210.0, 130.0], sigma_m: 0.03 },
                        ControlSpec { role: ControlRole::Vertical, at_m: [120.0, 75.0], sigma_m: 0.03 },
                    ],
                    check_points: 10,
                    tie_spacing_m: 20.0,
                    image_noise_px: 0.3,
                    ..base
                })
            }
            // A multispectral rig: five narrow-band cameras side by side, a few cm apart, all
            // nadir with boresights within a degree, on a drone at 120 m.
            "rig_multispectral" => {
                let band = Camera { k1: -1.0e-4, ..Camera::pinhole(1280, 960, 0.00375, 5.5) };
                let names = ["blue", "green", "red", "red_edge", "nir"];
                let rig = names[1..]
                    .iter()
                    .enumerate()
                    .map(|(i, name)| {
                        let k = i as f64 + 1.0;
                        let lever_arm_m = [0.02 * k, 0.015 * (k - 2.5), 0.05];
                        let boresight_deg = [0.3 * (k - 2.0), -0.2 * k + 0.4, 180.0 + 0.5 * (k - 2.0)];
                        RigCameraSpec {
                            name: (*name).into(),
                            camera: Camera { focal_mm: 5.5 + 0.02 * k, ..band.clone() },
                            lever_arm_m,
                            boresight_deg,
                            nominal_lever_arm_m: lever_arm_m,
                            nominal_boresight_deg: [0.0, 0.0, 180.0],
                        }
                    })
                    .collect();
                let lines = (0..4)
                    .map(|l| {
                        let y = l as f64 * 45.0;
                        let east = l % 2 == 0;
                        LineSpec {
                            start_m: if east { [0.0, y] } else { [300.0, y] },
                            end_m: if east { [300.0, y] } else { [0.0, y] },
                            height_m: 120.0,
                            spacing_m: Some(25.0),
                            speed_mps: None,
                        }
                    })
                    .collect();
                Some(BlockSpec {
                    camera: band,
                    camera_name: names[0].into(),
                    lever_arm_m: [0.0, -0.03, 0.05],
                    boresight_deg: [0.1, 0.2, 180.3],
                    nominal_lever_arm_m: [0.0, -0.03, 0.05],
                    nominal_boresight_deg: [0.0, 0.0, 180.0],
                    rig,
                    lines,
                    terrain: Terrain::Waves { height_m: 0.0, amplitude_m: 2.0, wavelength_m: 150.0 },
                    control: vec![ControlSpec { role: ControlRole::Vertical, at_m: [150.0, 70.0], sigma_m: 0.02 }],
                    check_points: 30,
                    tie_spacing_m: 10.0,
                    pos_position_sigma_m: 0.02,
                    pos_attitude_sigma_arcsec: 30.0,
                    image_noise_px: 0.5,
                    ..base
                })
            }
            "scale1000" | "scale5000" | "scale10000" => {
                let (nlines, per_line) = match name {
                    "scale1000" => (20, 50),
                    "scale5000" => (50, 100),
                    _ => (100, 100),
                };
                let length = (per_line - 1) as f64 * 198.0;
                let lines = (0..nlines)
                    .map(|l| {
                        let y = l as f64 * 185.0;
                        let east = l % 2 == 0;
                        LineSpec {
                            start_m: if east { [0.0, y] } else { [length, y] },
                            end_m: if east { [length, y] } else { [0.0, y] },
                            height_m: 550.0,
                            spacing_m: Some(198.0),
                            speed_mps: None,
                        }
                    })
                    .collect();
                Some(BlockSpec {
                    lines,
                    tie_spacing_m: 50.0,
                    check_points: 200,
                    control: vec![ControlSpec {
                        role: ControlRole::Vertical,
                        at_m: [length / 2.0, 92.5 * nlines as f64],
                        sigma_m: 0.1,
                    }],
                    ..base
                })
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dem_grid_reads_interpolates_and_rejects_bad_files() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("dem.asc");
        // z = 5 + 0.01 x + 0.02 y sampled at cell centres (x = 100 + 10 c, y = 200 + 10 r).
        let mut text = String::from("ncols 4\nnrows 3\nxllcorner 95\nyllcorner 195\ncellsize 10\nNODATA_value -9999\n");
        for r in (0..3).rev() {
            let row: Vec<String> = (0..4)
                .map(|c| format!("{}", 5.0 + 0.01 * (100.0 + 10.0 * c as f64) + 0.02 * (200.0 + 10.0 * r as f64)))
                .collect();
            text += &(row.join(" ") + "\n");
        }
        std::fs::write(&p, &text).unwrap();
        let g = DemGrid::read(&p).unwrap();
        for (x, y) in [(100.0, 200.0), (113.7, 211.2), (130.0, 220.0)] {
            assert!((g.height(x, y) - (5.0 + 0.01 * x + 0.02 * y)).abs() < 1e-9, "{x} {y}");
        }
        // Clamped outside.
        assert!((g.height(0.0, 200.0) - g.height(100.0, 200.0)).abs() < 1e-12);
        let mut spec = BlockSpec::preset("small").unwrap();
        spec.terrain = Terrain::Dem { path: "dem.asc".into(), grid: None };
        spec.resolve(d.path()).unwrap();
        assert!((spec.terrain.mean_height_m() - g.mean_m).abs() < 1e-12);
        std::fs::write(&p, "ncols 4\nnrows 3\ncellsize x\n").unwrap();
        assert!(DemGrid::read(&p).unwrap_err().to_string().contains("dem.asc:3"));
        std::fs::write(&p, "ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2 3\n").unwrap();
        assert!(DemGrid::read(&p).unwrap_err().to_string().contains("expected 4 heights"));
    }
}
