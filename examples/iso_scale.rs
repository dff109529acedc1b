//! Time per LM iteration of ISO (Method 2) on simulated blocks of growing size, e.g.
//!   cargo run --release --example iso_scale -- habib2010 scale1000 scale5000 scale10000
//! Environment: THREADS (default 1), LINEAR_SOLVER = direct | iterative_schur (default direct),
//! FORCING = tightening | constant (the iterative solver's forcing rule; default tightening),
//! ORDERING = amd | nested_dissection (the direct solver's; default amd); FILL=1 first prints
//! for both orderings the nonzeros of the reduced system's Cholesky factor, the symbolic
//! analysis' time and one numeric factorisation's time.
//! Per preset it prints the sizes, LM iterations, mean time per iteration and per phase, the
//! time to convergence (the sum of the iterations), the mounting's error in units of its σ
//! ((estimate − truth)/σ) and the process's peak resident memory so far (VmHWM). CG_MATRIX =
//! f32 | f64 (the iterative solver's copy of S; default f32). AB=fold (or AB=1) instead solves
//! each block REPEAT times (default 6), with Method 2's mounting folded into the exposures'
//! rows and not, in the order on, off, off, on, on, off, ..., and prints each solve; AB=cg_f32
//! likewise with the CG's products from the f32 copy of S and from S itself, AB=ground_order with
//! the points in ground order and in the problem's; outside AB, GROUND_ORDER=1 solves in ground
//! order. ASSEMBLY=n instead
//! assembles the reduced system (undamped, at the DG start) and evaluates the cost n times, and
//! prints the best and median time of each: the evaluation and Schur phases alone, short enough
//! to run under callgrind. PAUSE_S=s first prints a line to stderr and sleeps s seconds once the
//! block is simulated (time to switch on an instrumentation started with `--instr-atstart=no`).
//! SELECTED_INVERSE=1 computes the selected inverse after the solve, as the pipeline does by
//! default (off here: the check and control points' covariances by forward solves).
use isopipe::adjust::iso::run_iso;
use isopipe::adjust::lsq::{CgMatrix, Forcing, LinearSolver, Ordering};
use isopipe::adjust::model::Method;
use isopipe::simulate::{simulate, BlockSpec};

fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// The ISO problem of `block` and its parameters at the DG start (points intersected from the
/// POS through the nominal mounting).
fn dg_start<'b>(
    block: &'b isopipe::block::Block,
    o: &isopipe::adjust::iso::IsoOptions,
) -> (isopipe::adjust::model::IsoProblem<'b>, isopipe::adjust::lsq::Params) {
    let m = o.model.mount(0);
    let poses = isopipe::dg::poses_from_pos(block, &[(m.lever_arm_m, m.boresight_rad)]);
    let start: Vec<isopipe::geometry::Vec3> = isopipe::dg::intersect_all(block, &block.cameras, &poses)
        .iter()
        .map(|p| p.as_ref().map(|p| isopipe::geometry::Vec3::from(p.position_m)).unwrap_or_default())
        .collect();
    let prob = isopipe::adjust::model::IsoProblem::new(block, o.model.clone());
    let x = prob.initial_params(&start);
    (prob, x)
}

/// Fill and factorisation time of the reduced system at the DG start, per ordering.
fn fill(name: &str, block: &isopipe::block::Block, o: &isopipe::adjust::iso::IsoOptions) -> anyhow::Result<()> {
    use isopipe::adjust::lsq::Solver;
    let (prob, x) = dg_start(block, o);
    for ordering in [Ordering::Amd, Ordering::NestedDissection] {
        let t = std::time::Instant::now();
        let mut solver = Solver::with_ordering(&prob, ordering)?;
        let setup_ms = t.elapsed().as_secs_f64() * 1e3;
        let (values, _) = solver.normal_values(&x)?;
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let t = std::time::Instant::now();
            solver.factorize_shifted(&values, 1e-9)?;
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
        }
        println!(
            "{name}: ordering={ordering:?} reduced_dim={} nnz_S={} nnz_L={} setup_ms={setup_ms:.0} factor_ms={best:.1} (best of 3)",
            solver.reduced_dim(),
            solver.nnz(),
            solver.factor_nnz()
        );
    }
    Ok(())
}

/// The reduced system's assembly (undamped, at the DG start) and the cost, `n` times each;
/// prints the best and the median time of each.
/// With PAUSE_S=s, prints a line to stderr and sleeps s seconds: for a cache simulation at 10k
/// without simulating the block under it, run valgrind with `--instr-atstart=no` and switch it
/// on (`callgrind_control -i on`) when the line shows.
fn pause(name: &str) {
    if let Some(s) = std::env::var("PAUSE_S").ok().and_then(|s| s.parse::<f64>().ok()) {
        eprintln!("{name}: block ready, pausing {s} s");
        std::thread::sleep(std::time::Duration::from_secs_f64(s));
    }
}

fn assembly_only(
    name: &str,
    block: &isopipe::block::Block,
    o: &isopipe::adjust::iso::IsoOptions,
    n: usize,
) -> anyhow::Result<()> {
    use isopipe::adjust::lsq::Solver;
    let (prob, x) = dg_start(block, o);
    let mut solver = Solver::new(&prob)?;
    pause(name);
    let (mut assembly_ms, mut cost_ms) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let t = std::time::Instant::now();
        solver.normal_values(&x)?;
        assembly_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let t = std::time::Instant::now();
        solver.cost(&x, None);
        cost_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let best_median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        (v[0], v[v.len() / 2])
    };
    let (a, c) = (best_median(&mut assembly_ms), best_median(&mut cost_ms));
    println!(
        "{name}: assembly n={n} assembly_ms best={:.1} median={:.1} cost_ms best={:.1} median={:.1}",
        a.0, a.1, c.0, c.1
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let threads: usize = std::env::var("THREADS").ok().and_then(|t| t.parse().ok()).unwrap_or(1);
    let linear_solver = match std::env::var("LINEAR_SOLVER").as_deref() {
        Ok("iterative_schur") => LinearSolver::IterativeSchur,
        Ok("direct") | Err(_) => LinearSolver::Direct,
        Ok(o) => anyhow::bail!("LINEAR_SOLVER={o}: expected direct or iterative_schur"),
    };
    let forcing = match std::env::var("FORCING").as_deref() {
        Ok("constant") => Forcing::Constant,
        Ok("tightening") | Err(_) => Forcing::Tightening,
        Ok(o) => anyhow::bail!("FORCING={o}: expected tightening or constant"),
    };
    let cg_matrix = match std::env::var("CG_MATRIX").as_deref() {
        Ok("f32") | Err(_) => CgMatrix::F32,
        Ok("f64") => CgMatrix::F64,
        Ok(o) => anyhow::bail!("CG_MATRIX={o}: expected f32 or f64"),
    };
    let ab = match std::env::var("AB").as_deref() {
        Ok("1") | Ok("fold") => Some("fold"),
        Ok("cg_f32") => Some("cg_f32"),
        Ok("ground_order") => Some("ground_order"),
        Err(_) => None,
        Ok(o) => anyhow::bail!("AB={o}: expected fold, cg_f32 or ground_order"),
    };
    let assembly = match std::env::var("ASSEMBLY") {
        Err(_) => None,
        Ok(v) => match v.parse::<usize>() {
            Ok(n) if n > 0 => Some(n),
            _ => anyhow::bail!("ASSEMBLY={v}: expected a count of at least 1"),
        },
    };
    let ordering = match std::env::var("ORDERING").as_deref() {
        Ok("nested_dissection") => Ordering::NestedDissection,
        Ok("amd") | Err(_) => Ordering::Amd,
        Ok(o) => anyhow::bail!("ORDERING={o}: expected amd or nested_dissection"),
    };
    if std::env::var("GROUND_ORDER").as_deref() == Ok("1") {
        isopipe::adjust::lsq::set_ground_order(true);
    }
    rayon::ThreadPoolBuilder::new().num_threads(threads).build_global()?;
    isopipe::sparse::set_threads(threads);
    for name in std::env::args().skip(1) {
        let spec = BlockSpec::preset(&name).ok_or_else(|| anyhow::anyhow!("unknown preset {name}"))?;
        let t_sim = std::time::Instant::now();
        let sim = simulate(&spec);
        let block = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec)?;
        let sim_s = t_sim.elapsed().as_secs_f64();
        let mut o = isopipe::simulate::iso_options(&spec, Method::Method2);
        if std::env::var("FILL").as_deref() == Ok("1") {
            fill(&name, &block, &o)?;
        }
        o.huber_sigma = None;
        o.snooping_critical = None;
        o.dense_covariance_max_dim = 0;
        // The selected inverse (the pipeline's default) only with SELECTED_INVERSE=1: off, the
        // check and control points' covariances come from forward solves.
        o.selected_inverse = std::env::var("SELECTED_INVERSE").as_deref() == Ok("1");
        o.linear_solver = linear_solver;
        o.forcing = forcing;
        o.cg_matrix = cg_matrix;
        o.ordering = ordering;
        if let Some(n) = assembly {
            assembly_only(&name, &block, &o, n)?;
            continue;
        }
        if let Some(what) = ab {
            // The same block solved REPEAT times (default 6) in this process, with the option
            // on and off in turn: one memory layout and machine state for both.
            let repeat: usize = std::env::var("REPEAT").ok().and_then(|v| v.parse().ok()).unwrap_or(6);
            for i in 0..repeat {
                let on = (i % 2 == 0) == (i % 4 < 2);
                match what {
                    "fold" => isopipe::adjust::model::set_fold_enabled(on),
                    "ground_order" => isopipe::adjust::lsq::set_ground_order(on),
                    _ => o.cg_matrix = if on { CgMatrix::F32 } else { CgMatrix::F64 },
                }
                let r = run_iso(&block, &o)?;
                println!(
                    "{name}: ab run={i} {what}={on} iterations={} ms_per_iteration={:.2} lever_arm_m=[{:.6}, {:.6}, {:.6}] phases: {}",
                    r.iterations,
                    r.ms_per_iteration,
                    r.lever_arm_m[0],
                    r.lever_arm_m[1],
                    r.lever_arm_m[2],
                    r.solver_phases
                );
            }
            isopipe::adjust::model::set_fold_enabled(true);
            isopipe::adjust::lsq::set_ground_order(false);
            continue;
        }
        pause(&name);
        let t = std::time::Instant::now();
        let r = run_iso(&block, &o)?;
        // (estimate − truth)/σ of the lever arm and the boresight.
        let la: Vec<String> = (0..3)
            .map(|a| {
                let s = r.lever_arm_sigma_m.map(|s| s[a]).unwrap_or(f64::NAN);
                format!("{:+.2}", (r.lever_arm_m[a] - spec.lever_arm_m[a]) / s)
            })
            .collect();
        let bs: Vec<String> = (0..3)
            .map(|a| {
                let d = (r.boresight_deg[a] - spec.boresight_deg[a] + 180.0).rem_euclid(360.0) - 180.0;
                let s = r.boresight_sigma_arcsec.map(|s| s[a]).unwrap_or(f64::NAN);
                format!("{:+.2}", d * 3600.0 / s)
            })
            .collect();
        println!(
            "{name}: images={} points={} observations={} solver={linear_solver:?} ordering={ordering:?} threads={threads} iterations={} ms_per_iteration={:.2} to_convergence_s={:.2} total_s={:.2} simulate_s={sim_s:.1} peak_rss_mib={:.0} lever_arm_err_sigma=[{}] boresight_err_sigma=[{}] termination=\"{}\"",
            block.images.len(),
            block.points.len(),
            block.observations.len(),
            r.iterations,
            r.ms_per_iteration,
            r.ms_per_iteration * r.iterations as f64 / 1e3,
            t.elapsed().as_secs_f64(),
            peak_rss_mib().unwrap_or(f64::NAN),
            la.join(", "),
            bs.join(", "),
            r.termination
        );
        println!("{name}: phases (ms per iteration) {}", r.solver_phases);
    }
    Ok(())
}
