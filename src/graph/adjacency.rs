//! The normalized adjacency matrix of a graph, stored sparse (faer's CSR), and its products
//! with node-major states, `A H` and `A^T H` for H [nodes, m].
//!
//! Row i of A weighs the messages node i receives: (A H)_i = sum_j a_ij H_j. With Ã the 0/1
//! adjacency (ã_ij = 1 when j sends to i; both directions for an undirected edge), no self
//! loops, and D̃ its degree matrix:
//! - [`Normalization::Gcn`]: A = (D_in + I)^-1/2 (Ã + I) (D_out + I)^-1/2, with D_in and
//!   D_out the in- and out-degrees; for an undirected graph D_in = D_out = D̃ and this is
//!   Kipf & Welling's (D̃ + I)^-1/2 (Ã + I) (D̃ + I)^-1/2, spectrum in (-1, 1]. For any graph
//!   ||A||_2 <= 1, which is all the discrete-time graph certificate needs.
//! - [`Normalization::Shifted`] (undirected graphs only): A = (D̃^-1/2 Ã D̃^-1/2 + I) / 2,
//!   the paper's (remark "Assumptions on Graph Structure"); its spectrum lies in [0, 1],
//!   which the continuous-time Theorem "Contraction of Graph FRNN" needs. An isolated
//!   node's row is that of I / 2.
//!
//! Both facts are proven on the stored matrix itself, once, when it is built:
//! - [`Adjacency::norm_bound`], Schur's test: for a matrix with entries of either sign and
//!   positive vectors p, q with sum_j |a_ij| q_j <= alpha p_i for every row and
//!   sum_i |a_ij| p_i <= beta q_j for every column, ||A||_2 <= sqrt(alpha beta) (Cauchy-
//!   Schwarz: |x^T A y| <= sum |a_ij| |x_i| |y_j| <= (sum |a_ij| x_i^2 q_j / p_i)^1/2
//!   (sum |a_ij| y_j^2 p_i / q_j)^1/2 <= sqrt(alpha beta) ||x|| ||y||). With p_i = sqrt of
//!   row i's weight before normalization and q_j = sqrt of column j's, the GCN
//!   normalization gives alpha = beta = 1 exactly (up to rounding); the shifted one, with
//!   p = q = sqrt(max(deg, 1)), also 1.
//! - [`Adjacency::spectrum_bounds`] (symmetric A): with s_i = sqrt(deg_i), S^-1 A S has A's
//!   eigenvalues (a similarity), and Gershgorin's discs of S^-1 A S are centred at a_ii with
//!   radii sum_{j != i} |a_ij| s_j / s_i. For both normalizations these rows are those of a
//!   row-stochastic matrix (D^-1 (Ã + I), or (I + D̃^-1 Ã) / 2), so the bound is [-1, 1]
//!   (respectively [0, 1]) up to rounding.
//!
//! A matrix that is not normalized fails both.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use faer::sparse::{SparseRowMat, Triplet};

use crate::backend::Backend;
use crate::error::{Error, Result};

/// How the adjacency is normalized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Normalization {
    /// (D_in + I)^-1/2 (Ã + I) (D_out + I)^-1/2: ||A||_2 <= 1, and for an undirected graph
    /// GCN's, spectrum in (-1, 1].
    #[default]
    Gcn,
    /// (D̃^-1/2 Ã D̃^-1/2 + I) / 2, undirected graphs: spectrum in [0, 1] (the paper's).
    Shifted,
}

/// What a graph certificate needs of the adjacency (see [`crate::graph`]'s theorems).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AdjacencyCondition {
    /// ||A||_2 <= 1, A of any graph (discrete time, Theorem 2).
    NormAtMostOne,
    /// A = A^T with its spectrum in the interval (continuous time, Theorem 1: [0, 1]).
    SymmetricSpectrumIn(f64, f64),
}

impl std::fmt::Display for AdjacencyCondition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            AdjacencyCondition::NormAtMostOne => write!(f, "||A||_2 <= 1"),
            AdjacencyCondition::SymmetricSpectrumIn(lo, hi) => {
                write!(f, "A = A^T with its spectrum in [{lo}, {hi}]")
            }
        }
    }
}

/// One stored CSR matrix (rows sorted, no duplicates) with an f32 copy of its values.
#[derive(Debug, Clone)]
struct Csr {
    matrix: SparseRowMat<u32, f64>,
    values_f32: Vec<f32>,
}

impl Csr {
    fn from_triplets(nodes: usize, triplets: &[Triplet<u32, u32, f64>]) -> Result<Self> {
        let matrix = SparseRowMat::try_new_from_triplets(nodes, nodes, triplets)
            .map_err(|e| Error::LinAlg(format!("building the sparse adjacency: {e:?}")))?;
        let values_f32 = matrix.val().iter().map(|&v| v as f32).collect();
        Ok(Csr { matrix, values_f32 })
    }

    fn parts(&self) -> (&[u32], &[u32], &[f64]) {
        let s = self.matrix.symbolic();
        (s.row_ptr(), s.col_idx(), self.matrix.val())
    }

    /// Whether a_ji == a_ij for every stored entry (rows are sorted: a binary search each).
    fn is_symmetric(&self) -> bool {
        let (rp, ci, v) = self.parts();
        (0..rp.len() - 1).all(|i| {
            (rp[i] as usize..rp[i + 1] as usize).all(|k| {
                let j = ci[k] as usize;
                let row = &ci[rp[j] as usize..rp[j + 1] as usize];
                match row.binary_search(&(i as u32)) {
                    Ok(p) => v[rp[j] as usize + p] == v[k],
                    Err(_) => false,
                }
            })
        })
    }
}

/// A normalized adjacency matrix, CSR, with its transpose where A != A^T, and the proven
/// bounds of the module docs.
#[derive(Debug, Clone)]
pub struct Adjacency {
    forward: Csr,
    /// A^T, stored when A is not symmetric (the adjoint and backward passes use it).
    transpose: Option<Csr>,
    normalization: Normalization,
    norm_bound: f64,
    spectrum: Option<(f64, f64)>,
}

impl Adjacency {
    /// The normalized adjacency of the undirected graph on `nodes` nodes with `edges` (each
    /// pair taken in both directions; duplicates and self loops are dropped, the
    /// normalization adds its own). An edge naming a node outside `0..nodes` is an error.
    ///
    /// ```
    /// use contractive_deq::graph::{Adjacency, Normalization};
    /// let a = Adjacency::from_edges(3, &[(0, 1), (1, 2)], Normalization::Gcn)?;
    /// assert_eq!(a.nodes(), 3);
    /// assert_eq!(a.nnz(), 7); // 4 edge entries and 3 self loops
    /// let (lo, hi) = a.spectrum_bounds().unwrap();
    /// assert!(lo >= -1.0 - 1e-12 && hi <= 1.0 + 1e-12);
    /// # Ok::<(), contractive_deq::Error>(())
    /// ```
    pub fn from_edges(
        nodes: usize,
        edges: &[(u32, u32)],
        normalization: Normalization,
    ) -> Result<Self> {
        let pairs = check_edges(nodes, edges)?
            .flat_map(|(u, v)| [(u, v), (v, u)])
            .collect();
        Self::build(nodes, pairs, normalization)
    }

    /// The normalized adjacency of the directed graph on `nodes` nodes where each edge
    /// (u, v) sends u's state to v (a_vu != 0; messages flow along the edges, as in PyG's
    /// `edge_index`). Only [`Normalization::Gcn`] applies (its ||A||_2 <= 1 holds for any
    /// graph); duplicates and self loops are dropped.
    ///
    /// ```
    /// use contractive_deq::graph::{Adjacency, Normalization};
    /// // A chain 0 -> 1 -> 2: node 2 hears node 1, node 1 hears node 0.
    /// let a = Adjacency::from_directed_edges(3, &[(0, 1), (1, 2)], Normalization::Gcn)?;
    /// assert!(!a.is_symmetric() && a.spectrum_bounds().is_none());
    /// assert!(a.norm_bound() <= 1.0 + 1e-12);
    /// # Ok::<(), contractive_deq::Error>(())
    /// ```
    pub fn from_directed_edges(
        nodes: usize,
        edges: &[(u32, u32)],
        normalization: Normalization,
    ) -> Result<Self> {
        if normalization == Normalization::Shifted {
            return Err(Error::Config {
                field: "normalization",
                reason: "the shifted normalization (spectrum in [0, 1]) needs an undirected graph; a directed one takes \"gcn\"".into(),
            });
        }
        // Stored as (receiver, sender).
        let pairs = check_edges(nodes, edges)?.map(|(u, v)| (v, u)).collect();
        Self::build(nodes, pairs, normalization)
    }

    /// A from its (receiver, sender) pairs, no self loops.
    fn build(
        nodes: usize,
        mut pairs: Vec<(u32, u32)>,
        normalization: Normalization,
    ) -> Result<Self> {
        pairs.sort_unstable();
        pairs.dedup();
        let (mut in_degree, mut out_degree) = (vec![0f64; nodes], vec![0f64; nodes]);
        for &(i, j) in &pairs {
            in_degree[i as usize] += 1.0;
            out_degree[j as usize] += 1.0;
        }
        // a_ij = factor r_i c_j on the edges; for an undirected graph c = r (not stored).
        let (factor, shift) = match normalization {
            Normalization::Gcn => (1.0, 1.0),
            Normalization::Shifted => (0.5, 0.0),
        };
        let inv_sqrt = |d: Vec<f64>| -> Vec<f64> {
            d.into_iter()
                .map(|x| {
                    if x + shift > 0.0 {
                        1.0 / (x + shift).sqrt()
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        let same_degrees = in_degree == out_degree;
        let r = inv_sqrt(in_degree);
        let c_own = (!same_degrees).then(|| inv_sqrt(out_degree));
        let c = c_own.as_deref().unwrap_or(&r);
        let mut triplets = Vec::with_capacity(pairs.len() + nodes);
        for &(i, j) in &pairs {
            triplets.push(Triplet::new(i, j, factor * r[i as usize] * c[j as usize]));
        }
        drop(pairs);
        for i in 0..nodes {
            let diagonal = match normalization {
                Normalization::Gcn => r[i] * c[i], // the self loop of Ã + I
                Normalization::Shifted => 0.5,
            };
            triplets.push(Triplet::new(i as u32, i as u32, diagonal));
        }
        let forward = Csr::from_triplets(nodes, &triplets)?;
        // A^T is stored only when it differs from A (checked on the stored values).
        let symmetric = forward.is_symmetric();
        let transpose = if symmetric {
            None
        } else {
            let transposed: Vec<_> = triplets
                .iter()
                .map(|t| Triplet::new(t.col, t.row, t.val))
                .collect();
            Some(Csr::from_triplets(nodes, &transposed)?)
        };
        drop(triplets);
        let mut adjacency = Adjacency {
            forward,
            transpose,
            normalization,
            norm_bound: 0.0,
            spectrum: None,
        };
        adjacency.norm_bound = adjacency.schur_test(&r, c, symmetric);
        if symmetric {
            adjacency.spectrum = Some(adjacency.gershgorin(&r));
        }
        Ok(adjacency)
    }

    /// Number of nodes.
    pub fn nodes(&self) -> usize {
        self.forward.matrix.nrows()
    }

    /// Stored entries of A (both directions of every undirected edge, and the diagonal).
    pub fn nnz(&self) -> usize {
        self.forward.matrix.val().len()
    }

    /// The normalization it was built with.
    pub fn normalization(&self) -> Normalization {
        self.normalization
    }

    /// The faer matrix A.
    pub fn matrix(&self) -> &SparseRowMat<u32, f64> {
        &self.forward.matrix
    }

    /// CSR parts of A: row pointers, column indices, values.
    pub(crate) fn csr(&self) -> (&[u32], &[u32], &[f64]) {
        self.forward.parts()
    }

    /// A's values rounded to f32, in the order of [`Adjacency::csr`]'s.
    pub(crate) fn values_f32(&self) -> &[f32] {
        &self.forward.values_f32
    }

    /// CSR parts of A^T (A's own where A is symmetric).
    pub(crate) fn csr_transpose(&self) -> (&[u32], &[u32], &[f64]) {
        self.transpose.as_ref().unwrap_or(&self.forward).parts()
    }

    /// A dense row-major copy of A (small graphs: tests and the Kronecker certificate).
    pub fn to_dense(&self) -> Vec<f64> {
        let n = self.nodes();
        let (rp, ci, v) = self.csr();
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for k in rp[i] as usize..rp[i + 1] as usize {
                a[i * n + ci[k] as usize] = v[k];
            }
        }
        a
    }

    /// Whether A = A^T exactly as stored (always, for an undirected graph).
    pub fn is_symmetric(&self) -> bool {
        self.transpose.is_none()
    }

    /// A proven upper bound on ||A||_2 (Schur's test, module docs), rounded outward.
    pub fn norm_bound(&self) -> f64 {
        self.norm_bound
    }

    /// For a symmetric A, an interval that provably holds its spectrum (Gershgorin's discs
    /// of S^-1 A S, module docs), rounded outward; None for a directed one.
    pub fn spectrum_bounds(&self) -> Option<(f64, f64)> {
        self.spectrum
    }

    /// Checks `condition` on the proven bounds; the error says what is known and needed.
    pub fn satisfies(&self, condition: AdjacencyCondition) -> std::result::Result<(), String> {
        let slack = 1e-9;
        match condition {
            AdjacencyCondition::NormAtMostOne if self.norm_bound <= 1.0 + slack => Ok(()),
            AdjacencyCondition::NormAtMostOne => Err(format!(
                "||A||_2 is only known to be at most {:.6}, and the certificate needs {condition}",
                self.norm_bound
            )),
            AdjacencyCondition::SymmetricSpectrumIn(lo, hi) => match self.spectrum {
                None => Err(format!(
                    "A is not symmetric (a directed graph), and the certificate needs {condition}"
                )),
                Some((a, b)) if a >= lo - slack && b <= hi + slack => Ok(()),
                Some((a, b)) => Err(format!(
                    "A's spectrum is only known to lie in [{a:.6}, {b:.6}], and the certificate needs {condition}"
                )),
            },
        }
    }

    /// Schur's test (module docs) with p_i = 1 / r_i and q_j = 1 / c_j, the square roots of
    /// the row and column weights before normalization (1 for an isolated node of the
    /// shifted normalization, r = 0 there). For a symmetric A, r = c and the column test is
    /// the row test.
    fn schur_test(&self, r: &[f64], c: &[f64], symmetric: bool) -> f64 {
        let weight = |x: f64| if x > 0.0 { 1.0 / x } else { 1.0 };
        let (rp, ci, v) = self.csr();
        let n = self.nodes();
        let rounding = |entries: f64| 1.0 + 4.0 * (entries + 2.0) * f64::EPSILON;
        let mut alpha = 0f64;
        let (mut column, mut count) = if symmetric {
            (Vec::new(), Vec::new())
        } else {
            (vec![0f64; n], vec![0f64; n])
        };
        for i in 0..n {
            let mut row = 0.0;
            for k in rp[i] as usize..rp[i + 1] as usize {
                let j = ci[k] as usize;
                row += v[k].abs() * weight(c[j]);
                if !symmetric {
                    column[j] += v[k].abs() * weight(r[i]);
                    count[j] += 1.0;
                }
            }
            alpha = alpha.max(row / weight(r[i]) * rounding((rp[i + 1] - rp[i]) as f64));
        }
        let beta = if symmetric {
            alpha
        } else {
            (0..n)
                .map(|j| column[j] / weight(c[j]) * rounding(count[j]))
                .fold(0.0, f64::max)
        };
        (alpha * beta).sqrt() * (1.0 + 2.0 * f64::EPSILON)
    }

    /// Gershgorin's discs of S^-1 A S with s_i = 1 / r_i (module docs; symmetric A).
    fn gershgorin(&self, r: &[f64]) -> (f64, f64) {
        let weight = |x: f64| if x > 0.0 { 1.0 / x } else { 1.0 };
        let (rp, ci, v) = self.csr();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for i in 0..self.nodes() {
            let (mut diag, mut radius, mut count) = (0.0, 0.0, 0.0f64);
            for k in rp[i] as usize..rp[i + 1] as usize {
                let j = ci[k] as usize;
                if j == i {
                    diag += v[k];
                } else {
                    radius += v[k].abs() * weight(r[j]) / weight(r[i]);
                }
                count += 1.0;
            }
            let slack = 4.0 * (count + 2.0) * f64::EPSILON;
            lo = lo.min(diag - radius - slack);
            hi = hi.max(diag + radius + slack);
        }
        (lo, hi)
    }

    /// A H for node-major states H [nodes, m] (f32 or f64): the CPU kernel on the CPU,
    /// candle's `index_select` / `index_add` elsewhere (or with [`Backend::TensorOps`]).
    /// Differentiable in H (the backward is A^T times the gradient).
    pub fn apply(self: &Arc<Self>, h: &Tensor, backend: Backend) -> Result<Tensor> {
        self.product(h, backend, false)
    }

    /// A^T H, as [`Adjacency::apply`] (the same product when A is symmetric).
    pub fn apply_transpose(self: &Arc<Self>, h: &Tensor, backend: Backend) -> Result<Tensor> {
        self.product(h, backend, true)
    }

    fn stored(&self, transposed: bool) -> &Csr {
        match (&self.transpose, transposed) {
            (Some(t), true) => t,
            _ => &self.forward,
        }
    }

    fn product(self: &Arc<Self>, h: &Tensor, backend: Backend, transposed: bool) -> Result<Tensor> {
        let (n, _) = h.dims2()?;
        if n != self.nodes() {
            return Err(Error::Shape {
                what: "graph states",
                expected: format!("[{}, m]", self.nodes()),
                actual: h.dims().to_vec(),
            });
        }
        if backend.cpu_kernels(h) {
            return Ok(h.contiguous()?.apply_op1_arc(Arc::new(Box::new(Spmm {
                adjacency: self.clone(),
                transposed,
            })))?);
        }
        self.product_with_ops(h, transposed)
    }

    /// A H (or A^T H) from candle's gather and scatter-add (any device): rows of H gathered
    /// at the column indices, weighted, added into their rows. Differentiable by candle.
    fn product_with_ops(&self, h: &Tensor, transposed: bool) -> Result<Tensor> {
        let (rp, ci, v) = self.stored(transposed).parts();
        let dev = h.device();
        let nnz = v.len();
        let rows: Vec<u32> = (0..self.nodes())
            .flat_map(|i| std::iter::repeat_n(i as u32, (rp[i + 1] - rp[i]) as usize))
            .collect();
        let rows = Tensor::from_vec(rows, nnz, dev)?;
        let cols = Tensor::from_slice(ci, nnz, dev)?;
        let vals = Tensor::from_slice(v, (nnz, 1), dev)?.to_dtype(h.dtype())?;
        let gathered = h.index_select(&cols, 0)?.broadcast_mul(&vals)?;
        Ok(h.zeros_like()?.index_add(&rows, &gathered, 0)?)
    }
}

/// The edges, checked against `nodes`, without self loops.
fn check_edges(
    nodes: usize,
    edges: &[(u32, u32)],
) -> Result<impl Iterator<Item = (u32, u32)> + '_> {
    if nodes == 0 {
        return Err(Error::Config {
            field: "nodes",
            reason: "a graph needs at least one node".into(),
        });
    }
    if nodes > u32::MAX as usize {
        return Err(Error::Config {
            field: "nodes",
            reason: format!("{nodes} nodes do not fit 32-bit indices"),
        });
    }
    if let Some(&(u, v)) = edges
        .iter()
        .find(|&&(u, v)| u as usize >= nodes || v as usize >= nodes)
    {
        return Err(Error::Config {
            field: "edges",
            reason: format!("edge ({u}, {v}) names a node outside 0..{nodes}"),
        });
    }
    Ok(edges.iter().copied().filter(|(u, v)| u != v))
}

/// The candle op of A H (or A^T H) on the CPU ([`crate::cpu::spmm`]).
struct Spmm {
    adjacency: Arc<Adjacency>,
    transposed: bool,
}

impl CustomOp1 for Spmm {
    fn name(&self) -> &'static str {
        "graph-spmm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, m) = l.shape().dims2()?;
        let stored = self.adjacency.stored(self.transposed);
        let (rp, ci, v) = stored.parts();
        let start = l.start_offset();
        let out = match s {
            CpuStorage::F32(h) => CpuStorage::F32(crate::cpu::spmm::spmm(
                rp,
                ci,
                &stored.values_f32,
                &h[start..start + n * m],
                m,
            )),
            CpuStorage::F64(h) => CpuStorage::F64(crate::cpu::spmm::spmm(
                rp,
                ci,
                v,
                &h[start..start + n * m],
                m,
            )),
            _ => candle_core::bail!("graph-spmm: f32 or f64 states only"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // d(A H)^T g = A^T g.
        Ok(Some(grad.contiguous()?.apply_op1_arc(Arc::new(
            Box::new(Spmm {
                adjacency: self.adjacency.clone(),
                transposed: !self.transposed,
            }),
        ))?))
    }
}
