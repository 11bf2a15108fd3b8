//! The library's error type: every failure on user input is one of these, never a panic.

/// Errors returned by `contractive-deq`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A tensor had the wrong shape.
    #[error("{what}: expected shape {expected}, got {actual:?}")]
    Shape {
        /// Which argument was wrong.
        what: &'static str,
        /// The expected shape, in words (e.g. "[batch, n, n]").
        expected: String,
        /// The shape that was passed.
        actual: Vec<usize>,
    },
    /// A tensor had an unsupported dtype.
    #[error("{what}: expected dtype {expected}, got {actual:?}")]
    DType {
        /// Which argument was wrong.
        what: &'static str,
        /// The dtypes accepted.
        expected: &'static str,
        /// The dtype that was passed.
        actual: candle_core::DType,
    },
    /// A tensor held NaN or infinite values.
    #[error("{what} contains NaN or infinite values")]
    NonFinite {
        /// Which tensor.
        what: &'static str,
    },
    /// A configuration value is out of its valid range.
    #[error("invalid value for `{field}`: {reason}")]
    Config {
        /// The field name, as it appears in configs.
        field: &'static str,
        /// Why the value is refused.
        reason: String,
    },
    /// A linear-algebra routine failed (e.g. a singular matrix or an eigen solver failure).
    #[error("linear algebra: {0}")]
    LinAlg(String),
    /// An error from candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// `Result` with the library's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

impl From<Error> for candle_core::Error {
    fn from(e: Error) -> Self {
        match e {
            Error::Candle(e) => e,
            other => candle_core::Error::Msg(other.to_string()),
        }
    }
}

/// Checks that `t` has exactly `dims` (use `None` for a free dimension).
pub(crate) fn check_shape(
    what: &'static str,
    t: &candle_core::Tensor,
    dims: &[Option<usize>],
    expected: impl Fn() -> String,
) -> Result<()> {
    let actual = t.dims();
    let ok = actual.len() == dims.len()
        && actual
            .iter()
            .zip(dims)
            .all(|(a, d)| d.is_none_or(|d| d == *a));
    if ok {
        Ok(())
    } else {
        Err(Error::Shape {
            what,
            expected: expected(),
            actual: actual.to_vec(),
        })
    }
}

/// Checks that `t` is f32 or f64.
pub(crate) fn check_float(what: &'static str, t: &candle_core::Tensor) -> Result<()> {
    match t.dtype() {
        candle_core::DType::F32 | candle_core::DType::F64 => Ok(()),
        actual => Err(Error::DType {
            what,
            expected: "f32 or f64",
            actual,
        }),
    }
}

/// Errors with [`Error::NonFinite`] when `t` holds NaN or Inf. On the CPU the values are
/// read in place (the tensor path converts the whole tensor to f64 first: a 1 MB allocation
/// for each W(u) of a batch of 128 at n = 32).
pub(crate) fn check_finite(
    what: &'static str,
    t: &candle_core::Tensor,
    backend: crate::backend::Backend,
) -> Result<()> {
    use candle_core::DType;
    let finite = match t.dtype() {
        DType::F32 if backend.cpu_kernels(t) => {
            crate::cpu::with_slices::<f32, _>(&[t], |s| all_finite(s[0], f32::is_finite))?
        }
        DType::F64 if backend.cpu_kernels(t) => {
            crate::cpu::with_slices::<f64, _>(&[t], |s| all_finite(s[0], f64::is_finite))?
        }
        _ => {
            let s = t.flatten_all()?.to_dtype(DType::F64)?;
            // 0 * s is 0 where s is finite and NaN where it is NaN or Inf, so its sum is 0 or
            // NaN (a plain sum of finite values may overflow to Inf).
            (s * 0.0)?.sum_all()?.to_scalar::<f64>()?.is_finite()
        }
    };
    if finite {
        Ok(())
    } else {
        Err(Error::NonFinite { what })
    }
}

/// True when `finite` holds for every value: a branch-free OR over blocks of 256 (it
/// vectorizes), a branch per block.
fn all_finite<T: Copy>(v: &[T], finite: fn(T) -> bool) -> bool {
    v.chunks(256)
        .all(|c| !c.iter().fold(false, |bad, x| bad | !finite(*x)))
}

#[cfg(test)]
mod tests {
    use super::check_finite;
    use crate::backend::Backend;
    use candle_core::{Device, Tensor};

    #[test]
    fn check_finite_finds_one_bad_value_anywhere() {
        // On both backends: the values read in place, and the tensor-op sum.
        for backend in [Backend::Auto, Backend::TensorOps] {
            let check = |t: &Tensor| check_finite("t", t, backend);
            let n = 1000;
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                for at in [0, 255, 256, 999] {
                    let mut v = vec![1e30; n];
                    v[at] = bad;
                    let t = Tensor::from_vec(v, (10, 100), &Device::Cpu).unwrap();
                    assert!(check(&t).is_err(), "f64 {bad} at {at}, {backend:?}");
                    let t32 = t.to_dtype(candle_core::DType::F32).unwrap();
                    assert!(check(&t32).is_err(), "f32 {bad} at {at}, {backend:?}");
                    // Strided (transposed) views are read in their own order.
                    assert!(check(&t32.t().unwrap()).is_err());
                }
            }
            let ok = Tensor::from_vec(vec![f32::MAX; n], n, &Device::Cpu).unwrap();
            assert!(check(&ok).is_ok());
            let ok = Tensor::from_vec(vec![f64::MAX; n], n, &Device::Cpu).unwrap();
            assert!(check(&ok).is_ok());
        }
    }
}
