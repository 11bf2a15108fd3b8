//! The S-contracting parameterization (Theorem "Parameterization of weight matrices"):
//! every value of the free variables gives a synaptic matrix W that satisfies the
//! continuous-time MONE firing-rate certificate (Table I, eq. fr_cts_mone) with
//! P = R^2 and Q = diag(q^-2):
//!
//! W = 2 sqrt(1 - c) diag(q) S R - diag(q^2) R^2,
//! S = (I + M)^-1 (I - M),  M = Z^T Z + eps I + Y - Y^T   (Cayley: ||S||_2 < 1),
//! R = V^T V + eps I (optionally bounded, see [`ParamConfig::r_max`]), q = map(d) > 0.
//!
//! The paper's own S and R (`s_form = "normalized"`, `p_form = "gram"`) are in `paper.rs`.

use candle_core::{DType, Tensor};

use super::{
    check_d, check_matrices, diagonal, Guarantee, Hypernetworks, PForm, ParamConfig,
    Parameterization, SForm, Synaptic,
};
use crate::backend::Backend;
use crate::error::{Error, Result};
use crate::linalg::{batched_eye, batched_solve_on};

/// The continuous-time S-contracting parameterization at rate `c` ([`ParamConfig::c`]), in
/// the form its config names (`s_form`, `p_form`).
#[derive(Debug, Clone, Copy)]
pub struct SContracting(pub ParamConfig);

impl Parameterization for SContracting {
    fn config(&self) -> &ParamConfig {
        &self.0
    }

    fn matrix_names(&self) -> &'static [&'static str] {
        match self.0.s_form {
            SForm::Cayley => &["z", "y", "v"],
            // Z alone makes S.
            SForm::Normalized => &["z", "v"],
        }
    }

    fn synaptic(&self, d: Option<&Tensor>, mats: &[Tensor], backend: Backend) -> Result<Synaptic> {
        let d = super::need_diagonal(d)?;
        let free = match mats {
            [z, y, v] => FreeVariables {
                d: d.clone(),
                z: z.clone(),
                y: y.clone(),
                v: v.clone(),
            },
            // The normalized form has no Y: Z stands in its place (unused).
            [z, v] => FreeVariables {
                d: d.clone(),
                z: z.clone(),
                y: z.clone(),
                v: v.clone(),
            },
            _ => return Err(super::wrong_count(self, mats.len())),
        };
        synaptic_matrix_on(&free, &self.0, backend)
    }

    fn synaptic_from_hypernetworks(&self, nets: Hypernetworks) -> Option<Result<Synaptic>> {
        self.0.is_fused_form().then(|| {
            let p = nets.params()?;
            synaptic_from_hypernetworks(nets.u, &p, nets.bank, &self.0, nets.train)
        })
    }

    fn guarantee(&self) -> Guarantee {
        Guarantee::Rate(self.0.c)
    }

    fn validate(&self) -> Result<()> {
        super::check_rate_margin(&self.0)
    }
}

/// The free variables of W for a batch: d [B, n], Z, Y, V [B, n, n].
#[derive(Debug, Clone)]
pub struct FreeVariables {
    /// Pre-image of the positive diagonal q.
    pub d: Tensor,
    /// Symmetric part of M: Z^T Z.
    pub z: Tensor,
    /// Skew part of M: Y - Y^T (the Cayley form only; ignored by `s_form = "normalized"`).
    pub y: Tensor,
    /// Square root of P: R = V^T V + eps I.
    pub v: Tensor,
}

/// Maps free variables to a certified synaptic matrix (differentiable in all of them).
///
/// ```
/// use candle_core::{Device, Tensor};
/// use contractive_deq::parameterization::{synaptic_matrix, FreeVariables, ParamConfig};
/// let dev = Device::Cpu;
/// let free = FreeVariables {
///     d: Tensor::zeros((2, 4), candle_core::DType::F64, &dev)?,
///     z: Tensor::randn(0.0, 1.0, (2, 4, 4), &dev)?,
///     y: Tensor::randn(0.0, 1.0, (2, 4, 4), &dev)?,
///     v: Tensor::randn(0.0, 1.0, (2, 4, 4), &dev)?,
/// };
/// let syn = synaptic_matrix(&free, &ParamConfig::default())?;
/// assert_eq!(syn.w.dims(), &[2, 4, 4]);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
pub fn synaptic_matrix(free: &FreeVariables, cfg: &ParamConfig) -> Result<Synaptic> {
    synaptic_matrix_on(free, cfg, Backend::default())
}

/// [`synaptic_matrix`] on `backend`: the fused CPU kernel where it applies, else the
/// composition of tensor ops with its solve on `backend`.
pub(crate) fn synaptic_matrix_on(
    free: &FreeVariables,
    cfg: &ParamConfig,
    backend: Backend,
) -> Result<Synaptic> {
    let (b, n) = check_free(free, cfg)?;
    if cfg.is_fused_form() && backend.cpu_kernels(&free.d) {
        return fused(free, cfg, b, n);
    }
    compose(free, cfg, backend)
}

/// Validates the config and the shapes and dtypes of the free variables: (batch, n).
fn check_free(free: &FreeVariables, cfg: &ParamConfig) -> Result<(usize, usize)> {
    cfg.validate()?;
    let (b, n) = check_d(&free.d)?;
    check_matrices(
        &[
            ("free variable Z", &free.z),
            ("free variable Y", &free.y),
            ("free variable V", &free.v),
        ],
        (b, n),
        free.d.dtype(),
    )?;
    Ok((b, n))
}

/// The CPU fast path: one fused op ([`crate::cpu::param`]); R and q come from its forward,
/// without gradients (they serve the certificates).
fn fused(free: &FreeVariables, cfg: &ParamConfig, b: usize, n: usize) -> Result<Synaptic> {
    let flat = |t: &Tensor| t.reshape((b, n * n));
    let packed = Tensor::cat(
        &[&free.d, &flat(&free.z)?, &flat(&free.y)?, &flat(&free.v)?],
        1,
    )?;
    synaptic_packed(&packed, n, cfg, true)
}

/// [`synaptic_matrix`] on the CPU fast path for free variables packed per row of `packed`
/// ([B, n + 3 n^2]: d, then Z, Y, V row-major). With `keep`, the
/// op keeps its intermediates for a backward (when one can come: `packed` is tracked).
pub(crate) fn synaptic_packed(
    packed: &Tensor,
    n: usize,
    cfg: &ParamConfig,
    keep: bool,
) -> Result<Synaptic> {
    cfg.validate()?;
    let b = packed.dims()[0];
    let op = fused_op(cfg, n, keep && crate::cpu::needs_grad(packed));
    let w = packed
        .contiguous()?
        .apply_op1(crate::cpu::hyper_synaptic::ParamOp(op.clone()))?;
    let (r, q) = take_rq(&op.rq, w.dtype(), b, n, packed.device())?.ok_or_else(|| {
        Error::LinAlg("parameterization kernel: its forward left no R and q".into())
    })?;
    Ok(Synaptic { w, r, q })
}

/// W(u) on the CPU fast path straight from the features u [B, input]: the hypernetworks
/// `bank` (parameters `p`, outputs d, Z, Y, V) and the parameterization as one op (see
/// [`crate::cpu::hyper_synaptic`]). `train`: keep the intermediates for a backward.
pub(crate) fn synaptic_from_hypernetworks(
    u: &Tensor,
    p: &Tensor,
    bank: crate::cpu::hyper::HyperBank,
    cfg: &ParamConfig,
    train: bool,
) -> Result<Synaptic> {
    cfg.validate()?;
    let (b, n) = (u.dims2()?.0, cfg_n(&bank)?);
    let keep = train && (crate::cpu::needs_grad(u) || crate::cpu::needs_grad(p));
    let op = crate::cpu::hyper_synaptic::HyperSynaptic {
        param: fused_op(cfg, n, keep),
        bank,
        free: Default::default(),
    };
    let w = u.apply_op2(p, op.clone())?;
    match take_rq(&op.param.rq, w.dtype(), b, n, u.device())? {
        Some((r, q)) => Ok(Synaptic { w, r, q }),
        None => Err(
            candle_core::Error::Msg("the parameterization kernel left no R and q".into()).into(),
        ),
    }
}

/// n for hypernetworks whose outputs are d, Z, Y, V (n, n^2, n^2, n^2).
fn cfg_n(bank: &crate::cpu::hyper::HyperBank) -> Result<usize> {
    match bank.outputs[..] {
        [n, a, b, c] if a == n * n && b == a && c == a => Ok(n),
        _ => Err(candle_core::Error::Msg(format!(
            "hypernetwork outputs {:?} are not those of d, Z, Y, V",
            bank.outputs
        ))
        .into()),
    }
}

fn fused_op(cfg: &ParamConfig, n: usize, keep: bool) -> crate::cpu::param::FusedSynaptic {
    crate::cpu::param::FusedSynaptic {
        cfg: *cfg,
        n,
        rq: Default::default(),
        keep,
        saved: Default::default(),
    }
}

/// R and q as a fused op's forward left them in `rq`, as tensors.
pub(crate) fn take_rq(
    rq: &crate::cpu::SavedActivations,
    dtype: DType,
    b: usize,
    n: usize,
    dev: &candle_core::Device,
) -> Result<Option<(Tensor, Tensor)>> {
    fn take<T: candle_core::WithDType>(
        saved: &crate::cpu::SavedActivations,
        (b, n): (usize, usize),
        dev: &candle_core::Device,
    ) -> Result<Option<(Tensor, Tensor)>> {
        match crate::cpu::take_kept::<(Vec<T>, Vec<T>)>(saved) {
            Some((r, q)) => Ok(Some((
                Tensor::from_vec(r, (b, n, n), dev)?,
                Tensor::from_vec(q, (b, n), dev)?,
            ))),
            None => Ok(None),
        }
    }
    match dtype {
        DType::F32 => take::<f32>(rq, (b, n), dev),
        _ => take::<f64>(rq, (b, n), dev),
    }
}

/// [`synaptic_matrix`] composed of candle tensor ops: any device and dtype, differentiable in
/// all outputs (W, R and q). The CPU fast path is tested against it.
pub fn synaptic_matrix_with_ops(free: &FreeVariables, cfg: &ParamConfig) -> Result<Synaptic> {
    check_free(free, cfg)?;
    compose(free, cfg, Backend::TensorOps)
}

/// The tensor-op composition, its Cayley solve on `backend`.
fn compose(free: &FreeVariables, cfg: &ParamConfig, backend: Backend) -> Result<Synaptic> {
    let (b, n) = check_free(free, cfg)?;
    let dtype = free.d.dtype();
    let dev = free.d.device();
    let eye = batched_eye(b, n, dtype, dev)?;
    let eps_eye = (&eye * cfg.eps)?;

    let s = match cfg.s_form {
        SForm::Cayley => {
            let zt = free.z.transpose(1, 2)?;
            let m = ((zt.matmul(&free.z)? + &eps_eye)? + (&free.y - free.y.transpose(1, 2)?)?)?;
            batched_solve_on(&(&eye + &m)?, &(&eye - &m)?, backend)?
        }
        SForm::Normalized => super::paper::normalized_s(&free.z, &eye)?,
    };

    let r = match cfg.p_form {
        PForm::Gram => super::paper::gram_r(&free.v, &eps_eye)?,
        PForm::Square => {
            let vtv = free.v.transpose(1, 2)?.matmul(&free.v)?;
            let vtv = if cfg.r_max.is_finite() {
                // ||V^T V||_2 <= ||V||_F^2 = f, so the scaled term has norm below r_max f / (r_max + f) < r_max.
                let rmax = cfg.r_max;
                let f = free.v.sqr()?.sum_keepdim(2)?.sum_keepdim(1)?;
                vtv.broadcast_mul(&(f + rmax)?.recip()?.affine(rmax, 0.0)?)?
            } else {
                vtv
            };
            (vtv + &eps_eye)?
        }
    };
    let q = diagonal(&free.d, cfg.diagonal)?;

    // diag(q) X scales the rows of X: broadcast q over the columns.
    let qcol = q.unsqueeze(2)?;
    let first =
        (qcol.broadcast_mul(&s.matmul(&r)?)? * (2.0 * (1.0 - cfg.construction_rate()).sqrt()))?;
    let second = qcol.sqr()?.broadcast_mul(&r.matmul(&r)?)?;
    let w = (first - second)?;
    Ok(Synaptic { w, r, q })
}
