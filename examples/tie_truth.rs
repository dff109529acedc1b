//! Tie points against the truth geometry of a simulated (rendered) block: every track of an
//! observation CSV is intersected with the truth poses, and its observations are compared with
//! the reprojection of that intersection.
//!
//! `cargo run --release --example tie_truth -- BLOCK_DIR [OBSERVATIONS_CSV [ISO_RESULT_JSON]]`
//! (default `BLOCK_DIR/work/tracks/observations.csv`; tracks named like control or check
//! points are left out; with an ISO `result.json`, its rejected observations are left out
//! too, and the observations more than 3 px off that it did not reject are counted). Prints one JSON object: tracks, observations, shares within 1 and
//! 3 px, tracks holding an observation more than 3 px off.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use isopipe::geometry::{intersect_rays, rotation_opk, Camera, Vec3};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = PathBuf::from(args.first().context("usage: tie_truth BLOCK_DIR [OBSERVATIONS_CSV]")?);
    let obs_path = args.get(1).map(PathBuf::from).unwrap_or_else(|| dir.join("work/tracks/observations.csv"));
    let truth: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("truth.json"))?)?;
    let camera: Camera = serde_json::from_value(truth["camera"].clone())?;
    let mut poses = BTreeMap::new();
    for im in truth["images"].as_array().context("truth images")? {
        let c: [f64; 3] = serde_json::from_value(im["center_m"].clone())?;
        let a: [f64; 3] = serde_json::from_value(im["opk_deg"].clone())?;
        let r = rotation_opk(&Vec3::new(a[0].to_radians(), a[1].to_radians(), a[2].to_radians()));
        poses.insert(im["image"].as_str().unwrap_or_default().to_string(), (Vec3::from(c), r));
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
    for t in tracks.values() {
        let rays: Vec<(Vec3, Vec3, f64)> = t
            .iter()
            .filter_map(|(im, c, r)| poses.get(*im).map(|(o, rot)| (*o, camera.ray(rot, *c, *r), 1.0)))
            .collect();
        let Some((x, _)) = intersect_rays(&rays) else {
            lost += 1;
            continue;
        };
        let mut gross = false;
        for (im, c, r) in t {
            let Some((o, rot)) = poses.get(*im) else { continue };
            n += 1;
            let d = camera.project(o, rot, &x).map(|(pc, pr)| (pc - c).hypot(pr - r)).unwrap_or(f64::INFINITY);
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
            "per_image_over_3px": per_image.iter().map(|(k, v)| (k.to_string(), format!("{}/{}", v.1, v.0))).collect::<BTreeMap<_, _>>(),
        })
    );
    Ok(())
}
