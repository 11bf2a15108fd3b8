//! The parameterization W(d, Z, Y, V) of [`crate::parameterization`] as one fused CPU op with
//! a hand-written backward: per sample, all n x n products, the Cayley solve and their
//! adjoints run in cache, instead of some forty small candle ops (each a pass over the batch
//! and a graph node). The tensor-op path stays the general case (any device) and the
//! reference this op is tested against.

// Per-sample matrix loops index several n x n arrays at once.
#![allow(clippy::needless_range_loop)]

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};
use faer::linalg::solvers::SolveCore;
use faer::{Conj, MatMut, MatRef};
use rayon::prelude::*;

use crate::kernels::{gemm, keep, multiversion, take_kept, with_slices, Elem, SavedActivations};
use crate::parameterization::{DiagonalMap, ParamConfig};

/// The op: input the free variables packed per row, [B, stride] (d, then Z, Y, V row-major;
/// a row may hold more after them, as the hypernetworks' output holds B(u)); output W
/// [B, n, n].
#[derive(Debug, Clone)]
pub(crate) struct FusedSynaptic {
    pub cfg: ParamConfig,
    pub n: usize,
    pub stride: usize,
    /// R and q, filled by the forward for [`crate::parameterization::Synaptic`]
    /// (`(Vec<T>, Vec<T>)`).
    pub rq: SavedActivations,
    /// The forward's per-sample intermediates, for the backward (`Vec<Sample<T>>`).
    pub saved: SavedActivations,
}

/// One sample's intermediates (row-major n x n unless noted).
struct Sample<T> {
    s: Vec<T>,
    r: Vec<T>,
    sr: Vec<T>,
    r2: Vec<T>,
    vtv: Vec<T>,
    /// q (n).
    q: Vec<T>,
    /// (I + M)^-1, for the backward.
    ainv: Vec<T>,
    /// The scale of V^T V in R, and ||V||_F^2.
    scale: f64,
    fro2: f64,
}

impl<T: Elem> Sample<T> {
    fn new(n: usize) -> Self {
        let z = || vec![T::ZERO; n * n];
        Sample {
            s: z(),
            r: z(),
            sr: z(),
            r2: z(),
            vtv: z(),
            q: vec![T::ZERO; n],
            ainv: z(),
            scale: 1.0,
            fro2: 0.0,
        }
    }
}

/// q = map(d) and dq/dd, elementwise.
#[inline(always)]
fn diag_map(d: f64, map: DiagonalMap) -> (f64, f64) {
    match map {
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

impl FusedSynaptic {
    /// W for the free variables packed per row of `free` ([B, stride]: d, then Z, Y, V
    /// row-major; the rest of a row is not read).
    fn fwd<T: Elem>(&self, free: &[T], b: usize) -> candle_core::Result<Vec<T>> {
        let (n, stride) = (self.n, self.stride);
        let nn = n * n;
        let mut w = vec![T::ZERO; b * nn];
        let samples: Vec<Sample<T>> = w
            .par_chunks_mut(nn)
            .enumerate()
            .map(|(s, w)| {
                let mut sm = Sample::new(n);
                let (ds, zs) = free[s * stride..s * stride + n + 3 * nn].split_at(n);
                synaptic_fwd(self, ds, zs, n, &mut sm, w);
                sm
            })
            .collect();
        if let Some(bad) = w.iter().position(|v| !v.to_f64().is_finite()) {
            candle_core::bail!(
                "parameterization: sample {} gives a non-finite W (non-finite free variables?)",
                bad / nn
            )
        }
        let r: Vec<T> = samples.iter().flat_map(|sm| sm.r.iter().copied()).collect();
        let q: Vec<T> = samples.iter().flat_map(|sm| sm.q.iter().copied()).collect();
        keep(&self.rq, (r, q));
        keep(&self.saved, samples);
        Ok(w)
    }

    /// The gradient with respect to `free` ([B, stride], zero past the free variables).
    fn bwd<T: Elem>(&self, free: &[T], g: &[T], b: usize) -> Vec<T> {
        let (n, stride) = (self.n, self.stride);
        let nn = n * n;
        // The forward's intermediates, else recomputed.
        let kept = take_kept::<Vec<Sample<T>>>(&self.saved).filter(|s| s.len() == b);
        let samples = kept.unwrap_or_else(|| {
            (0..b)
                .into_par_iter()
                .map(|s| {
                    let (mut sm, mut w) = (Sample::new(n), vec![T::ZERO; nn]);
                    let (ds, zs) = free[s * stride..s * stride + n + 3 * nn].split_at(n);
                    synaptic_fwd(self, ds, zs, n, &mut sm, &mut w);
                    sm
                })
                .collect()
        });
        let mut dfree = vec![T::ZERO; b * stride];
        dfree.par_chunks_mut(stride).enumerate().for_each_init(
            || {
                let z = || vec![T::ZERO; nn];
                [z(), z(), z(), z()]
            },
            |t, (s, df)| {
                let (ds, zs) = free[s * stride..s * stride + n + 3 * nn].split_at(n);
                let (dd, dzyv) = df[..n + 3 * nn].split_at_mut(n);
                let gs = &g[s * nn..(s + 1) * nn];
                synaptic_bwd(self, ds, zs, gs, n, &samples[s], t, dd, dzyv);
            },
        );
        dfree
    }
}

multiversion! {
    /// The forward of one sample into `sm`; W into `w`.
    fn synaptic_fwd<T>(
        op: &FusedSynaptic,
        d: &[T],
        zyv: &[T],
        n: usize,
        sm: &mut Sample<T>,
        w: &mut [T],
    ) {
        let nn = n * n;
        let (z, y, v) = (&zyv[..nn], &zyv[nn..2 * nn], &zyv[2 * nn..3 * nn]);
        let cfg = &op.cfg;
        // M = Z^T Z + eps I + Y - Y^T; A = I + M; S = A^-1 (I - M) = 2 A^-1 - I (A and I - M
        // commute). The explicit inverse makes the backward's transposed solve a product.
        let m = &mut sm.sr; // scratch until SR is computed
        gemm(m, n, n, n, z, true, z, false, false);
        for i in 0..n {
            for j in 0..n {
                let mut v = m[i * n + j] + y[i * n + j] - y[j * n + i];
                if i == j {
                    v += T::from_f64(cfg.eps);
                }
                m[i * n + j] = v;
            }
        }
        // (Diagonals added after each elementwise pass: an i / n in the loop would cost more
        // than the pass.)
        let one = T::from_f64(1.0);
        sm.s.copy_from_slice(m);
        sm.ainv.fill(T::ZERO);
        for i in 0..n {
            sm.s[i * n + i] += one;
            sm.ainv[i * n + i] = one;
        }
        let lu = MatRef::from_row_major_slice(&sm.s, n, n).partial_piv_lu();
        let ainv = MatMut::from_row_major_slice_mut(&mut sm.ainv, n, n);
        lu.solve_in_place_with_conj(Conj::No, ainv);
        let two = T::from_f64(2.0);
        for (s, a) in sm.s.iter_mut().zip(&sm.ainv) {
            *s = two * *a;
        }
        for i in 0..n {
            sm.s[i * n + i] -= one;
        }
        // R = scale V^T V + eps I.
        gemm(&mut sm.vtv, n, n, n, v, true, v, false, false);
        let fro2: f64 = v.iter().map(|x| x.to_f64() * x.to_f64()).sum();
        let scale = if cfg.r_max.is_finite() {
            cfg.r_max / (cfg.r_max + fro2)
        } else {
            1.0
        };
        let (sc, eps) = (T::from_f64(scale), T::from_f64(cfg.eps));
        for (r, v) in sm.r.iter_mut().zip(&sm.vtv) {
            *r = sc * *v;
        }
        for i in 0..n {
            sm.r[i * n + i] += eps;
        }
        sm.scale = scale;
        sm.fro2 = fro2;
        gemm(&mut sm.sr, n, n, n, &sm.s, false, &sm.r, false, false);
        gemm(&mut sm.r2, n, n, n, &sm.r, false, &sm.r, false, false);
        let k = T::from_f64(2.0 * (1.0 - cfg.c).sqrt());
        for i in 0..n {
            let q = T::from_f64(diag_map(d[i].to_f64(), cfg.diagonal).0);
            sm.q[i] = q;
            let (kq, q2) = (k * q, q * q);
            for j in 0..n {
                w[i * n + j] = kq * sm.sr[i * n + j] - q2 * sm.r2[i * n + j];
            }
        }
    }
}

multiversion! {
    /// One sample's backward from dL/dW = g: dd (n) and dZ, dY, dV (3 n x n) into `dzyv`.
    fn synaptic_bwd<T>(
        op: &FusedSynaptic,
        d: &[T],
        zyv: &[T],
        g: &[T],
        n: usize,
        sm: &Sample<T>,
        t: &mut [Vec<T>; 4],
        dd: &mut [T],
        dzyv: &mut [T],
    ) {
        let nn = n * n;
        let cfg = &op.cfg;
        let (z, v) = (&zyv[..nn], &zyv[2 * nn..3 * nn]);
        let (dz, rest) = dzyv.split_at_mut(nn);
        let (dy, dv) = rest.split_at_mut(nn);
        let k = T::from_f64(2.0 * (1.0 - cfg.c).sqrt());
        let [dsr, dr2, ds, dr] = t;
        // W = k diag(q) SR - diag(q^2) R2.
        for i in 0..n {
            let q = sm.q[i];
            let mut dq = T::ZERO;
            for j in 0..n {
                let gv = g[i * n + j];
                dsr[i * n + j] = k * q * gv;
                dr2[i * n + j] = -(q * q) * gv;
                dq += gv * (k * sm.sr[i * n + j] - T::from_f64(2.0) * q * sm.r2[i * n + j]);
            }
            dd[i] = dq * T::from_f64(diag_map(d[i].to_f64(), cfg.diagonal).1);
        }
        // SR = S R, R2 = R R (R symmetric): dS = dSR R, dR = S^T dSR + dR2 R + R dR2.
        gemm(ds, n, n, n, dsr, false, &sm.r, false, false);
        gemm(dr, n, n, n, &sm.s, true, dsr, false, false);
        gemm(dr, n, n, n, dr2, false, &sm.r, false, true);
        gemm(dr, n, n, n, &sm.r, false, dr2, false, true);
        // S = A^-1 (I - M), A = I + M: dB = A^-T dS, dM = -dB S^T - dB.
        gemm(dr2, n, n, n, &sm.ainv, true, ds, false, false);
        let db = &*dr2;
        let dm = &mut *dsr;
        gemm(dm, n, n, n, db, false, &sm.s, true, false);
        for i in 0..nn {
            dm[i] = -(dm[i] + db[i]);
        }
        // M = Z^T Z + eps I + Y - Y^T: dZ = Z (dM + dM^T), dY = dM - dM^T.
        let sym = &mut *ds;
        for i in 0..n {
            for j in 0..n {
                sym[i * n + j] = dm[i * n + j] + dm[j * n + i];
                dy[i * n + j] = dm[i * n + j] - dm[j * n + i];
            }
        }
        gemm(dz, n, n, n, z, false, sym, false, false);
        // R = scale V^T V + eps I, scale = r_max / (r_max + ||V||_F^2).
        let dscale: f64 = (0..nn).map(|i| dr[i].to_f64() * sm.vtv[i].to_f64()).sum();
        let sc = T::from_f64(sm.scale);
        for i in 0..n {
            for j in 0..n {
                sym[i * n + j] = sc * (dr[i * n + j] + dr[j * n + i]);
            }
        }
        gemm(dv, n, n, n, v, false, sym, false, false);
        if cfg.r_max.is_finite() {
            let dfro = -dscale * cfg.r_max / (cfg.r_max + sm.fro2).powi(2);
            let c2 = T::from_f64(2.0 * dfro);
            for i in 0..nn {
                dv[i] += c2 * v[i];
            }
        }
    }
}

fn slice<'a, T: Elem>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => candle_core::bail!("parameterization kernel: inputs must be contiguous"),
    }
}

impl CustomOp1 for FusedSynaptic {
    fn name(&self) -> &'static str {
        "fused-synaptic-matrix"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, stride) = l1.shape().dims2()?;
        let n = self.n;
        if stride != self.stride || stride < n + 3 * n * n {
            candle_core::bail!(
                "parameterization kernel: free variables {:?} do not fit n = {n}",
                l1.dims()
            )
        }
        let out = match s1.dtype() {
            DType::F32 => f32::to_cpu_storage_owned(self.fwd::<f32>(slice(s1, l1)?, b)?),
            DType::F64 => f64::to_cpu_storage_owned(self.fwd::<f64>(slice(s1, l1)?, b)?),
            dt => candle_core::bail!("parameterization kernel: unsupported dtype {dt:?}"),
        };
        Ok((out, Shape::from((b, n, n))))
    }

    fn bwd(&self, free: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let b = free.dims2()?.0;
        macro_rules! go {
            ($t:ty) => {{
                let df = with_slices::<$t, _>(&[free, g], |s| {
                    crate::profile::time(crate::profile::Span::ParameterizationBackward, || {
                        self.bwd::<$t>(s[0], s[1], b)
                    })
                })?;
                Tensor::from_vec(df, free.dims(), free.device())?
            }};
        }
        Ok(Some(match free.dtype() {
            DType::F32 => go!(f32),
            _ => go!(f64),
        }))
    }
}
