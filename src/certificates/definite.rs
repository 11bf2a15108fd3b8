//! The one rule for "this matrix is positive (negative) definite", proven in the f64
//! arithmetic it runs in: a proven lower bound on the smallest eigenvalue of every
//! symmetric matrix of an [`Enclosure`], never a tolerance.
//!
//! # Theorem (the rule)
//!
//! Let M be symmetric with |M - S| <= E entrywise, S the f64 midpoint (symmetric) and
//! rho >= ||E||_F. Pick an f64 shift c and compute H = fl(S - c I) and the Cholesky factor
//! of H in f64 by the textbook algorithm ([`cholesky`]). If it runs to completion (every
//! pivot positive and finite) with computed factor L, then
//!
//! ```text
//! lambda_min(M) >= c - gamma_{n+1} ||L||_F^2 - 2u max_i |H_ii| - rho - 4 n (2n + max_i L_ii) eta
//! ```
//!
//! *Proof.* Higham (*Accuracy and Stability of Numerical Algorithms*, 2nd ed., 2002,
//! Theorem 10.3, after Demmel 1989): the computed L satisfies L L^T = H + dH with |dH| <=
//! gamma_{n+1} |L| |L|^T, so ||dH||_2 <= gamma_{n+1} || |L| ||_2^2 <= gamma_{n+1} ||L||_F^2.
//! Underflow adds at most 4 n (2n + max L_ii) eta to ||dH||_2 (Rump, "Verification of
//! positive definiteness", BIT 46, 2006, whose Theorem 2.3 this rule follows; eta, the
//! smallest subnormal, is here over-counted as `f64::MIN_POSITIVE`). Since L L^T >= 0,
//! H >= -dH, so lambda_min(H) >= -||dH||_2. The shifted diagonal was rounded once:
//! |H - (S - c I)| <= u |H_ii| on the diagonal, 0 elsewhere. Weyl's inequality then gives
//! lambda_min(S) >= c + lambda_min(H) - 2u max |H_ii| and lambda_min(M) >= lambda_min(S) -
//! ||M - S||_2 >= lambda_min(S) - rho. Every term of the bound is computed rounded in the
//! safe direction ([`super::enclosure::inflate`], [`super::enclosure::sub_down`]). QED.
//!
//! The shift is chosen from an (unproven) eigenvalue estimate lambda of S: c = lambda -
//! max(2 e, 1e-12 lambda) with e = gamma_{n+1} tr(S - lambda I) the size of the Cholesky
//! error, then smaller shifts if the factorization fails. The reported margin is the best bound proven; a
//! matrix whose margin is below the rounding the rule must account for is reported as not
//! proven, whatever its computed eigenvalues.

use faer::{Mat, MatRef, Side};

use super::enclosure::{frobenius_upper, gamma, inflate, sub_down, Enclosure, UNIT_ROUNDOFF};
use crate::error::{Error, Result};

/// What the rule proves about a symmetric matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Definiteness {
    /// A proven lower bound on the smallest eigenvalue (positive: positive definite is
    /// proven); `-inf` when nothing was proven.
    pub lower: f64,
    /// The smallest eigenvalue of the midpoint, computed in f64: an estimate, not proven.
    pub estimate: f64,
    /// A proven upper bound on the spectral norm.
    pub norm: f64,
}

impl Definiteness {
    /// Positive definiteness is proven.
    pub fn proven(&self) -> bool {
        self.lower > 0.0
    }

    /// The proven lower bound relative to the norm bound (-inf when nothing is proven).
    pub fn relative(&self) -> f64 {
        if self.norm > 0.0 {
            self.lower / self.norm
        } else {
            self.lower
        }
    }
}

/// Proves a lower bound on the smallest eigenvalue of every symmetric matrix in `m` (the
/// module's theorem). `m` must enclose a matrix known to be symmetric.
pub fn positive_definite(m: &Enclosure) -> Result<Definiteness> {
    let (r, c) = m.shape();
    if r != c {
        return Err(Error::Shape {
            what: "definiteness: the matrix",
            expected: "square".into(),
            actual: vec![r, c],
        });
    }
    if !m.is_finite() {
        return Err(Error::NonFinite {
            what: "definiteness: the matrix",
        });
    }
    let s = m.symmetrized();
    let n = r;
    let rho = frobenius_upper(s.rad.as_ref());
    let norm = inflate(frobenius_upper(s.mid.as_ref()) + rho, 1);
    if n == 0 {
        return Ok(Definiteness {
            lower: f64::INFINITY,
            estimate: f64::INFINITY,
            norm: 0.0,
        });
    }
    let eig = s
        .mid
        .self_adjoint_eigenvalues(Side::Lower)
        .map_err(|e| Error::LinAlg(format!("eigenvalues: {e:?}")))?;
    let estimate = eig.iter().cloned().fold(f64::INFINITY, f64::min);
    let mut out = Definiteness {
        lower: f64::NEG_INFINITY,
        estimate,
        norm,
    };
    if !(estimate > 0.0) {
        return Ok(out);
    }
    let trace: f64 = (0..n)
        .map(|i| s.mid[(i, i)] - estimate)
        .sum::<f64>()
        .max(0.0);
    let e = gamma(n + 1) * trace;
    // Strictly below the estimate (the factorization of S - lambda I is singular), by a
    // little more than the error each time.
    let mut shifts: Vec<f64> = [(2.0, 1e-12), (8.0, 1e-9), (64.0, 1e-6)]
        .iter()
        .map(|&(k, rel)| estimate - (k * e).max(rel * estimate))
        .collect();
    shifts.push(0.5 * estimate);
    shifts.retain(|c| *c > 0.0);
    for shift in shifts {
        if let Some(lower) = shifted_bound(s.mid.as_ref(), shift, rho) {
            out.lower = out.lower.max(lower);
        }
        if out.lower > 0.0 {
            break;
        }
    }
    Ok(out)
}

/// Proves a bound on the largest eigenvalue of every symmetric matrix in `m`: the result's
/// `lower` bounds -lambda_max (positive: negative definite is proven), `estimate` is
/// -lambda_max of the midpoint.
pub fn negative_definite(m: &Enclosure) -> Result<Definiteness> {
    positive_definite(&m.neg())
}

/// A proven lower bound on the smallest eigenvalue of the symmetric matrix enclosed by `m`
/// (the module's theorem), from the first shift c > 0 of `shifts` at which the factorization
/// of S - c I succeeds with a positive bound: no eigenvalue computation (the caller brings
/// its estimates, e.g. from an inverse it has anyway). None when no shift proves one, or `m`
/// is not square and finite.
pub fn lower_bound_with_shifts(m: &Enclosure, shifts: &[f64]) -> Option<f64> {
    let (r, c) = m.shape();
    if r != c || r == 0 || !m.is_finite() {
        return None;
    }
    let s = m.symmetrized();
    let rho = frobenius_upper(s.rad.as_ref());
    shifts
        .iter()
        .filter(|c| **c > 0.0 && c.is_finite())
        .find_map(|&c| shifted_bound(s.mid.as_ref(), c, rho).filter(|l| *l > 0.0))
}

/// The theorem's bound for one shift c, or None when the factorization of S - c I fails.
fn shifted_bound(s: MatRef<'_, f64>, c: f64, rho: f64) -> Option<f64> {
    let n = s.nrows();
    let h = Mat::<f64>::from_fn(n, n, |i, j| s[(i, j)] - if i == j { c } else { 0.0 });
    let l = cholesky(h.as_ref())?;
    let fro2 = {
        let f = frobenius_upper(l.as_ref());
        inflate(f * f, 1)
    };
    let max_h = (0..n).map(|i| h[(i, i)].abs()).fold(0.0, f64::max);
    let max_l = (0..n).map(|i| l[(i, i)]).fold(0.0, f64::max);
    let error = inflate(
        gamma(n + 1) * fro2
            + 2.0 * UNIT_ROUNDOFF * max_h
            + rho
            + 4.0 * n as f64 * (2.0 * n as f64 + max_l) * f64::MIN_POSITIVE,
        6,
    );
    Some(sub_down(c, error))
}

/// The lower Cholesky factor of a symmetric H (lower triangle read) by the textbook
/// algorithm, inner products in natural order; None when a pivot is not positive and
/// finite. The algorithm of Higham's Theorem 10.3.
pub fn cholesky(h: MatRef<'_, f64>) -> Option<Mat<f64>> {
    let n = h.nrows();
    let mut a: Vec<f64> = (0..n * n).map(|k| h[(k / n, k % n)]).collect();
    if !cholesky_in_place(&mut a, n) {
        return None;
    }
    Some(Mat::from_fn(
        n,
        n,
        |i, j| if j <= i { a[i * n + j] } else { 0.0 },
    ))
}

/// [`cholesky`] on a row-major n x n slice, in place: its lower triangle (read as H's)
/// becomes L, the strict upper triangle is left as it was; false when a pivot is not
/// positive and finite. The same operations in the same order as [`cholesky`], for callers
/// that hold their matrices as slices.
pub(crate) fn cholesky_in_place(a: &mut [f64], n: usize) -> bool {
    let mut col = vec![0.0; n];
    let mut ok = false;
    cholesky_rows(a, &mut col, n, &mut ok);
    ok
}

crate::cpu::multiversion! {
    /// [`cholesky_in_place`] with `col` (n) as scratch, the outcome in `ok`
    /// ([`cholesky_kernel`] leaving the upper triangle).
    pub(crate) fn cholesky_rows<T>(a: &mut [T], col: &mut [T], n: usize, ok: &mut bool) {
        cholesky_kernel::<T, false>(a, col, n, ok);
    }
}

/// The Cholesky factor L of `a` (n x n row-major) in its lower triangle, `col` (n) scratch,
/// `ok` false where a pivot is not positive and finite or a multiplier not finite:
/// right-looking, so that every update is a row segment (vector FMAs where the CPU has them),
/// each entry still reduced in the textbook's order (a_ik - l_i0 l_k0 - l_i1 l_k1 - ..., one
/// multiply and one subtraction a term), hence the same numbers as the left-looking loop of
/// Higham's Theorem 10.3. With `WHOLE_ROWS` the trailing updates run over whole rows (with n
/// a constant at the call, straight vector code instead of short segments with scalar
/// tails): the entries left of the column subtract exact zeros and keep their values, and the
/// strict upper triangle is left with meaningless values; without it, the upper triangle is
/// left as it was.
#[inline(always)]
pub(crate) fn cholesky_kernel<T: crate::cpu::Elem, const WHOLE_ROWS: bool>(
    a: &mut [T],
    col: &mut [T],
    n: usize,
    ok: &mut bool,
) {
    let (a, col) = (&mut a[..n * n], &mut col[..n]);
    *ok = false;
    for j in 0..n {
        let d = a[j * n + j].to_f64();
        if !(d > 0.0 && d.is_finite()) {
            return;
        }
        let ljj = T::from_f64(d.sqrt());
        a[j * n + j] = ljj;
        if WHOLE_ROWS {
            col[..=j].fill(T::ZERO);
        }
        for i in j + 1..n {
            let x = a[i * n + j] / ljj;
            if !x.to_f64().is_finite() {
                return;
            }
            a[i * n + j] = x;
            col[i] = x;
        }
        // The trailing lower triangle: a_ik -= l_ij l_kj for j < k <= i.
        for i in j + 1..n {
            let lij = col[i];
            let cols = if WHOLE_ROWS { 0..n } else { j + 1..i + 1 };
            for (v, &c) in a[i * n + cols.start..i * n + cols.end]
                .iter_mut()
                .zip(&col[cols])
            {
                *v -= lij * c;
            }
        }
    }
    *ok = true;
}

/// A proven upper bound on the largest eigenvalue of every symmetric matrix in `m`: s - t
/// where s is slightly above the computed largest eigenvalue and t the rule's proven lower
/// bound on the smallest eigenvalue of s I - M; the norm bound when that is not proven.
pub fn largest_eigenvalue_upper(m: &Enclosure) -> Result<f64> {
    let n = m.shape().0;
    let lead = negative_definite(m)?;
    // -lead.estimate is the computed largest eigenvalue.
    let top = -lead.estimate;
    for widen in [1e-9, 1e-6, 1e-3] {
        let s = top + widen * lead.norm.max(f64::MIN_POSITIVE);
        let shifted = Enclosure::identity(n).scale(s).sub(m);
        let d = positive_definite(&shifted)?;
        if d.proven() {
            return Ok(inflate(s - d.lower, 1).max(s - d.lower));
        }
    }
    Ok(lead.norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The textbook left-looking loop (Higham's Theorem 10.3), the reference.
    fn left_looking(a: &mut [f64], n: usize) -> bool {
        for j in 0..n {
            let mut d = a[j * n + j];
            for k in 0..j {
                d -= a[j * n + k] * a[j * n + k];
            }
            if !(d > 0.0 && d.is_finite()) {
                return false;
            }
            a[j * n + j] = d.sqrt();
            for i in j + 1..n {
                let mut v = a[i * n + j];
                for k in 0..j {
                    v -= a[i * n + k] * a[j * n + k];
                }
                a[i * n + j] = v / a[j * n + j];
            }
        }
        true
    }

    /// B^T B + shift I for a random n x n B (row-major), symmetric positive definite and
    /// symmetric bit for bit (each entry and its mirror summed by the same products in the
    /// same order).
    fn random_spd(rng: &mut rand::rngs::StdRng, n: usize, shift: f64) -> Vec<f64> {
        let b: Vec<f64> = (0..n * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut h = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                h[i * n + j] = (0..n).map(|k| b[k * n + i] * b[k * n + j]).sum::<f64>();
            }
            h[i * n + i] += shift;
        }
        h
    }

    #[test]
    fn the_row_cholesky_gives_the_textbook_numbers_and_refuses_an_indefinite_matrix() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        for n in [1usize, 3, 8, 32, 33] {
            let h = random_spd(&mut rng, n, 1e-3);
            let (mut ours, mut theirs) = (h.clone(), h.clone());
            assert!(cholesky_in_place(&mut ours, n) && left_looking(&mut theirs, n));
            for i in 0..n {
                for j in 0..=i {
                    assert_eq!(
                        ours[i * n + j].to_bits(),
                        theirs[i * n + j].to_bits(),
                        "n {n}"
                    );
                }
                // The strict upper triangle is left as it was.
                for j in i + 1..n {
                    assert_eq!(ours[i * n + j], h[i * n + j]);
                }
            }
            // Indefinite: the last pivot goes negative.
            let mut bad = h.clone();
            bad[n * n - 1] = -1.0;
            assert!(!cholesky_in_place(&mut bad, n), "n {n}");
        }
    }

    #[test]
    fn the_whole_row_kernel_gives_the_row_choleskys_lower_triangle_bit_for_bit() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for n in [8usize, 16, 32, 7] {
            let p = random_spd(&mut rng, n, 0.1);
            let (mut textbook, mut rows) = (p.clone(), p.clone());
            let (mut col, mut ok_l, mut ok_u) = (vec![0.0; n], false, false);
            cholesky_rows(&mut textbook, &mut col, n, &mut ok_l);
            cholesky_kernel::<f64, true>(&mut rows, &mut col, n, &mut ok_u);
            assert!(ok_l && ok_u);
            for i in 0..n {
                for j in 0..=i {
                    assert_eq!(
                        rows[i * n + j].to_bits(),
                        textbook[i * n + j].to_bits(),
                        "n = {n}, ({i}, {j})"
                    );
                }
            }
        }
        // The cases that must fail: an indefinite matrix, a non-finite entry.
        let mut col = vec![0.0; 2];
        for bad in [
            [1.0, 2.0, 2.0, 1.0],
            [1.0, f64::INFINITY, f64::INFINITY, 1.0],
            [1.0, f64::NAN, f64::NAN, 1.0],
        ] {
            let (mut a, mut ok) = (bad.to_vec(), true);
            cholesky_kernel::<f64, true>(&mut a, &mut col, 2, &mut ok);
            assert!(!ok, "{bad:?}");
        }
    }
}
