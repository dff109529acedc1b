//! Interchange: the COLMAP text model (cameras.txt, images.txt, points3D.txt) written from an
//! oriented block, read back as observations, and points as PLY.
//!
//! COLMAP's camera looks along +z with y down (`x_cam = R·X + t`, world→camera); ours looks
//! along −z with y up, so `R_colmap = diag(1, −1, −1)·(R_c^G)ᵀ`. Pixel centres are at +0.5 in
//! both. The distortion is written as COLMAP's `FULL_OPENCV` model, converted to first order
//! (ours corrects measured coordinates, OpenCV distorts ideal ones):
//! `k_n = K_n·c^(2n)`, `p1 = −P2·c`, `p2 = P1·c` in normalised coordinates.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Rotation3, UnitQuaternion};

use super::observations::ImageObservation;
use super::InputError;
use crate::geometry::{Camera, Mat3, Vec3};

/// One oriented image for export.
pub struct ExportImage<'a> {
    pub name: &'a str,
    pub center_m: Vec3,
    pub cam_to_ground: Mat3,
}

/// One point with its track: (image index, observed pixel).
pub struct ExportPoint {
    pub position_m: Vec3,
    pub rgb: [u8; 3],
    pub track: Vec<(usize, f64, f64)>,
    pub error_px: f64,
}

fn flip() -> Mat3 {
    Mat3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)
}

/// The three files of a COLMAP text model.
pub fn colmap_text(camera: &Camera, images: &[ExportImage], points: &[ExportPoint]) -> (String, String, String) {
    let c_px = camera.focal_mm / camera.pixel_size_mm;
    let c = camera.focal_mm;
    let cx = camera.width_px as f64 / 2.0 + camera.xp_mm / camera.pixel_size_mm;
    let cy = camera.height_px as f64 / 2.0 - camera.yp_mm / camera.pixel_size_mm;
    let mut cams = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n");
    let _ = writeln!(
        cams,
        "1 FULL_OPENCV {} {} {c_px:.6} {c_px:.6} {cx:.6} {cy:.6} {:e} {:e} {:e} {:e} {:e} 0 0 0",
        camera.width_px,
        camera.height_px,
        camera.k1 * c.powi(2),
        camera.k2 * c.powi(4),
        -camera.p2 * c,
        camera.p1 * c,
        camera.k3 * c.powi(6),
    );
    // Per image: its 2-D points (x, y, point id) in track order.
    let mut per_image: Vec<Vec<(f64, f64, usize)>> = vec![Vec::new(); images.len()];
    let mut track_refs: Vec<Vec<(usize, usize)>> = Vec::with_capacity(points.len());
    for (pid, p) in points.iter().enumerate() {
        let mut refs = Vec::with_capacity(p.track.len());
        for &(im, x, y) in &p.track {
            refs.push((im, per_image[im].len()));
            per_image[im].push((x, y, pid + 1));
        }
        track_refs.push(refs);
    }
    let mut imgs = format!("# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n# Number of images: {}\n", images.len());
    for (i, im) in images.iter().enumerate() {
        let r = flip() * im.cam_to_ground.transpose();
        let t = -(r * im.center_m);
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        let _ = writeln!(
            imgs,
            "{} {:.12} {:.12} {:.12} {:.12} {:.6} {:.6} {:.6} 1 {}",
            i + 1,
            q.w,
            q.i,
            q.j,
            q.k,
            t[0],
            t[1],
            t[2],
            im.name
        );
        let line: Vec<String> = per_image[i].iter().map(|(x, y, p)| format!("{x:.3} {y:.3} {p}")).collect();
        let _ = writeln!(imgs, "{}", line.join(" "));
    }
    let mut pts = format!("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n# Number of points: {}\n", points.len());
    for (pid, p) in points.iter().enumerate() {
        let track: Vec<String> = track_refs[pid].iter().map(|(im, k)| format!("{} {k}", im + 1)).collect();
        let _ = writeln!(
            pts,
            "{} {:.4} {:.4} {:.4} {} {} {} {:.4} {}",
            pid + 1,
            p.position_m[0],
            p.position_m[1],
            p.position_m[2],
            p.rgb[0],
            p.rgb[1],
            p.rgb[2],
            p.error_px,
            track.join(" ")
        );
    }
    (cams, imgs, pts)
}

/// Points as an ASCII PLY with colours.
pub fn ply(points: &[ExportPoint]) -> String {
    let mut s = format!("ply\nformat ascii 1.0\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n", points.len());
    for p in points {
        let _ = writeln!(
            s,
            "{:.4} {:.4} {:.4} {} {} {}",
            p.position_m[0], p.position_m[1], p.position_m[2], p.rgb[0], p.rgb[1], p.rgb[2]
        );
    }
    s
}

/// Reads the tracks of a COLMAP text model folder as observations: every 3-D point becomes a
/// point `colmap<ID>` observed at its 2-D points. Any COLMAP model with `images.txt` and
/// `points3D.txt` (from COLMAP itself or another tool) will do.
pub fn read_colmap_tracks(dir: &Path) -> Result<Vec<ImageObservation>, InputError> {
    let images_path = dir.join("images.txt");
    let points_path = dir.join("points3D.txt");
    let read = |p: &Path| std::fs::read_to_string(p).map_err(|source| InputError::Io { file: p.to_path_buf(), source });
    let images = read(&images_path)?;
    let points = read(&points_path)?;
    let bad = |file: &Path, line: usize, msg: String| InputError::Line {
        file: file.to_path_buf(),
        line: line as u64,
        message: msg,
    };
    // images.txt: header line, then the POINTS2D line.
    let mut by_id: BTreeMap<u64, (String, Vec<(f64, f64)>)> = BTreeMap::new();
    let mut lines = images.lines().enumerate().filter(|(_, l)| !l.trim_start().starts_with('#'));
    while let Some((ln, head)) = lines.next() {
        if head.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = head.split_whitespace().collect();
        if f.len() < 10 {
            return Err(bad(
                &images_path,
                ln + 1,
                format!("expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, found {} fields", f.len()),
            ));
        }
        let id: u64 =
            f[0].parse().map_err(|_| bad(&images_path, ln + 1, format!("IMAGE_ID `{}` is not an integer", f[0])))?;
        let (pln, p2d) = lines.next().unwrap_or((ln + 1, ""));
        let v: Vec<&str> = p2d.split_whitespace().collect();
        if v.len() % 3 != 0 {
            return Err(bad(&images_path, pln + 1, "POINTS2D must be triples X Y POINT3D_ID".into()));
        }
        let mut pts = Vec::with_capacity(v.len() / 3);
        for t in v.chunks(3) {
            let x: f64 =
                t[0].parse().map_err(|_| bad(&images_path, pln + 1, format!("X `{}` is not a number", t[0])))?;
            let y: f64 =
                t[1].parse().map_err(|_| bad(&images_path, pln + 1, format!("Y `{}` is not a number", t[1])))?;
            pts.push((x, y));
        }
        by_id.insert(id, (f[9..].join(" "), pts));
    }
    let mut out = Vec::new();
    for (ln, l) in points.lines().enumerate() {
        if l.trim_start().starts_with('#') || l.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() < 8 || (f.len() - 8) % 2 != 0 {
            return Err(bad(
                &points_path,
                ln + 1,
                "expected POINT3D_ID X Y Z R G B ERROR then (IMAGE_ID POINT2D_IDX) pairs".into(),
            ));
        }
        for t in f[8..].chunks(2) {
            let im: u64 = t[0]
                .parse()
                .map_err(|_| bad(&points_path, ln + 1, format!("IMAGE_ID `{}` is not an integer", t[0])))?;
            let k: usize = t[1]
                .parse()
                .map_err(|_| bad(&points_path, ln + 1, format!("POINT2D_IDX `{}` is not an integer", t[1])))?;
            let (name, p2d) = by_id
                .get(&im)
                .ok_or_else(|| bad(&points_path, ln + 1, format!("IMAGE_ID {im} is not in images.txt")))?;
            let (x, y) = *p2d
                .get(k)
                .ok_or_else(|| bad(&points_path, ln + 1, format!("POINT2D_IDX {k} out of range for image {im}")))?;
            out.push(ImageObservation {
                image: name.clone(),
                point: format!("colmap{}", f[0]),
                col_px: x,
                row_px: y,
                sigma_px: None,
                source: format!("{}:{}", points_path.display(), ln + 1),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation_opk;

    #[test]
    fn export_round_trips_tracks_and_poses_follow_colmap_conventions() {
        let camera = Camera::pinhole(1000, 800, 0.01, 10.0);
        let r = rotation_opk(&Vec3::new(0.02, -0.01, 2.0));
        let imgs = [
            ExportImage { name: "a.jpg", center_m: Vec3::new(0.0, 0.0, 100.0), cam_to_ground: r },
            ExportImage { name: "b.jpg", center_m: Vec3::new(30.0, 0.0, 100.0), cam_to_ground: r },
        ];
        let x = Vec3::new(10.0, 5.0, 1.0);
        let track: Vec<(usize, f64, f64)> = imgs
            .iter()
            .enumerate()
            .map(|(i, im)| {
                let (c, rr) = camera.project(&im.center_m, &im.cam_to_ground, &x).unwrap();
                (i, c, rr)
            })
            .collect();
        let pts = [ExportPoint { position_m: x, rgb: [1, 2, 3], track: track.clone(), error_px: 0.1 }];
        let (cams, images, points3d) = colmap_text(&camera, &imgs, &pts);
        // A COLMAP-convention projection reproduces the pixel: x_cam = R X + t, u = f x/z + cx.
        let head: Vec<f64> =
            images.lines().nth(4).unwrap().split_whitespace().skip(1).take(7).map(|v| v.parse().unwrap()).collect();
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(head[0], head[1], head[2], head[3]));
        let pc = q * x + Vec3::new(head[4], head[5], head[6]);
        assert!(pc[2] > 0.0, "in front of a COLMAP camera");
        let (u, v) = (1000.0 * pc[0] / pc[2] + 500.0, 1000.0 * pc[1] / pc[2] + 400.0);
        // Translations are written with 6 decimals: a few 1e-6 px of rounding.
        assert!((u - track[0].1).abs() < 1e-4 && (v - track[0].2).abs() < 1e-4, "{u} {v} vs {:?}", track[0]);
        assert!(cams.contains("FULL_OPENCV 1000 800"));
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("images.txt"), &images).unwrap();
        std::fs::write(d.path().join("points3D.txt"), &points3d).unwrap();
        let obs = read_colmap_tracks(d.path()).unwrap();
        assert_eq!(obs.len(), 2);
        assert_eq!((obs[1].image.as_str(), obs[1].point.as_str()), ("b.jpg", "colmap1"));
        assert!((obs[1].col_px - track[1].1).abs() < 1e-3);
        assert!(ply(&pts).contains("element vertex 1"));
    }

    #[test]
    fn bad_models_name_file_and_line() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("images.txt"), "# c\n1 1 0 0 0 0 0 0 1 a.jpg\n1.0 2.0 1\n").unwrap();
        std::fs::write(d.path().join("points3D.txt"), "1 0 0 0 0 0 0 0 7 0\n").unwrap();
        let e = read_colmap_tracks(d.path()).unwrap_err().to_string();
        assert!(e.contains("points3D.txt:1") && e.contains("IMAGE_ID 7"), "{e}");
        std::fs::write(d.path().join("images.txt"), "1 1 0 0\n").unwrap();
        assert!(read_colmap_tracks(d.path()).unwrap_err().to_string().contains("images.txt:1"));
    }
}
