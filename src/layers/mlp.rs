//! The hypernetworks' multilayer perceptron: linear layers with ReLU between them.

use candle_core::{Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

/// Linear -> ReLU -> ... -> Linear. The last layer starts with weights uniform in
/// [-init_scale, init_scale] and zero bias, so that its outputs start near zero.
///
/// ```
/// use candle_core::{DType, Device, Module, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// let vm = VarMap::new();
/// let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
/// let mlp = contractive_deq::layers::mlp::Mlp::new(8, &[16, 16], 4, 0.01, vb)?;
/// let y = mlp.forward(&Tensor::zeros((2, 8), DType::F32, &Device::Cpu)?)?;
/// assert_eq!(y.dims(), &[2, 4]);
/// # Ok::<(), candle_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// An MLP `input -> hidden[0] -> ... -> output` with parameters under `vb` ("0", "1", ...).
    pub fn new(
        input: usize,
        hidden: &[usize],
        output: usize,
        init_scale: f64,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let mut layers = Vec::with_capacity(hidden.len() + 1);
        let mut fan_in = input;
        for (i, &h) in hidden.iter().enumerate() {
            layers.push(candle_nn::linear(fan_in, h, vb.pp(i.to_string()))?);
            fan_in = h;
        }
        let last = vb.pp(hidden.len().to_string());
        let w = last.get_with_hints(
            (output, fan_in),
            "weight",
            Init::Uniform {
                lo: -init_scale,
                up: init_scale,
            },
        )?;
        let b = last.get_with_hints(output, "bias", Init::Const(0.0))?;
        layers.push(Linear::new(w, Some(b)));
        Ok(Mlp { layers })
    }
}

impl Mlp {
    /// The parameters in layer order, each weight flattened: [w0, b0, w1, b1, ...].
    pub(crate) fn flat_params(&self) -> candle_core::Result<Vec<Tensor>> {
        let mut out = Vec::with_capacity(2 * self.layers.len());
        for l in &self.layers {
            out.push(l.weight().flatten_all()?);
            match l.bias() {
                Some(b) => out.push(b.clone()),
                None => out.push(Tensor::zeros(
                    l.weight().dim(0)?,
                    l.weight().dtype(),
                    l.weight().device(),
                )?),
            }
        }
        Ok(out)
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = xs.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}
