//! Flight-plan simulator with ground truth. A block definition (TOML, or a built-in preset)
//! gives flight lines, camera, mounting, terrain, noise and control; the simulator produces the
//! POS, control and observation CSVs, a ready-to-run `pipeline.toml` and `truth.json`.

pub mod metadata;
pub mod plan;
pub mod render;
pub mod spec;

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use crate::geometry::{
    exp_so3, opk_from_rotation, rotation_opk, wrap_two_pi, Camera, CameraPose, Mat3, Vec3, ARCSEC_PER_RAD,
};
use crate::io::control::ControlRole;
pub use spec::{BlockSpec, ControlSpec, LineSpec, Terrain};

#[derive(Clone, Debug, Serialize)]
pub struct TruthImage {
    pub image: String,
    pub line: usize,
    pub center_m: [f64; 3],
    /// ω, φ, κ of `R_c^G` (deg).
    pub opk_deg: [f64; 3],
    /// Noise-free POS position (m) and body attitude ω, φ, κ of `R_b^G` (deg).
    pub pos_m: [f64; 3],
    pub pos_opk_deg: [f64; 3],
    /// The rig camera that took the frame (empty for a single camera).
    #[serde(skip_serializing_if = "String::is_empty")]
    pub camera: String,
}

/// A rig camera's true IOP and mounting.
#[derive(Clone, Debug, Serialize)]
pub struct TruthCamera {
    pub camera: String,
    pub calibration: Camera,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
}

#[derive(Clone, Debug, Serialize)]
pub struct TruthPoint {
    pub point: String,
    pub role: String,
    pub position_m: [f64; 3],
}

#[derive(Clone, Debug, Serialize)]
pub struct Truth {
    pub seed: u64,
    pub camera: Camera,
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: [f64; 3],
    pub images: Vec<TruthImage>,
    pub points: Vec<TruthPoint>,
    pub blunders: Vec<(String, String)>,
    /// Every camera of a rig, the reference first (whose values the keys above repeat).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<TruthCamera>,
    /// The GNSS errors and event delay put into the POS.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gnss_errors: Option<spec::GnssErrorSpec>,
}

/// A simulated block in memory: the same content the files hold.
pub struct Simulated {
    pub spec: BlockSpec,
    pub truth: Truth,
    /// Rows of the POS CSV: image, x, y, z, ω, φ, κ (deg).
    pub pos_rows: Vec<(String, [f64; 6])>,
    /// A rig's POS columns `camera` and `event` of each row (empty for a single camera).
    pub pos_rig: Vec<(String, String)>,
    /// The POS column `time` of each row (s; empty when the spec writes no times).
    pub pos_time: Vec<f64>,
    /// Rows of the control CSV: point, x, y, z, σ, role.
    pub control_rows: Vec<(String, [f64; 3], [f64; 3], ControlRole)>,
    /// Rows of the observation CSV: image, point, col, row.
    pub obs_rows: Vec<(String, String, f64, f64)>,
}

/// ISO options for a simulated block: the spec's nominal mounting as start, lever arm and
/// boresight free, IOP fixed (what the tests, examples and planner start from).
pub fn iso_options(spec: &BlockSpec, method: crate::adjust::model::Method) -> crate::adjust::iso::IsoOptions {
    let mounts = spec
        .cameras()
        .iter()
        .map(|c| crate::adjust::model::Mount {
            lever_arm_m: Vec3::from(c.nominal_lever_arm_m),
            boresight_rad: Vec3::from(c.nominal_boresight_deg.map(f64::to_radians)),
            estimate_lever_arm: spec.estimate_lever_arm,
            estimate_boresight: true,
            lever_arm_sigma_m: None,
            boresight_sigma_rad: None,
            estimate_iop: [false; 8],
        })
        .collect();
    crate::adjust::iso::IsoOptions::new(crate::adjust::model::ModelOptions {
        method,
        mounts,
        use_pos: true,
        gnss_shift: spec.gnss_model,
        event_time_offset: spec.estimate_event_offset,
    })
}

/// One exposure of the flight (truth).
struct Exposure {
    line: usize,
    pos_m: Vec3,
    body_to_ground: Mat3,
    /// Time of the exposure (s): lines flown one after the other at their speed, with a
    /// 120 s turn between them.
    time_s: f64,
    velocity_mps: Vec3,
}

/// Every exposure of the spec's flight lines (truth).
fn exposures(spec: &BlockSpec, rng: &mut ChaCha8Rng) -> Vec<Exposure> {
    let cam = &spec.camera;
    let jitter = Normal::new(0.0, spec.attitude_jitter_deg.to_radians().max(1e-12)).unwrap();
    let mut out = Vec::new();
    let mut clock_s = 0.0;
    for (li, line) in spec.lines.iter().enumerate() {
        let speed = line.speed_mps.unwrap_or(spec::DEFAULT_SPEED_MPS);
        let start = Vec3::new(line.start_m[0], line.start_m[1], 0.0);
        let end = Vec3::new(line.end_m[0], line.end_m[1], 0.0);
        let dir = end - start;
        let len = dir.norm();
        let heading = dir[1].atan2(dir[0]);
        let h_agl = line.height_m - spec.terrain.mean_height_m();
        // Camera x runs along the flight line (boresight κ ≈ 180°): the along-track footprint
        // is the frame width.
        let along_m = cam.width_px as f64 * cam.pixel_size_mm / cam.focal_mm * h_agl;
        let base = line.spacing_m.unwrap_or((1.0 - spec.forward_overlap) * along_m);
        let n = ((len / base).round() as usize).max(0) + 1;
        for k in 0..n {
            let t = if n > 1 { k as f64 / (n - 1) as f64 } else { 0.5 };
            let p = start + dir * t;
            let pos = Vec3::new(p[0], p[1], line.height_m);
            let att = Vec3::new(jitter.sample(rng), jitter.sample(rng), heading + jitter.sample(rng));
            out.push(Exposure {
                line: li,
                pos_m: pos,
                body_to_ground: rotation_opk(&att),
                time_s: clock_s + t * len / speed,
                velocity_mps: if len > 0.0 { dir / len * speed } else { Vec3::zeros() },
            });
        }
        clock_s += len / speed + 120.0;
    }
    out
}

/// Which frames can see a ground point, so that the simulator projects a point into the few
/// frames around it, not into all of them (at 10,000 frames that was 150k × 10k projections,
/// 90 % of a 10k benchmark's simulation). A frame whose image boundary looks down everywhere
/// sees `g` only within `(z_c − z_g)·t` of its centre, horizontally, `t` the largest tangent
/// of the nadir angle over the boundary's rays: the image's rays lie inside its boundary's, a
/// distance from the nadir is largest on the boundary, and the boundary's rays are sampled
/// with a margin for the curve of a distorted edge between samples. Frames with a boundary ray
/// near or above the horizon are always tried. The candidates are then projected as before, in
/// index order, so the frames that see a point and their order are those of trying every frame.
struct FrameReach {
    centres: crate::spatial::PointIndex2,
    /// Per frame its centre's height and `t` (margin included), `None` where unbounded.
    bound: Vec<Option<(f64, f64)>>,
    unbounded: Vec<usize>,
    highest_m: f64,
    widest: f64,
}

impl FrameReach {
    /// Samples per image edge, and the margin on `t` for a distorted edge between them.
    const EDGE_SAMPLES: usize = 16;
    const MARGIN: f64 = 1.25;

    fn new(poses: &[CameraPose], cameras: &[&Camera]) -> Self {
        let n = Self::EDGE_SAMPLES;
        let bound: Vec<Option<(f64, f64)>> = poses
            .iter()
            .zip(cameras)
            .map(|(pose, cam)| {
                let (w, h) = (cam.width_px as f64, cam.height_px as f64);
                let mut t = 0.0f64;
                for k in 0..=n {
                    let f = k as f64 / n as f64;
                    for (c, r) in [(f * w, 0.0), (f * w, h), (0.0, f * h), (w, f * h)] {
                        let u = cam.ray(&pose.cam_to_ground, c, r);
                        // As for the block's extent: a ray near the horizon bounds nothing.
                        if u[2].is_nan() || u[2] >= -0.05 {
                            return None;
                        }
                        t = t.max(u.xy().norm() / -u[2]);
                    }
                }
                Some((pose.center_m[2], t * Self::MARGIN))
            })
            .collect();
        let unbounded = (0..poses.len()).filter(|&i| bound[i].is_none()).collect();
        let centres: Vec<[f64; 2]> = poses
            .iter()
            .zip(&bound)
            .map(|(p, b)| if b.is_some() { [p.center_m[0], p.center_m[1]] } else { [f64::NAN; 2] })
            .collect();
        let highest_m = bound.iter().flatten().map(|b| b.0).fold(f64::NEG_INFINITY, f64::max);
        let widest = bound.iter().flatten().map(|b| b.1).fold(0.0, f64::max);
        Self { centres: crate::spatial::PointIndex2::new(&centres), bound, unbounded, highest_m, widest }
    }

    /// The frames that may see `g`, ascending.
    fn candidates(&self, g: &Vec3) -> Vec<usize> {
        let reach = |above: f64, t: f64| above * t + 1.0;
        let near = if self.highest_m > g[2] {
            let r = reach(self.highest_m - g[2], self.widest);
            self.centres.within_radius([g[0], g[1]], r)
        } else {
            Vec::new()
        };
        let mut near: Vec<usize> = near
            .into_iter()
            .filter(|&i| {
                let (z, t) = self.bound[i].expect("only bounded frames are indexed");
                let c = self.centres.points()[i];
                z > g[2] && ((g[0] - c[0]).powi(2) + (g[1] - c[1]).powi(2)).sqrt() <= reach(z - g[2], t)
            })
            .collect();
        if !self.unbounded.is_empty() {
            near.extend_from_slice(&self.unbounded);
            near.sort_unstable();
        }
        near
    }
}

/// Simulates a block. A rig (`spec.rig`) takes a frame with every camera at each exposure;
/// the frames of one exposure share one POS record (one event).
pub fn simulate(spec: &BlockSpec) -> Simulated {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let rig = spec.cameras();
    let is_rig = rig.len() > 1;
    let mounts: Vec<(Vec3, Mat3)> = rig
        .iter()
        .map(|c| (Vec3::from(c.lever_arm_m), rotation_opk(&Vec3::from(c.boresight_deg.map(f64::to_radians)))))
        .collect();
    let bs_rad = Vec3::from(spec.boresight_deg.map(f64::to_radians));
    let ex = exposures(spec, &mut rng);
    // Frames: (exposure, camera).
    let frames: Vec<(usize, usize)> = (0..ex.len()).flat_map(|e| (0..rig.len()).map(move |c| (e, c))).collect();
    let poses: Vec<CameraPose> = frames
        .iter()
        .map(|&(e, c)| CameraPose::from_pos(&ex[e].pos_m, &ex[e].body_to_ground, &mounts[c].0, &mounts[c].1))
        .collect();
    let frame_camera: Vec<&Camera> = frames.iter().map(|&(_, c)| &rig[c].camera).collect();
    let names: Vec<String> = frames
        .iter()
        .map(|&(e, c)| if is_rig { format!("img{:04}_{}", e + 1, rig[c].name) } else { format!("img{:04}", e + 1) })
        .collect();

    // Ground points on a jittered grid over the union of footprints.
    let mut lo = Vec3::repeat(f64::MAX);
    let mut hi = Vec3::repeat(f64::MIN);
    for (pose, cam) in poses.iter().zip(&frame_camera) {
        for (c, r) in [
            (0.0, 0.0),
            (cam.width_px as f64, 0.0),
            (0.0, cam.height_px as f64),
            (cam.width_px as f64, cam.height_px as f64),
        ] {
            let u = cam.ray(&pose.cam_to_ground, c, r);
            // Rays at or above the horizon (obliques) do not bound the ground.
            if u[2] > -0.05 {
                continue;
            }
            let s = (spec.terrain.mean_height_m() - pose.center_m[2]) / u[2];
            let g = pose.center_m + u * s;
            for a in 0..2 {
                lo[a] = lo[a].min(g[a]);
                hi[a] = hi[a].max(g[a]);
            }
        }
    }
    let sp = spec.tie_spacing_m;
    let nx = ((hi[0] - lo[0]) / sp).ceil() as usize;
    let ny = ((hi[1] - lo[1]) / sp).ceil() as usize;
    let noise = Normal::new(0.0, spec.image_noise_px.max(1e-300)).unwrap();
    let reach = FrameReach::new(&poses, &frame_camera);
    let mut pts: Vec<(Vec3, Vec<(usize, f64, f64)>)> = Vec::new();
    for iy in 0..ny {
        for ix in 0..nx {
            let x = lo[0] + (ix as f64 + rng.random::<f64>()) * sp;
            let y = lo[1] + (iy as f64 + rng.random::<f64>()) * sp;
            let g = Vec3::new(x, y, spec.terrain.height(x, y));
            let mut seen = Vec::new();
            for i in reach.candidates(&g) {
                let pose = &poses[i];
                let cam = frame_camera[i];
                if let Some((c, r)) = cam.project(&pose.center_m, &pose.cam_to_ground, &g) {
                    // Keep a margin so that noise never pushes a measurement off the frame.
                    let m = 2.0;
                    if c > m && r > m && c < cam.width_px as f64 - m && r < cam.height_px as f64 - m {
                        seen.push((i, c, r));
                    }
                }
            }
            // A tie point needs two rays with a usable intersection angle (> 3°).
            let strong = seen.iter().enumerate().any(|(a, sa)| {
                seen[a + 1..].iter().any(|sb| {
                    let ua = (g - poses[sa.0].center_m).normalize();
                    let ub = (g - poses[sb.0].center_m).normalize();
                    ua.dot(&ub) < 3f64.to_radians().cos()
                })
            });
            if strong {
                pts.push((g, seen));
            }
        }
    }
    // Roles: control points nearest to requested locations, then random check points.
    let mut role = vec![None::<(ControlRole, f64)>; pts.len()];
    for c in &spec.control {
        let want = Vec3::new(c.at_m[0], c.at_m[1], 0.0);
        let best = (0..pts.len()).filter(|&p| role[p].is_none()).max_by(|&a, &b| {
            let sa = pts[a].1.len() as f64 - ((pts[a].0 - want).xy().norm() / sp);
            let sb = pts[b].1.len() as f64 - ((pts[b].0 - want).xy().norm() / sp);
            sa.total_cmp(&sb)
        });
        if let Some(p) = best {
            role[p] = Some((c.role, c.sigma_m));
        }
    }
    let free: Vec<usize> = (0..pts.len()).filter(|&p| role[p].is_none() && pts[p].1.len() >= 3).collect();
    let mut chosen = Vec::new();
    let mut pool = free;
    for _ in 0..spec.check_points.min(pool.len()) {
        let i = rng.random_range(0..pool.len());
        chosen.push(pool.swap_remove(i));
    }
    for p in chosen {
        role[p] = Some((ControlRole::Check, 0.0));
    }
    let mut truth_points = Vec::new();
    let mut control_rows = Vec::new();
    let mut obs_rows = Vec::new();
    let mut blunders = Vec::new();
    let (mut n_tie, mut n_ctl, mut n_chk) = (0, 0, 0);
    for (p, (g, seen)) in pts.iter().enumerate() {
        let name = match role[p] {
            None => {
                n_tie += 1;
                format!("t{n_tie:06}")
            }
            Some((ControlRole::Check, _)) => {
                n_chk += 1;
                format!("chk{n_chk:03}")
            }
            Some(_) => {
                n_ctl += 1;
                format!("gcp{n_ctl:02}")
            }
        };
        truth_points.push(TruthPoint {
            point: name.clone(),
            role: role[p].map(|r| r.0.name()).unwrap_or("tie").to_string(),
            position_m: [g[0], g[1], g[2]],
        });
        if let Some((r, s)) = role[p] {
            let axes = r.constrained_axes();
            let mut surveyed = *g;
            let mut sig = [f64::NAN; 3];
            for a in 0..3 {
                if axes[a] {
                    surveyed[a] += Normal::new(0.0, s).unwrap().sample(&mut rng);
                    sig[a] = s;
                }
            }
            control_rows.push((name.clone(), [surveyed[0], surveyed[1], surveyed[2]], sig, r));
        }
        for &(i, c, r) in seen {
            let (mut c, mut r) = (c + noise.sample(&mut rng), r + noise.sample(&mut rng));
            if role[p].is_none() && spec.blunder_fraction > 0.0 && rng.random::<f64>() < spec.blunder_fraction {
                let mag = rng.random_range(5.0..30.0);
                let ang = rng.random_range(0.0..std::f64::consts::TAU);
                let cam = frame_camera[i];
                c = (c + mag * ang.cos()).clamp(0.5, cam.width_px as f64 - 0.5);
                r = (r + mag * ang.sin()).clamp(0.5, cam.height_px as f64 - 0.5);
                blunders.push((names[i].clone(), name.clone()));
            }
            obs_rows.push((names[i].clone(), name.clone(), c, r));
        }
    }
    // Noisy POS.
    let pos_noise = Normal::new(0.0, spec.pos_position_sigma_m.max(1e-300)).unwrap();
    let att_noise = Normal::new(0.0, (spec.pos_attitude_sigma_arcsec / ARCSEC_PER_RAD).max(1e-300)).unwrap();
    let mut pos_rows = Vec::new();
    let mut pos_rig = Vec::new();
    let mut pos_time = Vec::new();
    let mut truth_images = Vec::new();
    // One noisy POS record per exposure, repeated for each of its frames, with the GNSS
    // errors and the event delay of the spec: the POS is read at the event, Δt before the
    // exposure, so it misses v·Δt.
    let errors = spec.gnss_errors.clone().unwrap_or_default();
    let mut line_time: Vec<(f64, usize)> = vec![(0.0, 0); spec.lines.len()];
    for x in &ex {
        line_time[x.line].0 += x.time_s;
        line_time[x.line].1 += 1;
    }
    let line_mid: Vec<f64> = line_time.iter().map(|(t, n)| t / (*n).max(1) as f64).collect();
    let event_time = |x: &Exposure| x.time_s - errors.event_delay_s;
    let noisy: Vec<(Vec3, Mat3)> = ex
        .iter()
        .map(|x| {
            let of_line = |v: &Vec<[f64; 3]>| Vec3::from(v.get(x.line).copied().unwrap_or([0.0; 3]));
            let systematic = Vec3::from(errors.flight_shift_m)
                + of_line(&errors.strip_shift_m)
                + of_line(&errors.strip_drift_m_per_s) * (event_time(x) - line_mid[x.line])
                - x.velocity_mps * errors.event_delay_s;
            let (pos, rb) = (x.pos_m + systematic, &x.body_to_ground);
            let np =
                pos + Vec3::new(pos_noise.sample(&mut rng), pos_noise.sample(&mut rng), pos_noise.sample(&mut rng));
            let nr = rb
                * exp_so3(&Vec3::new(
                    att_noise.sample(&mut rng),
                    att_noise.sample(&mut rng),
                    att_noise.sample(&mut rng),
                ));
            (np, nr)
        })
        .collect();
    for (i, &(e, c)) in frames.iter().enumerate() {
        let (li, pos, rb) = (&ex[e].line, &ex[e].pos_m, &ex[e].body_to_ground);
        let (np, nr) = &noisy[e];
        let a = opk_from_rotation(nr);
        pos_rows
            .push((names[i].clone(), [np[0], np[1], np[2], a[0].to_degrees(), a[1].to_degrees(), a[2].to_degrees()]));
        if spec.pos_time || spec.gnss_errors.is_some() {
            pos_time.push(event_time(&ex[e]));
        }
        if is_rig {
            pos_rig.push((rig[c].name.clone(), format!("e{:04}", e + 1)));
        }
        let co = opk_from_rotation(&poses[i].cam_to_ground);
        let b = opk_from_rotation(rb);
        let x = poses[i].center_m;
        truth_images.push(TruthImage {
            image: names[i].clone(),
            line: *li,
            center_m: [x[0], x[1], x[2]],
            opk_deg: [co[0].to_degrees(), co[1].to_degrees(), co[2].to_degrees()],
            pos_m: [pos[0], pos[1], pos[2]],
            pos_opk_deg: [b[0].to_degrees(), b[1].to_degrees(), b[2].to_degrees()],
            camera: if is_rig { rig[c].name.clone() } else { String::new() },
        });
    }
    let truth = Truth {
        seed: spec.seed,
        camera: spec.camera.clone(),
        lever_arm_m: spec.lever_arm_m,
        boresight_deg: [bs_rad[0].to_degrees(), bs_rad[1].to_degrees(), wrap_two_pi(bs_rad[2]).to_degrees()],
        images: truth_images,
        points: truth_points,
        blunders,
        cameras: if is_rig {
            rig.iter()
                .map(|c| TruthCamera {
                    camera: c.name.clone(),
                    calibration: c.camera.clone(),
                    lever_arm_m: c.lever_arm_m,
                    boresight_deg: [
                        c.boresight_deg[0],
                        c.boresight_deg[1],
                        wrap_two_pi(c.boresight_deg[2].to_radians()).to_degrees(),
                    ],
                })
                .collect()
        } else {
            Vec::new()
        },
        gnss_errors: spec.gnss_errors.clone(),
    };
    Simulated { spec: spec.clone(), truth, pos_rows, pos_rig, pos_time, control_rows, obs_rows }
}

/// The observation file of a rendered block: control and check point measurements only.
pub const CONTROL_OBSERVATIONS_CSV: &str = "control_observations.csv";

/// Simulated `(image, point, col, row)` rows as observations without σ.
fn image_observations<'a>(
    rows: impl Iterator<Item = &'a (String, String, f64, f64)>,
    source: &str,
) -> Vec<crate::io::observations::ImageObservation> {
    rows.map(|(i, p, c, r)| crate::io::observations::ImageObservation {
        image: i.clone(),
        point: p.clone(),
        col_px: *c,
        row_px: *r,
        sigma_px: None,
        source: source.to_string(),
    })
    .collect()
}

fn csv_bytes(header: &[&str], rows: impl Iterator<Item = Vec<String>>) -> Vec<u8> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(header).expect("in-memory CSV");
    for r in rows {
        w.write_record(&r).expect("in-memory CSV");
    }
    w.into_inner().expect("in-memory CSV")
}

impl Simulated {
    /// The simulated block in memory, as `isopipe run` would assemble it from the files.
    pub fn block(
        &self,
        image_px: f64,
        pos_position_m: f64,
        pos_attitude_arcsec: f64,
    ) -> anyhow::Result<crate::block::Block> {
        use crate::io::control::ControlPoint;
        use crate::io::pos::{AttitudeFrame, PosFile, PosRecord};
        let records = self
            .pos_rows
            .iter()
            .enumerate()
            .map(|(i, (n, v))| {
                let (camera, event) = match self.pos_rig.get(i) {
                    Some((c, e)) => (Some(c.clone()), Some(e.clone())),
                    None => (None, None),
                };
                PosRecord {
                    camera,
                    event,
                    time_s: self.pos_time.get(i).copied(),
                    ..PosRecord::in_ground_frame(
                        n.clone(),
                        i as u64 + 2,
                        Vec3::new(v[0], v[1], v[2]),
                        rotation_opk(&Vec3::new(v[3].to_radians(), v[4].to_radians(), v[5].to_radians())),
                    )
                }
            })
            .collect();
        let pos = PosFile { records, frame: None, attitude_frame: AttitudeFrame::Ground, warnings: Vec::new() };
        let control: Vec<ControlPoint> = self
            .control_rows
            .iter()
            .enumerate()
            .map(|(i, (n, p, s, role))| ControlPoint {
                name: n.clone(),
                line: i as u64 + 2,
                position_m: Vec3::from(*p),
                sigma_m: Vec3::from(*s),
                role: *role,
                sigma_axes: None,
            })
            .collect();
        let obs = image_observations(self.obs_rows.iter(), "simulation");
        let sig =
            crate::block::DefaultSigmas { image_px, pos_position_m, pos_attitude_arcsec: pos_attitude_arcsec.into() };
        let cameras: Vec<(String, Camera)> = self.spec.cameras().into_iter().map(|c| (c.name, c.camera)).collect();
        Ok(crate::block::Block::assemble_rig(&cameras, &pos, &control, &obs, sig)?.0)
    }

    /// Writes pos.csv, control.csv, observations.csv, pipeline.toml and truth.json to `dir`.
    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        self.write_with_frames(dir, None)
    }

    /// The observations of control and check points only: what an operator measures on the
    /// targets in a real workflow (tie points come from the image front end).
    pub fn control_observation_rows(&self) -> impl Iterator<Item = &(String, String, f64, f64)> {
        let control: std::collections::HashSet<&str> = self.control_rows.iter().map(|r| r.0.as_str()).collect();
        self.obs_rows.iter().filter(move |o| control.contains(o.1.as_str()))
    }

    /// As [`Simulated::write`]; with `frames = Some(folder)` (rendered frames in `dir/folder`)
    /// the block is written as a real workflow has it: control_observations.csv holds only the
    /// control and check point measurements (instead of observations.csv with all of them) and
    /// pipeline.toml reads the frames.
    pub fn write_with_frames(&self, dir: &Path, frames: Option<&str>) -> std::io::Result<()> {
        use crate::io::write_atomic;
        std::fs::create_dir_all(dir)?;
        let mut header = vec!["image", "x", "y", "z", "omega", "phi", "kappa"];
        if !self.pos_rig.is_empty() {
            header.extend(["camera", "event"]);
        }
        if !self.pos_time.is_empty() {
            header.push("time");
        }
        write_atomic(
            &dir.join("pos.csv"),
            &csv_bytes(
                &header,
                self.pos_rows.iter().enumerate().map(|(i, (n, v))| {
                    let mut r = vec![n.clone()];
                    r.extend(v[..3].iter().map(|x| format!("{x:.4}")));
                    r.extend(v[3..].iter().map(|x| format!("{x:.7}")));
                    if let Some((c, e)) = self.pos_rig.get(i) {
                        r.extend([c.clone(), e.clone()]);
                    }
                    if let Some(t) = self.pos_time.get(i) {
                        r.push(format!("{t:.4}"));
                    }
                    r
                }),
            ),
        )?;
        write_atomic(
            &dir.join("control.csv"),
            &csv_bytes(
                &["point", "x", "y", "z", "sx", "sy", "sz", "role"],
                self.control_rows.iter().map(|(n, p, s, role)| {
                    let mut r = vec![n.clone()];
                    r.extend(p.iter().map(|x| format!("{x:.4}")));
                    r.extend(s.iter().map(|x| if x.is_nan() { String::new() } else { format!("{x}") }));
                    r.push(role.name().to_string());
                    r
                }),
            ),
        )?;
        let obs_csv = |rows: &mut dyn Iterator<Item = &(String, String, f64, f64)>| {
            crate::io::observations::observations_csv(&image_observations(rows, ""), 4, false)
        };
        match frames {
            None => write_atomic(&dir.join("observations.csv"), &obs_csv(&mut self.obs_rows.iter()))?,
            Some(_) => {
                write_atomic(&dir.join(CONTROL_OBSERVATIONS_CSV), &obs_csv(&mut self.control_observation_rows()))?
            }
        }
        write_atomic(&dir.join("pipeline.toml"), self.pipeline_toml_with_frames(frames).as_bytes())?;
        let json = serde_json::to_vec_pretty(&self.truth).map_err(std::io::Error::other)?;
        write_atomic(&dir.join("truth.json"), &json)
    }

    /// A ready-to-run pipeline.toml for the simulated files.
    pub fn pipeline_toml(&self) -> String {
        self.pipeline_toml_with_frames(None)
    }

    /// pipeline.toml for the files of [`Simulated::write_with_frames`].
    pub fn pipeline_toml_with_frames(&self, frames: Option<&str>) -> String {
        let s = &self.spec;
        let c = &s.camera;
        let mut cfg = crate::config::Config::default();
        cfg.input.images = frames.map(str::to_string);
        if frames.is_some() {
            cfg.frames.terrain_height_m = Some(s.terrain.mean_height_m());
        }
        cfg.input.pos = "pos.csv".into();
        cfg.input.control = Some("control.csv".into());
        cfg.input.observations =
            vec![if frames.is_some() { CONTROL_OBSERVATIONS_CSV } else { "observations.csv" }.into()];
        cfg.input.workspace = "work".into();
        if s.rig.is_empty() {
            cfg.camera = Some(c.clone());
        } else {
            cfg.rig = s
                .cameras()
                .into_iter()
                .map(|k| crate::config::RigCameraConfig {
                    name: k.name,
                    image_pattern: None,
                    iop: k.camera,
                    lever_arm_m: k.nominal_lever_arm_m,
                    boresight_deg: k.nominal_boresight_deg,
                    lever_arm_sigma_m: None,
                    boresight_sigma_arcsec: None,
                    estimate_lever_arm: None,
                    estimate_boresight: None,
                })
                .collect();
        }
        cfg.sigma.image_px = s.image_noise_px.max(0.01);
        cfg.sigma.pos_position_m = s.pos_position_sigma_m.max(1e-4);
        cfg.sigma.pos_attitude_arcsec = s.pos_attitude_sigma_arcsec.max(0.01).into();
        cfg.mounting.lever_arm_m = s.nominal_lever_arm_m;
        cfg.mounting.boresight_deg = s.nominal_boresight_deg;
        cfg.mounting.lever_arm_sigma_m = None;
        cfg.mounting.boresight_sigma_arcsec = None;
        cfg.mounting.estimate_lever_arm = s.estimate_lever_arm;
        cfg.iso.gnss_shift = s.gnss_model;
        cfg.iso.event_time_offset = s.estimate_event_offset;
        format!(
            "# Simulated block `{}` (seed {}). Truth in truth.json.\n{}",
            s.name,
            s.seed,
            toml::to_string(&cfg).expect("config serialises")
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every frame that sees a ground point (tried against all frames, as before the index) is
    /// among [`FrameReach::candidates`], on every preset's frames (nadir, oblique rigs, relief),
    /// at random places over and around the block and at heights from below to above its
    /// terrain.
    #[test]
    fn the_frames_tried_for_a_point_include_every_frame_that_sees_it() {
        let mut seen_any = 0;
        for name in spec::PRESETS.iter().filter(|n| !matches!(**n, "scale5000" | "scale10000")) {
            let spec = BlockSpec::preset(name).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
            let rig = spec.cameras();
            let mounts: Vec<(Vec3, Mat3)> = rig
                .iter()
                .map(|c| (Vec3::from(c.lever_arm_m), rotation_opk(&Vec3::from(c.boresight_deg.map(f64::to_radians)))))
                .collect();
            let ex = exposures(&spec, &mut rng);
            let (mut poses, mut cams) = (Vec::new(), Vec::new());
            for e in &ex {
                for (c, cam) in rig.iter().enumerate() {
                    poses.push(CameraPose::from_pos(&e.pos_m, &e.body_to_ground, &mounts[c].0, &mounts[c].1));
                    cams.push(&cam.camera);
                }
            }
            let reach = FrameReach::new(&poses, &cams);
            let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
            for p in &poses {
                for a in 0..2 {
                    lo[a] = lo[a].min(p.center_m[a] - 1500.0);
                    hi[a] = hi[a].max(p.center_m[a] + 1500.0);
                }
            }
            for k in 0..3000 {
                let (x, y) = (rng.random_range(lo[0]..hi[0]), rng.random_range(lo[1]..hi[1]));
                let dz = [0.0, -40.0, 60.0][k % 3];
                let g = Vec3::new(x, y, spec.terrain.height(x, y) + dz);
                let tried = reach.candidates(&g);
                assert!(tried.windows(2).all(|w| w[0] < w[1]), "{name}: candidates not ascending");
                for (i, (pose, cam)) in poses.iter().zip(&cams).enumerate() {
                    if let Some((c, r)) = cam.project(&pose.center_m, &pose.cam_to_ground, &g) {
                        if c > 0.0 && r > 0.0 && c < cam.width_px as f64 && r < cam.height_px as f64 {
                            seen_any += 1;
                            assert!(tried.binary_search(&i).is_ok(), "{name}: frame {i} sees {g:?} but is not tried");
                        }
                    }
                }
            }
        }
        assert!(seen_any > 10_000, "the places drawn were seen {seen_any} times");
    }
}
