//! The eight contraction certificates of Table I, evaluated in f64 with faer.
//!
//! Each certificate is a symmetric 2n x 2n matrix built from W, P (symmetric positive
//! definite) and a positive diagonal Q; W is certified when its largest eigenvalue is <= 0.
//! [`LmiReport::relative`] divides that eigenvalue by the matrix's norm, which is what a
//! tolerance should be compared against (a boundary case evaluates to ~1e-16 relative).

use faer::{Mat, MatRef, Side};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::parameterization::Synaptic;

/// Firing-rate (x' = -x + Psi(Wx + Bu)) or Hopfield (x' = -x + W Psi(x) + Bu) network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Model {
    /// Firing-rate neural network (FRNN).
    FiringRate,
    /// Hopfield neural network (HNN).
    Hopfield,
}

/// The class of the activation: slopes in [-1, 1] (CONE) or [0, 1] (MONE).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Nonlinearity {
    /// Component-wise non-expansive, slopes in [-1, 1].
    Cone,
    /// Monotone non-decreasing and non-expansive, slopes in [0, 1].
    Mone,
}

/// Continuous time with contraction rate c, or discrete time with factor rho.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Time {
    /// Continuous time, rate c in [0, 1].
    Continuous {
        /// The contraction rate.
        c: f64,
    },
    /// Discrete time, factor rho in [0, 1).
    Discrete {
        /// The contraction factor.
        rho: f64,
    },
}

/// One entry of Table I.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Certificate {
    /// Firing-rate or Hopfield.
    pub model: Model,
    /// CONE or MONE.
    pub nonlinearity: Nonlinearity,
    /// Continuous (rate c) or discrete (factor rho).
    pub time: Time,
}

/// The largest eigenvalue of a certificate's matrix, with the matrix's scale.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LmiReport {
    /// Largest eigenvalue (<= 0 means certified, up to rounding).
    pub max_eigenvalue: f64,
    /// Largest absolute eigenvalue of the matrix (its spectral norm).
    pub norm: f64,
}

impl LmiReport {
    /// max_eigenvalue / norm: rounding makes this ~1e-16 on the boundary.
    pub fn relative(&self) -> f64 {
        if self.norm > 0.0 {
            self.max_eigenvalue / self.norm
        } else {
            self.max_eigenvalue
        }
    }

    /// Certified when the relative largest eigenvalue is at most `tol` (e.g. 1e-10).
    pub fn certified(&self, tol: f64) -> bool {
        self.relative() <= tol
    }
}

impl Certificate {
    /// The continuous-time MONE firing-rate certificate (eq. fr_cts_mone): S-contraction.
    pub fn s_contraction(c: f64) -> Self {
        Certificate {
            model: Model::FiringRate,
            nonlinearity: Nonlinearity::Mone,
            time: Time::Continuous { c },
        }
    }

    /// All eight certificates for one rate (continuous) and one factor (discrete).
    pub fn all(c: f64, rho: f64) -> Vec<Certificate> {
        let mut v = Vec::new();
        for model in [Model::FiringRate, Model::Hopfield] {
            for nonlinearity in [Nonlinearity::Cone, Nonlinearity::Mone] {
                for time in [Time::Continuous { c }, Time::Discrete { rho }] {
                    v.push(Certificate {
                        model,
                        nonlinearity,
                        time,
                    });
                }
            }
        }
        v
    }

    /// The 2n x 2n matrix of the certificate for W, P and Q = diag(q).
    pub fn lmi(&self, w: MatRef<'_, f64>, p: MatRef<'_, f64>, q: &[f64]) -> Result<Mat<f64>> {
        let n = w.nrows();
        for (what, m) in [("W", w), ("P", p)] {
            if m.nrows() != n || m.ncols() != n {
                return Err(Error::Shape {
                    what: if what == "W" {
                        "certificate: W"
                    } else {
                        "certificate: P"
                    },
                    expected: format!("[{n}, {n}]"),
                    actual: vec![m.nrows(), m.ncols()],
                });
            }
        }
        if q.len() != n {
            return Err(Error::Shape {
                what: "certificate: diagonal of Q",
                expected: format!("[{n}]"),
                actual: vec![q.len()],
            });
        }
        let qm = Mat::<f64>::from_fn(n, n, |i, j| if i == j { q[i] } else { 0.0 });
        let (a11, a12, a22): (Mat<f64>, Mat<f64>, Mat<f64>) =
            match (self.model, self.nonlinearity, self.time) {
                (Model::FiringRate, Nonlinearity::Cone, Time::Discrete { rho }) => (
                    -(rho * rho) * p + w.transpose() * &qm * w,
                    Mat::zeros(n, n),
                    p - &qm,
                ),
                (Model::FiringRate, Nonlinearity::Cone, Time::Continuous { c }) => (
                    -2.0 * (1.0 - c) * p + w.transpose() * &qm * w,
                    p.to_owned(),
                    -&qm,
                ),
                (Model::FiringRate, Nonlinearity::Mone, Time::Discrete { rho }) => {
                    (-(rho * rho) * p, w.transpose() * &qm, p - 2.0 * &qm)
                }
                (Model::FiringRate, Nonlinearity::Mone, Time::Continuous { c }) => {
                    (-2.0 * (1.0 - c) * p, p + w.transpose() * &qm, -2.0 * &qm)
                }
                (Model::Hopfield, Nonlinearity::Cone, Time::Discrete { rho }) => (
                    -(rho * rho) * p + &qm,
                    Mat::zeros(n, n),
                    w.transpose() * p * w - &qm,
                ),
                (Model::Hopfield, Nonlinearity::Cone, Time::Continuous { c }) => {
                    (-2.0 * (1.0 - c) * p + &qm, p * w, -&qm)
                }
                (Model::Hopfield, Nonlinearity::Mone, Time::Discrete { rho }) => (
                    -(rho * rho) * p,
                    qm.clone(),
                    w.transpose() * p * w - 2.0 * &qm,
                ),
                (Model::Hopfield, Nonlinearity::Mone, Time::Continuous { c }) => {
                    (-2.0 * (1.0 - c) * p, p * w + &qm, -2.0 * &qm)
                }
            };
        // Assemble [[a11, a12], [a12^T, a22]], symmetrized so rounding cannot make it asymmetric.
        let full = Mat::<f64>::from_fn(2 * n, 2 * n, |i, j| match (i < n, j < n) {
            (true, true) => 0.5 * (a11[(i, j)] + a11[(j, i)]),
            (true, false) => a12[(i, j - n)],
            (false, true) => a12[(j, i - n)],
            (false, false) => 0.5 * (a22[(i - n, j - n)] + a22[(j - n, i - n)]),
        });
        Ok(full)
    }

    /// Largest eigenvalue and norm of the certificate's matrix.
    pub fn evaluate(&self, w: MatRef<'_, f64>, p: MatRef<'_, f64>, q: &[f64]) -> Result<LmiReport> {
        let m = self.lmi(w, p, q)?;
        if !m.col_iter().all(|c| c.iter().all(|v| v.is_finite())) {
            return Err(Error::NonFinite {
                what: "certificate matrix",
            });
        }
        let eig = m
            .self_adjoint_eigenvalues(Side::Lower)
            .map_err(|e| Error::LinAlg(format!("eigenvalues of the certificate: {e:?}")))?;
        let max = eig.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let norm = eig.iter().map(|v| v.abs()).fold(0.0, f64::max);
        Ok(LmiReport {
            max_eigenvalue: max,
            norm,
        })
    }
}

/// Evaluates the S-contraction certificate (continuous-time MONE firing rate, rate `c`) of
/// sample `i` of a parameterized W with its own P = R^2 and Q = diag(q^-2).
pub fn certify_sample(syn: &Synaptic, i: usize, c: f64) -> Result<LmiReport> {
    let (w, p, q) = crate::parameterization::certificate_matrices(syn, i)?;
    let n = q.len();
    let wm = MatRef::from_row_major_slice(&w, n, n);
    let pm = MatRef::from_row_major_slice(&p, n, n);
    Certificate::s_contraction(c).evaluate(wm, pm, &q)
}

/// The largest rate c in [0, 1) for which the S-contraction certificate holds with the given
/// P and Q (bisection; the certificate gets harder as c grows). None if it fails even at c = 0.
pub fn best_rate(
    w: MatRef<'_, f64>,
    p: MatRef<'_, f64>,
    q: &[f64],
    tol: f64,
) -> Result<Option<f64>> {
    let holds = |c: f64| -> Result<bool> {
        Ok(Certificate::s_contraction(c)
            .evaluate(w, p, q)?
            .certified(tol))
    };
    if !holds(0.0)? {
        return Ok(None);
    }
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..24 {
        let mid = 0.5 * (lo + hi);
        if holds(mid)? {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(Some(lo))
}

/// The smallest factor rho in (0, 1) for which the discrete-time MONE firing-rate certificate
/// (fr_disc_mone) holds with the given P and Q (bisection; it gets harder as rho shrinks).
/// None if it fails even at rho = 1.
pub fn best_factor(
    w: MatRef<'_, f64>,
    p: MatRef<'_, f64>,
    q: &[f64],
    tol: f64,
) -> Result<Option<f64>> {
    let holds = |rho: f64| -> Result<bool> {
        Ok(Certificate {
            model: Model::FiringRate,
            nonlinearity: Nonlinearity::Mone,
            time: Time::Discrete { rho },
        }
        .evaluate(w, p, q)?
        .certified(tol))
    };
    if !holds(1.0)? {
        return Ok(None);
    }
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..24 {
        let mid = 0.5 * (lo + hi);
        if holds(mid)? {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Ok(Some(hi))
}
