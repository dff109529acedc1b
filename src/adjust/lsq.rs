//! Sparse nonlinear least squares with Schur elimination of the point blocks.
//!
//! A [`Problem`] declares parameter blocks (each either *eliminated* — a 3-vector ground
//! point — or *reduced* — image, mounting, IOP or BAL camera parameters) and residual blocks,
//! each touching at most one eliminated block. Residuals are whitened by the problem (divided
//! by their σ), so the solver minimises `½ Σ ρ(‖r_k‖²)` with `ρ` the identity or Huber.
//!
//! Each Levenberg–Marquardt iteration evaluates residuals and analytic Jacobians in parallel
//! (rayon, one task per point), forms the reduced camera system
//! `S = U + D_c − W (V + D_p)⁻¹ Wᵀ` point by point, factorises it with the sparse Cholesky of
//! [`crate::sparse`] (symbolic analysis once), and back-substitutes the point updates.

use std::collections::HashMap;
use std::time::Instant;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::pcg::{pcg_deflated, BlockJacobi, BlockMatvec, PcgError, PcgStop, SymMatvec};
use super::{kernels, simd};
use crate::sparse::{CholeskyFactor, FactorError, SparseCholesky};

/// Static structure of one residual block.
#[derive(Clone, Debug)]
pub struct ResidualBlock {
    /// Number of scalar residuals.
    pub dim: usize,
    /// Parameter blocks it depends on; at most one of them eliminated.
    pub params: Vec<usize>,
    /// Whether the robust loss (when enabled) applies to it.
    pub robust: bool,
}

/// A least-squares problem with analytic Jacobians.
pub trait Problem: Sync {
    /// Dimension of each parameter block.
    fn param_dims(&self) -> &[usize];
    /// Whether each parameter block is eliminated (must then have dimension 3).
    fn eliminated(&self) -> &[bool];
    fn residual_blocks(&self) -> &[ResidualBlock];
    /// Writes the whitened residuals of block `k` to `r` and, when asked, its Jacobian: a
    /// `dim × width` row-major matrix (`jac` holds exactly that many values), `width` the sum
    /// of its parameter blocks' dimensions, their columns side by side in the blocks' order.
    fn evaluate(&self, k: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>);
    /// [`Problem::evaluate`] without the Jacobian, for the cost of a step (a problem may
    /// inline its common residual here, so that the cost's wide copy compiles it wide).
    fn residual(&self, k: usize, x: &Params, r: &mut [f64]) {
        self.evaluate(k, x, r, None)
    }
    /// As [`Problem::evaluate`] with the Jacobian, for a residual with a point, where the
    /// columns of derived blocks ([`Problem::derived_links`]) may be written zero: the assembly
    /// reads the bases' columns alone. `jac` arrives holding stale values (the solver does not
    /// clear it per residual, a call to `memset` each), so every entry must be written. Called
    /// only where the problem has derived links.
    fn evaluate_without_derived(&self, k: usize, x: &Params, r: &mut [f64], jac: &mut [f64]) {
        jac.fill(0.0);
        self.evaluate(k, x, r, Some(jac))
    }
    /// Moves the values of (non-eliminated) block `b` by the step `delta`, in the coordinates
    /// the Jacobians are taken in: plain addition unless the block lives on a manifold (a
    /// rotation composed with `exp(δ)`).
    fn retract(&self, b: usize, values: &mut [f64], delta: &[f64]) {
        let _ = b;
        values.iter_mut().zip(delta).for_each(|(v, d)| *v += d);
    }
    /// Per parameter block, a ground position (x, y) where it lies, for
    /// [`Ordering::NestedDissection`] (images at their POS); empty or `None`: no position.
    fn block_positions(&self) -> Vec<Option<[f64; 2]>> {
        Vec::new()
    }
    /// Blocks whose Jacobian in a residual with a point is that residual's Jacobian on another
    /// of its blocks (the base) times a factor that depends on the parameters only: ISO
    /// Method 2's lever arm and boresight enter an image residual only through its frame's
    /// pose, so their columns are the exposure's columns times a per-frame matrix. The solver
    /// then forms the point-eliminated system on the bases alone and folds the derived rows in
    /// once per block pair (`S = Tᵀ S_base T`), instead of once per observation and point.
    /// Contract, for the residuals with a point: one that holds a base holds all of its
    /// derived blocks, one that holds a derived block holds exactly one of its bases, and
    /// there `J_derived = J_base · A` with `A` the link's alone (the same in every residual on
    /// that base). A derived block is no base. Empty (the default): no folding.
    fn derived_links(&self) -> Vec<DerivedLink> {
        Vec::new()
    }
    /// Link `link`'s factor at `x`: the `dims[base] × dims[derived]` row-major matrix `A` with
    /// `J_derived = J_base · A` in every residual with a point that holds both.
    fn derived_factor(&self, link: &DerivedLink, x: &Params, a: &mut [f64]) {
        let _ = (link, x, a);
        unreachable!("a problem with derived links gives their factors")
    }
    /// The factors of links that share their base and tag (consecutive in
    /// [`Problem::derived_links`]): `a[i]` for `links[i]`, each sized already. By default one
    /// [`Problem::derived_factor`] each; a problem whose links of one base share work may do
    /// them together, giving the same values.
    fn derived_factors(&self, links: &[DerivedLink], x: &Params, a: &mut [Vec<f64>]) {
        for (link, a) in links.iter().zip(a) {
            self.derived_factor(link, x, a);
        }
    }
}

/// See [`Problem::derived_links`]: `derived`'s columns are `base`'s times a factor; `tag` is
/// the problem's own (ISO: the image whose pose links them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DerivedLink {
    pub base: usize,
    pub derived: usize,
    pub tag: usize,
}

/// The fill-reducing ordering of the reduced system for the direct solver.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ordering {
    /// faer's approximate minimum degree on the scalar pattern.
    #[default]
    Amd,
    /// Nested dissection of the reduced blocks by their [`Problem::block_positions`]: halves
    /// along the longer side of the box, each half ordered the same way, the blocks of one half
    /// that touch the other (the separator) after both; blocks without a position last. Falls
    /// back to AMD when no block has a position.
    NestedDissection,
}

/// Parameter values, stored flat with block offsets.
#[derive(Clone, Debug)]
pub struct Params {
    pub values: Vec<f64>,
    pub offsets: Vec<usize>,
}

impl Params {
    pub fn new(dims: &[usize]) -> Self {
        let mut offsets = Vec::with_capacity(dims.len() + 1);
        let mut o = 0;
        for d in dims {
            offsets.push(o);
            o += d;
        }
        offsets.push(o);
        Self { values: vec![0.0; o], offsets }
    }
    // Inlined: read per residual in the assembly's inner loop (`vec3`, a call per observation,
    // was about 1 % of its instructions).
    #[inline]
    pub fn block(&self, b: usize) -> &[f64] {
        &self.values[self.offsets[b]..self.offsets[b + 1]]
    }
    #[inline]
    pub fn block_mut(&mut self, b: usize) -> &mut [f64] {
        let (s, e) = (self.offsets[b], self.offsets[b + 1]);
        &mut self.values[s..e]
    }
    #[inline(always)]
    pub fn vec3(&self, b: usize) -> Vector3<f64> {
        let s = self.block(b);
        Vector3::new(s[0], s[1], s[2])
    }
}

#[derive(Clone, Debug)]
pub struct SolverOptions {
    pub max_iterations: usize,
    /// Run exactly `max_iterations` iterations (benchmarks).
    pub fixed_iterations: bool,
    /// Stop when the relative cost decrease of an accepted step is below this.
    pub function_tolerance: f64,
    /// Stop when the max-norm of the gradient is below this.
    pub gradient_tolerance: f64,
    /// Stop when ‖δ‖ ≤ tol·(‖x‖ + tol).
    pub parameter_tolerance: f64,
    pub initial_trust_radius: f64,
    /// Huber threshold on `‖r_k‖` of robust blocks (whitened units); `None` = plain LSQ.
    pub huber: Option<f64>,
    /// Print one line per iteration to stderr.
    pub verbose: bool,
    /// How the reduced camera system is solved in each iteration.
    pub linear_solver: LinearSolver,
    /// Iterative Schur: the (largest) forcing term η ([`Forcing`]). CG stops when the
    /// quadratic model stops falling (`i·ΔQ/Q ≤ η`) or at `‖r‖ ≤ η²‖b‖`.
    pub eta: f64,
    /// Iterative Schur: whether η tightens as the gradient falls.
    pub forcing: Forcing,
    /// Iterative Schur: the most conjugate-gradient iterations per linear solve.
    pub max_cg_iterations: usize,
    /// Iterative Schur: the precision of the copy of `S` the CG's products read.
    pub cg_matrix: CgMatrix,
}

/// The entries of `S` that the iterative Schur solve's products `S·p` read. `S` is assembled
/// in f64 either way, and the preconditioner, the gradient, the right-hand side and every
/// sum stay in f64. With [`CgMatrix::F32`] the CG multiplies by `S̃`, `S` rounded to f32 once
/// per iteration (relative error ≤ 2⁻²⁴ per entry): each CG iteration reads half the bytes,
/// and a 10,000-image block's `S` (28 MB) then fits the last-level cache. CG then solves
/// `S̃ δ = b`: the step is that of a nearby model, which LM's ratio test judges on the true
/// cost; the gradient and so the minimum are those of the f64 problem.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CgMatrix {
    F64,
    #[default]
    F32,
}

/// How the iterative Schur solve's forcing term follows the iterations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Forcing {
    /// `η = min(eta, √(‖g‖∞ / ‖g₀‖∞))`: the steps tighten as the gradient falls (fewer LM
    /// iterations, more CG per iteration).
    #[default]
    Tightening,
    /// `η = eta` throughout (Ceres' rule for its iterative Schur: `eta` 0.1, the q-test).
    Constant,
}

/// The solver of the reduced camera system `S δ = b` inside each LM iteration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LinearSolver {
    /// Sparse Cholesky of `S` (symbolic analysis once).
    #[default]
    Direct,
    /// Preconditioned conjugate gradients on the assembled `S` (its products from a block
    /// copy, f32 by default: [`CgMatrix`]), block-Jacobi preconditioner (each reduced
    /// parameter block's diagonal block of `S`, inverted per iteration through its Cholesky
    /// factor) with the global blocks (mounting, IOP) deflated, inexact forcing.
    IterativeSchur,
}

impl LinearSolver {
    pub fn is_direct(&self) -> bool {
        *self == LinearSolver::Direct
    }
}

impl Default for SolverOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            fixed_iterations: false,
            function_tolerance: 1e-10,
            gradient_tolerance: 1e-10,
            parameter_tolerance: 1e-10,
            initial_trust_radius: 1e4,
            huber: None,
            verbose: false,
            linear_solver: LinearSolver::Direct,
            eta: 0.1,
            forcing: Forcing::Tightening,
            max_cg_iterations: 500,
            cg_matrix: CgMatrix::default(),
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct IterationSummary {
    pub iteration: usize,
    pub cost: f64,
    pub cost_change: f64,
    pub gradient_max_norm: f64,
    pub step_norm: f64,
    pub trust_radius: f64,
    pub accepted: bool,
    pub iter_ms: f64,
    /// Reduced-system solve: factorisation and triangular solves, or the PCG.
    pub linear_solve_ms: f64,
    /// Per phase (ms; the assembly's phases share its wall time in proportion to the time the
    /// worker threads spent in each): residuals, Jacobians and their `JᵀJ` blocks, …
    pub evaluation_ms: f64,
    /// … the point elimination `S −= W V⁻¹ Wᵀ`, …
    pub schur_ms: f64,
    /// … the sum of the per-thread reduced systems, …
    pub merge_ms: f64,
    /// … the numeric Cholesky of `S` (direct) or of the preconditioner's blocks (iterative), …
    pub factorization_ms: f64,
    /// … triangular solves (direct) or the conjugate gradients (iterative), …
    pub reduced_solve_ms: f64,
    /// … the point updates `δp = V⁻¹ (g_p − Wᵀ δr)` and the step, …
    pub back_substitution_ms: f64,
    /// … and the cost at the candidate step.
    pub step_cost_ms: f64,
    /// Conjugate-gradient iterations of the iterative Schur solve (0 for the direct one).
    pub cg_iterations: usize,
}

impl IterationSummary {
    /// The per-phase times as `name=ms` pairs (and the CG iterations when there were any).
    pub fn phases(&self) -> String {
        PhaseTimes::mean(std::slice::from_ref(self)).to_string()
    }
}

/// Mean time per LM iteration of each phase (ms; see [`IterationSummary`]) and the mean
/// number of CG iterations per LM iteration (0 for the direct solver).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PhaseTimes {
    pub evaluation_ms: f64,
    pub schur_ms: f64,
    pub merge_ms: f64,
    pub factorization_ms: f64,
    pub reduced_solve_ms: f64,
    pub back_substitution_ms: f64,
    pub step_cost_ms: f64,
    pub cg_iterations: f64,
}

impl PhaseTimes {
    pub fn mean(iters: &[IterationSummary]) -> Self {
        let n = iters.len().max(1) as f64;
        let sum = |f: &dyn Fn(&IterationSummary) -> f64| iters.iter().map(f).sum::<f64>() / n;
        Self {
            evaluation_ms: sum(&|i| i.evaluation_ms),
            schur_ms: sum(&|i| i.schur_ms),
            merge_ms: sum(&|i| i.merge_ms),
            factorization_ms: sum(&|i| i.factorization_ms),
            reduced_solve_ms: sum(&|i| i.reduced_solve_ms),
            back_substitution_ms: sum(&|i| i.back_substitution_ms),
            step_cost_ms: sum(&|i| i.step_cost_ms),
            cg_iterations: sum(&|i| i.cg_iterations as f64),
        }
    }
}

impl std::fmt::Display for PhaseTimes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "eval={:.2} schur={:.2} merge={:.2} factor={:.2} rsolve={:.2} backsub={:.2} cost={:.2}",
            self.evaluation_ms,
            self.schur_ms,
            self.merge_ms,
            self.factorization_ms,
            self.reduced_solve_ms,
            self.back_substitution_ms,
            self.step_cost_ms
        )?;
        if self.cg_iterations > 0.0 {
            write!(f, " cg_iterations={:.1}", self.cg_iterations)?;
        }
        Ok(())
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct SolveSummary {
    pub initial_cost: f64,
    pub final_cost: f64,
    pub iterations: Vec<IterationSummary>,
    pub termination: String,
    pub converged: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum SolveError {
    #[error("parameter block {block} (eliminated point) is not determined: its normal matrix is singular")]
    SingularPoint { block: usize },
    #[error("the reduced normal matrix is singular near reduced column {column:?}")]
    SingularReduced { column: Option<usize> },
    #[error("non-finite residual or Jacobian in residual block {block}")]
    NonFinite { block: usize },
    #[error("the iterative Schur preconditioner's diagonal block of parameter block {block} is not positive definite")]
    Preconditioner { block: usize },
    #[error("{0}")]
    Factor(#[from] FactorError),
}

/// Per-point state kept between assembly and back-substitution.
struct PointState {
    /// Reduced blocks touched by this point's residual blocks, ascending.
    reduced: Vec<usize>,
    /// Local offsets of those blocks in the point's dense local system.
    local_offsets: Vec<usize>,
    local_dim: usize,
    /// The dimension every block of `reduced` has, or 0 where they differ.
    block_dim: usize,
    /// Pair index of every (i ≥ j) combination of `reduced`, row-major lower triangle.
    pairs: Vec<usize>,
    /// Residual blocks of the point.
    residuals: Vec<usize>,
    /// Per residual block (in `residuals` order), the first Jacobian column of the point.
    point_cols: Vec<u16>,
    /// Per residual block `i`, its reduced blocks are `segs[seg_starts[i]..seg_starts[i + 1]]`.
    seg_starts: Vec<u32>,
    segs: Vec<Seg>,
    vinv: Matrix3<f64>,
    /// `W` (local_dim × 3), column-major: `w[k · local_dim + l]` is `W[l][k]`.
    w: Vec<f64>,
    gp: Vector3<f64>,
    dp: Vector3<f64>,
    step: Vector3<f64>,
}

impl PointState {
    /// Row `l` of `W` (the local scalar `l`'s coupling with the point's three coordinates).
    fn w_row(&self, l: usize) -> Vector3<f64> {
        let n = self.local_dim;
        Vector3::new(self.w[l], self.w[n + l], self.w[2 * n + l])
    }
}

/// One reduced parameter block of a residual block: where its columns start in the
/// residual's Jacobian row and in the point's local system. Made once per solver, so that the
/// assembly looks nothing up per residual.
#[derive(Clone, Copy, Debug)]
struct Seg {
    /// Index in the point's `reduced` blocks, and the offset of its first scalar there.
    local: u32,
    local_offset: u32,
    col: u16,
    dim: u16,
}

/// What every point of one assembly shares: the linearisation point, damping and loss.
struct PointPass<'a> {
    x: &'a Params,
    radius: Option<f64>,
    huber_k: Option<f64>,
    /// Index of the chunk's first point.
    first: usize,
}

/// Per block pair (or block), where each of its columns starts in a values array, as one flat
/// table: the assembly reads a pair's starts once per point that reaches the pair, and a
/// vector per pair would add a header and a separate allocation to each of those reads.
struct ColumnStarts {
    starts: Vec<usize>,
    /// Entry `p`'s starts are `starts[at[p]..at[p + 1]]`.
    at: Vec<usize>,
}

impl ColumnStarts {
    /// Zeroed starts for entries of `lens` columns each.
    fn zeroed(lens: impl Iterator<Item = usize>) -> Self {
        let mut at = vec![0];
        for n in lens {
            at.push(at[at.len() - 1] + n);
        }
        Self { starts: vec![0; at[at.len() - 1]], at }
    }
    #[inline(always)]
    fn of(&self, p: usize) -> &[usize] {
        &self.starts[self.at[p]..self.at[p + 1]]
    }
    fn of_mut(&mut self, p: usize) -> &mut [usize] {
        &mut self.starts[self.at[p]..self.at[p + 1]]
    }
    fn len(&self) -> usize {
        self.at.len() - 1
    }
}

/// A [`DerivedLink`] on reduced indices (the problem's own is in `problem_links`, same index).
struct Link {
    base: usize,
    derived: usize,
}

/// Reduced-only residual blocks (no point): their local structure.
struct FreeState {
    residual: usize,
    reduced: Vec<usize>,
    local_offsets: Vec<usize>,
    local_dim: usize,
    pairs: Vec<usize>,
}

/// The solver: owns the structure, the symbolic factorisation and scratch state.
pub struct Solver<'p, P: Problem> {
    problem: &'p P,
    /// Block → reduced index.
    reduced_of_block: Vec<Option<usize>>,
    /// Block → point index.
    point_of_block: Vec<Option<usize>>,
    reduced_blocks: Vec<usize>,
    reduced_offsets: Vec<usize>,
    reduced_dim: usize,
    point_blocks: Vec<usize>,
    jac_widths: Vec<usize>,
    /// Per pair (A ≥ B): value index of (first row, column c) for every column c of B.
    pair_col_starts: ColumnStarts,
    /// Per reduced block that is a base of derived links, where column `c` of its `U`'s lower
    /// triangle starts in [`Accumulator::u`] (empty for the other blocks): an image
    /// residual's `J_eᵀ J_e` goes there instead of into `S`, so that the derived blocks' damping
    /// diagonal, `diag(Aᵀ U A)`, needs no derived Jacobian column.
    u_col_starts: ColumnStarts,
    u_len: usize,
    pair_blocks: Vec<(usize, usize)>,
    diag_value_index: Vec<usize>,
    points: Vec<PointState>,
    frees: Vec<FreeState>,
    /// The problem's derived links ([`Problem::derived_links`]) on reduced indices, and each
    /// link's factor at the last assembly (`link_factors[l]`, base × derived, row-major).
    links: Vec<Link>,
    /// The problem's [`Problem::derived_links`], in its order (`links[l]` is `problem_links[l]`).
    problem_links: Vec<DerivedLink>,
    link_factors: Vec<Vec<f64>>,
    /// Per reduced block: the links it is the base of, and whether it is derived.
    links_of_base: Vec<Vec<usize>>,
    is_derived: Vec<bool>,
    /// The block pairs in the order their values are stored (column block, then row block),
    /// for passes over all of `S` that read whole blocks.
    pairs_in_storage_order: Vec<usize>,
    chol: SparseCholesky,
    nnz: usize,
    /// Per-worker reduced systems, kept between iterations; the first holds the sum.
    accs: Vec<Accumulator>,
    /// The numeric factor of the last direct solve, its storage reused by the next.
    factor_buf: Option<CholeskyFactor>,
    /// The iterative solve's structure, made at its first solve.
    pcg_setup: Option<PcgSetup>,
}

/// What the iterative solve derives from the reduced pattern alone: the preconditioner's
/// blocks and global scalars ([`Solver::pcg_layout`]) and the product's row runs.
struct PcgSetup {
    blocks: Vec<Vec<usize>>,
    global: Vec<usize>,
    matvec: Matvec,
}

/// The CG's product with `S`: by block pairs from a copy ([`BlockMatvec`]) where `S` is made
/// of complete blocks (always, for the solver's own pattern), else by runs of rows in place.
enum Matvec {
    Blocks(BlockMatvec),
    Runs(SymMatvec),
}

/// The most global scalars the iterative solve deflates (each costs a column of `n` values and
/// two `n`-long products per CG iteration).
const MAX_GLOBAL_SCALARS: usize = 32;

/// One worker's share of the reduced system. The solver keeps one per worker between
/// iterations and zeroes it, so that no iteration allocates a copy of `S`.
struct Accumulator {
    values: Vec<f64>,
    rhs: Vec<f64>,
    grad: Vec<f64>,
    diag: Vec<f64>,
    cost: f64,
    bad_block: Option<usize>,
    singular_point: Option<usize>,
    r: Vec<f64>,
    jac: Vec<f64>,
    /// A point's `Z = W V⁻¹` (column-major like `W`): scratch reused point after point.
    z: Vec<f64>,
    /// The fold's panels `Y_d`, column by column ([`Solver::fold_derived`]), reused iteration after
    /// iteration.
    fold_panels: Vec<f64>,
    /// The bases' `U = Σ J_baseᵀ J_base` over their residuals with a point, each base's lower
    /// triangle column by column ([`Solver::u_col_starts`]).
    u: Vec<f64>,
    /// Time this worker spent evaluating and forming `JᵀJ` blocks, and in total (ns).
    eval_ns: u64,
    busy_ns: u64,
}

impl Accumulator {
    fn new(nnz: usize, nr: usize, nu: usize) -> Self {
        Self {
            u: vec![0.0; nu],
            values: vec![0.0; nnz],
            rhs: vec![0.0; nr],
            grad: vec![0.0; nr],
            diag: vec![0.0; nr],
            cost: 0.0,
            bad_block: None,
            singular_point: None,
            r: Vec::new(),
            jac: Vec::new(),
            z: Vec::new(),
            fold_panels: Vec::new(),
            eval_ns: 0,
            busy_ns: 0,
        }
    }
    fn reset(&mut self) {
        self.values.fill(0.0);
        self.u.fill(0.0);
        self.rhs.fill(0.0);
        self.grad.fill(0.0);
        self.diag.fill(0.0);
        self.cost = 0.0;
        self.bad_block = None;
        self.singular_point = None;
        self.eval_ns = 0;
        self.busy_ns = 0;
    }
}

/// What one assembly took (ms), by phase.
#[derive(Clone, Copy, Debug, Default)]
struct AssemblyTimes {
    evaluation_ms: f64,
    schur_ms: f64,
    merge_ms: f64,
}

/// `y[j·stride + k] += Σ_i a[i·dd + k] · b[i·c + j]` (`Aᵀ B` into the fold's panels: column
/// `j` of the result at `j·stride`) for `(r, c, dd) = dims`: `A` is `r × dd`, `B` is `r × c`,
/// both row-major. The exposure–mounting shape (6, 6, 3) runs with its sizes known to the
/// compiler.
#[inline(always)]
fn add_at_b(y: &mut [f64], stride: usize, a: &[f64], b: &[f64], dims: (usize, usize, usize)) {
    #[inline(always)]
    fn fixed<const R: usize, const C: usize, const D: usize>(y: &mut [f64], stride: usize, a: &[f64], b: &[f64]) {
        let (a, b) = (&a[..R * D], &b[..R * C]);
        // Rows of A that are zero (a lever arm moves the frame's position only) are skipped.
        let live: [bool; R] = std::array::from_fn(|i| a[i * D..(i + 1) * D].iter().any(|&v| v != 0.0));
        for k in 0..D {
            let mut acc = [0.0; C];
            for i in 0..R {
                if !live[i] {
                    continue;
                }
                let aik = a[i * D + k];
                for j in 0..C {
                    acc[j] += aik * b[i * C + j];
                }
            }
            for (j, v) in acc.into_iter().enumerate() {
                y[j * stride + k] += v;
            }
        }
    }
    match dims {
        (6, 6, 3) => fixed::<6, 6, 3>(y, stride, a, b),
        (r, c, dd) => {
            for k in 0..dd {
                for i in 0..r {
                    let aik = a[i * dd + k];
                    for j in 0..c {
                        y[j * stride + k] += aik * b[i * c + j];
                    }
                }
            }
        }
    }
}

/// A base's links in the fold's common shape (see [`Solver::fold_derived`]): the factors of
/// its six derived columns side by side (`a[i][k]`: base unknown `i`, derived column `k`), and
/// the slot of the first in the fold's panels (the six are consecutive slots).
struct SixFold {
    a: [[f64; 6]; 6],
    slot: usize,
}

/// `t` (a fold kernel's result, `t[c][k]`) into the panels: column `first + c`, the six slots
/// from `slot` (one run of six per column, the whole block in one run when they are all the
/// panels' slots).
#[inline(always)]
fn add_six_columns(y: &mut [f64], stride: usize, slot: usize, first: usize, t: &[[f64; 6]; 6]) {
    for (c, tc) in t.iter().enumerate() {
        let at = (first + c) * stride + slot;
        let out: &mut [f64; 6] = (&mut y[at..at + 6]).try_into().expect("six slots");
        for k in 0..6 {
            out[k] += tc[k];
        }
    }
}

/// Adds `rest[..]` to `first` element-wise, in parallel over ranges of `first`.
fn add_into(first: &mut [f64], rest: &[&[f64]]) {
    const RANGE: usize = 1 << 14;
    if rest.is_empty() {
        return;
    }
    first.par_chunks_mut(RANGE).enumerate().for_each(|(i, out)| {
        let (s, len) = (i * RANGE, out.len());
        for o in rest {
            for (a, b) in out.iter_mut().zip(&o[s..s + len]) {
                *a += b;
            }
        }
    });
}

/// Robust weight `√ρ'` and cost contribution `ρ(s)` for squared norm `s`.
fn huber(s: f64, k: Option<f64>) -> (f64, f64) {
    match k {
        Some(k) if s > k * k => {
            let n = s.sqrt();
            ((k / n).sqrt(), 2.0 * k * n - k * k)
        }
        _ => (1.0, s),
    }
}

/// Nested-dissection order of the reduced blocks (see [`Ordering::NestedDissection`]) from
/// their positions and the block pairs of `S`.
fn nested_dissection(pos: &[Option<[f64; 2]>], pairs: &[(usize, usize)]) -> Vec<usize> {
    const LEAF: usize = 32;
    let n = pos.len();
    let mut adj: Vec<Vec<usize>> = vec![Vec::new(); n];
    for &(a, b) in pairs {
        if a != b && pos[a].is_some() && pos[b].is_some() {
            adj[a].push(b);
            adj[b].push(a);
        }
    }
    let mut order = Vec::with_capacity(n);
    // side[v]: 0 unassigned, 1 left, 2 right (of the current split only).
    let mut side = vec![0u8; n];
    // A separator is emitted after both its halves: an explicit stack of frames, the
    // separator's pushed below its halves.
    enum Frame {
        Split(Vec<usize>),
        Emit(Vec<usize>),
    }
    let mut frames = vec![Frame::Split((0..n).filter(|&v| pos[v].is_some()).collect())];
    while let Some(f) = frames.pop() {
        match f {
            Frame::Emit(v) => order.extend(v),
            Frame::Split(part) if part.len() <= LEAF => order.extend(part),
            Frame::Split(part) => {
                let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
                for &v in &part {
                    let p = pos[v].unwrap();
                    for a in 0..2 {
                        lo[a] = lo[a].min(p[a]);
                        hi[a] = hi[a].max(p[a]);
                    }
                }
                let axis = if hi[0] - lo[0] >= hi[1] - lo[1] { 0 } else { 1 };
                let mut keys: Vec<f64> = part.iter().map(|&v| pos[v].unwrap()[axis]).collect();
                let mid = keys.len() / 2;
                keys.select_nth_unstable_by(mid, f64::total_cmp);
                let m = keys[mid];
                let (mut left, mut right): (Vec<usize>, Vec<usize>) =
                    part.iter().partition(|&&v| pos[v].unwrap()[axis] < m);
                if left.is_empty() || right.is_empty() {
                    order.extend(part);
                    continue;
                }
                for &v in &left {
                    side[v] = 1;
                }
                for &v in &right {
                    side[v] = 2;
                }
                // Separator: the blocks of the larger half that touch the other half.
                let (big, small_side) = if right.len() >= left.len() { (&mut right, 1) } else { (&mut left, 2) };
                let (sep, rest): (Vec<usize>, Vec<usize>) =
                    big.iter().partition(|&&v| adj[v].iter().any(|&u| side[u] == small_side));
                *big = rest;
                for &v in &part {
                    side[v] = 0;
                }
                frames.push(Frame::Emit(sep));
                frames.push(Frame::Split(right));
                frames.push(Frame::Split(left));
            }
        }
    }
    order.extend((0..n).filter(|&v| pos[v].is_none()));
    order
}

static GROUND_ORDER_ON: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Switches the points' ground order ([`ground_order`]) on or back off (the problem's order,
/// the default) for the solvers made after it in this process, for side-by-side timing of one
/// block (`AB=ground_order` in the `iso_scale` example). The results agree either way, to
/// rounding. Off by default: in a cache simulation it kept the `S` updates' misses per
/// observation at 10k within 1.1× of 1k's (3.7–4.9× in the problem's order), but on this
/// project's machines it was not faster (the evaluation relative to the phases the
/// order does not touch took about 15 % longer, in one process, order on and off in turn). A
/// cache simulation does not model the prefetch that the problem's order gives the per-residual
/// data (observations, residual blocks), which the ground order then reads out of order.
pub fn set_ground_order(enabled: bool) {
    GROUND_ORDER_ON.store(enabled, std::sync::atomic::Ordering::Relaxed);
}

/// The order in which the assembly visits the points where asked ([`set_ground_order`]): along
/// a Hilbert curve over the ground, each point placed at the mean of the positions
/// ([`Problem::block_positions`]) of the blocks its residuals reach. A point's share of `S`
/// goes to the block pairs of the frames that see it; visited in the order the points were
/// made (row by row of ground, or track by track), the pairs touched between two visits of one
/// frame span whole strips (at 10,000 images more
/// than a core's 1 MB cache: a cache simulation put 3.7–4.9× the misses per observation of
/// 1,000 images on the `S` updates). Along the curve they span a neighbourhood of the frame's
/// footprint. `None` where no point reaches a placed block (the order is then the problem's);
/// points that reach none go last, in their order.
fn ground_order(positions: &[Option<[f64; 2]>], point_res: &[Vec<usize>], rbs: &[ResidualBlock]) -> Option<Vec<usize>> {
    let place = |res: &[usize]| {
        let (mut sum, mut n) = ([0.0; 2], 0usize);
        for p in res.iter().flat_map(|&k| rbs[k].params.iter()).filter_map(|&b| positions.get(b).copied().flatten()) {
            sum = [sum[0] + p[0], sum[1] + p[1]];
            n += 1;
        }
        (n > 0).then(|| [sum[0] / n as f64, sum[1] / n as f64]).filter(|p| p.iter().all(|c| c.is_finite()))
    };
    let at: Vec<Option<[f64; 2]>> = point_res.iter().map(|res| place(res)).collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in at.iter().flatten() {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    if lo[0] > hi[0] {
        return None;
    }
    // One square grid of 2^16 cells a side over the points' bounding box.
    const BITS: u32 = 16;
    let side = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(f64::MIN_POSITIVE);
    let cell =
        |c: f64, a: usize| (((c - lo[a]) / side * ((1u32 << BITS) - 1) as f64).round() as u32).min((1 << BITS) - 1);
    let mut keyed: Vec<(u64, usize)> = at
        .iter()
        .enumerate()
        .map(|(p, a)| (a.map_or(u64::MAX, |a| hilbert_index(cell(a[0], 0), cell(a[1], 1), BITS)), p))
        .collect();
    // Ties (and the unplaced points) keep the problem's order.
    keyed.sort_unstable();
    Some(keyed.into_iter().map(|(_, p)| p).collect())
}

/// The distance of cell `(x, y)` along the Hilbert curve over a `2^bits × 2^bits` grid
/// (`x, y < 2^bits`): quadrant by quadrant from the coarsest, each quadrant's cells turned so
/// that the curve through it starts where the last quadrant's ended.
fn hilbert_index(mut x: u32, mut y: u32, bits: u32) -> u64 {
    let n = 1u32 << bits;
    let mut d = 0u64;
    let mut s = n >> 1;
    while s > 0 {
        let (rx, ry) = (u32::from(x & s != 0), u32::from(y & s != 0));
        d += u64::from(s) * u64::from(s) * u64::from((3 * rx) ^ ry);
        if ry == 0 {
            if rx == 1 {
                x = n - 1 - x;
                y = n - 1 - y;
            }
            std::mem::swap(&mut x, &mut y);
        }
        s >>= 1;
    }
    d
}

/// One block pair's `S_ij −= Z_i W_jᵀ` (a diagonal pair's lower part), by the wide kernels in the
/// assembly's wide copy.
#[inline(always)]
fn sub_pair<const WIDE: bool>(values: &mut [f64], cs: &[usize], z: [&[f64]; 3], w: [&[f64]; 3], diagonal: bool) {
    // SAFETY (WIDE): only the wide copy of the assembly passes WIDE, where the CPU has it.
    match (WIDE, diagonal) {
        (true, true) => unsafe { kernels::wide::sub_rank3_lower(values, cs, z, w) },
        (true, false) => unsafe { kernels::wide::sub_rank3(values, cs, z, w) },
        (false, true) => kernels::sub_rank3_lower(values, cs, z, w),
        (false, false) => kernels::sub_rank3(values, cs, z, w),
    }
}

const DIAG_MIN: f64 = 1e-6;
const DIAG_MAX: f64 = 1e32;

impl<'p, P: Problem> Solver<'p, P> {
    /// Builds the block structure and runs the symbolic factorisation (AMD ordering).
    pub fn new(problem: &'p P) -> Result<Self, SolveError> {
        Self::with_ordering(problem, Ordering::Amd)
    }

    /// As [`Solver::new`] with the given fill-reducing ordering.
    pub fn with_ordering(problem: &'p P, ordering: Ordering) -> Result<Self, SolveError> {
        let dims = problem.param_dims();
        let elim = problem.eliminated();
        let nb = dims.len();
        let mut reduced_of_block = vec![None; nb];
        let mut point_of_block = vec![None; nb];
        let mut reduced_blocks = Vec::new();
        let mut reduced_offsets = Vec::new();
        let mut point_blocks = Vec::new();
        let mut off = 0;
        for b in 0..nb {
            if elim[b] {
                assert_eq!(dims[b], 3, "eliminated blocks must be 3-vectors");
                point_of_block[b] = Some(point_blocks.len());
                point_blocks.push(b);
            } else {
                reduced_of_block[b] = Some(reduced_blocks.len());
                reduced_blocks.push(b);
                reduced_offsets.push(off);
                off += dims[b];
            }
        }
        let reduced_dim = off;
        let rbs = problem.residual_blocks();
        let nr = reduced_blocks.len();
        let mut links = Vec::new();
        let mut links_of_base = vec![Vec::new(); nr];
        let mut is_derived = vec![false; nr];
        let problem_links = problem.derived_links();
        for &link in &problem_links {
            let (Some(base), Some(derived)) = (reduced_of_block[link.base], reduced_of_block[link.derived]) else {
                panic!("derived link {link:?} names a block that is not reduced");
            };
            links_of_base[base].push(links.len());
            is_derived[derived] = true;
            links.push(Link { base, derived });
        }
        assert!(links.iter().all(|l| !is_derived[l.base]), "a derived block is the base of another link");
        // Fixed-size scratch in the assembly: at most 8 blocks per residual, 16 per block.
        assert!(rbs.iter().all(|rb| rb.params.len() <= 8), "a residual block depends on more than 8 parameter blocks");
        assert!(dims.iter().all(|&d| d <= 16), "a parameter block has more than 16 components");
        let jac_widths: Vec<usize> = rbs.iter().map(|rb| rb.params.iter().map(|&b| dims[b]).sum()).collect();

        // Group residual blocks by point.
        let mut point_res: Vec<Vec<usize>> = vec![Vec::new(); point_blocks.len()];
        let mut free_res = Vec::new();
        for (k, rb) in rbs.iter().enumerate() {
            let pts: Vec<usize> = rb.params.iter().filter_map(|&b| point_of_block[b]).collect();
            assert!(pts.len() <= 1, "residual block {k} touches more than one eliminated block");
            match pts.first() {
                Some(&p) => point_res[p].push(k),
                None => free_res.push(k),
            }
        }
        // The points in ground order where asked (`set_ground_order`) and the problem places
        // its blocks: see `ground_order`.
        let order = if GROUND_ORDER_ON.load(std::sync::atomic::Ordering::Relaxed) {
            ground_order(&problem.block_positions(), &point_res, rbs)
        } else {
            None
        };
        if let Some(order) = order {
            point_blocks = order.iter().map(|&p| point_blocks[p]).collect();
            let mut taken: Vec<Vec<usize>> = point_res;
            point_res = order.iter().map(|&p| std::mem::take(&mut taken[p])).collect();
            for (p, &b) in point_blocks.iter().enumerate() {
                point_of_block[b] = Some(p);
            }
        }

        // Block pair pattern of S.
        let mut pair_index: HashMap<(usize, usize), usize> = HashMap::new();
        let mut pair_blocks = Vec::new();
        let mut pair_of = |a: usize, b: usize, pair_blocks: &mut Vec<(usize, usize)>| -> usize {
            let key = if a >= b { (a, b) } else { (b, a) };
            *pair_index.entry(key).or_insert_with(|| {
                pair_blocks.push(key);
                pair_blocks.len() - 1
            })
        };
        for r in 0..reduced_blocks.len() {
            pair_of(r, r, &mut pair_blocks);
        }
        let local_struct = |reduced: &[usize]| -> (Vec<usize>, usize) {
            let mut lo = Vec::with_capacity(reduced.len());
            let mut o = 0;
            for &r in reduced {
                lo.push(o);
                o += dims[reduced_blocks[r]];
            }
            (lo, o)
        };
        let mut points = Vec::with_capacity(point_blocks.len());
        for (p, res) in point_res.into_iter().enumerate() {
            for &k in &res {
                for &b in &rbs[k].params {
                    if let Some(d) = reduced_of_block[b].filter(|&d| is_derived[d]) {
                        let bases = rbs[k]
                            .params
                            .iter()
                            .filter(|&&c| {
                                reduced_of_block[c]
                                    .is_some_and(|c| links_of_base[c].iter().any(|&l| links[l].derived == d))
                            })
                            .count();
                        assert_eq!(
                            bases, 1,
                            "residual block {k} holds derived block {b} without exactly one of its bases"
                        );
                    }
                    for &l in reduced_of_block[b].map_or(&[][..], |r| &links_of_base[r][..]) {
                        assert!(
                            rbs[k].params.contains(&problem_links[l].derived),
                            "residual block {k} holds base block {b} without its derived block {}",
                            problem_links[l].derived
                        );
                    }
                }
            }
            let mut reduced: Vec<usize> = res
                .iter()
                .flat_map(|&k| rbs[k].params.iter().filter_map(|&b| reduced_of_block[b]))
                .filter(|&r| !is_derived[r])
                .collect();
            reduced.sort_unstable();
            reduced.dedup();
            let mut pairs = Vec::with_capacity(reduced.len() * (reduced.len() + 1) / 2);
            for i in 0..reduced.len() {
                for j in 0..=i {
                    pairs.push(pair_of(reduced[i], reduced[j], &mut pair_blocks));
                }
            }
            let (local_offsets, local_dim) = local_struct(&reduced);
            if res.is_empty() {
                return Err(SolveError::SingularPoint { block: point_blocks[p] });
            }
            assert!(local_dim <= u32::MAX as usize, "point block {} touches too many parameters", point_blocks[p]);
            let mut point_cols = Vec::with_capacity(res.len());
            let mut seg_starts = Vec::with_capacity(res.len() + 1);
            let mut segs = Vec::new();
            seg_starts.push(0);
            for &k in &res {
                let mut col = 0;
                let mut point_col = None;
                for &b in &rbs[k].params {
                    if point_of_block[b] == Some(p) {
                        // A residual names its point once (a second mention is not expected).
                        point_col.get_or_insert(col as u16);
                    } else if reduced_of_block[b].is_some_and(|d| is_derived[d]) {
                        // Folded in later (`fold_derived`); its damping diagonal comes from
                        // the base's `U` (`add_base_u`).
                    } else {
                        let r = reduced_of_block[b].expect("a block is a point or reduced");
                        let li = reduced.binary_search(&r).expect("block of the point");
                        segs.push(Seg {
                            local: li as u32,
                            local_offset: local_offsets[li] as u32,
                            col: col as u16,
                            dim: dims[b] as u16,
                        });
                    }
                    col += dims[b];
                }
                assert!(col <= u16::MAX as usize, "residual block {k} is {col} columns wide");
                point_cols.push(point_col.expect("a residual of the point names it"));
                seg_starts.push(segs.len() as u32);
            }
            let block_dim = match reduced.first().map(|&r| dims[reduced_blocks[r]]) {
                Some(d) if reduced.iter().all(|&r| dims[reduced_blocks[r]] == d) => d,
                _ => 0,
            };
            points.push(PointState {
                reduced,
                local_offsets,
                local_dim,
                block_dim,
                pairs,
                residuals: res,
                point_cols,
                seg_starts,
                segs,
                vinv: Matrix3::zeros(),
                w: vec![0.0; local_dim * 3],
                gp: Vector3::zeros(),
                dp: Vector3::zeros(),
                step: Vector3::zeros(),
            });
        }
        // The derived rows of S (see `fold_derived`): every base pair (a, b) reaches (d, b),
        // (d, a) and (d, d') through the links of a and b.
        for pi in 0..pair_blocks.len() {
            let (a, b) = pair_blocks[pi];
            for (x, y) in [(a, b), (b, a)] {
                for &l in &links_of_base[x] {
                    let d = links[l].derived;
                    pair_of(d, y, &mut pair_blocks);
                    for &m in &links_of_base[y] {
                        pair_of(d, links[m].derived, &mut pair_blocks);
                    }
                }
            }
        }
        let mut frees = Vec::with_capacity(free_res.len());
        for k in free_res {
            let mut reduced: Vec<usize> = rbs[k].params.iter().filter_map(|&b| reduced_of_block[b]).collect();
            reduced.sort_unstable();
            reduced.dedup();
            let mut pairs = Vec::new();
            for i in 0..reduced.len() {
                for j in 0..=i {
                    pairs.push(pair_of(reduced[i], reduced[j], &mut pair_blocks));
                }
            }
            let (local_offsets, local_dim) = local_struct(&reduced);
            frees.push(FreeState { residual: k, reduced, local_offsets, local_dim, pairs });
        }

        // Scalar CSC of the lower triangle.
        let mut partners: Vec<Vec<(usize, usize)>> = vec![Vec::new(); nr];
        for (pi, &(a, b)) in pair_blocks.iter().enumerate() {
            partners[b].push((a, pi));
        }
        let mut pair_col_starts = ColumnStarts::zeroed(pair_blocks.iter().map(|&(_, b)| dims[reduced_blocks[b]]));
        let mut col_ptr = Vec::with_capacity(reduced_dim + 1);
        let mut row_idx = Vec::new();
        let mut diag_value_index = vec![0; reduced_dim];
        col_ptr.push(0);
        for b in 0..nr {
            partners[b].sort_unstable();
            let db = dims[reduced_blocks[b]];
            for c in 0..db {
                for &(a, pi) in &partners[b] {
                    let da = dims[reduced_blocks[a]];
                    let first = if a == b { c } else { 0 };
                    pair_col_starts.of_mut(pi)[c] = row_idx.len();
                    if a == b {
                        diag_value_index[reduced_offsets[b] + c] = row_idx.len();
                    }
                    for i in first..da {
                        row_idx.push(reduced_offsets[a] + i);
                    }
                }
                col_ptr.push(row_idx.len());
            }
        }
        let nnz = row_idx.len();
        let perm = match ordering {
            Ordering::Amd => None,
            Ordering::NestedDissection => {
                let positions = problem.block_positions();
                let pos: Vec<Option<[f64; 2]>> =
                    reduced_blocks.iter().map(|&b| positions.get(b).copied().flatten()).collect();
                pos.iter().any(|p| p.is_some()).then(|| {
                    let order = nested_dissection(&pos, &pair_blocks);
                    let mut perm = Vec::with_capacity(reduced_dim);
                    for r in order {
                        perm.extend(reduced_offsets[r]..reduced_offsets[r] + dims[reduced_blocks[r]]);
                    }
                    perm
                })
            }
        };
        let chol = SparseCholesky::with_ordering(reduced_dim, col_ptr, row_idx, perm)?;
        let mut pairs_in_storage_order: Vec<usize> = (0..pair_blocks.len()).collect();
        pairs_in_storage_order.sort_unstable_by_key(|&pi| (pair_blocks[pi].1, pair_blocks[pi].0));
        let base_dim = |r: usize| if links_of_base[r].is_empty() { 0 } else { dims[reduced_blocks[r]] };
        let mut u_col_starts = ColumnStarts::zeroed((0..nr).map(base_dim));
        let mut u_len = 0;
        for r in 0..nr {
            let d = base_dim(r);
            for c in 0..d {
                u_col_starts.of_mut(r)[c] = u_len;
                u_len += d - c;
            }
        }
        Ok(Self {
            u_col_starts,
            u_len,
            problem,
            reduced_of_block,
            point_of_block,
            reduced_blocks,
            reduced_offsets,
            reduced_dim,
            point_blocks,
            jac_widths,
            pair_col_starts,
            pair_blocks,
            diag_value_index,
            points,
            frees,
            pairs_in_storage_order,
            link_factors: vec![Vec::new(); links.len()],
            links,
            problem_links,
            links_of_base,
            is_derived,
            chol,
            nnz,
            accs: Vec::new(),
            factor_buf: None,
            pcg_setup: None,
        })
    }

    pub fn reduced_dim(&self) -> usize {
        self.reduced_dim
    }
    pub fn reduced_offset_of_block(&self, b: usize) -> Option<usize> {
        self.reduced_of_block[b].map(|r| self.reduced_offsets[r])
    }
    /// The parameter block and component of a reduced scalar column.
    pub fn block_of_reduced_column(&self, col: usize) -> (usize, usize) {
        let r = match self.reduced_offsets.binary_search(&col) {
            Ok(r) => r,
            Err(r) => r - 1,
        };
        (self.reduced_blocks[r], col - self.reduced_offsets[r])
    }
    pub fn nnz(&self) -> usize {
        self.nnz
    }
    /// Stored entries of the reduced system's Cholesky factor (its fill).
    pub fn factor_nnz(&self) -> usize {
        self.chol.factor_nnz()
    }

    /// Adds a dense local symmetric block (lower part is read) to the global values.
    #[inline]
    fn scatter(
        &self,
        values: &mut [f64],
        reduced: &[usize],
        local_offsets: &[usize],
        pairs: &[usize],
        local: &[f64],
        ld: usize,
    ) {
        let dims = self.problem.param_dims();
        let mut pi = 0;
        for i in 0..reduced.len() {
            let di = dims[self.reduced_blocks[reduced[i]]];
            for j in 0..=i {
                let dj = dims[self.reduced_blocks[reduced[j]]];
                let cs = self.pair_col_starts.of(pairs[pi]);
                let (oi, oj) = (local_offsets[i], local_offsets[j]);
                if i == j {
                    for c in 0..dj {
                        let base = cs[c];
                        for r in c..di {
                            values[base + r - c] += local[(oi + r) * ld + oj + c];
                        }
                    }
                } else {
                    for c in 0..dj {
                        let base = cs[c];
                        for r in 0..di {
                            values[base + r] += local[(oi + r) * ld + oj + c];
                        }
                    }
                }
                pi += 1;
            }
        }
    }

    /// Evaluates one residual block with Jacobian into `acc.r`/`acc.jac`, applying the robust
    /// weight. Returns false when non-finite.
    #[inline(always)]
    fn eval_block(&self, k: usize, x: &Params, huber_k: Option<f64>, acc: &mut Accumulator, bases_only: bool) -> bool {
        let rb = &self.problem.residual_blocks()[k];
        acc.r.clear();
        acc.r.resize(rb.dim, 0.0);
        let jac_len = rb.dim * self.jac_widths[k];
        if bases_only {
            // Writes every entry (its contract): the buffer is only sized, not cleared.
            acc.jac.resize(jac_len, 0.0);
            self.problem.evaluate_without_derived(k, x, &mut acc.r, &mut acc.jac);
        } else {
            acc.jac.clear();
            acc.jac.resize(jac_len, 0.0);
            self.problem.evaluate(k, x, &mut acc.r, Some(&mut acc.jac));
        }
        let s: f64 = acc.r.iter().map(|v| v * v).sum();
        // Every entry is read, with no branch per entry (a dozen to thirty values per residual).
        if !s.is_finite() || !acc.jac.iter().fold(true, |ok, v| ok & v.is_finite()) {
            return false;
        }
        let (w, cost) = huber(s, if rb.robust { huber_k } else { None });
        acc.cost += cost;
        if w != 1.0 {
            acc.r.iter_mut().for_each(|v| *v *= w);
            acc.jac.iter_mut().for_each(|v| *v *= w);
        }
        true
    }

    /// [`Solver::assemble_points`] compiled for the wider vector units (AVX2 on x86-64): the
    /// Schur update's column loops run four lanes wide. The arithmetic is the same (no fused
    /// multiply-add), so both give the same bits.
    ///
    /// # Safety
    /// The CPU must have the features ([`simd::wide_available`]).
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
    unsafe fn assemble_points_wide(&self, pass: &PointPass, states: &mut [PointState], acc: &mut Accumulator) {
        for (j, st) in states.iter_mut().enumerate() {
            self.assemble_point::<true>(pass, pass.first + j, st, acc);
        }
    }

    fn assemble_points(&self, pass: &PointPass, states: &mut [PointState], acc: &mut Accumulator) {
        for (j, st) in states.iter_mut().enumerate() {
            self.assemble_point::<false>(pass, pass.first + j, st, acc);
        }
    }

    /// Point `p`'s share of the reduced system into `acc`: its residual blocks' `JᵀJ` on the
    /// reduced blocks (U) and gradients, its `W`, `V` and `gp`, then `S −= W V⁻¹ Wᵀ` and
    /// `rhs −= W V⁻¹ gp`, block pair by block pair.
    #[inline(always)]
    fn assemble_point<const WIDE: bool>(&self, pass: &PointPass, p: usize, st: &mut PointState, acc: &mut Accumulator) {
        let rbs = self.problem.residual_blocks();
        let pblock = self.point_blocks[p];
        let t_eval = Instant::now();
        let ld = st.local_dim;
        st.w.fill(0.0);
        let mut v = Matrix3::<f64>::zeros();
        let mut gp = Vector3::<f64>::zeros();
        for (ri, &k) in st.residuals.iter().enumerate() {
            if !self.eval_block(k, pass.x, pass.huber_k, acc, !self.links.is_empty()) {
                acc.bad_block = Some(k);
                continue;
            }
            let width = self.jac_widths[k];
            let pcol = st.point_cols[ri] as usize;
            let segs = &st.segs[st.seg_starts[ri] as usize..st.seg_starts[ri + 1] as usize];
            if let ([s], 2) = (segs, rbs[k].dim) {
                // The common case at compile-time sizes (see `add_image_residual`).
                let s = *s;
                let st_at = (&st.reduced[..], &st.pairs[..], ld);
                match s.dim {
                    6 => {
                        self.add_image_residual::<6, WIDE>(&mut st.w, st_at, s, pcol, width, &mut v, &mut gp, acc);
                        continue;
                    }
                    9 => {
                        self.add_image_residual::<9, WIDE>(&mut st.w, st_at, s, pcol, width, &mut v, &mut gp, acc);
                        continue;
                    }
                    _ => {}
                }
            }
            let (jac, res) = (&acc.jac, &acc.r);
            // V, gp and W from the point columns.
            {
                let (w0, rest) = st.w.split_at_mut(ld);
                let (w1, w2) = rest.split_at_mut(ld);
                let point_row = |row: usize| {
                    let jr = &jac[row * width..(row + 1) * width];
                    (jr, [jr[pcol], jr[pcol + 1], jr[pcol + 2]])
                };
                for row in 0..rbs[k].dim {
                    let (jp, rv) = (point_row(row).1, res[row]);
                    for a in 0..3 {
                        gp[a] -= jp[a] * rv;
                        for b in 0..3 {
                            v[(a, b)] += jp[a] * jp[b];
                        }
                    }
                }
                let w_rows = if rbs[k].dim == 2 {
                    // An image residual's two rows in one pass over W.
                    let ((r0, p0), (r1, p1)) = (point_row(0), point_row(1));
                    for s in segs {
                        let (o, d, c) = (s.local_offset as usize, s.dim as usize, s.col as usize);
                        let (j0, j1) = (&r0[c..c + d], &r1[c..c + d]);
                        let (w0, w1, w2) = (&mut w0[o..o + d], &mut w1[o..o + d], &mut w2[o..o + d]);
                        for i in 0..d {
                            w0[i] += j0[i] * p0[0] + j1[i] * p1[0];
                            w1[i] += j0[i] * p0[1] + j1[i] * p1[1];
                            w2[i] += j0[i] * p0[2] + j1[i] * p1[2];
                        }
                    }
                    0
                } else {
                    rbs[k].dim
                };
                for row in 0..w_rows {
                    let (jr, jp) = point_row(row);
                    for s in segs {
                        let (o, d) = (s.local_offset as usize, s.dim as usize);
                        for (i, &ji) in jr[s.col as usize..s.col as usize + d].iter().enumerate() {
                            w0[o + i] += ji * jp[0];
                            w1[o + i] += ji * jp[1];
                            w2[o + i] += ji * jp[2];
                        }
                    }
                }
            }
            // U straight into the reduced system (a base's own block into `acc.u`), gradient and
            // diagonal. Derived blocks: their rows of S, the gradient and the right-hand side are
            // folded in from the bases' (`fold_derived`), their damping diagonal from `acc.u`.
            for s in segs {
                let (sc, sd, sl) = (s.col as usize, s.dim as usize, s.local as usize);
                let o = self.reduced_offsets[st.reduced[sl]];
                for i in 0..sd {
                    let mut g = 0.0;
                    let mut dg = 0.0;
                    for row in 0..rbs[k].dim {
                        let ji = jac[row * width + sc + i];
                        g -= ji * res[row];
                        dg += ji * ji;
                    }
                    acc.grad[o + i] += g;
                    acc.rhs[o + i] += g;
                    acc.diag[o + i] += dg;
                }
                for t in segs {
                    let tl = t.local as usize;
                    if tl > sl {
                        continue;
                    }
                    let ucs = if tl == sl { self.u_col_starts.of(st.reduced[sl]) } else { &[] };
                    let (target, cs): (&mut [f64], &[usize]) = if !ucs.is_empty() {
                        (&mut acc.u, ucs)
                    } else {
                        (&mut acc.values, self.pair_col_starts.of(st.pairs[sl * (sl + 1) / 2 + tl]))
                    };
                    if rbs[k].dim == 2 {
                        // An image residual's two rows in one pass over the pair.
                        let (r0, r1) = jac.split_at(width);
                        let (tc, td) = (t.col as usize, t.dim as usize);
                        let js = [&r0[sc..sc + sd], &r1[sc..sc + sd]];
                        let jt = [&r0[tc..tc + td], &r1[tc..tc + td]];
                        // SAFETY (WIDE): as below.
                        match (WIDE, tl == sl) {
                            (true, true) => unsafe { kernels::wide::add_rank2_lower(target, cs, js, jt) },
                            (true, false) => unsafe { kernels::wide::add_rank2(target, cs, js, jt) },
                            (false, true) => kernels::add_rank2_lower(target, cs, js, jt),
                            (false, false) => kernels::add_rank2(target, cs, js, jt),
                        }
                        continue;
                    }
                    for row in 0..rbs[k].dim {
                        let jr = &jac[row * width..(row + 1) * width];
                        let js = &jr[sc..sc + sd];
                        let jt = &jr[t.col as usize..(t.col + t.dim) as usize];
                        // SAFETY (WIDE): only the wide copy, which runs where the CPU has it.
                        match (WIDE, tl == sl) {
                            (true, true) => unsafe { kernels::wide::add_outer_lower(target, cs, js, jt) },
                            (true, false) => unsafe { kernels::wide::add_outer(target, cs, js, jt) },
                            (false, true) => kernels::add_outer_lower(target, cs, js, jt),
                            (false, false) => kernels::add_outer(target, cs, js, jt),
                        }
                    }
                }
            }
        }
        acc.eval_ns += t_eval.elapsed().as_nanos() as u64;
        // Damp and invert V.
        let mut dp = Vector3::zeros();
        if let Some(rad) = pass.radius {
            for a in 0..3 {
                dp[a] = v[(a, a)].clamp(DIAG_MIN, DIAG_MAX) / rad;
                v[(a, a)] += dp[a];
            }
        }
        let vinv = match v.try_inverse() {
            Some(m) if m.iter().all(|e| e.is_finite()) && v.determinant() > 0.0 => m,
            _ => {
                acc.singular_point = Some(pblock);
                Matrix3::zeros()
            }
        };
        // Z = W V⁻¹ (column-major, so that a column segment of a block pair is three
        // contiguous runs), rhs −= W V⁻¹ gp.
        let vg = vinv * gp;
        let mut z = std::mem::take(&mut acc.z);
        z.clear();
        z.resize(3 * ld, 0.0);
        let (w0, rest) = st.w.split_at(ld);
        let (w1, w2) = rest.split_at(ld);
        {
            let (z0, rest) = z.split_at_mut(ld);
            let (z1, z2) = rest.split_at_mut(ld);
            for l in 0..ld {
                let (a, b, c) = (w0[l], w1[l], w2[l]);
                z0[l] = a * vinv[(0, 0)] + b * vinv[(1, 0)] + c * vinv[(2, 0)];
                z1[l] = a * vinv[(0, 1)] + b * vinv[(1, 1)] + c * vinv[(2, 1)];
                z2[l] = a * vinv[(0, 2)] + b * vinv[(1, 2)] + c * vinv[(2, 2)];
            }
        }
        let (z0, rest) = z.split_at(ld);
        let (z1, z2) = rest.split_at(ld);
        // S −= Z Wᵀ, block pair by block pair, one contiguous column segment at a time.
        let (zs, ws) = ([z0, z1, z2], [w0, w1, w2]);
        match st.block_dim {
            6 => self.schur_uniform::<6, WIDE>(&st.reduced, &st.pairs, zs, ws, &vg, acc),
            9 => self.schur_uniform::<9, WIDE>(&st.reduced, &st.pairs, zs, ws, &vg, acc),
            _ => self.schur_general::<WIDE>(st, zs, ws, &vg, acc),
        }
        acc.z = z;
        st.vinv = vinv;
        st.gp = gp;
        st.dp = dp;
    }

    /// `rhs −= W V⁻¹ gp` and `S −= Z Wᵀ` of [`Solver::assemble_point`], block pair by block
    /// pair, for blocks of any dimensions.
    #[inline(always)]
    fn schur_general<const WIDE: bool>(
        &self,
        st: &PointState,
        z: [&[f64]; 3],
        w: [&[f64]; 3],
        vg: &Vector3<f64>,
        acc: &mut Accumulator,
    ) {
        let dims = self.problem.param_dims();
        for li in 0..st.reduced.len() {
            let (oi, di) = (st.local_offsets[li], dims[self.reduced_blocks[st.reduced[li]]]);
            let o = self.reduced_offsets[st.reduced[li]];
            for r in 0..di {
                let l = oi + r;
                acc.rhs[o + r] -= w[0][l] * vg[0] + w[1][l] * vg[1] + w[2][l] * vg[2];
            }
            let zi = [&z[0][oi..oi + di], &z[1][oi..oi + di], &z[2][oi..oi + di]];
            for lj in 0..=li {
                let (oj, dj) = (st.local_offsets[lj], dims[self.reduced_blocks[st.reduced[lj]]]);
                let cs = self.pair_col_starts.of(st.pairs[li * (li + 1) / 2 + lj]);
                let wj = [&w[0][oj..oj + dj], &w[1][oj..oj + dj], &w[2][oj..oj + dj]];
                sub_pair::<WIDE>(&mut acc.values, cs, zi, wj, li == lj);
            }
        }
    }

    /// `rhs −= W V⁻¹ gp` and `S −= Z Wᵀ` of [`Solver::assemble_point`] for a point whose
    /// reduced blocks all have `D` scalars (ISO exposures, BAL cameras): the general loop's
    /// operations in its order, at compile-time sizes.
    #[inline(always)]
    fn schur_uniform<const D: usize, const WIDE: bool>(
        &self,
        reduced: &[usize],
        pairs: &[usize],
        z: [&[f64]; 3],
        w: [&[f64]; 3],
        vg: &Vector3<f64>,
        acc: &mut Accumulator,
    ) {
        let mut pi = 0;
        for (li, &ri) in reduced.iter().enumerate() {
            let oi = li * D;
            let o = self.reduced_offsets[ri];
            let rhs: &mut [f64; D] = (&mut acc.rhs[o..o + D]).try_into().expect("block rows");
            let wi: [&[f64; D]; 3] = w.map(|wk| wk[oi..oi + D].try_into().expect("block rows"));
            let vg = [vg[0], vg[1], vg[2]];
            if WIDE {
                // SAFETY: only the wide copy of the assembly passes WIDE, where the CPU has it.
                unsafe { kernels::wide::sub_combination(rhs, wi, vg) }
            } else {
                kernels::sub_combination(rhs, wi, vg)
            }
            let zi: [&[f64; D]; 3] = z.map(|zk| zk[oi..oi + D].try_into().expect("block rows"));
            for lj in 0..li {
                let oj = lj * D;
                let cs: &[usize; D] = self.pair_col_starts.of(pairs[pi]).try_into().expect("block columns");
                pi += 1;
                let wj: [&[f64; D]; 3] = w.map(|wk| wk[oj..oj + D].try_into().expect("block rows"));
                if WIDE {
                    // SAFETY: only the wide copy of the assembly passes WIDE, where the CPU has it.
                    unsafe { kernels::wide::sub_rank3_square(&mut acc.values, cs, zi, wj) }
                } else {
                    kernels::sub_rank3_square(&mut acc.values, cs, zi, wj)
                }
            }
            // The diagonal block last (lj = li), as the pairs are listed.
            let cs = self.pair_col_starts.of(pairs[pi]);
            pi += 1;
            sub_pair::<WIDE>(&mut acc.values, cs, zi.map(|zk| &zk[..]), wi.map(|wk| &wk[..]), true);
        }
    }

    /// What [`Solver::assemble_point`]'s general loops do for one residual of two rows (an
    /// image observation) on its point and a single reduced block of `D` scalars (an ISO
    /// exposure, its mounting folded; a BAL camera), the common case, at compile-time sizes:
    /// `V`, `gp`, the block's rows of `W`, its gradient, damping diagonal and `U`, with the
    /// same operations in the same order (the same bits).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn add_image_residual<const D: usize, const WIDE: bool>(
        &self,
        w: &mut [f64],
        (reduced, pairs, ld): (&[usize], &[usize], usize),
        s: Seg,
        pcol: usize,
        width: usize,
        v: &mut Matrix3<f64>,
        gp: &mut Vector3<f64>,
        acc: &mut Accumulator,
    ) {
        let (r0, r1) = acc.jac[..2 * width].split_at(width);
        let (e0, e1) = (acc.r[0], acc.r[1]);
        let p0: [f64; 3] = r0[pcol..pcol + 3].try_into().expect("point columns");
        let p1: [f64; 3] = r1[pcol..pcol + 3].try_into().expect("point columns");
        for (p, e) in [(&p0, e0), (&p1, e1)] {
            for a in 0..3 {
                gp[a] -= p[a] * e;
                for b in 0..3 {
                    v[(a, b)] += p[a] * p[b];
                }
            }
        }
        let c = s.col as usize;
        // Copied out of the Jacobian buffer: as references into it, the updates of `W`, the
        // gradient and the diagonal below compiled to scalar code (a store to them might have
        // changed the rows, for all the compiler could tell).
        let j0: [f64; D] = r0[c..c + D].try_into().expect("block columns");
        let j1: [f64; D] = r1[c..c + D].try_into().expect("block columns");
        let o = s.local_offset as usize;
        let (w0, rest) = w[o..].split_at_mut(ld);
        let (w1, w2) = rest.split_at_mut(ld);
        let wk: [&mut [f64; D]; 3] = [w0, w1, w2].map(|wk| (&mut wk[..D]).try_into().expect("W rows"));
        let sl = s.local as usize;
        let ro = self.reduced_offsets[reduced[sl]];
        let grad: &mut [f64; D] = (&mut acc.grad[ro..ro + D]).try_into().expect("gradient");
        let rhs: &mut [f64; D] = (&mut acc.rhs[ro..ro + D]).try_into().expect("right-hand side");
        let diag: &mut [f64; D] = (&mut acc.diag[ro..ro + D]).try_into().expect("diagonal");
        let (js, ps) = ([&j0, &j1], [p0, p1]);
        if WIDE {
            // SAFETY: only the wide copy of the assembly passes WIDE, where the CPU has it.
            unsafe { kernels::wide::image_rows(wk, grad, rhs, diag, js, ps, [e0, e1]) }
        } else {
            kernels::image_rows(wk, grad, rhs, diag, js, ps, [e0, e1])
        }
        let ucs = self.u_col_starts.of(reduced[sl]);
        let (target, cs): (&mut [f64], &[usize]) = if !ucs.is_empty() {
            (&mut acc.u, ucs)
        } else {
            (&mut acc.values, self.pair_col_starts.of(pairs[sl * (sl + 1) / 2 + sl]))
        };
        let js = [&j0[..], &j1[..]];
        if WIDE {
            // SAFETY: only the wide copy of the assembly passes WIDE, where the CPU has it.
            unsafe { kernels::wide::add_rank2_lower(target, cs, js, js) }
        } else {
            kernels::add_rank2_lower(target, cs, js, js)
        }
    }

    /// Builds the damped reduced system at `x` into `self.accs[0]`. `radius = None` means no
    /// damping.
    fn assemble(&mut self, x: &Params, radius: Option<f64>, huber_k: Option<f64>) -> AssemblyTimes {
        let t_start = Instant::now();
        let nnz = self.nnz;
        let nr = self.reduced_dim;
        let dims = self.problem.param_dims();
        let rbs = self.problem.residual_blocks();
        let mut points = std::mem::take(&mut self.points);
        // One accumulator per thread over contiguous chunks: an accumulator holds a full copy of
        // the reduced system, so their number must not follow rayon's adaptive splitting. They
        // are kept between iterations and zeroed by their workers.
        let threads = rayon::current_num_threads().max(1);
        let chunk = points.len().div_ceil(threads).max(1);
        let tasks = points.len().div_ceil(chunk).max(1);
        let mut accs = std::mem::take(&mut self.accs);
        accs.truncate(tasks);
        while accs.len() < tasks {
            accs.push(Accumulator::new(nnz, nr, self.u_len));
        }
        if points.is_empty() {
            accs[0].reset();
        }
        let this = &*self;
        let wide = simd::wide_available();
        points.par_chunks_mut(chunk).zip(accs.par_iter_mut()).enumerate().for_each(|(ci, (states, acc))| {
            let t = Instant::now();
            acc.reset();
            let pass = PointPass { x, radius, huber_k, first: ci * chunk };
            if wide {
                // SAFETY: `wide_available` checked that this CPU has the features.
                unsafe { this.assemble_points_wide(&pass, states, acc) }
            } else {
                this.assemble_points(&pass, states, acc);
            }
            acc.busy_ns = t.elapsed().as_nanos() as u64;
        });
        let t_merge = Instant::now();
        let parallel_ms = (t_merge - t_start).as_secs_f64() * 1e3;
        let (eval_ns, busy_ns) = accs.iter().fold((0u64, 0u64), |(e, b), a| (e + a.eval_ns, b + a.busy_ns));
        {
            let (first, rest) = accs.split_at_mut(1);
            let first = &mut first[0];
            add_into(&mut first.values, &rest.iter().map(|a| &a.values[..]).collect::<Vec<_>>());
            for o in rest.iter() {
                for (a, b) in first.u.iter_mut().zip(&o.u) {
                    *a += b;
                }
                for (a, b) in first.rhs.iter_mut().zip(&o.rhs) {
                    *a += b;
                }
                for (a, b) in first.grad.iter_mut().zip(&o.grad) {
                    *a += b;
                }
                for (a, b) in first.diag.iter_mut().zip(&o.diag) {
                    *a += b;
                }
                first.cost += o.cost;
                first.bad_block = first.bad_block.or(o.bad_block);
                first.singular_point = first.singular_point.or(o.singular_point);
            }
        }
        let merge_ms = t_merge.elapsed().as_secs_f64() * 1e3;
        self.points = points;
        let t_free = Instant::now();
        let acc = &mut accs[0];
        if !self.links.is_empty() {
            let problem = self.problem;
            // The links of one base and tag together (one frame's lever arm and boresight).
            let mut groups: Vec<(&[DerivedLink], &mut [Vec<f64>])> = Vec::new();
            let mut factors = &mut self.link_factors[..];
            for group in self.problem_links.chunk_by(|p, q| (p.base, p.tag) == (q.base, q.tag)) {
                let (head, tail) = std::mem::take(&mut factors).split_at_mut(group.len());
                groups.push((group, head));
                factors = tail;
            }
            groups.into_par_iter().for_each(|(group, fs)| {
                for (a, l) in fs.iter_mut().zip(group) {
                    a.clear();
                    a.resize(dims[l.base] * dims[l.derived], 0.0);
                }
                problem.derived_factors(group, x, fs);
            });
            self.add_base_u(acc);
            self.fold_derived(acc);
        }
        // Residual blocks without a point (ISO: two POS records per image, and the priors),
        // through one scratch system reused from block to block.
        let (mut local, mut lg, mut segs) = (Vec::new(), Vec::new(), Vec::new());
        for f in &self.frees {
            let k = f.residual;
            if !self.eval_block(k, x, huber_k, acc, false) {
                acc.bad_block = Some(k);
                continue;
            }
            let rb = &rbs[k];
            if let ([b], true) = (&rb.params[..], rb.dim <= 3) {
                match dims[*b] {
                    6 => {
                        self.add_free_block::<6>(f, rb.dim, acc);
                        continue;
                    }
                    3 => {
                        self.add_free_block::<3>(f, rb.dim, acc);
                        continue;
                    }
                    _ => {}
                }
            }
            let width = self.jac_widths[k];
            let ld = f.local_dim;
            local.clear();
            local.resize(ld * ld, 0.0);
            lg.clear();
            lg.resize(ld, 0.0);
            segs.clear();
            let mut col = 0;
            for &b in &rb.params {
                let r = self.reduced_of_block[b].unwrap();
                let li = f.reduced.binary_search(&r).unwrap();
                segs.push((col, f.local_offsets[li], dims[b]));
                col += dims[b];
            }
            for row in 0..rb.dim {
                let jr = &acc.jac[row * width..(row + 1) * width];
                for s in &segs {
                    for i in 0..s.2 {
                        lg[s.1 + i] -= jr[s.0 + i] * acc.r[row];
                        for t in &segs {
                            for j in 0..t.2 {
                                local[(s.1 + i) * ld + t.1 + j] += jr[s.0 + i] * jr[t.0 + j];
                            }
                        }
                    }
                }
            }
            for (li, &r) in f.reduced.iter().enumerate() {
                let o = self.reduced_offsets[r];
                for c in 0..dims[self.reduced_blocks[r]] {
                    let l = f.local_offsets[li] + c;
                    acc.grad[o + c] += lg[l];
                    acc.rhs[o + c] += lg[l];
                    acc.diag[o + c] += local[l * ld + l];
                }
            }
            self.scatter(&mut acc.values, &f.reduced, &f.local_offsets, &f.pairs, &local, ld);
        }
        if let Some(rad) = radius {
            for c in 0..nr {
                let d = acc.diag[c].clamp(DIAG_MIN, DIAG_MAX) / rad;
                acc.values[self.diag_value_index[c]] += d;
            }
        }
        self.accs = accs;
        // The parallel section's wall time, shared in proportion to the workers' time.
        let eval_share = if busy_ns > 0 { eval_ns as f64 / busy_ns as f64 } else { 0.0 };
        AssemblyTimes {
            evaluation_ms: parallel_ms * eval_share + t_free.elapsed().as_secs_f64() * 1e3,
            schur_ms: parallel_ms * (1.0 - eval_share),
            merge_ms,
        }
    }

    /// What [`Solver::assemble`]'s loop over the residuals without a point does for one on a
    /// single block of `D` unknowns with at most three rows (ISO's POS records in Method 2, the
    /// mounting's priors; its residual and Jacobian in `acc`): its `JᵀJ`, gradient and damping
    /// diagonal, at compile-time sizes, with the same operations in the same order (the same
    /// bits).
    #[inline(always)]
    fn add_free_block<const D: usize>(&self, f: &FreeState, rows: usize, acc: &mut Accumulator) {
        let mut local = [[0.0f64; D]; D];
        let mut lg = [0.0f64; D];
        for row in 0..rows {
            let jr: &[f64; D] = acc.jac[row * D..(row + 1) * D].try_into().expect("one block's columns");
            let e = acc.r[row];
            for i in 0..D {
                lg[i] -= jr[i] * e;
                for j in 0..D {
                    local[i][j] += jr[i] * jr[j];
                }
            }
        }
        let o = self.reduced_offsets[f.reduced[0]];
        for c in 0..D {
            acc.grad[o + c] += lg[c];
            acc.rhs[o + c] += lg[c];
            acc.diag[o + c] += local[c][c];
        }
        let cs = self.pair_col_starts.of(f.pairs[0]);
        for c in 0..D {
            for (r, row) in local.iter().enumerate().skip(c) {
                acc.values[cs[c] + r - c] += row[c];
            }
        }
    }

    /// The bases' `U` (their residuals with a point, summed apart in `acc.u`) into their
    /// diagonal blocks of `S`, and the derived blocks' damping diagonal from it: a residual's
    /// derived columns are its base's times the link's factor `A`, so their `Σ diag(JᵀJ)` is
    /// `diag(Aᵀ U A)`, summed over the links.
    fn add_base_u(&self, acc: &mut Accumulator) {
        let dims = self.problem.param_dims();
        for r in 0..self.u_col_starts.len() {
            let ucs = self.u_col_starts.of(r);
            let (o, d) = (self.reduced_offsets[r], ucs.len());
            for (c, &uc) in ucs.iter().enumerate() {
                let at = self.diag_value_index[o + c];
                for (v, u) in acc.values[at..at + d - c].iter_mut().zip(&acc.u[uc..uc + d - c]) {
                    *v += u;
                }
            }
        }
        for (link, a) in self.links.iter().zip(&self.link_factors) {
            let ucs = self.u_col_starts.of(link.base);
            let (db, dd) = (ucs.len(), dims[self.reduced_blocks[link.derived]]);
            // U's (p, q) entry from its lower triangle.
            let u = |p: usize, q: usize| if p >= q { acc.u[ucs[q] + p - q] } else { acc.u[ucs[p] + q - p] };
            let o = self.reduced_offsets[link.derived];
            for i in 0..dd {
                let mut s = 0.0;
                for p in 0..db {
                    let mut up = 0.0;
                    for q in 0..db {
                        up += u(p, q) * a[q * dd + i];
                    }
                    s += a[p * dd + i] * up;
                }
                acc.diag[o + i] += s;
            }
        }
    }

    /// The derived rows of the point-eliminated system from the bases' (see
    /// [`Problem::derived_links`]): with `T` the map from all reduced unknowns to the bases'
    /// (`δ_base = δ_b + Σ A δ_d`), `S = Tᵀ S_base T` and `rhs = Tᵀ rhs_base`, the gradient
    /// likewise. Runs on the image residuals' sum, before the residuals without a point add
    /// theirs. The damping's diagonal of the derived blocks was summed per observation.
    fn fold_derived(&self, acc: &mut Accumulator) {
        if simd::wide_available() {
            // SAFETY: `wide_available` checked that this CPU has the features.
            unsafe { self.fold_derived_wide(acc) }
        } else {
            self.fold_derived_in::<false>(acc)
        }
    }

    /// [`Solver::fold_derived`] compiled for AVX2 (no FMA: the plain copy's bits).
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
    unsafe fn fold_derived_wide(&self, acc: &mut Accumulator) {
        self.fold_derived_in::<true>(acc)
    }

    #[inline(always)]
    fn fold_derived_in<const WIDE: bool>(&self, acc: &mut Accumulator) {
        let dims = self.problem.param_dims();
        let dim = |r: usize| dims[self.reduced_blocks[r]];
        let n = self.reduced_dim;
        // Y_d = Σ_f A_fdᵀ S_base[f, ·]: dim(d) rows of n per derived block, all of them held
        // column by column (`slots` values per reduced column, derived block d's rows at slots
        // `slot_of[d]..`), so that a pair's contribution is one run per column, not one per
        // derived row.
        let mut slot_of = vec![usize::MAX; self.reduced_blocks.len()];
        let mut links_of_derived = vec![Vec::new(); self.reduced_blocks.len()];
        let mut slots = 0;
        for (r, &d) in self.is_derived.iter().enumerate() {
            if d {
                slot_of[r] = slots;
                slots += dim(r);
            }
        }
        for (l, link) in self.links.iter().enumerate() {
            links_of_derived[link.derived].push(l);
        }
        // Y_d[i, o] (derived row i of block d, reduced column o).
        let at = |d: usize, i: usize, o: usize| o * slots + slot_of[d] + i;
        let mut y = std::mem::take(&mut acc.fold_panels);
        y.clear();
        y.resize(slots * n, 0.0);
        // The common shape at sizes known to the compiler: a base of six unknowns whose links
        // have six derived columns in all, in consecutive slots (an exposure and its camera's
        // lever arm and boresight), their factors side by side.
        let sixes: Vec<Option<SixFold>> = (0..self.reduced_blocks.len())
            .map(|r| {
                let links = &self.links_of_base[r];
                let width: usize = links.iter().map(|&l| dim(self.links[l].derived)).sum();
                if links.is_empty() || dim(r) != 6 || width != 6 {
                    return None;
                }
                let slot = slot_of[self.links[links[0]].derived];
                let (mut a, mut c) = ([[0.0; 6]; 6], 0);
                for &l in links {
                    let (d, af) = (self.links[l].derived, &self.link_factors[l]);
                    if slot_of[d] != slot + c {
                        return None;
                    }
                    let dd = dim(d);
                    for k in 0..dd {
                        for (i, ai) in a.iter_mut().enumerate() {
                            ai[c + k] = af[i * dd + k];
                        }
                    }
                    c += dd;
                }
                Some(SixFold { a, slot })
            })
            .collect();
        // A pair's block row-major and column-major, at most 16 × 16.
        let (mut b_rm, mut b_cm) = ([0.0; 256], [0.0; 256]);
        let mut derived_columns = Vec::new();
        // Column block by column block in storage order. When column b is done, Y_d[:, b] is:
        // it receives from the pairs (a ≥ b) of this column and (b, c < b) of earlier ones. Its
        // values go at once into the derived rows of the same column, still in cache.
        for column in self.pairs_in_storage_order.chunk_by(|&p, &q| self.pair_blocks[p].1 == self.pair_blocks[q].1) {
            let b = self.pair_blocks[column[0]].1;
            if self.is_derived[b] {
                derived_columns.push(column);
                continue;
            }
            let (db, ob) = (dim(b), self.reduced_offsets[b]);
            for &pi in column {
                let a = self.pair_blocks[pi].0;
                if self.is_derived[a] || (self.links_of_base[a].is_empty() && self.links_of_base[b].is_empty()) {
                    continue;
                }
                let (da, oa) = (dim(a), self.reduced_offsets[a]);
                let cs = self.pair_col_starts.of(pi);
                if let (6, 6) = (da, db) {
                    // The block's columns, whole (the diagonal pair stores its lower part).
                    let mut cols = [[0.0; 6]; 6];
                    for (j, col) in cols.iter_mut().enumerate() {
                        if a != b {
                            col.copy_from_slice(&acc.values[cs[j]..cs[j] + 6]);
                        } else {
                            for i in 0..6 {
                                col[i] = if i >= j { acc.values[cs[j] + i - j] } else { acc.values[cs[i] + j - i] };
                            }
                        }
                    }
                    let (fast_a, fast_b) = (&sixes[a], if a != b { &sixes[b] } else { &None });
                    // SAFETY (WIDE): only the wide copy, which runs where the CPU has it.
                    if let Some(SixFold { a: fa, slot }) = fast_a {
                        let t = if WIDE {
                            unsafe { kernels::wide::fold_six_columns(fa, &cols) }
                        } else {
                            kernels::fold_six_columns(fa, &cols)
                        };
                        add_six_columns(&mut y, slots, *slot, ob, &t);
                    }
                    if let Some(SixFold { a: fb, slot }) = fast_b {
                        let t = if WIDE {
                            unsafe { kernels::wide::fold_six_rows(fb, &cols) }
                        } else {
                            kernels::fold_six_rows(fb, &cols)
                        };
                        add_six_columns(&mut y, slots, *slot, oa, &t);
                    }
                    let slow_a = fast_a.is_none() && !self.links_of_base[a].is_empty();
                    let slow_b = a != b && fast_b.is_none() && !self.links_of_base[b].is_empty();
                    if !slow_a && !slow_b {
                        continue;
                    }
                }
                if a != b {
                    for j in 0..db {
                        let col = &acc.values[cs[j]..cs[j] + da];
                        b_cm[j * da..(j + 1) * da].copy_from_slice(col);
                        for (i, &v) in col.iter().enumerate() {
                            b_rm[i * db + j] = v;
                        }
                    }
                } else {
                    // The diagonal pair stores its lower part only: mirror it (symmetric, so
                    // row-major is column-major; only the first direction runs below).
                    for j in 0..db {
                        for i in j..da {
                            let v = acc.values[cs[j] + i - j];
                            b_rm[i * db + j] = v;
                            b_rm[j * db + i] = v;
                        }
                    }
                }
                let six = (da, db) == (6, 6);
                for &l in self.links_of_base[a].iter().filter(|_| !(six && sixes[a].is_some())) {
                    let d = self.links[l].derived;
                    add_at_b(&mut y[at(d, 0, ob)..], slots, &self.link_factors[l], &b_rm, (da, db, dim(d)));
                }
                if a != b {
                    for &l in self.links_of_base[b].iter().filter(|_| !(six && sixes[b].is_some())) {
                        let d = self.links[l].derived;
                        add_at_b(&mut y[at(d, 0, oa)..], slots, &self.link_factors[l], &b_cm, (db, da, dim(d)));
                    }
                }
            }
            // S[d, b] = Y_d[:, b].
            for &pi in column {
                let d = self.pair_blocks[pi].0;
                if self.is_derived[d] {
                    let cs = self.pair_col_starts.of(pi);
                    for j in 0..db {
                        for i in 0..dim(d) {
                            acc.values[cs[j] + i] += y[at(d, i, ob + j)];
                        }
                    }
                }
            }
        }
        // The derived columns, now that every Y_d is complete: S[g, d] = Y_d[:, g]ᵀ for a
        // block g after d, S[d', d] = Σ_f Y_d'[:, f] A_fd.
        for column in derived_columns {
            let d = self.pair_blocks[column[0]].1;
            let dd = dim(d);
            for &pi in column {
                let a = self.pair_blocks[pi].0;
                let (cs, da) = (self.pair_col_starts.of(pi), dim(a));
                if !self.is_derived[a] {
                    let oa = self.reduced_offsets[a];
                    for j in 0..dd {
                        for i in 0..da {
                            acc.values[cs[j] + i] += y[at(d, j, oa + i)];
                        }
                    }
                    continue;
                }
                let mut m = [0.0; 256];
                for &l in &links_of_derived[d] {
                    let (f, af) = (self.links[l].base, &self.link_factors[l]);
                    let of = self.reduced_offsets[f];
                    for i in 0..da {
                        for k in 0..dim(f) {
                            let yik = y[at(a, i, of + k)];
                            for j in 0..dd {
                                m[i * dd + j] += yik * af[k * dd + j];
                            }
                        }
                    }
                }
                for j in 0..dd {
                    let first = if a == d { j } else { 0 };
                    for i in first..da {
                        acc.values[cs[j] + i - first] += m[i * dd + j];
                    }
                }
            }
        }
        for (l, link) in self.links.iter().enumerate() {
            let (af, dd) = (&self.link_factors[l], dim(link.derived));
            let (of, od) = (self.reduced_offsets[link.base], self.reduced_offsets[link.derived]);
            for k in 0..dd {
                let (mut g, mut r) = (0.0, 0.0);
                for i in 0..dim(link.base) {
                    g += af[i * dd + k] * acc.grad[of + i];
                    r += af[i * dd + k] * acc.rhs[of + i];
                }
                acc.grad[od + k] += g;
                acc.rhs[od + k] += r;
            }
        }
        acc.fold_panels = y;
    }

    /// `T δ`: the reduced step in the bases' unknowns (`δ_b + Σ A δ_d` on every base, see
    /// [`Solver::fold_derived`]), which is what the points' `W` couple with.
    fn step_on_bases(&self, dr: &[f64]) -> Vec<f64> {
        let dims = self.problem.param_dims();
        let mut out = dr.to_vec();
        for (l, link) in self.links.iter().enumerate() {
            let (af, dd) = (&self.link_factors[l], dims[self.reduced_blocks[link.derived]]);
            let (of, od) = (self.reduced_offsets[link.base], self.reduced_offsets[link.derived]);
            for i in 0..dims[self.reduced_blocks[link.base]] {
                out[of + i] += (0..dd).map(|k| af[i * dd + k] * dr[od + k]).sum::<f64>();
            }
        }
        out
    }

    /// Cost `Σ ρ(‖r_k‖²)` (without the ½) at `x`; `None` when non-finite.
    pub fn cost(&self, x: &Params, huber_k: Option<f64>) -> Option<f64> {
        // Fixed chunks summed in order: the same bits whatever the threads and their timing
        // (an adaptive parallel sum regroups the terms from run to run, and a last-bit change
        // of the cost can turn an LM step's acceptance).
        const CHUNK: usize = 512;
        let n = self.problem.residual_blocks().len();
        let wide = simd::wide_available();
        let partial: Vec<f64> = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .map(|ci| {
                let ks = ci * CHUNK..n.min((ci + 1) * CHUNK);
                if wide {
                    // SAFETY: `wide_available` checked that this CPU has the features.
                    unsafe { self.cost_of_wide(ks, x, huber_k) }
                } else {
                    self.cost_of(ks, x, huber_k)
                }
            })
            .collect();
        let c: f64 = partial.iter().sum();
        c.is_finite().then_some(c)
    }

    /// [`Solver::cost_of`] compiled for the wider vector units, as the assembly's wide copy
    /// (the same operations, the same bits).
    ///
    /// # Safety
    /// The CPU must have the features ([`simd::wide_available`]).
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
    unsafe fn cost_of_wide(&self, ks: std::ops::Range<usize>, x: &Params, huber_k: Option<f64>) -> f64 {
        self.cost_of_in(ks, x, huber_k)
    }

    fn cost_of(&self, ks: std::ops::Range<usize>, x: &Params, huber_k: Option<f64>) -> f64 {
        self.cost_of_in(ks, x, huber_k)
    }

    /// The cost of residual blocks `ks`, summed in order.
    #[inline(always)]
    fn cost_of_in(&self, ks: std::ops::Range<usize>, x: &Params, huber_k: Option<f64>) -> f64 {
        let rbs = self.problem.residual_blocks();
        let mut r = Vec::new();
        let mut c = 0.0;
        for k in ks {
            r.clear();
            r.resize(rbs[k].dim, 0.0);
            self.problem.residual(k, x, &mut r);
            let s: f64 = r.iter().map(|v| v * v).sum();
            c += huber(s, if rbs[k].robust { huber_k } else { None }).1;
        }
        c
    }

    /// Applies the reduced step `dr` and back-substitutes point steps into `x_new`.
    fn apply_step(&mut self, x: &Params, dr: &[f64], x_new: &mut Params) {
        x_new.values.copy_from_slice(&x.values);
        for (r, &b) in self.reduced_blocks.iter().enumerate() {
            let o = self.reduced_offsets[r];
            let n = x_new.block(b).len();
            self.problem.retract(b, x_new.block_mut(b), &dr[o..o + n]);
        }
        let dims = self.problem.param_dims();
        let on_bases = (!self.links.is_empty()).then(|| self.step_on_bases(dr));
        let dr = on_bases.as_deref().unwrap_or(dr);
        let (reduced_blocks, reduced_offsets) = (&self.reduced_blocks, &self.reduced_offsets);
        self.points.par_iter_mut().for_each(|st| {
            // δp = V⁻¹ (gp − Wᵀ δr)
            let mut rhs = st.gp;
            for (li, &r) in st.reduced.iter().enumerate() {
                let o = reduced_offsets[r];
                for c in 0..dims[reduced_blocks[r]] {
                    let l = st.local_offsets[li] + c;
                    rhs -= st.w_row(l) * dr[o + c];
                }
            }
            st.step = st.vinv * rhs;
        });
        for (p, st) in self.points.iter().enumerate() {
            let b = self.point_blocks[p];
            let blk = x_new.block_mut(b);
            for a in 0..3 {
                blk[a] += st.step[a];
            }
        }
    }

    /// The iterative solve's preconditioner layout ([`BlockJacobi`]): each reduced block's
    /// scalars, and the global scalars: the blocks without a [`Problem::block_positions`]
    /// position (mounting, interior orientation, GNSS shifts), up to [`MAX_GLOBAL_SCALARS`],
    /// where the other blocks have one (a problem without positions, such as BAL, has no
    /// globals: every block is a block of its own).
    fn pcg_layout(&self) -> (Vec<Vec<usize>>, Vec<usize>) {
        let dims = self.problem.param_dims();
        let positions = self.problem.block_positions();
        let scalars = |r: usize| self.reduced_offsets[r]..self.reduced_offsets[r] + dims[self.reduced_blocks[r]];
        let placed = |r: usize| positions.get(self.reduced_blocks[r]).copied().flatten().is_some();
        let any_placed = (0..self.reduced_blocks.len()).any(placed);
        let (mut blocks, mut global) = (Vec::new(), Vec::new());
        for r in 0..self.reduced_blocks.len() {
            if any_placed && !placed(r) && global.len() + dims[self.reduced_blocks[r]] <= MAX_GLOBAL_SCALARS {
                global.extend(scalars(r));
            } else {
                blocks.push(scalars(r).collect());
            }
        }
        (blocks, global)
    }

    /// Iterative Schur: solves `S δr = b` (`b` in `dr`, overwritten by `δr`) by PCG on the
    /// assembled `S` of `self.accs[0]`, block-Jacobi preconditioned with the global blocks
    /// deflated ([`BlockJacobi`], [`pcg_deflated`]), to the forcing `eta`
    /// ([`SolverOptions::eta`]). Returns the CG iterations and the preconditioner's and the
    /// CG's time (ms); `residual` receives `b − S δr`.
    fn pcg_solve(
        &mut self,
        dr: &mut [f64],
        residual: &mut Vec<f64>,
        eta: f64,
        max_iter: usize,
        matrix: CgMatrix,
    ) -> Result<(usize, f64, f64), SolveError> {
        let t = Instant::now();
        if self.pcg_setup.is_none() {
            let (blocks, global) = self.pcg_layout();
            let (col_ptr, row_idx) = self.chol.pattern();
            // The reduced blocks' scalar ranges (`BlockMatvec::new` checks the pattern on them).
            let mut starts: Vec<usize> = self.reduced_offsets.clone();
            starts.push(self.reduced_dim);
            starts.sort_unstable();
            let threads = rayon::current_num_threads();
            let matvec = match BlockMatvec::new(col_ptr, row_idx, &starts, threads) {
                Some(m) => Matvec::Blocks(m),
                None => Matvec::Runs(SymMatvec::new(self.reduced_dim, col_ptr, row_idx, threads)),
            };
            self.pcg_setup = Some(PcgSetup { blocks, global, matvec });
        }
        let setup = self.pcg_setup.as_mut().expect("made above");
        let values = &self.accs[0].values;
        let (col_ptr, row_idx) = self.chol.pattern();
        let pre = match BlockJacobi::new(self.reduced_dim, col_ptr, row_idx, values, &setup.blocks, &setup.global) {
            Ok(p) => p,
            Err(PcgError::Preconditioner(i)) => {
                return Err(SolveError::Preconditioner { block: self.block_of_reduced_column(i).0 })
            }
            Err(PcgError::Breakdown(_)) => return Err(SolveError::SingularReduced { column: None }),
        };
        let factor_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let b = dr.to_vec();
        // The quadratic-model rule decides; the residual rule only ends a solve that is
        // accurate anyway (‖r‖ ≤ η²‖b‖): at η = 0.1 alone it stopped steps of the BAL-shaped
        // aerial blocks after 2–3 iterations, which then took 3× the LM iterations.
        let stop = PcgStop { r_tol: eta * eta, q_tol: Some(eta), max_iter };
        let its = match &mut setup.matvec {
            Matvec::Blocks(mv) => {
                mv.load(values, matrix == CgMatrix::F32);
                pcg_deflated(|p, q| mv.apply(p, q), &pre, &b, dr, residual, stop)
            }
            Matvec::Runs(mv) => pcg_deflated(|p, q| mv.apply(col_ptr, values, p, q), &pre, &b, dr, residual, stop),
        }
        .map_err(|_| SolveError::SingularReduced { column: None })?;
        Ok((its, factor_ms, t.elapsed().as_secs_f64() * 1e3))
    }

    /// Levenberg–Marquardt from `x` (updated in place).
    pub fn solve(&mut self, x: &mut Params, opts: &SolverOptions) -> Result<SolveSummary, SolveError> {
        self.solve_observed(x, opts, &|_| {})
    }

    /// [`Solver::solve`], calling `on_iteration` after every iteration (a progress display).
    pub fn solve_observed(
        &mut self,
        x: &mut Params,
        opts: &SolverOptions,
        on_iteration: &dyn Fn(&IterationSummary),
    ) -> Result<SolveSummary, SolveError> {
        let huber_k = opts.huber;
        let mut cost = self.cost(x, huber_k).ok_or(SolveError::NonFinite { block: 0 })?;
        let initial_cost = 0.5 * cost;
        let mut radius = opts.initial_trust_radius;
        let mut decrease = 2.0;
        let mut x_new = x.clone();
        let mut iterations = Vec::new();
        let mut termination = format!("maximum of {} iterations reached", opts.max_iterations);
        let mut converged = false;
        let mut gmax0: Option<f64> = None;
        for it in 1..=opts.max_iterations {
            let t0 = Instant::now();
            let times = self.assemble(x, Some(radius), huber_k);
            let acc = &self.accs[0];
            if let Some(k) = acc.bad_block {
                return Err(SolveError::NonFinite { block: k });
            }
            let gmax =
                acc.grad.iter().chain(self.points.iter().flat_map(|p| p.gp.iter())).fold(0.0f64, |m, v| m.max(v.abs()));
            if !opts.fixed_iterations && gmax < opts.gradient_tolerance {
                termination = format!("gradient max-norm {gmax:.3e} below tolerance");
                converged = true;
                break;
            }
            let g0 = *gmax0.get_or_insert(gmax);
            let ts = Instant::now();
            let mut dr = acc.rhs.clone();
            // b − S δr of an inexact solve (zero for the direct one, to rounding).
            let mut cg_residual = Vec::new();
            let mut cg_iterations = 0;
            let (mut factorization_ms, mut reduced_solve_ms) = (0.0, 0.0);
            let solved = match acc.singular_point {
                Some(b) => Err(SolveError::SingularPoint { block: b }),
                None if opts.linear_solver.is_direct() => {
                    let mut f = match self.factor_buf.take() {
                        Some(f) => f,
                        None => CholeskyFactor::empty(&self.chol),
                    };
                    let res = self.chol.refactorize(&self.accs[0].values, &mut f);
                    factorization_ms = ts.elapsed().as_secs_f64() * 1e3;
                    let ok = res.map(|()| {
                        let t = Instant::now();
                        f.solve_in_place(&mut dr);
                        reduced_solve_ms = t.elapsed().as_secs_f64() * 1e3;
                    });
                    self.factor_buf = Some(f);
                    ok.map_err(|e| match e {
                        FactorError::NotPositiveDefinite { index } => SolveError::SingularReduced { column: index },
                        e => SolveError::Factor(e),
                    })
                }
                None => {
                    let eta = match opts.forcing {
                        Forcing::Tightening => opts.eta.min((gmax / g0.max(f64::MIN_POSITIVE)).sqrt()),
                        Forcing::Constant => opts.eta,
                    };
                    let res = self.pcg_solve(&mut dr, &mut cg_residual, eta, opts.max_cg_iterations, opts.cg_matrix);
                    res.map(|(its, f_ms, s_ms)| {
                        cg_iterations = its;
                        factorization_ms = f_ms;
                        reduced_solve_ms = s_ms;
                    })
                }
            };
            let acc = &self.accs[0];
            let mut step_ok = true;
            if let Err(e) = solved {
                if iterations.is_empty() && radius == opts.initial_trust_radius && opts.initial_trust_radius > 1e8 {
                    return Err(e);
                }
                step_ok = false;
            }
            let linear_solve_ms = ts.elapsed().as_secs_f64() * 1e3;
            let mut accepted = false;
            let mut change = 0.0;
            let mut step_norm = 0.0;
            let (mut back_substitution_ms, mut step_cost_ms) = (0.0, 0.0);
            if step_ok {
                // Predicted decrease of ½‖r‖²: ½(δᵀg + δᵀDδ + δrᵀ(b − S δr)), the last term
                // zero for an exact solve (it corrects the model for an inexact one).
                let mut pred = 0.0;
                for c in 0..self.reduced_dim {
                    let d = acc.diag[c].clamp(DIAG_MIN, DIAG_MAX) / radius;
                    pred += dr[c] * acc.grad[c] + d * dr[c] * dr[c];
                }
                pred += dr.iter().zip(&cg_residual).map(|(a, b)| a * b).sum::<f64>();
                let tb = Instant::now();
                self.apply_step(x, &dr, &mut x_new);
                step_norm = x_new.values.iter().zip(&x.values).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
                for st in &self.points {
                    pred += st.step.dot(&st.gp) + st.step.component_mul(&st.dp).dot(&st.step);
                }
                pred *= 0.5;
                let tc = Instant::now();
                back_substitution_ms = (tc - tb).as_secs_f64() * 1e3;
                let new_cost = self.cost(&x_new, huber_k);
                step_cost_ms = tc.elapsed().as_secs_f64() * 1e3;
                if let Some(nc) = new_cost {
                    change = 0.5 * (cost - nc);
                    let rho = if pred > 0.0 { change / pred } else { -1.0 };
                    if rho > 1e-3 {
                        accepted = true;
                        std::mem::swap(x, &mut x_new);
                        let rel = change / (0.5 * cost).max(f64::MIN_POSITIVE);
                        cost = nc;
                        radius /= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
                        radius = radius.min(1e16);
                        decrease = 2.0;
                        if !opts.fixed_iterations && rel < opts.function_tolerance {
                            termination = format!("relative cost change {rel:.3e} below tolerance");
                            converged = true;
                        }
                        let xn = x.values.iter().map(|v| v * v).sum::<f64>().sqrt();
                        if !opts.fixed_iterations
                            && step_norm <= opts.parameter_tolerance * (xn + opts.parameter_tolerance)
                        {
                            termination = format!("step norm {step_norm:.3e} below tolerance");
                            converged = true;
                        }
                    } else if !opts.fixed_iterations && change.abs() <= opts.function_tolerance * 0.5 * cost {
                        // At the minimum the cost of a step differs from the current one by
                        // rounding alone (a rotation's retraction moves its bits even for a zero
                        // step), so rho is noise and every step is rejected until the radius
                        // collapses. A change that small ends the solve whether or not the step
                        // is taken, as Ceres' function tolerance does; x stays where it is.
                        let rel = change.abs() / (0.5 * cost).max(f64::MIN_POSITIVE);
                        termination = format!("relative cost change {rel:.3e} below tolerance (step not taken)");
                        converged = true;
                    }
                }
            }
            if !accepted {
                radius /= decrease;
                decrease *= 2.0;
                if radius < 1e-32 {
                    termination = "trust region collapsed".into();
                    break;
                }
            }
            let s = IterationSummary {
                iteration: it,
                cost: 0.5 * cost,
                cost_change: change,
                gradient_max_norm: gmax,
                step_norm,
                trust_radius: radius,
                accepted,
                iter_ms: t0.elapsed().as_secs_f64() * 1e3,
                linear_solve_ms,
                evaluation_ms: times.evaluation_ms,
                schur_ms: times.schur_ms,
                merge_ms: times.merge_ms,
                factorization_ms,
                reduced_solve_ms,
                back_substitution_ms,
                step_cost_ms,
                cg_iterations,
            };
            if opts.verbose {
                eprintln!(
                    "iter {:3} cost={:.6e} change={:.3e} |g|={:.3e} |dx|={:.3e} radius={:.3e} {} iter_ms={:.3} solve_ms={:.3} {}",
                    s.iteration, s.cost, s.cost_change, s.gradient_max_norm, s.step_norm, s.trust_radius,
                    if accepted { "accept" } else { "reject" }, s.iter_ms, s.linear_solve_ms, s.phases()
                );
            }
            on_iteration(&s);
            iterations.push(s);
            if converged {
                break;
            }
        }
        Ok(SolveSummary { initial_cost, final_cost: 0.5 * cost, iterations, termination, converged })
    }

    /// The undamped reduced normal matrix at `x`, factorised, with the per-point states set
    /// for covariance recovery. Errors name the singular point or reduced column.
    pub fn linearize(&mut self, x: &Params, huber_k: Option<f64>) -> Result<Linearization, SolveError> {
        self.assemble(x, None, huber_k);
        let acc = &self.accs[0];
        if let Some(k) = acc.bad_block {
            return Err(SolveError::NonFinite { block: k });
        }
        if let Some(b) = acc.singular_point {
            return Err(SolveError::SingularPoint { block: b });
        }
        let values = acc.values.clone();
        let factor = self.chol.factorize(&values).map_err(|e| match e {
            FactorError::NotPositiveDefinite { index } => SolveError::SingularReduced { column: index },
            e => SolveError::Factor(e),
        })?;
        Ok(Linearization { values, factor })
    }

    /// The diagonal of the reduced normal matrix held in `values` (any size).
    pub fn reduced_diagonal(&self, values: &[f64]) -> Vec<f64> {
        self.diag_value_index.iter().map(|&i| values[i]).collect()
    }

    /// `S + rel·diag(S)` factorised, `S` the reduced normal matrix in `values`: a positive
    /// semi-definite `S` of any rank factorises, for the rank analysis of large blocks.
    pub fn factorize_shifted(&mut self, values: &[f64], rel: f64) -> Result<CholeskyFactor, SolveError> {
        let mut v = values.to_vec();
        for &i in &self.diag_value_index {
            v[i] += rel * values[i];
        }
        self.chol.factorize(&v).map_err(|e| match e {
            FactorError::NotPositiveDefinite { index } => SolveError::SingularReduced { column: index },
            e => SolveError::Factor(e),
        })
    }

    /// Dense copy of the reduced normal matrix (small problems: rank analysis).
    pub fn dense_reduced(&self, values: &[f64]) -> nalgebra::DMatrix<f64> {
        let n = self.reduced_dim;
        let mut m = nalgebra::DMatrix::zeros(n, n);
        let dims = self.problem.param_dims();
        for (pi, &(a, b)) in self.pair_blocks.iter().enumerate() {
            let (da, db) = (dims[self.reduced_blocks[a]], dims[self.reduced_blocks[b]]);
            let (oa, ob) = (self.reduced_offsets[a], self.reduced_offsets[b]);
            for c in 0..db {
                let base = self.pair_col_starts.of(pi)[c];
                let first = if a == b { c } else { 0 };
                for r in first..da {
                    let v = values[base + r - first];
                    m[(oa + r, ob + c)] = v;
                    m[(ob + c, oa + r)] = v;
                }
            }
        }
        m
    }

    /// Undamped reduced normal matrix assembled at `x` without factorising (rank analysis),
    /// and the diagonal of the normal matrix of the reduced parameters *before* the points were
    /// eliminated (`Σ J²` per column: zero only when no observation depends on the column).
    pub fn normal_values(&mut self, x: &Params) -> Result<(Vec<f64>, Vec<f64>), SolveError> {
        self.assemble(x, None, None);
        let acc = &self.accs[0];
        if let Some(b) = acc.singular_point {
            return Err(SolveError::SingularPoint { block: b });
        }
        Ok((acc.values.clone(), acc.diag.clone()))
    }

    /// Covariance (in units of the whitened residuals, i.e. σ0 = 1) of one point block,
    /// `V⁻¹ + V⁻¹ Wᵀ Q_rr W V⁻¹`, given a function returning columns of `Q_rr = S⁻¹`.
    /// Must follow [`Solver::linearize`].
    pub fn point_covariance(&self, block: usize, qrr: &dyn Fn(usize) -> Vec<f64>) -> Matrix3<f64> {
        let (st, cols, z) = self.point_columns(block);
        let mut q = st.vinv;
        for (i, &ci) in cols.iter().enumerate() {
            let col = qrr(ci);
            for (j, &cj) in cols.iter().enumerate() {
                q += z[j] * z[i].transpose() * col[cj];
            }
        }
        q
    }

    /// A point's state at the last linearisation, the reduced columns it touches and
    /// `Z = V⁻¹ Wᵀ` per column (the pieces of its covariance blocks).
    fn point_columns(&self, block: usize) -> (&PointState, Vec<usize>, Vec<Vector3<f64>>) {
        let st = &self.points[self.point_of_block[block].expect("not a point block")];
        let dims = self.problem.param_dims();
        let mut cols = Vec::with_capacity(st.local_dim);
        for &r in &st.reduced {
            for c in 0..dims[self.reduced_blocks[r]] {
                cols.push(self.reduced_offsets[r] + c);
            }
        }
        let mut w: Vec<Vector3<f64>> = (0..st.local_dim).map(|i| st.w_row(i)).collect();
        // The derived blocks' rows, W_d = Σ_f A_fdᵀ W_f (see `fold_derived`).
        let mut derived: Vec<(usize, Vec<Vector3<f64>>)> = Vec::new();
        for (li, &r) in st.reduced.iter().enumerate() {
            for &l in &self.links_of_base[r] {
                let (d, af) = (self.links[l].derived, &self.link_factors[l]);
                let dd = dims[self.reduced_blocks[d]];
                let at = match derived.iter().position(|e| e.0 == d) {
                    Some(at) => at,
                    None => {
                        derived.push((d, vec![Vector3::zeros(); dd]));
                        derived.len() - 1
                    }
                };
                for k in 0..dd {
                    for i in 0..dims[self.reduced_blocks[r]] {
                        derived[at].1[k] += w[st.local_offsets[li] + i] * af[i * dd + k];
                    }
                }
            }
        }
        derived.sort_by_key(|e| e.0);
        for (d, rows) in derived {
            cols.extend((0..rows.len()).map(|c| self.reduced_offsets[d] + c));
            w.extend(rows);
        }
        let z = w.iter().map(|wr| st.vinv * wr).collect();
        (st, cols, z)
    }

    /// Point covariance from the factorised reduced system, `Q_pp = V⁻¹ + Zᵀ S⁻¹ Z` with
    /// `Z = W V⁻¹` (for large blocks, where `S⁻¹` is not dense): one forward solve of `Z`'s three
    /// columns over the part of the factor they reach ([`CholeskyFactor::inverse_quadratic_form`]).
    pub fn point_covariance_solve(&self, block: usize, lin: &Linearization) -> Matrix3<f64> {
        let (st, cols, z) = self.point_columns(block);
        let b: Vec<[f64; 3]> = z.iter().map(|zl| [zl[0], zl[1], zl[2]]).collect();
        let form = lin.factor.inverse_quadratic_form(&cols, &b);
        st.vinv + Matrix3::from_fn(|a, c| form[a][c])
    }

    /// Cross-covariance `Q_pc = −V⁻¹ Wᵀ Q_rr` of a point with every reduced column it touches
    /// (keyed by reduced column). Must follow [`Solver::linearize`].
    pub fn point_reduced_covariance(
        &self,
        block: usize,
        qrr: &dyn Fn(usize) -> Vec<f64>,
    ) -> HashMap<usize, Vector3<f64>> {
        let (_, cols, z) = self.point_columns(block);
        let mut out = HashMap::with_capacity(cols.len());
        for &c in &cols {
            let col = qrr(c);
            let mut v = Vector3::zeros();
            for (l, &cl) in cols.iter().enumerate() {
                v -= z[l] * col[cl];
            }
            out.insert(c, v);
        }
        out
    }

    /// A point's covariance `Q_pp = V⁻¹ + Z Q_rr Zᵀ` and its cross-covariances
    /// `Q_pc = −Z Q_rr[:, c]` with every reduced column `c` it touches (`Z = V⁻¹ Wᵀ`), from
    /// the entries `q(a, b)` of `Q_rr = S⁻¹` among those columns only: all of them lie in the
    /// pattern of `S`'s Cholesky factor (the point couples its columns in `S`), so a selected
    /// inverse serves as well as a dense one. Must follow [`Solver::linearize`].
    pub fn point_covariance_from_entries(
        &self,
        block: usize,
        q: &dyn Fn(usize, usize) -> f64,
    ) -> (Matrix3<f64>, Vec<(usize, Vector3<f64>)>) {
        let (st, cols, z) = self.point_columns(block);
        // y_i = Σ_l Q_rr[c_i, c_l] z_l: then Q_pc[c_i] = −y_i and Q_pp = V⁻¹ + Σ_i z_i y_iᵀ.
        // Each entry asked for once (Q_rr is symmetric): the lookups are the cost at size.
        let mut ys = vec![Vector3::zeros(); cols.len()];
        for (i, &ci) in cols.iter().enumerate() {
            ys[i] += z[i] * q(ci, ci);
            for (l, &cl) in cols.iter().enumerate().skip(i + 1) {
                let v = q(ci, cl);
                ys[i] += z[l] * v;
                ys[l] += z[i] * v;
            }
        }
        let mut qpp = st.vinv;
        for (zi, yi) in z.iter().zip(&ys) {
            qpp += zi * yi.transpose();
        }
        // Symmetric up to rounding; make it exactly so.
        qpp = 0.5 * (qpp + qpp.transpose());
        (qpp, cols.iter().zip(&ys).map(|(&c, y)| (c, -y)).collect())
    }

    /// Cross-covariance `Q_pm = −Z Q_rr[:, m]` of a point with one reduced column `m`, given that
    /// column of `Q_rr` in full (`col`, any reduced column, touched by the point or not).
    pub fn point_covariance_with_column(&self, block: usize, col: &[f64]) -> Vector3<f64> {
        let (_, cols, z) = self.point_columns(block);
        -cols.iter().zip(&z).fold(Vector3::zeros(), |acc, (&c, zl)| acc + zl * col[c])
    }

    /// `(V⁻¹)` of a point at the last linearisation: its covariance with the reduced
    /// parameters held fixed (used for approximate redundancy numbers).
    pub fn point_conditional_covariance(&self, block: usize) -> Matrix3<f64> {
        self.points[self.point_of_block[block].expect("not a point block")].vinv
    }
}

/// The factorised undamped reduced system at a solution.
pub struct Linearization {
    pub values: Vec<f64>,
    pub factor: CholeskyFactor,
}

impl Linearization {
    /// Column `c` of `S⁻¹`.
    pub fn inverse_column(&self, n: usize, c: usize) -> Vec<f64> {
        let mut e = vec![0.0; n];
        e[c] = 1.0;
        self.factor.solve_in_place(&mut e);
        e
    }
    /// Columns `cols` of `S⁻¹`, column-major.
    pub fn inverse_columns(&self, n: usize, cols: &[usize]) -> Vec<f64> {
        let mut e = vec![0.0; n * cols.len()];
        for (j, &c) in cols.iter().enumerate() {
            e[j * n + c] = 1.0;
        }
        if !cols.is_empty() {
            self.factor.solve_many_in_place(&mut e, cols.len());
        }
        e
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A problem in one unknown `x`: one residual block of `rows` rows from `residual(x, r,
    /// jac)`, and a retraction that lands `retract_bias` beyond every step.
    struct OneUnknown {
        dims: Vec<usize>,
        elim: Vec<bool>,
        blocks: Vec<ResidualBlock>,
        residual: fn(f64, &mut [f64], Option<&mut [f64]>),
        retract_bias: f64,
    }

    impl OneUnknown {
        fn new(rows: usize, residual: fn(f64, &mut [f64], Option<&mut [f64]>), retract_bias: f64) -> Self {
            let blocks = vec![ResidualBlock { dim: rows, params: vec![0], robust: false }];
            Self { dims: vec![1], elim: vec![false], blocks, residual, retract_bias }
        }
    }

    impl Problem for OneUnknown {
        fn param_dims(&self) -> &[usize] {
            &self.dims
        }
        fn eliminated(&self) -> &[bool] {
            &self.elim
        }
        fn residual_blocks(&self) -> &[ResidualBlock] {
            &self.blocks
        }
        fn evaluate(&self, _k: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
            (self.residual)(x.block(0)[0], r, jac)
        }
        fn retract(&self, _b: usize, values: &mut [f64], delta: &[f64]) {
            values[0] += delta[0] + self.retract_bias;
        }
    }

    #[test]
    fn a_failure_after_iterating_leaves_the_last_accepted_state() {
        // `r = x − 10`, whose Jacobian breaks down (NaN) beyond `x = 4`: a model that fails in
        // part of the parameter space, as a collinearity model does when a point crosses a
        // camera's plane.
        let p = OneUnknown::new(
            1,
            |v, r, jac| {
                r[0] = v - 10.0;
                if let Some(j) = jac {
                    j[0] = if v > 4.0 { f64::NAN } else { 1.0 };
                }
            },
            0.0,
        );
        let mut solver = Solver::new(&p).unwrap();
        let mut x = Params::new(&[1]);
        let err = solver.solve(&mut x, &SolverOptions::default()).unwrap_err();
        assert!(matches!(err, SolveError::NonFinite { block: 0 }), "{err}");
        // The first step was accepted (cost 50 → about 0) before the Jacobian broke down there:
        // the state handed back is that step, finite, not the start and not a NaN.
        let v = x.block(0)[0];
        assert!(v.is_finite() && (v - 10.0).abs() < 1e-3, "x = {v}");
    }

    #[test]
    fn the_hilbert_index_walks_the_grid_cell_by_cell() {
        for bits in 1..=5u32 {
            let n = 1u32 << bits;
            let mut at = vec![None; (n * n) as usize];
            for x in 0..n {
                for y in 0..n {
                    let d = hilbert_index(x, y, bits) as usize;
                    assert!(at[d].replace((x, y)).is_none(), "two cells at {d}");
                }
            }
            // Every distance is taken once, and each step moves to a side neighbour.
            let path: Vec<(u32, u32)> = at.into_iter().map(|c| c.unwrap()).collect();
            for w in path.windows(2) {
                assert_eq!(w[0].0.abs_diff(w[1].0) + w[0].1.abs_diff(w[1].1), 1, "{bits} bits: {w:?}");
            }
            assert_eq!(path[0], (0, 0));
        }
    }

    #[test]
    fn the_ground_order_groups_the_points_by_place_and_keeps_ties_in_order() {
        // Frames (blocks 0..4) at the corners of a square; point k's single residual reaches
        // frame `of[k]`; the last point reaches no placed block.
        let positions: Vec<Option<[f64; 2]>> =
            vec![Some([0.0, 0.0]), Some([0.0, 900.0]), Some([900.0, 900.0]), Some([900.0, 0.0]), None];
        let of = [2, 0, 3, 2, 1, 0, 3, 1, 2, 4];
        let rbs: Vec<ResidualBlock> =
            of.iter().map(|&f| ResidualBlock { dim: 2, params: vec![f, 5], robust: false }).collect();
        let point_res: Vec<Vec<usize>> = (0..of.len()).map(|k| vec![k]).collect();
        let order = ground_order(&positions, &point_res, &rbs).unwrap();
        // The corners in the curve's order (0,0), (0,900), (900,900), (900,0), each corner's
        // points in their own order, the unplaced one last.
        assert_eq!(order, vec![1, 5, 4, 7, 0, 3, 8, 2, 6, 9]);
        assert!(ground_order(&[None; 6], &point_res, &rbs).is_none());
        assert!(ground_order(&[], &point_res, &rbs).is_none());
    }

    #[test]
    fn a_rejected_step_within_rounding_of_the_cost_ends_the_solve_as_converged() {
        // `r = [x − 1, x − 3]` (minimum x = 2, cost 1) whose retraction lands 10⁻⁹ beyond every
        // step, as a rotation's round trip moves its bits: once at the minimum, every step
        // changes the cost by rounding alone.
        let p = OneUnknown::new(
            2,
            |v, r, jac| {
                r[0] = v - 1.0;
                r[1] = v - 3.0;
                if let Some(j) = jac {
                    j[0] = 1.0;
                    j[1] = 1.0;
                }
            },
            1e-9,
        );
        let mut x = Params::new(&[1]);
        let s = Solver::new(&p).unwrap().solve(&mut x, &SolverOptions::default()).unwrap();
        // Before, the steps after the first were all rejected (rho is noise) until the trust
        // region collapsed, 17 iterations later, and the solve reported no convergence.
        assert!(s.converged, "{}", s.termination);
        assert!(s.termination.contains("step not taken"), "{}", s.termination);
        assert!(s.iterations.len() <= 3, "{} iterations", s.iterations.len());
        assert!((x.block(0)[0] - 2.0).abs() < 1e-8 && (s.final_cost - 1.0).abs() < 1e-12, "{x:?} {s:?}");
        // A step rejected for a real rise of the cost does not end it: `r = x² − 4` from 0.1
        // with an unbounded first step overshoots to x ≈ 20, and the solve goes on to x = 2.
        let p = OneUnknown::new(
            1,
            |v, r, jac| {
                r[0] = v * v - 4.0;
                if let Some(j) = jac {
                    j[0] = 2.0 * v;
                }
            },
            0.0,
        );
        let mut x = Params::new(&[1]);
        x.block_mut(0)[0] = 0.1;
        let o = SolverOptions { initial_trust_radius: 1e16, ..Default::default() };
        let s = Solver::new(&p).unwrap().solve(&mut x, &o).unwrap();
        assert!(!s.iterations[0].accepted && s.iterations[0].cost_change < -1e3, "{:?}", s.iterations[0]);
        assert!(s.converged && (x.block(0)[0] - 2.0).abs() < 1e-6, "{} at {x:?}", s.termination);
    }

    /// Two reduced blocks `a` (1-D) and `b` (2-D) with `r = [a − 1, b₀ − 2, b₁ + 3, b₀ − b₁ − 5]`
    /// and one eliminated point `p` seen with `a`: the iterative solver reaches the direct
    /// solution; residuals that leave a diagonal block of `S` singular are reported as the
    /// preconditioner's block, not a panic.
    struct Tiny {
        dims: Vec<usize>,
        elim: Vec<bool>,
        blocks: Vec<ResidualBlock>,
        degenerate: bool,
    }

    impl Problem for Tiny {
        fn param_dims(&self) -> &[usize] {
            &self.dims
        }
        fn eliminated(&self) -> &[bool] {
            &self.elim
        }
        fn residual_blocks(&self) -> &[ResidualBlock] {
            &self.blocks
        }
        fn evaluate(&self, k: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
            let (a, b, p) = (x.block(0)[0], x.block(1), x.block(2));
            let s = 1.0;
            match k {
                0 if self.degenerate => {
                    // b only through b₀ + b₁: S's diagonal block of b is singular.
                    r[0] = a - 1.0;
                    r[1] = b[0] + b[1] + 1.0;
                    r[2] = 0.0;
                    r[3] = 0.0;
                    if let Some(j) = jac {
                        j.copy_from_slice(&[1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
                    }
                }
                0 => {
                    r[0] = a - 1.0;
                    r[1] = b[0] - 2.0;
                    r[2] = b[1] + 3.0;
                    r[3] = b[0] - b[1] - 5.0;
                    if let Some(j) = jac {
                        // 4 × (1 + 2) row-major.
                        j.copy_from_slice(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, -1.0]);
                    }
                }
                _ => {
                    // p − a·(1, 2, 3) = (0.5, 0, −1): 3 residuals in (a, p).
                    let t = [0.5, 0.0, -1.0];
                    for i in 0..3 {
                        r[i] = p[i] - s * a * (i + 1) as f64 - t[i];
                    }
                    if let Some(j) = jac {
                        j.fill(0.0);
                        for i in 0..3 {
                            j[i * 4] = -s * (i + 1) as f64;
                            j[i * 4 + 1 + i] = 1.0;
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn iterative_schur_solves_a_tiny_problem_and_names_a_bad_block() {
        let tiny = |degenerate| Tiny {
            dims: vec![1, 2, 3],
            elim: vec![false, false, true],
            blocks: vec![
                ResidualBlock { dim: 4, params: vec![0, 1], robust: false },
                ResidualBlock { dim: 3, params: vec![0, 2], robust: false },
            ],
            degenerate,
        };
        let p = tiny(false);
        let mut results = Vec::new();
        for ls in [LinearSolver::Direct, LinearSolver::IterativeSchur] {
            let mut solver = Solver::new(&p).unwrap();
            let mut x = Params::new(&[1, 2, 3]);
            // Past the rounding floor of the cost every step is rejected: run to the collapse
            // of the trust region (no tolerance stops it earlier than the 1e-9 checked below).
            let o = SolverOptions { linear_solver: ls, function_tolerance: 0.0, ..Default::default() };
            let s = solver.solve(&mut x, &o).unwrap();
            results.push((x, s));
        }
        // A consistent linear problem: a = 1, b = (2, −3), p = (1.5, 2, 2), cost 0.
        for (x, s) in &results {
            for (v, w) in x.values.iter().zip([1.0, 2.0, -3.0, 1.5, 2.0, 2.0]) {
                assert!((v - w).abs() < 1e-9, "{:?}", x.values);
            }
            assert!(s.final_cost < 1e-20, "{}", s.final_cost);
        }
        assert!((results[0].1.final_cost - results[1].1.final_cost).abs() < 1e-12);
        // With b only through b₀ + b₁, S's block of b is [[1, 1], [1, 1]] plus a damping that a
        // huge trust radius makes vanish against it in floating point.
        let p = tiny(true);
        let mut solver = Solver::new(&p).unwrap();
        let mut x = Params::new(&[1, 2, 3]);
        let o = SolverOptions {
            linear_solver: LinearSolver::IterativeSchur,
            initial_trust_radius: 1e300,
            ..Default::default()
        };
        let err = solver.solve(&mut x, &o).unwrap_err();
        assert!(matches!(err, SolveError::Preconditioner { block: 1 }), "{err}");
        assert!(err.to_string().contains("parameter block 1"), "{err}");
    }

    /// On a k × k grid graph (4-neighbours, one scalar per node) the nested-dissection order is
    /// a permutation that fills the Cholesky factor less than the row-by-row order does
    /// (≈ k³ for the band against ≈ k² log k), and blocks without a position come last.
    #[test]
    fn nested_dissection_orders_a_grid_with_less_fill_than_its_rows() {
        let k = 40;
        let n = k * k + 1;
        let mut pos: Vec<Option<[f64; 2]>> = (0..k * k).map(|v| Some([(v % k) as f64, (v / k) as f64])).collect();
        pos.push(None);
        let mut pairs: Vec<(usize, usize)> = (0..n).map(|v| (v, v)).collect();
        for v in 0..k * k {
            if v % k + 1 < k {
                pairs.push((v + 1, v));
            }
            if v + k < k * k {
                pairs.push((v + k, v));
            }
        }
        let order = nested_dissection(&pos, &pairs);
        let mut seen = vec![false; n];
        order.iter().for_each(|&v| seen[v] = true);
        assert!(order.len() == n && seen.iter().all(|&s| s), "not a permutation");
        assert_eq!(*order.last().unwrap(), k * k, "the block without a position is not last");
        // Lower CSC of the grid pattern (+ the lone node).
        let mut cols: Vec<Vec<usize>> = (0..n).map(|v| vec![v]).collect();
        for &(a, b) in &pairs {
            if a != b {
                cols[b].push(a);
            }
        }
        let (mut cp, mut ri) = (vec![0], Vec::new());
        for c in &mut cols {
            c.sort_unstable();
            ri.extend(c.iter());
            cp.push(ri.len());
        }
        let fill = |perm: Vec<usize>| {
            crate::sparse::SparseCholesky::with_ordering(n, cp.clone(), ri.clone(), Some(perm)).unwrap().factor_nnz()
        };
        let (nd, rows) = (fill(order), fill((0..n).collect()));
        assert!(nd * 2 < rows, "nested dissection {nd} vs rows {rows}");
    }
}
