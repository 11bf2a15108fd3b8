//! The rules every solver path shares, the tensor-op solvers and the CPU host loops alike:
//! residuals, the per-sample stopping test, the Anderson mixing weights.

use candle_core::{DType, Tensor};

use super::config::SolverConfig;
use super::stats::SampleStatus;
use crate::error::{Error, Result};

/// Per-sample absolute residual ||fx - x|| and relative residual ||fx - x|| / max(||fx||, 1e-6),
/// on the host.
pub(crate) fn residuals(x: &Tensor, fx: &Tensor) -> candle_core::Result<(Vec<f64>, Vec<f64>)> {
    let num = (fx - x)?.to_dtype(DType::F64)?.sqr()?.sum(1)?.sqrt()?;
    let den = fx
        .to_dtype(DType::F64)?
        .sqr()?
        .sum(1)?
        .sqrt()?
        .maximum(1e-6)?;
    Ok((num.to_vec1::<f64>()?, (num / den)?.to_vec1::<f64>()?))
}

/// A sample whose absolute residual grows this many times past its first one is diverging.
const DIVERGENCE_GROWTH: f64 = 1e6;

/// One sample's stopping rules, applied after each evaluation of f by every solver path.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StopTest {
    best: f64,
    last_gain: usize,
    first_abs: f64,
}

impl StopTest {
    pub(crate) fn new() -> Self {
        StopTest {
            best: f64::INFINITY,
            last_gain: 0,
            first_abs: 0.0,
        }
    }

    /// How the sample ends at iteration `it` with absolute residual `abs` and relative
    /// residual `r`; None: it goes on.
    pub(crate) fn check(
        &mut self,
        it: usize,
        abs: f64,
        r: f64,
        cfg: &SolverConfig,
    ) -> Option<SampleStatus> {
        if it == 0 {
            self.first_abs = abs;
        }
        if !r.is_finite() || abs > DIVERGENCE_GROWTH * self.first_abs.max(1e-12) {
            Some(SampleStatus::Diverged)
        } else if r <= cfg.tol {
            Some(SampleStatus::Converged)
        } else if it == cfg.max_iter {
            Some(SampleStatus::MaxIter)
        } else {
            if r < self.best * (1.0 - 1e-3) {
                self.best = r;
                self.last_gain = it;
            }
            (cfg.stall_patience > 0 && it - self.last_gain >= cfg.stall_patience)
                .then_some(SampleStatus::Stalled)
        }
    }
}

#[allow(clippy::needless_range_loop)]
/// Solves H a = 1 (H symmetric positive semi-definite, k x k row-major, plus regularization)
/// and writes a / sum(a) into `w` (k); false when the system is singular or not finite.
/// `a` is scratch of at least k^2.
pub(crate) fn anderson_weights(
    h: &[f64],
    k: usize,
    lam: f64,
    a: &mut [f64],
    w: &mut [f64],
) -> bool {
    let trace: f64 = (0..k).map(|i| h[i * k + i]).sum();
    let reg = lam * trace / k as f64 + 1e-30;
    // (H + reg I) a = 1, by the crate's one pivoted elimination.
    let a = &mut a[..k * k];
    for i in 0..k {
        for j in 0..k {
            a[i * k + j] = h[i * k + j] + if i == j { reg } else { 0.0 };
        }
    }
    let w = &mut w[..k];
    w.fill(1.0);
    crate::cpu::small::solve_in_place(a, w, k);
    let sum: f64 = w.iter().sum();
    if !sum.is_finite() || sum.abs() < 1e-300 {
        return false;
    }
    for v in w.iter_mut() {
        *v /= sum;
    }
    w.iter().all(|v| v.is_finite())
}

/// The certified stopping rule of [`super::certified`] (the theorem is in its module docs),
/// the one rule of every certified iteration: image host loop (`solver/certified/host.rs`), tensor ops
/// (`solver::certified`), graph solve and adjoint (`graph::solve`). Judges a step of size
/// delta = ||x_k - x_{k-1}|| to an iterate of size ||x_k||, in the certificate's norm.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CertifiedRule {
    /// The contraction factor.
    pub gamma: f64,
    /// The relative tolerance.
    pub tol: f64,
}

/// What [`CertifiedRule::judge`] says about a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Verdict {
    /// A non-finite step or iterate.
    Diverged,
    /// The a-posteriori bound gamma / (1 - gamma) delta / ||x_k|| (0 for a zero step) meets
    /// the tolerance: stop.
    Stop(f64),
    /// Above the tolerance: iterate on.
    Continue(f64),
}

impl CertifiedRule {
    /// The verdict on a step of size `delta` to an iterate of size `size`.
    pub fn judge(&self, delta: f64, size: f64) -> Verdict {
        if !(delta.is_finite() && size.is_finite()) {
            return Verdict::Diverged;
        }
        let e = self.gamma / (1.0 - self.gamma) * delta;
        let bound = if delta == 0.0 { 0.0 } else { e / size };
        if e <= self.tol * size {
            Verdict::Stop(bound)
        } else {
            Verdict::Continue(bound)
        }
    }

    /// The a-priori iteration bound from the first step's size and the size at the stop.
    pub fn apriori(&self, delta1: f64, size: f64) -> f64 {
        apriori_steps(self.gamma, delta1, (1.0 - self.tol) * size, self.tol)
    }
}

/// The unit roundoff of `dtype`'s arithmetic (half the distance from 1 to the next number);
/// `None` for integer types.
pub fn unit_roundoff(dtype: DType) -> Option<f64> {
    Some(match dtype {
        DType::F64 => f64::EPSILON / 2.0,
        DType::F32 => f32::EPSILON as f64 / 2.0,
        DType::F16 => 2f64.powi(-11),
        DType::BF16 => 2f64.powi(-8),
        _ => return None,
    })
}

/// The smallest relative tolerance a certified solve at contraction factor `gamma` accepts
/// for iterates stored in `dtype`: u / (1 - gamma), u its unit roundoff.
///
/// Why: the proven bound of a returned iterate x is ||T(x) - x|| / (1 - gamma) over ||x||
/// (`solver::verify`), and the residual of a vector stored in working precision is,
/// generically, of the size of its own rounding, u ||x||: T(x) - x = (I - J)(x - x*) with
/// x - x* at least the distance from x* to the nearest stored vector. Below this floor a
/// tolerance is met only where x* happens to lie near stored numbers (measured in
/// docs/design.md "What certified means"), so it is refused when the layer is built rather
/// than left unmet at every solve.
pub fn tolerance_floor(dtype: DType, gamma: f64) -> f64 {
    match unit_roundoff(dtype) {
        Some(u) if gamma < 1.0 => u / (1.0 - gamma),
        _ => f64::INFINITY,
    }
}

/// The slot of a history ring of `m` rows (`len` filled, the oldest at `head`) that the next
/// row goes to: the next free one, or the oldest, which is dropped (Anderson's and
/// Broyden's host steps).
pub(crate) fn ring_push(head: &mut usize, len: &mut usize, m: usize) -> usize {
    if *len == m {
        let s = *head;
        *head = (*head + 1) % m;
        s
    } else {
        *len += 1;
        (*head + *len - 1) % m
    }
}

/// Refuses a certified tolerance `tol` (the config field `field`) below
/// [`tolerance_floor`]`(dtype, rho)`, naming the floor and the way out.
pub(crate) fn check_tolerance(field: &'static str, tol: f64, dtype: DType, rho: f64) -> Result<()> {
    let floor = tolerance_floor(dtype, rho);
    if tol < floor {
        return Err(Error::Config {
            field,
            reason: format!(
                "{tol:e} is below what {} iterates can be proven to meet at factor rho = {rho}: their rounding alone makes the proven bound about u / (1 - rho) = {floor:.2e}; use a tolerance of at least that, or a model in f64",
                dtype.as_str()
            ),
        });
    }
    Ok(())
}

/// The a-priori bound N of `solver::certified`'s module docs, from gamma, Delta_1 and a lower bound of ||x*||.
pub fn apriori_steps(gamma: f64, delta1: f64, xstar_lower: f64, tol: f64) -> f64 {
    if delta1 == 0.0 || gamma == 0.0 {
        return 1.0;
    }
    if !(xstar_lower > 0.0) {
        return f64::INFINITY;
    }
    let arg = tol * (1.0 - gamma) * xstar_lower / ((1.0 + tol) * delta1);
    if arg >= 1.0 {
        return 1.0;
    }
    (arg.ln() / gamma.ln()).ceil().max(1.0)
}
