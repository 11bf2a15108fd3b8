//! The eight conditions of Table I, and the diagonal-scaling problem, as generalized
//! eigenvalue problems for [`super::centers`].
//!
//! Each condition, negated, is S = lambda diag(P, 0) + C(P, Q) >= 0 with lambda = 2 (1 - c)
//! in continuous time and rho^2 in discrete time, C linear in (P, Q). With the frames
//! U1 = [I; 0], U2 = [0; I], A1 = [W^T; 0] and A2 = [0; W^T] (2n x n), so that
//! U1 P U1^T puts P in the top-left block and U2 Q A1^T puts Q W in the bottom-left one:
//!
//! | condition | S |
//! |---|---|
//! | fr_cts_mone | [[lambda P, -P - W^T Q], [-P - Q W, 2 Q]] |
//! | fr_cts_cone | [[lambda P - W^T Q W, -P], [-P, Q]] |
//! | fr_disc_mone | [[lambda P, -W^T Q], [-Q W, 2 Q - P]] |
//! | fr_disc_cone | [[lambda P - W^T Q W, 0], [0, Q - P]] |
//! | h_cts_mone | [[lambda P, -P W - Q], [-W^T P - Q, 2 Q]] |
//! | h_cts_cone | [[lambda P - Q, -P W], [-W^T P, Q]] |
//! | h_disc_mone | [[lambda P, -Q], [-Q, 2 Q - W^T P W]] |
//! | h_disc_cone | [[lambda P - Q, 0], [0, Q - W^T P W]] |
//!
//! The diagonal scaling problem is S = lambda Q - W^T Q W >= 0 (n x n, q only), and the
//! damped firing-rate iteration x <- (1 - a) x + a Psi(W x + b) with factor gamma
//! (lambda = gamma^2, [`super::damped_iteration`]) is
//! S = [[(lambda - (1 - a)^2) P, -a (1 - a) P - W^T Q], [-a (1 - a) P - Q W, 2 Q - a^2 P]]
//! (fr_disc_mone at a = 1).

use faer::MatRef;

use super::centers::{Blocks, Frame, Piece, Problem, Var};
use super::Domain;
use crate::certificates::{Model, Nonlinearity};

const U1: usize = 0;
const U2: usize = 1;
const A1: usize = 2;
const A2: usize = 3;

fn piece(var: Var, f: usize, g: &[(f64, f64, usize)]) -> Piece {
    Piece {
        var,
        f,
        g: g.to_vec(),
    }
}

/// The problem of one condition for W (n x n), with P bounded by `p_bound`.
pub(crate) fn condition_problem(
    w: MatRef<'_, f64>,
    model: Model,
    nonlinearity: Nonlinearity,
    time: Domain,
    p_bound: f64,
) -> Problem {
    let n = w.nrows();
    let (top, bottom, eye, wt) = (0, 1, (1.0, 0.0), (0.0, 1.0));
    let frames = vec![
        Frame::block(2, top, eye),
        Frame::block(2, bottom, eye),
        Frame::block(2, top, wt),
        Frame::block(2, bottom, wt),
    ];
    // lambda U1 P U1^T, written as the piece F = U1, G = (lambda / 2) U1.
    let lam = (0.0, 0.5, U1);
    use Domain::*;
    use Model::*;
    use Nonlinearity::*;
    let pieces = match (model, nonlinearity, time) {
        (FiringRate, Mone, Continuous) => vec![
            piece(Var::P, U1, &[lam, (-1.0, 0.0, U2)]),
            piece(Var::Q, U2, &[(1.0, 0.0, U2), (-1.0, 0.0, A1)]),
        ],
        (FiringRate, Cone, Continuous) => vec![
            piece(Var::P, U1, &[lam, (-1.0, 0.0, U2)]),
            piece(Var::Q, A1, &[(-0.5, 0.0, A1)]),
            piece(Var::Q, U2, &[(0.5, 0.0, U2)]),
        ],
        (FiringRate, Mone, Discrete) => vec![
            piece(Var::P, U1, &[lam]),
            piece(Var::P, U2, &[(-0.5, 0.0, U2)]),
            piece(Var::Q, U2, &[(1.0, 0.0, U2), (-1.0, 0.0, A1)]),
        ],
        (FiringRate, Cone, Discrete) => vec![
            piece(Var::P, U1, &[lam]),
            piece(Var::P, U2, &[(-0.5, 0.0, U2)]),
            piece(Var::Q, A1, &[(-0.5, 0.0, A1)]),
            piece(Var::Q, U2, &[(0.5, 0.0, U2)]),
        ],
        (Hopfield, Mone, Continuous) => vec![
            piece(Var::P, U1, &[lam, (-1.0, 0.0, A2)]),
            piece(Var::Q, U2, &[(1.0, 0.0, U2), (-1.0, 0.0, U1)]),
        ],
        (Hopfield, Cone, Continuous) => vec![
            piece(Var::P, U1, &[lam, (-1.0, 0.0, A2)]),
            piece(Var::Q, U1, &[(-0.5, 0.0, U1)]),
            piece(Var::Q, U2, &[(0.5, 0.0, U2)]),
        ],
        (Hopfield, Mone, Discrete) => vec![
            piece(Var::P, U1, &[lam]),
            piece(Var::P, A2, &[(-0.5, 0.0, A2)]),
            piece(Var::Q, U2, &[(1.0, 0.0, U2), (-1.0, 0.0, U1)]),
        ],
        (Hopfield, Cone, Discrete) => vec![
            piece(Var::P, U1, &[lam]),
            piece(Var::P, A2, &[(-0.5, 0.0, A2)]),
            piece(Var::Q, U1, &[(-0.5, 0.0, U1)]),
            piece(Var::Q, U2, &[(0.5, 0.0, U2)]),
        ],
    };
    Problem {
        n,
        frames,
        blocks: Blocks::new(w),
        pieces,
        has_p: true,
        p_bound,
        buffers: Default::default(),
    }
}

/// lambda Q - W^T Q W >= 0: the smallest lambda is mu(W)^2 of [`super`]'s CONE theorem.
pub(crate) fn scaling_problem(w: MatRef<'_, f64>) -> Problem {
    let n = w.nrows();
    Problem {
        n,
        frames: vec![Frame(vec![(1.0, 0.0)]), Frame(vec![(0.0, 1.0)])],
        blocks: Blocks::new(w),
        pieces: vec![
            piece(Var::Q, 0, &[(0.0, 0.5, 0)]),
            piece(Var::Q, 1, &[(-0.5, 0.0, 1)]),
        ],
        has_p: false,
        p_bound: f64::INFINITY,
        buffers: Default::default(),
    }
}

/// The damped firing-rate iteration with step `a` (see the module docs).
pub(crate) fn damped_problem(w: MatRef<'_, f64>, a: f64, p_bound: f64) -> Problem {
    let mut problem = condition_problem(
        w,
        Model::FiringRate,
        Nonlinearity::Mone,
        Domain::Discrete,
        p_bound,
    );
    let b = 1.0 - a;
    problem.pieces = vec![
        piece(Var::P, U1, &[(-0.5 * b * b, 0.5, U1), (-a * b, 0.0, U2)]),
        piece(Var::P, U2, &[(-0.5 * a * a, 0.0, U2)]),
        piece(Var::Q, U2, &[(1.0, 0.0, U2), (-1.0, 0.0, A1)]),
    ];
    problem
}
