//! The trunk's blocks in sequence as one op.

use super::*;

impl PackedBackward for FusedTrunk {
    fn backward_slices<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        y: &[T],
        g: &[T],
        d: (usize, usize, usize, usize),
        want_dx: bool,
    ) -> (Vec<T>, Vec<T>) {
        self.bwd(x, params, y, g, d, want_dx)
    }
}

/// Blocks applied in sequence as one op, their parameters packed end to end (each block's
/// [`FusedBlock::packed_len`] values in turn): x -> block 1 -> ... -> the last block's pooled
/// output. The intermediate outputs and their gradients stay inside the op: as separate graph
/// nodes, each intermediate gradient would be allocated, zeroed and added to by candle's
/// backward (some 12 MB of memory traffic per CIFAR-10 training step).
#[derive(Clone)]
pub struct FusedTrunk {
    /// The blocks, first to last; each block's input channels are the previous one's outputs.
    pub blocks: Vec<FusedBlock>,
    /// The intermediate outputs of a training forward (type-erased `Vec<Vec<T>>`), kept for
    /// the backward.
    pub saved: SavedActivations,
}

impl FusedTrunk {
    /// The op for `blocks`.
    pub fn new(blocks: Vec<FusedBlock>) -> Self {
        FusedTrunk {
            blocks,
            saved: Default::default(),
        }
    }

    /// Length of the packed parameter vector.
    pub fn packed_len(&self) -> usize {
        self.blocks.iter().map(FusedBlock::packed_len).sum()
    }

    /// Each block's input dims, for an input of dims `d`.
    fn dims(&self, d: (usize, usize, usize, usize)) -> Vec<(usize, usize, usize, usize)> {
        let mut out = Vec::with_capacity(self.blocks.len());
        let mut d = d;
        for blk in &self.blocks {
            out.push(d);
            d = blk.output_dims(d);
        }
        out
    }

    /// Each block's slice of the packed parameters.
    fn split<'a, T>(&self, p: &'a [T]) -> Vec<&'a [T]> {
        let mut rest = p;
        self.blocks
            .iter()
            .map(|blk| {
                let (mine, r) = rest.split_at(blk.packed_len());
                rest = r;
                mine
            })
            .collect()
    }

    /// Every block's output (the last is the op's).
    fn forward_all<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        d: (usize, usize, usize, usize),
    ) -> Vec<Vec<T>> {
        let mut outs: Vec<Vec<T>> = Vec::with_capacity(self.blocks.len());
        for ((blk, p), d) in self.blocks.iter().zip(self.split(params)).zip(self.dims(d)) {
            let input: &[T] = outs.last().map(|v| &v[..]).unwrap_or(x);
            let y = blk.fwd(input, p, d);
            outs.push(y);
        }
        outs
    }

    fn fwd<T: Elem>(&self, x: &[T], params: &[T], d: (usize, usize, usize, usize)) -> Vec<T> {
        let mut outs = self.forward_all(x, params, d);
        let last = outs.pop().unwrap_or_default();
        let training = self.blocks.iter().any(|b| b.bn.running.is_none());
        if training {
            keep(&self.saved, outs);
        } else {
            // Evaluation needs no intermediate output again: the next batch reuses them.
            for m in outs {
                pool::give(m);
            }
        }
        last
    }

    /// (dx or empty, dparams) for upstream g, with `y` the forward's output.
    fn bwd<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        y: &[T],
        g: &[T],
        d: (usize, usize, usize, usize),
        want_dx: bool,
    ) -> (Vec<T>, Vec<T>) {
        let n = self.blocks.len();
        let kept = take_kept::<Vec<Vec<T>>>(&self.saved).filter(|v| v.len() + 1 == n);
        let mids = match kept {
            Some(v) => v,
            None => {
                // No kept training forward: redo it (each block then keeps its own
                // intermediates and statistics again).
                let mut all = self.forward_all(x, params, d);
                all.pop();
                all
            }
        };
        let (dims, ps) = (self.dims(d), self.split(params));
        let mut dparams: Vec<Vec<T>> = vec![Vec::new(); n];
        // The gradient with respect to block i's output: g for the last block, else the
        // input gradient of block i + 1.
        let mut grad: Vec<T> = Vec::new();
        for i in (0..n).rev() {
            let input: &[T] = if i == 0 { x } else { &mids[i - 1] };
            let (out, gi): (&[T], &[T]) = if i + 1 == n {
                (y, g)
            } else {
                (&mids[i], &grad)
            };
            let need_dx = i > 0 || want_dx;
            let (dx, dp) = self.blocks[i].bwd(input, ps[i], out, gi, dims[i], need_dx);
            dparams[i] = dp;
            pool::give(std::mem::replace(&mut grad, dx));
        }
        for m in mids {
            pool::give(m);
        }
        (if want_dx { grad } else { Vec::new() }, dparams.concat())
    }
}

impl candle_core::CustomOp2 for FusedTrunk {
    fn name(&self) -> &'static str {
        "fused-trunk"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = dims4(l1)?;
        let last = self
            .blocks
            .last()
            .ok_or_else(|| candle_core::Error::Msg("fused trunk: no blocks".into()))?;
        if l2.dims() != [self.packed_len()] {
            candle_core::bail!(
                "fused trunk: parameters {:?}, expected [{}]",
                l2.dims(),
                self.packed_len()
            )
        }
        let dims = self.dims(d);
        for (i, (blk, bd)) in self.blocks.iter().zip(&dims).enumerate() {
            if let Some(why) = blk.input_mismatch(*bd) {
                candle_core::bail!("fused trunk: block {} {why}", i + 1)
            }
        }
        let out_d = last.output_dims(dims[dims.len() - 1]);
        let out = by_dtype!(s1.dtype(), "fused trunk", T => T::to_cpu_storage_owned(
            self.fwd::<T>(slice(s1, l1)?, slice(s2, l2)?, d)
        ));
        Ok((out, Shape::from(out_d)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        packed_backward(self, x, params, res, g)
    }
}

/// Applies a [`FusedTrunk`] to x with all its blocks' parameters packed in `params`.
pub fn fused_trunk(x: &Tensor, params: &Tensor, trunk: FusedTrunk) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2(&params.contiguous()?, trunk)
}
