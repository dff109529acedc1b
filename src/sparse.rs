//! Sparse symmetric positive-definite factorisation. The only module that talks to faer, so
//! its API churn stays here.
//!
//! The matrix is given once as a lower-triangular CSC pattern; the symbolic analysis (fill
//! reducing ordering, elimination tree) is done once in [`SparseCholesky::new`], and every
//! numeric factorisation afterwards reuses it.

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::linalg::LltError;
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::{MatMut, Side};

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
    symbolic: SymbolicLlt<usize>,
}

/// A numeric factorisation `A = L Lᵀ`.
pub struct CholeskyFactor {
    llt: Llt<usize, f64>,
    n: usize,
}

impl SparseCholesky {
    /// `col_ptr` (n+1 entries) and `row_idx` describe the lower triangle (row ≥ col) of an
    /// n×n symmetric matrix, rows sorted within each column.
    pub fn new(n: usize, col_ptr: Vec<usize>, row_idx: Vec<usize>) -> Result<Self, FactorError> {
        let pattern = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
        let symbolic =
            SymbolicLlt::try_new(pattern.as_ref(), Side::Lower).map_err(|e| FactorError::Other(format!("{e:?}")))?;
        Ok(Self { pattern, symbolic })
    }

    pub fn nnz(&self) -> usize {
        self.pattern.row_idx().len()
    }

    pub fn dim(&self) -> usize {
        self.pattern.nrows()
    }

    /// Numeric factorisation of the matrix whose lower-triangle values follow the pattern.
    pub fn factorize(&self, values: &[f64]) -> Result<CholeskyFactor, FactorError> {
        let mat = SparseColMatRef::new(self.pattern.as_ref(), values);
        match Llt::try_new_with_symbolic(self.symbolic.clone(), mat, Side::Lower) {
            Ok(llt) => Ok(CholeskyFactor { llt, n: self.dim() }),
            Err(LltError::Numeric(faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index })) => {
                Err(FactorError::NotPositiveDefinite { index: Some(index) })
            }
            Err(e) => Err(FactorError::Other(format!("{e:?}"))),
        }
    }
}

impl CholeskyFactor {
    /// Solves `A x = b` in place.
    pub fn solve_in_place(&self, rhs: &mut [f64]) {
        assert_eq!(rhs.len(), self.n);
        let m = MatMut::from_column_major_slice_mut(rhs, self.n, 1);
        self.llt.solve_in_place(m);
    }

    /// Solves `A X = B` in place for `ncols` right-hand sides stored column-major.
    pub fn solve_many_in_place(&self, rhs: &mut [f64], ncols: usize) {
        assert_eq!(rhs.len(), self.n * ncols);
        let m = MatMut::from_column_major_slice_mut(rhs, self.n, ncols);
        self.llt.solve_in_place(m);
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
    fn reports_an_indefinite_matrix() {
        let chol = SparseCholesky::new(2, vec![0, 2, 3], vec![0, 1, 1]).unwrap();
        assert!(matches!(chol.factorize(&[1.0, 2.0, 1.0]), Err(FactorError::NotPositiveDefinite { .. })));
    }
}
