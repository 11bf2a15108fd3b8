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

/// The widest vector instructions the CPU kernels use: each kernel compiled with
/// `multiversion!` has a portable, an AVX2 + FMA and an AVX-512 twin, and the widest the CPU
/// has runs, unless the environment variable `CDEQ_SIMD` (`portable`, `avx2` or `avx512`)
/// names a narrower one: to measure one twin against another on the same machine.
///
/// The AVX2 and AVX-512 twins give the same numbers to the bit (Rust never contracts a
/// multiply and an add into an FMA, and lane sums keep their source's order); the portable
/// twin has no FMA, so where the kernels call one (the small matrix products, the solves)
/// its numbers differ by rounding.
///
/// ```
/// use contractive_deq::backend::Simd;
/// let level = Simd::current();
/// assert!(level <= Simd::detected());
/// println!("CPU kernels: {}", level.name());
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Simd {
    /// Baseline code (SSE2 on x86-64), no FMA.
    Portable,
    /// AVX2 and FMA: 8 f32 lanes.
    Avx2,
    /// AVX-512 F, BW, DQ and VL besides AVX2 and FMA: 16 f32 lanes.
    Avx512,
}

impl Simd {
    /// The widest level this CPU has.
    pub fn detected() -> Simd {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") && has!("fma") {
                if has!("avx512f") && has!("avx512bw") && has!("avx512dq") && has!("avx512vl") {
                    return Simd::Avx512;
                }
                return Simd::Avx2;
            }
        }
        Simd::Portable
    }

    /// The level the kernels run at: [`Simd::detected`], capped by `CDEQ_SIMD` (read once; a
    /// value other than the three names is reported on stderr once and ignored).
    pub fn current() -> Simd {
        static LEVEL: std::sync::OnceLock<Simd> = std::sync::OnceLock::new();
        *LEVEL.get_or_init(|| {
            let detected = Simd::detected();
            match std::env::var("CDEQ_SIMD") {
                Err(_) => detected,
                Ok(v) => match Simd::from_name(v.trim()) {
                    Some(cap) => cap.min(detected),
                    None => {
                        eprintln!(
                            "warning: CDEQ_SIMD={v:?} is not one of portable, avx2, avx512: ignored (the kernels use {})",
                            detected.name()
                        );
                        detected
                    }
                },
            }
        })
    }

    /// The level named `portable`, `avx2` or `avx512`.
    pub fn from_name(name: &str) -> Option<Simd> {
        match name {
            "portable" => Some(Simd::Portable),
            "avx2" => Some(Simd::Avx2),
            "avx512" => Some(Simd::Avx512),
            _ => None,
        }
    }

    /// The level's name, as `CDEQ_SIMD` takes it.
    pub fn name(self) -> &'static str {
        match self {
            Simd::Portable => "portable",
            Simd::Avx2 => "avx2",
            Simd::Avx512 => "avx512",
        }
    }
}
