use isopipe::adjust::iso::run_iso;
use isopipe::adjust::model::Method;
use isopipe::config::Config;
use isopipe::simulate::{simulate, BlockSpec};
use isopipe::stages::{assemble, ingest, iso};

fn main() -> anyhow::Result<()> {
    let name = std::env::args().nth(1).unwrap_or("habib2010".into());
    let spec = BlockSpec::preset(&name).unwrap();
    let sim = simulate(&spec);
    let d = tempfile::tempdir()?;
    sim.write(d.path())?;
    let cfg = Config::load(&d.path().join("pipeline.toml"))?;
    let inputs = ingest::read_inputs(&cfg)?;
    let (block, rep) = assemble(&cfg, &inputs, &[])?;
    println!(
        "images {} points {} obs {} warnings {:?}",
        block.images.len(),
        block.points.len(),
        block.observations.len(),
        rep.warnings
    );
    for m in [Method::Method1, Method::Method2] {
        let mut o =
            iso::iso_options(&cfg.config, (cfg.config.mounting.lever_arm_m, cfg.config.mounting.boresight_deg), m);
        o.verbose = std::env::var("V").is_ok();
        let t = std::time::Instant::now();
        let r = run_iso(&block, &o)?;
        println!("{:?}: {:.2}s iters {} s0 {:.4} s0mm {:.5} la {:?} ± {:?} bs {:?} ± {:?} mac {:?} term {} rejected {} warnings {:?}", m, t.elapsed().as_secs_f64(), r.iterations, r.sigma0, r.sigma0_mm, r.lever_arm_m, r.lever_arm_sigma_m, r.boresight_deg, r.boresight_sigma_arcsec, r.mean_abs_correlation, r.termination, r.rejected.len(), r.warnings);
        println!(
            "  groups {:?}",
            r.groups.iter().map(|g| (&g.group, g.count, &g.rms, g.redundancy)).collect::<Vec<_>>()
        );
        println!("  top corr {:?}", r.largest_correlations.iter().take(3).collect::<Vec<_>>());
    }
    Ok(())
}
