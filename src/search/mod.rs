//! Certificate search: for a given W, the sharpest rate at which each condition of Table I
//! holds, with the P > 0 and diagonal Q > 0 that prove it.
//!
//! [`certificates`](crate::certificates) checks an LMI for a given (W, P, Q); this module
//! answers the question a certification tool is asked: is *this* W contracting (trained
//! without the parameterization, a static layer, a matrix from elsewhere), under which
//! condition, at what best rate. Every answer is re-checked by
//! [`Certificate::evaluate`] in f64 at the rate reported, with the P and Q reported; a
//! condition is [`SearchResult::certified`] only when that exact check passes (largest
//! eigenvalue < 0, P positive definite, q > 0), so a solver tolerance never becomes a
//! false "certified".
//!
//! # The MONE conditions: a generalized eigenvalue problem
//!
//! Each condition, negated, is lambda diag(P, 0) + C(P, Q) >= 0 with lambda = 2 (1 - c)
//! (continuous time) or rho^2 (discrete time) and C linear in (P, Q) (`lmi.rs`): for fixed
//! lambda a convex set, shrinking with lambda. The sharpest rate is the smallest lambda,
//! found by the method of centers (`centers.rs`), with P and Q normalized by mean(q) < 1
//! (every condition is homogeneous in (P, Q)).
//!
//! # The CONE conditions: one diagonal scaling (a theorem of this crate)
//!
//! Let mu(W) = inf over positive diagonal D of ||D^{1/2} W D^{-1/2}||_2. Then the best
//! factor of both discrete-time CONE conditions (fr_disc_cone, h_disc_cone) is mu(W), and
//! the best rate of both continuous-time CONE conditions (fr_cts_cone, h_cts_cone) is
//! 1 - mu(W); for a D attaining ||D^{1/2} W D^{-1/2}||_2 <= mu the certificates are
//! Q = D with P = D (fr_disc_cone), P = D / mu^2 (h_disc_cone), P = mu D (fr_cts_cone),
//! P = D / mu (h_cts_cone).
//!
//! *Proof.* For symmetric X write Xs = Q^{-1/2} X Q^{-1/2}, and Ws = Q^{1/2} W Q^{-1/2}.
//!
//! ```text
//! fr_disc_cone: P <= Q and W^T Q W <= rho^2 P; together W^T Q W <= rho^2 Q, i.e.
//!               ||Ws|| <= rho. Conversely P = Q.
//! h_disc_cone:  Q <= rho^2 P and W^T P W <= Q; then W^T Q W <= rho^2 W^T P W <= rho^2 Q.
//!               Conversely P = Q / rho^2.
//! fr_cts_cone:  by the Schur complement on -Q < 0, 2 (1 - c) P - W^T Q W - P Q^-1 P >= 0;
//!               congruence with Q^{-1/2}:
//!               Ws^T Ws <= 2 (1 - c) Ps - Ps^2 = (1 - c)^2 I - ((1 - c) I - Ps)^2
//!                       <= (1 - c)^2 I,
//!               so ||Ws|| <= 1 - c, with equality in the middle for Ps = (1 - c) I.
//! h_cts_cone:   likewise 2 (1 - c) P - Q - P W Q^-1 W^T P >= 0; congruence with Q^{-1/2}
//!               and then with Ps^-1:
//!               Ws Ws^T <= 2 (1 - c) Ps^-1 - Ps^-2 = (1 - c)^2 I - ((1 - c) I - Ps^-1)^2
//!                       <= (1 - c)^2 I,
//!               so ||Ws^T|| = ||Ws|| <= 1 - c; conversely Ps = I / (1 - c).
//! ```
//!
//! # A bound no certificate can beat
//!
//! Every condition proves contraction of the network for *every* activation of its class,
//! and the class contains the linear ones: Psi = id (slopes 1, both classes), Psi = 0, and
//! Psi = -id (CONE). A contracting linear system's rate is limited by its spectrum (a
//! contraction factor is at least the spectral radius, a contraction rate at most minus the
//! spectral abscissa of the Jacobian, in any norm), and the firing-rate and Hopfield
//! networks with Psi = +-id are both x' = -x +- W x (x+ = +-W x). So, with alpha(W) the
//! largest real part and r(W) the largest modulus of W's eigenvalues:
//!
//! ```text
//! continuous MONE:  c <= min(1, 1 - alpha(W))       (Psi = id, Psi = 0)
//! continuous CONE:  c <= min(1, 1 - max(alpha(W), alpha(-W)))
//! discrete (both):  rho >= r(W)
//! ```
//!
//! The continuous MONE LMIs themselves give more (a theorem of this crate): **every
//! eigenvalue z of W has Re z + |z| <= 2 (1 - c)**, so c <= 1 - max_z (Re z + |z|) / 2, which
//! is the bound above for real eigenvalues and sharper for complex ones.
//!
//! *Proof.* Let fr_cts_mone hold with (P, Q) at c, lambda = 2 (1 - c), and let W u = z u
//! (u complex). For real omega put g = 1 / (i omega + lambda / 2) and v = [g u; u]. Then
//!
//! ```text
//! v^* LMI v = (2 Re g - lambda |g|^2) u^* P u + conj(g) (W u)^* Q u + g u^* Q W u - 2 u^* Q u,
//! ```
//!
//! where 2 Re g - lambda |g|^2 = 0 and (W u)^* Q u = conj(z) u^* Q u (W is
//! real); so 2 Re(g z) u^* Q u - 2 u^* Q u <= 0, i.e. Re(g z) <= 1, for every g on the
//! circle {1 / (i omega + lambda / 2)} = {(1 + e^{i theta}) / lambda} (0 excluded, a limit).
//! The largest Re((1 + e^{i theta}) z) over theta is Re z + |z|. For h_cts_mone take
//! v = [g W u; u]: the P terms cancel in the same way (the factor (W u)^* P (W u)), leaving
//! the same inequality. With Q fixed this inequality for every u (not only eigenvectors) is
//! the frequency condition of the Kalman-Yakubovich-Popov lemma, which the Hopfield route of
//! (`hopfield.rs`, `riccati.rs`) uses to solve for P.
//!
//! [`rate_bound`] computes it; [`search`] reports it beside the rate found (the gap between
//! them bounds how far from the sharpest rate the search can be: zero for symmetric W, where
//! the paper's Proposition attains it) and skips the search when it already rules contraction
//! out (status [`SearchStatus::RuledOut`]), e.g. every discrete-time condition for a W of
//! spectral radius above 1.
//!
//! In each case the condition holds for some (P, Q) iff ||Q^{1/2} W Q^{-1/2}|| <= rho
//! (resp. 1 - c) for some diagonal Q > 0. mu(W)^2 is the smallest lambda with
//! lambda Q - W^T Q W >= 0: a generalized eigenvalue problem in q alone (n unknowns
//! instead of n (n + 1) / 2 + n), solved by the same method. [`search`] uses this
//! reduction; [`search_lmi`] solves the CONE LMIs themselves, which the tests compare.
//!
//! # The Hopfield MONE conditions: the firing-rate ones of the same W
//!
//! For invertible W, h_cts_mone (h_disc_mone) holds for W with (W^-T P W^-1, Q) iff
//! fr_cts_mone (fr_disc_mone) holds for W with (P, Q), at the same rate (a theorem of this
//! crate, proven in `hopfield.rs`); [`search_conditions`] searches the firing-rate condition
//! once and maps its certificate, with the duality to W^T as the fallback for singular W.
//!
//! # The damped firing-rate iteration
//!
//! [`damped_iteration`] certifies x <- (1 - a) x + a Psi(W x + b) itself (`damped.rs`).

pub(crate) mod centers;
mod damped;
mod hopfield;
pub(crate) mod lmi;
mod riccati;

use std::time::Instant;

use faer::{Mat, MatRef};
use serde::Serialize;

pub use centers::CentersStatus as SearchStatus;
pub use damped::{damped_iteration, damped_report, largest_damped_step, DampedCertificate};

use crate::certificates::{Certificate, LmiReport, Model, Nonlinearity, Time};
use crate::error::{Error, Result};

/// Continuous time (rate c) or discrete time (factor rho): the columns of Table I.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Domain {
    /// x' = -x + Psi(W x + b) (firing rate) or x' = -x + W Psi(x) + b (Hopfield).
    Continuous,
    /// x+ = Psi(W x + b) or x+ = W Psi(x) + b.
    Discrete,
}

/// One condition of Table I, without its rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Condition {
    /// Firing-rate or Hopfield.
    pub model: Model,
    /// CONE or MONE.
    pub nonlinearity: Nonlinearity,
    /// Continuous (rate c) or discrete (factor rho).
    pub time: Domain,
}

impl Condition {
    /// The eight conditions, in the order of their names in [`Condition::name`].
    pub fn all() -> Vec<Condition> {
        let mut v = Vec::new();
        for model in [Model::FiringRate, Model::Hopfield] {
            for time in [Domain::Continuous, Domain::Discrete] {
                for nonlinearity in [Nonlinearity::Mone, Nonlinearity::Cone] {
                    v.push(Condition {
                        model,
                        nonlinearity,
                        time,
                    });
                }
            }
        }
        v
    }

    /// The paper's label: fr_cts_mone, fr_cts_cone, fr_disc_mone, ..., h_disc_cone.
    pub fn name(&self) -> &'static str {
        use Domain::*;
        use Model::*;
        use Nonlinearity::*;
        match (self.model, self.time, self.nonlinearity) {
            (FiringRate, Continuous, Mone) => "fr_cts_mone",
            (FiringRate, Continuous, Cone) => "fr_cts_cone",
            (FiringRate, Discrete, Mone) => "fr_disc_mone",
            (FiringRate, Discrete, Cone) => "fr_disc_cone",
            (Hopfield, Continuous, Mone) => "h_cts_mone",
            (Hopfield, Continuous, Cone) => "h_cts_cone",
            (Hopfield, Discrete, Mone) => "h_disc_mone",
            (Hopfield, Discrete, Cone) => "h_disc_cone",
        }
    }

    /// The condition of a label ([`Condition::name`]); the error lists the labels.
    pub fn parse(label: &str) -> Result<Condition> {
        Condition::all()
            .into_iter()
            .find(|c| c.name() == label)
            .ok_or_else(|| {
                let names: Vec<&str> = Condition::all().iter().map(|c| c.name()).collect();
                Error::Config {
                    field: "condition",
                    reason: format!("unknown `{label}` (expected one of {})", names.join(", ")),
                }
            })
    }

    /// The certificate at generalized eigenvalue lambda (2 (1 - c) or rho^2).
    pub(super) fn at(&self, lambda: f64) -> Certificate {
        Certificate {
            model: self.model,
            nonlinearity: self.nonlinearity,
            time: match self.time {
                Domain::Continuous => Time::Continuous {
                    c: self.rate(lambda),
                },
                Domain::Discrete => Time::Discrete {
                    rho: self.rate(lambda),
                },
            },
        }
    }

    /// The rate (c) or factor (rho) of lambda.
    pub(super) fn rate(&self, lambda: f64) -> f64 {
        match self.time {
            Domain::Continuous => 1.0 - 0.5 * lambda,
            Domain::Discrete => lambda.max(0.0).sqrt(),
        }
    }

    /// Whether a rate means contraction (c > 0, rho < 1).
    pub(super) fn contracting(&self, rate: f64) -> bool {
        match self.time {
            Domain::Continuous => rate > 0.0,
            Domain::Discrete => rate < 1.0,
        }
    }
}

/// Tolerances of a search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchConfig {
    /// Stop when lambda_k - lambda_min(x_k) <= tol lambda (lambda = 2 (1 - c) or rho^2).
    /// The distance to the optimum is larger than that gap: 1e-4 gave rates within 4e-4
    /// of a 1e-6 search on n = 32, 1e-3 within 5e-3.
    pub tol: f64,
    /// Newton steps in all, per condition.
    pub max_newton: usize,
}

impl Default for SearchConfig {
    fn default() -> Self {
        SearchConfig {
            tol: 1e-4,
            max_newton: 400,
        }
    }
}

/// A certificate found and re-checked.
#[derive(Debug, Clone)]
pub struct Found {
    /// The certificate (with its rate) that holds.
    pub certificate: Certificate,
    /// P (n x n, positive definite).
    pub p: Mat<f64>,
    /// The diagonal of Q (positive).
    pub q: Vec<f64>,
    /// The exact check: largest eigenvalue of the LMI (< 0) and its norm.
    pub report: LmiReport,
}

/// The outcome of one condition's search.
#[derive(Debug, Clone)]
pub struct SearchResult {
    /// Which condition.
    pub condition: Condition,
    /// The sharpest rate c (continuous) or factor rho (discrete) the search reached; it
    /// means contraction only when `certified` is Some.
    pub best_rate: f64,
    /// The certificate, re-checked exactly; None when the best rate is not contracting or
    /// the check failed.
    pub certified: Option<Found>,
    /// The spectral bound no certificate of this condition can beat ([`rate_bound`]).
    pub rate_bound: f64,
    /// Whether the method of centers converged (or the bound ruled contraction out).
    pub status: SearchStatus,
    /// Newton steps.
    pub newton_steps: usize,
    /// Wall time of the search, seconds.
    pub seconds: f64,
}

impl SearchResult {
    /// The certified rate, if any.
    pub fn certified_rate(&self) -> Option<f64> {
        self.certified.as_ref().map(|f| match f.certificate.time {
            Time::Continuous { c } => c,
            Time::Discrete { rho } => rho,
        })
    }
}

/// mu(W) = inf ||D^{1/2} W D^{-1/2}||_2 over positive diagonal D, with the D reached.
#[derive(Debug, Clone)]
pub struct Scaling {
    /// A value of ||D^{1/2} W D^{-1/2}||_2 at which the scaling below is strictly feasible
    /// (within the tolerance of the infimum).
    pub mu: f64,
    /// The diagonal of D (max 1).
    pub d: Vec<f64>,
    /// Whether the method of centers converged.
    pub status: SearchStatus,
    /// Newton steps.
    pub newton_steps: usize,
}

fn check_w(w: MatRef<'_, f64>) -> Result<usize> {
    let n = w.nrows();
    if n == 0 || w.ncols() != n {
        return Err(Error::Shape {
            what: "certificate search: W",
            expected: "a non-empty square matrix".into(),
            actual: vec![w.nrows(), w.ncols()],
        });
    }
    if !w.col_iter().all(|c| c.iter().all(|v| v.is_finite())) {
        return Err(Error::NonFinite {
            what: "certificate search: W",
        });
    }
    Ok(n)
}

/// The best diagonal scaling of W (see the module docs).
pub fn diagonal_scaling(w: MatRef<'_, f64>, cfg: &SearchConfig) -> Result<Scaling> {
    let n = check_w(w)?;
    let c = lmi::scaling_problem(w).solve(&vec![0.5; n], cfg.tol, cfg.max_newton)?;
    // Strictly inside: S > 0 on (lambda_min, lambda_level].
    let lambda = midpoint(c.lambda_min, c.lambda_level);
    Ok(Scaling {
        mu: lambda.max(0.0).sqrt(),
        d: c.q,
        status: c.status,
        newton_steps: c.newton_steps,
    })
}

fn midpoint(lo: f64, hi: f64) -> f64 {
    lo + 0.5 * (hi - lo)
}

/// The proof of `cert` with (P, q) ([`crate::certificates::definite`]): Some when it is
/// proven.
fn recheck(
    w: MatRef<'_, f64>,
    cert: Certificate,
    p: Mat<f64>,
    q: Vec<f64>,
) -> Result<Option<Found>> {
    if !q.iter().all(|&v| v > 0.0) || p.llt(faer::Side::Lower).is_err() {
        return Ok(None);
    }
    let report = cert.evaluate(w, p.as_ref(), &q)?;
    Ok(report.certified().then_some(Found {
        certificate: cert,
        p,
        q,
        report,
    }))
}

/// The best rate any certificate of `condition` could prove for W (module docs, "A bound
/// no certificate can beat"): an upper bound on c, a lower bound on rho.
pub fn rate_bound(w: MatRef<'_, f64>, condition: Condition) -> Result<f64> {
    Ok(Spectrum::of(w)?.rate_bound(condition))
}

/// W's eigenvalues as (Re z, |z|): computed once for the bounds of all conditions.
struct Spectrum(Vec<(f64, f64)>);

impl Spectrum {
    fn of(w: MatRef<'_, f64>) -> Result<Spectrum> {
        check_w(w)?;
        let e = w
            .eigenvalues()
            .map_err(|e| Error::LinAlg(format!("eigenvalues of W: {e:?}")))?;
        Ok(Spectrum(e.iter().map(|z| (z.re, z.norm())).collect()))
    }

    /// [`rate_bound`] of `condition`.
    fn rate_bound(&self, condition: Condition) -> f64 {
        let e = &self.0;
        let alpha = e.iter().map(|z| z.0).fold(f64::NEG_INFINITY, f64::max);
        let alpha_neg = e.iter().map(|z| -z.0).fold(f64::NEG_INFINITY, f64::max);
        let radius = e.iter().map(|z| z.1).fold(0.0, f64::max);
        match (condition.time, condition.nonlinearity) {
            // Re z + |z| >= 2 max(Re z, 0): the linear bound and more (module docs).
            (Domain::Continuous, Nonlinearity::Mone) => {
                1.0 - 0.5 * e.iter().map(|z| z.0 + z.1).fold(0.0f64, f64::max)
            }
            (Domain::Continuous, Nonlinearity::Cone) => (1.0 - alpha.max(alpha_neg)).min(1.0),
            (Domain::Discrete, _) => radius,
        }
    }
}

/// A result for a condition the bound rules out.
fn ruled_out(condition: Condition, bound: f64, start: Instant) -> SearchResult {
    SearchResult {
        condition,
        best_rate: bound,
        certified: None,
        rate_bound: bound,
        status: SearchStatus::RuledOut,
        newton_steps: 0,
        seconds: start.elapsed().as_secs_f64(),
    }
}

/// Searches one condition, the CONE ones by the diagonal scaling of the module docs.
pub fn search(
    w: MatRef<'_, f64>,
    condition: Condition,
    cfg: &SearchConfig,
) -> Result<SearchResult> {
    let mut r = search_conditions(w, &[condition], cfg)?;
    Ok(r.remove(0))
}

/// The four CONE results from one scaling (module docs, "The CONE conditions").
fn cone_from_scaling(
    w: MatRef<'_, f64>,
    condition: Condition,
    s: &Scaling,
    rate_bound: f64,
    seconds: f64,
) -> Result<SearchResult> {
    let n = w.nrows();
    let mu = s.mu;
    let dm = Mat::<f64>::from_fn(n, n, |i, j| if i == j { s.d[i] } else { 0.0 });
    // sigma = ||D^{1/2} W D^{-1/2}|| <= mu: P of the discrete-time conditions is moved off
    // the boundary of their second block (P = Q, resp. rho^2 P = Q) by t in (sigma^2 / mu^2, 1).
    let sq: Vec<f64> = s.d.iter().map(|v| v.sqrt()).collect();
    let scaled = Mat::<f64>::from_fn(n, n, |i, j| sq[i] * w[(i, j)] / sq[j]);
    let sigma = centers::spectral_norm(scaled.as_ref())?;
    let t = if mu > 0.0 {
        0.5 * (1.0 + (sigma / mu).powi(2))
    } else {
        0.5
    };
    let (lambda, p) = match (condition.model, condition.time) {
        (Model::FiringRate, Domain::Discrete) => (mu * mu, &dm * t),
        (Model::Hopfield, Domain::Discrete) => (mu * mu, &dm * (1.0 / (t * mu * mu))),
        (Model::FiringRate, Domain::Continuous) => (2.0 * mu, &dm * mu),
        (Model::Hopfield, Domain::Continuous) => (2.0 * mu, &dm * (1.0 / mu)),
    };
    let best_rate = condition.rate(lambda);
    let certified = if condition.contracting(best_rate) && mu > 0.0 {
        recheck(w, condition.at(lambda), p, s.d.clone())?
    } else {
        None
    };
    Ok(SearchResult {
        condition,
        best_rate,
        certified,
        rate_bound,
        status: s.status,
        newton_steps: s.newton_steps,
        seconds,
    })
}

/// The start of a search: P = t I, q = 1/2 for the t in 1e-8 .. 1e4 (half decades) with the
/// smallest lambda_min. It is strictly feasible for every condition at a large enough lambda
/// when t ||W||^2 < 1/2 (the lambda-free diagonal blocks are Q, 2Q, Q - P, 2Q - P,
/// Q - W^T P W, 2Q - W^T P W or 2Q - a^2 P), and for the continuous-time ones at any t.
fn best_start(problem: &centers::Problem, n: usize, norm: f64) -> Result<Vec<f64>> {
    let start_at = |t: f64| {
        let mut x = Vec::with_capacity(n * (n + 1) / 2 + n);
        for i in 0..n {
            for j in i..n {
                x.push(if i == j { t } else { 0.0 });
            }
        }
        x.extend(std::iter::repeat_n(0.5, n));
        x
    };
    // Every second decade first, then the half decades around the best of those (lambda_min
    // of P = t I grows both ways from one t: P too small for lambda P to hold the
    // off-diagonal blocks, or too large for the Q blocks); 12 starts instead of 25.
    let mut best: Option<(f64, i32, Vec<f64>)> = None;
    let try_start = |e: i32, best: &mut Option<(f64, i32, Vec<f64>)>| -> Result<()> {
        let x = start_at(10f64.powf(e as f64 / 2.0));
        if let Some((_, lmin)) = problem.first_level(&x)? {
            if best.as_ref().is_none_or(|(b, _, _)| lmin < *b) {
                *best = Some((lmin, e, x));
            }
        }
        Ok(())
    };
    for e in (-16..=8).step_by(4) {
        try_start(e, &mut best)?;
    }
    if let Some((_, e0, _)) = best {
        for e in [e0 - 3, e0 - 2, e0 - 1, e0 + 1, e0 + 2, e0 + 3] {
            if (-16..=8).contains(&e) {
                try_start(e, &mut best)?;
            }
        }
    }
    Ok(best
        .map(|(_, _, x)| x)
        .unwrap_or_else(|| start_at(0.25 / norm.powi(2).max(1.0))))
}

/// A start for fr_cts_mone from its Riccati equation ([`riccati::firing_rate_cts_start`]):
/// q from balancing W ([`balanced_q`]), P between the equation's two solutions at the lowest
/// level of a ladder down from a level the balanced Q is sure to allow,
/// lambda_max(Sym(Ws)) + ||Ws||_2 >= max over the numerical range of Ws of Re z + |z|
/// (Ws = Q^{1/2} W Q^{-1/2}; the frequency inequality of the module docs). Some where the
/// problem's barrier finds the point feasible. Measured on 40 trained MNIST W(u): it starts
/// at lambda_min 0.55 to 1.5 (the optimum 0.24 to 0.8) where the best P = t I starts at 6 to
/// 82.
fn riccati_start(problem: &centers::Problem, w: MatRef<'_, f64>) -> Result<Option<Vec<f64>>> {
    let n = w.nrows();
    let q = balanced_q(w);
    let ws = Mat::<f64>::from_fn(n, n, |i, j| w[(i, j)] * (q[i] / q[j]).sqrt());
    let sym = Mat::<f64>::from_fn(n, n, |i, j| 0.5 * (ws[(i, j)] + ws[(j, i)]));
    let top = sym
        .self_adjoint_eigenvalues(faer::Side::Lower)
        .map_err(|e| Error::LinAlg(format!("eigenvalues: {e:?}")))?
        .iter()
        .cloned()
        .fold(f64::NEG_INFINITY, f64::max);
    let upper = top + centers::spectral_norm(ws.as_ref())?;
    // Slightly above: the equation has no stabilizing solution at the sharpest level itself.
    let Some((_, p)) = riccati::firing_rate_cts_start(w, &q, 1.01 * upper.max(1e-6), 0.5) else {
        return Ok(None);
    };
    let x = problem.pack(&p, &q);
    Ok(problem.level_of(&x)?.map(|_| x))
}

/// q = d^2 (max 1/2) for the diagonal d that balances W (Osborne's iteration: each unit's
/// row and column of D W D^-1 off the diagonal equal in 2-norm, 20 sweeps). The MONE rates
/// depend on Q through the numerical range of Q^{1/2} W Q^{-1/2} (the eigenvalue bound's
/// frequency inequality, module docs), which balancing shrinks: on 10 trained MNIST W(u) the
/// sharpest rate this Q allows was 1.1 to 2.1 times the optimum in lambda, Q = I's 3.4 to
/// 100 times (a probe).
fn balanced_q(w: MatRef<'_, f64>) -> Vec<f64> {
    let n = w.nrows();
    let mut d = vec![1.0f64; n];
    for _ in 0..20 {
        for i in 0..n {
            let (mut row, mut col) = (0.0, 0.0);
            for j in (0..n).filter(|&j| j != i) {
                row += (w[(i, j)] * d[i] / d[j]).powi(2);
                col += (w[(j, i)] * d[j] / d[i]).powi(2);
            }
            let f = (col / row).powf(0.25);
            if f.is_finite() && f > 0.0 {
                d[i] *= f;
            }
        }
    }
    let top = d.iter().map(|v| v * v).fold(0.0, f64::max);
    if !(top > 0.0 && top.is_finite()) {
        return vec![0.5; n];
    }
    d.iter().map(|v| 0.5 * v * v / top).collect()
}

/// What an exact check of a search's point says ([`with_margin`]).
enum Attempt<T> {
    /// It holds: the certificate.
    Holds(T),
    /// It fails: try again with more margin.
    Retry,
    /// More margin cannot help (the rate it would prove is no use).
    GiveUp,
}

/// Checks the point of `c` at the midpoint of (lambda_min, lambda_level) with `check`.
/// Near a rate that is not attained (W = 0: c -> 1 with P -> 0) the point can be too close
/// to the boundary for an f64 eigenvalue to resolve; then give up a little rate for margin:
/// a center at 1e-6, 1e-4, 1e-2 (relative) above lambda_min, checked again.
fn with_margin<T>(
    problem: &centers::Problem,
    c: &mut centers::Centers,
    mut check: impl FnMut(&centers::Centers, f64) -> Result<Attempt<T>>,
) -> Result<Option<T>> {
    for backoff in [0.0, 1e-6, 1e-4, 1e-2] {
        if backoff > 0.0 {
            let level = c.lambda_min + backoff * c.lambda_min.abs().max(1.0);
            *c = problem.recenter(c, level)?;
        }
        match check(c, midpoint(c.lambda_min, c.lambda_level))? {
            Attempt::Holds(t) => return Ok(Some(t)),
            Attempt::Retry => {}
            Attempt::GiveUp => return Ok(None),
        }
    }
    Ok(None)
}

/// Searches one condition by its own LMI (the CONE ones too: the reference for the
/// reduction).
pub fn search_lmi(
    w: MatRef<'_, f64>,
    condition: Condition,
    cfg: &SearchConfig,
) -> Result<SearchResult> {
    search_lmi_within(w, condition, cfg, &Spectrum::of(w)?)
}

/// [`search_lmi`] with W's spectrum already computed.
fn search_lmi_within(
    w: MatRef<'_, f64>,
    condition: Condition,
    cfg: &SearchConfig,
    spectrum: &Spectrum,
) -> Result<SearchResult> {
    let start = Instant::now();
    let n = check_w(w)?;
    let bound = spectrum.rate_bound(condition);
    if !condition.contracting(bound) {
        return Ok(ruled_out(condition, bound, start));
    }
    let norm = centers::spectral_norm(w)?;
    let problem = lmi::condition_problem(
        w,
        condition.model,
        condition.nonlinearity,
        condition.time,
        1e6,
    );
    let fr_cts_mone = (condition.model, condition.nonlinearity, condition.time)
        == (Model::FiringRate, Nonlinearity::Mone, Domain::Continuous);
    let x0 = match fr_cts_mone
        .then(|| riccati_start(&problem, w))
        .transpose()?
        .flatten()
    {
        Some(x) => x,
        None => best_start(&problem, n, norm)?,
    };
    let mut c = problem.solve(&x0, cfg.tol, cfg.max_newton)?;
    let lambda = midpoint(c.lambda_min, c.lambda_level);
    let best_rate = condition.rate(lambda);
    let mut certified = None;
    if condition.contracting(best_rate) {
        certified = with_margin(&problem, &mut c, |c, lambda| {
            if !condition.contracting(condition.rate(lambda)) {
                return Ok(Attempt::GiveUp);
            }
            Ok(
                match recheck(w, condition.at(lambda), c.p.clone(), c.q.clone())? {
                    Some(found) => Attempt::Holds(found),
                    None => Attempt::Retry,
                },
            )
        })?;
    }
    Ok(SearchResult {
        condition,
        best_rate,
        certified,
        rate_bound: bound,
        status: c.status,
        newton_steps: c.newton_steps,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Searches every condition in `conditions`: the CONE ones share one scaling, and each
/// Hopfield MONE condition is mapped from the firing-rate one of the same domain (searched
/// once, module docs).
pub fn search_conditions(
    w: MatRef<'_, f64>,
    conditions: &[Condition],
    cfg: &SearchConfig,
) -> Result<Vec<SearchResult>> {
    // The eigenvalues behind every condition's bound, once.
    let spectrum = Spectrum::of(w)?;
    let mut scaling: Option<(Scaling, f64)> = None;
    // The firing-rate MONE results, continuous and discrete, once searched.
    let mut firing_rate: [Option<SearchResult>; 2] = [None, None];
    let slot = |time: Domain| match time {
        Domain::Continuous => 0,
        Domain::Discrete => 1,
    };
    let mut out = Vec::with_capacity(conditions.len());
    for &condition in conditions {
        let start = Instant::now();
        out.push(match (condition.nonlinearity, condition.model) {
            (Nonlinearity::Mone, model) => {
                let k = slot(condition.time);
                let fresh = firing_rate[k].is_none();
                if fresh {
                    let fr = Condition {
                        model: Model::FiringRate,
                        ..condition
                    };
                    firing_rate[k] = Some(search_lmi_within(w, fr, cfg, &spectrum)?);
                }
                let fr = firing_rate[k].as_ref().expect("set above");
                match model {
                    Model::FiringRate => fr.clone(),
                    Model::Hopfield => {
                        match hopfield::by_conjugacy(w, condition, fr, start)? {
                            // Searched for this condition alone: the search is its cost too.
                            Some(h) if fresh => SearchResult {
                                newton_steps: h.newton_steps + fr.newton_steps,
                                ..h
                            },
                            Some(h) => h,
                            None => hopfield::by_duality(w, condition, cfg)?,
                        }
                    }
                }
            }
            (Nonlinearity::Cone, _) => {
                let bound = spectrum.rate_bound(condition);
                if !condition.contracting(bound) {
                    ruled_out(condition, bound, start)
                } else {
                    if scaling.is_none() {
                        let s = diagonal_scaling(w, cfg)?;
                        scaling = Some((s, start.elapsed().as_secs_f64()));
                    }
                    let (s, secs) = scaling.as_ref().expect("set above");
                    cone_from_scaling(w, condition, s, bound, *secs)?
                }
            }
        });
    }
    Ok(out)
}
