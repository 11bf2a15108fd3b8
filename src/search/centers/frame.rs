//! The frames of the LMIs in structured form. Every frame of [`super::super::lmi`] is a stack
//! of r blocks, each a I + b W^T (U1 = [I; 0], A1 = [W^T; 0], the scaling problem's I and
//! W^T, and their combinations), k = r n rows. A product with such a frame is sums of blocks
//! and at most one n x n x c product with W or W^T, where the dense k x n frame costs a
//! k x n x c product (and most of it multiplies zeros). Measured on 40 trained MNIST W(u)
//! (fr_cts_mone, the same Newton steps and rates): the whole search 1.13 to 1.17 times
//! faster (the Hessian products in the conjugate gradients, n x n, are unchanged).

use faer::{Accum, Mat, MatRef, Par};

use super::mul;

/// [a_1 I + b_1 W^T; ...; a_r I + b_r W^T] as its (a_i, b_i).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Frame(pub Vec<(f64, f64)>);

impl Frame {
    /// Block i is `block` (a, b), the others zero.
    pub fn block(blocks: usize, i: usize, block: (f64, f64)) -> Frame {
        let mut f = vec![(0.0, 0.0); blocks];
        f[i] = block;
        Frame(f)
    }

    /// sum_j c_j F_j (all with the same number of blocks).
    pub fn combination<'a>(terms: impl IntoIterator<Item = (f64, &'a Frame)>) -> Frame {
        let mut out: Vec<(f64, f64)> = Vec::new();
        for (c, f) in terms {
            out.resize(out.len().max(f.0.len()), (0.0, 0.0));
            for (o, &(a, b)) in out.iter_mut().zip(&f.0) {
                o.0 += c * a;
                o.1 += c * b;
            }
        }
        Frame(out)
    }

    fn has_w(&self) -> bool {
        self.0.iter().any(|&(_, b)| b != 0.0)
    }
}

/// W and W^T, the matrices the frames are made of.
#[derive(Debug, Clone)]
pub(crate) struct Blocks {
    pub w: Mat<f64>,
    pub wt: Mat<f64>,
}

impl Blocks {
    pub fn new(w: MatRef<'_, f64>) -> Blocks {
        Blocks {
            w: w.to_owned(),
            wt: w.transpose().to_owned(),
        }
    }

    fn n(&self) -> usize {
        self.w.nrows()
    }

    /// F as a dense k x n matrix.
    pub fn dense(&self, f: &Frame) -> Mat<f64> {
        let n = self.n();
        Mat::from_fn(f.0.len() * n, n, |r, c| {
            let (a, b) = f.0[r / n];
            let i = r % n;
            b * self.wt[(i, c)] + if i == c { a } else { 0.0 }
        })
    }

    /// F X (k x c) for an n x c X.
    pub fn frame_times(&self, f: &Frame, x: MatRef<'_, f64>) -> Mat<f64> {
        let (n, c) = (self.n(), x.ncols());
        let wtx = f.has_w().then(|| mul(self.wt.as_ref(), x));
        let mut out = Mat::<f64>::zeros(f.0.len() * n, c);
        for (blk, &(a, b)) in f.0.iter().enumerate() {
            let mut o = out.as_mut().subrows_mut(blk * n, n);
            if a != 0.0 {
                axpy(o.as_mut(), a, x);
            }
            if let (Some(wtx), true) = (&wtx, b != 0.0) {
                axpy(o, b, wtx.as_ref());
            }
        }
        out
    }

    /// F diag(q) (k x n).
    pub fn frame_times_diag(&self, f: &Frame, q: &[f64]) -> Mat<f64> {
        let n = self.n();
        let wtq = f
            .has_w()
            .then(|| Mat::<f64>::from_fn(n, n, |i, j| self.wt[(i, j)] * q[j]));
        let mut out = Mat::<f64>::zeros(f.0.len() * n, n);
        for (blk, &(a, b)) in f.0.iter().enumerate() {
            let mut o = out.as_mut().subrows_mut(blk * n, n);
            if let (Some(wtq), true) = (&wtq, b != 0.0) {
                axpy(o.as_mut(), b, wtq.as_ref());
            }
            for (i, &qi) in q.iter().enumerate() {
                o[(i, i)] += a * qi;
            }
        }
        out
    }

    /// F^T M (n x c) for a k x c M: sum_i a_i M_i + W sum_i b_i M_i (M_i its row blocks).
    pub fn frame_t_times(&self, f: &Frame, m: MatRef<'_, f64>) -> Mat<f64> {
        let (n, c) = (self.n(), m.ncols());
        let block = |blk: usize| m.subrows(blk * n, n);
        let mut out = Mat::<f64>::zeros(n, c);
        for (blk, &(a, _)) in f.0.iter().enumerate() {
            if a != 0.0 {
                axpy(out.as_mut(), a, block(blk));
            }
        }
        let with_w: Vec<(usize, f64)> =
            f.0.iter()
                .enumerate()
                .filter(|(_, &(_, b))| b != 0.0)
                .map(|(blk, &(_, b))| (blk, b))
                .collect();
        match with_w.as_slice() {
            [] => {}
            &[(blk, b)] => gemm_add(out.as_mut(), self.w.as_ref(), block(blk), b),
            _ => {
                let mut sum = Mat::<f64>::zeros(n, c);
                for &(blk, b) in &with_w {
                    axpy(sum.as_mut(), b, block(blk));
                }
                gemm_add(out.as_mut(), self.w.as_ref(), sum.as_ref(), 1.0);
            }
        }
        out
    }

    /// M F (r x n) for an r x k M: (F^T M^T)^T.
    pub fn times_frame(&self, m: MatRef<'_, f64>, f: &Frame) -> Mat<f64> {
        self.frame_t_times(f, m.transpose()).transpose().to_owned()
    }
}

/// out += a x.
fn axpy(out: faer::MatMut<'_, f64>, a: f64, x: MatRef<'_, f64>) {
    faer::zip!(out, x).for_each(|faer::unzip!(o, x)| *o += a * *x);
}

/// out += alpha a b.
fn gemm_add(out: faer::MatMut<'_, f64>, a: MatRef<'_, f64>, b: MatRef<'_, f64>, alpha: f64) {
    faer::linalg::matmul::matmul(out, Accum::Add, a, b, alpha, Par::Seq);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random(r: usize, c: usize, rng: &mut impl Rng) -> Mat<f64> {
        Mat::from_fn(r, c, |_, _| rng.random::<f64>() - 0.5)
    }

    fn close(a: &Mat<f64>, b: &Mat<f64>) -> bool {
        (a - b).norm_max() <= 1e-13 * (1.0 + b.norm_max())
    }

    #[test]
    fn structured_products_match_the_dense_frame() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let n = 5;
        let blocks = Blocks::new(random(n, n, &mut rng).as_ref());
        let frames = [
            Frame(vec![(1.0, 0.0), (0.0, 0.0)]),
            Frame(vec![(0.0, 0.0), (0.0, 1.0)]),
            Frame(vec![(0.3, -1.2), (-2.0, 0.7)]),
            Frame(vec![(0.0, 1.0)]),
        ];
        for f in &frames {
            let d = blocks.dense(f);
            let k = d.nrows();
            let x = random(n, 3, &mut rng);
            assert!(close(&blocks.frame_times(f, x.as_ref()), &(&d * &x)));
            let q: Vec<f64> = (0..n).map(|i| 0.1 + i as f64).collect();
            let dq = Mat::from_fn(n, n, |i, j| if i == j { q[i] } else { 0.0 });
            assert!(close(&blocks.frame_times_diag(f, &q), &(&d * &dq)));
            let m = random(k, 4, &mut rng);
            assert!(close(
                &blocks.frame_t_times(f, m.as_ref()),
                &(d.transpose() * &m)
            ));
            let m = random(6, k, &mut rng);
            assert!(close(&blocks.times_frame(m.as_ref(), f), &(&m * &d)));
        }
        // A combination is the combination of the dense frames.
        let c = Frame::combination([(2.0, &frames[0]), (-0.5, &frames[2])]);
        let dense = blocks.dense(&frames[0]) * 2.0 - blocks.dense(&frames[2]) * 0.5;
        assert!(close(&blocks.dense(&c), &dense));
        assert_eq!(Frame::block(2, 1, (0.0, 1.0)), frames[1]);
    }
}
