//! A certified tolerance below what the layer's precision can deliver is refused when the
//! layer is built (`solver::tolerance_floor`: u / (1 - rho)), for the image layer's forward,
//! eval and adjoint solves and the graph layer's solve and adjoint; just above the floor,
//! and in f64, the same configs build.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use contractive_deq::implicit::GradientMode;
use contractive_deq::layers::graph::{GraphContractiveDeq, GraphDeqConfig};
use contractive_deq::parameterization::{ParamConfig, TimeDomain};
use contractive_deq::solver::{tolerance_floor, unit_roundoff};
use contractive_deq::{ContractiveDeq, DeqConfig, Error, Fallback, SolverConfig, SolverKind};

fn certified(tol: f64) -> SolverConfig {
    SolverConfig {
        method: SolverKind::Certified,
        tol,
        fallback: Fallback::None,
        ..Default::default()
    }
}

fn discrete(rho: f64) -> ParamConfig {
    ParamConfig {
        time: TimeDomain::Discrete,
        rho,
        ..Default::default()
    }
}

fn image(cfg: DeqConfig, dtype: DType) -> contractive_deq::Result<ContractiveDeq> {
    let vm = VarMap::new();
    ContractiveDeq::new(4, cfg, VarBuilder::from_varmap(&vm, dtype, &Device::Cpu))
}

fn graph(cfg: GraphDeqConfig, dtype: DType) -> contractive_deq::Result<GraphContractiveDeq> {
    let vm = VarMap::new();
    GraphContractiveDeq::new(cfg, VarBuilder::from_varmap(&vm, dtype, &Device::Cpu))
}

/// The field a config error names.
fn field<T>(r: contractive_deq::Result<T>) -> &'static str {
    match r {
        Err(Error::Config { field, .. }) => field,
        Err(e) => panic!("expected a config error, got {e}"),
        Ok(_) => panic!("expected a config error, the layer was built"),
    }
}

#[test]
fn the_floor_is_the_unit_roundoff_over_one_minus_the_factor() {
    assert_eq!(unit_roundoff(DType::F32), Some(2f64.powi(-24)));
    assert_eq!(unit_roundoff(DType::F64), Some(2f64.powi(-53)));
    assert_eq!(unit_roundoff(DType::U32), None);
    let f = tolerance_floor(DType::F32, 0.9);
    assert!((f - 2f64.powi(-24) / 0.1).abs() < 1e-20, "{f}");
    assert_eq!(tolerance_floor(DType::F32, 1.0), f64::INFINITY);
    assert_eq!(tolerance_floor(DType::U8, 0.5), f64::INFINITY);
}

#[test]
fn an_image_layer_refuses_a_certified_tolerance_below_the_floor() {
    let floor = tolerance_floor(DType::F32, 0.9);
    let base = DeqConfig {
        n: 3,
        hidden: vec![],
        param: discrete(0.9),
        solver: certified(2.0 * floor),
        ..Default::default()
    };
    image(base.clone(), DType::F32).expect("just above the floor builds");

    let below = DeqConfig {
        solver: certified(0.5 * floor),
        ..base.clone()
    };
    assert_eq!(field(image(below.clone(), DType::F32)), "solver.tol");
    // In f64 the floor is 2^29 times lower.
    image(below, DType::F64).expect("f64 delivers it");

    let eval = DeqConfig {
        eval_solver: Some(certified(0.5 * floor)),
        ..base.clone()
    };
    assert_eq!(field(image(eval, DType::F32)), "eval_solver.tol");

    let adjoint = DeqConfig {
        gradient: GradientMode::ImplicitCertified,
        adjoint: certified(0.5 * floor),
        ..base.clone()
    };
    assert_eq!(field(image(adjoint, DType::F32)), "adjoint.tol");

    // A tolerance that no certified solve uses is not judged: a plain forward iteration, and
    // the continuous-time parameterization, whose factor is known only per sample.
    let plain = DeqConfig {
        solver: SolverConfig {
            method: SolverKind::ForwardIteration,
            tol: 1e-9,
            fallback: Fallback::None,
            ..Default::default()
        },
        ..base.clone()
    };
    image(plain, DType::F32).expect("not a certified solve");
    let continuous = DeqConfig {
        param: ParamConfig::default(),
        solver: certified(1e-9),
        ..base
    };
    image(continuous, DType::F32).expect("continuous time is judged per sample");
}

#[test]
fn a_graph_layer_refuses_a_tolerance_below_the_floor() {
    let floor = tolerance_floor(DType::F32, 0.99);
    let base = GraphDeqConfig {
        m: 4,
        param: discrete(0.99),
        ..Default::default()
    };
    let mut ok = base.clone();
    ok.solver.tol = 2.0 * floor;
    ok.adjoint.tol = 2.0 * floor;
    graph(ok.clone(), DType::F32).expect("just above the floor builds");

    let mut solve = ok.clone();
    solve.solver.tol = 0.5 * floor;
    assert_eq!(field(graph(solve.clone(), DType::F32)), "solver.tol");
    graph(solve, DType::F64).expect("f64 delivers it");

    let mut adjoint = ok;
    adjoint.adjoint.tol = 0.5 * floor;
    assert_eq!(field(graph(adjoint, DType::F32)), "adjoint.tol");
}
