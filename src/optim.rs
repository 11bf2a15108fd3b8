//! Optimizers whose state can be saved and restored exactly (candle's AdamW keeps its moments
//! private): Adam, AdamW and SGD with momentum, and gradient clipping by global norm.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Optimizer settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum OptimizerConfig {
    /// Adam with L2 weight decay added to the gradient.
    Adam {
        /// Base learning rate.
        lr: f64,
        /// First-moment decay.
        #[serde(default = "beta1")]
        beta1: f64,
        /// Second-moment decay.
        #[serde(default = "beta2")]
        beta2: f64,
        /// Denominator epsilon.
        #[serde(default = "adam_eps")]
        eps: f64,
        /// L2 penalty.
        #[serde(default)]
        weight_decay: f64,
    },
    /// Adam with decoupled weight decay.
    AdamW {
        /// Base learning rate.
        lr: f64,
        /// First-moment decay.
        #[serde(default = "beta1")]
        beta1: f64,
        /// Second-moment decay.
        #[serde(default = "beta2")]
        beta2: f64,
        /// Denominator epsilon.
        #[serde(default = "adam_eps")]
        eps: f64,
        /// Decoupled weight decay.
        #[serde(default = "adamw_wd")]
        weight_decay: f64,
    },
    /// SGD with momentum (PyTorch's convention: no dampening).
    Sgd {
        /// Base learning rate.
        lr: f64,
        /// Momentum.
        #[serde(default)]
        momentum: f64,
        /// L2 penalty added to the gradient.
        #[serde(default)]
        weight_decay: f64,
        /// Nesterov momentum.
        #[serde(default)]
        nesterov: bool,
    },
}

fn beta1() -> f64 {
    0.9
}
fn beta2() -> f64 {
    0.999
}
fn adam_eps() -> f64 {
    1e-8
}
fn adamw_wd() -> f64 {
    0.01
}

impl OptimizerConfig {
    /// The base learning rate.
    pub fn lr(&self) -> f64 {
        match *self {
            OptimizerConfig::Adam { lr, .. }
            | OptimizerConfig::AdamW { lr, .. }
            | OptimizerConfig::Sgd { lr, .. } => lr,
        }
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: String| Err(Error::Config { field, reason });
        let lr = self.lr();
        if !(lr > 0.0 && lr.is_finite()) {
            return bad("optimizer.lr", format!("{lr} must be a positive number"));
        }
        match *self {
            OptimizerConfig::Adam {
                beta1,
                beta2,
                eps,
                weight_decay,
                ..
            }
            | OptimizerConfig::AdamW {
                beta1,
                beta2,
                eps,
                weight_decay,
                ..
            } => {
                if !(0.0..1.0).contains(&beta1) {
                    return bad("optimizer.beta1", format!("{beta1} is outside [0, 1)"));
                }
                if !(0.0..1.0).contains(&beta2) {
                    return bad("optimizer.beta2", format!("{beta2} is outside [0, 1)"));
                }
                if !(eps > 0.0) {
                    return bad("optimizer.eps", format!("{eps} must be positive"));
                }
                if !(weight_decay >= 0.0) {
                    return bad(
                        "optimizer.weight_decay",
                        format!("{weight_decay} must be >= 0"),
                    );
                }
            }
            OptimizerConfig::Sgd {
                momentum,
                weight_decay,
                ..
            } => {
                if !(0.0..1.0).contains(&momentum) {
                    return bad(
                        "optimizer.momentum",
                        format!("{momentum} is outside [0, 1)"),
                    );
                }
                if !(weight_decay >= 0.0) {
                    return bad(
                        "optimizer.weight_decay",
                        format!("{weight_decay} must be >= 0"),
                    );
                }
            }
        }
        Ok(())
    }
}

/// An optimizer over named variables, with its state as named tensors.
pub struct Optimizer {
    cfg: OptimizerConfig,
    vars: Vec<(String, Var)>,
    /// First moments (Adam) or momentum buffers (SGD).
    m: Vec<Option<Tensor>>,
    /// Second moments (Adam).
    v: Vec<Option<Tensor>>,
    /// Number of steps taken.
    pub step: u64,
}

impl Optimizer {
    /// An optimizer for `vars` (name, variable), sorted by name for a stable order.
    pub fn new(cfg: OptimizerConfig, mut vars: Vec<(String, Var)>) -> Result<Self> {
        cfg.validate()?;
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let k = vars.len();
        Ok(Optimizer {
            cfg,
            vars,
            m: vec![None; k],
            v: vec![None; k],
            step: 0,
        })
    }

    /// The variables, in update order.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// The global L2 norm of the gradients.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut total = 0.0f64;
        for (_, v) in &self.vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                total += g
                    .sqr()?
                    .sum_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_scalar::<f64>()?;
            }
        }
        Ok(total.sqrt())
    }

    /// One update at learning rate `lr`, gradients first scaled by `grad_scale` (clipping).
    /// Variables without a gradient are left alone. A non-finite gradient is an error and
    /// nothing is updated.
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // Gradients (and the variable itself) can carry the graph of the step that made
            // them: work on detached tensors, or the optimizer state would chain every step's
            // graph and memory would grow without bound.
            let g = g.detach();
            let g = if grad_scale != 1.0 {
                (g * grad_scale)?
            } else {
                g
            };
            let p = &var.as_tensor().detach();
            match self.cfg {
                OptimizerConfig::Adam {
                    beta1,
                    beta2,
                    eps,
                    weight_decay,
                    ..
                }
                | OptimizerConfig::AdamW {
                    beta1,
                    beta2,
                    eps,
                    weight_decay,
                    ..
                } => {
                    let decoupled = matches!(self.cfg, OptimizerConfig::AdamW { .. });
                    let g = if !decoupled && weight_decay > 0.0 {
                        (g + (p * weight_decay)?)?
                    } else {
                        g
                    };
                    let m = match &self.m[i] {
                        Some(m) => ((m * beta1)? + (&g * (1.0 - beta1))?)?,
                        None => (&g * (1.0 - beta1))?,
                    };
                    let v = match &self.v[i] {
                        Some(v) => ((v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?,
                        None => (g.sqr()? * (1.0 - beta2))?,
                    };
                    let mhat = (&m / (1.0 - beta1.powi(t)))?;
                    let vhat = (&v / (1.0 - beta2.powi(t)))?;
                    let update = (mhat / (vhat.sqrt()? + eps)?)?;
                    let mut next = (p - (update * lr)?)?;
                    if decoupled && weight_decay > 0.0 {
                        next = (next - (p * (lr * weight_decay))?)?;
                    }
                    var.set(&next)?;
                    self.m[i] = Some(m);
                    self.v[i] = Some(v);
                    debug_assert!(self.m[i].as_ref().is_some_and(|m| !m.track_op()));
                }
                OptimizerConfig::Sgd {
                    momentum,
                    weight_decay,
                    nesterov,
                    ..
                } => {
                    let g = if weight_decay > 0.0 {
                        (g + (p * weight_decay)?)?
                    } else {
                        g
                    };
                    let dir = if momentum > 0.0 {
                        let buf = match &self.m[i] {
                            Some(b) => ((b * momentum)? + &g)?,
                            None => g.clone(),
                        };
                        let d = if nesterov {
                            (&g + (&buf * momentum)?)?
                        } else {
                            buf.clone()
                        };
                        self.m[i] = Some(buf);
                        d
                    } else {
                        g
                    };
                    var.set(&(p - (dir * lr)?)?)?;
                }
            }
        }
        Ok(())
    }

    /// The state as named tensors ("m.NAME", "v.NAME"), for a checkpoint.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            if let Some(m) = &self.m[i] {
                out.insert(format!("m.{name}"), m.clone());
            }
            if let Some(v) = &self.v[i] {
                out.insert(format!("v.{name}"), v.clone());
            }
        }
        out
    }

    /// Restores a state saved by [`Self::state`] with its step count; every tensor must match
    /// a variable's shape.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                *slot = match state.get(&format!("{prefix}.{name}")) {
                    Some(t) if t.dims() == var.dims() => {
                        Some(t.to_dtype(var.dtype())?.to_device(var.device())?)
                    }
                    Some(t) => {
                        return Err(Error::Shape {
                            what: "optimizer state",
                            expected: format!("{:?} for {prefix}.{name}", var.dims()),
                            actual: t.dims().to_vec(),
                        })
                    }
                    None => None,
                };
            }
        }
        self.step = step;
        Ok(())
    }
}

/// The factor that clips gradients of global norm `norm` to at most `max_norm`.
pub fn clip_scale(norm: f64, max_norm: Option<f64>) -> f64 {
    match max_norm {
        Some(c) if norm > c => c / (norm + 1e-6),
        _ => 1.0,
    }
}
