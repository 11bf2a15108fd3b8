//! The recipe of docs/design.md "Adding a parameterization", written outside the crate: a
//! new `Parameterization` (W = rho tanh(diag(w)), P = Q = I) is usable through the trait
//! alone: its W is proven by the certificate its guarantee names, and the certified solver
//! iterates it with the contraction the guarantee gives. A guarantee it does not have is
//! refused by that certificate (the case that must fail).

use candle_core::{Device, Tensor};
use contractive_deq::backend::Backend;
use contractive_deq::certificates::parameterization_inputs;
use contractive_deq::parameterization::{Guarantee, ParamConfig, Parameterization, Synaptic};
use contractive_deq::solver::{solve, Equilibrium, SampleStatus, SolverConfig, SolverKind};
use contractive_deq::{Activation, Fallback, Result};
use rand::{Rng, SeedableRng};

#[derive(Debug, Clone, Copy)]
struct ScaledDiagonal(ParamConfig);

impl Parameterization for ScaledDiagonal {
    fn config(&self) -> &ParamConfig {
        &self.0
    }
    fn matrix_names(&self) -> &'static [&'static str] {
        &["w"]
    }
    fn has_diagonal(&self) -> bool {
        false
    }
    fn synaptic(&self, _d: Option<&Tensor>, mats: &[Tensor], _b: Backend) -> Result<Synaptic> {
        let (bs, n, _) = mats[0].dims3()?;
        let eye = contractive_deq::linalg::batched_eye(bs, n, mats[0].dtype(), mats[0].device())?;
        let w = (mats[0].tanh()? * self.0.rho)?.mul(&eye)?;
        let q = Tensor::ones((bs, n), mats[0].dtype(), mats[0].device())?;
        Ok(Synaptic { w, r: eye, q })
    }
    fn guarantee(&self) -> Guarantee {
        Guarantee::Factor(self.0.rho)
    }
}

#[test]
fn a_parameterization_written_outside_the_crate_certifies_and_solves() {
    let dev = Device::Cpu;
    let p = ScaledDiagonal(ParamConfig::discrete(0.8));
    let (bs, n) = (6, 5);
    // Seeded values in (-4, 4): tanh well inside (-1, 1), so W stays strictly inside rho.
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let values: Vec<f64> = (0..bs * n * n)
        .map(|_| rng.random_range(-4.0..4.0))
        .collect();
    let w = Tensor::from_vec(values, (bs, n, n), &dev).unwrap();
    let syn = p.synaptic(None, &[w], Backend::Auto).unwrap();
    let cert = p.guarantee().certificate().expect("fr_disc_mone");
    for i in 0..bs {
        let (we, pe, qe) = parameterization_inputs(&syn, i).unwrap();
        let rep = cert.evaluate_enclosed(&we, &pe, &qe).unwrap();
        assert!(rep.certified(), "sample {i}: {rep:?}");
    }
    // A sharper factor than |tanh| allows is not proven (W's entries reach 0.8 |tanh|).
    let strict = Guarantee::Factor(0.5).certificate().unwrap();
    let unproven = (0..bs)
        .filter(|&i| {
            let (we, pe, qe) = parameterization_inputs(&syn, i).unwrap();
            !strict.evaluate_enclosed(&we, &pe, &qe).unwrap().certified()
        })
        .count();
    assert!(unproven > 0, "factor 0.5 proven for every sample");
    // The certified solver with the guarantee's contraction.
    let contraction = p.guarantee().contraction(&syn).unwrap();
    let b: Vec<f64> = (0..bs * n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let b = Tensor::from_vec(b, (bs, n), &dev).unwrap();
    let problem = Equilibrium::new(syn.w.clone(), b, Activation::Relu)
        .unwrap()
        .with_contraction(contraction)
        .unwrap();
    let cfg = SolverConfig {
        method: SolverKind::Certified,
        tol: 1e-10,
        max_iter: 500,
        fallback: Fallback::None,
        ..Default::default()
    };
    let (_, stats) = solve(&problem, &cfg, None).unwrap();
    assert!(
        stats.status.iter().all(|s| *s == SampleStatus::Converged),
        "{stats:?}"
    );
}

#[test]
fn each_parameterization_validates_its_own_settings() {
    use contractive_deq::parameterization::{SForm, TimeDomain};
    use contractive_deq::Error;
    let field_of = |cfg: ParamConfig| match cfg.validate() {
        Err(Error::Config { field, .. }) => Some(field),
        Err(e) => panic!("{e}"),
        Ok(()) => None,
    };
    let cts = ParamConfig {
        c: 0.5,
        ..Default::default()
    };
    let disc = ParamConfig::discrete(0.9);
    let free = ParamConfig {
        time: TimeDomain::Unconstrained,
        ..Default::default()
    };
    // Continuous time: c + margin below 1; no p_floor.
    assert_eq!(field_of(ParamConfig { margin: 0.4, ..cts }), None);
    assert_eq!(field_of(ParamConfig { margin: 0.6, ..cts }), Some("margin"));
    assert_eq!(
        field_of(ParamConfig {
            p_floor: 0.1,
            ..cts
        }),
        Some("p_floor")
    );
    // Discrete time: margin below rho^2 / (1 + rho^2) = 0.4475 at 0.9; p_floor taken;
    // the continuous forms refused.
    assert_eq!(
        field_of(ParamConfig {
            margin: 0.44,
            ..disc
        }),
        None
    );
    assert_eq!(
        field_of(ParamConfig {
            margin: 0.45,
            ..disc
        }),
        Some("margin")
    );
    assert_eq!(
        field_of(ParamConfig {
            p_floor: 0.1,
            ..disc
        }),
        None
    );
    let normalized = ParamConfig {
        s_form: SForm::Normalized,
        ..disc
    };
    assert_eq!(field_of(normalized), Some("s_form"));
    // Unconstrained: no certificate, so no margin to fit; no p_floor.
    assert_eq!(
        field_of(ParamConfig {
            margin: 0.9,
            ..free
        }),
        None
    );
    assert_eq!(
        field_of(ParamConfig {
            p_floor: 0.1,
            ..free
        }),
        Some("p_floor")
    );
}
