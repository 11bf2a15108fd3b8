//! The certified solve's reported error bound, proven for the iterate the code really
//! computed (f32 or f64), whatever arithmetic the iteration ran in.
//!
//! # Theorem
//!
//! Let T(x) = (1 - a) x + a Psi(W x + b) contract with factor gamma in ||.||_P, P = r^T r,
//! for the stored W, b, r (exact real arithmetic on their values), and x* its fixed point.
//! For any vector x, ||x - x*||_P <= ||x - T x||_P + ||T x - T x*||_P, so
//!
//! ```text
//! ||x - x*||_P <= ||T(x) - x||_P / (1 - gamma).
//! ```
//!
//! The iteration's own a-posteriori bound gamma / (1 - gamma) ||x_k - x_{k-1}|| assumes
//! x_k = T(x_{k-1}) exactly, which an f32 loop does not compute (at a rounding fixed point
//! it reports 0). So after the loop, T(x) - x is evaluated at the returned x in f64 with a
//! bound on every rounding: z = W x + b with |z - fl(z)| <= gamma_{n+1} (|W| |x| + |b|)
//! (Higham 2002, eq. (3.5)); Psi is 1-Lipschitz, so the same bound holds after it, plus the
//! activation's own evaluation error (0 for relu; 4u |y| for the others, libm's functions
//! are within a few ulps); then d = a (y - x) and ||r d||_2 with the same dot-product bound.
//! The reported relative bound is that upper bound over (1 - gamma) times a lower bound of
//! ||x||_P, so it holds for the iterate returned, rounding included. A sample whose proven
//! bound is above the tolerance is not reported as converged.
//!
//! # The adjoint and the graph
//!
//! The certified adjoint iterates T'(u) = (1 - a) u + a (g + W^T J u), which contracts with
//! the same gamma in the dual norm ||u||_{P^-1} = ||r^-T u||_2 (its matrix is the transpose
//! of the forward Jacobian's), so the same theorem holds with that norm. T'(u) - u is
//! evaluated in f64 with the dot-product bound; ||r^-T v|| is bounded through y = r^-T v
//! computed in f64 and the residual e = r^T y - v (itself evaluated with its bound):
//! ||r^-T v|| <= ||y|| + ||e|| / sigma_min(r) and >= ||y|| - ||e|| / sigma_min(r), with
//! sigma_min(r)^2 = lambda_min(r^T r) bounded below by the rule of
//! [`crate::certificates::definite`]; or, for an upper-triangular r (the discrete-time
//! metric's Cholesky factor), from X = r^-T computed by substitution: with E = I - r^T X and
//! ||E||_2 <= ||E||_F <= e < 1, r^-T = X (I - E)^-1, so ||r^-T||_2 <= ||X||_F / (1 - e) and
//! sigma_min(r) >= (1 - e) / ||X||_F, where each E_ij is evaluated in f64 with the
//! dot-product bound, its sum of magnitudes sum_k |r_ki| |X_kj| bounded by Cauchy-Schwarz
//! through the column norms (looser than the eigenvalue rule by up to sqrt(n), which only
//! scales the rounding terms of the dual norm). For the graph equilibrium H = Psi(A H W^T + F) the map
//! is evaluated node by node, as z_i = f_i + W s_i with s_i = sum_j A_ij h_j: the computed
//! s_i is within gamma_{deg_i} sigma_i of s_i, sigma_i = sum_j |A_ij| |h_j|, and the computed
//! z_i within gamma_{m+1} (|f_i| + |W| |s_i|) of f_i + W s_i for the computed s_i, so
//! |fl(z_i) - z_i| <= gamma_{m + deg_i + 1} (|f_i| + |W| sigma_i) (gamma_a + gamma_b +
//! gamma_a gamma_b <= gamma_{a+b}, Higham's Lemma 3.3), the nonnegative sums evaluated with
//! their own roundings bounded; then the norm ||H r^T||_F row by row, each row's rounding
//! terms bounded through Cauchy-Schwarz (sum_j |r_kj| |x_j| <= ||r_k|| ||x||, so one product
//! r x a row: `metric_bounds_cs`). The graph adjoint
//! U = G + A^T (J . U) W likewise, in ||U r^-1||_F.

use candle_core::{DType, Tensor};

use crate::activation::Activation;
use crate::certificates::enclosure::{gamma, inflate, sub_down, Enclosure, UNIT_ROUNDOFF};
use crate::error::Result;
use crate::solver::{Contraction, Equilibrium, SampleStatus, SolveStats};

mod dual;
mod graph;

use dual::DualMetric;
pub(crate) use graph::{graph_adjoint_bound, graph_bound};

/// Replaces each sample's error bound by the proven one at the returned `x` (module docs),
/// and a `Converged` status by `MaxIter` where that bound is above `tol`.
pub(crate) fn prove_bounds(
    problem: &Equilibrium,
    cert: &Contraction,
    tol: f64,
    x: &Tensor,
    stats: &mut SolveStats,
) -> Result<()> {
    // On the host in the model's own f32 (every f32 is an f64: each sample is widened, and
    // its W and r transposed, in one pass), else in f64.
    let dtype = if problem.w.dtype() == DType::F32 {
        DType::F32
    } else {
        DType::F64
    };
    let host = |t: &Tensor| -> Result<Tensor> {
        Ok(t.detach()
            .to_device(&candle_core::Device::Cpu)?
            .to_dtype(dtype)?)
    };
    let ts = [
        host(&problem.w)?,
        host(&problem.b)?,
        host(&cert.metric)?,
        host(x)?,
    ];
    let refs: Vec<&Tensor> = ts.iter().collect();
    let bounds = if dtype == DType::F32 {
        crate::cpu::with_slices::<f32, _>(&refs, |s| bounds_of(s, problem, cert))?
    } else {
        crate::cpu::with_slices::<f64, _>(&refs, |s| bounds_of(s, problem, cert))?
    };
    apply_bounds(bounds, tol, stats);
    Ok(())
}

/// The proven bound of every sample of [`prove_bounds`] from host slices W, b, r, x.
fn bounds_of<T: crate::cpu::Elem>(
    s: &[&[T]],
    problem: &Equilibrium,
    cert: &Contraction,
) -> Vec<f64> {
    use rayon::prelude::*;
    let (bs, n) = (problem.batch(), problem.dim());
    let (w, b, r, x) = (s[0], s[1], s[2], s[3]);
    (0..bs)
        .into_par_iter()
        .map_init(
            || {
                (
                    vec![0.0f64; n * n],
                    vec![0.0f64; n * n],
                    vec![0.0f64; 2 * n],
                    vec![0.0f64; 9 * n],
                )
            },
            |(wt, rt, bx, scratch), s| {
                let (nn, one) = (s * n * n..(s + 1) * n * n, s * n..(s + 1) * n);
                let mut bound = f64::NAN;
                sample_proof(
                    &w[nn.clone()],
                    &b[one.clone()],
                    &r[nn],
                    &x[one],
                    problem.activation,
                    cert.step[s],
                    cert.factor[s],
                    wt,
                    rt,
                    bx,
                    scratch,
                    &mut bound,
                );
                bound
            },
        )
        .collect()
}

crate::cpu::multiversion! {
    /// One sample of [`bounds_of`], compiled for AVX2 where the CPU has it (the transposes,
    /// widened to f64, and [`sample_bound`] inlined): its bound into `out`.
    fn sample_proof<T>(
        w: &[T],
        b: &[T],
        r: &[T],
        x: &[T],
        act: Activation,
        a: f64,
        factor: f64,
        wt: &mut [f64],
        rt: &mut [f64],
        bx: &mut [f64],
        scratch: &mut [f64],
        out: &mut f64,
    ) {
        let n = x.len();
        // W^T and r^T in f64, b and x widened.
        widened_transposes(w, r, wt, rt, n);
        let (bv, xv) = bx.split_at_mut(n);
        for i in 0..n {
            bv[i] = b[i].to_f64();
            xv[i] = x[i].to_f64();
        }
        *out = sample_bound(wt, bv, rt, xv, act, a, factor, scratch);
    }
}

/// Writes proven bounds into `stats`: each bound replaces the reported one, and a
/// `Converged` status above `tol` becomes `MaxIter` (diverged samples keep theirs).
pub(crate) fn apply_bounds(bounds: Vec<f64>, tol: f64, stats: &mut SolveStats) {
    for (s, e) in bounds.into_iter().enumerate() {
        if stats.status[s] == SampleStatus::Diverged {
            continue;
        }
        stats.error_bound[s] = e;
        if stats.status[s] == SampleStatus::Converged && !(e <= tol) {
            stats.status[s] = SampleStatus::MaxIter;
        }
    }
}

/// Psi in f64 and a bound on its own evaluation error.
fn psi(act: Activation, z: f64) -> (f64, f64) {
    let y = match act {
        Activation::Relu => z.max(0.0),
        Activation::LeakyRelu { slope } => {
            if z > 0.0 {
                z
            } else {
                slope * z
            }
        }
        Activation::Tanh => z.tanh(),
        Activation::Sigmoid => 1.0 / (1.0 + (-z).exp()),
        Activation::Identity => z,
    };
    let err = match act {
        Activation::Relu | Activation::Identity => 0.0,
        Activation::LeakyRelu { .. } => UNIT_ROUNDOFF * y.abs(),
        // libm's tanh and exp are within a few ulps; the sigmoid's division and sum add two.
        Activation::Tanh | Activation::Sigmoid => 8.0 * UNIT_ROUNDOFF * y.abs() + f64::MIN_POSITIVE,
    };
    (y, err)
}

/// Psi(z) for z known within ez: the value and a bound on |Psi(z_exact) - y| (Psi is
/// 1-Lipschitz; a relu proven negative is exactly 0).
#[inline(always)]
fn activate(act: Activation, z: f64, ez: f64) -> (f64, f64) {
    if act == Activation::Relu && z + ez < 0.0 {
        (0.0, 0.0)
    } else {
        let (y, e) = psi(act, z);
        (y, ez + e)
    }
}

/// d = a (y - x) for y known within ey: (d, a bound on |d_exact - d|).
#[inline(always)]
fn damped_difference(y: f64, ey: f64, x: f64, a: f64) -> (f64, f64) {
    let t = y - x;
    let d = a * t;
    let e = if ey == 0.0 && t == 0.0 {
        0.0 // y and x agree exactly: T(x)_i = x_i
    } else {
        inflate(
            a * ey + a * UNIT_ROUNDOFF * t.abs() + UNIT_ROUNDOFF * d.abs(),
            6,
        )
    };
    (d, e)
}

/// Proven bounds of ||r v||_2 for one vector, from rt = r^T (row-major n x n): an upper bound
/// for every v_exact with |v_exact - v| <= ev (empty: v exact), and a lower bound for v
/// itself; `scratch` holds 4 n values.
#[inline(always)]
fn metric_bounds_t(rt: &[f64], v: &[f64], ev: &[f64], scratch: &mut [f64]) -> (f64, f64) {
    let n = v.len();
    let gn = gamma(n);
    let (y, rest) = scratch.split_at_mut(n);
    let (mag, rest) = rest.split_at_mut(n);
    let (prop, av) = rest.split_at_mut(n);
    y.fill(0.0);
    mag.fill(0.0);
    prop.fill(0.0);
    for (a, x) in av.iter_mut().zip(v) {
        *a = x.abs();
    }
    // y_k = sum_j r_kj v_j in j order for each k, |r_kj v_j| = |r_kj| |v_j| exactly.
    products_t(rt, v, av, y, mag, n);
    if ev.iter().any(|&e| e != 0.0) {
        // |r| ev, in the same loop form (prop stays 0 for an exact v).
        abs_products_t(rt, ev, prop, n);
    }
    let (mut sq, mut sq_err, mut lo_err) = (0.0f64, 0.0f64, 0.0f64);
    for k in 0..n {
        let e_up = inflate(gn * mag[k] + prop[k], 3 * n + 3);
        let e_lo = inflate(gn * mag[k], 2 * n + 2);
        sq += y[k] * y[k];
        sq_err += e_up * e_up;
        lo_err += e_lo * e_lo;
    }
    norm_pair(sq, sq_err, lo_err, n)
}

/// [`metric_bounds_t`] with the rounding terms bounded by Cauchy-Schwarz, from rt = r^T and
/// `r_frob` >= ||r||_F: with e_k = gamma_n sum_j |r_kj| |v_j| + sum_j |r_kj| ev_j (the bound
/// on the k-th entry's error, as in [`metric_bounds_t`]), sum_j |r_kj| x_j <= ||r_k||_2 ||x||_2
/// gives ||e||_2 <= ||r||_F (gamma_n ||v||_2 + ||ev||_2). One product r v instead of three;
/// the bounds are looser only in the rounding terms (by at most sqrt(n)). `ev` empty: exact v.
/// `y` holds n values.
fn metric_bounds_cs(rt: &[f64], r_frob: f64, v: &[f64], ev: &[f64], y: &mut [f64]) -> (f64, f64) {
    let n = v.len();
    let gn = gamma(n);
    let y = &mut y[..n];
    y.fill(0.0);
    products_t(rt, v, v, y, &mut [], n);
    let sq: f64 = y.iter().map(|x| x * x).sum();
    let vn = norm_upper(v);
    let en = if ev.is_empty() { 0.0 } else { norm_upper(ev) };
    let lo_err = inflate(r_frob * gn * vn, 2);
    let up_err = inflate(r_frob * (gn * vn + en), 3);
    norm_pair(sq, up_err * up_err, lo_err * lo_err, n)
}

/// An upper bound of ||x||_2 (the sum of squares and the square root rounded up).
fn norm_upper(x: &[f64]) -> f64 {
    let sq: f64 = x.iter().map(|v| v * v).sum();
    inflate(inflate(sq, 2 * x.len()).sqrt(), 1)
}

/// A row-major n x n matrix transposed.
fn transpose(r: &[f64], n: usize) -> Vec<f64> {
    let mut t = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            t[j * n + i] = r[i * n + j];
        }
    }
    t
}

crate::cpu::multiversion! {
    /// out_k += sum_j |m_kj| x_j in j order, from mt = m^T (n x n, lanes along k).
    fn abs_products_t<T>(mt: &[T], x: &[T], out: &mut [T], n: usize) {
        crate::cpu::with_fixed_width!(n, {
            let out = &mut out[..n];
            for (row, &xj) in mt.chunks_exact(n).zip(&x[..n]) {
                for (o, &v) in out.iter_mut().zip(&row[..n]) {
                    let abs = if v < T::ZERO { T::ZERO - v } else { v };
                    *o += abs * xj;
                }
            }
        });
    }
}

crate::cpu::multiversion! {
    /// out_k += sum_j m_kj x_j and (when `out_mag` is not empty) out_mag_k += sum_j |m_kj|
    /// xmag_j, each sum in j order, from mt = m^T (n x n, lanes along k).
    fn products_t<T>(
        mt: &[T],
        x: &[T],
        xmag: &[T],
        out: &mut [T],
        out_mag: &mut [T],
        n: usize,
    ) {
        crate::cpu::with_fixed_width!(n, {
            let out = &mut out[..n];
            if out_mag.is_empty() {
                for (row, &xj) in mt.chunks_exact(n).zip(&x[..n]) {
                    for (o, &v) in out.iter_mut().zip(&row[..n]) {
                        *o += v * xj;
                    }
                }
            } else {
                let out_mag = &mut out_mag[..n];
                for ((row, &xj), &mj) in mt.chunks_exact(n).zip(&x[..n]).zip(&xmag[..n]) {
                    for ((o, om), &v) in out.iter_mut().zip(out_mag.iter_mut()).zip(&row[..n]) {
                        *o += v * xj;
                        let abs = if v < T::ZERO { T::ZERO - v } else { v };
                        *om += abs * mj;
                    }
                }
            }
        });
    }
}

/// From the squared norm of the computed vector and the squared norms of its error bounds:
/// (upper bound with `sq_up_err`, lower bound with `sq_lo_err`).
#[inline(always)]
fn norm_pair(sq: f64, sq_up_err: f64, sq_lo_err: f64, n: usize) -> (f64, f64) {
    let upper = if sq == 0.0 && sq_up_err == 0.0 {
        0.0
    } else {
        inflate(
            inflate(sq, 2 * n).sqrt() + inflate(sq_up_err, 2 * n).sqrt(),
            4,
        )
    };
    let lower = sub_down(
        (sq * (1.0 - 2.0 * (n as f64 + 2.0) * UNIT_ROUNDOFF))
            .max(0.0)
            .sqrt()
            * (1.0 - 2.0 * UNIT_ROUNDOFF),
        inflate(inflate(sq_lo_err, 2 * n).sqrt(), 1),
    );
    (upper, lower)
}

/// The relative bound num / ((1 - factor) size) rounded up: infinite when size > 0 or
/// factor < 1 cannot be proven, 0 when the step is proven 0.
#[inline(always)]
fn relative_bound(num_upper: f64, size_lower: f64, factor: f64) -> f64 {
    if !(num_upper.is_finite() && size_lower.is_finite()) {
        return f64::NAN;
    }
    if num_upper == 0.0 {
        return 0.0;
    }
    let one_minus = sub_down(1.0, factor);
    if !(size_lower > 0.0 && one_minus > 0.0) {
        return f64::INFINITY;
    }
    inflate(num_upper / one_minus / size_lower, 3)
}

/// Proven bounds of sqrt(sum of k squares) from the sum of the k upper bounds' squares and
/// the sum of the k lower bounds' squares (in any order: the rounding terms count k terms).
fn combine_squares(up: f64, lo: f64, k: usize) -> (f64, f64) {
    (
        inflate(inflate(up, 2 * k + 2).sqrt(), 1),
        (lo * (1.0 - 2.0 * (k as f64 + 2.0) * UNIT_ROUNDOFF))
            .max(0.0)
            .sqrt()
            * (1.0 - 2.0 * UNIT_ROUNDOFF),
    )
}

/// The proven bound on ||x - x*||_P / ||x||_P for one sample (module docs), from W^T and
/// r^T (row-major); infinite when ||x||_P > 0 cannot be proven but T(x) != x, NaN for
/// non-finite inputs. `scratch` holds 9 n values.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn sample_bound(
    wt: &[f64],
    b: &[f64],
    rt: &[f64],
    x: &[f64],
    act: Activation,
    a: f64,
    factor: f64,
    scratch: &mut [f64],
) -> f64 {
    let n = x.len();
    let g = gamma(n + 1);
    let (z, rest) = scratch.split_at_mut(n);
    let (mag, rest) = rest.split_at_mut(n);
    let (ax, rest) = rest.split_at_mut(n);
    let (d, rest) = rest.split_at_mut(n);
    let (ed, rest) = rest.split_at_mut(n);
    let metric = &mut rest[..4 * n];
    // z = b + W x and mag = |b| + |W| |x| (|W_ij x_j| = |W_ij| |x_j| exactly), summed in j
    // order along lanes over i (`products_t`): the bound gamma_{n+1} mag holds for any order.
    z.copy_from_slice(b);
    for (m, v) in mag.iter_mut().zip(b) {
        *m = v.abs();
    }
    for (a, v) in ax.iter_mut().zip(x) {
        *a = v.abs();
    }
    products_t(wt, x, ax, z, mag, n);
    for i in 0..n {
        let (y, ey) = activate(act, z[i], inflate(g * mag[i], 2 * n + 2));
        (d[i], ed[i]) = damped_difference(y, ey, x[i], a);
    }
    if !(d.iter().chain(ed.iter()).chain(x).all(|v| v.is_finite())) {
        return f64::NAN;
    }
    let (num, _) = metric_bounds_t(rt, d, ed, metric);
    let (_, size) = metric_bounds_t(rt, x, &[], metric);
    relative_bound(num, size, factor)
}

/// The proven bound on ||u - u*||_{P^-1} / ||u||_{P^-1} for one sample of the certified
/// adjoint u = g + W^T J u (module docs): with the O(n^2) comparison bound on sigma_min(r)
/// first ([`DualMetric::comparison`]), and where that bound misses `tol`, with the O(n^3)
/// one ([`DualMetric::new`]); the smaller of the two (both are proven).
#[allow(clippy::too_many_arguments)]
pub(crate) fn adjoint_sample_bound(
    w: &[f64],
    j: &[f64],
    g: &[f64],
    r: &[f64],
    u: &[f64],
    a: f64,
    factor: f64,
    tol: f64,
) -> f64 {
    let mut bound = f64::NAN;
    adjoint_bound_sample(w, j, g, r, u, a, factor, tol, &mut bound);
    bound
}

crate::cpu::multiversion! {
    /// [`adjoint_sample_bound`] compiled for AVX2 where the CPU has it, its O(n^2) dual norms
    /// and comparison bound inlined (`T` is f64, the bound's type; a labeled block stands for
    /// the early returns, and no closure: a closure would be compiled for the baseline CPU).
    fn adjoint_bound_sample<T>(
        w: &[f64],
        j: &[f64],
        g: &[f64],
        r: &[f64],
        u: &[f64],
        a: f64,
        factor: f64,
        tol: f64,
        out: &mut T,
    ) {
        let bound = 'proof: {
            let n = u.len();
            if g.iter().chain(u).all(|v| *v == 0.0) {
                // g = 0: the unique solution is u* = 0, which the iteration returns exactly.
                break 'proof 0.0;
            }
            let gm = gamma(n + 2);
            // f = g + W^T (J u) and mag = |g| + |W|^T |J u| (|W_ki (J_k u_k)| = |W_ki|
            // |J_k u_k| exactly; J_k u_k is one more rounding, hence gamma_{n+2}), summed in
            // k order along lanes over i (`products_t` with m = W^T, i.e. W's own rows).
            let ju: Vec<f64> = j.iter().zip(u).map(|(a, b)| a * b).collect();
            let aju: Vec<f64> = ju.iter().map(|v| v.abs()).collect();
            let (mut f, mut mag) = (g.to_vec(), g.iter().map(|v| v.abs()).collect::<Vec<_>>());
            products_t(w, &ju, &aju, &mut f, &mut mag, n);
            let (mut d, mut ed) = (vec![0.0; n], vec![0.0; n]);
            for i in 0..n {
                (d[i], ed[i]) = damped_difference(f[i], inflate(gm * mag[i], 2 * n + 2), u[i], a);
            }
            if !(d.iter().chain(&ed).chain(u).all(|v| v.is_finite())) {
                break 'proof f64::NAN;
            }
            let quick = match DualMetric::comparison(r, n) {
                Some(m) => dual_relative_bound(&m, &d, &ed, u, factor),
                None => f64::NAN,
            };
            if quick <= tol {
                break 'proof quick;
            }
            match DualMetric::new(r, n) {
                Some(m) => {
                    let full = dual_relative_bound(&m, &d, &ed, u, factor);
                    if full.is_nan() || quick < full {
                        quick
                    } else {
                        full
                    }
                }
                None if quick.is_nan() => f64::INFINITY,
                None => quick,
            }
        };
        *out = T::from_f64(bound);
    }
}

/// The relative bound ||d||_{P^-1} / ((1 - factor) ||u||_{P^-1}) in the dual metric `dual`,
/// d known within ed.
#[inline(always)]
fn dual_relative_bound(dual: &DualMetric, d: &[f64], ed: &[f64], u: &[f64], factor: f64) -> f64 {
    let (num, _) = dual.bounds(d, ed);
    let (_, size) = dual.bounds(u, &vec![0.0; u.len()]);
    relative_bound(num, size, factor)
}

/// Proven bounds of the certified adjoint's samples (module docs), written into `stats`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn prove_adjoint_bounds(
    w: &[f64],
    j: &[f64],
    g: &[f64],
    r: &[f64],
    u: &[f64],
    (bs, n): (usize, usize),
    cert: &Contraction,
    tol: f64,
    stats: &mut SolveStats,
) {
    use rayon::prelude::*;
    let bounds: Vec<f64> = (0..bs)
        .into_par_iter()
        .map(|s| {
            adjoint_sample_bound(
                &w[s * n * n..(s + 1) * n * n],
                &j[s * n..(s + 1) * n],
                &g[s * n..(s + 1) * n],
                &r[s * n * n..(s + 1) * n * n],
                &u[s * n..(s + 1) * n],
                cert.step[s],
                cert.factor[s],
                tol,
            )
        })
        .collect();
    apply_bounds(bounds, tol, stats);
}

/// W^T and r^T in f64 (n a constant for the common sizes, the slices cut to n x n: unrolled
/// without bounds checks). Strided, so not inlined into the vector twins (see
/// `cpu::small::transpose`).
#[inline(never)]
fn widened_transposes<T: crate::cpu::Elem>(
    w: &[T],
    r: &[T],
    wt: &mut [f64],
    rt: &mut [f64],
    n: usize,
) {
    crate::cpu::with_fixed_width!(n, {
        let (w, r) = (&w[..n * n], &r[..n * n]);
        let (wt, rt) = (&mut wt[..n * n], &mut rt[..n * n]);
        for i in 0..n {
            let (wr, rr) = (&w[i * n..][..n], &r[i * n..][..n]);
            for j in 0..n {
                wt[j * n + i] = wr[j].to_f64();
                rt[j * n + i] = rr[j].to_f64();
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_cauchy_schwarz_metric_bounds_enclose_the_norm() {
        // ||r v|| against the bounds: enclosed, the lower bound within 1e-12 of it, the upper
        // within ||r||_F ||ev|| (what the error of v may add) plus rounding; and a vector
        // 1e-6 longer than v escapes the upper bound computed for v exactly (the case that
        // must fail).
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let norm = |r: &[f64], v: &[f64], n: usize| {
            (0..n)
                .map(|k| (0..n).map(|j| r[k * n + j] * v[j]).sum::<f64>().powi(2))
                .sum::<f64>()
                .sqrt()
        };
        for n in [1, 5, 32] {
            let r: Vec<f64> = (0..n * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let v: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let ev: Vec<f64> = (0..n).map(|_| 1e-3 * rng.random::<f64>()).collect();
            let (rt, rf) = (transpose(&r, n), norm_upper(&r));
            let mut y = vec![0.0; n];
            let (up, _) = metric_bounds_cs(&rt, rf, &v, &ev, &mut y);
            let (up0, lo) = metric_bounds_cs(&rt, rf, &v, &[], &mut y);
            let exact = norm(&r, &v, n);
            assert!(lo <= exact && exact <= up0 && up0 <= up, "n = {n}");
            assert!(exact - lo <= 1e-12 * exact, "n = {n}: {lo} against {exact}");
            assert!(
                up0 - exact <= 1e-12 * exact,
                "n = {n}: {up0} against {exact}"
            );
            assert!(up <= exact + rf * norm_upper(&ev) * (1.0 + 1e-9), "n = {n}");
            let longer: Vec<f64> = v.iter().map(|x| x * (1.0 + 1e-6)).collect();
            assert!(norm(&r, &longer, n) > up0, "n = {n}");
        }
    }
}
