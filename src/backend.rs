//! Which implementation runs the computations: the hand-written CPU kernels and host loops
//! (`cpu`, crate-private) where they apply, or candle's tensor ops everywhere. The tensor-op
//! path is the general case (any device, any dtype candle supports) and the reference every
//! CPU kernel is tested against; this is the one switch between them.

use candle_core::{DType, Tensor};

/// The implementation choice, carried by the layers, the solver problems, the implicit
/// gradient and the optimizer.
///
/// ```
/// use contractive_deq::Backend;
/// assert_eq!(Backend::default(), Backend::Auto);
/// ```
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Backend {
    /// The CPU kernels for f32 / f64 tensors on the CPU, candle's ops otherwise.
    #[default]
    Auto,
    /// candle's tensor ops everywhere (the reference; what `cdeq bench --baseline` measures).
    TensorOps,
}

impl Backend {
    /// True when the CPU kernels run on `t`: the one "CPU and f32 / f64?" test of the crate.
    pub(crate) fn cpu_kernels(self, t: &Tensor) -> bool {
        self == Backend::Auto && t.device().is_cpu() && matches!(t.dtype(), DType::F32 | DType::F64)
    }
}
