//! A seeded, stratified validation split carved from a training set.
//!
//! Each class gives the same share of its images (largest remainders settle the rounding, so
//! exactly `n` are held out); which images go is a seeded shuffle within each class, so the
//! split depends on (set, n, seed) only.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{DataError, Result};
use crate::ImageSet;

/// Splits `set` into (training, validation) with `n` validation images, stratified by class
/// and seeded. Both keep the images' original order.
///
/// ```
/// use contractive_deq_datasets::{holdout::stratified_split, ImageSet};
/// let set = ImageSet {
///     pixels: (0..100).collect(),
///     labels: (0..100).map(|i| (i % 2) as u32).collect(),
///     channels: 1, height: 1, width: 1,
///     classes: vec!["even".into(), "odd".into()],
/// };
/// let (train, val) = stratified_split(&set, 10, 42).unwrap();
/// assert_eq!((train.len(), val.len()), (90, 10));
/// assert_eq!(val.label_histogram(), vec![5, 5]);
/// ```
pub fn stratified_split(set: &ImageSet, n: usize, seed: u64) -> Result<(ImageSet, ImageSet)> {
    let total = set.len();
    if n == 0 || n >= total {
        return Err(DataError::Config {
            field: "data.validation",
            reason: format!(
                "{n} validation images from a training set of {total} (need 1 to {})",
                total.saturating_sub(1)
            ),
        });
    }
    let hist = set.label_histogram();
    // Quota of each class: floor of its share, then one more for the largest remainders.
    let mut quota: Vec<usize> = hist.iter().map(|&c| c * n / total).collect();
    let mut order: Vec<usize> = (0..hist.len()).collect();
    order.sort_by_key(|&k| (std::cmp::Reverse((hist[k] * n) % total), k));
    let short = n - quota.iter().sum::<usize>();
    for &k in order.iter().take(short) {
        quota[k] += 1;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x05EE_D0F5_A11D_u64);
    let mut held = vec![false; total];
    for (k, &q) in quota.iter().enumerate() {
        let mut members: Vec<usize> = (0..total)
            .filter(|&i| set.labels[i] as usize == k)
            .collect();
        if q > 0 && q >= members.len() {
            return Err(DataError::Config {
                field: "data.validation",
                reason: format!(
                    "{n} validation images would leave class `{}` ({} images) none to train on",
                    set.classes.get(k).map(String::as_str).unwrap_or("?"),
                    members.len()
                ),
            });
        }
        members.shuffle(&mut rng);
        for &i in &members[..q] {
            held[i] = true;
        }
    }
    let pick = |keep: bool| {
        let idx: Vec<usize> = (0..total).filter(|&i| held[i] != keep).collect();
        let mut pixels = Vec::with_capacity(idx.len() * set.image_bytes());
        for &i in &idx {
            pixels.extend_from_slice(set.image(i));
        }
        ImageSet {
            pixels,
            labels: idx.iter().map(|&i| set.labels[i]).collect(),
            channels: set.channels,
            height: set.height,
            width: set.width,
            classes: set.classes.clone(),
        }
    };
    Ok((pick(true), pick(false)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(labels: Vec<u32>, classes: usize) -> ImageSet {
        ImageSet {
            pixels: (0..labels.len()).map(|i| i as u8).collect(),
            labels,
            channels: 1,
            height: 1,
            width: 1,
            classes: (0..classes).map(|k| format!("c{k}")).collect(),
        }
    }

    #[test]
    fn split_is_stratified_disjoint_complete_and_seeded() {
        // 3 classes of 50, 30 and 20 images.
        let labels: Vec<u32> = (0..100u32)
            .map(|i| {
                if i % 10 < 5 {
                    0
                } else if i % 10 < 8 {
                    1
                } else {
                    2
                }
            })
            .collect();
        let s = set(labels, 3);
        let (t, v) = stratified_split(&s, 10, 7).unwrap();
        assert_eq!(v.label_histogram(), vec![5, 3, 2]);
        assert_eq!(t.label_histogram(), vec![45, 27, 18]);
        // Pixel i encodes image i: the two parts are disjoint and cover the set, in order.
        let mut all: Vec<u8> = t.pixels.iter().chain(&v.pixels).copied().collect();
        assert!(t.pixels.windows(2).all(|w| w[0] < w[1]));
        assert!(v.pixels.windows(2).all(|w| w[0] < w[1]));
        all.sort();
        assert_eq!(all, (0..100u8).collect::<Vec<_>>());
        for (i, &p) in v.pixels.iter().enumerate() {
            assert_eq!(v.labels[i], s.labels[p as usize]);
        }
        assert_eq!(stratified_split(&s, 10, 7).unwrap().1, v);
        assert_ne!(stratified_split(&s, 10, 8).unwrap().1.pixels, v.pixels);
    }

    #[test]
    fn rounding_gives_exactly_n() {
        let labels: Vec<u32> = (0..97u32).map(|i| i % 7).collect();
        for n in [1, 6, 7, 13, 50, 83] {
            let (t, v) = stratified_split(&set(labels.clone(), 7), n, 1).unwrap();
            assert_eq!((t.len(), v.len()), (97 - n, n));
            let h = v.label_histogram();
            assert!(
                h.iter().max().unwrap() - h.iter().min().unwrap() <= 1,
                "{n}: {h:?}"
            );
        }
    }

    #[test]
    fn impossible_splits_are_errors_naming_the_field() {
        let s = set(vec![0, 0, 0, 1], 2);
        for n in [0, 4, 5] {
            let e = stratified_split(&s, n, 1).unwrap_err().to_string();
            assert!(e.contains("data.validation"), "{e}");
        }
        // 3 of 4 would take class 1's only image.
        let e = stratified_split(&s, 3, 1).unwrap_err().to_string();
        assert!(e.contains("`c1`"), "{e}");
    }
}
