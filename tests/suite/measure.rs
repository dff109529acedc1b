//! `isopipe measure` on the rendered fixture: the centring proposals against the renderer's
//! exact target positions (the truth projections; `control_observations.csv` carries the
//! simulated operator noise of σ = 0.3 px on top, so it is not the reference).

use std::collections::BTreeMap;
use std::path::PathBuf;

use isopipe::config::Config;
use isopipe::geometry::{rotation_opk, Camera, Vec3};
use isopipe::io::observations::read_observations;
use isopipe::stages::Ctx;
use isopipe::workspace::Workspace;

use crate::util::{copy_dir, isopipe, ok};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/rendered_small")
}

/// The fixture in a temporary folder, ingested.
fn ingested() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    copy_dir(&fixture(), d.path());
    ok(&isopipe(&["run", "-q", "--until", "ingest", "-c", d.path().join("pipeline.toml").to_str().unwrap()]));
    d
}

/// The exact pixel of every control/check point in every frame: the truth pose and point of
/// truth.json projected with the camera (where the renderer drew the target centres).
fn exact(camera: &Camera) -> BTreeMap<(String, String), (f64, f64)> {
    let t: serde_json::Value = serde_json::from_slice(&std::fs::read(fixture().join("truth.json")).unwrap()).unwrap();
    let v3 = |v: &serde_json::Value| Vec3::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap());
    let mut out = BTreeMap::new();
    for im in t["images"].as_array().unwrap() {
        let centre = v3(&im["center_m"]);
        let r = rotation_opk(&v3(&im["opk_deg"]).map(f64::to_radians));
        for p in t["points"].as_array().unwrap().iter().filter(|p| p["role"] != "tie") {
            if let Some(px) = camera.project(&centre, &r, &v3(&p["position_m"])) {
                out.insert((im["image"].as_str().unwrap().to_string(), p["point"].as_str().unwrap().to_string()), px);
            }
        }
    }
    out
}

#[test]
fn centring_proposals_from_the_dg_prediction_lie_within_0_3_px_of_every_rendered_target() {
    let d = ingested();
    let cfg = Config::load(&d.path().join("pipeline.toml")).unwrap();
    let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet: true };
    let project = isopipe::measure::prepare(&ctx, &d.path().join("m.csv")).unwrap();
    let truth = exact(&project.camera);
    let given = read_observations(&fixture().join("control_observations.csv")).unwrap();
    let mut frames: BTreeMap<PathBuf, image::GrayImage> = BTreeMap::new();
    let (mut errs, mut dg_errs, mut missing) = (Vec::new(), Vec::new(), Vec::new());
    let mut vs_given = Vec::new();
    let mut proposals = Vec::new();
    let mut per_frame: BTreeMap<PathBuf, Vec<Option<isopipe::measure::centre::Proposal>>> = BTreeMap::new();
    for (i, it) in project.items.iter().enumerate() {
        let img = frames.entry(it.path.clone()).or_insert_with(|| image::open(&it.path).unwrap().to_luma8());
        let same: Vec<usize> = (0..project.items.len()).filter(|j| project.items[*j].path == it.path).collect();
        let preds: Vec<(f64, f64)> =
            same.iter().map(|j| (project.items[*j].prediction.col_px, project.items[*j].prediction.row_px)).collect();
        let all = per_frame.entry(it.path.clone()).or_insert_with(|| {
            isopipe::measure::centre::propose_frame(img, &preds, isopipe::measure::SEARCH_RADIUS_PX)
        });
        proposals.push(all[same.iter().position(|j| *j == i).unwrap()]);
    }
    for (it, proposal) in project.items.iter().zip(proposals) {
        let p = &it.prediction;
        let key = (p.frame.clone(), p.point.clone());
        let e = truth[&key];
        dg_errs.push(((p.col_px - e.0).powi(2) + (p.row_px - e.1).powi(2)).sqrt());
        match proposal {
            // Offered chips whose target lies outside the frame (no given observation) may
            // get a proposal on texture: the operator skips them.
            Some(_) if !given.iter().any(|g| g.image == key.0 && g.point == key.1) => {}
            Some(pr) => {
                errs.push((key.clone(), ((pr.col_px - e.0).powi(2) + (pr.row_px - e.1).powi(2)).sqrt()));
                if let Some(g) = given.iter().find(|g| g.image == key.0 && g.point == key.1) {
                    vs_given.push(((pr.col_px - g.col_px).powi(2) + (pr.row_px - g.row_px).powi(2)).sqrt());
                }
            }
            None if given.iter().any(|g| g.image == key.0 && g.point == key.1) => missing.push(key),
            None => {}
        }
    }
    // Every given observation is offered.
    for g in &given {
        assert!(
            project.items.iter().any(|it| it.prediction.frame == g.image && it.prediction.point == g.point),
            "{} {} not offered",
            g.image,
            g.point
        );
    }
    let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt();
    let e: Vec<f64> = errs.iter().map(|e| e.1).collect();
    let max = e.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "{} targets: proposal − exact rms {:.3} px, max {max:.3} px; DG prediction − exact up to {:.1} px; proposal − control_observations.csv (σ 0.3 px noise) rms {:.3} px, max {:.3} px",
        e.len(),
        rms(&e),
        dg_errs.iter().copied().fold(0.0, f64::max),
        rms(&vs_given),
        vs_given.iter().copied().fold(0.0, f64::max)
    );
    assert!(missing.is_empty(), "no proposal: {missing:?}");
    assert_eq!(e.len(), given.len());
    assert!(max < 0.3, "{errs:?}");
}

/// `isopipe measure` on the fixture: its URL (first stdout line) and the process.
fn serve(cfg: &std::path::Path, out: &std::path::Path) -> (std::process::Child, String) {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_isopipe"))
        .args(["measure", "-c", cfg.to_str().unwrap(), "--print-url", "--port", "0", "--out", out.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    (child, line.trim().to_string())
}

fn js(tab: &headless_chrome::Tab, expr: &str) -> serde_json::Value {
    let v = tab.evaluate(&format!("JSON.stringify({expr})"), false).unwrap().value;
    v.and_then(|s| serde_json::from_str(s.as_str()?).ok()).unwrap_or(serde_json::Value::Null)
}

fn wait_for(tab: &headless_chrome::Tab, expr: &str, seconds: f64) -> bool {
    let t0 = std::time::Instant::now();
    while t0.elapsed().as_secs_f64() < seconds {
        if js(tab, expr) == serde_json::Value::Bool(true) {
            return true;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    false
}

/// Opens the page and waits until its first chips and proposals are loaded (no reload: a
/// request the server leaves unanswered is a defect this test must catch).
fn open(tab: &headless_chrome::Tab, url: &str) {
    tab.navigate_to(url).unwrap().wait_until_navigated().unwrap();
    assert!(
        wait_for(tab, "window.isomeasure && isomeasure.ready()", 60.0),
        "page not ready in 60 s: {}",
        js(tab, "(() => { const S = isomeasure.state; return {busy: S.busy, msg: document.getElementById('msg').textContent, pi: S.pi, chips: S.points[S.pi].frames.map(f => [f.item, !!S.proposals[f.item], S.images[f.item] ? S.images[f.item].complete : 'none'])}; })()")
    );
}

const STATE: &str = "(() => { const S = isomeasure.state; const f = S.points[S.pi].frames[S.fi]; const p = S.proposals[f.item]; \
    return {item: f.item, done: !!f.done, proposal: !!(p && p.x !== null), fi: S.fi, frames: S.points[S.pi].frames.length, \
    points: S.points.length, measured: isomeasure.doneCount(), total: isomeasure.total()}; })()";

/// Accepts proposals with Enter (moving on past chips without one, or whose click the server
/// refuses) until `stop_at` measurements or every chip was tried.
fn accept_until(tab: &headless_chrome::Tab, stop_at: u64, tried: &mut std::collections::HashSet<u64>) -> u64 {
    let mut idle = 0;
    loop {
        assert!(wait_for(tab, "window.isomeasure && isomeasure.ready()", 20.0), "page not ready");
        let s = js(tab, STATE);
        let measured = s["measured"].as_u64().unwrap();
        if measured >= stop_at || idle > 2 * s["total"].as_u64().unwrap() + 2 {
            return measured;
        }
        let item = s["item"].as_u64().unwrap();
        if !s["done"].as_bool().unwrap() && s["proposal"].as_bool().unwrap() && tried.insert(item) {
            tab.press_key("Enter").unwrap();
            wait_for(tab, &format!("isomeasure.doneCount() > {measured} || !isomeasure.ready()"), 3.0);
            idle = 0;
            continue;
        }
        idle += 1;
        let last_frame = s["fi"].as_u64().unwrap() + 1 >= s["frames"].as_u64().unwrap();
        tab.press_key(if last_frame { "n" } else { "ArrowRight" }).unwrap();
    }
}

#[test]
fn measuring_in_chromium_keeps_every_click_through_a_kill_and_matches_the_targets() {
    use headless_chrome::browser::tab::point::Point;
    let d = ingested();
    let cfg = d.path().join("pipeline.toml");
    let out = d.path().join("measured.csv");
    let (mut server, url) = serve(&cfg, &out);
    assert!(url.starts_with("http://127.0.0.1:") && url.contains("token="), "{url}");
    // Without the token: 403.
    let port: u16 = url["http://127.0.0.1:".len()..].split('/').next().unwrap().parse().unwrap();
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    std::io::Write::write_all(&mut s, b"GET /api/items HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").unwrap();
    let mut answer = String::new();
    let _ = std::io::Read::read_to_string(&mut s, &mut answer);
    assert!(answer.starts_with("HTTP/1.1 403") || answer.starts_with("HTTP/1.0 403"), "{answer}");

    let browser = headless_chrome::Browser::new(
        headless_chrome::LaunchOptions::default_builder()
            .path(Some(PathBuf::from("/usr/bin/chromium")))
            .headless(true)
            .sandbox(false)
            .window_size(Some((1400, 1000)))
            // The default (30 s without traffic) would drop the browser while a server restarts.
            .idle_browser_timeout(std::time::Duration::from_secs(600))
            .build()
            .unwrap(),
    )
    .unwrap();
    let tab = browser.new_tab().unwrap();
    open(&tab, &url);
    assert!(
        wait_for(&tab, "window.isomeasure && isomeasure.ready()", 30.0),
        "page not ready: {}",
        js(&tab, "(() => { const S = isomeasure.state; return {busy: S.busy, msg: document.getElementById('msg').textContent, pi: S.pi, chips: S.points[S.pi].frames.map(f => [f.item, !!S.proposals[f.item], S.images[f.item] ? S.images[f.item].complete : 'none', S.images[f.item] ? S.images[f.item].naturalWidth : 0])}; })()")
    );
    let total = js(&tab, "isomeasure.total()").as_u64().unwrap();
    // Real mouse clicks at the proposed centres of the first point's chips.
    let mut tried = std::collections::HashSet::new();
    let items: Vec<u64> = js(&tab, "isomeasure.state.points[isomeasure.state.pi].frames.map(f => f.item)")
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let mut clicked = 0;
    for item in items.iter().take(3) {
        let p = js(&tab, &format!("isomeasure.proposalClient({item})"));
        if p.is_null() {
            continue;
        }
        let before = js(&tab, "isomeasure.doneCount()").as_u64().unwrap();
        tab.click_point(Point { x: p["x"].as_f64().unwrap(), y: p["y"].as_f64().unwrap() }).unwrap();
        assert!(wait_for(&tab, &format!("isomeasure.doneCount() > {before}"), 5.0), "click on {item} not measured");
        tried.insert(*item);
        clicked += 1;
        assert!(wait_for(&tab, "isomeasure.ready()", 20.0));
    }
    assert!(clicked >= 2, "only {clicked} chips had a proposal to click");
    // Enter on the proposals up to half of the chips, then the server is killed.
    let half = accept_until(&tab, total / 2, &mut tried);
    assert!(half >= total / 2, "{half} of {total}");
    let on_disk = read_observations(&out).unwrap();
    assert_eq!(on_disk.len() as u64, half, "every confirmed click is on disk before the next");
    server.kill().unwrap();
    server.wait().unwrap();
    assert_eq!(read_observations(&out).unwrap(), on_disk, "the kill lost nothing");
    // A new server continues from the file; the rest is accepted.
    let (mut server, url) = serve(&cfg, &out);
    let tab = browser.new_tab().unwrap();
    open(&tab, &url);
    assert_eq!(js(&tab, "isomeasure.doneCount()").as_u64().unwrap(), half, "continued from the file");
    let done = accept_until(&tab, total, &mut tried);
    server.kill().unwrap();
    let _ = server.wait();
    // Every target the renderer drew in a frame is measured, within 0.5 px of its exact centre.
    let measured = read_observations(&out).unwrap();
    assert_eq!(measured.len() as u64, done);
    let ctx_cfg = Config::load(&cfg).unwrap();
    let ctx = Ctx { cfg: &ctx_cfg, ws: Workspace::new(ctx_cfg.workspace()), quiet: true };
    let camera = isopipe::measure::prepare(&ctx, &d.path().join("unused.csv")).unwrap().camera;
    let truth = exact(&camera);
    let given = read_observations(&fixture().join("control_observations.csv")).unwrap();
    let mut worst = 0.0f64;
    for g in &given {
        let m = measured
            .iter()
            .find(|m| m.image == g.image && m.point == g.point)
            .unwrap_or_else(|| panic!("{} in {} not measured", g.point, g.image));
        let e = truth[&(g.image.clone(), g.point.clone())];
        worst = worst.max((m.col_px - e.0).hypot(m.row_px - e.1));
    }
    eprintln!(
        "{} chips, {} measured through the page ({clicked} by mouse), worst − exact {worst:.3} px",
        total,
        measured.len()
    );
    assert!(worst < 0.5, "worst {worst} px");
}

#[cfg(feature = "opencv")]
/// The measurements the page would save when every proposal is accepted: the proposal of each
/// chip whose target the renderer drew in the frame (those of `control_observations.csv`).
fn accepted_proposals(d: &std::path::Path) -> Vec<isopipe::io::observations::ImageObservation> {
    let cfg = Config::load(&d.join("pipeline.toml")).unwrap();
    let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet: true };
    let project = isopipe::measure::prepare(&ctx, &d.join("unused.csv")).unwrap();
    let given = read_observations(&fixture().join("control_observations.csv")).unwrap();
    let mut out = Vec::new();
    let mut frames: BTreeMap<PathBuf, Vec<Option<isopipe::measure::centre::Proposal>>> = BTreeMap::new();
    for (i, it) in project.items.iter().enumerate() {
        let same: Vec<usize> = (0..project.items.len()).filter(|j| project.items[*j].path == it.path).collect();
        let all = frames.entry(it.path.clone()).or_insert_with(|| {
            let img = image::open(&it.path).unwrap().to_luma8();
            let preds: Vec<(f64, f64)> = same
                .iter()
                .map(|j| (project.items[*j].prediction.col_px, project.items[*j].prediction.row_px))
                .collect();
            isopipe::measure::centre::propose_frame(&img, &preds, isopipe::measure::SEARCH_RADIUS_PX)
        });
        let p = &it.prediction;
        if let (Some(pr), true) = (
            all[same.iter().position(|j| *j == i).unwrap()],
            given.iter().any(|g| g.image == p.frame && g.point == p.point),
        ) {
            out.push(isopipe::io::observations::ImageObservation {
                image: p.frame.clone(),
                point: p.point.clone(),
                col_px: pr.col_px,
                row_px: pr.row_px,
                sigma_px: None,
                source: String::new(),
            });
        }
    }
    out
}

#[test]
#[cfg(feature = "opencv")]
fn the_measured_control_adjusts_as_the_exact_target_observations_within_one_sigma() {
    // The whole pipeline (image stages, ISO) on the fixture, once with the exact target
    // observations (the truth projections of the targets the renderer drew: the fixture's
    // control_observations.csv adds simulated operator noise of σ 0.3 px, which is not what
    // the page is compared with) and once with the proposals the page offers, accepted.
    let d = ingested();
    let measured = accepted_proposals(d.path());
    let cfg_path = d.path().join("pipeline.toml");
    let cfg = Config::load(&cfg_path).unwrap();
    let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet: true };
    let camera = isopipe::measure::prepare(&ctx, &d.path().join("unused.csv")).unwrap().camera;
    let truth = exact(&camera);
    let exact_obs: Vec<isopipe::io::observations::ImageObservation> =
        read_observations(&fixture().join("control_observations.csv"))
            .unwrap()
            .into_iter()
            .map(|mut o| {
                let (c, r) = truth[&(o.image.clone(), o.point.clone())];
                (o.col_px, o.row_px) = (c, r);
                o
            })
            .collect();
    assert_eq!(measured.len(), exact_obs.len(), "every drawn target has an accepted proposal");
    let text = std::fs::read_to_string(&cfg_path).unwrap();
    assert!(text.contains("control_observations.csv"), "{text}");
    let mut reports = Vec::new();
    for (name, obs) in [("exact.csv", &exact_obs), ("measured.csv", &measured)] {
        isopipe::io::observations::write_observations(&d.path().join(name), obs).unwrap();
        std::fs::write(&cfg_path, text.replace("control_observations.csv", name)).unwrap();
        ok(&isopipe(&["run", "-q", "-c", cfg_path.to_str().unwrap()]));
        reports.push(crate::util::json(&d.path().join("work/report/report.json")));
    }
    let mut worst = 0.0f64;
    for run in ["iso_method1", "iso_method2"] {
        let (a, b) = (&reports[0]["runs"][run], &reports[1]["runs"][run]);
        for (key, sigma_key, unit) in
            [("lever_arm_m", "lever_arm_sigma_m", 1.0), ("boresight_deg", "boresight_sigma_arcsec", 3600.0)]
        {
            for k in 0..3 {
                let diff = (a[key][k].as_f64().unwrap() - b[key][k].as_f64().unwrap()).abs() * unit;
                let sigma = a[sigma_key][k].as_f64().unwrap();
                eprintln!("{run} {key}[{k}]: measured − exact {diff:.4} (σ {sigma:.4}, {:.2}σ)", diff / sigma);
                worst = worst.max(diff / sigma);
            }
        }
    }
    assert!(worst < 1.0, "measured − exact up to {worst:.2}σ");
}

/// A rig's frames are predicted through their own cameras and mountings: on the rendered
/// oblique rig, every camera's frames are offered targets, each within a few pixels of the
/// operator's measurement of it (the nominal mountings are 3–5 cm and 0.15–0.3° off; before,
/// every frame was predicted through the reference camera's mounting).
#[test]
fn a_rigs_targets_are_predicted_through_each_frames_own_camera() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("rig");
    let b = dir.to_str().unwrap();
    ok(&isopipe(&["-q", "simulate", "--preset", "rendered_rig_oblique5", "--render", "--scale", "20", "--out", b]));
    let cfg_path = dir.join("pipeline.toml");
    ok(&isopipe(&["run", "-q", "--until", "ingest", "-c", cfg_path.to_str().unwrap()]));
    let cfg = Config::load(&cfg_path).unwrap();
    let ctx = Ctx { cfg: &cfg, ws: Workspace::new(cfg.workspace()), quiet: true };
    let project = isopipe::measure::prepare(&ctx, &dir.join("m.csv")).unwrap();
    let given: BTreeMap<(String, String), (f64, f64)> = read_observations(&dir.join("control_observations.csv"))
        .unwrap()
        .into_iter()
        .map(|o| ((o.image, o.point), (o.col_px, o.row_px)))
        .collect();
    let mut per_camera: BTreeMap<String, (usize, f64)> = BTreeMap::new();
    for it in &project.items {
        let p = &it.prediction;
        let Some(&(c, r)) = given.get(&(p.frame.clone(), p.point.clone())) else { continue };
        let e = (p.col_px - c).hypot(p.row_px - r);
        let cam = p.frame.rsplit('_').next().unwrap().to_string();
        let entry = per_camera.entry(cam).or_default();
        entry.0 += 1;
        entry.1 = entry.1.max(e);
    }
    eprintln!("per camera: (targets offered and measured, largest prediction error px) {per_camera:?}");
    assert_eq!(per_camera.len(), 5, "{per_camera:?}");
    for (cam, (n, worst)) in &per_camera {
        assert!(*n >= 3, "{cam}: {n}");
        assert!(*worst < 12.0, "{cam}: prediction {worst:.1} px off the measurement");
    }
    assert_eq!(project.frame_cameras.len(), 50);
}
