//! The dual norm ||r^-T v||_2 of the certified adjoint with proven bounds, and the proven
//! lower bound on sigma_min(r) it rests on (the argument in [`super`]'s module docs).

use faer::linalg::solvers::Solve;

use super::{gamma, inflate, norm_pair, products_t, sub_down, transpose, Enclosure, UNIT_ROUNDOFF};

/// The dual norm ||r^-T v||_2 with proven bounds (module docs), from `inv` = r^-T computed
/// in f64 (any accuracy: the residual accounts for it) and a proven lower bound on
/// sigma_min(r).
pub(super) struct DualMetric<'a> {
    r: &'a [f64],
    /// r^-1 (the transpose of r^-T), for the products along rows; None for the comparison
    /// bound, whose y = r^-T v is found by substitution.
    inv_t: Option<Vec<f64>>,
    sigma_min: f64,
}

impl<'a> DualMetric<'a> {
    /// None when r's smallest singular value cannot be proven positive.
    pub(super) fn new(r: &'a [f64], n: usize) -> Option<Self> {
        use crate::certificates::definite::{lower_bound_with_shifts, positive_definite};
        let rm = faer::MatRef::from_row_major_slice(r, n, n);
        let inv = inverse_transpose(r, n);
        if !inv.iter().all(|v| v.is_finite()) {
            return None;
        }
        let inv_t = Some(transpose(&inv, n));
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

    /// For an upper-triangular r, in O(n^2): sigma_min(r) >= 1 / sqrt(||r^-T||_1 ||r^-T||_inf)
    /// (||A||_2^2 <= ||A||_1 ||A||_inf), both norms bounded through the comparison matrices,
    /// |T^-1| <= M(T)^-1 entrywise for a triangular T (Higham 2002, Thm. 8.12), so that
    /// ||T^-1||_inf <= ||M(T)^-1 1||_inf, one substitution of nonnegative terms each, rounded
    /// up. Looser than [`DualMetric::new`] where r's off-diagonal part is large against its
    /// diagonal (a probe on results/mnist-discrete/best, not in the repo: 0.6 to 19 times
    /// its bound); the dual norm's bounds only scale their rounding terms by it. None when r is not upper
    /// triangular or its diagonal has a zero or a non-finite entry.
    #[inline(always)]
    pub(super) fn comparison(r: &'a [f64], n: usize) -> Option<Self> {
        if !upper_triangular(r, n) {
            return None;
        }
        if !(0..n).all(|i| r[i * n + i] != 0.0 && r[i * n + i].is_finite()) {
            return None;
        }
        let mut z = vec![0.0f64; n];
        let mut norms = [0.0f64; 2];
        comparison_norms(r, &mut z, &mut norms, n);
        let [inf, one] = norms;
        if !(inf.is_finite() && one.is_finite()) {
            return None;
        }
        let bound = inflate(inflate(inf * one, 1).sqrt(), 1);
        let sigma_min = 1.0 / bound * (1.0 - 4.0 * UNIT_ROUNDOFF);
        (sigma_min > 0.0).then_some(DualMetric {
            r,
            inv_t: None,
            sigma_min,
        })
    }

    /// (upper bound of ||r^-T v_exact|| for |v_exact - v| <= ev, lower bound of ||r^-T v||).
    #[inline(always)]
    pub(super) fn bounds(&self, v: &[f64], ev: &[f64]) -> (f64, f64) {
        let n = v.len();
        // y = r^-T v (each y_i summed in j order, or by substitution) and e = r^T y - v:
        // e_k = sum_j r_jk y_j - v_k, with |fl(e_k) - e_k| <= gamma_{n+1} (|v_k| + sum_j
        // |r_jk y_j|), |r_jk y_j| = |r_jk| |y_j| exactly; lanes along i and k (`products_t`).
        // How y was found does not matter: only e enters the bound.
        let mut y = vec![0.0; n];
        match &self.inv_t {
            Some(inv_t) => products_t(inv_t, v, v, &mut y, &mut [], n),
            None => lower_substitution(self.r, v, &mut y, n),
        }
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

crate::cpu::multiversion! {
    /// y with r^T y ~ v for an upper-triangular r, by substitution along r's rows (y_k, then
    /// its column update of the rest).
    fn lower_substitution<T>(r: &[T], v: &[T], y: &mut [T], n: usize) {
        y[..n].copy_from_slice(&v[..n]);
        for k in 0..n {
            let yk = y[k] / r[k * n + k];
            y[k] = yk;
            for (yj, &rkj) in y[k + 1..n].iter_mut().zip(&r[k * n + k + 1..(k + 1) * n]) {
                *yj -= rkj * yk;
            }
        }
    }
}

/// Upper bounds of ||M(r^T)^-1 1||_inf and ||M(r)^-1 1||_inf (into `norms`) for an
/// upper-triangular r with a nonzero diagonal, by substitution: every term is nonnegative, so
/// each z_i, computed from upper bounds of the earlier ones and inflated for its 2 n + 1
/// roundings, bounds the exact one.
#[inline(always)]
fn comparison_norms(r: &[f64], z: &mut [f64], norms: &mut [f64; 2], n: usize) {
    // M(r^T) is lower triangular: z_i = (1 + sum_{k < i} |r_ki| z_k) / |r_ii|, as column
    // updates along r's rows.
    z.fill(1.0);
    let mut inf = 0.0f64;
    for k in 0..n {
        let zk = inflate(z[k] / r[k * n + k].abs(), 2 * n + 2);
        z[k] = zk;
        inf = inf.max(zk);
        for (zj, &rkj) in z[k + 1..n].iter_mut().zip(&r[k * n + k + 1..(k + 1) * n]) {
            *zj += rkj.abs() * zk;
        }
    }
    // M(r) is upper triangular: z_i = (1 + sum_{k > i} |r_ik| z_k) / |r_ii|, backward, the
    // sum in four lanes (a sum of nonnegative terms: its bound holds in any order, and no term
    // passes more roundings than in sequence).
    let mut one = 0.0f64;
    for i in (0..n).rev() {
        let (row, zs) = (&r[i * n + i + 1..(i + 1) * n], &z[i + 1..n]);
        let whole = row.len() / 4 * 4;
        let mut lanes = [0.0f64; 4];
        for c in (0..whole).step_by(4) {
            for l in 0..4 {
                lanes[l] += row[c + l].abs() * zs[c + l];
            }
        }
        for c in whole..row.len() {
            lanes[0] += row[c].abs() * zs[c];
        }
        let s: f64 = 1.0 + ((lanes[0] + lanes[1]) + (lanes[2] + lanes[3]));
        let zi = inflate(s / r[i * n + i].abs(), 2 * n + 2);
        z[i] = zi;
        one = one.max(zi);
    }
    *norms = [inf, one];
}

/// Whether every entry of r (n x n) below the diagonal is an exact zero (a NaN is not): one
/// pass without early exits, so that it vectorizes.
#[inline(always)]
fn upper_triangular(r: &[f64], n: usize) -> bool {
    let mut nonzero = false;
    for i in 1..n {
        for &v in &r[i * n..i * n + i] {
            nonzero |= v != 0.0;
        }
    }
    !nonzero
}

/// r^-T computed in f64, row-major (any accuracy: [`DualMetric`]'s residual accounts for
/// it): by substitution when r is upper triangular (the Cholesky factor of the
/// discrete-time metric), else by an LU factorization.
fn inverse_transpose(r: &[f64], n: usize) -> Vec<f64> {
    let upper = upper_triangular(r, n);
    if !upper {
        let rm = faer::MatRef::from_row_major_slice(r, n, n);
        let inv = rm
            .transpose()
            .partial_piv_lu()
            .solve(faer::Mat::<f64>::identity(n, n));
        return (0..n * n).map(|k| inv[(k / n, k % n)]).collect();
    }
    let mut x = vec![0.0f64; n * n];
    lower_inverse_rows(r, &mut x, n);
    x
}

crate::cpu::multiversion! {
    /// X with r^T X = I for an upper-triangular r ((r^T)_ik = r_ki), X lower triangular, row
    /// by row: X_i = (e_i - sum_{k < i} r_ki X_k) / r_ii (the terms in k order, as a
    /// substitution per entry takes them). Whole rows, of a length known at compile time for
    /// the common sizes, so that the updates are vector FMAs: the entries right of the
    /// diagonal only ever subtract exact zeros and stay 0.
    fn lower_inverse_rows<T>(r: &[T], x: &mut [T], n: usize) {
        crate::cpu::with_fixed_width!(n, {
            for i in 0..n {
                let (done, rest) = x.split_at_mut(i * n);
                let row = &mut rest[..n];
                row.fill(T::ZERO);
                row[i] = T::from_f64(1.0);
                for k in 0..i {
                    let c = r[k * n + i];
                    for (v, &xk) in row.iter_mut().zip(&done[k * n..(k + 1) * n]) {
                        *v -= c * xk;
                    }
                }
                let d = r[i * n + i];
                for v in row.iter_mut() {
                    *v /= d;
                }
            }
        })
    }
}

crate::cpu::multiversion! {
    /// E = I - r^T X, r upper triangular, row by row over k <= i in k order (the terms
    /// k > i are r_ki = 0), whole rows (as [`lower_inverse_rows`]).
    fn residual_rows<T>(r: &[T], x: &[T], e: &mut [T], n: usize) {
        crate::cpu::with_fixed_width!(n, {
            for i in 0..n {
                let ei = &mut e[i * n..(i + 1) * n];
                ei.fill(T::ZERO);
                ei[i] = T::from_f64(1.0);
                for k in 0..=i {
                    let c = r[k * n + i];
                    for (ev, &xk) in ei.iter_mut().zip(&x[k * n..(k + 1) * n]) {
                        *ev -= c * xk;
                    }
                }
            }
        })
    }
}

crate::cpu::multiversion! {
    /// For [`triangular_sigma_min`]: the column norms of r and X rounded up (in `rcol`,
    /// `xcol`), then sum_ij (|E_ij| + their rounding bound)^2 and ||X||_F^2 (each a sum of
    /// nonnegative terms, in lanes: their rounding bounds hold for any order) into `sums`.
    fn residual_sums<T>(
        r: &[T],
        x: &[T],
        e: &[T],
        g: f64,
        rcol: &mut [T],
        xcol: &mut [T],
        sums: &mut [f64],
        n: usize,
    ) {
        for (rr, xr) in r.chunks_exact(n).zip(x.chunks_exact(n)) {
            for (((rc, xc), &a), &b) in rcol.iter_mut().zip(xcol.iter_mut()).zip(rr).zip(xr) {
                *rc += a * a;
                *xc += b * b;
            }
        }
        let up = |sq: T| T::from_f64(inflate(inflate(sq.to_f64(), 2 * n).sqrt(), 1));
        for v in rcol.iter_mut().chain(xcol.iter_mut()) {
            *v = up(*v);
        }
        const L: usize = 4;
        let (mut esq, mut xsq) = ([0.0f64; L], [0.0f64; L]);
        // A macro, not a closure: a closure would be compiled for the baseline CPU.
        macro_rules! term {
            ($i:expr, $j:expr, $rc:expr, $ev:expr, $xv:expr, $lane:expr) => {{
                let xv = $xv.to_f64();
                xsq[$lane] += xv * xv;
                let one = if $i == $j { 1.0 } else { 0.0 };
                let mag = inflate(one + $rc * xcol[$j].to_f64(), 2);
                let bound = $ev.to_f64().abs() + inflate(g * mag, 2);
                esq[$lane] += bound * bound;
            }};
        }
        for i in 0..n {
            let rc = rcol[i].to_f64();
            let (er, xr) = (&e[i * n..(i + 1) * n], &x[i * n..(i + 1) * n]);
            let whole = n - n % L;
            for j0 in (0..whole).step_by(L) {
                for l in 0..L {
                    term!(i, j0 + l, rc, er[j0 + l], xr[j0 + l], l);
                }
            }
            for j in whole..n {
                term!(i, j, rc, er[j], xr[j], 0);
            }
        }
        sums[0] = esq.iter().sum();
        sums[1] = xsq.iter().sum();
    }
}

/// For an upper-triangular r and X ~ r^-T (lower triangular, row-major): a proven lower
/// bound (1 - e) / ||X||_F on sigma_min(r) (module docs), or None when r is not upper
/// triangular or e < 1 cannot be proven.
fn triangular_sigma_min(r: &[f64], x: &[f64], n: usize) -> Option<f64> {
    if !upper_triangular(r, n) {
        return None;
    }
    // (r^T X)_ij = sum_k r_ki X_kj: with r upper triangular only the terms k <= i are
    // nonzero (and with X lower triangular, as stored, only j <= k <= i). Each E_ij is
    // evaluated with |fl(E_ij) - E_ij| <= gamma_{n+1} ([i = j] + sum_k |r_ki| |X_kj|), and
    // sum_k |r_ki| |X_kj| <= ||r e_i|| ||X e_j|| (Cauchy-Schwarz: column norms, rounded up).
    let g = gamma(n + 1);
    let mut e = vec![0.0f64; n * n];
    residual_rows(r, x, &mut e, n);
    let (mut rcol, mut xcol) = (vec![0.0f64; n], vec![0.0f64; n]);
    let mut sums = [0.0f64; 2];
    residual_sums(r, x, &e, g, &mut rcol, &mut xcol, &mut sums, n);
    let [esq, xsq] = sums;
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
    fn the_comparison_bound_is_below_sigma_min_and_its_dual_norms_enclose_the_true_one() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for n in [1usize, 4, 32] {
            for (scale, off) in [(1e-3, 0.3), (1.0, 0.3), (1e3, 0.3), (1.0, 1.5)] {
                let mut r = vec![0.0f64; n * n];
                for i in 0..n {
                    r[i * n + i] = scale * (0.5 + rng.random::<f64>());
                    for j in i + 1..n {
                        r[i * n + j] = scale * (rng.random::<f64>() - 0.5) * off;
                    }
                }
                let m = DualMetric::comparison(&r, n).expect("a bound");
                let exact = sigma_min(&r, n);
                assert!(
                    m.sigma_min <= exact,
                    "n {n}, {scale}, {off}: {} > {exact}",
                    m.sigma_min
                );
                // ||r^-T v|| by faer's LU (a reference), enclosed by both metrics' bounds.
                let v: Vec<f64> = (0..n).map(|_| rng.random::<f64>() - 0.5).collect();
                let rt = faer::Mat::<f64>::from_fn(n, n, |i, j| r[j * n + i]);
                let rhs = faer::Mat::<f64>::from_fn(n, 1, |i, _| v[i]);
                let y = Solve::solve(&rt.partial_piv_lu(), &rhs);
                let truth = (0..n).map(|i| y[(i, 0)] * y[(i, 0)]).sum::<f64>().sqrt();
                let full = DualMetric::new(&r, n).unwrap();
                for d in [&m, &full] {
                    let (up, lo) = d.bounds(&v, &vec![0.0; n]);
                    assert!(lo <= truth && truth <= up, "n {n}: {lo} {truth} {up}");
                    assert!(up - lo <= 1e-9 * truth, "n {n}: {lo} {up}");
                }
            }
        }
        // Refused (the cases that must fail): not upper triangular, a zero on the diagonal.
        assert!(DualMetric::comparison(&[1.0, 0.0, 0.5, 1.0], 2).is_none());
        assert!(DualMetric::comparison(&[1.0, 2.0, 0.0, 0.0], 2).is_none());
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
}
