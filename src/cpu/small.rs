//! Dense n x n kernels for one sample of the parameterization (n = 32 in the reference
//! models): product, transpose and inverse, written to vectorize when inlined into an AVX2
//! function. At this size a general matrix-product library spends most of its time in
//! dispatch and packing; here two rows of the product stay in registers over the whole inner
//! dimension (the row length known at compile time for the common sizes).

// Row loops index several n x n arrays at once.
#![allow(clippy::needless_range_loop)]

use crate::cpu::{has_fma, Elem};

/// c (+)= op(a) b, all n x n row-major, where op(a) is a or (with `a_t`) its transpose.
#[inline(always)]
pub(crate) fn mm<T: Elem>(c: &mut [T], a: &[T], a_t: bool, b: &[T], n: usize, accumulate: bool) {
    // FMA halves the arithmetic of the inner loop; without it, a multiply and an add (a
    // library call per product would be far slower).
    macro_rules! fixed {
        ($n:literal) => {
            match (a_t, has_fma()) {
                (true, true) => mm_fixed::<T, $n, true, true>(c, a, b, accumulate),
                (true, false) => mm_fixed::<T, $n, true, false>(c, a, b, accumulate),
                (false, true) => mm_fixed::<T, $n, false, true>(c, a, b, accumulate),
                (false, false) => mm_fixed::<T, $n, false, false>(c, a, b, accumulate),
            }
        };
    }
    match n {
        8 => fixed!(8),
        16 => fixed!(16),
        32 => fixed!(32),
        _ => mm_any(c, a, a_t, b, n, accumulate),
    }
}

/// [`mm`] for an even n = N: rows i and i + 1 of c accumulate in two arrays of N
/// (registers, once the loops over them unroll), each row of b loaded once for both.
#[inline(always)]
fn mm_fixed<T: Elem, const N: usize, const AT: bool, const FMA: bool>(
    c: &mut [T],
    a: &[T],
    b: &[T],
    accumulate: bool,
) {
    let (a, b, c) = (&a[..N * N], &b[..N * N], &mut c[..N * N]);
    let at = |i: usize, k: usize| if AT { a[k * N + i] } else { a[i * N + k] };
    for i in (0..N).step_by(2) {
        let (mut r0, mut r1) = ([T::ZERO; N], [T::ZERO; N]);
        if accumulate {
            r0.copy_from_slice(&c[i * N..][..N]);
            r1.copy_from_slice(&c[(i + 1) * N..][..N]);
        }
        for k in 0..N {
            let bk = &b[k * N..][..N];
            let (a0, a1) = (at(i, k), at(i + 1, k));
            for j in 0..N {
                if FMA {
                    r0[j] = a0.fused_mul_add(bk[j], r0[j]);
                    r1[j] = a1.fused_mul_add(bk[j], r1[j]);
                } else {
                    r0[j] += a0 * bk[j];
                    r1[j] += a1 * bk[j];
                }
            }
        }
        c[i * N..][..N].copy_from_slice(&r0);
        c[(i + 1) * N..][..N].copy_from_slice(&r1);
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

/// dst = src^T (n x n).
#[inline(always)]
pub(crate) fn transpose<T: Elem>(dst: &mut [T], src: &[T], n: usize) {
    for i in 0..n {
        for j in 0..n {
            dst[j * n + i] = src[i * n + j];
        }
    }
}

/// The row at or below k with the largest |a[i][k]| (the first of equals): the partial pivot.
#[inline(always)]
fn pivot_row<T: Elem>(a: &[T], k: usize, n: usize) -> usize {
    let abs = |v: T| if v < T::ZERO { T::ZERO - v } else { v };
    let mut p = k;
    for i in k + 1..n {
        if abs(a[i * n + k]) > abs(a[p * n + k]) {
            p = i;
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
        let pivot = &mut t[..n];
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
    for k in (0..n).rev() {
        if piv[k] != k {
            for r in 0..n {
                a.swap(r * n + k, r * n + piv[k]);
            }
        }
    }
}

/// Solves a x = r in place for one right-hand side (a n x n row-major, destroyed; r becomes
/// x) by Gaussian elimination with partial pivoting. A zero pivot leaves non-finite values.
#[inline(always)]
pub(crate) fn solve_in_place<T: Elem>(a: &mut [T], r: &mut [T], n: usize) {
    for k in 0..n {
        let p = pivot_row(a, k, n);
        if p != k {
            for j in 0..n {
                a.swap(k * n + j, p * n + j);
            }
            r.swap(k, p);
        }
        let inv = T::from_f64(1.0) / a[k * n + k];
        let (top, rest) = a.split_at_mut((k + 1) * n);
        let pivot = &top[k * n..];
        for (i, row) in rest.chunks_exact_mut(n).enumerate() {
            let f = row[k] * inv;
            for j in k..n {
                row[j] -= f * pivot[j];
            }
            r[k + 1 + i] -= f * r[k];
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
