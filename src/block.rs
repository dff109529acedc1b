//! The photogrammetric block: camera, images with their POS records, points (tie, control and
//! check) and image observations, assembled and checked from the input files.

use crate::warnings::{Warning, WarningKind};
use std::collections::{HashMap, HashSet};

use crate::geometry::{log_so3, Camera, EnuFrame, Mat3, Vec3, ARCSEC_PER_RAD};
use crate::io::control::{ControlPoint, ControlRole};
use crate::io::observations::ImageObservation;
use crate::io::pos::PosFile;
use crate::io::InputError;

/// The a-priori σ of a three-component observation (a position in the ground frame, a
/// rotation vector in the body frame): per axis, or a full covariance with its whitening.
#[derive(Clone, Debug, PartialEq)]
pub enum Sigma3 {
    Axes(Vec3),
    /// `whiten = L⁻¹` for `cov = L·Lᵀ`, so that `whiten·v` has unit covariance.
    Full {
        cov: Mat3,
        whiten: Mat3,
    },
}

impl Sigma3 {
    pub fn isotropic(s: f64) -> Self {
        Sigma3::Axes(Vec3::repeat(s))
    }
    /// Per-axis σ `s` along the columns of `axes` (a rotation, or the body axes of three
    /// angles): `axes·diag(s²)·axesᵀ`. Stays per axis where that is exact (equal σ under a
    /// rotation, identity axes). `None` when the result is not positive definite or the axes
    /// are within 0.06° of gimbal lock.
    pub fn along(s: Vec3, axes: &Mat3) -> Option<Self> {
        let rotation = (axes.transpose() * axes - Mat3::identity()).norm() < 1e-12;
        if *axes == Mat3::identity() || (rotation && s[0] == s[1] && s[1] == s[2]) {
            return Some(Sigma3::Axes(s));
        }
        // Near gimbal lock (an Euler angle of ±90°, |det| = cos of it) two angles turn about
        // nearly one axis: their σ say nothing about the third.
        if axes.determinant().abs() < 1e-3 {
            return None;
        }
        Self::from_cov(axes * Mat3::from_diagonal(&s.component_mul(&s)) * axes.transpose())
    }
    /// `v` in units of its σ.
    pub fn whiten(&self, v: &Vec3) -> Vec3 {
        match self {
            Sigma3::Axes(s) => v.component_div(s),
            Sigma3::Full { whiten, .. } => whiten * v,
        }
    }
    /// Whitens a Jacobian of three rows stored row-major, `width` columns each.
    pub fn whiten_rows(&self, jac: &mut [f64], width: usize) {
        match self {
            Sigma3::Axes(s) => {
                for a in 0..3 {
                    jac[a * width..(a + 1) * width].iter_mut().for_each(|v| *v /= s[a]);
                }
            }
            Sigma3::Full { whiten, .. } => {
                for c in 0..width {
                    let col = Vec3::new(jac[c], jac[width + c], jac[2 * width + c]);
                    let w = whiten * col;
                    for a in 0..3 {
                        jac[a * width + c] = w[a];
                    }
                }
            }
        }
    }
    /// Inverse of [`Sigma3::whiten`]: a whitened residual back in the observation's units.
    pub fn unwhiten(&self, r: &Vec3) -> Vec3 {
        match self {
            Sigma3::Axes(s) => r.component_mul(s),
            Sigma3::Full { whiten, .. } => whiten.try_inverse().expect("a whitening is invertible") * r,
        }
    }
    pub fn cov(&self) -> Mat3 {
        match self {
            Sigma3::Axes(s) => Mat3::from_diagonal(&s.component_mul(s)),
            Sigma3::Full { cov, .. } => *cov,
        }
    }
    /// A full covariance (`None` when it is not positive definite).
    pub fn from_cov(cov: Mat3) -> Option<Self> {
        let l = nalgebra::Cholesky::new(cov)?.l();
        Some(Sigma3::Full { cov, whiten: l.try_inverse()? })
    }
    /// σ per axis (the square roots of the covariance's diagonal).
    pub fn sigmas(&self) -> Vec3 {
        self.cov().diagonal().map(f64::sqrt)
    }
    /// The root mean square of the three σ: one figure for summaries and search sizes.
    pub fn rms(&self) -> f64 {
        (self.cov().trace() / 3.0).sqrt()
    }
    /// σ `k` times larger.
    pub fn scaled_by(&self, k: f64) -> Self {
        match self {
            Sigma3::Axes(s) => Sigma3::Axes(s * k),
            Sigma3::Full { cov, whiten } => Sigma3::Full { cov: cov * (k * k), whiten: whiten / k },
        }
    }
    /// The same σ in units `d` times larger (arcsec → rad: `d` = arcsec per rad).
    pub fn divided(&self, d: f64) -> Self {
        match self {
            Sigma3::Axes(s) => Sigma3::Axes(s / d),
            Sigma3::Full { cov, whiten } => Sigma3::Full { cov: cov / (d * d), whiten: whiten * d },
        }
    }
}

/// `[sigma] pos_attitude_arcsec`: one σ about each body axis, or the σ of each of the POS's
/// three angles (roll, pitch, heading or ω, φ, κ, as `pos_format.attitude` says).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum AttitudeSigma {
    One(f64),
    PerAngle([f64; 3]),
}

impl AttitudeSigma {
    pub fn values(&self) -> [f64; 3] {
        match *self {
            AttitudeSigma::One(s) => [s; 3],
            AttitudeSigma::PerAngle(a) => a,
        }
    }
    pub fn max_arcsec(&self) -> f64 {
        self.values().into_iter().fold(0.0, f64::max)
    }
}

impl From<f64> for AttitudeSigma {
    fn from(s: f64) -> Self {
        AttitudeSigma::One(s)
    }
}

#[derive(Clone, Debug)]
pub struct BlockImage {
    pub name: String,
    /// POS position of the POS reference point (m, ground frame).
    pub pos_m: Vec3,
    /// POS attitude `R_b^G`.
    pub body_to_ground: Mat3,
    /// σ of the POS position (m, ground frame).
    pub sigma_pos: Sigma3,
    /// σ of the POS attitude: of the body-frame rotation vector of its error (rad).
    pub sigma_att: Sigma3,
    /// Index into [`Block::cameras`]: the camera of the rig that took the frame.
    pub camera: usize,
    /// The exposure event: frames of one event of a rig share one body pose (and one POS
    /// observation); a frame without an event is an exposure of its own.
    pub exposure: usize,
    /// Time of the POS record (s), when the POS gives one.
    pub time_s: Option<f64>,
    /// Index into [`Block::strips`]: the flight line.
    pub strip: usize,
    /// Velocity of the POS reference point (m/s, ground frame) along its strip, from the
    /// neighbouring records' positions and times; `None` without times or neighbours.
    pub velocity_mps: Option<Vec3>,
    /// Covariance of the POS position (ground frame, m) with the attitude's body rotation
    /// vector (rad) when the record gives their correlations; the full 6×6 is then
    /// `[[Σ_pos, C], [Cᵀ, Σ_att]]`.
    pub pos_att_cov: Option<Mat3>,
}

#[derive(Clone, Debug)]
pub struct BlockPoint {
    pub name: String,
    pub control: Option<ControlPoint>,
}

impl BlockPoint {
    pub fn is_check(&self) -> bool {
        matches!(&self.control, Some(c) if c.role == ControlRole::Check)
    }
    /// A point whose surveyed coordinates enter the adjustment.
    pub fn is_control(&self) -> bool {
        matches!(&self.control, Some(c) if c.role != ControlRole::Check)
    }
}

#[derive(Clone, Debug)]
pub struct BlockObservation {
    pub image: usize,
    pub point: usize,
    pub col_px: f64,
    pub row_px: f64,
    pub sigma_px: f64,
}

#[derive(Clone, Debug)]
pub struct Block {
    /// The cameras of the rig, the reference camera first; one for a single-camera block.
    pub cameras: Vec<Camera>,
    /// Their `[[camera]]` names (empty for the single camera of `[camera]`).
    pub camera_names: Vec<String>,
    /// The flight lines: the POS column `strip`, or found from the course and time gaps.
    pub strips: Vec<String>,
    pub images: Vec<BlockImage>,
    pub points: Vec<BlockPoint>,
    pub observations: Vec<BlockObservation>,
    pub frame: Option<EnuFrame>,
}

/// Default a-priori σ used where the files give none.
#[derive(Clone, Copy, Debug)]
pub struct DefaultSigmas {
    pub image_px: f64,
    pub pos_position_m: f64,
    pub pos_attitude_arcsec: AttitudeSigma,
}

#[derive(Debug, Default)]
pub struct AssemblyReport {
    pub warnings: Vec<Warning>,
    pub dropped_points: usize,
    pub images_without_observations: Vec<String>,
}

impl Block {
    /// The reference camera: the only one of a single-camera block.
    pub fn camera(&self) -> &Camera {
        &self.cameras[0]
    }

    /// The camera that took image `i`.
    pub fn camera_of(&self, i: usize) -> &Camera {
        &self.cameras[self.images[i].camera]
    }

    pub fn is_rig(&self) -> bool {
        self.cameras.len() > 1
    }

    /// A single-camera block ([`Block::assemble_rig`] with one unnamed camera).
    pub fn assemble(
        camera: Camera,
        pos: &PosFile,
        control: &[ControlPoint],
        observations: &[ImageObservation],
        sig: DefaultSigmas,
    ) -> Result<(Block, AssemblyReport), InputError> {
        Self::assemble_rig(&[(String::new(), camera)], pos, control, observations, sig)
    }

    /// Builds the block. Observations of images without POS, duplicate measurements and
    /// measurements outside the frame are errors naming their source; points seen in fewer
    /// than two images (and not full control) are dropped with a warning.
    ///
    /// `cameras`: the rig's `(name, camera)`, the reference first. With more than one, every
    /// POS record names its camera (column `camera`); frames sharing an `event` form one
    /// exposure and must carry the same POS values and come from different cameras.
    pub fn assemble_rig(
        cameras: &[(String, Camera)],
        pos: &PosFile,
        control: &[ControlPoint],
        observations: &[ImageObservation],
        sig: DefaultSigmas,
    ) -> Result<(Block, AssemblyReport), InputError> {
        assert!(!cameras.is_empty(), "a block has at least one camera");
        let mut report = AssemblyReport::default();
        report.warnings.extend(pos.warnings.iter().cloned());
        let mut images: Vec<BlockImage> = Vec::with_capacity(pos.records.len());
        let camera_index: HashMap<&str, usize> =
            cameras.iter().enumerate().map(|(i, (n, _))| (n.as_str(), i)).collect();
        let mut events: HashMap<&str, (usize, usize)> = HashMap::new();
        for r in &pos.records {
            let line_error = |message: String| InputError::Line { file: "POS record".into(), line: r.line, message };
            let camera = match (&r.camera, cameras.len()) {
                (None, 1) => 0,
                (None, _) => {
                    return Err(line_error(format!(
                        "image `{}`: a rig of {} cameras needs the POS column `camera` naming each frame's camera",
                        r.image,
                        cameras.len()
                    )))
                }
                (Some(c), n) => match camera_index.get(c.as_str()) {
                    Some(&i) => i,
                    None if n == 1 => 0,
                    None => {
                        return Err(line_error(format!(
                            "image `{}`: camera `{c}` is not one of the [[camera]] entries ({})",
                            r.image,
                            cameras.iter().map(|c| c.0.as_str()).collect::<Vec<_>>().join(", ")
                        )))
                    }
                },
            };
            let exposure = match &r.event {
                None => images.len(),
                Some(e) => match events.get(e.as_str()) {
                    None => {
                        events.insert(e.as_str(), (images.len(), images.len()));
                        images.len()
                    }
                    Some(&(exposure, first)) => {
                        let f = &images[first];
                        if f.camera == camera {
                            return Err(line_error(format!(
                                "image `{}`: event `{e}` already has a frame of camera `{}` (`{}`)",
                                r.image, cameras[camera].0, f.name
                            )));
                        }
                        // One event is one POS observation: its frames must repeat it.
                        let dp = (f.pos_m - r.position_m).norm();
                        let da = log_so3(&(f.body_to_ground.transpose() * r.body_to_ground)).norm();
                        if dp > 1e-3 || da * ARCSEC_PER_RAD > 0.1 {
                            return Err(line_error(format!(
                                "image `{}`: event `{e}` has another POS than `{}` ({dp:.3} m, {:.1}\" apart); frames of one event share one POS record",
                                r.image,
                                f.name,
                                da * ARCSEC_PER_RAD
                            )));
                        }
                        exposure
                    }
                },
            };
            let bad = |what: &str| {
                InputError::Line {
                file: "POS record".into(),
                line: r.line,
                message: format!(
                    "image `{}`: the {what} σ cannot be turned into the ground or body frame (an angle at ±90° makes the three dependent)",
                    r.image
                ),
            }
            };
            let sp = r.sigma_position_m.unwrap_or(Vec3::repeat(sig.pos_position_m));
            let sigma_pos = Sigma3::along(sp, &r.sigma_frame_to_ground).ok_or_else(|| bad("position"))?;
            let sigma_att = match (r.sigma_angles_arcsec, r.sigma_attitude_arcsec, sig.pos_attitude_arcsec) {
                (Some(a), _, _) | (None, None, AttitudeSigma::PerAngle(a)) => {
                    Sigma3::along(Vec3::from(a), &r.angle_axes_body).ok_or_else(|| bad("attitude"))?
                }
                (None, Some(s), _) | (None, None, AttitudeSigma::One(s)) => Sigma3::isotropic(s),
            }
            .divided(ARCSEC_PER_RAD);
            images.push(BlockImage {
                name: r.image.clone(),
                pos_m: r.position_m,
                body_to_ground: r.body_to_ground,
                sigma_pos,
                sigma_att,
                camera,
                exposure,
                time_s: r.time_s,
                strip: 0,
                velocity_mps: None,
                pos_att_cov: None,
            });
            if let (Some(rho), Some(sp), Some(sa)) = (r.pos_att_correlation, r.sigma_position_m, r.sigma_angles_arcsec)
            {
                // Σ_pa in the record's axes (position σ axes × angles), turned into the ground
                // frame and the body rotation vector: R_p · Σ_pa · Jᵀ.
                let native = Mat3::from_fn(|i, j| rho[i][j] * sp[i] * sa[j] / ARCSEC_PER_RAD);
                let c = r.sigma_frame_to_ground * native * r.angle_axes_body.transpose();
                let im = images.last_mut().expect("just pushed");
                let mut full = nalgebra::Matrix6::<f64>::zeros();
                full.fixed_view_mut::<3, 3>(0, 0).copy_from(&im.sigma_pos.cov());
                full.fixed_view_mut::<3, 3>(3, 3).copy_from(&im.sigma_att.cov());
                full.fixed_view_mut::<3, 3>(0, 3).copy_from(&c);
                full.fixed_view_mut::<3, 3>(3, 0).copy_from(&c.transpose());
                if nalgebra::Cholesky::new(full).is_none() {
                    return Err(line_error(format!(
                        "image `{}`: the position–attitude correlations make the record's 6×6 covariance not positive definite",
                        r.image
                    )));
                }
                im.pos_att_cov = Some(c);
            }
        }
        let strips = assign_strips(&mut images, &pos.records);
        let image_index: HashMap<&str, usize> =
            images.iter().enumerate().map(|(i, im)| (im.name.as_str(), i)).collect();
        let control_index: HashMap<&str, &ControlPoint> = control.iter().map(|c| (c.name.as_str(), c)).collect();

        let mut point_index: HashMap<String, usize> = HashMap::new();
        let mut points: Vec<BlockPoint> = Vec::new();
        let mut obs = Vec::with_capacity(observations.len());
        let mut seen: HashMap<(usize, usize), &str> = HashMap::new();
        for o in observations {
            let Some(&image) = image_index.get(o.image.as_str()) else {
                return Err(InputError::File {
                    file: o.source.clone().into(),
                    message: format!(
                        "observation of point `{}` in image `{}`, which has no POS record",
                        o.point, o.image
                    ),
                });
            };
            let camera = &cameras[images[image].camera].1;
            if !camera.contains_pixel(o.col_px, o.row_px) {
                return Err(InputError::File {
                    file: o.source.clone().into(),
                    message: format!(
                        "observation ({}, {}) of point `{}` lies outside image `{}` ({}×{} px)",
                        o.col_px, o.row_px, o.point, o.image, camera.width_px, camera.height_px
                    ),
                });
            }
            let point = *point_index.entry(o.point.clone()).or_insert_with(|| {
                points.push(BlockPoint {
                    name: o.point.clone(),
                    control: control_index.get(o.point.as_str()).map(|c| (*c).clone()),
                });
                points.len() - 1
            });
            if let Some(first) = seen.insert((image, point), &o.source) {
                return Err(InputError::File {
                    file: o.source.clone().into(),
                    message: format!("point `{}` is measured twice in image `{}` (first at {first})", o.point, o.image),
                });
            }
            obs.push(BlockObservation {
                image,
                point,
                col_px: o.col_px,
                row_px: o.row_px,
                sigma_px: o.sigma_px.unwrap_or(sig.image_px),
            });
        }
        for c in control {
            if !point_index.contains_key(&c.name) {
                report.warnings.push(Warning::new(
                    WarningKind::ControlMeasurement,
                    format!("control point `{}` ({}) is not measured in any image", c.name, c.role.name()),
                ));
            }
        }
        // Drop points with fewer than two rays unless full control fixes them.
        let mut count = vec![0usize; points.len()];
        for o in &obs {
            count[o.point] += 1;
        }
        let keep: Vec<bool> = points
            .iter()
            .zip(&count)
            .map(|(p, &n)| n >= 2 || matches!(&p.control, Some(c) if c.role == ControlRole::Full && n >= 1))
            .collect();
        let mut remap = vec![usize::MAX; points.len()];
        let mut kept = Vec::new();
        for (i, p) in points.into_iter().enumerate() {
            if keep[i] {
                remap[i] = kept.len();
                kept.push(p);
            } else {
                report.dropped_points += 1;
                if p.control.is_some() {
                    report.warnings.push(Warning::new(
                        WarningKind::ControlMeasurement,
                        format!(
                            "control point `{}` is measured in {} image(s): at least 2 are needed; it is not used",
                            p.name, count[i]
                        ),
                    ));
                }
            }
        }
        if report.dropped_points > 0 {
            report.warnings.push(Warning::new(
                WarningKind::FewRays,
                format!("{} point(s) seen in fewer than 2 images were dropped", report.dropped_points),
            ));
        }
        let obs: Vec<BlockObservation> = obs
            .into_iter()
            .filter(|o| keep[o.point])
            .map(|mut o| {
                o.point = remap[o.point];
                o
            })
            .collect();
        let observed: HashSet<usize> = obs.iter().map(|o| o.image).collect();
        for (i, im) in images.iter().enumerate() {
            if !observed.contains(&i) {
                report.images_without_observations.push(im.name.clone());
            }
        }
        if !report.images_without_observations.is_empty() {
            report.warnings.push(Warning::new(
                WarningKind::ImageWithoutObservations,
                format!(
                    "{} image(s) have no observations and are not adjusted: {}",
                    report.images_without_observations.len(),
                    report.images_without_observations.join(", ")
                ),
            ));
        }
        Ok((
            Block {
                cameras: cameras.iter().map(|c| c.1.clone()).collect(),
                camera_names: cameras.iter().map(|c| c.0.clone()).collect(),
                strips,
                images,
                points: kept,
                observations: obs,
                frame: pos.frame,
            },
            report,
        ))
    }

    pub fn observations_per_point(&self) -> Vec<Vec<usize>> {
        let mut v = vec![Vec::new(); self.points.len()];
        for (k, o) in self.observations.iter().enumerate() {
            v[o.point].push(k);
        }
        v
    }
}

/// A new strip starts where the course turns by more than this from the strip's (deg)…
const STRIP_TURN_DEG: f64 = 30.0;
/// …or where the gap to the previous exposure exceeds this many times the median gap.
const STRIP_GAP_FACTOR: f64 = 3.0;

/// Strips of the images (the flight lines) and each exposure's velocity. With a POS column
/// `strip` the records name them; otherwise the exposures, in time order (file order without
/// times), are cut where the course turns by more than [`STRIP_TURN_DEG`] or a gap in time
/// (distance without times) exceeds [`STRIP_GAP_FACTOR`] × the median.
fn assign_strips(images: &mut [BlockImage], records: &[crate::io::pos::PosRecord]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    // The exposures: their first image.
    let mut leads: Vec<usize> = Vec::new();
    let mut seen = HashSet::new();
    for (i, im) in images.iter().enumerate() {
        if seen.insert(im.exposure) {
            leads.push(i);
        }
    }
    let mut strip_of_exposure: HashMap<usize, usize> = HashMap::new();
    if records.iter().any(|r| r.strip.is_some()) {
        for (i, r) in records.iter().enumerate() {
            let name = r.strip.clone().unwrap_or_default();
            let k = names.iter().position(|n| *n == name).unwrap_or_else(|| {
                names.push(name);
                names.len() - 1
            });
            strip_of_exposure.entry(images[i].exposure).or_insert(k);
        }
    } else {
        let timed = leads.iter().all(|&i| images[i].time_s.is_some());
        if timed {
            leads.sort_by(|&a, &b| images[a].time_s.unwrap().total_cmp(&images[b].time_s.unwrap()));
        }
        let gap = |a: usize, b: usize| match (images[a].time_s, images[b].time_s) {
            (Some(ta), Some(tb)) if timed => tb - ta,
            _ => (images[b].pos_m - images[a].pos_m).xy().norm(),
        };
        let mut gaps: Vec<f64> = leads.windows(2).map(|w| gap(w[0], w[1])).collect();
        let median_gap = crate::stats::upper_median(&mut gaps).unwrap_or(0.0);
        let mut course: Option<nalgebra::Vector2<f64>> = None;
        let mut strip = 0;
        names.push("1".into());
        for (k, &i) in leads.iter().enumerate() {
            if k > 0 {
                let prev = leads[k - 1];
                let d = (images[i].pos_m - images[prev].pos_m).xy();
                let turned = match course {
                    Some(c) if d.norm() > 0.0 => c.angle(&d).to_degrees() > STRIP_TURN_DEG,
                    _ => false,
                };
                if turned || gap(prev, i) > STRIP_GAP_FACTOR * median_gap.max(1e-9) {
                    strip += 1;
                    names.push((strip + 1).to_string());
                    course = None;
                } else if course.is_none() && d.norm() > 0.0 {
                    course = Some(d);
                }
            }
            strip_of_exposure.insert(images[i].exposure, strip);
        }
    }
    for im in images.iter_mut() {
        im.strip = strip_of_exposure[&im.exposure];
    }
    // Velocities by central differences along each strip (one-sided at its ends).
    let mut by_strip: Vec<Vec<usize>> = vec![Vec::new(); names.len()];
    for &i in &leads {
        by_strip[images[i].strip].push(i);
    }
    let mut velocity: HashMap<usize, Vec3> = HashMap::new();
    for ex in &mut by_strip {
        if ex.iter().any(|&i| images[i].time_s.is_none()) || ex.len() < 2 {
            continue;
        }
        ex.sort_by(|&a, &b| images[a].time_s.unwrap().total_cmp(&images[b].time_s.unwrap()));
        for k in 0..ex.len() {
            let (a, b) = (ex[k.saturating_sub(1)], ex[(k + 1).min(ex.len() - 1)]);
            let dt = images[b].time_s.unwrap() - images[a].time_s.unwrap();
            if dt > 0.0 {
                velocity.insert(images[ex[k]].exposure, (images[b].pos_m - images[a].pos_m) / dt);
            }
        }
    }
    for im in images.iter_mut() {
        im.velocity_mps = velocity.get(&im.exposure).copied();
    }
    names
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{rotation_opk, rph_angle_axes_body};

    #[test]
    fn sigma3_whitens_to_unit_covariance_and_stays_per_axis_where_exact() {
        let axes = rph_angle_axes_body(0.3, 0.5);
        let s = Sigma3::along(Vec3::new(0.1, 0.2, 0.5), &axes).unwrap();
        let Sigma3::Full { cov, whiten } = &s else { panic!("tilted angle axes give a full covariance") };
        assert!((whiten * cov * whiten.transpose() - Mat3::identity()).norm() < 1e-12);
        let v = Vec3::new(0.3, -0.1, 0.7);
        assert!((s.unwhiten(&s.whiten(&v)) - v).norm() < 1e-12);
        // Whitening a 3-row Jacobian equals whitening each of its columns.
        let mut jac: Vec<f64> = (0..12).map(|i| i as f64 * 0.1 - 0.5).collect();
        let col1 = Vec3::new(jac[1], jac[5], jac[9]);
        s.whiten_rows(&mut jac, 4);
        assert!((Vec3::new(jac[1], jac[5], jac[9]) - s.whiten(&col1)).norm() < 1e-12);
        // Equal σ under a rotation and any σ along the identity stay per axis.
        let r = rotation_opk(&Vec3::new(0.1, 0.2, 0.3));
        assert_eq!(Sigma3::along(Vec3::repeat(0.1), &r), Some(Sigma3::Axes(Vec3::repeat(0.1))));
        assert_eq!(
            Sigma3::along(Vec3::new(0.1, 0.2, 0.3), &Mat3::identity()),
            Some(Sigma3::Axes(Vec3::new(0.1, 0.2, 0.3)))
        );
        // Pitch 90°: roll and heading turn about the same axis, no covariance of full rank.
        assert!(Sigma3::along(Vec3::repeat(1.0), &rph_angle_axes_body(0.0, std::f64::consts::FRAC_PI_2)).is_none());
        assert!((s.rms() - (s.cov().trace() / 3.0).sqrt()).abs() < 1e-15);
        assert!((s.divided(2.0).sigmas() - s.sigmas() / 2.0).norm() < 1e-12);
    }
}
