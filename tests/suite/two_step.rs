//! Two-step mounting calibration against the single-step methods (paper section 3), on the
//! habib2010 flight over a control field.

use isopipe::adjust::iso::{run_iso, IsoOptions};
use isopipe::adjust::model::Method;
use isopipe::adjust::two_step::{run_two_step, strip_ends};
use isopipe::simulate::{simulate, BlockSpec};

fn options(spec: &BlockSpec, method: Method) -> IsoOptions {
    isopipe::simulate::iso_options(spec, method)
}

#[test]
fn two_step_on_a_control_field_and_its_weakness_with_a_wrong_principal_distance() {
    let spec = BlockSpec::preset("habib2010_control").unwrap();
    let sim = simulate(&spec);
    let mut block = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec).unwrap();
    // Strip ends: 6 strips → 12 images (the first and last exposure of each line).
    let all: Vec<usize> = (0..block.images.len()).collect();
    let ends = strip_ends(&block, &all);
    assert_eq!(ends.len(), 12, "{ends:?}");
    let (two, details) = run_two_step(&block, &options(&spec, Method::Method1), true).unwrap();
    assert_eq!(details.left_out.len(), 12);
    assert_eq!(details.per_image.iter().filter(|p| p.used).count(), 20);
    for a in 0..3 {
        let s = two.lever_arm_sigma_m.unwrap()[a];
        assert!(
            (two.lever_arm_m[a] - spec.lever_arm_m[a]).abs() < 4.0 * s,
            "two-step lever arm[{a}] {} ± {s}",
            two.lever_arm_m[a]
        );
        // The AT's datum error (5 control points ±5 cm over 1 km ≈ 10") is common to all images:
        // the per-image estimates share it, so their spread alone understates the error. The
        // reported σ now add it from the AT's EOP covariance (checked over 40 seeds below);
        // here the error is bounded.
        let db = ((two.boresight_deg[a] - spec.boresight_deg[a]) * 3600.0).abs();
        assert!(db < 30.0, "two-step boresight[{a}] off by {db}\"");
    }
    // With a wrong principal distance (60.15 mm instead of 60), the AT absorbs the error in the
    // EOP heights and the two-step lever arm z takes it; single-step ISO refining c does not.
    block.cameras[0].focal_mm = 60.15;
    let (two_bad, _) = run_two_step(&block, &options(&spec, Method::Method1), true).unwrap();
    let mut o = options(&spec, Method::Method2);
    o.model.mounts[0].estimate_iop = [true, true, true, false, false, false, false, false];
    let single = run_iso(&block, &o).unwrap();
    let err_two = (two_bad.lever_arm_m[2] - spec.lever_arm_m[2]).abs();
    let err_single = (single.lever_arm_m[2] - spec.lever_arm_m[2]).abs();
    assert!(err_two > 0.5, "two-step absorbs the c error into ΔZ: off by {err_two} m");
    assert!(err_single < 3.0 * single.lever_arm_sigma_m.unwrap()[2], "single-step with IOP: off by {err_single} m");
    assert!((single.iop[0].1 - 60.0).abs() < 3.0 * single.iop[0].2.unwrap());
}

#[test]
fn two_step_without_control_says_what_to_add() {
    let spec = BlockSpec::preset("habib2010").unwrap();
    let sim = simulate(&spec);
    let block = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec).unwrap();
    let e = run_two_step(&block, &options(&spec, Method::Method1), true).unwrap_err().to_string();
    assert!(e.contains("not determined") && e.contains("full control points"), "{e}");
}

/// The two-step σ hold the AT's datum error: over 40 seeds of the control-field flight the
/// spread of the two-step estimates matches the reported σ (the spread of the per-image
/// estimates / √n alone, what was reported before, is far below it for the boresight).
#[test]
fn two_step_sigma_includes_the_datum_error_monte_carlo() {
    let base = BlockSpec::preset("habib2010_control").unwrap();
    let mut est = Vec::new();
    let mut sig = Vec::new();
    let mut spread_only = Vec::new();
    for seed in 0..40 {
        let mut spec = base.clone();
        spec.seed = 500 + seed;
        let sim = simulate(&spec);
        let block = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec).unwrap();
        let mut o = options(&spec, Method::Method1);
        o.snooping_critical = None;
        o.huber_sigma = None;
        let (r, d) = run_two_step(&block, &o, true).unwrap();
        let (l, ls) = (r.lever_arm_m, r.lever_arm_sigma_m.unwrap());
        let (b, bs) = (r.boresight_deg, r.boresight_sigma_arcsec.unwrap());
        est.push([l[0], l[1], l[2], b[0] * 3600.0, b[1] * 3600.0, b[2] * 3600.0]);
        sig.push([ls[0], ls[1], ls[2], bs[0], bs[1], bs[2]]);
        let n = d.per_image.iter().filter(|p| p.used).count() as f64;
        let (sl, sb) = (d.lever_arm_spread_m, d.boresight_spread_arcsec);
        spread_only.push([sl[0], sl[1], sl[2], sb[0], sb[1], sb[2]].map(|s| s / n.sqrt()));
        assert!(d.boresight_datum_sigma_arcsec.is_some());
    }
    let n = est.len() as f64;
    for k in 0..6 {
        let mean = est.iter().map(|e| e[k]).sum::<f64>() / n;
        let spread = (est.iter().map(|e| (e[k] - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        let rms = |v: &[[f64; 6]]| (v.iter().map(|s| s[k] * s[k]).sum::<f64>() / n).sqrt();
        let (reported, before) = (rms(&sig), rms(&spread_only));
        eprintln!(
            "two-step parameter {k}: spread / σ {:.2} (spread / σ of the spread alone {:.2})",
            spread / reported,
            spread / before
        );
        assert!((0.75..=1.33).contains(&(spread / reported)), "parameter {k}: spread {spread} vs σ {reported}");
    }
}
