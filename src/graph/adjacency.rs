//! The normalized adjacency matrix of an undirected graph, stored sparse (faer's CSR), and
//! its product with node-major states, `A H` for H [nodes, m].
//!
//! Two normalizations, with Ã the 0/1 adjacency of the undirected graph (no self loops) and
//! D̃ its degree matrix:
//! - [`Normalization::Gcn`]: A = (D̃ + I)^-1/2 (Ã + I) (D̃ + I)^-1/2, Kipf & Welling's; its
//!   spectrum lies in (-1, 1], which the discrete-time graph certificate admits.
//! - [`Normalization::Shifted`]: A = (D̃^-1/2 Ã D̃^-1/2 + I) / 2, the paper's (remark
//!   "Assumptions on Graph Structure"); its spectrum lies in [0, 1], which the
//!   continuous-time Theorem "Contraction of Graph FRNN" needs. An isolated node's row is
//!   that of I / 2.
//!
//! [`Adjacency::spectrum_bounds`] proves the interval on the stored matrix itself: with
//! s_i = sqrt(deg_i), S^-1 A S has A's eigenvalues (a similarity), and Gershgorin's discs of
//! S^-1 A S are centred at a_ii with radii sum_{j != i} |a_ij| s_j / s_i. For both
//! normalizations these rows are those of a row-stochastic matrix (D^-1 (Ã + I), or
//! (I + D̃^-1 Ã) / 2), so the bound is [-1, 1] (respectively [0, 1]) up to rounding, and a
//! matrix that is not normalized fails it.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use faer::sparse::{SparseRowMat, Triplet};

use crate::backend::Backend;
use crate::error::{Error, Result};

/// How the adjacency is normalized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Normalization {
    /// (D̃ + I)^-1/2 (Ã + I) (D̃ + I)^-1/2: spectrum in (-1, 1] (GCN's).
    #[default]
    Gcn,
    /// (D̃^-1/2 Ã D̃^-1/2 + I) / 2: spectrum in [0, 1] (the paper's).
    Shifted,
}

/// A symmetric normalized adjacency matrix, CSR (rows sorted, no duplicates).
#[derive(Debug, Clone)]
pub struct Adjacency {
    matrix: SparseRowMat<u32, f64>,
    values_f32: Vec<f32>,
    /// s_i = sqrt(weight of row i before normalization): the similarity of the spectral bound.
    scale: Vec<f64>,
    normalization: Normalization,
    bounds: (f64, f64),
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
    /// let (lo, hi) = a.spectrum_bounds();
    /// assert!(lo >= -1.0 - 1e-12 && hi <= 1.0 + 1e-12);
    /// # Ok::<(), contractive_deq::Error>(())
    /// ```
    pub fn from_edges(
        nodes: usize,
        edges: &[(u32, u32)],
        normalization: Normalization,
    ) -> Result<Self> {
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
        let mut pairs = Vec::with_capacity(2 * edges.len());
        for &(u, v) in edges {
            if u as usize >= nodes || v as usize >= nodes {
                return Err(Error::Config {
                    field: "edges",
                    reason: format!("edge ({u}, {v}) names a node outside 0..{nodes}"),
                });
            }
            if u != v {
                pairs.push((u, v));
                pairs.push((v, u));
            }
        }
        pairs.sort_unstable();
        pairs.dedup();
        let mut degree = vec![0f64; nodes];
        for &(u, _) in &pairs {
            degree[u as usize] += 1.0;
        }
        // Per normalization: the factor of the edge entries, the per-node inverse square
        // roots they use, and the similarity s of the spectral bound (module docs).
        let (factor, inv, scale): (f64, Vec<f64>, Vec<f64>) = match normalization {
            Normalization::Gcn => (
                1.0,
                degree.iter().map(|d| 1.0 / (d + 1.0).sqrt()).collect(),
                degree.iter().map(|d| (d + 1.0).sqrt()).collect(),
            ),
            Normalization::Shifted => (
                0.5,
                degree
                    .iter()
                    .map(|&d| if d > 0.0 { 1.0 / d.sqrt() } else { 0.0 })
                    .collect(),
                degree.iter().map(|&d| d.max(1.0).sqrt()).collect(),
            ),
        };
        let mut triplets = Vec::with_capacity(pairs.len() + nodes);
        for &(u, v) in &pairs {
            triplets.push(Triplet::new(
                u,
                v,
                factor * inv[u as usize] * inv[v as usize],
            ));
        }
        for (i, &x) in inv.iter().enumerate() {
            let diagonal = match normalization {
                Normalization::Gcn => x * x, // the self loop of Ã + I
                Normalization::Shifted => 0.5,
            };
            triplets.push(Triplet::new(i as u32, i as u32, diagonal));
        }
        let matrix = SparseRowMat::try_new_from_triplets(nodes, nodes, &triplets)
            .map_err(|e| Error::LinAlg(format!("building the sparse adjacency: {e:?}")))?;
        let values_f32 = matrix.val().iter().map(|&v| v as f32).collect();
        let mut adjacency = Adjacency {
            matrix,
            values_f32,
            scale,
            normalization,
            bounds: (0.0, 0.0),
        };
        adjacency.bounds = adjacency.gershgorin();
        Ok(adjacency)
    }

    /// Number of nodes.
    pub fn nodes(&self) -> usize {
        self.matrix.nrows()
    }

    /// Stored entries (both directions of every edge, and the diagonal).
    pub fn nnz(&self) -> usize {
        self.matrix.val().len()
    }

    /// The normalization it was built with.
    pub fn normalization(&self) -> Normalization {
        self.normalization
    }

    /// The faer matrix.
    pub fn matrix(&self) -> &SparseRowMat<u32, f64> {
        &self.matrix
    }

    /// CSR parts: row pointers, column indices, values.
    pub(crate) fn csr(&self) -> (&[u32], &[u32], &[f64]) {
        let s = self.matrix.symbolic();
        (s.row_ptr(), s.col_idx(), self.matrix.val())
    }

    /// The f32 copy of the values (for f32 states).
    pub(crate) fn values_f32(&self) -> &[f32] {
        &self.values_f32
    }

    /// A dense row-major copy (small graphs: tests and the Kronecker certificate).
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

    /// An interval that provably holds A's spectrum (module docs): Gershgorin's discs of
    /// S^-1 A S with the stored similarity s, rounded outward by the accumulated rounding
    /// (computed once, when A is built).
    pub fn spectrum_bounds(&self) -> (f64, f64) {
        self.bounds
    }

    fn gershgorin(&self) -> (f64, f64) {
        let (rp, ci, v) = self.csr();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for i in 0..self.nodes() {
            let (mut diag, mut radius, mut count) = (0.0, 0.0, 0.0f64);
            for k in rp[i] as usize..rp[i + 1] as usize {
                let j = ci[k] as usize;
                if j == i {
                    diag += v[k];
                } else {
                    radius += v[k].abs() * self.scale[j] / self.scale[i];
                }
                count += 1.0;
            }
            let slack = 4.0 * (count + 2.0) * f64::EPSILON;
            lo = lo.min(diag - radius - slack);
            hi = hi.max(diag + radius + slack);
        }
        (lo, hi)
    }

    /// Checks that A is exactly symmetric as stored (the certificates assume A = A^T).
    pub fn is_symmetric(&self) -> bool {
        let (rp, ci, v) = self.csr();
        let n = self.nodes();
        (0..n).all(|i| {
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

    /// A H for node-major states H [nodes, m] (f32 or f64): the CPU kernel on the CPU,
    /// candle's `index_select` / `index_add` elsewhere (or with [`Backend::TensorOps`]).
    /// Differentiable in H (A is symmetric: the backward is A times the gradient).
    pub fn apply(self: &Arc<Self>, h: &Tensor, backend: Backend) -> Result<Tensor> {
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
            })))?);
        }
        self.apply_tensor_ops(h)
    }

    /// A H from candle's gather and scatter-add (any device): rows of H gathered at the
    /// column indices, weighted, added into their rows.
    fn apply_tensor_ops(&self, h: &Tensor) -> Result<Tensor> {
        let (rp, ci, v) = self.csr();
        let dev = h.device();
        let rows: Vec<u32> = (0..self.nodes())
            .flat_map(|i| std::iter::repeat_n(i as u32, (rp[i + 1] - rp[i]) as usize))
            .collect();
        let rows = Tensor::from_vec(rows, self.nnz(), dev)?;
        let cols = Tensor::from_slice(ci, self.nnz(), dev)?;
        let vals = Tensor::from_slice(v, (self.nnz(), 1), dev)?.to_dtype(h.dtype())?;
        let gathered = h.index_select(&cols, 0)?.broadcast_mul(&vals)?;
        Ok(h.zeros_like()?.index_add(&rows, &gathered, 0)?)
    }
}

/// The candle op of A H on the CPU ([`crate::cpu::spmm`]).
struct Spmm {
    adjacency: Arc<Adjacency>,
}

impl CustomOp1 for Spmm {
    fn name(&self) -> &'static str {
        "graph-spmm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, m) = l.shape().dims2()?;
        let (rp, ci, v) = self.adjacency.csr();
        let start = l.start_offset();
        let out = match s {
            CpuStorage::F32(h) => CpuStorage::F32(crate::cpu::spmm::spmm(
                rp,
                ci,
                self.adjacency.values_f32(),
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
        // A is symmetric: d(A H)^T g = A g.
        Ok(Some(grad.contiguous()?.apply_op1_arc(Arc::new(
            Box::new(Spmm {
                adjacency: self.adjacency.clone(),
            }),
        ))?))
    }
}
