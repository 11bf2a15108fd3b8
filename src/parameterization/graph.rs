//! The continuous-time parameterization for graphs: every value of the free variables gives
//! a W that satisfies the two conditions of the paper's Theorem "Contraction of Graph FRNN",
//! the continuous-time MONE certificate (eq. fr_cts_mone) with rate c, P and diagonal Q,
//! *and* P Q^-1 P <= 4 (1 - c) P, so that the graph FRNN X' = -X + Psi(W X A + B U)
//! contracts for every symmetric A with spectrum in [0, 1] (see [`crate::graph`]).
//!
//! # The map
//!
//! Free variables d in R^m and Z, Y, K in R^{m x m}. With
//!
//! ```text
//! S = (I + M)^-1 (I - M),  M = Z^T Z + eps I + Y - Y^T    (Cayley: ||S||_2 < 1)
//! T = 2 X (I + X^T X)^-1,  X = I + K                       (||T||_2 <= 1)
//! q = map(d) > 0,  Q = diag(q^-2)
//! r = 2 sqrt(1 - c) T diag(q^-1),   P = r^T r
//! W = 2 sqrt(1 - c) diag(q) S r - diag(q^2) r^T r
//! ```
//!
//! Every step is smooth and bounded (I + M and I + X^T X are invertible for all values; the
//! singular values of T are 2 s / (1 + s^2) <= 1 for those s of X).
//!
//! # Theorem
//!
//! Let c in [0, 1).
//! 1. For all d, Z, Y, K, the W above satisfies fr_cts_mone with rate c and (P, Q), and
//!    P <= 4 (1 - c) Q, which is P Q^-1 P <= 4 (1 - c) P; P > 0 whenever X is invertible.
//! 2. Conversely, let (W, P, Q) satisfy fr_cts_mone with rate c, P > 0 and P <= 4 (1 - c) Q.
//!    Then W = 2 sqrt(1 - c) diag(q) S r - diag(q^2) r^T r for q = diag(Q)^-1/2, some T with
//!    ||T||_2 <= 1 (which the map reaches) and some S with ||S||_2 <= 1; the map reaches it
//!    whenever S is one the Cayley form reaches (every S with ||S||_2 < 1 and I + S
//!    invertible, as eps -> 0), so its image is the whole set of such W up to that boundary.
//!
//! *Proof.* 1. With Q^-1/2 = diag(q), P + Q W = 2 sqrt(1 - c) Q^1/2 S r. The Schur complement
//! of fr_cts_mone on its (2, 2) block -2Q < 0 is -2 (1 - c) P + (P + W^T Q) (2Q)^-1
//! (P + Q W) = -2 (1 - c) r^T (I - S^T S) r <= 0. And P = 4 (1 - c) diag(q^-1) T^T T
//! diag(q^-1) <= 4 (1 - c) diag(q^-2) = 4 (1 - c) Q since T^T T <= I; for P > 0 this is
//! P^1/2 Q^-1 P^1/2 <= 4 (1 - c) I (the same eigenvalues as Q^-1/2 P Q^-1/2), i.e.
//! P Q^-1 P <= 4 (1 - c) P. P = r^T r is invertible iff T is, iff X is.
//! 2. Take r = P^1/2 and T = r diag(q) / (2 sqrt(1 - c)): ||T||_2^2 = ||Q^-1/2 P Q^-1/2||_2
//! / (4 (1 - c)) <= 1, and every T with ||T||_2 <= 1 is 2 X (I + X^T X)^-1 for some X (same
//! singular vectors, s = (1 - sqrt(1 - t^2)) / t for singular values t in (0, 1]), so
//! K = X - I. The Schur complement above says ||(2Q)^-1/2 (P + Q W) r^-1||_2^2 <= 2 (1 - c),
//! i.e. S := Q^-1/2 (P + Q W) r^-1 / (2 sqrt(1 - c)) has ||S||_2 <= 1, and solving for W
//! gives the form above. QED.
//!
//! With `margin` = m > 0 the map is built at rate c + m: the Schur complement above is then
//! at most -2 m P and P <= 4 (1 - c) Q - 4 m Q, both strict, at the configured rate c.
//!
//! The continuous-time parameterization ([`super::synaptic_matrix`]) is the same with a
//! symmetric R in place of r and no tie between R and q: its P need not satisfy
//! P <= 4 (1 - c) Q, which is why graphs have their own.

use candle_core::Tensor;

use crate::backend::Backend;
use crate::error::Result;
use crate::linalg::{batched_eye, batched_solve_on};
use crate::parameterization::{check_d, check_matrices, diagonal, ParamConfig, Synaptic};

/// The continuous-time graph parameterization at rate `c` ([`ParamConfig::c`], which must be
/// positive: the certified step needs it).
#[derive(Debug, Clone, Copy)]
pub struct GraphContinuous(pub ParamConfig);

impl super::Parameterization for GraphContinuous {
    fn config(&self) -> &ParamConfig {
        &self.0
    }

    fn matrix_names(&self) -> &'static [&'static str] {
        &["z", "y", "k"]
    }

    fn synaptic(&self, d: Option<&Tensor>, mats: &[Tensor], backend: Backend) -> Result<Synaptic> {
        let [z, y, k] = mats else {
            return Err(super::wrong_count(self, mats.len()));
        };
        let free = GraphFreeVariables {
            d: super::need_diagonal(d)?.clone(),
            z: z.clone(),
            y: y.clone(),
            k: k.clone(),
        };
        graph_synaptic_on(&free, &self.0, backend)
    }

    fn guarantee(&self) -> super::Guarantee {
        super::Guarantee::Rate(self.0.c)
    }

    fn validate(&self) -> Result<()> {
        super::check_rate_margin(&self.0)
    }

    fn label(&self) -> String {
        format!("fr_cts_mone, c = {}, with P <= 4 (1 - c) Q", self.0.c)
    }

    /// P <= 4 (1 - c) Q (module docs).
    fn metric_bound(&self) -> Option<f64> {
        Some(4.0 * (1.0 - self.0.c))
    }
}

/// The free variables of a graph W for a batch: d [B, m], Z, Y, K [B, m, m].
#[derive(Debug, Clone)]
pub struct GraphFreeVariables {
    /// Pre-image of the positive diagonal q (Q = diag(q^-2)).
    pub d: Tensor,
    /// Symmetric part of M: Z^T Z.
    pub z: Tensor,
    /// Skew part of M: Y - Y^T.
    pub y: Tensor,
    /// X = I + K, which makes T and so P's factor.
    pub k: Tensor,
}

/// Maps free variables to a W satisfying the conditions of Theorem "Contraction of Graph
/// FRNN" with rate `cfg.c` (module docs), with its certificate (r with P = r^T r, q with
/// Q = diag(q^-2)). Candle tensor ops: any device, differentiable in all outputs.
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use contractive_deq::parameterization::{graph_synaptic, GraphFreeVariables, ParamConfig};
/// let dev = Device::Cpu;
/// let free = GraphFreeVariables {
///     d: Tensor::zeros((1, 4), DType::F64, &dev)?,
///     z: Tensor::randn(0.0, 1.0, (1, 4, 4), &dev)?,
///     y: Tensor::randn(0.0, 1.0, (1, 4, 4), &dev)?,
///     k: Tensor::randn(0.0, 1.0, (1, 4, 4), &dev)?,
/// };
/// let syn = graph_synaptic(&free, &ParamConfig { c: 0.1, ..Default::default() })?;
/// assert_eq!(syn.w.dims(), &[1, 4, 4]);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
pub fn graph_synaptic(free: &GraphFreeVariables, cfg: &ParamConfig) -> Result<Synaptic> {
    graph_synaptic_on(free, cfg, Backend::default())
}

/// [`graph_synaptic`] with its solves on `backend`.
pub(crate) fn graph_synaptic_on(
    free: &GraphFreeVariables,
    cfg: &ParamConfig,
    backend: Backend,
) -> Result<Synaptic> {
    cfg.validate()?;
    let (b, n) = check_d(&free.d)?;
    check_matrices(
        &[
            ("free variable Z", &free.z),
            ("free variable Y", &free.y),
            ("free variable K", &free.k),
        ],
        (b, n),
        free.d.dtype(),
    )?;
    let eye = batched_eye(b, n, free.d.dtype(), free.d.device())?;
    let zt = free.z.transpose(1, 2)?;
    let m = ((zt.matmul(&free.z)? + (&eye * cfg.eps)?)? + (&free.y - free.y.transpose(1, 2)?)?)?;
    let s = batched_solve_on(&(&eye + &m)?, &(&eye - &m)?, backend)?;
    let x = (&eye + &free.k)?;
    let xt = x.transpose(1, 2)?.contiguous()?;
    // T = 2 X G^-1 = 2 (G^-1 X^T)^T with G = I + X^T X symmetric.
    let t = (batched_solve_on(&(&eye + xt.matmul(&x)?)?, &xt, backend)?.transpose(1, 2)? * 2.0)?;
    let q = diagonal(&free.d, cfg.diagonal)?;
    let k = 2.0 * (1.0 - cfg.construction_rate()).sqrt();
    let r = (t.broadcast_mul(&q.recip()?.unsqueeze(1)?)? * k)?;
    let qcol = q.unsqueeze(2)?;
    let first = (qcol.broadcast_mul(&s.matmul(&r)?)? * k)?;
    let second = qcol.sqr()?.broadcast_mul(&r.transpose(1, 2)?.matmul(&r)?)?;
    Ok(Synaptic {
        w: (first - second)?,
        r,
        q,
    })
}
