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
//! dot-product bound (looser than the eigenvalue rule by up to sqrt(n), which only scales the
//! rounding terms of the dual norm). For the graph equilibrium H = Psi(A H W^T + F) the map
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
use faer::linalg::solvers::Solve;

use crate::activation::Activation;
use crate::certificates::enclosure::{gamma, inflate, sub_down, Enclosure, UNIT_ROUNDOFF};
use crate::error::Result;
use crate::solver::{Contraction, Equilibrium, SampleStatus, SolveStats};

/// Replaces each sample's error bound by the proven one at the returned `x` (module docs),
/// and a `Converged` status by `MaxIter` where that bound is above `tol`.
pub(crate) fn prove_bounds(
    problem: &Equilibrium,
    cert: &Contraction,
    tol: f64,
    x: &Tensor,
    stats: &mut SolveStats,
) -> Result<()> {
    let (bs, n) = (problem.batch(), problem.dim());
    let host = |t: &Tensor| -> Result<Vec<f64>> {
        Ok(t.detach().to_dtype(DType::F64)?.flatten_all()?.to_vec1()?)
    };
    let (w, b, r, xs) = (
        host(&problem.w)?,
        host(&problem.b)?,
        host(&cert.metric)?,
        host(x)?,
    );
    use rayon::prelude::*;
    let bounds: Vec<f64> = (0..bs)
        .into_par_iter()
        .map(|s| {
            sample_bound(
                &w[s * n * n..(s + 1) * n * n],
                &b[s * n..(s + 1) * n],
                &r[s * n * n..(s + 1) * n * n],
                &xs[s * n..(s + 1) * n],
                problem.activation,
                cert.step[s],
                cert.factor[s],
            )
        })
        .collect();
    apply_bounds(bounds, tol, stats);
    Ok(())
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
fn activate(act: Activation, z: f64, ez: f64) -> (f64, f64) {
    if act == Activation::Relu && z + ez < 0.0 {
        (0.0, 0.0)
    } else {
        let (y, e) = psi(act, z);
        (y, ez + e)
    }
}

/// d = a (y - x) for y known within ey: (d, a bound on |d_exact - d|).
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

/// Proven bounds of ||r v||_2 for one vector (r row-major n x n): an upper bound for every
/// v_exact with |v_exact - v| <= ev, and a lower bound for v itself.
fn metric_bounds(r: &[f64], v: &[f64], ev: &[f64]) -> (f64, f64) {
    let n = v.len();
    metric_bounds_t(&transpose(r, n), v, ev, &mut vec![0.0; 4 * n])
}

/// [`metric_bounds`] from rt = r^T; `scratch` holds 4 n values.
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

/// [`metric_bounds`] with the rounding terms bounded by Cauchy-Schwarz, from rt = r^T and
/// `r_frob` >= ||r||_F: with e_k = gamma_n sum_j |r_kj| |v_j| + sum_j |r_kj| ev_j (the bound
/// on the k-th entry's error, as in [`metric_bounds`]), sum_j |r_kj| x_j <= ||r_k||_2 ||x||_2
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

/// The dual norm ||r^-T v||_2 with proven bounds (module docs), from `inv` = r^-T computed
/// in f64 (any accuracy: the residual accounts for it) and a proven lower bound on
/// sigma_min(r).
struct DualMetric<'a> {
    r: &'a [f64],
    /// r^-1 (the transpose of r^-T), for the products along rows.
    inv_t: Vec<f64>,
    sigma_min: f64,
}

impl<'a> DualMetric<'a> {
    /// None when r's smallest singular value cannot be proven positive.
    fn new(r: &'a [f64], n: usize) -> Option<Self> {
        use crate::certificates::definite::{lower_bound_with_shifts, positive_definite};
        let rm = faer::MatRef::from_row_major_slice(r, n, n);
        let inv = inverse_transpose(r, n);
        if !inv.iter().all(|v| v.is_finite()) {
            return None;
        }
        let inv_t = transpose(&inv, n);
        if let Some(sigma_min) = triangular_sigma_min(r, &inv, n) {
            return Some(DualMetric {
                r,
                inv_t,
                sigma_min,
            });
        }
        // lambda_min(r^T r) = 1 / ||r^-T||_2^2, estimated from the inverse by a few power
        // steps; the proof below is at shifts under the estimate (the eigenvalue solver's
        // full search only when none of them proves a bound).
        let gram = Enclosure::gram(rm);
        let est = 1.0 / inverse_norm_squared(&inv, n);
        let lower = lower_bound_with_shifts(&gram, &[0.5 * est, 0.1 * est, 0.01 * est])
            .or_else(|| positive_definite(&gram).ok().map(|d| d.lower))?;
        if !(lower > 0.0) {
            return None;
        }
        // sqrt of a lower bound, rounded down.
        Some(DualMetric {
            r,
            inv_t,
            sigma_min: lower.sqrt() * (1.0 - 4.0 * UNIT_ROUNDOFF),
        })
    }

    /// (upper bound of ||r^-T v_exact|| for |v_exact - v| <= ev, lower bound of ||r^-T v||).
    fn bounds(&self, v: &[f64], ev: &[f64]) -> (f64, f64) {
        let n = v.len();
        // y = r^-T v (each y_i summed in j order) and e = r^T y - v: e_k = sum_j r_jk y_j -
        // v_k, with |fl(e_k) - e_k| <= gamma_{n+1} (|v_k| + sum_j |r_jk y_j|), |r_jk y_j| =
        // |r_jk| |y_j| exactly; lanes along i and k (`products_t`).
        let mut y = vec![0.0; n];
        products_t(&self.inv_t, v, v, &mut y, &mut [], n);
        let ay: Vec<f64> = y.iter().map(|x| x.abs()).collect();
        let mut e: Vec<f64> = v.iter().map(|x| -x).collect();
        let mut mag: Vec<f64> = v.iter().map(|x| x.abs()).collect();
        products_t(self.r, &y, &ay, &mut e, &mut mag, n);
        let g = gamma(n + 1);
        let (mut res, mut res_err, mut ysq) = (0.0f64, 0.0f64, 0.0f64);
        for k in 0..n {
            let ee = inflate(g * mag[k], 2 * n + 2);
            res += e[k] * e[k];
            res_err += ee * ee;
            ysq += y[k] * y[k];
        }
        let evsq: f64 = ev.iter().map(|e| e * e).sum();
        let (res_up, _) = norm_pair(res, res_err, 0.0, n);
        let (y_up, y_lo) = norm_pair(ysq, 0.0, 0.0, n);
        let off = inflate(res_up / self.sigma_min, 2);
        let prop = inflate(inflate(evsq, 2 * n).sqrt() / self.sigma_min, 3);
        (inflate(y_up + off + prop, 3), sub_down(y_lo, off))
    }
}

/// r^-T computed in f64, row-major (any accuracy: [`DualMetric`]'s residual accounts for
/// it): by substitution when r is upper triangular (the Cholesky factor of the
/// discrete-time metric), else by an LU factorization.
fn inverse_transpose(r: &[f64], n: usize) -> Vec<f64> {
    let upper = (0..n).all(|i| (0..i).all(|j| r[i * n + j] == 0.0));
    if !upper {
        let rm = faer::MatRef::from_row_major_slice(r, n, n);
        let inv = rm
            .transpose()
            .partial_piv_lu()
            .solve(faer::Mat::<f64>::identity(n, n));
        return (0..n * n).map(|k| inv[(k / n, k % n)]).collect();
    }
    // r^T X = I with r^T lower triangular ((r^T)_ik = r_ki): X lower triangular, row by row.
    let mut x = vec![0.0f64; n * n];
    for i in 0..n {
        let d = r[i * n + i];
        for j in 0..=i {
            let mut v = if i == j { 1.0 } else { 0.0 };
            for k in j..i {
                v -= r[k * n + i] * x[k * n + j];
            }
            x[i * n + j] = v / d;
        }
    }
    x
}

/// For an upper-triangular r and X ~ r^-T (lower triangular, row-major): a proven lower
/// bound (1 - e) / ||X||_F on sigma_min(r) (module docs), or None when r is not upper
/// triangular or e < 1 cannot be proven.
fn triangular_sigma_min(r: &[f64], x: &[f64], n: usize) -> Option<f64> {
    if !(0..n).all(|i| (0..i).all(|j| r[i * n + j] == 0.0)) {
        return None;
    }
    // (r^T X)_ij = sum_k r_ki X_kj: with r upper and X lower triangular (as stored, exact
    // zeros) only the terms j <= k <= i are nonzero, and E is zero above the diagonal.
    let lower = (0..n).all(|i| (i + 1..n).all(|j| x[i * n + j] == 0.0));
    let g = gamma(n + 1);
    let (mut esq, mut xsq) = (0.0f64, 0.0f64);
    for i in 0..n {
        for j in 0..n {
            xsq += x[i * n + j] * x[i * n + j];
            let terms = if lower { j..(i + 1).max(j) } else { 0..n };
            let one = if i == j { 1.0 } else { 0.0 };
            let (mut e, mut mag) = (one, one);
            for k in terms {
                let t = r[k * n + i] * x[k * n + j];
                e -= t;
                mag += t.abs();
            }
            let bound = e.abs() + inflate(g * mag, 2 * n + 2);
            esq += bound * bound;
        }
    }
    let e_up = inflate(inflate(esq, 2 * n * n + 2).sqrt(), 2);
    let (x_up, _) = norm_pair(xsq, 0.0, 0.0, n * n);
    if !(e_up < 1.0 && x_up > 0.0 && x_up.is_finite()) {
        return None;
    }
    let lower = sub_down(1.0, e_up) / x_up * (1.0 - 4.0 * UNIT_ROUNDOFF);
    (lower > 0.0).then_some(lower)
}

/// An estimate of ||X||_2^2 for X n x n row-major: eight power steps on X^T X from the
/// all-ones vector (an estimate only: what uses it proves its own bound).
fn inverse_norm_squared(x: &[f64], n: usize) -> f64 {
    let mut v = vec![1.0 / (n as f64).sqrt(); n];
    let mut w = vec![0.0; n];
    let mut est = 0.0;
    for _ in 0..8 {
        for (i, wi) in w.iter_mut().enumerate() {
            *wi = (0..n).map(|j| x[i * n + j] * v[j]).sum();
        }
        for (j, vj) in v.iter_mut().enumerate() {
            *vj = (0..n).map(|i| x[i * n + j] * w[i]).sum();
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if !(norm > 0.0 && norm.is_finite()) {
            return f64::INFINITY;
        }
        est = norm;
        v.iter_mut().for_each(|a| *a /= norm);
    }
    est
}

/// The relative bound num / ((1 - factor) size) rounded up: infinite when size > 0 or
/// factor < 1 cannot be proven, 0 when the step is proven 0.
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

/// The proven bound on ||x - x*||_P / ||x||_P for one sample (module docs); infinite when
/// ||x||_P > 0 cannot be proven but T(x) != x, NaN for non-finite inputs.
pub(crate) fn sample_bound(
    w: &[f64],
    b: &[f64],
    r: &[f64],
    x: &[f64],
    act: Activation,
    a: f64,
    factor: f64,
) -> f64 {
    let n = x.len();
    let g = gamma(n + 1);
    let (mut d, mut ed) = (vec![0.0; n], vec![0.0; n]);
    for i in 0..n {
        let row = &w[i * n..(i + 1) * n];
        let (mut z, mut mag) = (b[i], b[i].abs());
        for j in 0..n {
            z += row[j] * x[j];
            mag += (row[j] * x[j]).abs();
        }
        let (y, ey) = activate(act, z, inflate(g * mag, 2 * n + 2));
        (d[i], ed[i]) = damped_difference(y, ey, x[i], a);
    }
    if !(d.iter().chain(&ed).chain(x).all(|v| v.is_finite())) {
        return f64::NAN;
    }
    let (num, _) = metric_bounds(r, &d, &ed);
    let (_, size) = metric_bounds(r, x, &vec![0.0; n]);
    relative_bound(num, size, factor)
}

/// The proven bound on ||u - u*||_{P^-1} / ||u||_{P^-1} for one sample of the certified
/// adjoint u = g + W^T J u (module docs).
#[allow(clippy::too_many_arguments)]
pub(crate) fn adjoint_sample_bound(
    w: &[f64],
    j: &[f64],
    g: &[f64],
    r: &[f64],
    u: &[f64],
    a: f64,
    factor: f64,
) -> f64 {
    let n = u.len();
    if g.iter().chain(u).all(|v| *v == 0.0) {
        // g = 0: the unique solution is u* = 0, which the iteration returns exactly.
        return 0.0;
    }
    let Some(dual) = DualMetric::new(r, n) else {
        return f64::INFINITY;
    };
    let gm = gamma(n + 2);
    let (mut d, mut ed) = (vec![0.0; n], vec![0.0; n]);
    for i in 0..n {
        // f_i = g_i + sum_k W_ki (J_k u_k).
        let (mut f, mut mag) = (g[i], g[i].abs());
        for k in 0..n {
            let t = w[k * n + i] * (j[k] * u[k]);
            f += t;
            mag += t.abs();
        }
        (d[i], ed[i]) = damped_difference(f, inflate(gm * mag, 2 * n + 2), u[i], a);
    }
    if !(d.iter().chain(&ed).chain(u).all(|v| v.is_finite())) {
        return f64::NAN;
    }
    let (num, _) = dual.bounds(&d, &ed);
    let (_, size) = dual.bounds(u, &vec![0.0; n]);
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
            )
        })
        .collect();
    apply_bounds(bounds, tol, stats);
}

/// The proven bound on ||H - H*||_{I (x) P} / ||H||_{I (x) P} for the graph equilibrium
/// H = Psi(A H W^T + F) at `h` [nodes, m] (module docs), and the relative residual
/// ||T(H) - H||_F / ||T(H)||_F there (measured in f64). `h` and `f` in the model's dtype
/// (exact in f64), widened a row at a time; `w` and `r` [m, m].
#[allow(clippy::too_many_arguments)]
pub(crate) fn graph_bound<T: crate::cpu::Elem>(
    csr: (&[u32], &[u32], &[f64]),
    w: &[f64],
    f: &[T],
    r: &[f64],
    h: &[T],
    m: usize,
    act: Activation,
    a: f64,
    factor: f64,
) -> (f64, f64) {
    use rayon::prelude::*;
    let nodes = h.len() / m;
    let (wt, rt) = (transpose(w, m), transpose(r, m));
    let r_frob = norm_upper(r);
    // Per task of nodes: (sum of the step bounds' squares, sum of the size bounds' squares,
    // residual squares, map squares, all finite), summed in task order.
    let tasks: Vec<[f64; 5]> = (0..nodes.div_ceil(GRAPH_TASK))
        .into_par_iter()
        .map(|task| {
            let mut scratch = vec![0.0; 11 * m];
            let mut acc = [0.0, 0.0, 0.0, 0.0, 1.0];
            for node in task * GRAPH_TASK..((task + 1) * GRAPH_TASK).min(nodes) {
                let mut out = [0.0; 5];
                graph_row(
                    csr,
                    &wt,
                    f,
                    &rt,
                    r_frob,
                    h,
                    m,
                    act,
                    a,
                    node,
                    &mut scratch,
                    &mut out,
                );
                acc[0] += out[0] * out[0];
                acc[1] += out[1].max(0.0) * out[1].max(0.0);
                acc[2] += out[2];
                acc[3] += out[3];
                acc[4] = acc[4].min(out[4]);
            }
            acc
        })
        .collect();
    sum_graph_tasks(&tasks, nodes, factor)
}

/// Nodes per parallel task of [`graph_bound`].
const GRAPH_TASK: usize = 256;

crate::cpu::multiversion! {
    /// One node of [`graph_bound`]: s = sum_k A_ik h_k and sigma = sum_k |A_ik| |h_k| in f64
    /// (the rows gathered whole), z = W s + f_i with |fl(z) - z| <= gamma_{m + deg + 1}
    /// (|W| sigma + |f_i|) (the nested sum of the module docs, in the order (A H) W^T), then
    /// Psi, the damped difference and its metric norm ([`metric_bounds_cs`], `r_frob` >=
    /// ||r||_F). `out` = (step norm upper bound, size lower bound, residual squares, map
    /// squares, finite as 1 or 0).
    fn graph_row<T>(
        csr: (&[u32], &[u32], &[f64]),
        wt: &[f64],
        f: &[T],
        rt: &[f64],
        r_frob: f64,
        h: &[T],
        m: usize,
        act: Activation,
        a: f64,
        node: usize,
        scratch: &mut [f64],
        out: &mut [f64; 5],
    ) {
        let (rp, ci, av) = csr;
        let (s, rest) = scratch.split_at_mut(m);
        let (sigma, rest) = rest.split_at_mut(m);
        let (z, rest) = rest.split_at_mut(m);
        let (zm, rest) = rest.split_at_mut(m);
        let (hn, rest) = rest.split_at_mut(m);
        let (d, rest) = rest.split_at_mut(m);
        let (ed, metric) = rest.split_at_mut(m);
        let (lo, hi) = (rp[node] as usize, rp[node + 1] as usize);
        s.fill(0.0);
        sigma.fill(0.0);
        for k in lo..hi {
            if let Some(&ahead) = ci.get(k + 16) {
                crate::cpu::graph_step::prefetch_row(h, ahead as usize * m, m);
            }
            let (c, v) = (ci[k] as usize * m, av[k]);
            let row = &h[c..c + m];
            for l in 0..m {
                let x = row[l].to_f64();
                s[l] += v * x;
                sigma[l] += v.abs() * x.abs();
            }
        }
        for i in 0..m {
            let fi = f[node * m + i].to_f64();
            (z[i], zm[i]) = (fi, fi.abs());
            hn[i] = h[node * m + i].to_f64();
        }
        products_t(wt, s, sigma, z, zm, m);
        let deg = hi - lo;
        let gk = gamma(m + deg + 1);
        for i in 0..m {
            let (yv, ey) = activate(act, z[i], inflate(gk * zm[i], 2 * deg + 2 * m + 4));
            (d[i], ed[i]) = damped_difference(yv, ey, hn[i], a);
        }
        let finite = d.iter().chain(&*ed).chain(&*hn).all(|v| v.is_finite());
        let (num, _) = metric_bounds_cs(rt, r_frob, d, ed, metric);
        let (_, size) = metric_bounds_cs(rt, r_frob, hn, &[], metric);
        // The residual's squares: ||Psi(z) - h||^2 = ||d / a||^2 and ||Psi(z)||^2.
        let (mut res, mut map) = (0.0, 0.0);
        for i in 0..m {
            res += (d[i] / a) * (d[i] / a);
            map += (hn[i] + d[i] / a).powi(2);
        }
        *out = [num, size, res, map, if finite { 1.0 } else { 0.0 }];
    }
}

/// The proven bound for the graph adjoint U = G + A^T (J . U) W at `u` [nodes, m], in
/// ||U r^-1||_F (module docs), and the relative residual ||T'(U) - U||_F / ||T'(U)||_F there
/// (measured in f64). `csr_t` is A^T's.
#[allow(clippy::too_many_arguments)]
pub(crate) fn graph_adjoint_bound(
    csr_t: (&[u32], &[u32], &[f64]),
    w: &[f64],
    j: &[f64],
    g: &[f64],
    r: &[f64],
    u: &[f64],
    m: usize,
    a: f64,
    factor: f64,
) -> (f64, f64) {
    use rayon::prelude::*;
    if g.iter().chain(u).all(|v| *v == 0.0) {
        return (0.0, 0.0); // G = 0: U* = 0, returned exactly
    }
    let Some(dual) = DualMetric::new(r, m) else {
        return (f64::INFINITY, f64::NAN);
    };
    let nodes = u.len() / m;
    let tasks: Vec<[f64; 5]> = (0..nodes.div_ceil(GRAPH_TASK))
        .into_par_iter()
        .map(|task| {
            let mut scratch = vec![0.0; 6 * m];
            let mut acc = [0.0, 0.0, 0.0, 0.0, 1.0];
            for node in task * GRAPH_TASK..((task + 1) * GRAPH_TASK).min(nodes) {
                let out = adjoint_row(csr_t, w, j, g, u, m, a, &dual, node, &mut scratch);
                acc[0] += out[0] * out[0];
                acc[1] += out[1].max(0.0) * out[1].max(0.0);
                acc[2] += out[2];
                acc[3] += out[3];
                acc[4] = acc[4].min(out[4]);
            }
            acc
        })
        .collect();
    sum_graph_tasks(&tasks, nodes, factor)
}

/// One node of [`graph_adjoint_bound`]: (step norm upper bound, size lower bound, residual
/// squares, map squares, finite as 1 or 0).
#[allow(clippy::too_many_arguments)]
fn adjoint_row(
    csr_t: (&[u32], &[u32], &[f64]),
    w: &[f64],
    j: &[f64],
    g: &[f64],
    u: &[f64],
    m: usize,
    a: f64,
    dual: &DualMetric,
    node: usize,
    scratch: &mut [f64],
) -> [f64; 5] {
    let (rp, ci, av) = csr_t;
    let (s, rest) = scratch.split_at_mut(m);
    let (sm, rest) = rest.split_at_mut(m);
    let (fv, rest) = rest.split_at_mut(m);
    let (fm, rest) = rest.split_at_mut(m);
    let (d, ed) = rest.split_at_mut(m);
    let (lo, hi) = (rp[node] as usize, rp[node + 1] as usize);
    // s = sum_j (A^T)_ij (J_j . u_j), then f = g_i + W^T s.
    s.fill(0.0);
    sm.fill(0.0);
    for k in lo..hi {
        let c = ci[k] as usize * m;
        for l in 0..m {
            let t = av[k] * (j[c + l] * u[c + l]);
            s[l] += t;
            sm[l] += t.abs();
        }
    }
    for v in sm.iter_mut() {
        *v = inflate(*v, hi - lo + 1);
    }
    for i in 0..m {
        let gi = g[node * m + i];
        (fv[i], fm[i]) = (gi, gi.abs());
    }
    products_t(w, s, sm, fv, fm, m);
    let gk = gamma(m + (hi - lo) + 2);
    for i in 0..m {
        (d[i], ed[i]) = damped_difference(
            fv[i],
            inflate(gk * fm[i], 2 * (hi - lo) + 2 * m + 4),
            u[node * m + i],
            a,
        );
    }
    let un = &u[node * m..(node + 1) * m];
    let finite = d.iter().chain(&*ed).chain(un).all(|v| v.is_finite());
    let (num, _) = dual.bounds(d, ed);
    ed.fill(0.0);
    let (_, size) = dual.bounds(un, ed);
    // The residual's squares: ||T'(u) - u||^2 = ||d / a||^2 and ||u + d / a||^2.
    let (mut res, mut map) = (0.0, 0.0);
    for i in 0..m {
        res += (d[i] / a) * (d[i] / a);
        map += (un[i] + d[i] / a).powi(2);
    }
    [num, size, res, map, if finite { 1.0 } else { 0.0 }]
}

/// The relative bound and the residual from [`graph_bound`]'s or
/// [`graph_adjoint_bound`]'s per-task sums (in task order).
fn sum_graph_tasks(tasks: &[[f64; 5]], nodes: usize, factor: f64) -> (f64, f64) {
    let sum = tasks.iter().fold([0.0, 0.0, 0.0, 0.0, 1.0], |s, t| {
        [
            s[0] + t[0],
            s[1] + t[1],
            s[2] + t[2],
            s[3] + t[3],
            s[4].min(t[4]),
        ]
    });
    let bound = if sum[4] == 0.0 {
        f64::NAN
    } else {
        let (num, size) = combine_squares(sum[0], sum[1], nodes);
        relative_bound(num, size, factor)
    };
    (bound, sum[2].sqrt() / sum[3].sqrt().max(1e-6))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// sigma_min of a row-major n x n matrix (faer's SVD in f64: a reference, not a proof).
    fn sigma_min(r: &[f64], n: usize) -> f64 {
        let m = faer::MatRef::from_row_major_slice(r, n, n);
        m.singular_values()
            .unwrap()
            .into_iter()
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn the_triangular_bound_is_below_sigma_min_and_within_sqrt_n_of_it() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [1usize, 4, 32] {
            for scale in [1e-3, 1.0, 1e3] {
                // Upper triangular with a positive diagonal (a Cholesky factor's shape).
                let mut r = vec![0.0f64; n * n];
                for i in 0..n {
                    r[i * n + i] = scale * (0.5 + rng.random::<f64>());
                    for j in i + 1..n {
                        r[i * n + j] = scale * (rng.random::<f64>() - 0.5) * 0.3;
                    }
                }
                let x = inverse_transpose(&r, n);
                let proven = triangular_sigma_min(&r, &x, n).expect("a bound");
                let exact = sigma_min(&r, n);
                assert!(proven <= exact, "n {n}, scale {scale}: {proven} > {exact}");
                assert!(
                    proven >= exact / (n as f64).sqrt() * 0.99,
                    "n {n}, scale {scale}: {proven} far below {exact}"
                );
            }
        }
    }

    #[test]
    fn the_triangular_bound_refuses_other_matrices_and_bad_inverses() {
        // Not upper triangular.
        let r = [1.0, 0.0, 0.5, 1.0];
        assert!(triangular_sigma_min(&r, &inverse_transpose(&r, 2), 2).is_none());
        // An "inverse" too far off for the residual to be below 1: no bound, not a wrong one.
        let r = [2.0, 1.0, 0.0, 3.0];
        assert!(triangular_sigma_min(&r, &[5.0, 0.0, 0.0, 5.0], 2).is_none());
        // A singular triangular r: no positive bound.
        let r = [1.0, 1.0, 0.0, 0.0];
        let x = inverse_transpose(&r, 2);
        assert!(triangular_sigma_min(&r, &x, 2).is_none());
        // The dual metric of an identity is exact up to rounding terms.
        let eye = [1.0, 0.0, 0.0, 1.0];
        let d = DualMetric::new(&eye, 2).unwrap();
        let (up, lo) = d.bounds(&[3.0, 4.0], &[0.0, 0.0]);
        assert!(lo <= 5.0 && 5.0 <= up && up - lo < 1e-12, "{lo} {up}");
    }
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
