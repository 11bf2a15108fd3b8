//! Certificate search against the math: exact rates on scalars and on symmetric matrices
//! (the paper's optimality statement), the CONE reduction against the CONE LMIs
//! themselves, the structural Theorem's nestings and duality on random matrices, and
//! matrices that must fail (the paper's LDS counterexample, 2 I).

use contractive_deq::certificates::{Certificate, Model, Nonlinearity, Time};
use contractive_deq::search::Domain;
use contractive_deq::search::{
    damped_iteration, damped_report, largest_damped_step, search, search_conditions, search_lmi,
    Condition, SearchConfig, SearchResult, SearchStatus,
};
use faer::{Mat, MatRef, Side};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use Domain::*;
use Model::*;
use Nonlinearity::*;

fn cond(model: Model, nonlinearity: Nonlinearity, time: Domain) -> Condition {
    Condition {
        model,
        nonlinearity,
        time,
    }
}

/// Entries uniform with variance scale^2 / n (spectral radius about `scale`).
fn random_w(n: usize, scale: f64, seed: u64) -> Mat<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = scale * 3f64.sqrt() / (n as f64).sqrt();
    Mat::from_fn(n, n, |_, _| s * (rng.random::<f64>() * 2.0 - 1.0))
}

fn symmetric(w: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(w.nrows(), w.ncols(), |i, j| 0.5 * (w[(i, j)] + w[(j, i)]))
}

fn tight() -> SearchConfig {
    SearchConfig {
        tol: 1e-6,
        max_newton: 1000,
    }
}

/// The rate reached, as "contraction": c for continuous time, -rho for discrete, so that
/// larger is better for both.
fn goodness(r: &SearchResult) -> f64 {
    match r.condition.time {
        Continuous => r.best_rate,
        Discrete => -r.best_rate,
    }
}

fn spectral_abscissa_sym(w: &Mat<f64>) -> f64 {
    let e = w.self_adjoint_eigenvalues(Side::Lower).unwrap();
    e.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
}

fn holds(cert: Certificate, w: MatRef<'_, f64>, p: MatRef<'_, f64>, q: &[f64]) -> bool {
    cert.evaluate(w, p, q).unwrap().relative() <= 1e-9
}

#[test]
fn scalars_have_their_exact_rates() {
    for w in [-0.7, -0.2, 0.0, 0.3, 0.6] {
        let m = Mat::<f64>::from_fn(1, 1, |_, _| w);
        let got = |c: Condition| search_lmi(m.as_ref(), c, &tight()).unwrap();
        for model in [FiringRate, Hopfield] {
            // Continuous MONE: 1 - max(w, 0); discrete: |w|; continuous CONE: 1 - |w|.
            let r = got(cond(model, Mone, Continuous));
            assert!(
                (r.best_rate - (1.0 - w.max(0.0))).abs() < 1e-4,
                "{model:?} {w}: {r:?}"
            );
            let cr = r.certified_rate();
            assert!(
                cr.unwrap() <= 1.0 - w.max(0.0) + 1e-12,
                "{model:?} {w}: {r:?}"
            );
            for nl in [Mone, Cone] {
                let r = got(cond(model, nl, Discrete));
                assert!(
                    (r.best_rate - w.abs()).abs() < 1e-3,
                    "{model:?} {nl:?} {w}: {r:?}"
                );
            }
            let r = got(cond(model, Cone, Continuous));
            assert!(
                (r.best_rate - (1.0 - w.abs())).abs() < 1e-4,
                "{model:?} {w}: {r:?}"
            );
        }
    }
}

#[test]
fn symmetric_matrices_reach_the_optimal_rate_and_no_better() {
    // The paper's Proposition "Log-optimal characterization for symmetric weights": the
    // best rate of fr_cts_mone is 1 - alpha for spectral abscissa alpha in (0, 1), and 1 for
    // alpha <= 0; no norm does better (x' = -x + W x is in the MONE class).
    for (seed, n, scale, shift) in [(1, 4, 0.5, 0.0), (2, 8, 0.6, 0.0), (3, 6, 0.5, -1.0)] {
        let mut w = symmetric(&random_w(n, scale, seed));
        for i in 0..n {
            w[(i, i)] += shift;
        }
        let alpha = spectral_abscissa_sym(&w);
        assert!(alpha < 1.0);
        let optimum = 1.0 - alpha.max(0.0);
        for model in [FiringRate, Hopfield] {
            let r = search_lmi(w.as_ref(), cond(model, Mone, Continuous), &tight()).unwrap();
            let found = r.certified.as_ref().expect("certified");
            let c = r.certified_rate().unwrap();
            assert!(
                c <= optimum + 1e-9,
                "{model:?} n {n}: {c} above the optimum {optimum}"
            );
            assert!(
                c >= optimum - 2e-3,
                "{model:?} n {n}: {c} short of {optimum}"
            );
            // The same P and Q at a rate 0.01 past the optimum must fail.
            let past = Certificate {
                time: Time::Continuous { c: optimum + 0.01 },
                ..found.certificate
            };
            assert!(!holds(past, w.as_ref(), found.p.as_ref(), &found.q));
        }
    }
}

/// The paper's LDS counterexample [[0, 4], [-4, 0]] (eigenvalues +-4i).
fn lds() -> Mat<f64> {
    Mat::<f64>::from_fn(2, 2, |i, j| match (i, j) {
        (0, 1) => 4.0,
        (1, 0) => -4.0,
        _ => 0.0,
    })
}

#[test]
fn complex_eigenvalues_bound_the_mone_rate_by_re_z_plus_abs_z() {
    // W = a I + b J (J = [[0, 1], [-1, 0]]), eigenvalues a +- i b: the continuous MONE rate
    // is at most 1 - (a + sqrt(a^2 + b^2)) / 2 (`search` module docs), which Q = I and
    // the right P attain (W is normal: its numerical range is the segment between its
    // eigenvalues). The linear bound 1 - max(a, 0) says much less.
    for (a, b) in [(-0.5, 1.0), (0.2, 0.6), (-1.5, 2.5)] {
        let w = Mat::<f64>::from_fn(2, 2, |i, j| match (i, j) {
            (0, 0) | (1, 1) => a,
            (0, 1) => b,
            _ => -b,
        });
        let bound = 1.0 - 0.5 * (a + (a * a + b * b).sqrt());
        for model in [FiringRate, Hopfield] {
            let r = search_lmi(w.as_ref(), cond(model, Mone, Continuous), &tight()).unwrap();
            assert!((r.rate_bound - bound).abs() < 1e-12, "{}", r.rate_bound);
            assert!(
                bound < 1.0f64.min(1.0 - a) - 0.05,
                "the linear bound is as sharp"
            );
            let c = r.certified_rate().expect("certified");
            assert!(c <= bound + 1e-9, "{model:?} {a} {b}: {c} above {bound}");
            assert!(c >= bound - 2e-3, "{model:?} {a} {b}: {c} short of {bound}");
        }
    }
    // The paper's counterexample (eigenvalues +-4i): ruled out before any search.
    let r = search(lds().as_ref(), cond(FiringRate, Mone, Continuous), &tight()).unwrap();
    assert_eq!(r.status, SearchStatus::RuledOut);
    assert_eq!(r.rate_bound, -1.0);
}

#[test]
fn the_cone_reduction_matches_the_cone_lmis() {
    for (seed, n, scale) in [(4, 3, 0.6), (5, 6, 0.8), (6, 8, 0.5)] {
        let w = random_w(n, scale, seed);
        for model in [FiringRate, Hopfield] {
            for time in [Continuous, Discrete] {
                let c = cond(model, Cone, time);
                let reduced = search(w.as_ref(), c, &tight()).unwrap();
                let full = search_lmi(w.as_ref(), c, &tight()).unwrap();
                assert!(
                    (reduced.best_rate - full.best_rate).abs() < 2e-3,
                    "{} n {n}: reduction {} vs LMI {}",
                    c.name(),
                    reduced.best_rate,
                    full.best_rate
                );
                // The reduction's certificate passed the exact check.
                assert_eq!(
                    reduced.certified.is_some(),
                    full.certified.is_some(),
                    "{} n {n}: {reduced:?} {full:?}",
                    c.name()
                );
                if let Some(f) = &reduced.certified {
                    assert!(f.report.max_eigenvalue < 0.0);
                }
            }
        }
    }
}

#[test]
fn the_structural_theorem_holds_on_random_matrices() {
    let cfg = SearchConfig::default();
    let mut certified = 0;
    for (seed, n, scale, sym) in [
        (7, 4, 0.7, false),
        (8, 6, 0.9, false),
        (9, 8, 0.6, false),
        (10, 6, 0.9, true),
        (11, 10, 1.2, false),
    ] {
        let mut w = random_w(n, scale, seed);
        if sym {
            w = symmetric(&w);
        }
        let all = search_conditions(w.as_ref(), &Condition::all(), &cfg).unwrap();
        // No certificate beats the spectral bound of the linear activations.
        for r in &all {
            if let Some(rate) = r.certified_rate() {
                let ok = match r.condition.time {
                    Continuous => rate <= r.rate_bound + 1e-9,
                    Discrete => rate >= r.rate_bound - 1e-9,
                };
                assert!(
                    ok,
                    "{}: {rate} beats the bound {}",
                    r.condition.name(),
                    r.rate_bound
                );
            }
        }
        let get = |m: Model, nl: Nonlinearity, t: Domain| {
            all.iter().find(|r| r.condition == cond(m, nl, t)).unwrap()
        };
        for model in [FiringRate, Hopfield] {
            for time in [Continuous, Discrete] {
                // 1. CONE within MONE.
                let (cone, mone) = (get(model, Cone, time), get(model, Mone, time));
                assert!(
                    goodness(mone) >= goodness(cone) - 1e-3,
                    "{model:?} {time:?} n {n}"
                );
                if let Some(f) = &cone.certified {
                    let as_mone = Certificate {
                        nonlinearity: Mone,
                        ..f.certificate
                    };
                    assert!(holds(as_mone, w.as_ref(), f.p.as_ref(), &f.q));
                }
            }
            for nl in [Cone, Mone] {
                // 2. Discrete within continuous, with c = (1 - rho^2) / 2.
                let (disc, cts) = (get(model, nl, Discrete), get(model, nl, Continuous));
                if let Some(f) = &disc.certified {
                    certified += 1;
                    let rho = disc.certified_rate().unwrap();
                    let c = 0.5 * (1.0 - rho * rho);
                    assert!(cts.best_rate >= c - 1e-3, "{model:?} {nl:?} n {n}");
                    let as_cts = Certificate {
                        time: Time::Continuous { c },
                        ..f.certificate
                    };
                    assert!(holds(as_cts, w.as_ref(), f.p.as_ref(), &f.q));
                }
            }
        }
        // 3. Duality: W under firing-rate <=> W^T under Hopfield, both ways.
        let wt = w.transpose().to_owned();
        let dual = search_conditions(wt.as_ref(), &Condition::all(), &cfg).unwrap();
        for r in &all {
            let other = Condition {
                model: match r.condition.model {
                    FiringRate => Hopfield,
                    Hopfield => FiringRate,
                },
                ..r.condition
            };
            // `search` finds the Hopfield MONE rates through this very duality: compare
            // with the Hopfield LMI searched directly instead.
            let direct;
            let d = match other.nonlinearity {
                Mone => {
                    direct = search_lmi(wt.as_ref(), other, &cfg).unwrap();
                    &direct
                }
                Cone => dual.iter().find(|x| x.condition == other).unwrap(),
            };
            assert!(
                (r.best_rate - d.best_rate).abs() < 2e-3,
                "{} of W {} vs {} of W^T {}",
                r.condition.name(),
                r.best_rate,
                other.name(),
                d.best_rate
            );
            // The map of the Theorem's proof, checked exactly: firing-rate (P, Q) of W
            // gives the Hopfield (P^-1, Q^-1) of W^T (rho^-2 P^-1 for discrete MONE).
            if let (Some(f), FiringRate, Mone) =
                (&r.certified, r.condition.model, r.condition.nonlinearity)
            {
                let n = f.p.nrows();
                let pinv = faer::linalg::solvers::Solve::solve(
                    &f.p.partial_piv_lu(),
                    &Mat::<f64>::identity(n, n),
                );
                let qinv: Vec<f64> = f.q.iter().map(|v| 1.0 / v).collect();
                let p2 = match f.certificate.time {
                    Time::Continuous { .. } => pinv,
                    Time::Discrete { rho } => pinv * (1.0 / (rho * rho)),
                };
                let hop = Certificate {
                    model: Hopfield,
                    ..f.certificate
                };
                assert!(
                    holds(hop, wt.as_ref(), p2.as_ref(), &qinv),
                    "{}",
                    r.condition.name()
                );
            }
        }
    }
    assert!(
        certified >= 4,
        "too few discrete certificates to test the nesting: {certified}"
    );
}

/// The negated LMI of a MONE condition at lambda, formed here from Table I (not by the
/// crate): [[lambda P, X], [X^T, Y]].
fn mone_matrix(
    model: Model,
    time: Domain,
    w: &Mat<f64>,
    p: &Mat<f64>,
    q: &[f64],
    lambda: f64,
) -> Mat<f64> {
    let n = w.nrows();
    let qm = Mat::<f64>::from_fn(n, n, |i, j| if i == j { q[i] } else { 0.0 });
    let (x, y) = match (model, time) {
        (FiringRate, Continuous) => (-(p + w.transpose() * &qm), &qm * 2.0),
        (FiringRate, Discrete) => (-(w.transpose() * &qm), &qm * 2.0 - p),
        (Hopfield, Continuous) => (-(p * w + &qm), &qm * 2.0),
        (Hopfield, Discrete) => (-qm.clone(), &qm * 2.0 - w.transpose() * p * w),
    };
    Mat::from_fn(2 * n, 2 * n, |r, c| match (r < n, c < n) {
        (true, true) => lambda * p[(r, c)],
        (true, false) => x[(r, c - n)],
        (false, true) => x[(c, r - n)],
        (false, false) => y[(r - n, c - n)],
    })
}

#[test]
fn firing_rate_and_hopfield_mone_are_congruent_through_w() {
    // The theorem behind mapping Hopfield MONE certificates from firing-rate ones (module
    // docs of `search`): with T = diag(W, I) and P~ = W^-T P W^-1,
    // T^T H(W; P~, Q) T = FR(W; P, Q) at every lambda, continuous and discrete, for any P, Q.
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    for (n, seed) in [(3, 1), (7, 2), (12, 3)] {
        let w = random_w(n, 1.3, seed);
        let a = Mat::<f64>::from_fn(n, n, |_, _| rng.random::<f64>() - 0.5);
        let p = &a * a.transpose() + Mat::<f64>::identity(n, n) * 0.1;
        let q: Vec<f64> = (0..n).map(|_| 0.1 + rng.random::<f64>()).collect();
        let winv =
            faer::linalg::solvers::Solve::solve(&w.partial_piv_lu(), &Mat::<f64>::identity(n, n));
        let pt = winv.transpose() * &p * &winv;
        let t = Mat::<f64>::from_fn(2 * n, 2 * n, |r, c| match (r < n, c < n) {
            (true, true) => w[(r, c)],
            (false, false) if r == c => 1.0,
            _ => 0.0,
        });
        for time in [Continuous, Discrete] {
            for lambda in [0.3, 1.7] {
                let fr = mone_matrix(FiringRate, time, &w, &p, &q, lambda);
                let h = mone_matrix(Hopfield, time, &w, &pt, &q, lambda);
                let diff = t.transpose() * &h * &t - &fr;
                assert!(
                    diff.norm_max() <= 1e-10 * fr.norm_max(),
                    "{time:?} n {n}: {}",
                    diff.norm_max()
                );
                // Not an identity of any two matrices: P itself in place of P~ breaks it.
                let wrong = t.transpose() * mone_matrix(Hopfield, time, &w, &p, &q, lambda) * &t;
                assert!((wrong - &fr).norm_max() > 1e-3);
            }
        }
    }
}

#[test]
fn hopfield_mone_certificates_hold_on_the_hopfield_lmi() {
    // `search` certifies Hopfield MONE through the firing-rate condition of W (conjugacy)
    // and, for a singular W, of W^T (duality); the certificate it returns must hold on the
    // Hopfield LMI of W itself, its rate must be as sharp as the direct search of that LMI,
    // and the same P, Q must fail a sharper rate.
    let cfg = SearchConfig::default();
    let mut checked = 0;
    for (seed, n, scale) in [
        (21, 5, 0.6),
        (22, 8, 0.8),
        (23, 12, 0.7),
        (24, 6, 1.1),
        (25, 7, 0.7),
    ] {
        let mut w = random_w(n, scale, seed);
        // A nearly singular W (the Hopfield form's P is then held only weakly) and a
        // singular one (no conjugacy: the duality route).
        let singular = seed == 25;
        if seed == 23 {
            for i in 0..n {
                w[(i, 0)] *= 1e-3;
            }
        }
        if singular {
            for i in 0..n {
                w[(i, 2)] = 0.0;
            }
        }
        for time in [Continuous, Discrete] {
            let c = cond(Hopfield, Mone, time);
            let mapped = search(w.as_ref(), c, &cfg).unwrap();
            let direct = search_lmi(w.as_ref(), c, &cfg).unwrap();
            assert!(
                goodness(&mapped) >= goodness(&direct) - 2e-3,
                "{} n {n}: mapped {} direct {}",
                c.name(),
                mapped.best_rate,
                direct.best_rate
            );
            assert_eq!(mapped.certified.is_some(), direct.certified.is_some());
            // The rate is exactly the firing-rate one of W (of W^T for the singular W in
            // discrete time, the duality route; in continuous time the Riccati route needs
            // no W^-1): a fallback to the direct search, were both to fail, gives another.
            let by_duality = singular && time == Discrete;
            let source = if by_duality {
                w.transpose().to_owned()
            } else {
                w.clone()
            };
            let fr = search(source.as_ref(), cond(FiringRate, Mone, time), &cfg).unwrap();
            assert_eq!(mapped.certified_rate(), fr.certified_rate(), "{}", c.name());
            assert_eq!(mapped.best_rate, fr.best_rate, "{}", c.name());
            // Searched together, the firing-rate search is shared: no Newton step of its own.
            let both =
                search_conditions(w.as_ref(), &[cond(FiringRate, Mone, time), c], &cfg).unwrap();
            assert_eq!(both[1].best_rate, mapped.best_rate);
            if !by_duality && both[0].status != SearchStatus::RuledOut {
                assert_eq!(both[1].newton_steps, 0);
            }
            if let Some(f) = &mapped.certified {
                checked += 1;
                assert_eq!(f.certificate.model, Hopfield);
                assert!(holds(f.certificate, w.as_ref(), f.p.as_ref(), &f.q));
                let sharper = Certificate {
                    time: match f.certificate.time {
                        Time::Continuous { c } => Time::Continuous { c: c + 0.01 },
                        Time::Discrete { rho } => Time::Discrete { rho: rho - 0.01 },
                    },
                    ..f.certificate
                };
                let report = sharper.evaluate(w.as_ref(), f.p.as_ref(), &f.q).unwrap();
                assert!(report.max_eigenvalue > 0.0, "{} n {n}", c.name());
            }
        }
    }
    assert!(checked >= 6, "too few certified cases: {checked}");
}

#[test]
fn damped_iteration_certificates_hold_and_fail_just_past_their_factor() {
    let cfg = SearchConfig::default();
    for (seed, n, scale) in [(31, 4, 0.8), (32, 8, 1.5), (33, 12, 3.0)] {
        // Shifted left, like trained W(u): eigenvalues of real part below 1, some far below.
        let mut w = random_w(n, scale, seed);
        for i in 0..n {
            w[(i, i)] -= scale;
        }
        let a_max = largest_damped_step(w.as_ref()).unwrap();
        assert!(a_max > 0.0 && a_max <= 1.0);
        let d = damped_iteration(w.as_ref(), &[0.5, 0.85], &cfg)
            .unwrap()
            .expect("a damped step contracts a W whose eigenvalues have real part below 1");
        assert!(d.factor < 1.0 && d.step <= a_max);
        let pe = contractive_deq::certificates::Enclosure::exact(d.p.as_ref());
        let r = damped_report(w.as_ref(), d.step, d.factor, &pe, &d.q).unwrap();
        assert!(r.certified() && r.max_eigenvalue < 0.0);
        let sharper = damped_report(w.as_ref(), d.step, d.factor - 0.01, &pe, &d.q);
        assert!(sharper.unwrap().max_eigenvalue > 0.0, "n {n}");
        // No certificate beats the linear network's spectral radius at the same step.
        let lin = Mat::<f64>::from_fn(n, n, |i, j| {
            d.step * w[(i, j)] + if i == j { 1.0 - d.step } else { 0.0 }
        });
        let radius = lin
            .eigenvalues()
            .unwrap()
            .iter()
            .map(|z| z.norm())
            .fold(0.0, f64::max);
        assert!(d.factor >= radius - 1e-9, "n {n}: {} < {radius}", d.factor);
    }
    // At a = 1 the damped iteration is the plain one: its factor is fr_disc_mone's.
    let w = random_w(6, 0.6, 34);
    assert_eq!(largest_damped_step(w.as_ref()).unwrap(), 1.0);
    let d = damped_iteration(w.as_ref(), &[1.0], &cfg).unwrap().unwrap();
    let fr = search(w.as_ref(), cond(FiringRate, Mone, Discrete), &cfg).unwrap();
    assert!(
        (d.factor - fr.certified_rate().unwrap()).abs() < 2e-3,
        "{} vs {}",
        d.factor,
        fr.best_rate
    );
    // A W with an eigenvalue of real part >= 1 has no contracting step.
    let two = Mat::<f64>::from_fn(3, 3, |i, j| if i == j { 1.5 } else { 0.0 });
    assert_eq!(largest_damped_step(two.as_ref()).unwrap(), 0.0);
    assert!(damped_iteration(two.as_ref(), &[0.5], &cfg)
        .unwrap()
        .is_none());
    assert!(damped_iteration(w.as_ref(), &[1.5], &cfg).is_err());
}

#[test]
fn matrices_that_do_not_contract_get_no_certificate() {
    // The paper's counterexample (Proposition "Relationship with Lyapunov Diagonal
    // Stability"): W - I is diagonally stable, yet no fixed norm certifies contraction.
    let r = search_lmi(lds().as_ref(), cond(FiringRate, Mone, Continuous), &tight()).unwrap();
    assert!(r.certified.is_none() && r.best_rate <= 0.0, "{r:?}");
    // 2 I: the linear system x' = x expands; nothing holds.
    let two = Mat::<f64>::from_fn(3, 3, |i, j| if i == j { 2.0 } else { 0.0 });
    for r in search_conditions(two.as_ref(), &Condition::all(), &SearchConfig::default()).unwrap() {
        assert!(r.certified.is_none(), "{}: {r:?}", r.condition.name());
        // Ruled out by the spectrum (eigenvalue 2) before any search.
        assert_eq!(r.status, SearchStatus::RuledOut, "{}", r.condition.name());
    }
}

#[test]
fn bad_matrices_are_errors() {
    let rect = Mat::<f64>::zeros(2, 3);
    assert!(search(rect.as_ref(), cond(FiringRate, Mone, Continuous), &tight()).is_err());
    let mut nan = Mat::<f64>::zeros(2, 2);
    nan[(0, 1)] = f64::NAN;
    assert!(search(nan.as_ref(), cond(FiringRate, Cone, Discrete), &tight()).is_err());
    assert!(Condition::parse("fr_cts_mone").is_ok());
    let e = Condition::parse("fr_mone").unwrap_err().to_string();
    assert!(e.contains("fr_mone") && e.contains("h_disc_cone"), "{e}");
}

/// Three W(u) of the trained MNIST model (`results/mnist/best`, test samples 0, 3 and 1),
/// 32 x 32, f64 little-endian, row-major: ill-conditioned (sigma_min / sigma_max about
/// 1e-5), as trained W(u) are.
fn trained_ws() -> Vec<Mat<f64>> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/search/mnist-w.bin"
    );
    let bytes = std::fs::read(path).unwrap();
    let n = 32;
    bytes
        .chunks_exact(n * n * 8)
        .map(|m| {
            let v: Vec<f64> = m
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                .collect();
            Mat::from_fn(n, n, |i, j| v[i * n + j])
        })
        .collect()
}

#[test]
fn hopfield_certificates_of_ill_conditioned_trained_w_are_mapped_or_solved_for() {
    // On trained W(u) the firing-rate point maps to a Hopfield matrix whose margin f64
    // cannot always prove: then P is solved for from the Riccati equation of the
    // firing-rate Q (no Newton steps). Either way the certificate holds on the Hopfield LMI
    // of W at exactly the firing-rate rate, and fails 0.01 past it. (The recentering and
    // duality routes behind these: `search::hopfield`'s unit tests.)
    let cfg = SearchConfig::default();
    let conditions = [
        cond(FiringRate, Mone, Continuous),
        cond(Hopfield, Mone, Continuous),
    ];
    for (i, w) in trained_ws().iter().enumerate() {
        let s = w.singular_values().unwrap();
        let (smax, smin) = (s[0].max(s[31]), s[0].min(s[31]));
        assert!(smin < 1e-3 * smax, "sample {i}: not ill-conditioned");
        let r = search_conditions(w.as_ref(), &conditions, &cfg).unwrap();
        let (fr, h) = (&r[0], &r[1]);
        let f = h.certified.as_ref().expect("certified");
        assert_eq!(f.certificate.model, Hopfield);
        assert!(f.report.certified());
        assert!(holds(f.certificate, w.as_ref(), f.p.as_ref(), &f.q));
        assert_eq!(fr.certified_rate(), h.certified_rate(), "sample {i}");
        assert_eq!(h.newton_steps, 0, "sample {i}");
        // ... and no sharper: the same P and Q fail 0.01 past it.
        let sharper = Certificate {
            time: Time::Continuous {
                c: h.certified_rate().unwrap() + 0.01,
            },
            ..f.certificate
        };
        let report = sharper.evaluate(w.as_ref(), f.p.as_ref(), &f.q).unwrap();
        assert!(report.max_eigenvalue > 0.0, "sample {i}");
    }
    // Which of the two routes proves a sample depends on the firing-rate point's margin;
    // the map itself is tested on random W (`hopfield_mone_certificates_hold_on_the_hopfield_lmi`:
    // in discrete time, where there is no Riccati route, at exactly the firing-rate rate).
}
