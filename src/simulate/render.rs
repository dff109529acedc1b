//! Renders the frames of a simulated block: every pixel is ray-cast onto the terrain and a
//! ground texture is sampled there, so that the image front end can be run on a block whose
//! truth is known exactly.
//!
//! * The ray of a sample at pixel position `(col, row)` is [`Camera::ray`]: distortion is
//!   applied exactly as the adjustment models it. Pixel `(c, r)` averages `n × n` sub-pixel
//!   rays at `(c + (i + ½)/n, r + (j + ½)/n)`, centred on the pixel centre `(c + ½, r + ½)`.
//! * Rays meet the terrain height field ([`Terrain::height`]) by fixed-point iteration
//!   `z = h(x, y)` from the mean-height plane (a contraction wherever the terrain slope times
//!   the tangent of the ray's off-nadir angle is below 1, where the intersection is unique),
//!   with a bisection between the planes of the lowest and highest terrain as the fallback;
//!   converged to 1 µm along the ray.
//! * The ground texture is procedural (gradient-noise octaves with sharp-edged blobs and
//!   disks in every octave, from 256 m down to 1.6 cm wavelength, deterministic from the
//!   block seed) or a photo mirrored over the ground (bilinear in a mip pyramid). Octaves
//!   shorter than two pixels' ground footprint (the frame's Nyquist wavelength) are left out and
//!   those up to four fade in, so a frame is a band-limited view of one fixed ground pattern at
//!   whatever scale it is flown; only the sharp edges of disks and targets reach beyond, and
//!   the sub-pixel rays average those.
//! * Every control and check point carries a signalised target centred exactly on its truth
//!   position: a black disk in a white ring (ring radius 2.5 × disk radius). Pixels near a
//!   target are sampled with at least 8 × 8 rays.
//! * Vignetting `1 − v·ρ²` (ρ = distance from the frame centre / half diagonal) and Gaussian
//!   sensor noise (σ in grey levels, deterministic per pixel) are added; frames are 8-bit grey.
//!
//! Frames are rendered one at a time (rows in parallel), encoded, written atomically and
//! dropped: peak memory is one frame whatever the number of frames.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use image::{GrayImage, ImageEncoder};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{BlockSpec, Simulated, Terrain};
use crate::geometry::{rotation_opk, Camera, CameraPose, Vec3};

/// Image file format of the rendered frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameFormat {
    Png,
    #[default]
    Jpeg,
    Tiff,
}

impl FrameFormat {
    pub fn extension(self) -> &'static str {
        match self {
            FrameFormat::Png => "png",
            FrameFormat::Jpeg => "jpg",
            FrameFormat::Tiff => "tif",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "png" => Some(FrameFormat::Png),
            "jpeg" | "jpg" => Some(FrameFormat::Jpeg),
            "tiff" | "tif" => Some(FrameFormat::Tiff),
            _ => None,
        }
    }
}

/// The ground texture.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum TextureSource {
    /// Multi-scale procedural texture, deterministic from the block seed.
    #[default]
    Procedural,
    /// Agricultural fields: parallel crop rows and orchard grids of 2–6 m period in fields of
    /// about 150 m, many of them aligned with one direction (a repetitive texture whose
    /// repetitions lie along epipolar lines), with field paths and a little growth variation.
    CropFields,
    /// Early-season near-infrared fields: the procedural texture at a fifth of its contrast and
    /// without its sharp-edged disks (a low-contrast texture).
    LowContrast,
    /// A shore: water (nearly uniform, with glints that differ from frame to frame) over part
    /// of the block and sand with fine periodic ripples over the rest.
    WaterSand,
    /// A photo (any format the `image` crate reads; used as grey), mirrored over the ground.
    Image {
        path: PathBuf,
        /// Ground size of one texture pixel (m); absent = half the finest ground pixel of the
        /// block (that of the lowest exposure).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        metres_per_px: Option<f64>,
    },
}

/// Rendering settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RenderOptions {
    /// Camera resolution divisor K: frames of `width/K × height/K` pixels of `K ×` the pixel
    /// size; focal length, principal point and distortion (mm) unchanged. Applied to the block
    /// before simulation by [`rendered_spec`] (default 1).
    pub scale: u32,
    pub format: FrameFormat,
    /// JPEG quality 1–100 (default 92).
    pub jpeg_quality: u8,
    /// Vignetting strength v: brightness `1 − v·ρ²` (default 0.25).
    pub vignetting: f64,
    /// σ of the sensor noise (grey levels, default 1.5).
    pub noise_sigma: f64,
    pub texture: TextureSource,
    /// Sub-pixel rays per pixel along each axis (default 3: 3 × 3 rays).
    pub supersampling: u32,
    /// Diameter of the black disk of a target in pixels at the lowest exposure (default 4).
    pub target_diameter_px: f64,
    /// Illumination change between frames (0 = none, default): each frame gets a gain of
    /// `1 ± 0.5·s`, a brightness gradient across it and drifting cloud shadows of depth up to
    /// `0.6·s`, all deterministic from the seed and the frame index.
    pub illumination_change: f64,
    /// Image metadata of a drone dialect written into every (JPEG) frame: the truth poses
    /// (`simulate::metadata`). Default none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub metadata: Option<super::metadata::MetadataDialect>,
    /// With airframe-attitude metadata (`sensefly`, DJI `Flight*`): the camera is turned by
    /// this angle (deg) about its optical axis in a mount fixed to the airframe, so the
    /// airframe's attitude differs from the camera's by it. Default 0.
    #[serde(skip_serializing_if = "is_zero")]
    pub mount_turn_deg: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            scale: 1,
            format: FrameFormat::Jpeg,
            jpeg_quality: 92,
            vignetting: 0.25,
            noise_sigma: 1.5,
            texture: TextureSource::Procedural,
            supersampling: 3,
            target_diameter_px: 4.0,
            illumination_change: 0.0,
            metadata: None,
            mount_turn_deg: 0.0,
        }
    }
}

impl RenderOptions {
    pub fn validate(&self) -> Result<()> {
        if self.scale == 0 {
            bail!("render scale must be ≥ 1");
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            bail!("jpeg_quality must be in 1–100, not {}", self.jpeg_quality);
        }
        if !(0.0..1.0).contains(&self.vignetting) {
            bail!("vignetting must be in [0, 1), not {}", self.vignetting);
        }
        if !(self.noise_sigma >= 0.0 && self.noise_sigma.is_finite()) {
            bail!("noise_sigma must be ≥ 0, not {}", self.noise_sigma);
        }
        if !(1..=16).contains(&self.supersampling) {
            bail!("supersampling must be in 1–16, not {}", self.supersampling);
        }
        if !(self.target_diameter_px > 0.0 && self.target_diameter_px.is_finite()) {
            bail!("target_diameter_px must be > 0, not {}", self.target_diameter_px);
        }
        if !(0.0..=1.0).contains(&self.illumination_change) {
            bail!("illumination_change must be in [0, 1], not {}", self.illumination_change);
        }
        if let TextureSource::Image { metres_per_px: Some(m), .. } = &self.texture {
            if !(*m > 0.0 && m.is_finite()) {
                bail!("texture metres_per_px must be > 0, not {m}");
            }
        }
        Ok(())
    }
}

/// The camera of frames rendered at resolution divisor `k` (see [`RenderOptions::scale`]).
pub fn scaled_camera(camera: &Camera, k: u32) -> Camera {
    Camera {
        width_px: camera.width_px / k,
        height_px: camera.height_px / k,
        pixel_size_mm: camera.pixel_size_mm * k as f64,
        ..camera.clone()
    }
}

/// The block as it is rendered: its camera scaled by `opts.scale`. Simulate this spec, so
/// that the POS, the control point observations (pixels of the scaled frames) and the
/// pipeline.toml all describe the frames that are written.
pub fn rendered_spec(spec: &BlockSpec, opts: &RenderOptions) -> Result<BlockSpec> {
    opts.validate()?;
    let camera = scaled_camera(&spec.camera, opts.scale);
    if !spec.rig.is_empty() && opts.metadata.is_some() {
        bail!("--metadata writes one camera's tags; block `{}` is a rig (render it without --metadata)", spec.name);
    }
    // Every camera of a rig at the same divisor.
    let rig = spec
        .rig
        .iter()
        .map(|c| super::spec::RigCameraSpec { camera: scaled_camera(&c.camera, opts.scale), ..c.clone() })
        .collect();
    if camera.width_px < 16 || camera.height_px < 16 {
        bail!(
            "scale {} leaves frames of {}×{} px (at least 16×16 needed)",
            opts.scale,
            camera.width_px,
            camera.height_px
        );
    }
    Ok(BlockSpec { camera, rig, ..spec.clone() })
}

// ---------------------------------------------------------------------------------------------
// Hashing and noise.

fn mix(mut z: u64) -> u64 {
    // splitmix64 finaliser
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn hash2(seed: u64, i: i64, j: i64) -> u64 {
    mix(mix(seed ^ (i as u64)) ^ (j as u64).rotate_left(32))
}

fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Standard normal deviate from a hash (Box–Muller).
fn gaussian(h: u64) -> f64 {
    let u1 = ((h >> 32) as f64 + 0.5) / 4_294_967_296.0;
    let u2 = (h & 0xFFFF_FFFF) as f64 / 4_294_967_296.0;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

const GRADIENTS: [(f64, f64); 8] = [
    (1.0, 0.0),
    (-1.0, 0.0),
    (0.0, 1.0),
    (0.0, -1.0),
    (std::f64::consts::FRAC_1_SQRT_2, std::f64::consts::FRAC_1_SQRT_2),
    (-std::f64::consts::FRAC_1_SQRT_2, std::f64::consts::FRAC_1_SQRT_2),
    (std::f64::consts::FRAC_1_SQRT_2, -std::f64::consts::FRAC_1_SQRT_2),
    (-std::f64::consts::FRAC_1_SQRT_2, -std::f64::consts::FRAC_1_SQRT_2),
];

/// 2-D gradient noise (Perlin), values in about [−0.7, 0.7].
fn gradient_noise(seed: u64, u: f64, v: f64) -> f64 {
    let (fi, fj) = (u.floor(), v.floor());
    let (fu, fv) = (u - fi, v - fj);
    let (i, j) = (fi as i64, fj as i64);
    let dot = |di: i64, dj: i64| {
        let g = GRADIENTS[(hash2(seed, i + di, j + dj) & 7) as usize];
        g.0 * (fu - di as f64) + g.1 * (fv - dj as f64)
    };
    let fade = |t: f64| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
    let (a, b) = (fade(fu), fade(fv));
    let x0 = dot(0, 0) + a * (dot(1, 0) - dot(0, 0));
    let x1 = dot(0, 1) + a * (dot(1, 1) - dot(0, 1));
    x0 + b * (x1 - x0)
}

fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

// ---------------------------------------------------------------------------------------------
// Textures.

/// One octave of the procedural texture.
struct Layer {
    wavelength_m: f64,
    /// Rotation by a random angle and division by the wavelength, then a random offset.
    cos_l: f64,
    sin_l: f64,
    offset: [f64; 2],
    seed: u64,
}

impl Layer {
    /// Value in [0, 1], mean ½: sharpened gradient noise with, in a third of the cells of a
    /// shifted lattice, a black or white disk (when `disks`).
    fn value(&self, x: f64, y: f64, disks: bool) -> f64 {
        let u = self.cos_l * x - self.sin_l * y + self.offset[0];
        let v = self.sin_l * x + self.cos_l * y + self.offset[1];
        if !disks {
            return smoothstep(0.5 + 1.8 * gradient_noise(self.seed, u, v));
        }
        let (cu, cv) = (u + 0.37, v + 0.61);
        let (ci, cj) = (cu.floor(), cv.floor());
        let h = hash2(self.seed ^ 0xD15C, ci as i64, cj as i64);
        if h & 0xFF < 85 {
            let rho = 0.12 + 0.18 * unit(mix(h));
            let cx = rho + (1.0 - 2.0 * rho) * unit(mix(h ^ 1));
            let cy = rho + (1.0 - 2.0 * rho) * unit(mix(h ^ 2));
            let (du, dv) = (cu - ci - cx, cv - cj - cy);
            if du * du + dv * dv < rho * rho {
                return if (h >> 60) & 1 == 0 { 0.0 } else { 1.0 };
            }
        }
        smoothstep(0.5 + 1.8 * gradient_noise(self.seed, u, v))
    }
}

struct Procedural {
    /// Coarse to fine.
    layers: Vec<Layer>,
    /// Contrast of the octaves' sum around mid-grey.
    amplitude: f64,
    /// Sharp-edged disks in the octaves.
    disks: bool,
}

impl Procedural {
    const COARSEST_M: f64 = 256.0;
    const OCTAVES: usize = 15;
    const AMPLITUDE: f64 = 0.17;

    /// The low-contrast variant: a fifth of the contrast, no disks.
    fn low_contrast(seed: u64) -> Self {
        Self { amplitude: 0.2 * Self::AMPLITUDE, disks: false, ..Self::new(seed) }
    }

    fn new(seed: u64) -> Self {
        let layers = (0..Self::OCTAVES)
            .map(|k| {
                let s = mix(seed ^ 0x7E47_0000 ^ k as u64);
                let wavelength_m = Self::COARSEST_M / (1u64 << k) as f64;
                let ang = std::f64::consts::TAU * unit(mix(s ^ 11));
                Layer {
                    wavelength_m,
                    cos_l: ang.cos() / wavelength_m,
                    sin_l: ang.sin() / wavelength_m,
                    offset: [1000.0 * unit(mix(s ^ 12)), 1000.0 * unit(mix(s ^ 13))],
                    seed: s,
                }
            })
            .collect();
        Self { layers, amplitude: Self::AMPLITUDE, disks: true }
    }

    /// Albedo at `(x, y)` seen with a low-pass cut-off at wavelength `cutoff_m`.
    fn albedo(&self, x: f64, y: f64, cutoff_m: f64) -> f64 {
        let mut g = 0.0;
        for l in &self.layers {
            let w = smoothstep(l.wavelength_m / cutoff_m - 1.0);
            if w <= 0.0 {
                break;
            }
            g += w * (l.value(x, y, self.disks) - 0.5);
        }
        0.06 + 0.88 * (0.5 + self.amplitude * g).clamp(0.0, 1.0)
    }
}

/// Weight of a periodic pattern of wavelength `period_m` under the low-pass cut-off
/// `cutoff_m`: 0 at or below the cut-off, 1 from twice it (as the procedural octaves fade).
fn band_weight(period_m: f64, cutoff_m: f64) -> f64 {
    smoothstep(period_m / cutoff_m - 1.0)
}

/// Nearest and second-nearest site of a jittered lattice of spacing `cell_m` (a Voronoi
/// partition): the nearest site's lattice cell hash and the distance of `(x, y)` to the
/// border between the two sites (m).
fn voronoi(seed: u64, x: f64, y: f64, cell_m: f64) -> (u64, f64) {
    let (fi, fj) = ((x / cell_m).floor() as i64, (y / cell_m).floor() as i64);
    let mut best: [(f64, u64, [f64; 2]); 2] = [(f64::INFINITY, 0, [0.0; 2]); 2];
    for di in -1..=1 {
        for dj in -1..=1 {
            let (i, j) = (fi + di, fj + dj);
            let h = hash2(seed, i, j);
            let sx = (i as f64 + 0.15 + 0.7 * unit(mix(h ^ 1))) * cell_m;
            let sy = (j as f64 + 0.15 + 0.7 * unit(mix(h ^ 2))) * cell_m;
            let d2 = (x - sx).powi(2) + (y - sy).powi(2);
            if d2 < best[0].0 {
                best[1] = best[0];
                best[0] = (d2, h, [sx, sy]);
            } else if d2 < best[1].0 {
                best[1] = (d2, h, [sx, sy]);
            }
        }
    }
    let (a, b) = (best[0].2, best[1].2);
    let sep = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt().max(1e-9);
    (best[0].1, (best[1].0 - best[0].0) / (2.0 * sep))
}

/// Crop rows and orchards in fields (see [`TextureSource::CropFields`]).
struct CropFields {
    seed: u64,
    /// Growth variation inside a field.
    growth: Procedural,
    /// The direction most fields are aligned with (rad).
    dominant_rad: f64,
}

impl CropFields {
    const FIELD_M: f64 = 150.0;
    const PATH_HALF_WIDTH_M: f64 = 1.2;

    fn new(seed: u64) -> Self {
        let s = mix(seed ^ 0xC209_F1E1);
        Self { seed: s, growth: Procedural::low_contrast(s ^ 3), dominant_rad: std::f64::consts::PI * unit(mix(s ^ 4)) }
    }

    fn albedo(&self, x: f64, y: f64, cutoff_m: f64) -> f64 {
        let (h, border_m) = voronoi(self.seed, x, y, Self::FIELD_M);
        let growth = self.growth.albedo(x, y, cutoff_m.max(4.0)) - 0.5;
        // Paths between fields: a light band, blurred to the cut-off.
        let path = 1.0 - smoothstep((border_m - Self::PATH_HALF_WIDTH_M) / cutoff_m.max(0.3) + 0.5);
        let kind = unit(mix(h ^ 10));
        // Most fields run with the dominant direction or across it; some at any angle.
        let angle = if unit(mix(h ^ 11)) < 0.75 {
            let across = if unit(mix(h ^ 12)) < 0.5 { 0.0 } else { std::f64::consts::FRAC_PI_2 };
            self.dominant_rad + across + 0.05 * (unit(mix(h ^ 13)) - 0.5)
        } else {
            std::f64::consts::PI * unit(mix(h ^ 13))
        };
        let period_m = 2.0 + 4.0 * unit(mix(h ^ 14));
        let base = 0.25 + 0.45 * unit(mix(h ^ 15));
        let contrast = 0.12 + 0.2 * unit(mix(h ^ 16));
        let (c, s) = (angle.cos(), angle.sin());
        let (u, v) = (c * x + s * y, -s * x + c * y);
        let tau = std::f64::consts::TAU;
        let pattern = if kind < 0.55 {
            // Rows: a raised cosine with its second harmonic (narrow dark furrows).
            let p = u / period_m + unit(mix(h ^ 17));
            band_weight(period_m, cutoff_m) * 0.5 * (tau * p).cos()
                + band_weight(0.5 * period_m, cutoff_m) * 0.2 * (2.0 * tau * p).cos()
        } else if kind < 0.75 {
            // An orchard: trees on a square grid.
            let (pu, pv) = (u / period_m, v / period_m);
            band_weight(period_m, cutoff_m) * 0.6 * (tau * pu).cos() * (tau * pv).cos()
        } else {
            0.0
        };
        let field = base + contrast * pattern + 0.6 * growth;
        let g = (1.0 - path) * field + path * 0.8;
        0.04 + 0.92 * g.clamp(0.0, 1.0)
    }
}

/// A shore of water and rippled sand (see [`TextureSource::WaterSand`]).
struct WaterSand {
    seed: u64,
    sand: Procedural,
}

impl WaterSand {
    fn new(seed: u64) -> Self {
        let s = mix(seed ^ 0x5A4D_0000);
        Self { seed: s, sand: Procedural::low_contrast(s ^ 1) }
    }

    /// Signed distance-like coast function: negative on the water.
    fn coast(&self, x: f64, y: f64) -> f64 {
        let a = 2.0 * std::f64::consts::PI * unit(mix(self.seed ^ 7));
        (a.cos() * x + a.sin() * y) - 150.0 + 120.0 * gradient_noise(self.seed ^ 9, x / 400.0, y / 400.0)
    }

    fn albedo(&self, x: f64, y: f64, cutoff_m: f64, frame: u64) -> f64 {
        let shore = smoothstep(self.coast(x, y) / cutoff_m.max(1.0) + 0.5);
        // Water: dark, nearly uniform, with glints that move from frame to frame.
        let cell = 3.0;
        let (ci, cj) = ((x / cell).floor() as i64, (y / cell).floor() as i64);
        let gh = hash2(self.seed ^ mix(frame ^ 0x61), ci, cj);
        let glint = if gh & 0xFF < 6 && cutoff_m < 2.0 * cell { 0.35 * band_weight(2.0 * cell, cutoff_m) } else { 0.0 };
        let water = 0.1 + 0.02 * gradient_noise(self.seed ^ 5, x / 60.0, y / 60.0) + glint;
        // Sand: bright, fine wind ripples (2–3 m) with a wavy crest line, little else.
        let a = unit(mix(self.seed ^ 11)) * std::f64::consts::PI;
        let (c, s) = (a.cos(), a.sin());
        let period_m = 2.5;
        let u = c * x + s * y + 3.0 * gradient_noise(self.seed ^ 13, x / 25.0, y / 25.0);
        let ripple = band_weight(period_m, cutoff_m) * 0.06 * (std::f64::consts::TAU * u / period_m).cos();
        let sand = 0.62 + ripple + 0.5 * (self.sand.albedo(x, y, cutoff_m) - 0.5);
        let g = (1.0 - shore) * water + shore * sand;
        0.04 + 0.92 * g.clamp(0.0, 1.0)
    }
}

/// Per-frame illumination (see [`RenderOptions::illumination_change`]).
struct Illumination {
    gain: f64,
    gradient: [f64; 2],
    shadow_depth: f64,
    /// Ground offset of the cloud-shadow field for this frame (wind drift, m).
    drift_m: [f64; 2],
    seed: u64,
}

impl Illumination {
    fn new(seed: u64, frame: usize, strength: f64) -> Self {
        let h = mix(seed ^ 0x111D ^ mix(frame as u64));
        let wind = 2.0 * std::f64::consts::PI * unit(mix(seed ^ 0x3D));
        let drift = 35.0 * frame as f64;
        Self {
            gain: 1.0 + 0.5 * strength * (2.0 * unit(mix(h ^ 1)) - 1.0),
            gradient: [
                0.3 * strength * (2.0 * unit(mix(h ^ 2)) - 1.0),
                0.3 * strength * (2.0 * unit(mix(h ^ 3)) - 1.0),
            ],
            shadow_depth: 0.6 * strength,
            drift_m: [drift * wind.cos(), drift * wind.sin()],
            seed: mix(seed ^ 0xC10D),
        }
    }

    /// Factor on the albedo at ground `(x, y)` seen at frame position `rho` (−1…1 per axis).
    fn factor(&self, x: f64, y: f64, rho: [f64; 2]) -> f64 {
        let cloud = gradient_noise(self.seed, (x - self.drift_m[0]) / 250.0, (y - self.drift_m[1]) / 250.0);
        let shadow = 1.0 - self.shadow_depth * smoothstep(4.0 * cloud);
        self.gain * (1.0 + self.gradient[0] * rho[0] + self.gradient[1] * rho[1]) * shadow
    }
}

/// A grey photo and its 2× box-filtered reductions, mirrored over the ground.
struct Photo {
    levels: Vec<(u32, u32, Vec<f32>)>,
    metres_per_px: f64,
}

impl Photo {
    fn load(path: &Path, metres_per_px: f64) -> Result<Self> {
        let img = image::ImageReader::open(path)
            .with_context(|| format!("texture {}", path.display()))?
            .with_guessed_format()
            .with_context(|| format!("texture {}", path.display()))?
            .decode()
            .with_context(|| format!("texture {}: cannot decode", path.display()))?
            .to_luma32f();
        let (w, h) = img.dimensions();
        if w < 2 || h < 2 {
            bail!("texture {}: {w}×{h} px is too small", path.display());
        }
        let mut levels = vec![(w, h, img.into_raw())];
        while levels.len() < 12 {
            let (w, h, px) = levels.last().expect("one level");
            if *w < 8 || *h < 8 {
                break;
            }
            let (nw, nh) = (w / 2, h / 2);
            let mut out = vec![0f32; (nw * nh) as usize];
            for r in 0..nh as usize {
                for c in 0..nw as usize {
                    let at = |rr: usize, cc: usize| px[rr * *w as usize + cc];
                    out[r * nw as usize + c] = 0.25
                        * (at(2 * r, 2 * c) + at(2 * r, 2 * c + 1) + at(2 * r + 1, 2 * c) + at(2 * r + 1, 2 * c + 1));
                }
            }
            levels.push((nw, nh, out));
        }
        Ok(Self { levels, metres_per_px })
    }

    fn albedo(&self, x: f64, y: f64, cutoff_m: f64) -> f64 {
        // Texels of about half the cut-off wavelength.
        let l = ((0.5 * cutoff_m / self.metres_per_px).log2().floor().max(0.0) as usize).min(self.levels.len() - 1);
        let (w, h, px) = &self.levels[l];
        let texel = self.metres_per_px * (1u64 << l) as f64;
        // Texture rows run south (ground y north), pixel centres at +0.5.
        let (u, v) = (x / texel - 0.5, -y / texel - 0.5);
        let (fu, fv) = (u.floor(), v.floor());
        let (a, b) = (u - fu, v - fv);
        let mirror = |i: i64, n: u32| -> usize {
            let n = n as i64;
            let p = i.rem_euclid(2 * n);
            (if p >= n { 2 * n - 1 - p } else { p }) as usize
        };
        let (c0, c1) = (mirror(fu as i64, *w), mirror(fu as i64 + 1, *w));
        let (r0, r1) = (mirror(fv as i64, *h), mirror(fv as i64 + 1, *h));
        let at = |r: usize, c: usize| px[r * *w as usize + c] as f64;
        let top = at(r0, c0) + a * (at(r0, c1) - at(r0, c0));
        let bot = at(r1, c0) + a * (at(r1, c1) - at(r1, c0));
        0.04 + 0.92 * (top + b * (bot - top)).clamp(0.0, 1.0)
    }
}

enum Texture {
    Procedural(Procedural),
    CropFields(CropFields),
    WaterSand(WaterSand),
    Photo(Photo),
}

impl Texture {
    /// Albedo at ground `(x, y)` in frame `frame` (only water glints depend on it).
    fn albedo(&self, x: f64, y: f64, cutoff_m: f64, frame: u64) -> f64 {
        match self {
            Texture::Procedural(p) => p.albedo(x, y, cutoff_m),
            Texture::CropFields(p) => p.albedo(x, y, cutoff_m),
            Texture::WaterSand(p) => p.albedo(x, y, cutoff_m, frame),
            Texture::Photo(p) => p.albedo(x, y, cutoff_m),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Terrain intersection.

/// Lowest and highest terrain height.
pub fn terrain_height_range(t: &Terrain) -> (f64, f64) {
    t.height_range()
}

/// Distance along the unit ray `o + t·u` to the terrain; `None` when the ray does not go
/// down or starts below the terrain. `t0` is a starting guess (else the mean-height plane).
pub fn intersect_terrain(terrain: &Terrain, o: &Vec3, u: &Vec3, t0: Option<f64>) -> Option<f64> {
    if u[2] > -1e-9 {
        return None;
    }
    let (zmin, zmax) = terrain_height_range(terrain);
    let down = -u[2];
    let (t_top, t_bot) = ((o[2] - zmax) / down, (o[2] - zmin) / down);
    if t_bot <= 0.0 {
        return None;
    }
    let t_top = t_top.max(0.0);
    let mut t = t0.unwrap_or((o[2] - terrain.mean_height_m()) / down).clamp(t_top, t_bot);
    const TOL_M: f64 = 1e-6;
    for _ in 0..50 {
        let p = o + u * t;
        let tn = (o[2] - terrain.height(p[0], p[1])) / down;
        if (tn - t).abs() < TOL_M {
            return Some(tn);
        }
        t = tn;
    }
    // Not a contraction here: bisect f(t) = z(t) − h(x(t), y(t)) between the planes of the
    // highest (f ≥ 0) and lowest terrain (f ≤ 0).
    let f = |t: f64| {
        let p = o + u * t;
        p[2] - terrain.height(p[0], p[1])
    };
    let (mut lo, mut hi) = (t_top, t_bot);
    if f(lo) < 0.0 {
        return None;
    }
    while hi - lo > TOL_M {
        let mid = 0.5 * (lo + hi);
        if f(mid) >= 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(0.5 * (lo + hi))
}

// ---------------------------------------------------------------------------------------------
// The renderer.

/// One rendered frame. The renderer counts frames alive (see [`Renderer::peak_live_frames`]).
pub struct Frame {
    /// POS image name.
    pub image: String,
    pub pixels: GrayImage,
    live: Arc<LiveCounter>,
}

impl Drop for Frame {
    fn drop(&mut self) {
        self.live.live.fetch_sub(1, Ordering::SeqCst);
    }
}

#[derive(Default)]
struct LiveCounter {
    live: AtomicUsize,
    peak: AtomicUsize,
}

/// What [`Renderer::write_frames`] wrote.
#[derive(Clone, Debug, Serialize)]
pub struct RenderSummary {
    pub frames: usize,
    pub width_px: u32,
    pub height_px: u32,
    pub bytes: u64,
    pub seconds: f64,
    pub target_disk_radius_m: f64,
    pub target_ring_radius_m: f64,
}

/// Renders the frames of a simulated block (its truth cameras and poses).
pub struct Renderer {
    /// The block's cameras, the reference first (a rig's every camera).
    cameras: Vec<Camera>,
    /// Index into `cameras` of each frame's camera.
    frame_camera: Vec<usize>,
    poses: Vec<CameraPose>,
    names: Vec<String>,
    terrain: Terrain,
    /// Ground x, y of every control and check point.
    targets: Vec<[f64; 2]>,
    disk_radius_m: f64,
    ring_radius_m: f64,
    texture: Texture,
    seed: u64,
    opts: RenderOptions,
    live: Arc<LiveCounter>,
    metadata: Option<super::metadata::BlockMetadata>,
}

/// Ring radius of a target over its black-disk radius.
pub const TARGET_RING_RATIO: f64 = 2.5;

/// The shortest texture wavelength a frame shows, in pixels: octaves fade in from here to twice
/// this (see [`Procedural::albedo`]).
pub const NYQUIST_PX: f64 = 2.0;

impl Renderer {
    /// A renderer for `sim` (simulated from [`rendered_spec`]: the frames have the pixels of
    /// `sim.truth.camera`). Loads an image texture.
    pub fn new(sim: &Simulated, opts: &RenderOptions) -> Result<Self> {
        opts.validate()?;
        let camera = sim.truth.camera.clone();
        let (cameras, frame_camera) = if sim.truth.cameras.is_empty() {
            (vec![camera.clone()], vec![0; sim.truth.images.len()])
        } else {
            let cams = &sim.truth.cameras;
            let of = sim
                .truth
                .images
                .iter()
                .map(|t| {
                    cams.iter()
                        .position(|c| c.camera == t.camera)
                        .with_context(|| format!("frame `{}`: camera `{}` is not in the truth", t.image, t.camera))
                })
                .collect::<Result<Vec<usize>>>()?;
            (cams.iter().map(|c| c.calibration.clone()).collect(), of)
        };
        let poses: Vec<CameraPose> = sim
            .truth
            .images
            .iter()
            .map(|t| {
                let opk = Vec3::new(t.opk_deg[0].to_radians(), t.opk_deg[1].to_radians(), t.opk_deg[2].to_radians());
                CameraPose { center_m: Vec3::from(t.center_m), cam_to_ground: rotation_opk(&opk) }
            })
            .collect();
        let names = sim.truth.images.iter().map(|t| t.image.clone()).collect();
        let terrain = sim.spec.terrain.clone();
        let targets =
            sim.truth.points.iter().filter(|p| p.role != "tie").map(|p| [p.position_m[0], p.position_m[1]]).collect();
        // Ground pixel of the lowest exposure.
        let lowest = poses.iter().map(|p| p.center_m[2] - terrain.mean_height_m()).fold(f64::INFINITY, f64::min);
        let gsd_min = if lowest.is_finite() && lowest > 0.0 {
            lowest * camera.pixel_size_mm / camera.focal_mm
        } else {
            camera.pixel_size_mm / camera.focal_mm
        };
        let disk_radius_m = 0.5 * opts.target_diameter_px * gsd_min;
        let texture = match &opts.texture {
            TextureSource::Procedural => Texture::Procedural(Procedural::new(sim.truth.seed)),
            TextureSource::LowContrast => Texture::Procedural(Procedural::low_contrast(sim.truth.seed)),
            TextureSource::CropFields => Texture::CropFields(CropFields::new(sim.truth.seed)),
            TextureSource::WaterSand => Texture::WaterSand(WaterSand::new(sim.truth.seed)),
            TextureSource::Image { path, metres_per_px } => {
                Texture::Photo(Photo::load(path, metres_per_px.unwrap_or(0.5 * gsd_min))?)
            }
        };
        Ok(Self {
            cameras,
            frame_camera,
            poses,
            names,
            terrain,
            targets,
            disk_radius_m,
            ring_radius_m: TARGET_RING_RATIO * disk_radius_m,
            texture,
            seed: sim.truth.seed,
            opts: opts.clone(),
            live: Arc::new(LiveCounter::default()),
            metadata: opts
                .metadata
                .map(|d| {
                    super::metadata::BlockMetadata::new(sim, d, opts.format)
                        .map(|m| m.with_mount_turn(opts.mount_turn_deg))
                })
                .transpose()?,
        })
    }

    pub fn len(&self) -> usize {
        self.poses.len()
    }
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }
    /// The reference camera (a single-camera block's one camera).
    pub fn camera(&self) -> &Camera {
        &self.cameras[0]
    }
    /// The camera of frame `i`.
    pub fn frame_camera(&self, i: usize) -> &Camera {
        &self.cameras[self.frame_camera[i]]
    }
    pub fn pose(&self, i: usize) -> &CameraPose {
        &self.poses[i]
    }
    /// Black-disk and white-ring radii of the targets (m).
    pub fn target_radii_m(&self) -> (f64, f64) {
        (self.disk_radius_m, self.ring_radius_m)
    }
    /// File name of frame `i`: the POS image name with the format's extension.
    pub fn file_name(&self, i: usize) -> String {
        format!("{}.{}", self.names[i], self.opts.format.extension())
    }
    /// The most frames that were alive at once.
    pub fn peak_live_frames(&self) -> usize {
        self.live.peak.load(Ordering::SeqCst)
    }

    /// Albedo of the ground at `(x, y)`, targets included.
    fn albedo(&self, targets: &[[f64; 2]], x: f64, y: f64, cutoff_m: f64, frame: u64) -> f64 {
        for t in targets {
            let d2 = (x - t[0]).powi(2) + (y - t[1]).powi(2);
            if d2 < self.ring_radius_m * self.ring_radius_m {
                return if d2 < self.disk_radius_m * self.disk_radius_m { 0.03 } else { 0.97 };
            }
        }
        self.texture.albedo(x, y, cutoff_m, frame)
    }

    /// Renders frame `i` (rows in parallel).
    pub fn render(&self, i: usize) -> Frame {
        let cam = self.frame_camera(i);
        let pose = &self.poses[i];
        let (w, h) = (cam.width_px, cam.height_px);
        // Targets that can show in this frame.
        let margin = 10.0;
        let targets: Vec<[f64; 2]> = self
            .targets
            .iter()
            .filter(|t| {
                let g = Vec3::new(t[0], t[1], self.terrain.height(t[0], t[1]));
                cam.project(&pose.center_m, &pose.cam_to_ground, &g)
                    .is_some_and(|(c, r)| c > -margin && r > -margin && c < w as f64 + margin && r < h as f64 + margin)
            })
            .copied()
            .collect();
        let n = self.opts.supersampling as usize;
        let ps_over_f = cam.pixel_size_mm / cam.focal_mm;
        let half_diag2 = (w as f64 / 2.0).powi(2) + (h as f64 / 2.0).powi(2);
        let noise_seed = mix(self.seed ^ 0x4E01_5E00) ^ mix(i as u64);
        let o = pose.center_m;
        let light = (self.opts.illumination_change > 0.0)
            .then(|| Illumination::new(self.seed, i, self.opts.illumination_change));
        let mut pixels = vec![0u8; w as usize * h as usize];
        pixels.par_chunks_mut(w as usize).enumerate().for_each(|(row, line)| {
            for (col, px) in line.iter_mut().enumerate() {
                let (cc, rc) = (col as f64 + 0.5, row as f64 + 0.5);
                let u = cam.ray(&pose.cam_to_ground, cc, rc);
                let mut light_factor = 1.0;
                let albedo = match intersect_terrain(&self.terrain, &o, &u, None) {
                    None => 0.9,
                    Some(t) => {
                        let g = o + u * t;
                        if let Some(l) = &light {
                            let rho = [2.0 * cc / w as f64 - 1.0, 2.0 * rc / h as f64 - 1.0];
                            light_factor = l.factor(g[0], g[1], rho);
                        }
                        let footprint = t * ps_over_f;
                        // Band-limited at the frame's Nyquist wavelength (two pixels), whatever `n`: averaging
                        // sub-samples is a box filter, which passes much of what lies beyond Nyquist;
                        // that content aliased and pulled the tie points off (boresight ω +8.5″ at 3 × 3
                        // with a one-pixel cut-off, +1.9″ at 1 × 1).
                        let cutoff = NYQUIST_PX * footprint;
                        let reach = self.ring_radius_m + 2.0 * footprint;
                        let near_target =
                            targets.iter().any(|q| (g[0] - q[0]).powi(2) + (g[1] - q[1]).powi(2) < reach * reach);
                        let m = if near_target { n.max(8) } else { n };
                        let mut sum = 0.0;
                        for j in 0..m {
                            for k in 0..m {
                                let (c, r) = (
                                    col as f64 + (k as f64 + 0.5) / m as f64,
                                    row as f64 + (j as f64 + 0.5) / m as f64,
                                );
                                let us = cam.ray(&pose.cam_to_ground, c, r);
                                sum += match intersect_terrain(&self.terrain, &o, &us, Some(t)) {
                                    Some(ts) => {
                                        let gs = o + us * ts;
                                        self.albedo(&targets, gs[0], gs[1], cutoff, i as u64)
                                    }
                                    None => 0.9,
                                };
                            }
                        }
                        sum / (m * m) as f64
                    }
                };
                let rho2 = ((cc - w as f64 / 2.0).powi(2) + (rc - h as f64 / 2.0).powi(2)) / half_diag2;
                let mut dn = 255.0 * albedo * light_factor * (1.0 - self.opts.vignetting * rho2);
                if self.opts.noise_sigma > 0.0 {
                    dn += self.opts.noise_sigma * gaussian(hash2(noise_seed, row as i64, col as i64));
                }
                *px = dn.round().clamp(0.0, 255.0) as u8;
            }
        });
        let live = self.live.live.fetch_add(1, Ordering::SeqCst) + 1;
        self.live.peak.fetch_max(live, Ordering::SeqCst);
        Frame {
            image: self.names[i].clone(),
            pixels: GrayImage::from_raw(w, h, pixels).expect("buffer of w × h"),
            live: self.live.clone(),
        }
    }

    /// Encodes a frame in the configured format.
    pub fn encode(&self, frame: &Frame) -> Result<Vec<u8>> {
        let (w, h) = frame.pixels.dimensions();
        let raw = frame.pixels.as_raw();
        let ct = image::ExtendedColorType::L8;
        let mut out = Vec::new();
        match self.opts.format {
            FrameFormat::Png => image::codecs::png::PngEncoder::new(&mut out).write_image(raw, w, h, ct)?,
            FrameFormat::Jpeg => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, self.opts.jpeg_quality)
                .write_image(raw, w, h, ct)?,
            FrameFormat::Tiff => {
                let mut cur = std::io::Cursor::new(&mut out);
                image::codecs::tiff::TiffEncoder::new(&mut cur).write_image(raw, w, h, ct)?
            }
        }
        Ok(out)
    }

    /// Renders every frame into `dir/<image>.<ext>`, one at a time: render, encode, write
    /// atomically, drop. `on_frame(i, path)` is called after frame `i` is written.
    pub fn write_frames(&self, dir: &Path, mut on_frame: impl FnMut(usize, &Path)) -> Result<RenderSummary> {
        let start = std::time::Instant::now();
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        // A frame of an earlier render in another format would be a second frame of the same
        // POS image.
        for name in &self.names {
            for ext in crate::frontend::ingest::FRAME_EXTENSIONS {
                let stale = dir.join(format!("{name}.{ext}"));
                if ext != self.opts.format.extension() && stale.is_file() {
                    std::fs::remove_file(&stale).with_context(|| format!("removing {}", stale.display()))?;
                }
            }
        }
        let mut bytes = 0u64;
        for i in 0..self.len() {
            let frame = self.render(i);
            let encoded = self.encode(&frame)?;
            let encoded = match &self.metadata {
                Some(m) => m.embed(i, &encoded)?,
                None => encoded,
            };
            drop(frame);
            let path = dir.join(self.file_name(i));
            crate::io::write_atomic(&path, &encoded).with_context(|| format!("writing {}", path.display()))?;
            bytes += encoded.len() as u64;
            on_frame(i, &path);
        }
        Ok(RenderSummary {
            frames: self.len(),
            width_px: self.camera().width_px,
            height_px: self.camera().height_px,
            bytes,
            seconds: start.elapsed().as_secs_f64(),
            target_disk_radius_m: self.disk_radius_m,
            target_ring_radius_m: self.ring_radius_m,
        })
    }
}

/// The folder of the rendered frames inside a block folder.
pub const FRAMES_DIR: &str = "frames";

/// Writes a rendered block to `dir`: pos.csv, control.csv, control_observations.csv,
/// pipeline.toml (reading `frames/`), truth.json, render.json (the options and target radii)
/// and the frames. `sim` must come from [`rendered_spec`] with the same options.
pub fn write_rendered_block(
    sim: &Simulated,
    opts: &RenderOptions,
    dir: &Path,
    on_frame: impl FnMut(usize, &Path),
) -> Result<RenderSummary> {
    let renderer = Renderer::new(sim, opts)?;
    sim.write_with_frames(dir, Some(FRAMES_DIR)).with_context(|| format!("writing {}", dir.display()))?;
    let summary = renderer.write_frames(&dir.join(FRAMES_DIR), on_frame)?;
    let info = serde_json::json!({
        "options": opts,
        "target_disk_radius_m": summary.target_disk_radius_m,
        "target_ring_radius_m": summary.target_ring_radius_m,
        "width_px": summary.width_px,
        "height_px": summary.height_px,
    });
    crate::io::write_atomic(&dir.join("render.json"), &serde_json::to_vec_pretty(&info)?)?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simulate::simulate;

    fn tiny(scale: u32) -> (Simulated, RenderOptions) {
        let opts = RenderOptions { scale, noise_sigma: 0.0, vignetting: 0.0, ..Default::default() };
        let spec = rendered_spec(&BlockSpec::preset("rendered_small").unwrap(), &opts).unwrap();
        (simulate(&spec), opts)
    }

    #[test]
    fn render_intersection_converges_on_waves() {
        let t = Terrain::Waves { height_m: 10.0, amplitude_m: 5.0, wavelength_m: 600.0 };
        let o = Vec3::new(100.0, 50.0, 1200.0);
        for u in [Vec3::new(0.0, 0.0, -1.0), Vec3::new(0.4, -0.3, -1.0).normalize()] {
            let s = intersect_terrain(&t, &o, &u, None).unwrap();
            let p = o + u * s;
            assert!((p[2] - t.height(p[0], p[1])).abs() < 1e-5, "{p:?}");
        }
        // Steep waves (no contraction) go through bisection.
        let steep = Terrain::Waves { height_m: 0.0, amplitude_m: 50.0, wavelength_m: 20.0 };
        let u = Vec3::new(0.7, 0.1, -0.5).normalize();
        let s = intersect_terrain(&steep, &o, &u, None).unwrap();
        let p = o + u * s;
        assert!((p[2] - steep.height(p[0], p[1])).abs() < 1e-3, "{p:?}");
        assert!(intersect_terrain(&t, &o, &Vec3::new(0.0, 0.0, 1.0), None).is_none());
    }

    #[test]
    fn render_scaled_camera_keeps_iop_in_mm() {
        let c = scaled_camera(&BlockSpec::preset("rendered_small").unwrap().camera, 10);
        assert_eq!((c.width_px, c.height_px), (898, 673));
        assert!((c.pixel_size_mm - 0.06).abs() < 1e-15 && c.focal_mm == 60.0 && c.k1 == -5.0e-6);
        assert!(rendered_spec(
            &BlockSpec::preset("small").unwrap(),
            &RenderOptions { scale: 1000, ..Default::default() }
        )
        .is_err());
    }

    #[test]
    fn render_frames_stream_one_at_a_time_and_reproduce() {
        let (sim, opts) = tiny(40);
        let opts = RenderOptions { noise_sigma: 2.0, vignetting: 0.3, format: FrameFormat::Png, ..opts };
        let r = Renderer::new(&sim, &opts).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut seen = Vec::new();
        let names: Vec<String> = (0..r.len()).map(|i| r.file_name(i)).collect();
        let s = r
            .write_frames(dir.path(), |i, p| {
                // Frame i is on disk before frame i + 1 is rendered.
                assert!(p.exists());
                assert!(names[i + 1..].iter().all(|n| !dir.path().join(n).exists()));
                seen.push(i);
            })
            .unwrap();
        assert_eq!(seen, (0..r.len()).collect::<Vec<_>>());
        assert_eq!(r.peak_live_frames(), 1, "one frame alive at a time");
        assert_eq!((s.frames, s.width_px, s.height_px), (11, 224, 168));
        // Same seed: byte-identical; another seed: different.
        let again = Renderer::new(&sim, &opts).unwrap();
        let b0 = std::fs::read(dir.path().join(&names[0])).unwrap();
        assert_eq!(again.encode(&again.render(0)).unwrap(), b0);
        let mut spec2 = sim.spec.clone();
        spec2.seed = 2;
        let other = Renderer::new(&simulate(&spec2), &opts).unwrap();
        let f2 = other.render(0);
        let f1 = again.render(0);
        let differing = f1.pixels.as_raw().iter().zip(f2.pixels.as_raw()).filter(|(a, b)| a != b).count();
        assert!(differing > f1.pixels.len() / 2, "{differing}");
        // The decoded PNG is the frame.
        let dec = image::load_from_memory(&b0).unwrap().to_luma8();
        assert_eq!(dec.as_raw(), again.render(0).pixels.as_raw());
    }

    #[test]
    fn render_photo_texture_is_mirrored_and_sampled() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("checker.png");
        let img = GrayImage::from_fn(32, 32, |c, r| image::Luma([if (c / 8 + r / 8) % 2 == 0 { 0 } else { 255 }]));
        img.save(&path).unwrap();
        let photo = Photo::load(&path, 5.0).unwrap();
        assert!(photo.levels.len() >= 2 && photo.levels[1].0 == 16);
        // Mirrored at the tile edges: continuous across x = 0 and x = 160 m.
        for (x, y) in [(0.0, -12.0), (160.0, -37.0)] {
            let (a, b) = (photo.albedo(x - 1e-6, y, 1.0), photo.albedo(x + 1e-6, y, 1.0));
            assert!((a - b).abs() < 1e-4, "{x}: {a} {b}");
        }
        // Texel centres give the pixel values (row 0 is the northern edge, y = 0).
        assert!((photo.albedo(2.5, -2.5, 1.0) - 0.04).abs() < 1e-9);
        assert!((photo.albedo(42.5, -2.5, 1.0) - 0.96).abs() < 1e-9);
        // A rendered frame shows the 40 m squares: mostly black or white pixels.
        let (sim, opts) = tiny(40);
        let opts = RenderOptions { texture: TextureSource::Image { path, metres_per_px: Some(5.0) }, ..opts };
        let f = Renderer::new(&sim, &opts).unwrap().render(0);
        let extreme = f.pixels.as_raw().iter().filter(|&&v| !(40..=215).contains(&v)).count();
        assert!(extreme as f64 > 0.7 * f.pixels.len() as f64, "{extreme} of {}", f.pixels.len());
        let missing = RenderOptions {
            texture: TextureSource::Image { path: dir.path().join("no.png"), metres_per_px: None },
            ..opts
        };
        assert!(Renderer::new(&sim, &missing).is_err());
    }

    #[test]
    fn render_texture_is_band_limited_and_busy() {
        let p = Procedural::new(1);
        // Fine octaves average out: samples with a coarse cut-off vary less than fine ones.
        let var = |cut: f64| {
            let v: Vec<f64> = (0..2000).map(|i| p.albedo(i as f64 * 0.37, i as f64 * 0.11, cut)).collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64
        };
        let (fine, coarse) = (var(0.05), var(20.0));
        assert!(fine > coarse && fine > 0.01, "{fine} {coarse}");
        // Deterministic from the seed.
        assert_eq!(p.albedo(12.3, 45.6, 0.5), Procedural::new(1).albedo(12.3, 45.6, 0.5));
        assert_ne!(p.albedo(12.3, 45.6, 0.5), Procedural::new(2).albedo(12.3, 45.6, 0.5));
    }

    /// A camera turned half a turn about its axis sees the same ground: the frame must be the
    /// first one turned (no offset from the sub-pixel pattern or the pixel convention, which
    /// would bias the boresight; the camera's decentring distortion is the one asymmetric
    /// term and is set to zero here).
    #[test]
    fn render_is_symmetric_under_a_half_turn_of_the_camera() {
        let (sim, opts) = tiny(10);
        for n in [1u32, 3] {
            let opts = RenderOptions { supersampling: n, vignetting: 0.3, ..opts.clone() };
            let mut r = Renderer::new(&sim, &opts).unwrap();
            (r.cameras[0].p1, r.cameras[0].p2) = (0.0, 0.0);
            let a = r.render(0);
            // About the camera's own axis: turned on the right.
            r.poses[0].cam_to_ground *= crate::geometry::half_turn_z();
            let b = r.render(0);
            let (w, h) = (a.pixels.width() as usize, a.pixels.height() as usize);
            let (pa, pb) = (a.pixels.as_raw(), b.pixels.as_raw());
            let (mut differing, mut sum) = (0usize, 0i64);
            for row in 0..h {
                for col in 0..w {
                    let d = pa[row * w + col] as i64 - pb[(h - 1 - row) * w + (w - 1 - col)] as i64;
                    differing += (d != 0) as usize;
                    sum += d;
                }
            }
            // Sub-rays that fall on a disk edge may round apart: a few pixels, no net shift.
            assert!(differing * 10_000 < w * h, "n = {n}: {differing} of {} pixels differ", w * h);
            assert!(sum.abs() * 100 < (w * h) as i64, "n = {n}: net difference {sum}");
        }
    }
}
