//! # contractive-deq
//!
//! Contracting implicit neural networks (deep equilibrium models) on candle, after
//! "A Nonlinear Separation Principle via Contraction Theory".
//!
//! The pieces are separate and swappable:
//! - [`parameterization`]: free variables -> a synaptic matrix W that is S-contracting by
//!   construction (Theorem "Parameterization of weight matrices").
//! - [`certificates`]: the eight LMIs of Table I, evaluated in f64.
//! - [`solver`]: forward iteration, Peaceman-Rachford and Anderson (one file each, with
//!   its CPU host step), per-sample stopping and a fallback.
//! - [`solver::certified`]: certified forward iteration, with a proven error bound.
//! - [`implicit`]: the implicit-gradient op (adjoint solve: direct, iterative or certified).
//! - [`phantom`]: the Jacobian-free and phantom gradients, with bounds from the certificate.
//! - [`layers`], [`model`]: candle-nn style layers and the reference image classifier.
//! - [`graph`]: the contracting graph layer's pieces (sparse adjacency, certified graph
//!   iteration, implicit gradient).
//! - [`search`]: the sharpest rate of each condition of Table I for a given W, with the P
//!   and Q that prove it (method of centers, every answer re-checked exactly).
//! - [`lipschitz`]: per-sample Lipschitz bounds of the equilibrium map (with a small SDP
//!   solver of its own, crate-private).
//! - [`optim`]: optimizers with saveable state, schedules, weight averaging.
//! - [`Backend`]: the one switch between the CPU kernels (crate-private) and candle's
//!   tensor ops, which every path obeys.
//! - [`linalg`]: the batched solve (differentiable, on either backend) and symmetric matrix
//!   functions that a new parameterization is built from (docs/design.md's recipe).
//! - [`replica`]: the hook through which data-parallel training synchronizes batch norm.
//! - [`profile`]: the timing spans the library records, which `cdeq bench` reads to split a
//!   training step.
//!
//! Internals stay private: the CPU kernels and host drivers (`cpu`), the SDP solver behind
//! the Lipschitz bounds (`sdp`) and the thread settings (`threads`, whose one entry point is
//! [`configure_threads`]).

// `!(x > 0.0)` is deliberate: it also refuses NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod activation;
pub mod backend;
pub mod certificates;
mod cpu;
pub mod error;
pub mod graph;
pub mod implicit;
pub mod layers;
pub mod linalg;
pub mod lipschitz;
pub mod model;
pub mod optim;
pub mod parameterization;
pub mod phantom;
pub mod profile;
pub mod replica;
mod sdp;
pub mod search;
pub mod solver;
mod threads;

pub use activation::Activation;
pub use backend::Backend;
pub use error::{Error, Result};
pub use implicit::{AdjointReport, GradientMode, ImplicitGrad};
pub use layers::deq::{ContractiveDeq, DeqConfig, DeqOutput, StaticContractiveDeq};
pub use parameterization::{DiagonalMap, ParamConfig};
pub use solver::{CertificateSource, Fallback, SolveStats, SolverConfig, SolverKind};
pub use threads::configure_threads;
