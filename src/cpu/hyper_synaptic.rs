//! u -> W(u) as one CPU op: the hypernetworks of the free variables ([`HyperBank`]) and then
//! a fused parameterization ([`PackedParam`]: the continuous-time [`FusedSynaptic`] or the
//! discrete-time [`crate::cpu::param_discrete::FusedDiscrete`]), each the op of its own
//! module, composed so that the
//! free variables (3 n^2 + n values a sample, 1.6 MB a batch of 128 at n = 32) stay inside the
//! op instead of being a graph node: candle's backward would otherwise allocate a zeroed
//! gradient for that node, add the incoming one to it and keep both.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Tensor, WithDType};

use crate::cpu::hyper::{features_backward, FeaturesBackward, HyperBank};
use crate::cpu::param::FusedSynaptic;
use crate::cpu::{by_dtype, keep, pool, slice, take_kept, with_slices, Elem, SavedActivations};
use crate::profile::{time, Span};

/// A parameterization as a fused CPU op on its free variables packed per row: W from them,
/// their gradient from W's, and the certificate (r, q) its forward leaves.
pub(crate) trait PackedParam: Clone + std::fmt::Debug + Send + Sync + 'static {
    /// The op's name (candle's, for errors and profiles).
    const NAME: &'static str;
    /// n of the n x n W.
    fn n(&self) -> usize;
    /// The free variables of one sample, in the hypernetworks' output order.
    fn packed_len(&self) -> usize;
    /// Whether the forward keeps its intermediates for a backward.
    fn keeps(&self) -> bool;
    /// W [B, n, n] from the packed free variables [B, packed_len].
    fn fwd<T: Elem>(&self, free: &[T], b: usize) -> candle_core::Result<Vec<T>>;
    /// The free variables' gradient from W's.
    fn bwd<T: Elem>(&self, free: &[T], g: &[T], b: usize) -> Vec<T>;
}

/// A [`PackedParam`] alone as a candle op: input its free variables packed per row,
/// [B, packed_len]; output W [B, n, n] (r and q left as by its forward).
#[derive(Debug, Clone)]
pub(crate) struct ParamOp<P>(pub P);

impl<P: PackedParam> CustomOp1 for ParamOp<P> {
    fn name(&self) -> &'static str {
        P::NAME
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, stride) = l1.shape().dims2()?;
        let n = self.0.n();
        if stride != self.0.packed_len() {
            candle_core::bail!(
                "{}: free variables {:?} do not fit n = {n}",
                P::NAME,
                l1.dims()
            )
        }
        let out = by_dtype!(s1.dtype(), P::NAME, T => {
            T::to_cpu_storage_owned(self.0.fwd::<T>(slice(s1, l1)?, b)?)
        });
        Ok((out, Shape::from((b, n, n))))
    }

    fn bwd(&self, free: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let b = free.dims2()?.0;
        Ok(Some(by_dtype!(free.dtype(), P::NAME, T => {
            let df = with_slices::<T, _>(&[free, g], |s| {
                time(Span::ParameterizationBackward, || self.0.bwd::<T>(s[0], s[1], b))
            })?;
            Tensor::from_vec(df, free.dims(), free.device())?
        })))
    }
}

/// The op: inputs u [B, input] and the networks' packed parameters (as for [`HyperBank`],
/// whose outputs must be the free variables of `param`, in its order); output W [B, n, n].
/// r and q are left in `param`'s [`PackedParam::rq`].
#[derive(Debug, Clone)]
pub(crate) struct HyperSynaptic<P = FusedSynaptic> {
    pub bank: HyperBank,
    pub param: P,
    /// The free variables of a training forward, for the backward (`Vec<T>`).
    pub free: SavedActivations,
}

impl<P: PackedParam> HyperSynaptic<P> {
    fn fwd<T: Elem>(&self, u: &[T], p: &[T], b: usize) -> candle_core::Result<Vec<T>> {
        let free = time(Span::Hypernetworks, || self.bank.fwd(u, p, b));
        let w = time(Span::Parameterization, || self.param.fwd(&free, b));
        if self.param.keeps() {
            keep(&self.free, free);
        } else {
            pool::give(free);
        }
        w
    }

    fn bwd<T: Elem>(&self, u: &[T], p: &[T], g: &[T], b: usize) -> (Vec<T>, Vec<T>) {
        let stride = self.param.packed_len();
        let free = take_kept::<Vec<T>>(&self.free)
            .filter(|f| f.len() == b * stride)
            .unwrap_or_else(|| self.bank.fwd(u, p, b));
        let dfree = time(Span::ParameterizationBackward, || {
            self.param.bwd(&free, g, b)
        });
        pool::give(free);
        let grads = time(Span::HypernetworksBackward, || {
            self.bank.bwd(u, p, &dfree, b)
        });
        pool::give(dfree);
        grads
    }
}

impl<P: PackedParam> CustomOp2 for HyperSynaptic<P> {
    fn name(&self) -> &'static str {
        "fused-hypernetworks-synaptic-matrix"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let b = self.bank.check_inputs(l1, l2)?;
        let n = self.param.n();
        if self.bank.total() != self.param.packed_len() {
            candle_core::bail!(
                "hypernetworks + parameterization: networks with {} outputs do not give the free variables of n = {n}",
                self.bank.total()
            )
        }
        let out = by_dtype!(s1.dtype(), "hypernetworks + parameterization", T => {
            T::to_cpu_storage_owned(self.fwd::<T>(slice(s1, l1)?, slice(s2, l2)?, b)?)
        });
        Ok((out, Shape::from((b, n, n))))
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

impl<P: PackedParam> FeaturesBackward for HyperSynaptic<P> {
    fn backward_slices<T: Elem>(&self, u: &[T], p: &[T], g: &[T], b: usize) -> (Vec<T>, Vec<T>) {
        self.bwd(u, p, g, b)
    }
}
