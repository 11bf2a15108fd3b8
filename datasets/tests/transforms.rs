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
