//! An exponential moving average of a model's weights (as timm's `ModelEma` and Lightning's
//! weight-averaging callback keep), evaluated and saved beside the raw weights.
//!
//! After optimizer step t (1-based) every variable of the averaged copy becomes
//! `a <- d_t a + (1 - d_t) w` with `d_t = min(decay, (1 + t) / (10 + t))`: the warm-up keeps
//! the first steps from being dominated by the initialization. Batch-norm running statistics
//! are averaged like the weights (timm does the same), so the averaged model is a complete
//! model. The state to save is the averaged variables; t is the optimizer's step count, so
//! a resumed run continues exactly.
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//! use contractive_deq::optim::ema::Ema;
//! let (model, average) = (VarMap::new(), VarMap::new());
//! let w = VarBuilder::from_varmap(&model, DType::F32, &Device::Cpu)
//!     .get_with_hints(2, "w", candle_nn::Init::Const(0.0))?;
//! VarBuilder::from_varmap(&average, DType::F32, &Device::Cpu)
//!     .get_with_hints(2, "w", candle_nn::Init::Const(0.0))?;
//! let mut ema = Ema::new(&model, &average, 0.9)?;
//! let w = model.data().lock().unwrap()["w"].clone();
//! w.set(&Tensor::new(&[1f32, 1.0], &Device::Cpu)?)?;
//! ema.update(1)?; // d_1 = min(0.9, 2/11): the average moves 9/11 of the way
//! let a = average.data().lock().unwrap()["w"].as_tensor().to_vec1::<f32>()?;
//! assert!((a[0] - 9.0 / 11.0).abs() < 1e-6);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::collections::HashMap;

use candle_core::{Tensor, Var};
use candle_nn::VarMap;

use crate::error::{Error, Result};

/// The moving average of one model's variables, written into a second model of the same
/// shape.
pub struct Ema {
    decay: f64,
    /// (name, the model's variable, its average), sorted by name.
    pairs: Vec<(String, Var, Var)>,
}

impl Ema {
    /// Averages the variables of `model` into those of `average` (same names and shapes),
    /// starting from a copy of `model`. `decay` is in (0, 1).
    pub fn new(model: &VarMap, average: &VarMap, decay: f64) -> Result<Self> {
        if !(decay > 0.0 && decay < 1.0) {
            return Err(Error::Config {
                field: "train.ema",
                reason: format!("{decay} must be in (0, 1)"),
            });
        }
        let lock = |m: &VarMap| -> Result<HashMap<String, Var>> {
            Ok(m.data()
                .lock()
                .map_err(|_| candle_core::Error::Msg("poisoned VarMap lock".into()))?
                .clone())
        };
        let (src, dst) = (lock(model)?, lock(average)?);
        let mut pairs = Vec::with_capacity(src.len());
        for (name, var) in src {
            let avg = dst.get(&name).ok_or_else(|| Error::Config {
                field: "train.ema",
                reason: format!("the averaged model has no variable `{name}`"),
            })?;
            if avg.dims() != var.dims() || avg.dtype() != var.dtype() {
                return Err(Error::Shape {
                    what: "averaged variable",
                    expected: format!("{:?} {:?} (`{name}`)", var.dims(), var.dtype()),
                    actual: avg.dims().to_vec(),
                });
            }
            avg.set(var.as_tensor())?;
            pairs.push((name, var, avg.clone()));
        }
        if pairs.len() != dst.len() {
            return Err(Error::Config {
                field: "train.ema",
                reason: format!(
                    "the averaged model has {} variables, the model {}",
                    dst.len(),
                    pairs.len()
                ),
            });
        }
        pairs.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Self { decay, pairs })
    }

    /// The decay used after optimizer step `step`.
    pub fn decay_at(&self, step: u64) -> f64 {
        let t = step as f64;
        self.decay.min((1.0 + t) / (10.0 + t))
    }

    /// Folds the model's current variables into the average after optimizer step `step`.
    pub fn update(&mut self, step: u64) -> Result<()> {
        let d = self.decay_at(step);
        for (_, var, avg) in &self.pairs {
            let next = ((avg.as_tensor() * d)? + (var.as_tensor() * (1.0 - d))?)?;
            avg.set(&next)?;
        }
        Ok(())
    }

    /// The averaged variables by name, to save.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        self.pairs
            .iter()
            .map(|(n, _, a)| Ok((n.clone(), a.as_tensor().copy()?)))
            .collect()
    }

    /// Restores the average from [`Ema::state`]: every variable must be present, with its
    /// shape.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        for (name, _, avg) in &self.pairs {
            let t = state.get(name).ok_or_else(|| Error::Config {
                field: "train.ema",
                reason: format!("the saved average has no variable `{name}`"),
            })?;
            if t.dims() != avg.dims() {
                return Err(Error::Shape {
                    what: "saved average",
                    expected: format!("{:?} (`{name}`)", avg.dims()),
                    actual: t.dims().to_vec(),
                });
            }
            avg.set(&t.to_dtype(avg.dtype())?.to_device(avg.device())?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarBuilder;

    fn model(values: &[f64]) -> VarMap {
        let m = VarMap::new();
        let vb = VarBuilder::from_varmap(&m, DType::F64, &Device::Cpu);
        vb.get_with_hints(values.len(), "a", candle_nn::Init::Const(0.0))
            .unwrap();
        m.data().lock().unwrap()["a"]
            .set(&Tensor::new(values, &Device::Cpu).unwrap())
            .unwrap();
        m
    }

    #[test]
    fn average_matches_the_recursion_written_out() {
        let (m, a) = (model(&[0.0, 0.0]), model(&[5.0, 5.0]));
        let mut ema = Ema::new(&m, &a, 0.5).unwrap();
        // Starts as a copy of the model, not of the average's old values.
        assert_eq!(
            ema.state().unwrap()["a"].to_vec1::<f64>().unwrap(),
            vec![0.0, 0.0]
        );
        let mut expect = 0.0f64;
        for step in 1..=20u64 {
            let w = step as f64;
            m.data().lock().unwrap()["a"]
                .set(&Tensor::new(&[w, -w], &Device::Cpu).unwrap())
                .unwrap();
            ema.update(step).unwrap();
            let d = 0.5f64.min((1.0 + w) / (10.0 + w));
            expect = d * expect + (1.0 - d) * w;
            let got = ema.state().unwrap()["a"].to_vec1::<f64>().unwrap();
            assert!((got[0] - expect).abs() < 1e-12 && (got[1] + expect).abs() < 1e-12);
        }
        assert_eq!(ema.decay_at(20), 0.5);
        assert!((ema.decay_at(0) - 0.1).abs() < 1e-15);
    }

    #[test]
    fn state_round_trips_and_mismatches_are_errors() {
        let (m, a) = (model(&[1.0, 2.0]), model(&[0.0, 0.0]));
        let mut ema = Ema::new(&m, &a, 0.9).unwrap();
        let mut saved = ema.state().unwrap();
        saved.insert(
            "a".into(),
            Tensor::new(&[7.0f64, 8.0], &Device::Cpu).unwrap(),
        );
        ema.load_state(&saved).unwrap();
        assert_eq!(
            ema.state().unwrap()["a"].to_vec1::<f64>().unwrap(),
            vec![7.0, 8.0]
        );
        assert!(ema.load_state(&HashMap::new()).is_err());
        saved.insert("a".into(), Tensor::new(&[7.0f64], &Device::Cpu).unwrap());
        assert!(ema.load_state(&saved).is_err());
        for bad in [0.0, 1.0, f64::NAN] {
            assert!(Ema::new(&m, &a, bad).is_err());
        }
        assert!(Ema::new(&m, &model(&[0.0]), 0.9).is_err());
        assert!(Ema::new(&m, &VarMap::new(), 0.9).is_err());
    }
}
