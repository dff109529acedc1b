//! The command line end to end on simulated blocks: run, incremental re-runs through the
//! manifests, status, compare, error exits, report keys, determinism and the fixture.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::util::{action, actions, isopipe, ok};

fn simulate_small(dir: &Path) -> PathBuf {
    ok(&isopipe(&["simulate", "--preset", "small", "--out", dir.to_str().unwrap()]));
    dir.join("pipeline.toml")
}

#[test]
fn run_then_rerun_only_what_changed() {
    let d = tempfile::tempdir().unwrap();
    let cfg = simulate_small(d.path());
    let c = cfg.to_str().unwrap();
    let first = ok(&isopipe(&["run", "-c", c, "--quiet"]));
    let a = actions(&first);
    for s in ["ingest", "dg", "iso", "report"] {
        assert_eq!(action(&a, s), "ran", "{s}: {first}");
    }
    assert_eq!(action(&a, "features"), "skipped");
    assert!(first.contains("## Mounting parameters"), "prints the comparison");
    // Nothing changed: everything fresh.
    let again = actions(&ok(&isopipe(&["run", "-c", c, "--quiet"])));
    assert!(again.iter().all(|(_, x)| x == "fresh"), "{again:?}");
    // A DG-only key: dg and report rerun, iso stays.
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("min_rays = 2", "min_rays = 3")).unwrap();
    let status = ok(&isopipe(&["status", "-c", c]));
    assert!(status.contains("dg       stale: key `dg` changed"), "{status}");
    let a = actions(&ok(&isopipe(&["run", "-c", c, "--quiet"])));
    assert_eq!(
        (action(&a, "ingest"), action(&a, "dg"), action(&a, "iso"), action(&a, "report")),
        ("fresh".into(), "ran".into(), "ran".into(), "ran".into()),
        "{a:?}"
    );
    // (iso depends on [dg] too: its DG-calibrated run uses min_rays.) A sigma key reruns dg, iso.
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("pos_attitude_arcsec = 10.0", "pos_attitude_arcsec = 12.0")).unwrap();
    let a = actions(&ok(&isopipe(&["run", "-c", c, "--quiet"])));
    assert_eq!(
        (action(&a, "ingest"), action(&a, "dg"), action(&a, "iso")),
        ("fresh".into(), "ran".into(), "ran".into()),
        "{a:?}"
    );
    // Manifests agree: every stage fresh now.
    let status = ok(&isopipe(&["status", "-c", c]));
    let (per_stage, summary) = status.split_once("\n\n").unwrap_or_else(|| panic!("{status}"));
    assert!(per_stage.lines().all(|l| l.ends_with("fresh")), "{status}");
    assert_eq!(summary.trim(), "run: nothing to redo", "{status}");
    // --only iso reruns just that stage on the external tracks.
    let a = actions(&ok(&isopipe(&["run", "-c", c, "--only", "iso", "--quiet"])));
    assert_eq!(a, vec![("iso".to_string(), "ran".to_string())]);
    // An edited input makes ingest stale; --only iso then refuses to use stale upstream.
    let obs = d.path().join("observations.csv");
    let text = std::fs::read_to_string(&obs).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines.pop();
    std::fs::write(&obs, lines.join("\n") + "\n").unwrap();
    let out = isopipe(&["run", "-c", c, "--only", "iso", "--quiet"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs stage `ingest`"));
    let status = ok(&isopipe(&["status", "-c", c]));
    assert!(status.contains("ingest   stale: input") && status.contains("observations.csv` changed"), "{status}");
}

#[test]
fn the_configuration_path_as_given_does_not_make_a_run_stale() {
    // Run from the project folder with a relative path, then ask from elsewhere with the
    // absolute one (and the other way round): the same inputs, so everything stays fresh.
    let d = tempfile::tempdir().unwrap();
    let cfg = simulate_small(d.path());
    let from_folder = |args: &[&str]| {
        ok(&Command::new(env!("CARGO_BIN_EXE_isopipe")).args(args).current_dir(d.path()).output().unwrap())
    };
    from_folder(&["run", "-q", "-c", "pipeline.toml"]);
    let status = ok(&isopipe(&["status", "-c", cfg.to_str().unwrap()]));
    let (per_stage, summary) = status.split_once("\n\n").unwrap_or_else(|| panic!("{status}"));
    assert!(per_stage.lines().all(|l| l.ends_with("fresh")), "{status}");
    assert_eq!(summary.trim(), "run: nothing to redo", "{status}");
    let a = actions(&ok(&isopipe(&["run", "-q", "-c", cfg.to_str().unwrap()])));
    assert!(a.iter().all(|(_, x)| x == "fresh"), "{a:?}");
    let a = actions(&from_folder(&["run", "-q", "-c", "./pipeline.toml"]));
    assert!(a.iter().all(|(_, x)| x == "fresh"), "{a:?}");
}

#[test]
fn report_json_keys_and_deterministic_tables() {
    let d = tempfile::tempdir().unwrap();
    let cfg = simulate_small(d.path());
    let c = cfg.to_str().unwrap();
    let ws1 = d.path().join("ws1");
    let ws2 = d.path().join("ws2");
    ok(&isopipe(&["run", "-c", c, "--quiet", "--workspace", ws1.to_str().unwrap()]));
    ok(&isopipe(&["run", "-c", c, "--quiet", "--workspace", ws2.to_str().unwrap()]));
    let rep: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws1.join("report/report.json")).unwrap()).unwrap();
    for run in ["dg_nominal", "dg_calibrated", "iso_method1", "iso_method2"] {
        let r = &rep["runs"][run];
        for key in [
            "sigma0_mm",
            "lever_arm_m",
            "boresight_deg",
            "check_rmse_m",
            "check_count",
            "mean_abs_correlation",
            "lever_arm_sigma_m",
            "boresight_sigma_arcsec",
        ] {
            assert!(r.get(key).is_some(), "runs.{run}.{key} missing");
        }
        assert_eq!(r["check_rmse_m"].as_array().unwrap().len(), 3);
    }
    assert!(rep["runs"]["iso_method2"]["lever_arm_sigma_m"].is_array());
    // DG with the calibrated mounting is clearly better than DG with the nominal one.
    let rmse = |run: &str| crate::util::check_rmse_3d(&rep, run);
    assert!(rmse("dg_calibrated") < 0.2 * rmse("dg_nominal"), "{} vs {}", rmse("dg_calibrated"), rmse("dg_nominal"));
    // Same inputs, same config: byte-identical tables.
    for t in [
        "iso/method1/eop.csv",
        "iso/method2/points.csv",
        "dg/dg_nominal_points.csv",
        "report/check_points.csv",
        "report/report.md",
    ] {
        assert_eq!(std::fs::read(ws1.join(t)).unwrap(), std::fs::read(ws2.join(t)).unwrap(), "{t} differs");
    }
    // compare: identical → 0; a changed run → 1.
    ok(&isopipe(&["compare", ws1.to_str().unwrap(), ws2.to_str().unwrap()]));
    let mut other = rep.clone();
    other["runs"]["iso_method1"]["lever_arm_m"][0] =
        serde_json::json!(rep["runs"]["iso_method1"]["lever_arm_m"][0].as_f64().unwrap() + 0.01);
    let f = d.path().join("other.json");
    std::fs::write(&f, serde_json::to_vec(&other).unwrap()).unwrap();
    let out = isopipe(&["compare", ws1.to_str().unwrap(), f.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stdout));
    assert!(String::from_utf8_lossy(&out.stdout).contains("OUT"));
    // Plots exist and are SVG.
    for p in ["block_layout.svg", "check_errors.svg", "residuals.svg"] {
        assert!(std::fs::read_to_string(ws1.join("report").join(p)).unwrap().starts_with("<svg"));
    }
}

#[test]
fn errors_exit_2_and_name_the_problem() {
    let d = tempfile::tempdir().unwrap();
    let cfg = simulate_small(d.path());
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("image_px = 0.5", "image_px = -0.5\nbogus = 1")).unwrap();
    let out = isopipe(&["run", "-c", cfg.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.starts_with("error: "), "{err}");
    assert!(
        err.contains("sigma.image_px: a standard deviation must be > 0") && err.contains("sigma.bogus: unknown key"),
        "{err}"
    );
    // A malformed POS line names file, line and column.
    std::fs::write(&cfg, text).unwrap();
    let pos = d.path().join("pos.csv");
    let p = std::fs::read_to_string(&pos).unwrap();
    let bad: Vec<String> =
        p.lines().enumerate().map(|(i, l)| if i == 3 { l.replacen(',', ",x", 2) } else { l.to_string() }).collect();
    std::fs::write(&pos, bad.join("\n")).unwrap();
    let out = isopipe(&["run", "-c", cfg.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("pos.csv:4: column `x`: expected a number"), "{err}");
    // Unknown stage names are refused.
    let out = isopipe(&["run", "-c", cfg.to_str().unwrap(), "--only", "bundle"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("invalid value 'bundle'") && err.contains("possible values"), "{err}");
}

#[test]
fn fixture_is_the_simulation_of_its_preset() {
    // fixtures/habib2010 is `isopipe simulate --preset habib2010`: seeds are reproducible.
    let d = tempfile::tempdir().unwrap();
    ok(&isopipe(&["simulate", "--preset", "habib2010", "--out", d.path().to_str().unwrap()]));
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/habib2010");
    for f in ["pos.csv", "control.csv", "observations.csv", "pipeline.toml", "truth.json"] {
        assert_eq!(
            std::fs::read(d.path().join(f)).unwrap(),
            std::fs::read(fixture.join(f)).unwrap(),
            "{f} differs from a fresh simulation"
        );
    }
    // Another seed gives other noise.
    let e = tempfile::tempdir().unwrap();
    ok(&isopipe(&["simulate", "--preset", "habib2010", "--seed", "2", "--out", e.path().to_str().unwrap()]));
    assert_ne!(std::fs::read(e.path().join("pos.csv")).unwrap(), std::fs::read(fixture.join("pos.csv")).unwrap());
}

#[test]
fn colmap_export_imports_back_as_tracks() {
    let d = tempfile::tempdir().unwrap();
    let cfg = simulate_small(d.path());
    ok(&isopipe(&["run", "-c", cfg.to_str().unwrap(), "--quiet"]));
    let model = d.path().join("work/report/export/colmap");
    for f in ["cameras.txt", "images.txt", "points3D.txt"] {
        assert!(model.join(f).is_file(), "{f}");
    }
    assert!(std::fs::read_to_string(d.path().join("work/report/export/points.ply")).unwrap().starts_with("ply"));
    // The exported tracks as the only observations of a new run (no images, no control).
    let text = std::fs::read_to_string(&cfg).unwrap();
    let imported = text
        .replace("observations = [\"observations.csv\"]", &format!("observations = [\"{}\"]", model.display()))
        .replace("workspace = \"work\"", "workspace = \"work2\"")
        .replace("control = \"control.csv\"\n", "")
        .replace("methods = [\"method1\", \"method2\"]", "methods = [\"method2\"]");
    let cfg2 = d.path().join("imported.toml");
    std::fs::write(&cfg2, imported).unwrap();
    // Without the vertical control point the lever arm z is not determined: fix the mounting.
    let t = std::fs::read_to_string(&cfg2).unwrap().replace("estimate_lever_arm = true", "estimate_lever_arm = false");
    std::fs::write(&cfg2, t).unwrap();
    ok(&isopipe(&["run", "-c", cfg2.to_str().unwrap(), "--quiet", "--until", "iso"]));
    let a: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("work/ingest/report.json")).unwrap()).unwrap();
    let b: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("work2/ingest/report.json")).unwrap()).unwrap();
    let n_points = |v: &serde_json::Value| v["points"].as_u64().unwrap();
    assert!(n_points(&b) + 5 >= n_points(&a), "{} imported points vs {}", n_points(&b), n_points(&a));
}

#[test]
fn export_writes_the_iso_result_in_each_exchange_format() {
    use isopipe::io::export::{parse_metashape_xml, parse_opk_text};
    let d = tempfile::tempdir().unwrap();
    let cfg = simulate_small(d.path());
    let c = cfg.to_str().unwrap();
    ok(&isopipe(&["run", "-c", c, "--quiet"]));
    let result: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("work/iso/method2/result.json")).unwrap()).unwrap();
    let images = result["images"].as_array().unwrap();
    let out = |f: &str| d.path().join(format!("export.{f}"));
    for f in ["opk", "opensfm", "metashape-xml"] {
        let so =
            ok(&isopipe(&["export", "-c", c, "--format", f, "--run", "method2", "--out", out(f).to_str().unwrap()]));
        assert!(so.starts_with(&format!("{} images", images.len())), "{so}");
    }
    // The OPK text holds the result's EOP (block frame, degrees).
    let opk = parse_opk_text(&out("opk"), &std::fs::read(out("opk")).unwrap()).unwrap();
    let metashape =
        parse_metashape_xml(&out("metashape-xml"), &std::fs::read_to_string(out("metashape-xml")).unwrap()).unwrap();
    for (i, im) in images.iter().enumerate() {
        let v = |k: &str, j: usize| im[k][j].as_f64().unwrap();
        assert_eq!(opk[i].0, im["image"].as_str().unwrap());
        for j in 0..3 {
            assert!((opk[i].1[j] - v("center_m", j)).abs() < 1e-6 && (opk[i].2[j] - v("opk_deg", j)).abs() < 1e-6);
            assert!((metashape.cameras[i].pose.center_m[j] - v("center_m", j)).abs() < 1e-9);
        }
    }
    let rec: serde_json::Value = serde_json::from_slice(&std::fs::read(out("opensfm")).unwrap()).unwrap();
    assert_eq!(rec[0]["shots"].as_object().unwrap().len(), images.len());
    // A run the configuration did not make is named.
    let e = isopipe(&["export", "-c", c, "--format", "opk", "--run", "two_step", "--out", out("x").to_str().unwrap()]);
    assert_eq!(e.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&e.stderr).contains("no ISO result `two_step`"));
}

#[test]
fn a_run_killed_at_any_point_is_completed_by_the_next_run_with_identical_results() {
    let d = tempfile::tempdir().unwrap();
    let cfg = simulate_small(d.path());
    let c = cfg.to_str().unwrap();
    let reference = d.path().join("ref");
    ok(&isopipe(&["run", "-c", c, "--quiet", "--workspace", reference.to_str().unwrap()]));
    let tables = [
        "iso/method1/eop.csv",
        "iso/method2/points.csv",
        "dg/dg_nominal_points.csv",
        "report/check_points.csv",
        "report/report.md",
    ];
    // Kill after a spread of delays (deterministic, covering ingest to report).
    for (i, delay_ms) in [5u64, 40, 120, 250, 400, 700].iter().enumerate() {
        let ws = d.path().join(format!("ws{i}"));
        let mut child = Command::new(env!("CARGO_BIN_EXE_isopipe"))
            .args(["run", "-c", c, "--quiet", "--workspace", ws.to_str().unwrap()])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(*delay_ms));
        let _ = child.kill(); // SIGKILL: no chance to clean up
        let _ = child.wait();
        ok(&isopipe(&["run", "-c", c, "--quiet", "--workspace", ws.to_str().unwrap()]));
        for t in tables {
            assert_eq!(
                std::fs::read(ws.join(t)).unwrap(),
                std::fs::read(reference.join(t)).unwrap(),
                "{t} after a kill at {delay_ms} ms"
            );
        }
        let status = ok(&isopipe(&["status", "-c", c, "--workspace", ws.to_str().unwrap()]));
        let (per_stage, summary) = status.split_once("\n\n").unwrap_or_else(|| panic!("{status}"));
        assert!(per_stage.lines().all(|l| l.ends_with("fresh")), "{status}");
        assert_eq!(summary.trim(), "run: nothing to redo", "{status}");
    }
}

#[test]
fn inputs_inside_the_written_workspace_are_refused_even_through_symlinks() {
    let d = tempfile::tempdir().unwrap();
    let cfg = simulate_small(d.path());
    // Move the POS into a stage folder of the workspace and point at it through a symlink.
    let stage = d.path().join("work/ingest");
    std::fs::create_dir_all(&stage).unwrap();
    std::fs::rename(d.path().join("pos.csv"), stage.join("pos.csv")).unwrap();
    std::os::unix::fs::symlink(stage.join("pos.csv"), d.path().join("pos.csv")).unwrap();
    let before = std::fs::read(stage.join("pos.csv")).unwrap();
    let out = isopipe(&["run", "-c", cfg.to_str().unwrap(), "--quiet"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("inside the workspace folders isopipe writes"), "{err}");
    assert_eq!(std::fs::read(stage.join("pos.csv")).unwrap(), before, "the input is untouched");
}

#[test]
fn simulate_on_a_dem_raster_puts_points_on_the_dem() {
    let d = tempfile::tempdir().unwrap();
    let block = String::from_utf8(isopipe(&["simulate", "--preset", "small", "--print-block"]).stdout).unwrap();
    let start = block.find("[terrain]").unwrap();
    let end = block[start..].find("\n\n").map(|e| start + e).unwrap_or(block.len());
    let dem_block = format!("{}[terrain]\nkind = \"dem\"\npath = \"hills.asc\"\n{}", &block[..start], &block[end..]);
    std::fs::write(d.path().join("block.toml"), dem_block).unwrap();
    // A 2 km × 2 km DEM with a 30 m hill, 20 m cells.
    let mut asc = String::from("ncols 101\nnrows 101\nxllcorner -500\nyllcorner -700\ncellsize 20\n");
    let h = |x: f64, y: f64| 30.0 * (-((x - 500.0).powi(2) + (y - 200.0).powi(2)) / (2.0 * 300.0f64.powi(2))).exp();
    for r in (0..101).rev() {
        let row: Vec<String> =
            (0..101).map(|c| format!("{:.3}", h(-490.0 + 20.0 * c as f64, -690.0 + 20.0 * r as f64))).collect();
        asc += &(row.join(" ") + "\n");
    }
    std::fs::write(d.path().join("hills.asc"), asc).unwrap();
    let out = d.path().join("blk");
    ok(&isopipe(&[
        "simulate",
        "--block",
        d.path().join("block.toml").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let truth: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("truth.json")).unwrap()).unwrap();
    let pts = truth["points"].as_array().unwrap();
    assert!(pts.len() > 100);
    let zmax = pts.iter().map(|p| p["position_m"][2].as_f64().unwrap()).fold(f64::MIN, f64::max);
    assert!(zmax > 20.0, "points follow the hill: max z {zmax}");
    for p in pts.iter().take(50) {
        let (x, y, z) = (
            p["position_m"][0].as_f64().unwrap(),
            p["position_m"][1].as_f64().unwrap(),
            p["position_m"][2].as_f64().unwrap(),
        );
        assert!((z - h(x, y)).abs() < 0.5, "point at ({x}, {y}): z {z} vs DEM {}", h(x, y));
    }
    ok(&isopipe(&["run", "-q", "-c", out.join("pipeline.toml").to_str().unwrap(), "--until", "iso"]));
}

/// Every artifact of a run whose points include single-ray and degenerate cases reads back:
/// JSON through the typed readers of the stages that consume it, CSV, Markdown and SVG with
/// no `NaN` or `inf` in them (a non-finite number written as JSON `null` broke the report
/// stage once: `invalid type: null, expected f64`).
#[test]
fn artifacts_of_a_run_with_degenerate_points_all_read_back() {
    let d = tempfile::tempdir().unwrap();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/habib2010");
    for f in ["pos.csv", "control.csv", "observations.csv", "pipeline.toml"] {
        std::fs::copy(fixture.join(f), d.path().join(f)).unwrap();
    }
    let mut obs = std::fs::read_to_string(d.path().join("observations.csv")).unwrap();
    // One ray only; two rays from the same strip at the same pixel (nearly parallel); two
    // rays from frames that do not overlap (skew rays that do not meet); a check point and a
    // full control point seen once.
    obs += "img0001,deg_single,4000.0,3000.0\n";
    obs += "img0002,deg_parallel,4500.0,3300.0\nimg0003,deg_parallel,4500.2,3300.1\n";
    obs += "img0001,deg_skew,1000.0,1000.0\nimg0024,deg_skew,8000.0,6000.0\n";
    obs += "img0005,chk_single,2000.0,2500.0\n";
    obs += "img0007,gcp_single,3000.0,2000.0\n";
    std::fs::write(d.path().join("observations.csv"), obs).unwrap();
    let mut control = std::fs::read_to_string(d.path().join("control.csv")).unwrap();
    control += "chk_single,10.0,20.0,0.0,,,,check\ngcp_single,700.0,100.0,0.0,0.05,0.05,0.05,full\n";
    std::fs::write(d.path().join("control.csv"), control).unwrap();
    let cfg = d.path().join("pipeline.toml");
    ok(&isopipe(&["run", "-q", "-c", cfg.to_str().unwrap()]));
    let ws = d.path().join("work");
    let mut files = Vec::new();
    let mut stack = vec![ws.clone()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                files.push(p);
            }
        }
    }
    let mut typed = 0;
    for p in &files {
        let bytes = std::fs::read(p).unwrap();
        let rel = p.strip_prefix(&ws).unwrap().to_string_lossy().to_string();
        match p.extension().and_then(|e| e.to_str()) {
            Some("json") => {
                let v: serde_json::Value =
                    serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("{rel}: not JSON: {e}"));
                assert!(v.is_object() || v.is_array(), "{rel}");
                if rel.starts_with("dg/dg_nominal.json") || rel == "iso/dg_calibrated.json" {
                    serde_json::from_slice::<isopipe::dg::DgRun>(&bytes).unwrap_or_else(|e| panic!("{rel}: {e}"));
                    typed += 1;
                } else if rel.ends_with("/result.json") {
                    serde_json::from_slice::<isopipe::adjust::iso::IsoResult>(&bytes)
                        .unwrap_or_else(|e| panic!("{rel}: {e}"));
                    typed += 1;
                } else if rel == "report/report.json" {
                    isopipe::stages::report::load_report(p).unwrap_or_else(|e| panic!("{rel}: {e}"));
                    typed += 1;
                }
            }
            Some("csv") | Some("md") | Some("svg") | Some("txt") | Some("ply") => {
                let text = String::from_utf8_lossy(&bytes);
                for bad in ["NaN", "nan,", ",inf", "-inf", "null"] {
                    assert!(!text.contains(bad), "{rel} holds `{bad}`");
                }
            }
            _ => {}
        }
    }
    assert_eq!(typed, 5, "dg_nominal, dg_calibrated, two ISO results and the report were read back");
    // The degenerate points are named as left out, not carried as NaN.
    let r: isopipe::adjust::iso::IsoResult =
        serde_json::from_slice(&std::fs::read(ws.join("iso/method2/result.json")).unwrap()).unwrap();
    for p in ["deg_single", "deg_parallel", "deg_skew"] {
        assert!(!r.points.iter().any(|x| x.point == p), "{p} adjusted");
    }
}

/// The stage states `status` prints, by stage.
fn states(status: &str) -> std::collections::BTreeMap<String, String> {
    status
        .lines()
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            Some((it.next()?.to_string(), it.next()?.trim_end_matches(':').to_string()))
        })
        .collect()
}

#[test]
fn no_artifact_of_an_earlier_configuration_reaches_the_report_or_stays_on_disk() {
    let d = tempfile::tempdir().unwrap();
    ok(&isopipe(&["simulate", "--preset", "habib2010_control", "--out", d.path().to_str().unwrap()]));
    let cfg = d.path().join("pipeline.toml");
    let c = cfg.to_str().unwrap();
    let text = std::fs::read_to_string(&cfg).unwrap();
    let methods = "methods = [\"method1\", \"method2\"]";
    assert!(text.contains(methods), "{text}");
    std::fs::write(&cfg, text.replace(methods, "methods = [\"method1\"]")).unwrap();
    let log = d.path().join("run.log");
    ok(&isopipe(&["run", "-q", "--log", log.to_str().unwrap(), "-c", c]));
    // --log: plain lines, one per stage start and end, even with --quiet.
    let lines = std::fs::read_to_string(&log).unwrap();
    for want in
        ["stage ingest: started (missing)", "stage features: skipped in", "stage iso: ran in", "stage report: ran in"]
    {
        assert!(lines.contains(want), "{want} not in\n{lines}");
    }
    let ws = d.path().join("work");
    let report = |ws: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(ws.join("report/report.json")).unwrap()).unwrap()
    };
    assert!(report(&ws)["runs"].get("dg_calibrated").is_some());
    assert!(ws.join("iso/method1/result.json").exists());
    // Switch to the two-step baseline: the single-step DG-calibrated run and method1's folder
    // are gone, from the report and from the disk.
    std::fs::write(&cfg, text.replace(methods, "methods = [\"two_step\"]")).unwrap();
    let status = states(&ok(&isopipe(&["status", "-c", c])));
    assert_eq!(status["ingest"], "fresh", "{status:?}");
    assert_eq!(status["dg"], "fresh", "{status:?}");
    assert_eq!(status["iso"], "stale", "{status:?}");
    assert_eq!(status["report"], "stale", "{status:?}");
    ok(&isopipe(&["run", "-q", "-c", c]));
    let runs = report(&ws)["runs"].as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    assert_eq!(runs, ["dg_nominal", "dg_two_step", "iso_two_step"], "{runs:?}");
    assert!(!ws.join("iso/method1").exists() && !ws.join("iso/dg_calibrated.json").exists());
    // A key only the adjustment stages read: ingest stays fresh, dg, iso and report are stale.
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("max_iterations = 50", "max_iterations = 40")).unwrap();
    let text = ok(&isopipe(&["status", "-c", c]));
    let status = states(&text);
    assert_eq!((status["ingest"].as_str(), status["dg"].as_str(), status["iso"].as_str()), ("fresh", "fresh", "stale"));
    assert_eq!(status["report"], "waiting", "{status:?}");
    // What a run would redo, and what it took the last time.
    let cost = text.lines().find(|l| l.starts_with("run: ")).unwrap_or_else(|| panic!("{text}"));
    assert!(cost.starts_with("run: redoes 2 stage(s) (iso, report); last time they took "), "{cost}");
    // The whole [iso] section deleted: its defaults (method1 and method2); nothing of the
    // two-step run stays in the report or on disk.
    let text = std::fs::read_to_string(&cfg).unwrap();
    let start = text.find("[iso]").unwrap();
    let end = start + text[start..].find("\n[dg]").unwrap();
    std::fs::write(&cfg, format!("{}{}", &text[..start], &text[end + 1..])).unwrap();
    ok(&isopipe(&["run", "-q", "-c", c]));
    let runs = report(&ws)["runs"].as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    assert_eq!(runs, ["dg_calibrated", "dg_nominal", "iso_method1", "iso_method2"], "{runs:?}");
    let mut on_disk: Vec<String> =
        std::fs::read_dir(ws.join("iso")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into()).collect();
    on_disk.sort();
    assert!(!on_disk.iter().any(|f| f.contains("two_step")), "{on_disk:?}");
    assert!(on_disk.contains(&"method1".to_string()) && on_disk.contains(&"method2".to_string()), "{on_disk:?}");
}

#[test]
#[cfg_attr(not(feature = "opencv"), ignore = "the image stages need OpenCV")]
fn the_terrain_height_leaves_features_fresh_and_switching_to_external_tracks_drops_the_frame_ties() {
    let d = tempfile::tempdir().unwrap();
    let b = d.path().join("blk");
    ok(&isopipe(&[
        "simulate",
        "--preset",
        "rendered_small",
        "--render",
        "--scale",
        "25",
        "--out",
        b.to_str().unwrap(),
        "-q",
    ]));
    let cfg = b.join("pipeline.toml");
    let c = cfg.to_str().unwrap();
    ok(&isopipe(&["run", "-q", "-c", c]));
    let ws = b.join("work");
    assert!(ws.join("tracks/observations.csv").exists());
    // One key per stage: that stage is stale, its upstream stays fresh, the stages after it wait.
    let text = std::fs::read_to_string(&cfg).unwrap();
    let order = ["ingest", "features", "pairs", "matches", "tracks", "dg", "iso", "report"];
    for (from, to, stage) in [
        ("max_keypoints = 16000", "max_keypoints = 15000", "features"),
        ("min_overlap = 0.2", "min_overlap = 0.25", "pairs"),
        ("search_radius_px = 40.0", "search_radius_px = 30.0", "matches"),
        ("min_track_length = 2", "min_track_length = 3", "tracks"),
        ("min_rays = 2", "min_rays = 3", "dg"),
        ("max_iterations = 50", "max_iterations = 40", "iso"),
    ] {
        assert!(text.contains(from), "{from}");
        std::fs::write(&cfg, text.replace(from, to)).unwrap();
        let status = states(&ok(&isopipe(&["status", "-c", c])));
        let k = order.iter().position(|s| *s == stage).unwrap();
        for (i, s) in order.iter().enumerate() {
            let want = if i < k {
                "fresh"
            } else if i == k {
                "stale"
            } else {
                status[*s].as_str()
            };
            assert_eq!(status[*s], want, "{from} → {to}: {status:?}");
        }
        // dg and iso both read [dg]; every other later stage waits on the changed one.
        assert!(order[k + 1..].iter().all(|s| status[*s] == "waiting" || (stage == "dg" && *s == "iso")), "{status:?}");
    }
    std::fs::write(&cfg, &text).unwrap();
    // [frames] terrain_height_m is read by ingest (plausibility warnings), pairs and — through
    // the pairs' priors — later stages; features does not read it.
    let text = std::fs::read_to_string(&cfg).unwrap();
    assert!(text.contains("terrain_height_m = 0.0\n"), "{text}");
    std::fs::write(&cfg, text.replace("terrain_height_m = 0.0\n", "terrain_height_m = 3.0\n")).unwrap();
    let status = states(&ok(&isopipe(&["status", "-c", c])));
    assert_eq!(status["ingest"], "stale", "{status:?}");
    assert_eq!(status["features"], "waiting", "{status:?}");
    assert_eq!(status["pairs"], "stale", "{status:?}");
    let a = actions(&ok(&isopipe(&["run", "-q", "-c", c])));
    assert_eq!(
        (action(&a, "ingest"), action(&a, "features"), action(&a, "pairs")),
        ("ran".into(), "fresh".into(), "ran".into())
    );
    // Frames → external observations only: the image stages are skipped, their folders emptied,
    // and the block holds only the operator observations.
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("images = \"frames\"\n", "")).unwrap();
    ok(&isopipe(&["run", "-q", "-c", c]));
    assert!(!ws.join("tracks/observations.csv").exists());
    assert!(!ws.join("features").read_dir().unwrap().any(|e| e
        .unwrap()
        .path()
        .extension()
        .is_some_and(|x| x == "feat")));
    let ops = std::fs::read_to_string(b.join("control_observations.csv")).unwrap().lines().count() - 1;
    let iso: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.join("iso/method1/result.json")).unwrap()).unwrap();
    let used: usize = iso["groups"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|g| g["group"] == "image")
        .map(|g| g["count"].as_u64().unwrap() as usize)
        .sum();
    assert!(used > 0 && used <= ops, "image observations in ISO {used}, operator rows {ops}");
}

/// Geodesy, written here independently of `isopipe::geometry` and `isopipe::crs`: WGS84 by its
/// defining constants, ECEF ↔ geodetic by Heikkinen's closed form, the ENU axes at a point.
#[cfg_attr(not(feature = "proj"), allow(dead_code))] // the UTM test uses all of it
mod wgs84 {
    pub type M3 = [[f64; 3]; 3];
    const A: f64 = 6_378_137.0;
    const F: f64 = 1.0 / 298.257_223_563;

    pub fn ecef(lat: f64, lon: f64, h: f64) -> [f64; 3] {
        let e2 = F * (2.0 - F);
        let n = A / (1.0 - e2 * lat.sin().powi(2)).sqrt();
        [(n + h) * lat.cos() * lon.cos(), (n + h) * lat.cos() * lon.sin(), (n * (1.0 - e2) + h) * lat.sin()]
    }

    /// Heikkinen (1982), exact closed form: latitude, longitude (rad), ellipsoidal height.
    pub fn geodetic(p: [f64; 3]) -> (f64, f64, f64) {
        let b = A * (1.0 - F);
        let e2 = F * (2.0 - F);
        let ep2 = (A * A - b * b) / (b * b);
        let r = p[0].hypot(p[1]);
        let ff = 54.0 * b * b * p[2] * p[2];
        let g = r * r + (1.0 - e2) * p[2] * p[2] - e2 * (A * A - b * b);
        let c = e2 * e2 * ff * r * r / (g * g * g);
        let s = (1.0 + c + (c * c + 2.0 * c).sqrt()).cbrt();
        let pp = ff / (3.0 * (s + 1.0 / s + 1.0).powi(2) * g * g);
        let q = (1.0 + 2.0 * e2 * e2 * pp).sqrt();
        let r0 = -(pp * e2 * r) / (1.0 + q)
            + (0.5 * A * A * (1.0 + 1.0 / q) - pp * (1.0 - e2) * p[2] * p[2] / (q * (1.0 + q)) - 0.5 * pp * r * r)
                .sqrt();
        let u = ((r - e2 * r0).powi(2) + p[2] * p[2]).sqrt();
        let v = ((r - e2 * r0).powi(2) + (1.0 - e2) * p[2] * p[2]).sqrt();
        let z0 = b * b * p[2] / (A * v);
        let h = u * (1.0 - b * b / (A * v));
        ((p[2] + ep2 * z0).atan2(r), p[1].atan2(p[0]), h)
    }

    /// Columns: east, north, up at (lat, lon) in ECEF.
    pub fn ecef_from_enu(lat: f64, lon: f64) -> M3 {
        let (sl, cl) = lat.sin_cos();
        let (so, co) = lon.sin_cos();
        [[-so, -sl * co, cl * co], [co, -sl * so, cl * so], [0.0, cl, sl]]
    }

    pub fn mul(a: &M3, b: &M3) -> M3 {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        m
    }
    pub fn apply(a: &M3, v: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|i| (0..3).map(|k| a[i][k] * v[k]).sum())
    }
    pub fn t(a: &M3) -> M3 {
        [0, 1, 2].map(|i| [0, 1, 2].map(|j| a[j][i]))
    }
    /// R(ω,φ,κ) = Rx·Ry·Rz (the convention the POS file documents).
    pub fn opk(o: f64, p: f64, k: f64) -> M3 {
        let rx = [[1.0, 0.0, 0.0], [0.0, o.cos(), -o.sin()], [0.0, o.sin(), o.cos()]];
        let ry = [[p.cos(), 0.0, p.sin()], [0.0, 1.0, 0.0], [-p.sin(), 0.0, p.cos()]];
        let rz = [[k.cos(), -k.sin(), 0.0], [k.sin(), k.cos(), 0.0], [0.0, 0.0, 1.0]];
        mul(&mul(&rx, &ry), &rz)
    }
    /// T_ENU←NED·Rz(h)·Ry(p)·Rx(r).
    pub fn from_rph(r: f64, p: f64, h: f64) -> M3 {
        let t_ned: M3 = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]];
        let rz = [[h.cos(), -h.sin(), 0.0], [h.sin(), h.cos(), 0.0], [0.0, 0.0, 1.0]];
        let ry = [[p.cos(), 0.0, p.sin()], [0.0, 1.0, 0.0], [-p.sin(), 0.0, p.cos()]];
        let rx = [[1.0, 0.0, 0.0], [0.0, r.cos(), -r.sin()], [0.0, r.sin(), r.cos()]];
        mul(&t_ned, &mul(&rz, &mul(&ry, &rx)))
    }
    /// ω, φ, κ of R = Rx·Ry·Rz.
    pub fn to_opk(m: &M3) -> [f64; 3] {
        [(-m[1][2]).atan2(m[2][2]), m[0][2].clamp(-1.0, 1.0).asin(), (-m[0][1]).atan2(m[0][0])]
    }
    /// Roll, pitch, heading of a rotation from the body into the local ENU frame, the body
    /// taken as NED-like: R = T_ENU←NED·Rz(h)·Ry(p)·Rx(r).
    pub fn rph(r_enu: &M3) -> [f64; 3] {
        let t_ned: M3 = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]];
        let m = mul(&t(&t_ned), r_enu);
        [m[2][1].atan2(m[2][2]), (-m[2][0]).clamp(-1.0, 1.0).asin(), m[1][0].atan2(m[0][0])]
    }
}

/// A 10 km long block written in a flat frame, then as WGS84 latitude, longitude, ellipsoidal
/// height with roll, pitch, heading in the local level at each exposure (the simulator's
/// frame taken as the ENU tangent plane at `ORIGIN`), with a first POS record 22 km away.
fn write_geographic_block(flat: &Path, geo: &Path) -> isopipe::simulate::Simulated {
    use isopipe::simulate::{simulate, BlockSpec, LineSpec};
    let mut spec = BlockSpec::preset("habib2010").unwrap();
    let line = |y: f64, east: bool, h: f64, shift: f64| LineSpec {
        start_m: if east { [shift, y] } else { [10_000.0 - shift, y] },
        end_m: if east { [10_000.0, y] } else { [0.0, y] },
        height_m: h,
        spacing_m: None,
        speed_mps: None,
    };
    spec.lines = vec![
        line(0.0, true, 550.0, 0.0),
        line(185.0, false, 550.0, 0.0),
        line(92.0, true, 1200.0, 0.0),
        line(92.0, false, 1200.0, 215.0),
    ];
    spec.tie_spacing_m = 80.0;
    spec.check_points = 60;
    let sim = simulate(&spec);
    sim.write(flat).unwrap();
    std::fs::create_dir_all(geo).unwrap();
    let (lat0, lon0) = (46.52f64.to_radians(), 6.57f64.to_radians());
    let o = wgs84::ecef(lat0, lon0, 0.0);
    let r0 = wgs84::ecef_from_enu(lat0, lon0);
    let geodetic = |p: [f64; 3]| {
        let d = wgs84::apply(&r0, p);
        wgs84::geodetic([o[0] + d[0], o[1] + d[1], o[2] + d[2]])
    };
    let read = |name: &str| {
        let mut rd = csv::Reader::from_path(flat.join(name)).unwrap();
        let rows: Vec<Vec<String>> = rd.records().map(|r| r.unwrap().iter().map(str::to_string).collect()).collect();
        rows
    };
    let num = |s: &str| s.parse::<f64>().unwrap();
    let mut pos = String::from("image,lat,lon,h,roll,pitch,heading\n");
    // The take-off, 22 km from the block, first in the file as real POS files have it.
    let (la, lo, h) = geodetic([-12_000.0, 18_000.0, 0.0]);
    pos.push_str(&format!("takeoff,{:.11},{:.11},{h:.4},0,0,0\n", la.to_degrees(), lo.to_degrees()));
    for r in read("pos.csv") {
        let p = [num(&r[1]), num(&r[2]), num(&r[3])];
        let (la, lo, h) = geodetic(p);
        let r_flat = wgs84::opk(num(&r[4]).to_radians(), num(&r[5]).to_radians(), num(&r[6]).to_radians());
        let r_local = wgs84::mul(&wgs84::t(&wgs84::ecef_from_enu(la, lo)), &wgs84::mul(&r0, &r_flat));
        let a = wgs84::rph(&r_local).map(f64::to_degrees);
        pos.push_str(&format!(
            "{},{:.11},{:.11},{h:.4},{:.9},{:.9},{:.9}\n",
            r[0],
            la.to_degrees(),
            lo.to_degrees(),
            a[0],
            a[1],
            a[2]
        ));
    }
    std::fs::write(geo.join("pos.csv"), pos).unwrap();
    let mut ctl = String::from("point,lat,lon,h,sx,sy,sz,role\n");
    for r in read("control.csv") {
        let (la, lo, h) = geodetic([num(&r[1]), num(&r[2]), num(&r[3])]);
        ctl.push_str(&format!(
            "{},{:.11},{:.11},{h:.4},{},{},{},{}\n",
            r[0],
            la.to_degrees(),
            lo.to_degrees(),
            r[4],
            r[5],
            r[6],
            r[7]
        ));
    }
    std::fs::write(geo.join("control.csv"), ctl).unwrap();
    std::fs::copy(flat.join("observations.csv"), geo.join("observations.csv")).unwrap();
    sim
}

fn report_runs(cfg: &Path) -> serde_json::Value {
    let ws = cfg.parent().unwrap().join("work");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(ws.join("report/report.json")).unwrap()).unwrap();
    r["runs"].clone()
}

#[test]
fn a_geographic_block_with_local_level_attitudes_adjusts_as_the_flat_one() {
    let d = tempfile::tempdir().unwrap();
    let (flat, geo, old) = (d.path().join("flat"), d.path().join("geo"), d.path().join("old"));
    let sim = write_geographic_block(&flat, &geo);
    let base = std::fs::read_to_string(flat.join("pipeline.toml")).unwrap();
    let geo_toml = |extra: &str| {
        format!(
            "{}\n[crs]\ncontrol = \"EPSG:4979\"\n",
            base.replace(
                "position = \"xyz\"\nattitude = \"omega_phi_kappa\"\n",
                &format!("position = \"lat_lon_h\"\nattitude = \"roll_pitch_heading\"\n{extra}")
            )
        )
    };
    assert!(base.contains("[pos_format]\nposition = \"xyz\"\nattitude = \"omega_phi_kappa\"\n"), "{base}");
    std::fs::write(geo.join("pipeline.toml"), geo_toml("")).unwrap();
    std::fs::create_dir_all(&old).unwrap();
    for f in ["pos.csv", "control.csv", "observations.csv"] {
        std::fs::copy(geo.join(f), old.join(f)).unwrap();
    }
    // The handling before local levels: the angles taken in the block's frame.
    std::fs::write(old.join("pipeline.toml"), geo_toml("attitude_frame = \"ground\"\n")).unwrap();
    for dir in [&flat, &geo, &old] {
        ok(&isopipe(&["run", "-c", dir.join("pipeline.toml").to_str().unwrap(), "--quiet"]));
    }
    let ingest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(geo.join("work/ingest/report.json")).unwrap()).unwrap();
    let frames = &ingest["reference_frames"];
    assert_eq!(frames["attitude"], "local_level", "{frames}");
    assert!(frames["adjustment"].as_str().unwrap().starts_with("topocentric ENU"), "{frames}");
    // The origin is the median exposure, not the take-off 22 km away.
    let lon = ingest["local_frame"]["origin_lon_deg"].as_f64().unwrap();
    assert!((lon - 6.57).abs() > 0.03 && (lon - 6.57 - 0.0653).abs() < 0.01, "origin {lon}");

    let (rf, rg, ro) = (
        report_runs(&flat.join("pipeline.toml")),
        report_runs(&geo.join("pipeline.toml")),
        report_runs(&old.join("pipeline.toml")),
    );
    let v3 = |v: &serde_json::Value| [0, 1, 2].map(|i| v[i].as_f64().unwrap());
    let mut worst = [0.0f64; 3];
    for run in ["iso_method1", "iso_method2"] {
        let (f, g) = (&rf[run], &rg[run]);
        for a in 0..3 {
            let dl = (v3(&f["lever_arm_m"])[a] - v3(&g["lever_arm_m"])[a]).abs();
            let db = (v3(&f["boresight_deg"])[a] - v3(&g["boresight_deg"])[a]).abs() * 3600.0;
            let dc = (v3(&f["check_rmse_m"])[a] - v3(&g["check_rmse_m"])[a]).abs();
            assert!(
                dl < 1e-3 && db < 0.1 && dc < 1e-3,
                "{run} axis {a}: lever arm {dl} m, boresight {db}″, check RMSE {dc} m"
            );
            worst = [worst[0].max(dl), worst[1].max(db), worst[2].max(dc)];
        }
    }
    eprintln!(
        "geographic − flat, worst of both methods: lever arm {:.2e} m, boresight {:.2e}″, check RMSE {:.2e} m",
        worst[0], worst[1], worst[2]
    );
    // The truth of the lever arm and boresight, and what the old handling made of them.
    let truth = (sim.spec.lever_arm_m, sim.spec.boresight_deg);
    for run in ["iso_method1", "iso_method2"] {
        let (g, o) = (&rg[run], &ro[run]);
        let (gb, ob, bs) = (v3(&g["boresight_deg"]), v3(&o["boresight_deg"]), v3(&g["boresight_sigma_arcsec"]));
        let (gl, ls) = (v3(&g["lever_arm_m"]), v3(&g["lever_arm_sigma_m"]));
        for a in 0..3 {
            assert!(
                ((gb[a] - truth.1[a]) * 3600.0).abs() < 3.0 * bs[a],
                "{run} boresight {a}: {} vs {}",
                gb[a],
                truth.1[a]
            );
            assert!((gl[a] - truth.0[a]).abs() < 3.0 * ls[a], "{run} lever arm {a}: {} vs {}", gl[a], truth.0[a]);
        }
        let (gc, oc) = (v3(&g["check_rmse_m"]), v3(&o["check_rmse_m"]));
        eprintln!("{run}: check RMSE local level {gc:?} m, angles in the block frame {oc:?} m; boresight {ob:?}° (truth {:?})", truth.1);
        let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        assert!(norm(oc) > 2.0 * norm(gc), "{run}: the old handling shows no bias: {oc:?} vs {gc:?}");
    }
    #[cfg(feature = "proj")]
    the_same_block_in_utm_equals_the_geographic_one(d.path(), &geo, &base);
    control_heights_above_a_geoid_give_the_same_block(d.path(), &geo);
    // The points in the output CRS (WGS84 here) land on the truth.
    let mut rd = csv::Reader::from_path(geo.join("work/iso/method1/points_crs.csv")).unwrap();
    assert_eq!(rd.headers().unwrap().iter().take(5).collect::<Vec<_>>(), ["point", "role", "lat", "lon", "h"]);
    let (lat0, lon0) = (46.52f64.to_radians(), 6.57f64.to_radians());
    let (o, r0) = (wgs84::ecef(lat0, lon0, 0.0), wgs84::ecef_from_enu(lat0, lon0));
    let mut n = 0;
    for r in rd.records().map(Result::unwrap) {
        if &r[1] != "check" {
            continue;
        }
        let p = wgs84::ecef(
            r[2].parse::<f64>().unwrap().to_radians(),
            r[3].parse::<f64>().unwrap().to_radians(),
            r[4].parse().unwrap(),
        );
        let flat_xyz = wgs84::apply(&wgs84::t(&r0), [p[0] - o[0], p[1] - o[1], p[2] - o[2]]);
        let t = sim.truth.points.iter().find(|t| t.point == r[0]).unwrap();
        let e = [0, 1, 2].map(|a| flat_xyz[a] - t.position_m[a]);
        assert!(e[0].abs() < 0.3 && e[1].abs() < 0.3 && e[2].abs() < 1.0, "check point {}: {e:?} m", &r[0]);
        n += 1;
    }
    assert!(n >= 50, "{n} check points");
}

/// The geographic block as UTM zone 32N easting, northing (PROJ), once with the roll, pitch,
/// heading as they were (true north) and once with ω, φ, κ in the map grid (turned by the grid
/// convergence of the textbook series): both adjust as the geographic block.
#[cfg(feature = "proj")]
fn the_same_block_in_utm_equals_the_geographic_one(root: &Path, geo: &Path, base: &str) {
    let utm = proj::Proj::new_known_crs("EPSG:4326", "EPSG:32632", None).unwrap();
    let mut rd = csv::Reader::from_path(geo.join("pos.csv")).unwrap();
    let (mut rph_rows, mut opk_rows) =
        (String::from("image,x,y,z,roll,pitch,heading\n"), String::from("image,x,y,z,omega,phi,kappa\n"));
    for r in rd.records().map(Result::unwrap) {
        let v: Vec<f64> = (1..7).map(|i| r[i].parse().unwrap()).collect();
        let (e, n) = utm.convert((v[1], v[0])).unwrap();
        rph_rows.push_str(&format!("{},{e:.5},{n:.5},{:.4},{},{},{}\n", &r[0], v[2], &r[4], &r[5], &r[6]));
        // γ = Δλ·sin φ·(1 + Δλ²cos²φ(1 + 3η² + 2η⁴)/3 + Δλ⁴cos⁴φ(2 − tan²φ)/15): the azimuth of
        // grid north; the grid frame is the local level turned by −γ, so R_grid = Rz(γ)·R_local.
        let (phi, dl) = (v[0].to_radians(), (v[1] - 9.0).to_radians());
        let eta2 = 6.694_379_990_14e-3 / (1.0 - 6.694_379_990_14e-3) * phi.cos().powi(2);
        let c2 = dl * dl * phi.cos().powi(2);
        let gamma = dl
            * phi.sin()
            * (1.0 + c2 * (1.0 + 3.0 * eta2 + 2.0 * eta2 * eta2) / 3.0 + c2 * c2 * (2.0 - phi.tan().powi(2)) / 15.0);
        let rz = [[gamma.cos(), -gamma.sin(), 0.0], [gamma.sin(), gamma.cos(), 0.0], [0.0, 0.0, 1.0]];
        let local = wgs84::from_rph(v[3].to_radians(), v[4].to_radians(), v[5].to_radians());
        let o = wgs84::to_opk(&wgs84::mul(&rz, &local)).map(f64::to_degrees);
        opk_rows.push_str(&format!("{},{e:.5},{n:.5},{:.4},{:.9},{:.9},{:.9}\n", &r[0], v[2], o[0], o[1], o[2]));
    }
    let mut results = Vec::new();
    for (name, rows, attitude) in
        [("utm_rph", &rph_rows, "roll_pitch_heading"), ("utm_opk", &opk_rows, "omega_phi_kappa")]
    {
        let dir = root.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("pos.csv"), rows).unwrap();
        for f in ["control.csv", "observations.csv"] {
            std::fs::copy(geo.join(f), dir.join(f)).unwrap();
        }
        let toml = format!(
            "{}\n[crs]\npos = \"EPSG:32632\"\ncontrol = \"EPSG:4979\"\noutput = \"EPSG:4979\"\n",
            base.replace("attitude = \"omega_phi_kappa\"\n", &format!("attitude = \"{attitude}\"\n"))
        );
        std::fs::write(dir.join("pipeline.toml"), toml).unwrap();
        ok(&isopipe(&["run", "-c", dir.join("pipeline.toml").to_str().unwrap(), "--quiet"]));
        results.push((name, dir));
    }
    let load = |dir: &Path, m: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.join(format!("work/iso/{m}/result.json"))).unwrap()).unwrap()
    };
    let ingest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("utm_opk/work/ingest/report.json")).unwrap()).unwrap();
    assert_eq!(ingest["reference_frames"]["attitude"], "grid", "{}", ingest["reference_frames"]);
    assert_eq!(ingest["reference_frames"]["pos"], "EPSG:32632");
    for (name, dir) in &results {
        for m in ["method1", "method2"] {
            let (g, u) = (load(geo, m), load(dir, m));
            let f = |v: &serde_json::Value, k: &str, i: usize| v[k][i].as_f64().unwrap();
            let mut worst = [0.0f64; 3];
            for a in 0..3 {
                let dl = (f(&g, "lever_arm_m", a) - f(&u, "lever_arm_m", a)).abs();
                let db = (f(&g, "boresight_deg", a) - f(&u, "boresight_deg", a)).abs() * 3600.0;
                assert!(dl < 1e-3 && db < 0.1, "{name} {m} axis {a}: lever arm {dl} m, boresight {db}″");
                worst[0] = worst[0].max(dl);
                worst[1] = worst[1].max(db);
            }
            // The same block frame to well below a millimetre, so the points compare directly.
            let gp = g["points"].as_array().unwrap();
            let up = u["points"].as_array().unwrap();
            assert_eq!(gp.len(), up.len());
            for (p, q) in gp.iter().zip(up) {
                assert_eq!(p["point"], q["point"]);
                for a in 0..3 {
                    let dp = (p["position_m"][a].as_f64().unwrap() - q["position_m"][a].as_f64().unwrap()).abs();
                    assert!(dp < 1e-3, "{name} {m} point {}: {dp} m", p["point"]);
                    worst[2] = worst[2].max(dp);
                }
            }
            eprintln!(
                "{name} − geographic, {m}: lever arm {:.2e} m, boresight {:.2e}″, points {:.2e} m",
                worst[0], worst[1], worst[2]
            );
        }
    }
}

/// The geographic block's control heights given above a geoid (a GTX grid whose undulation is
/// a plane, 45–55 m over the block, so that the test's own value of N is exact) adjusts as
/// with ellipsoidal heights; the points in the output CRS carry `H = h − N`.
fn control_heights_above_a_geoid_give_the_same_block(root: &Path, geo: &Path) {
    let dir = root.join("geoid");
    std::fs::create_dir_all(&dir).unwrap();
    let n_of = |lat: f64, lon: f64| 45.0 + 20.0 * (lat - 46.4) + 30.0 * (lon - 6.4);
    let (lat0, lon0, step, rows, cols) = (46.4, 6.4, 0.05, 7, 11);
    let values: Vec<f32> = (0..rows * cols)
        .map(|k| n_of(lat0 + step * (k / cols) as f64, lon0 + step * (k % cols) as f64) as f32)
        .collect();
    std::fs::write(dir.join("geoid.gtx"), isopipe::io::geoid::gtx_bytes(lat0, lon0, step, step, rows, cols, &values))
        .unwrap();
    let mut rd = csv::Reader::from_path(geo.join("control.csv")).unwrap();
    let mut ctl = String::from("point,lat,lon,h,sx,sy,sz,role\n");
    for r in rd.records().map(Result::unwrap) {
        let (lat, lon, h): (f64, f64, f64) = (r[1].parse().unwrap(), r[2].parse().unwrap(), r[3].parse().unwrap());
        // f32 nodes: N as the grid stores it (the plane rounded to f32 at the nodes is no
        // longer exactly a plane, by < 4e-6 m).
        ctl.push_str(&format!(
            "{},{},{},{:.4},{},{},{},{}\n",
            &r[0],
            &r[1],
            &r[2],
            h - n_of(lat, lon),
            &r[4],
            &r[5],
            &r[6],
            &r[7]
        ));
    }
    std::fs::write(dir.join("control.csv"), ctl).unwrap();
    for f in ["pos.csv", "observations.csv"] {
        std::fs::copy(geo.join(f), dir.join(f)).unwrap();
    }
    let toml = std::fs::read_to_string(geo.join("pipeline.toml")).unwrap().replace(
        "[crs]\ncontrol = \"EPSG:4979\"\n",
        "[crs]\ncontrol = \"EPSG:4979\"\ngeoid = \"geoid.gtx\"\ncontrol_heights = \"geoid\"\n",
    );
    assert!(toml.contains("control_heights"), "{toml}");
    std::fs::write(dir.join("pipeline.toml"), toml).unwrap();
    ok(&isopipe(&["run", "-c", dir.join("pipeline.toml").to_str().unwrap(), "--quiet"]));
    let (g, h) = (report_runs(&geo.join("pipeline.toml")), report_runs(&dir.join("pipeline.toml")));
    for run in ["iso_method1", "iso_method2"] {
        for k in ["lever_arm_m", "check_rmse_m"] {
            for a in 0..3 {
                let d = (g[run][k][a].as_f64().unwrap() - h[run][k][a].as_f64().unwrap()).abs();
                assert!(d < 1e-3, "{run} {k}[{a}]: {d}");
            }
        }
        for a in 0..3 {
            let d = (g[run]["boresight_deg"][a].as_f64().unwrap() - h[run]["boresight_deg"][a].as_f64().unwrap()).abs();
            assert!(d * 3600.0 < 0.1, "{run} boresight[{a}]: {}″", d * 3600.0);
        }
    }
    let mut rd = csv::Reader::from_path(dir.join("work/iso/method1/points_crs.csv")).unwrap();
    assert_eq!(rd.headers().unwrap().iter().take(6).collect::<Vec<_>>(), ["point", "role", "lat", "lon", "h", "H"]);
    for r in rd.records().map(Result::unwrap).take(20) {
        let (lat, lon, h, big_h): (f64, f64, f64, f64) =
            (r[2].parse().unwrap(), r[3].parse().unwrap(), r[4].parse().unwrap(), r[5].parse().unwrap());
        assert!((h - big_h - n_of(lat, lon)).abs() < 1e-3, "point {}: h {h} H {big_h} N {}", &r[0], n_of(lat, lon));
    }
}

#[test]
fn an_odm_gcp_list_gives_the_block_its_control_csv_and_measurements_give() {
    // The geographic block's control and its measurements, once as an OpenDroneMap gcp_list
    // (lon lat h, pixel origin at the centre of the top-left pixel) and once as isopipe's
    // control CSV (lat,lon,h) plus observation rows: the same adjustment.
    let d = tempfile::tempdir().unwrap();
    let (flat, geo, gcp) = (d.path().join("flat"), d.path().join("geo"), d.path().join("gcp"));
    write_geographic_block(&flat, &geo);
    std::fs::create_dir_all(&gcp).unwrap();
    let rows = |p: &Path| -> Vec<Vec<String>> {
        let mut rd = csv::Reader::from_path(p).unwrap();
        rd.records().map(|r| r.unwrap().iter().map(str::to_string).collect()).collect()
    };
    let control = rows(&geo.join("control.csv"));
    let sigma = [0.02, 0.02, 0.05];
    let mut ref_control = String::from("point,lat,lon,h,sx,sy,sz,role\n");
    let mut checks = Vec::new();
    let mut coords = std::collections::BTreeMap::new();
    for r in &control {
        let role = if r[7] == "check" { "check" } else { "full" };
        if role == "check" {
            checks.push(format!("\"{}\"", r[0]));
        }
        ref_control += &format!("{},{},{},{},{},{},{},{role}\n", r[0], r[1], r[2], r[3], sigma[0], sigma[1], sigma[2]);
        coords.insert(r[0].clone(), (r[1].clone(), r[2].clone(), r[3].clone()));
    }
    let mut gcp_list = String::from("EPSG:4326\n");
    let mut ties = String::from("image,point,x_px,y_px\n");
    let mut ref_obs = ties.clone();
    for o in rows(&geo.join("observations.csv")) {
        let line = format!("{},{},{},{}\n", o[0], o[1], o[2], o[3]);
        ref_obs += &line;
        match coords.get(&o[1]) {
            Some((lat, lon, h)) => {
                let (c, r): (f64, f64) = (o[2].parse().unwrap(), o[3].parse().unwrap());
                gcp_list += &format!("{lon} {lat} {h} {:.4} {:.4} {} {}\n", c - 0.5, r - 0.5, o[0], o[1]);
            }
            None => ties += &line,
        }
    }
    std::fs::write(gcp.join("gcp_list.txt"), gcp_list).unwrap();
    std::fs::write(gcp.join("ties.csv"), ties).unwrap();
    std::fs::copy(geo.join("pos.csv"), gcp.join("pos.csv")).unwrap();
    std::fs::write(geo.join("control.csv"), ref_control).unwrap();
    std::fs::write(geo.join("observations.csv"), ref_obs).unwrap();
    let base = std::fs::read_to_string(flat.join("pipeline.toml")).unwrap().replace(
        "position = \"xyz\"\nattitude = \"omega_phi_kappa\"\n",
        "position = \"lat_lon_h\"\nattitude = \"roll_pitch_heading\"\n",
    );
    std::fs::write(geo.join("pipeline.toml"), format!("{base}\n[crs]\ncontrol = \"EPSG:4979\"\n")).unwrap();
    let gcp_toml = base
        .replace(
            "control = \"control.csv\"\n",
            &format!("gcp_list = \"gcp_list.txt\"\ngcp_check_points = [{}]\n", checks.join(", ")),
        )
        .replace("observations = [\"observations.csv\"]", "observations = [\"ties.csv\"]");
    assert!(gcp_toml.contains("gcp_list") && gcp_toml.contains("ties.csv"), "{gcp_toml}");
    std::fs::write(gcp.join("pipeline.toml"), gcp_toml).unwrap();
    for dir in [&geo, &gcp] {
        ok(&isopipe(&["run", "-q", "-c", dir.join("pipeline.toml").to_str().unwrap()]));
    }
    let (rg, rc) = (report_runs(&geo.join("pipeline.toml")), report_runs(&gcp.join("pipeline.toml")));
    for run in ["dg_nominal", "iso_method1", "iso_method2"] {
        for key in ["lever_arm_m", "boresight_deg", "check_rmse_m"] {
            for a in 0..3 {
                let (x, y) = (rg[run][key][a].as_f64().unwrap(), rc[run][key][a].as_f64().unwrap());
                assert!((x - y).abs() < 1e-6, "{run} {key}[{a}]: control CSV {x}, gcp_list {y}");
            }
        }
        assert_eq!(rg[run]["check_count"], rc[run]["check_count"], "{run}");
    }
    assert!(rc["iso_method1"]["check_count"].as_u64().unwrap() > 10);
}

/// A multispectral rig end to end from the files: `simulate` writes the POS with `camera` and
/// `event` columns and `[[camera]]` entries; `run` reports each band's mounting (within 3σ of
/// the truth), the relative orientation, and the tables per camera. Then the same POS without
/// its `camera` column, the cameras found by `image_pattern`, gives the same mounting; and
/// bad rig input is an error naming the record or key.
#[test]
fn a_rig_runs_from_the_files_with_a_mounting_table_per_camera() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("ms");
    ok(&isopipe(&["simulate", "--preset", "rig_multispectral", "--out", dir.to_str().unwrap()]));
    let cfg = dir.join("pipeline.toml");
    let toml_text = std::fs::read_to_string(&cfg).unwrap();
    assert_eq!(toml_text.matches("[[camera]]").count(), 5, "{toml_text}");
    ok(&isopipe(&["run", "-c", cfg.to_str().unwrap(), "--quiet"]));
    let truth = crate::util::json(&dir.join("truth.json"));
    let check = |result: &serde_json::Value| {
        let cams = result["cameras"].as_array().unwrap();
        assert_eq!(cams.len(), 5);
        for (c, t) in cams.iter().zip(truth["cameras"].as_array().unwrap()) {
            assert_eq!(c["camera"], t["camera"]);
            for a in 0..3 {
                let (v, s) = (c["lever_arm_m"][a].as_f64().unwrap(), c["lever_arm_sigma_m"][a].as_f64().unwrap());
                let e = v - t["lever_arm_m"][a].as_f64().unwrap();
                assert!(e.abs() < 3.0 * s, "{}: lever arm[{a}] off by {e} m, σ {s}", c["camera"]);
                let (v, s) =
                    (c["boresight_deg"][a].as_f64().unwrap(), c["boresight_sigma_arcsec"][a].as_f64().unwrap());
                let e = ((v - t["boresight_deg"][a].as_f64().unwrap() + 540.0).rem_euclid(360.0) - 180.0) * 3600.0;
                assert!(e.abs() < 3.0 * s, "{}: boresight[{a}] off by {e}\", σ {s}", c["camera"]);
            }
        }
        assert_eq!(result["relative_orientation"].as_array().unwrap().len(), 4);
        cams.iter().map(|c| c["lever_arm_m"][0].as_f64().unwrap()).collect::<Vec<_>>()
    };
    let m2 = crate::util::json(&dir.join("work/iso/method2/result.json"));
    let first = check(&m2);
    let md = std::fs::read_to_string(dir.join("work/report/report.md")).unwrap();
    assert!(md.contains("## Mounting of camera `nir`") && md.contains("## Relative orientation (iso_method2)"), "{md}");
    let report = crate::util::json(&dir.join("work/report/report.json"));
    assert_eq!(report["runs"]["iso_method1"]["cameras"].as_array().unwrap().len(), 5);
    // index.html: a mounting table per camera and the relative orientations, every number
    // equal to report.json at its data-key.
    let html = std::fs::read_to_string(dir.join("work/report/index.html")).unwrap();
    assert_eq!(html.matches("<table class=\"camera-mounting\"").count(), 5, "one table per camera");
    assert_eq!(html.matches("<table class=\"relative-orientation\"").count(), 2, "one per ISO run");
    let mut checked = 0;
    for cell in html.split("data-key=\"").skip(1) {
        let key = &cell[..cell.find('"').unwrap()];
        if !(key.contains(".cameras.") || key.contains(".relative_orientation.")) {
            continue;
        }
        let value = cell.split("data-value=\"").nth(1).unwrap();
        let value: f64 = value[..value.find('"').unwrap()].parse().unwrap();
        let mut v = &report;
        for part in key.split('.') {
            v = match part.parse::<usize>() {
                Ok(i) => &v[i],
                Err(_) => &v[part],
            };
        }
        assert_eq!(v.as_f64(), Some(value), "{key}");
        checked += 1;
    }
    // 3 runs × 5 cameras × 6 values (+6 σ for the ISO runs), and 2 × 4 relative orientations × 12.
    assert!(checked >= 5 * 3 * 6 + 2 * 4 * 6, "{checked} numbers checked");
    // Exports: every frame's pose as OPK; Metashape XML and OpenSfM with one sensor / camera
    // per rig camera, calibrated with its own IOP, and each frame on its own camera.
    let c = dir.join("pipeline.toml");
    let export = |format: &str, file: &str| {
        let out = dir.join(file);
        ok(&isopipe(&[
            "export",
            "-q",
            "-c",
            c.to_str().unwrap(),
            "--format",
            format,
            "--run",
            "method2",
            "--out",
            out.to_str().unwrap(),
        ]));
        out
    };
    let opk = export("opk", "rig.opk");
    assert_eq!(std::fs::read_to_string(&opk).unwrap().lines().count(), 260 + 1);
    let camera_of: std::collections::HashMap<String, String> = std::fs::read_to_string(dir.join("pos.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0].to_string(), f[7].to_string())
        })
        .collect();
    let xml = export("metashape-xml", "rig.xml");
    let back = isopipe::io::export::read_metashape_xml(&xml).unwrap();
    let labels: Vec<&str> = back.sensors.iter().map(|s| s.label.as_str()).collect();
    let names: Vec<&str> = truth["cameras"].as_array().unwrap().iter().map(|c| c["camera"].as_str().unwrap()).collect();
    assert_eq!(labels, names, "one sensor per camera");
    assert_eq!(back.cameras.len(), 260);
    for cam in &back.cameras {
        let sensor = back.sensors.iter().find(|s| s.id == cam.sensor_id).unwrap();
        assert_eq!(camera_of[&cam.label], sensor.label, "{}", cam.label);
    }
    let rec = crate::util::json(&export("opensfm", "rig.json"));
    assert_eq!(rec[0]["cameras"].as_object().unwrap().len(), 5);
    for (shot, v) in rec[0]["shots"].as_object().unwrap() {
        assert!(v["camera"].as_str().unwrap().contains(&format!(" {} ", camera_of[shot])), "{shot}");
    }

    // The camera column dropped: frames found by file-name pattern instead.
    let pos = std::fs::read_to_string(dir.join("pos.csv")).unwrap();
    let no_camera: String = pos
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            format!("{},{}\n", f[..7].join(","), f[8])
        })
        .collect();
    std::fs::write(dir.join("pos.csv"), &no_camera).unwrap();
    let mut patterned = String::new();
    for line in toml_text.lines() {
        patterned.push_str(line);
        patterned.push('\n');
        if let Some(name) = line.strip_prefix("name = ") {
            patterned.push_str(&format!("image_pattern = \"*_{}\"\n", name.trim_matches('"')));
        }
    }
    std::fs::write(&cfg, &patterned).unwrap();
    ok(&isopipe(&["run", "-c", cfg.to_str().unwrap(), "--quiet"]));
    let again = check(&crate::util::json(&dir.join("work/iso/method2/result.json")));
    for (a, b) in first.iter().zip(&again) {
        assert!((a - b).abs() < 1e-9);
    }

    // A frame whose camera no pattern names, and two frames of one camera in one event.
    std::fs::write(&cfg, patterned.replace("image_pattern = \"*_nir\"", "image_pattern = \"*_ir\"")).unwrap();
    let out = isopipe(&["run", "-c", cfg.to_str().unwrap(), "--quiet"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("img0001_nir") && err.contains("camera"), "{err}");
    std::fs::write(&cfg, &patterned).unwrap();
    std::fs::write(dir.join("pos.csv"), no_camera.replace("img0002_blue,", "img0002_green,")).unwrap();
    let out = isopipe(&["run", "-c", cfg.to_str().unwrap(), "--quiet"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    // A [[camera]] without its IOP is a configuration error naming the entry.
    std::fs::write(&cfg, patterned.replacen("[camera.iop]", "[camera.lens]", 1)).unwrap();
    let out = isopipe(&["run", "-c", cfg.to_str().unwrap(), "--quiet"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("camera[0]"), "{err}");
}

/// Output into a closed pipe (`isopipe … | head -0`) ends the process quietly: no panic
/// message on stderr.
#[test]
fn a_closed_output_pipe_is_not_a_panic() {
    let d = tempfile::tempdir().unwrap();
    let out = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "'{}' simulate --preset small --out '{}' | head -c 0",
            env!("CARGO_BIN_EXE_isopipe"),
            d.path().join("b").display()
        ))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
}

/// A rig's frames at ingest: each frame takes its camera from the POS column `camera`, or else
/// from the `[[camera]]` whose image_pattern matches; a frame naming no camera of the rig, or
/// of another size than its camera's, is left out with the reason, and the rest keep their
/// cameras (every camera of a rig is rendered, 50 frames).
#[test]
fn a_rigs_frames_take_their_cameras_at_ingest_and_strays_are_left_out() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("rig");
    let b = dir.to_str().unwrap();
    ok(&isopipe(&["-q", "simulate", "--preset", "rendered_rig_oblique5", "--render", "--scale", "60", "--out", b]));
    let cfg = dir.join("pipeline.toml");
    let c = cfg.to_str().unwrap();
    // Every camera was rendered at its size.
    let frames = dir.join("frames");
    for cam in ["nadir", "forward", "back", "left", "right"] {
        assert_eq!(image::image_dimensions(frames.join(format!("img0003_{cam}.jpg"))).unwrap(), (100, 66), "{cam}");
    }
    // A frame of another size, and a POS record naming a camera the rig does not have.
    image::GrayImage::new(64, 48).save(frames.join("img0004_left.jpg")).unwrap();
    let pos = std::fs::read_to_string(dir.join("pos.csv")).unwrap();
    let stray = pos.lines().find(|l| l.starts_with("img0002_back,")).unwrap().to_string();
    std::fs::write(dir.join("pos.csv"), pos.replace(&stray, &stray.replace(",back,", ",thermal,"))).unwrap();
    ok(&isopipe(&["run", "-q", "--until", "ingest", "-c", c]));
    let report = crate::util::json(&dir.join("work/ingest/report.json"));
    assert_eq!(report["frames"].as_u64(), Some(48), "{report}");
    let out = report["frames_left_out"].as_array().unwrap();
    let reason_of = |f: &str| {
        out.iter()
            .find(|l| l["file"].as_str().unwrap().ends_with(f))
            .unwrap_or_else(|| panic!("{f} not left out: {out:?}"))["reason"]
            .as_str()
            .unwrap()
            .to_string()
    };
    assert!(reason_of("img0004_left.jpg").contains("64×48 px differs from [[camera]] `left` 100×66 px"), "{out:?}");
    assert!(reason_of("img0002_back.jpg").contains("`thermal` names no [[camera]]"), "{out:?}");
    let inputs = crate::util::json(&dir.join("work/ingest/inputs.json"));
    let camera_of = |image: &str| {
        inputs["pos"]["records"].as_array().unwrap().iter().find(|r| r["image"] == image).unwrap()["camera"].clone()
    };
    assert_eq!(camera_of("img0003_forward"), "forward");
    // Without the POS column, the image patterns name the cameras.
    let no_column: String = std::fs::read_to_string(dir.join("pos.csv"))
        .unwrap()
        .lines()
        .map(|l| l.split(',').take(7).collect::<Vec<_>>().join(",") + "\n")
        .collect();
    std::fs::write(dir.join("pos.csv"), no_column).unwrap();
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    for cam in ["nadir", "forward", "back", "left", "right"] {
        text =
            text.replace(&format!("name = \"{cam}\"\n"), &format!("name = \"{cam}\"\nimage_pattern = \"*_{cam}\"\n"));
    }
    std::fs::write(&cfg, text).unwrap();
    ok(&isopipe(&["run", "-q", "--until", "ingest", "-c", c]));
    let report = crate::util::json(&dir.join("work/ingest/report.json"));
    assert_eq!(report["frames"].as_u64(), Some(49), "only the frame of another size is left out: {report}");
    let inputs = crate::util::json(&dir.join("work/ingest/inputs.json"));
    let camera_of = |image: &str| {
        inputs["pos"]["records"].as_array().unwrap().iter().find(|r| r["image"] == image).unwrap()["camera"].clone()
    };
    assert_eq!(camera_of("img0002_back"), "back");
    assert_eq!(camera_of("img0005_right"), "right");
}
