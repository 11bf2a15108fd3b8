//! Transforms against independent references.

use contractive_deq_datasets::transforms::{crop_reflect, hflip, normalize, resize_bilinear};

#[test]
fn bilinear_resize_matches_align_corners_false() {
    // 2x2 -> 4x4 with align_corners = false: PyTorch gives rows [1, 1.25, 1.75, 2] for [1, 2].
    let src = [1.0f32, 2.0, 3.0, 4.0];
    let out = resize_bilinear(&src, 1, 2, 2, 4, 4);
    let want_row0 = [1.0, 1.25, 1.75, 2.0];
    for (a, b) in out[..4].iter().zip(want_row0) {
        assert!((a - b).abs() < 1e-6, "{out:?}");
    }
    assert!((out[15] - 4.0).abs() < 1e-6);
    // Identity size is the identity; a constant image stays constant at 28 -> 32.
    assert_eq!(resize_bilinear(&src, 1, 2, 2, 2, 2), src.to_vec());
    let c = vec![0.5f32; 28 * 28];
    assert!(resize_bilinear(&c, 1, 28, 28, 32, 32)
        .iter()
        .all(|v| (v - 0.5).abs() < 1e-6));
}

/// The direct formula, one output pixel at a time (PyTorch's `align_corners = false`).
fn resize_direct(src: &[f32], c: usize, h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; c * oh * ow];
    let (sy, sx) = (h as f32 / oh as f32, w as f32 / ow as f32);
    for ch in 0..c {
        let p = &src[ch * h * w..(ch + 1) * h * w];
        for y in 0..oh {
            let fy = ((y as f32 + 0.5) * sy - 0.5).max(0.0);
            let y0 = (fy as usize).min(h - 1);
            let (y1, ly) = ((y0 + 1).min(h - 1), fy - y0 as f32);
            for x in 0..ow {
                let fx = ((x as f32 + 0.5) * sx - 0.5).max(0.0);
                let x0 = (fx as usize).min(w - 1);
                let (x1, lx) = ((x0 + 1).min(w - 1), fx - x0 as f32);
                let top = p[y0 * w + x0] * (1.0 - lx) + p[y0 * w + x1] * lx;
                let bot = p[y1 * w + x0] * (1.0 - lx) + p[y1 * w + x1] * lx;
                out[ch * oh * ow + y * ow + x] = top * (1.0 - ly) + bot * ly;
            }
        }
    }
    out
}

#[test]
fn separable_resize_is_the_direct_formula_to_the_bit() {
    // Up, down, mixed and single-row sizes, one to three channels.
    for (c, h, w, oh, ow) in [
        (1, 28, 28, 32, 32),
        (3, 32, 32, 24, 40),
        (2, 5, 7, 11, 3),
        (1, 1, 9, 4, 4),
        (3, 17, 1, 2, 5),
    ] {
        let src: Vec<f32> = (0..c * h * w)
            .map(|i| ((i * 7919 + 13) % 1000) as f32 / 999.0)
            .collect();
        let (got, want) = (
            resize_bilinear(&src, c, h, w, oh, ow),
            resize_direct(&src, c, h, w, oh, ow),
        );
        let same = got
            .iter()
            .zip(&want)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same && got.len() == want.len(), "{c}x{h}x{w} -> {oh}x{ow}");
    }
}

#[test]
fn flip_crop_normalize() {
    let mut img: Vec<f32> = (0..6).map(|v| v as f32).collect(); // 1 x 2 x 3
    hflip(&mut img, 1, 2, 3);
    assert_eq!(img, vec![2.0, 1.0, 0.0, 5.0, 4.0, 3.0]);
    // Reflection padding 1 then the crop at offset (0, 0): row -1 reflects to row 1.
    let src: Vec<f32> = (0..9).map(|v| v as f32).collect(); // 3 x 3
    let c = crop_reflect(&src, 1, 3, 3, 1, 0, 0);
    assert_eq!(c, vec![4.0, 3.0, 4.0, 1.0, 0.0, 1.0, 4.0, 3.0, 4.0]);
    assert_eq!(crop_reflect(&src, 1, 3, 3, 1, 1, 1), src);
    let mut x = vec![1.0f32, 3.0];
    normalize(&mut x, &[1.0, 1.0], &[2.0, 0.5]);
    assert_eq!(x, vec![0.0, 4.0]);
}
