//! Certified forward iteration: x <- (1 - a) x + a Psi(W x + b) with a step a and a
//! contraction factor gamma < 1 that a certificate proves, per sample, in the norm
//! ||x||_P = ||r x||_2 (P = r^T r), and a stopping rule whose reported error is a proven
//! bound on the distance to the true equilibrium, not a residual.
//!
//! # The stopping rule and the bounds
//!
//! Let T be a contraction with factor gamma in a norm ||.||, x* its fixed point, x_k = T(x_{k-1})
//! and Delta_k = ||x_k - x_{k-1}||. Then ||x_k - x*|| <= ||x_{k+1} - x_k|| + ||T x_k - T x*||
//! <= gamma Delta_k + gamma ||x_k - x*||, hence the a-posteriori bound
//!
//! ```text
//! ||x_k - x*|| <= E_k := gamma / (1 - gamma) Delta_k.
//! ```
//!
//! A sample stops at the first k >= 1 with E_k <= tol ||x_k|| and reports E_k / ||x_k|| as its
//! certified relative error (0 when Delta_k = 0: x_k is then the fixed point).
//!
//! A-priori bound: Delta_k <= gamma^{k-1} Delta_1 and ||x_k|| >= ||x*|| - gamma^k Delta_1 /
//! (1 - gamma), so the rule has fired at the latest at the first k with
//! gamma^k Delta_1 (1 + tol) / (1 - gamma) <= tol ||x*||, that is at
//!
//! ```text
//! N = ceil( ln( tol (1 - gamma) ||x*|| / ((1 + tol) Delta_1) ) / ln gamma )   (at least 1).
//! ```
//!
//! It needs only gamma, the first step and the size of the equilibrium; the solver reports N
//! with ||x*|| replaced by its certified lower bound (1 - tol) ||x_K|| at the last iterate
//! (which can only make N larger), so `steps <= N` is a theorem, checked by the tests.
//!
//! # Discrete-time certificate: plain iteration, a = 1
//!
//! If W satisfies fr_disc_mone with factor rho and (P, Q), x -> Psi(W x + b) contracts with
//! factor rho in ||.||_P: for dx = x - x', z = W dx and dy = Psi(W x + b) - Psi(W x' + b) =
//! J z with J diagonal in [0, I] (MONE), the LMI's quadratic form at (dx, dy) gives
//! ||dy||_P^2 <= rho^2 ||dx||_P^2 - 2 dy^T Q (z - dy) and dy^T Q (z - dy) = sum_i Q_ii j_i
//! (1 - j_i) z_i^2 >= 0. So a = 1, gamma = rho ([`Contraction::discrete`]).
//!
//! # Continuous-time certificate: a certified step
//!
//! If W satisfies fr_cts_mone with rate c and (P, Q), the same quadratic form gives
//! <dx, dy>_P <= (1 - c) ||dx||_P^2, and with Q = diag(q^-2), P = r^T r,
//!
//! ```text
//! ||dy||_P <= ||r diag(q)||_2 ||diag(q^-1) dy||_2 <= ||r diag(q)||_2 ||diag(q^-1) W r^-1||_2 ||dx||_P =: L ||dx||_P
//! ```
//!
//! (|dy_i| <= |z_i|). For a in (0, 1], the damped map's increment (1 - a) dx + a dy has
//!
//! ```text
//! ||(1 - a) dx + a dy||_P^2 <= (1 - a)^2 + 2 a (1 - a)(1 - c) + a^2 L^2 = 1 - 2 a c + a^2 k,   k = L^2 - 1 + 2c
//! ```
//!
//! times ||dx||_P^2. If k <= c, a = 1 and gamma = L (then L^2 <= 1 - c). Otherwise
//! a = c / k minimizes it, gamma^2 = 1 - c^2 / k ([`Contraction::damped`]). The bound holds
//! for every W the certificate admits; it is tight for W whose increments rotate (a skew
//! part large against c), and pessimistic otherwise.
//!
//! # The adjoint
//!
//! The adjoint of the implicit gradient, u = g + W^T J u, iterated as u <- (1 - a) u +
//! a (g + W^T J u), has the iteration matrix ((1 - a) I + a J W)^T, whose norm induced by
//! ||u||_{P^-1} = ||r^-T u||_2 equals that of (1 - a) I + a J W in ||.||_P: the same a and
//! gamma certify it (`gradient = "implicit_certified"`, [`crate::implicit::GradientMode::ImplicitCertified`]).
//! Since the a-posteriori bound of `solver::verify` holds at any u, the adjoint is first
//! solved directly (pivoted elimination in f64) and iterated only where the bound proven at
//! that u misses the tolerance.

pub(crate) mod host;

use rayon::prelude::*;

use candle_core::{DType, Tensor};
use faer::{Mat, Side};

use crate::error::{Error, Result};
use crate::parameterization::Synaptic;
pub use crate::solver::rules::apriori_steps;
use crate::solver::rules::{CertifiedRule, Verdict};
use crate::solver::{matvec, residuals, Equilibrium, SampleStatus, SolveStats, SolverConfig};

/// A per-sample proof that x <- (1 - a) x + a Psi(W x + b) contracts: the step a, the factor
/// gamma < 1 and the norm ||x|| = ||r x||_2 in which it holds.
#[derive(Debug, Clone)]
pub struct Contraction {
    /// The factors r of the metric P = r^T r, [B, n, n].
    pub metric: Tensor,
    /// The step a in (0, 1] of each sample.
    pub step: Vec<f64>,
    /// The proven contraction factor gamma in [0, 1) of each sample.
    pub factor: Vec<f64>,
}

impl Contraction {
    /// For W satisfying the discrete-time MONE certificate with factor `rho` and P = r^T r
    /// (the discrete-time parameterization): plain iteration, a = 1, gamma = rho.
    pub fn discrete(syn: &Synaptic, rho: f64) -> Result<Self> {
        if !(rho > 0.0 && rho < 1.0) {
            return Err(Error::Config {
                field: "rho",
                reason: format!("{rho} is outside (0, 1)"),
            });
        }
        let b = syn.w.dims()[0];
        Ok(Contraction {
            metric: syn.r.detach().contiguous()?,
            step: vec![1.0; b],
            factor: vec![rho; b],
        })
    }

    /// For W satisfying the continuous-time MONE certificate with rate `c`, P = r^T r and
    /// Q = diag(q^-2): the certified step a and factor gamma of the module docs, per sample
    /// (two spectral norms in f64).
    pub fn damped(syn: &Synaptic, c: f64) -> Result<Self> {
        if !(c > 0.0 && c < 1.0) {
            return Err(Error::Config {
                field: "c",
                reason: format!(
                    "{c}: a certified step needs a rate c in (0, 1) (c = 0 certifies no contraction)"
                ),
            });
        }
        let (b, n) = (syn.w.dims()[0], syn.w.dims()[1]);
        let host = |t: &Tensor| -> Result<Vec<f64>> {
            Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
        };
        let (w, r, q) = (host(&syn.w)?, host(&syn.r)?, host(&syn.q)?);
        let per: Vec<Result<(f64, f64)>> = (0..b)
            .into_par_iter()
            .map(|s| {
                let ws = &w[s * n * n..(s + 1) * n * n];
                let rs = &r[s * n * n..(s + 1) * n * n];
                let qs = &q[s * n..(s + 1) * n];
                let l = lipschitz_bound(ws, rs, qs, n)?;
                Ok(damped_step(l, c))
            })
            .collect();
        let (mut step, mut factor) = (Vec::with_capacity(b), Vec::with_capacity(b));
        for p in per {
            let (a, g) = p?;
            step.push(a);
            factor.push(g);
        }
        Ok(Contraction {
            metric: syn.r.detach().contiguous()?,
            step,
            factor,
        })
    }

    /// A certificate searched per sample for the damped iteration itself
    /// ([`crate::search::damped_iteration`], steps of 0.85 and 1 times the largest step the
    /// spectrum of W allows, else 0.5, else 0.25): the metric, step and factor of the best one
    /// found, proven again with the metric factor as stored. A sample for which none is found keeps the parameterization's
    /// certificate (`fallback`, e.g. [`Contraction::damped`]); the count is returned.
    pub fn searched(
        syn: &Synaptic,
        fallback: &Contraction,
        cfg: &crate::search::SearchConfig,
    ) -> Result<(Self, usize)> {
        let (b, n) = (syn.w.dims()[0], syn.w.dims()[1]);
        fallback.check(b, n)?;
        let w: Vec<f64> = syn.w.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
        let low_precision = fallback.metric.dtype() != DType::F64;
        let per: Vec<Result<Option<SampleCertificate>>> = (0..b)
            .into_par_iter()
            .map(|s| {
                let ws = faer::MatRef::from_row_major_slice(&w[s * n * n..(s + 1) * n * n], n, n);
                let mut found = None;
                for fractions in SEARCH_STEP_FRACTIONS {
                    found = crate::search::damped_iteration(ws, fractions, cfg)?;
                    if found.is_some() {
                        break;
                    }
                }
                let Some(c) = found else {
                    return Ok(None);
                };
                // r = L^T for P = L L^T, so that P = r^T r.
                let l =
                    c.p.llt(Side::Lower)
                        .map_err(|e| Error::LinAlg(format!("searched metric: {e:?}")))?;
                let l = l.L();
                let mut r = vec![0.0; n * n];
                for i in 0..n {
                    for j in i..n {
                        r[i * n + j] = l[(j, i)];
                    }
                }
                // The solver measures in the stored factor (rounded to the metric's dtype):
                // prove the LMI again with P = r^T r of exactly those values.
                if low_precision {
                    for v in r.iter_mut() {
                        *v = *v as f32 as f64;
                    }
                }
                let p = crate::certificates::Enclosure::gram(faer::MatRef::from_row_major_slice(
                    &r, n, n,
                ));
                let report = crate::search::damped_report(ws, c.step, c.factor, &p, &c.q)?;
                if !report.certified() {
                    return Ok(None);
                }
                Ok(Some((r, c.step, c.factor)))
            })
            .collect();
        let old: Vec<f64> = fallback
            .metric
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1()?;
        let (mut metric, mut step, mut factor) = (Vec::with_capacity(b * n * n), vec![], vec![]);
        let mut kept = 0;
        for (s, p) in per.into_iter().enumerate() {
            match p? {
                Some((r, a, g)) => {
                    metric.extend(r);
                    step.push(a);
                    factor.push(g);
                }
                None => {
                    kept += 1;
                    metric.extend_from_slice(&old[s * n * n..(s + 1) * n * n]);
                    step.push(fallback.step[s]);
                    factor.push(fallback.factor[s]);
                }
            }
        }
        let metric = Tensor::from_vec(metric, (b, n, n), fallback.metric.device())?
            .to_dtype(fallback.metric.dtype())?;
        Ok((
            Contraction {
                metric,
                step,
                factor,
            },
            kept,
        ))
    }

    /// The rows `idx` of every field.
    pub(crate) fn select(&self, idx: &Tensor) -> Result<Self> {
        let rows: Vec<u32> = idx.to_vec1()?;
        Ok(Contraction {
            metric: self.metric.contiguous()?.index_select(idx, 0)?,
            step: rows.iter().map(|&i| self.step[i as usize]).collect(),
            factor: rows.iter().map(|&i| self.factor[i as usize]).collect(),
        })
    }

    /// Checks that it matches a batch of `bs` problems of size n.
    pub(crate) fn check(&self, bs: usize, n: usize) -> Result<()> {
        if self.metric.dims() != [bs, n, n] || self.step.len() != bs || self.factor.len() != bs {
            return Err(Error::Shape {
                what: "contraction certificate",
                expected: format!("metric [{bs}, {n}, {n}], {bs} steps and factors"),
                actual: self.metric.dims().to_vec(),
            });
        }
        for (&a, &g) in self.step.iter().zip(&self.factor) {
            if !(a > 0.0 && a <= 1.0 && (0.0..1.0).contains(&g)) {
                return Err(Error::Config {
                    field: "contraction",
                    reason: format!("step {a} must be in (0, 1] and factor {g} in [0, 1)"),
                });
            }
        }
        Ok(())
    }
}

/// One sample's searched certificate: the metric's factor r (row-major), the step, the factor.
type SampleCertificate = (Vec<f64>, f64, f64);

/// The steps [`Contraction::searched`] tries, as fractions of the largest step the spectrum
/// allows, group after group until one certifies: on 6 trained MNIST W(u) (a probe, not in the
/// repo) the factor fell from
/// 0.94-0.99 (0.3) to 0.83-0.97 (0.8) and 0.84-0.96 (0.9) and rose again at 0.95; 1 is the
/// plain iteration of a W whose spectrum allows it (discrete-time models, searched only
/// then). The nonlinear iteration can need a smaller step than the linear one (0.85 of it
/// certified nothing for one of 12 random continuous-time W of size 16, 0.5 did).
const SEARCH_STEP_FRACTIONS: [&[f64]; 3] = [&[0.85, 1.0], &[0.5], &[0.25]];

/// The step a and factor gamma certified for Lipschitz bound `l` and rate `c` (module docs),
/// with k and gamma^2 rounded up so that the factor returned is an upper bound in exact
/// arithmetic for the a returned.
pub fn damped_step(l: f64, c: f64) -> (f64, f64) {
    let u = crate::certificates::enclosure::UNIT_ROUNDOFF;
    let k = l * l - 1.0 + 2.0 * c;
    let k = k + 8.0 * u * (l * l + 1.0 + 2.0 * c);
    if k <= c {
        (1.0, l.min(1.0 - 1e-16))
    } else {
        let a = c / k;
        let g2 = 1.0 - 2.0 * a * c + a * a * k;
        let g2 = g2 + 8.0 * u * (1.0 + 2.0 * a * c + a * a * k);
        (a, (g2.max(0.0).sqrt() * (1.0 + 2.0 * u)).min(1.0))
    }
}

/// L = ||r diag(q)||_2 ||diag(q^-1) W r^-1||_2 for one sample (row-major f64), proven by
/// the rule of [`crate::certificates::definite`]: ||r diag(q)||_2^2 = lambda_max(diag(q) P
/// diag(q)), and ||diag(q^-1) W r^-1||_2^2 <= s when s P - W^T diag(q^-2) W > 0 is proven.
fn lipschitz_bound(w: &[f64], r: &[f64], q: &[f64], n: usize) -> Result<f64> {
    use crate::certificates::{definite, enclosure::inflate, Enclosure};
    let re = Enclosure::exact(faer::MatRef::from_row_major_slice(r, n, n));
    let p = re.transpose().matmul(&re);
    let qd = Enclosure::diagonal(q);
    let first = definite::largest_eigenvalue_upper(&qd.matmul(&p).matmul(&qd))?;
    // The estimate of s from r^-1 (not proven), then s P - W^T Q W > 0 proven.
    let s_est = second_norm_estimate(w, r, q, n)?;
    let we = Enclosure::exact(faer::MatRef::from_row_major_slice(w, n, n));
    let wqw = we
        .transpose()
        .matmul(&Enclosure::inverse_squares(q))
        .matmul(&we);
    for widen in [1e-9, 1e-6, 1e-3, 1e-1] {
        let s = s_est * (1.0 + widen) + f64::MIN_POSITIVE;
        if definite::positive_definite(&p.scale(s).sub(&wqw))?.proven() {
            return Ok(inflate(first.sqrt() * s.sqrt(), 4));
        }
    }
    Err(Error::LinAlg(
        "certified step: the norm of diag(q^-1) W r^-1 could not be bounded (is P singular?)"
            .into(),
    ))
}

/// ||diag(q^-1) W r^-1||_2^2 computed in f64 (an estimate).
fn second_norm_estimate(w: &[f64], r: &[f64], q: &[f64], n: usize) -> Result<f64> {
    // A2 = diag(q^-1) W r^-1, from A2 r = diag(q^-1) W, i.e. r^T A2^T = W^T diag(q^-1).
    let rt = Mat::<f64>::from_fn(n, n, |i, j| r[j * n + i]);
    let rhs = Mat::<f64>::from_fn(n, n, |i, j| w[j * n + i] / q[j]);
    let lu = rt.partial_piv_lu();
    let a2t = faer::linalg::solvers::Solve::solve(&lu, &rhs);
    if !a2t.col_iter().all(|c| c.iter().all(|v| v.is_finite())) {
        return Err(Error::NonFinite {
            what: "certified step: r^-1 (is P singular?)",
        });
    }
    let g = a2t.transpose() * &a2t;
    let eig = g
        .self_adjoint_eigenvalues(Side::Lower)
        .map_err(|e| Error::LinAlg(format!("certified step: {e:?}")))?;
    Ok(eig.iter().cloned().fold(0.0, f64::max).max(0.0))
}

/// [`SolverKind::Certified`] on the CPU: per sample on host slices.
pub(crate) fn solve_on_host<T: crate::cpu::Elem>(
    problem: &Equilibrium,
    cert: &Contraction,
    cfg: &SolverConfig,
    x0: &Tensor,
) -> Result<(Tensor, SolveStats)> {
    let (bs, n) = (problem.batch(), problem.dim());
    let act = problem.activation;
    let metric = cert.metric.to_dtype(problem.w.dtype())?;
    let samples = crate::cpu::with_slices::<T, _>(
        &[&problem.w.detach(), &problem.b.detach(), &metric, x0],
        |s| {
            crate::solver::certified::host::solve_samples(
                s[0],
                s[1],
                s[2],
                Some(s[3]),
                (bs, n),
                act,
                (&cert.step, &cert.factor),
                cfg.tol,
                cfg.max_iter,
            )
        },
    )?;
    let (x, stats) = crate::solver::certified::host::collect(samples);
    Ok((Tensor::from_vec(x, (bs, n), problem.w.device())?, stats))
}

/// [`SolverKind::Certified`] in candle tensor ops (any device): every sample iterates until
/// its own rule fires, then stays where it stopped. The reference of the host loop.
pub(crate) fn solve_with_ops(
    problem: &Equilibrium,
    cert: &Contraction,
    cfg: &SolverConfig,
    mut x: Tensor,
) -> Result<(Tensor, SolveStats)> {
    let bs = problem.batch();
    let (dtype, dev) = (problem.w.dtype(), problem.w.device().clone());
    let metric = cert.metric.to_dtype(dtype)?;
    let col = |v: &[f64]| -> Result<Tensor> {
        Ok(Tensor::from_vec(v.to_vec(), (bs, 1), &dev)?.to_dtype(dtype)?)
    };
    let step = col(&cert.step)?;
    let norms = |v: &Tensor| -> Result<Vec<f64>> {
        Ok(matvec(&metric, v)?
            .to_dtype(DType::F64)?
            .sqr()?
            .sum(1)?
            .sqrt()?
            .to_vec1::<f64>()?)
    };
    let mut stats = SolveStats::start(bs, true);
    let mut active = vec![true; bs];
    let mut delta1 = vec![f64::NAN; bs];
    for k in 1..=cfg.max_iter {
        let fx = problem.map(&x)?;
        let next = (&x + step.broadcast_mul(&(&fx - &x)?)?)?;
        let mask = col(&active
            .iter()
            .map(|&a| if a { 1.0 } else { 0.0 })
            .collect::<Vec<_>>())?;
        let d = (&next - &x)?.broadcast_mul(&mask)?;
        x = (&x + &d)?;
        let (delta, size) = (norms(&d)?, norms(&x)?);
        for s in 0..bs {
            if !active[s] {
                continue;
            }
            if k == 1 {
                delta1[s] = delta[s];
            }
            stats.steps[s] = k;
            let rule = CertifiedRule {
                gamma: cert.factor[s],
                tol: cfg.tol,
            };
            match rule.judge(delta[s], size[s]) {
                Verdict::Diverged => {
                    stats.status[s] = SampleStatus::Diverged;
                    stats.error_bound[s] = f64::NAN;
                    active[s] = false;
                }
                Verdict::Stop(bound) => {
                    stats.error_bound[s] = bound;
                    stats.status[s] = SampleStatus::Converged;
                    stats.apriori_steps[s] = rule.apriori(delta1[s], size[s]);
                    active[s] = false;
                }
                Verdict::Continue(bound) => stats.error_bound[s] = bound,
            }
        }
        if !active.iter().any(|&a| a) {
            break;
        }
    }
    let (_, res) = residuals(&x, &problem.map(&x)?)?;
    stats.residual = res;
    Ok((x, stats))
}
