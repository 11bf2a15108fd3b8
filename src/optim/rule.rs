//! The update rules as both update paths read them: the tensor-op path of [`super::Optimizer`]
//! and the CPU host loops.

use candle_core::Tensor;

/// [`super::OptimizerConfig`]'s update rule, as the update paths read it.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Rule {
    Adam(Adam),
    Sgd {
        momentum: f64,
        weight_decay: f64,
        nesterov: bool,
    },
}

/// Adam's parameters; `decoupled` is AdamW (decay applied to the weights, not the gradient).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Adam {
    pub(crate) beta1: f64,
    pub(crate) beta2: f64,
    pub(crate) eps: f64,
    pub(crate) weight_decay: f64,
    pub(crate) decoupled: bool,
}

/// The gradient as an update uses it: s g + wd p (clipping scale s, L2 penalty wd).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Grad {
    pub(crate) scale: f64,
    pub(crate) wd: f64,
}

/// One elementwise update dst = f(dst, a, b): the steps a rule is made of. Both update
/// paths run these same steps, the tensor-op path as candle ops ([`Update::tensors`]) and
/// the CPU path in place on host slices (`cpu::optim`).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Update {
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

/// The tensors an update writes or reads: the first moment (or momentum buffer), the second
/// moment, the parameter, the gradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Slot {
    M,
    V,
    P,
    G,
}

/// One step of `rule` for one variable, at optimizer step `step` (from 1), learning rate `lr`
/// and gradient scale `scale`: the updates in order, each (target, update, a, b).
pub(crate) fn plan(rule: Rule, step: u64, lr: f64, scale: f64) -> Vec<(Slot, Update, Slot, Slot)> {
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
            let grad = Grad {
                scale,
                wd: if decoupled { 0.0 } else { weight_decay },
            };
            vec![
                (
                    Slot::M,
                    Update::Moment {
                        decay: beta1,
                        gain: 1.0 - beta1,
                        grad,
                    },
                    Slot::G,
                    Slot::P,
                ),
                (
                    Slot::V,
                    Update::SecondMoment {
                        decay: beta2,
                        gain: 1.0 - beta2,
                        grad,
                    },
                    Slot::G,
                    Slot::P,
                ),
                (
                    Slot::P,
                    Update::AdamParam {
                        lr,
                        c1: 1.0 - beta1.powi(t),
                        c2: 1.0 - beta2.powi(t),
                        eps,
                        decay: if decoupled { lr * weight_decay } else { 0.0 },
                    },
                    Slot::M,
                    Slot::V,
                ),
            ]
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
            let mut steps = Vec::with_capacity(2);
            if momentum > 0.0 {
                let m = Update::Moment {
                    decay: momentum,
                    gain: 1.0,
                    grad,
                };
                steps.push((Slot::M, m, Slot::G, Slot::P));
            }
            // Without momentum the buffer is zeros and the Nesterov form is plain SGD.
            let p = Update::SgdParam {
                lr,
                momentum,
                nesterov: nesterov || momentum == 0.0,
                grad,
            };
            steps.push((Slot::P, p, Slot::M, Slot::G));
            steps
        }
    }
}

impl Grad {
    fn tensors(&self, g: &Tensor, p: &Tensor) -> candle_core::Result<Tensor> {
        let sg = if self.scale != 1.0 {
            (g * self.scale)?
        } else {
            g.clone()
        };
        if self.wd > 0.0 {
            sg + (p * self.wd)?
        } else {
            Ok(sg)
        }
    }
}

impl Update {
    /// The update as candle ops: the new value of dst.
    pub(crate) fn tensors(
        &self,
        dst: &Tensor,
        a: &Tensor,
        b: &Tensor,
    ) -> candle_core::Result<Tensor> {
        match *self {
            Update::Moment { decay, gain, grad } => (dst * decay)? + (grad.tensors(a, b)? * gain)?,
            Update::SecondMoment { decay, gain, grad } => {
                (dst * decay)? + (grad.tensors(a, b)?.sqr()? * gain)?
            }
            Update::AdamParam {
                lr,
                c1,
                c2,
                eps,
                decay,
            } => {
                let update = ((a / c1)? / ((b / c2)?.sqrt()? + eps)?)?;
                let next = (dst - (update * lr)?)?;
                if decay > 0.0 {
                    next - (dst * decay)?
                } else {
                    Ok(next)
                }
            }
            Update::SgdParam {
                lr,
                momentum,
                nesterov,
                grad,
            } => {
                let dir = if nesterov {
                    (grad.tensors(b, dst)? + (a * momentum)?)?
                } else {
                    a.clone()
                };
                dst - (dir * lr)?
            }
        }
    }
}
