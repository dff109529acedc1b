//! ISO on simulated blocks with known truth: the paper's experiment (Tables 1 and 2), the
//! equivalence of Method 1 and Method 2, the planner, blunders and a Monte-Carlo check of σ.

use isopipe::adjust::iso::{run_iso, IsoOptions, IsoResult};
use isopipe::adjust::model::Method;
use isopipe::block::Block;
use isopipe::simulate::plan::plan;
use isopipe::simulate::{simulate, BlockSpec};

fn block_of(spec: &BlockSpec) -> (Block, isopipe::simulate::Simulated) {
    let sim = simulate(spec);
    let b = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec).unwrap();
    (b, sim)
}

fn options(spec: &BlockSpec, method: Method) -> IsoOptions {
    isopipe::simulate::iso_options(spec, method)
}

fn check_rmse(r: &IsoResult, sim: &isopipe::simulate::Simulated) -> [f64; 3] {
    let mut s = [0.0; 3];
    let mut n = 0;
    for p in r.points.iter().filter(|p| p.role == "check") {
        let t = sim.truth.points.iter().find(|t| t.point == p.point).unwrap();
        for a in 0..3 {
            s[a] += (p.position_m[a] - t.position_m[a]).powi(2);
        }
        n += 1;
    }
    assert!(n > 50, "{n} check points");
    s.map(|v| (v / n as f64).sqrt())
}

fn assert_within_3_sigma(r: &IsoResult, spec: &BlockSpec) {
    let ls = r.lever_arm_sigma_m.unwrap();
    let bs = r.boresight_sigma_arcsec.unwrap();
    for a in 0..3 {
        let dl = r.lever_arm_m[a] - spec.lever_arm_m[a];
        assert!(dl.abs() < 3.0 * ls[a], "{:?} lever arm[{a}] off by {dl} m, σ {}", r.method, ls[a]);
        let db = (r.boresight_deg[a] - spec.boresight_deg[a]) * 3600.0;
        assert!(db.abs() < 3.0 * bs[a], "{:?} boresight[{a}] off by {db}\", σ {}", r.method, bs[a]);
    }
}

#[test]
fn habib2010_table1_and_table2_both_methods() {
    let spec = BlockSpec::preset("habib2010").unwrap();
    let (block, sim) = block_of(&spec);
    assert_eq!(block.images.len(), 32);
    let r1 = run_iso(&block, &options(&spec, Method::Method1)).unwrap();
    let r2 = run_iso(&block, &options(&spec, Method::Method2)).unwrap();
    for r in [&r1, &r2] {
        assert_within_3_sigma(r, &spec);
        // The paper: σ̂0 = 0.0030 mm; σ ≈ 0.03 m horizontal, ≈ 0.09 m vertical; ≈ 11".
        assert!((r.sigma0_mm - 0.003).abs() < 0.0005, "σ̂0 {} mm", r.sigma0_mm);
        assert!(r.chi2_pass || (r.sigma0 - 1.0).abs() < 0.05, "χ² test: σ̂0 {}", r.sigma0);
        let ls = r.lever_arm_sigma_m.unwrap();
        assert!(ls[0] > 0.01 && ls[0] < 0.06 && ls[1] > 0.01 && ls[1] < 0.06, "{ls:?}");
        assert!(ls[2] > 0.04 && ls[2] < 0.2, "{ls:?}");
        for s in r.boresight_sigma_arcsec.unwrap() {
            assert!(s > 1.0 && s < 30.0, "boresight σ {s}\"");
        }
        // Table 2: RMSE 0.033 / 0.050 / 0.165 m.
        let rmse = check_rmse(r, &sim);
        assert!(rmse[0] < 0.08 && rmse[1] < 0.08 && rmse[2] < 0.3, "check RMSE {rmse:?}");
    }
    // Same data, same stochastic model: the same minimum.
    for a in 0..3 {
        assert!((r1.lever_arm_m[a] - r2.lever_arm_m[a]).abs() < 1e-4, "lever arm {a}");
        assert!(((r1.boresight_deg[a] - r2.boresight_deg[a]) * 3600.0).abs() < 0.05, "boresight {a}");
    }
    // Method 1 carries more correlation than Method 2 (paper: 0.12 vs 0.08) and the Zo of
    // neighbouring images correlate strongly in Method 1 (paper: 0.95).
    let (c1, c2) = (r1.mean_abs_correlation.unwrap(), r2.mean_abs_correlation.unwrap());
    assert!(c1 > c2 && c1 < 0.3 && c2 > 0.01, "mean |r|: {c1} vs {c2}");
    assert!(r1.largest_correlations[0].r.abs() > 0.9 && r1.largest_correlations[0].a.contains("Zo"));
}

#[test]
fn planner_judges_flight_configurations() {
    let good = plan(&BlockSpec::preset("habib2010").unwrap()).unwrap();
    assert!(good.not_determined.is_empty(), "{:?}", good.not_determined);
    let ls = good.lever_arm_sigma_m.unwrap();
    assert!(ls.iter().all(|s| *s < 0.2), "{ls:?}");
    assert_eq!(good.iop_sigma.len(), 3);
    let one_way = plan(&BlockSpec::preset("habib2010_one_direction").unwrap()).unwrap();
    assert!(one_way.not_determined.iter().any(|m| m.contains("lever arm")), "{:?}", one_way.not_determined);
    let mut no_control = BlockSpec::preset("small").unwrap();
    no_control.control.clear();
    let p = plan(&no_control).unwrap();
    assert!(
        p.not_determined.iter().any(|m| m.contains("lever arm z") && m.contains("vertical control")),
        "{:?}",
        p.not_determined
    );
}

#[test]
fn rank_deficiency_is_named_before_iterating() {
    let spec = BlockSpec::preset("habib2010_one_direction").unwrap();
    let (block, _) = block_of(&spec);
    let e = match run_iso(&block, &options(&spec, Method::Method2)) {
        Ok(r) => panic!("adjusted an undetermined block: lever arm σ {:?}", r.lever_arm_sigma_m),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("lever arm") && e.contains("not determined"), "{e}");
    // The same above the dense size: inverse iteration with the factor finds the defect.
    let mut o = options(&spec, Method::Method2);
    o.dense_covariance_max_dim = 0;
    let e = match run_iso(&block, &o) {
        Ok(r) => panic!("adjusted an undetermined block (large path): lever arm σ {:?}", r.lever_arm_sigma_m),
        Err(e) => e.to_string(),
    };
    eprintln!("large path: {e}");
    assert!(e.contains("not determined") && (e.contains("lever arm") || e.contains("boresight")), "{e}");
    // A free datum (no POS, no control): 7 null directions over all images.
    let spec = BlockSpec::preset("habib2010").unwrap();
    let (mut block, _) = block_of(&spec);
    for p in &mut block.points {
        p.control = None;
    }
    let mut o = options(&spec, Method::Method1);
    o.model.use_pos = false;
    o.model.mounts[0].estimate_lever_arm = false;
    o.model.mounts[0].estimate_boresight = false;
    for dense in [2500, 0] {
        o.dense_covariance_max_dim = dense;
        let e = match run_iso(&block, &o) {
            Ok(_) => panic!("adjusted a block without datum (dense limit {dense})"),
            Err(e) => e.to_string(),
        };
        eprintln!("free datum, dense limit {dense}: {e}");
        // (The null vector the inverse iteration finds mixes the 7 free directions; it names
        // the parameters it moves most, as the dense path's first message does.)
        assert!(e.contains("is not determined") && e.contains("image img"), "{e}");
    }
    // And a determined block passes it (no false "not determined").
    let spec = BlockSpec::preset("habib2010").unwrap();
    let (block, _) = block_of(&spec);
    let mut o = options(&spec, Method::Method1);
    o.dense_covariance_max_dim = 0;
    run_iso(&block, &o).expect("habib2010 is determined");
}

#[test]
fn five_percent_blunders_are_found_and_mounting_stays_within_3_sigma() {
    let mut spec = BlockSpec::preset("habib2010").unwrap();
    spec.blunder_fraction = 0.05;
    let (block, sim) = block_of(&spec);
    let blunders: std::collections::HashSet<(String, String)> = sim.truth.blunders.iter().cloned().collect();
    assert!(blunders.len() > 150, "{} blunders", blunders.len());
    let r = run_iso(&block, &options(&spec, Method::Method2)).unwrap();
    assert_within_3_sigma(&r, &spec);
    let rejected: std::collections::HashSet<(String, String)> =
        r.rejected.iter().map(|x| (x.image.clone(), x.point.clone())).collect();
    let found = blunders.iter().filter(|b| rejected.contains(b)).count();
    // Blunders below the detectable size remain; nearly all large ones are listed.
    assert!(found as f64 > 0.9 * blunders.len() as f64, "found {found} of {}", blunders.len());
    // A blunder in a two-ray point makes both rays equally suspect, so companions go too.
    assert!(
        rejected.len() < blunders.len() * 3 / 2 + 20,
        "{} rejected for {} blunders",
        rejected.len(),
        blunders.len()
    );
    assert!(r.rejected.iter().all(|x| x.reason.contains("w-test") || x.reason.contains("robust round")));
}

/// Wrong partners on the epipolar line: the observation moved to where another ground point
/// on the ray of another image of the same track projects (a repetitive pattern matched one
/// period off). The fundamental matrix cannot see them; only rays from a third image can.
/// Returns the corrupted block and the (image, point) names moved.
fn with_epipolar_blunders(
    block: &Block,
    sim: &isopipe::simulate::Simulated,
    share: f64,
    seed: u64,
) -> (Block, Vec<(String, String)>) {
    use isopipe::geometry::{rotation_opk, Vec3};
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let truth_pose = |i: usize| {
        let t = &sim.truth.images[i];
        let a = t.opk_deg.map(f64::to_radians);
        (Vec3::from(t.center_m), rotation_opk(&Vec3::new(a[0], a[1], a[2])))
    };
    let cam = block.camera();
    let per_point = block.observations_per_point();
    let mut out = block.clone();
    let mut moved = Vec::new();
    for (k, o) in block.observations.iter().enumerate() {
        if block.points[o.point].control.is_some() || rng.random::<f64>() >= share {
            continue;
        }
        let others: Vec<usize> = per_point[o.point].iter().copied().filter(|&j| j != k).collect();
        let other = &block.observations[others[rng.random_range(0..others.len())]];
        let t = sim.truth.points.iter().find(|t| t.point == block.points[o.point].name).unwrap();
        let (ca, _) = truth_pose(other.image);
        let (cb, rb) = truth_pose(o.image);
        // Slide the ground point along the other image's ray by 6–25 m of height.
        let x = Vec3::from(t.position_m);
        let u = (x - ca).normalize();
        let dz = rng.random_range(6.0..25.0) * if rng.random::<bool>() { 1.0 } else { -1.0 };
        let x2 = x + u * (dz / u[2]);
        let Some((c, r)) = cam.project(&cb, &rb, &x2) else { continue };
        let shift = (c - o.col_px).hypot(r - o.row_px);
        let inside = c > 1.0 && r > 1.0 && c < cam.width_px as f64 - 1.0 && r < cam.height_px as f64 - 1.0;
        if shift < 3.0 || !inside {
            continue;
        }
        out.observations[k].col_px = c;
        out.observations[k].row_px = r;
        moved.push((block.images[o.image].name.clone(), block.points[o.point].name.clone()));
    }
    (out, moved)
}

#[test]
fn ten_percent_wrong_matches_on_the_epipolar_line_leave_the_mounting_unchanged() {
    let spec = BlockSpec::preset("habib2010").unwrap();
    let (clean, sim) = block_of(&spec);
    let (bad, moved) = with_epipolar_blunders(&clean, &sim, 0.10, 3);
    let ties = clean.observations.iter().filter(|o| clean.points[o.point].control.is_none()).count();
    assert!(moved.len() as f64 > 0.07 * ties as f64, "{} of {ties} moved", moved.len());
    for method in [Method::Method1, Method::Method2] {
        let r0 = run_iso(&clean, &options(&spec, method)).unwrap();
        let r1 = run_iso(&bad, &options(&spec, method)).unwrap();
        let (ls, bs) = (r0.lever_arm_sigma_m.unwrap(), r0.boresight_sigma_arcsec.unwrap());
        for a in 0..3 {
            let dl = r1.lever_arm_m[a] - r0.lever_arm_m[a];
            assert!(dl.abs() < ls[a], "{method:?} lever arm[{a}]: {dl} m off the clean block's, σ {}", ls[a]);
            let db = (r1.boresight_deg[a] - r0.boresight_deg[a]) * 3600.0;
            assert!(db.abs() < bs[a], "{method:?} boresight[{a}]: {db}\" off the clean block's, σ {}", bs[a]);
        }
        // The wrong ones are listed: those in tracks of three or more rays can be seen.
        let rejected: std::collections::HashSet<(String, String)> =
            r1.rejected.iter().map(|x| (x.image.clone(), x.point.clone())).collect();
        let rays = |p: &str| clean.observations.iter().filter(|o| clean.points[o.point].name == p).count();
        let visible: Vec<&(String, String)> = moved.iter().filter(|m| rays(&m.1) >= 3).collect();
        let found = visible.iter().filter(|m| rejected.contains(*m)).count();
        eprintln!(
            "{method:?}: {} moved, {found} of {} in tracks of ≥ 3 rays listed, {} rejected; σ̂0 {:.3} (clean {:.3})",
            moved.len(),
            visible.len(),
            r1.rejected.len(),
            r1.sigma0,
            r0.sigma0
        );
        assert!(found as f64 > 0.9 * visible.len() as f64, "{method:?}: {found} of {} listed", visible.len());
        assert!(r1.sigma0 < 1.3 * r0.sigma0.max(1.0), "{method:?}: σ̂0 {} vs clean {}", r1.sigma0, r0.sigma0);
    }
}

#[test]
fn monte_carlo_spread_matches_reported_sigma() {
    monte_carlo("small", 40);
}

/// The same on the paper's block, 100 seeds (the spread of 30 would scatter by ±13 %).
#[test]
fn monte_carlo_on_habib2010() {
    monte_carlo("habib2010", 100);
}

/// `seeds` seeds of a preset, both methods: the empirical spread of the mounting estimates
/// against the mean reported σ, and the RMS of the normalised errors (error / σ) of the
/// Method 1 EOPs, of the check points of both methods, and of DG at the true mounting (σ from
/// the rays and the POS) — each within [0.8, 1.25] (deterministic seeds).
fn monte_carlo(preset: &str, seeds: u64) {
    let base = BlockSpec::preset(preset).unwrap();
    let methods = [Method::Method1, Method::Method2];
    let mut est: Vec<Vec<[f64; 6]>> = vec![Vec::new(); 2];
    let mut sig: Vec<Vec<[f64; 6]>> = vec![Vec::new(); 2];
    // Σ z², count: EOP (Method 1) position and angles, ISO points per method, DG points, and DG
    // points with the rays' σ alone.
    let mut z2 = [[0.0f64; 2]; 6];
    let add = |acc: &mut [f64; 2], e: f64, s: f64| {
        acc[0] += (e / s).powi(2);
        acc[1] += 1.0;
    };
    for seed in 0..seeds {
        let mut spec = base.clone();
        spec.seed = 1000 + seed;
        let (block, sim) = block_of(&spec);
        for (mi, &m) in methods.iter().enumerate() {
            let mut o = options(&spec, m);
            o.snooping_critical = None;
            o.huber_sigma = None;
            // Method 2 through the large-block covariance path (columns only), Method 1 dense
            // (which gives the EOP σ).
            if m == Method::Method2 {
                o.dense_covariance_max_dim = 0;
            }
            let r = run_iso(&block, &o).unwrap();
            let (l, ls) = (r.lever_arm_m, r.lever_arm_sigma_m.unwrap());
            let (b, bs) = (r.boresight_deg, r.boresight_sigma_arcsec.unwrap());
            est[mi].push([l[0], l[1], l[2], b[0] * 3600.0, b[1] * 3600.0, b[2] * 3600.0]);
            sig[mi].push([ls[0], ls[1], ls[2], bs[0], bs[1], bs[2]]);
            for p in r.points.iter().filter(|p| p.role == "check") {
                let t = sim.truth.points.iter().find(|t| t.point == p.point).unwrap();
                for a in 0..3 {
                    add(&mut z2[2 + mi], p.position_m[a] - t.position_m[a], p.sigma_m.unwrap()[a]);
                }
            }
            if m == Method::Method1 {
                for im in &r.images {
                    let t = sim.truth.images.iter().find(|t| t.image == im.image).unwrap();
                    let (sp, sa) = (im.sigma_position_m.unwrap(), im.sigma_attitude_arcsec.unwrap());
                    for a in 0..3 {
                        add(&mut z2[0], im.center_m[a] - t.center_m[a], sp[a]);
                    }
                    // Angle errors as the rotation between estimate and truth, in the
                    // estimate's ω, φ, κ parametrisation (small angles).
                    let d = [0, 1, 2].map(|a| (im.opk_deg[a] - t.opk_deg[a] + 540.0).rem_euclid(360.0) - 180.0);
                    for a in 0..3 {
                        add(&mut z2[1], d[a] * 3600.0, sa[a]);
                    }
                }
            }
        }
        let dg = isopipe::dg::dg_run("truth", &block, block.camera(), spec.lever_arm_m, spec.boresight_deg, 2, None);
        for p in dg.points.iter().filter(|p| p.role == "check") {
            let t = sim.truth.points.iter().find(|t| t.point == p.point).unwrap();
            for a in 0..3 {
                add(&mut z2[4], p.position_m[a] - t.position_m[a], p.sigma_m[a]);
                add(&mut z2[5], p.position_m[a] - t.position_m[a], p.sigma_from_rays_m[a]);
            }
        }
    }
    for (mi, m) in methods.iter().enumerate() {
        let n = est[mi].len() as f64;
        for k in 0..6 {
            let mean = est[mi].iter().map(|e| e[k]).sum::<f64>() / n;
            let spread = (est[mi].iter().map(|e| (e[k] - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            let reported = (sig[mi].iter().map(|s| s[k] * s[k]).sum::<f64>() / n).sqrt();
            let ratio = spread / reported;
            eprintln!("{preset} {m:?} mounting parameter {k}: spread / σ {ratio:.3}");
            assert!(
                (0.8..=1.25).contains(&ratio),
                "{m:?} parameter {k}: spread {spread} vs σ {reported} (ratio {ratio:.2})"
            );
        }
    }
    let rms = |a: [f64; 2]| (a[0] / a[1]).sqrt();
    let names = ["M1 EOP position", "M1 EOP angles", "M1 check points", "M2 check points", "DG check points"];
    for (i, name) in names.iter().enumerate() {
        eprintln!("{preset} {name}: RMS of error/σ {:.3} over {}", rms(z2[i]), z2[i][1]);
        assert!((0.8..=1.25).contains(&rms(z2[i])), "{name}: RMS of error/σ {:.3}", rms(z2[i]));
    }
    // The rays' σ alone (what DG reported before) leave the POS errors out.
    eprintln!("{preset} DG check points, rays' σ only: RMS of error/σ {:.3}", rms(z2[5]));
    assert!(rms(z2[5]) > 1.5, "{:.3}", rms(z2[5]));
}

#[test]
fn sparse_covariance_recovery_matches_dense_inverse() {
    let spec = BlockSpec::preset("small").unwrap();
    let (block, _) = block_of(&spec);
    let mut o = options(&spec, Method::Method1);
    o.snooping_critical = None;
    let dense = run_iso(&block, &o).unwrap();
    o.dense_covariance_max_dim = 0;
    let sparse = run_iso(&block, &o).unwrap();
    assert!(dense.mean_abs_correlation.is_some() && sparse.mean_abs_correlation.is_none());
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-8 * a.abs().max(1e-12);
    for a in 0..3 {
        assert!(close(dense.lever_arm_sigma_m.unwrap()[a], sparse.lever_arm_sigma_m.unwrap()[a]));
        assert!(close(dense.boresight_sigma_arcsec.unwrap()[a], sparse.boresight_sigma_arcsec.unwrap()[a]));
    }
    let mut compared = 0;
    for (p, q) in dense.points.iter().zip(&sparse.points) {
        if let (Some(sd), Some(ss)) = (p.sigma_m, q.sigma_m) {
            for a in 0..3 {
                assert!(close(sd[a], ss[a]), "{}: {sd:?} vs {ss:?}", p.point);
            }
            compared += 1;
        }
    }
    assert!(compared >= 30, "{compared} points compared");
}

#[test]
fn self_calibration_recovers_a_wrong_principal_distance() {
    // The block is measured with c = 60 mm; the configured camera says 60.15 mm.
    let spec = BlockSpec::preset("habib2010").unwrap();
    let (mut block, _) = block_of(&spec);
    block.cameras[0].focal_mm = 60.15;
    let mut o = options(&spec, Method::Method2);
    o.model.mounts[0].estimate_iop = [true, true, true, false, false, false, false, false];
    let r = run_iso(&block, &o).unwrap();
    let (name, c, sc) = &r.iop[0];
    assert_eq!(name, "c");
    let sc = sc.unwrap();
    assert!((c - 60.0).abs() < 3.0 * sc && sc < 0.02, "c = {c} ± {sc}");
    assert_within_3_sigma(&r, &spec);
    // Without self-calibration the wrong c biases the mounting (vertical lever arm).
    let fixed = run_iso(&block, &options(&spec, Method::Method2)).unwrap();
    assert!(
        (fixed.lever_arm_m[2] - 1.0).abs() > (r.lever_arm_m[2] - 1.0).abs(),
        "{} vs {}",
        fixed.lever_arm_m[2],
        r.lever_arm_m[2]
    );
}

#[test]
fn truth_projections_reproduce_the_simulated_observations() {
    use isopipe::geometry::{rotation_opk, Vec3 as V};
    for noise in [0.0, 0.5] {
        let mut spec = BlockSpec::preset("habib2010").unwrap();
        spec.image_noise_px = noise;
        let sim = simulate(&spec);
        let cam = &sim.truth.camera;
        let img: std::collections::HashMap<&str, (V, isopipe::geometry::Mat3)> = sim
            .truth
            .images
            .iter()
            .map(|i| (i.image.as_str(), (V::from(i.center_m), rotation_opk(&V::from(i.opk_deg.map(f64::to_radians))))))
            .collect();
        let pts: std::collections::HashMap<&str, V> =
            sim.truth.points.iter().map(|p| (p.point.as_str(), V::from(p.position_m))).collect();
        let mut sum2 = 0.0;
        for (i, p, c, r) in &sim.obs_rows {
            let (xo, rc) = img[i.as_str()];
            let (pc, pr) = cam.project(&xo, &rc, &pts[p.as_str()]).unwrap();
            sum2 += (pc - c).powi(2) + (pr - r).powi(2);
        }
        let rms = (sum2 / (2 * sim.obs_rows.len()) as f64).sqrt();
        if noise == 0.0 {
            assert!(rms < 1e-3, "noise-free: RMS {rms} px (CSV rounding only)");
        } else {
            assert!((rms - noise).abs() < 0.03 * noise, "RMS {rms} px for σ {noise} px");
        }
    }
}

/// A near-degenerate start: one image's tie observations carry a weight 10¹⁰ times the rest
/// (σ = 5·10⁻⁶ px against 0.5), so eliminating its points cancels its orientation's diagonal
/// below zero (measured: ω's 9.8e19 before elimination, −1.6e10 after; the old check read
/// that as "no observation depends on it"). That is a numerical breakdown, not a missing observation: the check must
/// not say "no observation depends on it", and the adjustment must still run.
#[test]
fn a_cancelled_reduced_pivot_is_not_reported_as_a_missing_observation() {
    let spec = BlockSpec::preset("habib2010").unwrap();
    let (mut block, _) = block_of(&spec);
    let img = block.images.iter().position(|i| i.name == "img0010").unwrap();
    for o in block.observations.iter_mut().filter(|o| o.image == img) {
        o.sigma_px = 5e-6;
    }
    let mut o = options(&spec, Method::Method1);
    o.huber_sigma = None;
    o.snooping_critical = None;
    match run_iso(&block, &o) {
        Ok(r) => {
            assert!(!r.warnings.iter().any(|w| w.message.contains("no observation depends on it")), "{:?}", r.warnings);
            assert!(r.lever_arm_m.iter().all(|v| v.is_finite()));
        }
        Err(e) => {
            // Iterating worked; only the final covariance factorisation may break down at
            // this conditioning, and it must say that it is a matter of floating point.
            let e = e.to_string();
            assert!(!e.contains("no observation depends on it"), "{e}");
            assert!(e.contains("floating point") && e.contains("5.000e-6"), "{e}");
        }
    }
}

/// With the POS attitude σ given 5× too small (2″ for 10″ of noise) and the image σ 2× too
/// small (0.25 px for 0.5 px), variance components find both factors, and Pope's τ-test on the
/// clean block then rejects what its significance lets through by chance: α·n within the
/// binomial 3σ. Baarda's w-test with the wrong σ rejects far more. The large-block path
/// (stochastic traces) is checked against the exact one.
#[test]
fn variance_components_find_a_wrong_attitude_sigma_and_pope_rejects_at_its_rate() {
    use isopipe::adjust::iso::OutlierTest;
    use isopipe::adjust::vce::ObsGroup;
    let mut spec = BlockSpec::preset("habib2010").unwrap();
    spec.seed = 11;
    let sim = isopipe::simulate::simulate(&spec);
    let wrong = sim.block(0.5 * spec.image_noise_px, spec.pos_position_sigma_m, 2.0).unwrap();
    let mut opts = options(&spec, Method::Method1);
    opts.huber_sigma = None;
    opts.variance_components = true;
    let r = run_iso(&wrong, &opts).unwrap();
    assert_eq!(r.outlier_test, OutlierTest::Pope);
    let vc = |r: &IsoResult, g: ObsGroup| r.variance_components.iter().find(|v| v.group == g).cloned().unwrap();
    let att = vc(&r, ObsGroup::PosAttitude);
    assert_eq!(att.redundancy_method, "exact");
    // σ̂ relative to the a-priori σ has a relative σ of 1/√(2r).
    let tol = 3.0 / (2.0 * att.redundancy).sqrt();
    assert!(
        (att.sigma_factor / 5.0 - 1.0).abs() < tol,
        "attitude factor {} (r {:.1})",
        att.sigma_factor,
        att.redundancy
    );
    for (g, truth) in [(ObsGroup::Image, 2.0), (ObsGroup::ControlImage, 2.0), (ObsGroup::PosPosition, 1.0)] {
        let v = vc(&r, g);
        let tol = 3.0 / (2.0 * v.redundancy).sqrt();
        assert!((v.sigma_factor / truth - 1.0).abs() < tol, "{g:?} factor {} (r {:.1})", v.sigma_factor, v.redundancy);
    }
    assert!((r.sigma0 - 1.0).abs() < 0.02, "σ̂0 after the variance components: {}", r.sigma0);
    // Exact redundancy numbers: their sum over the groups is the degrees of freedom.
    let total: f64 = r.variance_components.iter().map(|v| v.redundancy).sum();
    assert!((total - r.dof as f64).abs() < 1e-6, "Σ r_g {total} vs dof {}", r.dof);
    // Clean data: rejections by chance only. w is the larger of an observation's two
    // components, so α per observation is 1 − (1 − α₁)² with α₁ the two-sided tail at the
    // τ critical value (≈ the normal one at this redundancy).
    let n = wrong.observations.len() as f64;
    let z = isopipe::adjust::vce::tau_critical(3.29, r.dof as f64);
    let tail = 2.0 * (1.0 - normal_cdf(z));
    let alpha = 1.0 - (1.0 - tail).powi(2);
    let expected = alpha * n;
    let band = 3.0 * (n * alpha * (1.0 - alpha)).sqrt();
    let k = r.rejected.len() as f64;
    eprintln!(
        "Pope after VCE: {k} of {n} rejected, expected {expected:.1} ± {band:.1}; (group, factor, redundancy) {:?}",
        r.variance_components.iter().map(|v| (v.group, v.sigma_factor, v.redundancy)).collect::<Vec<_>>()
    );
    assert!((k - expected).abs() <= band.max(1.0), "{k} rejected, expected {expected:.1} ± {band:.1}");
    // Baarda with the wrong σ, for the record.
    let mut baarda = options(&spec, Method::Method1);
    baarda.huber_sigma = None;
    let rb = run_iso(&wrong, &baarda).unwrap();
    eprintln!("Baarda with the wrong σ: {} rejected, σ̂0 {:.3}", rb.rejected.len(), rb.sigma0);
    assert!(rb.rejected.len() as f64 > 10.0 * expected, "Baarda: {} rejected", rb.rejected.len());
    // Pope with σ̂0 alone (no variance components) also rejects at its rate here: the image
    // group, whose σ is 2× off, dominates σ̂0.
    let mut pope = baarda.clone();
    pope.outlier_test = OutlierTest::Pope;
    let rp = run_iso(&wrong, &pope).unwrap();
    eprintln!("Pope with σ̂0 only: {} rejected, σ̂0 {:.3}", rp.rejected.len(), rp.sigma0);
    assert!((rp.rejected.len() as f64 - expected).abs() <= band.max(1.0), "Pope: {} rejected", rp.rejected.len());
    // Above the dense size with the selected inverse: the same exact redundancies.
    let mut selected = opts.clone();
    selected.dense_covariance_max_dim = 10;
    let rsel = run_iso(&wrong, &selected).unwrap();
    for g in [ObsGroup::Image, ObsGroup::ControlImage, ObsGroup::PosPosition, ObsGroup::PosAttitude, ObsGroup::Control]
    {
        let (d, s) = (vc(&r, g), vc(&rsel, g));
        assert_eq!(s.redundancy_method, "exact");
        assert!((d.redundancy - s.redundancy).abs() < 1e-6, "{g:?}: {} vs {}", d.redundancy, s.redundancy);
        assert!((d.sigma_factor - s.sigma_factor).abs() < 1e-6, "{g:?}: {} vs {}", d.sigma_factor, s.sigma_factor);
    }
    assert_eq!(rsel.rejected.len(), r.rejected.len());
    // The large-block path without it: the same groups from stochastic traces (Σ over the
    // groups = dof).
    let mut sparse = opts.clone();
    sparse.dense_covariance_max_dim = 10;
    sparse.selected_inverse = false;
    let rs = run_iso(&wrong, &sparse).unwrap();
    // (There the control and check points' image observations count with the tie points.)
    assert!(rs.variance_components.iter().all(|v| v.group != ObsGroup::ControlImage));
    for g in [ObsGroup::Image, ObsGroup::PosPosition, ObsGroup::PosAttitude] {
        let (mut d, s) = (vc(&r, g), vc(&rs, g));
        if g == ObsGroup::Image {
            d.redundancy += vc(&r, ObsGroup::ControlImage).redundancy;
        }
        assert_eq!(s.redundancy_method, "stochastic");
        assert!(
            (d.redundancy - s.redundancy).abs() < 0.05 * d.redundancy.max(20.0),
            "{g:?} redundancy: exact {} vs stochastic {}",
            d.redundancy,
            s.redundancy
        );
        assert!(
            (d.sigma_factor / s.sigma_factor - 1.0).abs() < 0.05,
            "{g:?}: {} vs {}",
            d.sigma_factor,
            s.sigma_factor
        );
    }
    let total: f64 = rs.variance_components.iter().map(|v| v.redundancy).sum();
    assert!((total - rs.dof as f64).abs() < 1e-6 * rs.dof as f64, "Σ r_g {total} vs dof {}", rs.dof);
}

/// The operator's image measurements of control and check points are a variance group of their
/// own: with the tie points at their σ and the measurements 2.6× noisier than the same σ says,
/// the tie points' factor stays 1 and the measurements' comes out 2.6 (within 3/√(2r) of each).
/// One group for both would have weighted the measurements by the tie points' σ̂.
#[test]
fn variance_components_weigh_the_operators_measurements_apart_from_the_tie_points() {
    use isopipe::adjust::vce::ObsGroup;
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let mut spec = BlockSpec::preset("habib2010").unwrap();
    spec.seed = 12;
    let sim = isopipe::simulate::simulate(&spec);
    let mut block = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec).unwrap();
    // Extra noise on the measurements: total σ = 2.6 × the given one.
    let extra = spec.image_noise_px * (2.6f64 * 2.6 - 1.0).sqrt();
    let noise = rand_distr::Normal::new(0.0, extra).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut measured = 0;
    for o in &mut block.observations {
        if block.points[o.point].control.is_some() {
            o.col_px += noise.sample(&mut rng);
            o.row_px += noise.sample(&mut rng);
            measured += 1;
        }
    }
    assert!(measured > 30, "{measured} measurements");
    let mut opts = options(&spec, Method::Method2);
    opts.huber_sigma = None;
    opts.variance_components = true;
    let r = run_iso(&block, &opts).unwrap();
    let vc = |g: ObsGroup| r.variance_components.iter().find(|v| v.group == g).cloned().unwrap();
    eprintln!(
        "{:?}",
        r.variance_components.iter().map(|v| (v.group, v.sigma_factor, v.redundancy)).collect::<Vec<_>>()
    );
    for (g, truth) in [(ObsGroup::Image, 1.0), (ObsGroup::ControlImage, 2.6)] {
        let v = vc(g);
        assert!(v.estimated, "{g:?}");
        let tol = 3.0 / (2.0 * v.redundancy).sqrt();
        assert!((v.sigma_factor / truth - 1.0).abs() < tol, "{g:?} factor {} (r {:.1})", v.sigma_factor, v.redundancy);
    }
    // Every measurement is in the group but those the τ-test rejected.
    let n = vc(ObsGroup::ControlImage).count;
    assert!(n <= 2 * measured && n >= 2 * measured - 2 * r.rejected.len(), "{n} of {measured} measurements");
}

/// Φ by the complementary error function (Abramowitz & Stegun 7.1.26 is too coarse in the
/// tail; this is W. J. Cody's rational form through `erfc` of libm-quality series).
fn normal_cdf(z: f64) -> f64 {
    0.5 * erfc(-z / std::f64::consts::SQRT_2)
}

/// erfc by its continued fraction (x > 2) or series (x ≤ 2), to 1e-12.
fn erfc(x: f64) -> f64 {
    if x < 0.0 {
        return 2.0 - erfc(-x);
    }
    if x < 2.0 {
        // erf series: 2/√π Σ (−1)ⁿ x^(2n+1) / (n! (2n+1)).
        let mut sum = 0.0;
        let mut term = x;
        let mut n = 0.0;
        while term.abs() > 1e-17 {
            sum += term / (2.0 * n + 1.0);
            n += 1.0;
            term *= -x * x / n;
        }
        return 1.0 - 2.0 / std::f64::consts::PI.sqrt() * sum;
    }
    // Lentz's continued fraction for √π·e^{x²}·erfc(x) = 1/(x + (1/2)/(x + 1/(x + (3/2)/(x + …)))).
    let mut f = x;
    for k in (1..60).rev() {
        f = x + (k as f64 / 2.0) / f;
    }
    (-x * x).exp() / (f * std::f64::consts::PI.sqrt())
}

/// External reliability, checked by doing it: the POS attitude error of MDB size that moves
/// the boresight κ most (as `result.json` predicts it) is put into that observation, and the
/// adjusted boresight κ moves by the predicted amount. Every group has an MDB.
#[test]
fn an_undetected_pos_error_of_mdb_size_shifts_the_mounting_as_predicted() {
    use isopipe::geometry::{exp_so3, Vec3};
    let spec = BlockSpec::preset("habib2010").unwrap();
    let (block, _) = block_of(&spec);
    let mut o = options(&spec, Method::Method1);
    o.snooping_critical = None;
    o.huber_sigma = None;
    let r = run_iso(&block, &o).unwrap();
    let rel = r.reliability.as_ref().expect("dense covariance: reliability");
    for g in &rel.groups {
        assert!(g.mdb_median > 0.0 && g.mdb_max >= g.mdb_median && g.mdb_max.is_finite(), "{g:?}");
    }
    let img = rel.groups.iter().find(|g| g.group == "image").unwrap();
    // δ0·σ/√r with σ 0.5 px and image redundancy numbers of 0.6–0.9.
    assert!(img.mdb_median > 2.0 && img.mdb_median < 3.0, "{img:?}");
    let eff = rel.mounting_effect.iter().find(|e| e.parameter == "boresight Δκ").unwrap();
    let (name, kind, comp) = ["position", "attitude"]
        .iter()
        .find_map(|k| eff.observation.split_once(&format!(" {k} component ")).map(|(n, c)| (n, *k, c)))
        .expect("a POS observation");
    let comp: usize = comp.parse().unwrap();
    let i = block.images.iter().position(|im| im.name == name).unwrap();
    let sigma = if kind == "position" {
        block.images[i].sigma_pos.sigmas()[comp]
    } else {
        block.images[i].sigma_att.sigmas()[comp]
    };
    let bias = |blk: &mut Block, b: f64| {
        if kind == "position" {
            blk.images[i].pos_m[comp] += b;
        } else {
            let mut v = Vec3::zeros();
            v[comp] = b;
            blk.images[i].body_to_ground = blk.images[i].body_to_ground * exp_so3(&v);
        }
    };
    let shift_of = |b: f64| {
        let mut blk = block.clone();
        bias(&mut blk, b);
        let rb = run_iso(&blk, &o).unwrap();
        let adjusted = rb.images.iter().find(|im| im.image == name).unwrap().pos_m[comp] - r.images[i].pos_m[comp];
        ((rb.boresight_deg[2] - r.boresight_deg[2]) * 3600.0, adjusted)
    };
    // Linear in the bias b: the adjusted POS follows by (1 − r)·b, which measures the
    // observation's redundancy number r, and so its MDB δ0·σ/√r; the boresight moves by
    // b times a sensitivity. The prediction must be MDB × sensitivity.
    let b = sigma;
    let (shift, adjusted) = shift_of(b);
    if kind == "position" {
        let r_i = 1.0 - adjusted / b;
        let mdb = isopipe::adjust::iso::RELIABILITY_DELTA0 * sigma / r_i.sqrt();
        let expected = shift / b * mdb;
        eprintln!(
            "boresight κ: predicted shift {:.3}″ ({:.2} σ) from {}; measured r {r_i:.3}, MDB {mdb:.4} m, shift {expected:.3}″",
            eff.shift, eff.shift_over_sigma, eff.observation
        );
        assert!(
            (expected.abs() - eff.shift.abs()).abs() < 0.02 * eff.shift.abs(),
            "{expected}″ vs predicted {}″",
            eff.shift
        );
    } else {
        // Attitude: the measured shift per unit bias must make the predicted shift a bias of at
        // least δ0·σ (r ≤ 1).
        let mdb = eff.shift.abs() / (shift / b).abs();
        eprintln!("boresight κ: predicted {:.3}″ from {}; implied MDB {mdb:.3e} rad", eff.shift, eff.observation);
        assert!(mdb > isopipe::adjust::iso::RELIABILITY_DELTA0 * sigma * 0.98, "MDB {mdb}, σ {sigma}");
    }
}

/// Difference of two ω, φ, κ triples (deg) in arcsec, each angle wrapped to ±180°.
fn opk_diff_arcsec(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|k| ((a[k] - b[k] + 540.0).rem_euclid(360.0) - 180.0) * 3600.0)
}

/// The oblique five-camera rig (a nadir camera and four at 45°, one POS event per exposure):
/// every camera's lever arm and boresight within 3σ of the truth for both methods, the two
/// methods equal to 0.1 mm / 0.1″, and the relative orientations within 3σ.
#[test]
fn rig_oblique5_every_camera_within_3_sigma_and_both_methods_agree() {
    let spec = BlockSpec::preset("rig_oblique5").unwrap();
    let (block, _sim) = block_of(&spec);
    assert_eq!(block.cameras.len(), 5);
    let truth = spec.cameras();
    let mut runs = Vec::new();
    for m in [Method::Method1, Method::Method2] {
        let t0 = std::time::Instant::now();
        let r = run_iso(&block, &options(&spec, m)).unwrap();
        eprintln!(
            "{m:?}: {} frames, {} observations, σ̂0 {:.3}, {} iterations, {:.1} s",
            block.images.len(),
            block.observations.len(),
            r.sigma0,
            r.iterations,
            t0.elapsed().as_secs_f64()
        );
        assert_eq!(r.cameras.len(), 5);
        // One POS observation per exposure: 3 × 9 + 7 exposures, not one per frame.
        assert_eq!(r.groups.iter().find(|g| g.group == "pos_position").unwrap().count, 34);
        for (c, t) in r.cameras.iter().zip(&truth) {
            let (ls, bs) = (c.lever_arm_sigma_m.unwrap(), c.boresight_sigma_arcsec.unwrap());
            let db = opk_diff_arcsec(c.boresight_deg, t.boresight_deg);
            for a in 0..3 {
                let dl = c.lever_arm_m[a] - t.lever_arm_m[a];
                eprintln!(
                    "  {} lever[{a}] {:+.2}σ (σ {:.4} m)  boresight[{a}] {:+.2}σ (σ {:.2}\")",
                    c.camera,
                    dl / ls[a],
                    ls[a],
                    db[a] / bs[a],
                    bs[a]
                );
                assert!(dl.abs() < 3.0 * ls[a], "{m:?} {} lever arm[{a}] off by {dl} m, σ {}", c.camera, ls[a]);
                assert!(db[a].abs() < 3.0 * bs[a], "{m:?} {} boresight[{a}] off by {}\", σ {}", c.camera, db[a], bs[a]);
            }
        }
        // Relative orientation of each oblique to the nadir camera, against the truth's.
        let b =
            |deg: [f64; 3]| isopipe::geometry::rotation_opk(&isopipe::geometry::Vec3::from(deg.map(f64::to_radians)));
        for ro in &r.relative_orientation {
            let t = truth.iter().find(|t| t.name == ro.camera).unwrap();
            let rt = b(truth[0].boresight_deg).transpose() * b(t.boresight_deg);
            let at = isopipe::geometry::opk_from_rotation(&rt).map(f64::to_degrees);
            let d = opk_diff_arcsec(ro.rotation_deg, [at[0], at[1], at[2]]);
            let off_t =
                isopipe::geometry::Vec3::from(truth[0].lever_arm_m) - rt * isopipe::geometry::Vec3::from(t.lever_arm_m);
            let (rs, os) = (ro.rotation_sigma_arcsec.unwrap(), ro.offset_sigma_m.unwrap());
            for a in 0..3 {
                assert!(
                    d[a].abs() < 3.0 * rs[a],
                    "{m:?} {} relative rotation[{a}] off by {}\", σ {}",
                    ro.camera,
                    d[a],
                    rs[a]
                );
                let e = ro.offset_m[a] - off_t[a];
                assert!(e.abs() < 3.0 * os[a], "{m:?} {} offset[{a}] off by {e} m, σ {}", ro.camera, os[a]);
            }
        }
        assert_eq!(r.relative_orientation.len(), 4);
        runs.push(r);
    }
    for (a, b) in runs[0].cameras.iter().zip(&runs[1].cameras) {
        let db = opk_diff_arcsec(a.boresight_deg, b.boresight_deg);
        for k in 0..3 {
            assert!((a.lever_arm_m[k] - b.lever_arm_m[k]).abs() < 1e-4, "{}: Method 1 ≠ Method 2 lever arm", a.camera);
            assert!(db[k].abs() < 0.1, "{}: Method 1 ≠ Method 2 boresight by {}\"", a.camera, db[k]);
        }
    } // DG with the calibrated rig: the joint covariance of the five mountings enters the
      // points' σ (it did not for a rig before), so σ grows beyond the rays' and the POS's part,
      // and the check-point errors are covered by it.
    let r = &runs[1];
    let setups: Vec<isopipe::dg::DgSetup> = block
        .cameras
        .iter()
        .zip(&r.cameras)
        .map(|(cam, c)| isopipe::dg::DgSetup {
            camera: isopipe::adjust::iso::calibrated_camera_from(cam, &c.iop),
            lever_arm_m: c.lever_arm_m,
            boresight_deg: c.boresight_deg,
        })
        .collect();
    let cov = isopipe::adjust::iso::rig_mounting_covariance(r);
    assert_eq!(cov.nrows(), 30);
    let with = isopipe::dg::dg_run_rig("with", &block, &setups, 2, Some(&cov));
    let without = isopipe::dg::dg_run_rig("without", &block, &setups, 2, None);
    let (mut z2, mut z2_without, mut n, mut grew) = (0.0, 0.0, 0, 0);
    for (p, q) in with.points.iter().zip(&without.points).filter(|(p, _)| p.role == "check") {
        assert_eq!(p.point, q.point);
        let t = _sim.truth.points.iter().find(|t| t.point == p.point).unwrap();
        for a in 0..3 {
            assert!(p.sigma_m[a] >= q.sigma_m[a] - 1e-12, "{}: σ shrank", p.point);
            grew += usize::from(p.sigma_m[a] > 1.01 * q.sigma_m[a]);
            let e = p.position_m[a] - t.position_m[a];
            z2 += (e / p.sigma_m[a]).powi(2);
            z2_without += (e / q.sigma_m[a]).powi(2);
            n += 1;
        }
    }
    let (rms, rms_without) = ((z2 / n as f64).sqrt(), (z2_without / n as f64).sqrt());
    eprintln!(
        "DG calibrated, {} check coordinates: RMS of error/σ {rms:.3} with the mountings' covariance, {rms_without:.3} without; σ grew by > 1 % in {grew}",
        n
    );
    assert!(n > 0 && grew > n / 2, "{grew} of {n}");
    assert!(rms <= 1.25, "{rms}");
}

/// Monte Carlo of the oblique rig, 30 seeds (Method 2; Method 1 equals it, above), tie points
/// thinned to a 90 m grid to keep it short: per camera, the RMS over its six mounting
/// parameters and the seeds of (estimate − truth) / reported σ within [0.8, 1.25] (180
/// samples each: ±5 % sampling scatter; one parameter's spread over 30 seeds alone scatters
/// by ±13 %, so those are printed, not asserted).
#[test]
fn monte_carlo_of_the_oblique_rig() {
    let mut base = BlockSpec::preset("rig_oblique5").unwrap();
    base.tie_spacing_m = 90.0;
    base.check_points = 0;
    let seeds = 30;
    let truth = base.cameras();
    // Per camera and parameter: Σ z², and the estimates.
    let mut z2 = vec![[0.0f64; 6]; truth.len()];
    for seed in 0..seeds {
        let mut spec = base.clone();
        spec.seed = 2000 + seed;
        let (block, _) = block_of(&spec);
        let mut o = options(&spec, Method::Method2);
        o.snooping_critical = None;
        o.huber_sigma = None;
        let r = run_iso(&block, &o).unwrap();
        for (ci, (c, t)) in r.cameras.iter().zip(&truth).enumerate() {
            let (ls, bs) = (c.lever_arm_sigma_m.unwrap(), c.boresight_sigma_arcsec.unwrap());
            let db = opk_diff_arcsec(c.boresight_deg, t.boresight_deg);
            for a in 0..3 {
                z2[ci][a] += ((c.lever_arm_m[a] - t.lever_arm_m[a]) / ls[a]).powi(2);
                z2[ci][3 + a] += (db[a] / bs[a]).powi(2);
            }
        }
    }
    for (ci, t) in truth.iter().enumerate() {
        let per: Vec<String> = z2[ci].iter().map(|s| format!("{:.2}", (s / seeds as f64).sqrt())).collect();
        let pooled = (z2[ci].iter().sum::<f64>() / (6 * seeds) as f64).sqrt();
        eprintln!(
            "rig_oblique5 {}: RMS of error/σ {pooled:.3} (lever x y z, boresight ω φ κ: {})",
            t.name,
            per.join(" ")
        );
        assert!((0.8..=1.25).contains(&pooled), "{}: RMS of error/σ {pooled:.3}", t.name);
    }
}

/// The GNSS error models on simulated blocks that have the errors, and on one that has none.
mod gnss_models {
    use super::*;
    use isopipe::adjust::model::GnssShift;

    fn within_3_sigma(what: &str, est: f64, sigma: f64, truth: f64) {
        let z = (est - truth) / sigma;
        eprintln!("  {what}: {est:+.5} (truth {truth:+.5}), {z:+.2}σ (σ {sigma:.5})");
        assert!(z.abs() < 3.0, "{what}: {est} vs truth {truth}, σ {sigma} ({z:+.2}σ)");
    }

    /// A shift and a drift per strip, estimated per strip (lever arm held): every strip's
    /// six values within 3σ of the truth for both methods, the methods equal to 0.1 mm, and
    /// the check points better with the model than without it.
    #[test]
    fn strip_shifts_and_drifts_are_recovered_and_improve_the_check_points() {
        let spec = BlockSpec::preset("gnss_strip_errors").unwrap();
        let (block, sim) = block_of(&spec);
        assert_eq!(block.strips.len(), 6, "one strip per flight line, found from the time gaps");
        let truth = spec.gnss_errors.clone().unwrap();
        let mut shifts = Vec::new();
        for m in [Method::Method1, Method::Method2] {
            let r = run_iso(&block, &options(&spec, m)).unwrap();
            assert_eq!(r.gnss_shifts.len(), 6);
            for (k, g) in r.gnss_shifts.iter().enumerate() {
                let d = g.drift_m_per_s.unwrap();
                let ds = g.drift_sigma_m_per_s.unwrap();
                for a in 0..3 {
                    within_3_sigma(
                        &format!("{m:?} strip {} shift {a}", g.strip),
                        g.shift_m[a],
                        g.shift_sigma_m[a],
                        truth.strip_shift_m[k][a],
                    );
                    within_3_sigma(
                        &format!("{m:?} strip {} drift {a}", g.strip),
                        d[a],
                        ds[a],
                        truth.strip_drift_m_per_s[k][a],
                    );
                }
            }
            assert_within_3_sigma_boresight(&r, &spec);
            shifts.push(r.gnss_shifts.clone());
            let with = check_rmse(&r, &sim);
            let mut off = options(&spec, m);
            off.model.gnss_shift = GnssShift::None;
            let without = check_rmse(&run_iso(&block, &off).unwrap(), &sim);
            eprintln!("{m:?} check-point RMSE X/Y/Z: model on {with:.3?} m, off {without:.3?} m");
            let norm = |v: [f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
            assert!(norm(with) < 0.8 * norm(without), "on {with:?} vs off {without:?}");
        }
        for (a, b) in shifts[0].iter().zip(&shifts[1]) {
            for k in 0..3 {
                assert!((a.shift_m[k] - b.shift_m[k]).abs() < 1e-4, "Method 1 ≠ Method 2: {a:?} {b:?}");
            }
        }
    }

    /// A 17 ms event delay and a flight-wide shift on a block flown at two speeds: both within
    /// 3σ of the truth.
    #[test]
    fn the_event_delay_and_a_flight_shift_are_recovered() {
        let spec = BlockSpec::preset("gnss_event_delay").unwrap();
        let (block, _) = block_of(&spec);
        assert!(block.images.iter().all(|im| im.velocity_mps.is_some()));
        let truth = spec.gnss_errors.clone().unwrap();
        for m in [Method::Method1, Method::Method2] {
            let r = run_iso(&block, &options(&spec, m)).unwrap();
            let dt = r.event_time_offset.unwrap();
            within_3_sigma(&format!("{m:?} event offset (s)"), dt.value_s, dt.sigma_s, truth.event_delay_s);
            assert!(dt.sigma_s < 0.005, "Δt σ {} s", dt.sigma_s);
            let g = &r.gnss_shifts[0];
            assert_eq!(g.strip, "flight");
            for a in 0..3 {
                within_3_sigma(
                    &format!("{m:?} flight shift {a}"),
                    g.shift_m[a],
                    g.shift_sigma_m[a],
                    truth.flight_shift_m[a],
                );
            }
        }
    }

    /// The same flights without any GNSS error or delay, the models on: every estimate within
    /// 3σ of zero (no false detection).
    #[test]
    fn a_block_without_gnss_errors_shows_none() {
        for preset in ["gnss_strip_errors", "gnss_event_delay"] {
            let mut spec = BlockSpec::preset(preset).unwrap();
            spec.gnss_errors = None;
            spec.pos_time = true;
            spec.seed = 7;
            let (block, _) = block_of(&spec);
            let r = run_iso(&block, &options(&spec, Method::Method2)).unwrap();
            for g in &r.gnss_shifts {
                for a in 0..3 {
                    within_3_sigma(&format!("{preset} {} shift {a}", g.strip), g.shift_m[a], g.shift_sigma_m[a], 0.0);
                    if let (Some(d), Some(s)) = (g.drift_m_per_s, g.drift_sigma_m_per_s) {
                        within_3_sigma(&format!("{preset} {} drift {a}", g.strip), d[a], s[a], 0.0);
                    }
                }
            }
            if let Some(dt) = r.event_time_offset {
                within_3_sigma(&format!("{preset} event offset"), dt.value_s, dt.sigma_s, 0.0);
            }
        }
    }

    /// A per-strip shift and the event offset at constant speed per strip are the same
    /// unknown: the adjustment says so before iterating.
    #[test]
    fn a_strip_shift_with_the_event_offset_is_named_not_determined() {
        let spec = BlockSpec::preset("gnss_event_delay").unwrap();
        let (block, _) = block_of(&spec);
        let mut o = options(&spec, Method::Method2);
        o.model.gnss_shift = GnssShift::Strip;
        let e = run_iso(&block, &o).unwrap_err().to_string();
        assert!(e.contains("not determined") && (e.contains("event time offset") || e.contains("GNSS shift")), "{e}");
    }

    fn assert_within_3_sigma_boresight(r: &IsoResult, spec: &BlockSpec) {
        let bs = r.boresight_sigma_arcsec.unwrap();
        let d = opk_diff_arcsec(r.boresight_deg, spec.boresight_deg);
        for a in 0..3 {
            assert!(d[a].abs() < 3.0 * bs[a], "boresight[{a}] off by {}\", σ {}", d[a], bs[a]);
        }
    }
}

/// Above the dense size the selected inverse makes the statistics those of the dense
/// covariance: on a block with 5 % blunders the same observations are rejected in the same
/// rounds, the groups' redundancies (Σ = dof), the MDBs and the external reliability of POS
/// and image observations agree, and every image and point gets its σ.
#[test]
fn selected_inverse_gives_the_dense_statistics_above_the_dense_size() {
    let mut spec = BlockSpec::preset("small").unwrap();
    spec.blunder_fraction = 0.05;
    let (block, _) = block_of(&spec);
    let o = options(&spec, Method::Method1);
    let dense = run_iso(&block, &o).unwrap();
    let mut os = o.clone();
    os.dense_covariance_max_dim = 10;
    let sparse = run_iso(&block, &os).unwrap();
    assert!(dense.selected_inverse_ms.is_none());
    let ms = sparse.selected_inverse_ms.expect("selected inversion ran");
    eprintln!("selected inversion {ms:.2} ms of {:.1} ms", sparse.solve_ms);
    assert!(!dense.rejected.is_empty());
    let key = |r: &IsoResult| {
        r.rejected.iter().map(|x| format!("{} {} {} {:?}", x.image, x.point, x.round, x.test)).collect::<Vec<_>>()
    };
    assert_eq!(key(&dense), key(&sparse));
    let close = |a: f64, b: f64, tol: f64| (a - b).abs() <= tol * a.abs().max(1.0);
    for (g, h) in dense.groups.iter().zip(&sparse.groups) {
        assert_eq!(g.group, h.group);
        let (a, b) = (g.redundancy.unwrap(), h.redundancy.expect("exact group redundancy above the dense size"));
        assert!(close(a, b, 1e-9), "{}: {a} vs {b}", g.group);
    }
    let total: f64 = sparse.groups.iter().filter_map(|g| g.redundancy).sum();
    assert!((total - sparse.dof as f64).abs() <= 1e-6 * sparse.dof as f64, "Σ r {total} vs dof {}", sparse.dof);
    let (rd, rs) = (dense.reliability.as_ref().unwrap(), sparse.reliability.as_ref().expect("reliability"));
    for (g, h) in rd.groups.iter().zip(&rs.groups) {
        assert!(close(g.mdb_median, h.mdb_median, 1e-7) && close(g.mdb_max, h.mdb_max, 1e-7), "{g:?} vs {h:?}");
        assert_eq!(g.poorly_controlled, h.poorly_controlled);
    }
    assert_eq!(rd.image_mounting_effect.len(), 6);
    for (e, f) in rd
        .mounting_effect
        .iter()
        .zip(&rs.mounting_effect)
        .chain(rd.image_mounting_effect.iter().zip(&rs.image_mounting_effect))
    {
        assert_eq!((&e.parameter, &e.observation), (&f.parameter, &f.observation));
        assert!(close(e.shift, f.shift, 1e-7) && e.shift != 0.0, "{e:?} vs {f:?}");
    }
    for (a, b) in dense.images.iter().zip(&sparse.images) {
        let (sa, sb) = (a.sigma_attitude_arcsec.unwrap(), b.sigma_attitude_arcsec.expect("image σ"));
        let (pa, pb) = (a.sigma_position_m.unwrap(), b.sigma_position_m.unwrap());
        for k in 0..3 {
            assert!(close(sa[k], sb[k], 1e-8) && close(pa[k], pb[k], 1e-8), "{}", a.image);
        }
    }
    assert!(sparse.points.iter().all(|p| p.sigma_m.is_some()), "every point's σ");
    for (a, b) in dense.points.iter().zip(&sparse.points) {
        for k in 0..3 {
            assert!(close(a.sigma_m.unwrap()[k], b.sigma_m.unwrap()[k], 1e-8), "{}", a.point);
        }
    }
}

/// An image observation's error of MDB size, put into the observation that the reliability
/// says moves the boresight κ most, moves it by the predicted amount (re-adjusted with a bias
/// of one σ and scaled: the adjustment is linear in it).
#[test]
fn an_undetected_image_error_of_mdb_size_shifts_the_mounting_as_predicted() {
    let spec = BlockSpec::preset("small").unwrap();
    let (block, _) = block_of(&spec);
    let mut o = options(&spec, Method::Method1);
    o.snooping_critical = None;
    o.huber_sigma = None;
    let r = run_iso(&block, &o).unwrap();
    let rel = r.reliability.as_ref().unwrap();
    let img_group = rel.groups.iter().find(|g| g.group == "image").unwrap();
    for (m, name) in [(2, "boresight Δκ"), (0, "boresight Δω")] {
        let eff = rel.image_mounting_effect.iter().find(|e| e.parameter == name).unwrap();
        let parts: Vec<&str> = eff.observation.split(' ').collect();
        assert_eq!(parts.len(), 4, "{}", eff.observation);
        let (img, pt) = (parts[0], parts[2]);
        let i = block.images.iter().position(|im| im.name == img).unwrap();
        let p = block.points.iter().position(|q| q.name == pt).unwrap();
        let k = block.observations.iter().position(|ob| ob.image == i && ob.point == p).unwrap();
        let sigma = block.observations[k].sigma_px;
        assert!(eff.mdb >= isopipe::adjust::iso::RELIABILITY_DELTA0 * sigma && eff.mdb <= img_group.mdb_max);
        let mut blk = block.clone();
        // x is the column, y the row (a pinhole camera: one pixel is one pixel of residual).
        match parts[3] {
            "x" => blk.observations[k].col_px += sigma,
            "y" => blk.observations[k].row_px += sigma,
            other => panic!("coordinate {other}"),
        }
        let rb = run_iso(&blk, &o).unwrap();
        let measured = (rb.boresight_deg[m] - r.boresight_deg[m]) * 3600.0 / sigma * eff.mdb;
        eprintln!(
            "{name}: predicted {:.4}″ ({:.2} σ) from {} (MDB {:.3} px); re-adjusted {measured:.4}″",
            eff.shift, eff.shift_over_sigma, eff.observation, eff.mdb
        );
        assert!((measured.abs() - eff.shift.abs()).abs() < 0.02 * eff.shift.abs(), "{measured} vs {}", eff.shift);
    }
}

/// The cost of the selected inversion against the rest of the adjustment on a large block
/// (`ISOPIPE_LARGE_LINES` E-W lines of 20 exposures, 185 m apart, alternating, and two cross
/// lines; default 12): prints the figures, and checks Σ r = dof there. Run with
/// `cargo test --release --no-default-features --test suite -- --ignored selected_inversion_cost --nocapture`.
#[test]
#[ignore]
fn selected_inversion_cost_on_a_large_block() {
    use isopipe::simulate::LineSpec;
    let lines: usize = std::env::var("ISOPIPE_LARGE_LINES").ok().and_then(|v| v.parse().ok()).unwrap_or(12);
    let mut spec = BlockSpec::preset("habib2010").unwrap();
    let length = 19.0 * 198.0;
    spec.lines = (0..lines)
        .map(|l| {
            let y = l as f64 * 185.0;
            let east = l % 2 == 0;
            LineSpec {
                start_m: if east { [0.0, y] } else { [length, y] },
                end_m: if east { [length, y] } else { [0.0, y] },
                height_m: 550.0,
                spacing_m: Some(198.0),
                speed_mps: None,
            }
        })
        .collect();
    let ymax = (lines - 1) as f64 * 185.0;
    for (x, north) in [(0.25 * length, true), (0.75 * length, false)] {
        let (a, b) = ([x, -200.0], [x, ymax + 200.0]);
        spec.lines.push(LineSpec {
            start_m: if north { a } else { b },
            end_m: if north { b } else { a },
            height_m: 1200.0,
            spacing_m: None,
            speed_mps: None,
        });
    }
    spec.control[0].at_m = [0.5 * length, 0.5 * ymax];
    let t = std::time::Instant::now();
    let (block, _) = block_of(&spec);
    let t_sim = t.elapsed().as_secs_f64();
    let mut o = options(&spec, Method::Method1);
    o.snooping_critical = None;
    o.huber_sigma = None;
    o.dense_covariance_max_dim = 0;
    let r = run_iso(&block, &o).unwrap();
    let sel = r.selected_inverse_ms.expect("selected inversion");
    let reduced = 6 * r.images.len() + 6;
    eprintln!(
        "{} images, {} points, {} observations, reduced dimension {reduced}: run_iso {:.0} ms ({} iterations, {:.0} ms each), of which selected inversion {sel:.0} ms ({:.1} %); simulation {t_sim:.1} s",
        r.images.len(),
        r.points.len(),
        r.observations,
        r.solve_ms,
        r.iterations,
        r.ms_per_iteration,
        100.0 * sel / r.solve_ms
    );
    let total: f64 = r.groups.iter().filter_map(|g| g.redundancy).sum();
    assert!((total - r.dof as f64).abs() <= 1e-6 * r.dof as f64, "Σ r {total} vs dof {}", r.dof);
}

/// `--plan` on rigs: per camera σ and the relative orientations for the oblique rig, every
/// parameter determined; for the multispectral rig (one vertical control point, IOP planned
/// free), the lever arms' z named per band.
#[test]
fn the_planner_judges_each_camera_of_a_rig() {
    let p = plan(&BlockSpec::preset("rig_oblique5").unwrap()).unwrap();
    assert_eq!(p.cameras.len(), 5);
    assert_eq!(p.relative_orientation.len(), 4);
    assert!(p.not_determined.is_empty(), "{:?}", p.not_determined);
    assert!(p.text().contains("camera forward    relative to nadir"), "{}", p.text());
    let m = plan(&BlockSpec::preset("rig_multispectral").unwrap()).unwrap();
    assert!(m.not_determined.iter().any(|s| s.contains("lever arm z (nir)")), "{:?}", m.not_determined);
}

/// The report's layout of the oblique rig from the POS: each frame through its own camera and
/// that camera's nominal mounting, so the obliques' footprints lie about a flying height
/// (tan 45°) away from the exposure, the nadir camera's around it.
#[test]
fn the_layout_of_an_oblique_rig_puts_each_footprint_under_its_own_camera() {
    let spec = BlockSpec::preset("rig_oblique5").unwrap();
    let (block, _) = block_of(&spec);
    let nominal: Vec<([f64; 3], [f64; 3])> =
        spec.cameras().iter().map(|c| (c.nominal_lever_arm_m, c.nominal_boresight_deg)).collect();
    let layout = isopipe::quality::layout(&block, &nominal, None);
    assert_eq!(layout.footprints.len(), block.images.len());
    for (f, im) in layout.footprints.iter().zip(&block.images) {
        assert!(f.polygon_m.len() >= 4, "{}: no footprint", f.image);
        let n = f.polygon_m.len() as f64;
        let c = [0, 1].map(|a| f.polygon_m.iter().map(|p| p[a]).sum::<f64>() / n);
        let h = im.pos_m[2] - layout.plane_height_m;
        let off = (c[0] - im.pos_m[0]).hypot(c[1] - im.pos_m[1]);
        if im.camera == 0 {
            assert!(off < 0.2 * h, "{} (nadir): footprint {off:.0} m off, height {h:.0} m", f.image);
        } else {
            assert!(off > 0.7 * h && off < 1.6 * h, "{} (oblique): footprint {off:.0} m off, height {h:.0} m", f.image);
        }
    }
}
