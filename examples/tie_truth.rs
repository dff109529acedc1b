//! Tie points against the truth geometry of a simulated (rendered) block: every track of an
//! observation CSV is intersected with the truth poses, and its observations are compared with
//! the reprojection of that intersection.
//!
//! `cargo run --release --example tie_truth -- BLOCK_DIR [OBSERVATIONS_CSV [ISO_RESULT_JSON]]`
//! (default `BLOCK_DIR/work/tracks/observations.csv`; tracks named like control or check
//! points are left out; with an ISO `result.json`, its rejected observations are left out
//! too, and the observations more than 3 px off that it did not reject are counted). Prints one JSON object: tracks, observations, shares within 1 and
//! 3 px, tracks holding an observation more than 3 px off, and per camera (a rig's each) the
//! mean and RMS residual (px) of the observations within 3 px: a mean off zero is a bias of the
//! image front end (what the adjustment cannot average out).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use isopipe::geometry::{intersect_rays, rotation_opk, Camera, Vec3};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = PathBuf::from(args.first().context("usage: tie_truth BLOCK_DIR [OBSERVATIONS_CSV]")?);
    let obs_path = args.get(1).map(PathBuf::from).unwrap_or_else(|| dir.join("work/tracks/observations.csv"));
    let truth: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("truth.json"))?)?;
    let camera: Camera = serde_json::from_value(truth["camera"].clone())?;
    // A rig: each frame's camera by its name.
    let mut cameras: BTreeMap<String, Camera> = BTreeMap::new();
    for c in truth["cameras"].as_array().into_iter().flatten() {
        cameras.insert(
            c["camera"].as_str().unwrap_or_default().to_string(),
            serde_json::from_value(c["calibration"].clone())?,
        );
    }
    let mut poses = BTreeMap::new();
    for im in truth["images"].as_array().context("truth images")? {
        let c: [f64; 3] = serde_json::from_value(im["center_m"].clone())?;
        let a: [f64; 3] = serde_json::from_value(im["opk_deg"].clone())?;
        let r = rotation_opk(&Vec3::new(a[0].to_radians(), a[1].to_radians(), a[2].to_radians()));
        let name = im["camera"].as_str().unwrap_or_default().to_string();
        let cam = cameras.get(&name).cloned().unwrap_or_else(|| camera.clone());
        poses.insert(im["image"].as_str().unwrap_or_default().to_string(), (Vec3::from(c), r, cam, name));
    }
    let control: std::collections::HashSet<String> = truth["points"]
        .as_array()
        .map(|ps| {
            ps.iter().filter(|p| p["role"] != "tie").filter_map(|p| p["point"].as_str().map(str::to_string)).collect()
        })
        .unwrap_or_default();
    let mut obs = isopipe::io::observations::read_observations(&obs_path)?;
    let mut rejected_total = 0usize;
    if let Some(r) = args.get(2) {
        let res: serde_json::Value = serde_json::from_slice(&std::fs::read(r)?)?;
        let rej: std::collections::HashSet<(String, String)> = res["rejected"]
            .as_array()
            .context("result.json rejected")?
            .iter()
            .map(|v| (v["image"].as_str().unwrap_or("").to_string(), v["point"].as_str().unwrap_or("").to_string()))
            .collect();
        rejected_total = rej.len();
        obs.retain(|o| !rej.contains(&(o.image.clone(), o.point.clone())));
    }
    let mut tracks: BTreeMap<&str, Vec<(&str, f64, f64)>> = BTreeMap::new();
    for o in &obs {
        if !control.contains(&o.point) {
            tracks.entry(o.point.as_str()).or_default().push((o.image.as_str(), o.col_px, o.row_px));
        }
    }
    let (mut n, mut w1, mut w3, mut gross_tracks, mut lost) = (0usize, 0usize, 0usize, 0usize, 0usize);
    // Per image: observations and those more than 3 px off.
    let mut per_image: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
    // Per camera: count, Σ Δcol, Σ Δrow, Σ Δcol², Σ Δrow² of the observations within 3 px.
    let mut bias: BTreeMap<&str, [f64; 5]> = BTreeMap::new();
    // With TIE_TRUTH_EXACT=FILE: the tracks' exact observations (image, point, x_px, y_px).
    let mut exact = match std::env::var_os("TIE_TRUTH_EXACT") {
        Some(p) => {
            let mut f = std::io::BufWriter::new(std::fs::File::create(&p)?);
            writeln!(f, "image,point,x_px,y_px")?;
            Some(f)
        }
        None => None,
    };
    for (point, t) in &tracks {
        let rays: Vec<(Vec3, Vec3, f64)> = t
            .iter()
            .filter_map(|(im, c, r)| poses.get(*im).map(|(o, rot, cam, _)| (*o, cam.ray(rot, *c, *r), 1.0)))
            .collect();
        let Some((x, _)) = intersect_rays(&rays) else {
            lost += 1;
            continue;
        };
        if let Some(out) = exact.as_mut() {
            // The track as a noise-free front end would have measured it.
            for (im, _, _) in t {
                if let Some((o, rot, cam, _)) = poses.get(*im) {
                    if let Some((pc, pr)) = cam.project(o, rot, &x) {
                        writeln!(out, "{im},{},{pc:.5},{pr:.5}", point)?;
                    }
                }
            }
        }
        let mut gross = false;
        for (im, c, r) in t {
            let Some((o, rot, cam, cam_name)) = poses.get(*im) else { continue };
            n += 1;
            let res = cam.project(o, rot, &x).map(|(pc, pr)| (c - pc, r - pr));
            let d = res.map(|(dc, dr)| dc.hypot(dr)).unwrap_or(f64::INFINITY);
            if let Some((dc, dr)) = res.filter(|_| d <= 3.0) {
                let b = bias.entry(cam_name.as_str()).or_default();
                b[0] += 1.0;
                b[1] += dc;
                b[2] += dr;
                b[3] += dc * dc;
                b[4] += dr * dr;
            }
            w1 += (d <= 1.0) as usize;
            w3 += (d <= 3.0) as usize;
            gross |= d > 3.0;
            let e = per_image.entry(im).or_default();
            e.0 += 1;
            e.1 += (d > 3.0) as usize;
        }
        gross_tracks += gross as usize;
    }
    let share = |k: usize| k as f64 / n.max(1) as f64;
    println!(
        "{}",
        serde_json::json!({
            "observations_file": obs_path,
            "rejected_left_out": rejected_total,
            "tracks": tracks.len(),
            "tracks_not_intersected": lost,
            "observations": n,
            "within_1px": share(w1),
            "within_3px": share(w3),
            "tracks_with_an_observation_over_3px": gross_tracks,
            "per_camera_residual_px": bias.iter().map(|(k, b)| (k.to_string(), serde_json::json!({
                "observations": b[0],
                "mean_col_row": [b[1] / b[0], b[2] / b[0]],
                "rms_col_row": [(b[3] / b[0]).sqrt(), (b[4] / b[0]).sqrt()],
            }))).collect::<BTreeMap<_, _>>(),
            "per_image_over_3px": per_image.iter().map(|(k, v)| (k.to_string(), format!("{}/{}", v.1, v.0))).collect::<BTreeMap<_, _>>(),
        })
    );
    Ok(())
}
