//! `cdeq predict`: class probabilities for image files.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use contractive_deq::model::{ImplicitClassifier, Mode};
use contractive_deq_datasets::{folder, transforms};
use serde::Serialize;

use crate::config::TrainConfig;

/// The prediction for one file.
#[derive(Debug, Clone, Serialize)]
pub struct Prediction {
    /// The file.
    pub file: String,
    /// The predicted class name.
    pub class: String,
    /// The predicted class index.
    pub index: usize,
    /// Probabilities of all classes.
    pub probabilities: Vec<f32>,
}

/// Decodes, resizes and normalizes `files` as the model's training data was, then predicts.
pub fn predict(
    model: &ImplicitClassifier,
    cfg: &TrainConfig,
    classes: &[String],
    files: &[impl AsRef<Path>],
    device: &Device,
) -> Result<Vec<Prediction>> {
    let (c, s) = (cfg.model.in_channels, cfg.model.image_size);
    let mut pixels = Vec::with_capacity(files.len() * c * s * s);
    for f in files {
        let f = f.as_ref();
        let (h, w, img, converted) = folder::decode_converting(f, c)
            .with_context(|| format!("cannot read image {}", f.display()))?;
        if let Some(own) = converted {
            eprintln!(
                "note: {} has {own} channel(s); converted to the model's {c}",
                f.display()
            );
        }
        let mut v: Vec<f32> = img.iter().map(|&p| p as f32 / 255.0).collect();
        if (h, w) != (s, s) {
            v = transforms::resize_bilinear(&v, c, h, w, s, s);
        }
        transforms::normalize(&mut v, &cfg.data.mean, &cfg.data.std);
        pixels.extend(v);
    }
    let x = Tensor::from_vec(pixels, (files.len(), c, s, s), device)?;
    let logits = model.forward_mode(&x, Mode::Eval)?.logits;
    let probs = candle_nn::ops::softmax_last_dim(&logits)?.to_vec2::<f32>()?;
    Ok(files
        .iter()
        .zip(probs)
        .map(|(f, p)| {
            let index = p
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map(|x| x.0)
                .unwrap_or(0);
            Prediction {
                file: f.as_ref().display().to_string(),
                class: classes
                    .get(index)
                    .cloned()
                    .unwrap_or_else(|| index.to_string()),
                index,
                probabilities: p,
            }
        })
        .collect())
}
