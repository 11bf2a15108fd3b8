//! The paper's exact form of the continuous-time parameterization (remark "Unconstrained
//! Optimization Formulation"): S = X (I + X^T X)^{-1/2}, P = Y^T Y + eps I, q = e^d without
//! bounds, alone and mixed with the Cayley / square forms: every W certified, gradients
//! (f64) against finite differences, and the matrix function's own gradient.

mod common;

use candle_core::{Device, Tensor, Var};
use common::{check_gradient, free_vars, randn, rng};
use contractive_deq::certificates::certify_sample;
use contractive_deq::linalg::{sym_fn, MatrixFunction};
use contractive_deq::parameterization::{
    synaptic_matrix, synaptic_matrix_with_ops, FreeVariables, PForm, ParamConfig, SForm,
};
use contractive_deq::DiagonalMap;

fn forms() -> Vec<ParamConfig> {
    let mut v = Vec::new();
    for s_form in [SForm::Cayley, SForm::Normalized] {
        for p_form in [PForm::Square, PForm::Gram] {
            if s_form == SForm::Cayley && p_form == PForm::Square {
                continue;
            }
            v.push(ParamConfig {
                c: 0.05,
                s_form,
                p_form,
                diagonal: DiagonalMap::Exp {
                    bound: f64::INFINITY,
                },
                ..Default::default()
            });
        }
    }
    v
}

#[test]
fn every_form_certifies_random_cases() {
    let mut count = 0;
    for cfg in forms() {
        for (seed, &scale) in [0.1, 1.0, 3.0].iter().enumerate() {
            for &n in &[2usize, 8, 32] {
                let free = free_vars(&mut rng(seed as u64 * 31 + n as u64), 12, n, scale);
                // The dispatcher takes the tensor-op path for these forms.
                let syn = synaptic_matrix(&free, &cfg).unwrap();
                for i in 0..12 {
                    let rep = certify_sample(&syn, i, cfg.c).unwrap();
                    assert!(
                        rep.certified(),
                        "{:?} {:?} n {n} scale {scale}: {}",
                        cfg.s_form,
                        cfg.p_form,
                        rep.relative()
                    );
                    count += 1;
                }
                // Sharp: a much larger rate fails somewhere.
                assert!((0..12).any(|i| !certify_sample(&syn, i, 0.99).unwrap().certified()));
            }
        }
    }
    assert!(count >= 300, "{count}");
}

#[test]
fn the_normalized_s_is_a_strict_contraction_and_the_gram_r_squares_to_p() {
    let free = free_vars(&mut rng(3), 4, 6, 2.0);
    let eye = Tensor::eye(6, candle_core::DType::F64, &Device::Cpu)
        .unwrap()
        .unsqueeze(0)
        .unwrap()
        .broadcast_as((4, 6, 6))
        .unwrap();
    let xtx = free.z.transpose(1, 2).unwrap().matmul(&free.z).unwrap();
    let s = free
        .z
        .matmul(&sym_fn(&(&eye + &xtx).unwrap(), MatrixFunction::InvSqrt).unwrap())
        .unwrap();
    // S^T S = X^T X (I + X^T X)^-1 < I.
    let sts = s.transpose(1, 2).unwrap().matmul(&s).unwrap();
    let want =
        contractive_deq::linalg::batched_solve(&(&eye + &xtx).unwrap(), &xtx.contiguous().unwrap())
            .unwrap();
    let d = (&sts - &want)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert!(d < 1e-10, "{d}");
    let p = (&xtx + (&eye * 1e-3).unwrap()).unwrap();
    let r = sym_fn(&p, MatrixFunction::Sqrt).unwrap();
    let d = (r.matmul(&r).unwrap() - &p)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert!(d < 1e-9, "{d}");
    // Not positive definite: an error, not a NaN.
    let neg = (&eye * -1.0).unwrap();
    assert!(sym_fn(&neg, MatrixFunction::Sqrt).is_err());
}

#[test]
fn every_form_and_the_matrix_function_match_finite_differences() {
    let (b, n) = (2, 5);
    for cfg in forms() {
        let f = free_vars(&mut rng(5), b, n, 0.7);
        let vars: Vec<Var> = [f.d, f.z, f.y, f.v]
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let wts = randn(&mut rng(6), &[b, n, n], 1.0);
        let loss_t = |t: &[Tensor]| {
            let syn = synaptic_matrix_with_ops(
                &FreeVariables {
                    d: t[0].clone(),
                    z: t[1].clone(),
                    y: t[2].clone(),
                    v: t[3].clone(),
                },
                &cfg,
            )
            .unwrap();
            ((&syn.w * &wts).unwrap().sum_all().unwrap()
                + (&syn.r * &wts).unwrap().sum_all().unwrap())
            .unwrap()
        };
        let e = check_gradient(&vars, loss_t, 10, 17);
        assert!(
            e < 1e-5,
            "{:?} {:?}: relative error {e}",
            cfg.s_form,
            cfg.p_form
        );
    }
}
