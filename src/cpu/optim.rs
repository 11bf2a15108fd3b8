//! The optimizer's CPU path: each variable and its state updated in place, one elementwise
//! pass per tensor (candle's in-place ops), for the rules of [`crate::optim::rule`].

use candle_core::{CpuStorage, InplaceOp3, Layout, Tensor};

use crate::cpu::Elem;
use crate::optim::rule::{Grad, Update};

/// Applies `update` to `dst` in place on the host: dst = f(dst, a, b), one pass (`dst`,
/// `a`, `b` contiguous, one dtype, f32 or f64).
pub(crate) fn update_in_place(
    update: Update,
    dst: &Tensor,
    a: &Tensor,
    b: &Tensor,
) -> candle_core::Result<()> {
    dst.inplace_op3(a, b, &HostUpdate(update))
}

/// The in-place candle op of one [`Update`].
#[derive(Debug, Clone, Copy)]
struct HostUpdate(Update);

impl HostUpdate {
    fn apply<T: Elem>(&self, dst: &mut [T], a: &[T], b: &[T]) {
        let c = |x: f64| T::from_f64(x);
        let grad = |g: Grad, gv: T, pv: T| {
            let sg = if g.scale != 1.0 { gv * c(g.scale) } else { gv };
            if g.wd > 0.0 {
                sg + pv * c(g.wd)
            } else {
                sg
            }
        };
        match self.0 {
            Update::Moment {
                decay,
                gain,
                grad: g,
            } => {
                for ((d, gv), pv) in dst.iter_mut().zip(a).zip(b) {
                    *d = *d * c(decay) + grad(g, *gv, *pv) * c(gain);
                }
            }
            Update::SecondMoment {
                decay,
                gain,
                grad: g,
            } => {
                for ((d, gv), pv) in dst.iter_mut().zip(a).zip(b) {
                    let x = grad(g, *gv, *pv);
                    *d = *d * c(decay) + x * x * c(gain);
                }
            }
            Update::AdamParam {
                lr,
                c1,
                c2,
                eps,
                decay,
            } => {
                for ((d, m), v) in dst.iter_mut().zip(a).zip(b) {
                    let update = (*m / c(c1)) / (c((*v / c(c2)).to_f64().sqrt()) + c(eps));
                    let p = *d;
                    *d = p - update * c(lr);
                    if decay > 0.0 {
                        *d -= p * c(decay);
                    }
                }
            }
            Update::SgdParam {
                lr,
                momentum,
                nesterov,
                grad: g,
            } => {
                for ((d, buf), gv) in dst.iter_mut().zip(a).zip(b) {
                    let dir = if nesterov {
                        grad(g, *gv, *d) + *buf * c(momentum)
                    } else {
                        *buf
                    };
                    *d -= dir * c(lr);
                }
            }
        }
    }
}

impl InplaceOp3 for HostUpdate {
    fn name(&self) -> &'static str {
        "optimizer-update"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<()> {
        let range = |l: &Layout| {
            l.contiguous_offsets().ok_or_else(|| {
                candle_core::Error::Msg("optimizer: tensors must be contiguous".into())
            })
        };
        let (r1, r2, r3) = (range(l1)?, range(l2)?, range(l3)?);
        if r1.1 - r1.0 != r2.1 - r2.0 || r1.1 - r1.0 != r3.1 - r3.0 {
            candle_core::bail!("optimizer: state and gradient sizes differ")
        }
        match (s1, s2, s3) {
            (CpuStorage::F32(d), CpuStorage::F32(a), CpuStorage::F32(b)) => {
                self.apply(&mut d[r1.0..r1.1], &a[r2.0..r2.1], &b[r3.0..r3.1])
            }
            (CpuStorage::F64(d), CpuStorage::F64(a), CpuStorage::F64(b)) => {
                self.apply(&mut d[r1.0..r1.1], &a[r2.0..r2.1], &b[r3.0..r3.1])
            }
            _ => candle_core::bail!("optimizer: f32 or f64 tensors of one dtype expected"),
        }
        Ok(())
    }
}
