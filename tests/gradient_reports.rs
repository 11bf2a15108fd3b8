//! No silent gradient (issue 29, item 4): the adjoint's statistics reach the caller after
//! the backward pass, the certified adjoint is refused where its certificate does not make
//! it converge, and the samples that kept a weaker certificate are counted.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use contractive_deq::implicit::GradientMode;
use contractive_deq::parameterization::{ParamConfig, TimeDomain};
use contractive_deq::solver::{
    CertificateSource, Contraction, SampleStatus, SolverConfig, SolverKind,
};
use contractive_deq::{ContractiveDeq, DeqConfig, Fallback};

fn certified(tol: f64, max_iter: usize) -> SolverConfig {
    SolverConfig {
        method: SolverKind::Certified,
        tol,
        max_iter,
        fallback: Fallback::None,
        ..Default::default()
    }
}

fn discrete_layer(adjoint: SolverConfig) -> (VarMap, ContractiveDeq) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let cfg = DeqConfig {
        n: 6,
        hidden: vec![8],
        param: ParamConfig {
            time: TimeDomain::Discrete,
            rho: 0.9,
            margin: 1e-3,
            p_floor: 1e-3,
            ..Default::default()
        },
        solver: certified(1e-4, 300),
        gradient: GradientMode::ImplicitCertified,
        adjoint,
        init_scale: 0.3,
        ..Default::default()
    };
    let deq = ContractiveDeq::new(5, cfg, vb).unwrap();
    (vm, deq)
}

#[test]
fn the_adjoint_report_is_filled_by_the_backward_pass() {
    let u = Tensor::randn(0f32, 1.0, (16, 5), &Device::Cpu).unwrap();
    let (_vm, deq) = discrete_layer(certified(1e-5, 300));
    let out = deq.forward_t(&u, true).unwrap();
    assert!(
        out.adjoint.stats().is_none(),
        "nothing before the backward pass"
    );
    out.x.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let st = out.adjoint.stats().expect("filled by the backward pass");
    assert_eq!(st.len(), 16);
    assert!(
        st.status.iter().all(|s| *s == SampleStatus::Converged),
        "{st:?}"
    );
    assert!(st.error_bound.iter().all(|e| *e <= 1e-5), "{st:?}");
    // Each sample is solved directly and its bound proven there: no iteration, whatever the
    // budget (the iteration that follows a bound missed by the direct solve is tested in
    // `implicit::tests`); a sample whose gradient is exactly 0 (relu left x = 0, and the loss
    // is sum x^2) has the exact solution u = 0, with bound 0.
    let (_vm, deq) = discrete_layer(certified(1e-5, 2));
    let out = deq.forward_t(&u, true).unwrap();
    out.x.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let st = out.adjoint.stats().unwrap();
    let x: Vec<Vec<f32>> = out.x.to_vec2().unwrap();
    for (s, row) in x.iter().enumerate() {
        assert_eq!(st.status[s], SampleStatus::Converged, "{st:?}");
        assert_eq!((st.steps[s], st.fell_back[s]), (0, false), "{st:?}");
        assert!(st.error_bound[s] <= 1e-5, "{st:?}");
        if row.iter().all(|v| *v == 0.0) {
            assert_eq!(st.error_bound[s], 0.0, "{st:?}");
        }
    }
}

#[test]
fn the_certified_adjoint_is_refused_on_the_continuous_time_certificate() {
    let cfg = DeqConfig {
        gradient: GradientMode::ImplicitCertified,
        ..Default::default()
    };
    let e = cfg.validate().unwrap_err().to_string();
    assert!(
        e.contains("implicit_certified") && e.contains("discrete"),
        "{e}"
    );
    // With a searched certificate it is accepted.
    let searched = DeqConfig {
        gradient: GradientMode::ImplicitCertified,
        solver: SolverConfig {
            certificate: CertificateSource::Search,
            ..certified(1e-4, 300)
        },
        ..Default::default()
    };
    assert!(searched.validate().is_ok());
}

#[test]
fn samples_that_kept_the_weaker_certificate_are_counted() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let cfg = DeqConfig {
        n: 4,
        hidden: vec![6],
        param: ParamConfig {
            c: 0.05,
            ..Default::default()
        },
        solver: SolverConfig {
            certificate: CertificateSource::Search,
            ..certified(1e-4, 20_000)
        },
        init_scale: 0.5,
        ..Default::default()
    };
    let deq = ContractiveDeq::new(3, cfg.clone(), vb).unwrap();
    let u = Tensor::randn(0f64, 1.0, (6, 3), &Device::Cpu).unwrap();
    let out = deq.forward_t(&u, false).unwrap();
    // The same count as the search itself reports for these W(u).
    let (syn, _) = deq.synaptic(&u).unwrap();
    let own = contractive_deq::layers::deq::contraction(&syn, &cfg.param).unwrap();
    let (_, kept) = Contraction::searched(&syn, &own, &Default::default()).unwrap();
    assert_eq!(out.weaker_certificates, kept);
    assert!(kept <= 6);
}
