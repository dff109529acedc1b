//! The whole pipeline on the rendered fixture block (frames with truth): image stages, ISO
//! recovering the mounting parameters, and a re-run after one key changes that redoes only the
//! stages downstream of it (asserted through the run summary and the manifests).

use std::path::Path;
use std::process::Command;

use crate::util::{copy_dir, isopipe, ok};

fn run(args: &[&str]) -> String {
    ok(&isopipe(args))
}

fn action(stdout: &str, stage: &str) -> String {
    crate::util::action(&crate::util::actions(stdout), stage)
}

#[test]
fn rendered_block_end_to_end_and_incremental() {
    let d = tempfile::tempdir().unwrap();
    copy_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/rendered_small"), d.path());
    let cfg = d.path().join("pipeline.toml");
    // At the fixture's default density (16000 keypoints per frame, about 43k tracks) every
    // mounting parameter must come back within 3σ of the truth.
    let c = cfg.to_str().unwrap();
    let first = run(&["run", "-q", "-c", c]);
    for s in ["ingest", "features", "pairs", "matches", "tracks", "dg", "iso", "report"] {
        assert_eq!(action(&first, s), "ran", "{s}\n{first}");
    }
    let ws = d.path().join("work");
    let json = |p: &str| -> serde_json::Value { serde_json::from_slice(&std::fs::read(ws.join(p)).unwrap()).unwrap() };
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("truth.json")).unwrap()).unwrap();
    let tracks = json("tracks/report.json");
    assert!(tracks["frames_without_tie_points"].as_array().unwrap().is_empty());
    let rep = json("report/report.json");
    for run_name in ["iso_method1", "iso_method2"] {
        let r = &rep["runs"][run_name];
        for a in 0..3 {
            let est = r["lever_arm_m"][a].as_f64().unwrap();
            let sig = r["lever_arm_sigma_m"][a].as_f64().unwrap();
            let t = truth["lever_arm_m"][a].as_f64().unwrap();
            assert!((est - t).abs() < 3.0 * sig, "{run_name} lever arm[{a}] {est} ± {sig} vs {t}");
            let est = r["boresight_deg"][a].as_f64().unwrap();
            let sig = r["boresight_sigma_arcsec"][a].as_f64().unwrap();
            let t = truth["boresight_deg"][a].as_f64().unwrap();
            assert!(((est - t) * 3600.0).abs() < 3.0 * sig, "{run_name} boresight[{a}] {est} ± {sig}\" vs {t}");
        }
    }
    // DG with the calibrated mounting is far better than with the nominal one.
    let rmse = |run: &str| crate::util::check_rmse_3d(&rep, run);
    assert!(rmse("dg_calibrated") < 0.2 * rmse("dg_nominal"));
    // One key of the tracks stage: tracks and everything after it rerun, the rest is fresh.
    let manifest_fp = |s: &str| json(&format!("{s}/manifest.json"))["fingerprint"].as_str().unwrap().to_string();
    let before: Vec<String> = ["features", "pairs", "matches"].iter().map(|s| manifest_fp(s)).collect();
    let text = std::fs::read_to_string(&cfg).unwrap();
    let changed = if text.contains("min_track_length = 2") {
        text.replace("min_track_length = 2", "min_track_length = 3")
    } else {
        format!("{text}\n[tracks]\nmin_track_length = 3\n")
    };
    std::fs::write(&cfg, changed).unwrap();
    let second = run(&["run", "-q", "-c", c]);
    for s in ["ingest", "features", "pairs", "matches"] {
        assert_eq!(action(&second, s), "fresh", "{s}\n{second}");
    }
    for s in ["tracks", "dg", "iso", "report"] {
        assert_eq!(action(&second, s), "ran", "{s}\n{second}");
    }
    let after: Vec<String> = ["features", "pairs", "matches"].iter().map(|s| manifest_fp(s)).collect();
    assert_eq!(before, after, "upstream manifests untouched");
    assert_eq!(json("tracks/report.json")["track_length_histogram"].get("2"), None, "no 2-ray tracks any more");
}

#[test]
fn a_truncated_frame_is_skipped_with_a_warning_or_stops_the_run_when_configured() {
    let d = tempfile::tempdir().unwrap();
    copy_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/rendered_small"), d.path());
    // Cut a frame in half, as an interrupted copy from the camera card would.
    let frame = d.path().join("frames/img0005.jpg");
    let bytes = std::fs::read(&frame).unwrap();
    std::fs::write(&frame, &bytes[..bytes.len() / 2]).unwrap();
    let cfg = d.path().join("pipeline.toml");
    let c = cfg.to_str().unwrap();
    let out =
        Command::new(env!("CARGO_BIN_EXE_isopipe")).args(["run", "-c", c, "--until", "features"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if out.status.success() {
        // The JPEG decoder may recover a truncated file; then it must still have features.
        let rep: serde_json::Value =
            serde_json::from_slice(&std::fs::read(d.path().join("work/features/report.json")).unwrap()).unwrap();
        let skipped = rep["skipped_unreadable"].as_array().unwrap();
        assert_eq!(
            rep["frames"].as_u64().unwrap() as usize + skipped.len(),
            11,
            "every frame is used or listed: {rep}"
        );
        if skipped.len() == 1 {
            assert!(stderr.contains("skipping unreadable frame") && stderr.contains("img0005"), "{stderr}");
        }
    } else {
        panic!("a truncated frame must not stop the run by default: {stderr}");
    }
    // Garbage bytes are never decodable: skipped by default, fatal with on_unreadable = "fail".
    std::fs::write(&frame, b"not a jpeg at all").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_isopipe"))
        .args(["run", "-q", "-c", c, "--until", "features"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rep: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("work/features/report.json")).unwrap()).unwrap();
    assert_eq!(rep["skipped_unreadable"].as_array().unwrap().len(), 1, "{rep}");
    assert_eq!(rep["frames"], 10);
    let text = std::fs::read_to_string(&cfg).unwrap();
    let strict = if text.contains("on_unreadable = \"skip\"") {
        text.replace("on_unreadable = \"skip\"", "on_unreadable = \"fail\"")
    } else {
        format!("{text}\n[frames]\non_unreadable = \"fail\"\n")
    };
    std::fs::write(&cfg, strict).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_isopipe"))
        .args(["run", "-q", "-c", c, "--until", "features"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("img0005"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Hard ground the tuning never saw in these exact frames: crop rows and orchards (repetitive
/// along the epipolar lines) and low-contrast near-infrared fields, strips flown in alternating
/// directions with staggered, short strip-end overlaps, illumination changing between frames,
/// POS good to 0.1 m / 10″. Through every stage: no frame turned, σ̂0 within 1.3 of the
/// a-priori image σ, every mounting parameter of both methods within 3σ of the truth, and at
/// least 20 tie points in every frame.
#[test]
fn hard_ground_blocks_end_to_end() {
    for (ground, scale) in [("crops", "10"), ("nir", "12")] {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().to_str().unwrap();
        run(&[
            "-q",
            "simulate",
            "--preset",
            "hard_small",
            "--render",
            "--scale",
            scale,
            "--ground",
            ground,
            "--illumination",
            "0.3",
            "--out",
            dir,
        ]);
        run(&["run", "-q", "-c", d.path().join("pipeline.toml").to_str().unwrap()]);
        let ws = d.path().join("work");
        let json =
            |p: &str| -> serde_json::Value { serde_json::from_slice(&std::fs::read(ws.join(p)).unwrap()).unwrap() };
        let truth: serde_json::Value =
            serde_json::from_slice(&std::fs::read(d.path().join("truth.json")).unwrap()).unwrap();
        let flips = json("matches/heading_flips.json");
        assert!(flips["flipped"].as_array().unwrap().is_empty(), "{ground}: correct POS turned: {flips}");
        let tracks = json("tracks/report.json");
        for f in tracks["per_frame"].as_array().unwrap() {
            assert!(f["tie_points"].as_u64().unwrap() >= 20, "{ground}: {f}");
        }
        for m in ["method1", "method2"] {
            let r = json(&format!("iso/{m}/result.json"));
            let s0 = r["sigma0"].as_f64().unwrap();
            assert!(s0 <= 1.3, "{ground} {m}: σ̂0 {s0}");
            assert!(r["quality_flags"].as_array().unwrap().is_empty(), "{ground} {m}: {}", r["quality_flags"]);
            for a in 0..3 {
                let (e, s, t) = (
                    r["lever_arm_m"][a].as_f64().unwrap(),
                    r["lever_arm_sigma_m"][a].as_f64().unwrap(),
                    truth["lever_arm_m"][a].as_f64().unwrap(),
                );
                assert!((e - t).abs() < 3.0 * s, "{ground} {m} lever arm[{a}] {e} ± {s} vs {t}");
                let (e, s, t) = (
                    r["boresight_deg"][a].as_f64().unwrap(),
                    r["boresight_sigma_arcsec"][a].as_f64().unwrap(),
                    truth["boresight_deg"][a].as_f64().unwrap(),
                );
                assert!(((e - t) * 3600.0).abs() < 3.0 * s, "{ground} {m} boresight[{a}] {e} ± {s}\" vs {t}");
            }
        }
    }
}

/// `[features] max_memory_mb`: fewer frames at once, the same features, the stage still fresh
/// (the cap is not a dependency); the stage's report gives its peak resident memory; 0 is an
/// error naming the key.
#[test]
fn a_memory_cap_on_the_features_stage_changes_nothing_but_the_concurrency() {
    let d = tempfile::tempdir().unwrap();
    copy_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/rendered_small"), d.path());
    let cfg = d.path().join("pipeline.toml");
    let c = cfg.to_str().unwrap();
    run(&["run", "-q", "-c", c, "--until", "features"]);
    let dir = d.path().join("work/features");
    let read_all = || {
        let mut files: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "feat"))
            .collect();
        files.sort();
        files.iter().map(|p| std::fs::read(p).unwrap()).collect::<Vec<_>>()
    };
    let uncapped = read_all();
    assert!(!uncapped.is_empty());
    let report = crate::util::json(&dir.join("report.json"));
    assert!(report["peak_rss_mib"].as_f64().unwrap() > 1.0, "{report}");
    let text = std::fs::read_to_string(&cfg).unwrap();
    let with_cap = |mb: u64| {
        if text.contains("[features]") {
            text.replace("[features]", &format!("[features]\nmax_memory_mb = {mb}"))
        } else {
            format!("{text}\n[features]\nmax_memory_mb = {mb}\n")
        }
    };
    std::fs::write(&cfg, with_cap(1)).unwrap();
    let status = run(&["status", "-c", c]);
    assert!(status.lines().any(|l| l.starts_with("features") && l.ends_with("fresh")), "{status}");
    let again = run(&["run", "-q", "-c", c, "--only", "features", "--force"]);
    assert_eq!(action(&again, "features"), "ran", "{again}");
    assert_eq!(read_all(), uncapped, "the same features one frame at a time");
    std::fs::write(&cfg, with_cap(0)).unwrap();
    let out = isopipe(&["run", "-q", "-c", c, "--until", "features"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("features.max_memory_mb must be > 0"), "{out:?}");
}
