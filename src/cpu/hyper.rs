//! The five hypernetworks of [`crate::layers::deq::ContractiveDeq`] (equal hidden sizes, different
//! output sizes) as one fused CPU op with a hand-written backward: the batch's rows are split
//! between threads and every layer of every network is one small matrix product on them,
//! instead of some ninety small candle ops (forward and backward) with their graph nodes.
//! The candle-nn [`crate::layers::mlp::Mlp`] path stays the general case and the reference.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{by_dtype, gemm, slice, with_slices, Elem};

/// The op: inputs u [B, input] and the networks' parameters packed in one vector (per network,
/// per layer: weight [out, in] row-major, then bias [out]); output [B, sum of outputs], the
/// networks' outputs side by side.
#[derive(Debug, Clone)]
pub(crate) struct HyperBank {
    pub input: usize,
    pub hidden: Vec<usize>,
    pub outputs: Vec<usize>,
}

impl HyperBank {
    /// (in, out) of each layer of a network with output size `o`.
    fn layers(&self, o: usize) -> Vec<(usize, usize)> {
        let mut dims = Vec::with_capacity(self.hidden.len() + 1);
        let mut fan_in = self.input;
        for &h in &self.hidden {
            dims.push((fan_in, h));
            fan_in = h;
        }
        dims.push((fan_in, o));
        dims
    }

    /// Length of the packed parameter vector.
    pub fn packed_len(&self) -> usize {
        self.outputs
            .iter()
            .flat_map(|&o| self.layers(o))
            .map(|(i, o)| o * i + o)
            .sum()
    }

    /// The batch size, when u (`l1`) and the parameters (`l2`) fit the networks.
    pub(crate) fn check_inputs(&self, l1: &Layout, l2: &Layout) -> candle_core::Result<usize> {
        let (b, input) = l1.shape().dims2()?;
        if input != self.input || l2.dims() != [self.packed_len()] {
            candle_core::bail!(
                "hypernetwork kernel: input {:?} / parameters {:?} do not fit input size {} and {} parameters",
                l1.dims(),
                l2.dims(),
                self.input,
                self.packed_len()
            )
        }
        Ok(b)
    }

    pub(crate) fn total(&self) -> usize {
        self.outputs.iter().sum()
    }

    /// The activations of network `net` (`p` its parameters) on the m rows `x`: per layer its
    /// input, then (with `output`) the output. Hidden layers are followed by ReLU. The
    /// backward needs only the layers' inputs: the output layer, the widest (n x n values
    /// a row), is not recomputed there.
    fn forward_net<T: Elem>(
        &self,
        o: usize,
        p: &[T],
        x: &[T],
        m: usize,
        output: bool,
    ) -> Vec<Vec<T>> {
        let dims = self.layers(o);
        let mut acts = vec![x.to_vec()];
        let mut off = 0;
        let upto = if output { dims.len() } else { dims.len() - 1 };
        for (l, &(fi, fo)) in dims.iter().enumerate().take(upto) {
            let (w, b) = (
                &p[off..off + fo * fi],
                &p[off + fo * fi..off + fo * fi + fo],
            );
            off += fo * fi + fo;
            let mut z = vec![T::ZERO; m * fo];
            for row in z.chunks_mut(fo) {
                row.copy_from_slice(b);
            }
            gemm(&mut z, m, fo, fi, &acts[l], false, w, true, true);
            if l + 1 < dims.len() {
                for v in &mut z {
                    if *v < T::ZERO {
                        *v = T::ZERO;
                    }
                }
            }
            acts.push(z);
        }
        acts
    }

    pub(crate) fn fwd<T: Elem>(&self, u: &[T], p: &[T], b: usize) -> Vec<T> {
        let (total, run) = (self.total(), crate::cpu::run_len(b));
        // Every element is written (the networks' outputs side by side fill each row).
        let mut out = crate::cpu::pool::take::<T>(b * total);
        out.par_chunks_mut(run * total)
            .enumerate()
            .for_each(|(t, chunk)| {
                let m = chunk.len() / total;
                let x = &u[t * run * self.input..(t * run + m) * self.input];
                let (mut poff, mut col) = (0, 0);
                for &o in &self.outputs {
                    let plen: usize = self.layers(o).iter().map(|(i, o)| o * i + o).sum();
                    let acts = self.forward_net(o, &p[poff..poff + plen], x, m, true);
                    let y = &acts[acts.len() - 1];
                    for (r, row) in chunk.chunks_mut(total).enumerate() {
                        row[col..col + o].copy_from_slice(&y[r * o..(r + 1) * o]);
                    }
                    poff += plen;
                    col += o;
                }
            });
        out
    }

    /// (du, dparams) for upstream g [B, total].
    pub(crate) fn bwd<T: Elem>(&self, u: &[T], p: &[T], g: &[T], b: usize) -> (Vec<T>, Vec<T>) {
        let (total, run, plen_all) = (self.total(), crate::cpu::run_len(b), self.packed_len());
        let mut du = vec![T::ZERO; b * self.input];
        let chunks = b.div_ceil(run);
        let mut partial = vec![T::ZERO; chunks * plen_all];
        du.par_chunks_mut(run * self.input)
            .zip(partial.par_chunks_mut(plen_all))
            .enumerate()
            .for_each(|(t, (du, dp))| {
                let m = du.len() / self.input;
                let x = &u[t * run * self.input..(t * run + m) * self.input];
                let gr = &g[t * run * total..(t * run + m) * total];
                let (mut poff, mut col) = (0, 0);
                for &o in &self.outputs {
                    let dims = self.layers(o);
                    let plen: usize = dims.iter().map(|(i, o)| o * i + o).sum();
                    let pn = &p[poff..poff + plen];
                    let acts = self.forward_net(o, pn, x, m, false);
                    // The upstream gradient of this network's output columns (row by row:
                    // an iterator chain of the elements compiled to a push per element).
                    let mut gl = vec![T::ZERO; m * o];
                    for (dst, row) in gl.chunks_mut(o).zip(gr.chunks(total)) {
                        dst.copy_from_slice(&row[col..col + o]);
                    }
                    // Layer offsets within this network's parameters.
                    let mut offs = Vec::with_capacity(dims.len());
                    let mut off = 0;
                    for &(fi, fo) in &dims {
                        offs.push(off);
                        off += fo * fi + fo;
                    }
                    for l in (0..dims.len()).rev() {
                        let (fi, fo) = dims[l];
                        let w = &pn[offs[l]..offs[l] + fo * fi];
                        let dpl = &mut dp[poff + offs[l]..poff + offs[l] + fo * fi + fo];
                        let (dw, db) = dpl.split_at_mut(fo * fi);
                        gemm(dw, fo, fi, m, &gl, true, &acts[l], false, true);
                        for row in gl.chunks(fo) {
                            for (d, v) in db.iter_mut().zip(row) {
                                *d += *v;
                            }
                        }
                        if l > 0 {
                            let mut ga = vec![T::ZERO; m * fi];
                            gemm(&mut ga, m, fi, fo, &gl, false, w, false, false);
                            // Through the ReLU: acts[l] is the layer's (rectified) input.
                            for (gv, av) in ga.iter_mut().zip(&acts[l]) {
                                if !(*av > T::ZERO) {
                                    *gv = T::ZERO;
                                }
                            }
                            gl = ga;
                        } else {
                            gemm(du, m, fi, fo, &gl, false, w, false, true);
                        }
                    }
                    poff += plen;
                    col += o;
                }
            });
        let dp = crate::cpu::reduce_chunks(&partial, plen_all);
        (du, dp)
    }
}

impl CustomOp2 for HyperBank {
    fn name(&self) -> &'static str {
        "fused-hypernetworks"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let b = self.check_inputs(l1, l2)?;
        let out = by_dtype!(s1.dtype(), "hypernetwork kernel", T => {
            T::to_cpu_storage_owned(self.fwd::<T>(slice(s1, l1)?, slice(s2, l2)?, b))
        });
        Ok((out, Shape::from((b, self.total()))))
    }

    fn bwd(
        &self,
        u: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        features_backward(self, u, p, g)
    }
}

/// An op on (u [B, input], packed parameters) whose backward gives (du, dparams) from host
/// slices: [`HyperBank`] and [`crate::cpu::hyper_synaptic::HyperSynaptic`].
pub(crate) trait FeaturesBackward {
    fn backward_slices<T: Elem>(&self, u: &[T], p: &[T], g: &[T], b: usize) -> (Vec<T>, Vec<T>);
}

impl FeaturesBackward for HyperBank {
    fn backward_slices<T: Elem>(&self, u: &[T], p: &[T], g: &[T], b: usize) -> (Vec<T>, Vec<T>) {
        crate::profile::time(crate::profile::Span::HypernetworksBackward, || {
            self.bwd(u, p, g, b)
        })
    }
}

/// `CustomOp2::bwd` of the [`FeaturesBackward`] ops: the slices' backward, as tensors.
pub(crate) fn features_backward<O: FeaturesBackward>(
    op: &O,
    u: &Tensor,
    p: &Tensor,
    g: &Tensor,
) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
    let (b, input) = u.dims2()?;
    let (du, dp) = by_dtype!(u.dtype(), "hypernetwork backward", T => {
        let (du, dp) = with_slices::<T, _>(&[u, p, g], |s| {
            op.backward_slices::<T>(s[0], s[1], s[2], b)
        })?;
        (
            Tensor::from_vec(du, (b, input), u.device())?,
            Tensor::from_vec(dp, p.dims(), p.device())?,
        )
    });
    Ok((Some(du), Some(dp)))
}
