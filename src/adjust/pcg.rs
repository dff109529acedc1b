//! Preconditioned conjugate gradients for the reduced camera system (the iterative Schur
//! option of [`super::lsq`]): symmetric matrix-vector products on the lower-triangular CSC
//! that the direct path factorises (by block pairs from a copy, or by runs of rows in place),
//! a block-Jacobi preconditioner with the global unknowns deflated, and the CG iteration with
//! inexact forcing.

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

/// `parts` consecutive ranges of the items `0..ptr.len() − 1` holding about equal entries,
/// item `i` holding `ptr[i]..ptr[i + 1]` (empty ranges dropped): one per worker.
fn even_ranges(ptr: &[usize], parts: usize) -> Vec<(usize, usize)> {
    let (parts, n) = (parts.max(1), ptr.len() - 1);
    let total = ptr[n];
    let mut ranges = Vec::with_capacity(parts);
    let mut start = 0;
    for k in 1..=parts {
        let target = total * k / parts;
        let mut end = start;
        while end < n && (ptr[end + 1] <= target || k == parts) {
            end += 1;
        }
        if end > start {
            ranges.push((start, end));
        }
        start = end;
    }
    ranges
}

/// `y = Σ` of `one` over the ranges, the first into `y`, the others into `bufs` in parallel.
fn split_product(
    ranges: &[(usize, usize)],
    bufs: &mut [Vec<f64>],
    y: &mut [f64],
    one: impl Fn((usize, usize), &mut [f64]) + Sync,
) {
    match ranges.len() {
        0 => y.fill(0.0),
        1 => one(ranges[0], y),
        _ => {
            rayon::join(|| one(ranges[0], y), || bufs.par_iter_mut().zip(&ranges[1..]).for_each(|(b, &r)| one(r, b)));
            for b in bufs.iter() {
                for (a, v) in y.iter_mut().zip(b) {
                    *a += v;
                }
            }
        }
    }
}

impl SymMatvec {
    pub fn new(n: usize, col_ptr: &[usize], row_idx: &[usize], parts: usize) -> Self {
        let ranges = even_ranges(&col_ptr[..=n], parts);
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
        split_product(&self.ranges, &mut self.bufs, y, one);
    }
}

/// [`SymMatvec`]'s product for a matrix made of dense blocks: the unknowns split into
/// consecutive blocks (an image's six, a mounting's three), and every stored block pair is
/// complete (as the reduced camera system's is: a pair is registered whole). [`Self::load`]
/// copies the entries block pair by block pair (each pair's `d_I × d_J` values contiguous,
/// column-major; a diagonal block whole), in f64 or rounded to f32; [`Self::apply`] then reads
/// that copy front to back, `y_I += B x_J` and `y_J += Bᵀ x_I` in one pass over each `B`,
/// with the pair's dimensions known at compile time for the usual ones (6×6, 3×6, 6×3).
/// (Read in the CSC's own layout, the six columns of a block pair are six streams: at
/// 10,000 images, 28 MB of `S`, that took twice the time of [`SymMatvec`]'s one stream.)
pub struct BlockMatvec {
    /// Block `b` holds scalars `starts[b]..starts[b + 1]`.
    starts: Vec<usize>,
    /// Per block column `J`, its row blocks below the diagonal block, in the CSC's order:
    /// `below[below_ptr[J]..below_ptr[J + 1]]`.
    below_ptr: Vec<usize>,
    below: Vec<u32>,
    /// Where block column `J`'s pairs (its diagonal block first) start in the copy.
    packed_ptr: Vec<usize>,
    col_ptr: Vec<usize>,
    /// The copy: f64, or f32 where [`Self::load`] was asked for it and the entries fit.
    packed_f64: Vec<f64>,
    packed_f32: Vec<f32>,
    single: bool,
    /// Ranges of block columns of about equal entries, one per worker, each but the first into
    /// its own buffer.
    ranges: Vec<(usize, usize)>,
    bufs: Vec<Vec<f64>>,
}

impl BlockMatvec {
    /// The product's plan for the lower-triangular CSC `(col_ptr, row_idx)` over the blocks
    /// `starts`, or `None` where the pattern is not made of complete blocks (then
    /// [`SymMatvec`] serves).
    pub fn new(col_ptr: &[usize], row_idx: &[usize], starts: &[usize], parts: usize) -> Option<Self> {
        let n = *starts.last()?;
        if starts[0] != 0
            || starts.windows(2).any(|w| w[1] <= w[0] || w[1] - w[0] > MAX_BLOCK)
            || col_ptr.len() != n + 1
        {
            return None;
        }
        let dim = |b: usize| starts[b + 1] - starts[b];
        let mut block_of = vec![0u32; n];
        for b in 0..starts.len() - 1 {
            block_of[starts[b]..starts[b + 1]].fill(b as u32);
        }
        let nb = starts.len() - 1;
        let (mut below_ptr, mut below, mut packed_ptr) = (vec![0], Vec::new(), vec![0]);
        for jb in 0..nb {
            // The first column of the block gives the row blocks; every column must then hold
            // its part of the diagonal block (rows from its own on) and those blocks whole.
            let (c0, c1) = (starts[jb], starts[jb + 1]);
            let first = &row_idx[col_ptr[c0]..col_ptr[c0 + 1]];
            let d = c1 - c0;
            if first.len() < d || first[..d].iter().enumerate().any(|(k, &r)| r != c0 + k) {
                return None;
            }
            let mut p = d;
            let mut size = d * d;
            while p < first.len() {
                let ib = block_of[first[p]] as usize;
                if ib <= jb {
                    return None;
                }
                below.push(ib as u32);
                p += dim(ib);
                size += dim(ib) * d;
            }
            let blocks = &below[below_ptr[jb]..];
            for j in c0..c1 {
                let col = &row_idx[col_ptr[j]..col_ptr[j + 1]];
                let mut want =
                    (j..c1).chain(blocks.iter().flat_map(|&ib| starts[ib as usize]..starts[ib as usize + 1]));
                if col.len() != c1 - j + blocks.iter().map(|&ib| dim(ib as usize)).sum::<usize>()
                    || !col.iter().all(|&r| want.next() == Some(r))
                {
                    return None;
                }
            }
            below_ptr.push(below.len());
            packed_ptr.push(packed_ptr[jb] + size);
        }
        let ranges = even_ranges(&packed_ptr, parts);
        let bufs = ranges.iter().skip(1).map(|_| vec![0.0; n]).collect();
        Some(Self {
            starts: starts.to_vec(),
            below_ptr,
            below,
            packed_ptr,
            col_ptr: col_ptr.to_vec(),
            packed_f64: Vec::new(),
            packed_f32: Vec::new(),
            single: false,
            ranges,
            bufs,
        })
    }

    /// Copies the CSC's `values` into the block layout, rounded to f32 with `single`. Entries
    /// below f32's normal range become zero (no subnormal products); where one lies beyond
    /// its range the copy stays f64. Returns whether the copy is f32.
    pub fn load(&mut self, values: &[f64], single: bool) -> bool {
        let total = *self.packed_ptr.last().unwrap_or(&0);
        if single {
            // One pass: rounded as it is copied, and redone in f64 only if an entry did not fit.
            let fits = std::cell::Cell::new(true);
            self.packed_f32.resize(total, 0.0);
            let mut packed = std::mem::take(&mut self.packed_f32);
            self.pack(values, &mut packed, |v| {
                fits.set(fits.get() & (v.abs() <= f32::MAX as f64));
                if v.abs() < f32::MIN_POSITIVE as f64 {
                    0.0
                } else {
                    v as f32
                }
            });
            self.packed_f32 = packed;
            if fits.get() {
                self.packed_f64 = Vec::new();
                self.single = true;
                return true;
            }
        }
        self.packed_f32 = Vec::new();
        self.packed_f64.resize(total, 0.0);
        let mut packed = std::mem::take(&mut self.packed_f64);
        self.pack(values, &mut packed, |v| v);
        self.packed_f64 = packed;
        self.single = false;
        false
    }

    fn pack<T: Copy>(&self, values: &[f64], packed: &mut [T], round: impl Fn(f64) -> T) {
        let (starts, col_ptr) = (&self.starts, &self.col_ptr);
        for jb in 0..starts.len() - 1 {
            let (c0, c1) = (starts[jb], starts[jb + 1]);
            let d = c1 - c0;
            let out = &mut packed[self.packed_ptr[jb]..self.packed_ptr[jb + 1]];
            let below = &self.below[self.below_ptr[jb]..self.below_ptr[jb + 1]];
            for c in 0..d {
                let col = &values[col_ptr[c0 + c]..col_ptr[c0 + c + 1]];
                // The diagonal block's rows c.. (and their mirror), then each block below.
                for r in c..d {
                    let v = round(col[r - c]);
                    out[c * d + r] = v;
                    out[r * d + c] = v;
                }
                let (mut at, mut from) = (d * d, d - c);
                for &ib in below {
                    let di = starts[ib as usize + 1] - starts[ib as usize];
                    for (o, &v) in out[at + c * di..at + (c + 1) * di].iter_mut().zip(&col[from..from + di]) {
                        *o = round(v);
                    }
                    at += di * d;
                    from += di;
                }
            }
        }
    }

    /// `y = A x` from the copy of the last [`Self::load`]; the products are summed in f64.
    pub fn apply(&mut self, x: &[f64], y: &mut [f64]) {
        let mut bufs = std::mem::take(&mut self.bufs);
        let this = &*self;
        let wide = crate::adjust::simd::wide_available();
        let one = |range: (usize, usize), y: &mut [f64]| match (this.single, wide) {
            // SAFETY: `wide_available` checked that this CPU has the features.
            (true, true) => unsafe { this.columns_wide(range, &this.packed_f32, x, y) },
            (false, true) => unsafe { this.columns_wide(range, &this.packed_f64, x, y) },
            (true, false) => this.columns::<f32, false>(range, &this.packed_f32, x, y),
            (false, false) => this.columns::<f64, false>(range, &this.packed_f64, x, y),
        };
        split_product(&self.ranges, &mut bufs, y, one);
        self.bufs = bufs;
    }

    /// [`Self::columns`] compiled for AVX2: the 6- and 3-row block pairs run four lanes wide.
    ///
    /// # Safety
    /// The CPU must have AVX2 ([`crate::adjust::simd::wide_available`]).
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
    unsafe fn columns_wide<T: Entry>(&self, range: (usize, usize), packed: &[T], x: &[f64], y: &mut [f64]) {
        self.columns::<T, true>(range, packed, x, y)
    }

    /// `y = Σ_J A[.., J] x_J` over the block columns `J` of `range` (y zeroed first).
    #[inline(always)]
    fn columns<T: Entry, const WIDE: bool>(&self, (b0, b1): (usize, usize), packed: &[T], x: &[f64], y: &mut [f64]) {
        let (starts, below_ptr, below) = (&self.starts, &self.below_ptr, &self.below);
        y.fill(0.0);
        for jb in b0..b1 {
            let (c0, c1) = (starts[jb], starts[jb + 1]);
            let d = c1 - c0;
            let mut yj = [0.0f64; MAX_BLOCK];
            let xj = &x[c0..c1];
            let mut at = self.packed_ptr[jb];
            // The diagonal block, whole.
            let diag = &packed[at..at + d * d];
            match (d, WIDE) {
                // SAFETY (WIDE): as for the pairs below.
                (6, true) => unsafe { wide::diagonal6(diag, xj, &mut yj) },
                // At a fixed size the loops unroll (at 6, run-time sizes took about 290
                // instructions per block, a sixth of the product).
                (6, false) => diagonal_fixed::<T, 6>(diag, xj, &mut yj),
                _ => {
                    for c in 0..d {
                        for r in 0..d {
                            yj[r] += diag[c * d + r].into() * xj[c];
                        }
                    }
                }
            }
            at += d * d;
            for &ib in &below[below_ptr[jb]..below_ptr[jb + 1]] {
                let (r0, r1) = (starts[ib as usize], starts[ib as usize + 1]);
                let di = r1 - r0;
                let b = &packed[at..at + di * d];
                at += di * d;
                let (xi, yi) = (&x[r0..r1], &mut y[r0..r1]);
                // SAFETY (WIDE): only in the copy compiled for AVX2, which runs where the CPU
                // has it.
                match (di, d, WIDE) {
                    (6, 6, true) => unsafe { wide::pair::<T, 6, 6>(b, xi, xj, yi, &mut yj) },
                    (3, 6, true) => unsafe { wide::pair::<T, 3, 6>(b, xi, xj, yi, &mut yj) },
                    (6, 3, true) => unsafe { wide::pair::<T, 6, 3>(b, xi, xj, yi, &mut yj) },
                    (6, 6, false) => pair::<T, 6, 6>(b, xi, xj, yi, &mut yj),
                    (3, 6, false) => pair::<T, 3, 6>(b, xi, xj, yi, &mut yj),
                    (6, 3, false) => pair::<T, 6, 3>(b, xi, xj, yi, &mut yj),
                    (3, 3, _) => pair::<T, 3, 3>(b, xi, xj, yi, &mut yj),
                    _ => pair_dyn(b, (di, d), xi, xj, yi, &mut yj),
                }
            }
            for c in 0..d {
                y[c0 + c] += yj[c];
            }
        }
    }
}

/// An entry type of [`BlockMatvec`]'s copy: f64, or f32 read into f64 lanes.
pub trait Entry: Copy + Into<f64> + Sync + Send {
    /// Four entries from `p` as f64 lanes.
    ///
    /// # Safety
    /// AVX2, and `p..p + 4` readable.
    #[cfg(target_arch = "x86_64")]
    unsafe fn load4(p: *const Self) -> std::arch::x86_64::__m256d;
    /// Two entries from `p` as f64 lanes.
    ///
    /// # Safety
    /// AVX2, and `p..p + 2` readable.
    #[cfg(target_arch = "x86_64")]
    unsafe fn load2(p: *const Self) -> std::arch::x86_64::__m128d;
}

impl Entry for f64 {
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load4(p: *const f64) -> std::arch::x86_64::__m256d {
        // SAFETY: the caller's promise.
        unsafe { std::arch::x86_64::_mm256_loadu_pd(p) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load2(p: *const f64) -> std::arch::x86_64::__m128d {
        // SAFETY: the caller's promise.
        unsafe { std::arch::x86_64::_mm_loadu_pd(p) }
    }
}

impl Entry for f32 {
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load4(p: *const f32) -> std::arch::x86_64::__m256d {
        // SAFETY: the caller's promise.
        unsafe { std::arch::x86_64::_mm256_cvtps_pd(std::arch::x86_64::_mm_loadu_ps(p)) }
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load2(p: *const f32) -> std::arch::x86_64::__m128d {
        use std::arch::x86_64::{_mm_castpd_ps, _mm_cvtps_pd, _mm_load_sd};
        // SAFETY: the caller's promise (8 bytes: two f32).
        unsafe { _mm_cvtps_pd(_mm_castpd_ps(_mm_load_sd(p as *const f64))) }
    }
}

/// The widest block [`BlockMatvec`] takes (the reduced system's are 6 wide at most, a BAL
/// camera's 9; wider blocks are left to [`SymMatvec`]).
const MAX_BLOCK: usize = 16;

/// One `DI × DJ` block pair `b` (column-major) of [`BlockMatvec`]: `y_I += B x_J`,
/// `y_J += Bᵀ x_I`.
#[inline(always)]
fn pair<T: Entry, const DI: usize, const DJ: usize>(
    b: &[T],
    xi: &[f64],
    xj: &[f64],
    yi: &mut [f64],
    yj: &mut [f64; MAX_BLOCK],
) {
    pair_dyn(b, (DI, DJ), xi, xj, yi, yj)
}

/// `y_J += D x_J` for a whole `D × D` diagonal block `diag` (column-major).
#[inline(always)]
fn diagonal_fixed<T: Entry, const D: usize>(diag: &[T], xj: &[f64], yj: &mut [f64; MAX_BLOCK]) {
    let (diag, xj): (&[T], &[f64; D]) = (&diag[..D * D], xj.try_into().expect("block columns"));
    for c in 0..D {
        for r in 0..D {
            yj[r] += diag[c * D + r].into() * xj[c];
        }
    }
}

/// [`pair`] for dimensions `(di, dj)` known at run time only (inlined with constants, it is
/// [`pair`]'s fixed-length code).
#[inline(always)]
fn pair_dyn<T: Entry>(
    b: &[T],
    (di, dj): (usize, usize),
    xi: &[f64],
    xj: &[f64],
    yi: &mut [f64],
    yj: &mut [f64; MAX_BLOCK],
) {
    let (b, xi, xj, yi) = (&b[..di * dj], &xi[..di], &xj[..dj], &mut yi[..di]);
    for c in 0..dj {
        let mut dot = 0.0;
        for r in 0..di {
            let v: f64 = b[c * di + r].into();
            yi[r] += v * xj[c];
            dot += v * xi[r];
        }
        yj[c] += dot;
    }
}

#[cfg(target_arch = "x86_64")]
mod wide {
    use super::{Entry, MAX_BLOCK};
    use std::arch::x86_64::*;

    /// As [`super::diagonal_fixed`] at 6: `y_J` in registers over the block's columns.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn diagonal6<T: Entry>(diag: &[T], xj: &[f64], yj: &mut [f64; MAX_BLOCK]) {
        let diag: &[T; 36] = diag.try_into().expect("a 6 x 6 block");
        let xj: &[f64; 6] = xj.try_into().expect("6 columns");
        // SAFETY: AVX2 by the caller's promise; the loads and stores are within the arrays.
        unsafe {
            let p = diag.as_ptr();
            let (mut ya, mut yb) = (_mm256_loadu_pd(yj.as_ptr()), _mm_loadu_pd(yj.as_ptr().add(4)));
            for (c, &s) in xj.iter().enumerate() {
                let (va, vb) = (T::load4(p.add(c * 6)), T::load2(p.add(c * 6 + 4)));
                ya = _mm256_add_pd(ya, _mm256_mul_pd(va, _mm256_set1_pd(s)));
                yb = _mm_add_pd(yb, _mm_mul_pd(vb, _mm_set1_pd(s)));
            }
            _mm256_storeu_pd(yj.as_mut_ptr(), ya);
            _mm_storeu_pd(yj.as_mut_ptr().add(4), yb);
        }
    }

    /// As [`super::pair`] for 6 or 3 rows, four lanes wide: `y_I` stays in registers over the
    /// pair's columns, each column's dot with `x_I` is summed across its lanes. The sums run
    /// in another order than the plain kernel's (the CG's products need not agree bit for bit
    /// across CPUs; the assembly's do).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn pair<T: Entry, const DI: usize, const DJ: usize>(
        b: &[T],
        xi: &[f64],
        xj: &[f64],
        yi: &mut [f64],
        yj: &mut [f64; MAX_BLOCK],
    ) {
        assert!(DI == 6 || DI == 3);
        let b: &[T] = &b[..DI * DJ];
        let (xi, xj): (&[f64; DI], &[f64; DJ]) = (xi.try_into().unwrap(), xj.try_into().unwrap());
        let yi: &mut [f64; DI] = yi.try_into().unwrap();
        // SAFETY: AVX2 by the caller's promise; every load and store is within the slices
        // checked here (DI · DJ entries, DI values of x_I and y_I).
        unsafe {
            let p = b.as_ptr();
            if DI == 6 {
                let (xa, xb) = (_mm256_loadu_pd(xi.as_ptr()), _mm_loadu_pd(xi.as_ptr().add(4)));
                let (mut ya, mut yb) = (_mm256_loadu_pd(yi.as_ptr()), _mm_loadu_pd(yi.as_ptr().add(4)));
                for c in 0..DJ {
                    let (va, vb) = (T::load4(p.add(c * DI)), T::load2(p.add(c * DI + 4)));
                    let s = xj[c];
                    ya = _mm256_add_pd(ya, _mm256_mul_pd(va, _mm256_set1_pd(s)));
                    yb = _mm_add_pd(yb, _mm_mul_pd(vb, _mm_set1_pd(s)));
                    let da = _mm256_mul_pd(va, xa);
                    let d2 = _mm_add_pd(
                        _mm_add_pd(_mm256_castpd256_pd128(da), _mm256_extractf128_pd(da, 1)),
                        _mm_mul_pd(vb, xb),
                    );
                    yj[c] += _mm_cvtsd_f64(_mm_add_sd(d2, _mm_unpackhi_pd(d2, d2)));
                }
                _mm256_storeu_pd(yi.as_mut_ptr(), ya);
                _mm_storeu_pd(yi.as_mut_ptr().add(4), yb);
            } else {
                let xa = _mm_loadu_pd(xi.as_ptr());
                let mut ya = _mm_loadu_pd(yi.as_ptr());
                let (x2, mut y2) = (xi[2], yi[2]);
                for c in 0..DJ {
                    let va = T::load2(p.add(c * DI));
                    let v2: f64 = b[c * DI + 2].into();
                    let s = xj[c];
                    ya = _mm_add_pd(ya, _mm_mul_pd(va, _mm_set1_pd(s)));
                    y2 += v2 * s;
                    let d2 = _mm_mul_pd(va, xa);
                    yj[c] += _mm_cvtsd_f64(_mm_add_sd(d2, _mm_unpackhi_pd(d2, d2))) + v2 * x2;
                }
                _mm_storeu_pd(yi.as_mut_ptr(), ya);
                yi[2] = y2;
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod wide {
    use super::{Entry, MAX_BLOCK};
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn diagonal6<T: Entry>(diag: &[T], xj: &[f64], yj: &mut [f64; MAX_BLOCK]) {
        super::diagonal_fixed::<T, 6>(diag, xj, yj)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn pair<T: Entry, const DI: usize, const DJ: usize>(
        b: &[T],
        xi: &[f64],
        xj: &[f64],
        yi: &mut [f64],
        yj: &mut [f64; MAX_BLOCK],
    ) {
        super::pair::<T, DI, DJ>(b, xi, xj, yi, yj)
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
    /// Per block the inverse of its `d × d` diagonal block, `L⁻ᵀ L⁻¹` from its Cholesky factor
    /// (symmetric by construction, a Gram matrix), row-major, at `inverse_starts[k]`: applying
    /// it is one small product, with no division (the two triangular solves per block and CG
    /// iteration took 12 divisions for a 6×6 block).
    inverse_starts: Vec<usize>,
    inverses: Vec<f64>,
    /// The global unknowns' scalar indices.
    global: Vec<usize>,
    /// `B`, column by column: global `k`'s coupling with scalar `i` at `b[k · n + i]` (zero at
    /// the globals' own rows). Stored so, the fold runs down the rows four lanes at a time.
    b: Vec<f64>,
    /// Lower Cholesky factor of `G` (`g × g`, row-major).
    g_factor: Vec<f64>,
    /// The blocks and globals in the order of their scalar indices, where every block is a run
    /// of consecutive indices (as the reduced camera system's are): the fused pass
    /// [`Self::apply_dot`] walks it front to back, so its sum runs in index order, as the
    /// separate dot product does. `None` for other layouts.
    runs: Option<Vec<Run>>,
}

/// A stretch of consecutive scalar indices of a [`BlockJacobi`]: block `block`'s, or one
/// global's (`block == GLOBAL_RUN`).
#[derive(Clone, Copy)]
struct Run {
    start: usize,
    len: usize,
    block: usize,
}
const GLOBAL_RUN: usize = usize::MAX;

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
        let mut inverse_starts = vec![0];
        for (k, c) in blocks.iter().enumerate() {
            for (li, &i) in c.iter().enumerate() {
                slot[i] = Some(Slot::Block(k, li));
            }
            perm.extend_from_slice(c);
            starts.push(perm.len());
            inverse_starts.push(inverse_starts[k] + c.len() * c.len());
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
        let mut inverses = vec![0.0; *inverse_starts.last().unwrap()];
        let mut b = vec![0.0; n * g];
        let mut g_factor = vec![0.0; g * g];
        for j in 0..n {
            for p in col_ptr[j]..col_ptr[j + 1] {
                let (i, v) = (row_idx[p], values[p]);
                match (slot[i], slot[j]) {
                    (Slot::Block(ki, li), Slot::Block(kj, lj)) if ki == kj => {
                        let d = starts[ki + 1] - starts[ki];
                        let f = &mut inverses[inverse_starts[ki]..];
                        f[li * d + lj] = v;
                        f[lj * d + li] = v;
                    }
                    (Slot::Block(..), Slot::Block(..)) => {}
                    (Slot::Global(gi), Slot::Global(gj)) => {
                        g_factor[gi * g + gj] = v;
                        g_factor[gj * g + gi] = v;
                    }
                    (Slot::Block(..), Slot::Global(gj)) => b[gj * n + i] = v,
                    (Slot::Global(gi), Slot::Block(..)) => b[gi * n + j] = v,
                }
            }
        }
        // Each block factored, then inverted in place.
        let bad = split_by(&mut inverses, &inverse_starts)
            .into_par_iter()
            .enumerate()
            .filter_map(|(k, m)| {
                let d = starts[k + 1] - starts[k];
                match cholesky_pivot_failure(m, d) {
                    Some(li) => Some(blocks[k][li]),
                    None => {
                        inverse_from_cholesky(m, d);
                        None
                    }
                }
            })
            .min();
        if let Some(i) = bad {
            return Err(PcgError::Preconditioner(i));
        }
        if let Some(k) = cholesky_pivot_failure(&mut g_factor, g) {
            return Err(PcgError::Preconditioner(global[k]));
        }
        let runs = index_order_runs(n, blocks, global);
        Ok(Self { n, perm, starts, inverse_starts, inverses, global: global.to_vec(), b, g_factor, runs })
    }

    /// `z = A_c⁻¹ r` as [`Self::apply`], returning `rᵀz` summed in index order (as
    /// `dot(r, z)`), in one pass where the blocks allow it ([`Self::runs`]): the same bits.
    pub fn apply_dot(&self, r: &[f64], z: &mut [f64]) -> f64 {
        let Some(runs) = &self.runs else {
            self.apply(r, z);
            return dot(r, z);
        };
        let mut rz = -0.0;
        for &Run { start, len, block } in runs {
            if block == GLOBAL_RUN {
                z[start] = 0.0;
                rz += r[start] * z[start];
                continue;
            }
            let inv = &self.inverses[self.inverse_starts[block]..self.inverse_starts[block + 1]];
            let (rb, zb) = (&r[start..start + len], &mut z[start..start + len]);
            inverse_times(inv, rb, |a, v| zb[a] = v);
            for (r, z) in rb.iter().zip(zb.iter()) {
                rz += r * z;
            }
        }
        rz
    }

    /// `v ← ` [`Self::fold_globals`]`(v)`, returning `pᵀv` summed in index order. Two passes
    /// (the fold down the columns of `B`, then the dot): the one fused pass it replaces took a
    /// row of `B` at a time, six products summed across, about twice the instructions of both.
    fn fold_globals_dot(&self, v: &mut [f64], p: &[f64]) -> f64 {
        self.fold_globals(v);
        dot(p, v)
    }

    /// `z = A_c⁻¹ r` through the diagonal blocks, zero on the globals' rows.
    pub fn apply(&self, r: &[f64], z: &mut [f64]) {
        debug_assert_eq!(r.len(), self.n);
        for k in 0..self.starts.len() - 1 {
            let idx = &self.perm[self.starts[k]..self.starts[k + 1]];
            let inv = &self.inverses[self.inverse_starts[k]..self.inverse_starts[k + 1]];
            if let Ok(idx) = <&[usize; 6]>::try_from(idx) {
                inverse_times(inv, &idx.map(|i| r[i]), |a, v| z[idx[a]] = v);
            } else {
                let d = idx.len();
                let (mut stack, mut heap);
                let rb: &mut [f64] = if d <= MAX_PRE_BLOCK {
                    stack = [0.0; MAX_PRE_BLOCK];
                    &mut stack[..d]
                } else {
                    heap = vec![0.0; d];
                    &mut heap
                };
                for (v, &i) in rb.iter_mut().zip(idx) {
                    *v = r[i];
                }
                inverse_times(inv, rb, |a, v| z[idx[a]] = v);
            }
        }
        for &i in &self.global {
            z[i] = 0.0;
        }
    }

    /// `v_c ← v_c − B G⁻¹ v_g`, `v_g ← 0`. Row `i`'s `B_i · t` is summed over the globals in
    /// their order (as a dot product from −0.0 sums), each row in its own lane; at the globals'
    /// rows `B` is zero and `v` is then cleared.
    fn fold_globals(&self, v: &mut [f64]) {
        let (g, n) = (self.global.len(), self.n);
        if g == 0 {
            return;
        }
        let mut t: Vec<f64> = self.global.iter().map(|&i| v[i]).collect();
        triangular_solves(&self.g_factor, g, &mut t);
        let v = &mut v[..n];
        if let Ok(t) = <&[f64; 6]>::try_from(&t[..]) {
            // The usual six (a camera's lever arm and boresight), at fixed length.
            let c: [&[f64]; 6] = std::array::from_fn(|k| &self.b[k * n..(k + 1) * n]);
            for i in 0..n {
                v[i] -=
                    c[0][i] * t[0] + c[1][i] * t[1] + c[2][i] * t[2] + c[3][i] * t[3] + c[4][i] * t[4] + c[5][i] * t[5];
            }
        } else {
            for (i, vi) in v.iter_mut().enumerate() {
                *vi -= (0..g).map(|k| self.b[k * n + i] * t[k]).sum::<f64>();
            }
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
        return cg(
            |p, q| {
                matvec(p, q);
                dot(p, q)
            },
            |r, z| pre.apply_dot(r, z),
            b,
            x,
            r,
            stop,
        );
    }
    let mut bc = b.to_vec();
    pre.fold_globals(&mut bc);
    let its = cg(
        |p, q| {
            matvec(p, q);
            pre.fold_globals_dot(q, p)
        },
        |r, z| pre.apply_dot(r, z),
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

/// `put(a, Σ_c inv[a·d + c] · rb[c])` for each row `a` of a block's `d × d` inverse (row-major),
/// a 6 × 6 at fixed size: the one product of [`BlockJacobi::apply`] and
/// [`BlockJacobi::apply_dot`].
#[inline(always)]
fn inverse_times(inv: &[f64], rb: &[f64], mut put: impl FnMut(usize, f64)) {
    if let (Ok(rb), Ok(inv)) = (<&[f64; 6]>::try_from(rb), <&[f64; 36]>::try_from(inv)) {
        // Row a's sum over c in order, taken down the columns (the inverse is symmetric to the
        // bit, `inverse_from_cholesky`), so that the six rows run side by side in lanes.
        let mut z: [f64; 6] = std::array::from_fn(|a| inv[a] * rb[0]);
        for c in 1..6 {
            for a in 0..6 {
                z[a] += inv[c * 6 + a] * rb[c];
            }
        }
        for (a, v) in z.into_iter().enumerate() {
            put(a, v);
        }
    } else {
        let d = rb.len();
        for a in 0..d {
            put(a, dot(&inv[a * d..(a + 1) * d], rb));
        }
    }
}

/// [`BlockJacobi::runs`]: the blocks and the globals ordered by their first scalar index, if
/// every block is a run of consecutive indices; `None` otherwise.
fn index_order_runs(n: usize, blocks: &[Vec<usize>], global: &[usize]) -> Option<Vec<Run>> {
    let mut runs = Vec::with_capacity(blocks.len() + global.len());
    for (k, c) in blocks.iter().enumerate() {
        let start = *c.first()?;
        if c.iter().enumerate().any(|(a, &i)| i != start + a) {
            return None;
        }
        runs.push(Run { start, len: c.len(), block: k });
    }
    runs.extend(global.iter().map(|&i| Run { start: i, len: 1, block: GLOBAL_RUN }));
    runs.sort_unstable_by_key(|r| r.start);
    // They cover 0..n once (BlockJacobi::new's slots), so sorted they tile it.
    debug_assert!(runs.iter().try_fold(0, |at, r| (r.start == at).then_some(at + r.len)) == Some(n));
    Some(runs)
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

/// The widest preconditioner block gathered on the stack (wider ones on the heap).
const MAX_PRE_BLOCK: usize = 32;

/// `m ← (L Lᵀ)⁻¹ = L⁻ᵀ L⁻¹` for the `d × d` row-major lower factor `L` in `m`, written whole
/// (both triangles) as the Gram matrix of `L⁻¹`: symmetric by construction.
fn inverse_from_cholesky(m: &mut [f64], d: usize) {
    // L⁻¹, lower, row-major, by forward substitution on the identity's columns.
    let mut li = vec![0.0; d * d];
    for c in 0..d {
        for i in c..d {
            let mut v = if i == c { 1.0 } else { 0.0 };
            for k in c..i {
                v -= m[i * d + k] * li[k * d + c];
            }
            li[i * d + c] = v / m[i * d + i];
        }
    }
    for i in 0..d {
        for j in 0..=i {
            // (L⁻ᵀ L⁻¹)_ij = Σ_k L⁻¹_ki L⁻¹_kj over k ≥ max(i, j) = i.
            let v: f64 = (i..d).map(|k| li[k * d + i] * li[k * d + j]).sum();
            m[i * d + j] = v;
            m[j * d + i] = v;
        }
    }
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
    cg(
        |p, q| {
            matvec(p, q);
            dot(p, q)
        },
        |r, z| {
            precond(r, z);
            dot(r, z)
        },
        b,
        x,
        r,
        stop,
    )
}

/// [`pcg`]'s iteration, from `product` (`q = A p`, returning `pᵀq`) and `precond` (`z = M⁻¹ r`,
/// returning `rᵀz`), so that a caller can fuse each dot product into the pass that writes its
/// vector. The step's updates, `‖r‖²` and the quadratic model's sum share one pass; every sum
/// runs in index order from −0.0, as `dot` and `Iterator::sum` do, so the fused passes give
/// the bits of separate ones. At 10,000 images the vectors are 0.5 MB each and the passes over
/// them, the preconditioner and the globals' `B` moved about as many bytes per iteration as
/// the product over `S` in f32.
fn cg(
    mut product: impl FnMut(&[f64], &mut [f64]) -> f64,
    mut precond: impl FnMut(&[f64], &mut [f64]) -> f64,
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
    let mut rz = precond(r, &mut z);
    let mut p = z.clone();
    let mut q_prev = 0.0;
    for k in 0..max_iter {
        let pq = product(&p, &mut q);
        if !(pq > 0.0 && pq.is_finite()) {
            return Err(PcgError::Breakdown(k));
        }
        let alpha = rz / pq;
        // x += αp, r −= αq, and with them ‖r‖² and Σ x·(b + r) for the model's value.
        let (mut rr, mut xbr) = (-0.0, -0.0);
        for i in 0..n {
            x[i] += alpha * p[i];
            r[i] -= alpha * q[i];
            rr += r[i] * r[i];
            xbr += x[i] * (b[i] + r[i]);
        }
        if rr.sqrt() <= tol * bnorm {
            return Ok(k + 1);
        }
        if let Some(eta) = q_tol {
            // Q(x) = −½ xᵀ(b + r), since A x = b − r.
            let q = -0.5 * xbr;
            if q < 0.0 && (k + 1) as f64 * (q - q_prev) / q <= eta {
                return Ok(k + 1);
            }
            q_prev = q;
        }
        let rz_new = precond(r, &mut z);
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

    /// A random symmetric matrix of complete blocks (sizes `dims`, pairs present at random,
    /// values spread over six orders of magnitude); its lower CSC, block starts and dense copy.
    #[allow(clippy::type_complexity)]
    fn blocked(dims: &[usize], seed: u64) -> (Vec<usize>, Vec<usize>, Vec<f64>, Vec<usize>, nalgebra::DMatrix<f64>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut starts = vec![0];
        for d in dims {
            starts.push(starts.last().unwrap() + d);
        }
        let (nb, n) = (dims.len(), *starts.last().unwrap());
        let mut a = nalgebra::DMatrix::<f64>::zeros(n, n);
        for jb in 0..nb {
            for ib in jb..nb {
                if ib != jb && rng.random_range(0.0..1.0) > 0.4 {
                    continue;
                }
                for j in starts[jb]..starts[jb + 1] {
                    for i in starts[ib]..starts[ib + 1] {
                        let v = rng.random_range(-1.0..1.0) * 10f64.powi(rng.random_range(-3..3));
                        a[(i, j)] = v;
                        a[(j, i)] = v;
                    }
                }
            }
        }
        let (mut cp, mut ri, mut v) = (vec![0], Vec::new(), Vec::new());
        for j in 0..n {
            let jb = starts.partition_point(|&s| s <= j) - 1;
            for ib in jb..nb {
                // A present pair is stored whole, zeros included.
                let rows = if ib == jb { j..starts[jb + 1] } else { starts[ib]..starts[ib + 1] };
                if ib != jb && (starts[jb]..starts[jb + 1]).all(|c| rows.clone().all(|i| a[(i, c)] == 0.0)) {
                    continue;
                }
                for i in rows {
                    ri.push(i);
                    v.push(a[(i, j)]);
                }
            }
            cp.push(ri.len());
        }
        (cp, ri, v, starts, a)
    }

    /// By block pairs, in f64 and in f32, wide and plain, over any split: the dense product
    /// (f64 to rounding, f32 to its 2⁻²⁴ per entry), with every block size the solver meets
    /// (6, 3) and others (2, 9) on the general path.
    #[test]
    fn the_block_product_equals_the_dense_one() {
        let dims = [6, 6, 3, 6, 2, 6, 3, 9, 6, 6, 3, 3, 6];
        let (cp, ri, v, starts, a) = blocked(&dims, 5);
        let n = a.nrows();
        let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let want = &a * nalgebra::DVector::from_column_slice(&x);
        // The f32 product's bound: Σ_j |a_ij x_j| · 2⁻²⁴ per row (plus the sums' rounding).
        let abs = a.abs() * nalgebra::DVector::from_iterator(n, x.iter().map(|v| v.abs()));
        let _switch = crate::adjust::simd::SWITCH_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        for wide in [true, false] {
            crate::adjust::simd::set_wide_enabled(wide);
            for parts in [1, 2, 3, 5] {
                let mut mv = BlockMatvec::new(&cp, &ri, &starts, parts).expect("complete blocks");
                for single in [false, true] {
                    assert_eq!(mv.load(&v, single), single);
                    let mut y = vec![f64::NAN; n];
                    mv.apply(&x, &mut y);
                    for i in 0..n {
                        let tol = if single { abs[i] * 1.2e-7 } else { abs[i] * 1e-14 } + 1e-15;
                        assert!(
                            (y[i] - want[i]).abs() <= tol,
                            "wide {wide} parts {parts} f32 {single} row {i}: {} vs {}",
                            y[i],
                            want[i]
                        );
                    }
                }
            }
        }
        crate::adjust::simd::set_wide_enabled(true);
        // An entry beyond f32's range keeps the copy f64, and the product right.
        let mut big = v.clone();
        big[0] *= 1e300;
        let mut mv = BlockMatvec::new(&cp, &ri, &starts, 1).unwrap();
        assert!(!mv.load(&big, true));
        let mut y = vec![0.0; n];
        mv.apply(&x, &mut y);
        let mut a_big = a.clone();
        a_big[(0, 0)] *= 1e300;
        let want_big = &a_big * nalgebra::DVector::from_column_slice(&x);
        assert!((y[0] - want_big[0]).abs() <= 1e-14 * want_big[0].abs());
        // A pattern that is not made of complete blocks has no block plan.
        let (cp, ri, _, _) = spd(12, 1);
        assert!(BlockMatvec::new(&cp, &ri, &[0, 3, 6, 9, 12], 1).is_none());
        assert!(BlockMatvec::new(&cp, &ri, &[0, 12], 1).is_none());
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

    /// The CG iteration as separate passes (each dot product its own loop), as it ran before
    /// the passes were fused: the reference for the bits of [`cg`].
    fn separate_passes(
        mut matvec: impl FnMut(&[f64], &mut [f64]),
        precond: impl Fn(&[f64], &mut [f64]),
        b: &[f64],
        x: &mut [f64],
        r: &mut Vec<f64>,
        stop: PcgStop,
    ) -> usize {
        let n = b.len();
        x.fill(0.0);
        r.clear();
        r.extend_from_slice(b);
        let bnorm = dot(b, b).sqrt();
        let (mut z, mut q) = (vec![0.0; n], vec![0.0; n]);
        precond(r, &mut z);
        let mut p = z.clone();
        let mut rz = dot(r, &z);
        let mut q_prev = 0.0;
        for k in 0..stop.max_iter {
            matvec(&p, &mut q);
            let alpha = rz / dot(&p, &q);
            for i in 0..n {
                x[i] += alpha * p[i];
                r[i] -= alpha * q[i];
            }
            if dot(r, r).sqrt() <= stop.r_tol * bnorm {
                return k + 1;
            }
            if let Some(eta) = stop.q_tol {
                let q = -0.5 * x.iter().zip(b.iter().zip(r.iter())).map(|(x, (b, r))| x * (b + r)).sum::<f64>();
                if q < 0.0 && (k + 1) as f64 * (q - q_prev) / q <= eta {
                    return k + 1;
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
        stop.max_iter
    }

    /// Blocks of consecutive indices, with globals between them and after them (six, and
    /// three): the fused passes of [`pcg_deflated`] (the preconditioner's with its dot; the
    /// globals' fold is now two passes itself) give the iterations, `x` and `r` of the separate
    /// passes to the bit, with either stopping rule.
    #[test]
    fn the_fused_passes_give_the_bits_of_separate_ones() {
        let n = 30;
        let (cp, ri, v, a) = spd(n, 4);
        let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.53).sin() + 0.2).collect();
        let six: Vec<Vec<usize>> =
            vec![(0..6).collect(), (6..9).collect(), (12..18).collect(), (18..24).collect(), (24..27).collect()];
        let mut three = six.clone();
        three.push((9..12).collect());
        let layouts = [(six, vec![9, 10, 11, 27, 28, 29]), (three, vec![27, 28, 29])];
        let mut mv = SymMatvec::new(n, &cp, &ri, 1);
        for (blocks, global) in &layouts {
            let pre = BlockJacobi::new(n, &cp, &ri, &v, blocks, global).unwrap();
            assert!(pre.runs.is_some());
            // The diagonal blocks (their inverses applied) and B are the matrix's.
            let mut z = vec![0.0; n];
            pre.apply(&b, &mut z);
            for blk in blocks {
                let sub = nalgebra::DMatrix::from_fn(blk.len(), blk.len(), |i, j| a[(blk[i], blk[j])]);
                let want = sub.cholesky().unwrap().solve(&nalgebra::DVector::from_fn(blk.len(), |i, _| b[blk[i]]));
                for (k, &i) in blk.iter().enumerate() {
                    assert!((z[i] - want[k]).abs() <= 1e-9 * want.amax(), "z[{i}] {} vs {}", z[i], want[k]);
                }
            }
            for i in (0..n).filter(|i| !global.contains(i)) {
                for (gi, &ig) in global.iter().enumerate() {
                    assert_eq!(pre.b[gi * n + i], a[(ig, i)], "B[{i}, {ig}]");
                }
            }
            let mut bc = b.clone();
            pre.fold_globals(&mut bc);
            for q_tol in [None, Some(0.1)] {
                let stop = PcgStop { r_tol: 1e-12, q_tol, max_iter: 300 };
                let (mut x1, mut r1, mut x2, mut r2) = (vec![0.0; n], Vec::new(), vec![0.0; n], Vec::new());
                let fused = cg(
                    |p, q| {
                        mv.apply(&cp, &v, p, q);
                        pre.fold_globals_dot(q, p)
                    },
                    |r, z| pre.apply_dot(r, z),
                    &bc,
                    &mut x1,
                    &mut r1,
                    stop,
                )
                .unwrap();
                let separate = separate_passes(
                    |p, q| {
                        mv.apply(&cp, &v, p, q);
                        pre.fold_globals(q)
                    },
                    |r, z| pre.apply(r, z),
                    &bc,
                    &mut x2,
                    &mut r2,
                    stop,
                );
                assert!(fused > 3 && fused < 300, "{fused} iterations");
                assert_eq!(fused, separate, "globals {global:?}, q_tol {q_tol:?}");
                assert!(x1.iter().zip(&x2).all(|(a, b)| a.to_bits() == b.to_bits()), "x, globals {global:?}");
                assert!(r1.iter().zip(&r2).all(|(a, b)| a.to_bits() == b.to_bits()), "r, globals {global:?}");
            }
        }
        // Blocks that are not runs of consecutive indices take the separate passes.
        let pre = BlockJacobi::new(n, &cp, &ri, &v, &[vec![0, 2], vec![1], (3..n).collect()], &[]).unwrap();
        assert!(pre.runs.is_none());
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
