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
        // the per-image estimates share it, so their spread understates the error (the EOP
        // correlations the two-step procedure ignores). Bound the error, not the ratio.
        let db = ((two.boresight_deg[a] - spec.boresight_deg[a]) * 3600.0).abs();
        assert!(db < 30.0, "two-step boresight[{a}] off by {db}\"");
    }
    // With a wrong principal distance (60.15 mm instead of 60), the AT absorbs the error in the
    // EOP heights and the two-step lever arm z takes it; single-step ISO refining c does not.
    block.camera.focal_mm = 60.15;
    let (two_bad, _) = run_two_step(&block, &options(&spec, Method::Method1), true).unwrap();
    let mut o = options(&spec, Method::Method2);
    o.model.estimate_iop = [true, true, true, false, false, false, false, false];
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
