//! Preconditioned conjugate gradients for the reduced camera system (the iterative Schur
//! option of [`super::lsq`]): a symmetric matrix-vector product on the lower-triangular CSC
//! that the direct path factorises, a block-Jacobi preconditioner with the global unknowns
//! deflated, and the CG iteration with inexact forcing.

use rayon::prelude::*;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PcgError {
    /// A diagonal block of the preconditioner is not positive definite (its index).
    #[error("preconditioner block {0} is not positive definite")]
    Preconditioner(usize),
    /// `pᵀ A p ≤ 0` or non-finite: the matrix is not positive definite along a search direction.
    #[error("conjugate gradients broke down after {0} iterations: the matrix is not positive definite")]
    Breakdown(usize),
}

/// `y = A x` for a symmetric `A` given by its lower triangle in CSC (rows ≥ column), in
/// parallel over column ranges of about equal entries, each range into its own buffer. Each
/// column's entries are read as runs of consecutive rows (a reduced camera system's column
/// meets each neighbouring block in one run of its rows), so the inner loops are dense
/// products over contiguous slices, with no row index per entry.
pub struct SymMatvec {
    ranges: Vec<(usize, usize)>,
    bufs: Vec<Vec<f64>>,
    /// Per column `j`, runs `runs[run_ptr[j]..run_ptr[j + 1]]` of (first row, length), in the
    /// order of the column's entries.
    run_ptr: Vec<usize>,
    runs: Vec<(u32, u32)>,
}

impl SymMatvec {
    pub fn new(n: usize, col_ptr: &[usize], row_idx: &[usize], parts: usize) -> Self {
        let parts = parts.max(1);
        let nnz = col_ptr[n];
        let mut ranges = Vec::with_capacity(parts);
        let mut start = 0;
        for k in 1..=parts {
            let target = nnz * k / parts;
            let mut end = start;
            while end < n && (col_ptr[end + 1] <= target || k == parts) {
                end += 1;
            }
            if end > start {
                ranges.push((start, end));
            }
            start = end;
        }
        let bufs = ranges.iter().skip(1).map(|_| vec![0.0; n]).collect();
        let mut run_ptr = Vec::with_capacity(n + 1);
        let mut runs = Vec::new();
        run_ptr.push(0);
        for j in 0..n {
            let mut p = col_ptr[j];
            while p < col_ptr[j + 1] {
                let r0 = row_idx[p];
                let mut len = 1;
                while p + len < col_ptr[j + 1] && row_idx[p + len] == r0 + len {
                    len += 1;
                }
                runs.push((r0 as u32, len as u32));
                p += len;
            }
            run_ptr.push(runs.len());
        }
        Self { ranges, bufs, run_ptr, runs }
    }

    pub fn apply(&mut self, col_ptr: &[usize], values: &[f64], x: &[f64], y: &mut [f64]) {
        let (run_ptr, runs) = (&self.run_ptr, &self.runs);
        let one = |(c0, c1): (usize, usize), y: &mut [f64]| {
            y.fill(0.0);
            for j in c0..c1 {
                let xj = x[j];
                let mut yj = 0.0;
                let mut p = col_ptr[j];
                for &(r0, len) in &runs[run_ptr[j]..run_ptr[j + 1]] {
                    let (mut r0, mut len) = (r0 as usize, len as usize);
                    if r0 == j {
                        // The diagonal entry heads the column's first run.
                        yj += values[p] * xj;
                        (r0, len, p) = (r0 + 1, len - 1, p + 1);
                    }
                    let v = &values[p..p + len];
                    yj += dot(v, &x[r0..r0 + len]);
                    for (yi, vi) in y[r0..r0 + len].iter_mut().zip(v) {
                        *yi += vi * xj;
                    }
                    p += len;
                }
                y[j] += yj;
            }
        };
        match self.ranges.len() {
            0 => y.fill(0.0),
            1 => one(self.ranges[0], y),
            _ => {
                let ranges = &self.ranges;
                rayon::join(
                    || one(ranges[0], y),
                    || self.bufs.par_iter_mut().zip(&ranges[1..]).for_each(|(b, &r)| one(r, b)),
                );
                for b in &self.bufs {
                    for (a, v) in y.iter_mut().zip(b) {
                        *a += v;
                    }
                }
            }
        }
    }
}

/// Block-Jacobi preconditioner with the global unknowns deflated. The unknowns split into
/// blocks (an image's pose, a free block) and a few global ones (mounting, interior
/// orientation: coupled to every image). Written `A = [[A_c, B], [Bᵀ, G]]` with `c` the blocks'
/// unknowns and `g` the globals, [`pcg_deflated`] solves the globals' Schur complement
/// `(A_c − B G⁻¹ Bᵀ) x_c = b_c − B G⁻¹ b_g` by CG, preconditioned by the inverse of `A_c`'s
/// diagonal blocks, then `x_g = G⁻¹ (b_g − Bᵀ x_c)`. The globals are then exact in every step
/// and their large gradient no longer dominates the stopping rules (with them inside the CG,
/// the aerial blocks took about 90 CG iterations per solve; deflated, about 60).
pub struct BlockJacobi {
    n: usize,
    /// The blocks' scalar indices, block after block; block `k` is `perm[starts[k]..starts[k + 1]]`.
    perm: Vec<usize>,
    starts: Vec<usize>,
    /// Per block its `d × d` lower Cholesky factor, row-major, at `factor_starts[k]`.
    factor_starts: Vec<usize>,
    factors: Vec<f64>,
    /// The global unknowns' scalar indices.
    global: Vec<usize>,
    /// `B`: one row of `g` per scalar index (zero rows at the globals).
    b: Vec<f64>,
    /// Lower Cholesky factor of `G` (`g × g`, row-major).
    g_factor: Vec<f64>,
    /// The blocks' right-hand sides, gathered in `perm`'s order (scratch).
    scratch: std::sync::Mutex<Vec<f64>>,
}

/// Where a scalar unknown sits in a [`BlockJacobi`].
#[derive(Clone, Copy)]
enum Slot {
    Block(usize, usize),
    Global(usize),
}

impl BlockJacobi {
    /// From the lower-triangular CSC of `A` (`n × n`, rows ≥ column in each column), the
    /// blocks (disjoint lists of scalar indices; a block may hold several neighbouring
    /// parameter blocks) and the global scalar indices; together they cover `0..n` once. A
    /// block (or `G`) that is not positive definite is reported with the scalar index where its
    /// factorisation failed.
    pub fn new(
        n: usize,
        col_ptr: &[usize],
        row_idx: &[usize],
        values: &[f64],
        blocks: &[Vec<usize>],
        global: &[usize],
    ) -> Result<Self, PcgError> {
        let mut slot = vec![None; n];
        let mut perm = Vec::with_capacity(n);
        let mut starts = vec![0];
        let mut factor_starts = vec![0];
        for (k, c) in blocks.iter().enumerate() {
            for (li, &i) in c.iter().enumerate() {
                slot[i] = Some(Slot::Block(k, li));
            }
            perm.extend_from_slice(c);
            starts.push(perm.len());
            factor_starts.push(factor_starts[k] + c.len() * c.len());
        }
        for (gi, &i) in global.iter().enumerate() {
            slot[i] = Some(Slot::Global(gi));
        }
        let slot: Vec<Slot> = slot
            .into_iter()
            .enumerate()
            .map(|(i, s)| s.unwrap_or_else(|| panic!("scalar unknown {i} is in no block and not global")))
            .collect();
        let g = global.len();
        let mut factors = vec![0.0; *factor_starts.last().unwrap()];
        let mut b = vec![0.0; n * g];
        let mut g_factor = vec![0.0; g * g];
        for j in 0..n {
            for p in col_ptr[j]..col_ptr[j + 1] {
                let (i, v) = (row_idx[p], values[p]);
                match (slot[i], slot[j]) {
                    (Slot::Block(ki, li), Slot::Block(kj, lj)) if ki == kj => {
                        let d = starts[ki + 1] - starts[ki];
                        let f = &mut factors[factor_starts[ki]..];
                        f[li * d + lj] = v;
                        f[lj * d + li] = v;
                    }
                    (Slot::Block(..), Slot::Block(..)) => {}
                    (Slot::Global(gi), Slot::Global(gj)) => {
                        g_factor[gi * g + gj] = v;
                        g_factor[gj * g + gi] = v;
                    }
                    (Slot::Block(..), Slot::Global(gj)) => b[i * g + gj] = v,
                    (Slot::Global(gi), Slot::Block(..)) => b[j * g + gi] = v,
                }
            }
        }
        let bad = split_by(&mut factors, &factor_starts)
            .into_par_iter()
            .enumerate()
            .filter_map(|(k, m)| cholesky_pivot_failure(m, starts[k + 1] - starts[k]).map(|li| blocks[k][li]))
            .min();
        if let Some(i) = bad {
            return Err(PcgError::Preconditioner(i));
        }
        if let Some(k) = cholesky_pivot_failure(&mut g_factor, g) {
            return Err(PcgError::Preconditioner(global[k]));
        }
        let scratch = std::sync::Mutex::new(vec![0.0; perm.len()]);
        Ok(Self { n, perm, starts, factor_starts, factors, global: global.to_vec(), b, g_factor, scratch })
    }

    /// `z = A_c⁻¹ r` through the diagonal blocks, zero on the globals' rows.
    pub fn apply(&self, r: &[f64], z: &mut [f64]) {
        debug_assert_eq!(r.len(), self.n);
        let mut buf = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        for (b, &i) in buf.iter_mut().zip(&self.perm) {
            *b = r[i];
        }
        split_by(&mut buf, &self.starts).into_par_iter().with_min_len(64).enumerate().for_each(|(k, x)| {
            let d = x.len();
            triangular_solves(&self.factors[self.factor_starts[k]..self.factor_starts[k + 1]], d, x);
        });
        for (&i, v) in self.perm.iter().zip(buf.iter()) {
            z[i] = *v;
        }
        for &i in &self.global {
            z[i] = 0.0;
        }
    }

    /// `v_c ← v_c − B G⁻¹ v_g`, `v_g ← 0`.
    fn fold_globals(&self, v: &mut [f64]) {
        let g = self.global.len();
        if g == 0 {
            return;
        }
        let mut t: Vec<f64> = self.global.iter().map(|&i| v[i]).collect();
        triangular_solves(&self.g_factor, g, &mut t);
        for &i in &self.perm {
            v[i] -= dot(&self.b[i * g..(i + 1) * g], &t);
        }
        for &i in &self.global {
            v[i] = 0.0;
        }
    }
}

/// Solves `A x = b` (`A` by `matvec`) by CG on the Schur complement of `pre`'s globals,
/// preconditioned by its blocks ([`BlockJacobi`]), until the [`PcgStop`] rule holds on that
/// system; then the globals follow exactly. `r` returns `b − A x` (computed, not recursive).
/// Returns the number of CG iterations.
pub fn pcg_deflated(
    mut matvec: impl FnMut(&[f64], &mut [f64]),
    pre: &BlockJacobi,
    b: &[f64],
    x: &mut [f64],
    r: &mut Vec<f64>,
    stop: PcgStop,
) -> Result<usize, PcgError> {
    if pre.global.is_empty() {
        return pcg(matvec, |r, z| pre.apply(r, z), b, x, r, stop);
    }
    let mut bc = b.to_vec();
    pre.fold_globals(&mut bc);
    let its = pcg(
        |p, q| {
            matvec(p, q);
            pre.fold_globals(q)
        },
        |r, z| pre.apply(r, z),
        &bc,
        x,
        r,
        stop,
    )?;
    // x_g = G⁻¹ (b_g − Bᵀ x_c), with x_g = 0 in the product.
    let mut q = vec![0.0; b.len()];
    matvec(x, &mut q);
    let mut t: Vec<f64> = pre.global.iter().map(|&i| b[i] - q[i]).collect();
    triangular_solves(&pre.g_factor, pre.global.len(), &mut t);
    for (&i, v) in pre.global.iter().zip(&t) {
        x[i] = *v;
    }
    matvec(x, &mut q);
    r.clear();
    r.extend(b.iter().zip(&q).map(|(b, q)| b - q));
    Ok(its)
}

/// `buf` split into the consecutive slices `starts[k]..starts[k + 1]`.
fn split_by<'a>(buf: &'a mut [f64], starts: &[usize]) -> Vec<&'a mut [f64]> {
    let mut out = Vec::with_capacity(starts.len().saturating_sub(1));
    let mut rest = buf;
    for k in 0..starts.len().saturating_sub(1) {
        let (a, b) = rest.split_at_mut(starts[k + 1] - starts[k]);
        out.push(a);
        rest = b;
    }
    out
}

/// `x ← (L Lᵀ)⁻¹ x` for the `d × d` row-major lower factor `l`.
fn triangular_solves(l: &[f64], d: usize, x: &mut [f64]) {
    for i in 0..d {
        let row = &l[i * d..i * d + i];
        let v = x[i] - row.iter().zip(&x[..i]).map(|(a, b)| a * b).sum::<f64>();
        x[i] = v / l[i * d + i];
    }
    for i in (0..d).rev() {
        let mut v = x[i];
        for j in i + 1..d {
            v -= l[j * d + i] * x[j];
        }
        x[i] = v / l[i * d + i];
    }
}

/// Lower Cholesky factor of the symmetric `d × d` row-major `m` in place (upper part zeroed);
/// the row of the first pivot that is not positive (or not finite), if any.
fn cholesky_pivot_failure(m: &mut [f64], d: usize) -> Option<usize> {
    for j in 0..d {
        let s = m[j * d + j] - m[j * d..j * d + j].iter().map(|v| v * v).sum::<f64>();
        if !(s > 0.0 && s.is_finite()) {
            return Some(j);
        }
        let ljj = s.sqrt();
        m[j * d + j] = ljj;
        let (upper, lower) = m.split_at_mut((j + 1) * d);
        let rowj = &upper[j * d..j * d + j];
        for r in lower.chunks_exact_mut(d) {
            let v = r[j] - dot(&r[..j], rowj);
            r[j] = v / ljj;
        }
        for i in 0..j {
            m[i * d + j] = 0.0;
        }
    }
    None
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// When [`pcg`] stops.
#[derive(Clone, Copy, Debug)]
pub struct PcgStop {
    /// Stop at `‖b − A x‖ ≤ r_tol·‖b‖`.
    pub r_tol: f64,
    /// With `Some(η)`, also stop when the quadratic model `Q(x) = ½xᵀAx − bᵀx` has stopped
    /// falling: `i·(Q_i − Q_{i−1}) / Q_i ≤ η` at iteration `i` (Nash & Sofer's truncated-Newton
    /// rule, the one Ceres' iterative Schur uses).
    pub q_tol: Option<f64>,
    pub max_iter: usize,
}

/// Solves `A x = b` from `x = 0` by preconditioned conjugate gradients until the [`PcgStop`]
/// rule holds or `max_iter` iterations ran. `r` returns the (recursively updated) residual
/// `b − A x`. Returns the number of iterations.
pub fn pcg(
    mut matvec: impl FnMut(&[f64], &mut [f64]),
    precond: impl Fn(&[f64], &mut [f64]),
    b: &[f64],
    x: &mut [f64],
    r: &mut Vec<f64>,
    stop: PcgStop,
) -> Result<usize, PcgError> {
    let PcgStop { r_tol: tol, q_tol, max_iter } = stop;
    let n = b.len();
    x.fill(0.0);
    r.clear();
    r.extend_from_slice(b);
    let bnorm = dot(b, b).sqrt();
    if bnorm == 0.0 {
        return Ok(0);
    }
    let mut z = vec![0.0; n];
    let mut q = vec![0.0; n];
    precond(r, &mut z);
    let mut p = z.clone();
    let mut rz = dot(r, &z);
    let mut q_prev = 0.0;
    for k in 0..max_iter {
        matvec(&p, &mut q);
        let pq = dot(&p, &q);
        if !(pq > 0.0 && pq.is_finite()) {
            return Err(PcgError::Breakdown(k));
        }
        let alpha = rz / pq;
        for i in 0..n {
            x[i] += alpha * p[i];
            r[i] -= alpha * q[i];
        }
        if dot(r, r).sqrt() <= tol * bnorm {
            return Ok(k + 1);
        }
        if let Some(eta) = q_tol {
            // Q(x) = −½ xᵀ(b + r), since A x = b − r.
            let q = -0.5 * x.iter().zip(b.iter().zip(r.iter())).map(|(x, (b, r))| x * (b + r)).sum::<f64>();
            if q < 0.0 && (k + 1) as f64 * (q - q_prev) / q <= eta {
                return Ok(k + 1);
            }
            q_prev = q;
        }
        precond(r, &mut z);
        let rz_new = dot(r, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        for i in 0..n {
            p[i] = z[i] + beta * p[i];
        }
    }
    Ok(max_iter)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A random SPD matrix with 3×3 and 2×2 diagonal blocks coupled sparsely; its lower CSC
    /// and dense copy.
    fn spd(n: usize, seed: u64) -> (Vec<usize>, Vec<usize>, Vec<f64>, nalgebra::DMatrix<f64>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut a = nalgebra::DMatrix::<f64>::zeros(n, n);
        for j in 0..n {
            for i in j + 1..n {
                if i - j < 3 || rng.random_range(0.0..1.0) < 0.05 {
                    let v = rng.random_range(-1.0..1.0);
                    a[(i, j)] = v;
                    a[(j, i)] = v;
                }
            }
        }
        // SPD by construction: AᵀA plus a small shift, badly scaled per row to need the
        // preconditioner.
        let scale = nalgebra::DVector::from_fn(n, |i, _| 10f64.powf((i % 5) as f64 - 2.0));
        let mut m = a.transpose() * &a + nalgebra::DMatrix::identity(n, n) * 0.1;
        for i in 0..n {
            for j in 0..n {
                m[(i, j)] *= scale[i] * scale[j];
            }
        }
        let (mut cp, mut ri, mut v) = (vec![0], Vec::new(), Vec::new());
        for j in 0..n {
            for i in j..n {
                if m[(i, j)] != 0.0 {
                    ri.push(i);
                    v.push(m[(i, j)]);
                }
            }
            cp.push(ri.len());
        }
        (cp, ri, v, m)
    }

    #[test]
    fn the_symmetric_product_equals_the_dense_one_for_any_split() {
        let n = 37;
        let (cp, ri, v, m) = spd(n, 1);
        let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let want = &m * nalgebra::DVector::from_column_slice(&x);
        for parts in [1, 2, 3, 7] {
            let mut mv = SymMatvec::new(n, &cp, &ri, parts);
            let mut y = vec![0.0; n];
            mv.apply(&cp, &v, &x, &mut y);
            for i in 0..n {
                assert!((y[i] - want[i]).abs() < 1e-10 * want.amax(), "parts {parts} row {i}");
            }
        }
    }

    #[test]
    fn pcg_matches_a_dense_solve_on_a_small_spd_system() {
        let n = 41;
        let (cp, ri, v, m) = spd(n, 2);
        let b: Vec<f64> = (0..n).map(|i| 1.0 + (i as f64).cos()).collect();
        let want = m.clone().cholesky().unwrap().solve(&nalgebra::DVector::from_column_slice(&b));
        // Blocks 3, 2, 3, 2, … covering n.
        let mut offsets = vec![0];
        while *offsets.last().unwrap() < n {
            let o = *offsets.last().unwrap();
            offsets.push((o + if offsets.len() % 2 == 1 { 3 } else { 2 }).min(n));
        }
        let blocks: Vec<Vec<usize>> = offsets.windows(2).map(|w| (w[0]..w[1]).collect()).collect();
        let pre = BlockJacobi::new(n, &cp, &ri, &v, &blocks, &[]).unwrap();
        let mut mv = SymMatvec::new(n, &cp, &ri, 2);
        let (mut x, mut r) = (vec![0.0; n], Vec::new());
        let stop = |r_tol, q_tol| PcgStop { r_tol, q_tol, max_iter: 500 };
        let its =
            pcg(|p, q| mv.apply(&cp, &v, p, q), |r, z| pre.apply(r, z), &b, &mut x, &mut r, stop(1e-13, None)).unwrap();
        assert!(its > 1 && its < 500, "{its} iterations");
        for i in 0..n {
            assert!((x[i] - want[i]).abs() <= 1e-9 * want.amax(), "x[{i}] {} vs {}", x[i], want[i]);
        }
        // The returned residual is b − A x.
        let ax = &m * nalgebra::DVector::from_column_slice(&x);
        for i in 0..n {
            assert!((r[i] - (b[i] - ax[i])).abs() < 1e-8 * ax.amax());
        }
        // A loose tolerance stops earlier, with the residual it promised.
        let its_loose =
            pcg(|p, q| mv.apply(&cp, &v, p, q), |r, z| pre.apply(r, z), &b, &mut x, &mut r, stop(1e-2, None)).unwrap();
        assert!(its_loose < its);
        let bn = b.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(r.iter().map(|v| v * v).sum::<f64>().sqrt() <= 1e-2 * bn);
        // The quadratic-model rule stops earlier still, at a step that lowers the model by
        // most of what the exact solve does (Q* = −½ bᵀx*).
        let its_q =
            pcg(|p, q| mv.apply(&cp, &v, p, q), |r, z| pre.apply(r, z), &b, &mut x, &mut r, stop(1e-13, Some(0.1)))
                .unwrap();
        let q_star = -0.5 * want.iter().zip(&b).map(|(x, b)| x * b).sum::<f64>();
        let q = -0.5 * x.iter().zip(b.iter().zip(&r)).map(|(x, (b, r))| x * (b + r)).sum::<f64>();
        assert!(its_q < its && q < 0.0 && q / q_star > 0.5, "{its_q} iterations, Q {q} of {q_star}");
    }

    /// The preconditioner inverts the diagonal blocks (a block may span several scalars
    /// that are not adjacent); deflated CG solves the whole system, globals included, to the
    /// tolerance it was given, in fewer iterations than with the globals inside the CG.
    #[test]
    fn deflated_block_jacobi_solves_the_system_with_its_globals_exact() {
        let n = 23;
        let (cp, ri, v, a) = spd(n, 3);
        let blocks: Vec<Vec<usize>> = vec![vec![0, 1, 2, 5], vec![3, 4], vec![6, 7, 8, 9, 10, 11], (12..20).collect()];
        let global = vec![20, 21, 22];
        let pre = BlockJacobi::new(n, &cp, &ri, &v, &blocks, &global).unwrap();
        let r: Vec<f64> = (0..n).map(|i| (i as f64 * 0.71).cos()).collect();
        let mut z = vec![1.0; n];
        pre.apply(&r, &mut z);
        for blk in &blocks {
            let sub = nalgebra::DMatrix::from_fn(blk.len(), blk.len(), |i, j| a[(blk[i], blk[j])]);
            let rb = nalgebra::DVector::from_iterator(blk.len(), blk.iter().map(|&i| r[i]));
            let want = sub.cholesky().unwrap().solve(&rb);
            for (k, &i) in blk.iter().enumerate() {
                assert!((z[i] - want[k]).abs() <= 1e-9 * want.amax(), "z[{i}] {} vs {}", z[i], want[k]);
            }
        }
        assert!(global.iter().all(|&i| z[i] == 0.0));
        // Deflated CG to a tight tolerance equals the dense solve, globals included.
        let want = a.clone().cholesky().unwrap().solve(&nalgebra::DVector::from_column_slice(&r));
        let mut mv = SymMatvec::new(n, &cp, &ri, 1);
        let (mut x, mut res) = (vec![0.0; n], Vec::new());
        let stop = PcgStop { r_tol: 1e-13, q_tol: None, max_iter: 500 };
        let its = pcg_deflated(|p, q| mv.apply(&cp, &v, p, q), &pre, &r, &mut x, &mut res, stop).unwrap();
        for i in 0..n {
            assert!((x[i] - want[i]).abs() <= 1e-8 * want.amax(), "x[{i}] {} vs {}", x[i], want[i]);
        }
        let ax = &a * nalgebra::DVector::from_column_slice(&x);
        for i in 0..n {
            assert!((res[i] - (r[i] - ax[i])).abs() < 1e-9 * ax.amax(), "the residual returned is b − A x");
        }
        // The same blocks with the globals as one more block inside the CG.
        let mut with_g = blocks.clone();
        with_g.push(global.clone());
        let pre_g = BlockJacobi::new(n, &cp, &ri, &v, &with_g, &[]).unwrap();
        let its_g = pcg_deflated(|p, q| mv.apply(&cp, &v, p, q), &pre_g, &r, &mut x, &mut res, stop).unwrap();
        assert!(its <= its_g, "deflated {its} vs {its_g} CG iterations");
    }

    #[test]
    fn a_block_that_is_not_positive_definite_is_named() {
        // Blocks {0, 1} and {2, 3}; block 1 is [[1, 2], [2, 1]]: indefinite, its pivot fails at
        // scalar 3.
        let (cp, ri, v) = (vec![0, 2, 3, 5, 6], vec![0, 1, 1, 2, 3, 3], vec![1.0, 0.5, 1.0, 1.0, 2.0, 1.0]);
        let err = BlockJacobi::new(4, &cp, &ri, &v, &[vec![0, 1], vec![2, 3]], &[]).err();
        assert_eq!(err, Some(PcgError::Preconditioner(3)));
        // An indefinite matrix whose diagonal blocks are fine breaks CG down.
        let a = [[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [2.0, 0.0, 1.0]];
        let res = pcg(
            |p, q| {
                for i in 0..3 {
                    q[i] = (0..3).map(|j| a[i][j] * p[j]).sum();
                }
            },
            |r, z| z.copy_from_slice(r),
            &[1.0, 0.0, -1.0],
            &mut [0.0; 3],
            &mut Vec::new(),
            PcgStop { r_tol: 1e-12, q_tol: None, max_iter: 10 },
        );
        assert_eq!(res, Err(PcgError::Breakdown(0)));
    }
}
