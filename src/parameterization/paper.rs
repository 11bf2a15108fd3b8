//! The paper's exact form of the continuous-time parameterization (remark "Unconstrained
//! Optimization Formulation"): the S and R of the S-contracting W built as the paper writes
//! them, chosen with `s_form = "normalized"` and `p_form = "gram"` (with
//! `diagonal = { exp = { bound = inf } }` for its unbounded q = e^d). `continuous.rs` puts
//! them, or its own Cayley S and square R, into W = 2 sqrt(1 - c) diag(q) S R - diag(q^2) R^2;
//! the certificate (P = R^2, Q = diag(q^-2)) is the same for every choice.
//!
//! - S = X (I + X^T X)^{-1/2}: with X = U Sigma V^T, S = U diag(s / sqrt(1 + s^2)) V^T, so
//!   ||S||_2 = max s / sqrt(1 + s^2) < 1 for every X (the paper's "S" condition).
//! - R = (V^T V + eps I)^{1/2}, so that P = R^2 = V^T V + eps I is any positive definite
//!   matrix above eps I (the paper's P = Y^T Y + eps I).
//!
//! Both are symmetric matrix functions (`linalg::sym_fn`, an eigendecomposition with a
//! Daleckii-Krein backward), which exist on the CPU only.

use candle_core::Tensor;

use crate::error::Result;
use crate::linalg::{sym_fn, MatrixFunction};

/// S = X (I + X^T X)^{-1/2} for X [B, n, n]; `eye` is the batch of identities.
pub(crate) fn normalized_s(x: &Tensor, eye: &Tensor) -> Result<Tensor> {
    let xtx = x.transpose(1, 2)?.matmul(x)?;
    Ok(x.matmul(&sym_fn(&(eye + xtx)?, MatrixFunction::InvSqrt)?)?)
}

/// R = (V^T V + eps I)^{1/2} for V [B, n, n]; `eps_eye` is eps times the identities.
pub(crate) fn gram_r(v: &Tensor, eps_eye: &Tensor) -> Result<Tensor> {
    let vtv = v.transpose(1, 2)?.matmul(v)?;
    sym_fn(&(vtv + eps_eye)?, MatrixFunction::Sqrt)
}
