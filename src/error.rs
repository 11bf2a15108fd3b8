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

/// Errors with [`Error::NonFinite`] when `t` holds NaN or Inf.
pub(crate) fn check_finite(what: &'static str, t: &candle_core::Tensor) -> Result<()> {
    let s = t.flatten_all()?.to_dtype(candle_core::DType::F64)?;
    // The f64 sum of finite f32/f64 values is finite; NaN or Inf anywhere makes it NaN or Inf.
    let probe = s.sum_all()?.to_scalar::<f64>()?;
    if probe.is_finite() {
        Ok(())
    } else {
        Err(Error::NonFinite { what })
    }
}
