//! An oblique five-camera rig through the image stages: rendered frames of every camera
//! (`rendered_rig_oblique5`), features, pairs across the cameras and strips, guided matching
//! under the 45° perspective change, tracks and ISO by both methods, each camera's mounting
//! against the truth.

use std::collections::{BTreeMap, HashSet};

use crate::util::{isopipe, json, ok};
use isopipe::adjust::model::Method;
use isopipe::config::Config;
use isopipe::stages::Ctx;
use isopipe::workspace::Workspace;

/// ω φ κ differences (arcsec), κ and ω wrapped.
fn opk_diff_arcsec(a: &[f64], b: &[f64]) -> [f64; 3] {
    std::array::from_fn(|k| ((a[k] - b[k] + 180.0).rem_euclid(360.0) - 180.0) * 3600.0)
}

fn f(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

#[test]
fn a_rendered_oblique_rig_calibrates_every_camera_through_the_image_stages() {
    let d = tempfile::tempdir().unwrap();
    let blk = d.path().join("rig");
    let b = blk.to_str().unwrap();
    ok(&isopipe(&["-q", "simulate", "--preset", "rendered_rig_oblique5", "--render", "--scale", "10", "--out", b]));
    // 4000 keypoints per 600 × 400 px frame keep the test short (16000 give the same figures
    // within their σ, two minutes longer). Variance components: the tie points are 3× more
    // precise than the configured 0.3 px, the measured targets are not, and the datum part of
    // the mounting (the rig's heading: control and GNSS) must not be scaled by the tie points'
    // σ̂0 ≈ 0.5.
    let cfg = blk.join("pipeline.toml");
    let text = std::fs::read_to_string(&cfg).unwrap();
    assert!(text.contains("max_keypoints = 16000") && text.contains("\n[iso]\n"), "{text}");
    let text = text
        .replace("max_keypoints = 16000", "max_keypoints = 4000")
        .replace("\n[iso]\n", "\n[iso]\nvariance_components = true\n");
    std::fs::write(&cfg, text).unwrap();
    let c = cfg.to_str().unwrap();
    ok(&isopipe(&["run", "-q", "-c", c]));
    let ws = blk.join("work");
    let truth = json(&blk.join("truth.json"));

    // Every frame of every camera went through: 50 frames, each with tie points.
    let ingest = json(&ws.join("ingest/report.json"));
    assert_eq!(ingest["frames"].as_u64(), Some(50), "{ingest}");
    let tracks = json(&ws.join("tracks/report.json"));
    assert!(tracks["frames_without_tie_points"].as_array().unwrap().is_empty(), "{tracks}");

    // Pairs across cameras were matched, among them nadir with the 45° obliques.
    let camera_of = |image: &str| image.rsplit('_').next().unwrap().to_string();
    let matches = json(&ws.join("matches/report.json"));
    let mut inliers: BTreeMap<(String, String), Vec<u64>> = BTreeMap::new();
    for p in matches["per_pair"].as_array().unwrap() {
        if p["verified"].as_bool() == Some(true) && p["left_out_heading_disagrees"].as_bool() == Some(false) {
            let mut k = [camera_of(p["a"].as_str().unwrap()), camera_of(p["b"].as_str().unwrap())];
            k.sort();
            inliers.entry((k[0].clone(), k[1].clone())).or_default().push(p["inliers"].as_u64().unwrap());
        }
    }
    eprintln!("verified pairs by cameras (count, median inliers):");
    for (k, v) in &inliers {
        let mut v = v.clone();
        v.sort_unstable();
        eprintln!("  {k:?}: {} pairs, median {} inliers", v.len(), v[v.len() / 2]);
    }
    let cameras: Vec<String> =
        truth["cameras"].as_array().unwrap().iter().map(|c| c["camera"].as_str().unwrap().to_string()).collect();
    assert_eq!(cameras.len(), 5);
    for cam in &cameras {
        let across = inliers.iter().any(|((a, b), _)| a != b && (a == cam || b == cam));
        assert!(across, "camera {cam} has no verified pair with another camera: {inliers:?}");
    }
    let nadir_oblique: Vec<u64> = inliers
        .iter()
        .filter(|((a, b), _)| a != b && (a == "nadir" || b == "nadir"))
        .flat_map(|(_, v)| v.iter().copied())
        .collect();
    assert!(nadir_oblique.len() >= 10, "{inliers:?}");
    assert!(nadir_oblique.iter().all(|&n| n >= 50), "{nadir_oblique:?}");

    // Every camera's lever arm and boresight within 3σ of the truth, by both methods.
    let truth_of = |name: &str| truth["cameras"].as_array().unwrap().iter().find(|c| c["camera"] == name).unwrap();
    let mut results = Vec::new();
    for m in ["method1", "method2"] {
        let r = json(&ws.join(format!("iso/{m}/result.json")));
        let cams = r["cameras"].as_array().unwrap();
        assert_eq!(cams.len(), 5, "{m}");
        for cr in cams {
            let name = cr["camera"].as_str().unwrap();
            let t = truth_of(name);
            let (la, ls, tla) = (f(&cr["lever_arm_m"]), f(&cr["lever_arm_sigma_m"]), f(&t["lever_arm_m"]));
            let (bs, bsig) = (f(&cr["boresight_deg"]), f(&cr["boresight_sigma_arcsec"]));
            let db = opk_diff_arcsec(&bs, &f(&t["boresight_deg"]));
            eprintln!(
                "{m} {name:8}: lever arm (est − truth)/σ {:+.2} {:+.2} {:+.2}; boresight {:+.2} {:+.2} {:+.2}",
                (la[0] - tla[0]) / ls[0],
                (la[1] - tla[1]) / ls[1],
                (la[2] - tla[2]) / ls[2],
                db[0] / bsig[0],
                db[1] / bsig[1],
                db[2] / bsig[2]
            );
            for a in 0..3 {
                assert!(
                    (la[a] - tla[a]).abs() < 3.0 * ls[a],
                    "{m} {name} lever arm[{a}] {} ± {} vs {}",
                    la[a],
                    ls[a],
                    tla[a]
                );
                assert!(db[a].abs() < 3.0 * bsig[a], "{m} {name} boresight[{a}] off by {}″, σ {}", db[a], bsig[a]);
            }
        }
        results.push(r);
    }

    // Each camera's check points from its own frames: the calibrated mounting does far better
    // than the nominal one (0.15–0.3° off), camera by camera.
    let report = json(&ws.join("report/report.json"));
    let checks = report["camera_checks"].as_array().unwrap();
    assert_eq!(checks.len(), 5, "{report}");
    let rms3 = |r: &serde_json::Value| f(&r["check_rmse_m"]).iter().map(|v| v * v).sum::<f64>();
    for c in checks {
        let runs = &c["runs"];
        for k in ["dg_nominal", "dg_calibrated", "iso_method1", "iso_method2"] {
            assert!(runs[k]["check_count"].as_u64().is_some(), "{c}");
        }
        if runs["dg_nominal"]["check_count"].as_u64().unwrap() >= 2 {
            assert!(rms3(&runs["dg_calibrated"]) < 0.5 * rms3(&runs["dg_nominal"]), "{c}");
        }
    }
    let md = std::fs::read_to_string(ws.join("report/report.md")).unwrap();
    assert!(md.contains("## Check points per camera"), "{md}");

    // Method 1 ≡ Method 2 on the same observations. Each method's outlier tests decide on its
    // own, and an observation at the threshold can go one way in one and the other way in the
    // other; so both are solved again on the block without every observation either rejected,
    // with the tests (and the variance components, which weigh by the same decisions) off.
    let rejected: HashSet<(String, String)> = results
        .iter()
        .flat_map(|r| r["rejected"].as_array().unwrap().iter())
        .map(|o| (o["image"].as_str().unwrap().to_string(), o["point"].as_str().unwrap().to_string()))
        .collect();
    let loaded = Config::load(&cfg).unwrap();
    let ctx = Ctx { cfg: &loaded, ws: Workspace::new(loaded.workspace()), quiet: true };
    let (mut block, _) = ctx.load_block().unwrap();
    let before = block.observations.len();
    let names: Vec<(String, String)> = block
        .observations
        .iter()
        .map(|o| (block.images[o.image].name.clone(), block.points[o.point].name.clone()))
        .collect();
    let mut keep = names.iter().map(|k| !rejected.contains(k));
    block.observations.retain(|_| keep.next().unwrap());
    assert!(before - block.observations.len() >= rejected.len().min(1), "rejected observations taken out");
    let nominal = ctx.nominal_mounting().unwrap();
    let solve = |method: Method| {
        let mut o = isopipe::stages::iso::iso_options(&loaded.config, nominal, method);
        o.huber_sigma = None;
        o.snooping_critical = None;
        o.variance_components = false;
        isopipe::adjust::iso::run_iso(&block, &o).unwrap()
    };
    let (m1, m2) = (solve(Method::Method1), solve(Method::Method2));
    let (mut dl, mut db) = (0.0f64, 0.0f64);
    for (a, b) in m1.cameras.iter().zip(&m2.cameras) {
        let d = opk_diff_arcsec(&a.boresight_deg, &b.boresight_deg);
        for k in 0..3 {
            dl = dl.max((a.lever_arm_m[k] - b.lever_arm_m[k]).abs());
            db = db.max(d[k].abs());
        }
    }
    eprintln!("Method 1 − Method 2 on the same observations: lever arm {:.4} mm, boresight {db:.4}″", dl * 1e3);
    assert!(dl < 1e-4, "Method 1 ≠ Method 2 lever arm by {dl} m");
    assert!(db < 0.1, "Method 1 ≠ Method 2 boresight by {db}″");
}
