//! The proven bounds of the graph equilibrium and of the graph adjoint (the argument in
//! [`super`]'s module docs), node by node, summed per task of nodes.

use super::{
    activate, combine_squares, damped_difference, gamma, inflate, metric_bounds_cs, norm_upper,
    products_t, relative_bound, transpose, Activation, DualMetric,
};

/// The proven bound on ||H - H*||_{I (x) P} / ||H||_{I (x) P} for the graph equilibrium
/// H = Psi(A H W^T + F) at `h` [nodes, m] (module docs), and the relative residual
/// ||T(H) - H||_F / ||T(H)||_F there (measured in f64). `h` and `f` in the model's dtype
/// (exact in f64), widened a row at a time; `w` and `r` [m, m].
#[allow(clippy::too_many_arguments)]
pub(crate) fn graph_bound<T: crate::cpu::Elem>(
    csr: (&[u32], &[u32], &[f64]),
    w: &[f64],
    f: &[T],
    r: &[f64],
    h: &[T],
    m: usize,
    act: Activation,
    a: f64,
    factor: f64,
) -> (f64, f64) {
    let nodes = h.len() / m;
    let (wt, rt) = (transpose(w, m), transpose(r, m));
    let r_frob = norm_upper(r);
    prove_by_nodes(nodes, 11 * m, factor, |node, scratch| {
        let mut out = [0.0; 5];
        graph_row(
            csr, &wt, f, &rt, r_frob, h, m, act, a, node, scratch, &mut out,
        );
        out
    })
}

/// Nodes per parallel task of [`graph_bound`].
const GRAPH_TASK: usize = 256;

crate::cpu::multiversion! {
    /// One node of [`graph_bound`]: s = sum_k A_ik h_k and sigma = sum_k |A_ik| |h_k| in f64
    /// (the rows gathered whole), z = W s + f_i with |fl(z) - z| <= gamma_{m + deg + 1}
    /// (|W| sigma + |f_i|) (the nested sum of the module docs, in the order (A H) W^T), then
    /// Psi, the damped difference and its metric norm ([`metric_bounds_cs`], `r_frob` >=
    /// ||r||_F). `out` = (step norm upper bound, size lower bound, residual squares, map
    /// squares, finite as 1 or 0).
    fn graph_row<T>(
        csr: (&[u32], &[u32], &[f64]),
        wt: &[f64],
        f: &[T],
        rt: &[f64],
        r_frob: f64,
        h: &[T],
        m: usize,
        act: Activation,
        a: f64,
        node: usize,
        scratch: &mut [f64],
        out: &mut [f64; 5],
    ) {
        let (rp, ci, av) = csr;
        let ([s, sigma, z, zm, hn, d, ed], metric) = scratch_rows(scratch, m);
        let (lo, hi) = (rp[node] as usize, rp[node + 1] as usize);
        s.fill(0.0);
        sigma.fill(0.0);
        for k in lo..hi {
            if let Some(&ahead) = ci.get(k + 16) {
                crate::cpu::graph_step::prefetch_row(h, ahead as usize * m, m);
            }
            let (c, v) = (ci[k] as usize * m, av[k]);
            let row = &h[c..c + m];
            for l in 0..m {
                let x = row[l].to_f64();
                s[l] += v * x;
                sigma[l] += v.abs() * x.abs();
            }
        }
        for i in 0..m {
            let fi = f[node * m + i].to_f64();
            (z[i], zm[i]) = (fi, fi.abs());
            hn[i] = h[node * m + i].to_f64();
        }
        products_t(wt, s, sigma, z, zm, m);
        let deg = hi - lo;
        let gk = gamma(m + deg + 1);
        for i in 0..m {
            let (yv, ey) = activate(act, z[i], inflate(gk * zm[i], 2 * deg + 2 * m + 4));
            (d[i], ed[i]) = damped_difference(yv, ey, hn[i], a);
        }
        let finite = d.iter().chain(&*ed).chain(&*hn).all(|v| v.is_finite());
        let (num, _) = metric_bounds_cs(rt, r_frob, d, ed, metric);
        let (_, size) = metric_bounds_cs(rt, r_frob, hn, &[], metric);
        // The residual's squares: ||Psi(z) - h||^2 = ||d / a||^2 and ||Psi(z)||^2.
        let (mut res, mut map) = (0.0, 0.0);
        for i in 0..m {
            res += (d[i] / a) * (d[i] / a);
            map += (hn[i] + d[i] / a).powi(2);
        }
        *out = [num, size, res, map, if finite { 1.0 } else { 0.0 }];
    }
}

/// The proven bound for the graph adjoint U = G + A^T (J . U) W at `u` [nodes, m], in
/// ||U r^-1||_F (module docs), and the relative residual ||T'(U) - U||_F / ||T'(U)||_F there
/// (measured in f64). `csr_t` is A^T's.
#[allow(clippy::too_many_arguments)]
pub(crate) fn graph_adjoint_bound(
    csr_t: (&[u32], &[u32], &[f64]),
    w: &[f64],
    j: &[f64],
    g: &[f64],
    r: &[f64],
    u: &[f64],
    m: usize,
    a: f64,
    factor: f64,
) -> (f64, f64) {
    if g.iter().chain(u).all(|v| *v == 0.0) {
        return (0.0, 0.0); // G = 0: U* = 0, returned exactly
    }
    let Some(dual) = DualMetric::new(r, m) else {
        return (f64::INFINITY, f64::NAN);
    };
    let nodes = u.len() / m;
    prove_by_nodes(nodes, 6 * m, factor, |node, scratch| {
        adjoint_row(csr_t, w, j, g, u, m, a, &dual, node, scratch)
    })
}

/// One node of [`graph_adjoint_bound`]: (step norm upper bound, size lower bound, residual
/// squares, map squares, finite as 1 or 0).
#[allow(clippy::too_many_arguments)]
fn adjoint_row(
    csr_t: (&[u32], &[u32], &[f64]),
    w: &[f64],
    j: &[f64],
    g: &[f64],
    u: &[f64],
    m: usize,
    a: f64,
    dual: &DualMetric,
    node: usize,
    scratch: &mut [f64],
) -> [f64; 5] {
    let (rp, ci, av) = csr_t;
    let ([s, sm, fv, fm, d], ed) = scratch_rows(scratch, m);
    let (lo, hi) = (rp[node] as usize, rp[node + 1] as usize);
    // s = sum_j (A^T)_ij (J_j . u_j), then f = g_i + W^T s.
    s.fill(0.0);
    sm.fill(0.0);
    for k in lo..hi {
        let c = ci[k] as usize * m;
        for l in 0..m {
            let t = av[k] * (j[c + l] * u[c + l]);
            s[l] += t;
            sm[l] += t.abs();
        }
    }
    for v in sm.iter_mut() {
        *v = inflate(*v, hi - lo + 1);
    }
    for i in 0..m {
        let gi = g[node * m + i];
        (fv[i], fm[i]) = (gi, gi.abs());
    }
    products_t(w, s, sm, fv, fm, m);
    let gk = gamma(m + (hi - lo) + 2);
    for i in 0..m {
        (d[i], ed[i]) = damped_difference(
            fv[i],
            inflate(gk * fm[i], 2 * (hi - lo) + 2 * m + 4),
            u[node * m + i],
            a,
        );
    }
    let un = &u[node * m..(node + 1) * m];
    let finite = d.iter().chain(&*ed).chain(un).all(|v| v.is_finite());
    let (num, _) = dual.bounds(d, ed);
    ed.fill(0.0);
    let (_, size) = dual.bounds(un, ed);
    // The residual's squares: ||T'(u) - u||^2 = ||d / a||^2 and ||u + d / a||^2.
    let (mut res, mut map) = (0.0, 0.0);
    for i in 0..m {
        res += (d[i] / a) * (d[i] / a);
        map += (un[i] + d[i] / a).powi(2);
    }
    [num, size, res, map, if finite { 1.0 } else { 0.0 }]
}

/// The relative bound and the residual of a graph from `row(node, scratch)` for every
/// node (step norm upper bound, size lower bound, residual squares, map squares, finite as
/// 1 or 0; `scratch` of `scratch_len`): summed per task of [`GRAPH_TASK`] nodes, then the
/// tasks in order (the rounding terms count the nodes, whatever the order).
fn prove_by_nodes(
    nodes: usize,
    scratch_len: usize,
    factor: f64,
    row: impl Fn(usize, &mut [f64]) -> [f64; 5] + Sync,
) -> (f64, f64) {
    use rayon::prelude::*;
    let tasks: Vec<[f64; 5]> = (0..nodes.div_ceil(GRAPH_TASK))
        .into_par_iter()
        .map(|task| {
            let mut scratch = vec![0.0; scratch_len];
            let mut acc = [0.0, 0.0, 0.0, 0.0, 1.0];
            for node in task * GRAPH_TASK..((task + 1) * GRAPH_TASK).min(nodes) {
                let out = row(node, &mut scratch);
                acc[0] += out[0] * out[0];
                acc[1] += out[1].max(0.0) * out[1].max(0.0);
                acc[2] += out[2];
                acc[3] += out[3];
                acc[4] = acc[4].min(out[4]);
            }
            acc
        })
        .collect();
    let sum = tasks.iter().fold([0.0, 0.0, 0.0, 0.0, 1.0], |s, t| {
        [
            s[0] + t[0],
            s[1] + t[1],
            s[2] + t[2],
            s[3] + t[3],
            s[4].min(t[4]),
        ]
    });
    let bound = if sum[4] == 0.0 {
        f64::NAN
    } else {
        let (num, size) = combine_squares(sum[0], sum[1], nodes);
        relative_bound(num, size, factor)
    };
    (bound, sum[2].sqrt() / sum[3].sqrt().max(1e-6))
}

/// The first `N` rows of `m` values of a node's scratch, and the rest.
fn scratch_rows<const N: usize>(scratch: &mut [f64], m: usize) -> ([&mut [f64]; N], &mut [f64]) {
    let (head, rest) = scratch.split_at_mut(N * m);
    let mut rows = head.chunks_mut(m.max(1));
    (
        std::array::from_fn(|_| rows.next().unwrap_or_default()),
        rest,
    )
}
