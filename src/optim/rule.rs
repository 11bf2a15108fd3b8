//! The update rules as both update paths read them: the tensor-op path of [`super::Optimizer`]
//! and the CPU host loops.

/// [`OptimizerConfig`]'s update rule, as the update paths read it.
pub(crate) enum Rule {
    Adam(Adam),
    Sgd {
        momentum: f64,
        weight_decay: f64,
        nesterov: bool,
    },
}

/// Adam's parameters; `decoupled` is AdamW (decay applied to the weights, not the gradient).
pub(crate) struct Adam {
    pub(crate) beta1: f64,
    pub(crate) beta2: f64,
    pub(crate) eps: f64,
    pub(crate) weight_decay: f64,
    pub(crate) decoupled: bool,
}
