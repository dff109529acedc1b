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
}

impl Terrain {
    pub fn height(&self, x: f64, y: f64) -> f64 {
        match *self {
            Terrain::Flat { height_m } => height_m,
            Terrain::Waves { height_m, amplitude_m, wavelength_m } => {
                let k = std::f64::consts::TAU / wavelength_m;
                height_m + amplitude_m * (k * x).sin() * (k * y).cos()
            }
        }
    }
    pub fn mean_height_m(&self) -> f64 {
        match *self {
            Terrain::Flat { height_m } | Terrain::Waves { height_m, .. } => height_m,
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
}

pub const PRESETS: [&str; 7] =
    ["habib2010", "habib2010_control", "habib2010_one_direction", "small", "scale1000", "scale5000", "rendered_small"];

/// Rollei P-65 (paper section 4).
pub fn rollei_p65() -> Camera {
    Camera {
        width_px: 8984,
        height_px: 6732,
        pixel_size_mm: 0.006,
        focal_mm: 60.0,
        xp_mm: 0.0,
        yp_mm: 0.0,
        k1: 0.0,
        k2: 0.0,
        k3: 0.0,
        p1: 0.0,
        p2: 0.0,
    }
}

impl BlockSpec {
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
        };
        // E-W lines at 550 m: 6 exposures each (60% overlap → 198 m base), 185 m apart (50%
        // side lap); N-S lines at 1200 m in opposite directions over the same track (100% side
        // lap), 4 exposures each: 32 images as in the paper.
        let ew = |y: f64, east: bool| LineSpec {
            start_m: if east { [0.0, y] } else { [990.0, y] },
            end_m: if east { [990.0, y] } else { [0.0, y] },
            height_m: 550.0,
            spacing_m: None,
        };
        // The southbound line's exposures fall half a base from the northbound ones, as two
        // independent passes do.
        let ns = |north: bool| LineSpec {
            start_m: if north { [495.0, -369.0] } else { [495.0, 1139.5] },
            end_m: if north { [495.0, 924.0] } else { [495.0, -153.5] },
            height_m: 1200.0,
            spacing_m: None,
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
                    LineSpec { start_m: [0.0, 0.0], end_m: [594.0, 0.0], height_m: 550.0, spacing_m: None },
                    LineSpec { start_m: [594.0, 185.0], end_m: [0.0, 185.0], height_m: 550.0, spacing_m: None },
                    LineSpec { start_m: [297.0, -339.0], end_m: [297.0, 523.0], height_m: 1200.0, spacing_m: None },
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
            "scale1000" | "scale5000" => {
                let (nlines, per_line) = if name == "scale1000" { (20, 50) } else { (50, 100) };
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
