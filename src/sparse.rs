//! Sparse symmetric positive-definite factorisation. The only module that talks to faer, so
//! its API churn stays here.
//!
//! The matrix is given once as a lower-triangular CSC pattern; the symbolic analysis (fill
//! reducing ordering, elimination tree) is done once in [`SparseCholesky::new`], and every
//! numeric factorisation afterwards reuses it.

use std::sync::Arc;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltError as DenseLltError;
use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky, SymbolicCholeskyRaw,
    SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::{Accum, Conj, Mat, MatMut, MatRef, Par, Side};

#[derive(Debug, thiserror::Error)]
pub enum FactorError {
    /// The matrix is not positive definite; `index` is the column (in the original order,
    /// when it could be recovered) where the factorisation broke down.
    #[error("the normal matrix is not positive definite (near column {index:?})")]
    NotPositiveDefinite { index: Option<usize> },
    #[error("sparse factorisation failed: {0}")]
    Other(String),
}

/// A symbolic Cholesky analysis of a fixed lower-triangular CSC pattern.
pub struct SparseCholesky {
    pattern: SymbolicSparseColMat<usize>,
    symbolic: Arc<SymbolicCholesky<usize>>,
    tree: Arc<EliminationTree>,
}

/// The factor's columns grouped in nodes (faer's supernodes, or single columns when it chose
/// the simplicial storage) and each node's parent: the nonzeros of `L⁻¹ b` lie on the paths
/// from the nodes of `b`'s rows to the root, so a solve with a sparse right-hand side reads
/// only those nodes of `L`.
struct EliminationTree {
    /// Original index → position in the factor's order.
    perm_inv: Vec<usize>,
    /// Position in the factor's order → its node.
    node_of_col: Vec<usize>,
    /// A node's parent (a later node), `usize::MAX` at a root.
    parent: Vec<usize>,
}

impl EliminationTree {
    fn new(symbolic: &SymbolicCholesky<usize>, n: usize) -> Self {
        let perm_inv = match symbolic.perm() {
            Some(p) => p.arrays().1.to_vec(),
            None => (0..n).collect(),
        };
        let (node_of_col, parent) = match symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => {
                let (cp, ri) = (s.col_ptr(), s.row_idx());
                // The parent of column j is its first row below the diagonal.
                let parent = (0..n)
                    .map(|j| ri[cp[j]..cp[j + 1]].iter().copied().filter(|&r| r > j).min().unwrap_or(usize::MAX))
                    .collect();
                ((0..n).collect(), parent)
            }
            SymbolicCholeskyRaw::Supernodal(s) => {
                let (begin, end) = (s.supernode_begin(), s.supernode_end());
                let mut node_of_col = vec![0; n];
                for k in 0..s.n_supernodes() {
                    node_of_col[begin[k]..end[k]].fill(k);
                }
                // The parent of a supernode holds the first row of its pattern below it.
                let parent = (0..s.n_supernodes())
                    .map(|k| s.supernode(k).pattern().iter().min().map_or(usize::MAX, |&r| node_of_col[r]))
                    .collect();
                (node_of_col, parent)
            }
        };
        Self { perm_inv, node_of_col, parent }
    }

    /// The nodes on the paths from `rows`' (original indices) nodes to the root, ascending (a
    /// node comes after all its descendants).
    fn reach(&self, rows: &[usize]) -> Vec<usize> {
        let mut seen = std::collections::HashSet::new();
        let mut out = Vec::new();
        for &r in rows {
            let mut k = self.node_of_col[self.perm_inv[r]];
            while k != usize::MAX && seen.insert(k) {
                out.push(k);
                k = self.parent[k];
            }
        }
        out.sort_unstable();
        out
    }
}

/// A numeric factorisation `P A Pᵀ = L Lᵀ` (`P` the fill-reducing permutation of the
/// symbolic analysis). The values are held here, not in faer's `Llt`, so that the selected
/// inversion can read `L`.
pub struct CholeskyFactor {
    symbolic: Arc<SymbolicCholesky<usize>>,
    tree: Arc<EliminationTree>,
    values: Vec<f64>,
    n: usize,
}

impl SparseCholesky {
    /// `col_ptr` (n+1 entries) and `row_idx` describe the lower triangle (row ≥ col) of an
    /// n×n symmetric matrix, rows sorted within each column.
    pub fn new(n: usize, col_ptr: Vec<usize>, row_idx: Vec<usize>) -> Result<Self, FactorError> {
        Self::with_ordering(n, col_ptr, row_idx, None)
    }

    /// As [`SparseCholesky::new`] with a given elimination order (`perm[k]` = the original
    /// column eliminated k-th) instead of AMD.
    pub fn with_ordering(
        n: usize,
        col_ptr: Vec<usize>,
        row_idx: Vec<usize>,
        perm: Option<Vec<usize>>,
    ) -> Result<Self, FactorError> {
        let pattern = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
        let inv = perm.as_ref().map(|p| {
            let mut inv = vec![usize::MAX; n];
            for (k, &i) in p.iter().enumerate() {
                if let Some(slot) = inv.get_mut(i) {
                    *slot = k;
                }
            }
            inv
        });
        if let (Some(p), Some(inv)) = (&perm, &inv) {
            if p.len() != n || inv.contains(&usize::MAX) {
                return Err(FactorError::Other("the ordering is not a permutation of the columns".into()));
            }
        }
        let ordering = match (&perm, &inv) {
            (Some(p), Some(inv)) => SymmetricOrdering::Custom(faer::perm::PermRef::new_checked(p, inv, n)),
            _ => SymmetricOrdering::Amd,
        };
        // faer's own simplicial/supernodal choice, as `SymbolicLlt::try_new`.
        let symbolic =
            factorize_symbolic_cholesky(pattern.as_ref(), Side::Lower, ordering, CholeskySymbolicParams::default())
                .map_err(|e| FactorError::Other(format!("{e:?}")))?;
        let tree = Arc::new(EliminationTree::new(&symbolic, n));
        Ok(Self { pattern, symbolic: Arc::new(symbolic), tree })
    }

    pub fn nnz(&self) -> usize {
        self.pattern.row_idx().len()
    }

    /// The pattern's column pointers and row indices (lower triangle, rows sorted).
    pub fn pattern(&self) -> (&[usize], &[usize]) {
        (self.pattern.col_ptr(), self.pattern.row_idx())
    }

    /// Stored entries of the factor `L` (fill included).
    pub fn factor_nnz(&self) -> usize {
        self.symbolic.len_val()
    }

    pub fn dim(&self) -> usize {
        self.pattern.nrows()
    }

    /// Whether faer chose the supernodal (blocked) factorisation over the simplicial one.
    pub fn is_supernodal(&self) -> bool {
        matches!(self.symbolic.raw(), SymbolicCholeskyRaw::Supernodal(_))
    }

    /// Numeric factorisation of the matrix whose lower-triangle values follow the pattern.
    pub fn factorize(&self, values: &[f64]) -> Result<CholeskyFactor, FactorError> {
        let mut f = CholeskyFactor::empty(self);
        self.refactorize(values, &mut f)?;
        Ok(f)
    }

    /// As [`SparseCholesky::factorize`], into the storage of an earlier factor of this
    /// analysis (no allocation of `L`). On error `f` holds no usable factor.
    pub fn refactorize(&self, values: &[f64], f: &mut CholeskyFactor) -> Result<(), FactorError> {
        assert!(Arc::ptr_eq(&f.symbolic, &self.symbolic), "a factor of another analysis");
        let mat = SparseColMatRef::new(self.pattern.as_ref(), values);
        let par = faer::get_global_parallelism();
        let l_values = &mut f.values;
        l_values.clear();
        l_values.resize(self.symbolic.len_val(), 0.0);
        let scratch = self.symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default());
        let mut mem = MemBuffer::try_new(scratch).map_err(|e| FactorError::Other(format!("{e:?}")))?;
        let res = self
            .symbolic
            .factorize_numeric_llt::<f64>(
                l_values,
                mat,
                Side::Lower,
                Default::default(),
                par,
                MemStack::new(&mut mem),
                Default::default(),
            )
            .map(|_| ());
        match res {
            Ok(()) => Ok(()),
            Err(DenseLltError::NonPositivePivot { index }) => {
                Err(FactorError::NotPositiveDefinite { index: Some(index) })
            }
        }
    }
}

impl CholeskyFactor {
    /// A factor with no values yet, for [`SparseCholesky::refactorize`].
    pub fn empty(chol: &SparseCholesky) -> Self {
        Self { symbolic: chol.symbolic.clone(), tree: chol.tree.clone(), values: Vec::new(), n: chol.dim() }
    }

    /// `Bᵀ A⁻¹ B` for `M` sparse columns `B` that share the rows `rows` (original indices; a
    /// repeated row sums): `b[l][a]` is column `a`'s value in row `rows[l]`. With
    /// `P A Pᵀ = L Lᵀ` it is `Yᵀ Y` for `L Y = P B`: one forward solve, over the nodes of `L`
    /// on the paths from `B`'s rows to the root only (the nonzeros of `Y`), each read once for
    /// all `M` columns; not the whole factor twice as [`CholeskyFactor::solve_many_in_place`].
    pub fn inverse_quadratic_form<const M: usize>(&self, rows: &[usize], b: &[[f64; M]]) -> [[f64; M]; M] {
        assert_eq!(b.len(), rows.len());
        thread_local! {
            // Y by the factor's positions, `M` values a position; all zero between calls.
            static SCRATCH: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        let tree = &*self.tree;
        let reach = tree.reach(rows);
        let mut out = [[0.0; M]; M];
        SCRATCH.with_borrow_mut(|scratch| {
            if scratch.len() < self.n * M {
                scratch.clear();
                scratch.resize(self.n * M, 0.0);
            }
            let y = &mut scratch[..self.n * M];
            for (&r, br) in rows.iter().zip(b) {
                let p = tree.perm_inv[r] * M;
                for a in 0..M {
                    y[p + a] += br[a];
                }
            }
            // Position `c` done: add its products, and clear it for the next call.
            let mut take = |y: &mut [f64], c: usize| {
                let yc: [f64; M] = std::array::from_fn(|a| y[c * M + a]);
                for a in 0..M {
                    for bb in 0..M {
                        out[a][bb] += yc[a] * yc[bb];
                    }
                }
                y[c * M..(c + 1) * M].fill(0.0);
            };
            match self.symbolic.raw() {
                SymbolicCholeskyRaw::Simplicial(s) => {
                    let (cp, ri) = (s.col_ptr(), s.row_idx());
                    for &j in &reach {
                        let range = cp[j]..cp[j + 1];
                        let d = range.clone().find(|&p| ri[p] == j).expect("the diagonal is stored");
                        let yj: [f64; M] = std::array::from_fn(|a| y[j * M + a] / self.values[d]);
                        y[j * M..(j + 1) * M].copy_from_slice(&yj);
                        for p in range {
                            if ri[p] > j {
                                let l = self.values[p];
                                for a in 0..M {
                                    y[ri[p] * M + a] -= l * yj[a];
                                }
                            }
                        }
                        take(y, j);
                    }
                }
                SymbolicCholeskyRaw::Supernodal(s) => {
                    let (begin, end, val_ptr) = (s.supernode_begin(), s.supernode_end(), s.col_ptr_for_val());
                    let (mut x, mut below) = (Vec::new(), Vec::new());
                    for &k in &reach {
                        let (start, ncols) = (begin[k], end[k] - begin[k]);
                        let pattern = s.supernode(k).pattern();
                        let nrows = ncols + pattern.len();
                        // Column-major nrows × ncols: the diagonal block, then the rows of the
                        // pattern. Dense kernels: the block's triangle solved with all `M`
                        // columns at once, the rows below by one product.
                        let block =
                            MatRef::from_column_major_slice(&self.values[val_ptr[k]..val_ptr[k + 1]], nrows, ncols);
                        x.clear();
                        x.extend(
                            (0..M).flat_map(|a| (start..start + ncols).map(move |c| (c, a))).map(|(c, a)| y[c * M + a]),
                        );
                        let mut xm = MatMut::from_column_major_slice_mut(&mut x, ncols, M);
                        solve_lower_triangular_in_place(block.subrows(0, ncols), xm.rb_mut(), Par::Seq);
                        below.clear();
                        below.resize(pattern.len() * M, 0.0);
                        let bm = MatMut::from_column_major_slice_mut(&mut below, pattern.len(), M);
                        matmul(bm, Accum::Replace, block.subrows(ncols, pattern.len()), xm.rb(), 1.0, Par::Seq);
                        for a in 0..M {
                            for c in 0..ncols {
                                y[(start + c) * M + a] = x[a * ncols + c];
                            }
                            for (i, &r) in pattern.iter().enumerate() {
                                y[r * M + a] -= below[a * pattern.len() + i];
                            }
                        }
                        for c in start..start + ncols {
                            take(y, c);
                        }
                    }
                }
            }
        });
        out
    }

    /// Solves `A x = b` in place.
    pub fn solve_in_place(&self, rhs: &mut [f64]) {
        assert_eq!(rhs.len(), self.n);
        self.solve_many_in_place(rhs, 1);
    }

    /// Solves `A X = B` in place for `ncols` right-hand sides stored column-major.
    pub fn solve_many_in_place(&self, rhs: &mut [f64], ncols: usize) {
        assert_eq!(rhs.len(), self.n * ncols);
        let m = MatMut::from_column_major_slice_mut(rhs, self.n, ncols);
        let par = faer::get_global_parallelism();
        let mut mem = MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(ncols, par));
        LltRef::new(&self.symbolic, &self.values).solve_in_place_with_conj(Conj::No, m, par, MemStack::new(&mut mem));
    }

    /// The entries of `A⁻¹` inside the pattern of `L` (selected inversion).
    ///
    /// With `Z = P A⁻¹ Pᵀ = L⁻ᵀ L⁻¹`, going backwards over the columns (Takahashi, Fagan & Chen
    /// 1973; Erisman & Tinney 1975): for a column, or a supernode's columns `J`, with the rows
    /// `I` of `L` below them, `Z_IJ = −Z_II U` and `Z_JJ = L_JJ⁻ᵀ L_JJ⁻¹ − Uᵀ Z_IJ` with
    /// `U = L_IJ L_JJ⁻¹`. Every entry of `Z_II` lies in the pattern of `L` (the rows of a column
    /// form a clique of the filled graph) and belongs to a later column, so it is known by then.
    /// Supernodes run on dense blocks (faer's triangular solve and products); the cost is about
    /// the factorisation's.
    pub fn selected_inverse(&self) -> SelectedInverse {
        let tree = self.tree.clone();
        match self.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => {
                let (col_ptr, row_idx, values) = self.simplicial_selected_inverse(s.col_ptr(), s.row_idx());
                let nnz = values.len();
                SelectedInverse { layout: Layout::Columns { col_ptr, row_idx }, values, tree, nnz }
            }
            SymbolicCholeskyRaw::Supernodal(s) => {
                let (begin, end, val_ptr) = (s.supernode_begin(), s.supernode_end(), s.col_ptr_for_val());
                let patterns: Vec<&[usize]> = (0..s.n_supernodes()).map(|k| s.supernode(k).pattern()).collect();
                let par = faer::get_global_parallelism();
                let mut z = vec![0.0; self.values.len()];
                let mut nnz = 0;
                for k in (0..patterns.len()).rev() {
                    let (nc, rows) = (end[k] - begin[k], patterns[k]);
                    let np = rows.len();
                    nnz += nc * (nc + 1) / 2 + np * nc;
                    let l = MatRef::from_column_major_slice(&self.values[val_ptr[k]..val_ptr[k + 1]], nc + np, nc);
                    // X = L_JJ⁻¹, U = L_IJ X.
                    let mut x = Mat::<f64>::identity(nc, nc);
                    solve_lower_triangular_in_place(l.subrows(0, nc), x.as_mut(), par);
                    let mut u = Mat::<f64>::zeros(np, nc);
                    matmul(u.as_mut(), Accum::Replace, l.subrows(nc, np), x.as_ref(), 1.0, par);
                    // Z_II from the later supernodes' Z: the rows of I in the columns of one
                    // supernode `t` form a run of I; the rows of I from that run on lie in
                    // `t`'s row list (its columns, then its pattern), found by one merge
                    // (faer keeps the patterns sorted: its own factorisation bisects them).
                    let mut zii = Mat::<f64>::zeros(np, np);
                    let mut q0 = 0;
                    while q0 < np {
                        let t = self.tree.node_of_col[rows[q0]];
                        let (tb, te) = (begin[t], end[t]);
                        let q1 = q0 + rows[q0..].iter().take_while(|&&r| r < te).count();
                        let t_nrows = (te - tb) + patterns[t].len();
                        let mut at = Vec::with_capacity(np - q0);
                        let mut p = 0;
                        for &r in &rows[q0..] {
                            if r < te {
                                at.push(r - tb);
                            } else {
                                while patterns[t][p] < r {
                                    p += 1;
                                }
                                debug_assert_eq!(patterns[t][p], r, "selected inverse outside the pattern");
                                at.push(te - tb + p);
                            }
                        }
                        for qc in q0..q1 {
                            let col = &z[val_ptr[t] + (rows[qc] - tb) * t_nrows..];
                            for q in qc..np {
                                let v = col[at[q - q0]];
                                zii[(q, qc)] = v;
                                zii[(qc, q)] = v;
                            }
                        }
                        q0 = q1;
                    }
                    // Z_IJ = −Z_II U, Z_JJ = Xᵀ X − Uᵀ Z_IJ, into the supernode's block (the
                    // diagonal block held whole, both triangles).
                    let (mut zjj, mut zij) =
                        MatMut::from_column_major_slice_mut(&mut z[val_ptr[k]..val_ptr[k + 1]], nc + np, nc)
                            .split_at_row_mut(nc);
                    matmul(zij.rb_mut(), Accum::Replace, zii.as_ref(), u.as_ref(), -1.0, par);
                    matmul(zjj.rb_mut(), Accum::Replace, x.transpose(), x.as_ref(), 1.0, par);
                    matmul(zjj.rb_mut(), Accum::Add, u.transpose(), zij.rb(), -1.0, par);
                }
                let layout = Layout::Supernodes { symbolic: self.symbolic.clone() };
                SelectedInverse { layout, values: z, tree, nnz }
            }
        }
    }

    /// The column-by-column recurrence on faer's simplicial storage: `Z_ij = −(Σ_{k∈I} Z_ik
    /// L_kj) / L_jj`, `Z_jj = (1/L_jj − Σ_{k∈I} Z_jk L_kj) / L_jj`. Returns `Z` as a lower CSC
    /// matrix, rows sorted and the diagonal first in every column.
    fn simplicial_selected_inverse(&self, cp: &[usize], ri: &[usize]) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
        let n = self.n;
        let (mut col_ptr, mut row_idx, mut l) = (Vec::with_capacity(n + 1), Vec::new(), Vec::new());
        col_ptr.push(0);
        for j in 0..n {
            let mut col: Vec<(usize, f64)> = (cp[j]..cp[j + 1]).map(|p| (ri[p], self.values[p])).collect();
            col.sort_unstable_by_key(|e| e.0);
            row_idx.extend(col.iter().map(|e| e.0));
            l.extend(col.iter().map(|e| e.1));
            col_ptr.push(row_idx.len());
        }
        let mut z = vec![0.0; l.len()];
        let mut acc: Vec<f64> = Vec::new();
        for j in (0..n).rev() {
            let (s, e) = (col_ptr[j], col_ptr[j + 1]);
            debug_assert_eq!(row_idx[s], j, "diagonal first");
            let ljj = l[s];
            let rows = &row_idx[s + 1..e];
            let lcol = &l[s + 1..e];
            acc.clear();
            acc.resize(rows.len(), 0.0);
            // acc[a] = Σ_b Z[rows[a], rows[b]] L[rows[b], j], from the lower part of Z only:
            // every stored Z[i, k] (i ≥ k, both in `rows`) counts for (i, k) and (k, i).
            for (b, &k) in rows.iter().enumerate() {
                let (ks, ke) = (col_ptr[k], col_ptr[k + 1]);
                let mut p = ks;
                for a in b..rows.len() {
                    let i = rows[a];
                    // rows ⊆ pattern of column k below k: merge forward.
                    while p < ke && row_idx[p] < i {
                        p += 1;
                    }
                    debug_assert!(p < ke && row_idx[p] == i, "selected inverse outside the pattern");
                    let zik = z[p];
                    acc[a] += zik * lcol[b];
                    if a != b {
                        acc[b] += zik * lcol[a];
                    }
                }
            }
            let mut diag = 1.0 / ljj;
            for a in 0..rows.len() {
                let zij = -acc[a] / ljj;
                z[s + 1 + a] = zij;
                diag -= zij * lcol[a];
            }
            z[s] = diag / ljj;
        }
        (col_ptr, row_idx, z)
    }
}

/// Entries of a symmetric positive-definite matrix's inverse in the pattern of its Cholesky
/// factor, addressed in the matrix's original order.
pub struct SelectedInverse {
    layout: Layout,
    values: Vec<f64>,
    /// The factor's order and its supernodes.
    tree: Arc<EliminationTree>,
    /// Entries held in the lower triangle (those of `L`).
    nnz: usize,
}

/// Where an entry of a [`SelectedInverse`] sits: as `L`'s entries in faer's storage.
enum Layout {
    /// A lower CSC matrix, rows sorted.
    Columns { col_ptr: Vec<usize>, row_idx: Vec<usize> },
    /// Per supernode a column-major block: its columns' rows, then its pattern's.
    Supernodes { symbolic: Arc<SymbolicCholesky<usize>> },
}

impl SelectedInverse {
    /// `(A⁻¹)_ab`, or `None` when it lies outside the factor's pattern (not computed).
    pub fn get(&self, a: usize, b: usize) -> Option<f64> {
        let (pa, pb) = (self.tree.perm_inv[a], self.tree.perm_inv[b]);
        let (r, c) = if pa >= pb { (pa, pb) } else { (pb, pa) };
        match &self.layout {
            Layout::Columns { col_ptr, row_idx } => {
                let rows = &row_idx[col_ptr[c]..col_ptr[c + 1]];
                rows.binary_search(&r).ok().map(|i| self.values[col_ptr[c] + i])
            }
            Layout::Supernodes { symbolic } => {
                let SymbolicCholeskyRaw::Supernodal(s) = symbolic.raw() else { unreachable!("a supernodal layout") };
                let k = self.tree.node_of_col[c];
                let (begin, end) = (s.supernode_begin()[k], s.supernode_end()[k]);
                let pattern = s.supernode(k).pattern();
                let nrows = end - begin + pattern.len();
                let at =
                    if r < end { Some(r - begin) } else { pattern.binary_search(&r).ok().map(|i| end - begin + i) };
                at.map(|i| self.values[s.col_ptr_for_val()[k] + (c - begin) * nrows + i])
            }
        }
    }

    /// Number of entries held in the lower triangle (those of `L`).
    pub fn nnz(&self) -> usize {
        self.nnz
    }
}

/// Sets the number of threads faer may use (1 = sequential).
pub fn set_threads(threads: usize) {
    if threads <= 1 {
        faer::set_global_parallelism(faer::Par::Seq);
    } else {
        faer::set_global_parallelism(faer::Par::rayon(threads));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_a_small_spd_system_and_refactorises() {
        // A = [[4,1,0],[1,3,1],[0,1,2]] lower CSC: col0 rows 0,1; col1 rows 1,2; col2 row 2.
        let chol = SparseCholesky::new(3, vec![0, 2, 4, 5], vec![0, 1, 1, 2, 2]).unwrap();
        let f = chol.factorize(&[4.0, 1.0, 3.0, 1.0, 2.0]).unwrap();
        let x_true = [1.0, -2.0, 0.5];
        let mut b = [4.0 * 1.0 - 2.0, 1.0 - 6.0 + 0.5, -2.0 + 1.0];
        f.solve_in_place(&mut b);
        for i in 0..3 {
            assert!((b[i] - x_true[i]).abs() < 1e-12);
        }
        // Same pattern, new values.
        let f = chol.factorize(&[2.0, 0.0, 2.0, 0.0, 2.0]).unwrap();
        let mut b = [2.0, 4.0, 6.0];
        f.solve_in_place(&mut b);
        assert!((b[0] - 1.0).abs() < 1e-12 && (b[2] - 3.0).abs() < 1e-12);
    }

    #[test]
    fn a_given_ordering_factorises_to_the_same_solution_and_a_bad_one_is_refused() {
        let (col_ptr, row_idx, vals, dense) = random_spd(80, 3, 2, 7);
        let b: Vec<f64> = (0..80).map(|i| (i as f64).sin()).collect();
        let want = dense.clone().cholesky().unwrap().solve(&nalgebra::DVector::from_column_slice(&b));
        // Reversed order, and every other column first.
        let rev: Vec<usize> = (0..80).rev().collect();
        let evens: Vec<usize> = (0..80).step_by(2).chain((1..80).step_by(2)).collect();
        for perm in [rev, evens] {
            let chol = SparseCholesky::with_ordering(80, col_ptr.clone(), row_idx.clone(), Some(perm)).unwrap();
            let f = chol.factorize(&vals).unwrap();
            let mut x = b.clone();
            f.solve_in_place(&mut x);
            for i in 0..80 {
                assert!((x[i] - want[i]).abs() < 1e-10 * want.amax());
            }
            // The selected inverse reads the permutation too.
            let inv = dense.clone().try_inverse().unwrap();
            let sel = f.selected_inverse();
            assert!((sel.get(3, 3).unwrap() - inv[(3, 3)]).abs() < 1e-10 * inv.amax());
        }
        for bad in [vec![0; 80], (1..=80).collect::<Vec<_>>(), (0..79).collect()] {
            assert!(SparseCholesky::with_ordering(80, col_ptr.clone(), row_idx.clone(), Some(bad)).is_err());
        }
    }

    #[test]
    fn reports_an_indefinite_matrix() {
        let chol = SparseCholesky::new(2, vec![0, 2, 3], vec![0, 1, 1]).unwrap();
        assert!(matches!(chol.factorize(&[1.0, 2.0, 1.0]), Err(FactorError::NotPositiveDefinite { .. })));
    }

    /// A random sparse SPD matrix: banded couplings plus random far ones with `extra`
    /// off-diagonals per column, diagonally dominant. Returns the lower CSC and the dense copy.
    fn random_spd(
        n: usize,
        band: usize,
        extra: usize,
        seed: u64,
    ) -> (Vec<usize>, Vec<usize>, Vec<f64>, nalgebra::DMatrix<f64>) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut dense = nalgebra::DMatrix::<f64>::zeros(n, n);
        for j in 0..n {
            for i in j + 1..(j + 1 + band).min(n) {
                let v = rng.random_range(-1.0..1.0);
                dense[(i, j)] = v;
                dense[(j, i)] = v;
            }
            for _ in 0..extra {
                let i = rng.random_range(0..n);
                if i != j {
                    let v = rng.random_range(-1.0..1.0);
                    dense[(i, j)] = v;
                    dense[(j, i)] = v;
                }
            }
        }
        for j in 0..n {
            let off: f64 = (0..n).filter(|&i| i != j).map(|i| dense[(i, j)].abs()).sum();
            dense[(j, j)] = off + rng.random_range(0.5..2.0);
        }
        let (mut col_ptr, mut row_idx, mut vals) = (vec![0], Vec::new(), Vec::new());
        for j in 0..n {
            for i in j..n {
                if i == j || dense[(i, j)] != 0.0 {
                    row_idx.push(i);
                    vals.push(dense[(i, j)]);
                }
            }
            col_ptr.push(row_idx.len());
        }
        (col_ptr, row_idx, vals, dense)
    }

    /// `Bᵀ A⁻¹ B` by the forward solve over the reach equals the dense inverse's, for both of
    /// faer's storages, AMD and a given ordering, and rows anywhere in the matrix (the first,
    /// the last, scattered ones, one repeated, every fifth), call after call on one thread (the
    /// scratch left clean).
    #[test]
    fn the_inverse_quadratic_form_of_sparse_columns_equals_the_dense_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut seen = [false; 2];
        for (n, band, extra, seed) in [(40, 1, 1, 1), (60, 2, 2, 2), (120, 12, 6, 3), (200, 30, 10, 4)] {
            let (col_ptr, row_idx, vals, dense) = random_spd(n, band, extra, seed);
            let inv = dense.clone().try_inverse().unwrap();
            let rev: Vec<usize> = (0..n).rev().collect();
            for perm in [None, Some(rev)] {
                let chol = SparseCholesky::with_ordering(n, col_ptr.clone(), row_idx.clone(), perm).unwrap();
                seen[chol.is_supernodal() as usize] = true;
                let f = chol.factorize(&vals).unwrap();
                for rows in [vec![0], vec![n - 1], vec![n / 2, 3, n - 2, 7, 3], (0..n).step_by(5).collect::<Vec<_>>()] {
                    let m = 3;
                    let b: Vec<[f64; 3]> =
                        (0..rows.len()).map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0))).collect();
                    let got = f.inverse_quadratic_form(&rows, &b);
                    let mut bd = nalgebra::DMatrix::<f64>::zeros(n, m);
                    for a in 0..m {
                        for (l, &r) in rows.iter().enumerate() {
                            bd[(r, a)] += b[l][a];
                        }
                    }
                    let want = bd.transpose() * &inv * &bd;
                    let scale = want.amax();
                    for a in 0..m {
                        for c in 0..m {
                            let (g, w) = (got[a][c], want[(a, c)]);
                            assert!((g - w).abs() < 1e-12 * scale, "n {n}, rows {rows:?}: ({a},{c}) {g} vs {w}");
                        }
                    }
                }
            }
        }
        assert_eq!(seen, [true, true], "simplicial and supernodal both tested");
    }

    /// Every selected-inverse entry equals the dense inverse's, every entry of the matrix's own
    /// pattern is among them, and both of faer's storages (simplicial, supernodal) are covered.
    #[test]
    fn selected_inverse_equals_the_dense_inverse_in_the_factor_pattern() {
        let mut seen = [false; 2];
        for (n, band, extra, seed) in [(40, 1, 1, 1), (60, 2, 2, 2), (120, 12, 6, 3), (200, 30, 10, 4)] {
            let (col_ptr, row_idx, vals, dense) = random_spd(n, band, extra, seed);
            let chol = SparseCholesky::new(n, col_ptr.clone(), row_idx.clone()).unwrap();
            seen[chol.is_supernodal() as usize] = true;
            let f = chol.factorize(&vals).unwrap();
            let sel = f.selected_inverse();
            let inv = dense.clone().try_inverse().unwrap();
            let scale = inv.amax();
            let mut checked = 0;
            for a in 0..n {
                for b in 0..n {
                    if let Some(v) = sel.get(a, b) {
                        assert!((v - inv[(a, b)]).abs() < 1e-12 * scale, "n {n}: ({a},{b}) {v} vs {}", inv[(a, b)]);
                        checked += 1;
                    }
                }
            }
            assert_eq!(checked, 2 * sel.nnz() - n, "n {n}: symmetric lookups");
            for j in 0..n {
                for &i in &row_idx[col_ptr[j]..col_ptr[j + 1]] {
                    assert!(sel.get(i, j).is_some(), "n {n}: ({i},{j}) of A missing");
                }
            }
            // Fill beyond the pattern of A exists in these matrices, so the lookups go beyond it.
            assert!(sel.nnz() > row_idx.len(), "n {n}: no fill");
        }
        assert_eq!(seen, [true, true], "simplicial and supernodal both tested");
    }
}
