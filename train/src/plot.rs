//! PNG plots: learning curves and a grid of test predictions (plotters).

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Result};
use candle_core::{Device, D};
use contractive_deq::model::{ImplicitClassifier, Mode};
use contractive_deq_datasets::Batcher;
use plotters::prelude::*;

use crate::checkpoint::EpochRecord;

/// Registers a system TrueType font for labels (plotters draws no text without one).
fn font() -> Result<()> {
    static OK: OnceLock<bool> = OnceLock::new();
    let ok = *OK.get_or_init(|| {
        let candidates = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/Library/Fonts/Arial.ttf",
        ];
        candidates.iter().any(|c| match std::fs::read(c) {
            Ok(bytes) => {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            }
            Err(_) => false,
        })
    });
    if ok {
        Ok(())
    } else {
        Err(anyhow!(
            "no TrueType font found for plot labels (install fonts-dejavu-core)"
        ))
    }
}

/// Accuracy and loss per epoch, train and test.
pub fn curves(path: &Path, history: &[EpochRecord]) -> Result<()> {
    font()?;
    let root = BitMapBackend::new(path, (1000, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let (left, right) = root.split_horizontally(500);
    let n = history.len().max(2) as f64;
    let err = |e: DrawingAreaErrorKind<_>| anyhow!("{e}");
    {
        let lo = history
            .iter()
            .flat_map(|r| [r.train_accuracy, r.test_accuracy])
            .fold(1.0, f64::min)
            * 100.0;
        let mut c = ChartBuilder::on(&left)
            .caption("accuracy (%)", ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(45)
            .build_cartesian_2d(1f64..n, (lo - 1.0).max(0.0)..100.0)
            .map_err(err)?;
        c.configure_mesh().x_desc("epoch").draw().map_err(err)?;
        c.draw_series(LineSeries::new(
            history
                .iter()
                .map(|r| (r.epoch as f64, 100.0 * r.train_accuracy)),
            &BLUE,
        ))
        .map_err(err)?
        .label("train")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
        c.draw_series(LineSeries::new(
            history
                .iter()
                .map(|r| (r.epoch as f64, 100.0 * r.test_accuracy)),
            &RED,
        ))
        .map_err(err)?
        .label("test")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], RED));
        c.configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE)
            .draw()
            .map_err(err)?;
    }
    {
        let hi = history
            .iter()
            .flat_map(|r| [r.train_loss, r.test_loss])
            .fold(0.0, f64::max);
        let mut c = ChartBuilder::on(&right)
            .caption("loss", ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(45)
            .build_cartesian_2d(1f64..n, 0.0..hi * 1.05 + 1e-9)
            .map_err(err)?;
        c.configure_mesh().x_desc("epoch").draw().map_err(err)?;
        c.draw_series(LineSeries::new(
            history.iter().map(|r| (r.epoch as f64, r.train_loss)),
            &BLUE,
        ))
        .map_err(err)?;
        c.draw_series(LineSeries::new(
            history.iter().map(|r| (r.epoch as f64, r.test_loss)),
            &RED,
        ))
        .map_err(err)?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

#[allow(clippy::needless_range_loop)]
/// 32 test images, spread over the set, with their predicted class (green: right, red: wrong).
pub fn prediction_grid(
    path: &Path,
    model: &ImplicitClassifier,
    batcher: &Batcher,
    device: &Device,
) -> Result<()> {
    font()?;
    // 32 images spread over the set (test sets are often sorted by class).
    let n = batcher.set().len();
    let picks: Vec<usize> = (0..32.min(n)).map(|k| k * n / 32.min(n).max(1)).collect();
    let batch = batcher.batch_of(&picks, device)?;
    let logits = model.forward_with_stats(&batch.images, Mode::Eval)?.logits;
    let pred = logits.argmax(D::Minus1)?.to_vec1::<u32>()?;
    let set = batcher.set();
    let (cols, rows, cell) = (8usize, 4usize, 96usize);
    let root = BitMapBackend::new(path, ((cols * cell) as u32, (rows * (cell + 20)) as u32))
        .into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    for k in 0..(cols * rows).min(pred.len()) {
        let idx = batch.indices[k];
        let img = set.image(idx);
        let (h, w, c) = (set.height, set.width, set.channels);
        let (x0, y0) = ((k % cols) * cell, (k / cols) * (cell + 20));
        let scale = (cell - 8) / h.max(w);
        for y in 0..h {
            for x in 0..w {
                let px = |ch: usize| img[ch * h * w + y * w + x];
                let color = if c == 3 {
                    RGBColor(px(0), px(1), px(2))
                } else {
                    RGBColor(px(0), px(0), px(0))
                };
                let (ax, ay) = ((x0 + 4 + x * scale) as i32, (y0 + 4 + y * scale) as i32);
                root.draw(&Rectangle::new(
                    [(ax, ay), (ax + scale as i32, ay + scale as i32)],
                    color.filled(),
                ))
                .map_err(|e| anyhow!("{e}"))?;
            }
        }
        let ok = pred[k] == set.labels[idx];
        let name = set
            .classes
            .get(pred[k] as usize)
            .cloned()
            .unwrap_or_default();
        root.draw(&Text::new(
            name,
            ((x0 + 4) as i32, (y0 + cell) as i32),
            ("sans-serif", 15)
                .into_font()
                .color(if ok { &GREEN } else { &RED }),
        ))
        .map_err(|e| anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}
