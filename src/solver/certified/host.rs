//! Certified forward iteration and its adjoint on CPU host slices (the method's host loop,
//! beside its tensor-op form in `mod.rs`), per sample and parallel over the batch, with the
//! stopping rule and bounds of [`crate::solver::certified`].
//!
//! Each step is two n x n products (the map and the norm of the step), both in the
//! column-update form y += x_k A[:, k] over the transposed matrix, so that y stays in
//! registers and no row needs a horizontal sum; the size ||x_k|| is evaluated only where the
//! rule could fire (below).

use rayon::prelude::*;

use crate::activation::Activation;
use crate::cpu::{has_fma, multiversion, Elem};
use crate::error::{Error, Result};
use crate::solver::rules::{CertifiedRule, Verdict};
use crate::solver::stats::{SampleStatus, SolveStats};
use crate::solver::{Contraction, SolverConfig};
use candle_core::Tensor;

/// One sample's outcome of a certified iteration.
pub(crate) struct CertifiedSample<T> {
    pub x: Vec<T>,
    pub steps: usize,
    /// ||f(x) - x|| / max(||f(x)||, 1e-6) at the returned x (Euclidean), as the other solvers.
    pub residual: f64,
    /// The certified bound on ||x - x*||_P / ||x||_P.
    pub error_bound: f64,
    /// The a-priori iteration bound N (infinite when it cannot be given).
    pub apriori: f64,
    pub status: SampleStatus,
}

impl<T> CertifiedSample<T> {
    /// No step taken, no bound.
    fn unstarted() -> Self {
        CertifiedSample {
            x: Vec::new(),
            steps: 0,
            residual: f64::INFINITY,
            error_bound: f64::INFINITY,
            apriori: f64::INFINITY,
            status: SampleStatus::MaxIter,
        }
    }
}

/// One sample's map and norm for [`iterate`]: the forward map or the adjoint's. A trait with
/// inlined methods rather than closures, so that both compile into the callers' AVX2 builds
/// (a closure is a function of its own, compiled for the baseline CPU: its fused
/// multiply-adds became library calls, measured 5x slower).
trait SampleMap<T> {
    /// h + M u into `out`.
    fn apply(&mut self, u: &[T], out: &mut [T]);
    /// The certificate's norm of `v`, in f64.
    fn norm(&mut self, v: &[T]) -> f64;
}

/// Certified iteration of u <- (1 - a) u + a (h + M u) for one sample, where `map.apply`
/// computes h + M u into its output (M u = Psi(W u + b) - h for the forward map) and
/// `map.norm` is the certificate's norm. Used for the forward map and the adjoint.
///
/// The rule needs ||x_k|| only where it could fire: with s = ||x_j|| evaluated at some step
/// j < k, ||x_k|| <= s + sum_{j < i <= k} Delta_i (the triangle inequality), so while
/// gamma / (1 - gamma) Delta_k > tol (s + that sum) the rule continues whatever ||x_k|| is,
/// and the norm is skipped (the verdict is the one the exact size gives). Inlined into the
/// callers' AVX2 builds.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn iterate<T: Elem>(
    x: &mut [T],
    a: f64,
    gamma: f64,
    tol: f64,
    max_iter: usize,
    map: &mut impl SampleMap<T>,
    fx: &mut [T],
    d: &mut [T],
) -> CertifiedSample<T> {
    let n = x.len();
    let rule = CertifiedRule { gamma, tol };
    let (ca, cb) = (T::from_f64(1.0 - a), T::from_f64(a));
    let mut delta1 = f64::NAN;
    let mut out = CertifiedSample::unstarted();
    // The last evaluated size and the steps taken since (an upper bound on the growth).
    let (mut size_at, mut drift) = (f64::NAN, 0.0f64);
    for k in 1..=max_iter {
        map.apply(x, fx);
        // The step's branch outside the loops, so that each is one vector loop.
        let (x, fx, d) = (&mut x[..n], &fx[..n], &mut d[..n]);
        if a == 1.0 {
            for i in 0..n {
                d[i] = fx[i] - x[i];
                x[i] = fx[i];
            }
        } else {
            for i in 0..n {
                let next = x[i] * ca + fx[i] * cb;
                d[i] = next - x[i];
                x[i] = next;
            }
        }
        let delta = map.norm(d);
        if k == 1 {
            delta1 = delta;
        }
        out.steps = k;
        drift += delta;
        let e = gamma / (1.0 - gamma) * delta;
        if delta.is_finite() && e > tol * (size_at + drift) && k < max_iter {
            // Continues whatever ||x_k|| is (NaN before the first size: not skipped).
            continue;
        }
        let size = map.norm(x);
        (size_at, drift) = (size, 0.0);
        match rule.judge(delta, size) {
            Verdict::Diverged => {
                out.status = SampleStatus::Diverged;
                out.error_bound = f64::NAN;
                break;
            }
            Verdict::Stop(bound) => {
                out.error_bound = bound;
                out.status = SampleStatus::Converged;
                break;
            }
            Verdict::Continue(bound) => out.error_bound = bound,
        }
    }
    // The residual of the returned iterate, as the other solvers report it.
    map.apply(x, fx);
    out.residual = relative_residual(x, fx);
    if out.status == SampleStatus::Converged {
        out.apriori = rule.apriori(delta1, size_at);
    }
    out.x = x.to_vec();
    out
}

/// ||f - x|| / max(||f||, 1e-6) in f64 (Euclidean), f = f(x): the residual every solver
/// reports.
#[inline(always)]
fn relative_residual<T: Elem>(x: &[T], f: &[T]) -> f64 {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (&xi, &fi) in x.iter().zip(f) {
        let r = (fi - xi).to_f64();
        num += r * r;
        den += fi.to_f64() * fi.to_f64();
    }
    num.sqrt() / den.sqrt().max(1e-6)
}

/// out = g + W^T (J u), J = diag(`j`), W row-major: the column-update form over W's own
/// rows (`ju` (n) is scratch). The adjoint's map, for its iteration and its direct solve.
#[inline(always)]
fn adjoint_map<T: Elem>(w: &[T], j: &[T], g: &[T], u: &[T], ju: &mut [T], out: &mut [T]) {
    for ((v, &jk), &uk) in ju.iter_mut().zip(j).zip(u) {
        *v = jk * uk;
    }
    affine_t(w, ju, Some(g), out);
}

/// out = b + A x for A given by its transpose `at` (n x n row-major: row k is A's column k),
/// as n column updates of register-held accumulators (for the common fixed sizes, which are
/// even).
#[inline(always)]
fn affine_t<T: Elem>(at: &[T], x: &[T], b: Option<&[T]>, out: &mut [T]) {
    macro_rules! fixed {
        ($n:literal) => {
            if has_fma() {
                affine_fixed::<T, $n, true>(at, x, b, out)
            } else {
                affine_fixed::<T, $n, false>(at, x, b, out)
            }
        };
    }
    match x.len() {
        8 => fixed!(8),
        16 => fixed!(16),
        32 => fixed!(32),
        n => {
            match b {
                Some(b) => out[..n].copy_from_slice(&b[..n]),
                None => out[..n].fill(T::ZERO),
            }
            for (k, &xk) in x.iter().enumerate() {
                for (o, &c) in out[..n].iter_mut().zip(&at[k * n..(k + 1) * n]) {
                    *o += xk * c;
                }
            }
        }
    }
}

#[inline(always)]
fn affine_fixed<T: Elem, const N: usize, const FMA: bool>(
    at: &[T],
    x: &[T],
    b: Option<&[T]>,
    out: &mut [T],
) {
    let (at, x) = (&at[..N * N], &x[..N]);
    // Two accumulators, for the even and the odd columns: each is a chain of N / 2
    // dependent multiply-adds instead of N (the product is latency-bound in registers).
    let (mut even, mut odd) = ([T::ZERO; N], [T::ZERO; N]);
    if let Some(b) = b {
        even.copy_from_slice(&b[..N]);
    }
    for k in (0..N).step_by(2) {
        let (x0, c0) = (x[k], &at[k * N..][..N]);
        let (x1, c1) = (x[k + 1], &at[(k + 1) * N..][..N]);
        for i in 0..N {
            if FMA {
                even[i] = x0.fused_mul_add(c0[i], even[i]);
                odd[i] = x1.fused_mul_add(c1[i], odd[i]);
            } else {
                even[i] += x0 * c0[i];
                odd[i] += x1 * c1[i];
            }
        }
    }
    for i in 0..N {
        out[i] = even[i] + odd[i];
    }
}

/// ||M v||_2 in f64 for M given by its transpose `mt` (the product in T, its squares summed
/// in f64, in four lanes: a sequential sum was a dependent chain as long as the product's);
/// `y` (n) is scratch. The stopping rule's norm: what is proven is proven afterwards, at the
/// iterate returned.
#[inline(always)]
fn norm_t<T: Elem>(mt: &[T], v: &[T], y: &mut [T]) -> f64 {
    affine_t(mt, v, None, y);
    let whole = y.len() / 4 * 4;
    let mut lanes = [0.0f64; 4];
    for c in (0..whole).step_by(4) {
        for l in 0..4 {
            let x = y[c + l].to_f64();
            lanes[l] += x * x;
        }
    }
    for &v in &y[whole..] {
        lanes[0] += v.to_f64() * v.to_f64();
    }
    ((lanes[0] + lanes[1]) + (lanes[2] + lanes[3])).sqrt()
}

multiversion! {
    /// inv = r^-T (row-major n x n); `t` (n) and `piv` (n) are scratch. Compiled for AVX2 +
    /// FMA where the CPU has them (the elimination's fused multiply-adds are otherwise
    /// library calls).
    fn inverse_transpose<T>(inv: &mut [T], r: &[T], t: &mut [T], piv: &mut [usize], n: usize) {
        crate::cpu::small::transpose(inv, r, n);
        crate::cpu::small::invert(inv, t, piv, n);
    }
}

/// The samples' iterates side by side, and their statistics.
pub(crate) fn collect<T: Elem>(samples: Vec<CertifiedSample<T>>) -> (Vec<T>, SolveStats) {
    let mut stats = SolveStats::default();
    let mut x = Vec::with_capacity(samples.first().map_or(0, |s| s.x.len()) * samples.len());
    for sm in samples {
        x.extend_from_slice(&sm.x);
        stats.steps.push(sm.steps);
        stats.residual.push(sm.residual);
        stats.status.push(sm.status);
        stats.fell_back.push(false);
        stats.error_bound.push(sm.error_bound);
        stats.apriori_steps.push(sm.apriori);
    }
    (x, stats)
}

/// One sample's matrices, transposed for [`affine_t`], and the iteration's vectors.
struct Scratch<T> {
    /// W^T (the forward map; the adjoint's W^T v is the column-update form of W's own rows).
    map_t: Vec<T>,
    /// The norm's matrix, transposed: r^T (forward), r^-1 = (r^-T)^T (adjoint).
    norm_t: Vec<T>,
    fx: Vec<T>,
    d: Vec<T>,
    y: Vec<T>,
    /// The adjoint's J u.
    ju: Vec<T>,
}

impl<T: Elem> Scratch<T> {
    fn new(n: usize) -> Self {
        let z = |k: usize| vec![T::ZERO; k];
        Scratch {
            map_t: z(n * n),
            norm_t: z(n * n),
            fx: z(n),
            d: z(n),
            y: z(n),
            ju: z(n),
        }
    }
}

multiversion! {
    /// One sample of [`solve_samples`]: W, r (row-major) and b; x from its start to its
    /// iterate, the outcome in `out`.
    fn forward_sample<T>(
        w: &[T],
        b: &[T],
        r: &[T],
        act: Activation,
        a: f64,
        gamma: f64,
        tol: f64,
        max_iter: usize,
        x: &mut [T],
        t: &mut Scratch<T>,
        out: &mut CertifiedSample<T>,
    ) {
        let n = x.len();
        crate::cpu::small::transpose(&mut t.map_t, w, n);
        crate::cpu::small::transpose(&mut t.norm_t, r, n);
        let mut map = Forward {
            wt: &t.map_t,
            b,
            act,
            rt: &t.norm_t,
            y: &mut t.y,
        };
        *out = iterate(x, a, gamma, tol, max_iter, &mut map, &mut t.fx, &mut t.d);
    }
}

/// x -> Psi(W x + b) in ||r x||.
struct Forward<'a, T> {
    wt: &'a [T],
    b: &'a [T],
    act: Activation,
    rt: &'a [T],
    y: &'a mut [T],
}

impl<T: Elem> SampleMap<T> for Forward<'_, T> {
    #[inline(always)]
    fn apply(&mut self, x: &[T], fx: &mut [T]) {
        affine_t(self.wt, x, Some(self.b), fx);
        crate::cpu::solver::psi_in_place(self.act, fx);
    }

    #[inline(always)]
    fn norm(&mut self, v: &[T]) -> f64 {
        norm_t(self.rt, v, self.y)
    }
}

/// Solves x = Psi(W x + b) per sample (host slices, row-major) by certified iteration from
/// x0 (zeros when None).
#[allow(clippy::too_many_arguments)]
pub(crate) fn solve_samples<T: Elem>(
    w: &[T],
    b: &[T],
    r: &[T],
    x0: Option<&[T]>,
    (bs, n): (usize, usize),
    act: Activation,
    (step, factor): (&[f64], &[f64]),
    tol: f64,
    max_iter: usize,
) -> Vec<CertifiedSample<T>> {
    (0..bs)
        .into_par_iter()
        .map_init(
            || Scratch::new(n),
            |t, s| {
                let mut x = x0.map_or_else(|| vec![T::ZERO; n], |x| x[s * n..(s + 1) * n].to_vec());
                let mut out = CertifiedSample::unstarted();
                forward_sample(
                    &w[s * n * n..(s + 1) * n * n],
                    &b[s * n..(s + 1) * n],
                    &r[s * n * n..(s + 1) * n * n],
                    act,
                    step[s],
                    factor[s],
                    tol,
                    max_iter,
                    &mut x,
                    t,
                    &mut out,
                );
                out
            },
        )
        .collect()
}

multiversion! {
    /// One sample of [`direct_adjoints`]: u = (I - W^T J)^-1 g by pivoted elimination over
    /// the units J keeps ([`crate::cpu::small::solve_adjoint_reduced`]) and the residual of u
    /// as [`iterate`] reports it; `a` (n x n), `idx`, `v` and `ju` (n) are scratch.
    fn direct_adjoint_sample<T>(
        w: &[T],
        j: &[T],
        g: &[T],
        a: &mut [T],
        idx: &mut [usize],
        v: &mut [T],
        ju: &mut [T],
        u: &mut [T],
        residual: &mut f64,
    ) {
        let n = u.len();
        crate::cpu::small::solve_adjoint_reduced(w, j, g, a, idx, v, u, n);
        let f = &mut a[..n];
        adjoint_map(w, j, g, u, ju, f);
        *residual = relative_residual(u, f);
    }
}

/// Scratch of one thread's direct adjoints ([`direct_adjoint`]): the sample's data in f64,
/// the elimination's matrix and the solve's vectors.
pub(crate) struct DirectScratch {
    w64: Vec<f64>,
    r64: Vec<f64>,
    a: Vec<f64>,
    j64: Vec<f64>,
    g64: Vec<f64>,
    ju: Vec<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
    idx: Vec<usize>,
}

impl DirectScratch {
    pub(crate) fn new(n: usize) -> Self {
        let z = |k: usize| vec![0.0f64; k];
        DirectScratch {
            w64: z(n * n),
            r64: z(n * n),
            a: z(n * n),
            j64: z(n),
            g64: z(n),
            ju: z(n),
            u: z(n),
            v: z(n),
            idx: vec![0; n],
        }
    }
}

/// One sample's adjoint u = (I - W^T J)^-1 g by a direct solve in f64 (host slices in T,
/// row-major: W and r n x n, j and g n), rounded to T into `u`; returns the proven bound on
/// ||u - u*||_{P^-1} / ||u||_{P^-1} at that rounded u
/// ([`crate::solver::verify::adjoint_sample_bound`]) and the residual. With the contraction
/// certificate, I - W^T J is invertible (W^T J contracts); a solve that fails numerically
/// comes out non-finite, with a NaN bound.
#[allow(clippy::too_many_arguments)]
pub(crate) fn direct_adjoint<T: Elem>(
    (w, j, g, r): (&[T], &[T], &[T], &[T]),
    step: f64,
    factor: f64,
    tol: f64,
    t: &mut DirectScratch,
    u: &mut [T],
) -> (f64, f64) {
    let f64s = |v: &[T], out: &mut [f64]| {
        for (o, x) in out.iter_mut().zip(v) {
            *o = x.to_f64();
        }
    };
    f64s(w, &mut t.w64);
    f64s(r, &mut t.r64);
    f64s(j, &mut t.j64);
    f64s(g, &mut t.g64);
    let mut residual = f64::INFINITY;
    direct_adjoint_sample(
        &t.w64,
        &t.j64,
        &t.g64,
        &mut t.a,
        &mut t.idx,
        &mut t.v,
        &mut t.ju,
        &mut t.u,
        &mut residual,
    );
    for (o, &v) in u.iter_mut().zip(&t.u) {
        *o = T::from_f64(v);
    }
    f64s(u, &mut t.u);
    let bound = crate::solver::verify::adjoint_sample_bound(
        &t.w64, &t.j64, &t.g64, &t.r64, &t.u, step, factor, tol,
    );
    (bound, residual)
}

multiversion! {
    /// One sample of [`adjoint_samples`]: `u` from its start to its iterate.
    fn adjoint_sample<T>(
        w: &[T],
        j: &[T],
        g: &[T],
        inv: &[T],
        a: f64,
        gamma: f64,
        tol: f64,
        max_iter: usize,
        u: &mut [T],
        t: &mut Scratch<T>,
        out: &mut CertifiedSample<T>,
    ) {
        let n = u.len();
        crate::cpu::small::transpose(&mut t.norm_t, inv, n);
        let mut map = Adjoint {
            w,
            j,
            g,
            ju: &mut t.ju,
            it: &t.norm_t,
            y: &mut t.y,
        };
        *out = iterate(u, a, gamma, tol, max_iter, &mut map, &mut t.fx, &mut t.d);
    }
}

/// u -> g + W^T (J u) in ||r^-T u|| (`it` = r^-1).
struct Adjoint<'a, T> {
    w: &'a [T],
    j: &'a [T],
    g: &'a [T],
    ju: &'a mut [T],
    it: &'a [T],
    y: &'a mut [T],
}

impl<T: Elem> SampleMap<T> for Adjoint<'_, T> {
    #[inline(always)]
    fn apply(&mut self, u: &[T], out: &mut [T]) {
        adjoint_map(self.w, self.j, self.g, u, self.ju, out);
    }

    #[inline(always)]
    fn norm(&mut self, v: &[T]) -> f64 {
        norm_t(self.it, v, self.y)
    }
}

/// The adjoint u = g + W^T J u per sample by certified iteration from `u0` in ||u||_{P^-1} =
/// ||r^-T u||, J = diag(`j`) (host slices, row-major). Errors when r^T is not invertible for
/// some sample (the norm, hence the certificate, is then not defined).
#[allow(clippy::too_many_arguments)]
pub(crate) fn adjoint_samples<T: Elem>(
    w: &[T],
    j: &[T],
    g: &[T],
    r: &[T],
    u0: &[T],
    (bs, n): (usize, usize),
    (step, factor): (&[f64], &[f64]),
    tol: f64,
    max_iter: usize,
) -> Result<Vec<CertifiedSample<T>>> {
    (0..bs)
        .into_par_iter()
        .map_init(
            || {
                (
                    Scratch::new(n),
                    vec![T::ZERO; n * n],
                    vec![T::ZERO; n],
                    vec![0usize; n],
                )
            },
            |(t, inv, tmp, piv), s| {
                // r^-T once: ||u||_{P^-1} = ||r^-T u||_2 (Gauss-Jordan with partial pivoting).
                inverse_transpose(inv, &r[s * n * n..(s + 1) * n * n], tmp, piv, n);
                if !inv.iter().all(|v| v.to_f64().is_finite()) {
                    return Err(Error::NonFinite {
                        what: "certified adjoint: r^-T (P is singular)",
                    });
                }
                let mut u = u0[s * n..(s + 1) * n].to_vec();
                let mut out = CertifiedSample::unstarted();
                adjoint_sample(
                    &w[s * n * n..(s + 1) * n * n],
                    &j[s * n..(s + 1) * n],
                    &g[s * n..(s + 1) * n],
                    inv,
                    step[s],
                    factor[s],
                    tol,
                    max_iter,
                    &mut u,
                    t,
                    &mut out,
                );
                Ok(out)
            },
        )
        .collect()
}

/// The certified adjoint u = g + W^T J u on host slices (row-major, J = diag(`j`), r the
/// certificate's metric factor), u in T, with its statistics.
///
/// Each sample is solved directly ([`direct_adjoint`]: (I - W^T J) u = g by pivoted
/// elimination in f64 over the units J keeps, against the iteration's 2 n^2 a step for about
/// 30 steps at rho = 0.9 and 1e-5), rounded to T as the gradient uses it, and its error bound
/// proven at that u (`solver::verify`: the bound holds for any u, however found). A sample
/// whose bound misses the tolerance (a failed elimination) runs the certified iteration in
/// f64 from there (`fell_back`), its bound proven again ([`finish_certified_adjoint`]); f64,
/// because f32 cannot deliver the iteration's tolerances (with gamma = 0.9 the rule needs
/// steps below (1 - gamma) / gamma tol = 1e-7 relative at tol 1e-6, the size of f32's
/// rounding of u itself).
pub(crate) fn certified_adjoint<T: Elem>(
    w: &[T],
    j: &[T],
    g: &[T],
    r: &[T],
    (bs, n): (usize, usize),
    cert: &Contraction,
    cfg: &SolverConfig,
) -> Result<(Vec<T>, SolveStats)> {
    let mut u = vec![T::ZERO; bs * n];
    let mut direct = vec![(f64::NAN, f64::INFINITY); bs];
    u.par_chunks_mut(n)
        .zip(direct.par_iter_mut())
        .enumerate()
        .for_each_init(
            || DirectScratch::new(n),
            |t, (s, (us, out))| {
                let (nn, one) = (s * n * n..(s + 1) * n * n, s * n..(s + 1) * n);
                *out = direct_adjoint(
                    (&w[nn.clone()], &j[one.clone()], &g[one], &r[nn]),
                    cert.step[s],
                    cert.factor[s],
                    cfg.tol,
                    t,
                    us,
                );
            },
        );
    let (stats, _) = finish_certified_adjoint(w, j, g, r, (bs, n), cert, cfg, &mut u, &direct)?;
    Ok((u, stats))
}

/// The certified adjoint's statistics from each sample's direct solution in `u` and its
/// (bound, residual) in `direct`, and the certified iteration where a bound misses the
/// tolerance (its result written into `u`); also the samples so redone, whose gradients a
/// caller that formed them from the direct solutions must form again.
#[allow(clippy::too_many_arguments)]
pub(crate) fn finish_certified_adjoint<T: Elem>(
    w: &[T],
    j: &[T],
    g: &[T],
    r: &[T],
    (bs, n): (usize, usize),
    cert: &Contraction,
    cfg: &SolverConfig,
    u: &mut [T],
    direct: &[(f64, f64)],
) -> Result<(SolveStats, Vec<usize>)> {
    let mut stats = SolveStats::start(bs, true);
    stats.status = vec![SampleStatus::Converged; bs];
    // No iteration, so no a-priori iteration bound to meet: 0 steps of at most 0.
    stats.apriori_steps = vec![0.0; bs];
    for (s, &(bound, residual)) in direct.iter().enumerate() {
        stats.residual[s] = residual;
        stats.error_bound[s] = bound;
    }
    crate::solver::verify::apply_bounds(direct.iter().map(|d| d.0).collect(), cfg.tol, &mut stats);
    let redo: Vec<usize> = (0..bs)
        .filter(|&s| stats.status[s] != SampleStatus::Converged)
        .collect();
    if !redo.is_empty() {
        let rows = |v: &[T], k: usize| -> Vec<f64> {
            redo.iter()
                .flat_map(|&s| v[s * k..(s + 1) * k].iter().map(|x| x.to_f64()))
                .collect()
        };
        let (ws, js, gs, rs) = (rows(w, n * n), rows(j, n), rows(g, n), rows(r, n * n));
        // From the direct solution where it is finite, else from g.
        let mut start = gs.clone();
        for (k, &s) in redo.iter().enumerate() {
            let d = &u[s * n..(s + 1) * n];
            if d.iter().all(|v| v.to_f64().is_finite()) {
                for (o, v) in start[k * n..(k + 1) * n].iter_mut().zip(d) {
                    *o = v.to_f64();
                }
            }
        }
        let sub_cert = cert.select(&Tensor::from_vec(
            redo.iter().map(|&s| s as u32).collect::<Vec<_>>(),
            redo.len(),
            cert.metric.device(),
        )?)?;
        let samples = adjoint_samples(
            &ws,
            &js,
            &gs,
            &rs,
            &start,
            (redo.len(), n),
            (&sub_cert.step, &sub_cert.factor),
            cfg.tol,
            cfg.max_iter,
        )?;
        let (iterated, mut sub) = collect(samples);
        // The bound is proven for u rounded to T, as the gradient uses it.
        let used: Vec<T> = iterated.iter().map(|&v| T::from_f64(v)).collect();
        let used64: Vec<f64> = used.iter().map(|v| v.to_f64()).collect();
        crate::solver::verify::prove_adjoint_bounds(
            &ws,
            &js,
            &gs,
            &rs,
            &used64,
            (redo.len(), n),
            &sub_cert,
            cfg.tol,
            &mut sub,
        );
        for (k, &s) in redo.iter().enumerate() {
            u[s * n..(s + 1) * n].copy_from_slice(&used[k * n..(k + 1) * n]);
            stats.steps[s] = sub.steps[k];
            stats.residual[s] = sub.residual[k];
            stats.status[s] = sub.status[k];
            stats.error_bound[s] = sub.error_bound[k];
            stats.apriori_steps[s] = sub.apriori_steps[k];
            stats.fell_back[s] = true;
        }
    }
    if stats.status.contains(&SampleStatus::Diverged) {
        return Err(Error::NonFinite {
            what: "certified adjoint",
        });
    }
    Ok((stats, redo))
}
