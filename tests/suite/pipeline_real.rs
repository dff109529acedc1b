//! The whole pipeline on real frames: 8 DJI frames of shared/data/brighton_beach (strip 1 and
//! the first two frames of strip 2, whose recorded gimbal heading is 180° off), POS and camera
//! from EXIF/XMP, downscaled detection to keep the test fast.

use std::process::Command;

#[test]
fn brighton_beach_subset_end_to_end() {
    let Some(data) = crate::util::shared_data("brighton_beach/images") else { return };
    let d = tempfile::tempdir().unwrap();
    let frames = d.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for i in 18..=25 {
        let name = format!("DJI_00{i}.JPG");
        std::os::unix::fs::symlink(data.join(&name), frames.join(&name)).unwrap();
    }
    let cfg = d.path().join("pipeline.toml");
    std::fs::write(
        &cfg,
        r#"
[input]
images = "frames"
pos = "exif"
[sigma]
image_px = 1.0
pos_position_m = 3.0
pos_attitude_arcsec = 36000.0
[mounting]
boresight_deg = [180.0, 0.0, -90.0]
estimate_lever_arm = false
estimate_boresight = false
[iso]
methods = ["method2"]
[features]
max_keypoints = 3000
working_max_dim_px = 1600
"#,
    )
    .unwrap();
    let out =
        Command::new(env!("CARGO_BIN_EXE_isopipe")).args(["run", "-q", "-c", cfg.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let ws = d.path().join("work");
    let read = |p: &str| -> serde_json::Value { serde_json::from_slice(&std::fs::read(ws.join(p)).unwrap()).unwrap() };
    let ingest = read("ingest/report.json");
    assert_eq!(ingest["frames"], 8);
    let pairs = read("pairs/report.json");
    assert!(pairs["pairs"].as_u64().unwrap() < pairs["exhaustive_pairs"].as_u64().unwrap());
    let matches = read("matches/report.json");
    let flipped: Vec<&str> =
        matches["heading_flips"]["flipped"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(flipped, ["DJI_0024.JPG", "DJI_0025.JPG"], "the strip-2 frames' heading is 180° off");
    // Pairs across the strips are matched under the hypothesis that the later frame's heading
    // is turned, and the pair inside strip 2 under both turned.
    let per_pair = matches["per_pair"].as_array().unwrap();
    let under =
        |h: serde_json::Value| per_pair.iter().filter(|p| p["verified"] == true && p["heading_flipped"] == h).count();
    assert!(under(serde_json::json!([false, true])) >= 2, "{per_pair:?}");
    assert!(under(serde_json::json!([true, true])) >= 1, "{per_pair:?}");
    let tracks = read("tracks/report.json");
    assert!(tracks["frames_without_tie_points"].as_array().unwrap().is_empty(), "every frame is tied");
    assert!(tracks["tracks"].as_u64().unwrap() > 500, "{}", tracks["tracks"]);
    let report = read("report/report.json");
    let iso = &report["runs"]["iso_method2"];
    let dg = &report["runs"]["dg_nominal"];
    let iso_rms = iso["image_residual_rms_px"].as_f64().unwrap();
    assert!(iso_rms < 1.5, "ISO reprojection RMS {iso_rms} px");
    assert!(dg["image_residual_rms_px"].as_f64().unwrap() > 10.0 * iso_rms, "ISO removes the DG parallax");
}
