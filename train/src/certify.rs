//! `cdeq certify`: the certificate of every test sample's W(u), checked in f64: the
//! continuous-time MONE LMI (S-contraction, rate c) or, for a discrete-time model, the
//! discrete-time MONE LMI (factor rho), with the parameterization's own P and Q, and P's
//! positive definiteness (without it the LMI proves nothing).

use anyhow::{bail, Result};
use candle_core::Device;
use contractive_deq::certificates::{best_factor, best_rate, definite, parameterization_inputs};
use contractive_deq::model::{ImplicitClassifier, Mode};
use contractive_deq::parameterization::{for_layer, Guarantee};
use contractive_deq_datasets::Batcher;
use serde::Serialize;

/// Min, median and max of a quantity.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Summary {
    /// Smallest value.
    pub min: f64,
    /// Median.
    pub median: f64,
    /// Largest value.
    pub max: f64,
}

/// Min, median and max of `v` (NaN for none).
pub fn summary(mut v: Vec<f64>) -> Summary {
    if v.is_empty() {
        return Summary {
            min: f64::NAN,
            median: f64::NAN,
            max: f64::NAN,
        };
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Summary {
        min: v[0],
        median: v[v.len() / 2],
        max: v[v.len() - 1],
    }
}

/// The fields every `cdeq certify --json` carries at its top level, for image and graph
/// checkpoints alike (docs/json.md).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct CertifySummary {
    /// The Table I condition checked: "fr_cts_mone" or "fr_disc_mone".
    pub certificate: String,
    /// Equilibrium problems checked (test images; a graph is one).
    pub samples: usize,
    /// Those whose certificate is not proven.
    pub failures: usize,
    /// No failure.
    pub certified: bool,
    /// The smallest proven relative margin of the LMI over the samples (lambda_max(M) <=
    /// -margin ||M||; -inf where one is not proven).
    pub worst_margin: f64,
}

/// What `cdeq certify` reports.
#[derive(Debug, Clone, Serialize)]
pub struct CertifyReport {
    /// The certificate checked: "fr_cts_mone" (rate c) or "fr_disc_mone" (factor rho).
    pub certificate: String,
    /// Samples checked.
    pub samples: usize,
    /// Samples whose LMI or P > 0 is not proven (or proven with a relative margin below
    /// `min_margin`).
    pub failures: usize,
    /// Largest computed eigenvalue of the LMI relative to its norm bound, over all samples
    /// (an estimate: what is proven is `margin`).
    pub max_eigenvalue: f64,
    /// Computed largest eigenvalue per sample, relative: summary (estimates).
    pub eigenvalue: Summary,
    /// Proven relative margin per sample: lambda_max(M) <= -margin ||M||, rounding included
    /// (-inf where nothing is proven): summary.
    pub margin: Summary,
    /// The rate c (continuous time) or the factor rho (discrete time) of the
    /// parameterization.
    pub configured_rate: f64,
    /// Sharpest rate (largest c, continuous time) or factor (smallest rho, discrete time)
    /// certified with the certificate's own P and Q, per sample (bisection).
    pub certified_rate: Summary,
    /// A proven lower bound of P's smallest eigenvalue over a bound of its norm, per sample
    /// (> 0: P > 0 is proven).
    pub p_conditioning: Summary,
    /// Forward solver iterations per sample.
    pub solver_steps: Summary,
    /// The proven relative margin each sample must have (>= 0).
    pub min_margin: f64,
    /// No failure.
    pub certified: bool,
    /// The smallest proven relative margin over the samples (`margin.min`).
    pub worst_margin: f64,
    /// The dtype of the W(u) certified (the one the model runs in).
    pub dtype: String,
    /// Lipschitz bounds of each sample's equilibrium map b -> x*(b) (with `--lipschitz`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lipschitz: Option<LipschitzSummary>,
}

/// Per-sample Lipschitz bounds of the equilibrium map ([`contractive_deq::lipschitz`]).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LipschitzSummary {
    /// From the contraction certificate.
    pub contraction: Summary,
    /// From Lyapunov diagonal stability (the paper's Proposition), over the samples that
    /// have one.
    pub diagonal_stability: Summary,
    /// Samples where W - I is diagonally stable.
    pub diagonally_stable: usize,
    /// The smaller of the two, per sample.
    pub bound: Summary,
    /// Wall-clock seconds per sample for both (samples of a batch in parallel).
    pub seconds_per_sample: f64,
}

/// Checks up to `limit` test samples; `model_dtype` is the dtype of the model's weights (the
/// images are converted to it): the W(u), r and q certified are the values that model
/// computes, exactly as stored. `min_margin` (>= 0) is the proven relative margin required.
pub fn certify(
    model: &ImplicitClassifier,
    batcher: &Batcher,
    device: &Device,
    model_dtype: candle_core::DType,
    limit: usize,
    min_margin: f64,
    lipschitz: bool,
) -> Result<CertifyReport> {
    if !(0.0..1.0).contains(&min_margin) {
        bail!("the required margin {min_margin} must be in [0, 1): a negative one would accept a violated LMI");
    }
    let param = model.deq().config().param;
    let guarantee = for_layer(&param).guarantee();
    let (configured, name) = match guarantee {
        Guarantee::Rate(c) => (c, "fr_cts_mone"),
        Guarantee::Factor(rho) => (rho, "fr_disc_mone"),
        Guarantee::None => bail!("this model's W(u) is unconstrained (time = \"none\"): it has no certificate of its own to check; `cdeq certify --search` finds which samples contract, under which condition"),
    };
    let cert = guarantee
        .certificate()
        .expect("a guarantee with a certificate");
    crate::dist::check_agree("the test set", &crate::dist::fingerprint(batcher.set()))?;
    let bs = batcher.batch_size();
    let mut mine: Vec<CheckedBatch> = Vec::new();
    // Over several MPI ranks each checks every N-th batch (all are folded in order below).
    for (index, batch) in crate::dist::my_batches(batcher, device) {
        // Samples before this batch: every batch but the last is full.
        let before = index * bs;
        if before >= limit {
            break;
        }
        let batch = batch?;
        let take = batch.indices.len().min(limit - before);
        let images = batch.images.to_dtype(model_dtype)?;
        let out = model.forward_mode(&images, Mode::Eval)?;
        let (syn, _) = model.deq().synaptic(&out.features)?;
        let contraction = if lipschitz {
            Some(contractive_deq::layers::deq::contraction(&syn, &param)?)
        } else {
            None
        };
        let mut rows = Vec::with_capacity(take);
        let mut pending = Vec::new();
        for i in 0..take {
            let (we, pe, qe) = parameterization_inputs(&syn, i)?;
            let rep = cert.evaluate_enclosed(&we, &pe, &qe)?;
            let pd = definite::positive_definite(&pe)?;
            let r = match guarantee {
                Guarantee::Factor(_) => best_factor(&we, &pe, &qe)?,
                _ => best_rate(&we, &pe, &qe)?,
            };
            rows.push(CheckedSample {
                failed: !rep.certified() || !pd.proven() || !(rep.relative_margin() >= min_margin),
                eigenvalue: rep.relative(),
                margin: rep.relative_margin(),
                p_conditioning: pd.relative(),
                rate: r.unwrap_or(f64::NAN),
                steps: out.stats.steps[i] as f64,
                lipschitz: None,
            });
            if let Some(c) = &contraction {
                let (w, n) = (we.mid, pe.shape().0);
                let w: Vec<f64> = (0..n * n).map(|k| w[(k / n, k % n)]).collect();
                let rr: Vec<f64> = c
                    .metric
                    .get(i)?
                    .to_dtype(candle_core::DType::F64)?
                    .flatten_all()?
                    .to_vec1()?;
                pending.push((w, rr, n, c.step[i], c.factor[i]));
            }
        }
        let mut lipschitz_seconds = 0.0;
        if !pending.is_empty() {
            let (bounds, secs) = lipschitz_batch(&pending)?;
            lipschitz_seconds = secs;
            for (row, b) in rows.iter_mut().zip(bounds) {
                row.lipschitz = Some(b);
            }
        }
        mine.push(CheckedBatch {
            index,
            rows,
            lipschitz_seconds,
        });
    }
    let mut all = crate::dist::all_gather(mine)?;
    all.sort_by_key(|b| b.index);
    let (mut eig, mut margins, mut rates, mut steps, mut pcond) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut failures = 0;
    let (mut l_con, mut l_lds, mut l_min) = (Vec::new(), Vec::new(), Vec::new());
    let mut l_seconds = 0.0;
    for b in all {
        l_seconds += b.lipschitz_seconds;
        for r in b.rows {
            failures += r.failed as usize;
            eig.push(r.eigenvalue);
            margins.push(r.margin);
            pcond.push(r.p_conditioning);
            rates.push(r.rate);
            steps.push(r.steps);
            if let Some((con, lds, min)) = r.lipschitz {
                l_con.push(con);
                if let Some(d) = lds {
                    l_lds.push(d);
                }
                l_min.push(min);
            }
        }
    }
    if eig.is_empty() {
        bail!("no test sample was checked (limit {limit}, or an empty test set): certifying nothing is not a pass");
    }
    let max = eig.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let worst_margin = margins.iter().cloned().fold(f64::INFINITY, f64::min);
    Ok(CertifyReport {
        certified: failures == 0,
        worst_margin,
        certificate: name.to_string(),
        samples: eig.len(),
        failures,
        max_eigenvalue: max,
        eigenvalue: summary(eig),
        margin: summary(margins),
        configured_rate: configured,
        certified_rate: summary(rates),
        p_conditioning: summary(pcond),
        solver_steps: summary(steps),
        min_margin,
        dtype: format!("{model_dtype:?}").to_lowercase(),
        lipschitz: lipschitz.then(|| LipschitzSummary {
            diagonally_stable: l_lds.len(),
            seconds_per_sample: l_seconds / l_min.len().max(1) as f64,
            contraction: summary(l_con),
            diagonal_stability: summary(l_lds),
            bound: summary(l_min),
        }),
    })
}

/// The Lipschitz bounds of a batch's samples, in parallel, from (W, r, n, step, factor)
/// each: (contraction, diagonal stability where it holds, the smaller) per sample, and the
/// seconds they took.
#[allow(clippy::type_complexity)]
fn lipschitz_batch(
    pending: &[(Vec<f64>, Vec<f64>, usize, f64, f64)],
) -> Result<(Vec<(f64, Option<f64>, f64)>, f64)> {
    use rayon::prelude::*;
    let t0 = std::time::Instant::now();
    let bounds: Vec<_> = pending
        .par_iter()
        .map(|(w, r, n, a, g)| contractive_deq::lipschitz::bound(w, r, *n, *a, *g))
        .collect::<std::result::Result<_, _>>()?;
    let rows = bounds
        .into_iter()
        .map(|b| (b.contraction, b.diagonal_stability, b.bound()))
        .collect();
    Ok((rows, t0.elapsed().as_secs_f64()))
}

/// One checked sample (what the report folds, in sample order).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct CheckedSample {
    failed: bool,
    eigenvalue: f64,
    margin: f64,
    p_conditioning: f64,
    rate: f64,
    steps: f64,
    lipschitz: Option<(f64, Option<f64>, f64)>,
}

/// The checked samples of one batch.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct CheckedBatch {
    index: usize,
    rows: Vec<CheckedSample>,
    lipschitz_seconds: f64,
}
