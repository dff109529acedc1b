//! Preconditioned conjugate gradients for the reduced camera system (the iterative Schur
//! option of [`super::lsq`]): a symmetric matrix-vector product on the lower-triangular CSC
//! that the direct path factorises, a block-Jacobi preconditioner and the CG iteration with a
//! relative-residual stopping rule (inexact forcing).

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
/// parallel over column ranges of about equal entries, each range into its own buffer.
pub struct SymMatvec {
    ranges: Vec<(usize, usize)>,
    bufs: Vec<Vec<f64>>,
}

impl SymMatvec {
    pub fn new(n: usize, col_ptr: &[usize], parts: usize) -> Self {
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
        Self { ranges, bufs }
    }

    pub fn apply(&mut self, col_ptr: &[usize], row_idx: &[usize], values: &[f64], x: &[f64], y: &mut [f64]) {
        let one = |(c0, c1): (usize, usize), y: &mut [f64]| {
            y.fill(0.0);
            for j in c0..c1 {
                let xj = x[j];
                let mut yj = 0.0;
                for p in col_ptr[j]..col_ptr[j + 1] {
                    let (i, v) = (row_idx[p], values[p]);
                    if i == j {
                        yj += v * xj;
                    } else {
                        y[i] += v * xj;
                        yj += v * x[i];
                    }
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

/// Block-Jacobi preconditioner: the inverse of `A`'s diagonal blocks, by their Cholesky
/// factors.
pub struct BlockJacobi {
    /// Block `k` covers rows `offsets[k]..offsets[k + 1]`.
    offsets: Vec<usize>,
    /// Per block its `d × d` lower Cholesky factor, row-major, at `starts[k]`.
    starts: Vec<usize>,
    factors: Vec<f64>,
}

impl BlockJacobi {
    /// `block(k, m)` writes diagonal block `k` (`d × d`, row-major, both triangles) into `m`.
    pub fn new(offsets: Vec<usize>, block: impl Fn(usize, &mut [f64]) + Sync) -> Result<Self, PcgError> {
        let nb = offsets.len() - 1;
        let mut starts = Vec::with_capacity(nb + 1);
        let mut s = 0;
        for k in 0..nb {
            starts.push(s);
            let d = offsets[k + 1] - offsets[k];
            s += d * d;
        }
        starts.push(s);
        let mut factors = vec![0.0; s];
        // Split the flat storage into one slice per block, then factor them in parallel.
        let mut slices = Vec::with_capacity(nb);
        let mut rest = &mut factors[..];
        for k in 0..nb {
            let (a, b) = rest.split_at_mut(starts[k + 1] - starts[k]);
            slices.push(a);
            rest = b;
        }
        let bad = slices
            .into_par_iter()
            .enumerate()
            .filter_map(|(k, m)| {
                let d = offsets[k + 1] - offsets[k];
                block(k, m);
                (!cholesky_in_place(m, d)).then_some(k)
            })
            .min();
        match bad {
            Some(k) => Err(PcgError::Preconditioner(k)),
            None => Ok(Self { offsets, starts, factors }),
        }
    }

    /// `z = M⁻¹ r`.
    pub fn apply(&self, r: &[f64], z: &mut [f64]) {
        let nb = self.offsets.len() - 1;
        for k in 0..nb {
            let (o, d) = (self.offsets[k], self.offsets[k + 1] - self.offsets[k]);
            let l = &self.factors[self.starts[k]..self.starts[k + 1]];
            let z = &mut z[o..o + d];
            z.copy_from_slice(&r[o..o + d]);
            // L y = r, then Lᵀ z = y.
            for i in 0..d {
                let mut v = z[i];
                for j in 0..i {
                    v -= l[i * d + j] * z[j];
                }
                z[i] = v / l[i * d + i];
            }
            for i in (0..d).rev() {
                let mut v = z[i];
                for j in i + 1..d {
                    v -= l[j * d + i] * z[j];
                }
                z[i] = v / l[i * d + i];
            }
        }
    }
}

/// Lower Cholesky factor of the symmetric `d × d` row-major `m` in place (upper part zeroed);
/// false when a pivot is not positive (or not finite).
fn cholesky_in_place(m: &mut [f64], d: usize) -> bool {
    for j in 0..d {
        let mut s = m[j * d + j];
        for k in 0..j {
            s -= m[j * d + k] * m[j * d + k];
        }
        if !(s > 0.0 && s.is_finite()) {
            return false;
        }
        let ljj = s.sqrt();
        m[j * d + j] = ljj;
        for i in j + 1..d {
            let mut v = m[i * d + j];
            for k in 0..j {
                v -= m[i * d + k] * m[j * d + k];
            }
            m[i * d + j] = v / ljj;
        }
        for i in 0..j {
            m[i * d + j] = 0.0;
        }
    }
    true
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
            let mut mv = SymMatvec::new(n, &cp, parts);
            let mut y = vec![0.0; n];
            mv.apply(&cp, &ri, &v, &x, &mut y);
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
        let pre = BlockJacobi::new(offsets.clone(), |k, out| {
            let (o, d) = (offsets[k], offsets[k + 1] - offsets[k]);
            for i in 0..d {
                for j in 0..d {
                    out[i * d + j] = m[(o + i, o + j)];
                }
            }
        })
        .unwrap();
        let mut mv = SymMatvec::new(n, &cp, 2);
        let (mut x, mut r) = (vec![0.0; n], Vec::new());
        let stop = |r_tol, q_tol| PcgStop { r_tol, q_tol, max_iter: 500 };
        let its =
            pcg(|p, q| mv.apply(&cp, &ri, &v, p, q), |r, z| pre.apply(r, z), &b, &mut x, &mut r, stop(1e-13, None))
                .unwrap();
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
            pcg(|p, q| mv.apply(&cp, &ri, &v, p, q), |r, z| pre.apply(r, z), &b, &mut x, &mut r, stop(1e-2, None))
                .unwrap();
        assert!(its_loose < its);
        let bn = b.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(r.iter().map(|v| v * v).sum::<f64>().sqrt() <= 1e-2 * bn);
        // The quadratic-model rule stops earlier still, at a step that lowers the model by
        // most of what the exact solve does (Q* = −½ bᵀx*).
        let its_q = pcg(
            |p, q| mv.apply(&cp, &ri, &v, p, q),
            |r, z| pre.apply(r, z),
            &b,
            &mut x,
            &mut r,
            stop(1e-13, Some(0.1)),
        )
        .unwrap();
        let q_star = -0.5 * want.iter().zip(&b).map(|(x, b)| x * b).sum::<f64>();
        let q = -0.5 * x.iter().zip(b.iter().zip(&r)).map(|(x, (b, r))| x * (b + r)).sum::<f64>();
        assert!(its_q < its && q < 0.0 && q / q_star > 0.5, "{its_q} iterations, Q {q} of {q_star}");
    }

    #[test]
    fn a_block_that_is_not_positive_definite_is_named() {
        let offsets = vec![0, 2, 4];
        let err = BlockJacobi::new(offsets, |k, m| {
            // Block 1 is [[1, 2], [2, 1]]: indefinite.
            let off = if k == 1 { 2.0 } else { 0.5 };
            m.copy_from_slice(&[1.0, off, off, 1.0]);
        })
        .err();
        assert_eq!(err, Some(PcgError::Preconditioner(1)));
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
