//! Image transforms on f32 CHW buffers: bilinear resize, normalization, flips and
//! reflection-padded random crops.

use rand::Rng;

/// Bilinear resize of a C x H x W image to C x OH x OW, with the pixel-center convention of
/// `align_corners = false` (PyTorch's default, as the reference uses).
///
/// Separable: each source row is interpolated along x once (into a C x H x OW buffer), then
/// pairs of those rows along y, with the taps and weights of each output row and column
/// computed once. The arithmetic per output pixel is that of the direct formula
/// (top = p00 (1 - lx) + p01 lx, the same for the bottom row, then top (1 - ly) + bot ly),
/// so the results are the same to the bit, at a fraction of the cost: MNIST resizes every
/// image of every batch.
pub fn resize_bilinear(
    src: &[f32],
    c: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
) -> Vec<f32> {
    // (first tap, second tap, weight of the second) per output coordinate.
    let taps = |n: usize, on: usize| -> Vec<(usize, usize, f32)> {
        let s = n as f32 / on as f32;
        (0..on)
            .map(|o| {
                let f = ((o as f32 + 0.5) * s - 0.5).max(0.0);
                let i0 = (f as usize).min(n - 1);
                (i0, (i0 + 1).min(n - 1), f - i0 as f32)
            })
            .collect()
    };
    let (ty, tx) = (taps(h, oh), taps(w, ow));
    let mut rows = vec![0.0f32; c * h * ow];
    for (srow, orow) in src.chunks_exact(w).zip(rows.chunks_exact_mut(ow)) {
        for (o, &(x0, x1, lx)) in orow.iter_mut().zip(&tx) {
            *o = srow[x0] * (1.0 - lx) + srow[x1] * lx;
        }
    }
    let mut out = vec![0.0f32; c * oh * ow];
    for (plane, oplane) in rows.chunks_exact(h * ow).zip(out.chunks_exact_mut(oh * ow)) {
        for (orow, &(y0, y1, ly)) in oplane.chunks_exact_mut(ow).zip(&ty) {
            let (top, bot) = (
                &plane[y0 * ow..(y0 + 1) * ow],
                &plane[y1 * ow..(y1 + 1) * ow],
            );
            for ((o, t), b) in orow.iter_mut().zip(top).zip(bot) {
                *o = t * (1.0 - ly) + b * ly;
            }
        }
    }
    out
}

/// (x - mean[c]) / std[c] in place.
pub fn normalize(img: &mut [f32], mean: &[f32], std: &[f32]) {
    let c = mean.len();
    let plane = img.len() / c;
    for ch in 0..c {
        let (m, s) = (mean[ch], std[ch]);
        for v in &mut img[ch * plane..(ch + 1) * plane] {
            *v = (*v - m) / s;
        }
    }
}

/// Mirrors each row in place.
pub fn hflip(img: &mut [f32], c: usize, h: usize, w: usize) {
    for ch in 0..c {
        for y in 0..h {
            img[ch * h * w + y * w..ch * h * w + (y + 1) * w].reverse();
        }
    }
}

/// Reflection index (no edge repeat, as `ReflectionPad2d`).
fn reflect(i: isize, n: isize) -> usize {
    let mut i = i;
    if i < 0 {
        i = -i;
    }
    if i >= n {
        i = 2 * (n - 1) - i;
    }
    i.clamp(0, n - 1) as usize
}

/// Crop of the image padded by `pad` with reflection, at offset (dy, dx) in [0, 2 pad].
pub fn crop_reflect(
    img: &[f32],
    c: usize,
    h: usize,
    w: usize,
    pad: usize,
    dy: usize,
    dx: usize,
) -> Vec<f32> {
    let mut out = vec![0.0f32; c * h * w];
    for ch in 0..c {
        for y in 0..h {
            let sy = reflect(y as isize + dy as isize - pad as isize, h as isize);
            for x in 0..w {
                let sx = reflect(x as isize + dx as isize - pad as isize, w as isize);
                out[ch * h * w + y * w + x] = img[ch * h * w + sy * w + sx];
            }
        }
    }
    out
}

/// The random augmentation of the reference's CIFAR-10 recipe: horizontal flip with
/// probability 1/2, then a random crop of the image padded by `pad` with reflection.
pub fn augment(img: &mut Vec<f32>, c: usize, h: usize, w: usize, pad: usize, rng: &mut impl Rng) {
    if rng.random_bool(0.5) {
        hflip(img, c, h, w);
    }
    if pad > 0 {
        let dy = rng.random_range(0..=2 * pad);
        let dx = rng.random_range(0..=2 * pad);
        *img = crop_reflect(img, c, h, w, pad, dy, dx);
    }
}
