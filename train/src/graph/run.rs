//! Training, certification and benchmarks of graph models.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use contractive_deq::optim::{clip_scale, Optimizer};
use contractive_deq::parameterization::{for_graph, Guarantee};
use contractive_deq::profile::{self, Span};
use serde::Serialize;

use super::config::GraphTrainConfig;
use super::{build, evaluate, load_data, score, GraphData};
use crate::checkpoint::{self, EpochRecord, PartialEpoch, RunState};
use crate::run::{EpochEval, LoopConfig, Score, Slot, TrainOptions, Trainee};

/// Fills the model's sizes from the data (0 = the data's) and checks them against it.
fn fit_to_data(cfg: &mut GraphTrainConfig, data: &GraphData) -> Result<()> {
    let (f, c) = (data.graph.num_features, data.graph.classes);
    for (field, v, want) in [
        ("model.features", &mut cfg.model.features, f),
        ("model.classes", &mut cfg.model.classes, c),
    ] {
        if *v == 0 {
            *v = want;
        } else if *v != want {
            bail!("`{field}` is {v} but the graph has {want}");
        }
    }
    cfg.model.validate().context("invalid value in [model]")?;
    Ok(())
}

/// A graph model in training: one full-batch step an epoch, with warm starts when the
/// config asks for them.
struct GraphTrainee {
    cfg: GraphTrainConfig,
    config_toml: String,
    varmap: candle_nn::VarMap,
    model: super::GraphClassifier,
    opt: Optimizer,
    data: GraphData,
    /// The last training and evaluation equilibria (warm starts).
    x_train: Option<Tensor>,
    x_eval: Option<Tensor>,
    /// The last training solve, for the epoch line.
    last_solve: Option<contractive_deq::SolveStats>,
}

impl Trainee for GraphTrainee {
    type Batch = ();

    fn batches_per_epoch(&self) -> usize {
        1
    }

    fn batches(&self, _epoch: usize, start: usize) -> Box<dyn Iterator<Item = Result<()>>> {
        Box::new((start..1).map(|_| Ok(())))
    }

    fn optimizer_step(&self) -> u64 {
        self.opt.step
    }

    fn train_batch(&mut self, _batch: (), lr: f64, seed: u64) -> Result<PartialEpoch> {
        let data = &self.data;
        let out = self.model.forward_t(
            &data.features,
            &data.adjacency,
            Some(seed),
            self.x_train.as_ref(),
        )?;
        let (loss, train_score) = score(&out.logits, &data.labels, &data.train)?;
        if !train_score.loss.is_finite() {
            bail!("the loss is {}", train_score.loss);
        }
        let grads = loss.backward()?;
        let adjoint = out.adjoint.stats();
        crate::step::check_adjoint(
            adjoint.as_ref(),
            self.cfg.train.max_unconverged_adjoint,
            false,
        )?;
        let norm = self.opt.grad_norm(&grads)?;
        if !norm.is_finite() {
            bail!("the gradient norm is {norm}");
        }
        self.opt
            .step(&grads, lr, clip_scale(norm, self.cfg.train.grad_clip))?;
        if self.cfg.train.warm_start {
            self.x_train = Some(out.state);
        }
        let stats = out.stats;
        let nodes = train_score.nodes;
        let mut d = PartialEpoch {
            loss_sum: train_score.loss * nodes as f64,
            correct: (train_score.accuracy * nodes as f64).round() as usize,
            seen: nodes,
            solves: stats.len(),
            processed: data.graph.nodes(),
            steps_sum: stats.steps.iter().sum::<usize>() as f64,
            converged: (stats.converged_fraction() * stats.len() as f64).round() as usize,
            ..Default::default()
        };
        if let Some(a) = &adjoint {
            d.adjoint_steps_sum = a.steps.iter().sum::<usize>() as f64;
            d.adjoint_unconverged = crate::step::unconverged(a);
            d.adjoint_max_bound = crate::step::proven_bound(a);
            d.adjoint_max_apriori = out.adjoint.apriori_bound();
        }
        self.last_solve = Some(stats);
        Ok(d)
    }

    fn evaluate(&mut self) -> Result<EpochEval> {
        let (ev, xe) = evaluate(&self.model, &self.data, self.x_eval.as_ref())?;
        if self.cfg.train.warm_start {
            self.x_eval = Some(xe);
        }
        let on = |s: super::NodeScore| Score {
            loss: s.loss,
            accuracy: s.accuracy,
            mean_steps: ev.solve.mean_steps(),
            converged: ev.solve.converged_fraction(),
        };
        Ok(EpochEval {
            validation: ev.validation.map(on),
            test: on(ev.test),
            ema_validation: None,
            ema_test: None,
        })
    }

    fn save(&self, slot: Slot, dir: &Path, state: &RunState) -> Result<()> {
        match slot {
            Slot::Last | Slot::Best => {
                // `last/` keeps the warm starts, so that a resume starts where the run was.
                let mut warm = HashMap::new();
                if slot == Slot::Last {
                    for (key, x) in [("train", &self.x_train), ("eval", &self.x_eval)] {
                        if let Some(x) = x {
                            warm.insert(key.to_string(), x.clone());
                        }
                    }
                }
                checkpoint::save_with(
                    dir,
                    &self.varmap,
                    &self.opt.state()?,
                    &self.config_toml,
                    state,
                    None,
                    (!warm.is_empty()).then_some(&warm),
                )
            }
            // Graph runs keep no weight average.
            Slot::BestEma => Ok(()),
        }
    }

    fn epoch_line(&self, r: &EpochRecord, epochs: usize) -> String {
        let s = self.last_solve.as_ref();
        format!(
            "epoch {}/{epochs}: loss {:.4} train {:.2}% val {} test {:.2}% | solve {} it (bound {:.0}), certified error {:.1e} | adjoint {:.0} it, certified error {} | {:.2}s",
            r.epoch,
            r.train_loss,
            100.0 * r.train_accuracy,
            r.validation_accuracy
                .map_or("-".into(), |v| format!("{:.2}%", 100.0 * v)),
            100.0 * r.test_accuracy,
            s.map_or(0, |s| s.max_steps()),
            s.and_then(|s| s.apriori_steps.first().copied()).unwrap_or(f64::NAN),
            s.and_then(|s| s.error_bound.first().copied()).unwrap_or(f64::NAN),
            r.train_adjoint_steps,
            match (r.train_adjoint_error_bound, r.train_adjoint_apriori_bound) {
                (Some(b), Some(a)) => format!("{b:.1e} (a priori {a:.1e})"),
                (Some(b), None) => format!("{b:.1e}"),
                _ => "-".into(),
            },
            r.epoch_seconds
        )
    }
}

/// Trains (or resumes) a graph run; returns its final state.
pub fn train(mut cfg: GraphTrainConfig, opts: &TrainOptions) -> Result<RunState> {
    let _lock = crate::run::open_run_folder(opts)?;
    let device = &opts.device;
    let data = load_data(&cfg, opts.data_dir.as_deref(), device)?;
    fit_to_data(&mut cfg, &data)?;
    cfg.model.backend = opts.backend;
    let (varmap, model) = build(&cfg, device, DType::F32)?;
    let mut opt =
        Optimizer::new(cfg.optimizer, checkpoint::trainable(&varmap))?.with_backend(opts.backend);
    let parameters: usize = opt.vars().iter().map(|(_, v)| v.elem_count()).sum();
    let (mut x_train, mut x_eval) = (None, None);
    let state = if opts.resume {
        let dir = checkpoint::resolve(&opts.out.join("last"));
        let loaded = super::load(&dir, device, DType::F32)?;
        checkpoint::copy_vars(&loaded.varmap, &varmap)?;
        opt.load_state_exact(
            &checkpoint::load_optimizer(&dir, device)?,
            loaded.state.step,
        )?;
        // A run with warm starts saved them once it had any (after its first step).
        if cfg.train.warm_start && loaded.state.step > 0 {
            let mut warm = checkpoint::load_equilibria(&dir, device)?;
            x_train = warm.remove("train");
            x_eval = warm.remove("eval");
        }
        loaded.state
    } else {
        crate::run::fresh_state(
            parameters,
            (0..data.graph.classes).map(|c| c.to_string()).collect(),
        )
    };
    let schedule = LoopConfig {
        epochs: cfg.train.epochs,
        seed: cfg.seed,
        lr: cfg.schedule,
        base_lr: cfg.optimizer.lr(),
        checkpoint_every: 0,
    };
    let mut trainee = GraphTrainee {
        config_toml: cfg.to_toml()?,
        cfg,
        varmap,
        model,
        opt,
        data,
        x_train,
        x_eval,
        last_solve: None,
    };
    crate::run::run(&mut trainee, &schedule, opts, state)
}

/// The run's summary line.
pub fn summary(state: &RunState) -> String {
    let best = state.history.get(state.best_epoch.wrapping_sub(1));
    let last = state.history.last();
    match (best, last) {
        (Some(b), Some(l)) => format!(
            "{} epochs: best validation epoch {} (validation {}, test {:.2}%), final test {:.2}%, equilibria converged {:.0}% of epochs",
            state.epoch,
            b.epoch,
            b.validation_accuracy.map_or("-".into(), |v| format!("{:.2}%", 100.0 * v)),
            100.0 * b.test_accuracy,
            100.0 * l.test_accuracy,
            100.0 * state.history.iter().filter(|r| r.train_converged == 1.0 && r.test_converged == 1.0).count() as f64
                / state.history.len() as f64
        ),
        _ => "no epoch completed".into(),
    }
}

/// What `cdeq certify` found on a graph checkpoint.
#[derive(Debug, Clone, Serialize)]
pub struct GraphCertificate {
    /// The fields every `cdeq certify` has: the condition's name, one sample, the failures
    /// counted, the LMI's proven margin as the worst.
    #[serde(flatten)]
    pub summary: crate::certify::CertifySummary,
    /// The LMI checked on W in words (fr_disc_mone with rho, or fr_cts_mone with c and the
    /// graph condition).
    pub condition: String,
    /// Its computed largest eigenvalue relative to the LMI's norm bound (an estimate).
    pub lmi_relative: f64,
    /// Its proven relative margin: lambda_max <= -margin ||M|| (> 0: the LMI is proven).
    pub lmi_margin: f64,
    /// Continuous time: the proven relative margin of P - 4 (1 - c) Q < 0 (> 0: proven).
    pub graph_condition: Option<f64>,
    /// A proven lower bound of P's smallest eigenvalue (> 0: P > 0 is proven).
    pub p_min_eigenvalue: f64,
    /// That bound over a bound of ||P||: a proven lower bound of P's conditioning.
    pub p_conditioning: f64,
    /// The adjacency is symmetric as stored (an undirected graph).
    pub symmetric: bool,
    /// The proven bound on ||A||_2.
    pub norm_bound: f64,
    /// The proven interval of A's spectrum (symmetric A only).
    pub spectrum: Option<(f64, f64)>,
    /// What the certificate needs of A, in words.
    pub adjacency_needed: String,
    /// The contraction factor (discrete) or the certified factor of the damped step.
    pub factor: f64,
    /// The step of the certified iteration.
    pub step: f64,
    /// The equilibrium's certified relative error (NaN when the adjacency is not covered
    /// and nothing was solved).
    pub error_bound: f64,
    /// Iterations.
    pub iterations: usize,
    /// The a-priori bound on them.
    pub apriori: f64,
    /// What failed, in words.
    pub failure_reasons: Vec<String>,
}

/// Checks a graph checkpoint's certificate in f64: the LMI of W with the parameterization's
/// P and Q, the graph condition (continuous time), P > 0, what the certificate needs of A
/// (its proven norm bound, or its symmetry and proven spectrum),
/// and solves the equilibrium with its certified bound.
pub fn certify(
    path: &std::path::Path,
    data_dir: Option<&std::path::Path>,
    device: &Device,
    tol: f64,
) -> Result<GraphCertificate> {
    let l = super::load(path, device, DType::F64)?;
    let data = load_data(&l.config, data_dir, device)?;
    let data = GraphData {
        features: data.features.to_dtype(DType::F64)?,
        ..data
    };
    let deq = l.model.deq();
    let param = deq.config().param;
    let syn = deq.synaptic()?;
    let (we, pe, qe) = contractive_deq::certificates::parameterization_inputs(&syn, 0)?;
    let parameterization = for_graph(&param)?;
    let guarantee = parameterization.guarantee();
    if guarantee == Guarantee::None {
        // (A graph layer refuses a W without a certificate when it is built.)
        bail!("a graph W without a certificate");
    }
    let label = parameterization.label();
    let cert = guarantee
        .certificate()
        .expect("a guarantee with a certificate");
    let report = cert.evaluate_enclosed(&we, &pe, &qe)?;
    let p_def = contractive_deq::certificates::definite::positive_definite(&pe)?;
    // The graph form's P - k Q < 0 (k = 4 (1 - c)), proven (its `lower` bounds -lambda_max).
    let graph_condition = match parameterization.metric_bound() {
        Some(k) => Some(contractive_deq::certificates::definite::negative_definite(
            &pe.sub(&qe.scale(k)),
        )?),
        None => None,
    };
    let condition = deq.config().adjacency_condition();
    let adjacency_check = data.adjacency.satisfies(condition);
    let graph_ok = adjacency_check.is_ok();
    let c = contractive_deq::layers::deq::contraction(&syn, &param)?;
    // The iteration is only certified on an adjacency the theorem covers: solve there.
    let solve = if graph_ok {
        Some(evaluate(&l.model, &data, None)?.0.solve)
    } else {
        None
    };
    let mut failures = Vec::new();
    if !report.certified() || !(report.relative_margin() >= tol) {
        failures.push(format!(
            "the LMI is not proven with a relative margin of {tol:.0e} (proven {:.3e}, computed largest eigenvalue {:.3e} relative)",
            report.relative_margin(),
            report.relative()
        ));
    }
    if let Some(g) = graph_condition.filter(|g| !g.proven()) {
        failures.push(format!(
            "P - 4 (1 - c) Q < 0 is not proven (computed largest eigenvalue {:.3e})",
            -g.estimate
        ));
    }
    if !p_def.proven() {
        failures.push(format!(
            "P > 0 is not proven (computed smallest eigenvalue {:.3e})",
            p_def.estimate
        ));
    }
    if let Err(reason) = adjacency_check {
        failures.push(reason);
    }
    if let Some(s) = solve.as_ref().filter(|s| s.converged_fraction() < 1.0) {
        failures.push(format!(
            "the equilibrium did not reach the certified tolerance in {} iterations (a-priori bound {})",
            s.steps[0], s.apriori_steps[0]
        ));
    }
    let summary = crate::certify::CertifySummary {
        certificate: match guarantee {
            Guarantee::Factor(_) => "fr_disc_mone",
            _ => "fr_cts_mone",
        }
        .into(),
        samples: 1,
        failures: failures.len(),
        certified: failures.is_empty(),
        worst_margin: report.relative_margin(),
    };
    Ok(GraphCertificate {
        summary,
        condition: label,
        lmi_relative: report.relative(),
        lmi_margin: report.relative_margin(),
        graph_condition: graph_condition.map(|g| g.relative()),
        p_min_eigenvalue: p_def.lower,
        p_conditioning: p_def.relative(),
        symmetric: data.adjacency.is_symmetric(),
        norm_bound: data.adjacency.norm_bound(),
        spectrum: data.adjacency.spectrum_bounds(),
        adjacency_needed: condition.to_string(),
        factor: c.factor[0],
        step: c.step[0],
        error_bound: solve.as_ref().map_or(f64::NAN, |s| s.error_bound[0]),
        iterations: solve.as_ref().map_or(0, |s| s.steps[0]),
        apriori: solve.as_ref().map_or(f64::NAN, |s| s.apriori_steps[0]),
        failure_reasons: failures,
    })
}

/// One measured graph benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct GraphBench {
    /// The fields every `cdeq bench` has: the step, the solve, its iterations.
    #[serde(flatten)]
    pub summary: crate::bench::BenchSummary,
    /// Nodes.
    pub nodes: usize,
    /// Stored adjacency entries (both directions and the diagonal).
    pub nnz: usize,
    /// State size per node.
    pub m: usize,
    /// Seconds of one evaluation from zero (median): the encoder, the equilibrium solve with
    /// the proof of its bound, the readout.
    pub solve_seconds: f64,
    /// Its iterations.
    pub solve_iterations: usize,
    /// Seconds of one certified iteration: the layer's solve less its proof, over its
    /// iterations (median over the runs).
    pub iteration_seconds: f64,
    /// Seconds of the proof of the solve's error bound (once a solve, after the loop).
    pub proof_seconds: f64,
    /// Peak resident memory of the process up to the end of the first equilibrium solve (the
    /// layer's, on the encoded bias; graph building included), bytes (Linux; 0 elsewhere),
    /// and what was resident just before that solve.
    pub solve_peak_rss_bytes: u64,
    pub resident_before_solve_bytes: u64,
    /// Seconds of one training step: forward solve, loss, backward (the certified adjoint
    /// solve), update (median).
    pub step_seconds: f64,
    /// Forward iterations of the step (with dropout, from zero).
    pub step_forward_iterations: usize,
    /// Peak resident memory of the process, bytes (Linux; 0 elsewhere).
    pub peak_rss_bytes: u64,
    /// Bytes the dense (I - a A (x) W) of Peaceman-Rachford would take in f32.
    pub dense_resolvent_bytes: f64,
}

/// Peak resident set size (VmHWM) on Linux, bytes (0 elsewhere).
pub fn peak_rss() -> u64 {
    status_bytes("VmHWM:")
}

/// The resident set size now (VmRSS) on Linux, bytes (0 elsewhere).
pub fn rss() -> u64 {
    status_bytes("VmRSS:")
}

/// Resets the peak resident set size to what is resident now (Linux's clear_refs), and
/// returns that resident size, bytes (0 where it cannot).
pub fn reset_peak_rss() -> u64 {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    status_bytes("VmRSS:")
}

fn status_bytes(field: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with(field)).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<u64>().ok())
            })
        })
        .map_or(0, |kb| kb * 1024)
}

/// Times the solve and a training step of the graph model of `cfg` (seeded initialization),
/// the median of `runs`.
pub fn bench(
    mut cfg: GraphTrainConfig,
    data_dir: Option<&std::path::Path>,
    runs: usize,
    weights: Option<&std::path::Path>,
    device: &Device,
) -> Result<GraphBench> {
    let data = load_data(&cfg, data_dir, device)?;
    fit_to_data(&mut cfg, &data)?;
    let (mut varmap, model) = build(&cfg, device, DType::F32)?;
    if let Some(ck) = weights {
        // A trained checkpoint's weights: the solves take the iterations they take there.
        checkpoint::load_weights(&mut varmap, &checkpoint::complete_folder(ck)?)?;
    }
    let mut opt = Optimizer::new(cfg.optimizer, checkpoint::trainable(&varmap))?;
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (mut solve_t, mut step_t, mut iter_t, mut proof_t) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut iters, mut step_iters) = (0, 0);
    let (mut resident_before_solve, mut solve_peak) = (0, 0);
    for run in 0..runs.max(1) {
        // The equilibrium solve alone, on the encoded bias: its time without the proof per
        // iteration, the proof's, and the process's peak memory up to the end of the first
        // one (graph building included: the peer's figures).
        let f = model.encode(&data.features, None)?;
        if run == 0 {
            resident_before_solve = rss();
        }
        profile::take();
        let (h, stats) = model.deq().solve(&data.adjacency, &f, None)?;
        if run == 0 {
            solve_peak = peak_rss();
        }
        drop((h, f));
        let spans = profile::take();
        let span = |s: Span| spans.iter().find(|x| x.0 == s).map_or(0.0, |x| x.1);
        let proof = span(Span::GraphProof);
        iter_t.push((span(Span::Solve) - proof) / stats.steps[0].max(1) as f64);
        proof_t.push(proof);
        let t = Instant::now();
        let (ev, _) = evaluate(&model, &data, None)?;
        solve_t.push(t.elapsed().as_secs_f64());
        iters = ev.solve.steps[0];
        let t = Instant::now();
        let out = model.forward_t(&data.features, &data.adjacency, Some(run as u64), None)?;
        let (loss, _) = score(&out.logits, &data.labels, &data.train)?;
        let grads = loss.backward()?;
        opt.step(&grads, cfg.optimizer.lr(), 1.0)?;
        step_t.push(t.elapsed().as_secs_f64());
        step_iters = out.stats.steps[0];
    }
    let n = data.graph.nodes() as f64;
    let m = cfg.model.deq.m as f64;
    let (solve_seconds, step_seconds) = (median(solve_t), median(step_t));
    Ok(GraphBench {
        summary: crate::bench::BenchSummary {
            train_step_seconds: step_seconds,
            eval_seconds: solve_seconds,
            mean_solver_steps: step_iters as f64,
        },
        nodes: data.graph.nodes(),
        nnz: data.adjacency.nnz(),
        m: cfg.model.deq.m,
        solve_seconds,
        solve_iterations: iters,
        iteration_seconds: median(iter_t),
        proof_seconds: median(proof_t),
        solve_peak_rss_bytes: solve_peak,
        resident_before_solve_bytes: resident_before_solve,
        step_seconds,
        step_forward_iterations: step_iters,
        peak_rss_bytes: peak_rss(),
        dense_resolvent_bytes: (n * m).powi(2) * 4.0,
    })
}
