//! Contracting implicit graph networks: the graph FRNN X = Psi(W X A + B U), X [m, nodes],
//! computed node-major as H = X^T [nodes, m], H = Psi(A H W^T + F), with A a symmetric
//! normalized adjacency stored sparse ([`Adjacency`]), solved by certified forward
//! iteration ([`solve`]: one sparse product per step, A (x) W never formed) and
//! differentiated implicitly ([`GraphImplicitGrad`]). The layer is
//! [`crate::layers::graph::GraphContractiveDeq`]; a node classifier around it is
//! [`crate::model::graph::GraphClassifier`].
//!
//! In vectorized form, vec(X) = the node states stacked, the graph FRNN is an FRNN with the
//! synaptic matrix A^T (x) W (the paper's eq. cts_graph_implicit_dynamics_vectorized); its
//! certificates are W's, lifted to I (x) P and I (x) Q by the two theorems below.
//!
//! # Theorem 1 (continuous time; the paper's Theorem "Contraction of Graph FRNN")
//!
//! If A = A^T has its spectrum in [0, 1] and W satisfies fr_cts_mone with rate c > 0, P > 0,
//! diagonal Q > 0 and P Q^-1 P <= 4 (1 - c) P, then A^T (x) W satisfies fr_cts_mone with rate
//! c and (I (x) P, I (x) Q). The proof is the paper's: the eigenvectors of A split the
//! lifted LMI into one LMI per eigenvalue lambda, [[-2 (1 - c) P, P + lambda W^T Q],
//! [P + lambda Q W, -2Q]] <= 0, affine in lambda; it holds at lambda = 1 (W's certificate)
//! and at lambda = 0 (its Schur complement is P Q^-1 P <= 4 (1 - c) P), so on [0, 1].
//! [`crate::parameterization::graph`] parameterizes exactly these W.
//!
//! *Corollary (the certified step).* The damped map H <- (1 - a) H + a Psi(A H W^T + F)
//! contracts with the step a and factor gamma that [`crate::solver::Contraction::damped`]
//! computes from W alone: its proof (in [`crate::solver::certified`]) uses the certificate,
//! now the lifted one, and L = ||r diag(q)|| ||diag(q^-1) W r^-1||, whose lifted value is
//! ||r diag(q)|| ||A|| ||diag(q^-1) W r^-1|| <= L since ||A||_2 <= 1 (Kronecker norms
//! multiply). The bound 1 - 2 a c + a^2 (L^2 - 1 + 2c) only grows with L, so the step and
//! factor of W certify the graph iteration.
//!
//! # Theorem 2 (discrete time)
//!
//! If A = A^T has its spectrum in [-1, 1] and W satisfies fr_disc_mone with factor rho, P > 0
//! and diagonal Q > 0, then A^T (x) W satisfies fr_disc_mone with factor rho and
//! (I (x) P, I (x) Q): plain iteration H <- Psi(A H W^T + F) contracts with factor rho in
//! ||H||_{I (x) P} = ||H r^T||_F.
//!
//! *Proof.* With the mixed-product rule, (A^T (x) W)^T (I (x) Q) = A (x) W^T Q and the lifted
//! LMI is [[-rho^2 I (x) P, A (x) W^T Q], [A (x) Q W, I (x) (P - 2Q)]] <= 0. With
//! A = U Lambda U^T, the congruence by diag(U (x) I, U (x) I) replaces A by Lambda, and the
//! perfect-shuffle permutation splits the matrix into the blocks
//! M(lambda_i) = [[-rho^2 P, lambda_i W^T Q], [lambda_i Q W, P - 2Q]], one per eigenvalue.
//! M is affine in lambda; M(1) <= 0 is W's certificate, and M(-1) = T M(1) T with
//! T = diag(I, -I), so M(-1) <= 0. For lambda in [-1, 1], M(lambda) = (1 + lambda) / 2 M(1)
//! + (1 - lambda) / 2 M(-1) <= 0. QED.
//!
//! So the usual GCN normalization (spectrum in (-1, 1]) needs no shift in discrete time,
//! and the discrete-time parameterization ([`crate::parameterization::discrete`]) serves
//! graphs as it is. Both theorems are checked numerically on the Kronecker form of small
//! graphs (`tests/graph.rs`, `tests/graph_certificate.rs`), with cases that must fail.
//! Every adjacency's spectrum interval is proven on the stored matrix
//! ([`Adjacency::spectrum_bounds`]) and checked by the layer before it solves.

mod adjacency;
mod implicit;
mod solve;

pub use adjacency::{Adjacency, Normalization};
pub use implicit::GraphImplicitGrad;
pub use solve::{solve, GraphEquilibrium, GraphSolverConfig};
