//! The claim the graph layer will rely on (issue: Graph FRNN), checked numerically before
//! any code depends on it: if W satisfies the discrete-time firing-rate MONE LMI with factor
//! rho, P and diagonal Q, then the graph map vec(X) -> relu((A^T (x) W) vec(X) + b) satisfies
//! the same LMI with I (x) P, I (x) Q for every symmetric A with spectrum in [-1, 1] (so the
//! usual GCN normalization D^-1/2 (A + I) D^-1/2 needs no shift). Why: the eigenvectors of A
//! block-diagonalize the Kronecker LMI into one LMI per eigenvalue lambda, affine in lambda,
//! holding at lambda = 1 (W's own) and at lambda = -1 (its congruence by diag(I, -I)).
//! The case that must fail: a spectrum reaching past 1.
//!
//! The same holds for any A, symmetric or not, with ||A||_2 <= 1 (directed graphs): the
//! quadratic form of the lifted LMI is bounded by rho^2 u^T ((A A^T - I) (x) P) u <= 0 (proof
//! in `src/graph/mod.rs`). Checked on directed GCN-normalized graphs and on random signed
//! matrices scaled to norm 1, with the case that must fail: a norm past 1.

mod common;

use common::{randn, rng};
use contractive_deq::certificates::{Certificate, Model, Nonlinearity, Time};
use contractive_deq::parameterization::{
    certificate_matrices, discrete_synaptic, DiscreteFreeVariables, ParamConfig, TimeDomain,
};
use faer::MatRef;
use rand::Rng;

/// A random symmetric graph on k nodes (self loops added), normalized D^-1/2 (A + I) D^-1/2.
fn gcn_adjacency(seed: u64, k: usize, density: f64) -> Vec<f64> {
    let mut r = rng(seed);
    let mut a = vec![0.0; k * k];
    for i in 0..k {
        a[i * k + i] = 1.0;
        for j in i + 1..k {
            if r.random::<f64>() < density {
                a[i * k + j] = 1.0;
                a[j * k + i] = 1.0;
            }
        }
    }
    let deg: Vec<f64> = (0..k).map(|i| a[i * k..(i + 1) * k].iter().sum()).collect();
    for i in 0..k {
        for j in 0..k {
            a[i * k + j] /= (deg[i] * deg[j]).sqrt();
        }
    }
    a
}

/// (A^T (x) W, I (x) P, I (x) q) for A [k x k], W, P [n x n] row-major.
fn kronecker(
    a: &[f64],
    k: usize,
    w: &[f64],
    p: &[f64],
    q: &[f64],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let n = q.len();
    let m = k * n;
    let (mut wk, mut pk) = (vec![0.0; m * m], vec![0.0; m * m]);
    for bi in 0..k {
        for bj in 0..k {
            let at = a[bj * k + bi]; // (A^T)[bi][bj]
            for i in 0..n {
                for j in 0..n {
                    let (r, c) = (bi * n + i, bj * n + j);
                    wk[r * m + c] = at * w[i * n + j];
                    if bi == bj {
                        pk[r * m + c] = p[i * n + j];
                    }
                }
            }
        }
    }
    (wk, pk, q.repeat(k))
}

fn holds(rho: f64, w: &[f64], p: &[f64], q: &[f64]) -> bool {
    let m = q.len();
    Certificate {
        model: Model::FiringRate,
        nonlinearity: Nonlinearity::Mone,
        time: Time::Discrete { rho },
    }
    .evaluate(
        MatRef::from_row_major_slice(w, m, m),
        MatRef::from_row_major_slice(p, m, m),
        q,
    )
    .unwrap()
    .certified()
}

/// b random W of size n from the discrete-time parameterization (factor rho), with their
/// certificates.
fn discrete_certified(
    r: &mut rand_chacha::ChaCha8Rng,
    b: usize,
    n: usize,
    rho: f64,
) -> contractive_deq::parameterization::Synaptic {
    let free = DiscreteFreeVariables {
        d: randn(r, &[b, n], 1.0),
        k: randn(r, &[b, n, n], 2.0),
        l: randn(r, &[b, n, n], 2.0),
    };
    let cfg = ParamConfig {
        time: TimeDomain::Discrete,
        rho,
        ..Default::default()
    };
    discrete_synaptic(&free, &cfg).unwrap()
}

/// The lifted certificate fails for some multiple s > 1 of A (scaling A by s scales the
/// blocks of the lifted map by s): the check is not vacuous past norm 1.
fn breaks_when_scaled(rho: f64, a: &[f64], k: usize, w: &[f64], p: &[f64], q: &[f64]) -> bool {
    [1.3, 2.0, 4.0, 8.0, 16.0].iter().any(|&sc| {
        let past: Vec<f64> = a.iter().map(|v| sc * v).collect();
        let (wk, pk, qk) = kronecker(&past, k, w, p, q);
        !holds(rho, &wk, &pk, &qk)
    })
}

#[test]
fn the_graph_map_keeps_the_discrete_certificate_for_a_spectrum_in_minus_one_one() {
    let (b, n, k, rho) = (12, 4, 6, 0.9);
    let syn = discrete_certified(&mut rng(3), b, n, rho);
    let (mut failed_past_one, mut checked) = (0, 0);
    for i in 0..b {
        let (w, p, q) = certificate_matrices(&syn, i).unwrap();
        assert!(holds(rho, &w, &p, &q), "sample {i}: W itself");
        for (g, density) in [(0u64, 0.2), (1, 0.5), (2, 0.9)] {
            let gcn = gcn_adjacency(100 * i as u64 + g, k, density);
            // Spectrum in (-1, 1]: the GCN normalization as is, and shifted into [0, 1].
            let shifted: Vec<f64> = (0..k * k)
                .map(|t| (gcn[t] + if t / k == t % k { 1.0 } else { 0.0 }) / 2.0)
                .collect();
            let negated: Vec<f64> = gcn.iter().map(|v| -v).collect();
            for a in [&gcn, &shifted, &negated] {
                let (wk, pk, qk) = kronecker(a, k, &w, &p, &q);
                assert!(holds(rho, &wk, &pk, &qk), "sample {i}, graph {g}");
                checked += 1;
            }
            // Past 1 the check is not vacuous: scaling the graph by s makes the eigenvalue-1
            // block s W, and some s > 1 breaks the certificate of every sample.
            if breaks_when_scaled(rho, &gcn, k, &w, &p, &q) {
                failed_past_one += 1;
            }
        }
    }
    assert_eq!(checked, b * 9);
    assert_eq!(
        failed_past_one,
        b * 3,
        "a spectrum past 1 left some certificate intact"
    );
}

fn holds_cts(c: f64, w: &[f64], p: &[f64], q: &[f64]) -> bool {
    let m = q.len();
    Certificate::s_contraction(c)
        .evaluate(
            MatRef::from_row_major_slice(w, m, m),
            MatRef::from_row_major_slice(p, m, m),
            q,
        )
        .unwrap()
        .certified()
}

/// Theorem "Contraction of Graph FRNN" on the Kronecker form: the graph parameterization's
/// W keeps fr_cts_mone lifted to (I (x) P, I (x) Q) for the paper's shifted normalization
/// (the library's adjacency, spectrum in [0, 1]); the ordinary continuous-time
/// parameterization, whose P need not satisfy P <= 4 (1 - c) Q, loses it on graphs with
/// the eigenvalue 0, as does the graph one on the GCN normalization's negative spectrum.
#[test]
fn the_graph_parameterization_keeps_the_continuous_certificate_on_shifted_graphs() {
    use contractive_deq::graph::{Adjacency, Normalization};
    use contractive_deq::parameterization::{
        graph_synaptic, synaptic_matrix_with_ops, FreeVariables, GraphFreeVariables,
    };
    let (b, n, c) = (10, 3, 0.2);
    let mut r = rng(11);
    let cfg = ParamConfig {
        c,
        ..Default::default()
    };
    let graph_w = graph_synaptic(
        &GraphFreeVariables {
            d: randn(&mut r, &[b, n], 1.0),
            z: randn(&mut r, &[b, n, n], 1.0),
            y: randn(&mut r, &[b, n, n], 1.0),
            k: randn(&mut r, &[b, n, n], 1.5),
        },
        &cfg,
    )
    .unwrap();
    let plain_w = synaptic_matrix_with_ops(
        &FreeVariables {
            d: randn(&mut r, &[b, n], 1.0),
            z: randn(&mut r, &[b, n, n], 1.0),
            y: randn(&mut r, &[b, n, n], 1.0),
            v: randn(&mut r, &[b, n, n], 1.5),
        },
        &cfg,
    )
    .unwrap();
    // Graphs with the eigenvalue 0 of the shifted normalization: a single edge, a 4-cycle,
    // and a random graph.
    let graphs: Vec<(usize, Vec<(u32, u32)>)> = vec![
        (2, vec![(0, 1)]),
        (4, vec![(0, 1), (1, 2), (2, 3), (3, 0)]),
        (5, vec![(0, 1), (0, 2), (1, 3), (2, 4), (3, 4), (1, 4)]),
    ];
    let (mut plain_failed, mut gcn_failed) = (0, 0);
    for i in 0..b {
        let (w, p, q) = certificate_matrices(&graph_w, i).unwrap();
        assert!(holds_cts(c, &w, &p, &q), "sample {i}: W itself");
        let (pw, pp, pq) = certificate_matrices(&plain_w, i).unwrap();
        assert!(
            holds_cts(c, &pw, &pp, &pq),
            "sample {i}: the plain W itself"
        );
        let mut plain_ok = true;
        for (k, edges) in &graphs {
            let shifted = Adjacency::from_edges(*k, edges, Normalization::Shifted)
                .unwrap()
                .to_dense();
            let (wk, pk, qk) = kronecker(&shifted, *k, &w, &p, &q);
            assert!(
                holds_cts(c, &wk, &pk, &qk),
                "sample {i}, graph of {k} nodes"
            );
            let (wk, pk, qk) = kronecker(&shifted, *k, &pw, &pp, &pq);
            plain_ok &= holds_cts(c, &wk, &pk, &qk);
        }
        if !plain_ok {
            plain_failed += 1;
        }
        // The GCN normalization of a bipartite graph (a single edge: eigenvalues 1 and 0;
        // the 4-cycle: 1, 1/3, 1/3, -1/3) reaches below 0, outside the theorem.
        let gcn = Adjacency::from_edges(4, &graphs[1].1, Normalization::Gcn)
            .unwrap()
            .to_dense();
        let (wk, pk, qk) = kronecker(&gcn, 4, &w, &p, &q);
        if !holds_cts(c, &wk, &pk, &qk) {
            gcn_failed += 1;
        }
    }
    assert!(
        plain_failed > 0,
        "no plain continuous-time W lost the lifted certificate"
    );
    // The theorem's spectrum condition is needed: outside it (the GCN normalization of a
    // bipartite graph reaches -1/3) the graph parameterization's W loses the lifted
    // certificate (measured: all 10 samples).
    assert!(
        gcn_failed > 0,
        "every graph W kept the lifted certificate on the GCN 4-cycle, outside the theorem"
    );
    eprintln!("lifted fr_cts_mone: plain W failed on {plain_failed}/{b}, graph W on the GCN 4-cycle {gcn_failed}/{b}");
}

/// A random directed graph on k nodes, normalized (D_in + I)^-1/2 (A + I) (D_out + I)^-1/2
/// (row i: the messages node i receives), as `Adjacency::from_directed_edges` builds it;
/// returned with its edges.
fn directed_gcn_adjacency(seed: u64, k: usize, density: f64) -> (Vec<f64>, Vec<(u32, u32)>) {
    let mut r = rng(seed);
    let mut a = vec![0.0; k * k];
    let mut edges = Vec::new();
    for i in 0..k {
        a[i * k + i] = 1.0;
        for j in 0..k {
            if i != j && r.random::<f64>() < density {
                a[j * k + i] = 1.0; // i sends to j
                edges.push((i as u32, j as u32));
            }
        }
    }
    let rows: Vec<f64> = (0..k).map(|i| a[i * k..(i + 1) * k].iter().sum()).collect();
    let cols: Vec<f64> = (0..k).map(|j| (0..k).map(|i| a[i * k + j]).sum()).collect();
    for i in 0..k {
        for j in 0..k {
            a[i * k + j] /= (rows[i] * cols[j]).sqrt();
        }
    }
    (a, edges)
}

fn spectral_norm(a: &[f64], k: usize) -> f64 {
    MatRef::from_row_major_slice(a, k, k)
        .singular_values()
        .unwrap()[0]
}

#[test]
fn the_graph_map_keeps_the_discrete_certificate_for_any_a_of_norm_at_most_one() {
    let (b, n, k, rho) = (10, 4, 6, 0.9);
    let mut r = rng(5);
    let syn = discrete_certified(&mut r, b, n, rho);
    let (mut checked, mut failed_past_one, mut nonsymmetric) = (0, 0, 0);
    for i in 0..b {
        let (w, p, q) = certificate_matrices(&syn, i).unwrap();
        for g in 0..3u64 {
            let (directed, edges) = directed_gcn_adjacency(100 * i as u64 + g, k, 0.3);
            // The library builds the same matrix, and its proven bound holds.
            let lib = contractive_deq::graph::Adjacency::from_directed_edges(
                k,
                &edges,
                contractive_deq::graph::Normalization::Gcn,
            )
            .unwrap();
            let diff = lib
                .to_dense()
                .iter()
                .zip(&directed)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max);
            assert!(diff < 1e-14, "library adjacency differs by {diff}");
            assert!(spectral_norm(&directed, k) <= lib.norm_bound() + 1e-12);
            // A random signed, non-symmetric matrix scaled to norm exactly 1.
            let raw: Vec<f64> = (0..k * k).map(|_| r.random::<f64>() * 2.0 - 1.0).collect();
            let s = spectral_norm(&raw, k);
            let signed: Vec<f64> = raw.iter().map(|v| v / s).collect();
            for a in [&directed, &signed] {
                if (0..k * k).any(|t| (a[t] - a[(t % k) * k + t / k]).abs() > 1e-3) {
                    nonsymmetric += 1;
                }
                assert!(spectral_norm(a, k) <= 1.0 + 1e-12);
                let (wk, pk, qk) = kronecker(a, k, &w, &p, &q);
                assert!(holds(rho, &wk, &pk, &qk), "sample {i}, graph {g}");
                checked += 1;
            }
            // Past norm 1 the check is not vacuous.
            if breaks_when_scaled(rho, &signed, k, &w, &p, &q) {
                failed_past_one += 1;
            }
        }
    }
    assert_eq!(checked, b * 6);
    assert_eq!(
        nonsymmetric,
        b * 6,
        "a symmetric test matrix: not a directed test"
    );
    assert_eq!(
        failed_past_one,
        b * 3,
        "a norm past 1 left some certificate intact"
    );
}
