//! Solves a BAL problem with the isopipe solver, following the contract of
//! `shared/peers/side_by_side.sh`: exactly `--iters` LM iterations, one `iter_ms=` line per
//! iteration, the solution written in BAL format.
//!
//!   cargo run --release --example bal -- --input F --output F --iters N --threads T

use std::path::PathBuf;

use clap::Parser;
use isopipe::adjust::bal::BalProblem;
use isopipe::adjust::lsq::{CgMatrix, Forcing, LinearSolver, PhaseTimes, Solver, SolverOptions};

#[derive(Parser)]
struct Args {
    #[arg(long)]
    input: PathBuf,
    #[arg(long)]
    output: Option<PathBuf>,
    #[arg(long, default_value_t = 50)]
    iters: usize,
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Stop at convergence instead of running exactly --iters iterations.
    #[arg(long)]
    converge: bool,
    /// `direct` (sparse Cholesky) or `iterative_schur` (PCG, block-Jacobi).
    #[arg(long, default_value = "direct")]
    linear_solver: String,
    /// The iterative solver's forcing rule: `tightening` or `constant` (Ceres' rule).
    #[arg(long, default_value = "tightening")]
    forcing: String,
    /// The iterative solver's copy of the reduced matrix: `f32` (the default) or `f64`.
    #[arg(long, default_value = "f32")]
    cg_matrix: String,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    rayon::ThreadPoolBuilder::new().num_threads(args.threads).build_global()?;
    isopipe::sparse::set_threads(args.threads);
    let t0 = std::time::Instant::now();
    let prob = BalProblem::read(&args.input)?;
    let mut x = prob.initial.clone();
    let mut solver = Solver::new(&prob)?;
    let setup_ms = t0.elapsed().as_secs_f64() * 1e3;
    let opts = SolverOptions {
        max_iterations: args.iters,
        fixed_iterations: !args.converge,
        function_tolerance: 1e-6,
        gradient_tolerance: 1e-10,
        parameter_tolerance: 1e-8,
        linear_solver: match args.linear_solver.as_str() {
            "direct" => LinearSolver::Direct,
            "iterative_schur" => LinearSolver::IterativeSchur,
            o => anyhow::bail!("--linear-solver {o}: expected direct or iterative_schur"),
        },
        forcing: match args.forcing.as_str() {
            "tightening" => Forcing::Tightening,
            "constant" => Forcing::Constant,
            o => anyhow::bail!("--forcing {o}: expected tightening or constant"),
        },
        cg_matrix: match args.cg_matrix.as_str() {
            "f32" => CgMatrix::F32,
            "f64" => CgMatrix::F64,
            o => anyhow::bail!("--cg-matrix {o}: expected f32 or f64"),
        },
        ..Default::default()
    };
    let summary = solver.solve(&mut x, &opts)?;
    for it in &summary.iterations {
        println!(
            "iter {:3} cost={:.6e} {} iter_ms={:.3} linear_solve_ms={:.3} {}",
            it.iteration,
            it.cost,
            if it.accepted { "accept" } else { "reject" },
            it.iter_ms,
            it.linear_solve_ms,
            it.phases()
        );
    }
    let n = summary.iterations.len();
    let solve_ms: f64 = summary.iterations.iter().map(|i| i.iter_ms).sum();
    println!(
        "mean per iteration: iter_ms={:.2} {} (iterations={n} solve_s={:.2})",
        solve_ms / n.max(1) as f64,
        PhaseTimes::mean(&summary.iterations),
        solve_ms / 1e3
    );
    println!(
        "cameras={} points={} observations={} reduced_dim={} nnz={} factor_nnz={} setup_ms={setup_ms:.1} initial_cost={:.6e} final_cost={:.6e} ({})",
        prob.num_cameras,
        prob.num_points,
        prob.observations.len(),
        solver.reduced_dim(),
        solver.nnz(),
        solver.factor_nnz(),
        summary.initial_cost,
        summary.final_cost,
        summary.termination
    );
    if let Some(out) = &args.output {
        prob.write(out, &x)?;
    }
    Ok(())
}
