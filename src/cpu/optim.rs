//! The optimizer's CPU path: each variable and its state updated in place, one elementwise
//! pass per tensor (candle's in-place ops), for the rules of [`crate::optim::rule`].

use candle_core::{CpuStorage, InplaceOp3, Layout, Tensor};

use crate::cpu::Elem;
use crate::optim::rule::{Adam, Rule};

/// One optimizer step of variable `p` on the host: the state `m`, `v` (None: zeros)
/// updated in place, then the variable, one elementwise pass each. `step` counts from 1.
#[allow(clippy::too_many_arguments)]
pub(crate) fn host_step(
    rule: Rule,
    step: u64,
    p: &Tensor,
    g: &Tensor,
    m_slot: &mut Option<Tensor>,
    v_slot: &mut Option<Tensor>,
    lr: f64,
    scale: f64,
) -> candle_core::Result<()> {
    {
        let g = g.detach().contiguous()?;
        // A missing state is zeros: the first update then gives what it gives from none.
        let state = |slot: &mut Option<Tensor>| -> candle_core::Result<Tensor> {
            if let Some(t) = slot {
                return Ok(t.clone());
            }
            let zeros = p.zeros_like()?.detach();
            *slot = Some(zeros.clone());
            Ok(zeros)
        };
        let (m, v) = (state(m_slot)?, state(v_slot)?);
        // Beyond i32::MAX steps beta^t is 0 in f64 anyway; `as` would wrap.
        let t = i32::try_from(step).unwrap_or(i32::MAX);
        match rule {
            Rule::Adam(Adam {
                beta1,
                beta2,
                eps,
                weight_decay,
                decoupled,
            }) => {
                let wd = if decoupled { 0.0 } else { weight_decay };
                let grad = Grad { scale, wd };
                m.inplace_op3(
                    &g,
                    p,
                    &HostUpdate::Moment {
                        decay: beta1,
                        gain: 1.0 - beta1,
                        grad,
                    },
                )?;
                v.inplace_op3(
                    &g,
                    p,
                    &HostUpdate::SecondMoment {
                        decay: beta2,
                        gain: 1.0 - beta2,
                        grad,
                    },
                )?;
                p.inplace_op3(
                    &m,
                    &v,
                    &HostUpdate::AdamParam {
                        lr,
                        c1: 1.0 - beta1.powi(t),
                        c2: 1.0 - beta2.powi(t),
                        eps,
                        decay: if decoupled { lr * weight_decay } else { 0.0 },
                    },
                )?;
            }
            Rule::Sgd {
                momentum,
                weight_decay,
                nesterov,
            } => {
                let grad = Grad {
                    scale,
                    wd: weight_decay,
                };
                if momentum > 0.0 {
                    m.inplace_op3(
                        &g,
                        p,
                        &HostUpdate::Moment {
                            decay: momentum,
                            gain: 1.0,
                            grad,
                        },
                    )?;
                }
                p.inplace_op3(
                    &m,
                    &g,
                    &HostUpdate::SgdParam {
                        lr,
                        momentum,
                        nesterov: nesterov || momentum == 0.0,
                        grad,
                    },
                )?;
                // SGD keeps no second moment, and no buffer without momentum.
                *v_slot = None;
                if momentum == 0.0 {
                    *m_slot = None;
                }
            }
        }
        Ok(())
    }
}

/// The gradient as an update uses it: s g + wd p (clipping scale s, L2 penalty wd).
#[derive(Debug, Clone, Copy)]
struct Grad {
    scale: f64,
    wd: f64,
}

/// One elementwise update of the fast path, in place on its first tensor, dst = f(dst, a, b)
/// (T arithmetic, as candle's ops do it); the comments name a and b.
#[derive(Debug, Clone, Copy)]
enum HostUpdate {
    /// A momentum buffer or first moment, a = g, b = p: dst = decay dst + gain (s g + wd p).
    Moment { decay: f64, gain: f64, grad: Grad },
    /// A second moment, a = g, b = p: dst = decay dst + gain (s g + wd p)^2.
    SecondMoment { decay: f64, gain: f64, grad: Grad },
    /// An Adam step, a = m, b = v: dst -= lr (m / c1) / (sqrt(v / c2) + eps) + decay dst.
    AdamParam {
        lr: f64,
        c1: f64,
        c2: f64,
        eps: f64,
        decay: f64,
    },
    /// An SGD step, a = the buffer, b = g: dst -= lr d with d the buffer, or with `nesterov`
    /// (s g + wd dst) + momentum buffer.
    SgdParam {
        lr: f64,
        momentum: f64,
        nesterov: bool,
        grad: Grad,
    },
}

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
        match *self {
            HostUpdate::Moment {
                decay,
                gain,
                grad: g,
            } => {
                for ((d, gv), pv) in dst.iter_mut().zip(a).zip(b) {
                    *d = *d * c(decay) + grad(g, *gv, *pv) * c(gain);
                }
            }
            HostUpdate::SecondMoment {
                decay,
                gain,
                grad: g,
            } => {
                for ((d, gv), pv) in dst.iter_mut().zip(a).zip(b) {
                    let x = grad(g, *gv, *pv);
                    *d = *d * c(decay) + x * x * c(gain);
                }
            }
            HostUpdate::AdamParam {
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
            HostUpdate::SgdParam {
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
