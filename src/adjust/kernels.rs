//! The assembly's inner loops on one block pair of the reduced system, stored column by
//! column (each column of a block pair is one contiguous run of the CSC values). The plain
//! kernels are indexed loops over one trip count, which the compiler vectorises for the
//! baseline target; [`wide`] holds the same kernels in AVX2 intrinsics for the copy of the
//! assembly that runs where the CPU has it ([`super::simd`]), with fixed-length code for the
//! common block sizes. Every copy does the same operations in the same order, so all give the
//! same bits.

/// The mounting fold's product on a base's own column block (see the solver's
/// `fold_derived`): `t[j][k] = Σ_i a[i][k] · cols[j][i]`, that is `(Aᵀ B)ᵀ` with `B`'s columns
/// `cols[j]` and `A` the base's factors on its six derived columns, the sum over `i` upwards.
#[inline(always)]
pub fn fold_six_columns(a: &[[f64; 6]; 6], cols: &[[f64; 6]; 6]) -> [[f64; 6]; 6] {
    let mut t = [[0.0; 6]; 6];
    for (tj, col) in t.iter_mut().zip(cols) {
        for i in 0..6 {
            for k in 0..6 {
                tj[k] += a[i][k] * col[i];
            }
        }
    }
    t
}

/// The fold's product on the other block of a pair, from the second block's factors:
/// `t[i][k] = Σ_j cols[j][i] · a[j][k]` (`B A`), the sum over `j` upwards.
#[inline(always)]
pub fn fold_six_rows(a: &[[f64; 6]; 6], cols: &[[f64; 6]; 6]) -> [[f64; 6]; 6] {
    let mut t = [[0.0; 6]; 6];
    for (aj, col) in a.iter().zip(cols) {
        for i in 0..6 {
            for k in 0..6 {
                t[i][k] += col[i] * aj[k];
            }
        }
    }
    t
}

/// An image observation's two Jacobian rows `j0`, `j1` on one reduced block (`D` columns) and
/// `p0`, `p1` on its point, with residuals `e0`, `e1`: the block's rows of `W` (`w[k][i] +=
/// j0[i]·p0[k] + j1[i]·p1[k]`), its gradient and right-hand side (`g = 0 − j0·e0 − j1·e1`)
/// and the damping diagonal (`j0² + j1²`), each entry in that order.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub fn image_rows<const D: usize>(
    w: [&mut [f64; D]; 3],
    grad: &mut [f64; D],
    rhs: &mut [f64; D],
    diag: &mut [f64; D],
    j: [&[f64; D]; 2],
    p: [[f64; 3]; 2],
    e: [f64; 2],
) {
    let [j0, j1] = j;
    for (k, wk) in w.into_iter().enumerate() {
        for i in 0..D {
            wk[i] += j0[i] * p[0][k] + j1[i] * p[1][k];
        }
    }
    for i in 0..D {
        let g = 0.0 - j0[i] * e[0] - j1[i] * e[1];
        grad[i] += g;
        rhs[i] += g;
        diag[i] += j0[i] * j0[i] + j1[i] * j1[i];
    }
}

/// `$fixed::<D>(args)` for the block sizes that run fixed-length code (9: a BAL camera,
/// 6: an exterior orientation, 3), `$general` for any other size.
macro_rules! by_block_size {
    ($len:expr, $fixed:ident($($arg:expr),*), $general:block) => {
        match $len {
            9 => $fixed::<9>($($arg),*),
            6 => $fixed::<6>($($arg),*),
            3 => $fixed::<3>($($arg),*),
            _ => $general,
        }
    };
}

/// A fixed-size lower kernel's columns, unrolled: `$column::<c, D − c>` on column `c`, which
/// starts at `values[col_starts[c]]` and holds rows `c..D`, with the `c`-th entries of `$t`.
#[cfg(target_arch = "x86_64")]
macro_rules! lower_columns {
    ($column:ident, $values:expr, $col_starts:expr, $src:expr, $t:expr, $d:literal; $($c:literal),*) => {{
        let cs: &[usize; $d] = $col_starts[..$d].try_into().expect("block columns");
        let src = $src.map(|s| -> &[f64; $d] { s[..$d].try_into().expect("block rows") });
        // Column c holds rows c..D. All runs are checked at once (no branch per column), then
        // each column kernel gets its run unchecked.
        let len = $values.len();
        let fits = cs.iter().enumerate().fold(true, |ok, (c, &s)| ok & (s <= len && len - s >= $d - c));
        assert!(fits, "a column run past the values");
        let base = $values.as_mut_ptr();
        $( $column::<$c, { $d - $c }, $d>(base, cs[$c], src, $t.map(|tk| tk[$c])); )*
    }};
}

/// `S_ij −= Z_i W_jᵀ` for an off-diagonal block pair: column `c` of the pair starts at
/// `values[col_starts[c]]` and holds the `z[k].len()` rows of block i.
#[inline(always)]
pub fn sub_rank3(values: &mut [f64], col_starts: &[usize], z: [&[f64]; 3], w: [&[f64]; 3]) {
    let d = z[0].len();
    for (c, &start) in col_starts.iter().enumerate().take(w[0].len()) {
        sub_column(&mut values[start..start + d], z, 0, [w[0][c], w[1][c], w[2][c]]);
    }
}

/// As [`sub_rank3`] on a diagonal block, whose column `c` holds rows `c..` only.
#[inline(always)]
pub fn sub_rank3_lower(values: &mut [f64], col_starts: &[usize], z: [&[f64]; 3], w: [&[f64]; 3]) {
    let d = z[0].len();
    for (c, &start) in col_starts.iter().enumerate().take(d) {
        sub_column(&mut values[start..start + d - c], z, c, [w[0][c], w[1][c], w[2][c]]);
    }
}

/// [`sub_rank3`] on an off-diagonal pair of two `D`-scalar blocks, all sizes fixed.
#[inline(always)]
pub fn sub_rank3_square<const D: usize>(
    values: &mut [f64],
    col_starts: &[usize; D],
    z: [&[f64; D]; 3],
    w: [&[f64; D]; 3],
) {
    sub_rank3(values, col_starts, z.map(|zk| &zk[..]), w.map(|wk| &wk[..]))
}

/// `out[r] −= z[0][r]·w[0] + z[1][r]·w[1] + z[2][r]·w[2]` on `N` entries: a column of a block
/// pair's rank-3 update, and a block's share of `rhs −= W V⁻¹ gp` (`z` then `W`'s rows, `w`
/// the point's `V⁻¹ gp`).
#[inline(always)]
pub fn sub_combination<const N: usize>(out: &mut [f64; N], z: [&[f64; N]; 3], w: [f64; 3]) {
    sub_column(out, z.map(|zk| &zk[..]), 0, w)
}

/// `out[r] −= Σ_k z[k][first + r] · w[k]`: one column run, indexed so that the compiler sees
/// one trip count (it vectorises this loop; a chain of zipped iterators costs more set-up
/// than the nine rows it covers).
#[inline(always)]
fn sub_column(out: &mut [f64], z: [&[f64]; 3], first: usize, w: [f64; 3]) {
    let n = out.len();
    let (z0, z1, z2) = (&z[0][first..first + n], &z[1][first..first + n], &z[2][first..first + n]);
    for r in 0..n {
        out[r] -= z0[r] * w[0] + z1[r] * w[1] + z2[r] * w[2];
    }
}

/// `S_st += J_sᵀ J_t` of one Jacobian row on an off-diagonal block pair (`js`: the row's
/// entries on block s, whose scalars are the pair's rows; `jt`: on block t, its columns).
#[inline(always)]
pub fn add_outer(values: &mut [f64], col_starts: &[usize], js: &[f64], jt: &[f64]) {
    by_block_size!(js.len(), add_outer_fixed(values, col_starts, js, jt), {
        for (&jc, &start) in jt.iter().zip(col_starts) {
            for (q, j) in values[start..start + js.len()].iter_mut().zip(js) {
                *q += j * jc;
            }
        }
    })
}

#[inline(always)]
fn add_outer_fixed<const D: usize>(values: &mut [f64], col_starts: &[usize], js: &[f64], jt: &[f64]) {
    let js: &[f64; D] = js.try_into().expect("block rows");
    for (&jc, &start) in jt.iter().zip(col_starts) {
        let out: &mut [f64; D] = (&mut values[start..start + D]).try_into().expect("column run");
        for r in 0..D {
            out[r] += js[r] * jc;
        }
    }
}

/// As [`add_outer`] on a diagonal block (`js` and `jt` on the same block: the same entries
/// unless a residual names the block twice), whose column `c` holds rows `c..`.
#[inline(always)]
pub fn add_outer_lower(values: &mut [f64], col_starts: &[usize], js: &[f64], jt: &[f64]) {
    let d = js.len();
    for (c, (&jc, &start)) in jt.iter().zip(col_starts).enumerate() {
        for (q, x) in values[start..start + d - c].iter_mut().zip(&js[c..]) {
            *q += x * jc;
        }
    }
}

/// `S_st += J_sᵀ J_t` of a residual's two Jacobian rows at once (`js[k]`, `jt[k]`: row `k`'s
/// entries on blocks s and t), on an off-diagonal block pair: one pass over the pair's
/// entries instead of one per row. Each entry gets `js[0][r]·jt[0][c] + js[1][r]·jt[1][c]`.
#[inline(always)]
pub fn add_rank2(values: &mut [f64], col_starts: &[usize], js: [&[f64]; 2], jt: [&[f64]; 2]) {
    let d = js[0].len();
    for (c, &start) in col_starts.iter().enumerate().take(jt[0].len()) {
        add_column2(&mut values[start..start + d], js, 0, [jt[0][c], jt[1][c]]);
    }
}

/// As [`add_rank2`] on a diagonal block, whose column `c` holds rows `c..` only.
#[inline(always)]
pub fn add_rank2_lower(values: &mut [f64], col_starts: &[usize], js: [&[f64]; 2], jt: [&[f64]; 2]) {
    let d = js[0].len();
    for (c, &start) in col_starts.iter().enumerate().take(d) {
        add_column2(&mut values[start..start + d - c], js, c, [jt[0][c], jt[1][c]]);
    }
}

/// `out[r] += j[0][first + r] · t[0] + j[1][first + r] · t[1]`.
#[inline(always)]
fn add_column2(out: &mut [f64], j: [&[f64]; 2], first: usize, t: [f64; 2]) {
    let n = out.len();
    let (j0, j1) = (&j[0][first..first + n], &j[1][first..first + n]);
    for r in 0..n {
        out[r] += j0[r] * t[0] + j1[r] * t[1];
    }
}

/// The same six kernels written with AVX2 intrinsics, four rows at a time, for the wide copy
/// of the assembly. Each lane does the scalar code's operations in its order (products, then
/// `(a + b) + c`, then the subtraction; no fused multiply-add), so the bits are the plain
/// copy's. The compiler's own vectorisation of the plain loops pays a run-time set-up (alias
/// checks, remainder loops) on every column of nine rows; these pay none.
#[cfg(target_arch = "x86_64")]
pub mod wide {
    use std::arch::x86_64::{
        __m128d, __m256d, _mm256_add_pd, _mm256_loadu_pd, _mm256_mul_pd, _mm256_set1_pd, _mm256_setzero_pd,
        _mm256_storeu_pd, _mm256_sub_pd, _mm_add_pd, _mm_loadu_pd, _mm_mul_pd, _mm_set1_pd, _mm_setzero_pd,
        _mm_storeu_pd, _mm_sub_pd,
    };

    /// As [`super::fold_six_columns`]: `A`'s rows held in registers, one column of `B`
    /// broadcast at a time.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn fold_six_columns(a: &[[f64; 6]; 6], cols: &[[f64; 6]; 6]) -> [[f64; 6]; 6] {
        let mut t = [[0.0; 6]; 6];
        // SAFETY: every load and store is of a whole row of a 6-array, at 0 (4 lanes) and 4 (2).
        unsafe {
            let lo: [__m256d; 6] = std::array::from_fn(|i| _mm256_loadu_pd(a[i].as_ptr()));
            let hi: [__m128d; 6] = std::array::from_fn(|i| _mm_loadu_pd(a[i].as_ptr().add(4)));
            for (tj, col) in t.iter_mut().zip(cols) {
                let (mut l, mut h) = (_mm256_setzero_pd(), _mm_setzero_pd());
                for i in 0..6 {
                    l = _mm256_add_pd(l, _mm256_mul_pd(lo[i], _mm256_set1_pd(col[i])));
                    h = _mm_add_pd(h, _mm_mul_pd(hi[i], _mm_set1_pd(col[i])));
                }
                _mm256_storeu_pd(tj.as_mut_ptr(), l);
                _mm_storeu_pd(tj.as_mut_ptr().add(4), h);
            }
        }
        t
    }

    /// As [`super::fold_six_rows`]: the six rows of the result held in registers.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn fold_six_rows(a: &[[f64; 6]; 6], cols: &[[f64; 6]; 6]) -> [[f64; 6]; 6] {
        let mut t = [[0.0; 6]; 6];
        // SAFETY: as in `fold_six_columns`.
        unsafe {
            let mut l = [_mm256_setzero_pd(); 6];
            let mut h = [_mm_setzero_pd(); 6];
            for (aj, col) in a.iter().zip(cols) {
                let (al, ah) = (_mm256_loadu_pd(aj.as_ptr()), _mm_loadu_pd(aj.as_ptr().add(4)));
                for i in 0..6 {
                    l[i] = _mm256_add_pd(l[i], _mm256_mul_pd(_mm256_set1_pd(col[i]), al));
                    h[i] = _mm_add_pd(h[i], _mm_mul_pd(_mm_set1_pd(col[i]), ah));
                }
            }
            for (ti, (l, h)) in t.iter_mut().zip(l.iter().zip(&h)) {
                _mm256_storeu_pd(ti.as_mut_ptr(), *l);
                _mm_storeu_pd(ti.as_mut_ptr().add(4), *h);
            }
        }
        t
    }

    /// As [`super::image_rows`], four (then two, then one) entries at a time. The compiler
    /// left the plain loops scalar (about 90 instructions per observation for `W` alone).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn image_rows<const D: usize>(
        w: [&mut [f64; D]; 3],
        grad: &mut [f64; D],
        rhs: &mut [f64; D],
        diag: &mut [f64; D],
        j: [&[f64; D]; 2],
        p: [[f64; 3]; 2],
        e: [f64; 2],
    ) {
        let [j0, j1] = j;
        let [w0, w1, w2] = w;
        let mut i = 0;
        // SAFETY: every pointer read or written is at i..i + 4 (or i + 2) <= D of a D-array.
        unsafe {
            let (e0, e1) = (_mm256_set1_pd(e[0]), _mm256_set1_pd(e[1]));
            let pk: [[__m256d; 2]; 3] = std::array::from_fn(|k| [_mm256_set1_pd(p[0][k]), _mm256_set1_pd(p[1][k])]);
            while i + 4 <= D {
                let (a, b) = (_mm256_loadu_pd(j0.as_ptr().add(i)), _mm256_loadu_pd(j1.as_ptr().add(i)));
                for (wk, pk) in [w0.as_mut_ptr(), w1.as_mut_ptr(), w2.as_mut_ptr()].into_iter().zip(&pk) {
                    let o = wk.add(i);
                    let t = _mm256_add_pd(_mm256_mul_pd(a, pk[0]), _mm256_mul_pd(b, pk[1]));
                    _mm256_storeu_pd(o, _mm256_add_pd(_mm256_loadu_pd(o), t));
                }
                let g = _mm256_sub_pd(_mm256_sub_pd(_mm256_setzero_pd(), _mm256_mul_pd(a, e0)), _mm256_mul_pd(b, e1));
                for o in [grad.as_mut_ptr().add(i), rhs.as_mut_ptr().add(i)] {
                    _mm256_storeu_pd(o, _mm256_add_pd(_mm256_loadu_pd(o), g));
                }
                let o = diag.as_mut_ptr().add(i);
                let d = _mm256_add_pd(_mm256_mul_pd(a, a), _mm256_mul_pd(b, b));
                _mm256_storeu_pd(o, _mm256_add_pd(_mm256_loadu_pd(o), d));
                i += 4;
            }
            if i + 2 <= D {
                let (e0, e1) = (_mm_set1_pd(e[0]), _mm_set1_pd(e[1]));
                let (a, b) = (_mm_loadu_pd(j0.as_ptr().add(i)), _mm_loadu_pd(j1.as_ptr().add(i)));
                for (k, wk) in [w0.as_mut_ptr(), w1.as_mut_ptr(), w2.as_mut_ptr()].into_iter().enumerate() {
                    let o = wk.add(i);
                    let t = _mm_add_pd(_mm_mul_pd(a, _mm_set1_pd(p[0][k])), _mm_mul_pd(b, _mm_set1_pd(p[1][k])));
                    _mm_storeu_pd(o, _mm_add_pd(_mm_loadu_pd(o), t));
                }
                let g = _mm_sub_pd(_mm_sub_pd(_mm_setzero_pd(), _mm_mul_pd(a, e0)), _mm_mul_pd(b, e1));
                for o in [grad.as_mut_ptr().add(i), rhs.as_mut_ptr().add(i)] {
                    _mm_storeu_pd(o, _mm_add_pd(_mm_loadu_pd(o), g));
                }
                let o = diag.as_mut_ptr().add(i);
                _mm_storeu_pd(o, _mm_add_pd(_mm_loadu_pd(o), _mm_add_pd(_mm_mul_pd(a, a), _mm_mul_pd(b, b))));
                i += 2;
            }
        }
        for i in i..D {
            for (k, wk) in [&mut *w0, &mut *w1, &mut *w2].into_iter().enumerate() {
                wk[i] += j0[i] * p[0][k] + j1[i] * p[1][k];
            }
            let g = 0.0 - j0[i] * e[0] - j1[i] * e[1];
            grad[i] += g;
            rhs[i] += g;
            diag[i] += j0[i] * j0[i] + j1[i] * j1[i];
        }
    }

    /// As [`super::sub_rank3`]. The block sizes of the common parameter blocks (9: a BAL
    /// camera, 6: an exterior orientation, 3) run code of fixed length: the slices are checked
    /// once per block pair, not once per column.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn sub_rank3(values: &mut [f64], col_starts: &[usize], z: [&[f64]; 3], w: [&[f64]; 3]) {
        // SAFETY: the caller's promise, passed on.
        unsafe {
            by_block_size!(z[0].len(), sub_rank3_fixed(values, col_starts, z, w), {
                let d = z[0].len();
                for (c, &start) in col_starts.iter().enumerate().take(w[0].len()) {
                    sub_column(&mut values[start..start + d], z, 0, [w[0][c], w[1][c], w[2][c]]);
                }
            })
        }
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn sub_rank3_fixed<const D: usize>(
        values: &mut [f64],
        col_starts: &[usize],
        z: [&[f64]; 3],
        w: [&[f64]; 3],
    ) {
        let dj = w[0].len();
        let z: [&[f64; D]; 3] = z.map(|zk| zk.try_into().expect("block rows"));
        let (w0, w1, w2, cs) = (&w[0][..dj], &w[1][..dj], &w[2][..dj], &col_starts[..dj]);
        for c in 0..dj {
            let out: &mut [f64; D] = (&mut values[cs[c]..cs[c] + D]).try_into().expect("column run");
            // SAFETY: passed on.
            unsafe { sub_column_n(out, z, [w0[c], w1[c], w2[c]]) };
        }
    }

    /// As [`super::sub_rank3_lower`].
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn sub_rank3_lower(values: &mut [f64], col_starts: &[usize], z: [&[f64]; 3], w: [&[f64]; 3]) {
        // SAFETY: the caller's promise, passed on.
        unsafe {
            match z[0].len() {
                9 => lower_columns!(sub_column_at, values, col_starts, z, w, 9; 0, 1, 2, 3, 4, 5, 6, 7, 8),
                6 => lower_columns!(sub_column_at, values, col_starts, z, w, 6; 0, 1, 2, 3, 4, 5),
                3 => lower_columns!(sub_column_at, values, col_starts, z, w, 3; 0, 1, 2),
                d => {
                    for (c, &start) in col_starts.iter().enumerate().take(d) {
                        sub_column(&mut values[start..start + d - c], z, c, [w[0][c], w[1][c], w[2][c]]);
                    }
                }
            }
        }
    }

    /// Rows `FIRST..FIRST + N` of one column of a fixed-size block, at `values[start..]`:
    /// [`sub_column`] at a compile-time length, for the fixed-size kernels (an off-diagonal
    /// pair's columns, `FIRST = 0`; a diagonal block's, each one row shorter than the last), so
    /// that none runs the run-time remainder code.
    ///
    /// # Safety
    /// The CPU must have AVX2, and `base + start .. base + start + N` must lie in one slice the
    /// caller holds mutably (`lower_columns!` checks it).
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn sub_column_at<const FIRST: usize, const N: usize, const D: usize>(
        base: *mut f64,
        start: usize,
        z: [&[f64; D]; 3],
        w: [f64; 3],
    ) {
        // SAFETY: the caller's promise.
        let out = unsafe { &mut *(base.add(start) as *mut [f64; N]) };
        let z: [&[f64; N]; 3] = z.map(|zk| zk[FIRST..FIRST + N].try_into().expect("block rows"));
        // SAFETY: passed on.
        unsafe { sub_column_n(out, z, w) }
    }

    /// As [`super::sub_rank3_square`]: the columns unrolled, and the column runs checked
    /// against `values` once for the pair (the largest start), not once per column (two
    /// comparisons each, with the loop: about a fifth of the kernel's instructions).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn sub_rank3_square<const D: usize>(
        values: &mut [f64],
        col_starts: &[usize; D],
        z: [&[f64; D]; 3],
        w: [&[f64; D]; 3],
    ) {
        let last = col_starts.iter().fold(0, |m, &s| m.max(s));
        assert!(last.checked_add(D).is_some_and(|end| end <= values.len()), "a column run past the values");
        for c in 0..D {
            // SAFETY: every start is at most `last`, and `last + D <= values.len()`.
            let out = unsafe { &mut *(values.as_mut_ptr().add(col_starts[c]) as *mut [f64; D]) };
            // SAFETY: passed on.
            unsafe { sub_column_n(out, z, [w[0][c], w[1][c], w[2][c]]) };
        }
    }

    /// As [`super::sub_combination`].
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn sub_combination<const N: usize>(out: &mut [f64; N], z: [&[f64; N]; 3], w: [f64; 3]) {
        // SAFETY: passed on.
        unsafe { sub_column_n(out, z, w) }
    }

    /// [`sub_column`] on `N` rows, `N` fixed.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn sub_column_n<const N: usize>(out: &mut [f64; N], z: [&[f64; N]; 3], w: [f64; 3]) {
        let (w0, w1, w2) = (_mm256_set1_pd(w[0]), _mm256_set1_pd(w[1]), _mm256_set1_pd(w[2]));
        let mut r = 0;
        while r + 4 <= N {
            // SAFETY: r + 4 <= N, the length of every array read or written.
            unsafe {
                let a = _mm256_mul_pd(_mm256_loadu_pd(z[0].as_ptr().add(r)), w0);
                let b = _mm256_mul_pd(_mm256_loadu_pd(z[1].as_ptr().add(r)), w1);
                let c = _mm256_mul_pd(_mm256_loadu_pd(z[2].as_ptr().add(r)), w2);
                let o = out.as_mut_ptr().add(r);
                _mm256_storeu_pd(o, _mm256_sub_pd(_mm256_loadu_pd(o), _mm256_add_pd(_mm256_add_pd(a, b), c)));
            }
            r += 4;
        }
        if r + 2 <= N {
            // SAFETY: r + 2 <= N, as above.
            unsafe {
                let (w0, w1, w2) = (_mm_set1_pd(w[0]), _mm_set1_pd(w[1]), _mm_set1_pd(w[2]));
                let a = _mm_mul_pd(_mm_loadu_pd(z[0].as_ptr().add(r)), w0);
                let b = _mm_mul_pd(_mm_loadu_pd(z[1].as_ptr().add(r)), w1);
                let c = _mm_mul_pd(_mm_loadu_pd(z[2].as_ptr().add(r)), w2);
                let o = out.as_mut_ptr().add(r);
                _mm_storeu_pd(o, _mm_sub_pd(_mm_loadu_pd(o), _mm_add_pd(_mm_add_pd(a, b), c)));
            }
            r += 2;
        }
        if r < N {
            out[r] -= z[0][r] * w[0] + z[1][r] * w[1] + z[2][r] * w[2];
        }
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn sub_column(out: &mut [f64], z: [&[f64]; 3], first: usize, w: [f64; 3]) {
        let n = out.len();
        // One bounds check per slice here; the pointer reads below stay inside them.
        let (z0, z1, z2) = (&z[0][first..first + n], &z[1][first..first + n], &z[2][first..first + n]);
        let (w0, w1, w2) = (_mm256_set1_pd(w[0]), _mm256_set1_pd(w[1]), _mm256_set1_pd(w[2]));
        let mut r = 0;
        while r + 4 <= n {
            // SAFETY: r + 4 <= n, the length of every slice read or written.
            unsafe {
                let a = _mm256_mul_pd(_mm256_loadu_pd(z0.as_ptr().add(r)), w0);
                let b = _mm256_mul_pd(_mm256_loadu_pd(z1.as_ptr().add(r)), w1);
                let c = _mm256_mul_pd(_mm256_loadu_pd(z2.as_ptr().add(r)), w2);
                let o = out.as_mut_ptr().add(r);
                _mm256_storeu_pd(o, _mm256_sub_pd(_mm256_loadu_pd(o), _mm256_add_pd(_mm256_add_pd(a, b), c)));
            }
            r += 4;
        }
        if r + 2 <= n {
            // SAFETY: r + 2 <= n, as above.
            unsafe {
                let (w0, w1, w2) = (_mm_set1_pd(w[0]), _mm_set1_pd(w[1]), _mm_set1_pd(w[2]));
                let a = _mm_mul_pd(_mm_loadu_pd(z0.as_ptr().add(r)), w0);
                let b = _mm_mul_pd(_mm_loadu_pd(z1.as_ptr().add(r)), w1);
                let c = _mm_mul_pd(_mm_loadu_pd(z2.as_ptr().add(r)), w2);
                let o = out.as_mut_ptr().add(r);
                _mm_storeu_pd(o, _mm_sub_pd(_mm_loadu_pd(o), _mm_add_pd(_mm_add_pd(a, b), c)));
            }
            r += 2;
        }
        for r in r..n {
            out[r] -= z0[r] * w[0] + z1[r] * w[1] + z2[r] * w[2];
        }
    }

    /// As [`super::add_outer`].
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn add_outer(values: &mut [f64], col_starts: &[usize], js: &[f64], jt: &[f64]) {
        // SAFETY: the caller's promise, passed on.
        unsafe {
            by_block_size!(js.len(), add_outer_fixed(values, col_starts, js, jt), {
                for (&jc, &start) in jt.iter().zip(col_starts) {
                    add_column(&mut values[start..start + js.len()], js, jc);
                }
            })
        }
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn add_outer_fixed<const D: usize>(values: &mut [f64], col_starts: &[usize], js: &[f64], jt: &[f64]) {
        let js: &[f64; D] = js.try_into().expect("block rows");
        let cs = &col_starts[..jt.len()];
        for c in 0..jt.len() {
            // SAFETY: passed on.
            unsafe { add_column(&mut values[cs[c]..cs[c] + D], js, jt[c]) };
        }
    }

    /// As [`super::add_outer_lower`].
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn add_outer_lower(values: &mut [f64], col_starts: &[usize], js: &[f64], jt: &[f64]) {
        // SAFETY: the caller's promise, passed on.
        unsafe {
            by_block_size!(js.len(), add_outer_lower_fixed(values, col_starts, js, jt), {
                let d = js.len();
                for (c, (&jc, &start)) in jt.iter().zip(col_starts).enumerate() {
                    add_column(&mut values[start..start + d - c], &js[c..], jc);
                }
            })
        }
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn add_outer_lower_fixed<const D: usize>(values: &mut [f64], col_starts: &[usize], js: &[f64], jt: &[f64]) {
        let js: &[f64; D] = js.try_into().expect("block rows");
        let jt: &[f64; D] = jt.try_into().expect("block columns");
        let cs: &[usize; D] = col_starts[..D].try_into().expect("block columns");
        for c in 0..D {
            // SAFETY: passed on.
            unsafe { add_column(&mut values[cs[c]..cs[c] + D - c], &js[c..], jt[c]) };
        }
    }

    /// As [`super::add_rank2`].
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn add_rank2(values: &mut [f64], col_starts: &[usize], js: [&[f64]; 2], jt: [&[f64]; 2]) {
        // SAFETY: the caller's promise, passed on.
        unsafe {
            by_block_size!(js[0].len(), add_rank2_fixed(values, col_starts, js, jt), {
                let d = js[0].len();
                for (c, &start) in col_starts.iter().enumerate().take(jt[0].len()) {
                    add_column2(&mut values[start..start + d], js, 0, [jt[0][c], jt[1][c]]);
                }
            })
        }
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn add_rank2_fixed<const D: usize>(
        values: &mut [f64],
        col_starts: &[usize],
        js: [&[f64]; 2],
        jt: [&[f64]; 2],
    ) {
        let js: [&[f64; D]; 2] = js.map(|j| j.try_into().expect("block rows"));
        let cs = &col_starts[..jt[0].len()];
        for c in 0..jt[0].len() {
            // SAFETY: passed on.
            unsafe { add_column2(&mut values[cs[c]..cs[c] + D], [&js[0][..], &js[1][..]], 0, [jt[0][c], jt[1][c]]) };
        }
    }

    /// As [`super::add_rank2_lower`].
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn add_rank2_lower(values: &mut [f64], col_starts: &[usize], js: [&[f64]; 2], jt: [&[f64]; 2]) {
        // SAFETY: the caller's promise, passed on.
        unsafe {
            match js[0].len() {
                9 => lower_columns!(add_column2_at, values, col_starts, js, jt, 9; 0, 1, 2, 3, 4, 5, 6, 7, 8),
                6 => lower_columns!(add_column2_at, values, col_starts, js, jt, 6; 0, 1, 2, 3, 4, 5),
                3 => lower_columns!(add_column2_at, values, col_starts, js, jt, 3; 0, 1, 2),
                d => {
                    for (c, &start) in col_starts.iter().enumerate().take(d) {
                        add_column2(&mut values[start..start + d - c], js, c, [jt[0][c], jt[1][c]]);
                    }
                }
            }
        }
    }

    /// [`add_column2`] on column `FIRST` of a diagonal block of a fixed size (see
    /// [`sub_column_at`]).
    ///
    /// # Safety
    /// As [`sub_column_at`].
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn add_column2_at<const FIRST: usize, const N: usize, const D: usize>(
        base: *mut f64,
        start: usize,
        j: [&[f64; D]; 2],
        t: [f64; 2],
    ) {
        // SAFETY: the caller's promise.
        let out = unsafe { &mut *(base.add(start) as *mut [f64; N]) };
        let j: [&[f64; N]; 2] = j.map(|jk| jk[FIRST..FIRST + N].try_into().expect("block rows"));
        let (a, b) = (_mm256_set1_pd(t[0]), _mm256_set1_pd(t[1]));
        let mut r = 0;
        while r + 4 <= N {
            // SAFETY: r + 4 <= N, the length of every array read or written.
            unsafe {
                let p = _mm256_mul_pd(_mm256_loadu_pd(j[0].as_ptr().add(r)), a);
                let q = _mm256_mul_pd(_mm256_loadu_pd(j[1].as_ptr().add(r)), b);
                let o = out.as_mut_ptr().add(r);
                _mm256_storeu_pd(o, _mm256_add_pd(_mm256_loadu_pd(o), _mm256_add_pd(p, q)));
            }
            r += 4;
        }
        if r + 2 <= N {
            // SAFETY: r + 2 <= N, as above.
            unsafe {
                let (a, b) = (_mm_set1_pd(t[0]), _mm_set1_pd(t[1]));
                let p = _mm_mul_pd(_mm_loadu_pd(j[0].as_ptr().add(r)), a);
                let q = _mm_mul_pd(_mm_loadu_pd(j[1].as_ptr().add(r)), b);
                let o = out.as_mut_ptr().add(r);
                _mm_storeu_pd(o, _mm_add_pd(_mm_loadu_pd(o), _mm_add_pd(p, q)));
            }
            r += 2;
        }
        if r < N {
            out[r] += j[0][r] * t[0] + j[1][r] * t[1];
        }
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn add_column2(out: &mut [f64], j: [&[f64]; 2], first: usize, t: [f64; 2]) {
        let n = out.len();
        let (j0, j1) = (&j[0][first..first + n], &j[1][first..first + n]);
        let (a, b) = (_mm256_set1_pd(t[0]), _mm256_set1_pd(t[1]));
        let mut r = 0;
        while r + 4 <= n {
            // SAFETY: r + 4 <= n, the length of every slice read or written.
            unsafe {
                let p = _mm256_mul_pd(_mm256_loadu_pd(j0.as_ptr().add(r)), a);
                let q = _mm256_mul_pd(_mm256_loadu_pd(j1.as_ptr().add(r)), b);
                let o = out.as_mut_ptr().add(r);
                _mm256_storeu_pd(o, _mm256_add_pd(_mm256_loadu_pd(o), _mm256_add_pd(p, q)));
            }
            r += 4;
        }
        if r + 2 <= n {
            // SAFETY: r + 2 <= n, as above.
            unsafe {
                let (a, b) = (_mm_set1_pd(t[0]), _mm_set1_pd(t[1]));
                let p = _mm_mul_pd(_mm_loadu_pd(j0.as_ptr().add(r)), a);
                let q = _mm_mul_pd(_mm_loadu_pd(j1.as_ptr().add(r)), b);
                let o = out.as_mut_ptr().add(r);
                _mm_storeu_pd(o, _mm_add_pd(_mm_loadu_pd(o), _mm_add_pd(p, q)));
            }
            r += 2;
        }
        for r in r..n {
            out[r] += j0[r] * t[0] + j1[r] * t[1];
        }
    }

    /// `out[r] += j[r] · jc`.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn add_column(out: &mut [f64], j: &[f64], jc: f64) {
        let n = out.len();
        let j = &j[..n];
        let s = _mm256_set1_pd(jc);
        let mut r = 0;
        while r + 4 <= n {
            // SAFETY: r + 4 <= n, the length of both slices.
            unsafe {
                let o = out.as_mut_ptr().add(r);
                _mm256_storeu_pd(
                    o,
                    _mm256_add_pd(_mm256_loadu_pd(o), _mm256_mul_pd(_mm256_loadu_pd(j.as_ptr().add(r)), s)),
                );
            }
            r += 4;
        }
        if r + 2 <= n {
            // SAFETY: r + 2 <= n, as above.
            unsafe {
                let o = out.as_mut_ptr().add(r);
                _mm_storeu_pd(
                    o,
                    _mm_add_pd(_mm_loadu_pd(o), _mm_mul_pd(_mm_loadu_pd(j.as_ptr().add(r)), _mm_set1_pd(jc))),
                );
            }
            r += 2;
        }
        for r in r..n {
            out[r] += j[r] * jc;
        }
    }
}

/// Elsewhere the wide copy runs the plain kernels.
#[cfg(not(target_arch = "x86_64"))]
pub mod wide {
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn sub_rank3_square<const D: usize>(
        values: &mut [f64],
        col_starts: &[usize; D],
        z: [&[f64; D]; 3],
        w: [&[f64; D]; 3],
    ) {
        super::sub_rank3_square(values, col_starts, z, w)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn sub_combination<const N: usize>(out: &mut [f64; N], z: [&[f64; N]; 3], w: [f64; 3]) {
        super::sub_combination(out, z, w)
    }
    /// # Safety
    /// None needed: the plain kernel.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn image_rows<const D: usize>(
        w: [&mut [f64; D]; 3],
        grad: &mut [f64; D],
        rhs: &mut [f64; D],
        diag: &mut [f64; D],
        j: [&[f64; D]; 2],
        p: [[f64; 3]; 2],
        e: [f64; 2],
    ) {
        super::image_rows(w, grad, rhs, diag, j, p, e)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn fold_six_columns(a: &[[f64; 6]; 6], cols: &[[f64; 6]; 6]) -> [[f64; 6]; 6] {
        super::fold_six_columns(a, cols)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn fold_six_rows(a: &[[f64; 6]; 6], cols: &[[f64; 6]; 6]) -> [[f64; 6]; 6] {
        super::fold_six_rows(a, cols)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn sub_rank3(values: &mut [f64], col_starts: &[usize], z: [&[f64]; 3], w: [&[f64]; 3]) {
        super::sub_rank3(values, col_starts, z, w)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn sub_rank3_lower(values: &mut [f64], col_starts: &[usize], z: [&[f64]; 3], w: [&[f64]; 3]) {
        super::sub_rank3_lower(values, col_starts, z, w)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn add_outer(values: &mut [f64], col_starts: &[usize], js: &[f64], jt: &[f64]) {
        super::add_outer(values, col_starts, js, jt)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn add_outer_lower(values: &mut [f64], col_starts: &[usize], js: &[f64], jt: &[f64]) {
        super::add_outer_lower(values, col_starts, js, jt)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn add_rank2(values: &mut [f64], col_starts: &[usize], js: [&[f64]; 2], jt: [&[f64]; 2]) {
        super::add_rank2(values, col_starts, js, jt)
    }
    /// # Safety
    /// None needed: the plain kernel.
    pub unsafe fn add_rank2_lower(values: &mut [f64], col_starts: &[usize], js: [&[f64]; 2], jt: [&[f64]; 2]) {
        super::add_rank2_lower(values, col_starts, js, jt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fixed-size and the general loops against a dense reference, at every dispatched
    /// size and one that is not.
    #[test]
    fn block_pair_kernels_match_a_dense_reference() {
        for (di, dj) in [(9, 9), (6, 9), (3, 6), (9, 3), (4, 7), (1, 1)] {
            let val = |i: usize, j: usize| ((i * 7 + j * 3) % 11) as f64 * 0.25 - 1.0;
            let z: Vec<Vec<f64>> = (0..3).map(|k| (0..di).map(|r| val(r, k) + 0.5).collect()).collect();
            let w: Vec<Vec<f64>> = (0..3).map(|k| (0..dj).map(|c| val(k, c) - 0.5).collect()).collect();
            // Columns stored with a gap between them, as in the reduced system.
            let starts: Vec<usize> = (0..dj).map(|c| 2 + c * (di + 3)).collect();
            let len = 2 + dj * (di + 3);
            let mut values: Vec<f64> = (0..len).map(|i| i as f64).collect();
            let before = values.clone();
            sub_rank3(&mut values, &starts, [&z[0], &z[1], &z[2]], [&w[0], &w[1], &w[2]]);
            let mut touched = vec![false; len];
            for c in 0..dj {
                for r in 0..di {
                    let i = starts[c] + r;
                    touched[i] = true;
                    let want = before[i] - (0..3).map(|k| z[k][r] * w[k][c]).sum::<f64>();
                    assert!((values[i] - want).abs() < 1e-12, "{di}x{dj} ({r},{c})");
                }
            }
            assert!((0..len).all(|i| touched[i] || values[i] == before[i]), "{di}x{dj} wrote outside");

            let js = &z[0];
            let jt = &w[1];
            let mut values = before.clone();
            add_outer(&mut values, &starts, js, jt);
            for c in 0..dj {
                for r in 0..di {
                    let i = starts[c] + r;
                    assert!((values[i] - (before[i] + js[r] * jt[c])).abs() < 1e-12);
                }
            }
            assert!((0..len).all(|i| touched[i] || values[i] == before[i]));

            let mut values = before.clone();
            add_rank2(&mut values, &starts, [&z[0], &z[2]], [&w[1], &w[0]]);
            for c in 0..dj {
                for r in 0..di {
                    let i = starts[c] + r;
                    let want = before[i] + z[0][r] * w[1][c] + z[2][r] * w[0][c];
                    assert!((values[i] - want).abs() < 1e-12, "rank 2, {di}x{dj} ({r},{c})");
                }
            }
            assert!((0..len).all(|i| touched[i] || values[i] == before[i]));
        }
        // Diagonal blocks: column c holds rows c.. only.
        let d = 6;
        let starts: Vec<usize> = (0..d).map(|c| c * d).collect();
        let z: Vec<Vec<f64>> = (0..3).map(|k| (0..d).map(|r| (r + k) as f64).collect()).collect();
        let mut values = vec![1.0; d * d];
        sub_rank3_lower(&mut values, &starts, [&z[0], &z[1], &z[2]], [&z[0], &z[1], &z[2]]);
        add_outer_lower(&mut values, &starts, &z[0], &z[1]);
        add_rank2_lower(&mut values, &starts, [&z[1], &z[2]], [&z[2], &z[0]]);
        for c in 0..d {
            for r in c..d {
                let want = 1.0 - (0..3).map(|k| z[k][r] * z[k][c]).sum::<f64>()
                    + z[0][r] * z[1][c]
                    + (z[1][r] * z[2][c] + z[2][r] * z[0][c]);
                assert_eq!(values[starts[c] + r - c], want, "({r},{c})");
            }
        }
    }

    /// The mounting fold's kernels: `(Aᵀ B)ᵀ` and `B A` against dense products summed in the
    /// same order (so the same bits), and the AVX2 copies against the plain ones, on values
    /// whose products and sums round.
    #[test]
    fn the_fold_kernels_give_the_products_in_order() {
        let m = |seed: f64| -> [[f64; 6]; 6] {
            std::array::from_fn(|r| std::array::from_fn(|c| ((r * 6 + c) as f64 * seed).sin() / 3.0))
        };
        let (a, cols) = (m(0.7), m(1.3));
        let t = fold_six_columns(&a, &cols);
        let u = fold_six_rows(&a, &cols);
        for j in 0..6 {
            for k in 0..6 {
                // cols[j][i] is B(i, j).
                let at_b = (0..6).fold(0.0, |s, i| s + a[i][k] * cols[j][i]);
                assert_eq!(t[j][k], at_b, "(Aᵀ B)ᵀ ({j},{k})");
                let b_a = (0..6).fold(0.0, |s, l| s + cols[l][j] * a[l][k]);
                assert_eq!(u[j][k], b_a, "B A ({j},{k})");
            }
        }
        if crate::adjust::simd::wide_available() {
            // SAFETY: the CPU has the features.
            unsafe {
                assert_eq!(wide::fold_six_columns(&a, &cols), t);
                assert_eq!(wide::fold_six_rows(&a, &cols), u);
            }
        }
    }

    /// The AVX2 kernels against the plain ones, bit for bit, on values whose products and sums
    /// round (so that another order of operations would show), at the fixed and other sizes,
    /// off-diagonal and diagonal.
    /// The image-row kernel against its definition written out, and its wide copy against it
    /// bit for bit, at the sizes the assembly runs (6, 9) and at odd ones (3, 5, 1).
    #[test]
    fn the_image_row_kernel_gives_its_sums_and_the_wide_copy_its_bits() {
        fn check<const D: usize>() {
            let val = |i: usize| (i as f64 * 0.917 + 0.3).sin() * 1e2_f64.powf(((i % 7) as f64 - 3.0) / 3.0);
            let j: [[f64; D]; 2] = std::array::from_fn(|r| std::array::from_fn(|i| val(r * 20 + i)));
            let p: [[f64; 3]; 2] = std::array::from_fn(|r| std::array::from_fn(|k| val(60 + r * 3 + k)));
            let e = [val(70), val(71)];
            let start: Vec<[f64; D]> = (0..6).map(|b| std::array::from_fn(|i| val(80 + b * D + i))).collect();
            let run = |wide: bool| {
                let mut v = start.clone();
                let [w0, w1, w2, grad, rhs, diag] = &mut v[..] else { unreachable!() };
                if wide {
                    // SAFETY: only called where the CPU has the features (below).
                    unsafe { wide::image_rows([w0, w1, w2], grad, rhs, diag, [&j[0], &j[1]], p, e) }
                } else {
                    image_rows([w0, w1, w2], grad, rhs, diag, [&j[0], &j[1]], p, e)
                }
                v
            };
            let plain = run(false);
            for i in 0..D {
                for k in 0..3 {
                    let want = start[k][i] + (j[0][i] * p[0][k] + j[1][i] * p[1][k]);
                    assert_eq!(plain[k][i], want, "W[{k}][{i}], D = {D}");
                }
                let g = -(j[0][i] * e[0]) - j[1][i] * e[1];
                assert_eq!(plain[3][i], start[3][i] + g, "gradient {i}, D = {D}");
                assert_eq!(plain[4][i], start[4][i] + g, "right-hand side {i}, D = {D}");
                assert_eq!(plain[5][i], start[5][i] + (j[0][i] * j[0][i] + j[1][i] * j[1][i]), "diagonal {i}");
            }
            if crate::adjust::simd::wide_available() {
                let bits = |v: &[[f64; D]]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&run(true)), bits(&plain), "D = {D}");
            }
        }
        check::<6>();
        check::<9>();
        check::<3>();
        check::<5>();
        check::<1>();
        // sub_combination at the block sizes, against its definition and the wide copy's bits.
        let val = |i: usize| (i as f64 * 0.611 + 0.2).cos() * 1e2_f64.powf(((i % 5) as f64 - 2.0) / 2.0);
        let z: [[f64; 9]; 3] = std::array::from_fn(|k| std::array::from_fn(|r| val(k * 9 + r)));
        let (w, start): ([f64; 3], [f64; 9]) = ([val(40), val(41), val(42)], std::array::from_fn(|r| val(50 + r)));
        let mut plain = start;
        sub_combination(&mut plain, [&z[0], &z[1], &z[2]], w);
        for r in 0..9 {
            assert_eq!(plain[r], start[r] - (z[0][r] * w[0] + z[1][r] * w[1] + z[2][r] * w[2]), "row {r}");
        }
        if crate::adjust::simd::wide_available() {
            let mut wide = start;
            // SAFETY: checked that the CPU has the features.
            unsafe { wide::sub_combination(&mut wide, [&z[0], &z[1], &z[2]], w) };
            assert_eq!(plain.map(f64::to_bits), wide.map(f64::to_bits));
        }
    }

    #[test]
    fn the_wide_kernels_give_the_plain_bits() {
        if !crate::adjust::simd::wide_available() {
            eprintln!("skipped: this CPU (or ISOPIPE_NO_SIMD) runs the plain kernels only");
            return;
        }
        let val = |i: usize| (i as f64 * 0.7531 + 0.1).sin() * 1e3_f64.powf(((i % 5) as f64 - 2.0) / 4.0);
        // The diagonal sizes 9, 6 and 3 run the unrolled lower kernels, 8, 5 and 1 the general ones.
        for (di, dj) in [(9, 9), (6, 6), (3, 3), (6, 9), (9, 6), (3, 6), (6, 3), (8, 8), (4, 7), (5, 5), (1, 1)] {
            let z: Vec<Vec<f64>> = (0..3).map(|k| (0..di).map(|r| val(r * 3 + k)).collect()).collect();
            let w: Vec<Vec<f64>> = (0..3).map(|k| (0..dj).map(|c| val(100 + c * 3 + k)).collect()).collect();
            let (zr, wr) = ([&z[0][..], &z[1], &z[2]], [&w[0][..], &w[1], &w[2]]);
            let starts: Vec<usize> = (0..dj).map(|c| 1 + c * (di + 2)).collect();
            let start: Vec<f64> = (0..1 + dj * (di + 2)).map(|i| val(500 + i)).collect();
            let (mut plain, mut wide) = (start.clone(), start.clone());
            sub_rank3(&mut plain, &starts, zr, wr);
            add_outer(&mut plain, &starts, &z[1], &w[2]);
            add_rank2(&mut plain, &starts, [&z[2], &z[0]], [&w[0], &w[1]]);
            // SAFETY: checked above that the CPU has the features.
            unsafe {
                wide::sub_rank3(&mut wide, &starts, zr, wr);
                wide::add_outer(&mut wide, &starts, &z[1], &w[2]);
                wide::add_rank2(&mut wide, &starts, [&z[2], &z[0]], [&w[0], &w[1]]);
            }
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&plain), bits(&wide), "{di}x{dj}");
            if di == dj {
                fn square<const D: usize>(v: &mut [f64], cs: &[usize], z: [&[f64]; 3], w: [&[f64]; 3], wide: bool) {
                    let cs: &[usize; D] = cs.try_into().unwrap();
                    let (z, w) = (z.map(|k| k.try_into().unwrap()), w.map(|k| k.try_into().unwrap()));
                    if wide {
                        // SAFETY: the caller checked that the CPU has the features.
                        unsafe { wide::sub_rank3_square::<D>(v, cs, z, w) }
                    } else {
                        sub_rank3_square::<D>(v, cs, z, w)
                    }
                }
                let mut by_square = [start.clone(), start.clone()];
                for (v, is_wide) in by_square.iter_mut().zip([false, true]) {
                    match di {
                        9 => square::<9>(v, &starts, zr, wr, is_wide),
                        6 => square::<6>(v, &starts, zr, wr, is_wide),
                        3 => square::<3>(v, &starts, zr, wr, is_wide),
                        _ => continue,
                    }
                    let mut general = start.clone();
                    sub_rank3(&mut general, &starts, zr, wr);
                    assert_eq!(bits(v), bits(&general), "{di}x{dj} square, wide {is_wide}");
                }
            }
            assert_ne!(bits(&plain), bits(&start), "{di}x{dj}: the kernels wrote");
            if di == dj {
                let starts: Vec<usize> = (0..di).map(|c| 1 + c * di).collect();
                let (mut plain, mut wide) = (start.clone(), start.clone());
                sub_rank3_lower(&mut plain, &starts, zr, [&z[1][..], &z[2], &z[0]]);
                add_outer_lower(&mut plain, &starts, &z[2], &z[2]);
                add_rank2_lower(&mut plain, &starts, [&z[0], &z[1]], [&z[0], &z[1]]);
                // SAFETY: as above.
                unsafe {
                    wide::sub_rank3_lower(&mut wide, &starts, zr, [&z[1][..], &z[2], &z[0]]);
                    wide::add_outer_lower(&mut wide, &starts, &z[2], &z[2]);
                    wide::add_rank2_lower(&mut wide, &starts, [&z[0], &z[1]], [&z[0], &z[1]]);
                }
                assert_eq!(bits(&plain), bits(&wide), "{di}x{di} diagonal");
            }
        }
    }
}
