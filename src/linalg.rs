//! Batched dense linear algebra as differentiable candle ops (CPU kernels on faer).
//!
//! The parameterization needs (I + M)^-1 (I - M) per sample and the direct adjoint solve
//! needs (I - W^T J)^-1 g per sample: both are `batched_solve`.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use faer::prelude::*;
use rayon::prelude::*;

use crate::backend::Backend;
use crate::error::{check_float, Error, Result};

/// Solves A X = R for every sample: `a` is [B, n, n], `r` is [B, n, k]; returns X, [B, n, k].
///
/// Differentiable in both arguments: dR = A^-T G and dA = -A^-T G X^T.
/// Each system is factored with partial-pivoting LU (faer), samples in parallel.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let a = Tensor::new(&[[[2.0f64, 0.0], [0.0, 4.0]]], &Device::Cpu)?;
/// let r = Tensor::new(&[[[2.0f64], [2.0]]], &Device::Cpu)?;
/// let x = contractive_deq::linalg::batched_solve(&a, &r)?;
/// assert_eq!(x.to_vec3::<f64>()?, vec![vec![vec![1.0], vec![0.5]]]);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
pub fn batched_solve(a: &Tensor, r: &Tensor) -> Result<Tensor> {
    batched_solve_on(a, r, Backend::default())
}

/// [`batched_solve`] on `backend`: the LU kernel where the CPU kernels run, else
/// [`gauss_jordan`] in candle tensor ops (the path of every other device).
pub fn batched_solve_on(a: &Tensor, r: &Tensor, backend: Backend) -> Result<Tensor> {
    check_float("batched_solve: A", a)?;
    let (b, n) = match a.dims() {
        &[b, n, m] if n == m => (b, n),
        d => {
            return Err(Error::Shape {
                what: "batched_solve: A",
                expected: "[batch, n, n]".into(),
                actual: d.to_vec(),
            })
        }
    };
    match r.dims() {
        &[rb, rn, _] if rb == b && rn == n => {}
        d => {
            return Err(Error::Shape {
                what: "batched_solve: right-hand side",
                expected: format!("[{b}, {n}, k]"),
                actual: d.to_vec(),
            })
        }
    }
    if r.dtype() != a.dtype() {
        return Err(Error::DType {
            what: "batched_solve: right-hand side",
            expected: if a.dtype() == DType::F32 {
                "f32 (as A)"
            } else {
                "f64 (as A)"
            },
            actual: r.dtype(),
        });
    }
    if !backend.cpu_kernels(a) {
        return gauss_jordan(a, r);
    }
    let a = a.contiguous()?;
    let r = r.contiguous()?;
    Ok(a.apply_op2(&r, BatchedSolve)?)
}

/// Solves A X = R by Gauss-Jordan elimination without pivoting, in candle tensor ops (any
/// device, differentiable by autograd). It is the path off the CPU.
///
/// Without pivoting it needs non-zero leading principal minors. That holds for the systems of
/// this crate: I + M of the Cayley transform has a positive definite symmetric part, and the
/// Peaceman-Rachford matrix (1 + a) I - a W is diagonally similar (by Q^{1/2}) to one that
/// has, and a diagonal similarity keeps the leading principal minors.
pub fn gauss_jordan(a: &Tensor, r: &Tensor) -> Result<Tensor> {
    let n = a.dims()[1];
    let mut a = a.clone();
    let mut x = r.clone();
    for k in 0..n {
        let pivot = a.narrow(1, k, 1)?.narrow(2, k, 1)?; // [B, 1, 1]
        let row_a = a.narrow(1, k, 1)?.broadcast_div(&pivot)?; // [B, 1, n]
        let row_x = x.narrow(1, k, 1)?.broadcast_div(&pivot)?; // [B, 1, k]
        let col = a.narrow(2, k, 1)?; // [B, n, 1]
                                      // Subtract col * row from every row, then put the normalized row back at k.
        let keep = Tensor::from_vec(
            (0..n)
                .map(|i| if i == k { 0.0f64 } else { 1.0 })
                .collect::<Vec<_>>(),
            (1, n, 1),
            a.device(),
        )?
        .to_dtype(a.dtype())?;
        let onehot = (1.0 - &keep)?;
        a = (a - col.broadcast_mul(&row_a)?.broadcast_mul(&keep)?)?;
        x = (x - col.broadcast_mul(&row_x)?.broadcast_mul(&keep)?)?;
        a = (a.broadcast_mul(&keep)? + row_a.broadcast_mul(&onehot)?)?;
        x = (x.broadcast_mul(&keep)? + row_x.broadcast_mul(&onehot)?)?;
    }
    Ok(x)
}

struct BatchedSolve;

fn contiguous_slice<'a, T>(v: &'a [T], l: &Layout) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&v[start..end]),
        None => candle_core::bail!("batched_solve: expected contiguous inputs"),
    }
}

/// Solves each system in `a` (b blocks of n x n, row-major) for the k right-hand sides in `r`.
fn solve_all<T>(a: &[T], r: &[T], b: usize, n: usize, k: usize) -> candle_core::Result<Vec<T>>
where
    T: faer::traits::RealField + Copy + Send + Sync,
{
    let mut out = vec![T::zero_impl(); b * n * k];
    let failures: usize = out
        .par_chunks_mut(n * k)
        .enumerate()
        .map(|(s, out)| {
            let am = MatRef::from_row_major_slice(&a[s * n * n..(s + 1) * n * n], n, n);
            let mut x = Mat::from_fn(n, k, |i, j| r[s * n * k + i * k + j]);
            let lu = am.partial_piv_lu();
            lu.solve_in_place(x.as_mut());
            let mut bad = 0usize;
            for i in 0..n {
                for j in 0..k {
                    let v = x[(i, j)];
                    if !T::is_finite_impl(&v) {
                        bad = 1;
                    }
                    out[i * k + j] = v;
                }
            }
            bad
        })
        .sum();
    if failures > 0 {
        candle_core::bail!("batched_solve: {failures} of {b} systems are singular or non-finite")
    }
    Ok(out)
}

impl CustomOp2 for BatchedSolve {
    fn name(&self) -> &'static str {
        "batched-solve"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, n, _) = l1.shape().dims3()?;
        let (_, _, k) = l2.shape().dims3()?;
        let out = match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(r)) => CpuStorage::F32(solve_all(
                contiguous_slice(a, l1)?,
                contiguous_slice(r, l2)?,
                b,
                n,
                k,
            )?),
            (CpuStorage::F64(a), CpuStorage::F64(r)) => CpuStorage::F64(solve_all(
                contiguous_slice(a, l1)?,
                contiguous_slice(r, l2)?,
                b,
                n,
                k,
            )?),
            _ => candle_core::bail!("batched_solve: f32 or f64 inputs of one dtype expected"),
        };
        Ok((out, Shape::from((b, n, k))))
    }

    fn bwd(
        &self,
        a: &Tensor,
        _r: &Tensor,
        x: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let at = a.transpose(1, 2)?.contiguous()?;
        let grad_r = at.apply_op2(&grad.contiguous()?, BatchedSolve)?;
        let grad_a = grad_r.matmul(&x.transpose(1, 2)?)?.neg()?;
        Ok((Some(grad_a), Some(grad_r)))
    }
}

/// An identity matrix broadcast to [batch, n, n].
pub fn batched_eye(
    batch: usize,
    n: usize,
    dtype: DType,
    device: &candle_core::Device,
) -> Result<Tensor> {
    Ok(Tensor::eye(n, dtype, device)?
        .unsqueeze(0)?
        .broadcast_as((batch, n, n))?)
}

/// A scalar function applied to a symmetric matrix through its eigendecomposition,
/// f(A) = U f(Lambda) U^T ([`sym_fn`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatrixFunction {
    /// A^{1/2} (A positive definite).
    Sqrt,
    /// A^{-1/2} (A positive definite).
    InvSqrt,
}

impl MatrixFunction {
    fn f(self, x: f64) -> f64 {
        match self {
            MatrixFunction::Sqrt => x.sqrt(),
            MatrixFunction::InvSqrt => 1.0 / x.sqrt(),
        }
    }
    fn df(self, x: f64) -> f64 {
        match self {
            MatrixFunction::Sqrt => 0.5 / x.sqrt(),
            MatrixFunction::InvSqrt => -0.5 / (x * x.sqrt()),
        }
    }
}

/// f(A) for every sample of a symmetric positive definite `a` [B, n, n] (the symmetric part
/// is used), differentiable: the backward is the Daleckii-Krein formula
/// dA = U (F o (U^T G U)) U^T with F_ij = (f(l_i) - f(l_j)) / (l_i - l_j) (f'(l_i) when the
/// eigenvalues coincide). CPU only (faer's symmetric eigendecomposition, in f64); a matrix
/// with an eigenvalue <= 0 is an error.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use contractive_deq::linalg::{sym_fn, MatrixFunction};
/// let a = Tensor::new(&[[[4.0f64, 0.0], [0.0, 9.0]]], &Device::Cpu)?;
/// let s = sym_fn(&a, MatrixFunction::Sqrt)?;
/// assert_eq!(s.to_vec3::<f64>()?, vec![vec![vec![2.0, 0.0], vec![0.0, 3.0]]]);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
pub fn sym_fn(a: &Tensor, f: MatrixFunction) -> Result<Tensor> {
    check_float("sym_fn: A", a)?;
    match a.dims() {
        &[_, n, m] if n == m => {}
        d => {
            return Err(Error::Shape {
                what: "sym_fn: A",
                expected: "[batch, n, n]".into(),
                actual: d.to_vec(),
            })
        }
    }
    // Not a choice of implementation: the eigendecomposition exists on the CPU only, for
    // either backend.
    if !a.device().is_cpu() {
        return Err(Error::LinAlg(
            "sym_fn (an eigendecomposition) runs on the CPU only: use the default Cayley / square forms of the parameterization on other devices".into(),
        ));
    }
    Ok(a.contiguous()?.apply_op1(SymFn(f))?)
}

struct SymFn(MatrixFunction);

/// Per sample: eigenvalues and eigenvectors (row-major U) of sym(A), in f64.
fn eigen_all(a: &[f64], b: usize, n: usize) -> candle_core::Result<Vec<(Vec<f64>, Vec<f64>)>> {
    (0..b)
        .into_par_iter()
        .map(|s| {
            let blk = &a[s * n * n..(s + 1) * n * n];
            let m = Mat::<f64>::from_fn(n, n, |i, j| 0.5 * (blk[i * n + j] + blk[j * n + i]));
            let e = m.self_adjoint_eigen(faer::Side::Lower).map_err(|e| {
                candle_core::Error::Msg(format!("sym_fn: eigendecomposition: {e:?}"))
            })?;
            let lam: Vec<f64> = (0..n).map(|i| e.S()[i]).collect();
            if !lam.iter().all(|&l| l > 0.0 && l.is_finite()) {
                candle_core::bail!(
                    "sym_fn: the matrix of sample {s} is not positive definite (eigenvalues {:?})",
                    &lam[..lam.len().min(3)]
                );
            }
            let u: Vec<f64> = (0..n * n).map(|k| e.U()[(k / n, k % n)]).collect();
            Ok((lam, u))
        })
        .collect()
}

fn to_f64_vec(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<f64>> {
    Ok(match s {
        CpuStorage::F32(v) => contiguous_slice(v, l)?.iter().map(|&x| x as f64).collect(),
        CpuStorage::F64(v) => contiguous_slice(v, l)?.to_vec(),
        _ => candle_core::bail!("sym_fn: f32 or f64 expected"),
    })
}

/// U diag(d) U^T, row-major.
fn u_diag_ut(u: &[f64], d: &[f64], n: usize) -> Vec<f64> {
    let mut out = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            out[i * n + j] = (0..n).map(|k| u[i * n + k] * d[k] * u[j * n + k]).sum();
        }
    }
    out
}

impl candle_core::CustomOp1 for SymFn {
    fn name(&self) -> &'static str {
        "sym-fn"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, n, _) = l.shape().dims3()?;
        let a = to_f64_vec(s, l)?;
        let eig = eigen_all(&a, b, n)?;
        let mut out = Vec::with_capacity(b * n * n);
        for (lam, u) in &eig {
            let fl: Vec<f64> = lam.iter().map(|&x| self.0.f(x)).collect();
            out.extend(u_diag_ut(u, &fl, n));
        }
        let st = match s {
            CpuStorage::F32(_) => CpuStorage::F32(out.iter().map(|&x| x as f32).collect()),
            _ => CpuStorage::F64(out),
        };
        Ok((st, Shape::from((b, n, n))))
    }

    fn bwd(&self, a: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (b, n, _) = a.dims3()?;
        let av = a.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
        let gv = grad.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
        let eig = eigen_all(&av, b, n)?;
        let mut out = Vec::with_capacity(b * n * n);
        for (s, (lam, u)) in eig.iter().enumerate() {
            let g = &gv[s * n * n..(s + 1) * n * n];
            // H = U^T sym(G) U, then F o H, then U (F o H) U^T.
            let um = Mat::<f64>::from_fn(n, n, |i, j| u[i * n + j]);
            let gs = Mat::<f64>::from_fn(n, n, |i, j| 0.5 * (g[i * n + j] + g[j * n + i]));
            let mut h = um.transpose() * &gs * &um;
            for i in 0..n {
                for j in 0..n {
                    let (li, lj) = (lam[i], lam[j]);
                    let fij = if (li - lj).abs() <= 1e-12 * li.abs().max(lj.abs()) {
                        self.0.df(0.5 * (li + lj))
                    } else {
                        (self.0.f(li) - self.0.f(lj)) / (li - lj)
                    };
                    h[(i, j)] *= fij;
                }
            }
            let d = &um * &h * um.transpose();
            for i in 0..n {
                for j in 0..n {
                    out.push(d[(i, j)]);
                }
            }
        }
        Ok(Some(
            Tensor::from_vec(out, (b, n, n), a.device())?.to_dtype(a.dtype())?,
        ))
    }
}
