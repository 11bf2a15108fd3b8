//! A check of the certified solver's reported error bounds against an independent
//! reference: every sample solved again in f64, from the returned iterate, by certified
//! iteration to a far tighter tolerance. The true relative error of the returned x is then
//! ||x - x_ref||_P / ||x||_P up to the reference's own (proven) bound, which is reported
//! beside it. This is what `cdeq eval --verify` runs.

use candle_core::{DType, Tensor};
use serde::Serialize;

use crate::error::{Error, Result};
use crate::solver::{solve, Contraction, Equilibrium, SolverConfig, SolverKind};

/// What a check of reported bounds found.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct BoundCheck {
    /// Per sample: the measured relative error ||x - x_ref||_P / ||x||_P.
    pub true_error: Vec<f64>,
    /// Per sample: the bound the solver reported.
    pub reported: Vec<f64>,
    /// Per sample: the reference's own proven relative bound.
    pub reference_bound: Vec<f64>,
}

impl BoundCheck {
    /// Number of samples checked.
    pub fn samples(&self) -> usize {
        self.true_error.len()
    }

    /// Samples whose measured error exceeds the reported bound (NaN counts as exceeding).
    pub fn exceeded(&self) -> usize {
        self.true_error
            .iter()
            .zip(&self.reported)
            .filter(|(t, r)| !(*t <= *r))
            .count()
    }

    /// The largest ratio measured / reported (0 for no sample; infinite where a sample
    /// reported 0 and has an error).
    pub fn worst_ratio(&self) -> f64 {
        self.true_error
            .iter()
            .zip(&self.reported)
            .map(|(t, r)| if *t == 0.0 { 0.0 } else { t / r })
            .fold(
                0.0,
                |a: f64, b| if b.is_nan() { f64::NAN } else { a.max(b) },
            )
    }

    /// The largest reference bound (how exact the reference is).
    pub fn max_reference_bound(&self) -> f64 {
        self.reference_bound.iter().copied().fold(0.0, f64::max)
    }

    /// Appends another batch's check.
    pub fn extend(&mut self, other: &BoundCheck) {
        self.true_error.extend_from_slice(&other.true_error);
        self.reported.extend_from_slice(&other.reported);
        self.reference_bound
            .extend_from_slice(&other.reference_bound);
    }
}

/// Solves `problem` again in f64 from `x` (the iterate a certified solve returned, with the
/// `reported` bounds), by certified iteration with `cert` to `reference_tol`, and measures
/// each sample's error in the certificate's norm.
pub fn check_bounds(
    problem: &Equilibrium,
    cert: &Contraction,
    x: &Tensor,
    reported: &[f64],
    reference_tol: f64,
) -> Result<BoundCheck> {
    let (bs, n) = (problem.batch(), problem.dim());
    if reported.len() != bs {
        return Err(Error::Shape {
            what: "check_bounds: reported bounds",
            expected: format!("[{bs}]"),
            actual: vec![reported.len()],
        });
    }
    let f64_of = |t: &Tensor| t.detach().to_dtype(DType::F64);
    let reference = Equilibrium::new(f64_of(&problem.w)?, f64_of(&problem.b)?, problem.activation)?
        .with_backend(problem.backend)
        .with_contraction(Contraction {
            metric: f64_of(&cert.metric)?,
            ..cert.clone()
        })?;
    let cfg = SolverConfig {
        method: SolverKind::Certified,
        tol: reference_tol,
        max_iter: 200_000,
        ..Default::default()
    };
    let x64 = f64_of(x)?;
    let (xr, stats) = solve(&reference, &cfg, Some(&x64))?;
    let host = |t: &Tensor| -> Result<Vec<f64>> { Ok(t.flatten_all()?.to_vec1::<f64>()?) };
    let (xs, xr, r) = (host(&x64)?, host(&xr)?, host(&f64_of(&cert.metric)?)?);
    let norm = |r: &[f64], v: &[f64]| -> f64 {
        (0..n)
            .map(|k| {
                let y: f64 = (0..n).map(|j| r[k * n + j] * v[j]).sum();
                y * y
            })
            .sum::<f64>()
            .sqrt()
    };
    let true_error = (0..bs)
        .map(|s| {
            let (a, b) = (&xs[s * n..(s + 1) * n], &xr[s * n..(s + 1) * n]);
            let rs = &r[s * n * n..(s + 1) * n * n];
            let d: Vec<f64> = a.iter().zip(b).map(|(a, b)| a - b).collect();
            let e = norm(rs, &d);
            if e == 0.0 {
                0.0
            } else {
                e / norm(rs, a)
            }
        })
        .collect();
    Ok(BoundCheck {
        true_error,
        reported: reported.to_vec(),
        reference_bound: stats.error_bound,
    })
}
