//! Image transforms on f32 CHW buffers: bilinear resize, normalization, flips and
//! reflection-padded random crops.

use rand::Rng;

/// Bilinear resize of a C x H x W image to C x OH x OW, with the pixel-center convention of
/// `align_corners = false` (PyTorch's default, as the reference uses).
pub fn resize_bilinear(
    src: &[f32],
    c: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
) -> Vec<f32> {
    let mut out = vec![0.0f32; c * oh * ow];
    let (sy, sx) = (h as f32 / oh as f32, w as f32 / ow as f32);
    for y in 0..oh {
        let fy = ((y as f32 + 0.5) * sy - 0.5).max(0.0);
        let y0 = (fy as usize).min(h - 1);
        let y1 = (y0 + 1).min(h - 1);
        let ly = fy - y0 as f32;
        for x in 0..ow {
            let fx = ((x as f32 + 0.5) * sx - 0.5).max(0.0);
            let x0 = (fx as usize).min(w - 1);
            let x1 = (x0 + 1).min(w - 1);
            let lx = fx - x0 as f32;
            for ch in 0..c {
                let p = &src[ch * h * w..];
                let top = p[y0 * w + x0] * (1.0 - lx) + p[y0 * w + x1] * lx;
                let bot = p[y1 * w + x0] * (1.0 - lx) + p[y1 * w + x1] * lx;
                out[ch * oh * ow + y * ow + x] = top * (1.0 - ly) + bot * ly;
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
