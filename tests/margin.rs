//! Parameterizations with a margin by design (issue 29, item 2): the LMI holds with the
//! stated room, P's conditioning has its floor, and certificates that fail when W is rounded
//! to f32 at margin 0 hold with the margin.

mod common;

use candle_core::{DType, Tensor};
use common::{free_vars, randn, rng};
use contractive_deq::certificates::{
    certify_sample, parameterization_inputs, Certificate, Model, Nonlinearity, Time,
};
use contractive_deq::parameterization::{
    certificate_matrices, discrete_synaptic, synaptic_matrix, DiscreteFreeVariables, ParamConfig,
    Synaptic, TimeDomain,
};
use faer::{Mat, Side};

fn discrete(rho: f64, margin: f64, p_floor: f64) -> ParamConfig {
    ParamConfig {
        time: TimeDomain::Discrete,
        rho,
        margin,
        p_floor,
        ..Default::default()
    }
}

fn free(seed: u64, b: usize, n: usize, scale: f64) -> DiscreteFreeVariables {
    let mut r = rng(seed);
    DiscreteFreeVariables {
        d: randn(&mut r, &[b, n], 1.0),
        k: randn(&mut r, &[b, n, n], scale),
        l: randn(&mut r, &[b, n, n], scale),
    }
}

fn largest_eigenvalue(m: &Mat<f64>) -> f64 {
    m.self_adjoint_eigenvalues(Side::Lower)
        .unwrap()
        .into_iter()
        .fold(f64::NEG_INFINITY, f64::max)
}

fn spectral_norm(m: &Mat<f64>) -> f64 {
    m.self_adjoint_eigenvalues(Side::Lower)
        .unwrap()
        .into_iter()
        .fold(0.0, |a: f64, v| a.max(v.abs()))
}

/// The disc. MONE LMI at factor rho plus mu diag(P, P).
fn shifted_lmi(syn: &Synaptic, i: usize, rho: f64, mu: f64) -> (Mat<f64>, Mat<f64>) {
    let (w, p, q) = certificate_matrices(syn, i).unwrap();
    let n = q.len();
    let w = faer::MatRef::from_row_major_slice(&w, n, n).to_owned();
    let p = faer::MatRef::from_row_major_slice(&p, n, n).to_owned();
    let m = Certificate {
        model: Model::FiringRate,
        nonlinearity: Nonlinearity::Mone,
        time: Time::Discrete { rho },
    }
    .lmi(w.as_ref(), p.as_ref(), &q)
    .unwrap();
    let shifted = Mat::from_fn(2 * n, 2 * n, |r, c| {
        let extra = if r / n == c / n {
            mu * p[(r % n, c % n)]
        } else {
            0.0
        };
        m[(r, c)] + extra
    });
    (shifted, p)
}

#[test]
fn discrete_margin_leaves_the_stated_room_and_p_its_floor() {
    let (rho, margin, beta) = (0.9, 1e-2, 1e-2);
    let (b, n) = (32, 6);
    let syn = discrete_synaptic(&free(7, b, n, 1.0), &discrete(rho, margin, beta)).unwrap();
    let mu = margin / (1.0 - margin);
    for i in 0..b {
        let (m, p) = shifted_lmi(&syn, i, rho, mu);
        // The claim of the module docs: LMI(rho) + m / (1 - m) diag(P, P) <= 0 (f64, at the
        // rounding of an eigensolver).
        let top = largest_eigenvalue(&m);
        assert!(top <= 1e-12 * spectral_norm(&m), "sample {i}: {top}");
        // P >= 2 (1 - m) beta Q.
        let (_, _, q) = certificate_matrices(&syn, i).unwrap();
        let floor = Mat::from_fn(n, n, |r, c| {
            p[(r, c)]
                - if r == c {
                    2.0 * (1.0 - margin) * beta * q[r]
                } else {
                    0.0
                }
        });
        let low = floor
            .self_adjoint_eigenvalues(Side::Lower)
            .unwrap()
            .into_iter()
            .fold(f64::INFINITY, f64::min);
        assert!(
            low >= -1e-12 * spectral_norm(&p),
            "sample {i}: P below its floor by {low}"
        );
    }
}

#[test]
fn without_margin_the_room_is_not_there() {
    // Near the hypernetworks' initialization (K, L small: Omega's singular values near 1)
    // the margin-0 construction is on the boundary: the same shift breaks it.
    let (rho, n) = (0.9, 6);
    let syn = discrete_synaptic(&free(7, 8, n, 0.01), &discrete(rho, 0.0, 0.0)).unwrap();
    for i in 0..8 {
        let (m, _) = shifted_lmi(&syn, i, rho, 1e-2 / (1.0 - 1e-2));
        assert!(largest_eigenvalue(&m) > 0.0, "sample {i}");
    }
    let syn = discrete_synaptic(&free(7, 8, n, 0.01), &discrete(rho, 1e-2, 0.0)).unwrap();
    for i in 0..8 {
        let (m, _) = shifted_lmi(&syn, i, rho, 1e-2 / (1.0 - 1e-2));
        assert!(
            largest_eigenvalue(&m) <= 1e-12 * spectral_norm(&m),
            "sample {i}"
        );
    }
}

#[test]
fn discrete_margin_survives_rounding_w_to_f32() {
    // At margin 0 and near the initialization the construction is on the boundary of the
    // certified set: rounding W to f32 leaves it for some samples (a fresh model's 18 of 1,024). With margin 1e-3 every sample is proven.
    let (rho, b, n) = (0.8, 256, 8);
    let count_failures = |margin: f64, beta: f64| -> usize {
        let syn64 = discrete_synaptic(&free(11, b, n, 0.01), &discrete(rho, margin, beta)).unwrap();
        let syn = Synaptic {
            w: syn64.w.to_dtype(DType::F32).unwrap(),
            r: syn64.r.to_dtype(DType::F32).unwrap(),
            q: syn64.q.to_dtype(DType::F32).unwrap(),
        };
        let cert = Certificate {
            model: Model::FiringRate,
            nonlinearity: Nonlinearity::Mone,
            time: Time::Discrete { rho },
        };
        (0..b)
            .filter(|&i| {
                let (w, p, q) = parameterization_inputs(&syn, i).unwrap();
                !cert.evaluate_enclosed(&w, &p, &q).unwrap().certified()
            })
            .count()
    };
    let at_zero = count_failures(0.0, 0.0);
    assert!(
        at_zero > 0,
        "margin 0: every f32 W proven (the case no longer shows the need)"
    );
    assert_eq!(
        count_failures(1e-3, 1e-3),
        0,
        "margin 1e-3: {at_zero} failed at margin 0"
    );
}

#[test]
fn continuous_margin_is_a_rate_margin() {
    // Built at c + m, certified at c with room: the rate the rule proves is above c.
    let (c, margin) = (0.05, 0.02);
    let cfg = ParamConfig {
        c,
        margin,
        ..Default::default()
    };
    let mut r = rng(3);
    let syn = synaptic_matrix(&free_vars(&mut r, 16, 5, 1.0), &cfg).unwrap();
    for i in 0..16 {
        assert!(certify_sample(&syn, i, c).unwrap().certified());
        assert!(certify_sample(&syn, i, c + 0.9 * margin)
            .unwrap()
            .certified());
        let (w, p, q) = parameterization_inputs(&syn, i).unwrap();
        let best = contractive_deq::certificates::best_rate(&w, &p, &q)
            .unwrap()
            .unwrap();
        assert!(best >= c + 0.9 * margin, "sample {i}: proven rate {best}");
    }
}

#[test]
fn margin_and_floor_are_validated() {
    let bad = [
        discrete(0.5, 0.2, 0.0), // above rho^2 / (1 + rho^2) = 0.2
        discrete(0.5, -1e-3, 0.0),
        discrete(0.5, f64::NAN, 0.0),
        discrete(0.5, 0.0, 1.0),
        ParamConfig {
            p_floor: 0.1,
            ..Default::default()
        },
        ParamConfig {
            c: 0.5,
            margin: 0.5,
            ..Default::default()
        },
    ];
    for cfg in bad {
        let e = cfg.validate().unwrap_err().to_string();
        assert!(
            e.contains("margin") || e.contains("p_floor"),
            "{cfg:?}: {e}"
        );
    }
    assert!(discrete(0.5, 0.19, 0.5).validate().is_ok());
    // The default leaves the paper's construction as it is.
    let d = ParamConfig::default();
    assert_eq!((d.margin, d.p_floor), (0.0, 0.0));
    let _ = Tensor::zeros(1, DType::F32, &candle_core::Device::Cpu);
}
