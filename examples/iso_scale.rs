//! Time per LM iteration of ISO (Method 2) on simulated blocks of growing size, e.g.
//!   cargo run --release --example iso_scale -- habib2010 scale1000 scale5000
use isopipe::adjust::iso::run_iso;
use isopipe::adjust::model::Method;
use isopipe::simulate::{simulate, BlockSpec};

fn main() -> anyhow::Result<()> {
    let threads: usize = std::env::var("THREADS").ok().and_then(|t| t.parse().ok()).unwrap_or(1);
    rayon::ThreadPoolBuilder::new().num_threads(threads).build_global()?;
    isopipe::sparse::set_threads(threads);
    for name in std::env::args().skip(1) {
        let spec = BlockSpec::preset(&name).ok_or_else(|| anyhow::anyhow!("unknown preset {name}"))?;
        let sim = simulate(&spec);
        let block = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec)?;
        let mut o = isopipe::simulate::iso_options(&spec, Method::Method2);
        o.huber_sigma = None;
        o.snooping_critical = None;
        o.dense_covariance_max_dim = 0;
        let t = std::time::Instant::now();
        let r = run_iso(&block, &o)?;
        println!(
            "{name}: images={} points={} observations={} iterations={} ms_per_iteration={:.2} total_s={:.2} lever_arm={:?} threads={threads}",
            block.images.len(),
            block.points.len(),
            block.observations.len(),
            r.iterations,
            r.ms_per_iteration,
            t.elapsed().as_secs_f64(),
            r.lever_arm_m.map(|v| (v * 1000.0).round() / 1000.0)
        );
    }
    Ok(())
}
