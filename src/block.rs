//! The photogrammetric block: camera, images with their POS records, points (tie, control and
//! check) and image observations, assembled and checked from the input files.

use std::collections::{HashMap, HashSet};

use crate::geometry::{Camera, EnuFrame, Mat3, Vec3, ARCSEC_PER_RAD};
use crate::io::control::{ControlPoint, ControlRole};
use crate::io::observations::ImageObservation;
use crate::io::pos::PosFile;
use crate::io::InputError;

#[derive(Clone, Debug)]
pub struct BlockImage {
    pub name: String,
    /// POS position of the POS reference point (m, ground frame).
    pub pos_m: Vec3,
    /// POS attitude `R_b^G`.
    pub body_to_ground: Mat3,
    pub sigma_pos_m: Vec3,
    pub sigma_att_rad: f64,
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
    pub camera: Camera,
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
    pub pos_attitude_arcsec: f64,
}

#[derive(Debug, Default)]
pub struct AssemblyReport {
    pub warnings: Vec<String>,
    pub dropped_points: usize,
    pub images_without_observations: Vec<String>,
}

impl Block {
    /// Builds the block. Observations of images without POS, duplicate measurements and
    /// measurements outside the frame are errors naming their source; points seen in fewer
    /// than two images (and not full control) are dropped with a warning.
    pub fn assemble(
        camera: Camera,
        pos: &PosFile,
        control: &[ControlPoint],
        observations: &[ImageObservation],
        sig: DefaultSigmas,
    ) -> Result<(Block, AssemblyReport), InputError> {
        let mut report = AssemblyReport::default();
        report.warnings.extend(pos.warnings.iter().cloned());
        let images: Vec<BlockImage> = pos
            .records
            .iter()
            .map(|r| BlockImage {
                name: r.image.clone(),
                pos_m: r.position_m,
                body_to_ground: r.body_to_ground,
                sigma_pos_m: r.sigma_position_m.unwrap_or(Vec3::repeat(sig.pos_position_m)),
                sigma_att_rad: r.sigma_attitude_arcsec.unwrap_or(sig.pos_attitude_arcsec) / ARCSEC_PER_RAD,
            })
            .collect();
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
                report.warnings.push(format!(
                    "control point `{}` ({}) is not measured in any image",
                    c.name,
                    c.role.name()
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
                    report.warnings.push(format!(
                        "control point `{}` is measured in {} image(s): at least 2 are needed; it is not used",
                        p.name, count[i]
                    ));
                }
            }
        }
        if report.dropped_points > 0 {
            report
                .warnings
                .push(format!("{} point(s) seen in fewer than 2 images were dropped", report.dropped_points));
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
            report.warnings.push(format!(
                "{} image(s) have no observations and are not adjusted: {}",
                report.images_without_observations.len(),
                report.images_without_observations.join(", ")
            ));
        }
        Ok((Block { camera, images, points: kept, observations: obs, frame: pos.frame }, report))
    }

    pub fn observations_per_point(&self) -> Vec<Vec<usize>> {
        let mut v = vec![Vec::new(); self.points.len()];
        for (k, o) in self.observations.iter().enumerate() {
            v[o.point].push(k);
        }
        v
    }
}
