//! Certificates against the math of the paper: the parameterization always certifies, the
//! skew-symmetric counterexample never does, and the inclusions of Theorem "Reductions and
//! duality" hold on random samples.

mod common;

use common::{free_vars, randn, rng};
use contractive_deq::certificates::{
    certify_sample, Certificate, LmiReport, Model, Nonlinearity, Time,
};
use contractive_deq::parameterization::{synaptic_matrix, DiagonalMap, ParamConfig};
use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, MatRef};
use proptest::prelude::*;
use rand::Rng;

fn mat(rows: &[Vec<f64>]) -> Mat<f64> {
    Mat::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

/// A random symmetric positive definite matrix A A^T + delta I.
fn random_spd(rng: &mut rand_chacha::ChaCha8Rng, n: usize, delta: f64) -> Mat<f64> {
    let a = randn(rng, &[n, n], 1.0).to_vec2::<f64>().unwrap();
    let a = mat(&a);
    let mut p = &a * a.transpose();
    for i in 0..n {
        p[(i, i)] += delta;
    }
    p
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]
    #[test]
    fn parameterized_w_always_certifies(
        seed in any::<u64>(),
        n_idx in 0usize..3,
        scale_exp in -2i32..=1,
        c in 0.0f64..0.99,
        clamped in any::<bool>(),
        bounded in any::<bool>(),
    ) {
        let n = [2usize, 8, 32][n_idx];
        let scale = 10f64.powi(scale_exp);
        let mut r = rng(seed);
        let free = free_vars(&mut r, 1, n, scale);
        let cfg = ParamConfig {
            time: contractive_deq::parameterization::TimeDomain::Continuous,
            rho: 0.9,
            s_form: contractive_deq::parameterization::SForm::Cayley,
            p_form: contractive_deq::parameterization::PForm::Square,
            c,
            eps: 1e-3,
            diagonal: if clamped { DiagonalMap::Clamped { floor: 1e-3 } } else { DiagonalMap::Exp { bound: 3.0 } },
            r_max: if bounded { 8.0 } else { f64::INFINITY },
            ..Default::default()
        };
        let syn = synaptic_matrix(&free, &cfg).unwrap();
        let rep = certify_sample(&syn, 0, c).unwrap();
        prop_assert!(on_or_inside(&rep), "n={n} scale={scale} c={c}: relative max eigenvalue {}", rep.relative());
    }
}

#[test]
fn certificate_is_tight_and_fails_for_a_larger_rate() {
    // The parameterization sits on the boundary of the LMI for its own c: with a much larger
    // c the same (W, P, Q) must fail, otherwise the check could not fail at all.
    let mut r = rng(7);
    let free = free_vars(&mut r, 1, 8, 1.0);
    let syn = synaptic_matrix(
        &free,
        &ParamConfig {
            c: 0.01,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(on_or_inside(&certify_sample(&syn, 0, 0.01).unwrap()));
    let rep = certify_sample(&syn, 0, 0.9).unwrap();
    assert!(
        rep.relative() > 1e-6,
        "c = 0.9 should not certify a W built for c = 0.01: {}",
        rep.relative()
    );
}

#[test]
fn skew_symmetric_counterexample_does_not_certify() {
    // W = [[0, 4], [-4, 0]]: W - I is LDS, yet no P and diagonal Q satisfy fr_cts_mone.
    let w = mat(&[vec![0.0, 4.0], vec![-4.0, 0.0]]);
    let wm = w.as_ref();
    // W + W^T = 0 < 2I: W - I is Lyapunov diagonally stable with Q = I.
    let sym = &w + w.transpose();
    assert!(sym.col_iter().all(|c| c.iter().all(|v| *v == 0.0)));
    let mut r = rng(11);
    let cert = Certificate::s_contraction(1e-6);
    for _ in 0..2000 {
        let p = random_spd(&mut r, 2, 1e-3);
        let q: Vec<f64> = (0..2)
            .map(|_| 10f64.powf(r.random_range(-3.0..3.0)))
            .collect();
        let rep = cert.evaluate(wm, p.as_ref(), &q).unwrap();
        assert!(
            rep.max_eigenvalue > 0.0,
            "certified the counterexample with P={p:?} q={q:?}"
        );
    }
}

/// Random (W, P, Q) that satisfy the firing-rate discrete-time CONE certificate (the smallest
/// set): Q = P diagonal-dominant and W small enough in the Q-norm.
fn disc_cone_sample(
    r: &mut rand_chacha::ChaCha8Rng,
    n: usize,
    rho: f64,
) -> (Mat<f64>, Mat<f64>, Vec<f64>) {
    let q: Vec<f64> = (0..n)
        .map(|_| 10f64.powf(r.random_range(-1.0..1.0)))
        .collect();
    // P <= Q: P = Q^{1/2} (s K) Q^{1/2} with ||s K|| <= 1, K SPD.
    let k = random_spd(r, n, 0.1);
    let knorm = k.singular_values().unwrap()[0];
    let p = Mat::from_fn(n, n, |i, j| {
        q[i].sqrt() * 0.9 * k[(i, j)] / knorm * q[j].sqrt()
    });
    // W^T Q W <= rho^2 P: W = Q^{-1/2} X P^{1/2}-ish; simplest: scale a random W until it holds.
    let mut w = mat(&randn(r, &[n, n], 1.0).to_vec2::<f64>().unwrap());
    let cert = Certificate {
        model: Model::FiringRate,
        nonlinearity: Nonlinearity::Cone,
        time: Time::Discrete { rho },
    };
    for _ in 0..200 {
        if cert
            .evaluate(w.as_ref(), p.as_ref(), &q)
            .unwrap()
            .max_eigenvalue
            <= 0.0
        {
            break;
        }
        w = 0.7 * &w;
    }
    assert!(
        cert.evaluate(w.as_ref(), p.as_ref(), &q)
            .unwrap()
            .max_eigenvalue
            <= 0.0
    );
    (w, p, q)
}

fn holds(cert: Certificate, w: MatRef<'_, f64>, p: MatRef<'_, f64>, q: &[f64]) -> bool {
    on_or_inside(&cert.evaluate(w, p, q).unwrap())
}

/// The theorems these tests check (the parameterization, the inclusions) are statements of
/// exact arithmetic whose constructions sit on the boundary of the LMI: their f64 inputs
/// are proven (margin > 0) or on the boundary up to rounding (computed largest eigenvalue
/// within 1e-12 of the norm), never clearly outside. What `cdeq certify` reports is the
/// proven margin alone (`tests/definite.rs`).
fn on_or_inside(rep: &LmiReport) -> bool {
    rep.certified() || rep.relative() <= 1e-12
}

#[test]
fn inclusions_and_duality_hold_on_random_samples() {
    let mut r = rng(3);
    for case in 0..200 {
        let n = [2usize, 3, 5, 8][case % 4];
        let rho: f64 = r.random_range(0.3..0.95);
        let c = (1.0 - rho * rho) / 2.0;
        let (w, p, q) = disc_cone_sample(&mut r, n, rho);
        let (w, p) = (w.as_ref(), p.as_ref());
        let cert = |model, nonlinearity, time| Certificate {
            model,
            nonlinearity,
            time,
        };
        let (fr, hop) = (Model::FiringRate, Model::Hopfield);
        let (cone, mone) = (Nonlinearity::Cone, Nonlinearity::Mone);
        let (disc, cts) = (Time::Discrete { rho }, Time::Continuous { c });
        // Discrete CONE -> discrete MONE and continuous CONE -> continuous MONE (same P, Q).
        assert!(
            holds(cert(fr, mone, disc), w, p, &q),
            "case {case}: CONE => MONE (discrete)"
        );
        assert!(
            holds(cert(fr, cone, cts), w, p, &q),
            "case {case}: discrete => continuous (CONE)"
        );
        assert!(
            holds(cert(fr, mone, cts), w, p, &q),
            "case {case}: discrete => continuous (MONE)"
        );
        // Duality: W firing-rate with (P, Q) <=> W^T Hopfield with (P^-1, Q^-1) in continuous time.
        let pinv = p.partial_piv_lu().inverse();
        let qinv: Vec<f64> = q.iter().map(|v| 1.0 / v).collect();
        let wt = w.transpose();
        assert!(
            holds(cert(hop, mone, cts), wt, pinv.as_ref(), &qinv),
            "case {case}: duality (cts MONE)"
        );
        assert!(
            holds(cert(hop, cone, cts), wt, pinv.as_ref(), &qinv),
            "case {case}: duality (cts CONE)"
        );
        // Discrete MONE: P' = rho^-2 P^-1, Q' = Q^-1.
        let pd = &pinv * faer::Scale(1.0 / (rho * rho));
        assert!(
            holds(cert(hop, mone, disc), wt, pd.as_ref(), &qinv),
            "case {case}: duality (disc MONE)"
        );
        // Discrete CONE reduces to Schur diagonal stability: Q' = Q^-1, P' = rho^-2 Q^-1.
        let qd = Mat::from_fn(
            n,
            n,
            |i, j| if i == j { qinv[i] / (rho * rho) } else { 0.0 },
        );
        assert!(
            holds(cert(hop, cone, disc), wt, qd.as_ref(), &qinv),
            "case {case}: duality (disc CONE)"
        );
        // And back: the Hopfield MONE certificate of W^T with (P^-1, Q^-1), dualized again
        // (inverses of the computed inverses), gives the firing-rate one of W.
        let pback = pinv.partial_piv_lu().inverse();
        let qback: Vec<f64> = qinv.iter().map(|v| 1.0 / v).collect();
        assert!(
            holds(cert(fr, mone, cts), wt.transpose(), pback.as_ref(), &qback),
            "case {case}: duality back (cts MONE)"
        );
    }
}

#[test]
fn mismatched_sizes_are_errors() {
    let w = Mat::<f64>::zeros(3, 3);
    let p = Mat::<f64>::identity(2, 2);
    let err = Certificate::s_contraction(0.1)
        .evaluate(w.as_ref(), p.as_ref(), &[1.0; 3])
        .unwrap_err();
    assert!(err.to_string().contains("P"), "{err}");
    let err = Certificate::s_contraction(0.1)
        .evaluate(w.as_ref(), Mat::<f64>::identity(3, 3).as_ref(), &[1.0; 2])
        .unwrap_err();
    assert!(err.to_string().contains("Q"), "{err}");
}

#[test]
fn bounded_parameterization_keeps_w_bounded_for_any_free_variables() {
    // The reference's R = V^T V + eps I lets ||W|| grow like ||V||^4: in its MNIST training
    // W(u) reached norms of 1e3 and more and the solver stopped converging. With r_max the
    // bound ||W||_2 <= 2 q_max (r_max + eps) + q_max^2 (r_max + eps)^2 holds for any V.
    let (rmax, bound) = (8.0, 2.0f64);
    let qmax = bound.exp();
    let limit = 2.0 * qmax * (rmax + 1e-3) + qmax * qmax * (rmax + 1e-3f64).powi(2);
    let mut r = rng(5);
    for scale in [1e-2, 1.0, 1e2, 1e4] {
        let free = free_vars(&mut r, 4, 8, scale);
        let cfg = ParamConfig {
            time: contractive_deq::parameterization::TimeDomain::Continuous,
            rho: 0.9,
            s_form: contractive_deq::parameterization::SForm::Cayley,
            p_form: contractive_deq::parameterization::PForm::Square,
            c: 0.01,
            eps: 1e-3,
            diagonal: DiagonalMap::Exp { bound },
            r_max: rmax,
            ..Default::default()
        };
        let syn = synaptic_matrix(&free, &cfg).unwrap();
        for i in 0..4 {
            let w = syn.w.get(i).unwrap().to_vec2::<f64>().unwrap();
            let wm = mat(&w);
            let norm = wm.singular_values().unwrap()[0];
            assert!(
                norm <= limit * (1.0 + 1e-9),
                "scale {scale}: ||W|| = {norm} > {limit}"
            );
            assert!(on_or_inside(&certify_sample(&syn, i, 0.01).unwrap()));
        }
        // Without the bound the same V give an unbounded W.
        let unb = synaptic_matrix(
            &free,
            &ParamConfig {
                r_max: f64::INFINITY,
                ..cfg
            },
        )
        .unwrap();
        let w = mat(&unb.w.get(0).unwrap().to_vec2::<f64>().unwrap());
        if scale >= 1e2 {
            assert!(
                w.singular_values().unwrap()[0] > limit,
                "the unbounded map should exceed the bound at scale {scale}"
            );
        }
    }
}
