//! The discrete-time parameterization W(d, K, L) of
//! [`crate::parameterization::discrete`] as one fused CPU op with a hand-written backward:
//! per sample, the Gram matrix G, its inverse, the two blocks Kt and Lt, W and their
//! adjoints in cache, instead of some twenty candle ops (each a pass over the batch and a
//! graph node). The tensor-op path stays the general case (any device) and the reference
//! this op is tested against.
//!
//! Per sample, with X1 = I + K, X2 = L, q = map(d) and c = 2 rho_b (1 - beta):
//!
//! ```text
//! G = I + X1^T X1 + X2^T X2,  Kt = 2 X1 G^-1,  Lt = 2 G^-1 X2^T,  M = Lt Kt,
//! W_ij = c q_i M_ij / q_j
//! ```
//!
//! and backward from g = dL/dW (G^-1 symmetric):
//!
//! ```text
//! dM_ij = c q_i g_ij / q_j,  dq_k = (sum_j g_kj W_kj - sum_i g_ik W_ik) / q_k
//! E = 2 dKt = 2 Lt^T dM,  F = 2 dLt = 2 dM Kt^T
//! dX1 = E G^-1 + X1 S,  dX2 = F^T G^-1 + X2 S,  with S = dG + dG^T,
//! dG = -G^-1 (X1^T E + F X2) G^-1.
//! ```
//!
//! The metric's factor r (P = r^T r) and q come out of the forward without gradients (they
//! serve the certificates), r computed in f64: r = (2 (1 - m))^{1/2} Kt D for beta = 0, else
//! the Cholesky factor of P = 2 (1 - m) D ((1 - beta) Kt^T Kt + beta I) D.

// Per-sample matrix loops index several n x n arrays at once.
#![allow(clippy::needless_range_loop)]

use rayon::prelude::*;

use crate::cpu::param::diag_map;
use crate::cpu::small::{invert, mm, transpose};
use crate::cpu::{keep, multiversion, pool, take_kept, with_fixed_width, Elem, SavedActivations};
use crate::parameterization::config::ParamConfig;

/// The op: input the free variables packed per row, [B, n + 2 n^2] (d, then K, L
/// row-major); output W [B, n, n].
#[derive(Debug, Clone)]
pub(crate) struct FusedDiscrete {
    pub cfg: ParamConfig,
    pub n: usize,
    /// r and q, filled by the forward for [`crate::parameterization::Synaptic`]
    /// (`(Vec<T>, Vec<T>)`).
    pub rq: SavedActivations,
    /// Keep the forward's intermediates for a backward (false in evaluation).
    pub keep: bool,
    /// The forward's per-sample intermediates ([`Saved`]).
    pub saved: SavedActivations,
}

/// The forward's intermediates for a batch: per sample G^-1, Kt, Lt^T, M (n x n each,
/// row-major) and q (n), in one buffer.
struct Saved<T> {
    b: usize,
    buf: Vec<T>,
}

const SAVED_MATRICES: usize = 4;

fn sample_len(n: usize) -> usize {
    SAVED_MATRICES * n * n + n
}

impl FusedDiscrete {
    /// The length of one sample's free variables: d, then K, L.
    pub(crate) fn packed_len(&self) -> usize {
        self.n + 2 * self.n * self.n
    }

    /// c = 2 rho_b (1 - beta), W's scale.
    fn scale(&self) -> f64 {
        2.0 * self.cfg.construction_factor() * (1.0 - self.cfg.p_floor)
    }

    /// W for the free variables packed per row of `free` ([B, n + 2 n^2]).
    pub(crate) fn fwd<T: Elem>(&self, free: &[T], b: usize) -> candle_core::Result<Vec<T>> {
        let (n, stride) = (self.n, self.packed_len());
        let (nn, per) = (n * n, sample_len(n));
        let (mut w, mut r, mut q) = (
            vec![T::ZERO; b * nn],
            vec![T::ZERO; b * nn],
            vec![T::ZERO; b * n],
        );
        let mut buf = if self.keep {
            pool::take::<T>(b * per)
        } else {
            Vec::new()
        };
        // Per sample: whether its metric factor exists (P positive definite).
        let mut factored = vec![true; b];
        let one = |s: usize,
                   w: &mut [T],
                   r: &mut [T],
                   q: &mut [T],
                   ok: &mut bool,
                   part: &mut [T],
                   t: &mut Scratch<T>| {
            let (ds, kl) = free[s * stride..s * stride + stride].split_at(n);
            discrete_fwd(self, ds, kl, n, part, t, w);
            let (kt, qs) = (&part[nn..2 * nn], &part[SAVED_MATRICES * nn..]);
            q.copy_from_slice(qs);
            *ok = self.metric_factor(kt, qs, r, t);
        };
        let outs = w
            .par_chunks_mut(nn)
            .zip(r.par_chunks_mut(nn))
            .zip(q.par_chunks_mut(n))
            .zip(factored.par_iter_mut())
            .enumerate();
        if self.keep {
            outs.zip(buf.par_chunks_mut(per)).for_each_init(
                || Scratch::new(n),
                |t, ((s, (((w, r), q), ok)), part)| one(s, w, r, q, ok, part, t),
            );
        } else {
            outs.for_each_init(
                || (Scratch::new(n), vec![T::ZERO; per]),
                |(t, part), (s, (((w, r), q), ok))| one(s, w, r, q, ok, part, t),
            );
        }
        if let Some(bad) = w.iter().position(|v| !v.to_f64().is_finite()) {
            pool::give(buf);
            candle_core::bail!(
                "discrete-time parameterization: sample {} gives a non-finite W (non-finite free variables?)",
                bad / nn
            )
        }
        if let Some(bad) = factored.iter().position(|ok| !ok) {
            pool::give(buf);
            candle_core::bail!(
                "discrete-time parameterization: sample {bad}'s metric P is not positive definite (its Cholesky factorization failed)"
            )
        }
        keep(&self.rq, (r, q));
        if self.keep {
            keep(&self.saved, Saved { b, buf });
        }
        Ok(w)
    }

    /// The factor r of the metric P = r^T r from Kt and q (its Cholesky factor in f64,
    /// written in T); false where P is not positive definite. `t` is scratch.
    fn metric_factor<T: Elem>(&self, kt: &[T], q: &[T], r: &mut [T], t: &mut Scratch<T>) -> bool {
        let mut ok = false;
        metric_factor_sample(
            self.cfg.margin,
            self.cfg.p_floor,
            kt,
            q,
            r,
            &mut t.m[0],
            &mut t.p,
            &mut t.col,
            self.n,
            &mut ok,
        );
        ok
    }

    /// The gradient with respect to `free` ([B, n + 2 n^2]) from dL/dW = `g`.
    pub(crate) fn bwd<T: Elem>(&self, free: &[T], g: &[T], b: usize) -> Vec<T> {
        let (n, stride) = (self.n, self.packed_len());
        let (nn, per) = (n * n, sample_len(n));
        let saved = take_kept::<Saved<T>>(&self.saved)
            .filter(|s| s.b == b && s.buf.len() == b * per)
            .map(|s| s.buf)
            .unwrap_or_else(|| {
                let mut buf = pool::take::<T>(b * per);
                buf.par_chunks_mut(per).enumerate().for_each_init(
                    || (Scratch::new(n), vec![T::ZERO; nn]),
                    |(t, w), (s, part)| {
                        let (ds, kl) = free[s * stride..s * stride + stride].split_at(n);
                        discrete_fwd(self, ds, kl, n, part, t, w);
                    },
                );
                buf
            });
        let mut dfree = pool::take::<T>(b * stride);
        dfree.par_chunks_mut(stride).enumerate().for_each_init(
            || Scratch::new(n),
            |t, (s, df)| {
                let (ds, kl) = free[s * stride..s * stride + stride].split_at(n);
                let (dd, dkl) = df.split_at_mut(n);
                let gs = &g[s * nn..(s + 1) * nn];
                discrete_bwd(
                    self,
                    ds,
                    kl,
                    gs,
                    n,
                    &saved[s * per..(s + 1) * per],
                    t,
                    dd,
                    dkl,
                );
            },
        );
        pool::give(saved);
        dfree
    }
}

/// Six n x n scratch matrices, the inversion's pivots, and the metric factor's f64 matrix
/// and column.
struct Scratch<T> {
    m: [Vec<T>; 6],
    perm: Vec<usize>,
    p: Vec<f64>,
    col: Vec<f64>,
}

impl<T: Elem> Scratch<T> {
    fn new(n: usize) -> Self {
        let z = || vec![T::ZERO; n * n];
        Scratch {
            m: [z(), z(), z(), z(), z(), z()],
            perm: vec![0; n],
            p: vec![0.0; n * n],
            col: vec![0.0; n],
        }
    }
}

multiversion! {
    /// [`FusedDiscrete::metric_factor`] for one sample, m the margin and beta the floor; `kd`
    /// (n x n), `p` (n x n, f64) and `col` (n, f64) are scratch.
    fn metric_factor_sample<T>(
        m: f64,
        beta: f64,
        kt: &[T],
        q: &[T],
        r: &mut [T],
        kd: &mut [T],
        p: &mut [f64],
        col: &mut [f64],
        n: usize,
        ok: &mut bool,
    ) {
        // Kt D: column j scaled by 1 / q_j.
        for (kd_row, kt_row) in kd.chunks_exact_mut(n).zip(kt.chunks_exact(n)) {
            for ((v, &k), &qj) in kd_row.iter_mut().zip(kt_row).zip(&q[..n]) {
                *v = k / qj;
            }
        }
        if beta == 0.0 {
            let s = T::from_f64((2.0 * (1.0 - m)).sqrt());
            for (rv, v) in r.iter_mut().zip(kd.iter()) {
                *rv = s * *v;
            }
            *ok = true;
            return;
        }
        // P = s ((1 - beta) (Kt D)^T (Kt D) + beta D^2), the product in T (as the tensor-op
        // path forms it), the rest in f64.
        with_fixed_width!(n, {
            mm(r, kd, true, kd, n, false);
        });
        let s = 2.0 * (1.0 - m);
        for (pv, rv) in p.iter_mut().zip(r.iter()) {
            *pv = s * ((1.0 - beta) * rv.to_f64());
        }
        for i in 0..n {
            let qi = q[i].to_f64();
            p[i * n + i] = s * ((1.0 - beta) * r[i * n + i].to_f64() + beta / (qi * qi));
        }
        // Its Cholesky factor P = L L^T (the certificate only needs some factor r with
        // r^T r = P: what the verification proves with is r itself), over whole rows (only
        // the lower triangle is read). With n at run time: with n a constant LLVM unrolls
        // the rows and vectorizes across them with gathers for AVX-512 (three times
        // slower, perf).
        crate::certificates::definite::cholesky_kernel::<f64, true>(p, col, n, ok);
        if *ok {
            upper_from_lower(p, r, n);
        }
    }
}

/// r = L^T (upper triangular) from the lower triangle L of `p` (n x n), in T. Strided, so
/// not inlined into the vector twins (see `small::transpose`).
#[inline(never)]
fn upper_from_lower<T: Elem>(p: &[f64], r: &mut [T], n: usize) {
    for i in 0..n {
        for j in 0..n {
            r[i * n + j] = T::from_f64(if j >= i { p[j * n + i] } else { 0.0 });
        }
    }
}

multiversion! {
    /// The forward of one sample: its [`Saved`] part (G^-1, Kt, Lt^T, M, q) into `part`, W
    /// into `w`.
    fn discrete_fwd<T>(
        op: &FusedDiscrete,
        d: &[T],
        kl: &[T],
        n: usize,
        part: &mut [T],
        t: &mut Scratch<T>,
        w: &mut [T],
    ) {
        with_fixed_width!(n, {
            let nn = n * n;
            let (k, l) = (&kl[..nn], &kl[nn..2 * nn]);
            let (ginv, rest) = part.split_at_mut(nn);
            let (kt, rest) = rest.split_at_mut(nn);
            let (ltt, rest) = rest.split_at_mut(nn);
            let (m, q) = rest.split_at_mut(nn);
            let [x1, tmp, _, _, _, _] = &mut t.m;
            let (x1, tmp) = (&mut x1[..nn], &mut tmp[..nn]);
            let one = T::from_f64(1.0);
            let two = T::from_f64(2.0);
            // X1 = I + K; G = I + X1^T X1 + L^T L.
            x1.copy_from_slice(k);
            for i in 0..n {
                x1[i * n + i] += one;
            }
            mm(ginv, x1, true, x1, n, false);
            mm(ginv, l, true, l, n, true);
            for i in 0..n {
                ginv[i * n + i] += one;
            }
            invert(ginv, tmp, &mut t.perm, n);
            // Kt = 2 X1 G^-1; Lt = 2 G^-1 L^T = 2 (L G^-1)^T, kept as Lt^T = 2 L G^-1 (the
            // products below read it transposed, which saves forming Lt).
            mm(kt, x1, false, ginv, n, false);
            mm(ltt, l, false, ginv, n, false);
            for (a, b) in kt.iter_mut().zip(ltt.iter_mut()) {
                *a *= two;
                *b *= two;
            }
            mm(m, ltt, true, kt, n, false);
            // W_ij = c q_i M_ij / q_j.
            let c = op.scale();
            for i in 0..n {
                q[i] = T::from_f64(diag_map(d[i].to_f64(), op.cfg.diagonal).0);
            }
            for (j, tj) in tmp[..n].iter_mut().enumerate() {
                *tj = one / q[j];
            }
            for i in 0..n {
                let ci = T::from_f64(c) * q[i];
                let row = i * n..(i + 1) * n;
                for ((wv, mv), inv) in w[row.clone()].iter_mut().zip(&m[row]).zip(&tmp[..n]) {
                    *wv = ci * *mv * *inv;
                }
            }
        })
    }
}

multiversion! {
    /// One sample's backward from dL/dW = g: dd (n) and dK, dL (2 n x n) into `dkl`.
    fn discrete_bwd<T>(
        op: &FusedDiscrete,
        d: &[T],
        kl: &[T],
        g: &[T],
        n: usize,
        part: &[T],
        t: &mut Scratch<T>,
        dd: &mut [T],
        dkl: &mut [T],
    ) {
        with_fixed_width!(n, {
            let nn = n * n;
            let (k, l) = (&kl[..nn], &kl[nn..2 * nn]);
            let (ginv, kt, ltt, m) = (&part[..nn], &part[nn..2 * nn], &part[2 * nn..3 * nn], &part[3 * nn..4 * nn]);
            let q = &part[SAVED_MATRICES * nn..SAVED_MATRICES * nn + n];
            let (dk, dl) = dkl.split_at_mut(nn);
            let [dm, e, f, dgi, x1, tmp] = &mut t.m;
            let (dm, e, f, dgi, x1, tmp) = (&mut dm[..nn], &mut e[..nn], &mut f[..nn], &mut dgi[..nn], &mut x1[..nn], &mut tmp[..nn]);
            let one = T::from_f64(1.0);
            let two = T::from_f64(2.0);
            let c = T::from_f64(op.scale());
            // W_ij = c q_i M_ij / q_j: dM and dq (row sums less column sums of g . W).
            for j in 0..n {
                tmp[j] = one / q[j];
            }
            // Column sums in f's first row (f is written below).
            let col = &mut f[..n];
            col.fill(T::ZERO);
            // The row's terms in dgi's first row (dgi is written below), so that everything
            // but the row sum is a vector loop; the row sum keeps its order.
            let terms = &mut dgi[..n];
            for i in 0..n {
                let ci = c * q[i];
                let (gi, mi, dmi) = (&g[i * n..][..n], &m[i * n..][..n], &mut dm[i * n..][..n]);
                for j in 0..n {
                    let a = gi[j] * ci * mi[j] * tmp[j];
                    terms[j] = a;
                    col[j] += a;
                    dmi[j] = ci * gi[j] * tmp[j];
                }
                let mut row_sum = T::ZERO;
                for &a in terms.iter() {
                    row_sum += a;
                }
                e[i] = row_sum;
            }
            for i in 0..n {
                let dq = (e[i] - col[i]) / q[i];
                dd[i] = dq * T::from_f64(diag_map(d[i].to_f64(), op.cfg.diagonal).1);
            }
            // E = 2 Lt^T dM, F = 2 dM Kt^T.
            mm(e, ltt, false, dm, n, false);
            transpose(tmp, kt, n);
            mm(f, dm, false, tmp, n, false);
            for (a, b) in e.iter_mut().zip(f.iter_mut()) {
                *a *= two;
                *b *= two;
            }
            // X1 = I + K.
            x1.copy_from_slice(k);
            for i in 0..n {
                x1[i * n + i] += one;
            }
            // dG^-1 = X1^T E + F L; dG = -G^-1 dG^-1 G^-1; S = dG + dG^T (in dm).
            mm(dgi, x1, true, e, n, false);
            mm(dgi, f, false, l, n, true);
            mm(tmp, ginv, false, dgi, n, false);
            mm(dgi, tmp, false, ginv, n, false);
            transpose(tmp, dgi, n);
            for (s, (a, b)) in dm.iter_mut().zip(dgi.iter().zip(tmp.iter())) {
                *s = T::ZERO - (*a + *b);
            }
            // dK = E G^-1 + X1 S, dL = F^T G^-1 + L S.
            mm(dk, e, false, ginv, n, false);
            mm(dk, x1, false, dm, n, true);
            mm(dl, f, true, ginv, n, false);
            mm(dl, l, false, dm, n, true);
        })
    }
}

impl crate::cpu::hyper_synaptic::PackedParam for FusedDiscrete {
    const NAME: &'static str = "fused-discrete-synaptic-matrix";
    fn n(&self) -> usize {
        self.n
    }
    fn packed_len(&self) -> usize {
        FusedDiscrete::packed_len(self)
    }
    fn keeps(&self) -> bool {
        self.keep
    }
    fn fwd<T: Elem>(&self, free: &[T], b: usize) -> candle_core::Result<Vec<T>> {
        FusedDiscrete::fwd(self, free, b)
    }
    fn bwd<T: Elem>(&self, free: &[T], g: &[T], b: usize) -> Vec<T> {
        FusedDiscrete::bwd(self, free, g, b)
    }
}
