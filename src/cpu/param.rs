//! The parameterization W(d, Z, Y, V) of [`crate::parameterization`] as one fused CPU op with
//! a hand-written backward: per sample, all n x n products, the Cayley solve and their
//! adjoints run in cache, instead of some forty small candle ops (each a pass over the batch
//! and a graph node). The tensor-op path stays the general case (any device) and the
//! reference this op is tested against.

// Per-sample matrix loops index several n x n arrays at once.
#![allow(clippy::needless_range_loop)]

use rayon::prelude::*;

use crate::cpu::small::{invert, mm, transpose};
use crate::cpu::{
    keep, lane_dot, lane_sum, multiversion, pool, take_kept, with_fixed_width, Elem,
    SavedActivations,
};
use crate::parameterization::config::{DiagonalMap, ParamConfig};

/// The op: input the free variables packed per row, [B, n + 3 n^2] (d, then Z, Y, V
/// row-major); output W [B, n, n].
#[derive(Debug, Clone)]
pub(crate) struct FusedSynaptic {
    pub cfg: ParamConfig,
    pub n: usize,
    /// R and q, filled by the forward for [`crate::parameterization::Synaptic`]
    /// (`(Vec<T>, Vec<T>)`).
    pub rq: SavedActivations,
    /// Keep the forward's intermediates for a backward (false when no gradient flows into
    /// the free variables: evaluation).
    pub keep: bool,
    /// The forward's per-sample intermediates, for the backward ([`Saved`]).
    pub saved: SavedActivations,
}

/// The forward's intermediates for a batch: per sample, [`SAVED_MATRICES`] n x n matrices
/// (S, (I + M)^-1, R, S R, R R, V^T V, row-major) and then q (n), in one buffer.
struct Saved<T> {
    b: usize,
    buf: Vec<T>,
}

/// The n x n matrices a sample keeps.
const SAVED_MATRICES: usize = 6;

/// One sample's part of [`Saved`], split into its matrices.
struct SampleRef<'a, T> {
    s: &'a [T],
    ainv: &'a [T],
    r: &'a [T],
    sr: &'a [T],
    r2: &'a [T],
    vtv: &'a [T],
    q: &'a [T],
}

fn sample_len(n: usize) -> usize {
    SAVED_MATRICES * n * n + n
}

fn split_sample<T>(part: &[T], n: usize) -> SampleRef<'_, T> {
    let nn = n * n;
    let m = |i: usize| &part[i * nn..(i + 1) * nn];
    SampleRef {
        s: m(0),
        ainv: m(1),
        r: m(2),
        sr: m(3),
        r2: m(4),
        vtv: m(5),
        q: &part[SAVED_MATRICES * nn..SAVED_MATRICES * nn + n],
    }
}

/// q = map(d) and dq/dd, elementwise.
#[inline(always)]
pub(crate) fn diag_map(d: f64, map: DiagonalMap) -> (f64, f64) {
    match map {
        DiagonalMap::Exp { bound } if bound.is_infinite() => {
            let q = d.exp();
            (q, q)
        }
        DiagonalMap::Exp { bound } => {
            let t = (d / bound).tanh();
            let q = (bound * t).exp();
            (q, q * (1.0 - t * t))
        }
        DiagonalMap::Clamped { floor } => {
            if d >= floor {
                (d, 1.0)
            } else {
                (floor, 0.0)
            }
        }
    }
}

/// The scale of V^T V in R, r_max / (r_max + ||V||_F^2) (1 without a bound), and ||V||_F^2.
#[inline(always)]
fn r_scale<T: Elem>(v: &[T], cfg: &ParamConfig) -> (f64, f64) {
    let fro2 = lane_dot(v, v).to_f64();
    let scale = if cfg.r_max.is_finite() {
        cfg.r_max / (cfg.r_max + fro2)
    } else {
        1.0
    };
    (scale, fro2)
}

impl FusedSynaptic {
    /// The length of one sample's free variables: d, then Z, Y, V.
    pub(crate) fn packed_len(&self) -> usize {
        self.n + 3 * self.n * self.n
    }
}

impl FusedSynaptic {
    /// W for the free variables packed per row of `free` ([B, n + 3 n^2]: d, then Z, Y, V
    /// row-major; the rest of a row is not read).
    pub(crate) fn fwd<T: Elem>(&self, free: &[T], b: usize) -> candle_core::Result<Vec<T>> {
        let (n, stride) = (self.n, self.packed_len());
        let (nn, per) = (n * n, sample_len(n));
        let (mut w, mut r, mut q) = (
            vec![T::ZERO; b * nn],
            vec![T::ZERO; b * nn],
            vec![T::ZERO; b * n],
        );
        // With a backward to come, each sample's part of one pooled buffer (every element
        // written by its forward); without, one part per thread, reused.
        let mut buf = if self.keep {
            pool::take::<T>(b * per)
        } else {
            Vec::new()
        };
        let one = |s: usize,
                   w: &mut [T],
                   r: &mut [T],
                   q: &mut [T],
                   part: &mut [T],
                   t: &mut [T],
                   perm: &mut [usize]| {
            let (ds, zs) = free[s * stride..s * stride + n + 3 * nn].split_at(n);
            synaptic_fwd(self, ds, zs, n, part, t, perm, w);
            let sm = split_sample(part, n);
            r.copy_from_slice(sm.r);
            q.copy_from_slice(sm.q);
        };
        let outs = w
            .par_chunks_mut(nn)
            .zip(r.par_chunks_mut(nn))
            .zip(q.par_chunks_mut(n))
            .enumerate();
        let scratch = || (vec![T::ZERO; nn], vec![0usize; n]);
        if self.keep {
            outs.zip(buf.par_chunks_mut(per))
                .for_each_init(scratch, |(t, perm), ((s, ((w, r), q)), part)| {
                    one(s, w, r, q, part, t, perm)
                });
        } else {
            outs.for_each_init(
                || (scratch(), vec![T::ZERO; per]),
                |((t, perm), part), (s, ((w, r), q))| one(s, w, r, q, part, t, perm),
            );
        }
        if let Some(bad) = w.iter().position(|v| !v.to_f64().is_finite()) {
            pool::give(buf);
            candle_core::bail!(
                "parameterization: sample {} gives a non-finite W (non-finite free variables?)",
                bad / nn
            )
        }
        keep(&self.rq, (r, q));
        if self.keep {
            keep(&self.saved, Saved { b, buf });
        }
        Ok(w)
    }

    /// The gradient with respect to `free` ([B, n + 3 n^2]).
    pub(crate) fn bwd<T: Elem>(&self, free: &[T], g: &[T], b: usize) -> Vec<T> {
        let (n, stride) = (self.n, self.packed_len());
        let (nn, per) = (n * n, sample_len(n));
        // The forward's intermediates, else recomputed.
        let saved = take_kept::<Saved<T>>(&self.saved)
            .filter(|s| s.b == b && s.buf.len() == b * per)
            .map(|s| s.buf)
            .unwrap_or_else(|| {
                let mut buf = pool::take::<T>(b * per);
                buf.par_chunks_mut(per).enumerate().for_each_init(
                    || (vec![T::ZERO; nn], vec![0usize; n], vec![T::ZERO; nn]),
                    |(t, perm, w), (s, part)| {
                        let (ds, zs) = free[s * stride..s * stride + n + 3 * nn].split_at(n);
                        synaptic_fwd(self, ds, zs, n, part, t, perm, w);
                    },
                );
                buf
            });
        // Zero past the free variables; where nothing follows them, every element is written.
        // Every element is written.
        let mut dfree = pool::take::<T>(b * stride);
        dfree.par_chunks_mut(stride).enumerate().for_each_init(
            || {
                let z = || vec![T::ZERO; nn];
                [z(), z(), z(), z(), z()]
            },
            |t, (s, df)| {
                let (ds, zs) = free[s * stride..s * stride + n + 3 * nn].split_at(n);
                let (dd, dzyv) = df[..n + 3 * nn].split_at_mut(n);
                let gs = &g[s * nn..(s + 1) * nn];
                let sm = split_sample(&saved[s * per..(s + 1) * per], n);
                synaptic_bwd(self, ds, zs, gs, n, &sm, t, dd, dzyv);
            },
        );
        pool::give(saved);
        dfree
    }
}

multiversion! {
    /// The forward of one sample: its [`Saved`] part into `part`, W into `w`; `t` (n x n)
    /// and `perm` (n) are scratch.
    fn synaptic_fwd<T>(
        op: &FusedSynaptic,
        d: &[T],
        zyv: &[T],
        n: usize,
        part: &mut [T],
        t: &mut [T],
        perm: &mut [usize],
        w: &mut [T],
    ) {
        with_fixed_width!(n, {
            let nn = n * n;
            let cfg = &op.cfg;
            let (z, y, v) = (&zyv[..nn], &zyv[nn..2 * nn], &zyv[2 * nn..3 * nn]);
            let (s, rest) = part.split_at_mut(nn);
            let (ainv, rest) = rest.split_at_mut(nn);
            let (r, rest) = rest.split_at_mut(nn);
            let (sr, rest) = rest.split_at_mut(nn);
            let (r2, rest) = rest.split_at_mut(nn);
            let (vtv, q) = rest.split_at_mut(nn);
            let one = T::from_f64(1.0);
            // A = I + M, M = Z^T Z + eps I + Y - Y^T; S = A^-1 (I - M) = 2 A^-1 - I (A and
            // I - M commute). The explicit inverse makes the backward's transposed solve a
            // product.
            mm(ainv, z, true, z, n, false);
            transpose(t, y, n);
            for ((a, yv), ytv) in ainv.iter_mut().zip(y).zip(t.iter()) {
                *a += *yv - *ytv;
            }
            let diag = one + T::from_f64(cfg.eps);
            for i in 0..n {
                ainv[i * n + i] += diag;
            }
            invert(ainv, t, perm, n);
            let two = T::from_f64(2.0);
            for (sv, a) in s.iter_mut().zip(ainv.iter()) {
                *sv = two * *a;
            }
            for i in 0..n {
                s[i * n + i] -= one;
            }
            // R = scale V^T V + eps I.
            mm(vtv, v, true, v, n, false);
            let (scale, _) = r_scale(v, cfg);
            let (sc, eps) = (T::from_f64(scale), T::from_f64(cfg.eps));
            for (rv, vv) in r.iter_mut().zip(vtv.iter()) {
                *rv = sc * *vv;
            }
            for i in 0..n {
                r[i * n + i] += eps;
            }
            mm(sr, s, false, r, n, false);
            mm(r2, r, false, r, n, false);
            // W = k diag(q) S R - diag(q^2) R R.
            let k = T::from_f64(2.0 * (1.0 - cfg.construction_rate()).sqrt());
            for i in 0..n {
                let qi = T::from_f64(diag_map(d[i].to_f64(), cfg.diagonal).0);
                q[i] = qi;
                let (kq, q2) = (k * qi, qi * qi);
                let row = i * n..(i + 1) * n;
                for ((wv, a), b) in w[row.clone()].iter_mut().zip(&sr[row.clone()]).zip(&r2[row]) {
                    *wv = kq * *a - q2 * *b;
                }
            }
        })
    }
}

multiversion! {
    /// One sample's backward from dL/dW = g: dd (n) and dZ, dY, dV (3 n x n) into `dzyv`;
    /// `t` holds five n x n scratch matrices.
    fn synaptic_bwd<T>(
        op: &FusedSynaptic,
        d: &[T],
        zyv: &[T],
        g: &[T],
        n: usize,
        sm: &SampleRef<'_, T>,
        t: &mut [Vec<T>; 5],
        dd: &mut [T],
        dzyv: &mut [T],
    ) {
        with_fixed_width!(n, {
            let nn = n * n;
            let cfg = &op.cfg;
            let (z, v) = (&zyv[..nn], &zyv[2 * nn..3 * nn]);
            let (dz, rest) = dzyv.split_at_mut(nn);
            let (dy, dv) = rest.split_at_mut(nn);
            let k = T::from_f64(2.0 * (1.0 - cfg.construction_rate()).sqrt());
            let [dsr, dr2, ds, dr, tr] = t;
            let (dsr, dr2, ds, dr, tr) = (&mut dsr[..nn], &mut dr2[..nn], &mut ds[..nn], &mut dr[..nn], &mut tr[..nn]);
            // W = k diag(q) SR - diag(q^2) R2: dq_i = sum_j g_ij (k SR_ij - 2 q_i R2_ij).
            for i in 0..n {
                let qi = sm.q[i];
                let row = i * n..(i + 1) * n;
                let (gr, srr, r2r) = (&g[row.clone()], &sm.sr[row.clone()], &sm.r2[row.clone()]);
                let (kq, q2, tq) = (k * qi, qi * qi, T::from_f64(2.0) * qi);
                for j in 0..n {
                    dsr[i * n + j] = kq * gr[j];
                    dr2[i * n + j] = T::ZERO - q2 * gr[j];
                    tr[i * n + j] = gr[j] * (k * srr[j] - tq * r2r[j]);
                }
                let dq = lane_sum(&tr[row]);
                dd[i] = dq * T::from_f64(diag_map(d[i].to_f64(), cfg.diagonal).1);
            }
            // SR = S R, R2 = R R (R symmetric): dS = dSR R, dR = S^T dSR + dR2 R + R dR2.
            mm(ds, dsr, false, sm.r, n, false);
            mm(dr, sm.s, true, dsr, n, false);
            mm(dr, dr2, false, sm.r, n, true);
            mm(dr, sm.r, false, dr2, n, true);
            // S = A^-1 (I - M), A = I + M: dB = A^-T dS, dM = -dB S^T - dB.
            let db = &mut *dr2;
            mm(db, sm.ainv, true, ds, n, false);
            transpose(tr, sm.s, n);
            let dm = &mut *dsr;
            mm(dm, db, false, tr, n, false);
            for (m, b) in dm.iter_mut().zip(db.iter()) {
                *m = T::ZERO - (*m + *b);
            }
            // M = Z^T Z + eps I + Y - Y^T: dZ = Z (dM + dM^T), dY = dM - dM^T.
            transpose(tr, dm, n);
            let sym = &mut *ds;
            for (((sv, yv), m), mt) in sym.iter_mut().zip(dy.iter_mut()).zip(dm.iter()).zip(tr.iter()) {
                *sv = *m + *mt;
                *yv = *m - *mt;
            }
            mm(dz, z, false, sym, n, false);
            // R = scale V^T V + eps I, scale = r_max / (r_max + ||V||_F^2).
            let (scale, fro2) = r_scale(v, cfg);
            let dscale = lane_dot(dr, sm.vtv).to_f64();
            transpose(tr, dr, n);
            let sc = T::from_f64(scale);
            for ((sv, a), b) in sym.iter_mut().zip(dr.iter()).zip(tr.iter()) {
                *sv = sc * (*a + *b);
            }
            mm(dv, v, false, sym, n, false);
            if cfg.r_max.is_finite() {
                let dfro = -dscale * cfg.r_max / (cfg.r_max + fro2).powi(2);
                let c2 = T::from_f64(2.0 * dfro);
                for (dvv, vv) in dv.iter_mut().zip(v) {
                    *dvv += c2 * *vv;
                }
            }
        })
    }
}

impl crate::cpu::hyper_synaptic::PackedParam for FusedSynaptic {
    const NAME: &'static str = "fused-synaptic-matrix";
    fn n(&self) -> usize {
        self.n
    }
    fn packed_len(&self) -> usize {
        FusedSynaptic::packed_len(self)
    }
    fn keeps(&self) -> bool {
        self.keep
    }
    fn fwd<T: Elem>(&self, free: &[T], b: usize) -> candle_core::Result<Vec<T>> {
        FusedSynaptic::fwd(self, free, b)
    }
    fn bwd<T: Elem>(&self, free: &[T], g: &[T], b: usize) -> Vec<T> {
        FusedSynaptic::bwd(self, free, g, b)
    }
}
