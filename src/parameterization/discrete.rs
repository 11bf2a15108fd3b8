//! The discrete-time parameterization: every value of the free variables gives a W that
//! satisfies the discrete-time MONE firing-rate certificate (Table I, eq. fr_disc_mone)
//!
//! ```text
//! [ -rho^2 P   W^T Q  ]
//! [  Q W      P - 2Q  ]  <= 0
//! ```
//!
//! with a chosen factor rho in (0, 1), so that the map x -> Psi(W x + b) itself contracts
//! with factor rho in the norm ||x||_P = (x^T P x)^{1/2} (Theorem "Contractivity of FRNN and
//! HNN", discrete time) and plain forward iteration converges geometrically from any start.
//!
//! # The map
//!
//! Free variables: d in R^n, K, L in R^{n x n}. With X1 = I + K, X2 = L and
//!
//! ```text
//! G  = I + X1^T X1 + X2^T X2                (>= I: every solve below is well conditioned)
//! Kt = 2 X1 G^-1,   Lt = 2 G^-1 X2^T         (the two blocks of Omega = 2 X (I + X^T X)^-1)
//! q  = map(d) > 0,  D = diag(q^-1)
//! W  = 2 rho D^-1 Lt Kt D
//! P  = 2 D Kt^T Kt D = r^T r with r = sqrt(2) Kt D,    Q = D^2 = diag(q^-2)
//! ```
//!
//! Every step is smooth and bounded: G >= I, so ||G^-1|| <= 1; the singular values of
//! Omega = [Kt; Lt^T] are 2 s / (1 + s^2) <= 1 for the singular values s of X = [X1; X2];
//! hence ||Lt Kt|| <= 1 and ||W||_2 <= 2 rho cond(D) whatever the hypernetworks output. There
//! is no square root, no eigendecomposition and no bound to clip. At X = [I; 0] (the
//! hypernetworks' near-zero initialization) W = 0 and P = 2 D^2.
//!
//! # Theorem (soundness and completeness)
//!
//! Let rho in (0, 1) and q = e^d unbounded.
//! 1. For all d, K, L, the W above satisfies fr_disc_mone with factor rho and the P, Q above.
//!    P is positive definite whenever I + K is invertible.
//! 2. Conversely, every W that satisfies fr_disc_mone with factor rho for some P > 0 and
//!    diagonal Q > 0 with 2Q - P > 0 is reached by some d, K, L. Every W that satisfies it
//!    for some P > 0, diagonal Q > 0 at all (2Q - P only semidefinite) satisfies it with
//!    2Q - P > 0 at every factor rho' > rho, so the set reached at rho contains every W
//!    certified at any smaller factor: the image is the whole certified set up to its
//!    boundary.
//!
//! *Proof.* Write C = Kt^T Kt + Lt Lt^T = Omega^T Omega <= I (the singular values of Omega
//! are at most 1) and set K' = sqrt(2) Kt D, L' = sqrt(2) D Lt, so that P = K'^T K' and
//! Q W = D^2 2 rho D^-1 Lt Kt D = rho L' K'. Then 2Q - P = 2 D (I - Kt^T Kt) D >=
//! 2 D Lt Lt^T D = L' L'^T, and
//!
//! ```text
//! [ -rho^2 K'^T K'   rho K'^T L'^T ]     [ -rho^2 K'^T K'   rho K'^T L'^T ]
//! [  rho L' K'       P - 2Q        ]  <= [  rho L' K'       -L' L'^T      ] = -F F^T <= 0,
//! ```
//!
//! with F = [rho K'^T; -L'], which proves 1. P > 0 iff Kt is invertible, iff X1 is (G is).
//!
//! For 2., let (W, P, Q) satisfy the LMI with G0 = 2Q - P > 0. Its Schur complement on the
//! (2, 2) block is W^T Q G0^-1 Q W <= rho^2 P. Put D = Q^{1/2}, Pi = D^-1 P D^-1 / 2, so
//! 0 < Pi < I, and Kt0 = Pi^{1/2}, Lt0 = (I - Pi)^{1/2} (symmetric, Kt0^2 + Lt0^2 = I). Then
//! P = K0^T K0 and G0 = L0 L0^T with K0 = sqrt(2) Kt0 D, L0 = sqrt(2) D Lt0, and the Schur
//! complement reads ||L0^-1 Q W K0^-1||_2 <= rho, i.e. Q W = rho L0 S K0 with ||S||_2 <= 1
//! (Douglas' lemma, as in the paper's Theorem "Parameterization of weight matrices"). So
//! W = 2 rho D^-1 (Lt0 S) Kt0 D: this is the form above with Kt = Kt0, Lt = Lt0 S, and
//! [Kt; Lt^T] has norm at most 1 since Kt^T Kt + Lt Lt^T = Kt0^2 + Lt0 S S^T Lt0 <= I. Every
//! matrix Omega with ||Omega||_2 <= 1 is 2 X (I + X^T X)^-1 for some X (same singular
//! vectors, singular values s = (1 - sqrt(1 - w^2)) / w for w in (0, 1], s = 0 for w = 0), so
//! X1 = I + K, X2 = L and d = -log diag(D) = log q reach W. For the second sentence: if the
//! LMI holds at rho with (P, Q), then at rho' > rho with (P', Q) = ((1 - t) P, Q) and
//! 0 < t < 1 - rho^2 / rho'^2 the LMI matrix is the old one plus
//! diag(-(rho'^2 (1 - t) - rho^2) P, -t P) < 0, so it holds, and its (2, 2) block
//! (1 - t) P - 2Q is negative definite. QED.
//!
//! The certificates reached are exactly the pairs with Q = D^2 diagonal positive and
//! 0 <= P <= 2Q (P = 2 D Kt^T Kt D and Kt^T Kt <= I - Lt Lt^T <= I; conversely Kt = Pi^{1/2},
//! Lt = 0 reaches any such P, with W = 0), P positive definite when X1 is invertible.
//!
//! With the default soft bound on log q (`diagonal = { exp = { bound = 2 } }`) the image is
//! the subset whose Q has condition number at most e^{4 bound}; part 1 holds as stated.
//!
//! # Margin and metric floor (`margin` = m, `p_floor` = beta)
//!
//! Rounding W to f32 moves it by about 6e-8 ||W||: a W on the boundary of the certified set
//! may leave it. With 0 <= beta < 1 and 0 <= m < rho^2 / (1 + rho^2), put
//! rho_b = (rho^2 - m (1 + rho^2))^{1/2} and build
//!
//! ```text
//! W = 2 rho_b (1 - beta) D^-1 Lt Kt D,   P = 2 (1 - m) D ((1 - beta) Kt^T Kt + beta I) D,   Q = D^2.
//! ```
//!
//! *Claim.* The LMI at factor rho is at most -m diag(P_b, P_b) with P_b = P / (1 - m), and
//! P >= 2 (1 - m) beta Q, so cond(P) <= cond(Q) / beta.
//!
//! *Proof.* Stack K' = sqrt(2) [(1 - beta)^{1/2} Kt; beta^{1/2} I] D (2n x n) and
//! L' = sqrt(2) D [(1 - beta)^{1/2} Lt, 0] (n x 2n): P_b = K'^T K', Q W = rho_b L' K', and
//! 2Q - P_b = 2 (1 - beta) D (I - Kt^T Kt) D >= L' L'^T. The proof of part 1 holds word for
//! word (it never used K' square): the LMI at rho_b with (P_b, Q) is <= 0. At rho with
//! P = (1 - m) P_b the matrix is that one plus diag(-(rho^2 (1 - m) - rho_b^2) P_b, -m P_b),
//! and rho^2 (1 - m) - rho_b^2 = m. QED. With beta > 0 the factor r of P is its Cholesky
//! factor (computed in f64, no gradient); with beta = 0, r = (2 (1 - m))^{1/2} Kt D.
//!
//! Through the paper's Theorem "Reductions and duality of the certificates" (item
//! "discretization"), the same W also satisfies the continuous-time MONE certificate
//! (fr_cts_mone) with c = (1 - rho^2) / 2 and the same P, Q: a discrete-time model is also
//! S-contracting.

use candle_core::{DType, Device, Tensor};
use faer::Mat;

use crate::backend::Backend;
use crate::certificates::definite::cholesky;
use crate::error::{Error, Result};
use crate::linalg::{batched_eye, batched_solve_on};
use crate::parameterization::{check_d, check_matrices, diagonal, ParamConfig, Synaptic};

/// The discrete-time parameterization at factor `rho` ([`ParamConfig::rho`]).
#[derive(Debug, Clone, Copy)]
pub struct Discrete(pub ParamConfig);

impl super::Parameterization for Discrete {
    fn config(&self) -> &ParamConfig {
        &self.0
    }

    fn matrix_names(&self) -> &'static [&'static str] {
        &["k", "l"]
    }

    fn synaptic(&self, d: Option<&Tensor>, mats: &[Tensor], backend: Backend) -> Result<Synaptic> {
        let [k, l] = mats else {
            return Err(super::wrong_count(self, mats.len()));
        };
        let free = DiscreteFreeVariables {
            d: super::need_diagonal(d)?.clone(),
            k: k.clone(),
            l: l.clone(),
        };
        discrete_synaptic_on(&free, &self.0, backend)
    }

    fn synaptic_from_hypernetworks(&self, nets: super::Hypernetworks) -> Option<Result<Synaptic>> {
        Some(fused_from_hypernetworks(nets, &self.0))
    }

    fn guarantee(&self) -> super::Guarantee {
        super::Guarantee::Factor(self.0.rho)
    }

    fn validate(&self) -> Result<()> {
        let cfg = &self.0;
        if !cfg.is_fused_form() {
            return Err(crate::error::Error::Config {
                field: "s_form",
                reason: "s_form and p_form choose the continuous-time form; the discrete-time parameterization has its own".into(),
            });
        }
        let f = cfg.construction_factor();
        if f.is_nan() || f <= 0.0 {
            return Err(crate::error::Error::Config {
                field: "margin",
                reason: format!(
                    "{} must be below rho^2 / (1 + rho^2) = {:.6} at rho = {}",
                    cfg.margin,
                    cfg.rho * cfg.rho / (1.0 + cfg.rho * cfg.rho),
                    cfg.rho
                ),
            });
        }
        Ok(())
    }
}

/// The free variables of a discrete-time W for a batch: d [B, n], K and L [B, n, n].
#[derive(Debug, Clone)]
pub struct DiscreteFreeVariables {
    /// Pre-image of the positive diagonal q (Q = diag(q^-2)).
    pub d: Tensor,
    /// X1 = I + K: the block of Omega that makes P's factor.
    pub k: Tensor,
    /// X2 = L: the block of Omega that makes the coupling to 2Q - P.
    pub l: Tensor,
}

/// Maps free variables to a W certified by fr_disc_mone with factor `cfg.rho`, with its
/// certificate (`r` with P = r^T r, and q with Q = diag(q^-2)). On the CPU (f32, f64) one
/// fused kernel (the crate-private `cpu::param_discrete`), differentiable in W, with r and q
/// as values (they serve the certificates); elsewhere candle tensor ops and the differentiable
/// [`crate::linalg::batched_solve`], differentiable in all outputs (r too with `p_floor = 0`;
/// `Parameterization::synaptic` with `Backend::TensorOps` takes this path on the CPU).
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use contractive_deq::parameterization::{discrete_synaptic, DiscreteFreeVariables, ParamConfig, TimeDomain};
/// let dev = Device::Cpu;
/// let free = DiscreteFreeVariables {
///     d: Tensor::zeros((2, 4), DType::F64, &dev)?,
///     k: Tensor::randn(0.0, 1.0, (2, 4, 4), &dev)?,
///     l: Tensor::randn(0.0, 1.0, (2, 4, 4), &dev)?,
/// };
/// let cfg = ParamConfig { time: TimeDomain::Discrete, rho: 0.9, ..Default::default() };
/// let syn = discrete_synaptic(&free, &cfg)?;
/// assert_eq!(syn.w.dims(), &[2, 4, 4]);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
pub fn discrete_synaptic(free: &DiscreteFreeVariables, cfg: &ParamConfig) -> Result<Synaptic> {
    discrete_synaptic_on(free, cfg, Backend::default())
}

/// [`discrete_synaptic`] with its solve on `backend`.
pub(crate) fn discrete_synaptic_on(
    free: &DiscreteFreeVariables,
    cfg: &ParamConfig,
    backend: Backend,
) -> Result<Synaptic> {
    cfg.validate()?;
    let (b, n) = check_d(&free.d)?;
    check_matrices(
        &[("free variable K", &free.k), ("free variable L", &free.l)],
        (b, n),
        free.d.dtype(),
    )?;
    if backend.cpu_kernels(&free.d) {
        let flat = |t: &Tensor| t.reshape((b, n * n));
        let packed = Tensor::cat(&[&free.d, &flat(&free.k)?, &flat(&free.l)?], 1)?.contiguous()?;
        let op = fused_op(cfg, n, crate::cpu::needs_grad(&packed));
        let w = packed.apply_op1(crate::cpu::hyper_synaptic::ParamOp(op.clone()))?;
        return rq_of(&op, w, b, n);
    }
    let eye = batched_eye(b, n, free.d.dtype(), free.d.device())?;
    let x1 = (&eye + &free.k)?;
    let x2 = &free.l;
    let x1t = x1.transpose(1, 2)?;
    let x2t = x2.transpose(1, 2)?;
    let g = ((&eye + x1t.matmul(&x1)?)? + x2t.matmul(x2)?)?;
    // One solve for both blocks: G^-1 [X1^T, X2^T].
    let sol = batched_solve_on(&g, &Tensor::cat(&[&x1t, &x2t], 2)?.contiguous()?, backend)?;
    let kt = (sol.narrow(2, 0, n)?.transpose(1, 2)? * 2.0)?; // 2 X1 G^-1 (G symmetric)
    let lt = (sol.narrow(2, n, n)? * 2.0)?; // 2 G^-1 X2^T
    let q = diagonal(&free.d, cfg.diagonal)?;
    let qcol = q.unsqueeze(2)?; // diag(q) X scales rows
    let qinv_row = q.recip()?.unsqueeze(1)?; // X diag(q^-1) scales columns
    let beta = cfg.p_floor;
    let w = (qcol
        .broadcast_mul(&lt.matmul(&kt)?)?
        .broadcast_mul(&qinv_row)?
        * (2.0 * cfg.construction_factor() * (1.0 - beta)))?;
    let kd = kt.broadcast_mul(&qinv_row)?; // Kt D
    let r = if beta == 0.0 {
        (kd * (2.0 * (1.0 - cfg.margin)).sqrt())?
    } else {
        // P = 2 (1 - m) D ((1 - beta) Kt^T Kt + beta I) D, factored on the host: r = L^T.
        let p = ((kd.transpose(1, 2)?.matmul(&kd)? * (1.0 - beta))?
            + (batched_eye(b, n, free.d.dtype(), free.d.device())?
                .broadcast_mul(&qinv_row.sqr()?)?
                * beta)?)?;
        cholesky_factor(&(p * (2.0 * (1.0 - cfg.margin)))?.detach())?
    };
    Ok(Synaptic { w, r, q })
}

/// The CPU fast path: the op of [`crate::cpu::param_discrete`].
fn fused_op(cfg: &ParamConfig, n: usize, keep: bool) -> crate::cpu::param_discrete::FusedDiscrete {
    crate::cpu::param_discrete::FusedDiscrete {
        cfg: *cfg,
        n,
        rq: Default::default(),
        keep,
        saved: Default::default(),
    }
}

/// The op's W with the r and q its forward left.
fn rq_of(
    op: &crate::cpu::param_discrete::FusedDiscrete,
    w: Tensor,
    b: usize,
    n: usize,
) -> Result<Synaptic> {
    let (r, q) =
        super::continuous::take_rq(&op.rq, w.dtype(), b, n, w.device())?.ok_or_else(|| {
            Error::LinAlg(
                "discrete-time parameterization kernel: its forward left no r and q".into(),
            )
        })?;
    Ok(Synaptic { w, r, q })
}

/// W(u) on the CPU fast path straight from the features: the hypernetworks of d, K, L and
/// the parameterization as one op ([`crate::cpu::hyper_synaptic`]).
fn fused_from_hypernetworks(nets: super::Hypernetworks, cfg: &ParamConfig) -> Result<Synaptic> {
    cfg.validate()?;
    let p = nets.params()?;
    let b = nets.u.dims2()?.0;
    let n = match nets.bank.outputs[..] {
        [n, a, c] if a == n * n && c == a => n,
        _ => {
            return Err(Error::LinAlg(format!(
                "hypernetwork outputs {:?} are not those of d, K, L",
                nets.bank.outputs
            )))
        }
    };
    let keep = nets.train && (crate::cpu::needs_grad(nets.u) || crate::cpu::needs_grad(&p));
    let op = crate::cpu::hyper_synaptic::HyperSynaptic {
        param: fused_op(cfg, n, keep),
        bank: nets.bank,
        free: Default::default(),
    };
    let w = nets.u.apply_op2(&p, op.clone())?;
    rq_of(&op.param, w, b, n)
}

/// The upper factor r = L^T of each P = L L^T of a batch [B, n, n], computed in f64 on the
/// host and returned in P's dtype and device (no gradient: the metric only judges).
fn cholesky_factor(p: &Tensor) -> Result<Tensor> {
    let (b, n) = (p.dims()[0], p.dims()[1]);
    let host = p.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let mut out = vec![0.0f64; b * n * n];
    for s in 0..b {
        let ps = Mat::from_fn(n, n, |i, j| host[s * n * n + i * n + j]);
        let l = cholesky(ps.as_ref()).ok_or(Error::NonFinite {
            what: "discrete-time metric P (its Cholesky factorization failed)",
        })?;
        for i in 0..n {
            for j in i..n {
                out[s * n * n + i * n + j] = l[(j, i)];
            }
        }
    }
    Ok(Tensor::from_vec(out, (b, n, n), &Device::Cpu)?
        .to_dtype(p.dtype())?
        .to_device(p.device())?)
}
