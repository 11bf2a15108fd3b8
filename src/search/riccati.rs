//! The continuous-time MONE conditions with Q fixed: each is a Riccati inequality in P
//! alone, solved through a Hamiltonian matrix instead of Newton steps (the
//! Kalman-Yakubovich-Popov lemma). Used for h_cts_mone's P from the firing-rate
//! certificate's Q ([`hopfield_cts_candidates`]) and for the start of the fr_cts_mone search
//! ([`firing_rate_cts_start`]: the firing-rate equation A^T P + P A + P Q^-1 P + W^T Q W = 0,
//! from its Schur complement the same way).
//!
//! With lambda = 2 (1 - c), h_cts_mone is L(P) = [[-lambda P, P W + Q], [W^T P + Q, -2 Q]]
//! < 0. Since -2 Q < 0, by the Schur complement L(P) < 0 iff
//! -lambda P + (P W + Q) (2 Q)^-1 (W^T P + Q) < 0, and twice that is
//!
//! ```text
//! Ric(P) = A^T P + P A + P R P + Q,   A = W - lambda I,  R = W Q^-1 W^T >= 0.
//! ```
//!
//! If Ric(P) = -eps Q for some eps > 0, the Schur complement is -(eps / 2) Q < 0, so
//! L(P) < 0 (and P > 0, since then A^T P + P A < 0 with A Hurwitz). Such a P is the
//! stabilizing solution of the Riccati equation with (1 + eps) Q in place of Q: the columns
//! [I; P] span the stable invariant subspace of the Hamiltonian
//! H = [[A, R], [-(1 + eps) Q, -A^T]] (H [I; P] = [I; P] (A + R P) with A + R P Hurwitz).
//! That subspace is the null space of sign(H) + I, so with Z = sign(H) in blocks, P solves
//! [Z12; Z22 + I] P = -[Z11 + I; Z21] (least squares: 2n equations, n unknowns a column).
//! sign(H) comes from Newton's iteration Z <- (mu Z + (mu Z)^-1) / 2 with the determinant
//! scaling mu = |det Z|^(-1 / 2n) (Higham, "Functions of Matrices", ch. 5).
//!
//! Why a P exists at the firing-rate rate. The firing-rate LMI with (P_f, Q) at lambda
//! implies, for every real omega and g = 1 / (i omega + lambda / 2), the frequency
//! inequality conj(g) W^T Q + g Q W - 2 Q <= 0 (multiply the LMI by [g v; v] on both sides:
//! the P_f terms cancel), strictly; it is also the frequency inequality of h_cts_mone with the
//! same Q (the Hopfield network's W / (s + lambda / 2) against the same multiplier), and A is
//! Hurwitz (the firing-rate LMI's Riccati form gives A^T P_f + P_f A < 0), so by the KYP lemma
//! h_cts_mone has a solution P with this Q at this lambda: the same rate as the firing-rate
//! certificate, as the conjugacy theorem of [`super::hopfield`] says. Nothing here is relied
//! on for soundness: every P is re-checked exactly by the proven rule
//! ([`super::recheck`]), and a failure only sends the search to its other routes.
//!
//! Why not the conjugacy map P~ = W^-T P_f W^-1: for trained W(u) with
//! sigma_min / sigma_max near 1e-6 the mapped point keeps its margin only to 1e-13 of its
//! norm, below what the proof resolves in f64; the Riccati solution with eps > 0 has its own
//! margin, whatever W's conditioning (R may be singular).

use faer::linalg::solvers::SolveLstsq;
use faer::{Mat, MatRef, Par};

/// eps, tried largest first: a larger one gives more margin but makes the Hamiltonian lose
/// its hyperbolicity (eigenvalues reach the imaginary axis) sooner as lambda nears the
/// sharpest rate of this Q. Measured on the first 10 trained MNIST W(u) at the firing-rate
/// search's rate: 1e-4 and 1e-5 cross the axis for most, 1e-6 is proven for all 10 (margin
/// 1e-10 to 9e-9 against a norm of 4 to 24), 1e-10 is below what the proof resolves.
const EPS: [f64; 3] = [1e-6, 1e-7, 1e-8];

/// Newton steps of the sign function before giving up (it converges quadratically once the
/// eigenvalues are near +-1; eigenvalues near the imaginary axis take longer).
const SIGN_MAX_ITER: usize = 30;

/// The same for the search's start, where most levels tried lie below what the Q allows and
/// a failure should cost little: converging iterations took 10 to 12 steps on trained W(u).
const START_SIGN_MAX_ITER: usize = 16;

/// A Riccati equation A^T P + P A + P R P + C = 0 with A = W - lambda I and symmetric R, C
/// (both continuous MONE conditions with Q fixed, module docs).
struct Riccati {
    a: Mat<f64>,
    r: Mat<f64>,
    c: Mat<f64>,
}

impl Riccati {
    fn new(w: MatRef<'_, f64>, lambda: f64, r: Mat<f64>, c: Mat<f64>) -> Self {
        let n = w.nrows();
        let a = Mat::<f64>::from_fn(n, n, |i, j| w[(i, j)] - if i == j { lambda } else { 0.0 });
        Riccati { a, r, c }
    }

    /// H = [[A, R], [-C, -A^T]]: [I; P] spans an invariant subspace of H iff P solves the
    /// equation (H [I; P] = [I; P] (A + R P)).
    fn hamiltonian(&self) -> Mat<f64> {
        let n = self.a.nrows();
        Mat::<f64>::from_fn(2 * n, 2 * n, |i, j| match (i < n, j < n) {
            (true, true) => self.a[(i, j)],
            (true, false) => self.r[(i, j - n)],
            (false, true) => -self.c[(i - n, j)],
            (false, false) => -self.a[(j - n, i - n)],
        })
    }

    /// Whether P solves the equation to 1e-8 of its terms' size. Where the invariant
    /// subspace is no graph [I; P] (its first block singular: no real solution, while
    /// sign(H) may still exist), the least-squares P solves nothing.
    fn solves(&self, p: &Mat<f64>) -> bool {
        let (ap, prp) = (self.a.transpose() * p, p * &self.r * p);
        let size = 2.0 * ap.norm_l2() + prp.norm_l2() + self.c.norm_l2();
        (&ap + ap.transpose() + &prp + &self.c).norm_l2() <= 1e-8 * size
    }
}

fn diagonal(v: impl Iterator<Item = f64>) -> Mat<f64> {
    let v: Vec<f64> = v.collect();
    Mat::<f64>::from_fn(v.len(), v.len(), |i, j| if i == j { v[i] } else { 0.0 })
}

/// Candidates P for h_cts_mone of W with diagonal q at level lambda, one for each of [`EPS`]
/// whose Riccati equation (R = W Q^-1 W^T, C = (1 + eps) Q) could be solved (module docs),
/// in that order: each to be re-checked exactly.
pub(super) fn hopfield_cts_candidates<'a>(
    w: MatRef<'a, f64>,
    q: &[f64],
    lambda: f64,
) -> impl Iterator<Item = Mat<f64>> + 'a {
    let n = w.nrows();
    let q = q.to_vec();
    let wq = Mat::<f64>::from_fn(n, n, |i, k| w[(i, k)] / q[k]);
    let r = &wq * w.transpose();
    EPS.into_iter().filter_map(move |eps| {
        let ric = Riccati::new(
            w,
            lambda,
            r.clone(),
            diagonal(q.iter().map(|v| (1.0 + eps) * v)),
        );
        let p = invariant_solution(&sign(ric.hamiltonian(), SIGN_MAX_ITER)?, n, 1.0)?;
        ric.solves(&p).then_some(p)
    })
}

/// A start for the fr_cts_mone search with diagonal q: P between the stabilizing and the
/// anti-stabilizing solutions of the firing-rate Riccati equation at a low level where the
/// Hamiltonian yields both (halving from `from`, below), and that level.
///
/// fr_cts_mone is, by its Schur complement, Ric_f(P) = A^T P + P A + P Q^-1 P + W^T Q W < 0
/// (A = W - lambda I). With P- and P+ the two solutions of Ric_f = 0 and D = P+ - P- > 0,
/// Ric_f(P- + t D) = -t (1 - t) D Q^-1 D < 0 for 0 < t < 1 (expand Ric_f(P+) = 0 around P-):
/// a point inside the feasible set at that level, not on its boundary as P- is. The caller
/// keeps it only if the problem's own barrier finds it feasible.
pub(super) fn firing_rate_cts_start(
    w: MatRef<'_, f64>,
    q: &[f64],
    from: f64,
    t: f64,
) -> Option<(f64, Mat<f64>)> {
    let n = w.nrows();
    // R = Q^-1, C = W^T Q W.
    let qw = Mat::<f64>::from_fn(n, n, |i, j| q[i] * w[(i, j)]);
    let wqw = w.transpose() * &qw;
    let equation =
        |lambda: f64| Riccati::new(w, lambda, diagonal(q.iter().map(|v| 1.0 / v)), wqw.clone());
    // Halving while sign(H) exists (H has no eigenvalue on the imaginary axis), then one
    // step to the geometric mean of the last two levels: a level within a factor 1.42 of
    // the lowest this Q allows.
    let mut tried: Vec<(Riccati, Mat<f64>)> = Vec::new();
    let mut lambda = from;
    for _ in 0..12 {
        let ric = equation(lambda);
        match sign(ric.hamiltonian(), START_SIGN_MAX_ITER) {
            Some(z) => tried.push((ric, z)),
            None => break,
        }
        lambda *= 0.5;
    }
    let mut levels: Vec<f64> = (0..tried.len())
        .map(|k| from * 0.5f64.powi(k as i32))
        .collect();
    if let Some(&ok) = levels.last() {
        if lambda < ok {
            let mid = (ok * lambda).sqrt();
            let ric = equation(mid);
            if let Some(z) = sign(ric.hamiltonian(), START_SIGN_MAX_ITER) {
                tried.push((ric, z));
                levels.push(mid);
            }
        }
    }
    // Lowest level first, the first whose two solutions solve the equation.
    for ((ric, z), level) in tried.iter().zip(&levels).rev() {
        let (Some(lo), Some(hi)) = (
            invariant_solution(z, n, 1.0),
            invariant_solution(z, n, -1.0),
        ) else {
            continue;
        };
        if ric.solves(&lo) && ric.solves(&hi) {
            return Some((
                *level,
                Mat::<f64>::from_fn(n, n, |i, j| lo[(i, j)] + t * (hi[(i, j)] - lo[(i, j)])),
            ));
        }
    }
    None
}

/// sign(H) by the scaled Newton iteration; None when it does not converge (an eigenvalue on
/// or near the imaginary axis) or meets a singular iterate.
fn sign(mut z: Mat<f64>, max_iter: usize) -> Option<Mat<f64>> {
    let m = z.nrows();
    let mut scaled = true;
    for _ in 0..max_iter {
        let (inv, log_det) = inverse_seq(&z)?;
        let mu = if scaled {
            (-log_det / m as f64).exp()
        } else {
            1.0
        };
        let next = Mat::<f64>::from_fn(m, m, |i, j| 0.5 * (mu * z[(i, j)] + inv[(i, j)] / mu));
        let change = one_norm(&(&next - &z)) / one_norm(&next);
        z = next;
        if !change.is_finite() {
            return None;
        }
        // Scaling speeds the first steps; near convergence it only perturbs them.
        if change < 1e-2 {
            scaled = false;
        }
        // Quadratic convergence: a change of 1e-9 leaves an error of about its square, at
        // the rounding level where the changes stop falling (measured on trained W(u):
        // 7e-6, 3e-11, then 1e-12 back and forth).
        if change < 1e-9 {
            return Some(z);
        }
    }
    None
}

/// A^-1 and log |det A| by LU with partial pivoting, sequentially (a search is one task
/// of many run side by side: faer's thread pool costs more than it saves at 2n = 64);
/// None for a singular A.
fn inverse_seq(a: &Mat<f64>) -> Option<(Mat<f64>, f64)> {
    use faer::dyn_stack::{MemBuffer, MemStack};
    use faer::linalg::lu::partial_pivoting::{factor, inverse};
    let m = a.nrows();
    let mut lu = a.clone();
    let (mut fwd, mut bwd) = (vec![0usize; m], vec![0usize; m]);
    let mut mem = MemBuffer::new(
        factor::lu_in_place_scratch::<usize, f64>(m, m, Par::Seq, Default::default())
            .or(inverse::inverse_scratch::<usize, f64>(m, Par::Seq)),
    );
    let (_, perm) = factor::lu_in_place(
        lu.as_mut(),
        &mut fwd,
        &mut bwd,
        Par::Seq,
        MemStack::new(&mut mem),
        Default::default(),
    );
    let log_det: f64 = (0..m).map(|i| lu[(i, i)].abs().ln()).sum();
    if !log_det.is_finite() {
        return None;
    }
    let mut inv = Mat::<f64>::zeros(m, m);
    inverse::inverse(
        inv.as_mut(),
        lu.as_ref(),
        lu.as_ref(),
        perm,
        Par::Seq,
        MemStack::new(&mut mem),
    );
    Some((inv, log_det))
}

fn one_norm(a: &Mat<f64>) -> f64 {
    (0..a.ncols())
        .map(|j| (0..a.nrows()).map(|i| a[(i, j)].abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

/// P with [I; P] spanning the null space of sign(H) + s I: s = 1 the stable invariant
/// subspace, s = -1 the unstable one. [Z12; Z22 + s I] P = -[Z11 + s I; Z21] by least
/// squares, symmetrized; None if not finite.
fn invariant_solution(z: &Mat<f64>, n: usize, s: f64) -> Option<Mat<f64>> {
    let lhs = Mat::<f64>::from_fn(2 * n, n, |i, j| {
        z[(i, n + j)] + if i == n + j { s } else { 0.0 }
    });
    let rhs = Mat::<f64>::from_fn(2 * n, n, |i, j| -(z[(i, j)] + if i == j { s } else { 0.0 }));
    let x = lhs.qr().solve_lstsq(rhs);
    let p = Mat::<f64>::from_fn(n, n, |i, j| 0.5 * (x[(i, j)] + x[(j, i)]));
    (0..n)
        .all(|i| (0..n).all(|j| p[(i, j)].is_finite()))
        .then_some(p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::certificates::{Certificate, Model, Nonlinearity, Time};
    use rand::{Rng, SeedableRng};

    /// The continuous-time MONE certificate of `model` at rate c.
    fn cts_mone(model: Model, c: f64) -> Certificate {
        Certificate {
            model,
            nonlinearity: Nonlinearity::Mone,
            time: Time::Continuous { c },
        }
    }

    /// The paper's LDS counterexample [[0, 4], [-4, 0]] (eigenvalues +-4i).
    fn lds() -> Mat<f64> {
        Mat::<f64>::from_fn(2, 2, |i, j| match (i, j) {
            (0, 1) => 4.0,
            (1, 0) => -4.0,
            _ => 0.0,
        })
    }

    #[test]
    fn the_riccati_solution_satisfies_its_equation_and_proves_the_hopfield_lmi() {
        // A W that contracts as a firing-rate network (spectral abscissa well below 1), a
        // feasible level for Q = I: the candidate must solve Ric(P) = -eps Q to rounding and
        // pass the exact check of h_cts_mone.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [2, 5, 12] {
            let w = Mat::<f64>::from_fn(n, n, |_, _| 0.4 * (rng.random::<f64>() - 0.5));
            let q = vec![1.0; n];
            let lambda = 1.6;
            let first = hopfield_cts_candidates(w.as_ref(), &q, lambda)
                .next()
                .expect("a candidate");
            // Ric(P) + (1 + eps) Q = 0 with the first eps.
            let a = Mat::<f64>::from_fn(n, n, |i, j| w[(i, j)] - if i == j { lambda } else { 0.0 });
            let r = &w * w.transpose();
            let ric = a.transpose() * &first + &first * &a + &first * &r * &first;
            for i in 0..n {
                for j in 0..n {
                    let want = if i == j { -(1.0 + EPS[0]) } else { 0.0 };
                    assert!((ric[(i, j)] - want).abs() < 1e-9, "n {n}: {}", ric[(i, j)]);
                }
            }
            let cert = cts_mone(Model::Hopfield, 1.0 - lambda / 2.0);
            let report = cert.evaluate(w.as_ref(), first.as_ref(), &q).unwrap();
            assert!(report.certified(), "n {n}: {report:?}");
        }
    }

    #[test]
    fn no_candidate_where_no_certificate_exists() {
        // The paper's counterexample [[0, 4], [-4, 0]]: no h_cts_mone certificate at any
        // rate (every diagonal scaling of it has the eigenvalues +-4i), so no Riccati
        // solution: no candidate may come out (and none may pass the exact check).
        let w = lds();
        let cert = cts_mone(Model::Hopfield, 0.1);
        let mut tried = 0;
        for p in hopfield_cts_candidates(w.as_ref(), &[1.0, 1.0], 1.8) {
            tried += 1;
            let proven = p.llt(faer::Side::Lower).is_ok()
                && cert
                    .evaluate(w.as_ref(), p.as_ref(), &[1.0, 1.0])
                    .unwrap()
                    .certified();
            assert!(!proven);
        }
        assert_eq!(tried, 0);
    }

    #[test]
    fn the_firing_rate_start_is_strictly_feasible_and_never_below_the_eigenvalue_bound() {
        // The start's P at its level proves fr_cts_mone there (exact check), and the level
        // is never below max (Re z + |z|) over W's eigenvalues, which no certificate beats:
        // on random W, and on the LDS counterexample (eigenvalues +-4i: levels >= 4 only).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut cases: Vec<Mat<f64>> = [3, 6, 10]
            .iter()
            .map(|&n| Mat::<f64>::from_fn(n, n, |_, _| 0.8 * (rng.random::<f64>() - 0.5)))
            .collect();
        cases.push(lds());
        for w in &cases {
            let n = w.nrows();
            let q: Vec<f64> = (0..n).map(|i| 0.2 + 0.3 * i as f64 / n as f64).collect();
            let (level, p) = firing_rate_cts_start(w.as_ref(), &q, 64.0, 0.5).expect("a start");
            let bound = w
                .eigenvalues()
                .unwrap()
                .iter()
                .map(|z| z.re + z.norm())
                .fold(0.0f64, f64::max);
            assert!(level >= bound, "level {level} below the bound {bound}");
            assert!(level < 64.0, "no level below the first");
            let cert = cts_mone(Model::FiringRate, 1.0 - level / 2.0);
            let report = cert.evaluate(w.as_ref(), p.as_ref(), &q).unwrap();
            assert!(report.certified(), "n {n}: {report:?}");
        }
    }
}
