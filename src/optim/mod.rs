//! Optimizers whose state can be saved and restored exactly (candle's AdamW keeps its moments
//! private): Adam, AdamW and SGD with momentum, and gradient clipping by global norm.

pub mod ema;
pub(crate) mod rule;
pub mod schedule;

use rule::{Adam, Rule, Slot};

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::backend::Backend;
use crate::cpu::with_slices;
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

    /// The update rule without the learning rate: Adam and AdamW differ only in where the
    /// weight decay goes, so both update paths and the checks read them from one place.
    fn rule(&self) -> Rule {
        match *self {
            OptimizerConfig::Adam {
                beta1,
                beta2,
                eps,
                weight_decay,
                ..
            } => Rule::Adam(Adam {
                beta1,
                beta2,
                eps,
                weight_decay,
                decoupled: false,
            }),
            OptimizerConfig::AdamW {
                beta1,
                beta2,
                eps,
                weight_decay,
                ..
            } => Rule::Adam(Adam {
                beta1,
                beta2,
                eps,
                weight_decay,
                decoupled: true,
            }),
            OptimizerConfig::Sgd {
                momentum,
                weight_decay,
                nesterov,
                ..
            } => Rule::Sgd {
                momentum,
                weight_decay,
                nesterov,
            },
        }
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: String| Err(Error::Config { field, reason });
        let lr = self.lr();
        if !(lr > 0.0 && lr.is_finite()) {
            return bad("optimizer.lr", format!("{lr} must be a positive number"));
        }
        match self.rule() {
            Rule::Adam(Adam {
                beta1,
                beta2,
                eps,
                weight_decay,
                ..
            }) => {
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
            Rule::Sgd {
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
    /// [`Backend::Auto`]: f32/f64 variables on the CPU updated in place with one pass per
    /// state tensor (see [`HostUpdate`]); otherwise candle's tensor ops for every variable.
    backend: Backend,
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
            backend: Backend::Auto,
        })
    }

    /// The same optimizer on `backend` (the CPU host loops, the default, or candle's tensor
    /// ops, as on other devices; the two agree to rounding).
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = backend;
        self
    }

    /// The variables, in update order.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// The global L2 norm of the gradients (NaN or Inf when any gradient is not finite).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut total = 0.0f64;
        for (_, v) in &self.vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                total += match host_dtype(self.backend, g) {
                    // Summed in f64 on the host: no squared copy, no reduction op.
                    Some(DType::F32) => with_slices::<f32, _>(&[g], |s| {
                        s[0].iter().map(|x| (*x as f64) * (*x as f64)).sum::<f64>()
                    })?,
                    Some(_) => with_slices::<f64, _>(&[g], |s| s[0].iter().map(|x| x * x).sum())?,
                    None => g
                        .sqr()?
                        .sum_all()?
                        .to_dtype(DType::F64)?
                        .to_scalar::<f64>()?,
                };
            }
        }
        Ok(total.sqrt())
    }

    /// One update at learning rate `lr`, gradients first scaled by `grad_scale` (clipping).
    /// Variables without a gradient are left alone. Gradients are not checked for NaN or Inf
    /// here: [`Self::grad_norm`] is not finite for them (the trainer stops on that).
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.step += 1;
        // The same updates for every variable of this step.
        let rule = self.cfg.rule();
        let plan = rule::plan(rule, self.step, lr, grad_scale);
        for i in 0..self.vars.len() {
            let var = self.vars[i].1.clone();
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let host = host_dtype(self.backend, g);
            let host = host.is_some() && host == host_dtype(self.backend, &var);
            // Gradients (and the variable itself) can carry the graph of the step that made
            // them: work on detached tensors, or the optimizer state would chain every step's
            // graph and memory would grow without bound.
            let g = g.detach();
            let g = if host { g.contiguous()? } else { g };
            let p = var.as_tensor().detach();
            // A missing state is zeros: the first update then gives what it gives from none.
            let mut state = [self.m[i].take(), self.v[i].take()];
            let mut p_next = p.clone();
            for &(target, update, a, b) in &plan {
                for slot in [target, a, b] {
                    if let Some(k) = moment_index(slot) {
                        if state[k].is_none() {
                            state[k] = Some(p.zeros_like()?.detach());
                        }
                    }
                }
                let read = |slot: Slot| -> Tensor {
                    match slot {
                        Slot::M => state[0].clone().expect("allocated above"),
                        Slot::V => state[1].clone().expect("allocated above"),
                        Slot::P => p_next.clone(),
                        Slot::G => g.clone(),
                    }
                };
                let (dst, a, b) = (read(target), read(a), read(b));
                if host {
                    // In place: `dst` shares the storage of the state or the variable.
                    crate::cpu::optim::update_in_place(update, &dst, &a, &b)?;
                } else {
                    let next = update.tensors(&dst, &a, &b)?;
                    match target {
                        Slot::M => state[0] = Some(next),
                        Slot::V => state[1] = Some(next),
                        Slot::P => p_next = next,
                        Slot::G => unreachable!("no update writes the gradient"),
                    }
                }
            }
            if !host {
                var.set(&p_next)?;
            }
            // What the rule keeps: Adam both moments, SGD its momentum buffer (if any).
            let [m, v] = state;
            match rule {
                Rule::Adam(_) => (self.m[i], self.v[i]) = (m, v),
                Rule::Sgd { momentum, .. } => {
                    self.m[i] = m.filter(|_| momentum > 0.0);
                    self.v[i] = None;
                }
            }
        }
        Ok(())
    }

    /// The state as named tensors ("m.NAME", "v.NAME"), for a checkpoint: copies, since the
    /// fast path updates the state in place.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            if let Some(m) = &self.m[i] {
                out.insert(format!("m.{name}"), m.copy()?);
            }
            if let Some(v) = &self.v[i] {
                out.insert(format!("v.{name}"), v.copy()?);
            }
        }
        Ok(out)
    }

    /// [`Self::load_state`] for an exact resume: after `step` > 0 updates, every variable
    /// must have each state its rule keeps (Adam: m and v; SGD with momentum: m), and no
    /// tensor may name something else, so that a truncated or foreign optimizer file is an
    /// error instead of moments silently reset to zero.
    pub fn load_state_exact(&mut self, state: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        let needs: &[&str] = match self.cfg.rule() {
            Rule::Adam(_) => &["m", "v"],
            Rule::Sgd { momentum, .. } if momentum != 0.0 => &["m"],
            Rule::Sgd { .. } => &[],
        };
        let mut expected = std::collections::HashSet::new();
        for (name, _) in &self.vars {
            for p in needs {
                expected.insert(format!("{p}.{name}"));
            }
        }
        if let Some(k) = state.keys().find(|k| !expected.contains(*k)) {
            return Err(Error::Config {
                field: "optimizer state",
                reason: format!(
                    "holds `{k}`, which this optimizer and model do not have (another run's file?)"
                ),
            });
        }
        if step > 0 {
            if let Some(k) = expected.iter().find(|k| !state.contains_key(*k)) {
                return Err(Error::Config {
                    field: "optimizer state",
                    reason: format!(
                        "`{k}` is missing after {step} steps: resuming would reset it to zero"
                    ),
                });
            }
        }
        self.load_state(state, step)
    }

    /// Restores a state saved by [`Self::state`] with its step count; every tensor must match
    /// a variable's shape.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                *slot = match state.get(&format!("{prefix}.{name}")) {
                    // A copy: the fast path updates it in place.
                    Some(t) if t.dims() == var.dims() => {
                        Some(t.to_dtype(var.dtype())?.to_device(var.device())?.copy()?)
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

/// The dtype of `t` when the host loops update it.
fn host_dtype(backend: Backend, t: &Tensor) -> Option<DType> {
    backend.cpu_kernels(t).then(|| t.dtype())
}

/// The index of a moment slot in the optimizer's state (None for the parameter and gradient).
fn moment_index(slot: Slot) -> Option<usize> {
    match slot {
        Slot::M => Some(0),
        Slot::V => Some(1),
        _ => None,
    }
}

/// The factor that clips gradients of global norm `norm` to at most `max_norm`.
pub fn clip_scale(norm: f64, max_norm: Option<f64>) -> f64 {
    match max_norm {
        Some(c) if norm > c => c / (norm + 1e-6),
        _ => 1.0,
    }
}
