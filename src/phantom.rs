//! Cheap backward passes with error bounds: the Jacobian-free gradient and the phantom
//! gradient, for layers whose iteration a certificate proves contracting.
//!
//! # The approximations
//!
//! The implicit gradient of x* = Psi(W x* + b) needs the adjoint u* of
//! (I - A) u = g, A = W^T J, J = diag Psi'(W x* + b) (see [`crate::implicit`]); W and b then
//! receive (J u) x*^T and J u. The phantom gradient (Geng et al. 2021) backpropagates
//! through k damped steps x <- (1 - l) x + l Psi(W x + b) started at x*; at the equilibrium
//! every step has the Jacobian M = (1 - l) I + l J W and the parameter derivative l df/dtheta,
//! so what reaches the parameters is df/dtheta^T u_k with
//!
//! ```text
//! u_k = l sum_{i<k} (M^T)^i g,   that is   u_0 = 0,  u_{i+1} = (1 - l) u_i + l (g + A u_i).
//! ```
//!
//! The Jacobian-free gradient (Fung et al. 2022) is k = 1, l = 1: u = g, (I - A)^-1 replaced
//! by I. Here both are computed as that recursion, on host slices in f64, with J evaluated at
//! the computed equilibrium (as the implicit gradient is): no autograd graph is kept, and
//! the cost is k products with W^T per sample.
//!
//! # The a-priori bound (exact arithmetic)
//!
//! The implicit adjoint is u* = l sum_{i>=0} (M^T)^i g (the series converges, see below), so
//!
//! ```text
//! u* - u_k = (M^T)^k u*,   ||u* - u_k||_* <= theta^k ||u*||_*,   theta = ||M^T||_* = ||M||_P,
//! ```
//!
//! in the dual norm ||u||_* = ||r^-T u||_2 of the certificate's metric P = r^T r (the norm
//! of a matrix's transpose in ||.||_* is that of the matrix in ||.||_P). The certificate
//! proves ||(1 - a) I + a J W||_P <= gamma for its step a; since M = (1 - l/a) I +
//! (l/a) ((1 - a) I + a J W), the triangle inequality gives
//!
//! ```text
//! theta <= |1 - l/a| + (l/a) gamma,
//! ```
//!
//! which is gamma at l = a and 1 - l (1 - gamma) below it. So with the certificate's own step
//! (l = 1 for the discrete-time parameterization, where a = 1 and gamma = rho) the relative
//! error of the phantom adjoint is at most gamma^k, and that of the Jacobian-free one at most
//! gamma (equivalently ||u* - g||_* <= gamma / (1 - gamma) ||g||_*, the issue's form, from
//! ||u*||_* <= ||g||_* / (1 - gamma)). The bound is tight: W = rho I with every
//! pre-activation positive gives u* - u_k = rho^k u* exactly (tests/approximate_gradients.rs).
//! [`apriori_bound`] evaluates it (rounded up); it ignores the rounding of the k steps and
//! is reported as "a-priori".
//!
//! # The reported bound (proven for the u used)
//!
//! After the k steps, u is rounded to the model's dtype and the certified adjoint's
//! a-posteriori theorem (`solver::verify`, module docs) is applied to that u: with T'(u) =
//! (1 - a) u + a (g + A u), ||u - u*||_* <= ||T'(u) - u||_* / (1 - gamma), evaluated in f64
//! with every rounding bounded. This bound, relative to ||u||_*, is what each sample reports
//! (`SolveStats::error_bound` of the layer's [`crate::AdjointReport`]): it holds for the
//! numbers really used, whatever k and l. The graph layer's U = G + A^T (J . U) W is the same
//! with W^T replaced by the adjoint map and the norm ||U r^-1||_F (`graph/implicit.rs`).

use serde::{Deserialize, Serialize};

use crate::certificates::enclosure::inflate;
use crate::error::{Error, Result};

/// Steps and damping of the phantom gradient (`gradient = "phantom"`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhantomConfig {
    /// The number k of damped steps unrolled from the equilibrium.
    pub steps: usize,
    /// The damping l in (0, 1] of each step.
    pub damping: f64,
}

impl Default for PhantomConfig {
    fn default() -> Self {
        PhantomConfig {
            steps: 5,
            damping: 1.0,
        }
    }
}

impl PhantomConfig {
    /// The Jacobian-free gradient: one undamped step (u = g).
    pub const JACOBIAN_FREE: PhantomConfig = PhantomConfig {
        steps: 1,
        damping: 1.0,
    };

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if self.steps == 0 {
            return Err(Error::Config {
                field: "phantom.steps",
                reason: "must be at least 1 (one step is the Jacobian-free gradient)".into(),
            });
        }
        if !(self.damping > 0.0 && self.damping <= 1.0) {
            return Err(Error::Config {
                field: "phantom.damping",
                reason: format!("{} is outside (0, 1]", self.damping),
            });
        }
        Ok(())
    }
}

/// An upper bound of theta = ||(1 - l) I + l J W||_P from a certificate's step `a` and factor
/// `gamma` (module docs), rounded up; infinity without a certificate (a non-finite or
/// non-positive step).
pub fn damped_factor(a: f64, gamma: f64, damping: f64) -> f64 {
    if !(a > 0.0 && a.is_finite() && gamma.is_finite() && gamma >= 0.0) {
        return f64::INFINITY;
    }
    if damping == a {
        return gamma;
    }
    let t = damping / a;
    // Each of the four operations rounds once.
    inflate((1.0 - t).abs() + inflate(t, 1) * gamma, 4)
}

/// The a-priori bound theta^k on ||u* - u_k||_* / ||u*||_* of the phantom adjoint after `k`
/// steps with damping `l` (module docs), rounded up; exact arithmetic in the k steps.
pub fn apriori_bound(a: f64, gamma: f64, cfg: &PhantomConfig) -> f64 {
    let theta = damped_factor(a, gamma, cfg.damping);
    if !theta.is_finite() {
        return f64::INFINITY;
    }
    let k = cfg.steps.min(i32::MAX as usize);
    if k == 1 {
        return theta;
    }
    // powi takes at most 2 log2(k) + 1 products, each rounding once.
    inflate(
        theta.powi(k as i32),
        2 * (usize::BITS - k.leading_zeros()) as usize + 1,
    )
}

/// The phantom adjoint u_k of each sample (module docs) on host slices: `w` [bs, n, n]
/// row-major, `j` and `g` [bs, n]; u_{i+1} = (1 - l) u_i + l (g + W^T (J u_i)) from u_0 = 0.
pub(crate) fn adjoint_samples(
    w: &[f64],
    j: &[f64],
    g: &[f64],
    (bs, n): (usize, usize),
    cfg: &PhantomConfig,
) -> Vec<f64> {
    use rayon::prelude::*;
    let l = cfg.damping;
    let mut u = vec![0.0; bs * n];
    u.par_chunks_mut(n.max(1)).enumerate().for_each(|(s, us)| {
        let (ws, js, gs) = (
            &w[s * n * n..(s + 1) * n * n],
            &j[s * n..(s + 1) * n],
            &g[s * n..(s + 1) * n],
        );
        let mut v = vec![0.0; n];
        let mut f = vec![0.0; n];
        for _ in 0..cfg.steps {
            for k in 0..n {
                v[k] = js[k] * us[k];
            }
            f.copy_from_slice(gs);
            // f += W^T v, row by row of W (contiguous).
            for k in 0..n {
                let vk = v[k];
                if vk != 0.0 {
                    for (fi, wki) in f.iter_mut().zip(&ws[k * n..(k + 1) * n]) {
                        *fi += wki * vk;
                    }
                }
            }
            for (ui, fi) in us.iter_mut().zip(&f) {
                *ui = if l == 1.0 {
                    *fi
                } else {
                    (1.0 - l) * *ui + l * fi
                };
            }
        }
    });
    u
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_damped_factor_is_the_certificates_at_its_step_and_interpolates_below_it() {
        assert_eq!(damped_factor(1.0, 0.9, 1.0), 0.9);
        let below = damped_factor(1.0, 0.9, 0.5);
        assert!((0.95..0.95 + 1e-14).contains(&below), "{below}");
        // Above the certified step: |1 - 2| + 2 * 0.5 = 2 (no contraction proven).
        let above = damped_factor(0.5, 0.5, 1.0);
        assert!((2.0..2.0 + 1e-14).contains(&above), "{above}");
        assert_eq!(damped_factor(f64::NAN, 0.5, 1.0), f64::INFINITY);
        let b = apriori_bound(
            1.0,
            0.5,
            &PhantomConfig {
                steps: 10,
                damping: 1.0,
            },
        );
        assert!(b >= 0.5f64.powi(10) && b < 0.5f64.powi(10) * (1.0 + 1e-14));
    }

    #[test]
    fn phantom_settings_are_checked_by_name() {
        let e = PhantomConfig {
            steps: 0,
            damping: 1.0,
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("phantom.steps"), "{e}");
        for d in [0.0, -0.5, 1.5, f64::NAN] {
            let e = PhantomConfig {
                steps: 3,
                damping: d,
            }
            .validate()
            .unwrap_err();
            assert!(e.to_string().contains("phantom.damping"), "{e}");
        }
        assert!(PhantomConfig::JACOBIAN_FREE.validate().is_ok());
    }

    #[test]
    fn one_undamped_step_is_the_jacobian_free_adjoint_and_many_reach_the_solve() {
        // n = 2, one sample: W = [[0.5, 0.2], [0.1, 0.3]], J = [1, 0.5].
        let w = [0.5, 0.2, 0.1, 0.3];
        let (j, g) = ([1.0, 0.5], [1.0, -2.0]);
        let u1 = adjoint_samples(&w, &j, &g, (1, 2), &PhantomConfig::JACOBIAN_FREE);
        assert_eq!(u1, g.to_vec());
        // The exact adjoint: (I - W^T J) u = g.
        let a = [[1.0 - 0.5, -0.1 * 0.5], [-0.2, 1.0 - 0.3 * 0.5]];
        let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
        let exact = [
            (a[1][1] * g[0] - a[0][1] * g[1]) / det,
            (a[0][0] * g[1] - a[1][0] * g[0]) / det,
        ];
        let u = adjoint_samples(
            &w,
            &j,
            &g,
            (1, 2),
            &PhantomConfig {
                steps: 200,
                damping: 0.7,
            },
        );
        for i in 0..2 {
            assert!((u[i] - exact[i]).abs() < 1e-12, "{u:?} vs {exact:?}");
        }
    }
}
