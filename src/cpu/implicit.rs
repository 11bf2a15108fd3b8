//! The implicit gradient's direct and certified backward passes on the host: per sample, J,
//! the adjoint (the pivoted solve; for the certified mode with its proven bound) and the
//! gradients of W and b.

use candle_core::{DType, Tensor};

use crate::activation::Activation;
use crate::cpu::{by_dtype, Elem};

/// The direct-mode backward on the CPU fast path: per sample on host slices, J = Psi'(W x* +
/// b), the solve of (I - W^T J) u = g (pivoted elimination) and then dL/dW = (J u) x*^T,
/// dL/db = J u, instead of the dozen batched candle ops and the separate LU of
/// `ImplicitGrad::adjoint` (the reference it is tested against).
pub(crate) fn direct_adjoint_on_host(
    act: Activation,
    w: &Tensor,
    b: &Tensor,
    x: &Tensor,
    g: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    let (bs, n) = x.dims2()?;
    Ok(by_dtype!(w.dtype(), "direct adjoint", T => {
        let (dw, v) = crate::cpu::with_slices::<T, _>(&[w, b, x, g], |s| {
            direct_adjoint::<T>(act, s[0], s[1], s[2], s[3], (bs, n))
        })?;
        (
            Tensor::from_vec(dw, (bs, n, n), w.device())?,
            Tensor::from_vec(v, (bs, n), w.device())?,
        )
    }))
}

fn direct_adjoint<T: crate::cpu::Elem>(
    act: Activation,
    w: &[T],
    b: &[T],
    x: &[T],
    g: &[T],
    (bs, n): (usize, usize),
) -> (Vec<T>, Vec<T>) {
    use rayon::prelude::*;
    let (mut dw, mut v) = (vec![T::ZERO; bs * n * n], vec![T::ZERO; bs * n]);
    dw.par_chunks_mut(n * n)
        .zip(v.par_chunks_mut(n))
        .enumerate()
        .for_each_init(
            || (vec![T::ZERO; n * n], vec![T::ZERO; n]),
            |(a, j), (s, (dws, vs))| {
                let ws = &w[s * n * n..(s + 1) * n * n];
                let xs = &x[s * n..(s + 1) * n];
                adjoint_sample(
                    act,
                    ws,
                    &b[s * n..(s + 1) * n],
                    xs,
                    &g[s * n..(s + 1) * n],
                    n,
                    a,
                    j,
                    dws,
                    vs,
                );
            },
        );
    (dw, v)
}

crate::cpu::multiversion! {
    /// One sample of [`direct_adjoint`]: `a` (n x n) and `j` (n) are scratch.
    fn adjoint_sample<T>(
        act: Activation,
        w: &[T],
        b: &[T],
        x: &[T],
        g: &[T],
        n: usize,
        a: &mut [T],
        j: &mut [T],
        dw: &mut [T],
        v: &mut [T],
    ) {
        derivatives(act, w, b, x, j);
        v.copy_from_slice(g);
        crate::cpu::small::solve_adjoint_system(w, j, a, v, n);
        gradients(j, x, v, dw);
    }
}

/// J = Psi'(W x + b) for one sample (inlined into the callers' AVX2 builds).
#[inline(always)]
fn derivatives<T: crate::cpu::Elem>(act: Activation, w: &[T], b: &[T], x: &[T], j: &mut [T]) {
    let n = x.len();
    for k in 0..n {
        let z = b[k] + crate::cpu::lane_dot(&w[k * n..(k + 1) * n], x);
        j[k] = T::from_f64(act.derivative_at(z.to_f64()));
    }
}

/// From the adjoint u (in `v`): dL/db = v = J u in place, dL/dW = v x^T.
#[inline(always)]
fn gradients<T: crate::cpu::Elem>(j: &[T], x: &[T], v: &mut [T], dw: &mut [T]) {
    let n = x.len();
    for k in 0..n {
        v[k] = j[k] * v[k];
    }
    for k in 0..n {
        let row = &mut dw[k * n..(k + 1) * n];
        for (d, xv) in row.iter_mut().zip(x) {
            *d = v[k] * *xv;
        }
    }
}

/// The certified-mode backward on the CPU fast path: J per sample on host slices, the
/// certified adjoint ([`crate::solver::certified::host::certified_adjoint`]: a direct solve, its
/// bound proven), then dL/dW = (J u) x*^T and dL/db = J u, instead of the batched candle ops
/// around the adjoint of `ImplicitGrad::adjoint` (the reference it is tested against).
pub(crate) fn certified_backward_on_host(
    act: Activation,
    w: &Tensor,
    b: &Tensor,
    x: &Tensor,
    g: &Tensor,
    cert: &crate::solver::Contraction,
    cfg: &crate::solver::SolverConfig,
) -> candle_core::Result<(Tensor, Tensor, crate::solver::SolveStats)> {
    use rayon::prelude::*;
    let (bs, n) = x.dims2()?;
    let metric = cert.metric.to_dtype(w.dtype())?;
    Ok(by_dtype!(w.dtype(), "certified adjoint", T => {
        let (dw, v, stats) = crate::cpu::with_slices::<T, _>(&[w, b, x, g, &metric], |s| {
            use crate::solver::certified::host::{direct_adjoint, finish_certified_adjoint, DirectScratch};
            let (w, b, x, g, r) = (s[0], s[1], s[2], s[3], s[4]);
            // One pass a sample: J, the direct adjoint u and its proof, dL/dW and dL/db.
            let (mut j, mut u) = (vec![T::ZERO; bs * n], vec![T::ZERO; bs * n]);
            let (mut dw, mut v) = (vec![T::ZERO; bs * n * n], vec![T::ZERO; bs * n]);
            let mut direct = vec![(f64::NAN, f64::INFINITY); bs];
            j.par_chunks_mut(n)
                .zip(u.par_chunks_mut(n))
                .zip(dw.par_chunks_mut(n * n))
                .zip(v.par_chunks_mut(n))
                .zip(direct.par_iter_mut())
                .enumerate()
                .for_each_init(
                    || DirectScratch::new(n),
                    |t, (s, ((((js, us), dws), vs), out))| {
                        let (nn, one) = (s * n * n..(s + 1) * n * n, s * n..(s + 1) * n);
                        let (ws, xs) = (&w[nn.clone()], &x[one.clone()]);
                        jacobian_sample(act, ws, &b[one.clone()], xs, js);
                        *out = direct_adjoint(
                            (ws, js, &g[one], &r[nn]),
                            cert.step[s],
                            cert.factor[s],
                            cfg.tol,
                            t,
                            us,
                        );
                        vs.copy_from_slice(us);
                        gradients_sample(js, xs, vs, dws);
                    },
                );
            let (stats, redone) =
                finish_certified_adjoint(w, &j, g, r, (bs, n), cert, cfg, &mut u, &direct)?;
            // The samples the certified iteration redid: their gradients from the new u.
            for s in redone {
                let (one, nn) = (s * n..(s + 1) * n, s * n * n..(s + 1) * n * n);
                v[one.clone()].copy_from_slice(&u[one.clone()]);
                gradients_sample(&j[one.clone()], &x[one.clone()], &mut v[one], &mut dw[nn]);
            }
            crate::Result::Ok((dw, v, stats))
        })??;
        (
            Tensor::from_vec(dw, (bs, n, n), w.device())?,
            Tensor::from_vec(v, (bs, n), w.device())?,
            stats,
        )
    }))
}

crate::cpu::multiversion! {
    /// [`derivatives`] for one sample, compiled for AVX2 where the CPU has it.
    fn jacobian_sample<T>(act: Activation, w: &[T], b: &[T], x: &[T], j: &mut [T]) {
        derivatives(act, w, b, x, j);
    }
}

crate::cpu::multiversion! {
    /// [`gradients`] for one sample, compiled for AVX2 where the CPU has it.
    fn gradients_sample<T>(j: &[T], x: &[T], v: &mut [T], dw: &mut [T]) {
        gradients(j, x, v, dw);
    }
}
