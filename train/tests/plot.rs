//! The learning-curve PNG draws every curve that chooses a checkpoint (validation and the
//! weight average's) and the solver's iterations, with a marker at each epoch, so that a
//! one-epoch run shows its points.

use contractive_deq_train::checkpoint::EpochRecord;

fn record(epoch: usize, ema: bool) -> EpochRecord {
    let mut v = serde_json::json!({
        "epoch": epoch, "train_loss": 2.0 / epoch as f64, "train_accuracy": 0.5 + 0.04 * epoch as f64,
        "validation_loss": 2.2 / epoch as f64, "validation_accuracy": 0.45 + 0.04 * epoch as f64,
        "test_loss": 2.1 / epoch as f64, "test_accuracy": 0.47 + 0.04 * epoch as f64, "lr": 1e-3,
        "epoch_seconds": 1.0, "elapsed_seconds": epoch as f64, "train_mean_steps": 20.0 - epoch as f64,
        "train_converged": 1.0, "test_mean_steps": 18.0 - epoch as f64, "test_converged": 1.0,
        "train_images_per_s": 1000.0
    });
    if ema {
        v["ema_validation_accuracy"] = serde_json::json!(0.4 + 0.05 * epoch as f64);
        v["ema_test_accuracy"] = serde_json::json!(0.42 + 0.05 * epoch as f64);
    }
    serde_json::from_value(v).unwrap()
}

/// Pixels of exactly `rgb` in the image at `path`, in columns `cols` (all when None).
fn count_in(path: &std::path::Path, rgb: [u8; 3], cols: Option<std::ops::Range<u32>>) -> usize {
    let img = image::open(path).unwrap().to_rgb8();
    img.enumerate_pixels()
        .filter(|(x, _, p)| p.0 == rgb && cols.as_ref().is_none_or(|c| c.contains(x)))
        .count()
}

fn count(path: &std::path::Path, rgb: [u8; 3]) -> usize {
    count_in(path, rgb, None)
}

/// The middle columns of panel `p` (0, 1, 2 of a 1500-pixel-wide image), where a one-epoch
/// run's markers sit and no legend is.
fn middle(p: u32) -> Option<std::ops::Range<u32>> {
    Some(500 * p + 200..500 * p + 320)
}

#[test]
fn every_curve_is_drawn_and_one_epoch_shows_its_points() {
    let dir = tempfile::tempdir().unwrap();
    if contractive_deq_train::plot::curves(&dir.path().join("probe.png"), &[record(1, false)])
        .is_err_and(|e| e.to_string().contains("font"))
    {
        eprintln!(
            "skipped: every_curve_is_drawn_and_one_epoch_shows_its_points needs a TrueType font"
        );
        return;
    }
    let (blue, red, green) = ([0, 0, 255], [255, 0, 0], [30, 150, 60]);
    let (ema_val, ema_test) = ([150, 60, 200], [230, 140, 20]);
    // One epoch: train, validation, test and both averages as markers.
    let one = dir.path().join("one.png");
    contractive_deq_train::plot::curves(&one, &[record(1, true)]).unwrap();
    type Panel<'a> = (u32, &'a [(&'a str, [u8; 3])]);
    let panels: [Panel; 3] = [
        (
            0,
            &[
                ("train", blue),
                ("validation", green),
                ("test", red),
                ("average, validation", ema_val),
                ("average, test", ema_test),
            ],
        ),
        (1, &[("train", blue), ("validation", green), ("test", red)]),
        (2, &[("train", blue), ("test", red)]),
    ];
    for (p, curves) in panels {
        for (name, c) in curves {
            let n = count_in(&one, *c, middle(p));
            assert!(n >= 20, "panel {p}, {name}: {n} marker pixels");
        }
    }
    // Ten epochs without a weight average: its colours are absent, the others drawn as lines.
    let ten = dir.path().join("ten.png");
    let history: Vec<EpochRecord> = (1..=10).map(|e| record(e, false)).collect();
    contractive_deq_train::plot::curves(&ten, &history).unwrap();
    assert_eq!((count(&ten, ema_val), count(&ten, ema_test)), (0, 0));
    for (name, c) in [("train", blue), ("test", red), ("validation", green)] {
        // Lines over ten epochs hold far more pixels than ten markers of one.
        assert!(
            count(&ten, c) > 5 * count(&one, c),
            "{name}: {} vs {}",
            count(&ten, c),
            count(&one, c)
        );
    }
}
