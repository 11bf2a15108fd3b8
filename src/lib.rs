//! # contractive-deq
//!
//! Contracting implicit neural networks (deep equilibrium models) on candle, after
//! "A Nonlinear Separation Principle via Contraction Theory".
//!
//! The pieces are separate and swappable:
//! - [`parameterization`]: free variables -> a synaptic matrix W that is S-contracting by
//!   construction (Theorem "Parameterization of weight matrices").
//! - [`certificates`]: the eight LMIs of Table I, evaluated in f64.
//! - [`solver`]: forward iteration, Peaceman-Rachford and Anderson, with per-sample stopping.
//! - [`implicit`]: the implicit-gradient op (adjoint solve, direct or iterative).
//! - [`deq`], [`model`]: candle-nn style layers and the reference image classifier.

// `!(x > 0.0)` is deliberate: it also refuses NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod activation;
pub mod certificates;
pub mod deq;
pub mod dropout;
pub mod ema;
pub mod error;
mod feature_kernel;
mod hyper_kernel;
mod hyper_synaptic;
pub mod implicit;
pub mod kernels;
pub mod linalg;
pub mod mlp;
pub mod model;
pub mod optim;
mod param_kernel;
pub mod parameterization;
pub mod profile;
pub mod schedule;
mod small;
pub mod solver;
mod solver_kernel;
pub mod threads;

pub use activation::Activation;
pub use deq::{ContractiveDeq, DeqConfig, DeqOutput, GradientMode, StaticContractiveDeq};
pub use error::{Error, Result};
pub use implicit::{BackwardMode, ImplicitGrad};
pub use parameterization::{DiagonalMap, ParamConfig};
pub use solver::{Fallback, SolveStats, SolverConfig, SolverKind};
