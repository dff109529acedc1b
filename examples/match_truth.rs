//! Verified two-view matches against the truth geometry of a simulated (rendered) block: each
//! match is intersected from the truth poses of its two frames and counts as right when both
//! of its keypoints lie within 1 px of the reprojection. The same measure for isopipe and for
//! a peer tool, on the same frames.
//!
//! `cargo run --release --example match_truth -- BLOCK_DIR isopipe [WORKSPACE]`
//!   isopipe's verified matches (`WORKSPACE/matches/matches.json`, default BLOCK_DIR/work);
//! `cargo run --release --example match_truth -- BLOCK_DIR csv MATCHES_CSV`
//!   a peer's, as `image_a,image_b,xa,ya,xb,yb` (pixels with the origin at the top-left corner
//!   of the top-left pixel, as COLMAP writes them; `benches/colmap_matches.py` dumps them).
//! Prints one JSON object: pairs, matches, shares within 1 and 3 px.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use isopipe::geometry::{intersect_rays, rotation_opk, Camera, Mat3, Vec3};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: match_truth BLOCK_DIR (isopipe [WORKSPACE] | csv MATCHES_CSV)";
    let dir = PathBuf::from(args.first().context(usage)?);
    let truth: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("truth.json"))?)?;
    let camera: Camera = serde_json::from_value(truth["camera"].clone())?;
    let mut poses: BTreeMap<String, (Vec3, Mat3)> = BTreeMap::new();
    for im in truth["images"].as_array().context("truth images")? {
        let c: [f64; 3] = serde_json::from_value(im["center_m"].clone())?;
        let a: [f64; 3] = serde_json::from_value(im["opk_deg"].clone())?;
        let r = rotation_opk(&Vec3::new(a[0].to_radians(), a[1].to_radians(), a[2].to_radians()));
        poses.insert(im["image"].as_str().unwrap_or_default().to_string(), (Vec3::from(c), r));
    }
    // (frame a, frame b, [xa, ya, xb, yb]) with frames named by POS image (file stem).
    let mut matches: Vec<(String, String, [f64; 4])> = Vec::new();
    let stem =
        |s: &str| std::path::Path::new(s).file_stem().map(|x| x.to_string_lossy().into_owned()).unwrap_or_default();
    match args.get(1).map(String::as_str) {
        Some("isopipe") => {
            let ws = args.get(2).map(PathBuf::from).unwrap_or_else(|| dir.join("work"));
            let index: serde_json::Value = serde_json::from_slice(&std::fs::read(ws.join("features/frames.json"))?)?;
            let frames = index["frames"].as_array().context("features/frames.json")?;
            let mut feats = Vec::new();
            for f in frames {
                let file = ws.join("features").join(f[1].as_str().context("feature file")?);
                let bytes = std::fs::read(&file)?;
                let mut ft = isopipe::frontend::features::decode_features(&bytes, &file)?;
                ft.image = f[0].as_str().unwrap_or_default().to_string();
                feats.push(ft);
            }
            let m: serde_json::Value = serde_json::from_slice(&std::fs::read(ws.join("matches/matches.json"))?)?;
            for p in m["pairs"].as_array().context("matches.json")? {
                let (a, b) = (p[0].as_u64().unwrap_or(0) as usize, p[1].as_u64().unwrap_or(0) as usize);
                for ij in p[2].as_array().context("pair matches")? {
                    let (i, j) = (ij[0].as_u64().unwrap_or(0) as usize, ij[1].as_u64().unwrap_or(0) as usize);
                    let (ka, kb) = (&feats[a].keypoints[i], &feats[b].keypoints[j]);
                    matches.push((
                        feats[a].image.clone(),
                        feats[b].image.clone(),
                        [ka.col_px as f64, ka.row_px as f64, kb.col_px as f64, kb.row_px as f64],
                    ));
                }
            }
        }
        Some("csv") => {
            let path = PathBuf::from(args.get(2).context(usage)?);
            let mut rdr = csv::Reader::from_path(&path).with_context(|| format!("{}", path.display()))?;
            for rec in rdr.records() {
                let rec = rec?;
                let num = |k: usize| -> Result<f64> { Ok(rec.get(k).context("column")?.parse()?) };
                matches.push((
                    stem(rec.get(0).unwrap_or_default()),
                    stem(rec.get(1).unwrap_or_default()),
                    [num(2)?, num(3)?, num(4)?, num(5)?],
                ));
            }
        }
        _ => bail!(usage),
    }
    let mut pairs = std::collections::BTreeSet::new();
    let (mut n, mut w1, mut w3) = (0usize, 0usize, 0usize);
    for (a, b, x) in &matches {
        let (Some(pa), Some(pb)) = (poses.get(a), poses.get(b)) else { continue };
        pairs.insert((a.clone(), b.clone()));
        n += 1;
        let rays = [(pa.0, camera.ray(&pa.1, x[0], x[1]), 1.0), (pb.0, camera.ray(&pb.1, x[2], x[3]), 1.0)];
        let err = intersect_rays(&rays)
            .and_then(|(g, _)| {
                let (ca, ra) = camera.project(&pa.0, &pa.1, &g)?;
                let (cb, rb) = camera.project(&pb.0, &pb.1, &g)?;
                Some((ca - x[0]).hypot(ra - x[1]).max((cb - x[2]).hypot(rb - x[3])))
            })
            .unwrap_or(f64::INFINITY);
        w1 += (err <= 1.0) as usize;
        w3 += (err <= 3.0) as usize;
    }
    println!(
        "{}",
        serde_json::json!({
            "pairs": pairs.len(),
            "matches": n,
            "within_1px": w1 as f64 / n.max(1) as f64,
            "within_3px": w3 as f64 / n.max(1) as f64,
            "matches_within_1px": w1,
        })
    );
    Ok(())
}
