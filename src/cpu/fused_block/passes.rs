//! The block's passes over the batch: forward (training, evaluation, from Gram statistics for
//! a first block of few input channels) and backward.

use super::*;

impl FusedBlock {
    /// Why an input of dims `d` (B, C, H, W) does not fit the block; None when it does.
    pub(in crate::cpu) fn input_mismatch(&self, d: (usize, usize, usize, usize)) -> Option<String> {
        if d.1 != self.ci {
            Some(format!("takes {} channels, its input has {}", self.ci, d.1))
        } else if d.2 < 2 || d.3 < 2 {
            Some(format!(
                "input {}x{} is smaller than the pooling window",
                d.2, d.3
            ))
        } else {
            None
        }
    }

    /// The output dims for input dims `d`.
    pub(in crate::cpu) fn output_dims(
        &self,
        d: (usize, usize, usize, usize),
    ) -> (usize, usize, usize, usize) {
        (d.0, self.co, d.2 / 2, d.3 / 2)
    }

    /// Length of the packed parameter vector.
    pub fn packed_len(&self) -> usize {
        let dw = if self.depthwise {
            self.ci * 9 + self.ci
        } else {
            0
        };
        dw + self.co * self.ci * self.k * self.k + 3 * self.co
    }

    pub(in crate::cpu) fn unpack<'a, T>(&self, p: &'a [T]) -> Packed<'a, T> {
        let dwl = if self.depthwise { self.ci * 9 } else { 0 };
        let dwb = if self.depthwise { self.ci } else { 0 };
        let (dw_w, r) = p.split_at(dwl);
        let (dw_b, r) = r.split_at(dwb);
        let (w, r) = r.split_at(self.co * self.ci * self.k * self.k);
        let (b, r) = r.split_at(self.co);
        let (gamma, beta) = r.split_at(self.co);
        Packed {
            dw_w,
            dw_b,
            w,
            b,
            gamma,
            beta,
        }
    }

    pub(in crate::cpu) fn scale_shift<T: Elem>(
        &self,
        p: &Packed<T>,
        mean: &[f64],
        var: &[f64],
    ) -> (Vec<T>, Vec<T>, Vec<f64>) {
        bn_scale_shift(p.gamma, p.beta, mean, var, self.bn.eps)
    }

    pub(in crate::cpu) fn fwd<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        d: (usize, usize, usize, usize),
    ) -> Vec<T> {
        let p = self.unpack(params);
        let (b, ci, h, w) = d;
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let run = run_len(b);
        if let Some((mean, var)) = &self.bn.running {
            // Every element is written by the pooling.
            let mut out = pool::take::<T>(b * co * ohw);
            // Evaluation: one pass per sample, all in cache.
            let (scale, shift, _) = self.scale_shift(&p, mean, var);
            let ss = (&scale[..], &shift[..]);
            out.par_chunks_mut(run * co * ohw)
                .enumerate()
                .for_each(|(t, chunk)| {
                    let mut sc = Scratch::new(self, h, w);
                    let mut h1 = vec![T::ZERO; if self.depthwise { ci * hw } else { 0 }];
                    let mut h2 = vec![T::ZERO; co * hw];
                    let (mut am, mut hm) = (vec![0u8; co * ohw], vec![T::ZERO; co * ohw]);
                    for (i, o) in chunk.chunks_mut(co * ohw).enumerate() {
                        let s = t * run + i;
                        let xs = &x[s * ci * hw..(s + 1) * ci * hw];
                        let mut part = [0.0f64; 0];
                        conv_sample(self, xs, &p, (h, w), &mut sc, &mut h1, &mut h2, &mut part);
                        pool_sample(self, &h2, ss, (h, w), o, &mut am, &mut hm);
                    }
                });
            return out;
        }
        // Training: every element is written by the pooling pass; a [`FusedTrunk`] hands
        // its intermediate outputs back to the pool after the backward.
        let mut out = pool::take::<T>(b * co * ohw);
        let acts = if !self.depthwise && ci * self.k * self.k <= GRAM_MAX_K {
            self.gram_forward(x, &p, d, &mut out)
        } else {
            self.train_forward(x, &p, d, &mut out)
        };
        keep(&self.saved, acts);
        out
    }

    /// The training forward of a block without the depthwise stage (the first block) from the
    /// Gram statistics of its input: h2 = W cols + b, so the batch-norm statistics follow from
    /// G = sum cols cols^T and m = sum cols (K = ci k k values each), and the convolution is
    /// then recomputed in cache for the pooling pass instead of being stored: at 32 x 32 with
    /// one to three input channels, the 16 MB of h2 cost more to write and reread than the
    /// convolution costs to redo.
    pub(in crate::cpu) fn gram_forward<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        (b, ci, h, w): (usize, usize, usize, usize),
        out: &mut [T],
    ) -> Activations<T> {
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let kk = ci * self.k * self.k;
        let run = run_len(b);
        let chunks = b.div_ceil(run);
        // Per thread: G (K x K) and m (K), in f64.
        let mut partial = vec![0.0f64; chunks * (kk * kk + kk)];
        partial
            .par_chunks_mut(kk * kk + kk)
            .enumerate()
            .for_each(|(t, part)| {
                let mut col = vec![T::ZERO; kk * hw];
                let mut gs = vec![T::ZERO; kk * kk];
                for s in t * run..((t + 1) * run).min(b) {
                    let xs = &x[s * ci * hw..(s + 1) * ci * hw];
                    gram_sample(xs, (ci, self.k, h, w), &mut col, &mut gs, part);
                }
            });
        let sums = reduce_chunks(&partial, kk * kk + kk);
        // The statistics are the whole batch's (over the replicas, if any); the backward
        // keeps this shard's G and m for its own parameter gradients.
        let (all, n) = self.bn.whole_batch(&sums, (b * hw) as f64);
        let (g, m) = all.split_at(kk * kk);
        let (mut mean, mut var) = (vec![0.0; co], vec![0.0; co]);
        for c in 0..co {
            let wc: Vec<f64> = p.w[c * kk..(c + 1) * kk]
                .iter()
                .map(|v| v.to_f64())
                .collect();
            let bc = p.b[c].to_f64();
            let wm: f64 = wc.iter().zip(m).map(|(a, b)| a * b).sum();
            let mut wgw = 0.0;
            for i in 0..kk {
                let gi = &g[i * kk..(i + 1) * kk];
                wgw += wc[i] * wc.iter().zip(gi).map(|(a, b)| a * b).sum::<f64>();
            }
            mean[c] = (wm + n * bc) / n;
            let e2 = (wgw + 2.0 * bc * wm + n * bc * bc) / n;
            var[c] = (e2 - mean[c] * mean[c]).max(0.0);
        }
        let mut acts = Activations {
            h2: Vec::new(),
            h1: Vec::new(),
            argmax: pool::take::<u8>(b * co * ohw),
            hmax: pool::take::<T>(b * co * ohw),
            gram: Some((sums[..kk * kk].to_vec(), sums[kk * kk..].to_vec())),
        };
        let (scale, shift, _) = self.scale_shift(p, &mean, &var);
        let ss = (&scale[..], &shift[..]);
        out.par_chunks_mut(run * co * ohw)
            .zip(acts.argmax.par_chunks_mut(run * co * ohw))
            .zip(acts.hmax.par_chunks_mut(run * co * ohw))
            .enumerate()
            .for_each(|(t, ((o, am), hm))| {
                let mut sc = Scratch::new(self, h, w);
                let mut h2 = vec![T::ZERO; co * hw];
                for (i, ((o, am), hm)) in o
                    .chunks_mut(co * ohw)
                    .zip(am.chunks_mut(co * ohw))
                    .zip(hm.chunks_mut(co * ohw))
                    .enumerate()
                {
                    let s = t * run + i;
                    let xs = &x[s * ci * hw..(s + 1) * ci * hw];
                    let mut nopart = [0.0f64; 0];
                    conv_sample(self, xs, p, (h, w), &mut sc, &mut [], &mut h2, &mut nopart);
                    pool_sample(self, &h2, ss, (h, w), o, am, hm);
                }
            });
        if let Ok(mut st) = self.bn.batch_stats.lock() {
            *st = Some((mean, var));
        }
        acts
    }

    /// The backward of [`Self::gram_forward`] (training, no input gradient): with gh2 =
    /// k g' + alpha h2 + beta, dW = k-part + alpha (W G + b m^T) + beta m^T, where only the
    /// sparse k g' (at the pooled maxima) meets the input's columns; h2 is never needed.
    #[allow(clippy::too_many_arguments)]
    pub(in crate::cpu) fn gram_backward<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        y: &[T],
        g: &[T],
        acts: Activations<T>,
        (mean, var): (&[f64], &[f64]),
        (b, ci, h, w): (usize, usize, usize, usize),
    ) -> Vec<T> {
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let kk = ci * self.k * self.k;
        let n = (b * hw) as f64;
        let (_, _, invstd) = self.scale_shift(p, mean, var);
        let mut partial = vec![0.0f64; b * 2 * co];
        partial
            .par_chunks_mut(2 * co)
            .enumerate()
            .for_each(|(s, part)| {
                let r = s * co * ohw..(s + 1) * co * ohw;
                bn_sums_sample(&y[r.clone()], &g[r.clone()], &acts.hmax[r], (co, ohw), part);
            });
        let sums = reduce_chunks(&partial, 2 * co);
        let (coef, dgamma, dbeta) = self.bn.shard_backward(p.gamma, mean, &invstd, &sums, n);
        // A = sum_s (k g')_s cols_s^T, per thread.
        let run = run_len(b);
        let chunks = b.div_ceil(run);
        let mut a_part = vec![T::ZERO; chunks * co * kk];
        a_part
            .par_chunks_mut(co * kk)
            .enumerate()
            .for_each(|(t, a)| {
                let mut col = vec![T::ZERO; kk * hw];
                let mut gsp = vec![T::ZERO; co * hw];
                for s in t * run..((t + 1) * run).min(b) {
                    let pooled = s * co * ohw..(s + 1) * co * ohw;
                    sparse_grad_sample(
                        &x[s * ci * hw..(s + 1) * ci * hw],
                        (&acts.argmax[pooled.clone()], &y[pooled.clone()], &g[pooled]),
                        &coef,
                        (ci, co, self.k, h, w),
                        (&mut col, &mut gsp),
                        a,
                    );
                }
            });
        let a = reduce_chunks(&a_part, co * kk);
        let (gm, m) = acts
            .gram
            .as_ref()
            .map(|(g, m)| (&g[..], &m[..]))
            .unwrap_or((&[], &[]));
        let mut dwc = vec![T::ZERO; co * kk];
        let mut db = vec![T::ZERO; co];
        for c in 0..co {
            let (_, alpha, beta) = coef[c];
            let (alpha, beta) = (alpha.to_f64(), beta.to_f64());
            let wc: Vec<f64> = p.w[c * kk..(c + 1) * kk]
                .iter()
                .map(|v| v.to_f64())
                .collect();
            let bc = p.b[c].to_f64();
            for j in 0..kk {
                // (W G)[c][j], G symmetric.
                let wg: f64 = (0..kk).map(|i| wc[i] * gm[i * kk + j]).sum();
                let v = a[c * kk + j].to_f64() + alpha * (wg + bc * m[j]) + beta * m[j];
                dwc[c * kk + j] = T::from_f64(v);
            }
            let wm: f64 = wc.iter().zip(m).map(|(a, b)| a * b).sum();
            let k = coef[c].0.to_f64();
            db[c] = T::from_f64(k * sums[c] + alpha * (wm + bc * n) + beta * n);
        }
        acts.recycle();
        // Packed order: conv weight, conv bias, gamma, beta.
        let mut dp = dwc;
        dp.extend(db);
        dp.extend(dgamma.iter().map(|v| T::from_f64(*v)));
        dp.extend(dbeta.iter().map(|v| T::from_f64(*v)));
        dp
    }

    /// The training forward: batch statistics (written to `bn.batch_stats`), the pooled output
    /// into `out`, and the intermediates the backward needs.
    pub(in crate::cpu) fn train_forward<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        d: (usize, usize, usize, usize),
        out: &mut [T],
    ) -> Activations<T> {
        let (mut acts, (mean, var)) = self.conv_pass(x, p, d);
        self.pool_pass(&mut acts, p, (&mean, &var), d, out);
        if let Ok(mut g) = self.bn.batch_stats.lock() {
            *g = Some((mean, var));
        }
        acts
    }

    /// The convolutions of all samples, and the batch's per-channel mean and biased variance.
    /// The pooling results are left to [`Self::pool_pass`].
    pub(in crate::cpu) fn conv_pass<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        (b, ci, h, w): (usize, usize, usize, usize),
    ) -> (Activations<T>, (Vec<f64>, Vec<f64>)) {
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let h1_len = if self.depthwise { ci * hw } else { 0 };
        let mut acts = Activations {
            h2: pool::take::<T>(b * co * hw),
            h1: pool::take::<T>(b * h1_len),
            argmax: pool::take::<u8>(b * co * ohw),
            hmax: pool::take::<T>(b * co * ohw),
            gram: None,
        };
        let run = run_len(b);
        let mut partial = vec![0.0f64; b * 2 * co];
        let mut h1_dummy = vec![T::ZERO; b];
        let h1_chunks = if self.depthwise {
            acts.h1.par_chunks_mut(run * h1_len)
        } else {
            h1_dummy.par_chunks_mut(run)
        };
        partial
            .par_chunks_mut(run * 2 * co)
            .zip(acts.h2.par_chunks_mut(run * co * hw))
            .zip(h1_chunks)
            .enumerate()
            .for_each(|(t, ((parts, h2s), h1s))| {
                let mut sc = Scratch::new(self, h, w);
                for (i, (part, h2)) in parts
                    .chunks_mut(2 * co)
                    .zip(h2s.chunks_mut(co * hw))
                    .enumerate()
                {
                    let s = t * run + i;
                    let h1 = if self.depthwise {
                        &mut h1s[i * h1_len..(i + 1) * h1_len]
                    } else {
                        &mut h1s[..0]
                    };
                    let xs = &x[s * ci * hw..(s + 1) * ci * hw];
                    conv_sample(self, xs, p, (h, w), &mut sc, h1, h2, part);
                }
            });
        let (tot, n) = self
            .bn
            .whole_batch(&reduce_chunks(&partial, 2 * co), (b * hw) as f64);
        let stats = finish_stats(&tot, co, n);
        (acts, stats)
    }

    /// Batch norm with `stats` -> ReLU -> pool of every sample into `out`, and where each
    /// maximum was (and the convolution's value there) into `acts`.
    pub(in crate::cpu) fn pool_pass<T: Elem>(
        &self,
        acts: &mut Activations<T>,
        p: &Packed<T>,
        (mean, var): (&[f64], &[f64]),
        (b, _, h, w): (usize, usize, usize, usize),
        out: &mut [T],
    ) {
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let (scale, shift, _) = self.scale_shift(p, mean, var);
        let ss = (&scale[..], &shift[..]);
        let run = run_len(b);
        out.par_chunks_mut(run * co * ohw)
            .zip(acts.argmax.par_chunks_mut(run * co * ohw))
            .zip(acts.hmax.par_chunks_mut(run * co * ohw))
            .zip(acts.h2.par_chunks(run * co * hw))
            .for_each(|(((o, am), hm), h2)| {
                for (((o, am), hm), h2) in o
                    .chunks_mut(co * ohw)
                    .zip(am.chunks_mut(co * ohw))
                    .zip(hm.chunks_mut(co * ohw))
                    .zip(h2.chunks(co * hw))
                {
                    pool_sample(self, h2, ss, (h, w), o, am, hm);
                }
            });
    }

    /// (dx or empty, dparams) for upstream g, with `y` the forward's pooled output.
    pub(in crate::cpu) fn bwd<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        y: &[T],
        g: &[T],
        d: (usize, usize, usize, usize),
        want_dx: bool,
    ) -> (Vec<T>, Vec<T>) {
        let p = self.unpack(params);
        let (b, ci, h, w) = d;
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let n = (b * hw) as f64;
        let train = self.bn.running.is_none();
        let h1_len = if self.depthwise { ci * hw } else { 0 };
        // The intermediates: kept by the training forward, else recomputed (the forward with
        // the statistics it normalized with).
        let kept: Option<Activations<T>> = take_kept(&self.saved);
        let stats = self.bn.batch_stats.lock().ok().and_then(|g| g.clone());
        let kept = match (kept, &stats) {
            (Some(a), Some(st)) if a.gram.is_some() && train && !want_dx => {
                let dp = self.gram_backward(x, &p, y, g, a, (&st.0, &st.1), d);
                return (Vec::new(), dp);
            }
            (kept, _) => kept.filter(|a| a.h2.len() == b * co * hw && a.h1.len() == b * h1_len),
        };
        let (acts, (mean, var)) = match (kept, stats) {
            (Some(a), Some(st)) if train => (a, st),
            (kept, _) => {
                if let Some(a) = kept {
                    a.recycle();
                }
                self.recompute(x, &p, d)
            }
        };
        let (_, _, invstd) = self.scale_shift(&p, &mean, &var);
        // Pass 1, at the pooled resolution: g' (g where the pooled output is positive, at its
        // maximum) and, per channel, the sums of g' and of g' h2.
        let mut partial = vec![0.0f64; b * 2 * co];
        partial
            .par_chunks_mut(2 * co)
            .enumerate()
            .for_each(|(s, part)| {
                let r = s * co * ohw..(s + 1) * co * ohw;
                bn_sums_sample(&y[r.clone()], &g[r.clone()], &acts.hmax[r], (co, ohw), part);
            });
        let sums = reduce_chunks(&partial, 2 * co);
        // gh2 = k g' + alpha h2 + beta per channel.
        let (coef, dgamma, dbeta) = self.bn.shard_backward(p.gamma, &mean, &invstd, &sums, n);
        // Pass 2: per sample, the convolution's parameter gradients and the input gradient.
        let kk = ci * self.k * self.k;
        let dw_len = if self.depthwise { ci * 10 } else { 0 };
        let plen = dw_len + co * kk + co;
        // Parameter gradients summed over fixed groups of samples, then the groups in order:
        // the same sums whatever the number of threads.
        let groups = b.div_ceil(GRAD_GROUP);
        let mut pgrads = vec![T::ZERO; groups * plen];
        // Every element of dx is written (the convolutions' input gradients overwrite).
        let mut dx = pool::take::<T>(if want_dx { b * ci * hw } else { b });
        let dx_chunk = if want_dx { ci * hw } else { 1 };
        dx.par_chunks_mut(GRAD_GROUP * dx_chunk)
            .zip(pgrads.par_chunks_mut(plen))
            .enumerate()
            .for_each_init(
                || (BwdScratch::new(self, h, w, want_dx), vec![T::ZERO; plen]),
                |(sb, pg), (t, (dxs, acc))| {
                    for (i, dxs) in dxs.chunks_mut(dx_chunk).enumerate() {
                        let s = t * GRAD_GROUP + i;
                        let pooled = s * co * ohw..(s + 1) * co * ohw;
                        sample_bwd(
                            self,
                            &x[s * ci * hw..(s + 1) * ci * hw],
                            &acts.h2[s * co * hw..(s + 1) * co * hw],
                            &acts.h1[s * h1_len..(s + 1) * h1_len],
                            (&acts.argmax[pooled.clone()], &y[pooled.clone()], &g[pooled]),
                            &p,
                            &coef,
                            (h, w),
                            sb,
                            want_dx.then_some(dxs),
                            pg,
                        );
                        acc.iter_mut().zip(pg.iter()).for_each(|(a, v)| *a += *v);
                    }
                },
            );
        acts.recycle();
        let mut dp = reduce_chunks(&pgrads, plen);
        // Packed order: [dw weight, dw bias,] conv weight, conv bias, gamma, beta.
        dp.extend(dgamma.iter().map(|v| T::from_f64(*v)));
        dp.extend(dbeta.iter().map(|v| T::from_f64(*v)));
        if !want_dx {
            dx.clear();
        }
        (dx, dp)
    }

    /// The intermediates and statistics of the forward that produced the output, recomputed
    /// (a backward without a kept training forward, or of an evaluation forward).
    pub(in crate::cpu) fn recompute<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        d: (usize, usize, usize, usize),
    ) -> (Activations<T>, (Vec<f64>, Vec<f64>)) {
        let (mut acts, batch) = self.conv_pass(x, p, d);
        let stats = self.bn.running.clone().unwrap_or(batch);
        let mut out = vec![T::ZERO; d.0 * self.co * (d.2 / 2) * (d.3 / 2)];
        self.pool_pass(&mut acts, p, (&stats.0, &stats.1), d, &mut out);
        (acts, stats)
    }
}
