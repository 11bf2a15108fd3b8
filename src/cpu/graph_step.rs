//! One damped graph iteration H' = (1 - a) H + a Psi(A H W^T + F) in a single pass over the
//! nodes, with the two norms the stopping rule needs, ||(H' - H) r^T||_F^2 and
//! ||H' r^T||_F^2 (the adjoint's iteration has the same form: [`GraphStep`]). Per block of
//! nodes (small enough to stay in cache): S = the block's rows of A H (rows of H gathered by
//! the CSR, the next rows prefetched: a random graph has no locality, so the gather waits on
//! memory and the prefetch overlaps those waits), then Z = F + S W^T, (H' - H) r^T and
//! H' r^T as matrix products of the block (faer's kernels), the activation and the damped
//! update elementwise; nothing of size nodes x m is written but H'. The tensor-op path
//! (`graph::solve`) does the same arithmetic in ten passes over H. The norms sum each node's
//! squares in T and the nodes' sums in f64 in a fixed order, so a result does not depend on
//! the number of threads. The stopping rule only reads these norms: the bound reported is
//! proven afterwards at the returned H (`solver::verify::graph_bound`).

use rayon::prelude::*;

use crate::activation::Activation;
use crate::cpu::solver::psi_in_place;
use crate::cpu::{gemm, multiversion, Elem};

/// Nodes per parallel task (and per fixed-order partial sum of the norms): four blocks of
/// 256 x m values stay in the core's cache.
pub(crate) const ROWS_PER_TASK: usize = 256;

/// How many stored entries ahead the gather prefetches its rows: chosen by timing 0, 4, 8,
/// 16 and 32 on a random graph of 10^6 nodes, m = 32, f32 (a one-off program on a 2-core
/// EPYC: 16 was best, 2.1x faster than no prefetch; 8 and 32 slower than 16).
const PREFETCH_AHEAD: usize = 16;

/// One damped step X' = (1 - a) X + a Psi(F + (A V) M) of a graph iteration and the norms
/// ||(X' - X) N||_F and ||X' N||_F, as host slices (row-major). The forward iteration:
/// V = X = H, M = W^T, N = r^T (||H||_{I (x) P} = ||H r^T||_F), Psi the activation; the
/// adjoint: V = J . U, X = U, A^T for A, F = G, M = W, N = r^-1 (the dual norm), Psi the
/// identity.
pub(crate) struct GraphStep<'a, T> {
    pub row_ptr: &'a [u32],
    pub cols: &'a [u32],
    pub vals: &'a [T],
    pub weight: &'a [T],
    pub norm: &'a [T],
    pub bias: &'a [T],
    pub step: T,
    pub activation: Activation,
    pub m: usize,
}

impl<T: Elem> GraphStep<'_, T> {
    /// Writes one damped step from `h` into `out` (V = X = `h`) and returns the squares of
    /// the two norms.
    pub(crate) fn apply(&self, h: &[T], out: &mut [T]) -> (f64, f64) {
        self.apply_from(h, h, out)
    }

    /// The step from X = `x` with the gathered rows from `v`.
    pub(crate) fn apply_from(&self, v: &[T], x: &[T], out: &mut [T]) -> (f64, f64) {
        let m = self.m;
        let sums: Vec<(f64, f64)> = out
            .par_chunks_mut(ROWS_PER_TASK * m)
            .enumerate()
            .map_init(
                || vec![T::ZERO; 3 * ROWS_PER_TASK * m],
                |scratch, (task, block)| self.block(task * ROWS_PER_TASK, v, x, block, scratch),
            )
            .collect();
        sums.iter()
            .fold((0.0, 0.0), |(d, s), &(a, b)| (d + a, s + b))
    }

    /// The nodes of `out` from node `first`; `scratch` holds three blocks.
    fn block(
        &self,
        first: usize,
        v: &[T],
        x: &[T],
        out: &mut [T],
        scratch: &mut [T],
    ) -> (f64, f64) {
        let m = self.m;
        let rows = out.len() / m;
        let (s, rest) = scratch.split_at_mut(rows * m);
        let (rd, rest) = rest.split_at_mut(rows * m);
        let rh = &mut rest[..rows * m];
        gather_rows(self.row_ptr, self.cols, self.vals, v, m, first, s);
        // Z = F + S M, written into `out`.
        out.copy_from_slice(&self.bias[first * m..(first + rows) * m]);
        gemm(out, rows, m, m, s, false, self.weight, false, true);
        let old = &x[first * m..(first + rows) * m];
        update(self.activation, self.step, out, old, s);
        // (X' - X) N and X' N.
        gemm(rd, rows, m, m, s, false, self.norm, false, false);
        gemm(rh, rows, m, m, out, false, self.norm, false, false);
        row_squares(rd, rh, m)
    }
}

multiversion! {
    /// The rows `first..` of A H into `s` (rows x m).
    pub(crate) fn gather_rows<T>(
        row_ptr: &[u32],
        cols: &[u32],
        vals: &[T],
        h: &[T],
        m: usize,
        first: usize,
        s: &mut [T],
    ) {
        for (r, row) in s.chunks_exact_mut(m).enumerate() {
            gather_row(row_ptr, cols, vals, h, m, first + r, row);
        }
    }
}

multiversion! {
    /// z <- (1 - a) old + a Psi(z), and d = z - old.
    fn update<T>(act: Activation, a: T, z: &mut [T], old: &[T], d: &mut [T]) {
        psi_in_place(act, z);
        if a != T::from_f64(1.0) {
            let keep = T::from_f64(1.0) - a;
            for (v, &o) in z.iter_mut().zip(old) {
                *v = keep * o + a * *v;
            }
        }
        for ((dv, &v), &o) in d.iter_mut().zip(&*z).zip(old) {
            *dv = v - o;
        }
    }
}

/// (sum of the squares of `rd`, of `rh`): each row's in T, the rows' in f64.
fn row_squares<T: Elem>(rd: &[T], rh: &[T], m: usize) -> (f64, f64) {
    let mut sums = (0.0, 0.0);
    for (d, h) in rd.chunks_exact(m).zip(rh.chunks_exact(m)) {
        let (mut dd, mut hh) = (T::ZERO, T::ZERO);
        for (&x, &y) in d.iter().zip(h) {
            dd += x * x;
            hh += y * y;
        }
        sums.0 += dd.to_f64();
        sums.1 += hh.to_f64();
    }
    sums
}

/// s = sum_k A_ik h_k over node i's stored entries, prefetching the rows
/// [`PREFETCH_AHEAD`] entries ahead.
#[inline(always)]
fn gather_row<T: Elem>(
    row_ptr: &[u32],
    cols: &[u32],
    vals: &[T],
    h: &[T],
    m: usize,
    i: usize,
    s: &mut [T],
) {
    let s = &mut s[..m];
    s.fill(T::ZERO);
    for k in row_ptr[i] as usize..row_ptr[i + 1] as usize {
        if let Some(&ahead) = cols.get(k + PREFETCH_AHEAD) {
            prefetch_row(h, ahead as usize * m, m);
        }
        let a = vals[k];
        let src = &h[cols[k] as usize * m..(cols[k] as usize + 1) * m];
        for (o, &x) in s.iter_mut().zip(src) {
            *o += a * x;
        }
    }
}

/// Asks for the cache lines of h[start..start + m] (a hint: no effect on values).
#[inline(always)]
pub(crate) fn prefetch_row<T>(h: &[T], start: usize, m: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        let bytes = m * std::mem::size_of::<T>();
        if start + m <= h.len() {
            let p = h[start..].as_ptr() as *const i8;
            let mut off = 0;
            while off < bytes {
                // SAFETY: prefetching is a hint, and the address lies inside `h`.
                unsafe {
                    std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                        p.add(off),
                    )
                };
                off += 64;
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (h, start, m);
}
