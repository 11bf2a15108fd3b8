//! Contracting implicit graph networks: the graph FRNN X = Psi(W X A + B U), X [m, nodes],
//! computed node-major as H = X^T [nodes, m], H = Psi(A H W^T + F), with A a normalized
//! adjacency stored sparse ([`Adjacency`]; undirected or directed), solved by certified
//! forward iteration ([`solve`]: one sparse product per step, A (x) W never formed) and
//! differentiated implicitly ([`GraphImplicitGrad`]). The layer is
//! [`crate::layers::graph::GraphContractiveDeq`]; a node classifier around it is
//! [`crate::model::graph::GraphClassifier`].
//!
//! In vectorized form, vec(X) = the node states stacked, the graph FRNN is an FRNN with the
//! synaptic matrix A^T (x) W in the paper's notation (the paper's eq.
//! cts_graph_implicit_dynamics_vectorized). Row i of our A holds what node i receives,
//! (A H)_i = sum_j a_ij H_j, so our A is the transpose of the paper's and the stacked map
//! is A (x) W; the conditions below (symmetry, the spectrum, ||A||_2) do not see the
//! difference. Its certificates are W's, lifted to I (x) P and I (x) Q by the two theorems
//! below.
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
//! If ||A||_2 <= 1 (any graph, directed or not) and W satisfies fr_disc_mone with factor
//! rho, P > 0 and diagonal Q > 0, then A^T (x) W (and A (x) W) satisfies fr_disc_mone with
//! factor rho and (I (x) P, I (x) Q): plain iteration H <- Psi(A H W^T + F) contracts with
//! factor rho in ||H||_{I (x) P} = ||H r^T||_F.
//!
//! *Proof.* The lifted LMI is [[-rho^2 I (x) P, (A^T (x) W)^T (I (x) Q)], [(I (x) Q)
//! (A^T (x) W), I (x) (P - 2Q)]] <= 0. Take u = (u_1, ..., u_n), v = (v_1, ..., v_n) in
//! node blocks and z = (A^T (x) I) u, so that block i of (A^T (x) W) u is W z_i. The
//! quadratic form of the LMI matrix is
//! -rho^2 sum_i u_i^T P u_i + sum_i (2 v_i^T Q W z_i + v_i^T (P - 2Q) v_i). W's own LMI at
//! (z_i, v_i) bounds each term of the second sum by rho^2 z_i^T P z_i, so the form is at
//! most rho^2 (z^T (I (x) P) z - u^T (I (x) P) u) = rho^2 u^T ((A A^T - I) (x) P) u <= 0,
//! since A A^T <= I and P >= 0 (a Kronecker product of a negative and a positive
//! semidefinite matrix is negative semidefinite). For A^T in place of A, ||A^T||_2 = ||A||_2.
//! QED.
//!
//! For a symmetric A, ||A||_2 <= 1 means its spectrum lies in [-1, 1] (the eigenvector
//! proof: the congruence by diag(U (x) I, U (x) I) with A = U Lambda U^T splits the lifted
//! LMI into M(lambda) = [[-rho^2 P, lambda W^T Q], [lambda Q W, P - 2Q]], affine in lambda,
//! M(1) <= 0 is W's certificate and M(-1) = T M(1) T with T = diag(I, -I)).
//!
//! So the usual GCN normalization (spectrum in (-1, 1]) needs no shift in discrete time,
//! and the discrete-time parameterization ([`crate::parameterization::discrete`]) serves
//! graphs, undirected and directed, as it is. Both theorems are checked numerically on the
//! Kronecker form of small graphs (`tests/graph.rs`, `tests/graph_certificate.rs`), with
//! cases that must fail. What each theorem needs of A is proven on the stored matrix
//! ([`Adjacency::norm_bound`], [`Adjacency::spectrum_bounds`]) and checked by the layer
//! before it solves ([`AdjacencyCondition`]).

mod adjacency;
mod implicit;
mod solve;

pub use adjacency::{Adjacency, AdjacencyCondition, Normalization};
pub use implicit::GraphImplicitGrad;
pub use solve::{check_bound, solve, GraphEquilibrium, GraphSolverConfig};
