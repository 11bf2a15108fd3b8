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

/// One curve of a panel: its legend label, colour and points (epoch, value).
type Curve = (&'static str, RGBColor, Vec<(f64, f64)>);

/// The learning curves of a run, three panels: accuracy (train, validation and test, and the
/// weight average's validation and test when the run keeps one: the curves that choose
/// best/ and best-ema/), loss (train, validation, test) and the forward solver's mean
/// iterations per epoch (train, test). Every epoch is marked, so that a one-epoch run shows
/// its points.
pub fn curves(path: &Path, history: &[EpochRecord]) -> Result<()> {
    font()?;
    let root = BitMapBackend::new(path, (1500, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let panels = root.split_evenly((1, 3));
    let pts = |f: &dyn Fn(&EpochRecord) -> Option<f64>| -> Vec<(f64, f64)> {
        history
            .iter()
            .filter_map(|r| f(r).filter(|v| v.is_finite()).map(|v| (r.epoch as f64, v)))
            .collect()
    };
    let pct = |v: f64| Some(100.0 * v);
    let (ema_val, ema_test) = (RGBColor(150, 60, 200), RGBColor(230, 140, 20));
    let green = RGBColor(30, 150, 60);
    let accuracy: Vec<Curve> = vec![
        ("train", BLUE, pts(&|r| pct(r.train_accuracy))),
        (
            "validation",
            green,
            pts(&|r| r.validation_accuracy.and_then(pct)),
        ),
        ("test", RED, pts(&|r| pct(r.test_accuracy))),
        (
            "average, validation",
            ema_val,
            pts(&|r| r.ema_validation_accuracy.and_then(pct)),
        ),
        (
            "average, test",
            ema_test,
            pts(&|r| r.ema_test_accuracy.and_then(pct)),
        ),
    ];
    let loss: Vec<Curve> = vec![
        ("train", BLUE, pts(&|r| Some(r.train_loss))),
        ("validation", green, pts(&|r| r.validation_loss)),
        ("test", RED, pts(&|r| Some(r.test_loss))),
    ];
    let steps: Vec<Curve> = vec![
        ("train", BLUE, pts(&|r| Some(r.train_mean_steps))),
        ("test", RED, pts(&|r| Some(r.test_mean_steps))),
    ];
    panel(&panels[0], "accuracy (%)", "epoch", accuracy, Some(100.0))?;
    panel(&panels[1], "loss", "epoch", loss, None)?;
    panel(&panels[2], "solver iterations (mean)", "epoch", steps, None)?;
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// Anytime inference (`cdeq solvers --budget-curve`), two panels over the iteration budget:
/// test accuracy, and log10 of the largest certified error bound (the a-posteriori bound every
/// sample's iterate carries at that budget; absent where the solver proves none).
pub fn budget_curve(path: &Path, title: &str, rows: &[crate::study::BudgetRow]) -> Result<()> {
    font()?;
    let root = BitMapBackend::new(path, (1100, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let (top, body) = root.split_vertically(30);
    top.titled(title, ("sans-serif", 18))
        .map_err(|e| anyhow!("{e}"))?;
    let panels = body.split_evenly((1, 2));
    let acc: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.budget as f64, 100.0 * r.accuracy))
        .collect();
    let bound: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.max_error_bound.is_finite() && r.max_error_bound > 0.0)
        .map(|r| (r.budget as f64, r.max_error_bound.log10()))
        .collect();
    panel(
        &panels[0],
        "test accuracy (%)",
        "iteration budget",
        vec![("accuracy", BLUE, acc)],
        Some(100.0),
    )?;
    panel(
        &panels[1],
        "largest certified error bound (log10)",
        "iteration budget",
        vec![("every sample within", RED, bound)],
        None,
    )?;
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// One panel of [`curves`]: lines with a marker at every point; curves without points are
/// left out (and out of the legend). The y axis spans the points (up to `top` if given).
fn panel(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    title: &str,
    x_desc: &str,
    curves: Vec<Curve>,
    top: Option<f64>,
) -> Result<()> {
    let err = |e: DrawingAreaErrorKind<_>| anyhow!("{e}");
    let curves: Vec<Curve> = curves.into_iter().filter(|c| !c.2.is_empty()).collect();
    let all = || curves.iter().flat_map(|c| c.2.iter());
    let (x0, x1) = all().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
        (a.min(p.0), b.max(p.0))
    });
    let (y0, y1) = all().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
        (a.min(p.1), b.max(p.1))
    });
    let (x0, x1) = if x0.is_finite() {
        (x0 - 0.5, x1 + 0.5)
    } else {
        (0.0, 1.0)
    };
    let (y0, y1) = if y0.is_finite() { (y0, y1) } else { (0.0, 1.0) };
    let pad = ((y1 - y0) * 0.05).max(1e-3 * y1.abs().max(1.0));
    let (y0, y1) = (
        y0 - pad,
        match top {
            Some(t) => (y1 + pad).min(t),
            None => y1 + pad,
        },
    );
    let mut c = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(x0..x1, y0..y1.max(y0 + 1e-9))
        .map_err(err)?;
    c.configure_mesh().x_desc(x_desc).draw().map_err(err)?;
    for (label, color, points) in curves {
        c.draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))
            .map_err(err)?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], color));
        c.draw_series(
            points
                .into_iter()
                .map(|p| Circle::new(p, 3, color.filled())),
        )
        .map_err(err)?;
    }
    c.configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(err)?;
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
    let logits = model.forward_mode(&batch.images, Mode::Eval)?.logits;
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
