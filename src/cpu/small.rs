//! Dense n x n kernels for one sample of the parameterization (n = 32 in the reference
//! models): product, transpose and inverse, written to vectorize when inlined into an AVX2
//! function. At this size a general matrix-product library spends most of its time in
//! dispatch and packing; here a block of rows of the product stays in registers over the whole
//! inner dimension (the row length known at compile time for the common sizes).

// Row loops index several n x n arrays at once.
#![allow(clippy::needless_range_loop)]

use crate::cpu::{has_fma, Elem};

/// c (+)= op(a) b, all n x n row-major, where op(a) is a or (with `a_t`) its transpose.
#[inline(always)]
pub(crate) fn mm<T: Elem>(c: &mut [T], a: &[T], a_t: bool, b: &[T], n: usize, accumulate: bool) {
    // FMA halves the arithmetic of the inner loop; without it, a multiply and an add (a
    // library call per product would be far slower).
    macro_rules! fixed {
        ($n:literal) => {{
            const N: usize = $n;
            match (a_t, has_fma(), rows_per_block::<T>(N)) {
                (true, true, 8) => mm_fixed::<T, N, 8, true, true>(c, a, b, accumulate),
                (true, true, 4) => mm_fixed::<T, N, 4, true, true>(c, a, b, accumulate),
                (true, true, _) => mm_fixed::<T, N, 2, true, true>(c, a, b, accumulate),
                (false, true, 8) => mm_fixed::<T, N, 8, false, true>(c, a, b, accumulate),
                (false, true, 4) => mm_fixed::<T, N, 4, false, true>(c, a, b, accumulate),
                (false, true, _) => mm_fixed::<T, N, 2, false, true>(c, a, b, accumulate),
                (true, false, _) => mm_fixed::<T, N, 2, true, false>(c, a, b, accumulate),
                (false, false, _) => mm_fixed::<T, N, 2, false, false>(c, a, b, accumulate),
            }
        }};
    }
    match n {
        8 => fixed!(8),
        16 => fixed!(16),
        32 => fixed!(32),
        _ => mm_any(c, a, a_t, b, n, accumulate),
    }
}

/// The rows of c that [`mm_fixed`] keeps in registers at once for row length `n`: enough
/// for 8 vector accumulators of the widest vectors the kernels use (an FMA's latency times
/// the two FMA pipes; two 32-wide rows are only 4 AVX-512 accumulators, each FMA waiting on
/// the one before), from 2 to 8 rows. Measured with AVX-512 (`cargo bench --bench deq_step
/// -- --discrete`, 4 rounds alternated): the discrete parameterization's forward 1.26-1.35
/// -> 1.19-1.22 ms, its backward 0.82-0.93 -> 0.78-0.81 ms.
#[inline(always)]
fn rows_per_block<T: Elem>(n: usize) -> usize {
    let vector_bytes = match crate::backend::Simd::current() {
        crate::backend::Simd::Avx512 => 64,
        _ => 32,
    };
    (8 * vector_bytes / (n * std::mem::size_of::<T>())).clamp(2, 8)
}

/// [`mm`] for n = N divisible by RB: RB rows of c accumulate in arrays of N (registers,
/// once the loops over them unroll), each row of b loaded once for all of them. Every entry
/// of c is the same sum in the same order (over k) for any RB.
#[inline(always)]
fn mm_fixed<T: Elem, const N: usize, const RB: usize, const AT: bool, const FMA: bool>(
    c: &mut [T],
    a: &[T],
    b: &[T],
    accumulate: bool,
) {
    const { assert!(N.is_multiple_of(RB), "the row blocks must tile the matrix") };
    let (a, b, c) = (&a[..N * N], &b[..N * N], &mut c[..N * N]);
    let at = |i: usize, k: usize| if AT { a[k * N + i] } else { a[i * N + k] };
    for i in (0..N).step_by(RB) {
        let mut r = [[T::ZERO; N]; RB];
        if accumulate {
            for (u, ru) in r.iter_mut().enumerate() {
                ru.copy_from_slice(&c[(i + u) * N..][..N]);
            }
        }
        for k in 0..N {
            let bk = &b[k * N..][..N];
            for (u, ru) in r.iter_mut().enumerate() {
                let au = at(i + u, k);
                for j in 0..N {
                    if FMA {
                        ru[j] = au.fused_mul_add(bk[j], ru[j]);
                    } else {
                        ru[j] += au * bk[j];
                    }
                }
            }
        }
        for (u, ru) in r.iter().enumerate() {
            c[(i + u) * N..][..N].copy_from_slice(ru);
        }
    }
}

/// [`mm`] for any n: rows of c accumulated in place.
#[inline(always)]
fn mm_any<T: Elem>(c: &mut [T], a: &[T], a_t: bool, b: &[T], n: usize, accumulate: bool) {
    for i in 0..n {
        let ci = &mut c[i * n..(i + 1) * n];
        if !accumulate {
            ci.fill(T::ZERO);
        }
        for k in 0..n {
            let av = if a_t { a[k * n + i] } else { a[i * n + k] };
            for (cv, bv) in ci.iter_mut().zip(&b[k * n..(k + 1) * n]) {
                *cv += av * *bv;
            }
        }
    }
}

/// dst = src^T (n x n). For the common sizes n is a constant and the slices are cut to
/// n x n first, so that the loops unroll without bounds checks (a per-sample transpose was a
/// fifth of the certified iteration's time). Never inlined, so that it is compiled for the
/// baseline target even when called from a vector twin of `multiversion!`: for AVX-512 LLVM
/// turns its strided side into gathers and scatters, which run slower than the scalar moves
/// (perf, a Zen 5 machine: the parameterization kernels' transposes held most of the twins'
/// gathers). The same holds for the other strided helpers marked `#[inline(never)]`.
#[inline(never)]
pub(crate) fn transpose<T: Elem>(dst: &mut [T], src: &[T], n: usize) {
    #[inline(always)]
    fn fixed<T: Elem, const N: usize>(dst: &mut [T], src: &[T]) {
        let (dst, src) = (&mut dst[..N * N], &src[..N * N]);
        for i in 0..N {
            let row = &src[i * N..][..N];
            for j in 0..N {
                dst[j * N + i] = row[j];
            }
        }
    }
    match n {
        8 => fixed::<T, 8>(dst, src),
        16 => fixed::<T, 16>(dst, src),
        32 => fixed::<T, 32>(dst, src),
        _ => {
            for i in 0..n {
                for j in 0..n {
                    dst[j * n + i] = src[i * n + j];
                }
            }
        }
    }
}

/// The row at or below k with the largest |a[i][k]| (the first of equals): the partial pivot.
#[inline(always)]
fn pivot_row<T: Elem>(a: &[T], k: usize, n: usize) -> usize {
    let abs = |v: T| if v < T::ZERO { T::ZERO - v } else { v };
    let mut p = k;
    let mut best = abs(a[k * n + k]);
    for i in k + 1..n {
        let v = abs(a[i * n + k]);
        if v > best {
            (p, best) = (i, v);
        }
    }
    p
}

/// Inverts the n x n matrix `a` in place by Gauss-Jordan elimination with partial pivoting
/// (row exchanges, undone on the columns at the end); `t` (n) and `piv` (n) are scratch.
/// Each elimination step updates whole rows, so it vectorizes, and all of it stays in L1. A
/// zero pivot (a singular or non-finite matrix) leaves non-finite values, which the caller's
/// finiteness check reports.
#[inline(always)]
pub(crate) fn invert<T: Elem>(a: &mut [T], t: &mut [T], piv: &mut [usize], n: usize) {
    if has_fma() {
        invert_with::<T, true>(a, t, piv, n)
    } else {
        invert_with::<T, false>(a, t, piv, n)
    }
}

#[inline(always)]
fn invert_with<T: Elem, const FMA: bool>(a: &mut [T], t: &mut [T], piv: &mut [usize], n: usize) {
    // For the common sizes, the scaled pivot row in a local array and n a constant: through
    // the caller's scratch slice LLVM could not rule out that a row's stores reach the pivot
    // row's loads, and emitted one scalar FMA per entry (measured); the same numbers either way.
    macro_rules! fixed {
        ($n:literal) => {
            gauss_jordan::<T, FMA>(a, &mut [T::ZERO; $n], piv, $n)
        };
    }
    match n {
        8 => fixed!(8),
        16 => fixed!(16),
        32 => fixed!(32),
        _ => gauss_jordan::<T, FMA>(a, t, piv, n),
    }
}

/// [`invert`]'s elimination, the scaled pivot row copied into `pivot` (n).
#[inline(always)]
fn gauss_jordan<T: Elem, const FMA: bool>(
    a: &mut [T],
    pivot: &mut [T],
    piv: &mut [usize],
    n: usize,
) {
    let (a, pivot) = (&mut a[..n * n], &mut pivot[..n]);
    for k in 0..n {
        let p = pivot_row(a, k, n);
        piv[k] = p;
        if p != k {
            for j in 0..n {
                a.swap(k * n + j, p * n + j);
            }
        }
        let inv = T::from_f64(1.0) / a[k * n + k];
        a[k * n + k] = T::from_f64(1.0);
        // The scaled pivot row, copied out so that the row updates below are plain loops
        // over two distinct slices (which vectorize).
        for (p, v) in pivot.iter_mut().zip(&mut a[k * n..(k + 1) * n]) {
            *v *= inv;
            *p = *v;
        }
        for i in (0..n).filter(|&i| i != k) {
            let row = &mut a[i * n..(i + 1) * n];
            let f = T::ZERO - row[k];
            for (v, p) in row.iter_mut().zip(pivot.iter()) {
                *v = if FMA {
                    f.fused_mul_add(*p, *v)
                } else {
                    *v + f * *p
                };
            }
            // Column k's new value is 0 + f pivot[k]. Written after the row's vector loop,
            // not as a zero before it: a scalar store followed by vector loads over it
            // cannot be forwarded and stalls every row update.
            row[k] = f * pivot[k];
        }
    }
    // a now holds (P A)^-1 for the row exchanges P, and A^-1 = (P A)^-1 P: the same
    // exchanges on the columns, in reverse order (none when no pivoting was needed, the
    // usual case for I + M, whose symmetric part is at least I).
    if piv.iter().take(n).enumerate().any(|(k, &p)| p != k) {
        unpivot_columns(a, piv, n);
    }
}

/// The column exchanges at the end of [`gauss_jordan`]. Strided, so not inlined into the
/// vector twins (see [`transpose`]).
#[inline(never)]
fn unpivot_columns<T: Elem>(a: &mut [T], piv: &[usize], n: usize) {
    for k in (0..n).rev() {
        if piv[k] != k {
            for r in 0..n {
                a.swap(r * n + k, r * n + piv[k]);
            }
        }
    }
}

/// Solves the adjoint system (I - W^T J) u = r in place (u enters as r), J = diag(`j`), W
/// row-major n x n; `a` (n x n) is scratch. A zero pivot leaves non-finite values.
#[inline(always)]
pub(crate) fn solve_adjoint_system<T: Elem>(w: &[T], j: &[T], a: &mut [T], u: &mut [T], n: usize) {
    // A = I - W^T J: A[i][k] = [i = k] - W[k][i] j[k].
    for i in 0..n {
        for k in 0..n {
            a[i * n + k] = T::ZERO - w[k * n + i] * j[k];
        }
        a[i * n + i] += T::from_f64(1.0);
    }
    solve_in_place(a, u, n);
}

/// Solves the adjoint system (I - W^T J) u = g through the units J does not switch off:
/// with v = J u, u = g + W^T v and v = J g + J W^T v, and v_k = 0 where j_k = 0, so only the
/// m x m system of the others, (I - J_S W_SS^T) v_S = J_S g_S (S = {k : j_k != 0}), is
/// eliminated, then u = g + W^T v. The same solution in exact arithmetic; for relu, whose J
/// is 0 or 1, the elimination's n^3 work falls by (m / n)^3. The system is padded with
/// identity rows to the next multiple of 8 (at most n) for the fixed-size elimination: the
/// padding has zeros in the real columns, so it is never a pivot and never changes. `a`
/// (n x n), `idx` (n) and `v` (n) are scratch; `u` (n) receives the solution. A zero pivot
/// leaves non-finite values.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn solve_adjoint_reduced<T: Elem>(
    w: &[T],
    j: &[T],
    g: &[T],
    a: &mut [T],
    idx: &mut [usize],
    v: &mut [T],
    u: &mut [T],
    n: usize,
) {
    let mut m = 0;
    for (k, &jk) in j[..n].iter().enumerate() {
        if jk != T::ZERO {
            idx[m] = k;
            m += 1;
        }
    }
    let size = if n.is_multiple_of(8) {
        m.div_ceil(8) * 8
    } else {
        m
    };
    let a = &mut a[..size * size];
    a.fill(T::ZERO);
    for (p, &i) in idx[..m].iter().enumerate() {
        // Row p: [p = q] - j_i W_{k i} over k = idx[q].
        let ji = j[i];
        for (q, &k) in idx[..m].iter().enumerate() {
            a[p * size + q] = T::ZERO - ji * w[k * n + i];
        }
        v[p] = ji * g[i];
    }
    for p in 0..size {
        a[p * size + p] += T::from_f64(1.0);
    }
    v[m..size].fill(T::ZERO);
    solve_in_place(a, &mut v[..size], size);
    // u = g + W^T v: the rows of W for the units in S, as column updates.
    u[..n].copy_from_slice(&g[..n]);
    for (p, &k) in idx[..m].iter().enumerate() {
        let vp = v[p];
        for (uv, &wk) in u[..n].iter_mut().zip(&w[k * n..(k + 1) * n]) {
            *uv += vp * wk;
        }
    }
}

/// Solves a x = r in place for one right-hand side (a n x n row-major, destroyed; r becomes
/// x) by Gaussian elimination with partial pivoting. A zero pivot leaves non-finite values.
#[inline(always)]
pub(crate) fn solve_in_place<T: Elem>(a: &mut [T], r: &mut [T], n: usize) {
    // The pivot row in a local array and n a constant for the common sizes (as `invert`).
    macro_rules! fixed {
        ($n:literal) => {
            gauss_solve(a, r, &mut [T::ZERO; $n], $n)
        };
    }
    match n {
        8 => fixed!(8),
        16 => fixed!(16),
        24 => fixed!(24),
        32 => fixed!(32),
        _ => gauss_solve(a, r, &mut vec![T::ZERO; n], n),
    }
}

/// [`solve_in_place`]'s elimination, the pivot row copied into `pivot` (n). Each row below
/// the pivot is updated over its whole length, so that the update is one vector loop: the
/// entries left of the pivot column are never read again.
#[inline(always)]
fn gauss_solve<T: Elem>(a: &mut [T], r: &mut [T], pivot: &mut [T], n: usize) {
    let (a, r, pivot) = (&mut a[..n * n], &mut r[..n], &mut pivot[..n]);
    for k in 0..n {
        let p = pivot_row(a, k, n);
        if p != k {
            for j in 0..n {
                a.swap(k * n + j, p * n + j);
            }
            r.swap(k, p);
        }
        let inv = T::from_f64(1.0) / a[k * n + k];
        pivot.copy_from_slice(&a[k * n..(k + 1) * n]);
        for i in k + 1..n {
            let row = &mut a[i * n..(i + 1) * n];
            let f = row[k] * inv;
            for (v, &p) in row.iter_mut().zip(pivot.iter()) {
                *v -= f * p;
            }
            r[i] -= f * r[k];
        }
    }
    for i in (0..n).rev() {
        let mut s = r[i];
        for j in i + 1..n {
            s -= a[i * n + j] * r[j];
        }
        r[i] = s / a[i * n + i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_reduced_adjoint_system_has_the_full_systems_solution() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for n in [8usize, 16, 32, 6] {
            for active in [0.0, 0.3, 0.6, 1.0] {
                let w: Vec<f64> = (0..n * n).map(|_| rng.random_range(-0.3..0.3)).collect();
                let g: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
                // relu's 0/1 and a general diagonal (tanh's), with zeros at the same rate.
                for relu in [true, false] {
                    let j: Vec<f64> = (0..n)
                        .map(|_| match (rng.random_range(0.0..1.0) < active, relu) {
                            (false, _) => 0.0,
                            (true, true) => 1.0,
                            (true, false) => rng.random_range(0.1..1.0),
                        })
                        .collect();
                    let (mut a, mut full) = (vec![0.0; n * n], g.clone());
                    solve_adjoint_system(&w, &j, &mut a, &mut full, n);
                    let (mut idx, mut v, mut u) = (vec![0; n], vec![0.0; n], vec![0.0; n]);
                    solve_adjoint_reduced(&w, &j, &g, &mut a, &mut idx, &mut v, &mut u, n);
                    for (x, y) in u.iter().zip(&full) {
                        assert!(
                            (x - y).abs() <= 1e-13 * y.abs().max(1.0),
                            "n = {n}, {active}: {x} vs {y}"
                        );
                    }
                }
            }
        }
        // A singular reduced system (I - W^T J with J W^T = I on S) gives non-finite values.
        let (w, j, g) = (vec![1.0, 0.0, 0.0, 0.5], vec![1.0, 0.0], vec![1.0, 1.0]);
        let (mut a, mut idx, mut v, mut u) = (vec![0.0; 4], vec![0; 2], vec![0.0; 2], vec![0.0; 2]);
        solve_adjoint_reduced(&w, &j, &g, &mut a, &mut idx, &mut v, &mut u, 2);
        assert!(u.iter().any(|x: &f64| !x.is_finite()));
    }

    /// The textbook solve (rows updated right of the pivot column only), the reference.
    fn reference_solve(a: &mut [f64], r: &mut [f64], n: usize) {
        for k in 0..n {
            let p = pivot_row(a, k, n);
            if p != k {
                for j in 0..n {
                    a.swap(k * n + j, p * n + j);
                }
                r.swap(k, p);
            }
            let inv = 1.0 / a[k * n + k];
            for i in k + 1..n {
                let f = a[i * n + k] * inv;
                for j in k..n {
                    a[i * n + j] -= f * a[k * n + j];
                }
                r[i] -= f * r[k];
            }
        }
        for i in (0..n).rev() {
            let mut s = r[i];
            for j in i + 1..n {
                s -= a[i * n + j] * r[j];
            }
            r[i] = s / a[i * n + i];
        }
    }

    /// Gauss-Jordan entry by entry (no copied pivot row), the reference.
    fn reference_inverse(a: &mut [f32], piv: &mut [usize], n: usize, fma: bool) {
        for k in 0..n {
            // The first row at or below k of largest |a_ik|.
            let mut p = k;
            for i in k + 1..n {
                if a[i * n + k].abs() > a[p * n + k].abs() {
                    p = i;
                }
            }
            piv[k] = p;
            if p != k {
                for j in 0..n {
                    a.swap(k * n + j, p * n + j);
                }
            }
            let inv = 1.0 / a[k * n + k];
            a[k * n + k] = 1.0;
            for j in 0..n {
                a[k * n + j] *= inv;
            }
            for i in (0..n).filter(|&i| i != k) {
                let f = -a[i * n + k];
                for j in 0..n {
                    let pj = a[k * n + j];
                    a[i * n + j] = if fma {
                        f.mul_add(pj, a[i * n + j])
                    } else {
                        a[i * n + j] + f * pj
                    };
                }
                a[i * n + k] = f * a[k * n + k];
            }
        }
        for k in (0..n).rev() {
            if piv[k] != k {
                for r in 0..n {
                    a.swap(r * n + k, r * n + piv[k]);
                }
            }
        }
    }

    crate::cpu::multiversion! {
        /// [`mm`] as the kernels run it: inside the twin of the widest vectors.
        fn mm_in_twin<T>(c: &mut [T], a: &[T], a_t: bool, b: &[T], n: usize, accumulate: bool) {
            crate::cpu::with_fixed_width!(n, {
                mm(c, a, a_t, b, n, accumulate);
            })
        }
    }

    #[test]
    fn the_product_gives_the_textbook_numbers_bit_for_bit() {
        // Every row block (2, 4 or 8 rows, by n and the vector width) and the general path.
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for n in [5usize, 8, 16, 32] {
            let mut m =
                || -> Vec<f32> { (0..n * n).map(|_| rng.random_range(-1.0..1.0)).collect() };
            let (a, b, c0) = (m(), m(), m());
            for a_t in [false, true] {
                for accumulate in [false, true] {
                    let mut ours = c0.clone();
                    mm_in_twin(&mut ours, &a, a_t, &b, n, accumulate);
                    // c_ij = (..(c_ij + a_i0 b_0j) + a_i1 b_1j ..), one rounding a term with
                    // FMA (n = 5 takes the general path: a multiply and an add).
                    let fma = has_fma() && n != 5;
                    for i in 0..n {
                        for j in 0..n {
                            let mut v = if accumulate { c0[i * n + j] } else { 0.0 };
                            for k in 0..n {
                                let aik = if a_t { a[k * n + i] } else { a[i * n + k] };
                                v = if fma {
                                    aik.mul_add(b[k * n + j], v)
                                } else {
                                    v + aik * b[k * n + j]
                                };
                            }
                            assert_eq!(
                                ours[i * n + j].to_bits(),
                                v.to_bits(),
                                "n {n}, a_t {a_t}, accumulate {accumulate}: ({i}, {j})"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_solve_gives_the_textbook_numbers_bit_for_bit() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(6);
        for n in [5usize, 8, 9, 16, 32] {
            let a: Vec<f64> = (0..n * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let (mut af, mut xf, mut aa, mut xa) = (a.clone(), b.clone(), a.clone(), b.clone());
            solve_in_place(&mut af, &mut xf, n);
            reference_solve(&mut aa, &mut xa, n);
            assert!(
                xf.iter().zip(&xa).all(|(x, y)| x.to_bits() == y.to_bits()),
                "n {n}"
            );
            // And it solves: |A x - b| small.
            for i in 0..n {
                let v: f64 = (0..n).map(|k| a[i * n + k] * xf[k]).sum();
                assert!((v - b[i]).abs() < 1e-9, "n {n}: row {i}");
            }
        }
    }

    #[test]
    fn the_inverse_gives_the_textbook_numbers_bit_for_bit_and_inverts() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for n in [5usize, 8, 9, 16, 32] {
            // Rows exchanged by the pivoting too: a random matrix, not I + small.
            let a: Vec<f32> = (0..n * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let (mut ours, mut theirs) = (a.clone(), a.clone());
            let (mut t, mut piv) = (vec![0.0f32; n], vec![0usize; n]);
            invert(&mut ours, &mut t, &mut piv, n);
            reference_inverse(&mut theirs, &mut piv, n, has_fma());
            assert!(
                ours.iter()
                    .zip(&theirs)
                    .all(|(x, y)| x.to_bits() == y.to_bits()),
                "n {n}"
            );
            // And it is an inverse: |A A^-1 - I| small (f64 products of the f32 values).
            for i in 0..n {
                for j in 0..n {
                    let v: f64 = (0..n)
                        .map(|k| a[i * n + k] as f64 * ours[k * n + j] as f64)
                        .sum();
                    let want = if i == j { 1.0 } else { 0.0 };
                    assert!((v - want).abs() < 1e-3, "n {n}: ({i}, {j}) {v}");
                }
            }
        }
    }
}
